"""The renderer service over the in-memory bus: players drawn only when
what they show changes, one pass for all, the newest frames kept when a step comes late."""

import time

import numpy as np
import pytest

from bench.stream import bench_profile, studio_avatar
from protocol.codec import encode_frame, encode_profile
from protocol.keys import frame_key, online_key, profile_key
from protocol.messages import Frame
from services.memory_bus import InMemoryBus, InMemoryNetwork
from services.renderer.playout import PlayoutConfig
from services.renderer.service import RendererConfig, RendererService


class CountingDrawer:
    """Records each pass: the players drawn together (draws nothing)."""

    def __init__(self):
        self.passes = []

    def draw_players(self, items):
        self.passes.append(sorted(name for name, *_ in items))
        return {name: np.zeros((2, 2, 3), np.uint8) for name, *_ in items}


def world(names, config):
    avatar = studio_avatar()
    net = InMemoryNetwork()
    senders = {}
    for i, name in enumerate(names):
        bus = InMemoryBus(net)
        profile = bench_profile(name, avatar.vertex_map.n_params, np.random.default_rng(i))
        bus.serve(profile_key("s", name), encode_profile(profile))
        bus.declare_token(online_key("s", name))
        senders[name] = (bus, profile.ranges)
    drawer = CountingDrawer()
    service = RendererService(InMemoryBus(net), config, {"cartoon": avatar}, drawer)
    return service, senders, drawer


def send(senders, name, seq):
    bus, ranges = senders[name]
    c = np.full(24, 0.1 * seq)
    bus.put(frame_key("s", name), encode_frame(Frame(seq=seq, capture_time=time.time() - 0.002,
                                                     pose=np.array([0, 0, 0, 0, 0, 1.0]),
                                                     appearance=c, fit_error=0.1), ranges))


def test_unchanged_players_are_not_redrawn_and_a_step_draws_all_in_one_pass():
    # no extrapolation, a fade and a redraw interval far longer than the test
    config = RendererConfig(session="s", playout=PlayoutConfig(delay=0.0, max_extrapolation=0.0,
                                                               fade=1000.0),
                            fetchers=0, redraw_interval=1000.0)
    service, senders, drawer = world(["alice", "bob"], config)
    service.step()  # presence: both join, profiles fetched
    for seq in range(3):
        for name in senders:
            send(senders, name, seq)
        drawn = service.step()
        assert sorted(d.player for d in drawn) == ["alice", "bob"]
    assert drawer.passes == [["alice", "bob"]] * 3
    send(senders, "alice", 3)  # only alice sends: only alice is drawn
    assert [(d.player, d.seq) for d in service.step()] == [("alice", 3)]
    for _ in range(5):  # nothing new: nothing drawn, however often the loop steps
        assert service.step() == []
    assert len(drawer.passes) == 4


def test_a_faded_player_rests():
    config = RendererConfig(session="s", playout=PlayoutConfig(delay=0.0, max_extrapolation=0.0,
                                                               fade=0.2),
                            fetchers=0, redraw_interval=0.01)
    service, senders, _ = world(["alice"], config)
    service.step()
    send(senders, "alice", 0)
    faded = []

    def neutral():
        faded.extend(d for d in service.step())
        return faded and not np.any(faded[-1].appearance)

    deadline = time.monotonic() + 30
    while not neutral():
        assert time.monotonic() < deadline, [d.state for d in faded]
        time.sleep(0.005)
    assert {d.state for d in faded[1:]} == {"stale"}
    for _ in range(5):  # faded to neutral: nothing changes any more
        assert service.step() == []
    assert service.next_wake() > time.time() + 0.5  # and nothing is due


def test_frames_that_come_before_the_profile_are_held_and_shown_once_it_comes():
    """A joining player's first frames often beat its profile: they are held (the newest few) and
    reach the playout buffer in the step its profile comes, not dropped."""
    from services.renderer.service import HELD_BEFORE_PROFILE

    config = RendererConfig(session="s", playout=PlayoutConfig(delay=0.0, max_extrapolation=0.0,
                                                               fade=1000.0),
                            fetchers=0, profile_retry=0.0, profile_timeout=0.01, redraw_interval=1000.0)
    avatar = studio_avatar()
    net = InMemoryNetwork()
    bus = InMemoryBus(net)
    profile = bench_profile("alice", avatar.vertex_map.n_params, np.random.default_rng(0))
    bus.declare_token(online_key("s", "alice"))
    service = RendererService(InMemoryBus(net), config, {"cartoon": avatar}, CountingDrawer())
    service.step()
    senders = {"alice": (bus, profile.ranges)}
    n = HELD_BEFORE_PROFILE + 3
    for seq in range(n):
        send(senders, "alice", seq)
    assert service.step() == []
    assert service.counts["no_profile"] == n and service.playout.counts()["accepted"] == 0
    bus.serve(profile_key("s", "alice"), encode_profile(profile))
    drawn = service.step()
    assert [d.seq for d in drawn] == [n - 1]  # the newest held frame, in the step the profile came
    # the newest few were kept; the three before them stay counted as dropped for want of a profile
    assert service.playout.counts()["accepted"] == HELD_BEFORE_PROFILE
    assert service.counts["no_profile"] == 3
    send(senders, "alice", n)
    assert [d.seq for d in service.step()] == [n]


def test_a_late_step_decodes_only_each_players_newest_frames():
    config = RendererConfig(session="s", playout=PlayoutConfig(delay=0.0), fetchers=0, keep_newest=2)
    service, senders, _ = world(["alice"], config)
    service.step()
    for seq in range(10):
        send(senders, "alice", seq)
    drawn = service.step()
    assert [d.seq for d in drawn] == [9]
    assert service.counts["superseded"] == 8 and service.playout.counts()["accepted"] == 2
    assert service.counts["frames"] == 2


def test_profiles_are_fetched_off_the_render_thread():
    config = RendererConfig(session="s", playout=PlayoutConfig(delay=0.0), fetchers=2)
    service, senders, _ = world(["alice", "bob"], config)
    try:
        deadline = time.monotonic() + 30
        while any(p.profile is None for p in service.players.values()) or len(service.players) < 2:
            assert time.monotonic() < deadline, service.stats()
            service.step()
            time.sleep(0.005)
        send(senders, "alice", 0)
        assert [d.player for d in service.step()] == ["alice"]
    finally:
        service.close()


def test_a_bad_frame_in_a_step_is_counted_and_the_others_are_drawn():
    config = RendererConfig(session="s", playout=PlayoutConfig(delay=0.0), fetchers=0)
    service, senders, drawer = world(["alice", "bob", "carol"], config)
    service.step()
    send(senders, "alice", 0)
    senders["bob"][0].put(frame_key("s", "bob"), b"\x97\x01not a frame")
    send(senders, "carol", 0)
    drawn = service.step()
    assert sorted(d.player for d in drawn) == ["alice", "carol"]
    assert service.rejects.total == 1 and drawer.passes == [["alice", "carol"]]
    # what was decoded together is what each player sent
    assert all(np.allclose(d.appearance, 0.0, atol=0.02) for d in drawn)


def test_a_redraw_never_comes_just_before_an_expected_frame():
    from services.renderer.service import redraw_at

    # frames every 100 ms, redraws every 40: between frames, then not within 20 ms of the next
    assert redraw_at(0.0, 0.04, 0.0, 0.1) == pytest.approx(0.04)
    assert redraw_at(0.04, 0.04, 0.0, 0.1) == pytest.approx(0.12)  # 0.08: 20 ms before the frame
    # frames at the redraw rate: a redraw only once the frame is half an interval late
    assert redraw_at(1.0, 0.04, 1.0, 0.04) == pytest.approx(1.06)
    assert redraw_at(1.0, 0.04, 0.9, 0.04) == pytest.approx(1.04)  # long overdue: the interval
    # nothing known about the player's frames yet: the plain interval
    assert redraw_at(1.0, 0.04, None, None) == pytest.approx(1.04)
    assert redraw_at(1.0, 0.04, 1.0, None) == pytest.approx(1.04)


def alice_service(now, avatar, **config):
    """A renderer service on the clock ``now`` (a one-item list) with one player, alice, joined
    and her profile fetched: RendererConfig(session "s", a 10 ms playout delay, ``config``)."""
    config = RendererConfig(session="s", playout=PlayoutConfig(delay=0.01, max_extrapolation=0.5),
                            fetchers=0, **config)
    net = InMemoryNetwork()
    bus = InMemoryBus(net)
    profile = bench_profile("alice", avatar.vertex_map.n_params, np.random.default_rng(0))
    bus.serve(profile_key("s", "alice"), encode_profile(profile))
    bus.declare_token(online_key("s", "alice"))
    service = RendererService(InMemoryBus(net), config, {"cartoon": avatar}, CountingDrawer(),
                              clock=lambda: now[0])
    service.step()
    return service


def push_alice(service, seq, capture_time, at):
    """Alice's frame ``seq`` (pose and C_G linear in seq) arriving at ``at`` on the service's clock."""
    service.playout.push("alice", Frame(seq=seq, capture_time=capture_time,
                                        pose=np.array([0, 0.01 * seq, 0, 0, 0, 1.0]),
                                        appearance=np.full(24, 0.1 * seq), fit_error=0.1), at)
    service.players["alice"].arrived(at)


def test_between_frames_a_player_is_redrawn_on_time_but_not_just_before_its_frame():
    """Frames every 100 ms, a redraw interval of 40 ms, a 10 ms playout delay, on the service's
    clock: each frame is drawn in the step after it arrives; between two frames the player is
    redrawn once (40 ms after the frame), not at 80 ms, just before the next one comes."""
    now = [0.0]
    service = alice_service(now, studio_avatar(), redraw_interval=0.04)
    drawn = []
    for tick in range(1, 120):  # 1 ms steps of the loop for 1.2 s, a frame every 100 ms
        now[0] = tick / 100.0 if tick % 10 == 0 else now[0] + 0.01
        t = round(now[0], 6)
        if tick % 10 == 0:
            push_alice(service, tick // 10, t - 0.005, t)
        drawn += [(t, d.seq) for d in service.step()]
    seqs = [s for _, s in drawn]
    for seq in range(1, 12):
        assert (round(seq / 10.0, 6), seq) in drawn  # drawn at its arrival
    # after the first frames (before the interval is known) one redraw 40 ms into each gap
    later = [t for t, s in drawn if s >= 6]
    gaps = np.round(np.diff(later), 6)
    assert set(gaps) <= {0.04, 0.06}, drawn
    assert len(seqs) <= 2 * 11 + 4


def test_after_a_lost_frame_no_redraw_comes_just_before_the_next_one():
    from services.renderer.service import redraw_at

    # frames every 100 ms from 0.0, redraws every 40 ms; the frame due at 0.1 was lost
    assert redraw_at(0.08, 0.04, 0.0, 0.1) == pytest.approx(0.12)   # held off around 0.1
    assert redraw_at(0.12, 0.04, 0.0, 0.1) == pytest.approx(0.16)   # between the two
    assert redraw_at(0.16, 0.04, 0.0, 0.1) == pytest.approx(0.22)   # not at 0.20, just before 0.2
    assert redraw_at(0.16, 0.04, 0.0, 0.1, skip_lost=False) == pytest.approx(0.20)  # the old rule
    # two lost: around 0.3 as well; past half an interval after an expected frame: on time
    assert redraw_at(0.26, 0.04, 0.0, 0.1) == pytest.approx(0.32)
    assert redraw_at(0.33, 0.04, 0.0, 0.1) == pytest.approx(0.37)


def test_a_lost_frame_costs_no_redraw_in_front_of_the_next_frame_in_the_loop():
    """A player's frames every 100 ms with seq 6 lost, redraws every 35 ms, 1 ms steps of the
    loop on the service's clock: between frames 5 and 7 the player is redrawn, but not within
    half an interval before frame 7 comes (the old rule redrew 11 ms before it)."""
    avatar = studio_avatar()
    drawn = {}
    for after_loss in (True, False):
        now = [0.0]
        service = alice_service(now, avatar, redraw_interval=0.035, expect_after_loss=after_loss)
        times = []
        for tick in range(1, 760):
            now[0] = tick / 1000.0
            if tick % 100 == 0 and tick != 600:
                seq = tick // 100
                service.playout.push("alice", Frame(seq=seq, capture_time=now[0] - 0.005,
                                                    pose=np.array([0, 0.01 * seq, 0, 0, 0, 1.0]),
                                                    appearance=np.full(24, 0.1 * seq), fit_error=0.1), now[0])
                service.players["alice"].arrived(now[0])
            times += [tick for _ in service.step()]
        drawn[after_loss] = times
    assert [t for t in drawn[True] if 500 < t < 700] and not [t for t in drawn[True] if 682 < t < 700]
    assert [t for t in drawn[False] if 682 < t < 700] == [689]
    assert 700 in drawn[True] and 700 in drawn[False]  # frame 7 itself is drawn when it comes


def test_unchanged_players_cost_no_interpolation(monkeypatch):
    """A step works out the pose and C_G only of the players it draws: with one of two players
    sending, each step interpolates once, not for both."""
    from services.renderer import playout as playout_module

    calls = []
    real = playout_module.interpolate
    monkeypatch.setattr(playout_module, "interpolate", lambda a, b, t: calls.append(t) or real(a, b, t))
    config = RendererConfig(session="s", playout=PlayoutConfig(delay=0.0, max_extrapolation=0.5,
                                                               fade=1000.0),
                            fetchers=0, redraw_interval=1000.0)
    service, senders, drawer = world(["alice", "bob"], config)
    service.step()
    for seq in range(3):
        for name in senders:
            send(senders, name, seq)
        service.step()
    for seq in range(3, 8):
        send(senders, "alice", seq)
        calls.clear()
        assert [d.player for d in service.step()] == ["alice"]
        assert len(calls) <= 1


def test_the_frame_interval_median_is_numpys():
    import statistics

    rng = np.random.default_rng(5)
    for n in range(1, 18):
        values = list(rng.exponential(0.04, n))
        assert statistics.median(values) == float(np.median(values))


def test_the_loop_wakes_only_when_something_is_drawn():
    """Frames every 40 ms drawn when they come (each the newest of its player): the loop's next
    wake is the next arrival, not the moment the frame already drawn comes due, so no step of
    a loop that sleeps until ``next_wake`` or an arrival finds nothing to draw."""
    now = [0.0]
    service = alice_service(now, studio_avatar(), redraw_interval=1000.0)
    arrivals = [0.04 * k + 0.003 for k in range(1, 20)]
    steps = []
    k = 0
    while k < len(arrivals):
        now[0] = min(service.next_wake(), arrivals[k])
        if now[0] == arrivals[k]:
            push_alice(service, k + 1, now[0] - 0.003, now[0])
            k += 1
        steps.append([d.seq for d in service.step()])
    assert steps == [[seq] for seq in range(1, 20)]
