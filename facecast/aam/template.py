"""A generic 68-point 3D face (iBUG order, head frame, metres) used as a depth prior.

Real annotated images without a profile view take their depth from a prior 3D model's mean
shape; this template is the fallback when no prior model is given. It is a smooth, symmetric,
adult-sized face (eye-centre distance 64 mm) written down from typical facial proportions:
x to the subject's left (image right), y up, z out of the face; the nose tip is the most forward
point.
"""

from __future__ import annotations

import numpy as np

# Average adult inter-pupillary distance, used to give real annotations metre-like units.
EYE_DISTANCE_M = 0.064


def _mirror(points: list[tuple[float, float, float]]) -> list[tuple[float, float, float]]:
    return [(-x, y, z) for x, y, z in points]


def generic_face_template() -> np.ndarray:
    """The generic face, (68, 3) float64, metres, head frame, centred on the landmark centroid."""
    pts: list[tuple[float, float, float]] = []
    # 0-16 jaw, from the subject's right ear (image left) over the chin to the left ear.
    for i in range(17):
        phi = np.pi * i / 16.0
        x = -0.072 * np.cos(phi)
        y = 0.018 - 0.103 * np.sin(phi) ** 1.3
        z = -0.032 - 0.062 * np.cos(phi) ** 2
        pts.append((x, y, z))
    # 17-21 right brow (outer -> inner), 22-26 left brow (inner -> outer).
    right_brow = []
    for i in range(5):
        t = i / 4.0
        right_brow.append((-0.058 + 0.046 * t, 0.044 + 0.008 * np.sin(np.pi * (0.25 + 0.75 * t)),
                           -0.040 + 0.016 * t))
    pts += right_brow
    pts += _mirror(right_brow)[::-1]
    # 27-30 nose bridge to tip, 31-35 nostrils (image left -> right).
    pts += [(0.0, 0.032, -0.024), (0.0, 0.020, -0.014), (0.0, 0.008, -0.006), (0.0, -0.005, 0.0)]
    pts += [(-0.016, -0.015, -0.019), (-0.008, -0.018, -0.013), (0.0, -0.020, -0.011),
            (0.008, -0.018, -0.013), (0.016, -0.015, -0.019)]
    # 36-41 right eye: outer corner, upper lid (2), inner corner, lower lid (2).
    right_eye = [(-0.047, 0.025, -0.038), (-0.038, 0.030, -0.033), (-0.027, 0.030, -0.032),
                 (-0.017, 0.025, -0.033), (-0.027, 0.021, -0.033), (-0.038, 0.021, -0.034)]
    pts += right_eye
    # 42-47 left eye: inner corner, upper lid (2), outer corner, lower lid (2) — the mirror image.
    m = _mirror(right_eye)
    pts += [m[3], m[2], m[1], m[0], m[5], m[4]]
    # 48-59 outer lips: left corner, upper lip to the right corner, lower lip back.
    pts += [(-0.025, -0.045, -0.030), (-0.016, -0.037, -0.022), (-0.007, -0.034, -0.016),
            (0.0, -0.035, -0.015), (0.007, -0.034, -0.016), (0.016, -0.037, -0.022),
            (0.025, -0.045, -0.030), (0.016, -0.053, -0.023), (0.007, -0.056, -0.018),
            (0.0, -0.057, -0.017), (-0.007, -0.056, -0.018), (-0.016, -0.053, -0.023)]
    # 60-67 inner lips: left corner, upper (3), right corner, lower (3).
    pts += [(-0.020, -0.045, -0.027), (-0.007, -0.042, -0.020), (0.0, -0.042, -0.019),
            (0.007, -0.042, -0.020), (0.020, -0.045, -0.027), (0.007, -0.047, -0.020),
            (0.0, -0.047, -0.019), (-0.007, -0.047, -0.020)]
    shape = np.array(pts, dtype=np.float64)
    assert shape.shape == (68, 3)
    return shape - shape.mean(axis=0)


def eye_distance(shape: np.ndarray) -> np.ndarray:
    """Distance between the eye centres (mean of 36-41 and of 42-47): (..., 68, d) -> (...)."""
    shape = np.asarray(shape, dtype=np.float64)
    return np.linalg.norm(shape[..., 36:42, :].mean(axis=-2) - shape[..., 42:48, :].mean(axis=-2),
                          axis=-1)
