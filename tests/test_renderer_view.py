"""The renderer's live view: tiles labelled with each player's figures, the grid laid out as the
renderer's page, the figures in the status."""

import numpy as np

from services.renderer.http_view import Viewer, figures_label

FIGURES = {"fps": 24.6, "latency_ms_p50": 12.2, "latency_ms_p99": 29.7, "delay_ms": 3.4,
           "jitter_ms": 0.8, "late_share": 0.01}


def test_label_text_and_status_figures():
    assert figures_label(FIGURES) == "25 fps 12/30 ms +3 ms"
    assert figures_label({}) == "0 fps -/- ms +- ms"
    with Viewer(tile=(80, 60)) as viewer:
        viewer.set_figures({"alice": FIGURES})
        plain = np.full((60, 80, 3), 90, np.uint8)
        viewer.update("alice", plain)
        status = viewer.status()["players"]["alice"]
        assert status["delay_ms"] == 3.4 and status["latency_ms_p99"] == 29.7
        shown = viewer.grid()
        assert shown.shape == (60, 80, 3)
        assert (shown != 90).any()  # the label is drawn onto the tile
        assert np.array_equal(shown[25:35, 30:50], plain[25:35, 30:50])  # the middle is the image


def test_grid_follows_the_renderers_layout():
    with Viewer(tile=(80, 60)) as viewer:
        viewer.update("alice", np.full((60, 80, 3), 200, np.uint8))
        viewer.update("bob", np.full((60, 80, 3), 40, np.uint8))
        viewer.set_layout({"alice": (80, 60), "bob": (0, 0)}, (80, 60))
        grid = viewer.grid()
        assert grid.shape == (120, 160, 3)
        assert np.all(grid[85:95, 110:130] == 200) and np.all(grid[25:35, 30:50] == 40)
        assert np.all(grid[85:95, 30:50] == 24)  # no player there: the page background
