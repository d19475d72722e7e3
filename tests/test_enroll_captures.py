"""Capture folders: an enrolment replayed from the folder it wrote gives the same profile as the live one,
and folders for other key expressions, another rig, or with a missing or unreadable image are refused."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from enroll.captures import (
    MANIFEST,
    RIG_FILE,
    fit_rng,
    image_path,
    keys_hash,
    read_captures,
    read_manifest,
    write_captures,
)
from enroll.enrolment import capture_synthetic_keys, enrol_player
from enroll.gamer import generic_samples
from facecast.cli import main
from facecast.errors import DataError


@pytest.fixture(scope="module")
def live(small_enrolment, tmp_path_factory):
    """A live synthetic enrolment (fine-tune none, the generic fits started by MediaPipe) that wrote its
    capture folder: (folder, generic model, settings, enrolment)."""
    from facecast.aam.model import AAM
    from facecast.locate import get_localiser

    head, style = small_enrolment.gamer
    shapes, images, lm2 = generic_samples([head], 4, np.random.default_rng(0))
    generic = AAM.build(shapes, images, lm2, frame=32)
    settings = replace(small_enrolment.settings, budget_warps=400, pop_size=20)
    weights = small_enrolment.keys.weights
    rng = np.random.default_rng([0, 5])
    caps = capture_synthetic_keys(head, style, weights, rng)
    folder = tmp_path_factory.mktemp("captures")
    write_captures(folder, caps, weights, "synthetic", fit_rng=rng)
    enr = enrol_player("gamer1", [small_enrolment.cartoon], caps, small_enrolment.cache, settings, rng,
                       "none", generic=generic, quiet=True, localiser=get_localiser("mediapipe"))
    return folder, generic, settings, enr


def test_enrolment_from_captures_gives_the_live_profile(small_enrolment, live):
    from facecast.locate import get_localiser

    folder, generic, settings, want = live
    manifest, caps = read_captures(folder, small_enrolment.keys.weights)
    assert all(c.truth_landmarks2d is None and c.truth_world is None and c.performed is None for c in caps)
    for a, b in zip(caps, want.captures, strict=True):
        for x, y in zip(a.images, b.images, strict=True):
            np.testing.assert_array_equal(x, y)
    rng = fit_rng(manifest, np.random.default_rng(12345))
    got = enrol_player("gamer1", [small_enrolment.cartoon], caps, small_enrolment.cache, settings, rng,
                       "none", generic=generic, quiet=True, localiser=get_localiser("mediapipe"))
    for f, g in zip(got.fitted, want.fitted, strict=True):
        np.testing.assert_array_equal(f.landmarks2d, g.landmarks2d)
        np.testing.assert_array_equal(f.world, g.world)
    p, q = got.profile, want.profile
    np.testing.assert_array_equal(p.key_CG, q.key_CG)
    np.testing.assert_array_equal(p.atms["cartoon"].A0, q.atms["cartoon"].A0)
    np.testing.assert_array_equal(p.gamer_model.shape_pca.mean, q.gamer_model.shape_pca.mean)
    np.testing.assert_array_equal(p.gamer_model.appearance_pca.components,
                                  q.gamer_model.appearance_pca.components)
    assert p.info["landmarks"] == "fit" and p.info["localiser"] == q.info["localiser"]
    assert "generic_fit_px" not in p.info  # no ground truth was there to measure against


def test_the_fits_draw_from_the_recorded_generator(small_enrolment, live):
    folder = live[0]
    manifest = read_manifest(folder)
    a = fit_rng(manifest, np.random.default_rng(1)).random(4)
    b = fit_rng(manifest, np.random.default_rng(2)).random(4)
    np.testing.assert_array_equal(a, b)
    m = json.loads((folder / MANIFEST).read_text())
    del m["fit_rng_state"]
    (folder / "no-state").mkdir()
    (folder / "no-state" / MANIFEST).write_text(json.dumps(m))
    (folder / "no-state" / RIG_FILE).write_bytes((folder / RIG_FILE).read_bytes())
    fallback = np.random.default_rng(7)
    assert fit_rng(read_manifest(folder / "no-state"), fallback) is fallback


def _copy(folder, dest):
    import shutil

    shutil.copytree(folder, dest)
    return dest


def test_a_folder_for_other_key_expressions_or_another_rig_is_refused(small_enrolment, live, tmp_path):
    folder = live[0]
    weights = small_enrolment.keys.weights
    other = weights.copy()
    other[0, 0] += 0.01
    with pytest.raises(DataError, match="other key expressions"):
        read_captures(folder, other)
    with pytest.raises(DataError, match="other key expressions"):
        read_captures(folder, weights[:-1])
    cams = list(read_manifest(folder).cameras)
    moved = replace(cams[1], t=cams[1].t + [0.001, 0.0, 0.0])
    with pytest.raises(DataError, match="another rig"):
        read_captures(folder, weights, [cams[0], moved])
    read_captures(folder, weights, cams)  # its own rig is fine
    # a manifest whose weights were edited no longer matches its hash
    bad = _copy(folder, tmp_path / "edited")
    m = json.loads((bad / MANIFEST).read_text())
    m["weights"][0][0] += 0.5
    (bad / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(DataError, match="do not match their hash"):
        read_manifest(bad)
    assert keys_hash(weights) == json.loads((folder / MANIFEST).read_text())["keys_sha256"]


def test_a_missing_or_unreadable_image_is_refused_naming_the_file(small_enrolment, live, tmp_path):
    folder = live[0]
    weights = small_enrolment.keys.weights
    cams = read_manifest(folder).cameras
    gone = _copy(folder, tmp_path / "gone")
    missing = image_path(gone, 3, cams[1], 1)
    missing.unlink()
    with pytest.raises(DataError, match=f"{missing.name} is missing"):
        read_captures(gone, weights)
    broken = _copy(folder, tmp_path / "broken")
    bad = image_path(broken, 2, cams[0], 0)
    bad.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    with pytest.raises(DataError, match=f"{bad.name} is not a readable image"):
        read_captures(broken, weights)
    with pytest.raises(DataError, match="not a capture folder"):
        read_manifest(tmp_path)


def test_the_command_refuses_a_folder_that_does_not_fit(small_enrolment, live, tmp_path, capsys,
                                                        gamer_actor, enrol_cache):
    folder = live[0]
    small = ["--hdb-frames", "80", "--cache", str(enrol_cache), "--avatars-dir",
             str(small_enrolment.avatars_dir), "--profiles", str(tmp_path / "profiles"), "--quiet",
             "--avatars", "cartoon", "--budget", "0"]
    k = str(small_enrolment.keys.k)
    other = _copy(folder, tmp_path / "other")
    m = json.loads((other / MANIFEST).read_text())
    w = np.array(m["weights"])[::-1]  # the same key expressions in another order
    m["weights"], m["keys_sha256"] = w.tolist(), keys_hash(w)
    (other / MANIFEST).write_text(json.dumps(m))
    assert main(["enroll", "gamer", "--player", "p3", "--captures", str(other), "--k", k,
                 "--work", str(tmp_path / "w1")] + small) == 2
    assert "other key expressions" in capsys.readouterr().err
    gone = _copy(folder, tmp_path / "gone")
    missing = image_path(gone, 0, read_manifest(gone).cameras[0], 0)
    missing.unlink()
    assert main(["enroll", "gamer", "--player", "p3", "--captures", str(gone), "--k", k,
                 "--work", str(tmp_path / "w2")] + small) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "Traceback" not in err
    assert main(["enroll", "gamer", "--player", "p3", "--synthetic", "--fine-tune", "browser", "--k", k,
                 "--work", str(tmp_path / "w3")] + small) == 2
    assert "--http" in capsys.readouterr().err
