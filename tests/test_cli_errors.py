"""The CLI's error contract (docs/cli.md): every user mistake of issue 18, per subcommand, is one line on stderr
naming the file or argument, exit 2, no traceback, and no results folder for a run that never started."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import numpy as np
import pytest
from clouds import ring_sweep

from kdd_warp.cli import main
from kdd_warp.datasets.io import write_kitti_poses


def _straight(n: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n)
    return poses


def _scans(folder, n=3):
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        np.save(folder / f"{i}.npy", np.random.default_rng(i).normal(size=(100, 3)))
    write_kitti_poses(folder / "poses.txt", _straight(n))
    return folder


def _empty_npy(t):
    (t / "s").mkdir()
    (t / "s" / "0.npy").write_bytes(b"")
    return ["odometry", str(t / "s")], "0.npy: not a .npy array file"


def _device(device):
    return lambda t: (["odometry", str(_scans(t / "s")), "--device", device], f"--device {device}")


def _yaml_syntax(t):
    (t / "c.yaml").write_text("voxel_size: 1.0\nmode: [icp\n")
    return ["odometry", str(_scans(t / "s")), "--config", str(t / "c.yaml")], "c.yaml:3: YAML syntax error"


def _model_path(t):
    (t / "w.pt").write_text("not a checkpoint")
    (t / "c.yaml").write_text(f"mode: tckdd\nmodel_path: {t / 'w.pt'}\n")
    return ["odometry", str(_scans(t / "s")), "--config", str(t / "c.yaml")], "w.pt: not a PyTorch checkpoint"


def _config_value(text, expected):
    def case(t):
        (t / "c.yaml").write_text(text)
        return ["odometry", str(_scans(t / "s")), "--config", str(t / "c.yaml")], f"c.yaml: {expected}"
    return case


def _out_file(t):
    (t / "out").write_text("")
    return ["odometry", str(_scans(t / "s")), "--out", str(t / "out")], "out is a file"


def _save_map_exists(t):
    (t / "m.ply").write_text("earlier work")
    return ["odometry", str(_scans(t / "s")), "--save-map", str(t / "m.ply")], "m.ply: exists already"


def _columns3_on_xyzi(t):
    (t / "s").mkdir()
    ring_sweep().tofile(t / "s" / "000000.bin")
    return ["odometry", str(t / "s"), "--columns", "3"], "000000.bin looks like x, y, z, reflectance"


def _bad_calib(t):
    (t / "s").mkdir()
    ring_sweep().tofile(t / "s" / "000000.bin")
    (t / "s" / "calib.txt").write_text("P0: " + " ".join(["1"] * 12) + "\nTr: " + " ".join(["0"] * 12) + "\n")
    return ["odometry", str(t / "s")], "calib.txt:2: Tr is not a rigid transform"


def _nan_pose_line(t):
    folder = _scans(t / "s")
    lines = (folder / "poses.txt").read_text().splitlines()
    lines[1] = " ".join(["nan", *lines[1].split()[1:]])
    (folder / "poses.txt").write_text("\n".join(lines) + "\n")
    return ["odometry", str(folder)], "poses.txt:2: NaN or inf"


def _sequence_escape(t):
    (t / "root" / "sequences").mkdir(parents=True)
    return ["odometry", str(t / "root"), "--sequence", "../.."], "sequence must name a folder"


HEADERS = {  # 200-byte files whose header declares 2^31 points
    ".ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 2147483648\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n",
    ".pcd": b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2147483648\nHEIGHT 1\n"
            b"POINTS 2147483648\nDATA binary\n",
    ".npy": b"\x93NUMPY\x01\x00v\x00" + b"{'descr': '<f4', 'fortran_order': False, 'shape': (2147483648, 3), }"
            .ljust(117) + b"\n",
}


def _header_bomb(suffix):
    def case(t):
        (t / "s").mkdir()
        (t / "s" / f"0{suffix}").write_bytes(HEADERS[suffix].ljust(200, b"\0"))
        return ["odometry", str(t / "s")], "declares 2147483648 points, more than the limit of 100000000"
    return case


def _eval_output_dir(option):
    def case(t):
        write_kitti_poses(t / "gt.txt", _straight(10))
        return ["eval", str(t / "gt.txt"), str(t / "gt.txt"), option, str(t)], f"{option} {t}: is a folder"
    return case


def _path_is_a_file(t):
    (t / "README.md").write_text("# a file\n")
    return ["odometry", str(t / "README.md")], "README.md: is a file; give a sequence folder"


def _binary_poses(t):
    folder = _scans(t / "s")
    ring_sweep().tofile(folder / "poses.txt")
    return ["odometry", str(folder)], "poses.txt: binary data, not a text KITTI pose file"


def _eval_exists(option, name):
    def case(t):
        write_kitti_poses(t / "gt.txt", _straight(10))
        (t / name).write_text("earlier work")
        return ["eval", str(t / "gt.txt"), str(t / "gt.txt"), option, str(t / name)], \
            f"{option} {t / name}: exists already; pass --force"
    return case


def _eval_binary(t):
    ring_sweep().tofile(t / "gt.bin")
    return ["eval", str(t / "gt.bin"), str(t / "gt.bin")], "gt.bin: binary data, not a text pose file"


def _eval_count(t):
    write_kitti_poses(t / "gt.txt", _straight(10))
    write_kitti_poses(t / "est.txt", _straight(9))
    return ["eval", str(t / "est.txt"), str(t / "gt.txt")], "gt.txt has 10 poses but"


def _eval_dir(t):
    write_kitti_poses(t / "gt.txt", _straight(10))
    return ["eval", str(t), str(t / "gt.txt")], "EST"


def _tum_zero_quaternion(t):
    (t / "gt.txt").write_text("# t x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 0\n")
    return ["eval", str(t / "gt.txt"), str(t / "gt.txt")], "gt.txt:3: the quaternion is zero"


def _resume(t):
    (t / "ck.pt").write_bytes(b"\x80\x02garbage")
    return ["train", "--source", "synthetic", "--resume", str(t / "ck.pt"), "--out", str(t / "runs")], \
        "ck.pt: not a PyTorch checkpoint"


def _config_syntax(t):
    (t / "c.yaml").write_text("a: [\n")
    return ["config", str(t / "c.yaml")], "YAML syntax error"


# Every user mistake of the issue, per subcommand: a builder of (argv, text the one-line error must contain).
CASES = {
    "odometry-empty-npy": _empty_npy,
    "odometry-device-foo": _device("foo"),
    "odometry-device-cuda9": _device("cuda:9"),
    "odometry-yaml-syntax": _yaml_syntax,
    "odometry-model-path": _model_path,
    "odometry-deskew-no": _config_value('deskew: "no"\n', "deskew must be bool"),
    "odometry-int-as-float": _config_value("max_iterations: 500.0\n", "max_iterations must be int"),
    "odometry-int-as-string": _config_value("tckdd_keypoints: '2000'\n", "tckdd_keypoints must be int"),
    "odometry-negative-surfel-range": _config_value("surfel_range: -1.0\n", "surfel_range must be"),
    "odometry-tolerance-inf": _config_value("tolerance: .inf\n", "tolerance must be finite"),
    "odometry-out-file": _out_file,
    "odometry-save-map-dir": lambda t: (["odometry", str(_scans(t / "s")), "--save-map", str(t)], "is a folder"),
    "odometry-save-map-exists": _save_map_exists,
    "odometry-save-map-no-folder": lambda t: (["odometry", str(_scans(t / "s")), "--save-map", str(t / "x/m.ply")],
                                              "does not exist"),
    "odometry-columns3-xyzi": _columns3_on_xyzi,
    "odometry-bad-calib": _bad_calib,
    "odometry-nan-pose-line": _nan_pose_line,
    "odometry-sequence-escape": _sequence_escape,
    "odometry-ply-header": _header_bomb(".ply"),
    "odometry-pcd-header": _header_bomb(".pcd"),
    "odometry-npy-header": _header_bomb(".npy"),
    "odometry-frames-negative": lambda t: (["odometry", str(_scans(t / "s")), "--frames", "-1"], "--frames"),
    "odometry-no-scans": lambda t: (["odometry", str(t)], "no scans found"),
    "odometry-path-is-a-file": _path_is_a_file,
    "odometry-synthetic-and-path": lambda t: (["odometry", "--synthetic", str(t)], "PATH or --synthetic, not both"),
    "odometry-nothing": lambda t: (["odometry"], "give a sequence folder PATH, or --synthetic"),
    "odometry-synthetic-workers": lambda t: (["odometry", "--synthetic", "--workers", "2"], "not --synthetic"),
    "odometry-binary-poses": _binary_poses,
    "eval-json-exists": _eval_exists("--json", "m.json"),
    "eval-plot-exists": _eval_exists("--plot", "t.png"),
    "eval-binary-pose-file": _eval_binary,
    "eval-directory": _eval_dir,
    "eval-json-dir": _eval_output_dir("--json"),
    "eval-plot-dir": _eval_output_dir("--plot"),
    "eval-count-mismatch": _eval_count,
    "eval-missing": lambda t: (["eval", str(t / "no.txt"), str(t / "no.txt")], "no.txt: no such file"),
    "eval-tum-zero-quaternion": _tum_zero_quaternion,
    "train-resume-not-checkpoint": _resume,
    "train-device-foo": lambda t: (["train", "--device", "foo", "--source", "synthetic"], "--device foo"),
    "demo-repeat-0": lambda t: (["demo", "--repeat", "0"], "--repeat: must be an int >= 1"),
    "demo-device-foo": lambda t: (["demo", "--device", "foo"], "--device foo"),
    "config-yaml-syntax": _config_syntax,
    "config-nothing": lambda t: (["config"], "--dump"),
}


def _run(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as e:  # argparse's own errors
        return e.code


@pytest.mark.parametrize("case", sorted(CASES))
def test_user_mistakes_give_one_line_errors(case, tmp_path, monkeypatch, capsys):
    if case == "odometry-device-cuda9":
        import torch

        if torch.cuda.device_count() > 9:
            pytest.skip("this machine has 10 CUDA devices")
    if case.startswith("train") and importlib.util.find_spec("kdd_warp.models.train") is None:
        pytest.skip("kdd_warp.models.train not there yet")
    monkeypatch.chdir(tmp_path)
    argv, expected = CASES[case](tmp_path)
    assert _run(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"kdd-warp {argv[0]}: error: ") and expected in lines[0], lines[0]
    assert not (tmp_path / "results").exists()


def test_cuda_on_a_cpu_torch(tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this torch has CUDA")
    assert _run(["odometry", str(_scans(tmp_path / "s")), "--device", "cuda", "--out", str(tmp_path / "r")]) == 2
    assert "--device cuda: this torch" in capsys.readouterr().err and not (tmp_path / "r").exists()


def test_error_in_a_real_process_has_no_traceback(tmp_path):
    argv, _ = _tum_zero_quaternion(tmp_path)
    out = subprocess.run([sys.executable, "-m", "kdd_warp.cli", *argv], capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines() == [f"kdd-warp eval: error: {tmp_path / 'gt.txt'}:3: the quaternion is "
                                               "zero: no rotation"]
