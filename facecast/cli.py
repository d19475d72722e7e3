"""The ``facecast`` command: the composition root, the one module that may import every part.

Each command lives in the part it belongs to as a *configure* function
``name(parser) -> run(args)``: it adds its arguments to ``parser`` and returns the callable that
does the work. Only the chosen command's module is imported, so ``facecast --help`` and
start-up stay fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from . import __version__
from .errors import FacecastError

# command words -> (one-line help, "module:configure function")
COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
    ("demo",): ("the main job: router, synthetic gamer, analyzer and renderer over zenoh",
                "services.demo:demo"),
    ("studio", "dataset"): ("write a synthetic dataset (PNG, iBUG .pts, JSON ground truth)",
                            "facecast.studio.commands:dataset"),
    ("studio", "sheet"): ("contact sheet of identities x expressions x views, and the avatars",
                          "facecast.studio.commands:sheet"),
    ("studio", "clip"): ("a short multi-camera clip of a synthetic performance (MP4)",
                         "facecast.studio.commands:clip"),
    ("studio", "gamer"): ("a photo-real studio head from a photograph (its 68 points, its albedo)",
                          "facecast.studio.commands:gamer"),
    ("model", "build"): ("build a 2.5D AAM from a dataset directory",
                         "facecast.aam.commands:build"),
    ("model", "show"): ("picture of the first shape and appearance modes at -3, 0, +3 sigma",
                        "facecast.aam.commands:show"),
    ("model", "info"): ("describe a model file's manifest", "facecast.aam.commands:info"),
    ("fit",): ("iBUG 68 landmarks for images of real faces (.pts, pictures, summary)",
               "facecast.cli:fit_with_generic"),
    ("calibrate",): ("stereo chessboard calibration from image pairs -> rig file",
                     "facecast.capture.calibration:calibrate"),
    ("enroll", "avatar"): ("build an avatar's key-expression database and appearance model",
                           "enroll.commands:avatar"),
    ("enroll", "gamer"): ("enrol a player: imitate key expressions, build the model and ATMs",
                          "enroll.commands:gamer"),
    ("enroll", "show"): ("describe what a player's profile holds", "enroll.commands:show"),
    ("doctor",): ("is this machine ready? EGL, packages, cameras, router, avatars, profiles, models",
                  "services.doctor:doctor"),
    ("router",): ("run a zenoh router (a Python session in router mode)",
                  "services.router:router"),
    ("analyzer",): ("fit the player's face on camera frames and publish Frames over zenoh",
                    "services.analyzer.main:analyzer"),
    ("track",): ("track a face through a video or a calibrated stereo pair: landmark and pose CSVs, overlay",
                 "services.analyzer.track:track"),
    ("renderer",): ("subscribe to a session and draw every player's avatar off-screen",
                    "services.renderer.main:renderer"),
    ("bridge", "vmc"): ("drive a VMC app (VSeeFace, VNyan, Warudo) over OSC with ARKit-named blendshapes",
                        "services.bridge.commands:vmc"),
    ("record",): ("record a session's frames, profiles and joins/leaves to one file",
                  "services.bridge.commands:record"),
    ("record", "info"): ("describe a recording: players, duration, frames, bytes per minute",
                         "services.bridge.commands:info"),
    ("replay",): ("republish a recording into a session with its original timing",
                  "services.bridge.commands:replay"),
    ("bench", "render"): ("off-screen rendering speed (JSON)", "bench.render:render"),
    ("bench", "model"): ("AAM build time and reconstruction (JSON)", "bench.model:model"),
    ("bench", "fit"): ("MOAAM vs SOAAM accuracy and speed, CED plot (JSON)", "bench.fit:fit"),
    ("bench", "real"): ("localisers on annotated real photographs: NME, CED plot, strip (JSON)",
                        "bench.real:real"),
    ("bench", "realism"): ("the real-face localiser on photo-real gamers' renders by yaw (JSON)",
                           "bench.realism:realism"),
    ("bench", "enrol"): ("enrol from rendered captures, track a yaw sweep, drive an avatar; --photo for a "
                         "photo-real gamer (JSON)", "bench.enrol:enrol"),
    ("bench", "retarget"): ("retargeting error through the ATM (JSON)",
                            "bench.retarget:retarget"),
    ("bench", "stream"): ("per-player fps, delivery and latency into one renderer, 1 or 2 routers (JSON)",
                          "bench.stream:stream"),
    ("bench", "routers"): ("router capacity: N publishers at R Hz, delivery, latency, router CPU (JSON)",
                           "bench.routers:routers"),
    ("bench", "soak"): ("long run: memory slope, drops, staleness (JSON)", "bench.soak:soak"),
    ("bench", "impair"): ("loss, jitter, reordering: staleness, extrapolation (JSON)", "bench.impair:impair"),
    ("bench", "fuzz"): ("random and mutated payloads into the Frame/Profile decoders (JSON)",
                        "bench.fuzz:fuzz"),
    ("bench", "arkit"): ("ARKit-52 weights against the truth, VMC bundle size and cost, recording bytes/min "
                         "(JSON)", "bench.arkit:arkit"),
}


def fit_with_generic(parser: argparse.ArgumentParser):
    """``facecast fit`` (facecast.locate.commands) wired to the generic model that enrolment builds and
    caches, the stereo fit's model when --model is not given (services.analyzer.track.load_track_model)."""
    from .locate.commands import fit

    def generic():
        from services.analyzer.track import load_track_model

        return load_track_model(None, None, None, quiet=False)

    return fit(parser, generic_model=generic)


def _groups() -> dict[str, list[tuple[tuple[str, ...], str]]]:
    groups: dict[str, list[tuple[tuple[str, ...], str]]] = {}
    for words, (help_line, _target) in COMMANDS.items():
        groups.setdefault(words[0], []).append((words, help_line))
    return groups


def _top_help() -> str:
    lines = [f"usage: facecast COMMAND [options]   (facecast {__version__})", "",
             "Stream a player's live facial performance onto an avatar.", "", "commands:"]
    width = max(len(" ".join(w)) for w in COMMANDS) + 2
    for words, (help_line, _t) in COMMANDS.items():
        lines.append(f"  {' '.join(words):<{width}}{help_line}")
    lines += ["", "Run 'facecast COMMAND --help' for a command's options."]
    return "\n".join(lines)


def _match(argv: Sequence[str]) -> tuple[tuple[str, ...], list[str]] | None:
    for n in (2, 1):
        words = tuple(argv[:n])
        if words in COMMANDS:
            return words, list(argv[n:])
    return None


def _load(target: str):
    module_name, func_name = target.split(":")
    module = importlib.import_module(module_name)
    return getattr(module, func_name)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_top_help())
        return 0
    if argv[0] == "--version":
        print(__version__)
        return 0
    found = _match(argv)
    if found is None:
        group = _groups().get(argv[0])
        if group is not None:
            print(f"usage: facecast {argv[0]} SUBCOMMAND [options]\n\nsubcommands:")
            for words, help_line in group:
                print(f"  {' '.join(words):<22}{help_line}")
            asked_help = len(argv) > 1 and argv[1] in ("-h", "--help")
            return 0 if asked_help or len(argv) == 1 else 2
        print(f"facecast: error: unknown command {argv[0]!r}; run 'facecast --help' for the list",
              file=sys.stderr)
        return 2
    words, rest = found
    help_line, target = COMMANDS[words]
    parser = argparse.ArgumentParser(prog="facecast " + " ".join(words), description=help_line)
    parser.add_argument("-v", "--verbose", action="store_true", help="log more detail")
    run = _load(target)(parser)
    args = parser.parse_args(rest)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    try:
        code = run(args)
    except FacecastError as exc:
        print(f"facecast {' '.join(words)}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
