"""A capture folder: the images of every key expression from every camera, their landmarks (.pts) and a
manifest naming the key-expression set and the rig, so an enrolment can be replayed from it.

Layout (``DIR``): ``manifest.json``, ``rig.json`` (the calibrated cameras), and per key expression NN and
camera NAME ``keyNN_cam-NAME.png`` (the camera's RGB image) with ``keyNN_cam-NAME.pts`` (the landmarks the
enrolment found or the user corrected, where it got that far). No ground truth is written, so none can be
read back.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from facecast import atomic
from facecast.errors import DataError, UsageError
from facecast.geometry import Camera

from .gamer import StereoCapture, pts_path

MANIFEST = "manifest.json"
RIG_FILE = "rig.json"
CAPTURES_FORMAT = "facecast-captures"
CAPTURES_VERSION = 1
# How far two rigs' numbers may differ and still be the same rig (a JSON round trip is exact; a
# re-calibration is not).
RIG_TOLERANCE = 1e-9


def keys_hash(weights: np.ndarray) -> str:
    """sha256 of a key-expression set (k, n_aus), of its values rounded to 1e-9 (stable through JSON)."""
    w = np.round(np.asarray(weights, dtype=np.float64), 9) + 0.0  # + 0.0: no negative zeros
    h = hashlib.sha256(f"{w.shape}".encode())
    h.update(np.ascontiguousarray(w).tobytes())
    return h.hexdigest()


def image_path(directory: str | os.PathLike, key: int, camera: Camera, index: int) -> Path:
    """Where camera ``index``'s image of key expression ``key`` lives in a capture folder."""
    return pts_path(Path(directory), key, camera, index).with_suffix(".png")


@dataclass(frozen=True, eq=False)
class CaptureFolder:
    """What a capture folder's manifest says. weights: (k, n_aus) the key expressions asked for;
    cameras: the rig; source: where the images came from ("synthetic", "cameras", ...);
    fit_rng_state: the state of the seeded generator the enrolment's fits started from (None when not
    recorded), so a replay draws the same numbers."""

    directory: Path
    weights: np.ndarray
    cameras: tuple[Camera, ...]
    source: str
    fit_rng_state: dict | None = None

    @property
    def k(self) -> int:
        return int(self.weights.shape[0])


def write_captures(directory: str | os.PathLike, captures: Sequence[StereoCapture], weights: np.ndarray,
                   source: str, fit_rng: np.random.Generator | None = None) -> Path:
    """Write every capture's images (PNG), the rig and the manifest into ``directory`` -> the manifest.

    captures: one StereoCapture per key expression, weights: (k, n_aus) the key expressions asked for;
    fit_rng: the generator the fits will use, recorded as it is now (not advanced)."""
    from facecast.capture.rig import Rig, save_rig

    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or len(captures) != w.shape[0]:
        raise DataError(f"{len(captures)} captures for key expressions of shape {w.shape}")
    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create the capture folder {d}: {exc.strerror}") from None
    cameras = tuple(captures[0].cameras)
    files = []
    for i, cap in enumerate(captures):
        row = []
        for c, (cam, img) in enumerate(zip(cap.cameras, cap.images, strict=True)):
            p = image_path(d, i, cam, c)
            arr = np.asarray(img)
            ok, data = cv2.imencode(".png", arr[..., ::-1] if arr.ndim == 3 else arr)
            if not ok:
                raise DataError(f"cannot encode the capture {p.name} as PNG")
            atomic.write_bytes(p, data.tobytes())
            row.append(p.name)
        files.append(row)
    save_rig(Rig(cameras=cameras, name="captures"), d / RIG_FILE)
    manifest = {"format": CAPTURES_FORMAT, "version": CAPTURES_VERSION, "source": str(source),
                "k": int(w.shape[0]), "keys_sha256": keys_hash(w), "weights": w.tolist(),
                "rig": RIG_FILE, "rig_sha256": hashlib.sha256((d / RIG_FILE).read_bytes()).hexdigest(),
                "files": files}
    if fit_rng is not None:
        manifest["fit_rng_state"] = fit_rng.bit_generator.state
    atomic.write_text(d / MANIFEST, json.dumps(manifest, indent=1))
    return d / MANIFEST


def read_manifest(directory: str | os.PathLike) -> CaptureFolder:
    """The manifest and rig of a capture folder; DataError saying what is wrong when they are not there
    or malformed."""
    from facecast.capture.rig import load_rig

    d = Path(directory)
    path = d / MANIFEST
    if not d.is_dir():
        raise DataError(f"capture folder {d} does not exist; enrol once to write one (its captures/ folder)")
    try:
        m = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path} does not exist: {d} is not a capture folder") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path} is not readable JSON ({exc})") from None
    if not isinstance(m, dict) or m.get("format") != CAPTURES_FORMAT:
        raise DataError(f"{path} is not a capture manifest (expected \"format\": \"{CAPTURES_FORMAT}\")")
    if m.get("version") != CAPTURES_VERSION:
        raise DataError(f"{path}: version {m.get('version')!r} is not supported "
                        f"(expected {CAPTURES_VERSION})")
    try:
        weights = np.array(m["weights"], dtype=np.float64)
        rig_name = str(m.get("rig", RIG_FILE))
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{path}: malformed key expressions ({exc})") from None
    if weights.ndim != 2 or weights.shape[0] != m.get("k") or m.get("keys_sha256") != keys_hash(weights):
        raise DataError(f"{path}: the key expressions do not match their hash; the manifest was edited or "
                        "damaged, write the folder again")
    if Path(rig_name).name != rig_name:
        raise DataError(f"{path}: the rig must be a file in the folder, got {rig_name!r}")
    rig = load_rig(d / rig_name)
    state = m.get("fit_rng_state")
    return CaptureFolder(directory=d, weights=weights, cameras=rig.cameras, source=str(m.get("source", "")),
                         fit_rng_state=state if isinstance(state, dict) else None)


def same_cameras(a: Sequence[Camera], b: Sequence[Camera], tol: float = RIG_TOLERANCE) -> bool:
    """Whether two rigs have the same cameras: names, image sizes, K, R, t and distortion."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        if (x.name, x.width, x.height) != (y.name, y.width, y.height):
            return False
        for u, v in ((x.K, y.K), (x.R, y.R), (x.t, y.t)):
            if not np.allclose(u, v, rtol=0.0, atol=tol):
                return False
        if x.dist.shape != y.dist.shape or not np.allclose(x.dist, y.dist, rtol=0.0, atol=tol):
            return False
    return True


def read_captures(directory: str | os.PathLike, weights: np.ndarray,
                  cameras: Sequence[Camera] | None = None) -> tuple[CaptureFolder, list[StereoCapture]]:
    """The captures of a folder for a run whose key expressions are ``weights`` (k, n_aus) and whose rig
    is ``cameras`` (None: the folder's own rig). -> (manifest, one StereoCapture per key expression, RGB
    images, no ground truth).

    A folder made for other key expressions or another rig is refused (DataError), and so is a missing or
    unreadable image, naming the file."""
    folder = read_manifest(directory)
    w = np.asarray(weights, dtype=np.float64)
    if folder.weights.shape != w.shape or keys_hash(w) != keys_hash(folder.weights):
        raise DataError(f"the capture folder {folder.directory} was taken for other key expressions "
                        f"({folder.k} of {folder.weights.shape[1]} action units, this run has {w.shape[0]} "
                        f"of {w.shape[1]}, or the same number with other weights); enrol with the avatars, "
                        "--k and --selector it was captured for, or capture again")
    if cameras is not None and not same_cameras(folder.cameras, cameras):
        raise DataError(f"the capture folder {folder.directory} was taken with another rig than this run's "
                        f"(its {RIG_FILE}: cameras {[c.name for c in folder.cameras]}); give the rig it was "
                        "taken with, or none to use the folder's")
    cams = tuple(cameras) if cameras is not None else folder.cameras
    captures = []
    for i in range(folder.k):
        images = []
        for c, cam in enumerate(cams):
            images.append(_read_image(image_path(folder.directory, i, cam, c), cam))
        captures.append(StereoCapture(images=tuple(images), cameras=cams))
    return folder, captures


def _read_image(path: Path, camera: Camera) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"capture image {path} is missing; the capture folder is incomplete, capture again")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"capture image {path} is not a readable image; replace it or capture again")
    if img.shape[:2] != (camera.height, camera.width):
        raise DataError(f"capture image {path} is {img.shape[1]}x{img.shape[0]}, but camera {camera.name!r} "
                        f"takes {camera.width}x{camera.height}")
    return np.ascontiguousarray(img[..., ::-1])


def fit_rng(folder: CaptureFolder, fallback: np.random.Generator) -> np.random.Generator:
    """The generator a replay's fits use: the recorded one where the manifest has it, else ``fallback``."""
    if folder.fit_rng_state is None:
        return fallback
    rng = np.random.default_rng()
    try:
        rng.bit_generator.state = folder.fit_rng_state
    except (TypeError, ValueError, KeyError) as exc:
        raise DataError(f"{folder.directory / MANIFEST}: malformed fit_rng_state ({exc})") from None
    return rng


def write_used_landmarks(directory: str | os.PathLike, captures: Sequence[StereoCapture],
                         located: Sequence) -> None:
    """Write the landmarks an enrolment used (``located``: one enroll.gamer.Localised per capture) as the
    folder's .pts files, beside the images."""
    from facecast.pts import write_pts

    for i, (cap, loc) in enumerate(zip(captures, located, strict=True)):
        for c, cam in enumerate(cap.cameras):
            write_pts(pts_path(Path(directory), i, cam, c), loc.landmarks2d[c])


def browser_review(viewer, timeout: float | None = None, announce=None):
    """The ``review`` step of enroll.enrolment.enrol_player for ``--fine-tune browser``: every capture's
    images and .pts landmarks are offered on ``viewer``'s (a facecast.web.LiveView) ``/review`` page; each
    change the user makes is written to its .pts file at once; the step returns when the user accepts.
    ``announce(url)`` is called once the page is open."""
    from facecast.pts import read_pts
    from facecast.web import ReviewItem

    def review(directory: Path, captures: Sequence[StereoCapture]) -> None:
        items, paths = [], {}
        for i, cap in enumerate(captures):
            for c, (cam, img) in enumerate(zip(cap.cameras, cap.images, strict=True)):
                p = pts_path(Path(directory), i, cam, c)
                name = f"key{i:02d}_cam{c}"
                arr = np.asarray(img)
                rgb = cv2.cvtColor(arr, cv2.COLOR_GRAY2RGB) if arr.ndim == 2 else arr
                items.append(ReviewItem(name=name, group=f"key {i:02d}", label=f"cam-{cam.name or c}",
                                        rgb=np.ascontiguousarray(rgb, dtype=np.uint8), points=read_pts(p)))
                paths[name] = p

        def on_save(name: str, points: np.ndarray) -> None:
            from facecast.pts import write_pts

            write_pts(paths[name], points)

        viewer.open_review(items, on_save)
        if announce is not None:
            announce(viewer.url + "review")
        viewer.wait_review(timeout)

    return review
