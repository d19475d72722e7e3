"""Scenes and views: determinism, landmarks on the rendered surface, visibility past profile."""

import numpy as np
import pytest

from facecast.errors import UsageError
from facecast.geometry import euler_to_matrix
from facecast.gl.render import Light, render
from facecast.mesh import Mesh
from facecast.studio.rig import paper_rig
from facecast.studio.scene import (
    BACKGROUNDS,
    Scene,
    background_image,
    landmark_visibility,
    render_view,
    sample_scene,
)


class EllipsoidHead:
    """A stand-in head: an ellipsoid with 68 surface points, the jaw line on its sides.

    Weight 0 ("jaw open") pushes the lower points down, so expressions change the landmarks.
    """

    axes = np.array([0.075, 0.1, 0.09])

    def __init__(self, n: int = 40):
        el = np.linspace(-np.pi / 2, np.pi / 2, n)
        az = np.linspace(-np.pi, np.pi, 2 * n)
        E, A = np.meshgrid(el, az, indexing="ij")
        self._dirs = np.stack([np.cos(E) * np.sin(A), np.sin(E), np.cos(E) * np.cos(A)], -1).reshape(-1, 3)
        m = 2 * n
        faces = []
        for i in range(n - 1):
            for j in range(m - 1):
                a, b, c, d = i * m + j, i * m + j + 1, (i + 1) * m + j, (i + 1) * m + j + 1
                faces += [[a, b, c], [b, d, c]]
        self.faces = np.array(faces, dtype=np.int32)
        self.uv = np.stack([(A.ravel() + np.pi) / (2 * np.pi), (E.ravel() + np.pi / 2) / np.pi], 1)
        tex = np.zeros((32, 32, 3), np.uint8)
        tex[..., 0] = np.linspace(80, 230, 32)[:, None]
        tex[..., 1] = 150
        tex[..., 2] = np.linspace(60, 200, 32)[None, :]
        self.texture = tex
        # Landmarks are mesh vertices, so they lie exactly on the drawn surface.
        rng = np.random.default_rng(7)
        grid = np.arange(len(self._dirs)).reshape(n, m)
        jaw = [grid[n // 2 - 6 + abs(k - 8) // 2, int(m / 2 + (k - 8) * m / 40)] for k in range(17)]
        front = [grid[rng.integers(n // 4, 3 * n // 4), rng.integers(m / 2 - m / 10, m / 2 + m / 10)]
                 for _ in range(51)]
        self.landmark_ids = np.array(jaw + front)

    def vertices(self, weights):
        v = self._dirs * self.axes
        drop = float(np.asarray(weights)[0]) * 0.02 * np.clip(-v[:, 1] / 0.1, 0, 1)
        return v - np.outer(drop, [0.0, 1.0, 0.0])

    def mesh(self, weights):
        return Mesh(vertices=self.vertices(weights), faces=self.faces, uv=self.uv, texture=self.texture)

    def landmarks(self, weights):
        return self.vertices(weights)[self.landmark_ids]


HEAD = EllipsoidHead()
WEIGHTS = np.zeros(16)


def _view(yaw_deg=0.0, seed=0, background="cluttered", camera="centre", weights=WEIGHTS):
    rng = np.random.default_rng(seed)
    scene = sample_scene(rng, background)
    R = euler_to_matrix(0.0, np.radians(yaw_deg), 0.0)
    return render_view(HEAD, weights, R, np.zeros(3), paper_rig().camera(camera), scene, rng)


def test_same_seed_same_pixels_other_seed_differs():
    a, b, c = _view(seed=5), _view(seed=5), _view(seed=6)
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.landmarks2d, b.landmarks2d) and np.array_equal(a.visibility, b.visibility)
    assert not np.array_equal(a.image, c.image)


def test_landmarks_project_onto_the_rendered_surface_at_the_buffered_depth():
    for yaw in (0.0, 30.0):
        v = _view(yaw)
        cam = v.camera
        assert v.image.shape == (cam.height, cam.width, 3) and v.depth.shape == (cam.height, cam.width)
        px, z = cam.project(v.landmarks_world)
        assert np.allclose(px, v.landmarks2d)
        seen = np.flatnonzero(v.visibility)
        assert len(seen) > 40
        iu, iv = np.rint(px[seen]).astype(int).T
        assert np.all(np.isfinite(v.depth[iv, iu]))
        # Depth interpolated between the four pixel centres around the landmark: the surface is
        # smooth there, so it matches the landmark's own camera z to a fraction of a millimetre.
        u0, v0 = np.floor(px[seen]).astype(int).T
        fu, fv = px[seen, 0] - u0, px[seen, 1] - v0
        quad = np.stack([v.depth[v0, u0], v.depth[v0, u0 + 1], v.depth[v0 + 1, u0], v.depth[v0 + 1, u0 + 1]])
        inner = np.all(np.isfinite(quad), axis=0)
        assert inner.sum() >= len(seen) - 4
        d = ((1 - fu) * (1 - fv) * quad[0] + fu * (1 - fv) * quad[1] + (1 - fu) * fv * quad[2]
             + fu * fv * quad[3])
        err = np.abs(d - z[seen])[inner]
        spread = np.ptp(quad, axis=0)[inner]  # large only where the surface turns away (silhouette)
        assert np.median(err) < 2e-4 and np.all(err < 1e-3 + 0.25 * spread)
        assert np.allclose(v.landmarks_world, v.landmarks_head @ euler_to_matrix(0, np.radians(yaw), 0).T)


def test_visibility_flips_as_the_head_turns_past_profile():
    x = HEAD.landmarks(WEIGHTS)[:, 0]
    left_side = np.flatnonzero(x > 0.05)   # subject's left cheek (+x)
    right_side = np.flatnonzero(x < -0.05)
    assert len(left_side) >= 3 and len(right_side) >= 3
    frontal = _view(0.0).visibility
    assert frontal[left_side].all() and frontal[right_side].all()
    # Positive yaw turns the face towards +x: the +x cheek swings away and is hidden past profile.
    past = _view(125.0).visibility
    assert not past[left_side].any() and past[right_side].all()
    other = _view(-125.0).visibility
    assert not other[right_side].any() and other[left_side].all()
    back = _view(180.0).visibility
    assert back[17:].sum() == 0


def test_expression_weights_move_landmarks():
    w = WEIGHTS.copy()
    w[0] = 1.0
    a, b = _view(0.0), _view(0.0, weights=w)
    assert np.array_equal(b.landmarks_head, HEAD.landmarks(w))
    assert np.abs(a.landmarks_head - b.landmarks_head).max() > 0.005
    assert not np.array_equal(a.image, b.image)


def test_visibility_rejects_points_outside_the_image_or_behind_a_nearer_surface():
    depth = np.full((10, 10), np.inf, np.float32)
    depth[3:7, 3:7] = 1.0
    px = np.array([[5.0, 5.0], [5.0, 5.0], [-3.0, 5.0], [5.0, 12.0], [0.0, 0.0], [5.0, 5.0]])
    z = np.array([1.002, 1.2, 1.0, 1.0, 3.0, -1.0])
    assert landmark_visibility(px, z, depth).tolist() == [True, False, False, False, True, False]


def test_noise_free_view_equals_a_plain_render():
    cam = paper_rig().camera("centre")
    scene = Scene(light=Light(), background="plain", colors=((10, 20, 30), (0, 0, 0)), noise_sigma=0.0)
    v = render_view(HEAD, WEIGHTS, np.eye(3), np.zeros(3), cam, scene, np.random.default_rng(0))
    plain = render(HEAD.mesh(WEIGHTS), cam, scene.light, background=(10, 20, 30))
    assert np.abs(v.image.astype(int) - plain.rgb.astype(int)).max() <= 1  # backdrop flicker only
    noisy = Scene(light=Light(), background="plain", colors=((10, 20, 30), (0, 0, 0)), noise_sigma=3.0)
    vn = render_view(HEAD, WEIGHTS, np.eye(3), np.zeros(3), cam, noisy, np.random.default_rng(0))
    diff = vn.image.astype(float) - v.image.astype(float)
    assert 2.5 < diff[plain.mask].std() < 3.5


def test_backgrounds():
    rng = np.random.default_rng(1)
    for kind in BACKGROUNDS:
        s = sample_scene(rng, kind)
        assert s.background == kind
        img = background_image(s, 64, 48)
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8
        assert np.array_equal(img, background_image(s, 64, 48))
        spread = img.reshape(-1, 3).std(axis=0).max()
        if kind == "plain":
            assert spread == 0
        elif kind == "cluttered":
            assert spread > 10
    kinds = {sample_scene(np.random.default_rng(s)).background for s in range(30)}
    assert kinds == set(BACKGROUNDS)
    assert sample_scene(np.random.default_rng(3)) == sample_scene(np.random.default_rng(3))
    with pytest.raises(UsageError):
        sample_scene(rng, "starfield")
    with pytest.raises(UsageError):
        Scene(noise_sigma=-1.0)


def _interpolated_depth(depth, px):
    """Bilinear depth at sub-pixel positions (n, 2), and whether all four neighbours were drawn."""
    u0, v0 = np.floor(px).astype(int).T
    fu, fv = px[:, 0] - u0, px[:, 1] - v0
    quad = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]])
    d = (1 - fu) * (1 - fv) * quad[0] + fu * (1 - fv) * quad[1] + (1 - fu) * fv * quad[2] + fu * fv * quad[3]
    return d, np.all(np.isfinite(quad), axis=0), np.ptp(quad, axis=0)


def test_real_head_landmarks_lie_on_the_rendered_surface_and_hide_past_profile():
    from facecast.studio import expressions, head
    from facecast.studio.datasets import head_pivot, pose_about_pivot

    model = head.make_head(head.sample_identity(np.random.default_rng(0)), density=0.4)
    w = np.zeros(len(expressions.ACTION_UNITS))
    pivot = head_pivot(model.landmarks(w))
    cam = paper_rig().camera("centre")
    scene = Scene()

    def view(yaw):
        R, t = pose_about_pivot(pivot, 0.0, np.radians(yaw), 0.0)
        return render_view(model, w, R, t, cam, scene, np.random.default_rng(0))

    front = view(0.0)
    assert front.visibility.mean() > 0.9
    px, z = cam.project(front.landmarks_world)
    seen = front.visibility
    d, inner, _ = _interpolated_depth(front.depth, px[seen])
    assert inner.sum() > 50 and np.median(np.abs(d - z[seen])[inner]) < 5e-4
    # Each seen landmark has the surface at its own depth among its four neighbouring pixel centres
    # (bilinear interpolation alone fails where a pixel looks past a lid or lip edge).
    u0, v0 = np.floor(px[seen]).astype(int).T
    quad = np.stack([front.depth[v0 + dv, u0 + du] for dv in (0, 1) for du in (0, 1)])
    assert np.all(np.min(np.abs(quad - z[seen]), axis=0) < 6e-3)  # the chin tip turns steeply away
    left_eye, right_eye = [42, 43, 44, 45, 46, 47], [36, 37, 38, 39, 40, 41]
    left_jaw, right_jaw = [11, 12, 13, 14, 15], [1, 2, 3, 4, 5]
    assert front.visibility[left_eye + right_eye + left_jaw + right_jaw].all()
    past = view(125.0)   # the +x side has turned away from the camera
    assert not past.visibility[left_eye + left_jaw].any() and past.visibility[right_jaw].all()
    other = view(-125.0)
    assert not other.visibility[right_eye + right_jaw].any() and other.visibility[left_jaw].all()
