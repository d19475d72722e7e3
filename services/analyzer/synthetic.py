"""The studio's synthetic gamer performing a scripted sequence in front of the stereo rig.

Every capture carries its ground truth (the intended and the performed action units, the head
pose, the 2D landmarks per camera), so tests and the demo can score the whole chain.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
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


class SyntheticGamerSource:
    """Renders ``head`` performing ``script`` through ``cameras``.

    style: an enroll GamerStyle (how this gamer imitates), or None to perform the weights as they
    are; realtime: pace the frames at the script's fps (as a webcam would) instead of as fast as
    rendering goes; loop: perform the script forwards, then backwards, and so on until the consumer
    stops (a continuous performance with no jump at the turns; capture indices keep counting).
    """

    def __init__(self, head, script: Script, cameras: Sequence[Camera], rng: np.random.Generator,
                 style=None, realtime: bool = False, noise_sigma: float = 1.0, loop: bool = False):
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
        n_aus = script.weights.shape[1]
        self._pivot = (np.asarray(head.landmarks(np.zeros(n_aus))).mean(axis=0)
                       - [0.0, 0.0, PIVOT_BEHIND_FACE])

    def capture(self, i: int) -> Capture:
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
        return Capture(images=tuple(v.image for v in views), capture_time=time.time(), index=i,
                       truth=truth)

    def script_frame(self, i: int) -> int:
        """The script frame performed at capture ``i``: i itself, or ping-pong when looping."""
        n = self.script.n_frames
        if not self.loop or n < 2:
            return min(i, n - 1)
        j = i % (2 * n - 2)
        return j if j < n else 2 * n - 2 - j

    def __iter__(self) -> Iterator[Capture]:
        start = time.monotonic()
        i = 0
        while self.loop or i < self.script.n_frames:
            if self.realtime:
                delay = start + i / self.script.fps - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            capture = self.capture(self.script_frame(i))
            yield capture if capture.index == i else replace(capture, index=i)
            i += 1

    def close(self) -> None:
        pass

    def __enter__(self) -> SyntheticGamerSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
