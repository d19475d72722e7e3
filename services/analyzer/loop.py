"""The analyzer's loop: capture -> track (person-specific MOAAM) -> Frame -> publish.

The loop owns no I/O of its own: the source, the tracking step and the send function are passed
in, so unit tests drive it with in-memory parts and the service wires zenoh and cameras.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from facecast.capture.sources import Capture
from facecast.memory import MemoryReleaser
from services.connect import Interrupted

log = logging.getLogger("facecast.analyzer")


@dataclass(frozen=True)
class LoopStats:
    """What one run of the loop did. fit_ms: per-frame fit times in milliseconds (wall clock);
    fit_cpu_ms: the CPU time of the process during each fit (what the fit costs whatever else the
    machine runs); camera_wait_ms: from each capture's time to the start of its fit (how old the
    frame the loop took was); send_ms: the encoding and publishing of each frame; reinitialised:
    frames whose result was fitted again from scratch after the track was lost (the result's
    ``reinitialised``)."""

    frames: int
    seconds: float
    fit_ms: tuple[float, ...]
    modes: dict[str, int] = field(default_factory=dict)
    reinitialised: int = 0
    fit_cpu_ms: tuple[float, ...] = ()
    camera_wait_ms: tuple[float, ...] = ()
    send_ms: tuple[float, ...] = ()

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    @property
    def fit_ms_median(self) -> float:
        return float(np.median(self.fit_ms)) if self.fit_ms else 0.0


def run_loop(source: Iterable[Capture], step: Callable[[Capture, Any], Any],
             send: Callable[[int, Capture, Any], None], stop: threading.Event | None = None,
             max_frames: int | None = None, log_every_s: float = 2.0,
             on_frame: Callable[[int, Capture, Any], None] | None = None) -> LoopStats:
    """Run until the source ends, ``stop`` is set or ``max_frames`` were sent.

    step(capture, previous_result) -> result (a FitResult: has ``mode``); send(seq, capture, result)
    publishes it. The previous result seeds the next step (tracking); None means no prior.
    """
    start = time.monotonic()
    last_log = start
    fit_ms: list[float] = []
    fit_cpu_ms: list[float] = []
    camera_wait_ms: list[float] = []
    send_ms: list[float] = []
    modes: Counter[str] = Counter()
    reinitialised = 0
    prior = None
    seq = 0
    releaser = MemoryReleaser()  # an analyzer runs for days: freed memory goes back once a minute
    for capture in source:
        if stop is not None and stop.is_set():
            break
        taken = getattr(capture, "capture_time", None)
        if taken is not None:
            camera_wait_ms.append((time.time() - taken) * 1000.0)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            result = step(capture, prior)
        except Interrupted:  # a stop signal abandoned this step
            break
        fit_ms.append((time.perf_counter() - t0) * 1000.0)
        fit_cpu_ms.append((time.process_time() - c0) * 1000.0)
        mode = str(getattr(result, "mode", "moaam"))
        modes[mode] += 1
        reinitialised += int(bool(getattr(result, "reinitialised", False)))
        prior = None if mode == "lost" else result
        t1 = time.perf_counter()
        send(seq, capture, result)
        send_ms.append((time.perf_counter() - t1) * 1000.0)
        if on_frame is not None:
            on_frame(seq, capture, result)
        seq += 1
        releaser.maybe()
        now = time.monotonic()
        if now - last_log >= log_every_s:
            recent = fit_ms[-50:]
            log.info("%d frames, %.1f fps, fit %.1f ms median, modes %s", seq,
                     seq / (now - start), float(np.median(recent)), dict(modes))
            last_log = now
        if max_frames is not None and seq >= max_frames:
            break
    return LoopStats(frames=seq, seconds=time.monotonic() - start, fit_ms=tuple(fit_ms),
                     modes=dict(modes), reinitialised=reinitialised, fit_cpu_ms=tuple(fit_cpu_ms),
                     camera_wait_ms=tuple(camera_wait_ms), send_ms=tuple(send_ms))
