"""Off-screen rendering: projection agrees with Camera.project, metric depth, colours, EGL errors."""

import numpy as np
import pytest

from facecast.errors import RenderError
from facecast.geometry import Camera, euler_to_matrix
from facecast.gl import context as gl_context
from facecast.gl.render import Light, render
from facecast.mesh import Mesh


def _camera() -> Camera:
    # Non-square pixels, off-centre principal point and a rotated, translated camera.
    K = np.array([[260.0, 0.0, 70.3], [0.0, 240.0, 52.8], [0.0, 0.0, 1.0]])
    R = euler_to_matrix(0.1, -0.2, 0.05)
    return Camera(K=K, R=R, t=np.array([0.02, -0.01, 0.6]), width=128, height=96, name="test")


def _quad(corners: np.ndarray, texture: np.ndarray) -> Mesh:
    uv = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    return Mesh(vertices=corners, faces=np.array([[0, 3, 2], [0, 2, 1]]), uv=uv, texture=texture)


def _plane_in_front(cam: Camera, half: float, z: float) -> np.ndarray:
    """Four world corners (tl, tr, br, bl as seen by the camera) of a square at camera depth z."""
    pc = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return (pc - cam.t) @ cam.R  # camera -> world


def _inside(px: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres inside a 2D triangle, and their distance to the nearest edge (pixels)."""
    d = []
    for k in range(3):
        a, b = tri[k], tri[(k + 1) % 3]
        e = b - a
        cross = e[0] * (px[:, 1] - a[1]) - e[1] * (px[:, 0] - a[0])
        d.append(cross / np.linalg.norm(e))
    d = np.stack(d)
    e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
    signed = np.sign(e1[0] * e2[1] - e1[1] * e2[0]) * d
    return np.all(signed > 0, axis=0), np.abs(d).min(axis=0)


def test_rasterised_pixels_match_camera_project():
    cam = _camera()
    rng = np.random.default_rng(3)
    tex = np.full((4, 4, 3), 200, np.uint8)
    for _ in range(3):
        # A random world triangle in front of the camera.
        ang = np.array([0.0, 2.1, 4.2]) + rng.uniform(-0.4, 0.4, 3)
        r = rng.uniform(0.04, 0.08, 3)
        centre = rng.uniform([-0.05, -0.04, 0.55], [0.05, 0.04, 0.7])
        pc = centre + np.column_stack([r * np.cos(ang), r * np.sin(ang), rng.uniform(-0.1, 0.1, 3)])
        world = (pc - cam.t) @ cam.R
        mesh = Mesh(vertices=world, faces=np.array([[0, 1, 2]]), uv=np.zeros((3, 2)), texture=tex)
        res = render(mesh, cam, Light(), background=(0, 0, 0))
        tri2d, _ = cam.project(world)
        vv, uu = np.mgrid[0:cam.height, 0:cam.width]
        px = np.column_stack([uu.ravel(), vv.ravel()]).astype(np.float64)
        inside, edge = _inside(px, tri2d)
        covered = res.mask.ravel()
        disagree = covered != inside
        assert inside.sum() > 20
        # Only pixel centres lying (numerically) on an edge may go either way.
        assert np.all(edge[disagree] < 0.02), edge[disagree]


def test_depth_is_metric_camera_z_of_the_surface():
    cam = _camera()
    # A tilted plane through known points; depth at each pixel = ray/plane intersection.
    pc = np.array([[-0.2, -0.2, 0.55], [0.2, -0.2, 0.65], [0.2, 0.2, 0.75], [-0.2, 0.2, 0.65]])
    world = (pc - cam.t) @ cam.R
    res = render(_quad(world, np.full((2, 2, 3), 90, np.uint8)), cam)
    n = np.cross(pc[1] - pc[0], pc[3] - pc[0])
    Kinv = np.linalg.inv(cam.K)
    for u, v in [(10, 10), (64, 48), (100, 80), (70, 20)]:
        ray = Kinv @ np.array([u, v, 1.0])
        s = n @ pc[0] / (n @ ray)
        z_expected = s * ray[2]
        assert res.depth[v, u] == pytest.approx(z_expected, abs=2e-5)
    # A known point: the plane's centre projects to a pixel whose depth is the centre's camera z.
    centre = world.mean(axis=0)
    (u, v), z = cam.project(centre)
    assert abs(u - round(u)) < 0.5 and res.depth[round(v), round(u)] == pytest.approx(z, abs=3e-3)


def test_empty_pixels_are_infinite_and_show_the_background():
    cam = _camera()
    corners = _plane_in_front(cam, 0.02, 0.6)
    bg = np.random.default_rng(0).integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8)
    res = render(_quad(corners, np.full((2, 2, 3), 255, np.uint8)), cam, background=bg)
    empty = ~res.mask
    assert empty.sum() > 0.8 * empty.size
    assert np.all(np.isinf(res.depth[empty]))
    assert np.array_equal(res.rgb[empty], bg[empty])
    plain = render([], cam, background=(10, 20, 30))
    assert np.all(plain.rgb == np.array([10, 20, 30], np.uint8)) and np.all(np.isinf(plain.depth))


def test_lambert_colour_and_texture_orientation():
    cam = Camera.look_at((0.0, 0.0, 0.6), (0.0, 0.0, 0.0), 200.0, 64, 64)
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:4] = (200, 100, 50)   # top rows
    tex[4:] = (40, 220, 120)   # bottom rows
    corners = np.array([[-0.1, 0.1, 0.0], [0.1, 0.1, 0.0], [0.1, -0.1, 0.0], [-0.1, -0.1, 0.0]])
    # Facing the camera; the light at 60 degrees from the normal: diffuse = cos 60 = 0.5.
    light = Light(direction=(np.sin(np.pi / 3), 0.0, np.cos(np.pi / 3)), intensity=0.6, ambient=0.3,
                  specular=0.0)
    res = render(_quad(corners, tex), cam, light)
    scale = 0.3 + 0.6 * 0.5
    top = res.rgb[12, 32].astype(float)
    bottom = res.rgb[52, 32].astype(float)
    assert np.allclose(top, np.array([200, 100, 50]) * scale, atol=1.5)
    assert np.allclose(bottom, np.array([40, 220, 120]) * scale, atol=1.5)


def test_nearer_mesh_occludes_and_rendering_is_deterministic():
    cam = Camera.look_at((0.0, 0.0, 0.6), (0.0, 0.0, 0.0), 200.0, 64, 48)
    big = np.array([[-0.2, 0.2, 0.0], [0.2, 0.2, 0.0], [0.2, -0.2, 0.0], [-0.2, -0.2, 0.0]])
    small = big * 0.25 + np.array([0.0, 0.0, 0.1])
    red = _quad(big, np.full((2, 2, 3), (255, 0, 0), np.uint8))
    blue = _quad(small, np.full((2, 2, 3), (0, 0, 255), np.uint8))
    res = render([blue, red], cam, Light(direction=(0, 0, 1), specular=0.0))
    assert res.rgb[24, 32, 2] > 200 and res.rgb[24, 32, 0] == 0
    assert res.depth[24, 32] == pytest.approx(0.5, abs=1e-5)
    assert res.rgb[3, 3, 0] > 200 and res.depth[3, 3] == pytest.approx(0.6, abs=1e-5)
    again = render([red, blue], cam, Light(direction=(0, 0, 1), specular=0.0))
    assert np.array_equal(res.rgb, again.rgb) and np.array_equal(res.depth, again.depth)


def test_missing_egl_is_a_clear_error(monkeypatch):
    import moderngl

    def no_egl(**_kw):
        raise Exception("libEGL.so.1: cannot open shared object file")

    monkeypatch.setattr(gl_context, "_context", None)
    monkeypatch.setattr(moderngl, "create_standalone_context", no_egl)
    with pytest.raises(RenderError) as exc:
        gl_context.get_context()
    msg = str(exc.value)
    assert "libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgbm1" in msg and "apt-get install" in msg


def test_bad_background_is_rejected():
    cam = Camera.look_at((0.0, 0.0, 0.6), (0.0, 0.0, 0.0), 200.0, 64, 48)
    with pytest.raises(RenderError):
        render([], cam, background=np.zeros((10, 10, 3), np.uint8))
