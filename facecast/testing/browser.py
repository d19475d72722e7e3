"""Headless Chromium driven over the Chrome DevTools protocol on a pipe (``--remote-debugging-pipe``:
JSON messages ending in a NUL byte, commands on the child's fd 3, replies and events on its fd 4), so
tests can press, drag and type on a page without a WebSocket client.
"""

from __future__ import annotations

import base64
import json
import os
import queue
import shutil
import subprocess
import threading
import time
from pathlib import Path

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-extensions", "--mute-audio")


class BrowserError(RuntimeError):
    """Chromium went away, a command failed, or a page's script threw."""


class Chromium:
    """One headless Chromium and one page in it. A context manager: the browser is closed on exit.

    ``timeout``: how long any one command or wait may take (seconds)."""

    def __init__(self, user_data_dir: str | os.PathLike, window: tuple[int, int] = (1400, 1000),
                 executable: str = "chromium", timeout: float = 60.0) -> None:
        exe = shutil.which(executable)
        if exe is None:
            raise BrowserError(f"{executable} is not installed")
        self.timeout = float(timeout)
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        args = [*CHROMIUM_FLAGS, f"--user-data-dir={Path(user_data_dir)}", "--remote-debugging-pipe",
                f"--window-size={window[0]},{window[1]}", "about:blank"]
        # bash (dash takes only one-digit fds) puts the pipe ends where Chromium looks for them (fds 3
        # and 4) and becomes Chromium.
        self._proc = subprocess.Popen(
            ["bash", "-c", f'exec "$0" "$@" 3<&{to_child_r} 4>&{from_child_w}', exe, *args],
            pass_fds=(to_child_r, from_child_w), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE)
        os.close(to_child_r)
        os.close(from_child_w)
        self._next_id = 0
        self._replies: dict[int, queue.Queue] = {}
        self._events: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True, name="cdp reader")
        self._reader.start()
        self._stderr: list[bytes] = []
        self._err_reader = threading.Thread(target=lambda: self._stderr.extend(self._proc.stderr),
                                            daemon=True, name="chromium stderr")
        self._err_reader.start()
        target = self.send("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.send("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        self.send("Page.enable", session=True)
        self.send("Runtime.enable", session=True)

    # --- the pipe ----------------------------------------------------------------------------
    def _read(self) -> None:
        buf = b""
        with os.fdopen(self._from_child, "rb", buffering=0) as f:
            while True:
                chunk = f.read(65536)
                if not chunk:
                    break
                buf += chunk
                while b"\0" in buf:
                    raw, buf = buf.split(b"\0", 1)
                    msg = json.loads(raw)
                    if "id" in msg:
                        with self._lock:
                            q = self._replies.get(msg["id"])
                        if q is not None:
                            q.put(msg)
                    else:
                        self._events.put(msg)
        with self._lock:
            for q in self._replies.values():
                q.put({"error": {"message": "chromium closed the pipe"}})

    def send(self, method: str, session: bool = False, timeout: float | None = None, **params) -> dict:
        """Run one DevTools command (on the page when ``session``) -> its result."""
        with self._lock:
            self._next_id += 1
            mid = self._next_id
            q: queue.Queue = queue.Queue()
            self._replies[mid] = q
        msg = {"id": mid, "method": method, "params": params}
        if session:
            msg["sessionId"] = self.session
        try:
            os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        except OSError as exc:
            raise BrowserError(f"chromium is gone ({exc}): {self.stderr_tail()}") from None
        try:
            reply = q.get(timeout=timeout or self.timeout)
        except queue.Empty:
            raise BrowserError(f"{method} got no reply within {timeout or self.timeout:.0f} s") from None
        finally:
            with self._lock:
                self._replies.pop(mid, None)
        if "error" in reply:
            gone = "" if self._proc.poll() is None else f" (chromium exited: {self.stderr_tail()})"
            raise BrowserError(f"{method}: {reply['error'].get('message')}{gone}")
        return reply.get("result", {})

    # --- the page ----------------------------------------------------------------------------
    def navigate(self, url: str) -> None:
        """Open ``url`` and wait for its load event."""
        self.send("Page.navigate", session=True, url=url)
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                ev = self._events.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise BrowserError(f"{url} did not load within {self.timeout:.0f} s") from None
            if ev.get("method") == "Page.loadEventFired":
                return

    def evaluate(self, expression: str, timeout: float | None = None):
        """The value of a JavaScript expression on the page (promises awaited)."""
        res = self.send("Runtime.evaluate", session=True, timeout=timeout, expression=expression,
                        awaitPromise=True, returnByValue=True)
        if "exceptionDetails" in res:
            d = res["exceptionDetails"]
            raise BrowserError(f"script error: {d.get('exception', {}).get('description') or d.get('text')}")
        return res.get("result", {}).get("value")

    def mouse(self, kind: str, x: float, y: float, buttons: int = 1) -> None:
        """One mouse event ("mousePressed", "mouseMoved", "mouseReleased") of the left button at (x, y)."""
        self.send("Input.dispatchMouseEvent", session=True, type=kind, x=x, y=y, button="left",
                  buttons=buttons, clickCount=1 if kind != "mouseMoved" else 0)

    def drag(self, start: tuple[float, float], end: tuple[float, float], steps: int = 5) -> None:
        """Press the left button at ``start``, move to ``end`` in ``steps`` moves, release."""
        self.mouse("mousePressed", *start)
        for i in range(1, steps + 1):
            t = i / steps
            self.mouse("mouseMoved", start[0] + t * (end[0] - start[0]), start[1] + t * (end[1] - start[1]))
        self.mouse("mouseReleased", *end, buttons=0)

    def key(self, key: str, code: str, key_code: int, modifiers: int = 0) -> None:
        """Press and release one key (e.g. "ArrowLeft", "ArrowLeft", 37); modifiers: 1 Alt, 2 Ctrl,
        4 Meta, 8 Shift, added."""
        for kind in ("rawKeyDown", "keyUp"):
            self.send("Input.dispatchKeyEvent", session=True, type=kind, key=key, code=code,
                      windowsVirtualKeyCode=key_code, modifiers=modifiers)

    def screenshot(self, path: str | os.PathLike) -> Path:
        """The page as PNG at ``path``."""
        data = self.send("Page.captureScreenshot", session=True, format="png")["data"]
        path = Path(path)
        path.write_bytes(base64.b64decode(data))
        return path

    def stderr_tail(self, n: int = 2000) -> str:
        return b"".join(self._stderr).decode(errors="replace")[-n:]

    def close(self) -> None:
        try:
            self.send("Browser.close", timeout=10)
        except BrowserError:
            pass
        try:
            self._proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(timeout=30)
        try:
            os.close(self._to_child)
        except OSError:
            pass
        self._reader.join(timeout=30)
        self._err_reader.join(timeout=30)
        self._proc.stderr.close()

    def __enter__(self) -> Chromium:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
