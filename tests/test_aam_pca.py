"""PCA truncated to a variance fraction."""

import numpy as np
import pytest

from facecast.aam.pca import PCA
from facecast.errors import DataError


def _data(rng, n=50, d=30, rank=8):
    basis = rng.normal(size=(rank, d))
    coef = rng.normal(size=(n, rank)) * np.linspace(5, 0.5, rank)
    return coef @ basis + rng.normal(0, 0.01, (n, d)) + 3.0


@pytest.mark.parametrize("variance", [0.5, 0.8, 0.95, 0.99, 1.0])
def test_keeps_at_least_the_asked_variance(variance):
    x = _data(np.random.default_rng(0))
    pca = PCA.build(x, variance)
    assert pca.variance_kept >= variance - 1e-12
    # Fewest components: one fewer would not be enough.
    if pca.n_components > 1:
        assert pca.variances[:-1].sum() / pca.total_variance < variance
    # Explained variance equals the data's variance along the kept components.
    b = pca.project(x)
    assert np.allclose(b.var(axis=0, ddof=1), pca.variances)
    assert np.isclose(pca.total_variance, x.var(axis=0, ddof=1).sum())


def test_components_orthonormal_and_round_trip():
    rng = np.random.default_rng(1)
    x = _data(rng)
    pca = PCA.build(x, 1.0)
    assert np.allclose(pca.components @ pca.components.T, np.eye(pca.n_components), atol=1e-10)
    assert np.allclose(pca.reconstruct(pca.project(x)), x, atol=1e-8)
    assert pca.project(x[None]).shape == (1, 50, pca.n_components)


def test_fewer_samples_than_dimensions():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(5, 400))
    pca = PCA.build(x, 1.0)
    assert pca.n_components == 4
    assert np.allclose(pca.reconstruct(pca.project(x)), x)


def test_max_components_and_degenerate_data():
    x = _data(np.random.default_rng(3))
    assert PCA.build(x, 0.999, max_components=2).n_components == 2
    flat = PCA.build(np.ones((4, 6)), 0.95)
    assert flat.n_components == 0 and flat.variance_kept == 1.0
    assert np.allclose(flat.reconstruct(np.zeros(0)), 1.0)
    with pytest.raises(DataError):
        PCA.build(x, 0.0)
    with pytest.raises(DataError):
        PCA.build(np.full((3, 2), np.nan))


def test_deterministic_signs():
    x = _data(np.random.default_rng(4))
    a, b = PCA.build(x), PCA.build(x[::-1].copy())
    assert np.allclose(a.components, b.components, atol=1e-8)
