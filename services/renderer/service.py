"""The renderer service: subscribe to a session, fetch each player's profile on join, play out
their frames, retarget ``C_A = A0 · C_G`` and draw the avatar; despawn when a player leaves.

Nothing here runs inside a zenoh callback: samples wait in the bus's inboxes and ``step`` drains
them from the render loop. Bad messages are counted and logged, never raised.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.codec import RejectCounter, decode_frame, decode_profile
from protocol.keys import parse_key, pattern, profile_key
from protocol.limits import FRAME_MAX_BYTES, ProtocolError
from protocol.messages import Profile

from .draw import AvatarDrawer, retarget
from .playout import Playout, PlayoutConfig

log = logging.getLogger("facecast.renderer")


@dataclass(frozen=True)
class RendererConfig:
    """session: the session to watch; player: one player or None for all; avatar: which avatar to
    draw for every player (None: the first avatar of each profile that this renderer has);
    profile_timeout: seconds to wait for a profile reply; profile_retry: seconds between tries."""

    session: str
    player: str | None = None
    avatar: str | None = None
    playout: PlayoutConfig = field(default_factory=lambda: PlayoutConfig(delay=0.05))
    profile_timeout: float = 1.0
    profile_retry: float = 1.0


@dataclass
class _Player:
    profile: Profile | None = None
    avatar: str | None = None
    atm: np.ndarray | None = None
    next_fetch: float = 0.0
    problem: str = ""
    drawn: int = 0


@dataclass(frozen=True, eq=False)
class Drawn:
    """One avatar image made by ``step``. rgb: (h, w, 3) uint8; c_avatar: C_A (n,);
    appearance: C_G (m,) as played out; seq: newest frame used; capture_time of that frame."""

    player: str
    avatar: str
    rgb: np.ndarray
    c_avatar: np.ndarray
    appearance: np.ndarray
    pose: np.ndarray
    state: str
    seq: int
    capture_time: float
    drawn_at: float


class RendererService:
    """One renderer over a bus (ZenohBus or InMemoryBus). ``avatars``: id -> enroll AvatarModel."""

    def __init__(self, bus, config: RendererConfig, avatars: Mapping[str, object],
                 drawer: AvatarDrawer | None = None, clock: Callable[[], float] = time.time):
        self.bus = bus
        self.config = config
        self.avatars = dict(avatars)
        self.drawer = drawer if drawer is not None else AvatarDrawer()
        self.clock = clock
        self.playout = Playout(config.playout)
        self.rejects = RejectCounter(log, "message")
        self.players: dict[str, _Player] = {}
        self.counts: dict[str, int] = {"frames": 0, "no_profile": 0, "no_avatar": 0,
                                       "joined": 0, "left": 0, "drawn": 0}
        self._frames = bus.subscribe(pattern(config.session, "frame", config.player), capacity=4096,
                                     max_payload=FRAME_MAX_BYTES)
        self._presence = bus.watch(pattern(config.session, "online", config.player))

    # --- players -------------------------------------------------------------------------------

    def _player(self, name: str) -> _Player:
        p = self.players.get(name)
        if p is None:
            p = self.players[name] = _Player()
            self.counts["joined"] += 1
            log.info("player %s joined", name)
        return p

    def _fetch_profile(self, name: str, p: _Player, now: float) -> None:
        if p.profile is not None or now < p.next_fetch:
            return
        p.next_fetch = now + self.config.profile_retry
        key = profile_key(self.config.session, name)
        payload = self.bus.get(key, timeout=self.config.profile_timeout)
        if payload is None:
            self._problem(p, name, "no profile answered yet on " + key)
            return
        profile = self.rejects.guard(decode_profile, payload, name, key=key)
        if profile is None:
            self._problem(p, name, "its profile was rejected (see the warning above)")
            return
        p.profile = profile
        self._choose_avatar(name, p)

    def _choose_avatar(self, name: str, p: _Player) -> None:
        profile = p.profile
        wanted = [self.config.avatar] if self.config.avatar else list(profile.avatar_ids)
        for avatar_id in wanted:
            if avatar_id not in profile.avatar_ids:
                continue
            model = self.avatars.get(avatar_id)
            if model is None:
                continue
            atm = profile.atm(avatar_id)
            n = int(model.vertex_map.n_params)
            if atm.shape[0] != n:
                self._problem(p, name, f"its ATM for avatar {avatar_id!r} gives {atm.shape[0]} "
                                       f"parameters but this renderer's {avatar_id!r} model takes {n}: "
                                       "the player enrolled against another build of the avatar")
                continue
            p.avatar, p.atm, p.problem = avatar_id, atm, ""
            log.info("player %s: drawing avatar %s (ATM %dx%d)", name, avatar_id, *atm.shape)
            return
        if p.atm is None and not p.problem:
            self._problem(p, name, f"none of its avatars {list(profile.avatar_ids)} is installed "
                                   f"here (have {sorted(self.avatars)}); run `facecast enroll avatar`")

    def _problem(self, p: _Player, name: str, why: str) -> None:
        if p.problem != why:
            log.warning("player %s cannot be drawn: %s", name, why)
        p.problem = why

    # --- the loop ------------------------------------------------------------------------------

    def _take_presence(self) -> None:
        for msg in self._presence.drain():
            try:
                name = parse_key(msg.key).player
            except ProtocolError as exc:
                self.rejects.reject(exc, msg.key)
                continue
            if msg.kind == "delete":
                if self.players.pop(name, None) is not None:
                    self.counts["left"] += 1
                    log.info("player %s left", name)
                self.playout.despawn(name)
            else:
                self._player(name)

    def _take_frames(self, now: float) -> None:
        for msg in self._frames.drain():
            self.counts["frames"] += 1
            try:
                name = parse_key(msg.key).player
            except ProtocolError as exc:
                self.rejects.reject(exc, msg.key)
                continue
            p = self._player(name)
            self._fetch_profile(name, p, now)
            if p.profile is None:
                self.counts["no_profile"] += 1
                continue
            frame = self.rejects.guard(decode_frame, msg.payload, p.profile.ranges, key=msg.key)
            if frame is not None:
                self.playout.push(name, frame, msg.received)

    def step(self) -> list[Drawn]:
        """Take what arrived, then draw every player that has something to show."""
        now = self.clock()
        # Frames first: those sent just before a player left must not bring it back.
        self._take_frames(now)
        self._take_presence()
        for name, p in self.players.items():
            if p.profile is None:
                self._fetch_profile(name, p, now)
        out = []
        for name, shown in self.playout.sample(now).items():
            p = self.players.get(name)
            if p is None or p.atm is None:
                self.counts["no_avatar"] += 1
                continue
            model = self.avatars[p.avatar]
            c_avatar = retarget(p.atm, shown.appearance)
            rgb = self.drawer.draw(model, c_avatar, shown.pose)
            p.drawn += 1
            self.counts["drawn"] += 1
            out.append(Drawn(player=name, avatar=p.avatar, rgb=rgb, c_avatar=c_avatar,
                             appearance=shown.appearance, pose=shown.pose, state=shown.state,
                             seq=shown.seq, capture_time=shown.render_time - shown.age,
                             drawn_at=self.clock()))
        return out

    def stats(self) -> dict:
        inbox = self._frames.inbox
        return {"counts": dict(self.counts), "playout": self.playout.counts(),
                "inbox": {"dropped": inbox.dropped, "oversize": inbox.oversize},
                "rejected": self.rejects.counts,
                "players": {n: {"avatar": p.avatar, "drawn": p.drawn, "problem": p.problem}
                            for n, p in self.players.items()}}

    def close(self) -> None:
        self._frames.close()
        self._presence.close()


class FrameLog:
    """Writes one JSON line per drawn image (for tests, the demo's summary and latency figures)."""

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = path.open("w", encoding="utf-8")

    def write(self, d: Drawn) -> None:
        self._f.write(json.dumps({
            "player": d.player, "avatar": d.avatar, "seq": d.seq, "state": d.state,
            "capture_time": d.capture_time, "drawn_at": d.drawn_at,
            "c_avatar": d.c_avatar.tolist(), "appearance": d.appearance.tolist(),
            "pose": d.pose.tolist()}) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()
