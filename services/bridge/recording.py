"""Recordings of a session: every Frame, profile and join/leave with its arrival time, in one append-only
file; reading one back (a torn last record is detected and ignored); what a recording holds.

File layout: the magic bytes ``FCREC\\n``, then records, each ``length (uint32 LE) | crc32 (uint32 LE) |
msgpack body``. The first record is the header, a map ``{"format": "facecast-recording", "version": 1,
"session": ..., "started": time.time()}``; every later one an array ``[kind, received, player, payload]``
with kind "join", "leave", "profile" or "frame", received the arrival time (seconds, time.time() of the
recording machine) and payload the message's bytes as they came off the wire (None for join/leave).

Each record is flushed as it is written, so a crash loses at most the record being written; on reading,
a record whose length runs past the end of the file or whose checksum fails ends the recording there
(``Recording.torn``), and everything before it is kept.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack

from facecast.errors import DataError, UsageError
from protocol.keys import validate_id
from protocol.limits import FRAME_MAX_BYTES, PROFILE_MAX_BYTES, ProtocolError

MAGIC = b"FCREC\n"
FORMAT = "facecast-recording"
FORMAT_VERSION = 1
KINDS = ("join", "leave", "profile", "frame")
_HEAD = struct.Struct("<II")
MAX_RECORD = PROFILE_MAX_BYTES + 1024


@dataclass(frozen=True, eq=False)
class Record:
    """One recorded event. payload: the bytes as received (None for join and leave)."""

    kind: str
    received: float
    player: str
    payload: bytes | None = None


@dataclass(frozen=True, eq=False)
class Recording:
    """A recording read back. records: in file order; torn: the file ended inside a record (its bytes,
    ``torn_bytes``, were ignored)."""

    path: Path
    session: str
    started: float
    version: int
    records: tuple[Record, ...]
    torn: bool
    torn_bytes: int
    size: int


def _pack(obj: object) -> bytes:
    body = msgpack.packb(obj, use_bin_type=True)
    return _HEAD.pack(len(body), zlib.crc32(body)) + body


class RecordingWriter:
    """Appends records to a new recording file (an existing file is refused: recordings are never
    overwritten). Each record is written and flushed at once; a context manager."""

    def __init__(self, path: str | os.PathLike, session: str, started: float) -> None:
        self.path = Path(path)
        try:
            validate_id(session, "session")
        except ProtocolError as exc:
            raise UsageError(exc.detail) from None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "xb")  # noqa: SIM115 - closed by close()
        except FileExistsError:
            raise UsageError(f"{self.path} exists; recordings are never overwritten, choose another "
                             "--out") from None
        except OSError as exc:
            raise UsageError(f"cannot write the recording {self.path}: {exc.strerror}") from None
        self.records = 0
        self.bytes = 0
        self._write(MAGIC + _pack({"format": FORMAT, "version": FORMAT_VERSION, "session": session,
                                   "started": float(started)}))

    def _write(self, data: bytes) -> None:
        self._f.write(data)
        self._f.flush()
        self.bytes += len(data)

    def write(self, record: Record) -> None:
        if record.kind not in KINDS:
            raise UsageError(f"record kind must be one of {KINDS}, got {record.kind!r}")
        self._write(_pack([record.kind, float(record.received), record.player, record.payload]))
        self.records += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _bodies(data: bytes, start: int) -> Iterator[tuple[bytes | None, int]]:
    """(body, offset after it) per record from ``start``; a final (None, offset) where a record is torn."""
    pos = start
    while pos < len(data):
        if len(data) - pos < _HEAD.size:
            yield None, pos
            return
        length, crc = _HEAD.unpack_from(data, pos)
        end = pos + _HEAD.size + length
        if length > MAX_RECORD or end > len(data):
            yield None, pos
            return
        body = data[pos + _HEAD.size:end]
        if zlib.crc32(body) != crc:
            yield None, pos
            return
        yield body, end
        pos = end


def _unpack(body: bytes, path: Path) -> object:
    try:
        return msgpack.unpackb(body, raw=False, max_bin_len=MAX_RECORD, max_str_len=1024,
                               max_array_len=8, max_map_len=16, strict_map_key=True)
    except Exception as exc:  # a checksummed record that does not unpack was written by something else
        raise DataError(f"{path} holds a record that is not msgpack ({type(exc).__name__}); it is not a "
                        "facecast recording") from None


def _record(obj: object, path: Path) -> Record:
    bad = DataError(f"{path} holds a malformed record; it is not a facecast recording of this version")
    if not isinstance(obj, list) or len(obj) < 4 or obj[0] not in KINDS:
        raise bad
    kind, received, player, payload = obj[:4]
    if isinstance(received, bool) or not isinstance(received, int | float) or not isinstance(player, str):
        raise bad
    limit = FRAME_MAX_BYTES if kind == "frame" else PROFILE_MAX_BYTES
    if kind in ("frame", "profile") and (not isinstance(payload, bytes) or len(payload) > limit):
        raise bad
    try:
        validate_id(player, "player")
    except ProtocolError:
        raise bad from None
    return Record(kind, float(received), player, payload if kind in ("frame", "profile") else None)


def read_recording(path: str | os.PathLike) -> Recording:
    """Read and check a recording; DataError saying what is wrong when it is not one."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise UsageError(f"no recording at {path}") from None
    except OSError as exc:
        raise UsageError(f"cannot read {path}: {exc.strerror}") from None
    if not data.startswith(MAGIC):
        raise DataError(f"{path} is not a facecast recording (no {MAGIC!r} at its start)")
    bodies = _bodies(data, len(MAGIC))
    first = next(bodies, (None, len(MAGIC)))[0]
    if first is None:
        raise DataError(f"{path} ends inside its header: the recording is empty")
    header = _unpack(first, path)
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise DataError(f"{path} has no recording header")
    if header.get("version") != FORMAT_VERSION:
        raise DataError(f"{path} is recording format version {header.get('version')!r}; this build reads "
                        f"version {FORMAT_VERSION}")
    session, started = header.get("session"), header.get("started")
    if not isinstance(session, str) or isinstance(started, bool) or not isinstance(started, int | float):
        raise DataError(f"{path} has a malformed recording header")
    records, torn_at = [], None
    for body, end in bodies:
        if body is None:
            torn_at = end
            break
        records.append(_record(_unpack(body, path), path))
    torn_bytes = 0 if torn_at is None else len(data) - torn_at
    return Recording(path=path, session=session, started=float(started), version=FORMAT_VERSION,
                     records=tuple(records), torn=torn_at is not None, torn_bytes=torn_bytes, size=len(data))


def describe(rec: Recording) -> dict:
    """What a recording holds: session, duration, and per player frames, joins/leaves and bytes per
    minute over the player's time in the recording: ``payload_bytes_per_minute`` the Frames as on the wire,
    ``recording_bytes_per_minute`` their records in the file; ``other_bytes``: the player's profile and
    join/leave records (a one-time cost, left out of the rates)."""
    times = [r.received for r in rec.records]
    players: dict[str, dict] = {}
    for r in rec.records:
        p = players.setdefault(r.player, {"frames": 0, "profiles": 0, "joins": 0, "leaves": 0,
                                          "payload_bytes": 0, "record_bytes": 0, "other_bytes": 0,
                                          "first": r.received, "last": r.received})
        p["first"], p["last"] = min(p["first"], r.received), max(p["last"], r.received)
        size = len(_pack([r.kind, r.received, r.player, r.payload]))
        if r.kind == "frame":
            p["frames"] += 1
            p["payload_bytes"] += len(r.payload)
            p["record_bytes"] += size
        else:
            p["other_bytes"] += size
            p[{"profile": "profiles", "join": "joins", "leave": "leaves"}[r.kind]] += 1
    out_players = {}
    for name, p in sorted(players.items()):
        minutes = (p["last"] - p["first"]) / 60.0
        rate = p["frames"] / (minutes * 60.0) if minutes > 0 else None
        out_players[name] = {
            "frames": p["frames"], "profiles": p["profiles"], "joins": p["joins"], "leaves": p["leaves"],
            "seconds": round(minutes * 60.0, 3), "frame_rate": None if rate is None else round(rate, 2),
            "bytes_per_frame": round(p["payload_bytes"] / p["frames"], 2) if p["frames"] else None,
            "payload_bytes_per_minute": round(p["payload_bytes"] / minutes) if minutes > 0 else None,
            "recording_bytes_per_minute": round(p["record_bytes"] / minutes) if minutes > 0 else None,
            "other_bytes": p["other_bytes"]}
    return {"path": str(rec.path), "session": rec.session, "format_version": rec.version,
            "bytes": rec.size, "records": len(rec.records), "torn": rec.torn, "torn_bytes": rec.torn_bytes,
            "duration_s": round(max(times) - min(times), 3) if times else 0.0,
            "players": out_players}
