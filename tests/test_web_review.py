"""The live view's landmark review over HTTP (no browser): saves reach the callback, bad points are
refused with a message, and Accept hands the final points to the waiting producer."""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.request

import numpy as np
import pytest

from facecast.errors import NetworkError, UsageError
from facecast.web import LiveView, ReviewItem


def _post(url, body: bytes):
    req = urllib.request.Request(url, data=body, method="POST", headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def _items():
    rgb = np.zeros((40, 60, 3), np.uint8)
    pts = np.stack([np.linspace(5, 50, 68), np.linspace(5, 35, 68)], axis=1)
    return [ReviewItem("k0_cam0", "key 00", "cam-left", rgb, pts),
            ReviewItem("k0_cam1", "key 00", "cam-right", rgb, pts + 1)]


def test_review_saves_refuses_and_accepts():
    saved = []
    with LiveView() as view:
        view.open_review(_items(), lambda name, pts: saved.append((name, pts.copy())))
        with urllib.request.urlopen(view.url + "review/items.json", timeout=10) as r:
            status = json.loads(r.read())
        assert status["open"] and [i["name"] for i in status["items"]] == ["k0_cam0", "k0_cam1"]
        with urllib.request.urlopen(view.url + "review/image/k0_cam1.png", timeout=10) as r:
            assert r.headers["Content-Type"] == "image/png" and r.read()[:4] == b"\x89PNG"
        pts = np.array(status["items"][1]["points"])
        pts[30] += [2.5, -1.0]
        code, reply = _post(view.url + "review/points/k0_cam1", json.dumps({"points": pts.tolist()}).encode())
        assert code == 200 and reply["saves"] == 1
        assert saved[-1][0] == "k0_cam1"
        np.testing.assert_allclose(saved[-1][1], pts)
        for body in (b"not json", json.dumps({"points": pts[:10].tolist()}).encode(),
                     json.dumps({"points": (pts + 1e6).tolist()}).encode()):
            code, reply = _post(view.url + "review/points/k0_cam1", body)
            assert code == 400 and reply["error"]
        nosuch = _post(view.url + "review/points/nosuch", json.dumps({"points": pts.tolist()}).encode())
        assert nosuch[0] == 400
        assert len(saved) == 1
        got = {}
        waiter = threading.Thread(target=lambda: got.update(view.wait_review(timeout=30)))
        waiter.start()
        assert _post(view.url + "review/accept", b"")[0] == 200
        waiter.join(30)
        np.testing.assert_allclose(got["k0_cam1"], pts)
        np.testing.assert_allclose(got["k0_cam0"], _items()[0].points)
        assert not view.review_status()["open"]


def test_review_errors():
    with LiveView() as view:
        with pytest.raises(UsageError):
            view.wait_review(timeout=1)
        with pytest.raises(UsageError):
            view.open_review([], lambda n, p: None)
        bad = _items()[0]
        with pytest.raises(UsageError):
            view.open_review([ReviewItem("bad name", "g", "l", bad.rgb, bad.points)], lambda n, p: None)
        view.open_review(_items(), lambda n, p: None)
        with pytest.raises(NetworkError, match="not accepted within"):
            view.wait_review(timeout=0.05)
