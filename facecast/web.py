"""A live HTTP view of named images on localhost: an HTML grid, an MJPEG stream, JPEG stills and
a JSON status. A producer (the renderer, enrolment) pushes each tile's latest RGB image with
``LiveView.update``.

Routes: ``/`` (page), ``/stream.mjpg`` (grid as multipart MJPEG), ``/frame.jpg`` (grid now),
``/player/<name>.jpg`` (one tile now), ``/status.json``.

A producer may also open a landmark review (``open_review``): ``/review`` is a page on which the user
drags any landmark of each image (zoom, the point's index shown, undo, arrow-key nudges) and accepts;
``/review/items.json`` lists the images and their points, ``/review/image/<name>.png`` is one image,
``POST /review/points/<name>`` saves one image's points (each change, at once) and ``POST /review/accept``
ends the review (``wait_review`` returns).
"""

from __future__ import annotations

import html
import json
import logging
import math
import re
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np

from .errors import FacecastError, NetworkError, UsageError

log = logging.getLogger("facecast.web")

_BOUNDARY = "facecastframe"
_BACKGROUND = (24, 24, 24)
# Names go into URL paths, CSS selectors and the page as they are.
_NAME = re.compile(r"[A-Za-z0-9_.-]+")


# The review page's HTML, CSS and script, served as they are.
REVIEW_PAGE = Path(__file__).with_name("landmarks.html")
# The largest request body the review accepts (68 points as JSON take about 2 kB).
_MAX_BODY = 1 << 20


@dataclass(frozen=True, eq=False)
class ReviewItem:
    """One image to review: name (letters, digits, '_', '-', '.'), group (the row it is shown in, e.g.
    "key 03"), label (e.g. the camera), rgb: (h, w, 3) uint8, points: (n_points, 2) float64 0-based
    pixel-centre coordinates."""

    name: str
    group: str
    label: str
    rgb: np.ndarray
    points: np.ndarray


class _Review:
    """A landmark review in progress: the items, their current points, and the save callback."""

    def __init__(self, items: Sequence[ReviewItem], on_save: Callable[[str, np.ndarray], None]) -> None:
        self.items = {it.name: it for it in items}
        self.order = [it.name for it in items]
        self.points = {it.name: np.array(it.points, dtype=np.float64) for it in items}
        self.png: dict[str, bytes] = {}
        self.saves = 0
        self.accepted = False
        self.on_save = on_save


@dataclass
class _Tile:
    rgb: np.ndarray
    updates: int
    updated: float
    jpeg: bytes | None = None


class _Server(ThreadingHTTPServer):
    """Joins its handler threads on close, after cutting the connections they may be blocked on
    (an idle browser connection, an MJPEG stream), so nothing outlives ``LiveView.stop``."""

    daemon_threads = False
    block_on_close = True

    def __init__(self, *args, **kwargs) -> None:
        self._connections: set[socket.socket] = set()
        self._connections_lock = threading.Lock()
        super().__init__(*args, **kwargs)

    def process_request(self, request, client_address) -> None:
        with self._connections_lock:
            self._connections.add(request)
        super().process_request(request, client_address)

    def shutdown_request(self, request) -> None:
        with self._connections_lock:
            self._connections.discard(request)
        super().shutdown_request(request)

    def cut_connections(self) -> None:
        with self._connections_lock:
            connections = list(self._connections)
        for connection in connections:
            try:
                connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


def compose_grid(images: dict[str, np.ndarray], tile: tuple[int, int]) -> np.ndarray:
    """Every tile's image, resized to ``tile`` = (width, height) and labelled, in a near-square
    grid ordered by name. images: name -> (h, w, 3) uint8 RGB. Returns (H, W, 3) uint8."""
    width, height = tile
    names = sorted(images)
    if not names:
        canvas = np.full((height, width, 3), _BACKGROUND, np.uint8)
        cv2.putText(canvas, "waiting for players", (10, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    (200, 200, 200), 1, cv2.LINE_AA)
        return canvas
    cols = math.ceil(math.sqrt(len(names)))
    rows = math.ceil(len(names) / cols)
    canvas = np.full((rows * height, cols * width, 3), _BACKGROUND, np.uint8)
    for i, name in enumerate(names):
        r, c = divmod(i, cols)
        img = images[name]
        if img.shape[:2] != (height, width):
            img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
        cell = canvas[r * height:(r + 1) * height, c * width:(c + 1) * width]
        cell[:] = img
        cv2.putText(cell, name, (6, height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return canvas


def encode_jpeg(rgb: np.ndarray, quality: int = 85) -> bytes:
    """(h, w, 3) uint8 RGB -> JPEG bytes."""
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return data.tobytes()


def _page(title: str, players: list[str], refresh_ms: int, review: bool = False) -> str:
    tiles = "\n".join(
        f'<figure data-player="{html.escape(p)}"><img src="/player/{html.escape(p)}.jpg" '
        f'alt="{html.escape(p)}"><figcaption>{html.escape(p)}</figcaption></figure>' for p in players)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ background: #181818; color: #ddd; font-family: sans-serif; margin: 8px; }}
#grid {{ display: grid; grid-template-columns: repeat(auto-fill, minmax(240px, 1fr)); gap: 8px; }}
figure {{ margin: 0; }} img {{ width: 100%; display: block; }}
</style></head>
<body><div id="grid">
{tiles}
</div>
<p id="info">{len(players)} player(s) &middot; <a href="/stream.mjpg">MJPEG grid</a>{
    ' &middot; <a id="review" href="/review">correct the landmarks</a>' if review else ''}</p>
<script>
const grid = document.getElementById("grid");
function tile(p) {{
  const f = document.createElement("figure"); f.dataset.player = p;
  const i = document.createElement("img"); i.alt = p; i.src = "/player/" + p + ".jpg";
  const c = document.createElement("figcaption"); c.textContent = p;
  f.append(i, c); return f;
}}
async function refresh() {{
  try {{
    const s = await (await fetch("/status.json", {{cache: "no-store"}})).json();
    const names = Object.keys(s.players).sort();
    for (const f of [...grid.children]) if (!names.includes(f.dataset.player)) f.remove();
    for (const p of names) {{
      let f = grid.querySelector(`figure[data-player="${{p}}"]`);
      if (!f) {{ f = tile(p); grid.append(f); }}
      f.querySelector("img").src = "/player/" + p + ".jpg?v=" + s.players[p].updates;
    }}
    document.getElementById("info").firstChild.textContent = names.length + " player(s) \\u00b7 ";
  }} catch (e) {{}}
}}
setInterval(refresh, {refresh_ms});
</script></body></html>
"""


class LiveView:
    """A threaded HTTP server on ``host`` (127.0.0.1 unless told) showing the latest images.

    ``port=0`` picks a free port (see ``url``). A context manager: the server stops on exit.
    ``check_name`` decides which tile names ``update`` accepts; a subclass may narrow it."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, title: str = "facecast",
                 tile: tuple[int, int] = (400, 300), quality: int = 85, max_fps: float = 30.0,
                 refresh_ms: int = 200) -> None:
        if not 1 <= quality <= 100 or max_fps <= 0:
            raise UsageError("JPEG quality must be 1..100 and max_fps > 0")
        self.title = title
        self.tile = tile
        self.quality = quality
        self.max_fps = max_fps
        self.refresh_ms = refresh_ms
        self._tiles: dict[str, _Tile] = {}
        self._lock = threading.Condition()
        self._version = 0
        self._grid_jpeg: tuple[int, bytes] | None = None
        self._stopping = threading.Event()
        self._started = time.time()
        self.streams = 0
        self._review: _Review | None = None
        try:
            self._server = _Server((host, port), self._handler_class())
        except OSError as exc:
            raise NetworkError(f"cannot serve the HTTP view on {host}:{port} ({exc.strerror}); "
                               "choose another port") from None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return int(self._server.server_address[1])

    @property
    def url(self) -> str:
        return f"http://{self._server.server_address[0]}:{self.port}/"

    def start(self) -> LiveView:
        if self._thread is None:
            self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.1},
                                            name="http view", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stopping.set()
        with self._lock:
            self._lock.notify_all()
        if self._thread is not None:
            self._server.shutdown()
            self._thread.join()
            self._thread = None
        self._server.cut_connections()
        self._server.server_close()

    def __enter__(self) -> LiveView:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- what the producer calls ---------------------------------------------------------------

    def check_name(self, name: str) -> None:
        """Raise UsageError unless ``name`` may name a tile: letters, digits, '_', '-' and '.'."""
        if not isinstance(name, str) or _NAME.fullmatch(name) is None:
            raise UsageError(f"a live view tile name may use only letters, digits, '_', '-' and '.', "
                             f"got {name!r}")

    def update(self, name: str, rgb: np.ndarray) -> None:
        """Show ``rgb`` ((h, w, 3) uint8) as tile ``name``'s latest image."""
        self.check_name(name)
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise UsageError(f"the HTTP view takes (h, w, 3) uint8 RGB images, got {rgb.shape} {rgb.dtype}")
        image = np.ascontiguousarray(rgb).copy()
        with self._lock:
            old = self._tiles.get(name)
            self._tiles[name] = _Tile(image, (old.updates if old else 0) + 1, time.time())
            self._version += 1
            self._lock.notify_all()

    def remove(self, name: str) -> None:
        with self._lock:
            if self._tiles.pop(name, None) is not None:
                self._version += 1
                self._lock.notify_all()

    def open_review(self, items: Sequence[ReviewItem], on_save: Callable[[str, np.ndarray], None]) -> None:
        """Offer ``items`` for correction on ``/review``. ``on_save(name, points (n_points, 2))`` is called
        (in a handler thread) with each image's points every time the user changes them; an exception it
        raises is the user's error, shown on the page."""
        items = list(items)
        if not items:
            raise UsageError("a landmark review needs at least one image")
        for it in items:
            self.check_name(it.name)
            rgb = np.asarray(it.rgb)
            pts = np.asarray(it.points, dtype=np.float64)
            if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
                raise UsageError(f"review image {it.name!r} must be (h, w, 3) uint8 RGB, got {rgb.shape}")
            if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
                raise UsageError(f"review points of {it.name!r} must be a finite (n, 2) array")
        if len({it.name for it in items}) != len(items):
            raise UsageError("review image names must be distinct")
        with self._lock:
            self._review = _Review(items, on_save)
            self._version += 1
            self._lock.notify_all()

    def wait_review(self, timeout: float | None = None) -> dict[str, np.ndarray]:
        """Block until the user accepts the review -> every image's final points (name -> (n, 2)).
        NetworkError when the view stops first or ``timeout`` seconds pass."""
        with self._lock:
            review = self._review
            if review is None:
                raise UsageError("no landmark review is open")
            done = self._lock.wait_for(lambda: review.accepted or self._stopping.is_set(), timeout)
            if not review.accepted:
                raise NetworkError("the landmark review ended before the points were accepted"
                                   if done else f"the landmarks were not accepted within {timeout:.0f} s")
            self._review = None
            self._version += 1
            return {name: review.points[name].copy() for name in review.order}

    def review_status(self) -> dict:
        """The open review as the page reads it: {"open", "accepted", "saves", "items": [...]}."""
        with self._lock:
            review = self._review
            if review is None:
                return {"open": False, "accepted": False, "saves": 0, "items": []}
            items = [{"name": n, "group": review.items[n].group, "label": review.items[n].label,
                      "width": int(review.items[n].rgb.shape[1]), "height": int(review.items[n].rgb.shape[0]),
                      "points": review.points[n].tolist()} for n in review.order]
            return {"open": True, "accepted": review.accepted, "saves": review.saves, "items": items}

    def review_png(self, name: str) -> bytes | None:
        with self._lock:
            review = self._review
            if review is None or name not in review.items:
                return None
            cached = review.png.get(name)
            rgb = review.items[name].rgb
        if cached is not None:
            return cached
        ok, data = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
        if not ok:
            raise ValueError("PNG encoding failed")
        with self._lock:
            review.png[name] = data.tobytes()
        return data.tobytes()

    def save_points(self, name: str, points: object) -> int:
        """Take the page's new points for image ``name`` -> the number of saves so far. UsageError
        when there is no such image or the points are not (n_points, 2) finite numbers inside it."""
        with self._lock:
            review = self._review
        if review is None or name not in review.items:
            raise UsageError(f"no image {name!r} is under review")
        old = review.points[name]
        try:
            pts = np.array(points, dtype=np.float64)
        except (TypeError, ValueError):
            raise UsageError("points must be a list of [x, y] numbers") from None
        item = review.items[name]
        h, w = item.rgb.shape[:2]
        if pts.shape != old.shape or not np.all(np.isfinite(pts)):
            raise UsageError(f"{name} takes {old.shape[0]} finite [x, y] points, got shape {pts.shape}")
        if np.any(pts < -w) or np.any(pts[:, 0] > 2 * w) or np.any(pts[:, 1] > 2 * h):
            raise UsageError(f"points of {name} must stay near its {w}x{h} image")
        review.on_save(name, pts)
        with self._lock:
            review.points[name] = pts
            review.saves += 1
            self._lock.notify_all()
            return review.saves

    def accept_review(self) -> None:
        with self._lock:
            if self._review is None:
                raise UsageError("no landmark review is open")
            self._review.accepted = True
            self._lock.notify_all()

    # --- what the handlers read ----------------------------------------------------------------

    def players(self) -> list[str]:
        with self._lock:
            return sorted(self._tiles)

    def grid(self) -> np.ndarray:
        with self._lock:
            images = {p: t.rgb for p, t in self._tiles.items()}
        return compose_grid(images, self.tile)

    def frame_jpeg(self) -> tuple[int, bytes]:
        """(version, JPEG of the grid), re-encoded only when something changed."""
        with self._lock:
            version = self._version
            cached = self._grid_jpeg
        if cached is not None and cached[0] == version:
            return cached
        data = encode_jpeg(self.grid(), self.quality)
        with self._lock:
            self._grid_jpeg = (version, data)
        return version, data

    def player_jpeg(self, player: str) -> bytes | None:
        with self._lock:
            tile = self._tiles.get(player)
            if tile is None:
                return None
            if tile.jpeg is not None:
                return tile.jpeg
            rgb = tile.rgb
        data = encode_jpeg(rgb, self.quality)
        with self._lock:
            if self._tiles.get(player) is tile:
                tile.jpeg = data
        return data

    def status(self) -> dict:
        now = time.time()
        with self._lock:
            players = {p: {"updates": t.updates, "age_s": round(now - t.updated, 3),
                           "height": int(t.rgb.shape[0]), "width": int(t.rgb.shape[1])}
                       for p, t in sorted(self._tiles.items())}
            version = self._version
        return {"players": players, "version": version, "streams": self.streams,
                "uptime_s": round(now - self._started, 3)}

    def wait_change(self, version: int, timeout: float) -> int:
        with self._lock:
            self._lock.wait_for(lambda: self._version != version or self._stopping.is_set(), timeout)
            return self._version

    def _handler_class(self) -> type[BaseHTTPRequestHandler]:
        viewer = self

        class Handler(BaseHTTPRequestHandler):
            server_version = "facecast"
            timeout = 30  # an idle connection is dropped after this many seconds

            def log_message(self, format: str, *args: object) -> None:
                log.debug("%s %s", self.address_string(), format % args)

            def _send(self, body: bytes, content_type: str, status: HTTPStatus = HTTPStatus.OK) -> None:
                self.send_response(status)
                self.send_header("Content-Type", content_type)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                if self.command != "HEAD":
                    self.wfile.write(body)

            def do_HEAD(self) -> None:
                self.do_GET()

            def do_GET(self) -> None:
                path = self.path.split("?", 1)[0]
                try:
                    if path in ("/", "/index.html"):
                        page = _page(viewer.title, viewer.players(), viewer.refresh_ms,
                                     review=viewer.review_status()["open"])
                        self._send(page.encode(), "text/html; charset=utf-8")
                    elif path == "/review":
                        self._send(REVIEW_PAGE.read_bytes(), "text/html; charset=utf-8")
                    elif path == "/review/items.json":
                        self._send(json.dumps(viewer.review_status()).encode(), "application/json")
                    elif path.startswith("/review/image/") and path.endswith(".png"):
                        data = viewer.review_png(path[len("/review/image/"):-len(".png")])
                        if data is None:
                            self._send(b"no such image\n", "text/plain", HTTPStatus.NOT_FOUND)
                        else:
                            self._send(data, "image/png")
                    elif path == "/frame.jpg":
                        self._send(viewer.frame_jpeg()[1], "image/jpeg")
                    elif path == "/status.json":
                        self._send(json.dumps(viewer.status()).encode(), "application/json")
                    elif path == "/stream.mjpg":
                        self._stream()
                    elif path.startswith("/player/") and path.endswith(".jpg"):
                        data = viewer.player_jpeg(path[len("/player/"):-len(".jpg")])
                        if data is None:
                            self._send(b"no such player\n", "text/plain", HTTPStatus.NOT_FOUND)
                        else:
                            self._send(data, "image/jpeg")
                    else:
                        self._send(b"not found\n", "text/plain", HTTPStatus.NOT_FOUND)
                except (BrokenPipeError, ConnectionResetError, TimeoutError):
                    pass  # the browser went away, or the viewer is stopping

            def do_POST(self) -> None:
                path = self.path.split("?", 1)[0]
                try:
                    length = int(self.headers.get("Content-Length") or 0)
                    if not 0 <= length <= _MAX_BODY:
                        self._json({"error": "request too large"}, HTTPStatus.REQUEST_ENTITY_TOO_LARGE)
                        return
                    body = self.rfile.read(length)
                    if path.startswith("/review/points/"):
                        try:
                            points = json.loads(body or b"null")["points"]
                        except (ValueError, TypeError, KeyError):
                            self._json({"error": "expected JSON {\"points\": [[x, y], ...]}"},
                                       HTTPStatus.BAD_REQUEST)
                            return
                        saves = viewer.save_points(path[len("/review/points/"):], points)
                        self._json({"saves": saves})
                    elif path == "/review/accept":
                        viewer.accept_review()
                        self._json({"accepted": True})
                    else:
                        self._send(b"not found\n", "text/plain", HTTPStatus.NOT_FOUND)
                except FacecastError as exc:
                    self._json({"error": str(exc)}, HTTPStatus.BAD_REQUEST)
                except (BrokenPipeError, ConnectionResetError, TimeoutError):
                    pass
                except OSError as exc:  # the points could not be written
                    self._json({"error": f"cannot save: {exc}"}, HTTPStatus.INTERNAL_SERVER_ERROR)

            def _json(self, obj: dict, status: HTTPStatus = HTTPStatus.OK) -> None:
                self._send(json.dumps(obj).encode(), "application/json", status)

            def _stream(self) -> None:
                self.send_response(HTTPStatus.OK)
                self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={_BOUNDARY}")
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                with viewer._lock:
                    viewer.streams += 1
                try:
                    version = -1
                    while not viewer._stopping.is_set():
                        sent_at = time.monotonic()
                        version, data = viewer.frame_jpeg()
                        self.wfile.write(f"--{_BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                                         f"Content-Length: {len(data)}\r\n\r\n".encode())
                        self.wfile.write(data + b"\r\n")
                        self.wfile.flush()
                        viewer.wait_change(version, timeout=1.0)
                        pause = 1.0 / viewer.max_fps - (time.monotonic() - sent_at)
                        if pause > 0:
                            viewer._stopping.wait(pause)
                finally:
                    with viewer._lock:
                        viewer.streams -= 1

        return Handler
