"""The VMC bridge's messages and axes, the recording file (round trip, torn records, info) and replay,
over in-memory buses (the real network is in tests/e2e/test_bridge_e2e.py)."""

from __future__ import annotations

import dataclasses
import socket
import threading

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle

from enroll.arkit import DRIVEN
from facecast.errors import DataError, UsageError
from facecast.geometry import euler_to_matrix
from protocol.codec import decode_frame, encode_frame, encode_profile
from protocol.keys import frame_key, online_key, profile_key
from protocol.messages import Frame, Profile, UnitMap
from protocol.quantize import Ranges
from services.bridge.recording import Record, RecordingWriter, describe, read_recording
from services.bridge.replay import Recorder, ReplayOptions, replay, shared_bus
from services.bridge.vmc import (
    UdpSender,
    VmcBridge,
    VmcConfig,
    head_pose_unity,
    quaternion,
    vmc_bundle,
    vmc_frame,
)
from services.memory_bus import InMemoryBus, InMemoryNetwork

M = 6


def _profile(player="alice", units=True):
    rng = np.random.default_rng(1)
    ranges = Ranges.build([-0.8, -1.6, -0.8, -0.2, -0.2, 0.5], [0.8, 1.6, 0.8, 0.2, 0.2, 2.0],
                          -3 * np.ones(M), 3 * np.ones(M))
    um = UnitMap(units=("jaw_open", "eye_close_left", "brow_raise_right"),
                 matrix=rng.normal(0, 0.2, (3, M)), offset=np.array([0.3, 0.5, 0.2])) if units else None
    return Profile(player=player, avatar_ids=("cartoon",), atms=(rng.normal(size=(4, M)),), ranges=ranges,
                   units=um)


def _frames(profile, n, rng):
    """n Frames as they come off the wire (already quantised)."""
    out = []
    for i in range(n):
        f = Frame(seq=i, capture_time=100.0 + i / 25, pose=[0.1, -0.2, 0.05, 0.01, -0.02, 1.0],
                  appearance=rng.uniform(-2, 2, M), fit_error=0.1)
        out.append(decode_frame(encode_frame(f, profile.ranges), profile.ranges))
    return out


# --- axes and messages ---------------------------------------------------------------------------

def test_quaternion_reproduces_the_rotation():
    for angles in ([0.0, 0.0, 0.0], [0.3, -0.7, 0.2], [-1.2, 0.4, 2.9], [0.0, 3.1, 0.0]):
        R = euler_to_matrix(*angles)
        x, y, z, w = quaternion(R)
        Rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                       [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                       [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(Rq, R, atol=1e-12)


def test_unity_axes_are_the_x_mirror():
    pose = np.array([0.2, 0.5, -0.3, 0.04, -0.01, 1.0])
    position, (x, y, z, w) = head_pose_unity(pose)
    np.testing.assert_allclose(position, [-0.04, -0.01, 0.0])
    S = np.diag([-1.0, 1.0, 1.0])
    R_unity = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(R_unity, S @ euler_to_matrix(*pose[:3]) @ S, atol=1e-12)
    # Turning to the player's left (+yaw, towards facecast +x) turns the Unity nose to -x: its own left.
    _, q = head_pose_unity(np.array([0.0, 0.4, 0.0, 0, 0, 1]))
    nose = np.array([[1 - 2 * (q[1] ** 2 + q[2] ** 2), 0, 2 * (q[0] * q[2] + q[1] * q[3])]])[0]
    assert nose[2] < 0 and q[1] < 0


def test_vmc_bundle_holds_the_protocol_messages_in_order():
    profile = _profile()
    frame = _frames(profile, 1, np.random.default_rng(2))[0]
    v = vmc_frame("alice", frame, profile)
    msgs = [c for c in OscBundle(vmc_bundle(v))]
    addresses = [m.address for m in msgs]
    assert addresses[:3] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Bone/Pos"]
    assert addresses[-1] == "/VMC/Ext/Blend/Apply"
    assert addresses[3:-1] == ["/VMC/Ext/Blend/Val"] * len(DRIVEN)
    assert msgs[2].params[0] == "Head" and len(msgs[2].params) == 8
    got = {m.params[0]: m.params[1] for m in msgs[3:-1]}
    assert list(got) == list(DRIVEN)
    w = profile.units.apply(frame.appearance)
    assert got["jawOpen"] == pytest.approx(w[0], abs=1e-6)
    assert got["eyeBlinkLeft"] == pytest.approx(w[1], abs=1e-6)
    assert got["browOuterUpRight"] == pytest.approx(w[2], abs=1e-6)
    assert got["browInnerUp"] == pytest.approx(0.5 * w[2], abs=1e-6)
    assert got["mouthSmileLeft"] == 0.0


def test_a_profile_without_a_map_says_what_to_do():
    profile = _profile(units=False)
    with pytest.raises(UsageError, match="enroll gamer"):
        vmc_frame("alice", _frames(profile, 1, np.random.default_rng(3))[0], profile)


def test_sending_to_nobody_never_raises_or_blocks():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nobody listens there now
    sender = UdpSender("127.0.0.1", port)
    for _ in range(200):
        sender.send(b"x" * 1200)
    sender.close()
    assert sender.sent + sender.dropped == 200 and sender.sent > 0


def test_bridge_sends_the_newest_frame_once_and_only_for_its_player():
    net = InMemoryNetwork()
    player, other, listener = InMemoryBus(net), InMemoryBus(net), InMemoryBus(net)
    profile = _profile()
    player.serve(profile_key("s", "alice"), encode_profile(profile))
    player.declare_token(online_key("s", "alice"))
    other.serve(profile_key("s", "bob"), encode_profile(_profile("bob", units=False)))
    sent: list[bytes] = []
    now = [0.0]
    bridge = VmcBridge(listener, VmcConfig(session="s", max_rate=10.0), sent.append, clock=lambda: now[0])
    frames = _frames(profile, 4, np.random.default_rng(4))
    other.put(frame_key("s", "bob"), encode_frame(frames[0], profile.ranges))  # no map: never chosen
    for f in frames[:3]:
        player.put(frame_key("s", "alice"), encode_frame(f, profile.ranges))
    v = bridge.step()
    assert v is not None and v.player == "alice" and v.seq == 2 and len(sent) == 1
    assert bridge.step() is None  # nothing new
    player.put(frame_key("s", "alice"), encode_frame(frames[3], profile.ranges))
    player.put(frame_key("s", "alice"), encode_frame(frames[1], profile.ranges))  # late: ignored
    assert bridge.step() is None  # rate limit: 0.1 s not passed
    now[0] = 0.1
    v = bridge.step()
    assert v.seq == 3 and len(sent) == 2
    assert bridge.counts["sent"] == 2 and bridge.counts["bytes"] == sum(map(len, sent))
    bridge.close()


# --- recordings ----------------------------------------------------------------------------------

def _write(path, profile, frames, leave=True):
    with RecordingWriter(path, "s1", 1000.0) as w:
        w.write(Record("join", 1000.0, "alice"))
        w.write(Record("profile", 1000.01, "alice", encode_profile(profile)))
        for i, f in enumerate(frames):
            w.write(Record("frame", 1000.1 + i * 0.04, "alice", encode_frame(f, profile.ranges)))
        if leave:
            w.write(Record("leave", 1000.1 + len(frames) * 0.04, "alice"))
    return path


def test_recording_round_trip_and_info(tmp_path):
    profile = _profile()
    frames = _frames(profile, 25, np.random.default_rng(5))
    path = _write(tmp_path / "r.fcrec", profile, frames)
    rec = read_recording(path)
    assert rec.session == "s1" and not rec.torn and len(rec.records) == 28
    assert [r.kind for r in rec.records[:3]] == ["join", "profile", "frame"]
    assert rec.records[2].payload == encode_frame(frames[0], profile.ranges)
    info = describe(rec)
    a = info["players"]["alice"]
    assert a["frames"] == 25 and a["joins"] == 1 and a["leaves"] == 1 and a["profiles"] == 1
    assert a["bytes_per_frame"] == len(encode_frame(frames[0], profile.ranges))
    assert a["payload_bytes_per_minute"] == round(25 * a["bytes_per_frame"] / (a["seconds"] / 60))
    # each frame record adds its header, kind, time and player to the payload; the profile is apart
    assert a["payload_bytes_per_minute"] < a["recording_bytes_per_minute"] < 3 * a["payload_bytes_per_minute"]
    assert a["other_bytes"] > len(encode_profile(profile))
    assert info["duration_s"] == pytest.approx(1.1, abs=1e-6)
    with pytest.raises(UsageError, match="never overwritten"):
        RecordingWriter(path, "s1", 0.0)


def test_a_torn_last_record_is_ignored(tmp_path):
    profile = _profile()
    frames = _frames(profile, 10, np.random.default_rng(6))
    full = _write(tmp_path / "r.fcrec", profile, frames, leave=False).read_bytes()
    n_records = len(read_recording(tmp_path / "r.fcrec").records)
    for cut in (1, 5, 9, 20):
        torn = tmp_path / f"t{cut}.fcrec"
        torn.write_bytes(full[:-cut])
        rec = read_recording(torn)
        assert rec.torn and rec.torn_bytes > 0 and len(rec.records) == n_records - 1
        assert describe(rec)["torn"]
    flipped = bytearray(full)
    flipped[-3] ^= 0xFF  # the last record's body no longer matches its checksum
    (tmp_path / "crc.fcrec").write_bytes(bytes(flipped))
    assert read_recording(tmp_path / "crc.fcrec").torn


@pytest.mark.parametrize("data, match", [
    (b"hello", "not a facecast recording"),
    (b"FCREC\n", "header"),
    (b"FCREC\n\x02\x00\x00\x00", "header"),
])
def test_what_is_not_a_recording_is_refused(tmp_path, data, match):
    (tmp_path / "x").write_bytes(data)
    with pytest.raises(DataError, match=match):
        read_recording(tmp_path / "x")


def test_a_truncated_recording_replays_up_to_the_tear(tmp_path):
    profile = _profile()
    frames = _frames(profile, 12, np.random.default_rng(7))
    full = _write(tmp_path / "r.fcrec", profile, frames, leave=False).read_bytes()
    (tmp_path / "t.fcrec").write_bytes(full[:-10])  # into the last frame, as a crash would leave it
    rec = read_recording(tmp_path / "t.fcrec")
    assert rec.torn and [r.kind for r in rec.records].count("frame") == 11
    net = InMemoryNetwork()
    source, watcher = InMemoryBus(net), InMemoryBus(net)
    sub = watcher.subscribe("facecast/again/*/frame")
    presence = watcher.watch("facecast/again/*/online")
    seen_profile = []
    now = [0.0]  # the replay's clock moves only when it sleeps, so it sleeps before every later frame

    def sleep(dt):  # a renderer asks for the profile while the replay runs
        now[0] += dt
        if not seen_profile:
            seen_profile.append(watcher.get(profile_key("again", "alice")))

    counts = replay(rec, shared_bus(source), ReplayOptions(session="again", speed=1000.0), sleep=sleep,
                    clock=lambda: now[0])
    got = sub.drain()
    recorded = [decode_frame(r.payload, profile.ranges) for r in rec.records if r.kind == "frame"]
    replayed = [decode_frame(m.payload, profile.ranges) for m in got]
    assert counts["frame"] == 11 and [f.seq for f in replayed] == list(range(11))
    for a, b in zip(recorded, replayed, strict=True):  # the same frames, on a time line 1000x faster
        assert b == dataclasses.replace(a, capture_time=b.capture_time)
        assert b.capture_time == pytest.approx(recorded[0].capture_time
                                               + (a.capture_time - recorded[0].capture_time) / 1000.0)
    assert replayed[-1].capture_time < recorded[-1].capture_time
    assert seen_profile == [encode_profile(profile)]
    # the replay withdraws the token at its end although no leave was recorded
    assert [m.kind for m in presence.drain()] == ["put", "delete"]


def test_replay_keeps_the_recorded_timing():
    profile = _profile()
    records = tuple(Record("frame", 50.0 + t, "alice", encode_frame(f, profile.ranges))
                    for t, f in zip((0.0, 0.5, 0.6, 2.0), _frames(profile, 4, np.random.default_rng(8)),
                                    strict=True))
    from services.bridge.recording import Recording

    rec = Recording(path=None, session="s1", started=50.0, version=1, records=records, torn=False,
                    torn_bytes=0, size=0)
    now = [0.0]
    puts = []

    class Bus:
        def put(self, key, payload):
            puts.append((key, now[0]))

    def sleep(dt):
        now[0] += dt

    replay(rec, lambda p: Bus(), ReplayOptions(speed=2.0), sleep=sleep, clock=lambda: now[0])
    assert [t for _, t in puts] == pytest.approx([0.0, 0.25, 0.3, 1.0])
    assert {k for k, _ in puts} == {frame_key("s1", "alice")}


def test_recorder_writes_what_the_session_carries(tmp_path):
    net = InMemoryNetwork()
    player, listener = InMemoryBus(net), InMemoryBus(net)
    profile = _profile()
    frames = _frames(profile, 5, np.random.default_rng(9))
    with RecordingWriter(tmp_path / "r.fcrec", "s", 0.0) as w:
        recorder = Recorder(listener, "s", w)
        player.serve(profile_key("s", "alice"), encode_profile(profile))
        token = player.declare_token(online_key("s", "alice"))
        for f in frames:
            player.put(frame_key("s", "alice"), encode_frame(f, profile.ranges))
        recorder.step(0.0)
        token.close()
        recorder.step(0.0)
        recorder.close()
    rec = read_recording(tmp_path / "r.fcrec")
    assert [r.kind for r in rec.records] == ["join", "profile"] + ["frame"] * 5 + ["leave"]
    assert rec.records[1].payload == encode_profile(profile)
    assert [r.payload for r in rec.records[2:7]] == [encode_frame(f, profile.ranges) for f in frames]
    assert recorder.counts == {"join": 1, "leave": 1, "profile": 1, "frame": 5}


def test_replay_stops_when_told():
    profile = _profile()
    records = tuple(Record("frame", float(t), "alice", encode_frame(f, profile.ranges))
                    for t, f in enumerate(_frames(profile, 3, np.random.default_rng(10))))
    from services.bridge.recording import Recording

    rec = Recording(path=None, session="s1", started=0.0, version=1, records=records, torn=False,
                    torn_bytes=0, size=0)
    stop = threading.Event()
    puts = []

    class Bus:
        def put(self, key, payload):
            puts.append(key)
            stop.set()

    counts = replay(rec, lambda p: Bus(), ReplayOptions(), stop=stop)
    assert counts["frame"] == 1 and len(puts) == 1


def test_record_info_describes_a_recording_in_words_and_json(tmp_path, capsys):
    import json

    from facecast.cli import main

    profile = _profile()
    frames = _frames(profile, 25, np.random.default_rng(11))
    path = _write(tmp_path / "r.fcrec", profile, frames)
    (tmp_path / "t.fcrec").write_bytes(path.read_bytes()[:-3])
    assert main(["record", "info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "session 's1', 1.1 s, 28 records" in text and "alice: 25 frames over 1.1 s" in text
    assert "1 join(s), 1 leave(s), 1 profile(s)" in text
    assert main(["record", "info", str(tmp_path / "t.fcrec"), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["torn"] and d["players"]["alice"]["leaves"] == 0 and d["players"]["alice"]["frames"] == 25
    assert main(["record", "info", str(tmp_path / "missing.fcrec")]) == 2
    assert "no recording at" in capsys.readouterr().err
