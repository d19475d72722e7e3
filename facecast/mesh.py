"""Textured triangle meshes: the value the studio makes and facecast.gl draws."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import DataError


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smooth per-vertex normals, area-weighted. vertices: (n, 3); faces: (f, 3) -> (n, 3) float32."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], face_n)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    norm[norm == 0] = 1.0
    return (n / norm).astype(np.float32)


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh with one texture.

    vertices: (n_vertices, 3) float32, metres, in whatever frame the caller says (head or world);
    faces: (n_faces, 3) int32, counter-clockwise seen from outside;
    uv: (n_vertices, 2) float32 in [0, 1], v = 1 at the top row of ``texture``;
    texture: (tex_h, tex_w, 3) uint8 RGB, row 0 at the top;
    normals: (n_vertices, 3) float32 or None (then computed smooth from the geometry).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    normals: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float32)
        f = np.ascontiguousarray(self.faces, dtype=np.int32)
        uv = np.ascontiguousarray(self.uv, dtype=np.float32)
        tex = np.ascontiguousarray(self.texture, dtype=np.uint8)
        if v.ndim != 2 or v.shape[1] != 3:
            raise DataError(f"mesh vertices must be (n, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
            raise DataError("mesh faces must be (f, 3) indices into the vertices")
        if uv.shape != (len(v), 2):
            raise DataError(f"mesh uv must be ({len(v)}, 2), got {uv.shape}")
        if tex.ndim != 3 or tex.shape[2] != 3:
            raise DataError(f"mesh texture must be (h, w, 3) uint8, got {tex.shape}")
        normals = vertex_normals(v, f) if self.normals is None else np.ascontiguousarray(
            self.normals, dtype=np.float32)
        for name, arr in (("vertices", v), ("faces", f), ("uv", uv), ("texture", tex),
                          ("normals", normals)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def transformed(self, R: np.ndarray, t: np.ndarray, scale: float = 1.0) -> Mesh:
        """The mesh moved rigidly: ``x' = scale * R @ x + t`` (normals rotated, texture shared)."""
        R = np.asarray(R, dtype=np.float64)
        v = (scale * (self.vertices.astype(np.float64) @ R.T) + np.asarray(t)).astype(np.float32)
        n = (self.normals.astype(np.float64) @ R.T).astype(np.float32)
        return Mesh(vertices=v, faces=self.faces, uv=self.uv, texture=self.texture, normals=n)

    def with_vertices(self, vertices: np.ndarray) -> Mesh:
        """Same topology, uv and texture, new geometry (normals recomputed)."""
        return Mesh(vertices=vertices, faces=self.faces, uv=self.uv, texture=self.texture)
