"""Opening a service's zenoh session so that the service can still be stopped: short connection
attempts in a loop that says what it waits for, instead of one ``zenoh.open`` that waits forever in
native code, where neither SIGTERM nor Ctrl-C reach the Python signal handlers."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence

import zenoh

from facecast.errors import NetworkError

from .zenoh_bus import open_session

ATTEMPT_S = 0.5  # one connection attempt: a stop request waits at most this long
REMIND_S = 10.0  # how often the wait is reported again


def open_session_waiting(make_config: Callable[[float], zenoh.Config], stop: threading.Event, who: str,
                         endpoints: Sequence[str], *, attempt_s: float = ATTEMPT_S,
                         remind_s: float = REMIND_S, say: Callable[[str], None] | None = None,
                         clock: Callable[[], float] = time.monotonic) -> zenoh.Session | None:
    """A zenoh session to a router at ``endpoints``, retried until one answers, or None once ``stop``
    is set. ``make_config(timeout_s)``: the session's configuration with that connect timeout.

    The wait is reported through ``say`` (default: print) when it starts, every ``remind_s`` seconds,
    and when the router answers. Errors other than an unreachable router (a refused password, a bad
    configuration) are raised at once.
    """
    say = say or (lambda text: print(text, flush=True))
    where = " ".join(endpoints)
    started = last = None
    while not stop.is_set():
        try:
            session = open_session(make_config(attempt_s))
        except NetworkError as exc:
            if "cannot reach" not in str(exc):
                raise
            now = clock()
            if started is None:
                started = last = now
                say(f"{who}: waiting for the zenoh router at {where}; retrying every {attempt_s:g} s "
                    "(Ctrl-C or SIGTERM stops)")
            elif now - last >= remind_s:
                last = now
                say(f"{who}: still waiting for the zenoh router at {where} ({now - started:.0f} s)")
            stop.wait(0.05)  # open_session already waited attempt_s
            continue
        if started is not None:
            say(f"{who}: connected to the zenoh router at {where}")
        if stop.is_set():
            session.close()
            return None
        return session
    return None
