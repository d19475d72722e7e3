"""``facecast bench fit``: MOAAM vs SOAAM accuracy and speed on studio datasets (the paper's Figs. 11-13).

A generic model is trained (or loaded from the cache in ``--work``) on a studio ``learning`` set; on a
``multiview`` set MOAAM fits the left + right cameras and its result is projected into the centre
camera, SOAAM fits the centre camera alone; both are scored against the centre camera's ground truth
(same frames, warps counted the same way). ``moaam_tracking`` tracks a ``gamer`` sequence with a
person-specific model built from the gamer's calm, frontal script frames.

``--rig-angle``, ``--seed``, ``--noise`` and ``--background`` take comma lists: every combination is a
cell of a matrix, fitted and cached on its own in ``--work`` (an interrupted matrix resumes where it
stopped; a change to the fitting code or settings fits the cells afresh). The JSON has the first cell's
figures under the single-cell keys (``moaam``, ``soaam``, ``kernel``, ``moaam_tracking``, the headline
speeds ``kernel_us_per_warp``, ``tracking_ms_median`` and ``generic_ms_median``), ``matrix`` (per cell:
settings, moaam, soaam, failures, goals) and ``worst`` (the cell with the lowest MOAAM
``gte_mean_le_0.1``). ``failures`` logs every frame MOAAM got wrong (GTE_mean > 0.1): its true and fitted
pose, the angle between the two rotations, region, the start's own GTE_mean in the centre camera
(``gte_start``), the likely cause and the stage it came from ("start" when the start was already off).
Each frame's image noise and fits draw from generators spawned for that frame from the cell's, so a
change to the fit does not change the images of later frames. With ``--init landmarks`` (the default) both
methods start from a real-face localiser's landmarks (``--localiser``, MediaPipe by default) found on
the same noisy images they fit (``--landmark-weight`` keeps them as a soft term in the search, the
fitter's landmark anchor; ``--init coarse`` is the fitter's own template start). Writes a CED plot, a
strip of fitted frames (centre camera; red: truth, green: MOAAM projected, orange: SOAAM) and per cell a
strip of its worst MOAAM frames. Timings are reported, never asserted.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import asdict, dataclass, replace
from itertools import product
from pathlib import Path

import cv2
import numpy as np

from bench import emit
from facecast import atomic, metrics
from facecast.draw import draw_landmarks
from facecast.errors import FacecastError, UsageError

OPERATORS = ("default", "paper", "sbx")
# A frame counts as a failure above this GTE_mean; the goals of a cell (every cell of the matrix).
FAIL_GTE = 0.1
GOALS = {"gte_mean_le_0.1": 0.95, "gte_max_le_0.2": 0.90}
OUTER_BINS = ("-90..-60", "-60..-30", "+30..+60", "+60..+90")
WORST_TILES = 6


@dataclass(frozen=True)
class FitBenchOptions:
    """One cell of the benchmark (and, for a matrix, its other settings). operators: the fit's reproduction
    operators ("default": FitSettings' own, "paper": two-point crossover and Gaussian mutation, "sbx":
    simulated binary crossover and polynomial mutation); check: the fit rejects mirror-flipped and
    over-turned solutions (FitSettings.reject_flips); init: the generic start of both methods ("coarse",
    "box", or "landmarks": ``localiser``'s points in each camera the method fits, found on the same noisy
    images); landmark_weight: FitSettings.landmark_weight (None: its default); race: FitSettings.race_deg,
    the yaw offsets of the generic fit's race (None: its default; () or (0,): no race); coarse_race,
    anchor_one_camera: FitSettings.coarse_race and .anchor_one_camera (None: the defaults); tracking: also
    run the tracking and kernel timings; fresh: refit cached cells."""

    json_path: str | None = None
    seed: int = 0
    identities: int = 3
    frames: int = 19
    learning_identities: int = 8
    expressions: int = 4
    rig_angle: float = 25.0
    noise: float = 0.0
    background: str = "random"
    budget: int = 3200
    soaam_budget: int | None = None
    gamer_frames: int = 100
    depth: bool = True
    init: str = "landmarks"
    detrend: bool = True
    track_budget: int | None = None
    track_pop: int | None = None
    track_pixel_step: int | None = None
    work: str = ".cache/bench-fit"
    out: str | None = None
    operators: str = "default"
    check: bool = False
    localiser: str = "mediapipe"
    landmark_weight: float | None = None
    race: tuple[float, ...] | None = None
    position_weight: float | None = None
    coarse_race: str | None = None
    anchor_one_camera: bool | None = None
    tracking: bool = True
    fresh: bool = False


@dataclass(frozen=True)
class FitMatrix:
    """The matrix's axes: every combination of seed, rig angle (degrees), noise sigma and background."""

    seeds: tuple[int, ...] = (0,)
    rig_angles: tuple[float, ...] = (25.0,)
    noises: tuple[float, ...] = (0.0,)
    backgrounds: tuple[str, ...] = ("random",)

    @classmethod
    def single(cls, o: FitBenchOptions) -> FitMatrix:
        return cls(seeds=(o.seed,), rig_angles=(o.rig_angle,), noises=(o.noise,), backgrounds=(o.background,))

    def cells(self, base: FitBenchOptions) -> list[FitBenchOptions]:
        """The cells' options in a fixed order: seed, then rig angle, noise and background."""
        return [replace(base, seed=int(s), rig_angle=float(a), noise=float(n), background=str(b))
                for s, a, n, b in product(self.seeds, self.rig_angles, self.noises, self.backgrounds)]


def gray_image(rgb: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    if noise > 0:
        g = g + rng.normal(0.0, noise, g.shape)
    return np.clip(g, 0, 255).astype(np.uint8)


def cached_dataset(path: Path, options) -> Path:
    from facecast.studio.datasets import dataset_info, write_dataset

    marker = path / "options.json"
    wanted = json.dumps(asdict(options), sort_keys=True)
    try:
        if marker.read_text() == wanted and dataset_info(path).get("complete"):
            return path
    except (OSError, FacecastError):
        pass
    write_dataset(path, options, quiet=True)
    marker.write_text(wanted)
    return path


def generic_model(work: Path, o: FitBenchOptions):
    from facecast.aam.data import load_studio_dir
    from facecast.aam.io import load_model, save_model
    from facecast.aam.model import build_from_samples
    from facecast.studio.datasets import DatasetOptions

    lopt = DatasetOptions("learning", seed=o.seed, identities=o.learning_identities,
                          expressions=o.expressions, angle_deg=o.rig_angle)
    tag = f"learning_s{o.seed}_i{o.learning_identities}_e{o.expressions}_a{o.rig_angle:g}"
    model_path = work / f"{tag}.aam"
    if model_path.exists():
        try:
            return load_model(model_path), True
        except FacecastError:
            pass
    data = cached_dataset(work / tag, lopt)
    model = build_from_samples(load_studio_dir(data), source=str(tag))
    save_model(model, model_path)
    return model, False


def frontal_d_eye(sample) -> float:
    """The eye distance the face would show frontally in this camera: 3D D_eye x focal / depth (pixels).

    GTE divides by it instead of the projected eye distance, which vanishes in profile views.
    """
    world = np.asarray(sample.landmarks3d_world, dtype=np.float64)
    depth = float(np.mean(sample.camera.to_camera(world)[:, 2]))
    return float(metrics.d_eye(world)) * sample.camera.focal / depth


def frames_by_index(samples) -> list[dict]:
    by_frame: dict[int, dict] = {}
    for s in samples:
        by_frame.setdefault(s.frame, {})[s.view] = s
    return [by_frame[k] for k in sorted(by_frame)]


def summary(gm, gx, nme, ms, warps, yaws) -> dict:
    gm, gx = np.asarray(gm), np.asarray(gx)
    bins = {}
    edges = np.arange(-90, 91, 30)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (yaws >= lo) & ((yaws < hi) | (hi == 90))
        if sel.any():
            bins[f"{lo:+d}..{hi:+d}"] = float(np.mean(gm[sel] <= 0.1))
    return {"frames": int(gm.size), "gte_mean_le_0.1": float(np.mean(gm <= 0.1)),
            "gte_mean_le_0.2": float(np.mean(gm <= 0.2)), "gte_max_le_0.2": float(np.mean(gx <= 0.2)),
            "gte_max_le_0.25": float(np.mean(gx <= 0.25)), "gte_mean_median": float(np.median(gm)),
            "nme": float(np.mean(nme)), "ms_per_frame_median": float(np.median(ms)),
            "warps_per_frame": float(np.mean(warps)), "by_yaw": bins}


def _draw(img_gray: np.ndarray, sets: list[tuple[np.ndarray, tuple[int, int, int]]],
          label: str) -> np.ndarray:
    canvas = cv2.cvtColor(img_gray, cv2.COLOR_GRAY2BGR)
    for pts, colour in sets:
        canvas = draw_landmarks(canvas, pts, color=colour, antialias=True)
    cv2.putText(canvas, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def fit_settings(o: FitBenchOptions):
    """The MOAAM and SOAAM FitSettings of a cell (same operators, SOAAM on half the budget by default)."""
    from facecast.fit.fitter import PAPER_OPS, SBX_OPS, FitSettings

    if o.operators not in OPERATORS:
        raise UsageError(f"--operators must be one of {OPERATORS}, got {o.operators!r}")
    over = {"paper": {"ops": PAPER_OPS}, "sbx": {"ops": SBX_OPS}}.get(o.operators, {})
    over["reject_flips"] = o.check
    if o.landmark_weight is not None:
        over["landmark_weight"] = float(o.landmark_weight)
    if o.position_weight is not None:
        over["position_weight"] = float(o.position_weight)
    if o.race is not None:
        over["race_deg"] = tuple(float(d) for d in o.race)
    if o.coarse_race is not None:
        over["coarse_race"] = str(o.coarse_race)
    if o.anchor_one_camera is not None:
        over["anchor_one_camera"] = bool(o.anchor_one_camera)
    moaam = FitSettings(mode="moaam", budget_warps=o.budget, depth=o.depth, init=o.init, detrend=o.detrend,
                        **over)
    soaam = FitSettings(mode="soaam", budget_warps=o.soaam_budget or o.budget // 2, init=o.init,
                        detrend=o.detrend, **over)
    return moaam, soaam


def cell_settings(o: FitBenchOptions) -> dict:
    """What identifies a cell's figures (and its cache entry)."""
    keys = ("seed", "rig_angle", "noise", "background", "identities", "frames", "learning_identities",
            "expressions", "budget", "soaam_budget", "depth", "init", "detrend", "operators", "check",
            "localiser", "landmark_weight", "race", "position_weight", "coarse_race",
            "anchor_one_camera")
    return {k: getattr(o, k) for k in keys}


def _fit_code_digest() -> str:
    """A digest of the fitting code (facecast/fit and facecast/aam sources): a cached cell is only reused
    by the code that fitted it."""
    import facecast.aam
    import facecast.fit

    h = hashlib.sha1()
    for pkg in (facecast.fit, facecast.aam):
        for path in sorted(Path(pkg.__file__).parent.glob("*.py")):
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()


def _cell_key(o: FitBenchOptions) -> str:
    moaam, soaam = fit_settings(o)
    text = json.dumps(cell_settings(o), sort_keys=True) + repr(moaam) + repr(soaam) + _fit_code_digest()
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def _pose_error(res_p: np.ndarray, sample) -> dict:
    """The fitted pose next to the truth, degrees: pitch, yaw, roll (rig frame)."""
    fit = np.degrees(np.asarray(res_p[:3], dtype=np.float64))
    true = np.degrees([sample.pitch, sample.yaw, sample.roll])
    return {"pitch_true": float(true[0]), "yaw_true": float(true[1]), "roll_true": float(true[2]),
            "pitch_fit": float(fit[0]), "yaw_fit": float(fit[1]), "roll_fit": float(fit[2])}


def failure_cause(yaw_true: float, yaw_fit: float, pitch_err: float, roll_err: float,
                  rotation_err: float | None = None) -> str:
    """Why a frame failed, from its pose (degrees): "mirror" (turned to the other side), "over-turned",
    "under-turned", "pitch-roll", else "position-scale" (the angles are right, the face is misplaced).

    rotation_err: the angle between the fitted and the true head rotation; where given it decides
    "pitch-roll" instead of the Euler angles' differences, which near a profile (yaw ±90°, where pitch
    and roll turn about the same axis) can be large for the same rotation."""
    if abs(yaw_true) >= 15.0 and abs(yaw_fit) >= 10.0 and np.sign(yaw_fit) != np.sign(yaw_true):
        return "mirror"
    if abs(yaw_fit) > abs(yaw_true) + 15.0:
        return "over-turned"
    if abs(yaw_fit) < abs(yaw_true) - 15.0:
        return "under-turned"
    tilt = max(abs(pitch_err), abs(roll_err)) if rotation_err is None else rotation_err
    if tilt > 12.0:
        return "pitch-roll"
    return "position-scale"


def rotation_error(angles_a, angles_b) -> float:
    """The angle (degrees) between two head rotations given as [pitch, yaw, roll] in degrees."""
    from facecast.geometry import euler_to_matrix

    ra = euler_to_matrix(*np.radians(np.asarray(angles_a, dtype=np.float64)))
    rb = euler_to_matrix(*np.radians(np.asarray(angles_b, dtype=np.float64)))
    c = (float(np.trace(ra.T @ rb)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def failure_record(i: int, o: FitBenchOptions, sample, res, gm: float, gx: float, theta_th_deg: float,
             tables=None, faces_found: int | None = None) -> dict:
    """One failed MOAAM frame: pose, region, cause and stage ("start": the start itself was off, its
    GTE_mean in the centre camera above FAIL_GTE (``gte_start``, with ``tables`` and the start's
    chromosome), else its yaw more than 15 degrees off; "switch": the switch went single-objective on the
    camera the face turns away from; else "search": the start was right and the search lost it);
    faces_found: in how many of the fitted cameras the localiser found a face (None: no localiser)."""
    pose = _pose_error(res.P, sample)
    true_angles = [pose["pitch_true"], pose["yaw_true"], pose["roll_true"]]
    rot = rotation_error([pose["pitch_fit"], pose["yaw_fit"], pose["roll_fit"]], true_angles)
    cause = failure_cause(pose["yaw_true"], pose["yaw_fit"], pose["pitch_fit"] - pose["pitch_true"],
                          pose["roll_fit"] - pose["roll_true"], rot)
    start_yaw = float(np.degrees(res.start_pose[1])) if res.start_pose is not None else float("nan")
    gte_start = float("nan")
    if tables is not None and getattr(res, "start_x", None) is not None:
        from facecast.fit.objective import geometry

        lm, _ = geometry(tables, np.asarray(res.start_x)[None], sample.camera)
        gte_start = float(metrics.gte(lm[0], sample.landmarks2d, frontal_d_eye(sample))[0])
    yt = pose["yaw_true"]
    if np.isfinite(gte_start):
        start_off = gte_start > FAIL_GTE
    else:
        start_off = np.isfinite(start_yaw) and abs(start_yaw - yt) > 15.0
    if start_off:
        stage = "start"
    elif (res.region == "R2" and yt > theta_th_deg) or (res.region == "R3" and yt < -theta_th_deg):
        stage = "switch"
    else:
        stage = "search"
    return {"frame": i, "identity": i // max(o.frames, 1), "gte_mean": gm, "gte_max": gx, **pose,
            "rotation_err": rot, "yaw_start": start_yaw, "gte_start": gte_start, "region": res.region,
            "rejected": int(res.rejected), "cause": cause,
            "stage": stage, "faces_found": None if faces_found is None else int(faces_found)}


def failure_summary(failures: list[dict]) -> dict:
    """Counts of the failure log by cause, by stage and by the cameras the localiser found the face in."""
    out: dict = {"n": len(failures), "by_cause": {}, "by_stage": {}, "by_faces_found": {}}
    for f in failures:
        out["by_cause"][f["cause"]] = out["by_cause"].get(f["cause"], 0) + 1
        out["by_stage"][f["stage"]] = out["by_stage"].get(f["stage"], 0) + 1
        if f.get("faces_found") is not None:
            key = str(f["faces_found"])
            out["by_faces_found"][key] = out["by_faces_found"].get(key, 0) + 1
    return out


def cell_goals(moaam: dict, soaam: dict) -> dict:
    """The issue's goals for one cell: MOAAM >= 95 % frames GTE_mean <= 0.1, >= 90 % GTE_max <= 0.2, and
    MOAAM >= SOAAM in each outer 30-degree yaw bin present."""
    goals = {k: bool(moaam[k] >= v) for k, v in GOALS.items()}
    goals["moaam_ge_soaam_outer_bins"] = bool(all(moaam["by_yaw"].get(b, 1.0) >= soaam["by_yaw"].get(b, 0.0)
                                                  for b in OUTER_BINS))
    goals["all"] = all(goals.values())
    return goals


def fit_cell(o: FitBenchOptions, model, tables, work: Path, out: Path, rng: np.random.Generator) -> dict:
    """Fit one cell (MOAAM and SOAAM on every frame of its multiview set), or read it from the cache.

    Returns {settings, moaam, soaam, failures, failure_summary, goals, rows, files, cached}; rows: per
    method the per-frame (gte_mean, gte_max, nme, ms, warps, yaw, region) lists (for the CED plot).
    """
    from facecast.fit.fitter import fit_frame, project_result
    from facecast.fit.switch import threshold_angle
    from facecast.studio.datasets import DatasetOptions, read_dataset

    cache = work / "cells" / f"{_cell_key(o)}.json"
    strip_path = out / (f"fit_worst_s{o.seed}_a{o.rig_angle:g}_n{o.noise:g}_{o.background}.png")
    if cache.exists() and not o.fresh:
        try:
            cell = json.loads(cache.read_text())
            worst_png = cache.with_suffix(".png")
            if worst_png.exists():
                strip_path.write_bytes(worst_png.read_bytes())
            cell["files"] = {"worst_strip": str(strip_path)}
            cell["cached"] = True
            return cell
        except (OSError, ValueError):
            pass
    mopt = DatasetOptions("multiview", seed=o.seed, identities=o.identities, frames=o.frames,
                          angle_deg=o.rig_angle, background=o.background)
    mv = cached_dataset(work / f"multiview_s{o.seed}_i{o.identities}_f{o.frames}_a{o.rig_angle:g}_"
                        f"{o.background}", mopt)
    frames = frames_by_index(read_dataset(mv))
    moaam_fit, soaam_fit = fit_settings(o)
    localiser = None
    if o.init == "landmarks":
        from facecast.locate import get_localiser

        localiser = get_localiser(o.localiser)
    rows: dict = {"moaam": [], "soaam": []}
    failures, tiles = [], []
    theta = None
    from tqdm import tqdm

    label = f"cell s{o.seed} a{o.rig_angle:g} n{o.noise:g} {o.background}"
    for i, views in enumerate(tqdm(frames, desc=label, leave=False, disable=None)):
        left, centre, right = views["left"], views["centre"], views["right"]
        # each frame's own generators (spawned, not drawn): its noise and its fits do not depend on how
        # many random numbers the fits of the frames before it took
        noise_rng, fit_rng = rng.spawn(2)
        imgs = [gray_image(v.image, o.noise, noise_rng) for v in (left, centre, right)]
        if theta is None:
            theta = float(np.degrees(threshold_angle([left.camera, right.camera])))
        truth = centre.landmarks2d
        norm = frontal_d_eye(centre)
        yaw = float(np.degrees(centre.yaw))
        found = None
        if localiser is not None:
            from facecast.locate.multiview import landmarks_per_camera

            found = landmarks_per_camera(imgs, localiser)
        res_m = fit_frame(model, [imgs[0], imgs[2]], [left.camera, right.camera], rng=fit_rng,
                          settings=moaam_fit, tables=tables,
                          landmarks=None if found is None else [found[0], found[2]])
        pred_m = project_result(tables, res_m, centre.camera)
        res_s = fit_frame(model, [imgs[1]], [centre.camera], rng=fit_rng, settings=soaam_fit, tables=tables,
                          landmarks=None if found is None else [found[1]])
        pred_s = res_s.landmarks[0]
        for key, res, pred in (("moaam", res_m, pred_m), ("soaam", res_s, pred_s)):
            gm, gx = metrics.gte(pred, truth, norm)
            rows[key].append((float(gm), float(gx), float(metrics.nme(pred, truth)), res.seconds * 1e3,
                              int(res.warps), yaw, res.region))
        gm_m, gx_m = rows["moaam"][-1][:2]
        if gm_m > FAIL_GTE:
            n_found = None if found is None else sum(f is not None for f in (found[0], found[2]))
            failures.append(failure_record(i, o, centre, res_m, gm_m, gx_m, theta, tables, n_found))
        marks = [(truth, (0, 0, 255)), (pred_s, (255, 128, 0)), (pred_m, (0, 255, 0))]
        tiles.append((gm_m, i, _draw(imgs[1], marks, f"yaw {yaw:+.0f} {res_m.region} {gm_m:.2f}")))
    cell: dict = {"settings": cell_settings(o)}
    for key, r in rows.items():
        a = np.array([x[:6] for x in r], dtype=np.float64)
        cell[key] = summary(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5])
    cell["moaam"]["regions"] = {k: sum(1 for x in rows["moaam"] if x[6] == k) for k in ("R1", "R2", "R3")}
    cell["goals"] = cell_goals(cell["moaam"], cell["soaam"])
    cell["failures"] = failures
    cell["failure_summary"] = failure_summary(failures)
    cell["rows"] = rows
    worst = sorted(tiles, key=lambda t: (-t[0], t[1]))[:WORST_TILES]
    cache.parent.mkdir(parents=True, exist_ok=True)
    if worst:
        ok, png = cv2.imencode(".png", np.hstack([t[2] for t in sorted(worst, key=lambda t: t[1])]))
        if ok:
            atomic.write_bytes(cache.with_suffix(".png"), png.tobytes())
            strip_path.write_bytes(png.tobytes())
    atomic.write_text(cache, json.dumps(cell))
    cell["strip_tiles"] = [t[2] for t in sorted(tiles, key=lambda t: t[1])]
    cell["files"] = {"worst_strip": str(strip_path)}
    cell["cached"] = False
    return cell


def worst_cell(cells: list[dict]) -> dict:
    """The cell with the lowest MOAAM gte_mean_le_0.1 (ties: the lower gte_max_le_0.2, then the first)."""
    return min(cells, key=lambda c: (c["moaam"]["gte_mean_le_0.1"], c["moaam"]["gte_max_le_0.2"]))


def _public(cell: dict) -> dict:
    return {k: v for k, v in cell.items() if k not in ("rows", "strip_tiles")}


def run_matrix(o: FitBenchOptions, matrix: FitMatrix) -> dict:
    """Run every cell of ``matrix`` (the other settings from ``o``); returns the JSON-ready result and
    writes the files. The first cell also gives the single-cell keys, the kernel timing and the tracking."""
    from facecast.aam.data import TrainingSample
    from facecast.aam.model import build_from_samples
    from facecast.fit.objective import KernelTables
    from facecast.fit.tracker import track_frame

    if o.budget < 200:
        raise UsageError(f"--budget must be at least 200 warps, got {o.budget}")
    work = Path(o.work)
    work.mkdir(parents=True, exist_ok=True)
    out = Path(o.out) if o.out else (Path(o.json_path).parent if o.json_path else Path("."))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cells, models, first_model = [], {}, None
    for k, co in enumerate(matrix.cells(o)):
        mkey = (co.seed, co.rig_angle)
        if mkey not in models:
            t = time.perf_counter()
            model, cached = generic_model(work, co)
            models = {mkey: (model, KernelTables.from_model(model), cached, time.perf_counter() - t)}
        model, tables, cached, train_s = models[mkey]
        if k == 0:
            first_model = (model, tables, cached, train_s)
        # each cell's own generator: its figures do not depend on the other cells or on the cache
        rng = np.random.default_rng([co.seed, int(round(co.rig_angle * 10)), int(round(co.noise * 10))])
        cells.append(fit_cell(co, model, tables, work, out, rng))
    model, tables, cached, train_s = first_model
    first = cells[0]
    result: dict = {"options": asdict(o), "matrix_axes": asdict(matrix),
                    "gte_norm": "frontal D_eye: 3D eye distance x focal / depth",
                    "model": {"n_params": int(model.n_params), "cached": cached, "train_or_load_s": train_s,
                              "n_pixels": int(model.ref.n_pixels)},
                    "moaam": first["moaam"], "soaam": first["soaam"]}
    files: dict = {}
    if o.tracking:
        from facecast.studio.datasets import read_dataset

        rng = np.random.default_rng(o.seed)
        o0 = matrix.cells(o)[0]
        sample = _first_centre(work, o0, read_dataset)
        image = gray_image(sample.image, 0.0, rng)
        result["kernel"] = kernel_timing(model, tables, image, sample.camera, rng)
        result["moaam_tracking"] = _tracking(o0, work, rng, build_from_samples, TrainingSample, track_frame)
        # The headline speed figures (one core): the default kernel per warp at the model's reference frame,
        # the median tracked stereo frame, the median generic MOAAM stereo frame.
        result["kernel_us_per_warp"] = result["kernel"]["numba_us_per_warp"]
        tracking = result["moaam_tracking"]
        result["tracking_ms_median"] = tracking.get("ms_per_frame_median_tracked", float("nan"))
    result["generic_ms_median"] = float(np.median([c["moaam"]["ms_per_frame_median"] for c in cells]))
    result["matrix"] = [_public(c) for c in cells]
    worst = worst_cell(cells)
    result["worst"] = _public(worst)
    result["goals_met_in_every_cell"] = bool(all(c["goals"]["all"] for c in cells))
    result["failure_summary"] = failure_summary([f for c in cells for f in c["failures"]])

    from bench.plots import plot_ced

    pooled = {k: [x for c in cells for x in c["rows"][k]] for k in ("moaam", "soaam")}
    files["ced"] = str(plot_ced({"GTE_mean": {f"{k} GTE_mean": [x[0] for x in pooled[k]] for k in pooled},
                                 "GTE_max": {f"{k} GTE_max": [x[1] for x in pooled[k]] for k in pooled}},
                                out / "fit_ced.png"))
    tiles = first.get("strip_tiles") or []
    if tiles:
        pick = np.linspace(0, len(tiles) - 1, min(8, len(tiles))).round().astype(int)
        cv2.imwrite(str(out / "fit_strip.png"), np.hstack([tiles[i] for i in pick]))
        files["strip"] = str(out / "fit_strip.png")
    files["worst_strips"] = [c["files"]["worst_strip"] for c in cells]
    result["files"] = files
    result["total_s"] = time.perf_counter() - t0
    return result


def _first_centre(work: Path, o: FitBenchOptions, read_dataset):
    """The first centre-camera sample of a cell's (cached) multiview set."""
    from facecast.studio.datasets import DatasetOptions

    mopt = DatasetOptions("multiview", seed=o.seed, identities=o.identities, frames=o.frames,
                          angle_deg=o.rig_angle, background=o.background)
    mv = cached_dataset(work / f"multiview_s{o.seed}_i{o.identities}_f{o.frames}_a{o.rig_angle:g}_"
                        f"{o.background}", mopt)
    return frames_by_index(read_dataset(mv))[0]["centre"]


def run_fit(o: FitBenchOptions) -> dict:
    """The benchmark on the one cell ``o`` describes (see :func:`run_matrix`)."""
    return run_matrix(o, FitMatrix.single(o))


def _cpu_us_per_warp(call, n_warps: int, repeats: int) -> tuple[float, float]:
    """(best, median) CPU microseconds per warp of ``call()`` over ``repeats`` runs after a warm-up. CPU
    time (time.process_time), not wall time: on a shared machine the wall clock counts the other
    processes' turns too."""
    call()  # compile / warm up
    times = []
    for _ in range(repeats):
        t = time.process_time()
        call()
        times.append(time.process_time() - t)
    return min(times) / n_warps * 1e6, float(np.median(times)) / n_warps * 1e6


def kernel_timing(model, tables, image: np.ndarray, camera, rng: np.random.Generator,
                  repeats: int = 9) -> dict:
    """CPU microseconds per warp (median of ``repeats``, population 100, one camera) for each kernel, and
    for the default kernel also the best run, two cameras sharing the model texture, and two cameras on
    the half-pixel (checkerboard) tables. Single-threaded when run as the Makefile runs it
    (OPENBLAS_NUM_THREADS=1; the numba kernels are serial)."""
    from facecast.fit.objective import KERNELS, camera_errors, evaluate, stack_images, subsample_tables
    from facecast.fit.start import search_box

    box = search_box(model, [camera], [image])
    X = box.low + rng.random((100, box.low.size)) * (box.high - box.low)
    timing = {}
    for kernel in KERNELS:
        best, median = _cpu_us_per_warp(lambda k=kernel: camera_errors(tables, image, camera, X, kernel=k),
                                        len(X), repeats)
        timing[f"{kernel}_us_per_warp"] = median
        if kernel == "numba":
            timing["numba_us_per_warp_best"] = best
    timing["speedup_numba_vs_numpy"] = timing["numpy_us_per_warp"] / timing["numba_us_per_warp"]
    stack = stack_images([image, image[:, ::-1]])  # two cameras' images: the texture is shared
    half = subsample_tables(tables, 2)
    timing["numba_two_cameras_us_per_warp"] = _cpu_us_per_warp(
        lambda: evaluate(tables, X, stack, [camera, camera]), 2 * len(X), repeats)[1]
    timing["numba_two_cameras_half_pixels_us_per_warp"] = _cpu_us_per_warp(
        lambda: evaluate(half, X, stack, [camera, camera]), 2 * len(X), repeats)[1]
    timing["reference_frame_pixels"] = int(model.ref.n_pixels)
    timing["clock"] = "cpu"
    return timing


def track_settings(o: FitBenchOptions):
    """The tracker's defaults with the options' overrides."""
    from facecast.fit.tracker import TrackSettings

    over = {k: v for k, v in (("budget_warps", o.track_budget), ("pop_size", o.track_pop),
                              ("pixel_step", o.track_pixel_step)) if v is not None}
    return TrackSettings(**over)


def _tracking(o: FitBenchOptions, work: Path, rng, build_from_samples, TrainingSample, track_frame) -> dict:
    """Person-specific model from the gamer's calm frontal frames, then tracking over the rest."""
    from facecast.fit.fitter import project_result
    from facecast.fit.objective import KernelTables
    from facecast.studio.datasets import DatasetOptions, read_dataset

    settings = track_settings(o)
    gopt = DatasetOptions("gamer", seed=o.seed, frames=o.gamer_frames, angle_deg=o.rig_angle)
    gdir = cached_dataset(work / f"gamer_s{o.seed}_f{o.gamer_frames}_a{o.rig_angle:g}", gopt)
    frames = frames_by_index(read_dataset(gdir))
    n_train = len(frames) // 3
    train = [f["centre"] for f in frames[:n_train] if abs(np.degrees(f["centre"].yaw)) < 10.0]
    if len(train) < 3:
        return {"skipped": "too few frontal gamer frames to build a person-specific model"}
    samples = [TrainingSample(image=s.image, landmarks2d=s.landmarks2d, shape3d=s.landmarks3d_head,
                              name=s.name) for s in train]
    model = build_from_samples(samples, source="gamer")
    tables = KernelTables.from_model(model)
    prior = None
    gm_all, gx_all, nme_all, ms, warps, yaws, reinit = [], [], [], [], [], [], 0
    for views in frames[n_train:]:
        left, centre, right = views["left"], views["centre"], views["right"]
        imgs = [gray_image(v.image, o.noise, rng) for v in (left, right)]
        res = track_frame(model, imgs, [left.camera, right.camera], prior, rng=rng, tables=tables,
                          depth=o.depth, settings=settings)
        pred = project_result(tables, res, centre.camera)
        gm, gx = metrics.gte(pred, centre.landmarks2d, frontal_d_eye(centre))
        gm_all.append(float(gm))
        gx_all.append(float(gx))
        nme_all.append(float(metrics.nme(pred, centre.landmarks2d)))
        ms.append(res.seconds * 1e3)
        warps.append(res.warps)
        yaws.append(float(np.degrees(centre.yaw)))
        reinit += int(res.reinitialised)
        prior = res
    out = summary(np.array(gm_all), np.array(gx_all), np.array(nme_all), np.array(ms), np.array(warps),
                   np.array(yaws))
    first = ms[0] if ms else 0.0
    tracked = [m for m, w in zip(ms, warps, strict=True) if w <= settings.budget_warps + 2]
    out.update({"train_frames": len(train), "reinitialised": reinit,
                "settings": {"budget_warps": settings.budget_warps, "pop_size": settings.pop_size,
                             "pixel_step": settings.pixel_step},
                "ms_per_frame_median_tracked_only": float(np.median(tracked)) if tracked else float("nan"),
                "ms_per_frame_median_tracked": float(np.median(ms[1:])) if len(ms) > 1 else first})
    return out


def comma_list(kind):
    """An argparse type: a comma list of ``kind`` values, e.g. "20,25,40" -> (20.0, 25.0, 40.0)."""
    def parse(text: str) -> tuple:
        try:
            values = tuple(kind(v.strip()) for v in str(text).split(",") if v.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma list of {kind.__name__} values, got {text!r}"
                                             ) from None
        if not values:
            raise argparse.ArgumentTypeError("expected at least one value")
        return values
    parse.__name__ = f"{kind.__name__} list"
    return parse


def fit(parser: argparse.ArgumentParser):
    parser.add_argument("--json", dest="json_path", help="write the result here as well as printing it")
    parser.add_argument("--seed", type=comma_list(int), default=(0,), help="seeds, a comma list")
    parser.add_argument("--identities", type=int, default=3, help="multiview identities per cell")
    parser.add_argument("--frames", type=int, default=19, help="multiview frames per identity (yaw sweep)")
    parser.add_argument("--learning-identities", type=int, default=8)
    parser.add_argument("--expressions", type=int, default=4, help="learning expressions per identity")
    parser.add_argument("--rig-angle", type=comma_list(float), default=(25.0,),
                        help="degrees between neighbouring cameras, a comma list")
    parser.add_argument("--noise", type=comma_list(float), default=(0.0,),
                        help="Gaussian image noise sigmas (grey levels), a comma list")
    parser.add_argument("--background", type=comma_list(str), default=("random",),
                        help="backgrounds (random, plain, gradient, cluttered), a comma list")
    parser.add_argument("--budget", type=int, default=3200, help="MOAAM warps per frame")
    parser.add_argument("--soaam-budget", type=int, default=None, help="SOAAM warps (default budget/2)")
    parser.add_argument("--gamer-frames", type=int, default=100)
    parser.add_argument("--no-depth", dest="depth", action="store_false",
                        help="MOAAM without the depth gene tz (the paper's 6 pose genes); studio heads turn "
                             "about the neck, so their faces move in depth")
    parser.add_argument("--init", default="landmarks", choices=("coarse", "box", "landmarks"),
                        help="generic start of both methods: the multi-view start from a real-face "
                             "localiser's landmarks (--localiser; the default), the coarse template search "
                             "(the fitter's own), or uniform in the search box")
    parser.add_argument("--localiser", default="mediapipe",
                        help="the localiser backend of --init landmarks (see facecast fit --backend)")
    parser.add_argument("--landmark-weight", type=float, default=None,
                        help="weight of the localiser's landmarks in the search objective with --init "
                             "landmarks (0: the photometric objective alone; default: the fitter's)")
    parser.add_argument("--position-weight", type=float, default=None,
                        help="weight of the position prior with --init landmarks: the head's centroid kept "
                             "near the multi-view start's where every camera sees the face from the side "
                             "(0: off; default: the fitter's)")
    parser.add_argument("--race", type=comma_list(float), default=None,
                        help="yaw offsets (degrees; negative: back towards frontal) of the generic fit's "
                             "race: searches from the start and from it re-posed by each, the best by the "
                             "objective (0: no race; default: the fitter's)")
    parser.add_argument("--coarse-race", default=None, choices=("never", "untrusted", "always"),
                        help="race the landmarks start against the coarse start, each on half the budget "
                             "(untrusted: only where every camera with landmarks sees the start's face at 60 "
                             "degrees or more; default: the fitter's)")
    parser.add_argument("--anchor-one-camera", action="store_true", default=None,
                        help="the landmark anchor (--landmark-weight) only where the localiser found the "
                             "face in one of MOAAM's cameras")
    parser.add_argument("--no-detrend", dest="detrend", action="store_false",
                        help="z-scored textures in the objective instead of removing a shading plane")
    parser.add_argument("--operators", default="default", choices=OPERATORS,
                        help="the fit's reproduction operators: the fitter's default, the paper's (two-point "
                             "crossover, Gaussian mutation) or SBX with polynomial mutation")
    parser.add_argument("--check", action="store_true",
                        help="the plausibility check: reject mirror-flipped and over-turned solutions")
    parser.add_argument("--no-tracking", dest="tracking", action="store_false",
                        help="skip the tracking run and the kernel timing")
    parser.add_argument("--fresh", action="store_true", help="refit cells found in the cache")
    parser.add_argument("--track-budget", type=int, default=None, help="tracking warps per frame")
    parser.add_argument("--track-pop", type=int, default=None, help="tracking population")
    parser.add_argument("--track-pixel-step", type=int, default=None,
                        help="tracking samples every N-th reference pixel")
    parser.add_argument("--work", default=".cache/bench-fit", help="dataset, model and cell cache folder")
    parser.add_argument("--out", default=None, help="folder for the PNGs (default: next to --json)")

    def run(args: argparse.Namespace) -> int:
        axes = {"seed": args.seed, "rig_angle": args.rig_angle, "noise": args.noise,
                "background": args.background}
        values = {k: getattr(args, k) for k in FitBenchOptions.__dataclass_fields__ if k not in axes}
        o = FitBenchOptions(**values, **{k: v[0] for k, v in axes.items()})
        matrix = FitMatrix(seeds=args.seed, rig_angles=args.rig_angle, noises=args.noise,
                           backgrounds=args.background)
        result = run_matrix(o, matrix)
        emit(result, o.json_path)
        return 0

    return run
