"""`facecast track`: the CSVs (columns, one row per frame and camera) and the overlay video from real
video files, and clear errors on a video that will not open, a rig that does not match, unequal lengths."""

import csv

import cv2
import numpy as np
import pytest

from facecast import cli
from facecast.aam.io import save_model
from facecast.aam.model import build_from_samples
from facecast.capture.rig import Rig, save_rig
from facecast.fit.coarse import face_offset
from facecast.geometry import Camera
from facecast.studio.rig import make_rig
from facecast.testing.scenes import render_instance
from facecast.testing.synthetic_faces import synthetic_samples

N_FRAMES = 3


def _write_video(path, frames, fps=10.0):
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for g in frames:
        out.write(cv2.cvtColor(g, cv2.COLOR_GRAY2BGR))
    out.release()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A model file, a stereo rig file and two synchronised videos of a slowly turning model instance."""
    root = tmp_path_factory.mktemp("track")
    model = build_from_samples(synthetic_samples(np.random.default_rng(0), 30, 128), frame=64)
    save_model(model, root / "model.npz")
    full = make_rig(3, angle_deg=25.0)
    pair = Rig(cameras=(full.cameras[0], full.cameras[2]), name="pair")
    save_rig(pair, root / "rig.json")
    save_rig(full, root / "rig3.json")
    rng = np.random.default_rng(1)
    C = model.sample_params(rng, 1, 0.5)[0]
    frames = []
    for i in range(N_FRAMES):  # the head turns about the neck: its face moves in depth (world z)
        yaw = np.radians(5.0 + 4 * i)
        c = face_offset(yaw) + np.array([0.005, 0.0, 0.0])
        moved = [Camera(K=k.K, R=k.R, t=k.t + k.R @ np.array([0.0, 0.0, c[2]]), width=k.width,
                        height=k.height) for k in pair.cameras]
        P = np.array([0.03, yaw, 0.0, c[0], c[1], 1.0])
        frames.append(render_instance(model, C, P, moved, rng))
    for k in range(2):
        _write_video(root / f"cam{k}.mp4", [f.images[k] for f in frames])
    _write_video(root / "short.mp4", [f.images[1] for f in frames[:2]])
    (root / "broken.mp4").write_bytes(b"this is not a video" * 50)
    return root, frames


def _run(args, capsys):
    code = cli.main(["track", *map(str, args), "--quiet"])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_track_writes_the_csvs_and_the_overlay(scene, capsys, tmp_path):
    root, frames = scene
    out = tmp_path / "out"
    code, stdout, err = _run([root / "cam0.mp4", root / "cam1.mp4", "--rig", root / "rig.json", "--model",
                              root / "model.npz", "--out", out], capsys)
    assert code == 0, err
    assert f"{N_FRAMES} frames" in stdout
    with (out / "landmarks.csv").open() as f:
        rows = list(csv.reader(f))
    header = rows[0]
    assert header[:2] == ["frame", "camera"] and len(header) == 2 + 3 * 68
    assert header[2] == "x_0" and header[70] == "y_0" and header[138] == "v_0" and header[-1] == "v_67"
    body = rows[1:]
    assert [(int(r[0]), int(r[1])) for r in body] == [(i, k) for i in range(N_FRAMES) for k in range(2)]
    xy = np.array([[float(v) for v in r[2:138]] for r in body])
    assert set(v for r in body for v in r[138:]) <= {"0", "1"}
    # the track follows the face: within a few pixels of the true landmarks
    truth = np.array([[np.concatenate([f.landmarks[k][:, 0], f.landmarks[k][:, 1]]) for k in range(2)]
                      for f in frames]).reshape(len(body), -1)
    err_px = np.abs(xy - truth).mean(axis=1)
    assert np.median(err_px) < 4.0, err_px
    with (out / "pose.csv").open() as f:
        pose = list(csv.DictReader(f))
    assert len(pose) == N_FRAMES and list(pose[0]) == ["frame", "pitch_deg", "yaw_deg", "roll_deg", "tx_m",
                                                       "ty_m", "tz_m", "scale", "fit_error", "mode"]
    yaws = [float(p["yaw_deg"]) for p in pose]
    np.testing.assert_allclose(yaws, [5.0 + 4 * i for i in range(N_FRAMES)], atol=6.0)
    assert {p["mode"] for p in pose} <= {"moaam", "soaam-left", "soaam-right", "lost"}
    cap = cv2.VideoCapture(str(out / "overlay.mp4"))
    n = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        assert img.shape[1] == 2 * frames[0].images[0].shape[1]  # the two views side by side
        n += 1
    cap.release()
    assert n == N_FRAMES


def test_track_one_video_without_a_rig(scene, capsys, tmp_path):
    root, _ = scene
    code, stdout, err = _run([root / "cam0.mp4", "--model", root / "model.npz", "--out", tmp_path / "one",
                              "--frames", "1"], capsys)
    assert code == 0, err
    with (tmp_path / "one" / "landmarks.csv").open() as f:
        assert len(list(csv.reader(f))) == 2  # header + one frame of one camera


@pytest.mark.parametrize("case,needle", [
    ("broken", "cannot decode the video file"),
    ("missing", "does not exist"),
    ("rig", "2 videos for the rig"),
    ("norig", "need their calibration"),
    ("lengths", "different lengths"),
])
def test_track_errors_clearly(scene, capsys, tmp_path, case, needle):
    root, _ = scene
    model = ["--model", root / "model.npz", "--out", tmp_path / "o"]
    args = {"broken": [root / "broken.mp4", root / "cam1.mp4", "--rig", root / "rig.json"],
            "missing": [root / "nothing.mp4", root / "cam1.mp4", "--rig", root / "rig.json"],
            "rig": [root / "cam0.mp4", root / "cam1.mp4", "--rig", root / "rig3.json"],
            "norig": [root / "cam0.mp4", root / "cam1.mp4"],
            "lengths": [root / "cam0.mp4", root / "short.mp4", "--rig", root / "rig.json"]}[case]
    code, _, err = _run([*args, *model], capsys)
    assert code == 2 and needle in err and "Traceback" not in err
    assert not (tmp_path / "o" / "pose.csv").exists()


def test_track_follows_turned_faces_unless_asked_for_the_papers_tracker():
    from facecast.fit.tracker import TrackSettings, follow_settings
    from services.analyzer.track import command_track_settings

    located = command_track_settings(True)
    assert located == follow_settings(TrackSettings(generic_init="landmarks", check_every=5), landmarks=True)
    assert located.pick == "landmarks" and located.lost_prior and located.two_camera_deg == 90.0
    assert command_track_settings(False) == follow_settings(TrackSettings())
    assert command_track_settings(False).pick == "error"
    assert command_track_settings(True, paper=True) == TrackSettings(generic_init="landmarks", check_every=5)
    assert command_track_settings(False, paper=True) == TrackSettings()
