"""bench soak's figures: slopes over a made-up series (a leak, a flat line, a start-up step that is
not a leak) and staleness per minute; then a short real run with its plot."""

from __future__ import annotations

import json

import numpy as np

from bench.soak import StalenessHistogram, memory_slope, steady_slope
from facecast.cli import main


def test_slopes_of_made_up_series():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 600.0, 1.0)
    leak = 200.0 + 0.5 * t / 60.0 + rng.normal(0.0, 0.2, t.size)  # 0.5 MiB a minute, noisy
    assert abs(memory_slope(t, leak) - 0.5) < 0.02
    flat = np.full(t.size, 100.0)
    assert abs(memory_slope(t, flat)) < 1e-9
    # a start-up step inside the warm-up is not growth; the same step later is
    startup = np.where(t < 5.0, 150.0, 200.0)
    assert abs(steady_slope(t, startup, warmup_s=10.0)) < 1e-9
    assert steady_slope(t, np.where(t < 300.0, 150.0, 200.0), warmup_s=10.0) > 1.0
    assert memory_slope(t[:1], leak[:1]) == 0.0 and steady_slope([], []) == 0.0
    # a short run keeps its second half
    short = np.arange(0.0, 8.0)
    assert abs(steady_slope(short, 2.0 * short, warmup_s=10.0) - 120.0) < 1e-9


def test_staleness_by_minute():
    hist = StalenessHistogram()
    for t, stale in [(1.0, 0.010), (2.0, 0.030), (61.0, 0.020), (62.0, 0.020), (63.0, 0.100), (64.0, 99.0)]:
        hist.add(t, stale)
    rows = hist.by_minute()
    assert [r["minute"] for r in rows] == [0, 1] and [r["drawn"] for r in rows] == [2, 4]
    assert rows[0]["p50_ms"] == 11.0 and rows[0]["max_ms"] == 31.0  # upper edges of 1 ms bins
    assert rows[1]["max_ms"] == 10_000.0  # beyond the last bin: counted there
    total = hist.total()
    assert total["drawn"] == 6 and total["p50_ms"] == 21.0


def test_a_short_soak_reports_and_plots(tmp_path, capsys):
    out, png = tmp_path / "soak.json", tmp_path / "soak.png"
    code = main(["bench", "soak", "--minutes", "0.1", "--players", "2", "--rate", "20", "--size", "160x120",
                 "--json", str(out), "--plot", str(png), "--quiet"])
    assert code == 0
    result = json.loads(out.read_text())
    assert result["frames_sent"] > 0 and result["drawn"] > 0
    for key in ("rss_slope_mb_per_min", "files_slope_per_min", "threads_slope_per_min", "staleness_p99_ms"):
        assert np.isfinite(result[key]), key
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
