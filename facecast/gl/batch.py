"""Draw many meshes in one pass into the viewports (tiles) of one framebuffer, and read back only
the rows the pass drew; also smooth normals for a batch of meshes that share one triangulation.

Each tile's rigid motion (rotation, translation, scale) goes to the shader with its camera instead
of moving the vertices on the CPU, with the light and the eye taken into the mesh's frame, so a
tile looks the same as ``Renderer.render`` of the moved mesh through the tile's camera. Tiles not
drawn in a pass keep what they showed.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import RenderError
from ..geometry import Camera
from ..mesh import Mesh
from .render import Light, Renderer, default_renderer, projection_matrix


def incidence(faces: np.ndarray, n_vertices: int):
    """(n_vertices, n_faces) sparse matrix with a 1 for each corner of each face."""
    from scipy.sparse import csr_matrix

    f = np.asarray(faces, dtype=np.int64)
    rows = f.reshape(-1)
    cols = np.repeat(np.arange(len(f)), 3)
    return csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n_vertices, len(f)))


def batch_normals(vertices: np.ndarray, faces: np.ndarray, corners=None) -> np.ndarray:
    """Smooth area-weighted vertex normals of several meshes with one triangulation, equal to
    ``facecast.mesh.vertex_normals`` of each. vertices: (k, n, 3); faces: (f, 3); corners: the
    ``incidence`` matrix of ``faces`` (made here when not given). Returns (k, n, 3) float32."""
    v = np.asarray(vertices, dtype=np.float64)
    k, n, _ = v.shape
    f = np.asarray(faces, dtype=np.int64)
    A = corners if corners is not None else incidence(f, n)
    a = v[:, f[:, 1]] - v[:, f[:, 0]]
    b = v[:, f[:, 2]] - v[:, f[:, 0]]
    face_n = np.empty_like(a)                                                          # (k, f, 3)
    face_n[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    face_n[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    face_n[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    summed = A @ face_n.transpose(1, 0, 2).reshape(len(f), 3 * k)                     # (n, 3k)
    normals = summed.reshape(n, k, 3).transpose(1, 0, 2)
    norm = np.linalg.norm(normals, axis=2, keepdims=True)
    norm[norm == 0] = 1.0
    return (normals / norm).astype(np.float32)


@dataclass(frozen=True, eq=False)
class Tile:
    """One mesh drawn into one viewport of a page.

    mesh: in its own frame; camera: the tile's view, whose width and height are the tile's size;
    origin: (x, y) pixel of the tile's top-left corner in the page (row 0 at the top);
    rotation (3, 3), translation (3,), scale: the motion ``x' = scale * R @ x + t`` into the
    camera's world frame; vertices, normals: (n, 3) float32 to draw instead of the mesh's own
    (same topology, uv and texture), None to draw the mesh as it is."""

    mesh: Mesh
    camera: Camera
    origin: tuple[int, int]
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0
    vertices: np.ndarray | None = None
    normals: np.ndarray | None = None


class TileRenderer:
    """One page framebuffer (colour + depth), one vertex buffer and vertex array per tile slot;
    program, textures, index and uv buffers shared with a ``Renderer``. GL contexts belong to
    one thread: draw from the thread that first drew. trilinear: sample textures as
    ``Renderer.render`` does (True) or bilinearly from the nearest mip level (False)."""

    def __init__(self, renderer: Renderer | None = None, trilinear: bool = False):
        self.renderer = renderer if renderer is not None else default_renderer()
        self.trilinear = trilinear
        self.ctx = self.renderer.ctx
        self._page: tuple[int, int] | None = None
        self._fbo = None
        self._attachments: list = []
        self._slots: dict[tuple[int, int], tuple] = {}  # origin -> (vbo, vao, ibo, uvbo)
        self._textures: OrderedDict[int, tuple[np.ndarray, object]] = OrderedDict()

    @property
    def page(self) -> tuple[int, int] | None:
        """(width, height) of the framebuffer now, None before the first pass."""
        return self._page

    def _framebuffer(self, page: tuple[int, int]) -> bool:
        """Make the page framebuffer; True when it is new (so every tile must be drawn again)."""
        if self._page == page:
            return False
        for a in (self._fbo, *self._attachments):
            if a is not None:
                a.release()
        color = self.ctx.renderbuffer(page, 4)
        depth = self.ctx.depth_renderbuffer(page)
        self._attachments = [color, depth]
        self._fbo = self.ctx.framebuffer(color_attachments=[color], depth_attachment=depth)
        self._page = page
        return True

    def resize(self, page: tuple[int, int], background=(0, 0, 0)) -> bool:
        """Use a page of ``page`` = (width, height) pixels, cleared to ``background`` when new;
        True when it is new (what the old page showed is gone)."""
        if page[0] < 1 or page[1] < 1:
            raise RenderError(f"a page needs a positive size, got {page}")
        fresh = self._framebuffer(page)
        if fresh:
            self._fbo.clear(*(c / 255.0 for c in background), 1.0, depth=1.0)
        return fresh

    def _slot(self, origin: tuple[int, int], mesh: Mesh, data: bytes):
        ibo = self.renderer.index_buffer(mesh.faces)
        uvbo = self.renderer.uv_buffer(mesh.uv)
        slot = self._slots.get(origin)
        if slot is None or slot[2] is not ibo or slot[3] is not uvbo:
            if slot is not None:
                slot[1].release()
            vbo = slot[0] if slot is not None else self.ctx.buffer(reserve=len(data), dynamic=True)
            if vbo.size != len(data):
                vbo.orphan(len(data))
            vao = self.ctx.vertex_array(self.renderer.program,
                                        [(vbo, "3f 3f", "in_pos", "in_normal"), (uvbo, "2f", "in_uv")],
                                        index_buffer=ibo, index_element_size=4)
            slot = (vbo, vao, ibo, uvbo)
            self._slots[origin] = slot
        elif slot[0].size != len(data):
            slot[0].orphan(len(data))
        slot[0].write(data)
        return slot[1]

    def prepare(self, mesh: Mesh) -> None:
        """Upload ``mesh``'s texture, index and uv buffers before the first pass needs them."""
        self._texture(mesh.texture)
        self.renderer.index_buffer(mesh.faces)
        self.renderer.uv_buffer(mesh.uv)

    def draw(self, tiles: Sequence[Tile], light: Light | None = None, background=(0, 0, 0),
             near: float = 0.05, far: float = 20.0) -> tuple[int, np.ndarray] | None:
        """Clear and draw each tile in its viewport of the page (call ``resize`` first), then read
        back the rows they cover. Returns (first row, (rows, page width, 3) uint8 RGB of those
        rows, row 0 at the top), or None when ``tiles`` is empty. near, far: the depth range (m)
        of every camera."""
        if self._page is None:
            raise RenderError("give the page a size with resize() before drawing into it")
        if not tiles:
            return None
        light = light if light is not None else Light()
        pw, ph = self._page
        ctx, prog, fbo = self.ctx, self.renderer.program, self._fbo
        clear = tuple(float(c) / 255.0 for c in background)
        fbo.use()
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        ctx.front_face = "cw"  # as Renderer.render: the projection's y flip mirrors the screen
        prog["u_light_color"].value = light.color
        prog["u_intensity"].value = light.intensity
        prog["u_ambient"].value = light.ambient
        prog["u_specular"].value = light.specular
        prog["u_tex"].value = 0
        l_world = np.asarray(light.direction, dtype=np.float64)
        last_proj = None
        top, bottom = ph, 0
        for tile in tiles:
            cam = tile.camera
            x, y = tile.origin
            w, h = cam.width, cam.height
            if x < 0 or y < 0 or x + w > pw or y + h > ph:
                raise RenderError(f"a {w}x{h} tile at {tile.origin} does not fit the {pw}x{ph} page")
            viewport = (x, y, w, h)  # read-back row r is GL row r: rows count from the top here
            fbo.clear(*clear, 1.0, depth=1.0, viewport=viewport)
            top, bottom = min(top, y), max(bottom, y + h)
            m = tile.mesh
            if len(m.faces) == 0:
                continue
            key = (id(cam), w, h)
            if key != last_proj:
                prog["u_proj"].write(projection_matrix(cam, near, far).T.astype("f4").tobytes())
                last_proj = key
            R = np.asarray(tile.rotation, dtype=np.float64)
            t = np.asarray(tile.translation, dtype=np.float64)
            s = float(tile.scale)
            prog["u_rot"].write((cam.R @ (s * R)).T.astype("f4").tobytes())
            prog["u_trans"].value = tuple(float(v) for v in cam.R @ t + cam.t)
            # lighting runs in the mesh's frame: light and eye taken back through the motion
            prog["u_eye"].value = tuple(float(v) for v in R.T @ (cam.center - t) / s)
            prog["u_light_dir"].value = tuple(float(v) for v in R.T @ l_world)
            v = m.vertices if tile.vertices is None else tile.vertices
            n = m.normals if tile.normals is None else tile.normals
            data = np.concatenate([v, n], axis=1).astype("f4").tobytes()
            vao = self._slot(tile.origin, m, data)
            self._texture(m.texture).use(location=0)
            ctx.viewport = viewport
            vao.render()
        rows = bottom - top
        rgba = np.frombuffer(fbo.read(viewport=(0, top, pw, rows), components=4, alignment=1),
                             dtype=np.uint8).reshape(rows, pw, 4)
        return top, cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)

    def _texture(self, tex: np.ndarray):
        """The GL texture of ``tex``: the Renderer's (trilinear) or the tile renderer's own,
        bilinear from the nearest mip level, which small tiles cannot tell from trilinear and the
        software rasteriser samples faster."""
        if self.trilinear:
            return self.renderer.texture(tex)
        hit = self._textures.get(id(tex))
        if hit is not None and hit[0] is tex:
            return hit[1]
        if hit is not None:
            hit[1].release()
        t = self.ctx.texture((tex.shape[1], tex.shape[0]), 3, data=np.ascontiguousarray(tex).tobytes(),
                             alignment=1)
        t.build_mipmaps()
        t.filter = (self.ctx.LINEAR_MIPMAP_NEAREST, self.ctx.LINEAR)
        t.repeat_x = t.repeat_y = False
        self._textures[id(tex)] = (tex, t)
        while len(self._textures) > 32:
            _, (_, old) = self._textures.popitem(last=False)
            old.release()
        return t

    def read(self) -> np.ndarray:
        """The whole page now: (height, width, 3) uint8 RGB, row 0 at the top."""
        if self._page is None:
            raise RenderError("nothing drawn yet")
        pw, ph = self._page
        rgba = np.frombuffer(self._fbo.read(components=4, alignment=1), dtype=np.uint8)
        return cv2.cvtColor(rgba.reshape(ph, pw, 4), cv2.COLOR_RGBA2RGB)

    def release(self) -> None:
        for vbo, vao, _, _ in self._slots.values():
            vao.release()
            vbo.release()
        self._slots.clear()
        for _, t in self._textures.values():
            t.release()
        self._textures.clear()
        for a in (self._fbo, *self._attachments):
            if a is not None:
                a.release()
        self._fbo, self._attachments, self._page = None, [], None


def cluster_lod(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, cell: float,
                uv_cell: float = 1.0 / 64) -> tuple[np.ndarray, np.ndarray]:
    """A coarser level of detail by vertex clustering: vertices sharing a ``cell``-sized (m) cube
    and a ``uv_cell``-sized texture square (so texture seams stay apart) merge into the one
    nearest their mean; faces that collapse go.

    vertices: (n, 3); faces: (f, 3); uv: (n, 2). Returns (keep (k,) int64 indices of the kept
    vertices, lod_faces (g, 3) int32 indices into ``keep``). Every kept vertex is an original
    one, so anything linear in the vertices (a vertex map) stays linear."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if cell <= 0:
        return np.arange(len(v)), f.astype(np.int32)
    key = np.concatenate([np.floor(v / cell), np.floor(np.asarray(uv, dtype=np.float64) / uv_cell)],
                         axis=1).astype(np.int64)
    _, cluster = np.unique(key, axis=0, return_inverse=True)
    cluster = cluster.reshape(-1)
    n_clusters = int(cluster.max()) + 1
    counts = np.bincount(cluster, minlength=n_clusters)[:, None]
    mean = np.stack([np.bincount(cluster, v[:, d], n_clusters) for d in range(3)], axis=1) / counts
    dist = np.linalg.norm(v - mean[cluster], axis=1)
    order = np.lexsort((dist, cluster))                     # by cluster, nearest first
    first = np.ones(len(order), bool)
    first[1:] = cluster[order][1:] != cluster[order][:-1]
    keep = order[first]                                     # one per cluster, in cluster order
    g = cluster[f]
    alive = (g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])
    g = g[alive]
    # the same triangle from several original ones is drawn once
    _, unique = np.unique(np.sort(g, axis=1), axis=0, return_index=True)
    return keep, g[np.sort(unique)].astype(np.int32)
