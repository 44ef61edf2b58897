"""``testbed dataset info|render``: what a dataset holds, and an episode's pictures."""

from __future__ import annotations

import json

import numpy as np

from testbed import datasets
from testbed.cli import CommandError, arguments
from viz.video import check_video_path, write_video


def add_parsers(commands) -> None:
    dataset = commands.add_parser("dataset", help="inspect a dataset").add_subparsers(
        dest="dataset_command", required=True, metavar="ACTION")
    sub = dataset.add_parser("info", help="episodes, steps, bytes, policy, returns, success")
    sub.add_argument("directory")
    sub.add_argument("--json", action="store_true")
    sub.set_defaults(run=run_info)
    sub = dataset.add_parser("render", help="an episode's image observations to GIF/MP4")
    sub.add_argument("directory")
    sub.add_argument("--episode", type=int, default=0)
    sub.add_argument("--out", required=True)
    sub.add_argument("--fps", type=arguments.positive_float, default=30.0)
    sub.set_defaults(run=run_render)


def run_info(args) -> None:
    try:
        summary = datasets.summarize(args.directory)
    except datasets.DatasetError as error:
        raise CommandError(str(error)) from error
    if args.json:
        print(json.dumps(summary))
        return
    for key, value in summary.items():
        print(f"{key:<13} {value:.3f}" if isinstance(value, float) else f"{key:<13} {value}")


def run_render(args) -> None:
    try:
        out = check_video_path(args.out)
        dataset = datasets.open_dataset(args.directory)
    except (ValueError, datasets.DatasetError) as error:
        raise CommandError(str(error)) from error
    if not dataset.total_episodes:
        raise CommandError(f"{args.directory} holds no episodes to render (a generate stopped "
                           "in its first episode?); generate it again or --resume it")
    if not 0 <= args.episode < dataset.total_episodes:
        raise CommandError(f"--episode must be in [0, {dataset.total_episodes - 1}], "
                           f"got {args.episode}")
    episode = next(iter(dataset.iterate_episodes([args.episode])))
    frames = episode.observations
    if isinstance(frames, dict):  # rgbd: the colour picture beside the depth map
        frames = frames.get("pixels")
    if not (isinstance(frames, np.ndarray) and frames.ndim == 4 and frames.shape[-1] == 3):
        raise CommandError("this dataset has no image observations to render; generate it with "
                           "--obs-mode pixels (or rgbd)")
    write_video(list(frames), out, args.fps)
    print(f"wrote {out.resolve()} ({len(frames)} frames)")
