"""Landmark accuracy metrics (the one definition): eye centres, D_eye, GTE, NME and CED curves.

Landmarks are iBUG-68, 0-indexed. "Left" and "right" eye are as seen in the image of the frontal
camera: the left eye centre is the mean of points 36-41, the right eye centre the mean of 42-47.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import DataError

LEFT_EYE = tuple(range(36, 42))
RIGHT_EYE = tuple(range(42, 48))
NOSE_TIP = 30
MOUTH = tuple(range(48, 60))
OUTER_CORNERS = (36, 45)
FEATURE_NAMES = ("left_eye", "right_eye", "nose_tip", "mouth")


def _landmarks(points, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2] != 68:
        raise DataError(f"{name}: expected (..., 68, dims) landmarks, got shape {arr.shape}")
    return arr


def eye_centres(points) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) eye centres. points: (..., 68, d) -> two (..., d) arrays."""
    p = _landmarks(points, "points")
    return p[..., LEFT_EYE, :].mean(axis=-2), p[..., RIGHT_EYE, :].mean(axis=-2)


def d_eye(points) -> np.ndarray:
    """Distance between the eye centres. points: (..., 68, d) -> (...)."""
    left, right = eye_centres(points)
    return np.linalg.norm(right - left, axis=-1)


def features(points) -> np.ndarray:
    """The four features of the paper (sec. 4.2), in FEATURE_NAMES order. (..., 68, d) -> (..., 4, d)."""
    p = _landmarks(points, "points")
    left, right = eye_centres(p)
    return np.stack([left, right, p[..., NOSE_TIP, :], p[..., MOUTH, :].mean(axis=-2)], axis=-2)


def gte(pred, truth, norm=None) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth error per frame, normalised by the true D_eye.

    pred, truth: (..., 68, 2) -> (gte_mean (...), gte_max (...)): the mean and the worst of the
    four feature distances divided by ``d_eye(truth)``, or by ``norm`` (...) when given (for
    profile views, where the projected eye distance shrinks to nothing, pass the frontal one).
    """
    pred = _landmarks(pred, "pred")
    truth = _landmarks(truth, "truth")
    if pred.shape != truth.shape:
        raise DataError(f"pred {pred.shape} and truth {truth.shape} must have the same shape")
    dist = np.linalg.norm(features(pred) - features(truth), axis=-1)
    norm = d_eye(truth) if norm is None else np.asarray(norm, dtype=np.float64)
    err = dist / norm[..., None]
    return err.mean(axis=-1), err.max(axis=-1)


def nme(pred, truth) -> np.ndarray:
    """Mean error over the 68 points / outer-eye-corner distance (36-45). (..., 68, 2) -> (...)."""
    pred = _landmarks(pred, "pred")
    truth = _landmarks(truth, "truth")
    if pred.shape != truth.shape:
        raise DataError(f"pred {pred.shape} and truth {truth.shape} must have the same shape")
    iod = np.linalg.norm(truth[..., OUTER_CORNERS[1], :] - truth[..., OUTER_CORNERS[0], :], axis=-1)
    return np.linalg.norm(pred - truth, axis=-1).mean(axis=-1) / iod


def ced_curve(errors, xs=None) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative error distribution: fraction of frames with error <= x.

    errors: (n_frames,) ; xs: (n_x,) thresholds, default 0..0.5 in 101 steps -> (xs, fractions (n_x,)).
    Non-finite errors (a failed fit) count as never below any threshold.
    """
    xs = np.linspace(0.0, 0.5, 101) if xs is None else np.asarray(xs, dtype=np.float64)
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        return xs, np.zeros_like(xs)
    e = np.where(np.isfinite(e), e, np.inf)
    frac = (e[None, :] <= xs[:, None]).mean(axis=1)
    return xs, frac


_COLOURS = [(200, 60, 30), (30, 30, 200), (40, 150, 40), (0, 140, 230), (150, 40, 150), (90, 90, 90)]


def render_ced(curves: dict, title: str = "", xs=None, size: tuple[int, int] = (640, 480)) -> np.ndarray:
    """Draw CED curves. curves: {label: errors (n_frames,)} -> BGR image (h, w, 3) uint8."""
    import cv2

    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 40, 60
    pw, ph = w - left - right, h - top - bottom
    xs = np.linspace(0.0, 0.5, 101) if xs is None else np.asarray(xs, dtype=np.float64)
    x_max = float(xs[-1]) if xs[-1] > 0 else 1.0

    def to_px(x, y):
        return (int(round(left + x / x_max * pw)), int(round(top + (1.0 - y) * ph)))

    font = cv2.FONT_HERSHEY_SIMPLEX
    for i in range(11):  # grid and ticks
        y = i / 10
        p0, p1 = to_px(0, y), to_px(x_max, y)
        cv2.line(img, p0, p1, (230, 230, 230), 1)
        cv2.putText(img, f"{y:.1f}", (p0[0] - 40, p0[1] + 5), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        x = x_max * i / 10
        q0, q1 = to_px(x, 0), to_px(x, 1)
        cv2.line(img, q0, q1, (230, 230, 230), 1)
        cv2.putText(img, f"{x:.2f}", (q0[0] - 15, q0[1] + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, to_px(0, 1), to_px(x_max, 0), (0, 0, 0), 1)
    cv2.putText(img, "error (fraction of D_eye)", (left + pw // 2 - 90, h - 15), font, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.putText(img, "fraction of frames", (5, top - 12), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (left + 150, top - 12), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    for k, (label, errors) in enumerate(curves.items()):
        colour = _COLOURS[k % len(_COLOURS)]
        _, frac = ced_curve(errors, xs)
        pts = np.array([to_px(x, y) for x, y in zip(xs, frac, strict=True)], np.int32)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)
        ly = top + ph - 20 - 22 * (len(curves) - 1 - k)
        lx = left + pw - 170
        cv2.line(img, (lx, ly), (lx + 25, ly), colour, 2, cv2.LINE_AA)
        cv2.putText(img, str(label), (lx + 32, ly + 5), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def plot_ced(curves: dict, path, title: str = "", xs=None) -> Path:
    """Write :func:`render_ced` as a PNG at ``path``; returns the path."""
    import cv2

    path = Path(path)
    img = render_ced(curves, title=title, xs=xs)
    if not cv2.imwrite(str(path), img):
        raise DataError(f"could not write the CED plot to {path}; check the folder exists and is writable")
    return path
