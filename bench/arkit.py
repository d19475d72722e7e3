"""``facecast bench arkit``: how close the per-frame ARKit-52 weights that a bridge sends come to the truth,
on a held-out performance of the synthetic gamer. Prints JSON.

The synthetic gamer enrols (key expressions, gamer model, ATM and the action-unit map, enroll.arkit), then
performs a held-out seeded trajectory in its own way. Each frame's C_G comes from the gamer model and the
frame's ground-truth landmarks, goes through the wire (quantised into a Frame with the profile's ranges and
decoded again), and the profile's map turns it into action-unit weights, then ARKit weights (enroll.arkit's
table). The truth is what the face performed with the gamer's personal scale divided out, which is what
enrolment calibrates to (as the ATM does); ``vs_performed`` compares with the raw performance instead.
``mean_baseline`` is the error of always sending the key expressions' mean weights: the map must beat it.

``vmc``: one OSC bundle per Frame (services.bridge.vmc): its size and message count, the bytes a second at
``fps``, and the median time to make one and to send it, to a listening socket and to a port nobody listens
on (their ratio: what an absent receiver costs next to a present one). ``recording``: the held-out
performance written as a recording at ``fps`` (services.bridge.recording) and described: Frame bytes and
recording bytes per minute of the player.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench import emit
from facecast.errors import UsageError

PERF_STRIDE = 10  # every PERF_STRIDE-th frame of a longer trajectory, so the frames cover many expressions


@dataclass(frozen=True)
class ArkitBench:
    seed: int = 0
    k: int = 28
    hdb_frames: int = 4000
    frames: int = 120
    fps: float = 25.0
    avatar: str = "cartoon"
    cache: Path | None = None
    quiet: bool = False


def _errors(pred: np.ndarray, truth: np.ndarray) -> dict:
    """Absolute errors over frames x weights, and the worst frame's mean."""
    e = np.abs(pred - truth)
    return {"mean_abs": round(float(e.mean()), 4), "p95_abs": round(float(np.percentile(e, 95)), 4),
            "max_abs": round(float(e.max()), 4),
            "worst_frame_mean_abs": round(float(e.mean(axis=1).max()), 4),
            "rmse": round(float(np.sqrt(np.mean(e**2))), 4)}


def run_arkit(cfg: ArkitBench) -> dict:
    from enroll.arkit import DRIVEN, arkit_weights
    from enroll.database import default_cache_dir
    from enroll.enrolment import (
        EnrolSettings,
        capture_synthetic_keys,
        enrol_avatar,
        enrol_player,
        key_expressions,
        stereo_cameras,
        synthetic_gamer,
    )
    from enroll.gamer import from_truth, gamer_params, imitate, synthetic_capture
    from facecast.progress import Progress
    from facecast.studio.expressions import ACTION_UNITS, expression_trajectory
    from protocol.codec import decode_frame, encode_frame
    from protocol.messages import Frame

    if cfg.frames < 1 or cfg.k < 3:
        raise UsageError("--frames must be >= 1 and --k >= 3")
    t0 = time.perf_counter()
    cache = cfg.cache or default_cache_dir()
    settings = EnrolSettings(k=cfg.k, hdb_frames=cfg.hdb_frames, budget_warps=0)
    head, style = synthetic_gamer(cfg.seed)
    cameras = stereo_cameras()
    keys = key_expressions(cache, settings, cfg.quiet)
    avatar = enrol_avatar(cfg.avatar, keys, settings, quiet=cfg.quiet)
    krng = np.random.default_rng([cfg.seed, 902])
    caps = capture_synthetic_keys(head, style, keys.weights, krng, cameras)
    profile = enrol_player("bench", [avatar], caps, cache, settings, krng, "truth", quiet=cfg.quiet).profile
    units = profile.units
    t_enrol = time.perf_counter() - t0

    prng = np.random.default_rng([cfg.seed, 907])
    asked = np.asarray(expression_trajectory(cfg.frames * PERF_STRIDE, prng, units=ACTION_UNITS),
                       dtype=np.float64)[::PERF_STRIDE]
    performed, shown, CG = [], [], []
    with Progress(cfg.frames, "held-out performance", quiet=cfg.quiet) as bar:
        for i, w in enumerate(asked):
            done = imitate(style, w, prng)
            cap = synthetic_capture(head, done, cameras, prng)
            c = gamer_params(profile.gamer_model, cap, from_truth(cap))
            wire = encode_frame(Frame(seq=i, capture_time=float(i), pose=np.zeros(6), appearance=c,
                                      fit_error=0.0), profile.ranges)
            CG.append(decode_frame(wire, profile.ranges).appearance)
            performed.append(done)
            shown.append(np.clip(done / style.scale, 0.0, 1.0))
            bar.advance()
    CG, performed, shown = np.stack(CG), np.stack(performed), np.stack(shown)
    au_pred = units.apply(CG)
    au_mean = np.broadcast_to(keys.weights.mean(axis=0), au_pred.shape)
    names = list(units.units)
    ark_pred = arkit_weights(au_pred, names)
    ark_true = arkit_weights(shown, names)
    ark_mean = arkit_weights(au_mean, names)
    per_name = np.abs(ark_pred - ark_true).mean(axis=0)
    au_err, au_base = _errors(au_pred, shown), _errors(au_mean, shown)
    ark_err, ark_base = _errors(ark_pred, ark_true), _errors(ark_mean, ark_true)
    return {
        "seed": cfg.seed, "k": cfg.k, "hdb_frames": cfg.hdb_frames, "frames": cfg.frames,
        "n_appearance": int(CG.shape[1]), "n_units": len(names), "n_arkit_driven": len(DRIVEN),
        "ridge": profile.info.get("au_map_ridge"),
        "action_units": {"error": au_err, "mean_baseline": au_base,
                         "ratio_to_baseline": round(au_err["mean_abs"] / max(au_base["mean_abs"], 1e-12), 3),
                         "vs_performed": _errors(au_pred, performed),
                         "per_unit_mean_abs": {n: round(float(v), 4) for n, v in zip(
                             names, np.abs(au_pred - shown).mean(axis=0), strict=True)}},
        "arkit": {"error": ark_err, "mean_baseline": ark_base,
                  "ratio_to_baseline": round(ark_err["mean_abs"] / max(ark_base["mean_abs"], 1e-12), 3),
                  "per_name_mean_abs": {n: round(float(v), 4)
                                        for n, v in zip(DRIVEN, per_name, strict=True)}},
        "vmc": vmc_figures(profile.to_wire(), CG, cfg.fps),
        "recording": recording_figures(profile.to_wire(), CG, cfg.fps),
        "seconds": {"enrol": round(t_enrol, 1), "total": round(time.perf_counter() - t0, 1)},
    }


def _frames(profile, CG: np.ndarray, fps: float) -> list:
    from protocol.messages import Frame

    return [Frame(seq=i, capture_time=1000.0 + i / fps, pose=[0.05, -0.1, 0.02, 0.01, 0.0, 1.0], appearance=c,
                  fit_error=0.1) for i, c in enumerate(CG)]


def _median_us(fn, items, repeat: int = 5) -> float:
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        for x in items:
            fn(x)
        runs.append((time.perf_counter() - t) / len(items) * 1e6)
    return float(np.median(runs))


def vmc_figures(profile, CG: np.ndarray, fps: float) -> dict:
    """Bundle size, messages, bytes/s at ``fps``; median make and send times (µs), present vs absent."""
    import socket

    from pythonosc.osc_bundle import OscBundle

    from services.bridge.vmc import UdpSender, vmc_bundle, vmc_frame

    frames = _frames(profile, CG, fps)
    bundles = [vmc_bundle(vmc_frame("bench", f, profile)) for f in frames]
    make_us = _median_us(lambda f: vmc_bundle(vmc_frame("bench", f, profile)), frames)
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    present = UdpSender("127.0.0.1", listener.getsockname()[1])
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    absent_port = probe.getsockname()[1]
    probe.close()
    absent = UdpSender("127.0.0.1", absent_port)
    present_us, absent_us = [], []
    for _ in range(15):  # interleaved, so both see the same machine load
        present_us.append(_median_us(present.send, bundles, repeat=1))
        absent_us.append(_median_us(absent.send, bundles, repeat=1))
        listener.setblocking(False)
        try:
            while True:
                listener.recv(65536)
        except BlockingIOError:
            pass
    present.close()
    absent.close()
    listener.close()
    size = len(bundles[0])
    return {"bundle_bytes": size, "bundle_bytes_max": max(map(len, bundles)),
            "messages_per_bundle": len(list(OscBundle(bundles[0]))), "fps": fps,
            "bytes_per_second": round(size * fps), "make_us_median": round(make_us, 1),
            "send_us_median_present": round(float(np.median(present_us)), 2),
            "send_us_median_absent": round(float(np.median(absent_us)), 2),
            "send_us_worst_run_absent": round(float(np.max(absent_us)), 2),
            "absent_over_present": round(float(np.median(absent_us) / np.median(present_us)), 3),
            "absent_dropped": absent.dropped, "absent_sent": absent.sent}


def recording_figures(profile, CG: np.ndarray, fps: float) -> dict:
    """The performance as a recording at ``fps`` (join, profile, frames, leave) -> describe()'s player."""
    import tempfile

    from protocol.codec import encode_frame, encode_profile
    from services.bridge.recording import Record, RecordingWriter, describe, read_recording

    frames = _frames(profile, CG, fps)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.fcrec"
        with RecordingWriter(path, "bench", 1000.0) as w:
            w.write(Record("join", 1000.0, "bench"))
            w.write(Record("profile", 1000.0, "bench", encode_profile(profile)))
            for f in frames:
                w.write(Record("frame", f.capture_time + 0.002, "bench", encode_frame(f, profile.ranges)))
            w.write(Record("leave", frames[-1].capture_time + 1.0 / fps, "bench"))
        info = describe(read_recording(path))
    player = info["players"]["bench"]
    player["profile_bytes"] = len(encode_profile(profile))
    player["file_bytes"] = info["bytes"]
    return player


def arkit(parser):
    """facecast bench arkit [--json out.json --seed S --k K --hdb-frames N --frames F]"""
    parser.add_argument("--json", type=Path, default=None, help="write the result here too")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--k", type=int, default=28, help="number of key expressions")
    parser.add_argument("--hdb-frames", type=int, default=4000, help="frames of the human database")
    parser.add_argument("--frames", type=int, default=120, help="held-out performance frames")
    parser.add_argument("--fps", type=float, default=25.0, help="frame rate of the VMC and recording figures")
    parser.add_argument("--avatar", default="cartoon", help="the avatar enrolled alongside")
    parser.add_argument("--cache", type=Path, default=None, help="cache directory")
    parser.add_argument("--quiet", action="store_true")

    def run(args) -> int:
        cfg = ArkitBench(seed=args.seed, k=args.k, hdb_frames=args.hdb_frames, frames=args.frames,
                         fps=args.fps, avatar=args.avatar, cache=args.cache, quiet=args.quiet)
        emit(run_arkit(cfg), args.json, indent=1)
        return 0

    return run
