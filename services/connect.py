"""Services that can be stopped: opening a service's zenoh session in short connection attempts in a
loop that says what it waits for, instead of one ``zenoh.open`` that waits forever in native code,
where neither SIGTERM nor Ctrl-C reach the Python signal handlers; and stop signals that also
abandon a long piece of work (a fit that takes seconds) instead of waiting for it to end."""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence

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


class Interrupted(BaseException):
    """Raised inside :meth:`StopSignals.interruptible` by SIGINT or SIGTERM: the work in the block is
    abandoned. A BaseException, as KeyboardInterrupt is, so that no ``except Exception`` swallows it."""


class StopSignals:
    """SIGINT and SIGTERM set ``stop`` (installed on construction, in the main thread). While the main
    thread is inside :meth:`interruptible`, the signal also raises :class:`Interrupted` there, so that
    a step that takes seconds (a first fit on a loaded machine) does not hold the stop up; outside it,
    the loops see ``stop`` between steps."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, stop: threading.Event | None = None) -> None:
        self.stop = stop if stop is not None else threading.Event()
        self._inside = False
        self.previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}

    def _handle(self, signum: int, frame) -> None:
        self.stop.set()
        if self._inside:
            self._inside = False
            raise Interrupted(signal.Signals(signum).name)

    @contextlib.contextmanager
    def interruptible(self) -> Iterator[None]:
        """A block that a stop signal abandons by raising :class:`Interrupted` (raised at once when a
        stop was already asked for)."""
        if self.stop.is_set():
            raise Interrupted("stop requested")
        self._inside = True
        try:
            yield
        finally:
            self._inside = False

    def wrap(self, work: Callable) -> Callable:
        """``work`` called inside :meth:`interruptible`."""
        def call(*args, **kwargs):
            with self.interruptible():
                return work(*args, **kwargs)
        return call

    def restore(self) -> None:
        """Put back the handlers that were there before."""
        for s, handler in self.previous.items():
            signal.signal(s, handler)
