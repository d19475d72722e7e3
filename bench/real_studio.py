"""The studio sweep of ``facecast bench real``: each real-face localiser on the centre camera of a studio
``multiview`` set, next to MOAAM (left + right cameras, projected into the centre one) started from the
localiser's landmarks (``init="landmarks"``) and from the coarse search (``init="coarse"``).

Datasets, rigs and the generic model come from :mod:`bench.fit` (same caches, same protocol: GTE against
the centre camera's ground truth, normalised by the frontal eye distance). A localiser that finds no face
in a frame scores GTE = inf there (a miss). Several seeds and rig angles; each run's figures and, per
method, the worst and the median run. Timings are reported, never asserted.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

from bench.fit import (
    FAIL_GTE,
    FitBenchOptions,
    cached_dataset,
    failure_record,
    failure_summary,
    frames_by_index,
    frontal_d_eye,
    generic_model,
    gray_image,
    summary,
)
from facecast import metrics
from facecast.errors import FacecastError

BACKENDS = ("mediapipe", "dlib", "aam")


@dataclass(frozen=True)
class StudioSweepOptions:
    """seeds, rig_angles: one run per pair (degrees between neighbouring cameras); identities, frames:
    the multiview set (frames: the yaw sweep per identity); learning_identities, expressions: the generic
    model's training set; budget: MOAAM warps per frame; backends: localisers scored on the centre camera;
    start_backend: the localiser whose left and right landmarks start MOAAM (None: the first of
    ``backends`` that works, "aam" excluded); landmark_weight: the landmarks MOAAM's landmark anchor
    (FitSettings.landmark_weight; None: the fitter's default, 0: the photometric search alone);
    anchor_one_camera: FitSettings.anchor_one_camera (None: the fitter's default); position_weight: the
    position prior of MOAAM from landmarks (FitSettings.position_weight; None: the fitter's default); work:
    the dataset and model cache (shared with bench fit)."""

    seeds: tuple[int, ...] = (0, 1)
    rig_angles: tuple[float, ...] = (25.0, 40.0)
    identities: int = 2
    frames: int = 19
    learning_identities: int = 8
    expressions: int = 4
    background: str = "random"
    budget: int = 3200
    backends: tuple[str, ...] = BACKENDS
    start_backend: str | None = None
    landmark_weight: float | None = None
    anchor_one_camera: bool | None = None
    position_weight: float | None = None
    work: str = ".cache/bench-fit"


def make_localiser(name: str, model):
    """The localiser ``name``: facecast.locate.get_localiser where the package offers it, else the backend
    class; "aam" is the generic model given (the one MOAAM fits). FacecastError when it is unavailable."""
    if name == "aam":
        from facecast.locate.backend_aam import AamLocaliser

        return AamLocaliser(model)
    try:
        from facecast.locate import get_localiser
    except ImportError:
        get_localiser = None
    if get_localiser is not None:
        return get_localiser(name)
    if name == "dlib":
        from facecast.locate.backend_dlib import DlibLocaliser

        return DlibLocaliser()
    if name == "mediapipe":
        from facecast.locate.backend_mediapipe import MediapipeLocaliser

        return MediapipeLocaliser()
    raise FacecastError(f"unknown localiser backend {name!r}")


def _points(localiser, image: np.ndarray) -> tuple[np.ndarray | None, float]:
    """The best face's (68, 2) points (None: no face) and the milliseconds it took."""
    t = time.perf_counter()
    faces = localiser.locate(image)
    ms = (time.perf_counter() - t) * 1e3
    return (np.asarray(faces[0].points, dtype=np.float64) if faces else None), ms


def _scores(pred: np.ndarray | None, truth: np.ndarray, norm: float) -> tuple[float, float, float]:
    if pred is None:
        return np.inf, np.inf, np.inf
    gm, gx = metrics.gte(pred, truth, norm)
    return float(gm), float(gx), float(metrics.nme(pred, truth))


def _summarise(rows: list[tuple]) -> dict:
    a = np.array(rows, dtype=np.float64)
    finite = np.isfinite(a[:, 2])
    out = summary(a[:, 0], a[:, 1], np.where(finite, a[:, 2], np.nan), a[:, 3], a[:, 4], a[:, 5])
    out["nme"] = float(np.mean(a[finite, 2])) if finite.any() else float("nan")
    out["misses"] = int(np.sum(~np.isfinite(a[:, 0])))
    return out


def sweep_run(seed: int, rig_angle: float, o: StudioSweepOptions, rng: np.random.Generator) -> dict:
    """One seed and rig angle: per method a bench.fit summary (GTE_mean <= 0.1 overall and by yaw bin)."""
    from pathlib import Path

    from facecast.fit.fitter import FitSettings, fit_frame, project_result
    from facecast.fit.objective import KernelTables
    from facecast.fit.switch import threshold_angle
    from facecast.studio.datasets import DatasetOptions, read_dataset

    work = Path(o.work)
    work.mkdir(parents=True, exist_ok=True)
    fo = FitBenchOptions(seed=seed, identities=o.identities, frames=o.frames,
                         learning_identities=o.learning_identities, expressions=o.expressions,
                         rig_angle=rig_angle, background=o.background, budget=o.budget, work=o.work)
    model, _ = generic_model(work, fo)
    tables = KernelTables.from_model(model)
    mopt = DatasetOptions("multiview", seed=seed, identities=o.identities, frames=o.frames,
                          angle_deg=rig_angle, background=o.background)
    tag = f"multiview_s{seed}_i{o.identities}_f{o.frames}_a{rig_angle:g}_{o.background}"  # bench fit's
    mv = cached_dataset(work / tag, mopt)
    frames = frames_by_index(read_dataset(mv))
    localisers, unavailable = {}, {}
    for name in o.backends:
        try:
            localisers[name] = make_localiser(name, model)
        except FacecastError as exc:
            unavailable[name] = str(exc)
    starters = [o.start_backend] if o.start_backend else [n for n in localisers if n != "aam"][:1]
    starter = starters[0] if starters and starters[0] in localisers else None
    rows: dict[str, list] = {f"backend:{n}": [] for n in localisers}
    rows["moaam_coarse"] = []
    if starter is not None:
        rows.update({"moaam_landmarks": [], "multiview_start": []})
    start_cams: list[int] = []
    failures: list[dict] = []
    fit = FitSettings(mode="moaam", budget_warps=o.budget, depth=True, init="landmarks")
    if o.landmark_weight is not None:
        fit = replace(fit, landmark_weight=float(o.landmark_weight))
    if o.anchor_one_camera is not None:
        fit = replace(fit, anchor_one_camera=bool(o.anchor_one_camera))
    if o.position_weight is not None:
        fit = replace(fit, position_weight=float(o.position_weight))
    theta = float(np.degrees(threshold_angle([frames[0]["left"].camera, frames[0]["right"].camera])))
    for i, views in enumerate(frames):
        left, centre, right = views["left"], views["centre"], views["right"]
        truth, norm, yaw = centre.landmarks2d, frontal_d_eye(centre), float(np.degrees(centre.yaw))
        for name, loc in localisers.items():
            pts, ms = _points(loc, centre.image)
            rows[f"backend:{name}"].append((*_scores(pts, truth, norm), ms, 0, yaw))
        imgs = [gray_image(v.image, 0.0, rng) for v in (left, right)]
        pair = [left.camera, right.camera]
        res = fit_frame(model, imgs, pair, rng=rng, tables=tables,
                        settings=FitSettings(mode="moaam", budget_warps=o.budget, depth=True, init="coarse"))
        pred = project_result(tables, res, centre.camera)
        rows["moaam_coarse"].append((*_scores(pred, truth, norm), res.seconds * 1e3, res.warps, yaw))
        if starter is None:
            continue
        t = time.perf_counter()
        found = [_points(localisers[starter], v.image)[0] for v in (left, right)]
        locate_ms = (time.perf_counter() - t) * 1e3
        res = fit_frame(model, imgs, pair, rng=rng, tables=tables, landmarks=found, settings=fit)
        pred = project_result(tables, res, centre.camera)
        rows["moaam_landmarks"].append((*_scores(pred, truth, norm), res.seconds * 1e3 + locate_ms, res.warps,
                                        yaw))
        gm, gx = rows["moaam_landmarks"][-1][:2]
        if gm > FAIL_GTE:
            failures.append(failure_record(i, fo, centre, res, gm, gx, theta, tables,
                                           sum(f is not None for f in found)))
        if any(f is not None for f in found):
            from facecast.locate.multiview import multiview_start

            mvs = multiview_start(model, found, pair)
            start_cams.append(len(mvs.cameras_used))
            pred = centre.camera.project(_world(model, mvs))[0]
            rows["multiview_start"].append((*_scores(pred, truth, norm), 0.0, 0, yaw))
        else:
            start_cams.append(0)
            rows["multiview_start"].append((np.inf, np.inf, np.inf, 0.0, 0, yaw))
    out = {"seed": seed, "rig_angle": rig_angle, "frames": len(frames), "start_backend": starter,
           "unavailable": unavailable, "methods": {k: _summarise(v) for k, v in rows.items()}}
    if starter is not None:
        out["start_cameras"] = {str(n): int(start_cams.count(n)) for n in (0, 1, 2)}
        out["failures"] = failures
        out["failure_summary"] = failure_summary(failures)
    return out


def _world(model, mvs) -> np.ndarray:
    w = model.pose(model.shape(mvs.C), mvs.P)
    w[:, 2] += mvs.tz
    return w


def _compare(runs: Sequence[dict]) -> dict:
    """Per method: worst and median over the runs of the fraction within GTE_mean 0.1, overall and per yaw
    bin; and whether MOAAM from landmarks is at least each backend in every bin of every run."""
    methods = sorted({m for r in runs for m in r["methods"]})
    agg = {}
    for m in methods:
        vals = [r["methods"][m]["gte_mean_le_0.1"] for r in runs if m in r["methods"]]
        bins: dict[str, list[float]] = {}
        for r in runs:
            for b, v in r["methods"].get(m, {}).get("by_yaw", {}).items():
                bins.setdefault(b, []).append(v)
        agg[m] = {"worst": float(np.min(vals)), "median": float(np.median(vals)),
                  "by_yaw_worst": {b: float(np.min(v)) for b, v in bins.items()}}
    verdict = {}
    if "moaam_landmarks" in methods:
        for m in methods:
            if not m.startswith("backend:"):
                continue
            ok = all(r["methods"]["moaam_landmarks"]["by_yaw"].get(b, 0.0) >= v
                     for r in runs if m in r["methods"] for b, v in r["methods"][m]["by_yaw"].items())
            verdict[f"landmarks_ge_{m.split(':', 1)[1]}_every_bin"] = bool(ok)
        verdict["landmarks_ge_0.95_every_run"] = bool(all(
            r["methods"]["moaam_landmarks"]["gte_mean_le_0.1"] >= 0.95 for r in runs))
    return {"by_method": agg, "goals": verdict}


def run_studio_sweep(options: StudioSweepOptions | None = None, **overrides) -> dict:
    """The sweep over ``options.seeds`` x ``options.rig_angles`` (``overrides``: fields of
    StudioSweepOptions); returns the JSON-ready result: each run, then the comparison over runs."""
    o = StudioSweepOptions(**overrides) if options is None else options
    t0 = time.perf_counter()
    runs = []
    for seed in o.seeds:
        for angle in o.rig_angles:
            runs.append(sweep_run(int(seed), float(angle), o, np.random.default_rng([int(seed), 7])))
    return {"options": asdict(o), "runs": runs, "summary": _compare(runs),
            "total_s": time.perf_counter() - t0}
