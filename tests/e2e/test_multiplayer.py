"""Many players in one renderer over a real router on loopback: every player drawn in the grid,
and a player joining (whose profile is slow to come) does not stall the others' frames."""

import threading
import time

import numpy as np
import pytest
from e2e_helpers import wait_for

from bench.impair import publish
from bench.stream import bench_profile, studio_avatar
from protocol.codec import encode_profile
from protocol.keys import frame_key, online_key, profile_key
from services.renderer.grid import GridDrawer
from services.renderer.main import RunOptions, run_renderer
from services.renderer.playout import PlayoutConfig
from services.renderer.service import RendererConfig, RendererService
from services.router import RouterThread
from services.zenoh_bus import ZenohBus, zenoh_config

pytestmark = pytest.mark.e2e

SESSION = "many"
PLAYOUT = PlayoutConfig(delay=0.02, adaptive=True)


def longest_gap(seqs):
    """The largest step between consecutive distinct seqs drawn (1 when none was skipped)."""
    distinct = sorted(set(seqs))
    return max((b - a for a, b in zip(distinct, distinct[1:], strict=False)), default=0)


@pytest.fixture
def router():
    with RouterThread.on_loopback() as r:
        yield r.endpoint


def test_sixteen_players_are_all_drawn_into_one_grid(router, player):
    avatar = studio_avatar()
    names = [f"p{i:02d}" for i in range(16)]
    for i, name in enumerate(names):
        player(router, SESSION, name, avatar.vertex_map.n_params, seed=i, rate=25.0)
    drawer = GridDrawer(64, 48)
    with ZenohBus.open(zenoh_config(connect=[router])) as bus:
        service = RendererService(bus, RendererConfig(session=SESSION, playout=PLAYOUT),
                                  {"cartoon": avatar}, drawer)
        seqs = {n: set() for n in names}
        passes = []
        try:
            def everyone_drawn():
                drawn = service.step()
                if drawn:
                    passes.append(len(drawn))
                for d in drawn:
                    seqs[d.player].add(d.seq)
                    assert d.rgb.shape == (48, 64, 3)
                return all(len(s) >= 10 for s in seqs.values())

            assert wait_for(everyone_drawn, 120, step=0.005), {n: len(s) for n, s in seqs.items()}
            stats = service.stats()
        finally:
            service.close()
    layout = drawer.layout()
    assert sorted(layout) == names and len(set(layout.values())) == 16  # a tile each
    assert drawer.page_size() == (4 * 64, 4 * 48)
    assert max(passes) > 1  # players drawn together in one pass
    page = drawer.page()
    for x, y in layout.values():  # every tile shows an avatar over the background
        tile = page[y:y + 48, x:x + 64].astype(int)
        assert (np.abs(tile - drawer.background).max(axis=2) > 30).mean() > 0.05
    assert stats["rejected"] == {}
    for name in names:
        entry = stats["players"][name]
        assert entry["frames_drawn"] >= 10 and entry["latency_ms_p50"] is not None
        assert PLAYOUT.delay_floor * 1000 <= entry["delay_ms"] <= PLAYOUT.delay_ceiling * 1000


def test_a_player_joining_does_not_stall_the_others(router, player):
    """The newcomer is online and streaming but its profile takes 2 s to answer. Fetching off the
    render thread, the others' drawn frames never skip many seqs (fetching inside the loop, they
    skipped 2 s x 25 Hz = 50)."""
    avatar = studio_avatar()
    n_aus = avatar.vertex_map.n_params
    names = ["alice", "bob", "carol", "dave"]
    for i, name in enumerate(names):
        player(router, SESSION, name, n_aus, seed=i, rate=25.0)
    config = RendererConfig(session=SESSION, playout=PLAYOUT, profile_timeout=3.0, profile_retry=0.1)
    drawn: list[tuple[str, int]] = []
    lock = threading.Lock()

    def on_pass(ds):
        with lock:
            drawn.extend((d.player, d.seq) for d in ds)

    def seqs_of(name, start=0):
        with lock:
            return [s for p, s in drawn[start:] if p == name]

    stop = threading.Event()
    failures: list[BaseException] = []
    marks: list[int] = []

    def scenario(newcomer):
        sender_stop = threading.Event()
        try:
            assert wait_for(lambda: all(len(set(seqs_of(n))) >= 10 for n in names), 60), drawn[-20:]
            with lock:
                marks.append(len(drawn))
            profile = bench_profile("erin", n_aus, np.random.default_rng(9))
            newcomer.declare_token(online_key(SESSION, "erin"))
            sender = threading.Thread(target=publish, args=(newcomer, frame_key(SESSION, "erin"),
                                                            profile.ranges, np.random.default_rng(9),
                                                            10**9, 25.0),
                                      kwargs={"stop": sender_stop}, daemon=True)
            sender.start()

            def slow_answer():
                time.sleep(2.0)
                return encode_profile(profile)

            newcomer.serve(profile_key(SESSION, "erin"), slow_answer)
            # the others keep streaming while erin's profile is on its way
            assert wait_for(lambda: len(set(seqs_of("erin"))) >= 10, 120)
            assert wait_for(lambda: all(len(set(seqs_of(n, marks[0]))) >= 100 for n in names), 120)
        except BaseException as exc:  # raised again by the test's thread
            failures.append(exc)
        finally:
            sender_stop.set()
            stop.set()

    with ZenohBus.open(zenoh_config(connect=[router])) as bus, \
            ZenohBus.open(zenoh_config(connect=[router])) as newcomer:
        service = RendererService(bus, config, {"cartoon": avatar}, GridDrawer(64, 48))
        thread = threading.Thread(target=scenario, args=(newcomer,), daemon=True)
        thread.start()
        try:
            # the render loop runs on this thread, the GL context's
            run_renderer(service, RunOptions(duration=300), stop, on_pass=on_pass)
        finally:
            stop.set()
            thread.join(30)
            service.close()
    if failures:
        raise failures[0]
    mark = marks[0]
    with lock:
        after = drawn[mark:]
    for name in names:
        gap = longest_gap([s for p, s in after if p == name])
        assert gap <= 25, (name, gap)
