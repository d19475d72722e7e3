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
