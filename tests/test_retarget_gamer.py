"""The gamer imitating key expressions: personal style, noise, bounds, determinism."""

import numpy as np
import pytest

from facecast.errors import UsageError
from facecast.retarget.gamer import draw_style, imitate, perform


def key_weights(rng, k=28, n_aus=12):
    return rng.uniform(0.0, 1.0, size=(k, n_aus)) * (rng.uniform(size=(k, n_aus)) < 0.3)


def test_imitation_is_deterministic_and_seed_dependent():
    W = key_weights(np.random.default_rng(0))
    a = imitate(W, np.random.default_rng(1))
    assert np.array_equal(a, imitate(W, np.random.default_rng(1)))
    assert not np.array_equal(a, imitate(W, np.random.default_rng(2)))


def test_imitation_equals_style_then_perform():
    W = key_weights(np.random.default_rng(3))
    rng = np.random.default_rng(4)
    style = draw_style(W.shape[1], rng, (0.5, 1.5))
    expected = perform(W, style, rng, noise=0.1)
    assert np.array_equal(imitate(W, np.random.default_rng(4), (0.5, 1.5), noise=0.1), expected)


def test_without_noise_each_action_unit_is_scaled_by_its_personal_factor():
    W = np.random.default_rng(5).uniform(0.0, 0.8, size=(28, 6))
    style = np.array([0.7, 0.8, 0.9, 1.0, 1.1, 1.2])
    clean = perform(W, style, np.random.default_rng(0), noise=0.0)
    np.testing.assert_allclose(clean, np.minimum(W * style, 1.0))
    out = imitate(W, np.random.default_rng(6), (0.7, 1.2), noise=0.0)
    ratios = out[W > 0.05] / W[W > 0.05]
    assert np.all((ratios >= 0.7 - 1e-12) & (ratios <= 1.2 + 1e-12))
    # the same scale for every expression of one action unit: a style, not noise
    per_au = out / W
    np.testing.assert_allclose(per_au, np.broadcast_to(per_au[0], per_au.shape), rtol=1e-12)


def test_imitation_stays_in_range_and_noise_has_its_size():
    W = np.full((4000, 3), 0.5)
    out = imitate(W, np.random.default_rng(7), (1.0, 1.0), noise=0.05)
    assert out.min() >= 0.0 and out.max() <= 1.0
    assert np.std(out - 0.5) == pytest.approx(0.05, rel=0.05)
    extreme = imitate(np.ones((50, 3)), np.random.default_rng(8), (1.0, 1.2), noise=0.3)
    assert extreme.min() >= 0.0 and extreme.max() <= 1.0


def test_user_errors():
    W = np.zeros((3, 2))
    with pytest.raises(UsageError):
        imitate(W, np.random.default_rng(0), scale_range=(1.2, 0.7))
    with pytest.raises(UsageError):
        imitate(W, np.random.default_rng(0), noise=-0.1)
    with pytest.raises(UsageError):
        imitate(np.zeros(3), np.random.default_rng(0))
    with pytest.raises(UsageError):
        perform(W, np.ones(3), np.random.default_rng(0))
