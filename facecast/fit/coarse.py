"""A coarse stereo search for the generic fit's starting pose: the model's mean face drawn at a few
yaws, matched in every camera's (high-passed, downsampled) image by normalised cross-correlation,
the cameras' scores averaged over hypotheses of the face centroid's 3D position (the rig is
calibrated, so one 3D position gives every camera's face position).

The depth prior: heads turn about the neck, so by default the face centroid sits
``geometry.PIVOT_BEHIND_FACE`` in front of a pivot on the plane z = 0, i.e. at
z = PIVOT_BEHIND_FACE·cos(yaw)·cos(pitch); ``depths`` searches given centroid depths instead (with two
or more cameras the stereo views tell them apart). The templates are drawn the same way, the pivot at
the rig's aim point.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..aam.reference import render_texture
from ..errors import UsageError
from ..geometry import PIVOT_BEHIND_FACE, Camera, euler_to_matrix

COARSE_YAWS = tuple(np.radians(np.arange(-90.0, 91.0, 15.0)))
COARSE_PITCHES = tuple(np.radians([-15.0, 0.0, 15.0]))
COARSE_SCALES = (0.92, 1.0, 1.08)
HIGHPASS_SIGMA_SEARCH_PX = 3.0  # pixels at the search's resolution: removes shading, keeps eyes, brows, mouth
GRID_STEP = 0.004  # metres between position hypotheses
# The yaw-first coarse search (see coarse_candidates) keeps this many yaws. On the generic yaw sweep it kept
# the stereo (MOAAM) accuracy and cost single-camera (SOAAM) frames some, so the fitter uses it with two or
# more cameras only (STEREO_KEEP_YAWS).
KEEP_YAWS = None
STEREO_KEEP_YAWS = 5
# A soft prior that the head turns about a pivot near the rig's aim point (the world origin): each
# hypothesis' score loses PIVOT_PRIOR_WEIGHT x (pivot distance from the aim axis / PIVOT_PRIOR_RADIUS)^2.
# At profile views the mean-face template also matches the far side of the head, placing a face turned
# the wrong way with its pivot 15 cm or more off the axis; the prior weighs against those. 0 turns it off.
PIVOT_PRIOR_WEIGHT = 0.15
PIVOT_PRIOR_RADIUS = 0.1


@dataclass(frozen=True)
class CoarsePose:
    """The best hypothesis: centroid (x, y, z) of the face in metres (world), yaw and pitch radians,
    score (mean normalised correlation over the cameras, -1..1); pose: the chromosome's pose genes
    [θx, θy, θz, tx, ty, s, tz] (7,) that put the mean face there."""

    centroid: tuple[float, float, float]
    yaw: float
    pitch: float
    score: float
    pose: tuple[float, ...]


def face_offset(yaw: float, pitch: float = 0.0, pivot_behind: float = PIVOT_BEHIND_FACE) -> np.ndarray:
    """(3,) world offset from the head's pivot to the face centroid at this yaw and pitch (no roll)."""
    return euler_to_matrix(float(pitch), float(yaw), 0.0) @ np.array([0.0, 0.0, pivot_behind])


def highpass(image: np.ndarray, downsample: int) -> np.ndarray:
    """(H, W) -> (H/d, W/d) float32: area-downsampled, minus its Gaussian blur (shading removed)."""
    img = np.asarray(image, dtype=np.float32)
    if downsample > 1:
        img = cv2.resize(img, (img.shape[1] // downsample, img.shape[0] // downsample),
                         interpolation=cv2.INTER_AREA)
    return img - cv2.GaussianBlur(img, (0, 0), HIGHPASS_SIGMA_SEARCH_PX)


def _template(model, tables, camera: Camera, yaw: float, pitch: float, scale: float, downsample: int):
    """The mean face at ``yaw`` and ``pitch`` in front of a pivot at the origin, seen by ``camera``,
    high-passed: (template (h, w) float32, centroid pixel (2,) at full resolution, top-left (2,) of the
    crop at the search resolution), or None when the face is not in the image."""
    offset = face_offset(yaw, pitch)
    shape = np.asarray(tables.shape_mean, dtype=np.float64)
    world = scale * shape @ euler_to_matrix(float(pitch), float(yaw), 0.0).T + offset
    uv, depth = camera.project(world)
    if np.any(depth <= 1e-6):
        return None
    visible = model.visible_triangles(world, camera)
    tri_depth = -depth[model.ref.triangles].mean(axis=1)
    tex = np.asarray(model.texture(np.zeros(int(model.n_params))), dtype=np.float32)
    painted, covered = render_texture(tex, uv, model.ref, (camera.height, camera.width), visible, tri_depth)
    if covered.sum() < 50:
        return None
    fill = float(painted[covered].mean())
    img = np.where(covered, painted, fill).astype(np.float32)
    hp = highpass(img, downsample)
    cov = cv2.resize(covered.astype(np.uint8), (hp.shape[1], hp.shape[0]), interpolation=cv2.INTER_NEAREST)
    ys, xs = np.nonzero(cov)
    if ys.size == 0:
        return None
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    tpl = np.where(cov[y0:y1, x0:x1] > 0, hp[y0:y1, x0:x1], 0.0).astype(np.float32)
    if tpl.std() <= 1e-6:
        return None
    centroid, _ = camera.project(offset[None])
    return tpl, centroid[0], np.array([x0, y0], dtype=np.float64)


_CACHE: dict = {}


def _templates(model, tables, cameras: Sequence[Camera], angles, downsample: int):
    key = (id(model), id(tables), downsample, tuple(angles),
           tuple(np.concatenate([c.K.ravel(), c.R.ravel(), c.t.ravel(), [c.width, c.height]]).tobytes()
                 for c in cameras))
    if key not in _CACHE:
        if len(_CACHE) > 16:
            _CACHE.clear()
        _CACHE[key] = (model, tables, [[_template(model, tables, cam, y, p, sc, downsample)
                                        for y, p, sc in angles] for cam in cameras])
    return _CACHE[key][2]


_HYPO: dict = {}


def _hypotheses(cameras, tpls, angles, grid: np.ndarray, depths, downsample: int, map_shapes):
    """A function j -> (points (n_h, 3), per camera None (no usable template) or (flat (n_h,) int64 index
    into the correlation map, ok (n_h,) bool, the hypothesis lands on the map), the squared distance (n_h,)
    of each hypothesis' head pivot from the aim axis), cached per rig, templates, grid and image sizes."""
    key = (id(tpls), grid.shape, float(grid[0, 0]), float(grid[-1, 1]), downsample, tuple(map_shapes),
           None if depths is None else tuple(float(z) for z in depths))
    hit = _HYPO.get(key)
    if hit is None or hit[0] is not tpls:
        if len(_HYPO) > 16:
            _HYPO.clear()
        hit = (tpls, {}, {})
        _HYPO[key] = hit
    _, per_angle, projected = hit

    def get(j):
        if j in per_angle:
            return per_angle[j]
        yaw, pitch, _ = angles[j]
        zs = (float(face_offset(yaw, pitch)[2]),) if depths is None else tuple(float(z) for z in depths)
        if zs not in projected:
            pts = np.vstack([np.column_stack([grid, np.full(len(grid), z)]) for z in zs])  # (n_h, 3)
            projected[zs] = (pts, [cam.project(pts) for cam in cameras])
        points, proj = projected[zs]
        per_cam = []
        for k in range(len(cameras)):
            t = tpls[k][j]
            hs, ws = map_shapes[k]
            if t is None or t[0].shape[0] >= hs or t[0].shape[1] >= ws:
                per_cam.append(None)
                continue
            tpl, c0, tl0 = t
            rh, rw = hs - tpl.shape[0] + 1, ws - tpl.shape[1] + 1  # the correlation map's size
            uv, depth = proj[k]
            loc = tl0 + (uv - c0) / downsample  # the crop's top-left for each hypothesis
            ix = np.round(loc[:, 0]).astype(np.int64)
            iy = np.round(loc[:, 1]).astype(np.int64)
            ok = (depth > 1e-6) & (ix >= 0) & (iy >= 0) & (ix < rw) & (iy < rh)
            per_cam.append((np.where(ok, iy * rw + ix, 0), ok))
        pivot = points[:, :2] - face_offset(yaw, pitch)[:2]
        per_angle[j] = (points, per_cam, (pivot ** 2).sum(axis=1))
        return per_angle[j]

    return get


def coarse_search(model, tables, images: Sequence[np.ndarray], cameras: Sequence[Camera], **kw) -> CoarsePose:
    """The best (centroid, yaw) hypothesis for images (H, W) seen by calibrated cameras; see the
    module docstring and :func:`coarse_candidates` for the keywords."""
    return coarse_candidates(model, tables, images, cameras, n_best=1, **kw)[0]


def coarse_candidates(model, tables, images: Sequence[np.ndarray], cameras: Sequence[Camera], *,
                      n_best: int = 3, yaws=COARSE_YAWS, pitches=COARSE_PITCHES, scales=COARSE_SCALES,
                      depths=None,
                      downsample: int = 2, grid_step: float = GRID_STEP, margin: float = 0.05,
                      keep_yaws: int | None = KEEP_YAWS, pivot_prior: float | None = None
                      ) -> list[CoarsePose]:
    """The ``n_best`` best hypotheses, best first, each the best position for its own yaw and pitch
    (so they differ in angles). ``depths``: None for the pivot prior, else a sequence of centroid
    depths (world z, metres) to search. Pure and deterministic; costs no warps (one correlation map
    per camera and angle pair). ``keep_yaws``: search every yaw at the middle pitch and scale first,
    then all pitches and scales only at the ``keep_yaws`` best yaws (about a third of the correlation
    maps for the defaults); None: every combination. ``pivot_prior``: the weight of the pivot prior
    (None: PIVOT_PRIOR_WEIGHT)."""
    pivot_prior = PIVOT_PRIOR_WEIGHT if pivot_prior is None else float(pivot_prior)
    cameras = list(cameras)
    if len(images) != len(cameras) or not cameras:
        raise UsageError(f"give one image per camera: {len(images)} images for {len(cameras)} cameras")
    hps = [highpass(im, downsample) for im in images]
    angles = [(float(y), float(p), float(sc)) for y in yaws for p in pitches for sc in scales]
    tpls = _templates(model, tables, cameras, angles, downsample)
    corners = []  # the plane z = 0's part that the cameras see (their union, less a margin)
    for cam in cameras:
        mx, my = margin * cam.width, margin * cam.height
        px = np.array([[mx, my], [cam.width - 1 - mx, my], [mx, cam.height - 1 - my],
                       [cam.width - 1 - mx, cam.height - 1 - my]])
        corners.append(cam.pixel_to_plane(px))
    corners = np.vstack(corners)
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    gx = np.arange(lo[0], hi[0] + 1e-9, grid_step)
    gy = np.arange(lo[1], hi[1] + 1e-9, grid_step)
    GX, GY = np.meshgrid(gx, gy)
    grid = np.column_stack([GX.ravel(), GY.ravel()])
    # Where each hypothesis lands in each camera's correlation map depends on the rig, the templates and
    # the grid only: computed once per angle and kept with the templates (the image only gives the map).
    hypo = _hypotheses(cameras, tpls, angles, grid, depths, downsample, [hp.shape for hp in hps])

    def score(j):
        yaw, pitch, scale = angles[j]
        points, per_cam, pivot_sq = hypo(j)
        total = np.zeros(len(points))
        if pivot_prior > 0:
            total -= (pivot_prior * len(cameras) / PIVOT_PRIOR_RADIUS ** 2) * pivot_sq
        n_used = 0
        for k in range(len(cameras)):
            if per_cam[k] is None:
                continue
            n_used += 1
            flat, ok = per_cam[k]
            res = cv2.matchTemplate(hps[k], tpls[k][j][0], cv2.TM_CCOEFF_NORMED)
            total += np.where(ok, res.ravel()[flat], -1.0)
        if n_used == 0:
            return None
        i = int(np.argmax(total))
        c = points[i]
        return CoarsePose(centroid=(float(c[0]), float(c[1]), float(c[2])), yaw=yaw, pitch=pitch,
                          score=float(total[i] / len(cameras)),
                          pose=(pitch, yaw, 0.0, float(c[0]), float(c[1]), scale, float(c[2])))

    scored: dict = {}
    if keep_yaws is None or keep_yaws >= len(yaws):
        todo = range(len(angles))
    else:  # the yaws first, at the middle pitch and scale; then every pitch and scale at the best few
        mid_p = float(pitches[int(np.argmin(np.abs(np.asarray(pitches, dtype=np.float64))))])
        mid_s = float(scales[int(np.argmin(np.abs(np.asarray(scales, dtype=np.float64) - 1.0)))])
        for j, (_, pitch, scale) in enumerate(angles):
            if pitch == mid_p and scale == mid_s:
                scored[j] = score(j)
        ranked = sorted((f for f in scored.values() if f is not None), key=lambda f: -f.score)
        best_yaws = {f.yaw for f in ranked[:max(int(keep_yaws), 1)]}
        todo = [j for j, a in enumerate(angles) if a[0] in best_yaws and j not in scored]
    for j in todo:
        scored[j] = score(j)
    found = [scored[j] for j in sorted(scored) if scored[j] is not None]
    if not found:
        raise UsageError("the coarse search found no camera that sees a face-sized region; check the cameras")
    found.sort(key=lambda f: -f.score)
    return found[:max(int(n_best), 1)]
