"""The ``kdd-warp`` CLI end to end: eval, demo, odometry (real pipeline when it exists), train delegation."""

from __future__ import annotations

import datetime
import importlib.util
import json
import os
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
import torch
import warp as wp
import yaml

from kdd_warp import __version__
from kdd_warp.cli import main
from kdd_warp.datasets import open_sequence
from kdd_warp.datasets.io import write_kitti_poses, write_tum_poses
from kdd_warp.evaluation.metrics import absolute_trajectory_error, kitti_errors, read_poses
from kdd_warp.odometry.config import OdometryConfig
from kdd_warp.runner import RunStopped, results_dir, run_sequence


@wp.kernel
def _fill_ones(values: wp.array(dtype=float)):
    values[wp.tid()] = 1.0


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
    for command in ("odometry", "eval", "train", "config", "demo"):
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
    out = capsys.readouterr().out
    assert "translation 1.0" in out
    assert f"metrics written to {tmp_path / 'm.json'}" in out and f"plot written to {tmp_path / 't.png'}" in out


def test_eval_never_overwrites_without_force(tmp_path, capsys):
    write_kitti_poses(tmp_path / "gt.txt", _straight(20))
    (tmp_path / "m.json").write_text("earlier work")
    (tmp_path / "t.png").write_text("earlier plot")
    args = ["eval", str(tmp_path / "gt.txt"), str(tmp_path / "gt.txt")]
    for option, name in (("--json", "m.json"), ("--plot", "t.png")):
        assert main([*args, option, str(tmp_path / name)]) == 2
        err = capsys.readouterr().err
        assert f"--{option[2:]} {tmp_path / name}: exists already; pass --force" in err
    assert (tmp_path / "m.json").read_text() == "earlier work" and (tmp_path / "t.png").read_text() == "earlier plot"
    assert main([*args, "--json", str(tmp_path / "m.json"), "--plot", str(tmp_path / "t.png"), "--force"]) == 0
    assert json.loads((tmp_path / "m.json").read_text())["ate"]["rmse"] == pytest.approx(0.0, abs=1e-9)
    assert (tmp_path / "t.png").read_bytes()[:4] == b"\x89PNG"


def _yaw_path(n: int, rng) -> np.ndarray:
    """A curving drive: 1 m per step, yaw random-walking, so that every alignment is well defined."""
    yaw = np.cumsum(rng.normal(0, 0.05, n))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    poses[:, :2, 3] = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], 1), 0)
    poses[:, 2, 3] = rng.normal(0, 0.5, n)
    return poses


def test_eval_matches_tum_by_timestamp_and_aligns(tmp_path, capsys):
    """TUM files are paired by timestamp (nearest within --t-max-diff, as evo), not by index; --align and
    --correct-scale pick the ATE alignment."""
    rng = np.random.default_rng(0)
    gt = _yaw_path(200, rng)
    gt_times = 100.0 + 0.1 * np.arange(200)
    keep = np.sort(rng.choice(200, 150, replace=False))  # the estimate skips 50 frames and has 3 ms jitter
    est = gt[keep].copy()
    est[:, :3, 3] = 1.5 * est[:, :3, 3] + rng.normal(0, 0.05, (150, 3))  # scale drift 1.5 + noise
    est_times = gt_times[keep] + rng.uniform(-0.003, 0.003, 150)
    est_times = np.concatenate([est_times, [50.0, 500.0]])  # two poses with no ground truth near them
    est = np.concatenate([est, est[:2]])
    write_tum_poses(tmp_path / "gt.txt", gt_times, gt)
    write_tum_poses(tmp_path / "est.txt", est_times, est)
    args = ["eval", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--json", str(tmp_path / "m.json"), "--force"]
    results = {}
    for flags in ([], ["--align", "none"], ["--align", "sim3"], ["--correct-scale"]):
        assert main(args + flags) == 0
        results[" ".join(flags)] = json.loads((tmp_path / "m.json").read_text())
    assert "matched 150 of 152" in capsys.readouterr().out
    for flags, align in (("", "se3"), ("--align none", "none"), ("--align sim3", "sim3")):
        ref = absolute_trajectory_error(gt[keep], est[:150], align=align)
        assert results[flags]["ate"]["rmse"] == pytest.approx(ref["rmse"], rel=1e-9)
    assert results["--correct-scale"] == results["--align sim3"]
    assert results["--align sim3"]["ate"]["scale"] == pytest.approx(1 / 1.5, rel=1e-2)
    assert results["--align sim3"]["ate"]["rmse"] < 0.1 < results[""]["ate"]["rmse"]
    assert main(args + ["--t-offset", "0.05"]) == 2  # shifted half a frame: nothing within 10 ms, said so
    assert "only 0 of the 152 poses" in capsys.readouterr().err


def test_demo(device, capsys):
    assert main(["demo", "--device", device, "--repeat", "1", "--k", "4"]) == 0
    out = capsys.readouterr().out
    for op in ("grid_subsample", "radius_neighbors", "knn"):
        assert op in out
    assert "points kept" in out


class _FakeOdometry:
    """Stands in for KDDOdometry to test the CLI's composition: 1 m forward per frame; like the real one it refuses
    NaN points (ValueError) and flags an empty sweep lost; ``fail_at`` raises a RuntimeError at that frame."""

    configs: list = []
    fail_at: int | None = None
    first_frame_sleep = 0.0
    loading_frames: tuple = ()  # frames that load Warp kernels (kdd_warp._warp.kernel_loads grows) ...
    compiling_frames: tuple = ()  # ... and compile them (the kernel cache changes, then the frame takes 0.6 s)
    loads = stamp = 0

    def __init__(self, config=None, device="cpu"):
        from kdd_warp.odometry.config import OdometryConfig

        self.config = config or OdometryConfig(mode="icp")
        self.mode = self.config.front_end.resolved_mode()
        self.configs.append(self.config)
        self.poses, self.frames = [], []
        self.map = types.SimpleNamespace(memory_bytes=lambda: 1024, points=lambda: torch.zeros(10, 3),
                                         surfels=lambda: (torch.zeros(2, 3), torch.ones(2, 3)))

    def register_frame(self, points, timestamps=None):
        assert points.dtype == np.float32 and points.shape[1] == 3
        if not np.isfinite(points).all():
            raise ValueError("points contains NaN or inf")
        if len(self.poses) == self.fail_at:
            raise RuntimeError("CUDA out of memory")
        if not self.poses:
            time.sleep(self.first_frame_sleep)
        if len(self.poses) in self.loading_frames:
            _FakeOdometry.loads += 1
            time.sleep(0.1)
        if len(self.poses) in self.compiling_frames:
            _FakeOdometry.stamp += 1
            time.sleep(0.6)
        pose = np.eye(4)
        pose[0, 3] = float(len(self.poses))
        self.poses.append(pose)
        self.frames.append(types.SimpleNamespace(timings={"icp": 0.01, "deskew": 0.002}, lost=points.shape[0] == 0))
        return pose


@pytest.fixture
def fake_odometry(monkeypatch, tmp_path):
    from kdd_warp import _warp

    monkeypatch.setitem(sys.modules, "kdd_warp.odometry.pipeline", types.SimpleNamespace(KDDOdometry=_FakeOdometry))
    monkeypatch.setattr(_FakeOdometry, "fail_at", None)
    monkeypatch.setattr(_warp, "kernel_loads", lambda: _FakeOdometry.loads)
    monkeypatch.setattr(_warp, "kernel_cache_stamp", lambda: _FakeOdometry.stamp)
    monkeypatch.setenv("KDD_WARP_CACHE", str(tmp_path / "cache"))
    return _FakeOdometry


def _npy_folder(folder, n, poses=None):
    folder.mkdir()
    for i in range(n):
        np.save(folder / f"{i}.npy", np.random.default_rng(i).normal(size=(100, 3)))
    if poses is not None:
        write_kitti_poses(folder / "poses.txt", poses)
    return folder


def test_odometry_outputs_with_a_stand_in(tmp_path, fake_odometry):
    seq = _npy_folder(tmp_path / "seq", 4, _straight(4, 1.1))
    out = tmp_path / "out"
    (tmp_path / "odo.yaml").write_text("voxel_size: 0.5\nmode: icp\n")
    rc = main(["odometry", str(seq), "--out", str(out), "--no-progress", "--save-map", str(tmp_path / "map.ply"),
               "--config", str(tmp_path / "odo.yaml")])
    assert rc == 0
    config = fake_odometry.configs[-1]
    assert (config.map.voxel_size, config.front_end.mode) == (0.5, "icp")
    run = out / "latest"
    assert run.is_symlink() and len(list(out.iterdir())) == 2
    _, poses = read_poses(run / "poses_kitti.txt")
    np.testing.assert_allclose(poses, _straight(4))
    times, tum = read_poses(run / "poses_tum.txt")
    np.testing.assert_allclose(times, np.arange(4) * 0.1)
    np.testing.assert_allclose(tum, _straight(4), atol=1e-9)
    rows = (run / "timings.csv").read_text().splitlines()
    assert rows[0] == "frame,points,lost,total_s,icp_s,deskew_s" and len(rows) == 5
    assert len(json.loads((run / "timings.json").read_text())) == 4
    summary = json.loads((run / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["map_memory_bytes"] == 1024 and summary["complete"]
    assert summary["lost_frames"] == [] and summary["bad_frames"] == []
    assert not summary["metrics"]["kitti"]["standard_lengths"]  # 3.3 m: short segments, labelled
    ref = kitti_errors(_straight(4, 1.1), _straight(4)).translation_pct
    assert summary["metrics"]["kitti"]["translation_pct"] == pytest.approx(ref) and ref > 9.0
    assert OdometryConfig.load_yaml(run / "config.yaml") == config  # the config that ran, beside the poses
    for png in ("trajectory.png", "map.png"):
        assert (run / png).read_bytes()[:4] == b"\x89PNG"
    assert b"element vertex 12\n" in (tmp_path / "map.ply").read_bytes()  # the map's 10 points and 2 surfels
    assert main(["odometry", str(tmp_path / "nothing"), "--out", str(out)]) == 2


def test_results_folders_never_overwrite(tmp_path, fake_odometry):
    """Each run writes a new timestamped folder and moves ``latest`` (KISS-ICP's layout); earlier results stay."""
    seq = _npy_folder(tmp_path / "seq", 3)
    out = tmp_path / "out"
    for frames in ("3", "2"):
        assert main(["odometry", str(seq), "--out", str(out), "--no-progress", "--frames", frames]) == 0
    runs = sorted(p for p in out.iterdir() if not p.is_symlink())
    assert len(runs) == 2 and (out / "latest").resolve() == runs[1].resolve()
    assert [json.loads((r / "summary.json").read_text())["frames"] for r in runs] == [3, 2]
    now = datetime.datetime(2026, 1, 2, 3, 4, 5)
    first, second = results_dir(tmp_path / "r", now), results_dir(tmp_path / "r", now)
    assert (first.name, second.name) == ("2026-01-02_03-04-05", "2026-01-02_03-04-05_2")
    assert os.readlink(tmp_path / "r" / "latest") == second.name


def test_synthetic_scans_are_written_once_and_linked(tmp_path, fake_odometry, monkeypatch, capsys):
    """--synthetic generates a parameter set's scans once, into the cache ($KDD_WARP_CACHE here), and each run folder
    links them (``RUN/synthetic``) instead of copying them; other parameters get their own scans."""
    from kdd_warp.datasets import synthetic

    generated = []

    def fake_generate(out_dir, n_frames, *_):
        generated.append(n_frames)
        for i in range(n_frames):
            np.save(Path(out_dir) / f"{i}.npy", np.random.default_rng(i).normal(size=(100, 3)))
        write_kitti_poses(Path(out_dir) / "poses.txt", _straight(n_frames))
        return out_dir

    monkeypatch.setattr(synthetic, "generate_sequence", fake_generate)
    out = tmp_path / "out"
    for frames in ("4", "2", "4"):
        assert main(["odometry", "--synthetic", "--frames", frames, "--out", str(out), "--no-progress"]) == 0
        assert json.loads((out / "latest" / "summary.json").read_text())["frames"] == int(frames)
    assert generated == [4, 2]
    assert "generated by an earlier run" in capsys.readouterr().out
    runs = sorted(r for r in out.iterdir() if not r.is_symlink())
    links = [(r / "synthetic") for r in runs]
    assert all(link.is_symlink() for link in links) and not list(out.rglob("*.npy"))
    assert links[0].resolve() == links[2].resolve() != links[1].resolve()
    assert links[0].resolve().parent == tmp_path / "cache" / "synthetic"
    assert sorted(len(list(link.glob("*.npy"))) for link in links) == [2, 4, 4]


def test_a_bad_frame_mid_run_is_flagged_and_the_run_finishes(tmp_path, fake_odometry, capsys):
    seq = _npy_folder(tmp_path / "seq", 5, _straight(5))
    bad = np.random.default_rng(2).normal(size=(100, 3))
    bad[7] = np.nan
    np.save(seq / "2.npy", bad)
    (seq / "3.npy").write_bytes(b"\x93NUMPY garbage")
    assert main(["odometry", str(seq), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    run = tmp_path / "out" / "latest"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["complete"] and summary["frames"] == 5 and summary["lost_frames"] == [2, 3]
    assert [(b["frame"], Path(b["file"]).name) for b in summary["bad_frames"]] == [(2, "2.npy"), (3, "3.npy")]
    assert "NaN" in summary["bad_frames"][0]["error"] and "not a .npy" in summary["bad_frames"][1]["error"]
    assert len(read_poses(run / "poses_kitti.txt")[1]) == 5
    assert "2 frames lost" in capsys.readouterr().out


def test_a_run_that_stops_writes_the_frames_done(tmp_path, fake_odometry, monkeypatch, capsys):
    seq = _npy_folder(tmp_path / "seq", 5, _straight(5))
    monkeypatch.setattr(_FakeOdometry, "fail_at", 3)
    assert main(["odometry", str(seq), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    run = (tmp_path / "out" / "latest").resolve()
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"kdd-warp odometry: error: stopped at frame 3 of 5: CUDA out of memory; results of the 3 frames "
                   f"done written to {run}"]
    summary = json.loads((run / "summary.json").read_text())
    assert not summary["complete"] and summary["frames"] == 3 and "CUDA out of memory" in summary["stopped"]
    np.testing.assert_allclose(read_poses(run / "poses_kitti.txt")[1], _straight(3))
    assert summary["metrics"]["ate"]["rmse"] < 1e-9
    with pytest.raises(RunStopped):
        run_sequence(open_sequence(seq), tmp_path / "direct")
    monkeypatch.setattr(_FakeOdometry, "register_frame", lambda self, p, t=None: (_ for _ in ()).throw(
        KeyboardInterrupt()))
    assert main(["odometry", str(seq), "--out", str(tmp_path / "out2"), "--no-progress"]) == 130
    assert "interrupted; results of the frames done written to" in capsys.readouterr().err


def test_short_path_summary_is_strict_json(tmp_path, fake_odometry, capsys):
    """A 3 cm path has no segment (10 % of it rounds to 0 m): null and the reason, never Infinity (not JSON)."""
    seq = _npy_folder(tmp_path / "seq", 4, _straight(4, 0.01))
    assert main(["odometry", str(seq), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    text = (tmp_path / "out" / "latest" / "summary.json").read_text()

    def refuse(constant):
        raise AssertionError(f"{constant} in summary.json")

    kitti = json.loads(text, parse_constant=refuse)["metrics"]["kitti"]
    assert kitti["translation_pct"] is None and "too short" in kitti["reason"]
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("KITTI"))
    assert line == ("KITTI: not computed (the ground-truth path is 0.03 m: too short for any KITTI segment (on a path "
                    "under 100 m the segments are 10 %, 20 %, ... of it, rounded to 0.1 m: here 0 m))")


def test_fps_leaves_out_every_frame_that_loaded_kernels(tmp_path, fake_odometry, monkeypatch, capsys):
    """frames/s is over the frames that loaded no Warp kernels (here frames 0 and 1 load them and frame 0 compiles);
    the compile notice shows only while a compilation runs, and a warm run has neither."""
    seq = _npy_folder(tmp_path / "seq", 5)
    monkeypatch.setattr(_FakeOdometry, "loading_frames", (0, 1))
    monkeypatch.setattr(_FakeOdometry, "compiling_frames", (0,))
    assert main(["odometry", str(seq), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    s = json.loads((tmp_path / "out" / "latest" / "summary.json").read_text())
    rows = json.loads((tmp_path / "out" / "latest" / "timings.json").read_text())
    assert s["warmup_frames"] == [0, 1] and s["compiled_kernels"] and s["tracked_frames"] == 5
    assert s["fps"] == pytest.approx(3 / sum(r["total_s"] for r in rows[2:]))
    assert s["warmup_s"] == pytest.approx(rows[0]["total_s"] + rows[1]["total_s"]) and s["warmup_s"] > 0.7
    out = capsys.readouterr().out
    assert out.count("compiling Warp kernels") == 1
    assert (f"{s['fps']:.2f} frames/s over the 3 frames that loaded no Warp kernels (frames 0, 1 loaded them in "
            f"{s['warmup_s']:.1f} s, compiling them on this first run)") in out
    monkeypatch.setattr(_FakeOdometry, "compiling_frames", ())
    monkeypatch.setattr(_FakeOdometry, "loading_frames", (0,))  # a warm run reads them from the cache
    assert main(["odometry", str(seq), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "compiling" not in out and "(frame 0 loaded them in" in out and "from the kernel cache" in out
    monkeypatch.setattr(_FakeOdometry, "loading_frames", ())
    assert main(["odometry", str(seq), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    s = json.loads((tmp_path / "out" / "latest" / "summary.json").read_text())
    assert s["warmup_frames"] == [] and f"5 frames in {s['wall_s']:.1f} s: {s['fps']:.2f} frames/s; map" in \
        capsys.readouterr().out


def test_kernel_loads_counts_a_module_once():
    """kdd_warp._warp.kernel_loads grows when a launch first loads a module, not after."""
    import warp as wp

    from kdd_warp import _warp

    values = wp.zeros(4, dtype=float, device="cpu")
    before = _warp.kernel_loads()
    wp.launch(_fill_ones, 4, inputs=[values], device="cpu")
    after = _warp.kernel_loads()
    wp.launch(_fill_ones, 4, inputs=[values], device="cpu")
    assert after == before + 1 and _warp.kernel_loads() == after and values.numpy().sum() == 4


def test_no_tracked_frame_exits_1(tmp_path, fake_odometry, capsys):
    """Scans that read but hold nothing to track: every frame lost, exit 1 and an error line, summary says so."""
    seq = tmp_path / "seq"
    seq.mkdir()
    for i in range(3):
        np.save(seq / f"{i}.npy", np.zeros((0, 3), dtype=np.float32))
    assert main(["odometry", str(seq), "--out", str(tmp_path / "out"), "--no-progress"]) == 1
    run = (tmp_path / "out" / "latest").resolve()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["tracked_frames"] == 0 and summary["lost_frames"] == [0, 1, 2]
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"kdd-warp odometry: error: no frame was tracked (all 3 lost); see {run / 'summary.json'}"]


def test_front_end_line_is_words():
    from dataclasses import replace

    from kdd_warp.cli import _front_end_line
    from kdd_warp.summary import FrontEndSummary

    fe = FrontEndSummary(mode="icp", schedule="doubt", runs={"fpfh": 1}, guesses_taken=0, doubts=0, unexplained=[],
                         lost=[])
    line = _front_end_line(fe)
    assert line == ("front-end: icp mode, guesses on the first motion and the sweeps in doubt (0 here): FPFH on 1 "
                    "sweep; 0 guesses taken; unexplained frames: none")
    fe = replace(fe, schedule="always", mode="tckdd", runs={"tckdd": 3, "fpfh": 1}, guesses_taken=1,
                 unexplained=[4, 7])
    assert _front_end_line(fe) == ("front-end: tckdd mode, guesses on every sweep: TCKDD on 3 sweeps, FPFH on 1 sweep; "
                                   "1 guess taken; unexplained frames: 4, 7")
    assert "no front-end ran" in _front_end_line(replace(fe, runs={}))


def test_mode_flag_overrides_the_config(tmp_path, fake_odometry):
    seq = _npy_folder(tmp_path / "seq", 2)
    (tmp_path / "odo.yaml").write_text("mode: icp\nvoxel_size: 0.7\n")
    for flags, mode in ((["--mode", "fpfh"], "fpfh"), (["--mode", "fpfh", "--config", str(tmp_path / "odo.yaml")],
                                                         "fpfh"), (["--config", str(tmp_path / "odo.yaml")], "icp")):
        assert main(["odometry", str(seq), "--out", str(tmp_path / "out"), "--no-progress", *flags]) == 0
        assert fake_odometry.configs[-1].front_end.mode == mode
        assert OdometryConfig.load_yaml(tmp_path / "out" / "latest" / "config.yaml").front_end.mode == mode
    assert fake_odometry.configs[-2].map.voxel_size == 0.7


def test_version_and_config_dump(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"kdd-warp {__version__}"
    assert main(["config", "--dump"]) == 0
    dumped = yaml.safe_load(capsys.readouterr().out)
    assert dumped == OdometryConfig().to_dict() and dumped["front_end"]["mode"] == "auto"
    assert set(dumped) == {"map", "preprocessing", "threshold", "icp", "bootstrap", "front_end", "validation", "run"}
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(dumped))
    assert main(["config", str(tmp_path / "c.yaml")]) == 0  # the dump is a valid config; checking prints it resolved
    assert yaml.safe_load(capsys.readouterr().out)["front_end"]["mode"] in ("icp", "tckdd")


@pytest.mark.skipif(not _has("kdd_warp.odometry.pipeline"), reason="kdd_warp.odometry.pipeline not there yet")
def test_odometry_synthetic_real_pipeline(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("KDD_WARP_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    assert main(["odometry", "--synthetic", "--frames", "5", "--out", str(out), "--no-progress"]) == 0
    run = out / "latest"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["frames"] == 5 and summary["map_memory_bytes"] > 0
    fe = summary["front_end"]  # the front-end that ran is visible: summary.json and the printed line
    assert fe["mode"] in ("tckdd", "icp") and fe["schedule"] == "doubt" and fe["unexplained"] == []
    printed = capsys.readouterr().out
    assert f"front-end: {fe['mode']} mode, guesses on the first motion and the sweeps in doubt" in printed
    assert "{" not in printed and summary["tracked_frames"] == 5 and summary["fps"] > 0
    _, est = read_poses(run / "poses_kitti.txt")
    _, gt = read_poses(run / "synthetic" / "poses.txt")
    assert absolute_trajectory_error(gt, est)["rmse"] < 0.5
    for name in ("trajectory.png", "map.png", "timings.csv", "config.yaml"):
        assert (run / name).is_file()


@pytest.mark.skipif(not _has("kdd_warp.models.train"), reason="kdd_warp.models.train not there yet")
def test_train_delegates():
    with pytest.raises(SystemExit) as e:
        main(["train", "--help"])
    assert e.value.code == 0
