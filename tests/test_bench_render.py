"""bench render's grid figures: every level-of-detail method per avatar, with the picture's error."""

import numpy as np

from bench.render import head_pixel_error, run_grid


def test_grid_figures_per_avatar_and_method():
    out = run_grid(["alien"], n_players=4, tile=(160, 120), n_passes=2, seed=3)
    entry = out["by_avatar"]["alien"]
    assert set(entry) == {"quadric", "cluster", "full"}
    assert entry["quadric"]["faces"] < entry["cluster"]["faces"] < entry["full"]["faces"]
    for m in entry.values():
        assert m["cpu_ms_per_player_frame"] > 0
        assert 0 < m["head_pixel_error_mean"] <= m["head_pixel_error_worst"]
    assert entry["cluster"]["cpu_ratio_to_cluster"] == 1.0


def test_head_pixel_error_counts_only_the_head():
    bg = (10, 20, 30)
    a = np.zeros((4, 4, 3), np.uint8) + np.array(bg, np.uint8)
    b = a.copy()
    a[0, 0] = (110, 20, 30)          # one head pixel, 100 levels off in one channel
    assert np.isclose(head_pixel_error(a, b, bg), 100 / 3)
    assert head_pixel_error(b, b, bg) == 0.0
