"""Gamer-database pieces: imitation style, triangulation, the two-camera frontal texture blend."""

from __future__ import annotations

import numpy as np
import pytest

from enroll.database import frontal_camera
from enroll.gamer import (
    Localised,
    StereoCapture,
    blend_frontal,
    blend_texture,
    from_files,
    frontal_reference,
    gamer_style,
    imitate,
    pts_path,
    triangulate,
    write_landmark_files,
)
from facecast.aam.template import generic_face_template
from facecast.errors import UsageError
from facecast.gl.render import Light, render
from facecast.mesh import Mesh
from facecast.studio.rig import paper_rig, stereo_pair


def test_imitation_is_seeded_scaled_and_clipped():
    style = gamer_style(np.random.default_rng(1), 6)
    w = np.array([[0.0, 0.5, 1.0, 0.2, 0.0, 0.9]] * 3)
    a = imitate(style, w, np.random.default_rng(2))
    b = imitate(style, w, np.random.default_rng(2))
    c = imitate(style, w, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.min() >= 0.0 and a.max() <= 1.0
    np.testing.assert_array_equal(a[:, [0, 4]], 0.0)  # what is not asked for stays off
    quiet = imitate(gamer_style(np.random.default_rng(1), 6, noise=0.0), w, np.random.default_rng(2))
    np.testing.assert_allclose(quiet, np.clip(w * style.scale, 0, 1))


def test_triangulation_recovers_points_in_two_and_three_views():
    rng = np.random.default_rng(4)
    X = rng.normal(0.0, 0.05, (68, 3))
    rig = paper_rig()
    for cams in (stereo_pair(rig).cameras, rig.cameras):
        lm = np.stack([c.project(X)[0] for c in cams])
        np.testing.assert_allclose(triangulate(lm, cams), X, atol=1e-7)
    with pytest.raises(UsageError):
        triangulate(lm[:1], rig.cameras[:1])


def _textured_plane_face():
    """A flat face: the template's x, y at z = 0.05, on a textured quad behind... (the quad is the face)."""
    t = generic_face_template()
    lm = np.column_stack([t[:, 0], t[:, 1], np.full(68, 0.05)])
    n = 40
    ys, xs = np.mgrid[0:n, 0:n] / (n - 1)
    v = np.column_stack([(xs.ravel() - 0.5) * 0.2, (0.5 - ys.ravel()) * 0.24, np.full(n * n, 0.05)])
    faces = []
    for r in range(n - 1):
        for c in range(n - 1):
            a = r * n + c
            faces += [(a, a + n, a + 1), (a + 1, a + n, a + n + 1)]
    uv = np.column_stack([xs.ravel(), 1.0 - ys.ravel()])
    yy, xx = np.mgrid[0:256, 0:256]
    tex = (128 + 80 * np.sin(xx / 9.0) * np.cos(yy / 13.0)).astype(np.uint8)
    mesh = Mesh(vertices=v, faces=np.asarray(faces), uv=uv, texture=np.repeat(tex[..., None], 3, axis=2))
    return mesh, lm


def test_frontal_blend_matches_a_frontal_render():
    mesh, lm = _textured_plane_face()
    light = Light(direction=(0, 0, 1), intensity=0.0, ambient=1.0, specular=0.0)
    cams = stereo_pair(paper_rig()).cameras
    images = tuple(render(mesh, c, light).rgb for c in cams)
    lm2 = np.stack([c.project(lm)[0] for c in cams])
    cap = StereoCapture(images=images, cameras=cams)
    ref = frontal_reference(lm, 128)
    img, front = blend_frontal(cap, lm, lm2, ref)
    front_cam = frontal_camera(lm, 128)
    np.testing.assert_allclose(front, front_cam.project(lm)[0])
    want = render(mesh, front_cam, light).rgb[..., 1].astype(float)
    inner = ref.mask
    assert inner.sum() > 2000
    err = np.abs(img[inner].astype(float) - want[inner])
    # Both cameras see the plane obliquely (12.5 degrees): resampling costs about a grey level.
    assert np.median(err) < 2.0 and np.mean(err) < 3.0, (np.median(err), np.mean(err))
    # A wrong correspondence (landmarks shifted by 4 px in one camera) is clearly worse.
    bad, _ = blend_frontal(cap, lm, lm2 + [[[4.0, 0.0]], [[0.0, 0.0]]], ref)
    assert np.mean(np.abs(bad[inner].astype(float) - want[inner])) > np.mean(err) + 3.0


def test_blend_ignores_a_camera_that_sees_the_face_from_behind():
    from facecast.geometry import rot_y

    mesh, lm = _textured_plane_face()
    R = rot_y(np.radians(-80.0))  # turned towards the left camera, past edge-on for the right one
    mesh, lm = mesh.transformed(R, np.zeros(3)), lm @ R.T
    light = Light(direction=(0, 0, 1), intensity=0.0, ambient=1.0, specular=0.0)
    cams = stereo_pair(paper_rig()).cameras
    images = [render(mesh, c, light).rgb for c in cams]
    lm2 = np.stack([c.project(lm)[0] for c in cams])
    ref = frontal_reference(lm @ rot_y(np.radians(80.0)).T, 96)
    both = blend_texture(StereoCapture(images=tuple(images), cameras=cams), lm, lm2, ref)
    images[1] = np.full_like(images[1], 255)
    left_only = blend_texture(StereoCapture(images=tuple(images), cameras=cams), lm, lm2, ref)
    np.testing.assert_allclose(both, left_only, atol=1e-3)
    assert both.std() > 10.0


def test_landmark_files_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    cams = stereo_pair(paper_rig()).cameras
    X = rng.normal(0.0, 0.05, (68, 3))
    lm = np.stack([c.project(X)[0] for c in cams])
    cap = StereoCapture(images=tuple(np.zeros((240, 320, 3), np.uint8) for _ in cams), cameras=cams)
    write_landmark_files(tmp_path, 3, cap, Localised(landmarks2d=lm, world=X, source="fit"))
    assert pts_path(tmp_path, 3, cams[0], 0).is_file()
    assert pts_path(tmp_path, 3, cams[0], 0).with_suffix(".png").is_file()
    back = from_files(tmp_path, 3, cap)
    np.testing.assert_allclose(back.landmarks2d, lm, atol=1e-3)
    np.testing.assert_allclose(back.world, X, atol=2e-4)
    assert back.source == "files"


def test_gamer_model_caps_modes_and_weighs_the_shape(small_enrolment):
    """The gamer model weighs the shape SHAPE_WEIGHT times AAM.build's balance; a cap keeps the strongest
    modes, whose parameters are the uncapped model's first ones."""
    from enroll.gamer import SHAPE_WEIGHT, cap_modes

    gdb = small_enrolment.enrolment.database
    model = gdb.model
    balanced = np.sqrt(model.texture_pca.variances.sum() / model.shape_pca.variances.sum()) * SHAPE_WEIGHT
    np.testing.assert_allclose(model.Ws, balanced, rtol=1e-9)
    capped = cap_modes(model, 3)
    assert capped.n_params == 3 and cap_modes(model, 99) is model
    cap, loc = small_enrolment.enrolment.captures[0], small_enrolment.enrolment.located[0]
    from enroll.gamer import gamer_params

    # the plain projection of the capped model is the first parameters of the whole one's
    np.testing.assert_allclose(gamer_params(capped, cap, loc, 1.0), gamer_params(model, cap, loc, 1.0)[:3],
                               atol=1e-9)
    with pytest.raises(UsageError):
        cap_modes(model, 0)


def _sample(model, C):
    """The model's own shape (aligned) and texture of parameters C."""
    return model.shape(C), model.texture(C)


def test_appearance_params_weigh_the_shape(small_enrolment):
    """Emphasis 1 is the plain projection; any emphasis recovers the parameters of a sample the model
    itself made; and when the texture carries something the model's modes do not tie to the shape, the
    weighed parameters keep the sample's shape where the plain projection moves it."""
    from enroll.gamer import SHAPE_EMPHASIS, appearance_params

    gdb = small_enrolment.enrolment.database
    model = gdb.model
    cap, loc = small_enrolment.enrolment.captures[1], small_enrolment.enrolment.located[1]
    aligned, _ = model.align_shape(loc.world)
    raw = blend_texture(cap, loc.world, loc.landmarks2d, model.ref)
    tex = model.normalise_texture(raw.astype(np.float32))
    np.testing.assert_array_equal(appearance_params(model, aligned, tex, 1.0), model.params(aligned, tex))
    rng = np.random.default_rng(2)
    C0 = rng.normal(0.0, 1.0, model.n_params) * model.c_std
    shape, texture = _sample(model, C0)
    for lam in (1.0, 10.0, SHAPE_EMPHASIS):
        np.testing.assert_allclose(appearance_params(model, shape, texture, lam), C0,
                                   atol=1e-6 * np.abs(C0).max())
    # a texture change in the texture model's own modes, but not the one the sample's shape goes with
    b_g = model.texture_pca.project(texture) + 2.0 * model.texture_pca.std * rng.choice([-1.0, 1.0],
                                                                                        model.n_texture)
    odd = model.texture_pca.reconstruct(b_g).astype(np.float32)
    drift = {lam: float(np.linalg.norm(model.shape(appearance_params(model, shape, odd, lam)) - shape))
             for lam in (1.0, SHAPE_EMPHASIS)}
    assert drift[1.0] > 0.0 and drift[SHAPE_EMPHASIS] < 0.1 * drift[1.0]
    # batches, and bad emphasis
    got = appearance_params(model, np.stack([shape, shape]), np.stack([texture, odd]), SHAPE_EMPHASIS)
    np.testing.assert_allclose(got[1], appearance_params(model, shape, odd, SHAPE_EMPHASIS), atol=1e-12)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(UsageError):
            appearance_params(model, shape, texture, bad)


def test_recentre_moves_the_parameters_origin_only(small_enrolment):
    from enroll.gamer import gamer_params, recentre

    enr = small_enrolment.enrolment
    model = enr.database.model
    u = np.random.default_rng(5).normal(0.0, 1.0, model.n_params) * model.c_std
    moved = recentre(model, u)
    cap, loc = enr.captures[2], enr.located[2]
    for lam in (1.0, 300.0):
        np.testing.assert_allclose(gamer_params(moved, cap, loc, lam), gamer_params(model, cap, loc, lam) - u,
                                   atol=1e-9)
    C = gamer_params(model, cap, loc)
    np.testing.assert_allclose(moved.shape(C - u), model.shape(C), atol=1e-12)
    np.testing.assert_allclose(moved.texture(C - u), model.texture(C), atol=1e-5)
    assert not np.allclose(moved.shape(C), model.shape(C))  # the test can tell a shift from none
    with pytest.raises(UsageError):
        recentre(model, u[:-1])
