"""A plausibility check for generic fits: is a solution mirror-flipped or over-turned?

A generic fit of a turned face has two classic wrong answers that explain part of the images well: the
face turned the other way at the same place (a mirror flip; in a stereo rig the two cameras' roles swap)
and the face turned further than it is (an over-turned profile, which hides the half of the face the
model fits badly). Each is one rigid re-posing of the solution about its own face centroid, so the check
builds those re-posings (:func:`mirrored`, :func:`turned`) and scores them on the fit's objective in every
camera: a solution that one of its re-posings beats is rejected, and the best re-posing is what to
continue from. Landmarks that the solution places on triangles no camera sees count too: a solution
whose landmarks are hidden from every camera cannot be checked against the images and is rejected.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import UsageError
from ..geometry import Camera, euler_to_matrix_batch
from .objective import KernelTables, evaluate, geometry, split

REASONS = ("", "mirror", "over-turned", "hidden")


@dataclass(frozen=True)
class CheckSettings:
    """mirror: probe the mirror flip; turn_back_deg: probe the solution turned this many degrees back
    towards frontal (each); margin: an alternative must beat the solution's summed error by this much;
    min_seen: the fraction of landmarks at least one camera must see."""

    mirror: bool = True
    turn_back_deg: tuple[float, ...] = (20.0, 40.0)
    margin: float = 0.0
    min_seen: float = 0.5

    def __post_init__(self) -> None:
        if any(not (0.0 < float(a) < 180.0) for a in self.turn_back_deg):
            raise UsageError(f"turn_back_deg must be angles between 0 and 180 degrees, got "
                             f"{self.turn_back_deg}")
        if not 0.0 <= self.min_seen <= 1.0:
            raise UsageError(f"min_seen must be a fraction between 0 and 1, got {self.min_seen}")


@dataclass(frozen=True, eq=False)
class Verdict:
    """ok: the solution stands; reason: why not ("mirror", "over-turned", "hidden", "" when ok); x: (d,)
    the chromosome to continue from (the solution, or the re-posing that beat it); errors: (k,) the
    summed errors of the solution and of each probe; warps: spent on the probes."""

    ok: bool
    reason: str
    x: np.ndarray
    errors: np.ndarray
    warps: int


def _centroids(tables: KernelTables, X: np.ndarray) -> np.ndarray:
    """(n, d) -> (n, 3): the model shape's landmark centroid in model coordinates."""
    C, _ = split(X, tables.n_params)
    shapes = tables.shape_mean + np.tensordot(C, tables.shape_basis, axes=1)
    return shapes.mean(axis=1)


def reposed(tables: KernelTables, X, angles) -> np.ndarray:
    """The chromosomes X (n, d) with their pose angles replaced by ``angles`` (n, 3) [pitch, yaw, roll],
    the offset (and the depth gene, when X has one) moved so that the face's landmark centroid stays put."""
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    angles = np.asarray(angles, dtype=np.float64).reshape(len(X), 3)
    n_c = tables.n_params
    _, P = split(X, n_c)
    c = _centroids(tables, X)
    before = np.einsum("nij,nj->ni", euler_to_matrix_batch(P[:, :3]), c) * P[:, 5, None]
    after = np.einsum("nij,nj->ni", euler_to_matrix_batch(angles), c) * P[:, 5, None]
    out = X.copy()
    out[:, n_c:n_c + 3] = angles
    out[:, n_c + 3:n_c + 5] += (before - after)[:, :2]
    if X.shape[1] > n_c + 6:
        out[:, n_c + 6] += (before - after)[:, 2]
    return out


def mirrored(tables: KernelTables, X) -> np.ndarray:
    """The mirror flip about the rig's sagittal plane, in place: yaw and roll negated, the face centroid
    kept. (n, d) -> (n, d)."""
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    _, P = split(X, tables.n_params)
    return reposed(tables, X, P[:, :3] * np.array([1.0, -1.0, -1.0]))


def turned(tables: KernelTables, X, delta_yaw: float) -> np.ndarray:
    """The solutions turned by ``delta_yaw`` radians of yaw about their face centroid. (n, d) -> (n, d)."""
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    _, P = split(X, tables.n_params)
    angles = P[:, :3].copy()
    angles[:, 1] += float(delta_yaw)
    return reposed(tables, X, angles)


def probes(tables: KernelTables, x: np.ndarray, settings: CheckSettings = CheckSettings()
           ) -> tuple[np.ndarray, tuple[str, ...]]:
    """The re-posings of one chromosome x (d,) the check scores: (k, d) and their reasons (k,)."""
    x = np.asarray(x, dtype=np.float64).reshape(1, -1)
    yaw = float(x[0, tables.n_params + 1])
    rows, reasons = [], []
    if settings.mirror and abs(yaw) > 1e-9:
        rows.append(mirrored(tables, x)[0])
        reasons.append("mirror")
    for deg in settings.turn_back_deg:
        back = min(np.radians(float(deg)), abs(yaw))
        if back > 1e-9:
            rows.append(turned(tables, x, -np.sign(yaw) * back)[0])
            reasons.append("over-turned")
    return (np.stack(rows) if rows else np.empty((0, x.shape[1]))), tuple(reasons)


def seen_fraction(tables: KernelTables, x: np.ndarray, cameras: Sequence[Camera]) -> float:
    """The fraction of landmarks on a triangle that at least one camera sees, for chromosome x (d,)."""
    seen = np.zeros(tables.shape_mean.shape[0], dtype=bool)
    for cam in cameras:
        _, tri_vis = geometry(tables, np.asarray(x, dtype=np.float64)[None], cam)
        seen[np.unique(tables.triangles[tri_vis[0]])] = True
    return float(seen.mean())


def check_solution(tables: KernelTables, x, images, cameras: Sequence[Camera], *,
                   settings: CheckSettings = CheckSettings(), low=None, high=None, min_visible: float = 0.15,
                   kernel: str = "numba", detrend: bool = True) -> Verdict:
    """Check a solution x (d,) against its mirror flip and its turned-back re-posings on the summed
    objective over ``cameras`` (their ``images``, as :func:`objective.evaluate` takes them).

    Re-posings are clipped to [low, high] (d,) when given. Returns a :class:`Verdict`; one warp per camera
    per chromosome scored (the solution included).
    """
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    alt, reasons = probes(tables, x, settings)
    if low is not None and high is not None and len(alt):
        alt = np.clip(alt, low, high)
    X = np.vstack([x[None], alt])
    ev = evaluate(tables, X, images, list(cameras), min_visible, kernel, detrend)
    f = ev.F.sum(axis=1)
    best = int(np.argmin(f))
    if seen_fraction(tables, x, cameras) < settings.min_seen:
        return Verdict(ok=False, reason="hidden", x=X[best], errors=f, warps=ev.warps)
    if best > 0 and f[best] < f[0] - settings.margin:
        return Verdict(ok=False, reason=reasons[best - 1], x=X[best], errors=f, warps=ev.warps)
    return Verdict(ok=True, reason="", x=x, errors=f, warps=ev.warps)


@dataclass(frozen=True, eq=False)
class RankedStart:
    """The start the check chose: x (d,); reason: "" (the given start) or the re-posing's reason; errors:
    (k,) the best probe's summed error per candidate (the given start first); warps: spent."""

    x: np.ndarray
    reason: str
    errors: np.ndarray
    warps: int


def rank_start(tables: KernelTables, x0, sigma, images, cameras: Sequence[Camera], rng: np.random.Generator,
               *,
               low, high, n_probe: int = 12, settings: CheckSettings = CheckSettings(),
               min_visible: float = 0.15, kernel: str = "numba", detrend: bool = True) -> RankedStart:
    """The start x0 (d,) against its mirror flip and turned-back re-posings: each candidate is probed with
    itself and ``n_probe - 1`` chromosomes spread by ``sigma`` (d,) around it (clipped to [low, high]), on
    the summed objective over ``cameras``; the candidate with the best probe wins (ties: x0), and the
    winning probe is the start returned. One warp per camera per probe.
    """
    x0 = np.asarray(x0, dtype=np.float64).reshape(-1)
    alt, reasons = probes(tables, x0, settings)
    cands = np.vstack([x0[None], np.clip(alt, low, high)]) if len(alt) else x0[None]
    sigma = np.broadcast_to(np.asarray(sigma, dtype=np.float64), x0.shape)
    n_probe = max(int(n_probe), 1)
    X = np.repeat(cands, n_probe, axis=0)
    jitter = rng.normal(size=X.shape) * sigma
    jitter[::n_probe] = 0.0  # each candidate itself is one of its probes
    X = np.clip(X + jitter, low, high)
    ev = evaluate(tables, X, images, list(cameras), min_visible, kernel, detrend)
    f = ev.F.sum(axis=1).reshape(len(cands), n_probe)
    best_per = f.min(axis=1)
    win = int(np.argmin(best_per))
    x = X[win * n_probe + int(np.argmin(f[win]))]
    return RankedStart(x=x, reason="" if win == 0 else reasons[win - 1], errors=best_per, warps=ev.warps)
