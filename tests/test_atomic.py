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


def test_a_killed_save_leaves_a_file_the_next_save_removes(tmp_path):
    import signal
    import subprocess
    import sys

    target = tmp_path / "model.npz"
    atomic.write_bytes(target, b"old")
    writer = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time\n"
         "from facecast import atomic\n"
         "with atomic.atomic_open(sys.argv[1]) as fh:\n"
         "    fh.write(b'half'); fh.flush(); print('writing', flush=True); time.sleep(120)\n",
         str(target)], stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "writing"
        writer.send_signal(signal.SIGKILL)
        writer.wait(30)
    finally:
        writer.kill()
        writer.stdout.close()
    leftovers = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    assert len(leftovers) == 1 and target.read_bytes() == b"old"
    # a save in progress elsewhere (a live process: this one) keeps its temporary file
    live = tmp_path / f".model.npz.{os.getpid()}.abc123.tmp"
    live.write_bytes(b"in progress")
    other = tmp_path / ".model.npz.5.tmp"  # not a save's name: left alone
    other.write_bytes(b"x")
    atomic.write_bytes(target, b"new")
    assert target.read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([target.name, live.name, other.name])


def test_remove_leftovers_matches_only_this_files_saves(tmp_path):
    dead = 2**22 + 12345  # above the kernel's default pid_max: no such process
    mine = tmp_path / f".a.{dead}.xyz.tmp"
    neighbour = tmp_path / f".a.5.{dead}.xyz.tmp"  # a leftover of the file "a.5", not of "a"
    for p in (mine, neighbour):
        p.write_bytes(b"")
    assert atomic.remove_leftovers(tmp_path / "a") == [mine]
    assert neighbour.exists()
