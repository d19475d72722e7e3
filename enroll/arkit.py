"""Action-unit weights from a gamer's appearance parameters, and the studio's action units as ARKit-52
blendshapes, for apps that animate avatars by ARKit names (VMC receivers, web avatars).

Enrolment learns ``w = clip(B · C_G + b, 0, 1)`` (a :class:`protocol.messages.UnitMap`) on the key
expressions, where the true action-unit weights are known, by ridge regression with the ridge weight
chosen by leave-one-out error. Since the output is clipped, a key whose unit is off (weight 0) is as well
served by any negative prediction (and one at full weight by any above 1): the fit is repeated a few
times with those targets moved to the prediction, so the map spends its parameters on the weights that
show (on the synthetic gamer this cut the held-out ARKit error by 10-25 %, bench arkit). Renderers
and bridges apply it per frame and name the result with :data:`AU_TO_ARKIT`:

==========================  ==================================================  ===========
action unit                 ARKit blendshape(s)                                 coefficient
==========================  ==================================================  ===========
jaw_open                    jawOpen                                             1
lip_corner_pull_left        mouthSmileLeft                                      1
lip_corner_pull_right       mouthSmileRight                                     1
lip_stretch                 mouthStretchLeft, mouthStretchRight                 1 each
lip_pucker                  mouthPucker                                         1
lip_press                   mouthPressLeft, mouthPressRight                     1 each
upper_lip_raise             mouthUpperUpLeft, mouthUpperUpRight                 1 each
lower_lip_depress           mouthLowerDownLeft, mouthLowerDownRight             1 each
inner_brow_raise            browInnerUp                                         1
outer_brow_raise            browOuterUpLeft, browOuterUpRight                   1 each
brow_lower                  browDownLeft, browDownRight                         1 each
eye_close_left              eyeBlinkLeft                                        1
eye_close_right             eyeBlinkRight                                       1
cheek_raise                 cheekSquintLeft, cheekSquintRight                   1 each
nose_wrinkle                noseSneerLeft, noseSneerRight                       1 each
mouth_left                  mouthLeft                                           1
mouth_right                 mouthRight                                          1
brow_raise_left             browOuterUpLeft; browInnerUp                        1; 0.5
brow_raise_right            browOuterUpRight; browInnerUp                       1; 0.5
==========================  ==================================================  ===========

"Left" and "right" are the face's own sides on both sides of the table. An ARKit weight is the sum of
its units' contributions, clipped to [0, 1]. The 27 ARKit names no unit drives (eye gaze, jaw
forward/sideways, cheek puff, mouth roll/shrug/funnel/dimple/close, tongue) stay at 0; they are in
:data:`ARKIT_52` but not in :data:`DRIVEN`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import lru_cache

import numpy as np

from facecast.errors import DataError
from protocol.messages import UnitMap

ARKIT_52: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight",
    "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight", "eyeWideRight",
    "jawForward", "jawLeft", "jawRight", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft",
    "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight",
    "mouthStretchLeft", "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
    "mouthShrugUpper", "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthUpperUpLeft", "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft", "noseSneerRight",
    "tongueOut",
)
"""Apple ARKit's 52 face blendshape names, in ARKit's documented order."""

AU_TO_ARKIT: Mapping[str, tuple[tuple[str, float], ...]] = {
    "jaw_open": (("jawOpen", 1.0),),
    "lip_corner_pull_left": (("mouthSmileLeft", 1.0),),
    "lip_corner_pull_right": (("mouthSmileRight", 1.0),),
    "lip_stretch": (("mouthStretchLeft", 1.0), ("mouthStretchRight", 1.0)),
    "lip_pucker": (("mouthPucker", 1.0),),
    "lip_press": (("mouthPressLeft", 1.0), ("mouthPressRight", 1.0)),
    "upper_lip_raise": (("mouthUpperUpLeft", 1.0), ("mouthUpperUpRight", 1.0)),
    "lower_lip_depress": (("mouthLowerDownLeft", 1.0), ("mouthLowerDownRight", 1.0)),
    "inner_brow_raise": (("browInnerUp", 1.0),),
    "outer_brow_raise": (("browOuterUpLeft", 1.0), ("browOuterUpRight", 1.0)),
    "brow_lower": (("browDownLeft", 1.0), ("browDownRight", 1.0)),
    "eye_close_left": (("eyeBlinkLeft", 1.0),),
    "eye_close_right": (("eyeBlinkRight", 1.0),),
    "cheek_raise": (("cheekSquintLeft", 1.0), ("cheekSquintRight", 1.0)),
    "nose_wrinkle": (("noseSneerLeft", 1.0), ("noseSneerRight", 1.0)),
    "mouth_left": (("mouthLeft", 1.0),),
    "mouth_right": (("mouthRight", 1.0),),
    "brow_raise_left": (("browOuterUpLeft", 1.0), ("browInnerUp", 0.5)),
    "brow_raise_right": (("browOuterUpRight", 1.0), ("browInnerUp", 0.5)),
}
"""Action unit -> (ARKit name, coefficient) pairs: the table in this module's docstring."""

DRIVEN: tuple[str, ...] = tuple(n for n in ARKIT_52 if any(n == a for pairs in AU_TO_ARKIT.values()
                                                            for a, _ in pairs))
"""The ARKit names some action unit drives, in ARKit order."""

# Ridge weights tried, relative to the mean squared singular value of the centred C_G.
RIDGE_GRID = tuple(float(x) for x in np.logspace(-6, 1, 15))
# Refits with the clipped-away targets moved to the prediction. Held-out ARKit error on the synthetic
# gamer (seed 1): 0.070 with none, 0.055 after 2, 0.052 after 10, 0.051 after 20.
CENSOR_ROUNDS = 10


def arkit_matrix(units: Sequence[str], names: Sequence[str] = DRIVEN) -> np.ndarray:
    """The (n_names, n_units) matrix taking action-unit weights (in ``units`` order) to ARKit weights
    (before clipping). A unit the table does not know contributes nothing."""
    return _arkit_matrix(tuple(units), tuple(names)).copy()


@lru_cache(maxsize=16)
def _arkit_matrix(units: tuple[str, ...], names: tuple[str, ...]) -> np.ndarray:
    row = {n: i for i, n in enumerate(names)}
    M = np.zeros((len(names), len(units)))
    for j, u in enumerate(units):
        for name, coef in AU_TO_ARKIT.get(u, ()):
            if name in row:
                M[row[name], j] += coef
    M.setflags(write=False)
    return M


def arkit_weights(weights: np.ndarray, units: Sequence[str], names: Sequence[str] = DRIVEN) -> np.ndarray:
    """ARKit weights in [0, 1] of action-unit weights: (..., n_units) -> (..., n_names)."""
    w = np.asarray(weights, dtype=np.float64)
    if w.shape[-1] != len(units):
        raise DataError(f"{w.shape[-1]} weights for {len(units)} action units")
    return np.clip(w @ _arkit_matrix(tuple(units), tuple(names)).T, 0.0, 1.0)


def loo_ridge_errors(CG: np.ndarray, W: np.ndarray, ridges: Sequence[float]) -> np.ndarray:
    """Leave-one-out mean squared error of the affine ridge fit for each ridge weight -> (n_ridges,).

    CG: (k, m) key expressions' gamer parameters; W: (k, n_units) their weights. The intercept is not
    penalised; each left-out residual is e_i / (1 - h_ii) with h_ii the leverage of the fit (1/k for
    the intercept plus the ridge hat matrix's diagonal on centred data)."""
    X = CG - CG.mean(axis=0)
    Y = W - W.mean(axis=0)
    k = X.shape[0]
    U, s, _ = np.linalg.svd(X, full_matrices=False)
    out = []
    for lam in ridges:
        shrink = s**2 / (s**2 + lam)
        H_diag = np.sum(U**2 * shrink, axis=1) + 1.0 / k
        resid = Y - U @ (shrink[:, None] * (U.T @ Y))
        loo = resid / np.maximum(1.0 - H_diag, 1e-9)[:, None]
        out.append(float(np.mean(loo**2)))
    return np.array(out)


def fit_unit_map(CG: np.ndarray, W: np.ndarray, units: Sequence[str],
                 ridge_grid: Sequence[float] = RIDGE_GRID,
                 censor_rounds: int = CENSOR_ROUNDS) -> tuple[UnitMap, float]:
    """The action-unit map learned on the key expressions -> (map, chosen ridge weight).

    CG: (k, m) gamer parameters; W: (k, n_units) the weights of each key expression, in ``units`` order.
    Affine ridge regression, the ridge weight (relative to the mean squared singular value of the centred
    CG) the one of ``ridge_grid`` with the least leave-one-out error; then ``censor_rounds`` refits in
    which a weight at 0 (or 1) that the map predicts below 0 (above 1) counts as met (module docstring)."""
    CG = np.asarray(CG, dtype=np.float64)
    W = np.asarray(W, dtype=np.float64)
    if CG.ndim != 2 or W.ndim != 2 or CG.shape[0] != W.shape[0] or CG.shape[0] < 3:
        raise DataError(f"the action-unit map needs (k, m) parameters and (k, n) weights with k >= 3, got "
                        f"{CG.shape} and {W.shape}")
    if W.shape[1] != len(units):
        raise DataError(f"{W.shape[1]} weight columns for {len(units)} action units")
    unit_map, ridge = _ridge_fit(CG, W, units, ridge_grid)
    for _ in range(int(censor_rounds)):
        pred = CG @ unit_map.matrix.T + unit_map.offset
        target = np.where((W <= 0.0) & (pred < 0.0), pred, W)
        target = np.where((W >= 1.0) & (pred > 1.0), pred, target)
        unit_map, ridge = _ridge_fit(CG, target, units, ridge_grid)
    return unit_map, ridge


def _ridge_fit(CG: np.ndarray, W: np.ndarray, units: Sequence[str],
               ridge_grid: Sequence[float]) -> tuple[UnitMap, float]:
    mu_g, mu_w = CG.mean(axis=0), W.mean(axis=0)
    X, Y = CG - mu_g, W - mu_w
    s = np.linalg.svd(X, compute_uv=False)
    scale = float(np.mean(s**2)) if s.size and np.any(s > 0) else 1.0
    ridges = [r * scale for r in ridge_grid]
    best = int(np.argmin(loo_ridge_errors(CG, W, ridges)))
    lam = ridges[best]
    B = np.linalg.solve(X.T @ X + lam * np.eye(X.shape[1]), X.T @ Y).T  # (n_units, m)
    return UnitMap(units=tuple(units), matrix=B, offset=mu_w - B @ mu_g), float(ridge_grid[best])
