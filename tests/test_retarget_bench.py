"""Helpers of the retargeting benchmark: error definitions and comparisons on known data."""

import numpy as np
import pytest

from bench.retarget import compare_atms, compare_selectors, retarget_error
from facecast.errors import UsageError
from facecast.retarget.select import reconstruction_error, select_hull


def au_database(rng, n, m, n_aus=10):
    """Frames that activate 1-3 of n_aus action units, mapped linearly into an m-D appearance space."""
    W = np.zeros((n, n_aus))
    for i in range(n):
        j = rng.choice(n_aus, size=int(rng.integers(1, 4)), replace=False)
        W[i, j] = rng.uniform(0.0, 1.0, size=j.size)
    return W @ rng.standard_normal((n_aus, m)) + 0.02 * rng.standard_normal((n, m))


def test_retarget_error_reference_values():
    T = np.zeros((4, 5, 3))
    P = T.copy()
    P[..., 0] = 0.1  # every vertex off by 0.1
    expected = {"err_mean": 0.05, "err_p95": 0.05, "err_frame_p95": 0.05}
    assert retarget_error(P, T, 2.0) == pytest.approx(expected)
    P[3, 0] = [3.0, 4.0, 0.0]  # one vertex of the last frame off by 5
    per_frame = [0.05, 0.05, 0.05, (5.0 + 4 * 0.1) / 5 / 2.0]
    out = retarget_error(P, T, 2.0)
    assert out["err_mean"] == pytest.approx((19 * 0.1 + 5.0) / 20 / 2.0)
    assert out["err_frame_p95"] == pytest.approx(np.percentile(per_frame, 95))
    # per-frame eye distances divide their own frame
    assert retarget_error(P[:1], T[:1], [0.5])["err_mean"] == pytest.approx(0.2)
    with pytest.raises(UsageError):
        retarget_error(P, T[:2], 1.0)
    with pytest.raises(UsageError):
        retarget_error(P, T, 0.0)


def test_compare_selectors_matches_the_selectors_and_is_deterministic():
    C = au_database(np.random.default_rng(0), n=300, m=12)
    a = compare_selectors(C, 8, np.random.default_rng(1), n_random=3)
    b = compare_selectors(C, 8, np.random.default_rng(1), n_random=3)
    for d in (a, b):
        for name in ("hull", "maxvol", "farthest"):
            del d[name]["seconds"]
    assert a == b
    assert a["hull"]["indices"] == select_hull(C, 8).tolist()
    assert a["hull"]["reconstruction_error"] == reconstruction_error(C, select_hull(C, 8))
    assert a["hull"]["reconstruction_error"] < a["random"]["reconstruction_error"]
    assert a["hull_n_dims"] == 6


def test_compare_atms_on_a_linear_avatar():
    rng = np.random.default_rng(2)
    k, m, n, V = 28, 10, 6, 40
    A0 = rng.standard_normal((n, m))
    rig = rng.standard_normal((n, V, 3)) * 0.01  # avatar vertices are linear in its parameters

    def vertices(CA):
        return np.einsum("fn,nvc->fvc", CA, rig)

    CG_keys = rng.standard_normal((k, m))
    CG_test = rng.standard_normal((50, m))
    truth = vertices(CG_test @ A0.T)
    out = compare_atms(CG_keys, CG_keys @ A0.T, CG_test, truth, vertices, 0.06, time_apply=False)
    for name in ("least_squares", "pcr"):
        assert out[name]["err_mean"] < 1e-9
        assert out[name]["n_components"] == m
    # a corrupted truth shows up as error
    bad = compare_atms(CG_keys, CG_keys @ A0.T, CG_test, truth + 0.006, vertices, 0.06, time_apply=False)
    assert bad["pcr"]["err_mean"] == pytest.approx(0.1 * np.sqrt(3), rel=1e-6)
