"""msgpack encoding of Frames and Profiles, and a decoder that trusts nothing it receives.

Every decode checks the payload size before unpacking, unpacks with msgpack's length limits set,
walks the result against the expected schema (types, nesting, finite values, version) and raises
``ProtocolError(reason)`` on the first problem. Fields it does not know are ignored, so a newer
sender can add some. ``RejectCounter`` is what a subscriber wraps decodes in: it counts and logs
each rejection by reason and never lets one escape into the receiving thread.

Frame layout (a msgpack array; header ints are packed in their smallest form)::

    [version, seq, capture_time (float64), mode index, fit_error (float32, saturating), ranges tag (uint16),
     codes (bin: quantised pose then C_G, see quantize.py), ...ignored extra fields]

Profile layout (a msgpack map)::

    {"v": version, "schema": 1 or 2, "avatars": [ids], "atms": [[rows, cols, float64 LE bytes], ...],
     "ranges": {"pose": [lo, hi, bits], "appearance": [lo, hi, bits]}, "hashes": {name: hash},
     "au": {"units": [names], "map": [rows, cols, float64 LE bytes], "offset": float64 LE bytes}}

``au`` (the action-unit map, messages.UnitMap) is optional and read from schema-2 profiles only.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import msgpack
import numpy as np

from .keys import validate_id
from .limits import (
    FRAME_MAX_BYTES,
    MAX_APPEARANCE,
    MAX_ATM_DIM,
    MAX_AVATARS,
    MAX_DEPTH,
    MAX_FRAME_FIELDS,
    MAX_MAP_LEN,
    MAX_STR_LEN,
    MAX_UNITS,
    N_POSE,
    PROFILE_MAX_BYTES,
    PROFILE_SCHEMAS,
    SEQ_LIMIT,
    WIRE_VERSION,
    ProtocolError,
)
from .messages import WIRE_MODES, Frame, Profile, UnitMap
from .quantize import QuantRange, Ranges

T = TypeVar("T")

_N_FRAME_FIELDS = 7
_packer = msgpack.Packer(use_bin_type=True)
_single = msgpack.Packer(use_single_float=True)
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _as_bytes(payload: object, limit: int) -> bytes:
    if isinstance(payload, memoryview | bytearray):
        payload = bytes(payload)
    if not isinstance(payload, bytes):
        raise ProtocolError("type", f"payload must be bytes, got {type(payload).__name__}")
    if len(payload) > limit:
        raise ProtocolError("oversize", f"{len(payload)} bytes, the limit is {limit}")
    if not payload:
        raise ProtocolError("truncated", "empty payload")
    return payload


def _unpack(data: bytes, *, max_bin: int, max_array: int, max_map: int, max_str: int) -> Any:
    unpacker = msgpack.Unpacker(max_buffer_size=max(len(data), 1), max_bin_len=max_bin,
                                max_str_len=max_str, max_array_len=max_array, max_map_len=max_map,
                                max_ext_len=0, raw=False, strict_map_key=True, use_list=True)
    try:
        unpacker.feed(data)
        obj = unpacker.unpack()
    except msgpack.OutOfData:
        raise ProtocolError("truncated", "payload ends inside a message") from None
    except msgpack.StackError:
        raise ProtocolError("nesting", "containers nested too deeply") from None
    except msgpack.FormatError:
        raise ProtocolError("malformed", "not msgpack") from None
    except ValueError as exc:
        reason = "limits" if "exceeds max" in str(exc) else "malformed"
        raise ProtocolError(reason, str(exc)[:200]) from None
    except Exception as exc:  # hostile bytes may trip anything inside msgpack
        raise ProtocolError("malformed", f"{type(exc).__name__}: {str(exc)[:200]}") from None
    if unpacker.tell() != len(data):
        raise ProtocolError("trailing", f"{len(data) - unpacker.tell()} bytes after the message")
    return obj


def _depth(obj: Any, limit: int) -> None:
    """Raise ProtocolError("nesting") if containers nest deeper than ``limit`` (iterative walk)."""
    stack = [(obj, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, list | dict):
            if depth > limit:
                raise ProtocolError("nesting", f"containers nested deeper than {limit}")
            children = item.values() if isinstance(item, dict) else item
            stack.extend((c, depth + 1) for c in children)


def _int(value: Any, what: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError("type", f"{what} must be an integer, got {type(value).__name__}")
    if not lo <= value < hi:
        raise ProtocolError("value", f"{what} = {value} is outside [{lo}, {hi})")
    return value


def _float(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProtocolError("type", f"{what} must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise ProtocolError("nonfinite", f"{what} is {value}")
    return value


def _version(value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value != WIRE_VERSION:
        raise ProtocolError("version", f"message version {value!r}, this build speaks {WIRE_VERSION}")


# --- Frame -------------------------------------------------------------------------------------

def frame_size_bound(ranges: Ranges) -> int:
    """Largest encoded Frame for these ranges, in bytes (seq and times at their widest)."""
    n = ranges.n_bytes
    bin_header = 2 if n < 256 else 3
    # array header, version, seq (uint32), time (float64), mode, fit_error (float32), tag (uint16)
    return 1 + 1 + 5 + 9 + 1 + 5 + 3 + bin_header + n


def encode_frame(frame: Frame, ranges: Ranges) -> bytes:
    """Frame -> msgpack bytes, the pose and C_G quantised with ``ranges`` (values saturate at the
    range ends). Raises ProtocolError if C_G does not have ranges.n_appearance parameters."""
    if frame.appearance.size != ranges.n_appearance:
        raise ProtocolError("shape", f"frame has {frame.appearance.size} appearance parameters, the "
                                     f"ranges {ranges.n_appearance}")
    codes = ranges.pack(frame.pose, frame.appearance)
    return b"".join((_packer.pack_array_header(_N_FRAME_FIELDS), _packer.pack(frame.version),
                     _packer.pack(frame.seq), _packer.pack(float(frame.capture_time)),
                     _packer.pack(WIRE_MODES.index(frame.mode)),
                     _single.pack(min(frame.fit_error, _FLOAT32_MAX)),
                     _packer.pack(ranges.tag), _packer.pack(codes)))


def decode_frame(payload: bytes, ranges: Ranges) -> Frame:
    """msgpack bytes -> Frame, its pose and C_G dequantised with ``ranges``.

    Raises ProtocolError(reason) with reason one of: type, oversize, truncated, malformed, limits,
    trailing, nesting, fields, version, value, nonfinite, ranges, length.
    """
    data = _as_bytes(payload, FRAME_MAX_BYTES)
    obj = _unpack(data, max_bin=2 * (N_POSE + MAX_APPEARANCE), max_array=MAX_FRAME_FIELDS,
                  max_map=0, max_str=MAX_STR_LEN)
    if not isinstance(obj, list):
        raise ProtocolError("type", f"a frame is an array, got {type(obj).__name__}")
    _depth(obj, 1)
    if obj:
        _version(obj[0])
    if len(obj) < _N_FRAME_FIELDS:
        raise ProtocolError("fields", f"a frame has {_N_FRAME_FIELDS} fields, got {len(obj)}")
    seq = _int(obj[1], "seq", 0, SEQ_LIMIT)
    capture_time = _float(obj[2], "capture_time")
    mode = WIRE_MODES[_int(obj[3], "mode", 0, len(WIRE_MODES))]
    fit_error = _float(obj[4], "fit_error")
    if fit_error < 0:
        raise ProtocolError("value", f"fit_error {fit_error} < 0")
    tag = _int(obj[5], "ranges tag", 0, 1 << 16)
    if tag != ranges.tag:
        raise ProtocolError("ranges", "frame was quantised with other ranges than this profile's; "
                                      "fetch the player's current profile")
    codes = obj[6]
    if not isinstance(codes, bytes):
        raise ProtocolError("type", f"codes must be bin, got {type(codes).__name__}")
    pose, appearance = ranges.unpack(codes)
    return Frame(seq=seq, capture_time=capture_time, pose=pose, appearance=appearance,
                 fit_error=fit_error, mode=mode)


# A frame laid out as encode_frame writes it: fixarray of 7, version as a fixint, seq as a fixint or
# uint8/16/32, capture time as float64, mode as a fixint, fit_error as float32, tag as a fixint or
# uint8/16, codes as bin8. Anything else (a newer sender's extra fields, other number widths) takes
# the general path, which also names what is wrong with a bad payload.
_F64 = struct.Struct(">d")
_F32 = struct.Struct(">f")
_U16 = struct.Struct(">H")
_U32 = struct.Struct(">I")
_N_MODES = len(WIRE_MODES)


def _uint(data: bytes, i: int) -> tuple[int, int]:
    """(value, next index) of the msgpack unsigned int at data[i] in fixint/uint8/16/32 form; (-1, i)
    for any other form."""
    b = data[i]
    if b < 0x80:
        return b, i + 1
    if b == 0xCC:
        return data[i + 1], i + 2
    if b == 0xCD:
        return _U16.unpack_from(data, i + 1)[0], i + 3
    if b == 0xCE:
        return _U32.unpack_from(data, i + 1)[0], i + 5
    return -1, i


def _canonical(data: bytes, ranges: Ranges) -> tuple[int, float, int, float] | None:
    """(seq, capture_time, mode index, fit_error) of a valid frame in encode_frame's layout whose
    codes (the last ranges.n_bytes bytes) fit ``ranges``; None for anything else."""
    try:
        if data[0] != 0x90 | _N_FRAME_FIELDS or data[1] != WIRE_VERSION:
            return None
        seq, i = _uint(data, 2)
        if seq < 0 or data[i] != 0xCB:
            return None
        capture_time = _F64.unpack_from(data, i + 1)[0]
        mode = data[i + 9]
        if mode >= _N_MODES or data[i + 10] != 0xCA:
            return None
        fit_error = _F32.unpack_from(data, i + 11)[0]
        tag, i = _uint(data, i + 15)
        if tag != ranges.tag or data[i] != 0xC4 or data[i + 1] != ranges.n_bytes:
            return None
        if i + 2 + ranges.n_bytes != len(data):
            return None
    except (IndexError, struct.error):
        return None
    if not (math.isfinite(capture_time) and math.isfinite(fit_error) and fit_error >= 0):
        return None
    return seq, capture_time, mode, fit_error


class _Dequant:
    """The dequantisation of one Ranges over its concatenated codes (pose, then C_G), as tables:
    parameter j is ``lo[j] + (b[first[j]] + 256 * b[second[j]]) / levels[j] * span[j]`` of the
    code bytes b, ``second`` pointing at a zero pad byte for 8-bit codes (``pad``: its index)."""

    def __init__(self, ranges: Ranges, pad: int) -> None:
        first, second, lo, levels, span = [], [], [], [], []
        offset = 0
        for q in (ranges.pose, ranges.appearance):
            wide = q.bits == 16
            n_wide = int(np.count_nonzero(wide))
            rank = np.cumsum(wide) - 1
            narrow_rank = np.cumsum(~wide) - 1
            f = np.where(wide, offset + 2 * rank, offset + 2 * n_wide + narrow_rank)
            first.append(f)
            second.append(np.where(wide, f + 1, pad))
            lo.append(q.lo)
            levels.append((np.left_shift(1, q.bits) - 1).astype(np.float64))
            span.append(q.hi - q.lo)
            offset += q.n_bytes
        self.ranges = ranges
        self.n_pose = ranges.pose.size
        self.size = self.n_pose + ranges.appearance.size
        # every table as long as the longest, so that a batch's tables stack without padding
        fill = N_POSE + MAX_APPEARANCE - self.size
        self.first = np.concatenate([*first, np.full(fill, pad)])
        self.second = np.concatenate([*second, np.full(fill, pad)])
        self.lo = np.concatenate([*lo, np.zeros(fill)])
        self.levels = np.concatenate([*levels, np.ones(fill)])
        self.span = np.concatenate([*span, np.zeros(fill)])


_PAD = 2 * (N_POSE + MAX_APPEARANCE)   # the zero byte after the longest codes
_dequants: OrderedDict[int, _Dequant] = OrderedDict()
_dequants_lock = threading.Lock()


def _dequant(ranges: Ranges) -> _Dequant:
    with _dequants_lock:
        hit = _dequants.get(id(ranges))
        if hit is not None and hit.ranges is ranges:
            _dequants.move_to_end(id(ranges))
            return hit
    made = _Dequant(ranges, _PAD)
    with _dequants_lock:
        _dequants[id(ranges)] = made
        while len(_dequants) > 4096:
            _dequants.popitem(last=False)
    return made


def _frame(seq: int, capture_time: float, pose: np.ndarray, appearance: np.ndarray,
           fit_error: float, mode: str) -> Frame:
    """A Frame from fields already checked as Frame.__post_init__ checks them (pose and C_G
    read-only float64 rows); building it directly spares a decode the checks' copies."""
    frame = object.__new__(Frame)
    for name, value in (("seq", seq), ("capture_time", capture_time), ("pose", pose),
                        ("appearance", appearance), ("fit_error", fit_error), ("mode", mode),
                        ("version", WIRE_VERSION)):
        object.__setattr__(frame, name, value)
    return frame


def _detached(exc: ProtocolError) -> ProtocolError:
    """``exc`` without its traceback and the exception it was raised from: a kept error would
    otherwise keep the decoder's frames alive (each with msgpack's ~20 KB read buffer), so that a
    step of a few thousand rejected frames held tens of megabytes until it ended."""
    exc.__traceback__ = None
    exc.__context__ = None
    exc.__cause__ = None
    return exc


def decode_frames(payloads: Sequence[object], ranges: Sequence[Ranges]
                  ) -> list[Frame | ProtocolError]:
    """Decode many frames at once, payload i with ranges[i]: for each, the Frame that
    ``decode_frame`` gives or the ProtocolError it raises. Frames in encode_frame's layout are
    read with one header parse each and dequantised together in a few array operations; any other
    payload goes through ``decode_frame``."""
    if len(payloads) != len(ranges):
        raise ValueError("decode_frames needs one Ranges per payload")
    out: list[Frame | ProtocolError | None] = [None] * len(payloads)
    fast: list[tuple[int, tuple, _Dequant, bytes]] = []
    for i, (payload, r) in enumerate(zip(payloads, ranges, strict=True)):
        data = bytes(payload) if isinstance(payload, memoryview | bytearray) else payload
        head = (_canonical(data, r) if isinstance(data, bytes) and len(data) <= FRAME_MAX_BYTES
                else None)
        if head is None:
            try:
                out[i] = decode_frame(payload, r)
            except ProtocolError as exc:
                out[i] = _detached(exc)
            continue
        fast.append((i, head, _dequant(r), data[len(data) - r.n_bytes:]))
    if fast:
        width = _PAD + 1
        b = np.frombuffer(b"".join(codes.ljust(width, b"\0") for *_, codes in fast),
                          np.uint8).reshape(len(fast), width)
        k = max(d.size for _, _, d, _ in fast)

        def table(name: str) -> np.ndarray:
            return np.stack([getattr(d, name) for _, _, d, _ in fast])[:, :k]

        rows = np.arange(len(fast))[:, None]
        codes = b[rows, table("first")] + 256.0 * b[rows, table("second")]
        values = table("lo") + codes / table("levels") * table("span")
        values.setflags(write=False)
        for row, (i, (seq, capture_time, mode, fit_error), d, _) in enumerate(fast):
            out[i] = _frame(seq, capture_time, values[row, :d.n_pose], values[row, d.n_pose:d.size],
                            fit_error, WIRE_MODES[mode])
    return out  # type: ignore[return-value]


# --- Profile -----------------------------------------------------------------------------------

def _range_fields(q: QuantRange) -> list[bytes]:
    return [q.lo.astype("<f8").tobytes(), q.hi.astype("<f8").tobytes(), q.bits.astype("u1").tobytes()]


def encode_profile(profile: Profile) -> bytes:
    """Profile -> msgpack bytes. The player id is not included: it travels in the key."""
    message = {
        "v": profile.version,
        "schema": profile.schema,
        "avatars": list(profile.avatar_ids),
        "atms": [[a.shape[0], a.shape[1], a.astype("<f8").tobytes()] for a in profile.atms],
        "ranges": {"pose": _range_fields(profile.ranges.pose),
                   "appearance": _range_fields(profile.ranges.appearance)},
        "hashes": dict(profile.model_hashes),
    }
    if profile.units is not None:
        u = profile.units
        message["au"] = {"units": list(u.units),
                         "map": [u.matrix.shape[0], u.matrix.shape[1], u.matrix.astype("<f8").tobytes()],
                         "offset": u.offset.astype("<f8").tobytes()}
    data = _packer.pack(message)
    if len(data) > PROFILE_MAX_BYTES:
        raise ProtocolError("oversize", f"profile is {len(data)} bytes, the limit is {PROFILE_MAX_BYTES}")
    return data


def _field(obj: dict, name: str, kind: type | tuple[type, ...]) -> Any:
    if name not in obj:
        raise ProtocolError("fields", f"profile lacks {name!r}")
    value = obj[name]
    if not isinstance(value, kind) or isinstance(value, bool):
        raise ProtocolError("type", f"profile field {name!r} has type {type(value).__name__}")
    return value


def _f8(blob: Any, n: int | None, what: str) -> np.ndarray:
    if not isinstance(blob, bytes) or len(blob) % 8 or (n is not None and len(blob) != 8 * n):
        raise ProtocolError("length", f"{what}: wrong number of bytes")
    a = np.frombuffer(blob, "<f8").astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ProtocolError("nonfinite", f"{what} holds NaN or infinity")
    return a


def _decode_range(value: Any, what: str, max_k: int) -> QuantRange:
    if not isinstance(value, list) or len(value) < 3:
        raise ProtocolError("type", f"{what} range must be [lo, hi, bits]")
    bits_blob = value[2]
    if not isinstance(bits_blob, bytes) or not 1 <= len(bits_blob) <= max_k:
        raise ProtocolError("length", f"{what} bits: wrong number of bytes")
    k = len(bits_blob)
    lo, hi = _f8(value[0], k, f"{what} lo"), _f8(value[1], k, f"{what} hi")
    with np.errstate(over="ignore", invalid="ignore"):
        span = hi - lo
    if not np.all(np.isfinite(span)):  # dequantising every frame would overflow to inf / NaN
        raise ProtocolError("range", f"{what} range is wider than a float64 can hold")
    bits = np.frombuffer(bits_blob, "u1").astype(np.int64)
    return QuantRange(lo, hi, bits)


def _decode_units(value: Any) -> UnitMap:
    if not isinstance(value, dict):
        raise ProtocolError("type", "the action-unit map must be a map")
    units = value.get("units")
    if not isinstance(units, list) or not all(isinstance(u, str) for u in units):
        raise ProtocolError("type", "action units must be a list of names")
    entry = value.get("map")
    if not isinstance(entry, list) or len(entry) < 3:
        raise ProtocolError("type", "the action-unit map must be [rows, cols, data]")
    rows = _int(entry[0], "action-unit map rows", 1, MAX_UNITS + 1)
    cols = _int(entry[1], "action-unit map cols", 1, MAX_ATM_DIM + 1)
    matrix = _f8(entry[2], rows * cols, "action-unit map").reshape(rows, cols)
    offset = _f8(value.get("offset"), rows, "action-unit offset")
    return UnitMap(units=tuple(units), matrix=matrix, offset=offset)


def decode_profile(payload: bytes, player: str) -> Profile:
    """msgpack bytes -> Profile of ``player`` (the id from the key the payload came on). Schema 1 and
    2 profiles are read; a schema-2 profile may carry the action-unit map.

    Raises ProtocolError(reason) like ``decode_frame``, plus "id" for a bad player or avatar id.
    """
    validate_id(player, "player")
    data = _as_bytes(payload, PROFILE_MAX_BYTES)
    obj = _unpack(data, max_bin=8 * MAX_ATM_DIM * MAX_ATM_DIM, max_array=max(MAX_AVATARS, MAX_UNITS),
                  max_map=MAX_MAP_LEN, max_str=MAX_STR_LEN)
    if not isinstance(obj, dict):
        raise ProtocolError("type", f"a profile is a map, got {type(obj).__name__}")
    _depth(obj, MAX_DEPTH)
    _version(obj.get("v"))
    schema = _field(obj, "schema", int)
    if schema not in PROFILE_SCHEMAS:
        raise ProtocolError("version", f"profile schema {schema}, this build reads {PROFILE_SCHEMAS}")
    avatars = _field(obj, "avatars", list)
    if not all(isinstance(a, str) for a in avatars):
        raise ProtocolError("type", "avatar ids must be strings")
    for a in avatars:
        validate_id(a, "avatar id")
    raw_ranges = _field(obj, "ranges", dict)
    ranges = Ranges(_decode_range(raw_ranges.get("pose"), "pose", N_POSE),
                    _decode_range(raw_ranges.get("appearance"), "appearance", MAX_APPEARANCE))
    atms = []
    for i, entry in enumerate(_field(obj, "atms", list)):
        if not isinstance(entry, list) or len(entry) < 3:
            raise ProtocolError("type", f"ATM {i} must be [rows, cols, data]")
        rows = _int(entry[0], f"ATM {i} rows", 1, MAX_ATM_DIM + 1)
        cols = _int(entry[1], f"ATM {i} cols", 1, MAX_ATM_DIM + 1)
        atms.append(_f8(entry[2], rows * cols, f"ATM {i}").reshape(rows, cols))
    hashes = obj.get("hashes", {})
    if not isinstance(hashes, dict) or not all(isinstance(v, str) for v in hashes.values()):
        raise ProtocolError("type", "hashes must map strings to strings")
    units = _decode_units(obj["au"]) if schema >= 2 and "au" in obj else None
    return Profile(player=player, avatar_ids=tuple(avatars), atms=tuple(atms), ranges=ranges,
                   model_hashes=hashes, schema=schema, units=units)


# --- rejections --------------------------------------------------------------------------------

class RejectCounter:
    """Counts rejected messages by reason and logs them without flooding the log.

    The first rejection of each reason, and then the 10th, 100th, 1000th, ..., are logged at
    WARNING; the rest at DEBUG. Thread-safe: a zenoh callback thread and a render loop may share one.
    """

    def __init__(self, logger: logging.Logger | None = None, what: str = "message") -> None:
        self._log = logger or logging.getLogger("protocol")
        self._what = what
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def reject(self, error: ProtocolError, key: str = "") -> None:
        with self._lock:
            n = self._counts.get(error.reason, 0) + 1
            self._counts[error.reason] = n
        level = logging.WARNING if n == 1 or math.log10(n).is_integer() else logging.DEBUG
        where = f" on {key}" if key else ""
        self._log.log(level, "rejected %s%s (%s, %d so far): %s", self._what, where, error.reason, n,
                      error)

    def guard(self, decode: Callable[..., T], *args: Any, key: str = "") -> T | None:
        """``decode(*args)``, or None after counting the ProtocolError it raised."""
        try:
            return decode(*args)
        except ProtocolError as exc:
            self.reject(exc, key)
            return None

    @property
    def counts(self) -> dict[str, int]:
        """reason -> number rejected (a copy)."""
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())
