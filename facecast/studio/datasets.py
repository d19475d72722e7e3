"""Synthetic datasets on disk: PNG images, iBUG .pts landmarks and JSON ground truth, and their reader.

Kinds: ``learning`` (identities x frontal/profile x expressions, the generic
model's training set), ``multiview`` (the paper's test database: yaw sweeps seen by the three-camera
rig), ``expressions`` (the H-database: one actor, frontal, no rigid motion) and ``gamer`` (a
held-out identity performing a scripted sequence seen by the rig).

Every image ``fNNNNNN_VIEW.png`` has ``fNNNNNN_VIEW.pts`` and ``fNNNNNN_VIEW.json``; each file is
written to a temporary name in the same folder and renamed, and the JSON goes last, so a frame whose
three files exist is complete and a rerun skips it. ``dataset.json`` at the top is the index.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path

import cv2
import numpy as np

from .. import atomic
from ..capture.rig import Rig
from ..errors import DataError, UsageError
from ..geometry import PIVOT_BEHIND_FACE, Camera, euler_to_matrix
from ..progress import Progress
from ..pts import write_pts
from .expressions import N_TRAJECTORY_AUS
from .rig import make_rig
from .scene import BACKGROUNDS, Scene, render_view, sample_scene

KINDS = ("learning", "multiview", "expressions", "gamer")
INDEX_NAME = "dataset.json"
INDEX_FORMAT = "facecast-dataset"
INDEX_VERSION = 1

# Identity streams per kind: identities of different kinds never share a seed, whatever --seed is,
# so multiview's test subjects and the gamer are held out from learning's.
_STREAMS = {"learning": 11, "multiview": 12, "expressions": 13, "gamer": 14}
_RENDER_STREAM = 101

DEFAULT_COUNTS = {
    "learning": {"identities": 40, "expressions": 6, "frames": 0},
    "multiview": {"identities": 10, "expressions": 0, "frames": 60},
    "expressions": {"identities": 1, "expressions": 0, "frames": 4000},
    "gamer": {"identities": 1, "expressions": 0, "frames": 0},  # 0: the script plus 240 frames of free play
}

# The rotation pivot sits PIVOT_BEHIND_FACE behind the face's landmark centroid (a neck-like axis) and
# this far above it, and lands on the world origin, where the rig is aimed: the face is centred just
# below the image centre, so the skull above it stays in the picture.
PIVOT_ABOVE_FACE_M = 0.015


@dataclass(frozen=True)
class DatasetOptions:
    """What to write. Counts of 0 mean the kind's default (DEFAULT_COUNTS); background "random" or a kind."""

    kind: str
    seed: int = 0
    identities: int = 0
    expressions: int = 0
    frames: int = 0
    width: int = 320
    height: int = 240
    angle_deg: float = 25.0
    radius: float = 0.7
    focal_px: float | None = None
    background: str = "random"

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise UsageError(f"unknown dataset kind {self.kind!r}; choose one of {', '.join(KINDS)}")
        for name in ("identities", "expressions", "frames"):
            if int(getattr(self, name)) < 0:
                raise UsageError(f"--{name} must be >= 0 (0 = the default), got {getattr(self, name)}")
        if self.width < 16 or self.height < 16:
            raise UsageError(f"image size must be at least 16x16, got {self.width}x{self.height}")
        if self.background != "random" and self.background not in BACKGROUNDS:
            raise UsageError(f"unknown background {self.background!r}; "
                             f"choose random or one of {', '.join(BACKGROUNDS)}")
        defaults = DEFAULT_COUNTS[self.kind]
        for name in ("identities", "expressions", "frames"):
            object.__setattr__(self, name, int(getattr(self, name)) or defaults[name])
        object.__setattr__(self, "seed", int(self.seed))
        # Validates angle, radius and focal length with a clear message.
        make_rig(3, self.angle_deg, self.radius, self.width, self.height, self.focal_px)

    def to_dict(self) -> dict:
        return asdict(self)

    def rig(self) -> Rig:
        return make_rig(3, self.angle_deg, self.radius, self.width, self.height, self.focal_px,
                        name="studio")


@dataclass(frozen=True, eq=False)
class Shot:
    """One image of a frame: view label, camera, head angles (pitch, yaw, roll in radians) and the
    world point the head's pivot sits on; the pose follows from the head (see pose_about_pivot)."""

    view: str
    camera: Camera
    angles: tuple[float, float, float]
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def pose(self, pivot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return pose_about_pivot(pivot, *self.angles, offset=self.offset)


@dataclass(frozen=True, eq=False)
class FrameSpec:
    """Everything needed to render one (possibly multi-camera) frame; weights: (n_action_units,)."""

    frame: int
    identity: int
    weights: np.ndarray
    scene: Scene
    shots: tuple[Shot, ...]


@dataclass(frozen=True, eq=False)
class Sample:
    """One image of a dataset with its ground truth.

    image: (h, w, 3) uint8 RGB (None when read without images); landmarks2d: (68, 2) pixels;
    landmarks3d_head, landmarks3d_world: (68, 3) metres; visibility: (68,) bool; camera: Camera;
    R: (3, 3), t: (3,) head pose; pitch, yaw, roll: radians; au_weights, identity: dicts.
    """

    name: str
    image: np.ndarray | None
    landmarks2d: np.ndarray
    landmarks3d_head: np.ndarray
    landmarks3d_world: np.ndarray
    visibility: np.ndarray
    camera: Camera
    R: np.ndarray
    t: np.ndarray
    pitch: float
    yaw: float
    roll: float
    au_weights: dict
    identity: dict
    frame: int
    view: str
    kind: str
    meta: dict = field(default_factory=dict)


# ---------------------------------------------------------------- planning (pure, no I/O)

def identity_rng(kind: str, seed: int, index: int) -> np.random.Generator:
    """The generator of identity ``index`` of a ``kind`` dataset: one stream per kind, so the
    learning, expressions and gamer sets never share a person."""
    return np.random.default_rng([_STREAMS[kind], seed, index])


def head_pivot(neutral_landmarks: np.ndarray) -> np.ndarray:
    """(3,) head-frame point the head turns about: behind the face's landmark centroid.

    neutral_landmarks: (68, 3) head frame.
    """
    lm = np.asarray(neutral_landmarks, dtype=np.float64)
    return lm.mean(axis=0) + np.array([0.0, PIVOT_ABOVE_FACE_M, -PIVOT_BEHIND_FACE])


def pose_about_pivot(pivot: np.ndarray, pitch: float, yaw: float, roll: float,
                     offset=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Head pose (R (3, 3), t (3,)) turning the head about ``pivot``, which lands on the world ``offset``."""
    R = euler_to_matrix(pitch, yaw, roll)
    return R, np.asarray(offset, dtype=np.float64) - R @ np.asarray(pivot, dtype=np.float64)


def _shot(pitch: float, yaw: float, roll: float, view: str, camera: Camera, offset=(0.0, 0.0, 0.0)) -> Shot:
    return Shot(view=view, camera=camera, angles=(float(pitch), float(yaw), float(roll)),
                offset=tuple(float(x) for x in offset))


def _smooth_noise(n: int, rng: np.random.Generator, amplitude: float, cycles: float = 2.0) -> np.ndarray:
    """(n,) a smooth random wiggle of about +-amplitude: a few low-frequency sinusoids."""
    s = np.linspace(0.0, 1.0, n)
    out = np.zeros(n)
    for k in range(1, 4):
        out += rng.normal(0.0, 1.0) / k * np.sin(2 * np.pi * (cycles * k * s / 2.0 + rng.uniform()))
    return amplitude * out / 1.5


def _random_expression(rng: np.random.Generator, named: dict, n_aus: int) -> np.ndarray:
    if named and rng.uniform() < 0.6:
        w = np.asarray(list(named.values())[int(rng.integers(len(named)))], dtype=np.float64)
        return np.clip(w * rng.uniform(0.5, 1.0), 0.0, 1.0)
    w = np.zeros(n_aus)
    idx = rng.choice(min(n_aus, N_TRAJECTORY_AUS), size=int(rng.integers(1, 4)), replace=False)
    w[idx] = rng.uniform(0.2, 1.0, len(idx))
    return w


def _gamer_script(named: dict, n_aus: int, ramp: int = 6, hold: int = 6) -> np.ndarray:
    """(n, n_aus): neutral, then each named expression eased in, held and eased out."""
    rows = [np.zeros((ramp, n_aus))]
    ease = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, ramp))
    for w in named.values():
        w = np.asarray(w, dtype=np.float64)
        rows += [ease[:, None] * w, np.repeat(w[None], hold, 0), ease[::-1, None] * w]
    return np.concatenate(rows)


class StudioModels:
    """The head-model side of the studio, imported lazily so rigs and readers stay light.

    head: a module like facecast.studio.head (sample_identity, make_head); expressions: one like
    facecast.studio.expressions (ACTION_UNITS, expression_trajectory, named_expressions, weights_to_dict);
    avatars: one like facecast.studio.avatars (AVATAR_NAMES, make_avatar), imported on first use;
    gamer: a ready head (a photo-real HeadModel, facecast.studio.photo) that stands in for every
    identity, or None for the seeded heads.
    """

    def __init__(self, head=None, expressions=None, avatars=None, gamer=None):
        if head is None:
            from . import head
        if expressions is None:
            from . import expressions
        self.head = head
        self.expr = expressions
        self._avatars = avatars
        self.gamer = gamer
        self.n_aus = len(expressions.ACTION_UNITS)
        self._named = None

    @property
    def avatars(self):
        if self._avatars is None:
            from . import avatars
            self._avatars = avatars
        return self._avatars

    @property
    def named(self) -> dict:
        if self._named is None:
            self._named = dict(self.expr.named_expressions())
        return self._named

    def pivot(self, model) -> np.ndarray:
        return head_pivot(model.landmarks(np.zeros(self.n_aus)))

    def model_for(self, identity):
        """The head of a seeded identity, or the gamer when there is one."""
        return self.gamer if self.gamer is not None else self.head.make_head(identity)


def plan(options: DatasetOptions, studio: StudioModels) -> list[FrameSpec]:
    """The frames of a dataset, deterministic from options (no head is built, nothing is written)."""
    o = options
    rig = o.rig()
    centre = rig.cameras[1]
    n_aus = studio.n_aus
    n_ident = o.identities if o.kind in ("learning", "multiview") else 1
    frames: list[FrameSpec] = []
    rng_for = lambda i: np.random.default_rng([_STREAMS[o.kind], o.seed, 7919, i])  # noqa: E731
    if o.kind == "learning":
        for i in range(n_ident):
            rng = rng_for(i)
            for e in range(o.expressions):
                w = np.zeros(n_aus) if e == 0 else _random_expression(rng, studio.named, n_aus)
                scene = sample_scene(rng, o.background)
                off = rng.normal(0.0, 0.01, 3)
                frontal = _shot(*np.radians(rng.normal(0.0, [4.0, 4.0, 3.0])), "frontal", centre, off)
                side = rng.choice([-1.0, 1.0]) * rng.uniform(55.0, 90.0)
                pr = np.radians([rng.normal(0.0, 5.0), side, rng.normal(0.0, 3.0)])
                profile = _shot(*pr, "profile", centre, off)
                frames.append(FrameSpec(len(frames), i, w, scene, (frontal, profile)))
    elif o.kind == "multiview":
        for i in range(n_ident):
            rng = rng_for(i)
            scene = sample_scene(rng, o.background)  # steady light through a sequence (sec. 3.2.1)
            n = o.frames
            weights = np.asarray(studio.expr.expression_trajectory(n, rng), dtype=np.float64)
            yaw = np.radians(np.linspace(-90.0, 90.0, n))
            pitch = np.radians(_smooth_noise(n, rng, 6.0))
            roll = np.radians(_smooth_noise(n, rng, 4.0))
            for k in range(n):
                shots = tuple(_shot(pitch[k], yaw[k], roll[k], cam.name, cam) for cam in rig.cameras)
                frames.append(FrameSpec(len(frames), i, weights[k], scene, shots))
    elif o.kind == "expressions":
        rng = rng_for(0)
        scene = sample_scene(rng, "plain" if o.background == "random" else o.background)
        weights = np.asarray(studio.expr.expression_trajectory(o.frames, rng), dtype=np.float64)
        shot = _shot(0.0, 0.0, 0.0, "frontal", centre)
        for k in range(o.frames):
            frames.append(FrameSpec(k, 0, weights[k], scene, (shot,)))
    else:  # gamer
        rng = rng_for(0)
        scene = sample_scene(rng, "cluttered" if o.background == "random" else o.background)
        script = _gamer_script(studio.named, n_aus)
        n = o.frames or len(script) + 240
        free = np.asarray(studio.expr.expression_trajectory(max(n - len(script), 1), rng), dtype=np.float64)
        weights = np.concatenate([script, free])[:n]
        # Small head motion while imitating the key expressions, free movement afterwards.
        free_play = np.clip((np.arange(n) - len(script)) / 25.0, 0.0, 1.0)  # a one-second blend
        yaw = (1 - free_play) * _smooth_noise(n, rng, 5.0, 3.0) + free_play * _smooth_noise(n, rng, 40.0, 3.0)
        pitch = _smooth_noise(n, rng, 8.0, 4.0)
        roll = _smooth_noise(n, rng, 5.0, 3.0)
        for k in range(n):
            a = np.radians([pitch[k], yaw[k], roll[k]])
            shots = tuple(_shot(*a, cam.name, cam) for cam in rig.cameras)
            frames.append(FrameSpec(k, 0, weights[k], scene, shots))
    return frames


# ---------------------------------------------------------------- writing

def _atomic_write(path: Path, data: bytes) -> None:
    atomic.write_bytes(path, data)


def _atomic_json(path: Path, obj) -> None:
    _atomic_write(path, json.dumps(obj, separators=(",", ":")).encode("utf-8"))


def _stem(frame: int, view: str) -> str:
    return f"f{frame:06d}_{view}"


def _to_jsonable(obj):
    if is_dataclass(obj) and not isinstance(obj, type):
        obj = asdict(obj)
    if isinstance(obj, dict):
        return {str(k): _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def identity_dict(identity) -> dict:
    """An Identity as plain JSON data."""
    if hasattr(identity, "to_dict"):
        return _to_jsonable(identity.to_dict())
    return _to_jsonable(identity)


def _prepare_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file; give a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-probe.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"cannot write to --out {out} ({exc.strerror}); "
                         "choose a writable directory") from exc


def _check_index(out: Path, options: DatasetOptions, gamer: str | None = None) -> None:
    index = out / INDEX_NAME
    if not index.exists():
        return
    try:
        old = json.loads(index.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UsageError(f"{index} is unreadable ({exc}); delete it or choose another --out") from exc
    if (not isinstance(old, dict) or old.get("options") != _to_jsonable(options.to_dict())
            or old.get("gamer") != gamer):
        raise UsageError(f"{out} already holds a different dataset ({old.get('kind')!r}, seed "
                         f"{old.get('seed')!r}, gamer {old.get('gamer')!r}); choose another --out or "
                         "delete it")


def _frame_complete(out: Path, spec: FrameSpec) -> bool:
    for shot in spec.shots:
        stem = _stem(spec.frame, shot.view)
        if not all((out / f"{stem}{ext}").is_file() for ext in (".png", ".pts", ".json")):
            return False
    return True


def _write_frame(out: Path, spec: FrameSpec, kind: str, model, pivot: np.ndarray, identity_meta: dict,
                 weights_dict: dict, seed: int) -> None:
    rng = np.random.default_rng([_STREAMS[kind], seed, _RENDER_STREAM, spec.frame])
    mesh = model.mesh(spec.weights)
    for shot in spec.shots:
        R, t = shot.pose(pivot)
        view = render_view(model, spec.weights, R, t, shot.camera, spec.scene, rng, mesh=mesh)
        stem = _stem(spec.frame, shot.view)
        ok, png = cv2.imencode(".png", cv2.cvtColor(view.image, cv2.COLOR_RGB2BGR))
        if not ok:
            raise DataError(f"could not encode {stem}.png")
        _atomic_write(out / f"{stem}.png", png.tobytes())
        write_pts(out / f"{stem}.pts", view.landmarks2d)
        pitch, yaw, roll = shot.angles
        meta = {
            "kind": kind, "frame": spec.frame, "view": shot.view, "identity_index": spec.identity,
            "image": f"{stem}.png", "pts": f"{stem}.pts",
            "landmarks2d": np.round(view.landmarks2d, 5).tolist(),
            "landmarks3d_head": np.round(view.landmarks_head, 7).tolist(),
            "landmarks3d_world": np.round(view.landmarks_world, 7).tolist(),
            "visibility": view.visibility.tolist(),
            "camera": shot.camera.to_dict(),
            "head_pose": {"R": R.tolist(), "t": t.tolist(),
                          "pitch": pitch, "yaw": yaw, "roll": roll},
            "au_weights": weights_dict,
            "identity": identity_meta,
            "scene": spec.scene.to_dict(),
        }
        _atomic_json(out / f"{stem}.json", meta)


def _clean_temporaries(out: Path) -> None:
    """Remove what an interrupted run left: our temporary names never look like finished files."""
    for p in out.iterdir():
        if p.name.endswith(".tmp") and (p.name.startswith(".f") or p.name.startswith("f")
                                        or p.name.startswith(f".{INDEX_NAME}")):
            p.unlink(missing_ok=True)


def write_dataset(out: str | os.PathLike, options: DatasetOptions, quiet: bool = False,
                  studio: StudioModels | None = None) -> dict:
    """Write (or finish) a dataset in ``out``; returns the index that is written as dataset.json.

    Frames already complete on disk are skipped, so an interrupted run continues where it stopped.
    studio: the head and expression models (default: facecast.studio.head and .expressions).
    """
    out = Path(out)
    _prepare_dir(out)
    studio = studio if studio is not None else StudioModels()
    gamer = studio.gamer.name if studio.gamer is not None else None
    _check_index(out, options, gamer)
    _clean_temporaries(out)
    n_ident = options.identities if options.kind in ("learning", "multiview") else 1
    identities = [studio.head.sample_identity(identity_rng(options.kind, options.seed, i))
                  for i in range(n_ident)]
    if studio.gamer is not None:
        identities = [studio.gamer.identity] * n_ident
    models: dict[int, tuple[object, np.ndarray]] = {}

    def model_of(i: int):
        if i not in models:
            models.clear()  # frames come grouped by identity; keep one head at a time
            m = studio.model_for(identities[i])
            models[i] = (m, studio.pivot(m))
        return models[i]

    frames = plan(options, studio)
    files = [f"{_stem(f.frame, s.view)}.png" for f in frames for s in f.shots]
    index = {"format": INDEX_FORMAT, "version": INDEX_VERSION, "kind": options.kind, "seed": options.seed,
             "options": _to_jsonable(options.to_dict()), "complete": False,
             "counts": {"frames": len(frames), "images": len(files), "identities": n_ident,
                        "views": sorted({s.view for f in frames for s in f.shots})},
             "action_units": list(studio.expr.ACTION_UNITS), "files": files}
    if gamer is not None:
        index["gamer"] = gamer
    _atomic_json(out / INDEX_NAME, index)
    id_meta = [identity_dict(ident) for ident in identities]
    if gamer is not None:
        id_meta = [{**m, "gamer": gamer} for m in id_meta]
    skipped = 0
    with Progress(len(frames), f"studio dataset {options.kind}", quiet=quiet) as bar:
        for spec in frames:
            if _frame_complete(out, spec):
                skipped += 1
            else:
                model, pivot = model_of(spec.identity)
                _write_frame(out, spec, options.kind, model, pivot, id_meta[spec.identity],
                             _to_jsonable(studio.expr.weights_to_dict(spec.weights)), options.seed)
            bar.advance()
    index["complete"] = True
    index["counts"]["skipped_existing_frames"] = skipped
    _atomic_json(out / INDEX_NAME, index)
    return index


# ---------------------------------------------------------------- reading

def dataset_info(directory: str | os.PathLike) -> dict:
    """The index (dataset.json) of a dataset directory; DataError when it is missing or malformed."""
    path = Path(directory) / INDEX_NAME
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise DataError(f"{directory} has no {INDEX_NAME}; write a dataset with "
                        "'facecast studio dataset KIND --out DIR'") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path} is not readable JSON ({exc})") from exc
    if (not isinstance(info, dict) or info.get("format") != INDEX_FORMAT
            or not isinstance(info.get("files"), list)):
        raise DataError(f"{path} is not a facecast dataset index")
    if info.get("version") != INDEX_VERSION:
        raise DataError(f"{path}: dataset version {info.get('version')!r} is not supported")
    return info


def read_sample(directory: str | os.PathLike, image_name: str, load_image: bool = True) -> Sample:
    """One image of a dataset and its JSON ground truth."""
    root = Path(directory)
    js = (root / image_name).with_suffix(".json")
    try:
        m = json.loads(js.read_text())
        pose = m["head_pose"]
        sample = Sample(
            name=Path(image_name).stem, image=None,
            landmarks2d=np.asarray(m["landmarks2d"], dtype=np.float64).reshape(68, 2),
            landmarks3d_head=np.asarray(m["landmarks3d_head"], dtype=np.float64).reshape(68, 3),
            landmarks3d_world=np.asarray(m["landmarks3d_world"], dtype=np.float64).reshape(68, 3),
            visibility=np.asarray(m["visibility"], dtype=bool).reshape(68),
            camera=Camera.from_dict(m["camera"]),
            R=np.asarray(pose["R"], dtype=np.float64).reshape(3, 3),
            t=np.asarray(pose["t"], dtype=np.float64).reshape(3),
            pitch=float(pose["pitch"]), yaw=float(pose["yaw"]), roll=float(pose["roll"]),
            au_weights=dict(m["au_weights"]), identity=dict(m["identity"]), frame=int(m["frame"]),
            view=str(m["view"]), kind=str(m["kind"]), meta=m)
    except FileNotFoundError as exc:
        raise DataError(f"{js} is missing; rerun the dataset command to finish the dataset") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{js}: malformed ground truth ({exc!r})") from exc
    if load_image:
        img = cv2.imread(str(root / image_name), cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"{root / image_name} is missing or not a readable PNG")
        sample = Sample(**{**sample.__dict__, "image": cv2.cvtColor(img, cv2.COLOR_BGR2RGB)})
    return sample


def read_dataset(directory: str | os.PathLike, load_images: bool = True, views=None,
                 allow_incomplete: bool = False) -> Iterator[Sample]:
    """Yield the samples of a dataset directory in index order.

    views: None for all, or a collection of view names ("frontal", "profile", "left", ...).
    An unfinished dataset is a DataError unless allow_incomplete (then only finished images come).
    """
    info = dataset_info(directory)
    root = Path(directory)
    if not info.get("complete") and not allow_incomplete:
        raise DataError(f"the dataset in {directory} is unfinished; rerun the same 'facecast studio "
                        "dataset' command to complete it")
    for name in info["files"]:
        view = name[:-4].split("_", 1)[1] if "_" in name else ""
        if views is not None and view not in views:
            continue
        if allow_incomplete and not (root / name).with_suffix(".json").is_file():
            continue
        yield read_sample(root, name, load_images)
