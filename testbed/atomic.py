"""Atomic writes: a file appears whole or not at all, and a write killed midway leaves the
previous file as it was."""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile
from collections.abc import Iterator


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _umask()  # read once, at import: os.umask cannot be read without setting it


@contextlib.contextmanager
def replacing(path, suffix: str = "") -> Iterator[str]:
    """Yield a temporary file name beside ``path`` to write to; it replaces ``path`` when the
    block ends without error, and is removed otherwise. ``suffix`` keeps writers that choose
    the format by extension (matplotlib, imageio) working."""
    path = pathlib.Path(path)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(handle)
    os.chmod(temporary, 0o666 & ~_UMASK)  # mkstemp's 0600 would hide results from others
    try:
        yield temporary
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)


def write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically, its bytes synced to the disk before the rename."""
    with replacing(path) as temporary, open(temporary, "w", newline="") as file:
        file.write(text)
        file.flush()
        os.fsync(file.fileno())
