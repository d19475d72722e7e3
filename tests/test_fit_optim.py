"""GA and NSGA-II against pymoo and simple references."""

import numpy as np
import pytest
from pymoo.algorithms.moo.nsga2 import NSGA2
from pymoo.indicators.igd import IGD
from pymoo.operators.survival.rank_and_crowding.metrics import calc_crowding_distance
from pymoo.optimize import minimize
from pymoo.problems import get_problem
from pymoo.util.nds.non_dominated_sorting import NonDominatedSorting

from facecast.errors import UsageError
from facecast.fit import ga, nsga2
from facecast.fit.ga import Operators


def _pymoo_ranks(F):
    ranks = np.empty(len(F), dtype=int)
    for r, front in enumerate(NonDominatedSorting().do(F)):
        ranks[front] = r
    return ranks


@pytest.mark.parametrize("n, m, integer", [(40, 2, False), (100, 3, False), (200, 2, False),
                                           (60, 2, True), (80, 4, True)])
def test_ranks_and_crowding_equal_pymoo(n, m, integer):
    rng = np.random.default_rng(n * 10 + m)
    F = rng.integers(0, 6, size=(n, m)).astype(float) if integer else rng.random((n, m))
    ranks = nsga2.fast_non_dominated_sort(F)
    np.testing.assert_array_equal(ranks, _pymoo_ranks(F))
    for r in range(ranks.max() + 1):
        idx = np.flatnonzero(ranks == r)
        ours = nsga2.crowding_distance(F[idx])
        theirs = calc_crowding_distance(F[idx]) if len(idx) > 2 else np.full(len(idx), np.inf)
        np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-12)


def test_dominance_by_hand():
    F = np.array([[1.0, 1.0], [2.0, 2.0], [1.0, 2.0], [0.0, 3.0], [1.0, 1.0]])
    np.testing.assert_array_equal(nsga2.fast_non_dominated_sort(F), [0, 2, 1, 0, 0])
    D = nsga2.dominance_matrix(F)
    assert D[0, 1] and D[0, 2] and not D[0, 4] and not D[3, 0]


def _run_nsga2(problem, seed, n_gen=200, pop=100):
    ops = Operators(mutation_sigma=0.07, mutation_prob=3.0 / problem.n_var)
    rng = np.random.default_rng(seed)
    state = nsga2.nsga2_init(problem.xl, problem.xu, pop, rng, ops=ops)
    for _ in range(n_gen):  # the initial population counts as generation 1, as in pymoo
        X = nsga2.nsga2_ask(state, rng)
        state = nsga2.nsga2_tell(state, X, problem.evaluate(X))
    return state


@pytest.mark.parametrize("name", ["zdt1", "zdt2", "zdt3"])
def test_zdt_igd_within_1_5x_of_pymoo(name):
    problem = get_problem(name)
    igd = IGD(problem.pareto_front())
    state = _run_nsga2(problem, seed=3)
    assert state.n_evals == 100 * 200
    ours = igd(state.F[state.front()])
    res = minimize(problem, NSGA2(pop_size=100), ("n_gen", 200), seed=3, verbose=False)
    theirs = igd(res.F)
    assert ours <= 1.5 * theirs, (ours, theirs)


def test_nsga2_same_seed_same_result_other_seed_differs():
    problem = get_problem("zdt1")
    a, b, c = (_run_nsga2(problem, s, n_gen=15, pop=40) for s in (5, 5, 6))
    np.testing.assert_array_equal(a.X, b.X)
    np.testing.assert_array_equal(a.F, b.F)
    assert not np.array_equal(a.X, c.X)


def _sphere(X, centre):
    return ((X - centre) ** 2).sum(axis=1)


def _run_ga(seed, n_gen=60, **kw):
    rng = np.random.default_rng(seed)
    low, high = -np.ones(6) * 5, np.ones(6) * 5
    centre = np.array([1.0, -2.0, 0.5, 3.0, -4.0, 0.0])
    state = ga.ga_init(low, high, 50, rng, **kw)
    for _ in range(n_gen):
        X = ga.ga_ask(state, rng)
        state = ga.ga_tell(state, X, _sphere(X, centre))
    return state, centre


def test_ga_converges_on_sphere_and_is_elitist():
    rng = np.random.default_rng(0)
    low, high = -np.ones(6) * 5, np.ones(6) * 5
    centre = np.array([1.0, -2.0, 0.5, 3.0, -4.0, 0.0])
    state = ga.ga_init(low, high, 50, rng)
    best = []
    for _ in range(80):
        X = ga.ga_ask(state, rng)
        assert np.all(X >= low) and np.all(X <= high)
        state = ga.ga_tell(state, X, _sphere(X, centre))
        best.append(state.best_f)
    assert np.all(np.diff(best) <= 0)  # elitism: the best never gets worse
    assert state.best_f < 0.05
    np.testing.assert_allclose(state.best_x, centre, atol=0.2)
    assert np.all(np.diff(state.F) >= 0)  # population kept best first


def test_ga_same_seed_same_result_other_seed_differs():
    a, _ = _run_ga(1, n_gen=10)
    b, _ = _run_ga(1, n_gen=10)
    c, _ = _run_ga(2, n_gen=10)
    np.testing.assert_array_equal(a.X, b.X)
    assert not np.array_equal(a.X, c.X)


def test_seeded_population_contains_seed_and_stays_near():
    rng = np.random.default_rng(0)
    low, high = np.zeros(3), np.ones(3) * 10
    seed = np.array([5.0, 5.0, 5.0])
    state = ga.ga_init(low, high, 30, rng, seed=seed, seed_sigma=0.1)
    np.testing.assert_array_equal(state.X[0], seed)
    assert np.all(np.abs(state.X - seed) < 1.0)
    with pytest.raises(UsageError):
        ga.ga_init(low, high, 30, rng, seed=np.zeros(4))


def test_operators_respect_bounds_and_crossover_swaps_a_segment():
    rng = np.random.default_rng(0)
    A, B = np.zeros((200, 8)), np.ones((200, 8))
    c1, c2 = ga.two_point_crossover(A, B, 1.0, rng)
    np.testing.assert_array_equal(c1 + c2, np.ones((200, 8)))  # genes are exchanged, never mixed
    for row in c1:  # the swapped genes form one contiguous run
        idx = np.flatnonzero(row)
        if idx.size:
            assert idx[-1] - idx[0] + 1 == idx.size
    low, high = np.zeros(8), np.ones(8)
    M = ga.gaussian_mutation(np.full((100, 8), 0.5), low, high, 1.0, 2.0, rng)
    assert np.all(M >= 0) and np.all(M <= 1) and np.any(M == 0) and np.any(M == 1)


def test_tournament_prefers_smaller_keys():
    rng = np.random.default_rng(0)
    keys = np.arange(10, dtype=float)
    wins = ga.tournament(keys, 5000, rng, size=2)
    counts = np.bincount(wins, minlength=10)
    assert counts[0] > counts[5] > counts[9]


def test_switch_to_single_objective_continues_same_population():
    problem = get_problem("zdt1")
    state = _run_nsga2(problem, 0, n_gen=5, pop=40)
    soo = nsga2.to_single_objective(state, 1)
    assert soo.pop_size == 40 and soo.n_evals == state.n_evals and soo.generation == state.generation
    np.testing.assert_array_equal(np.sort(soo.F), np.sort(state.F[:, 1]))
    assert {tuple(x) for x in soo.X} == {tuple(x) for x in state.X}
    sub = nsga2.select_objectives(state, [0])
    assert sub.n_obj == 1
    np.testing.assert_array_equal(sub.rank, nsga2.fast_non_dominated_sort(sub.F))
    assert np.all(np.diff(sub.F[:, 0]) >= 0)  # one objective: rank order is objective order
    with pytest.raises(UsageError):
        nsga2.nsga2_tell(state, state.X, state.F[:, :1])


@pytest.mark.parametrize("n,m,integer", [(1, 2, False), (2, 3, False), (60, 2, False), (80, 2, True),
                                         (50, 3, True), (40, 1, True)])
def test_compiled_rank_and_crowding_equal_the_numpy_pieces(n, m, integer):
    rng = np.random.default_rng(n * 10 + m)
    F = rng.integers(0, 4, size=(n, m)).astype(float) if integer else rng.random((n, m))
    if n > 5:
        F[3, 0] = np.nan
        F[4] = np.inf
    ranks, crowd = nsga2.rank_and_crowding(F)
    ref_ranks, ref_crowd = nsga2.rank_and_crowding_reference(F)
    np.testing.assert_array_equal(ranks, ref_ranks)
    np.testing.assert_allclose(crowd, ref_crowd, rtol=1e-12, atol=0)


def test_first_occurrence_equals_numpy_unique():
    rng = np.random.default_rng(3)
    X = rng.integers(0, 3, size=(60, 4)).astype(float)
    _, first = np.unique(X, axis=0, return_index=True)
    expected = np.zeros(len(X), dtype=bool)
    expected[first] = True
    np.testing.assert_array_equal(ga.first_occurrence(X), expected)


SBX_PM = dict(crossover="sbx", mutation="polynomial")


def _run_zdt4(ops, seed, n_gen=300, pop=100):
    problem = get_problem("zdt4")
    rng = np.random.default_rng(seed)
    state = nsga2.nsga2_init(problem.xl, problem.xu, pop, rng, ops=ops)
    for _ in range(n_gen):
        X = nsga2.nsga2_ask(state, rng)
        state = nsga2.nsga2_tell(state, X, problem.evaluate(X))
    return IGD(problem.pareto_front())(state.F[state.front()])


def _zdt4_ratio(seed):
    problem = get_problem("zdt4")
    ours = _run_zdt4(Operators(mutation_prob=1.0 / problem.n_var, **SBX_PM), seed)
    res = minimize(problem, NSGA2(pop_size=100), ("n_gen", 300), seed=seed, verbose=False)
    return ours, IGD(problem.pareto_front())(res.F)


# ZDT4 (10 variables, 21^9 local fronts) at the budget of the issue: population 100, 300 generations.
# pymoo takes several seconds per run, so the default run checks seed 1 and the long run seeds 2-3.
def test_zdt4_sbx_pm_igd_within_1_5x_of_pymoo():
    ours, theirs = _zdt4_ratio(1)
    assert ours <= 1.5 * theirs, (ours, theirs)


@pytest.mark.long
@pytest.mark.parametrize("seed", [2, 3])
def test_zdt4_sbx_pm_igd_within_1_5x_of_pymoo_other_seeds(seed):
    ours, theirs = _zdt4_ratio(seed)
    assert ours <= 1.5 * theirs, (ours, theirs)


def test_zdt4_paper_operators_stay_on_a_local_front():
    # what the SBX test discriminates: the paper's operators, same budget, stay far off (IGD ~0.4)
    paper = _run_zdt4(Operators(mutation_sigma=0.07, mutation_prob=0.3), 1)
    sbx = _run_zdt4(Operators(mutation_prob=0.1, **SBX_PM), 1)
    assert sbx * 10 < paper, (sbx, paper)


def test_sbx_children_keep_bounds_mean_and_spread_with_eta():
    rng = np.random.default_rng(0)
    low, high = np.zeros(6), np.ones(6)
    A = rng.random((4000, 6)) * 0.5 + 0.25
    B = rng.random((4000, 6)) * 0.5 + 0.25
    c1, c2 = ga.sbx_crossover(A, B, low, high, 1.0, 15.0, 1.0, rng)
    assert np.all(c1 >= 0) and np.all(c1 <= 1) and np.all(c2 >= 0) and np.all(c2 <= 1)
    mid = 0.5 * (A + B)
    assert np.all(np.minimum(c1, c2) <= mid + 1e-12) and np.all(np.maximum(c1, c2) >= mid - 1e-12)
    far1, far2 = ga.sbx_crossover(A, B, low - 1e6, high + 1e6, 1.0, 15.0, 1.0, rng)
    np.testing.assert_allclose(far1 + far2, A + B, atol=1e-6)  # bounds far away: symmetric about the mean
    spread = {}
    for eta in (2.0, 30.0):
        d1, d2 = ga.sbx_crossover(A, B, low, high, 1.0, eta, 1.0, np.random.default_rng(1))
        spread[eta] = np.median(np.abs(np.abs(d1 - d2) / np.maximum(np.abs(A - B), 1e-9) - 1.0))
    assert spread[30.0] < spread[2.0]  # larger index: children nearer their parents
    same, _ = ga.sbx_crossover(A, B, low, high, 0.0, 15.0, 1.0, rng)
    np.testing.assert_array_equal(same, A)  # no crossover: copies


def test_polynomial_mutation_keeps_bounds_and_shrinks_with_eta():
    rng = np.random.default_rng(0)
    low, high = np.array([0.0, -5.0, 2.0]), np.array([1.0, 5.0, 2.0])  # the last gene has no range
    X = np.vstack([np.full((3000, 3), [0.5, 0.0, 2.0]), np.full((3000, 3), [1.0, -5.0, 2.0])])
    steps = {}
    for eta in (3.0, 50.0):
        M = ga.polynomial_mutation(X, low, high, 1.0, eta, np.random.default_rng(2))
        assert np.all(M >= low) and np.all(M <= high)
        np.testing.assert_array_equal(M[:, 2], 2.0)
        steps[eta] = np.std(M[:3000, 1] - X[:3000, 1])
    assert steps[50.0] < steps[3.0]
    M = ga.polynomial_mutation(X, low, high, 0.0, 20.0, rng)
    np.testing.assert_array_equal(M, X)  # chance 0: unchanged
    with pytest.raises(UsageError):
        Operators(crossover="uniform")


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


@pytest.mark.parametrize("case", range(40))
def test_compiled_reproduction_equals_the_numpy_operators_bit_for_bit(case):
    """reproduce() with the paper's operators (compiled) against reproduce_reference() (the numpy
    operators): the same children bit for bit and the generator left in the same state, over population
    and offspring sizes (odd ones too), gene counts, tournament sizes, crossover and mutation chances
    (none: every child gets its one forced gene), per-gene sigmas, tied / infinite / NaN keys, genes at
    their bounds, frozen genes (low == high) and signed zeros."""
    g = np.random.default_rng(case)
    n, d, n_off = int(g.integers(2, 60)), int(g.integers(1, 30)), int(g.integers(1, 70))
    low = g.normal(size=d) - 1.0
    high = low + g.random(d) * 2.0
    if d > 2:
        low[0] = high[0] = 0.0
        high[1] = low[1]
    X = low + g.random((n, d)) * (high - low)
    X = np.where(g.random((n, d)) < 0.1, low, X)
    X = np.where(g.random((n, d)) < 0.1, high, X)
    if d > 2:
        X[:, 0] = -0.0
    keys = g.permutation(n).astype(float) if case % 3 else \
        np.where(g.random(n) < 0.3, np.inf, g.integers(0, 4, n).astype(float))
    if case % 7 == 0:
        keys[0] = np.nan
    ops = Operators(crossover_prob=(0.9, 0.0, 1.0)[case % 3],
                    mutation_prob=(None, 0.25, 0.0, 1.0, 0.05)[case % 5],
                    mutation_sigma=0.1 if case % 2 else tuple(g.random(d) * 0.2),
                    tournament_size=1 + case % 3)
    r1, r2 = np.random.default_rng(case + 1000), np.random.default_rng(case + 1000)
    fast = ga.reproduce(X, keys, n_off, low, high, ops, r1)
    ref = ga.reproduce_reference(X, keys, n_off, low, high, ops, r2)
    assert fast.shape == ref.shape == (n_off, d)
    np.testing.assert_array_equal(_bits(fast), _bits(ref))
    assert r1.random() == r2.random()


@pytest.mark.parametrize("case", range(40))
def test_compiled_survival_equals_the_numpy_pieces(case):
    """distinct_survival (compiled) against first_occurrence_reference() + survival(): the same indices,
    ranks and crowding, with clones, all-clone populations, signed zeros, NaN and infinite objectives and
    more survivors asked for than there are distinct chromosomes."""
    g = np.random.default_rng(case)
    n, d, m = int(g.integers(1, 120)), int(g.integers(1, 8)), int(g.integers(1, 4))
    X = g.integers(0, 3, size=(n, d)).astype(float) if case % 2 else g.random((n, d))
    if case % 5 == 0:
        X[: n // 2] = X[0]
    if case % 7 == 0 and n > 2:
        X[1, 0], X[2, 0] = -0.0, 0.0
    F = g.integers(0, 4, size=(n, m)).astype(float) if case % 3 else g.random((n, m))
    if case % 4 == 0 and n > 3:
        F[2, 0], F[3] = np.nan, np.inf
    F = nsga2.finite_objectives(F)
    k = int(g.integers(1, n + 3))
    fast = nsga2.distinct_survival(X, F, k)
    ref = nsga2.distinct_survival_reference(X, F, k)
    for a, b in zip(fast, ref, strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ga.first_occurrence(X), ga.first_occurrence_reference(X))


def test_nsga2_and_ga_runs_equal_the_numpy_reference_runs(monkeypatch):
    """Whole runs (NSGA-II with the switch to the GA, on a two-objective problem with clones and NaN)
    give the same populations bit for bit through the compiled paths and through the numpy reference."""
    def run():
        rng = np.random.default_rng(5)
        low, high = np.full(6, -1.0), np.full(6, 1.0)
        ops = Operators(crossover_prob=0.9, mutation_prob=0.25, mutation_sigma=0.08)
        state = nsga2.nsga2_init(low, high, 30, rng, seed=np.zeros(6), seed_sigma=0.2, ops=ops)
        for gen in range(12):
            X = nsga2.nsga2_ask(state, rng)
            X[:3] = X[0]  # clones
            F = np.column_stack([np.sum((X - 0.3) ** 2, 1), np.sum((X + 0.3) ** 2, 1)])
            F[gen % 7, 1] = np.nan
            state = nsga2.nsga2_tell(state, X, F)
        gstate = nsga2.to_single_objective(state, 0)
        for _ in range(6):
            X = ga.ga_ask(gstate, rng)
            gstate = ga.ga_tell(gstate, X, np.sum(np.abs(X - 0.1), 1))
        return state, gstate

    fast = run()
    monkeypatch.setattr(ga, "reproduce", ga.reproduce_reference)
    monkeypatch.setattr(nsga2, "reproduce", ga.reproduce_reference)
    monkeypatch.setattr(nsga2, "distinct_survival", nsga2.distinct_survival_reference)
    monkeypatch.setattr(ga, "first_occurrence", ga.first_occurrence_reference)
    ref = run()
    for a, b in zip(fast, ref, strict=True):
        np.testing.assert_array_equal(_bits(a.X), _bits(b.X))
        np.testing.assert_array_equal(_bits(a.F), _bits(b.F))
    np.testing.assert_array_equal(fast[0].rank, ref[0].rank)
    np.testing.assert_array_equal(fast[0].crowd, ref[0].crowd)
