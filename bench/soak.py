"""`facecast bench soak`: a long run of K players through one router into one renderer.

Samples the process that runs the renderer once a second (the router and the players are child
processes, sampled apart): resident memory and its parts, glibc's allocator (in use, free, large
blocks), Python's live memory, open file handles, threads, frames drawn and the staleness of what
was drawn. Reports each resource's trend after a start-up warm-up (:func:`trend`: growth,
slope per minute, and the slope over the second half alone), frames dropped between sending and
drawing, and staleness percentiles per minute, as JSON; ``--plot`` draws the series as a PNG. A
slope that is not ~0 is a leak to find.
"""

from __future__ import annotations

import os
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench import emit
from facecast.cliargs import parse_size
from facecast.errors import UsageError
from facecast.memory import allocator_stats, arena_count

from .stream import renderer_service, start_world, stop_world

WARMUP_S = 10.0


def resident_mb() -> float:
    """This process's resident set size in MiB (Linux /proc)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def open_files(pid: int | str = "self") -> int:
    """File handles a process holds (Linux /proc)."""
    return len(os.listdir(f"/proc/{pid}/fd"))


STATUS_FIELDS = ("VmRSS", "RssAnon", "RssFile", "RssShmem", "Threads")


def process_status(pid: int | str = "self") -> dict[str, float]:
    """From /proc/PID/status: VmRSS, RssAnon, RssFile, RssShmem (MiB) and Threads; NaN for each
    when the process is gone (Linux /proc)."""
    out = dict.fromkeys(STATUS_FIELDS, float("nan"))
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                key, _, rest = line.partition(":")
                if key in out:
                    value = float(rest.split()[0])
                    out[key] = value if key == "Threads" else value / 1024.0  # kB -> MiB
    except (FileNotFoundError, ProcessLookupError):
        pass
    return out


def memory_slope(times_s: np.ndarray, values: np.ndarray) -> float:
    """Least-squares slope of ``values`` over ``times_s`` (seconds), per minute; 0 for < 2 samples."""
    times_s, values = np.asarray(times_s, dtype=np.float64), np.asarray(values, dtype=np.float64)
    if len(times_s) < 2 or np.ptp(times_s) == 0:
        return 0.0
    return float(np.polyfit(times_s, values, 1)[0] * 60.0)


def steady_slope(times_s, values, warmup_s: float = WARMUP_S) -> float:
    """:func:`memory_slope` over the samples after ``warmup_s`` (or the second half of a run shorter
    than twice the warm-up): start-up allocations are not a leak."""
    t = np.asarray(times_s, dtype=np.float64)
    if t.size == 0:
        return 0.0
    keep = t >= min(warmup_s, t.max() / 2)
    return memory_slope(t[keep], np.asarray(values, dtype=np.float64)[keep])


def trend(times_s, values, warmup_s: float = WARMUP_S) -> dict:
    """How a sampled resource moved: its value after the warm-up (``start``) and at the end, the
    change between them (``growth``), the least-squares slope per minute after the warm-up
    (``slope_per_min``) and over the run's second half alone (``second_half_slope_per_min``,
    ``second_half_growth``).

    The warm-up (the first ``warmup_s``) is left out of every figure: players joining, profiles
    fetched, shaders compiled, first allocation of every buffer. Growth that levels off later
    (allocator pools and caches filling) still counts in ``slope_per_min``; a leak keeps its rate to
    the end, so it shows in the second half's slope as well, which is the leak-rate estimate."""
    t = np.asarray(times_s, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if t.size == 0:
        return {"start": None, "end": None, "growth": None, "slope_per_min": 0.0,
                "second_half_slope_per_min": 0.0, "second_half_growth": None}
    after = t >= min(warmup_s, t.max() / 2)
    half = t >= (t[after][0] + t.max()) / 2
    return {"start": float(v[after][0]), "end": float(v[-1]), "growth": float(v[-1] - v[after][0]),
            "slope_per_min": memory_slope(t[after], v[after]),
            "second_half_slope_per_min": memory_slope(t[half], v[half]),
            "second_half_growth": float(v[-1] - v[half][0])}


def floor_trend(times_s, values, warmup_s: float = WARMUP_S, window_s: float = 60.0) -> dict:
    """:func:`trend` of the lowest value in each ``window_s`` window after the warm-up (its time:
    the window's middle). A series that a periodic trim saws up and down has its floor where the
    trim leaves it; the floor's slope is what stays resident from one trim to the next, not noise
    from where in the saw the run happened to end. Windows with no finite sample are left out, and
    so is a last window shorter than ``window_s`` (unless it is the only one)."""
    t = np.asarray(times_s, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    keep = np.isfinite(v)
    if t.size:
        keep &= t >= min(warmup_s, t.max() / 2)
    t, v = t[keep], v[keep]
    if t.size == 0:
        return {**trend([], []), "second_half_slope_stderr_per_min": None, "windows": 0}
    bins = ((t - t[0]) // window_s).astype(np.int64)
    full = [b for b in np.unique(bins) if (b + 1) * window_s <= t[-1] - t[0] + 1.0]  # a last part-window
    lows = [(t[0] + (b + 0.5) * window_s, float(v[bins == b].min())) for b in full or np.unique(bins)]
    tt, vv = np.array(lows).T
    out = trend(tt, vv, warmup_s=0.0)
    half = tt >= (tt[0] + tt[-1]) / 2
    out["second_half_slope_stderr_per_min"] = slope_stderr(tt[half], vv[half])
    out["windows"] = int(tt.size)
    return out


def slope_stderr(times_s, values) -> float | None:
    """The standard error of :func:`memory_slope`'s least-squares slope (per minute), from the fit's
    residuals; None for fewer than 3 samples. Meaningful for samples whose noise is independent (one
    per trim window), not for 1 s samples of a sawtooth."""
    t, v = np.asarray(times_s, dtype=np.float64), np.asarray(values, dtype=np.float64)
    if t.size < 3 or np.ptp(t) == 0:
        return None
    slope, intercept = np.polyfit(t, v, 1)
    residual = v - (slope * t + intercept)
    return float(np.sqrt(residual @ residual / (t.size - 2) / np.sum((t - t.mean()) ** 2)) * 60.0)


class Samples:
    """Once-a-second samples (times in seconds from the start), in arrays allocated up front for
    ``capacity`` samples (later ones are not kept): sampling allocates nothing that it keeps.

    Of this process (the renderer's): resident size and its anonymous, file-backed and shared
    parts; glibc's allocator (:func:`facecast.memory.allocator_stats`: heap, in use, free, large
    blocks; and how many arenas it made); Python's live memory (tracemalloc's traced size when it
    is tracing, else NaN; the allocated-block count always); file handles, threads, frames drawn.
    Of ``others`` (name -> pid; "router" and "players"): their resident size, NaN without them."""

    FIELDS = ("t", "rss_mb", "anon_mb", "file_mb", "shmem_mb", "heap_mb", "heap_in_use_mb",
              "heap_free_mb", "mmapped_mb", "arenas", "traced_mb", "py_blocks", "router_rss_mb",
              "players_rss_mb", "files", "threads", "drawn")

    def __init__(self, capacity: int, others: dict[str, int] | None = None) -> None:
        self._data = np.full((len(self.FIELDS), max(int(capacity), 1)), np.nan, dtype=np.float64)
        self.others = dict(others or {})
        self.n = 0

    def take(self, t: float, drawn: int) -> None:
        if self.n >= self._data.shape[1]:
            return
        me = process_status()
        heap = allocator_stats()
        mib = 2.0**-20
        h = ((heap.heap * mib, heap.in_use * mib, heap.free * mib, heap.mmapped * mib)
             if heap is not None else (np.nan,) * 4)
        traced = tracemalloc.get_traced_memory()[0] * mib if tracemalloc.is_tracing() else np.nan
        others = [process_status(self.others[k])["VmRSS"] if k in self.others else np.nan
                  for k in ("router", "players")]
        arenas = arena_count()
        self._data[:, self.n] = (t, me["VmRSS"], me["RssAnon"], me["RssFile"], me["RssShmem"], *h,
                                 np.nan if arenas is None else arenas, traced, sys.getallocatedblocks(),
                                 *others, open_files(), me["Threads"], drawn)
        self.n += 1

    def field(self, name: str) -> np.ndarray:
        return self._data[self.FIELDS.index(name), :self.n]

    def __getattr__(self, name: str) -> np.ndarray:
        if name in Samples.FIELDS:
            return self.field(name)
        raise AttributeError(name)

    def series(self, every: int = 10) -> dict[str, list]:
        """Every ``every``-th sample of each field (NaN as None), for the JSON report."""
        rows = self._data[:, :self.n:max(int(every), 1)]
        return {name: [None if not np.isfinite(x) else round(float(x), 3) for x in row]
                for name, row in zip(self.FIELDS, rows, strict=True)}


STALENESS_BIN_MS = 1.0  # staleness histograms: 1 ms bins up to 10 s, the last bin holds the rest
STALENESS_BINS = 10_000


class StalenessHistogram:
    """Staleness of drawn images in fixed 1 ms bins: one histogram for the whole run and one for the
    minute in progress, which is summarised (draws, p50, p99, max) when the next minute starts. Its
    memory does not grow with the run: a soak must not grow its own memory while it measures."""

    def __init__(self) -> None:
        self.counts = np.zeros(STALENESS_BINS, dtype=np.int64)
        self._minute: int | None = None
        self._current = np.zeros(STALENESS_BINS, dtype=np.int64)
        self._rows: list[dict] = []

    def add(self, t_s: float, staleness_s: float) -> None:
        minute = int(t_s // 60)
        if minute != self._minute:
            self._close_minute()
            self._minute = minute
        i = min(max(int(staleness_s * 1000.0 / STALENESS_BIN_MS), 0), STALENESS_BINS - 1)
        self._current[i] += 1
        self.counts[i] += 1

    def _close_minute(self) -> None:
        if self._minute is not None and self._current.any():
            self._rows.append({"minute": self._minute, **self.summary(self._current)})
        self._current[:] = 0

    @staticmethod
    def summary(counts: np.ndarray) -> dict:
        """draws and p50/p99/max staleness (ms, upper bin edges) of a histogram."""
        n = int(counts.sum())
        if n == 0:
            return {"drawn": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
        cum = np.cumsum(counts)
        edge = lambda i: float((i + 1) * STALENESS_BIN_MS)  # noqa: E731
        return {"drawn": n, "p50_ms": edge(int(np.searchsorted(cum, 0.5 * n))),
                "p99_ms": edge(int(np.searchsorted(cum, 0.99 * n))),
                "max_ms": edge(int(np.flatnonzero(counts)[-1]))}

    def total(self) -> dict:
        return self.summary(self.counts)

    def by_minute(self) -> list[dict]:
        """One row per minute with draws in it, the minute in progress included."""
        rows = list(self._rows)
        if self._minute is not None and self._current.any():
            rows.append({"minute": self._minute, **self.summary(self._current)})
        return rows


MEMORY_SERIES = ("rss_mb", "anon_mb", "file_mb", "shmem_mb", "heap_mb", "heap_in_use_mb", "heap_free_mb",
                 "mmapped_mb", "arenas", "traced_mb", "py_blocks", "router_rss_mb", "players_rss_mb")


def _finite(t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keep = np.isfinite(v)
    return t[keep], v[keep]


def traced_growth(first, last, top: int = 10) -> list[dict]:
    """The ``top`` source lines whose traced Python memory grew most from snapshot ``first`` to
    ``last`` (tracemalloc snapshots): file:line, growth and size in KiB, blocks."""
    rows = []
    for d in last.compare_to(first, "lineno")[:top]:
        frame = d.traceback[0]
        rows.append({"where": f"{frame.filename}:{frame.lineno}", "growth_kib": round(d.size_diff / 1024, 1),
                     "size_kib": round(d.size / 1024, 1), "blocks": d.count, "blocks_growth": d.count_diff})
    return rows


def run_soak(minutes: float, players: int, rate: float, size: tuple[int, int], seed: int,
             warmup_s: float = WARMUP_S, quiet: bool = False, trace: bool = False) -> tuple[dict, Samples]:
    """K players (a child process) through a router (another child process) into a renderer in this
    process for ``minutes``; -> the figures and the samples. ``trace``: tracemalloc traces this
    process's Python allocations (slower), and the lines that grew most after the warm-up are
    reported."""
    seconds = minutes * 60.0
    world = start_world(players, rate, seconds, seed, router_processes=True)
    samples = Samples(int(seconds) + 16, {"router": world.router.child.proc.pid, "players": world.child.pid})
    stale = StalenessHistogram()
    drawn = 0
    first = last = None
    if trace:
        tracemalloc.start(1)
    try:
        with renderer_service(world, size) as service:
            world.go.set()
            start = time.monotonic()
            next_sample = start
            bar = tqdm(total=int(seconds), desc="soak", unit="s", disable=quiet, leave=False)
            while time.monotonic() - start < seconds + 0.5:
                for d in service.step():
                    drawn += 1
                    stale.add(time.monotonic() - start, d.drawn_at - d.capture_time)
                now = time.monotonic()
                if now >= next_sample:
                    samples.take(now - start, drawn)
                    next_sample += 1.0
                    bar.n = min(int(now - start), int(seconds))
                    bar.refresh()
                    if trace and first is None and now - start >= min(warmup_s, seconds / 2):
                        first = tracemalloc.take_snapshot()
                time.sleep(0.002)
            bar.close()
            if trace:
                last = tracemalloc.take_snapshot()
            stats = service.stats()
    finally:
        if trace:
            tracemalloc.stop()
        stop_world(world)
    sent = int(world.sent.value)
    received = int(stats["counts"]["frames"])
    total = stale.total()
    result = {"minutes": minutes, "players": players, "rate_hz": rate, "size": list(size),
              "warmup_s": warmup_s, "router": "own process", "tracemalloc": trace,
              "memory_released": service.releaser.runs}
    for name, values, unit in (("rss", samples.rss_mb, "_mb"), ("files", samples.files, ""),
                               ("threads", samples.threads, "")):
        tr = trend(samples.t, values, warmup_s)
        result.update({f"{name}{unit}_start": tr["start"], f"{name}{unit}_end": tr["end"],
                       f"{name}_growth{unit}": tr["growth"],
                       f"{name}_slope{unit}_per_min": tr["slope_per_min"],
                       f"{name}_second_half_slope{unit}_per_min": tr["second_half_slope_per_min"],
                       f"{name}_second_half_growth{unit}": tr["second_half_growth"]})
    result["rss_floor"] = floor_trend(samples.t, samples.rss_mb, warmup_s)
    result["memory"] = {name: trend(*_finite(samples.t, samples.field(name)), warmup_s)
                        for name in MEMORY_SERIES}
    result["memory_floor"] = {name: floor_trend(samples.t, samples.field(name), warmup_s)
                              for name in ("rss_mb", "anon_mb", "router_rss_mb")}
    if first is not None and last is not None:
        result["traced_growth_top"] = traced_growth(first, last)
    result.update({
        "frames_sent": sent, "frames_received": received,
        # what the renderer's inbox overwrote (it fell behind) is part of sent - received, not extra
        "frames_dropped": max(sent - received, 0), "frames_dropped_by_inbox": int(stats["inbox"]["dropped"]),
        "delivered_fraction": received / sent if sent else None,
        "drawn": drawn,
        "staleness_p50_ms": total["p50_ms"], "staleness_p99_ms": total["p99_ms"],
        "staleness_max_ms": total["max_ms"],
        "staleness_by_minute": stale.by_minute(),
        "playout": stats["playout"], "rejected": stats["rejected"],
        "series_every_10s": samples.series(10),
    })
    return result, samples


def plot_soak(samples: Samples, path: Path, warmup_s: float = WARMUP_S) -> Path:
    """Memory as its change since the end of the warm-up (MiB; the JSON has the levels; the warm-up is
    not drawn), so that a slope of a tenth of a MiB a minute shows; handles, threads and draws per
    second as they are."""
    from .plots import plot_series

    t = np.asarray(samples.t)
    minutes = t / 60.0
    base = int(np.searchsorted(t, min(warmup_s, t.max() / 2))) if t.size else 0

    def change(values: np.ndarray) -> np.ndarray:  # the warm-up left out, as the figures leave it out
        finite = np.flatnonzero(np.isfinite(values[base:]))
        out = values - values[base + finite[0]] if finite.size else values.copy()
        out[:base] = np.nan
        return out

    drawn_rate = np.diff(np.asarray(samples.drawn, dtype=np.float64), prepend=0.0)
    memory = {"renderer process": samples.rss_mb, "router process": samples.router_rss_mb,
              "players process": samples.players_rss_mb}
    heap = {"malloc heap": samples.heap_mb, "malloc in use": samples.heap_in_use_mb,
            "malloc free": samples.heap_free_mb, "malloc large blocks": samples.mmapped_mb}
    if np.isfinite(samples.traced_mb).any():
        heap["Python traced"] = samples.traced_mb
    return plot_series({"resident, change (MiB)": (minutes, {k: change(v) for k, v in memory.items()}),
                        "renderer's malloc, change (MiB)": (minutes, {k: change(v) for k, v in heap.items()}),
                        "handles, threads": (minutes, {"open files": samples.files,
                                                       "threads": samples.threads}),
                        "draws per second": (minutes, {"drawn": drawn_rate})}, path)


def soak(parser):
    parser.add_argument("--minutes", type=float, default=1.0, help="length of the run")
    parser.add_argument("--players", type=int, default=4, help="players streaming")
    parser.add_argument("--rate", type=float, default=25.0, help="frames per second per player")
    parser.add_argument("--size", default="320x240", help="avatar image size WxH")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="write the figures here too")
    parser.add_argument("--plot", type=Path, default=None,
                        help="PNG of memory, file handles, threads and draws over time")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--tracemalloc", action="store_true",
                        help="trace the renderer's Python allocations (slower) and report the lines "
                             "that grew most")

    def run(args) -> int:
        size = parse_size(args.size, example="320x240")
        if args.minutes <= 0 or not 1 <= args.players <= 64 or args.rate <= 0:
            raise UsageError("--minutes and --rate must be positive, --players 1..64")
        result, samples = run_soak(args.minutes, args.players, args.rate, size, args.seed,
                                   quiet=args.quiet, trace=args.tracemalloc)
        if args.plot is not None:
            result["plot"] = str(plot_soak(samples, args.plot))
        emit(result, args.json)
        return 0

    return run
