"""Studio heads: determinism, topology, landmarks on the surface and in iBUG layout, action units."""

import numpy as np
import pytest

from facecast.errors import DataError
from facecast.studio import landmarks as lmk
from facecast.studio.expressions import ACTION_UNITS, N_AUS, weights_from_dict
from facecast.studio.head import PART_SKIN, Identity, make_head, sample_identity


@pytest.fixture(scope="module")
def heads():
    a = make_head(sample_identity(np.random.default_rng(7)))
    b = make_head(sample_identity(np.random.default_rng(8)))
    return a, b


def _au(name, value=1.0):
    return weights_from_dict({name: value})


def test_same_identity_same_head_other_differs(heads):
    a, b = heads
    again = make_head(sample_identity(np.random.default_rng(7)))
    assert np.array_equal(a.neutral, again.neutral)
    assert np.array_equal(a.texture, again.texture)
    assert np.array_equal(a.au_deltas, again.au_deltas)
    assert np.array_equal(a.landmark_bary, again.landmark_bary)
    assert a.identity != b.identity
    assert not np.allclose(a.neutral, b.neutral)
    assert np.mean(np.abs(a.texture.astype(int) - b.texture.astype(int))) > 2.0


def test_sample_identity_is_seeded():
    i1 = sample_identity(np.random.default_rng(3))
    i2 = sample_identity(np.random.default_rng(3))
    i3 = sample_identity(np.random.default_rng(4))
    assert i1 == i2 and i1 != i3
    assert Identity.from_dict(i1.to_dict()) == i1


def test_mesh_is_a_valid_head(heads):
    a, b = heads
    assert a.n_vertices >= 2500
    # Humans share one topology.
    assert np.array_equal(a.faces, b.faces)
    assert a.uv.min() >= 0.0 and a.uv.max() <= 1.0
    assert a.texture.shape[2] == 3 and a.texture.dtype == np.uint8
    v = a.neutral
    width = v[:, 0].max() - v[:, 0].min()
    assert 0.14 < width < 0.2                      # ears included
    assert a.au_deltas.shape == (N_AUS, a.n_vertices, 3)
    # Outward orientation: skin triangle normals point away from the head's axis on average.
    f = a.faces[np.all(a.parts[a.faces] == PART_SKIN, axis=1)].astype(int)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    c = v[f].mean(axis=1)
    radial = c - np.array([0.0, c[:, 1].mean(), 0.0]) * np.array([0, 1, 0])
    assert np.mean(np.sum(n * radial, axis=1) > 0) > 0.95


def test_eye_centres_and_size_are_human(heads):
    lm = heads[0].landmarks(np.zeros(N_AUS))
    right, left = lm[36:42].mean(axis=0), lm[42:48].mean(axis=0)
    d_eye = np.linalg.norm(left - right)
    assert 0.05 < d_eye < 0.075
    chin_to_crown = heads[0].neutral[:, 1].max() - lm[8, 1]
    assert 0.2 < chin_to_crown < 0.26


def test_landmarks_follow_the_ibug_layout(heads):
    lm = heads[0].landmarks(np.zeros(N_AUS))
    x, y, z = lm[:, 0], lm[:, 1], lm[:, 2]
    assert np.all(x[36:42] < 0) and np.all(x[42:48] > 0)           # subject's right eye at -x
    assert x[36] < x[39] < 0 < x[42] < x[45]                         # outer/inner corners
    assert np.all(x[17:22] < 0) and np.all(x[22:27] > 0)
    assert x[17] < x[21] and x[22] < x[26]
    assert np.all(np.diff(x[0:17]) > 0)                               # jaw from image left to right
    assert abs(x[8]) < 0.003 and y[8] == pytest.approx(y[0:17].min())
    assert np.all(np.diff(y[27:31]) < 0) and z[30] == pytest.approx(z.max())  # nose bridge down to the tip
    assert np.all(np.diff(x[31:36]) > 0)
    assert y[37] > y[41] and y[38] > y[40] and y[43] > y[47] and y[44] > y[46]
    assert np.all(y[17:27].min() > y[36:48].max())                    # brows above eyes
    assert x[48] < x[51] < x[54] and y[51] > y[62] > y[57]
    assert y[33] > y[51] > y[57] > y[8]
    assert np.allclose(lm[62], lm[66], atol=1e-9)                      # lips closed at rest


def test_landmarks_lie_on_the_skin_and_track_the_vertices(heads):
    a = heads[0]
    w = weights_from_dict({"jaw_open": 0.6, "lip_corner_pull_left": 0.8, "eye_close_right": 0.5})
    v = a.vertices(w)
    lm = a.landmarks(w)
    ref = np.array([sum(a.landmark_bary[k, j] * v[a.faces[a.landmark_faces[k], j]] for j in range(3))
                    for k in range(68)])
    assert np.allclose(lm, ref, atol=1e-12)
    assert np.all(a.parts[a.faces[a.landmark_faces]] == PART_SKIN)
    assert np.all(a.landmark_bary >= -1e-9) and np.allclose(a.landmark_bary.sum(axis=1), 1.0)
    skin_faces = np.nonzero(np.all(a.parts[a.faces] == PART_SKIN, axis=1))[0]
    f, b = lmk.bind_to_surface(lm, v, a.faces, candidates=skin_faces)
    back = lmk.surface_points(v, a.faces, f, b)
    assert np.max(np.linalg.norm(back - lm, axis=1)) < 1e-7


def test_vertices_are_linear_in_the_weights(heads):
    a = heads[0]
    rng = np.random.default_rng(0)
    w = rng.uniform(0, 1, N_AUS)
    ref = a.neutral.copy()
    for k in range(N_AUS):
        ref += w[k] * a.au_deltas[k]
    assert np.allclose(a.vertices(w), ref, atol=1e-12)
    m = a.mesh(w)
    assert np.allclose(m.vertices, ref, atol=1e-6) and np.array_equal(m.faces, a.faces)
    with pytest.raises(DataError):
        a.vertices(np.zeros(N_AUS + 1))
    with pytest.raises(DataError):
        a.landmarks(np.full(N_AUS, np.nan))


def _dist(lm, i, j):
    return float(np.linalg.norm(lm[i] - lm[j]))


@pytest.mark.parametrize("which", [0, 1])
def test_jaw_open_parts_the_lips(heads, which):
    a = heads[which]
    lm0, lm1 = a.landmarks(np.zeros(N_AUS)), a.landmarks(_au("jaw_open"))
    assert _dist(lm0, 62, 66) < 1e-6 and _dist(lm1, 62, 66) > 0.012
    assert _dist(lm1, 51, 57) > _dist(lm0, 51, 57) + 0.012
    assert lm1[8, 1] < lm0[8, 1] - 0.015                               # chin drops
    assert np.allclose(lm1[17:48], lm0[17:48], atol=1e-9)             # upper face still


@pytest.mark.parametrize("side,pairs", [("right", ((37, 41), (38, 40))), ("left", ((43, 47), (44, 46)))])
def test_eye_close_brings_the_lids_together(heads, side, pairs):
    a = heads[0]
    lm0 = a.landmarks(np.zeros(N_AUS))
    lm1 = a.landmarks(_au(f"eye_close_{side}"))
    lmh = a.landmarks(_au(f"eye_close_{side}", 0.5))
    for i, j in pairs:
        assert _dist(lm0, i, j) > 0.006
        assert _dist(lm1, i, j) < 1e-6
        assert 0.3 * _dist(lm0, i, j) < _dist(lmh, i, j) < 0.7 * _dist(lm0, i, j)
    other = (42, 48) if side == "right" else (36, 42)
    assert np.allclose(lm1[other[0]:other[1]], lm0[other[0]:other[1]], atol=1e-9)


def test_each_action_unit_moves_its_landmarks(heads):
    a = heads[0]
    lm0 = a.landmarks(np.zeros(N_AUS))

    def moved(name):
        return a.landmarks(_au(name)) - lm0

    d = moved("lip_corner_pull_left")
    assert d[54, 1] > 0.004 and abs(d[48, 1]) < 0.001 and d[54, 0] > 0.002
    d = moved("lip_corner_pull_right")
    assert d[48, 1] > 0.004 and abs(d[54, 1]) < 0.001 and d[48, 0] < -0.002
    d = moved("lip_stretch")
    assert d[54, 0] > 0.004 and d[48, 0] < -0.004
    lp = a.landmarks(_au("lip_pucker"))
    assert _dist(lp, 48, 54) < _dist(lm0, 48, 54) - 0.006 and d[62, 2] < moved("lip_pucker")[62, 2]
    assert _dist(a.landmarks(_au("lip_press")), 51, 57) < _dist(lm0, 51, 57) - 0.003
    d = moved("upper_lip_raise")
    assert d[51, 1] > 0.003 and d[62, 1] > 0.003 and abs(d[66, 1]) < 0.001
    d = moved("lower_lip_depress")
    assert d[57, 1] < -0.004 and d[66, 1] < -0.004 and abs(d[62, 1]) < 0.001
    d = moved("inner_brow_raise")
    assert d[21, 1] > 0.004 and d[22, 1] > 0.004 and d[21, 1] > d[17, 1]
    d = moved("outer_brow_raise")
    assert d[17, 1] > 0.003 and d[26, 1] > 0.003 and d[17, 1] > d[21, 1]
    d = moved("brow_lower")
    assert d[19, 1] < -0.003 and d[24, 1] < -0.003 and d[21, 0] > 0 and d[22, 0] < 0
    d = moved("cheek_raise")
    assert d[41, 1] > 0 and d[46, 1] > 0 and np.abs(d[48:68]).max() < 0.003
    d = moved("nose_wrinkle")
    assert d[31, 1] > 0.001 and d[35, 1] > 0.001
    assert moved("mouth_left")[62, 0] > 0.005 and moved("mouth_right")[62, 0] < -0.005


def test_action_units_are_local(heads):
    a = heads[0]
    back = a.neutral[:, 2] < -0.04
    crown = a.neutral[:, 1] > a.neutral[:, 1].max() - 0.03
    for k, name in enumerate(ACTION_UNITS):
        mag = np.linalg.norm(a.au_deltas[k], axis=1)
        assert mag.max() > 0.002, name
        assert mag[back | crown].max() < 1e-9, name


def test_landmark_projection_lands_on_the_rendered_surface(heads):
    from facecast.geometry import Camera
    from facecast.gl.render import render

    a = heads[1]
    w = weights_from_dict({"jaw_open": 0.3, "lip_corner_pull_left": 0.5})
    cam = Camera.look_at((0.0, 0.0, 0.5), (0.0, -0.02, 0.0), focal_px=800.0, width=320, height=320)
    res = render(a.mesh(w), cam)
    px, z = cam.project(a.landmarks(w))
    # Not the grazing jaw contour. Lid and inner-lip landmarks sit on hole borders, so look at the
    # 3x3 pixel neighbourhood for the surface they lie on.
    inner = list(range(17, 68))
    u, v = np.rint(px[inner]).astype(int).T
    errs = []
    for k, (uu, vv) in enumerate(zip(u, v, strict=True)):
        patch = res.depth[vv - 1:vv + 2, uu - 1:uu + 2]
        errs.append(np.min(np.abs(patch - z[inner][k])))
    errs = np.array(errs)
    assert np.median(errs) < 0.001
    assert np.all(errs < 0.003)
