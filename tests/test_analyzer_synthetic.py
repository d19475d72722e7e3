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
