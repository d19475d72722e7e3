"""The router killed (SIGKILL) and restarted on the same port mid-stream: the player's publisher
and the renderer, both zenoh clients, reconnect by themselves and the stream resumes. Clients
started before the router (a renderer before any player, a player before the router) end up
streaming. The resume times are printed (run with -s): router restarted -> first new frame drawn."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from e2e_helpers import free_port, start_router, stop_process, wait_for

from bench.impair import publish
from bench.stream import bench_profile, studio_avatar
from protocol.codec import encode_profile
from protocol.keys import frame_key, online_key, profile_key
from services.renderer.draw import AvatarDrawer
from services.renderer.service import RendererConfig, RendererService
from services.transport import ZenohBus, zenoh_config

pytestmark = pytest.mark.e2e

SESSION = "rc"
RATE = 25.0


def client_config(endpoint):
    # what `facecast analyzer` and `facecast renderer` open: a client that waits for its router
    return zenoh_config(connect=[endpoint], mode="client", connect_timeout=None)


class StreamingPlayer:
    """A player on its own session: token, profile queryable and Frames at RATE until closed.
    ``delay_s``: wait this long after the session opened before appearing."""

    def __init__(self, endpoint, name, n_aus, seed=0, delay_s=0.0):
        self.name = name
        self.profile = bench_profile(name, n_aus, np.random.default_rng(seed))
        self.opened = threading.Event()
        self.stop = threading.Event()
        self.error: list[BaseException] = []
        self._args = endpoint, seed, delay_s
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        endpoint, seed, delay_s = self._args
        try:
            with ZenohBus.open(client_config(endpoint)) as bus:
                self.opened.set()
                if self.stop.wait(delay_s):
                    return
                bus.serve(profile_key(SESSION, self.name), encode_profile(self.profile))
                bus.declare_token(online_key(SESSION, self.name))
                publish(bus, frame_key(SESSION, self.name), self.profile.ranges,
                        np.random.default_rng(seed), 10**9, RATE, stop=self.stop)
        except BaseException as exc:  # reported by the test
            self.error.append(exc)

    def close(self):
        self.stop.set()
        self._thread.join(20)
        assert not self._thread.is_alive() and not self.error, self.error


def kill(proc):
    proc.kill()  # SIGKILL: no goodbye to the clients
    proc.communicate(timeout=20)


def restart_cycles(endpoint, restarts, down_s=(0.3,)):
    """Stream through a router killed and restarted ``restarts`` times. Returns, per restart, the
    resume time (s, new router listening -> first frame captured after that drawn) and the outage
    (s, router killed -> that frame drawn). The router stays down ``down_s[i % len(down_s)]`` seconds
    before its restart begins (a restart itself takes about a second)."""
    avatar = studio_avatar("cartoon")
    router = start_router(endpoint)
    player = StreamingPlayer(endpoint, "alice", avatar.vertex_map.n_params, seed=1)
    resumes, outages = [], []
    try:
        with ZenohBus.open(client_config(endpoint)) as bus:
            service = RendererService(bus, RendererConfig(session=SESSION), {"cartoon": avatar},
                                      AvatarDrawer(96, 72))
            try:
                assert wait_for(lambda: service.step(), timeout=20), service.stats()
                for i in range(restarts):
                    killed = time.time()
                    kill(router)
                    down_until = time.monotonic() + down_s[i % len(down_s)]
                    while time.monotonic() < down_until:  # the renderer keeps going, router or not
                        service.step()
                        time.sleep(0.02)
                    router = start_router(endpoint)
                    back = time.time()

                    def new_frame_drawn(back=back):
                        fresh = [d for d in service.step() if d.capture_time > back]
                        return fresh[0].drawn_at - back if fresh else None

                    resumed = wait_for(new_frame_drawn, timeout=30)
                    assert resumed is not None, ("the stream did not resume", service.stats())
                    resumes.append(resumed)
                    outages.append(resumed + back - killed)
                stats = service.stats()
            finally:
                service.close()
    finally:
        player.close()
        stop_process(router)
    assert stats["rejected"] == {}
    # each kill took the player's token away, each restart brought it (and its profile) back
    assert stats["counts"]["left"] == restarts and stats["counts"]["joined"] == restarts + 1, stats
    assert stats["players"]["alice"]["avatar"] == "cartoon"
    return resumes, outages


def report(resumes, outages, down_s=(0.3,)):
    a, b = np.array(resumes), np.array(outages)
    down = np.array([down_s[i % len(down_s)] for i in range(len(a))])
    by_down = {str(d): {"resume_s_p50": float(np.median(a[down == d])),
                        "resume_s_max": float(a[down == d].max()),
                        "outage_s_p50": float(np.median(b[down == d]))} for d in sorted(set(down_s))}
    print("\nrouter restarts:", json.dumps({
        "restarts": len(a), "resume_s_p50": float(np.median(a)), "resume_s_max": float(a.max()),
        "resume_s_mean": float(a.mean()), "outage_s_p50": float(np.median(b)),
        "outage_s_max": float(b.max()), "by_down_s": by_down, "resume_s": [round(float(x), 3) for x in a]}))


def test_stream_resumes_after_router_kills():
    resumes, outages = restart_cycles(f"tcp/127.0.0.1:{free_port()}", 3)
    assert len(resumes) == 3 and min(resumes) > 0
    assert all(o > r for r, o in zip(resumes, outages, strict=True))
    report(resumes, outages)


@pytest.mark.long
def test_stream_resumes_after_twenty_router_kills():
    down_s = (0.3, 1.0, 2.0, 4.0)  # the clients' reconnection back-off meets routers down for longer
    resumes, outages = restart_cycles(f"tcp/127.0.0.1:{free_port()}", 20, down_s)
    assert len(resumes) == 20 and min(resumes) > 0
    assert all(o > r for r, o in zip(resumes, outages, strict=True))
    report(resumes, outages, down_s)


def test_renderer_before_any_player_and_player_before_the_router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    avatar = studio_avatar("cartoon")
    started: dict = {}

    def player_then_router():
        # the player appears only a second after its session opened: the renderer runs before it
        started["player"] = StreamingPlayer(endpoint, "bob", avatar.vertex_map.n_params, seed=2,
                                            delay_s=1.0)
        time.sleep(1.0)
        started["player_waited"] = not started["player"].opened.is_set()
        started["router"] = start_router(endpoint)

    # the renderer draws in this thread (the GL context belongs to it); it opens before anything else
    late = threading.Timer(0.5, player_then_router)
    late.start()
    try:
        with ZenohBus.open(client_config(endpoint)) as bus:
            # (the router thread may still be reading the router's first line)
            assert wait_for(lambda: "router" in started, timeout=30)
            assert started["player_waited"]  # both waited for the router
            service = RendererService(bus, RendererConfig(session=SESSION), {"cartoon": avatar},
                                      AvatarDrawer(96, 72))
            try:
                service.step()
                assert service.players == {}  # nobody yet
                drawn = []
                assert wait_for(lambda: drawn.extend(d for d in service.step() if d.player == "bob")
                                or len(drawn) >= 10, timeout=30), service.stats()
                assert service.stats()["players"]["bob"]["avatar"] == "cartoon"
            finally:
                service.close()
    finally:
        late.join(30)
        if "player" in started:
            started["player"].close()
        if "router" in started:
            stop_process(started["router"])
