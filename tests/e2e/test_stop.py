"""Every long-running service says what it waits for and stops cleanly on SIGTERM and SIGINT, whatever it
is blocked in: no router yet, mid-stream, and after its router died.

The bound is docker's grace period (10 s between SIGTERM and SIGKILL), far above the ~1 s these stops
take, so a busy machine cannot fail the test by chance; a service that ignores the signal fails it.
"""

from __future__ import annotations

import signal

import pytest

from facecast.net import free_port
from facecast.testing.processes import Child, facecast_child, start_router

pytestmark = pytest.mark.e2e

GRACE_S = 10.0  # docker compose stop: SIGTERM, then SIGKILL after 10 s
WAITING = "waiting for the zenoh router"


def _analyzer(endpoint: str, enrolment) -> Child:
    return facecast_child("analyzer", "--connect", endpoint, "--session", "stop", "--player", "gamer1",
                          "--profiles", str(enrolment.profiles_dir), "--synthetic", "--fps", "10",
                          "--localiser", "none")


def _renderer(endpoint: str, enrolment) -> Child:
    return facecast_child("renderer", "--connect", endpoint, "--session", "stop", "--avatars-dir",
                          str(enrolment.avatars_dir), "--size", "160x120")


def _bridge(endpoint: str, enrolment) -> Child:
    return facecast_child("bridge", "vmc", "--connect", endpoint, "--session", "stop",
                          "--to", f"127.0.0.1:{free_port()}")


def _recorder(endpoint: str, enrolment) -> Child:
    return facecast_child("record", "--connect", endpoint, "--session", "stop",
                          "--out", str(enrolment.profiles_dir.parent / f"stop-{free_port()}.rec"))


# service -> (how to start it, the line it prints once connected, and on which stream)
SERVICES = {"analyzer": (_analyzer, "analyzer: player", "stdout"),
            "renderer": (_renderer, "renderer watching session", "stdout"),
            "bridge": (_bridge, "bridging session", "stderr"),
            "record": (_recorder, "recording session", "stdout")}


def _stops(child: Child, signum: int) -> int:
    child.proc.send_signal(signum)
    try:
        return child.wait(GRACE_S)
    except Exception:
        child.kill()
        raise AssertionError(f"still running {GRACE_S:g} s after signal {signum}\n{child.tail()}") from None


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize("service", sorted(SERVICES))
def test_waits_for_a_router_that_is_not_there_and_stops_on_a_signal(service, signum, small_enrolment):
    make, _, _ = SERVICES[service]
    child = make(f"tcp/127.0.0.1:{free_port()}", small_enrolment)
    try:
        stream = "stdout" if service in ("analyzer", "renderer") else "stderr"
        child.wait_for_line(WAITING, timeout=120, stream=stream)
        assert _stops(child, signum) == 0, child.tail()
    finally:
        child.kill()


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_stops_mid_stream_and_after_its_router_died(service, small_enrolment):
    make, ready, stream = SERVICES[service]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(endpoint)
    child = make(endpoint, small_enrolment)
    try:
        child.wait_for_line(ready, timeout=120, stream=stream)
        assert _stops(child, signal.SIGTERM) == 0, child.tail()
        child = make(endpoint, small_enrolment)
        child.wait_for_line(ready, timeout=120, stream=stream)
        router.kill()
        assert _stops(child, signal.SIGTERM) == 0, child.tail()
    finally:
        child.kill()
        router.kill()


def test_a_router_stops_on_a_signal():
    for signum in (signal.SIGTERM, signal.SIGINT):
        router = start_router(f"tcp/127.0.0.1:{free_port()}")
        try:
            assert _stops(router, signum) == 0 and "stopped" in router.stdout, router.tail()
        finally:
            router.kill()
