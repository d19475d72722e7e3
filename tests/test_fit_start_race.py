"""The coarse race of a landmarks start (FitSettings.coarse_race): a search from the landmarks start and one
from the coarse start, the lower plain objective winning."""

import numpy as np
import pytest

from facecast import metrics
from facecast.errors import UsageError
from facecast.fit import plausible
from facecast.fit.coarse import face_offset
from facecast.fit.fitter import FitSettings, fit_frame, project_result
from facecast.fit.objective import geometry
from facecast.geometry import Camera
from facecast.testing.scenes import render_instance

BUDGET = 3200


def _scene(model, tables, rig, yaw_deg, wrong):
    """A face turned ``yaw_deg``, in front of a neck on the plane z = 0, and landmarks in the right camera
    only, those of ``wrong(x)`` (x the true chromosome); none in the left camera."""
    rng = np.random.default_rng(4)
    C = model.sample_params(rng, 1, 0.6)[0]
    P = np.array([0.03, np.radians(yaw_deg), 0.02, 0.006, -0.004, 1.0])
    tz = face_offset(P[1], P[0])[2]
    cams = [Camera(K=k.K, R=k.R, t=k.t + k.R @ np.array([0.0, 0.0, tz]), width=k.width, height=k.height)
            for k in rig.cameras]
    frame = render_instance(model, C, P, cams, rng)
    x = np.concatenate([C, P, [tz]])
    pair = [rig.cameras[0], rig.cameras[2]]
    return frame, pair, [None, geometry(tables, wrong(x)[None], pair[1])[0][0]]


@pytest.fixture(scope="module")
def over_turned(model, tables, rig):
    """72 degrees, the landmarks 18 degrees further turned (the start puts the face at about 90 degrees, 64
    degrees from the one camera it rests on: untrusted)."""
    return _scene(model, tables, rig, 72.0, lambda x: plausible.turned(tables, x, np.radians(18.0))[0])


@pytest.fixture(scope="module")
def mirrored(model, tables, rig):
    """65 degrees, the landmarks those of its mirror image (the start on the other side, 90 degrees from the
    camera it rests on)."""
    return _scene(model, tables, rig, 65.0, lambda x: plausible.mirrored(tables, x)[0])


def _fit(model, tables, scene, race, seed=2):
    frame, pair, landmarks = scene
    settings = FitSettings(init="landmarks", budget_warps=BUDGET, depth=True, coarse_race=race)
    return fit_frame(model, [frame.images[0], frame.images[2]], pair, rng=np.random.default_rng(seed),
                     settings=settings, tables=tables, landmarks=landmarks)


def test_the_coarse_race_recovers_an_untrusted_over_turned_start(model, tables, rig, over_turned):
    frame = over_turned[0]
    one = _fit(model, tables, over_turned, "never")
    race = _fit(model, tables, over_turned, "untrusted")
    err_one = metrics.gte(project_result(tables, one, rig.cameras[1]), frame.landmarks[1])[0]
    err_race = metrics.gte(project_result(tables, race, rig.cameras[1]), frame.landmarks[1])[0]
    assert np.degrees(one.P[1]) > 78.0  # the landmarks start alone stays over-turned
    assert abs(np.degrees(race.P[1]) - 72.0) < 6.0
    assert err_race < 0.1 < err_one
    # both searches' warps (and the coarse start's probes) are counted, within the budget (+ each
    # search's final scoring)
    assert BUDGET * 0.9 < race.warps <= BUDGET + 2 * 2


def test_the_coarse_race_is_deterministic_and_only_where_asked(model, tables, over_turned):
    a = _fit(model, tables, over_turned, "untrusted", seed=5)
    b = _fit(model, tables, over_turned, "untrusted", seed=5)
    np.testing.assert_array_equal(a.x, b.x)
    assert a.warps == b.warps
    # "always" races here too (as any landmarks start); "never" is the fit of earlier versions
    c = _fit(model, tables, over_turned, "always", seed=5)
    np.testing.assert_array_equal(a.x, c.x)
    with pytest.raises(UsageError, match="coarse_race"):
        FitSettings(coarse_race="sometimes")


def test_a_coarse_start_on_the_other_side_does_not_race(model, tables, mirrored):
    """At a profile the coarse match can mistake the sides: a coarse start turned the other way is not
    raced, the landmarks start's search goes on alone (on the budget the starts left)."""
    res = _fit(model, tables, mirrored, "untrusted")
    assert np.degrees(res.P[1]) < 0.0
    assert BUDGET * 0.9 < res.warps <= BUDGET + 2


def test_a_trusted_start_is_not_raced(model, tables, rig):
    """Landmarks in both cameras of a face turned 10 degrees: "untrusted" leaves the fit bit-identical to
    "never"."""
    rng = np.random.default_rng(8)
    C = model.sample_params(rng, 1, 0.5)[0]
    P = np.array([0.0, np.radians(10.0), 0.0, 0.0, 0.0, 1.0])
    frame = render_instance(model, C, P, rig.cameras, rng)
    pair = [rig.cameras[0], rig.cameras[2]]
    x = np.concatenate([C, P])
    landmarks = [geometry(tables, x[None], cam)[0][0] for cam in pair]
    fits = [fit_frame(model, [frame.images[0], frame.images[2]], pair, rng=np.random.default_rng(1),
                      settings=FitSettings(init="landmarks", budget_warps=800, depth=True, coarse_race=race),
                      tables=tables, landmarks=landmarks) for race in ("never", "untrusted")]
    np.testing.assert_array_equal(fits[0].x, fits[1].x)
    assert fits[0].warps == fits[1].warps
