"""Playout buffer: hand-made frame sequences with loss, reordering, duplicates, stalls, restarts."""

import numpy as np
import pytest

from protocol.messages import Frame
from services.renderer.playout import PlayerBuffer, Playout, PlayoutConfig, fade_weight, interpolate

DT = 0.02          # 50 Hz sender
OFFSET = 100.0     # receiver clock minus sender clock
LATENCY = 0.005    # one-way delay
CFG = PlayoutConfig(delay=0.05, max_extrapolation=0.1, fade=0.2, staleness=0.5)


def frame(seq, t=None, mode="moaam"):
    """Pose and C_G are linear in time, so the exact value at any time is known."""
    t = seq * DT if t is None else t
    return Frame(seq=seq, capture_time=t, pose=np.array([t, -t, 0, 2 * t, 0, 1]),
                 appearance=np.array([t, 1 + t, -3 * t]), fit_error=0.1, mode=mode)


def truth(t):
    return np.array([t, -t, 0, 2 * t, 0, 1]), np.array([t, 1 + t, -3 * t])


def feed(buffer, seqs, jitter=None):
    outcomes = []
    for i, s in enumerate(seqs):
        extra = 0.0 if jitter is None else jitter[i]
        outcomes.append(buffer.push(frame(s), s * DT + OFFSET + LATENCY + extra))
    return outcomes


def test_interpolation_between_frames_is_exact_for_linear_motion():
    buffer = PlayerBuffer(CFG)
    feed(buffer, range(10))
    assert buffer.offset == pytest.approx(OFFSET + LATENCY)
    for now in np.linspace(0.12, 0.2, 9) + OFFSET:
        shown = buffer.sample(now)
        t = now - OFFSET - LATENCY - CFG.delay
        assert shown.state == "interpolated" and shown.weight == 1.0
        assert shown.render_time == pytest.approx(t)
        assert np.allclose(shown.pose, truth(t)[0]) and np.allclose(shown.appearance, truth(t)[1])
    assert buffer.counts["interpolated"] == 9 and buffer.counts["accepted"] == 10


def test_loss_is_bridged_by_interpolation():
    buffer = PlayerBuffer(CFG)
    feed(buffer, [0, 1, 2, 6, 7, 8, 9, 10])  # 3, 4, 5 lost
    now = 0.09 + OFFSET + LATENCY + CFG.delay  # render time 0.09, inside the gap
    shown = buffer.sample(now)
    assert shown.state == "interpolated"
    assert np.allclose(shown.appearance, truth(0.09)[1])


def test_reordered_frames_are_inserted_and_duplicates_and_old_dropped():
    buffer = PlayerBuffer(CFG)
    outcomes = feed(buffer, [0, 3, 2, 4, 4, 6, 5, 3])  # 1 is late
    assert outcomes == ["accepted", "accepted", "accepted", "accepted", "duplicate", "accepted",
                        "accepted", "duplicate"]
    shown = buffer.sample(0.09 + OFFSET + LATENCY + CFG.delay)  # between 4 and 5, reordered ones
    assert shown.state == "interpolated" and np.allclose(shown.appearance, truth(0.09)[1])
    assert feed(buffer, [1, 2]) == ["old", "duplicate"]  # 1 comes after its time was played past
    counts = buffer.counts
    assert (counts["accepted"], counts["duplicate"], counts["old"]) == (6, 3, 1)


def test_late_frames_beyond_staleness_are_dropped():
    buffer = PlayerBuffer(CFG)
    feed(buffer, range(5))
    # seq 5 arrives 0.7 s late: older than render time - staleness
    assert buffer.push(frame(5), 5 * DT + OFFSET + LATENCY + 0.7) == "stale"
    assert feed(buffer, [6]) == ["accepted"]


def test_extrapolation_is_linear_and_bounded_then_fades_to_neutral():
    buffer = PlayerBuffer(CFG)
    feed(buffer, range(10))  # newest capture 0.18
    base = OFFSET + LATENCY + CFG.delay
    shown = buffer.sample(0.18 + 0.05 + base)
    assert shown.state == "extrapolated" and shown.weight == 1.0
    assert np.allclose(shown.appearance, truth(0.23)[1])  # linear motion is extrapolated exactly
    capped = buffer.sample(0.18 + 0.1 + base)
    assert capped.state == "extrapolated" and np.allclose(capped.pose, truth(0.28)[0])
    fading = buffer.sample(0.18 + 0.2 + base)  # halfway through the fade
    assert fading.state == "stale" and fading.weight == pytest.approx(0.5)
    assert np.allclose(fading.pose, truth(0.28)[0])  # the pose holds where extrapolation stopped
    assert np.allclose(fading.appearance, 0.5 * truth(0.28)[1])
    gone = buffer.sample(0.18 + 1.0 + base)
    assert gone.state == "stale" and gone.weight == 0.0 and np.allclose(gone.appearance, 0)
    # the stream comes back: interpolation again
    feed(buffer, range(60, 70))
    back = buffer.sample(1.3 + base)
    assert back.state == "interpolated" and np.allclose(back.appearance, truth(1.3)[1])
    assert buffer.counts["extrapolated"] == 2 and buffer.counts["stale"] == 2


def test_jitter_against_a_plain_reference():
    """Under random jitter, every shown value equals the truth (motion is linear) whenever the
    state is interpolated or extrapolated, and the offset estimate is the fastest path."""
    rng = np.random.default_rng(0)
    buffer = PlayerBuffer(CFG)
    seqs = np.arange(200)
    jitter = rng.exponential(0.01, seqs.size)
    arrivals = seqs * DT + OFFSET + LATENCY + jitter
    order = np.argsort(arrivals, kind="stable")  # jitter reorders some frames
    shown_states = []
    k = 0
    for now in np.arange(arrivals.min(), arrivals.max() + 0.01, 0.007):
        while k < order.size and arrivals[order[k]] <= now:
            buffer.push(frame(int(seqs[order[k]])), float(arrivals[order[k]]))
            k += 1
        shown = buffer.sample(now)
        if shown is None:
            continue
        shown_states.append(shown.state)
        if shown.state in ("interpolated", "extrapolated"):
            assert np.allclose(shown.appearance, truth(shown.render_time)[1], atol=1e-9)
    assert buffer.offset == pytest.approx(OFFSET + LATENCY + jitter.min())
    assert shown_states.count("interpolated") > 0.9 * len(shown_states)
    assert buffer.counts["accepted"] == 200


def test_lost_mode_frames_are_not_shown_and_lead_to_fade():
    buffer = PlayerBuffer(CFG)
    feed(buffer, range(5))
    for s in range(5, 40):
        assert buffer.push(frame(s, mode="lost"), s * DT + OFFSET + LATENCY) == "lost"
    shown = buffer.sample(39 * DT + OFFSET + LATENCY + CFG.delay)
    assert shown.state == "stale" and shown.weight == 0.0 and shown.seq == 4


def test_sender_restart_resets_the_buffer():
    buffer = PlayerBuffer(CFG)
    feed(buffer, range(100, 110))
    restarted = frame(0, t=110 * DT + 0.5)
    assert buffer.push(restarted, restarted.capture_time + OFFSET + LATENCY) == "accepted"
    assert buffer.counts["restart"] == 1
    assert buffer.push(frame(1, t=restarted.capture_time + DT),
                       restarted.capture_time + DT + OFFSET + LATENCY) == "accepted"


def test_playout_per_player_and_despawn():
    playout = Playout(CFG)
    for s in range(10):
        playout.push("alice", frame(s), s * DT + OFFSET + LATENCY)
        playout.push("bob", frame(s), s * DT + OFFSET + LATENCY + 0.003)
    shown = playout.sample(0.15 + OFFSET)
    assert set(shown) == {"alice", "bob"}
    assert np.allclose(shown["alice"].appearance, truth(shown["alice"].render_time)[1])
    assert playout.counts()["accepted"] == 20
    assert playout.despawn("bob") and not playout.despawn("bob")
    assert playout.players == ["alice"] and set(playout.sample(0.16 + OFFSET)) == {"alice"}


def test_helpers_and_config():
    a, b = frame(0), frame(1)
    pose, app = interpolate(a, b, DT / 4)
    assert np.allclose(app, truth(DT / 4)[1])
    assert fade_weight(0.05, 0.1, 0.2) == 1.0 and fade_weight(0.4, 0.1, 0.2) == 0.0
    assert PlayerBuffer(CFG).sample(0.0) is None
    with pytest.raises(ValueError):
        PlayoutConfig(fade=0)
    with pytest.raises(ValueError):
        PlayoutConfig(capacity=1)


# --- adaptive playout delay ------------------------------------------------------------------------

ADAPTIVE = PlayoutConfig(delay=0.05, adaptive=True, delay_floor=0.002, delay_ceiling=0.25)


def run_arrivals(buffer, jitter, start=0):
    """Push frames start.. with transit LATENCY + jitter[i] (s); returns the delay after each."""
    delays = []
    for i, extra in enumerate(jitter):
        s = start + i
        buffer.push(frame(s), s * DT + OFFSET + LATENCY + float(extra))
        delays.append(buffer.delay)
    return np.array(delays)


def test_adaptive_delay_converges_to_the_jitter_quantile():
    """Exponential jitter of mean 10 ms: its 99 % quantile is 46 ms; the delay settles near it and
    about 1 % of the frames that follow arrive after their time."""
    rng = np.random.default_rng(1)
    buffer = PlayerBuffer(ADAPTIVE)
    jitter = rng.exponential(0.01, 3000)
    delays = run_arrivals(buffer, jitter)
    settled = delays[1000:]
    assert 0.046 - 0.015 < np.median(settled) < 0.046 + 0.015, np.median(settled)
    late_before = buffer.late, buffer.timed
    more = rng.exponential(0.01, 2000)
    run_arrivals(buffer, more, start=3000)
    late = (buffer.late - late_before[0]) / (buffer.timed - late_before[1])
    assert 0.002 <= late <= 0.03, late
    # RFC 3550's estimate of E|D| for exponential jitter of mean m is m
    assert buffer.jitter.jitter == pytest.approx(0.01, rel=0.35)


def test_adaptive_delay_shrinks_to_the_floor_on_a_clean_link_and_rises_at_once():
    rng = np.random.default_rng(2)
    buffer = PlayerBuffer(ADAPTIVE)
    delays = run_arrivals(buffer, rng.uniform(0, 0.0002, 400))
    assert delays[5] == pytest.approx(0.05)  # not adapted before the warm-up
    assert delays[-1] == pytest.approx(ADAPTIVE.delay_floor, abs=1e-4)
    # uniform jitter over 20 ms arrives: the delay covers it within a few frames of the first
    jumpy = rng.uniform(0, 0.02, 400)
    delays = run_arrivals(buffer, jumpy, start=400)
    assert delays[-1] > 0.018 and delays[-1] <= 0.02 + ADAPTIVE.margin + 1e-9
    assert buffer.jitter.jitter == pytest.approx(0.02 / 3, rel=0.3)  # E|D| of two uniforms is J/3
    # stalls (frames later than the ceiling: late whatever the delay) do not pin the delay at the
    # ceiling: every 25th frame 1-2 s late among frames jittering over 20 ms leaves it at 20 ms
    stalled = rng.uniform(0, 0.02, 500)
    stalled[::25] = rng.uniform(1.0, 2.0, 20)
    delays = run_arrivals(buffer, stalled, start=800)
    assert buffer.jitter.stalls == 20
    assert 0.018 < delays[-1] <= 0.02 + ADAPTIVE.margin + 1e-9
    # a link that stalls all the time still never takes the delay past its ceiling
    delays = run_arrivals(buffer, rng.uniform(0, 2.0, 300), start=1300)
    assert delays.max() <= ADAPTIVE.delay_ceiling and delays[-1] > 0.1


def test_fixed_delay_stays_fixed_and_next_due_follows_it():
    buffer = PlayerBuffer(CFG)
    run_arrivals(buffer, np.random.default_rng(3).exponential(0.01, 100))
    assert buffer.delay == CFG.delay
    buffer = PlayerBuffer(CFG)
    feed(buffer, range(10))
    now = 0.105 + OFFSET + LATENCY + CFG.delay  # render time between frames 5 and 6
    assert buffer.next_due(now) == pytest.approx(0.12 + OFFSET + LATENCY + CFG.delay)
    assert buffer.next_due(now + 1.0) is None  # past the newest frame: nothing becomes due
    playout = Playout(ADAPTIVE)
    for s in range(20):
        playout.push("a", frame(s), s * DT + OFFSET + LATENCY)
        playout.push("b", frame(s), s * DT + OFFSET + LATENCY + (0.1 if s == 15 else 0.0))
    delays = playout.delays()
    assert set(delays) == {"a", "b"} and delays["a"]["late_share"] == 0.0
    assert delays["b"]["late_share"] > 0 and delays["b"]["delay_ms"] > delays["a"]["delay_ms"]
    assert playout.next_due(19 * DT + OFFSET + LATENCY) is not None


def test_adaptive_delay_equals_the_quantile_of_the_window_recomputed_each_frame():
    """The delay kept from a sorted window equals the plain one: every frame, the (1 - late_target)
    quantile of the excess transit over the last jitter_window frames, through the same rise and
    shrink; also after the window has slid and after a reset."""
    from services.renderer.playout import JitterDelay, sorted_quantile

    cfg = PlayoutConfig(delay=0.02, adaptive=True, jitter_window=50, warmup=5)
    rng = np.random.default_rng(7)
    transits = 0.003 + rng.exponential(0.008, 400) + np.repeat(rng.normal(0, 0.002, 8), 50)
    transits[rng.choice(400, 12, replace=False)] += 0.5  # stalls: beyond the ceiling, not counted
    kept = JitterDelay(cfg)
    want, window = cfg.delay, []
    for i, transit in enumerate(transits):
        if i == 250:
            kept.reset()
            window = []
        window = (window + [transit])[-cfg.jitter_window:]
        got = kept.observe(transit)
        if len(window) >= cfg.warmup:
            excess = np.asarray(window) - min(window)
            excess = excess[excess <= cfg.delay_ceiling]
            target = float(np.quantile(excess, 1 - cfg.late_target)) + cfg.margin
            target = min(max(target, cfg.delay_floor), cfg.delay_ceiling)
            want = target if target >= want else want + cfg.shrink * (target - want)
        assert got == pytest.approx(want, abs=1e-12), i
    values = sorted(rng.normal(size=11))
    for q in (0.0, 0.37, 0.99, 1.0):
        assert sorted_quantile(values, q) == pytest.approx(float(np.quantile(values, q)))
        assert sorted_quantile(values, q, 7) == pytest.approx(float(np.quantile(values[:7], q)))


def _eager_render(frames, t, cfg):
    """The pose and C_G worked out in full on every look (as the buffer did before plans)."""
    newest = frames[-1]
    age = t - newest.capture_time
    if t <= frames[0].capture_time:
        return frames[0].pose, frames[0].appearance, "held", 1.0, frames[0].seq
    if age <= 0:
        i = next(k for k, f in enumerate(frames) if f.capture_time > t)
        pose, app = interpolate(frames[i - 1], frames[i], t)
        return pose, app, "interpolated", 1.0, frames[i].seq
    weight = float(np.clip(1.0 - (age - cfg.max_extrapolation) / cfg.fade, 0.0, 1.0))
    if len(frames) >= 2:
        pose, app = interpolate(frames[-2], newest, newest.capture_time + min(age, cfg.max_extrapolation))
        state = "extrapolated"
    else:
        pose, app, state = newest.pose, newest.appearance, "held"
    return pose, app * weight, "stale" if weight < 1.0 else state, weight, newest.seq


def test_a_plan_is_the_eager_answer_value_for_value_and_is_worked_out_only_when_asked():
    """In every state (held before the first frame, interpolated, extrapolated, one frame
    held, fading, faded), ``peek``'s plan gives bit for bit what working the picture out in full
    gives, and the arithmetic is done only when its pose or C_G is asked for."""
    from services.renderer import playout as playout_module
    from services.renderer.playout import plan

    rng = np.random.default_rng(3)
    frames = [Frame(seq=s, capture_time=s * DT + rng.uniform(0, 0.004), pose=rng.normal(size=6),
                    appearance=rng.normal(size=5), fit_error=0.1) for s in range(6)]
    times = [f.capture_time for f in frames]
    looks = [-0.01, 0.0, 0.013, 0.05, 0.1, 0.1 + 1e-9, 0.16, 0.2, 0.27, 0.33, 0.5, 2.0]
    calls = []
    real = playout_module.interpolate
    try:
        playout_module.interpolate = lambda a, b, t: calls.append(t) or real(a, b, t)
        for kept in (frames, frames[-1:]):
            for t in looks:
                p = plan(kept, t, CFG, [f.capture_time for f in kept] if kept is frames else None)
                pose, app, state, weight, seq = _eager_render(kept, t, CFG)
                assert (p.state, p.weight, p.seq, p.render_time) == (state, weight, seq, t)
                before = len(calls)
                assert p.age == t - kept[-1].capture_time and len(calls) == before
                assert np.array_equal(p.pose, pose) and np.array_equal(p.appearance, app)
                assert np.array_equal(p.shown().appearance, app) and p.shown() is p.shown()
                assert len(calls) - before <= 1  # worked out once, then kept
    finally:
        playout_module.interpolate = real
    assert {plan(frames, t, CFG, times).state for t in looks} == {"held", "interpolated",
                                                                  "extrapolated", "stale"}
    assert plan([], 0.0, CFG) is None


def test_the_kept_offset_and_times_follow_the_window_and_the_frames():
    """The clock offset kept as frames arrive equals the minimum transit over the last
    ``offset_window`` frames, also when the smallest leaves the window (twice, one of them a
    tie) and after a sender restart; ``next_due`` equals a plain search of the kept frames."""
    cfg = PlayoutConfig(delay=0.01, offset_window=5, capacity=4, staleness=10.0)
    buffer = PlayerBuffer(cfg)
    transits = [0.02, 0.004, 0.01, 0.004, 0.03, 0.05, 0.05, 0.06, 0.07, 0.08, 0.02, 0.09]
    window = []
    for seq, transit in enumerate(transits):
        f = frame(seq)
        assert buffer.push(f, seq * DT + transit) == "accepted"
        window = (window + [seq * DT + transit - f.capture_time])[-cfg.offset_window:]
        assert buffer.offset == min(window), seq
        now = seq * DT + 0.005
        t = now - buffer.offset - buffer.delay
        ahead = [f.capture_time for f in buffer._frames if f.capture_time > t]
        want = ahead[0] + buffer.offset + buffer.delay if ahead else None
        assert buffer.next_due(now) == want
        assert len(buffer._frames) <= cfg.capacity
    assert buffer.push(frame(0, t=5.0), 5.0 + 0.5) == "accepted"   # a restart: a fresh window
    assert buffer.counts["restart"] == 1 and buffer.offset == 0.5
    assert buffer.sample(5.5 + 0.01).seq == 0


def test_next_change_is_when_the_picture_moves_on_to_another_frame():
    """``next_change`` is the due time of the frame the picture heads to while a later frame
    waits behind it (the seq shown then changes), and None while it heads to the newest frame
    (coming due changes only interpolated to extrapolated), where ``next_due`` still answers."""
    buffer = PlayerBuffer(CFG)
    feed(buffer, range(10))
    base = OFFSET + LATENCY + CFG.delay
    assert buffer.sample(0.105 + base).seq == 6
    assert buffer.next_change(0.105 + base) == pytest.approx(0.12 + base)  # 7..9 wait behind 6
    assert buffer.sample(0.17 + base).seq == 9
    assert buffer.next_change(0.17 + base) is None
    assert buffer.next_due(0.17 + base) == pytest.approx(0.18 + base)
    assert buffer.sample(0.181 + base).seq == 9  # past its due time: still frame 9
    one = PlayerBuffer(CFG)
    feed(one, [0])
    assert one.next_change(0.0) is None and one.next_due(-1.0 + base) == pytest.approx(base)
    playout = Playout(CFG)
    for s in range(3):
        playout.push("a", frame(s), s * DT + OFFSET + LATENCY)
        playout.push("b", frame(s), s * DT + OFFSET + LATENCY)
    playout.push("b", frame(3), 3 * DT + OFFSET + LATENCY)
    assert playout.next_change(0.025 + base) == pytest.approx(0.04 + base)  # b's frame 3 waits
    assert playout.next_change(0.045 + base) is None


def test_the_shown_capture_time_is_that_of_the_frame_shown_not_the_newest():
    """A picture interpolated towards frame b is as old as b, even when newer frames wait behind it."""
    buffer = PlayerBuffer(CFG)
    feed(buffer, range(10))  # newest frame 9 at 0.18; the delay of 50 ms renders 2.5 frames back
    now = 0.15 + OFFSET + LATENCY + CFG.delay
    shown = buffer.sample(now)
    assert shown.state == "interpolated" and shown.seq == 8  # between frames 7 and 8 (t = 0.15)
    assert shown.capture_time == pytest.approx(8 * DT)
    assert shown.render_time - shown.age == pytest.approx(9 * DT)  # the newest, which is not shown
    held = PlayerBuffer(CFG)
    feed(held, [3, 4])
    first = held.sample(0.01 + OFFSET)  # before the first frame: frame 3 is held
    assert first.state == "held" and first.capture_time == pytest.approx(3 * DT)
    stale = PlayerBuffer(CFG)
    feed(stale, [0, 1])
    late = stale.sample(1.0 + OFFSET)
    assert late.seq == 1 and late.capture_time == pytest.approx(DT)
