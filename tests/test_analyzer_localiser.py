"""The analyzer with a real-face localiser: a lost track is fitted again from the localiser's landmarks
(the tracker's generic_init "landmarks"), through the service and its loop, with a counting stand-in."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from facecast.capture.sources import Capture
from facecast.errors import UsageError
from facecast.fit.tracker import TrackSettings
from facecast.locate.base import Face, points_box
from services.analyzer.loop import run_loop
from services.analyzer.main import DEFAULT_LOCALISER, analyzer_localiser
from services.analyzer.service import AnalyzerService


class CountingLocaliser:
    """Finds, in each image it was told about, the face at the given points (shifted by ``shift`` pixels)
    and counts its calls."""

    name = "counting"

    def __init__(self, captures, shift=(0.0, 0.0)):
        self.calls = 0
        self.points = {hashlib.sha1(np.ascontiguousarray(im).tobytes()).hexdigest():
                       np.asarray(pts, dtype=np.float64) + np.asarray(shift)
                       for cap in captures for im, pts in zip(cap.images, cap.truth_landmarks2d, strict=True)}

    def locate(self, image):
        self.calls += 1
        pts = self.points.get(hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest())
        return [] if pts is None else [Face(box=points_box(pts), points=pts, score=1.0, backend=self.name)]


class Handle:
    def close(self) -> None:
        pass


class MemoryBus:
    """What the service needs of a bus, in memory: served values, tokens and the puts."""

    def __init__(self):
        self.puts = []

    def serve(self, key, payload):
        return Handle()

    def declare_token(self, key):
        return Handle()

    def put(self, key, payload):
        self.puts.append((key, payload))


@pytest.fixture(scope="module")
def frames(small_enrolment):
    """Three synthetic stereo frames of the enrolled gamer (StereoCaptures, with the ground truth)."""
    from enroll.enrolment import stereo_cameras
    from enroll.gamer import imitate, synthetic_capture

    head, style = small_enrolment.gamer
    rng = np.random.default_rng(11)
    cameras = stereo_cameras()
    w = small_enrolment.keys.weights
    return [synthetic_capture(head, imitate(style, w[i], rng), cameras, rng) for i in (0, 2, 4)]


def _captures(frames):
    return [Capture(images=tuple(f.images), capture_time=float(i), index=i) for i, f in enumerate(frames)]


def _service(small_enrolment, frames, localiser, lost_error):
    track = TrackSettings(budget_warps=40, pop_size=10, generic_budget=200, lost_error=lost_error)
    return AnalyzerService(MemoryBus(), "lobby", "gamer1", small_enrolment.profile, frames[0].cameras,
                           np.random.default_rng(3), track_settings=track, localiser=localiser)


def test_a_lost_track_restarts_from_the_localiser(small_enrolment, frames):
    n_cam = len(frames[0].cameras)
    spy = CountingLocaliser(frames)
    service = _service(small_enrolment, frames, spy, lost_error=-1.0)  # every tracked frame is lost
    assert service.track_settings.generic_init == "landmarks"
    stats = run_loop(_captures(frames), service.step, service.send)
    # The first frame (no prior) and each lost one: the localiser in every camera.
    assert spy.calls == len(frames) * n_cam
    assert stats.frames == len(frames) and len(service.bus.puts) == len(frames)
    assert 0 <= stats.reinitialised <= len(frames) - 1
    # A track that is never lost asks the localiser only for the first frame.
    steady = CountingLocaliser(frames)
    run_loop(_captures(frames), _service(small_enrolment, frames, steady, lost_error=1e9).step,
             lambda *a: None)
    assert steady.calls == n_cam


def test_the_restart_follows_the_localisers_landmarks(small_enrolment, frames):
    """With a short search the re-started fit stays near its start: landmarks shifted 12 px to the right
    move the fit to the right (about half-way: the image pulls it back; the true landmarks give ~0)."""
    first = _captures(frames)[:1]
    dx = {}
    for shift in (0.0, 12.0):
        service = _service(small_enrolment, frames, CountingLocaliser(frames, (shift, 0.0)), lost_error=-1.0)
        res = service.step(first[0], None)
        dx[shift] = float(np.mean(np.asarray(res.landmarks)[..., 0] - frames[0].truth_landmarks2d[..., 0]))
    assert dx[12.0] - dx[0.0] > 3.0 and abs(dx[0.0]) < 1.5, dx


def test_without_a_localiser_the_restart_is_coarse(small_enrolment, frames):
    service = _service(small_enrolment, frames, None, lost_error=-1.0)
    assert service.track_settings.generic_init == "coarse"
    res = service.step(_captures(frames)[0], None)
    assert np.isfinite(res.error)


def test_the_localiser_flag():
    from facecast.cli import main

    assert analyzer_localiser("none") is None and analyzer_localiser("NONE") is None
    default = analyzer_localiser(None)  # the default backend where installed, else the coarse start
    assert default is None or default.name == DEFAULT_LOCALISER
    with pytest.raises(UsageError, match="nosuch"):
        analyzer_localiser("nosuch")
    # Refused before a profile is read or the bus is opened.
    assert main(["analyzer", "--player", "p1", "--synthetic", "--localiser", "nosuch"]) != 0


def test_the_budget_setting_reaches_the_tracker(small_enrolment, frames):
    from facecast.cli import main
    from services.analyzer.service import TrackerSettings

    cameras = frames[0].cameras
    plain = AnalyzerService(MemoryBus(), "lobby", "gamer1", small_enrolment.profile, cameras,
                            np.random.default_rng(3))
    assert plain.track_settings.budget_warps == TrackSettings().budget_warps
    track = TrackSettings(budget_warps=400, pop_size=10, generic_budget=200, lost_error=10.0)
    smaller = AnalyzerService(MemoryBus(), "lobby", "gamer1", small_enrolment.profile, cameras,
                              np.random.default_rng(3), settings=TrackerSettings(budget_warps=40),
                              track_settings=track)
    assert smaller.track_settings.budget_warps == 40 and smaller.track_settings.pop_size == 10
    capture = _captures(frames)[0]
    prior = smaller.step(capture, None)
    assert smaller.step(capture, prior).warps <= 40 + track.pop_size
    assert main(["analyzer", "--player", "p1", "--synthetic", "--budget", "0"]) != 0


def test_warming_up_leaves_the_streams_fits_as_they_were(small_enrolment, frames):
    """A service warmed up on a frame fits the stream exactly as one that never was: the warm-up
    draws from its own generator and is not counted (the localiser checks keep their rhythm)."""
    captures = _captures(frames)
    results = []
    for warm in (False, True):
        service = _service(small_enrolment, frames, CountingLocaliser(frames), lost_error=10.0)
        if warm:
            assert service.warm(captures[2]) > 0.0
        prior, fitted = None, []
        for capture in captures:
            prior = service.step(capture, prior)
            fitted.append(np.concatenate([prior.C, prior.P]))
        results.append((np.array(fitted), service.frames_tracked))
    assert np.array_equal(results[0][0], results[1][0]) and results[0][1] == results[1][1] == 3


def test_the_service_through_the_loop_publishes_no_late_restart(small_enrolment, frames):
    """Real fits on a camera clock passed in: the first frame's fit from scratch is charged 0.7 s,
    a tracked one 20 ms. The first frame is not published; the first Frame on the bus is the newer
    frame fitted from it, stamped with that frame's time."""
    from protocol.codec import decode_frame

    service = _service(small_enrolment, frames, CountingLocaliser(frames), lost_error=10.0)
    clock = [0.0]
    captures = [Capture(images=tuple(frames[min(i // 10, 2)].images), capture_time=i / 25.0,
                        index=i) for i in range(0, 60, 20)]

    def live():  # a live camera: the newest frame at the time it is asked for, never an old one
        for c in captures:
            clock[0] = max(clock[0], c.capture_time)
            yield c

    def step(capture, prior):
        result = service.step(capture, prior)
        clock[0] += 0.7 if prior is None else 0.02
        return result

    stats = run_loop(live(), step, service.send, restart_max_age=0.1, clock=lambda: clock[0])
    assert stats.withheld == 1 and stats.frames == 2 == len(service.bus.puts)
    stamps = [decode_frame(payload, service.ranges).capture_time for _, payload in service.bus.puts]
    assert stamps == [0.8, 1.6]


def test_the_service_follows_turned_faces_unless_asked_for_the_papers_tracker(small_enrolment, frames):
    import argparse

    from facecast.fit.fitter import FitResult
    from facecast.fit.tracker import follow_settings
    from services.analyzer.main import analyzer, tracker_settings
    from services.analyzer.service import TrackerSettings

    cameras = frames[0].cameras
    spy = CountingLocaliser(frames)

    def service(**kw):
        return AnalyzerService(MemoryBus(), "lobby", "gamer1", small_enrolment.profile, cameras,
                               np.random.default_rng(3), settings=TrackerSettings(**kw), localiser=spy)

    follow, paper = service(), service(paper_tracker=True)
    assert follow.track_settings == follow_settings(TrackSettings(), landmarks=True)
    assert (follow.track_settings.pick, follow.track_settings.two_camera_deg) == ("landmarks", 90.0)
    assert paper.track_settings == TrackSettings(generic_init="landmarks")  # the paper's, from landmarks
    plain = AnalyzerService(MemoryBus(), "lobby", "gamer1", small_enrolment.profile, cameras,
                            np.random.default_rng(3), localiser=None)
    assert plain.track_settings == follow_settings(TrackSettings(), landmarks=False)
    assert plain.track_settings.pick == "error" and plain.track_settings.generic_init == "coarse"
    # A lost result: the follow path tracks on from it, the paper's fits the next frame from scratch.
    n = len(cameras)
    lost = FitResult(C=np.zeros(small_enrolment.profile.gamer_model.n_params), P=np.zeros(6),
                     landmarks=np.zeros((n, 68, 2)), visible=np.ones((n, 68), bool), errors=np.full(n, 2.0),
                     mode="moaam", region="R1", cameras_used=tuple(range(n)), warps=0, generations=0,
                     seconds=0.0)
    assert follow.next_prior(lost) is lost and paper.next_prior(lost) is None
    assert follow.frame(0, _captures(frames)[0], lost).mode == "lost"  # still published as lost
    parser = argparse.ArgumentParser()
    analyzer(parser)
    base = ["--player", "p1", "--synthetic"]
    assert tracker_settings(parser.parse_args(base + ["--paper-tracker"])).paper_tracker
    assert not tracker_settings(parser.parse_args(base)).paper_tracker
