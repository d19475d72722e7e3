"""Procedural albedo for studio heads, painted in uv space from each texel's 3D neutral position.

The atlas is TEX_SIZE x TEX_SIZE: the skin grid fills v in [SKIN_V0, 1]; the strip below holds
square patches for the eyeballs (sclera, iris, pupil; polar), the mouth cavity and the teeth.
Shading is left to the renderer apart from a light, baked ambient occlusion of the skin.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.interpolate import PchipInterpolator

TEX_SIZE = 1024
SKIN_V0 = 0.25

Color = tuple[float, float, float]


@dataclass(frozen=True)
class Style:
    """Colours (RGB in [0, 1]) and surface marks of one head.

    hair: 0 bald .. 1 full head of hair; freckles/spots/warts: amounts in [0, 1]; hairline: height
    of the frontal hairline above the eyes in metres; sclera/iris/pupil colour the eyeballs;
    pupil_frac: pupil radius as a fraction of the iris radius.
    """

    skin: Color = (0.85, 0.66, 0.55)
    hair_color: Color = (0.2, 0.13, 0.08)
    brow_color: Color = (0.16, 0.1, 0.06)
    lip: Color = (0.72, 0.4, 0.38)
    iris: Color = (0.33, 0.2, 0.1)
    sclera: Color = (0.93, 0.9, 0.86)
    pupil_frac: float = 0.38
    hair: float = 1.0
    hairline: float = 0.072
    brows: float = 1.0
    lashes: float = 1.0
    freckles: float = 0.0
    spots: float = 0.0
    warts: float = 0.0
    blush: float = 1.0
    cheek_color: Color = (0.9, 0.45, 0.42)
    mottling: float = 1.0


def _mix(a, b, t):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return tuple(float(v) for v in a + (b - a) * t)


def human_style(identity) -> Style:
    """Colours of a person from the identity's tones (skin, hair, iris) and brow density."""
    t = float(np.clip(identity.skin_tone, 0.0, 1.0))
    light, mid, dark = (0.94, 0.79, 0.69), (0.78, 0.57, 0.43), (0.40, 0.26, 0.18)
    skin = _mix(light, mid, t / 0.5) if t < 0.5 else _mix(mid, dark, (t - 0.5) / 0.5)
    h = float(np.clip(identity.hair_tone, 0.0, 1.0))
    hair = _mix((0.05, 0.04, 0.035), (0.33, 0.2, 0.1), h / 0.6) if h < 0.6 else \
        _mix((0.33, 0.2, 0.1), (0.8, 0.64, 0.4), (h - 0.6) / 0.4)
    hair = _mix(hair, (0.06, 0.05, 0.04), 0.45 * t)  # darker skin, darker hair on average
    i = float(np.clip(identity.iris_tone, 0.0, 1.0))
    stops = [(0.30, 0.17, 0.08), (0.42, 0.32, 0.15), (0.30, 0.42, 0.28), (0.33, 0.48, 0.66)]
    k = min(int(i * 3), 2)
    iris = _mix(stops[k], stops[k + 1], i * 3 - k)
    iris = _mix(iris, stops[0], 0.6 * t)
    lip = _mix((0.78, 0.42, 0.42), (0.36, 0.18, 0.16), t)
    brow = _mix(hair, (0.05, 0.04, 0.03), 0.35)
    return Style(skin=skin, hair_color=hair, brow_color=brow, lip=lip, iris=iris,
                 brows=float(identity.brow_density), hairline=0.07 * float(identity.forehead),
                 freckles=float(max(0.0, 0.35 - t)) * (h > 0.7), blush=1.0 - 0.6 * t)


def lip_borders(mouth_hw: float, lip_up: float, lip_lo: float,
                x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vermilion border heights (upper above, lower below the mouth line) at frontal x, metres."""
    ax = np.abs(np.asarray(x, dtype=np.float64)) / mouth_hw
    base_u = np.clip(1.0 - ax ** 2.2, 0.0, 1.0) ** 0.6
    bow = np.exp(-((ax - 0.3) / 0.2) ** 2) - 0.55 * np.exp(-(ax / 0.1) ** 2)
    up = lip_up * base_u * (0.92 + 0.2 * bow)
    lo = lip_lo * np.clip(1.0 - ax ** 2.0, 0.0, 1.0) ** 0.55
    return up, lo


def brow_curve(y_brow: float, brow_in: float, brow_out: float, thick: float,
               s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eyebrow centre line at s (0 inner end .. 1 outer end): (y, |x|, thickness)."""
    s = np.asarray(s, dtype=np.float64)
    sc = np.clip(s, 0.0, 1.0)
    y = y_brow + 0.0045 * np.sin(np.pi * np.clip(sc, 0, 1) ** 0.75) - 0.003 * sc ** 3
    ax = brow_in + sc * (brow_out - brow_in)
    th = thick * (1.0 - 0.6 * sc ** 1.3)
    return y, ax, th


def hairline_height(hairline: float, abs_theta: np.ndarray) -> np.ndarray:
    """Height of the hair's lower edge above the eyes (metres) at |azimuth| (radians, 0 = front)."""
    deg = np.pi / 180
    hl = PchipInterpolator(np.array([0, 25, 45, 68, 88, 108, 135, 180]) * deg,
                           [hairline, hairline - 0.003, hairline - 0.01, 0.036, 0.03, 0.026, -0.02, -0.05])
    return hl(abs_theta)


def _smooth(a, b, x):
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _noise(rng: np.random.Generator, h: int, w: int, cells_y: int, cells_x: int) -> np.ndarray:
    """Smooth value noise (h, w) float32 with zero mean and unit-ish spread."""
    g = rng.standard_normal((max(cells_y, 2), max(cells_x, 2))).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)


def _polyline_distance(points_hw3: np.ndarray, line: np.ndarray, box_mask: np.ndarray) -> np.ndarray:
    """Distance (h, w) from each texel's 3D point to a dense point set, inf outside ``box_mask``."""
    from scipy.spatial import cKDTree
    out = np.full(points_hw3.shape[:2], np.inf)
    if len(line) == 0 or not box_mask.any():
        return out
    d, _ = cKDTree(line).query(points_hw3[box_mask])
    out[box_mask] = d
    return out


def _densify(poly: np.ndarray, step: float = 0.0002) -> np.ndarray:
    pts = [poly[0]]
    for a, b in zip(poly[:-1], poly[1:], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        pts.extend(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.array(pts)


def _paint_skin(style: Style, lay, tg, rng: np.random.Generator) -> np.ndarray:
    P, N = tg.position, tg.normal
    h, w = P.shape[:2]
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    e = lay.eye_y
    ax = np.abs(x)
    front = _smooth(lay.face_z - 0.06, lay.face_z - 0.035, z)
    skin = np.asarray(style.skin, dtype=np.float32)
    col = np.broadcast_to(skin, (h, w, 3)).copy()
    # Mottling at a few scales and fine pores.
    low = _noise(rng, h, w, 12, 16) * 0.035 + _noise(rng, h, w, 40, 60) * 0.02
    pores = _noise(rng, h, w, h // 3, w // 3) * 0.018
    col *= (1.0 + style.mottling * (low + pores))[..., None]
    if style.spots > 0:
        f = _noise(rng, h, w, h // 10, w // 10)
        sp = _smooth(0.9, 1.4, f) * style.spots
        col = col * (1 - 0.35 * sp[..., None]) + 0.35 * sp[..., None] * (skin * np.array([0.7, 0.8, 0.75]))
    if style.warts > 0:
        f = _noise(rng, h, w, h // 8, w // 8)
        wt = _smooth(1.6, 2.0, f) * style.warts
        col = col * (1 - 0.4 * wt[..., None]) + 0.4 * wt[..., None] * (skin * np.array([0.75, 0.7, 0.5]))
    # Ears: warmer, with a shaded inner ear.
    red = np.asarray(style.cheek_color, dtype=np.float32)
    red_col = red / np.maximum(red.max(), 1e-6)
    ears = np.exp(-(((ax - lay.cranium[0]) / 0.014) ** 2 + ((y - (e - 0.01)) / 0.025) ** 2
                    + ((z + 0.014) / 0.02) ** 2))
    col = col * (1 - 0.18 * ears[..., None]) + col * red_col * 0.18 * ears[..., None]
    concha = np.exp(-(((ax - lay.cranium[0] - 0.006) / 0.007) ** 2
                      + ((y - (e - 0.012)) / (0.014 * lay.ear)) ** 2
                      + ((z + 0.012) / (0.009 * lay.ear)) ** 2))
    col *= (1.0 - 0.35 * concha)[..., None]
    # The face itself, painted on the bounding box of the frontal texels only.
    rows = np.nonzero(front.max(axis=1) > 0)[0]
    cols = np.nonzero(front.max(axis=0) > 0)[0]
    if len(rows) and len(cols):
        sl = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
        col[sl] = _paint_face(col[sl], P[sl], N[sl], front[sl], tg.dist_upper_lid[sl], tg.dist_lower_lid[sl],
                              tg.dist_mouth[sl], style, lay, red_col, rng)
    # Hair on the scalp.
    if style.hair > 0:
        yl = e + hairline_height(style.hairline, np.abs(np.arctan2(x, z)))
        jitter = _noise(rng, h, w, 14, 60) * 0.0018 + _noise(rng, h, w, 60, 300) * 0.0006
        hm = _smooth(yl - 0.001, yl + 0.005, y + jitter)
        ear_zone = np.exp(-(((ax - lay.cranium[0]) / 0.016) ** 2
                            + ((y - (e - 0.014)) / (0.032 * lay.ear)) ** 2
                            + ((z + 0.012) / (0.022 * lay.ear)) ** 2))
        hm *= 1.0 - _smooth(0.3, 0.6, ear_zone)
        hm *= style.hair
        strand = _noise(rng, h, w, h // 3, w // 40) * 0.12 + _noise(rng, h, w, 20, 30) * 0.08
        hairc = np.asarray(style.hair_color, dtype=np.float32) * (1.0 + strand)[..., None]
        col = col * (1 - hm[..., None]) + hairc * hm[..., None]
    # Baked ambient occlusion.
    col *= tg.ao[..., None]
    return col


def _paint_face(col, P, N, front, d_up, d_lo, d_mouth, style: Style, lay, red_col, rng):
    h, w = P.shape[:2]
    x, y = P[..., 0], P[..., 1]
    ax = np.abs(x)
    e = lay.eye_y
    # Warm, redder areas: cheeks, nose tip, chin; a little darker around the eyes.
    cheeks = np.exp(-(((ax - (lay.eye_x + 0.012)) / 0.018) ** 2 + ((y - (e - 0.03)) / 0.018) ** 2)) * front
    nose = np.exp(-((x / 0.01) ** 2 + ((y - (e + lay.nose_tip_y)) / 0.012) ** 2)) * front
    chin = np.exp(-((x / 0.02) ** 2 + ((y - (lay.chin_y + 0.014)) / 0.012) ** 2)) * front
    warm = np.clip(0.22 * cheeks * style.blush + 0.14 * nose + 0.08 * chin, 0, 0.4)
    col = col * (1 - warm[..., None]) + (col * red_col) * warm[..., None]
    orbit = np.exp(-(((ax - lay.eye_x) / 0.017) ** 2 + ((y - e) / 0.012) ** 2)) * front
    col *= (1.0 - 0.09 * orbit)[..., None]
    col *= (1.0 - 0.05 * orbit)[..., None] * np.array([1.0, 0.97, 0.98], dtype=np.float32)
    if style.freckles > 0:
        f = _noise(rng, h, w, h // 4, w // 4)
        fr = _smooth(1.3, 2.0, f) * front * np.exp(-((y - (e - 0.02)) / 0.03) ** 2) * style.freckles
        col *= (1.0 - 0.25 * fr)[..., None]
    # Lips.
    ym, hw = lay.mouth_y, lay.mouth_hw
    ub, lb = lip_borders(hw, lay.lip_up, lay.lip_lo, x)
    dyl = y - ym
    soft = 0.0006
    lips = np.where(dyl >= 0, _smooth(ub + soft, ub - soft, dyl), _smooth(lb + soft, lb - soft, -dyl))
    lips = lips * (ax < hw + 0.002) * front * (N[..., 2] > -0.2)
    lipc = np.asarray(style.lip, dtype=np.float32) * (1.0 + 0.05 * _noise(rng, h, w, 30, w // 4))[..., None]
    lipc = lipc * (1.0 + 0.1 * np.exp(-((dyl + 0.5 * lay.lip_lo) / (0.3 * lay.lip_lo)) ** 2))[..., None]
    col = col * (1 - lips[..., None]) + lipc * lips[..., None]
    # Nostrils: dark openings on the underside of the nose.
    nos = _smooth(1.0, 0.6, np.sqrt(((ax - 0.45 * lay.nose_hw) / 0.0038) ** 2
                                    + ((y - (lay.sn_y + 0.0016)) / 0.0021) ** 2)) * front
    col *= (1.0 - 0.82 * nos)[..., None]
    # Eyebrows with strand-like variation.
    if style.brows > 0 and lay.brow_thick > 0:
        s = (ax - lay.brow_in) / (lay.brow_out - lay.brow_in)
        yc, _, th = brow_curve(e + lay.brow_y, lay.brow_in, lay.brow_out, lay.brow_thick, s)
        half = 0.5 * th
        m = _smooth(half + 0.0012, half - 0.0008, np.abs(y - yc))
        m *= _smooth(-0.12, 0.03, s) * _smooth(1.1, 0.96, s) * front * (N[..., 2] > 0.1)
        strands = _noise(rng, h, w, h // 2, w // 12)
        taper = 0.6 + 0.4 * (1 - np.clip(s, 0, 1))
        dens = np.clip(0.75 + 0.3 * strands, 0, 1) * min(style.brows, 1.4) * taper
        m = np.clip(m * dens, 0, 1)
        col = col * (1 - m[..., None]) + np.asarray(style.brow_color, dtype=np.float32) * m[..., None]
    # Lid margins: lashes along the upper lid, a wet rim along the lower lid, the lid crease.
    lash = np.clip(1.0 - d_up / (0.0011 * style.lashes + 1e-9), 0, 1) ** 0.7 * style.lashes
    col = col * (1 - 0.9 * lash[..., None]) + 0.9 * lash[..., None] * np.array([0.05, 0.04, 0.04])
    rim = np.clip(1.0 - d_lo / 0.0006, 0, 1)
    col = col * (1 - 0.4 * rim[..., None]) + 0.4 * rim[..., None] * np.array([0.7, 0.45, 0.45])
    crease = np.exp(-(((d_up - 0.0055) / 0.0016) ** 2)) * (np.isfinite(d_up))
    col *= (1.0 - 0.16 * crease)[..., None]
    # Mouth line.
    line = np.clip(1.0 - d_mouth / 0.0006, 0, 1)
    col *= (1.0 - 0.45 * line)[..., None]
    return col


def _paint_eye(style: Style, size: int, iris_angle: float, rng: np.random.Generator) -> np.ndarray:
    c = (size - 1) / 2.0
    yy, xx = np.mgrid[0:size, 0:size]
    du, dv = (xx - c) / size, (c - yy) / size
    rho = np.hypot(du, dv)
    alpha = rho / 0.5 * np.pi
    beta = np.arctan2(dv, du)
    sclera = np.broadcast_to(np.asarray(style.sclera), (size, size, 3)).copy()
    veins = np.clip(_noise(rng, size, size, size // 6, size // 6), 0, None)
    edge = _smooth(0.9, 2.0, alpha)
    sclera *= (1.0 - edge[..., None] * np.array([0.06, 0.25, 0.27]))
    sclera *= (1.0 - 0.08 * veins * edge)[..., None]
    # The upper lid shades the top of the visible eyeball.
    sclera *= (1.0 - 0.22 * _smooth(0.015, 0.075, dv))[..., None]
    ai = iris_angle
    fibres = np.interp(beta, np.linspace(-np.pi, np.pi, 97), rng.standard_normal(97)) * 0.12
    fibres += 0.06 * _noise(rng, size, size, size // 4, size // 4)
    iris = np.asarray(style.iris) * (1.0 + fibres)[..., None]
    r = alpha / ai
    iris *= (0.75 + 0.45 * _smooth(1.0, 0.55, r))[..., None]                        # darker limbus
    collar = np.exp(-((r - 0.52) / 0.08) ** 2)
    bright = np.clip(np.asarray(style.iris) * 1.7, 0, 1)
    iris = iris * (1 - 0.25 * collar[..., None]) + 0.25 * collar[..., None] * bright
    im = _smooth(1.04, 0.96, r)
    out = sclera * (1 - im[..., None]) + iris * im[..., None]
    pm = _smooth(style.pupil_frac + 0.03, style.pupil_frac - 0.03, r)
    out = out * (1 - pm[..., None]) + 0.03 * pm[..., None]
    # A soft catchlight keeps the eye alive in flat light.
    cl = np.exp(-(((du - 0.03) ** 2 + (dv - 0.04) ** 2) / (2 * 0.012 ** 2)))
    out = out * (1 - 0.55 * cl[..., None]) + 0.55 * cl[..., None]
    return out


def _paint_mouth(size: int, rng: np.random.Generator) -> np.ndarray:
    c = (size - 1) / 2.0
    yy, xx = np.mgrid[0:size, 0:size]
    du, dv = (xx - c) / size, (c - yy) / size
    rho = np.hypot(du, dv) / 0.45
    deep = np.clip(1 - rho, 0, 1)
    col = np.array([0.3, 0.07, 0.08]) * (1 - 0.75 * deep[..., None])
    tongue = _smooth(0.0, -0.15, dv) * _smooth(0.95, 0.6, rho)
    col = col * (1 - 0.7 * tongue[..., None]) + 0.7 * tongue[..., None] * np.array([0.5, 0.2, 0.22])
    col *= (1.0 + 0.05 * _noise(rng, size, size, 20, 20))[..., None]
    return col


def _paint_teeth(size: int, rng: np.random.Generator) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size]
    u = xx / (size - 1)
    v = 1.0 - yy / (size - 1)              # 1 at the top row
    ivory = np.array([0.93, 0.9, 0.8])
    col = np.broadcast_to(ivory, (size, size, 3)).copy()
    n_teeth = 10
    ph = np.abs(((u * n_teeth) % 1.0) - 0.5) * 2.0   # 1 at tooth borders
    col *= (1.0 - 0.35 * _smooth(0.8, 1.0, ph))[..., None]
    upper = v > 0.5
    vv = np.where(upper, (v - 0.5) * 2, v * 2)        # 0..1 within each half
    gum = np.where(upper, _smooth(0.8, 0.92, vv), _smooth(0.2, 0.08, vv))
    col = col * (1 - gum[..., None]) + gum[..., None] * np.array([0.75, 0.38, 0.4])
    edge = np.where(upper, _smooth(0.1, 0.0, vv), _smooth(0.9, 1.0, vv))
    col *= (1.0 - 0.25 * edge)[..., None]
    side = _smooth(0.25, 0.0, np.minimum(u, 1 - u))
    col *= (1.0 - 0.45 * side)[..., None]
    return col


def paint_texture(style: Style, lay, tg, iris_angle: float, rng: np.random.Generator) -> np.ndarray:
    """The full atlas (TEX_SIZE, TEX_SIZE, 3) uint8 for a head.

    tg: per-texel skin geometry (position, normal, ao, distances to lid margins and the mouth line)
    for the top (1 - SKIN_V0) part of the atlas; iris_angle: iris radius as an angle on the eyeball.
    """
    T = TEX_SIZE
    img = np.zeros((T, T, 3))
    hs = tg.position.shape[0]
    img[:hs] = _paint_skin(style, lay, tg, rng)
    ps = T - hs
    img[hs:, 0:ps] = _paint_eye(style, ps, iris_angle, rng)
    img[hs:, ps:2 * ps] = _paint_mouth(ps, rng)
    img[hs:, 2 * ps:3 * ps] = _paint_teeth(ps, rng)
    img[hs:, 3 * ps:] = np.asarray(style.skin)
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
