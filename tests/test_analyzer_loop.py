"""The analyzer loop with in-memory parts: tracking seeds from the previous result, lost resets."""

import threading
from dataclasses import dataclass, field

import numpy as np

from facecast.capture.sources import Capture
from services.analyzer.loop import run_loop


@dataclass(frozen=True)
class FakeResult:
    value: int
    mode: str


def _captures(n):
    return [Capture(images=(np.zeros((2, 2, 3), np.uint8),), capture_time=float(i), index=i)
            for i in range(n)]


def test_loop_seeds_with_prior_and_resets_when_lost():
    priors = []

    def step(capture, prior):
        priors.append(None if prior is None else prior.value)
        return FakeResult(capture.index, "lost" if capture.index == 2 else "moaam")

    sent = []
    stats = run_loop(_captures(5), step, lambda seq, cap, res: sent.append((seq, res.value)))
    assert priors == [None, 0, 1, None, 3]
    assert sent == [(i, i) for i in range(5)]
    assert stats.frames == 5 and stats.modes == {"moaam": 4, "lost": 1}
    assert len(stats.fit_ms) == len(stats.fit_cpu_ms) == 5


def test_loop_stops_on_event_and_max_frames():
    stop = threading.Event()
    sent = []

    def send(seq, cap, res):
        sent.append(seq)
        if seq == 1:
            stop.set()

    run_loop(_captures(10), lambda c, p: FakeResult(0, "moaam"), send, stop=stop)
    assert sent == [0, 1]
    stats = run_loop(_captures(10), lambda c, p: FakeResult(0, "moaam"), lambda *a: None,
                     max_frames=3)
    assert stats.frames == 3


@dataclass(frozen=True)
class FittedResult:
    """What the recorder reads of a fit."""

    landmarks: np.ndarray
    visible: np.ndarray
    mode: str = "moaam"
    region: str = "face"
    cameras_used: tuple = (0, 1)
    error: float = 0.3
    seconds: float = 0.01
    warps: int = 400
    C: np.ndarray = field(default_factory=lambda: np.zeros(3))
    P: np.ndarray = field(default_factory=lambda: np.zeros(6))


def _recorded(folder, after):
    import json

    import cv2

    from services.analyzer.main import Recorder

    rng = np.random.default_rng(5)
    recorder = Recorder(folder, 25.0, after=after)
    for seq in range(4):
        images = tuple(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(2))
        landmarks = rng.uniform(5, 40, (2, 68, 2))
        recorder(seq, Capture(images=images, capture_time=10.0 + seq, index=2 * seq),
                 FittedResult(landmarks=landmarks, visible=np.ones((2, 68), bool)))
        if after:  # the lines are written at once, the videos not yet
            assert len((folder / "analyzer.jsonl").read_text().splitlines()) == seq + 1
            assert not (folder / "views.mp4").exists()
    recorder.close()
    videos = {}
    for name in ("raw", "views"):
        cap = cv2.VideoCapture(str(folder / f"{name}.mp4"))
        frames = []
        while (got := cap.read())[0]:
            frames.append(got[1])
        cap.release()
        videos[name] = frames
    lines = [json.loads(line) for line in (folder / "analyzer.jsonl").read_text().splitlines()]
    return videos, lines


def test_a_recording_written_after_the_run_is_the_one_written_frame_by_frame(tmp_path):
    now, later = _recorded(tmp_path / "now", False), _recorded(tmp_path / "after", True)
    assert now[1] == later[1] and [e["index"] for e in now[1]] == [0, 2, 4, 6]
    for name in ("raw", "views"):
        assert len(now[0][name]) == len(later[0][name]) == 4
        for a, b in zip(now[0][name], later[0][name], strict=True):
            assert np.array_equal(a, b)


class LiveCamera:
    """A live camera on a fake clock: frame i is taken at i / fps; a reader that fell behind gets the
    newest frame (services.analyzer.synthetic.next_frame); each capture is stamped when it was taken."""

    def __init__(self, fps, n):
        self.fps, self.n, self.now = fps, n, 0.0

    def __call__(self):
        return self.now

    def __iter__(self):
        from services.analyzer.synthetic import next_frame

        i = 0
        while i < self.n:
            i, wait = next_frame(i, self.now, self.fps, self.n - 1)
            self.now += wait
            yield Capture(images=(np.zeros((2, 2, 3), np.uint8),), capture_time=i / self.fps, index=i)
            i += 1


@dataclass(frozen=True)
class Fit:
    index: int
    prior: int | None
    reinitialised: bool = False
    mode: str = "moaam"


def _stepper(camera, scratch_s=0.7, tracked_s=0.015, lose=()):
    """A step that takes scratch_s on the camera's clock without a prior and tracked_s with one; a
    tracked fit of a capture index in ``lose`` loses the face and is fitted again from scratch."""
    def step(capture, prior):
        if prior is None:
            camera.now += scratch_s
            return Fit(capture.index, None)
        camera.now += tracked_s
        if capture.index in lose:
            camera.now += scratch_s
            return Fit(capture.index, prior.index, reinitialised=True)
        return Fit(capture.index, prior.index)
    return step


def test_the_first_fit_seeds_the_newest_frame_instead_of_publishing_its_old_one():
    """The first frame's fit from scratch takes 0.7 s at 25 fps: its frame is 17 frames old when it
    ends. It is not published; it seeds the tracked fit of the newest frame, which is published
    at most two frame intervals plus a tracked fit after it was taken."""
    camera = LiveCamera(25.0, 60)
    sent = []

    def send(seq, capture, result):
        sent.append((seq, capture.index, camera.now - capture.capture_time, result.prior))

    stats = run_loop(camera, _stepper(camera), send, restart_max_age=0.1, clock=camera)
    seq, index, age, prior = sent[0]
    assert seq == 0 and index >= 17 and prior == 0  # tracked from the withheld fit of frame 0
    assert age <= 2 / 25.0 + 0.015
    assert stats.withheld == 1 and stats.withheld_age_ms[0] >= 700.0
    # the newest frame when the withheld fit ended was 20 ms old: skipped for the next, fresh one
    assert stats.skipped == 1 and index == 18 and stats.camera_wait_ms[1] <= 10.0
    assert stats.frames == len(sent) and sum(stats.modes.values()) == stats.frames
    assert len(stats.fit_ms) == stats.frames + stats.withheld  # every fit is in the fit figures
    assert max(a for _, _, a, _ in sent) <= 2 / 25.0 + 0.015  # no old frame published at all


def test_a_restart_mid_stream_publishes_no_frame_older_than_two_frames():
    camera = LiveCamera(25.0, 120)
    sent = []
    stats = run_loop(camera, _stepper(camera, lose={40, 80}),
                     lambda seq, c, r: sent.append((c.index, camera.now - c.capture_time, r)),
                     restart_max_age=0.1, clock=camera)
    assert stats.withheld == 3 and stats.reinitialised == 2  # the first frame and the two restarts
    assert max(age for _, age, _ in sent) <= 2 / 25.0 + 0.015
    restarted = [r.index for _, _, r in sent if r.reinitialised]
    assert restarted == []  # the late results seeded the next frames instead
    after = [(i, r.prior) for i, _, r in sent if r.prior in (40, 80)]
    assert len(after) == 2 and all(i > p + 15 for i, p in after)
    # the old way: the restarts' results are published, 0.7 s late
    camera = LiveCamera(25.0, 120)
    ages = []
    old = run_loop(camera, _stepper(camera, lose={40, 80}),
                   lambda seq, c, r: ages.append(camera.now - c.capture_time), clock=camera)
    assert old.withheld == 0 and sorted(ages)[-3] >= 0.7


def test_a_machine_too_slow_to_catch_up_still_publishes():
    """Every fit takes longer than the age limit and every tracked fit is lost: after two withheld
    results in a row the third is published, late."""
    camera = LiveCamera(25.0, 200)
    lose = set(range(200))
    sent = []
    stats = run_loop(camera, _stepper(camera, lose=lose), lambda seq, c, r: sent.append(c.index),
                     restart_max_age=0.1, max_withheld=2, clock=camera, max_frames=3)
    assert stats.frames == 3 and stats.withheld == 6


def test_withhold_is_only_for_late_fits_from_scratch():
    from services.analyzer.loop import withhold

    tracked, restarted = Fit(5, 4), Fit(5, 4, reinitialised=True)
    assert withhold(None, Fit(0, None), 0.2, 0.1, 0, 2)  # the first frame, late
    assert not withhold(None, Fit(0, None), 0.05, 0.1, 0, 2)  # the first frame, in time
    assert withhold(tracked, restarted, 0.2, 0.1, 1, 2)
    assert not withhold(tracked, restarted, 0.2, 0.1, 2, 2)  # two in a row already
    assert not withhold(tracked, tracked, 5.0, 0.1, 0, 2)  # a slow tracked fit is published
    assert not withhold(None, Fit(0, None), 5.0, None, 0, 2)  # switched off


def test_next_prior_decides_what_seeds_the_next_step():
    priors = []

    def step(capture, prior):
        priors.append(None if prior is None else prior.value)
        return FakeResult(capture.index, "moaam")

    # the service's next_prior says result 1 was lost; "lost" modes are then not the loop's to judge
    stats = run_loop(_captures(4), step, lambda *a: None,
                     next_prior=lambda res: None if res.value == 1 else res)
    assert priors == [None, 0, None, 2]
    assert stats.frames == 4
