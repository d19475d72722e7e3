"""`facecast enroll avatar|gamer|show` end to end at small sizes."""

from __future__ import annotations

import numpy as np
import pytest

from enroll.avatar import load_avatar
from enroll.profile import load_profile
from facecast.cli import main
from facecast.net import free_port


@pytest.fixture
def dirs(tmp_path, gamer_actor, enrol_cache):
    # the run's enrolment cache: these commands' H-database is built once, then read back
    out = {name: tmp_path / name for name in ("avatars", "profiles", "objs", "work", "work2")}
    return {"cache": enrol_cache, **out}


def test_enroll_avatar_gamer_show(dirs, capsys):
    small = ["--k", "6", "--hdb-frames", "40", "--cache", str(dirs["cache"]), "--avatars-dir",
             str(dirs["avatars"]), "--quiet"]
    assert main(["enroll", "avatar", "--avatar", "cartoon", "--export-obj", str(dirs["objs"])] + small) == 0
    am = load_avatar(dirs["avatars"] / "cartoon")
    assert am.k == 6 and len(list(dirs["objs"].glob("key_*.obj"))) == 6
    out = capsys.readouterr().out
    assert "cartoon" in out and "wrote" in out

    assert main(["enroll", "gamer", "--player", "p1", "--synthetic", "--avatars", "cartoon", "--budget", "0",
                 "--follow-frames", "10",
                 "--profiles", str(dirs["profiles"]), "--work", str(dirs["work"])] + small) == 0
    out = capsys.readouterr().out
    assert out.count("key expression ") == 6
    assert "follow-along: 10 frames" in out
    assert len(list(dirs["work"].glob("avatar-key*.png"))) == 6
    assert len(list((dirs["work"] / "captures").glob("key*_cam-*.png"))) == 12
    assert (dirs["work"] / "captures" / "manifest.json").is_file()
    p = load_profile(dirs["profiles"], "p1")
    assert p.avatar_ids == ("cartoon",)
    assert p.atms["cartoon"].n_avatar == am.C_A.shape[1]
    assert p.model_hashes["avatar:cartoon"] and p.info["fine_tune"] == "truth"
    assert p.info["follow_frames"] == 10  # the ATM learnt from the follow-along too
    np.testing.assert_array_equal(p.to_wire().atm("cartoon"), p.atms["cartoon"].A0)

    assert main(["enroll", "show", "--player", "p1", "--profiles", str(dirs["profiles"])]) == 0
    shown = capsys.readouterr().out
    assert "player 'p1'" in shown and "avatar 'cartoon'" in shown and "least_squares" in shown


def test_enroll_gamer_shows_the_key_expressions_on_a_live_page(dirs, capsys, monkeypatch):
    import json
    import urllib.request

    from facecast.web import LiveView

    small = ["--k", "6", "--hdb-frames", "40", "--cache", str(dirs["cache"]), "--avatars-dir",
             str(dirs["avatars"]), "--quiet"]
    port = free_port()
    seen = []
    update = LiveView.update

    def update_then_look(self, name, *args, **kwargs):
        # after each update the live page is asked, while it is up, what it shows: no race with the run
        update(self, name, *args, **kwargs)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/status.json", timeout=30) as r:
            seen.append(json.loads(r.read())["players"].get("imitate", {}).get("updates", 0))

    monkeypatch.setattr(LiveView, "update", update_then_look)
    assert main(["enroll", "gamer", "--player", "p2", "--synthetic", "--avatars", "cartoon", "--budget",
                 "0", "--follow-frames", "0", "--profiles", str(dirs["profiles"]), "--work",
                 str(dirs["work2"]),
                 "--http", f"127.0.0.1:{port}"] + small) == 0
    assert f"key expressions shown on http://127.0.0.1:{port}/" in capsys.readouterr().out
    assert seen and max(seen) >= 1  # the page showed the key expression to imitate


def test_enroll_errors_are_one_line(dirs, capsys):
    assert main(["enroll", "show", "--player", "nobody", "--profiles", str(dirs["profiles"])]) == 2
    err = capsys.readouterr().err
    assert "no profile for player 'nobody'" in err and "Traceback" not in err
    assert main(["enroll", "avatar", "--avatar", "dragon", "--cache", str(dirs["cache"])]) == 2
    assert "unknown avatar 'dragon'" in capsys.readouterr().err
    assert main(["enroll", "gamer", "--player", "p2", "--cameras", "0,2", "--cache", str(dirs["cache"]),
                 "--k", "6", "--hdb-frames", "40", "--avatars", "cartoon", "--avatars-dir",
                 str(dirs["avatars"]), "--profiles", str(dirs["profiles"])]) == 2
    assert "--rig" in capsys.readouterr().err
    assert main(["enroll", "gamer", "--player", "p2", "--synthetic", "--follow-frames", "-1", "--cache",
                 str(dirs["cache"]), "--k", "6", "--hdb-frames", "40", "--avatars", "cartoon",
                 "--avatars-dir", str(dirs["avatars"]), "--profiles", str(dirs["profiles"])]) == 2
    assert "--follow-frames must be 0 (off) or more" in capsys.readouterr().err
