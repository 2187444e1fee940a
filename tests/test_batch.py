"""Batch odometry (``kdd_warp.batch``): outputs identical to single runs, failures reported per sequence, a killed
worker's task retried once, Ctrl-C, the CLI's batch dispatch.

The serial tests come first: once the module's Ray session is up, ``run_batch`` without workers/address uses it.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kdd_warp.batch import SequenceSource, group_sequences, run_batch, sources_from, task_resources
from kdd_warp.batch_runner import run_sequences
from kdd_warp.cli import main
from kdd_warp.datasets import open_sequence
from kdd_warp.datasets.frame import Sequence
from kdd_warp.datasets.io import read_bin, read_kitti_poses, write_bin
from kdd_warp.datasets.synthetic import generate_sequence
from kdd_warp.odometry.config import OdometryConfig
from kdd_warp.runner import run_sequence

ICP = OdometryConfig(mode="icp")
N_FRAMES, N_AZIMUTH = 5, 300
FILES = {"config.yaml", "poses_kitti.txt", "poses_tum.txt", "timings.csv", "timings.json", "summary.json",
         "trajectory.png", "map.png"}


@pytest.fixture(scope="module")
def sequences(tmp_path_factory) -> list:
    """Three short generated sequences (a few metres each, ~20 k points a scan)."""
    root = tmp_path_factory.mktemp("sequences")
    return [generate_sequence(root / f"drive{i}", n_frames=N_FRAMES, seed=i, n_azimuth=N_AZIMUTH) for i in range(3)]


@pytest.fixture(scope="module")
def singles(sequences, tmp_path_factory) -> dict:
    """The reference: one ``run_sequence`` per sequence in this process, as a single ``kdd-warp odometry`` run."""
    root = tmp_path_factory.mktemp("singles")
    for p in sequences:
        run_sequence(open_sequence(p), root / p.name, ICP)
    return {p.name: root / p.name for p in sequences}


@pytest.fixture(scope="module")
def ray_session():
    """One local Ray cluster (2 CPUs) for the module's Ray tests."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 2**20, log_to_driver=False)
    yield ray
    ray.shutdown()


def _nan_frame(src, dst, frame: int = 2):
    """A copy of ``src`` whose scan ``frame`` has a NaN coordinate (the run flags it lost and goes on)."""
    shutil.copytree(src, dst)
    path = dst / "velodyne" / f"{frame:06d}.bin"
    points, intensity = read_bin(path)
    points[7, 1] = np.nan
    write_bin(path, points, intensity)
    return dst


def _corrupt_first_scan(src, dst):
    """A copy of ``src`` whose first scan file is truncated mid-point (the sequence cannot start: it fails)."""
    shutil.copytree(src, dst)
    path = dst / "velodyne" / "000000.bin"
    path.write_bytes(path.read_bytes()[:-6])
    return dst


def _same_as_single(result, singles) -> None:
    assert result.status == "ok", result.error
    out, ref = Path(result.out), singles[result.name]
    assert {p.name for p in ref.iterdir()} == FILES <= {p.name for p in out.iterdir()}
    np.testing.assert_array_equal(read_kitti_poses(out / "poses_kitti.txt"), read_kitti_poses(ref / "poses_kitti.txt"))
    assert (out / "poses_kitti.txt").read_bytes() == (ref / "poses_kitti.txt").read_bytes()
    assert (out / "poses_tum.txt").read_bytes() == (ref / "poses_tum.txt").read_bytes()
    summary = json.loads((ref / "summary.json").read_text())
    assert result.frames == summary["frames"] == N_FRAMES
    assert result.ate_rmse_m == summary["metrics"]["ate"]["rmse"]
    assert result.kitti_translation_pct == summary["metrics"]["kitti"]["translation_pct"]
    assert result.lost_frames == len(summary["lost_frames"]) and result.bad_frames == 0
    front = summary["front_end"]  # what the front-ends did (issue 17)
    assert result.front_end == front["mode"] == "icp" and result.guesses_taken == front["guesses_taken"]
    assert result.doubts == front["doubts"] and result.unexplained_frames == len(front["unexplained"])


def _table(out) -> list[dict]:
    with open(out / "batch.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    table = json.loads((out / "batch.json").read_text())
    assert [r["name"] for r in table["rows"]] == [r["name"] for r in rows]
    assert (out / "batch.png").read_bytes()[:4] == b"\x89PNG"
    return rows


# -- in this process (no Ray) ---------------------------------------------------------------------------------------
def test_serial_batch_matches_single_runs_and_reports_failures(sequences, singles, tmp_path):
    bad = [_corrupt_first_scan(sequences[1], tmp_path / "corrupt"), tmp_path / "missing", tmp_path / "empty"]
    bad[2].mkdir()
    nan = _nan_frame(sequences[1], tmp_path / "nan_frame")
    seen = []
    results = run_batch([sequences[0], *bad, nan, sequences[2]], tmp_path / "out", ICP, progress=False,
                        on_result=seen.append)
    names = ["drive0", "corrupt", "missing", "empty", "nan_frame", "drive2"]
    assert [r.name for r in results] == names == [r.name for r in seen]
    _same_as_single(results[0], singles)
    _same_as_single(results[5], singles)
    assert [r.status for r in results[1:4]] == ["failed"] * 3
    assert results[1].error.startswith("ValueError") and "000000.bin" in results[1].error
    assert results[2].error.startswith("FileNotFoundError") and "missing" in results[2].error
    assert results[3].error.startswith("ValueError")
    assert results[4].status == "ok" and results[4].frames == N_FRAMES  # the NaN frame: lost, the run went on
    assert results[4].bad_frames == 1 and results[4].lost_frames >= 1
    rows = _table(tmp_path / "out")
    assert [r["status"] for r in rows] == [r.status for r in results]
    assert rows[1]["error"] == results[1].error and rows[0]["frames"] == str(N_FRAMES) and rows[4]["bad_frames"] == "1"
    table = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert table["frames"] == 3 * N_FRAMES and table["ok"] == 3 and "Traceback" in table["rows"][1]["traceback"]


def test_groups_take_the_longest_sequences_first():
    assert group_sequences([5, 1, 3, 4, 3], 2) == [[0, 3], [2, 4], [1]]
    assert group_sequences([2, 2], 5) == [[0, 1]] and group_sequences([], 3) == []


def test_serial_per_gpu_groups_match_single_runs(sequences, singles, tmp_path):
    """``per_gpu=2``: two groups stepping in one BatchOdometry each; the outputs are the single runs' (the NaN
    frame flagged lost in its own sequence only), a sequence that cannot start fails alone."""
    corrupt = _corrupt_first_scan(sequences[1], tmp_path / "corrupt")
    nan = _nan_frame(sequences[1], tmp_path / "nan_frame")
    run_sequence(open_sequence(nan), tmp_path / "single" / "nan_frame", ICP)
    results = run_batch([sequences[0], corrupt, nan, sequences[2]], tmp_path / "out", ICP, progress=False,
                        per_gpu=2)
    assert [r.name for r in results] == ["drive0", "corrupt", "nan_frame", "drive2"]
    _same_as_single(results[0], singles)
    _same_as_single(results[3], singles)
    assert results[1].status == "failed" and "000000.bin" in results[1].error and results[1].drives is None
    assert results[2].status == "ok" and results[2].bad_frames == 1 and results[2].lost_frames >= 1
    assert (Path(results[2].out) / "poses_kitti.txt").read_bytes() == \
        (tmp_path / "single" / "nan_frame" / "poses_kitti.txt").read_bytes()
    assert [r.drives for r in results] == [1, None, 2, 2]  # groups in order of length: (drive0, corrupt), (nan, 2)
    assert results[2].card_fps == results[3].card_fps > 0
    table = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert table["per_gpu"] == 2 and table["rows"][2]["card_fps"] == results[2].card_fps


class _ExitsAt(Sequence):
    """A reader (the documented subclass point: ``_read``) that kills its process when frame ``index`` is read and
    otherwise reads ``inner``'s frames."""

    def __init__(self, inner: Sequence, index: int):
        self.files, self.poses, self.times = inner.files, inner.poses, inner.times
        self.inner, self.index = inner, index

    def fail(self):
        os._exit(1)

    def _read(self, i: int):
        if i == self.index:
            self.fail()
        return self.inner[i]


class _RaisesAt(_ExitsAt):
    """A reader that raises a non-frame error (a bug of the reader) when frame ``index`` is read."""

    def fail(self):
        raise RuntimeError("the reader broke")


def test_drives_run_a_broken_reader_stops_its_sequence_only(sequences, singles, tmp_path):
    run = run_sequences([_RaisesAt(open_sequence(sequences[0]), 2), open_sequence(sequences[1])],
                        [tmp_path / "drive0", tmp_path / "drive1"], ICP)
    broken, fine = run.summaries
    assert not broken.complete and broken.frames == 2 and broken.stopped == "RuntimeError: the reader broke"
    assert fine.complete and fine.frames == N_FRAMES and run.fps is not None
    for name in ("poses_kitti.txt", "poses_tum.txt"):
        assert (tmp_path / "drive1" / name).read_bytes() == (singles["drive1"] / name).read_bytes()
    assert len(read_kitti_poses(tmp_path / "drive0" / "poses_kitti.txt")) == 2


def test_serial_ctrl_c_writes_what_finished(sequences, tmp_path):
    def interrupt(result):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_batch(sequences, tmp_path, ICP, progress=False, on_result=interrupt)
    assert [r["status"] for r in _table(tmp_path)] == ["ok", "cancelled", "cancelled"]
    assert (tmp_path / "drive0" / "poses_kitti.txt").is_file() and not (tmp_path / "drive1").exists()


def test_bad_arguments(sequences, tmp_path):
    with pytest.raises(ValueError, match="no sequences"):
        run_batch([], tmp_path)
    with pytest.raises(TypeError, match="list"):
        run_batch(sequences[0], tmp_path)
    with pytest.raises(ValueError, match="same folder"):
        run_batch([sequences[0], sequences[0]], tmp_path)
    with pytest.raises(TypeError, match="config"):
        run_batch(sequences, tmp_path, {"mode": "icp"})
    with pytest.raises(TypeError, match="workers"):
        run_batch(sequences, tmp_path, ICP, workers=1.5)
    with pytest.raises(ValueError, match="workers"):
        run_batch(sequences, tmp_path, ICP, workers=0)
    with pytest.raises(ValueError, match="not both"):
        run_batch(sequences, tmp_path, ICP, workers=1, address="auto")
    with pytest.raises(ValueError, match="per_gpu"):
        run_batch(sequences, tmp_path, ICP, per_gpu=0)
    with pytest.raises(TypeError, match="per_gpu"):
        run_batch(sequences, tmp_path, ICP, per_gpu=2.0)
    with pytest.raises(ValueError, match="tasks_per_gpu"):
        run_batch(sequences, tmp_path, ICP, tasks_per_gpu=0)
    with pytest.raises(ValueError, match="needs Ray"):  # no Ray here, and no GPU to share on the CPU
        run_batch(sequences, tmp_path, ICP, tasks_per_gpu=2)
    with pytest.raises(ValueError, match="device"):
        run_batch(sequences, tmp_path, ICP, device="tpu")
    for save_map in ("maps/map.ply", "map.pcd"):
        with pytest.raises(ValueError, match="file name"):
            run_batch(sequences, tmp_path, ICP, save_map=save_map)
    with pytest.raises(ValueError, match="existing file"):
        run_batch(sequences, sequences[0] / "poses.txt", ICP)
    with pytest.raises(ValueError, match="one dataset root"):
        sources_from(sequences, ["00"])
    with pytest.raises(ValueError, match="folder name"):
        SequenceSource(tmp_path, name="a/b")


def test_without_ray_the_error_names_the_extra(sequences, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ImportError, match=r"kdd-warp\[ray\]"):
        run_batch(sequences, tmp_path, ICP, workers=1)
    assert main(["odometry", *map(str, sequences), "--workers", "1", "--out", str(tmp_path)]) == 2


def test_cli_batch_of_a_kitti_root(sequences, tmp_path, capsys):
    for p in sequences[:2]:
        shutil.copytree(p, tmp_path / "kitti" / "sequences" / p.name.replace("drive", "0"))
    config = tmp_path / "icp.yaml"
    ICP.save_yaml(config)
    rc = main(["odometry", str(tmp_path / "kitti"), "--sequence", "00", "01", "--frames", "3", "--config", str(config),
               "--out", str(tmp_path / "out"), "--no-progress", "--save-map", "map.ply"])
    assert rc == 0
    run = tmp_path / "out" / "latest"  # a new results folder per batch, as per single run
    assert [r["name"] for r in _table(run)] == ["00", "01"]
    assert len(read_kitti_poses(run / "01" / "poses_kitti.txt")) == 3 and (run / "00" / "map.ply").is_file()
    printed = capsys.readouterr().out
    assert "00 " in printed and "batch.csv" in printed
    assert main(["odometry", str(sequences[0]), str(tmp_path / "nope"), "--config", str(config),
                 "--out", str(tmp_path / "out2"), "--no-progress"]) == 1  # a failed sequence: exit 1
    for argv in (["odometry"], ["odometry", "--synthetic", "--workers", "2"], ["odometry", "x", "--synthetic"],
                 ["odometry", "--synthetic", "--per-gpu", "2"]):
        assert main(argv) == 2  # one error line (tests/test_cli_errors.py)
    with pytest.raises(SystemExit) as exit_:
        main(["odometry", "x", "--per-gpu", "0"])
    assert exit_.value.code == 2
    capsys.readouterr()
    assert main(["odometry", *map(str, sequences[:2]), "--per-gpu", "2", "--frames", "3", "--config", str(config),
                 "--out", str(tmp_path / "out3"), "--no-progress"]) == 0
    assert "2 sequences together (drive0, drive1):" in capsys.readouterr().out
    assert [r["drives"] for r in _table(tmp_path / "out3" / "latest")] == ["2", "2"]


# -- on a local Ray cluster -----------------------------------------------------------------------------------------
def test_ray_batch_matches_single_runs(ray_session, sequences, singles, tmp_path):
    results = run_batch(sequences, tmp_path, ICP, progress=False)
    assert [r.name for r in results] == [p.name for p in sequences]
    for r in results:
        _same_as_single(r, singles)
        assert r.attempts == 1
    assert [r["status"] for r in _table(tmp_path)] == ["ok"] * 3


def test_ray_cli_joins_a_cluster_and_failures_do_not_stop_the_others(ray_session, sequences, singles, tmp_path):
    """``kdd-warp odometry ... --ray ADDRESS`` in another process, joining this module's cluster."""
    corrupt = _corrupt_first_scan(sequences[1], tmp_path / "corrupt")
    config = tmp_path / "icp.yaml"
    ICP.save_yaml(config)
    address = ray_session.get_runtime_context().gcs_address
    cli = subprocess.run([sys.executable, "-m", "kdd_warp.cli", "odometry", str(corrupt), str(sequences[0]),
                          str(tmp_path / "missing"), "--ray", address, "--config", str(config),
                          "--out", str(tmp_path / "out"), "--no-progress"], capture_output=True, text=True)
    assert cli.returncode == 1, cli.stderr[-2000:]  # a sequence failed
    run = tmp_path / "out" / "latest"
    rows = _table(run)
    assert [r["status"] for r in rows] == ["failed", "ok", "failed"]
    assert "000000.bin" in rows[0]["error"] and rows[2]["error"].startswith("FileNotFoundError")
    assert json.loads((run / "batch.json").read_text())["address"] == address
    ref = singles["drive0"]
    for name in ("poses_kitti.txt", "poses_tum.txt"):
        assert (run / "drive0" / name).read_bytes() == (ref / name).read_bytes()
    with pytest.raises(ValueError, match="no GPU"):  # num_gpus=1 tasks would never be scheduled: refused at once
        run_batch(sequences, tmp_path / "cuda", ICP, device="cuda")


def test_ray_per_gpu_groups_match_single_runs(ray_session, sequences, singles, tmp_path):
    results = run_batch(sequences, tmp_path, ICP, progress=False, per_gpu=2)
    for r in results:
        _same_as_single(r, singles)
        assert r.attempts == 1
    assert [r.drives for r in results] == [2, 2, 1]
    assert json.loads((tmp_path / "batch.json").read_text())["per_gpu"] == 2


def test_ray_per_gpu_tasks_take_a_gpu_each(sequences, tmp_path):
    """On a Ray cluster of two declared GPUs (another process), ``device="cuda"`` tasks of a ``per_gpu`` batch are
    scheduled one GPU each and run their group (without CUDA here each group reports the device's error)."""
    pytest.importorskip("ray")
    script = f"""
import json, ray
from kdd_warp.batch import run_batch
from kdd_warp.odometry.config import OdometryConfig
ray.init(num_cpus=2, num_gpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=100 * 2**20)
results = run_batch({[str(p) for p in sequences]!r}, {str(tmp_path / "out")!r}, OdometryConfig(mode="icp"),
                    device="cuda", progress=False, per_gpu=2)
print(json.dumps([[r.status, r.error, r.attempts, r.drives] for r in results]))
"""
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    rows = json.loads(run.stdout.strip().splitlines()[-1])
    assert len(rows) == 3 and all(attempts == 1 for _, _, attempts, _ in rows)
    for status, error, _, drives in rows:
        assert (status, drives) in (("ok", 2), ("ok", 1)) or "cuda" in error.lower()


def test_task_resources():
    assert task_resources("cpu") == {"num_cpus": 1}
    assert task_resources("cpu", 4) == {"num_cpus": 1}
    assert task_resources("cuda") == {"num_cpus": 1, "num_gpus": 1}
    assert task_resources("cuda", 4) == {"num_cpus": 1, "num_gpus": 0.25}


def test_ray_tasks_share_a_gpu(sequences, tmp_path):
    """On a Ray cluster of one declared GPU (another process), ``tasks_per_gpu=3`` runs the three tasks on it at
    once (their bodies here record when they held it)."""
    pytest.importorskip("ray")
    script = f"""
import json, time, ray
import kdd_warp.batch as batch
from kdd_warp.odometry.config import OdometryConfig
ray.init(num_cpus=3, num_gpus=1, include_dashboard=False, log_to_driver=False, object_store_memory=100 * 2**20)
def holding(sources, *args, **kwargs):
    start = time.time()
    time.sleep(3.0)
    gpus = ray.get_runtime_context().get_accelerator_ids()["GPU"]
    return [batch.SequenceResult(s.name, str(s.path), "", status="failed", error=json.dumps([gpus, start, time.time()]))
            for s in sources]
batch._ray_task = holding
results = batch.run_batch({[str(p) for p in sequences]!r}, {str(tmp_path / "out")!r}, OdometryConfig(mode="icp"),
                          device="cuda", progress=False, tasks_per_gpu=3)
print(json.dumps([json.loads(r.error) for r in results]))
"""
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    held = json.loads(run.stdout.strip().splitlines()[-1])
    assert [gpus for gpus, _, _ in held] == [["0"]] * 3
    assert max(start for _, start, _ in held) < min(end for _, _, end in held)  # all three at once
    assert json.loads((tmp_path / "out" / "batch.json").read_text())["tasks_per_gpu"] == 3


def test_ray_killed_worker_is_retried_once(ray_session, sequences, singles, tmp_path):
    class Crashing(SequenceSource):
        """Kills its worker process while reading frame 2: drive1 on its first attempt only (a marker file remembers
        it), drive2 on every attempt."""

        def open(self):
            sequence = super().open()
            marker = tmp_path / f"{self.name}.crashed"
            if self.name == "drive2" or not marker.exists():
                marker.touch()
                return _ExitsAt(sequence, 2)
            return sequence

    results = run_batch([Crashing(sequences[1]), Crashing(sequences[2])], tmp_path / "out", ICP, progress=False)
    assert (tmp_path / "drive1.crashed").exists()
    _same_as_single(results[0], singles)  # killed once, retried, complete
    assert results[0].attempts == 2
    assert results[1].status == "failed" and results[1].attempts == 2  # killed on both attempts
    assert "WorkerCrashedError" in results[1].error or "died" in results[1].error
    assert [r["status"] for r in _table(tmp_path / "out")] == ["ok", "failed"]


def test_ray_ctrl_c_cancels_and_keeps_what_finished(ray_session, sequences, tmp_path):
    def interrupt(result):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_batch(sequences, tmp_path, ICP, progress=False, on_result=interrupt)
    rows = _table(tmp_path)
    statuses = [r["status"] for r in rows]
    assert len(rows) == 3 and "ok" in statuses and "cancelled" in statuses and set(statuses) <= {"ok", "cancelled"}
    for r in rows:
        if r["status"] == "ok":
            assert (tmp_path / r["name"] / "poses_kitti.txt").is_file()
