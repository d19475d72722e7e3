"""Draw many meshes in one pass, each into its tile of a page; also smooth normals for a batch of
meshes that share one triangulation.

The tiles of a pass are packed into a scratch framebuffer just large enough for them, cleared
whole (clearing part of a framebuffer costs the software rasteriser a quad per tile) and read
back whole; the page itself is kept on the CPU, so tiles not drawn in a pass keep what they
showed. Tiles that share a mesh's triangulation, uv, texture and camera go in one draw call:
their vertices up in one buffer, each tile's rigid motion (rotation, translation, scale) and
place in the framebuffer in a small float texture that the vertex shader reads, which also
clips each tile to its rectangle. A tile looks the same as ``Renderer.render`` of the moved
mesh through the tile's camera.

Small tiles need fewer triangles (the software rasteriser's time goes with the triangle count,
about half a microsecond per drawn triangle at 160x120): ``simplify_lod`` collapses edges by
their quadric error over the rest shape and every expression, ``cluster_lod`` clusters vertices.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import math
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ..errors import RenderError
from ..geometry import Camera
from ..mesh import Mesh
from .render import LIGHT_TERMS, Light, Renderer, default_renderer, projection_matrix


def incidence(faces: np.ndarray, n_vertices: int, dtype=np.float64):
    """(n_vertices, n_faces) sparse matrix of ``dtype`` with a 1 for each corner of each face
    (faces: (f, 3) triangles, or (f, 2) edges and so on)."""
    from scipy.sparse import csr_matrix

    f = np.asarray(faces, dtype=np.int64)
    rows = f.reshape(-1)
    cols = np.repeat(np.arange(len(f)), f.shape[1])
    return csr_matrix((np.ones(rows.size, dtype=dtype), (rows, cols)), shape=(n_vertices, len(f)))


def batch_normals(vertices: np.ndarray, faces: np.ndarray, corners=None) -> np.ndarray:
    """Smooth area-weighted vertex normals of several meshes with one triangulation, equal to
    ``facecast.mesh.vertex_normals`` of each. vertices: (k, n, 3); faces: (f, 3); corners: the
    ``incidence`` matrix of ``faces`` (made here when not given). Computed in float32 when the
    vertices are float32 (give a float32 ``corners`` then too), else in float64. Returns
    (k, n, 3) float32."""
    v = np.asarray(vertices)
    v = v if v.dtype == np.float32 else v.astype(np.float64)
    k, n, _ = v.shape
    f = np.asarray(faces, dtype=np.int64)
    A = corners if corners is not None else incidence(f, n, v.dtype)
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
class NormalMap:
    """The smooth normals of a linear mesh ``V(C) = mean + (C @ D).reshape(k, 3)`` as the exact
    polynomial they are: a face's (area-weighted) normal is the cross product of two edges, each
    linear in C, so a vertex's unnormalised normal is ``b0 + C @ b1 + Q(C) @ b2`` with Q the
    products c_i c_j of the parameter pairs (i <= j) that move some face together (pairs that
    never share a face add nothing, and are left out). Normalised, it equals ``batch_normals`` of
    V(C) up to float32 rounding, for a few matrix products instead of gathering every face.

    pairs: (p, 2) int64; b0: (3k,) float32; b1: (n, 3k) float32; b2: (p, 3k) float32."""

    pairs: np.ndarray
    b0: np.ndarray
    b1: np.ndarray
    b2: np.ndarray

    @classmethod
    def build(cls, mean: np.ndarray, D: np.ndarray, faces: np.ndarray, max_terms: int | None = None
              ) -> NormalMap | None:
        """mean: (k, 3); D: (n, 3k); faces: (f, 3). None when it would take more than
        ``max_terms`` products per normal (linear and pair terms; default: where gathering the
        faces, ``batch_normals``, is about as fast)."""
        mean = np.asarray(mean, dtype=np.float64)
        k = len(mean)
        n = D.shape[0]
        f = np.asarray(faces, dtype=np.int64)
        d = np.asarray(D, dtype=np.float64).reshape(n, k, 3)
        moves = np.abs(d).max(axis=2) > 0                                            # (n, k)
        touched = moves[:, f].any(axis=2)                                            # (n, faces)
        together = (touched.astype(np.int64) @ touched.T.astype(np.int64)) > 0
        pairs = np.argwhere(np.triu(together))
        # measured: 209 terms on 816 vertices and 1477 faces took a third of batch_normals' time
        limit = max_terms if max_terms is not None else 200 * len(f) // max(k, 1)
        if n + len(pairs) > limit:
            return None
        A = incidence(f, k, np.float64)
        e1_0 = mean[f[:, 1]] - mean[f[:, 0]]
        e2_0 = mean[f[:, 2]] - mean[f[:, 0]]
        e1 = d[:, f[:, 1]] - d[:, f[:, 0]]                                           # (n, faces, 3)
        e2 = d[:, f[:, 2]] - d[:, f[:, 0]]

        def spread(face_normals: np.ndarray) -> np.ndarray:  # (m, faces, 3) -> (m, 3k)
            m = len(face_normals)
            summed = A @ face_normals.transpose(1, 0, 2).reshape(len(f), 3 * m)
            return summed.reshape(k, m, 3).transpose(1, 0, 2).reshape(m, 3 * k)

        b0 = spread(np.cross(e1_0, e2_0)[None])[0]
        b1 = spread(np.cross(e1, e2_0[None]) + np.cross(e1_0[None], e2))
        i, j = pairs[:, 0], pairs[:, 1]
        quad = np.cross(e1[i], e2[j])
        off = i != j
        quad[off] += np.cross(e1[j[off]], e2[i[off]])
        b2 = spread(quad) if len(pairs) else np.zeros((0, 3 * k))
        return cls(pairs, b0.astype(np.float32), b1.astype(np.float32), b2.astype(np.float32))

    def normals(self, C: np.ndarray) -> np.ndarray:
        """C: (b, n) -> unit normals (b, k, 3) float32 (a vertex on no face gets (0, 0, 0))."""
        C = np.asarray(C, dtype=np.float32)
        N = self.b0 + C @ self.b1
        if len(self.pairs):
            N += (C[:, self.pairs[:, 0]] * C[:, self.pairs[:, 1]]) @ self.b2
        N = N.reshape(len(C), -1, 3)
        norm = np.sqrt(np.einsum("bkd,bkd->bk", N, N))[..., None]
        norm[norm == 0] = 1.0
        return N / norm


# The tile shaders light with render's LIGHT_TERMS, per pixel, or per vertex for small tiles.
_TILE_VERTEX_SHADER = """
#version 330
uniform sampler2D u_motion;   // per tile a row of texels: scale * R rows with t, placement
uniform mat4 u_proj;
uniform mat3 u_cam_rot;
uniform vec3 u_cam_trans;
uniform int u_n_vertices;
uniform int u_first;
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
out vec3 v_world;
out vec3 v_normal;
out vec2 v_uv;
out float gl_ClipDistance[4];
#ifdef VERTEX_LIGHTING
uniform vec3 u_light_dir;
uniform float u_intensity;
uniform float u_ambient;
uniform float u_specular;
uniform vec3 u_eye;
out float v_shade;
out float v_spec;
LIGHT_TERMS
#endif
void main() {
    // the tiles of a draw call stand one after another in its vertex buffer
    int k = u_first + gl_VertexID / u_n_vertices;
    vec4 r0 = texelFetch(u_motion, ivec2(0, k), 0);
    vec4 r1 = texelFetch(u_motion, ivec2(1, k), 0);
    vec4 r2 = texelFetch(u_motion, ivec2(2, k), 0);
    vec4 place = texelFetch(u_motion, ivec2(3, k), 0);
    vec3 world = vec3(dot(r0.xyz, in_pos), dot(r1.xyz, in_pos), dot(r2.xyz, in_pos)) + vec3(r0.w, r1.w, r2.w);
    vec4 clip = u_proj * vec4(u_cam_rot * world + u_cam_trans, 1.0);
    // the tile's own clip volume, then moved to its rectangle of the framebuffer
    gl_ClipDistance[0] = clip.w + clip.x;
    gl_ClipDistance[1] = clip.w - clip.x;
    gl_ClipDistance[2] = clip.w + clip.y;
    gl_ClipDistance[3] = clip.w - clip.y;
    gl_Position = vec4(clip.x * place.x + clip.w * place.z, clip.y * place.y + clip.w * place.w,
                       clip.z, clip.w);
    v_world = world;
    v_normal = vec3(dot(r0.xyz, in_normal), dot(r1.xyz, in_normal), dot(r2.xyz, in_normal));
    v_uv = in_uv;
#ifdef VERTEX_LIGHTING
    vec3 n = normalize(v_normal);
    if (dot(n, u_eye - world) < 0.0) n = -n;  // the side the eye sees, as gl_FrontFacing per pixel
    vec2 lit = light_terms(n, world);
    v_shade = u_ambient + u_intensity * lit.x;
    v_spec = lit.y;
#endif
}
"""

_TILE_VERTEX_LIT_FRAGMENT_SHADER = """
#version 330
uniform sampler2D u_tex;
uniform vec3 u_light_color;
in vec2 v_uv;
in float v_shade;
in float v_spec;
out vec4 f_color;
void main() {
    vec3 albedo = texture(u_tex, vec2(v_uv.x, 1.0 - v_uv.y)).rgb;
    f_color = vec4(clamp(albedo * v_shade * u_light_color + v_spec * u_light_color, 0.0, 1.0), 1.0);
}
"""

_TILE_FRAGMENT_SHADER = """
#version 330
uniform sampler2D u_tex;
uniform vec3 u_light_dir;
uniform vec3 u_light_color;
uniform float u_intensity;
uniform float u_ambient;
uniform float u_specular;
uniform vec3 u_eye;
in vec3 v_world;
in vec3 v_normal;
in vec2 v_uv;
out vec4 f_color;
LIGHT_TERMS
void main() {
    vec3 n = normalize(v_normal);
    if (!gl_FrontFacing) n = -n;
    vec2 lit = light_terms(n, v_world);
    vec3 albedo = texture(u_tex, vec2(v_uv.x, 1.0 - v_uv.y)).rgb;
    vec3 c = albedo * (u_ambient + u_intensity * lit.x) * u_light_color + lit.y * u_light_color;
    f_color = vec4(clamp(c, 0.0, 1.0), 1.0);
}
"""

_TILE_VERTEX_SHADER = _TILE_VERTEX_SHADER.replace("LIGHT_TERMS", LIGHT_TERMS)
_TILE_FRAGMENT_SHADER = _TILE_FRAGMENT_SHADER.replace("LIGHT_TERMS", LIGHT_TERMS)

_GL_CLIP_DISTANCE0 = 0x3000
_MOTION_TEXELS = 4


@dataclass(frozen=True, eq=False)
class Tile:
    """One mesh drawn into one tile of a page.

    mesh: in its own frame; camera: the tile's view, whose width and height are the tile's size;
    origin: (x, y) pixel of the tile's top-left corner in the page (row 0 at the top);
    rotation (3, 3), translation (3,), scale: the motion ``x' = scale * R @ x + t`` into the
    camera's world frame; vertices, normals: (n, 3) float32 to draw instead of the mesh's own
    (same topology, uv and texture), None to draw the mesh as it is; cull: leave out the
    triangles facing away (they cost the software rasteriser about as much as the others; see
    ``TileRenderer.back_faces_show`` for when that changes nothing)."""

    mesh: Mesh
    camera: Camera
    origin: tuple[int, int]
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0
    vertices: np.ndarray | None = None
    normals: np.ndarray | None = None
    cull: bool = False


class _Batch:
    """GL objects drawing up to ``capacity`` copies of one triangulation in one call: a dynamic
    vertex buffer of the copies one after another, and static uv and index buffers of them."""

    def __init__(self, ctx, program, faces: np.ndarray, uv: np.ndarray, capacity: int):
        n = len(uv)
        self.faces, self.uv, self.capacity, self.n_vertices = faces, uv, capacity, n
        offsets = (np.arange(capacity, dtype=np.int64) * n)[:, None, None]
        indices = (np.asarray(faces, dtype=np.int64)[None] + offsets).astype("i4")
        self.ibo = ctx.buffer(indices.tobytes())
        self.uvbo = ctx.buffer(np.tile(np.asarray(uv, dtype="f4"), (capacity, 1)).tobytes())
        self.vbo = ctx.buffer(reserve=max(capacity * n * 24, 4), dynamic=True)
        self.vao = ctx.vertex_array(program, [(self.vbo, "3f 3f", "in_pos", "in_normal"),
                                              (self.uvbo, "2f", "in_uv")],
                                    index_buffer=self.ibo, index_element_size=4)

    def release(self) -> None:
        for obj in (self.vao, self.vbo, self.uvbo, self.ibo):
            obj.release()


def pack(sizes: Sequence[tuple[int, int]], limit: int | None = None
         ) -> tuple[list[tuple[int, int]], tuple[int, int]]:
    """Shelves for rectangles of ``sizes`` [(w, h), ...], in order, each shelf at most ``limit``
    wide (default: a near-square area) -> ((x, y) of each, (width, height) of the area)."""
    if not sizes:
        return [], (0, 0)
    wmax = max(w for w, _ in sizes)
    limit = max(limit, wmax) if limit is not None else wmax * math.ceil(math.sqrt(len(sizes)))
    places, x, y, shelf, width = [], 0, 0, 0, 0
    for w, h in sizes:
        if x > 0 and x + w > limit:
            x, y, shelf = 0, y + shelf, 0
        places.append((x, y))
        x += w
        shelf = max(shelf, h)
        width = max(width, x)
    return places, (width, y + shelf)


class TileRenderer:
    """Draws passes of tiles into a page kept on the CPU; program, textures, and per
    triangulation the buffers of its batches are its own (the GL context is the Renderer's).
    GL contexts belong to one thread: draw from the thread that first drew. trilinear: sample
    textures as ``Renderer.render`` does (True) or bilinearly from the nearest mip level (False);
    vertex_lighting: light each vertex and blend across the triangle (a quarter less of the
    software rasteriser's time at 160x120, where a triangle covers a few pixels) instead of
    lighting each pixel as ``Renderer.render`` does; release_gil: make the draw calls and wait
    for the rasteriser through ctypes, which lets go of Python's lock (moderngl holds it), so
    that other threads (the network's callbacks, which stamp each frame's arrival) run during
    a pass instead of after it: with passes of 16 tiles, a thread waking every 0.6 ms waited a
    median 3 ms for the lock with False and under 0.1 ms with True; the pixels are the same."""

    def __init__(self, renderer: Renderer | None = None, trilinear: bool = False,
                 vertex_lighting: bool = False, release_gil: bool = True):
        self.renderer = renderer if renderer is not None else default_renderer()
        self.trilinear = trilinear
        self.vertex_lighting = vertex_lighting
        self.ctx = self.renderer.ctx
        # only where the ctypes entry points reach this very context (else moderngl's calls)
        self.release_gil = release_gil and _reaches(self.ctx)
        if vertex_lighting:
            vs = _TILE_VERTEX_SHADER.replace("#version 330\n", "#version 330\n#define VERTEX_LIGHTING\n", 1)
            self.program = self.ctx.program(vertex_shader=vs,
                                            fragment_shader=_TILE_VERTEX_LIT_FRAGMENT_SHADER)
        else:
            self.program = self.ctx.program(vertex_shader=_TILE_VERTEX_SHADER,
                                            fragment_shader=_TILE_FRAGMENT_SHADER)
        self._page: np.ndarray | None = None   # the background, and the tiles not yet laid on it
        self._shown: dict[tuple[int, int], np.ndarray] = {}   # origin -> picture drawn last
        self._fbos: OrderedDict[tuple[int, int], tuple] = OrderedDict()
        self._batches: OrderedDict[tuple[int, int], _Batch] = OrderedDict()
        self._textures: OrderedDict[int, tuple[np.ndarray, object]] = OrderedDict()
        self._motion = None
        # the last pass's seconds: in GL calls (vertex upload, draw calls), in its read-back (the
        # software rasteriser finishing the pass, then the copy)
        self.last_times: tuple[float, float] = (0.0, 0.0)

    @property
    def page(self) -> tuple[int, int] | None:
        """(width, height) of the page now, None before the first ``resize``."""
        return None if self._page is None else (self._page.shape[1], self._page.shape[0])

    def resize(self, page: tuple[int, int], background=(0, 0, 0)) -> bool:
        """Use a page of ``page`` = (width, height) pixels, filled with ``background`` when new;
        True when it is new (what the old page showed is gone)."""
        if page[0] < 1 or page[1] < 1:
            raise RenderError(f"a page needs a positive size, got {page}")
        if self.page == tuple(page):
            return False
        self._page = np.empty((page[1], page[0], 3), np.uint8)
        self._page[:] = np.asarray(background, dtype=np.uint8)
        self._shown = {}
        return True

    def prepare(self, mesh: Mesh) -> None:
        """Upload ``mesh``'s texture and make its batch before the first pass needs them."""
        self._texture(mesh.texture)
        self._batch(mesh, 1)

    def reserve(self, mesh: Mesh, count: int) -> None:
        """Make ``mesh``'s batch hold ``count`` copies now rather than in the first pass that
        draws that many."""
        self._texture(mesh.texture)
        self._batch(mesh, count)

    def rehearse(self, tiles: Sequence[Tile], light: Light | None = None) -> None:
        """Draw ``tiles`` into a scratch framebuffer and throw the pictures away (the page is
        untouched): what the first pass of new buffers costs the GL is paid now."""
        if tiles:
            self._pass(tiles, light, (0, 0, 0), 0.05, 20.0)

    def reserve_framebuffers(self, sizes: Sequence[tuple[int, int]]) -> None:
        """Make (and clear once) a scratch framebuffer of each (width, height), as passes of
        those sizes would; at most the 16 kept are made."""
        for size in list(sizes)[-16:]:
            self._framebuffer(tuple(size)).clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        # the clears run now (the software rasteriser defers them to the next pass otherwise)
        if self.release_gil:
            _finish_without_gil()
        else:
            self.ctx.finish()

    def _framebuffer(self, size: tuple[int, int]):
        fbo = self._fbos.get(size)
        if fbo is not None:
            self._fbos.move_to_end(size)
            return fbo[0]
        color = self.ctx.renderbuffer(size, 4)
        depth = self.ctx.depth_renderbuffer(size)
        self._fbos[size] = (self.ctx.framebuffer(color_attachments=[color], depth_attachment=depth),
                            color, depth)
        while len(self._fbos) > 16:
            _, old = self._fbos.popitem(last=False)
            for obj in old:
                obj.release()
        return self._fbos[size][0]

    def _batch(self, mesh: Mesh, count: int) -> _Batch:
        key = (id(mesh.faces), id(mesh.uv))
        batch = self._batches.get(key)
        if batch is not None and (batch.faces is not mesh.faces or batch.uv is not mesh.uv):
            batch.release()
            batch = None
        if batch is None or batch.capacity < count:
            capacity = max(count, 2 * batch.capacity if batch is not None else 1)
            if batch is not None:
                batch.release()
            batch = _Batch(self.ctx, self.program, mesh.faces, mesh.uv, capacity)
        self._batches[key] = batch
        self._batches.move_to_end(key)
        while len(self._batches) > 32:
            _, old = self._batches.popitem(last=False)
            old.release()
        return batch

    def _motion_texture(self, rows: np.ndarray):
        n = len(rows)
        if self._motion is None or self._motion.height < n:
            height = max(n, 2 * self._motion.height if self._motion is not None else 64)
            if self._motion is not None:
                self._motion.release()
            self._motion = self.ctx.texture((_MOTION_TEXELS, height), 4, dtype="f4")
            self._motion.filter = (self.ctx.NEAREST, self.ctx.NEAREST)
        self._motion.write(np.ascontiguousarray(rows, dtype="f4").tobytes(),
                           viewport=(0, 0, _MOTION_TEXELS, n))
        return self._motion

    def draw(self, tiles: Sequence[Tile], light: Light | None = None, background=(0, 0, 0),
             near: float = 0.05, far: float = 20.0) -> list[np.ndarray]:
        """Draw each tile into its place of the page (call ``resize`` first). Returns each tile's
        (height, width, 3) uint8 RGB picture, row 0 at the top, in the order of ``tiles``
        (read-only views of one array made for this pass). near, far: the depth range (m) of
        every camera."""
        if self._page is None:
            raise RenderError("give the page a size with resize() before drawing into it")
        if not tiles:
            return []
        ph, pw = self._page.shape[:2]
        for tile in tiles:
            x, y = tile.origin
            w, h = tile.camera.width, tile.camera.height
            if x < 0 or y < 0 or x + w > pw or y + h > ph:
                raise RenderError(f"a {w}x{h} tile at {tile.origin} does not fit the {pw}x{ph} page")
        pictures = self._pass(tiles, light, background, near, far)
        for tile, picture in zip(tiles, pictures, strict=True):
            self._shown[tile.origin] = picture
        if len({id(p.base) for p in self._shown.values()}) > 8:
            self._lay()  # each pass's pictures are views of its own array: keep few alive
        return pictures

    def back_faces_show(self, tiles: Sequence[Tile], light: Light | None = None,
                        background=(0, 0, 0), tolerance: float = 1e-3) -> bool:
        """Whether culling the triangles facing away changes the pictures of ``tiles`` (say, a
        few poses of an avatar) in more than ``tolerance`` of their pixels (a closed head: no;
        an open mouth without a back wall, or a one-sided cloth: yes). The page is untouched."""
        if not tiles:
            return False
        plain = self._pass([replace(t, cull=False) for t in tiles], light, background, 0.05, 20.0)
        culled = self._pass([replace(t, cull=True) for t in tiles], light, background, 0.05, 20.0)
        changed = sum(int((np.abs(a.astype(np.int16) - b).max(axis=2) > 8).sum())
                      for a, b in zip(plain, culled, strict=True))
        return changed > tolerance * sum(a.shape[0] * a.shape[1] for a in plain)

    def _pass(self, tiles: Sequence[Tile], light: Light | None, background, near: float,
              far: float) -> list[np.ndarray]:
        started = time.perf_counter()
        light = light if light is not None else Light()
        # tiles of one triangulation, texture, camera and culling go in one draw call, in
        # consecutive rows of the motion texture
        groups: dict[tuple, list[int]] = {}
        for i, tile in enumerate(tiles):
            m = tile.mesh
            key = (id(m.faces), id(m.uv), id(m.texture), id(tile.camera), bool(tile.cull))
            groups.setdefault(key, []).append(i)
        order = [i for members in groups.values() for i in members]
        # shelves as wide as the page: passes of equal tiles then come in few sizes, and a
        # framebuffer of each size is made once
        page_width = self._page.shape[1] if self._page is not None else None
        places, size = pack([(tiles[i].camera.width, tiles[i].camera.height) for i in order], page_width)
        fbo = self._framebuffer(size)
        # each tile's motion and place in one row of the motion texture, all rows at once
        ordered = [tiles[i] for i in order]
        rows = np.zeros((len(order), _MOTION_TEXELS, 4), np.float32)
        scale = np.array([float(t.scale) for t in ordered])
        rows[:, :3, :3] = scale[:, None, None] * np.array([t.rotation for t in ordered], dtype=np.float64)
        rows[:, :3, 3] = np.array([t.translation for t in ordered], dtype=np.float64)
        wh = np.array([(t.camera.width, t.camera.height) for t in ordered], dtype=np.float64)
        xy = np.array(places, dtype=np.float64)
        # GL row y is picture row y: the projection's y flip puts row 0 at the top
        rows[:, 3, :2] = wh / size
        rows[:, 3, 2:] = (wh + 2 * xy) / size - 1.0
        ctx, prog = self.ctx, self.program
        fbo.use()
        ctx.viewport = (0, 0, *size)
        fbo.clear(*(float(c) / 255.0 for c in background), 1.0, depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        ctx.front_face = "cw"  # as Renderer.render: the projection's y flip mirrors the screen
        for c in range(4):
            ctx.enable_direct(_GL_CLIP_DISTANCE0 + c)
        try:
            self._motion_texture(rows.reshape(len(order), -1)).use(location=1)
            prog["u_motion"].value = 1
            prog["u_tex"].value = 0
            for name, value in (("u_light_dir", light.direction), ("u_light_color", light.color),
                                ("u_intensity", light.intensity), ("u_ambient", light.ambient),
                                ("u_specular", light.specular)):
                prog[name].value = value
            first = 0
            for members in groups.values():
                lead = tiles[members[0]]
                m, cam = lead.mesh, lead.camera
                count = len(members)
                if len(m.faces):
                    batch = self._batch(m, count)
                    data = np.empty((count, len(m.uv), 6), np.float32)
                    for j, i in enumerate(members):
                        t = tiles[i]
                        data[j, :, :3] = t.mesh.vertices if t.vertices is None else t.vertices
                        data[j, :, 3:] = t.mesh.normals if t.normals is None else t.normals
                    batch.vbo.write(data.tobytes())
                    prog["u_proj"].write(projection_matrix(cam, near, far).T.astype("f4").tobytes())
                    prog["u_cam_rot"].write(cam.R.T.astype("f4").tobytes())
                    prog["u_cam_trans"].value = tuple(float(v) for v in cam.t)
                    prog["u_eye"].value = tuple(float(v) for v in cam.center)
                    prog["u_n_vertices"].value = batch.n_vertices
                    prog["u_first"].value = first
                    self._texture(m.texture).use(location=0)
                    if lead.cull:
                        ctx.enable(ctx.CULL_FACE)
                    n_indices = 3 * len(m.faces) * count
                    draw = gl_draw() if self.release_gil else None
                    if draw is None:
                        batch.vao.render(vertices=n_indices)
                    else:  # the same draw call, through ctypes: the vertex work without the GIL
                        draw(prog.glo, batch.vao.glo, n_indices)
                    if lead.cull:
                        ctx.disable(ctx.CULL_FACE)
                first += count
        finally:
            for c in range(4):
                ctx.disable_direct(_GL_CLIP_DISTANCE0 + c)
        # one read of the whole scratch framebuffer (RGBA is Mesa's fast path), one conversion
        submitted = time.perf_counter()
        if self.release_gil:
            _finish_without_gil()
        rgba = np.frombuffer(fbo.read(components=4, alignment=1), dtype=np.uint8).reshape(size[1], size[0], 4)
        rgb = cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)
        rgb.setflags(write=False)
        out: list[np.ndarray | None] = [None] * len(tiles)
        for i, (x, y) in zip(order, places, strict=True):
            out[i] = rgb[y:y + tiles[i].camera.height, x:x + tiles[i].camera.width]
        self.last_times = (submitted - started, time.perf_counter() - submitted)
        return out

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
        self._lay()
        return self._page.copy()

    def _lay(self) -> None:
        """Copy the pictures drawn since the last time onto the page."""
        for (x, y), picture in self._shown.items():
            self._page[y:y + picture.shape[0], x:x + picture.shape[1]] = picture
        self._shown = {}

    def release(self) -> None:
        for b in self._batches.values():
            b.release()
        self._batches.clear()
        for _, t in self._textures.values():
            t.release()
        self._textures.clear()
        for objs in self._fbos.values():
            for obj in objs:
                obj.release()
        self._fbos.clear()
        if self._motion is not None:
            self._motion.release()
            self._motion = None
        self.program.release()
        self._page, self._shown = None, {}


@functools.cache
def gl_finish():
    """glFinish of the process's GL library through ctypes, which lets go of Python's lock
    during the call (moderngl holds it); None where the library cannot be found."""
    lib = _gl_library()
    fn = getattr(lib, "glFinish", None) if lib is not None else None
    if fn is None:
        return None
    fn.argtypes, fn.restype = [], None
    return fn


@functools.cache
def gl_draw():
    """A function (program, vertex array, n_indices) drawing that many 32-bit indexed triangles
    of the vertex array with the program, as moderngl's ``VertexArray.render`` does, through
    ctypes (so without holding Python's lock while the software rasteriser runs the vertex
    shaders); None where the GL library cannot be found."""
    lib = _gl_library()
    try:
        use, bind, elements = lib.glUseProgram, lib.glBindVertexArray, lib.glDrawElements
    except AttributeError:  # (None has none of them either)
        return None
    use.argtypes, use.restype = [ctypes.c_uint], None
    bind.argtypes, bind.restype = [ctypes.c_uint], None
    elements.argtypes, elements.restype = [ctypes.c_uint, ctypes.c_int, ctypes.c_uint, ctypes.c_void_p], None

    def draw(program: int, vertex_array: int, n_indices: int) -> None:
        use(program)
        bind(vertex_array)
        elements(0x0004, n_indices, 0x1405, None)  # GL_TRIANGLES, GL_UNSIGNED_INT, from index 0

    return draw


@functools.cache
def _gl_library():
    for name in (ctypes.util.find_library("GL"), "libGL.so.1", ctypes.util.find_library("OpenGL")):
        if not name:
            continue
        try:
            return ctypes.CDLL(name)
        except OSError:
            continue
    return None


def _reaches(ctx) -> bool:
    """Whether GL calls through ctypes land in ``ctx``, the current context: the renderer
    string read through them is the one moderngl reads."""
    lib = _gl_library()
    if lib is None or gl_finish() is None or gl_draw() is None:
        return False
    try:
        get = lib.glGetString
    except AttributeError:
        return False
    get.argtypes, get.restype = [ctypes.c_uint], ctypes.c_char_p
    got = get(0x1F01)  # GL_RENDERER
    return got is not None and got.decode("utf-8", "replace") == str(ctx.info["GL_RENDERER"])


def _finish_without_gil() -> None:
    """Wait for the GL work queued so far (the software rasteriser's threads finishing a pass)
    without holding Python's lock, so that other threads (the network's callbacks) run
    meanwhile; the read-back after it only copies."""
    fn = gl_finish()
    if fn is not None:
        fn()


def cluster_lod(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, cell: float,
                uv_cell: float = 1.0 / 64, shapes: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """A coarser level of detail by vertex clustering: vertices sharing a ``cell``-sized (m) cube
    and a ``uv_cell``-sized texture square (so texture seams stay apart) merge into the one
    nearest their mean; faces that collapse go. With ``shapes``, the same vertices in other
    expressions, vertices merge only where they also move alike in every shape (their moves,
    rounded to cells, are equal): lips that touch at rest but part when the mouth opens stay
    apart, while what an expression moves as one (or leaves still) is clustered as at rest.

    vertices: (n, 3); faces: (f, 3); uv: (n, 2); shapes: (s, n, 3) or None. Returns (keep (k,)
    int64 indices of the kept vertices, lod_faces (g, 3) int32 indices into ``keep``). Every kept
    vertex is an original one, so anything linear in the vertices (a vertex map) stays linear."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if cell <= 0:
        return np.arange(len(v)), f.astype(np.int32)
    others = [] if shapes is None else [np.round((np.asarray(x, dtype=np.float64) - v) / cell)
                                         for x in shapes]
    key = np.concatenate([np.floor(v / cell), *others,
                          np.floor(np.asarray(uv, dtype=np.float64) / uv_cell)], axis=1).astype(np.int64)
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


def texture_detail(texture: np.ndarray, uv: np.ndarray, level: int = 3) -> np.ndarray:
    """How much texture detail surrounds each vertex: the gradient magnitude (levels of 255 per
    texel of mip level ``level``) of the grey texture at that level, blurred over a few texels
    and sampled at each vertex's uv. texture: (h, w, 3) uint8; uv: (n, 2) -> (n,) float64."""
    grey = cv2.cvtColor(np.ascontiguousarray(texture, dtype=np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
    for _ in range(max(int(level), 0)):
        if min(grey.shape) < 4:
            break
        grey = cv2.resize(grey, (grey.shape[1] // 2, grey.shape[0] // 2), interpolation=cv2.INTER_AREA)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    mag = cv2.GaussianBlur(np.sqrt(gx * gx + gy * gy), (0, 0), 1.5)
    h, w = mag.shape
    uv = np.asarray(uv, dtype=np.float64)
    cols = np.clip(np.round(uv[:, 0] * (w - 1)), 0, w - 1).astype(np.int64)
    rows = np.clip(np.round((1.0 - uv[:, 1]) * (h - 1)), 0, h - 1).astype(np.int64)
    return mag[rows, cols].astype(np.float64)


def _plane_quadrics(P: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per shape and face the plane (unit normal, offset) as a 4x4 quadric, and the unit normals.
    P: (s, n, 3); faces: (f, 3) -> ((s, f, 4, 4), (s, f, 3))."""
    a = P[:, faces[:, 1]] - P[:, faces[:, 0]]
    b = P[:, faces[:, 2]] - P[:, faces[:, 0]]
    nrm = np.cross(a, b)
    length = np.linalg.norm(nrm, axis=2, keepdims=True)
    nrm = nrm / np.where(length > 0, length, 1.0)
    plane = np.concatenate([nrm, -np.einsum("sfd,sfd->sf", nrm, P[:, faces[:, 0]])[..., None]], axis=2)
    return plane[..., :, None] * plane[..., None, :], nrm


def simplify_lod(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, tolerance: float,
                 shapes: np.ndarray | None = None, detail: np.ndarray | None = None,
                 detail_weight: float = 0.25, min_faces: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """A coarser level of detail by quadric-error edge collapses (Garland and Heckbert's
    quadrics, each collapse moving a vertex onto a neighbour, so every kept vertex is an
    original one and anything linear in the vertices stays linear), scored over the rest shape
    and every expression: a collapse costs the largest, over the shapes, squared distance (m^2)
    of the kept vertex from the planes of the faces the removed vertices had, so what an
    expression moves apart (lips, eyelids) keeps its detail. Collapses go cheapest first until
    the next one would cost more than ``tolerance``^2 (m).

    Borders (edges of one face, as openings and texture seams are) only collapse along
    themselves, against planes standing on them; the two vertices of a texture seam (two at one
    place) collapse only together, along the seam on both of its sides, so it cannot open (three
    or more at one place are kept); a collapse that would turn a face over, in any shape, or
    join two sheets (the edge's ends sharing more neighbours than its faces' corners) is not
    made. detail: (n,) texture detail per vertex (``texture_detail``); a vertex's errors weigh
    ``1 + detail_weight * detail`` as much, so painted edges keep more triangles (measured on
    the studio avatars at 160x120: at equal triangle counts no smaller picture error than
    without, so the renderer leaves it out).

    vertices: (n, 3); faces: (f, 3); uv: (n, 2); shapes: (s, n, 3) or None; tolerance in metres
    (0 or less: every triangle). Returns (keep (k,) int64 indices of the kept vertices, in
    increasing order, lod_faces (g, 3) int32 indices into ``keep``), as ``cluster_lod``."""
    import heapq

    v0 = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = len(v0)
    if np.asarray(uv).shape != (n, 2):
        raise RenderError(f"uv must be ({n}, 2), got {np.asarray(uv).shape}")
    if tolerance <= 0 or len(f) == 0:
        return _compact(f, n)
    if shapes is not None and (np.ndim(shapes) != 3 or np.shape(shapes)[1:] != (n, 3)):
        raise RenderError(f"shapes must be (s, {n}, 3), got {np.shape(shapes)}")
    P = v0[None] if shapes is None else np.concatenate([v0[None], np.asarray(shapes, dtype=np.float64)])
    s_count = len(P)
    weight = np.ones(n) if detail is None else 1.0 + detail_weight * np.asarray(detail, dtype=np.float64)
    fq, fn = _plane_quadrics(P, f)                                   # (s, f, 4, 4), (s, f, 3)
    Q = np.asarray(incidence(f, n) @ fq.transpose(1, 0, 2, 3).reshape(len(f), -1)).reshape(n, s_count, 4, 4)
    # borders: edges of one face, each held by a plane through it upright on its face
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e_face = np.tile(np.arange(len(f)), 3)
    key = np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1])
    uniq, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    single = counts[inv] == 1
    be, bf = e[single], e_face[single]
    border_edges = {(int(min(a, b)), int(max(a, b))) for a, b in be}
    on_border = np.zeros(n, bool)
    on_border[be.reshape(-1)] = True
    if len(be):
        d = P[:, be[:, 1]] - P[:, be[:, 0]]
        side = np.cross(d, fn[:, bf])
        length = np.linalg.norm(side, axis=2, keepdims=True)
        side = side / np.where(length > 0, length, 1.0)
        plane = np.concatenate([side, -np.einsum("sed,sed->se", side, P[:, be[:, 0]])[..., None]], axis=2)
        bq = 10.0 * plane[..., :, None] * plane[..., None, :]
        Q += np.asarray(incidence(be, n) @ bq.transpose(1, 0, 2, 3).reshape(len(be), -1)
                        ).reshape(n, s_count, 4, 4)
    Q *= weight[:, None, None, None]
    _, pos_inv, pos_count = np.unique(np.round(v0, 7), axis=0, return_inverse=True, return_counts=True)
    group = pos_inv.reshape(-1)
    locked = pos_count[group] > 1
    # the two sides of a seam (two vertices at one place) collapse together, along it
    twin = np.full(n, -1, np.int64)
    pairs = np.flatnonzero(pos_count == 2)
    if len(pairs):
        order = np.argsort(group, kind="stable")
        members = order[np.isin(group[order], pairs)].reshape(-1, 2)
        twin[members[:, 0]], twin[members[:, 1]] = members[:, 1], members[:, 0]
    Ph = np.concatenate([P, np.ones((s_count, n, 1))], axis=2)      # (s, n, 4)

    faces_now = f.tolist()
    alive = np.ones(len(f), bool)
    around: list[set[int]] = [set() for _ in range(n)]
    for i, tri in enumerate(faces_now):
        for c in tri:
            around[c].add(i)
    removed = np.zeros(n, bool)
    version = [0] * n
    limit = float(tolerance) ** 2

    def neighbours(u: int) -> set[int]:
        out = {c for i in around[u] for c in faces_now[i]}
        out.discard(u)
        return out

    def cost_of(u: int, targets: list[int]) -> np.ndarray:
        X = Ph[:, targets]                                               # (s, k, 4)
        return (np.matmul(X, Q[u]) * X).sum(axis=2).max(axis=0)

    def candidates(u: int) -> list[tuple[float, int]]:
        if removed[u] or not around[u] or (locked[u] and twin[u] < 0):
            return []
        nb = [w for w in neighbours(u)
              if not on_border[u] or (min(u, w), max(u, w)) in border_edges]
        if locked[u]:
            t = int(twin[u])
            nb = [w for w in nb if twin[w] >= 0 and (min(t, twin[w]), max(t, twin[w])) in border_edges]
            if not nb:
                return []
            cost = cost_of(u, nb) + cost_of(t, [int(twin[w]) for w in nb])
        elif nb:
            cost = cost_of(u, nb)
        else:
            return []
        return sorted(zip(cost.tolist(), nb, strict=True))

    def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                         a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                         a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)

    def valid(u: int, w: int) -> bool:
        shared = [i for i in around[u] if w in faces_now[i]]
        opposite = {c for i in shared for c in faces_now[i]} - {u, w}
        if neighbours(u) & neighbours(w) != opposite:
            return False
        moved = [faces_now[i] for i in around[u] if w not in faces_now[i]]
        if not moved:
            return True
        tri = np.array(moved)
        new = np.where(tri == u, w, tri)
        before = cross(P[:, tri[:, 1]] - P[:, tri[:, 0]], P[:, tri[:, 2]] - P[:, tri[:, 0]])
        after = cross(P[:, new[:, 1]] - P[:, new[:, 0]], P[:, new[:, 2]] - P[:, new[:, 0]])
        la = np.sqrt(np.einsum("smd,smd->sm", before, before))
        lb = np.sqrt(np.einsum("smd,smd->sm", after, after))
        ok = np.einsum("smd,smd->sm", before, after) > 0.2 * la * lb
        return bool(np.all(ok | (la == 0)) and np.all(lb > 0))

    heap: list[tuple[float, int, int]] = []
    options: dict[int, list[tuple[float, int]]] = {}

    def push(u: int) -> None:
        version[u] += 1
        options[u] = candidates(u)
        if options[u]:
            heapq.heappush(heap, (options[u][0][0], u, version[u]))

    for u in range(n):
        push(u)
    n_faces = len(f)
    while heap and n_faces > min_faces:
        cost, u, ver = heapq.heappop(heap)
        if ver != version[u] or removed[u]:
            continue
        if cost > limit:
            break
        w = options[u][0][1]
        moves = [(u, w)] if not locked[u] else [(u, w), (int(twin[u]), int(twin[w]))]
        if not all(valid(a, b) for a, b in moves):
            options[u].pop(0)
            if options[u]:
                heapq.heappush(heap, (options[u][0][0], u, ver))
            continue
        rings = set()
        for a, b in moves:
            rings |= neighbours(a)
            for i in list(around[a]):
                tri = faces_now[i]
                if b in tri:
                    alive[i] = False
                    n_faces -= 1
                    for c in tri:
                        around[c].discard(i)
                else:
                    tri[tri.index(a)] = b
                    around[b].add(i)
            around[a] = set()
            removed[a] = True
            Q[b] += Q[a]
        # only the rings of the removed vertices changed: their neighbours, and the quadrics kept
        for x in rings - {a for a, _ in moves}:
            push(x)
    return _compact(np.array(faces_now, dtype=np.int64).reshape(-1, 3)[alive], n)


def _compact(faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(f, 3) faces into n vertices -> (the used vertices' indices, in increasing order; the faces
    as indices into them, int32)."""
    used = np.unique(faces)
    remap = np.full(n, -1, np.int64)
    remap[used] = np.arange(len(used))
    return used, remap[faces].astype(np.int32)
