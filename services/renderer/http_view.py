"""The renderer's live HTTP view: facecast/web.py's page with one tile per player, whose ids are
checked as the wire checks them, each tile labelled with the player's fps, latency and playout
delay; in the grid layout the grid is the renderer's page, every tile where it was drawn."""

from __future__ import annotations

import threading

import cv2
import numpy as np

from facecast.errors import UsageError
from facecast.web import LiveView
from protocol.keys import validate_id
from protocol.limits import ProtocolError

BACKGROUND = (24, 24, 24)


def figures_label(figures: dict) -> str:
    """"25 fps 12/30 ms +3 ms": frames drawn per second, capture->drawn p50/p99 and the playout
    delay, from one player's entry of RendererService.stats()["players"]."""
    def ms(key):
        v = figures.get(key)
        return "-" if v is None else f"{v:.0f}"
    return (f"{figures.get('fps', 0.0):.0f} fps {ms('latency_ms_p50')}/{ms('latency_ms_p99')} ms "
            f"+{ms('delay_ms')} ms")


def label(rgb: np.ndarray, text: str, name: str) -> np.ndarray:
    """A copy of ``rgb`` ((h, w, 3) uint8) with ``text`` at the top and ``name`` at the bottom."""
    out = np.ascontiguousarray(rgb).copy()
    h = out.shape[0]
    scale = 0.35 if out.shape[1] < 240 else 0.5
    for s, y in ((text, int(14 * scale / 0.35)), (name, h - 6)):
        cv2.putText(out, s, (4, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, s, (4, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


class Viewer(LiveView):
    """A LiveView that accepts only valid player ids (protocol/keys.py) as tile names and labels
    each tile with its player's figures (``set_figures``); with ``set_layout`` its grid places
    the tiles as the renderer's page does."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._figures: dict[str, dict] = {}
        self._images: dict[str, np.ndarray] = {}
        self._layout: dict[str, tuple[int, int]] | None = None
        self._tile_size: tuple[int, int] | None = None
        self._mutex = threading.Lock()

    def check_name(self, name: str) -> None:
        try:
            validate_id(name, "player")
        except ProtocolError as exc:
            raise UsageError(str(exc)) from None

    def set_figures(self, figures: dict[str, dict]) -> None:
        """player -> its entry of RendererService.stats()["players"]."""
        with self._mutex:
            self._figures = dict(figures)

    def set_layout(self, layout: dict[str, tuple[int, int]], tile: tuple[int, int]) -> None:
        """player -> (x, y) of its tile in the page; tile: (width, height) of every tile."""
        with self._mutex:
            self._layout = dict(layout)
            self._tile_size = tile

    def update(self, name: str, rgb: np.ndarray) -> None:
        self.check_name(name)
        with self._mutex:
            figures = self._figures.get(name, {})
        labelled = label(rgb, figures_label(figures), name)
        with self._mutex:
            self._images[name] = labelled
        super().update(name, labelled)

    def remove(self, name: str) -> None:
        with self._mutex:
            self._images.pop(name, None)
        super().remove(name)

    def grid(self) -> np.ndarray:
        with self._mutex:
            layout, tile, images = self._layout, self._tile_size, dict(self._images)
        if layout is None or tile is None or not images:
            return super().grid()
        w, h = tile
        placed = {p: xy for p, xy in layout.items() if p in images}
        if not placed:
            return super().grid()
        width = max(x for x, _ in placed.values()) + w
        height = max(y for _, y in placed.values()) + h
        canvas = np.full((height, width, 3), BACKGROUND, np.uint8)
        for p, (x, y) in placed.items():
            img = images[p]
            if img.shape[:2] != (h, w):
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            canvas[y:y + h, x:x + w] = img
        return canvas

    def status(self) -> dict:
        out = super().status()
        with self._mutex:
            figures = dict(self._figures)
        for p, entry in out["players"].items():
            f = figures.get(p, {})
            entry.update({k: f.get(k) for k in ("fps", "latency_ms_p50", "latency_ms_p99", "delay_ms",
                                               "jitter_ms", "late_share")})
        return out
