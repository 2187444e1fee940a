"""Sequence readers: KITTI layouts, folders, file formats, against files written here by hand."""

from __future__ import annotations

import numpy as np
import pytest
from clouds import ring_sweep

from kdd_warp.datasets import FolderSequence, Frame, KittiSequence, open_sequence
from kdd_warp.datasets.io import (
    MAX_POINTS,
    matrix_to_quat,
    natural_key,
    quat_to_matrix,
    read_bin,
    read_calib,
    read_kitti_poses,
    read_npy,
    read_tum_poses,
    write_bin,
    write_kitti_poses,
    write_ply,
    write_tum_poses,
)

# A KITTI-like Tr (velodyne -> camera 0): x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo, plus an offset.
TR = np.array([[0.0, -1.0, 0.0, 0.1], [0.0, 0.0, -1.0, -0.2], [1.0, 0.0, 0.0, 0.3], [0.0, 0.0, 0.0, 1.0]])

Rotation = pytest.importorskip("scipy.spatial.transform", reason="scipy is a test-only dependency").Rotation


def _random_poses(rng, n):
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(n, 3)) * 10
    return poses


def _kitti_line(pose):
    return " ".join(f"{v:.12e}" for v in pose[:3].reshape(-1))


def _write_scans(folder, rng, n, columns=4):
    folder.mkdir(parents=True, exist_ok=True)
    clouds = []
    for i in range(n):
        cloud = rng.normal(size=(50 + i, columns)).astype(np.float32)
        cloud.tofile(folder / f"{i:06d}.bin")
        clouds.append(cloud)
    return clouds


def test_kitti_official_layout_converts_poses_with_tr(tmp_path):
    rng = np.random.default_rng(0)
    seq = tmp_path / "sequences" / "07"
    clouds = _write_scans(seq / "velodyne", rng, 3)
    cam = _random_poses(rng, 3)
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "07.txt").write_text("\n".join(_kitti_line(p) for p in cam) + "\n")
    (seq / "calib.txt").write_text("P0: " + " ".join(["1.0"] * 12) + "\nTr: " + _kitti_line(TR) + "\n")
    (seq / "times.txt").write_text("0.0\n0.1\n0.2\n")

    for s in (KittiSequence(tmp_path, sequence=7), KittiSequence(tmp_path, "07"), KittiSequence(seq)):
        assert len(s) == 3
        for i, frame in enumerate(s):
            assert isinstance(frame, Frame) and frame.index == i and frame.path.name == f"{i:06d}.bin"
            assert frame.points.dtype == np.float32 and frame.points.shape == (50 + i, 3)
            np.testing.assert_array_equal(frame.points, clouds[i][:, :3])
            np.testing.assert_array_equal(frame.intensity, clouds[i][:, 3])
            assert frame.timestamps is None and frame.time == pytest.approx(0.1 * i)
            # By hand: a point p in LiDAR frame i maps to Tr·p in camera i, cam[i]·Tr·p in camera 0,
            # inv(Tr)·cam[i]·Tr·p in LiDAR frame 0.
            p = np.array([1.0, 2.0, 3.0, 1.0])
            np.testing.assert_allclose(frame.pose @ p, np.linalg.solve(TR, cam[i] @ (TR @ p)), atol=1e-9)
            assert frame.pose.dtype == np.float64
    with pytest.raises(ValueError, match="sequence="):
        KittiSequence(tmp_path)


def test_kitti_flat_folder_with_timestamps(tmp_path):
    rng = np.random.default_rng(1)
    clouds = _write_scans(tmp_path, rng, 2)
    poses = _random_poses(rng, 2)
    write_kitti_poses(tmp_path / "poses.txt", poses)
    (tmp_path / "timestamps").mkdir()
    stamps = [np.linspace(0, 1, len(c)) for c in clouds]
    for i, st in enumerate(stamps):
        np.save(tmp_path / "timestamps" / f"{i:06d}.npy", st.astype(np.float32))
    s = KittiSequence(tmp_path)
    np.testing.assert_allclose(s.poses, poses, atol=1e-8)  # no calib: Tr = identity
    assert s.times is None
    np.testing.assert_allclose(s[1].timestamps, stamps[1], atol=1e-7)
    assert s[-1].index == 1 and s[1].timestamps.dtype == np.float64
    assert isinstance(open_sequence(tmp_path), KittiSequence)


def test_kitti_mismatches_are_errors(tmp_path):
    rng = np.random.default_rng(2)
    _write_scans(tmp_path / "velodyne", rng, 2)
    write_kitti_poses(tmp_path / "poses.txt", _random_poses(rng, 3))
    with pytest.raises(ValueError, match="3 poses but there are 2 scans"):
        KittiSequence(tmp_path)
    (tmp_path / "poses.txt").unlink()
    (tmp_path / "timestamps").mkdir()
    np.save(tmp_path / "timestamps" / "000000.npy", np.zeros(3))
    s = KittiSequence(tmp_path)
    assert s.poses is None
    with pytest.raises(ValueError, match="timestamps"):
        s[0]
    with pytest.raises(IndexError):
        s[2]
    with pytest.raises(TypeError):
        s["0"]
    with pytest.raises(FileNotFoundError):
        KittiSequence(tmp_path / "missing")


def test_natural_sort():
    names = ["scan10.bin", "scan2.bin", "scan1.bin", "Scan3.bin", "scan100.bin"]
    assert sorted(names, key=natural_key) == ["scan1.bin", "scan2.bin", "Scan3.bin", "scan10.bin", "scan100.bin"]


def test_folder_formats_and_order(tmp_path):
    rng = np.random.default_rng(3)
    a = rng.normal(size=(20, 3)).astype(np.float32)
    b = rng.normal(size=(30, 5))  # float64, extra columns
    c = rng.normal(size=(40, 3)).astype(np.float32)
    write_bin(tmp_path / "10.bin", a, np.arange(20))
    np.save(tmp_path / "2.npy", b)
    write_ply(tmp_path / "1.ply", c)
    (tmp_path / "notes.txt").write_text("not a scan")
    s = FolderSequence(tmp_path)
    assert [f.name for f in s.files] == ["1.ply", "2.npy", "10.bin"]
    np.testing.assert_array_equal(s[0].points, c)
    np.testing.assert_array_equal(s[1].points, b[:, :3].astype(np.float32))
    np.testing.assert_array_equal(s[2].points, a)
    np.testing.assert_array_equal(s[2].intensity, np.arange(20, dtype=np.float32))
    assert all(f.points.dtype == np.float32 for f in s) and s.poses is None
    assert [f.name for f in FolderSequence(tmp_path, pattern="*.bin").files] == ["10.bin"]
    assert isinstance(open_sequence(tmp_path), FolderSequence)


def test_folder_pcd_via_open3d(tmp_path):
    o3d = pytest.importorskip("open3d")
    pts = np.random.default_rng(4).normal(size=(25, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.io.write_point_cloud(str(tmp_path / "a.pcd"), cloud)
    np.testing.assert_allclose(FolderSequence(tmp_path)[0].points, pts, atol=1e-6)


def test_bin_columns(tmp_path):
    xyz = np.arange(36, dtype=np.float32).reshape(12, 3)
    xyz.tofile(tmp_path / "a.bin")
    points, intensity = read_bin(tmp_path / "a.bin", columns=3)
    np.testing.assert_array_equal(points, xyz)
    assert intensity is None
    np.arange(10, dtype=np.float32).tofile(tmp_path / "b.bin")
    with pytest.raises(ValueError, match="columns=4"):
        read_bin(tmp_path / "b.bin")
    with pytest.raises(ValueError, match="columns"):
        read_bin(tmp_path / "a.bin", columns=2)
    assert FolderSequence(tmp_path, pattern="a.bin", columns=3)[0].points.shape == (12, 3)


def test_pose_files_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    poses = _random_poses(rng, 7)
    write_kitti_poses(tmp_path / "k.txt", poses)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "k.txt"), poses, atol=1e-8)
    times = np.arange(7) * 0.1 + 1e9
    write_tum_poses(tmp_path / "t.txt", times, poses)
    t, p = read_tum_poses(tmp_path / "t.txt")
    np.testing.assert_allclose(t, times, atol=1e-6)
    np.testing.assert_allclose(p, poses, atol=1e-7)


def test_quaternions_against_scipy():
    rots = Rotation.random(200, random_state=7)
    # Adversarial: rotations by ~pi about each axis (trace near -1) and the identity.
    special = Rotation.from_rotvec(np.vstack([np.eye(3) * np.pi, np.eye(3) * (np.pi - 1e-9), np.zeros((1, 3))]))
    for r in (rots, special):
        mats = r.as_matrix()
        q = matrix_to_quat(mats)
        np.testing.assert_allclose(quat_to_matrix(q), mats, atol=1e-9)
        ref = r.as_quat()
        ref *= np.where(ref[:, 3:] < 0, -1, 1)
        np.testing.assert_allclose(np.abs(np.sum(q * ref, axis=1)), 1.0, atol=1e-9)


@pytest.mark.data
def test_real_kitti_pair(data_file):
    folder = data_file("kitti00_pair/000000_xyzi.bin").parent
    data_file("kitti00_pair/000001_xyz.bin")
    frame = FolderSequence(folder, pattern="*_xyzi.bin")[0]
    assert frame.points.shape == (124668, 3) and frame.intensity.shape == (124668,)
    assert 0.0 <= frame.intensity.min() and frame.intensity.max() <= 1.0
    xyz = FolderSequence(folder, pattern="*_xyz.bin", columns=3)[0]
    assert xyz.points.shape == (124605, 3) and xyz.intensity is None
    # Consecutive scans of a car at ~10 m/s: similar extents, sensor at the origin (~1.7 m above the road).
    for f in (frame, xyz):
        r = np.linalg.norm(f.points[:, :2], axis=1)
        assert 2.0 < np.median(r) < 30.0 and r.max() < 130.0
        assert -3.5 < np.percentile(f.points[:, 2], 5) < -1.0
    tr = read_calib(folder / "calib.txt")["Tr"]
    np.testing.assert_allclose(tr[:3, :3] @ tr[:3, :3].T, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(tr[:3, :3], [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=0.011)
    # As a flat KITTI folder: calib's Tr is picked up; the x,y,z-only scan is refused by the 4-column
    # default with an error naming the file, not misread.
    kitti = KittiSequence(folder)
    np.testing.assert_array_equal(kitti.tr, tr)
    np.testing.assert_array_equal(kitti[0].points, frame.points)
    with pytest.raises(ValueError, match="000001_xyz.bin.*columns=4"):
        kitti[1]
    gt = np.loadtxt(folder / "T_0_1_velodyne_gicp_reference.txt")
    # The converted ground truth moves forward (LiDAR x) ~0.7 m between the frames.
    assert 0.5 < gt[0, 3] < 1.0


def test_bin_sizes_and_widths_are_checked(tmp_path):
    """A size that is not whole float32 points is refused (np.fromfile drops the tail); a scan read with the other
    width (xyzi as 3 columns, xyz as 4) is detected from the sweep order and named."""
    scan = ring_sweep()
    (tmp_path / "odd.bin").write_bytes(scan.tobytes() + b"\0\0")
    with pytest.raises(ValueError, match="odd.bin: 9602 bytes are not a multiple of 16"):
        read_bin(tmp_path / "odd.bin")
    scan.tofile(tmp_path / "xyzi.bin")
    with pytest.raises(ValueError, match="xyzi.bin looks like x, y, z, reflectance.*columns=4"):
        read_bin(tmp_path / "xyzi.bin", columns=3)
    np.testing.assert_array_equal(read_bin(tmp_path / "xyzi.bin")[0], scan[:, :3])
    np.ascontiguousarray(scan[:, :3]).tofile(tmp_path / "xyz.bin")  # 600 points: 7200 bytes divide by 16 too
    with pytest.raises(ValueError, match="xyz.bin looks like x, y, z only.*columns=3"):
        read_bin(tmp_path / "xyz.bin")
    np.testing.assert_array_equal(read_bin(tmp_path / "xyz.bin", columns=3)[0], scan[:, :3])
    noise = np.random.default_rng(0).normal(size=(600, 4)).astype(np.float32)  # no sweep order: read as asked
    noise.tofile(tmp_path / "noise.bin")
    for columns in (3, 4):
        assert read_bin(tmp_path / "noise.bin", columns)[0].shape == (600 * 4 // columns, 3)
    with pytest.raises(TypeError, match="columns"):
        read_bin(tmp_path / "xyz.bin", columns=3.0)


def test_pose_readers_refuse_folders_and_binary_files(tmp_path):
    """A folder or a binary file given as a pose or calibration file is a ValueError naming it."""
    from kdd_warp.evaluation.metrics import read_poses

    binary = tmp_path / "scan.bin"
    ring_sweep().tofile(binary)
    folder = tmp_path / "poses"
    folder.mkdir()
    for reader in (read_kitti_poses, read_tum_poses, read_poses, read_calib):
        with pytest.raises(ValueError, match="poses: is a folder"):
            reader(folder)
        with pytest.raises(ValueError, match="scan.bin: binary data, not a text"):
            reader(binary)
    (tmp_path / "seq").mkdir()
    ring_sweep().tofile(tmp_path / "seq" / "000000.bin")
    ring_sweep().tofile(tmp_path / "seq" / "poses.txt")
    with pytest.raises(ValueError, match="poses.txt: binary data"):
        open_sequence(tmp_path / "seq")
    with pytest.raises(ValueError, match="is a file; give a sequence folder"):
        open_sequence(binary)


def test_pose_and_time_files_name_the_bad_line(tmp_path):
    rng = np.random.default_rng(8)
    poses = _random_poses(rng, 3)
    write_kitti_poses(tmp_path / "k.txt", poses)
    lines = (tmp_path / "k.txt").read_text().splitlines()
    for bad, message in ((" ".join(["nan", *lines[1].split()[1:]]), "k.txt:2: NaN or inf"),
                         (lines[1].replace(lines[1].split()[0], "1,5", 1), "k.txt:2: not a number"),
                         (" ".join(lines[1].split()[:11]), "k.txt:2: KITTI poses have 12 numbers per line, got 11")):
        (tmp_path / "k.txt").write_text("\n".join([lines[0], bad, lines[2]]) + "\n")
        with pytest.raises(ValueError, match=message):
            read_kitti_poses(tmp_path / "k.txt")
    write_tum_poses(tmp_path / "t.txt", np.arange(3.0), poses)
    tum = (tmp_path / "t.txt").read_text().splitlines()  # a header comment, then 3 poses
    tum[2] = " ".join([*tum[2].split()[:4], "0", "0", "0", "0"])
    (tmp_path / "t.txt").write_text("\n".join(tum) + "\n")
    with pytest.raises(ValueError, match="t.txt:3: the quaternion is zero"):
        read_tum_poses(tmp_path / "t.txt")
    clouds = _write_scans(tmp_path / "seq", rng, 2)
    (tmp_path / "seq" / "times.txt").write_text("0.0\ninf\n")
    with pytest.raises(ValueError, match="times.txt:2: NaN or inf"):
        KittiSequence(tmp_path / "seq")
    assert len(clouds) == 2


def test_calib_must_hold_a_rigid_tr(tmp_path):
    (tmp_path / "calib.txt").write_text("Tr: " + " ".join(["0"] * 12) + "\n")
    with pytest.raises(ValueError, match="calib.txt:1: Tr is not a rigid transform"):
        read_calib(tmp_path / "calib.txt")
    mirror = TR.copy()
    mirror[:3, 0] *= -1
    (tmp_path / "calib.txt").write_text("P0: " + " ".join(["1"] * 12) + "\nTr: " + _kitti_line(mirror) + "\n")
    with pytest.raises(ValueError, match="calib.txt:2"):
        read_calib(tmp_path / "calib.txt")
    (tmp_path / "calib.txt").write_text("Tr: 1 0 0\n")
    with pytest.raises(ValueError, match="calib.txt:1: Tr has 12 numbers"):
        read_calib(tmp_path / "calib.txt")


def test_sequence_names_stay_inside_the_root(tmp_path):
    (tmp_path / "root" / "sequences" / "00").mkdir(parents=True)
    for name in ("../..", "..", "00/../..", "/etc", ""):
        with pytest.raises(ValueError, match="sequence must name a folder"):
            KittiSequence(tmp_path / "root", name)
    assert len(KittiSequence(tmp_path / "root", "00")) == 0


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".npy"])
def test_headers_declaring_more_points_than_allowed_or_present(tmp_path, suffix):
    """A 200-byte file whose header declares 2^31 points is refused before anything is allocated, with the limit; a
    count the file's bytes cannot hold is refused as truncated."""
    headers = {
        ".ply": "ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
                "property float z\nend_header\n",
        ".pcd": "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nPOINTS {n}\n"
                "DATA binary\n",
        ".npy": "\x93NUMPY\x01\x00v\x00{header}\n",  # a version 1.0 header of 118 bytes
    }
    for n, message in ((2**31, f"declares {2**31} points, more than the limit of {MAX_POINTS}"),
                       (1000, "declares 1000 points \\(12000 bytes\\) but only")):
        path = tmp_path / f"scan{suffix}"
        header = f"{{'descr': '<f4', 'fortran_order': False, 'shape': ({n}, 3), }}".ljust(117)
        path.write_bytes(headers[suffix].format(n=n, header=header).encode("latin1").ljust(200, b"\0"))
        with pytest.raises(ValueError, match=message):
            FolderSequence(tmp_path)[0]


def test_empty_and_odd_npy_files(tmp_path):
    (tmp_path / "a.npy").write_bytes(b"")
    with pytest.raises(ValueError, match="a.npy: not a .npy array file"):
        read_npy(tmp_path / "a.npy")
    np.save(tmp_path / "b.npy", np.array(["x", "y", "z"] * 3).reshape(3, 3))
    with pytest.raises(ValueError, match="b.npy: expected a numeric array"):
        read_npy(tmp_path / "b.npy")
    np.save(tmp_path / "c.npy", np.zeros((0, 3)))
    assert read_npy(tmp_path / "c.npy").shape == (0, 3)


@pytest.mark.data
def test_real_files_pass_the_header_checks(data_file):
    pytest.importorskip("open3d")
    from kdd_warp.datasets.io import read_open3d

    for path, n in (("small_gicp_pair/source.ply", 69792), ("pcl_room_scans/room_scan1.pcd", 112586),
                    ("match3d_pair/src.npy", 15953)):
        reader = read_npy if path.endswith(".npy") else read_open3d
        assert reader(data_file(path)).shape == (n, 3)
    with pytest.raises(ValueError, match="000000_xyzi.bin looks like x, y, z, reflectance"):
        read_bin(data_file("kitti00_pair/000000_xyzi.bin"), columns=3)
