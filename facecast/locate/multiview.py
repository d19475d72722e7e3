"""The multi-view start: the AAM's 3D shape and pose fitted to the 2D landmarks of every calibrated camera
jointly (a multi-view PnP with shape parameters), robust to a camera that found no face or a wrong one.

Unknowns: the pose P = [θx, θy, θz, tx, ty, s] and the depth gene tz (rig frame, the conventions of
:mod:`facecast.aam.model` and :mod:`facecast.fit.objective`: ``X_world = s·R@shape(C) + [tx, ty, tz]``)
and the appearance parameters C, through the shape they give (``shape(C)`` is affine in C). The
residuals are the reprojection errors in every camera with landmarks, each divided by the landmark
noise (``noise`` times the camera's landmark box diagonal), under a soft-L1 loss, plus priors in σ
units: C / c_std (the model's Gaussian), log(s) / scale_sigma and (tz - tz_pivot) / depth_sigma, where
tz_pivot = PIVOT_BEHIND_FACE·cos(θy)·cos(θx) is the depth of a face turning about a neck on the rig's
aim plane (the coarse start's prior; two cameras measure tz and outweigh it, one camera needs it to
tell depth from scale). With a Gaussian
prior and landmark noise, the C that minimises this is the most probable appearance given the shape
evidence: its shape part follows the landmarks, its texture part is the texture that goes with such a
shape on average (the appearance PCA couples them).

Views at a slant: a landmarker's points grow less reliable as the face turns away from its camera
(where the studio sweep's two-camera start went wrong, MediaPipe's error in the camera seeing the
face at 50-70 degrees was three to six times that in the other camera). With two or more cameras the
fit can therefore be repeated once with each camera's landmark noise scaled by
``1 + slant_gain·max(0, |yaw_c| - slant_from_deg) / 30°``, yaw_c the face's yaw relative to camera c
in the first fit, so that the camera that sees the face more frontally leads (off by default:
``slant_gain`` 0).

Robustness: a camera given None (or non-finite points) is left out. After the joint fit each camera's
RMS reprojection error relative to its box diagonal is checked; while one exceeds ``max_error`` and
two or more cameras remain, each camera in turn is left out, the cameras refitted, and the subset
whose worst camera fits best is kept (ties, e.g. two cameras that disagree, by the smaller prior
cost). The candidates not taken are kept as ``alternatives`` so that a caller with images can judge
them photometrically.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numba import njit
from scipy.optimize import least_squares

from ..errors import DataError, UsageError
from ..geometry import PIVOT_BEHIND_FACE, Camera, euler_to_matrix, nearest_point_to_lines

N_POINTS = 68
SOLVERS = ("numba", "scipy")
JAW = tuple(range(17))  # the jaw contour: real-face landmarkers put it on the silhouette, not the 3D points


@dataclass(frozen=True)
class MultiViewSettings:
    """noise: 1σ landmark noise as a fraction of each camera's landmark box diagonal; jaw_weight: weight
    of the 17 jaw points (0-16), which real-face landmarkers place on the visible outline; f_scale: the
    soft-L1 loss turns linear beyond this many σ; scale_sigma, depth_sigma: the priors on log(s) (about
    life size) and on tz (metres about the pivot model's depth) that a single camera needs; max_error: a
    camera whose RMS reprojection error exceeds this fraction of its box diagonal is an outlier;
    yaws_deg: the yaws the pose search starts from; max_nfev: evaluations per least-squares run;
    slant_from_deg, slant_gain: a camera seeing the face turned more than slant_from_deg from it has
    its landmark noise multiplied by 1 + slant_gain per further 30 degrees, in a second fit (two or
    more cameras; slant_gain 0: one fit). solver: "numba" (the default) runs each least squares in
    compiled code, the same algorithm as "scipy" (scipy's least_squares, method "trf", with the
    analytic Jacobian; the reference), so both give the same start up to rounding."""

    noise: float = 0.02
    jaw_weight: float = 0.5
    f_scale: float = 3.0
    # With one camera depth and scale trade off; on the studio sweep (bench/real_studio.py) a tight depth
    # prior and a loose scale prior put more single-camera starts within GTE 0.1 than 3 cm and 15 %.
    scale_sigma: float = 0.25
    depth_sigma: float = 0.015
    max_error: float = 0.05
    yaws_deg: tuple[float, ...] = (-70.0, -35.0, 0.0, 35.0, 70.0)
    max_nfev: int = 200
    # Off by default: with slant_gain 1 (the first value tried) the start alone put 98.4 % of the studio
    # sweep's two-camera starts (seeds 0-4, rig angles 25 and 40 degrees, MediaPipe landmarks) within
    # GTE 0.1 against 96.8 % with one fit (98.0 % against 96.6 % on seeds 2-4 alone), but through the
    # MOAAM search it moved seeds 2-4 only from 94.3 % to 94.7 % of frames (median GTE 0.033 -> 0.030),
    # which is too little to change the enrolment and tracking starts without measuring them too.
    slant_from_deg: float = 30.0
    slant_gain: float = 0.0
    solver: str = "numba"

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise UsageError(f"solver must be one of {SOLVERS}, got {self.solver!r}")


@dataclass(frozen=True, eq=False)
class MultiViewStart:
    """The multi-view start.

    C: (n_C,) appearance; P: (6,) pose [θx, θy, θz, tx, ty, s]; tz: depth (metres); errors: (n_cam,)
    RMS reprojection error in pixels of every camera given landmarks (NaN for the others), those left
    out as outliers included; rel_errors: (n_cam,) the same over each camera's box diagonal;
    landmarks: (n_cam, 68, 2) the fitted shape projected into every camera; cameras_used: the cameras
    fitted; dropped: cameras given landmarks but left out as outliers; prior_cost: the priors' summed
    squares (σ units); alternatives: other camera subsets' fits, when a camera was dropped.
    """

    C: np.ndarray
    P: np.ndarray
    tz: float
    errors: np.ndarray
    rel_errors: np.ndarray
    landmarks: np.ndarray
    cameras_used: tuple[int, ...]
    dropped: tuple[int, ...] = ()
    prior_cost: float = 0.0
    alternatives: tuple[MultiViewStart, ...] = field(default=())

    def x(self, depth: bool = True) -> np.ndarray:
        """The fitter's chromosome [C..., P...(, tz)]: (n_C + 7,) with the depth gene, else (n_C + 6,)."""
        return np.concatenate([self.C, self.P] + ([[self.tz]] if depth else []))

    @property
    def error(self) -> float:
        """The worst relative reprojection error over the cameras used."""
        return float(np.max(self.rel_errors[list(self.cameras_used)]))


def shape_basis(model) -> tuple[np.ndarray, np.ndarray]:
    """The model's shape as an affine function of C: (mean (68, 3), basis (n_C, 68, 3)), read off
    ``model.shape`` at C = 0 and at the unit vectors."""
    n_c = int(model.n_params)
    shapes = np.asarray(model.shape(np.vstack([np.zeros(n_c), np.eye(n_c)])), dtype=np.float64)
    return shapes[0], shapes[1:] - shapes[0]


@dataclass(frozen=True, eq=False)
class _View:
    """One camera's observations: points (68, 2), weights (68,) per point (0 for missing), scale: the
    pixel length of 1σ (noise times the box diagonal), diag: the box diagonal."""

    index: int
    camera: Camera
    points: np.ndarray
    weights: np.ndarray
    scale: float
    diag: float


def _views(landmarks, cameras: Sequence[Camera], settings: MultiViewSettings) -> list[_View]:
    if len(landmarks) != len(cameras):
        raise DataError(f"{len(landmarks)} landmark sets for {len(cameras)} cameras; give one (68, 2) array "
                        "or None per camera")
    views = []
    for k, (pts, cam) in enumerate(zip(landmarks, cameras, strict=True)):
        if pts is None:
            continue
        p = np.asarray(pts, dtype=np.float64)
        if p.shape != (N_POINTS, 2):
            raise DataError(f"camera {k}: landmarks must be (68, 2) pixels, got shape {p.shape}")
        ok = np.all(np.isfinite(p), axis=1)
        if ok.sum() < 6:
            continue
        w = np.where(ok, 1.0, 0.0)
        w[list(JAW)] *= settings.jaw_weight
        q = p[ok]
        diag = float(np.hypot(*(q.max(axis=0) - q.min(axis=0))))
        if diag < 1e-6:
            continue
        views.append(_View(k, cam, np.where(ok[:, None], p, 0.0), w, settings.noise * diag, diag))
    return views


class _Problem:
    """The residual function of one camera subset (module-private helper, no state between fits)."""

    def __init__(self, mean, basis, c_std, views: list[_View], settings: MultiViewSettings):
        self.mean, self.basis, self.c_std = mean, basis, c_std
        self.views, self.settings = views, settings
        self.n_c = basis.shape[0]

    def unpack(self, v: np.ndarray, z: np.ndarray | None = None):
        if z is None:
            z = v[7:]
        C = z * self.c_std
        shape = self.mean + np.tensordot(C, self.basis, axes=1)
        R = euler_to_matrix(v[0], v[1], v[2])
        s = float(np.exp(v[5]))
        world = s * shape @ R.T + np.array([v[3], v[4], v[6]])
        return C, s, world

    def residuals(self, v: np.ndarray, z_fixed: np.ndarray | None = None) -> np.ndarray:
        C, s, world = self.unpack(v, z_fixed)
        out = []
        for view in self.views:
            uv, depth = view.camera.project(world)
            d = (uv - view.points) / view.scale * np.sqrt(view.weights)[:, None]
            d = np.where(depth[:, None] > 1e-6, d, 1e3)  # behind the camera: as bad as it gets
            out.append(d.ravel())
        st = self.settings
        z = v[7:] if z_fixed is None else z_fixed
        prior = [np.log(s) / st.scale_sigma, (v[6] - _pivot_depth(v)) / st.depth_sigma]
        out.append(np.asarray(prior))
        if z_fixed is None:
            out.append(z)
        return np.concatenate(out)

    def jacobian(self, v: np.ndarray, z_fixed: np.ndarray | None = None) -> np.ndarray:
        """The residuals' derivatives in v, analytic: (n_residuals, v.size), the rows of :meth:`residuals`."""
        C, s, world = self.unpack(v, z_fixed)
        turned = (world - np.array([v[3], v[4], v[6]])) / s  # R @ shape(C), one row per point
        cp, sp, cy, sy = np.cos(v[0]), np.sin(v[0]), np.cos(v[1]), np.sin(v[1])
        cr, sr = np.cos(v[2]), np.sin(v[2])
        rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
        ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
        rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
        drx = np.array([[0.0, 0.0, 0.0], [0.0, -sp, -cp], [0.0, cp, -sp]])
        dry = np.array([[-sy, 0.0, cy], [0.0, 0.0, 0.0], [-cy, 0.0, -sy]])
        drz = np.array([[-sr, -cr, 0.0], [cr, -sr, 0.0], [0.0, 0.0, 0.0]])
        R = rz @ ry @ rx
        local = turned @ R  # shape(C)
        n_pts = world.shape[0]
        free = z_fixed is None
        n_var = v.size
        # d world / d v: (n_pts, 3, n_var)
        dw = np.zeros((n_pts, 3, n_var))
        for i, dR in enumerate((rz @ ry @ drx, rz @ dry @ rx, drz @ ry @ rx)):
            dw[:, :, i] = s * local @ dR.T
        dw[:, 0, 3] = 1.0
        dw[:, 1, 4] = 1.0
        dw[:, :, 5] = s * turned
        dw[:, 2, 6] = 1.0
        if free:
            # (n_c, n_pts, 3) basis scaled by c_std, rotated and scaled
            dw[:, :, 7:] = np.transpose(s * (self.basis * self.c_std[:, None, None]) @ R.T, (1, 2, 0))
        rows = []
        for view in self.views:
            cam = view.camera
            pc = cam.to_camera(world)
            z = pc[:, 2]
            K = cam.K
            # the pixel's gradient in camera coordinates, carried back to world coordinates: (n_pts, 2, 3)
            grad = np.zeros((n_pts, 2, 3))
            grad[:, 0, 0] = K[0, 0] / z
            grad[:, 0, 1] = K[0, 1] / z
            grad[:, 0, 2] = -(K[0, 0] * pc[:, 0] + K[0, 1] * pc[:, 1]) / z ** 2
            grad[:, 1, 1] = K[1, 1] / z
            grad[:, 1, 2] = -K[1, 1] * pc[:, 1] / z ** 2
            gw = grad @ cam.R
            J = (gw[:, :, :, None] * dw[:, None, :, :]).sum(axis=2)  # (n_pts, 2, n_var)
            J *= (np.sqrt(view.weights) / view.scale)[:, None, None]
            J[~(z > 1e-6)] = 0.0  # behind the camera: a constant residual
            rows.append(J.reshape(2 * n_pts, n_var))
        st = self.settings
        prior = np.zeros((2, n_var))
        prior[0, 5] = 1.0 / st.scale_sigma
        prior[1, 0] = PIVOT_BEHIND_FACE * cy * sp / st.depth_sigma
        prior[1, 1] = PIVOT_BEHIND_FACE * sy * cp / st.depth_sigma
        prior[1, 6] = 1.0 / st.depth_sigma
        rows.append(prior)
        if free:
            rows.append(np.hstack([np.zeros((self.n_c, 7)), np.eye(self.n_c)]))
        return np.vstack(rows)

    def camera_errors(self, world: np.ndarray, views: Sequence[_View]) -> dict[int, tuple[float, float]]:
        """Per camera index: (RMS pixel error over its weighted points, that over its box diagonal)."""
        out = {}
        for view in views:
            uv, _ = view.camera.project(world)
            w = view.weights
            rms = float(np.sqrt(np.sum(w * np.sum((uv - view.points) ** 2, axis=1)) / max(w.sum(), 1e-9)))
            out[view.index] = (rms, rms / view.diag)
        return out


def _pivot_depth(v: np.ndarray) -> float:
    """The face centroid's depth (world z) for a head turning about a pivot on the plane z = 0."""
    return PIVOT_BEHIND_FACE * float(np.cos(v[1]) * np.cos(v[0]))


def _initial_position(views: list[_View], mean_shape: np.ndarray) -> np.ndarray:
    """(3,) the face centroid in the rig frame: the point nearest every camera's ray through its
    landmarks' centroid; with one camera, along that ray at the depth a life-size face has at the
    observed size."""
    rays, centres = [], []
    for view in views:
        w = view.weights > 0
        c = view.points[w].mean(axis=0)
        d = view.camera.R.T @ np.linalg.solve(view.camera.K, np.array([c[0], c[1], 1.0]))
        rays.append(d / np.linalg.norm(d))
        centres.append(view.camera.center)
    if len(views) >= 2:
        point = nearest_point_to_lines(centres, rays)
        if point is not None:
            return point
    view = views[0]
    w = view.weights > 0
    obs = float(np.sqrt(np.mean(np.sum((view.points[w] - view.points[w].mean(axis=0)) ** 2, axis=1))))
    size = float(np.sqrt(np.mean(np.sum(mean_shape[w, :2] ** 2, axis=1))))
    depth = view.camera.focal * size / max(obs, 1e-6)  # along the optical axis
    return centres[0] + rays[0] * depth / max(float(rays[0] @ view.camera.forward), 1e-3)


def relative_yaws(P: np.ndarray, tz: float, cameras: Sequence[Camera]) -> np.ndarray:
    """(n_cam,) degrees: the yaw at which each camera sees a face of pose P (6,) and depth tz, 0 when
    the face looks straight at it (the face's forward axis is the model's +z)."""
    R = euler_to_matrix(P[0], P[1], P[2])
    centre = np.array([P[3], P[4], tz], dtype=np.float64)
    out = []
    for cam in cameras:
        d = R.T @ (np.asarray(cam.center, dtype=np.float64) - centre)
        out.append(np.degrees(np.arctan2(d[0], d[2])))
    return np.asarray(out)


def _slanted(views: list[_View], yaws: np.ndarray, settings: MultiViewSettings) -> list[_View]:
    """The views with each camera's landmark noise scaled by how far the face is turned from it."""
    out = []
    for view in views:
        excess = max(0.0, abs(float(yaws[view.index])) - settings.slant_from_deg) / 30.0
        out.append(replace(view, scale=view.scale * (1.0 + settings.slant_gain * excess)))
    return out


POSE_X_SCALE = (0.3, 0.3, 0.3, 0.02, 0.02, 0.1, 0.02)  # the least squares' variable scales of the pose


def _fit_subset(problem: _Problem, settings: MultiViewSettings) -> tuple[np.ndarray, float]:
    """Least squares from each starting yaw on the pose alone (mean shape), then the best with C too.
    Returns (v (7 + n_C,), prior cost)."""
    centroid = _initial_position(problem.views, problem.mean)
    zeros = np.zeros(problem.n_c)
    pose_scale = np.array(POSE_X_SCALE)
    full_scale = np.concatenate([pose_scale, np.ones(problem.n_c)])
    if settings.solver == "numba":
        solve = _compiled_solver(problem, settings)
    else:
        def solve(v0, free, x_scale):
            r = least_squares(problem.residuals, v0, jac=problem.jacobian, args=() if free else (zeros,),
                              loss="soft_l1", f_scale=settings.f_scale, max_nfev=settings.max_nfev,
                              x_scale=x_scale)
            return r.x, float(r.cost)
    best, best_cost, tried = None, np.inf, []
    for yaw in settings.yaws_deg:
        v0 = np.array([0.0, np.radians(yaw), 0.0, centroid[0], centroid[1], 0.0, centroid[2]])
        x, cost = solve(v0, False, pose_scale)
        tried.append((x, cost))
        if best is None or cost < best_cost:
            best, best_cost = x, cost
    if settings.solver == "numba" and ambiguous_start(tried, best, best_cost):
        # two starting yaws reached different poses of the same cost (e.g. one rotation in two Euler
        # forms near a profile): which wins is decided by rounding, so take scipy's decision
        return _fit_subset(problem, replace(settings, solver="scipy"))
    v, _ = solve(np.concatenate([best, zeros]), True, full_scale)
    s = float(np.exp(v[5]))
    prior = float(np.sum(v[7:] ** 2) + (np.log(s) / settings.scale_sigma) ** 2
                  + ((v[6] - _pivot_depth(v)) / settings.depth_sigma) ** 2)
    return v, prior


def ambiguous_start(tried, best: np.ndarray, best_cost: float, rel: float = 1e-9,
                    pose_tol: float = 0.01) -> bool:
    """Whether another start's least squares (x, cost) in ``tried`` costs within ``rel`` of the best's
    (a gap that the compiled and scipy's rounding, about 1e-13 of the cost, or a stop one iteration
    earlier could turn round) but ended more than ``pose_tol`` away from it: another minimum, not the
    same one reached from another side (those end within about 1e-4 of each other)."""
    return any(abs(cost - best_cost) <= rel * max(abs(best_cost), 1.0)
               and float(np.max(np.abs(x - best))) > pose_tol for x, cost in tried)


def _compiled_solver(problem: _Problem, settings: MultiViewSettings):
    """solve(v0, free, x_scale) -> (v, cost): :func:`_least_squares_nb` on the problem's views (free:
    the appearance genes v[7:] are fitted too, else the mean shape)."""
    views = problem.views
    Ks = np.ascontiguousarray([np.asarray(v.camera.K, dtype=np.float64) for v in views])
    Rs = np.ascontiguousarray([np.asarray(v.camera.R, dtype=np.float64) for v in views])
    ts = np.ascontiguousarray([np.asarray(v.camera.t, dtype=np.float64) for v in views])
    pts = np.ascontiguousarray([v.points for v in views], dtype=np.float64)
    sqrtw = np.ascontiguousarray([np.sqrt(v.weights) for v in views], dtype=np.float64)
    scales = np.array([v.scale for v in views], dtype=np.float64)
    mean = np.ascontiguousarray(problem.mean, dtype=np.float64)
    basis = np.ascontiguousarray(problem.basis, dtype=np.float64)
    c_std = np.ascontiguousarray(problem.c_std, dtype=np.float64)

    def solve(v0, free, x_scale):
        return _least_squares_nb(np.asarray(v0, dtype=np.float64), bool(free), mean, basis, c_std, Ks, Rs, ts,
                                 pts, sqrtw, scales, float(settings.scale_sigma), float(settings.depth_sigma),
                                 float(PIVOT_BEHIND_FACE), np.asarray(x_scale, dtype=np.float64),
                                 float(settings.f_scale), int(settings.max_nfev), 1e-8, 1e-8, 1e-8)
    return solve


def _result(problem: _Problem, v: np.ndarray, prior: float, all_views: list[_View],
            cameras: Sequence[Camera]) -> MultiViewStart:
    C, s, world = problem.unpack(v)
    P = np.array([v[0], v[1], v[2], v[3], v[4], s])
    n = len(cameras)
    errors = np.full(n, np.nan)
    rel = np.full(n, np.nan)
    for k, (e, r) in problem.camera_errors(world, all_views).items():
        errors[k], rel[k] = e, r
    lms = np.stack([cam.project(world)[0] for cam in cameras])
    used = tuple(view.index for view in problem.views)
    dropped = tuple(view.index for view in all_views if view.index not in used)
    for a in (C, P, errors, rel, lms):
        a.setflags(write=False)
    return MultiViewStart(C=C, P=P, tz=float(v[6]), errors=errors, rel_errors=rel, landmarks=lms,
                          cameras_used=used, dropped=dropped, prior_cost=prior)


def multiview_start(model, landmarks: Sequence[np.ndarray | None], cameras: Sequence[Camera],
                    settings: MultiViewSettings = MultiViewSettings(),
                    shape: tuple[np.ndarray, np.ndarray] | None = None) -> MultiViewStart:
    """Fit the model's shape (through C) and pose to every camera's 2D landmarks jointly.

    model: an AAM (``n_params``, ``c_std``, ``shape(C)``); landmarks: per camera a (68, 2) pixel array
    in iBUG order (NaN rows: points not found) or None (no face in that camera); cameras: calibrated,
    rig frame. ``shape`` may pass :func:`shape_basis` of the model. Raises DataError when no camera has
    landmarks. Deterministic: no random choices.
    """
    if len(cameras) == 0:
        raise DataError("the multi-view start needs at least one calibrated camera")
    views = _views(landmarks, cameras, settings)
    if not views:
        raise DataError("no camera has face landmarks: the localiser found no face in any view; check the "
                        "lighting and that the face is in the cameras' field of view")
    mean, basis = shape_basis(model) if shape is None else shape
    c_std = np.asarray(model.c_std, dtype=np.float64)

    def fit(subset: list[_View]) -> MultiViewStart:
        problem = _Problem(mean, basis, c_std, subset, settings)
        v, prior = _fit_subset(problem, settings)
        return _result(problem, v, prior, views, cameras)

    best = fit(views)
    others: list[MultiViewStart] = []
    while best.error > settings.max_error and len(best.cameras_used) >= 2:
        used = [v for v in views if v.index in best.cameras_used]
        cands = [fit([v for v in used if v.index != k]) for k in best.cameras_used]
        cands.sort(key=lambda c: (round(c.error / settings.max_error, 1) if c.error > settings.max_error
                                  else 0.0, c.prior_cost))
        others.append(best)
        others.extend(cands[1:])
        best = cands[0]
    if settings.slant_gain > 0 and len(best.cameras_used) >= 2:
        used = [v for v in views if v.index in best.cameras_used]
        refit = fit(_slanted(used, relative_yaws(best.P, best.tz, cameras), settings))
        best = replace(refit, dropped=best.dropped)
    if others:
        best = replace(best, alternatives=tuple(replace(o, alternatives=()) for o in others))
    return best


# --- the compiled least squares (MultiViewSettings.solver "numba") ---------------------------------------
# The same problem as _Problem.residuals / _Problem.jacobian, and the same algorithm as scipy's
# least_squares(method="trf", loss="soft_l1", tr_solver="exact") on an unbounded problem with an array
# x_scale (the trust region reflective method reduces there to a Levenberg-Marquardt trust region solved
# through one SVD per Jacobian, More's algorithm), step for step in compiled code, so that the two differ
# only by rounding. The problems are small (a few hundred residuals, 7 to 7 + n_C unknowns): most of
# scipy's time is its Python and small-array work around the arithmetic.

_EPS = float(np.finfo(np.float64).eps)


@njit(cache=True)
def _norm(x):  # pragma: no cover
    """The 2-norm as numpy's norm of a real vector takes it: sqrt(x . x)."""
    return np.sqrt(np.dot(x, x))


@njit(cache=True)
def _all_finite(x):  # pragma: no cover
    for v in x:
        if not np.isfinite(v):
            return False
    return True


@njit(cache=True)
def _in_camera(Rc, t, world, p):  # pragma: no cover
    """World point ``p`` of ``world`` in the camera's frame (x, y, z)."""
    x = Rc[0, 0] * world[p, 0] + Rc[0, 1] * world[p, 1] + Rc[0, 2] * world[p, 2] + t[0]
    y = Rc[1, 0] * world[p, 0] + Rc[1, 1] * world[p, 1] + Rc[1, 2] * world[p, 2] + t[1]
    z = Rc[2, 0] * world[p, 0] + Rc[2, 1] * world[p, 1] + Rc[2, 2] * world[p, 2] + t[2]
    return x, y, z


@njit(cache=True)
def _mat3(a00, a01, a02, a10, a11, a12, a20, a21, a22):  # pragma: no cover
    out = np.empty((3, 3))
    out[0, 0], out[0, 1], out[0, 2] = a00, a01, a02
    out[1, 0], out[1, 1], out[1, 2] = a10, a11, a12
    out[2, 0], out[2, 1], out[2, 2] = a20, a21, a22
    return out


@njit(cache=True)
def _rotations(a, b, c):  # pragma: no cover
    """R = Rz(c) @ Ry(b) @ Rx(a) (``euler_to_matrix``) and its three partial derivatives, each (3, 3),
    written out."""
    cp, sp, cy, sy, cr, sr = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    R = _mat3(cr * cy, cr * sy * sp - sr * cp, cr * sy * cp + sr * sp,
              sr * cy, sr * sy * sp + cr * cp, sr * sy * cp - cr * sp,
              -sy, cy * sp, cy * cp)
    d_pitch = _mat3(0.0, cr * sy * cp + sr * sp, -cr * sy * sp + sr * cp,
                    0.0, sr * sy * cp - cr * sp, -sr * sy * sp - cr * cp,
                    0.0, cy * cp, -cy * sp)
    d_yaw = _mat3(-cr * sy, cr * cy * sp, cr * cy * cp,
                  -sr * sy, sr * cy * sp, sr * cy * cp,
                  -cy, -sy * sp, -sy * cp)
    d_roll = _mat3(-sr * cy, -sr * sy * sp - cr * cp, -sr * sy * cp + cr * sp,
                   cr * cy, cr * sy * sp - sr * cp, cr * sy * cp + sr * sp,
                   0.0, 0.0, 0.0)
    return R, d_pitch, d_yaw, d_roll


@njit(cache=True)
def _shape_world(v, free, mean, basis, c_std):  # pragma: no cover
    """(shape (n_pts, 3), world (n_pts, 3), s, R) at v; the appearance from v[7:] when ``free``."""
    n_pts = mean.shape[0]
    shape = np.zeros((n_pts, 3))
    if free:
        for c in range(basis.shape[0]):
            cc = v[7 + c] * c_std[c]
            for p in range(n_pts):
                for k in range(3):
                    shape[p, k] += cc * basis[c, p, k]
    for p in range(n_pts):
        for k in range(3):
            shape[p, k] += mean[p, k]
    R, _, _, _ = _rotations(v[0], v[1], v[2])
    s = np.exp(v[5])
    world = np.empty((n_pts, 3))
    for p in range(n_pts):
        for i in range(3):
            world[p, i] = s * shape[p, 0] * R[i, 0] + s * shape[p, 1] * R[i, 1] + s * shape[p, 2] * R[i, 2]
        world[p, 0] += v[3]
        world[p, 1] += v[4]
        world[p, 2] += v[6]
    return shape, world, s, R


@njit(cache=True)
def _residuals_nb(v, free, mean, basis, c_std, Ks, Rs, ts, pts, sqrtw, scales, scale_sigma, depth_sigma,
                  pivot):  # pragma: no cover
    """The residuals (n_views·2·n_pts + 2 [+ n_C],) of :meth:`_Problem.residuals`; sqrtw: (n_views, n_pts)
    the points' square-rooted weights; scales: (n_views,) the views' pixel length of 1σ."""
    n_pts = mean.shape[0]
    n_v = Ks.shape[0]
    n_c = basis.shape[0]
    shape, world, s, R = _shape_world(v, free, mean, basis, c_std)
    out = np.empty(n_v * 2 * n_pts + 2 + (n_c if free else 0))
    r = 0
    for k in range(n_v):
        K, Rc, t = Ks[k], Rs[k], ts[k]
        for p in range(n_pts):
            x, y, z = _in_camera(Rc, t, world, p)
            if z > 1e-6:
                u = K[0, 0] * x / z + K[0, 1] * y / z + K[0, 2]
                w = K[1, 1] * y / z + K[1, 2]
                out[r] = (u - pts[k, p, 0]) / scales[k] * sqrtw[k, p]
                out[r + 1] = (w - pts[k, p, 1]) / scales[k] * sqrtw[k, p]
            else:  # behind the camera: as bad as it gets
                out[r] = 1e3
                out[r + 1] = 1e3
            r += 2
    out[r] = np.log(s) / scale_sigma
    out[r + 1] = (v[6] - pivot * np.cos(v[1]) * np.cos(v[0])) / depth_sigma
    r += 2
    if free:
        for c in range(n_c):
            out[r + c] = v[7 + c]
    return out


@njit(cache=True)
def _jacobian_nb(v, free, mean, basis, c_std, Ks, Rs, ts, pts, sqrtw, scales, scale_sigma, depth_sigma,
                 pivot):  # pragma: no cover
    """The residuals' derivatives in v, (n_residuals, v.size), as :meth:`_Problem.jacobian`."""
    n_pts = mean.shape[0]
    n_v = Ks.shape[0]
    n_c = basis.shape[0]
    n_var = v.size
    shape, world, s, R = _shape_world(v, free, mean, basis, c_std)
    _, d0, d1, d2 = _rotations(v[0], v[1], v[2])
    dw = np.zeros((n_pts, 3, n_var))
    for p in range(n_pts):
        for i in range(3):
            dw[p, i, 0] = s * (shape[p, 0] * d0[i, 0] + shape[p, 1] * d0[i, 1] + shape[p, 2] * d0[i, 2])
            dw[p, i, 1] = s * (shape[p, 0] * d1[i, 0] + shape[p, 1] * d1[i, 1] + shape[p, 2] * d1[i, 2])
            dw[p, i, 2] = s * (shape[p, 0] * d2[i, 0] + shape[p, 1] * d2[i, 1] + shape[p, 2] * d2[i, 2])
            dw[p, i, 5] = world[p, i] - (v[3] if i == 0 else (v[4] if i == 1 else v[6]))
        dw[p, 0, 3] = 1.0
        dw[p, 1, 4] = 1.0
        dw[p, 2, 6] = 1.0
    if free:
        for c in range(n_c):
            sc = s * c_std[c]
            for p in range(n_pts):
                for i in range(3):
                    dw[p, i, 7 + c] = sc * (basis[c, p, 0] * R[i, 0] + basis[c, p, 1] * R[i, 1]
                                            + basis[c, p, 2] * R[i, 2])
    n_rows = n_v * 2 * n_pts + 2 + (n_c if free else 0)
    J = np.zeros((n_rows, n_var))
    gw = np.empty((2, 3))
    r = 0
    for k in range(n_v):
        K, Rc, t = Ks[k], Rs[k], ts[k]
        for p in range(n_pts):
            x, y, z = _in_camera(Rc, t, world, p)
            if z > 1e-6:  # else a constant residual: zero rows
                g00, g01, g02 = K[0, 0] / z, K[0, 1] / z, -(K[0, 0] * x + K[0, 1] * y) / z ** 2
                g11, g12 = K[1, 1] / z, -K[1, 1] * y / z ** 2
                for i in range(3):
                    gw[0, i] = g00 * Rc[0, i] + g01 * Rc[1, i] + g02 * Rc[2, i]
                    gw[1, i] = g11 * Rc[1, i] + g12 * Rc[2, i]
                f = sqrtw[k, p] / scales[k]
                for a in range(2):
                    for j in range(n_var):
                        J[r + a, j] = (gw[a, 0] * dw[p, 0, j] + gw[a, 1] * dw[p, 1, j]
                                       + gw[a, 2] * dw[p, 2, j]) * f
            r += 2
    J[r, 5] = 1.0 / scale_sigma
    J[r + 1, 0] = pivot * np.cos(v[1]) * np.sin(v[0]) / depth_sigma
    J[r + 1, 1] = pivot * np.sin(v[1]) * np.cos(v[0]) / depth_sigma
    J[r + 1, 6] = 1.0 / depth_sigma
    r += 2
    if free:
        for c in range(n_c):
            J[r + c, 7 + c] = 1.0
    return J


@njit(cache=True)
def _soft_l1_scaled(f, J, f_scale):  # pragma: no cover
    """The soft-L1 cost of f and, in place, the residuals and Jacobian scaled for the loss (scipy's
    ``scale_for_robust_loss_function``)."""
    m = f.size
    c2 = f_scale ** 2
    cost = 0.0
    for i in range(m):
        z = (f[i] / f_scale) ** 2
        t = 1.0 + z
        cost += 2.0 * (t ** 0.5 - 1.0) * c2
        rho1 = t ** -0.5
        rho2 = -0.5 * t ** -1.5 / c2
        js = rho1 + 2.0 * rho2 * f[i] ** 2
        if js < _EPS:
            js = _EPS
        js = js ** 0.5
        f[i] *= rho1 / js
        for j in range(J.shape[1]):
            J[i, j] *= js
    return 0.5 * cost


@njit(cache=True)
def _soft_l1_cost(f, f_scale):  # pragma: no cover
    total = 0.0
    for i in range(f.size):
        total += 2.0 * ((1.0 + (f[i] / f_scale) ** 2) ** 0.5 - 1.0)
    return 0.5 * f_scale ** 2 * total


@njit(cache=True)
def _trust_region_step(n, m, uf, s, VT, Delta, initial_alpha):  # pragma: no cover
    """scipy's ``solve_lsq_trust_region`` (More's method on one SVD, VT the right singular vectors as
    rows): (step, alpha)."""
    suf = np.empty(n)
    for i in range(n):
        suf[i] = s[i] * uf[i]
    full_rank = False
    if m >= n:
        full_rank = s[n - 1] > _EPS * m * s[0]
    p = np.empty(n)
    if full_rank:
        _combine(VT, uf, s, 0.0, False, p)
        for i in range(n):
            p[i] = -p[i]
        if _norm(p) <= Delta:
            return p, 0.0
    alpha_upper = _norm(suf) / Delta
    if full_rank:
        phi, phi_prime = _phi(suf, s, 0.0, Delta)
        alpha_lower = -phi / phi_prime
    else:
        alpha_lower = 0.0
    if not full_rank and initial_alpha == 0:
        alpha = max(0.001 * alpha_upper, (alpha_lower * alpha_upper) ** 0.5)
    else:
        alpha = initial_alpha
    for _ in range(10):
        if alpha < alpha_lower or alpha > alpha_upper:
            alpha = max(0.001 * alpha_upper, (alpha_lower * alpha_upper) ** 0.5)
        phi, phi_prime = _phi(suf, s, alpha, Delta)
        if phi < 0:
            alpha_upper = alpha
        ratio = phi / phi_prime
        alpha_lower = max(alpha_lower, alpha - ratio)
        alpha -= (phi + Delta) * ratio / Delta
        if np.abs(phi) < 0.01 * Delta:
            break
    _combine(VT, suf, s, alpha, True, p)
    scale = -Delta / _norm(p)
    for i in range(n):
        p[i] *= scale
    return p, alpha


@njit(cache=True)
def _phi(suf, s, alpha, Delta):  # pragma: no cover
    """More's function of alpha (the regularised step's norm minus Delta) and its derivative."""
    q = np.empty(suf.size)
    acc = 0.0
    for i in range(suf.size):
        denom = s[i] ** 2 + alpha
        q[i] = suf[i] / denom
        acc += suf[i] ** 2 / denom ** 3
    p_norm = _norm(q)
    return p_norm - Delta, -acc / p_norm


@njit(cache=True)
def _combine(VT, u, s, alpha, damped, out):  # pragma: no cover
    """out = V @ (u / s) (damped: V @ (u / (s² + alpha))), V = VT.T."""
    n = out.size
    w = np.empty(n)
    for i in range(n):
        w[i] = u[i] / (s[i] ** 2 + alpha) if damped else u[i] / s[i]
    for j in range(n):
        acc = 0.0
        for i in range(n):
            acc += VT[i, j] * w[i]
        out[j] = acc


@njit(cache=True)
def _at_times(A, x, out):  # pragma: no cover
    """out = A.T @ x."""
    out[:] = 0.0
    for i in range(A.shape[0]):
        xi = x[i]
        for j in range(A.shape[1]):
            out[j] += A[i, j] * xi


@njit(cache=True)
def _least_squares_nb(x0, free, mean, basis, c_std, Ks, Rs, ts, pts, sqrtw, scales, scale_sigma, depth_sigma,
                      pivot, x_scale, f_scale, max_nfev, ftol, xtol, gtol):  # pragma: no cover
    """Soft-L1 least squares of the residuals from x0, as scipy's unbounded "trf" with tr_solver "exact"
    and an array x_scale: (x, cost)."""
    args = (free, mean, basis, c_std, Ks, Rs, ts, pts, sqrtw, scales, scale_sigma, depth_sigma, pivot)
    x = x0.copy()
    n = x.size
    f = _residuals_nb(x, *args)
    J = _jacobian_nb(x, *args)
    m = f.size
    nfev = 1
    cost = _soft_l1_scaled(f, J, f_scale)
    g = np.empty(n)
    _at_times(J, f, g)
    scale = x_scale
    xs = np.empty(n)
    for i in range(n):
        xs[i] = x0[i] * (1.0 / scale[i])
    Delta = _norm(xs)
    if Delta == 0:
        Delta = 1.0
    alpha = 0.0
    status = 0
    J_h = np.empty((m, n))
    g_h = np.empty(n)
    uf = np.empty(n)
    Js = np.empty(m)
    step = np.empty(n)
    while True:
        g_norm = 0.0
        for i in range(n):
            g_norm = max(g_norm, abs(g[i]))
        if g_norm < gtol:
            status = 1
        if status != 0 or nfev == max_nfev:
            break
        for r in range(m):
            for i in range(n):
                J_h[r, i] = J[r, i] * scale[i]
        for i in range(n):
            g_h[i] = scale[i] * g[i]
        U, sv, VT = np.linalg.svd(J_h, full_matrices=False)
        _at_times(U, f, uf)
        actual_reduction = -1.0
        x_new = x
        f_new = f
        cost_new = cost
        while actual_reduction <= 0 and nfev < max_nfev:
            step_h, alpha = _trust_region_step(n, m, uf, sv, VT, Delta, alpha)
            for r in range(m):
                acc = 0.0
                for i in range(n):
                    acc += J_h[r, i] * step_h[i]
                Js[r] = acc
            predicted_reduction = -(0.5 * np.dot(Js, Js) + np.dot(step_h, g_h))
            x_new = np.empty(n)
            for i in range(n):
                step[i] = scale[i] * step_h[i]
                x_new[i] = x[i] + step[i]
            f_new = _residuals_nb(x_new, *args)
            nfev += 1
            step_h_norm = _norm(step_h)
            if not _all_finite(f_new):
                Delta = 0.25 * step_h_norm
                continue
            cost_new = _soft_l1_cost(f_new, f_scale)
            actual_reduction = cost - cost_new
            # the trust region's radius from the step's quality (scipy's update_tr_radius)
            if predicted_reduction > 0:
                ratio = actual_reduction / predicted_reduction
            elif predicted_reduction == actual_reduction == 0:
                ratio = 1.0
            else:
                ratio = 0.0
            Delta_new = Delta
            if ratio < 0.25:
                Delta_new = 0.25 * step_h_norm
            elif ratio > 0.75 and step_h_norm > 0.95 * Delta:
                Delta_new = Delta * 2.0
            # termination (scipy's check_termination)
            ftol_ok = actual_reduction < ftol * cost and ratio > 0.25
            xtol_ok = _norm(step) < xtol * (xtol + _norm(x))
            if ftol_ok or xtol_ok:
                status = 2 if not xtol_ok else (4 if ftol_ok else 3)
                break
            alpha *= Delta / Delta_new
            Delta = Delta_new
        if actual_reduction > 0:
            x = x_new
            f = f_new
            cost = cost_new
            J = _jacobian_nb(x, *args)
            _soft_l1_scaled(f, J, f_scale)
            _at_times(J, f, g)
    return x, cost

def landmarks_per_camera(images: Sequence[np.ndarray], localiser) -> list[np.ndarray | None]:
    """Each image's best face by a localiser (see :class:`facecast.locate.base.Localiser`): its (68, 2)
    points, or None where it finds no face. images: (H, W) uint8 or (H, W, 3) uint8 RGB, one per camera."""
    out: list[np.ndarray | None] = []
    for image in images:
        faces = localiser.locate(np.asarray(image))
        out.append(np.asarray(faces[0].points, dtype=np.float64) if faces else None)
    return out
