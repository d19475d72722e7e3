"""``facecast router``: a zenoh router made of a Python session opened in router mode.

It routes frames, queries and liveliness between clients and peers, and enforces whatever
``access_control`` and ``transport/auth`` a configuration file sets.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import zenoh

from facecast.cliargs import DEFAULT_ENDPOINT
from facecast.errors import DataError, NetworkError, UsageError
from facecast.memory import MemoryReleaser
from facecast.net import free_port

from .access import add_secure_arguments, secure_router_file
from .zenoh_bus import open_session, zenoh_config

log = logging.getLogger("facecast.router")

DEFAULT_LISTEN = DEFAULT_ENDPOINT  # where clients connect by default


def router_config(listen: Sequence[str] = (DEFAULT_LISTEN,), config_file: Path | None = None,
                  connect: Sequence[str] = ()) -> zenoh.Config:
    """Router-mode configuration listening on ``listen``, on top of ``config_file`` if given
    (a zenoh JSON5 configuration; its own listen endpoints are used when ``listen`` is empty).
    ``connect``: other routers to join (retried until they answer): a session then spans them,
    each enforcing its own access control."""
    base = None
    if config_file is not None:
        if not Path(config_file).is_file():
            raise DataError(f"router configuration {config_file} does not exist; give the path "
                            "of a zenoh JSON5 configuration file")
        try:
            base = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as exc:
            raise DataError(f"cannot read router configuration {config_file}: {exc}") from None
        if not listen:
            listen = _endpoints(base.get_json("listen/endpoints"))
        if not connect:
            connect = _endpoints(base.get_json("connect/endpoints"))
    return zenoh_config(connect=list(connect), listen=list(listen) or [DEFAULT_LISTEN], mode="router",
                        base=base)


def _endpoints(configured: object) -> list[str]:
    value = json.loads(configured) if isinstance(configured, str) else configured
    if isinstance(value, dict):
        value = value.get("router", [])
    return [str(v) for v in value or []]


def listen_endpoints(config: zenoh.Config) -> list[str]:
    return _endpoints(config.get_json("listen/endpoints"))


def run_router(config: zenoh.Config, stop: threading.Event,
               on_ready: Callable[[list[str]], None] | None = None) -> None:
    """Run a router on ``config`` until ``stop`` is set. ``on_ready`` gets the endpoints it listens
    on once the session is open. Raises NetworkError if it cannot listen (port busy, ...)."""
    with open_session(config) as session:
        endpoints = listen_endpoints(config)
        log.info("zenoh router %s listening on %s", session.zid(), ", ".join(endpoints))
        if on_ready is not None:
            on_ready(endpoints)
        releaser = MemoryReleaser()  # a router runs for days: freed memory goes back once a minute
        while not stop.wait(0.2):
            releaser.maybe()


class RouterThread:
    """A router on ``config`` in a thread of this process, for benchmarks and tests that want a real
    router without a child process. It listens once the constructor returns (or raises what
    :func:`run_router` raised: NetworkError for a busy port, ...); ``close``, or the end of a
    ``with`` block, stops it and joins the thread."""

    def __init__(self, config: zenoh.Config, timeout: float = 30.0) -> None:
        self.endpoints = listen_endpoints(config)
        self._stop = threading.Event()
        self._errors: list[BaseException] = []
        ready = threading.Event()

        def serve() -> None:
            try:
                run_router(config, self._stop, lambda _endpoints: ready.set())
            except BaseException as exc:  # raised again by the constructor or by close
                self._errors.append(exc)
                ready.set()

        self._thread = threading.Thread(target=serve, name="facecast-router", daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            self._stop.set()
            raise NetworkError(f"the router on {', '.join(self.endpoints)} did not start within "
                               f"{timeout:.0f} s")
        if self._errors:
            self._thread.join(timeout)
            raise self._errors[0]

    @classmethod
    def on_loopback(cls, timeout: float = 30.0, connect: Sequence[str] = ()) -> RouterThread:
        """A router listening on a free TCP port of 127.0.0.1, joined to the routers ``connect``."""
        return cls(router_config([f"tcp/127.0.0.1:{free_port()}"], connect=connect), timeout)

    @property
    def endpoint(self) -> str:
        """The first endpoint it listens on, the one clients connect to."""
        return self.endpoints[0]

    def close(self, timeout: float = 30.0) -> None:
        """Stop the router and wait for its thread; raises if it failed or did not stop in time."""
        self._stop.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise NetworkError(f"the router on {', '.join(self.endpoints)} did not stop within "
                               f"{timeout:.0f} s")
        if self._errors:
            raise self._errors[0]

    def __enter__(self) -> RouterThread:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def router(parser: argparse.ArgumentParser):
    parser.add_argument("--config", type=Path, default=None,
                        help="zenoh JSON5 configuration (access control, authentication, ...)")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help=f"endpoint to listen on, repeatable (default {DEFAULT_LISTEN}, "
                             "or the configuration file's)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="another router to join, repeatable: a session then spans both, each "
                             "enforcing its own access control")
    parser.add_argument("--no-multicast-scouting", action="store_true",
                        help="accepted for the zenoh router image's flags: multicast scouting is "
                             "always off here")
    add_secure_arguments(parser)

    def run(args: argparse.Namespace) -> int:
        if args.secure:
            if args.config is not None:
                raise UsageError("give either --secure (it writes its own configuration) or --config")
            args.config = secure_router_file(args)
        listen = args.listen if args.listen else ([] if args.config else [DEFAULT_LISTEN])
        config = router_config(listen, args.config, connect=args.connect or ())
        stop = threading.Event()
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: stop.set())

        def ready(endpoints: list[str]) -> None:
            print(f"facecast router listening on {' '.join(endpoints)}", flush=True)

        run_router(config, stop, ready)
        print("facecast router stopped", flush=True)
        return 0

    return run
