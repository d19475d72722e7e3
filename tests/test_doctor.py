"""facecast doctor: each check passes on a ready machine and fails, with its fix, when its part is
missing (EGL hidden, a Debian package missing, no router, no profile, a camera that does not open,
a model file missing, an unreadable avatar)."""

from __future__ import annotations

import dataclasses
import json
import shutil

import pytest

from facecast.cli import main
from facecast.net import free_port
from facecast.testing.processes import facecast_child
from services import doctor as doctor_mod
from services.doctor import DoctorSettings, run_checks


@pytest.fixture
def ready(small_enrolment, router_endpoint) -> DoctorSettings:
    return DoctorSettings(connect=(router_endpoint,), avatars_dir=small_enrolment.avatars_dir,
                          profiles_dir=small_enrolment.profiles_dir)


def _by_name(report):
    return {c.name: c for c in report.checks}


def test_every_check_passes_on_a_ready_machine(ready, capsys):
    report = run_checks(ready)
    assert report.ok, report.text()
    checks = _by_name(report)
    assert set(checks) == set(doctor_mod.ROLES["all"])
    assert "llvmpipe" in checks["egl"].detail or "rendering through" in checks["egl"].detail
    assert "cartoon" in checks["avatars"].detail and "gamer1" in checks["profiles"].detail
    code = main(["doctor", "--json", "--connect", ready.connect[0], "--avatars-dir", str(ready.avatars_dir),
                 "--profiles", str(ready.profiles_dir)])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["ok"] and len(out["checks"]) == len(checks)


def test_each_missing_part_fails_its_check_with_a_fix(ready, tmp_path):
    broken = {
        "egl": dataclasses.replace(ready, libegl="libEGL-not-here.so.1"),
        "packages": dataclasses.replace(ready, debian_packages=("libegl1", "facecast-no-such-package")),
        "router": dataclasses.replace(ready, connect=(f"tcp/127.0.0.1:{free_port()}",), router_timeout=0.5),
        "profiles": dataclasses.replace(ready, profiles_dir=tmp_path / "empty-profiles"),
        "avatars": dataclasses.replace(ready, avatars_dir=tmp_path / "empty-avatars"),
        "cameras": dataclasses.replace(ready, cameras=(63,)),
    }
    for name, settings in broken.items():
        report = run_checks(dataclasses.replace(settings, checks=(name,)))
        (check,) = report.checks
        assert not report.ok and not check.ok, (name, check)
        assert check.fix, name
    assert "facecast-no-such-package" in run_checks(
        dataclasses.replace(broken["packages"], checks=("packages",))).checks[0].fix
    assert "facecast router" in run_checks(
        dataclasses.replace(broken["router"], checks=("router",))).checks[0].fix


def test_an_unreadable_avatar_and_a_missing_model_file_fail(ready, tmp_path, monkeypatch):
    avatars = tmp_path / "avatars"
    shutil.copytree(ready.avatars_dir, avatars)
    (avatars / "cartoon" / "avatar.npz").write_bytes(b"not a model")
    (check,) = run_checks(dataclasses.replace(ready, avatars_dir=avatars, checks=("avatars",))).checks
    assert not check.ok and "cartoon" in check.detail

    from facecast.locate import BackendMissingError, backend_dlib

    def missing():
        raise BackendMissingError("the 68-point model file is missing")

    monkeypatch.setattr(backend_dlib, "predictor_path", missing)
    (check,) = run_checks(dataclasses.replace(ready, checks=("models",))).checks
    assert not check.ok and "dlib" in check.detail and "make setup" in check.fix
    assert "facenet" not in check.detail and "real-models" not in check.fix


def test_the_nets_missing_weights_fail_the_models_check(ready, tmp_path, monkeypatch):
    from facecast.locate import backend_fused

    (check,) = run_checks(dataclasses.replace(ready, checks=("models",))).checks
    assert check.ok and "facenet" in check.detail, check
    monkeypatch.setenv(backend_fused.MODEL_ENV, str(tmp_path / "no-net"))
    (check,) = run_checks(dataclasses.replace(ready, checks=("models",))).checks
    assert not check.ok and "facenet" in check.detail and "no-net" in check.detail
    assert "make real-models" in check.fix and "make setup" not in check.fix


def test_the_command_exits_1_and_prints_the_fix_when_something_is_wrong(tmp_path):
    port = free_port()
    child = facecast_child("doctor", "--role", "renderer", "--connect", f"tcp/127.0.0.1:{port}",
                           "--avatars-dir", str(tmp_path / "none"))
    assert child.wait(120) == 1, child.tail()
    assert "FAIL  router" in child.stdout and "fix: start one with: facecast router" in child.stdout
    assert "FAIL  avatars" in child.stdout and "ok    egl" in child.stdout


def test_the_egl_check_leaves_this_process_rendering(ready):
    """The probe must not disturb the process's own GL context: a render after it is still exact."""
    import numpy as np

    from facecast.geometry import Camera
    from facecast.gl.render import render
    from facecast.studio.avatars import make_avatar
    from facecast.studio.expressions import N_AUS

    mesh = make_avatar("cartoon").mesh(np.zeros(N_AUS))
    v = mesh.vertices
    centre = v.mean(axis=0)
    cam = Camera.look_at(centre + [0.0, 0.0, 0.8], centre, 300.0, 64, 48)
    before = render(mesh, cam)
    (check,) = run_checks(dataclasses.replace(ready, checks=("egl",))).checks
    assert check.ok, check
    after = render(mesh, cam)
    assert (after.rgb == before.rgb).all()
    finite = before.depth[before.mask]
    assert ((after.depth == before.depth) | ~before.mask).all() and (finite > 0).all()
