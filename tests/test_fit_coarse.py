"""The coarse stereo start, the shading-plane (detrended) objective and a generic fit from the coarse start
on frames whose head turns about the neck."""

from dataclasses import replace

import numpy as np
import pytest

from facecast import metrics
from facecast.errors import UsageError
from facecast.fit import coarse, fitter
from facecast.fit import objective as ob
from facecast.fit.fitter import FitSettings
from facecast.geometry import Camera
from facecast.testing.scenes import render_instance


def _shifted(cam, tz):
    """The camera seeing the world moved by tz along z: what it sees of X is X + [0, 0, tz]."""
    return Camera(K=cam.K, R=cam.R, t=cam.t + cam.R @ np.array([0.0, 0.0, tz]), width=cam.width,
                  height=cam.height)


def _turned_frame(model, rig, yaw_deg, pivot_xy, seed):
    """A model instance whose head turns about a pivot on z = 0: x (n_C + 7,) and the frame."""
    rng = np.random.default_rng(seed)
    C = model.sample_params(rng, 1, 0.5)[0]
    yaw = np.radians(yaw_deg)
    c = np.array([pivot_xy[0], pivot_xy[1], 0.0]) + coarse.face_offset(yaw)
    P = np.array([0.04, yaw, -0.03, c[0], c[1], 1.0])
    frame = render_instance(model, C, P, [_shifted(cam, c[2]) for cam in rig.cameras], rng)
    return np.concatenate([C, P, [c[2]]]), frame


@pytest.mark.parametrize("yaw_deg,pivot", [(-60.0, (0.01, -0.01)), (0.0, (-0.02, 0.005)),
                                           (45.0, (0.0, 0.02))])
def test_coarse_search_finds_yaw_and_position(model, tables, rig, yaw_deg, pivot):
    x, frame = _turned_frame(model, rig, yaw_deg, pivot, 1)
    stereo = [rig.cameras[0], rig.cameras[2]]
    found = coarse.coarse_search(model, tables, [frame.images[0], frame.images[2]], stereo)
    n_c = tables.n_params
    assert abs(found.yaw - x[n_c + 1]) <= np.radians(16.0), np.degrees(found.yaw)
    centroid = x[n_c + 3:n_c + 5]
    assert np.hypot(*(np.array(found.centroid[:2]) - centroid)) < 0.012, found.centroid
    assert found.pose[1] == found.yaw and len(found.pose) == 7


def test_coarse_search_is_deterministic_and_checks_inputs(model, tables, rig):
    _, frame = _turned_frame(model, rig, 20.0, (0.0, 0.0), 2)
    imgs = [frame.images[0], frame.images[2]]
    stereo = [rig.cameras[0], rig.cameras[2]]
    a = coarse.coarse_search(model, tables, imgs, stereo)
    b = coarse.coarse_search(model, tables, imgs, stereo)
    assert a == b
    with pytest.raises(UsageError):
        coarse.coarse_search(model, tables, imgs[:1], stereo)


def test_generic_fit_from_the_coarse_start_converges(model, tables, rig):
    x, frame = _turned_frame(model, rig, 50.0, (0.01, 0.0), 3)
    stereo = [rig.cameras[0], rig.cameras[2]]
    res = fitter.fit_frame(model, [frame.images[0], frame.images[2]], stereo, rng=np.random.default_rng(0),
                           settings=FitSettings(budget_warps=3200), tables=tables)
    assert res.depth_gene and res.warps <= 3200 + 2
    centre = fitter.project_result(tables, res, rig.cameras[1])
    assert metrics.gte(centre, frame.landmarks[1])[0] < 0.1
    assert abs(res.P[1] - x[tables.n_params + 1]) < np.radians(10.0)
    # the uniform box start over the same budget does not get there (the reason for the coarse start)
    box = fitter.fit_frame(model, [frame.images[0], frame.images[2]], stereo, rng=np.random.default_rng(0),
                           settings=FitSettings(budget_warps=3200, init="box", depth=True), tables=tables)
    assert metrics.gte(fitter.project_result(tables, box, rig.cameras[1]), frame.landmarks[1])[0] > \
        metrics.gte(centre, frame.landmarks[1])[0]
    with pytest.raises(UsageError):
        FitSettings(init="x")


def _moments(g, m, sx, sy):
    w = np.ones_like(g)
    return np.array([[w.sum(), sx.sum(), sy.sum(), (sx * sx).sum(), (sx * sy).sum(), (sy * sy).sum(),
                      g.sum(), (g * sx).sum(), (g * sy).sum(), m.sum(), (m * sx).sum(), (m * sy).sum(),
                      (g * g).sum(), (m * m).sum(), (g * m).sum()]])


def test_detrended_error_ignores_a_shading_plane():
    rng = np.random.default_rng(4)
    n = 500
    sx, sy = rng.normal(size=n), rng.normal(size=n)
    m = rng.normal(size=n)
    g = 3.0 * m + 40.0 * sx - 25.0 * sy + 100.0  # the model's texture under a strong shading ramp
    mom = _moments(g, m, sx, sy)
    assert ob.moments_to_errors(mom, n, 0.15, detrend=True)[0] < 5e-3  # sqrt of rounding in 1 - corr
    plain = ob.moments_to_errors(mom, n, 0.15, detrend=False)[0]
    corr = np.corrcoef(g, m)[0, 1]
    assert plain == pytest.approx(np.sqrt(2.0 - 2.0 * corr), abs=1e-9) and plain > 0.5
    # a ramp alone correlates with nothing once detrended: the worst, not the best, score
    ramp = _moments(40.0 * sx - 25.0 * sy + rng.normal(size=n) * 1e-3, m, sx, sy)
    assert ob.moments_to_errors(ramp, n, 0.15, detrend=True)[0] > 1.2


@pytest.mark.parametrize("kernel", ["numba", "numpy"])
def test_plain_zscore_objective_still_matches_the_reference(model, tables, rig, kernel):
    x, frame = _turned_frame(model, rig, 20.0, (0.0, 0.0), 5)
    rng = np.random.default_rng(6)
    X = x + rng.normal(size=(12, x.size)) * np.concatenate([0.3 * model.c_std, [0.05] * 3, [0.005] * 2,
                                                            [0.03, 0.005]])
    for k in (0, 2):
        got, _ = ob.camera_errors(tables, frame.images[k], rig.cameras[k], X, kernel=kernel, detrend=False)
        ref = ob.reference_errors(model, frame.images[k], rig.cameras[k], X, detrend=False)
        np.testing.assert_allclose(got, ref, atol=1e-5)
        detr, _ = ob.camera_errors(tables, frame.images[k], rig.cameras[k], X, kernel=kernel)
        np.testing.assert_allclose(detr, ob.reference_errors(model, frame.images[k], rig.cameras[k], X),
                                   atol=1e-5)
        assert not np.allclose(got, detr)


def test_highpass_tables_filter_the_model_texture_exactly(model, tables):
    sigma = 3.0
    hp = fitter.highpass_tables(model, tables, sigma)
    C = model.sample_params(np.random.default_rng(7), 3, 1.0)
    got = ob.model_texture(hp, C)
    # the plain way: draw M(C) in the reference frame, subtract its masked Gaussian blur, read it back
    import cv2

    from facecast.aam.reference import texture_to_image

    mask = model.ref.mask.astype(np.float32)
    den = np.maximum(cv2.GaussianBlur(mask, (0, 0), sigma), 1e-6)
    xy = np.round(model.ref.pixel_xy).astype(int)
    for c, g in zip(C, got, strict=True):
        img = texture_to_image(model.texture(c), model.ref)
        want = (img - cv2.GaussianBlur(img * mask, (0, 0), sigma) / den)[xy[:, 1], xy[:, 0]][tables.order]
        np.testing.assert_allclose(g, want, atol=2e-4)
    assert not np.allclose(got, ob.model_texture(tables, C), atol=1e-2)
    assert hp.shape_mean is tables.shape_mean  # the geometry is untouched


def test_generic_fit_reports_the_plain_objective(model, tables, rig):
    x, frame = _turned_frame(model, rig, -30.0, (0.0, 0.01), 8)
    stereo = [rig.cameras[0], rig.cameras[2]]
    imgs = [frame.images[0], frame.images[2]]
    settings = FitSettings(budget_warps=1200)
    res = fitter.fit_frame(model, imgs, stereo, rng=np.random.default_rng(1), settings=settings,
                           tables=tables)
    plain = ob.evaluate(tables, res.x[None], imgs, stereo).F[0]
    np.testing.assert_allclose(res.errors, plain, atol=1e-9)
    off = fitter.fit_frame(model, imgs, stereo, rng=np.random.default_rng(1),
                           settings=replace(settings, highpass=None), tables=tables)
    assert not np.array_equal(res.x, off.x)


def test_coarse_yaw_first_search_agrees_with_the_exhaustive_one(model, tables, rig):
    x, frame = _turned_frame(model, rig, 30.0, (0.01, 0.0), 2)
    stereo = [rig.cameras[0], rig.cameras[2]]
    imgs = [frame.images[0], frame.images[2]]
    full = coarse.coarse_candidates(model, tables, imgs, stereo, n_best=3, keep_yaws=None)
    every = coarse.coarse_candidates(model, tables, imgs, stereo, n_best=3, keep_yaws=len(coarse.COARSE_YAWS))
    assert [f.pose for f in every] == [f.pose for f in full]
    quick = coarse.coarse_candidates(model, tables, imgs, stereo, n_best=1, keep_yaws=3)[0]
    assert quick.score <= full[0].score + 1e-12
    assert abs(quick.yaw - x[tables.n_params + 1]) <= np.radians(16.0)


def test_pivot_prior_weighs_against_heads_far_off_the_aim_axis(model, tables, rig):
    # a head whose pivot sits 6 cm off the axis: found without the prior, pulled towards the axis by a
    # prior far heavier than any correlation difference
    x, frame = _turned_frame(model, rig, 20.0, (0.06, 0.0), 2)
    stereo = [rig.cameras[0], rig.cameras[2]]
    images = [frame.images[0], frame.images[2]]

    def pivot_x(weight):
        found = coarse.coarse_search(model, tables, images, stereo, pivot_prior=weight)
        return found.centroid[0] - coarse.face_offset(found.yaw, found.pitch)[0]

    assert abs(pivot_x(0.0) - 0.06) < 0.015
    assert abs(pivot_x(50.0)) < 0.02
    assert coarse.PIVOT_PRIOR_WEIGHT * (0.06 / coarse.PIVOT_PRIOR_RADIUS) ** 2 < 0.1  # the default is soft
