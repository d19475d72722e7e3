"""The publish/subscribe seam between the services and zenoh, and an in-memory stand-in for tests.

A ``Bus`` puts payloads on keys, subscribes to key patterns, declares and watches liveliness
tokens, serves a fixed payload as a queryable and fetches one with ``get``. ``ZenohBus`` does it
over a zenoh session; ``InMemoryBus`` does it between objects of one process. Samples never get
processed inside a zenoh callback: the callback only appends to a bounded ``Inbox`` (dropping the
oldest when full) and the service drains it from its own thread.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol

import zenoh

from facecast.errors import NetworkError, UsageError

log = logging.getLogger("facecast.transport")

MODES = ("peer", "client", "router")
DEFAULT_MAX_PAYLOAD = 1024 * 1024


def zenoh_config(connect: Sequence[str] = (), listen: Sequence[str] = (), mode: str = "client",
                 user: str | None = None, password: str | None = None, *,
                 connect_timeout: float | None = 0.0, base: zenoh.Config | None = None) -> zenoh.Config:
    """A zenoh configuration with multicast and gossip scouting off: a session meets only the
    endpoints named here. ``listen`` empty means no listener at all (zenoh's default would listen
    on every interface).

    ``mode`` is "client" unless told: with scouting off, two *peers* that reach each other only
    through a router were seen to exchange nothing (a router leaves peers to mesh by themselves),
    while clients always go through it, and reconnect on their own when it restarts.
    ``connect_timeout``: seconds ``zenoh.open`` waits for a router to appear (None: forever,
    0: fail at once). ``user``/``password`` authenticate to a router that demands it.
    ``base`` is a configuration read from a file, which these settings then override."""
    if mode not in MODES:
        raise UsageError(f"zenoh mode must be one of {MODES}, got {mode!r}")
    if (user is None) != (password is None):
        raise UsageError("give both a zenoh user and a password, or neither")
    for endpoint in (*connect, *listen):
        if not isinstance(endpoint, str) or "/" not in endpoint:
            raise UsageError(f"zenoh endpoint {endpoint!r} should look like tcp/127.0.0.1:7447")
    if connect_timeout is not None and connect_timeout < 0:
        raise UsageError("connect_timeout must be >= 0 seconds, or None to wait forever")
    conf = base if base is not None else zenoh.Config()
    settings = {
        "mode": mode,
        "connect/endpoints": list(connect),
        "listen/endpoints": list(listen),
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        # Retry a lost router every 250-500 ms instead of zenoh's 1, 3, 7 s back-off: a restarted
        # router is back in the stream within a frame or two.
        "connect/retry": {"period_init_ms": 250, "period_max_ms": 500, "period_increase_factor": 2},
    }
    if connect_timeout is None or connect_timeout > 0:
        settings["connect/timeout_ms"] = -1 if connect_timeout is None else int(connect_timeout * 1000)
    if user is not None:
        settings["transport/auth/usrpwd/user"] = user
        settings["transport/auth/usrpwd/password"] = password
    try:
        for path, value in settings.items():
            conf.insert_json5(path, json.dumps(value))
    except zenoh.ZError as exc:
        raise UsageError(f"invalid zenoh setting: {exc}") from None
    return conf


@dataclass(frozen=True)
class Message:
    """One received sample. kind: "put" or "delete"; received: time.time() on arrival."""

    key: str
    payload: bytes
    kind: str
    received: float


class Inbox:
    """Bounded ring buffer between a receiving thread and the service loop.

    ``push`` never blocks: when full, the oldest message goes and ``dropped`` counts it. Payloads
    longer than ``max_payload`` are not copied at all; ``oversize`` counts them.
    """

    def __init__(self, capacity: int = 1024, max_payload: int = DEFAULT_MAX_PAYLOAD) -> None:
        if capacity < 1:
            raise UsageError("an inbox needs room for at least one message")
        self._items: deque[Message] = deque()
        self._capacity = capacity
        self.max_payload = max_payload
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self.received = 0
        self.dropped = 0
        self.oversize = 0

    def push(self, message: Message) -> None:
        with self._lock:
            self.received += 1
            if len(self._items) >= self._capacity:
                self._items.popleft()
                self.dropped += 1
            self._items.append(message)
        self._ready.set()

    def too_big(self, size: int) -> bool:
        if size <= self.max_payload:
            return False
        with self._lock:
            self.received += 1
            self.oversize += 1
        return True

    def drain(self) -> list[Message]:
        """Everything received since the last drain, oldest first."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self._ready.clear()
        return items

    def wait(self, timeout: float | None = None) -> bool:
        """Block until a message is waiting (True) or ``timeout`` seconds pass (False)."""
        return self._ready.wait(timeout)

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


class Handle(Protocol):
    def close(self) -> None: ...


class Subscription:
    """A subscription (or liveliness watch) and the inbox it fills; a context manager."""

    def __init__(self, inbox: Inbox, close: Callable[[], None]) -> None:
        self.inbox = inbox
        self._close = close
        self._closed = False

    def drain(self) -> list[Message]:
        return self.inbox.drain()

    def wait(self, timeout: float | None = None) -> bool:
        return self.inbox.wait(timeout)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._close()

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Closer:
    def __init__(self, close: Callable[[], None]) -> None:
        self._close = close
        self._closed = False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._close()

    def __enter__(self) -> _Closer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Publisher(Protocol):
    def put(self, key: str, payload: bytes) -> None: ...


class Bus(Publisher, Protocol):
    """What a service needs from the network. Every returned handle is a context manager."""

    def subscribe(self, pattern: str, capacity: int = 1024,
                  max_payload: int = DEFAULT_MAX_PAYLOAD) -> Subscription: ...

    def declare_token(self, key: str) -> Handle: ...

    def watch(self, pattern: str, capacity: int = 256) -> Subscription: ...

    def serve(self, key: str, payload: bytes | Callable[[], bytes]) -> Handle: ...

    def get(self, key: str, timeout: float = 2.0) -> bytes | None: ...

    def close(self) -> None: ...


class ImpairedPublisher:
    """Wraps a Publisher and spoils its stream on purpose, to test what receives it: independent
    loss, loss in bursts (a two-state Gilbert model: a burst starts with probability
    ``burst_start`` per message and ends with ``burst_end``), duplicates and reordering (a held
    message goes out right after the next one). Every choice comes from ``rng``."""

    def __init__(self, inner: Publisher, rng, *, loss: float = 0.0, burst_start: float = 0.0,
                 burst_end: float = 0.5, duplicate: float = 0.0, reorder: float = 0.0) -> None:
        for name, p in (("loss", loss), ("burst_start", burst_start), ("burst_end", burst_end),
                        ("duplicate", duplicate), ("reorder", reorder)):
            if not 0.0 <= p <= 1.0:
                raise UsageError(f"{name} must be a probability in [0, 1], got {p}")
        self.inner = inner
        self.rng = rng
        self.loss, self.burst_start, self.burst_end = loss, burst_start, burst_end
        self.duplicate, self.reorder = duplicate, reorder
        self._in_burst = False
        self._held: tuple[str, bytes] | None = None
        self.counts = {"offered": 0, "sent": 0, "lost": 0, "duplicated": 0, "reordered": 0}

    def put(self, key: str, payload: bytes) -> None:
        self.counts["offered"] += 1
        if self._in_burst:
            self._in_burst = self.rng.random() >= self.burst_end
        elif self.burst_start > 0:
            self._in_burst = self.rng.random() < self.burst_start
        if self._in_burst or self.rng.random() < self.loss:
            self.counts["lost"] += 1
            return
        if self._held is None and self.rng.random() < self.reorder:
            self._held = (key, payload)
            self.counts["reordered"] += 1
            return
        self._send(key, payload)
        if self.rng.random() < self.duplicate:
            self.counts["duplicated"] += 1
            self._send(key, payload)
        self.flush()

    def _send(self, key: str, payload: bytes) -> None:
        self.inner.put(key, payload)
        self.counts["sent"] += 1

    def flush(self) -> None:
        """Send a message still held back for reordering."""
        if self._held is not None:
            held, self._held = self._held, None
            self._send(*held)


class DelayedPublisher:
    """Wraps a Publisher and delays every message on its way out, to test what receives it: a
    delay of ``delay + U(0, jitter)`` seconds per message, or, with probability ``late``, a spike
    of ``late_delay`` seconds instead. Messages leave in the order they fall due, so jitter larger
    than the sending interval reorders them. Every choice comes from ``rng``.

    A thread of its own sends what falls due (``start=False``: the caller calls ``pump(now)``
    instead, on the clock it passes in). ``close`` sends whatever is still waiting."""

    def __init__(self, inner: Publisher, rng, *, delay: float = 0.0, jitter: float = 0.0,
                 late: float = 0.0, late_delay: float = 0.5, clock: Callable[[], float] = time.monotonic,
                 start: bool = True) -> None:
        if min(delay, jitter, late_delay) < 0:
            raise UsageError("delay, jitter and late_delay must be >= 0 seconds")
        if not 0.0 <= late <= 1.0:
            raise UsageError(f"late must be a probability in [0, 1], got {late}")
        self.inner = inner
        self.rng = rng
        self.delay, self.jitter, self.late, self.late_delay = delay, jitter, late, late_delay
        self.clock = clock
        self._queue: list[tuple[float, int, str, bytes]] = []
        self._order = itertools.count()
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._closed = False
        self.counts = {"offered": 0, "sent": 0, "late": 0}
        self._thread = None
        if start:
            self._thread = threading.Thread(target=self._run, name="delayed publisher", daemon=True)
            self._thread.start()

    def hold_for(self) -> float:
        """The next message's delay in seconds (draws from ``rng``)."""
        if self.late > 0 and self.rng.random() < self.late:
            self.counts["late"] += 1
            return self.late_delay
        return self.delay + (self.jitter * self.rng.random() if self.jitter > 0 else 0.0)

    def put(self, key: str, payload: bytes) -> None:
        with self._wake:
            if self._closed:
                raise NetworkError("this delayed publisher is closed")
            self.counts["offered"] += 1
            due = self.clock() + self.hold_for()
            heapq.heappush(self._queue, (due, next(self._order), key, payload))
            self._wake.notify()

    def _take(self, now: float | None) -> list[tuple[str, bytes]]:
        out = []
        while self._queue and (now is None or self._queue[0][0] <= now):
            _, _, key, payload = heapq.heappop(self._queue)
            out.append((key, payload))
        return out

    def _send(self, items: list[tuple[str, bytes]]) -> None:
        for key, payload in items:
            self.inner.put(key, payload)
            self.counts["sent"] += 1

    def pump(self, now: float) -> int:
        """Send every message due at or before ``now``; returns how many went."""
        with self._lock:
            items = self._take(now)
        self._send(items)
        return len(items)

    def waiting(self) -> int:
        with self._lock:
            return len(self._queue)

    def _run(self) -> None:
        while True:
            with self._wake:
                if self._closed:
                    return
                if self._queue:
                    self._wake.wait(max(self._queue[0][0] - self.clock(), 0.0))
                else:
                    self._wake.wait()
                items = self._take(self.clock())
            try:
                self._send(items)
            except Exception as exc:  # a failing send must not end the thread mid-test
                log.warning("delayed publisher could not send: %s", exc)

    def close(self) -> None:
        """Stop the thread and send what is still waiting, in due order."""
        with self._wake:
            if self._closed:
                return
            self._closed = True
            self._wake.notify()
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            items = self._take(None)
        self._send(items)

    def __enter__(self) -> DelayedPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- zenoh ---------------------------------------------------------------------------------------

def _kind(sample: zenoh.Sample) -> str:
    return "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"


def _feeder(inbox: Inbox) -> Callable[[zenoh.Sample], None]:
    def on_sample(sample: zenoh.Sample) -> None:
        # Runs on a zenoh thread: copy out and return; an exception here must never escape.
        try:
            if inbox.too_big(len(sample.payload)):
                return
            inbox.push(Message(str(sample.key_expr), sample.payload.to_bytes(), _kind(sample),
                               time.time()))
        except Exception:  # a failing callback would be lost inside zenoh; count it as a drop
            inbox.dropped += 1
    return on_sample


class ZenohBus:
    """The Bus over one zenoh session. Frames go out express with congestion control DROP: a
    late frame is worth less than the next one."""

    def __init__(self, session: zenoh.Session, *, owns_session: bool = False,
                 serve_poll: float = 0.01) -> None:
        self.session = session
        self._owns = owns_session
        self._poll = serve_poll
        self._lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._handles: list[Handle] = []
        self._closed = False

    @classmethod
    @contextlib.contextmanager
    def open(cls, config: zenoh.Config) -> Iterator[ZenohBus]:
        """Open a session on ``config``; everything declared and the session close on exit."""
        session = open_session(config)
        bus = cls(session, owns_session=True)
        try:
            yield bus
        finally:
            bus.close()

    def put(self, key: str, payload: bytes) -> None:
        with self._lock:
            publisher = self._publishers.get(key)
            if publisher is None:
                publisher = self.session.declare_publisher(
                    key, express=True, congestion_control=zenoh.CongestionControl.DROP)
                self._publishers[key] = publisher
        publisher.put(payload)

    def _track(self, handle: Handle) -> Handle:
        with self._lock:
            self._handles.append(handle)
        return handle

    def subscribe(self, pattern: str, capacity: int = 1024,
                  max_payload: int = DEFAULT_MAX_PAYLOAD) -> Subscription:
        inbox = Inbox(capacity, max_payload)
        sub = self.session.declare_subscriber(pattern, _feeder(inbox))
        return self._track(Subscription(inbox, sub.undeclare))

    def declare_token(self, key: str) -> Handle:
        token = self.session.liveliness().declare_token(key)
        return self._track(_Closer(token.undeclare))

    def watch(self, pattern: str, capacity: int = 256) -> Subscription:
        """Liveliness changes under ``pattern``: a "put" per token that appears (those already
        there included), a "delete" per token that goes, also when its session dies."""
        inbox = Inbox(capacity, max_payload=0)
        sub = self.session.liveliness().declare_subscriber(pattern, _feeder(inbox), history=True)
        return self._track(Subscription(inbox, sub.undeclare))

    def serve(self, key: str, payload: bytes | Callable[[], bytes]) -> Handle:
        """Answer queries on ``key`` with ``payload`` (or what the callable returns at query time).

        Queries are taken from a zenoh channel by a thread of ours, so no reply is sent from
        inside a zenoh callback."""
        produce = payload if callable(payload) else (lambda: payload)
        queryable = self.session.declare_queryable(key, zenoh.handlers.FifoChannel(64))
        stop = threading.Event()

        def answer() -> None:
            while not stop.is_set():
                query = queryable.try_recv()
                if query is None:
                    stop.wait(self._poll)
                    continue
                with query:
                    try:
                        query.reply(key, produce())
                    except Exception as exc:  # the asker times out; this thread keeps serving
                        log.warning("could not answer a query on %s: %s", key, exc)

        thread = threading.Thread(target=answer, name=f"serve {key}", daemon=True)
        thread.start()

        def close() -> None:
            stop.set()
            thread.join()
            queryable.undeclare()

        return self._track(_Closer(close))

    def get(self, key: str, timeout: float = 2.0) -> bytes | None:
        """The first successful reply to a query on ``key``, or None if none came in ``timeout`` s."""
        for reply in self.session.get(key, timeout=timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles, self._handles = self._handles[::-1], []
            publishers, self._publishers = list(self._publishers.values()), {}
        for handle in handles:
            with contextlib.suppress(Exception):
                handle.close()
        for publisher in publishers:
            with contextlib.suppress(Exception):
                publisher.undeclare()
        if self._owns:
            self.session.close()

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_session(config: zenoh.Config) -> zenoh.Session:
    """``zenoh.open`` with its failures turned into a NetworkError that says what to try."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        text = str(exc)
        if "Address already in use" in text:
            raise NetworkError(f"the listen port is busy ({_first_line(text)}); stop the other "
                               "process or choose another endpoint") from None
        if "Unable to connect" in text:
            raise NetworkError(f"cannot reach the zenoh router ({_first_line(text)}); start it with "
                               "'facecast router' or check the endpoint") from None
        raise NetworkError(f"cannot open a zenoh session: {_first_line(text)}") from None


def _first_line(text: str) -> str:
    return text.split(" at /")[0].splitlines()[0] if text else "unknown error"


# --- in memory -----------------------------------------------------------------------------------

def key_matches(pattern: str, key: str) -> bool:
    """Zenoh key-expression matching for concrete ``key``: ``*`` is one chunk, ``**`` any number."""
    if "$" in pattern:
        raise UsageError(f"in-memory bus supports only '*' and '**' wildcards, not {pattern!r}")
    return _match(pattern.split("/"), key.split("/"))


def _match(p: list[str], k: list[str]) -> bool:
    if not p:
        return not k
    if p[0] == "**":
        return any(_match(p[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    return (p[0] == "*" or p[0] == k[0]) and _match(p[1:], k[1:])


class InMemoryNetwork:
    """What several InMemoryBus objects share: their subscriptions, tokens and served keys.

    Delivery is synchronous, in the caller's thread, in put order."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.subscriptions: dict[int, tuple[str, Inbox]] = {}
        self.watches: dict[int, tuple[str, Inbox]] = {}
        self.tokens: dict[int, str] = {}
        self.served: dict[int, tuple[str, Callable[[], bytes]]] = {}
        self._ids = itertools.count()

    def new_id(self) -> int:
        return next(self._ids)

    def deliver(self, targets: Iterable[tuple[str, Inbox]], key: str, payload: bytes, kind: str) -> None:
        now = time.time()
        for pattern, inbox in list(targets):
            if key_matches(pattern, key) and not inbox.too_big(len(payload)):
                inbox.push(Message(key, bytes(payload), kind, now))


class InMemoryBus:
    """The Bus between objects of one process, for unit tests. Buses made on one network see each
    other; closing a bus withdraws its tokens (watchers see a "delete") and its served keys."""

    def __init__(self, network: InMemoryNetwork | None = None) -> None:
        self.network = network if network is not None else InMemoryNetwork()
        self._mine: list[tuple[dict, int]] = []
        self._closed = False
        self.puts = 0

    def _check_open(self) -> None:
        if self._closed:
            raise NetworkError("this bus is closed")

    def put(self, key: str, payload: bytes) -> None:
        self._check_open()
        self.puts += 1
        net = self.network
        with net.lock:
            targets = list(net.subscriptions.values())
        net.deliver(targets, key, payload, "put")

    def _register(self, table: dict, value) -> int:
        with self.network.lock:
            ident = self.network.new_id()
            table[ident] = value
            self._mine.append((table, ident))
        return ident

    def _unregister(self, table: dict, ident: int) -> None:
        with self.network.lock:
            table.pop(ident, None)
            with contextlib.suppress(ValueError):
                self._mine.remove((table, ident))

    def subscribe(self, pattern: str, capacity: int = 1024,
                  max_payload: int = DEFAULT_MAX_PAYLOAD) -> Subscription:
        self._check_open()
        inbox = Inbox(capacity, max_payload)
        table = self.network.subscriptions
        ident = self._register(table, (pattern, inbox))
        return Subscription(inbox, lambda: self._unregister(table, ident))

    def declare_token(self, key: str) -> Handle:
        self._check_open()
        net = self.network
        with net.lock:
            ident = self._register(net.tokens, key)
            watchers = list(net.watches.values())
        net.deliver(watchers, key, b"", "put")
        return _Closer(lambda: self._withdraw(ident))

    def _withdraw(self, ident: int) -> None:
        net = self.network
        with net.lock:
            key = net.tokens.get(ident)
            self._unregister(net.tokens, ident)
            watchers = list(net.watches.values())
        if key is not None:
            net.deliver(watchers, key, b"", "delete")

    def watch(self, pattern: str, capacity: int = 256) -> Subscription:
        self._check_open()
        net = self.network
        inbox = Inbox(capacity, max_payload=0)
        with net.lock:
            ident = self._register(net.watches, (pattern, inbox))
            present = sorted(set(net.tokens.values()))
        for key in present:
            net.deliver([(pattern, inbox)], key, b"", "put")
        return Subscription(inbox, lambda: self._unregister(net.watches, ident))

    def serve(self, key: str, payload: bytes | Callable[[], bytes]) -> Handle:
        self._check_open()
        produce = payload if callable(payload) else (lambda: payload)
        table = self.network.served
        ident = self._register(table, (key, produce))
        return _Closer(lambda: self._unregister(table, ident))

    def get(self, key: str, timeout: float = 2.0) -> bytes | None:
        self._check_open()
        with self.network.lock:
            served = list(self.network.served.values())
        for served_key, produce in served:
            if key_matches(key, served_key):
                return bytes(produce())
        return None

    def close(self) -> None:
        if self._closed:
            return
        net = self.network
        with net.lock:
            mine = list(self._mine)
        for table, ident in reversed(mine):
            if table is net.tokens:
                self._withdraw(ident)
            else:
                self._unregister(table, ident)
        self._closed = True

    def __enter__(self) -> InMemoryBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
