"""docker-compose.yml run without a Docker engine: every service's command from the file, as a local
process, in dependency order, until the renderer draws the player.

Service names resolve to loopback, each published port to a free loopback port, the named volume to a
temporary folder, and the router image to ``facecast router`` with the file's arguments. Health checks
and ``depends_on`` conditions are honoured as compose would. Nothing here is written by hand that the
file says: a service, argument or variable added to the file is run as written.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest
import yaml
from e2e_helpers import wait_for

from facecast.net import free_port
from facecast.testing.processes import Child, facecast_argv

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
ROUTER_IMAGE = "eclipse/zenoh"
# The enrolment shrunk, and the synthetic gamer slowed, through the variables the file passes through
# (full size and 25 fps by default).
SMALL = {"FACECAST_ENROL_K": "8", "FACECAST_ENROL_FOLLOW": "10", "FACECAST_ENROL_HDB_FRAMES": "80",
         "FACECAST_ENROL_BUDGET": "0", "FACECAST_FPS": "10"}
SCRIPT_FRAMES = 100  # the synthetic analyzer's script: 10 s at 10 fps, looped without --frames
VARIABLE = re.compile(r"\$\{(\w+)(?::-([^}]*))?\}")


def interpolate(text: str, env: dict[str, str]) -> str:
    """Compose's ``${VAR}`` / ``${VAR:-default}`` substitution."""
    def value(m: re.Match) -> str:
        name, default = m.group(1), m.group(2)
        if env.get(name):
            return env[name]
        if default is None:
            raise AssertionError(f"docker-compose.yml uses ${{{name}}} with no default")
        return default
    return VARIABLE.sub(value, text)


def test_interpolate():
    assert interpolate("--k ${K:-28}", {}) == "--k 28"
    assert interpolate("--k ${K:-28}", {"K": "8"}) == "--k 8"
    assert interpolate("${A}/${B:-x}", {"A": "a"}) == "a/x"
    with pytest.raises(AssertionError):
        interpolate("${NOPE}", {})


class Stack:
    """The compose file's services as local processes."""

    def __init__(self, spec: dict, data: Path, env: dict[str, str]) -> None:
        self.services = spec["services"]
        self.data = data
        self.env = env
        # published container port -> loopback port, per service; the router's for "router:PORT"
        self.ports = {name: {int(p.split(":")[-1]): free_port() for p in svc.get("ports", [])}
                      for name, svc in self.services.items()}
        self.children: dict[str, Child] = {}

    def order(self) -> list[str]:
        done: list[str] = []

        def visit(name: str, path: tuple[str, ...]) -> None:
            assert name not in path, f"dependency cycle {path + (name,)}"
            if name in done:
                return
            for dep in self.services[name].get("depends_on", {}):
                visit(dep, path + (name,))
            done.append(name)

        for name in self.services:
            visit(name, ())
        return done

    def localise(self, service: str, text: str) -> str:
        """A value from the file with hosts, ports and the volume made local."""
        text = interpolate(text, self.env)
        for other, ports in self.ports.items():
            for inside, outside in ports.items():
                text = text.replace(f"{other}:{inside}", f"127.0.0.1:{outside}")
        for inside, outside in self.ports[service].items():
            text = text.replace(f"0.0.0.0:{inside}", f"127.0.0.1:{outside}")
            text = text.replace(f"127.0.0.1:{inside}", f"127.0.0.1:{outside}")
        return re.sub(r"(?<![\w.])/data(?=/|$)", str(self.data), text)

    def argv(self, name: str) -> list[str]:
        svc = self.services[name]
        command = [self.localise(name, str(a)) for a in svc["command"]]
        if svc["image"].startswith(ROUTER_IMAGE):
            return facecast_argv("router", *command)
        return facecast_argv(*command)

    def environment(self, name: str) -> dict[str, str]:
        env = dict(self.env)
        for key, value in (self.services[name].get("environment") or {}).items():
            env[key] = self.localise(name, str(value))
        return env

    def start(self, name: str) -> Child:
        child = Child(self.argv(name), env=self.environment(name))
        self.children[name] = child
        return child

    def healthy(self, name: str) -> bool:
        """Run the service's health check here (``nc -z`` as a socket connect)."""
        test = self.services[name]["healthcheck"]["test"]
        kind, rest = test[0], test[1:]
        if kind == "CMD-SHELL":
            words = shlex.split(self.localise(name, rest[0]))
            assert words[:2] == ["nc", "-z"], f"no local stand-in for the health check {rest[0]!r}"
            port = self.ports[name].get(int(words[3]), int(words[3]))  # the published port, made local
            try:
                with socket.create_connection((words[2], port), timeout=2):
                    return True
            except OSError:
                return False
        assert kind == "CMD" and rest[0] == "python", f"no local stand-in for the health check {test!r}"
        argv = [sys.executable, *(self.localise(name, a) for a in rest[1:])]
        return subprocess.run(argv, capture_output=True, timeout=30).returncode == 0

    def satisfy(self, name: str) -> None:
        """Wait for what ``name``'s depends_on asks of each dependency."""
        for dep, cond in (self.services[name].get("depends_on") or {}).items():
            condition = cond["condition"]
            child = self.children[dep]
            if condition == "service_completed_successfully":
                assert child.wait(600) == 0, f"{dep} did not complete\n{child.tail()}"
            elif condition == "service_healthy":
                assert wait_for(lambda d=dep: self.healthy(d), timeout=120, step=0.5), \
                    f"{dep} never became healthy\n{self.children[dep].tail()}"
            else:
                assert condition == "service_started", condition

    def tails(self) -> str:
        return "\n\n".join(c.tail() for c in self.children.values())

    def stop(self) -> dict[str, int | None]:
        codes = {}
        for child in reversed(list(self.children.values())):
            if child.poll() is None:
                child.proc.terminate()
        for name, child in self.children.items():
            try:
                codes[name] = child.wait(10)  # docker's grace period before SIGKILL
            except subprocess.TimeoutExpired:
                child.kill()
                codes[name] = None
        return codes


def _status(url: str) -> dict:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return json.loads(r.read())
    except OSError:
        return {}


def _frame_seqs(stack: Stack, session: str, player: str, beyond: int) -> list[int]:
    """Frame seqs heard on the stack's router until one passes ``beyond`` (or 180 s)."""
    import zenoh

    from enroll.profile import load_profile
    from protocol.codec import decode_frame
    from protocol.keys import frame_key
    from services.zenoh_bus import zenoh_config

    ranges = load_profile(stack.data / "profiles", player).ranges
    seqs: list[int] = []

    def on_sample(sample) -> None:
        try:
            seqs.append(decode_frame(sample.payload.to_bytes(), ranges).seq)
        except Exception:  # a test listener: a bad frame simply does not count
            pass

    router = stack.ports["router"][7447]
    with zenoh.open(zenoh_config(connect=[f"tcp/127.0.0.1:{router}"])) as session_:
        session_.declare_subscriber(frame_key(session, player), on_sample)
        wait_for(lambda: max(seqs, default=-1) > beyond, timeout=180, step=0.5)
    return list(seqs)


def test_compose_file_runs_and_the_renderer_draws_the_player(tmp_path):
    spec = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert 'ENTRYPOINT ["facecast"]' in dockerfile  # the commands below are facecast's arguments
    env = {**os.environ, **SMALL}
    stack = Stack(spec, tmp_path / "data", env)
    order = stack.order()
    assert order.index("enroll") < order.index("analyzer") and order.index("router") < order.index("renderer")
    again = None
    try:
        for name in order:
            stack.satisfy(name)
            stack.start(name)
            if name == "enroll":
                first = stack.children["enroll"]
        # a second start finds the enrolment in the volume and does nothing (run while the stack
        # streams, as a restart would)
        assert first.returncode == 0, first.tail()
        again = Child(stack.argv("enroll"), env=stack.environment("enroll"))
        renderer_port = stack.ports["renderer"][8080]
        status_url = f"http://127.0.0.1:{renderer_port}/status.json"

        def drawn() -> int:
            return int(_status(status_url).get("players", {}).get("gamer", {}).get("updates", 0))

        assert wait_for(lambda: drawn() >= 25, timeout=240, step=0.5), stack.tails()
        assert stack.healthy("renderer") and stack.healthy("router")
        assert again.wait(120) == 0, again.tail()
        assert "nothing to do" in again.stdout
        # the synthetic analyzer keeps performing past the end of its 10 s script (250 frames)
        seqs = _frame_seqs(stack, "lobby", "gamer", beyond=SCRIPT_FRAMES + 10)
        assert max(seqs, default=-1) > SCRIPT_FRAMES + 10, stack.tails()
        assert stack.children["analyzer"].poll() is None
    finally:
        if again is not None:
            again.kill()
        codes = stack.stop()
    still_running = [name for name, code in codes.items() if code is None]
    assert not still_running, f"{still_running} did not stop on SIGTERM within 10 s\n{stack.tails()}"
