"""iBUG .pts reading and writing."""

import numpy as np
import pytest

from facecast.errors import DataError
from facecast.pts import parse_pts, read_pts, write_pts


def test_round_trip_keeps_points(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 640, (68, 2))
    path = tmp_path / "a.pts"
    write_pts(path, pts)
    assert np.allclose(read_pts(path), pts, atol=1e-6)
    assert [p.name for p in tmp_path.iterdir()] == ["a.pts"]  # no temporary file left behind


def test_ibug_files_are_one_based(tmp_path):
    path = tmp_path / "b.pts"
    path.write_text("version: 1\nn_points: 2\n{\n1 1\n10.5 20\n}\n")
    assert np.array_equal(read_pts(path), [[0.0, 0.0], [9.5, 19.0]])
    write_pts(path, np.array([[0.0, 0.0], [2.0, 3.0]]))
    body = path.read_text().splitlines()
    assert body[:3] == ["version: 1", "n_points: 2", "{"]
    assert [float(v) for v in body[3].split()] == [1.0, 1.0]
    assert [float(v) for v in body[4].split()] == [3.0, 4.0]


@pytest.mark.parametrize("text, words", [
    ("version: 1\nn_points: 3\n{\n1 2\n3 4\n}\n", "header says 3"),
    ("version: 1\nn_points: 2\n{\n1 2\n3 4\n", "truncated"),
    ("version: 1\n{\n1 2\n}\n", "n_points"),
    ("version: 1\nn_points: two\n{\n1 2\n}\n", "not an integer"),
    ("version: 1\nn_points: 1\n{\n1 x\n}\n", "two numbers"),
    ("version: 1\nn_points: 1\n{\n1 2 3\n}\n", "two numbers"),
    ("hello world\n", "malformed"),
    ("version: 1\nn_points: 1\n", "no '{'"),
])
def test_malformed_files_are_data_errors(text, words):
    with pytest.raises(DataError, match=words):
        parse_pts(text)


def test_missing_file_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="not found"):
        read_pts(tmp_path / "none.pts")


def test_writer_refuses_bad_arrays(tmp_path):
    with pytest.raises(DataError):
        write_pts(tmp_path / "c.pts", np.zeros((68, 3)))
    with pytest.raises(DataError):
        write_pts(tmp_path / "c.pts", np.full((68, 2), np.nan))
    assert not any(tmp_path.iterdir())
