"""The tracker's local polish after the genetic search (TrackSettings.refine_iter)."""

from __future__ import annotations

import numpy as np
import pytest

from facecast.errors import UsageError
from facecast.fit.tracker import TrackSettings, track_frame


def test_refine_iter_must_not_be_negative():
    with pytest.raises(UsageError, match="refine_iter"):
        TrackSettings(refine_iter=-1)


def test_the_polish_lowers_the_tracked_error_and_is_off_at_zero(small_enrolment, gamer_frame):
    from enroll.gamer import gray, synthetic_capture
    from facecast.fit.fitter import FitSettings, fit_frame

    model, tables, cams = gamer_frame.model, gamer_frame.tables, gamer_frame.cameras
    head, style = small_enrolment.gamer
    prior = fit_frame(model, gamer_frame.images, cams, rng=np.random.default_rng(0),
                      tables=tables,
                      settings=FitSettings(init="landmarks", depth=True, budget_warps=300, pop_size=20),
                      landmarks=list(gamer_frame.capture.truth_landmarks2d))
    w = np.zeros(len(style.scale))
    w[0] = 0.6  # a new expression in the next frame
    nxt = synthetic_capture(head, w, cams, np.random.default_rng(4))
    images = [gray(i) for i in nxt.images]
    runs = {}
    for n_iter in (0, 12):
        settings = TrackSettings(budget_warps=200, lost_error=np.inf, refine_iter=n_iter)
        runs[n_iter] = track_frame(model, images, cams, prior, rng=np.random.default_rng(5),
                                   settings=settings, tables=tables)
    plain, polished = runs[0], runs[12]
    assert plain.warps <= 200 + 2
    assert polished.warps > plain.warps
    assert polished.error < plain.error
