"""Enrolment end to end, apart from argument parsing: avatars from the key expressions, then a player's
gamer database, model, ATMs and profile. The CLI (enroll/commands.py) and the benchmark call these.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from facecast.errors import DataError, UsageError
from facecast.progress import Progress
from facecast.retarget.atm import ATM, fit_least_squares, fit_pcr, fit_ridge_cv

from .avatar import (
    AvatarModel,
    avatar_database,
    avatar_dir,
    build_avatar_model,
    export_key_meshes,
    load_avatar,
    save_avatar,
)
from .database import KeyExpressions, load_or_build_human, select_keys
from .gamer import (
    FINE_TUNE,
    SHAPE_EMPHASIS,
    GamerDatabase,
    GamerStyle,
    Localised,
    StereoCapture,
    build_gamer_database,
    from_files,
    from_truth,
    gamer_identity,
    gamer_style,
    imitate,
    load_or_build_generic,
    localise,
    recentre,
    synthetic_capture,
    write_landmark_files,
)
from .profile import AVATAR_FILE_KEY, PlayerProfile, make_ranges, save_profile, sha256_file

ATM_METHODS = ("least_squares", "pcr", "ridge")
# The follow-along performance plays at the cameras' rate. Its prompts come from their own random stream
# (FOLLOW_STREAM with the follow seed), apart from the performances the benchmarks hold out.
FOLLOW_FPS = 25.0
FOLLOW_STREAM = 0x666F6C6C
# Its pace (seconds each expression is held, and each change takes): brisker than a held-out performance,
# so that 8 s show ~18 different expressions. On the synthetic gamer (seed 0, cartoon and ogre, 175-200
# frames) this pace beat the trajectories' default pace in 3 of 4 cases (ATM fitted by least squares).
FOLLOW_HOLD_S = (0.08, 0.3)
FOLLOW_TRANSITION_S = (0.16, 0.32)
# Its single-unit and combined expressions deal the units in shuffled rounds, so every unit is shown
# several times. Drawn independently, 200 frames showed jaw_open in 5 and lip_corner_pull, lip_stretch
# and lip_pucker in none (> 0.1); those units' ATM columns then rested on a few key expressions and
# followed their read-back labels closely (one frame's jaw label moved seed 7's error by 0.03; seed 7's
# true jaw labels alone took it from 0.17 to 0.04).
FOLLOW_BALANCED = True
# `facecast enroll gamer` starts the generic fits from this localiser's landmarks where it is installed: on
# the synthetic gamer (two seeds, 12 key expressions, three key selections) its fitted landmarks were
# closer to the truth than the coarse start's in every case, at a fifth of the time, and the retargeting
# error of a gamer model built from them lower in 4 of the 6; dlib's landmarks were further.
DEFAULT_LOCALISER = "mediapipe"
# shown_weights: the prior sd of what a gamer shows around what was asked, the iterations, and the
# shrinkage of the forward model's residual covariance. On the synthetic gamer (seed 0, cartoon, 28 keys +
# 200 follow-along frames) the read-back halved the label error (mean |asked - shown| 0.037 -> 0.015 on
# the asked units) and the ATM's held-out relative expression error fell from 0.40 to 0.28; 0.05-0.3 for
# the prior and 1-3 iterations were within 0.06 of each other, 3 iterations best. With C_G from the
# shape-weighed projection (gamer.SHAPE_EMPHASIS) 10 iterations beat 3 on seeds 0 and 1 (every avatar,
# with the gamer model recentred: 0.092-0.141 -> 0.074-0.099 and 0.116-0.122 -> 0.110-0.114).
SHOWN_PRIOR_SD = 0.1
SHOWN_ITERATIONS = 10
SHOWN_SHRINK = 0.1


@dataclass(frozen=True)
class EnrolSettings:
    """Sizes of everything enrolment builds. The defaults are the paper's; tests shrink them."""

    k: int = 28
    selector: str = "hull+units"
    hdb_frames: int = 4000
    hdb_seed: int = 0
    hdb_variance: float = 0.98
    generic_identities: int = 12
    generic_expressions: int = 4
    generic_seed: int = 0
    budget_warps: int = 6000
    pop_size: int = 60
    variance: float = 1.0  # the gamer model: every mode, cut to the Frame budget (gamer.MAX_GAMER_PARAMS)
    avatar_variance: float = 1.0  # every mode: k - 1 parameters, so the vertex map is exact on the keys
    shape_weight: float = 4.0  # the gamer model's shape weight (gamer.SHAPE_WEIGHT)
    # C_G of captures with known landmarks weighs the shape this many times the texture
    # (gamer.SHAPE_EMPHASIS; 1: the plain projection, AAM.params)
    shape_emphasis: float = SHAPE_EMPHASIS
    # With a follow-along, the gamer model's parameters are counted from the expression the avatars'
    # key expressions show on average (gamer_offset), so that each linear ATM needs no constant term
    # (bench retarget seeds 0 / 1: 0.094-0.103 / 0.178-0.181 -> 0.074-0.099 / 0.110-0.114, as close as an
    # affine ATM, without a constant in the profile or on the wire).
    recentre: bool = True
    fit_init: str | None = None  # fit_frame's init ("coarse", "box", "landmarks"); None: see localiser
    # The real-face localiser (a facecast.locate backend name) whose landmarks start the generic fits
    # (init "landmarks" unless fit_init says otherwise); None: no localiser, the fitter's default start.
    localiser: str | None = None
    # The prompted follow-along performance (FollowAlong) the ATMs also learn from: its length in frames
    # at FOLLOW_FPS (0: the paper's ATM from the key expressions alone) and the seed of its prompts.
    # 400 frames (16 s): over seeds 0-3, 5, 7, 9, 11 the balanced follow-along at 200 / 400 frames left
    # the worst avatar's mean at most 0.144 / 0.104 and met both goals on 5 / 6 seeds (independent draws
    # at 200: 0.188, 3 seeds); at 400 held-out seeds 4 and 6 meet both too.
    follow_frames: int = 400
    follow_seed: int = 0
    follow_balanced: bool = FOLLOW_BALANCED  # follow_along_prompts' balanced

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def key_expressions(cache_dir: str | os.PathLike, settings: EnrolSettings, quiet: bool = False,
                    selector: str | None = None) -> KeyExpressions:
    """The H-database (cached) and its k key expressions."""
    bars: list[Progress] = []

    def progress(i: int) -> None:  # a bar only when the database is really built, not read from the cache
        if not bars:
            bars.append(Progress(settings.hdb_frames, "human database (rendering)", quiet=quiet))
        bars[0].advance()

    try:
        db = load_or_build_human(cache_dir, settings.hdb_frames, settings.hdb_seed,
                                 variance=settings.hdb_variance, progress=progress)
    finally:
        for bar in bars:
            bar.close()
    return select_keys(db, settings.k, selector or settings.selector, rng=np.random.default_rng(0))


def enrol_avatar(name: str, keys: KeyExpressions, settings: EnrolSettings,
                 replacements: dict[int, np.ndarray] | None = None,
                 export_dir: str | os.PathLike | None = None, quiet: bool = False) -> AvatarModel:
    """The avatar database and model of one studio avatar (replacements: key index -> edited vertices)."""
    from .avatar import studio_avatar

    avatar = studio_avatar(name)
    with Progress(keys.k, f"avatar {name}", quiet=quiet) as bar:
        db = avatar_database(avatar, name, keys, replacements, progress=lambda i: bar.advance())
    if export_dir is not None:
        export_key_meshes(db, avatar, export_dir)
    return build_avatar_model(avatar, db, variance=settings.avatar_variance)


def ensure_avatars(names: Sequence[str], avatars_dir: str | os.PathLike, cache_dir: str | os.PathLike,
                   settings: EnrolSettings, quiet: bool = False) -> list[AvatarModel]:
    """Load each avatar from ``avatars_dir``; build (and save) the ones not there yet."""
    out, keys = [], None
    for name in names:
        d = avatar_dir(avatars_dir, name)
        if (d / "avatar.npz").is_file():
            out.append(load_avatar(d))
            continue
        if keys is None:
            keys = key_expressions(cache_dir, settings, quiet)
        am = enrol_avatar(name, keys, settings, quiet=quiet)
        save_avatar(am, d)
        out.append(am)
    first = out[0]
    for am in out[1:]:
        if am.weights.shape != first.weights.shape or not np.array_equal(am.weights, first.weights):
            raise DataError(f"avatars {first.name!r} and {am.name!r} were built from different key "
                            "expressions; rebuild them with the same --k and selector")
    return out


def describe_weights(w: np.ndarray, top: int = 3) -> str:
    """'jaw_open 0.82, brow_lower 0.40' for an AU vector (n_aus,): the strongest action units."""
    from facecast.studio.expressions import ACTION_UNITS

    order = np.argsort(-np.asarray(w))[:top]
    parts = [f"{ACTION_UNITS[i]} {w[i]:.2f}" for i in order if w[i] > 0.05]
    return ", ".join(parts) if parts else "neutral"


def fit_atm(CG: np.ndarray, CA: np.ndarray, method: str = "least_squares", metric=None) -> ATM:
    """The linear ATM (n, m) from the key expressions' C_G (k, m) and C_A (k, n).

    method: "least_squares" and "pcr" are the paper's; "ridge" is least squares with a ridge weight chosen
    by leave-one-out cross-validation on the key expressions, the errors measured in ``metric`` (n, n)
    (avatar_metric: in the avatar's vertices; None: in C_A)."""
    if method == "pcr":
        return fit_pcr(CG, CA)
    if method == "least_squares":
        return fit_least_squares(CG, CA)
    if method == "ridge":
        return fit_ridge_cv(CG, CA, metric=metric)
    raise UsageError(f"unknown ATM method {method!r}; choose one of {', '.join(ATM_METHODS)}")


def follow_along_prompts(n_frames: int, seed: int = 0, balanced: bool = FOLLOW_BALANCED) -> np.ndarray:
    """The follow-along performance the avatar shows and the gamer imitates: (n_frames, n_aus) weights,
    consecutive frames at FOLLOW_FPS of a trajectory over every action unit, one-sided ones included.
    balanced: its single-unit and combined expressions deal the units in shuffled rounds
    (expression_trajectory's ``balanced``); False: independent draws, the follow-along before."""
    from facecast.studio.expressions import ACTION_UNITS, expression_trajectory

    if int(n_frames) < 1:
        raise UsageError(f"a follow-along performance needs at least one frame, got {n_frames}")
    rng = np.random.default_rng([FOLLOW_STREAM, int(seed)])
    return np.asarray(expression_trajectory(int(n_frames), rng, fps=FOLLOW_FPS, units=ACTION_UNITS,
                                            hold_s=FOLLOW_HOLD_S, transition_s=FOLLOW_TRANSITION_S,
                                            balanced=bool(balanced)),
                      dtype=np.float64)


@dataclass(frozen=True, eq=False)
class FollowAlong:
    """The gamer imitating a prompted performance. prompts: (n, n_aus) what the avatar showed, frame by
    frame; captures: n StereoCapture, the gamer's face at each prompt. The gamer model is not built from
    them: they only add (C_G, C_A) pairs to the ATMs."""

    prompts: np.ndarray
    captures: tuple[StereoCapture, ...]

    def __post_init__(self) -> None:
        p = np.asarray(self.prompts, dtype=np.float64)
        if p.ndim != 2 or len(p) != len(self.captures):
            raise DataError(f"a follow-along needs one capture per prompt, got {len(self.captures)} for "
                            f"prompts of shape {p.shape}")


def capture_synthetic_follow(head, style: GamerStyle, prompts: np.ndarray, rng: np.random.Generator,
                             cameras=None, quiet: bool = True) -> FollowAlong:
    """The synthetic gamer imitating each prompt (n, n_aus) of a follow-along in front of the stereo pair."""
    cameras = cameras or stereo_cameras()
    caps = []
    with Progress(len(prompts), "follow-along (imitating)", quiet=quiet) as bar:
        for w in np.asarray(prompts, dtype=np.float64):
            caps.append(synthetic_capture(head, imitate(style, w, rng), cameras, rng))
            bar.advance()
    return FollowAlong(prompts=np.array(prompts, dtype=np.float64), captures=tuple(caps))


def prompted_params(am: AvatarModel, prompts: np.ndarray) -> np.ndarray:
    """The avatar's C_A for expressions it was never rendered in: prompts (n, n_aus) -> (n, n_params).

    The avatar's meshes are an affine function of the action units (blendshapes); that function is
    fitted on the key expressions' meshes (the vertex map at their C_A), and each prompt's mesh taken
    back through the vertex map by least squares (minimum norm). The vertex map reproduces the prompt's
    mesh wherever the key expressions span its action units, and the result agrees with the keys' C_A
    on their vertices (see row_space)."""
    W = np.asarray(prompts, dtype=np.float64)
    keys_w = np.asarray(am.weights, dtype=np.float64)
    if W.ndim != 2 or W.shape[1] != keys_w.shape[1]:
        raise DataError(f"prompts must be (n, {keys_w.shape[1]}) action-unit weights, got {W.shape}")
    vm = am.vertex_map
    V = vm.vertices(am.C_A).reshape(am.k, -1)
    X = np.concatenate([np.ones((am.k, 1)), keys_w], axis=1)
    B, *_ = np.linalg.lstsq(X, V, rcond=None)  # (1 + n_aus, 3 n_vertices)
    target = np.concatenate([np.ones((len(W), 1)), W], axis=1) @ B - vm.mean.reshape(-1)
    C, *_ = np.linalg.lstsq(vm.D, target.T, rcond=1e-10)  # minimum norm: no near-empty directions
    return C.T


def row_space(am: AvatarModel, C_A: np.ndarray) -> np.ndarray:
    """C_A (..., n) without the directions the vertex map ignores: the same vertices, minimum norm."""
    D = np.asarray(am.vertex_map.D, dtype=np.float64)
    P = np.linalg.pinv(D, rcond=1e-10) @ D
    return np.asarray(C_A, dtype=np.float64) @ P.T


def follow_along_CG(model, follow: FollowAlong, fine_tune: str, rng: np.random.Generator,
                    quiet: bool = True, track=None,
                    shape_emphasis: float = SHAPE_EMPHASIS) -> tuple[np.ndarray, np.ndarray]:
    """C_G of each follow-along frame under the gamer model -> (CG (n_kept, m), kept (n_kept,) indices).

    fine_tune "truth": from the synthetic gamer's true landmarks, as the key expressions were; otherwise
    the gamer model tracks the performance with the tracker, and frames where the track was lost
    (error above the tracker's lost_error, after re-initialising) are left out. track: the tracker's
    facecast.fit.tracker.TrackSettings (None: its defaults, the paper's tracker); shape_emphasis: of the
    "truth" parameters (gamer.gamer_params)."""
    from facecast.fit.objective import KernelTables
    from facecast.fit.tracker import TrackSettings, track_frame

    from .gamer import gamer_params, gray

    if fine_tune == "truth":
        CG = np.stack([gamer_params(model, c, from_truth(c), shape_emphasis) for c in follow.captures])
        return CG, np.arange(len(CG))
    track = TrackSettings() if track is None else track
    tables = KernelTables.from_model(model)
    prior, rows, kept = None, [], []
    with Progress(len(follow.captures), "follow-along (tracking)", quiet=quiet) as bar:
        for i, cap in enumerate(follow.captures):
            res = track_frame(model, [gray(im) for im in cap.images], list(cap.cameras), prior, rng=rng,
                              settings=track, tables=tables)
            prior = res
            if res.error <= track.lost_error and np.all(np.isfinite(res.C)):
                rows.append(np.asarray(res.C, dtype=np.float64))
                kept.append(i)
            bar.advance()
    if not rows:
        raise DataError("the gamer model lost the face in every follow-along frame; enrol again in better "
                        "light, or with --follow-frames 0")
    return np.stack(rows), np.asarray(kept)


def shown_weights(CG: np.ndarray, prompts: np.ndarray, prior_sd: float = SHOWN_PRIOR_SD,
                  iterations: int = SHOWN_ITERATIONS, shrink: float = SHOWN_SHRINK) -> np.ndarray:
    """What the gamer really showed at each prompt, read back from their own parameters -> (n, n_aus).

    CG: (n, m) the gamer's parameters of the key expressions and follow-along frames; prompts: (n, n_aus)
    what each asked for. A gamer imitates every prompt a little differently (weaker, stronger, unevenly),
    and an ATM fitted to the prompts learns those differences as if they were expression. Here a forward
    model C_G ≈ c0 + w · G is fitted over all frames (least squares, prompts as w), and each frame's
    asked-for units are re-estimated from its C_G under that model (generalised least squares, residual
    covariance shrunk towards its diagonal by ``shrink``) with the prompt as a prior of ``prior_sd``;
    units not asked for stay 0. Repeated ``iterations`` times, the model refitted on the new weights.
    Returns the prompts unchanged when there are too few frames for the model (n < 2 (n_aus + 1)).
    """
    X = np.asarray(CG, dtype=np.float64)
    P = np.asarray(prompts, dtype=np.float64)
    if X.ndim != 2 or P.ndim != 2 or len(X) != len(P):
        raise DataError(f"need CG (n, m) and prompts (n, n_aus) with one row per frame, got {X.shape} "
                        f"and {P.shape}")
    if not (prior_sd > 0 and np.isfinite(prior_sd)) or not 0.0 <= shrink <= 1.0 or int(iterations) < 0:
        raise UsageError(f"prior_sd must be positive, shrink in [0, 1] and iterations >= 0, got "
                         f"{prior_sd!r}, {shrink!r}, {iterations!r}")
    n, m = X.shape
    if n < 2 * (P.shape[1] + 1):
        return P.copy()
    W = P.copy()
    for _ in range(int(iterations)):
        Pa = np.concatenate([np.ones((n, 1)), W], axis=1)
        G, *_ = np.linalg.lstsq(Pa, X, rcond=None)  # (1 + n_aus, m)
        R = X - Pa @ G
        S = np.cov(R.T).reshape(m, m)
        S = (1.0 - shrink) * S + shrink * np.diag(np.diag(S))
        S += 1e-12 * max(float(np.trace(S)) / m, 1e-300) * np.eye(m)
        Si = np.linalg.inv(S)
        c0, Gm = G[0], G[1:]
        out = np.zeros_like(P)
        for j in range(n):
            a = np.flatnonzero(P[j] > 0)
            if a.size == 0:
                continue
            Ga = Gm[a]
            M = Ga @ Si @ Ga.T + np.eye(a.size) / prior_sd**2
            b = Ga @ Si @ (X[j] - c0 - P[j] @ Gm)
            try:
                out[j, a] = P[j, a] + np.linalg.solve(M, b)
            except np.linalg.LinAlgError:  # a residual covariance singular to working precision
                out[j, a] = P[j, a] + np.linalg.lstsq(M, b, rcond=None)[0]
        W = np.clip(out, 0.0, None)
    return W


def fit_player_atm(CG_keys: np.ndarray, am: AvatarModel, method: str = "least_squares",
                   CG_follow: np.ndarray | None = None, prompts: np.ndarray | None = None,
                   relabel: bool = True) -> ATM:
    """One avatar's ATM from the key expressions (CG_keys (k, m) against am.C_A), and, when given, the
    follow-along pairs (CG_follow (n, m) against prompted_params(am, prompts (n, n_aus))).

    Without a follow-along this is the paper's ATM (fit_atm on the keys). With one, every target is taken
    to the vertex map's row space first (row_space: the same meshes), so that the fit spends nothing on
    directions no vertex follows, and the map is fitted on all k + n pairs at once. relabel (with a
    follow-along): the targets are the expressions the gamer showed (shown_weights over the keys' and
    the follow-along's weights) instead of those asked for; False: the asked-for ones."""
    if CG_follow is None or prompts is None or len(CG_follow) == 0:
        return fit_atm(CG_keys, am.C_A, method, avatar_metric(am))
    CG = np.concatenate([np.asarray(CG_keys, dtype=np.float64), np.asarray(CG_follow, dtype=np.float64)])
    if relabel:
        W = shown_weights(CG, np.concatenate([np.asarray(am.weights, dtype=np.float64),
                                              np.asarray(prompts, dtype=np.float64)]))
        return fit_atm(CG, prompted_params(am, W), method, avatar_metric(am))
    CA = np.concatenate([row_space(am, am.C_A), prompted_params(am, prompts)])
    return fit_atm(CG, CA, method, avatar_metric(am))


def gamer_offset(CG: np.ndarray, avatars: Sequence[AvatarModel], weights: np.ndarray) -> np.ndarray:
    """The gamer parameters (m,) to count C_G from so that linear ATMs need no constant term.

    CG: (n, m) the key expressions' and follow-along frames' C_G; weights: (n, n_aus) what each showed
    (shown_weights). Every avatar's C_A is a linear function of the action units counted from the mean of
    its key expressions (C_A = 0 there); a gamer's C_G is counted from the mean of what they showed for
    the keys, which differs from what was asked (imitation noise, clipping). An affine map
    ``C_A = A·C_G + b`` is fitted per avatar, and the offset u is the one gamer-side shift that takes every
    constant term away at once, ``A·u + b ≈ 0``, least squares in the avatars' vertices (all avatars are
    built from the same key expressions, so one shift serves them all). Then ``C_G − u`` maps linearly."""
    X = np.asarray(CG, dtype=np.float64)
    rows, rhs = [], []
    for am in avatars:
        atm = fit_least_squares(X, prompted_params(am, weights), affine=True)
        D = np.asarray(am.vertex_map.D, dtype=np.float64)
        bias = atm.mean_a - atm.A0 @ atm.mean_g
        rows.append(D @ atm.A0)
        rhs.append(-D @ bias)
    u, *_ = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)
    return u


def avatar_metric(am: AvatarModel) -> np.ndarray:
    """(n, n) D^T D of the avatar's vertex map: a C_A difference e costs e^T M e, its squared vertex error."""
    D = np.asarray(am.vertex_map.D, dtype=np.float64)
    return D.T @ D


def unit_map(CG: np.ndarray, weights: np.ndarray):
    """The player's action-unit map (protocol UnitMap) learned on the key expressions -> (map, ridge).

    CG: (k, m) their gamer parameters; weights: (k, n_aus) the action units each key expression asks for
    (the avatar database's), so the map, like the ATMs, calibrates the player's own way of imitating away.
    """
    from facecast.studio.expressions import ACTION_UNITS

    from .arkit import fit_unit_map

    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] > len(ACTION_UNITS):
        raise DataError(f"key-expression weights must be (k, <= {len(ACTION_UNITS)}), got {w.shape}")
    return fit_unit_map(CG, w, ACTION_UNITS[:w.shape[1]])


@dataclass(frozen=True, eq=False)
class Enrolment:
    """The outcome of enrolling one player: the profile plus what it was made from."""

    profile: PlayerProfile
    database: GamerDatabase
    captures: tuple[StereoCapture, ...]
    located: tuple[Localised, ...]
    fitted: tuple[Localised, ...] | None
    follow_CG: np.ndarray | None = None  # (n, m) the follow-along frames' C_G the ATMs learnt from
    follow_prompts: np.ndarray | None = None  # (n, n_aus) their prompts
    # (m,) gamer_offset the gamer model was recentred by (C_G here = C_G of the keys' model - offset),
    # None when it was not
    offset: np.ndarray | None = None


def synthetic_gamer(seed: int = 0):
    """The studio's held-out gamer as (head, style): the same person and way of imitating for a seed."""
    from facecast.studio.expressions import ACTION_UNITS

    from .database import studio_head

    head = studio_head(gamer_identity(seed))
    return head, gamer_style(np.random.default_rng([seed, 77]), len(ACTION_UNITS))


def stereo_cameras():
    from facecast.studio.rig import paper_rig, stereo_pair

    return stereo_pair(paper_rig()).cameras


def capture_synthetic_keys(head, style: GamerStyle, weights: np.ndarray, rng: np.random.Generator,
                           cameras=None, on_key: Callable[[int], None] | None = None) -> list[StereoCapture]:
    """The synthetic gamer imitating each key expression (weights (k, n_aus)) in front of the stereo pair."""
    cameras = cameras or stereo_cameras()
    caps = []
    for i, w in enumerate(weights):
        if on_key is not None:
            on_key(i)
        caps.append(synthetic_capture(head, imitate(style, w, rng), cameras, rng))
    return caps


def default_localiser() -> str | None:
    """:data:`DEFAULT_LOCALISER` where its backend is installed, else None (the coarse start)."""
    from facecast.locate import BackendMissingError, get_localiser

    try:
        get_localiser(DEFAULT_LOCALISER)
    except BackendMissingError:
        return None
    return DEFAULT_LOCALISER


def fit_start(settings: EnrolSettings, localiser=None) -> tuple[dict, object]:
    """The generic fits' start: (fit options for :func:`enroll.gamer.localise`, the localiser or None).

    A localiser (given, or named by settings.localiser) makes the start init "landmarks" unless
    settings.fit_init names another; init "landmarks" without any localiser is a UsageError.
    """
    if localiser is None and settings.localiser is not None:
        from facecast.locate import get_localiser

        localiser = get_localiser(settings.localiser)
    init = settings.fit_init or ("landmarks" if localiser is not None else None)
    if init == "landmarks" and localiser is None:
        raise UsageError("the landmark start needs a real-face localiser: set the enrolment's localiser "
                         "(--localiser NAME) or choose another fit_init")
    return ({} if init is None else {"init": init}), localiser


def enrol_player(player: str, avatars: Sequence[AvatarModel], captures: Sequence[StereoCapture],
                 cache_dir: str | os.PathLike, settings: EnrolSettings, rng: np.random.Generator,
                 fine_tune: str = "truth", work_dir: str | os.PathLike | None = None,
                 confirm: Callable[[str], None] | None = None, method: str = "least_squares",
                 avatar_hashes: dict[str, str] | None = None, generic=None, quiet: bool = False,
                 localiser=None,
                 review: Callable[[Path, Sequence[StereoCapture]], None] | None = None,
                 follow: FollowAlong | None = None) -> Enrolment:
    """Localise every key-expression capture with the generic MOAAM, fine-tune, build the gamer model,
    one ATM per avatar and the profile (not yet saved). ``generic`` overrides the cached generic model;
    ``localiser`` (a facecast.locate Localiser) overrides the one settings.localiser names. ``follow``:
    the gamer's follow-along performance (capture_synthetic_follow, or cameras); the ATMs learn from its
    frames too (fit_player_atm), the gamer model does not; None: the key expressions alone.

    fine_tune: "truth" (synthetic gamer: landmarks replaced by the ground truth), "files" (.pts files in
    work_dir that the user may correct; ``confirm`` is called with a prompt before they are read back),
    "browser" (the same .pts files, corrected on a page: ``review(work_dir, captures)`` returns once the
    user accepted them) or "none" (the generic fit as it is). With "truth" the generic fit still runs when
    settings.budget_warps > 0, and its mean landmark error against the truth goes into the profile's info
    (budget 0 skips it).
    """
    if fine_tune not in FINE_TUNE:
        raise UsageError(f"--fine-tune must be one of {', '.join(FINE_TUNE)}, got {fine_tune!r}")
    if fine_tune in ("files", "browser") and work_dir is None:
        raise UsageError(f"--fine-tune {fine_tune} needs a work directory for the .pts files")
    if fine_tune == "browser" and review is None:
        raise UsageError("--fine-tune browser needs the correction page: give --http HOST:PORT")
    k = avatars[0].k
    if len(captures) != k:
        raise DataError(f"{len(captures)} captures for {k} key expressions")
    fitted = None
    if fine_tune != "truth" or settings.budget_warps > 0:
        if generic is None:
            with Progress(settings.generic_identities, "generic model", quiet=quiet) as bar:
                generic = load_or_build_generic(cache_dir, settings.generic_identities,
                                                settings.generic_expressions, settings.generic_seed,
                                                progress=lambda i: bar.advance())
        opts, localiser = fit_start(settings, localiser)
        fitted = []
        with Progress(k, "localising (generic MOAAM)", quiet=quiet) as bar:
            for cap in captures:
                fitted.append(localise(generic, cap, rng, settings.budget_warps, settings.pop_size,
                                       localiser=localiser, **opts))
                bar.advance()
        fitted = tuple(fitted)
    if fine_tune == "truth":
        located = tuple(from_truth(c) for c in captures)
    elif fine_tune == "none":
        located = fitted
    else:
        for i, (cap, loc) in enumerate(zip(captures, fitted, strict=True)):
            write_landmark_files(work_dir, i, cap, loc)
        if fine_tune == "browser":
            review(Path(work_dir), captures)
        elif confirm is not None:
            confirm(f"correct the landmarks in {work_dir} (key*.pts, with the pictures next to them), "
                    "then press Enter")
        located = tuple(from_files(work_dir, i, cap, source=fine_tune) for i, cap in enumerate(captures))
    gdb = build_gamer_database(captures, located, variance=settings.variance,
                               shape_weight=settings.shape_weight, shape_emphasis=settings.shape_emphasis)
    CG_follow, prompts, offset = None, None, None
    if follow is not None and len(follow.captures):
        CG_follow, kept = follow_along_CG(gdb.model, follow, fine_tune, rng, quiet,
                                          shape_emphasis=settings.shape_emphasis)
        prompts = np.asarray(follow.prompts, dtype=np.float64)[kept]
        if settings.recentre:
            CG_all = np.concatenate([gdb.C_G, CG_follow])
            shown = shown_weights(CG_all, np.concatenate([np.asarray(avatars[0].weights, dtype=np.float64),
                                                          prompts]))
            offset = gamer_offset(CG_all, avatars, shown)
            gdb = replace(gdb, model=recentre(gdb.model, offset), C_G=gdb.C_G - offset)
            CG_follow = CG_follow - offset
    atms = {am.name: fit_player_atm(gdb.C_G, am, method, CG_follow, prompts) for am in avatars}
    hashes = {f"{AVATAR_FILE_KEY}{name}": h for name, h in (avatar_hashes or {}).items()}
    info = {"fine_tune": fine_tune, "k": k, "atm": method, "landmarks": gdb.source,
            "follow_frames": 0 if prompts is None else int(len(prompts)),
            "shape_emphasis": settings.shape_emphasis, "recentred": offset is not None}
    if fitted is not None:
        info["fit_start"] = opts.get("init", "default")
        if localiser is not None:
            info["localiser"] = str(getattr(localiser, "name", type(localiser).__name__))
    if fitted is not None and all(c.truth_landmarks2d is not None for c in captures):
        px = [np.mean(np.linalg.norm(f.landmarks2d - c.truth_landmarks2d, axis=-1))
              for f, c in zip(fitted, captures, strict=True)]
        info["generic_fit_px"] = round(float(np.mean(px)), 3)
    units, ridge = unit_map(gdb.C_G, avatars[0].weights)
    info["au_map_ridge"] = ridge
    profile = PlayerProfile(player=player, gamer_model=gdb.model, atms=atms, ranges=make_ranges(gdb.C_G),
                            key_CG=gdb.C_G, model_hashes=hashes, info=info, units=units)
    return Enrolment(profile=profile, database=gdb, captures=tuple(captures), located=located, fitted=fitted,
                     follow_CG=CG_follow, follow_prompts=prompts, offset=offset)


def avatar_file_hashes(avatars_dir: str | os.PathLike, names: Sequence[str]) -> dict[str, str]:
    return {n: sha256_file(Path(avatar_dir(avatars_dir, n)) / "avatar.npz") for n in names}


def save_enrolment(enrolment: Enrolment, profiles_dir: str | os.PathLike) -> Path:
    return save_profile(enrolment.profile, profiles_dir)
