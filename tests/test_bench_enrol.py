"""bench enrol at a tiny size: the chain from rendered captures (read back from their folder, no ground
truth) to tracking and retargeting, and the yaw sweep of the held-out performance."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bench.enrol import EnrolBench, performance, run_gamer
from enroll.enrolment import stereo_cameras
from facecast.errors import UsageError


def test_the_sweep_turns_the_head_both_ways(small_enrolment):
    from facecast.capture.rig import virtual_camera

    head, style = small_enrolment.gamer
    cams = stereo_cameras()
    centre = virtual_camera(cams)
    caps, views, w_true, w_shown = performance(head, style, cams, centre, 4, 60.0, np.random.default_rng(0))
    assert len(caps) == len(views) == 4 and w_true.shape == w_shown.shape
    # frame 1 turns one way, frame 3 the other: the nose tip moves across the centre camera's image
    nose = [v.landmarks2d[30, 0] - v.landmarks2d[27:31, 0].mean() for v in views]
    eyes = [v.landmarks2d[42:48, 0].mean() - v.landmarks2d[36:42, 0].mean() for v in views]
    assert eyes[1] < 0.8 * eyes[0] and eyes[3] < 0.8 * eyes[0]  # foreshortened when turned
    assert np.sign(nose[1] - nose[0]) != np.sign(nose[3] - nose[0])


@pytest.mark.long  # about a minute on a busy machine: enrolment, rendering and tracking
def test_the_chain_from_captures_gives_sound_figures(small_enrolment, tmp_path):
    from enroll.avatar import studio_avatar
    from enroll.gamer import generic_samples
    from facecast.aam.model import AAM
    from facecast.locate import get_localiser

    head, style = small_enrolment.gamer
    shapes, images, lm2 = generic_samples([head], 4, np.random.default_rng(0))
    generic = AAM.build(shapes, images, lm2, frame=32)
    settings = replace(small_enrolment.settings, budget_warps=400, pop_size=20)
    cfg = EnrolBench(frames=6, yaw_deg=20.0, cache=small_enrolment.cache, quiet=True, truth_enrolment=True)
    out = run_gamer(cfg, head, style, small_enrolment.keys, small_enrolment.cartoon, studio_avatar("cartoon"),
                    stereo_cameras(), tmp_path / "captures", settings, get_localiser("mediapipe"), generic)
    assert (tmp_path / "captures" / "manifest.json").is_file()
    e = out["enrolment"]
    assert 0 < e["landmark_px_mean"] < 6 and 0 < e["nme_mean"] < 0.1
    assert 0 < e["shape_depth_err_mm_mean"] < 15 < e["face_relief_mm"]
    t = out["tracking"]
    assert t["frames"] == 6 and 0 <= t["gte_mean_le_0.1"] <= 1 and t["reinitialised"] >= 0
    assert 0 <= t["restarted"] <= 5 and t["cpu_ms_per_frame_median"] > 0
    assert t["gte_mean_median"] < 0.2
    r = out["retarget"]
    assert np.isfinite(r["expr_rel_mean"]) and 0 < r["retarget_err_mean"] < 0.2
    # the substitution run: the same captures enrolled from their true landmarks, tracked again
    assert out["tracking_truth_enrolment"]["frames"] == 6
    assert out["tracking_truth_enrolment"]["gte_mean_median"] < 0.2
    # an ATM learned on true landmarks reproduces its own key expressions closely
    assert out["retarget_truth_enrolment"]["expr_rel_key_expressions"] < 0.3


@pytest.mark.parametrize("bad", [{"frames": 0}, {"avatar": "dragon"}])
def test_bad_settings_are_refused(bad):
    from bench.enrol import run_enrol

    with pytest.raises(UsageError):
        run_enrol(EnrolBench(**bad))


def test_the_bench_tracks_on_both_cameras_unless_asked_for_the_papers_switch():
    import argparse

    from bench.enrol import bench_track_settings, enrol

    assert bench_track_settings(True).two_camera_deg == 90.0
    assert bench_track_settings(True, None).two_camera_deg is None
    assert bench_track_settings(False).generic_init == "coarse"
    assert bench_track_settings(True).lost_prior
    assert not bench_track_settings(True, lost_prior=False).lost_prior
    assert bench_track_settings(True).generic_two_camera == EnrolBench.generic_two_camera
    assert bench_track_settings(True, generic_two_camera=True).generic_two_camera
    parser = argparse.ArgumentParser()
    run = enrol(parser)
    assert parser.parse_args(["--paper-switch"]).paper_switch
    assert not parser.parse_args([]).paper_switch
    assert parser.parse_args(["--restart-from-scratch"]).restart_from_scratch
    assert parser.parse_args(["--generic-switch"]).generic_switch
    assert parser.parse_args(["--pick-by-error"]).pick_by_error
    assert bench_track_settings(True).pick == "landmarks" == EnrolBench.pick
    assert bench_track_settings(True, pick="error").pick == "error"
    assert bench_track_settings(False).pick == "error"  # no localiser: the error decides
    with pytest.raises(UsageError, match="--pts goes with --photo"):
        run(parser.parse_args(["--pts", "x.pts"]))
    # the paper's tracker stays reachable: its settings are TrackSettings' defaults
    paper = bench_track_settings(True, None, lost_prior=False, generic_two_camera=False, pick="error")
    assert (paper.two_camera_deg, paper.lost_prior, paper.generic_two_camera, paper.pick) == \
        (None, False, False, "error")
    assert not bench_track_settings(True, None).generic_two_camera  # the paper's switch for every fit
