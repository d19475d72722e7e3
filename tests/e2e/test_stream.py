"""End to end over a real router on loopback: synthetic gamer -> analyzer process -> renderer
process -> avatar frames, with C_A equal to the ATM of the analyzer's C_G within quantisation."""

from __future__ import annotations

import json
import urllib.request

import numpy as np
import pytest
from e2e_helpers import wait_for

from facecast.net import free_port
from facecast.testing.processes import facecast_child

pytestmark = pytest.mark.e2e


def _read_jsonl(path):
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def near_segment(x, a, b, tol) -> bool:
    """Whether some point a + t·(b - a), t in [0, 1], lies within ``tol`` (per coordinate) of x.

    Each coordinate bounds t to an interval; x is near the segment when the intervals meet inside
    [0, 1]. This is what a played-out value between two quantised frames satisfies, whatever the
    interpolation point (which depends on when the renderer drew)."""
    x, a, b, tol = (np.broadcast_to(np.asarray(v, dtype=np.float64), np.shape(x)) for v in (x, a, b, tol))
    d = b - a
    moving = d != 0
    if np.any(np.abs(x - a)[~moving] > tol[~moving]):
        return False
    ends = np.stack([(x - tol - a)[moving] / d[moving], (x + tol - a)[moving] / d[moving]])
    lo = max(0.0, float(ends.min(axis=0).max(initial=0.0)))
    hi = min(1.0, float(ends.max(axis=0).min(initial=1.0)))
    return lo <= hi


def test_near_segment_is_a_per_coordinate_bound():
    a, b, tol = np.array([0.0, 0.0]), np.array([1.0, 2.0]), np.array([0.01, 0.01])
    assert near_segment([0.5, 1.0], a, b, tol) and near_segment([0.0, 0.0], a, b, tol)
    assert near_segment([1.009, 2.0], a, b, tol)
    assert not near_segment([0.5, 1.05], a, b, tol)  # each coordinate close to some t, not the same t
    assert not near_segment([1.02, 2.0], a, b, tol)  # past the end
    assert near_segment([0.5, 0.3], [0.0, 0.3], [1.0, 0.3], [0.01, 0.001])  # a still coordinate
    assert not near_segment([0.5, 0.302], [0.0, 0.3], [1.0, 0.3], [0.01, 0.001])


def test_synthetic_gamer_streams_to_a_renderer(tmp_path, router_endpoint, small_enrolment):
    avatars_dir, profiles_dir = small_enrolment.avatars_dir, small_enrolment.profiles_dir
    profile = small_enrolment.profile
    out = tmp_path / "out"
    http = f"127.0.0.1:{free_port()}"
    renderer = facecast_child(
        "renderer", "--connect", router_endpoint, "--session", "s1", "--avatars-dir",
        str(avatars_dir), "--out", str(out), "--frame-log", str(tmp_path / "drawn.jsonl"),
        "--stats", str(tmp_path / "renderer.json"), "--idle-exit", "3", "--duration", "240",
        "--size", "320x240", "--http", http)
    analyzer = facecast_child(
        "analyzer", "--connect", router_endpoint, "--session", "s1", "--player", "gamer1",
        "--profiles", str(profiles_dir), "--synthetic", "--frames", "16", "--fps", "10",
        "--record", str(tmp_path / "rec"), "--stats", str(tmp_path / "analyzer.json"))

    def live_view_shows_the_player():
        try:
            with urllib.request.urlopen(f"http://{http}/status.json", timeout=2) as r:
                players = json.loads(r.read())["players"]
            with urllib.request.urlopen(f"http://{http}/frame.jpg", timeout=2) as r:
                jpeg = r.read()
        except OSError:
            return False
        return "gamer1" in players and jpeg[:2] == b"\xff\xd8"

    try:
        assert wait_for(live_view_shows_the_player, timeout=240, step=0.2), (analyzer.tail(), renderer.tail())
        assert analyzer.wait(300) == 0, analyzer.tail()
        r_done = wait_for(lambda: renderer.poll() is not None, timeout=60)
        assert r_done, f"the renderer did not stop after the player left\n{renderer.tail()}"
        assert renderer.wait(10) == 0, renderer.tail()
        r_err = renderer.stderr
    finally:
        for child in (analyzer, renderer):
            child.stop()

    fitted = {e["seq"]: np.array(e["C"]) for e in _read_jsonl(tmp_path / "rec" / "analyzer.jsonl")}
    assert sorted(fitted) == list(range(16))
    drawn = _read_jsonl(tmp_path / "drawn.jsonl")
    assert drawn, r_err  # how many images a loaded machine draws of 16 frames is not counted
    A0 = profile.to_wire().atm("cartoon")
    ranges = profile.ranges.appearance
    tol = (ranges.hi - ranges.lo) / (2.0 ** ranges.bits - 1) + 1e-9  # one quantisation step
    checked = 0
    for d in drawn:
        assert d["player"] == "gamer1" and d["avatar"] == "cartoon"
        c_g = np.array(d["appearance"])
        np.testing.assert_allclose(np.array(d["c_avatar"]), A0 @ c_g, atol=1e-9)
        seq = d["seq"]
        if d["state"] in ("held", "interpolated") and seq in fitted and seq - 1 in fitted:
            lo, hi = profile.ranges.appearance.lo, profile.ranges.appearance.hi
            b = np.clip(fitted[seq], lo, hi)
            # between frame seq and the newest one before it that the renderer got: seq - 1, unless
            # zenoh dropped that one (frames go out with congestion control DROP)
            starts = [np.clip(fitted[j], lo, hi) for j in range(seq - 1, -1, -1) if j in fitted]
            assert any(near_segment(c_g, a, b, tol) for a in starts), (seq, c_g, starts[0], b, tol)
            checked += 1
    assert checked >= 1
    stats = json.loads((tmp_path / "renderer.json").read_text())
    assert stats["counts"]["joined"] == 1 and stats["counts"]["left"] == 1
    assert stats["rejected"] == {}
    assert (out / "gamer1.mp4").stat().st_size > 1000
    summary = json.loads((tmp_path / "analyzer.json").read_text())
    assert summary["frames"] == 16 and summary["bytes_per_frame"] <= 64
    # the camera ran on while the analyzer was busy (its first fit takes seconds): the analyzer
    # took the newest frame each time, stamped when the camera took it, and counted the rest
    entries = _read_jsonl(tmp_path / "rec" / "analyzer.jsonl")
    index = np.array([e["index"] for e in entries])
    stamps = np.array([e["capture_time"] for e in entries])
    assert np.all(np.diff(index) >= 1)
    np.testing.assert_allclose(stamps - stamps[0], (index - index[0]) / 10.0, atol=1e-6)
    # a frame the analyzer read and did not publish is counted: a fit from scratch that ended long
    # after its frame was taken (withheld), and a frame taken meanwhile that it skipped
    assert summary["camera_dropped"] + summary["withheld"] + summary["skipped"] == index[-1] + 1 - len(index)
    # what was drawn carries those stamps (to the wire's precision)
    assert all(np.min(np.abs(stamps - d["capture_time"])) < 1e-3 for d in drawn)
