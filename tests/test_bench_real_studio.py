"""The studio sweep of ``facecast bench real --studio``: its per-frame failure log of MOAAM from the landmark
start, and the position prior as one of its settings."""

import numpy as np
import pytest

from bench.real_studio import StudioSweepOptions, sweep_run

TINY = dict(identities=1, frames=3, learning_identities=2, expressions=1, budget=200,
            backends=("mediapipe",))


@pytest.mark.long
def test_the_sweep_logs_every_frame_moaam_got_wrong(tmp_path):
    o = StudioSweepOptions(work=str(tmp_path), seeds=(0,), rig_angles=(25.0,), **TINY)
    run = sweep_run(0, 25.0, o, np.random.default_rng([0, 7]))
    # mediapipe is part of the project's install (make setup), as in the other localiser tests
    assert run["start_backend"] == "mediapipe", run["unavailable"]
    lm = run["methods"]["moaam_landmarks"]
    failed = round((1.0 - lm["gte_mean_le_0.1"]) * lm["frames"])
    assert len(run["failures"]) == failed == run["failure_summary"]["n"]
    assert sum(run["failure_summary"]["by_stage"].values()) == failed
    assert sum(run["failure_summary"]["by_faces_found"].values()) == failed
    for f in run["failures"]:
        assert f["gte_mean"] > 0.1 and f["stage"] in ("start", "switch", "search") and f["cause"]
        assert 0 <= f["frame"] < run["frames"] and "gte_start" in f and "yaw_start" in f
        assert f["faces_found"] in (0, 1, 2)
