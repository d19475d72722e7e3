"""How an imported avatar makes the studio's action units (facecast.studio.expressions.ACTION_UNITS) from
morph targets named by other tools: ARKit-52 blendshapes (the table of enroll.arkit) and VRM presets.

Each unit maps to alternatives, tried in order: a combination ``{name: weight}`` of ARKit blendshapes,
then of VRM 1.0 presets, then of VRM 0.x presets. An avatar realises a unit with the first alternative
whose every name it has; an action unit at weight w drives each named shape at ``weight * w``.

==========================  ===================================================  ==============  ============
unit                        ARKit                                                VRM 1.0         VRM 0.x
==========================  ===================================================  ==============  ============
jaw_open                    jawOpen                                              aa              a
lip_corner_pull_left/right  mouthSmileLeft / mouthSmileRight                     happy 0.5       joy 0.5
lip_stretch                 mouthStretchLeft + mouthStretchRight                 ih              i
lip_pucker                  mouthPucker                                          ou              u
lip_press                   mouthPressLeft + mouthPressRight                     -               -
upper_lip_raise             mouthUpperUpLeft + mouthUpperUpRight                 -               -
lower_lip_depress           mouthLowerDownLeft + mouthLowerDownRight             ee              e
inner_brow_raise            browInnerUp                                          sad             sorrow
outer_brow_raise            browOuterUpLeft + browOuterUpRight                   surprised       -
brow_lower                  browDownLeft + browDownRight                         angry           angry
eye_close_left/right        eyeBlinkLeft / eyeBlinkRight                         blinkLeft/Right blink_l/_r
cheek_raise                 cheekSquintLeft + cheekSquintRight                   -               -
nose_wrinkle                noseSneerLeft + noseSneerRight                       -               -
mouth_left/right            mouthLeft / mouthRight                               -               -
brow_raise_left/right       browOuterUpLeft / browOuterUpRight + 0.5 browInnerUp -               -
==========================  ===================================================  ==============  ============

VRM has no one-sided smile: each lip-corner unit drives half of "happy" ("joy"), so both together make
the preset's full smile. ARKit and VRM name the face's own sides, as the action units do. On an avatar
the weights are not clipped: its mesh is linear in the unit weights.
"""

from __future__ import annotations

from facecast.studio.expressions import ACTION_UNITS

from .arkit import AU_TO_ARKIT

VRM1_PRESETS: tuple[str, ...] = (
    "happy", "angry", "sad", "relaxed", "surprised", "aa", "ih", "ou", "ee", "oh", "blink", "blinkLeft",
    "blinkRight", "lookUp", "lookDown", "lookLeft", "lookRight", "neutral",
)
"""VRM 1.0 expression presets (VRMC_vrm expressions.preset)."""

VRM0_PRESETS: tuple[str, ...] = (
    "neutral", "a", "i", "u", "e", "o", "blink", "joy", "angry", "sorrow", "fun", "lookup", "lookdown",
    "lookleft", "lookright", "blink_l", "blink_r",
)
"""VRM 0.x blend shape group presets (VRM blendShapeMaster presetName)."""


AU_TO_VRM1: dict[str, dict[str, float]] = {
    "jaw_open": {"aa": 1.0},
    "lip_corner_pull_left": {"happy": 0.5},
    "lip_corner_pull_right": {"happy": 0.5},
    "lip_stretch": {"ih": 1.0},
    "lip_pucker": {"ou": 1.0},
    "lower_lip_depress": {"ee": 1.0},
    "inner_brow_raise": {"sad": 1.0},
    "outer_brow_raise": {"surprised": 1.0},
    "brow_lower": {"angry": 1.0},
    "eye_close_left": {"blinkLeft": 1.0},
    "eye_close_right": {"blinkRight": 1.0},
}
"""Action unit -> VRM 1.0 preset weights (units VRM has no preset for are absent)."""

AU_TO_VRM0: dict[str, dict[str, float]] = {
    "jaw_open": {"a": 1.0},
    "lip_corner_pull_left": {"joy": 0.5},
    "lip_corner_pull_right": {"joy": 0.5},
    "lip_stretch": {"i": 1.0},
    "lip_pucker": {"u": 1.0},
    "lower_lip_depress": {"e": 1.0},
    "inner_brow_raise": {"sorrow": 1.0},
    "brow_lower": {"angry": 1.0},
    "eye_close_left": {"blink_l": 1.0},
    "eye_close_right": {"blink_r": 1.0},
}
"""Action unit -> VRM 0.x preset weights (units VRM 0.x has no preset for are absent)."""


def unit_alternatives(unit: str) -> list[dict[str, float]]:
    """The ways to make action unit ``unit`` from named shapes, in the order they are tried: the unit's
    own name (a shape named exactly like the unit, as facecast's exported avatars have), ARKit, VRM 1.0,
    VRM 0.x."""
    if unit not in ACTION_UNITS:
        raise KeyError(unit)
    out = [{unit: 1.0}]
    if unit in AU_TO_ARKIT:
        out.append(dict(AU_TO_ARKIT[unit]))
    for table in (AU_TO_VRM1, AU_TO_VRM0):
        if unit in table:
            out.append(dict(table[unit]))
    return out
