"""The multi-view start: a known pose and shape recovered from projected, noisy landmarks, with one
camera's points missing and with one camera's points wrong."""

import numpy as np
import pytest

from facecast.errors import DataError
from facecast.locate.multiview import MultiViewStart, multiview_start


def _truth(model, rig, yaw_deg, seed, noise_px=0.8):
    """Per-camera noisy landmarks of a known instance -> (landmarks (3, 68, 2), C, P, tz, world (68, 3))."""
    rng = np.random.default_rng(seed)
    C = model.sample_params(rng, 1, 0.8)[0]
    P = np.array([0.06, np.radians(yaw_deg), -0.04, 0.012, -0.009, 1.04])
    tz = 0.025
    world = model.pose(model.shape(C), P)
    world[:, 2] += tz
    lms = np.stack([cam.project(world)[0] for cam in rig.cameras])
    return lms + rng.normal(0.0, noise_px, lms.shape), C, P, tz, world


def _world(model, r: MultiViewStart) -> np.ndarray:
    w = model.pose(model.shape(r.C), r.P)
    w[:, 2] += r.tz
    return w


def _check_pose(model, r, P, tz, world, angle_deg=1.5, mm=2.5):
    np.testing.assert_allclose(np.degrees(r.P[:3]), np.degrees(P[:3]), atol=angle_deg)
    np.testing.assert_allclose(r.P[3:5], P[3:5], atol=0.003)
    assert abs(r.tz - tz) < 0.008 and abs(r.P[5] - P[5]) < 0.04
    assert np.mean(np.linalg.norm(_world(model, r) - world, axis=1)) * 1e3 < mm  # the 3D shape too


@pytest.mark.parametrize("yaw", [-45.0, 0.0, 30.0, 65.0])
def test_recovers_pose_and_shape_from_noisy_landmarks(model, rig, yaw):
    lms, C, P, tz, world = _truth(model, rig, yaw, seed=int(yaw) + 100)
    r = multiview_start(model, list(lms), rig.cameras)
    _check_pose(model, r, P, tz, world)
    assert r.cameras_used == (0, 1, 2) and r.dropped == ()
    assert np.all(r.errors < 2.0)  # about the noise (0.8 px per axis)
    # the shape is fitted, not just the mean: better than the mean face at the true pose
    mean_world = model.pose(model.shape(np.zeros(model.n_params)), P)
    mean_world[:, 2] += tz
    assert np.mean(np.linalg.norm(_world(model, r) - world, axis=1)) < \
        0.5 * np.mean(np.linalg.norm(mean_world - world, axis=1))


def test_one_camera_without_a_face(model, rig):
    lms, C, P, tz, world = _truth(model, rig, 20.0, seed=7)
    given = [None, lms[1], lms[2]]
    r = multiview_start(model, given, rig.cameras)
    assert r.cameras_used == (1, 2) and np.isnan(r.errors[0])
    _check_pose(model, r, P, tz, world)
    np.testing.assert_allclose(r.landmarks[0], lms[0], atol=4.0)  # the missing view is predicted


def test_one_camera_with_wrong_points_is_dropped(model, rig):
    lms, C, P, tz, world = _truth(model, rig, -25.0, seed=8)
    wrong = lms.copy()
    wrong[2] = lms[2][::-1] + np.array([35.0, -12.0])  # another face's points, in the wrong order
    r = multiview_start(model, list(wrong), rig.cameras)
    assert r.cameras_used == (0, 1) and r.dropped == (2,)
    assert r.rel_errors[2] > 0.1 and r.error < 0.02
    _check_pose(model, r, P, tz, world)
    assert r.alternatives  # the joint fit it rejected and the other subsets are kept
    # without the check, the wrong camera drags the joint fit away
    joint = [a for a in r.alternatives if a.cameras_used == (0, 1, 2)][0]
    assert np.degrees(np.max(np.abs(joint.P[:3] - P[:3]))) > 2.0 or abs(joint.tz - tz) > 0.01


def test_chromosome_and_bad_input(model, rig):
    lms, *_ = _truth(model, rig, 0.0, seed=9)
    r = multiview_start(model, list(lms), rig.cameras)
    x = r.x()
    assert x.shape == (model.n_params + 7,) and x[-1] == r.tz
    assert r.x(depth=False).shape == (model.n_params + 6,)
    with pytest.raises(DataError, match="no camera has face landmarks"):
        multiview_start(model, [None, None, None], rig.cameras)
    with pytest.raises(DataError, match=r"\(68, 2\)"):
        multiview_start(model, [lms[0][:60], None, None], rig.cameras)
    with pytest.raises(DataError, match="3 cameras"):
        multiview_start(model, [lms[0]], rig.cameras)


def test_slanted_views_relative_yaw_and_refit(model, rig):
    """relative_yaws: 0 for a camera the face looks at, the rig's angle for its neighbours (opposite
    signs); with the slant refit on, a known pose is still recovered from all three cameras."""
    from dataclasses import replace as dc_replace

    from facecast.locate.multiview import MultiViewSettings, relative_yaws

    lms, C, P, tz, world = _truth(model, rig, 50.0, seed=7)
    centre = np.array([[np.linalg.norm(c.center[:2]) for c in rig.cameras]]).argmin()
    front = P.copy()
    front[:3] = 0.0
    yaws = relative_yaws(front, tz, rig.cameras)
    assert abs(yaws[centre]) < 2.0  # the face sits a little off the centre camera's axis
    others = np.delete(yaws, centre)
    assert np.allclose(np.abs(others), 25.0, atol=3.0) and others[0] * others[1] < 0
    assert abs(abs(relative_yaws(P, tz, rig.cameras)[centre]) - 50.0) < 3.0
    r = multiview_start(model, list(lms), rig.cameras, dc_replace(MultiViewSettings(), slant_gain=1.0))
    _check_pose(model, r, P, tz, world)
    assert r.cameras_used == (0, 1, 2)


def _same_start(a, b):
    """Two multi-view starts equal up to rounding: cameras, pose, depth, appearance, landmarks, costs."""
    assert a.cameras_used == b.cameras_used and a.dropped == b.dropped
    np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-9)
    assert abs(a.tz - b.tz) < 1e-9
    np.testing.assert_allclose(a.C, b.C, rtol=0, atol=1e-8)
    np.testing.assert_allclose(a.landmarks, b.landmarks, rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.errors, b.errors, rtol=1e-8, atol=1e-9)
    assert abs(a.prior_cost - b.prior_cost) <= 1e-8 * max(a.prior_cost, 1.0)


@pytest.mark.parametrize("case", ["turned", "missing", "wrong", "one", "slanted", "mirrored"])
def test_the_compiled_solver_gives_the_scipy_start(model, rig, case):
    """The default compiled least squares against scipy's (``solver="scipy"``), the same algorithm: the
    same start up to rounding, alternatives included, on starts that drop a camera, miss one, fit one
    alone, refit slanted views and start on the wrong side of the face."""
    from dataclasses import replace as dc_replace

    from facecast.locate.multiview import MultiViewSettings

    yaw = {"turned": 62.0, "missing": 20.0, "wrong": -25.0, "one": -40.0, "slanted": 50.0, "mirrored": -5.0}
    lms, *_ = _truth(model, rig, yaw[case], seed=11 + len(case), noise_px=1.5)
    given = list(lms)
    settings = MultiViewSettings()
    if case == "missing":
        given[0] = None
    elif case == "wrong":
        given[2] = lms[2][::-1] + np.array([35.0, -12.0])
    elif case == "one":
        given = [None, lms[1], None]
    elif case == "slanted":
        settings = dc_replace(settings, slant_gain=1.0)
    elif case == "mirrored":
        given = [lm[::-1] for lm in lms]  # points in reverse order: a poor fit from every yaw
    assert settings.solver == "numba"
    fast = multiview_start(model, given, rig.cameras, settings)
    ref = multiview_start(model, given, rig.cameras, dc_replace(settings, solver="scipy"))
    _same_start(fast, ref)
    assert len(fast.alternatives) == len(ref.alternatives)
    for a, b in zip(fast.alternatives, ref.alternatives, strict=True):
        _same_start(a, b)
    if case == "wrong":
        assert fast.dropped == (2,)


def test_an_unknown_solver_is_refused():
    from facecast.errors import UsageError
    from facecast.locate.multiview import MultiViewSettings

    with pytest.raises(UsageError, match="solver"):
        MultiViewSettings(solver="lm")


def test_a_tie_between_different_poses_takes_scipys_choice(model, rig, monkeypatch):
    """ambiguous_start: starts that reached one minimum from two sides (poses within 1e-4, costs equal to
    rounding) are not a tie; two poses apart (e.g. one rotation in two Euler forms) of the same cost are,
    and then the compiled solver's start is scipy's, bit for bit."""
    from facecast.locate import multiview
    from facecast.locate.multiview import MultiViewSettings, ambiguous_start

    x = np.array([0.1, 1.4875, -0.8, 0.05, -0.02, 0.04, 0.03])
    near = x + 3e-5
    euler = x + np.array([np.pi, np.pi - 2 * x[1], np.pi, 0, 0, 0, 0])
    assert not ambiguous_start([(x, 10.0), (near, 10.0 + 1e-12)], x, 10.0)
    assert ambiguous_start([(x, 10.0), (euler, 10.0 + 1e-12)], x, 10.0)
    assert not ambiguous_start([(x, 10.0), (euler, 10.0 + 1e-5)], x, 10.0)
    lms, *_ = _truth(model, rig, 70.0, seed=5)
    ref = multiview_start(model, list(lms), rig.cameras, MultiViewSettings(solver="scipy"))
    monkeypatch.setattr(multiview, "ambiguous_start", lambda *a, **k: True)
    tied = multiview_start(model, list(lms), rig.cameras)
    for a, b in ((tied.P, ref.P), (tied.C, ref.C), (tied.landmarks, ref.landmarks)):
        np.testing.assert_array_equal(a, b)
    assert tied.tz == ref.tz
