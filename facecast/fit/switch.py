"""The MOO -> SOO switch of paper sec. 4.1.3 (eqs. 7-9), for any number of calibrated cameras.

After a few NSGA-II generations, look at the yaw gene of every chromosome. ``ε`` is the fraction
whose yaw lies within ±θ_th, θ_th being half the angle between the two outermost cameras. With
``ε ≥ 0.5`` the face is in region R1, where every camera sees it well enough, and the fit stays
multi-objective. With ``ε < 0.5`` it continues single-objective on the one camera the face turns to.

Regions (rig frame: x right, z towards the frontal direction; positive yaw turns the face to +x):

- ``R1``: |yaw| within θ_th for most of the population; all cameras are used.
- ``R2``: the face turns towards -x (negative yaw), the camera on the left side of the rig
  (the one with the most negative view yaw) is used.
- ``R3``: the face turns towards +x (positive yaw), the camera on the right side is used.

With more than two cameras the one whose view direction is closest to the population's median
yaw on that side is chosen, and the region says which side it is on.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import UsageError
from ..geometry import Camera

YAW_GENE = 1  # P = [θx, θy, θz, tx, ty, s]: the yaw is the pose's second gene
REGIONS = ("R1", "R2", "R3")


def camera_yaw(camera: Camera) -> float:
    """The head yaw (radians) at which a face at the rig's origin looks straight into ``camera``."""
    back = -np.asarray(camera.forward)  # from the face towards the camera
    return float(np.arctan2(back[0], back[2]))


def threshold_angle(cameras: Sequence[Camera]) -> float:
    """θ_th: half the angle between the outermost cameras' view yaws (radians); 0 for one camera."""
    yaws = [camera_yaw(c) for c in cameras]
    return 0.5 * (max(yaws) - min(yaws)) if yaws else 0.0


@dataclass(frozen=True)
class SwitchDecision:
    """epsilon: fraction of the population within ±θ_th (eq. 9); region: "R1", "R2" or "R3";
    cameras: indices of the cameras (objectives) to continue on; theta_th: the threshold, radians."""

    epsilon: float
    region: str
    cameras: tuple[int, ...]
    theta_th: float

    @property
    def multi(self) -> bool:
        return len(self.cameras) > 1


def yaw_fraction(yaw: np.ndarray, theta_th: float) -> float:
    """ε of eq. (9): the fraction of yaw genes (n,) within [-θ_th, θ_th]."""
    yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
    if yaw.size == 0:
        raise UsageError("the switch needs a non-empty population")
    return float(np.mean((yaw >= -theta_th) & (yaw <= theta_th)))


def decide(yaw: np.ndarray, cameras: Sequence[Camera], theta_th: float | None = None) -> SwitchDecision:
    """Decide the mode from the population's yaw genes (n,) (``X[:, n_C + YAW_GENE]``).

    One camera: always that camera, region R1. θ_th defaults to :func:`threshold_angle`.
    """
    cams = list(cameras)
    if not cams:
        raise UsageError("the switch needs at least one camera")
    th = threshold_angle(cams) if theta_th is None else float(theta_th)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
    eps = yaw_fraction(yaw, th)
    if len(cams) == 1:
        return SwitchDecision(epsilon=eps, region="R1", cameras=(0,), theta_th=th)
    if eps >= 0.5:
        return SwitchDecision(epsilon=eps, region="R1", cameras=tuple(range(len(cams))), theta_th=th)
    n_right = int(np.sum(yaw > th))
    n_left = int(np.sum(yaw < -th))
    right = n_right >= n_left
    side = yaw[yaw > th] if right else yaw[yaw < -th]
    target = float(np.median(side))
    cam_yaws = np.array([camera_yaw(c) for c in cams])
    candidates = np.flatnonzero(cam_yaws >= 0) if right else np.flatnonzero(cam_yaws <= 0)
    if candidates.size == 0:  # every camera is on the other side: take the outermost one
        candidates = np.array([int(np.argmax(cam_yaws) if right else np.argmin(cam_yaws))])
    best = int(candidates[np.argmin(np.abs(cam_yaws[candidates] - target))])
    return SwitchDecision(epsilon=eps, region="R3" if right else "R2", cameras=(best,), theta_th=th)
