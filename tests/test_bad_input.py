"""Every public op (``kdd_warp.__all__``) refuses bad input at its boundary with a clear error that names the
argument: ``TypeError`` for wrong types/dtypes (a bool or float where an int is expected, a string where a bool is),
``ValueError`` for shapes, NaN/inf, bad scalars, index overflow and asks for more memory than ``MEMORY_LIMIT`` (before
allocating); empty clouds give empty results."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import kdd_warp
from kdd_warp import (
    TCKDD,
    BatchOdometry,
    KDDOdometry,
    VoxelHashMap,
    estimate_normals,
    fpfh,
    grid_subsample,
    icp,
    icp_normal_equations,
    knn,
    kpconv,
    match_descriptors,
    radius_neighbors,
    ransac_register,
    register,
    select_keypoints,
)
from kdd_warp.datasets.io import write_map_ply
from kdd_warp.models.tckdd import FORMAT

G = torch.Generator().manual_seed(0)
PTS = torch.rand(40, 3, generator=G, dtype=torch.float64) * 2.0
ICP_MODE = kdd_warp.OdometryConfig(mode="icp")
NAN = PTS.clone()
NAN[3, 1] = float("nan")
INF = PTS.clone()
INF[5, 2] = float("inf")
NRM = torch.nn.functional.normalize(torch.rand(40, 3, generator=G, dtype=torch.float64), dim=1)
DESC = torch.rand(40, 8, generator=G)
SAL = torch.rand(40, generator=G)
CORR = torch.stack([torch.arange(40), torch.arange(40)], 1)
KP = torch.rand(5, 3, generator=G, dtype=torch.float64) * 0.1
NEIGHBORS = torch.randint(0, 41, (40, 6), generator=G)
FEATURES = torch.rand(40, 4, generator=G, dtype=torch.float64)
WEIGHTS = torch.rand(5, 4, 2, generator=G, dtype=torch.float64)
EYE = np.eye(4)


def _transform(change: dict) -> np.ndarray:
    """The identity with some entries changed."""
    T = np.eye(4)
    for (i, j), v in change.items():
        T[i, j] = v
    return T


def _kpconv(**kw):
    args = dict(q_points=PTS, s_points=PTS, neighbors=NEIGHBORS, features=FEATURES, kernel_points=KP,
                weights=WEIGHTS, sigma=0.1)
    return kpconv(**{**args, **kw})


# (id, call, exception, message fragment)
CASES = [
    # radius_neighbors / knn
    ("radius_neighbors-nan", lambda: radius_neighbors(NAN, PTS, 0.5, 8), ValueError, "queries contains NaN"),
    ("radius_neighbors-inf", lambda: radius_neighbors(PTS, INF, 0.5, 8), ValueError, "supports contains NaN or inf"),
    ("radius_neighbors-shape", lambda: radius_neighbors(PTS[:, :2], PTS, 0.5, 8), ValueError, "queries"),
    ("radius_neighbors-dtype", lambda: radius_neighbors(PTS.int(), PTS, 0.5, 8), TypeError, "queries"),
    ("radius_neighbors-numpy", lambda: radius_neighbors(PTS.numpy(), PTS, 0.5, 8), TypeError, "queries"),
    ("radius_neighbors-radius0", lambda: radius_neighbors(PTS, PTS, 0.0, 8), ValueError, "radius"),
    ("radius_neighbors-radius-neg", lambda: radius_neighbors(PTS, PTS, -1.0, 8), ValueError, "radius"),
    ("radius_neighbors-radius-nan", lambda: radius_neighbors(PTS, PTS, float("nan"), 8), ValueError, "radius"),
    ("radius_neighbors-radius-str", lambda: radius_neighbors(PTS, PTS, "0.5", 8), TypeError, "radius"),
    ("radius_neighbors-h-bool", lambda: radius_neighbors(PTS, PTS, 0.5, True), TypeError, "max_neighbors"),
    ("radius_neighbors-h-float", lambda: radius_neighbors(PTS, PTS, 0.5, 8.0), TypeError, "max_neighbors"),
    ("radius_neighbors-h-0", lambda: radius_neighbors(PTS, PTS, 0.5, 0), ValueError, "max_neighbors"),
    ("radius_neighbors-h-1e7", lambda: radius_neighbors(PTS, PTS, 0.5, 10**7), ValueError, "max_neighbors=10000000"),
    ("radius_neighbors-return-counts-str", lambda: radius_neighbors(PTS, PTS, 0.5, 8, return_counts="yes"), TypeError,
     "return_counts"),
    ("radius_neighbors-lengths-float-tensor",
     lambda: radius_neighbors(PTS, PTS, 0.5, 8, torch.tensor([20.0, 20.0]), torch.tensor([20, 20])), TypeError,
     "query_lengths"),
    ("radius_neighbors-lengths-float-list", lambda: radius_neighbors(PTS, PTS, 0.5, 8, [20.0, 20.0], [20, 20]),
     TypeError, "query_lengths"),
    ("radius_neighbors-lengths-str-list", lambda: radius_neighbors(PTS, PTS, 0.5, 8, [20, 20], ["20", "20"]),
     TypeError, "support_lengths"),
    ("radius_neighbors-lengths-str", lambda: radius_neighbors(PTS, PTS, 0.5, 8, "40", [40]), TypeError,
     "query_lengths"),
    ("radius_neighbors-lengths-sum", lambda: radius_neighbors(PTS, PTS, 0.5, 8, [20, 10], [20, 20]), ValueError,
     "query_lengths sums"),
    ("radius_neighbors-lengths-negative", lambda: radius_neighbors(PTS, PTS, 0.5, 8, [50, -10], [20, 20]),
     ValueError, "non-negative"),
    ("radius_neighbors-lengths-clouds", lambda: radius_neighbors(PTS, PTS, 0.5, 8, [40], [20, 20]), ValueError,
     "clouds"),
    ("knn-k-float", lambda: knn(PTS, PTS, 3.0), TypeError, "k must be an int"),
    ("knn-k-bool", lambda: knn(PTS, PTS, True), TypeError, "k must be an int"),
    ("knn-k-0", lambda: knn(PTS, PTS, 0), ValueError, "k"),
    ("knn-k-1e7", lambda: knn(PTS, PTS, 10**7), ValueError, "GiB"),
    ("knn-nan", lambda: knn(PTS, NAN, 3), ValueError, "supports"),
    ("knn-lengths-float", lambda: knn(PTS, PTS, 3, [40.0], [40]), TypeError, "query_lengths"),
    # grid_subsample
    ("grid_subsample-nan", lambda: grid_subsample(NAN, 0.5), ValueError, "points"),
    ("grid_subsample-voxel0", lambda: grid_subsample(PTS, 0.0), ValueError, "voxel_size"),
    ("grid_subsample-voxel-inf", lambda: grid_subsample(PTS, float("inf")), ValueError, "voxel_size"),
    ("grid_subsample-voxel-bool", lambda: grid_subsample(PTS, True), TypeError, "voxel_size"),
    ("grid_subsample-mode", lambda: grid_subsample(PTS, 0.5, mode="mean"), ValueError, "mode"),
    ("grid_subsample-lengths-float", lambda: grid_subsample(PTS, 0.5, [20.5, 19.5]), TypeError, "lengths"),
    ("grid_subsample-lengths-2d", lambda: grid_subsample(PTS, 0.5, torch.tensor([[40]])), ValueError, "lengths"),
    # kpconv: index overflow, dtypes, shapes
    ("kpconv-index-past-supports", lambda: _kpconv(neighbors=NEIGHBORS.clamp(max=39) + 2), ValueError, "neighbors"),
    ("kpconv-index-2**40", lambda: _kpconv(neighbors=torch.full((40, 6), 2**40)), ValueError, "neighbors"),
    ("kpconv-index-negative", lambda: _kpconv(neighbors=NEIGHBORS - 1), ValueError, "neighbors"),
    ("kpconv-index-int32", lambda: _kpconv(neighbors=NEIGHBORS.int()), TypeError, "neighbors"),
    ("kpconv-dtype-mix", lambda: _kpconv(features=FEATURES.float()), TypeError, "dtype"),
    ("kpconv-features-rows", lambda: _kpconv(features=FEATURES[:30]), ValueError, "features"),
    ("kpconv-features-nan", lambda: _kpconv(features=FEATURES / 0.0), ValueError, "features"),
    ("kpconv-weights-shape", lambda: _kpconv(weights=WEIGHTS[:4]), ValueError, "weights"),
    ("kpconv-sigma0", lambda: _kpconv(sigma=0.0), ValueError, "sigma"),
    ("kernel_points-k0", lambda: kdd_warp.kernel_points(0), ValueError, "k must be in"),
    ("kernel_points-k-huge", lambda: kdd_warp.kernel_points(10**6), ValueError, "k must be in"),
    ("kernel_points-k-str", lambda: kdd_warp.kernel_points("15"), TypeError, "k must be an int"),
    ("kernel_points-radius", lambda: kdd_warp.kernel_points(15, radius=-1.0), ValueError, "radius"),
    ("kpconv-normalize", lambda: _kpconv(normalize="all"), ValueError, "normalize"),
    # estimate_normals
    ("estimate_normals-viewpoint-str", lambda: estimate_normals(PTS, viewpoint="origin"), TypeError, "viewpoint"),
    ("estimate_normals-viewpoint-number", lambda: estimate_normals(PTS, viewpoint=0.0), TypeError, "viewpoint"),
    ("estimate_normals-viewpoint-str-entry", lambda: estimate_normals(PTS, viewpoint=(0, "1", 0)), TypeError,
     "viewpoint"),
    ("estimate_normals-viewpoint-bool-entry", lambda: estimate_normals(PTS, viewpoint=(0, True, 0)), TypeError,
     "viewpoint"),
    ("estimate_normals-viewpoint-len", lambda: estimate_normals(PTS, viewpoint=(0.0, 1.0)), ValueError, "viewpoint"),
    ("estimate_normals-viewpoint-nan", lambda: estimate_normals(PTS, viewpoint=(0.0, float("nan"), 0.0)),
     ValueError, "viewpoint"),
    ("estimate_normals-viewpoint-2d", lambda: estimate_normals(PTS, viewpoint=np.zeros((1, 3))), ValueError,
     "viewpoint"),
    ("estimate_normals-k-float", lambda: estimate_normals(PTS, k=10.0), TypeError, "k"),
    ("estimate_normals-k-1e7", lambda: estimate_normals(PTS, k=10**7), ValueError, "GiB"),
    ("estimate_normals-radius-neg", lambda: estimate_normals(PTS, radius=-0.1), ValueError, "radius"),
    ("estimate_normals-inf", lambda: estimate_normals(INF), ValueError, "points"),
    # fpfh
    ("fpfh-normals-rows", lambda: fpfh(PTS, NRM[:30], 0.5), ValueError, "normals"),
    ("fpfh-normals-nan", lambda: fpfh(PTS, NRM / 0.0, 0.5), ValueError, "normals"),
    ("fpfh-radius0", lambda: fpfh(PTS, NRM, 0.0), ValueError, "radius"),
    ("fpfh-max-neighbors-float", lambda: fpfh(PTS, NRM, 0.5, 10.0), TypeError, "max_neighbors"),
    ("fpfh-max-neighbors-1e8", lambda: fpfh(PTS, NRM, 0.5, 10**8), ValueError, "GiB"),
    # match_descriptors
    ("match-mutual-str", lambda: match_descriptors(DESC, DESC, mutual="no"), TypeError, "mutual"),
    ("match-mutual-int", lambda: match_descriptors(DESC, DESC, mutual=0), TypeError, "mutual"),
    ("match-metric", lambda: match_descriptors(DESC, DESC, metric="l1"), ValueError, "metric"),
    ("match-dims", lambda: match_descriptors(DESC, DESC[:, :4]), ValueError, "dimensions"),
    ("match-dtype-mix", lambda: match_descriptors(DESC, DESC.double()), TypeError, "dtype"),
    ("match-nan", lambda: match_descriptors(DESC / 0.0, DESC), ValueError, "desc_src"),
    ("match-max-distance", lambda: match_descriptors(DESC, DESC, max_distance=-1.0), ValueError, "max_distance"),
    # ransac_register
    ("ransac-edge-ratio-str", lambda: ransac_register(PTS, PTS, CORR, edge_length_ratio="0.8"), TypeError,
     "edge_length_ratio"),
    ("ransac-edge-ratio-bool", lambda: ransac_register(PTS, PTS, CORR, edge_length_ratio=True), TypeError,
     "edge_length_ratio"),
    ("ransac-edge-ratio-range", lambda: ransac_register(PTS, PTS, CORR, edge_length_ratio=1.5), ValueError,
     "edge_length_ratio"),
    ("ransac-edge-ratio-nan", lambda: ransac_register(PTS, PTS, CORR, edge_length_ratio=float("nan")), ValueError,
     "edge_length_ratio"),
    ("ransac-hypotheses-715M", lambda: ransac_register(PTS, PTS, CORR, n_hypotheses=715_000_000), ValueError,
     "n_hypotheses=715000000"),
    ("ransac-hypotheses-bool", lambda: ransac_register(PTS, PTS, CORR, n_hypotheses=True), TypeError,
     "n_hypotheses"),
    ("ransac-sample-size-float", lambda: ransac_register(PTS, PTS, CORR, sample_size=3.0), TypeError, "sample_size"),
    ("ransac-refine-float", lambda: ransac_register(PTS, PTS, CORR, refine_iterations=1.5), TypeError,
     "refine_iterations"),
    ("ransac-corr-overflow", lambda: ransac_register(PTS, PTS[:10], CORR), ValueError, "correspondences[:, 1]"),
    ("ransac-corr-2**40", lambda: ransac_register(PTS, PTS, CORR + 2**40), ValueError, "correspondences[:, 0]"),
    ("ransac-corr-float", lambda: ransac_register(PTS, PTS, CORR.float()), TypeError, "correspondences"),
    # icp_normal_equations / icp: rigid transforms
    ("normal-equations-bottom-row", lambda: icp_normal_equations(PTS, PTS, _transform({(3, 3): 2.0}), 0.1),
     ValueError, "bottom row"),
    ("normal-equations-bottom-row-offset", lambda: icp_normal_equations(PTS, PTS, _transform({(3, 0): 1.0}), 0.1),
     ValueError, "bottom row"),
    ("normal-equations-not-rotation", lambda: icp_normal_equations(PTS, PTS, _transform({(0, 0): 1.1}), 0.1),
     ValueError, "rotation"),
    ("normal-equations-reflection", lambda: icp_normal_equations(PTS, PTS, _transform({(2, 2): -1.0}), 0.1),
     ValueError, "rotation"),
    ("normal-equations-nan", lambda: icp_normal_equations(PTS, PTS, _transform({(0, 3): np.nan}), 0.1),
     ValueError, "NaN"),
    ("normal-equations-shape", lambda: icp_normal_equations(PTS, PTS, np.eye(3), 0.1), ValueError, "(4, 4)"),
    ("normal-equations-str", lambda: icp_normal_equations(PTS, PTS, np.eye(4).astype(str), 0.1), TypeError,
     "transform"),
    ("normal-equations-bool", lambda: icp_normal_equations(PTS, PTS, np.eye(4, dtype=bool), 0.1), TypeError,
     "transform"),
    ("normal-equations-normals-list", lambda: icp_normal_equations(PTS, PTS, EYE, 0.1, NRM.tolist()), TypeError,
     "tgt_normals"),
    ("normal-equations-rows", lambda: icp_normal_equations(PTS, PTS[:30], EYE, 0.1), ValueError, "rows"),
    ("normal-equations-kernel", lambda: icp_normal_equations(PTS, PTS, EYE, 0.0), ValueError, "kernel_scale"),
    ("icp-init-bottom-row", lambda: icp(PTS, PTS, init=_transform({(3, 1): 0.5})), ValueError, "bottom row"),
    ("icp-max-iterations-bool", lambda: icp(PTS, PTS, max_iterations=True), TypeError, "max_iterations"),
    ("icp-max-iterations-float", lambda: icp(PTS, PTS, max_iterations=10.0), TypeError, "max_iterations"),
    ("icp-tolerance-inf", lambda: icp(PTS, PTS, tolerance=float("inf")), ValueError, "tolerance"),
    ("icp-distance-neg", lambda: icp(PTS, PTS, max_correspondence_distance=-1.0), ValueError,
     "max_correspondence_distance"),
    ("icp-normals-float", lambda: icp(PTS, PTS, target_normals=1.5), TypeError, "target_normals"),
    ("icp-normals-rows", lambda: icp(PTS, PTS, target_normals=NRM[:10]), ValueError, "target_normals"),
    # register
    ("register-mutual-str", lambda: register(PTS, PTS, mutual="no"), TypeError, "mutual"),
    ("register-refine-str", lambda: register(PTS, PTS, refine="yes"), TypeError, "refine"),
    ("register-hypotheses-715M", lambda: register(PTS, PTS, n_hypotheses=715_000_000), ValueError, "GiB"),
    ("register-hypotheses-float", lambda: register(PTS, PTS, n_hypotheses=1e5), TypeError, "n_hypotheses"),
    ("register-seed-float", lambda: register(PTS, PTS, seed=0.5), TypeError, "seed"),
    ("register-device-foo", lambda: register(PTS.numpy(), PTS.numpy(), device="foo"), ValueError, "device"),
    ("register-device-int", lambda: register(PTS.numpy(), PTS.numpy(), device=0), TypeError, "device"),
    ("register-descriptor", lambda: register(PTS, PTS, descriptor="shot"), ValueError, "descriptor"),
    ("register-voxel0", lambda: register(PTS, PTS, voxel_size=0.0), ValueError, "voxel_size"),
    ("register-list", lambda: register(PTS.tolist(), PTS), TypeError, "source"),
    ("register-int-array", lambda: register(PTS.numpy().astype(int), PTS), TypeError, "source"),
    ("register-nan", lambda: register(PTS, NAN), ValueError, "target"),
    ("register-weights-missing", lambda: register(PTS, PTS, weights="/no/such.pt"), FileNotFoundError,
     "/no/such.pt"),
    ("register-weights-missing-tckdd", lambda: register(PTS, PTS, "tckdd", weights="/no/such.pt"),
     FileNotFoundError, "/no/such.pt"),
    ("register-weights-type", lambda: register(PTS, PTS, weights=3), TypeError, "weights"),
    # select_keypoints
    ("keypoints-n-float", lambda: select_keypoints(PTS, SAL.double(), 5.0), TypeError, "n must be an int"),
    ("keypoints-n-bool", lambda: select_keypoints(PTS, SAL.double(), True), TypeError, "n must be an int"),
    ("keypoints-n-str", lambda: select_keypoints(PTS, SAL.double(), "5"), TypeError, "n must be an int"),
    ("keypoints-n-negative", lambda: select_keypoints(PTS, SAL.double(), -1), ValueError, "n must be >= 0"),
    ("keypoints-seed-float", lambda: select_keypoints(PTS, SAL, 5, "prob", seed=1.0), TypeError, "seed"),
    ("keypoints-seed-negative", lambda: select_keypoints(PTS, SAL, 5, "prob", seed=-1), ValueError, "seed"),
    ("keypoints-saliency-nan", lambda: select_keypoints(PTS, SAL / 0.0, 5), ValueError, "saliency"),
    ("keypoints-saliency-rows", lambda: select_keypoints(PTS, SAL[:5], 5), ValueError, "saliency"),
    ("keypoints-nms-radius", lambda: select_keypoints(PTS, SAL, 5, "nms"), ValueError, "nms_radius"),
    ("keypoints-nms-radius-str-unused", lambda: select_keypoints(PTS, SAL, 5, nms_radius="0.5"), TypeError,
     "nms_radius"),
    ("keypoints-nms-radius-0", lambda: select_keypoints(PTS, SAL, 5, "nms", nms_radius=0.0), ValueError,
     "nms_radius"),
    # TCKDD
    ("tckdd-rotations-float", lambda: TCKDD(width=0.0625, rotations=2.0), TypeError, "rotations"),
    ("tckdd-rotations-bool", lambda: TCKDD(width=0.0625, rotations=True), TypeError, "rotations"),
    ("tckdd-rotations-0", lambda: TCKDD(width=0.0625, rotations=0), ValueError, "rotations"),
    ("tckdd-width-str", lambda: TCKDD(width="1"), TypeError, "width"),
    ("tckdd-width-41GB", lambda: TCKDD(width=21.5), ValueError, "GiB"),
    ("tckdd-descriptor-dim-1e9", lambda: TCKDD(descriptor_dim=10**9), ValueError, "GiB"),
    ("tckdd-descriptor-dim-float", lambda: TCKDD(descriptor_dim=32.0), TypeError, "descriptor_dim"),
    ("tckdd-kernel-size-1e5", lambda: TCKDD(kernel_size=100_000), ValueError, "kernel_size"),
    ("tckdd-preset", lambda: TCKDD("nuscenes"), ValueError, "preset"),
    ("tckdd-load-map-location", lambda: TCKDD.load("/no/such.pt", map_location="foo"), ValueError, "map_location"),
    ("tckdd-load-path-int", lambda: TCKDD.load(3), TypeError, "path"),
    ("tckdd-forward-lengths-float", lambda: TCKDD(width=0.0625)(PTS, [20.0, 20.0]), TypeError, "lengths"),
    ("tckdd-forward-lengths-str", lambda: TCKDD(width=0.0625)(PTS, ["40"]), TypeError, "lengths"),
    ("tckdd-forward-nan", lambda: TCKDD(width=0.0625)(NAN), ValueError, "points"),
    # VoxelHashMap
    ("voxel-map-points-1e6", lambda: VoxelHashMap(max_points_per_voxel=10**6), ValueError, "max_points_per_voxel"),
    ("voxel-map-points-float", lambda: VoxelHashMap(max_points_per_voxel=20.0), TypeError, "max_points_per_voxel"),
    ("voxel-map-capacity-2**40", lambda: VoxelHashMap(initial_capacity=2**40), ValueError, "GiB"),
    ("voxel-map-capacity-float", lambda: VoxelHashMap(initial_capacity=4096.0), TypeError, "initial_capacity"),
    ("voxel-map-surfel-bool", lambda: VoxelHashMap(surfel_min_points=True), TypeError, "surfel_min_points"),
    ("voxel-map-distance-neg", lambda: VoxelHashMap(min_point_distance=-1.0), ValueError, "min_point_distance"),
    ("voxel-map-uncertainty-nan", lambda: VoxelHashMap(point_max_uncertainty=float("nan")), ValueError,
     "point_max_uncertainty"),
    ("voxel-map-uncertainty-str", lambda: VoxelHashMap(voxel_max_uncertainty="1"), TypeError,
     "voxel_max_uncertainty"),
    ("voxel-map-device-foo", lambda: VoxelHashMap(device="foo"), ValueError, "device"),
    ("voxel-map-insert-nan", lambda: VoxelHashMap().insert(NAN), ValueError, "points"),
    ("voxel-map-insert-uncertainty-rows", lambda: VoxelHashMap().insert(PTS, SAL[:5].double()), ValueError,
     "uncertainty"),
    ("voxel-map-update-pose-row", lambda: VoxelHashMap().update(PTS, _transform({(3, 0): 1.0})), ValueError,
     "bottom row"),
    ("voxel-map-update-pose-scalar", lambda: VoxelHashMap().update(PTS, np.float32(1.0)), ValueError, "pose"),
    ("voxel-map-update-points-list", lambda: VoxelHashMap().update(PTS.tolist(), EYE), TypeError, "points"),
    ("voxel-map-update-points-numpy", lambda: VoxelHashMap().update(PTS.numpy(), EYE), TypeError, "points"),
    ("voxel-map-update-points-shape", lambda: VoxelHashMap().update(torch.zeros(5, 7), EYE), ValueError, "points"),
    ("map-ply-fd", lambda: write_map_ply(1, *3 * (np.zeros((0, 3)),)), TypeError, "path"),
    ("map-ply-bool", lambda: write_map_ply(True, *3 * (np.zeros((0, 3)),)), TypeError, "path"),
    # KDDOdometry
    ("odometry-device-foo", lambda: KDDOdometry(device="foo"), ValueError, "device"),
    ("odometry-config", lambda: KDDOdometry(config={"voxel_size": 1.0}), TypeError, "config"),
    ("odometry-points-nan", lambda: KDDOdometry().register_frame(NAN), ValueError, "points"),
    ("odometry-points-list", lambda: KDDOdometry().register_frame(PTS.tolist()), TypeError, "points"),
    ("odometry-timestamps-rows", lambda: KDDOdometry().register_frame(PTS, torch.zeros(3)), ValueError,
     "timestamps"),
    # BatchOdometry
    ("batchodometry-n-drives", lambda: BatchOdometry(ICP_MODE, 0), ValueError, "n_drives"),
    ("batchodometry-config", lambda: BatchOdometry({"voxel_size": 1.0}, 2), TypeError, "config"),
    ("batchodometry-sweep-count", lambda: BatchOdometry(ICP_MODE, 2).register_frames([PTS]), ValueError,
     "points has 1 sweeps for 2 drives"),
    ("batchodometry-sweep-shape", lambda: BatchOdometry(ICP_MODE, 2).register_frames([PTS, PTS[:, :2]]), ValueError,
     "points[1]"),
    ("batchodometry-timestamps-rows",
     lambda: BatchOdometry(ICP_MODE, 2).register_frames([PTS, PTS], [None, torch.zeros(3)]), ValueError,
     "timestamps[1]"),
]
if not torch.cuda.is_available():
    CASES += [
        ("register-device-cuda-unavailable", lambda: register(PTS.numpy(), PTS.numpy(), device="cuda"), ValueError,
         "CUDA is not available"),
        ("voxel-map-device-cuda-unavailable", lambda: VoxelHashMap(device="cuda"), ValueError, "CUDA"),
    ]


@pytest.mark.parametrize(("call", "error", "match"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_refused(call, error, match):
    with pytest.raises(error) as info:
        call()
    assert match in str(info.value), str(info.value)


def test_every_export_is_covered():
    """Each public name has at least one bad-input case above (a new export needs its own)."""
    covered = " ".join(c[0] for c in CASES).replace("-", "_").lower()
    aliases = {"match_descriptors": "match", "ransac_register": "ransac", "icp_normal_equations": "normal_equations",
               "select_keypoints": "keypoints", "voxelhashmap": "voxel_map", "kddodometry": "odometry",
               "odometryconfig": None, "registrationresult": None}  # the config's checks are tested in test_odometry
    for name in kdd_warp.__all__:
        key = aliases.get(name.lower(), name.lower())
        if name != "__version__" and key is not None:
            assert key in covered, name


def test_memory_limit_is_stated_before_allocating():
    """The message gives the size asked for and the limit; nothing near that size was allocated."""
    with pytest.raises(ValueError) as info:
        radius_neighbors(PTS, PTS, 0.5, 10**7)
    message = str(info.value)
    assert "[40, 10000000] neighbour table would take 4.47 GiB" in message and "limit of 2 GiB" in message
    with pytest.raises(ValueError, match=r"max_points_per_voxel must be in \[1, 1024\]"):
        VoxelHashMap(max_points_per_voxel=10**6)
    with pytest.raises(ValueError, match="its parameters would take 4"):
        TCKDD(width=21.5)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_mixed_devices_are_refused():
    gpu = PTS.cuda()
    with pytest.raises(ValueError, match="device"):
        radius_neighbors(gpu, PTS, 0.5, 8)
    with pytest.raises(ValueError, match="device"):
        knn(gpu, PTS, 3)
    with pytest.raises(ValueError, match="device"):
        fpfh(gpu, NRM, 0.5)
    with pytest.raises(ValueError, match="device"):
        match_descriptors(DESC.cuda(), DESC)
    with pytest.raises(ValueError, match="device"):
        ransac_register(gpu, PTS, CORR)
    with pytest.raises(ValueError, match="device"):
        icp(gpu, PTS)
    with pytest.raises(ValueError, match="device"):
        select_keypoints(gpu, SAL, 5)
    with pytest.raises(ValueError, match="lengths"):
        grid_subsample(gpu, 0.5, torch.tensor([40]))
    with pytest.raises(ValueError, match="device"):
        _kpconv(neighbors=NEIGHBORS.cuda())
    with pytest.raises(ValueError, match="the model is on cpu"):
        TCKDD(width=0.0625)(gpu)
    with pytest.raises(ValueError, match="map is on cpu"):
        VoxelHashMap().insert(gpu)


def test_checkpoint_errors_name_the_file(tmp_path):
    """A missing checkpoint is FileNotFoundError; a file that is not one (text, empty, another torch file, a config
    asking for 41 GB, weights that do not fit the config) is ValueError naming it, before the model is built."""
    with pytest.raises(FileNotFoundError, match="/no/such.pt"):
        TCKDD.load("/no/such.pt")
    text, empty, other, huge, mismatched = (tmp_path / n for n in ("text.pt", "empty.pt", "other.pt", "huge.pt",
                                                                    "mismatched.pt"))
    text.write_text("not a checkpoint\n")
    empty.write_bytes(b"")
    torch.save({"weights": torch.zeros(3)}, other)
    config = {"preset": "kitti", "width": 21.5, "descriptor_dim": 32, "kernel_size": 15, "seed": 0, "rotations": 1}
    torch.save({"format": FORMAT, "config": config, "state_dict": {}}, huge)
    torch.save({"format": FORMAT, "config": {**config, "width": 0.0625}, "state_dict": {"x": torch.zeros(1)}},
               mismatched)
    for path, fragment in ((text, "not a TCKDD checkpoint"), (empty, "not a TCKDD checkpoint"),
                           (other, "not a TCKDD file"), (huge, "GiB"), (mismatched, "invalid TCKDD checkpoint")):
        with pytest.raises(ValueError) as info:
            TCKDD.load(path)
        assert str(path) in str(info.value) and fragment in str(info.value), str(info.value)
    with pytest.raises(ValueError, match="text.pt"):  # register never falls back to FPFH silently
        register(PTS, PTS, weights=text, n_hypotheses=100)


EMPTY = torch.zeros((0, 3), dtype=torch.float64)


@pytest.mark.parametrize("op", [
    "radius_neighbors", "knn", "grid_subsample", "estimate_normals", "fpfh", "match_descriptors", "ransac_register",
    "icp", "icp_normal_equations", "select_keypoints", "register", "kpconv"])
def test_empty_clouds_give_empty_results(op):
    if op == "radius_neighbors":
        assert radius_neighbors(EMPTY, PTS, 0.5, 8).shape == (0, 8)
        assert (radius_neighbors(PTS, EMPTY, 0.5, 8) == 0).all()  # padded with N = 0
    elif op == "knn":
        idx, d = knn(EMPTY, PTS, 3)
        assert idx.shape == d.shape == (0, 3)
        idx, d = knn(PTS, EMPTY, 3)
        assert (idx == 0).all() and torch.isinf(d).all()
    elif op == "grid_subsample":
        sub, lengths, inverse = grid_subsample(EMPTY, 0.5)
        assert sub.shape == (0, 3) and lengths.tolist() == [0] and inverse.shape == (0,)
    elif op == "estimate_normals":
        assert estimate_normals(EMPTY).normals.shape == (0, 3)
    elif op == "fpfh":
        assert fpfh(EMPTY, EMPTY, 0.5).shape == (0, 33)
    elif op == "match_descriptors":
        assert match_descriptors(DESC[:0], DESC).shape == (0, 2)
    elif op == "ransac_register":
        result = ransac_register(PTS, PTS, CORR[:0])
        assert not result.converged and np.array_equal(result.transformation, np.eye(4))
    elif op == "icp":
        result = icp(EMPTY, PTS)
        assert not result.converged and np.array_equal(result.transformation, np.eye(4))
    elif op == "icp_normal_equations":
        H, g, chi2 = icp_normal_equations(EMPTY, EMPTY, EYE, 0.1)
        assert not H.any() and not g.any() and float(chi2) == 0.0
    elif op == "select_keypoints":
        assert select_keypoints(EMPTY, torch.zeros(0, dtype=torch.float64), 5, "nms", nms_radius=0.5).numel() == 0
    elif op == "register":
        assert not register(EMPTY, PTS).converged
    elif op == "kpconv":
        out = _kpconv(q_points=EMPTY, neighbors=NEIGHBORS[:0])
        assert out.shape == (0, 2)

