"""Landmark geometry helpers: closest points on triangles, frames, projections and visibility."""

import numpy as np
import pytest

from facecast.geometry import Camera, rot_y
from facecast.studio import landmarks as lmk
from facecast.studio.expressions import N_AUS
from facecast.studio.head import make_head, sample_identity


def test_closest_points_match_a_dense_reference():
    rng = np.random.default_rng(0)
    tri = rng.normal(size=(5, 3, 3))
    pts = rng.normal(size=(7, 3)) * 2.0
    closest, bary = lmk.closest_points_on_triangles(pts, tri)
    assert np.allclose(bary.sum(axis=-1), 1.0) and bary.min() >= -1e-12
    g = np.linspace(0, 1, 201)
    u, v = np.meshgrid(g, g)
    keep = (u + v) <= 1.0
    u, v = u[keep], v[keep]
    for t in range(len(tri)):
        a, b, c = tri[t]
        samples = (1 - u - v)[:, None] * a + u[:, None] * b + v[:, None] * c
        ref = np.min(np.linalg.norm(samples[None] - pts[:, None], axis=2), axis=1)
        got = np.linalg.norm(closest[:, t] - pts, axis=1)
        assert np.all(got <= ref + 1e-12)
        assert np.all(ref - got < 0.03)
    verts, faces = tri.reshape(-1, 3), np.arange(15).reshape(5, 3)
    f, b = lmk.bind_to_surface(closest[:, 2], verts, faces)
    assert np.allclose(lmk.surface_points(verts, faces, f, b), closest[:, 2])


def test_world_frame_and_projection():
    R = rot_y(0.3)
    p = np.array([[0.01, 0.02, 0.08]])
    w = lmk.to_world(p, R, np.array([0.0, 0.0, 0.1]), scale=2.0)
    assert np.allclose(w, 2.0 * p @ R.T + [0.0, 0.0, 0.1])
    cam = Camera.look_at((0, 0, 1.0), (0, 0, 0), 500.0, 200, 100)
    px, z = lmk.project(np.array([[0.0, 0.0, 0.0]]), cam)
    assert np.allclose(px, [[99.5, 49.5]]) and np.allclose(z, [1.0])


@pytest.fixture(scope="module")
def head():
    return make_head(sample_identity(np.random.default_rng(31)), density=0.6)


def _posed(head, yaw_deg):
    R = rot_y(np.deg2rad(yaw_deg))
    w = np.zeros(N_AUS)
    return head.mesh(w).transformed(R, np.zeros(3)), lmk.to_world(head.landmarks(w), R, np.zeros(3))


def test_visibility_flips_as_the_head_turns_past_profile(head):
    cam_c = np.array([0.0, 0.0, 0.6])
    for yaw, hidden, shown in ((0, (), tuple(range(17, 68))), (110, (16, 45, 26), (0,)),
                               (-110, (0, 36, 17), (16,)), (180, tuple(range(68)), ())):
        mesh, lm = _posed(head, yaw)
        vis = lmk.visibility_by_raycast(lm, cam_c, mesh.vertices, mesh.faces)
        assert not vis[list(hidden)].any(), (yaw, np.nonzero(vis[list(hidden)]))
        assert vis[list(shown)].all(), (yaw, np.nonzero(~vis[list(shown)]))


def test_depth_and_raycast_visibility_agree(head):
    from facecast.gl.render import render

    cam = Camera.look_at((0.0, 0.0, 0.6), (0.0, -0.02, 0.0), 900.0, 320, 320)
    for yaw in (0, 45, 95):
        mesh, lm = _posed(head, yaw)
        res = render(mesh, cam)
        px, z = cam.project(lm)
        by_depth = lmk.visibility_from_depth(px, z, res.depth)
        by_ray = lmk.visibility_by_raycast(lm, cam.center, mesh.vertices, mesh.faces)
        assert np.mean(by_depth == by_ray) > 0.9, yaw
