"""ransac_register and the linalg wp.func helpers against float64 numpy/scipy references."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp
from kdd_warp.kernels import linalg
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from kdd_warp import _warp, ransac_register
from kdd_warp.ops import ransac as ops_ransac


@wp.kernel
def _linalg_probe(
    vectors: wp.array(dtype=wp.vec3d),
    others: wp.array(dtype=wp.vec3d),
    matrices: wp.array(dtype=wp.mat33d),
    skews: wp.array(dtype=wp.vec3d),
    so3: wp.array(dtype=wp.mat33d),
    se3_r: wp.array(dtype=wp.mat33d),
    se3_t: wp.array(dtype=wp.vec3d),
    kabsch: wp.array(dtype=wp.mat33d),
    sigmas: wp.array(dtype=wp.vec3d),
    kabsch32: wp.array(dtype=wp.mat33f),
):
    i = wp.tid()
    skews[i] = linalg.skew(vectors[i]) * others[i]
    so3[i] = linalg.so3_exp(vectors[i])
    R, t = linalg.se3_exp(others[i], vectors[i])
    se3_r[i] = R
    se3_t[i] = t
    kabsch[i] = linalg.kabsch_rotation(matrices[i])
    sigmas[i] = linalg.kabsch_singular_values(matrices[i])
    kabsch32[i] = linalg.kabsch_rotation(wp.mat33f(matrices[i]))


def _kabsch_reference(H: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T


def _hat(rho: np.ndarray, phi: np.ndarray) -> np.ndarray:
    X = np.zeros((4, 4))
    X[:3, :3] = [[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]]
    X[:3, 3] = rho
    return X


def test_linalg_helpers_match_references():
    rng = np.random.default_rng(0)
    n = 64
    vec = rng.normal(size=(n, 3))
    vec[0] = 0.0
    vec[1] = [1e-7, -2e-7, 3e-8]  # Taylor branch
    vec[2] = [0.0, 0.0, np.pi - 1e-6]  # near π
    vec[3] = [5e-5, 0.0, 0.0]  # just below the series threshold
    other = rng.normal(size=(n, 3))
    mats = rng.normal(size=(n, 3, 3))
    mats[4] = np.diag([3.0, 2.0, -1.0])  # needs the reflection fix
    mats[5] = np.outer([1.0, 2.0, 3.0], [0.5, -1.0, 2.0])  # rank 1
    p = rng.normal(size=(3, 3))
    mats[6] = (p - p.mean(0)).T @ (p - p.mean(0))  # rank 2 (three points)
    _warp.init()
    outs = [wp.zeros(n, dtype=d) for d in (wp.vec3d, wp.mat33d, wp.mat33d, wp.vec3d, wp.mat33d, wp.vec3d, wp.mat33f)]
    wp.launch(_linalg_probe, n, device="cpu", inputs=[
        wp.array(vec, dtype=wp.vec3d), wp.array(other, dtype=wp.vec3d), wp.array(mats, dtype=wp.mat33d), *outs])
    skews, so3, se3_r, se3_t, kabsch, sigmas, kabsch32 = (o.numpy() for o in outs)
    np.testing.assert_allclose(skews, np.cross(vec, other), atol=1e-12)
    np.testing.assert_allclose(so3, Rotation.from_rotvec(vec).as_matrix(), atol=1e-12)
    for i in range(n):
        ref = expm(_hat(other[i], vec[i]))
        np.testing.assert_allclose(se3_r[i], ref[:3, :3], atol=1e-11)
        np.testing.assert_allclose(se3_t[i], ref[:3, 3], atol=1e-10)
    for i in [*range(4, n)]:
        if i == 5:  # rank 1: the rotation is not unique, only check it is one
            assert np.isclose(np.linalg.det(kabsch[i]), 1.0)
            continue
        np.testing.assert_allclose(kabsch[i], _kabsch_reference(mats[i]), atol=1e-9)
        np.testing.assert_allclose(kabsch32[i], _kabsch_reference(mats[i].astype(np.float32)), atol=1e-5)
        np.testing.assert_allclose(sigmas[i], np.linalg.svd(mats[i], compute_uv=False), atol=1e-10)
    assert np.allclose(np.linalg.det(kabsch), 1.0)


@wp.kernel
def _svd_probe(matrices: wp.array(dtype=wp.mat33d), us: wp.array(dtype=wp.mat33d), sigmas: wp.array(dtype=wp.vec3d),
               vs: wp.array(dtype=wp.mat33d)):
    i = wp.tid()
    U = wp.mat33d()
    sigma = wp.vec3d()
    V = wp.mat33d()
    wp.svd3(matrices[i], U, sigma, V)
    us[i] = U
    sigmas[i] = sigma
    vs[i] = V


def test_svd3_convention_that_kabsch_relies_on():
    """``kabsch_rotation`` is ``V Uᵀ`` with no reflection branch: Warp's ``svd3`` returns proper rotations ``U, V``
    and puts the sign of ``det H`` on the smallest singular value, so ``V Uᵀ`` is already Umeyama's
    ``V diag(1, 1, sign det H) Uᵀ``. Checked on random, reflecting (``det H < 0``) and near rank-2 matrices."""
    rng = np.random.default_rng(5)
    mats = rng.normal(size=(4000, 3, 3))
    mats[1000:3000, :, 2] *= -1.0
    mats[2000:] *= np.array([1.0, 1.0, 1e-4])[:, None]
    _warp.init()
    outs = [wp.zeros(len(mats), dtype=d) for d in (wp.mat33d, wp.vec3d, wp.mat33d)]
    wp.launch(_svd_probe, len(mats), device="cpu", inputs=[wp.array(mats, dtype=wp.mat33d), *outs])
    U, sigma, V = (o.numpy() for o in outs)
    np.testing.assert_allclose(U @ (sigma[:, :, None] * V.transpose(0, 2, 1)), mats, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(U), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(V), 1.0, atol=1e-12)
    assert (sigma[:, :2] >= 0).all() and (np.abs(sigma[:, :2]) >= np.abs(sigma[:, 1:])).all()
    np.testing.assert_array_equal(np.sign(sigma[:, 2]), np.sign(np.linalg.det(mats)))


def _reflecting_sets(seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Point pairs whose unconstrained least-squares optimum is a reflection: a mirror image, then noisy
    near-planar sets (the noise across the plane decides the sign)."""
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(50, 3))
    R = Rotation.random(random_state=seed).as_matrix()
    sets = [(src, (src * [1.0, 1.0, -1.0]) @ R.T + 2.0)]
    for _ in range(6):
        flat = np.column_stack([rng.uniform(-5, 5, (40, 2)), np.zeros(40)])
        sets.append((flat + rng.normal(0, 0.05, flat.shape), flat @ R.T + rng.normal(0, 0.05, flat.shape) + 1.0))
    return sets


def test_kabsch_never_returns_a_reflection(device):
    """Kabsch (``ops.ransac.kabsch``, the RANSAC refit) on sets that need the reflection fix: a rotation (det +1)
    equal to numpy's float64 Kabsch with Umeyama's correction, not the reflection that an uncorrected SVD gives."""
    reflecting = 0
    for src, tgt in _reflecting_sets(3):
        a, b = src - src.mean(0), tgt - tgt.mean(0)
        U, _, Vt = np.linalg.svd(a.T @ b)
        if np.linalg.det(Vt.T @ U.T) > 0:
            continue  # this noise draw does not make the optimum a reflection
        reflecting += 1
        R_ref = _kabsch_reference(a.T @ b)
        T = ops_ransac.kabsch(*_tensors(device, src, tgt)).cpu().numpy()
        assert np.isclose(np.linalg.det(T[:3, :3]), 1.0, atol=1e-12)
        np.testing.assert_allclose(T[:3, :3], R_ref, atol=1e-9)
        np.testing.assert_allclose(T[:3, 3], tgt.mean(0) - R_ref @ src.mean(0), atol=1e-9)
    assert reflecting >= 3


def _problem(n: int, outlier_ratio: float, seed: int, noise: float = 0.0, scale: float = 5.0):
    rng = np.random.default_rng(seed)
    src = rng.uniform(-scale, scale, (n, 3))
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(0, scale, 3)
    tgt = src @ R.T + t + rng.normal(0, noise, (n, 3))
    corr = np.stack([np.arange(n), np.arange(n)], 1)
    outliers = rng.random(n) < outlier_ratio
    corr[outliers, 1] = rng.integers(0, n, int(outliers.sum()))
    rng.shuffle(corr)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return src, tgt, corr, T, corr[:, 0] == corr[:, 1]


def _tensors(device, *arrays):
    return [torch.from_numpy(a).to(device) for a in arrays]


def _rotation_error(A: np.ndarray, B: np.ndarray) -> float:
    return float(Rotation.from_matrix(A[:3, :3] @ B[:3, :3].T).magnitude())


@pytest.mark.parametrize("outlier_ratio", [0.0, 0.5, 0.8])
def test_recovers_random_rigid_transform(device, outlier_ratio):
    src, tgt, corr, T, true = _problem(600, outlier_ratio, seed=int(outlier_ratio * 10))
    res = ransac_register(*_tensors(device, src, tgt, corr), n_hypotheses=4000, inlier_threshold=1e-3)
    assert res.converged
    assert res.transformation.dtype == np.float64 and res.transformation.shape == (4, 4)
    assert np.abs(res.transformation[:3, 3] - T[:3, 3]).max() < 1e-5
    assert _rotation_error(res.transformation, T) < 1e-5
    expected = corr[true]
    np.testing.assert_array_equal(np.sort(res.inliers.view("i8,i8"), axis=0), np.sort(expected.view("i8,i8"), axis=0))
    assert res.fitness == pytest.approx(true.mean())
    assert res.inlier_rmse < 1e-9


def test_noisy_float32_input(device):
    src, tgt, corr, T, _ = _problem(800, 0.6, seed=3, noise=0.01)
    res = ransac_register(*_tensors(device, src.astype(np.float32), tgt.astype(np.float32), corr.astype(np.int32)),
                          n_hypotheses=3000, inlier_threshold=0.05)
    assert res.converged
    assert np.abs(res.transformation[:3, 3] - T[:3, 3]).max() < 0.01
    assert _rotation_error(res.transformation, T) < 2e-3


def test_hypotheses_match_reference(device):
    """Samples are distinct and in range; the edge check, degeneracy test, Kabsch and scores match numpy."""
    src, tgt, corr, _, _ = _problem(300, 0.5, seed=4)
    cs, ct = src[corr[:, 0]], tgt[corr[:, 1]]
    cs[:5] = cs[0]  # coincident points: degenerate samples
    ratio, thr = 0.8, 0.3
    samples, rot, trans, valid = ops_ransac.hypothesize(*_tensors(device, cs, ct), 2000, 4, ratio, seed=7)
    samples, rot, trans, valid = (x.cpu().numpy() for x in (samples, rot, trans, valid))
    assert samples.min() >= 0 and samples.max() < len(cs)
    assert all(len(set(row)) == 4 for row in samples)
    for h in range(len(samples)):
        s, q = cs[samples[h]], ct[samples[h]]
        ds = np.linalg.norm(s[:, None] - s[None], axis=2)
        dt = np.linalg.norm(q[:, None] - q[None], axis=2)
        ok = not ((ds < dt * ratio) | (dt < ds * ratio)).any()
        H = (s - s.mean(0)).T @ (q - q.mean(0))
        sv = np.linalg.svd(H, compute_uv=False)
        ok = ok and sv[1] > 1e-9 * sv[0] * (1 + 1e-6)
        assert bool(valid[h]) == ok or abs(sv[1] - 1e-9 * sv[0]) < 1e-12, h
        if valid[h]:
            R = _kabsch_reference(H)
            np.testing.assert_allclose(rot[h], R, atol=1e-9)
            np.testing.assert_allclose(trans[h], q.mean(0) - R @ s.mean(0), atol=1e-8)
    assert 0 < valid.sum() < len(valid)
    counts = ops_ransac.score_hypotheses(*_tensors(device, rot, trans, valid, cs.astype(np.float32),
                                                   ct.astype(np.float32)), thr).cpu().numpy()
    r = np.linalg.norm(np.einsum("hij,cj->hci", rot, cs) + trans[:, None] - ct[None], axis=2)
    ref = np.where(valid > 0, (r < thr).sum(1), 0)
    near = (np.abs(r - thr) < 1e-5).sum(1)
    assert (np.abs(counts - ref) <= near).all()
    assert (counts == ref).mean() > 0.99


def test_sampling_is_uniform():
    src, tgt, _, _, _ = _problem(50, 0.0, seed=5)
    samples, _, _, _ = ops_ransac.hypothesize(*_tensors("cpu", src, tgt), 20000, 3, 0.0, seed=1)
    hist = np.bincount(samples.numpy().ravel(), minlength=50)
    expected = samples.numel() / 50
    chi2 = ((hist - expected) ** 2 / expected).sum()
    assert chi2 < 100  # 49 dof: p ≈ 1e-5 at 100


def test_deterministic_and_seed_dependent(device):
    src, tgt, corr, T, _ = _problem(400, 0.7, seed=6, noise=0.002)
    args = _tensors(device, src, tgt, corr)
    a = ransac_register(*args, n_hypotheses=2000, inlier_threshold=0.01, seed=11)
    b = ransac_register(*args, n_hypotheses=2000, inlier_threshold=0.01, seed=11)
    c = ransac_register(*args, n_hypotheses=2000, inlier_threshold=0.01, seed=12)
    np.testing.assert_array_equal(a.transformation, b.transformation)
    assert a.info == b.info
    assert a.info["best_hypothesis"] != c.info["best_hypothesis"]
    assert np.abs(c.transformation - T).max() < 0.01


def test_devices_agree(device, warp_cpu):
    if device == "cpu":
        pytest.skip("compares a CUDA run with the CPU run")
    src, tgt, corr, _, _ = _problem(500, 0.7, seed=8, noise=0.002)
    cpu = ransac_register(*_tensors("cpu", src, tgt, corr), n_hypotheses=5000, inlier_threshold=0.01)
    gpu = ransac_register(*_tensors(device, src, tgt, corr), n_hypotheses=5000, inlier_threshold=0.01)
    assert cpu.info == gpu.info
    np.testing.assert_allclose(cpu.transformation, gpu.transformation, atol=1e-9)
    np.testing.assert_array_equal(cpu.inliers, gpu.inliers)


@pytest.mark.parametrize("n_corr", [0, 1, 2])
def test_too_few_correspondences_give_identity(device, n_corr):
    src, tgt, corr, _, _ = _problem(10, 0.0, seed=9)
    res = ransac_register(*_tensors(device, src, tgt, corr[:n_corr]), n_hypotheses=100, inlier_threshold=0.1)
    assert not res.converged
    np.testing.assert_array_equal(res.transformation, np.eye(4))
    assert res.inliers.shape == (0, 2)


def test_degenerate_collinear_points_give_identity(device):
    t = np.linspace(0, 1, 50)[:, None]
    src = t * np.array([[1.0, 2.0, 3.0]])
    corr = np.stack([np.arange(50), np.arange(50)], 1)
    res = ransac_register(*_tensors(device, src, src + 1.0, corr), n_hypotheses=500, inlier_threshold=0.1)
    assert not res.converged
    np.testing.assert_array_equal(res.transformation, np.eye(4))
    assert np.isfinite(res.transformation).all()


def test_bad_input_raises(device):
    src, tgt, corr, _, _ = _problem(20, 0.0, seed=10)
    s, t, c = _tensors(device, src, tgt, corr)
    with pytest.raises(ValueError, match="correspondences"):
        ransac_register(s, t, c.clone().fill_(20))
    with pytest.raises(ValueError, match="correspondences"):
        ransac_register(s, t, -c)
    with pytest.raises(ValueError, match="correspondences"):
        ransac_register(s, t, c[:, :1])
    with pytest.raises(TypeError, match="correspondences"):
        ransac_register(s, t, c.float())
    bad = s.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="src_points"):
        ransac_register(bad, t, c)
    with pytest.raises(ValueError, match="tgt_points"):
        ransac_register(s, t[:, :2], c)
    with pytest.raises(ValueError, match="inlier_threshold"):
        ransac_register(s, t, c, inlier_threshold=0.0)
    with pytest.raises(ValueError, match="sample_size"):
        ransac_register(s, t, c, sample_size=2)
    with pytest.raises(TypeError, match="n_hypotheses"):
        ransac_register(s, t, c, n_hypotheses=10.5)
    with pytest.raises(ValueError, match="seed"):
        ransac_register(s, t, c, seed=-1)
    with pytest.raises(ValueError, match="edge_length_ratio"):
        ransac_register(s, t, c, edge_length_ratio=1.5)
    if device != "cpu":
        with pytest.raises(ValueError, match="tgt_points"):
            ransac_register(s, t.cpu(), c)


def _shrinking_refit_problem(threshold: float):
    """Pairs aligned at the identity (10), shifted by +0.95·threshold in x (20) and by −0.9·threshold (5): all 35 are
    inliers of the identity, but the least-squares refit on them moves ~0.4·threshold towards the +x group and loses
    the −x group."""
    rng = np.random.default_rng(11)
    src = rng.uniform(-5, 5, (35, 3))
    shift = np.zeros((35, 3))
    shift[10:30, 0], shift[30:, 0] = 0.95 * threshold, -0.9 * threshold
    return src, src + shift


def _numpy_kabsch(src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _kabsch_reference((src - src.mean(0)).T @ (tgt - tgt.mean(0)))
    T[:3, 3] = tgt.mean(0) - T[:3, :3] @ src.mean(0)
    return T


def _inliers(T: np.ndarray, src: np.ndarray, tgt: np.ndarray, threshold: float) -> np.ndarray:
    return np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - tgt, axis=1) < threshold


def test_refinement_never_accepts_a_shrinking_inlier_set(device):
    """A refit whose inlier set is smaller is discarded (numpy float64 reference counts): the refinement keeps the
    start and its 35 inliers, and ransac_register reports the 35."""
    threshold = 0.5
    src, tgt = _shrinking_refit_problem(threshold)
    start = np.eye(4)
    assert _inliers(start, src, tgt, threshold).sum() == 35
    assert _inliers(_numpy_kabsch(src, tgt), src, tgt, threshold).sum() == 30  # the refit a greedy loop would take
    s, t = _tensors(device, src, tgt)
    transform, mask, count = ops_ransac.refine(torch.eye(4, dtype=torch.float64, device=device), s, t, threshold, 10)
    np.testing.assert_array_equal(transform.cpu().numpy(), start)
    np.testing.assert_array_equal(mask.cpu().numpy(), _inliers(start, src, tgt, threshold))
    assert int(count) == 35
    corr = torch.arange(35, device=device)[:, None].repeat(1, 2)
    res = ransac_register(s, t, corr, n_hypotheses=2000, inlier_threshold=threshold, edge_length_ratio=0.0)
    assert res.converged and len(res.inliers) == 35
    assert _inliers(res.transformation, src, tgt, threshold).all()
