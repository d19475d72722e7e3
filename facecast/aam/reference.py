"""The AAM reference frame: the mean shape in a size x size image, one fixed triangulation and the
per-pixel warp tables (triangle index, barycentric weights), computed once per model.

Reference-frame coordinates are image-like: x right, y DOWN, pixel centres at integers (the top
left pixel's centre is (0, 0)). The model frame has y up, so building the frame flips y.

A piecewise-affine warp keeps barycentric coordinates, so the image position that reference pixel
``p`` samples for landmarks ``L`` (68, 2) is ``sum_j bary[p, j] * L[triangles[pixel_tri[p], j]]``,
i.e. ``W @ L`` with the (n_px, 68) matrix ``W``; that one product is what a fitting kernel
vectorises over a population.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.spatial import Delaunay

from ..errors import DataError

# A pixel centre counts as inside a triangle when no barycentric weight is below -EDGE_EPS; ties
# on shared edges go to the triangle listed first.
EDGE_EPS = 1e-9
MIN_SIZE, MAX_SIZE = 8, 1024


@dataclass(frozen=True, eq=False)
class ReferenceFrame:
    """size: frame width = height in pixels; shape_xy: (68, 2) mean shape in frame pixels (y down);
    triangles: (n_tri, 3) int vertex indices, ordered counter-clockwise in the model's y-up x, y
    plane (so a frontal face's normals point to +z, towards the camera); mask: (size, size) bool;
    pixel_xy: (n_px, 2) float64 x, y of each masked pixel in row-major order; pixel_tri: (n_px,)
    int; bary: (n_px, 3) float64; W: (n_px, 68) float64 dense with ``W @ L`` the sample positions;
    W_csr: the same matrix as a scipy CSR matrix (faster for one shape); pixel_vertices: (n_px, 3)
    ``triangles[pixel_tri]``; scale, offset: model x, y -> frame
    ``(x * scale + offset[0], -y * scale + offset[1])``.
    """

    size: int
    shape_xy: np.ndarray
    triangles: np.ndarray
    mask: np.ndarray
    pixel_xy: np.ndarray
    pixel_tri: np.ndarray
    bary: np.ndarray
    W: np.ndarray
    W_csr: sparse.csr_matrix
    pixel_vertices: np.ndarray
    scale: float
    offset: np.ndarray

    @classmethod
    def build(cls, mean_shape_xy: np.ndarray, size: int = 64, margin: float = 1.0,
              sliver_deg: float = 5.0) -> ReferenceFrame:
        """mean_shape_xy: (n_points, 2) model-frame x, y (y up) -> the frame, Delaunay-triangulated.

        The shape is scaled uniformly so its bounding box fits the frame with ``margin`` pixels
        to spare on the longer side, and centred. Slivers on the rim of the triangulation (a
        triangle with an outside edge and an angle under ``sliver_deg``, e.g. spanning the two
        brow arches) are peeled off, repeatedly; they cover no face and warp badly.
        """
        xy = np.asarray(mean_shape_xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 3 or not np.all(np.isfinite(xy)):
            raise DataError(f"the mean shape must be a finite (n_points, 2) array, got {xy.shape}")
        size = int(size)
        if not MIN_SIZE <= size <= MAX_SIZE:
            raise DataError(f"the reference frame must be {MIN_SIZE} to {MAX_SIZE} pixels wide, got {size}")
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        extent = float(np.max(hi - lo))
        if extent <= 0:
            raise DataError("the mean shape has no extent; all landmarks coincide")
        scale = (size - 1 - 2.0 * margin) / extent
        centre = (lo + hi) / 2.0
        c = (size - 1) / 2.0
        offset = np.array([c - centre[0] * scale, c + centre[1] * scale])
        frame_xy = np.stack([xy[:, 0] * scale + offset[0], -xy[:, 1] * scale + offset[1]], axis=1)
        tri = _peel_slivers(frame_xy, Delaunay(frame_xy).simplices.astype(np.int64), sliver_deg)
        return cls.from_triangles(frame_xy, tri, size, scale=scale, offset=offset)

    @classmethod
    def from_triangles(cls, shape_xy: np.ndarray, triangles: np.ndarray, size: int,
                       scale: float = 1.0, offset: np.ndarray | None = None) -> ReferenceFrame:
        """The frame for given frame coordinates (n_points, 2, y down) and triangles (n_tri, 3).

        Drops degenerate (zero-area) triangles, orients the rest and computes the warp tables.
        """
        shape_xy = np.array(shape_xy, dtype=np.float64)
        tri = np.array(triangles, dtype=np.int64).reshape(-1, 3)
        n_points = shape_xy.shape[0]
        if not MIN_SIZE <= int(size) <= MAX_SIZE:
            raise DataError(f"the reference frame must be {MIN_SIZE} to {MAX_SIZE} pixels wide, got {size}")
        if tri.size == 0 or tri.min() < 0 or tri.max() >= n_points:
            raise DataError("triangle indices must refer to the shape's landmarks")
        a, b, cc = shape_xy[tri[:, 0]], shape_xy[tri[:, 1]], shape_xy[tri[:, 2]]
        cross = (b[:, 0] - a[:, 0]) * (cc[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (cc[:, 0] - a[:, 0])
        keep = np.abs(cross) > 1e-9 * max(1.0, float(np.max(np.abs(cross))))
        tri = tri[keep]
        cross = cross[keep]
        # In y-down frame coordinates a negative cross product is counter-clockwise in y-up.
        flip = cross > 0
        tri[flip] = tri[flip][:, [0, 2, 1]]
        pixel_tri_grid, bary_grid = _locate(shape_xy, tri, size)
        mask = pixel_tri_grid >= 0
        rows, cols = np.nonzero(mask)
        pixel_xy = np.stack([cols, rows], axis=1).astype(np.float64)
        pixel_tri = pixel_tri_grid[rows, cols]
        bary = bary_grid[rows, cols]
        W = np.zeros((pixel_xy.shape[0], n_points))
        np.add.at(W, (np.repeat(np.arange(pixel_xy.shape[0]), 3), tri[pixel_tri].reshape(-1)),
                  bary.reshape(-1))
        pixel_vertices = tri[pixel_tri]
        off = np.array([0.0, 0.0] if offset is None else offset, dtype=np.float64)
        for arr in (shape_xy, tri, mask, pixel_xy, pixel_tri, bary, W, pixel_vertices, off):
            arr.setflags(write=False)
        return cls(size=int(size), shape_xy=shape_xy, triangles=tri, mask=mask, pixel_xy=pixel_xy,
                   pixel_tri=pixel_tri, bary=bary, W=W, W_csr=sparse.csr_matrix(W),
                   pixel_vertices=pixel_vertices, scale=float(scale), offset=off)

    @property
    def n_pixels(self) -> int:
        return int(self.pixel_xy.shape[0])

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def sample_positions(self, landmarks2d: np.ndarray) -> np.ndarray:
        """landmarks2d (..., 68, 2) image pixels -> (..., n_px, 2) image positions to sample."""
        lm = np.asarray(landmarks2d, dtype=np.float64)
        if lm.ndim == 2:
            return np.asarray(self.W_csr @ lm)
        return self.W @ lm


def _min_angles(xy: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Smallest interior angle in degrees of each triangle: (n_tri,)."""
    p = xy[tri]
    out = np.full(tri.shape[0], 180.0)
    for i in range(3):
        u = p[:, (i + 1) % 3] - p[:, i]
        v = p[:, (i + 2) % 3] - p[:, i]
        cos = np.sum(u * v, axis=1) / np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1),
                                                  1e-300)
        out = np.minimum(out, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return out


def _peel_slivers(xy: np.ndarray, tri: np.ndarray, sliver_deg: float) -> np.ndarray:
    """Repeatedly drop rim triangles (one edge used by no other triangle) thinner than sliver_deg."""
    tri = np.asarray(tri)
    while tri.shape[0] > 1:
        edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
        _, inverse, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
        on_rim = (counts[inverse.reshape(3, -1)] == 1).any(axis=0)
        thin = on_rim & (_min_angles(xy, tri) < sliver_deg)
        if not thin.any():
            break
        worst = np.argmin(np.where(thin, _min_angles(xy, tri), np.inf))
        tri = np.delete(tri, worst, axis=0)
    return tri


def barycentric(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Barycentric weights of points (n, 2) in triangles corners (m, 3, 2) -> (n, m, 3)."""
    a = corners[:, 0]
    e1 = corners[:, 1] - a
    e2 = corners[:, 2] - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    d = points[:, None, :] - a[None]
    l1 = (d[..., 0] * e2[:, 1] - d[..., 1] * e2[:, 0]) / det
    l2 = (e1[:, 0] * d[..., 1] - e1[:, 1] * d[..., 0]) / det
    return np.stack([1.0 - l1 - l2, l1, l2], axis=-1)


def _locate(shape_xy: np.ndarray, tri: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """For every pixel centre of the grid: first triangle containing it (-1 if none) and weights."""
    ys, xs = np.mgrid[0:size, 0:size]
    pts = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    corners = shape_xy[tri]
    pixel_tri = np.full(pts.shape[0], -1, dtype=np.int64)
    bary = np.zeros((pts.shape[0], 3))
    chunk = 4096  # bounds the (chunk, n_tri, 3) temporary for large frames
    for start in range(0, pts.shape[0], chunk):
        sl = slice(start, start + chunk)
        lam = barycentric(pts[sl], corners)
        inside = np.all(lam >= -EDGE_EPS, axis=-1)
        any_in = inside.any(axis=1)
        first = np.argmax(inside, axis=1)
        pixel_tri[sl] = np.where(any_in, first, -1)
        picked = lam[np.arange(lam.shape[0]), first]
        bary[sl] = np.where(any_in[:, None], picked, 0.0)
    return pixel_tri.reshape(size, size), bary.reshape(size, size, 3)


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, 3) BGR (OpenCV order) or (H, W, 4) BGRA -> (H, W) float32 luminance."""
    img = np.asarray(image)
    if img.ndim == 2:
        return img.astype(np.float32, copy=False)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        weights = np.array([0.114, 0.587, 0.299], dtype=np.float32)  # B, G, R
        return img[..., :3].astype(np.float32) @ weights
    if img.ndim == 3 and img.shape[2] == 1:
        return img[..., 0].astype(np.float32)
    raise DataError(f"an image must be (H, W) or (H, W, 3), got shape {img.shape}")


def bilinear(image: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample image (H, W) or (H, W, C) at positions xy (..., 2) -> (values (...[, C]) float32, valid
    (...) bool). Positions outside [0, W-1] x [0, H-1] give 0 and valid False."""
    img = np.asarray(image)
    h, w = img.shape[:2]
    x = xy[..., 0]
    y = xy[..., 1]
    valid = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1) & np.isfinite(x) & np.isfinite(y)
    xc = np.clip(np.nan_to_num(x), 0, w - 1)
    yc = np.clip(np.nan_to_num(y), 0, h - 1)
    x0 = np.minimum(xc.astype(np.intp), max(w - 2, 0))
    y0 = np.minimum(yc.astype(np.intp), max(h - 2, 0))
    fx = (xc - x0).astype(np.float32)
    fy = (yc - y0).astype(np.float32)
    dx = 1 if w > 1 else 0
    dy = w if h > 1 else 0
    flat = img.reshape((h * w,) + img.shape[2:])
    i00 = y0 * w + x0
    if img.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    v00 = flat[i00].astype(np.float32)
    v01 = flat[i00 + dx].astype(np.float32)
    v10 = flat[i00 + dy].astype(np.float32)
    v11 = flat[i00 + dy + dx].astype(np.float32)
    out = v00 + (v01 - v00) * fx
    out += ((v10 + (v11 - v10) * fx) - out) * fy
    vmask = valid[..., None] if img.ndim == 3 else valid
    return np.where(vmask, out, np.float32(0.0)).astype(np.float32), valid


def warp_image(image: np.ndarray, landmarks2d: np.ndarray, ref: ReferenceFrame,
               return_valid: bool = False):
    """Piecewise-affine warp of the face in ``image`` onto the reference frame.

    image: (H, W) or (H, W, C) uint8 or float; landmarks2d: (..., 68, 2) image pixels ->
    texture (..., n_px) or (..., n_px, C) float32 (bilinear; positions outside the image give 0).
    With ``return_valid`` also returns (..., n_px) bool, False where the position fell outside.
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise DataError(f"an image must be (H, W) or (H, W, C), got shape {img.shape}")
    values, valid = bilinear(img, ref.sample_positions(landmarks2d))
    return (values, valid) if return_valid else values


def texture_to_image(texture: np.ndarray, ref: ReferenceFrame, background: float = 0) -> np.ndarray:
    """texture (n_px,) or (n_px, C) -> (size, size) or (size, size, C) float32 frame image."""
    tex = np.asarray(texture, dtype=np.float32)
    shape = (ref.size, ref.size) + tex.shape[1:]
    out = np.full(shape, background, dtype=np.float32)
    out[ref.mask] = tex
    return out


def photometric_normalise(g: np.ndarray) -> np.ndarray:
    """Zero mean, unit variance per texture: (..., n_px) -> (..., n_px) float32.

    A flat texture (no variance) becomes all zeros.
    """
    g = np.asarray(g, dtype=np.float32)
    mu = g.mean(axis=-1, keepdims=True)
    centred = g - mu
    sd = np.sqrt(np.mean(centred * centred, axis=-1, keepdims=True))
    return np.where(sd > 1e-12, centred / np.where(sd > 1e-12, sd, 1.0), 0.0).astype(np.float32)


def render_texture(texture: np.ndarray, landmarks2d: np.ndarray, ref: ReferenceFrame,
                   out_shape: tuple[int, int], tri_visible: np.ndarray | None = None,
                   tri_depth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The inverse warp: paint a reference texture onto an image through landmarks (68, 2).

    texture: (n_px,) or (n_px, C); out_shape: (H, W). Only triangles with ``tri_visible`` (n_tri,)
    are drawn; with ``tri_depth`` (n_tri,) (larger = nearer the viewer) nearer triangles win where
    they overlap. Returns (image (H, W[, C]) float32, covered (H, W) bool). Each image pixel takes
    the reference texture at its barycentric position, bilinear, renormalised by the mask so the
    frame's border does not darken it.
    """
    lm = np.asarray(landmarks2d, dtype=np.float64)
    h, w = int(out_shape[0]), int(out_shape[1])
    tex = np.asarray(texture, dtype=np.float32)
    tex_img = texture_to_image(tex, ref)
    mask_img = ref.mask.astype(np.float32)
    out = np.zeros((h, w) + tex.shape[1:], dtype=np.float32)
    covered = np.zeros((h, w), dtype=bool)
    n_tri = ref.n_triangles
    order = np.arange(n_tri)
    if tri_depth is not None:
        order = np.argsort(np.asarray(tri_depth), kind="stable")  # far first, near painted last
    vis = np.ones(n_tri, dtype=bool) if tri_visible is None else np.asarray(tri_visible, dtype=bool)
    for t in order:
        if not vis[t]:
            continue
        corners = lm[ref.triangles[t]]
        x_lo = max(int(np.floor(corners[:, 0].min())), 0)
        x_hi = min(int(np.ceil(corners[:, 0].max())), w - 1)
        y_lo = max(int(np.floor(corners[:, 1].min())), 0)
        y_hi = min(int(np.ceil(corners[:, 1].max())), h - 1)
        if x_lo > x_hi or y_lo > y_hi:
            continue
        ys, xs = np.mgrid[y_lo:y_hi + 1, x_lo:x_hi + 1]
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = barycentric(pts, corners[None])[:, 0]
        inside = np.all(lam >= -EDGE_EPS, axis=1)
        if not inside.any():
            continue
        lam = lam[inside]
        src = lam @ ref.shape_xy[ref.triangles[t]]
        val, _ = bilinear(tex_img, src)
        wgt, _ = bilinear(mask_img, src)
        wgt = np.maximum(wgt, 1e-6)
        val = val / (wgt[:, None] if val.ndim == 2 else wgt)
        px, py = xs.ravel()[inside], ys.ravel()[inside]
        out[py, px] = val
        covered[py, px] = True
    return out, covered
