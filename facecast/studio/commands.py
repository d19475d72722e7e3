"""``facecast studio dataset | sheet | clip``: datasets on disk, the contact sheet and a multi-camera clip."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import cv2
import numpy as np

from .. import atomic
from ..draw import draw_landmarks
from ..errors import RenderError, UsageError
from ..geometry import Camera
from ..progress import Progress

SHEET_BACKGROUND = (236, 236, 232)


# ---------------------------------------------------------------- drawing helpers

def _label(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.45,
           color=(30, 30, 30)) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def _atomic_png(path: Path, rgb: np.ndarray) -> None:
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RenderError(f"could not encode {path}")
    _writable_parent(path)
    try:
        atomic.write_bytes(path, data.tobytes())
    except OSError as exc:
        raise UsageError(f"cannot write {path} ({exc.strerror})") from exc


def _writable_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create the folder of {path} ({exc.strerror})") from exc
    if path.is_dir():
        raise UsageError(f"--out {path} is a directory; give a file name")


def _pick_expressions(named: dict, n: int) -> list[str]:
    """Up to ``n`` expressive named expressions, preferring the classic ones."""
    names = list(named)
    wanted = ("smile", "surprise", "jaw", "open", "blink", "close", "angry", "pucker", "sad", "disgust")
    picked: list[str] = []
    for key in wanted:
        for nm in names:
            if key in nm.lower() and nm not in picked and len(picked) < n:
                picked.append(nm)
                break
    for nm in names:
        if len(picked) >= n:
            break
        if nm not in picked and "neutral" not in nm.lower():
            picked.append(nm)
    return picked


def _cell_camera(neutral_landmarks: np.ndarray, head_top_y: float, pivot: np.ndarray, cell: int,
                 distance: float = 0.7) -> Camera:
    """A camera framing a head posed about ``pivot`` (placed on the world origin).

    The eye centres (iBUG 36-41, 42-47) come a fifth of the cell apart unless the crown-to-chin
    span would not fit in 85 % of the cell; the view is centred between the crown and the chin.
    """
    lm = np.asarray(neutral_landmarks, dtype=np.float64)
    d_eye = float(np.linalg.norm(lm[42:48].mean(axis=0) - lm[36:42].mean(axis=0))) or 0.064
    chin_y = float(lm[8, 1])
    span = max(head_top_y - chin_y, 1e-3)
    f = min(0.2 * cell * distance / d_eye, 0.85 * cell * distance / span)
    mid = 0.5 * (head_top_y + chin_y) - float(pivot[1])
    return Camera.look_at((0.0, mid, distance), (0.0, mid, 0.0), f, cell, cell)


# ---------------------------------------------------------------- contact sheet

def make_sheet(n_identities: int = 4, seed: int = 0, cell: int = 200, quiet: bool = False,
               studio=None) -> np.ndarray:
    """The contact sheet, (H, W, 3) uint8 RGB.

    Rows: ``n_identities`` seeded human identities, then every avatar. Columns: neutral and named
    expressions seen frontally, two at three-quarter view (yaw 40 deg), neutral in profile (yaw 85 deg).
    Landmarks are drawn: visible green, occluded red. studio: a datasets.StudioModels (default: the
    real heads, expressions and avatars); its gamer, when set, gets the first row.
    """
    from .datasets import StudioModels, head_pivot, pose_about_pivot
    from .scene import Scene, render_view

    if n_identities < 0 or cell < 64:
        raise UsageError("the sheet needs --identities >= 0 and --cell >= 64")
    studio = studio if studio is not None else StudioModels()
    head, avatars = studio.head, studio.avatars
    n_aus = studio.n_aus
    named = studio.named
    exprs = _pick_expressions(named, 4)
    columns: list[tuple[str, np.ndarray, float]] = [("neutral", np.zeros(n_aus), 0.0)]
    columns += [(nm, np.asarray(named[nm], dtype=np.float64), 0.0) for nm in exprs]
    if exprs:
        columns.append((f"{exprs[0]} 3/4", np.asarray(named[exprs[0]], dtype=np.float64), 40.0))
    columns += [("neutral 3/4", np.zeros(n_aus), -40.0), ("profile", np.zeros(n_aus), 85.0)]

    rows: list[tuple[str, object]] = []
    for i in range(n_identities):
        ident = head.sample_identity(np.random.default_rng([seed, 21, i]))
        rows.append((f"person {i + 1}", ident))
    rows += [(name, None) for name in avatars.AVATAR_NAMES]
    if studio.gamer is not None:
        rows.insert(0, (studio.gamer.name[:14], studio.gamer))

    label_w, header_h = 110, 34
    sheet = np.empty((header_h + cell * len(rows), label_w + cell * len(columns), 3), np.uint8)
    sheet[:] = SHEET_BACKGROUND
    for c, (title, _w, yaw) in enumerate(columns):
        text = title if yaw == 0 or "3/4" in title or title == "profile" else f"{title} {yaw:g}"
        _label(sheet, text[:22], (label_w + c * cell + 6, header_h - 12))
    scene = Scene()
    rng = np.random.default_rng(seed)
    with Progress(len(rows) * len(columns), "studio sheet", quiet=quiet) as bar:
        for r, (title, ident) in enumerate(rows):
            if ident is None:
                model = avatars.make_avatar(title)
            elif ident is studio.gamer:
                model = studio.gamer
            else:
                model = head.make_head(ident)
            neutral = np.asarray(model.landmarks(np.zeros(n_aus)), dtype=np.float64)
            pivot = head_pivot(neutral)
            top = float(np.asarray(model.vertices(np.zeros(n_aus)))[:, 1].max())
            cam = _cell_camera(neutral, top, pivot, cell)
            y0 = header_h + r * cell
            _label(sheet, title, (8, y0 + cell // 2))
            for c, (_t, weights, yaw) in enumerate(columns):
                R, t = pose_about_pivot(pivot, 0.0, np.radians(yaw), 0.0)
                view = render_view(model, weights, R, t, cam, scene, rng)
                img = draw_landmarks(view.image, view.landmarks2d, view.visibility)
                x0 = label_w + c * cell
                sheet[y0:y0 + cell, x0:x0 + cell] = img
                bar.advance()
    # Thin grid lines between cells.
    sheet[header_h::cell][:, label_w:] = 255
    sheet[header_h:, label_w::cell] = 255
    return sheet


# ---------------------------------------------------------------- multi-camera clip

def clip_frames(n_frames: int = 100, seed: int = 0, width: int = 320, height: int = 240,
                landmarks: bool = False, studio=None):
    """Yield (height + 20, 3 * width, 3) uint8 RGB frames: left | centre | right views of a performance.

    A seeded identity (or the studio's gamer, on the same trajectory) performs an expression
    trajectory while turning its head (yaw +-50 deg).
    studio: a datasets.StudioModels (default: the real heads and expressions).
    """
    from .datasets import StudioModels, head_pivot, pose_about_pivot
    from .rig import paper_rig
    from .scene import render_view, sample_scene

    studio = studio if studio is not None else StudioModels()
    rng = np.random.default_rng([seed, 31])
    n_aus = studio.n_aus
    identity = studio.head.sample_identity(rng)
    model = studio.model_for(identity)
    weights = np.asarray(studio.expr.expression_trajectory(n_frames, rng), dtype=np.float64)
    pivot = head_pivot(model.landmarks(np.zeros(n_aus)))
    rig = paper_rig(width=width, height=height)
    scene = sample_scene(rng, "gradient")
    s = np.linspace(0.0, 1.0, n_frames)
    yaw = 50.0 * np.sin(2 * np.pi * s)
    pitch = 8.0 * np.sin(2 * np.pi * 1.5 * s + 0.7)
    for k in range(n_frames):
        R, t = pose_about_pivot(pivot, np.radians(pitch[k]), np.radians(yaw[k]), 0.0)
        mesh = model.mesh(weights[k])
        frame = np.zeros((height + 20, 3 * width, 3), np.uint8)
        for c, cam in enumerate(rig.cameras):
            view = render_view(model, weights[k], R, t, cam, scene, rng, mesh=mesh)
            img = draw_landmarks(view.image, view.landmarks2d, view.visibility) if landmarks else view.image
            frame[20:, c * width:(c + 1) * width] = img
            _label(frame, cam.name, (c * width + 6, 14), 0.42, (230, 230, 230))
        _label(frame, f"frame {k}", (3 * width - 90, 14), 0.42, (230, 230, 230))
        yield frame


def write_clip(path: str | os.PathLike, n_frames: int = 100, fps: float = 25.0, seed: int = 0,
               width: int = 320, height: int = 240, landmarks: bool = False, quiet: bool = False,
               studio=None) -> Path:
    """Write the multi-camera clip as MP4 ('mp4v'), atomically; returns the path."""
    if n_frames < 1 or fps <= 0 or width < 32 or height < 32:
        raise UsageError("the clip needs --frames >= 1, --fps > 0 and an image size of at least 32x32")
    path = Path(path)
    _writable_parent(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.partial{path.suffix or '.mp4'}")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (3 * width, height + 20))
    if not writer.isOpened():
        raise UsageError(f"cannot open {path} for writing an MP4 video; check the folder and the file name")
    try:
        with Progress(n_frames, "studio clip", quiet=quiet) as bar:
            for frame in clip_frames(n_frames, seed, width, height, landmarks, studio):
                writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
                bar.advance()
        writer.release()
        os.replace(tmp, path)
    except BaseException:
        writer.release()
        tmp.unlink(missing_ok=True)
        raise
    return path


# ---------------------------------------------------------------- configure functions (cli.py)

def dataset(parser: argparse.ArgumentParser):
    from .datasets import DEFAULT_COUNTS, KINDS

    parser.add_argument("kind", help=f"one of {', '.join(KINDS)}")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="seed of everything random (default 0)")
    parser.add_argument("--identities", type=int, default=0,
                        help="identities for learning / multiview (0 = default: "
                             f"{DEFAULT_COUNTS['learning']['identities']} / "
                             f"{DEFAULT_COUNTS['multiview']['identities']})")
    parser.add_argument("--expressions", type=int, default=0,
                        help="expressions per identity for learning "
                             f"(0 = {DEFAULT_COUNTS['learning']['expressions']})")
    parser.add_argument("--frames", type=int, default=0,
                        help="frames per identity (multiview, 0 = 60), in all (expressions, 0 = 4000; "
                             "gamer, 0 = the script and 240 frames of free play)")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--angle", type=float, default=25.0, help="degrees between rig cameras (default 25)")
    parser.add_argument("--radius", type=float, default=0.7, help="rig circle radius in metres (default 0.7)")
    parser.add_argument("--focal", type=float, default=None,
                        help="focal length in pixels (default 1.65 x width)")
    parser.add_argument("--background", default="random", help="random, plain, gradient or cluttered")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_gamer_arguments(parser)

    def run(args) -> int:
        from .datasets import DatasetOptions, StudioModels, write_dataset
        gamer = gamer_head(args)
        identities = args.identities or (1 if gamer is not None else 0)  # a gamer is one person
        opts = DatasetOptions(kind=args.kind, seed=args.seed, identities=identities,
                              expressions=args.expressions, frames=args.frames, width=args.width,
                              height=args.height, angle_deg=args.angle, radius=args.radius,
                              focal_px=args.focal, background=args.background)
        index = write_dataset(args.out, opts, quiet=args.quiet, studio=StudioModels(gamer=gamer))
        c = index["counts"]
        print(f"{args.out}: {opts.kind} dataset, {c['images']} images in {c['frames']} frames "
              f"({c['skipped_existing_frames']} frames were already there)")
        return 0

    return run


def sheet(parser: argparse.ArgumentParser):
    parser.add_argument("--out", type=Path, default=Path("sheet.png"),
                        help="PNG to write (default sheet.png)")
    parser.add_argument("--identities", type=int, default=4, help="human rows (default 4)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cell", type=int, default=200, help="cell size in pixels (default 200)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_gamer_arguments(parser)

    def run(args) -> int:
        from .datasets import StudioModels
        _writable_parent(args.out)  # fail before minutes of rendering, not after
        img = make_sheet(args.identities, args.seed, args.cell, quiet=args.quiet,
                         studio=StudioModels(gamer=gamer_head(args)))
        _atomic_png(args.out, img)
        print(f"{args.out}: contact sheet {img.shape[1]}x{img.shape[0]}")
        return 0

    return run


def clip(parser: argparse.ArgumentParser):
    parser.add_argument("--out", type=Path, default=Path("clip.mp4"), help="MP4 to write (default clip.mp4)")
    parser.add_argument("--frames", type=int, default=100, help="number of frames (default 100)")
    parser.add_argument("--fps", type=float, default=25.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", type=int, default=320, help="width of each view (default 320)")
    parser.add_argument("--height", type=int, default=240, help="height of each view (default 240)")
    parser.add_argument("--landmarks", action="store_true", help="draw the landmarks")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_gamer_arguments(parser)

    def run(args) -> int:
        from .datasets import StudioModels
        path = write_clip(args.out, args.frames, args.fps, args.seed, args.width, args.height,
                          args.landmarks, quiet=args.quiet, studio=StudioModels(gamer=gamer_head(args)))
        print(f"{path}: {args.frames} frames, three views side by side")
        return 0

    return run


# ---------------------------------------------------------------- photo-real gamers

def add_gamer_arguments(parser: argparse.ArgumentParser) -> None:
    """--gamer DIR | --photo FILE [--pts FILE]: a photo-real head instead of the seeded studio ones."""
    parser.add_argument("--gamer", type=Path, default=None,
                        help="a photo-real gamer folder (from 'facecast studio gamer') to render")
    parser.add_argument("--photo", type=Path, default=None,
                        help="a photograph to make the photo-real gamer from (instead of --gamer)")
    parser.add_argument("--pts", type=Path, default=None,
                        help="the photograph's 68 iBUG points (default: found by the real-face localiser)")


def gamer_head(args):
    """The photo-real head the arguments of add_gamer_arguments ask for, or None."""
    from .photo import gamer_from_photo, load_head

    if args.gamer is not None and args.photo is not None:
        raise UsageError("give --gamer DIR or --photo FILE, not both")
    if args.pts is not None and args.photo is None:
        raise UsageError("--pts goes with --photo FILE")
    if args.gamer is not None:
        return load_head(args.gamer)
    if args.photo is not None:
        return gamer_from_photo(args.photo, args.pts, quiet=getattr(args, "quiet", False)).head
    return None


def gamer(parser: argparse.ArgumentParser):
    from .photo import add_photo_pose_arguments

    parser.add_argument("--photo", type=Path, required=True, help="a photograph of a face, frontal")
    parser.add_argument("--pts", type=Path, default=None,
                        help="its 68 iBUG points (default: found by the real-face localiser)")
    parser.add_argument("--out", type=Path, required=True, help="the gamer folder to write")
    parser.add_argument("--localiser", default="auto", help="real-face localiser backend (default auto)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the procedural parts (default 0)")
    add_photo_pose_arguments(parser)
    parser.add_argument("--preview", action="store_true",
                        help="also write preview.png: the head frontal, turned and with closed eyes")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")

    def run(args) -> int:
        from .photo import gamer_from_photo, photo_settings, save_gamer

        g = gamer_from_photo(args.photo, args.pts, photo_settings(args), quiet=args.quiet)
        out = save_gamer(g, args.out)
        if args.preview:
            _atomic_png(out / "preview.png", gamer_preview(g.head))
        print(f"{out}: photo-real gamer {g.head.name} from {args.photo} "
              f"(landmarks: {g.landmarks_from})")
        return 0

    return run


def gamer_preview(head, cell: int = 320) -> np.ndarray:
    """(cell, 4 cell, 3) uint8 RGB: frontal, yaw 30, yaw -45, frontal with closed eyes and open jaw."""
    from .datasets import head_pivot, pose_about_pivot
    from .expressions import ACTION_UNITS
    from .scene import Scene, render_view

    z = np.zeros(head.n_aus)
    closed = z.copy()
    for name, v in (("eye_close_left", 1.0), ("eye_close_right", 1.0), ("jaw_open", 0.6)):
        closed[ACTION_UNITS.index(name)] = v
    neutral = head.landmarks(z)
    pivot = head_pivot(neutral)
    top = float(head.vertices(z)[:, 1].max())
    cam = _cell_camera(neutral, top, pivot, cell)
    rng = np.random.default_rng(0)
    tiles = []
    for w, yaw in ((z, 0.0), (z, 30.0), (z, -45.0), (closed, 0.0)):
        R, t = pose_about_pivot(pivot, 0.0, np.radians(yaw), 0.0)
        tiles.append(render_view(head, w, R, t, cam, Scene(), rng).image)
    return np.concatenate(tiles, axis=1)
