"""Reference frame, warp tables and the piecewise-affine warp."""

import numpy as np
import pytest

from facecast.aam.reference import (
    ReferenceFrame,
    photometric_normalise,
    render_texture,
    texture_to_image,
    warp_image,
)
from facecast.aam.template import generic_face_template


@pytest.fixture(scope="module")
def ref():
    return ReferenceFrame.build(generic_face_template()[:, :2], size=40)


def _area(p, q, r):
    return 0.5 * ((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))


def test_tables_equal_a_plain_per_pixel_loop(ref):
    pts = ref.shape_xy
    for row in range(ref.size):
        for col in range(ref.size):
            p = (float(col), float(row))
            found = None
            for t, (i, j, k) in enumerate(ref.triangles):
                a, b, c = pts[i], pts[j], pts[k]
                total = _area(a, b, c)
                w = (_area(p, b, c) / total, _area(a, p, c) / total, _area(a, b, p) / total)
                if min(w) >= -1e-9:
                    found = (t, w)
                    break
            assert ref.mask[row, col] == (found is not None)
            if found is None:
                continue
            idx = np.flatnonzero((ref.pixel_xy[:, 0] == col) & (ref.pixel_xy[:, 1] == row))
            assert idx.size == 1
            assert ref.pixel_tri[idx[0]] == found[0]
            assert np.allclose(ref.bary[idx[0]], found[1], atol=1e-9)


def test_pixels_are_row_major_and_W_gives_sample_positions(ref):
    order = ref.pixel_xy[:, 1] * ref.size + ref.pixel_xy[:, 0]
    assert np.all(np.diff(order) > 0)
    assert np.allclose(ref.W.sum(axis=1), 1.0)
    # For the reference shape itself every pixel samples its own position.
    assert np.allclose(ref.W @ ref.shape_xy, ref.pixel_xy, atol=1e-9)
    lm = np.random.default_rng(0).uniform(0, 100, (68, 2))
    manual = np.einsum("pj,pjk->pk", ref.bary, lm[ref.triangles[ref.pixel_tri]])
    assert np.allclose(ref.W @ lm, manual)
    assert np.allclose(ref.sample_positions(lm), manual)
    assert np.allclose(ref.sample_positions(np.stack([lm, lm + 1]))[1], manual + 1)


def test_frame_geometry_and_orientation(ref):
    xy = ref.shape_xy
    assert xy.min() >= 0.0 and xy.max() <= ref.size - 1
    template = generic_face_template()
    assert xy[8, 1] > xy[27, 1]  # chin below the nose bridge: y points down
    a, b, c = (template[ref.triangles[:, i]] for i in range(3))
    assert np.all(np.cross(b - a, c - a)[:, 2] > 0)  # frontal normals towards +z
    back = np.stack([(xy[:, 0] - ref.offset[0]) / ref.scale, -(xy[:, 1] - ref.offset[1]) / ref.scale],
                    axis=1)
    assert np.allclose(back, template[:, :2])


def _smooth_image(h, w, channels=None):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = 120 + 60 * np.sin(xx / 13.0) * np.cos(yy / 17.0) + 0.3 * xx
    if channels:
        img = np.stack([img, 255 - img, img / 2][:channels], axis=-1)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_identity_warp_samples_the_pixels(ref):
    img = _smooth_image(ref.size, ref.size)
    tex = warp_image(img, ref.shape_xy, ref)
    assert tex.dtype == np.float32 and tex.shape == (ref.n_pixels,)
    assert np.allclose(tex, img[ref.mask], atol=1e-4)
    back = texture_to_image(tex, ref, background=-1)
    assert np.allclose(back[ref.mask], img[ref.mask], atol=1e-4)
    assert np.all(back[~ref.mask] == -1)


@pytest.mark.parametrize("channels", [None, 3])
def test_warp_into_the_frame_and_back_reproduces_the_image(ref, channels):
    img = _smooth_image(160, 180, channels)
    c, s = np.cos(0.2), np.sin(0.2)
    A = 2.5 * np.array([[c, -s], [s, c]])
    lm = ref.shape_xy @ A.T + [40.0, 20.0]
    tex = warp_image(img, lm, ref)
    out, covered = render_texture(tex, lm, ref, img.shape[:2])
    assert covered.sum() > 0.5 * ref.n_pixels * 2.5**2
    err = np.abs(out - img.astype(np.float32))
    if channels:
        err = err.max(axis=-1)
    assert err[covered].mean() < 1.0
    # Where the four reference pixels around the sampled position are all in the mask the
    # round trip is only interpolation error; at the rim it extrapolates from the nearest ones.
    ys, xs = np.nonzero(covered)
    src = (np.stack([xs, ys], axis=1) - [40.0, 20.0]) @ np.linalg.inv(A).T
    x0, y0 = np.floor(src[:, 0]).astype(int), np.floor(src[:, 1]).astype(int)
    inner = (ref.mask[y0, x0] & ref.mask[y0, x0 + 1] & ref.mask[y0 + 1, x0]
             & ref.mask[y0 + 1, x0 + 1])
    assert inner.sum() > 0.8 * covered.sum()
    assert err[ys[inner], xs[inner]].max() < 3.0
    assert not covered[0, 0]  # outside the face nothing is painted


def test_outside_the_image_gives_zero_and_invalid(ref):
    img = np.full((30, 30), 200, np.uint8)
    lm = ref.shape_xy + [-20.0, 0.0]
    tex, valid = warp_image(img, lm, ref, return_valid=True)
    assert not valid.all() and valid.any()
    assert np.all(tex[~valid] == 0) and np.allclose(tex[valid], 200)


def test_photometric_normalise():
    rng = np.random.default_rng(0)
    g = rng.uniform(0, 255, (3, 4, 500))
    z = photometric_normalise(g)
    assert np.allclose(z.mean(axis=-1), 0, atol=1e-5)
    assert np.allclose(z.std(axis=-1), 1, atol=1e-5)
    assert np.allclose(photometric_normalise(3 * g + 7), z, atol=1e-5)
    assert np.all(photometric_normalise(np.full(10, 4.0)) == 0)


def test_population_warp_equals_one_at_a_time(ref):
    img = _smooth_image(90, 90, 3)
    rng = np.random.default_rng(5)
    lms = ref.shape_xy[None] * rng.uniform(1.0, 1.8, (4, 1, 1)) + rng.uniform(0, 20, (4, 1, 2))
    batch, valid = warp_image(img, lms, ref, return_valid=True)
    assert batch.shape == (4, ref.n_pixels, 3) and valid.shape == (4, ref.n_pixels)
    for k in range(4):
        assert np.allclose(batch[k], warp_image(img, lms[k], ref), atol=1e-4)
