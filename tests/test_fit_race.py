"""The race of a generic fit (FitSettings.race_deg): searches from the start and from its yaw re-posings,
the lowest plain objective winning."""

import numpy as np
import pytest

from facecast import metrics
from facecast.errors import UsageError
from facecast.fit import plausible
from facecast.fit.coarse import face_offset
from facecast.fit.fitter import FitSettings, fit_frame, project_result, race_offsets
from facecast.fit.objective import geometry
from facecast.geometry import Camera
from facecast.testing.scenes import render_instance

BUDGET = 2400


@pytest.fixture(scope="module")
def biased(model, tables, rig):
    """A face at 55 degrees of yaw, in front of a neck on the plane z = 0, and landmarks that place it
    18 degrees further turned (a landmarker's bias on strongly turned faces)."""
    rng = np.random.default_rng(11)
    C = model.sample_params(rng, 1, 0.6)[0]
    P = np.array([0.04, np.radians(55.0), -0.02, 0.008, -0.006, 1.02])
    tz = face_offset(P[1], P[0])[2]
    cams = [Camera(K=k.K, R=k.R, t=k.t + k.R @ np.array([0.0, 0.0, tz]), width=k.width, height=k.height)
            for k in rig.cameras]
    frame = render_instance(model, C, P, cams, rng)
    x = np.concatenate([C, P, [tz]])
    wrong = plausible.turned(tables, x, np.radians(18.0))[0]
    pair = [rig.cameras[0], rig.cameras[2]]
    landmarks = [geometry(tables, wrong[None], cam)[0][0] for cam in pair]
    return frame, pair, landmarks


def _fit(model, tables, biased, race, seed=3):
    frame, pair, landmarks = biased
    settings = FitSettings(init="landmarks", budget_warps=BUDGET, race_deg=race)
    return fit_frame(model, [frame.images[0], frame.images[2]], pair, rng=np.random.default_rng(seed),
                     settings=settings, tables=tables, landmarks=landmarks)


def test_race_offsets_start_with_the_start_itself_each_once():
    assert race_offsets(FitSettings()) == (0.0,)
    assert race_offsets(FitSettings(race_deg=(-12, 0, 8, -12.0))) == (0.0, -12.0, 8.0)
    assert FitSettings(race_deg=[-10]).race_deg == (-10.0,)
    for bad in ((90.0,), (float("nan"),), (-120.0,)):
        with pytest.raises(UsageError, match="race_deg"):
            FitSettings(race_deg=bad)


def test_a_race_recovers_a_start_turned_too_far(model, tables, rig, biased):
    frame = biased[0]
    one = _fit(model, tables, biased, ())
    race = _fit(model, tables, biased, (-18.0,))
    err_one = metrics.gte(project_result(tables, one, rig.cameras[1]), frame.landmarks[1])[0]
    err_race = metrics.gte(project_result(tables, race, rig.cameras[1]), frame.landmarks[1])[0]
    assert abs(np.degrees(race.P[1]) - 55.0) < 5.0
    assert err_race < 0.05 and err_race < err_one
    # the log keeps the start before any re-posing: the landmarks' over-turned pose
    assert np.degrees(race.start_pose[1]) == pytest.approx(np.degrees(race.start_x[tables.n_params + 1]))
    assert np.degrees(race.start_pose[1]) > 65.0
    # every search's warps are counted, within the budget (+ each search's final scoring)
    assert BUDGET * 0.9 < race.warps <= BUDGET + 2 * 2


def test_a_race_is_deterministic(model, tables, biased):
    a = _fit(model, tables, biased, (-18.0, 10.0), seed=5)
    b = _fit(model, tables, biased, (-18.0, 10.0), seed=5)
    np.testing.assert_array_equal(a.x, b.x)
    assert a.warps == b.warps
