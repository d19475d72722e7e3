"""The studio's synthetic gamer performing a scripted sequence in front of the stereo rig.

Every capture carries its ground truth (the intended and the performed action units, the head
pose, the 2D landmarks per camera), so tests and the demo can score the whole chain.

Played in real time the source behaves as a live camera: frame i is taken at i / fps after the
start whether or not anybody reads it, and a consumer that falls behind gets the newest frame
taken, never a backlog of old ones (``dropped`` counts the frames nobody read). Rendering the
views is the studio's stand-in for the world and the camera, which cost a real player's machine
nothing; ``prerender`` renders the whole performance before streaming so that it costs the
streaming nothing either. A prerendered frame is stamped with the time it was taken; a frame
rendered on demand with the time its rendering finished (when its images first exist).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace

import numpy as np

from facecast.capture.sources import Capture
from facecast.geometry import Camera, euler_to_matrix


@dataclass(frozen=True)
class Script:
    """The performance. weights: (n_frames, n_aus) intended action units; yaw_deg, pitch_deg:
    amplitudes of a slow head sway (sinusoids of ``period_s``); fps: the nominal frame rate."""

    weights: np.ndarray
    yaw_deg: float = 20.0
    pitch_deg: float = 5.0
    period_s: float = 6.0
    fps: float = 25.0

    @property
    def n_frames(self) -> int:
        return int(self.weights.shape[0])

    def pose(self, i: int) -> tuple[float, float, float]:
        t = i / self.fps
        w = 2 * np.pi / self.period_s
        return (np.radians(self.pitch_deg) * np.sin(0.5 * w * t),
                np.radians(self.yaw_deg) * np.sin(w * t), 0.0)


def default_script(n_frames: int, rng: np.random.Generator, fps: float = 25.0,
                   yaw_deg: float = 20.0) -> Script:
    """Free play: a seeded expression trajectory with a slow head sway."""
    from facecast.studio.expressions import expression_trajectory

    return Script(weights=expression_trajectory(n_frames, rng, fps=fps), yaw_deg=yaw_deg, fps=fps)


def next_frame(wanted: int, elapsed: float, fps: float, last: int | None = None) -> tuple[int, float]:
    """The camera frame a consumer gets when it asks ``elapsed`` seconds after the start, and how
    long it waits for it. Frame i is taken at i / fps. ``wanted`` is the frame after the last one it
    got: not taken yet, the consumer waits for it; taken, it gets the newest frame taken (at most
    ``last``, the final frame of a finite performance) at once, and the frames in between are never
    read, as with a live camera. Pure logic: the time is passed in."""
    if fps <= 0:
        raise ValueError(f"a camera's frame rate must be positive, got {fps}")
    newest = math.floor(elapsed * fps + 1e-9)
    if newest < wanted:
        return wanted, wanted / fps - elapsed
    if last is not None:
        newest = min(newest, last)
    return max(newest, wanted), 0.0


class SyntheticGamerSource:
    """Renders ``head`` performing ``script`` through ``cameras``.

    style: an enroll GamerStyle (how this gamer imitates), or None to perform the weights as they
    are; realtime: play the frames at the script's fps as a live camera (see the module notes)
    instead of as fast as they are asked for; loop: perform the script forwards, then backwards,
    and so on until the consumer stops (a continuous performance with no jump at the turns;
    capture indices keep counting). clock, wall, sleep: the monotonic clock, the wall clock of the
    capture stamps and the sleep a real-time source uses (tests pass their own).
    """

    def __init__(self, head, script: Script, cameras: Sequence[Camera], rng: np.random.Generator,
                 style=None, realtime: bool = False, noise_sigma: float = 1.0, loop: bool = False,
                 clock: Callable[[], float] = time.monotonic, wall: Callable[[], float] = time.time,
                 sleep: Callable[[float], None] = time.sleep):
        from enroll.database import STUDIO_LIGHT
        from facecast.geometry import PIVOT_BEHIND_FACE
        from facecast.studio.scene import Scene

        self.head = head
        self.script = script
        self.cameras = tuple(cameras)
        self.rng = rng
        self.style = style
        self.realtime = realtime
        self.loop = loop
        self.scene = Scene(light=STUDIO_LIGHT, noise_sigma=noise_sigma)
        self.dropped = 0                    # camera frames taken that nobody read
        self._clock, self._wall, self._sleep = clock, wall, sleep
        self._rendered: list[Capture] = []  # the prerendered script frames, in order
        n_aus = script.weights.shape[1]
        self._pivot = (np.asarray(head.landmarks(np.zeros(n_aus))).mean(axis=0)
                       - [0.0, 0.0, PIVOT_BEHIND_FACE])

    def capture(self, i: int) -> Capture:
        """Script frame ``i`` rendered now (capture_time: when its rendering finished)."""
        from enroll.gamer import imitate
        from facecast.studio.scene import render_view

        intended = self.script.weights[i]
        performed = intended if self.style is None else imitate(self.style, intended, self.rng)
        pitch, yaw, roll = self.script.pose(i)
        R = euler_to_matrix(pitch, yaw, roll)
        t = -R @ self._pivot
        mesh = self.head.mesh(performed)
        views = [render_view(self.head, performed, R, t, cam, self.scene, self.rng, mesh=mesh)
                 for cam in self.cameras]
        truth = {"intended": np.asarray(intended), "performed": np.asarray(performed),
                 "pose": np.array([pitch, yaw, roll]),
                 "landmarks2d": np.stack([v.landmarks2d for v in views]),
                 "visibility": np.stack([v.visibility for v in views])}
        return Capture(images=tuple(v.image for v in views), capture_time=self._wall(), index=i,
                       truth=truth)

    @property
    def prerendered(self) -> bool:
        return len(self._rendered) == self.script.n_frames

    def prerender(self, stop: threading.Event | None = None,
                  progress: Callable[[int], None] | None = None) -> bool:
        """Render every frame of the script now, so that playing it renders nothing (the same
        images, in the same order of random draws, as rendering them on demand). False when
        ``stop`` was set before the end (the frames rendered so far are kept and played as such,
        the rest rendered on demand); ``progress`` is told each frame's index."""
        while len(self._rendered) < self.script.n_frames:
            if stop is not None and stop.is_set():
                return False
            self._rendered.append(self.capture(len(self._rendered)))
            if progress is not None:
                progress(len(self._rendered) - 1)
        return True

    def first_prerendered(self) -> Capture | None:
        """The prerendered first frame of the script (None before ``prerender``), for a consumer
        to warm up on before streaming; reading it takes nothing from the stream."""
        return self._rendered[0] if self._rendered else None

    def script_frame(self, i: int) -> int:
        """The script frame performed at capture ``i``: i itself, or ping-pong when looping."""
        n = self.script.n_frames
        if not self.loop or n < 2:
            return min(i, n - 1)
        j = i % (2 * n - 2)
        return j if j < n else 2 * n - 2 - j

    def __iter__(self) -> Iterator[Capture]:
        n = self.script.n_frames
        fps = self.script.fps
        start, wall0 = self._clock(), self._wall()
        i = 0
        while self.loop or i < n:
            if self.realtime:
                j, wait = next_frame(i, self._clock() - start, fps, None if self.loop else n - 1)
                if wait > 0:
                    self._sleep(wait)
                self.dropped += j - i
                i = j
            k = self.script_frame(i)
            if k < len(self._rendered):
                # taken at its time in real time, else now that it is asked for
                taken = wall0 + i / fps if self.realtime else self._wall()
                capture = replace(self._rendered[k], capture_time=taken)
            else:
                capture = self.capture(k)
            yield capture if capture.index == i else replace(capture, index=i)
            i += 1

    def close(self) -> None:
        self._rendered = []

    def __enter__(self) -> SyntheticGamerSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
