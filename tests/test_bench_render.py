"""bench render's grid figures: every level-of-detail method per avatar, with the picture's error."""

import numpy as np
import pytest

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


def test_service_figures_count_every_frame_once_per_arrival_bunch():
    """Four players for 16 ticks (6 of them warm-up): every counted frame is drawn once (no
    redraws between frames that come on time), all four in one pass when they arrive together
    and in two when they come in two bunches; no step of the loop draws nothing."""
    from bench.render import run_service

    out = run_service(n_players=4, tile=(80, 60), n_ticks=16, groups=(1, 2), seed=1)
    one, two = out["by_arrival_groups"]["1"], out["by_arrival_groups"]["2"]
    assert one["drawn"] == two["drawn"] == 4 * 10
    assert one["passes"] == one["steps"] == 10 and two["passes"] == two["steps"] == 20
    assert one["cpu_ms_per_player_frame"] > 0 and two["main_thread_ms_per_player_frame"] > 0
    with pytest.raises(ValueError):
        run_service(n_players=0)
