"""The benchmarks' figures, drawn with matplotlib off screen: cumulative error distributions (CED)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from facecast.errors import DataError, UsageError
from facecast.metrics import ced_curve

try:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
except ImportError:  # the optional "bench" extra
    raise UsageError("the benchmark figures need matplotlib: pip install -e '.[bench]'") from None

DPI = 100


def ced_figure(panels: Mapping[str, Mapping[str, Sequence[float]]], xs=None,
               panel_size: tuple[int, int] = (640, 480), xlabel: str = "error (fraction of D_eye)",
               ylabel: str = "fraction of frames") -> Figure:
    """CED curves, one panel per entry of ``panels`` ({title: {label: errors (n_frames,)}}), side by
    side, each ``panel_size`` (W, H) pixels. ``xs``: the thresholds, as for :func:`ced_curve`;
    ``xlabel``/``ylabel``: what the error is normalised by and what is counted."""
    xs = np.linspace(0.0, 0.5, 101) if xs is None else np.asarray(xs, dtype=np.float64)
    x_max = float(xs[-1]) if xs[-1] > 0 else 1.0
    w, h = panel_size
    n = max(1, len(panels))
    fig = Figure(figsize=(w * n / DPI, h / DPI), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)  # drawn by Agg: no display, no pyplot state
    for ax, (title, curves) in zip(fig.subplots(1, n, squeeze=False)[0], panels.items(), strict=False):
        for label, errors in curves.items():
            ax.plot(*ced_curve(errors, xs), linewidth=2, label=str(label))
        ax.set(xlim=(0.0, x_max), ylim=(0.0, 1.02), xlabel=xlabel, ylabel=ylabel,
               title=title)
        ax.grid(True, color="0.9")
        if curves:
            ax.legend(loc="lower right")
    return fig


def plot_ced(panels: Mapping[str, Mapping[str, Sequence[float]]], path, xs=None,
             panel_size: tuple[int, int] = (640, 480), **labels: str) -> Path:
    """Write :func:`ced_figure` as a PNG at ``path`` (``labels``: its xlabel/ylabel); returns the path."""
    return _save(ced_figure(panels, xs, panel_size, **labels), path, "the CED plot")


def _save(fig: Figure, path, what: str) -> Path:
    """Write ``fig`` as a PNG at ``path``; DataError naming ``what`` when the file cannot be written."""
    path = Path(path)
    try:
        fig.savefig(path, dpi=DPI, format="png")
    except OSError as exc:
        raise DataError(f"could not write {what} to {path} ({exc.strerror or exc}); check the "
                        "folder exists and is writable") from None
    return path



def plot_series(panels: Mapping[str, tuple[Sequence[float], Mapping[str, Sequence[float]]]], path,
                xlabel: str = "time (min)", panel_size: tuple[int, int] = (640, 300)) -> Path:
    """Time series stacked in panels, one per entry of ``panels`` ({title: (times, {label: values})}),
    each ``panel_size`` (W, H) pixels, sharing the time axis; written as a PNG at ``path``."""
    w, h = panel_size
    fig = Figure(figsize=(w / DPI, h * max(len(panels), 1) / DPI), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(max(len(panels), 1), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (title, (times, curves)) in zip(axes, panels.items(), strict=False):
        for label, values in curves.items():
            ax.plot(np.asarray(times, dtype=np.float64), np.asarray(values, dtype=np.float64), label=label)
        ax.set_ylabel(title)
        ax.grid(True, alpha=0.3)
        if len(curves) > 1:
            ax.legend(loc="upper left")
    axes[-1].set_xlabel(xlabel)
    return _save(fig, path, "the plot")
