"""The analyzer's loop: capture -> track (person-specific MOAAM) -> Frame -> publish.

The loop owns no I/O of its own: the source, the tracking step and the send function are passed
in, so unit tests drive it with in-memory parts and the service wires zenoh and cameras.

A fit from scratch (the first frame, or a re-initialisation after the track was lost) takes many
times a tracked fit; by the time it ends, the camera has taken newer frames. With
``restart_max_age`` set, such a result is not published when its frame is older than that: it seeds
the tracked fit of the newest frame, which is published instead (its capture stamp is the time that
frame was taken). The frames held back are counted (``LoopStats.withheld``), never hidden.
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
    ``reinitialised``, published or not); withheld_age_ms: for each result fitted from scratch that
    was not published because its frame was too old when the fit ended (see :func:`run_loop`),
    that age. Withheld fits are counted in ``fit_ms`` and the other per-fit figures, not in
    ``frames`` and ``modes`` (the frames published); skipped: captures read and not fitted (the
    one after a withheld fit when it was already old, see :func:`run_loop`)."""

    frames: int
    seconds: float
    fit_ms: tuple[float, ...]
    modes: dict[str, int] = field(default_factory=dict)
    reinitialised: int = 0
    fit_cpu_ms: tuple[float, ...] = ()
    camera_wait_ms: tuple[float, ...] = ()
    send_ms: tuple[float, ...] = ()
    withheld_age_ms: tuple[float, ...] = ()
    skipped: int = 0

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    @property
    def withheld(self) -> int:
        return len(self.withheld_age_ms)

    @property
    def fit_ms_median(self) -> float:
        return float(np.median(self.fit_ms)) if self.fit_ms else 0.0


def from_scratch(prior, result) -> bool:
    """Whether ``result`` was fitted from scratch: no prior (the first frame, or after a lost
    track) or a tracked fit that fell back to a generic one (``reinitialised``)."""
    return prior is None or bool(getattr(result, "reinitialised", False))


def withhold(prior, result, age: float | None, max_age: float | None, withheld_in_a_row: int,
             max_in_a_row: int) -> bool:
    """Whether the loop keeps ``result`` back instead of publishing it: a fit from scratch
    (:func:`from_scratch`) whose frame was ``age`` seconds old when the fit ended, more than
    ``max_age`` (None: never withhold), unless ``max_in_a_row`` results were already withheld one
    after another (a machine too slow to catch up still publishes). Pure logic: times passed in."""
    if max_age is None or age is None or withheld_in_a_row >= max_in_a_row:
        return False
    return age > max_age and from_scratch(prior, result)


def run_loop(source: Iterable[Capture], step: Callable[[Capture, Any], Any],
             send: Callable[[int, Capture, Any], None], stop: threading.Event | None = None,
             max_frames: int | None = None, log_every_s: float = 2.0,
             on_frame: Callable[[int, Capture, Any], None] | None = None,
             restart_max_age: float | None = None, max_withheld: int = 2,
             fresh_within: float = 0.01,
             clock: Callable[[], float] = time.time,
             next_prior: Callable[[Any], Any] | None = None) -> LoopStats:
    """Run until the source ends, ``stop`` is set or ``max_frames`` were sent.

    step(capture, previous_result) -> result (a FitResult: has ``mode``); send(seq, capture, result)
    publishes it. The previous result seeds the next step (tracking); None means no prior.
    restart_max_age: a result fitted from scratch whose frame is older than this (s) when the fit
    ends is withheld: not sent, it seeds the next step, which fits the newest frame the source has
    (None: every result is sent); max_withheld: at most this many in a row; fresh_within: the
    capture after a withheld result is skipped when it was taken more than this (s) before the
    loop got it, once, so that the fit seeded by the withheld result starts on a frame just taken
    (the next one) rather than on one up to a frame interval old; a skipped capture is counted
    (``LoopStats.skipped``). clock: the clock of the captures' stamps (``Capture.capture_time``).
    next_prior(result) -> what seeds the next step after a published result (the service's
    :meth:`~services.analyzer.service.AnalyzerService.next_prior`); None: the result, or None where its
    ``mode`` is "lost".
    """
    start = time.monotonic()
    last_log = start
    fit_ms: list[float] = []
    fit_cpu_ms: list[float] = []
    camera_wait_ms: list[float] = []
    send_ms: list[float] = []
    modes: Counter[str] = Counter()
    reinitialised = 0
    withheld_age_ms: list[float] = []
    in_a_row = 0
    skipped = 0
    fresh_wanted = False
    prior = None
    seq = 0
    releaser = MemoryReleaser()  # an analyzer runs for days: freed memory goes back once a minute
    for capture in source:
        if stop is not None and stop.is_set():
            break
        taken = getattr(capture, "capture_time", None)
        waited = None if taken is None else clock() - taken
        if fresh_wanted and waited is not None and waited > fresh_within:
            skipped += 1  # taken while the withheld fit ran: the next frame is fresher
            fresh_wanted = False
            continue
        fresh_wanted = False
        if waited is not None:
            camera_wait_ms.append(waited * 1000.0)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            result = step(capture, prior)
        except Interrupted:  # a stop signal abandoned this step
            break
        fit_ms.append((time.perf_counter() - t0) * 1000.0)
        fit_cpu_ms.append((time.process_time() - c0) * 1000.0)
        mode = str(getattr(result, "mode", "moaam"))
        reinitialised += int(bool(getattr(result, "reinitialised", False)))
        age = None if taken is None else clock() - taken
        if mode != "lost" and withhold(prior, result, age, restart_max_age, in_a_row, max_withheld):
            withheld_age_ms.append(age * 1000.0)
            in_a_row += 1
            log.info("a fit from scratch ended %.0f ms after its frame was taken: the newest frame "
                     "is tracked from it and published instead", age * 1000.0)
            prior = result
            fresh_wanted = True
            continue
        in_a_row = 0
        modes[mode] += 1
        if next_prior is not None:
            prior = next_prior(result)
        else:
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
                     camera_wait_ms=tuple(camera_wait_ms), send_ms=tuple(send_ms),
                     withheld_age_ms=tuple(withheld_age_ms), skipped=skipped)
