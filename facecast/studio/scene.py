"""Seeded scene variation (light, background, sensor noise) and rendering one camera's view of a head."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from ..errors import UsageError
from ..geometry import Camera
from ..gl.render import Light, render

BACKGROUNDS = ("plain", "gradient", "cluttered")

# Landmarks sit on the surface; the buffer is sampled at pixel centres, so allow a few millimetres.
VISIBILITY_TOLERANCE_M = 0.004


@dataclass(frozen=True)
class Scene:
    """How one shot looks apart from the head: light, backdrop and sensor noise.

    background: "plain" | "gradient" | "cluttered"; colors: two (r, g, b) 0..255 backdrop colours
    (plain uses the first); bg_seed: seeds the gradient direction and the clutter; noise_sigma:
    standard deviation of additive Gaussian sensor noise, in 8-bit grey levels.
    """

    light: Light = Light()
    background: str = "plain"
    colors: tuple[tuple[int, int, int], tuple[int, int, int]] = ((96, 98, 104), (96, 98, 104))
    bg_seed: int = 0
    noise_sigma: float = 0.0

    def __post_init__(self) -> None:
        if self.background not in BACKGROUNDS:
            raise UsageError(f"unknown background {self.background!r}; "
                             f"choose one of {', '.join(BACKGROUNDS)}")
        cols = tuple(tuple(int(np.clip(c, 0, 255)) for c in col) for col in self.colors)
        if len(cols) != 2 or any(len(c) != 3 for c in cols):
            raise UsageError("scene colors must be two (r, g, b) triples")
        if not np.isfinite(self.noise_sigma) or self.noise_sigma < 0:
            raise UsageError(f"noise sigma must be >= 0, got {self.noise_sigma}")
        object.__setattr__(self, "colors", cols)
        object.__setattr__(self, "bg_seed", int(self.bg_seed))
        object.__setattr__(self, "noise_sigma", float(self.noise_sigma))

    def to_dict(self) -> dict:
        lt = self.light
        return {"light": {"direction": list(lt.direction), "intensity": lt.intensity, "ambient": lt.ambient,
                          "color": list(lt.color), "specular": lt.specular},
                "background": self.background, "colors": [list(c) for c in self.colors],
                "bg_seed": self.bg_seed, "noise_sigma": self.noise_sigma}


def sample_scene(rng: np.random.Generator, background: str = "random") -> Scene:
    """A random scene: light from the front half-space (azimuth +-50 deg, elevation -10..50 deg),
    intensity 0.55-0.9, ambient 0.2-0.45, a slight colour tint, sensor noise 0.5-3 grey levels.
    background: "random" or one of BACKGROUNDS.
    """
    if background != "random" and background not in BACKGROUNDS:
        raise UsageError(f"unknown background {background!r}; "
                         f"choose random or one of {', '.join(BACKGROUNDS)}")
    kind = BACKGROUNDS[int(rng.integers(len(BACKGROUNDS)))] if background == "random" else background
    az = np.radians(rng.uniform(-50.0, 50.0))
    el = np.radians(rng.uniform(-10.0, 50.0))
    direction = (np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el))
    tint = np.clip(1.0 + rng.normal(0.0, 0.04, 3), 0.8, 1.2)
    tint = tint / tint.max()
    light = Light(direction=tuple(float(x) for x in direction), intensity=float(rng.uniform(0.55, 0.9)),
                  ambient=float(rng.uniform(0.2, 0.45)), color=tuple(float(x) for x in tint),
                  specular=float(rng.uniform(0.03, 0.12)))
    colors = rng.integers(25, 230, size=(2, 3))
    return Scene(light=light, background=kind, colors=(tuple(colors[0]), tuple(colors[1])),
                 bg_seed=int(rng.integers(2**31 - 1)), noise_sigma=float(rng.uniform(0.5, 3.0)))


def _gradient(c0, c1, w: int, h: int, angle: float) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    s = (xx / max(w - 1, 1) - 0.5) * np.cos(angle) + (yy / max(h - 1, 1) - 0.5) * np.sin(angle)
    s = (s - s.min()) / max(s.max() - s.min(), 1e-9)
    return (1.0 - s)[..., None] * np.asarray(c0, float) + s[..., None] * np.asarray(c1, float)


def _clutter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Draw an out-of-focus room: shapes in scale-free (fraction of the image) coordinates."""
    h, w = img.shape[:2]
    out = np.ascontiguousarray(img.astype(np.uint8))
    scale = float(min(w, h))
    for _ in range(int(rng.integers(25, 45))):
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        kind = int(rng.integers(4))
        cx, cy = rng.uniform(-0.1, 1.1) * w, rng.uniform(-0.1, 1.1) * h
        size = rng.uniform(0.04, 0.35) * scale
        if kind == 0:
            corner = (int(cx + size * rng.uniform(0.3, 2)), int(cy + size * rng.uniform(0.3, 2)))
            cv2.rectangle(out, (int(cx), int(cy)), corner, color, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.circle(out, (int(cx), int(cy)), max(int(size / 2), 1), color, -1, cv2.LINE_AA)
        elif kind == 2:
            x2, y2 = cx + rng.normal(0, size), cy + rng.normal(0, size)
            cv2.line(out, (int(cx), int(cy)), (int(x2), int(y2)), color,
                     max(int(rng.uniform(0.005, 0.03) * scale), 1), cv2.LINE_AA)
        else:
            pts = np.stack([cx + rng.normal(0, size / 2, 5), cy + rng.normal(0, size / 2, 5)], 1)
            cv2.fillPoly(out, [pts.astype(np.int32)], color, cv2.LINE_AA)
    sigma = 0.006 * scale + 0.3
    out = cv2.GaussianBlur(out, (0, 0), sigma).astype(np.float64)
    return out + rng.normal(0.0, 5.0, out.shape)


@lru_cache(maxsize=16)
def _static_background(scene: Scene, width: int, height: int) -> np.ndarray:
    rng = np.random.default_rng(scene.bg_seed)
    angle = rng.uniform(0.0, 2 * np.pi)
    c0, c1 = scene.colors
    if scene.background == "plain":
        img = np.broadcast_to(np.asarray(c0, float), (height, width, 3))
    else:
        img = _gradient(c0, c1, width, height, angle)
        if scene.background == "cluttered":
            img = _clutter(img, rng)
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out


def background_image(scene: Scene, width: int, height: int,
                     rng: np.random.Generator | None = None) -> np.ndarray:
    """The scene's backdrop, (height, width, 3) uint8.

    The backdrop itself depends only on the scene (a static room across a sequence); with ``rng``
    it flickers by a global gain of about 1 %, as a webcam's auto exposure does.
    """
    img = _static_background(scene, int(width), int(height))
    if rng is None:
        return img
    gain = 1.0 + rng.normal(0.0, 0.01)
    return cv2.convertScaleAbs(img, alpha=gain)  # scales, rounds and saturates


def landmark_visibility(pixels: np.ndarray, z: np.ndarray, depth: np.ndarray,
                        tol: float = VISIBILITY_TOLERANCE_M) -> np.ndarray:
    """Which projected surface points the camera sees.

    pixels: (n, 2) image positions; z: (n,) camera depths; depth: (h, w) depth buffer (inf = empty).
    A point is visible when it projects inside the image, in front of the camera, and not every drawn
    pixel of the 3x3 around it is nearer than z - tol (so points right on a silhouette count as seen).
    Returns (n,) bool.
    """
    h, w = depth.shape
    pixels = np.asarray(pixels, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    u, v = pixels[:, 0], pixels[:, 1]
    with np.errstate(invalid="ignore"):
        inside = (np.isfinite(u) & np.isfinite(v) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5)
                  & (v <= h - 0.5) & (z > 0))
    iu = np.clip(np.rint(np.nan_to_num(u)), 0, w - 1).astype(np.intp)
    iv = np.clip(np.rint(np.nan_to_num(v)), 0, h - 1).astype(np.intp)
    offsets = np.array([-1, 0, 1])
    rows = np.clip(iv[:, None, None] + offsets[None, :, None], 0, h - 1)
    cols = np.clip(iu[:, None, None] + offsets[None, None, :], 0, w - 1)
    patch = np.asarray(depth, dtype=np.float64)[rows, cols].reshape(len(z), 9)
    drawn = np.isfinite(patch)
    farthest = np.where(drawn, patch, -np.inf).max(axis=1)
    return inside & (~drawn.any(axis=1) | (z <= farthest + tol))


@dataclass(frozen=True, eq=False)
class View:
    """One camera's picture of a posed head with exact ground truth.

    image: (h, w, 3) uint8 with sensor noise; depth: (h, w) float32 camera z (inf = background);
    landmarks2d: (68, 2) pixels; landmarks_world: (68, 3); landmarks_head: (68, 3) head frame;
    visibility: (68,) bool; camera: the Camera that took it.
    """

    image: np.ndarray
    depth: np.ndarray
    landmarks2d: np.ndarray
    landmarks_world: np.ndarray
    landmarks_head: np.ndarray
    visibility: np.ndarray
    camera: Camera


def render_view(head, weights, head_R: np.ndarray, head_t: np.ndarray, camera: Camera, scene: Scene,
                rng: np.random.Generator, mesh=None) -> View:
    """Render ``head`` (a studio HeadModel) with action-unit ``weights`` posed ``x_world = R x_head + t``.

    head_R: (3, 3); head_t: (3,); rng draws the sensor noise and backdrop flicker.
    mesh: optionally the head-frame Mesh of ``head.mesh(weights)`` already built (several cameras
    of one frame share it).
    """
    head_R = np.asarray(head_R, dtype=np.float64)
    head_t = np.asarray(head_t, dtype=np.float64)
    if mesh is None:
        mesh = head.mesh(weights)
    world_mesh = mesh.transformed(head_R, head_t)
    lm_head = np.asarray(head.landmarks(weights), dtype=np.float64)
    lm_world = lm_head @ head_R.T + head_t
    bg = background_image(scene, camera.width, camera.height, rng)
    res = render(world_mesh, camera, scene.light, bg)
    if scene.noise_sigma > 0:
        noise = rng.standard_normal(res.rgb.shape, dtype=np.float32)
        noise *= np.float32(scene.noise_sigma)
        image = cv2.add(res.rgb, noise, dtype=cv2.CV_8U)  # rounds and saturates in one pass
    else:
        image = res.rgb.copy()
    lm2d, z = camera.project(lm_world)
    vis = landmark_visibility(lm2d, z, res.depth)
    for arr in (image, lm2d, lm_world, lm_head, vis):
        arr.setflags(write=False)
    return View(image=image, depth=res.depth, landmarks2d=lm2d, landmarks_world=lm_world,
                landmarks_head=lm_head, visibility=vis, camera=camera)
