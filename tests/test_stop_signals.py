"""Stop signals abandon a long step: the analyzer's loop ends on SIGINT or SIGTERM while a fit is
still running, instead of when the fit ends (a first fit takes seconds on a loaded machine)."""

from __future__ import annotations

import itertools
import os
import signal
import threading
import time

import pytest

from services.analyzer.loop import run_loop
from services.connect import Interrupted, StopSignals

GIVE_UP_S = 30.0  # how long the endless step runs when the signal does not end it (the test fails)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_stop_signal_abandons_the_step_in_progress(signum):
    signals = StopSignals()
    started, finished = threading.Event(), []

    def endless_step(capture, prior):
        started.set()
        give_up = time.monotonic() + GIVE_UP_S
        while time.monotonic() < give_up:  # a fit that takes far longer than a stop may
            sum(range(100))
        finished.append(capture)

    def signal_once_started() -> None:
        if started.wait(30):
            os.kill(os.getpid(), signum)

    try:
        threading.Thread(target=signal_once_started, daemon=True).start()
        sent = []
        stats = run_loop(itertools.count(), signals.wrap(endless_step), lambda *a: sent.append(a),
                         stop=signals.stop)
    finally:
        signals.restore()
    assert started.is_set() and signals.stop.is_set()
    assert finished == [] and sent == [] and stats.frames == 0


def test_outside_a_step_a_signal_only_asks_to_stop():
    before = signal.getsignal(signal.SIGTERM)
    signals = StopSignals()
    try:
        os.kill(os.getpid(), signal.SIGTERM)  # handled here, between bytecodes: no exception
        assert signals.stop.is_set()
        with pytest.raises(Interrupted), signals.interruptible():  # a stop already asked for
            pytest.fail("the block must not start once a stop was asked for")
    finally:
        signals.restore()
    assert signal.getsignal(signal.SIGTERM) is before
