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
    # the third head is moved half out of its tile, towards its neighbours: it must be cut at
    # its tile's edges as a single render is cut at the image's
    poses = [(euler_to_matrix(0.1, -0.3, 0.05), np.array([0.01, -0.02, 0.0]), 1.1),
             (euler_to_matrix(-0.2, 0.4, 0.0), np.array([-0.02, 0.0, 0.0]), 0.9),
             (euler_to_matrix(0.0, 0.2, 0.3), np.array([0.06, 0.04, 0.0]), 1.4)]
    tiles = TileRenderer(trilinear=True)
    assert tiles.resize((192, 144), background=(10, 20, 30))
    origins = [(0, 0), (96, 72), (96, 0)]
    got = tiles.draw([Tile(mesh, cam, o, R, t, s) for o, (R, t, s) in zip(origins, poses, strict=True)],
                     LIGHT, (10, 20, 30))
    assert [g.shape for g in got] == [(72, 96, 3)] * 3
    page = tiles.read()
    for (x, y), (R, t, s), picture in zip(origins, poses, got, strict=True):
        want = render(mesh.transformed(R, t, scale=s), cam, LIGHT, (10, 20, 30)).rgb
        assert np.array_equal(page[y:y + 72, x:x + 96], picture)
        diff = np.abs(picture.astype(int) - want.astype(int)).max(axis=2)
        assert np.mean(diff > 3) < 0.01, np.mean(diff > 3)  # edge pixels may round differently
        assert np.mean(diff) < 0.5
        assert (want != [10, 20, 30]).any(axis=2).mean() > 0.05  # the head is in the tile
    assert np.array_equal(page[72:144, 0:96], np.full((72, 96, 3), (10, 20, 30), np.uint8))
    # a pass that draws one tile leaves the others as they were
    before = page.copy()
    R, t, s = poses[0]
    again = tiles.draw([Tile(mesh, cam, (96, 72), R, t, s)], LIGHT, (10, 20, 30))
    page = tiles.read()
    assert np.array_equal(page[:72], before[:72]) and np.array_equal(page[72:, :96], before[72:, :96])
    assert np.array_equal(page[72:, 96:], again[0]) and not np.array_equal(again[0], before[72:, 96:])
    # many passes of one tile each: the page still shows every tile's last picture
    for k in range(12):
        R, t, s = poses[k % 3]
        (last,) = tiles.draw([Tile(mesh, cam, origins[k % 3], R, t, s)], LIGHT, (10, 20, 30))
    x, y = origins[11 % 3]
    assert np.array_equal(tiles.read()[y:y + 72, x:x + 96], last)
    with pytest.raises(RenderError):
        tiles.draw([Tile(mesh, cam, (150, 0))], LIGHT)
    # sampling from the nearest mip level changes the picture by little
    fast = TileRenderer()
    fast.resize((96, 72))
    (picture,) = fast.draw([Tile(mesh, cam, (0, 0), *poses[0])], LIGHT, (10, 20, 30))
    want = render(mesh.transformed(poses[0][0], poses[0][1], scale=poses[0][2]), cam, LIGHT, (10, 20, 30)).rgb
    assert np.abs(picture.astype(int) - want.astype(int)).mean() < 1.0


def test_back_faces_show_on_an_open_sheet_but_not_on_a_closed_head():
    head = _head_mesh()
    centre = np.array([0.0, float(head.vertices[:, 1].mean()), 0.0])
    cam = _camera(96, 72, centre)
    turned = [(euler_to_matrix(0.0, y, 0.0), np.zeros(3), 1.0) for y in (0.0, 0.7, -0.7)]
    tiles = TileRenderer()
    assert not tiles.back_faces_show([Tile(head, cam, (0, 0), *m) for m in turned], LIGHT)
    sheet = Mesh(vertices=np.array([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0.1, 0.1, 0], [-0.1, 0.1, 0]]) + centre,
                 faces=np.array([[0, 1, 2], [0, 2, 3]]), uv=np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]),
                 texture=np.full((4, 4, 3), 200, np.uint8))
    behind = (euler_to_matrix(0.0, np.pi, 0.0), np.zeros(3), 1.0)
    assert tiles.back_faces_show([Tile(sheet, cam, (0, 0), *behind)], LIGHT)
    assert tiles.page is None  # the check draws no page


def test_pack_places_rectangles_apart_in_a_near_square():
    from facecast.gl.batch import pack

    sizes = [(30, 20)] * 7 + [(50, 10)]
    places, (w, h) = pack(sizes)
    boxes = [(x, y, x + sw, y + sh) for (x, y), (sw, sh) in zip(places, sizes, strict=True)]
    assert all(x1 <= w and y1 <= h for _, _, x1, y1 in boxes)
    for i, a in enumerate(boxes):
        for b in boxes[i + 1:]:
            assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1], (a, b)
    assert w <= 3 * 50 and h <= 4 * 20
    places, (w, h) = pack([(30, 20)] * 7, limit=100)  # three to a shelf
    assert places[:4] == [(0, 0), (30, 0), (60, 0), (0, 20)] and (w, h) == (90, 60)


def test_batch_normals_in_float32_match_float64():
    rng = np.random.default_rng(1)
    mesh = _head_mesh()
    V = mesh.vertices[None] + rng.normal(0, 0.002, (4, *mesh.vertices.shape))
    from facecast.gl.batch import incidence

    n32 = batch_normals(V.astype(np.float32), mesh.faces,
                        incidence(mesh.faces, len(mesh.vertices), np.float32))
    n64 = batch_normals(V, mesh.faces)
    used = np.linalg.norm(n64, axis=2) > 0.5  # vertices on no face keep a zero normal
    assert np.array_equal(used, np.linalg.norm(n32, axis=2) > 0.5) and used.mean() > 0.9
    cos = np.clip((n32 * n64).sum(axis=2)[used], -1, 1)
    assert np.degrees(np.arccos(cos)).max() < 0.1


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
    grid = GridDrawer(80, 60, lod_pixels=0, trilinear=True, vertex_lighting=False)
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
    assert grid.culls(avatar)  # a closed head: its back faces are left out
    # the coarser level of detail, and lighting per vertex, look nearly the same at the tile's size
    fine = GridDrawer(160, 120, lod_pixels=0, vertex_lighting=False).draw_players(items[1:4])
    for drawer in (GridDrawer(160, 120, vertex_lighting=False), GridDrawer(160, 120, lod_pixels=0),
                   GridDrawer(160, 120)):
        got = drawer.draw_players(items[1:4])
        for player in got:
            diff = np.abs(got[player].astype(int) - fine[player].astype(int)).max(axis=2)
            assert diff.mean() < 2.5 and np.mean(diff > 10) < 0.06, (diff.mean(), np.mean(diff > 10))
    assert GridDrawer(160, 120).vertex_lighting and not GridDrawer(640, 480).vertex_lighting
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


def test_grid_drawer_quadric_lod_has_fewer_triangles_and_a_smaller_error_than_clustering():
    from bench.render import head_pixel_error
    from bench.stream import studio_avatar
    from services.renderer.draw import AvatarDrawer
    from services.renderer.grid import GridDrawer

    single = AvatarDrawer(160, 120)
    for name in ("cartoon", "ogre"):
        avatar = studio_avatar(name)
        n = avatar.vertex_map.n_params
        rng = np.random.default_rng(7)
        items = [(f"p{i}", avatar, np.clip(rng.normal(0.3, 0.3, n), 0, 1),
                  np.array([rng.normal(0, 0.15), rng.normal(0, 0.4), 0.0, 0.0, 0.0, 1.0])) for i in range(6)]
        want = {p: single.draw(a, c, pose) for p, a, c, pose in items}
        found = {}
        for method in ("quadric", "cluster"):
            grid = GridDrawer(160, 120, lod_method=method)
            got = grid.draw_players(items)
            error = np.mean([head_pixel_error(got[p], want[p], single.background) for p in want])
            found[method] = (len(grid._linear_of(avatar).template.faces), error)
        (q_faces, q_err), (c_faces, c_err) = found["quadric"], found["cluster"]
        assert q_faces < 0.8 * c_faces and q_err < c_err, (name, found)
    with pytest.raises(RenderError):
        GridDrawer(160, 120, lod_method="random")


def test_drawing_without_pythons_lock_gives_the_same_pictures():
    from bench.stream import studio_avatar
    from facecast.gl.batch import gl_draw, gl_finish
    from services.renderer.draw import AvatarDrawer
    from services.renderer.grid import GridDrawer

    # the GL library's draw call and glFinish, through ctypes, reach the renderer's context
    assert gl_finish() is not None and gl_draw() is not None and TileRenderer().release_gil
    avatar = studio_avatar()
    n = avatar.vertex_map.n_params
    rng = np.random.default_rng(7)
    items = [(f"p{i}", avatar, rng.uniform(0, 1, n), np.array([0.1 * i, -0.2, 0.0, 0.0, 0.0, 1.0]))
             for i in range(6)]
    single = AvatarDrawer(80, 60)
    before = single.draw(avatar, items[0][2], items[0][3])
    pictures = {}
    for release in (True, False):
        grid = GridDrawer(80, 60)
        grid.warm(avatar)
        grid._tiles.release_gil = release
        pictures[release] = {k: v.copy() for k, v in grid.draw_players(items).items()}
        meshes, submit, read = grid.last_parts
        assert min(meshes, submit, read) >= 0 and read > 0
    # the GL state the draw calls through ctypes leave does not change moderngl's own drawing
    assert np.array_equal(single.draw(avatar, items[0][2], items[0][3]), before)
    assert pictures[True].keys() == pictures[False].keys()
    for k in pictures[True]:
        assert np.array_equal(pictures[True][k], pictures[False][k])
        assert pictures[True][k].std() > 1  # a head was drawn, not just the background


def test_players_placed_on_joining_are_drawn_as_those_placed_by_their_first_frame():
    from bench.stream import studio_avatar
    from services.renderer.grid import GridDrawer

    avatar = studio_avatar()
    n = avatar.vertex_map.n_params
    rng = np.random.default_rng(8)
    items = [(f"p{i}", avatar, rng.uniform(0, 1, n), np.array([0.0, 0.1 * i, 0.0, 0.0, 0.0, 1.0]))
             for i in range(5)]
    early, late, ref = GridDrawer(80, 60), GridDrawer(80, 60), GridDrawer(80, 60)
    for g in (early, late, ref):
        g.warm(avatar)
    for player, *_ in items:   # they join: the page grows to 16 tiles before their frames come
        early.place(player)
    assert early.page_size() == (4 * 80, 4 * 60)
    assert set(early.draw_players(items[:1])) == set(late.draw_players(items[:1])) == {"p0"}
    a, b = early.draw_players(items[1:]), late.draw_players(items[1:])
    assert set(a) == {p for p, *_ in items[1:]}   # only the new frames, the page was ready
    assert set(b) == {p for p, *_ in items}       # the page grew in this pass: all drawn again
    # a pass of the same players on a page that had grown already draws the same pixels
    ref.draw_players(items)
    r = ref.draw_players(items[1:])
    for p in a:
        assert np.array_equal(a[p], r[p]) and a[p].std() > 1
    assert early.layout() == late.layout() == ref.layout()
