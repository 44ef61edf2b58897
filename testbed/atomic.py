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
    block ends without error (its bytes synced before the rename, the folder after it), and
    is removed otherwise. ``suffix`` keeps writers that choose
    the format by extension (matplotlib, imageio) working."""
    path = pathlib.Path(path)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(handle)
    os.chmod(temporary, 0o666 & ~_UMASK)  # mkstemp's 0600 would hide results from others
    try:
        yield temporary
        publish(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)


def remove_leftovers(path) -> list[pathlib.Path]:
    """Delete the temporaries that writes of ``path`` killed midway (SIGKILL skips
    :func:`replacing`'s clean-up) left beside it; returns them. Only for a file that no
    other process is writing now."""
    path = pathlib.Path(path)
    leftovers = sorted(path.parent.glob(f".{path.name}.*"))
    for leftover in leftovers:
        leftover.unlink(missing_ok=True)
    return leftovers


def publish(temporary, path) -> None:
    """Rename the finished file ``temporary`` over ``path``: its bytes are synced first, so
    the rename cannot reach the disk before them, and the folder after."""
    _sync_file(temporary)
    os.replace(temporary, path)
    _sync_directory(pathlib.Path(path).parent)


def _sync_file(name) -> None:
    descriptor = os.open(name, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def _sync_directory(folder: pathlib.Path) -> None:
    """Sync a folder's entries, so that a rename survives a power loss as well as a kill."""
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`replacing`)."""
    with replacing(path) as temporary:
        pathlib.Path(temporary).write_bytes(data)


def write_text(path, text: str) -> None:
    """:func:`write_bytes` of ``text`` in UTF-8."""
    write_bytes(path, text.encode())


def check_writable_file(path) -> pathlib.Path:
    """Refuse, before the work that makes it, a file that could not be written: a folder by
    that name, a parent that is a file, or a first existing parent that is not writable."""
    path = pathlib.Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a folder; name the file to write")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"{path}: its parent {parent} is a file, not a folder")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise ValueError(f"{path}: the folder {parent} is not writable")
            return path
    return path
