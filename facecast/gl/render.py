"""Draw textured, lit triangle meshes through a calibrated pinhole camera and read back RGB + depth.

The projection is built from the camera's K with OpenCV conventions, so a world point lands on
exactly the pixel ``Camera.project`` gives (pixel centres at integers, row 0 = top of the image).
Depth comes back as metric camera z: the fragment shader writes it to a float attachment next to
the colour (exact, no depth-buffer linearisation); the depth buffer only does the hidden-surface test.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import RenderError
from ..geometry import Camera
from ..mesh import Mesh
from .context import get_context

_VERTEX_SHADER = """
#version 330
uniform mat4 u_proj;
uniform mat3 u_rot;
uniform vec3 u_trans;
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
out vec3 v_world;
out vec3 v_normal;
out vec2 v_uv;
out float v_camz;
void main() {
    vec3 pc = u_rot * in_pos + u_trans;
    gl_Position = u_proj * vec4(pc, 1.0);
    v_camz = pc.z;
    v_world = in_pos;
    v_normal = in_normal;
    v_uv = in_uv;
}
"""

# Blinn-Phong of a unit normal at a world point: (diffuse, specular); the one lighting function of
# every shader here (the single renders and the batched tiles), spliced in where LIGHT_TERMS stands.
LIGHT_TERMS = """
vec2 light_terms(vec3 n, vec3 world) {
    vec3 l = normalize(u_light_dir);
    vec3 e = normalize(u_eye - world);
    float diffuse = max(dot(n, l), 0.0);
    vec3 h = normalize(l + e);
    return vec2(diffuse, diffuse > 0.0 ? u_specular * pow(max(dot(n, h), 0.0), 24.0) : 0.0);
}"""

_FRAGMENT_SHADER = """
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
in float v_camz;
layout(location = 0) out vec4 f_color;
// Camera z, interpolated perspective-correctly: the exact depth of the surface on the pixel's ray.
layout(location = 1) out float f_camz;
LIGHT_TERMS
void main() {
    vec3 n = normalize(v_normal);
    // Back faces show through openings (the mouth interior); light them from their own side.
    if (!gl_FrontFacing) n = -n;
    vec2 terms = light_terms(n, v_world);
    float diffuse = terms.x;
    float spec = terms.y;
    // Textures are uploaded top row first; uv has v = 1 at the top row.
    vec3 albedo = texture(u_tex, vec2(v_uv.x, 1.0 - v_uv.y)).rgb;
    vec3 c = albedo * (u_ambient + u_intensity * diffuse) * u_light_color + spec * u_light_color;
    f_color = vec4(clamp(c, 0.0, 1.0), 1.0);
    f_camz = v_camz;
}
""".replace("LIGHT_TERMS", LIGHT_TERMS)


@dataclass(frozen=True)
class Light:
    """A directional light plus ambient.

    direction: (3,) world-frame vector pointing from the scene towards the light (need not be unit);
    intensity: diffuse strength; ambient: ambient level; color: (3,) RGB in [0, 1];
    specular: strength of a weak Blinn-Phong highlight.
    """

    direction: tuple[float, float, float] = (0.35, 0.45, 1.0)
    intensity: float = 0.75
    ambient: float = 0.35
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    specular: float = 0.08

    def __post_init__(self) -> None:
        d = tuple(float(x) for x in self.direction)
        c = tuple(float(x) for x in self.color)
        if len(d) != 3 or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
            raise RenderError(f"light direction must be a finite non-zero 3-vector, got {self.direction}")
        if len(c) != 3:
            raise RenderError(f"light color must be an RGB triple, got {self.color}")
        object.__setattr__(self, "direction", d)
        object.__setattr__(self, "color", c)
        object.__setattr__(self, "intensity", float(self.intensity))
        object.__setattr__(self, "ambient", float(self.ambient))
        object.__setattr__(self, "specular", float(self.specular))


@dataclass(frozen=True, eq=False)
class RenderResult:
    """rgb: (h, w, 3) uint8, row 0 at the top; depth: (h, w) float32 camera z in metres, inf where empty."""

    rgb: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(h, w) bool: pixels covered by a mesh."""
        return np.isfinite(self.depth)


def projection_matrix(camera: Camera, near: float, far: float) -> np.ndarray:
    """(4, 4) float64 matrix taking OpenCV camera coordinates to GL clip coordinates.

    Window x = u + 0.5 and window y = v + 0.5, so GL's bottom-up read-back row v is image row v.
    """
    K = camera.K
    w, h = camera.width, camera.height
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * K[0, 0] / w
    P[0, 1] = 2.0 * K[0, 1] / w
    P[0, 2] = 2.0 * (K[0, 2] + 0.5) / w - 1.0
    P[1, 1] = 2.0 * K[1, 1] / h
    P[1, 2] = 2.0 * (K[1, 2] + 0.5) / h - 1.0
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def _depth_range(meshes: Sequence[Mesh], camera: Camera) -> tuple[float, float] | None:
    zmin, zmax = np.inf, -np.inf
    for m in meshes:
        if len(m.vertices) == 0:
            continue
        z = m.vertices.astype(np.float64) @ camera.R[2] + camera.t[2]
        zmin, zmax = min(zmin, float(z.min())), max(zmax, float(z.max()))
    if not np.isfinite(zmax) or zmax <= 1e-4:
        return None
    # A tight range keeps the 24-bit depth buffer precise to well under a micrometre at face distance.
    near = max(zmin * 0.95 - 1e-3, 1e-3, zmax * 1e-4)
    far = zmax * 1.05 + 1e-3
    return near, far


class _Cache:
    """A small identity-keyed LRU of GL objects; holds the key array so its id cannot be reused."""

    def __init__(self, size: int):
        self.size = size
        self.items: OrderedDict[int, tuple[np.ndarray, object]] = OrderedDict()

    def get(self, arr: np.ndarray, make):
        key = id(arr)
        hit = self.items.get(key)
        if hit is not None and hit[0] is arr:
            self.items.move_to_end(key)
            return hit[1]
        if hit is not None:
            hit[1].release()
        obj = make(arr)
        self.items[key] = (arr, obj)
        while len(self.items) > self.size:
            _, (_, old) = self.items.popitem(last=False)
            old.release()
        return obj


class Renderer:
    """Caches the program, textures, static buffers and framebuffers; each call is independent.

    Textures, index and uv buffers are keyed by the identity of the mesh's arrays (a head's
    expressions share them), vertex buffers are rewritten per call. GL contexts belong to one
    thread: render from the thread that first rendered.
    """

    def __init__(self, ctx=None):
        self.ctx = ctx if ctx is not None else get_context()
        self.program = self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self._textures = _Cache(32)
        self._indices = _Cache(32)
        self._uvs = _Cache(32)
        self._dynamic: list = []  # one growable vertex buffer per mesh slot
        self._fbos: dict[tuple[int, int], object] = {}

    def _texture(self, tex: np.ndarray):
        def make(a):
            t = self.ctx.texture((a.shape[1], a.shape[0]), 3, data=np.ascontiguousarray(a).tobytes(),
                                 alignment=1)
            t.build_mipmaps()
            t.filter = (self.ctx.LINEAR_MIPMAP_LINEAR, self.ctx.LINEAR)
            t.repeat_x = t.repeat_y = False
            return t
        return self._textures.get(tex, make)

    def _fbo(self, w: int, h: int):
        """(draw, colour-only, z-only) framebuffers of one size sharing their attachments."""
        fbos = self._fbos.get((w, h))
        if fbos is None:
            color = self.ctx.renderbuffer((w, h), 4)
            camz = self.ctx.renderbuffer((w, h), 1, dtype="f4")
            depth = self.ctx.depth_renderbuffer((w, h))
            fbos = (self.ctx.framebuffer(color_attachments=[color, camz], depth_attachment=depth),
                    self.ctx.framebuffer(color_attachments=[color], depth_attachment=depth),
                    self.ctx.framebuffer(color_attachments=[camz]))
            self._fbos[(w, h)] = fbos
        return fbos

    def _vertex_buffer(self, slot: int, data: bytes):
        while len(self._dynamic) <= slot:
            self._dynamic.append(self.ctx.buffer(reserve=max(len(data), 1), dynamic=True))
        buf = self._dynamic[slot]
        if buf.size != len(data):
            buf.orphan(len(data))
        buf.write(data)
        return buf

    # Cached GL objects of a mesh's static arrays, for drawers that manage their own framebuffers
    # and vertex buffers (facecast.gl.batch).
    def texture(self, tex: np.ndarray):
        """The cached GL texture of ``tex`` ((h, w, 3) uint8)."""
        return self._texture(tex)

    def index_buffer(self, faces: np.ndarray):
        """The cached GL index buffer of ``faces`` ((f, 3) int)."""
        return self._indices.get(faces, lambda a: self.ctx.buffer(a.astype("i4").tobytes()))

    def uv_buffer(self, uv: np.ndarray):
        """The cached GL buffer of ``uv`` ((n, 2) float)."""
        return self._uvs.get(uv, lambda a: self.ctx.buffer(a.astype("f4").tobytes()))

    def render(self, meshes: Mesh | Sequence[Mesh], camera: Camera, light: Light | None = None,
               background=(0, 0, 0)) -> RenderResult:
        """Draw world-frame meshes seen by ``camera``.

        background: (r, g, b) in 0..255 or a (camera.height, camera.width, 3) uint8 image.
        Returns a RenderResult of size camera.height x camera.width.
        """
        if isinstance(meshes, Mesh):
            meshes = [meshes]
        light = light if light is not None else Light()
        w, h = camera.width, camera.height
        bg_image = None
        if isinstance(background, np.ndarray) and background.ndim == 3:
            if background.shape != (h, w, 3):
                raise RenderError(f"background image must be ({h}, {w}, 3), got {background.shape}")
            bg_image = np.asarray(background, dtype=np.uint8)
            clear = (0.0, 0.0, 0.0)
        else:
            bg = tuple(float(x) for x in background)
            if len(bg) != 3:
                raise RenderError(f"background must be an (r, g, b) triple or an image, got {background!r}")
            clear = tuple(c / 255.0 for c in bg)

        ctx = self.ctx
        fbo, color_fbo, camz_fbo = self._fbo(w, h)
        color_fbo.clear(*clear, 1.0, depth=1.0)
        camz_fbo.clear(float("inf"), 0.0, 0.0, 0.0)  # float targets keep the unclamped clear value
        fbo.use()
        ctx.viewport = (0, 0, w, h)
        rng = _depth_range(meshes, camera)
        near, far = rng if rng is not None else (0.1, 1.0)
        if rng is not None:
            ctx.enable(ctx.DEPTH_TEST)
            ctx.disable(ctx.CULL_FACE)
            # The y flip of projection_matrix mirrors the screen, so counter-clockwise outside faces
            # arrive clockwise in window coordinates.
            ctx.front_face = "cw"
            prog = self.program
            prog["u_proj"].write(projection_matrix(camera, near, far).T.astype("f4").tobytes())
            prog["u_rot"].write(camera.R.T.astype("f4").tobytes())
            prog["u_trans"].value = tuple(float(x) for x in camera.t)
            prog["u_eye"].value = tuple(float(x) for x in camera.center)
            prog["u_light_dir"].value = light.direction
            prog["u_light_color"].value = light.color
            prog["u_intensity"].value = light.intensity
            prog["u_ambient"].value = light.ambient
            prog["u_specular"].value = light.specular
            prog["u_tex"].value = 0
            for slot, m in enumerate(meshes):
                if len(m.faces) == 0:
                    continue
                vdata = np.concatenate([m.vertices, m.normals], axis=1).astype("f4").tobytes()
                vbo = self._vertex_buffer(slot, vdata)
                ibo = self._indices.get(m.faces, lambda a: ctx.buffer(a.astype("i4").tobytes()))
                uvbo = self._uvs.get(m.uv, lambda a: ctx.buffer(a.astype("f4").tobytes()))
                self._texture(m.texture).use(location=0)
                vao = ctx.vertex_array(prog, [(vbo, "3f 3f", "in_pos", "in_normal"), (uvbo, "2f", "in_uv")],
                                       index_buffer=ibo, index_element_size=4)
                vao.render()
                vao.release()
        # RGBA and single-float reads are Mesa's fast paths (an RGB read converts on the CPU).
        rgba = np.frombuffer(fbo.read(components=4, attachment=0, alignment=1), dtype=np.uint8)
        rgb = cv2.cvtColor(rgba.reshape(h, w, 4), cv2.COLOR_RGBA2RGB)
        depth = np.frombuffer(fbo.read(components=1, attachment=1, alignment=1, dtype="f4"),
                              dtype=np.float32).reshape(h, w)
        if bg_image is not None:
            np.copyto(rgb, bg_image, where=np.isinf(depth)[:, :, None])
        rgb.setflags(write=False)
        return RenderResult(rgb=rgb, depth=depth)


_default: Renderer | None = None


def default_renderer() -> Renderer:
    """The process's shared Renderer (created on first use, with the process's GL context)."""
    global _default
    if _default is None:
        _default = Renderer()
    return _default


def render(meshes: Mesh | Sequence[Mesh], camera: Camera, light: Light | None = None,
           background=(0, 0, 0)) -> RenderResult:
    """Draw world-frame meshes through ``camera`` with the shared Renderer; see Renderer.render."""
    return default_renderer().render(meshes, camera, light, background)
