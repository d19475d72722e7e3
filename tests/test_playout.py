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
