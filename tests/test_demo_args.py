"""`facecast demo --gamer DIR` hands the folder to the analyzer it starts; a missing folder is a
usage error before anything starts."""

import argparse

import pytest

from facecast.errors import UsageError
from services import demo


def _parsed(*argv):
    parser = argparse.ArgumentParser()
    run = demo.demo(parser)
    return parser.parse_args(list(argv)), run


def test_gamer_folder_goes_to_the_analyzer(tmp_path):
    gamer = tmp_path / "gamer"
    gamer.mkdir()
    args, _ = _parsed("--gamer", str(gamer), "--out", str(tmp_path / "out"))
    assert args.gamer == gamer
    argv = demo.analyzer_arguments("tcp/127.0.0.1:1", tmp_path / "cache", tmp_path / "work", 10, 25.0, 3,
                                   args.gamer)
    assert argv[0] == "analyzer" and "--synthetic" in argv
    assert argv[argv.index("--gamer") + 1] == str(gamer)
    # the analyzer's own parser takes what the demo gives it
    from services.analyzer.main import analyzer

    parser = argparse.ArgumentParser()
    analyzer(parser)
    parsed = parser.parse_args(argv[1:])
    assert parsed.gamer == gamer and parsed.synthetic and parsed.frames == 10
    plain = demo.analyzer_arguments("tcp/127.0.0.1:1", tmp_path, tmp_path, 10, 25.0, 3)
    assert "--gamer" not in plain and "--budget" not in plain
    budget = demo.analyzer_arguments("tcp/127.0.0.1:1", tmp_path, tmp_path, 10, 25.0, 3, budget=300)
    assert parser.parse_args(budget[1:]).budget == 300
    from services.analyzer.main import tracker_settings
    from services.analyzer.service import TrackerSettings

    # one frame interval at 25 fps: a first frame published later holds the playout delay up
    default_age = TrackerSettings().restart_max_age
    assert tracker_settings(parser.parse_args(budget[1:])).restart_max_age == default_age == 0.04
    late = tracker_settings(parser.parse_args(plain[1:] + ["--publish-restarts"]))
    assert late.restart_max_age is None and late.budget_warps is None


def test_a_missing_gamer_folder_is_refused_before_anything_starts(tmp_path):
    args, run = _parsed("--gamer", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out"))
    with pytest.raises(UsageError, match="studio gamer"):
        run(args)
    assert not (tmp_path / "out" / "work").exists()


def test_the_renderer_takes_the_demos_arguments_and_writes_no_video(tmp_path):
    from services.renderer.main import renderer

    argv = demo.renderer_arguments("tcp/127.0.0.1:1", tmp_path / "cache", tmp_path / "work", "cartoon", 25.0)
    parser = argparse.ArgumentParser()
    renderer(parser)
    parsed = parser.parse_args(argv[1:])
    assert parsed.out is None and parsed.frame_log == tmp_path / "work" / "drawn.jsonl"
    assert parsed.size == "640x480" and parsed.delay == "auto"
    analyzer = demo.analyzer_arguments("tcp/127.0.0.1:1", tmp_path, tmp_path, 10, 25.0, 3)
    assert "--record-after" in analyzer


def test_latency_figures_take_each_frame_at_its_first_draw():
    drawn = [
        {"seq": 0, "capture_time": 10.0, "arrived_at": 10.020, "drawn_at": 10.030, "delay": 0.004},
        {"seq": 0, "capture_time": 10.0, "arrived_at": 10.020, "drawn_at": 10.070, "delay": 0.004},
        {"seq": 1, "capture_time": 10.04, "arrived_at": 10.050, "drawn_at": 10.052, "delay": 0.002},
        {"seq": 2, "capture_time": 10.08, "arrived_at": None, "drawn_at": 10.100, "delay": 0.002},
    ]
    f = demo.latency_figures(drawn)
    assert f["latency_ms_p50"] == pytest.approx(20.0) and f["latency_ms_p99"] == pytest.approx(29.8)
    assert f["transit_ms_p50"] == pytest.approx(15.0) and f["arrival_to_drawn_ms_p99"] == pytest.approx(9.92)
    assert f["playout_delay_ms_median"] == pytest.approx(3.0) and f["draws_per_frame"] == pytest.approx(4 / 3)
    assert demo.latency_figures([])["latency_ms_p99"] is None


def test_the_demos_avatar_images_are_the_renderers(tmp_path):
    """demo.mp4's avatar column is drawn again from the frame log: the same pixels the renderer
    drew in its loop for the demo's one player."""
    import time

    import numpy as np

    from bench.stream import bench_profile, studio_avatar
    from protocol.codec import encode_frame, encode_profile
    from protocol.keys import frame_key, online_key, profile_key
    from protocol.messages import Frame
    from services.memory_bus import InMemoryBus, InMemoryNetwork
    from services.renderer.grid import GridDrawer
    from services.renderer.playout import PlayoutConfig
    from services.renderer.service import RendererConfig, RendererService

    avatar = studio_avatar()
    net = InMemoryNetwork()
    senders = {}
    for i, name in enumerate((demo.PLAYER,)):
        bus = InMemoryBus(net)
        profile = bench_profile(name, avatar.vertex_map.n_params, np.random.default_rng(i))
        bus.serve(profile_key("s", name), encode_profile(profile))
        bus.declare_token(online_key("s", name))
        senders[name] = bus, profile.ranges
    size = (160, 120)
    service = RendererService(InMemoryBus(net), RendererConfig(session="s", playout=PlayoutConfig(delay=0.0),
                                                               fetchers=0), {"cartoon": avatar},
                              GridDrawer(*size))
    service.step()
    rng = np.random.default_rng(3)
    drawn = []
    for seq in range(3):
        for name, (bus, ranges) in senders.items():
            frame = Frame(seq=seq, capture_time=time.time(), appearance=rng.uniform(-2, 2, 24),
                          pose=np.array([0, 0.3 * seq - 0.3, 0, 0, 0, 1.0]), fit_error=0.1)
            bus.put(frame_key("s", name), encode_frame(frame, ranges))
        drawn += [d for d in service.step() if d.player == demo.PLAYER]
    assert len(drawn) == 3
    log = [{"c_avatar": d.c_avatar.tolist(), "pose": d.pose.tolist()} for d in drawn]
    again = list(demo.avatar_images(log, avatar, size))
    for d, rgb in zip(drawn, again, strict=True):
        assert rgb.shape == (120, 160, 3) and np.array_equal(rgb, d.rgb)
    assert not np.array_equal(again[0], again[2])


def test_the_progress_count_reads_only_complete_new_lines(tmp_path):
    path = tmp_path / "log.jsonl"
    count = demo.LineCount(path)
    assert count() == 0  # not written yet
    path.write_bytes(b'{"seq": 0}\n{"seq": 1}\n{"se')
    assert count() == 2
    with path.open("ab") as f:
        f.write(b'q": 2}\n')
    assert count() == 3 and count.offset == path.stat().st_size
    assert count() == 3


def test_the_demos_processes_run_blas_on_one_thread_unless_told_otherwise():
    assert demo.child_environment({"PATH": "/bin"}) == {"PATH": "/bin", "OPENBLAS_NUM_THREADS": "1"}
    assert demo.child_environment({"OPENBLAS_NUM_THREADS": "2"})["OPENBLAS_NUM_THREADS"] == "2"
