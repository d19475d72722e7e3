"""The MOO -> SOO switch (paper sec. 4.1.3)."""

import numpy as np
import pytest

from facecast.fit import switch
from facecast.studio.rig import make_rig


@pytest.fixture
def stereo():
    return make_rig(2, angle_deg=50.0).cameras  # left at -25 deg, right at +25 deg


def test_camera_yaw_and_threshold(stereo):
    assert switch.camera_yaw(stereo[0]) == pytest.approx(np.radians(-25.0))
    assert switch.camera_yaw(stereo[1]) == pytest.approx(np.radians(25.0))
    assert switch.threshold_angle(stereo) == pytest.approx(np.radians(25.0))


def test_regions_from_populations(stereo):
    rng = np.random.default_rng(0)
    th = np.radians(25.0)
    r1 = rng.normal(0.0, np.radians(8.0), 100)
    r2 = rng.normal(np.radians(-50.0), np.radians(10.0), 100)
    r3 = rng.normal(np.radians(55.0), np.radians(10.0), 100)
    d1, d2, d3 = (switch.decide(y, stereo) for y in (r1, r2, r3))
    assert (d1.region, d1.cameras, d1.multi) == ("R1", (0, 1), True)
    assert (d2.region, d2.cameras) == ("R2", (0,))
    assert (d3.region, d3.cameras) == ("R3", (1,))
    assert d1.epsilon >= 0.5 > d2.epsilon and d3.epsilon < 0.5
    assert d1.theta_th == pytest.approx(th)


def test_epsilon_boundary_is_eq_9():
    th = 0.4
    yaw = np.array([-0.4, 0.4, 0.0, 0.41, -0.5, 0.6, 0.7, 0.2])  # 4 of 8 inside (ends included)
    assert switch.yaw_fraction(yaw, th) == pytest.approx(0.5)
    cams = make_rig(2, angle_deg=np.degrees(0.8)).cameras
    assert switch.decide(yaw, cams).region == "R1"  # ε = 0.5 stays multi-view
    assert switch.decide(yaw[1:], cams).region == "R3"  # 3 of 7 inside: single camera, right side


def test_three_cameras_and_one_camera():
    cams = make_rig(3, angle_deg=30.0).cameras  # -30, 0, +30 deg; θ_th = 30 deg
    d = switch.decide(np.full(50, np.radians(-70.0)), cams)
    assert d.region == "R2" and d.cameras == (0,)
    d = switch.decide(np.full(50, np.radians(35.0)), cams)
    assert d.region == "R3" and d.cameras == (2,)
    one = make_rig(1).cameras
    assert switch.decide(np.full(10, 1.2), one).cameras == (0,)
