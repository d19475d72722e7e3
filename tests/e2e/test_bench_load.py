"""The load benchmarks over real router processes: `bench routers` delivers every message when
congestion blocks instead of dropping, and `bench stream` draws every player through a chain of
two routers, reporting the renderer's own CPU."""

import pytest

pytestmark = pytest.mark.e2e


def test_bench_routers_delivers_all_when_congestion_blocks():
    from bench.routers import run_routers

    figures = run_routers([6], (1,), rate=20.0, seconds=1.0, procs=1, sessions=2,
                          options={"block": True})
    run = figures["by_routers"]["1"]["by_publishers"]["6"]
    assert run["sent"] >= 6 * 10 and run["sent"] % 6 == 0
    assert run["received"] == run["sent"] and run["delivered"] == 1.0
    assert run["options"] == {"block": True} and run["latency_ms"]["p50"] is not None
    assert len(run["router_cpu_cores"]) == 1 and len(run["publisher_late_ticks"]) == 1


def test_bench_stream_draws_every_player_through_two_routers():
    from bench.stream import run_stream

    figures = run_stream([2], seconds=1.5, rate=20.0, size=(80, 60), seed=0, routers=(2,))
    run = figures["by_routers"]["2"]["by_players"]["2"]
    assert figures["by_players"] is figures["by_routers"]["2"]["by_players"]
    assert run["routers"] == 2 and run["players_drawn"] == 2 and set(run["per_player"]) == {"p00", "p01"}
    assert run["passes"] >= 1 and run["renderer_cpu_ms_per_frame"] > 0
    # the publishers' and both router processes' CPU over the run, per frame sent
    assert run["players_cpu_ms_per_frame_sent"] > 0 and run["routers_cpu_ms_per_frame_sent"] > 0
    assert 0 < run["delivered_total"] <= 1.0


def test_bench_stream_traces_where_the_renderers_time_went():
    from bench.stream import run_stream

    figures = run_stream([2], seconds=1.5, rate=20.0, size=(80, 60), seed=1, trace=True)
    run = figures["by_players"]["2"]
    trace = run["trace"]
    assert trace["passes"] == run["passes"] and trace["steps"] >= trace["passes"]
    frames = trace["all_frames"]
    # every frame drawn for the first time is split into transit, queueing and drawing
    assert frames["count"] == round(run["fps_total"] * 1.5)
    assert frames["transit_ms_p50"] >= 0 and frames["queued_ms_p50"] >= 0 and frames["drawing_ms_p50"] > 0
    assert set(trace["draw_parts_ms_total"]) == {"meshes", "submit", "read"}
    assert trace["late_frames"]["count"] >= 1 and trace["gc"]["collections"] >= 0
    # the publishers' own ticks, and the first second apart from the rest
    assert run["publisher_burst_ms_p50"] > 0 and run["publisher_tick_late_ms_p50"] is not None
    assert None not in (run["latency_ms_p99_first_second"], run["latency_ms_p99_after_first_second"])
    assert run["player_p99_ms_min"] <= run["player_p99_ms_max"] and run["redraws"] >= 0
