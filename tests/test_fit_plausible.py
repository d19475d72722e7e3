"""The plausibility check of generic fits: mirror flips and over-turned solutions are rejected, the truth
stands; the re-posings keep the face where it is."""

import numpy as np
import pytest

from facecast.errors import UsageError
from facecast.fit import plausible
from facecast.fit.objective import geometry
from facecast.studio.rig import make_rig
from facecast.testing.scenes import render_instance


@pytest.fixture(scope="module")
def stereo():
    rig = make_rig(3, angle_deg=25.0)
    return [rig.cameras[0], rig.cameras[2]]


def _truth(model, cameras, yaw_deg, seed):
    rng = np.random.default_rng(seed)
    C = model.sample_params(rng, 1, 0.5)[0]
    P = np.array([0.04, np.radians(yaw_deg), -0.03, 0.008, -0.006, 1.02])
    frame = render_instance(model, C, P, cameras, rng)
    return frame, np.concatenate([C, P])


def test_mirror_keeps_the_centroid_and_negates_yaw_and_roll(tables):
    x = np.concatenate([np.zeros(tables.n_params), [0.1, 0.5, -0.2, 0.01, 0.02, 1.1, 0.03]])
    m = plausible.mirrored(tables, x)[0]
    np.testing.assert_allclose(m[tables.n_params:tables.n_params + 3], [0.1, -0.5, 0.2])
    from facecast.fit.objective import pose_points, split

    def centroid(v):
        C, P = split(v[None], tables.n_params)
        shapes = tables.shape_mean + np.tensordot(C, tables.shape_basis, axes=1)
        return pose_points(shapes, P)[0].mean(axis=0)

    np.testing.assert_allclose(centroid(m), centroid(x), atol=1e-12)
    np.testing.assert_allclose(plausible.mirrored(tables, m)[0], x, atol=1e-12)  # twice: the identity
    t = plausible.turned(tables, x, 0.3)[0]
    assert t[tables.n_params + 1] == pytest.approx(0.8)
    np.testing.assert_allclose(centroid(t), centroid(x), atol=1e-12)


@pytest.mark.parametrize("yaw_deg", [35.0, -50.0])
def test_check_rejects_a_mirrored_truth_and_accepts_the_truth(model, tables, stereo, yaw_deg):
    frame, x = _truth(model, stereo, yaw_deg, seed=int(abs(yaw_deg)))
    ok = plausible.check_solution(tables, x, frame.images, stereo)
    assert ok.ok and ok.reason == "" and ok.warps == 2 * (1 + 3)
    np.testing.assert_array_equal(ok.x, x)
    flipped = plausible.mirrored(tables, x)[0]
    lm_true, _ = geometry(tables, x[None], stereo[0])
    lm_flip, _ = geometry(tables, flipped[None], stereo[0])
    assert np.linalg.norm(lm_true.mean(axis=1) - lm_flip.mean(axis=1)) < 8.0  # the same place in the image
    bad = plausible.check_solution(tables, flipped, frame.images, stereo)
    assert not bad.ok and bad.reason == "mirror"
    np.testing.assert_allclose(bad.x, x, atol=1e-9)  # the flip of the flip: the truth again


def test_check_rejects_an_over_turned_solution(model, tables, stereo):
    frame, x = _truth(model, stereo, 30.0, seed=7)
    over = plausible.turned(tables, x, np.radians(40.0))[0]  # 70 degrees instead of 30
    v = plausible.check_solution(tables, over, frame.images, stereo)
    assert not v.ok and v.reason == "over-turned"
    assert abs(v.x[tables.n_params + 1] - x[tables.n_params + 1]) < abs(over[tables.n_params + 1]
                                                                         - x[tables.n_params + 1])
    with pytest.raises(UsageError):
        plausible.CheckSettings(turn_back_deg=(0.0,))


def test_a_mirrored_start_moves_to_the_truth_and_the_fit_counts_the_warps(model, tables, stereo):
    from dataclasses import replace

    from facecast.fit import fitter, start

    frame, x = _truth(model, stereo, -45.0, seed=11)
    x7 = np.append(x, 0.0)  # the depth gene, as the coarse and landmarks starts have it
    whole = start.search_box(model, stereo, None, use_detector=False, depth=True)
    half = np.concatenate([3.0 * np.asarray(model.c_std), start.COARSE_BOX])
    sigma = np.concatenate([0.3 * np.asarray(model.c_std), start.COARSE_SEED])

    def begin(seed):
        box = whole.around(seed, half)
        return start.Start(box=box, seed=np.clip(seed, box.low, box.high), seed_sigma=sigma, half_width=half)

    images = [im.astype(np.float32) for im in frame.images]
    kw = dict(search_tables=tables, min_visible=0.15, kernel="numba", detrend=True)
    flipped = plausible.mirrored(tables, x7)[0]
    moved, reason = start.checked_start(model, begin(flipped), images, stereo, np.random.default_rng(0), **kw)
    assert reason == "mirror" and moved.warps > 0
    assert abs(moved.seed[tables.n_params + 1] - x7[tables.n_params + 1]) < np.radians(15.0)
    kept, reason = start.checked_start(model, begin(x7), images, stereo, np.random.default_rng(0), **kw)
    assert reason == ""
    np.testing.assert_array_equal(kept.seed, begin(x7).seed)
    settings = replace(fitter.FitSettings(budget_warps=1200, pop_size=40, depth=True), reject_flips=True)
    res = fitter.fit_frame(model, frame.images, stereo, rng=np.random.default_rng(1), settings=settings,
                           tables=tables)
    assert res.warps <= 1200 + 2 and res.check in plausible.REASONS and res.start_pose is not None
