"""Key-expression selection: pick the k frames of an expression database that shape its appearance space.

The paper (sec. 5.1.2) takes the extreme elements, the vertices of the convex hull of the database in
appearance space, found with Qhull. ``C`` is the paper's appearance-parameter matrix, one row per frame.

All selectors return frame indices in a deterministic order (the order they were chosen in), so the first
j of a selection of k are a good selection of j.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls
from scipy.spatial import ConvexHull, QhullError

from facecast.errors import DataError, UsageError

# Qhull's cost grows steeply with dimension: on 4,000 Gaussian points a hull takes ~0.03 s in 5-D,
# ~0.3 s in 6-D (0.8 s on 20,000 points), ~4 s in 7-D and ~60 s in 8-D. More dimensions give better
# candidates (the hull sees more of the expression space), so the automatic choice is the most that stays
# fast.
MAX_AUTO_HULL_DIMS = 6
MAX_HULL_DIMS = 8
# Relative singular-value threshold below which a principal direction counts as empty.
_RANK_TOL = 1e-9
# A residual gain below this fraction of the database's total variance counts as nothing left to explain.
_GAIN_TOL = 1e-12


def _check_database(C: np.ndarray) -> np.ndarray:
    C = np.asarray(C, dtype=np.float64)
    if C.ndim != 2 or C.shape[0] == 0 or C.shape[1] == 0:
        raise DataError(
            f"the expression database must be a non-empty (n_frames, m) array of appearance vectors, "
            f"got shape {C.shape}; pass one row per frame"
        )
    if not np.all(np.isfinite(C)):
        raise DataError(
            "the expression database contains NaN or infinite values; clean or re-fit those frames"
        )
    return C


def _check_k(k: int, n_frames: int) -> int:
    if isinstance(k, bool) or int(k) != k or k < 1:
        raise UsageError(f"k (the number of key expressions) must be a positive integer, got {k!r}")
    k = int(k)
    if k > n_frames:
        raise UsageError(
            f"k={k} key expressions asked for, but the database has only {n_frames} frames; lower k"
        )
    return k


def principal_scores(C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whitened principal-component scores of a database.

    C: (n_frames, m) float64.
    Returns (scores (n_frames, r) float64, singular values (r,) float64), r the numerical rank of the
    centred database, components in decreasing order of variance, each score column with unit RMS.
    """
    C = _check_database(C)
    X = C - C.mean(axis=0)
    U, s, _ = np.linalg.svd(X, full_matrices=False)
    if s.size == 0 or s[0] == 0.0:
        return np.zeros((C.shape[0], 0)), np.zeros(0)
    r = int(np.count_nonzero(s > _RANK_TOL * s[0]))
    # Fix each component's sign (largest |score| positive) so the scores do not depend on LAPACK's choice.
    U = U[:, :r]
    signs = np.sign(U[np.argmax(np.abs(U), axis=0), np.arange(r)])
    return U * signs * np.sqrt(C.shape[0]), s[:r]


def _hull_vertices(points: np.ndarray) -> np.ndarray:
    """Sorted indices of the convex-hull vertices of points (n, d), d >= 1; raises QhullError if flat."""
    if points.shape[1] == 1:
        x = points[:, 0]
        return np.unique([int(np.argmin(x)), int(np.argmax(x))])
    return np.sort(ConvexHull(points).vertices)


def _hull_layers(points: np.ndarray, n_wanted: int) -> list[np.ndarray]:
    """Peel convex-hull layers (outermost first) until they hold at least n_wanted points.

    points: (n, d). Returns a list of index arrays into points. A remainder too flat for Qhull becomes
    the last layer whole.
    """
    remaining = np.arange(points.shape[0])
    layers: list[np.ndarray] = []
    total = 0
    while total < n_wanted and remaining.size:
        if remaining.size <= points.shape[1] + 1:
            layer = remaining
        else:
            try:
                layer = remaining[_hull_vertices(points[remaining])]
            except QhullError:
                layer = remaining
        layers.append(layer)
        total += layer.size
        remaining = np.setdiff1d(remaining, layer, assume_unique=True)
    return layers


class _AffineResidual:
    """The database's residual after projection onto the affine hull of the frames chosen so far.

    Gram-Schmidt by deflation: each added frame's residual direction is projected out of every row.
    Private scratch for the greedy loop in _greedy, which owns the loop.
    """

    def __init__(self, C: np.ndarray, origin: int):
        self.R = C - C[origin]  # (n_frames, m) residuals of every frame
        # Residual norms below this are round-off: such a frame adds no direction.
        self.tiny = 1e-9 * max(float(np.sqrt(np.mean(np.sum((C - C.mean(axis=0)) ** 2, axis=1)))), 1e-300)

    def add(self, index: int) -> None:
        u = self.R[index].copy()
        norm = np.linalg.norm(u)
        if norm <= self.tiny:
            return
        u /= norm
        self.R -= np.outer(self.R @ u, u)

    def gains(self, candidates: np.ndarray) -> np.ndarray:
        """How much of the database's residual energy adding each candidate would remove. (n_cand,)"""
        V = self.R[candidates]  # residual direction of each candidate
        norms = np.linalg.norm(V, axis=1)
        ok = norms > self.tiny
        out = np.zeros(candidates.size)
        if np.any(ok):
            U = V[ok] / norms[ok, None]
            out[ok] = np.sum((self.R @ U.T) ** 2, axis=0)
        return out

    def distances(self, candidates: np.ndarray) -> np.ndarray:
        """Distance of each candidate from the affine hull of the chosen frames. (n_cand,)"""
        return np.linalg.norm(self.R[candidates], axis=1)


def _min_distances(C: np.ndarray, chosen: list[int]) -> np.ndarray:
    d = np.full(C.shape[0], np.inf)
    for i in chosen:
        d = np.minimum(d, np.linalg.norm(C - C[i], axis=1))
    return d


def _greedy(C: np.ndarray, k: int, pools: list[np.ndarray], first: int, score: str) -> np.ndarray:
    """Greedy choice of k frames, taking each pool whole before drawing from the next.

    C: (n_frames, m). pools: index arrays whose sizes sum to >= k; all but the last are taken whole, the
    last one as far as needed; within a pool the order is by score ("gain": database residual energy
    removed, "volume": distance from the affine hull, i.e. simplex volume growth, "farthest": distance to
    the nearest chosen frame). Once the chosen frames span everything (no candidate adds anything), the
    farthest-point rule takes over. first: the frame to start with (must be in the first pool).
    """
    total = float(np.sum((C - C.mean(axis=0)) ** 2))
    chosen = [first]
    residual = _AffineResidual(C, first)
    mind = np.linalg.norm(C - C[first], axis=1)
    taken = np.zeros(C.shape[0], dtype=bool)
    taken[first] = True
    pool_iter = iter(pools)
    pool = next(pool_iter)
    while len(chosen) < k:
        cand = pool[~taken[pool]]
        if cand.size == 0:
            pool = next(pool_iter)
            continue
        if score == "gain":
            values, tol = residual.gains(cand), _GAIN_TOL * total
        elif score == "volume":
            values, tol = residual.distances(cand) ** 2, _GAIN_TOL * total / C.shape[0]
        else:
            values, tol = np.zeros(cand.size), np.inf
        if np.max(values) > tol:
            pick = int(cand[int(np.argmax(values))])
            residual.add(pick)
        else:
            pick = int(cand[int(np.argmax(mind[cand]))])
        chosen.append(pick)
        taken[pick] = True
        mind = np.minimum(mind, np.linalg.norm(C - C[pick], axis=1))
    return np.asarray(chosen, dtype=np.intp)


def hull_candidates(C: np.ndarray, k: int = 28, n_dims: int | None = None) -> tuple[list[np.ndarray], int]:
    """The candidate layers that select_hull draws from, and the number of principal dimensions used.

    C: (n_frames, m) float64. Returns (layers: list of index arrays into C, outermost hull first; n_dims).
    """
    C = _check_database(C)
    k = _check_k(k, C.shape[0])
    Z, _ = principal_scores(C)
    rank = Z.shape[1]
    if rank == 0:
        raise DataError("every frame of the expression database is the same; it has no extreme expressions")
    if n_dims is None:
        d = min(rank, MAX_AUTO_HULL_DIMS)
    else:
        if isinstance(n_dims, bool) or int(n_dims) != n_dims or not 1 <= n_dims <= MAX_HULL_DIMS:
            raise UsageError(
                f"n_dims must be an integer from 1 to {MAX_HULL_DIMS} (Qhull is impractical beyond), "
                f"got {n_dims!r}; or leave it unset to choose automatically"
            )
        d = min(int(n_dims), rank)
    return _hull_layers(Z[:, :d], k), d


HULL_ORDERS = ("gain", "volume", "farthest")


def select_hull(
    C: np.ndarray,
    k: int = 28,
    n_dims: int | None = None,
    rng: np.random.Generator | None = None,
    order: str = "gain",
) -> np.ndarray:
    """The k extreme expressions: convex-hull vertices of the database in its leading principal dimensions.

    C: (n_frames, m) float64 appearance vectors. Returns (k,) intp frame indices, in the order chosen.

    What it does, exactly:

    1. Principal component analysis of the centred database; the scores are whitened (unit variance per
       component). Hull vertices are invariant under invertible affine maps, so whitening changes nothing
       but Qhull's numerics.
    2. Qhull (scipy.spatial.ConvexHull) on the scores in the first ``n_dims`` principal dimensions. When
       ``n_dims`` is None it is ``min(rank, MAX_AUTO_HULL_DIMS)`` = at most 6 (Qhull stays under a second
       on 20,000 frames and typically finds hundreds of vertices); an explicit ``n_dims`` may go up to
       ``MAX_HULL_DIMS`` and is capped at the rank. Data of rank <= n_dims are handled exactly: the
       candidates are then the true hull vertices of the database.
    3. If the hull has fewer than k vertices, peel: remove it and take the hull of the remaining frames as
       the next layer, until the layers hold k frames. Outer layers are taken whole.
    4. Rank the candidates of the last layer needed (the hull itself when it has >= k vertices), in the
       full m-dimensional space: start at the candidate farthest from the database mean (the most extreme
       expression), then repeatedly take, by ``order``:

       - "gain" (default): the candidate that most reduces the residual of all frames projected onto the
         affine hull of the chosen ones (the criterion of reconstruction_error with all modes);
       - "volume": the candidate farthest from that affine hull (the chosen simplex grows most);
       - "farthest": the candidate farthest from its nearest chosen frame (spread; tends to do best on
         convex_reconstruction_error).

       For "gain" and "volume", once the chosen frames span the whole space, farthest-point order
       decides. Ties go to the lowest frame index.

    With k equal to the number of hull vertices the result is exactly the hull's vertex set. Qhull is
    deterministic, so the result is too; ``rng`` is accepted for a common selector signature and unused.
    """
    del rng
    if order not in HULL_ORDERS:
        raise UsageError(f"unknown hull order {order!r}; choose one of {', '.join(HULL_ORDERS)}")
    C = _check_database(C)
    k = _check_k(k, C.shape[0])
    layers, _ = hull_candidates(C, k, n_dims)
    centred = np.linalg.norm(C - C.mean(axis=0), axis=1)
    first_pool = layers[0]
    first = int(first_pool[int(np.argmax(centred[first_pool]))])
    return _greedy(C, k, layers, first, order)


def select_maxvol(C: np.ndarray, k: int = 28, rng: np.random.Generator | None = None) -> np.ndarray:
    """Greedy maximum volume: each pick is the frame farthest from the affine hull of those already chosen.

    C: (n_frames, m) float64. Returns (k,) intp frame indices, in the order chosen.
    Starts at the frame farthest from the database mean. Each step multiplies the volume of the simplex of
    the chosen frames by the largest possible factor (pivoted Gram-Schmidt, as pivoted QR does on the
    centred database). After m + 1 picks the simplex spans the space; the rest go by farthest point.
    Deterministic; ``rng`` is unused.
    """
    del rng
    C = _check_database(C)
    k = _check_k(k, C.shape[0])
    first = int(np.argmax(np.linalg.norm(C - C.mean(axis=0), axis=1)))
    return _greedy(C, k, [np.arange(C.shape[0])], first, "volume")


def select_farthest(C: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Farthest point sampling: each pick is the frame farthest from its nearest already chosen frame.

    C: (n_frames, m) float64; rng picks the first frame. Returns (k,) intp frame indices, in the order
    chosen. Ties go to the lowest frame index.
    """
    C = _check_database(C)
    k = _check_k(k, C.shape[0])
    chosen = [int(rng.integers(C.shape[0]))]
    mind = _min_distances(C, chosen)
    while len(chosen) < k:
        pick = int(np.argmax(mind))
        chosen.append(pick)
        mind = np.minimum(mind, np.linalg.norm(C - C[pick], axis=1))
    return np.asarray(chosen, dtype=np.intp)


def select_random(C: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k distinct frames drawn uniformly: the baseline the other selectors must beat. (k,) intp."""
    C = _check_database(C)
    k = _check_k(k, C.shape[0])
    return np.asarray(rng.choice(C.shape[0], size=k, replace=False), dtype=np.intp)


SELECTORS = {
    "hull": select_hull,
    "maxvol": select_maxvol,
    "farthest": select_farthest,
    "random": select_random,
}


def _check_indices(C: np.ndarray, indices) -> np.ndarray:
    idx = np.asarray(indices)
    if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
        raise UsageError("indices must be a non-empty 1-D array of integer frame indices")
    if np.any(idx < 0) or np.any(idx >= C.shape[0]):
        raise UsageError(f"frame indices must lie in [0, {C.shape[0]}), got {idx.min()}..{idx.max()}")
    return idx


def _database_rms(C: np.ndarray) -> float:
    scale = float(np.sqrt(np.mean((C - C.mean(axis=0)) ** 2)))
    if scale == 0.0:
        raise DataError(
            "every frame of the expression database is the same; its reconstruction error is undefined"
        )
    return scale


def reconstruction_error(C: np.ndarray, indices, n_modes: int | None = None) -> float:
    """How well an appearance model built from the selected frames alone reconstructs the whole database.

    C: (n_frames, m) float64; indices: (k,) frame indices. The model is a PCA of the selected frames:
    their mean plus their leading ``n_modes`` principal directions (all of them, at most k - 1, when
    None). Every frame is projected onto it (least squares). Returns the RMS residual over all frames
    and parameters divided by the RMS of the centred database: 0 is perfect, 1 is no better than the
    database mean.

    With all modes the model is the affine hull of the selected frames; once k - 1 reaches the rank of
    the database every selection scores 0, so compare selectors with k - 1 below the rank or with
    ``n_modes`` set.
    """
    C = _check_database(C)
    idx = _check_indices(C, indices)
    scale = _database_rms(C)
    S = C[idx]
    mu = S.mean(axis=0)
    _, s, Vt = np.linalg.svd(S - mu, full_matrices=False)
    r = int(np.count_nonzero(s > _RANK_TOL * s[0])) if s.size and s[0] > 0 else 0
    if n_modes is not None:
        if isinstance(n_modes, bool) or int(n_modes) != n_modes or n_modes < 0:
            raise UsageError(f"n_modes must be a non-negative integer or None, got {n_modes!r}")
        r = min(r, int(n_modes))
    X = C - mu
    B = Vt[:r]
    R = X - (X @ B.T) @ B
    return float(np.sqrt(np.mean(R**2)) / scale)


def convex_reconstruction_error(C: np.ndarray, indices) -> float:
    """How well convex combinations of the selected frames reconstruct the whole database.

    C: (n_frames, m) float64; indices: (k,) frame indices. Each frame is replaced by its nearest point in
    the convex hull of the selected frames (non-negative weights summing to one: interpolation between key
    expressions, no extrapolation). Returns the RMS residual divided by the RMS of the centred database.
    Unlike reconstruction_error this stays informative when k exceeds the dimension of the space: it
    rewards selections whose hull encloses the database, which is what extreme expressions are for.
    The sum-to-one constraint is imposed as a heavily weighted extra equation of a non-negative least
    squares problem per frame (scipy.optimize.nnls), accurate to ~1e-6 of the database scale.
    """
    C = _check_database(C)
    idx = _check_indices(C, indices)
    scale = _database_rms(C)
    mu = C.mean(axis=0)
    X = (C - mu) / scale  # unit-RMS coordinates keep the penalty weight meaningful
    S = X[np.unique(idx)]
    weight = 1e3 * max(1.0, float(np.max(np.abs(S))))
    A = np.vstack([S.T, np.full(S.shape[0], weight)])
    total = 0.0
    for x in X:
        w, _ = nnls(A, np.append(x, weight))
        total += float(np.sum((x - S.T @ w) ** 2))
    return float(np.sqrt(total / X.size))
