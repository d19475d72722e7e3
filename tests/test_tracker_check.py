"""The tracker's check against the localiser: a track that drifted to a wrong pose with a small error is
caught by comparing its landmarks with the localiser's, and fitted again from those."""

from __future__ import annotations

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
