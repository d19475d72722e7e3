"""NormalMap: the normals of a linear mesh as a polynomial in its parameters equal batch_normals of
the meshes themselves; the levels of detail that keep what expressions move apart."""

import numpy as np

from facecast.gl.batch import NormalMap, batch_normals, cluster_lod
from facecast.studio.avatars import make_avatar


def _linear_head(n_local=6, seed=0):
    """The studio head's faces with a vertex map: mean (k, 3), D (n, 3k) of a global and a few
    local deformations (each moving the vertices within a small ball)."""
    rng = np.random.default_rng(seed)
    head = make_avatar("cartoon")
    mean = head.vertices(np.zeros(head.au_deltas.shape[0]))
    k = len(mean)
    cols = [rng.normal(0, 0.003, (k, 3))]
    for _ in range(n_local):
        centre = mean[rng.integers(k)]
        near = np.linalg.norm(mean - centre, axis=1) < 0.02
        cols.append(np.where(near[:, None], rng.normal(0, 0.01, (k, 3)), 0.0))
    D = np.stack([c.reshape(-1) for c in cols])
    return mean, D, head.faces


def test_normal_map_equals_batch_normals_of_the_meshes():
    mean, D, faces = _linear_head()
    nm = NormalMap.build(mean, D, faces)
    assert nm is not None
    rng = np.random.default_rng(1)
    C = rng.normal(0, 1.5, (5, len(D)))
    V = mean + (C @ D).reshape(len(C), *mean.shape)
    want = batch_normals(V, faces)
    got = nm.normals(C)
    assert got.shape == want.shape and got.dtype == np.float32
    assert np.abs(got - want).max() < 1e-4
    # the quadratic terms matter: without them the normals are off
    linear_only = NormalMap(nm.pairs[:0], nm.b0, nm.b1, nm.b2[:0]).normals(C)
    assert np.abs(linear_only - want).max() > 1e-2


def test_normal_map_leaves_out_pairs_that_never_share_a_face():
    mean, D, faces = _linear_head(n_local=6, seed=2)
    D = D[1:]                       # local deformations only, some far apart
    nm = NormalMap.build(mean, D, faces)
    n = len(D)
    assert n <= len(nm.pairs) < n * (n + 1) // 2      # every (i, i), not every pair
    C = np.random.default_rng(3).normal(0, 2.0, (3, n))
    V = mean + (C @ D).reshape(len(C), *mean.shape)
    assert np.abs(nm.normals(C) - batch_normals(V, faces)).max() < 1e-4


def test_normal_map_declines_when_batch_normals_would_be_faster():
    mean, D, faces = _linear_head()
    assert NormalMap.build(mean, D, faces, max_terms=len(D) - 1) is None


def test_lod_with_expressions_keeps_apart_what_an_expression_parts():
    # two triangles sharing no vertex, whose near corners touch at rest; an expression parts them
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0],
                  [0.001, 0.001, 0], [1, 1, 0], [-1, 1, 0]], dtype=float) * 0.01 + 0.0051
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    uv = np.full((6, 2), 0.5)
    parted = v.copy()
    parted[3:] += [0.0, 0.03, 0.0]
    keep, _ = cluster_lod(v, faces, uv, 0.005, uv_cell=1.0)
    assert len(keep) == 5                                   # the touching corners merged
    keep, lod = cluster_lod(v, faces, uv, 0.005, uv_cell=1.0, shapes=parted[None])
    assert len(keep) == 6 and len(lod) == 2                 # apart, both triangles kept
    # an expression moving everything alike (or nothing) clusters as at rest
    keep, _ = cluster_lod(v, faces, uv, 0.005, uv_cell=1.0, shapes=np.stack([v + 0.0126, v]))
    assert len(keep) == 5
