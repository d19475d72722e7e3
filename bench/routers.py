"""`facecast bench routers`: how many players one router process carries, and what a chain of
routers adds: N publishers at R Hz, spread over child processes and sessions, through one
``facecast router`` process (or a chain of them) to one counting subscriber.

Reports the delivered fraction (distinct frames received / frames put), one-way latency
percentiles (sender and receiver share the machine's clock) and the CPU the router processes
used, as JSON, per publisher count and router count.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import struct
import time
from pathlib import Path

import numpy as np

from bench import emit
from facecast.errors import UsageError

SESSION = "load"
PAYLOAD = 60  # bytes per message, as a Frame
_HEAD = struct.Struct("<dq")  # send time, seq


def _publishers_main(endpoint: str, first: int, count: int, sessions: int, rate: float,
                     seconds: float, ready, go, sent, late, cpu, options: dict) -> None:
    """Child process: publishers first..first+count-1 over ``sessions`` zenoh sessions, each
    putting one message per tick at ``rate`` Hz for ``seconds``; ``sent`` counts the puts,
    ``late`` the ticks that began a whole period behind the clock (the generator itself short
    of CPU), ``cpu`` the CPU seconds this process used while sending; ``options``: ZenohBus's."""
    from services.zenoh_bus import ZenohBus, zenoh_config

    conf = zenoh_config(connect=[endpoint], mode="client", connect_timeout=10.0)
    buses = [ZenohBus.open(conf, **options) for _ in range(sessions)]
    opened = [b.__enter__() for b in buses]
    keys = [(opened[i % sessions], f"facecast/{SESSION}/p{first + i:03d}/frame") for i in range(count)]
    pad = bytes(PAYLOAD - _HEAD.size)
    for bus, key in keys:  # declare the publishers before the clock starts
        bus.put(key, _HEAD.pack(0.0, -1) + pad)
    ready.set()
    go.wait(60)
    start = time.monotonic()
    cpu0 = time.process_time()
    n = 0
    while time.monotonic() - start < seconds:
        if time.monotonic() - (start + n / rate) > 1.0 / rate:
            late.value += 1
        for bus, key in keys:
            bus.put(key, _HEAD.pack(time.time(), n) + pad)
        n += 1
        sent.value = n * count
        pause = start + n / rate - time.monotonic()
        if pause > 0:
            time.sleep(pause)
    cpu.value = time.process_time() - cpu0
    time.sleep(0.5)
    for b in buses:
        b.__exit__(None, None, None)


def _run(n: int, routers: int, rate: float, seconds: float, procs: int, sessions: int,
         options: dict | None = None) -> dict:
    from bench.stream import process_cpu_seconds
    from facecast.net import free_port
    from facecast.testing.processes import start_router
    from services.zenoh_bus import ZenohBus, zenoh_config

    endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in range(routers)]
    chain = []
    try:
        for i, endpoint in enumerate(endpoints):
            connect = ("--connect", endpoints[i - 1]) if i else ()
            chain.append(start_router(endpoint, *connect))
        ctx = mp.get_context("spawn")
        go = ctx.Event()
        children, counters, lates, cpus = [], [], [], []
        options = dict(options or {})
        per = [n // procs + (1 if i < n % procs else 0) for i in range(procs)]
        first = 0
        readies = []
        for count in per:
            if count == 0:
                continue
            ready, sent, late, cpu = ctx.Event(), ctx.Value("l", 0), ctx.Value("l", 0), ctx.Value("d", 0.0)
            child = ctx.Process(target=_publishers_main, daemon=True,
                                args=(endpoints[0], first, count, max(1, min(sessions, count)), rate,
                                      seconds, ready, go, sent, late, cpu, options))
            lates.append(late)
            cpus.append(cpu)
            child.start()
            children.append(child)
            counters.append(sent)
            readies.append(ready)
            first += count
        with ZenohBus.open(zenoh_config(connect=[endpoints[-1]], mode="client",
                                        connect_timeout=10.0)) as bus:
            sub = bus.subscribe(f"facecast/{SESSION}/*/frame", capacity=1 << 20)
            if not all(r.wait(120) for r in readies):
                raise UsageError("the benchmark's publishers did not start")
            time.sleep(1.0)  # routes in place
            sub.drain()
            cpu0 = [process_cpu_seconds(r.proc.pid) for r in chain]
            own0 = time.process_time()
            t0 = time.monotonic()
            go.set()
            seen: set[tuple[str, int]] = set()
            latencies: list[float] = []
            while time.monotonic() - t0 < seconds + 1.0:
                sub.wait(0.05)
                for m in sub.drain():
                    sent_at, seq = _HEAD.unpack_from(m.payload)
                    if seq < 0 or (m.key, seq) in seen:
                        continue
                    seen.add((m.key, seq))
                    latencies.append(m.received - sent_at)
            wall = time.monotonic() - t0
            cpu = [(process_cpu_seconds(r.proc.pid) - c) / wall for r, c in zip(chain, cpu0, strict=True)]
            subscriber_cpu = (time.process_time() - own0) / wall
            dropped = sub.inbox.dropped
        for child in children:
            child.join(30)
            if child.is_alive():
                child.kill()
    finally:
        for r in reversed(chain):
            r.stop()
    sent_total = sum(c.value for c in counters)
    lat = np.array(latencies) * 1000.0
    pct = {f"p{q}": float(np.percentile(lat, q)) if lat.size else None for q in (50, 90, 99)}
    return {"publishers": n, "routers": routers, "rate_hz": rate, "seconds": seconds,
            "sent": int(sent_total), "received": len(seen),
            "delivered": len(seen) / sent_total if sent_total else 0.0,
            "latency_ms": pct, "router_cpu_cores": cpu, "subscriber_cpu_cores": subscriber_cpu,
            "publisher_cpu_cores": [c.value / seconds for c in cpus],
            "publisher_late_ticks": [int(v.value) for v in lates],
            "machine_load_1min": _load(), "options": options,
            "subscriber_inbox_dropped": dropped}


def _load() -> float:
    """The machine's 1-minute load average: how many others wanted the CPUs meanwhile."""
    import os

    return float(os.getloadavg()[0])


def run_routers(counts: list[int], routers: tuple[int, ...], rate: float, seconds: float,
                procs: int, sessions: int, options: dict | None = None) -> dict:
    """``options``: the publishers' ZenohBus options (express, block)."""
    results = {"rate_hz": rate, "seconds": seconds, "publisher_processes": procs,
               "sessions_per_process": sessions, "options": dict(options or {}), "by_routers": {}}
    for r in routers:
        by = {}
        for n in counts:
            by[str(n)] = figures = _run(n, r, rate, seconds, procs, sessions, options)
            print(f"{r} router(s), {n} publishers: {json.dumps(figures)}", flush=True)
        results["by_routers"][str(r)] = {"by_publishers": by}
    return results


def routers(parser):
    parser.add_argument("--json", type=Path, default=None, help="write the figures here too")
    parser.add_argument("--publishers", default="64,256", help="publisher counts, comma separated")
    parser.add_argument("--routers", default="1,2", help="routers in the chain, comma separated")
    parser.add_argument("--rate", type=float, default=30.0, help="messages per second per publisher")
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds per run")
    parser.add_argument("--processes", type=int, default=2, help="publisher processes")
    parser.add_argument("--sessions", type=int, default=8, help="zenoh sessions per publisher process")
    parser.add_argument("--express", action="store_true",
                        help="publish with zenoh's express flag (each message a batch of its own), "
                             "as the services did before")
    parser.add_argument("--block", action="store_true",
                        help="congestion control BLOCK instead of DROP (tells congestion drops "
                             "from other losses)")

    def run(args) -> int:
        try:
            counts = [int(x) for x in args.publishers.split(",")]
            chain = tuple(int(x) for x in args.routers.split(","))
        except ValueError:
            raise UsageError("--publishers and --routers take counts like 64,256") from None
        if any(c < 1 or c > 4096 for c in counts) or any(r < 1 or r > 4 for r in chain):
            raise UsageError("publisher counts must be 1..4096 and router counts 1..4")
        if args.rate <= 0 or args.seconds <= 0 or args.processes < 1 or args.sessions < 1:
            raise UsageError("--rate, --seconds, --processes and --sessions must be positive")
        options = {"express": args.express, "block": args.block}
        emit(run_routers(counts, chain, args.rate, args.seconds, args.processes, args.sessions, options),
             args.json)
        return 0

    return run
