"""The long-running loops hand freed memory back: the router's and the analyzer's loops each call
their MemoryReleaser on every pass (the renderer's step does too, tested with the renderer)."""

from __future__ import annotations

import threading

from services import router
from services.analyzer import loop


class CountingReleaser:
    """Stands in for MemoryReleaser: counts the passes; ``then`` runs on the ``after``-th one."""

    made: list[CountingReleaser] = []

    def __init__(self, after: int = 0, then=None) -> None:
        self.calls = 0
        self.after, self.then = after, then
        CountingReleaser.made.append(self)

    def maybe(self) -> bool:
        self.calls += 1
        if self.then is not None and self.calls == self.after:
            self.then()
        return False


def test_the_router_loop_calls_its_releaser(monkeypatch):
    from facecast.net import free_port

    stop, released = threading.Event(), threading.Event()
    CountingReleaser.made.clear()
    monkeypatch.setattr(router, "MemoryReleaser", lambda: CountingReleaser(3, released.set))
    ready = []
    config = router.router_config([f"tcp/127.0.0.1:{free_port()}"])
    thread = threading.Thread(target=router.run_router, args=(config, stop, ready.append), daemon=True)
    thread.start()
    try:
        assert released.wait(30), "the router's loop never called its releaser"
    finally:
        stop.set()
        thread.join(30)
    assert not thread.is_alive() and len(ready) == 1 and len(CountingReleaser.made) == 1


def test_the_analyzer_loop_calls_its_releaser_once_per_frame(monkeypatch):
    CountingReleaser.made.clear()
    monkeypatch.setattr(loop, "MemoryReleaser", CountingReleaser)
    sent = []
    stats = loop.run_loop(range(7), lambda capture, prior: None, lambda seq, c, r: sent.append(seq))
    assert stats.frames == 7 and sent == list(range(7))
    assert [r.calls for r in CountingReleaser.made] == [7]
