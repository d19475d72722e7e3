"""`facecast analyzer`: the analyzer service's command line."""

from __future__ import annotations

import contextlib
import json
import logging
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from facecast.capture.sources import Capture, VideoFileSource, WebcamSource
from facecast.cliargs import add_connect_arguments, connect_endpoints, parse_camera_indices
from facecast.draw import draw_landmarks
from facecast.errors import UsageError
from services.stats import percentiles

from .loop import run_loop

log = logging.getLogger("facecast.analyzer")

# A lost track re-starts from this localiser's landmarks by default: on synthetic stereo frames of two
# gamers its re-start landmarks were about half as far from the truth as the coarse start's (and dlib's
# in between) in about the same time.
DEFAULT_LOCALISER = "mediapipe"
FITTED_RGB = (60, 255, 90)
HIDDEN_RGB = (255, 150, 40)


class Recorder:
    """Writes what the analyzer saw and fitted: ``raw.mp4`` (the cameras side by side),
    ``views.mp4`` (the same with the fitted landmarks) and ``analyzer.jsonl`` (one line per
    frame, with the ground truth when known). Video frame i is the frame of seq i.

    after: encode the videos when the recorder closes instead of frame by frame (the lines of
    ``analyzer.jsonl`` are still written at once): the frames wait in memory, so that a short
    run, such as the demo's, spends no time between two fits on video encoding."""

    def __init__(self, folder: Path, fps: float, after: bool = False):
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self.fps = fps
        self.after = after
        self._videos: dict[str, cv2.VideoWriter] = {}
        self._waiting: list[tuple[tuple[np.ndarray, ...], np.ndarray, np.ndarray]] = []
        self._log = (folder / "analyzer.jsonl").open("w", encoding="utf-8")

    def _write(self, name: str, rgb: np.ndarray) -> None:
        video = self._videos.get(name)
        if video is None:
            video = cv2.VideoWriter(str(self.folder / f"{name}.mp4"),
                                    cv2.VideoWriter_fourcc(*"mp4v"), self.fps,
                                    (rgb.shape[1], rgb.shape[0]))
            self._videos[name] = video
        video.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

    def _write_views(self, images, landmarks, visible) -> None:
        tiles = [draw_landmarks(im, landmarks[k], visible[k], color=FITTED_RGB,
                                hidden_color=HIDDEN_RGB, antialias=True)
                 for k, im in enumerate(images)]
        self._write("raw", np.hstack(images))
        self._write("views", np.hstack(tiles))

    def __call__(self, seq: int, capture: Capture, result) -> None:
        if self.after:
            self._waiting.append((capture.images, np.asarray(result.landmarks),
                                  np.asarray(result.visible)))
        else:
            self._write_views(capture.images, result.landmarks, result.visible)
        entry = {"seq": seq, "index": capture.index, "capture_time": capture.capture_time,
                 "mode": result.mode, "region": result.region,
                 "cameras_used": list(result.cameras_used),
                 "error": float(result.error), "seconds": float(result.seconds),
                 "warps": int(result.warps), "C": np.asarray(result.C).tolist(),
                 "P": np.asarray(result.P).tolist(),
                 "landmarks": np.asarray(result.landmarks).tolist()}
        for k, v in capture.truth.items():
            entry["truth_" + k] = np.asarray(v).tolist()
        self._log.write(json.dumps(entry) + "\n")
        self._log.flush()

    def close(self) -> None:
        for waiting in self._waiting:
            self._write_views(*waiting)
        self._waiting = []
        for video in self._videos.values():
            video.release()
        self._log.close()


def analyzer(parser):
    add_connect_arguments(parser)
    parser.add_argument("--session", default="lobby", help="session to join")
    parser.add_argument("--player", required=True, help="this player's id (letters, digits, _ -)")
    parser.add_argument("--profiles", type=Path, default=None,
                        help="profiles folder (default: $FACECAST_PROFILES or the user data dir)")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--cameras", help="two webcam indices, like 0,2 (needs --rig)")
    src.add_argument("--videos", help="two video files, comma separated (needs --rig)")
    src.add_argument("--synthetic", action="store_true",
                     help="the studio's synthetic gamer performing a scripted sequence")
    parser.add_argument("--rig", type=Path, default=None, help="rig file from `facecast calibrate`")
    parser.add_argument("--frames", type=int, default=None,
                        help="stop after this many frames (the synthetic gamer performs a script of "
                             "that many frames, forwards and backwards as a live camera runs on "
                             "until then; without it a 10 s performance loops until stopped)")
    parser.add_argument("--fps", type=float, default=25.0, help="synthetic/video frame rate")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic performance")
    parser.add_argument("--gamer", type=Path, default=None,
                        help="with --synthetic: a photo-real gamer folder (facecast studio gamer) performs")
    parser.add_argument("--record", type=Path, default=None,
                        help="write views.mp4 (fitted landmarks) and analyzer.jsonl here")
    parser.add_argument("--record-after", action="store_true",
                        help="with --record: encode the videos when the run ends (its frames wait "
                             "in memory; for short runs) instead of between fits")
    parser.add_argument("--live-render", action="store_true",
                        help="with --synthetic: render each camera frame when it is taken instead "
                             "of the whole performance before streaming (the rendering then takes "
                             "the fits' CPU, as no real camera does)")
    parser.add_argument("--stats", type=Path, default=None, help="write final stats JSON here")
    parser.add_argument("--budget", type=int, default=None, metavar="WARPS",
                        help="warps per tracked frame (default: the tracker's, 400; fewer fit "
                             "sooner and less accurately)")
    parser.add_argument("--publish-restarts", action="store_true",
                        help="publish the result of every fit from scratch (first frame, lost "
                             "track), late as it is (default: one whose frame is over 40 ms old "
                             "when it ends seeds the tracked fit of the newest frame instead)")
    parser.add_argument("--paper-tracker", action="store_true",
                        help="track as the paper does (the MOO -> SOO switch, a lost track's next frame "
                             "from scratch, competing fits chosen by the error) instead of on every "
                             "camera with the lost result as the next frame's prior and, with a localiser, "
                             "competing fits chosen by its landmarks")
    parser.add_argument("--no-warm", action="store_true",
                        help="do not fit one frame before streaming (the stream's first fit then "
                             "also loads the fitting kernels and the localiser)")
    parser.add_argument("--localiser", default=None, metavar="NAME|none",
                        help="re-start a lost track from this real-face localiser's landmarks (auto, dlib, "
                             f"mediapipe, ...) or none: the coarse start (default {DEFAULT_LOCALISER} "
                             "where it is installed, else none)")

    def run(args) -> int:
        from enroll.profile import default_profiles_dir, load_profile
        from protocol.keys import validate_id
        from protocol.limits import ProtocolError
        from services.connect import Interrupted, StopSignals, open_session_waiting
        from services.zenoh_bus import ZenohBus, zenoh_config

        from .service import AnalyzerService

        try:
            validate_id(args.player, "player")
            validate_id(args.session, "session")
        except ProtocolError as exc:
            raise UsageError(exc.detail) from None
        if args.frames is not None and args.frames < 1:
            raise UsageError("--frames must be at least 1")
        if args.budget is not None and args.budget < 1:
            raise UsageError("--budget must be at least 1 warp")
        localiser = analyzer_localiser(args.localiser)
        profile = load_profile(args.profiles or default_profiles_dir(), args.player)
        rng = np.random.default_rng(args.seed)
        source, cameras = _source(args)
        signals = StopSignals()  # a stop abandons a fit in progress: the first can take seconds
        stop = signals.stop
        endpoints = connect_endpoints(args.connect)
        session = open_session_waiting(
            lambda timeout: zenoh_config(connect=endpoints, mode="client", user=args.user,
                                         password=args.password, connect_timeout=timeout),
            stop, "analyzer", endpoints)
        if session is None:
            source.close()
            print("analyzer stopped before a router answered", flush=True)
            return 0
        recorder = Recorder(args.record, args.fps, after=args.record_after) if args.record else None
        try:
            with source, contextlib.closing(ZenohBus(session, owns_session=True)) as bus:
                tracker = tracker_settings(args)
                service = AnalyzerService(bus, args.session, args.player, profile, cameras, rng,
                                          settings=tracker, localiser=localiser)
                print(f"analyzer: player {args.player!r} in session {args.session!r}, "
                      f"{len(cameras)} cameras, {service.model.n_params} appearance parameters, "
                      f"{len(encode_size(service))} bytes per frame", flush=True)
                prerender = getattr(source, "prerender", None)
                if prerender is not None and not args.live_render:
                    n = source.script.n_frames
                    print(f"analyzer: rendering the synthetic gamer's {n} frames before streaming",
                          flush=True)
                    prerender(stop)
                first = getattr(source, "first_prerendered", lambda: None)()
                if first is not None and not args.no_warm:
                    with contextlib.suppress(Interrupted):  # a stop: the loop ends at once
                        took = signals.wrap(service.warm)(first)
                        print(f"analyzer: warmed up on one frame ({took * 1000:.0f} ms)",
                              flush=True)
                stats = run_loop(source, signals.wrap(service.step), service.send, stop=stop,
                                 max_frames=args.frames, on_frame=recorder,
                                 restart_max_age=tracker.restart_max_age,
                                 next_prior=service.next_prior)
                summary = {"frames": stats.frames, "fps": stats.fps,
                           "fit_ms_median": stats.fit_ms_median,
                           **percentiles("fit_ms", stats.fit_ms),
                           **percentiles("fit_cpu_ms", stats.fit_cpu_ms),
                           **percentiles("camera_wait_ms", stats.camera_wait_ms),
                           **percentiles("send_ms", stats.send_ms),
                           "camera_dropped": int(getattr(source, "dropped", 0)),
                           "withheld": stats.withheld,
                           "withheld_age_ms": [round(a, 1) for a in stats.withheld_age_ms],
                           "skipped": stats.skipped,
                           "modes": stats.modes,
                           "reinitialised": stats.reinitialised,
                           "localiser": getattr(localiser, "name", "none"),
                           "tracker": "paper" if tracker.paper_tracker else "follow",
                           "bytes_sent": service.bytes_sent,
                           "bytes_per_frame": service.bytes_sent / max(service.frames_sent, 1)}
                service.close()
        finally:
            if recorder is not None:
                recorder.close()
        print(f"analyzer done: {stats.frames} frames at {stats.fps:.1f} fps, fit "
              f"{stats.fit_ms_median:.1f} ms median, {summary['bytes_per_frame']:.0f} bytes/frame",
              flush=True)
        if args.stats is not None:
            args.stats.write_text(json.dumps(summary, indent=2))
        return 0

    return run


def tracker_settings(args):
    """The service's TrackerSettings from the command line (``--budget``, ``--publish-restarts``,
    ``--paper-tracker``)."""
    from .service import TrackerSettings

    tracker = TrackerSettings(budget_warps=args.budget, paper_tracker=args.paper_tracker)
    return replace(tracker, restart_max_age=None) if args.publish_restarts else tracker


def analyzer_localiser(name: str | None):
    """The facecast.locate localiser ``--localiser`` names, or None for "none" (the coarse re-start).

    name None: :data:`DEFAULT_LOCALISER` where its package is installed, else None. UsageError for an
    unknown name, BackendMissingError when a named backend's package is not installed.
    """
    from facecast.locate import BackendMissingError, get_localiser

    if name is None:
        try:
            return get_localiser(DEFAULT_LOCALISER)
        except BackendMissingError as exc:
            log.info("lost tracks re-start from the coarse start (%s)", exc)
            return None
    if name.lower() == "none":
        return None
    return get_localiser(name)


def encode_size(service) -> bytes:
    """One encoded neutral Frame (to report the payload size at start-up)."""
    from protocol.codec import encode_frame
    from protocol.messages import Frame

    frame = Frame(seq=0, capture_time=0.0, pose=np.zeros(6),
                  appearance=np.zeros(service.ranges.n_appearance), fit_error=0.0)
    return encode_frame(frame, service.ranges)


def _source(args):
    from facecast.capture.rig import load_rig

    if args.synthetic:
        from enroll.enrolment import stereo_cameras, synthetic_gamer

        from .synthetic import SyntheticGamerSource, default_script

        cameras = load_rig(args.rig).cameras if args.rig else stereo_cameras()
        head, style = synthetic_gamer(0)
        if getattr(args, "gamer", None) is not None:
            from facecast.studio.photo import load_head

            head = load_head(args.gamer)
        # without --frames the 10 s script loops until the analyzer is stopped, so a deployment
        # keeps streaming; with it the script loops too: a live camera drops the frames taken
        # while the analyzer was busy (the first fit takes seconds) and runs on until the analyzer
        # has sent the frames it was asked for
        n = args.frames or int(10 * args.fps)
        script = default_script(n, np.random.default_rng([args.seed, 1]), fps=args.fps)
        # the performance draws from its own generator: the fits' draws do not depend on when
        # its frames are rendered
        return SyntheticGamerSource(head, script, cameras, np.random.default_rng([args.seed, 2]),
                                    style=style, realtime=True, loop=True), cameras
    if args.rig is None:
        raise UsageError("real cameras need their calibration: pass --rig rig.json "
                         "(made by `facecast calibrate`)")
    cameras = load_rig(args.rig).cameras
    if args.cameras:
        indices = parse_camera_indices(args.cameras)
        if len(indices) != len(cameras):
            raise UsageError(f"--cameras names {len(indices)} cameras, the rig has {len(cameras)}")
        return WebcamSource(indices, cameras[0].width, cameras[0].height), cameras
    paths = [Path(p) for p in args.videos.split(",")]
    if len(paths) != len(cameras):
        raise UsageError(f"--videos names {len(paths)} files, the rig has {len(cameras)} cameras")
    return VideoFileSource(paths, realtime_fps=args.fps), cameras
