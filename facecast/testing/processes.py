"""Child processes for tests and benchmarks: ``python -m facecast.cli ...`` children whose output is
drained by reader threads, a clean stop, and a ``facecast router`` child on a given endpoint."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Mapping, Sequence

KEEP_LINES = 500  # lines of each stream kept per child; older ones are dropped
TAIL_LINES = 40  # lines of each stream shown when a child fails


class ChildFailed(RuntimeError):
    """A child process that did not start or stop as expected; the message ends with its output."""


def facecast_argv(*args: str) -> list[str]:
    """The command line of ``facecast ARGS...`` run by this Python interpreter."""
    return [sys.executable, "-m", "facecast.cli", *args]


class Child:
    """A child process whose stdout and stderr are read line by line by two threads into bounded
    buffers (the last ``keep`` lines of each), so that a chatty child never blocks on a full pipe.

    ``stop`` (or the end of a ``with`` block) asks it to terminate, waits, then kills it. ``env``: the
    child's whole environment (default: this process's).
    """

    def __init__(self, argv: Sequence[str], keep: int = KEEP_LINES,
                 env: Mapping[str, str] | None = None) -> None:
        self.argv = [str(a) for a in argv]
        self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     encoding="utf-8", errors="replace",
                                     env=None if env is None else dict(env))
        self._lines = {"stdout": deque(maxlen=keep), "stderr": deque(maxlen=keep)}
        self._changed = threading.Condition()
        self._readers = [threading.Thread(target=self._drain, args=(name, stream), daemon=True,
                                          name=f"drain-{name}-{self.proc.pid}")
                         for name, stream in (("stdout", self.proc.stdout), ("stderr", self.proc.stderr))]
        for reader in self._readers:
            reader.start()

    def _drain(self, name: str, stream) -> None:
        with stream:
            for line in stream:
                with self._changed:
                    self._lines[name].append(line)
                    self._changed.notify_all()
        with self._changed:
            self._changed.notify_all()

    @property
    def returncode(self) -> int | None:
        return self.proc.returncode

    def poll(self) -> int | None:
        return self.proc.poll()

    @property
    def stdout(self) -> str:
        """What the child wrote to stdout so far (the kept lines)."""
        with self._changed:
            return "".join(self._lines["stdout"])

    @property
    def stderr(self) -> str:
        """What the child wrote to stderr so far (the kept lines)."""
        with self._changed:
            return "".join(self._lines["stderr"])

    def tail(self, n: int = TAIL_LINES) -> str:
        """The command, its exit status and the last ``n`` lines of each stream, for a failure message."""
        with self._changed:
            parts = [f"$ {' '.join(self.argv)}  (exit status {self.proc.returncode})"]
            for name, lines in self._lines.items():
                kept = list(lines)[-n:]
                parts.append(f"--- {name} (last {len(kept)} lines) ---\n" + "".join(kept).rstrip("\n"))
        return "\n".join(parts)

    def wait_for_line(self, text: str, timeout: float = 30.0, stream: str = "stdout") -> str:
        """The first kept line of ``stream`` ("stdout" or "stderr") that contains ``text``, waiting up
        to ``timeout`` s for it. Raises ChildFailed (with the output) if the child exits or the time
        runs out first."""
        reader = self._readers[0 if stream == "stdout" else 1]
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                stdout_done = not reader.is_alive()  # before the scan: no last line missed
                for line in self._lines[stream]:
                    if text in line:
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or stdout_done:
                    break
                self._changed.wait(min(left, 0.1))
        if stdout_done:
            try:
                self.wait(2.0)  # for the exit status in the message
            except subprocess.TimeoutExpired:
                pass
        why = "exited" if stdout_done else f"did not within {timeout:g} s"
        raise ChildFailed(f"the child was to print a line with {text!r} but {why}\n{self.tail()}")

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the child to exit (subprocess.TimeoutExpired after ``timeout`` s); -> its exit
        status, once everything it wrote has been read."""
        self.proc.wait(timeout)
        for reader in self._readers:
            reader.join(10)
        return self.proc.returncode

    def stop(self, timeout: float = 20.0) -> int:
        """Ask the child to stop (SIGTERM: the facecast commands stop cleanly on it), wait up to
        ``timeout`` s, then kill it; -> its exit status."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                return self.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        return self.kill()

    def kill(self) -> int:
        """SIGKILL (no clean-up in the child), then wait; -> its exit status."""
        if self.proc.poll() is None:
            self.proc.kill()
        return self.wait()

    def __enter__(self) -> Child:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def facecast_child(*args: str, keep: int = KEEP_LINES, env: Mapping[str, str] | None = None) -> Child:
    """``facecast ARGS...`` in a child process with drained output."""
    return Child(facecast_argv(*args), keep=keep, env=env)


def start_router(endpoint: str | None, *args: str, timeout: float = 30.0) -> Child:
    """``facecast router --listen ENDPOINT ARGS...`` (no ``--listen`` when ``endpoint`` is None) in a
    child process, returned once it prints that it listens; ChildFailed with its output (and the
    child killed) when it does not within ``timeout`` s."""
    listen = ("--listen", endpoint) if endpoint is not None else ()
    child = facecast_child("router", *listen, *args)
    try:
        child.wait_for_line("listening on", timeout)
    except ChildFailed:
        child.kill()
        raise
    return child
