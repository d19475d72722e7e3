"""``facecast bench fit`` as a matrix: one cell per combination, cells cached and resumed, the worst cell,
the failure log, and the same seed giving the same figures."""

import json

import pytest

from bench.fit import FitBenchOptions, FitMatrix, failure_cause, run_matrix, worst_cell
from facecast.cli import main
from facecast.errors import UsageError

# The smallest studio configuration the benchmark runs on: each cell renders a few frames, so the runs
# that fit cells are marked long; the pure parts run by default.
TINY = dict(identities=1, frames=2, learning_identities=2, expressions=1, budget=200, tracking=False)
TIMINGS = ("ms_per_frame_median",)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("bench-fit")


def _figures(cell):
    """A cell's figures without its timings."""
    out = {k: cell[k] for k in ("settings", "failures", "goals")}
    for key in ("moaam", "soaam"):
        out[key] = {k: v for k, v in cell[key].items() if k not in TIMINGS}
    return out


def test_matrix_cells_are_every_combination_in_order():
    base = FitBenchOptions(identities=4, budget=999)
    matrix = FitMatrix(seeds=(0, 2), rig_angles=(20.0, 30.0, 40.0), noises=(0.0, 4.0),
                       backgrounds=("plain", "cluttered"))
    cells = matrix.cells(base)
    assert len(cells) == 2 * 3 * 2 * 2
    assert len({(c.seed, c.rig_angle, c.noise, c.background) for c in cells}) == len(cells)
    assert all(c.identities == 4 and c.budget == 999 for c in cells)
    assert (cells[0].seed, cells[0].rig_angle, cells[0].noise, cells[0].background) == (0, 20.0, 0.0, "plain")
    assert FitMatrix.single(base).cells(base) == [base]
    assert FitBenchOptions().identities >= 3  # the default: at least three test identities per cell


def test_the_landmark_start_and_its_anchor_weight_are_cell_settings():
    from bench.fit import cell_settings, fit_settings
    from facecast.fit.fitter import LANDMARK_WEIGHT

    base = FitBenchOptions()
    moaam, soaam = fit_settings(base)
    assert moaam.init == soaam.init == "landmarks"  # the benchmark's default start
    assert moaam.landmark_weight == soaam.landmark_weight == LANDMARK_WEIGHT  # the fitter's default
    held = FitBenchOptions(landmark_weight=0.5)
    assert fit_settings(held)[0].landmark_weight == fit_settings(held)[1].landmark_weight == 0.5
    others = (FitBenchOptions(init="coarse"), FitBenchOptions(localiser="dlib"))
    keys = {(json.dumps(cell_settings(o), sort_keys=True), repr(fit_settings(o)))
            for o in (base, held, *others)}
    assert len(keys) == 4  # each is fitted and cached on its own


@pytest.mark.long
def test_matrix_has_a_cell_per_combination_resumes_and_repeats(work, tmp_path):
    o = FitBenchOptions(work=str(work), out=str(tmp_path / "a"), **TINY)
    matrix = FitMatrix(seeds=(0,), rig_angles=(25.0,), noises=(0.0, 6.0), backgrounds=("plain", "gradient"))
    first = run_matrix(o, matrix)
    cells = first["matrix"]
    assert len(cells) == 4
    combos = {(c["settings"]["noise"], c["settings"]["background"]) for c in cells}
    assert combos == {(0.0, "plain"), (0.0, "gradient"), (6.0, "plain"), (6.0, "gradient")}
    assert not any(c["cached"] for c in cells)
    for c in cells:
        assert c["moaam"]["frames"] == 2 and c["soaam"]["frames"] == 2
        assert set(c["goals"]) == {"gte_mean_le_0.1", "gte_max_le_0.2", "moaam_ge_soaam_outer_bins", "all"}
        assert c["failure_summary"]["n"] == len(c["failures"])
        assert sum(c["failure_summary"]["by_cause"].values()) == len(c["failures"])
        assert sum(c["failure_summary"]["by_faces_found"].values()) == len(c["failures"])
        for f in c["failures"]:
            assert f["gte_mean"] > 0.1 and f["cause"] and f["stage"] in ("start", "switch", "search")
            assert f["rotation_err"] >= 0.0 and "gte_start" in f  # the start's own error in the centre camera
            assert f["faces_found"] in (0, 1, 2)  # of the two cameras MOAAM fits
        assert (tmp_path / "a" / c["files"]["worst_strip"].split("/")[-1]).is_file()
    # today's single-cell keys are the first cell's
    assert first["moaam"] == cells[0]["moaam"] and first["soaam"] == cells[0]["soaam"]
    assert first["worst"]["moaam"]["gte_mean_le_0.1"] == min(c["moaam"]["gte_mean_le_0.1"] for c in cells)
    # the cells are cached: a second run reads them all back, with the same figures
    again = run_matrix(o, matrix)
    assert all(c["cached"] for c in again["matrix"])
    assert [_figures(c) for c in again["matrix"]] == [_figures(c) for c in cells]
    # the same seed fitted afresh gives the same figures (cells do not depend on the cache or each other)
    fresh = run_matrix(FitBenchOptions(work=str(work), out=str(tmp_path / "b"), fresh=True, **TINY),
                       FitMatrix(seeds=(0,), rig_angles=(25.0,), noises=(6.0,), backgrounds=("gradient",)))
    assert not fresh["matrix"][0]["cached"]
    assert _figures(fresh["matrix"][0]) == _figures(cells[3])


@pytest.mark.long
def test_the_command_takes_comma_lists(work, tmp_path):
    out = tmp_path / "fit.json"
    code = main(["bench", "fit", "--work", str(work), "--json", str(out), "--identities", "1",
                 "--frames", "2", "--learning-identities", "2", "--expressions", "1", "--budget", "200",
                 "--no-tracking", "--noise", "0,6", "--background", "plain"])
    assert code == 0
    result = json.loads(out.read_text())
    assert [c["settings"]["noise"] for c in result["matrix"]] == [0.0, 6.0]
    assert "worst" in result and "gte_mean_le_0.1" in result["moaam"]


def test_the_command_refuses_a_bad_list(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "fit", "--noise", "0,x"])
    assert exc.value.code == 2
    assert "comma list" in capsys.readouterr().err


def test_worst_cell_and_failure_causes():
    cells = [{"moaam": {"gte_mean_le_0.1": a, "gte_max_le_0.2": b}, "name": n}
             for a, b, n in ((0.9, 0.9, "a"), (0.6, 0.8, "b"), (0.6, 0.7, "c"), (1.0, 1.0, "d"))]
    assert worst_cell(cells)["name"] == "c"
    assert failure_cause(-70.0, 85.0, 0.0, 0.0) == "mirror"
    assert failure_cause(50.0, 72.0, 0.0, 0.0) == "over-turned"
    assert failure_cause(70.0, 40.0, 0.0, 0.0) == "under-turned"
    assert failure_cause(30.0, 32.0, 20.0, 0.0) == "pitch-roll"
    assert failure_cause(30.0, 32.0, 2.0, 1.0) == "position-scale"


def test_near_a_profile_the_cause_reads_the_rotation_not_the_euler_angles():
    from bench.fit import rotation_error

    # at yaw +90 degrees pitch and roll turn about the same axis: (20, 90, 20) is the rotation (0, 90, 0)
    assert rotation_error([20.0, 90.0, 20.0], [0.0, 90.0, 0.0]) == pytest.approx(0.0, abs=1e-6)
    assert rotation_error([0.0, 30.0, 0.0], [0.0, 0.0, 0.0]) == pytest.approx(30.0)
    assert failure_cause(90.0, 90.0, 20.0, 20.0) == "pitch-roll"  # the Euler angles alone
    same = rotation_error([20.0, 90.0, 20.0], [0.0, 90.0, 0.0])
    assert failure_cause(90.0, 90.0, 20.0, 20.0, same) == "position-scale"
    tilted = rotation_error([20.0, 90.0, -20.0], [0.0, 90.0, 0.0])
    assert tilted == pytest.approx(40.0) and failure_cause(90.0, 90.0, 20.0, -20.0, tilted) == "pitch-roll"


def test_the_race_is_a_cell_setting():
    from bench.fit import cell_settings, fit_settings
    from facecast.fit.fitter import RACE_DEG

    base, raced = FitBenchOptions(), FitBenchOptions(race=(-10.0,))
    assert fit_settings(base)[0].race_deg == RACE_DEG  # the fitter's default
    assert fit_settings(raced)[0].race_deg == fit_settings(raced)[1].race_deg == (-10.0,)
    assert cell_settings(base) != cell_settings(raced)


def test_the_position_prior_is_a_cell_setting():
    from bench.fit import cell_settings, fit_settings
    from facecast.fit.fitter import POSITION_WEIGHT

    base, held = FitBenchOptions(), FitBenchOptions(position_weight=0.1)
    assert fit_settings(base)[0].position_weight == POSITION_WEIGHT  # the fitter's default
    assert fit_settings(held)[0].position_weight == fit_settings(held)[1].position_weight == 0.1
    assert cell_settings(base) != cell_settings(held)


def test_the_coarse_race_is_a_cell_setting():
    from bench.fit import cell_settings, fit_settings
    from facecast.fit.fitter import COARSE_RACE

    base, raced = FitBenchOptions(), FitBenchOptions(coarse_race="untrusted")
    assert fit_settings(base)[0].coarse_race == COARSE_RACE  # the fitter's default
    assert fit_settings(raced)[0].coarse_race == fit_settings(raced)[1].coarse_race == "untrusted"
    assert cell_settings(base) != cell_settings(raced)
    with pytest.raises(UsageError, match="coarse_race"):
        fit_settings(FitBenchOptions(coarse_race="sometimes"))


def test_the_failure_summary_counts_the_cameras_the_face_was_found_in():
    from bench.fit import failure_summary

    log = [{"cause": "over-turned", "stage": "search", "faces_found": 1},
           {"cause": "mirror", "stage": "start", "faces_found": 1},
           {"cause": "under-turned", "stage": "start", "faces_found": 2},
           {"cause": "pitch-roll", "stage": "search", "faces_found": None}]  # fitted without a localiser
    out = failure_summary(log)
    assert out["n"] == 4 and out["by_faces_found"] == {"1": 2, "2": 1}
    assert out["by_stage"] == {"search": 2, "start": 2}


def test_the_one_camera_anchor_is_a_cell_setting():
    from bench.fit import cell_settings, fit_settings

    base = FitBenchOptions()
    held = FitBenchOptions(landmark_weight=0.5, anchor_one_camera=True)
    assert fit_settings(base)[0].anchor_one_camera is False  # the fitter's default
    assert fit_settings(held)[0].anchor_one_camera and fit_settings(held)[1].anchor_one_camera
    assert cell_settings(base) != cell_settings(held)
