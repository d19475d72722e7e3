"""Handing freed memory back: the allocator's free space really leaves the resident set, and the
releaser runs once per interval of its clock."""

from __future__ import annotations

import sys

import pytest

from bench.soak import resident_mb
from facecast import memory


@pytest.mark.skipif(not sys.platform.startswith("linux") or not memory.can_release(),
                    reason="glibc's malloc_trim is Linux-only")
def test_freed_memory_leaves_the_resident_set():
    chunks = [bytes([i % 256]) * 65536 for i in range(600)]  # 37.5 MiB, under glibc's mmap threshold
    del chunks[::2]  # holes between live chunks: free, yet still resident
    before = resident_mb()
    assert memory.release_free_memory()
    assert before - resident_mb() > 8.0  # most of the 18.75 MiB of holes went back
    del chunks


def test_the_releaser_runs_once_per_interval(monkeypatch):
    calls = []
    monkeypatch.setattr(memory, "release_free_memory", lambda: calls.append(1) or True)
    now = [100.0]
    releaser = memory.MemoryReleaser(interval=60.0, clock=lambda: now[0])
    assert not releaser.maybe() and calls == []
    now[0] = 160.0
    assert releaser.maybe() and not releaser.maybe() and len(calls) == 1
    now[0] = 219.0
    assert not releaser.maybe()
    now[0] = 220.0
    assert releaser.maybe() and len(calls) == 2 and releaser.runs == 2


@pytest.mark.skipif(memory.allocator_stats() is None, reason="glibc 2.33+'s mallinfo2 is not there")
def test_allocator_stats_see_live_and_free_memory():
    before = memory.allocator_stats()
    assert before.heap == before.in_use + before.free
    chunks = [bytes([i % 256]) * 65536 for i in range(320)]  # 20 MiB in small blocks: in the heap
    during = memory.allocator_stats()
    assert during.in_use - before.in_use >= 20 * 2**20
    assert during.heap == during.in_use + during.free
    del chunks[::2]  # 10 MiB of holes: no longer in use, free inside the heap
    after = memory.allocator_stats()
    assert during.in_use - after.in_use >= 10 * 2**20 and after.free - during.free >= 10 * 2**20
    # above glibc's mmap threshold however far it has risen (at most 32 MiB): its own mapping
    big = bytearray(64 * 2**20)
    assert memory.allocator_stats().mmapped - after.mmapped >= 64 * 2**20
    del big, chunks


@pytest.mark.skipif(memory.arena_count() is None, reason="glibc's malloc_info is not there")
def test_arenas_are_counted_and_capped_by_malloc_arena_max():
    import subprocess

    assert memory.arena_count() >= 1 and '<heap nr="0">' in memory.allocator_report()
    script = ("import threading\nfrom facecast import memory\n"
              "def work(): [bytes(1000) for _ in range(2000)]\n"
              "ts = [threading.Thread(target=work) for _ in range(4)]\n"
              "[t.start() for t in ts]; [t.join() for t in ts]\nprint(memory.arena_count())\n")
    out = subprocess.run([sys.executable, "-c", script], env={"MALLOC_ARENA_MAX": "1"}, capture_output=True,
                         text=True, check=True)
    assert out.stdout.strip() == "1"  # every thread shares the main arena
