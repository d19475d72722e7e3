"""The landmark anchor: a localiser's points as a soft term in a generic fit's objective."""

import numpy as np
import pytest

from facecast import metrics
from facecast.errors import UsageError
from facecast.fit.anchor import LandmarkAnchor, anchor_costs
from facecast.fit.fitter import FitSettings, fit_frame, project_result
from facecast.fit.objective import geometry
from facecast.fit.plausible import turned
from facecast.testing.scenes import render_instance

BUDGET = 600


def _truth(model, yaw_deg=30.0, seed=1):
    C = model.sample_params(np.random.default_rng(seed), 1, 0.6)[0]
    return np.concatenate([C, [0.05, np.radians(yaw_deg), -0.03, 0.01, -0.008, 1.03]])


def _turned_points_scene(model, tables, rig):
    """A face at 25 degrees drawn in cameras 0 and 2, and each camera's points of the pose 20 degrees
    further turned: (x, pair, frame, wrong, images, points)."""
    x = _truth(model, 25.0, 2)
    pair = [rig.cameras[0], rig.cameras[2]]
    n_c = model.n_params
    frame = render_instance(model, x[:n_c], x[n_c:], rig.cameras, np.random.default_rng(3))
    wrong = turned(tables, x[None], np.radians(20.0))[0]
    points = [geometry(tables, wrong[None], cam)[0][0] for cam in pair]
    return x, pair, frame, wrong, [frame.images[0], frame.images[2]], points


def test_the_cost_is_least_at_the_points_and_grows_away_from_them(model, tables, rig):
    x = _truth(model)
    pair = [rig.cameras[0], rig.cameras[2]]
    points = [geometry(tables, x[None], cam)[0][0] for cam in pair]
    anchor = LandmarkAnchor.from_landmarks(points)
    over = turned(tables, x[None], np.radians(20.0))
    X = np.vstack([x, over, over])
    X[2, -1] *= 1.1  # and larger
    cost = anchor_costs(tables, X, pair, anchor, (0, 1))
    assert cost.shape == (3, 2)
    np.testing.assert_allclose(cost[0], 0.0, atol=1e-9)
    assert np.all(cost[1] > 0.5) and np.all(cost[2] > cost[1])
    # a camera without landmarks adds nothing; the others are unchanged
    half = LandmarkAnchor.from_landmarks([points[0], None])
    assert half.cameras == (0,)
    only = anchor_costs(tables, X, pair, half, (0, 1))
    np.testing.assert_allclose(only[:, 1], 0.0)
    np.testing.assert_allclose(only[:, 0], cost[:, 0])
    # points the localiser did not find (NaN) do not count
    holes = points[0].copy()
    holes[30:40] = np.nan
    some = LandmarkAnchor.from_landmarks([holes, None])
    assert np.all(some.weights[0, 30:40] == 0) and some.scale[0] > 0
    with pytest.raises(UsageError, match="68, 2"):
        LandmarkAnchor.from_landmarks([points[0][:10]])


def test_the_weight_must_be_non_negative():
    with pytest.raises(UsageError, match="landmark_weight"):
        FitSettings(landmark_weight=-1.0)


def test_the_anchor_pulls_the_fit_to_the_points_and_repeats(model, tables, rig):
    """Points from a pose 20 degrees further turned than the face drawn: without the anchor the search
    follows the images back towards the truth, with a heavy anchor it stays with the points."""
    x, pair, frame, wrong, images, points = _turned_points_scene(model, tables, rig)

    def fit(weight, seed=0):
        settings = FitSettings(init="landmarks", budget_warps=BUDGET, landmark_weight=weight)
        return fit_frame(model, images, pair, rng=np.random.default_rng(seed), tables=tables,
                         landmarks=points, settings=settings)

    free, held = fit(0.0), fit(5.0)
    centre = rig.cameras[1]
    to_truth = [metrics.gte(project_result(tables, r, centre), frame.landmarks[1])[0] for r in (free, held)]
    to_points = [metrics.gte(project_result(tables, r, centre),
                             geometry(tables, wrong[None], centre)[0][0])[0] for r in (free, held)]
    assert to_truth[0] < to_truth[1]  # the images alone lead back towards the face drawn
    assert to_points[1] < 0.05 < to_points[0]
    again = fit(5.0)
    np.testing.assert_array_equal(again.x, held.x)
    assert not np.array_equal(fit(5.0, seed=1).x, held.x)


def test_cameras_at_a_slant_are_trusted_less(model, tables, rig):
    from facecast.fit.anchor import SLANT_FULL_DEG, SLANT_NONE_DEG, slant_trust

    trust = slant_trust(np.array([0.0, -SLANT_FULL_DEG, 0.5 * (SLANT_FULL_DEG + SLANT_NONE_DEG),
                                  -SLANT_NONE_DEG, 90.0]))
    np.testing.assert_allclose(trust, [1.0, 1.0, 0.5, 0.0, 0.0])
    x = _truth(model)
    pair = [rig.cameras[0], rig.cameras[2]]
    points = [geometry(tables, x[None], cam)[0][0] + 3.0 for cam in pair]
    anchor = LandmarkAnchor.from_landmarks(points)
    full = anchor_costs(tables, x[None], pair, anchor, (0, 1))[0]
    some = anchor_costs(tables, x[None], pair, anchor.trusted(np.array([0.5, 0.0])), (0, 1))[0]
    np.testing.assert_allclose(some, [0.5 * full[0], 0.0])
    assert anchor.trusted(np.array([0.5, 0.0])).cameras == (0,)


def test_the_position_prior_is_least_at_the_start_and_grows_with_a_shift(model, tables):
    from facecast.fit.anchor import PositionPrior, position_costs, profile_gain

    x = _truth(model, 85.0)
    n_c = model.n_params
    prior = PositionPrior.from_chromosome(tables, x, sigma=0.005, gain=1.0)
    X = np.vstack([x, x, x])
    X[1, n_c + 3] += 0.005  # one sigma to the side
    X[2, n_c + 3] += 0.02  # four
    cost = position_costs(tables, X, prior)
    np.testing.assert_allclose(cost[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(cost[1], np.sqrt(2.0) - 1.0, rtol=1e-6)
    assert cost[2] > cost[1]
    half = PositionPrior.from_chromosome(tables, x, sigma=0.005, gain=0.5)
    np.testing.assert_allclose(position_costs(tables, X, half), 0.5 * cost)
    # it only counts where every camera sees the face from the side
    assert profile_gain(np.array([10.0, 70.0])) == profile_gain(np.array([-60.0, 100.0])) == 0.0
    assert profile_gain(np.array([75.0, 95.0])) == profile_gain(np.array([-80.0, -110.0])) == 1.0
    assert profile_gain(np.array([-67.5, 80.0])) == pytest.approx(0.5)
    assert profile_gain(np.array([])) == 0.0
    with pytest.raises(UsageError, match="slants"):
        profile_gain(np.array([float("nan"), 80.0]))
    with pytest.raises(UsageError, match="sigma"):
        PositionPrior.from_chromosome(tables, x, sigma=0.0)
    with pytest.raises(UsageError, match="position_weight"):
        FitSettings(position_weight=-0.1)
    with pytest.raises(UsageError, match="position_sigma"):
        FitSettings(position_sigma=float("nan"))


def test_the_position_prior_holds_a_profile_where_the_start_put_it_and_leaves_frontal_fits_alone(
        model, tables, rig):
    """A profile drawn; the landmarks come from the same pose moved
    1.5 cm sideways. With a heavy prior the fit's centroid stays near the landmarks' one, without it the
    images lead it back. A near-frontal face has no prior: the fit is the same with any weight."""
    from facecast.fit.anchor import world_centroids

    pair = [rig.cameras[0], rig.cameras[2]]
    n_c = model.n_params

    def fit(x, weight, shift=0.0):
        frame = render_instance(model, x[:n_c], x[n_c:], rig.cameras, np.random.default_rng(3))
        moved = x.copy()
        moved[n_c + 3] += shift
        points = [geometry(tables, moved[None], cam)[0][0] for cam in pair]
        settings = FitSettings(init="landmarks", budget_warps=BUDGET, position_weight=weight)
        res = fit_frame(model, [frame.images[0], frame.images[2]], pair, rng=np.random.default_rng(0),
                        tables=tables, landmarks=points, settings=settings)
        return res, world_centroids(tables, moved[None])[0], world_centroids(tables, x[None])[0]

    side = _truth(model, 90.0, 2)
    free, start_c, true_c = fit(side, 0.0, 0.015)
    held, _, _ = fit(side, 20.0, 0.015)
    c_free = world_centroids(tables, free.x[None])[0]
    c_held = world_centroids(tables, held.x[None])[0]
    assert np.linalg.norm(c_held - start_c) < np.linalg.norm(c_free - start_c)
    assert np.linalg.norm(c_held - start_c) < 0.005
    front = _truth(model, 10.0, 2)
    a, _, _ = fit(front, 0.0)
    b, _, _ = fit(front, 20.0)
    np.testing.assert_array_equal(a.x, b.x)


def test_anchor_one_camera_holds_only_a_start_that_rests_on_one_camera(model, tables, rig):
    """With anchor_one_camera the anchor acts where the localiser found the face in one camera only: there
    the fit is the anchored fit's, with points in both cameras it is the photometric fit's."""
    x, pair, frame, wrong, images, both = _turned_points_scene(model, tables, rig)
    one = [None, both[1]]  # the camera the face turns to: trusted by its slant

    def fit(points, weight, only_one):
        settings = FitSettings(init="landmarks", budget_warps=BUDGET, landmark_weight=weight,
                               anchor_one_camera=only_one)
        return fit_frame(model, images, pair, rng=np.random.default_rng(0), tables=tables, landmarks=points,
                         settings=settings)

    np.testing.assert_array_equal(fit(both, 5.0, True).x, fit(both, 0.0, False).x)
    held = fit(one, 5.0, True)
    np.testing.assert_array_equal(held.x, fit(one, 5.0, False).x)
    assert not np.array_equal(held.x, fit(one, 0.0, False).x)
