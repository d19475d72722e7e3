"""Draw every player of a session in one pass: each player owns a tile of one page (a near-square
grid of equal tiles), and the players of a pass are drawn together (facecast.gl.batch.TileRenderer:
one draw call per avatar, one read-back of just the tiles drawn).

An avatar whose ``mesh(C_A)`` is its vertex map's vertices on a fixed triangulation, uv and
texture (checked once per avatar) has the vertices of all its players of a pass computed in one
batch (float32) and their normals from the polynomial they are in C_A (facecast.gl.batch.NormalMap),
on a coarser level of detail for small tiles (quadric-error edge collapses within a fraction of
``lod_pixels`` pixels of the tile, at rest and in every expression, so that an open mouth stays
open: small tiles do not need every triangle, and the software rasteriser's time goes with the
triangle count); any other
avatar is drawn from ``mesh(C_A)`` as it is. An avatar
whose back faces change no pixel of a few turned poses (a closed head) is drawn with them culled:
the rasteriser's time for 64 studio heads fell by about 40 %.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from facecast.errors import RenderError
from facecast.geometry import euler_to_matrix, euler_to_matrix_batch
from facecast.gl.batch import (
    NormalMap,
    Tile,
    TileRenderer,
    batch_normals,
    cluster_lod,
    incidence,
    simplify_lod,
)
from facecast.mesh import Mesh

from .draw import NEUTRAL_POSE, AvatarDrawer


@dataclass(frozen=True, eq=False)
class _Linear:
    """What an avatar's mesh is made of when it is linear in C_A: the kept vertices (k,) of the
    level of detail, its template mesh (faces, uv, texture), face incidence for the normals, the
    vertex map restricted to the kept vertices in float32: mean (k, 3) and D (n, 3k), and its
    normals as a polynomial in C_A (None where gathering the faces is faster)."""

    keep: np.ndarray
    template: Mesh
    corners: object
    mean: np.ndarray
    D: np.ndarray
    normal_map: NormalMap | None = None


def pose_motion(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Pose P (6,) -> (R (3, 3), t (3,), scale) as AvatarDrawer.draw applies it."""
    pose = np.asarray(pose, dtype=np.float64)
    R = euler_to_matrix(pose[0], pose[1], pose[2])
    scale = float(np.clip(pose[5], 0.5, 2.0)) if pose[5] > 0 else 1.0
    return R, np.array([pose[3], pose[4], 0.0]), scale


def pose_motions(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pose_motion`` of each pose at once: poses (b, 6) -> (R (b, 3, 3), t (b, 3), scale (b,))."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    t = np.zeros((len(poses), 3))
    t[:, :2] = poses[:, 3:5]
    scale = np.where(poses[:, 5] > 0, np.clip(poses[:, 5], 0.5, 2.0), 1.0)
    return euler_to_matrix_batch(poses[:, :3]), t, scale


def grid_shape(n: int) -> tuple[int, int]:
    """(columns, rows) of the near-square grid holding ``n`` >= 1 tiles."""
    cols = math.ceil(math.sqrt(max(n, 1)))
    return cols, math.ceil(max(n, 1) / cols)


class GridDrawer(AvatarDrawer):
    """An AvatarDrawer whose ``width`` x ``height`` is each player's tile, drawing many players
    per pass with ``draw_players``. Players keep their tile while they stay; the page grows (and
    is drawn again whole) when more players come than it holds. lod_pixels: the clustering cell
    in pixels of the tile (0: every triangle; None: 5 for tiles up to 240 pixels high, every
    triangle for larger ones, where 5 pixels still dropped a tenth of them); lod_expressions:
    cluster in every expression (each parameter at one) as well as at rest, so that what an
    expression moves apart keeps its detail (at rest alone, 160x120 tiles lost open mouths and
    eye shapes); trilinear: texture sampling as AvatarDrawer's
    (else bilinear from the nearest mip level, see TileRenderer); vertex_lighting: light per
    vertex (see TileRenderer; None: for tiles up to 240 pixels high, where it differed from
    per-pixel lighting by about one level of 255 on average, a few highlight pixels by more;
    not for larger ones); lod_method: "quadric" (edge collapses while the surface moves less than
    0.4 ``lod_pixels`` pixels in any expression, facecast.gl.batch.simplify_lod: at 160x120 a
    third fewer triangles than clustering, with the eyes kept and a smaller error)
    or "cluster" (vertex clustering, facecast.gl.batch.cluster_lod)."""

    def __init__(self, width: int = 160, height: int = 120, distance: float = 0.8, light=None,
                 background=(38, 42, 52), lod_pixels: float | None = None, trilinear: bool = False,
                 vertex_lighting: bool | None = None, lod_expressions: bool = True,
                 lod_method: str = "quadric"):
        super().__init__(width, height, distance, light, background)
        if lod_method not in ("quadric", "cluster"):
            raise RenderError(f"lod_method must be 'quadric' or 'cluster', got {lod_method!r}")
        self.lod_method = lod_method
        self.lod_pixels = (5.0 if height <= 240 else 0.0) if lod_pixels is None else lod_pixels
        self.lod_expressions = lod_expressions
        self.trilinear = trilinear
        self.vertex_lighting = height <= 240 if vertex_lighting is None else vertex_lighting
        self._tiles: TileRenderer | None = None
        self._slots: dict[str, int] = {}
        self._last: dict[str, tuple] = {}      # player -> (avatar, c_avatar, pose) last drawn
        self._linear: dict[str, _Linear | None] = {}
        self._cull: dict[str, bool] = {}
        self._capacity = 0
        self.last_parts: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._warmed: dict[str, object] = {}   # name -> avatar, for what a growing page reserves
        self._redraw = False                    # the page grew since the last pass

    # --- layout --------------------------------------------------------------------------------

    def origin(self, player: str) -> tuple[int, int] | None:
        """(x, y) of the player's tile in the page, None if it has none."""
        i = self._slots.get(player)
        if i is None:
            return None
        cols, _ = grid_shape(self._capacity)
        r, c = divmod(i, cols)
        return c * self.width, r * self.height

    def layout(self) -> dict[str, tuple[int, int]]:
        """player -> (x, y) of its tile."""
        return {p: self.origin(p) for p in sorted(self._slots)}

    def remove(self, player: str) -> None:
        """Give the player's tile back (a later player takes it)."""
        self._slots.pop(player, None)
        self._last.pop(player, None)

    def place(self, player: str) -> None:
        """Give a player that joined its tile now, before its first frame: the page grows (and
        the GL buffers and framebuffers for a pass of every tile are made) while nobody waits
        for a picture, instead of in the pass that draws the first frames."""
        if self._place([player]):
            self._reserve()

    def _reserve(self) -> None:
        """Make what a pass of up to every tile of the page needs: each warmed avatar's batch of
        that many copies, and a framebuffer of each size such a pass packs into."""
        if self._tiles is None:
            return
        if self._tiles.resize(self.page_size(), self.background):
            self._redraw = True  # the new page is blank: the next pass draws every player again
        cols, rows = grid_shape(self._capacity)
        sizes = [(k * self.width, self.height) for k in range(1, cols + 1)]
        sizes += [(cols * self.width, r * self.height) for r in range(2, rows + 1)]
        self._tiles.reserve_framebuffers(sizes)
        for avatar in self._warmed.values():
            linear = self._linear_of(avatar)
            if linear is None:
                continue
            self._tiles.reserve(linear.template, self._capacity)
            # a throwaway pass through the grown buffers: their first draw is paid here. Of every
            # tile while nobody is drawn yet (it costs nobody a frame; a first pass of 64 tiles
            # otherwise takes ~10 ms more CPU); of one once others stream (a full throwaway pass
            # would hold their frames up longer than it saves)
            (mesh, v, nrm), = self._meshes(avatar, [np.zeros(int(avatar.vertex_map.n_params))])
            tile = Tile(mesh, self.camera_for(avatar), (0, 0), vertices=v, normals=nrm,
                        cull=self.culls(avatar))
            self._tiles.rehearse([tile] * (1 if self._last else self._capacity), self.light)

    def _place(self, players: list[str]) -> bool:
        """Give each new player a tile; True when the page had to grow."""
        grew = False
        for p in players:
            if p in self._slots:
                continue
            used = set(self._slots.values())
            i = next(k for k in range(len(used) + 1) if k not in used)
            self._slots[p] = i
            if i >= self._capacity:
                self._capacity = max(4 * self._capacity, 1) if self._capacity else 1
                while self._capacity <= i:
                    self._capacity *= 4
                grew = True
        return grew

    def page_size(self) -> tuple[int, int]:
        cols, rows = grid_shape(self._capacity)
        return cols * self.width, rows * self.height

    # --- meshes --------------------------------------------------------------------------------

    def _linear_of(self, avatar) -> _Linear | None:
        """The avatar's template when its mesh(C_A) is linear through its vertex map (tried with
        two parameter vectors, one far outside the usual range), else None."""
        if avatar.name in self._linear:
            return self._linear[avatar.name]
        found = None
        vm = getattr(avatar, "vertex_map", None)
        if vm is not None:
            n = int(vm.n_params)
            rng = np.random.default_rng(0)
            probes = [np.zeros(n), rng.normal(0.0, 2.0, n)]
            meshes = [avatar.mesh(c) for c in probes]
            a, b = meshes
            same_rest = (np.array_equal(a.faces, b.faces) and np.array_equal(a.uv, b.uv)
                         and np.array_equal(a.texture, b.texture))
            linear = all(np.allclose(m.vertices, vm.vertices(c), atol=1e-6)
                         for m, c in zip(meshes, probes, strict=True))
            if same_rest and linear:
                normals = batch_normals(b.vertices[None], a.faces)[0]
                if np.allclose(normals, b.normals, atol=1e-4):
                    cell = self.lod_pixels * self.distance / float(self.camera_for(avatar).K[0, 0])
                    # each parameter at one (a blendshape fully on): what moves keeps its detail
                    shapes = (np.stack([vm.vertices(e) for e in np.eye(n)])
                              if self.lod_expressions else None)
                    if self.lod_method == "quadric":
                        keep, faces = simplify_lod(a.vertices, a.faces, a.uv, 0.4 * cell, shapes=shapes)
                    else:
                        keep, faces = cluster_lod(a.vertices, a.faces, a.uv, cell, uv_cell=0.1,
                                                  shapes=shapes)
                    lod = Mesh(vertices=a.vertices[keep], faces=faces, uv=a.uv[keep], texture=a.texture)
                    D = vm.D.reshape(-1, 3, n)[keep].reshape(-1, n).T
                    found = _Linear(keep, lod, incidence(faces, len(keep), np.float32),
                                    np.ascontiguousarray(vm.mean[keep], dtype=np.float32),
                                    np.ascontiguousarray(D, dtype=np.float32),
                                    NormalMap.build(vm.mean[keep], D, faces))
        self._linear[avatar.name] = found
        return found

    def _meshes(self, avatar, c_avatars: list[np.ndarray]) -> list[tuple[Mesh, object, object]]:
        """(mesh, vertices or None, normals or None) per C_A: the template with batched
        vertices and normals for a linear avatar, else mesh(C_A) itself."""
        linear = self._linear_of(avatar)
        if linear is None:
            return [(avatar.mesh(c), None, None) for c in c_avatars]
        t = linear.template
        C = np.stack(c_avatars).astype(np.float32)
        V = linear.mean + (C @ linear.D).reshape(len(C), *linear.mean.shape)
        if linear.normal_map is not None:
            N = linear.normal_map.normals(C)
        else:
            N = batch_normals(V, t.faces, linear.corners)
        return [(t, v, nrm) for v, nrm in zip(V, N, strict=True)]

    def culls(self, avatar) -> bool:
        """Whether the avatar's back faces can be left out: they change no pixel of a few turned
        poses at this tile size (checked once per avatar)."""
        if avatar.name not in self._cull:
            n = int(avatar.vertex_map.n_params)
            probes = [np.zeros(n), np.random.default_rng(1).normal(0.0, 1.0, n)]
            poses = [NEUTRAL_POSE, [0.3, 0.6, 0.0, 0, 0, 1.0], [-0.3, -0.6, 0.1, 0, 0, 1.0]]
            cam = self.camera_for(avatar)
            tiles = []
            for c in probes:
                for pose in poses:
                    (mesh, v, nrm), = self._meshes(avatar, [c])
                    R, t, s = pose_motion(np.asarray(pose, dtype=np.float64))
                    tiles.append(Tile(mesh, cam, (0, 0), R, t, s, v, nrm))
            self._cull[avatar.name] = not self._tiles.back_faces_show(tiles, self.light, self.background)
        return self._cull[avatar.name]

    def warm(self, avatar) -> None:
        """Do the first-draw work for ``avatar`` now (GL program, its template, level of detail,
        texture and buffers), so that the first players' frames do not wait for it."""
        if self._tiles is None:
            self._tiles = TileRenderer(trilinear=self.trilinear, vertex_lighting=self.vertex_lighting)
        linear = self._linear_of(avatar)
        mesh = linear.template if linear is not None else avatar.mesh(np.zeros(avatar.vertex_map.n_params))
        self._tiles.prepare(mesh)
        self.culls(avatar)
        self._warmed[avatar.name] = avatar

    def batches(self, avatar) -> bool:
        """Whether the players of ``avatar`` get their meshes in one batch (its mesh is linear)."""
        return self._linear_of(avatar) is not None

    # --- drawing -------------------------------------------------------------------------------

    def draw_players(self, items: list[tuple[str, object, np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
        """Draw (player, avatar, C_A (n,), pose P (6,)) items in one pass, each into its tile.
        Returns player -> (height, width, 3) uint8 RGB of its tile (every player's when the
        page grew and all of them were drawn again)."""
        if self._tiles is None:
            self._tiles = TileRenderer(trilinear=self.trilinear, vertex_lighting=self.vertex_lighting)
        for player, avatar, c, pose in items:
            self._last[player] = (avatar, c, pose)
        grew = self._place([it[0] for it in items])
        fresh = self._tiles.resize(self.page_size(), self.background)
        if grew or fresh or self._redraw:
            todo = [(p, *self._last[p]) for p in sorted(self._last)]
            self._redraw = False
        else:
            todo = items
        if not todo:
            return {}
        by_avatar: dict[str, list] = {}
        for it in todo:
            by_avatar.setdefault(it[1].name, []).append(it)
        t0 = time.perf_counter()
        tiles, players = [], []
        for group in by_avatar.values():
            avatar = group[0][1]
            cam = self.camera_for(avatar)
            cull = self.culls(avatar)
            Rs, ts, ss = pose_motions([g[3] if g[3] is not None else NEUTRAL_POSE for g in group])
            for (player, *_), (mesh, v, n), R, t, s in zip(group, self._meshes(avatar, [g[2] for g in group]),
                                                           Rs, ts, ss, strict=True):
                tiles.append(Tile(mesh, cam, self.origin(player), R, t, float(s), v, n, cull))
                players.append(player)
        t1 = time.perf_counter()
        pictures = self._tiles.draw(tiles, self.light, self.background)
        submit, read = self._tiles.last_times
        # the pass's (meshes, GL submit, read-back) seconds, for a loop's trace
        self.last_parts = (t1 - t0, submit, read)
        return dict(zip(players, pictures, strict=True))

    def page(self) -> np.ndarray | None:
        """The whole page as last drawn, (H, W, 3) uint8; None before the first pass."""
        return None if self._tiles is None or self._tiles.page is None else self._tiles.read()
