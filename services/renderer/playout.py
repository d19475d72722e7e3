"""Per-player playout buffer: turns Frames arriving with loss, jitter, reordering and duplicates
into a smooth (pose, C_G) at any render time. Pure logic: every time is passed in.

The renderer draws each player ``delay`` seconds behind the newest frames so that it can
interpolate between the two frames around the render time. When frames stop, it extrapolates
linearly for at most ``max_extrapolation`` seconds, then fades the appearance to neutral
(C_G -> 0, the mean face) over ``fade`` seconds. Times inside the buffer are on the sender's
clock; the offset to the receiver's clock is the smallest (arrival - capture) seen recently, i.e.
the clock offset plus the fastest one-way delay.

With ``adaptive`` set, each player's delay follows its own network: the transit time of every
frame beyond the fastest one (its excess) is the jitter a delay must cover, so the delay is the
``1 - late_target`` quantile of the recent excesses (a frame whose excess is above the delay
arrives after its time was played), kept within a floor and a ceiling; frames later than the
ceiling (stalls) are late whatever the delay and do not count. It grows at once and shrinks
gently. The RFC 3550 inter-arrival jitter estimate is reported next to it.

``peek`` answers as ``sample`` does with a Plan: the frames, state and weight to show, the pose
and C_G worked out only when asked for, so that a renderer looking at many players on every step
pays the arithmetic only for those it draws.
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from protocol.messages import Frame

STATES = ("held", "interpolated", "extrapolated", "stale")
OUTCOMES = ("accepted", "duplicate", "old", "stale", "lost", "disordered", "restart")
# "stale" names both an outcome (dropped on arrival) and a state (drawn fading): the counters keep
# them apart by counting the outcome as "stale_arrival".
COUNTERS = tuple("stale_arrival" if o == "stale" else o for o in OUTCOMES) + STATES


@dataclass(frozen=True)
class PlayoutConfig:
    """delay: render this far (s) behind the newest frame; max_extrapolation: longest (s) to
    extrapolate past the newest frame; fade: seconds from full appearance to neutral after that;
    staleness: a frame older (s) than the render time minus this is dropped on arrival;
    capacity: frames kept per player; offset_window: frames over which the clock offset is taken.
    adaptive: choose each player's delay from its jitter (``delay`` is then the starting value);
    delay_floor, delay_ceiling: the bounds (s) of an adaptive delay; late_target: the share of
    frames allowed to arrive after their time, of those a delay within the bounds could cover (a
    frame later than the ceiling is late whatever the delay); margin: added to the quantile (s);
    shrink: the
    share of the way a falling delay moves towards its target per frame; warmup: frames seen
    before the delay adapts; jitter_window: frames over which the quantile is taken."""

    delay: float = 0.06
    max_extrapolation: float = 0.15
    fade: float = 0.5
    staleness: float = 1.0
    capacity: int = 64
    offset_window: int = 120
    adaptive: bool = False
    delay_floor: float = 0.002
    delay_ceiling: float = 0.12
    late_target: float = 0.01
    margin: float = 0.001
    shrink: float = 0.05
    warmup: int = 10
    jitter_window: int = 500

    def __post_init__(self) -> None:
        if min(self.delay, self.max_extrapolation, self.staleness) < 0 or self.fade <= 0:
            raise ValueError("playout times must be >= 0 (fade > 0)")
        if self.capacity < 2 or self.offset_window < 1:
            raise ValueError("playout capacity must be >= 2 and offset_window >= 1")
        if not 0 <= self.delay_floor <= self.delay_ceiling or not 0 < self.late_target < 1:
            raise ValueError("adaptive playout needs 0 <= delay_floor <= delay_ceiling and "
                             "0 < late_target < 1")
        if not 0 < self.shrink <= 1 or self.margin < 0 or not 1 <= self.warmup <= self.jitter_window:
            raise ValueError("adaptive playout needs 0 < shrink <= 1, margin >= 0 and "
                             "1 <= warmup <= jitter_window")


def sorted_quantile(values: Sequence[float], q: float, n: int | None = None) -> float:
    """The ``q`` quantile of the first ``n`` (default all, n >= 1) of ascending ``values``,
    interpolated linearly between order statistics as ``np.quantile`` does by default."""
    n = len(values) if n is None else n
    pos = q * (n - 1)
    i = int(pos)
    if i + 1 >= n:
        return float(values[n - 1])
    return float(values[i] + (pos - i) * (values[i + 1] - values[i]))


class JitterDelay:
    """The adaptive playout delay of one stream from its transit times (arrival - capture, s).

    ``delay`` is the ``1 - late_target`` quantile of the excess transit (transit minus the
    smallest in the last ``jitter_window``) plus ``margin``, within [delay_floor, delay_ceiling];
    it rises to a higher target at once and falls by ``shrink`` of the gap per frame. The
    quantile is taken over the frames that some delay within the bounds would have covered: a
    frame whose excess is above the ceiling (a stall: a sender busy for a moment, a frame held
    back on the way) is late whatever the delay, so it does not pin the delay at the ceiling
    while the rest of the stream needs less; ``stalls`` counts them. ``jitter`` is RFC 3550's
    running estimate J += (|D| - J) / 16 over consecutive transits. Pure logic: times passed in."""

    def __init__(self, config: PlayoutConfig) -> None:
        self.config = config
        self._transits: deque[float] = deque(maxlen=config.jitter_window)
        self._sorted: list[float] = []   # the same transits in order: quantiles without a sort
        self._last: float | None = None
        self.jitter = 0.0
        self.stalls = 0
        self.delay = float(np.clip(config.delay, config.delay_floor, config.delay_ceiling)
                           if config.adaptive else config.delay)

    def reset(self) -> None:
        self._transits.clear()
        self._sorted.clear()
        self._last = None

    def observe(self, transit: float) -> float:
        """Take one frame's transit time (s); returns the delay to use from now on."""
        if self._last is not None:
            self.jitter += (abs(transit - self._last) - self.jitter) / 16.0
        self._last = transit
        if len(self._transits) == self._transits.maxlen:
            del self._sorted[bisect.bisect_left(self._sorted, self._transits[0])]
        self._transits.append(transit)
        bisect.insort(self._sorted, transit)
        cfg = self.config
        if not cfg.adaptive:
            return self.delay
        fastest = self._sorted[0]
        if transit - fastest > cfg.delay_ceiling:
            self.stalls += 1
        if len(self._transits) < cfg.warmup:
            return self.delay
        coverable = bisect.bisect_right(self._sorted, fastest + cfg.delay_ceiling)
        target = sorted_quantile(self._sorted, 1.0 - cfg.late_target, coverable) - fastest + cfg.margin
        target = min(max(target, cfg.delay_floor), cfg.delay_ceiling)
        self.delay = target if target >= self.delay else self.delay + cfg.shrink * (target - self.delay)
        return self.delay


@dataclass(frozen=True, eq=False)
class Shown:
    """What to draw for one player. pose: (6,) float64; appearance: C_G (m,) float64 already faded
    by ``weight`` (1 = as fitted, 0 = neutral); state: one of STATES; seq: newest frame used;
    render_time: on the sender's clock; age: render_time minus the newest frame's capture time;
    capture_time: that of frame ``seq`` (what a latency of the drawn picture is measured from; not
    the newest frame's when the picture is interpolated towards an older one)."""

    pose: np.ndarray
    appearance: np.ndarray
    state: str
    weight: float
    seq: int
    render_time: float
    age: float
    capture_time: float


def interpolate(a: Frame, b: Frame, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of pose (6,) and C_G (m,) between frames a and b at time t."""
    span = b.capture_time - a.capture_time
    u = 0.0 if span <= 0 else (t - a.capture_time) / span
    return a.pose + u * (b.pose - a.pose), a.appearance + u * (b.appearance - a.appearance)


def fade_weight(past_newest: float, max_extrapolation: float, fade: float) -> float:
    """1 while ``past_newest`` (s since the newest frame) <= max_extrapolation, then linearly to 0."""
    return min(max(1.0 - (past_newest - max_extrapolation) / fade, 0.0), 1.0)


class Plan:
    """What to draw for one player at one render time, with its pose and C_G worked out only when
    asked for (``pose``, ``appearance``, ``shown()``): a renderer that finds a player unchanged by
    its seq and state never pays for them. The fields are those of ``Shown``; ``shown()`` is the
    Shown that ``render`` gives, value for value. Made by ``plan``: the pose and C_G are frame
    ``a``'s own, or (``b`` given) the line through frames ``a`` and ``b`` at sender time ``at``;
    ``faded``: the C_G is then multiplied by ``weight``."""

    __slots__ = ("_a", "_at", "_b", "_faded", "_shown", "age", "capture_time", "render_time", "seq", "state",
                 "weight")

    def __init__(self, a: Frame, b: Frame | None, at: float, faded: bool, state: str,
                 weight: float, seq: int, render_time: float, age: float, capture_time: float) -> None:
        self._a, self._b, self._at, self._faded = a, b, at, faded
        self.state, self.weight, self.seq, self.render_time, self.age = state, weight, seq, render_time, age
        self.capture_time = capture_time
        self._shown: Shown | None = None

    def shown(self) -> Shown:
        if self._shown is None:
            a, b = self._a, self._b
            pose, app = (a.pose, a.appearance) if b is None else interpolate(a, b, self._at)
            if self._faded:
                app = app * self.weight
            self._shown = Shown(pose, app, self.state, self.weight, self.seq, self.render_time, self.age,
                                self.capture_time)
        return self._shown

    @property
    def pose(self) -> np.ndarray:
        return self.shown().pose

    @property
    def appearance(self) -> np.ndarray:
        return self.shown().appearance


def plan(frames: Sequence[Frame], t: float, config: PlayoutConfig,
         times: Sequence[float] | None = None) -> Plan | None:
    """``render``'s answer before the arithmetic: which frames, state, weight and seq to show at
    sender time ``t`` (None when there are no frames); ``times``: the frames' capture times, when
    the caller keeps them."""
    if not frames:
        return None
    newest = frames[-1]
    age = t - newest.capture_time
    if t <= frames[0].capture_time:
        first = frames[0]
        return Plan(first, None, t, False, "held", 1.0, first.seq, t, age, first.capture_time)
    if age <= 0:
        if times is None:
            times = [f.capture_time for f in frames]
        i = bisect.bisect_right(times, t)
        a, b = frames[i - 1], frames[min(i, len(frames) - 1)]
        return Plan(a, b, t, False, "interpolated", 1.0, b.seq, t, age, b.capture_time)
    weight = fade_weight(age, config.max_extrapolation, config.fade)
    if len(frames) >= 2:
        # the line through the last two frames, at most max_extrapolation past the newest
        at = newest.capture_time + min(age, config.max_extrapolation)
        a, b, state = frames[-2], newest, "extrapolated"
    else:
        a, b, at, state = newest, None, t, "held"
    return Plan(a, b, at, True, "stale" if weight < 1.0 else state, weight, newest.seq, t, age,
                newest.capture_time)


def render(frames: Sequence[Frame], t: float, config: PlayoutConfig) -> Shown | None:
    """The pose and C_G to show at sender time ``t`` from ``frames`` sorted by capture time;
    None when there are no frames."""
    p = plan(frames, t, config)
    return None if p is None else p.shown()


class PlayerBuffer:
    """The frames of one player between arrival and display."""

    def __init__(self, config: PlayoutConfig = PlayoutConfig()) -> None:
        self.config = config
        self._frames: list[Frame] = []          # sorted by seq (and so by capture time)
        self._times: list[float] = []           # their capture times, and their seqs: bisected
        self._seqs: list[int] = []              # without a list made on every look
        self._floor = -1                         # newest seq already played past and dropped
        self._newest_time = -np.inf
        self._max_seq = -1
        self._seen: deque[int] = deque(maxlen=4 * config.capacity)
        self._seen_set: set[int] = set()
        self._delays: deque[float] = deque(maxlen=config.offset_window)
        self._offset: float | None = None        # min(_delays), kept as frames come
        self.counts: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self.jitter = JitterDelay(config)
        self.late = 0        # frames that arrived after the render time had passed them
        self.timed = 0       # frames whose lateness was judged

    @property
    def delay(self) -> float:
        """The playout delay (s) in use: the configured one, or the adaptive estimate."""
        return self.jitter.delay

    @property
    def offset(self) -> float | None:
        """Estimated receiver clock minus sender clock (s), None before the first frame."""
        return self._offset

    def render_time(self, now: float) -> float | None:
        """Sender-clock time to show at receiver time ``now``."""
        offset = self._offset
        return None if offset is None else now - offset - self.jitter.delay

    def next_due(self, now: float) -> float | None:
        """Receiver time at which the next frame after the render time at ``now`` becomes due
        (the render time reaches its capture time); None when no such frame is waiting."""
        return self._due(now, 0)

    def next_change(self, now: float) -> float | None:
        """Receiver time at which what is shown at ``now`` moves on to another frame: the render
        time passes the frame it is heading to, and a later frame is waiting (the frame at the
        end of the buffer coming due changes only the state, interpolated to extrapolated, whose
        redraws the renderer schedules itself); None when no later frame is waiting."""
        return self._due(now, 1)

    def _due(self, now: float, waiting: int) -> float | None:
        """Receiver time at which the render time at ``now`` reaches the next frame, when at least
        ``waiting`` frames wait behind that one (else None)."""
        t = self.render_time(now)
        if t is None:
            return None
        times = self._times
        i = bisect.bisect_right(times, t)
        if i + waiting >= len(times):
            return None
        return times[i] + self._offset + self.jitter.delay

    def _remember(self, seq: int) -> None:
        if len(self._seen) == self._seen.maxlen:
            self._seen_set.discard(self._seen[0])
        self._seen.append(seq)
        self._seen_set.add(seq)

    def _drop(self, n: int) -> None:
        """Drop the ``n`` oldest frames (played past, or beyond the capacity)."""
        if n > 0:
            self._floor = max(self._floor, self._seqs[n - 1])
            del self._frames[:n], self._times[:n], self._seqs[:n]

    def _reset(self) -> None:
        self._frames.clear()
        self._times.clear()
        self._seqs.clear()
        self._floor = -1
        self._seen.clear()
        self._seen_set.clear()
        self._delays.clear()
        self._offset = None
        self.jitter.reset()
        self._newest_time = -np.inf
        self._max_seq = -1

    def push(self, frame: Frame, arrival: float) -> str:
        """Take one frame that arrived at receiver time ``arrival``; returns its outcome (OUTCOMES)."""
        outcome = self._push(frame, arrival)
        self.counts["stale_arrival" if outcome == "stale" else outcome] += 1
        return outcome

    def _push(self, frame: Frame, arrival: float) -> str:
        newer = frame.capture_time > self._newest_time
        if frame.seq < self._max_seq and newer:
            # a lower seq with a newer capture time: the sender restarted its count
            self._reset()
            self.counts["restart"] += 1
        elif frame.seq in self._seen_set:
            return "duplicate"
        elif frame.seq <= self._floor:
            return "old"
        self._max_seq = max(self._max_seq, frame.seq)
        self._remember(frame.seq)
        transit = arrival - frame.capture_time
        delays = self._delays
        if self._offset is None or len(delays) == delays.maxlen and delays[0] == self._offset:
            delays.append(transit)
            self._offset = min(delays)     # the smallest left the window: look again
        else:
            delays.append(transit)
            self._offset = min(self._offset, transit)
        t = self.render_time(arrival)
        if t is not None and frame.capture_time > self._newest_time - 1e-9:
            self.timed += 1
            self.late += frame.capture_time < t
        self.jitter.observe(transit)
        if t is not None and frame.capture_time < t - self.config.staleness:
            return "stale"
        if frame.mode == "lost":
            self._newest_time = max(self._newest_time, frame.capture_time)
            return "lost"
        i = bisect.bisect_left(self._seqs, frame.seq)
        before = self._times[i - 1] if i > 0 else -np.inf
        after = self._times[i] if i < len(self._times) else np.inf
        if not before < frame.capture_time < after:
            return "disordered"
        self._frames.insert(i, frame)
        self._times.insert(i, frame.capture_time)
        self._seqs.insert(i, frame.seq)
        self._newest_time = max(self._newest_time, frame.capture_time)
        self._drop(len(self._frames) - self.config.capacity)
        return "accepted"

    def peek(self, now: float) -> Plan | None:
        """What to draw at receiver time ``now`` as a Plan (its pose and C_G worked out when
        asked for); None before any usable frame. Counts and drops frames as ``sample`` does."""
        t = self.render_time(now)
        if t is None or not self._frames:
            return None
        # frames wholly behind the render time are no longer needed: keep the last one at or before t
        keep_from = max(bisect.bisect_right(self._times, t) - 1, 0)
        if keep_from > 0 and len(self._frames) - keep_from < 2:
            keep_from = max(len(self._frames) - 2, 0)  # keep two for extrapolation
        self._drop(keep_from)
        shown = plan(self._frames, t, self.config, self._times)
        if shown is not None:
            self.counts[shown.state] += 1
        return shown

    def sample(self, now: float) -> Shown | None:
        """What to draw at receiver time ``now``; None before any usable frame."""
        shown = self.peek(now)
        return None if shown is None else shown.shown()


class Playout:
    """The playout buffers of every player in a session."""

    def __init__(self, config: PlayoutConfig = PlayoutConfig()) -> None:
        self.config = config
        self._players: dict[str, PlayerBuffer] = {}
        self._retired: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self.despawned = 0

    @property
    def players(self) -> list[str]:
        return sorted(self._players)

    def add(self, player: str) -> None:
        """Make the player's buffer now (it joined), not on its first frame's arrival."""
        if player not in self._players:
            self._players[player] = PlayerBuffer(self.config)

    def push(self, player: str, frame: Frame, arrival: float) -> str:
        buffer = self._players.get(player)
        if buffer is None:
            buffer = self._players[player] = PlayerBuffer(self.config)
        return buffer.push(frame, arrival)

    def sample(self, now: float) -> dict[str, Shown]:
        """player -> what to draw at receiver time ``now`` (players with nothing to show left out)."""
        return {player: shown.shown() for player, shown in self.peek(now).items()}

    def peek(self, now: float) -> dict[str, Plan]:
        """As ``sample``, each player's answer a Plan whose pose and C_G are worked out when asked for."""
        shown = {}
        for player, buffer in self._players.items():
            s = buffer.peek(now)
            if s is not None:
                shown[player] = s
        return shown

    def next_due(self, now: float) -> float | None:
        """The earliest receiver time at which some player's next frame becomes due, or None."""
        return min((d for b in self._players.values() if (d := b.next_due(now)) is not None), default=None)

    def next_change(self, now: float) -> float | None:
        """The earliest receiver time at which some player's picture moves on to another frame
        (``PlayerBuffer.next_change``), or None."""
        return min((d for b in self._players.values() if (d := b.next_change(now)) is not None),
                   default=None)

    def delay_of(self, player: str) -> float:
        """The player's playout delay now (s); the configured one for an unknown player."""
        buffer = self._players.get(player)
        return buffer.delay if buffer is not None else self.config.delay

    def delays(self) -> dict[str, dict[str, float]]:
        """player -> {"delay_ms", "jitter_ms", "late_share", "stalls"}: its playout delay now, the
        RFC 3550 jitter estimate, the share of its frames that arrived after their time and the
        frames later than the delay's ceiling."""
        return {p: {"delay_ms": 1000.0 * b.delay, "jitter_ms": 1000.0 * b.jitter.jitter,
                    "late_share": b.late / b.timed if b.timed else 0.0, "stalls": b.jitter.stalls}
                for p, b in sorted(self._players.items())}

    def despawn(self, player: str) -> bool:
        """Forget a player (its liveliness token went); True if it was there."""
        buffer = self._players.pop(player, None)
        if buffer is None:
            return False
        for k, v in buffer.counts.items():
            self._retired[k] += v
        self.despawned += 1
        return True

    def counts(self) -> dict[str, int]:
        """Outcome and state counters summed over every player, those that left included."""
        total = dict(self._retired)
        for buffer in self._players.values():
            for k, v in buffer.counts.items():
                total[k] += v
        return total
