"""A landmark anchor for generic fits from a localiser's landmarks: a soft term that keeps the search
near the points a real-face landmarker found.

A generic AAM fitted photometrically to a turned face can score a wrong pose (over-turned, shifted)
about as well as the right one, and then the search drifts away from a good landmark start. The
anchor adds to camera k's objective ``weight · mean_i w_i·ρ(d_i) / mean_i w_i`` over the landmarks
the localiser found in camera k, with ``d_i`` the distance between the chromosome's projected
landmark i and the found one in units of σ_k (``noise`` times the found points' box diagonal, the
multi-view start's noise model), ``ρ(d) = sqrt(1 + d²) - 1`` (quadratic near the points, linear far
from them, so a few wrong points cannot dominate) and the jaw contour down-weighted as in
:mod:`facecast.locate.multiview` (landmarkers put it on the silhouette). A camera without landmarks
adds nothing.

A landmarker's points grow unreliable as the face turns away from its camera (MediaPipe's error on
studio faces seen at 50-70 degrees was three to six times that of a near-frontal view), so each
camera's term is scaled by its slant at the start (:func:`slant_trust`): in full up to SLANT_FULL_DEG,
none from SLANT_NONE_DEG, linear between.

At a profile the landmark anchor is off (no camera sees the face within 60 degrees on rigs up to
30 degrees), and on studio profiles the photometric search then moves a good start's head about a
centimetre backwards (towards the ear), a position every camera's objective scores better than the
true one. The position prior (:class:`PositionPrior`) keeps the posed landmarks' world centroid near the
start's there, gained by :func:`profile_gain` (every camera's slant at the start). On 40-degree rigs the
near camera sees a profile at 50 degrees, and the prior stays off there, though the same drift was seen.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import UsageError
from ..geometry import Camera
from .objective import KernelTables, pose_points, split

N_POINTS = 68
JAW = tuple(range(17))
NOISE = 0.02  # 1σ landmark noise over the box diagonal (the multi-view start's default)
JAW_WEIGHT = 0.5
SLANT_FULL_DEG = 40.0
SLANT_NONE_DEG = 60.0
BEHIND = 1e6  # squared σ-distance of a landmark behind the camera


@dataclass(frozen=True, eq=False)
class LandmarkAnchor:
    """points: (n_cam, 68, 2) pixels (0 where missing); weights: (n_cam, 68) per point (0: missing);
    scale: (n_cam,) pixels of 1σ per camera (0: the camera has no landmarks)."""

    points: np.ndarray
    weights: np.ndarray
    scale: np.ndarray

    @classmethod
    def from_landmarks(cls, landmarks: Sequence[np.ndarray | None], noise: float = NOISE,
                       jaw_weight: float = JAW_WEIGHT) -> LandmarkAnchor:
        """From per-camera (68, 2) pixel arrays (NaN rows: points not found) or None (no face there)."""
        n_cam = len(landmarks)
        points = np.zeros((n_cam, N_POINTS, 2))
        weights = np.zeros((n_cam, N_POINTS))
        scale = np.zeros(n_cam)
        for k, lm in enumerate(landmarks):
            if lm is None:
                continue
            p = np.asarray(lm, dtype=np.float64)
            if p.shape != (N_POINTS, 2):
                raise UsageError(f"camera {k}: landmarks must be (68, 2) pixels, got shape {p.shape}")
            ok = np.all(np.isfinite(p), axis=1)
            if ok.sum() < 6:
                continue
            q = p[ok]
            diag = float(np.hypot(*(q.max(axis=0) - q.min(axis=0))))
            if diag < 1e-6:
                continue
            w = ok.astype(np.float64)
            w[list(JAW)] *= jaw_weight
            points[k] = np.where(ok[:, None], p, 0.0)
            weights[k] = w
            scale[k] = noise * diag
        for a in (points, weights, scale):
            a.setflags(write=False)
        return cls(points=points, weights=weights, scale=scale)

    def trusted(self, trust: np.ndarray) -> LandmarkAnchor:
        """The anchor with each camera's weights multiplied by trust (n_cam,) in [0, 1] (0: left out)."""
        trust = np.clip(np.asarray(trust, dtype=np.float64), 0.0, 1.0)
        weights = self.weights * trust[:, None]
        scale = np.where(trust > 0, self.scale, 0.0)
        for a in (weights, scale):
            a.setflags(write=False)
        return LandmarkAnchor(points=self.points, weights=weights, scale=scale)

    @property
    def cameras(self) -> tuple[int, ...]:
        """The cameras with landmarks."""
        return tuple(int(k) for k in np.flatnonzero(self.scale > 0))


def anchor_costs(tables: KernelTables, X: np.ndarray, cameras: Sequence[Camera], anchor: LandmarkAnchor,
                 indices: Sequence[int]) -> np.ndarray:
    """The anchor's cost (before its weight) of a population in the cameras ``indices`` (indices into
    ``cameras`` and the anchor's cameras): X (n, n_C + 6 [+ 1]) -> (n, len(indices)), 0 for a camera
    without landmarks."""
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    out = np.zeros((len(X), len(indices)))
    if not any(anchor.scale[k] > 0 for k in indices):
        return out
    C, P = split(X, tables.n_params)
    world = pose_points(tables.shape_mean + np.tensordot(C, tables.shape_basis, axes=1), P)
    for j, k in enumerate(indices):
        if anchor.scale[k] <= 0:
            continue
        uv, depth = cameras[k].project(world)
        d2 = np.sum((uv - anchor.points[k]) ** 2, axis=2) / anchor.scale[k] ** 2
        d2 = np.where((depth > 1e-6) & np.isfinite(d2), d2, BEHIND)  # behind the camera: far off
        w = anchor.weights[k]
        out[:, j] = (np.sqrt(1.0 + d2) - 1.0) @ w / max(float(np.sum(anchor.weights[k] > 0)), 1.0)
    return out


def slant_trust(slant_deg: np.ndarray) -> np.ndarray:
    """(n_cam,) trust in each camera's landmarks from the face's yaw relative to it (degrees): 1 up to
    SLANT_FULL_DEG, 0 from SLANT_NONE_DEG, linear between."""
    a = np.abs(np.asarray(slant_deg, dtype=np.float64))
    return np.clip((SLANT_NONE_DEG - a) / (SLANT_NONE_DEG - SLANT_FULL_DEG), 0.0, 1.0)


# The position prior's 1σ: the landmark start's head centroid is triangulated from every camera, a few
# millimetres off on studio faces, where the photometric search at a profile drifts by about a centimetre.
POSITION_SIGMA_M = 0.005
# The prior counts in full where every camera sees the start's face turned PROFILE_FULL_DEG or more from
# it, not at all where one sees it within PROFILE_FROM_DEG (where the landmark anchor may trust it), linear
# between (in the most frontal camera's slant).
PROFILE_FROM_DEG = 60.0
PROFILE_FULL_DEG = 75.0


@dataclass(frozen=True, eq=False)
class PositionPrior:
    """A soft prior on where the head is: centroid (3,) the world centroid of the start's landmarks
    (metres); sigma: its 1σ (metres); gain: the weight it enters with, already scaled by how little the
    cameras' landmarks are trusted (:func:`profile_gain`)."""

    centroid: np.ndarray
    sigma: float
    gain: float

    @classmethod
    def from_chromosome(cls, tables: KernelTables, x: np.ndarray, sigma: float = POSITION_SIGMA_M,
                        gain: float = 1.0) -> PositionPrior:
        if not (np.isfinite(sigma) and sigma > 0):
            raise UsageError(f"the position prior's sigma must be a positive length in metres, got {sigma!r}")
        centroid = world_centroids(tables, np.atleast_2d(np.asarray(x, dtype=np.float64)))[0]
        centroid.setflags(write=False)
        return cls(centroid=centroid, sigma=float(sigma), gain=float(gain))


def world_centroids(tables: KernelTables, X: np.ndarray) -> np.ndarray:
    """(n, d) chromosomes -> (n, 3): the posed landmarks' centroid in world coordinates (metres)."""
    C, P = split(X, tables.n_params)
    world = pose_points(tables.shape_mean + np.tensordot(C, tables.shape_basis, axes=1), P)
    return world.mean(axis=1)


def position_costs(tables: KernelTables, X: np.ndarray, prior: PositionPrior) -> np.ndarray:
    """The position prior's cost of a population (before its weight, after its gain): X (n, d) -> (n,),
    ``gain · ρ(|c(x) - centroid| / sigma)`` with c(x) the posed landmarks' world centroid and ρ as in
    :func:`anchor_costs`."""
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    d2 = np.sum((world_centroids(tables, X) - prior.centroid) ** 2, axis=1) / prior.sigma ** 2
    return prior.gain * (np.sqrt(1.0 + d2) - 1.0)


def profile_gain(slant_deg: np.ndarray) -> float:
    """How far every camera sees the face from the side, from the face's yaw relative to each camera
    (degrees, :func:`facecast.locate.multiview.relative_yaws`): 0 where some camera sees it within
    PROFILE_FROM_DEG, 1 where none sees it within PROFILE_FULL_DEG, linear between; 0 without cameras."""
    a = np.abs(np.asarray(slant_deg, dtype=np.float64)).reshape(-1)
    if a.size == 0:
        return 0.0
    if not np.all(np.isfinite(a)):
        raise UsageError(f"the slants must be finite angles in degrees, got {slant_deg!r}")
    return float(np.clip((a.min() - PROFILE_FROM_DEG) / (PROFILE_FULL_DEG - PROFILE_FROM_DEG), 0.0, 1.0))
