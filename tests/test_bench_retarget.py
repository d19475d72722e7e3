"""`facecast bench retarget` at a tiny size: the JSON it promises and the picture strip."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from bench.retarget import RetargetBench, run_retarget
from facecast.cli import main as cli_main


def test_bench_retarget_small(tmp_path, gamer_actor, enrol_cache):
    cfg = RetargetBench(avatars=("cartoon",), k=6, hdb_frames=40, frames=4, budget_warps=0, decoder_frames=20,
                        follow_frames=12, cache=enrol_cache,
                        strip=tmp_path / "strip.png", quiet=True)
    out = run_retarget(cfg)
    assert out["k"] == 6 and set(out["avatars"]) == {"cartoon"}
    r = out["avatars"]["cartoon"]
    for key in ("err_mean", "err_p95", "n_avatar", "n_gamer", "neutral", "oracle"):
        assert key in r
    want = {f"{s}/truth/{m}{f}" for s in ("hull+units", "hull", "maxvol")
            for m in ("pcr", "least_squares", "ridge") for f in ("", "+follow")}
    assert set(r["variants"]) == want
    assert r["err_mean"] > 0.0 and 0.0 < r["err_p95"] < np.inf
    # enrolment's default learns from the follow-along; the paper's keys-only ATM is measured beside it
    assert out["follow_frames"] == 12 and out["default_variant"] == "hull+units/truth/least_squares+follow"
    assert out["relabel"] is True  # the follow-along ATMs learn what the gamer showed (shown_weights)
    assert out["follow_balanced"] is True  # its units dealt in shuffled rounds
    from enroll.gamer import SHAPE_EMPHASIS

    assert out["shape_emphasis"] == SHAPE_EMPHASIS and out["recentre"] is True
    assert r["err_mean"] == r["variants"]["hull+units/truth/least_squares+follow"]["err_mean"]
    assert r["err_mean"] != r["variants"]["hull+units/truth/least_squares"]["err_mean"]
    before = r["keys_only"]
    # the paper's whole chain (plain projection, not recentred, keys only) differs from the keys-only ATM
    # on enrolment's C_G
    assert set(r["paper"]) == {"expr_rel_mean", "expr_rel_p95", "regions"}
    assert 0.0 < r["paper"]["expr_rel_mean"] < np.inf
    assert r["paper"]["expr_rel_mean"] != before["expr_rel_mean"]
    assert before["expr_rel_mean"] == r["variants"]["hull+units/truth/least_squares"]["expr_rel_mean"]
    assert set(before) >= {"expr_rel_mean", "expr_rel_p95", "stages", "asymmetric", "au_error", "goal_met"}
    assert before["stages"]["oracle"] == r["stages"]["oracle"]  # only the ATM differs
    assert before["stages"]["full"] == pytest.approx(before["expr_rel_mean"])
    assert r["variants"]["hull+units/truth/least_squares"]["ridge"] == 0.0
    assert r["variants"]["hull+units/truth/ridge"]["ridge"] >= 0.0
    assert out["fps"] == 25.0 and out["window_frames"] == 25  # one second of consecutive frames
    assert 0.0 < r["expr_rel_mean"] < np.inf and 0.0 <= r["expr_rel_p95"] < np.inf
    assert set(r["regions"]) >= {"eyes", "brows", "mouth", "jaw"}
    assert set(r["au_error"]) == {f"{g}_{s}" for g in ("eye_close", "lip_corner", "brow_raise")
                                  for s in ("left", "right")}
    assert set(r["stages"]) == {"key_set", "avatar_aam", "vertex_map", "oracle", "gamer_aam", "atm", "full"}
    assert r["stages"]["full"] == pytest.approx(r["expr_rel_mean"])
    one_sided = {f"{e}_{s}" for e in ("wink", "half_smile", "brow_raise") for s in ("left", "right")}
    assert set(r["asymmetric"]) == one_sided | {f"{e}_0.6" for e in one_sided}
    assert r["goal_met"] == (r["expr_rel_mean"] <= 0.10 and r["expr_rel_p95"] <= 0.20 and r["recognisable"])
    assert 0.0 < r["oracle"]["err_mean"] < np.inf and 0.0 < r["neutral"]["err_mean"] < np.inf
    assert r["key_relative_error"] < 1.0  # the ATM beats mapping every key to the avatar's mean
    assert out["atm_apply_us"] > 0 and out["goal_met"] == r["goal_met"]
    strip = cv2.imread(str(tmp_path / "strip.png"))  # six one-sided expressions, then four performance frames
    assert strip is not None and strip.shape[0] == 10 * 240 and strip.shape[1] > 3 * 240
    json.dumps(out)  # plain JSON


def test_bench_retarget_cli_rejects_unknown_avatar(tmp_path, capsys):
    assert cli_main(["bench", "retarget", "--avatar", "dragon", "--cache", str(tmp_path), "--json",
                     str(tmp_path / "x.json")]) == 2
    assert "unknown avatar" in capsys.readouterr().err
