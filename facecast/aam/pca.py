"""Principal component analysis, truncated to a fraction of the variance.

Used three times by the AAM (paper eqs. 1-3): ``x = mean + b @ components`` with ``b`` the
parameters (``b_s``, ``b_g`` or ``C``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DataError


def _principal_axes(xc: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centred data (n, d) -> (variances (r,), axes (r, d) orthonormal, total variance).

    Eigen-decomposes the smaller of the two Gram matrices (d x d, or n x n when n < d, the usual
    AAM case of fewer samples than pixels) instead of an SVD of the data: the same axes to round-off
    for the directions that carry variance, and far cheaper, which matters on a loaded machine where
    LAPACK's SVD of a (200, 3000) matrix can take seconds.
    """
    n, d = xc.shape
    total = float(np.sum(xc * xc) / (n - 1))
    if d <= n:
        lam, vecs = np.linalg.eigh(xc.T @ xc)
        lam, axes = lam[::-1], vecs[:, ::-1].T
    else:
        lam, u = np.linalg.eigh(xc @ xc.T)
        lam, u = lam[::-1], u[:, ::-1]
    # Directions at round-off level carry no information (and their axes would be noise).
    keep = lam > max(float(lam[0]) if lam.size else 0.0, 1e-300) * 1e-10
    lam = lam[keep]
    if d > n:
        axes = ((xc.T @ u[:, keep]) / np.sqrt(lam)).T
    else:
        axes = axes[keep]
    return lam / (n - 1), np.ascontiguousarray(axes), total


@dataclass(frozen=True, eq=False)
class PCA:
    """A linear subspace model.

    mean: (d,); components: (k, d) orthonormal rows, strongest first; variances: (k,) sample
    variances along each component (divided by n - 1); variance_kept: fraction of the total variance
    the k components explain (1.0 when the data has none); total_variance: sum over all directions.
    """

    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    variance_kept: float
    total_variance: float

    @classmethod
    def build(cls, data: np.ndarray, variance: float = 0.95, max_components: int | None = None) -> PCA:
        """data: (n_samples, d) -> the fewest components explaining at least ``variance``.

        Works for n_samples < d (at most n_samples - 1 components carry variance); the axes come
        from the eigen-decomposition of the smaller Gram matrix (equivalent to the SVD).
        ``max_components`` caps the count (the kept fraction is then reported, possibly lower).
        """
        x = np.asarray(data, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
            raise DataError(f"PCA needs an (n_samples, d) array, got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise DataError("PCA input contains NaN or infinite values")
        if not 0.0 < variance <= 1.0:
            raise DataError(f"variance to keep must be in (0, 1], got {variance}")
        n, d = x.shape
        mean = x.mean(axis=0)
        if n < 2:
            return cls(mean=mean, components=np.zeros((0, d)), variances=np.zeros(0),
                       variance_kept=1.0, total_variance=0.0)
        var, vt, total = _principal_axes(x - mean)
        if total <= 0.0 or var.size == 0:
            return cls(mean=mean, components=np.zeros((0, d)), variances=np.zeros(0),
                       variance_kept=1.0, total_variance=0.0)
        frac = np.cumsum(var) / total
        k = int(np.searchsorted(frac, variance - 1e-12) + 1)
        k = min(k, var.size)
        if max_components is not None:
            k = max(0, min(k, int(max_components)))
        comps = vt[:k].copy()
        # Deterministic signs: the largest-magnitude entry of each component is positive.
        idx = np.argmax(np.abs(comps), axis=1)
        signs = np.sign(comps[np.arange(k), idx])
        comps *= np.where(signs == 0, 1.0, signs)[:, None]
        kept = float(var[:k].sum() / total)
        return cls(mean=mean, components=comps, variances=var[:k].copy(), variance_kept=kept,
                   total_variance=total)

    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    @property
    def std(self) -> np.ndarray:
        """(k,) standard deviation along each component."""
        return np.sqrt(self.variances)

    def project(self, x: np.ndarray) -> np.ndarray:
        """x: (..., d) -> parameters (..., k)."""
        return (np.asarray(x, dtype=np.float64) - self.mean) @ self.components.T

    def reconstruct(self, b: np.ndarray) -> np.ndarray:
        """parameters b: (..., k) -> (..., d)."""
        return self.mean + np.asarray(b, dtype=np.float64) @ self.components
