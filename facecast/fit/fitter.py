"""Fitting one (multi-camera) frame: MOAAM by NSGA-II with the MOO -> SOO switch, or SOAAM by the GA
(paper sec. 4), driven through the optimisers' ask/tell interface and counted in warps.

Chromosome ``[C..., P...]``: C within ±3σ of the model, P = [θx, θy, θz, tx, ty, s] (optionally a
7th gene, the head's depth tz) within a search box in the rig frame (see :func:`search_box`).

A generic fit (no prior) starts by default from :func:`facecast.fit.coarse.coarse_search`: the mean
face drawn at several yaws and pitches, matched in all cameras jointly, gives a pose (with tz from a
head turning about the neck), and the optimiser searches a small box around it. With two or more
cameras the coarse search tries every yaw first and all pitches and scales only at the best
``coarse.STEREO_KEEP_YAWS`` of them. The search compares
high-passed textures (:func:`highpass_tables`), which ignore the shading that a weak generic model
otherwise matches to any smooth skin or background. ``init="box"`` keeps the older start: uniform in
a box from a face detector (OpenCV's Haar cascade when the installed OpenCV ships it, else
:func:`locate_face`), else the whole image.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

from ..errors import UsageError
from ..geometry import Camera
from . import ga, nsga2
from .objective import KernelTables, evaluate, geometry, stack_images, subsample_tables
from .switch import YAW_GENE, decide

MODES = ("moaam", "soaam")
# Default pose ranges of the generic search (radians; scale relative to the model's life size).
PITCH_RANGE = np.radians(25.0)
YAW_RANGE = np.radians(90.0)  # the studio sweeps ±90°: profiles stay inside the box
ROLL_RANGE = np.radians(25.0)
SCALE_RANGE = (0.8, 1.25)
# The optional depth gene tz (metres along world z): where the face sits in front of / behind the rig's
# aim point. A head turning about the neck moves its face by several centimetres in depth.
DEPTH_RANGE = (-0.08, 0.12)
C_SIGMAS = 3.0
# Reproduction defaults for AAM fitting: more mutation than the textbook 1/d, the population is small
# compared with the search box.
FIT_OPS = ga.Operators(crossover_prob=0.9, mutation_prob=0.25, mutation_sigma=0.08)
# The mutation step shrinks geometrically from SIGMA_START to SIGMA_END (fractions of each gene's range)
# over the generations the budget allows: wide exploration first, precise landmarks at the end.
SIGMA_START, SIGMA_END = 0.15, 0.01
# The first population starts near the mean face: C ~ N(0, (INIT_C_SIGMAS·σ)^2), the pose uniform in the box.
INIT_C_SIGMAS = 0.5
INITS = ("coarse", "box")
# After the coarse search (init "coarse"): the search box's half-widths around its pose
# [θx, θy, θz, tx, ty, s, tz] and the spread of the seeded population (radians, metres, scale).
COARSE_BOX = (0.35, np.radians(20.0), 0.35, 0.025, 0.025, 0.2, 0.025)
COARSE_SEED = (0.08, np.radians(7.0), 0.08, 0.006, 0.006, 0.05, 0.006)
# The coarse search's best few yaws are each probed with COARSE_PROBES chromosomes (counted warps);
# the fit goes on around the best probe.
# Generic fits compare high-passed textures (see highpass_tables): the Gaussian's sigma in reference-frame
# pixels (about 1 cm on a life-size face for the default 64-pixel frame).
HIGHPASS_SIGMA = 4.5
COARSE_CANDIDATES = 1  # 3 (the search objective choosing among them) measured worse
COARSE_PROBES = 16


@dataclass(frozen=True, eq=False)
class SearchBox:
    """Bounds of the chromosome: low, high (n_C + 6,) or (n_C + 7,) with the depth gene."""

    low: np.ndarray
    high: np.ndarray

    def __post_init__(self) -> None:
        low, high = ga.check_bounds(self.low, self.high)
        for a in (low, high):
            a.setflags(write=False)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    def around(self, x: np.ndarray, half_width: np.ndarray) -> SearchBox:
        """A box of ``half_width`` (d,) around chromosome x (d,), inside this one."""
        low = np.maximum(self.low, x - half_width)
        high = np.minimum(self.high, x + half_width)
        return SearchBox(low=np.minimum(low, high), high=np.maximum(low, high))


@dataclass(frozen=True, eq=False)
class FitResult:
    """The fitted frame.

    C: (n_C,) appearance; P: (6,) pose (rig frame); tz: the head's depth when the fit searched it
    (``depth_gene``), else 0; landmarks: (n_cam, 68, 2) pixels in every camera;
    visible: (n_cam, 68) bool, landmarks on triangles the camera sees; errors: (n_cam,) objective per
    camera; mode: "moaam" or "soaam"; region: "R1", "R2" or "R3"; cameras_used: the cameras the final
    generations optimised; warps: warps spent; generations; seconds: wall time; front_size: the final
    Pareto front's size (1 for a single objective); history: best (summed) error per generation;
    reinitialised: the tracker lost the face and fell back to a generic fit.
    """

    C: np.ndarray
    P: np.ndarray
    landmarks: np.ndarray
    visible: np.ndarray
    errors: np.ndarray
    mode: str
    region: str
    cameras_used: tuple[int, ...]
    warps: int
    generations: int
    seconds: float
    front_size: int = 1
    history: tuple[float, ...] = field(default=())
    reinitialised: bool = False
    tz: float = 0.0
    depth_gene: bool = False

    @property
    def x(self) -> np.ndarray:
        """The chromosome [C..., P...(, tz)], (n_C + 6,) or (n_C + 7,) with the depth gene."""
        return np.concatenate([self.C, self.P] + ([[self.tz]] if self.depth_gene else []))

    @property
    def error(self) -> float:
        """Mean objective over the cameras used."""
        return float(np.mean(self.errors[list(self.cameras_used)]))


@lru_cache(maxsize=1)
def _cascade():
    import cv2

    base = getattr(getattr(cv2, "data", None), "haarcascades", None)
    if not base:
        return None
    import os

    path = os.path.join(base, "haarcascade_frontalface_default.xml")
    if not os.path.exists(path):
        return None
    clf = cv2.CascadeClassifier(path)
    return None if clf.empty() else clf


def detect_face(image: np.ndarray) -> tuple[float, float, float, float] | None:
    """The largest face box (x0, y0, x1, y1) in a (H, W) uint8 image, or None (no detector or no face)."""
    clf = _cascade()
    if clf is None:
        return None
    faces = clf.detectMultiScale(np.asarray(image, dtype=np.uint8), scaleFactor=1.1, minNeighbors=4)
    if len(faces) == 0:
        return None
    x, y, w, h = max(faces, key=lambda f: f[2] * f[3])
    return float(x), float(y), float(x + w), float(y + h)


@dataclass(frozen=True)
class FaceLocation:
    """Where :func:`locate_face` found the face: xy (2,) head-plane position (metres), pixel (2,) in the
    image, scale (relative to life size), score (normalised correlation, -1..1)."""

    xy: tuple[float, float]
    pixel: tuple[float, float]
    scale: float
    score: float


def _template(model, factor: float) -> np.ndarray:
    import cv2

    from ..aam.reference import texture_to_image

    tex = np.asarray(model.texture(np.zeros(int(model.n_params))), dtype=np.float32)
    tex = (tex - tex.mean()) / max(float(tex.std()), 1e-6)
    img = texture_to_image(tex, model.ref, background=0.0)
    size = max(int(round(model.ref.size * factor)), 4)
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def locate_face(model, image: np.ndarray, camera: Camera, scales=(0.85, 1.0, 1.18),
                downsample: int = 2) -> FaceLocation:
    """A model-based face detector: the mean texture, sized for a life-size face on the head plane,
    correlated over the image (normalised cross-correlation, at 1/``downsample`` resolution) at a few
    scales; the best peak is back-projected to the head plane. For frontal-ish views it finds the face
    to about a centimetre; it is the fallback when OpenCV ships no Haar cascade."""
    import cv2

    img = np.asarray(image, dtype=np.float32)
    small = cv2.resize(img, (img.shape[1] // downsample, img.shape[0] // downsample),
                       interpolation=cv2.INTER_AREA) if downsample > 1 else img
    depth = float(camera.t[2]) if camera.t[2] > 1e-6 else 1.0  # the world origin's depth in the camera
    px_per_m = camera.focal / depth / downsample
    best = None
    for s in scales:
        factor = px_per_m * s / model.ref.scale
        tpl = _template(model, factor)
        if tpl.shape[0] >= small.shape[0] or tpl.shape[1] >= small.shape[1]:
            continue
        res = cv2.matchTemplate(small, tpl, cv2.TM_CCOEFF_NORMED)
        _, score, _, loc = cv2.minMaxLoc(res)
        if best is None or score > best[0]:
            k = tpl.shape[0] / model.ref.size
            centre = (np.array(loc, dtype=np.float64) + np.asarray(model.ref.offset) * k) * downsample
            best = (float(score), centre, s)
    if best is None:
        c = np.array([(camera.width - 1) / 2.0, (camera.height - 1) / 2.0])
        best = (-1.0, c, 1.0)
    score, centre, s = best
    xy = pixel_to_plane(camera, centre[None])[0]
    return FaceLocation(xy=(float(xy[0]), float(xy[1])), pixel=(float(centre[0]), float(centre[1])),
                        scale=float(s), score=score)


def pixel_to_plane(camera: Camera, uv: np.ndarray, z: float = 0.0) -> np.ndarray:
    """Back-project pixels (k, 2) onto the world plane Z = z -> (k, 2) world x, y."""
    uv = np.atleast_2d(np.asarray(uv, dtype=np.float64))
    rays = np.linalg.solve(camera.K, np.vstack([uv.T, np.ones(len(uv))]))  # camera frame, (3, k)
    d = camera.R.T @ rays
    c = camera.center
    lam = (z - c[2]) / np.where(np.abs(d[2]) > 1e-12, d[2], 1e-12)
    pts = c[:, None] + lam * d
    return pts[:2].T


LOCATE_HALF_WIDTH = 0.025  # metres around a located face
LOCATE_MIN_SCORE = 0.5  # synthetic frames score 0.6-0.9; cluttered studio frames about 0.3 (misplaced)


def search_box(model, cameras: Sequence[Camera], images: Sequence[np.ndarray] | None = None,
               use_detector: bool = True, margin: float = 0.1, depth: bool = False) -> SearchBox:
    """The generic search box: C within ±3σ, pose angles within the default ranges, and the offset
    (tx, ty) over the part of the head plane (world z = 0) that every camera sees — its detected
    face box where a detector finds one, else its whole image less ``margin`` on each side.

    Without OpenCV's Haar cascade, :func:`locate_face` stands in: the best-scoring camera's face
    position ± LOCATE_HALF_WIDTH, when its correlation reaches LOCATE_MIN_SCORE. ``depth`` appends
    the depth gene tz over DEPTH_RANGE.
    """
    n_c = int(model.n_params)
    c_std = np.asarray(model.c_std, dtype=np.float64)
    if use_detector and images is not None and _cascade() is None:
        found = max((locate_face(model, im, cam) for im, cam in zip(images, cameras, strict=True)),
                    key=lambda f: f.score)
        if found.score >= LOCATE_MIN_SCORE:
            xy = np.array(found.xy)
            lo, hi = xy - LOCATE_HALF_WIDTH, xy + LOCATE_HALF_WIDTH
            return _box(n_c, c_std, lo, hi, depth)
    los, his = [], []
    for k, cam in enumerate(cameras):
        box = detect_face(images[k]) if (use_detector and images is not None) else None
        if box is None:
            mx, my = margin * cam.width, margin * cam.height
            box = (mx, my, cam.width - 1 - mx, cam.height - 1 - my)
        x0, y0, x1, y1 = box
        xy = pixel_to_plane(cam, np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]]))
        los.append(xy.min(axis=0))
        his.append(xy.max(axis=0))
    lo, hi = np.max(los, axis=0), np.min(his, axis=0)
    if np.any(lo >= hi):  # the cameras' views do not overlap on the head plane: take the union
        lo, hi = np.min(los, axis=0), np.max(his, axis=0)
    return _box(n_c, c_std, lo, hi, depth)


def _box(n_c: int, c_std: np.ndarray, lo: np.ndarray, hi: np.ndarray, depth: bool) -> SearchBox:
    low = np.concatenate([-C_SIGMAS * c_std, [-PITCH_RANGE, -YAW_RANGE, -ROLL_RANGE, lo[0], lo[1],
                                               SCALE_RANGE[0]]])
    high = np.concatenate([C_SIGMAS * c_std, [PITCH_RANGE, YAW_RANGE, ROLL_RANGE, hi[0], hi[1],
                                              SCALE_RANGE[1]]])
    if depth:
        low, high = np.append(low, DEPTH_RANGE[0]), np.append(high, DEPTH_RANGE[1])
    return SearchBox(low=low, high=high)


def _generic_population(box: SearchBox, n_c: int, pop_size: int, c_std: np.ndarray,
                        rng: np.random.Generator) -> np.ndarray:
    """First population without a prior: C near the mean face, pose uniform in the box. (pop, d)."""
    C = rng.normal(size=(pop_size, n_c)) * (INIT_C_SIGMAS * c_std)
    n_pose = box.low.size - n_c
    P = box.low[n_c:] + rng.random((pop_size, n_pose)) * (box.high[n_c:] - box.low[n_c:])
    return np.clip(np.hstack([C, P]), box.low, box.high)


def _best_multi(F: np.ndarray, rank: np.ndarray) -> int:
    """The compromise on the first front: the smallest summed error."""
    front = np.flatnonzero(rank == 0)
    return int(front[np.argmin(F[front].sum(axis=1))])


def landmark_visibility(tables: KernelTables, tri_visible: np.ndarray) -> np.ndarray:
    """(n, n_tri) triangle visibility -> (n, 68) True for landmarks on at least one visible triangle."""
    n = tri_visible.shape[0]
    out = np.zeros((n, tables.shape_mean.shape[0]), dtype=bool)
    for j in range(3):
        np.logical_or.at(out, (np.arange(n)[:, None], tables.triangles[None, :, j]), tri_visible)
    return out


def fit_frame(model, images: Sequence[np.ndarray], cameras: Sequence[Camera], *, rng: np.random.Generator,
              mode: str = "moaam", budget_warps: int | None = None, pop_size: int = 100,
              box: SearchBox | None = None, prior: FitResult | None = None, seed_sigma=None,
              switch_after: int | None = None, ops: ga.Operators = FIT_OPS,
              tables: KernelTables | None = None, min_visible: float = 0.15, refine: bool = False,
              kernel: str = "numba", depth: bool = False, init: str = "coarse",
              detrend: bool = True, highpass: float | str | None = "auto", pixel_step: int = 1) -> FitResult:
    """Fit the model to one synchronised frame.

    images: one (H, W) uint8 grayscale image per camera; cameras: calibrated, in the rig frame.
    mode "moaam": NSGA-II with one objective per camera and the MOO -> SOO switch after
    ``switch_after`` generations (default a quarter of the generations the budget allows, at least 3),
    judged on the better half of the population (the paper looks at all of it; early on a random half
    only adds noise to ε); "soaam": the GA on the summed objective (with one camera, the
    paper's SOAAM). budget_warps: the fit stops before exceeding it (default 1600 per camera).
    prior: seed the population around a previous result (tracking); ``seed_sigma`` (n_C + 6,) sets
    the spread. refine: polish the best chromosome with a local search afterwards (off by default;
    its warps are counted). ``tables`` may pass precomputed :class:`KernelTables` of ``model``.
    depth: also search the head's depth tz as a 7th pose gene (needs two or more cameras to be
    observable; off by default, the paper's pose); a given ``box`` decides by its size.
    init (generic fits, no ``box`` and no ``prior``): "coarse" starts from :func:`coarse.coarse_search`
    (the mean face matched at several yaws in all cameras jointly; no warps) and searches a small box
    around it, with the depth gene set from its pivot model (so ``depth`` is implied); "box" seeds
    the population uniformly in the detector's or the whole image's box (the previous behaviour).
    detrend: the objective's shading-plane removal (see :func:`objective.camera_errors`).
    highpass: the search compares high-passed textures (sigma in reference-frame pixels, see
    :func:`highpass_tables`); "auto": HIGHPASS_SIGMA for generic fits (no ``prior``), None for tracked
    ones. The reported ``errors`` are always those of the plain objective, comparable between fits.
    pixel_step: the search samples every ``pixel_step``-th reference pixel (see
    :func:`objective.subsample_tables`; 2: half of them, each warp about twice as fast); the reported
    errors use all of them.
    """
    t0 = time.perf_counter()
    if mode not in MODES:
        raise UsageError(f"mode must be one of {MODES}, got {mode!r}")
    cameras = list(cameras)
    images = [np.asarray(im) for im in images]
    if len(images) != len(cameras) or not cameras:
        raise UsageError(f"give one image per camera: {len(images)} images for {len(cameras)} cameras")
    if init not in INITS:
        raise UsageError(f"init must be one of {INITS}, got {init!r}")
    tables = KernelTables.from_model(model) if tables is None else tables
    n_c = tables.n_params
    raw_images = images
    images = [np.ascontiguousarray(im, dtype=np.float32) for im in images]  # converted once, not per call
    if highpass == "auto":
        highpass = HIGHPASS_SIGMA if prior is None else None
    if highpass is not None:
        search_tables = highpass_tables(model, tables, float(highpass))
        search_images = [highpass_image(im, cam, model, float(highpass)) for im, cam in zip(images, cameras,
                                                                                               strict=True)]
    else:
        search_tables, search_images = tables, images
    search_tables = subsample_tables(search_tables, pixel_step)
    coarse_x = None
    warps = 0
    if box is None and prior is None and init == "coarse":
        coarse_x, box, seed_sigma, warps = _coarse_start(model, tables, raw_images, cameras, rng, min_visible,
                                                         kernel, detrend, search_tables, search_images)
    if box is None:
        box = search_box(model, cameras, raw_images, depth=depth)
    if box.low.size not in (n_c + 6, n_c + 7):
        raise UsageError(f"the search box has {box.low.size} genes, the model needs {n_c + 6} "
                         f"(or {n_c + 7} with the depth gene)")
    depth = box.low.size == n_c + 7
    budget = 1600 * len(cameras) if budget_warps is None else int(budget_warps)
    if budget < pop_size:
        raise UsageError(f"a budget of {budget} warps cannot evaluate one population of {pop_size}")
    if coarse_x is not None:
        seed = np.clip(coarse_x, box.low, box.high)
    elif prior is None:
        seed = _generic_population(box, n_c, pop_size, np.asarray(model.c_std, dtype=np.float64), rng)
        seed_sigma = None
    else:
        seed = np.clip(_resize(prior.x, box), box.low, box.high)
        if seed_sigma is not None:
            sigma = np.broadcast_to(np.asarray(seed_sigma, dtype=np.float64), prior.x.shape)
            seed_sigma = _resize(sigma, box, fill=0.005)
    n_gen_expected = max(budget // (pop_size * len(cameras)), 1)
    if switch_after is None:
        switch_after = max(3, n_gen_expected // 4)

    active = tuple(range(len(cameras)))
    multi = mode == "moaam" and len(cameras) > 1
    region = "R1"
    history: list[float] = []
    stacked: dict = {}
    if multi:
        state = nsga2.nsga2_init(box.low, box.high, pop_size, rng, seed=seed, seed_sigma=seed_sigma, ops=ops)
    else:
        state = ga.ga_init(box.low, box.high, pop_size, rng, seed=seed, seed_sigma=seed_sigma, ops=ops)
    while warps + pop_size * len(active) <= budget:
        frac = min(state.generation / max(n_gen_expected - 1, 1), 1.0)
        sigma = SIGMA_START * (SIGMA_END / SIGMA_START) ** frac
        state = replace(state, ops=replace(ops, mutation_sigma=sigma))
        X = nsga2.nsga2_ask(state, rng) if multi else ga.ga_ask(state, rng)
        if active not in stacked:  # the active cameras' images, stacked once for the fused kernel
            stacked[active] = _stacked([search_images[k] for k in active], kernel)
        ev = evaluate(search_tables, X, stacked[active], [cameras[k] for k in active], min_visible, kernel,
                      detrend)
        warps += ev.warps
        if multi:
            state = nsga2.nsga2_tell(state, X, ev.F)
            history.append(float(state.F.sum(axis=1).min()))
            if state.generation == switch_after:
                d = decide(state.X[: pop_size // 2, n_c + YAW_GENE], cameras)
                region = d.region
                if not d.multi:
                    state = nsga2.to_single_objective(state, active.index(d.cameras[0]))
                    active, multi = d.cameras, False
                    if depth:  # one camera cannot tell depth from scale: freeze tz where the views put it
                        tz = float(np.median(state.X[: pop_size // 2, n_c + 6]))
                        state = _freeze_gene(state, n_c + 6, tz)
        else:
            state = ga.ga_tell(state, X, ev.F.sum(axis=1))
            history.append(state.best_f)
    if state.F is None:
        raise UsageError("the budget ran out before the first population was evaluated")
    if multi:
        best = state.X[_best_multi(state.F, state.rank)]
        front_size = int(np.sum(state.rank == 0))
    else:
        best = state.X[0]
        front_size = 1
    if mode == "moaam" and len(cameras) > 1 and state.generation < switch_after:
        region = decide(state.X[: pop_size // 2, n_c + YAW_GENE], cameras).region
    if refine:
        best, used = refine_local(search_tables, best, [search_images[k] for k in active],
                                  [cameras[k] for k in active], box, min_visible=min_visible)
        warps += used
    final = evaluate(tables, best[None], images, cameras, min_visible, kernel, detrend)
    warps += final.warps
    lms, vis = [], []
    for cam in cameras:
        lm, tri_vis = geometry(tables, best[None], cam)
        lms.append(lm[0])
        vis.append(landmark_visibility(tables, tri_vis)[0])
    if mode == "soaam":
        region = "R1"
    C, P = best[:n_c].copy(), best[n_c:n_c + 6].copy()
    for a in (C, P):
        a.setflags(write=False)
    return FitResult(C=C, P=P, landmarks=np.stack(lms), visible=np.stack(vis), errors=final.F[0],
                     mode=mode, region=region, cameras_used=tuple(active), warps=warps,
                     generations=state.generation, seconds=time.perf_counter() - t0,
                     front_size=front_size, history=tuple(history),
                     tz=float(best[n_c + 6]) if depth else 0.0, depth_gene=depth)


def _stacked(images: list, kernel: str):
    """The images as the fused kernel takes them (see :func:`objective.stack_images`), else the list."""
    if kernel != "numba":
        return images
    stack = stack_images(images)
    return images if stack is None else stack


def highpass_tables(model, tables: KernelTables, sigma: float) -> KernelTables:
    """The tables with the model texture high-passed: each of M(C)'s components (mean and basis, affine
    in C, so M(C) itself is filtered) minus its Gaussian blur (sigma in reference-frame pixels, the
    blur normalised over the frame's mask so its border does not leak in)."""
    import cv2

    from ..aam.reference import texture_to_image

    ref = model.ref
    mask = np.asarray(ref.mask, dtype=np.float32)
    den = np.maximum(cv2.GaussianBlur(mask, (0, 0), sigma), 1e-6)
    xy = np.round(np.asarray(ref.pixel_xy)[tables.order]).astype(np.int64)

    def filt(v_sorted):
        v = np.empty(tables.n_pixels, dtype=np.float32)
        v[tables.order] = v_sorted
        img = texture_to_image(v, ref)
        hp = img - cv2.GaussianBlur(img * mask, (0, 0), sigma) / den
        return hp[xy[:, 1], xy[:, 0]]

    mean = filt(tables.tex_mean).astype(np.float32)
    basis = np.ascontiguousarray(np.stack([filt(b) for b in tables.tex_basis]).astype(np.float32))
    for a in (mean, basis):
        a.setflags(write=False)
    return replace(tables, tex_mean=mean, tex_basis=basis)


def highpass_image(image: np.ndarray, camera: Camera, model, sigma: float) -> np.ndarray:
    """(H, W) float32 image minus its Gaussian blur, sigma scaled from reference-frame pixels to the
    image's pixels for a life-size face at the world origin (see :func:`highpass_tables`)."""
    import cv2

    depth = float(camera.t[2]) if camera.t[2] > 1e-6 else 1.0
    s_img = max(sigma * camera.focal / depth / float(model.ref.scale), 0.5)
    img = np.asarray(image, dtype=np.float32)
    return np.ascontiguousarray(img - cv2.GaussianBlur(img, (0, 0), s_img) + 128.0)


def _coarse_start(model, tables, images, cameras, rng, min_visible, kernel, detrend, search_tables,
                  search_images):
    """The coarse search's start: (seed chromosome (d,), search box, seed spread (d,), warps used).
    The candidates are probed on the search objective (``search_tables``, ``search_images``)."""
    from .coarse import STEREO_KEEP_YAWS, coarse_candidates

    n_c = tables.n_params
    c_std = np.asarray(model.c_std, dtype=np.float64)
    whole = search_box(model, cameras, None, use_detector=False, depth=True)
    sigma = np.concatenate([INIT_C_SIGMAS * c_std, COARSE_SEED])
    keep = STEREO_KEEP_YAWS if len(cameras) > 1 else None
    cands = coarse_candidates(model, tables, images, cameras, n_best=COARSE_CANDIDATES, keep_yaws=keep)
    x0 = np.clip(np.concatenate([np.zeros(n_c), cands[0].pose]), whole.low, whole.high)
    warps = 0
    if len(cands) > 1:
        best_f = np.inf
        for cand in cands:
            xc = np.clip(np.concatenate([np.zeros(n_c), cand.pose]), whole.low, whole.high)
            X = np.vstack([xc, xc + rng.normal(size=(COARSE_PROBES - 1, xc.size)) * sigma])
            X = np.clip(X, whole.low, whole.high)
            ev = evaluate(search_tables, X, search_images, cameras, min_visible, kernel, detrend)
            warps += ev.warps
            f = ev.F.sum(axis=1)
            i = int(np.argmin(f))
            if f[i] < best_f:
                best_f, x0 = float(f[i]), X[i]
    box = whole.around(x0, np.concatenate([C_SIGMAS * c_std, COARSE_BOX]))
    return np.clip(x0, box.low, box.high), box, sigma, warps


def _freeze_gene(state: ga.GAState, gene: int, value: float) -> ga.GAState:
    """The same GA state with one gene fixed to ``value`` in every chromosome and in the bounds.

    The stored fitness values were computed with the old genes; they only rank the parents of the
    next generation, and the offspring are evaluated afresh.
    """
    X = state.X.copy()
    X[:, gene] = value
    low, high = state.low.copy(), state.high.copy()
    low[gene] = high[gene] = value
    return ga.ga_from_population(X, state.F, low, high, generation=state.generation, n_evals=state.n_evals,
                                 ops=state.ops)


def _resize(x: np.ndarray, box: SearchBox, fill: float | None = None) -> np.ndarray:
    """A chromosome (or per-gene vector) with or without the depth gene made to fit ``box``."""
    x = np.asarray(x, dtype=np.float64)
    d = box.low.size
    if x.size == d:
        return x
    if x.size > d:
        return x[:d]
    pad = float(np.clip(0.0, box.low[-1], box.high[-1])) if fill is None else fill
    return np.append(x, pad)


def project_result(tables: KernelTables, result: FitResult, camera: Camera) -> np.ndarray:
    """The fitted landmarks seen by any calibrated camera (e.g. the centre one): (68, 2) pixels."""
    lm, _ = geometry(tables, result.x[None], camera)
    return lm[0]


def refine_local(tables: KernelTables, x: np.ndarray, images, cameras, box: SearchBox, *,
                 min_visible: float = 0.15, n_iter: int = 8, step_fraction: float = 0.02
                 ) -> tuple[np.ndarray, int]:
    """Local polish of one chromosome on the summed objective: damped Gauss-Newton on the error
    surface (finite-difference gradient and diagonal curvature per gene, Levenberg-style damping).

    x: (d,) -> (refined x (d,), warps used). Only accepted steps change x, so it never gets worse.
    """
    d = x.size
    h = step_fraction * (box.high - box.low)
    h = np.where(h > 0, h, 1e-6)

    def f(Xs):
        ev = evaluate(tables, Xs, images, cameras, min_visible)
        return ev.F.sum(axis=1), ev.warps

    fx, warps = f(x[None])
    fx = float(fx[0])
    lam = 1.0
    for _ in range(n_iter):
        probes = np.vstack([x + np.diag(h), x - np.diag(h)])
        probes = np.clip(probes, box.low, box.high)
        fp, w = f(probes)
        warps += w
        grad = (fp[:d] - fp[d:]) / (2 * h)
        curv = np.maximum((fp[:d] + fp[d:] - 2 * fx) / (h * h), 0.0)
        step = -grad / (curv + lam * np.abs(grad) / h + 1e-12)
        cand = np.clip(x + step, box.low, box.high)
        fc, w = f(cand[None])
        warps += w
        if fc[0] < fx:
            x, fx = cand, float(fc[0])
            lam = max(lam / 3.0, 1e-3)
        else:
            lam *= 4.0
            h = h * 0.7
    return x, warps

