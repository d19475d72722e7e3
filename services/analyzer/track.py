"""`facecast track`: a track through a video (or a calibrated set of synchronised videos) written to files:
the landmarks per frame and camera, the pose per frame, and the videos with the landmarks drawn.

The model is the player's person-specific one when ``--player`` names an enrolled profile, else the
generic model (``--model`` or the one enrolment builds and caches). Each frame is fitted by the tracker
(:func:`facecast.fit.tracker.track_frame`), around the previous frame's result, and again from scratch when
the face is lost, on the tracker's path for turned faces (:func:`facecast.fit.tracker.follow_settings`: every
camera at every yaw, a lost result still the next frame's prior, with ``--backend`` the competing fits
chosen by the localiser's landmarks), or with ``--paper-tracker`` the paper's (a lost track's next frame
from scratch).
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from facecast.capture.sources import VideoFileSource
from facecast.draw import draw_landmarks
from facecast.errors import DataError, UsageError
from facecast.geometry import Camera
from facecast.progress import Progress

from .service import frame_mode

FITTED_RGB = (60, 255, 90)
HIDDEN_RGB = (255, 150, 40)
N_POINTS = 68
LANDMARK_COLUMNS = (["frame", "camera"] + [f"x_{i}" for i in range(N_POINTS)]
                    + [f"y_{i}" for i in range(N_POINTS)] + [f"v_{i}" for i in range(N_POINTS)])
POSE_COLUMNS = ("frame", "pitch_deg", "yaw_deg", "roll_deg", "tx_m", "ty_m", "tz_m", "scale", "fit_error",
                "mode")


@dataclass(frozen=True)
class TrackOutput:
    """What a track wrote: frames tracked, the files, the frames fitted from scratch, the median fit
    time in milliseconds."""

    frames: int
    landmarks_csv: Path
    pose_csv: Path
    overlay_mp4: Path
    reinitialised: int
    fit_ms_median: float


def video_frame_counts(paths: Sequence[Path]) -> list[int]:
    """The frame count each video file's container declares (0 where it declares none)."""
    counts = []
    for p in paths:
        cap = cv2.VideoCapture(str(p))
        try:
            counts.append(max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0) if cap.isOpened() else 0)
        finally:
            cap.release()
    return counts


def video_info(path: Path) -> tuple[int, int, float]:
    """(width, height, frames per second) of a video file (fps 25 where the file declares none)."""
    cap = cv2.VideoCapture(str(path))
    try:
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
    finally:
        cap.release()
    return w, h, fps if np.isfinite(fps) and fps > 0 else 25.0


def fit_cameras(cameras: Sequence[Camera], width: int, height: int) -> list[Camera]:
    """The cameras at the videos' resolution (intrinsics scaled); UsageError when the aspect differs."""
    out = []
    for cam in cameras:
        if (cam.width, cam.height) == (width, height):
            out.append(cam)
            continue
        if abs(cam.width * height - cam.height * width) > max(cam.width, width):
            raise UsageError(f"the videos are {width}x{height} but camera {cam.name!r} of the rig was "
                             f"calibrated at {cam.width}x{cam.height} (another aspect ratio); calibrate the "
                             "rig at the videos' resolution")
        out.append(cam.with_size(width, height))
    return out


def track_videos(model, videos: Sequence[Path], cameras: Sequence[Camera], out: Path,
                 rng: np.random.Generator, *, settings=None, mode: str = "moaam",
                 max_frames: int | None = None,
                 locate: Callable[[Sequence[np.ndarray]], list] | None = None,
                 quiet: bool = False) -> TrackOutput:
    """Track the face through synchronised ``videos`` (one per camera of ``cameras``) and write
    ``out``/landmarks.csv, pose.csv and overlay.mp4.

    settings: facecast.fit.tracker.TrackSettings (None: its defaults); locate: for re-initialising from
    landmarks (``settings.generic_init == "landmarks"``), a function of the frame's RGB images giving a
    (68, 2) array or None per camera. Unequal video lengths, or a camera count that does not match the
    videos, are UsageErrors; a video that cannot be opened a DataError.
    """
    from facecast.fit.objective import KernelTables
    from facecast.fit.tracker import TrackSettings, check_due, is_lost, next_prior, track_frame

    videos = [Path(v) for v in videos]
    if len(videos) != len(cameras):
        raise UsageError(f"{len(videos)} videos for a rig of {len(cameras)} cameras; give one video per "
                         "camera of the rig, in the rig's camera order")
    settings = TrackSettings() if settings is None else settings
    with VideoFileSource(videos) as source:  # checks that every video opens
        counts = video_frame_counts(videos)
        if len(set(counts)) > 1 and min(counts) > 0:
            detail = ", ".join(f"{v.name}: {n}" for v, n in zip(videos, counts, strict=True))
            raise UsageError(f"the videos have different lengths ({detail} frames); a stereo track needs "
                             "synchronised videos of the same length")
        width, height, fps = video_info(videos[0])
        for v in videos[1:]:
            if video_info(v)[:2] != (width, height):
                raise UsageError(f"{v} is {video_info(v)[0]}x{video_info(v)[1]}, {videos[0]} is "
                                 f"{width}x{height}; give videos of one size")
        cameras = fit_cameras(cameras, width, height)
        names = tuple(c.name for c in cameras)
        tables = KernelTables.from_model(model)
        out.mkdir(parents=True, exist_ok=True)
        paths = out / "landmarks.csv", out / "pose.csv", out / "overlay.mp4"
        total = min(counts) if min(counts) > 0 else None
        if max_frames is not None:
            total = max_frames if total is None else min(total, max_frames)
        writer = None
        n, reinit, ms = 0, 0, []
        prior = None
        with paths[0].open("w", newline="") as lf, paths[1].open("w", newline="") as pf, \
                Progress(total, "tracking", quiet=quiet) as bar:
            lw, pw = csv.writer(lf), csv.writer(pf)
            lw.writerow(LANDMARK_COLUMNS)
            pw.writerow(POSE_COLUMNS)
            try:
                for capture in source:
                    if max_frames is not None and n >= max_frames:
                        break
                    gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in capture.images]
                    find = None if locate is None else (lambda ims=capture.images: locate(ims))
                    res = track_frame(model, gray, cameras, prior, rng=rng, settings=settings, mode=mode,
                                      tables=tables, depth=True, locate=find,
                                      check=find is not None and check_due(settings, n))
                    lost = is_lost(res, cameras, settings)
                    _write_rows(lw, pw, n, res, frame_mode(res, names, lost))
                    tiles = [draw_landmarks(im, res.landmarks[k], res.visible[k], color=FITTED_RGB,
                                            hidden_color=HIDDEN_RGB, antialias=True)
                             for k, im in enumerate(capture.images)]
                    row = np.hstack(tiles)
                    if writer is None:
                        writer = cv2.VideoWriter(str(paths[2]), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                                 (row.shape[1], row.shape[0]))
                        if not writer.isOpened():
                            raise DataError(f"cannot write {paths[2]}: OpenCV has no mp4v encoder here")
                    writer.write(cv2.cvtColor(row, cv2.COLOR_RGB2BGR))
                    reinit += int(res.reinitialised)
                    ms.append(res.seconds * 1e3)
                    prior = next_prior(res, cameras, settings)
                    n += 1
                    bar.advance()
            finally:
                if writer is not None:
                    writer.release()
    if n == 0:
        raise DataError(f"{videos[0]} has no frames that could be decoded")
    return TrackOutput(frames=n, landmarks_csv=paths[0], pose_csv=paths[1], overlay_mp4=paths[2],
                       reinitialised=reinit, fit_ms_median=float(np.median(ms)))


def _write_rows(lw, pw, frame: int, res, mode: str) -> None:
    for k in range(res.landmarks.shape[0]):
        lm = np.asarray(res.landmarks[k], dtype=np.float64)
        vis = np.asarray(res.visible[k], dtype=bool)
        lw.writerow([frame, k] + [f"{x:.3f}" for x in lm[:, 0]] + [f"{y:.3f}" for y in lm[:, 1]]
                    + [int(v) for v in vis])
    P = np.asarray(res.P, dtype=np.float64)
    angles = np.degrees(P[:3])
    pw.writerow([frame, *(f"{a:.4f}" for a in angles), f"{P[3]:.6f}", f"{P[4]:.6f}", f"{res.tz:.6f}",
                 f"{P[5]:.5f}", f"{res.error:.5f}", mode])


def load_track_model(player: str | None, profiles: Path | None, model_path: Path | None, quiet: bool):
    """The player's person-specific model from their profile, else ``model_path``, else the generic model
    that enrolment builds (cached, see enroll.gamer.load_or_build_generic)."""
    if player is not None:
        from enroll.profile import default_profiles_dir, load_profile

        if model_path is not None:
            raise UsageError("give --player (the player's own model) or --model, not both")
        return load_profile(profiles or default_profiles_dir(), player).gamer_model
    if model_path is not None:
        from facecast.aam.io import load_model

        return load_model(model_path)
    from enroll.database import default_cache_dir
    from enroll.enrolment import EnrolSettings
    from enroll.gamer import load_or_build_generic

    s = EnrolSettings()
    with Progress(s.generic_identities, "generic model", quiet=quiet) as bar:
        return load_or_build_generic(default_cache_dir(), s.generic_identities, s.generic_expressions,
                                     s.generic_seed, progress=lambda i: bar.advance())


def command_track_settings(landmarks: bool, paper: bool = False):
    """`facecast track`'s TrackSettings: with a localiser (``landmarks``) re-initialisations from its
    landmarks and a check of the track against them every 5th frame; on the path for turned faces
    (facecast.fit.tracker.follow_settings) unless ``paper``."""
    from facecast.fit.tracker import TrackSettings, follow_settings

    settings = TrackSettings(generic_init="landmarks", check_every=5) if landmarks else TrackSettings()
    return settings if paper else follow_settings(settings, landmarks=landmarks)


def _localiser_function(backend: str):
    """A function of a frame's images -> per-camera landmarks, by the facecast.locate backend ``backend``."""
    try:
        from facecast import locate as locate_pkg

        get = locate_pkg.get_localiser
    except (ImportError, AttributeError):
        raise UsageError("no real-face localiser is installed (facecast.locate.get_localiser); track "
                         "without --backend") from None
    from facecast.locate.multiview import landmarks_per_camera

    localiser = get(backend)
    return lambda images: landmarks_per_camera(images, localiser)


def track(parser):
    parser.add_argument("videos", nargs="+", type=Path, help="one video, or one per camera of --rig")
    parser.add_argument("--rig", type=Path, default=None,
                        help="rig file from `facecast calibrate` (needed for two or more videos; one video "
                             "without it: a nominal camera 0.7 m in front of the face)")
    parser.add_argument("--player", default=None, help="track with this enrolled player's own model")
    parser.add_argument("--profiles", type=Path, default=None,
                        help="profiles folder (default: $FACECAST_PROFILES or the user data dir)")
    parser.add_argument("--model", type=Path, default=None,
                        help="an AAM file to track with (default: the generic model enrolment builds)")
    parser.add_argument("--out", type=Path, required=True,
                        help="folder for landmarks.csv, pose.csv and overlay.mp4")
    parser.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    parser.add_argument("--backend", default=None,
                        help="re-initialise a lost track from this real-face localiser's landmarks "
                             "(default: the coarse start)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the fits' random choices")
    parser.add_argument("--paper-tracker", action="store_true",
                        help="track as the paper does (the MOO -> SOO switch, a lost track's next frame from "
                             "scratch, competing fits chosen by the error)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")

    def run(args) -> int:
        from facecast.capture.rig import load_rig
        from facecast.studio.rig import make_rig

        if args.frames is not None and args.frames < 1:
            raise UsageError("--frames must be at least 1")
        videos = list(args.videos)
        for v in videos:
            if not v.is_file():
                raise DataError(f"video file {v} does not exist")
        if args.rig is not None:
            cameras = list(load_rig(args.rig).cameras)
            if len(cameras) != len(videos):
                raise UsageError(f"{len(videos)} videos for the rig {args.rig} of {len(cameras)} cameras; "
                                 "give one video per camera, in the rig's order")
        elif len(videos) > 1:
            raise UsageError(f"{len(videos)} videos need their calibration: pass --rig rig.json (made by "
                             "`facecast calibrate`)")
        else:
            w, h, _ = video_info(videos[0])
            if w <= 0 or h <= 0:
                raise DataError(f"cannot decode the video file {videos[0]} (is it a video?)")
            cameras = list(make_rig(1, width=w, height=h, names=("camera",)).cameras)
        locate = None if args.backend is None else _localiser_function(args.backend)
        settings = command_track_settings(locate is not None, args.paper_tracker)
        model = load_track_model(args.player, args.profiles, args.model, args.quiet)
        rng = np.random.default_rng(args.seed)
        result = track_videos(model, videos, cameras, args.out, rng, settings=settings,
                              max_frames=args.frames, locate=locate, quiet=args.quiet)
        print(f"track: {result.frames} frames, {result.reinitialised} fitted from scratch, fit "
              f"{result.fit_ms_median:.0f} ms median -> {result.landmarks_csv}, {result.pose_csv}, "
              f"{result.overlay_mp4}", flush=True)
        return 0

    return run
