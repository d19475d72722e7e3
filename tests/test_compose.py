"""docker-compose.yml stays valid: checked by a compose-capable docker client when present."""

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


def _compose_command() -> list[str] | None:
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0:
        return [docker, "compose"]
    legacy = shutil.which("docker-compose")
    return [legacy] if legacy else None


def test_compose_file_structure():
    spec = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = spec["services"]
    assert set(services) == {"router", "analyzer", "renderer"}
    assert services["router"]["image"].startswith("eclipse/zenoh")
    for name in ("analyzer", "renderer"):
        dockerfile = ROOT / services[name]["build"]["dockerfile"]
        assert dockerfile.is_file()
        text = dockerfile.read_text()
        assert "pip install" in text and "libegl1" in text
        command = services[name]["command"]
        assert command[0] == name and "tcp/router:7447" in command


def test_compose_config_validates():
    cmd = _compose_command()
    if cmd is None:
        pytest.skip("no compose-capable docker client here (docker compose / docker-compose)")
    result = subprocess.run([*cmd, "-f", str(ROOT / "docker-compose.yml"), "config", "-q"],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
