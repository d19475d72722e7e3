"""NSGA-II (MOAAM, paper sec. 4.1.1-4.1.2; Deb et al. 2002) in ask/tell style.

Fast non-dominated sort, crowding distance per front, binary tournament on (rank, crowding),
(mu + lambda) survival by fronts then crowding, and the reproduction operators of :mod:`.ga`.
All objectives are minimised; NaN objectives count as +inf. States are frozen values.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..errors import UsageError
from .ga import (
    DEFAULT_OPS,
    GAState,
    Operators,
    check_bounds,
    first_occurrence_reference,
    first_rows,
    frozen,
    ga_from_population,
    initial_population,
    reproduce,
)


def finite_objectives(F) -> np.ndarray:
    F = np.asarray(F, dtype=np.float64)
    if F.ndim == 1:
        F = F[:, None]
    return np.where(np.isnan(F), np.inf, F)


def dominance_matrix(F) -> np.ndarray:
    """D[i, j] is True when point i dominates point j. F: (n, m) -> (n, n) bool."""
    F = finite_objectives(F)
    le = np.all(F[:, None, :] <= F[None, :, :], axis=-1)
    lt = np.any(F[:, None, :] < F[None, :, :], axis=-1)
    return le & lt


def fast_non_dominated_sort(F) -> np.ndarray:
    """Pareto rank of every point, 0 for the non-dominated front. F: (n, m) -> ranks (n,) int."""
    D = dominance_matrix(F)
    n = D.shape[0]
    ranks = np.full(n, -1, dtype=np.int64)
    n_dominators = D.sum(axis=0).astype(np.int64)
    current = np.flatnonzero(n_dominators == 0)
    r = 0
    while current.size:
        ranks[current] = r
        n_dominators -= D[current].sum(axis=0)
        n_dominators[current] = -1  # never selected again
        current = np.flatnonzero(n_dominators == 0)
        r += 1
    return ranks


def crowding_distance(F) -> np.ndarray:
    """Crowding distance of the points of ONE front, F: (n, m) -> (n,).

    Per objective, the gap between each point's two neighbours divided by that objective's range,
    averaged over objectives; the extreme points of any objective get +inf, and fronts of two or
    fewer points are all +inf. An objective with zero range contributes nothing.
    """
    F = finite_objectives(F)
    n, m = F.shape
    if n <= 2:
        return np.full(n, np.inf)
    order = np.argsort(F, axis=0, kind="mergesort")
    Fs = np.take_along_axis(F, order, axis=0)
    span = Fs[-1] - Fs[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        gap = np.vstack([np.full((1, m), np.inf), (Fs[2:] - Fs[:-2]), np.full((1, m), np.inf)])
        gap = np.where(span > 0, gap / np.where(span > 0, span, 1.0), 0.0)
    gap = np.where(np.isnan(gap), 0.0, gap)
    out = np.empty((n, m))
    np.put_along_axis(out, order, gap, axis=0)
    return out.sum(axis=1) / m


def rank_and_crowding_reference(F) -> tuple[np.ndarray, np.ndarray]:
    """:func:`rank_and_crowding` from the numpy pieces, front by front (the reference in tests)."""
    F = finite_objectives(F)
    ranks = fast_non_dominated_sort(F)
    crowd = np.empty(len(F))
    for r in range(ranks.max() + 1 if len(F) else 0):
        idx = np.flatnonzero(ranks == r)
        crowd[idx] = crowding_distance(F[idx])
    return ranks, crowd


@njit(cache=True)
def _rank_crowd_numba(F, ranks, crowd):  # pragma: no cover
    """Fast non-dominated sort and per-front crowding of F (n, m) (NaN already +inf) into ranks (n,)
    and crowd (n,), the same arithmetic as :func:`fast_non_dominated_sort` and :func:`crowding_distance`."""
    n, m = F.shape
    dom = np.zeros((n, n), dtype=np.bool_)
    count = np.zeros(n, dtype=np.int64)
    for i in range(n):
        for j in range(n):
            le = True
            lt = False
            for k in range(m):
                if F[i, k] > F[j, k]:
                    le = False
                    break
                if F[i, k] < F[j, k]:
                    lt = True
            if le and lt:
                dom[i, j] = True
                count[j] += 1
    front = np.empty(n, dtype=np.int64)
    nxt = np.empty(n, dtype=np.int64)
    n_front = 0
    for i in range(n):
        ranks[i] = -1
        if count[i] == 0:
            front[n_front] = i
            n_front += 1
    r = 0
    vals = np.empty(n)
    while n_front > 0:
        for q in range(n_front):
            ranks[front[q]] = r
        # crowding of this front (its members in ascending index order, as np.flatnonzero gives them)
        members = np.sort(front[:n_front])
        if n_front <= 2:
            for q in range(n_front):
                crowd[members[q]] = np.inf
        else:
            for q in range(n_front):
                crowd[members[q]] = 0.0
            for k in range(m):
                for q in range(n_front):
                    vals[q] = F[members[q], k]
                order = np.argsort(vals[:n_front], kind="mergesort")
                lo = vals[order[0]]
                span = vals[order[n_front - 1]] - lo
                for q in range(n_front):
                    if not span > 0:
                        g = 0.0
                    elif q == 0 or q == n_front - 1:
                        g = np.inf / span
                    else:
                        g = (vals[order[q + 1]] - vals[order[q - 1]]) / span
                    if np.isnan(g):
                        g = 0.0
                    crowd[members[order[q]]] += g
            for q in range(n_front):
                crowd[members[q]] /= m
        n_next = 0
        for q in range(n_front):
            i = front[q]
            for j in range(n):
                if dom[i, j]:
                    count[j] -= 1
                    if count[j] == 0:
                        nxt[n_next] = j
                        n_next += 1
        for q in range(n_next):
            front[q] = nxt[q]
        n_front = n_next
        r += 1


def rank_and_crowding(F) -> tuple[np.ndarray, np.ndarray]:
    """Ranks (n,) and crowding distances (n,) computed front by front. F: (n, m)."""
    F = np.ascontiguousarray(finite_objectives(F))
    ranks = np.empty(len(F), dtype=np.int64)
    crowd = np.empty(len(F))
    if len(F):
        _rank_crowd_numba(F, ranks, crowd)
    return ranks, crowd


def survival(F, n_survive: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mu + lambda) survival: whole fronts in rank order, the last one cut by descending crowding.

    F: (n, m) -> (indices (n_survive,) in rank-then-crowding order, their ranks, their crowding).
    """
    ranks, crowd = rank_and_crowding(F)
    order = np.lexsort((-crowd, ranks))[:n_survive]
    return order, ranks[order], crowd[order]


def distinct_survival(X, F, n_survive):
    """:func:`survival` over the distinct chromosomes, exact clones appended only if too few remain.
    X: (n, d), F: (n, m) with NaN already +inf -> (indices (n_survive,), their ranks, their crowding)."""
    X = np.ascontiguousarray(X, dtype=np.float64)
    return _distinct_survival_nb(X.view(np.uint64), np.ascontiguousarray(F, dtype=np.float64), int(n_survive))


@njit(cache=True)
def _distinct_survival_nb(bits, F, n_survive):  # pragma: no cover
    """The compiled :func:`distinct_survival` (bits: the chromosomes' bit patterns, (n, d) uint64): the
    same choices as first_occurrence(), survival() (np.lexsort((-crowd, ranks)) as a stable insertion
    sort) and the clones appended after."""
    first = first_rows(bits)
    n, m = F.shape
    n_u = 0
    for i in range(n):
        n_u += first[i]
    uniq = np.empty(n_u, dtype=np.int64)
    clones = np.empty(n - n_u, dtype=np.int64)
    a = 0
    for i in range(n):
        if first[i]:
            uniq[a] = i
            a += 1
        else:
            clones[i - a] = i
    Fu = np.empty((n_u, m))
    for q in range(n_u):
        for k in range(m):
            Fu[q, k] = F[uniq[q], k]
    ranks = np.empty(n_u, dtype=np.int64)
    crowd = np.empty(n_u)
    if n_u:
        _rank_crowd_numba(Fu, ranks, crowd)
    order = np.empty(n_u, dtype=np.int64)
    for q in range(n_u):  # lower rank first, then larger crowding; ties keep their order
        j = q - 1
        while j >= 0 and (ranks[order[j]] > ranks[q]
                          or (ranks[order[j]] == ranks[q] and -crowd[order[j]] > -crowd[q])):
            order[j + 1] = order[j]
            j -= 1
        order[j + 1] = q
    n_keep = min(n_survive, n_u)
    n_extra = min(max(n_survive - n_keep, 0), n - n_u)
    idx = np.empty(n_keep + n_extra, dtype=np.int64)
    rank = np.empty(n_keep + n_extra, dtype=np.int64)
    crowding = np.empty(n_keep + n_extra)
    top = 0
    for q in range(n_keep):
        idx[q] = uniq[order[q]]
        rank[q] = ranks[order[q]]
        crowding[q] = crowd[order[q]]
        top = max(top, rank[q] + 1)
    for q in range(n_extra):
        idx[n_keep + q] = clones[q]
        rank[n_keep + q] = top
        crowding[n_keep + q] = 0.0
    return idx, rank, crowding


def distinct_survival_reference(X, F, n_survive):
    """:func:`distinct_survival` from the numpy pieces (the reference in tests)."""
    first = first_occurrence_reference(X)
    uniq, clones = np.flatnonzero(first), np.flatnonzero(~first)
    idx, rank, crowd = survival(F[uniq], n_survive)
    idx = uniq[idx]
    if len(idx) < n_survive:
        extra = clones[: n_survive - len(idx)]
        idx = np.concatenate([idx, extra])
        rank = np.concatenate([rank, np.full(len(extra), rank.max() + 1 if len(rank) else 0)])
        crowd = np.concatenate([crowd, np.zeros(len(extra))])
    return idx, rank, crowd


def selection_keys(rank: np.ndarray, crowd: np.ndarray) -> np.ndarray:
    """Tournament keys (smaller wins): lower rank first, then larger crowding."""
    order = np.lexsort((-crowd, rank))
    keys = np.empty(len(rank), dtype=np.float64)
    keys[order] = np.arange(len(rank))
    return keys


@dataclass(frozen=True, eq=False)
class NSGA2State:
    """An NSGA-II population. X: (n, d) in rank-then-crowding order; F: (n, m) or None before the first
    tell; rank, crowd: (n,); low, high: (d,); generation: tells so far; n_evals: chromosomes evaluated."""

    X: np.ndarray
    F: np.ndarray | None
    rank: np.ndarray | None
    crowd: np.ndarray | None
    low: np.ndarray
    high: np.ndarray
    pop_size: int
    generation: int = 0
    n_evals: int = 0
    ops: Operators = field(default=DEFAULT_OPS)

    @property
    def n_obj(self) -> int:
        return 0 if self.F is None else self.F.shape[1]

    def front(self) -> np.ndarray:
        """Indices of the non-dominated chromosomes, (k,)."""
        return np.flatnonzero(self.rank == 0)


def nsga2_init(low, high, pop_size: int, rng: np.random.Generator, *, seed=None, seed_sigma=None,
               ops: Operators = DEFAULT_OPS) -> NSGA2State:
    """A new, unevaluated state; the first :func:`nsga2_ask` returns its initial population."""
    low, high = check_bounds(low, high)
    X = initial_population(low, high, pop_size, rng, seed=seed, seed_sigma=seed_sigma)
    return NSGA2State(X=frozen(X), F=None, rank=None, crowd=None, low=frozen(low), high=frozen(high),
                      pop_size=int(pop_size), ops=ops)


def nsga2_from_population(X, F, low, high, *, generation: int = 0, n_evals: int = 0,
                          ops: Operators = DEFAULT_OPS) -> NSGA2State:
    """An evaluated state from a population X (n, d) and its objectives F (n, m)."""
    low, high = check_bounds(low, high)
    X = np.asarray(X, dtype=np.float64)
    F = finite_objectives(F)
    idx, rank, crowd = survival(F, len(X))
    return NSGA2State(X=frozen(X[idx]), F=frozen(F[idx]), rank=frozen(rank, np.int64),
                      crowd=frozen(crowd), low=frozen(low), high=frozen(high), pop_size=len(X),
                      generation=generation, n_evals=n_evals, ops=ops)


def nsga2_ask(state: NSGA2State, rng: np.random.Generator) -> np.ndarray:
    """Chromosomes to evaluate next, (pop_size, d): the initial population, then offspring."""
    if state.F is None:
        return state.X.copy()
    keys = selection_keys(state.rank, state.crowd)
    return reproduce(state.X, keys, state.pop_size, state.low, state.high, state.ops, rng)


def nsga2_tell(state: NSGA2State, X, F) -> NSGA2State:
    """The next state after evaluating ``X`` (n, d) to ``F`` (n, m)."""
    X = np.asarray(X, dtype=np.float64)
    F = finite_objectives(F)
    if X.ndim != 2 or X.shape[1] != state.low.size or len(F) != len(X):
        raise UsageError(f"tell expects X (n, {state.low.size}) and F (n, m), got {X.shape} and {F.shape}")
    if state.F is not None and F.shape[1] != state.F.shape[1]:
        raise UsageError(f"tell got {F.shape[1]} objectives, the population has {state.F.shape[1]}; "
                         "use select_objectives() to change the objective count")
    n_new = len(X)
    if state.F is not None:
        X = np.vstack([state.X, X])
        F = np.vstack([state.F, F])
    idx, rank, crowd = distinct_survival(X, F, state.pop_size)
    return NSGA2State(X=frozen(X[idx]), F=frozen(F[idx]), rank=frozen(rank, np.int64),
                      crowd=frozen(crowd), low=state.low, high=state.high, pop_size=state.pop_size,
                      generation=state.generation + 1, n_evals=state.n_evals + n_new, ops=state.ops)


def select_objectives(state: NSGA2State, columns) -> NSGA2State:
    """The same population continued on a subset of its objectives (re-ranked, nothing re-evaluated)."""
    if state.F is None:
        raise UsageError("select_objectives needs an evaluated population; tell it first")
    cols = np.atleast_1d(np.asarray(columns, dtype=np.int64))
    return nsga2_from_population(state.X, state.F[:, cols], state.low, state.high,
                                 generation=state.generation, n_evals=state.n_evals, ops=state.ops)


def to_single_objective(state: NSGA2State, column: int) -> GAState:
    """The MOO -> SOO switch: the same population continued by the GA on objective ``column``."""
    if state.F is None:
        raise UsageError("to_single_objective needs an evaluated population; tell it first")
    return ga_from_population(state.X, state.F[:, int(column)], state.low, state.high,
                              generation=state.generation, n_evals=state.n_evals, ops=state.ops)
