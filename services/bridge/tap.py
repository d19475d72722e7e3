"""Listening to a session the way a renderer does, without drawing: each player's presence, profile and
frames as a stream of events, for the bridges and the recorder.

``SessionTap.poll`` drains the bus's inboxes (nothing runs inside a zenoh callback), fetches a player's
profile when it first shows up (by a frame or its liveliness token) and returns what happened, in arrival
order: ``Joined``, ``ProfileFetched``, ``FrameArrived`` (the raw payload and, once the profile is known,
the decoded Frame) and ``Left``. Bad messages are counted and logged, never raised.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from protocol.codec import RejectCounter, decode_frame, decode_profile
from protocol.keys import parse_key, pattern, profile_key
from protocol.limits import FRAME_MAX_BYTES, ProtocolError
from protocol.messages import Frame, Profile

log = logging.getLogger("facecast.bridge")


@dataclass(frozen=True)
class Joined:
    player: str
    received: float


@dataclass(frozen=True)
class Left:
    player: str
    received: float


@dataclass(frozen=True, eq=False)
class ProfileFetched:
    """payload: the profile's bytes as served; fetched: time.time() when the reply came."""

    player: str
    payload: bytes
    profile: Profile
    received: float


@dataclass(frozen=True, eq=False)
class FrameArrived:
    """payload: the Frame's bytes; frame: decoded with the player's profile, None while it is unknown or
    when the payload was rejected; received: time.time() on arrival."""

    player: str
    payload: bytes
    frame: Frame | None
    received: float


Event = Joined | Left | ProfileFetched | FrameArrived


@dataclass
class _Player:
    profile: Profile | None = None
    next_fetch: float = 0.0


class SessionTap:
    """Presence, profiles and frames of ``session`` (one ``player`` or all) on a Bus.

    profile_timeout: seconds one profile query waits; profile_retry: seconds before asking again."""

    def __init__(self, bus, session: str, player: str | None = None, *, profile_timeout: float = 1.0,
                 profile_retry: float = 1.0, clock: Callable[[], float] = time.time) -> None:
        self.bus = bus
        self.session = session
        self.profile_timeout = profile_timeout
        self.profile_retry = profile_retry
        self.clock = clock
        self.rejects = RejectCounter(log, "message")
        self.players: dict[str, _Player] = {}
        self._frames = bus.subscribe(pattern(session, "frame", player), capacity=4096,
                                     max_payload=FRAME_MAX_BYTES)
        self._presence = bus.watch(pattern(session, "online", player))

    def profile(self, player: str) -> Profile | None:
        p = self.players.get(player)
        return None if p is None else p.profile

    def wait(self, timeout: float) -> bool:
        """Block until a frame is waiting or ``timeout`` seconds pass."""
        return self._frames.wait(timeout)

    def _join(self, name: str, when: float, out: list) -> _Player:
        p = self.players.get(name)
        if p is None:
            p = self.players[name] = _Player()
            out.append(Joined(name, when))
            log.info("player %s joined", name)
        return p

    def _fetch(self, name: str, p: _Player, out: list) -> None:
        now = self.clock()
        if p.profile is not None or now < p.next_fetch:
            return
        p.next_fetch = now + self.profile_retry
        key = profile_key(self.session, name)
        payload = self.bus.get(key, timeout=self.profile_timeout)
        if payload is None:
            log.warning("player %s: no profile answered yet on %s", name, key)
            return
        profile = self.rejects.guard(decode_profile, payload, name, key=key)
        if profile is not None:
            p.profile = profile
            out.append(ProfileFetched(name, bytes(payload), profile, self.clock()))

    def _player_of(self, key: str) -> str | None:
        try:
            return parse_key(key).player
        except ProtocolError as exc:
            self.rejects.reject(exc, key)
            return None

    def poll(self) -> list[Event]:
        """What arrived since the last poll, oldest first (frames before presence changes, as the
        renderer takes them: a frame sent just before its player left must not bring it back)."""
        out: list[Event] = []
        for msg in self._frames.drain():
            name = self._player_of(msg.key)
            if name is None:
                continue
            p = self._join(name, msg.received, out)
            self._fetch(name, p, out)
            frame = None
            if p.profile is not None:
                frame = self.rejects.guard(decode_frame, msg.payload, p.profile.ranges, key=msg.key)
            out.append(FrameArrived(name, bytes(msg.payload), frame, msg.received))
        for msg in self._presence.drain():
            name = self._player_of(msg.key)
            if name is None:
                continue
            if msg.kind == "delete":
                if self.players.pop(name, None) is not None:
                    out.append(Left(name, msg.received))
                    log.info("player %s left", name)
            else:
                self._join(name, msg.received, out)
        for name, p in list(self.players.items()):
            if p.profile is None:
                self._fetch(name, p, out)
        return out

    def close(self) -> None:
        self._frames.close()
        self._presence.close()
