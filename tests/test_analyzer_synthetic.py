"""The synthetic gamer source: a finite performance ends; a looping one plays the script forwards and
backwards with no jump at the turns, and its capture indices keep counting."""

from __future__ import annotations

import itertools

import numpy as np

from enroll.enrolment import stereo_cameras, synthetic_gamer
from facecast.studio.expressions import N_AUS
from services.analyzer.synthetic import Script, SyntheticGamerSource


def _source(n_frames: int, loop: bool) -> SyntheticGamerSource:
    head, _ = synthetic_gamer(0)
    rng = np.random.default_rng(0)
    weights = np.zeros((n_frames, N_AUS))
    weights[:, 0] = np.linspace(0.0, 1.0, n_frames)  # the first action unit ramps up
    return SyntheticGamerSource(head, Script(weights=weights), stereo_cameras(), rng, loop=loop)


def test_script_frames_ping_pong_when_looping():
    source = _source(4, loop=True)
    assert [source.script_frame(i) for i in range(10)] == [0, 1, 2, 3, 2, 1, 0, 1, 2, 3]
    finite = _source(4, loop=False)
    assert [finite.script_frame(i) for i in range(4)] == [0, 1, 2, 3]


def test_a_finite_performance_ends_and_a_looping_one_goes_on():
    assert len(list(_source(3, loop=False))) == 3
    captures = list(itertools.islice(iter(_source(3, loop=True)), 7))
    assert [c.index for c in captures] == list(range(7))
    performed = [float(c.truth["intended"][0]) for c in captures]
    assert performed == [0.0, 0.5, 1.0, 0.5, 0.0, 0.5, 1.0]


def test_next_frame_waits_for_the_next_frame_or_takes_the_newest():
    from services.analyzer.synthetic import next_frame

    assert next_frame(0, 0.0, 25.0) == (0, 0.0)
    frame, wait = next_frame(3, 0.1, 25.0)  # frame 3 is taken at 0.12 s
    assert frame == 3 and abs(wait - 0.02) < 1e-12
    assert next_frame(3, 0.12, 25.0) == (3, 0.0)  # taken exactly now
    assert next_frame(3, 0.5, 25.0) == (12, 0.0)  # fell behind: the newest, 4 to 11 never read
    assert next_frame(3, 9.0, 25.0, last=9) == (9, 0.0)  # a finite performance ends at its last


class FakeClock:
    """A monotonic clock that moves only when slept on or told to."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now

    def sleep(self, dt):
        self.now += dt


def test_a_live_source_drops_what_a_slow_consumer_missed_and_stamps_when_taken():
    """Played in real time, a consumer that takes 90 ms per frame at 25 fps gets every 2nd or 3rd
    frame, each stamped with the time the camera took it (prerendered: its place in the schedule,
    not when it was asked for), and the dropped frames are counted."""
    clock = FakeClock()
    head, _ = synthetic_gamer(0)
    weights = np.zeros((12, N_AUS))
    weights[:, 0] = np.linspace(0.0, 1.0, 12)
    source = SyntheticGamerSource(head, Script(weights=weights), stereo_cameras(), np.random.default_rng(0),
                                  realtime=True, clock=clock, wall=lambda: 1000.0 + clock.now,
                                  sleep=clock.sleep)
    assert source.prerender() and source.prerendered
    got = []
    for capture in source:
        got.append(capture)
        clock.now += 0.09  # the fit
    indices = [c.index for c in got]
    assert indices == [0, 2, 4, 6, 9, 11]
    assert source.dropped == 12 - len(got)
    for c in got:
        assert c.capture_time == 1000.0 + c.index / 25.0
        assert float(c.truth["intended"][0]) == weights[c.index, 0]  # the frame of that moment


def test_prerendered_frames_are_the_frames_rendered_on_demand():
    a, b = _source(3, loop=False), _source(3, loop=False)
    assert a.prerender()
    for x, y in zip(a, b, strict=True):
        assert x.index == y.index
        for u, v in zip(x.images, y.images, strict=True):
            assert np.array_equal(u, v)


def test_a_stopped_prerender_returns_false_and_the_rest_renders_on_demand():
    import threading

    stop = threading.Event()
    source = _source(4, loop=False)
    assert not source.prerender(stop, progress=lambda i: stop.set() if i == 1 else None)
    assert not source.prerendered
    assert [c.index for c in source] == [0, 1, 2, 3]


def test_the_first_prerendered_frame_is_there_only_after_prerendering_and_takes_nothing():
    source = _source(3, loop=False)
    assert source.first_prerendered() is None
    assert source.prerender()
    first = source.first_prerendered()
    played = list(source)
    assert first.index == 0 and len(played) == 3 and source.dropped == 0
    assert all(np.array_equal(u, v) for u, v in zip(first.images, played[0].images, strict=True))
