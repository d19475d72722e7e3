"""Reading glTF/VRM avatars: each odd case the reader handles, the files it refuses, and the mapping of
action units to morph targets. The files are written by hand (tests/gltf_build.py)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from gltf_build import GltfBuilder, head_like_landmarks, sphere

from enroll.arkit import ARKIT_52
from enroll.blendshapes import AU_TO_VRM0, AU_TO_VRM1, VRM0_PRESETS, VRM1_PRESETS, unit_alternatives
from enroll.gltf import (
    AvatarMapping,
    CompressedGltfError,
    GltfError,
    import_avatar,
    read_gltf,
    read_mapping,
    realise_units,
)
from facecast.errors import DataError, UsageError
from facecast.studio.expressions import ACTION_UNITS, au_index


def _tri_quad(z: float = 0.0):
    v = np.array([[0, 0, z], [1, 0, z], [1, 1, z], [0, 1, z]], np.float32)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def test_units_are_tried_by_own_name_then_arkit_then_vrm_presets():
    assert unit_alternatives("jaw_open") == [{"jaw_open": 1.0}, {"jawOpen": 1.0}, {"aa": 1.0}, {"a": 1.0}]
    assert unit_alternatives("nose_wrinkle") == [{"nose_wrinkle": 1.0},
                                                 {"noseSneerLeft": 1.0, "noseSneerRight": 1.0}]
    for unit in ACTION_UNITS:
        alts = unit_alternatives(unit)
        assert alts[0] == {unit: 1.0} and all(n in ARKIT_52 for n in alts[1])
    assert all(n in VRM1_PRESETS for alt in AU_TO_VRM1.values() for n in alt)
    assert all(n in VRM0_PRESETS for alt in AU_TO_VRM0.values() for n in alt)


def test_primitives_8_and_16_bit_indices_no_normals_sparse_target_and_a_data_uri(tmp_path):
    b = GltfBuilder()
    red = np.zeros((4, 4, 3), np.uint8)
    red[..., 0] = 255
    tex = b.image(red)
    v0, f0 = _tri_quad()
    v1, f1 = _tri_quad(0.5)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    d0 = np.zeros((4, 3), np.float32)
    d0[2] = (0, 0, 0.25)
    sp = b.sparse(4, [3], [[0.0, 0.1, 0.0]])
    prims = [b.primitive(v0, f0, uv=uv, targets=[d0], material=b.material(tex), index_dtype=np.uint16),
             b.primitive(v1, f1, uv=uv, targets=[sp], material=b.material(color=(0, 0, 1, 1)),
                         index_dtype=np.uint8)]
    b.node(mesh=b.mesh(prims, target_names=["jawOpen"]), translation=[0.0, 2.0, 0.0])
    scene = read_gltf(b.write_gltf(tmp_path / "a.gltf"))
    np.testing.assert_allclose(scene.vertices, np.concatenate([v0, v1]) + [0, 2, 0])
    np.testing.assert_array_equal(scene.faces, np.concatenate([f0, f1 + 4]))
    assert np.isnan(scene.normals).all()  # no NORMAL in the file: facecast computes them
    (t,) = scene.targets
    assert t.name == "jawOpen"
    expect = np.zeros((8, 3))
    expect[2] = (0, 0, 0.25)
    expect[7] = (0, 0.1, 0)
    np.testing.assert_allclose(t.deltas, expect, atol=1e-7)
    # Both materials share one atlas: each primitive's uv lands on its own colour.
    h, w = scene.texture.shape[:2]
    px = lambda uv: scene.texture[int((1 - uv[1]) * (h - 1)), int(uv[0] * (w - 1))]  # noqa: E731
    centre0, centre1 = scene.uv[:4].mean(axis=0), scene.uv[4:].mean(axis=0)
    assert tuple(px(centre0)) == (255, 0, 0) and tuple(px(centre1)) == (0, 0, 255)


def test_strided_attributes_strips_and_unindexed_triangles(tmp_path):
    b = GltfBuilder()
    v, _ = _tri_quad()
    strip = {"attributes": {"POSITION": b.accessor(v, stride_pad=8)}, "mode": 5}  # 8 bytes between vertices
    strip["indices"] = b.accessor(np.array([0, 1, 3, 2]), dtype=np.uint16)
    plain = b.primitive(v[:3])
    b.node(mesh=b.mesh([strip, plain]))
    scene = read_gltf(b.write_glb(tmp_path / "s.glb"))
    np.testing.assert_allclose(scene.vertices[:4], v)
    np.testing.assert_array_equal(scene.faces, [[0, 1, 3], [3, 1, 2], [4, 5, 6]])


def test_external_buffer_and_a_missing_one(tmp_path):
    b = GltfBuilder()
    v, f = _tri_quad()
    b.node(mesh=b.mesh([b.primitive(v, f)]))
    path = b.write_gltf(tmp_path / "ext.gltf", external=True)
    np.testing.assert_allclose(read_gltf(path).vertices, v)
    (tmp_path / "ext.bin").unlink()
    with pytest.raises(GltfError, match=r"ext\.bin.*next to"):
        read_gltf(path)


def test_skinned_mesh_is_posed_by_its_joints_and_its_own_node_transform_is_ignored(tmp_path):
    b = GltfBuilder()
    v, f = _tri_quad()
    d = np.zeros((4, 3), np.float32)
    d[:, 0] = 0.1
    joints = np.array([[0, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0]], np.uint8)
    weights = np.array([[1, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [0.5, 0.5, 0, 0]], np.float32)
    prim = b.primitive(v, f, targets=[d])
    prim["attributes"]["JOINTS_0"] = b.accessor(joints, dtype=np.uint8)
    prim["attributes"]["WEIGHTS_0"] = b.accessor(weights)
    # Joint 1 is turned 90 degrees about z and moved; joint 0 sits at the origin unmoved.
    j0 = b.node(root=True)
    j1 = b.node(root=False, rotation=[0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)], translation=[0, 0, 1])
    b.doc["nodes"][j0]["children"] = [j1]
    ibm = np.stack([np.eye(4), np.eye(4)]).transpose(0, 2, 1).reshape(2, 16)  # column-major
    b.doc["skins"] = [{"joints": [j0, j1], "inverseBindMatrices": b.accessor(ibm)}]
    b.node(mesh=b.mesh([prim], target_names=["jawOpen"]), skin=0, translation=[100.0, 0, 0])
    scene = read_gltf(b.write_glb(tmp_path / "skin.glb"))
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    M1 = lambda p: Rz @ p + [0, 0, 1]  # noqa: E731
    expect = np.array([v[0], M1(v[1]), M1(v[2]), 0.5 * v[3] + 0.5 * M1(v[3])])
    np.testing.assert_allclose(scene.vertices, expect, atol=1e-6)
    np.testing.assert_allclose(scene.targets[0].deltas[1], Rz @ d[1], atol=1e-6)


def _face_avatar(b: GltfBuilder, names, vrm_front: bool = False):
    """A sphere 'head' with one morph target per name (each moves a different band of vertices)."""
    v, f, uv = sphere()
    if vrm_front:
        v = v * [-1, 1, -1]  # VRM 0.x avatars look along -z
    targets = []
    for i, _ in enumerate(names):
        d = np.zeros_like(v)
        d[i::len(names), 1] = 0.01 * (i + 1)
        targets.append(d)
    b.node(mesh=b.mesh([b.primitive(v, f, uv=uv, targets=targets)], target_names=list(names), name="Face"))
    return v


def _mapping_with_landmarks(tmp_path, v, **extra):
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"landmarks": head_like_landmarks(v * [1, 1, 1]), **extra}))
    return path


def test_vrm_0_expression_names_and_its_minus_z_front(tmp_path):
    b = GltfBuilder()
    v = _face_avatar(b, ["Fcl_MTH_A", "Fcl_EYE_Close_L", "Fcl_ALL_Joy"], vrm_front=True)
    b.doc["extensionsUsed"] = ["VRM"]
    b.doc["extensions"] = {"VRM": {"blendShapeMaster": {"blendShapeGroups": [
        {"name": "A", "presetName": "a", "binds": [{"mesh": 0, "index": 0, "weight": 100}]},
        {"name": "Blink_L", "presetName": "blink_l", "binds": [{"mesh": 0, "index": 1, "weight": 50}]},
        {"name": "Joy", "presetName": "joy", "binds": [{"mesh": 0, "index": 2, "weight": 100}]}]}}}
    path = b.write_glb(tmp_path / "av.vrm")
    scene = read_gltf(path)
    assert scene.vrm == "0.x" and set(scene.expressions) >= {"a", "blink_l", "joy", "A", "Blink_L"}
    lm = (v * [-1, 1, -1])  # landmarks are picked on the face as it looks towards -z
    mp = tmp_path / "map.json"
    mp.write_text(json.dumps({"landmarks": [int(i) for i in head_like_landmarks(lm)]}))
    av = import_avatar(path, "vrm0", read_mapping(mp))
    M = av.realisation.matrix
    assert M[au_index("jaw_open"), 0] == 1.0
    assert M[au_index("eye_close_left"), 1] == 0.5  # the group's weight 50 (of 100)
    assert M[au_index("lip_corner_pull_left"), 2] == 0.5 and M[au_index("lip_corner_pull_right"), 2] == 0.5
    assert "brow_lower" in av.realisation.missing and "jaw_open" not in av.realisation.missing
    # Turned to look along +z: the head frame's nose (the file's -z pole) is in front.
    np.testing.assert_allclose(av.rotation, np.diag([-1.0, 1.0, -1.0]))
    assert av.head.landmarks(np.zeros(len(ACTION_UNITS)))[30, 2] > 0


def test_vrm_1_expression_names(tmp_path):
    b = GltfBuilder()
    v = _face_avatar(b, ["mouth_a", "eyeL", "frown"])
    b.doc["extensionsUsed"] = ["VRMC_vrm"]
    b.doc["extensions"] = {"VRMC_vrm": {"specVersion": "1.0", "expressions": {
        "preset": {"aa": {"morphTargetBinds": [{"node": 0, "index": 0, "weight": 1.0}]},
                   "blinkLeft": {"morphTargetBinds": [{"node": 0, "index": 1, "weight": 1.0}]},
                   "angry": {"morphTargetBinds": [{"node": 0, "index": 2, "weight": 0.8}]}}}}}
    mp = read_mapping(_mapping_with_landmarks(tmp_path, v))
    av = import_avatar(b.write_glb(tmp_path / "v1.vrm"), "vrm1", mp)
    assert av.scene.vrm == "1.0"
    M = av.realisation.matrix
    assert M[au_index("jaw_open"), 0] == 1.0 and M[au_index("eye_close_left"), 1] == 1.0
    assert M[au_index("brow_lower"), 2] == pytest.approx(0.8)
    np.testing.assert_allclose(av.rotation, np.eye(3))


def test_arkit_names_match_without_case_separators_or_prefix(tmp_path):
    b = GltfBuilder()
    v = _face_avatar(b, ["blendShape1.JawOpen", "eye_blink_left", "browInnerUp"])
    mp = read_mapping(_mapping_with_landmarks(tmp_path, v))
    av = import_avatar(b.write_glb(tmp_path / "k.glb"), "k", mp)
    M = av.realisation.matrix
    assert M[au_index("jaw_open"), 0] == 1.0 and M[au_index("eye_close_left"), 1] == 1.0
    assert M[au_index("brow_raise_left"), 2] == 0.0  # needs browOuterUpLeft too: not made
    assert M[au_index("inner_brow_raise"), 2] == 1.0
    # A unit drives its morph targets linearly: the head's unit deltas are the target deltas.
    w = np.zeros(len(ACTION_UNITS))
    w[au_index("jaw_open")] = 0.7
    np.testing.assert_allclose(av.head.vertices(w), av.morph_vertices(0.7 * np.eye(3)[0]))


def test_a_user_mapping_file_makes_units_from_any_morph_target(tmp_path):
    b = GltfBuilder()
    v = _face_avatar(b, ["MouthWide", "Squint"])
    path = b.write_glb(tmp_path / "u.glb")
    mp = _mapping_with_landmarks(tmp_path, v, units={"jaw_open": {"MouthWide": 0.5, "Squint": 0.25},
                                                     "cheek_raise": {"Squint": 1.0}})
    av = import_avatar(path, "u", read_mapping(mp))
    M = av.realisation.matrix
    np.testing.assert_allclose(M[au_index("jaw_open")], [0.5, 0.25])
    np.testing.assert_allclose(M[au_index("cheek_raise")], [0.0, 1.0])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"units": {"jaw_open": {"NoSuchShape": 1.0}}}))
    with pytest.raises(DataError, match="NoSuchShape.*it has: MouthWide, Squint"):
        realise_units(av.scene, read_mapping(bad))
    bad.write_text(json.dumps({"units": {"smile_big": {"MouthWide": 1.0}}}))
    with pytest.raises(DataError, match="unknown action unit 'smile_big'"):
        read_mapping(bad)
    bad.write_text(json.dumps({"landmarks": [1, 2, 3]}))
    with pytest.raises(DataError, match="68 iBUG"):
        read_mapping(bad)


def test_no_usable_morph_targets_says_which_expressions_cannot_be_made(tmp_path):
    b = GltfBuilder()
    v = _face_avatar(b, ["Key 1", "Key 2"])
    mp = read_mapping(_mapping_with_landmarks(tmp_path, v))
    with pytest.raises(DataError) as err:
        import_avatar(b.write_glb(tmp_path / "n.glb"), "n", mp)
    msg = str(err.value)
    assert "none of the expressions can be made" in msg and "Key 1, Key 2" in msg
    assert all(u in msg for u in ACTION_UNITS) and "--map" in msg
    # Named right but moving nothing is no better.
    z = GltfBuilder()
    v, f, uv = sphere()
    z.node(mesh=z.mesh([z.primitive(v, f, uv=uv, targets=[np.zeros_like(v)])], target_names=["jawOpen"]))
    with pytest.raises(DataError, match="none of the expressions can be made.*jawOpen"):
        import_avatar(z.write_glb(tmp_path / "z.glb"), "z", mp)


def test_missing_landmarks_and_a_face_looking_the_wrong_way(tmp_path):
    b = GltfBuilder()
    v = _face_avatar(b, ["jawOpen"])
    path = b.write_glb(tmp_path / "l.glb")
    class Blind:  # a localiser that finds no face on the avatar's picture
        name = "blind"

        def locate(self, image):
            assert image.shape == (512, 512, 3)
            return []

    with pytest.raises(DataError, match="no face was found.*68 iBUG face landmarks.*--map"):
        import_avatar(path, "l", localiser=Blind())
    back = tmp_path / "back.json"
    back.write_text(json.dumps({"landmarks": head_like_landmarks(v), "front": "-z"}))
    with pytest.raises(DataError, match='does not look towards -z.*"front"'):
        import_avatar(path, "l", read_mapping(back))


@pytest.mark.parametrize("ext", ["KHR_draco_mesh_compression", "EXT_meshopt_compression",
                                 "KHR_texture_basisu"])
def test_compressed_files_are_refused(tmp_path, ext):
    b = GltfBuilder()
    v, f = _tri_quad()
    b.node(mesh=b.mesh([b.primitive(v, f)]))
    b.doc["extensionsUsed"] = [ext]
    b.doc["extensionsRequired"] = [ext]
    what = {"KHR_draco_mesh_compression": "Draco", "EXT_meshopt_compression": "meshopt",
            "KHR_texture_basisu": "KTX2"}[ext]
    with pytest.raises(CompressedGltfError, match=f"uses {what}.*export it again without compression"):
        read_gltf(b.write_glb(tmp_path / "c.glb"))


def test_a_ktx2_image_is_refused_even_unflagged(tmp_path):
    b = GltfBuilder()
    v, f = _tri_quad()
    tex = b.image(np.zeros((2, 2, 3), np.uint8))
    b.doc["images"][0]["mimeType"] = "image/ktx2"
    b.node(mesh=b.mesh([b.primitive(v, f, uv=v[:, :2], material=b.material(tex))]))
    with pytest.raises(CompressedGltfError, match="KTX2.*PNG or JPEG"):
        read_gltf(b.write_glb(tmp_path / "k.glb"))


def test_bad_files_give_our_errors(tmp_path):
    with pytest.raises(UsageError, match="does not exist"):
        read_gltf(tmp_path / "nope.glb")
    (tmp_path / "junk.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    with pytest.raises(GltfError, match="not a readable glTF"):
        read_gltf(tmp_path / "junk.glb")
    (tmp_path / "text.gltf").write_text("{ not json")
    with pytest.raises(GltfError, match="not a readable glTF"):
        read_gltf(tmp_path / "text.gltf")
    b = GltfBuilder()
    v, f = _tri_quad()
    b.node(mesh=b.mesh([b.primitive(v, f)]))
    b.doc["accessors"][0]["count"] = 400  # runs past its buffer view
    with pytest.raises(GltfError, match="accessor needs"):
        read_gltf(b.write_glb(tmp_path / "long.glb"))
    good = GltfBuilder()
    good.node(mesh=good.mesh([good.primitive(v, f)]))
    data = good.write_glb(tmp_path / "cut.glb").read_bytes()
    (tmp_path / "cut.glb").write_bytes(data[: len(data) - 20])
    with pytest.raises(GltfError):
        read_gltf(tmp_path / "cut.glb")
    with pytest.raises(GltfError, match="no triangle meshes"):
        empty = GltfBuilder()
        empty.node()
        read_gltf(empty.write_glb(tmp_path / "empty.glb"))


def test_the_cli_prints_one_line_for_a_bad_avatar_file(tmp_path, capsys):
    from facecast.cli import main

    (tmp_path / "junk.vrm").write_bytes(b"nothing like glTF")
    assert main(["enroll", "avatar", "--gltf", str(tmp_path / "junk.vrm"), "--quiet"]) != 0
    err = capsys.readouterr().err
    assert "junk.vrm" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(["enroll", "avatar", "--gltf", str(tmp_path / "a.fbx")]) != 0
    assert "--gltf takes a .glb, .gltf, .vrm file" in capsys.readouterr().err


def test_mapping_defaults():
    m = read_mapping(None)
    assert m == AvatarMapping() and m.units == {} and m.landmarks is None


def test_transparent_triangles_of_a_mask_material_are_left_out(tmp_path):
    b = GltfBuilder()
    v, f = _tri_quad()
    rgba = np.full((8, 8, 4), 255, np.uint8)
    rgba[:, :, 3] = 0  # all clear ...
    rgba[4:, 4:, 3] = 255  # ... but the lower right quarter, under the first triangle's centre
    b.image(np.zeros((8, 8, 3), np.uint8))
    ok, png = cv2.imencode(".png", rgba)
    b.doc["images"][0]["bufferView"] = b.view(png.tobytes())
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)  # glTF uv: v down the image
    m = b.material(0)
    b.doc["materials"][m].update(alphaMode="MASK", alphaCutoff=0.5)
    b.node(mesh=b.mesh([b.primitive(v, f, uv=uv, material=m)]))
    scene = read_gltf(b.write_glb(tmp_path / "mask.glb"))
    np.testing.assert_array_equal(scene.faces, [[0, 1, 2]])
    assert "1 of 2 triangles transparent" in scene.notes[0]
    b.doc["materials"][m]["alphaMode"] = "OPAQUE"
    assert len(read_gltf(b.write_glb(tmp_path / "opaque.glb")).faces) == 2
