"""Tracking (paper sec. 4.2 and 6.3): each frame is fitted starting around the previous frame's
solution, in a small box and with a small budget; when the error says the face is lost, the frame is
fitted again from scratch (generic search), from a real-face localiser's landmarks when
``TrackSettings.generic_init`` is "landmarks"."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from ..errors import UsageError
from ..geometry import Camera
from .fitter import FitResult, FitSettings, fit_frame
from .objective import KernelTables
from .start import SearchBox, search_box
from .switch import YAW_GENE, decide

PICKS = ("error", "landmarks")  # TrackSettings.pick


@dataclass(frozen=True)
class TrackSettings:
    """budget_warps, pop_size: per tracked frame; seed_c, seed_pose: spread of the seeded population
    (C in units of σ, pose genes in radians / metres / scale); box_c, box_pose: half-widths of the
    search box around the previous solution (same units; the 7th entries are for the depth gene tz,
    used when the prior has one); lost_error: a mean objective above it means
    the track is lost; generic_budget: warps of the re-initialising generic fit (None: its default);
    generic_init: how that generic fit starts (``FitSettings.init``; "landmarks" takes them from
    ``track_frame``'s ``locate``, and the coarse start where there is none); check_every, check_tol: every
    check_every-th frame (0: never) the tracked landmarks are compared with the localiser's (``locate``);
    where they are further off than check_tol in every camera that finds a face (the median point's
    distance over the localiser's face height), the frame is fitted again from the localiser's landmarks
    and that fit kept when it agrees with them better. A track can drift to a wrong pose whose error stays
    under lost_error (on the photo-real takeo gamer, from 57° of yaw back to 8°), and only a look at the
    image from outside the model tells. pixel_step: the tracked search
    samples every pixel_step-th reference pixel (``FitSettings.pixel_step``); scale_range: (low, high)
    bounds on the scale gene of tracked fits, relative to the model's life size (None: only the box
    around the prior). A person-specific model is life size: where one camera carries the fit (the
    face turned well towards it, the MOO -> SOO switch) the face's size in that image tells only the
    ratio of scale to depth, and a scale left free trades against depth and lands the landmarks of
    the other cameras centimetres off. Off by default: on photo-real gamers (bench enrol, 100 frames
    sweeping yaw ±60°, models enrolled from fitted landmarks) a range of ±4 % put 87 % of lenna's frames
    within GTE_mean 0.1 against 81 % without, but 82 % of takeo's against 96 %.
    two_camera_deg: a tracked fit whose prior's yaw is within ±two_camera_deg degrees (rig frame) stays
    multi-objective on every camera for its whole budget instead of taking the MOO -> SOO switch at
    θ_th (:mod:`facecast.fit.switch`); such a track is judged lost on the camera(s) the switch would have
    kept (:func:`track_error`). None (the default): the paper's switch. Generic (re-initialising) fits
    always take the paper's switch. Why: at 22-60° of yaw the switched fit carries one camera; scale and
    depth then trade freely against each other and a few frames on, the other camera's landmarks are
    10-20 px off while the face's true pose scores lower in both cameras (the enrolled model holds the
    truth: a fit from the true landmarks lands within GTE_mean 0.03), i.e. the single-camera search
    drifts. bench enrol (200 frames sweeping yaw ±60°, 90 against None) put these fractions of frames
    within GTE_mean 0.1: takeo 0.955 against 0.525, lenna 0.88 against 0.79, einstein 0.705 against 0.68,
    breakingbad 0.55 against 0.49, the plain studio gamer 0.975 against 0.97, at the same median time per
    frame, with more re-initialisations (the near camera of a two-camera compromise scores a little
    worse than a switched fit's). The default stays the paper's because a caller that judges a result by
    ``result.error`` instead of :func:`is_lost` would read a turned two-camera fit as lost.
    refine_iter: iterations of the local polish (:func:`facecast.fit.fitter.refine_local`, damped
    Gauss-Newton on the search's objective) after each tracked fit's genetic search; 0 (the default): none,
    the paper's tracker. Off by default for its cost: 24 iterations take about 3.6 times the tracked
    fit's CPU time, 8 about 1.6 times (seed 0: 0.70, seed 1: 1.62). Why it helps: 400 warps are 10
    generations of 20, too few to settle the appearance genes. On the
    synthetic studio gamer (seeds 0 and 1, 40 frames sweeping yaw ±20°, model enrolled from the true
    landmarks) the objective at the true C and pose was lower than at the tracked fit in every frame (0.51
    against 0.65), and the tracked C_G drove the ATM to a relative expression error of 1.03 and 2.45
    against 0.22 and 0.79 from the true landmarks; its appearance modes past the first carried no
    expression (zeroing them lowered the error). With 24 iterations: 0.64 and 1.53, GTE_mean median
    0.037 -> 0.010 and 0.029 -> 0.011, no re-initialisation instead of 8 and 7 in 40 frames (seed 2,
    ±40°: 2.71 -> 2.30, 10 -> 0), at about 3.6 times the tracked fit's CPU time (3000 more warps). What
    is left is the objective's: polished from the truth itself, a fit moves to a lower objective and a
    worse expression (0.22 -> 0.37).
    lost_prior: a lost result still seeds the next frame (:func:`next_prior`): its tracked search runs
    and competes with the re-initialising generic fit, the lower judged error kept; False (the default,
    the paper's): the next frame is fitted from scratch. Why: on photo-real gamers (bench enrol, 200
    frames sweeping yaw ±60°) the judged error of a turned face stays over ``lost_error`` even at the
    true pose (the near camera scores 0.8-0.9 beyond 45°, good fits and bad alike), so a track that is
    "lost" there restarts from scratch frame after frame (einstein: 102 of 200 frames) and never gets
    to follow the face; kept as a prior it does. Raising ``lost_error`` with the yaw instead (0.007 per
    degree past θ_th) stopped those restarts but also the ones that recover a drifting track: within
    GTE_mean 0.1 the studio gamer went 0.975 -> 0.84, lenna 0.88 -> 0.725.
    generic_two_camera: the re-initialising generic fits also stay multi-objective on every camera for
    their whole budget (needs ``two_camera_deg``, by which they are judged); False (the default): the
    paper's switch. Why: a switched generic fit of a turned face carries the near camera alone and leaves
    the far one 7-12 px off (einstein and breakingbad beyond 45°), where a fit from the true landmarks
    holds both within 4 px. See bench enrol's figures in its module for both settings.
    pick: how the competing fits of one frame are chosen: the tracked fit against its re-initialisation
    (a lost track) and against the check's refit from the localiser's landmarks. "error" (the default,
    the paper's): the lower :func:`judged_error`, and the check's refit only where it is not lost;
    "landmarks": where the localiser finds the face (``locate``), the one closer to its landmarks
    (:func:`disagreement`), else by the error. Why: beyond 45° of yaw the objective cannot tell a
    good fit from one turned 10-25° too far (on the photo-real einstein gamer, bench enrol: both score
    0.9-1.0 on the near camera, the wrong one often lower), and there every result counts as lost, so
    the check's refit was never kept; the localiser's landmarks in the near camera, 4-5 px off, still
    tell them apart: of 121 frames with two fits, 80 picked by the error were within GTE_mean 0.1, 97
    picked by the landmarks (110 had one within). bench enrol (``follow_settings`` and a check every 5th
    frame, 200 frames; tracker seeds 0, 1, 2), fraction within GTE_mean 0.1 / GTE_max 0.2, "error" ->
    "landmarks": einstein .795/.86 -> .895/.965, .77/.885 -> .865/.955, .82/.89 -> .875/.93; the plain
    studio gamer .97/.98 -> .99/1.0, .985/.99 -> 1.0/.995, .975/.995 -> .985/1.0; lenna .97/1.0 ->
    .925/.965, .985/1.0 -> .995/1.0, .96/.995 -> .98/.995; breakingbad .925/.995 -> .965/1.0, .945/.995
    -> .96/.99; takeo .99/.99 -> .99/.99, .985/.99 -> .995/1.0; photographs never looked at while
    choosing (seeds 0, 1): astronaut .975/.98 -> .995/1.0, .97/.98 -> .975/.99; biden .67/.92 ->
    .785/.975, .66/.92 -> .755/.965; obama3 .95/.965 -> .945/1.0, .975/.995 -> .98/.995.
    Where it loses (lenna, seed 0: 15 frames over 0.1 against 6) the track's far camera was 8-12 px out
    for a few frames running, its error under ``lost_error``, so that no fit competed there.
    With ``generic_init`` "landmarks" the localiser runs no more often (a lost frame's re-initialisation
    needs its landmarks anyway)."""

    budget_warps: int = 400
    pop_size: int = 20
    seed_c: float = 0.3
    seed_pose: tuple[float, ...] = (0.04, 0.06, 0.04, 0.006, 0.006, 0.03, 0.006)
    box_c: float = 1.5
    box_pose: tuple[float, ...] = (0.25, 0.4, 0.25, 0.03, 0.03, 0.15, 0.03)
    lost_error: float = 0.75
    generic_budget: int | None = None
    generic_init: str = "coarse"
    pixel_step: int = 2
    scale_range: tuple[float, float] | None = None
    check_every: int = 0
    check_tol: float = 0.1
    two_camera_deg: float | None = None
    refine_iter: int = 0
    generic_two_camera: bool = False
    lost_prior: bool = False
    pick: str = "error"

    def __post_init__(self) -> None:
        if self.pick not in PICKS:
            raise UsageError(f"pick must be one of {', '.join(PICKS)}, got {self.pick!r}")
        if self.check_every < 0 or not self.check_tol > 0:
            raise UsageError(f"check_every must be >= 0 and check_tol > 0, got {self.check_every}, "
                             f"{self.check_tol}")
        deg = self.two_camera_deg
        if deg is not None and not (np.isfinite(deg) and deg >= 0):
            raise UsageError(f"two_camera_deg must be None or an angle >= 0 in degrees, got {deg!r}")
        if int(self.refine_iter) < 0:
            raise UsageError(f"refine_iter must be >= 0 (0: no local polish), got {self.refine_iter}")
        if self.generic_two_camera and deg is None:
            raise UsageError("generic_two_camera needs two_camera_deg (it says how a turned two-camera fit "
                             "is judged)")


FOLLOW_TWO_CAMERA_DEG = 90.0  # follow_settings' two_camera_deg: every camera at every yaw


def follow_settings(settings: TrackSettings = TrackSettings(), landmarks: bool = False) -> TrackSettings:
    """``settings`` on the path that follows turned faces best in bench enrol (200 frames sweeping yaw
    ±60° on photo-real and plain studio gamers): tracked and re-initialising fits on every camera at every
    yaw (``two_camera_deg`` FOLLOW_TWO_CAMERA_DEG, ``generic_two_camera``), a lost result still seeding
    the next frame (``lost_prior``, :func:`next_prior`), and, with a localiser (``landmarks``),
    re-initialisations from its landmarks and a frame's competing fits chosen by them (``generic_init``
    and ``pick`` "landmarks"). The other fields are kept. TrackSettings' own defaults are the paper's."""
    out = replace(settings, two_camera_deg=FOLLOW_TWO_CAMERA_DEG, lost_prior=True, generic_two_camera=True)
    return replace(out, generic_init="landmarks", pick="landmarks") if landmarks else out


def check_due(settings: TrackSettings, frame: int) -> bool:
    """Whether frame number ``frame`` (0, 1, ...) of a sequence is one whose track is checked against the
    localiser (``settings.check_every``)."""
    return settings.check_every > 0 and frame % settings.check_every == 0


def disagreement(landmarks: np.ndarray, found: Sequence[np.ndarray | None]) -> float:
    """How far fitted landmarks are from a localiser's: per camera with a face, the median point's
    distance over the localiser's face height (its points' vertical extent), and the smallest of these
    (inf where no camera has a face). landmarks: (n_cam, 68, 2); found: per camera (68, 2) or None."""
    best = np.inf
    for fit, loc in zip(np.asarray(landmarks, dtype=np.float64), found, strict=True):
        if loc is None:
            continue
        loc = np.asarray(loc, dtype=np.float64)
        height = max(float(np.ptp(loc[:, 1])), 1.0)
        best = min(best, float(np.median(np.linalg.norm(fit - loc, axis=1))) / height)
    return best


NEVER = 1 << 30  # a switch_after no tracked search reaches
SCALE_GENE = 5  # the scale's place among the pose genes [θx, θy, θz, tx, ty, s(, tz)]


def clamp_gene(box: SearchBox, gene: int, low: float, high: float) -> SearchBox:
    """``box`` with gene ``gene``'s interval cut to [low, high]; where the two do not overlap, the gene's
    interval becomes [low, high] (a prior outside the range is pulled back into it)."""
    lo, hi = np.array(box.low), np.array(box.high)
    a, b = max(lo[gene], float(low)), min(hi[gene], float(high))
    lo[gene], hi[gene] = (a, b) if a <= b else (float(low), float(high))
    return SearchBox(low=lo, high=hi)


def track_error(result: FitResult, cameras: Sequence[Camera]) -> float:
    """The error a track is judged by: ``result.error``, except for a fit that kept every camera with the
    face turned past the switch's θ_th (``TrackSettings.two_camera_deg``), which is judged as the switched
    fit would be, on the camera(s) :func:`switch.decide` picks at the fit's own yaw. The far camera's
    objective of a turned face stays high at the true pose and would otherwise read as a lost track."""
    picked = decide(np.array([result.P[YAW_GENE]]), cameras).cameras
    if not set(picked) < set(result.cameras_used):
        return result.error
    return float(np.mean(np.asarray(result.errors)[list(picked)]))


def judged_error(result: FitResult, cameras: Sequence[Camera], settings: TrackSettings) -> float:
    """:func:`track_error` where ``settings.two_camera_deg`` keeps cameras past the switch, else (the
    paper's switch) ``result.error``."""
    return result.error if settings.two_camera_deg is None else track_error(result, cameras)


def is_lost(result: FitResult, cameras: Sequence[Camera], settings: TrackSettings) -> bool:
    """Whether a tracked result counts as lost (its :func:`judged_error` above ``settings.lost_error``, or
    not finite): the next frame then starts from scratch (see :func:`next_prior`)."""
    err = judged_error(result, cameras, settings)
    return not np.isfinite(err) or err > settings.lost_error


def next_prior(result: FitResult, cameras: Sequence[Camera], settings: TrackSettings) -> FitResult | None:
    """The prior the next frame's :func:`track_frame` starts from: ``result``, or None where it is lost
    (:func:`is_lost`; the next frame is then fitted from scratch), unless ``settings.lost_prior`` keeps
    a lost result as the prior of a tracked search that competes with the re-initialising generic fit."""
    if settings.lost_prior and np.all(np.isfinite(result.x)):
        return result
    return None if is_lost(result, cameras, settings) else result


def track_frame(model, images: Sequence[np.ndarray], cameras: Sequence[Camera], prior: FitResult | None, *,
                rng: np.random.Generator, settings: TrackSettings = TrackSettings(), mode: str = "moaam",
                tables: KernelTables | None = None, depth: bool = False,
                locate: Callable[[], Sequence[np.ndarray | None]] | None = None,
                check: bool = False) -> FitResult:
    """Fit one frame of a sequence. prior: the previous frame's result, or None for the first frame.

    Returns the tracked result, or, when its error exceeds ``settings.lost_error``, a generic fit of
    the same frame with ``reinitialised`` set and the warps of both attempts counted. ``depth``: the
    generic fits also search the depth gene (tracked fits follow the prior's genes). ``locate``: called
    only when a generic fit with ``generic_init="landmarks"`` is needed, it returns this frame's
    landmarks, a (68, 2) pixel array or None per camera. ``check``: this frame's track is compared with
    ``locate``'s landmarks (see ``TrackSettings.check_every`` and :func:`check_due`); a frame fitted again
    for it is ``reinitialised`` too.
    """
    tables = KernelTables.from_model(model) if tables is None else tables
    located: list[list[np.ndarray | None]] = []

    def found() -> list[np.ndarray | None]:  # the localiser runs at most once per frame
        if not located:
            located.append([None] * len(cameras) if locate is None else list(locate()))
        return located[0]

    def generic_fit(init: str = settings.generic_init) -> FitResult:
        fit = FitSettings(mode=mode, budget_warps=settings.generic_budget, depth=depth, init=init,
                          switch_after=NEVER if settings.generic_two_camera else None)
        if init != "landmarks":
            return fit_frame(model, images, cameras, rng=rng, settings=fit, tables=tables)
        return fit_frame(model, images, cameras, rng=rng, settings=fit, tables=tables, landmarks=found())

    def preferred(a: FitResult, b: FitResult) -> bool:  # whether b is kept over a (settings.pick)
        if settings.pick == "landmarks":
            da, db = disagreement(a.landmarks, found()), disagreement(b.landmarks, found())
            if np.isfinite(da) and np.isfinite(db):
                return db < da
        return judged_error(b, cameras, settings) < judged_error(a, cameras, settings)

    if prior is None:
        return generic_fit()
    c_std = np.asarray(model.c_std, dtype=np.float64)
    whole = search_box(model, cameras, None, use_detector=False, depth=prior.depth_gene)
    n_pose = prior.x.size - c_std.size
    half = np.concatenate([settings.box_c * c_std, settings.box_pose[:n_pose]])
    box = whole.around(prior.x, half)
    if settings.scale_range is not None:
        box = clamp_gene(box, c_std.size + SCALE_GENE, *settings.scale_range)
    sigma = np.concatenate([settings.seed_c * c_std, settings.seed_pose[:n_pose]])
    keep = settings.two_camera_deg is not None and \
        abs(np.degrees(float(prior.P[YAW_GENE]))) <= settings.two_camera_deg
    tracked = FitSettings(mode=mode, budget_warps=settings.budget_warps, pop_size=settings.pop_size,
                          pixel_step=settings.pixel_step, switch_after=NEVER if keep else None,
                          refine=settings.refine_iter > 0, refine_iter=max(int(settings.refine_iter), 1))
    res = fit_frame(model, images, cameras, rng=rng, settings=tracked, box=box, prior=prior, seed_sigma=sigma,
                    tables=tables)
    if not is_lost(res, cameras, settings):
        if not check or locate is None:
            return res
        off = disagreement(res.landmarks, found())
        if not off > settings.check_tol or not np.isfinite(off):
            return res
        again = generic_fit("landmarks")
        total = replace(res, warps=res.warps + again.warps, seconds=res.seconds + again.seconds)
        better = disagreement(again.landmarks, found()) < off
        sound = settings.pick == "landmarks" or judged_error(again, cameras, settings) <= settings.lost_error
        if not (sound and better and np.all(np.isfinite(again.x))):
            return total
        return replace(again, warps=total.warps, seconds=total.seconds, reinitialised=True)
    again = generic_fit()
    if not preferred(res, again):
        return replace(res, warps=res.warps + again.warps, seconds=res.seconds + again.seconds)
    return replace(again, warps=res.warps + again.warps, seconds=res.seconds + again.seconds,
                   reinitialised=True)
