"""Batched drawing: tiles of one page look like single renders of the moved meshes; batched
normals equal the per-mesh ones; the grid drawer batches only avatars whose mesh is linear."""

import functools

import numpy as np
import pytest

from facecast.errors import RenderError
from facecast.geometry import Camera, euler_to_matrix
from facecast.gl.batch import Tile, TileRenderer, batch_normals
from facecast.gl.render import Light, render
from facecast.mesh import Mesh, vertex_normals
from facecast.studio.avatars import make_avatar

LIGHT = Light(direction=(0.3, 0.4, 1.0), specular=0.3)


@functools.cache
def _head_mesh():
    head = make_avatar("cartoon")
    w = np.zeros(head.au_deltas.shape[0])
    w[:3] = 0.6
    return Mesh(vertices=head.vertices(w), faces=head.faces, uv=head.uv, texture=head.texture)


def _camera(w, h, centre):
    return Camera.look_at(centre + np.array([0.0, 0.0, 0.8]), centre, 1.4 * h, w, h)


def test_batch_normals_equal_vertex_normals():
    rng = np.random.default_rng(0)
    mesh = _head_mesh()
    V = mesh.vertices[None] + rng.normal(0, 0.002, (3, *mesh.vertices.shape))
    N = batch_normals(V, mesh.faces)
    for v, n in zip(V, N, strict=True):
        assert np.allclose(n, vertex_normals(v, mesh.faces), atol=1e-5)


def test_tiles_look_like_single_renders_of_the_moved_meshes():
    mesh = _head_mesh()
    centre = np.array([0.0, float(mesh.vertices[:, 1].mean()), 0.0])
    cam = _camera(96, 72, centre)
    poses = [(euler_to_matrix(0.1, -0.3, 0.05), np.array([0.01, -0.02, 0.0]), 1.1),
             (euler_to_matrix(-0.2, 0.4, 0.0), np.array([-0.02, 0.0, 0.0]), 0.9)]
    tiles = TileRenderer(trilinear=True)
    assert tiles.resize((192, 144), background=(10, 20, 30))
    origins = [(0, 0), (96, 72)]
    top, rows = tiles.draw([Tile(mesh, cam, o, R, t, s) for o, (R, t, s) in zip(origins, poses, strict=True)],
                           LIGHT, (10, 20, 30))
    assert top == 0 and rows.shape == (144, 192, 3)
    for (x, y), (R, t, s) in zip(origins, poses, strict=True):
        want = render(mesh.transformed(R, t, scale=s), cam, LIGHT, (10, 20, 30)).rgb
        got = rows[y:y + 72, x:x + 96]
        diff = np.abs(got.astype(int) - want.astype(int)).max(axis=2)
        assert np.mean(diff > 3) < 0.01, np.mean(diff > 3)  # edge pixels may round differently
        assert np.mean(diff) < 0.5
        assert (want != [10, 20, 30]).any(axis=2).mean() > 0.05  # the head is in the tile
    page = tiles.read()
    assert np.array_equal(page[72:144, 0:96], np.full((72, 96, 3), (10, 20, 30), np.uint8))
    # a pass that draws one tile leaves the other as it was
    before = page[0:72, 0:96].copy()
    R, t, s = poses[0]
    top, rows = tiles.draw([Tile(mesh, cam, (96, 72), R, t, s)], LIGHT, (10, 20, 30))
    assert top == 72 and rows.shape == (72, 192, 3)
    assert np.array_equal(tiles.read()[0:72, 0:96], before)
    with pytest.raises(RenderError):
        tiles.draw([Tile(mesh, cam, (150, 0))], LIGHT)
    # sampling from the nearest mip level changes the picture by little
    fast = TileRenderer()
    fast.resize((96, 72))
    _, rows = fast.draw([Tile(mesh, cam, (0, 0), *poses[0])], LIGHT, (10, 20, 30))
    want = render(mesh.transformed(poses[0][0], poses[0][1], scale=poses[0][2]), cam, LIGHT, (10, 20, 30)).rgb
    assert np.abs(rows.astype(int) - want.astype(int)).mean() < 1.0


def test_grid_drawer_batches_linear_avatars_and_draws_others_as_they_are():
    from bench.stream import studio_avatar
    from services.renderer.draw import AvatarDrawer
    from services.renderer.grid import GridDrawer

    avatar = studio_avatar()
    n = avatar.vertex_map.n_params
    rng = np.random.default_rng(4)

    class Bent:
        """Not linear in C_A: its mesh bends with the square of the first parameter."""
        name = "bent"
        vertex_map = avatar.vertex_map

        def mesh(self, c):
            m = avatar.mesh(c)
            v = m.vertices + np.array([0.0, 0.0, 0.01]) * float(c[0]) ** 2
            return Mesh(vertices=v, faces=m.faces, uv=m.uv, texture=m.texture)

    bent = Bent()
    grid = GridDrawer(80, 60, lod_pixels=0, trilinear=True)
    single = AvatarDrawer(80, 60)
    items = [(f"p{i}", avatar if i % 2 else bent, rng.uniform(0, 1, n),
              np.array([0.05 * i, -0.1, 0.0, 0.0, 0.0, 1.0])) for i in range(5)]
    got = grid.draw_players(items)
    assert set(got) == {f"p{i}" for i in range(5)}
    assert grid.page_size() == (4 * 80, 4 * 60)  # five players need the 4x4 page
    for player, av, c, pose in items:
        want = single.draw(av, c, pose)
        diff = np.abs(got[player].astype(int) - want.astype(int)).max(axis=2)
        assert np.mean(diff > 3) < 0.01, (player, np.mean(diff > 3))
    assert grid.batches(avatar) and not grid.batches(bent)
    # the coarser level of detail looks nearly the same at the tile's size
    coarse = GridDrawer(160, 120, lod_pixels=2.5).draw_players(items[1:2])["p1"]
    fine = GridDrawer(160, 120, lod_pixels=0).draw_players(items[1:2])["p1"]
    diff = np.abs(coarse.astype(int) - fine.astype(int)).max(axis=2)
    assert diff.mean() < 2.0 and np.mean(diff > 10) < 0.05, (diff.mean(), np.mean(diff > 10))
    assert len(set(grid.layout().values())) == 5
    grid.remove("p0")
    again = grid.draw_players([("p9", avatar, items[1][2], items[1][3])])
    assert grid.origin("p9") == (0, 0) and set(again) == {"p9"}


def test_cluster_lod_keeps_original_vertices_and_drops_collapsed_faces():
    from facecast.gl.batch import cluster_lod

    mesh = _head_mesh()
    keep, faces = cluster_lod(mesh.vertices, mesh.faces, mesh.uv, 0.0)
    assert np.array_equal(keep, np.arange(len(mesh.vertices))) and np.array_equal(faces, mesh.faces)
    keep, faces = cluster_lod(mesh.vertices, mesh.faces, mesh.uv, 0.01, uv_cell=0.1)
    assert 0 < len(keep) < len(mesh.vertices) and 0 < len(faces) < len(mesh.faces)
    assert len(np.unique(keep)) == len(keep) and faces.min() >= 0 and faces.max() < len(keep)
    assert np.all((faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2]))
    # every original vertex lies within one cell (per axis) of a kept one
    v, k = mesh.vertices, mesh.vertices[keep]
    nearest = np.abs(v[:, None, :] - k[None, :, :]).max(axis=2).min(axis=1)
    assert nearest.max() <= 0.01 + 1e-6
