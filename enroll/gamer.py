"""The gamer database (paper sec. 6.2): the player imitates each key expression, the generic MOAAM finds
the face in both views, the landmarks are fine-tuned, and the gamer's own appearance model is built -> C_G.

Texture of a frame: both cameras' images are warped onto a frontal view of the frame's 3D shape through
the shape projected into each camera, blended per triangle by how squarely each camera sees it (a camera
that sees a triangle from behind contributes nothing). The frontal images and shapes then go through the
ordinary AAM builder.

The synthetic gamer is the studio's held-out identity; its "own way" of imitating is a per-action-unit
personal scale plus noise (GamerStyle), the same style in enrolment and in later performances.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from facecast.errors import DataError, ModelFileError, UsageError
from facecast.geometry import PIVOT_BEHIND_FACE, Camera, euler_to_matrix

from .database import STUDIO_LIGHT, frontal_camera, frontal_sample, settings_key

FINE_TUNE = ("truth", "files", "browser", "none")
# Most gamer appearance parameters: at 8 bits each, 24 of them fill the 64-byte Frame budget
# (protocol.limits.FRAME_BUDGET_BYTES) together with the header and the pose.
MAX_GAMER_PARAMS = 24
# How much more the gamer model's appearance parameters weigh the shape than AAM.build's balance (equal
# total variance of shape and texture). The blended texture of a moving head carries shading that is
# not expression; weighing the shape 4x cut the held-out relative expression error from 0.29 to 0.21
# (bench retarget, cartoon).
SHAPE_WEIGHT = 4.0
# C_G of a capture whose landmarks are known (key expressions, follow-along, benchmarks) is the model's
# parameter vector that best explains its shape and texture, the shape residual weighed this many times
# the texture's (1 is the plain orthogonal projection, AAM.params). The blended texture of a held-out
# expression is mostly outside what the key expressions' textures span, and in the plain projection
# that residual leaks into C_G as spurious expression; a fitted model whose landmarks are right has its
# shape from C_G, so the shape is what C_G must reproduce. On the synthetic gamer (bench retarget, seeds
# 0 and 1, every avatar) the best affine read-out of the expression from C_G fell from 0.24-0.32 / 0.12-0.13
# to 0.06-0.08 / 0.06 at 100 and 0.03-0.05 at 1000; the whole chain's worst case over those seeds and
# avatars (recentred, 10 read-back iterations) was 0.17 / 0.13 / 0.11 / 0.15 at 30 / 100 / 300 / 1000.
# The model itself (its modes, what a tracker fits) does not depend on it.
SHAPE_EMPHASIS = 300.0
GENERIC_KIND = "facecast-generic"
FRONTAL_SIZE = 128


# ---------------------------------------------------------------------------------------------- style
@dataclass(frozen=True, eq=False)
class GamerStyle:
    """How one person imitates: scale (n_aus,) multiplies each action unit; noise: sd added per imitation."""

    scale: np.ndarray
    noise: float


def gamer_style(rng: np.random.Generator, n_aus: int, scale_range: tuple[float, float] = (0.7, 1.2),
                noise: float = 0.05) -> GamerStyle:
    """A random personal style: per-AU scales uniform in scale_range."""
    return GamerStyle(scale=rng.uniform(scale_range[0], scale_range[1], int(n_aus)), noise=float(noise))


def imitate(style: GamerStyle, weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What the gamer's face does when asked for ``weights`` (..., n_aus): scaled, noisy, clipped to [0, 1].

    Noise goes only on the action units that are asked for (noise on the others would make every
    imitation a faint mixture of everything). The one-sided units past N_TRAJECTORY_AUS draw their
    noise only when some of them are asked for, so an imitation that uses none of them takes the same
    random numbers whether or not the model knows them.
    """
    from facecast.studio.expressions import N_TRAJECTORY_AUS

    w = np.asarray(weights, dtype=np.float64)
    core = min(w.shape[-1], N_TRAJECTORY_AUS)
    noise = np.zeros(w.shape)
    noise[..., :core] = rng.normal(0.0, style.noise, w[..., :core].shape)
    if w.shape[-1] > core and np.any(w[..., core:] > 0):
        noise[..., core:] = rng.normal(0.0, style.noise, w[..., core:].shape)
    out = w * style.scale + noise * (w > 0)
    return np.clip(out, 0.0, 1.0)


# --------------------------------------------------------------------------------------------- capture
@dataclass(frozen=True, eq=False)
class StereoCapture:
    """One frame seen by the cameras. images: per camera (h, w, 3) uint8; cameras: the calibrated cameras;
    truth_landmarks2d: (n_cam, 68, 2) or None; truth_world: (68, 3) world landmarks or None;
    performed: (n_aus,) the action units the face actually showed, or None for a real camera."""

    images: tuple[np.ndarray, ...]
    cameras: tuple[Camera, ...]
    truth_landmarks2d: np.ndarray | None = None
    truth_world: np.ndarray | None = None
    performed: np.ndarray | None = None


def head_pose(pivot: np.ndarray, rng: np.random.Generator, motion_deg: float = 3.0,
              motion_m: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """A small natural head motion: a rotation about ``pivot`` (3,) (head frame, behind the face, as in the
    studio's datasets) placed at the world origin where the rig converges, plus a small offset.
    -> (R (3, 3), t (3,)) with x_world = R x_head + t."""
    a = np.radians(rng.normal(0.0, motion_deg, 3))
    R = euler_to_matrix(*a)
    return R, rng.normal(0.0, motion_m, 3) - R @ pivot


def synthetic_capture(head, performed: np.ndarray, cameras: Sequence[Camera], rng: np.random.Generator,
                      scene=None, motion_deg: float = 3.0) -> StereoCapture:
    """Render a studio head showing ``performed`` (n_aus,) with a small head motion, seen by ``cameras``."""
    from facecast.studio.scene import Scene, render_view

    scene = scene if scene is not None else Scene(light=STUDIO_LIGHT, noise_sigma=1.0)
    n_aus = len(performed)
    pivot = np.asarray(head.landmarks(np.zeros(n_aus))).mean(axis=0) - [0.0, 0.0, PIVOT_BEHIND_FACE]
    R, t = head_pose(pivot, rng, motion_deg)
    mesh = head.mesh(performed)
    views = [render_view(head, performed, R, t, cam, scene, rng, mesh=mesh) for cam in cameras]
    return StereoCapture(images=tuple(v.image for v in views), cameras=tuple(cameras),
                         truth_landmarks2d=np.stack([v.landmarks2d for v in views]),
                         truth_world=np.array(views[0].landmarks_world), performed=np.array(performed))


def gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


# ------------------------------------------------------------------------------------ the generic model
def gamer_identity(seed: int = 0):
    """The studio's held-out gamer (never in the learning or multiview sets)."""
    from facecast.studio.datasets import identity_rng
    from facecast.studio.head import sample_identity

    return sample_identity(identity_rng("gamer", int(seed), 0))


def generic_samples(heads, n_expressions: int, rng: np.random.Generator, image_size: int = 128):
    """Frontal training samples of studio heads: each neutral plus n_expressions - 1 expressions from a
    trajectory. -> (shapes (n, 68, 3), grey images, landmarks2d (n, 68, 2))."""
    from facecast.studio.expressions import expression_trajectory

    shapes, images, lm2 = [], [], []
    for head in heads:
        traj = np.asarray(expression_trajectory(20 * max(n_expressions, 1), rng), dtype=np.float64)
        picks = np.linspace(10, len(traj) - 1, max(n_expressions - 1, 0)).astype(int)
        ws = [np.zeros(traj.shape[1])] + [traj[j] for j in picks]
        camera = frontal_camera(head.landmarks(ws[0]), image_size)
        for w in ws:
            L = head.landmarks(w)
            img, l2 = frontal_sample(head.mesh(w), L, camera)
            shapes.append(L)
            images.append(gray(img))
            lm2.append(l2)
    return np.stack(shapes), images, np.stack(lm2)


def build_generic_model(n_identities: int, n_expressions: int, seed: int = 0, variance: float = 0.95,
                        frame: int = 64, progress: Callable[[int], None] | None = None):
    """A generic AAM from a small learning set: n_identities studio identities (the learning stream, never
    the gamer) x n_expressions (the first neutral), frontal, 3D shape from the ground truth."""
    from facecast.aam.model import AAM
    from facecast.studio.datasets import identity_rng
    from facecast.studio.head import sample_identity

    from .database import studio_head

    heads = []
    for i in range(int(n_identities)):
        heads.append(studio_head(sample_identity(identity_rng("learning", int(seed), i))))
        if progress is not None:
            progress(i + 1)
    shapes, images, lm2 = generic_samples(heads, n_expressions, np.random.default_rng([int(seed), 3]))
    return AAM.build(shapes, images, lm2, variance=variance, frame=frame,
                     source=f"generic: {n_identities} learning identities x {n_expressions} expressions")


def load_or_build_generic(cache_dir: str | os.PathLike, n_identities: int = 12, n_expressions: int = 4,
                          seed: int = 0, progress: Callable[[int], None] | None = None):
    """The generic model for these settings, cached in ``cache_dir``."""
    from facecast.aam import io

    settings = {"n_identities": int(n_identities), "n_expressions": int(n_expressions), "seed": int(seed)}
    path = Path(cache_dir) / (settings_key("generic", settings) + ".npz")
    if path.is_file():
        try:
            return io.load_model(path)
        except ModelFileError:
            pass  # a damaged cache entry is rebuilt
    model = build_generic_model(n_identities, n_expressions, seed, progress=progress)
    io.save_model(model, path)
    return model


# ----------------------------------------------------------------------------------- localise, fine-tune
@dataclass(frozen=True, eq=False)
class Localised:
    """Where the face is in one capture. landmarks2d: (n_cam, 68, 2) per camera; world: (68, 3) the 3D
    landmarks in the rig frame; source: "fit", "truth", "files" or "browser"."""

    landmarks2d: np.ndarray
    world: np.ndarray
    source: str


def localise(generic, capture: StereoCapture, rng: np.random.Generator, budget_warps: int = 6000,
             pop_size: int = 60, localiser=None, **fit_options) -> Localised:
    """The generic MOAAM on one capture -> landmarks per camera and the 3D shape (rig frame) they triangulate
    to (with one camera: the fitted model shape, posed). fit_options: further fields of the fit's
    facecast.fit.fitter.FitSettings. With ``init="landmarks"`` the fit starts from the landmarks that
    ``localiser`` (a facecast.locate Localiser) finds in each camera; without one, or where it finds no
    face in any camera, from the coarse start."""
    from facecast.fit.fitter import FitSettings, fit_frame

    settings = FitSettings(mode="moaam", budget_warps=int(budget_warps), pop_size=int(pop_size),
                           **fit_options)
    found = None
    if settings.init == "landmarks":
        from facecast.locate.multiview import landmarks_per_camera

        found = [None] * len(capture.cameras) if localiser is None else \
            landmarks_per_camera(capture.images, localiser)
    res = fit_frame(generic, [gray(im) for im in capture.images], list(capture.cameras), rng=rng,
                    settings=settings, landmarks=found)
    lm = np.array(res.landmarks, dtype=np.float64)
    if len(capture.cameras) >= 2:
        world = triangulate(lm, capture.cameras)  # the 3D shape that projects onto the fitted landmarks
    else:
        P = np.asarray(res.P, dtype=np.float64)
        world = generic.pose(generic.shape(np.asarray(res.C)), P[:6])
        if P.size > 6:  # the fitter's optional depth gene: the face's offset along world z
            world[:, 2] += P[6]
    return Localised(landmarks2d=lm, world=world, source="fit")


def from_truth(capture: StereoCapture) -> Localised:
    """The correction a careful user would make, simulated with the synthetic gamer's ground truth."""
    if capture.truth_world is None or capture.truth_landmarks2d is None:
        raise UsageError("--fine-tune truth needs the synthetic gamer (ground truth); use files or none")
    return Localised(landmarks2d=np.array(capture.truth_landmarks2d), world=np.array(capture.truth_world),
                     source="truth")


def triangulate(landmarks2d: np.ndarray, cameras: Sequence[Camera]) -> np.ndarray:
    """3D landmarks (68, 3) in the rig frame from their pixels in two or more calibrated views.

    landmarks2d: (n_cam, 68, 2). Two cameras: cv2.triangulatePoints (linear); more: the linear least
    squares (DLT) over all views.
    """
    lm = np.asarray(landmarks2d, dtype=np.float64)
    if lm.ndim != 3 or lm.shape[0] != len(cameras) or lm.shape[0] < 2:
        raise UsageError("triangulation needs the landmarks in at least two calibrated cameras")
    Ps = [cam.K @ np.concatenate([cam.R, cam.t[:, None]], axis=1) for cam in cameras]
    if len(cameras) == 2:
        X = cv2.triangulatePoints(Ps[0], Ps[1], lm[0].T.copy(), lm[1].T.copy())
        return (X[:3] / X[3]).T
    out = np.empty((lm.shape[1], 3))
    for p in range(lm.shape[1]):
        A = np.concatenate([[lm[c, p, 0] * P[2] - P[0], lm[c, p, 1] * P[2] - P[1]] for c, P in enumerate(Ps)])
        _, _, vt = np.linalg.svd(A)
        out[p] = vt[-1, :3] / vt[-1, 3]
    return out


def pts_path(directory: Path, key: int, camera: Camera, index: int) -> Path:
    """Camera ``index``'s landmark file of key expression ``key``: ``keyNN_cam-NAME.pts`` (its image is
    the .png beside it; the avatar's pictures of the key expressions are ``avatar-keyNN.png``)."""
    return Path(directory) / f"key{key:02d}_cam-{camera.name or index}.pts"


def write_landmark_files(directory: str | os.PathLike, key: int, capture: StereoCapture,
                         loc: Localised) -> list[Path]:
    """Write the capture's images (PNG) and localised landmarks (.pts) for the user to correct."""
    from facecast.pts import write_pts

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for c, (cam, img) in enumerate(zip(capture.cameras, capture.images, strict=True)):
        p = pts_path(d, key, cam, c)
        write_pts(p, loc.landmarks2d[c])
        cv2.imwrite(str(p.with_suffix(".png")), np.asarray(img)[..., ::-1] if np.ndim(img) == 3 else img)
        paths.append(p)
    return paths


def from_files(directory: str | os.PathLike, key: int, capture: StereoCapture,
               source: str = "files") -> Localised:
    """Read the (possibly corrected) .pts files back and triangulate the 3D shape (``source``: who
    corrected them, "files" or "browser")."""
    from facecast.pts import read_pts

    lm = []
    for c, cam in enumerate(capture.cameras):
        pts = read_pts(pts_path(Path(directory), key, cam, c))
        if pts.shape != (68, 2):
            raise DataError(f"{pts_path(Path(directory), key, cam, c)} must hold 68 points, not {len(pts)}")
        lm.append(pts)
    lm = np.stack(lm)
    return Localised(landmarks2d=lm, world=triangulate(lm, capture.cameras), source=source)


# ------------------------------------------------------------------------------------ the gamer model
def blend_texture(capture: StereoCapture, world: np.ndarray, landmarks2d: np.ndarray, ref) -> np.ndarray:
    """The face's texture in a reference frame, sampled from every camera and blended.

    world: (68, 3) rig-frame landmarks (they give each triangle's normal); landmarks2d: (n_cam, 68, 2)
    where the landmarks are in each camera; ref: a facecast.aam ReferenceFrame of the 68 points. Each
    reference pixel takes the cameras' samples weighted by the cosine between its triangle's normal and
    the direction to the camera (zero for a camera that sees the triangle from behind or not at all).
    Returns (n_px,) float64 grey levels (0 where no camera sees the pixel).
    """
    from facecast.aam.reference import warp_image

    world = np.asarray(world, dtype=np.float64)
    tri = ref.triangles
    a, b, c = world[tri[:, 0]], world[tri[:, 1]], world[tri[:, 2]]
    normal = np.cross(b - a, c - a)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    centre = (a + b + c) / 3.0
    acc = np.zeros(ref.n_pixels)
    wsum = np.zeros(ref.n_pixels)
    for k, (cam, img) in enumerate(zip(capture.cameras, capture.images, strict=True)):
        view = cam.center - centre
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        cos = np.maximum(np.sum(normal * view, axis=1), 0.0)  # (n_tri,) facing the camera
        g, valid = warp_image(gray(img), landmarks2d[k], ref, return_valid=True)
        w = (cos[ref.pixel_tri] + 1e-6) * valid
        acc += w * g
        wsum += w
    return np.where(wsum > 0, acc / np.maximum(wsum, 1e-12), 0.0)


def frontal_reference(world_mean: np.ndarray, size: int = FRONTAL_SIZE):
    """A size x size reference frame of a mean rig-frame shape (68, 3) seen from the front."""
    from facecast.aam.reference import ReferenceFrame

    front, _ = frontal_camera(world_mean, size).project(np.asarray(world_mean, dtype=np.float64))
    return ReferenceFrame.from_triangles(front, _delaunay(front), size)


def blend_frontal(capture: StereoCapture, world: np.ndarray, landmarks2d: np.ndarray,
                  ref) -> tuple[np.ndarray, np.ndarray]:
    """The blended texture as a shape-normalised frontal picture: (image (size, size) uint8 grey,
    landmarks2d (68, 2) = ref.shape_xy), ready for the AAM builder."""
    from facecast.aam.reference import texture_to_image

    tex = blend_texture(capture, world, landmarks2d, ref)
    image = np.clip(np.rint(texture_to_image(tex, ref)), 0, 255).astype(np.uint8)
    return image, np.array(ref.shape_xy)


@dataclass(frozen=True, eq=False)
class GamerDatabase:
    """The gamer's key expressions: shapes (k, 68, 3) rig frame; images: k frontal syntheses (h, w) uint8;
    landmarks2d: (k, 68, 2) in them; model: the gamer AAM; C_G: (k, m); source: how the landmarks were
    found ("fit", "truth", "files")."""

    shapes: np.ndarray
    images: tuple[np.ndarray, ...]
    landmarks2d: np.ndarray
    model: object
    C_G: np.ndarray
    source: str


def cap_modes(model, max_params: int):
    """The AAM ``model`` with its appearance modes cut to the strongest ``max_params`` (unchanged when it
    has no more). Only the combined appearance PCA is cut; shape and texture keep their modes."""
    from dataclasses import replace as dc_replace

    from facecast.aam.pca import PCA

    a = model.appearance_pca
    n = int(max_params)
    if n < 1:
        raise UsageError(f"a model needs at least one appearance parameter, got a cap of {max_params}")
    if a.n_components <= n:
        return model
    kept = float(a.variances[:n].sum() / a.total_variance) if a.total_variance > 0 else 1.0
    cut = PCA(mean=a.mean, components=a.components[:n], variances=a.variances[:n], variance_kept=kept,
              total_variance=a.total_variance)
    return dc_replace(model, appearance_pca=cut)


def reweigh_shape(model, shapes3d: np.ndarray, images, landmarks2d: np.ndarray, factor: float,
                  variance: float, max_params: int | None = None):
    """``model`` with its combined appearance PCA rebuilt on ``[factor · Ws · b_s, b_g]`` of its training
    samples: factor > 1 makes the appearance parameters follow the shape more than the texture.

    shapes3d: (n, 68, 3); images: n frontal images; landmarks2d: (n, 68, 2) — the samples the model was
    built from. The shape and texture PCAs stay as they are; returns a new model (factor 1 and no cap:
    the same parameters up to the alignment of each shape to the mean)."""
    from dataclasses import replace as dc_replace

    from facecast.aam.pca import PCA
    from facecast.aam.reference import to_gray, warp_image

    if not (np.isfinite(factor) and factor > 0):
        raise UsageError(f"the shape weight must be a positive number, got {factor!r}")
    b_s = np.stack([model.shape_pca.project(model.align_shape(s)[0].reshape(-1)) for s in shapes3d])
    g = np.stack([model.normalise_texture(warp_image(to_gray(im), lm, model.ref))
                  for im, lm in zip(images, landmarks2d, strict=True)])
    b_g = model.texture_pca.project(g)
    Ws = np.asarray(model.Ws, dtype=np.float64) * float(factor)
    Ws.setflags(write=False)
    pca = PCA.build(np.concatenate([b_s * Ws, b_g], axis=1), variance, max_components=max_params)
    return dc_replace(model, Ws=Ws, appearance_pca=pca)


def recentre(model, offset: np.ndarray):
    """``model`` with its appearance parameters counted from ``offset`` (m,): a sample whose parameters
    were C has C - offset in the new model, and every C - offset reconstructs the same shape and texture
    as C did (the combined PCA's mean moves by offset along its modes)."""
    from dataclasses import replace as dc_replace

    a = model.appearance_pca
    u = np.asarray(offset, dtype=np.float64)
    if u.shape != (a.n_components,) or not np.all(np.isfinite(u)):
        raise UsageError(f"the offset must be {a.n_components} finite appearance parameters, got shape "
                         f"{u.shape}")
    return dc_replace(model, appearance_pca=dc_replace(a, mean=a.mean + u @ a.components))


def build_gamer_database(captures: Sequence[StereoCapture], located: Sequence[Localised],
                         variance: float = 0.95, frame: int = 64,
                         max_params: int = MAX_GAMER_PARAMS,
                         shape_weight: float = SHAPE_WEIGHT,
                         shape_emphasis: float = SHAPE_EMPHASIS) -> GamerDatabase:
    """The person-specific model from the localised key-expression captures -> C_G.

    The model keeps ``variance`` of each PCA and at most ``max_params`` appearance parameters (the wire
    Frame's budget); its appearance parameters weigh the shape ``shape_weight`` times AAM.build's balance
    (reweigh_shape). C_G comes from gamer_params with ``shape_emphasis``."""
    from facecast.aam.model import AAM

    if len(captures) != len(located) or len(captures) < 3:
        raise DataError("the gamer database needs one localisation per capture, at least 3")
    shapes = np.stack([loc.world for loc in located])
    ref = frontal_reference(shapes.mean(axis=0))
    images, lm2 = [], []
    for cap, loc in zip(captures, located, strict=True):
        img, front = blend_frontal(cap, loc.world, loc.landmarks2d, ref)
        images.append(img)
        lm2.append(front)
    lm2 = np.stack(lm2)
    model = AAM.build(shapes, images, lm2, variance=variance, frame=frame, source="gamer key expressions")
    if shape_weight != 1.0:
        model = reweigh_shape(model, shapes, images, lm2, shape_weight, variance, max_params)
    model = cap_modes(model, max_params)
    # C_G by the same path as any later frame (gamer_params), so key expressions and performances match.
    C_G = np.stack([gamer_params(model, cap, loc, shape_emphasis)
                    for cap, loc in zip(captures, located, strict=True)])
    sources = sorted({loc.source for loc in located})
    return GamerDatabase(shapes=shapes, images=tuple(images), landmarks2d=lm2, model=model, C_G=C_G,
                         source="+".join(sources))


def _delaunay(points: np.ndarray) -> np.ndarray:
    from scipy.spatial import Delaunay

    return Delaunay(np.asarray(points, dtype=np.float64)).simplices


def appearance_params(model, shape3d: np.ndarray, texture: np.ndarray,
                      shape_emphasis: float = SHAPE_EMPHASIS) -> np.ndarray:
    """The appearance parameters that best explain a sample: shape3d (..., 68, 3) aligned to the model
    frame, texture (..., n_px) normalised -> C (..., m), minimising
    ``shape_emphasis² · |Ws·b_s − shape part of C|² + |b_g − texture part of C|²`` (b_s, b_g the sample's
    shape and texture PCA parameters). ``shape_emphasis`` 1 is AAM.params (the orthogonal projection)."""
    if not (np.isfinite(shape_emphasis) and shape_emphasis > 0):
        raise UsageError(f"the shape emphasis must be a positive number, got {shape_emphasis!r}")
    if shape_emphasis == 1.0:
        return model.params(shape3d, texture)
    s = np.asarray(shape3d, dtype=np.float64)
    b_s = model.shape_pca.project(s.reshape(s.shape[:-2] + (-1,)))
    b_g = model.texture_pca.project(texture)
    a = model.appearance_pca
    x = np.concatenate([b_s * model.Ws, b_g], axis=-1) - a.mean
    w2 = np.ones(a.dim)
    w2[: model.n_shape] = float(shape_emphasis) ** 2
    Q = a.components  # (m, d) orthonormal rows
    M = (Q * w2) @ Q.T
    return np.linalg.solve(M, (Q * w2) @ np.moveaxis(x, -1, 0).reshape(a.dim, -1)).T.reshape(
        x.shape[:-1] + (a.n_components,))


def gamer_params(model, capture: StereoCapture, loc: Localised,
                 shape_emphasis: float = SHAPE_EMPHASIS) -> np.ndarray:
    """C_G of any capture under the gamer model, from its localisation (e.g. the ground truth). -> (m,)

    The cameras' images are blended straight into the model's reference frame; the parameters are
    appearance_params (the shape weighed ``shape_emphasis`` times; 1: AAM.params).
    """
    tex = blend_texture(capture, loc.world, loc.landmarks2d, model.ref)
    aligned, _ = model.align_shape(loc.world)
    return appearance_params(model, aligned, model.normalise_texture(tex.astype(np.float32)), shape_emphasis)
