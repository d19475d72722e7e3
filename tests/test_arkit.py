"""The action-unit map (learned at enrolment, carried in schema-2 profiles) and the ARKit-52 table."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from enroll.arkit import (
    ARKIT_52,
    AU_TO_ARKIT,
    DRIVEN,
    arkit_weights,
    fit_unit_map,
    loo_ridge_errors,
)
from facecast.errors import ModelFileError
from facecast.studio.expressions import ACTION_UNITS, weights_from_dict
from protocol.codec import decode_profile, encode_profile
from protocol.limits import ProtocolError
from protocol.messages import Profile, UnitMap
from protocol.quantize import QuantRange, Ranges


def _ranges(m):
    return Ranges(QuantRange.build(-np.ones(6), np.ones(6), 16), QuantRange.build(-np.ones(m), np.ones(m), 8))


def _unit_map(rng, m, n=None):
    n = len(ACTION_UNITS) if n is None else n
    return UnitMap(units=ACTION_UNITS[:n], matrix=rng.normal(size=(n, m)), offset=rng.uniform(0, 1, n))


def _profile(rng, m=5, units=None, schema=2):
    return Profile(player="alice", avatar_ids=("cat",), atms=(rng.normal(size=(7, m)),), ranges=_ranges(m),
                   model_hashes={"gamer": "x"}, units=units, schema=schema)


# --- the table ---------------------------------------------------------------------------------

def test_arkit_table_covers_every_unit_with_real_arkit_names():
    assert len(ARKIT_52) == 52 == len(set(ARKIT_52))
    assert set(AU_TO_ARKIT) == set(ACTION_UNITS)
    for pairs in AU_TO_ARKIT.values():
        assert pairs and all(name in ARKIT_52 and coef > 0 for name, coef in pairs)
    assert set(DRIVEN) < set(ARKIT_52) and len(DRIVEN) == 25


def test_arkit_weights_follow_the_table_and_clip():
    w = weights_from_dict({"brow_raise_left": 1.0, "inner_brow_raise": 0.8, "eye_close_right": 0.3,
                           "lip_corner_pull_left": 0.6})
    got = dict(zip(DRIVEN, arkit_weights(w, ACTION_UNITS), strict=True))
    assert got["browOuterUpLeft"] == 1.0 and got["browOuterUpRight"] == 0.0
    assert got["browInnerUp"] == 1.0  # 0.8 + 0.5, clipped
    assert got["eyeBlinkRight"] == pytest.approx(0.3) and got["eyeBlinkLeft"] == 0.0
    assert got["mouthSmileLeft"] == pytest.approx(0.6) and got["mouthSmileRight"] == 0.0
    full = arkit_weights(w, ACTION_UNITS, ARKIT_52)
    assert full.shape == (52,) and full[ARKIT_52.index("tongueOut")] == 0.0


# --- the fit -----------------------------------------------------------------------------------

def test_loo_errors_equal_refitting_without_each_sample():
    rng = np.random.default_rng(0)
    CG, W = rng.normal(size=(12, 4)), rng.normal(size=(12, 3))
    lam = 0.7
    brute = []
    for i in range(12):
        keep = np.arange(12) != i
        X, Y = CG[keep], W[keep]
        mx, my = X.mean(axis=0), Y.mean(axis=0)
        B = np.linalg.solve((X - mx).T @ (X - mx) + lam * np.eye(4), (X - mx).T @ (Y - my))
        brute.append((W[i] - my - (CG[i] - mx) @ B) ** 2)
    np.testing.assert_allclose(loo_ridge_errors(CG, W, [lam])[0], np.mean(brute), rtol=1e-9)


def test_fit_recovers_an_exact_affine_map_and_shrinks_noise():
    rng = np.random.default_rng(1)
    true = _unit_map(rng, 6, 4)
    CG = rng.normal(size=(30, 6))
    W = CG @ true.matrix.T + true.offset
    got, ridge = fit_unit_map(CG, W, ACTION_UNITS[:4])
    assert ridge == pytest.approx(1e-6)
    np.testing.assert_allclose(got.matrix, true.matrix, atol=1e-4)
    np.testing.assert_allclose(got.offset, true.offset, atol=1e-4)
    # Pure noise: leave-one-out picks a strong ridge, the map shrinks towards the mean.
    _, noisy_ridge = fit_unit_map(CG, rng.normal(size=(30, 4)), ACTION_UNITS[:4])
    assert noisy_ridge > 1.0


def test_unit_map_applies_clipped():
    m = UnitMap(units=("jaw_open", "lip_press"), matrix=np.array([[2.0, 0.0], [0.0, -1.0]]),
                offset=np.array([0.0, 0.5]))
    np.testing.assert_allclose(m.apply(np.array([0.25, 1.0])), [0.5, 0.0])
    np.testing.assert_allclose(m.apply(np.array([[1.0, -0.25]])), [[1.0, 0.75]])


# --- the wire ----------------------------------------------------------------------------------

def test_profile_with_a_unit_map_round_trips():
    rng = np.random.default_rng(2)
    p = _profile(rng, units=_unit_map(rng, 5))
    q = decode_profile(encode_profile(p), "alice")
    assert q == p and q.schema == 2 and q.units.units == ACTION_UNITS
    np.testing.assert_array_equal(q.units.matrix, p.units.matrix)


def test_schema_1_profiles_are_still_read():
    rng = np.random.default_rng(3)
    p = _profile(rng, schema=1)
    data = encode_profile(p)
    assert b"au" not in msgpack.unpackb(data) and msgpack.unpackb(data)["schema"] == 1
    q = decode_profile(data, "alice")
    assert q.schema == 1 and q.units is None and q == p
    # A schema-1 message never carries a map: a field it names is ignored, as any unknown field.
    message = msgpack.unpackb(encode_profile(_profile(rng, units=_unit_map(rng, 5))))
    message["schema"] = 1
    assert decode_profile(msgpack.packb(message), "alice").units is None
    with pytest.raises(ProtocolError) as exc:
        _profile(rng, units=_unit_map(rng, 5), schema=1)
    assert exc.value.reason == "version"


@pytest.mark.parametrize("change, why", [
    (lambda au: au.update(offset=b"\x00" * 8), "length"),
    (lambda au: au["map"].__setitem__(0, 3), "length"),
    (lambda au: au["map"].__setitem__(2, np.full(19 * 5, np.nan).tobytes()), "nonfinite"),
    (lambda au: au.update(units=["jaw open"] * 19), "id"),
    (lambda au: au.update(units=7), "type"),
    (lambda au: au["map"].__setitem__(1, 4), "length"),
])
def test_bad_unit_maps_are_rejected(change, why):
    rng = np.random.default_rng(4)
    message = msgpack.unpackb(encode_profile(_profile(rng, units=_unit_map(rng, 5))))
    change(message["au"])
    with pytest.raises(ProtocolError) as exc:
        decode_profile(msgpack.packb(message), "alice")
    assert exc.value.reason == why


def test_a_unit_map_for_other_parameters_is_refused():
    rng = np.random.default_rng(5)
    with pytest.raises(ProtocolError) as exc:
        _profile(rng, m=5, units=_unit_map(rng, 6))
    assert exc.value.reason == "shape"


# --- enrolment and profile files ---------------------------------------------------------------

def test_enrolment_learns_the_map_and_the_profile_files_carry_it(small_enrolment, tmp_path):
    from dataclasses import replace

    from enroll.profile import load_profile, save_profile

    p = small_enrolment.profile
    assert p.units is not None and p.units.units == ACTION_UNITS
    assert p.units.n_appearance == p.gamer_model.n_params
    # On the key expressions the map lands nearer the asked-for weights than their mean does.
    W = small_enrolment.keys.weights
    err = np.abs(p.units.apply(p.key_CG) - W).mean()
    assert err < np.abs(W - W.mean(axis=0)).mean()
    loaded = load_profile(small_enrolment.profiles_dir, "gamer1")
    assert loaded.units == p.units and loaded.to_wire().units == p.units
    # A profile written without a map (as before the map existed) loads with none.
    save_profile(replace(p, units=None), tmp_path)
    old = load_profile(tmp_path, "gamer1")
    assert old.units is None and old.to_wire().units is None and old.to_wire().schema == 1
    assert p.to_wire().schema == 2
    assert decode_profile(encode_profile(old.to_wire()), "gamer1").units is None


def test_a_profile_file_with_half_a_unit_map_is_refused(small_enrolment, tmp_path):
    from enroll.profile import PROFILE_FILE, load_profile, save_profile
    from facecast.aam import io

    path = save_profile(small_enrolment.profile, tmp_path) / PROFILE_FILE
    arrays, meta = io.load_arrays(path, "facecast-profile")
    arrays = {k: v for k, v in arrays.items() if k != "au_offset"}
    io.save_arrays(path, arrays, meta, "facecast-profile")
    with pytest.raises(ModelFileError, match="action-unit map"):
        load_profile(tmp_path, "gamer1")


def test_weights_clipped_away_count_as_met():
    rng = np.random.default_rng(6)
    CG = rng.normal(size=(40, 3))
    W = np.clip(CG @ np.array([[0.4, -0.3, 0.2]]).T + 0.1, 0.0, 1.0)  # off in about half the keys
    plain, _ = fit_unit_map(CG, W, ("jaw_open",), censor_rounds=0)
    censored, _ = fit_unit_map(CG, W, ("jaw_open",))
    test = rng.normal(size=(200, 3))
    truth = np.clip(test @ np.array([0.4, -0.3, 0.2]) + 0.1, 0.0, 1.0)[:, None]
    e_plain = np.abs(plain.apply(test) - truth).mean()
    e_censored = np.abs(censored.apply(test) - truth).mean()
    assert e_censored < 0.5 * e_plain, (e_censored, e_plain)
