"""The renderer loop's trace: what each step did, the collector's pauses, and the split of a
late picture's latency into transit, queueing and drawing; the loop's frozen heap."""

import gc
import threading
import time

import pytest

from services.renderer.main import RunOptions, run_renderer
from services.renderer.playout import PlayoutConfig
from services.renderer.service import RendererConfig
from services.renderer.trace import LoopTrace, StepRecord
from tests.test_renderer_service import CountingDrawer, send, world


def test_the_split_of_each_latency_follows_the_timeline():
    trace = LoopTrace()
    # passes of 1, 3 and 5 tiles costing 0.5 ms + 0.4 ms a tile, drawn from 10, 20 and 30 ms
    for start, tiles in ((0.010, 1), (0.020, 3), (0.030, 5)):
        took = 0.0005 + 0.0004 * tiles
        trace.step(StepRecord(start - 0.001, start - 0.0005, start, start + took, tiles, tiles))
    trace.step(StepRecord(0.040, 0.0401, 0.0402, 0.0402, 0, 0))  # nothing to draw
    # (capture, arrived, started, drawn): one frame arrives during the second pass
    frames = [(0.000, 0.002, 0.010, 0.0109),
              (0.015, 0.021, 0.030, 0.0325),
              (0.016, 0.018, 0.020, 0.0217)]
    s = trace.summary(frames, tail_ms=30.0)
    assert s["steps"] == 4 and s["passes"] == 3
    assert s["pass_fixed_ms"] == pytest.approx(0.5) and s["pass_ms_per_tile"] == pytest.approx(0.4)
    assert s["tiles_per_pass"]["max"] == 5
    assert s["phase_ms_total"]["take"] == pytest.approx(3 * 0.5 + 0.1)
    every = s["all_frames"]
    assert every["count"] == 3
    assert every["transit_ms_p50"] == pytest.approx(2.0)   # 2, 6, 2 ms
    assert every["queued_ms_p50"] == pytest.approx(8.0)    # 8, 9, 2 ms
    assert every["arrived_during_a_pass"] == pytest.approx(1 / 3)
    # latencies 10.9, 17.5 and 5.7 ms: none over 30 ms, one over 15 ms
    assert s["late_frames"]["count"] == 0
    late = trace.summary(frames, tail_ms=15.0)["late_frames"]
    assert late["count"] == 1 and late["transit_ms_p50"] == pytest.approx(6.0)
    assert late["arrived_during_a_pass"] == 1.0 and late["that_pass_ms_p50"] == pytest.approx(1.7)


def test_the_collectors_pauses_are_recorded_while_watched_only():
    trace = LoopTrace()
    trace.watch_gc()
    try:
        gc.collect()
    finally:
        trace.unwatch_gc()
    assert trace.gc_pauses and trace.gc_pauses[-1][2] == 2 and trace.gc_pauses[-1][1] >= 0
    n = len(trace.gc_pauses)
    gc.collect()
    assert len(trace.gc_pauses) == n
    assert trace.summary()["gc"]["by_generation"]["2"] >= 1


def test_a_traced_service_records_its_steps_and_the_loop_its_waits():
    config = RendererConfig(session="s", playout=PlayoutConfig(delay=0.0, max_extrapolation=0.0,
                                                               fade=1000.0),
                            fetchers=0, redraw_interval=1000.0)
    service, senders, drawer = world(["alice", "bob"], config)
    service.trace = trace = LoopTrace(clock=service.clock)
    service.step()
    for name in senders:
        send(senders, name, 0)
    drawn = service.step()
    assert len(drawn) == 2
    step = trace.steps[-1]
    assert step.tiles == 2 and step.messages == 2
    assert step.start <= step.taken <= step.planned <= step.end
    assert drawn[0].started_at == step.planned and drawn[0].drawn_at == step.end
    service.step()
    assert trace.steps[-1].tiles == 0
    # the loop notes each wait: asked for, got, whether frames woke it
    run_renderer(service, RunOptions(duration=0.05, max_wait=0.01), threading.Event())
    assert trace.waits and all(asked > 0 and got >= 0 for _, asked, got, _ in trace.waits)
    service.close()


def test_the_heap_is_frozen_while_the_loop_runs_and_given_back_after():
    config = RendererConfig(session="s", fetchers=0)
    service, senders, _ = world(["alice"], config)
    seen = []
    stop = threading.Event()

    def sink(d):
        seen.append(gc.get_freeze_count())
        stop.set()

    def feed():
        for seq in range(50):
            if stop.is_set():
                return
            send(senders, "alice", seq)
            time.sleep(0.02)

    frozen_before = gc.get_freeze_count()
    feeder = threading.Thread(target=feed)
    feeder.start()
    run_renderer(service, RunOptions(duration=5.0), stop, sinks=[sink])
    feeder.join()
    assert seen and seen[0] > frozen_before
    assert gc.get_freeze_count() == frozen_before
    # and not with freeze_gc off
    seen.clear()
    stop.clear()
    feeder = threading.Thread(target=feed)
    feeder.start()
    run_renderer(service, RunOptions(duration=5.0, freeze_gc=False), stop, sinks=[sink])
    feeder.join()
    assert seen and seen[0] == frozen_before
    service.close()



def test_a_joining_player_is_made_ready_before_its_first_frame():
    class PlacingDrawer(CountingDrawer):
        def __init__(self):
            super().__init__()
            self.placed = []

        def place(self, player):
            self.placed.append(player)

    config = RendererConfig(session="s", fetchers=0)
    service, senders, _ = world(["alice", "bob"], config)
    service.drawer = drawer = PlacingDrawer()
    service.step()  # presence and profiles: no frame has come yet
    assert sorted(drawer.placed) == ["alice", "bob"]
    assert service.playout.players == ["alice", "bob"] and drawer.passes == []
    send(senders, "alice", 0)
    assert [d.player for d in service.step()] == ["alice"]
    assert sorted(drawer.placed) == ["alice", "bob"]  # placed once
    service.close()
