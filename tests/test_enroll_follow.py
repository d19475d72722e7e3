"""Enrolment's follow-along performance: prompts apart from the held-out benchmark performance, the avatar's
C_A for prompted expressions, and ATMs that learn from the follow-along pairs."""

from __future__ import annotations

import numpy as np
import pytest

from enroll.enrolment import (
    FollowAlong,
    capture_synthetic_follow,
    enrol_player,
    fit_player_atm,
    follow_along_CG,
    follow_along_prompts,
    prompted_params,
    row_space,
)
from enroll.gamer import from_truth, gamer_params
from facecast.errors import DataError, UsageError
from facecast.studio.expressions import ACTION_UNITS, expression_trajectory


def test_follow_along_prompts_are_seeded_and_apart_from_the_held_out_performance():
    a = follow_along_prompts(200, 0)
    assert a.shape == (200, len(ACTION_UNITS)) and np.all((a >= 0) & (a <= 1))
    np.testing.assert_array_equal(a, follow_along_prompts(200, 0))
    assert not np.array_equal(a, follow_along_prompts(200, 1))
    assert np.any(a[:, ACTION_UNITS.index("brow_raise_left")] > 0.1)  # one-sided units are prompted too
    moving = a[np.abs(a).sum(axis=1) > 1e-6]
    for seed in range(6):  # the benchmark's held-out performances (bench.retarget: stream [seed, 901])
        held = np.asarray(expression_trajectory(300, np.random.default_rng([seed, 901]), fps=25.0))
        held = held[np.abs(held).sum(axis=1) > 1e-6]
        gap = np.min(np.abs(held[:, None, :] - moving[None, :, :]).max(axis=2))
        assert gap > 1e-6, seed  # no moving frame of the follow-along is a held-out frame
    with pytest.raises(UsageError):
        follow_along_prompts(0)


def test_prompted_params_reproduce_the_avatars_meshes(small_enrolment):
    from enroll.avatar import studio_avatar

    am = small_enrolment.cartoon
    avatar = studio_avatar("cartoon")
    # at the key expressions: the vertex map's own meshes
    got = am.vertex_map.vertices(prompted_params(am, am.weights))
    np.testing.assert_allclose(got, am.vertex_map.vertices(am.C_A), atol=1e-9)
    # expressions no key shows but which the keys span: the avatar's own mesh of them
    rng = np.random.default_rng(3)
    mix = rng.dirichlet(np.ones(am.k), size=5) @ am.weights
    want = np.stack([avatar.vertices(w) for w in mix])
    got = am.vertex_map.vertices(prompted_params(am, mix))
    assert np.max(np.abs(got - want)) < 1e-6 * am.d_eye
    # without the fit the prompts' meshes would be far off: the test can tell
    assert np.max(np.abs(am.vertex_map.vertices(am.C_A[:5]) - want)) > 1e-3 * am.d_eye
    with pytest.raises(DataError):
        prompted_params(am, mix[:, :3])


def test_row_space_keeps_the_vertices_and_drops_the_rest(small_enrolment):
    am = small_enrolment.cartoon
    C = am.C_A + np.random.default_rng(0).normal(0.0, 1.0, am.C_A.shape)
    R = row_space(am, C)
    np.testing.assert_allclose(am.vertex_map.vertices(R), am.vertex_map.vertices(C), atol=1e-9)
    assert np.all(np.linalg.norm(R, axis=1) <= np.linalg.norm(C, axis=1) + 1e-12)
    np.testing.assert_allclose(row_space(am, R), R, atol=1e-9)


@pytest.fixture(scope="module")
def follow(small_enrolment):
    head, style = small_enrolment.gamer
    prompts = np.random.default_rng(4).dirichlet(np.ones(small_enrolment.keys.k), size=24) \
        @ small_enrolment.keys.weights
    return capture_synthetic_follow(head, style, prompts, np.random.default_rng([0, 907]))


def test_the_atm_learns_from_the_follow_along(small_enrolment, follow):
    am, enr = small_enrolment.cartoon, small_enrolment.enrolment
    model = enr.database.model
    CG, kept = follow_along_CG(model, follow, "truth", np.random.default_rng(0))
    np.testing.assert_array_equal(kept, np.arange(len(follow.captures)))
    train, test = slice(0, 16), slice(16, None)
    keys_only = fit_player_atm(enr.database.C_G, am)
    np.testing.assert_array_equal(keys_only.A0, enr.profile.atms["cartoon"].A0)  # the paper's ATM
    both = fit_player_atm(enr.database.C_G, am, "least_squares", CG[train], follow.prompts[train])
    assert both.A0.shape == keys_only.A0.shape and not np.allclose(both.A0, keys_only.A0)

    # With the paper's C_G (the plain projection) the keys alone leave the texture's share of C_G
    # unlearnt, and the follow-along's pairs (here keyed to the prompts: too few frames to read back
    # what was shown) help on frames neither ATM learnt from. (With the shape-weighed C_G this tiny
    # model's keys-only map is already as close; bench retarget measures the full-size gain.)
    plain = np.stack([gamer_params(model, c, loc, 1.0)
                      for c, loc in zip(enr.captures, enr.located, strict=True)])
    CG1, _ = follow_along_CG(model, follow, "truth", np.random.default_rng(0), shape_emphasis=1.0)
    keys_only = fit_player_atm(plain, am)
    both = fit_player_atm(plain, am, "least_squares", CG1[train], follow.prompts[train])

    def error(atm):  # vertex error on follow-along frames neither ATM learnt from
        out = am.vertex_map.vertices(atm.apply(CG1[test]))
        return float(np.mean(np.abs(out - am.vertex_map.vertices(prompted_params(am, follow.prompts[test])))))

    assert error(both) < error(keys_only)


def test_enrol_player_with_a_follow_along(small_enrolment, follow):
    s = small_enrolment
    head, style = s.gamer
    rng = np.random.default_rng([0, 5])
    from enroll.enrolment import capture_synthetic_keys

    caps = capture_synthetic_keys(head, style, s.keys.weights, rng)
    enr = enrol_player("gamer1", [s.cartoon], caps, s.cache, s.settings, rng, "truth", quiet=True,
                       follow=follow)
    assert enr.profile.info["follow_frames"] == len(follow.captures) and s.profile.info["follow_frames"] == 0
    # the gamer model is the keys' alone, its parameters counted from the offset; the ATM is not
    assert s.enrolment.offset is None and enr.offset is not None and enr.profile.info["recentred"]
    np.testing.assert_allclose(enr.database.C_G, s.enrolment.database.C_G - enr.offset, atol=1e-9)
    keys_model, model = s.enrolment.database.model, enr.database.model
    assert enr.profile.gamer_model is model
    C = s.enrolment.database.C_G
    np.testing.assert_allclose(model.shape(C - enr.offset), keys_model.shape(C), atol=1e-12)
    assert not np.allclose(enr.profile.atms["cartoon"].A0, s.profile.atms["cartoon"].A0)
    want = np.stack([gamer_params(model, c, from_truth(c)) for c in follow.captures])
    np.testing.assert_allclose(enr.follow_CG, want, atol=1e-9)
    # without recentring: the keys' own C_G
    from dataclasses import replace

    plain = enrol_player("gamer1", [s.cartoon], caps, s.cache, replace(s.settings, recentre=False),
                         np.random.default_rng([0, 5]), "truth", quiet=True, follow=follow)
    assert plain.offset is None
    np.testing.assert_array_equal(plain.database.C_G, s.enrolment.database.C_G)


def test_gamer_offset_takes_the_constant_term_away(small_enrolment):
    """A made-up gamer whose C_G is an affine function of what it showed, counted from somewhere other
    than the avatar's key-expression mean: a linear ATM on C_G misses the constant term; on C_G minus
    gamer_offset it lands on the avatar's meshes (the keys span the expressions, so the map is exact)."""
    from enroll.enrolment import gamer_offset
    from facecast.retarget.atm import fit_least_squares

    am = small_enrolment.cartoon
    rng = np.random.default_rng(8)
    W = rng.dirichlet(np.ones(am.k), size=80) @ am.weights  # expressions the key expressions span
    # as many parameters as those expressions have directions: C_G fills its space, so a linear map of it
    # cannot make up a constant term by itself
    m = am.k - 1
    G = rng.normal(0.0, 1.0, (W.shape[1], m))
    CG = 0.3 * rng.normal(0.0, 1.0, m) + W @ G
    CA = prompted_params(am, W)
    train, test = slice(0, 60), slice(60, None)
    want = am.vertex_map.vertices(CA[test])

    def error(shift):
        atm = fit_least_squares(CG[train] - shift, CA[train])
        return float(np.max(np.abs(am.vertex_map.vertices(atm.apply(CG[test] - shift)) - want)))

    u = gamer_offset(CG[train], [am, am], W[train])
    assert u.shape == (m,)
    assert error(u) < 1e-6 * am.d_eye < error(0.0)


def test_follow_along_tracked_without_ground_truth(small_enrolment, follow):
    model = small_enrolment.enrolment.database.model
    short = FollowAlong(prompts=follow.prompts[:2], captures=follow.captures[:2])
    from facecast.fit.tracker import TrackSettings

    quick = TrackSettings(budget_warps=120, pop_size=12, generic_budget=600)
    CG, kept = follow_along_CG(model, short, "none", np.random.default_rng(1), track=quick)
    assert CG.shape[1] == model.n_params and len(CG) == len(kept) and set(kept) <= {0, 1}
    truth = np.stack([gamer_params(model, short.captures[i], from_truth(short.captures[i])) for i in kept])
    # the tracked parameters are near those of the true landmarks, well inside the model's spread
    assert np.mean(np.abs(CG - truth)) < np.mean(np.abs(truth)) + np.mean(model.c_std)
    with pytest.raises(DataError):
        FollowAlong(prompts=follow.prompts[:2], captures=follow.captures[:3])


def test_shown_weights_reads_back_what_was_shown():
    """A made-up gamer whose parameters are a linear function of what it showed, which differs from what
    it was asked by an unknown noise on the asked units: the read-back is closer to what was shown than
    the prompts are, and units never asked stay 0."""
    from enroll.enrolment import shown_weights

    rng = np.random.default_rng(11)
    n, n_aus, m = 160, 6, 10
    P = np.where(rng.random((n, n_aus)) < 0.35, rng.uniform(0.2, 1.0, (n, n_aus)), 0.0)
    P[:, 5] = 0.0  # one unit never asked for
    shown = np.clip(P + (P > 0) * rng.normal(0.0, 0.08, P.shape), 0.0, None)
    G = rng.normal(0.0, 1.0, (n_aus, m))
    CG = 0.5 + shown @ G + rng.normal(0.0, 0.01, (n, m))
    W = shown_weights(CG, P)
    asked = P > 0
    before = np.mean(np.abs(P - shown)[asked])
    after = np.mean(np.abs(W - shown)[asked])
    assert after < 0.5 * before
    assert np.all(W[~asked] == 0.0) and np.all(W >= 0.0)
    # no read-back: iterations 0, or too few frames for the forward model
    np.testing.assert_array_equal(shown_weights(CG, P, iterations=0), P)
    np.testing.assert_array_equal(shown_weights(CG[:10], P[:10]), P[:10])
    with pytest.raises(DataError):
        shown_weights(CG, P[:-1])
    with pytest.raises(UsageError):
        shown_weights(CG, P, prior_sd=0.0)


def test_shown_weights_on_the_synthetic_gamer(small_enrolment):
    """The synthetic gamer imitates a follow-along with its own scale and noise: read back from its C_G,
    the weights are nearer to what it performed (÷ its scale) than the prompts."""
    from enroll.enrolment import shown_weights

    head, style = small_enrolment.gamer
    model = small_enrolment.enrolment.database.model
    prompts = follow_along_prompts(60, 3, balanced=False)  # the material this was measured on
    fol = capture_synthetic_follow(head, style, prompts, np.random.default_rng([2, 907]))
    CG, _ = follow_along_CG(model, fol, "truth", np.random.default_rng(0))
    W = shown_weights(CG, prompts)
    shown = np.clip(np.stack([c.performed for c in fol.captures]) / style.scale, 0.0, 1.0)
    asked = prompts > 0
    assert np.mean(np.abs(W - shown)[asked]) < 0.85 * np.mean(np.abs(prompts - shown)[asked])


def test_the_read_back_atm_shows_what_the_gamer_did(small_enrolment):
    """On follow-along frames it never learnt from, the ATM keyed to what the gamer showed lands nearer to
    the avatar showing it than the ATM keyed to the prompts; without a follow-along nothing changes."""
    from enroll.avatar import studio_avatar

    s = small_enrolment
    head, style = s.gamer
    am, gdb = s.cartoon, s.enrolment.database
    prompts = follow_along_prompts(90, 5, balanced=False)  # the material this was measured on
    fol = capture_synthetic_follow(head, style, prompts, np.random.default_rng([4, 907]))
    CG, _ = follow_along_CG(gdb.model, fol, "truth", np.random.default_rng(0))
    train, test = slice(0, 60), slice(60, None)
    avatar = studio_avatar("cartoon")
    shown = np.clip(np.stack([c.performed for c in fol.captures[test]]) / style.scale, 0.0, 1.0)
    want = np.stack([avatar.vertices(w) for w in shown])

    def error(atm):
        return float(np.mean(np.linalg.norm(am.vertex_map.vertices(atm.apply(CG[test])) - want, axis=-1)))

    read = fit_player_atm(gdb.C_G, am, "least_squares", CG[train], prompts[train])
    asked = fit_player_atm(gdb.C_G, am, "least_squares", CG[train], prompts[train], relabel=False)
    assert error(read) < error(asked)
    keys_only = fit_player_atm(gdb.C_G, am)
    np.testing.assert_array_equal(fit_player_atm(gdb.C_G, am, relabel=False).A0, keys_only.A0)


def test_the_follow_along_shows_every_unit_several_times():
    """Its units are dealt in shuffled rounds: 8 s show every unit, the mouth's included; the independent
    draws of before (balanced=False) stay reachable and left units out."""
    from enroll.enrolment import FOLLOW_FPS, FOLLOW_HOLD_S, FOLLOW_STREAM, FOLLOW_TRANSITION_S, EnrolSettings

    assert EnrolSettings().follow_balanced
    for seed in range(4):
        counts = (follow_along_prompts(200, seed) > 0.1).sum(axis=0)
        assert counts.min() >= 5, (seed, counts)
    old = follow_along_prompts(200, 0, balanced=False)
    np.testing.assert_array_equal(old, expression_trajectory(
        200, np.random.default_rng([FOLLOW_STREAM, 0]), fps=FOLLOW_FPS, units=ACTION_UNITS,
        hold_s=FOLLOW_HOLD_S, transition_s=FOLLOW_TRANSITION_S))
    assert (old > 0.1).sum(axis=0)[ACTION_UNITS.index("lip_pucker")] == 0
