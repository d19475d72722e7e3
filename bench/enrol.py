"""``facecast bench enrol [--photo FACE.jpg [--pts FACE.pts]] --json out.json``: the whole chain on a
studio gamer, from rendered captures to a driven avatar, with no ground truth used on the way.

Per gamer (the plain studio gamer under "studio"; with --photo also the photograph's photo-real head
under "photo"): the key expressions are rendered through the stereo pair, written to a capture folder
and read back from it (enroll.captures), and enrolled with fine-tune none (the real-face localiser, the
multi-view start and the generic MOAAM find the landmarks). Then a held-out performance of ``--frames``
frames, whose yaw sweeps ``--yaw`` degrees either way, is tracked with the person-specific model (tracked
fits on both cameras at every yaw, facecast.fit.tracker.TrackSettings.two_camera_deg, or with
``--paper-switch`` the paper's MOO -> SOO switch; lost tracks re-initialised from the localiser's
landmarks, and every CHECK_EVERY-th frame's track checked against them) and drives the avatar through the
ATM.

Figures: ``enrolment`` (the generic fits' landmark error on the captures against the truth, pixels and
NME; the triangulated 3D shape against the studio's: point and depth error in mm), ``tracking``
(gte_mean_le_0.1, gte_max_le_0.2 in the virtual centre camera, ms_per_frame_median, reinitialised) and
``retarget`` (expr_rel_mean: facecast.retarget.fidelity's relative expression error; retarget_err_mean:
mean vertex distance / avatar D_eye against the asked-for expression; expr_rel_mean_true_landmarks: the
same frames' C_G from their true landmarks instead of the tracker, to tell tracking from model error;
expr_rel_key_expressions: the ATM on the very key expressions it was learned on). With
``--truth-enrolment`` the same captures are also enrolled from their true landmarks and tracked
("tracking_truth_enrolment", "retarget_truth_enrolment"): the chain with enrolment's landmark error
substituted by the truth, to tell that error from the tracker's.

Why expr_rel_mean_true_landmarks can exceed 1 with fine-tune none: the key expressions' C_G come from
the fitted landmarks, so the ATM learns their landmark error along with the expressions (on the
photo-real takeo gamer its error on the key expressions themselves was 0.30 against 0.05 from true
landmarks); C_G of frames read from their true landmarks lie off the keys' span, and the ATM,
interpolating 28 keys with 24 parameters, amplifies that (2.2 against 0.31 for a truth-enrolled model).
From the tracker expr_rel_mean stays near 2 even for the truth-enrolled model (takeo, 100 frames: 1.99;
the same frames' C_G read from the tracked landmarks through the enrolment's texture blend instead of
the tracker's C: 1.99; ridge ATMs: 1.97 to 2.2), so it is the tracked landmarks' few pixels of error
that C_G cannot absorb, not the ATM's conditioning.
Tracking figures: ``reinitialised`` counts frames whose generic re-initialisation replaced the tracked
fit, ``restarted`` frames fitted from scratch because the frame before was lost (none with lost_prior),
``cpu_ms_per_frame_*`` the process CPU time of each frame's tracking (the localiser's included).

Why the tracker's settings here (the photo-real heads mapped frontally, PhotoSettings.pose "none", 200
frames; fraction within GTE_mean 0.1 / GTE_max 0.2, worst GTE_mean, CPU per frame against the first):
the paper's restart (a lost frame's successor from scratch) -> lost_prior -> lost_prior and
generic_two_camera:
studio .975/1.0/.124 -> .985/1.0/.125 -> .97/.98/.169 (CPU x1.16, x0.97); takeo .955/1.0/.137 ->
.98/.995/.146 -> .97/.985/.148 (x0.80, x1.06); lenna .88/.965/.18 -> .895/.995/.148 -> .91/.985/.18
(x0.57, x0.67); einstein .705/.905/1.45 -> .77/.90/.233 -> .87/.925/.322 (x1.08, x0.96); breakingbad
.55/.815/.203 -> .535/.845/.219 -> .72/.97/.196 (x0.95, x1.05). With the paper's restart a turned track
was fitted from scratch on 29-102 of 200 frames (einstein 102): beyond 45° the near camera scores over
lost_error even at the true pose. On the heads mapped through the photo's pose (the default), the same
three: studio .97/1.0/.124 -> .985/1.0/.125 -> .97/.98/.169; takeo .97/.99/.159 -> (not run) ->
.99/.99/.130; lenna .955/.995/.16 -> (not run) -> .97/1.0/.136; einstein .69/.895/1.90 ->
.685/.875/.276 -> .79/.86/.28; breakingbad .855/.995/.21 -> .83/.985/.179 -> .92/.995/.156 (CPU per
frame, mean, of the last against the first: x0.95, x1.04, x0.84, x0.83, x1.11). Left: einstein beyond
45° in both directions, two-camera fits turned 10-28° past the face whose objective scores as low.
Competing fits of a frame (the tracked fit, its re-initialisation, the check's refit) are chosen by the
localiser's landmarks (TrackSettings.pick "landmarks"; ``--pick-by-error``: the paper's, the lower judged
error), since beyond 45° the objective scores an over-turned fit as low as the truth; on the same heads,
by the error -> by the landmarks (tracker seed 0, as this bench runs; see facecast.fit.tracker for a
second seed and photographs held out): studio .97/.98/.169 -> .99/1.0/.113, takeo .99/.99/.130 ->
.99/.99/.114, lenna .97/1.0/.136 -> .925/.965/.146, einstein .795/.86/.28 -> .895/.965/.241,
breakingbad .925/.995/.156 -> .965/1.0/.129. Left (einstein, 21 frames over 0.1, 17 of them beyond 45°):
both competing fits 0.10-0.15 off, the far camera's landmarks 5-9 px out, where the localiser finds no
face in that camera or one 20-80 px off.
Prints JSON, asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bench import emit
from facecast import metrics
from facecast.errors import UsageError

PERF_STRIDE = 10  # the held-out frames are every PERF_STRIDE-th frame of an expression trajectory


@dataclass(frozen=True)
class EnrolBench:
    """seed: gamer, captures, performance; k, hdb_frames: the key expressions; frames: held-out frames;
    yaw_deg: the sweep's amplitude; budget_warps: the generic fits' budget; avatar: the driven avatar;
    photo, pts: the photograph for the photo-real gamer (None: the plain studio gamer only);
    localiser: the facecast.locate backend of the enrolment and of the tracker's re-initialisations;
    truth_enrolment: also track with a model enrolled from the captures' true landmarks;
    two_camera_deg: the tracker's TrackSettings.two_camera_deg (None: the paper's MOO -> SOO switch);
    lost_prior: TrackSettings.lost_prior (False: the paper's restart, a lost track's next frame fitted from
    scratch); generic_two_camera: TrackSettings.generic_two_camera (needs two_camera_deg); pick:
    TrackSettings.pick, how a frame's competing fits are chosen ("error": the paper's, the lower judged
    error; "landmarks": the one closer to the localiser's landmarks)."""

    seed: int = 0
    k: int = 28
    hdb_frames: int = 4000
    frames: int = 200
    yaw_deg: float = 60.0
    budget_warps: int = 6000
    avatar: str = "cartoon"
    photo: Path | None = None
    pts: Path | None = None
    localiser: str = "mediapipe"
    cache: Path | None = None
    quiet: bool = False
    truth_enrolment: bool = False
    two_camera_deg: float | None = 90.0
    lost_prior: bool = True
    generic_two_camera: bool = True
    pick: str = "landmarks"


def sweep_pose(pivot: np.ndarray, yaw_deg: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The head turned ``yaw_deg`` about ``pivot`` (3,), with a little pitch and roll -> (R, t)."""
    from facecast.geometry import euler_to_matrix

    a = np.radians([rng.normal(0.0, 3.0), yaw_deg, rng.normal(0.0, 2.0)])
    R = euler_to_matrix(*a)
    return R, rng.normal(0.0, 0.003, 3) - R @ pivot


def performance(head, style, cameras, centre, n_frames: int, yaw_deg: float, rng: np.random.Generator):
    """The gamer performing a held-out expression trajectory while turning: yaw = yaw_deg · sin, one
    full sweep over the frames. -> (captures (left, right), centre views, asked-for weights (n, n_aus),
    shown weights (performed ÷ the gamer's scale))."""
    from enroll.database import STUDIO_LIGHT
    from enroll.gamer import StereoCapture, imitate
    from facecast.geometry import PIVOT_BEHIND_FACE
    from facecast.studio.expressions import expression_trajectory
    from facecast.studio.scene import Scene, render_view

    scene = Scene(light=STUDIO_LIGHT, noise_sigma=1.0)
    w_true = np.asarray(expression_trajectory(n_frames * PERF_STRIDE, rng), dtype=np.float64)[::PERF_STRIDE]
    n_aus = w_true.shape[1]
    pivot = np.asarray(head.landmarks(np.zeros(n_aus))).mean(axis=0) - [0.0, 0.0, PIVOT_BEHIND_FACE]
    caps, centres, shown = [], [], []
    for i, w in enumerate(w_true):
        done = imitate(style, w, rng)
        R, t = sweep_pose(pivot, yaw_deg * np.sin(2 * np.pi * i / max(n_frames, 1)), rng)
        mesh = head.mesh(done)
        views = [render_view(head, done, R, t, cam, scene, rng, mesh=mesh) for cam in (*cameras, centre)]
        caps.append(StereoCapture(images=tuple(v.image for v in views[:-1]), cameras=tuple(cameras),
                                  truth_landmarks2d=np.stack([v.landmarks2d for v in views[:-1]]),
                                  truth_world=np.array(views[0].landmarks_world), performed=done))
        centres.append(views[-1])
        shown.append(np.clip(done / style.scale, 0.0, 1.0))
    return caps, centres, w_true, np.stack(shown)


def frontal_norm(view) -> float:
    """D_eye the face would show frontally in the view's camera (pixels): GTE's normaliser."""
    world = np.asarray(view.landmarks_world, dtype=np.float64)
    depth = float(np.mean(view.camera.to_camera(world)[:, 2]))
    return float(metrics.d_eye(world)) * view.camera.focal / depth


def enrolment_figures(enr, truth_caps) -> dict:
    """The generic fits' landmarks against the captures' truth, and the triangulated shapes against the
    studio's 3D landmarks."""
    px, nme, pt_mm, depth_mm = [], [], [], []
    for f, c in zip(enr.fitted, truth_caps, strict=True):
        px.append(float(np.mean(np.linalg.norm(f.landmarks2d - c.truth_landmarks2d, axis=-1))))
        nme.append(float(np.mean(metrics.nme(f.landmarks2d, c.truth_landmarks2d))))
        err = np.asarray(f.world) - np.asarray(c.truth_world)
        pt_mm.append(float(np.mean(np.linalg.norm(err, axis=-1))) * 1e3)
        # depth: each landmark's z about the face's mean z, so a shift of the whole face does not count
        dz = (f.world[:, 2] - f.world[:, 2].mean()) - (c.truth_world[:, 2] - c.truth_world[:, 2].mean())
        depth_mm.append(float(np.mean(np.abs(dz))) * 1e3)
    relief = float(np.ptp(truth_caps[0].truth_world[:, 2])) * 1e3
    return {"landmark_px_mean": float(np.mean(px)), "landmark_px_worst": float(np.max(px)),
            "nme_mean": float(np.mean(nme)), "nme_worst": float(np.max(nme)),
            "shape_point_err_mm_mean": float(np.mean(pt_mm)),
            "shape_depth_err_mm_mean": float(np.mean(depth_mm)),
            "shape_depth_err_mm_worst": float(np.max(depth_mm)), "face_relief_mm": relief}


def run_gamer(cfg: EnrolBench, head, style, keys, am, avatar, cameras, work: Path, settings, localiser,
              generic) -> dict:
    """Enrol ``head`` from its rendered captures (read back from a capture folder), track the held-out
    performance and drive the avatar -> the gamer's figures."""
    from bench.retarget import fidelity_setup
    from enroll.captures import fit_rng, read_captures, write_captures
    from enroll.enrolment import capture_synthetic_keys, enrol_player
    from enroll.gamer import build_gamer_database, from_truth
    from facecast.capture.rig import virtual_camera

    t0 = time.perf_counter()
    krng = np.random.default_rng([cfg.seed, 902])
    live = capture_synthetic_keys(head, style, keys.weights, krng, cameras)
    write_captures(work, live, keys.weights, "synthetic", fit_rng=krng)
    folder, caps = read_captures(work, keys.weights, cameras)  # what enrolment sees: no ground truth
    enr = enrol_player("bench", [am], caps, settings_cache(cfg), settings, fit_rng(folder, krng), "none",
                       quiet=cfg.quiet, localiser=localiser, generic=generic)
    out = {"enrolment": enrolment_figures(enr, live), "enrol_s": time.perf_counter() - t0}

    prng = np.random.default_rng([cfg.seed, 901])
    centre = virtual_camera(cameras)
    perf, centres, w_true, w_shown = performance(head, style, cameras, centre, cfg.frames, cfg.yaw_deg, prng)
    setup = fidelity_setup(avatar, am)
    runs = [("", enr.profile.gamer_model, enr.database.C_G)]
    if cfg.truth_enrolment:
        # The same captures enrolled from their true landmarks: tracking and retargeting with enrolment's
        # landmark error taken out, to tell it from the tracker's.
        truth = build_gamer_database(live, [from_truth(c) for c in live], variance=settings.variance,
                                     shape_weight=settings.shape_weight)
        runs.append(("_truth_enrolment", truth.model, truth.C_G))
    for suffix, model, CG_keys in runs:
        tracking, CG = track_performance(cfg, model, perf, centres, cameras, centre, localiser)
        out["tracking" + suffix] = tracking
        out["retarget" + suffix] = retarget_figures(cfg, model, CG_keys, CG, perf, am, avatar, setup, w_true,
                                                    w_shown)
    out["seconds"] = time.perf_counter() - t0
    return out


CHECK_EVERY = 5  # with a localiser, every CHECK_EVERY-th tracked frame is checked against its landmarks


def bench_track_settings(landmarks: bool, two_camera_deg: float | None = EnrolBench.two_camera_deg,
                         lost_prior: bool = EnrolBench.lost_prior,
                         generic_two_camera: bool = EnrolBench.generic_two_camera,
                         pick: str = EnrolBench.pick):
    """The tracker's settings: tracked fits on both cameras at every yaw (``two_camera_deg``; None: the
    paper's MOO -> SOO switch); a lost track's result still seeds the next frame's tracked search, beside
    the re-initialising generic fit (``lost_prior``; False: the next frame from scratch), those generic
    fits on both cameras where ``generic_two_camera`` (only where the tracked ones are, two_camera_deg);
    with a localiser, re-initialisations from its landmarks, a check of the track against them every
    CHECK_EVERY frames (facecast.fit.tracker.TrackSettings.check_every), and competing fits chosen by
    ``pick`` (without one, by the error)."""
    from facecast.fit.tracker import TrackSettings

    track = TrackSettings(two_camera_deg=two_camera_deg, lost_prior=lost_prior,
                          generic_two_camera=generic_two_camera and two_camera_deg is not None)
    if not landmarks:
        return track
    return replace(track, generic_init="landmarks", check_every=CHECK_EVERY, pick=pick)


def track_performance(cfg: EnrolBench, model, perf, centres, cameras, centre,
                      localiser) -> tuple[dict, np.ndarray]:
    """Track the held-out performance with ``model`` -> (the tracking figures, C (n_frames, m) per frame)."""
    from enroll.gamer import gray
    from facecast.fit.fitter import project_result
    from facecast.fit.objective import KernelTables
    from facecast.fit.tracker import check_due, next_prior, track_frame
    from facecast.locate.multiview import landmarks_per_camera
    from facecast.progress import Progress

    tables = KernelTables.from_model(model)
    track = bench_track_settings(localiser is not None, cfg.two_camera_deg, cfg.lost_prior,
                                 cfg.generic_two_camera, cfg.pick)
    trng = np.random.default_rng([cfg.seed, 903])
    gm, gx, nme, ms, cpu, CG, reinit, restarted, prior = [], [], [], [], [], [], 0, 0, None
    with Progress(len(perf), "tracking", quiet=cfg.quiet) as bar:
        for i, (cap, view) in enumerate(zip(perf, centres, strict=True)):
            restarted += int(prior is None and i > 0)  # fitted from scratch: the last frame was lost
            find = None if localiser is None else \
                (lambda ims=cap.images: landmarks_per_camera(ims, localiser))
            c0 = time.process_time()
            res = track_frame(model, [gray(i) for i in cap.images], list(cameras), prior, rng=trng,
                              settings=track, tables=tables, depth=True, locate=find,
                              check=find is not None and check_due(track, i))
            cpu.append((time.process_time() - c0) * 1e3)
            pred = project_result(tables, res, centre)
            a, b = metrics.gte(pred, view.landmarks2d, frontal_norm(view))
            gm.append(float(a))
            gx.append(float(b))
            nme.append(float(metrics.nme(pred, view.landmarks2d)))
            ms.append(res.seconds * 1e3)
            reinit += int(res.reinitialised)
            CG.append(np.asarray(res.C, dtype=np.float64))
            prior = next_prior(res, cameras, track)
            bar.advance()
    gm, gx = np.array(gm), np.array(gx)
    yaws = cfg.yaw_deg * np.sin(2 * np.pi * np.arange(len(perf)) / max(len(perf), 1))
    outer = np.abs(yaws) >= 30.0
    figures = {"frames": len(perf), "yaw_deg": cfg.yaw_deg,
               "gte_mean_le_0.1": float(np.mean(gm <= 0.1)),
               "gte_max_le_0.2": float(np.mean(gx <= 0.2)),
               "gte_mean_le_0.1_beyond_30deg": float(np.mean(gm[outer] <= 0.1)) if outer.any() else None,
               "gte_mean_median": float(np.median(gm)), "gte_mean_worst": float(np.max(gm)),
               "nme_mean": float(np.mean(nme)), "ms_per_frame_median": float(np.median(ms)),
               "ms_per_frame_p95": float(np.percentile(ms, 95)),
               "cpu_ms_per_frame_median": float(np.median(cpu)), "cpu_ms_per_frame_mean": float(np.mean(cpu)),
               "reinitialised": reinit,
               "restarted": restarted}
    return figures, np.stack(CG)


def retarget_figures(cfg: EnrolBench, model, CG_keys, CG, perf, am, avatar, setup, w_true, w_shown) -> dict:
    """The avatar driven through the ATM learned on the key expressions' C_G (k, m) by the tracked C
    (n_frames, m), against the avatar showing what the gamer performed."""
    from enroll.enrolment import fit_atm
    from enroll.gamer import from_truth, gamer_params
    from facecast.retarget.fidelity import relative_error

    atm = fit_atm(CG_keys, am.C_A)
    V_out = am.vertex_map.vertices(atm.apply(CG))
    V_true = np.stack([avatar.vertices(w) for w in w_true])
    V_shown = np.stack([avatar.vertices(w) for w in w_shown])
    err = np.linalg.norm(V_out - V_true, axis=-1) / am.d_eye
    # For comparison only: C_G of the same frames from their true landmarks (no tracking error), by the
    # plain projection (AAM.params): the keys' C_G were read from fitted landmarks, whose offset from the
    # truth a shape-weighed projection would read as expression (takeo 1.35 plain, 253 at emphasis 300).
    CG_truth = np.stack([gamer_params(model, c, from_truth(c), shape_emphasis=1.0) for c in perf])
    V_truth = am.vertex_map.vertices(atm.apply(CG_truth))
    V_keys = am.vertex_map.vertices(atm.apply(np.asarray(CG_keys, dtype=np.float64)))
    return {"avatar": cfg.avatar,
            "expr_rel_mean": relative_error(V_out, V_shown, setup.neutral, setup.mask),
            "expr_rel_mean_true_landmarks": relative_error(V_truth, V_shown, setup.neutral, setup.mask),
            "expr_rel_key_expressions": relative_error(V_keys, setup.keys, setup.neutral, setup.mask),
            "retarget_err_mean": float(np.mean(err)),
            "retarget_err_p95": float(np.percentile(err, 95))}


def settings_cache(cfg: EnrolBench) -> Path:
    from enroll.database import default_cache_dir

    return Path(cfg.cache) if cfg.cache is not None else default_cache_dir()


def run_enrol(cfg: EnrolBench, photo_gamer=None) -> dict:
    """Run the benchmark -> its JSON-able result. ``photo_gamer``: a photo-real head (a studio HeadModel)
    to measure under "photo" (default: made from cfg.photo when given)."""
    from enroll.avatar import studio_avatar
    from enroll.enrolment import EnrolSettings, enrol_avatar, key_expressions, stereo_cameras, synthetic_gamer
    from enroll.gamer import load_or_build_generic
    from facecast.locate import get_localiser
    from facecast.studio.avatars import AVATAR_NAMES

    if cfg.avatar not in AVATAR_NAMES:
        raise UsageError(f"unknown avatar {cfg.avatar!r}; choose one of {', '.join(AVATAR_NAMES)}")
    if cfg.frames < 1 or cfg.k < 3:
        raise UsageError("--frames must be at least 1 and --k at least 3")
    t0 = time.perf_counter()
    settings = replace(EnrolSettings(), k=cfg.k, hdb_frames=cfg.hdb_frames, budget_warps=cfg.budget_warps,
                       localiser=cfg.localiser)
    cache = settings_cache(cfg)
    keys = key_expressions(cache, settings, cfg.quiet)
    am = enrol_avatar(cfg.avatar, keys, settings, quiet=cfg.quiet)
    avatar = studio_avatar(cfg.avatar)
    localiser = get_localiser(cfg.localiser)
    generic = load_or_build_generic(cache, settings.generic_identities, settings.generic_expressions,
                                    settings.generic_seed)
    cameras = stereo_cameras()
    studio_head, style = synthetic_gamer(cfg.seed)
    gamers = {"studio": studio_head}
    if photo_gamer is None and cfg.photo is not None:
        photo_gamer = photo_head(cfg.photo, cfg.pts, cfg.quiet)
    if photo_gamer is not None:
        gamers = {"photo": photo_gamer, **gamers}
    out: dict = {"seed": cfg.seed, "k": cfg.k, "hdb_frames": cfg.hdb_frames, "frames": cfg.frames,
                 "budget_warps": cfg.budget_warps, "localiser": cfg.localiser,
                 "two_camera_deg": cfg.two_camera_deg, "lost_prior": cfg.lost_prior,
                 "generic_two_camera": cfg.generic_two_camera, "pick": cfg.pick,
                 "photo": None if cfg.photo is None else str(Path(cfg.photo).name)}
    with tempfile.TemporaryDirectory(prefix="facecast-bench-enrol-") as tmp:
        for name, head in gamers.items():
            out[name] = run_gamer(cfg, head, style, keys, am, avatar, cameras, Path(tmp) / name, settings,
                                  localiser, generic)
    if "photo" in out and isinstance(out["photo"], dict):
        out["photo"]["source"] = str(Path(cfg.photo).name) if cfg.photo is not None else "given"
    out["seconds"] = time.perf_counter() - t0
    return out


def photo_head(photo: Path, pts: Path | None, quiet: bool):
    """The photo-real head of a photograph (facecast.studio.photo)."""
    from facecast.studio.photo import gamer_from_photo

    return gamer_from_photo(photo, pts, quiet=quiet).head


def enrol(parser: argparse.ArgumentParser):
    """facecast bench enrol [--photo FACE.jpg [--pts FACE.pts]] [--frames 200] [--json out.json]"""
    parser.add_argument("--photo", type=Path, default=None, metavar="FACE.jpg",
                        help="also run the chain on this photograph's photo-real head (under \"photo\")")
    parser.add_argument("--pts", type=Path, default=None, metavar="FACE.pts",
                        help="the photograph's 68 landmarks (default: the real-face localiser finds them)")
    parser.add_argument("--frames", type=int, default=200, help="held-out performance frames (default 200)")
    parser.add_argument("--yaw", type=float, default=60.0, help="yaw sweep amplitude in degrees (default 60)")
    parser.add_argument("--k", type=int, default=28, help="key expressions (default 28)")
    parser.add_argument("--hdb-frames", type=int, default=4000, help="human database frames (default 4000)")
    parser.add_argument("--budget", type=int, default=6000, help="generic MOAAM warps per key expression")
    parser.add_argument("--avatar", default="cartoon", help="the avatar driven through the ATM")
    parser.add_argument("--localiser", default="mediapipe", help="real-face localiser (default mediapipe)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache", type=Path, default=None, help="enrolment cache")
    parser.add_argument("--json", type=Path, default=None, help="also write the result here")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--truth-enrolment", action="store_true",
                        help="also track with a model enrolled from the captures' true landmarks "
                             "(\"tracking_truth_enrolment\", \"retarget_truth_enrolment\")")
    parser.add_argument("--paper-switch", action="store_true",
                        help="track with the paper's MOO -> SOO switch (one camera past half the rig's "
                             "angle) instead of both cameras at every yaw")
    parser.add_argument("--restart-from-scratch", action="store_true",
                        help="the paper's restart: a lost track's next frame is fitted from scratch alone "
                             "(default: the lost result also seeds a tracked search beside that fit)")
    parser.add_argument("--generic-switch", action="store_true",
                        help="the tracker's re-initialising generic fits take the paper's MOO -> SOO switch "
                             "(default: they stay on both cameras; always with --paper-switch)")
    parser.add_argument("--pick-by-error", action="store_true",
                        help="the paper's choice between a frame's competing fits (tracked, re-initialised, "
                             "the check's refit): the lower error (default: the one closer to the "
                             "localiser's landmarks)")

    def run(args) -> int:
        if args.pts is not None and args.photo is None:
            raise UsageError("--pts goes with --photo FACE.jpg")
        cfg = EnrolBench(seed=args.seed, k=args.k, hdb_frames=args.hdb_frames, frames=args.frames,
                         yaw_deg=args.yaw, budget_warps=args.budget, avatar=args.avatar, photo=args.photo,
                         pts=args.pts, localiser=args.localiser, cache=args.cache, quiet=args.quiet,
                         truth_enrolment=args.truth_enrolment,
                         two_camera_deg=None if args.paper_switch else EnrolBench.two_camera_deg,
                         lost_prior=not args.restart_from_scratch,
                         generic_two_camera=not (args.generic_switch or args.paper_switch),
                         pick="error" if args.pick_by_error else EnrolBench.pick)
        emit(run_enrol(cfg), args.json)
        return 0

    return run
