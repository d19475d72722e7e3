"""simplify_lod: quadric-error edge collapses onto original vertices, scored over expressions;
flat parts collapse, what an expression bends keeps its vertices, borders and texture seams hold."""

import numpy as np
import pytest

from facecast.errors import RenderError
from facecast.gl.batch import simplify_lod, texture_detail
from facecast.studio.avatars import make_avatar


def _sheet(n=9, size=0.1):
    """A flat n x n grid of vertices in the z = 0 plane, two triangles per cell (normals +z)."""
    xs = np.linspace(0.0, size, n)
    X, Y = np.meshgrid(xs, xs)
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(n * n)], axis=1)
    faces = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1
            faces += [[a, b, e], [a, e, d]]
    uv = v[:, :2] / size
    return v, np.array(faces), uv


def _area_normals(v, faces):
    return np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])


def test_a_flat_sheet_collapses_to_few_triangles_that_still_cover_it():
    v, faces, uv = _sheet()
    keep, lod = simplify_lod(v, faces, uv, 1e-4)
    assert len(lod) < len(faces) // 4
    assert np.array_equal(keep, np.unique(keep)) and lod.min() >= 0 and lod.max() < len(keep)
    n = _area_normals(v[keep], lod)
    assert np.all(n[:, 2] > 0)                                  # none turned over
    assert np.isclose(0.5 * n[:, 2].sum(), 0.1 * 0.1)            # the same area, no hole
    corners = [0, 8, 72, 80]
    assert set(corners) <= set(keep.tolist())                  # borders only move along themselves
    # tolerance 0: every triangle, the unused vertices left out
    keep0, lod0 = simplify_lod(v, faces, uv, 0.0)
    assert np.array_equal(keep0, np.arange(len(v))) and np.array_equal(lod0, faces)


def _height_error(v, keep, lod, shape):
    """Largest |z| gap between the sheet ``shape`` and its level of detail, at the original
    vertices (the sheet is a height field over its rest x, y)."""
    worst = 0.0
    tri = v[keep][lod][:, :, :2]                                # (g, 3, 2) rest x, y
    for p, z in zip(v[:, :2], shape[:, 2], strict=True):
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        m = np.stack([b - a, c - a], axis=2)                     # (g, 2, 2)
        det = np.linalg.det(m)
        ok = np.abs(det) > 1e-12
        lam = np.zeros((len(tri), 2))
        lam[ok] = np.linalg.solve(m[ok], (p - a)[ok][..., None])[..., 0]
        w = np.concatenate([1 - lam.sum(axis=1, keepdims=True), lam], axis=1)
        inside = ok & np.all(w > -1e-9, axis=1)
        i = np.flatnonzero(inside)[0]
        worst = max(worst, abs(float(w[i] @ shape[keep][lod[i]][:, 2]) - z))
    return worst


def test_an_expression_that_bends_the_sheet_keeps_its_fold():
    v, faces, uv = _sheet()
    bent = v.copy()
    fold = np.isclose(v[:, 0], 0.05)                           # the middle column lifts
    bent[fold, 2] += 0.01
    flat_keep, flat_lod = simplify_lod(v, faces, uv, 1e-4)
    keep, lod = simplify_lod(v, faces, uv, 1e-4, shapes=bent[None])
    assert len(lod) > len(flat_lod)
    assert _height_error(v, flat_keep, flat_lod, bent) > 0.003  # at rest alone the fold is lost
    assert _height_error(v, keep, lod, bent) < 2e-4             # scored in the shape, it stays
    # in the bent shape no triangle turns over either
    assert np.all(_area_normals(bent[keep], lod)[:, 2] > 0)


def test_texture_seams_collapse_on_both_sides_together_and_bad_input_is_refused():
    v, faces, uv = _sheet()
    # split the sheet along its middle row: the row's vertices twice, one copy per side
    n = 9
    row = np.arange(4 * n, 5 * n)
    twins = np.arange(len(v), len(v) + n)
    v2 = np.concatenate([v, v[row]])
    uv2 = np.concatenate([uv, uv[row] + [0.0, 0.01]])
    f2 = faces.copy()
    upper = (v[faces].mean(axis=1)[:, 1] > 0.05)
    remap = np.arange(len(v2))
    remap[row] = twins
    f2[upper] = remap[faces[upper]]
    keep, lod = simplify_lod(v2, f2, uv2, 1e-4)
    g = keep[lod]                                               # original indices
    on_seam = {int(i) for i in row} | {int(i) for i in twins}
    edges = {tuple(sorted((int(a), int(b)))) for t in g for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
             if a in on_seam and b in on_seam}
    lower = {e for e in edges if e[0] in row and e[1] in row}
    upper = {e for e in edges if e[0] in twins and e[1] in twins}
    to_twin = dict(zip(row.tolist(), twins.tolist(), strict=True))
    # the two sides of the seam end at the same places: no crack opens between them
    assert {tuple(sorted((to_twin[a], to_twin[b]))) for a, b in lower} == upper
    assert len(lower) < n - 1                                   # and the straight seam did simplify
    assert np.isclose(0.5 * _area_normals(v2[keep], lod)[:, 2].sum(), 0.1 * 0.1)
    with pytest.raises(RenderError):
        simplify_lod(v, faces, uv[:-1], 1e-3)
    with pytest.raises(RenderError):
        simplify_lod(v, faces, uv, 1e-3, shapes=np.zeros((1, 3, 3)))


def test_the_head_loses_most_triangles_and_keeps_its_eyes():
    head = make_avatar("cartoon")
    n_aus = head.au_deltas.shape[0]
    rest = head.vertices(np.zeros(n_aus))
    shapes = np.stack([head.vertices(w) for w in np.eye(n_aus)])
    keep, lod = simplify_lod(rest, head.faces, head.uv, 0.008, shapes=shapes)
    assert len(lod) < 0.35 * len(head.faces)
    assert np.all((lod[:, 0] != lod[:, 1]) & (lod[:, 1] != lod[:, 2]) & (lod[:, 0] != lod[:, 2]))
    # the eyeballs (small closed pieces) are still there, each with more than a few triangles
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.concatenate([lod[:, [0, 1]], lod[:, [1, 2]]])
    k = len(keep)
    _, label = connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(k, k)),
                                    directed=False)
    sizes = np.bincount(label[lod[:, 0]])
    assert (sizes >= 20).sum() >= 4                             # head, two eyes, mouth
    again = simplify_lod(rest, head.faces, head.uv, 0.008, shapes=shapes)
    assert np.array_equal(again[0], keep) and np.array_equal(again[1], lod)   # deterministic


def test_texture_detail_is_high_on_painted_edges_and_low_on_flat_paint():
    tex = np.full((256, 256, 3), 120, np.uint8)
    tex[:, 128:] = 240                                          # one sharp edge down the middle
    uv = np.array([[0.5, 0.5], [0.1, 0.5], [0.9, 0.5]])
    d = texture_detail(tex, uv, level=2)
    assert d[0] > 10 * max(d[1], d[2], 1e-3)
