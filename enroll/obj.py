"""Wavefront OBJ meshes, the small subset an avatar editor needs: ``v``, ``vt`` and ``f`` lines.

Used to hand a suggested key expression to the user for editing and to read the edited mesh back.
OBJ indices are 1-based (negative ones count back from the end); we store 0-based indices. Texture
coordinates are written one per vertex (``f a/a b/b c/c``) because facecast meshes carry one uv per vertex.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facecast import atomic
from facecast.errors import DataError, UsageError


@dataclass(frozen=True, eq=False)
class ObjMesh:
    """What an OBJ file holds. vertices: (n_vertices, 3) float64; faces: (n_faces, 3) int64, 0-based,
    polygons fan-triangulated; uv: (n_uv, 2) float64 or None when the file has no ``vt`` lines."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None


def _index(token: str, count: int, line_no: int, source: str, what: str) -> int:
    try:
        i = int(token)
    except ValueError:
        raise DataError(f"{source}:{line_no}: {what} index {token!r} is not an integer") from None
    if i == 0 or (i < 0 and -i > count):
        raise DataError(f"{source}:{line_no}: {what} index {i} is out of range")
    return i - 1 if i > 0 else count + i


def parse_obj(text: str, source: str = "<text>") -> ObjMesh:
    """Parse OBJ text. Lines other than ``v``, ``vt`` and ``f`` (normals, groups, materials) are ignored."""
    verts: list[tuple[float, float, float]] = []
    uvs: list[tuple[float, float]] = []
    faces: list[tuple[int, int, int]] = []
    for line_no, raw in enumerate(text.splitlines(), start=1):
        parts = raw.split("#", 1)[0].split()
        if not parts:
            continue
        tag, rest = parts[0], parts[1:]
        try:
            if tag == "v":
                if len(rest) < 3:
                    raise ValueError
                verts.append((float(rest[0]), float(rest[1]), float(rest[2])))
            elif tag == "vt":
                if len(rest) < 2:
                    raise ValueError
                uvs.append((float(rest[0]), float(rest[1])))
        except ValueError:
            raise DataError(f"{source}:{line_no}: malformed {tag!r} line {raw.strip()!r}") from None
        if tag == "f":
            if len(rest) < 3:
                raise DataError(f"{source}:{line_no}: a face needs at least 3 vertices")
            idx = [_index(tok.split("/")[0], len(verts), line_no, source, "vertex") for tok in rest]
            for j in range(1, len(idx) - 1):  # fan triangulation of polygons
                faces.append((idx[0], idx[j], idx[j + 1]))
    if not verts:
        raise DataError(f"{source}: no 'v' lines; this is not an OBJ mesh")
    v = np.asarray(verts, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise DataError(f"{source}: vertex coordinates must be finite")
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise DataError(f"{source}: a face refers to a vertex that does not exist")
    uv = np.asarray(uvs, dtype=np.float64).reshape(-1, 2) if uvs else None
    return ObjMesh(vertices=v, faces=f, uv=uv)


def read_obj(path: str | os.PathLike) -> ObjMesh:
    """Read an OBJ file; DataError when it is missing or malformed."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataError(f"mesh file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read mesh file {path} ({exc})") from None
    return parse_obj(text, str(path))


def format_obj(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None = None,
               comment: str = "") -> str:
    """OBJ text for vertices (n, 3), faces (f, 3) 0-based and optional per-vertex uv (n, 2)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64) + 1
    lines = [f"# {c}" for c in comment.splitlines()] if comment else []
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    if uv is not None:
        t = np.asarray(uv, dtype=np.float64)
        if t.shape != (len(v), 2):
            raise DataError(f"uv must be ({len(v)}, 2) to match the vertices, got {t.shape}")
        lines += [f"vt {a:.9g} {b:.9g}" for a, b in t]
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in f]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in f]
    return "\n".join(lines) + "\n"


def write_obj(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
              uv: np.ndarray | None = None, comment: str = "") -> None:
    """Write an OBJ file atomically (a temporary file in the same folder, then a rename)."""
    path = Path(path)
    text = format_obj(vertices, faces, uv, comment)
    try:
        atomic.write_text(path, text)
    except OSError as exc:
        raise UsageError(f"cannot write mesh file {path}: {exc.strerror}") from None


def replacement_vertices(obj: ObjMesh, n_vertices: int, faces: np.ndarray | None = None,
                         source: str = "mesh") -> np.ndarray:
    """The vertices of a user-edited mesh, checked against the avatar's topology. -> (n_vertices, 3).

    The vertex count must match; when the file has faces and ``faces`` (f, 3) is given they must be the
    same triangles (vertex order within each face may not change, but a different triangulation means a
    different topology).
    """
    if obj.vertices.shape[0] != n_vertices:
        raise DataError(f"{source} has {obj.vertices.shape[0]} vertices but the avatar has {n_vertices}; "
                        "edit the exported mesh by moving vertices only, without adding or deleting any")
    if faces is not None and obj.faces.size:
        ref = np.asarray(faces, dtype=np.int64)
        if obj.faces.shape != ref.shape or not np.array_equal(obj.faces, ref):
            raise DataError(f"{source} has other faces than the avatar's mesh; keep the exported "
                            "topology and move vertices only")
    return obj.vertices.copy()
