"""Helpers of the end-to-end tests: free loopback ports, facecast processes, waiting."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time

import pytest


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout=10.0, step=0.02):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    return predicate()


def facecast_process(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "facecast.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def start_router(endpoint: str) -> subprocess.Popen:
    proc = facecast_process("router", "--listen", endpoint)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(30)
    if not lines or "listening on" not in lines[0]:
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"router did not start: {lines} {err}")
    return proc


def stop_process(proc: subprocess.Popen, timeout: float = 20.0) -> tuple[str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()
