"""Write frames to a GIF or MP4 with imageio, atomically (a temporary file, then a rename)."""

from __future__ import annotations

import pathlib
from collections.abc import Iterable

import imageio.v3 as iio
import numpy as np

from testbed import atomic

VIDEO_SUFFIXES = (".gif", ".mp4")


def check_video_path(path) -> pathlib.Path:
    """A video file name that can be written (see :func:`testbed.atomic.check_writable_file`)."""
    path = pathlib.Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"video file must end in {' or '.join(VIDEO_SUFFIXES)}, got {str(path)!r}")
    return atomic.check_writable_file(path)


def write_video(frames: Iterable[np.ndarray], path, fps: float) -> pathlib.Path:
    """Encode ``frames`` (H, W, 3 uint8) to ``path``; the file appears only when complete."""
    path = check_video_path(path)
    stack = np.stack(list(frames))
    if stack.ndim != 4 or stack.shape[-1] != 3 or stack.dtype != np.uint8:
        raise ValueError(f"frames must be (T, H, W, 3) uint8, got {stack.shape} {stack.dtype}")
    if path.suffix.lower() == ".mp4":
        stack = _even_sized(stack)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic.replacing(path, suffix=path.suffix) as temporary:
        if path.suffix.lower() == ".gif":
            iio.imwrite(temporary, stack, extension=".gif", duration=1000.0 / fps, loop=0)
        else:
            iio.imwrite(temporary, stack, extension=".mp4", fps=fps, codec="libx264",
                        macro_block_size=1)
        # ffmpeg reports a refused encoder on its stderr and leaves an empty file behind
        if pathlib.Path(temporary).stat().st_size == 0:
            raise ValueError(f"encoding {path} wrote nothing (frames {stack.shape}); the "
                             "earlier file, if any, is kept")
    return path


def _even_sized(stack: np.ndarray) -> np.ndarray:
    """H.264 in yuv420p needs an even height and width: repeat the last row or column."""
    pad_height, pad_width = stack.shape[1] % 2, stack.shape[2] % 2
    if not (pad_height or pad_width):
        return stack
    return np.pad(stack, ((0, 0), (0, pad_height), (0, pad_width), (0, 0)), mode="edge")


def strip(*frames: np.ndarray, gap: int = 2) -> np.ndarray:
    """Frames of one height side by side (real | reconstructed | imagined), white gaps."""
    height = frames[0].shape[0]
    spacer = np.full((height, gap, 3), 255, np.uint8)
    parts = []
    for index, frame in enumerate(frames):
        if frame.shape[0] != height:
            raise ValueError(f"strip frames must share a height, got {[f.shape for f in frames]}")
        parts += [frame] if index == 0 else [spacer, frame]
    return np.concatenate(parts, axis=1)
