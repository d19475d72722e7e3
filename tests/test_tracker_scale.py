"""The tracker's scale range: a person-specific model is life size, so tracked fits can hold the scale
gene to a band around 1 instead of letting it trade against depth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from facecast.fit.start import SearchBox
from facecast.fit.tracker import SCALE_GENE, TrackSettings, clamp_gene, track_frame


def test_clamp_gene_cuts_one_interval_and_pulls_a_far_one_back():
    box = SearchBox(low=np.array([0.0, 0.9]), high=np.array([1.0, 1.3]))
    cut = clamp_gene(box, 1, 0.96, 1.04)
    assert np.allclose(cut.low, [0.0, 0.96]) and np.allclose(cut.high, [1.0, 1.04])
    far = clamp_gene(SearchBox(low=np.array([0.0, 1.2]), high=np.array([1.0, 1.4])), 1, 0.96, 1.04)
    assert np.allclose(far.low, [0.0, 0.96]) and np.allclose(far.high, [1.0, 1.04])
    assert np.allclose(far.low[0], 0.0) and np.allclose(far.high[0], 1.0)  # the other genes untouched


def test_a_tracked_fit_keeps_the_scale_in_range(gamer_frame):
    from facecast.fit.fitter import FitSettings, fit_frame

    model, tables, cap = gamer_frame.model, gamer_frame.tables, gamer_frame.capture
    images, cams = gamer_frame.images, gamer_frame.cameras
    start = fit_frame(model, images, cams, rng=np.random.default_rng(0), tables=tables,
                      settings=FitSettings(init="landmarks", depth=True, budget_warps=300, pop_size=20),
                      landmarks=list(cap.truth_landmarks2d))
    off = replace(start, P=np.concatenate([start.P[:SCALE_GENE], [1.25]]))  # a prior that drifted 25 % large
    settings = TrackSettings(budget_warps=100, lost_error=np.inf)
    free = track_frame(model, images, cams, off, rng=np.random.default_rng(1), settings=settings,
                       tables=tables)
    held = track_frame(model, images, cams, off, rng=np.random.default_rng(1), tables=tables,
                       settings=replace(settings, scale_range=(0.96, 1.04)))
    assert 0.96 <= held.P[SCALE_GENE] <= 1.04
    assert free.P[SCALE_GENE] > 1.1  # without the range the scale stays near the drifted prior
