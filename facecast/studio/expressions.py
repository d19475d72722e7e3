"""Named facial action units, their weight vectors, named expressions and seeded smooth trajectories.

A weight vector is ``(n_aus,) float64`` in [0, 1] in the order of :data:`ACTION_UNITS`; each head
(``facecast.studio.head.HeadModel``) realises every unit as a local displacement field at weight 1.
"left" and "right" are the subject's own sides: "left" moves the +x half of the head frame
(iBUG 42-47, 54), "right" the -x half (iBUG 36-41, 48).

Units and their nearest ARKit blendshapes (for interop; the ARKit names are the face's own sides):

==========================  ==========================================
unit                        ARKit
==========================  ==========================================
jaw_open                    jawOpen
lip_corner_pull_left/right  mouthSmileLeft / mouthSmileRight
lip_stretch                 mouthStretchLeft + mouthStretchRight
lip_pucker                  mouthPucker
lip_press                   mouthPressLeft + mouthPressRight
upper_lip_raise             mouthUpperUpLeft + mouthUpperUpRight
lower_lip_depress           mouthLowerDownLeft + mouthLowerDownRight
inner_brow_raise            browInnerUp
outer_brow_raise            browOuterUpLeft + browOuterUpRight
brow_lower                  browDownLeft + browDownRight
eye_close_left/right        eyeBlinkLeft / eyeBlinkRight
cheek_raise                 cheekSquintLeft + cheekSquintRight
nose_wrinkle                noseSneerLeft + noseSneerRight
mouth_left/right            mouthLeft / mouthRight
brow_raise_left/right       browOuterUpLeft / browOuterUpRight (+ half of browInnerUp)
==========================  ==========================================

The one-sided brow units come last (appended): the first :data:`N_TRAJECTORY_AUS` units keep their
indices, and :func:`expression_trajectory` draws from them alone unless asked for ``units``, so every
seeded trajectory made before they existed is unchanged (the appended columns are zero).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..errors import DataError, UsageError

ACTION_UNITS: tuple[str, ...] = (
    "jaw_open",
    "lip_corner_pull_left",
    "lip_corner_pull_right",
    "lip_stretch",
    "lip_pucker",
    "lip_press",
    "upper_lip_raise",
    "lower_lip_depress",
    "inner_brow_raise",
    "outer_brow_raise",
    "brow_lower",
    "eye_close_left",
    "eye_close_right",
    "cheek_raise",
    "nose_wrinkle",
    "mouth_left",
    "mouth_right",
    "brow_raise_left",
    "brow_raise_right",
)
N_AUS = len(ACTION_UNITS)
N_TRAJECTORY_AUS = 17
"""How many leading units the default random trajectories draw from (those before the brow pair)."""
_INDEX = {name: i for i, name in enumerate(ACTION_UNITS)}

# Pairs that pull the same tissue in opposite directions; random combinations avoid mixing them.
CONFLICTS = (
    ("mouth_left", "mouth_right"),
    ("lip_pucker", "lip_stretch"),
    ("lip_pucker", "lip_corner_pull_left"),
    ("lip_pucker", "lip_corner_pull_right"),
    ("lip_press", "jaw_open"),
    ("lip_press", "upper_lip_raise"),
    ("lip_press", "lower_lip_depress"),
    ("brow_lower", "inner_brow_raise"),
    ("brow_lower", "outer_brow_raise"),
    ("brow_lower", "brow_raise_left"),
    ("brow_lower", "brow_raise_right"),
)


def au_index(name: str) -> int:
    """Position of the action unit ``name`` in :data:`ACTION_UNITS`; DataError for an unknown name."""
    try:
        return _INDEX[name]
    except KeyError:
        raise DataError(f"unknown action unit {name!r}; known units: {', '.join(ACTION_UNITS)}") from None


def weights_from_dict(d: Mapping[str, float]) -> np.ndarray:
    """``{name: weight}`` -> (n_aus,) float64; missing units are 0. Unknown names raise DataError."""
    w = np.zeros(N_AUS)
    for name, value in d.items():
        v = float(value)
        if not np.isfinite(v):
            raise DataError(f"action unit {name!r} has a non-finite weight {value!r}")
        w[au_index(name)] = v
    return w


def weights_to_dict(w: np.ndarray) -> dict[str, float]:
    """(n_aus,) weights -> ``{name: weight}`` for every unit (JSON friendly floats)."""
    w = np.asarray(w, dtype=np.float64).reshape(-1)
    if w.shape != (N_AUS,):
        raise DataError(f"expected {N_AUS} action-unit weights, got {w.shape[0]}")
    return {name: float(x) for name, x in zip(ACTION_UNITS, w, strict=True)}


def named_expressions() -> dict[str, np.ndarray]:
    """A few full expressions for contact sheets and scripted sequences: name -> (n_aus,) weights."""
    table = {
        "neutral": {},
        "smile": {"lip_corner_pull_left": 0.9, "lip_corner_pull_right": 0.9, "cheek_raise": 0.6},
        "laugh": {"lip_corner_pull_left": 1.0, "lip_corner_pull_right": 1.0, "cheek_raise": 0.8,
                  "jaw_open": 0.45, "upper_lip_raise": 0.3},
        "surprise": {"inner_brow_raise": 1.0, "outer_brow_raise": 1.0, "jaw_open": 0.6},
        "anger": {"brow_lower": 1.0, "lip_press": 0.8, "nose_wrinkle": 0.4},
        "sad": {"inner_brow_raise": 0.9, "brow_lower": 0.0, "lower_lip_depress": 0.35, "lip_stretch": 0.25,
                "eye_close_left": 0.2, "eye_close_right": 0.2},
        "disgust": {"nose_wrinkle": 1.0, "upper_lip_raise": 0.7, "brow_lower": 0.4},
        "fear": {"inner_brow_raise": 0.8, "outer_brow_raise": 0.5, "lip_stretch": 0.8, "jaw_open": 0.25},
        "wink_left": {"eye_close_left": 1.0, "lip_corner_pull_left": 0.5, "cheek_raise": 0.3},
        "wink_right": {"eye_close_right": 1.0, "lip_corner_pull_right": 0.5, "cheek_raise": 0.3},
        "pucker": {"lip_pucker": 1.0},
        "mouth_open": {"jaw_open": 1.0},
        "blink": {"eye_close_left": 1.0, "eye_close_right": 1.0},
        "smirk_left": {"lip_corner_pull_left": 0.8, "mouth_left": 0.5},
    }
    return {name: weights_from_dict(d) for name, d in table.items()}


def asymmetric_expressions() -> dict[str, np.ndarray]:
    """The one-sided test sequence: wink, half smile and one raised brow on each side -> (n_aus,) weights."""
    table = {
        "wink_left": {"eye_close_left": 1.0},
        "wink_right": {"eye_close_right": 1.0},
        "half_smile_left": {"lip_corner_pull_left": 1.0},
        "half_smile_right": {"lip_corner_pull_right": 1.0},
        "brow_raise_left": {"brow_raise_left": 1.0},
        "brow_raise_right": {"brow_raise_right": 1.0},
    }
    return {name: weights_from_dict(d) for name, d in table.items()}


def _conflict_free(names: list[str]) -> bool:
    s = set(names)
    return not any(a in s and b in s for a, b in CONFLICTS)


class Deck:
    """The units in shuffled rounds: each round deals every unit of the pool once, so that over a
    trajectory every unit comes up about equally often (independent draws leave some units out of a
    short trajectory altogether)."""

    def __init__(self, rng: np.random.Generator, units: np.ndarray):
        self.rng, self.units, self.order = rng, units, []

    def deal(self, k: int) -> list[int]:
        """k different, conflict-free units from the front of the deck (fewer where the pool cannot give
        k); a unit that does not fit the ones already dealt stays in front for the next keyframe."""
        picks: list[int] = []
        i, limit = 0, len(self.order) + 2 * self.units.size  # at most two fresh rounds are looked at
        while len(picks) < k and i < limit:
            if i >= len(self.order):
                self.order += [int(u) for u in self.rng.permutation(self.units)]
            u = self.order[i]
            if u not in picks and _conflict_free([ACTION_UNITS[j] for j in picks + [u]]):
                picks.append(u)
                del self.order[i]
            else:
                i += 1
        return picks


def _random_target(rng: np.random.Generator, named: list[np.ndarray], units: np.ndarray,
                   deck: Deck | None = None) -> np.ndarray:
    """One keyframe: neutral, a single unit, a combination, or a scaled named expression.

    units: (n_units,) int the unit indices singles and combinations draw from, independently for each
    keyframe, or dealt by ``deck`` when given."""
    kind = rng.choice(["neutral", "single", "combo", "named"], p=[0.15, 0.3, 0.3, 0.25])
    w = np.zeros(N_AUS)
    if kind == "neutral":
        return w
    # Subtle (0.1-0.4) or marked-to-extreme (0.5-1) intensities, both common.
    def intensity() -> float:
        return float(rng.uniform(0.1, 0.4) if rng.random() < 0.4 else rng.uniform(0.5, 1.0))
    if kind == "single":
        value = intensity()  # drawn before the unit, as trajectories made before decks did
        w[deck.deal(1)[0] if deck is not None else int(units[int(rng.integers(units.size))])] = value
        return w
    if kind == "named":
        base = named[int(rng.integers(1, len(named)))]  # skip neutral
        return np.clip(base * rng.uniform(0.35, 1.0), 0.0, 1.0)
    if deck is not None:
        picks = deck.deal(int(rng.integers(2, 5)))
    else:
        for _ in range(20):
            k = int(rng.integers(2, 5))
            picks = list(units[rng.choice(units.size, size=k, replace=False)])
            if _conflict_free([ACTION_UNITS[i] for i in picks]):
                break
    for i in picks:
        w[int(i)] = intensity()
    return w


def _ease(t: np.ndarray) -> np.ndarray:
    """Smootherstep: zero first and second derivatives at both ends."""
    return t * t * t * (t * (6.0 * t - 15.0) + 10.0)


def expression_trajectory(n_frames: int, rng: np.random.Generator, fps: float = 25.0,
                          hold_s: tuple[float, float] = (0.1, 1.2),
                          transition_s: tuple[float, float] = (0.25, 0.9),
                          blink_rate_hz: float = 0.25,
                          units: tuple[str, ...] | None = None, balanced: bool = False) -> np.ndarray:
    """A smooth, seeded sequence of expressions: (n_frames, n_aus) float64 in [0, 1].

    Keyframes (neutral, single units, combinations, scaled named expressions, at subtle and extreme
    intensities) are joined by eased transitions of ``transition_s`` seconds and held for ``hold_s``
    seconds; quick blinks (both eyes, ~0.25 s) are overlaid at ``blink_rate_hz`` on average.
    units: the action units single-unit and combined keyframes draw from, and then the one-sided
    expressions (:func:`asymmetric_expressions`) join the named ones; None: the first
    :data:`N_TRAJECTORY_AUS` units and the named expressions only (the trajectories made before the
    one-sided brow units existed, bit for bit). balanced: single-unit and combined keyframes take their
    units from shuffled rounds of the pool (every unit once a round) instead of independent draws, so
    that a short trajectory still shows every unit several times; False keeps the trajectories as before.
    """
    n_frames = int(n_frames)
    if n_frames < 1:
        raise UsageError(f"a trajectory needs at least one frame, got {n_frames}")
    if not (fps > 0 and np.isfinite(fps)):
        raise UsageError(f"fps must be positive, got {fps}")
    for name, (lo, hi) in (("hold_s", hold_s), ("transition_s", transition_s)):
        if not (0 <= lo <= hi):
            raise UsageError(f"{name} must be (low, high) with 0 <= low <= high, got {(lo, hi)}")
    named = list(named_expressions().values())
    if units is None:
        pool = np.arange(N_TRAJECTORY_AUS)
    else:
        pool = np.array(sorted({au_index(u) for u in units}), dtype=np.int64)
        if pool.size < 4:
            raise UsageError(f"a trajectory needs at least 4 action units to draw from, got {len(pool)}")
        named += list(asymmetric_expressions().values())
    deck = Deck(rng, pool) if balanced else None
    out = np.zeros((n_frames, N_AUS))
    cur = np.zeros(N_AUS)
    f = 0
    while f < n_frames:
        target = _random_target(rng, named, pool, deck)
        n_tr = max(1, int(round(rng.uniform(*transition_s) * fps)))
        n_hold = int(round(rng.uniform(*hold_s) * fps))
        t = _ease(np.arange(1, n_tr + 1) / n_tr)[:, None]
        seg = np.concatenate([cur + (target - cur) * t, np.repeat(target[None], n_hold, axis=0)])
        take = min(len(seg), n_frames - f)
        out[f:f + take] = seg[:take]
        f += take
        cur = target
    # Blinks: a fast close-open bump added to both eyelids.
    n_blinks = rng.poisson(blink_rate_hz * n_frames / fps)
    width = max(2.0, 0.12 * fps)
    frames = np.arange(n_frames)
    for c in rng.uniform(0, n_frames, size=n_blinks):
        bump = np.exp(-0.5 * ((frames - c) / (width / 2.0)) ** 2)
        for name in ("eye_close_left", "eye_close_right"):
            i = _INDEX[name]
            out[:, i] = out[:, i] + (1.0 - out[:, i]) * bump
    return np.clip(out, 0.0, 1.0)
