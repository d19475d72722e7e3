"""Action-unit names, weight vectors, named expressions and seeded expression trajectories."""

import numpy as np
import pytest

from facecast.errors import DataError, UsageError
from facecast.studio.expressions import (
    ACTION_UNITS,
    N_AUS,
    N_TRAJECTORY_AUS,
    expression_trajectory,
    named_expressions,
    weights_from_dict,
    weights_to_dict,
)

REQUIRED = ("jaw_open", "lip_corner_pull_left", "lip_corner_pull_right", "lip_stretch", "lip_pucker",
            "lip_press", "upper_lip_raise", "lower_lip_depress", "inner_brow_raise", "outer_brow_raise",
            "brow_lower", "eye_close_left", "eye_close_right", "cheek_raise", "nose_wrinkle", "mouth_left",
            "mouth_right")


def test_action_units_cover_the_required_names():
    assert len(ACTION_UNITS) >= 16 and len(set(ACTION_UNITS)) == len(ACTION_UNITS) == N_AUS
    assert set(REQUIRED) <= set(ACTION_UNITS)


def test_weight_dict_round_trip_and_unknown_names():
    w = weights_from_dict({"jaw_open": 0.5, "cheek_raise": 0.25})
    assert w.shape == (N_AUS,) and w[ACTION_UNITS.index("jaw_open")] == 0.5 and w.sum() == 0.75
    assert np.array_equal(weights_from_dict(weights_to_dict(w)), w)
    with pytest.raises(DataError, match="jaw_open"):
        weights_from_dict({"jaw_opn": 1.0})
    with pytest.raises(DataError):
        weights_to_dict(np.zeros(N_AUS - 1))


def test_named_expressions():
    ex = named_expressions()
    for name in ("neutral", "smile", "surprise", "anger", "sad", "wink_left", "pucker"):
        assert name in ex
    assert not ex["neutral"].any()
    for w in ex.values():
        assert w.shape == (N_AUS,) and w.min() >= 0 and w.max() <= 1
    assert len({tuple(w) for w in ex.values()}) == len(ex)


def test_trajectory_is_seeded_bounded_and_smooth():
    a = expression_trajectory(1500, np.random.default_rng(1))
    b = expression_trajectory(1500, np.random.default_rng(1))
    c = expression_trajectory(1500, np.random.default_rng(2))
    assert a.shape == (1500, N_AUS)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.min() >= 0.0 and a.max() <= 1.0
    eyes = [ACTION_UNITS.index("eye_close_left"), ACTION_UNITS.index("eye_close_right")]
    rest = np.delete(a, eyes, axis=1)
    # Eased transitions of at least 0.25 s at 25 fps (smootherstep slope <= 1.875 / 6 frames per unit).
    assert np.abs(np.diff(rest, axis=0)).max() < 0.32
    assert np.abs(np.diff(a[:, eyes], axis=0)).max() < 0.7


def test_trajectory_mixes_subtle_extreme_single_and_combined():
    a = expression_trajectory(4000, np.random.default_rng(5))
    peak = a.max(axis=1)
    active = (a > 0.2).sum(axis=1)
    assert np.mean(peak < 0.02) > 0.02                       # neutral rests
    assert np.mean((peak > 0.1) & (peak < 0.4)) > 0.05        # subtle
    assert np.mean(peak > 0.85) > 0.05                        # extreme
    assert np.mean(active == 1) > 0.05 and np.mean(active >= 3) > 0.05
    assert np.all(a.max(axis=0)[:N_TRAJECTORY_AUS] > 0.5)     # every unit is exercised
    assert not np.any(a[:, N_TRAJECTORY_AUS:])                # but the appended ones, unless asked for
    b = expression_trajectory(4000, np.random.default_rng(5), units=ACTION_UNITS)
    assert np.all(b.max(axis=0) > 0.5)


def test_trajectory_bad_arguments():
    with pytest.raises(UsageError):
        expression_trajectory(0, np.random.default_rng(0))
    with pytest.raises(UsageError):
        expression_trajectory(10, np.random.default_rng(0), fps=0.0)


def test_one_sided_units_appended_and_trajectories_unchanged():
    """The brow pair comes last; a seeded trajectory is the one made before it existed (reference values
    recorded from that version), its new columns zero."""
    import hashlib

    from facecast.studio.expressions import asymmetric_expressions

    assert ACTION_UNITS[N_TRAJECTORY_AUS:] == ("brow_raise_left", "brow_raise_right")
    a = expression_trajectory(40, np.random.default_rng(0))
    assert not np.any(a[:, N_TRAJECTORY_AUS:])
    digest = hashlib.sha256(np.ascontiguousarray(a[:, :N_TRAJECTORY_AUS]).tobytes()).hexdigest()
    assert digest == "307fec0a733754352ca4ee9c770851f83fb2a6b869cb378c093550d3ad6fa5fe"
    asym = asymmetric_expressions()
    assert set(asym) == {f"{e}_{s}" for e in ("wink", "half_smile", "brow_raise") for s in ("left", "right")}
    assert all(np.count_nonzero(w) == 1 for w in asym.values())


def test_balanced_trajectory_deals_every_unit_in_turn():
    """Dealt in shuffled rounds, a short trajectory shows every unit several times; drawn independently,
    some units are missing from it. The default stays the independent draws, bit for bit."""
    import hashlib

    kw = dict(fps=25.0, units=ACTION_UNITS, hold_s=(0.08, 0.3), transition_s=(0.16, 0.32))
    least = {True: [], False: []}
    for seed in range(6):
        for balanced in (True, False):
            a = expression_trajectory(200, np.random.default_rng(seed), balanced=balanced, **kw)
            assert a.shape == (200, N_AUS) and np.all((a >= 0) & (a <= 1))
            least[balanced].append(int((a > 0.1).sum(axis=0).min()))
        first = expression_trajectory(200, np.random.default_rng(seed), balanced=True, **kw)
        again = expression_trajectory(200, np.random.default_rng(seed), balanced=True, **kw)
        np.testing.assert_array_equal(first, again)  # seeded
        long = expression_trajectory(400, np.random.default_rng(seed), balanced=True, **kw)
        assert (long > 0.1).sum(axis=0).min() >= 5, seed  # two rounds: every unit, several frames each
    # 8 s: independent draws leave a unit out in most trajectories, dealt ones rarely
    assert sum(x == 0 for x in least[False]) >= 3 and sum(x == 0 for x in least[True]) <= 1, least
    assert np.mean(least[True]) > 2 * np.mean(least[False]), least
    a = expression_trajectory(40, np.random.default_rng(0), balanced=False)
    digest = hashlib.sha256(np.ascontiguousarray(a[:, :N_TRAJECTORY_AUS]).tobytes()).hexdigest()
    assert digest == "307fec0a733754352ca4ee9c770851f83fb2a6b869cb378c093550d3ad6fa5fe"


def test_the_deck_deals_each_unit_once_a_round_and_no_conflicts():
    from facecast.studio.expressions import CONFLICTS, Deck

    pool = np.arange(N_AUS)
    deck = Deck(np.random.default_rng(3), pool)
    first = [deck.deal(1)[0] for _ in range(N_AUS)]
    assert sorted(first) == list(range(N_AUS))
    for _ in range(50):
        picks = [ACTION_UNITS[i] for i in deck.deal(4)]
        assert len(set(picks)) == 4
        assert not any(x in picks and y in picks for x, y in CONFLICTS)
    # a pool that cannot give k conflict-free units gives fewer instead of looping: two conflicting
    # pairs give one unit of each pair
    names = ("mouth_left", "mouth_right", "lip_pucker", "lip_stretch")
    small = np.array([ACTION_UNITS.index(u) for u in names])
    dealt = [ACTION_UNITS[i] for i in Deck(np.random.default_rng(0), small).deal(4)]
    assert len(dealt) == 2 and not any(x in dealt and y in dealt for x, y in CONFLICTS)
