"""Where the odometry parity case (tests/parity.py) leaves the CPU's poses on another device.

    python bench/gpu/parity_probe.py DEVICE OUT.npz [CPU.npz]

Runs the case on DEVICE, saving each frame's pose, record flags and map size, frame 0 ray-cast on DEVICE and, for
the first bootstrap scan-to-scan registration (frame 1), its inputs (source, target, target normals, guess) and
its motion. Given the CPU's capture, it also re-runs that registration on DEVICE from the CPU's exact inputs
(``replay0/motion``): a motion that then agrees puts the difference upstream (preprocessing,
normals), one that does not puts it inside ICP.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from parity import ODOMETRY_AZIMUTH, odometry_case  # noqa: E402

from kdd_warp.odometry import bootstrap  # noqa: E402
from kdd_warp.odometry.pipeline import KDDOdometry  # noqa: E402


def main(device: str, out: str, cpu: str | None = None) -> None:
    saved: dict[str, np.ndarray] = {}
    calls = [0]
    scan_to_scan = bootstrap.Bootstrap._scan_to_scan

    def spy(self, frame, target, guess):
        k = calls[0]
        calls[0] += 1
        motion, stats = scan_to_scan(self, frame, target, guess)
        if k > 0:  # the first registration (frame 1) is where the poses part
            return motion, stats
        saved.update({f"s2s{k}/source": frame.cpu().numpy(), f"s2s{k}/target": target.cpu().numpy(),
                      f"s2s{k}/normals": bootstrap.normals_within(target, self.voxel_size,
                                                                  bootstrap.NORMAL_NEIGHBORS).cpu().numpy(),
                      f"s2s{k}/guess": guess, f"s2s{k}/stats": np.array(stats, dtype=np.int64),
                      f"s2s{k}/motion": np.full((4, 4), np.nan) if motion is None else motion})
        return motion, stats

    register_frame = KDDOdometry.register_frame

    def record(self, points, *args, **kwargs):
        pose = register_frame(self, points, *args, **kwargs)
        i = len(self.poses) - 1
        r = self.frames[-1]
        saved[f"frame{i}/pose"] = pose
        saved[f"frame{i}/flags"] = np.array([r.lost, r.unexplained, r.degenerate, r.iterations, r.inliers])
        saved[f"frame{i}/map_points"] = np.array(self.map.num_points)
        return pose

    from kdd_warp.datasets.synthetic import SyntheticScene, simulate_scan

    scene = SyntheticScene(seed=4, n_frames=1, speed=8.0)  # frame 0 of the case, ray-cast on DEVICE, unpacked
    saved["raycast0"] = simulate_scan(scene, scene.trajectory.poses(scene.frame_time(np.arange(1)))[0], None,
                                      ODOMETRY_AZIMUTH, 0.0, seed=0, device=device).points
    bootstrap.Bootstrap._scan_to_scan, KDDOdometry.register_frame = spy, record
    odometry_case(device)
    bootstrap.Bootstrap._scan_to_scan, KDDOdometry.register_frame = scan_to_scan, register_frame
    if cpu:
        from kdd_warp.odometry.config import OdometryConfig
        from kdd_warp.ops.icp import icp

        c = OdometryConfig(mode="icp")
        v = c.map.voxel_size
        with np.load(cpu) as ref:
            a, b = saved["raycast0"], ref["raycast0"]
            print(f"ray cast of frame 0: {len(a)} points vs the CPU's {len(b)}; largest coordinate difference "
                  f"{np.abs(a - b).max() if a.shape == b.shape else float('nan'):.3g} m")
            frames = sorted(k for k in ref.files if k.endswith("/pose"))
            print("pose difference per frame (m):", [f"{np.abs(saved[k] - ref[k]).max():.2g}" for k in frames])
            print("flags (lost, unexplained, degenerate, iterations, inliers) here / CPU:",
                  [(saved[k.replace("pose", "flags")].tolist(), ref[k.replace("pose", "flags")].tolist())
                   for k in frames])
            t = {c: torch.from_numpy(ref[f"s2s0/{c}"]).to(device) for c in ("source", "target", "normals")}
            result = icp(t["source"], t["target"], ref["s2s0/guess"], v, v / 3.0, c.icp.max_iterations,
                         c.icp.tolerance, t["normals"])
            saved["replay0/motion"] = result.transformation
            print(f"s2s0: replayed motion vs CPU {np.abs(result.transformation - ref['s2s0/motion']).max():.2e}")
    np.savez_compressed(out, **saved)
    print(f"{out}: {calls[0]} scan-to-scan registrations, {len(saved)} arrays")


if __name__ == "__main__":
    main(*sys.argv[1:])
