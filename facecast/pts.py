"""iBUG ``.pts`` landmark files, the one reader and writer for the whole project.

An iBUG file looks like::

    version: 1
    n_points:  68
    {
    x y
    ...
    }

iBUG coordinates are 1-based pixel coordinates (the centre of the top-left pixel is (1, 1)).
facecast uses 0-based pixel centres everywhere (the centre of the top-left pixel is (0, 0)),
so :func:`read_pts` subtracts 1 and :func:`write_pts` adds 1 back.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from . import atomic
from .errors import DataError


def parse_pts(text: str, source: str = "<text>") -> np.ndarray:
    """Parse the text of an iBUG ``.pts`` file -> (n_points, 2) float64, 0-based pixel centres."""
    lines = [ln.strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    header: dict[str, str] = {}
    i = 0
    while i < len(lines) and lines[i] != "{":
        key, sep, value = lines[i].partition(":")
        if not sep:
            raise DataError(f"{source}: malformed .pts header line {lines[i]!r}; expected "
                            "'version: 1', 'n_points: N' and then '{'")
        header[key.strip().lower()] = value.strip()
        i += 1
    if i == len(lines):
        raise DataError(f"{source}: no '{{' found; this is not an iBUG .pts file")
    if "n_points" not in header:
        raise DataError(f"{source}: the header has no 'n_points:' line")
    try:
        n_points = int(header["n_points"])
    except ValueError:
        raise DataError(f"{source}: n_points {header['n_points']!r} is not an integer") from None
    if n_points <= 0:
        raise DataError(f"{source}: n_points must be positive, got {n_points}")
    try:
        end = lines.index("}", i + 1)
    except ValueError:
        raise DataError(f"{source}: no closing '}}'; the file is truncated") from None
    body = lines[i + 1:end]
    if len(body) != n_points:
        raise DataError(f"{source}: header says {n_points} points but the file lists {len(body)}")
    points = np.empty((n_points, 2), dtype=np.float64)
    for k, row in enumerate(body):
        parts = row.split()
        if len(parts) != 2:
            raise DataError(f"{source}: point {k} is {row!r}; expected two numbers 'x y'")
        try:
            points[k] = [float(parts[0]), float(parts[1])]
        except ValueError:
            raise DataError(f"{source}: point {k} is {row!r}; expected two numbers 'x y'") from None
    if not np.all(np.isfinite(points)):
        raise DataError(f"{source}: the points must be finite numbers")
    return points - 1.0


def read_pts(path: str | os.PathLike) -> np.ndarray:
    """Read an iBUG ``.pts`` file -> (n_points, 2) float64 in 0-based pixel-centre coordinates.

    The file's 1-based coordinates are converted on read (1 is subtracted).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(f"{path}: landmark file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read the landmark file ({exc})") from None
    return parse_pts(text, source=str(path))


def format_pts(points: np.ndarray) -> str:
    """(n_points, 2) 0-based points -> the text of an iBUG ``.pts`` file (1-based)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or points.shape[0] == 0:
        raise DataError(f"landmarks must be an (n_points, 2) array, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise DataError("landmarks must be finite to be written to a .pts file")
    rows = [f"{x + 1.0:.6f} {y + 1.0:.6f}" for x, y in points]
    return "version: 1\nn_points: {}\n{{\n{}\n}}\n".format(len(rows), "\n".join(rows))


def write_pts(path: str | os.PathLike, points: np.ndarray) -> None:
    """Write (n_points, 2) 0-based points as an iBUG ``.pts`` file (1-based), atomically.

    The text goes to a temporary file in the same directory which then replaces ``path``, so a
    reader never sees half a file.
    """
    path = Path(path)
    text = format_pts(points)
    atomic.write_text(path, text)
