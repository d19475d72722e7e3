"""The multi-view start's analytic Jacobian: equal to central differences of its residuals, in the pose-only
and in the full (pose and appearance) least squares; the start it gives equals the finite-difference one.
These run scipy's least squares (``solver="scipy"``), the reference the compiled solver is tested against."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from facecast.aam.model import build_from_samples
from facecast.locate import multiview
from facecast.locate.multiview import MultiViewSettings
from facecast.studio.rig import make_rig
from facecast.testing.synthetic_faces import synthetic_samples


def central_differences(fun, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """(n_residuals, x.size) derivatives of fun at x by central differences."""
    cols = [(fun(x + h * e) - fun(x - h * e)) / (2 * h) for e in np.eye(x.size)]
    return np.stack(cols, axis=1)


SCIPY = MultiViewSettings(solver="scipy")


@pytest.fixture(scope="module")
def case():
    model = build_from_samples(synthetic_samples(np.random.default_rng(0), 30, 128), frame=64)
    rig = make_rig(2, angle_deg=40.0)
    rng = np.random.default_rng(3)
    C = model.sample_params(rng, 1, 0.8)[0]
    P = np.array([0.08, np.radians(35.0), -0.05, 0.01, -0.008, 1.03])
    world = model.pose(model.shape(C), P)
    world[:, 2] += 0.02
    lms = [cam.project(world)[0] + rng.normal(0.0, 1.0, (68, 2)) for cam in rig.cameras]
    return model, rig.cameras, lms


def test_jacobian_equals_finite_differences(case, monkeypatch):
    model, cameras, lms = case
    checked = []

    def spy(fun, x0, jac="2-point", args=(), **kw):
        assert callable(jac), "the multi-view start should pass its analytic Jacobian"
        rng = np.random.default_rng(len(checked))
        x = x0 + rng.normal(0.0, 0.05, x0.shape)  # away from the start's symmetric values
        numeric = central_differences(lambda v: fun(v, *args), x)
        got = jac(x, *args)
        assert got.shape == numeric.shape
        np.testing.assert_allclose(got, numeric, rtol=1e-5, atol=1e-6 * np.abs(numeric).max())
        checked.append(x0.size)
        return least_squares(fun, x0, jac=jac, args=args, **kw)

    monkeypatch.setattr(multiview, "least_squares", spy)
    multiview.multiview_start(model, lms, cameras, SCIPY)
    assert min(checked) == 7 and max(checked) == 7 + model.n_params


def test_start_equals_the_finite_difference_start(case, monkeypatch):
    model, cameras, lms = case
    fast = multiview.multiview_start(model, lms, cameras, SCIPY)

    def numeric(fun, x0, jac=None, **kw):
        return least_squares(fun, x0, **kw)

    monkeypatch.setattr(multiview, "least_squares", numeric)
    slow = multiview.multiview_start(model, lms, cameras, SCIPY)
    np.testing.assert_allclose(fast.P, slow.P, atol=1e-4)
    np.testing.assert_allclose(fast.tz, slow.tz, atol=1e-4)
    np.testing.assert_allclose(fast.C, slow.C, atol=1e-3 * float(np.max(model.c_std)))
    np.testing.assert_allclose(fast.landmarks, slow.landmarks, atol=0.05)
