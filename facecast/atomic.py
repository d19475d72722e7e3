"""Atomic file writes: a temporary file in the same folder, flushed to disk, then renamed over
the target, so a reader (or a crash) never sees half a file and an old file survives a failed save."""

from __future__ import annotations

import contextlib
import os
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
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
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


def write_bytes(path: str | os.PathLike, data: bytes, perms: int | None = None) -> None:
    with atomic_open(path, "wb", perms) as fh:
        fh.write(data)


def write_text(path: str | os.PathLike, text: str, perms: int | None = None) -> None:
    with atomic_open(path, "w", perms) as fh:
        fh.write(text)
