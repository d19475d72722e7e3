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

The default ("numba") kernel evaluates a population in all cameras in one call: the population's model
textures are one matrix product, shared by the cameras; a visible triangle whose warped pixel box lies
inside the image adds its precomputed mask moments and samples without bounds checks; each triangle's
pixels go through two short loops that run on vector registers (positions and bilinear weights, then
the image reads and the sums); the errors are finished in compiled code (the compiled kernels are in
:mod:`facecast.fit.kernels`). "numba-v1", the first fused kernel (one scalar pass per pixel), gives the
same values within 1e-10 relative and is kept to compare against. The numpy kernel (and
:func:`reference_errors`, a plain loop through the model) are the references they are tested against.
:func:`subsample_tables` gives a sparser pixel grid for cheaper warps (tracking).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from ..errors import DataError, UsageError
from ..geometry import Camera, euler_to_matrix_batch
from .kernels import (
    HIDDEN_COST,
    PENALTY,
    finish_numba,
    population_numba,
    population_numba_v1,
    pose_points_nb,
    visible_nb,
)

N_POSE = 6
KERNELS = ("numba", "numpy", "remap", "numba-v1")
_FUSED = ("numba", "numba-v1")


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
    its pixels' shading coordinates, the moments that depend on the mask alone; soa: (4, n_px) the rows
    [x, y, shade x, shade y] of pixel_xy and shade_xy, the rows the fused kernel reads.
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
    soa: np.ndarray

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
                      shade_xy=np.ascontiguousarray(shade_xy), tri_bbox=tri_bbox, tri_moments=tri_moments,
                      soa=_soa(pxy, shade_xy))
        for a in arrays.values():
            a.setflags(write=False)
        return cls(n_params=n_c, n_pixels=int(ref.n_pixels), **arrays)


def _soa(pxy: np.ndarray, shade_xy: np.ndarray) -> np.ndarray:
    """(4, n_px) float64 rows [x, y, shade x, shade y]."""
    return np.ascontiguousarray(np.vstack([pxy.T, shade_xy.T]), dtype=np.float64)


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
                  tri_bbox=tri_bbox, tri_moments=tri_moments, soa=_soa(pxy, shade_xy))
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
    """``s·R@x + [tx, ty, tz]``: shapes (n, 68, 3), P (n, 6) or (n, 7) -> world points (n, 68, 3).

    Compiled, the same arithmetic in the same order as :func:`pose_points_reference` (bit for bit)."""
    shapes = np.ascontiguousarray(shapes, dtype=np.float64)
    P = np.ascontiguousarray(P, dtype=np.float64)
    if shapes.ndim != 3 or shapes.shape[2] != 3 or P.ndim != 2 or len(P) != len(shapes) \
            or P.shape[1] not in (N_POSE, N_POSE + 1):
        raise UsageError(f"pose_points expects shapes (n, k, 3) and poses (n, 6 or 7), got {shapes.shape} "
                         f"and {P.shape}")
    out = np.empty_like(shapes)
    pose_points_nb(shapes, P, out)
    return out


def pose_points_reference(shapes: np.ndarray, P: np.ndarray) -> np.ndarray:
    """:func:`pose_points` in numpy (the reference in tests)."""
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
    visible when it faces the camera centre and all its corners are in front of the camera. The
    triangles' test is compiled, the same arithmetic as :func:`geometry_reference` (bit for bit).
    """
    C, P = split(X, tables.n_params)
    shapes = tables.shape_mean + np.tensordot(C, tables.shape_basis, axes=1)
    world = pose_points(shapes, P)
    uv, depth = camera.project(world)
    vis = np.empty((len(world), len(tables.triangles)), dtype=np.bool_)
    visible_nb(world, np.ascontiguousarray(depth), tables.triangles,
                np.ascontiguousarray(camera.center, dtype=np.float64), vis)
    return uv, vis


def geometry_reference(tables: KernelTables, X: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """:func:`geometry` in numpy (the reference in tests)."""
    C, P = split(X, tables.n_params)
    shapes = tables.shape_mean + np.tensordot(C, tables.shape_basis, axes=1)
    world = pose_points_reference(shapes, P)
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


def moments_to_errors(mom: np.ndarray, n_px: int, min_visible: float, detrend: bool) -> np.ndarray:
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

    kernel: "numba" (default, the fused kernel), "numpy" (vectorised reference), "remap" (cv2.remap
    for the sampling, numpy for the rest) or "numba-v1" (the first fused kernel, kept to compare
    against). ``M`` (n, n_px) may pass precomputed model textures in the tables' pixel order (shared
    between cameras) to the numpy kernels; the fused kernels make their own.
    detrend: remove the best shading plane from both textures before comparing them (default; see
    :func:`moments_to_errors`), else z-score them (the paper's photometric normalisation).
    """
    if kernel not in KERNELS:
        raise UsageError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    img = _prepare_image(image)
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    if kernel in _FUSED:  # the fused kernels compute M themselves
        mom = np.ascontiguousarray(fused_moments(tables, img[None], [camera], X, kernel)[:, 0])
        err = np.empty(len(mom))
        finish_numba(mom, tables.n_pixels, float(min_visible), bool(detrend), err)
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
    return moments_to_errors(mom, tables.n_pixels, min_visible, detrend), mask.sum(axis=1).astype(np.int64)


def fused_moments(tables: KernelTables, images: np.ndarray, cameras: Sequence[Camera], X: np.ndarray,
                  kernel: str = "numba") -> np.ndarray:
    """The fused kernel's moments: images (n_cam, H, W) float32, X (n, d) -> (n, n_cam, N_MOMENTS).

    The population's model textures M(C) are one matrix product (:func:`model_texture`; the default kernel
    adds its mean as it reads), shared by the cameras. kernel: "numba" (:func:`kernels.population_numba`)
    or "numba-v1" (the first fused kernel)."""
    C, P = split(X, tables.n_params)
    n_cam = len(cameras)
    out = np.empty((len(X), n_cam, N_MOMENTS))
    lm = np.empty((n_cam, len(X), tables.shape_mean.shape[0], 2))
    Ks, Rs, ts, centres = _camera_arrays(tuple(cameras))
    C = np.ascontiguousarray(C)
    if images.shape[1] * images.shape[2] >= 2**31:
        raise DataError(f"images of {images.shape[1]}x{images.shape[2]} pixels are too large for the fused "
                        "kernels' 32-bit pixel indices")
    if kernel == "numba-v1":
        population_numba_v1(images, C, P, tables.shape_mean, tables.shape_basis, Ks, Rs, ts, centres,
                            model_texture(tables, C), tables.soa, tables.triangles, tables.tri_start,
                            tables.bary_affine, tables.tri_bbox, tables.tri_moments, out, lm)
        return out
    # model_texture's product; the kernel adds the mean as it reads (the same float32 sum)
    prod = np.asarray(C, dtype=np.float32) @ tables.tex_basis
    population_numba(images, C, P, tables.shape_mean, tables.shape_basis, Ks, Rs, ts, centres,
                     tables.tex_mean, prod, tables.soa, tables.triangles, tables.tri_start,
                     tables.bary_affine, tables.tri_bbox, tables.tri_moments, out, lm)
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
    if kernel in _FUSED:
        stack = images if isinstance(images, np.ndarray) and images.ndim == 3 and images.dtype == np.float32 \
            else stack_images(images)
        if stack is not None:
            mom = fused_moments(tables, stack, cameras, X, kernel)
            finish_numba(mom.reshape(-1, N_MOMENTS), tables.n_pixels, float(min_visible), bool(detrend),
                         F.reshape(-1))
            return Evaluation(F=F, n_visible=mom[:, :, 0].astype(np.int64), warps=len(X) * len(cameras))
    M = None if kernel in _FUSED else model_texture(tables, X[:, : tables.n_params])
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
