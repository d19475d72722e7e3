"""Where a renderer's time goes: a record of its loop (each step's phases, each wait, the
garbage collector's pauses) kept only when asked for, and the summary that says which of them a
late picture waited on.

A ``LoopTrace`` is handed to ``RendererService(trace=...)``; the service and ``run_renderer``
then note, on the service's clock, when each step began, how long it took in the frames, in
planning, in drawing (and, from a GridDrawer, its mesh, GL and read-back parts), and how long
each wait between steps lasted. ``gc.callbacks`` gives the collector's pauses, whichever thread
they stopped (a zenoh callback or the loop).
"""

from __future__ import annotations

import gc
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

STEP_PHASES = ("take", "plan", "draw")
DRAW_PHASES = ("meshes", "submit", "read")


@dataclass(frozen=True)
class StepRecord:
    """One step of the loop (service clock, s): began at ``start``, took its arrivals until
    ``taken``, planned until ``planned``, drew from ``planned`` until ``end`` (``end ==
    planned`` when nothing was drawn); ``messages``: frames taken; ``tiles``: players drawn;
    ``parts``: the drawer's own split of the drawing (DRAW_PHASES -> s), where it gives one."""

    start: float
    taken: float
    planned: float
    end: float
    messages: int
    tiles: int
    parts: tuple = ()


class LoopTrace:
    """The loop's record. ``clock``: the service's clock (time.time by default); ``gc_pauses``
    (start, seconds, generation) of every collection while ``watch_gc`` is on."""

    def __init__(self, clock=time.time) -> None:
        self.clock = clock
        self.steps: list[StepRecord] = []
        self.waits: list[tuple[float, float, float, bool]] = []  # (start, asked, got, woken by frames)
        self.gc_pauses: list[tuple[float, float, int]] = []
        self._gc_started: dict[int, float] = {}
        self._lock = threading.Lock()
        self._watching = False

    # --- the garbage collector -----------------------------------------------------------------

    def _on_gc(self, phase: str, info: dict) -> None:
        now = time.perf_counter()
        key = threading.get_ident()
        if phase == "start":
            self._gc_started[key] = now
            return
        began = self._gc_started.pop(key, None)
        if began is not None:
            wall = self.clock() - (now - began)
            with self._lock:
                self.gc_pauses.append((wall, now - began, int(info.get("generation", -1))))

    def watch_gc(self) -> None:
        if not self._watching:
            gc.callbacks.append(self._on_gc)
            self._watching = True

    def unwatch_gc(self) -> None:
        if self._watching:
            gc.callbacks.remove(self._on_gc)
            self._watching = False

    # --- the loop ------------------------------------------------------------------------------

    def step(self, record: StepRecord) -> None:
        self.steps.append(record)

    def wait(self, start: float, asked: float, got: float, woken: bool) -> None:
        self.waits.append((start, asked, got, woken))

    def summary(self, frames: Sequence[tuple[float, float, float, float]] = (),
                tail_ms: float | None = None) -> dict:
        """What the loop did and which part a late picture waited on.

        frames: (capture, arrived, started, drawn) receiver-clock times (s) of each frame drawn
        for the first time; tail_ms: which are late (the 99th percentile of their latency when
        None). Returns the steps' and the waits' figures, the collector's pauses, and, for all
        frames and for the late ones, the median split of each latency into transit (capture ->
        arrived), queued (arrived -> its pass began: the step under way, the wait, the planning)
        and drawing (its pass), with the share of late frames that arrived while a pass was
        drawing and how long that pass was."""
        steps = self.steps
        drew = [s for s in steps if s.tiles]
        out: dict = {"steps": len(steps), "passes": len(drew)}
        if drew:
            pass_ms = np.array([(s.end - s.planned) * 1e3 for s in drew])
            tiles = np.array([s.tiles for s in drew])
            out["pass_ms"] = _quantiles(pass_ms)
            out["tiles_per_pass"] = _quantiles(tiles.astype(float))
            # a line through (tiles, ms): the fixed cost of a pass and the cost of each tile
            if len(set(tiles.tolist())) > 1:
                slope, fixed = np.polyfit(tiles, pass_ms, 1)
                out["pass_fixed_ms"], out["pass_ms_per_tile"] = float(fixed), float(slope)
            parts = [s.parts for s in drew if s.parts]
            if parts:
                out["draw_parts_ms_total"] = {name: float(1e3 * sum(p[i] for p in parts))
                                              for i, name in enumerate(DRAW_PHASES)}
        if steps:
            out["phase_ms_total"] = {
                "take": float(1e3 * sum(s.taken - s.start for s in steps)),
                "plan": float(1e3 * sum(s.planned - s.taken for s in steps)),
                "draw": float(1e3 * sum(s.end - s.planned for s in steps))}
            step_ms = np.array([(s.end - s.start) * 1e3 for s in steps])
            out["step_ms"] = _quantiles(step_ms)
        if self.waits:
            w = np.array([(got - asked) * 1e3 for _, asked, got, woken in self.waits if not woken])
            out["waits"] = len(self.waits)
            out["oversleep_ms"] = _quantiles(w) if w.size else None
        with self._lock:
            pauses = list(self.gc_pauses)
        out["gc"] = {"collections": len(pauses),
                     "ms_total": float(1e3 * sum(p[1] for p in pauses)),
                     "ms_max": float(1e3 * max((p[1] for p in pauses), default=0.0)),
                     "by_generation": {str(g): sum(1 for p in pauses if p[2] == g) for g in (0, 1, 2)}}
        if len(frames):
            f = np.asarray(frames, dtype=np.float64)
            latency = (f[:, 3] - f[:, 0]) * 1e3
            cut = float(np.percentile(latency, 99)) if tail_ms is None else float(tail_ms)
            out["all_frames"] = self._split(f, drew)
            late = f[latency >= cut]
            out["late_frames"] = {"over_ms": cut, **self._split(late, drew)}
        return out

    def _split(self, f: np.ndarray, drew: list[StepRecord]) -> dict:
        if not len(f):
            return {"count": 0}
        transit, queued, drawing = ((f[:, 1] - f[:, 0]) * 1e3, (f[:, 2] - f[:, 1]) * 1e3,
                                    (f[:, 3] - f[:, 2]) * 1e3)
        out = {"count": int(len(f)), "transit_ms_p50": float(np.median(transit)),
               "queued_ms_p50": float(np.median(queued)), "drawing_ms_p50": float(np.median(drawing)),
               "transit_ms_max": float(transit.max()), "queued_ms_max": float(queued.max())}
        if drew:
            starts = np.array([s.planned for s in drew])
            ends = np.array([s.end for s in drew])
            # the pass under way when the frame arrived, if any
            i = np.searchsorted(starts, f[:, 1], side="right") - 1
            inside = (i >= 0) & (f[:, 1] < ends[np.maximum(i, 0)])
            out["arrived_during_a_pass"] = float(inside.mean())
            if inside.any():
                out["that_pass_ms_p50"] = float(np.median((ends - starts)[i[inside]] * 1e3))
        pauses = np.array([(p[0], p[0] + p[1]) for p in self.gc_pauses]).reshape(-1, 2)
        if len(pauses):
            # the collectors' time between each frame's capture and its drawing
            overlap = np.minimum(pauses[None, :, 1], f[:, 3:4]) - np.maximum(pauses[None, :, 0], f[:, 0:1])
            inside = np.clip(overlap, 0.0, None).sum(axis=1) * 1e3
            out["gc_ms_p50"], out["gc_ms_max"] = float(np.median(inside)), float(inside.max())
        return out


def _quantiles(a: np.ndarray) -> dict:
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "mean": float(a.mean())}
