"""The renderer service: subscribe to a session, fetch each player's profile on join, play out
their frames, retarget ``C_A = A0 · C_G`` and draw the avatars; despawn when a player leaves.

Nothing here runs inside a zenoh callback: samples wait in the bus's inboxes and ``step`` drains
them from the render loop. Profiles are fetched by worker threads, so a player joining never
holds up the others' drawing. ``step`` draws a player only when what it shows changed: a new
frame arrived or became due (its capture time plus the playout delay), or, while it extrapolates,
fades or interpolates between frames, at most every ``redraw_interval`` and not just before its
next frame is expected (``redraw_at``); all players of a step are drawn in one pass when the
drawer can (GridDrawer). What arrives while a step runs waits for the next
one, which draws only the newest state: a renderer that falls behind skips, it does not queue.
Bad messages are counted and logged, never raised. A player's tile, playout buffer and decoding
tables are made when it joins and its profile comes, not in the pass of its first frame. Given a
``LoopTrace`` (services.renderer.trace), each step notes where its time went.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facecast.memory import MemoryReleaser
from protocol.codec import RejectCounter, decode_frames, decode_profile, encode_frame
from protocol.keys import parse_key, pattern, profile_key
from protocol.limits import FRAME_MAX_BYTES, ProtocolError
from protocol.messages import Frame, Profile
from services.stats import percentiles

from .draw import NEUTRAL_POSE, AvatarDrawer, retarget
from .playout import Playout, PlayoutConfig
from .trace import LoopTrace, StepRecord

log = logging.getLogger("facecast.renderer")

# frames of a player kept until its profile comes (a second of frames at 8 Hz, a third at 25 Hz)
HELD_BEFORE_PROFILE = 8


@dataclass(frozen=True)
class RendererConfig:
    """session: the session to watch; player: one player or None for all; avatar: which avatar to
    draw for every player (None: the first avatar of each profile that this renderer has);
    profile_timeout: seconds to wait for a profile reply; profile_retry: seconds between tries;
    fetchers: threads fetching profiles (0: fetch inside ``step``, as a test may want);
    redraw_interval: shortest time (s) between two draws of a player showing the same frame;
    keep_newest: decode only this many of each player's newest frames per step, skipping older
    ones that a late step found waiting (None: every frame, as a test counting them wants);
    expect_after_loss: hold redraws off around the frame expected after a lost one as around the
    next expected frame (``redraw_at``'s skip_lost; False: around the next expected one only)."""

    session: str
    player: str | None = None
    avatar: str | None = None
    playout: PlayoutConfig = field(default_factory=lambda: PlayoutConfig(delay=0.05))
    profile_timeout: float = 1.0
    profile_retry: float = 1.0
    fetchers: int = 4
    redraw_interval: float = 0.04
    keep_newest: int | None = None
    expect_after_loss: bool = True


@dataclass
class _Player:
    profile: Profile | None = None
    avatar: str | None = None
    atm: np.ndarray | None = None
    next_fetch: float = 0.0
    fetching: bool = False
    problem: str = ""
    drawn: int = 0
    shown: tuple | None = None           # (seq, state, pose, appearance) last drawn
    last_draw: float = -float("inf")
    first_draw: float | None = None
    seqs: int = 0                        # distinct frames drawn
    last_seq: int = -1
    latencies: deque = field(default_factory=lambda: deque(maxlen=512))
    arrivals: dict = field(default_factory=dict)  # seq -> receiver time, the last few frames
    last_arrival: float | None = None    # receiver time of the newest frame accepted
    gaps: deque = field(default_factory=lambda: deque(maxlen=16))  # between accepted frames (s)
    held: deque = field(default_factory=lambda: deque(maxlen=HELD_BEFORE_PROFILE))  # frames before it

    interval: float | None = None        # the median of ``gaps`` once there are a few, else None

    def arrived(self, received: float) -> None:
        """A new frame of this player was accepted at receiver time ``received``."""
        if self.last_arrival is not None and received > self.last_arrival:
            self.gaps.append(received - self.last_arrival)
            if len(self.gaps) >= 4:
                self.interval = float(statistics.median(self.gaps))  # np.median's, without its overhead
        self.last_arrival = received if self.last_arrival is None else max(received, self.last_arrival)

    def frame_interval(self) -> float | None:
        """The player's usual time between frames (the median of the last gaps, kept up to date
        as frames arrive rather than on each redraw check), None before a few frames came."""
        return self.interval


@dataclass(frozen=True, eq=False)
class Drawn:
    """One avatar image made by ``step``. rgb: (h, w, 3) uint8; c_avatar: C_A (n,);
    appearance: C_G (m,) as played out; seq: newest frame used; capture_time of that frame;
    arrived_at: when that frame arrived; started_at, drawn_at: when the drawing pass began and
    ended (the service's clock)."""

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
    delay: float = 0.0
    arrived_at: float | None = None
    started_at: float | None = None


MOVING = frozenset({"interpolated", "extrapolated"})  # states whose picture moves between frames


def redraw_at(last_draw: float, interval: float, last_arrival: float | None,
              frame_interval: float | None, skip_lost: bool = True) -> float:
    """When a player still showing the same frame is drawn again: ``interval`` after its last
    draw, unless its next frame is expected (``frame_interval`` after the ``last_arrival``)
    within half an interval of that. Then the frame itself is drawn when it comes (at once), and
    a redraw only half an interval after it was expected, if it is late: a redraw just before a
    frame arrives would make the frame wait for it. ``skip_lost``: a frame that did not come
    (lost on the way) leaves the next one expected a frame interval later, so the same holds
    around each later multiple of the interval (False: around the first only, as before).
    Pure logic: the times are passed in."""
    at = last_draw + interval
    if last_arrival is None or frame_interval is None:
        return at
    expected = last_arrival + frame_interval
    if skip_lost and frame_interval > 0 and at > expected + interval / 2:
        # the first expected frame is overdue: the one after it (or later) is expected next
        expected += frame_interval * math.ceil((at - interval / 2 - expected) / frame_interval)
    if at >= expected - interval / 2:
        return max(at, expected + interval / 2)
    return at


class RendererService:
    """One renderer over a bus (ZenohBus or InMemoryBus). ``avatars``: id -> enroll AvatarModel."""

    def __init__(self, bus, config: RendererConfig, avatars: Mapping[str, object],
                 drawer: AvatarDrawer | None = None, clock: Callable[[], float] = time.time,
                 trace: LoopTrace | None = None):
        self.bus = bus
        self.trace = trace  # where the loop's time went, when asked for (see .trace)
        self.config = config
        self.avatars = dict(avatars)
        self.drawer = drawer if drawer is not None else AvatarDrawer()
        self.clock = clock
        self.playout = Playout(config.playout)
        self.releaser = MemoryReleaser()  # a renderer runs for days: freed memory goes back once a minute
        self.rejects = RejectCounter(log, "message")
        self.players: dict[str, _Player] = {}
        self._names: dict[str, str] = {}   # frame key -> player, parsed once per key
        self.counts: dict[str, int] = {"frames": 0, "no_profile": 0, "no_avatar": 0,
                                       "joined": 0, "left": 0, "drawn": 0, "superseded": 0}
        self._frames = bus.subscribe(pattern(config.session, "frame", config.player), capacity=4096,
                                     max_payload=FRAME_MAX_BYTES)
        self._presence = bus.watch(pattern(config.session, "online", config.player))
        self._pass_times: deque[tuple[float, float]] = deque(maxlen=4096)  # (wall, CPU) ms per pass
        self._asks: queue.Queue[str | None] = queue.Queue()
        self._answers: queue.Queue[tuple[str, bytes | None]] = queue.Queue()
        self._fetchers = [threading.Thread(target=self._fetch_loop, name=f"profile fetch {i}",
                                           daemon=True) for i in range(config.fetchers)]
        for t in self._fetchers:
            t.start()

    # --- players -------------------------------------------------------------------------------

    def _player(self, name: str) -> _Player:
        p = self.players.get(name)
        if p is None:
            p = self.players[name] = _Player()
            self.counts["joined"] += 1
            log.info("player %s joined", name)
            place = getattr(self.drawer, "place", None)
            if place is not None:  # its tile now, not in the pass of its first frame
                place(name)
        return p

    def _fetch_loop(self) -> None:
        while True:
            name = self._asks.get()
            if name is None:
                return
            try:
                payload = self.bus.get(profile_key(self.config.session, name),
                                       timeout=self.config.profile_timeout)
            except Exception as exc:  # a closed bus or a network failure: try again later
                log.debug("profile fetch for %s failed: %s", name, exc)
                payload = None
            self._answers.put((name, payload))

    def _fetch_profile(self, name: str, p: _Player, now: float) -> None:
        if p.profile is not None or p.fetching or now < p.next_fetch:
            return
        p.next_fetch = now + self.config.profile_retry
        if self._fetchers:
            p.fetching = True
            self._asks.put(name)
            return
        payload = self.bus.get(profile_key(self.config.session, name), timeout=self.config.profile_timeout)
        self._take_profile(name, p, payload)

    def _take_answers(self) -> None:
        while True:
            try:
                name, payload = self._answers.get_nowait()
            except queue.Empty:
                return
            p = self.players.get(name)
            if p is not None and p.profile is None:
                p.fetching = False
                self._take_profile(name, p, payload)

    def _take_profile(self, name: str, p: _Player, payload: bytes | None) -> None:
        key = profile_key(self.config.session, name)
        if payload is None:
            self._problem(p, name, "no profile answered yet on " + key)
            return
        profile = self.rejects.guard(decode_profile, payload, name, key=key)
        if profile is None:
            self._problem(p, name, "its profile was rejected (see the warning above)")
            return
        p.profile = profile
        self._choose_avatar(name, p)
        self._prepare(name, profile)

    def _prepare(self, name: str, profile: Profile) -> None:
        """What a player's first frames would otherwise set up in the pass that draws them (the
        codec's tables for its ranges, its playout buffer), done when its profile comes: 64
        players whose first frames come together cost the first step ~15 ms more otherwise."""
        self.playout.add(name)
        try:
            neutral = Frame(seq=0, capture_time=0.0, pose=NEUTRAL_POSE.copy(),
                            appearance=np.zeros(profile.ranges.n_appearance), fit_error=0.0)
            decode_frames([encode_frame(neutral, profile.ranges)], [profile.ranges])
        except ProtocolError as exc:  # its frames will be rejected and counted as they come
            log.debug("no frame tables for %s: %s", name, exc)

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
                remove = getattr(self.drawer, "remove", None)
                if remove is not None:
                    remove(name)
            else:
                self._player(name)

    def _take_frames(self, now: float) -> int:
        """Take the frames waiting in the inbox; returns how many there were. A player's frames
        that came before its profile are held (the newest HELD_BEFORE_PROFILE) and taken with the
        first step after it comes, so a joining player's first frames are shown, not lost."""
        msgs = self._frames.drain()
        waiting = len(msgs)
        keep = self.config.keep_newest
        if keep is not None:
            msgs = self._newest(msgs, keep)
        todo = self._held()
        for msg in msgs:
            self.counts["frames"] += 1
            name = self._names.get(msg.key)
            if name is None:
                try:
                    name = parse_key(msg.key).player
                except ProtocolError as exc:
                    self.rejects.reject(exc, msg.key)
                    continue
                if len(self._names) >= 4096:
                    self._names.clear()
                self._names[msg.key] = name
            p = self._player(name)
            self._fetch_profile(name, p, now)
            if p.profile is None:
                # counted while held and for good once it falls out of the held few
                self.counts["no_profile"] += 1
                p.held.append(msg)
                continue
            todo.append((msg, name, p))
        self._accept(todo)
        return waiting

    def _held(self) -> list:
        """The held frames of players whose profile has come, as (msg, name, player), taken out."""
        todo = []
        for name, p in self.players.items():
            if p.held and p.profile is not None:
                self.counts["no_profile"] -= len(p.held)
                todo.extend((msg, name, p) for msg in p.held)
                p.held.clear()
        return todo

    def _accept(self, todo: list) -> None:
        """Decode (msg, name, player) items and push them into the playout buffer."""
        if not todo:
            return
        # the step's frames are decoded together (a header parse each, one dequantisation)
        frames = decode_frames([msg.payload for msg, _, _ in todo],
                               [p.profile.ranges for _, _, p in todo])
        for (msg, name, p), frame in zip(todo, frames, strict=True):
            if isinstance(frame, ProtocolError):
                self.rejects.reject(frame, msg.key)
                continue
            if self.playout.push(name, frame, msg.received) == "accepted":
                p.arrived(msg.received)
            p.arrivals[frame.seq] = msg.received
            if len(p.arrivals) > 128:
                del p.arrivals[next(iter(p.arrivals))]

    def _newest(self, msgs: list, keep: int) -> list:
        """The last ``keep`` messages of each key, in arrival order; the older ones of a step
        are skipped (counted as superseded): a renderer that fell behind catches up at once."""
        seen: dict[str, int] = {}
        kept = []
        for msg in reversed(msgs):
            n = seen.get(msg.key, 0)
            seen[msg.key] = n + 1
            if n < keep:
                kept.append(msg)
        self.counts["superseded"] += len(msgs) - len(kept)
        kept.reverse()
        return kept

    def _redraw_at(self, p: _Player) -> float:
        return redraw_at(p.last_draw, self.config.redraw_interval, p.last_arrival, p.frame_interval(),
                         self.config.expect_after_loss)

    def _changed(self, p: _Player, shown, now: float) -> bool:
        """Whether ``shown`` must be drawn: a new frame, or a start or end of the fade, at once;
        other changes (motion between frames, extrapolation, the fade) when a redraw is due
        (``redraw_at``)."""
        last = p.shown
        if last is None or last[0] != shown.seq:
            return True
        if last[1] != shown.state and MOVING.isdisjoint((last[1], shown.state)):
            return True
        if now < self._redraw_at(p):
            return False
        return not (np.array_equal(last[2], shown.pose) and np.array_equal(last[3], shown.appearance))

    def step(self) -> list[Drawn]:
        """Take what arrived, then draw every player whose picture changed, in one pass."""
        now = self.clock()
        self.releaser.maybe()
        self._take_answers()
        # Frames first: those sent just before a player left must not bring it back.
        messages = self._take_frames(now)
        self._take_presence()
        for name, p in self.players.items():
            if p.profile is None:
                self._fetch_profile(name, p, now)
        self._accept(self._held())  # what came before a profile that came just now
        trace = self.trace
        taken = self.clock() if trace is not None else now
        todo = []
        # each player's picture as a Plan: its pose and C_G are worked out only for players drawn
        # (or whose redraw is due), not for every player on every step
        for name, shown in self.playout.peek(now).items():
            p = self.players.get(name)
            if p is None or p.atm is None:
                self.counts["no_avatar"] += 1
                continue
            if self._changed(p, shown, now):
                todo.append((name, p, shown, retarget(p.atm, shown.appearance)))
        if not todo:
            if trace is not None:
                planned = self.clock()
                trace.step(StepRecord(now, taken, planned, planned, messages, 0))
            return []
        draw_players = getattr(self.drawer, "draw_players", None)
        started_at = self.clock()
        t0, c0 = time.perf_counter(), time.process_time()
        if draw_players is not None:
            images = draw_players([(name, self.avatars[p.avatar], c, shown.pose)
                                   for name, p, shown, c in todo])
        else:
            images = {name: self.drawer.draw(self.avatars[p.avatar], c, shown.pose)
                      for name, p, shown, c in todo}
        drawn_at = self.clock()
        self._pass_times.append(((time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3))
        out = []
        for name, p, shown, c_avatar in todo:
            capture_time = shown.capture_time
            p.drawn += 1
            self.counts["drawn"] += 1
            p.shown = (shown.seq, shown.state, shown.pose, shown.appearance)
            p.last_draw = now
            if p.first_draw is None:
                p.first_draw = drawn_at
            if shown.seq != p.last_seq:
                p.seqs += 1
                p.last_seq = shown.seq
                latency = drawn_at - capture_time
                if abs(latency) < 3600.0:  # a sender clock far off says nothing about latency
                    p.latencies.append(latency)
            out.append(Drawn(player=name, avatar=p.avatar, rgb=images[name], c_avatar=c_avatar,
                             appearance=shown.appearance, pose=shown.pose, state=shown.state,
                             seq=shown.seq, capture_time=capture_time, drawn_at=drawn_at,
                             delay=self.playout.delay_of(name), arrived_at=p.arrivals.get(shown.seq),
                             started_at=started_at))
        if trace is not None:
            trace.step(StepRecord(now, taken, started_at, drawn_at, messages, len(todo),
                                  tuple(getattr(self.drawer, "last_parts", ()))))
        return out

    def next_wake(self) -> float:
        """When (on the service's clock) ``step`` has something to draw next without new
        arrivals: the next time a player's picture moves on to another frame (a frame waiting
        behind the one it heads to comes due), or a redraw of a player still changing."""
        now = self.clock()
        # a frame that is the newest of its player was drawn when it came: its coming due
        # changes no seq, so only a later frame waiting behind it wakes the loop
        wake = self.playout.next_change(now)
        wake = now + 1.0 if wake is None else wake
        interval = self.config.redraw_interval
        for p in self.players.values():
            if p.shown is not None and p.shown[1] != "held" and not (
                    p.shown[1] == "stale" and not np.any(p.shown[3])):
                # a redraw that was due but found nothing changed is looked at again later
                redraw = self._redraw_at(p)
                wake = min(wake, redraw if redraw > now else now + interval)
        return wake

    def wait(self, timeout: float) -> bool:
        """Block until frames arrive (True) or ``timeout`` seconds pass (False)."""
        return self._frames.wait(max(timeout, 0.0))

    def stats(self) -> dict:
        inbox = self._frames.inbox
        delays = self.playout.delays()
        now = self.clock()
        players = {}
        for n, p in self.players.items():
            lat = np.array(p.latencies) * 1000.0
            ran = now - p.first_draw if p.first_draw is not None else 0.0
            players[n] = {"avatar": p.avatar, "drawn": p.drawn, "problem": p.problem,
                          "frames_drawn": p.seqs,
                          "fps": p.seqs / ran if ran > 0 else 0.0,
                          "latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
                          "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
                          **delays.get(n, {})}
        times = np.array(self._pass_times).reshape(-1, 2)
        passes = {**percentiles("ms", times[:, 0], (50, 99)), **percentiles("cpu_ms", times[:, 1], (50, 99))}
        return {"counts": dict(self.counts), "playout": self.playout.counts(), "passes": passes,
                "inbox": {"dropped": inbox.dropped, "oversize": inbox.oversize},
                "rejected": self.rejects.counts, "players": players}

    def close(self) -> None:
        for _ in self._fetchers:
            self._asks.put(None)
        for t in self._fetchers:
            t.join(self.config.profile_timeout + 5.0)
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
            "capture_time": d.capture_time, "drawn_at": d.drawn_at, "arrived_at": d.arrived_at,
            "started_at": d.started_at,
            "delay": d.delay,
            "c_avatar": d.c_avatar.tolist(), "appearance": d.appearance.tolist(),
            "pose": d.pose.tolist()}) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()
