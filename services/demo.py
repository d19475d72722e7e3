"""`facecast demo`: the main job on the embedded defaults, nothing to configure.

Starts a zenoh router on loopback, enrols the synthetic gamer (cached after the first run), runs
the analyzer and the renderer as separate processes talking over zenoh, plays about 10 s of the
gamer's performance, and writes ``demo/demo.mp4`` (the gamer's two views | fitted landmarks |
avatar) and ``demo/summary.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from facecast.errors import FacecastError, UsageError
from facecast.net import free_port
from facecast.progress import Progress
from services.stats import percentiles

PLAYER = "gamer"
SESSION = "demo"
TILE = (640, 480)  # the avatar's size: the height of the two camera rows beside it


def child_environment(environ=None) -> dict[str, str]:
    """The environment of the demo's processes: this one's, with OpenBLAS on one thread unless
    it is set (as `make demo` and the compose file set it). The fits and the drawing gain nothing
    from BLAS threads, whose spinning takes the cores the other processes need: a tracked fit
    measured 87-160 ms of CPU with them against 11-12 ms without, under load."""
    env = dict(os.environ if environ is None else environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def _facecast(*args: str, log: Path) -> subprocess.Popen:
    out = log.open("w")
    return subprocess.Popen([sys.executable, "-m", "facecast.cli", *args], stdout=out,
                            stderr=subprocess.STDOUT, text=True, env=child_environment())


class LineCount:
    """Counts the complete lines of a file that another process appends to, reading only what
    was added since the last call. The progress bar used to re-read and parse the whole log every
    quarter second: 3.3 MB and about 0.1 s of CPU per look by the end of a 10 s run, up to 40 % of
    one of the cores the analyzer and the renderer share (0.2 ms now)."""

    def __init__(self, path: Path):
        self.path = path
        self.offset = 0
        self.lines = 0

    def __call__(self) -> int:
        try:
            with self.path.open("rb") as f:
                f.seek(self.offset)
                added = f.read()
        except FileNotFoundError:
            return self.lines
        end = added.rfind(b"\n") + 1  # a line still being written waits for its end
        self.lines += added.count(b"\n", 0, end)
        self.offset += end
        return self.lines


def _read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a line still being written
            break
    return out


def analyzer_arguments(endpoint: str, cache: Path, work: Path, n_frames: int, fps: float, seed: int,
                       gamer: Path | None = None, budget: int | None = None) -> list[str]:
    """The `facecast analyzer` arguments of the demo's player: the synthetic gamer, or with
    ``gamer`` the photo-real studio gamer of that folder (`facecast studio gamer`), performing;
    ``budget``: the warps per tracked frame (None: the analyzer's default)."""
    args = ["analyzer", "--connect", endpoint, "--session", SESSION, "--player", PLAYER,
            "--profiles", str(cache / "profiles"), "--synthetic", "--frames", str(n_frames),
            "--fps", str(fps), "--seed", str(seed), "--record", str(work / "analyzer"),
            "--record-after", "--stats", str(work / "analyzer.json")]
    if gamer is not None:
        args += ["--gamer", str(gamer)]
    if budget is not None:
        args += ["--budget", str(budget)]
    return args


def renderer_arguments(endpoint: str, cache: Path, work: Path, avatar: str, fps: float) -> list[str]:
    """The `facecast renderer` arguments of the demo: it logs every image it draws (the demo
    draws them again for demo.mp4 afterwards) and writes no video while it streams."""
    return ["renderer", "--connect", endpoint, "--session", SESSION, "--avatars-dir",
            str(cache / "avatars"), "--avatar", avatar, "--frame-log", str(work / "drawn.jsonl"),
            "--stats", str(work / "renderer.json"), "--fps", str(fps),
            "--size", f"{TILE[0]}x{TILE[1]}", "--idle-exit", "3"]


def ensure_enrolled(cache: Path, avatars: list[str], quiet: bool) -> None:
    """Enrol the avatars and the synthetic gamer into ``cache`` unless a valid profile is there."""
    from enroll.profile import load_profile
    from facecast import cli

    profiles = cache / "profiles"
    try:
        profile = load_profile(profiles, PLAYER)
        if all(a in profile.atms for a in avatars):
            print(f"facecast demo: using the enrolled player in {profiles}", flush=True)
            return
    except FacecastError:
        pass
    print("facecast demo: enrolling the synthetic gamer (first run only; cached in "
          f"{cache})", flush=True)
    args = ["enroll", "gamer", "--player", PLAYER, "--synthetic", "--avatars", ",".join(avatars),
            "--cache", str(cache / "models"), "--avatars-dir", str(cache / "avatars"),
            "--profiles", str(profiles)]
    if quiet:
        args.append("--quiet")
    code = cli.main(args)
    if code != 0:
        raise UsageError("enrolment failed (see above); rerun `make demo` once it is fixed")


def avatar_images(drawn: list[dict], model, size: tuple[int, int]):
    """The avatar image of each line of the renderer's frame log, drawn again from its logged C_A
    and pose by the renderer's own drawer at the renderer's tile size: the pixels the renderer drew
    for the demo's one player (the renderer of the demo encodes no video while it streams; in a
    page of several players a tile's pixel can differ by a level of 255)."""
    from services.renderer.grid import GridDrawer

    drawer = GridDrawer(*size)
    drawer.warm(model)
    for entry in drawn:
        yield drawer.draw_players([(PLAYER, model, np.asarray(entry["c_avatar"]),
                                    np.asarray(entry["pose"]))])[PLAYER]


def compose(work: Path, out: Path, fps: float, avatars: Path, avatar_name: str,
            size: tuple[int, int] = TILE) -> int:
    """demo.mp4: [raw views | fitted landmarks] beside the avatar, one frame per rendered image."""
    from enroll.avatar import avatar_dir, load_avatar

    drawn = _read_jsonl(work / "drawn.jsonl")
    raw = cv2.VideoCapture(str(work / "analyzer" / "raw.mp4"))
    fitted = cv2.VideoCapture(str(work / "analyzer" / "views.mp4"))
    raws, fits = [], []
    while True:
        ok1, a = raw.read()
        ok2, b = fitted.read()
        if not (ok1 and ok2):
            break
        raws.append(a)
        fits.append(b)
    for cap in (raw, fitted):
        cap.release()
    if not raws:
        raise UsageError("the analyzer recorded no frames; see demo/work/analyzer.log")
    model = load_avatar(avatar_dir(avatars, avatar_name))
    writer = None
    n = 0
    for entry, rgb in zip(drawn, avatar_images(drawn, model, size), strict=True):
        av = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        seq = min(int(entry["seq"]), len(raws) - 1)
        left = np.vstack([raws[seq], fits[seq]])  # (2h, 2w)
        h = left.shape[0]
        av = cv2.resize(av, (int(round(av.shape[1] * h / av.shape[0])), h))
        frame = np.hstack([left, av])
        for text, x in (("cameras", 8), ("fitted landmarks", 8)):
            y = 20 if text == "cameras" else raws[0].shape[0] + 20
            cv2.putText(frame, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                        cv2.LINE_AA)
        cv2.putText(frame, f"avatar (seq {entry['seq']}, {entry['state']})", (left.shape[1] + 8, 20),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        if writer is None:
            writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                     (frame.shape[1], frame.shape[0]))
        writer.write(frame)
        n += 1
    if writer is not None:
        writer.release()
    return n


def retarget_error(cache: Path, analyzed: list[dict], avatar_name: str) -> float | None:
    """Mean vertex distance / D_eye between the avatar driven through the ATM (from the analyzer's
    fitted C_G) and the same avatar driven by the ground-truth action units."""
    from enroll.avatar import avatar_dir, load_avatar
    from enroll.profile import load_profile
    from facecast.studio.avatars import make_avatar

    model = load_avatar(avatar_dir(cache / "avatars", avatar_name))
    A0 = load_profile(cache / "profiles", PLAYER).atms[avatar_name].A0
    rig = make_avatar(avatar_name)
    errs = []
    for e in analyzed:
        if "truth_intended" not in e:
            return None
        pred = model.vertex_map.vertices(A0 @ np.asarray(e["C"]))
        true = rig.vertices(np.asarray(e["truth_intended"]))
        errs.append(np.linalg.norm(pred - true, axis=1).mean() / model.d_eye)
    return float(np.mean(errs)) if errs else None


def retarget_fidelity(cache: Path, analyzed: list[dict], avatar_name: str, fps: float) -> dict:
    """The relative expression error of the streamed avatar (facecast.retarget.fidelity) over its moving
    vertices: the avatar through the ATM from the analyzer's fitted C_G against the same avatar driven by
    the intended action units. {"expr_rel_mean": whole performance, "expr_rel_p95": over one-second
    windows at ``fps``}; empty when the frames carry no ground truth."""
    from enroll.avatar import avatar_dir, load_avatar
    from enroll.profile import load_profile
    from facecast.retarget.fidelity import (
        reference_masks,
        relative_error,
        window_frames,
        windowed_relative_errors,
    )
    from facecast.studio.avatars import make_avatar

    if not analyzed or any("truth_intended" not in e for e in analyzed):
        return {}
    model = load_avatar(avatar_dir(cache / "avatars", avatar_name))
    atm = load_profile(cache / "profiles", PLAYER).atms[avatar_name]
    rig = make_avatar(avatar_name)
    zero = np.zeros(rig.n_aus)
    neutral = rig.vertices(zero)
    keys = np.stack([rig.vertices(w) for w in model.weights])
    mask, _ = reference_masks(neutral, rig.au_deltas, keys, rig.landmarks(zero), model.d_eye)
    pred = model.vertex_map.vertices(atm.apply(np.array([e["C"] for e in analyzed])))
    true = np.stack([rig.vertices(np.asarray(e["truth_intended"])) for e in analyzed])
    try:
        win = windowed_relative_errors(pred, true, neutral, mask, window_frames(fps))
        return {"expr_rel_mean": relative_error(pred, true, neutral, mask),
                "expr_rel_p95": float(np.percentile(win, 95))}
    except UsageError:  # a performance that never leaves neutral has no relative error
        return {}


def quantisation_vs_noise(cache: Path, analyzed: list[dict]) -> dict:
    """The worst-case quantisation error of C_G against the fitting noise.

    The noise of each parameter is estimated from the fitted sequence itself: the second
    difference of a smooth trajectory is small, so for white fitting noise of standard deviation
    σ it has standard deviation σ·√6 (over frames the camera took one after another).
    """
    from enroll.profile import load_profile
    from protocol.quantize import worst_case_error

    q = load_profile(cache / "profiles", PLAYER).ranges.appearance
    quant = worst_case_error(q.lo, q.hi, q.bits)
    C = np.array([e["C"] for e in analyzed])
    # only over three consecutive camera frames: a frame the camera dropped is a longer step
    index = np.array([e.get("index", e.get("seq", k)) for k, e in enumerate(analyzed)])
    steady = (np.diff(index[:-1]) == 1) & (np.diff(index[1:]) == 1) if len(C) >= 3 else []
    if np.count_nonzero(steady) < 2:
        return {}
    noise = np.std(np.diff(C, n=2, axis=0)[steady], axis=0) / np.sqrt(6.0)
    return {"quant_error_max": float(quant.max()), "fit_noise_std_median": float(np.median(noise)),
            "quant_over_noise_max": float(np.max(quant / np.maximum(noise, 1e-12)))}


def _percentiles(name: str, values_ms: list[float]) -> dict:
    return percentiles(name, values_ms, (50, 99))


def latency_figures(drawn: list[dict]) -> dict:
    """The latency figures of the renderer's frame log (times in s, figures in ms), per frame at
    its first draw: capture -> drawn (``latency_ms``), capture -> arrival at the renderer (the fit,
    publishing and the network: ``transit_ms``) and arrival -> drawn (the renderer's share:
    ``arrival_to_drawn_ms``), that share split at the start of the drawing pass
    (``arrival_to_pass_ms``: waiting for the loop and the playout delay; ``pass_ms``: drawing); the
    median playout delay over every draw, and draws per frame. Each line's capture time is that of
    the frame it shows (``seq``; services.renderer.playout.Shown.capture_time)."""
    first: dict[int, dict] = {}
    for d in drawn:
        first.setdefault(int(d["seq"]), d)
    lat = [1000.0 * (d["drawn_at"] - d["capture_time"]) for d in first.values()]
    arrived = [d for d in first.values() if d.get("arrived_at") is not None]
    transit = [1000.0 * (d["arrived_at"] - d["capture_time"]) for d in arrived]
    wait = [1000.0 * (d["drawn_at"] - d["arrived_at"]) for d in arrived]
    started = [d for d in arrived if d.get("started_at") is not None]
    wake = [1000.0 * (d["started_at"] - d["arrived_at"]) for d in started]
    draw = [1000.0 * (d["drawn_at"] - d["started_at"]) for d in started]
    delays = [1000.0 * d["delay"] for d in drawn if d.get("delay") is not None]
    return {**_percentiles("latency_ms", lat), **_percentiles("transit_ms", transit),
            **_percentiles("arrival_to_drawn_ms", wait),
            **_percentiles("arrival_to_pass_ms", wake), **_percentiles("pass_ms", draw),
            "playout_delay_ms_median": float(np.median(delays)) if delays else None,
            "draws_per_frame": len(drawn) / len(first) if first else None}


def demo(parser: argparse.ArgumentParser):
    parser.add_argument("--out", type=Path, default=Path("demo"),
                        help="folder for demo.mp4 and summary.json (default demo)")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the performance")
    parser.add_argument("--fps", type=float, default=25.0, help="camera frame rate")
    parser.add_argument("--avatar", default="cartoon", help="avatar to drive (default cartoon)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="enrolment cache (default <out>/.cache)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the performance")
    parser.add_argument("--gamer", type=Path, default=None, metavar="DIR",
                        help="a photo-real studio gamer folder (`facecast studio gamer`) performs "
                             "instead of the built-in synthetic gamer (the enrolment stays the "
                             "built-in gamer's)")
    parser.add_argument("--budget", type=int, default=None, metavar="WARPS",
                        help="warps per tracked frame (default: the analyzer's; fewer fit sooner "
                             "and less accurately)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")

    def run(args) -> int:
        if args.seconds <= 0 or args.fps <= 0:
            raise UsageError("--seconds and --fps must be positive")
        if args.budget is not None and args.budget < 1:
            raise UsageError("--budget must be at least 1 warp")
        if args.gamer is not None and not args.gamer.is_dir():
            raise UsageError(f"--gamer {args.gamer} is not a folder; make one with "
                             "`facecast studio gamer`")
        out = args.out
        work = out / "work"
        work.mkdir(parents=True, exist_ok=True)
        cache = args.cache or out / ".cache"
        ensure_enrolled(cache, [args.avatar], args.quiet)
        n_frames = int(round(args.seconds * args.fps))
        load_start = os.getloadavg()[0]  # the machine's 1-minute load: the latency depends on it
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        print(f"facecast demo: router on {endpoint}; analyzer and renderer start", flush=True)
        router = _facecast("router", "--listen", endpoint, log=work / "router.log")
        procs = [router]
        try:
            time.sleep(0.5)
            if router.poll() is not None:
                raise UsageError(f"the router did not start; see {work / 'router.log'}")
            renderer = _facecast(*renderer_arguments(endpoint, cache, work, args.avatar, args.fps),
                                 log=work / "renderer.log")
            procs.append(renderer)
            analyzer = _facecast(*analyzer_arguments(endpoint, cache, work, n_frames, args.fps,
                                                     args.seed, args.gamer, args.budget),
                                 log=work / "analyzer.log")
            procs.append(analyzer)
            sent = LineCount(work / "analyzer" / "analyzer.jsonl")
            with Progress(n_frames, "streaming", quiet=args.quiet) as bar:
                while analyzer.poll() is None:
                    bar.advance(min(sent(), n_frames) - bar.done)
                    # an exit 0 is the renderer's idle exit once the player left, while the
                    # analyzer may still be writing its recording
                    if renderer.poll() not in (None, 0):
                        raise UsageError(f"the renderer failed; see {work / 'renderer.log'}")
                    time.sleep(0.25)
                bar.advance(n_frames - bar.done)
            if analyzer.returncode != 0:
                raise UsageError(f"the analyzer failed; see {work / 'analyzer.log'}")
            renderer.wait(timeout=60)
        finally:
            for p in procs[::-1]:
                if p.poll() is None:
                    p.terminate()
                    try:
                        p.wait(timeout=15)
                    except subprocess.TimeoutExpired:
                        p.kill()
        load_end = os.getloadavg()[0]
        analyzed = _read_jsonl(work / "analyzer" / "analyzer.jsonl")
        drawn = _read_jsonl(work / "drawn.jsonl")
        a_stats = json.loads((work / "analyzer.json").read_text())
        r_stats = json.loads((work / "renderer.json").read_text())
        n = compose(work, out / "demo.mp4", args.fps, cache / "avatars", args.avatar)
        summary = {
            "frames": a_stats["frames"], "fps": a_stats["fps"],
            "camera_dropped": a_stats.get("camera_dropped"),
            "withheld": a_stats.get("withheld"), "skipped": a_stats.get("skipped"),
            "reinitialised": a_stats.get("reinitialised"),
            "bytes_per_frame": a_stats["bytes_per_frame"],
            **latency_figures(drawn),
            "retarget_err_mean": retarget_error(cache, analyzed, args.avatar),
            **retarget_fidelity(cache, analyzed, args.avatar, args.fps),
            "fit_ms_median": a_stats["fit_ms_median"],
            **{k: a_stats.get(k) for k in ("fit_ms_p90", "fit_ms_p99", "fit_cpu_ms_p50",
                                           "fit_cpu_ms_p99", "camera_wait_ms_p50",
                                           "camera_wait_ms_p99", "send_ms_p50", "send_ms_p99")},
            **{f"draw_{k}": r_stats.get("passes", {}).get(k) for k in ("ms_p50", "ms_p99", "cpu_ms_p50",
                                                                      "cpu_ms_p99")},
            "modes": a_stats["modes"],
            "rendered": len(drawn), "video_frames": n, "avatar": args.avatar,
            **quantisation_vs_noise(cache, analyzed),
            "load_average": [round(load_start, 2), round(load_end, 2)],
        }
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        print(json.dumps(summary, indent=2))
        print(f"facecast demo: wrote {out / 'demo.mp4'} and {out / 'summary.json'}")
        return 0

    return run
