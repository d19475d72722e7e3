"""fit_frame with init="landmarks": the multi-view start from per-camera landmarks, then MOAAM."""

import numpy as np
import pytest

from facecast import metrics
from facecast.errors import UsageError
from facecast.fit import start
from facecast.fit.coarse import face_offset
from facecast.fit.fitter import FitSettings, fit_frame, project_result
from facecast.geometry import Camera
from facecast.locate.multiview import multiview_start
from facecast.testing.scenes import render_instance

BUDGET = 1200


def _scene(model, rig, yaw_deg, seed, noise_px=1.5, pivot=False):
    """A model instance drawn into the rig, and its landmarks with noise. pivot: the face in front of a
    neck on the plane z = 0 (the multi-view start's depth prior), else at z = 0 itself."""
    rng = np.random.default_rng(seed)
    C = model.sample_params(rng, 1, 0.6)[0]
    P = np.array([0.05, np.radians(yaw_deg), -0.03, 0.01, -0.008, 1.03])
    cams = rig.cameras
    if pivot:  # render with the world moved by the face's depth instead of a 7th pose gene
        tz = face_offset(P[1], P[0])[2]
        cams = [Camera(K=k.K, R=k.R, t=k.t + k.R @ np.array([0.0, 0.0, tz]), width=k.width, height=k.height)
                for k in rig.cameras]
    frame = render_instance(model, C, P, cams, rng)
    noisy = frame.landmarks + rng.normal(0.0, noise_px, frame.landmarks.shape)
    return frame, noisy


@pytest.mark.parametrize("yaw,seed", [(10.0, 3), (-40.0, 4), (55.0, 5)])
def test_landmarks_start_lands_near_the_truth(model, tables, rig, yaw, seed):
    frame, noisy = _scene(model, rig, yaw, seed)
    pair = [rig.cameras[0], rig.cameras[2]]
    res = fit_frame(model, [frame.images[0], frame.images[2]], pair, rng=np.random.default_rng(0),
                    settings=FitSettings(init="landmarks", budget_warps=BUDGET), tables=tables,
                    landmarks=[noisy[0], noisy[2]])
    gm, _ = metrics.gte(project_result(tables, res, rig.cameras[1]), frame.landmarks[1])
    assert gm < 0.03  # judged in the centre camera, which the fit never saw
    assert abs(np.degrees(res.P[1]) - yaw) < 3.0 and res.depth_gene
    assert res.warps <= BUDGET + 2  # + the final scoring


def test_a_wrong_camera_is_resolved_on_the_images(model, tables, rig):
    """Two cameras that disagree cannot be told apart from their points alone; the search objective
    decides between the multi-view start's candidates (one camera each: depth from the pivot prior)."""
    frame, noisy = _scene(model, rig, -15.0, 6, pivot=True)
    given = [noisy[0] + np.array([45.0, 25.0]), noisy[2]]  # the left camera's points are wrong
    pair = [rig.cameras[0], rig.cameras[2]]
    images = [frame.images[0], frame.images[2]]
    geometric = multiview_start(model, given, pair)
    assert geometric.cameras_used == (0,)  # the points alone (prior cost) keep the wrong camera
    hp = start.landmarks_start(model, given, pair, c_sigmas=0.5, search_tables=tables,
                               search_images=[im.astype(np.float32) for im in images], min_visible=0.15,
                               kernel="numba", detrend=True)
    assert hp.warps > 0  # the candidates were scored
    right = [a for a in geometric.alternatives if a.cameras_used == (1,)][0]
    np.testing.assert_allclose(hp.seed[-7:], right.x()[-7:], atol=1e-9)
    res = fit_frame(model, images, pair, rng=np.random.default_rng(1),
                    settings=FitSettings(init="landmarks", budget_warps=BUDGET), tables=tables,
                    landmarks=given)
    gm, _ = metrics.gte(project_result(tables, res, rig.cameras[1]), frame.landmarks[1])
    assert gm < 0.05


def test_no_face_anywhere_falls_back_to_the_coarse_start(model, tables, rig):
    frame, _ = _scene(model, rig, 0.0, 7)
    images, pair = [frame.images[0], frame.images[2]], [rig.cameras[0], rig.cameras[2]]
    a = fit_frame(model, images, pair, rng=np.random.default_rng(2), tables=tables,
                  settings=FitSettings(init="landmarks", budget_warps=400), landmarks=[None, None])
    b = fit_frame(model, images, pair, rng=np.random.default_rng(2), tables=tables,
                  settings=FitSettings(init="coarse", budget_warps=400))
    np.testing.assert_array_equal(a.x, b.x)


def test_landmarks_and_init_must_go_together(model, tables, rig):
    frame, noisy = _scene(model, rig, 0.0, 8)
    with pytest.raises(UsageError, match="needs landmarks="):
        fit_frame(model, [frame.images[1]], [rig.cameras[1]], rng=np.random.default_rng(0), tables=tables,
                  settings=FitSettings(init="landmarks", budget_warps=200))
    with pytest.raises(UsageError, match="needs init 'landmarks'"):
        fit_frame(model, [frame.images[1]], [rig.cameras[1]], rng=np.random.default_rng(0), tables=tables,
                  settings=FitSettings(budget_warps=200), landmarks=[noisy[1]])
    with pytest.raises(UsageError, match="per camera"):
        fit_frame(model, [frame.images[1]], [rig.cameras[1]], rng=np.random.default_rng(0), tables=tables,
                  settings=FitSettings(init="landmarks", budget_warps=200), landmarks=[noisy[1], None])


def test_a_lost_track_restarts_from_the_localiser(model, tables, rig):
    from dataclasses import replace

    from facecast.fit.tracker import TrackSettings, track_frame

    frame, noisy = _scene(model, rig, 20.0, 9)
    images, pair = [frame.images[0], frame.images[2]], [rig.cameras[0], rig.cameras[2]]
    calls = []

    def locate():
        calls.append(1)
        return [noisy[0], noisy[2]]

    far = fit_frame(model, images, pair, rng=np.random.default_rng(3), tables=tables,
                    settings=FitSettings(init="landmarks", budget_warps=200),
                    landmarks=[noisy[0] + 60.0, noisy[2] + 60.0])  # a prior well away from the face
    settings = TrackSettings(generic_init="landmarks", generic_budget=BUDGET, lost_error=0.3)
    res = track_frame(model, images, pair, replace(far, P=far.P + np.array([0, 0.5, 0, 0.05, 0, 0])),
                      rng=np.random.default_rng(4), settings=settings, tables=tables, locate=locate)
    assert res.reinitialised and calls == [1]
    gm, _ = metrics.gte(project_result(tables, res, rig.cameras[1]), frame.landmarks[1])
    assert gm < 0.03
    # a track that is not lost never asks the localiser
    again = track_frame(model, images, pair, res, rng=np.random.default_rng(5),
                        settings=replace(settings, lost_error=10.0), tables=tables, locate=locate)
    assert not again.reinitialised and calls == [1]


class _KnownPoints:
    """A localiser seam for the test: gives the points it was made with, image by image."""

    name = "known"

    def __init__(self, points):
        self.points = list(points)

    def locate(self, image):
        from facecast.locate.base import Face

        p = self.points.pop(0)
        return [] if p is None else [Face(np.array([0.0, 0.0, 1.0, 1.0]), p, 1.0, self.name)]


def test_enrolment_localises_from_the_landmarks(model, rig):
    from enroll.gamer import StereoCapture, localise

    frame, noisy = _scene(model, rig, -25.0, 10, pivot=True)
    rgb = tuple(np.repeat(frame.images[k][..., None], 3, axis=2) for k in (0, 2))
    cap = StereoCapture(images=rgb, cameras=(rig.cameras[0], rig.cameras[2]))
    known = _KnownPoints([noisy[0], noisy[2]])
    loc = localise(model, cap, np.random.default_rng(0), budget_warps=BUDGET, init="landmarks",
                   localiser=known)
    assert known.points == []  # asked once per camera
    err = np.linalg.norm(loc.landmarks2d - frame.landmarks[[0, 2]], axis=-1).mean()
    assert err < 2.0 and loc.world.shape == (68, 3)
