"""Handing freed memory back to the system, for processes that run for days.

glibc's allocator keeps what a process frees in its arenas for reuse and returns it to the system
only from the top of the main heap. A service whose threads allocate and free many small buffers
every frame (zenoh's network threads, the subscriber's ring, the renderer's arrays) sees its resident
size creep up in steps while the memory it actually uses stays flat: the free space inside the
arenas grows. ``malloc_trim(0)`` gives that free space back (it also releases whole free pages in
the middle of each arena). Elsewhere than glibc this is a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import time
from collections.abc import Callable
from dataclasses import dataclass

TRIM_INTERVAL_S = 60.0


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):  # not glibc
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                                                      "usmblks", "fsmblks", "uordblks", "fordblks",
                                                      "keepcost")]


@functools.cache
def _mallinfo2() -> Callable[[], _Mallinfo2] | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        info = libc.mallinfo2  # glibc 2.33 and later
    except (OSError, AttributeError):
        return None
    info.argtypes = []
    info.restype = _Mallinfo2
    return info


@dataclass(frozen=True)
class AllocatorStats:
    """What glibc's allocator holds, over all its arenas, in bytes (``mallinfo2``).

    heap: taken from the system for small blocks (the arenas' sbrk/mmap'ed heaps); in_use: of that,
    handed out to the program; free: of that, free inside the arenas (resident until trimmed, at most;
    ``in_use + free == heap``); mmapped: large blocks, each its own mapping (returned when freed);
    releasable: the free space at the top of the main heap, which a trim surely returns. Memory
    that does not come from malloc (Python's own object arenas, thread stacks, libraries' mappings)
    is not in these figures."""

    heap: int
    in_use: int
    free: int
    mmapped: int
    releasable: int


def allocator_stats() -> AllocatorStats | None:
    """This process's :class:`AllocatorStats`; None where the allocator is not glibc 2.33+."""
    info = _mallinfo2()
    if info is None:
        return None
    m = info()
    return AllocatorStats(heap=int(m.arena), in_use=int(m.uordblks), free=int(m.fordblks),
                          mmapped=int(m.hblkhd), releasable=int(m.keepcost))


@functools.cache
def _libc() -> ctypes.CDLL | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.malloc_info, libc.open_memstream  # noqa: B018  (glibc's)
    except (OSError, AttributeError):
        return None
    libc.open_memstream.argtypes = [ctypes.POINTER(ctypes.c_char_p), ctypes.POINTER(ctypes.c_size_t)]
    libc.open_memstream.restype = ctypes.c_void_p
    libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
    libc.fclose.argtypes = [ctypes.c_void_p]
    libc.free.argtypes = [ctypes.c_void_p]
    return libc


def allocator_report() -> str | None:
    """glibc's ``malloc_info`` XML: one ``<heap nr="N">`` per arena with its free chunks and sizes;
    None elsewhere than glibc."""
    libc = _libc()
    if libc is None:
        return None
    buf, size = ctypes.c_char_p(), ctypes.c_size_t()
    stream = libc.open_memstream(ctypes.byref(buf), ctypes.byref(size))
    if not stream:
        return None
    try:
        libc.malloc_info(0, stream)
    finally:
        libc.fclose(stream)
    try:
        return ctypes.string_at(buf, size.value).decode("ascii", "replace")
    finally:
        libc.free(ctypes.cast(buf, ctypes.c_void_p))


def arena_count() -> int | None:
    """How many arenas glibc's allocator has made in this process (threads that found their arena
    busy get another, up to 8 per core); None elsewhere than glibc."""
    report = allocator_report()
    return None if report is None else report.count("<heap nr=")


def can_release() -> bool:
    """Whether this process's allocator can hand memory back (glibc's malloc_trim is there)."""
    return _malloc_trim() is not None


def release_free_memory() -> bool:
    """Return the allocator's free memory to the system; -> whether any was returned."""
    trim = _malloc_trim()
    return bool(trim(0)) if trim is not None else False


class MemoryReleaser:
    """Calls :func:`release_free_memory` at most once every ``interval`` seconds of ``clock``, from
    a loop that calls :meth:`maybe` each pass (a few milliseconds once a minute)."""

    def __init__(self, interval: float = TRIM_INTERVAL_S, clock: Callable[[], float] = time.monotonic):
        self.interval = interval
        self.clock = clock
        self.next = clock() + interval
        self.runs = 0

    def maybe(self) -> bool:
        """Release now if the interval passed; -> whether it ran."""
        now = self.clock()
        if now < self.next:
            return False
        self.next = now + self.interval
        release_free_memory()
        self.runs += 1
        return True
