"""The 68 iBUG landmarks on a studio head: surface binding, frames, projections and visibility.

iBUG 68 order, 0-indexed: 0-16 jaw line (from the subject's right ear, image left in a frontal
view), 17-21 right brow, 22-26 left brow, 27-30 nose bridge, 31-35 nostril base, 36-41 right eye,
42-47 left eye, 48-59 outer lips, 60-67 inner lips. A landmark is bound to one mesh triangle by
barycentric weights, so it moves with every expression.
"""

from __future__ import annotations

import numpy as np

from ..errors import DataError
from ..geometry import Camera

N_LANDMARKS = 68
JAW = tuple(range(0, 17))
RIGHT_BROW = tuple(range(17, 22))
LEFT_BROW = tuple(range(22, 27))
NOSE_BRIDGE = tuple(range(27, 31))
NOSE_BASE = tuple(range(31, 36))
RIGHT_EYE = tuple(range(36, 42))
LEFT_EYE = tuple(range(42, 48))
OUTER_LIPS = tuple(range(48, 60))
INNER_LIPS = tuple(range(60, 68))
GROUPS = {"jaw": JAW, "right_brow": RIGHT_BROW, "left_brow": LEFT_BROW, "nose_bridge": NOSE_BRIDGE,
          "nose_base": NOSE_BASE, "right_eye": RIGHT_EYE, "left_eye": LEFT_EYE, "outer_lips": OUTER_LIPS,
          "inner_lips": INNER_LIPS}
# Polylines for drawing (closed ones repeat their first index).
OUTLINES = (JAW, RIGHT_BROW, LEFT_BROW, NOSE_BRIDGE, NOSE_BASE, RIGHT_EYE + (36,), LEFT_EYE + (42,),
            OUTER_LIPS + (48,), INNER_LIPS + (60,))


def closest_points_on_triangles(points: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each point, the closest point on each triangle.

    points: (p, 3); tri: (t, 3, 3) corner positions. Returns (closest (p, t, 3), bary (p, t, 3))
    with ``closest = bary[..., 0] * a + bary[..., 1] * b + bary[..., 2] * c``.
    """
    P = np.asarray(points, dtype=np.float64)[:, None, :]
    T = np.asarray(tri, dtype=np.float64)[None]
    a, b, c = T[..., 0, :], T[..., 1, :], T[..., 2, :]
    ab, ac, ap = b - a, c - a, P - a
    d1, d2 = np.sum(ab * ap, -1), np.sum(ac * ap, -1)
    bp = P - b
    d3, d4 = np.sum(ab * bp, -1), np.sum(ac * bp, -1)
    cp = P - c
    d5, d6 = np.sum(ab * cp, -1), np.sum(ac * cp, -1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    shape = np.broadcast_shapes(d1.shape, va.shape)
    u = np.zeros(shape)
    v = np.zeros(shape)
    w = np.zeros(shape)
    done = np.zeros(shape, dtype=bool)

    def assign(mask, uu, vv, ww):
        m = mask & ~done
        u[m], v[m], w[m] = uu[m], vv[m], ww[m]
        done[m] = True

    one, zero = np.ones(shape), np.zeros(shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        assign((d1 <= 0) & (d2 <= 0), one, zero, zero)                      # vertex a
        assign((d3 >= 0) & (d4 <= d3), zero, one, zero)                     # vertex b
        assign((d6 >= 0) & (d5 <= d6), zero, zero, one)                     # vertex c
        t_ab = d1 / (d1 - d3)
        assign((vc <= 0) & (d1 >= 0) & (d3 <= 0), 1 - t_ab, t_ab, zero)     # edge ab
        t_ac = d2 / (d2 - d6)
        assign((vb <= 0) & (d2 >= 0) & (d6 <= 0), 1 - t_ac, zero, t_ac)     # edge ac
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        assign((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), zero, 1 - t_bc, t_bc)  # edge bc
        denom = va + vb + vc
        denom = np.where(denom == 0, 1.0, denom)
        assign(np.ones(shape, dtype=bool), va / denom, vb / denom, vc / denom)  # interior
    bary = np.stack([u, v, w], axis=-1)
    closest = bary[..., 0:1] * a + bary[..., 1:2] * b + bary[..., 2:3] * c
    return closest, bary


def bind_to_surface(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                    candidates: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bind points to their closest mesh triangles.

    points: (p, 3); vertices: (n, 3); faces: (f, 3); candidates: optional (k,) face indices to search.
    Returns (face (p,) int64, bary (p, 3) float64).
    """
    faces = np.asarray(faces, dtype=np.int64)
    cand = np.arange(len(faces)) if candidates is None else np.asarray(candidates, dtype=np.int64)
    tri = np.asarray(vertices, dtype=np.float64)[faces[cand]]
    pts = np.asarray(points, dtype=np.float64)
    out_f = np.empty(len(pts), dtype=np.int64)
    out_b = np.empty((len(pts), 3))
    for start in range(0, len(pts), 8):  # chunks keep the (p, t, 3) temporaries small
        sl = slice(start, start + 8)
        closest, bary = closest_points_on_triangles(pts[sl], tri)
        d = np.sum((closest - pts[sl, None, :]) ** 2, axis=-1)
        k = np.argmin(d, axis=1)
        out_f[sl] = cand[k]
        out_b[sl] = bary[np.arange(len(k)), k]
    return out_f, out_b


def surface_points(vertices: np.ndarray, faces: np.ndarray, face_idx: np.ndarray,
                   bary: np.ndarray) -> np.ndarray:
    """Points given by (face, barycentric) pairs. vertices: (n, 3) -> (p, 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    corners = v[np.asarray(faces)[np.asarray(face_idx)]]
    return np.einsum("pk,pkd->pd", np.asarray(bary, dtype=np.float64), corners)


def to_world(points_head: np.ndarray, R: np.ndarray, t: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Head-frame points (..., 3) -> world frame ``scale * R @ x + t``."""
    R = np.asarray(R, dtype=np.float64)
    return scale * (np.asarray(points_head, dtype=np.float64) @ R.T) + np.asarray(t, dtype=np.float64)


def project(points_world: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """World points (p, 3) -> (pixels (p, 2), camera depth (p,))."""
    return camera.project(points_world)


def visibility_from_depth(pixels: np.ndarray, depth: np.ndarray, depth_map: np.ndarray,
                          tolerance: float = 0.004) -> np.ndarray:
    """Visible where the point is inside the image and not behind the rendered surface.

    pixels: (p, 2); depth: (p,) camera z of the points; depth_map: (h, w) camera z (inf = empty).
    A point is visible when the buffer at its pixel (nearest of the 2x2 neighbours) is no closer
    than ``depth - tolerance``.
    """
    px = np.asarray(pixels, dtype=np.float64)
    z = np.asarray(depth, dtype=np.float64)
    dm = np.asarray(depth_map)
    if dm.ndim != 2:
        raise DataError(f"depth map must be (h, w), got {dm.shape}")
    h, w = dm.shape
    vis = np.zeros(len(px), dtype=bool)
    for i, ((u, v), zi) in enumerate(zip(px, z, strict=True)):
        if not (np.isfinite(u) and np.isfinite(v) and zi > 0 and -0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
            continue
        u0, v0 = int(np.floor(u)), int(np.floor(v))
        patch = dm[max(v0, 0):min(v0 + 2, h), max(u0, 0):min(u0 + 2, w)]
        vis[i] = bool(np.any(np.isfinite(patch) & (patch >= zi - tolerance)))
    return vis


def visibility_by_raycast(points_world: np.ndarray, camera_center: np.ndarray, vertices_world: np.ndarray,
                          faces: np.ndarray, tolerance: float = 0.002) -> np.ndarray:
    """Visible where the segment from the camera centre to the point crosses no triangle earlier.

    A render-free self-occlusion test. points_world: (p, 3); camera_center: (3,);
    vertices_world: (n, 3); faces: (f, 3). Hits within ``tolerance`` metres of the point are ignored.
    """
    o = np.asarray(camera_center, dtype=np.float64)
    tri = np.asarray(vertices_world, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    out = np.ones(len(points_world), dtype=bool)
    for i, p in enumerate(np.asarray(points_world, dtype=np.float64)):
        d = p - o
        dist = np.linalg.norm(d)
        d = d / dist
        h = np.cross(d, e2)
        det = np.sum(e1 * h, axis=1)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o - a
        u = np.sum(s * h, axis=1) * inv
        q = np.cross(s, e1)
        v = (q @ d) * inv
        t = np.sum(e2 * q, axis=1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6) & (t < dist - tolerance)
        out[i] = not bool(hit.any())
    return out
