"""Key-expression selection: hull vertices on known point sets, determinism, and reconstruction quality."""

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from facecast.errors import DataError, UsageError
from facecast.retarget.select import (
    convex_reconstruction_error,
    hull_candidates,
    principal_scores,
    reconstruction_error,
    select_farthest,
    select_hull,
    select_maxvol,
    select_random,
)

CORNERS = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])


def cube_cloud(rng, n_inside=300):
    """Points strictly inside a cube plus its 8 corners, shuffled. Returns (points (n, 3), corner indices)."""
    pts = np.vstack([rng.uniform(-0.9, 0.9, size=(n_inside, 3)), CORNERS])
    order = rng.permutation(pts.shape[0])
    pts = pts[order]
    corner_idx = np.flatnonzero(order >= n_inside)
    return pts, corner_idx


def au_database(rng, n=1500, n_aus=16, m=30, noise=0.02):
    """Frames that activate 1-3 action units each, mapped linearly into an m-D appearance space."""
    W = np.zeros((n, n_aus))
    for i in range(n):
        j = rng.choice(n_aus, size=int(rng.integers(1, 4)), replace=False)
        W[i, j] = rng.uniform(0.0, 1.0, size=j.size)
    B = rng.standard_normal((n_aus, m)) * np.linspace(2.0, 0.3, m)
    return W @ B + noise * rng.standard_normal((n, m))


@pytest.mark.parametrize("order", ["gain", "volume", "farthest"])
def test_hull_of_cube_is_its_corners(order):
    pts, corners = cube_cloud(np.random.default_rng(0))
    idx = select_hull(pts, k=8, order=order)
    assert idx.shape == (8,)
    assert set(idx.tolist()) == set(corners.tolist())


@pytest.mark.parametrize("dim", [2, 3])
def test_hull_equals_qhull_vertices(dim):
    pts = np.random.default_rng(dim).standard_normal((400, dim))
    vertices = ConvexHull(pts).vertices
    idx = select_hull(pts, k=len(vertices))
    assert sorted(idx.tolist()) == sorted(vertices.tolist())


def test_regular_polygon_vertices_found_among_disc_points():
    rng = np.random.default_rng(3)
    angles = 2 * np.pi * np.arange(7) / 7 + 0.3
    polygon = np.c_[np.cos(angles), np.sin(angles)]
    r = np.cos(np.pi / 7) * np.sqrt(rng.uniform(0.0, 0.99, 500))  # inside the inscribed circle
    t = rng.uniform(0.0, 2 * np.pi, 500)
    pts = np.vstack([np.c_[r * np.cos(t), r * np.sin(t)], polygon])
    assert sorted(select_hull(pts, k=7).tolist()) == list(range(500, 507))


def test_hull_is_affine_invariant_in_higher_dimension():
    rng = np.random.default_rng(4)
    pts, corners = cube_cloud(rng)
    embed = rng.standard_normal((3, 12))
    C = pts @ embed + rng.standard_normal(12)
    idx, d = select_hull(C, k=8), hull_candidates(C, k=8)[1]
    assert d == 3  # the rank of the data
    assert set(idx.tolist()) == set(corners.tolist())


def test_hull_peels_layers_when_the_hull_is_too_small():
    rng = np.random.default_rng(5)
    pts, corners = cube_cloud(rng)
    idx = select_hull(pts, k=11)
    assert len(set(idx.tolist())) == 11
    assert set(idx[:8].tolist()) == set(corners.tolist())
    inner = np.setdiff1d(np.arange(pts.shape[0]), corners)
    second_layer = set(inner[ConvexHull(pts[inner]).vertices].tolist())
    assert set(idx[8:].tolist()) <= second_layer


def test_fewer_than_all_vertices_are_a_subset_of_them():
    pts = np.random.default_rng(6).standard_normal((400, 3))
    vertices = set(ConvexHull(pts).vertices.tolist())
    idx = select_hull(pts, k=10)
    assert len(set(idx.tolist())) == 10
    assert set(idx.tolist()) <= vertices
    # the order is the greedy order, so a smaller k is a prefix of a larger one
    assert np.array_equal(select_hull(pts, k=6), idx[:6])


def test_farthest_hull_order_equals_a_plain_farthest_point_loop_over_the_vertices():
    C = au_database(np.random.default_rng(16), n=400, m=10)
    vertices = hull_candidates(C, k=15)[0][0]
    centred = np.linalg.norm(C - C.mean(axis=0), axis=1)
    chosen = [int(vertices[np.argmax(centred[vertices])])]
    while len(chosen) < 15:
        best, best_d = -1, -1.0
        for v in vertices:  # ascending indices, so the first of equals wins as in the selector
            d = min(np.linalg.norm(C[v] - C[c]) for c in chosen)
            if d > best_d:
                best, best_d = int(v), d
        chosen.append(best)
    assert select_hull(C, 15, order="farthest").tolist() == chosen


def test_hull_on_many_dimensions_uses_at_most_six_and_finds_extremes():
    C = au_database(np.random.default_rng(7), n=800)
    layers, d = hull_candidates(C, k=20)
    assert d == 6
    Z = principal_scores(C)[0][:, :6]
    assert set(layers[0].tolist()) == set(ConvexHull(Z).vertices.tolist())
    idx = select_hull(C, k=20)
    assert set(idx.tolist()) <= set(layers[0].tolist())


def test_selectors_are_deterministic():
    C = au_database(np.random.default_rng(8), n=600)
    assert np.array_equal(select_hull(C, 12), select_hull(C.copy(), 12))
    assert np.array_equal(select_maxvol(C, 12), select_maxvol(C.copy(), 12))
    a = select_farthest(C, 12, np.random.default_rng(1))
    assert np.array_equal(a, select_farthest(C, 12, np.random.default_rng(1)))
    others = [select_farthest(C, 12, np.random.default_rng(s)) for s in range(2, 6)]
    assert any(not np.array_equal(a, b) for b in others)
    r = select_random(C, 12, np.random.default_rng(1))
    assert np.array_equal(r, select_random(C, 12, np.random.default_rng(1)))
    assert not np.array_equal(r, select_random(C, 12, np.random.default_rng(2)))


def test_selections_are_distinct_frames():
    C = au_database(np.random.default_rng(9), n=300, m=8)
    # k above the dimension: the greedy criteria run out and farthest point takes over
    for idx in (select_hull(C, 28), select_maxvol(C, 28), select_farthest(C, 28, np.random.default_rng(0))):
        assert idx.shape == (28,)
        assert len(set(idx.tolist())) == 28


def test_maxvol_first_picks_span_a_simplex():
    pts, corners = cube_cloud(np.random.default_rng(10))
    idx = select_maxvol(pts, 4)
    # the largest tetrahedron inside a cube has corners for vertices
    assert set(idx.tolist()) <= set(corners.tolist())


def test_selectors_reconstruct_better_than_random():
    C = au_database(np.random.default_rng(11))
    k = 10  # below the rank, so the affine model of the picks cannot span everything
    random_err = np.mean(
        [reconstruction_error(C, select_random(C, k, np.random.default_rng(s))) for s in range(8)]
    )
    hull = reconstruction_error(C, select_hull(C, k))
    maxvol = reconstruction_error(C, select_maxvol(C, k))
    farthest = reconstruction_error(C, select_farthest(C, k, np.random.default_rng(0)))
    assert hull < random_err
    assert maxvol < random_err
    assert farthest < random_err


def test_selectors_cover_the_database_better_than_random():
    C = au_database(np.random.default_rng(12), n=500)
    k = 28  # above the rank: the convex reconstruction still tells selections apart
    random_err = np.mean(
        [convex_reconstruction_error(C, select_random(C, k, np.random.default_rng(s))) for s in range(4)]
    )
    assert convex_reconstruction_error(C, select_hull(C, k)) < random_err
    assert convex_reconstruction_error(C, select_maxvol(C, k)) < random_err


def test_reconstruction_error_reference_value():
    C = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    # the model of frames 0 and 1 is the x axis; only frame 3 is off it, by 1
    assert reconstruction_error(C, [0, 1]) == pytest.approx(np.sqrt(2.0 / 7.0))
    assert reconstruction_error(C, [0, 1, 3]) == pytest.approx(0.0, abs=1e-12)
    # no modes: every frame is replaced by the mean of the picks
    expected = np.sqrt(np.mean((C - C[[1, 2]].mean(axis=0)) ** 2) / np.mean((C - C.mean(axis=0)) ** 2))
    assert reconstruction_error(C, [1, 2], n_modes=0) == pytest.approx(expected)


def test_reconstruction_error_equals_a_plain_least_squares_loop():
    rng = np.random.default_rng(13)
    C = rng.standard_normal((60, 9))
    idx = [3, 17, 22, 40, 41]
    S = C[idx]
    base = S[0]
    D = (S[1:] - base).T  # (m, k - 1) directions of the affine hull
    total = 0.0
    for c in C:
        w, *_ = np.linalg.lstsq(D, c - base, rcond=None)
        total += np.sum((c - base - D @ w) ** 2)
    expected = np.sqrt(total / C.size) / np.sqrt(np.mean((C - C.mean(axis=0)) ** 2))
    assert reconstruction_error(C, idx) == pytest.approx(expected, rel=1e-10)


def test_convex_reconstruction_error_reference_values():
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    inside = np.random.default_rng(14).uniform(0.1, 0.9, size=(20, 2))
    C = np.vstack([square, inside])
    assert convex_reconstruction_error(C, [0, 1, 2, 3]) == pytest.approx(0.0, abs=1e-5)
    C2 = np.vstack([square, [[2.0, 0.5]]])  # 1 outside the square's right edge
    expected = np.sqrt(1.0 / C2.size) / np.sqrt(np.mean((C2 - C2.mean(axis=0)) ** 2))
    assert convex_reconstruction_error(C2, [0, 1, 2, 3]) == pytest.approx(expected, rel=1e-4)


def test_user_errors():
    C = np.random.default_rng(15).standard_normal((20, 4))
    with pytest.raises(UsageError):
        select_hull(C, k=21)
    with pytest.raises(UsageError):
        select_hull(C, k=0)
    with pytest.raises(UsageError):
        select_hull(C, k=5, n_dims=9)
    with pytest.raises(UsageError):
        select_hull(C, k=5, order="best")
    with pytest.raises(DataError):
        select_hull(np.ones((10, 3)), k=2)
    bad = C.copy()
    bad[3, 1] = np.nan
    with pytest.raises(DataError):
        select_maxvol(bad, 3)
    with pytest.raises(DataError):
        select_farthest(C[0], 3, np.random.default_rng(0))
    with pytest.raises(UsageError):
        reconstruction_error(C, [0, 20])
