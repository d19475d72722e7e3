"""The analyzer service over a bus: presence token, profile queryable, tracked Frames.

Only appearance + pose vectors leave the gamer's machine: each Frame is a few dozen bytes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from facecast.capture.sources import Capture
from protocol.codec import encode_frame, encode_profile
from protocol.keys import frame_key, online_key, profile_key
from protocol.messages import Frame

log = logging.getLogger("facecast.analyzer")


def frame_mode(result, camera_names: tuple[str, ...], lost: bool) -> str:
    """The wire mode of a fit: "moaam" on several cameras, "soaam-<side>" on one of a pair."""
    if lost:
        return "lost"
    used = tuple(getattr(result, "cameras_used", range(len(camera_names))))
    if len(camera_names) == 1:
        return "soaam"
    if len(used) >= 2:
        return "moaam"
    name = camera_names[used[0]] if used else ""
    return "soaam-right" if name == "right" else "soaam-left"


@dataclass(frozen=True)
class TrackerSettings:
    """lost_error: a mean objective above this publishes the frame as "lost"; depth: search the
    depth gene tz too (a player is rarely exactly at the rig's nominal distance); budget_warps: the
    warps of each tracked frame (None: the tracker's default, 400). A smaller budget fits sooner
    at some cost in accuracy: on the demo's synthetic gamer (4 performances of 250 frames, 3 fit
    seeds each), 300 warps took about a quarter less CPU time per fit, with a retargeting error
    about 6 % higher and more frames fitted again from scratch (4 against 1 in 1000); a larger
    population for the same warps (30 or 40) was worse still.

    restart_max_age: a result fitted from scratch (the first frame, a re-initialisation) whose
    frame is older than this (s) when its fit ends is not published; it seeds the tracked fit of
    the newest frame, which is (:func:`services.analyzer.loop.run_loop`; None: publish it, late).
    One frame interval at 25 fps: a first frame published 60-99 ms late (as it was at 0.1 s once the
    start got faster) keeps the renderer's adaptive playout delay doubled for a whole stream.

    paper_tracker: track as the paper does (facecast.fit.tracker.TrackSettings' defaults: the MOO -> SOO
    switch, a lost track's next frame fitted from scratch, competing fits chosen by the error) instead of
    :func:`facecast.fit.tracker.follow_settings`, the path bench enrol measures best on turned faces
    (200 frames sweeping yaw ±60°, localiser checks every 5th frame, fraction within GTE_mean 0.1 /
    GTE_max 0.2, paper's -> follow: the plain studio gamer .97/.995 -> .99/1.0, photo-real takeo
    .875/.98 -> .99/.99, einstein .595/.865 -> .895/.965). On the demo's performance (yaw ±20°, 250
    frames, nothing lost) both give the same fits. Either way a track is judged lost by ``lost_error``."""

    lost_error: float = 0.75
    mode: str = "moaam"
    depth: bool = True
    budget_warps: int | None = None
    restart_max_age: float | None = 0.04
    paper_tracker: bool = False


class AnalyzerService:
    """Tracks one player with the person-specific model and publishes Frames.

    profile: an enroll PlayerProfile (its gamer model is the person-specific AAM); cameras: the
    calibrated rig cameras in the order of the source's images; localiser: a facecast.locate Localiser,
    or None. With one, a lost track is fitted again from the landmarks it finds in that frame's images
    (the tracker's ``generic_init="landmarks"``); without one, from the coarse start. track_settings:
    the tracker's settings as given (None: ``lost_error`` from ``settings`` on the path
    ``settings.paper_tracker`` picks). :meth:`next_prior` says what seeds the next frame.
    """

    def __init__(self, bus, session: str, player: str, profile, cameras, rng: np.random.Generator,
                 settings: TrackerSettings = TrackerSettings(), track_settings=None, localiser=None):
        from dataclasses import replace

        from facecast.fit.objective import KernelTables
        from facecast.fit.tracker import TrackSettings, follow_settings

        self.bus = bus
        self.session = session
        self.player = player
        self.profile = profile
        self.model = profile.gamer_model
        self.cameras = tuple(cameras)
        self.names = tuple(c.name for c in self.cameras)
        self.rng = rng
        self.settings = settings
        if track_settings is None:
            track_settings = TrackSettings(lost_error=settings.lost_error)
            if not settings.paper_tracker:
                track_settings = follow_settings(track_settings, landmarks=localiser is not None)
        self.track_settings = track_settings
        if settings.budget_warps is not None:
            self.track_settings = replace(self.track_settings, budget_warps=settings.budget_warps)
        self.localiser = localiser
        if localiser is not None:
            self.track_settings = replace(self.track_settings, generic_init="landmarks")
        self.tables = KernelTables.from_model(self.model)
        self.wire_profile = profile.to_wire()
        self.ranges = self.wire_profile.ranges
        self._frame_key = frame_key(session, player)
        self._served = bus.serve(profile_key(session, player), encode_profile(self.wire_profile))
        self._token = bus.declare_token(online_key(session, player))
        self.bytes_sent = 0
        self.frames_sent = 0
        self.frames_tracked = 0

    def step(self, capture: Capture, prior):
        from facecast.fit.tracker import check_due, track_frame

        gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) if im.ndim == 3 else im for im in capture.images]
        locate = None
        if self.localiser is not None:
            from facecast.locate.multiview import landmarks_per_camera

            def locate():  # called by the tracker for a generic fit (first frame, lost track) or a check
                return landmarks_per_camera(capture.images, self.localiser)

        check = locate is not None and check_due(self.track_settings, self.frames_tracked)
        self.frames_tracked += 1
        return track_frame(self.model, gray, self.cameras, prior, rng=self.rng,
                           settings=self.track_settings, mode=self.settings.mode, tables=self.tables,
                           depth=self.settings.depth, locate=locate, check=check)

    def next_prior(self, result):
        """What seeds the next frame's fit after ``result`` was published: the result, or None (fit it
        from scratch) where the tracker's settings say so (facecast.fit.tracker.next_prior)."""
        from facecast.fit.tracker import next_prior

        return next_prior(result, self.cameras, self.track_settings)

    def warm(self, capture: Capture) -> float:
        """Fit ``capture`` from scratch once and forget the result; returns its seconds (wall).

        A process's first fit also loads the compiled fitting kernels and the localiser's model
        (about 0.3 s of CPU on top of the fit's 0.2 s); done before streaming, the stream's first
        fit does not wait for that. The fit draws from its own generator and is not counted, so
        the stream's fits are those of a service that was never warmed."""
        rng, tracked = self.rng, self.frames_tracked
        self.rng = np.random.default_rng(0)
        try:
            return float(self.step(capture, None).seconds)
        finally:
            self.rng, self.frames_tracked = rng, tracked

    def frame(self, seq: int, capture: Capture, result) -> Frame:
        from facecast.fit.tracker import is_lost

        lost = is_lost(result, self.cameras, self.track_settings)
        return Frame(seq=seq % 2**32, capture_time=capture.capture_time,
                     pose=np.asarray(result.P, dtype=np.float64),
                     appearance=np.asarray(result.C, dtype=np.float64),
                     fit_error=float(result.error) if np.isfinite(result.error) else 1e9,
                     mode=frame_mode(result, self.names, lost))

    def send(self, seq: int, capture: Capture, result) -> None:
        payload = encode_frame(self.frame(seq, capture, result), self.ranges)
        self.bus.put(self._frame_key, payload)
        self.bytes_sent += len(payload)
        self.frames_sent += 1

    def close(self) -> None:
        self._token.close()
        self._served.close()
