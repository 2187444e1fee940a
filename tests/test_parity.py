"""Every device reproduces the CPU outputs stored in tests/fixtures/parity.npz (see tests/parity.py)."""

from __future__ import annotations

import numpy as np
import pytest
from neighbor_reference import assert_neighbors_match
from parity import CASES, FIXTURE, _scan

# Float tolerances, relative to max(1, |largest stored value|). A float32 kernel may round each operation by an
# ulp (1.2e-7) differently on another device (CUDA contracts a·b + c into one FMA; atomics add in another order):
# an output that is a short chain of such operations agrees to ~1e-6, sums of H·K terms (KPConv) to ~1e-5; the
# tolerances below keep a factor of ~10 over that. float64 reductions (the ICP systems) differ only by their
# order (~1e-15); 1e-6 allows a pair within float32 rounding of the distance bound to flip.
TOLERANCES = {
    "knn/dist": 1e-5,
    "subsample/barycenter_points": 1e-5,
    "kpconv/out": 1e-4,
    "kpconv/dfeat": 1e-4,
    "kpconv/dw": 1e-4,
    "normals_fpfh/normals": 1e-4,
    "normals_fpfh/curvature": 1e-4,
    "normals_fpfh/fpfh": 1e-3,
    "ransac/transformation": 1e-4,
    "icp/H": 1e-6,
    "icp/g": 1e-6,
    "icp/chi2": 1e-6,
    "icp_run/transformation": 1e-6,
}


@pytest.fixture(scope="module")
def stored():
    with np.load(FIXTURE) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.parametrize("name", CASES)
def test_device_matches_stored_cpu_outputs(name, device, stored):
    got = CASES[name](device)
    assert {f"{name}/{k}" for k in got} == {k for k in stored if k.startswith(f"{name}/")}
    scan = _scan()
    for key, value in got.items():
        ref = stored[f"{name}/{key}"]
        full = f"{name}/{key}"
        if full in ("radius/idx", "knn/idx"):
            queries = scan if name == "radius" else scan[::4]
            ref_dist = np.linalg.norm(scan[np.minimum(ref, len(scan) - 1)] - queries[:, None], axis=2)
            ref_dist = np.where(ref < len(scan), ref_dist, np.inf)
            assert_neighbors_match(value, ref, ref_dist, queries, scan, 0.6 if name == "radius" else None)
        elif full == "icp_run/iterations":
            assert abs(int(value) - int(ref)) <= 1
        elif full == "ransac/n_inliers":
            assert abs(int(value) - int(ref)) <= max(2, int(ref) // 100)
        elif full == "odometry/poses":
            # The odometry amplifies rounding: moving every input coordinate by one float32 ulp moves its poses by
            # up to the sensitivity that tests/parity.py measured on the CPU and stored (2.6 cm when written: a
            # pair, voxel or RANSAC inlier decision flips and ICP settles elsewhere along the weakly constrained
            # street). Another device's rounding is such a perturbation, no larger: the poses agree within it. The
            # CPU, deterministic, reproduces them exactly (rewrite the fixture when a change moves them).
            sensitivity = 0.0 if device == "cpu" else float(stored["inputs/odometry_sensitivity"])
            np.testing.assert_allclose(value, ref, rtol=0, atol=sensitivity)
        elif full in TOLERANCES:
            scale = max(1.0, float(np.abs(ref).max(initial=0)))
            np.testing.assert_allclose(value, ref, rtol=TOLERANCES[full], atol=TOLERANCES[full] * scale)
        else:
            np.testing.assert_array_equal(value, ref)
