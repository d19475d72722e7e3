"""Per-parameter linear quantisation of pose and appearance vectors to 8 or 16 bits.

A value v in [lo, hi] becomes the code round((v - lo) / (hi - lo) * (2**bits - 1)); values outside
the range saturate. Inside the range the error is at most half a step, ``worst_case_error``.
The ranges travel in the player's Profile; a Frame carries only the codes.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .limits import MAX_APPEARANCE, N_POSE, ProtocolError

ALLOWED_BITS = (8, 16)


def worst_case_error(lo, hi, bits) -> np.ndarray:
    """Largest |dequantize(quantize(v)) - v| for v inside [lo, hi]: half a quantisation step.

    lo, hi: (k,) float; bits: int or (k,) int in {8, 16}. Returns (k,) float64.
    """
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    levels = np.left_shift(1, np.asarray(bits, np.int64)) - 1
    return (hi - lo) / levels / 2.0


def choose_bits(lo, hi, noise, ratio: float = 0.1) -> np.ndarray:
    """Fewest bits (8, else 16) per parameter keeping the worst-case error <= ratio * noise.

    noise: (k,) or scalar, the fitting noise (standard deviation) of each parameter, in the same
    units as lo and hi. Returns (k,) int64. Where even 16 bits miss the bound, 16 is returned;
    compare ``worst_case_error`` with the noise to see by how much.
    """
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    bound = ratio * np.broadcast_to(np.asarray(noise, np.float64), lo.shape)
    fits8 = worst_case_error(lo, hi, 8) <= bound
    return np.where(fits8, 8, 16).astype(np.int64)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class QuantRange:
    """Quantisation of one k-vector. lo, hi: (k,) float64 with lo < hi; bits: (k,) int64 in {8, 16}.

    On the wire the 16-bit codes come first (little-endian uint16, in parameter order), then the
    8-bit codes, so ``n_bytes`` = 2 * (#16-bit) + (#8-bit).
    """

    lo: np.ndarray
    hi: np.ndarray
    bits: np.ndarray

    def __post_init__(self) -> None:
        lo = np.asarray(self.lo, np.float64)
        hi = np.asarray(self.hi, np.float64)
        bits = np.asarray(self.bits, np.int64)
        if lo.ndim != 1 or lo.shape != hi.shape or bits.shape != lo.shape:
            raise ProtocolError("range", f"lo, hi and bits must be (k,) of one length, got "
                                         f"{lo.shape}, {hi.shape}, {bits.shape}")
        if lo.size > max(MAX_APPEARANCE, N_POSE):
            raise ProtocolError("range", f"at most {MAX_APPEARANCE} parameters, got {lo.size}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ProtocolError("nonfinite", "quantisation ranges must be finite")
        if not np.all(hi > lo):
            raise ProtocolError("range", "every range needs lo < hi")
        if not np.all(np.isin(bits, ALLOWED_BITS)):
            raise ProtocolError("range", f"bits must each be one of {ALLOWED_BITS}")
        object.__setattr__(self, "lo", _frozen(lo))
        object.__setattr__(self, "hi", _frozen(hi))
        object.__setattr__(self, "bits", _frozen(bits))

    @classmethod
    def build(cls, lo, hi, bits=8) -> QuantRange:
        """lo, hi: (k,) float; bits: int or (k,) int in {8, 16}."""
        lo = np.asarray(lo, np.float64)
        return cls(lo, np.asarray(hi, np.float64), np.broadcast_to(np.asarray(bits, np.int64), lo.shape))

    @classmethod
    def from_samples(cls, samples, margin: float = 0.25, bits=8) -> QuantRange:
        """Ranges covering observed values: samples (n_samples, k) float, widened by margin * span
        on each side (a constant parameter gets a span of 1)."""
        samples = np.asarray(samples, np.float64)
        if samples.ndim != 2 or samples.shape[0] == 0:
            raise ProtocolError("range", f"samples must be (n_samples, k) with n_samples >= 1, "
                                         f"got {samples.shape}")
        lo, hi = samples.min(axis=0), samples.max(axis=0)
        span = np.where(hi > lo, hi - lo, 1.0)
        return cls.build(lo - margin * span, hi + margin * span, bits)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, QuantRange):
            return NotImplemented
        return (np.array_equal(self.lo, other.lo) and np.array_equal(self.hi, other.hi)
                and np.array_equal(self.bits, other.bits))

    __hash__ = None  # type: ignore[assignment]

    @property
    def size(self) -> int:
        return int(self.lo.size)

    @cached_property
    def n_bytes(self) -> int:
        return int(np.sum(self.bits // 8))

    @cached_property
    def _levels(self) -> np.ndarray:
        return (np.left_shift(1, self.bits) - 1).astype(np.float64)

    @cached_property
    def _wide(self) -> np.ndarray:
        return self.bits == 16

    @cached_property
    def _n_wide(self) -> int:
        return int(np.count_nonzero(self._wide))

    def worst_case_error(self) -> np.ndarray:
        """(k,) float64, see the module function."""
        return worst_case_error(self.lo, self.hi, self.bits)

    def quantize(self, values) -> np.ndarray:
        """values: (k,) float, finite -> (k,) int64 codes (out-of-range values saturate)."""
        v = np.asarray(values, np.float64)
        if v.shape != self.lo.shape:
            raise ProtocolError("shape", f"expected {self.lo.shape} values, got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ProtocolError("nonfinite", "cannot quantise NaN or infinite values")
        unit = (np.clip(v, self.lo, self.hi) - self.lo) / (self.hi - self.lo)
        return np.rint(unit * self._levels).astype(np.int64)

    def dequantize(self, codes) -> np.ndarray:
        """codes: (k,) int -> (k,) float64."""
        return self.lo + np.asarray(codes, np.float64) / self._levels * (self.hi - self.lo)

    def pack(self, values) -> bytes:
        codes = self.quantize(values)
        wide = self._wide
        return codes[wide].astype("<u2").tobytes() + codes[~wide].astype("u1").tobytes()

    def unpack(self, data: bytes) -> np.ndarray:
        """data: exactly ``n_bytes`` bytes -> (k,) float64."""
        if len(data) != self.n_bytes:
            raise ProtocolError("length", f"expected {self.n_bytes} bytes of codes, got {len(data)}")
        wide, n_wide = self._wide, self._n_wide
        codes = np.empty(self.size, np.int64)
        codes[wide] = np.frombuffer(data, "<u2", count=n_wide)
        codes[~wide] = np.frombuffer(data, "u1", offset=2 * n_wide)
        return self.dequantize(codes)

    def canonical_bytes(self) -> bytes:
        return (self.lo.astype("<f8").tobytes() + self.hi.astype("<f8").tobytes()
                + self.bits.astype("u1").tobytes())


@dataclass(frozen=True, eq=False)
class Ranges:
    """The quantisation of a Frame: pose (6 parameters) and appearance C_G (m parameters)."""

    pose: QuantRange
    appearance: QuantRange

    def __post_init__(self) -> None:
        if self.pose.size != N_POSE:
            raise ProtocolError("range", f"pose ranges need {N_POSE} parameters, got {self.pose.size}")
        if self.appearance.size > MAX_APPEARANCE:
            raise ProtocolError("range", f"at most {MAX_APPEARANCE} appearance parameters")

    @classmethod
    def build(cls, pose_lo, pose_hi, app_lo, app_hi, pose_bits=16, app_bits=8) -> Ranges:
        """pose_lo, pose_hi: (6,) float; app_lo, app_hi: (m,) float; bits: int or per parameter."""
        return cls(QuantRange.build(pose_lo, pose_hi, pose_bits),
                   QuantRange.build(app_lo, app_hi, app_bits))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Ranges):
            return NotImplemented
        return self.pose == other.pose and self.appearance == other.appearance

    __hash__ = None  # type: ignore[assignment]

    @property
    def n_appearance(self) -> int:
        return self.appearance.size

    @cached_property
    def n_bytes(self) -> int:
        """Bytes of quantised codes in one Frame."""
        return self.pose.n_bytes + self.appearance.n_bytes

    @cached_property
    def tag(self) -> int:
        """16-bit fingerprint carried in every Frame, so a Frame decoded with another player's or
        an outdated profile's ranges is rejected instead of silently misread."""
        blob = self.pose.canonical_bytes() + b"|" + self.appearance.canonical_bytes()
        return zlib.crc32(blob) & 0xFFFF

    def pack(self, pose, appearance) -> bytes:
        return self.pose.pack(pose) + self.appearance.pack(appearance)

    def unpack(self, data: bytes) -> tuple[np.ndarray, np.ndarray]:
        """-> (pose (6,) float64, appearance (m,) float64)."""
        if len(data) != self.n_bytes:
            raise ProtocolError("length", f"expected {self.n_bytes} bytes of codes, got {len(data)}")
        k = self.pose.n_bytes
        return self.pose.unpack(data[:k]), self.appearance.unpack(data[k:])
