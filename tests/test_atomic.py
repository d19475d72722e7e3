"""Atomic writes: the target changes only on success; a failed write leaves the old file and no litter."""

import os
import stat

import pytest

from facecast import atomic


def test_success_replaces_and_failure_keeps_the_old_file(tmp_path):
    target = tmp_path / "f.txt"
    atomic.write_text(target, "old")
    with pytest.raises(RuntimeError):
        with atomic.atomic_open(target, "w") as fh:
            fh.write("half of the new")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old"
    assert os.listdir(tmp_path) == ["f.txt"]
    atomic.write_bytes(target, b"new")
    assert target.read_bytes() == b"new"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644  # others may read models and pictures


def test_permissions_are_set_before_writing(tmp_path):
    target = tmp_path / "secret"
    atomic.write_bytes(target, b"pw", perms=0o600)
    assert stat.S_IMODE(target.stat().st_mode) == 0o600
    with pytest.raises(ValueError, match="writes only"):
        with atomic.atomic_open(target, "r"):
            pass
