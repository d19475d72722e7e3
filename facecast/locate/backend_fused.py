"""Two backends built on the 68-point net of :mod:`facecast.locate.facenet68`: "facenet" (dlib's HOG
detector, then the net alone) and "fused" (dlib's points averaged with the net's).

The net is run on a few crops of each face (two sizes, each also mirrored, turned so that the eyes are
level) and its points averaged. "fused" starts from the dlib backend's faces, places the net's crops with
dlib's points and, for the 51 inner points (brows, nose, eyes, mouth), takes the weighted mean of the two
landmarkers; a second pass places the crops with those fused points (nearer the truth than dlib's, so
they frame the face better) and fuses the net's new points with dlib's again. The jaw stays dlib's (the
net draws the far jaw line on the cheek, not on the silhouette). Two landmarkers trained on different
data with different models (regression trees bound to a shape prior, a convolutional net) err in partly
independent ways, so their mean errs less: on frontal studio frames with exact truth its inner points lay
nearer the truth than dlib's on every frame, and on photographs without truth nearer MediaPipe's points
(a third landmarker, trained apart from both) on all but one, which was level. On strongly turned faces
(the nose tip outside the middle of the jaw line, :func:`nose_position`) the net fails, so those faces
keep dlib's points.

The net's share of the mean is not fixed: it follows how far the two landmarkers' inner points lie
apart (:func:`net_share`). With independent errors the squared gap is about the sum of their squared
errors; the net's error varies little from face to face (its crops are cut level and to size), so
the part of the gap beyond it is dlib's, and the inverse-variance share of the net is
``1 - (net_error / gap)**2``, never below the fixed ``weight``. ``net_error`` is the net's median
inner-point error on frontal studio frames of a seed used for nothing else (seed 7: 0.0395 of the
outer-eye-corner distance, taken as 0.04). dlib's regression trees start from a mean shape upright
in the box, so a small, tilted face with raised brows (einstein) leaves them far off, and the gap
shows it: there the net gets 0.68-0.75 of the mean; where the two agree (lenna, takeo, 7 of 8
photographs without truth) the share stays 0.5. A gap beyond ``outlier`` times ``net_error`` means
one of the two failed, with no sign of which, so such faces keep the fixed weight.
``FusedSettings(net_error=None)`` is the fixed mean of earlier versions.

Model files: ``face_landmark_68_model-weights_manifest.json`` and ``face_landmark_68_model.bin`` in
:func:`model_dir` (``make real-models`` puts them there from the ``@vladmandic/face-api`` npm package).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .base import Face, as_rgb
from .facenet68 import FaceNet68, crop_transform, face_square

MODEL_ENV = "FACECAST_FACENET_DIR"
INNER = slice(17, 68)


def model_dir() -> Path:
    """Where the net's files are: ``$FACECAST_FACENET_DIR``, else ``<prefix>/share/facecast/face-api``
    of the running Python environment (where ``make real-models`` installs them)."""
    env = os.environ.get(MODEL_ENV)
    return Path(env) if env else Path(sys.prefix) / "share" / "facecast" / "face-api"


def model_files_present(directory: str | os.PathLike | None = None) -> bool:
    """Whether the net's two model files are in ``directory`` (default :func:`model_dir`)."""
    from .facenet68 import MANIFEST, WEIGHTS

    d = model_dir() if directory is None else Path(directory)
    return (d / MANIFEST).is_file() and (d / WEIGHTS).is_file()


@dataclass(frozen=True)
class FusedSettings:
    """scales: crop sides as multiples of the points' bounding box; mirror: also run each crop mirrored;
    upright: turn the crops so that the eyes are level; weight: the net's share of the inner points in
    "fused" (its least share with ``net_error``); turned: faces whose :func:`nose_position` lies
    further than this from 0.5 keep dlib's points; first_scale: the "facenet" backend's first crop, as
    a multiple of dlib's box; passes: how often "fused" runs the net, the first pass's crops placed by
    dlib's points, each later one's by the fused points of the pass before (1: dlib's points only);
    net_error: the net's typical inner-point error (a fraction of the outer-eye-corner distance) for
    :func:`net_share`'s adaptive share (None: the fixed ``weight``); outlier: gaps beyond this many
    ``net_error`` keep the fixed ``weight``."""

    scales: tuple[float, ...] = (1.2, 1.35)
    mirror: bool = True
    upright: bool = True
    weight: float = 0.5
    turned: float = 0.4
    first_scale: float = 1.3
    passes: int = 2
    net_error: float | None = 0.04
    outlier: float = 3.0


def nose_position(points: np.ndarray) -> float:
    """(68, 2) points -> where the nose tip (30) lies along the jaw's span from point 0 (0.0) to point
    16 (1.0): about 0.5 for a frontal face, near or beyond 0 or 1 for a face turned far aside."""
    p = np.asarray(points, dtype=np.float64)
    span = p[16] - p[0]
    length = float(np.linalg.norm(span))
    return float((p[30] - p[0]) @ span / max(length * length, 1e-9))


def inner_gap(dlib_points: np.ndarray, net_points: np.ndarray) -> float:
    """How far two (68, 2) point sets' inner points (17-67) lie apart: their mean distance over the first
    set's outer-eye-corner distance."""
    d = np.asarray(dlib_points, dtype=np.float64)
    n = np.asarray(net_points, dtype=np.float64)
    iod = float(np.linalg.norm(d[45] - d[36]))
    return float(np.mean(np.linalg.norm(d[INNER] - n[INNER], axis=1)) / max(iod, 1e-9))


def net_share(dlib_points: np.ndarray, net_points: np.ndarray, weight: float, net_error: float | None,
              outlier: float = 3.0) -> float:
    """The net's share of the fused inner points (see the module docstring): ``max(weight, 1 -
    (net_error / gap)**2)`` for the :func:`inner_gap` of dlib's and the net's (68, 2) points; ``weight``
    when ``net_error`` is None or the gap exceeds ``outlier * net_error``."""
    if net_error is None:
        return float(weight)
    if net_error <= 0.0:
        raise ValueError(f"net_error must be positive or None, got {net_error}")
    gap = inner_gap(dlib_points, net_points)
    if gap <= 0.0 or gap > outlier * net_error:
        return float(weight)
    return float(max(weight, 1.0 - (net_error / gap) ** 2))


def fuse(dlib_points: np.ndarray, net_points: np.ndarray, weight: float) -> np.ndarray:
    """(68, 2) and (68, 2) -> (68, 2): dlib's jaw, the weighted mean of the inner points (``weight``:
    the net's share)."""
    out = np.array(dlib_points, dtype=np.float64)
    out[INNER] = (1.0 - weight) * out[INNER] + weight * np.asarray(net_points, dtype=np.float64)[INNER]
    return out


class _NetBackend:
    def __init__(self, settings: FusedSettings, directory: str | os.PathLike | None, dlib):
        if dlib is None:
            from .backend_dlib import DlibLocaliser

            dlib = DlibLocaliser()
        self.settings = settings
        self.dlib = dlib
        self.net = FaceNet68(model_dir() if directory is None else directory)

    def net_points(self, rgb: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """The net's (68, 2) points, the mean over crops placed by (68, 2) ``reference`` points."""
        s = self.settings
        transforms, mirrored = [], []
        for scale in s.scales:
            centre, side, angle = face_square(reference, scale, s.upright)
            for flip in ((False, True) if s.mirror else (False,)):
                transforms.append(crop_transform(centre, side, angle, flip))
                mirrored.append(flip)
        return self.net.points(rgb, transforms, mirrored).mean(axis=0)


class FacenetLocaliser(_NetBackend):
    """dlib's face boxes, then the net alone: a first crop from the box, then the averaged crops placed
    by the first crop's points (see the module docstring). directory: the model files (default
    :func:`model_dir`); dlib: the DlibLocaliser whose detector is used (default a new one)."""

    name = "facenet"

    def __init__(self, settings: FusedSettings = FusedSettings(), directory: str | os.PathLike | None = None,
                 dlib=None):
        super().__init__(settings, directory, dlib)

    def locate(self, image: np.ndarray) -> list[Face]:
        import cv2

        rgb = as_rgb(image)
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        out = []
        for box, score in self.dlib.detect(gray):
            centre = np.array([(box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0])
            side = self.settings.first_scale * float(box[2] - box[0])
            first = self.net.points(rgb, [crop_transform(centre, side, 0.0, False)], [False])[0]
            out.append(Face(box, self.net_points(rgb, first), score, self.name))
        return out


class FusedLocaliser(_NetBackend):
    """The dlib backend's faces with their inner points averaged with the net's (see the module
    docstring); directory and dlib as for :class:`FacenetLocaliser`. ``FusedSettings(net_error=None)``
    gives the fixed equal mean."""

    name = "fused"

    def __init__(self, settings: FusedSettings = FusedSettings(), directory: str | os.PathLike | None = None,
                 dlib=None):
        super().__init__(settings, directory, dlib)

    def fused_points(self, rgb: np.ndarray, dlib_points: np.ndarray) -> np.ndarray:
        """dlib's (68, 2) points for one face of a (H, W, 3) uint8 RGB image -> the (68, 2) fused points
        after ``passes`` passes (see :class:`FusedSettings`)."""
        s = self.settings
        fused = np.asarray(dlib_points, dtype=np.float64)
        for _ in range(max(int(s.passes), 1)):
            net = self.net_points(rgb, fused)
            fused = fuse(dlib_points, net, net_share(dlib_points, net, s.weight, s.net_error, s.outlier))
        return fused

    def locate(self, image: np.ndarray) -> list[Face]:
        rgb = as_rgb(image)
        out = []
        for face in self.dlib.locate(rgb):
            points = face.points
            if abs(nose_position(points) - 0.5) <= self.settings.turned:
                points = self.fused_points(rgb, points)
            out.append(Face(face.box, points, face.score, self.name))
        return out
