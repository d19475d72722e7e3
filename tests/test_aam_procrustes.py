"""Generalised Procrustes analysis in 3D."""

import numpy as np
import pytest

from facecast.aam.procrustes import align_to, generalized_procrustes, shape_size
from facecast.aam.template import generic_face_template
from facecast.errors import DataError
from facecast.geometry import euler_to_matrix


def _rotated_set(rng, n=12, noise=0.0):
    base = generic_face_template()
    rots = [euler_to_matrix(*rng.uniform(-0.8, 0.8, 3)) for _ in range(n)]
    scales = rng.uniform(0.5, 3.0, n)
    trans = rng.normal(0, 1.0, (n, 3))
    shapes = np.stack([s * base @ R.T + t for R, s, t in zip(rots, scales, trans, strict=True)])
    shapes += rng.normal(0, noise, shapes.shape)
    return base, np.stack(rots), scales, trans, shapes


def test_recovers_known_rotations_and_scales():
    rng = np.random.default_rng(1)
    base, rots, scales, trans, shapes = _rotated_set(rng)
    gpa = generalized_procrustes(shapes)
    assert gpa.converged
    # Every aligned shape is the same shape: the composition with the truth is one rotation.
    composed = np.einsum("nij,njk->nik", gpa.rotations, rots)
    assert np.allclose(composed, composed[0], atol=1e-8)
    assert np.allclose(gpa.scales * scales, gpa.scales[0] * scales[0], rtol=1e-8)
    for i in range(len(shapes)):
        assert np.allclose(gpa.aligned[i], gpa.mean, atol=1e-9)
        assert np.allclose(gpa.similarity(i).apply(shapes[i]), gpa.aligned[i], atol=1e-9)
    # Orientation is the first shape's: the mean is the base turned by the first rotation.
    assert np.allclose(composed[0], rots[0], atol=1e-8)
    # Size: the average input size, and centred.
    assert np.isclose(shape_size(gpa.mean), shape_size(shapes).mean())
    assert np.allclose(gpa.mean.mean(axis=0), 0, atol=1e-12)


def test_no_reflections_and_noise_tolerance():
    rng = np.random.default_rng(2)
    _, rots, _, _, shapes = _rotated_set(rng, n=20, noise=1e-3)
    shapes[3] = shapes[3] * np.array([-1.0, 1.0, 1.0])  # a mirrored sample
    gpa = generalized_procrustes(shapes)
    assert np.allclose(np.linalg.det(gpa.rotations), 1.0)
    composed = np.einsum("nij,njk->nik", gpa.rotations, rots)
    others = [i for i in range(20) if i != 3]
    angle = np.arccos(np.clip((np.trace(composed[others] @ np.swapaxes(composed[0], 0, 1),
                                        axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert np.max(angle) < 0.01  # radians, despite noise


def test_iteration_cap_is_reported():
    rng = np.random.default_rng(3)
    _, _, _, _, shapes = _rotated_set(rng, noise=0.05)
    gpa = generalized_procrustes(shapes, tol=0.0, max_iter=2)
    assert gpa.n_iter == 2 and not gpa.converged


def test_align_to_matches_a_hand_made_similarity():
    base = generic_face_template()
    c, s = np.cos(0.4), np.sin(0.4)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # yaw by hand
    moved = 2.0 * base @ R.T + [1.0, 2.0, 3.0]
    aligned, sim = align_to(moved, base)
    assert np.allclose(aligned, base, atol=1e-10)
    assert np.isclose(sim.scale, 0.5)
    assert np.allclose(sim.rotation, R.T)
    assert np.allclose(sim.inverse().apply(base), moved)


def test_bad_input_is_a_data_error():
    with pytest.raises(DataError):
        generalized_procrustes(np.zeros((3, 68, 2)))
    with pytest.raises(DataError):
        generalized_procrustes(np.zeros((3, 68, 3)))
