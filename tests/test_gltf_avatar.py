"""Bring your own avatar end to end: a glTF avatar with ARKit-named morph targets, made in the test, is
enrolled, driven through the ATM and drawn; the built-in avatars export to .glb and come back the same;
saved avatar files old and new load."""

from __future__ import annotations

import json

import numpy as np
from gltf_build import GltfBuilder

from enroll.arkit import AU_TO_ARKIT
from enroll.avatar import AVATAR_FILE, enrol_head, load_avatar, save_avatar, studio_avatar
from enroll.database import STUDIO_LIGHT, frontal_camera
from enroll.enrolment import fit_atm
from enroll.gltf import import_avatar, read_gltf, read_mapping
from facecast.cli import main
from facecast.gl.render import render
from facecast.mesh import Mesh
from facecast.studio.expressions import ACTION_UNITS, au_index


def _arkit_cartoon(tmp_path):
    """The cartoon head re-made as a glTF file with ARKit-named morph targets (paired units split at the
    mid-line), no normals, 16-bit indices, an embedded PNG; its landmarks in a mapping file.
    Returns (glb path, mapping path, neutral (n, 3), {ARKit name: deltas (n, 3)})."""
    a = studio_avatar("cartoon")
    left = (np.asarray(a.neutral)[:, 0] > 0)[:, None]
    targets: dict[str, np.ndarray] = {}
    for unit, pairs in AU_TO_ARKIT.items():
        d = np.asarray(a.au_deltas[au_index(unit)])
        names = [name for name, _ in pairs]
        if len(names) == 1:
            targets.setdefault(names[0], d)
        elif names[0].endswith("Left") and names[1] == names[0].removesuffix("Left") + "Right":
            targets.setdefault(names[0], d * left)
            targets.setdefault(names[1], d * ~left)
    b = GltfBuilder()
    uv = np.asarray(a.uv, np.float32) * [1, -1] + [0, 1]  # glTF's v runs down the image
    prim = b.primitive(np.asarray(a.neutral, np.float32), np.asarray(a.faces), uv=uv,
                       targets=[targets[n].astype(np.float32) for n in targets],
                       material=b.material(b.image(np.asarray(a.texture))), index_dtype=np.uint16)
    b.node(mesh=b.mesh([prim], target_names=list(targets), name="Head"))
    path = b.write_glb(tmp_path / "byo.glb")
    faces = np.asarray(a.faces)
    lms = [{"vertices": faces[f].tolist(), "bary": w.tolist()}
           for f, w in zip(a.landmark_faces, a.landmark_bary, strict=True)]
    mp = tmp_path / "byo.json"
    mp.write_text(json.dumps({"landmarks": lms}))
    return path, mp, np.asarray(a.neutral, np.float32).astype(np.float64), {
        n: d.astype(np.float32).astype(np.float64) for n, d in targets.items()}


def _morph_weights(w: np.ndarray) -> dict[str, float]:
    """The documented unit -> ARKit table applied to unit weights (n_aus,)."""
    out: dict[str, float] = {}
    for unit, pairs in AU_TO_ARKIT.items():
        for name, k in pairs:
            out[name] = out.get(name, 0.0) + k * float(w[au_index(unit)])
    return out


def test_gltf_avatar_through_enrolment_atm_and_renderer_matches_its_morph_targets(small_enrolment, tmp_path):
    from services.renderer.draw import AvatarDrawer

    small = small_enrolment
    path, mp, neutral, targets = _arkit_cartoon(tmp_path)
    imported = import_avatar(path, "byo", read_mapping(mp))
    assert imported.realisation.missing == ()
    am = enrol_head(imported.head, "byo", small.keys, small.settings.avatar_variance, quiet=True,
                    source=path.name)
    save_avatar(am, tmp_path / "avatars" / "byo")
    am = load_avatar(tmp_path / "avatars" / "byo")  # what a renderer loads
    assert am.source == "byo.glb" and am.name == "byo"
    np.testing.assert_array_equal(am.texture, studio_avatar("cartoon").texture)

    CG = small.enrolment.database.C_G
    CA = fit_atm(CG, am.C_A).apply(CG)  # the gamer's key expressions through the ATM
    kept, offset = imported.kept, imported.offset
    d_eye = am.d_eye
    neutral_h = neutral[kept] + offset
    for i, w in enumerate(small.keys.weights):
        mw = _morph_weights(w)
        direct = (neutral + sum(mw.get(n, 0.0) * d for n, d in targets.items()))[kept] + offset
        drawn = am.mesh(CA[i])
        err = np.linalg.norm(drawn.vertices - direct, axis=1).mean() / d_eye
        moved = np.linalg.norm(direct - neutral_h, axis=1).max() / d_eye
        assert moved > 0.02, f"key {i} hardly moves the avatar"  # the comparison below means something
        assert err < 1e-3, f"key {i}: drawn mesh {err:.2e} D_eye from the morph targets applied directly"

        cam = frontal_camera(direct[np.argsort(direct[:, 2])[-400:]], 128, fill=0.5)
        got = render(drawn, cam, STUDIO_LIGHT).rgb.astype(int)
        want = render(Mesh(direct, am.faces, am.uv, am.texture), cam, STUDIO_LIGHT).rgb.astype(int)
        rest = render(Mesh(neutral_h, am.faces, am.uv, am.texture), cam, STUDIO_LIGHT).rgb.astype(int)
        diff, change = np.abs(got - want).mean(), np.abs(want - rest).mean()
        assert diff < 0.5 * change and diff < 1.0, (i, diff, change)

    # The service's drawer draws it with its own texture: the same parameters on a grey texture differ.
    drawer = AvatarDrawer(160, 120)
    img = drawer.draw(am, CA[1])
    grey = type(am)(**{**am.__dict__, "texture": np.full((4, 4, 3), 128, np.uint8)})
    assert np.abs(img.astype(int) - drawer.draw(grey, CA[1]).astype(int)).mean() > 5


def test_builtin_avatar_exports_to_glb_and_comes_back_the_same(tmp_path, capsys):
    out = tmp_path / "ogre.glb"
    assert main(["enroll", "avatar", "--avatar", "ogre", "--export-gltf", str(out)]) == 0
    assert "morph targets" in capsys.readouterr().out
    a = studio_avatar("ogre")
    scene = read_gltf(out)
    np.testing.assert_allclose(scene.vertices, a.neutral, atol=1e-6)
    np.testing.assert_array_equal(scene.faces, a.faces)
    np.testing.assert_allclose(scene.uv, a.uv, atol=1e-6)
    np.testing.assert_array_equal(scene.texture, a.texture)
    assert [t.name for t in scene.targets] == list(ACTION_UNITS)
    imported = import_avatar(out, "ogre2")  # landmarks from the file's facecast extras, units by name
    assert imported.realisation.missing == ()
    w = np.random.default_rng(3).uniform(0, 1, len(ACTION_UNITS))
    np.testing.assert_allclose(imported.head.vertices(w) - imported.offset, a.vertices(w)[imported.kept],
                               atol=1e-6)
    np.testing.assert_allclose(imported.head.landmarks(w) - imported.offset, a.landmarks(w), atol=1e-6)
    h = imported.head
    np.testing.assert_allclose(h.normals(h.neutral), a.normals(a.neutral)[imported.kept], atol=1e-4)
    capsys.readouterr()
    assert main(["enroll", "avatar", "--avatar", "ogre", "--export-gltf", str(tmp_path / "x.obj")]) != 0
    assert "name it something.glb" in capsys.readouterr().err


def test_enroll_avatar_from_gltf_then_gamer_by_name(tmp_path, gamer_actor, enrol_cache, capsys):
    path, mp, _, _ = _arkit_cartoon(tmp_path)
    small = ["--k", "6", "--hdb-frames", "40", "--cache", str(enrol_cache), "--avatars-dir",
             str(tmp_path / "avatars"), "--quiet"]
    assert main(["enroll", "avatar", "--gltf", str(path), "--map", str(mp)] + small) == 0
    out = capsys.readouterr().out
    assert "19 of 19 action units made" in out and "avatar 'byo' from byo.glb" in out
    am = load_avatar(tmp_path / "avatars" / "byo")
    assert am.k == 6
    assert main(["enroll", "gamer", "--player", "p1", "--synthetic", "--avatars", "byo", "--budget", "0",
                 "--follow-frames", "8",
                 "--profiles", str(tmp_path / "profiles"), "--work", str(tmp_path / "work")] + small) == 0
    from enroll.profile import load_profile

    p = load_profile(tmp_path / "profiles", "p1")
    assert p.avatar_ids == ("byo",) and p.atms["byo"].n_avatar == am.C_A.shape[1]
    capsys.readouterr()
    assert main(["enroll", "gamer", "--player", "p2", "--synthetic", "--avatars", "nosuch", "--budget", "0",
                 "--profiles", str(tmp_path / "profiles")] + small) != 0
    assert "unknown avatar(s) ['nosuch']" in capsys.readouterr().err


def test_avatar_files_without_the_new_fields_or_a_texture_still_load(small_enrolment, tmp_path):
    from facecast.aam import io

    am = small_enrolment.cartoon
    d = tmp_path / "cartoon"
    save_avatar(am, d)
    arrays, meta = io.load_arrays(d / AVATAR_FILE, "facecast-avatar")
    old = {k: v for k, v in arrays.items() if k not in ("texture", "uv")}
    io.save_arrays(d / AVATAR_FILE, old, {"name": meta["name"], "d_eye": meta["d_eye"]}, "facecast-avatar")
    back = load_avatar(d)
    assert back.source == "studio" and back.name == "cartoon"
    np.testing.assert_allclose(back.vertex_map.D, am.vertex_map.D)
    mesh = back.mesh(am.C_A[0])  # drawable: a plain skin colour over the whole mesh
    assert mesh.texture.shape[2] == 3 and mesh.uv.shape == (len(mesh.vertices), 2)
    assert render(mesh, frontal_camera(mesh.vertices, 64)).mask.any()


def test_an_avatar_without_landmarks_gets_them_from_a_face_localiser(tmp_path):
    from enroll.gltf import write_gltf
    from facecast.metrics import d_eye

    a = studio_avatar("cartoon")
    path = write_gltf(tmp_path / "bare.glb", a, "cartoon", landmarks=False)
    imported = import_avatar(path, "bare")  # MediaPipe (installed with the project) on a frontal picture
    truth = a.landmarks(np.zeros(len(ACTION_UNITS)))
    found = imported.head.landmarks(np.zeros(len(ACTION_UNITS))) - imported.offset
    err = np.linalg.norm(found - truth, axis=1) / d_eye(truth)
    assert err[17:].mean() < 0.15, err[17:].mean()  # brows, eyes, nose, mouth (the contour is a silhouette)
    assert np.abs(found[42:48, 0].mean() - truth[42:48, 0].mean()) < 0.1 * d_eye(truth)
