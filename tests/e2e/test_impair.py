"""An impaired stream over a real router on loopback: loss, bursts, duplicates, reordering, jitter
and late frames injected on the publishing side. The renderer survives, classifies every arrival
(duplicate, old, disordered) and extrapolates, then fades to neutral, as the playout promises.

The counts are exact: the test's frames go out with congestion control BLOCK, so zenoh drops none
of them (the services' DROP is what a live stream wants, not what a count can be checked against);
the impairment is seeded, so what was lost, duplicated, reordered and delayed is known; every wait
is for an event under a generous bound. What depends on the clock is given a margin far above any
scheduling delay: the playout delay (1 s) over the impairment's delays (at most 55 ms), and bob's
late frames (2.5 s) over that delay."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from e2e_helpers import BlockingPublisher, wait_for

from bench.impair import ImpairedLink, Impairment, frame_stream, publish
from bench.stream import studio_avatar
from protocol.codec import encode_frame
from protocol.messages import Frame
from services.renderer.draw import AvatarDrawer
from services.renderer.playout import PlayoutConfig
from services.renderer.service import RendererConfig, RendererService
from services.zenoh_bus import ZenohBus, zenoh_config

pytestmark = pytest.mark.e2e

SESSION = "imp"
N_FRAMES = 60
RATE = 25.0
# The playout delay is far above the reorder hold (one frame, 40 ms) plus the jitter, so that on
# loopback every surviving frame of "alice" is still ahead of the render time when it arrives, even
# on a busy machine; bob's late frames come later still, but not so late as to count as stale.
PLAYOUT = PlayoutConfig(delay=1.0, max_extrapolation=0.25, fade=0.3, staleness=4.0)
ALICE = Impairment("alice", loss=0.1, burst_start=0.03, burst_end=0.3, duplicate=0.15, reorder=0.15,
                   jitter=0.015)
BOB = Impairment("bob", late=0.12, late_delay=2.5)  # a late frame arrives long after its turn
BOB_CLEAN_TAIL = 20  # bob's last frames skip the link: every late frame has newer ones after it
# what each arriving frame is counted as (the playout's "restart" is a side note, not an arrival)
ARRIVALS = ("accepted", "duplicate", "old", "stale_arrival", "lost", "disordered")
SKIPPED = 10  # carol sends this seq after the next one, with that one's capture time
WAIT_S = 30.0  # bound on every wait: a busy machine only makes them take longer


def carol_stream(player, out, rng):
    """Clean frames through ``out``, except that seq SKIPPED comes right after SKIPPED + 1 with its
    capture time."""
    frames = frame_stream(player.profile.ranges.n_appearance, rng)
    start = time.monotonic()
    held = None
    for seq in range(N_FRAMES):
        pose, c = next(frames)
        frame = Frame(seq=seq, capture_time=time.time(), pose=pose, appearance=c, fit_error=0.1)
        if seq == SKIPPED:
            held = (pose, c)
        else:
            out.put(player.key, encode_frame(frame, player.profile.ranges))
        if seq == SKIPPED + 1:
            odd = Frame(seq=SKIPPED, capture_time=frame.capture_time, pose=held[0], appearance=held[1],
                        fit_error=0.1)
            out.put(player.key, encode_frame(odd, player.profile.ranges))
        pause = start + (seq + 1) / RATE - time.monotonic()
        if pause > 0:
            time.sleep(pause)


class Tail:
    """Sends through ``link`` except the last ``clean`` of ``n`` messages, which go straight out."""

    def __init__(self, link, bus, n, clean):
        self.link, self.bus, self.left, self.clean = link, bus, n, clean

    def put(self, key, payload):
        (self.bus if self.left <= self.clean else self.link).put(key, payload)
        self.left -= 1


def test_impaired_stream_is_survived_counted_and_faded(router_endpoint, player):
    avatar = studio_avatar("cartoon")
    n = avatar.vertex_map.n_params
    players = {name: player(router_endpoint, SESSION, name, n, seed=seed) for seed, name in
               enumerate(("alice", "bob", "carol"), start=1)}
    out = {name: BlockingPublisher(p.bus.session) for name, p in players.items()}
    links = {"alice": ImpairedLink(out["alice"], ALICE, np.random.default_rng(11)),
             "bob": ImpairedLink(out["bob"], BOB, np.random.default_rng(12))}
    cm = ZenohBus.open(zenoh_config(connect=[router_endpoint]))
    bus = cm.__enter__()
    drawer = AvatarDrawer(96, 72)
    # one renderer per player (sharing a session): each one's playout counts are that player's
    services = {name: RendererService(bus, RendererConfig(session=SESSION, player=name, playout=PLAYOUT),
                                      {"cartoon": avatar}, drawer) for name in players}

    def ready():
        return all(name in s.players and s.players[name].profile is not None
                   for name, s in services.items())

    senders = {"alice": links["alice"],
               "bob": Tail(links["bob"], out["bob"], N_FRAMES, BOB_CLEAN_TAIL)}
    threads = []
    try:
        assert wait_for(lambda: ([s.step() for s in services.values()], ready())[1], timeout=WAIT_S)
        threads = [threading.Thread(target=publish, args=(senders[name], players[name].key,
                                                          players[name].profile.ranges,
                                                          np.random.default_rng(20 + i), N_FRAMES, RATE))
                   for i, name in enumerate(senders)]
        threads.append(threading.Thread(target=carol_stream,
                                        args=(players["carol"], out["carol"], np.random.default_rng(30))))
        for t in threads:
            t.start()
        drawn = {name: [] for name in players}

        def step():
            for s in services.values():
                for d in s.step():
                    drawn[d.player].append(d)

        def arrived():
            step()
            return sum(sum(s.playout.counts()[k] for k in ARRIVALS) for s in services.values())

        while any(t.is_alive() for t in threads):
            step()
            time.sleep(0.02)
        # what alice's link still holds back for reordering goes now, while it is ahead of its turn
        links["alice"].close()
        assert wait_for(lambda: (step(), links["bob"].delayed.waiting() == 0)[1], timeout=WAIT_S)
        links["bob"].close()
        sent = {name: link.counts() for name, link in links.items()}
        sent["bob"]["sent"] += BOB_CLEAN_TAIL
        sent["carol"] = {"sent": N_FRAMES}
        total = sum(s["sent"] for s in sent.values())
        # every frame sent arrives on loopback (BLOCK): wait for the last one
        assert wait_for(lambda: arrived() >= total, timeout=WAIT_S), (sent, [s.stats() for s in
                                                                            services.values()])

        def neutral():  # each player's last image: the playout ran past the fade to the neutral face
            step()
            return all(d and d[-1].state == "stale" and not np.any(d[-1].appearance) for d in drawn.values())

        assert wait_for(neutral, timeout=WAIT_S), {n: [x.state for x in d[-5:]] for n, d in drawn.items()}
        stats = {name: s.stats() for name, s in services.items()}
    finally:
        for t in threads:
            t.join(10)
        for s in services.values():
            s.close()
        cm.__exit__(None, None, None)
        for p in players.values():
            p.close()

    for st in stats.values():
        assert st["rejected"] == {} and st["counts"]["no_profile"] == 0, st
    got = {name: st["playout"] for name, st in stats.items()}
    for name in players:
        received = stats[name]["counts"]["frames"]
        assert sum(got[name][k] for k in ARRIVALS) == received, (name, got[name])  # each one classified
        assert received == sent[name]["sent"], (name, sent[name], stats[name])  # nothing dropped
        assert stats[name]["inbox"] == {"dropped": 0, "oversize": 0}, stats[name]

    a, sa = got["alice"], sent["alice"]
    assert sa["lost"] > 0 and sa["duplicated"] > 0 and sa["reordered"] > 0, sa
    assert a["duplicate"] == sa["duplicated"]  # every second copy recognised
    # every frame that survived, reordered or not, is played
    assert a["accepted"] == sa["sent"] - sa["duplicated"]
    assert a["old"] == a["stale_arrival"] == a["disordered"] == a["restart"] == 0

    b, sb = got["bob"], sent["bob"]
    assert sb["late"] > 0, sb
    # a late frame arrives after the render time passed it and newer frames were played: it is old
    assert b["old"] == sb["late"]
    assert b["accepted"] + b["old"] == N_FRAMES and b["duplicate"] == b["disordered"] == 0

    c = got["carol"]
    # seq SKIPPED, come after its successor with that one's capture time, is refused
    assert c["disordered"] == 1 and c["accepted"] == N_FRAMES - 1
    assert c["old"] == c["duplicate"] == 0

    for name, images in drawn.items():
        states = [d.state for d in images]
        # held until the first frame is due, then interpolation all along (every frame is ahead of
        # the render time), then past the last frame extrapolation and the fade; how many images of
        # each a loaded machine manages to draw is not counted
        runs = [s for i, s in enumerate(states) if i == 0 or states[i - 1] != s]
        assert "interpolated" in runs and runs[-1] == "stale", (name, runs)
        assert set(runs) <= {"held", "interpolated", "extrapolated", "stale"}, (name, runs)
        assert runs[runs.index("interpolated"):] in (["interpolated", "extrapolated", "stale"],
                                                     ["interpolated", "stale"]), (name, runs)
        assert set(runs[:runs.index("interpolated")]) <= {"held"}, (name, runs)
        tail = states[max(i for i, s in enumerate(states) if s == "interpolated") + 1:]
        first_stale = tail.index("stale")
        stale = images[len(states) - len(tail) + first_stale:]
        assert all(np.array_equal(d.pose, stale[0].pose) for d in stale), (name, tail)  # extrapolation ended
        norms = [float(np.abs(d.appearance).sum()) for d in stale]
        assert all(x >= y for x, y in zip(norms, norms[1:], strict=False))  # fading, never back
        assert norms[-1] == 0.0 and norms[0] > 0.0
        assert not np.any(images[-1].c_avatar)  # neutral: C_A = A0 · 0


def test_the_benchmark_runs_the_renderers_loop_with_its_adaptive_delay():
    """`bench impair`'s levels over a real router and a player process: the renderer's own loop
    (drawing as frames arrive or come due) with the adaptive delay, every frame sent accounted for."""
    from bench.impair import run_impair

    results = run_impair((Impairment("clean"), Impairment("loss", loss=0.2)), seconds=1.0, rate=RATE,
                         render_fps=60.0, size=(96, 72), seed=4)
    assert results["loop"] == "due" and results["playout"]["adaptive"]
    for level in results["levels"].values():
        assert level["drawn"] >= 1 and level["playout_delay_ms"] is not None
        sent = level["sender"]
        assert sum(level["received"].values()) <= sent["sent"]
    assert results["levels"]["loss"]["sender"]["lost"] > 0
