"""The two wire messages as frozen values: a Frame per fitted camera frame, a Profile per player.

Paper symbols: C_G is the gamer's appearance parameter vector (m,), A0 the (n, m) appearance
transformation matrix (ATM) mapping it to the avatar's C_A = A0 @ C_G (eq. 11); pose is
P = [theta_x, theta_y, theta_z, t_x, t_y, s].
"""

from __future__ import annotations

import math
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .keys import validate_id
from .limits import (
    MAX_APPEARANCE,
    MAX_ATM_DIM,
    MAX_AVATARS,
    MAX_STR_LEN,
    MAX_UNITS,
    N_POSE,
    PROFILE_SCHEMA,
    PROFILE_SCHEMAS,
    SEQ_LIMIT,
    WIRE_VERSION,
    ProtocolError,
)
from .quantize import Ranges

WIRE_MODES = ("lost", "moaam", "soaam-left", "soaam-right", "soaam")
"""What produced a Frame: multi-objective fit on both cameras, a single-objective fit on one camera
(``soaam`` for a one-camera rig), or ``lost`` when no face was tracked. The wire carries the index."""


def _frozen_vector(values, n: int | None, what: str) -> np.ndarray:
    a = np.array(values, dtype=np.float64, copy=True)
    if a.ndim != 1 or (n is not None and a.size != n):
        want = f"({n},)" if n is not None else "(k,)"
        raise ProtocolError("shape", f"{what} must be {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ProtocolError("nonfinite", f"{what} must be finite")
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class Frame:
    """One fitted frame. pose: (6,) float64; appearance: C_G, (m,) float64 with m <= MAX_APPEARANCE;
    capture_time: seconds on the sender's clock; fit_error: the fit's residual (>= 0)."""

    seq: int
    capture_time: float
    pose: np.ndarray
    appearance: np.ndarray
    fit_error: float
    mode: str = "moaam"
    version: int = WIRE_VERSION

    def __post_init__(self) -> None:
        if isinstance(self.seq, bool) or not isinstance(self.seq, int | np.integer):
            raise ProtocolError("type", f"seq must be an int, got {type(self.seq).__name__}")
        if not 0 <= int(self.seq) < SEQ_LIMIT:
            raise ProtocolError("value", f"seq must be in [0, 2**32), got {self.seq}")
        object.__setattr__(self, "seq", int(self.seq))
        for name in ("capture_time", "fit_error"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
                raise ProtocolError("type", f"{name} must be a number, got {type(value).__name__}")
            if not math.isfinite(float(value)):
                raise ProtocolError("nonfinite", f"{name} must be finite, got {value}")
            object.__setattr__(self, name, float(value))
        if self.fit_error < 0:
            raise ProtocolError("value", f"fit_error must be >= 0, got {self.fit_error}")
        if self.mode not in WIRE_MODES:
            raise ProtocolError("value", f"mode must be one of {WIRE_MODES}, got {self.mode!r}")
        if self.version != WIRE_VERSION:
            raise ProtocolError("version", f"this build speaks version {WIRE_VERSION}, not {self.version}")
        object.__setattr__(self, "pose", _frozen_vector(self.pose, N_POSE, "pose"))
        appearance = _frozen_vector(self.appearance, None, "appearance")
        if appearance.size > MAX_APPEARANCE:
            raise ProtocolError("shape", f"at most {MAX_APPEARANCE} appearance parameters")
        object.__setattr__(self, "appearance", appearance)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Frame):
            return NotImplemented
        return (self.seq == other.seq and self.capture_time == other.capture_time
                and self.fit_error == other.fit_error and self.mode == other.mode
                and self.version == other.version and np.array_equal(self.pose, other.pose)
                and np.array_equal(self.appearance, other.appearance))

    __hash__ = None  # type: ignore[assignment]


def _frozen_atm(a, avatar: str) -> np.ndarray:
    m = np.array(a, dtype=np.float64, copy=True)
    if m.ndim != 2 or not (1 <= m.shape[0] <= MAX_ATM_DIM and 1 <= m.shape[1] <= MAX_ATM_DIM):
        raise ProtocolError("shape", f"ATM of avatar {avatar!r} must be (n, m) with 1 <= n, m <= "
                                     f"{MAX_ATM_DIM}, got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ProtocolError("nonfinite", f"ATM of avatar {avatar!r} must be finite")
    m.flags.writeable = False
    return m


@dataclass(frozen=True, eq=False)
class UnitMap:
    """Action-unit weights from a gamer's appearance parameters: ``w = clip(matrix @ C_G + offset, 0, 1)``.

    units: (n_units,) action-unit names (ids: letters, digits, '_', '-'); matrix: (n_units, m) float64;
    offset: (n_units,) float64. Learned at enrolment, where the true weights of the key expressions are
    known; carried in schema-2 Profiles.
    """

    units: tuple[str, ...]
    matrix: np.ndarray
    offset: np.ndarray

    def __post_init__(self) -> None:
        if isinstance(self.units, str) or not isinstance(self.units, Sequence):
            raise ProtocolError("type", "units must be a sequence of names")
        units = tuple(validate_id(u, "action unit") for u in self.units)
        if not 1 <= len(units) <= MAX_UNITS or len(set(units)) != len(units):
            raise ProtocolError("value", f"an action-unit map needs 1 to {MAX_UNITS} distinct units")
        matrix = np.array(self.matrix, dtype=np.float64, copy=True)
        if matrix.ndim != 2 or not 1 <= matrix.shape[1] <= MAX_ATM_DIM:
            raise ProtocolError("shape", f"the action-unit map must be (n_units, m) with 1 <= m <= "
                                         f"{MAX_ATM_DIM}, got {matrix.shape}")
        if not np.all(np.isfinite(matrix)):
            raise ProtocolError("nonfinite", "the action-unit map must be finite")
        matrix.flags.writeable = False
        if matrix.shape[0] != len(units):
            raise ProtocolError("shape", f"{len(units)} action units but the map has {matrix.shape[0]} rows")
        object.__setattr__(self, "units", units)
        object.__setattr__(self, "matrix", matrix)
        object.__setattr__(self, "offset", _frozen_vector(self.offset, len(units), "action-unit offset"))

    @property
    def n_appearance(self) -> int:
        """m, the number of gamer appearance parameters the map takes."""
        return self.matrix.shape[1]

    def apply(self, appearance: np.ndarray) -> np.ndarray:
        """Weights in [0, 1] of C_G: appearance (m,) -> (n_units,), or (n, m) -> (n, n_units)."""
        c = np.asarray(appearance, dtype=np.float64)
        return np.clip(c @ self.matrix.T + self.offset, 0.0, 1.0)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, UnitMap):
            return NotImplemented
        return (self.units == other.units and np.array_equal(self.matrix, other.matrix)
                and np.array_equal(self.offset, other.offset))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class Profile:
    """What a renderer needs to draw a player: one ATM per avatar and the Frame quantisation.

    avatar_ids: (n_avatars,) ids; atms: one A0 per avatar, each (n_avatar_params, m) float64 where
    m = ranges.n_appearance; model_hashes: name -> content hash of the models the ATMs were made for;
    units: the player's action-unit map (schema 2 only), or None.
    """

    player: str
    avatar_ids: tuple[str, ...]
    atms: tuple[np.ndarray, ...]
    ranges: Ranges
    model_hashes: Mapping[str, str] = field(default_factory=dict)
    schema: int = PROFILE_SCHEMA
    version: int = WIRE_VERSION
    units: UnitMap | None = None

    def __post_init__(self) -> None:
        validate_id(self.player, "player")
        if isinstance(self.avatar_ids, str) or not isinstance(self.avatar_ids, Sequence):
            raise ProtocolError("type", "avatar_ids must be a sequence of ids")
        ids = tuple(validate_id(a, "avatar id") for a in self.avatar_ids)
        if len(set(ids)) != len(ids):
            raise ProtocolError("value", "avatar ids must be unique")
        if len(ids) > MAX_AVATARS:
            raise ProtocolError("value", f"at most {MAX_AVATARS} avatars")
        if not isinstance(self.ranges, Ranges):
            raise ProtocolError("type", "ranges must be a Ranges")
        if len(self.atms) != len(ids):
            raise ProtocolError("value", f"{len(ids)} avatar ids but {len(self.atms)} ATMs")
        atms = tuple(_frozen_atm(a, i) for a, i in zip(self.atms, ids, strict=True))
        m = self.ranges.n_appearance
        for i, a in zip(ids, atms, strict=True):
            if a.shape[1] != m:
                raise ProtocolError("shape", f"ATM of avatar {i!r} has {a.shape[1]} columns but the "
                                             f"frames carry {m} appearance parameters")
        hashes = {}
        for k, v in dict(self.model_hashes).items():
            if not (isinstance(k, str) and isinstance(v, str)) or len(k) > MAX_STR_LEN \
                    or len(v) > MAX_STR_LEN:
                raise ProtocolError("type", "model_hashes must map short strings to short strings")
            hashes[k] = v
        if isinstance(self.schema, bool) or not isinstance(self.schema, int) \
                or self.schema not in PROFILE_SCHEMAS:
            raise ProtocolError("version", f"profile schema {self.schema!r} is not one of {PROFILE_SCHEMAS}")
        if self.units is not None:
            if not isinstance(self.units, UnitMap):
                raise ProtocolError("type", "units must be a UnitMap or None")
            if self.schema < 2:
                raise ProtocolError("version", "an action-unit map needs profile schema 2")
            if self.units.n_appearance != m:
                raise ProtocolError("shape", f"the action-unit map takes {self.units.n_appearance} "
                                             f"appearance parameters but the frames carry {m}")
        if self.version != WIRE_VERSION:
            raise ProtocolError("version", f"this build speaks version {WIRE_VERSION}, not {self.version}")
        object.__setattr__(self, "avatar_ids", ids)
        object.__setattr__(self, "atms", atms)
        object.__setattr__(self, "model_hashes", types.MappingProxyType(hashes))

    def atm(self, avatar: str) -> np.ndarray:
        """A0 of one avatar: (n_avatar_params, m) float64. KeyError names the avatars it has."""
        try:
            return self.atms[self.avatar_ids.index(avatar)]
        except ValueError:
            raise KeyError(f"profile of {self.player!r} has no ATM for avatar {avatar!r}; "
                           f"it has {list(self.avatar_ids)}") from None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Profile):
            return NotImplemented
        return (self.player == other.player and self.avatar_ids == other.avatar_ids
                and all(np.array_equal(a, b) for a, b in zip(self.atms, other.atms, strict=True))
                and self.ranges == other.ranges and dict(self.model_hashes) == dict(other.model_hashes)
                and self.schema == other.schema and self.version == other.version
                and self.units == other.units)

    __hash__ = None  # type: ignore[assignment]
