"""The ``kdd-warp`` CLI end to end: eval, demo, odometry (real pipeline when it exists), train delegation."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import types

import numpy as np
import pytest

from kdd_warp.cli import main
from kdd_warp.datasets.io import write_kitti_poses
from kdd_warp.evaluation.metrics import absolute_trajectory_error, kitti_errors, read_poses


def _has(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def _straight(n: int, scale: float = 1.0) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * scale
    return poses


def test_import_is_light():
    code = ("import sys, kdd_warp.cli; heavy = {'torch', 'warp', 'open3d', 'matplotlib', 'pydantic', 'scipy'};"
            "print(sorted(heavy & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_help_lists_commands():
    out = subprocess.run([sys.executable, "-m", "kdd_warp.cli", "--help"], capture_output=True, text=True, check=True)
    for command in ("odometry", "eval", "train", "demo"):
        assert command in out.stdout


def test_eval(tmp_path, capsys):
    gt, est = _straight(301), _straight(301, 1.01)
    write_kitti_poses(tmp_path / "gt.txt", gt)
    write_kitti_poses(tmp_path / "est.txt", est)
    rc = main(["eval", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--json", str(tmp_path / "m.json"),
               "--plot", str(tmp_path / "t.png")])
    assert rc == 0
    m = json.loads((tmp_path / "m.json").read_text())
    ref = kitti_errors(gt, est)
    assert m["kitti"]["translation_pct"] == pytest.approx(ref.translation_pct)
    assert m["kitti"]["standard_lengths"] and set(m["kitti"]["per_length"]) == {"100", "200"}
    assert m["ate"]["rmse"] == pytest.approx(absolute_trajectory_error(gt, est)["rmse"])
    assert (tmp_path / "t.png").read_bytes()[:4] == b"\x89PNG"
    assert "translation 1.0" in capsys.readouterr().out


def test_eval_errors_are_reported(tmp_path, capsys):
    write_kitti_poses(tmp_path / "gt.txt", _straight(10))
    write_kitti_poses(tmp_path / "est.txt", _straight(9))
    assert main(["eval", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt")]) == 2
    assert "gt has 10 poses but est has 9" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "missing.txt"), str(tmp_path / "gt.txt")]) == 2


def test_demo(device, capsys):
    assert main(["demo", "--device", device, "--repeat", "1", "--k", "4"]) == 0
    out = capsys.readouterr().out
    for op in ("grid_subsample", "radius_neighbors", "knn"):
        assert op in out
    assert "points kept" in out


class _FakeOdometry:
    """Stands in for KDDOdometry to test the CLI's composition: 1 m forward per frame."""

    configs: list = []

    def __init__(self, config=None, device="cpu"):
        self.configs.append(config)
        self.poses, self.frames = [], []
        self.map = types.SimpleNamespace(memory_bytes=lambda: 1024, export=self._export)

    def _export(self, path):
        open(path, "w").write("ply\n")

    def register_frame(self, points, timestamps=None):
        assert points.dtype == np.float32 and points.shape[1] == 3
        pose = np.eye(4)
        pose[0, 3] = float(len(self.poses))
        self.poses.append(pose)
        self.frames.append(types.SimpleNamespace(timings={"icp": 0.01, "deskew": 0.002}, lost=len(self.poses) == 3))
        return pose


def test_odometry_outputs_with_a_stand_in(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "kdd_warp.odometry.pipeline", types.SimpleNamespace(KDDOdometry=_FakeOdometry))
    seq = tmp_path / "seq"
    seq.mkdir()
    for i in range(4):
        np.save(seq / f"{i}.npy", np.random.default_rng(i).normal(size=(100, 3)))
    write_kitti_poses(seq / "poses.txt", _straight(4, 1.1))
    out = tmp_path / "out"
    (tmp_path / "odo.yaml").write_text("voxel_size: 0.5\nmode: icp\n")
    rc = main(["odometry", str(seq), "--out", str(out), "--no-progress", "--save-map", str(tmp_path / "map.ply"),
               "--config", str(tmp_path / "odo.yaml")])
    assert rc == 0
    config = _FakeOdometry.configs[-1]
    assert (config.voxel_size, config.mode) == (0.5, "icp")
    _, poses = read_poses(out / "poses_kitti.txt")
    np.testing.assert_allclose(poses, _straight(4))
    times, tum = read_poses(out / "poses_tum.txt")
    np.testing.assert_allclose(times, np.arange(4) * 0.1)
    np.testing.assert_allclose(tum, _straight(4), atol=1e-9)
    rows = (out / "timings.csv").read_text().splitlines()
    assert rows[0] == "frame,points,total_s,icp_s,deskew_s" and len(rows) == 5
    assert len(json.loads((out / "timings.json").read_text())) == 4
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["map_memory_bytes"] == 1024 and summary["lost_frames"] == 1
    assert not summary["metrics"]["kitti"]["standard_lengths"]  # 3.3 m: short segments, labelled
    ref = kitti_errors(_straight(4, 1.1), _straight(4)).translation_pct
    assert summary["metrics"]["kitti"]["translation_pct"] == pytest.approx(ref) and ref > 9.0
    assert (out / "trajectory.png").is_file() and (tmp_path / "map.ply").is_file()
    assert main(["odometry", str(tmp_path / "nothing"), "--out", str(out)]) == 2


@pytest.mark.skipif(not _has("kdd_warp.odometry.pipeline"), reason="kdd_warp.odometry.pipeline not there yet")
def test_odometry_synthetic_real_pipeline(tmp_path):
    out = tmp_path / "out"
    assert main(["odometry", "--synthetic", "--frames", "5", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 5 and summary["map_memory_bytes"] > 0
    _, est = read_poses(out / "poses_kitti.txt")
    _, gt = read_poses(out / "synthetic" / "poses.txt")
    assert absolute_trajectory_error(gt, est)["rmse"] < 0.5
    assert (out / "trajectory.png").is_file() and (out / "timings.csv").is_file()


@pytest.mark.skipif(not _has("kdd_warp.models.train"), reason="kdd_warp.models.train not there yet")
def test_train_delegates():
    with pytest.raises(SystemExit) as e:
        main(["train", "--help"])
    assert e.value.code == 0
