"""Tracked fits that keep both cameras on a turned face (TrackSettings.two_camera_deg), and how such a
track is judged lost (track_error): on the camera the face turns to, as a switched fit would be."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from facecast.errors import UsageError
from facecast.fit.fitter import FitResult
from facecast.fit.switch import camera_yaw
from facecast.fit.tracker import TrackSettings, is_lost, judged_error, track_error, track_frame


def _result(yaw_deg: float, errors, used) -> FitResult:
    P = np.array([0.0, np.radians(yaw_deg), 0.0, 0.0, 0.0, 1.0])
    n = len(errors)
    return FitResult(C=np.zeros(3), P=P, landmarks=np.zeros((n, 68, 2)), visible=np.ones((n, 68), bool),
                     errors=np.asarray(errors, dtype=np.float64), mode="moaam", region="R1",
                     cameras_used=tuple(used), warps=0, generations=0, seconds=0.0)


def _stereo():
    from enroll.enrolment import stereo_cameras

    return list(stereo_cameras())


def test_a_turned_two_camera_fit_is_judged_on_the_camera_it_turns_to():
    cams = _stereo()
    near = int(np.argmax([camera_yaw(c) for c in cams]))  # the camera a face turned to +x looks into
    far = 1 - near
    errors = np.zeros(2)
    errors[near], errors[far] = 0.6, 1.0
    kept = _result(40.0, errors, (0, 1))
    assert kept.error == pytest.approx(0.8)
    assert track_error(kept, cams) == pytest.approx(0.6)
    settings = TrackSettings(two_camera_deg=90.0)
    assert not is_lost(kept, cams, settings)
    assert is_lost(kept, cams, TrackSettings())  # the paper's switch judges by the mean, 0.8, as before
    # Frontal, both cameras count; a switched fit is judged on its own camera, as before.
    assert track_error(_result(5.0, errors, (0, 1)), cams) == pytest.approx(0.8)
    assert track_error(_result(40.0, errors, (far,)), cams) == pytest.approx(1.0)
    assert is_lost(_result(40.0, errors, (far,)), cams, settings)
    assert is_lost(_result(40.0, [np.nan, np.nan], (0, 1)), cams, settings)
    assert judged_error(kept, cams, TrackSettings()) == pytest.approx(0.8)


def _turned_frame(small_enrolment, yaw_deg: float, seed: int):
    from bench.enrol import sweep_pose
    from enroll.database import STUDIO_LIGHT
    from enroll.gamer import gray
    from facecast.geometry import PIVOT_BEHIND_FACE
    from facecast.studio.scene import Scene, render_view

    head, style = small_enrolment.gamer
    rng = np.random.default_rng(seed)
    w = np.zeros(len(style.scale))
    pivot = np.asarray(head.landmarks(w)).mean(axis=0) - [0.0, 0.0, PIVOT_BEHIND_FACE]
    R, t = sweep_pose(pivot, yaw_deg, rng)
    cams = _stereo()
    views = [render_view(head, w, R, t, cam, Scene(light=STUDIO_LIGHT, noise_sigma=1.0), rng) for cam in cams]
    return [gray(v.image) for v in views], cams, np.stack([v.landmarks2d for v in views])


def test_two_camera_deg_keeps_both_cameras_past_the_switch(small_enrolment):
    from facecast.fit.fitter import FitSettings, fit_frame
    from facecast.fit.objective import KernelTables

    model = small_enrolment.profile.gamer_model
    tables = KernelTables.from_model(model)
    images, cams, truth = _turned_frame(small_enrolment, 40.0, 3)
    prior = fit_frame(model, images, cams, rng=np.random.default_rng(0), tables=tables,
                      settings=FitSettings(init="landmarks", depth=True, budget_warps=300, pop_size=20),
                      landmarks=list(truth))
    assert abs(np.degrees(prior.P[1])) > 25.0  # past θ_th of the ±25° pair: the paper switches
    settings = TrackSettings(budget_warps=200, lost_error=np.inf)
    switched = track_frame(model, images, cams, prior, rng=np.random.default_rng(1), settings=settings,
                           tables=tables)
    assert len(switched.cameras_used) == 1
    kept = track_frame(model, images, cams, prior, rng=np.random.default_rng(1), tables=tables,
                       settings=TrackSettings(budget_warps=200, lost_error=np.inf, two_camera_deg=90.0))
    assert kept.cameras_used == (0, 1)
    # the camera the switch drops is held by the kept fit: its landmarks no further off than the switched
    # fit's, and the judged error is the near camera's
    far = 1 - switched.cameras_used[0]
    off = [float(np.mean(np.linalg.norm(r.landmarks[far] - truth[far], axis=1))) for r in (switched, kept)]
    assert off[1] <= off[0]
    assert track_error(kept, cams) == pytest.approx(kept.errors[switched.cameras_used[0]])
    # below the prior's yaw the paper's switch applies again
    narrow = track_frame(model, images, cams, prior, rng=np.random.default_rng(1), tables=tables,
                         settings=TrackSettings(budget_warps=200, lost_error=np.inf, two_camera_deg=20.0))
    assert len(narrow.cameras_used) == 1
    with pytest.raises(UsageError, match="two_camera_deg"):
        TrackSettings(two_camera_deg=-1.0)
    with pytest.raises(UsageError, match="two_camera_deg"):
        TrackSettings(two_camera_deg=float("nan"))


def test_a_lost_result_seeds_the_next_frame_only_with_lost_prior():
    from facecast.fit.tracker import next_prior

    cams = _stereo()
    lost = _result(5.0, [1.0, 1.1], (0, 1))
    fine = _result(5.0, [0.5, 0.6], (0, 1))
    assert next_prior(lost, cams, TrackSettings()) is None  # the paper: the next frame starts from scratch
    assert next_prior(fine, cams, TrackSettings()) is fine
    keep = TrackSettings(lost_prior=True)
    assert next_prior(lost, cams, keep) is lost
    broken = replace(lost, P=np.full(6, np.nan))
    assert next_prior(broken, cams, keep) is None  # nothing to search around


def test_generic_two_camera_keeps_the_restarts_on_both_cameras(small_enrolment):
    from facecast.fit.objective import KernelTables

    model = small_enrolment.profile.gamer_model
    tables = KernelTables.from_model(model)
    images, cams, truth = _turned_frame(small_enrolment, 45.0, 4)
    runs = {}
    for both in (False, True):
        settings = TrackSettings(generic_budget=600, two_camera_deg=90.0, generic_two_camera=both,
                                 generic_init="landmarks")
        runs[both] = track_frame(model, images, cams, None, rng=np.random.default_rng(2), settings=settings,
                                 tables=tables, depth=True, locate=lambda: list(truth))
    assert len(runs[False].cameras_used) == 1  # the paper's switch: the near camera alone
    assert runs[True].cameras_used == (0, 1)
    with pytest.raises(UsageError, match="generic_two_camera"):
        TrackSettings(generic_two_camera=True)
