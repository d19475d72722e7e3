"""Fitting synthetic frames: MOAAM, SOAAM, tracking, the search box, the settings and determinism."""

from dataclasses import replace

import numpy as np
import pytest

from facecast import metrics
from facecast.errors import UsageError
from facecast.fit import fitter, start, tracker
from facecast.fit.fitter import FitSettings
from facecast.testing.scenes import render_instance


def _frame(model, rig, yaw_deg, seed):
    rng = np.random.default_rng(seed)
    C = model.sample_params(rng, 1, 0.6)[0]
    P = np.array([0.05, np.radians(yaw_deg), -0.03, 0.01, -0.008, 1.03])
    return render_instance(model, C, P, rig.cameras, rng)


def test_locate_face_and_search_box_contain_the_truth(model, rig):
    frame = _frame(model, rig, 10.0, 3)
    cam = rig.cameras[1]
    found = start.locate_face(model, frame.images[1], cam)
    assert np.hypot(found.xy[0] - frame.P[3], found.xy[1] - frame.P[4]) < 0.015
    for box in (start.search_box(model, rig.cameras, frame.images),
                start.search_box(model, rig.cameras, frame.images, use_detector=False)):
        x = np.concatenate([frame.C, frame.P])
        assert np.all(box.low <= x) and np.all(x <= box.high)
    xy = cam.pixel_to_plane(cam.project(np.array([[0.03, -0.02, 0.0]]))[0])
    np.testing.assert_allclose(xy, [[0.03, -0.02]], atol=1e-9)


def _turned(model, rig, yaw_deg, xy, seed):
    """A frame whose head turns about the neck (the coarse start's depth prior): the face centroid in
    front of a pivot on z = 0. Returns (frame, centroid (3,))."""
    from facecast.fit.coarse import face_offset
    from facecast.geometry import Camera

    yaw = np.radians(yaw_deg)
    c = np.array([xy[0], xy[1], 0.0]) + face_offset(yaw)
    moved = [Camera(K=k.K, R=k.R, t=k.t + k.R @ np.array([0.0, 0.0, c[2]]), width=k.width, height=k.height)
             for k in rig.cameras]
    rng = np.random.default_rng(seed)
    P = np.array([0.05, yaw, -0.03, c[0], c[1], 1.03])
    return render_instance(model, model.sample_params(rng, 1, 0.6)[0], P, moved, rng), c


def test_moaam_stereo_fit_converges_to_truth(model, tables, rig):
    frame, c = _turned(model, rig, 15.0, (0.01, -0.008), 4)
    stereo = [rig.cameras[0], rig.cameras[2]]
    res = fitter.fit_frame(model, [frame.images[0], frame.images[2]], stereo, rng=np.random.default_rng(0),
                           settings=FitSettings(budget_warps=3200), tables=tables)
    assert res.mode == "moaam" and res.warps <= 3200 + 2
    g_mean, g_max = metrics.gte(res.landmarks, frame.landmarks[[0, 2]])
    assert np.all(g_mean < 0.1) and np.all(g_max < 0.2), (g_mean, g_max)
    assert abs(res.P[1] - frame.P[1]) < np.radians(6.0) and abs(res.tz - c[2]) < 0.02
    # the result projected into the centre camera (the paper's comparison)
    centre = fitter.project_result(tables, res, rig.cameras[1])
    assert metrics.gte(centre, frame.landmarks[1])[0] < 0.1
    assert res.landmarks.shape == (2, 68, 2) and res.visible.shape == (2, 68) and res.visible.any()


def test_soaam_single_camera_fit_converges(model, tables, rig):
    frame = _frame(model, rig, -5.0, 5)
    res = fitter.fit_frame(model, frame.images[1:2], rig.cameras[1:2], rng=np.random.default_rng(1),
                           settings=FitSettings(mode="soaam", budget_warps=1600), tables=tables)
    assert res.mode == "soaam" and res.region == "R1" and res.cameras_used == (0,)
    assert metrics.gte(res.landmarks[0], frame.landmarks[1])[0] < 0.1
    assert list(res.history) == sorted(res.history, reverse=True)  # elitist: never worse


def test_turned_face_switches_to_the_camera_it_faces(model, tables, rig):
    frame = _frame(model, rig, -55.0, 6)
    stereo = [rig.cameras[0], rig.cameras[2]]
    res = fitter.fit_frame(model, [frame.images[0], frame.images[2]], stereo, rng=np.random.default_rng(2),
                           settings=FitSettings(budget_warps=3200), tables=tables)
    assert res.region == "R2" and res.cameras_used == (0,)
    assert metrics.gte(res.landmarks[0], frame.landmarks[0])[0] < 0.15


def test_same_seed_same_fit_other_seed_differs(model, tables, rig):
    frame = _frame(model, rig, 0.0, 7)
    stereo = [rig.cameras[0], rig.cameras[2]]
    imgs = [frame.images[0], frame.images[2]]
    settings = FitSettings(budget_warps=600, pop_size=50)
    a, b, c = (fitter.fit_frame(model, imgs, stereo, rng=np.random.default_rng(s), settings=settings,
                                tables=tables) for s in (9, 9, 10))
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.errors, b.errors)
    assert not np.array_equal(a.x, c.x)


def test_tracking_follows_a_small_motion_with_a_small_budget(model, tables, rig):
    stereo = [rig.cameras[0], rig.cameras[2]]
    first = _frame(model, rig, 5.0, 8)
    prior = fitter.fit_frame(model, [first.images[0], first.images[2]], stereo, rng=np.random.default_rng(3),
                             settings=FitSettings(budget_warps=3200, init="box"), tables=tables)
    rng = np.random.default_rng(8)
    P2 = first.P + np.array([0.02, np.radians(4.0), 0.0, 0.004, -0.003, 0.0])
    second = render_instance(model, first.C, P2, rig.cameras, rng)
    res = tracker.track_frame(model, [second.images[0], second.images[2]], stereo, prior,
                              rng=np.random.default_rng(4), tables=tables)
    assert not res.reinitialised
    track = tracker.TrackSettings()
    polish = track.refine_iter * (2 * prior.x.size + 1) * len(stereo) + 2  # refine_local's warps at most
    assert res.warps <= track.budget_warps + 2 + polish
    assert np.all(metrics.gte(res.landmarks, second.landmarks[[0, 2]])[0] < 0.1)


def test_tracker_reinitialises_when_lost(model, tables, rig):
    stereo = [rig.cameras[0], rig.cameras[2]]
    frame, c = _turned(model, rig, 0.0, (0.0, 0.0), 9)
    imgs = [frame.images[0], frame.images[2]]
    far = np.concatenate([frame.C, frame.P + np.array([0, 0, 0, 0.06, 0.05, 0]), [c[2]]])
    lost = fitter.fit_frame(model, imgs, stereo, rng=np.random.default_rng(5),
                            settings=FitSettings(budget_warps=200, pop_size=50),
                            box=start.SearchBox(far - 1e-3, far + 1e-3), tables=tables)
    assert lost.error > tracker.TrackSettings().lost_error
    settings = tracker.TrackSettings(budget_warps=400, pop_size=40, generic_budget=2000)
    res = tracker.track_frame(model, imgs, stereo, lost, rng=np.random.default_rng(6), settings=settings,
                              tables=tables)
    assert res.reinitialised and res.warps > 2000
    assert np.all(metrics.gte(res.landmarks, frame.landmarks[[0, 2]])[0] < 0.15)


def test_refinement_never_makes_it_worse(model, tables, rig):
    frame = _frame(model, rig, 10.0, 10)
    settings = FitSettings(mode="soaam", budget_warps=600, pop_size=50)
    plain = fitter.fit_frame(model, frame.images[1:2], rig.cameras[1:2], rng=np.random.default_rng(7),
                             settings=settings, tables=tables)
    refined = fitter.fit_frame(model, frame.images[1:2], rig.cameras[1:2], rng=np.random.default_rng(7),
                               settings=replace(settings, refine=True), tables=tables)
    assert refined.errors[0] <= plain.errors[0] + 1e-12
    assert refined.warps > plain.warps


def test_bad_arguments_raise(model, tables, rig):
    frame = _frame(model, rig, 0.0, 11)
    with pytest.raises(UsageError):
        fitter.fit_frame(model, frame.images[:1], rig.cameras[:2], rng=np.random.default_rng(0),
                         tables=tables)
    with pytest.raises(UsageError, match="search box has"):
        fitter.fit_frame(model, frame.images[:1], rig.cameras[:1], rng=np.random.default_rng(0),
                         box=start.SearchBox(np.zeros(3), np.ones(3)), tables=tables)
    with pytest.raises(UsageError, match="budget of 200 warps"):  # 100 per camera, pop_size 300
        fitter.fit_frame(model, frame.images[:2], rig.cameras[:2], rng=np.random.default_rng(0),
                         settings=FitSettings(warps_per_camera=100, pop_size=300), tables=tables)


@pytest.mark.parametrize("bad,match", [
    (dict(mode="x"), "mode must be one of"),
    (dict(init="x"), "init must be one of"),
    (dict(init="landmark"), "init must be one of"),
    (dict(kernel="x"), "kernel must be one of"),
    (dict(budget_warps=10), "budget of 10 warps cannot evaluate one population of 100"),
    (dict(budget_warps=30, pop_size=40), "budget of 30 warps"),
    (dict(pop_size=1), "population size"),
    (dict(pixel_step=0), "pixel step"),
    (dict(highpass="x"), "highpass"),
    (dict(highpass=0.0), "highpass"),
])
def test_fit_settings_reject_bad_values(bad, match):
    with pytest.raises(UsageError, match=match):
        FitSettings(**bad)
    with pytest.raises(UsageError, match=match):
        replace(FitSettings(), **bad)


def test_fit_settings_defaults_and_variations():
    s = FitSettings()
    assert (s.mode, s.init, s.budget_warps, s.pop_size, s.highpass, s.pixel_step) == \
        ("moaam", "coarse", None, 100, "auto", 1)
    for ok in (dict(mode="soaam"), dict(init="box"), dict(budget_warps=100), dict(highpass=None),
               dict(highpass=3), dict(kernel="numpy"), dict(pixel_step=2)):
        t = replace(s, **ok)
        assert all(getattr(t, k) == v for k, v in ok.items())
    assert FitSettings(mode="soaam") == replace(s, mode="soaam") and hash(s) == hash(FitSettings())

