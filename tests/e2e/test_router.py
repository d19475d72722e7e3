"""Over a real zenoh router on loopback: frames in order, the profile by query, liveliness."""

import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from e2e_helpers import free_port, start_router, wait_for

from facecast.errors import NetworkError
from protocol import (
    Frame,
    Profile,
    Ranges,
    RejectCounter,
    decode_frame,
    decode_profile,
    encode_frame,
    encode_profile,
    frame_key,
    online_key,
    parse_key,
    pattern,
    profile_key,
)
from services.router import router_config, run_router
from services.transport import ZenohBus, zenoh_config

pytestmark = pytest.mark.e2e

SESSION = "e2e"
M = 24
RANGES = Ranges.build(-np.ones(6), np.ones(6), -3 * np.ones(M), 3 * np.ones(M))


def client(endpoint):
    return ZenohBus.open(zenoh_config(connect=[endpoint], mode="client"))


@pytest.fixture
def router_process():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_router(endpoint)
    try:
        yield endpoint
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
        assert "stopped" in out


def make_profile(rng):
    return Profile("alice", ("cat",), (rng.normal(size=(10, M)),), RANGES, {"gamer": "h1"})


def test_frames_profile_and_liveliness_through_router_process(router_process):
    rng = np.random.default_rng(0)
    profile = make_profile(rng)
    rejects = RejectCounter(what="frame")
    with client(router_process) as renderer:
        frames = renderer.subscribe(pattern(SESSION, "frame"))
        presence = renderer.watch(pattern(SESSION, "online"))
        events = []

        def seen(kind):
            events.extend((parse_key(m.key).player, m.kind) for m in presence.drain())
            return ("alice", kind) in events

        with client(router_process) as analyzer:
            analyzer.declare_token(online_key(SESSION, "alice"))
            analyzer.serve(profile_key(SESSION, "alice"), encode_profile(profile))
            assert wait_for(lambda: seen("put")), events

            fetched = renderer.get(profile_key(SESSION, "alice"), timeout=5.0)
            assert fetched is not None and decode_profile(fetched, "alice") == profile
            assert renderer.get(profile_key(SESSION, "nobody"), timeout=0.5) is None

            def send(seq):
                f = Frame(seq=seq, capture_time=time.time(), pose=rng.uniform(-1, 1, 6),
                          appearance=rng.uniform(-3, 3, M), fit_error=0.1)
                analyzer.put(frame_key(SESSION, "alice"), encode_frame(f, RANGES))
                return f

            # until the route is in place, the first frames may go nowhere
            warm = 0
            while not frames.inbox.wait(0.05) and warm < 200:
                send(warm)
                warm += 1
            frames.drain()
            analyzer.put(frame_key(SESSION, "alice"), b"\xc1garbage")
            sent = []
            for seq in range(1000, 1100):
                sent.append(send(seq))
                time.sleep(0.001)
            got = []
            wait_for(lambda: got.extend(frames.drain()) or len(got) >= 101, timeout=10)
            decoded = [rejects.guard(decode_frame, m.payload, RANGES, key=m.key) for m in got]
            frames_got = [f for f in decoded if f is not None]
            assert {parse_key(m.key).player for m in got} == {"alice"}
            assert [f.seq for f in frames_got] == [f.seq for f in sent]  # all of them, in order
            assert rejects.counts == {"malformed": 1}
            for a, b in zip(sent, frames_got, strict=True):
                assert a.capture_time == b.capture_time
                assert np.abs(a.appearance - b.appearance).max() <= RANGES.appearance.worst_case_error().max()
        # the analyzer's session closed: its token goes
        assert wait_for(lambda: seen("delete")), events


def test_second_router_on_a_busy_port_is_a_clear_error(router_process):
    proc = subprocess.run([sys.executable, "-m", "facecast.cli", "router", "--listen", router_process],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "busy" in proc.stderr and "Traceback" not in proc.stderr


def test_in_process_router_routes_and_stops():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    ready = threading.Event()
    errors = []

    def serve():
        try:
            run_router(router_config([endpoint]), stop, lambda eps: ready.set())
        except Exception as exc:  # reported by the assertions below
            errors.append(exc)
            ready.set()

    thread = threading.Thread(target=serve)
    thread.start()
    try:
        assert ready.wait(30) and not errors
        with pytest.raises(NetworkError, match="busy"):
            run_router(router_config([endpoint]), threading.Event())
        with client(endpoint) as sub, client(endpoint) as pub:
            inbox = sub.subscribe(pattern(SESSION, "frame", "bob"))
            n = 0
            while not inbox.wait(0.05) and n < 200:
                pub.put(frame_key(SESSION, "bob"), b"%d" % n)
                n += 1
            assert inbox.drain() and n < 200
    finally:
        stop.set()
        thread.join(30)
    assert not thread.is_alive() and not errors


def pump(bus, inbox, key, limit):
    """Put on ``key`` until ``inbox`` gets something; True if it did within ``limit`` seconds."""
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline:
        bus.put(key, b"x")
        if inbox.wait(0.05):
            inbox.drain()
            return True
    return False


def test_client_started_before_the_router_waits_for_it():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop, starting = threading.Event(), threading.Event()

    def late_router():
        starting.set()
        run_router(router_config([endpoint]), stop)

    late = threading.Timer(0.8, late_router)
    late.start()
    try:
        with ZenohBus.open(zenoh_config(connect=[endpoint], connect_timeout=20)) as sub:
            assert starting.is_set()  # open waited for the router
            with client(endpoint) as pub:
                inbox = sub.subscribe(pattern(SESSION, "frame"))
                assert pump(pub, inbox, frame_key(SESSION, "alice"), 10)
    finally:
        stop.set()
        late.join(30)
    with pytest.raises(NetworkError, match="cannot reach the zenoh router"):
        with client(endpoint):
            pass


def test_stream_and_presence_resume_after_router_restarts():
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def start():
        stop, ready = threading.Event(), threading.Event()
        thread = threading.Thread(target=run_router, args=(router_config([endpoint]), stop,
                                                           lambda eps: ready.set()))
        thread.start()
        assert ready.wait(30)
        return stop, thread

    stop, thread = start()
    try:
        with client(endpoint) as renderer, client(endpoint) as analyzer:
            inbox = renderer.subscribe(pattern(SESSION, "frame"))
            presence = renderer.watch(pattern(SESSION, "online"))
            analyzer.declare_token(online_key(SESSION, "alice"))
            key = frame_key(SESSION, "alice")
            assert pump(analyzer, inbox, key, 10)
            kinds = []

            def saw(kind):
                kinds.extend(m.kind for m in presence.drain())
                return kind in kinds

            for _ in range(3):
                stop.set()
                thread.join(30)
                kinds.clear()
                assert wait_for(lambda: saw("delete"))  # the router went: presence lost
                stop, thread = start()
                assert pump(analyzer, inbox, key, 15)  # the clients reconnected by themselves
                assert wait_for(lambda: saw("put"))
    finally:
        stop.set()
        thread.join(30)
