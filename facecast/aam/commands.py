"""``facecast model build | show | info``: build a 2.5D AAM from a directory, picture its modes,
describe a model file."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from ..errors import DataError, UsageError
from ..progress import Progress
from .model import AAM, TEXTURE_ALIGNMENTS, build_from_samples
from .reference import texture_to_image


def build(parser: argparse.ArgumentParser):
    parser.add_argument("--data", required=True, type=Path,
                        help="dataset directory: a studio dataset, or NAME.png + NAME.pts "
                             "[+ NAME_profile.png + NAME_profile.pts] per subject")
    parser.add_argument("--out", required=True, type=Path, help="model file to write (.npz)")
    parser.add_argument("--variance", type=float, default=0.95,
                        help="fraction of variance each PCA keeps (default 0.95)")
    parser.add_argument("--frame", type=int, default=64, help="reference frame width (default 64)")
    parser.add_argument("--texture-alignment", choices=TEXTURE_ALIGNMENTS, default="zscore",
                        help="photometric normalisation of the textures (default zscore)")
    parser.add_argument("--prior", type=Path, default=None,
                        help="a model file whose mean shape gives depth to subjects without a "
                             "profile view (default: the built-in generic face)")

    def run(args) -> int:
        from .data import load_training_dir
        from .io import load_model, save_model
        if not 0.0 < args.variance <= 1.0:
            raise UsageError(f"--variance must be in (0, 1], got {args.variance}")
        if not 16 <= args.frame <= 512:
            raise UsageError(f"--frame must be 16 to 512 pixels, got {args.frame}")
        prior = load_model(args.prior).mean_shape if args.prior is not None else None
        t0 = time.perf_counter()
        samples = load_training_dir(args.data, prior)
        print(f"{len(samples)} training samples from {args.data}")
        with Progress(len(samples), "warping textures") as bar:
            model = build_from_samples(samples, variance=args.variance, frame=args.frame,
                                       texture_alignment=args.texture_alignment,
                                       source=f"{args.data.name} ({len(samples)} samples)",
                                       progress=lambda done: bar.advance(done - bar.done))
        save_model(model, args.out)
        elapsed = time.perf_counter() - t0
        print(describe(model))
        print(f"built in {model.settings.build_seconds:.2f} s ({elapsed:.2f} s with loading and "
              f"saving); wrote {args.out}")
        return 0

    return run


def describe(model: AAM) -> str:
    """The model in words: modes and variance kept per PCA, frame, triangles."""
    rows = [("shape", model.shape_pca), ("texture", model.texture_pca),
            ("appearance", model.appearance_pca)]
    lines = [f"{name:<11}{pca.n_components:4d} modes, {100 * pca.variance_kept:5.1f} % of the variance"
             for name, pca in rows]
    lines.append(f"reference frame {model.ref.size}x{model.ref.size}, {model.ref.n_pixels} pixels, "
                 f"{model.ref.n_triangles} triangles; texture alignment "
                 f"{model.settings.texture_alignment}; {model.settings.n_samples} training samples")
    return "\n".join(lines)


def _to_cell(model: AAM, shape3d: np.ndarray, cell: int, fill: float = 0.8) -> np.ndarray:
    """Model-frame shape (68, 3) -> frontal (68, 2) pixels in a cell, the mean filling ``fill``."""
    ref = model.ref
    k = fill * cell / ref.size
    c = (ref.size - 1) / 2.0
    x = (shape3d[:, 0] * ref.scale + ref.offset[0] - c) * k + (cell - 1) / 2.0
    y = (-shape3d[:, 1] * ref.scale + ref.offset[1] - c) * k + (cell - 1) / 2.0
    return np.stack([x, y], axis=1)


def _shape_panel(model: AAM, shape3d: np.ndarray, cell: int) -> np.ndarray:
    """A frontal line drawing of a 3D shape (68, 3) in a cell x cell BGR image."""
    img = np.full((cell, cell, 3), 255, np.uint8)
    pts = _to_cell(model, shape3d, cell)
    sh = 4
    ipts = np.round(pts * (1 << sh)).astype(np.int32)
    for tri in model.ref.triangles:
        cv2.polylines(img, [ipts[tri].reshape(-1, 1, 2)], True, (200, 200, 200), 1, cv2.LINE_AA, sh)
    for p in ipts:
        cv2.circle(img, (int(p[0]), int(p[1])), 2 << sh, (40, 40, 200), -1, cv2.LINE_AA, sh)
    return img


def _texture_panel(model: AAM, C: np.ndarray, cell: int) -> np.ndarray:
    """The instance's texture on its own shape, in a cell x cell BGR image."""
    from .reference import render_texture
    tex = model.texture(C)
    gray = np.clip(128 + 45 * tex, 0, 255)
    lm = _to_cell(model, model.shape(C), cell)
    painted, covered = render_texture(gray, lm, model.ref, (cell, cell))
    out = np.full((cell, cell), 255, np.float32)
    out[covered] = painted[covered]
    return cv2.cvtColor(np.clip(out, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def modes_picture(model: AAM, n_modes: int = 3, cell: int = 160) -> np.ndarray:
    """Rows: the first shape modes (line drawings), then the first appearance modes (textured
    instances); columns: −3σ, 0, +3σ. Returns a BGR uint8 image."""
    rows = []
    labels = []
    zero_s = np.zeros(model.n_shape)
    for k in range(min(n_modes, model.n_shape)):
        row = []
        for sig in (-3.0, 0.0, 3.0):
            b = zero_s.copy()
            b[k] = sig * model.shape_pca.std[k]
            shape = model.shape_pca.reconstruct(b).reshape(68, 3)
            row.append(_shape_panel(model, shape, cell))
        rows.append(np.hstack(row))
        labels.append(f"shape mode {k + 1}")
    for k in range(min(n_modes, model.n_params)):
        row = []
        for sig in (-3.0, 0.0, 3.0):
            C = np.zeros(model.n_params)
            C[k] = sig * model.c_std[k]
            row.append(_texture_panel(model, C, cell))
        rows.append(np.hstack(row))
        labels.append(f"appearance mode {k + 1}")
    if not rows:
        raise DataError("the model has no modes to show")
    header = np.full((28, 3 * cell, 3), 255, np.uint8)
    for j, text in enumerate(("-3 sd", "mean", "+3 sd")):
        cv2.putText(header, text, (j * cell + cell // 2 - 24, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55,
                    (0, 0, 0), 1, cv2.LINE_AA)
    out = [header]
    for label, row in zip(labels, rows, strict=True):
        cv2.putText(row, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        out.append(row)
    return np.vstack(out)


def show(parser: argparse.ArgumentParser):
    parser.add_argument("model", type=Path, help="model file (.npz)")
    parser.add_argument("--out", required=True, type=Path, help="picture to write (.png)")
    parser.add_argument("--modes", type=int, default=3, help="modes per kind to show (default 3)")

    def run(args) -> int:
        from .io import load_model
        if args.modes < 1:
            raise UsageError("--modes must be at least 1")
        model = load_model(args.model)
        picture = modes_picture(model, args.modes)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(args.out), picture):
            raise DataError(f"{args.out}: cannot write the picture (use a .png name)")
        print(f"wrote {args.out} ({picture.shape[1]}x{picture.shape[0]})")
        return 0

    return run


def info(parser: argparse.ArgumentParser):
    parser.add_argument("model", type=Path, help="model file (.npz)")

    def run(args) -> int:
        from .io import load_model, read_manifest
        manifest = read_manifest(args.model)
        model = load_model(args.model)
        s = model.settings
        print(f"{args.model}: facecast {manifest['kind']} file, format {manifest['format_version']}, "
              f"schema {manifest['schema_version']}")
        print(f"source: {s.source or '(not recorded)'}")
        print(f"built from {s.n_samples} samples in {s.build_seconds:.2f} s, keeping "
              f"{100 * s.variance:.0f} % of the variance per PCA ({s.gpa_iterations} Procrustes "
              "iterations)")
        print(describe(model))
        n_bytes = sum(int(np.prod(e["shape"])) * np.dtype(e["dtype"]).itemsize
                      for e in manifest["arrays"].values())
        print(f"{len(manifest['arrays'])} arrays, {n_bytes / 1e6:.2f} MB, each checked against "
              "its sha256")
        return 0

    return run


def texture_picture(model: AAM, C: np.ndarray) -> np.ndarray:
    """The model texture M(C) as a (size, size) uint8 reference-frame image (for quick looks)."""
    return np.clip(128 + 45 * texture_to_image(model.texture(C), model.ref), 0, 255).astype(np.uint8)
