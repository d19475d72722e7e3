"""The gamer database's expressions (paper sec. 6.2): a person imitating the key expressions in their own way.

Expressions are action-unit weights in [0, 1], one row per expression. A gamer's style is a personal
scale per action unit (some people smile wide, some barely raise their brows) plus the trial-to-trial
noise of imitating what is shown on the screen.
"""

from __future__ import annotations

import numpy as np

from facecast.errors import UsageError


def _check_weights(au_weights) -> np.ndarray:
    W = np.asarray(au_weights, dtype=np.float64)
    if W.ndim != 2 or W.shape[1] == 0:
        raise UsageError(f"action-unit weights must be a (k, n_aus) array, got shape {W.shape}")
    if not np.all(np.isfinite(W)):
        raise UsageError("action-unit weights must be finite")
    return W


def draw_style(
    n_aus: int, rng: np.random.Generator, scale_range: tuple[float, float] = (0.7, 1.2)
) -> np.ndarray:
    """A gamer's personal scale for each action unit, uniform in scale_range. Returns (n_aus,) float64."""
    lo, hi = (float(v) for v in scale_range)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 <= lo <= hi):
        raise UsageError(f"scale_range must be (low, high) with 0 <= low <= high, got {scale_range!r}")
    if isinstance(n_aus, bool) or int(n_aus) != n_aus or n_aus < 1:
        raise UsageError(f"n_aus must be a positive integer, got {n_aus!r}")
    return rng.uniform(lo, hi, size=int(n_aus))


def perform(au_weights, style: np.ndarray, rng: np.random.Generator, noise: float = 0.05) -> np.ndarray:
    """Expressions as the gamer with this style makes them.

    au_weights: (k, n_aus) intended weights; style: (n_aus,) personal scales (draw_style). Each weight is
    scaled by the gamer's scale for its action unit, Gaussian noise of standard deviation ``noise`` is
    added to every weight (including the inactive ones: imitation is never clean), and the result is
    clipped to [0, 1]. Returns (k, n_aus) float64.
    """
    W = _check_weights(au_weights)
    style = np.asarray(style, dtype=np.float64)
    if style.shape != (W.shape[1],) or not np.all(np.isfinite(style)):
        raise UsageError(
            f"style must be ({W.shape[1]},) finite scales, one per action unit, got shape {style.shape}"
        )
    if not (np.isfinite(noise) and noise >= 0.0):
        raise UsageError(f"noise must be a finite non-negative standard deviation, got {noise!r}")
    out = W * style + noise * rng.standard_normal(W.shape)
    return np.clip(out, 0.0, 1.0)


def imitate(
    au_weights,
    rng: np.random.Generator,
    scale_range: tuple[float, float] = (0.7, 1.2),
    noise: float = 0.05,
) -> np.ndarray:
    """The gamer imitating each key expression: a fresh personal style (draw_style), then perform.

    au_weights: (k, n_aus) weights of the key expressions. Returns (k, n_aus) float64 in [0, 1]. The
    style is drawn from rng first, so ``draw_style(n_aus, rng_copy, scale_range)`` on a generator in the
    same state gives the style used.
    """
    W = _check_weights(au_weights)
    style = draw_style(W.shape[1], rng, scale_range)
    return perform(W, style, rng, noise)
