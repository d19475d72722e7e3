"""``facecast bench render``: off-screen rendering speed with read-back (JSON, no assertions)."""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np

from bench import emit


def _fps(draw, n_frames: int, n_runs: int) -> tuple[float, list[float]]:
    draw(0)  # warm-up: shader compile, texture upload, framebuffer creation
    rates = []
    for _ in range(n_runs):
        t0 = time.perf_counter()
        for k in range(n_frames):
            draw(k)
        rates.append(n_frames / (time.perf_counter() - t0))
    return statistics.median(rates), rates


def run_render(n_frames: int = 60, n_runs: int = 5, seed: int = 0) -> dict:
    """Median frames per second over ``n_runs`` runs of ``n_frames`` renders, RGB + depth read back."""
    from facecast.geometry import Camera, euler_to_matrix
    from facecast.gl.context import renderer_name
    from facecast.gl.render import Light, render
    from facecast.studio import avatars, expressions, head
    from facecast.studio.rig import paper_rig
    from facecast.studio.scene import render_view, sample_scene

    rng = np.random.default_rng(seed)
    n_aus = len(expressions.ACTION_UNITS)
    weights = np.asarray(expressions.expression_trajectory(n_frames, rng), dtype=np.float64)

    avatar = avatars.make_avatar(avatars.AVATAR_NAMES[0])
    avatar_mesh = avatar.mesh(np.zeros(n_aus))
    cam800 = Camera.look_at((0.0, 0.0, 0.7), (0.0, 0.0, 0.0), 1100.0, 800, 600)
    light = Light()
    # Each frame moves the mesh (as the renderer does); the geometry upload is part of the cost.
    poses = [euler_to_matrix(0.0, np.radians(20.0 * np.sin(k / 7.0)), 0.0) for k in range(n_frames)]
    avatar_fps, avatar_runs = _fps(lambda k: render(avatar_mesh.transformed(poses[k], np.zeros(3)), cam800,
                                                    light, (40, 40, 48)), n_frames, n_runs)

    human = head.make_head(head.sample_identity(rng))
    human_meshes = [human.mesh(weights[k]) for k in range(n_frames)]
    cam320 = paper_rig().camera("centre")
    scene = sample_scene(rng, "cluttered")
    view_rng = np.random.default_rng(seed + 1)
    studio_fps, studio_runs = _fps(
        lambda k: render_view(human, weights[k], poses[k], np.zeros(3), cam320, scene, view_rng,
                              mesh=human_meshes[k]), n_frames, n_runs)
    return {
        "avatar_800x600_fps": round(avatar_fps, 1),
        "studio_320x240_fps": round(studio_fps, 1),
        "renderer": renderer_name(),
        "avatar_vertices": int(len(avatar_mesh.vertices)),
        "head_vertices": int(len(human_meshes[0].vertices)),
        "avatar_800x600_ms": round(1000.0 / avatar_fps, 3),
        "studio_320x240_ms": round(1000.0 / studio_fps, 3),
        "avatar_runs_fps": [round(r, 1) for r in avatar_runs],
        "studio_runs_fps": [round(r, 1) for r in studio_runs],
        "n_frames": n_frames, "n_runs": n_runs,
        "note": "studio = render_view (GL draw, RGB+depth read-back, backdrop, sensor noise, landmark "
                "visibility) with prebuilt meshes; avatar = rigid pose + GL draw + read-back",
    }


def head_pixel_error(got: np.ndarray, want: np.ndarray, background) -> float:
    """Mean absolute difference (levels of 255, averaged over the channels) over the pixels
    where either picture shows the head (differs from the background)."""
    a, b = got.astype(np.int16), want.astype(np.int16)
    bg = np.asarray(background, dtype=np.int16)
    head = (a != bg).any(axis=2) | (b != bg).any(axis=2)
    return float(np.abs(a - b).mean(axis=2)[head].mean()) if head.any() else 0.0


def run_grid(avatar_names: list[str], n_players: int = 64, tile: tuple[int, int] = (160, 120),
             n_passes: int = 20, seed: int = 0, methods: tuple[str, ...] = ("quadric", "cluster")) -> dict:
    """Per avatar and level-of-detail method: the renderer's grid drawer drawing ``n_players``
    tiles per pass, as CPU ms per player frame (the whole process: the software rasteriser's
    threads count), the methods' passes interleaved so that they see the same load; and the
    picture's head-pixel error against a full-detail single render (every triangle, per-pixel
    lighting, trilinear textures), mean and worst over the players."""
    from bench.stream import studio_avatar
    from services.renderer.draw import AvatarDrawer
    from services.renderer.grid import GridDrawer

    w, h = tile
    out = {}
    for name in avatar_names:
        avatar = studio_avatar(name)
        n = avatar.vertex_map.n_params
        rng = np.random.default_rng(seed)

        def items(rng=rng, avatar=avatar, n=n):
            return [(f"p{i:02d}", avatar, np.clip(rng.normal(0.3, 0.3, n), 0.0, 1.0),
                     np.array([rng.normal(0, 0.15), rng.normal(0, 0.4), rng.normal(0, 0.1), 0, 0, 1.0]))
                    for i in range(n_players)]

        passes = [items() for _ in range(n_passes)]
        drawers = {m: GridDrawer(w, h, lod_method=m) for m in methods}
        drawers["full"] = GridDrawer(w, h, lod_pixels=0)
        for d in drawers.values():
            d.warm(avatar)
            d.draw_players(passes[0])
        cpu: dict[str, list[float]] = {m: [] for m in drawers}
        for k, batch in enumerate(passes):
            order = list(drawers) if k % 2 == 0 else list(reversed(drawers))
            for m in order:
                t0 = time.process_time()
                drawers[m].draw_players(batch)
                cpu[m].append(1000.0 * (time.process_time() - t0) / n_players)
        single = AvatarDrawer(w, h)
        sample = passes[-1][:16]
        want = {p: single.draw(a, c, pose) for p, a, c, pose in sample}
        entry = {}
        for m, d in drawers.items():
            got = d.draw_players(sample)
            errors = [head_pixel_error(got[p], want[p], single.background) for p in want]
            linear = d._linear_of(avatar)
            entry[m] = {"faces": int(len(linear.template.faces)) if linear is not None else None,
                        "cpu_ms_per_player_frame": round(statistics.median(cpu[m]), 4),
                        "head_pixel_error_mean": round(float(np.mean(errors)), 2),
                        "head_pixel_error_worst": round(float(np.max(errors)), 2)}
        base = entry[methods[-1]]["cpu_ms_per_player_frame"]
        for m in entry:
            entry[m]["cpu_ratio_to_" + methods[-1]] = round(entry[m]["cpu_ms_per_player_frame"] / base, 3)
        out[name] = entry
    return {"tile": f"{w}x{h}", "players_per_pass": n_players, "passes": n_passes, "by_avatar": out,
            "load_1min": round(os.getloadavg()[0], 2),
            "note": "CPU = process time per pass / players (GL threads included), median over passes; "
                    "head-pixel error: levels of 255 against a full-detail single render"}


def run_service(n_players: int = 64, tile: tuple[int, int] = (160, 120), n_ticks: int = 60,
                groups: tuple[int, ...] = (1, 4, 16), rate: float = 25.0, seed: int = 0,
                avatar_name: str = "cartoon") -> dict:
    """The renderer service itself (playout, retargeting, the grid drawer) under a fixed load, on
    a simulated clock so that runs compare: ``n_players`` players' frames at ``rate`` Hz for
    ``n_ticks`` frames each, each tick's frames arriving in ``groups`` bunches (1: all together,
    as one publisher sends them; more: spread as independent players would), the loop stepping
    at arrivals and at ``next_wake`` as `facecast renderer`'s does. Per grouping: CPU ms per drawn
    player frame, the whole process (the software rasteriser's threads included) and the main
    thread, with the steps and passes it took. The first ticks (at least 6: until each player's
    frame interval is known) warm up and are not counted."""
    from bench.stream import N_APPEARANCE, bench_profile, studio_avatar
    from protocol.codec import encode_frame, encode_profile
    from protocol.keys import frame_key, online_key, profile_key
    from protocol.messages import Frame
    from services.bus import Message
    from services.memory_bus import InMemoryBus, InMemoryNetwork
    from services.renderer.grid import GridDrawer
    from services.renderer.playout import PlayoutConfig
    from services.renderer.service import RendererConfig, RendererService

    if n_players < 1 or n_ticks < 8 or min(groups, default=0) < 1 or rate <= 0:
        raise ValueError("run_service needs players >= 1, ticks >= 8, groups >= 1 and rate > 0")
    avatar = studio_avatar(avatar_name)
    warm = max(6, n_ticks // 6)  # until each player's frame interval is known (4 gaps)
    out = {}
    for g in groups:
        net = InMemoryNetwork()
        ranges = {}
        for i in range(n_players):
            name = f"p{i:02d}"
            bus = InMemoryBus(net)
            profile = bench_profile(name, avatar.vertex_map.n_params, np.random.default_rng([seed, i]))
            bus.serve(profile_key("bench", name), encode_profile(profile))
            bus.declare_token(online_key("bench", name))
            ranges[name] = profile.ranges
        now = [1000.0]
        drawer = GridDrawer(*tile)
        drawer.warm(avatar)
        config = RendererConfig(session="bench", playout=PlayoutConfig(delay=0.02, adaptive=True),
                                fetchers=0, keep_newest=3)
        service = RendererService(InMemoryBus(net), config, {"cartoon": avatar}, drawer,
                                  clock=lambda now=now: now[0])
        service.step()
        rng = np.random.default_rng(seed)
        c = np.zeros((n_players, N_APPEARANCE))
        events = []   # (delivery time, [(receiver time, key, payload)]) in order
        for n in range(n_ticks):
            c = 0.9 * c + 0.3 * rng.normal(size=c.shape)
            tick = []
            for j, name in enumerate(ranges):
                capture = now[0] + 0.1 + n / rate
                pose = np.array([0.05 * np.sin(n / 7 + j), 0.3 * np.sin(n / 11 + j), 0, 0, 0, 1.0])
                frame = Frame(seq=n, capture_time=capture, pose=pose, appearance=np.clip(c[j], -3, 3),
                              fit_error=0.1)
                tick.append((capture + 0.003 + 0.004 * rng.random(), frame_key("bench", name),
                             encode_frame(frame, ranges[name])))
            tick.sort()
            size = -(-len(tick) // g)
            events += [(part[-1][0], part, n >= warm) for part in (tick[k:k + size]
                                                                   for k in range(0, len(tick), size))]
        inbox = service._frames.inbox
        counted = {"steps": 0, "passes": 0, "drawn": 0}
        cpu = main = 0.0
        i = 0
        now[0] = events[0][0]
        while i < len(events):
            measured = events[i][2]
            while i < len(events) and events[i][0] <= now[0]:
                for received, key, payload in events[i][1]:
                    inbox.push(Message(key, payload, "put", received))
                i += 1
            c0, t0 = time.process_time(), time.thread_time()
            drawn = service.step()
            wake = service.next_wake()
            if measured:
                cpu += time.process_time() - c0
                main += time.thread_time() - t0
                counted["steps"] += 1
                counted["passes"] += bool(drawn)
                counted["drawn"] += len(drawn)
            following = events[i][0] if i < len(events) else now[0]
            now[0] = max(min(wake, following), now[0] + 1e-4)
        service.close()
        n = max(counted["drawn"], 1)
        out[str(g)] = {**counted, "cpu_ms_per_player_frame": round(1000.0 * cpu / n, 4),
                       "main_thread_ms_per_player_frame": round(1000.0 * main / n, 4)}
    return {"players": n_players, "tile": f"{tile[0]}x{tile[1]}", "ticks": n_ticks, "rate_hz": rate,
            "avatar": avatar_name, "by_arrival_groups": out, "load_1min": round(os.getloadavg()[0], 2),
            "note": "the renderer service on a simulated clock over an in-memory bus (no network): "
                    "CPU per drawn player frame, step + next_wake, warm-up ticks left out"}


def render(parser: argparse.ArgumentParser):
    parser.add_argument("--json", type=Path, default=None, help="also write the JSON here")
    parser.add_argument("--frames", type=int, default=60, help="renders per run (default 60)")
    parser.add_argument("--runs", type=int, default=5, help="runs; the median is reported (default 5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--grid", default=None, metavar="AVATARS",
                        help="also time the renderer's grid of tiles for these avatars, comma "
                             "separated (e.g. cartoon,ogre,alien): CPU per player frame and picture "
                             "error per level-of-detail method")
    parser.add_argument("--grid-only", action="store_true", help="only the grid and service figures")
    parser.add_argument("--players", type=int, default=64, help="tiles per grid pass (default 64)")
    parser.add_argument("--tile", default="160x120", help="grid tile size WxH (default 160x120)")
    parser.add_argument("--service", default=None, metavar="GROUPS",
                        help="also time the renderer service under a fixed load of --players "
                             "players at 25 Hz on a simulated clock, each tick's frames arriving "
                             "in this many bunches, comma separated (e.g. 1,4,16)")

    def run(args) -> int:
        from facecast.errors import UsageError
        if args.frames < 1 or args.runs < 1:
            raise UsageError("--frames and --runs must be at least 1")
        if args.grid_only and not (args.grid or args.service):
            raise UsageError("--grid-only needs --grid AVATARS or --service GROUPS")
        result = {} if args.grid_only else run_render(args.frames, args.runs, args.seed)
        if args.service:
            from facecast.cliargs import parse_size

            try:
                groups = tuple(int(x) for x in args.service.split(","))
            except ValueError:
                raise UsageError(f"--service takes counts like 1,4,16, got {args.service!r}") from None
            if args.players < 1 or min(groups) < 1:
                raise UsageError("--players and the --service counts must be at least 1")
            result["service"] = run_service(args.players, parse_size(args.tile, "--tile", "160x120"),
                                            groups=groups, seed=args.seed)
        if args.grid:
            from facecast.cliargs import parse_size

            if args.players < 1:
                raise UsageError("--players must be at least 1")
            names = [x.strip() for x in args.grid.split(",") if x.strip()]
            result["grid"] = run_grid(names, args.players, parse_size(args.tile, "--tile", "160x120"),
                                      seed=args.seed)
        emit(result, args.json)
        return 0

    return run
