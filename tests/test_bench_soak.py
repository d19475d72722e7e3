"""bench soak's figures: slopes over a made-up series (a leak, a flat line, a start-up step that is
not a leak) and staleness per minute; then a short real run with its plot."""

from __future__ import annotations

import json

import numpy as np

from bench.soak import (
    Samples,
    StalenessHistogram,
    floor_trend,
    memory_slope,
    process_status,
    steady_slope,
    trend,
)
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


def test_trend_tells_growth_that_levels_off_from_a_leak():
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 1800.0, 1.0)
    warm = 200.0 + 10.0 * (1.0 - np.exp(-t / 60.0)) + rng.normal(0.0, 0.05, t.size)  # pools filling
    tr = trend(t, warm, warmup_s=10.0)
    assert tr["slope_per_min"] > 0.03  # the whole run after the warm-up: still pulled up by the start
    assert abs(tr["second_half_slope_per_min"]) < 0.01 and abs(tr["second_half_growth"]) < 0.3
    assert tr["start"] == warm[10] and tr["end"] == warm[-1]
    leak = warm + 0.25 * t / 60.0  # the same, plus a quarter MiB a minute
    tr = trend(t, leak, warmup_s=10.0)
    assert abs(tr["second_half_slope_per_min"] - 0.25) < 0.01
    assert abs(tr["second_half_growth"] - 0.25 * 14.9) < 0.5
    step = np.where(t < 1500.0, 100.0, 102.0)  # one late 2 MiB step counts in the second half
    assert trend(t, step)["second_half_growth"] == 2.0 and trend(t, step)["second_half_slope_per_min"] > 0
    assert trend([], [])["start"] is None


def test_the_floor_of_a_sawtooth_is_flat_unless_it_leaks():
    t = np.arange(0.0, 1800.0, 1.0)
    saw = 300.0 + 2.0 * ((t - 10.0) % 60.0) / 60.0  # climbs 2 MiB a minute, a trim each minute undoes it
    saw[-25:] = 300.0 + np.arange(25.0) * 0.3  # the run ends high in a saw
    tr = floor_trend(t, saw, warmup_s=10.0)
    assert tr["start"] == 300.0 and tr["growth"] == 0.0 and abs(tr["second_half_slope_per_min"]) < 1e-9
    assert trend(t, saw, warmup_s=10.0)["second_half_growth"] > 5.0  # the plain last value: a made-up rise
    leak = saw + 0.2 * t / 60.0
    tr = floor_trend(t, leak, warmup_s=10.0)
    assert abs(tr["slope_per_min"] - 0.2) < 0.01 and abs(tr["second_half_slope_per_min"] - 0.2) < 0.01
    assert tr["windows"] == 29 and tr["second_half_slope_stderr_per_min"] < 1e-9  # the floors lie on a line
    rng = np.random.default_rng(2)
    noisy = floor_trend(t, leak + rng.normal(0.0, 0.5, t.size) * (((t - 10.0) % 60.0) < 1.0), warmup_s=10.0)
    assert 0.005 < noisy["second_half_slope_stderr_per_min"] < 0.2  # floors with 0.5 MiB noise
    assert abs(noisy["second_half_slope_per_min"] - 0.2) < 4 * noisy["second_half_slope_stderr_per_min"]
    gaps = np.where(t % 120.0 < 60.0, np.nan, saw)  # windows with nothing finite are left out
    assert floor_trend(t, gaps, warmup_s=10.0)["growth"] == 0.0
    assert floor_trend([], [])["start"] is None and floor_trend(t, np.full(t.size, np.nan))["start"] is None


def test_status_of_a_process_that_is_gone_is_nan():
    import subprocess
    import sys

    me = process_status()
    assert me["VmRSS"] > 10.0 and me["RssAnon"] + me["RssFile"] + me["RssShmem"] == me["VmRSS"]
    assert me["Threads"] >= 1
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    assert all(np.isnan(v) for v in process_status(child.pid).values())


def test_samples_do_not_grow_past_their_capacity():
    samples = Samples(3)
    for i in range(5):
        samples.take(float(i), 10 * i)
    assert samples.n == 3 and list(samples.t) == [0.0, 1.0, 2.0] and list(samples.drawn) == [0, 10, 20]
    assert samples.rss_mb.min() > 0 and samples.threads.min() >= 1 and samples.files.min() >= 3
    assert samples.heap_in_use_mb.min() > 0 and samples.py_blocks.min() > 0 and samples.arenas.min() >= 1
    assert np.isnan(samples.router_rss_mb).all() and np.isnan(samples.traced_mb).all()  # none, no tracing
    series = samples.series(every=2)
    assert series["t"] == [0.0, 2.0] and series["router_rss_mb"] == [None, None]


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
    for key in ("rss_slope_mb_per_min", "rss_second_half_slope_mb_per_min", "files_slope_per_min",
                "threads_slope_per_min", "staleness_p99_ms"):
        assert np.isfinite(result[key]), key
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert result["router"] == "own process"
    series = result["series_every_10s"]
    assert min(series["router_rss_mb"]) > 10.0 and min(series["players_rss_mb"]) > 10.0
    assert min(series["heap_in_use_mb"]) > 0.0
    for name in ("rss_mb", "heap_in_use_mb", "heap_free_mb", "router_rss_mb"):
        assert np.isfinite(result["memory"][name]["slope_per_min"]), name
