"""Fitting one (multi-camera) frame: MOAAM by NSGA-II with the MOO -> SOO switch, or SOAAM by the GA
(paper sec. 4), driven through the optimisers' ask/tell interface and counted in warps.

:func:`fit_frame` runs four stages, each its own function: the set-up (inputs checked, the kernel
tables, the search objective), the start (:mod:`facecast.fit.start`: the search box and the first
population), the ask/tell loop and the result. Its knobs are one :class:`FitSettings` value.

A generic fit (no prior) starts by default from the coarse search (``init="coarse"``): the mean face
drawn at several yaws and pitches, matched in all cameras jointly, gives a pose (with tz from a head
turning about the neck), and the optimiser searches a small box around it. ``init="box"`` starts
uniformly in a box from a face detector, else the whole image. The search compares high-passed
textures (:func:`highpass_tables`), which ignore the shading that a weak generic model otherwise
matches to any smooth skin or background. With ``reject_flips`` a plausibility check
(:mod:`facecast.fit.plausible`) weighs the start, and the best chromosome once in the middle of the search,
against their mirror flip and turned-back re-posings. With ``landmark_weight`` a landmarks start's
search objective also keeps the localiser's points as a soft term (the landmark anchor,
:mod:`facecast.fit.anchor`), against the search drifting from a good start to a wrong pose that the
photometric objective scores about as well. With ``coarse_race`` a landmarks start the fitter does not
trust (every camera it rests on sees the face from 60 degrees on) races a search from the coarse start.
"""

from __future__ import annotations

import numbers
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import UsageError
from ..geometry import Camera
from . import ga, nsga2, plausible, start
from .anchor import (
    POSITION_SIGMA_M,
    SLANT_NONE_DEG,
    LandmarkAnchor,
    PositionPrior,
    anchor_costs,
    position_costs,
    profile_gain,
    slant_trust,
)
from .objective import KERNELS, KernelTables, evaluate, geometry, stack_images, subsample_tables
from .start import SearchBox, Start
from .switch import YAW_GENE, decide

FIT_MODES = ("moaam", "soaam")
INITS = ("coarse", "box", "landmarks")
# Generic fits compare high-passed textures (see highpass_tables): the Gaussian's sigma in reference-frame
# pixels (about 1 cm on a life-size face for the default 64-pixel frame).
HIGHPASS_SIGMA_REF_PX = 4.5
# The reproduction operators: the paper's (two-point crossover, Gaussian mutation; more mutation than the
# textbook 1/d: the population is small compared with the search box) and Deb's (simulated binary crossover,
# polynomial mutation). Either follows the mutation step schedule (sigma_start -> sigma_end).
PAPER_OPS = ga.Operators(crossover_prob=0.9, mutation_prob=0.25, mutation_sigma=0.08)
# Probes per candidate of the plausibility check at the start and in the middle of the search.
START_PROBES = 12
CHECK_PROBES = 6
# The landmark anchor's weight for fits from a landmarks start (FitSettings.landmark_weight): off by
# default. At 0.5 it lowered the median GTE on clean studio sweeps (seeds 3-4, by 3-20 %) without
# changing their fraction within 0.1, but on the noisy, cluttered bench fit matrix it cost the worst cell
# four frames (s0, 40 degrees: 0.867 -> 0.733 within 0.1; s1, 20 degrees: 0.900 -> 0.933).
LANDMARK_WEIGHT = 0.0
# The race of generic fits from a coarse or landmarks start (FitSettings.race_deg): the yaw offsets,
# degrees, of the further searches beside the one from the start itself.
RACE_DEG: tuple[float, ...] = ()
# The position prior's weight for fits from a landmarks start (FitSettings.position_weight). At 0.3 (1σ 5 mm)
# on bench fit's noise-4 cells (3 identities, 10 frames) it changed no count on the 20 and 40 degree
# cluttered cells of seeds 0-1 and moved seed 2's 25 degree cells from 26 to 29 (plain) and 25 to 28
# (cluttered) of 30 frames within GTE 0.1; on the studio sweep (seeds 0-2, 38 frames a run) its 25 degree
# runs went .974/.947/.895 -> 1.000/.974/.921 and its 40 degree runs stayed bit-exact (no camera sees a
# profile past 60 degrees there). No measured cell or run got worse.
POSITION_WEIGHT = 0.3
# A landmarks start raced against the coarse start (FitSettings.coarse_race): "never", "untrusted" (only where
# no camera whose points the start was fitted to sees its face within SLANT_NONE_DEG) or "always". Off by
# default: on bench fit's noise-4 cluttered cells (3 identities x 10 frames, 3 fit streams each) "untrusted"
# took MOAAM's failures on the 20 degree rigs of seeds 0-1 from 34 to 29 of 180 fits but left seeds 2-3 at
# 32 of 180 (the 40 degree cells bit-identical: no start there is untrusted), and on the studio sweep (4
# streams) seeds 0 and 2 at 25 degrees went from 3 and 9 to 3 and 10 failures of 152. Without the same-side
# rule (see _coarse_race) the coarse start's mirror won at +-90 degrees (seeds 2-3: 4 fits at GTE ~2).
COARSE_RACES = ("never", "untrusted", "always")
COARSE_RACE = "never"
SBX_OPS = ga.Operators(crossover_prob=0.9, mutation_prob=0.25, crossover="sbx", mutation="polynomial")


@dataclass(frozen=True)
class FitSettings:
    """The knobs of :func:`fit_frame`, checked on construction (:class:`UsageError`).

    mode: "moaam", NSGA-II with one objective per camera and the MOO -> SOO switch after
    ``switch_after`` generations (None: a quarter of the generations the budget allows, at least 3),
    judged on the better half of the population (the paper looks at all of it; early on a random half
    only adds noise to ε); "soaam", the GA on the summed objective (with one camera, the paper's SOAAM).
    budget_warps: the fit stops before exceeding it (None: ``warps_per_camera`` per camera), except that
    the first population is always evaluated.
    pop_size: the population. ops: the reproduction operators; the mutation step follows a schedule
    instead of ``ops.mutation_sigma``: it shrinks geometrically from sigma_start to sigma_end
    (fractions of each gene's range) over the generations the budget allows, wide exploration first,
    precise landmarks at the end.
    init (generic fits, no box and no prior): "coarse" starts from :func:`start.coarse_start` (the mean
    face matched at several yaws in all cameras jointly; no warps) and searches a small box around
    it, with the depth gene set from its pivot model (so ``depth`` is implied); "box" seeds the
    population uniformly in the detector's or the whole image's box (:func:`start.search_box`);
    "landmarks" starts from :func:`start.landmarks_start`, the multi-view start from the per-camera
    landmarks given to :func:`fit_frame` (``landmarks=``, e.g. from a :mod:`facecast.locate` backend),
    in a small box around it with the depth gene (so ``depth`` is implied); when no camera has
    landmarks it takes the coarse start instead.
    init_c_sigmas: a generic first population's appearance C ~ N(0, (init_c_sigmas·σ)^2), near the
    mean face. depth: also search the head's depth tz as a 7th pose gene (needs two or more cameras
    to be observable; the paper's pose has none); a given box decides by its size.
    min_visible, kernel, detrend: the objective's (see :func:`objective.camera_errors`).
    highpass: the search compares high-passed textures (sigma in reference-frame pixels, see
    :func:`highpass_tables`); "auto": HIGHPASS_SIGMA_REF_PX for generic fits (no prior), None for
    tracked ones. The reported errors are always those of the plain objective, comparable between fits.
    pixel_step: the search samples every ``pixel_step``-th reference pixel (see
    :func:`objective.subsample_tables`; 2: half of them, each warp about twice as fast); the reported
    errors use all of them. refine: polish the best chromosome with a local search afterwards
    (:func:`refine_local`; its warps are counted); refine_iter: that search's iterations.
    ops: the reproduction operators, PAPER_OPS (two-point crossover, Gaussian mutation; the default: on
    the studio matrix SBX_OPS, simulated binary crossover with polynomial mutation, fitted no better,
    though it is far better on multimodal test problems such as ZDT4) or any :class:`ga.Operators`.
    reject_flips: the plausibility check of generic fits from the coarse or landmarks start
    (:mod:`facecast.fit.plausible`): the start, and once more the best chromosome at ``switch_after``,
    are scored against their mirror flip and their turned-back re-posings; when one of those wins, the
    search box moves to it (the second time the population starts again there). Its warps are counted.
    Off by default: on the studio matrix it moved few fits, because where fits fail (profiles) the
    objective scores the wrong pose about as well as the right one.
    landmark_weight: for a fit from a landmarks start, the weight of the landmark anchor
    (:mod:`facecast.fit.anchor`) added to each camera's search objective: the localiser's points the
    start was fitted to, each camera trusted by the face's slant to it; 0 (LANDMARK_WEIGHT, the
    default): the photometric objective alone. Other starts ignore it.
    race_deg: a generic fit from a coarse or landmarks start races one search from the start against one
    from each re-posing of it turned by these yaw offsets (degrees; positive further in the direction the
    face turns), each on an even share of the budget, the lowest plain objective over every camera
    winning (:func:`_race`); () (RACE_DEG, the default): one search. Off by default: on the studio bench
    fit's turned faces (|yaw| >= 50 degrees, seeds 0-1, 20 and 40 degree rigs, noise 4, cluttered) a race
    against -10 degrees put 0.78/0.78 of frames within GTE 0.1 in two cells against 0.89/0.72 with one
    search, and a race against -10 and +15 degrees 0.78/0.72.
    position_weight, position_sigma: for a fit from a landmarks start with two or more cameras, the weight
    of the position prior (:class:`anchor.PositionPrior`) added to each camera's search objective: the
    posed landmarks' world centroid kept near the start's, 1σ ``position_sigma`` metres, counted only
    where every camera sees the start's face from the side (:func:`anchor.profile_gain`).
    At a profile the photometric search drifts the head about a centimetre backwards from a good start,
    which every camera's objective scores better than the truth. Default POSITION_WEIGHT (0.3); 0: no prior,
    the fit of earlier versions.
    coarse_race: a fit from a landmarks start also searches from the coarse start, each search on half the
    budget left after the starts, and the lower plain objective summed over every camera wins
    (:func:`_coarse_race`): "untrusted" only where every camera whose landmarks the start was fitted to
    sees the start's face at SLANT_NONE_DEG or more (the landmarker's points are not trusted there, and
    on noisy, cluttered studio frames they put profiles on the wrong side or 15 degrees short), "always"
    for every landmarks start, "never" (COARSE_RACE, the default) one search from the landmarks start.
    A coarse start on the other side than the landmarks start does not race.
    anchor_one_camera: the landmark anchor (``landmark_weight``) only for a fit on two or more cameras whose
    landmarks start rests on one camera's points (the other cameras found no face, or theirs were left out
    as outliers); False: for every landmarks start. On the studio sweep 18 of 20 failed frame fits (4
    streams, seeds 0-2, 25 and 40 degrees) had the face found in one camera only (5.3 % of such fits failed,
    0.35 % of the others), and there neither the anchor (the camera sees the face at 40-60 degrees and is
    barely trusted) nor the position prior (some camera within 60 degrees) holds the search.
    """

    mode: str = "moaam"
    budget_warps: int | None = None
    warps_per_camera: int = 1600
    pop_size: int = 100
    switch_after: int | None = None
    ops: ga.Operators = PAPER_OPS
    sigma_start: float = 0.15
    sigma_end: float = 0.01
    init: str = "coarse"
    init_c_sigmas: float = 0.5
    depth: bool = False
    min_visible: float = 0.15
    kernel: str = "numba"
    detrend: bool = True
    highpass: float | str | None = "auto"
    pixel_step: int = 1
    refine: bool = False
    refine_iter: int = 8
    reject_flips: bool = False
    landmark_weight: float = LANDMARK_WEIGHT
    race_deg: tuple[float, ...] = RACE_DEG
    position_weight: float = POSITION_WEIGHT
    position_sigma: float = POSITION_SIGMA_M
    coarse_race: str = COARSE_RACE
    anchor_one_camera: bool = False

    def __post_init__(self) -> None:
        if self.mode not in FIT_MODES:
            raise UsageError(f"mode must be one of {FIT_MODES}, got {self.mode!r}")
        if self.init not in INITS:
            raise UsageError(f"init must be one of {INITS}, got {self.init!r}")
        if self.kernel not in KERNELS:
            raise UsageError(f"kernel must be one of {KERNELS}, got {self.kernel!r}")
        if self.pop_size < 2:
            raise UsageError(f"population size must be at least 2, got {self.pop_size}")
        if int(self.refine_iter) < 1:
            raise UsageError(f"refine_iter must be at least 1, got {self.refine_iter}")
        if self.budget_warps is not None and int(self.budget_warps) < self.pop_size:
            raise UsageError(f"a budget of {int(self.budget_warps)} warps cannot evaluate one population of "
                             f"{self.pop_size}")
        if not (np.isfinite(self.landmark_weight) and self.landmark_weight >= 0):
            raise UsageError(f"landmark_weight must be a finite number >= 0, got {self.landmark_weight!r}")
        if not (np.isfinite(self.position_weight) and self.position_weight >= 0):
            raise UsageError(f"position_weight must be a finite number >= 0, got {self.position_weight!r}")
        if not (np.isfinite(self.position_sigma) and self.position_sigma > 0):
            raise UsageError(f"position_sigma must be a positive length in metres, got "
                             f"{self.position_sigma!r}")
        object.__setattr__(self, "race_deg", tuple(float(d) for d in self.race_deg))
        if not all(np.isfinite(d) and abs(d) < 90.0 for d in self.race_deg):
            raise UsageError(f"race_deg must be yaw offsets in degrees between -90 and 90, got "
                             f"{self.race_deg!r}")
        if self.coarse_race not in COARSE_RACES:
            raise UsageError(f"coarse_race must be one of {COARSE_RACES}, got {self.coarse_race!r}")
        if int(self.pixel_step) < 1:
            raise UsageError(f"the pixel step must be a positive integer, got {self.pixel_step}")
        if not (self.highpass is None or self.highpass == "auto"
                or (isinstance(self.highpass, numbers.Real) and self.highpass > 0)):
            raise UsageError(f"highpass must be 'auto', None or a sigma > 0 in reference-frame pixels, "
                             f"got {self.highpass!r}")


@dataclass(frozen=True, eq=False)
class FitResult:
    """The fitted frame.

    C: (n_C,) appearance; P: (6,) pose (rig frame); tz: the head's depth when the fit searched it
    (``depth_gene``), else 0; landmarks: (n_cam, 68, 2) pixels in every camera;
    visible: (n_cam, 68) bool, landmarks on triangles the camera sees; errors: (n_cam,) objective per
    camera; mode: "moaam" or "soaam"; region: "R1", "R2" or "R3"; cameras_used: the cameras the final
    generations optimised; warps: warps spent; generations; seconds: wall time; front_size: the final
    Pareto front's size (1 for a single objective); history: best (summed) error per generation;
    reinitialised: the tracker lost the face and fell back to a generic fit; start_pose: the start's
    pose genes (6,) (None for a start spread uniformly over a box); rejected: solutions the plausibility
    check (``FitSettings.reject_flips``) turned down; check: why the check last moved the fit ("mirror",
    "over-turned", or "" when nothing was rejected); start_x: the start's chromosome (like ``x``; None
    for a start spread uniformly over a box), for a race the start before any re-posing.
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
    start_pose: np.ndarray | None = None
    rejected: int = 0
    check: str = ""
    start_x: np.ndarray | None = None

    @property
    def x(self) -> np.ndarray:
        """The chromosome [C..., P...(, tz)], (n_C + 6,) or (n_C + 7,) with the depth gene."""
        return np.concatenate([self.C, self.P] + ([[self.tz]] if self.depth_gene else []))

    @property
    def error(self) -> float:
        """Mean objective over the cameras used."""
        return float(np.mean(self.errors[list(self.cameras_used)]))


def fit_frame(model, images: Sequence[np.ndarray], cameras: Sequence[Camera], *, rng: np.random.Generator,
              settings: FitSettings = FitSettings(), box: SearchBox | None = None,
              prior: FitResult | None = None, seed_sigma=None,
              tables: KernelTables | None = None,
              landmarks: Sequence[np.ndarray | None] | None = None) -> FitResult:
    """Fit the model to one synchronised frame.

    images: one (H, W) uint8 grayscale image per camera; cameras: calibrated, in the rig frame;
    settings: see :class:`FitSettings`. box: search there (its size decides the depth gene) instead
    of the generic start's box. prior: seed the population around a previous result (tracking);
    ``seed_sigma`` (n_C + 6,) sets the spread. ``tables`` may pass precomputed :class:`KernelTables`
    of ``model``. ``landmarks``: for ``settings.init == "landmarks"``, per camera a (68, 2) pixel array
    (iBUG order) or None where no face was found.
    """
    t0 = time.perf_counter()
    if (landmarks is None) == (settings.init == "landmarks") and prior is None and box is None:
        raise UsageError("init 'landmarks' needs landmarks=, one (68, 2) array or None per camera (from a "
                         "localiser, facecast.locate), and landmarks= needs init 'landmarks'")
    problem = _set_up(model, images, cameras, settings, prior, tables)
    begin, moved = _start(problem, settings, rng, box, prior, seed_sigma, landmarks)
    if settings.race_deg and prior is None and box is None and begin.half_width is not None:
        return _race(problem, settings, begin, rng, t0, moved)
    if _races_coarse(settings, begin, prior, box, problem.tables.n_params, problem.cameras):
        return _coarse_race(problem, settings, begin, rng, t0, moved)
    run = _search(problem, settings, begin, rng)
    return _result(problem, settings, begin, run, t0, moved)


def race_offsets(settings: FitSettings) -> tuple[float, ...]:
    """The yaw offsets (degrees) a race starts its searches from: 0 (the start itself) first, then
    ``settings.race_deg`` in the order given, each once."""
    out = [0.0]
    for d in settings.race_deg:
        if not any(abs(float(d) - o) < 1e-9 for o in out):
            out.append(float(d))
    return tuple(out)


def _race(problem: _Problem, settings: FitSettings, begin: Start, rng: np.random.Generator, t0: float,
          moved: str) -> FitResult:
    """A generic fit's race: one search from the start and one from each re-posing of it turned by
    ``settings.race_deg`` (degrees of yaw about the face centroid, positive further in the direction the
    start's face turns, negative back towards frontal), each in a box of the start's half-widths and on
    an even share of the budget left after the start; the result whose plain objective summed over
    every camera is lowest wins (ties: the earlier). Meant for a landmarker's yaw bias on strongly
    turned faces (5-15 degrees on studio faces: over-turned where the camera sees the face at about 30
    degrees, under-turned near profile), more than the search box around one start spans; each search
    gets a smaller share of the budget. The warps of every search are counted; the result keeps the
    start before any re-posing (``start_x``, ``start_pose``)."""
    n_c = problem.tables.n_params
    x0 = np.atleast_2d(begin.seed)[0]
    toward = 1.0 if x0[n_c + YAW_GENE] >= 0 else -1.0
    offsets = race_offsets(settings)
    share = max((problem.budget - begin.warps) // len(offsets), settings.pop_size * len(problem.cameras))
    whole = start.search_box(problem.model, problem.cameras, None, use_detector=False,
                             depth=x0.size == n_c + 7)
    sub = replace(problem, budget=int(share))
    best, spent = None, begin.warps
    for d in offsets:
        x = x0 if d == 0.0 else plausible.turned(problem.tables, x0, toward * np.radians(d))[0]
        box = whole.around(x, begin.half_width)
        cand = replace(begin, box=box, seed=np.clip(x, box.low, box.high), warps=0)
        res = _result(sub, settings, cand, _search(sub, settings, cand, rng), t0, moved)
        spent += res.warps
        if best is None or float(np.sum(res.errors)) < float(np.sum(best.errors)):
            best = res
    first = _start_x(begin, settings.pop_size)
    return replace(best, warps=spent, seconds=time.perf_counter() - t0, start_x=first,
                   start_pose=None if first is None else first[n_c:n_c + 6])


def _races_coarse(settings: FitSettings, begin: Start, prior, box, n_c: int, cameras) -> bool:
    """Whether a fit races its landmarks start against the coarse start (FitSettings.coarse_race): "always"
    for any landmarks start; "untrusted" where no camera whose landmarks the start was fitted to sees the
    start's face within SLANT_NONE_DEG (where the landmark anchor would trust none of them)."""
    if settings.coarse_race == "never" or prior is not None or box is not None or begin.landmarks is None:
        return False
    if settings.coarse_race == "always":
        return True
    found = [k for k, lm in enumerate(begin.landmarks) if lm is not None]
    slants = np.abs(_start_slants(begin, n_c, cameras))
    return bool(found) and bool(np.all(slants[found] >= SLANT_NONE_DEG))


def _coarse_race(problem: _Problem, settings: FitSettings, begin: Start, rng: np.random.Generator, t0: float,
                 moved: str) -> FitResult:
    """A landmarks start raced against the coarse start (FitSettings.coarse_race): one search from each,
    each on half the budget left after both starts; the lower plain objective summed over every camera
    wins (ties: the landmarks start's). A coarse start turned to the other side than the landmarks start
    does not race (one search from the landmarks start on what is left of the budget). The warps of the
    starts and of every search are counted."""
    coarse = start.coarse_start(problem.model, problem.tables, problem.raw_images, problem.cameras, rng,
                                c_sigmas=settings.init_c_sigmas, search_tables=problem.search_tables,
                                search_images=problem.search_images, min_visible=settings.min_visible,
                                kernel=settings.kernel, detrend=settings.detrend)
    yaw = problem.tables.n_params + YAW_GENE
    if np.sign(np.atleast_2d(coarse.seed)[0, yaw]) != np.sign(np.atleast_2d(begin.seed)[0, yaw]):
        # the other side: at a profile the coarse match mistakes the sides, and its mirror can win the race
        run = _search(problem, settings, replace(begin, warps=begin.warps + coarse.warps), rng)
        return _result(problem, settings, begin, run, t0, moved)
    share = max((problem.budget - begin.warps - coarse.warps) // 2, settings.pop_size * len(problem.cameras))
    sub = replace(problem, budget=int(share))
    best, spent = None, begin.warps + coarse.warps
    for cand in (replace(begin, warps=0), replace(coarse, warps=0)):
        res = _result(sub, settings, cand, _search(sub, settings, cand, rng), t0, moved)
        spent += res.warps
        if best is None or float(np.sum(res.errors)) < float(np.sum(best.errors)):
            best = res
    return replace(best, warps=spent, seconds=time.perf_counter() - t0)


@dataclass(frozen=True, eq=False)
class _Problem:
    """What the set-up stage prepares: the model and its tables; the cameras; images, the frame as
    given (H, W) and as float32 (the plain objective's); search_tables and search_images, the
    search objective's (high-passed, sub-sampled); budget: the warps the fit may spend."""

    model: object
    tables: KernelTables
    cameras: list
    raw_images: list
    images: list
    search_tables: KernelTables
    search_images: list
    budget: int


def _set_up(model, images, cameras, settings: FitSettings, prior: FitResult | None,
            tables: KernelTables | None) -> _Problem:
    """The set-up stage: one image per camera, the budget, the kernel tables (``tables`` or built from
    the model) and the search objective (high-passed as ``settings.highpass`` says, on every
    ``settings.pixel_step``-th reference pixel)."""
    cameras = list(cameras)
    raw_images = [np.asarray(im) for im in images]
    if len(raw_images) != len(cameras) or not cameras:
        raise UsageError(f"give one image per camera: {len(raw_images)} images for {len(cameras)} cameras")
    budget = settings.warps_per_camera * len(cameras) if settings.budget_warps is None \
        else int(settings.budget_warps)
    if budget < settings.pop_size:
        raise UsageError(f"a budget of {budget} warps cannot evaluate one population of {settings.pop_size}")
    tables = KernelTables.from_model(model) if tables is None else tables
    floats = [np.ascontiguousarray(im, dtype=np.float32) for im in raw_images]  # converted once, not per call
    highpass = settings.highpass
    if highpass == "auto":
        highpass = HIGHPASS_SIGMA_REF_PX if prior is None else None
    if highpass is not None:
        search_tables = highpass_tables(model, tables, float(highpass))
        search_images = [highpass_image(im, cam, model, float(highpass))
                         for im, cam in zip(floats, cameras, strict=True)]
    else:
        search_tables, search_images = tables, floats
    return _Problem(model=model, tables=tables, cameras=cameras, raw_images=raw_images, images=floats,
                    search_tables=subsample_tables(search_tables, settings.pixel_step),
                    search_images=search_images, budget=budget)


def _start(problem: _Problem, settings: FitSettings, rng: np.random.Generator, box: SearchBox | None,
           prior: FitResult | None, seed_sigma, landmarks=None) -> tuple[Start, str]:
    """The start stage: :func:`_first_start`, then for a generic fit's coarse or landmarks start with
    ``settings.reject_flips`` the plausibility check (:func:`start.checked_start`): the start against its
    mirror flip and turned-back re-posings on the search objective, the box moved to the winner. Returns
    the start and the check's reason for moving it ("" when it stood or was not checked)."""
    begin = _first_start(problem, settings, rng, box, prior, seed_sigma, landmarks)
    if not settings.reject_flips or prior is not None or box is not None:
        return begin, ""
    # the check's probes (at most four candidates) must leave room for a few generations
    n_cam = len(problem.cameras)
    if begin.warps + 4 * START_PROBES * n_cam + 3 * settings.pop_size * n_cam > problem.budget:
        return begin, ""
    return start.checked_start(problem.model, begin, problem.search_images, problem.cameras, rng,
                               search_tables=problem.search_tables, min_visible=settings.min_visible,
                               kernel=settings.kernel, detrend=settings.detrend, n_probe=START_PROBES)


def _first_start(problem: _Problem, settings: FitSettings, rng: np.random.Generator, box: SearchBox | None,
                 prior: FitResult | None, seed_sigma, landmarks=None) -> Start:
    """The search box and the first population's seed.

    A tracked fit (``prior``) starts around the prior, in ``box`` or else the detector's box; a fit
    given a ``box`` starts uniformly in it; a generic fit starts as ``settings.init`` says.
    """
    model, n_c = problem.model, problem.tables.n_params
    if prior is not None:
        box = start.search_box(model, problem.cameras, problem.raw_images, depth=settings.depth) \
            if box is None else box
        _check_box(box, n_c)
        return start.prior_start(prior.x, box, seed_sigma)
    if box is not None:
        return _population_start(problem, settings, box, rng)
    if settings.init == "landmarks" and landmarks is not None:
        if len(landmarks) != len(problem.cameras):
            raise UsageError(f"give one landmark set (or None) per camera: {len(landmarks)} for "
                             f"{len(problem.cameras)} cameras")
        if any(lm is not None for lm in landmarks):
            return start.landmarks_start(
                problem.model, landmarks, problem.cameras, c_sigmas=settings.init_c_sigmas,
                search_tables=problem.search_tables, search_images=problem.search_images,
                min_visible=settings.min_visible, kernel=settings.kernel, detrend=settings.detrend)
    if settings.init in ("coarse", "landmarks"):  # "landmarks" without a face in any camera: coarse
        return start.coarse_start(model, problem.tables, problem.raw_images, problem.cameras, rng,
                                  c_sigmas=settings.init_c_sigmas, search_tables=problem.search_tables,
                                  search_images=problem.search_images, min_visible=settings.min_visible,
                                  kernel=settings.kernel, detrend=settings.detrend)
    # init "box"
    box = start.search_box(model, problem.cameras, problem.raw_images, depth=settings.depth)
    return _population_start(problem, settings, box, rng)


def _population_start(problem: _Problem, settings: FitSettings, box: SearchBox,
                      rng: np.random.Generator) -> Start:
    """A start without a prior in ``box``: :func:`start.generic_population`."""
    n_c = problem.tables.n_params
    _check_box(box, n_c)
    c_std = np.asarray(problem.model.c_std, dtype=np.float64)
    return Start(box=box, seed=start.generic_population(box, n_c, settings.pop_size, c_std,
                                                        settings.init_c_sigmas, rng))


def _check_box(box: SearchBox, n_c: int) -> None:
    if box.low.size not in (n_c + 6, n_c + 7):
        raise UsageError(f"the search box has {box.low.size} genes, the model needs {n_c + 6} "
                         f"(or {n_c + 7} with the depth gene)")


@dataclass(frozen=True, eq=False)
class _Search:
    """Where the ask/tell loop ended: the optimiser's state; active, the cameras (objectives) of the
    final generations; multi, still multi-objective; region, the switch's; history, the best summed
    error per generation; warps, spent so far (the start's included); switch_after, the generation of
    the switch."""

    state: ga.GAState | nsga2.NSGA2State
    active: tuple[int, ...]
    multi: bool
    region: str
    history: tuple[float, ...]
    warps: int
    switch_after: int
    rejected: int = 0
    box: SearchBox | None = None
    reason: str = ""


def _search(problem: _Problem, settings: FitSettings, begin: Start, rng: np.random.Generator) -> _Search:
    """The ask/tell loop: generations of NSGA-II ("moaam" with two or more cameras) or the GA on the
    search objective while the budget allows another population, the mutation step on its schedule;
    at ``switch_after`` the MOO -> SOO switch (:func:`switch.decide`), which may go on single-objective
    on one camera (the depth gene then frozen at the population's median: one camera cannot tell
    depth from scale)."""
    cameras, box, pop_size, ops = problem.cameras, begin.box, settings.pop_size, settings.ops
    n_c = problem.tables.n_params
    depth = box.low.size == n_c + 7
    n_gen_expected = max(problem.budget // (pop_size * len(cameras)), 1)
    switch_after = max(3, n_gen_expected // 4) if settings.switch_after is None else settings.switch_after
    active = tuple(range(len(cameras)))
    multi = settings.mode == "moaam" and len(cameras) > 1
    region = "R1"
    history: list[float] = []
    stacked: dict = {}
    warps = begin.warps
    # the mid-search check: generic fits from a movable start (coarse or landmarks), once, at switch_after
    checkable = settings.reject_flips and begin.half_width is not None
    anchor = None
    if settings.landmark_weight > 0 and begin.landmarks is not None and (
            not settings.anchor_one_camera
            or (len(begin.landmarks) > 1 and sum(lm is not None for lm in begin.landmarks) == 1)):
        anchor = _anchor(begin, n_c, cameras)
    prior = None
    if settings.position_weight > 0 and begin.landmarks is not None and len(cameras) > 1:
        prior = _position_prior(problem.search_tables, begin, n_c, cameras, settings.position_sigma)
    rejected, reason = 0, ""
    init = nsga2.nsga2_init if multi else ga.ga_init
    state = init(box.low, box.high, pop_size, rng, seed=begin.seed, seed_sigma=begin.seed_sigma, ops=ops)
    # the first population is always evaluated, even where the start's probes left too little for it
    while state.F is None or warps + pop_size * len(active) <= problem.budget:
        frac = min(state.generation / max(n_gen_expected - 1, 1), 1.0)
        sigma = settings.sigma_start * (settings.sigma_end / settings.sigma_start) ** frac
        state = replace(state, ops=ga.scheduled(ops, sigma))
        X = nsga2.nsga2_ask(state, rng) if multi else ga.ga_ask(state, rng)
        if active not in stacked:  # the active cameras' images, stacked once for the fused kernel
            stacked[active] = _stacked([problem.search_images[k] for k in active], settings.kernel)
        ev = evaluate(problem.search_tables, X, stacked[active], [cameras[k] for k in active],
                      settings.min_visible, settings.kernel, settings.detrend)
        warps += ev.warps
        F = ev.F
        if anchor is not None:
            F = F + settings.landmark_weight * anchor_costs(problem.search_tables, X, cameras, anchor, active)
        if prior is not None:
            F = F + settings.position_weight * position_costs(problem.search_tables, X, prior)[:, None]
        if multi:
            state = nsga2.nsga2_tell(state, X, F)
            history.append(float(state.F.sum(axis=1).min()))
        else:
            state = ga.ga_tell(state, X, F.sum(axis=1))
            history.append(state.best_f)
        # room for the probes (at most four candidates) and a few generations around a re-posing
        room = warps + (4 * CHECK_PROBES + 3 * pop_size) * len(active) <= problem.budget
        if checkable and state.generation == switch_after and room:
            checkable = False
            best = state.X[_best_multi(state.F, state.rank)] if multi else state.X[0]
            moved, spent = _check_search(problem, settings, begin, best, stacked[active],
                                         [cameras[k] for k in active], rng)
            warps += spent
            if moved is not None:  # a re-posing beat the search so far: start again around it
                box, reason = moved[0], moved[2]
                rejected += 1
                state = init(box.low, box.high, pop_size, rng, seed=moved[1], seed_sigma=begin.seed_sigma,
                             ops=ops)
                continue
        if multi:
            if state.generation == switch_after:
                d = decide(state.X[: pop_size // 2, n_c + YAW_GENE], cameras)
                region = d.region
                if not d.multi:
                    state = nsga2.to_single_objective(state, active.index(d.cameras[0]))
                    active, multi = d.cameras, False
                    if depth:  # one camera cannot tell depth from scale: freeze tz where the views put it
                        tz = float(np.median(state.X[: pop_size // 2, n_c + 6]))
                        state = _freeze_gene(state, n_c + 6, tz)
    return _Search(state=state, active=active, multi=multi, region=region, history=tuple(history),
                   warps=warps, switch_after=switch_after, rejected=rejected, box=box, reason=reason)


def _anchor(begin: Start, n_c: int, cameras) -> LandmarkAnchor:
    """The landmark anchor of a landmarks start: the localiser's points the start was fitted to, each
    camera trusted by the face's slant to it at the start (:func:`anchor.slant_trust`)."""
    trust = slant_trust(_start_slants(begin, n_c, cameras))
    return LandmarkAnchor.from_landmarks(begin.landmarks).trusted(trust)


def _start_slants(begin: Start, n_c: int, cameras) -> np.ndarray:
    """The face's yaw relative to each camera (degrees) at a start's first chromosome."""
    from ..locate.multiview import relative_yaws

    x0 = np.atleast_2d(begin.seed)[0]
    tz = float(x0[n_c + 6]) if x0.size > n_c + 6 else 0.0
    return relative_yaws(x0[n_c:n_c + 6], tz, cameras)


def _position_prior(tables: KernelTables, begin: Start, n_c: int, cameras, sigma: float
                    ) -> PositionPrior | None:
    """The position prior of a landmarks start: the start's head centroid, gained by how far every
    camera sees the start's face from the side (:func:`anchor.profile_gain`); None where some camera
    sees it within PROFILE_FROM_DEG (gain 0)."""
    gain = profile_gain(_start_slants(begin, n_c, cameras))
    if gain <= 0:
        return None
    return PositionPrior.from_chromosome(tables, np.atleast_2d(begin.seed)[0], sigma=sigma, gain=gain)


def _check_search(problem: _Problem, settings: FitSettings, begin: Start, best: np.ndarray, images, cameras,
                  rng: np.random.Generator):
    """The plausibility check in the middle of a generic search: the best chromosome so far against its
    mirror flip and turned-back re-posings (:func:`plausible.rank_start`, a few probes each, on the search
    objective of the cameras in use). Returns (None or (box moved to the winner, its chromosome, reason),
    warps spent)."""
    depth = best.size == problem.tables.n_params + 7
    whole = start.search_box(problem.model, problem.cameras, None, use_detector=False, depth=depth)
    sigma = begin.seed_sigma if begin.seed_sigma is not None else 0.05 * (whole.high - whole.low)
    ranked = plausible.rank_start(problem.search_tables, best, sigma, images, cameras, rng, low=whole.low,
                                  high=whole.high, n_probe=CHECK_PROBES, min_visible=settings.min_visible,
                                  kernel=settings.kernel, detrend=settings.detrend)
    if not ranked.reason:
        return None, ranked.warps
    box = whole.around(ranked.x, begin.half_width)
    return (box, np.clip(ranked.x, box.low, box.high), ranked.reason), ranked.warps


def _result(problem: _Problem, settings: FitSettings, begin: Start, run: _Search, t0: float,
            moved: str = "") -> FitResult:
    """The result stage: the best chromosome (NSGA-II: the compromise on the first front), optionally
    refined, scored on the plain objective in every camera, with its landmarks and their visibility."""
    tables, cameras, state = problem.tables, problem.cameras, run.state
    box = run.box if run.box is not None else begin.box
    n_c = tables.n_params
    if run.multi:
        best = state.X[_best_multi(state.F, state.rank)]
        front_size = int(np.sum(state.rank == 0))
    else:
        best = state.X[0]
        front_size = 1
    region = run.region
    if settings.mode == "moaam" and len(cameras) > 1 and state.generation < run.switch_after:
        region = decide(state.X[: settings.pop_size // 2, n_c + YAW_GENE], cameras).region
    warps = run.warps
    if settings.refine:
        best, used = refine_local(problem.search_tables, best, [problem.search_images[k] for k in run.active],
                                  [cameras[k] for k in run.active], box, min_visible=settings.min_visible,
                                  n_iter=int(settings.refine_iter))
        warps += used
    final = evaluate(tables, best[None], problem.images, cameras, settings.min_visible, settings.kernel,
                     settings.detrend)
    warps += final.warps
    lms, vis = [], []
    for cam in cameras:
        lm, tri_vis = geometry(tables, best[None], cam)
        lms.append(lm[0])
        vis.append(landmark_visibility(tables, tri_vis)[0])
    if settings.mode == "soaam":
        region = "R1"
    depth = box.low.size == n_c + 7
    C, P = best[:n_c].copy(), best[n_c:n_c + 6].copy()
    for a in (C, P):
        a.setflags(write=False)
    return FitResult(C=C, P=P, landmarks=np.stack(lms), visible=np.stack(vis), errors=final.F[0],
                     mode=settings.mode, region=region, cameras_used=tuple(run.active), warps=warps,
                     generations=state.generation, seconds=time.perf_counter() - t0,
                     front_size=front_size, history=run.history,
                     tz=float(best[n_c + 6]) if depth else 0.0, depth_gene=depth,
                     start_pose=_start_pose(begin, n_c, settings.pop_size),
                     rejected=run.rejected + int(bool(moved)), check=run.reason or moved,
                     start_x=_start_x(begin, settings.pop_size))


def _start_pose(begin: Start, n_c: int, pop_size: int) -> np.ndarray | None:
    """The start's pose genes (6,), or None for a start spread uniformly over a box (no one pose)."""
    seed = np.asarray(begin.seed, dtype=np.float64)
    if seed.ndim == 2 and len(seed) >= pop_size:
        return None
    pose = np.atleast_2d(seed)[0, n_c:n_c + 6].copy()
    pose.setflags(write=False)
    return pose


def _start_x(begin: Start, pop_size: int) -> np.ndarray | None:
    """The start's chromosome, or None for a start spread uniformly over a box."""
    seed = np.asarray(begin.seed, dtype=np.float64)
    if seed.ndim == 2 and len(seed) >= pop_size:
        return None
    x = np.atleast_2d(seed)[0].copy()
    x.setflags(write=False)
    return x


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

