"""Draw one avatar from its parameters: ``C_A = A0 · C_G``, the vertex map, the pose, then GL.

The pose genes P = [θx, θy, θz, tx, ty, s] come from the player's fit in the rig frame (metres);
the avatar turns and moves the same way in front of the renderer's own camera.
"""

from __future__ import annotations

import numpy as np

from facecast.geometry import Camera, euler_to_matrix
from facecast.gl.render import Light, render

NEUTRAL_POSE = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


def retarget(atm: np.ndarray, c_gamer: np.ndarray) -> np.ndarray:
    """Eq. 11: ``C_A = A0 · C_G``. atm: (n, m); c_gamer: (m,) -> (n,)."""
    return atm.dot(c_gamer)


class AvatarDrawer:
    """Renders avatars at a fixed size; caches one camera per avatar (framing depends on its size)."""

    def __init__(self, width: int = 800, height: int = 600, distance: float = 0.8,
                 light: Light | None = None, background=(38, 42, 52)):
        self.width = width
        self.height = height
        self.distance = distance
        self.light = light if light is not None else Light(direction=(0.3, 0.4, 1.0))
        self.background = background
        self._cameras: dict[str, Camera] = {}

    def camera_for(self, avatar) -> Camera:
        cam = self._cameras.get(avatar.name)
        if cam is None:
            v = avatar.vertex_map.mean
            extent = float(max(np.ptp(v[:, 1]), np.ptp(v[:, 0]) * self.height / self.width))
            focal = 0.8 * self.height * self.distance / max(extent, 1e-3)
            centre = np.array([0.0, float(v[:, 1].min() + v[:, 1].max()) / 2.0, 0.0])
            cam = Camera.look_at(centre + [0.0, 0.0, self.distance], centre, focal, self.width,
                                 self.height, name=f"view-{avatar.name}")
            self._cameras[avatar.name] = cam
        return cam

    def draw(self, avatar, c_avatar: np.ndarray, pose: np.ndarray = NEUTRAL_POSE) -> np.ndarray:
        """(height, width, 3) uint8 RGB of ``avatar`` with parameters C_A (n,) and pose P (6,)."""
        pose = np.asarray(pose, dtype=np.float64)
        R = euler_to_matrix(pose[0], pose[1], pose[2])
        scale = float(np.clip(pose[5], 0.5, 2.0)) if pose[5] > 0 else 1.0
        mesh = avatar.mesh(c_avatar).transformed(R, np.array([pose[3], pose[4], 0.0]), scale=scale)
        return render(mesh, self.camera_for(avatar), self.light, self.background).rgb
