"""Parametric synthetic heads: seeded identities, one sculpted surface, action units and landmarks.

The skin is one grid in a capsule parametrisation (horizontal rays from the vertical head axis in
the face band, spherical caps above and below) cast onto an implicit head surface: skull, jaw and
neck blended with a frontal face height field that carries the brow ridge, eye sockets, nose,
lips, cheekbones and chin. The eye fissures and the mouth are slits along grid rows (duplicated
vertices), so lids and lips really part; separate eyeballs, a mouth cavity and teeth sit behind.
Head frame: origin between the ears, face towards +z, y up, x to the subject's left, metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np
from scipy.interpolate import PchipInterpolator

from ..errors import DataError
from ..mesh import Mesh
from . import landmarks as lmk
from .expressions import ACTION_UNITS, N_AUS
from .texture import SKIN_V0, TEX_SIZE, Style, hairline_height, human_style, paint_texture

PART_SKIN, PART_EYE, PART_MOUTH, PART_TEETH = 0, 1, 2, 3


@dataclass(frozen=True)
class Identity:
    """A person: a seed (fine detail, residual shape, skin texture) and named shape/colour parameters.

    Shape parameters are ratios to an average adult (1.0); ``residual`` is the amplitude in metres
    of a smooth random shape field; tones are in [0, 1] (skin: light -> dark, hair: black -> blond,
    iris: brown -> blue/green), ``eye_tilt`` is the canthal tilt in metres (outer corner up).
    """

    seed: int
    face_width: float = 1.0
    face_length: float = 1.0
    jaw_width: float = 1.0
    chin: float = 1.0
    cheekbones: float = 1.0
    nose_length: float = 1.0
    nose_width: float = 1.0
    nose_projection: float = 1.0
    eye_spacing: float = 1.0
    eye_size: float = 1.0
    brow_ridge: float = 1.0
    lip_fullness: float = 1.0
    mouth_width: float = 1.0
    forehead: float = 1.0
    cranium: float = 1.0
    ear_size: float = 1.0
    eye_tilt: float = 0.0
    residual: float = 0.0012
    skin_tone: float = 0.3
    hair_tone: float = 0.3
    iris_tone: float = 0.3
    brow_density: float = 1.0

    def to_dict(self) -> dict:
        return {f.name: (int(getattr(self, f.name)) if f.name == "seed" else float(getattr(self, f.name)))
                for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict) -> Identity:
        try:
            known = {f.name for f in fields(cls)}
            return cls(**{k: (int(v) if k == "seed" else float(v)) for k, v in d.items() if k in known})
        except (TypeError, ValueError) as exc:
            raise DataError(f"malformed identity description ({exc})") from exc


_SPREAD = {  # standard deviation of each ratio parameter across people
    "face_width": 0.05, "face_length": 0.06, "jaw_width": 0.08, "chin": 0.15, "cheekbones": 0.2,
    "nose_length": 0.09, "nose_width": 0.12, "nose_projection": 0.12, "eye_spacing": 0.05,
    "eye_size": 0.08, "brow_ridge": 0.25, "lip_fullness": 0.15, "mouth_width": 0.07, "forehead": 0.08,
    "cranium": 0.035, "ear_size": 0.1,
}


SPREAD: dict[str, float] = dict(_SPREAD)
"""The standard deviation of each ratio parameter of Identity across people."""


def sample_identity(rng: np.random.Generator) -> Identity:
    """A random plausible adult. Every draw comes from ``rng``."""
    seed = int(rng.integers(0, 2**31 - 1))
    kw = {k: float(np.clip(1.0 + s * rng.standard_normal(), 1.0 - 2.5 * s, 1.0 + 2.5 * s))
          for k, s in _SPREAD.items()}
    kw["eye_tilt"] = float(rng.uniform(-0.0005, 0.0025))
    kw["residual"] = float(rng.uniform(0.0006, 0.0022))
    kw["skin_tone"] = float(rng.beta(1.6, 2.2))
    kw["hair_tone"] = float(rng.beta(1.2, 2.0))
    kw["iris_tone"] = float(rng.uniform(0.0, 1.0))
    kw["brow_density"] = float(rng.uniform(0.6, 1.2))
    return Identity(seed=seed, **kw)


@dataclass(frozen=True)
class _Layout:
    """Where the features are (metres, head frame) plus a few sculpting amplitudes."""

    eye_y: float = 0.012
    eye_x: float = 0.0315
    eyeball_r: float = 0.012
    eye_depth: float = 0.003          # cornea apex in front of the socket base
    fis_w: float = 0.0148             # half width of the eye fissure
    fis_up: float = 0.0059            # upper lid opening above the meeting line
    fis_down: float = 0.0034
    eye_tilt: float = 0.0
    iris_r: float = 0.0062
    brow_y: float = 0.023             # above eye_y
    brow_in: float = 0.016            # |x| of the inner brow end
    brow_out: float = 0.056
    brow_thick: float = 0.0068
    brow_ridge: float = 0.0035
    socket: float = 0.0045
    nasion_y: float = 0.004           # above eye_y
    nose_tip_y: float = -0.036        # below eye_y
    nose_base: float = 0.011          # subnasale below the tip
    nose_proj: float = 0.024
    nose_hw: float = 0.0165
    nose_bridge_hw: float = 0.0075
    mouth_gap: float = 0.020          # subnasale to the mouth line
    mouth_hw: float = 0.025
    lip_up: float = 0.0078
    lip_lo: float = 0.0095
    lip_proj: float = 0.0032
    chin_gap: float = 0.047           # mouth line to menton
    chin_proj: float = 0.004
    chin_hw: float = 0.034
    jaw_hw: float = 0.056
    cheek_hw: float = 0.068
    cheekbone: float = 0.0045
    face_z: float = 0.086             # midline depth at eye level
    cranium: tuple[float, float, float] = (0.077, 0.102, 0.099)
    forehead: float = 1.0
    ear: float = 1.0
    neck: float = 1.0
    hair_volume: float = 0.0          # thickness of the hair over the scalp
    hairline: float = 0.072           # frontal hairline above eye_y
    residual: float = 0.0
    scale: float = 1.0                # overall size of expression motions

    @property
    def sn_y(self) -> float:
        return self.eye_y + self.nose_tip_y - self.nose_base

    @property
    def mouth_y(self) -> float:
        return self.sn_y - self.mouth_gap

    @property
    def chin_y(self) -> float:
        return self.mouth_y - self.chin_gap

    @property
    def slit_y(self) -> float:
        """The eyelids' meeting line."""
        return self.eye_y - 0.3 * (self.fis_up - self.fis_down)


def _layout_from_identity(idn: Identity) -> _Layout:
    W, L = idn.face_width, idn.face_length
    return _Layout(
        eye_x=0.0315 * idn.eye_spacing * W ** 0.3,
        fis_w=0.0148 * idn.eye_size ** 0.6,
        fis_up=0.0059 * idn.eye_size,
        fis_down=0.0034 * idn.eye_size,
        eye_tilt=idn.eye_tilt,
        brow_y=0.023 * idn.forehead ** 0.3,
        brow_ridge=0.0035 * idn.brow_ridge,
        brow_thick=0.0068 * idn.brow_density ** 0.5,
        nose_tip_y=-0.036 * idn.nose_length * L ** 0.5,
        nose_base=0.011 * idn.nose_length ** 0.5,
        nose_proj=0.024 * idn.nose_projection,
        nose_hw=0.0165 * idn.nose_width,
        mouth_gap=0.020 * L,
        mouth_hw=0.025 * idn.mouth_width * W ** 0.5,
        lip_up=0.0078 * idn.lip_fullness,
        lip_lo=0.0095 * idn.lip_fullness,
        lip_proj=0.0032 * idn.lip_fullness,
        chin_gap=0.047 * L,
        chin_proj=0.004 * idn.chin,
        chin_hw=0.034 * idn.chin ** 0.3,
        jaw_hw=0.056 * idn.jaw_width * W,
        cheek_hw=0.068 * W,
        cheekbone=0.0045 * idn.cheekbones,
        cranium=(0.077 * idn.cranium * W ** 0.5, 0.102 * idn.cranium, 0.099 * idn.cranium),
        forehead=idn.forehead,
        ear=idn.ear_size,
        hair_volume=0.0055,
        hairline=0.07 * idn.forehead,
        residual=idn.residual,
    )


# ----------------------------------------------------------------------------------------------
# The implicit surface (negative inside). Only the sign matters for ray casting; the pieces are
# roughly distance-scaled so smooth blends behave.

def _smin(a, b, k):
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1.0 - h) + a * h - k * h * (1.0 - h)


def _smax(a, b, k):
    return -_smin(-a, -b, k)


def _ellipsoid(p, c, r):
    q = (p - np.asarray(c)) / np.asarray(r)
    return (np.linalg.norm(q, axis=-1) - 1.0) * min(r)


def _bump2(dx, dy, rx, ry):
    """Compact smooth bump: (1 - r^2)^2 inside the ellipse, 0 outside."""
    q = 1.0 - (dx / rx) ** 2 - (dy / ry) ** 2
    return np.where(q > 0, q * q, 0.0)


def _bump3(p, c, r):
    """Compact C2 bump in 3D: (1 - |(p - c) / r|^2)^3, 0 outside. p: (n, 3) -> (n,)."""
    q = 1.0 - np.sum(((p - np.asarray(c)) / np.asarray(r)) ** 2, axis=-1)
    return np.where(q > 0, q ** 3, 0.0)


class _Shape:
    """The sculpted head of one layout: ``F(points (n, 3)) -> (n,)`` and the frontal height field."""

    def __init__(self, lay: _Layout, rng: np.random.Generator):
        self.lay = lay
        e = lay.eye_y
        fh = lay.forehead
        self.Z0 = PchipInterpolator(
            [lay.chin_y - 0.03, lay.chin_y, lay.chin_y + 0.013, lay.mouth_y - lay.lip_lo - 0.006, lay.mouth_y,
             lay.sn_y, e + lay.nose_tip_y, e, e + 0.021, e + 0.05 * fh, e + 0.072 * fh, e + 0.095 * fh],
            [0.25, lay.face_z - 0.005, lay.face_z + 0.005, lay.face_z + 0.002, lay.face_z + 0.011,
             lay.face_z + 0.010, lay.face_z + 0.007, lay.face_z, lay.face_z + 0.006, lay.face_z + 0.002,
             lay.face_z - 0.006, 0.25])
        self.curv = PchipInterpolator(
            [lay.chin_y - 0.02, lay.chin_y + 0.01, lay.mouth_y, lay.sn_y, e, e + 0.05, e + 0.1],
            [40.0, 30.0, 19.0, 15.0, 12.0, 10.0, 10.0])
        mj = 0.5 * (lay.cheek_hw + lay.jaw_hw)
        self.half_width = PchipInterpolator(
            [lay.chin_y - 0.02, lay.chin_y + 0.006, lay.mouth_y - 0.018, lay.mouth_y, e - 0.02, e + 0.02],
            [0.012, lay.chin_hw, lay.jaw_hw, mj, lay.cheek_hw, lay.cheek_hw + 0.003])
        # Smooth random residual: a few broad bumps over the face.
        k = 14
        self.res_c = np.stack([rng.uniform(-0.06, 0.06, k), rng.uniform(lay.chin_y, e + 0.07, k)], axis=1)
        self.res_r = rng.uniform(0.015, 0.035, k)
        self.res_a = rng.standard_normal(k) * lay.residual
        self.eyes = [np.array([s * lay.eye_x, e, self.eye_z]) for s in (-1.0, 1.0)]

    @property
    def eye_z(self) -> float:
        lay = self.lay
        base = float(self.Z0(lay.eye_y)) - float(self.curv(lay.eye_y)) * lay.eye_x ** 2 - lay.socket
        return base - lay.eyeball_r + lay.eye_depth + 0.0045

    def features(self, x, y):
        """Frontal height-field features (n,) metres, added to the face's depth."""
        lay = self.lay
        e = lay.eye_y
        ax = np.abs(x)
        h = np.zeros_like(x)
        # Brow ridge, glabella, eye sockets, cheekbones.
        h += lay.brow_ridge * _bump2(ax - 0.027, y - (e + 0.019), 0.028, 0.012)
        h += 0.5 * lay.brow_ridge * _bump2(x, y - (e + 0.02), 0.014, 0.012)
        h -= lay.socket * _bump2(ax - lay.eye_x, y - (e + 0.002), 0.021, 0.016)
        h += lay.cheekbone * _bump2(ax - (lay.eye_x + 0.014), y - (e - 0.024), 0.024, 0.017)
        # Nose: a ridge from the nasion to the tip, a rounded underside, alae and nostrils.
        ytip, ysn, yna = e + lay.nose_tip_y, lay.sn_y, e + lay.nasion_y
        t = np.clip((yna - y) / (yna - ytip), 0.0, 1.0)
        root = 0.0035
        prof = np.where(y > yna, root * np.exp(-((y - yna) / 0.008) ** 2),
                        root + (lay.nose_proj - root) * t ** 1.15)
        t2 = np.clip((ytip - y) / (ytip - ysn), 0.0, 1.0)
        prof = np.where(y < ytip, lay.nose_proj * np.sqrt(np.clip(1.0 - t2 ** 2.2, 0.0, 1.0)), prof)
        width = lay.nose_bridge_hw + (0.62 * lay.nose_hw - lay.nose_bridge_hw) * t ** 1.5
        width = np.where(y < ytip, 0.62 * lay.nose_hw, width)
        u = np.clip(x / width, -1.0, 1.0)
        h += prof * (1.0 - u * u) ** 2
        h += 0.004 * _bump2(x, y - (ytip + 0.001), 0.0085, 0.008)                   # tip bulb
        h += 0.0075 * _bump2(ax - (lay.nose_hw - 0.0055), y - (ysn + 0.0045), 0.0068, 0.0058)  # alae
        h -= 0.0035 * _bump2(ax - 0.45 * lay.nose_hw, y - (ysn + 0.0015), 0.0042, 0.0022)      # nostrils
        # Philtrum, lips, mouth crease and corners.
        ym, hw = lay.mouth_y, lay.mouth_hw
        h -= 0.0007 * np.exp(-(x / 0.0035) ** 2) * _bump2(0 * x, y - 0.5 * (ysn + ym + lay.lip_up), 1, 0.008)
        lat = np.clip(1.0 - (x / (hw + 0.002)) ** 2, 0.0, 1.0)
        h += lay.lip_proj * lat ** 1.2 * np.exp(-((y - (ym + 0.5 * lay.lip_up)) / (0.6 * lay.lip_up)) ** 2)
        h += (1.15 * lay.lip_proj * lat ** 1.2
              * np.exp(-((y - (ym - 0.5 * lay.lip_lo)) / (0.6 * lay.lip_lo)) ** 2))
        h -= 0.0012 * np.exp(-((y - ym) / 0.0009) ** 2) * np.clip(1.0 - (x / (hw + 0.001)) ** 2, 0.0, 1.0)
        h -= 0.0018 * _bump2(ax - hw, y - ym, 0.005, 0.005)
        h -= 0.0016 * np.exp(-((y - (ym - lay.lip_lo - 0.0045)) / 0.0035) ** 2) * lat
        # Nasolabial folds and the cheek fullness beside them.
        ax0, ay0 = lay.nose_hw + 0.002, ysn + 0.006
        bx0, by0 = hw + 0.007, ym - 0.008
        dxs, dys = bx0 - ax0, by0 - ay0
        tt = np.clip(((ax - ax0) * dxs + (y - ay0) * dys) / (dxs * dxs + dys * dys), 0.0, 1.0)
        dist = np.hypot(ax - (ax0 + tt * dxs), y - (ay0 + tt * dys))
        h -= 0.0011 * np.exp(-(dist / 0.0025) ** 2) * np.sin(np.pi * np.clip(tt * 0.9 + 0.1, 0, 1))
        h += 0.0022 * _bump2(ax - (hw + 0.017), y - (ym + 0.012), 0.018, 0.02)
        # Chin.
        h += lay.chin_proj * _bump2(x, y - (lay.chin_y + 0.015), 0.019, 0.013)
        # Residual.
        dx, dy = x[:, None] - self.res_c[:, 0], y[:, None] - self.res_c[:, 1]
        q = 1.0 - (dx ** 2 + dy ** 2) / self.res_r ** 2
        h += np.sum(np.where(q > 0, q * q, 0.0) * self.res_a, axis=1)
        return h

    def F(self, p: np.ndarray) -> np.ndarray:
        lay = self.lay
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        e = lay.eye_y
        zs = self.Z0(y) - self.curv(y) * x * x
        near = (z > -0.01) & (np.abs(x) < 0.09)
        if near.any():
            zs[near] += self.features(x[near], y[near])
        f_slab = z - zs
        cx, cy, cz = lay.cranium
        f = _ellipsoid(p, (0.0, e + 0.016, -0.01), (cx, cy, cz))
        if lay.hair_volume > 0:
            t = np.clip((y - (e + hairline_height(lay.hairline, np.abs(np.arctan2(x, z))))) / 0.018, 0.0, 1.0)
            f = f - lay.hair_volume * t * t * (3.0 - 2.0 * t)
        a = np.maximum(self.half_width(y), 0.005)
        f_cyl = (np.sqrt((x / a) ** 2 + ((z - 0.02) / 0.09) ** 2) - 1.0) * a
        f_bot = (lay.chin_y + 0.33 * (0.08 - z)) - y
        f_jaw = _smax(_smax(f_cyl, f_bot, 0.012), y - (e + 0.02), 0.02)
        f = _smin(f, f_jaw, 0.025)
        nk = lay.neck
        f_neck = (np.sqrt((x / (0.056 * nk)) ** 2 + ((z + 0.015) / (0.058 * nk)) ** 2) - 1.0) * 0.056 * nk
        f_neck = _smax(_smax(f_neck, -0.235 - y, 0.01), y, 0.02)
        f = _smin(f, f_neck, 0.022)
        er = lay.ear
        for s in (-1.0, 1.0):
            # A smooth bump: the rays are horizontal here, so an overhanging lobe would tear the grid.
            f_ear = _ellipsoid(p, (s * (cx - 0.001), e - 0.008, -0.016), (0.012 * er, 0.03 * er, 0.018 * er))
            f = _smin(f, f_ear, 0.012)
        f = _smax(f, f_slab, 0.006)
        for c in self.eyes:
            f = _smin(f, np.linalg.norm(p - c, axis=1) - (lay.eyeball_r + 0.0022), 0.0035)
        return f


def _raycast(F, origins: np.ndarray, dirs: np.ndarray, t0: float = 0.035, t1: float = 0.4,
             step: float = 0.0025) -> np.ndarray:
    """Distance along each ray to the first sign change of F after ``t0``. (n, 3), (n, 3) -> (n,)."""
    n = len(origins)
    lo = np.full(n, t0)
    hi = np.full(n, t1)
    s0 = np.sign(F(origins + t0 * dirs))
    todo = np.arange(n)
    t = t0
    while len(todo) and t < t1:
        t += step
        f = F(origins[todo] + t * dirs[todo])
        hit = np.sign(f) != s0[todo]
        lo[todo[hit]] = t - step
        hi[todo[hit]] = t
        todo = todo[~hit]
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        f = F(origins + mid[:, None] * dirs)
        same = np.sign(f) == s0
        lo = np.where(same, mid, lo)
        hi = np.where(same, hi, mid)
    return 0.5 * (lo + hi)


# ----------------------------------------------------------------------------------------------
# The skin grid.

@dataclass
class _Grid:
    """Skin grid bookkeeping (vertex arrays are per vertex, rows top -> bottom, columns -pi -> pi)."""

    theta: np.ndarray          # (n_cols,)
    rows: list                 # (kind, value): kind "top"/"mid"/"bot"; value psi or y
    idx_up: np.ndarray         # (n_rows, n_cols) vertex used by the band above a row
    idx_dn: np.ndarray         # (n_rows, n_cols) vertex used by the band below a row
    v_theta: np.ndarray
    v_kind: np.ndarray         # 0 top cap, 1 mid, 2 bottom cap
    v_val: np.ndarray
    v_side: np.ndarray         # +1 upper slit copy, -1 lower slit copy, 0 otherwise
    v_row: np.ndarray
    v_col: np.ndarray
    faces: np.ndarray
    r_eye: int
    r_mouth: int
    c_eye: dict = field(default_factory=dict)   # side -> (inner col, outer col)
    c_mouth: tuple = (0, 0)
    y_high: float = 0.0
    y_low: float = 0.0


def _spaced(a: float, b: float, n: int, power: float = 1.0) -> np.ndarray:
    """n values from a (excluded) to b (included), denser near a when power > 1."""
    t = (np.arange(1, n + 1) / n) ** power
    return a + (b - a) * t


def _theta_at(shape: _Shape, x: float, y: float) -> float:
    z = float(shape.Z0(y)) - float(shape.curv(y)) * x * x
    return float(np.arctan2(x, max(z, 0.02)))


def _column_knots(shape: _Shape) -> dict[str, float]:
    lay = shape.lay
    return {"eye_in": _theta_at(shape, lay.eye_x - lay.fis_w, lay.eye_y),
            "eye_out": _theta_at(shape, lay.eye_x + lay.fis_w, lay.eye_y),
            "mouth": _theta_at(shape, lay.mouth_hw, lay.mouth_y)}


_DEG = np.pi / 180.0


def _col_knots(named: dict[str, float]) -> tuple[list[float], tuple[str, ...]]:
    pts = {"front": 0.0, **named, "side": 62 * _DEG, "ear": 100 * _DEG, "back": np.pi}
    order = tuple(sorted(pts, key=lambda k: pts[k]))
    return [pts[k] for k in order], order


def _mid_knots(lay: _Layout) -> list[tuple[float, float, float]]:
    e = lay.eye_y
    return [(e + 0.04, lay.slit_y, 3.2), (lay.slit_y, e + lay.nose_tip_y, 3.0),
            (e + lay.nose_tip_y, lay.sn_y, 1.9), (lay.sn_y, lay.mouth_y, 2.3),
            (lay.mouth_y, lay.mouth_y - 0.016, 2.7)]


def _grid_counts(shape: _Shape, density: float) -> tuple:
    """Vertex counts per grid segment; heads sharing them share one topology."""
    knots, order = _col_knots(_column_knots(shape))
    dens = PchipInterpolator(np.array([0, 30, 50, 80, 110, 180]) * _DEG, [0.48, 0.42, 0.27, 0.16, 0.1, 0.09])
    cols = tuple(max(2, int(round(float(dens(0.5 * (a + b))) * (b - a) / _DEG * density)))
                 for a, b in zip(knots[:-1], knots[1:], strict=True))
    mids = tuple(max(2, int(round(abs(a - b) / (sp * 1e-3) * density))) for a, b, sp in _mid_knots(shape.lay))
    return order, cols, mids, max(4, int(round(13 * density))), max(5, int(round(17 * density)))


def _build_grid(shape: _Shape, counts: tuple) -> _Grid:
    lay = shape.lay
    named = _column_knots(shape)
    knots, order = _col_knots(named)
    ref_order, col_counts, mid_counts, n_top, n_bot = counts
    if order != ref_order:
        raise DataError("internal: feature order differs from the template's")
    half = [0.0]
    for a, b, n in zip(knots[:-1], knots[1:], col_counts, strict=True):
        half.extend(np.linspace(a, b, n + 1)[1:])
    half = np.array(half)
    theta = np.concatenate([-half[::-1], half[1:]])
    col_of = {k: int(np.argmin(np.abs(theta - v))) for k, v in named.items()}
    col_of_neg = {k: int(np.argmin(np.abs(theta + v))) for k, v in named.items()}

    y_high = lay.eye_y + 0.04
    y_low = lay.mouth_y - 0.016
    ys = lay.slit_y
    rows: list = [("top", np.pi / 2)]
    for psi in _spaced(np.pi / 2, 0.0, n_top, 0.8)[:-1]:
        rows.append(("top", float(psi)))
    rows.append(("mid", y_high))
    r_eye = r_mouth = -1
    for (a, b, _), n in zip(_mid_knots(lay), mid_counts, strict=True):
        for k, y in enumerate(np.linspace(a, b, n + 1)[1:]):
            rows.append(("mid", float(y)))
            if k == n - 1 and b == ys:
                r_eye = len(rows) - 1
            if k == n - 1 and b == lay.mouth_y:
                r_mouth = len(rows) - 1
    for psi in _spaced(0.0, -np.pi / 2, n_bot, 1.25):
        rows.append(("bot", float(psi)))

    n_rows, n_cols = len(rows), len(theta)
    kinds = {"top": 0, "mid": 1, "bot": 2}
    idx_up = np.zeros((n_rows, n_cols), dtype=np.int64)
    v_theta, v_kind, v_val, v_side, v_row, v_col = [], [], [], [], [], []

    def add(i, j, side):
        v_theta.append(theta[j])
        v_kind.append(kinds[rows[i][0]])
        v_val.append(rows[i][1])
        v_side.append(side)
        v_row.append(i)
        v_col.append(j)
        return len(v_theta) - 1

    for i in range(n_rows):
        for j in range(n_cols):
            idx_up[i, j] = add(i, j, 0)
    idx_dn = idx_up.copy()
    c_eye = {+1: (col_of["eye_in"], col_of["eye_out"]), -1: (col_of_neg["eye_in"], col_of_neg["eye_out"])}
    c_mouth = (col_of_neg["mouth"], col_of["mouth"])
    slits = [(r_eye, *sorted(c_eye[-1])), (r_eye, *sorted(c_eye[+1])), (r_mouth, *sorted(c_mouth))]
    v_side = list(v_side)
    for r, c0, c1 in slits:
        for j in range(c0 + 1, c1):
            v_side[idx_up[r, j]] = 1
            idx_dn[r, j] = add(r, j, -1)
    faces = []
    for i in range(n_rows - 1):
        for j in range(n_cols - 1):
            tl, tr = idx_dn[i, j], idx_dn[i, j + 1]
            bl, br = idx_up[i + 1, j], idx_up[i + 1, j + 1]
            if i == 0:
                faces.append((tl, bl, br))
            elif i == n_rows - 2:
                faces.append((tl, bl, tr))
            else:
                faces.append((tl, bl, br))
                faces.append((tl, br, tr))
    return _Grid(theta=theta, rows=rows, idx_up=idx_up, idx_dn=idx_dn, v_theta=np.array(v_theta),
                 v_kind=np.array(v_kind), v_val=np.array(v_val), v_side=np.array(v_side),
                 v_row=np.array(v_row), v_col=np.array(v_col), faces=np.array(faces, dtype=np.int64),
                 r_eye=r_eye, r_mouth=r_mouth, c_eye=c_eye, c_mouth=c_mouth, y_high=y_high, y_low=y_low)


def _rays(g: _Grid, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray origins and directions for every skin vertex; dy: (n,) shifts of mid-band rows."""
    n = len(g.v_theta)
    th = g.v_theta
    o = np.zeros((n, 3))
    d = np.zeros((n, 3))
    mid = g.v_kind == 1
    o[mid, 1] = g.v_val[mid] + dy[mid]
    d[mid] = np.stack([np.sin(th[mid]), np.zeros(mid.sum()), np.cos(th[mid])], axis=1)
    for kind, y0 in ((0, g.y_high), (2, g.y_low)):
        m = g.v_kind == kind
        psi = g.v_val[m]
        o[m, 1] = y0
        d[m] = np.stack([np.cos(psi) * np.sin(th[m]), np.sin(psi), np.cos(psi) * np.cos(th[m])], axis=1)
    return o, d


def _eye_opening(g: _Grid, shape: _Shape, side: int) -> np.ndarray:
    """(n,) row shifts that open one eye's fissure (0 elsewhere). side: -1 right eye, +1 left eye."""
    lay = shape.lay
    ci, co = g.c_eye[side]
    ti, to = g.theta[ci], g.theta[co]
    s = np.clip((g.v_theta - ti) / (to - ti), 0.0, 1.0)
    inside = (s > 0) & (s < 1) & (g.v_kind == 1)
    up_shape = np.sin(np.pi * s ** (np.log(0.5) / np.log(0.45))) ** 0.8
    lo_shape = np.sin(np.pi * s ** (np.log(0.5) / np.log(0.6))) ** 0.9
    ys = lay.slit_y
    y = g.v_val
    above = (y > ys + 1e-12) | ((np.abs(y - ys) < 1e-12) & (g.v_side == 1))
    below = (y < ys - 1e-12) | ((np.abs(y - ys) < 1e-12) & (g.v_side == -1))
    Lu, Ld = 2.6 * lay.fis_up, 2.6 * lay.fis_down
    fu = np.clip(1.0 - (y - ys) / Lu, 0.0, 1.0) ** 2
    fd = np.clip(1.0 - (ys - y) / Ld, 0.0, 1.0) ** 2
    dy = np.where(above, lay.fis_up * up_shape * fu, 0.0) - np.where(below, lay.fis_down * lo_shape * fd, 0.0)
    return np.where(inside, dy, 0.0)


def _eye_tilt(g: _Grid, shape: _Shape, side: int) -> np.ndarray:
    """(n,) row shifts lifting the outer corner by the canthal tilt, fading away from the eye."""
    lay = shape.lay
    if lay.eye_tilt == 0.0:
        return np.zeros(len(g.v_theta))
    ci, co = g.c_eye[side]
    ti, to = g.theta[ci], g.theta[co]
    s = (g.v_theta - ti) / (to - ti)
    ramp = np.clip(s, -0.3, 1.3) - 0.5
    fade_s = np.clip(1.0 - (np.abs(s - 0.5) - 0.8) / 0.6, 0.0, 1.0)
    fade_y = np.clip(1.0 - np.abs(g.v_val - lay.slit_y) / 0.014, 0.0, 1.0) ** 2
    return np.where(g.v_kind == 1, lay.eye_tilt * ramp * fade_s * fade_y, 0.0)


# ----------------------------------------------------------------------------------------------
# Separate parts: eyeballs, mouth cavity, teeth.

def _eyeball(center, radius, iris_r, side, uv_box):
    """UV-sphere with its pole forward, cornea bulge; uv polar in ``uv_box`` (u0, v0, size)."""
    ai = np.arcsin(min(iris_r / radius, 0.95))
    alphas = np.array([0.0, 0.35 * ai, 0.7 * ai, 0.93 * ai, ai, 1.1 * ai, 1.6 * ai, 2.2 * ai, 1.7, 2.2, 2.7])
    alphas = np.unique(np.clip(alphas, 0, 2.9))
    nb = 18
    betas = np.linspace(0, 2 * np.pi, nb + 1)[:-1]
    verts, uvs = [], []
    u0, v0, size = uv_box
    for k, a in enumerate(alphas):
        bulge = 0.0009 * np.clip(1.0 - (a / (1.25 * ai)) ** 2, 0.0, 1.0) ** 1.5
        r = radius + bulge
        ring = [0.0] if k == 0 else betas
        for b in ring:
            # Slightly wider than tall so the sclera fills the fissure's corners.
            local = np.array([1.14 * r * np.sin(a) * np.cos(b), r * np.sin(a) * np.sin(b), r * np.cos(a)])
            verts.append(center + local)
            rho = a / np.pi * 0.5 * size
            # Mirror the left eye so the texture's nasal side (u > centre) faces the nose on both eyes.
            uvs.append((u0 + 0.5 * size - side * rho * np.cos(b), v0 + 0.5 * size + rho * np.sin(b)))
    faces = []
    for j in range(nb):
        faces.append((0, 1 + j, 1 + (j + 1) % nb))
    for k in range(1, len(alphas) - 1):
        base0 = 1 + (k - 1) * nb
        base1 = 1 + k * nb
        for j in range(nb):
            a0, a1 = base0 + j, base0 + (j + 1) % nb
            b0, b1 = base1 + j, base1 + (j + 1) % nb
            faces.append((a0, b0, b1))
            faces.append((a0, b1, a1))
    f = np.array(faces)
    # Orient outward.
    v = np.array(verts)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if np.sum(np.sum(n * (v[f].mean(axis=1) - center), axis=1)) < 0:
        f = f[:, ::-1]
    return v, np.array(uvs), f


def _mouth_parts(shape: _Shape, uv_mouth, uv_teeth):
    """Mouth cavity (a dark bag behind the lips) and two teeth arcs: a list of (v, uv, f, part, jaw)."""
    lay = shape.lay
    ym, hw = lay.mouth_y, lay.mouth_hw

    def arch_z(x, y):
        return shape.Z0(y) - shape.curv(y) * x * x

    parts = []
    # Cavity: rim just inside the lips, pulled back to a rounded bottom.
    nb, nt = 20, 5
    betas = np.linspace(0, 2 * np.pi, nb + 1)[:-1]
    rim_x = (hw + 0.004) * np.cos(betas)
    rim_y = ym + 0.011 * np.sin(betas) - 0.002
    rim_z = _front_points(shape, np.stack([rim_x, rim_y], axis=1))[:, 2] - 0.0065
    back = np.array([0.0, ym - 0.004, float(arch_z(0.0, ym)) - 0.045])
    verts, uvs, jaw = [], [], []
    u0, v0, size = uv_mouth
    for k in range(nt):
        t = k / (nt - 1)
        for b, rx, ry, rz in zip(betas, rim_x, rim_y, rim_z, strict=True):
            p = np.array([rx, ry, rz]) * (1 - t) + back * t
            p[:2] += np.array([np.cos(b) * 0.006, np.sin(b) * 0.008]) * np.sin(np.pi * t)
            p[0] *= 1.0 + 0.3 * np.sin(np.pi * t)
            verts.append(p)
            rho = (1 - t) * 0.45 * size
            uvs.append((u0 + 0.5 * size + rho * np.cos(b), v0 + 0.5 * size + rho * np.sin(b)))
            jaw.append(1.0 if np.sin(b) < -0.05 else (0.5 if abs(np.sin(b)) <= 0.05 else 0.0))
    faces = []
    for k in range(nt - 1):
        for j in range(nb):
            a0, a1 = k * nb + j, k * nb + (j + 1) % nb
            b0, b1 = (k + 1) * nb + j, (k + 1) * nb + (j + 1) % nb
            faces.append((a0, b1, b0))
            faces.append((a0, a1, b1))
    parts.append((np.array(verts), np.array(uvs), np.array(faces), PART_MOUTH, np.array(jaw)))
    # Teeth: an upper and a lower arc of quads.
    u0, v0, size = uv_teeth
    nx = 14
    xs = np.linspace(-0.82 * hw, 0.82 * hw, nx)
    heights = (ym, ym + 0.009, ym - 0.0028, ym - 0.0022, ym - 0.0095)
    zz = _front_points(shape, np.stack([np.tile(xs, len(heights)), np.repeat(heights, nx)], axis=1))[:, 2]
    skin_z = {yy: zz[k * nx:(k + 1) * nx] for k, yy in enumerate(heights)}
    lip_z = skin_z[ym]
    for upper in (True, False):
        ya, yb = (heights[1], heights[2]) if upper else (heights[3], heights[4])
        dz = 0.0056 if upper else 0.0068
        verts, uvs = [], []
        for r, yy in enumerate((ya, yb)):
            for c, x in enumerate(xs):
                zt = min(float(lip_z[c]) - dz - 0.0015 * (1 - r if upper else r),
                         float(skin_z[yy][c]) - 0.004)
                verts.append((x, yy, zt))
                uvs.append((u0 + size * c / (nx - 1),
                            v0 + size * (0.5 if upper else 0.0) + size * 0.5 * (1 - r)))
        faces = []
        for c in range(nx - 1):
            a0, a1, b0, b1 = c, c + 1, nx + c, nx + c + 1
            faces.append((a0, b0, b1))
            faces.append((a0, b1, a1))
        parts.append((np.array(verts), np.array(uvs), np.array(faces), PART_TEETH,
                      np.full(2 * nx, 0.0 if upper else 1.0)))
    return parts


# ----------------------------------------------------------------------------------------------
# Action units.

def _jaw_membership(p: np.ndarray, side: np.ndarray, lay: _Layout, on_grid_mouth: np.ndarray) -> np.ndarray:
    """(n,) in [0, 1]: how much each skin vertex follows the lower jaw.

    Cut along the mouth slit (upper copy 0, lower copy 1), continuous beyond the corners, fading
    towards the ears, the throat and the back of the neck.
    """
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    ym, hw = lay.mouth_y, lay.mouth_hw
    ex = np.maximum(np.abs(x) - hw, 0.0)
    split = ym + 0.35 * ex
    tau = 0.0008 + 0.3 * ex
    m = 1.0 / (1.0 + np.exp(np.clip((y - split) / tau, -50, 50)))
    m = np.where(on_grid_mouth & (side == 1), 0.0, m)
    m = np.where(on_grid_mouth & (side == -1), 1.0, m)
    m *= np.clip((z + 0.03) / 0.05, 0.0, 1.0)
    m *= np.clip(1.0 - (lay.chin_y - 0.035 - y) / 0.035, 0.0, 1.0)
    m *= np.clip(1.0 - (np.abs(x) - 0.04) / 0.04, 0.0, 1.0) ** 0.5
    m *= np.clip((lay.eye_y - 0.015 - y) / 0.02, 0.0, 1.0)
    return m


def _au_fields(pos: np.ndarray, jaw: np.ndarray, lay: _Layout, shape: _Shape,
               eye_close: dict[int, np.ndarray], skin: np.ndarray) -> np.ndarray:
    """(n_aus, n, 3) displacement fields at weight 1, each a compact bump around surface anchors."""
    n = len(pos)
    S = lay.scale
    out = np.zeros((N_AUS, n, 3))
    idx = {name: i for i, name in enumerate(ACTION_UNITS)}
    ym, hw, e = lay.mouth_y, lay.mouth_hw, lay.eye_y
    by = e + lay.brow_y
    b_in, b_mid, b_out = _brow_curve(lay, np.array([0.1, 0.5, 0.85]))[0] + 0.002
    up = (1.0 - jaw) * skin
    lo = jaw * skin
    # Anchors: frontal (x, y) positions lifted onto the surface, then 4 mm inside it.
    names, xy = [], []
    for sgn, side in ((1.0, "L"), (-1.0, "R")):
        for key, (x, y) in {"corner": (hw, ym + 0.003), "cheek_m": (hw + 0.013, ym + 0.02),
                            "brow_in": (lay.brow_in + 0.003, b_in), "brow_out": (lay.brow_out - 0.005, b_out),
                            "brow_mid": (lay.eye_x - 0.002, b_mid), "cheek_e": (lay.eye_x + 0.003, e - 0.021),
                            "ala": (lay.nose_hw, lay.sn_y + 0.006),
                            "glab": (lay.brow_in + 0.004, by)}.items():
            names.append(key + side)
            xy.append((sgn * x, y))
    for key, (x, y) in {"mouth": (0.0, ym), "ulip": (0.0, ym + 0.006), "llip": (0.0, ym - 0.006),
                        "sn": (0.0, lay.sn_y + 0.004), "brow_c": (0.0, by), "bridge": (0.0, e - 0.004),
                        "philtrum": (0.0, ym + 0.008)}.items():
        names.append(key)
        xy.append((x, y))
    surf = _front_points(shape, np.array(xy))
    anchor = {k: p - np.array([0.0, 0.0, 0.004]) for k, p in zip(names, surf, strict=True)}

    def put(name, vec, weight):
        out[idx[name]] += weight[:, None] * np.asarray(vec, dtype=np.float64)[None, :] * S

    def bump(key, r):
        return _bump3(pos, anchor[key], r)

    # Jaw: rotation about the joints plus a forward glide.
    pivot = np.array([0.0, e - 0.012, -0.005])
    ang = np.deg2rad(18.0)
    c, s = np.cos(ang), np.sin(ang)
    R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    rel = pos - pivot
    rot = rel @ R.T - rel + np.array([0.0, -0.004, 0.013])
    out[idx["jaw_open"]] = jaw[:, None] * rot * S
    rz = 0.03
    for sgn, side, name in ((1.0, "L", "lip_corner_pull_left"), (-1.0, "R", "lip_corner_pull_right")):
        put(name, (sgn * 0.0065, 0.0075, -0.004), skin * bump("corner" + side, (0.026, 0.022, rz)))
        put(name, (sgn * 0.0015, 0.0035, 0.003), skin * bump("cheek_m" + side, (0.02, 0.02, rz)))
        put("lip_stretch", (sgn * 0.0075, -0.0025, -0.003), skin * bump("corner" + side, (0.022, 0.02, rz)))
        put("inner_brow_raise", (0, 0.0075, 0), skin * bump("brow_in" + side, (0.017, 0.018, rz)))
        put("outer_brow_raise", (0, 0.007, 0), skin * bump("brow_out" + side, (0.02, 0.018, rz)))
        # One brow alone: this side's halves of the inner and outer raise.
        one = "brow_raise_left" if sgn > 0 else "brow_raise_right"
        put(one, (0, 0.0075, 0), skin * bump("brow_in" + side, (0.017, 0.018, rz)))
        put(one, (0, 0.007, 0), skin * bump("brow_out" + side, (0.02, 0.018, rz)))
        put("brow_lower", (-sgn * 0.0032, -0.0058, 0.0012),
            skin * bump("brow_mid" + side, (0.027, 0.017, rz)))
        put("cheek_raise", (0, 0.0035, 0.002), skin * bump("cheek_e" + side, (0.028, 0.02, rz)))
        put("nose_wrinkle", (0, 0.003, 0), skin * bump("ala" + side, (0.012, 0.014, rz)))
        put("nose_wrinkle", (0, -0.0025, 0), skin * bump("glab" + side, (0.014, 0.014, rz)))
    b = skin * bump("mouth", (hw + 0.025, 0.026, 0.045))
    out[idx["lip_pucker"], :, 0] += -0.5 * pos[:, 0] * b
    out[idx["lip_pucker"], :, 2] += 0.009 * b * S
    small = bump("mouth", (0.6 * hw, 0.012, 0.04))
    put("lip_pucker", (0, 0.0016, 0), up * small)
    put("lip_pucker", (0, -0.0018, 0), lo * small)
    b = skin * bump("mouth", (hw + 0.005, 0.018, 0.04))
    out[idx["lip_press"], :, 1] += -0.5 * (pos[:, 1] - ym) * b
    out[idx["lip_press"], :, 2] += -0.0028 * b * S
    put("upper_lip_raise", (0, 0.0055, 0.001), up * bump("ulip", (0.9 * hw + 0.006, 0.02, 0.04)))
    put("upper_lip_raise", (0, 0.002, 0.0005), skin * bump("sn", (lay.nose_hw + 0.008, 0.01, 0.04)))
    put("lower_lip_depress", (0, -0.0075, 0.0015), lo * bump("llip", (0.9 * hw + 0.006, 0.02, 0.04)))
    put("brow_lower", (0, -0.002, 0.001), skin * bump("brow_c", (0.012, 0.012, rz)))
    put("nose_wrinkle", (0, -0.002, 0), skin * bump("bridge", (0.015, 0.015, rz)))
    put("nose_wrinkle", (0, 0.0015, 0), up * bump("philtrum", (0.02, 0.012, 0.04)))
    for sgn, name in ((1.0, "mouth_left"), (-1.0, "mouth_right")):
        put(name, (sgn * 0.008, 0, -0.001), skin * bump("mouth", (hw + 0.02, 0.028, 0.045)))
    out[idx["eye_close_left"]] = eye_close[+1]
    out[idx["eye_close_right"]] = eye_close[-1]
    return out


# ----------------------------------------------------------------------------------------------
# The model.

@dataclass(frozen=True, eq=False)
class HeadModel:
    """A head with linear action units: ``vertices(w) = neutral + sum_k w_k * au_deltas[k]``.

    faces: (f, 3) int32; uv: (n, 2) float32; texture: (TEX, TEX, 3) uint8; neutral: (n, 3) float64
    head-frame metres; au_deltas: (n_aus, n, 3) float64; landmark_faces: (68,) int64 and
    landmark_bary: (68, 3) float64 bind the iBUG landmarks to triangles; parts: (n,) int8
    (0 skin, 1 eyeball, 2 mouth cavity, 3 teeth); weld: (n,) int64 vertex sharing each vertex's
    normal (seams and poles); identity: the Identity it was made from, None for avatars.
    """

    name: str
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    neutral: np.ndarray
    au_deltas: np.ndarray
    landmark_faces: np.ndarray
    landmark_bary: np.ndarray
    parts: np.ndarray
    weld: np.ndarray
    identity: Identity | None = None

    def __post_init__(self) -> None:
        for attr, dtype in (("faces", np.int32), ("uv", np.float32), ("texture", np.uint8),
                            ("neutral", np.float64), ("au_deltas", np.float64), ("landmark_faces", np.int64),
                            ("landmark_bary", np.float64), ("parts", np.int8), ("weld", np.int64)):
            arr = np.ascontiguousarray(getattr(self, attr), dtype=dtype)
            arr.setflags(write=False)
            object.__setattr__(self, attr, arr)
        n = len(self.neutral)
        if self.au_deltas.shape != (N_AUS, n, 3):
            raise DataError(f"au_deltas must be ({N_AUS}, {n}, 3), got {self.au_deltas.shape}")
        if self.landmark_faces.shape != (68,) or self.landmark_bary.shape != (68, 3):
            raise DataError("a head needs 68 landmark faces and (68, 3) barycentric weights")
        lm_idx = self.faces[self.landmark_faces].astype(np.int64)
        object.__setattr__(self, "_lm_idx", lm_idx)
        object.__setattr__(self, "_flat", self.au_deltas.reshape(N_AUS, -1))

    @property
    def n_vertices(self) -> int:
        return len(self.neutral)

    @property
    def n_aus(self) -> int:
        return N_AUS

    def _weights(self, weights) -> np.ndarray:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (N_AUS,) or not np.all(np.isfinite(w)):
            raise DataError(f"expected {N_AUS} finite action-unit weights (order: facecast.studio."
                            f"expressions.ACTION_UNITS), got shape {np.shape(weights)}")
        return w

    def vertices(self, weights) -> np.ndarray:
        """weights: (n_aus,) -> (n, 3) float64 head-frame vertex positions."""
        w = self._weights(weights)
        return self.neutral + (w @ self._flat).reshape(-1, 3)

    def normals(self, vertices: np.ndarray) -> np.ndarray:
        """Smooth vertex normals (n, 3) float32 with seam and pole copies sharing one normal."""
        v = np.asarray(vertices, dtype=np.float64)
        f = self.faces.astype(np.int64)
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        corner = self.weld[f].reshape(-1)
        n = len(v)
        acc = np.stack([np.bincount(corner, weights=np.repeat(fn[:, c], 3), minlength=n) for c in range(3)],
                       axis=1)
        nrm = acc[self.weld]
        ln = np.linalg.norm(nrm, axis=1, keepdims=True)
        ln[ln == 0] = 1.0
        return (nrm / ln).astype(np.float32)

    def mesh(self, weights) -> Mesh:
        """The head-frame Mesh at these action-unit weights."""
        v = self.vertices(weights)
        return Mesh(vertices=v, faces=self.faces, uv=self.uv, texture=self.texture, normals=self.normals(v))

    def landmarks(self, weights) -> np.ndarray:
        """weights: (n_aus,) -> (68, 3) float64 head-frame iBUG landmarks."""
        w = self._weights(weights)
        idx = self._lm_idx
        corners = self.neutral[idx] + np.tensordot(w, self.au_deltas[:, idx], axes=1)
        return np.einsum("pk,pkd->pd", self.landmark_bary, corners)


# ----------------------------------------------------------------------------------------------
# Landmark placement.

def _front_points(shape: _Shape, xy: np.ndarray) -> np.ndarray:
    """Front-most surface points above frontal positions. xy: (p, 2) -> (p, 3)."""
    z0 = shape.lay.face_z + shape.lay.nose_proj + 0.03
    o = np.stack([xy[:, 0], xy[:, 1], np.full(len(xy), z0)], axis=1)
    d = np.tile([0.0, 0.0, -1.0], (len(xy), 1))
    t = _raycast(shape.F, o, d, t0=0.0, t1=z0 + 0.25, step=0.003)
    return o + t[:, None] * d


def _surface_normal(shape: _Shape, p: np.ndarray) -> np.ndarray:
    eps = 2e-4
    g = np.stack([shape.F(p + eps * np.eye(3)[k]) - shape.F(p - eps * np.eye(3)[k]) for k in range(3)],
                 axis=1)
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def _contour_targets(shape: _Shape) -> np.ndarray:
    """17 jaw-line points: along frontal rays from below the nose, where the surface turns ~70 deg away."""
    lay = shape.lay
    c = np.array([0.0, lay.eye_y + lay.nose_tip_y + 0.004])
    angs = np.deg2rad(np.linspace(166.0, 374.0, 17))
    dists = np.linspace(0.02, 0.16, 71)
    dirs = np.stack([np.cos(angs), np.sin(angs)], axis=1)
    xy = (c[None, None, :] + dists[None, :, None] * dirs[:, None, :]).reshape(-1, 2)
    pts = _front_points(shape, xy)
    nrm = _surface_normal(shape, pts)
    pts = pts.reshape(17, -1, 3)
    jump = np.zeros(pts.shape[:2], dtype=bool)
    jump[:, 1:] = pts[:, 1:, 2] < pts[:, :-1, 2] - 0.006       # an occluding contour was crossed
    turned = (nrm[:, 2] < np.cos(np.deg2rad(66.0))).reshape(17, -1) | (pts[..., 2] < 0.01) | jump
    # A wide nose reaches past the rays' first samples, and its sides turn away too: the jaw line is
    # the first turn after a frontal sample of the cheek, not on the nose.
    on_nose = ((np.abs(pts[..., 0]) < lay.nose_hw + 0.003) & (pts[..., 1] > lay.sn_y - 0.003))
    cheek = np.cumsum(~turned & ~on_nose, axis=1) > 0
    turned[:, 1:] &= cheek[:, :-1]
    turned[:, 0] = False
    k = np.where(turned.any(axis=1), np.argmax(turned, axis=1), len(dists) - 1)
    # Refine between the last frontal sample and the first turned one.
    a, b = dists[np.maximum(k - 1, 0)], dists[k]
    fine = a[:, None] + (b - a)[:, None] * np.linspace(0, 1, 12)[None, :]
    q = _front_points(shape, (c[None, None, :] + fine[:, :, None] * dirs[:, None, :]).reshape(-1, 2))
    nq = _surface_normal(shape, q)
    q3 = q.reshape(17, 12, 3)
    jq = np.zeros((17, 12), dtype=bool)
    jq[:, 1:] = q3[:, 1:, 2] < q3[:, :-1, 2] - 0.003
    tq = (nq[:, 2] < np.cos(np.deg2rad(66.0))).reshape(17, 12) | (q3[..., 2] < 0.01) | jq
    kk = np.where(tq.any(axis=1), np.argmax(tq, axis=1), 11)
    return q.reshape(17, 12, 3)[np.arange(17), np.maximum(kk - 1, 0)]


def _lip_borders(lay: _Layout, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Upper and lower vermilion border heights above/below the mouth line at frontal x."""
    from .texture import lip_borders
    return lip_borders(lay.mouth_hw, lay.lip_up, lay.lip_lo, x)


def _brow_curve(lay: _Layout, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from .texture import brow_curve
    return brow_curve(lay.eye_y + lay.brow_y, lay.brow_in, lay.brow_out, lay.brow_thick, s)


def _slit_point(g: _Grid, side_copy: int, row: int, theta: float) -> tuple[int, int, float]:
    """The two margin vertices and fraction for a point at angle ``theta`` along a slit row."""
    j = int(np.clip(np.searchsorted(g.theta, theta) - 1, 0, len(g.theta) - 2))
    t = float((theta - g.theta[j]) / (g.theta[j + 1] - g.theta[j]))
    grid = g.idx_up if side_copy == 1 else g.idx_dn
    return int(grid[row, j]), int(grid[row, j + 1]), t


def _bind_edge_point(faces: np.ndarray, a: int, b: int, t: float) -> tuple[int, np.ndarray]:
    """A point ``(1 - t) * v_a + t * v_b`` on an edge, bound to a triangle holding that edge."""
    cand = np.nonzero(np.any(faces == a, axis=1) & np.any(faces == b, axis=1))[0]
    if len(cand) == 0:
        raise DataError("internal: a landmark edge is missing from the mesh")
    fi = int(cand[0])
    f = list(faces[fi])
    bary = np.zeros(3)
    bary[f.index(a)] = 1.0 - t
    bary[f.index(b)] = t
    return fi, bary


def _place_landmarks(shape: _Shape, g: _Grid, pos: np.ndarray, faces: np.ndarray, skin_faces: np.ndarray):
    lay = shape.lay
    targets = np.zeros((68, 3))
    fixed: dict[int, tuple[int, np.ndarray]] = {}
    targets[0:17] = _contour_targets(shape)
    # Brows: upper edge, 17 = right outer ... 21 = right inner; 22 = left inner ... 26 = left outer.
    s = np.linspace(0.0, 1.0, 5)
    by, _, th = _brow_curve(lay, s)
    xy = []
    for k in range(5):
        xy.append((-(lay.brow_in + s[4 - k] * (lay.brow_out - lay.brow_in)), by[4 - k] + 0.3 * th[4 - k]))
    for k in range(5):
        xy.append(((lay.brow_in + s[k] * (lay.brow_out - lay.brow_in)), by[k] + 0.3 * th[k]))
    e = lay.eye_y
    ytip = e + lay.nose_tip_y
    y27 = e + 0.002
    for k in range(4):
        xy.append((0.0, y27 + (ytip - y27) * k / 3.0))
    nb = lay.nose_hw
    for x, dy in ((-0.82 * nb, 0.0045), (-0.45 * nb, 0.0028), (0.0, 0.0012), (0.45 * nb, 0.0028),
                  (0.82 * nb, 0.0045)):
        xy.append((x, lay.sn_y + dy))
    targets[17:36] = _front_points(shape, np.array(xy))
    # Eyes: on the slit margins, 1/3 and 2/3 of the way between the corners.
    for side, base, order in ((-1, 36, "out_in"), (+1, 42, "in_out")):
        ci, co = g.c_eye[side]
        first, last = (co, ci) if order == "out_in" else (ci, co)
        t0, t1 = g.theta[first], g.theta[last]
        r = g.r_eye
        fixed[base] = _bind_corner(faces, g.idx_up[r, first])
        fixed[base + 3] = _bind_corner(faces, g.idx_up[r, last])
        for k, frac in ((1, 1 / 3), (2, 2 / 3)):
            th_ = t0 + (t1 - t0) * frac
            a, b, tt = _slit_point(g, 1, r, th_)
            fixed[base + k] = _bind_edge_point(faces, a, b, tt)
            a, b, tt = _slit_point(g, -1, r, th_)
            fixed[base + (5 if k == 1 else 4)] = _bind_edge_point(faces, a, b, tt)
    # Mouth: slit corners and margins; outer lip on the vermilion borders.
    cr, cl = g.c_mouth
    r = g.r_mouth
    fixed[48] = _bind_corner(faces, g.idx_up[r, cr])
    fixed[54] = _bind_corner(faces, g.idx_up[r, cl])
    tr, tl = g.theta[cr], g.theta[cl]
    inner_up = {60: 0.04, 61: 0.25, 62: 0.5, 63: 0.75, 64: 0.96}
    inner_lo = {67: 0.25, 66: 0.5, 65: 0.75}
    for k, frac in inner_up.items():
        a, b, tt = _slit_point(g, 1, r, tr + (tl - tr) * frac)
        fixed[k] = _bind_edge_point(faces, a, b, tt)
    for k, frac in inner_lo.items():
        a, b, tt = _slit_point(g, -1, r, tr + (tl - tr) * frac)
        fixed[k] = _bind_edge_point(faces, a, b, tt)
    hw = lay.mouth_hw
    xs_up = np.array([-0.6, -0.28, 0.0, 0.28, 0.6]) * hw
    xs_lo = np.array([0.6, 0.3, 0.0, -0.3, -0.6]) * hw
    ub, _ = _lip_borders(lay, xs_up)
    _, lb = _lip_borders(lay, xs_lo)
    xy = [(x, lay.mouth_y + u) for x, u in zip(xs_up, ub, strict=True)]
    xy += [(x, lay.mouth_y - d) for x, d in zip(xs_lo, lb, strict=True)]
    lip_pts = _front_points(shape, np.array(xy))
    targets[49:54] = lip_pts[:5]
    targets[55:60] = lip_pts[5:]
    free = [i for i in range(68) if i not in fixed]
    # Only triangles near some target can be closest; the prefilter keeps the search small.
    cent = pos[faces[skin_faces]].mean(axis=1)
    near = np.zeros(len(skin_faces), dtype=bool)
    for t in targets[free]:
        near |= np.sum((cent - t) ** 2, axis=1) < 0.01 ** 2
    f_idx, bary = lmk.bind_to_surface(targets[free], pos, faces, candidates=skin_faces[near])
    lf = np.zeros(68, dtype=np.int64)
    lb_ = np.zeros((68, 3))
    lf[free], lb_[free] = f_idx, bary
    for k, (fi, b) in fixed.items():
        lf[k], lb_[k] = fi, b
    return lf, lb_


def _bind_corner(faces: np.ndarray, v: int) -> tuple[int, np.ndarray]:
    fi = int(np.nonzero(np.any(faces == v, axis=1))[0][0])
    bary = (faces[fi] == v).astype(np.float64)
    return fi, bary


# ----------------------------------------------------------------------------------------------
# Assembly.

_EYE_UV = (0.0, 0.0, SKIN_V0)          # (u0, v0, size) in the atlas strip below the skin
_MOUTH_UV = (SKIN_V0, 0.0, SKIN_V0)
_TEETH_UV = (2 * SKIN_V0, 0.0, SKIN_V0)


def _build(lay: _Layout, style: Style, name: str, density: float, seed: int,
           identity: Identity | None, template: _Layout | None = None) -> HeadModel:
    rng = np.random.default_rng(seed)
    shape = _Shape(lay, rng)
    counts = _grid_counts(shape, density)
    if template is not None:
        ref = _grid_counts(_Shape(template, np.random.default_rng(0)), density)
        if ref[0] == counts[0]:
            counts = ref
    g = _build_grid(shape, counts)
    n_skin = len(g.v_theta)
    tilt = np.zeros(n_skin)
    for side in (-1, 1):
        tilt += _eye_tilt(g, shape, side)
    open_dy = {side: _eye_opening(g, shape, side) for side in (-1, 1)}
    o, d = _rays(g, tilt + open_dy[-1] + open_dy[1])
    pos = o + _raycast(shape.F, o, d)[:, None] * d
    eye_close = {}
    for side in (-1, 1):
        m = np.abs(open_dy[side]) > 0
        delta = np.zeros((n_skin, 3))
        if m.any():
            oc, dc = _rays(g, tilt + open_dy[-side])
            sub = np.nonzero(m)[0]
            closed = oc[sub] + _raycast(shape.F, oc[sub], dc[sub])[:, None] * dc[sub]
            delta[sub] = closed - pos[sub]
        eye_close[side] = delta
    on_mouth = (g.v_row == g.r_mouth) & (g.v_kind == 1)
    jaw = _jaw_membership(pos, g.v_side, lay, on_mouth)

    # uv of the skin: columns across, rows down the upper part of the atlas.
    n_rows, n_cols = g.idx_up.shape
    uv_skin = np.stack([g.v_col / (n_cols - 1), 1.0 - g.v_row / (n_rows - 1) * (1.0 - SKIN_V0)], axis=1)
    weld = np.arange(n_skin)
    weld[g.idx_up[:, -1]] = g.idx_up[:, 0]
    weld[g.idx_up[0, :]] = g.idx_up[0, 0]
    weld[g.idx_up[-1, :]] = g.idx_up[-1, 0]

    all_v, all_uv, all_f, all_part, all_jaw = [pos], [uv_skin], [g.faces], [np.zeros(n_skin)], [jaw]
    all_weld = [weld]
    base = n_skin
    for side, c in zip((-1, 1), shape.eyes, strict=True):
        v, uvp, f = _eyeball(c, lay.eyeball_r, lay.iris_r, side, _EYE_UV)
        all_v.append(v)
        all_uv.append(uvp)
        all_f.append(f + base)
        all_part.append(np.full(len(v), PART_EYE))
        all_jaw.append(np.zeros(len(v)))
        all_weld.append(np.arange(len(v)) + base)
        base += len(v)
    for v, uvp, f, part, jw in _mouth_parts(shape, _MOUTH_UV, _TEETH_UV):
        all_v.append(v)
        all_uv.append(uvp)
        all_f.append(f + base)
        all_part.append(np.full(len(v), part))
        all_jaw.append(jw)
        all_weld.append(np.arange(len(v)) + base)
        base += len(v)
    V = np.concatenate(all_v)
    UV = np.concatenate(all_uv)
    Fc = np.concatenate(all_f)
    parts = np.concatenate(all_part).astype(np.int8)
    jaw_all = np.concatenate(all_jaw)
    weld_all = np.concatenate(all_weld)
    skin = (parts == PART_SKIN).astype(np.float64)
    n = len(V)
    eyes_full = {s: np.concatenate([eye_close[s], np.zeros((n - n_skin, 3))]) for s in (-1, 1)}
    deltas = _au_fields(V, np.where(parts == PART_EYE, 0.0, jaw_all), lay, shape, eyes_full, skin)

    skin_faces = np.nonzero(np.all(Fc < n_skin, axis=1))[0]
    lf, lb = _place_landmarks(shape, g, V, Fc, skin_faces)

    # Texture: per-texel neutral positions of the skin from the grid.
    iris_angle = float(np.arcsin(min(lay.iris_r / lay.eyeball_r, 0.95)))
    texture = paint_texture(style, lay, _texel_geometry(g, pos, shape, weld), iris_angle,
                            np.random.default_rng(seed + 1))
    model = HeadModel(name=name, faces=Fc, uv=UV, texture=texture, neutral=V, au_deltas=deltas,
                      landmark_faces=lf, landmark_bary=lb, parts=parts, weld=weld_all, identity=identity)
    return model


@dataclass(frozen=True)
class _TexelGeometry:
    """For the skin part of the atlas, per texel (h, w): neutral position and normal (h, w, 3),
    baked ambient occlusion, and distances to the upper and lower lid margins and the mouth line."""

    position: np.ndarray
    normal: np.ndarray
    ao: np.ndarray
    dist_upper_lid: np.ndarray
    dist_lower_lid: np.ndarray
    dist_mouth: np.ndarray


def _ambient_occlusion(pos: np.ndarray, faces: np.ndarray, weld: np.ndarray) -> np.ndarray:
    """(n,) in (0, 1]: darker where the skin lies below its smoothed neighbourhood (creases, sockets)."""
    from scipy.sparse import coo_matrix

    from ..mesh import vertex_normals
    n = len(pos)
    f = weld[faces]
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    A = coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    A.data[:] = 1.0
    deg = np.asarray(A.sum(axis=1)).ravel()
    deg[deg == 0] = 1.0
    nrm = vertex_normals(pos, faces).astype(np.float64)
    p = pos[weld].copy()
    out = np.zeros(n)
    for it in range(1, 41):
        p = 0.5 * p + 0.5 * (A @ p) / deg[:, None]
        if it in (6, 40):
            c = np.sum((p - pos[weld]) * nrm, axis=1)
            out += (70.0 if it == 6 else 18.0) * np.clip(c, 0.0, None)
    return np.clip(1.0 - out, 0.5, 1.0)


def _texel_geometry(g: _Grid, pos: np.ndarray, shape: _Shape, weld: np.ndarray) -> _TexelGeometry:
    from scipy.spatial import cKDTree

    from ..mesh import vertex_normals
    n_rows, n_cols = g.idx_up.shape
    nrm = vertex_normals(pos, g.faces).astype(np.float64)
    acc = np.zeros_like(nrm)
    np.add.at(acc, weld, nrm)
    nrm = acc[weld]
    ao = _ambient_occlusion(pos, g.faces, weld)
    h = int(round(TEX_SIZE * (1.0 - SKIN_V0)))
    w = TEX_SIZE
    v = 1.0 - (np.arange(h) + 0.5) / TEX_SIZE
    u = (np.arange(w) + 0.5) / TEX_SIZE
    rf = (1.0 - v) / (1.0 - SKIN_V0) * (n_rows - 1)
    cf = u * (n_cols - 1)
    r0 = np.clip(np.floor(rf).astype(int), 0, n_rows - 2)
    c0 = np.clip(np.floor(cf).astype(int), 0, n_cols - 2)
    tr = (rf - r0)[:, None, None].astype(np.float32)
    tc = (cf - c0)[None, :, None].astype(np.float32)

    def interp(values):
        values = values.reshape(len(values), -1)
        top0 = values[g.idx_dn[r0][:, c0]]
        top1 = values[g.idx_dn[r0][:, c0 + 1]]
        bot0 = values[g.idx_up[r0 + 1][:, c0]]
        bot1 = values[g.idx_up[r0 + 1][:, c0 + 1]]
        return (top0 * (1 - tc) + top1 * tc) * (1 - tr) + (bot0 * (1 - tc) + bot1 * tc) * tr

    P = interp(pos.astype(np.float32))
    N = interp(nrm.astype(np.float32))
    N /= np.maximum(np.linalg.norm(N, axis=2, keepdims=True), 1e-9)
    AO = interp(ao.astype(np.float32))[..., 0]
    lay = shape.lay

    def margin(grid, row, c_a, c_b):
        lo_, hi_ = sorted((c_a, c_b))
        poly = pos[grid[row, lo_:hi_ + 1]]
        pts = [poly[0]]
        for a, b in zip(poly[:-1], poly[1:], strict=True):
            k = max(1, int(np.ceil(np.linalg.norm(b - a) / 0.0002)))
            pts.extend(a + (b - a) * (np.arange(1, k + 1) / k)[:, None])
        return np.array(pts)

    def dist(lines, box):
        out = np.full(P.shape[:2], np.inf)
        if box.any():
            d, _ = cKDTree(np.concatenate(lines)).query(P[box])
            out[box] = d
        return out

    front = P[..., 2] > lay.face_z - 0.06
    eye_box = front & (np.abs(np.abs(P[..., 0]) - lay.eye_x) < lay.fis_w + 0.006) & \
        (np.abs(P[..., 1] - lay.eye_y) < lay.fis_up + 0.012)
    uppers = [margin(g.idx_up, g.r_eye, *g.c_eye[s]) for s in (-1, 1)]
    lowers = [margin(g.idx_dn, g.r_eye, *g.c_eye[s]) for s in (-1, 1)]
    mouth_box = front & (np.abs(P[..., 0]) < lay.mouth_hw + 0.004) & (np.abs(P[..., 1] - lay.mouth_y) < 0.004)
    return _TexelGeometry(position=P, normal=N, ao=AO, dist_upper_lid=dist(uppers, eye_box),
                          dist_lower_lid=dist(lowers, eye_box),
                          dist_mouth=dist([margin(g.idx_up, g.r_mouth, *g.c_mouth)], mouth_box))


def make_head(identity: Identity, density: float = 1.0, style: Style | None = None) -> HeadModel:
    """The head of ``identity`` (deterministic: the same identity gives the same arrays).

    density scales the grid resolution (1.0: 6,172 vertices; the vertex count grows as density squared);
    style: the albedo's colours and marks (default: the identity's, human_style).
    """
    lay = _layout_from_identity(identity)
    style = human_style(identity) if style is None else style
    return _build(lay, style, f"human-{identity.seed}", density, identity.seed, identity, template=_Layout())


def make_custom_head(name: str, layout_overrides: dict, style: Style, density: float, seed: int) -> HeadModel:
    """A head from explicit layout values (the avatars use this); unknown keys raise DataError."""
    known = {f.name for f in fields(_Layout)}
    bad = sorted(set(layout_overrides) - known)
    if bad:
        raise DataError(f"unknown head layout keys {bad}; known: {sorted(known)}")
    lay = replace(_Layout(), **layout_overrides)
    return _build(lay, style, name, density, seed, None)
