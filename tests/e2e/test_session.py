"""Sessions over a real router on loopback: two players drawn by one renderer, a renderer that
joins late fetches the profiles, a player leaving despawns its avatar, bad players are survived."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from e2e_helpers import wait_for

from bench.stream import bench_profile, studio_avatar
from protocol.codec import encode_frame, encode_profile
from protocol.keys import frame_key, online_key, profile_key
from protocol.messages import Frame
from services.renderer.draw import AvatarDrawer
from services.renderer.playout import PlayoutConfig
from services.renderer.service import RendererConfig, RendererService
from services.transport import ZenohBus, zenoh_config

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def avatar():
    return studio_avatar("cartoon")


class Player:
    """A player process stand-in: its own session, token, profile queryable and a frame thread."""

    def __init__(self, endpoint, session, name, n_aus, profile=None, seed=0):
        self._cm = ZenohBus.open(zenoh_config(connect=[endpoint]))
        self.bus = self._cm.__enter__()
        self.profile = profile or bench_profile(name, n_aus, np.random.default_rng(seed))
        self.key = frame_key(session, name)
        self.bus.serve(profile_key(session, name), encode_profile(self.profile))
        self.bus.declare_token(online_key(session, name))
        self.rng = np.random.default_rng(seed)
        self.sent: list[np.ndarray] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        seq = 0
        while not self._stop.wait(0.04):
            c = np.clip(self.rng.normal(0, 1, self.profile.ranges.n_appearance), -3, 3)
            frame = Frame(seq=seq, capture_time=time.time(), pose=[0, 0.1, 0, 0, 0, 1],
                          appearance=c, fit_error=0.1)
            self.bus.put(self.key, encode_frame(frame, self.profile.ranges))
            self.sent.append(c)
            seq += 1

    def close(self):
        self._stop.set()
        self._thread.join()
        self._cm.__exit__(None, None, None)


def _renderer(endpoint, avatar, session="s"):
    cm = ZenohBus.open(zenoh_config(connect=[endpoint]))
    service = RendererService(cm.__enter__(), RendererConfig(session=session,
                              playout=PlayoutConfig(delay=0.05)), {"cartoon": avatar},
                              AvatarDrawer(160, 120))
    return cm, service


def _drawn_by_player(service, seconds):
    seen: dict[str, int] = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        for d in service.step():
            seen[d.player] = seen.get(d.player, 0) + 1
            assert d.rgb.shape == (120, 160, 3)
        time.sleep(0.02)
    return seen


def test_two_players_and_a_late_renderer(router_endpoint, avatar):
    n = avatar.vertex_map.n_params
    alice = Player(router_endpoint, "s", "alice", n, seed=1)
    bob = Player(router_endpoint, "s", "bob", n, seed=2)
    try:
        time.sleep(0.5)  # both stream before the renderer exists: it joins late
        cm, service = _renderer(router_endpoint, avatar)
        try:
            seen = _drawn_by_player(service, 3.0)
            assert seen.get("alice", 0) > 5 and seen.get("bob", 0) > 5, seen
            assert service.stats()["players"]["alice"]["avatar"] == "cartoon"
            bob.close()
            assert wait_for(lambda: (service.step(), "bob" not in service.players)[1], timeout=10)
            assert service.counts["left"] == 1
            seen = _drawn_by_player(service, 1.0)
            assert "bob" not in seen and seen.get("alice", 0) > 0
        finally:
            service.close()
            cm.__exit__(None, None, None)
    finally:
        alice.close()
        if not bob._stop.is_set():
            bob.close()


def test_frames_without_a_profile_are_counted_and_explained(router_endpoint, avatar):
    ranges = bench_profile("erin", avatar.vertex_map.n_params, np.random.default_rng(5)).ranges
    with ZenohBus.open(zenoh_config(connect=[router_endpoint])) as erin:  # serves no profile
        cm, service = _renderer(router_endpoint, avatar)
        try:
            for seq in range(20):
                frame = Frame(seq=seq, capture_time=time.time(), pose=[0, 0, 0, 0, 0, 1],
                              appearance=np.zeros(ranges.n_appearance), fit_error=0.1)
                erin.put(frame_key("s", "erin"), encode_frame(frame, ranges))
                service.step()
                time.sleep(0.05)
            assert wait_for(lambda: (service.step(), service.counts["no_profile"] > 0)[1], timeout=10)
            assert service.counts["drawn"] == 0
            assert "no profile answered" in service.stats()["players"]["erin"]["problem"]
        finally:
            service.close()
            cm.__exit__(None, None, None)


def test_mismatched_atm_and_garbage_are_survived(router_endpoint, avatar):
    n = avatar.vertex_map.n_params
    wrong = bench_profile("carol", n + 3, np.random.default_rng(3))  # ATM rows != avatar params
    carol = Player(router_endpoint, "s", "carol", n, profile=wrong, seed=3)
    dave = Player(router_endpoint, "s", "dave", n, seed=4)
    try:
        cm, service = _renderer(router_endpoint, avatar)
        try:
            dave.bus.put(frame_key("s", "dave"), b"\xc1garbage")
            seen = _drawn_by_player(service, 2.5)
            assert "carol" not in seen and seen.get("dave", 0) > 5
            problem = service.stats()["players"]["carol"]["problem"]
            assert "ATM" in problem and "takes" in problem
            assert sum(service.rejects.counts.values()) >= 1
        finally:
            service.close()
            cm.__exit__(None, None, None)
    finally:
        carol.close()
        dave.close()
