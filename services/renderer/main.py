"""`facecast renderer`: the renderer service's command line and its run loop."""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from facecast.cliargs import add_connect_arguments, connect_endpoints, parse_host_port, parse_size
from facecast.errors import UsageError

from .service import Drawn, FrameLog, RendererConfig, RendererService

log = logging.getLogger("facecast.renderer")


class VideoOutputs:
    """One MP4 (and optionally a PNG sequence) per player under ``out``."""

    def __init__(self, out: Path, fps: float, png: bool = False):
        self.out = out
        self.fps = fps
        self.png = png
        self._writers: dict[str, cv2.VideoWriter] = {}
        self._counts: dict[str, int] = {}
        out.mkdir(parents=True, exist_ok=True)

    def write(self, d: Drawn) -> None:
        bgr = cv2.cvtColor(d.rgb, cv2.COLOR_RGB2BGR)
        w = self._writers.get(d.player)
        if w is None:
            path = self.out / f"{d.player}.mp4"
            w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps,
                                (bgr.shape[1], bgr.shape[0]))
            if not w.isOpened():
                raise UsageError(f"cannot write the video {path}: is the folder writable?")
            self._writers[d.player] = w
        w.write(bgr)
        n = self._counts.get(d.player, 0)
        self._counts[d.player] = n + 1
        if self.png:
            folder = self.out / d.player
            folder.mkdir(exist_ok=True)
            cv2.imwrite(str(folder / f"{n:06d}.png"), bgr)

    def close(self) -> None:
        for w in self._writers.values():
            w.release()
        self._writers.clear()


@dataclass(frozen=True)
class RunOptions:
    """fps: the rate of the video files and of redraws between frames; idle_exit: stop after
    this long with nobody drawn (once someone was); max_wait: longest sleep between passes (s);
    freeze_gc: while the loop runs, leave what exists when it starts (modules, avatars, GL
    objects: tens of thousands of objects) out of Python's garbage collections, so that a full
    collection looks only at what the loop made (a full collection of everything stops every
    thread of a renderer for about 15-25 ms of CPU, all players at once)."""

    fps: float = 25.0
    duration: float | None = None
    idle_exit: float | None = None
    max_wait: float = 0.05
    freeze_gc: bool = True


def run_renderer(service: RendererService, options: RunOptions, stop: threading.Event,
                 sinks=(), on_pass=None) -> dict:
    """Draw as frames come due until ``stop``, the duration, or the idle limit; returns stats.

    Between passes the loop sleeps until the next frame is due or new frames arrive, whichever
    is first (at most ``max_wait`` s, so ``stop`` is seen). ``on_pass`` (optional) is called
    with each non-empty pass's Drawn list after the sinks."""
    if options.freeze_gc:
        gc.freeze()  # at once: no collection first, which would hold up the first frames
    try:
        return _loop(service, options, stop, sinks, on_pass)
    finally:
        if options.freeze_gc:
            gc.unfreeze()


def _loop(service: RendererService, options: RunOptions, stop: threading.Event, sinks, on_pass) -> dict:
    start = time.monotonic()
    last_drawn = None
    while not stop.is_set():
        now = time.monotonic()
        if options.duration is not None and now - start >= options.duration:
            break
        drawn = service.step()
        for d in drawn:
            for sink in sinks:
                sink(d)
        if drawn:
            last_drawn = now
            if on_pass is not None:
                on_pass(drawn)
        elif (options.idle_exit is not None and last_drawn is not None
              and now - last_drawn > options.idle_exit):
            log.info("nobody to draw for %.1f s, stopping", options.idle_exit)
            break
        pause = min(service.next_wake() - service.clock(), options.max_wait)
        if pause > 0:
            trace = service.trace
            if trace is None:
                service.wait(pause)
            else:
                began = service.clock()
                woken = service.wait(pause)
                trace.wait(began, pause, service.clock() - began, woken)
    return service.stats()


def renderer(parser):
    add_connect_arguments(parser)
    parser.add_argument("--session", default="lobby", help="session to watch")
    parser.add_argument("--player", default=None, help="draw only this player (default: all)")
    parser.add_argument("--avatar", default=None, help="avatar to draw (default: the profile's first)")
    parser.add_argument("--avatars-dir", type=Path, default=None,
                        help="enrolled avatars (default: $FACECAST_AVATARS or the user data dir)")
    parser.add_argument("--out", type=Path, default=None, help="write <player>.mp4 files here")
    parser.add_argument("--png", action="store_true", help="also write a PNG sequence per player")
    parser.add_argument("--http", default=None, help="serve a live page on HOST:PORT")
    parser.add_argument("--fps", type=float, default=25.0,
                        help="video rate, and the rate of redraws between frames (players are "
                             "drawn as their frames come due)")
    parser.add_argument("--size", default="800x600", help="each player's tile size WxH")
    parser.add_argument("--layout", choices=("grid", "per-player"), default="grid",
                        help="the live page: one grid of every player's tile, labelled with its "
                             "fps, latency and playout delay (grid), or one image per player")
    parser.add_argument("--delay", default="auto",
                        help="playout delay in ms, or auto (adapted to each player's jitter)")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    parser.add_argument("--idle-exit", type=float, default=None,
                        help="stop when nobody was drawn for this many seconds")
    parser.add_argument("--frame-log", type=Path, default=None, help="JSON line per drawn image")
    parser.add_argument("--stats", type=Path, default=None, help="write final stats JSON here")

    def run(args) -> int:
        from enroll.avatar import avatar_dir, default_avatars_dir, load_avatar
        from services.connect import open_session_waiting
        from services.zenoh_bus import ZenohBus, zenoh_config

        from .grid import GridDrawer

        if args.fps <= 0:
            raise UsageError("--fps must be positive")
        playout = _playout_config(args.delay)
        width, height = parse_size(args.size)
        avatars_root = args.avatars_dir or default_avatars_dir()
        avatars = {}
        if avatars_root.is_dir():
            for d in sorted(avatars_root.iterdir()):
                if d.is_dir():
                    avatars[d.name] = load_avatar(avatar_dir(avatars_root, d.name))
        if not avatars:
            raise UsageError(f"no avatars installed in {avatars_root}; run "
                             "`facecast enroll avatar --avatar NAME` first")
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        config = RendererConfig(session=args.session, player=args.player, avatar=args.avatar,
                                playout=playout, redraw_interval=1.0 / args.fps, keep_newest=3)
        endpoints = connect_endpoints(args.connect)
        sinks = []
        closers = []
        if args.out is not None:
            videos = VideoOutputs(args.out, args.fps, png=args.png)
            sinks.append(videos.write)
            closers.append(videos.close)
        if args.frame_log is not None:
            flog = FrameLog(args.frame_log)
            sinks.append(flog.write)
            closers.append(flog.close)
        viewer = None
        drawer = GridDrawer(width, height)
        for model in avatars.values():
            drawer.warm(model)
        if args.http:
            from .http_view import Viewer

            host, port = parse_host_port(args.http)
            viewer = Viewer(host, port, title=f"facecast · {args.session}",
                            tile=(width, height)).start()
            closers.append(viewer.stop)
            print(f"live view on {viewer.url}", flush=True)
        try:
            session = open_session_waiting(
                lambda timeout: zenoh_config(connect=endpoints, mode="client", user=args.user,
                                             password=args.password, connect_timeout=timeout),
                stop, "renderer", endpoints)
            if session is None:
                print("renderer stopped before a router answered", flush=True)
                return 0
            with contextlib.closing(ZenohBus(session, owns_session=True)) as bus:
                service = RendererService(bus, config, avatars, drawer)
                on_pass = None
                if viewer is not None:
                    on_pass = _live_view_feed(viewer, service, drawer, args.layout)
                print(f"renderer watching session {args.session!r} with avatars "
                      f"{sorted(avatars)}", flush=True)
                stats = run_renderer(service, RunOptions(args.fps, args.duration, args.idle_exit),
                                     stop, sinks, on_pass)
                service.close()
        finally:
            for close in closers:
                close()
        log.info("renderer done: %s", stats["counts"])
        if args.stats is not None:
            args.stats.write_text(json.dumps(stats, indent=2, default=_jsonable))
        return 0

    return run


def _playout_config(delay: str):
    """--delay: "auto" for the adaptive delay, else milliseconds of a fixed one."""
    from .playout import PlayoutConfig

    if delay == "auto":
        return PlayoutConfig(delay=0.02, adaptive=True)
    try:
        ms = float(delay)
    except ValueError:
        raise UsageError(f"--delay takes milliseconds or auto, got {delay!r}") from None
    if not 0 <= ms <= 5000:
        raise UsageError("--delay must be 0..5000 ms")
    return PlayoutConfig(delay=ms / 1000.0)


def _live_view_feed(viewer, service: RendererService, drawer, layout: str, every: float = 0.5,
                    tile_rate: float = 12.0):
    """What each pass gives the live page: the tiles drawn (each at most ``tile_rate`` times a
    second: labelling and encoding every image would slow the drawing), each player's figures
    (refreshed every ``every`` s) and, in the grid layout, where each tile sits in the page."""
    last = [-float("inf")]
    shown: dict[str, float] = {}

    def feed(drawn: list[Drawn]) -> None:
        now = time.monotonic()
        if now - last[0] >= every:
            last[0] = now
            viewer.set_figures(service.stats()["players"])
        for d in drawn:
            if now - shown.get(d.player, -float("inf")) >= 1.0 / tile_rate:
                shown[d.player] = now
                viewer.update(d.player, d.rgb)
        if layout == "grid":
            viewer.set_layout(drawer.layout(), (drawer.width, drawer.height))

    return feed


def _jsonable(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(type(obj).__name__)
