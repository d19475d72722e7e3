"""Single-objective genetic algorithm (SOAAM, paper sec. 4.2.1) in ask/tell style, and the
reproduction operators it shares with NSGA-II: tournament selection, then either the paper's two-point
crossover and Gaussian mutation or Deb's simulated binary crossover (SBX) and polynomial mutation, genes
kept within their bounds.

The caller owns the loop::

    state = ga_init(low, high, 100, rng)
    while ...:
        X = ga_ask(state, rng)          # (n, d) chromosomes to evaluate
        state = ga_tell(state, X, f(X))  # f: (n, d) -> (n,), lower is better

States are frozen values; nothing is remembered between calls except what the state carries.
Survival is (mu + lambda): parents and offspring compete and the best ``pop_size`` survive, which is
elitist (the best chromosome is never lost) and the same replacement NSGA-II uses, so SOAAM and
MOAAM differ only in how they rank.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numba import njit

from ..errors import UsageError


def frozen(a, dtype=np.float64) -> np.ndarray:
    """A read-only copy of ``a`` as ``dtype``: the arrays inside the frozen optimizer states."""
    arr = np.array(a, dtype=dtype, copy=True)
    arr.setflags(write=False)
    return arr


CROSSOVERS = ("two_point", "sbx")
MUTATIONS = ("gaussian", "polynomial")


@dataclass(frozen=True)
class Operators:
    """Reproduction settings shared by GA and NSGA-II.

    crossover: "two_point" (the paper's: a contiguous gene segment swapped) or "sbx" (simulated binary
    crossover, Deb & Agrawal 1995, bounded form: each gene of a pair, with chance ``sbx_gene_prob``, spread
    about the parents' mean by a factor drawn with index ``eta_crossover``; larger eta: children
    closer to their parents). crossover_prob: chance a parent pair is crossed (else children are copies).
    mutation: "gaussian" (the paper's: N(0, (mutation_sigma * range)^2)) or "polynomial" (Deb's bounded
    polynomial mutation with index ``eta_mutation``; steps shrink near the bounds, never leave them).
    mutation_prob: per-gene mutation chance; None -> 1 / n_genes.
    mutation_sigma: Gaussian step as a fraction of each gene's range, scalar or (d,).
    tournament_size: contestants per tournament.
    """

    crossover_prob: float = 0.9
    mutation_prob: float | None = None
    mutation_sigma: float | tuple = 0.1
    tournament_size: int = 2
    crossover: str = "two_point"
    mutation: str = "gaussian"
    eta_crossover: float = 15.0
    eta_mutation: float = 20.0
    sbx_gene_prob: float = 0.5

    def __post_init__(self) -> None:
        if self.crossover not in CROSSOVERS:
            raise UsageError(f"crossover must be one of {CROSSOVERS}, got {self.crossover!r}")
        if self.mutation not in MUTATIONS:
            raise UsageError(f"mutation must be one of {MUTATIONS}, got {self.mutation!r}")
        if not (self.eta_crossover >= 0 and self.eta_mutation >= 0):
            raise UsageError(f"the distribution indices must be >= 0, got eta_crossover {self.eta_crossover} "
                             f"and eta_mutation {self.eta_mutation}")


DEFAULT_OPS = Operators()


def check_bounds(low, high) -> tuple[np.ndarray, np.ndarray]:
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    if low.shape != high.shape or low.size == 0:
        raise UsageError(f"bounds low {low.shape} and high {high.shape} must be equal, non-empty vectors")
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high >= low)):
        raise UsageError("bounds must be finite with high >= low for every gene")
    return low, high


def initial_population(low, high, pop_size: int, rng: np.random.Generator, seed=None,
                       seed_sigma=None) -> np.ndarray:
    """A first population, (pop_size, d).

    Without ``seed``: uniform in the box. With ``seed`` (d,) or (k, d): the seeds themselves, then
    Gaussian perturbations of them with ``seed_sigma`` (scalar or (d,), in gene units; default a
    tenth of the range), clipped to the box. Used by the tracker to start around the last solution.
    """
    low, high = check_bounds(low, high)
    if pop_size < 2:
        raise UsageError(f"population size must be at least 2, got {pop_size}")
    d = low.size
    if seed is None:
        return low + rng.random((pop_size, d)) * (high - low)
    seeds = np.atleast_2d(np.asarray(seed, dtype=np.float64))
    if seeds.shape[1] != d:
        raise UsageError(f"seed chromosomes have {seeds.shape[1]} genes, the bounds have {d}")
    sigma = 0.1 * (high - low) if seed_sigma is None else np.broadcast_to(
        np.asarray(seed_sigma, dtype=np.float64), (d,))
    k = min(len(seeds), pop_size)
    pick = np.arange(pop_size - k) % len(seeds)
    rest = seeds[pick] + rng.normal(size=(pop_size - k, d)) * sigma
    return np.clip(np.vstack([seeds[:k], rest]), low, high)


def tournament(keys: np.ndarray, n: int, rng: np.random.Generator, size: int = 2) -> np.ndarray:
    """Indices of ``n`` tournament winners; keys: (pop,) where smaller wins (ties: first drawn)."""
    contestants = rng.integers(0, len(keys), size=(n, size))
    return contestants[np.arange(n), np.argmin(keys[contestants], axis=1)]


def two_point_crossover(A: np.ndarray, B: np.ndarray, prob: float, rng: np.random.Generator
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Swap a contiguous gene segment between each row pair. A, B: (n, d) -> two (n, d) children."""
    n, d = A.shape
    cuts = np.sort(rng.integers(0, d + 1, size=(n, 2)), axis=1)
    idx = np.arange(d)
    swap = (idx >= cuts[:, :1]) & (idx < cuts[:, 1:]) & (rng.random((n, 1)) < prob)
    return np.where(swap, B, A), np.where(swap, A, B)


def gaussian_mutation(X: np.ndarray, low: np.ndarray, high: np.ndarray, prob: float, sigma,
                      rng: np.random.Generator) -> np.ndarray:
    """Add N(0, (sigma * range)^2) to each gene with chance ``prob``, then clip. X: (n, d) -> (n, d)."""
    n, d = X.shape
    step = rng.normal(size=(n, d)) * (np.asarray(sigma, dtype=np.float64) * (high - low))
    hit = rng.random((n, d)) < prob
    # a child must differ from its parents: rows without a mutated gene get one
    none = ~hit.any(axis=1)
    hit[np.flatnonzero(none), rng.integers(0, d, size=int(none.sum()))] = True
    return np.clip(X + np.where(hit, step, 0.0), low, high)


def _sbx_spread(u: np.ndarray, alpha: np.ndarray, eta: float) -> np.ndarray:
    """The bounded SBX spread factor beta_q for uniforms u and the bound terms alpha (same shapes)."""
    e = 1.0 / (eta + 1.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inner = np.where(u <= 1.0 / alpha, u * alpha, 1.0 / np.maximum(2.0 - u * alpha, 1e-300))
        return np.power(np.maximum(inner, 0.0), e)


def sbx_crossover(A: np.ndarray, B: np.ndarray, low: np.ndarray, high: np.ndarray, prob: float, eta: float,
                  gene_prob: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Simulated binary crossover, bounded form. A, B: (n, d) parent pairs -> two (n, d) children.

    A pair is crossed with chance ``prob``, each of its genes with chance ``gene_prob`` (genes where the
    parents agree stay); a crossed gene's two children lie symmetrically about the parents' mean, at a
    spread drawn so that children stay within [low, high]; which child goes to which side is a coin.
    """
    n, d = A.shape
    y1, y2 = np.minimum(A, B), np.maximum(A, B)
    gap = y2 - y1
    cross = (rng.random((n, 1)) < prob) & (rng.random((n, d)) < gene_prob) & (gap > 1e-14)
    u = rng.random((n, d))
    flip = rng.random((n, d)) < 0.5
    safe = np.where(gap > 1e-14, gap, 1.0)
    with np.errstate(over="ignore", divide="ignore"):
        alpha_lo = 2.0 - np.power(1.0 + 2.0 * (y1 - low) / safe, -(eta + 1.0))
        alpha_hi = 2.0 - np.power(1.0 + 2.0 * (high - y2) / safe, -(eta + 1.0))
    mid = 0.5 * (y1 + y2)
    c_lo = np.clip(mid - 0.5 * _sbx_spread(u, alpha_lo, eta) * gap, low, high)
    c_hi = np.clip(mid + 0.5 * _sbx_spread(u, alpha_hi, eta) * gap, low, high)
    first, second = np.where(flip, c_hi, c_lo), np.where(flip, c_lo, c_hi)
    return np.where(cross, first, A), np.where(cross, second, B)


def polynomial_mutation(X: np.ndarray, low: np.ndarray, high: np.ndarray, prob: float, eta: float,
                        rng: np.random.Generator) -> np.ndarray:
    """Deb's bounded polynomial mutation of each gene with chance ``prob``. X: (n, d) -> (n, d).

    The step, a fraction of the gene's range, follows a polynomial density of index ``eta`` scaled so
    the gene stays within [low, high]. Genes with zero range stay.
    """
    n, d = X.shape
    span = high - low
    safe = np.where(span > 0, span, 1.0)
    hit = rng.random((n, d)) < prob
    u = rng.random((n, d))
    e = eta + 1.0
    d_lo = np.clip((X - low) / safe, 0.0, 1.0)
    d_hi = np.clip((high - X) / safe, 0.0, 1.0)
    down = 2.0 * u + (1.0 - 2.0 * u) * np.power(1.0 - d_lo, e)
    up = 2.0 * (1.0 - u) + 2.0 * (u - 0.5) * np.power(1.0 - d_hi, e)
    step = np.where(u <= 0.5, np.power(down, 1.0 / e) - 1.0, 1.0 - np.power(up, 1.0 / e))
    out = X + np.where(hit & (span > 0), step * span, 0.0)
    return np.clip(out, low, high)


def polynomial_index(sigma: float) -> float:
    """The polynomial mutation index whose steps (at mid-range) have standard deviation ``sigma``, a
    fraction of the gene's range: the density (1 - |δ|)^eta on [-1, 1] has variance
    2 / ((eta + 2)(eta + 3)). Lets one step schedule drive either mutation."""
    sigma = float(np.clip(sigma, 1e-4, 0.4))
    return max(0.5 * (np.sqrt(1.0 + 8.0 / sigma ** 2) - 5.0), 0.0)


def scheduled(ops: Operators, sigma: float) -> Operators:
    """``ops`` with its mutation step set to ``sigma`` (a fraction of each gene's range): the Gaussian's
    sigma, or the polynomial index of the same spread (:func:`polynomial_index`)."""
    if ops.mutation == "polynomial":
        return replace(ops, eta_mutation=polynomial_index(sigma))
    return replace(ops, mutation_sigma=sigma)


def reproduce(X: np.ndarray, keys: np.ndarray, n_offspring: int, low: np.ndarray, high: np.ndarray,
              ops: Operators, rng: np.random.Generator) -> np.ndarray:
    """Tournament on ``keys`` (smaller wins), crossover and mutation as ``ops`` says -> (n_offspring, d).

    The paper's operators (two-point crossover, Gaussian mutation) run in compiled code on random
    numbers drawn as :func:`reproduce_reference` draws them, in the same order, so both give the same
    children bit for bit; the other operators run :func:`reproduce_reference`."""
    if ops.crossover != "two_point" or ops.mutation != "gaussian":
        return reproduce_reference(X, keys, n_offspring, low, high, ops, rng)
    X = np.ascontiguousarray(X, dtype=np.float64)
    n, d = X.shape
    n_pairs = (n_offspring + 1) // 2
    # the draws of tournament(), two_point_crossover() and gaussian_mutation(), in their order
    contestants = rng.integers(0, len(keys), size=(2 * n_pairs, ops.tournament_size))
    cuts = rng.integers(0, d + 1, size=(n_pairs, 2))
    cross = rng.random((n_pairs, 1))
    p_m = 1.0 / d if ops.mutation_prob is None else ops.mutation_prob
    normal = rng.normal(size=(n_offspring, d))
    hit = rng.random((n_offspring, d)) < p_m
    none = ~hit.any(axis=1)
    forced = rng.integers(0, d, size=int(none.sum()))
    scale = np.broadcast_to(np.asarray(ops.mutation_sigma, dtype=np.float64) * (high - low), (d,))
    out = np.empty((n_offspring, d))
    low = np.ascontiguousarray(low, dtype=np.float64)
    high = np.ascontiguousarray(high, dtype=np.float64)
    keys = np.asarray(keys, dtype=np.float64)
    _paper_children(X, keys, contestants, cuts, cross, float(ops.crossover_prob), normal,
                    np.ascontiguousarray(scale), hit, forced, low, high, out)
    return out


@njit(cache=True)
def _paper_children(X, keys, contestants, cuts, cross, crossover_prob, normal, scale, hit, forced, low, high,
                    out):  # pragma: no cover
    """The children of :func:`reproduce` with the paper's operators from their random draws, the same
    arithmetic as tournament(), two_point_crossover() and gaussian_mutation() (np.clip's rule included)."""
    n_sel, size = contestants.shape
    n_pairs = n_sel // 2
    d = X.shape[1]
    parents = np.empty(n_sel, dtype=np.int64)
    for i in range(n_sel):  # np.argmin: the first smallest key (a NaN counts as smallest)
        best = contestants[i, 0]
        kb = keys[best]
        for j in range(1, size):
            c = contestants[i, j]
            kc = keys[c]
            if not np.isnan(kb) and (kc < kb or np.isnan(kc)):
                best, kb = c, kc
        parents[i] = best
    k = 0
    for r in range(out.shape[0]):
        pair = r if r < n_pairs else r - n_pairs
        a = parents[pair] if r < n_pairs else parents[n_pairs + pair]
        b = parents[n_pairs + pair] if r < n_pairs else parents[pair]
        lo = min(cuts[pair, 0], cuts[pair, 1])
        hi = max(cuts[pair, 0], cuts[pair, 1])
        crossed = cross[pair, 0] < crossover_prob
        any_hit = False
        for j in range(d):
            any_hit = any_hit or hit[r, j]
        extra = -1
        if not any_hit:  # a child must differ from its parents: a row without a mutated gene gets one
            extra = forced[k]
            k += 1
        for j in range(d):
            v = X[b, j] if crossed and lo <= j < hi else X[a, j]
            v = v + (normal[r, j] * scale[j] if hit[r, j] or j == extra else 0.0)
            if not np.isnan(v):
                v = v if v > low[j] else low[j]
                v = v if v < high[j] else high[j]
            out[r, j] = v


def reproduce_reference(X: np.ndarray, keys: np.ndarray, n_offspring: int, low: np.ndarray, high: np.ndarray,
                        ops: Operators, rng: np.random.Generator) -> np.ndarray:
    """:func:`reproduce` from the numpy operators (the reference in tests, and the SBX / polynomial path)."""
    n_pairs = (n_offspring + 1) // 2
    parents = tournament(keys, 2 * n_pairs, rng, ops.tournament_size)
    A, B = X[parents[:n_pairs]], X[parents[n_pairs:]]
    if ops.crossover == "sbx":
        c1, c2 = sbx_crossover(A, B, low, high, ops.crossover_prob, ops.eta_crossover, ops.sbx_gene_prob, rng)
    else:
        c1, c2 = two_point_crossover(A, B, ops.crossover_prob, rng)
    children = np.vstack([c1, c2])[:n_offspring]
    d = X.shape[1]
    p_m = 1.0 / d if ops.mutation_prob is None else ops.mutation_prob
    if ops.mutation == "polynomial":
        return polynomial_mutation(children, low, high, p_m, ops.eta_mutation, rng)
    return gaussian_mutation(children, low, high, p_m, ops.mutation_sigma, rng)


@dataclass(frozen=True, eq=False)
class GAState:
    """A GA population. X: (n, d) sorted best first once evaluated; F: (n,) or None before the first tell;
    low, high: (d,) bounds; generation: tells so far; n_evals: chromosomes evaluated so far."""

    X: np.ndarray
    F: np.ndarray | None
    low: np.ndarray
    high: np.ndarray
    pop_size: int
    generation: int = 0
    n_evals: int = 0
    ops: Operators = field(default=DEFAULT_OPS)

    @property
    def best_x(self) -> np.ndarray:
        return self.X[0]

    @property
    def best_f(self) -> float:
        return float(self.F[0]) if self.F is not None else float("nan")


def ga_init(low, high, pop_size: int, rng: np.random.Generator, *, seed=None, seed_sigma=None,
            ops: Operators = DEFAULT_OPS) -> GAState:
    """A new, unevaluated GA state; the first :func:`ga_ask` returns its initial population."""
    low, high = check_bounds(low, high)
    X = initial_population(low, high, pop_size, rng, seed=seed, seed_sigma=seed_sigma)
    return GAState(X=frozen(X), F=None, low=frozen(low), high=frozen(high), pop_size=int(pop_size),
                   ops=ops)


def ga_from_population(X, F, low, high, *, generation: int = 0, n_evals: int = 0,
                       ops: Operators = DEFAULT_OPS) -> GAState:
    """An evaluated GA state from a population (n, d) and its single objective (n,) (used by the switch)."""
    low, high = check_bounds(low, high)
    X = np.asarray(X, dtype=np.float64)
    F = np.asarray(F, dtype=np.float64).reshape(-1)
    order = np.argsort(_nan_last(F), kind="stable")
    return GAState(X=frozen(X[order]), F=frozen(F[order]), low=frozen(low), high=frozen(high),
                   pop_size=len(X), generation=generation, n_evals=n_evals, ops=ops)


def first_occurrence(X: np.ndarray) -> np.ndarray:
    """True for the first copy of every distinct row of X, False for exact duplicates. (n, d) -> (n,) bool.

    Survival ranks clones after every distinct chromosome so that they never crowd the others out. Rows
    compare by their exact bit patterns (as np.unique(X, axis=0) compares them); the first copy is the one
    with the lowest index."""
    X = np.ascontiguousarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise UsageError(f"first_occurrence expects a (n, d) array, got shape {X.shape}")
    return first_rows(X.view(np.uint64))


def first_occurrence_reference(X: np.ndarray) -> np.ndarray:
    """:func:`first_occurrence` through np.unique on the rows as byte strings (the reference in tests)."""
    X = np.ascontiguousarray(X)
    is_first = np.zeros(len(X), dtype=bool)
    if len(X) == 0:
        return is_first
    rows = X.view(np.dtype((np.void, X.dtype.itemsize * X.shape[1]))).ravel()
    _, first = np.unique(rows, return_index=True)
    is_first[first] = True
    return is_first


@njit(cache=True)
def first_rows(bits):  # pragma: no cover
    """first_occurrence on the rows' bit patterns (n, d) uint64: each row against the earlier first copies."""
    n, d = bits.shape
    first = np.ones(n, dtype=np.bool_)
    for i in range(n):
        for j in range(i):
            if not first[j]:
                continue
            same = True
            for k in range(d):
                if bits[i, k] != bits[j, k]:
                    same = False
                    break
            if same:
                first[i] = False
                break
    return first


def _nan_last(F: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(F), F, np.inf)


def ga_ask(state: GAState, rng: np.random.Generator) -> np.ndarray:
    """Chromosomes to evaluate next, (pop_size, d): the initial population, then offspring."""
    if state.F is None:
        return state.X.copy()
    return reproduce(state.X, _nan_last(state.F), state.pop_size, state.low, state.high, state.ops, rng)


def ga_tell(state: GAState, X, F) -> GAState:
    """The next state after evaluating ``X`` (n, d) to ``F`` (n,), lower is better. NaN counts as worst."""
    X = np.asarray(X, dtype=np.float64)
    F = np.asarray(F, dtype=np.float64).reshape(-1)
    if X.ndim != 2 or X.shape[1] != state.low.size or len(F) != len(X):
        raise UsageError(f"tell expects X (n, {state.low.size}) and F (n,), got {X.shape} and {F.shape}")
    n_new = len(F)
    if state.F is not None:
        X = np.vstack([state.X, X])
        F = np.concatenate([state.F, F])
    order = np.lexsort((_nan_last(F), ~first_occurrence(X)))[: state.pop_size]
    return GAState(X=frozen(X[order]), F=frozen(F[order]), low=state.low, high=state.high,
                   pop_size=state.pop_size, generation=state.generation + 1,
                   n_evals=state.n_evals + n_new, ops=state.ops)
