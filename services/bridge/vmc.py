"""Driving a VMC app (VSeeFace, VNyan, Warudo, ...) from a session: each new Frame of one player becomes
ARKit-named blendshape values and the head bone's pose, sent as one OSC bundle over UDP.

One bundle per frame, in the VMC protocol's order::

    /VMC/Ext/OK 1                                    the avatar is loaded
    /VMC/Ext/T <seconds>                             capture time since the bridge's first frame
    /VMC/Ext/Bone/Pos "Head" px py pz qx qy qz qw    Unity axes (below)
    /VMC/Ext/Blend/Val <ARKit name> <weight>         one per driven ARKit blendshape (enroll.arkit.DRIVEN)
    /VMC/Ext/Blend/Apply

Axes: facecast's rig frame is right-handed (x the player's left, y up, z out of the face towards the
camera); Unity's is left-handed (x the avatar's right, y up, z its forward, which faces the viewer). The
change is the mirror x -> -x, so a point (x, y, z) goes to (-x, y, z) and a rotation quaternion
(qx, qy, qz, qw) to (qx, -qy, -qz, qw): the avatar turns its head to its own left when the player does.
The head position is the head's offset from the rig centre (tx, ty of the pose) in metres.

Sending never blocks: the socket is non-blocking UDP, a datagram that cannot go out now is dropped and
counted, and nobody listening costs one ``sendto``.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import struct
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np
from pythonosc.parsing import osc_types

from enroll.arkit import DRIVEN, arkit_weights
from facecast.errors import UsageError
from facecast.geometry import euler_to_matrix
from protocol.messages import Frame, Profile

from .tap import FrameArrived, Left, SessionTap

log = logging.getLogger("facecast.bridge")

HEAD_BONE = "Head"


def quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (qx, qy, qz, qw), qw >= 0, of a rotation matrix R (3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0
    y = math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0
    z = math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0
    x = math.copysign(x, R[2, 1] - R[1, 2])
    y = math.copysign(y, R[0, 2] - R[2, 0])
    z = math.copysign(z, R[1, 0] - R[0, 1])
    q = np.array([x, y, z, w])
    return q / np.linalg.norm(q)


def head_pose_unity(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A Frame's pose P (6,) -> (position (3,), quaternion (qx, qy, qz, qw)) of the head in Unity's axes."""
    pose = np.asarray(pose, dtype=np.float64)
    qx, qy, qz, qw = quaternion(euler_to_matrix(pose[0], pose[1], pose[2]))
    return np.array([-pose[3], pose[4], 0.0]), np.array([qx, -qy, -qz, qw])


@dataclass(frozen=True, eq=False)
class VmcFrame:
    """What one Frame sends. weights: ARKit name -> value in [0, 1]; position (3,), rotation (4,) the head
    bone in Unity's axes; seq and capture_time of the Frame; t: the time VMC gets (a float32 on the
    wire, so seconds since some recent origin rather than since 1970)."""

    player: str
    seq: int
    capture_time: float
    weights: Mapping[str, float]
    position: np.ndarray
    rotation: np.ndarray
    t: float = 0.0

    def to_json(self) -> str:
        return json.dumps({"player": self.player, "seq": self.seq, "capture_time": self.capture_time,
                           "t": self.t,
                           "weights": {k: round(v, 5) for k, v in self.weights.items()},
                           "head": {"position": [round(float(v), 5) for v in self.position],
                                    "rotation": [round(float(v), 6) for v in self.rotation]}})


def vmc_frame(player: str, frame: Frame, profile: Profile, names: Sequence[str] = DRIVEN,
              origin: float = 0.0) -> VmcFrame:
    """ARKit weights and head pose of one Frame through the profile's action-unit map (UsageError when the
    profile has none: the player enrolled before the map existed); t = capture time - ``origin``."""
    if profile.units is None:
        raise UsageError(f"the profile of {player!r} has no action-unit map; re-run "
                         f"'facecast enroll gamer --player {player}' to drive ARKit blendshapes")
    values = arkit_weights(profile.units.apply(frame.appearance), profile.units.units, names)
    position, rotation = head_pose_unity(frame.pose)
    return VmcFrame(player=player, seq=frame.seq, capture_time=frame.capture_time,
                    weights={n: float(v) for n, v in zip(names, values, strict=True)},
                    position=position, rotation=rotation, t=frame.capture_time - origin)


# OSC encoding with python-osc's type writers. Its message and bundle builders parse every datagram they
# build again, which made one bundle cost 3.5 ms; the constant head of each message (its size in the
# bundle, address, type tags, the blendshape's name) is encoded once here and only the numbers per frame,
# as OSC's big-endian float32.
_BUNDLE_HEAD = b"#bundle\x00" + osc_types.write_date(osc_types.IMMEDIATELY)


def _head(address: str, tags: str, *strings: str) -> bytes:
    return (osc_types.write_string(address) + osc_types.write_string("," + tags)
            + b"".join(osc_types.write_string(s) for s in strings))


_OK = _head("/VMC/Ext/OK", "i") + osc_types.write_int(1)
_T = _head("/VMC/Ext/T", "f")
_BONE = _head("/VMC/Ext/Bone/Pos", "sfffffff", HEAD_BONE)
_APPLY = _head("/VMC/Ext/Blend/Apply", "")
_BLEND: dict[str, bytes] = {}
_F32 = struct.Struct(">f")
_BONE_VALUES = struct.Struct(">7f")


def _element(message: bytes) -> bytes:
    return osc_types.write_int(len(message)) + message


def _blend_prefix(name: str) -> bytes:
    prefix = _BLEND.get(name)
    if prefix is None:
        head = _head("/VMC/Ext/Blend/Val", "sf", name)
        prefix = _BLEND[name] = osc_types.write_int(len(head) + 4) + head
    return prefix


_OK_ELEMENT = _element(_OK)
_APPLY_ELEMENT = _element(_APPLY)
_T_PREFIX = osc_types.write_int(len(_T) + 4) + _T
_BONE_PREFIX = osc_types.write_int(len(_BONE) + _BONE_VALUES.size) + _BONE


def vmc_bundle(v: VmcFrame) -> bytes:
    """The OSC bundle (bytes) of one VmcFrame, in the order the module docstring lists."""
    parts = [_BUNDLE_HEAD, _OK_ELEMENT, _T_PREFIX + _F32.pack(float(v.t)),
             _BONE_PREFIX + _BONE_VALUES.pack(*(float(x) for x in (*v.position, *v.rotation)))]
    parts += [_blend_prefix(name) + _F32.pack(float(value)) for name, value in v.weights.items()]
    parts.append(_APPLY_ELEMENT)
    return b"".join(parts)


class UdpSender:
    """Datagrams to one HOST:PORT from a non-blocking socket; what cannot go out now is counted in
    ``dropped`` (nobody listening, a full buffer), never raised."""

    def __init__(self, host: str, port: int) -> None:
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise UsageError(f"cannot resolve the VMC receiver {host!r}: {exc.strerror}") from None
        family, _, _, _, self.address = infos[0]
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self.sent = 0
        self.dropped = 0
        self.bytes = 0

    def send(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self.address)
        except OSError:  # would block, refused (ICMP from an earlier datagram), unreachable
            self.dropped += 1
            return
        self.sent += 1
        self.bytes += len(data)

    def close(self) -> None:
        self._sock.close()


@dataclass(frozen=True)
class VmcConfig:
    """session, player (None: the first player with a usable profile, kept until it leaves); max_rate:
    most bundles a second (a bundle goes only for a Frame newer than the last one sent)."""

    session: str
    player: str | None = None
    max_rate: float = 60.0
    names: tuple[str, ...] = field(default=DRIVEN)


class VmcBridge:
    """Session -> VMC. ``step`` takes what the tap got and sends the newest new Frame of the chosen
    player (at most ``max_rate`` a second); ``send`` takes the bundle bytes, ``sinks`` each VmcFrame."""

    def __init__(self, bus, config: VmcConfig, send: Callable[[bytes], None],
                 sinks: Sequence[Callable[[VmcFrame], None]] = (),
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not config.max_rate > 0:
            raise UsageError("the VMC rate must be positive")
        self.config = config
        self.tap = SessionTap(bus, config.session, config.player)
        self.send = send
        self.sinks = tuple(sinks)
        self.clock = clock
        self.player: str | None = config.player
        self.last_seq: int | None = None
        self.pending: tuple[str, Frame] | None = None
        self.next_send = 0.0
        self.origin: float | None = None
        self.counts = {"frames": 0, "sent": 0, "skipped": 0, "no_map": 0, "bytes": 0}
        self._warned: set[str] = set()

    def _usable(self, name: str) -> bool:
        profile = self.tap.profile(name)
        if profile is None:
            return False
        if profile.units is None:
            if name not in self._warned:
                self._warned.add(name)
                log.warning("player %s has no action-unit map in its profile; re-run its enrolment", name)
            return False
        return True

    def step(self) -> VmcFrame | None:
        for event in self.tap.poll():
            if isinstance(event, Left) and event.player == self.player:
                if self.config.player is None:
                    self.player = None
                self.last_seq, self.pending = None, None
            if not isinstance(event, FrameArrived) or event.frame is None:
                continue
            self.counts["frames"] += 1
            if self.player is None and self._usable(event.player):
                self.player = event.player
                log.info("bridging player %s", self.player)
            if event.player != self.player or not self._usable(event.player):
                if event.player == self.player:
                    self.counts["no_map"] += 1
                continue
            newest = self.pending[1].seq if self.pending else self.last_seq
            if newest is not None and event.frame.seq <= newest:
                continue  # late or repeated
            if self.pending is not None:
                self.counts["skipped"] += 1
            self.pending = (event.player, event.frame)
        now = self.clock()
        if self.pending is None or now < self.next_send:
            return None
        name, frame = self.pending
        self.pending = None
        self.next_send = max(now, self.next_send) + 1.0 / self.config.max_rate
        if self.origin is None:
            self.origin = frame.capture_time
        v = vmc_frame(name, frame, self.tap.profile(name), self.config.names, self.origin)
        data = vmc_bundle(v)
        self.send(data)
        self.last_seq = frame.seq
        self.counts["sent"] += 1
        self.counts["bytes"] += len(data)
        for sink in self.sinks:
            sink(v)
        return v

    def close(self) -> None:
        self.tap.close()


def json_lines(stream: TextIO = sys.stdout) -> Callable[[VmcFrame], None]:
    """A sink printing each VmcFrame as one JSON line."""
    def write(v: VmcFrame) -> None:
        stream.write(v.to_json() + "\n")
        stream.flush()
    return write


def run_bridge(bridge: VmcBridge, stop, duration: float | None = None,
               idle_exit: float | None = None) -> dict:
    """Step until ``stop`` (a threading.Event) is set, ``duration`` passed or nothing was sent for
    ``idle_exit`` seconds (once something was); returns the counts."""
    start = time.monotonic()
    last = None
    while not stop.is_set():
        now = time.monotonic()
        if duration is not None and now - start >= duration:
            break
        if bridge.step() is not None:
            last = now
        elif idle_exit is not None and last is not None and now - last > idle_exit:
            break
        wait = max(0.0, bridge.next_send - bridge.clock()) if bridge.pending else 0.05
        if bridge.pending is None:
            bridge.tap.wait(wait)
        else:
            stop.wait(wait)
    return dict(bridge.counts)
