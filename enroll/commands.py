"""``facecast enroll avatar|gamer|show``: argument parsing only; the work is in enroll/enrolment.py."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from facecast.errors import FacecastError, UsageError

from .avatar import default_avatars_dir
from .database import default_cache_dir
from .gamer import FINE_TUNE
from .profile import default_profiles_dir


def _common(parser) -> None:
    parser.add_argument("--cache", type=Path, default=None,
                        help="cache for built databases and models "
                             "(default $FACECAST_CACHE or ~/.cache/facecast)")
    parser.add_argument("--avatars-dir", type=Path, default=None,
                        help="where avatar files live "
                             "(default $FACECAST_AVATARS or ~/.local/share/facecast/avatars)")
    parser.add_argument("--k", type=int, default=28, help="number of key expressions (default 28)")
    parser.add_argument("--selector", default="hull+units",
                        help="key-expression selector: hull, maxvol, farthest, each optionally with +units "
                             "(every action unit alone first; default hull+units)")
    parser.add_argument("--hdb-frames", type=int, default=4000,
                        help="frames of the human expression database (default 4000)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def _settings(args):
    from .enrolment import EnrolSettings

    if args.k < 3:
        raise UsageError(f"--k must be at least 3, got {args.k}")
    if args.hdb_frames < max(8, args.k):
        raise UsageError(f"--hdb-frames must be at least max(8, k), got {args.hdb_frames}")
    extra = {}
    if getattr(args, "budget", None) is not None:
        extra["budget_warps"] = args.budget
    if getattr(args, "follow_frames", None) is not None:
        if args.follow_frames < 0:
            raise UsageError(f"--follow-frames must be 0 (off) or more, got {args.follow_frames}")
        extra["follow_frames"] = args.follow_frames
    if hasattr(args, "localiser"):
        from facecast.locate import resolve

        from .enrolment import default_localiser

        name = args.localiser
        if name is None:
            extra["localiser"] = default_localiser()
        elif name.lower() != "none":
            extra["localiser"] = resolve(name)
    return EnrolSettings(k=args.k, selector=args.selector, hdb_frames=args.hdb_frames, **extra)


def avatar(parser):
    """facecast enroll avatar (--avatar NAME | --gltf AVATAR.glb [--avatar NAME] [--map mapping.json])
    [--k 28 --out DIR --replace IDX=path.obj --export-obj DIR] | --avatar NAME --export-gltf OUT.glb"""
    parser.add_argument("--avatar", default=None,
                        help="studio avatar name (cartoon, ogre, alien), or the name of an avatar imported "
                             "with --gltf (default: the file's stem)")
    parser.add_argument("--gltf", type=Path, default=None, metavar="AVATAR.glb",
                        help="import your own avatar: a glTF 2.0 (.glb, .gltf) or VRM (.vrm) file whose "
                             "morph targets are named like ARKit blendshapes or VRM presets, or mapped "
                             "with --map")
    parser.add_argument("--map", type=Path, default=None, metavar="mapping.json",
                        help="with --gltf: which morph targets make which action unit, the 68 face "
                             "landmarks, the direction the face looks and how much to keep around it "
                             "(see README)")
    parser.add_argument("--export-gltf", type=Path, default=None, metavar="OUT.glb",
                        help="write the studio avatar --avatar NAME as a .glb file with one morph target per "
                             "action unit, and stop (no enrolment)")
    parser.add_argument("--out", type=Path, default=None,
                        help="directory for the avatar file (default <avatars-dir>/NAME)")
    parser.add_argument("--replace", action="append", default=[], metavar="IDX=path.obj",
                        help="use your own mesh (OBJ, the avatar's topology) for key expression IDX; "
                             "repeatable")
    parser.add_argument("--export-obj", type=Path, default=None, metavar="DIR",
                        help="write the suggested key expressions as OBJ files for editing")
    _common(parser)

    def run(args) -> int:
        from facecast.studio.avatars import AVATAR_NAMES

        from .avatar import enrol_head, read_replacements, save_avatar, studio_avatar
        from .enrolment import key_expressions

        if args.export_gltf is not None:
            return _export_gltf(args)
        if args.gltf is None and args.avatar is None:
            raise UsageError("give --avatar NAME (a studio avatar) or --gltf AVATAR.glb (your own)")
        if args.map is not None and args.gltf is None:
            raise UsageError("--map goes with --gltf AVATAR.glb")
        if args.gltf is not None:
            from .gltf import import_avatar, read_mapping

            name = avatar_name(args.avatar, args.gltf)
            imported = import_avatar(args.gltf, name, read_mapping(args.map))
            print(imported.describe())
            head, source = imported.head, args.gltf.name
        else:
            if args.avatar not in AVATAR_NAMES:
                raise UsageError(f"unknown avatar {args.avatar!r}; choose one of "
                                 f"{', '.join(AVATAR_NAMES)}, or import your own with --gltf AVATAR.glb")
            name, head, source = args.avatar, studio_avatar(args.avatar), "studio"
        settings = _settings(args)
        replacements = read_replacements(args.replace, head)
        keys = key_expressions(args.cache or default_cache_dir(), settings, args.quiet)
        am = enrol_head(head, name, keys, settings.avatar_variance, replacements, args.export_obj, args.quiet,
                        source=source)
        out = args.out or (args.avatars_dir or default_avatars_dir()) / name
        path = save_avatar(am, out)
        print(am.describe())
        print(f"key expressions: {keys.k} by {keys.selector}, H-database reconstruction error "
              f"{keys.reconstruction_error:.3f}")
        if args.export_obj is not None:
            print(f"suggested key expressions written to {args.export_obj} (key_XX.obj)")
        print(f"wrote {path}")
        return 0

    return run


def avatar_name(name: str | None, path: Path) -> str:
    """The id of an imported avatar: ``name``, or the file's stem made a valid id."""
    import re

    from protocol.keys import validate_id
    from protocol.limits import ProtocolError

    from .gltf import GLTF_SUFFIXES

    if path.suffix.lower() not in GLTF_SUFFIXES:
        raise UsageError(f"--gltf takes a {', '.join(GLTF_SUFFIXES)} file, got {path.name}")
    chosen = name if name is not None else re.sub(r"[^A-Za-z0-9_-]+", "-", path.stem).strip("-_")
    try:
        return validate_id(chosen, "avatar name")
    except ProtocolError as exc:
        raise UsageError(f"{exc}; choose one with --avatar NAME") from None


def _export_gltf(args) -> int:
    from facecast.studio.avatars import AVATAR_NAMES

    from .avatar import studio_avatar
    from .gltf import write_gltf

    if args.gltf is not None or args.avatar not in AVATAR_NAMES:
        raise UsageError(f"--export-gltf writes a studio avatar: give --avatar with one of "
                         f"{', '.join(AVATAR_NAMES)} (and no --gltf)")
    head = studio_avatar(args.avatar)
    path = write_gltf(args.export_gltf, head, args.avatar)
    print(f"wrote {path}: avatar {args.avatar!r}, {head.n_vertices} vertices, {head.n_aus} morph targets "
          "named like the action units")
    return 0


def _write_key_picture(am, i: int, path: Path) -> np.ndarray:
    """Draw key expression ``i`` on the avatar, write it to ``path`` and return it (RGB)."""
    import cv2

    img = _key_picture(am, am.C_A[i])
    cv2.imwrite(str(path), np.ascontiguousarray(img[..., ::-1]))
    return img


def _key_picture(am, C_A: np.ndarray) -> np.ndarray:
    """The avatar at C_A (n,) drawn from the front: (256, 256, 3) RGB."""
    from facecast.gl.render import render

    from .database import STUDIO_LIGHT, frontal_camera

    mesh = am.mesh(C_A)
    lm_cam = frontal_camera(mesh.vertices[np.argsort(mesh.vertices[:, 2])[-400:]], 256, fill=0.5)
    return render(mesh, lm_cam, STUDIO_LIGHT, background=(40, 40, 40)).rgb


def gamer(parser):
    """facecast enroll gamer --player NAME (--synthetic | --cameras 0,2 --rig rig.json | --captures DIR)
    [--avatars all] [--fine-tune truth|files|browser|none] [--http HOST:PORT]"""
    parser.add_argument("--player", required=True, help="player id (letters, digits, '_' and '-')")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--synthetic", action="store_true", help="enrol the studio's synthetic gamer")
    src.add_argument("--cameras", default=None, help="webcam indices, e.g. 0,2 (needs --rig)")
    src.add_argument("--captures", type=Path, default=None, metavar="DIR",
                     help="enrol again from the capture folder an enrolment wrote (<work>/captures): its "
                          "images, key expressions and rig; landmarks are found again, no ground truth")
    parser.add_argument("--rig", type=Path, default=None,
                        help="rig file from 'facecast calibrate' (with --captures: it must be the folder's)")
    parser.add_argument("--avatars", default="all", help="avatars to enrol for: all or a comma list")
    parser.add_argument("--profiles", type=Path, default=None,
                        help="profiles directory "
                             "(default $FACECAST_PROFILES or ~/.local/share/facecast/profiles)")
    parser.add_argument("--fine-tune", default=None, choices=FINE_TUNE,
                        help="landmark correction: truth (synthetic default), files (.pts you edit; "
                             "the default with cameras), browser (drag the points on the --http page) or "
                             "none (the default with --captures)")
    parser.add_argument("--work", type=Path, default=None,
                        help="where the avatar's key-expression pictures (avatar-keyNN.png) and the "
                             "capture folder (captures/: keyNN_cam-NAME.png and .pts, manifest.json, "
                             "rig.json) go (default <profiles>/.work-PLAYER)")
    parser.add_argument("--atm", default="least_squares", choices=("least_squares", "pcr", "ridge"),
                        help="ATM fit: the paper's least_squares (default) or pcr, or ridge (least squares, "
                             "ridge weight by leave-one-out cross-validation on the key expressions)")
    parser.add_argument("--budget", type=int, default=None, help="generic MOAAM budget in warps per frame")
    parser.add_argument("--follow-frames", type=int, default=None, metavar="N",
                        help="after the key expressions, the avatar plays a short performance of N frames "
                             "(25 fps) that the player follows; the ATMs learn from it too (default 400, "
                             "16 s; 0: the paper's ATM from the key expressions alone). With cameras it "
                             "needs the --http page; enrolling again from --captures uses the keys alone")
    parser.add_argument("--localiser", default=None, metavar="NAME|none",
                        help="start the generic MOAAM from this real-face localiser's landmarks (auto, "
                             "dlib, mediapipe, ...) or none: the coarse start (default mediapipe where it "
                             "is installed, else none)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic gamer and the fits")
    parser.add_argument("--http", default=None, metavar="HOST:PORT",
                        help="also show each key expression to imitate on a live page here (and, with "
                             "--fine-tune browser, the landmarks to correct)")
    parser.add_argument("--if-missing", action="store_true",
                        help="do nothing when the player already has a readable profile for these "
                             "avatars and the avatar files are there (for one-shot deployment jobs)")
    _common(parser)

    def run(args) -> int:
        if args.http is None:
            return _run_gamer(args, None)
        from facecast.cliargs import parse_host_port
        from facecast.web import LiveView

        host, port = parse_host_port(args.http)
        with LiveView(host, port, title=f"facecast enrolment: {args.player}") as viewer:
            print(f"key expressions shown on {viewer.url}", flush=True)
            return _run_gamer(args, viewer)

    def _run_gamer(args, viewer) -> int:
        from facecast.studio.avatars import AVATAR_NAMES

        from .enrolment import (
            FOLLOW_FPS,
            avatar_file_hashes,
            capture_synthetic_follow,
            capture_synthetic_keys,
            describe_weights,
            enrol_player,
            ensure_avatars,
            follow_along_prompts,
            save_enrolment,
            synthetic_gamer,
        )
        from .profile import load_profile

        names = list(AVATAR_NAMES) if args.avatars == "all" else [a for a in args.avatars.split(",") if a]
        cache = args.cache or default_cache_dir()
        avatars_dir = args.avatars_dir or default_avatars_dir()
        # Studio avatars are built on demand; imported (glTF) ones must have been enrolled already.
        unknown = [a for a in names
                   if a not in AVATAR_NAMES and not (avatars_dir / a / "avatar.npz").is_file()]
        if unknown or not names:
            raise UsageError(f"unknown avatar(s) {unknown}; choose from {', '.join(AVATAR_NAMES)}, all, or "
                             "an avatar imported with 'facecast enroll avatar --gltf FILE'")
        profiles = args.profiles or default_profiles_dir()
        if args.if_missing and _enrolled(profiles, args.player, names, avatars_dir):
            print(f"player {args.player!r} is already enrolled for {', '.join(names)} in {profiles}; "
                  "nothing to do")
            return 0
        settings = _settings(args)  # after the check above: it loads the localiser, which takes seconds
        work = args.work or profiles / f".work-{args.player}"
        work.mkdir(parents=True, exist_ok=True)
        fine_tune = args.fine_tune or ("truth" if args.synthetic else "none" if args.captures else "files")
        if args.cameras is not None and args.rig is None:
            raise UsageError("--cameras needs --rig rig.json (make one with 'facecast calibrate')")
        if fine_tune == "browser" and viewer is None:
            raise UsageError("--fine-tune browser shows the landmarks on a page: give --http HOST:PORT")
        avatars = ensure_avatars(names, avatars_dir, cache, settings, args.quiet)
        weights = avatars[0].weights
        rng = np.random.default_rng([args.seed, 5])

        def show(i: int) -> None:
            pic = work / f"avatar-key{i:02d}.png"
            img = _write_key_picture(avatars[0], i, pic)
            if viewer is not None:
                viewer.update("imitate", img)
            print(f"key expression {i + 1}/{len(weights)}: {describe_weights(weights[i])}  (picture: {pic})")

        confirm = None
        follow = None
        n_follow = settings.follow_frames
        if n_follow and args.captures is not None:
            print("the capture folder holds the key expressions only: the ATMs learn from them alone")
        elif n_follow and args.cameras is not None and viewer is None:
            print("the follow-along performance plays on the --http page: without it the ATMs learn from "
                  "the key expressions alone")
        elif n_follow:
            print(f"follow-along: {n_follow} frames ({n_follow / FOLLOW_FPS:.0f} s) after the key "
                  "expressions")
        if args.captures is not None:
            from facecast.capture.rig import load_rig

            from .captures import fit_rng, read_captures

            rig = load_rig(args.rig).cameras if args.rig is not None else None
            folder, captures = read_captures(args.captures, weights, rig)
            rng = fit_rng(folder, rng)  # the fits draw what they drew when the folder was written
            captures_dir = args.captures
            confirm = (lambda msg: input(msg + " ")) if sys.stdin.isatty() else None
            print(f"{len(captures)} key expressions read from {captures_dir}")
        else:
            from .captures import write_captures

            if args.synthetic:
                head, style = synthetic_gamer(args.seed)
                captures = capture_synthetic_keys(head, style, weights, rng, on_key=show)
                if n_follow:
                    # its own generator: the key captures and the fits draw what they drew without it
                    prompts = follow_along_prompts(n_follow, settings.follow_seed, settings.follow_balanced)
                    follow = capture_synthetic_follow(head, style, prompts,
                                                      np.random.default_rng([args.seed, 6]), quiet=args.quiet)
            else:
                prompts = (follow_along_prompts(n_follow, settings.follow_seed, settings.follow_balanced)
                           if n_follow and viewer is not None else None)
                captures, follow = _capture_cameras(args, weights, show, avatars[0], prompts, viewer)
                confirm = (lambda msg: input(msg + " ")) if sys.stdin.isatty() else None
            captures_dir = work / "captures"
            write_captures(captures_dir, captures, weights, "synthetic" if args.synthetic else "cameras",
                           fit_rng=rng)
            print(f"captures written to {captures_dir} (enrol from them again with --captures)")
        review = None
        if fine_tune == "browser":
            from .captures import browser_review

            review = browser_review(viewer, announce=lambda url: print(
                f"correct the landmarks on {url}, then press Accept", flush=True))
        enrolment = enrol_player(args.player, avatars, captures, cache, settings, rng, fine_tune,
                                 captures_dir,
                                 confirm=confirm, method=args.atm,
                                 avatar_hashes=avatar_file_hashes(avatars_dir, names), quiet=args.quiet,
                                 review=review, follow=follow)
        if fine_tune in ("truth", "none") and enrolment.fitted is not None:
            from .captures import write_used_landmarks

            # the fitted landmarks, never the ground truth: the folder holds what a camera could give
            write_used_landmarks(captures_dir, enrolment.captures, enrolment.fitted)
        path = save_enrolment(enrolment, profiles)
        print(load_profile(profiles, args.player).describe())
        print(f"wrote {path}")
        return 0

    return run


def _enrolled(profiles: Path, player: str, avatars: list[str], avatars_dir: Path) -> bool:
    """Whether ``player`` has a readable profile with an ATM for every avatar and an action-unit map
    (profiles made before the map existed are enrolled again), and the avatars' files."""
    from .avatar import avatar_dir
    from .profile import load_profile

    try:
        profile = load_profile(profiles, player)
    except FacecastError:
        return False
    return profile.units is not None and all(
        a in profile.atms and (avatar_dir(avatars_dir, a) / "avatar.npz").is_file() for a in avatars)


def _capture_cameras(args, weights, show, am=None, prompts=None, viewer=None):
    """The key expressions from the webcams, then, given prompts (n, n_aus) and the live page, the
    follow-along: each prompt drawn on the avatar ``am`` and shown, and one frame taken per prompt.
    -> (captures, FollowAlong or None)."""
    from facecast.capture.rig import load_rig
    from facecast.capture.sources import WebcamSource
    from facecast.cliargs import parse_camera_indices

    from .enrolment import FollowAlong, prompted_params
    from .gamer import StereoCapture

    if args.rig is None:
        raise UsageError("--cameras needs --rig rig.json (make one with 'facecast calibrate')")
    rig = load_rig(args.rig)
    indices = parse_camera_indices(args.cameras)
    if len(indices) != len(rig):
        raise UsageError(f"{len(indices)} cameras given but the rig {args.rig} has {len(rig)}")
    caps = []
    with WebcamSource(indices, width=rig.cameras[0].width, height=rig.cameras[0].height) as source:
        frames = iter(source)
        for i in range(len(weights)):
            show(i)
            if sys.stdin.isatty():
                input("imitate it, hold still and press Enter ")
            cap = next(frames)
            caps.append(StereoCapture(images=tuple(cap.images),  # the sources give RGB
                                      cameras=rig.cameras))
        if prompts is None or am is None or viewer is None:
            return caps, None
        if sys.stdin.isatty():
            input("now follow the avatar on the page as it moves; press Enter to start ")
        CA = prompted_params(am, prompts)
        follow = []
        for c in CA:
            viewer.update("imitate", _key_picture(am, c))
            cap = next(frames)
            follow.append(StereoCapture(images=tuple(cap.images), cameras=rig.cameras))
    return caps, FollowAlong(prompts=prompts, captures=tuple(follow))


def show(parser):
    """facecast enroll show --player NAME"""
    parser.add_argument("--player", required=True, help="player id")
    parser.add_argument("--profiles", type=Path, default=None, help="profiles directory")

    def run(args) -> int:
        from .profile import load_profile

        print(load_profile(args.profiles or default_profiles_dir(), args.player).describe())
        return 0

    return run
