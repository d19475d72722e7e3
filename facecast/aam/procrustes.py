"""Generalised Procrustes analysis of 3D landmark sets (rotation, uniform scale, translation).

Shapes are (n_points, 3) arrays. A similarity maps a shape ``x`` to ``scale * x @ rotation.T +
translation``; rotations are proper (det +1), reflections are never used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DataError


@dataclass(frozen=True, eq=False)
class Similarity:
    """``x -> scale * x @ rotation.T + translation`` for points (..., 3)."""

    scale: float
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """points (..., 3) -> (..., 3)."""
        return self.scale * np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    def inverse(self) -> Similarity:
        r_inv = self.rotation.T
        return Similarity(1.0 / self.scale, r_inv, -(r_inv @ self.translation) / self.scale)


@dataclass(frozen=True, eq=False)
class GPAResult:
    """The outcome of :func:`generalized_procrustes`.

    aligned: (n, n_points, 3) shapes in the mean's frame, ``aligned[i] = scales[i] * shapes[i] @
    rotations[i].T + translations[i]``; mean: (n_points, 3), centred at the origin, its size (root
    sum of squares about the centroid) equal to the average size of the inputs; rotations: (n, 3, 3);
    scales: (n,); translations: (n, 3); n_iter: iterations run; converged: whether the mean moved
    less than the tolerance before the iteration cap.
    """

    aligned: np.ndarray
    mean: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray
    translations: np.ndarray
    n_iter: int
    converged: bool

    def similarity(self, i: int) -> Similarity:
        return Similarity(float(self.scales[i]), self.rotations[i], self.translations[i])


def shape_size(shapes: np.ndarray) -> np.ndarray:
    """Root sum of squared distances to the centroid: (..., n_points, d) -> (...)."""
    shapes = np.asarray(shapes, dtype=np.float64)
    centred = shapes - shapes.mean(axis=-2, keepdims=True)
    return np.sqrt(np.sum(centred**2, axis=(-2, -1)))


def _fit_similarity(src: np.ndarray, dst: np.ndarray, with_scale: bool = True
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Best rotation and scale taking centred ``src`` onto centred ``dst`` in least squares.

    src, dst: (..., n_points, 3) centred -> (scale (...), rotation (..., 3, 3)).
    """
    h = np.swapaxes(src, -1, -2) @ dst  # (..., 3, 3) = sum_i src_i dst_i^T
    u, sig, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, -1, -2)
    ut = np.swapaxes(u, -1, -2)
    d = np.sign(np.linalg.det(v @ ut))
    d = np.where(d == 0, 1.0, d)
    fix = np.ones(sig.shape)
    fix[..., -1] = d
    rot = (v * fix[..., None, :]) @ ut
    if not with_scale:
        return np.ones(sig.shape[:-1]), rot
    denom = np.sum(src**2, axis=(-2, -1))
    scale = np.sum(sig * fix, axis=-1) / np.where(denom > 0, denom, 1.0)
    return scale, rot


def align_to(shape: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, Similarity]:
    """Similarity-align one shape (n_points, 3) to ``target`` (n_points, 3) -> (aligned, Similarity)."""
    shape = np.asarray(shape, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if shape.shape != target.shape or shape.ndim != 2 or shape.shape[1] != 3:
        raise DataError(f"cannot align a shape of shape {shape.shape} to one of shape {target.shape}")
    cs, ct = shape.mean(axis=0), target.mean(axis=0)
    scale, rot = _fit_similarity(shape - cs, target - ct)
    sim = Similarity(float(scale), rot, ct - float(scale) * rot @ cs)
    return sim.apply(shape), sim


def generalized_procrustes(shapes: np.ndarray, tol: float = 1e-7, max_iter: int = 100) -> GPAResult:
    """Align shapes (n, n_points, 3) to their common mean by similarity transforms.

    The orientation of the result is the first shape's; each iteration aligns every shape to the
    current mean, averages, re-orients the average to the first shape and normalises it to unit
    size; it stops when the mean moves less than ``tol`` (in unit-size units) or after ``max_iter``
    iterations. The final mean is scaled to the average input size so the model frame keeps the
    data's units (metres for the studio).
    """
    x = np.asarray(shapes, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3 or x.shape[0] < 1 or x.shape[1] < 3:
        raise DataError(f"shapes must be an (n_samples, n_points, 3) array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise DataError("shapes contain NaN or infinite coordinates")
    centres = x.mean(axis=1)
    xc = x - centres[:, None, :]
    sizes = np.sqrt(np.sum(xc**2, axis=(1, 2)))
    if np.any(sizes <= 1e-12):
        raise DataError("a shape has all its landmarks at one point; check the annotations")
    unit = xc / sizes[:, None, None]
    reference = unit[0]
    mean = reference.copy()
    converged = False
    n_iter = 0
    while n_iter < max_iter:
        n_iter += 1
        scale, rot = _fit_similarity(unit, mean[None])
        aligned = scale[:, None, None] * unit @ np.swapaxes(rot, -1, -2)
        new_mean = aligned.mean(axis=0)
        _, r_ref = _fit_similarity(new_mean, reference, with_scale=False)
        new_mean = new_mean @ r_ref.T
        new_mean /= np.sqrt(np.sum(new_mean**2))
        delta = float(np.sqrt(np.sum((new_mean - mean) ** 2)))
        mean = new_mean
        if delta < tol:
            converged = True
            break
    scale, rot = _fit_similarity(unit, mean[None])
    avg_size = float(sizes.mean())
    total_scale = avg_size * scale / sizes
    aligned = total_scale[:, None, None] * xc @ np.swapaxes(rot, -1, -2)
    translations = -total_scale[:, None] * np.einsum("nij,nj->ni", rot, centres)
    return GPAResult(aligned=aligned, mean=mean * avg_size, rotations=rot, scales=total_scale,
                     translations=translations, n_iter=n_iter, converged=converged)
