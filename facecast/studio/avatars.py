"""Stylised avatar heads: the same HeadModel interface, action units and landmarks on their own shapes.

Each avatar is a hand-set layout far outside the human range plus its own colours; about 2,740
vertices each (the paper's avatar size).
"""

from __future__ import annotations

from functools import lru_cache

from ..errors import UsageError
from .head import HeadModel, make_custom_head
from .texture import Style

AVATAR_NAMES = ("cartoon", "ogre", "alien")

_SPECS = {
    # Big round skull, huge eyes, button nose, small chin.
    "cartoon": dict(
        layout=dict(
            eye_x=0.035, eyeball_r=0.0175, fis_w=0.0185, fis_up=0.0115, fis_down=0.0075, iris_r=0.0098,
            eye_depth=0.005, socket=0.002, brow_ridge=0.001,
            brow_y=0.034, brow_in=0.013, brow_out=0.056, brow_thick=0.008,
            nose_tip_y=-0.034, nose_base=0.008, nose_proj=0.013, nose_hw=0.012, nose_bridge_hw=0.006,
            mouth_gap=0.016, mouth_hw=0.026, lip_up=0.005, lip_lo=0.007, lip_proj=0.002,
            chin_gap=0.032, chin_proj=0.002, chin_hw=0.032, jaw_hw=0.058, cheek_hw=0.075, cheekbone=0.001,
            cranium=(0.092, 0.118, 0.106), face_z=0.092, forehead=1.35, ear=1.25, neck=0.85,
            hair_volume=0.008, hairline=0.085),
        style=Style(
            skin=(1.0, 0.83, 0.7), hair_color=(0.92, 0.42, 0.1), brow_color=(0.45, 0.18, 0.05),
            lip=(0.9, 0.42, 0.48), iris=(0.2, 0.5, 0.95), pupil_frac=0.45, blush=1.6, mottling=0.25,
            freckles=0.7, hairline=0.085, cheek_color=(1.0, 0.45, 0.45)),
        density=0.615, seed=101),
    # Wide heavy jaw, deep small eyes under a massive brow, broad flat nose, green warty skin.
    "ogre": dict(
        layout=dict(
            eye_x=0.037, eyeball_r=0.0105, fis_w=0.0105, fis_up=0.0042, fis_down=0.003, iris_r=0.0052,
            socket=0.007, brow_ridge=0.011,
            brow_y=0.02, brow_in=0.018, brow_out=0.058, brow_thick=0.009,
            nose_tip_y=-0.043, nose_base=0.014, nose_proj=0.028, nose_hw=0.03, nose_bridge_hw=0.012,
            mouth_gap=0.024, mouth_hw=0.042, lip_up=0.009, lip_lo=0.013, lip_proj=0.005,
            chin_gap=0.062, chin_proj=0.007, chin_hw=0.062, jaw_hw=0.088, cheek_hw=0.086, cheekbone=0.007,
            cranium=(0.084, 0.092, 0.104), face_z=0.096, forehead=0.7, ear=1.5, neck=1.35, scale=1.3),
        style=Style(
            skin=(0.45, 0.62, 0.3), hair=0.0, brow_color=(0.12, 0.16, 0.06), lip=(0.33, 0.42, 0.2),
            iris=(0.85, 0.62, 0.08), sclera=(0.88, 0.86, 0.66), warts=0.9, spots=0.4, blush=0.0,
            cheek_color=(0.5, 0.6, 0.25)),
        density=0.59, seed=202),
    # Tall narrow skull, long face, huge black tilted eyes, no brows, a slit nose, a tiny mouth.
    "alien": dict(
        layout=dict(
            eye_x=0.031, eyeball_r=0.0175, fis_w=0.0192, fis_up=0.0105, fis_down=0.0062, iris_r=0.0168,
            eye_tilt=0.0065, socket=0.002, brow_ridge=0.0, brow_y=0.03, brow_thick=0.0,
            nose_tip_y=-0.042, nose_base=0.006, nose_proj=0.004, nose_hw=0.008, nose_bridge_hw=0.004,
            mouth_gap=0.03, mouth_hw=0.015, lip_up=0.0025, lip_lo=0.003, lip_proj=0.001,
            chin_gap=0.05, chin_proj=0.002, chin_hw=0.014, jaw_hw=0.04, cheek_hw=0.068, cheekbone=0.004,
            cranium=(0.086, 0.138, 0.112), face_z=0.088, forehead=1.45, ear=0.35, neck=0.72),
        style=Style(
            skin=(0.64, 0.72, 0.68), hair=0.0, brows=0.0, lashes=0.0, lip=(0.5, 0.58, 0.55),
            iris=(0.02, 0.02, 0.03), sclera=(0.04, 0.05, 0.06), pupil_frac=0.0, spots=0.35, blush=0.0,
            cheek_color=(0.6, 0.72, 0.7)),
        density=0.585, seed=303),
}


@lru_cache(maxsize=8)
def make_avatar(name: str) -> HeadModel:
    """The avatar called ``name`` (one of AVATAR_NAMES); deterministic, cached per process."""
    spec = _SPECS.get(name)
    if spec is None:
        raise UsageError(f"unknown avatar {name!r}; choose one of {', '.join(AVATAR_NAMES)}")
    return make_custom_head(f"avatar-{name}", spec["layout"], spec["style"], spec["density"], spec["seed"])
