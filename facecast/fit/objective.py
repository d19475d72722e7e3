"""The fitting objective (paper eqs. 5-6) for a whole population and any number of calibrated cameras.

For chromosome ``X = [C..., P...]`` and camera k: the model shape ``shape(C)`` is posed by P
(``X_world = s·R@x + [tx, ty, 0]``; an optional 7th pose gene ``tz`` replaces the 0 — two cameras
can tell the head's depth, and a face rotating about the neck moves in depth), projected through
camera k, and the camera's image is sampled (bilinear) at the reference frame's pixels through the
piecewise-affine warp. Over the pixels of the triangles camera k sees (and that fall inside its
image) both the sampled texture and the model texture ``M(C)`` are photometrically normalised (zero
mean, unit variance over those pixels), and

    e_k = sqrt( (sum_visible (I_k - M)^2 + n_hidden · HIDDEN_COST) / n_px )

i.e. eq. (5) divided by the pixel count so that cameras are comparable, every reference pixel the
camera cannot see costing HIDDEN_COST (else hiding the face behind itself would pay). For z-scored
textures ``sum_visible (I_k - M)^2 = n_visible (2 - 2·corr(I_k, M))``, which the fast kernel uses to
get every error in one pass. A chromosome whose camera sees fewer than ``min_visible`` of the frame's
pixels scores ``PENALTY + (min_visible - fraction) / min_visible``, worse than any real error.

One *warp* is one chromosome sampled in one camera; :class:`Evaluation` reports how many were done.

The default ("numba") kernel evaluates a population in all cameras in one call: the model texture is
made once per chromosome and shared by the cameras; a visible triangle whose warped pixel box lies
inside the image adds its precomputed mask moments and samples without bounds checks; the texture
moments are summed in a second, vectorised pass; the errors are finished in compiled code. The numpy
kernel (and :func:`reference_errors`, a plain loop through the model) are the references it is tested
against. :func:`subsample_tables` gives a sparser pixel grid for cheaper warps (tracking).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from ..errors import DataError, UsageError
from ..geometry import Camera, euler_to_matrix_batch

N_POSE = 6
PENALTY = 2.0  # the largest possible error of two z-scored textures (correlation -1)
# What a reference pixel the camera does not see costs, in squared z-score units: a match with
# correlation 0.5. Without it a pose that hides most of the face (a few pixels match anything) wins.
HIDDEN_COST = 1.0
KERNELS = ("numba", "numpy", "remap")


@dataclass(frozen=True, eq=False)
class KernelTables:
    """What the kernels need from a model, computed once per model.

    shape_mean: (68, 3); shape_basis: (n_C, 68, 3) with ``shape(C) = shape_mean + C @ shape_basis``;
    tex_mean: (n_px,) float32 and tex_basis: (n_C, n_px) float32 with ``M(C) = tex_mean + C @ tex_basis``,
    both in ``order`` (pixels sorted by triangle); triangles: (n_tri, 3); pixel_xy: (n_px, 2) reference
    positions in ``order``; tri_start: (n_tri + 1,) start of each triangle's pixels; bary_affine:
    (n_tri, 3, 3) maps [x, y, 1] of a reference pixel to its barycentric weights; order: (n_px,) the
    model's pixel index of each sorted pixel; shade_xy: (n_px, 2) the reference positions centred and
    scaled to unit variance, the coordinates of the shading plane (see ``detrend``); tri_bbox: (n_tri, 4)
    [x_min, x_max, y_min, y_max] of each triangle's reference pixels (an affine warp maps the pixels
    inside the warped box); tri_moments: (n_tri, 6) each triangle's sums of [1, x, y, xx, xy, yy] over
    its pixels' shading coordinates, the moments that depend on the mask alone.
    """

    n_params: int
    n_pixels: int
    shape_mean: np.ndarray
    shape_basis: np.ndarray
    tex_mean: np.ndarray
    tex_basis: np.ndarray
    triangles: np.ndarray
    pixel_xy: np.ndarray
    tri_start: np.ndarray
    bary_affine: np.ndarray
    order: np.ndarray
    shade_xy: np.ndarray
    tri_bbox: np.ndarray
    tri_moments: np.ndarray

    @classmethod
    def from_model(cls, model) -> KernelTables:
        """Tables from any model exposing ``n_params``, ``shape(C)``, ``texture(C)`` and ``ref``.

        The shape and texture are affine in C for an AAM (eqs. 1-3); they are read off the model at
        C = 0 and at the unit vectors, and checked at a random C.
        """
        n_c = int(model.n_params)
        ref = model.ref
        eye = np.vstack([np.zeros(n_c), np.eye(n_c)])
        shapes = np.asarray(model.shape(eye), dtype=np.float64)
        textures = np.asarray(model.texture(eye), dtype=np.float64)
        shape_mean, shape_basis = shapes[0], shapes[1:] - shapes[0]
        tex_mean, tex_basis = textures[0], textures[1:] - textures[0]
        probe = np.random.default_rng(0).normal(size=n_c) * np.asarray(model.c_std, dtype=np.float64)
        ok_s = np.allclose(model.shape(probe), shape_mean + np.tensordot(probe, shape_basis, 1), atol=1e-8)
        ok_t = np.allclose(model.texture(probe), tex_mean + probe @ tex_basis, atol=1e-3)
        if not (ok_s and ok_t):
            raise DataError("the model's shape or texture is not affine in its parameters C; "
                            "the fitting kernel needs an AAM built by facecast.aam")
        tri = np.asarray(ref.triangles, dtype=np.int64)
        pixel_tri = np.asarray(ref.pixel_tri, dtype=np.int64)
        order = np.argsort(pixel_tri, kind="stable")
        counts = np.bincount(pixel_tri, minlength=len(tri))
        tri_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        corners = np.asarray(ref.shape_xy, dtype=np.float64)[tri]  # (n_tri, 3, 2)
        homog = np.concatenate([corners, np.ones((len(tri), 3, 1))], axis=2)  # rows [x, y, 1]
        # bary = B @ [x, y, 1] with B = inv(homog^T): the corners map to the unit vectors.
        bary_affine = np.linalg.inv(np.swapaxes(homog, 1, 2))
        pxy = np.asarray(ref.pixel_xy, dtype=np.float64)[order]
        shade_xy = (pxy - pxy.mean(axis=0)) / np.maximum(pxy.std(axis=0), 1e-12)
        tri_bbox, tri_moments = _triangle_sums(pxy, shade_xy, tri_start)
        arrays = dict(shape_mean=shape_mean, shape_basis=shape_basis,
                      tex_mean=tex_mean[order].astype(np.float32),
                      tex_basis=np.ascontiguousarray(tex_basis[:, order]).astype(np.float32),
                      triangles=tri, pixel_xy=np.ascontiguousarray(np.asarray(ref.pixel_xy)[order]),
                      tri_start=tri_start, bary_affine=bary_affine, order=order,
                      shade_xy=np.ascontiguousarray(shade_xy), tri_bbox=tri_bbox, tri_moments=tri_moments)
        for a in arrays.values():
            a.setflags(write=False)
        return cls(n_params=n_c, n_pixels=int(ref.n_pixels), **arrays)


def _triangle_sums(pxy: np.ndarray, shade_xy: np.ndarray, tri_start: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per triangle: the box of its pixels (n_tri, 4) and its mask moments (n_tri, 6) (see KernelTables)."""
    n_tri = len(tri_start) - 1
    tri_bbox = np.zeros((n_tri, 4))
    tri_moments = np.zeros((n_tri, 6))
    sx, sy = shade_xy[:, 0], shade_xy[:, 1]
    per_pixel = np.column_stack([np.ones(len(sx)), sx, sy, sx * sx, sx * sy, sy * sy])
    for t in range(n_tri):
        a, b = tri_start[t], tri_start[t + 1]
        if b > a:
            tri_bbox[t] = [pxy[a:b, 0].min(), pxy[a:b, 0].max(), pxy[a:b, 1].min(), pxy[a:b, 1].max()]
            tri_moments[t] = per_pixel[a:b].sum(axis=0)
    return tri_bbox, tri_moments


_SUBSAMPLED: dict = {}


def subsample_tables(tables: KernelTables, step: int) -> KernelTables:
    """The tables on a sparser pixel grid: the reference pixels with ``(x + y) % step == 0`` (step 2: a
    checkerboard, half the pixels), so every warp samples about 1/step of them. The objective is then
    that of the kept pixels (its hidden-pixel cost and visible fraction counted over them). step 1: the
    tables themselves. Cached per tables object."""
    step = int(step)
    if step < 1:
        raise UsageError(f"the pixel step must be a positive integer, got {step}")
    if step == 1:
        return tables
    key = (id(tables), step)
    hit = _SUBSAMPLED.get(key)
    if hit is not None and hit[0] is tables:
        return hit[1]
    xy = np.round(tables.pixel_xy).astype(np.int64)
    keep = (xy[:, 0] + xy[:, 1]) % step == 0
    counts = np.diff(tables.tri_start)
    pixel_tri = np.repeat(np.arange(len(counts)), counts)
    kept_counts = np.bincount(pixel_tri[keep], minlength=len(counts))
    tri_start = np.concatenate([[0], np.cumsum(kept_counts)]).astype(np.int64)
    pxy = np.ascontiguousarray(tables.pixel_xy[keep])
    shade_xy = np.ascontiguousarray(tables.shade_xy[keep])
    tri_bbox, tri_moments = _triangle_sums(pxy, shade_xy, tri_start)
    arrays = dict(tex_mean=np.ascontiguousarray(tables.tex_mean[keep]),
                  tex_basis=np.ascontiguousarray(tables.tex_basis[:, keep]), pixel_xy=pxy,
                  tri_start=tri_start, order=np.ascontiguousarray(tables.order[keep]), shade_xy=shade_xy,
                  tri_bbox=tri_bbox, tri_moments=tri_moments)
    for a in arrays.values():
        a.setflags(write=False)
    out = replace(tables, n_pixels=int(keep.sum()), **arrays)
    if len(_SUBSAMPLED) > 16:
        _SUBSAMPLED.clear()
    _SUBSAMPLED[key] = (tables, out)
    return out


@dataclass(frozen=True, eq=False)
class Evaluation:
    """F: (n, n_cam) errors; n_visible: (n, n_cam) pixels compared; warps: n * n_cam."""

    F: np.ndarray
    n_visible: np.ndarray
    warps: int


def split(X: np.ndarray, n_params: int) -> tuple[np.ndarray, np.ndarray]:
    """Chromosomes (n, n_C + 6) or (n, n_C + 7) -> (C (n, n_C), P (n, 7)).

    The optional 7th pose gene is the head's depth ``tz`` (metres along world z); without it tz = 0,
    the paper's pose. ``X_world = s·R@x + [tx, ty, tz]``.
    """
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    n_pose = X.shape[1] - n_params
    if n_pose not in (N_POSE, N_POSE + 1):
        raise UsageError(f"chromosomes need {n_params} appearance + {N_POSE} pose genes (+ an optional "
                         f"depth gene), got {X.shape[1]} genes")
    P = np.zeros((X.shape[0], N_POSE + 1))
    P[:, :n_pose] = X[:, n_params:]
    return X[:, :n_params], P


def pose_points(shapes: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``s·R@x + [tx, ty, tz]``: shapes (n, 68, 3), P (n, 6) or (n, 7) -> world points (n, 68, 3)."""
    R = euler_to_matrix_batch(P[:, :3])
    world = np.einsum("nij,nkj->nki", R, shapes) * P[:, 5, None, None]
    world[..., 0] += P[:, 3, None]
    world[..., 1] += P[:, 4, None]
    if P.shape[1] > N_POSE:
        world[..., 2] += P[:, 6, None]
    return world


def geometry(tables: KernelTables, X: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks and triangle visibility of a population in one camera.

    X: (n, n_C + 6 [+ 1]) -> (landmarks (n, 68, 2) pixels, tri_visible (n, n_tri) bool). A triangle is
    visible when it faces the camera centre and all its corners are in front of the camera.
    """
    C, P = split(X, tables.n_params)
    shapes = tables.shape_mean + np.tensordot(C, tables.shape_basis, axes=1)
    world = pose_points(shapes, P)
    uv, depth = camera.project(world)
    tri = tables.triangles
    a, b, c = world[:, tri[:, 0]], world[:, tri[:, 1]], world[:, tri[:, 2]]
    normal = np.cross(b - a, c - a)
    facing = np.einsum("ntk,ntk->nt", normal, camera.center - (a + b + c) / 3.0) > 0
    in_front = np.all(depth[:, tri] > 1e-6, axis=2)
    return uv, facing & in_front


def model_texture(tables: KernelTables, C: np.ndarray) -> np.ndarray:
    """M(C) in the tables' pixel order: C (n, n_C) -> (n, n_px) float32."""
    return tables.tex_mean + np.asarray(C, dtype=np.float32) @ tables.tex_basis


N_MOMENTS = 15  # the per-chromosome sums the kernels accumulate, in MOMENT order
MOMENTS = ("n", "x", "y", "xx", "xy", "yy", "g", "gx", "gy", "m", "mx", "my", "gg", "mm", "gm")


def _finish(mom: np.ndarray, n_px: int, min_visible: float, detrend: bool) -> np.ndarray:
    """Errors from per-chromosome moments: mom (n, N_MOMENTS) float64 in MOMENTS order -> (n,).

    g is the sampled image, m the model texture, (x, y) the pixel's shading coordinates. Without
    ``detrend`` both textures are z-scored (the correlation about their means); with it the best
    plane a + b·x + c·y is removed from each first (least squares over the visible pixels), so a
    smooth shading ramp across the face neither helps nor hurts.
    """
    mom = np.asarray(mom, dtype=np.float64)
    cnt = mom[:, 0]
    safe = np.maximum(cnt, 1.0)
    if detrend:
        S = np.empty((len(mom), 3, 3))
        S[:, 0, 0], S[:, 0, 1], S[:, 0, 2] = mom[:, 0], mom[:, 1], mom[:, 2]
        S[:, 1, 1], S[:, 1, 2], S[:, 2, 2] = mom[:, 3], mom[:, 4], mom[:, 5]
        S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = mom[:, 1], mom[:, 2], mom[:, 4]
        S += (1e-9 * safe)[:, None, None] * np.eye(3)
        bg, bm = mom[:, 6:9], mom[:, 9:12]
        sol = np.linalg.solve(S, np.stack([bg, bm], axis=2))  # (n, 3, 2)
        ss_g = mom[:, 12] - np.einsum("nk,nk->n", bg, sol[:, :, 0])
        ss_m = mom[:, 13] - np.einsum("nk,nk->n", bm, sol[:, :, 1])
        ss_gm = mom[:, 14] - np.einsum("nk,nk->n", bg, sol[:, :, 1])
    else:
        ss_g = mom[:, 12] - mom[:, 6] ** 2 / safe
        ss_m = mom[:, 13] - mom[:, 9] ** 2 / safe
        ss_gm = mom[:, 14] - mom[:, 6] * mom[:, 9] / safe
    prod = np.maximum(ss_g, 0.0) * np.maximum(ss_m, 0.0)
    tiny = 1e-12 * safe * safe
    corr = np.where(prod > tiny, ss_gm / np.sqrt(np.where(prod > tiny, prod, 1.0)), 0.0)
    frac = cnt / n_px
    err2 = np.maximum(2.0 - 2.0 * np.clip(corr, -1.0, 1.0), 0.0)
    err = np.sqrt(frac * err2 + (1.0 - frac) * HIDDEN_COST)
    return np.where(frac >= min_visible, err, PENALTY + (min_visible - frac) / min_visible)


@njit(cache=True)
def _finish_numba(mom, n_px, min_visible, detrend, err):  # pragma: no cover
    """:func:`_finish` compiled, one chromosome at a time: mom (n, N_MOMENTS) -> err (n,). The 3x3
    normal equations are solved by their adjugate."""
    for i in range(mom.shape[0]):
        r = mom[i]
        cnt = r[0]
        safe = max(cnt, 1.0)
        if detrend:
            reg = 1e-9 * safe
            s00 = r[0] + reg
            s01 = r[1]
            s02 = r[2]
            s11 = r[3] + reg
            s12 = r[4]
            s22 = r[5] + reg
            c00 = s11 * s22 - s12 * s12
            c01 = s02 * s12 - s01 * s22
            c02 = s01 * s12 - s02 * s11
            c11 = s00 * s22 - s02 * s02
            c12 = s01 * s02 - s00 * s12
            c22 = s00 * s11 - s01 * s01
            det = s00 * c00 + s01 * c01 + s02 * c02
            g0, g1, g2 = r[6], r[7], r[8]
            m0, m1, m2 = r[9], r[10], r[11]
            # b^T S^-1 c for the pairs (g, g), (m, m), (g, m)
            ig0 = (c00 * g0 + c01 * g1 + c02 * g2) / det
            ig1 = (c01 * g0 + c11 * g1 + c12 * g2) / det
            ig2 = (c02 * g0 + c12 * g1 + c22 * g2) / det
            im0 = (c00 * m0 + c01 * m1 + c02 * m2) / det
            im1 = (c01 * m0 + c11 * m1 + c12 * m2) / det
            im2 = (c02 * m0 + c12 * m1 + c22 * m2) / det
            ss_g = r[12] - (g0 * ig0 + g1 * ig1 + g2 * ig2)
            ss_m = r[13] - (m0 * im0 + m1 * im1 + m2 * im2)
            ss_gm = r[14] - (g0 * im0 + g1 * im1 + g2 * im2)
        else:
            ss_g = r[12] - r[6] ** 2 / safe
            ss_m = r[13] - r[9] ** 2 / safe
            ss_gm = r[14] - r[6] * r[9] / safe
        prod = max(ss_g, 0.0) * max(ss_m, 0.0)
        corr = ss_gm / np.sqrt(prod) if prod > 1e-12 * safe * safe else 0.0
        corr = min(max(corr, -1.0), 1.0)
        frac = cnt / n_px
        if frac >= min_visible:
            err[i] = np.sqrt(frac * max(2.0 - 2.0 * corr, 0.0) + (1.0 - frac) * HIDDEN_COST)
        else:
            err[i] = PENALTY + (min_visible - frac) / min_visible


@njit(cache=True, fastmath=False)
def _shape_one(c, shape_mean, shape_basis, shape):  # pragma: no cover
    """shape(C) = shape_mean + C @ shape_basis into ``shape`` (68, 3) for one chromosome."""
    for k in range(shape_mean.shape[0]):
        x = shape_mean[k, 0]
        y = shape_mean[k, 1]
        z = shape_mean[k, 2]
        for j in range(c.shape[0]):
            x += c[j] * shape_basis[j, k, 0]
            y += c[j] * shape_basis[j, k, 1]
            z += c[j] * shape_basis[j, k, 2]
        shape[k, 0] = x
        shape[k, 1] = y
        shape[k, 2] = z


@njit(cache=True, fastmath=False)
def _geometry_one(shape, pose, K, Rc, tc, centre, triangles, lm, vis, world, depth):  # pragma: no cover
    """Landmarks (68, 2) into ``lm`` and triangle visibility (n_tri,) into ``vis`` for one chromosome's
    shape (68, 3) and pose (7,); world (68, 3) and depth (68,) are scratch."""
    n_pts = shape.shape[0]
    cp, sp = np.cos(pose[0]), np.sin(pose[0])
    cy, sy = np.cos(pose[1]), np.sin(pose[1])
    cr, sr = np.cos(pose[2]), np.sin(pose[2])
    r00 = cr * cy
    r01 = cr * sy * sp - sr * cp
    r02 = cr * sy * cp + sr * sp
    r10 = sr * cy
    r11 = sr * sy * sp + cr * cp
    r12 = sr * sy * cp - cr * sp
    r20 = -sy
    r21 = cy * sp
    r22 = cy * cp
    scale = pose[5]
    for k in range(n_pts):
        x = shape[k, 0]
        y = shape[k, 1]
        z = shape[k, 2]
        wx = scale * (r00 * x + r01 * y + r02 * z) + pose[3]
        wy = scale * (r10 * x + r11 * y + r12 * z) + pose[4]
        wz = scale * (r20 * x + r21 * y + r22 * z) + pose[6]
        world[k, 0] = wx
        world[k, 1] = wy
        world[k, 2] = wz
        px = Rc[0, 0] * wx + Rc[0, 1] * wy + Rc[0, 2] * wz + tc[0]
        py = Rc[1, 0] * wx + Rc[1, 1] * wy + Rc[1, 2] * wz + tc[1]
        pz = Rc[2, 0] * wx + Rc[2, 1] * wy + Rc[2, 2] * wz + tc[2]
        depth[k] = pz
        lm[k, 0] = K[0, 0] * px / pz + K[0, 1] * py / pz + K[0, 2]
        lm[k, 1] = K[1, 1] * py / pz + K[1, 2]
    for t in range(triangles.shape[0]):
        a = triangles[t, 0]
        b = triangles[t, 1]
        d = triangles[t, 2]
        e1x = world[b, 0] - world[a, 0]
        e1y = world[b, 1] - world[a, 1]
        e1z = world[b, 2] - world[a, 2]
        e2x = world[d, 0] - world[a, 0]
        e2y = world[d, 1] - world[a, 1]
        e2z = world[d, 2] - world[a, 2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        vx = centre[0] - (world[a, 0] + world[b, 0] + world[d, 0]) / 3.0
        vy = centre[1] - (world[a, 1] + world[b, 1] + world[d, 1]) / 3.0
        vz = centre[2] - (world[a, 2] + world[b, 2] + world[d, 2]) / 3.0
        vis[t] = (nx * vx + ny * vy + nz * vz > 0) and depth[a] > 1e-6 and depth[b] > 1e-6 \
            and depth[d] > 1e-6


# Warped-box corners closer than this (pixels) to the image border take the per-pixel bounds checks.
_BORDER_MARGIN = 1e-6


@njit(cache=True, fastmath=True)
def _texture_moments(G, M, shade_xy, out):  # pragma: no cover
    """The sums over pixels of [g, gx, gy, m, mx, my, gg, mm, gm] into out (9,) float64, where
    G (n_px,) float64 is the sampled image (0 outside the mask) and M (n_px,) float32 the model texture
    times the mask. Reassociated (vectorised) sums: the order of additions is free here."""
    a_g = 0.0
    a_gx = 0.0
    a_gy = 0.0
    a_m = 0.0
    a_mx = 0.0
    a_my = 0.0
    a_gg = 0.0
    a_mm = 0.0
    a_gm = 0.0
    for p in range(G.shape[0]):
        g = G[p]
        m = np.float64(M[p])
        sx = shade_xy[p, 0]
        sy = shade_xy[p, 1]
        a_g += g
        a_gx += g * sx
        a_gy += g * sy
        a_m += m
        a_mx += m * sx
        a_my += m * sy
        a_gg += g * g
        a_mm += m * m
        a_gm += g * m
    out[0] = a_g
    out[1] = a_gx
    out[2] = a_gy
    out[3] = a_m
    out[4] = a_mx
    out[5] = a_my
    out[6] = a_gg
    out[7] = a_mm
    out[8] = a_gm


@njit(cache=True, fastmath=False)
def _population_numba(images, C, P, shape_mean, shape_basis, Ks, Rs, ts, centres, tex_mean, tex_basis,
                      triangles, pixel_xy, shade_xy, tri_start, bary_affine, tri_bbox, tri_moments, out,
                      lm_out):  # pragma: no cover
    """The fused kernel for a population in every camera at once: images (n_cam, H, W) float32, Ks, Rs
    (n_cam, 3, 3), ts, centres (n_cam, 3); out (n, n_cam, N_MOMENTS) gets the sums in MOMENTS order,
    lm_out (n_cam, n, 68, 2). The model texture is made once per chromosome and shared by the cameras;
    a visible triangle whose warped pixel box lies inside the image takes its mask moments from
    ``tri_moments`` and samples without bounds checks; the texture moments are summed in a second,
    vectorised pass over the sampled pixels."""
    n = C.shape[0]
    n_c = C.shape[1]
    n_cam, h, w = images.shape
    n_px = tex_mean.shape[0]
    n_tri = triangles.shape[0]
    xmax = w - 1.0
    ymax = h - 1.0
    lo = _BORDER_MARGIN
    vis = np.empty(n_tri, dtype=np.bool_)
    M = np.empty(n_px, dtype=np.float32)
    Mw = np.empty(n_px, dtype=np.float32)
    G = np.empty(n_px)
    tex = np.empty(9)
    n_pts = shape_mean.shape[0]
    shape = np.empty((n_pts, 3))
    world = np.empty((n_pts, 3))
    depth = np.empty(n_pts)
    for i in range(n):
        _shape_one(C[i], shape_mean, shape_basis, shape)
        for p in range(n_px):
            M[p] = tex_mean[p]
        for j in range(n_c):
            cj = np.float32(C[i, j])
            for p in range(n_px):
                M[p] += cj * tex_basis[j, p]
        for k in range(n_cam):
            image = images[k]
            lm = lm_out[k, i]
            _geometry_one(shape, P[i], Ks[k], Rs[k], ts[k], centres[k], triangles, lm, vis, world, depth)
            a_n = 0.0
            a_x = 0.0
            a_y = 0.0
            a_xx = 0.0
            a_xy = 0.0
            a_yy = 0.0
            for t in range(n_tri):
                s0 = tri_start[t]
                s1 = tri_start[t + 1]
                if not vis[t]:
                    for p in range(s0, s1):
                        G[p] = 0.0
                        Mw[p] = 0.0
                    continue
                a00 = 0.0
                a01 = 0.0
                a02 = 0.0
                a10 = 0.0
                a11 = 0.0
                a12 = 0.0
                for j in range(3):
                    qx = lm[triangles[t, j], 0]
                    qy = lm[triangles[t, j], 1]
                    a00 += qx * bary_affine[t, j, 0]
                    a01 += qx * bary_affine[t, j, 1]
                    a02 += qx * bary_affine[t, j, 2]
                    a10 += qy * bary_affine[t, j, 0]
                    a11 += qy * bary_affine[t, j, 1]
                    a12 += qy * bary_affine[t, j, 2]
                inside = True
                for cx in range(2):
                    for cy in range(2):
                        bx = tri_bbox[t, cx]
                        by = tri_bbox[t, 2 + cy]
                        u = a00 * bx + a01 * by + a02
                        v = a10 * bx + a11 * by + a12
                        if not (u >= lo and u <= xmax - lo and v >= lo and v <= ymax - lo):
                            inside = False
                if inside:
                    a_n += tri_moments[t, 0]
                    a_x += tri_moments[t, 1]
                    a_y += tri_moments[t, 2]
                    a_xx += tri_moments[t, 3]
                    a_xy += tri_moments[t, 4]
                    a_yy += tri_moments[t, 5]
                    for p in range(s0, s1):
                        x = pixel_xy[p, 0]
                        y = pixel_xy[p, 1]
                        u = a00 * x + a01 * y + a02
                        v = a10 * x + a11 * y + a12
                        x0 = int(u)
                        y0 = int(v)
                        fx = u - x0
                        fy = v - y0
                        v00 = image[y0, x0]
                        v01 = image[y0, x0 + 1]
                        v10 = image[y0 + 1, x0]
                        v11 = image[y0 + 1, x0 + 1]
                        top = v00 + (v01 - v00) * fx
                        G[p] = top + ((v10 + (v11 - v10) * fx) - top) * fy
                        Mw[p] = M[p]
                    continue
                for p in range(s0, s1):
                    x = pixel_xy[p, 0]
                    y = pixel_xy[p, 1]
                    u = a00 * x + a01 * y + a02
                    v = a10 * x + a11 * y + a12
                    if not (u >= 0.0 and u <= xmax and v >= 0.0 and v <= ymax):
                        G[p] = 0.0
                        Mw[p] = 0.0
                        continue
                    x0 = min(int(u), w - 2)
                    y0 = min(int(v), h - 2)
                    fx = u - x0
                    fy = v - y0
                    v00 = image[y0, x0]
                    v01 = image[y0, x0 + 1]
                    v10 = image[y0 + 1, x0]
                    v11 = image[y0 + 1, x0 + 1]
                    top = v00 + (v01 - v00) * fx
                    G[p] = top + ((v10 + (v11 - v10) * fx) - top) * fy
                    Mw[p] = M[p]
                    sx = shade_xy[p, 0]
                    sy = shade_xy[p, 1]
                    a_n += 1.0
                    a_x += sx
                    a_y += sy
                    a_xx += sx * sx
                    a_xy += sx * sy
                    a_yy += sy * sy
            _texture_moments(G, Mw, shade_xy, tex)
            o = out[i, k]
            o[0] = a_n
            o[1] = a_x
            o[2] = a_y
            o[3] = a_xx
            o[4] = a_xy
            o[5] = a_yy
            for q in range(9):
                o[6 + q] = tex[q]


def _prepare_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 2:
        raise DataError(f"the fitting objective needs (H, W) grayscale images, got shape {img.shape}")
    if img.shape[0] < 2 or img.shape[1] < 2:
        raise DataError(f"image too small to sample: {img.shape}")
    return np.ascontiguousarray(img, dtype=np.float32)


def camera_errors(tables: KernelTables, image, camera: Camera, X, min_visible: float = 0.15,
                  kernel: str = "numba", M: np.ndarray | None = None, detrend: bool = True
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Errors of a population in one camera: X (n, n_C + 6 [+ 1]) -> (errors (n,), n_visible (n,) int).

    kernel: "numba" (default, one pass), "numpy" (vectorised reference) or "remap" (cv2.remap for
    the sampling, numpy for the rest). ``M`` (n, n_px) may pass precomputed model textures in the
    tables' pixel order (shared between cameras) to the numpy kernels; the numba kernel makes its own.
    detrend: remove the best shading plane from both textures before comparing them (default; see
    :func:`_finish`), else z-score them (the paper's photometric normalisation).
    """
    if kernel not in KERNELS:
        raise UsageError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    img = _prepare_image(image)
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    if kernel == "numba":  # the fused kernel computes M itself
        mom = np.ascontiguousarray(_numba_moments(tables, img[None], [camera], X)[:, 0])
        err = np.empty(len(mom))
        _finish_numba(mom, tables.n_pixels, float(min_visible), bool(detrend), err)
        return err, mom[:, 0].astype(np.int64)
    lm, tri_vis = geometry(tables, X, camera)
    if M is None:
        M = model_texture(tables, X[:, : tables.n_params])
    g, mask = _sample_vectorised(tables, img, lm, tri_vis, use_remap=(kernel == "remap"))
    w = mask.astype(np.float64)
    g = np.where(mask, g, 0.0)
    m = np.where(mask, M.astype(np.float64), 0.0)
    sx, sy = tables.shade_xy[:, 0], tables.shade_xy[:, 1]
    mom = np.stack([w.sum(1), w @ sx, w @ sy, w @ (sx * sx), w @ (sx * sy), w @ (sy * sy),
                    g.sum(1), g @ sx, g @ sy, m.sum(1), m @ sx, m @ sy,
                    (g * g).sum(1), (m * m).sum(1), (g * m).sum(1)], axis=1)
    return _finish(mom, tables.n_pixels, min_visible, detrend), mask.sum(axis=1).astype(np.int64)


def _numba_moments(tables: KernelTables, images: np.ndarray, cameras: Sequence[Camera], X: np.ndarray
                   ) -> np.ndarray:
    """The fused kernel's moments: images (n_cam, H, W) float32, X (n, d) -> (n, n_cam, N_MOMENTS)."""
    C, P = split(X, tables.n_params)
    n_cam = len(cameras)
    out = np.empty((len(X), n_cam, N_MOMENTS))
    lm = np.empty((n_cam, len(X), tables.shape_mean.shape[0], 2))
    Ks, Rs, ts, centres = _camera_arrays(tuple(cameras))
    _population_numba(images, np.ascontiguousarray(C), P, tables.shape_mean, tables.shape_basis, Ks, Rs, ts,
                      centres, tables.tex_mean, tables.tex_basis, tables.triangles, tables.pixel_xy,
                      tables.shade_xy, tables.tri_start, tables.bary_affine, tables.tri_bbox,
                      tables.tri_moments, out, lm)
    return out


_CAMERA_ARRAYS: dict = {}


def _camera_arrays(cameras: tuple) -> tuple[np.ndarray, ...]:
    """(Ks (n_cam, 3, 3), Rs (n_cam, 3, 3), ts (n_cam, 3), centres (n_cam, 3)) float64, cached per
    tuple of camera objects (cameras are frozen values)."""
    key = tuple(id(c) for c in cameras)
    hit = _CAMERA_ARRAYS.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], cameras, strict=True)):
        return hit[1]
    arrays = tuple(np.ascontiguousarray(np.stack([np.asarray(getattr(c, name), dtype=np.float64)
                                                  for c in cameras]))
                   for name in ("K", "R", "t", "center"))
    if len(_CAMERA_ARRAYS) > 32:
        _CAMERA_ARRAYS.clear()
    _CAMERA_ARRAYS[key] = (cameras, arrays)
    return arrays


def stack_images(images: Sequence) -> np.ndarray | None:
    """The cameras' images as one (n_cam, H, W) float32 array for the fused kernel, or None when
    their sizes differ (then each camera is evaluated on its own)."""
    imgs = [_prepare_image(im) for im in images]
    if len({im.shape for im in imgs}) != 1:
        return None
    return np.ascontiguousarray(np.stack(imgs))


def _sample_vectorised(tables: KernelTables, img: np.ndarray, lm: np.ndarray, tri_vis: np.ndarray,
                       use_remap: bool) -> tuple[np.ndarray, np.ndarray]:
    """Sampled texture (n, n_px) float64 and mask (n, n_px) bool, in the tables' pixel order."""
    pixel_tri = np.repeat(np.arange(len(tables.triangles)), np.diff(tables.tri_start))
    hom = np.concatenate([tables.pixel_xy, np.ones((tables.n_pixels, 1))], axis=1)
    bary = np.einsum("pjk,pk->pj", tables.bary_affine[pixel_tri], hom)  # (n_px, 3)
    corners = lm[:, tables.triangles[pixel_tri]]  # (n, n_px, 3, 2)
    pos = np.einsum("pj,npjd->npd", bary, corners)
    h, w = img.shape
    u, v = pos[..., 0], pos[..., 1]
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    mask = inside & tri_vis[:, pixel_tri]
    if use_remap:
        import cv2

        mx = np.where(inside, u, -10.0).astype(np.float32)
        my = np.where(inside, v, -10.0).astype(np.float32)
        g = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return g.astype(np.float64), mask
    uc = np.clip(np.where(inside, u, 0.0), 0, w - 1)
    vc = np.clip(np.where(inside, v, 0.0), 0, h - 1)
    x0 = np.minimum(uc.astype(np.intp), w - 2)
    y0 = np.minimum(vc.astype(np.intp), h - 2)
    fx, fy = uc - x0, vc - y0
    v00, v01 = img[y0, x0], img[y0, x0 + 1]
    v10, v11 = img[y0 + 1, x0], img[y0 + 1, x0 + 1]
    top = v00 + (v01 - v00) * fx
    return top + ((v10 + (v11 - v10) * fx) - top) * fy, mask


def evaluate(tables: KernelTables, X, images: Sequence, cameras: Sequence[Camera], min_visible: float = 0.15,
             kernel: str = "numba", detrend: bool = True) -> Evaluation:
    """All objectives of a population: X (n, n_C + 6 [+ 1]), one image (H, W) per camera (or, for the
    numba kernel, the images already stacked by :func:`stack_images`, (n_cam, H, W) float32).

    Returns an :class:`Evaluation`. ``detrend``: see :func:`camera_errors`.
    """
    if len(images) != len(cameras) or not cameras:
        raise UsageError(f"give one image per camera: {len(images)} images for {len(cameras)} cameras")
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    F = np.empty((len(X), len(cameras)))
    vis = np.empty((len(X), len(cameras)), dtype=np.int64)
    if kernel == "numba":
        stack = images if isinstance(images, np.ndarray) and images.ndim == 3 and images.dtype == np.float32 \
            else stack_images(images)
        if stack is not None:
            mom = _numba_moments(tables, stack, cameras, X)
            _finish_numba(mom.reshape(-1, N_MOMENTS), tables.n_pixels, float(min_visible), bool(detrend),
                          F.reshape(-1))
            return Evaluation(F=F, n_visible=mom[:, :, 0].astype(np.int64), warps=len(X) * len(cameras))
    M = None if kernel == "numba" else model_texture(tables, X[:, : tables.n_params])
    for k, (img, cam) in enumerate(zip(images, cameras, strict=True)):
        F[:, k], vis[:, k] = camera_errors(tables, img, cam, X, min_visible, kernel, M, detrend)
    return Evaluation(F=F, n_visible=vis, warps=len(X) * len(cameras))


def reference_errors(model, image, camera: Camera, X, min_visible: float = 0.15,
                     detrend: bool = True) -> np.ndarray:
    """The plain definition, through the model's own methods, for tests: X (n, n_C + 6[+1]) -> (n,).

    Per chromosome: shape, pose, project, warp (W @ landmarks, bilinear), mask by the model's
    visible triangles and the image border, normalise both textures over the mask (``detrend``:
    the least-squares residual of the plane a + b·x + c·y in the reference frame's standardised
    pixel positions, else the deviation from the mean) and scale them to unit variance, RMS difference.
    """
    from ..aam.reference import bilinear

    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    n_c = int(model.n_params)
    img = _prepare_image(image)
    pxy = np.asarray(model.ref.pixel_xy, dtype=np.float64)
    pxy = (pxy - pxy.mean(axis=0)) / np.maximum(pxy.std(axis=0), 1e-12)
    basis = np.column_stack([np.ones(len(pxy)), pxy]) if detrend else np.ones((len(pxy), 1))
    out = np.empty(len(X))
    for i, x in enumerate(X):
        C, P = x[:n_c], x[n_c:n_c + N_POSE]
        world = model.pose(model.shape(C), P)
        if x.size > n_c + N_POSE:
            world = world + np.array([0.0, 0.0, x[n_c + N_POSE]])
        uv, depth = camera.project(world)
        tri_vis = model.visible_triangles(world, camera) & np.all(depth[model.ref.triangles] > 1e-6, axis=1)
        pos = model.ref.W @ uv
        g, valid = bilinear(img, pos)
        mask = valid & tri_vis[model.ref.pixel_tri]
        frac = mask.sum() / model.ref.n_pixels
        if frac < min_visible:
            out[i] = PENALTY + (min_visible - frac) / min_visible
            continue
        B = basis[mask]
        gi = g[mask].astype(np.float64)
        mi = model.texture(C)[mask].astype(np.float64)
        rg = gi - B @ np.linalg.lstsq(B, gi, rcond=None)[0]
        rm = mi - B @ np.linalg.lstsq(B, mi, rcond=None)[0]
        if rg.std() <= 1e-9 * max(gi.std(), 1.0) or rm.std() <= 1e-9 * max(mi.std(), 1.0):
            out[i] = np.sqrt(frac * 2.0 + (1 - frac) * HIDDEN_COST)  # flat: correlates with nothing
            continue
        zi = rg / rg.std()
        zm = rm / rm.std()
        out[i] = np.sqrt((np.sum((zi - zm) ** 2) + (model.ref.n_pixels - mask.sum()) * HIDDEN_COST)
                         / model.ref.n_pixels)
    return out
