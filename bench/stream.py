"""`facecast bench stream`: bytes per frame, capture -> drawn latency, fps and delivered frames
per player for K players through one router, or two routers in a chain, on loopback.

Players run in a separate process (as on separate machines), each with its own zenoh session,
liveliness token and profile queryable, publishing Frames at the camera rate. The renderer runs
its real loop (`facecast renderer`'s run_renderer: drawing as frames come due, the adaptive
playout delay, one pass per step into a grid of tiles). Fitting is not part of this measurement
(`facecast bench fit` measures it); the players replay seeded appearance vectors.

Beside the totals it reports each player's worst (``fps_per_player_min``, ``delivered_min``,
``player_p99_ms_max``), the p99 of the first second (players' first frames) apart from the rest,
the publishers' own timing (how late their ticks began, how long a tick's puts took: a capture
time is stamped at the put, so a late tick is not latency, but a busy publisher takes CPU), and
with ``--trace`` where the renderer's time went (services.renderer.trace: its steps, passes and
waits, the garbage collector's pauses, and each late frame's latency split into transit,
queueing and drawing).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bench import emit
from facecast.cliargs import parse_size
from facecast.errors import UsageError

if TYPE_CHECKING:
    from services.router import RouterThread

N_APPEARANCE = 24


@dataclass(frozen=True, eq=False)
class StudioAvatar:
    """A studio avatar driven directly by its action units (C_A = AU weights): a linear vertex
    map exact for the avatar's blendshape rig, enough to exercise the renderer's drawing path.
    Its mesh is linear in C_A everywhere (no clipping), as an enrolled avatar's is."""

    name: str
    vertex_map: object
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray

    def mesh(self, c_avatar):
        from facecast.mesh import Mesh

        v = self.vertex_map.vertices(c_avatar)
        return Mesh(vertices=v, faces=self.faces, uv=self.uv, texture=self.texture)


def studio_avatar(name: str = "cartoon") -> StudioAvatar:
    from enroll.avatar import VertexMap
    from facecast.studio.avatars import make_avatar

    head = make_avatar(name)
    n_aus = head.au_deltas.shape[0]
    W = np.vstack([np.zeros(n_aus), np.eye(n_aus)])
    V = np.stack([head.vertices(w) for w in W])
    return StudioAvatar(name, VertexMap.build(W, V), head.faces, head.uv, head.texture)


def bench_profile(player: str, n_aus: int, rng: np.random.Generator):
    from protocol.messages import Profile
    from protocol.quantize import Ranges

    ranges = Ranges.build([-0.8, -1.6, -0.8, -0.2, -0.2, 0.5], [0.8, 1.6, 0.8, 0.2, 0.2, 2.0],
                          -3 * np.ones(N_APPEARANCE), 3 * np.ones(N_APPEARANCE))
    A0 = rng.normal(0.0, 0.1, (n_aus, N_APPEARANCE))
    return Profile(player=player, avatar_ids=("cartoon",), atms=(A0,), ranges=ranges)


def _players_main(endpoint: str, session: str, k: int, n_aus: int, rate: float, seconds: float,
                  ready, go, seed: int, sent=None, options=None, ticks=None) -> None:
    """Child process: k players publishing for ``seconds`` at ``rate`` Hz; ``sent`` (a shared
    counter, optional) counts the frames put; ``options``: their ZenohBus options; ``ticks`` (a
    shared array of doubles, optional): per tick, how late it began against its schedule and how
    long its k puts took (s), two values a tick while there is room."""
    from protocol.codec import encode_frame, encode_profile
    from protocol.keys import frame_key, online_key, profile_key
    from protocol.messages import Frame
    from services.zenoh_bus import ZenohBus, zenoh_config

    rng = np.random.default_rng(seed)
    conf = zenoh_config(connect=[endpoint], mode="client", connect_timeout=10.0)
    buses = [ZenohBus.open(conf, **(options or {})) for _ in range(k)]
    opened = [b.__enter__() for b in buses]
    players = []
    for i, bus in enumerate(opened):
        name = f"p{i:02d}"
        profile = bench_profile(name, n_aus, np.random.default_rng([seed, i]))
        bus.serve(profile_key(session, name), encode_profile(profile))
        bus.declare_token(online_key(session, name))
        players.append((name, bus, profile.ranges))
    ready.set()
    go.wait(30)
    start = time.monotonic()
    n = 0
    c = np.zeros((k, N_APPEARANCE))
    while time.monotonic() - start < seconds:
        began = time.monotonic()
        c = 0.9 * c + 0.3 * rng.normal(size=c.shape)
        for j, (name, bus, ranges) in enumerate(players):
            frame = Frame(seq=n, capture_time=time.time(), pose=np.zeros(6) + [0, 0, 0, 0, 0, 1],
                          appearance=np.clip(c[j], -3, 3), fit_error=0.1)
            bus.put(frame_key(session, name), encode_frame(frame, ranges))
        if ticks is not None and 2 * n + 1 < len(ticks):
            ticks[2 * n], ticks[2 * n + 1] = began - (start + n / rate), time.monotonic() - began
        n += 1
        if sent is not None:
            sent.value = n * k
        delay = start + n / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    time.sleep(0.3)
    for b in buses:
        b.__exit__(None, None, None)


@dataclass
class World:
    """Router threads and a child process of players, as started by :func:`start_world`.
    ``endpoint``: where renderers connect (the last router of the chain); the players are on
    the first."""

    endpoint: str
    avatar: StudioAvatar
    router: RouterThread | object  # the first router: a thread, or a child process's handle
    child: object
    go: object
    sent: object
    routers: tuple = ()
    ticks: object = None


def _router_processes(routers: int) -> list:
    """``facecast router`` child processes on free loopback ports, each joined to the one before;
    each has ``endpoint`` and ``close``, as RouterThread has."""
    from facecast.net import free_port
    from facecast.testing.processes import start_router

    class _Process:
        def __init__(self, endpoint: str, connect: tuple):
            self.endpoint = endpoint
            self.child = start_router(endpoint, *connect)

        def close(self, timeout: float = 10.0) -> None:
            self.child.stop(timeout)

    chain: list[_Process] = []
    try:
        for _ in range(routers):
            connect = ("--connect", chain[-1].endpoint) if chain else ()
            chain.append(_Process(f"tcp/127.0.0.1:{free_port()}", connect))
    except BaseException:
        for r in reversed(chain):
            r.close()
        raise
    return chain


def start_world(k: int, rate: float, seconds: float, seed: int, routers: int = 1,
                router_processes: bool = False, options: dict | None = None) -> World:
    """Start ``routers`` routers on free loopback ports, each joined to the one before (threads
    of this process, or with ``router_processes`` child processes, so that this process's CPU
    is the renderer's alone), and k players on the first (waiting for ``world.go``);
    ``options``: the players' ZenohBus options."""
    from services.router import RouterThread

    if router_processes:
        chain = _router_processes(routers)
    else:
        chain = [RouterThread.on_loopback()]
        for _ in range(routers - 1):
            chain.append(RouterThread.on_loopback(connect=[chain[-1].endpoint]))
    avatar = studio_avatar()
    ctx = mp.get_context("spawn")
    ready, go, sent = ctx.Event(), ctx.Event(), ctx.Value("l", 0)
    ticks = ctx.Array("d", 2 * (int(seconds * rate) + 2), lock=False)
    for i in range(len(ticks)):
        ticks[i] = np.nan
    child = ctx.Process(target=_players_main, args=(chain[0].endpoint, "bench", k,
                                                    avatar.vertex_map.n_params, rate, seconds, ready,
                                                    go, seed, sent, options, ticks), daemon=True)
    child.start()
    world = World(chain[-1].endpoint, avatar, chain[0], child, go, sent, tuple(chain), ticks)
    if not ready.wait(60):
        stop_world(world)
        raise UsageError("the benchmark's players did not start")
    return world


def stop_world(world: World) -> None:
    world.child.join(30)
    if world.child.is_alive():
        world.child.kill()
    for router in reversed(world.routers or (world.router,)):
        router.close(10)


def renderer_service(world: World, size: tuple[int, int], playout=None, keep_newest=None, trace=None):
    """A context manager yielding a RendererService on its own session in ``world``, drawing
    into tiles of ``size``; ``playout``: its PlayoutConfig (default: no delay); keep_newest: as
    RendererConfig's; trace: a LoopTrace to record the loop in (services.renderer.trace)."""
    import contextlib

    from services.renderer.grid import GridDrawer
    from services.renderer.playout import PlayoutConfig
    from services.renderer.service import RendererConfig, RendererService
    from services.zenoh_bus import ZenohBus, zenoh_config

    if playout is None:
        playout = PlayoutConfig(delay=0.0, max_extrapolation=0.1)

    @contextlib.contextmanager
    def cm():
        conf = zenoh_config(connect=[world.endpoint], mode="client", connect_timeout=10.0)
        with ZenohBus.open(conf) as bus:
            drawer = GridDrawer(*size)
            drawer.warm(world.avatar)
            service = RendererService(bus, RendererConfig(session="bench", playout=playout,
                                                          keep_newest=keep_newest),
                                      {"cartoon": world.avatar}, drawer, trace=trace)
            try:
                yield service
            finally:
                service.close()

    return cm()


def frame_bytes(n_aus: int) -> int:
    from protocol.codec import encode_frame
    from protocol.messages import Frame

    profile = bench_profile("p00", n_aus, np.random.default_rng(0))
    return len(encode_frame(Frame(seq=123456, capture_time=time.time(), pose=np.zeros(6),
                                  appearance=np.zeros(N_APPEARANCE), fit_error=0.5), profile.ranges))


def process_cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` so far (its threads included), from the
    kernel's process table; None where there is none (not Linux, or the process is gone)."""
    import os

    try:
        with open(f"/proc/{int(pid)}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _world_pids(world: World) -> dict[str, list[int]]:
    """The players' process and the router processes (routers run as threads have none)."""
    routers = [r.child.proc.pid for r in (world.routers or ()) if hasattr(r, "child")]
    return {"players": [world.child.pid], "routers": routers}


def _cpu_of(pids: dict[str, list[int]]) -> dict[str, float | None]:
    out = {}
    for name, group in pids.items():
        got = [process_cpu_seconds(pid) for pid in group]
        out[name] = None if not group or any(g is None for g in got) else sum(got)
    return out


def _percentile(values, q):
    return float(np.percentile(values, q)) if len(values) else None


def _ticks_figures(ticks) -> dict:
    """The publishers' own timing: how late their ticks began against the schedule and how long
    a tick's puts took (ms), from the shared array ``_players_main`` fills."""
    a = np.frombuffer(ticks, dtype=np.float64).reshape(-1, 2) if ticks is not None else np.zeros((0, 2))
    a = a[~np.isnan(a[:, 0])] * 1000.0
    if not len(a):
        return {}
    return {"publisher_tick_late_ms_p50": _percentile(a[:, 0], 50),
            "publisher_tick_late_ms_p99": _percentile(a[:, 0], 99),
            "publisher_tick_late_ms_max": float(a[:, 0].max()),
            "publisher_burst_ms_p50": _percentile(a[:, 1], 50),
            "publisher_burst_ms_p99": _percentile(a[:, 1], 99)}


def _split_figures(timeline) -> dict:
    """Each first drawing's latency in three parts (ms): transit (capture -> the renderer's
    network callback took it), queued (-> its drawing pass began) and drawing (its pass)."""
    if not timeline:
        return {}
    f = np.asarray(timeline, dtype=np.float64) * 1000.0
    out = {}
    for name, part in (("transit", f[:, 1] - f[:, 0]), ("queued", f[:, 2] - f[:, 1]),
                       ("drawing", f[:, 3] - f[:, 2])):
        out[f"{name}_ms_p50"], out[f"{name}_ms_p99"] = _percentile(part, 50), _percentile(part, 99)
    return out


def _run_players(k: int, seconds: float, rate: float, size: tuple[int, int], seed: int,
                 routers: int = 1, options: dict | None = None, trace: bool = False) -> dict:
    import os
    import threading

    from services.renderer.main import RunOptions, run_renderer
    from services.renderer.playout import PlayoutConfig
    from services.renderer.trace import LoopTrace

    world = start_world(k, rate, seconds, seed, routers, router_processes=True, options=options)
    passes: list[int] = []
    latencies: dict[str, list[float]] = {}
    first_seen: set[tuple[str, int]] = set()
    timeline: list[tuple[float, float, float, float]] = []  # (capture, arrived, started, drawn)
    captured: list[tuple[float, float]] = []  # (capture time, latency) of each frame drawn
    loop_trace = LoopTrace() if trace else None

    def on_pass(drawn) -> None:
        passes.append(len(drawn))
        for d in drawn:
            if (d.player, d.seq) not in first_seen:
                first_seen.add((d.player, d.seq))
                latencies.setdefault(d.player, []).append(d.drawn_at - d.capture_time)
                captured.append((d.capture_time, d.drawn_at - d.capture_time))
                if d.arrived_at is not None:
                    timeline.append((d.capture_time, d.arrived_at, d.started_at, d.drawn_at))

    try:
        with renderer_service(world, size, PlayoutConfig(delay=0.02, adaptive=True), 3,
                              loop_trace) as service:
            deadline = time.monotonic() + 60
            while sum(p.profile is not None for p in service.players.values()) < k:
                if time.monotonic() > deadline:
                    raise UsageError(f"the renderer got {len(service.players)} of {k} profiles")
                service.step()
                time.sleep(0.01)
            pids = _world_pids(world)
            world.go.set()
            others0 = _cpu_of(pids)
            cpu0, wall0 = time.process_time(), time.monotonic()
            if loop_trace is not None:
                loop_trace.watch_gc()
            # the players stay 0.3 s after their last frame: their figures are taken before they go
            try:
                stats = run_renderer(service, RunOptions(duration=seconds + 0.2), threading.Event(),
                                     on_pass=on_pass)
            finally:
                if loop_trace is not None:
                    loop_trace.unwatch_gc()
            cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
            others1 = _cpu_of(pids)
    finally:
        stop_world(world)
    sent_per_player = int(world.sent.value) // k
    per_player = {}
    for name in sorted(latencies):
        entry = stats["players"].get(name, {})
        lat = np.array(latencies[name]) * 1000.0
        per_player[name] = {
            "fps": len(lat) / seconds, "delivered": len(lat) / max(sent_per_player, 1),
            "latency_ms_p50": _percentile(lat, 50), "latency_ms_p99": _percentile(lat, 99),
            "delay_ms": entry.get("delay_ms"), "jitter_ms": entry.get("jitter_ms"),
            "late_share": entry.get("late_share")}
    every = np.concatenate([np.array(v) for v in latencies.values()]) * 1000.0 if latencies else np.array([])
    # the first second (players' first frames, the playout learning each player) apart from the rest
    flat = np.array(captured).reshape(-1, 2)
    later = flat[flat[:, 0] >= flat[:, 0].min() + 1.0, 1] * 1000.0 if len(flat) else np.array([])
    first = flat[flat[:, 0] < flat[:, 0].min() + 1.0, 1] * 1000.0 if len(flat) else np.array([])
    fps = [v["fps"] for v in per_player.values()]
    delivered = [v["delivered"] for v in per_player.values()]
    delays = [v["delay_ms"] for v in per_player.values() if v["delay_ms"] is not None]
    p99s = [v["latency_ms_p99"] for v in per_player.values() if v["latency_ms_p99"] is not None]
    return {"players": k, "routers": routers,
            "bytes_per_frame": frame_bytes(world.avatar.vertex_map.n_params),
            "latency_ms_p50": _percentile(every, 50), "latency_ms_p99": _percentile(every, 99),
            "latency_ms_p99_first_second": _percentile(first, 99),
            "latency_ms_p99_after_first_second": _percentile(later, 99),
            "latency_ms_max": float(every.max()) if len(every) else None,
            "fps_per_player_median": float(np.median(fps)) if fps else 0.0,
            "fps_per_player_min": float(np.min(fps)) if fps else 0.0,
            "fps_total": float(sum(fps)), "players_drawn": len(latencies),
            "delivered_median": float(np.median(delivered)) if delivered else 0.0,
            "delivered_min": float(np.min(delivered)) if delivered else 0.0,
            "delivered_total": len(every) / max(sent_per_player * k, 1),
            "delay_ms_median": float(np.median(delays)) if delays else None,
            "delay_ms_max": float(np.max(delays)) if delays else None,
            "frames_sent": int(world.sent.value), "frames_received": stats["counts"]["frames"],
            "frames_superseded": stats["counts"]["superseded"],
            # the renderer process's CPU (its GL threads included) per frame drawn, and the
            # share of the machine it got: on a busy machine the first is what it needs, the
            # second what it had
            "renderer_cpu_ms_per_frame": 1000.0 * cpu / max(len(every), 1),
            "renderer_cpu_cores": cpu / wall, "passes": len(passes),
            # tiles drawn again without a new frame (moving between frames, extrapolating, fading)
            "redraws": int(sum(passes)) - len(every),
            # the publishing players' and the routers' CPU over the same time, per frame sent:
            # with the renderer's, what 64 players at 25 Hz ask of one machine
            **{f"{name}_cpu_ms_per_frame_sent": (None if others0[name] is None or others1[name] is None
                                                 else 1000.0 * (others1[name] - others0[name])
                                                 / max(int(world.sent.value), 1))
               for name in pids},
            "tiles_per_pass_median": float(np.median(passes)) if passes else 0.0,
            "machine_load_1min": float(os.getloadavg()[0]),
            "inbox_dropped": stats["inbox"]["dropped"], "rejected": stats["rejected"],
            # each player's own p99, the worst of them: a tail all players share is the renderer's
            "player_p99_ms_min": min(p99s) if p99s else None,
            "player_p99_ms_max": max(p99s) if p99s else None,
            **_ticks_figures(world.ticks),
            **_split_figures(timeline),
            **({"trace": loop_trace.summary(timeline)} if loop_trace is not None else {}),
            "per_player": per_player}


def run_stream(counts: list[int], seconds: float, rate: float, size: tuple[int, int], seed: int,
               routers: tuple[int, ...] = (1,), options: dict | None = None, trace: bool = False) -> dict:
    """One run per router count and player count, each line printed as it is done; -> the
    figures: "by_players" for the first router count, "by_routers" for all of them.
    ``options``: the players' ZenohBus options (express, ...); ``trace``: record the renderer's
    loop and say where the late frames' time went (the "trace" figures, LoopTrace.summary)."""
    results = {"tile_size": list(size), "rate_hz": rate, "seconds": seconds,
               "options": dict(options or {}), "by_routers": {}}
    for r in routers:
        by_players = {}
        for k in counts:
            by_players[str(k)] = figures = _run_players(k, seconds, rate, size, seed, r, options, trace)
            brief = {key: v for key, v in figures.items() if key != "per_player"}
            print(f"{r} router(s), {k} player(s): {json.dumps(brief)}", flush=True)
        results["by_routers"][str(r)] = {"by_players": by_players}
    results["by_players"] = results["by_routers"][str(routers[0])]["by_players"]
    return results


def stream(parser):
    parser.add_argument("--json", type=Path, default=None, help="write the figures here too")
    parser.add_argument("--players", default="1,16,64", help="player counts, comma separated")
    parser.add_argument("--routers", default="1", help="router counts (a chain), comma separated")
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds per player count")
    parser.add_argument("--rate", type=float, default=25.0, help="frames per second per player")
    parser.add_argument("--tile", "--size", dest="tile", default="160x120",
                        help="each player's tile size WxH")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--express", action="store_true",
                        help="players publish with zenoh's express flag, as the services did before")
    parser.add_argument("--trace", action="store_true",
                        help="record the renderer's loop (steps, waits, GC pauses) and report where "
                             "the late frames' time went")

    def run(args) -> int:
        try:
            counts = [int(x) for x in args.players.split(",")]
            routers = tuple(int(x) for x in args.routers.split(","))
        except ValueError:
            raise UsageError(f"--players and --routers take counts like 1,16,64, got "
                             f"{args.players!r} and {args.routers!r}") from None
        size = parse_size(args.tile)
        if any(c < 1 or c > 256 for c in counts) or args.seconds <= 0 or args.rate <= 0:
            raise UsageError("player counts must be 1..256, --seconds and --rate positive")
        if any(r < 1 or r > 4 for r in routers):
            raise UsageError("router counts must be 1..4")
        emit(run_stream(counts, args.seconds, args.rate, size, args.seed, routers,
                        {"express": True} if args.express else None, args.trace), args.json)
        return 0

    return run
