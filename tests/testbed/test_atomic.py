"""Atomic writes: whole or nothing, and readable as a plain write would be."""

import os

import pytest

from testbed import atomic


def test_a_written_file_has_the_permissions_a_plain_write_would_give(tmp_path):
    plain, replaced = tmp_path / "plain.txt", tmp_path / "atomic.txt"
    plain.write_text("x")
    atomic.write_text(replaced, "x")
    assert oct(replaced.stat().st_mode & 0o777) == oct(plain.stat().st_mode & 0o777)


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "results.json"
    atomic.write_text(path, "old")
    with pytest.raises(RuntimeError), atomic.replacing(path) as temporary:
        with open(temporary, "w") as file:
            file.write("half")
        raise RuntimeError("killed midway")
    assert path.read_text() == "old"
    assert os.listdir(tmp_path) == ["results.json"]


def test_the_rename_is_synced_to_the_disk_with_the_bytes(tmp_path, monkeypatch):
    import stat

    synced = []
    fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(os.fstat(fd).st_mode) or fsync(fd))
    atomic.write_text(tmp_path / "cell.json", "{}")
    assert [stat.S_ISREG(m) for m in synced] == [True, False]  # the file, then its folder
    assert stat.S_ISDIR(synced[1])


def test_a_file_written_by_name_is_synced_before_it_replaces_the_old(tmp_path, monkeypatch):
    """Writers handed only the temporary's name (torch.save, matplotlib) get their bytes
    synced too, so a power loss cannot leave an empty checkpoint under the real name."""
    import stat

    events = []
    fsync, replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: events.append(
        "file" if stat.S_ISREG(os.fstat(fd).st_mode) else "folder") or fsync(fd))
    monkeypatch.setattr(os, "replace", lambda a, b: events.append("rename") or replace(a, b))
    with atomic.replacing(tmp_path / "checkpoint.pt") as temporary:
        with open(temporary, "wb") as file:
            file.write(b"weights")
    assert events == ["file", "rename", "folder"]
    assert (tmp_path / "checkpoint.pt").read_bytes() == b"weights"
