"""The default fused kernel against the first one ("numba-v1") and the plain definition: same objective
values within 1e-9 relative on random populations, faces across the image border, turned-away faces
(hidden triangles), subsampled tables and one camera at a time."""

import numpy as np
import pytest

from facecast.errors import DataError
from facecast.fit import objective as ob
from facecast.testing.scenes import render_instance

REL = 1e-9


@pytest.fixture(scope="module")
def scene(model, tables, rig):
    cams = [rig.cameras[0], rig.cameras[2]]
    rng = np.random.default_rng(11)
    C = model.sample_params(rng, 1, 0.7)[0]
    P = np.array([0.02, -0.1, 0.04, 0.004, -0.002, 1.0])
    frame = render_instance(model, C, P, cams, rng)
    return cams, frame, np.concatenate([C, P])


def _population(model, x, rng, n, spread_pose):
    spread = np.concatenate([model.c_std * 0.8, spread_pose])
    return x + rng.normal(size=(n, x.size)) * spread


def _same(new, old):
    np.testing.assert_array_equal(new.n_visible, old.n_visible)
    np.testing.assert_allclose(new.F, old.F, rtol=REL, atol=0)
    assert new.warps == old.warps


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_default_kernel_equals_the_first_on_random_populations(model, tables, scene, seed):
    cams, frame, x = scene
    rng = np.random.default_rng(seed)
    X = _population(model, x, rng, 60, [0.15, 0.5, 0.15, 0.02, 0.02, 0.1])
    stack = ob.stack_images(frame.images)
    new = ob.evaluate(tables, X, stack, cams)
    old = ob.evaluate(tables, X, stack, cams, kernel="numba-v1")
    _same(new, old)
    # the population is not trivial: some of it is penalised, the rest spread
    assert np.ptp(new.F) > 0.1


def test_default_kernel_equals_the_first_across_the_image_border(model, tables, scene):
    """Faces slid off the image on every side (border triangles keep only their pixels inside)."""
    cams, frame, x = scene
    rng = np.random.default_rng(5)
    X = _population(model, x, rng, 48, [0.05, 0.1, 0.05, 0.005, 0.005, 0.05])
    n_c = tables.n_params
    shift = np.linspace(-0.3, 0.3, len(X))
    X[: len(X) // 2, n_c + 3] += shift[: len(X) // 2]
    X[len(X) // 2:, n_c + 4] += shift[len(X) // 2:]
    stack = ob.stack_images(frame.images)
    new = ob.evaluate(tables, X, stack, cams)
    old = ob.evaluate(tables, X, stack, cams, kernel="numba-v1")
    _same(new, old)
    seen = new.n_visible[new.n_visible > 0]
    assert seen.min() < 0.8 * seen.max()  # some faces are cut by the border
    # a few against the plain definition through the model
    for k, cam in enumerate(cams):
        plain = ob.reference_errors(model, frame.images[k], cam, X[::6])
        np.testing.assert_allclose(new.F[::6, k], plain, rtol=0, atol=1e-5)


def test_default_kernel_equals_the_first_with_hidden_triangles(model, tables, scene):
    """Heads turned up to profile and beyond: many triangles face away from a camera."""
    cams, frame, x = scene
    rng = np.random.default_rng(9)
    X = _population(model, x, rng, 40, [0.1, 0.1, 0.1, 0.003, 0.003, 0.03])
    X[:, tables.n_params + 1] = np.linspace(-2.0, 2.0, len(X))  # yaw, radians
    stack = ob.stack_images(frame.images)
    new = ob.evaluate(tables, X, stack, cams)
    old = ob.evaluate(tables, X, stack, cams, kernel="numba-v1")
    _same(new, old)
    _, vis = ob.geometry(tables, X, cams[0])
    assert vis.mean(axis=1).min() < 0.5 < vis.mean(axis=1).max()


def test_default_kernel_equals_the_first_on_subsampled_tables_and_one_camera(model, tables, scene):
    cams, frame, x = scene
    rng = np.random.default_rng(4)
    X = _population(model, x, rng, 30, [0.1, 0.3, 0.1, 0.01, 0.01, 0.05])
    half = ob.subsample_tables(tables, 2)
    for tab in (tables, half):
        for k, cam in enumerate(cams):
            new, nv_new = ob.camera_errors(tab, frame.images[k], cam, X)
            old, nv_old = ob.camera_errors(tab, frame.images[k], cam, X, kernel="numba-v1")
            np.testing.assert_array_equal(nv_new, nv_old)
            np.testing.assert_allclose(new, old, rtol=REL, atol=0)


def test_first_kernel_is_a_named_kernel(tables, scene):
    cams, frame, x = scene
    assert "numba-v1" in ob.KERNELS
    listed = ob.evaluate(tables, x[None], list(frame.images), cams, kernel="numba-v1")
    np.testing.assert_allclose(listed.F, ob.evaluate(tables, x[None], list(frame.images), cams).F, rtol=REL)


def test_images_too_large_for_32_bit_indices_are_refused(tables, scene):
    cams, _, x = scene
    huge = np.lib.stride_tricks.as_strided(np.zeros(1, dtype=np.float32), shape=(1, 46341, 46341),
                                           strides=(0, 0, 0))
    with pytest.raises(DataError, match="32-bit"):
        ob.fused_moments(tables, huge, cams[:1], x[None])


def _bits(a):
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


@pytest.mark.parametrize("depth", [True, False])
def test_compiled_pose_points_and_geometry_equal_numpy_bit_for_bit(model, tables, scene, depth):
    """pose_points and geometry (compiled) against their numpy references: the same world points and
    landmarks bit for bit and the same triangle visibility, on populations of 1 to 90 with the depth gene
    and without, faces turned far away (hidden triangles), zero appearance and roll, and both cameras."""
    cams, frame, x = scene
    rng = np.random.default_rng(21 if depth else 22)
    n_c = tables.n_params
    x = x if depth else x[: n_c + 6]
    x = np.concatenate([x, [0.03]]) if depth else x
    for n in (1, 7, 90):
        X = _population(model, x, rng, n, [0.3, 1.2, 0.3, 0.03, 0.03, 0.1] + ([0.02] if depth else []))
        X[: max(n // 5, 1), :n_c] = 0.0
        X[: max(n // 5, 1), n_c + 2] = 0.0
        C, P = ob.split(X, n_c)
        shapes = tables.shape_mean + np.tensordot(C, tables.shape_basis, axes=1)
        pose = P if depth else P[:, :6]
        np.testing.assert_array_equal(_bits(ob.pose_points(shapes, pose)),
                                      _bits(ob.pose_points_reference(shapes, pose)))
        for cam in cams:
            lm, vis = ob.geometry(tables, X, cam)
            ref_lm, ref_vis = ob.geometry_reference(tables, X, cam)
            np.testing.assert_array_equal(_bits(lm), _bits(ref_lm))
            np.testing.assert_array_equal(vis, ref_vis)
            if n == 90:
                assert 0 < vis.mean() < 1  # some triangles hidden, some seen
    with pytest.raises(ob.UsageError, match="pose_points"):
        ob.pose_points(np.zeros((2, 68, 3)), np.zeros((3, 6)))
