"""Atomic file writes: a temporary file in the same folder, flushed to disk, then renamed over
the target and the folder flushed, so a reader (or a crash) never sees half a file and an old file
survives a failed save. The temporary files of saves killed mid-write are removed by the next save."""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", perms: int | None = None) -> Iterator[IO]:
    """Open a temporary file next to ``path``; on a clean exit it replaces ``path``.

    mode: "wb" or "w" (text, UTF-8); perms: file mode set before anything is written (default
    0o644, as a plain ``open`` would give; 0o600 for secrets). On any exception the temporary file
    is removed and ``path`` is untouched.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open writes only ('wb' or 'w'), got {mode!r}")
    path = Path(path)
    remove_leftovers(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644 if perms is None else perms)
        kwargs = {"encoding": "utf-8"} if mode == "w" else {}
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def fsync_dir(directory: str | os.PathLike) -> None:
    """Flush a folder's entries (a rename into it) to disk; a no-op where folders cannot be opened."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on a folder; the rename itself is still atomic
        pass
    finally:
        os.close(fd)


def remove_leftovers(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files that saves of ``path`` killed mid-write left behind: those whose
    writing process (named in the file name) is gone. A save still running elsewhere keeps its file.
    -> the files removed."""
    path = Path(path)
    # .<name>.<pid>.<mkstemp's random part, no dots>.tmp
    pattern = re.compile(rf"\.{re.escape(path.name)}\.(\d+)\.[^.]+\.tmp")
    removed = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for leftover in entries:
        m = pattern.fullmatch(leftover.name)
        if m is None or _alive(int(m.group(1))):
            continue
        try:
            leftover.unlink()
            removed.append(leftover)
        except OSError:
            pass
    return removed


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def write_bytes(path: str | os.PathLike, data: bytes, perms: int | None = None) -> None:
    with atomic_open(path, "wb", perms) as fh:
        fh.write(data)


def write_text(path: str | os.PathLike, text: str, perms: int | None = None) -> None:
    with atomic_open(path, "w", perms) as fh:
        fh.write(text)
