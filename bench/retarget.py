"""``facecast bench retarget``: how far the avatar driven through the ATM lands from the avatar driven by
the true action units, on a held-out performance of the synthetic gamer (paper sec. 5-6). Prints JSON.

Per avatar and per variant (key-expression selector x fine-tuning x ATM fit), over every vertex of every
held-out frame: the distance between ``vertex_map(A0 · C_G)`` and ``avatar.vertices(w_true)``, divided by
the avatar's D_eye. C_G of a held-out frame comes from the gamer model and the frame's ground-truth
landmarks ("truth"), and for the first ``--fit-frames`` frames also from the person-specific MOAAM fit.

The fidelity figures (facecast.retarget.fidelity) compare the enrolment's variant with the avatar
showing what the gamer performed (the performance with the gamer's scale divided out) over the moving
vertices: ``expr_rel_mean`` (whole performance), ``expr_rel_p95`` (95th percentile over sliding one-second
windows: the held-out performance is consecutive frames at PERF_FPS, so a window holds PERF_FPS frames),
``regions``, ``au_error`` (gauges read back from the meshes), ``stages`` (each stage of the chain alone,
stage_errors) and ``asymmetric`` (the one-sided test expressions through the chain, the truth again what
the gamer performed; the asked-for expression is read back too, as "asked"). Each variant also
has ``expr_rel_mean``; the ATM fits are the paper's least squares and PCR and "ridge" (least squares with
its ridge weight chosen by leave-one-out cross-validation on the key expressions, in the avatar's vertices).
Enrolment's follow-along performance (enroll.enrolment.follow_along_prompts, imitated with a generator
of its own, never the held-out performance's) adds pairs to the ATMs, each keyed to the expression the
gamer showed, read back from its own C_G (enroll.enrolment.shown_weights; ``--asked-labels``: to the
asked-for expression, as before the read-back existed): those variants are named
"<fit>+follow" and the enrolment's default is one of them (``default_variant``); the paper's ATM from the
key expressions alone is measured beside it under ``keys_only`` (its fidelity figures, stages and
one-sided expressions), and under ``paper`` with the paper's C_G too (the plain projection of shape and
texture, enroll.gamer.appearance_params with emphasis 1, and the gamer model counted from its key
expressions' mean, not recentred by enroll.enrolment.gamer_offset): the whole paper chain.
``--shape-emphasis`` and ``--no-recentre`` change those two steps of enrolment. ``goal_met``: every
avatar within GOAL_EXPR_MEAN, GOAL_EXPR_P95 and every one-sided expression recognisable (GOAL_GAUGES
within GOAL_AU). The picture strip shows the one-sided
expressions at full weight, then four performance frames.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bench import emit
from facecast.errors import UsageError

DEFAULT_VARIANT = ("hull+units", "truth", "least_squares")
# An ATM that also learnt from enrolment's follow-along performance is named "<method>+follow"; without
# the suffix, the paper's ATM from the key expressions alone.
FOLLOW = "+follow"
ALT_SELECTOR = "maxvol"
SELECTORS = ("hull+units", "hull", ALT_SELECTOR)  # measured side by side; the first is enrolment's
PERF_FPS = 25.0  # the held-out performance: consecutive frames of a trajectory at this rate
ATM_FITS = ("pcr", "least_squares", "ridge")  # measured side by side; the paper's two, then ridge (LOO)
DECODER_STRIDE = 25
GOAL_EXPR_MEAN = 0.10
GOAL_EXPR_P95 = 0.20
GOAL_AU = 0.15  # each eye's closure and each lip corner on the one-sided test expressions
GOAL_GAUGES = ("eye_close_left", "eye_close_right", "lip_corner_left", "lip_corner_right")
ASYM_HELD_OUT = 0.6  # the one-sided test expressions are also shown at this weight


@dataclass(frozen=True)
class RetargetBench:
    """What to measure. avatars: names (empty = all); frames: held-out frames (consecutive, at PERF_FPS);
    fit_frames: how many of them also go through the person-specific fit; decoder_frames: a second
    performance on which the stage measurement fits its ideal decoders; avatar_variance, gamer_variance:
    the models' kept variance (None: enrolment's defaults); follow_frames: the enrolment's follow-along
    performance (None: enrolment's default; 0: the key expressions alone); follow_balanced: its prompts'
    units dealt in shuffled rounds (enroll.enrolment.follow_along_prompts); relabel: the follow-along ATMs
    learn what the gamer showed (enroll.enrolment.shown_weights), False: what was asked; strip: PNG path
    or None."""

    seed: int = 0
    avatars: tuple[str, ...] = ()
    k: int = 28
    hdb_frames: int = 4000
    frames: int = 300
    fit_frames: int = 0
    budget_warps: int = 6000
    decoder_frames: int = 240
    avatar_variance: float | None = None
    gamer_variance: float | None = None
    shape_weight: float | None = None
    shape_emphasis: float | None = None
    recentre: bool = True
    follow_frames: int | None = None
    follow_balanced: bool = True
    relabel: bool = True
    cache: Path | None = None
    strip: Path | None = None
    quiet: bool = False


def retarget_error(pred: np.ndarray, truth: np.ndarray, d_eye) -> dict:
    """Vertex distances between two animations of one avatar, in units of its D_eye.

    pred, truth: (n_frames, n_vertices, 3); d_eye: a number or (n_frames,) per-frame eye distances.
    Returns {"err_mean": mean over all vertices and frames, "err_p95": 95th percentile of the same
    distances, "err_frame_p95": 95th percentile over frames of each frame's mean}.
    """
    P = np.asarray(pred, dtype=np.float64)
    T = np.asarray(truth, dtype=np.float64)
    if P.shape != T.shape or P.ndim != 3 or P.shape[2] != 3:
        raise UsageError(f"predicted and true vertices must both be (n_frames, n_vertices, 3), got "
                         f"{P.shape} and {T.shape}")
    d = np.broadcast_to(np.asarray(d_eye, dtype=np.float64), (P.shape[0],))
    if not np.all(np.isfinite(d)) or np.any(d <= 0):
        raise UsageError("D_eye must be a positive distance")
    err = np.linalg.norm(P - T, axis=-1) / d[:, None]
    return {"err_mean": float(err.mean()), "err_p95": float(np.percentile(err, 95)),
            "err_frame_p95": float(np.percentile(err.mean(axis=1), 95))}


def compare_selectors(C: np.ndarray, k: int, rng: np.random.Generator, n_random: int = 10) -> dict:
    """Reconstruction of the whole database C (n_frames, m) from the k key expressions of each selector.

    Returns {name: {"indices", "reconstruction_error", "seconds"}} for hull, maxvol and farthest,
    "random": the mean and spread of the error over n_random random selections, and "hull_n_dims": the
    principal dimensions the hull was taken in.
    """
    from facecast.retarget.select import (
        hull_candidates,
        reconstruction_error,
        select_farthest,
        select_hull,
        select_maxvol,
        select_random,
    )

    out: dict = {}
    for name, pick in (("hull", lambda: select_hull(C, k)), ("maxvol", lambda: select_maxvol(C, k)),
                       ("farthest", lambda: select_farthest(C, k, rng))):
        t0 = time.perf_counter()
        idx = pick()
        out[name] = {"indices": np.asarray(idx).tolist(),
                     "reconstruction_error": reconstruction_error(C, idx),
                     "seconds": time.perf_counter() - t0}
    errs = [reconstruction_error(C, select_random(C, k, rng)) for _ in range(int(n_random))]
    out["random"] = {"reconstruction_error": float(np.mean(errs)),
                     "reconstruction_error_sd": float(np.std(errs)), "n": int(n_random)}
    out["hull_n_dims"] = int(hull_candidates(C, k)[1])
    return out


def compare_atms(CG_keys: np.ndarray, CA_keys: np.ndarray, CG_test: np.ndarray, truth_vertices: np.ndarray,
                 vertices, d_eye, time_apply: bool = True) -> dict:
    """Least squares against PCR on a held-out performance.

    CG_keys: (k, m), CA_keys: (k, n) the key expressions; CG_test: (n_frames, m); truth_vertices:
    (n_frames, n_vertices, 3) the avatar driven by the truth; vertices: C_A (n_frames, n) -> (n_frames,
    n_vertices, 3). Returns {method: retarget_error(...) + {"n_components"[, "apply_us"]}}.
    """
    from facecast.retarget.atm import atm_apply_us, fit_least_squares, fit_pcr

    out = {}
    for name, fit in (("least_squares", fit_least_squares), ("pcr", fit_pcr)):
        atm = fit(CG_keys, CA_keys)
        pred = vertices(atm.apply(np.asarray(CG_test, dtype=np.float64)))
        res = retarget_error(pred, truth_vertices, d_eye)
        res["n_components"] = int(atm.n_components)
        if time_apply:
            res["apply_us"] = atm_apply_us(atm)
        out[name] = res
    return out


def _errors(am, atm, CG: np.ndarray, V_true: np.ndarray) -> np.ndarray:
    """(n_frames, n_vertices) vertex distances / D_eye; atm None: CG already holds C_A."""
    V = am.vertex_map.vertices(CG if atm is None else atm.apply(CG))
    return np.linalg.norm(V - V_true, axis=-1) / am.d_eye


def oracle_CA(avatar, am, w_true: np.ndarray) -> np.ndarray:
    """C_A (n_frames, n) of the avatar's own frontal renders of the true expressions."""
    from enroll.database import frontal_camera, frontal_sample, model_params

    cam = frontal_camera(avatar.landmarks(np.zeros(w_true.shape[1])), 128)
    shapes = np.stack([avatar.landmarks(w) for w in w_true])
    samples = [frontal_sample(avatar.mesh(w), s, cam) for w, s in zip(w_true, shapes, strict=True)]
    return model_params(am.model, shapes, [im for im, _ in samples], np.stack([lm for _, lm in samples]))


def _perform(head, style, weights: np.ndarray, cameras, rng: np.random.Generator):
    """The synthetic gamer performing ``weights`` (n_frames, n_aus) in its own way -> (captures, the
    expression shown in the avatar's units (n_frames, n_aus): performed ÷ the gamer's scale, in [0, 1]).

    Enrolment calibrates the gamer's scale away (the key expressions pair the gamer's imitation with the
    asked-for weights), so what the avatar should show is the performance with the scale divided out."""
    from enroll.gamer import imitate, synthetic_capture

    caps, shown = [], []
    for w in weights:
        done = imitate(style, w, rng)
        caps.append(synthetic_capture(head, done, cameras, rng))
        shown.append(np.clip(done / style.scale, 0.0, 1.0))
    return caps, np.stack(shown)


def _stats(err: np.ndarray) -> dict:
    """retarget_error's statistics from (n_frames, n_vertices) distances already divided by D_eye."""
    return {"err_mean": float(np.mean(err)), "err_p95": float(np.percentile(err, 95)),
            "err_frame_p95": float(np.percentile(np.mean(err, axis=-1), 95))}


@dataclass(frozen=True, eq=False)
class FidelitySetup:
    """One avatar's reference for the fidelity figures. neutral: (n_vertices, 3); keys: (k, n_vertices, 3)
    the avatar's database meshes; mask: (n_vertices,) moving vertices; regions: name -> mask."""

    neutral: np.ndarray
    keys: np.ndarray
    mask: np.ndarray
    regions: dict


def fidelity_setup(avatar, am) -> FidelitySetup:
    """The moving vertices and face regions of a studio avatar (HeadModel) and its AvatarModel."""
    from facecast.retarget.fidelity import reference_masks

    zero = np.zeros(am.weights.shape[1])
    neutral = avatar.vertices(zero)
    keys = np.stack([avatar.vertices(w) for w in am.weights])
    mask, regions = reference_masks(neutral, avatar.au_deltas, keys, avatar.landmarks(zero), am.d_eye)
    return FidelitySetup(neutral=neutral, keys=keys, mask=mask, regions=regions)


def fidelity(avatar, setup: FidelitySetup, V_out: np.ndarray, V_true: np.ndarray, window: int) -> dict:
    """facecast.retarget.fidelity.expression_report for one avatar's animation (n_frames, n_vertices, 3)."""
    from facecast.retarget.fidelity import expression_report
    from facecast.studio.expressions import ACTION_UNITS

    return expression_report(V_out, V_true, setup.neutral, setup.mask, setup.regions, window,
                             avatar.au_deltas, ACTION_UNITS)


def _decoder(X: np.ndarray, V: np.ndarray, mask: np.ndarray, ridge: float = 1e-6):
    """The best affine map from parameters X (n, p) to the masked vertices of V (n, n_vertices, 3),
    fitted by (barely) ridge-regularised least squares -> function X' (n', p) -> (n', n_vertices, 3)
    with the unmasked vertices at zero."""
    mu_x = X.mean(axis=0)
    Y = V[:, mask].reshape(len(V), -1)
    mu_y = Y.mean(axis=0)
    Xc = X - mu_x
    scale = max(float(np.mean(Xc**2)), 1e-300)
    B = np.linalg.solve(Xc.T @ Xc + ridge * scale * len(X) * np.eye(X.shape[1]), Xc.T @ (Y - mu_y))

    def apply(Xn: np.ndarray) -> np.ndarray:
        out = np.zeros((len(Xn),) + V.shape[1:])
        out[:, mask] = (mu_y + (Xn - mu_x) @ B).reshape(len(Xn), -1, 3)
        return out

    return apply


def _key_span(setup: FidelitySetup, V_true: np.ndarray) -> np.ndarray:
    """Each true frame replaced by its nearest affine combination of the key meshes (masked vertices)."""
    m = setup.mask
    K = setup.keys[:, m].reshape(len(setup.keys), -1)
    mu = K.mean(axis=0)
    _, sv, Vt = np.linalg.svd(K - mu, full_matrices=False)
    B = Vt[: int(np.count_nonzero(sv > 1e-10 * max(sv[0], 1e-300)))] if sv.size else Vt[:0]
    T = V_true[:, m].reshape(len(V_true), -1) - mu
    out = np.array(V_true)
    out[:, m] = (mu + (T @ B.T) @ B).reshape(len(V_true), -1, 3)
    return out


def _vertex_map_range(am, setup: FidelitySetup, V_true: np.ndarray) -> np.ndarray:
    """vertex_map(C) with each frame's C chosen by least squares to match the true masked vertices."""
    vm = am.vertex_map
    rows = (3 * np.flatnonzero(setup.mask)[:, None] + np.arange(3)).ravel()
    T = (V_true[:, setup.mask] - vm.mean[setup.mask]).reshape(len(V_true), -1)
    C, *_ = np.linalg.lstsq(vm.D[rows], T.T, rcond=None)
    return vm.vertices(C.T)


def stage_errors(am, atm, setup: FidelitySetup, V_true: np.ndarray, CG: np.ndarray, CA_oracle: np.ndarray,
                 decoder_data: tuple[np.ndarray, np.ndarray, np.ndarray]) -> dict:
    """Where the expression is lost: relative expression error of each stage alone, the others true.

    V_true: (n_frames, n_vertices, 3); CG: (n_frames, m) the gamer model's parameters of the frames;
    CA_oracle: (n_frames, n) the avatar model's parameters of its own renders of the true expressions;
    decoder_data: (CG, CA_oracle, V_true) of another performance, on which the ideal decoders are fitted.

    - key_set: each frame as the nearest affine combination of the key meshes;
    - avatar_aam: CA_oracle through the best affine decoder to vertices (not the vertex map);
    - vertex_map: the vertex map at the parameters that best match each frame;
    - oracle: the vertex map at CA_oracle (the avatar's model and vertex map together);
    - gamer_aam: CG through the best affine decoder to vertices;
    - atm: the vertex map at A0 · CG against the vertex map at CA_oracle (error ÷ the true expression);
    - full: the whole chain, vertex map at A0 · CG.
    """
    from facecast.retarget.fidelity import relative_error

    N, m = setup.neutral, setup.mask

    def rel(V: np.ndarray, truth: np.ndarray = V_true) -> float:
        err = np.linalg.norm(V[:, m] - truth[:, m], axis=-1).sum()
        return float(err / np.linalg.norm(V_true[:, m] - N[m], axis=-1).sum())

    CG_d, CA_d, V_d = decoder_data
    V_full = am.vertex_map.vertices(atm.apply(CG))
    V_oracle = am.vertex_map.vertices(CA_oracle)
    return {
        "key_set": rel(_key_span(setup, V_true)),
        "avatar_aam": rel(_decoder(CA_d, V_d, m)(CA_oracle)),
        "vertex_map": rel(_vertex_map_range(am, setup, V_true)),
        "oracle": relative_error(V_oracle, V_true, N, m),
        "gamer_aam": rel(_decoder(CG_d, V_d, m)(CG)),
        "atm": rel(V_full, V_oracle),
        "full": relative_error(V_full, V_true, N, m),
    }


def asymmetric_report(avatar, am, atm, setup: FidelitySetup, CG: np.ndarray, CA_oracle: np.ndarray,
                      weights: dict, performed: np.ndarray | None = None) -> dict:
    """The one-sided test expressions through the chain: expression -> {"gauges": gauge -> {"out",
    "oracle", "true", "asked"} read back from the meshes, "recognisable": every GOAL_GAUGES gauge within
    GOAL_AU of "true"}.

    CG: (n_expr, m) the gamer's parameters of each; CA_oracle: (n_expr, n); weights: name -> (n_aus,) the
    expressions asked for; performed: (n_expr, n_aus) what the gamer showed in the avatar's units (the
    truth, as for the performance: the gamer's own imitation noise is no retargeting error), None: the
    asked weights are the truth.
    """
    from facecast.retarget.fidelity import gauge_readings
    from facecast.studio.expressions import ACTION_UNITS

    W = np.stack(list(weights.values()))
    T = W if performed is None else np.asarray(performed, dtype=np.float64)
    V = {"out": am.vertex_map.vertices(atm.apply(CG)), "oracle": am.vertex_map.vertices(CA_oracle),
         "true": np.stack([avatar.vertices(w) for w in T]),
         "asked": np.stack([avatar.vertices(w) for w in W])}
    read = {k: gauge_readings(v, setup.neutral, setup.mask, avatar.au_deltas, ACTION_UNITS)
            for k, v in V.items()}
    out = {}
    for i, name in enumerate(weights):
        g = {gauge: {k: float(read[k][gauge][i]) for k in V} for gauge in read["true"]}
        ok = all(abs(g[x]["out"] - g[x]["true"]) <= GOAL_AU for x in GOAL_GAUGES)
        out[name] = {"gauges": g, "recognisable": bool(ok)}
    return out


def run_retarget(cfg: RetargetBench) -> dict:
    """Run the benchmark -> the JSON-able result (and the picture strip when cfg.strip is set)."""
    from enroll.avatar import studio_avatar
    from enroll.database import default_cache_dir, load_or_build_human
    from enroll.enrolment import (
        EnrolSettings,
        capture_synthetic_follow,
        capture_synthetic_keys,
        enrol_avatar,
        enrol_player,
        fit_player_atm,
        follow_along_prompts,
        key_expressions,
        synthetic_gamer,
    )
    from enroll.gamer import build_gamer_database, from_truth, gamer_params
    from facecast.retarget.atm import atm_apply_us
    from facecast.retarget.fidelity import relative_error, window_frames
    from facecast.studio.avatars import AVATAR_NAMES
    from facecast.studio.expressions import ACTION_UNITS, asymmetric_expressions, expression_trajectory

    t0 = time.perf_counter()
    names = list(cfg.avatars) or list(AVATAR_NAMES)
    bad = [n for n in names if n not in AVATAR_NAMES]
    if bad:
        raise UsageError(f"unknown avatar(s) {bad}; choose from {', '.join(AVATAR_NAMES)}")
    if cfg.frames < 1 or cfg.fit_frames < 0 or cfg.fit_frames > cfg.frames:
        raise UsageError("--frames must be >= 1 and --fit-frames between 0 and --frames")
    cache = cfg.cache or default_cache_dir()
    base = EnrolSettings()
    settings = EnrolSettings(
        k=cfg.k, hdb_frames=cfg.hdb_frames, budget_warps=cfg.budget_warps,
        avatar_variance=base.avatar_variance if cfg.avatar_variance is None else cfg.avatar_variance,
        variance=base.variance if cfg.gamer_variance is None else cfg.gamer_variance,
        shape_weight=base.shape_weight if cfg.shape_weight is None else cfg.shape_weight,
        shape_emphasis=base.shape_emphasis if cfg.shape_emphasis is None else cfg.shape_emphasis,
        recentre=cfg.recentre,
        follow_frames=base.follow_frames if cfg.follow_frames is None else cfg.follow_frames,
        follow_balanced=cfg.follow_balanced)
    if settings.follow_frames < 0:
        raise UsageError("--follow-frames must be 0 (off) or more")
    head, style = synthetic_gamer(cfg.seed)
    from enroll.enrolment import stereo_cameras

    cameras = stereo_cameras()

    # Held-out performance: intended expressions w_true, shown in the gamer's own way.
    prng = np.random.default_rng([cfg.seed, 901])
    # Consecutive frames at the camera's rate, so that a one-second window holds PERF_FPS frames.
    w_true = np.asarray(expression_trajectory(cfg.frames, prng, fps=PERF_FPS), dtype=np.float64)
    perf, w_shown = _perform(head, style, w_true, cameras, prng)
    window = window_frames(PERF_FPS)
    # A second, more varied performance for the stage measurement's ideal decoders (one frame a second),
    # and the one-sided test expressions.
    drng = np.random.default_rng([cfg.seed, 905])
    w_dec = np.asarray(expression_trajectory(cfg.decoder_frames * DECODER_STRIDE, drng, units=ACTION_UNITS),
                       dtype=np.float64)[::DECODER_STRIDE]
    dec_perf, w_dec = _perform(head, style, w_dec, cameras, drng)
    # At full weight they match designed key expressions; at ASYM_HELD_OUT they are in no key.
    full = asymmetric_expressions()
    asym = {**full, **{f"{name}_{ASYM_HELD_OUT:g}": ASYM_HELD_OUT * w for name, w in full.items()}}
    arng = np.random.default_rng([cfg.seed, 906])
    asym_perf, asym_shown = _perform(head, style, np.stack(list(asym.values())), cameras, arng)
    # Enrolment's follow-along: prompts from their own stream (enroll.enrolment.FOLLOW_STREAM), imitated
    # with a generator of its own, so the held-out performance is never trained on.
    follow = None
    if settings.follow_frames > 0:
        prompts = follow_along_prompts(settings.follow_frames, settings.follow_seed,
                                      settings.follow_balanced)
        follow = capture_synthetic_follow(head, style, prompts, np.random.default_rng([cfg.seed, 907]),
                                          cameras, quiet=cfg.quiet)
    sets = ("", FOLLOW) if follow is not None else ("",)
    default = DEFAULT_VARIANT[:2] + (DEFAULT_VARIANT[2] + sets[-1],)

    out: dict = {"k": cfg.k, "hdb_frames": cfg.hdb_frames, "frames": cfg.frames, "seed": cfg.seed,
                 "fps": PERF_FPS, "window_frames": window, "avatar_variance": settings.avatar_variance,
                 "gamer_variance": settings.variance, "shape_weight": settings.shape_weight,
                 "shape_emphasis": settings.shape_emphasis, "recentre": settings.recentre,
                 "follow_frames": settings.follow_frames, "follow_balanced": settings.follow_balanced,
                 "relabel": cfg.relabel,
                 "default_variant": "/".join(default),
                 "selectors": {}, "avatars": {}}
    hdb = load_or_build_human(cache, cfg.hdb_frames, settings.hdb_seed, variance=settings.hdb_variance)
    out["m_human"] = int(hdb.C.shape[1])
    comparison = compare_selectors(hdb.C, cfg.k, np.random.default_rng([cfg.seed, 904]), n_random=10)
    out["database_reconstruction"] = {name: v["reconstruction_error"] for name, v in comparison.items()
                                      if isinstance(v, dict)}
    out["hull_n_dims"] = comparison["hull_n_dims"]
    # With k - 1 >= m every selection spans the whole space and scores 0; half the modes still discriminates.
    from facecast.retarget.select import reconstruction_error

    half = max(1, out["m_human"] // 2)
    out[f"database_reconstruction_{half}_modes"] = {
        name: reconstruction_error(hdb.C, np.asarray(v["indices"]), n_modes=half)
        for name, v in comparison.items() if isinstance(v, dict) and "indices" in v}
    gamer: dict = {}
    for selector in SELECTORS:
        keys = key_expressions(cache, replace(settings, selector=selector), cfg.quiet, selector)
        out["selectors"][selector] = {"reconstruction_error": keys.reconstruction_error,
                                      "frames": keys.frames.tolist()}
        avatars = {n: enrol_avatar(n, keys, settings, quiet=cfg.quiet) for n in names}
        krng = np.random.default_rng([cfg.seed, 902])
        caps = capture_synthetic_keys(head, style, keys.weights, krng, cameras)
        want_fit = cfg.budget_warps > 0
        enr = enrol_player("bench", list(avatars.values()), caps, cache,
                           settings if want_fit else replace(settings, budget_warps=0), krng, "truth",
                           quiet=cfg.quiet, follow=follow)
        dbs = {"truth": enr.database}
        if enr.fitted is not None:
            dbs["none"] = build_gamer_database(caps, enr.fitted, variance=settings.variance,
                                               shape_weight=settings.shape_weight,
                                               shape_emphasis=settings.shape_emphasis)
            fit_err = [np.mean(np.linalg.norm(f.landmarks2d - c.truth_landmarks2d, axis=-1))
                       for f, c in zip(enr.fitted, caps, strict=True)]
            out["selectors"][selector]["generic_fit_px"] = float(np.mean(fit_err))
        def params_of(model, captures, lam=settings.shape_emphasis):
            return np.stack([gamer_params(model, c, from_truth(c), lam) for c in captures])

        for ft, gdb in dbs.items():
            CG = params_of(gdb.model, perf)
            CG_follow = None if follow is None else enr.follow_CG if ft == "truth" else \
                params_of(gdb.model, follow.captures)
            gamer[(selector, ft)] = (gdb, CG, CG_follow)
            if (selector, ft) == DEFAULT_VARIANT[:2]:
                gamer["decoder"] = params_of(gdb.model, dec_perf)
                gamer["asymmetric"] = params_of(gdb.model, asym_perf)
                if settings.shape_emphasis != 1.0 or enr.offset is not None:
                    # the paper's C_G: the plain projection, counted from the key expressions' mean
                    back = 0.0 if enr.offset is None else enr.offset
                    gamer["paper"] = (params_of(gdb.model, caps, 1.0) + back,
                                      params_of(gdb.model, perf, 1.0) + back)
        for n, am in avatars.items():
            gamer[(selector, "avatar", n)] = am

    fit_CG = {}
    if cfg.fit_frames:
        from enroll.gamer import gray
        from facecast.fit.fitter import FitSettings, fit_frame

        gdb = gamer[DEFAULT_VARIANT[:2]][0]
        frng = np.random.default_rng([cfg.seed, 903])
        fit = FitSettings(mode="moaam", budget_warps=cfg.budget_warps)
        t_fit = time.perf_counter()
        fit_CG = np.stack([np.asarray(fit_frame(gdb.model, [gray(i) for i in c.images], list(c.cameras),
                                                rng=frng, settings=fit).C)
                           for c in perf[:cfg.fit_frames]])
        out["person_specific_fit_s_per_frame"] = (time.perf_counter() - t_fit) / cfg.fit_frames

    apply_us = None
    for n in names:
        avatar = studio_avatar(n)
        V_true = np.stack([avatar.vertices(w) for w in w_true])
        V_shown = np.stack([avatar.vertices(w) for w in w_shown])
        res: dict = {"variants": {}}
        setup = fidelity_setup(avatar, gamer[(DEFAULT_VARIANT[0], "avatar", n)])
        for selector in SELECTORS:
            am = gamer[(selector, "avatar", n)]
            for ft in ("truth", "none"):
                if (selector, ft) not in gamer:
                    continue
                gdb, CG, CG_follow = gamer[(selector, ft)]
                for method in [m + x for x in sets for m in ATM_FITS]:
                    atm = fit_player_atm(gdb.C_G, am, method.removesuffix(FOLLOW),
                                         *((CG_follow, follow.prompts) if method.endswith(FOLLOW) else ()),
                                         relabel=cfg.relabel)
                    stats = _stats(_errors(am, atm, CG, V_true))
                    stats["n_components"] = atm.n_components
                    stats["ridge"] = atm.ridge
                    V_out = am.vertex_map.vertices(atm.apply(CG))
                    stats["expr_rel_mean"] = relative_error(V_out, V_shown, setup.neutral, setup.mask)
                    res["variants"][f"{selector}/{ft}/{method}"] = stats
                    if follow is not None and (selector, ft, method) == DEFAULT_VARIANT:
                        # the paper's ATM from the keys alone, side by side with enrolment's default
                        CA_or = oracle_CA(avatar, am, w_shown)
                        dec = (gamer["decoder"], oracle_CA(avatar, am, w_dec),
                               np.stack([avatar.vertices(w) for w in w_dec]))
                        before = fidelity(avatar, setup, V_out, V_shown, window)
                        before["stages"] = stage_errors(am, atm, setup, V_shown, CG, CA_or, dec)
                        before["asymmetric"] = asymmetric_report(
                            avatar, am, atm, setup, gamer["asymmetric"],
                            oracle_CA(avatar, am, asym_shown), asym, asym_shown)
                        before["recognisable"] = all(v["recognisable"] for v in before["asymmetric"].values())
                        res["keys_only"] = before
                    if (selector, ft, method) == default:
                        res.update(stats)
                        res.update(fidelity(avatar, setup, V_out, V_shown, window))
                        dec = (gamer["decoder"], oracle_CA(avatar, am, w_dec),
                               np.stack([avatar.vertices(w) for w in w_dec]))
                        CA_or = oracle_CA(avatar, am, w_shown)
                        res["stages"] = stage_errors(am, atm, setup, V_shown, CG, CA_or, dec)
                        res["asymmetric"] = asymmetric_report(
                            avatar, am, atm, setup, gamer["asymmetric"],
                            oracle_CA(avatar, am, asym_shown), asym, asym_shown)
                        if "paper" in gamer:  # the paper's chain: its C_G, its ATM from the keys
                            CGk_p, CG_p = gamer["paper"]
                            V_p = am.vertex_map.vertices(fit_player_atm(CGk_p, am).apply(CG_p))
                            paper = fidelity(avatar, setup, V_p, V_shown, window)
                            res["paper"] = {k: paper[k] for k in ("expr_rel_mean", "expr_rel_p95", "regions")}
                        res["n_avatar"] = atm.n_avatar
                        res["n_gamer"] = atm.n_gamer
                        key_fit = np.linalg.norm(atm.apply(gdb.C_G) - am.C_A) / np.linalg.norm(am.C_A)
                        res["key_relative_error"] = float(key_fit)
                        if apply_us is None:
                            apply_us = atm_apply_us(atm)
                        if len(fit_CG):
                            res["fit"] = _stats(_errors(am, atm, fit_CG, V_true[:cfg.fit_frames]))
                            # the chain from the person-specific fit's C_G, and from the truth's on the
                            # same frames
                            nf = cfg.fit_frames
                            res["fit"]["expr_rel_mean"] = relative_error(
                                am.vertex_map.vertices(atm.apply(fit_CG)), V_shown[:nf], setup.neutral,
                                setup.mask)
                            res["fit"]["truth_expr_rel_mean"] = relative_error(
                                V_out[:nf], V_shown[:nf], setup.neutral, setup.mask)
                        if cfg.strip is not None and n == names[0]:
                            rows = [(c, g, w) for c, g, w in zip(asym_perf, gamer["asymmetric"],
                                                                 asym.values(), strict=True)][:len(full)]
                            picks = np.linspace(0, len(perf) - 1, min(4, len(perf))).astype(int)
                            rows += [(perf[i], CG[i], w_true[i]) for i in picks]
                            _strip(cfg.strip, rows, avatar, am, atm, list(full) + [""] * len(picks))
        am = gamer[(DEFAULT_VARIANT[0], "avatar", n)]
        res["d_eye_m"] = am.d_eye
        # Baselines: the avatar left neutral, and the floor set by the avatar's own model (C_A measured
        # on the avatar's renders of the true expressions, then the vertex map).
        neutral = avatar.vertices(np.zeros(w_true.shape[1]))
        res["neutral"] = _stats(np.linalg.norm(neutral[None] - V_true, axis=-1) / am.d_eye)
        res["oracle"] = _stats(_errors(am, None, oracle_CA(avatar, am, w_true), V_true))
        res["recognisable"] = all(v["recognisable"] for v in res["asymmetric"].values())
        res["goal_met"] = bool(res["expr_rel_mean"] <= GOAL_EXPR_MEAN and res["expr_rel_p95"] <= GOAL_EXPR_P95
                               and res["recognisable"])
        if "keys_only" in res:
            k_o = res["keys_only"]
            k_o["goal_met"] = bool(k_o["expr_rel_mean"] <= GOAL_EXPR_MEAN
                                   and k_o["expr_rel_p95"] <= GOAL_EXPR_P95 and k_o["recognisable"])
        out["avatars"][n] = res
    out["atm_apply_us"] = apply_us
    out["goal"] = {"expr_rel_mean": GOAL_EXPR_MEAN, "expr_rel_p95": GOAL_EXPR_P95, "au_abs": GOAL_AU,
                   "au_gauges": list(GOAL_GAUGES)}
    out["goal_met"] = all(v["goal_met"] for v in out["avatars"].values())
    out["seconds"] = time.perf_counter() - t0
    return out


def _strip(path: Path, rows, avatar, am, atm, labels) -> None:
    """PNG rows: gamer frame (left camera) | avatar through the ATM | avatar from the true action units.

    rows: (capture, C_G (m,), true weights (n_aus,)) per row; labels: a caption per row ("" for none)."""
    import cv2

    from enroll.database import STUDIO_LIGHT, frontal_camera
    from facecast.gl.render import render
    from facecast.mesh import Mesh

    h = 240
    cam = frontal_camera(avatar.landmarks(np.zeros(avatar.n_aus)), h, fill=0.55)
    pictures = []
    for (cap, cg, w), label in zip(rows, labels, strict=True):
        g = np.ascontiguousarray(np.asarray(cap.images[0]))
        g = cv2.resize(g, (int(round(g.shape[1] * h / g.shape[0])), h))
        if label:
            cv2.putText(g, label, (6, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1, cv2.LINE_AA)
        through = am.mesh(atm.apply(cg))
        truth = Mesh(vertices=avatar.vertices(w), faces=avatar.faces, uv=avatar.uv, texture=avatar.texture)
        a = render(through, cam, STUDIO_LIGHT, background=(40, 40, 40)).rgb
        b = render(truth, cam, STUDIO_LIGHT, background=(40, 40, 40)).rgb
        pictures.append(np.concatenate([g, a, b], axis=1))
    rows = pictures
    strip = np.concatenate(rows, axis=0)
    labels = ("gamer (left camera)", "avatar through the ATM", "avatar from the truth")
    x = 0
    for label, width in zip(labels, (rows[0].shape[1] - 2 * h, h, h), strict=True):
        cv2.putText(strip, label, (x + 6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
        x += width
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.ascontiguousarray(strip[..., ::-1]))


def retarget(parser):
    """facecast bench retarget --json out.json [--seed S --avatar NAME --k K]"""
    parser.add_argument("--json", type=Path, default=None, help="write the result here too")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--avatar", action="append", default=[], help="avatar name (repeatable; default all)")
    parser.add_argument("--k", type=int, default=28, help="number of key expressions")
    parser.add_argument("--hdb-frames", type=int, default=4000, help="frames of the human database")
    parser.add_argument("--frames", type=int, default=300,
                        help=f"held-out performance frames, consecutive at {PERF_FPS:g} fps")
    parser.add_argument("--fit-frames", type=int, default=0,
                        help="held-out frames also run through the person-specific MOAAM (slow)")
    parser.add_argument("--budget", type=int, default=6000,
                        help="MOAAM budget in warps per frame (0: skip the no-fine-tune variant)")
    parser.add_argument("--decoder-frames", type=int, default=240,
                        help="frames of the second performance the stage measurement fits its decoders on")
    parser.add_argument("--avatar-variance", type=float, default=None,
                        help="variance the avatar model keeps (default: enrolment's)")
    parser.add_argument("--gamer-variance", type=float, default=None,
                        help="variance the gamer model keeps (default: enrolment's)")
    parser.add_argument("--shape-weight", type=float, default=None,
                        help="the gamer model's shape weight (default: enrolment's)")
    parser.add_argument("--shape-emphasis", type=float, default=None,
                        help="how many times C_G from known landmarks weighs the shape against the texture "
                             "(default: enrolment's; 1: the plain projection)")
    parser.add_argument("--no-recentre", action="store_true",
                        help="keep the gamer model's parameters counted from its key expressions' mean")
    parser.add_argument("--follow-frames", type=int, default=None,
                        help="frames of enrolment's follow-along performance the ATMs also learn from "
                             "(default: enrolment's; 0: the key expressions alone)")
    parser.add_argument("--follow-unbalanced", action="store_true",
                        help="the follow-along's units drawn independently for each expression, not dealt in "
                             "shuffled rounds (enrolment's follow-along before)")
    parser.add_argument("--asked-labels", action="store_true",
                        help="the follow-along ATMs learn the asked-for expressions, not those the gamer "
                             "showed (enrolment before the read-back)")
    parser.add_argument("--cache", type=Path, default=None, help="cache directory")
    parser.add_argument("--strip", type=Path, default=None,
                        help="picture strip PNG (default: next to --json, else retarget_strip.png)")
    parser.add_argument("--quiet", action="store_true")

    def run(args) -> int:
        strip = args.strip or (args.json.with_suffix(".png") if args.json else Path("retarget_strip.png"))
        cfg = RetargetBench(seed=args.seed, avatars=tuple(args.avatar), k=args.k,
                            hdb_frames=args.hdb_frames, frames=args.frames, fit_frames=args.fit_frames,
                            budget_warps=args.budget, decoder_frames=args.decoder_frames,
                            avatar_variance=args.avatar_variance, gamer_variance=args.gamer_variance,
                            shape_weight=args.shape_weight, shape_emphasis=args.shape_emphasis,
                            recentre=not args.no_recentre, follow_frames=args.follow_frames,
                            follow_balanced=not args.follow_unbalanced,
                            relabel=not args.asked_labels, cache=args.cache, strip=strip, quiet=args.quiet)
        result = run_retarget(cfg)
        result["strip"] = str(strip)
        emit(result, args.json, indent=1)
        return 0

    return run
