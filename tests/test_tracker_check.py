"""The tracker's check against the localiser: a track that drifted to a wrong pose with a small error is
caught by comparing its landmarks with the localiser's, and fitted again from those."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from facecast.errors import UsageError
from facecast.fit.tracker import TrackSettings, check_due, disagreement, track_frame


def test_check_due_and_disagreement():
    s = TrackSettings(check_every=5)
    assert [f for f in range(12) if check_due(s, f)] == [0, 5, 10]
    assert not any(check_due(TrackSettings(), f) for f in range(12))
    with pytest.raises(UsageError):
        TrackSettings(check_every=-1)
    rng = np.random.default_rng(0)
    loc = rng.uniform(0, 100, (68, 2))
    loc[:, 1] = np.linspace(0, 100, 68)                       # a face 100 px high
    fit = np.stack([loc + [5.0, 0.0], loc + [30.0, 0.0]])     # 5 px off in camera 0, 30 px in camera 1
    # The best camera counts (one camera's localiser may be wrong), over the face's height.
    assert disagreement(fit, [loc, loc]) == pytest.approx(0.05)
    assert disagreement(fit, [None, loc]) == pytest.approx(0.30)
    assert disagreement(fit, [None, None]) == np.inf


def test_a_drifted_track_is_refitted_from_the_localisers_landmarks(gamer_frame):
    from facecast.fit.fitter import FitSettings, fit_frame

    model, tables, cap = gamer_frame.model, gamer_frame.tables, gamer_frame.capture
    images, cams = gamer_frame.images, gamer_frame.cameras
    truth = list(cap.truth_landmarks2d)
    # A prior in the wrong place: fitted from landmarks a third of the face's height to the side.
    shift = [np.asarray(t) + [np.ptp(t[:, 1]) / 3.0, 0.0] for t in truth]
    drifted = fit_frame(model, images, cams, rng=np.random.default_rng(0), tables=tables,
                        settings=FitSettings(init="landmarks", depth=True, budget_warps=100, pop_size=20),
                        landmarks=shift)
    calls = []

    def locate():
        calls.append(1)
        return truth

    # A lost_error nothing exceeds and a box too small to turn back in: the track stays in its wrong
    # pose, and only the check can tell.
    settings = TrackSettings(budget_warps=60, lost_error=np.inf, generic_budget=600, check_every=5,
                             box_pose=(0.02, 0.02, 0.02, 0.002, 0.002, 0.01, 0.002))
    kept = track_frame(model, images, cams, drifted, rng=np.random.default_rng(1), settings=settings,
                       tables=tables, depth=True, locate=locate, check=False)
    assert not calls and not kept.reinitialised
    off = disagreement(kept.landmarks, truth)
    assert off > settings.check_tol
    checked = track_frame(model, images, cams, drifted, rng=np.random.default_rng(1), settings=settings,
                          tables=tables, depth=True, locate=locate, check=True)
    assert len(calls) == 1 and checked.reinitialised
    assert disagreement(checked.landmarks, truth) < 0.5 * off
    assert checked.warps > kept.warps  # both fits counted


def test_pick_landmarks_keeps_the_fit_the_localiser_agrees_with(gamer_frame):
    from facecast.fit.fitter import FitSettings, fit_frame
    from facecast.fit.tracker import judged_error

    model, tables, cap = gamer_frame.model, gamer_frame.tables, gamer_frame.capture
    images, cams = gamer_frame.images, gamer_frame.cameras
    shift = [np.asarray(t) + [np.ptp(t[:, 1]) / 3.0, 0.0] for t in cap.truth_landmarks2d]
    drifted = fit_frame(model, images, cams, rng=np.random.default_rng(0), tables=tables,
                        settings=FitSettings(init="landmarks", depth=True, budget_warps=100, pop_size=20),
                        landmarks=shift)
    # Every result counts as lost, so the re-initialisation (from the coarse start, which finds the face
    # where it is) always competes with a tracked fit held in the drifted pose by a tiny box; the
    # "localiser" here says the face is where the drifted track put it.
    base = TrackSettings(budget_warps=60, lost_error=0.0, generic_budget=600,
                         box_pose=(0.02, 0.02, 0.02, 0.002, 0.002, 0.01, 0.002))
    runs = {}
    for pick in ("error", "landmarks"):
        calls = []

        def locate(calls=calls):
            calls.append(1)
            return shift

        runs[pick] = track_frame(model, images, cams, drifted, rng=np.random.default_rng(1),
                                 settings=replace(base, pick=pick), tables=tables, depth=True, locate=locate)
        assert len(calls) == (pick == "landmarks")  # the error alone needs no localiser
    by_error, by_landmarks = runs["error"], runs["landmarks"]
    assert by_error.reinitialised and not by_landmarks.reinitialised
    assert judged_error(by_error, cams, base) < judged_error(by_landmarks, cams, base)
    assert disagreement(by_landmarks.landmarks, shift) < disagreement(by_error.landmarks, shift)
    assert by_error.warps == by_landmarks.warps  # the same two fits, another choice
    # Where the localiser finds no face, the error decides.
    none = track_frame(model, images, cams, drifted, rng=np.random.default_rng(1),
                       settings=replace(base, pick="landmarks"), tables=tables, depth=True,
                       locate=lambda: [None] * len(cams))
    assert none.reinitialised and np.allclose(none.P, by_error.P)
    with pytest.raises(UsageError, match="pick"):
        TrackSettings(pick="nearest")


def test_follow_settings_keep_the_other_fields():
    from facecast.fit.tracker import follow_settings

    base = TrackSettings(budget_warps=123, check_every=5, lost_error=0.6)
    plain, located = follow_settings(base), follow_settings(base, landmarks=True)
    for s in (plain, located):
        assert (s.budget_warps, s.check_every, s.lost_error) == (123, 5, 0.6)
        assert s.two_camera_deg == 90.0 and s.lost_prior and s.generic_two_camera
    assert (plain.pick, plain.generic_init) == ("error", "coarse")
    assert (located.pick, located.generic_init) == ("landmarks", "landmarks")
    assert TrackSettings().pick == "error" and not TrackSettings().lost_prior  # the paper's defaults
