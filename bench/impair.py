"""`facecast bench impair`: what loss, bursts, reordering, duplicates and jitter between a player
and a renderer do to what the renderer draws.

Each level runs a few seconds through a router on loopback: a player in a child process (as on
another machine) publishes Frames at the camera rate through an injection layer on its side
(``ImpairedPublisher`` over ``DelayedPublisher``), and a renderer here plays them out and draws
in `facecast renderer`'s loop with its adaptive playout delay (or a fixed delay, or on a fixed
tick, for comparison).
Per level it reports the staleness of what was drawn (draw time minus the capture time of the
newest frame used) at p50/p99, the share of drawn images in each playout state (held,
interpolated, extrapolated, stale = fading), and how the renderer classified what arrived.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from bench import emit
from facecast.cliargs import parse_size
from facecast.errors import UsageError

from .stream import N_APPEARANCE, bench_profile, studio_avatar

SESSION_PREFIX = "impair"
PLAYER = "p00"


@dataclass(frozen=True)
class Impairment:
    """One level of damage on the publishing side. loss, burst_start, burst_end, duplicate,
    reorder: probabilities as in ``ImpairedPublisher``; jitter: extra delay per frame, uniform in
    [0, jitter] seconds; late: probability that a frame is held ``late_delay`` seconds instead."""

    name: str
    loss: float = 0.0
    burst_start: float = 0.0
    burst_end: float = 0.5
    duplicate: float = 0.0
    reorder: float = 0.0
    jitter: float = 0.0
    late: float = 0.0
    late_delay: float = 0.5


LEVELS = (
    Impairment("clean"),
    Impairment("loss-1%", loss=0.01),
    Impairment("loss-5%", loss=0.05),
    Impairment("loss-20%", loss=0.20),
    # bursts of mean length 1/burst_end = 4 frames, about 7 % of frames lost in all
    Impairment("bursts", burst_start=0.02, burst_end=0.25),
    Impairment("reorder-10%", reorder=0.10),
    Impairment("duplicate-10%", duplicate=0.10),
    Impairment("jitter-40ms", jitter=0.04),
    Impairment("late-2%", late=0.02, late_delay=0.3),
    Impairment("mixed", loss=0.05, burst_start=0.01, burst_end=0.3, duplicate=0.05, reorder=0.05,
               jitter=0.02),
)


class ImpairedLink:
    """A Publisher that spoils and delays what it is given before ``inner`` sends it: the
    ``Impairment``'s loss, bursts, duplicates and reordering, then its per-frame delay. Every
    choice comes from ``rng``. Close it to send what is still held back."""

    def __init__(self, inner, level: Impairment, rng: np.random.Generator) -> None:
        from facecast.testing.faults import DelayedPublisher, ImpairedPublisher

        self.level = level
        self.delayed = None
        if level.jitter > 0 or level.late > 0:
            self.delayed = DelayedPublisher(inner, rng, jitter=level.jitter, late=level.late,
                                            late_delay=level.late_delay)
        self.impaired = ImpairedPublisher(self.delayed or inner, rng, loss=level.loss,
                                          burst_start=level.burst_start, burst_end=level.burst_end,
                                          duplicate=level.duplicate, reorder=level.reorder)

    def put(self, key: str, payload: bytes) -> None:
        self.impaired.put(key, payload)

    def counts(self) -> dict[str, int]:
        c = dict(self.impaired.counts)
        c["late"] = self.delayed.counts["late"] if self.delayed is not None else 0
        return c

    def close(self) -> None:
        self.impaired.flush()
        if self.delayed is not None:
            self.delayed.close()


def frame_stream(n_appearance: int, rng: np.random.Generator):
    """An endless smooth random walk of (pose (6,), C_G (n_appearance,)) pairs in the bench ranges."""
    c = np.zeros(n_appearance)
    yaw = 0.0
    while True:
        c = 0.9 * c + 0.3 * rng.normal(size=n_appearance)
        yaw = 0.95 * yaw + 0.05 * rng.normal()
        yield np.array([0.0, np.clip(yaw, -1.5, 1.5), 0.0, 0.0, 0.0, 1.0]), np.clip(c, -3, 3)


def publish(publisher, key: str, ranges, rng: np.random.Generator, n_frames: int, rate: float,
            stop: threading.Event | None = None, first_seq: int = 0) -> list[float]:
    """Put ``n_frames`` Frames on ``key`` at ``rate`` Hz (seq from ``first_seq``, capture time =
    time.time() at creation); returns their capture times."""
    from protocol.codec import encode_frame
    from protocol.messages import Frame

    frames = frame_stream(ranges.n_appearance, rng)
    start = time.monotonic()
    times = []
    for i in range(n_frames):
        if stop is not None and stop.is_set():
            break
        pose, c = next(frames)
        frame = Frame(seq=first_seq + i, capture_time=time.time(), pose=pose, appearance=c, fit_error=0.1)
        publisher.put(key, encode_frame(frame, ranges))
        times.append(frame.capture_time)
        delay = start + (i + 1) / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return times


def _player_main(endpoint: str, levels: tuple[Impairment, ...], n_aus: int, rate: float,
                 seconds: float, seed: int, conn) -> None:
    """Child process: one player, one session per level, told when to start each level."""
    from protocol.codec import encode_profile
    from protocol.keys import frame_key, online_key, profile_key
    from services.zenoh_bus import ZenohBus, zenoh_config

    conf = zenoh_config(connect=[endpoint], mode="client", connect_timeout=10.0)
    with ZenohBus.open(conf) as bus:
        conn.send("open")
        for i, level in enumerate(levels):
            session = f"{SESSION_PREFIX}{i}"
            profile = bench_profile(PLAYER, n_aus, np.random.default_rng([seed, i]))
            served = bus.serve(profile_key(session, PLAYER), encode_profile(profile))
            token = bus.declare_token(online_key(session, PLAYER))
            conn.send("up")
            if conn.recv() != "go":
                break
            link = ImpairedLink(bus, level, np.random.default_rng([seed, i, 1]))
            publish(link, frame_key(session, PLAYER), profile.ranges,
                    np.random.default_rng([seed, i, 2]), int(round(seconds * rate)), rate)
            link.close()
            conn.send(("done", time.time(), link.counts()))
            token.close()
            served.close()
        conn.recv()  # wait to be let go, so that no undeclaration races the parent's last reads


def percentiles_ms(values_s: list[float]) -> dict[str, float | None]:
    a = np.asarray(values_s, dtype=np.float64) * 1000.0
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def summarize(drawn_states: list[str], staleness_s: list[float], outcomes: dict[str, int],
              sent: dict[str, int]) -> dict:
    """The figures of one level from what was drawn and how arrivals were classified."""
    n = len(drawn_states)
    shares = {s: (drawn_states.count(s) / n if n else 0.0)
              for s in ("held", "interpolated", "extrapolated", "stale")}
    return {"drawn": n, "staleness_ms": percentiles_ms(staleness_s), "state_share": shares,
            "extrapolated_share": shares["extrapolated"],
            "received": {k: outcomes.get(k, 0) for k in
                         ("accepted", "duplicate", "old", "stale_arrival", "disordered", "lost",
                          "restart")},
            "sender": sent}


def _wait(conn, timeout: float, what: str):
    if not conn.poll(timeout):
        raise UsageError(f"the benchmark's player did not {what} within {timeout:.0f} s")
    return conn.recv()


def _await_done(conn, stop: threading.Event, box: list) -> None:
    """Wait for the player's ("done", ...) message, put it in ``box`` and set ``stop``."""
    while not stop.is_set():
        if conn.poll(0.05):
            box.append(conn.recv())
            stop.set()


def run_impair(levels: tuple[Impairment, ...], seconds: float, rate: float, render_fps: float,
               size: tuple[int, int], seed: int, delay: float | str | None = "auto",
               tick: bool = False) -> dict:
    """Run every level in turn; ``delay``: the playout delay (s), "auto" for the adaptive one
    (as `facecast renderer` by default), None for RendererConfig's default. The renderer runs
    `facecast renderer`'s loop (drawing as frames arrive or come due, redrawing between frames at
    most ``render_fps`` times a second); ``tick``: draw on a fixed ``render_fps`` tick instead."""
    from services.renderer.draw import AvatarDrawer
    from services.renderer.main import RunOptions, run_renderer
    from services.renderer.service import RendererConfig, RendererService
    from services.router import RouterThread
    from services.zenoh_bus import ZenohBus, zenoh_config

    router = RouterThread.on_loopback()
    endpoint = router.endpoint
    avatar = studio_avatar()
    ctx = mp.get_context("spawn")
    conn, child_conn = ctx.Pipe()
    child = ctx.Process(target=_player_main, args=(endpoint, levels, avatar.vertex_map.n_params, rate,
                                                   seconds, seed, child_conn), daemon=True)
    child.start()
    config = RendererConfig(session=f"{SESSION_PREFIX}0", redraw_interval=1.0 / render_fps)
    if delay == "auto":
        config = replace(config, playout=replace(config.playout, delay=0.02, adaptive=True))
    elif delay is not None:
        config = replace(config, playout=replace(config.playout, delay=delay))
    results = {"rate_hz": rate, "render_fps": render_fps, "seconds_per_level": seconds,
               "renderer_size": list(size), "loop": "tick" if tick else "due",
               "playout": asdict(config.playout), "levels": {}}
    drawer = AvatarDrawer(*size)
    drawer.draw(avatar, np.zeros(avatar.vertex_map.n_params))  # shaders compiled before any level
    period = 1.0 / render_fps
    try:
        _wait(conn, 60, "start")
        with ZenohBus.open(zenoh_config(connect=[endpoint], mode="client", connect_timeout=10.0)) as bus:
            for i, level in enumerate(levels):
                _wait(conn, 30, "come up")
                cfg = replace(config, session=f"{SESSION_PREFIX}{i}")
                service = RendererService(bus, cfg, {"cartoon": avatar}, drawer)
                states, staleness, delays, done = [], [], [], []

                def on_pass(drawn, states=states, staleness=staleness, delays=delays) -> None:
                    for d in drawn:
                        states.append(d.state)
                        staleness.append(d.drawn_at - d.capture_time)
                        delays.append(d.delay)

                try:
                    deadline = time.monotonic() + 20
                    while PLAYER not in service.players or service.players[PLAYER].profile is None:
                        if time.monotonic() > deadline:
                            raise UsageError("the renderer never got the benchmark player's profile")
                        service.step()
                        time.sleep(0.02)
                    conn.send("go")
                    went = time.monotonic()
                    if tick:
                        next_tick = time.monotonic()
                        while not done:
                            on_pass(service.step())
                            if conn.poll():
                                done.append(conn.recv())
                            next_tick += period
                            pause = next_tick - time.monotonic()
                            if pause > 0:
                                time.sleep(pause)
                            else:
                                next_tick = time.monotonic()
                        stats = service.stats()
                    else:
                        stop = threading.Event()
                        waiter = threading.Thread(target=_await_done, args=(conn, stop, done), daemon=True)
                        waiter.start()
                        stats = run_renderer(service, RunOptions(fps=render_fps), stop, on_pass=on_pass)
                        waiter.join()
                    ran = time.monotonic() - went
                finally:
                    service.close()
                figures = summarize(states, staleness, stats["playout"], done[0][2])
                figures["draw_fps"] = len(states) / ran if ran > 0 else 0.0
                # the delay the last half of the level played at (the first half adapts)
                figures["playout_delay_ms"] = (1000.0 * float(np.median(delays[len(delays) // 2:]))
                                               if delays else None)
                player = stats["players"].get(PLAYER, {})
                figures["late_share"] = player.get("late_share")
                figures["stalls"] = player.get("stalls")
                figures["impairment"] = asdict(level)
                figures["renderer_rejected"] = stats["rejected"]
                results["levels"][level.name] = figures
                print(f"{level.name}: staleness p50 {figures['staleness_ms']['p50']:.0f} ms, "
                      f"p99 {figures['staleness_ms']['p99']:.0f} ms, extrapolated "
                      f"{100 * figures['extrapolated_share']:.1f} %, stale "
                      f"{100 * figures['state_share']['stale']:.1f} %, playout delay "
                      f"{figures['playout_delay_ms'] or 0:.0f} ms", flush=True)
        conn.send("bye")
    finally:
        child.join(15)
        if child.is_alive():
            child.kill()
        router.close(10)
    return results


def impair(parser):
    parser.add_argument("--json", type=Path, default=None, help="write the figures here too")
    parser.add_argument("--seconds", type=float, default=4.0, help="seconds of stream per level")
    parser.add_argument("--rate", type=float, default=25.0, help="frames per second sent")
    parser.add_argument("--render-fps", type=float, default=60.0,
                        help="the renderer's rate of redraws between frames, or with --tick its draw "
                             "rate (not a multiple of --rate: a locked phase hides or exaggerates "
                             "extrapolation)")
    parser.add_argument("--delay", default="auto",
                        help="playout delay in seconds, or auto for the adaptive delay (default, as "
                             "`facecast renderer`)")
    parser.add_argument("--tick", action="store_true",
                        help="draw on a fixed --render-fps tick instead of the renderer's loop "
                             "(drawing as frames arrive or come due)")
    parser.add_argument("--size", default="800x600", help="avatar image size WxH")
    parser.add_argument("--levels", default=None,
                        help="comma-separated level names (default: all: "
                             + ", ".join(level.name for level in LEVELS).replace("%", "%%") + ")")
    parser.add_argument("--seed", type=int, default=0)

    def run(args) -> int:
        size = parse_size(args.size)
        if args.seconds <= 0 or args.rate <= 0 or args.render_fps <= 0:
            raise UsageError("--seconds, --rate and --render-fps must be positive")
        delay = args.delay
        if delay != "auto":
            try:
                delay = float(delay)
            except ValueError:
                raise UsageError(f"--delay takes seconds or auto, got {delay!r}") from None
            if delay < 0:
                raise UsageError("--delay must be >= 0 seconds")
        by_name = {level.name: level for level in LEVELS}
        names = args.levels.split(",") if args.levels else list(by_name)
        unknown = [n for n in names if n not in by_name]
        if unknown:
            raise UsageError(f"unknown level(s) {unknown}; choose from {list(by_name)}")
        results = run_impair(tuple(by_name[n] for n in names), args.seconds, args.rate,
                             args.render_fps, size, args.seed, delay, tick=args.tick)
        results["n_appearance"] = N_APPEARANCE
        emit(results, args.json)
        return 0

    return run
