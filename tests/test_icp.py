"""ICP: normal equations against a float64 numpy assembly, recovery of rigid transforms, degeneracy, checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kdd_warp.ops.icp import icp, icp_normal_equations
from kdd_warp.se3 import rotation_angle, rotation_angles, se3_exp, se3_log


def reference_normal_equations(src, tgt, normals, T, kernel):
    """Loop-free float64 numpy assembly of Σ w JᵀJ, Σ w Jᵀr, Σ w e² (independent of the kernel's code)."""
    x = src @ T[:3, :3].T + T[:3, 3]
    r = x - tgt
    H, g, chi2 = np.zeros((6, 6)), np.zeros(6), 0.0
    if normals is None:
        normals = np.zeros_like(src)
    norm = np.linalg.norm(normals, axis=1)
    plane = norm > 0
    u = normals[plane] / norm[plane, None]
    res = np.einsum("ij,ij->i", u, r[plane])
    w = kernel**2 / (kernel + res**2) ** 2
    J = np.concatenate([u, np.cross(x[plane], u)], 1)
    H += np.einsum("i,ij,ik->jk", w, J, J)
    g += np.einsum("i,i,ij->j", w, res, J)
    chi2 += float(np.sum(w * res**2))
    e2 = np.sum(r[~plane] ** 2, 1)
    w = kernel**2 / (kernel + e2) ** 2
    xp = x[~plane]
    for axis in range(3):  # three rows per point-to-point pair
        e = np.zeros((xp.shape[0], 3))
        e[:, axis] = 1.0
        J = np.concatenate([e, np.cross(xp, e)], 1)
        H += np.einsum("i,ij,ik->jk", w, J, J)
        g += np.einsum("i,i,ij->j", w, r[~plane, axis], J)
    chi2 += float(np.sum(w * e2))
    return H, g, chi2


def random_transform(rng, angle: float, shift: float) -> np.ndarray:
    axis = rng.normal(size=3)
    xi = np.concatenate([rng.uniform(-1, 1, 3) * shift, axis / np.linalg.norm(axis) * angle])
    return se3_exp(xi)


def scene(rng, n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """Points and exact normals on a sphere and three orthogonal plane patches: all six DoF constrained."""
    m = n // 4
    d = rng.normal(size=(m, 3))
    sphere_n = d / np.linalg.norm(d, axis=1, keepdims=True)
    pts = [sphere_n * 0.8 + [0.3, 0.2, 0.1]]
    nrm = [sphere_n]
    for axis in range(3):
        p = rng.uniform(-2, 2, (m, 3))
        p[:, axis] = -1.5
        pts.append(p)
        e = np.zeros((m, 3))
        e[:, axis] = 1.0
        nrm.append(e)
    return np.concatenate(pts), np.concatenate(nrm)


def noisy_pairs(rng, n: int, scale: float, rotation: float, translation: float, noise: float):
    """``n`` source points, a random transform, its noisy targets and random normals."""
    src = rng.normal(scale=scale, size=(n, 3))
    T = random_transform(rng, rotation, translation)
    tgt = src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=noise, size=(n, 3))
    return src, T, tgt, rng.normal(size=(n, 3))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_normal_equations_match_numpy(device, dtype):
    rng = np.random.default_rng(0)
    n = 5000
    src, T, tgt, normals = noisy_pairs(rng, n, 20.0, 0.3, 2.0, 0.3)
    normals[rng.random(n) < 0.4] = 0.0  # mixed: zero normal = point-to-point
    s, t, nm = (torch.tensor(a, dtype=dtype, device=device) for a in (src, tgt, normals))
    for kernel in (0.05, 1.0):
        for use_normals in (False, True):
            H, g, chi2 = icp_normal_equations(s, t, T, kernel, nm if use_normals else None)
            assert H.device.type == device.split(":")[0] and H.dtype == torch.float64
            ref = reference_normal_equations(s.double().cpu().numpy(), t.double().cpu().numpy(),
                                             nm.double().cpu().numpy() if use_normals else None, T, kernel)
            np.testing.assert_allclose(H.cpu().numpy(), ref[0], rtol=1e-9, atol=1e-9 * np.abs(ref[0]).max())
            np.testing.assert_allclose(g.cpu().numpy(), ref[1], rtol=1e-9, atol=1e-9 * np.abs(ref[1]).max())
            np.testing.assert_allclose(float(chi2), ref[2], rtol=1e-9)


def test_normal_equations_name_non_finite_inputs_and_recover(device):
    """NaN or inf in any input raises naming it (checked in the call's one host read, after the launches), and the
    next call, on the buffers the failed one left, gives the reference's system; mixed float dtypes run in float64."""
    src, T, tgt, normals = noisy_pairs(np.random.default_rng(8), 500, 10.0, 0.2, 1.0, 0.2)
    s, t, nm = (torch.tensor(a, dtype=torch.float32, device=device) for a in (src, tgt, normals))
    for name, bad in (("src_points", (s, t, nm)), ("tgt_points", (s, t, nm)), ("tgt_normals", (s, t, nm))):
        inputs = [x.clone() for x in bad]
        inputs[("src_points", "tgt_points", "tgt_normals").index(name)][7, 1] = float("nan" if name != "tgt_points"
                                                                                      else "inf")
        with pytest.raises(ValueError, match=f"{name} contains NaN or inf"):
            icp_normal_equations(inputs[0], inputs[1], T, 0.5, inputs[2])
        H, g, chi2 = icp_normal_equations(s, t, T, 0.5, nm.double())  # float32 points, float64 normals
        ref = reference_normal_equations(s.double().cpu().numpy(), t.double().cpu().numpy(),
                                         nm.double().cpu().numpy(), T, 0.5)
        np.testing.assert_allclose(H.cpu().numpy(), ref[0], rtol=1e-9, atol=1e-9 * np.abs(ref[0]).max())
        np.testing.assert_allclose(g.cpu().numpy(), ref[1], rtol=1e-9, atol=1e-9 * np.abs(ref[1]).max())
        np.testing.assert_allclose(float(chi2), ref[2], rtol=1e-9)


@pytest.mark.parametrize("threads, partial_rows", [(1, 0), (37, 5), (300, 128)])
def test_partial_rows_fold_into_the_total(device, threads, partial_rows):
    """Threads adding into partial rows (CUDA's layout, here on any device and any thread count) then folded give
    the numpy reference's system, the pair count exactly, and leave the partial rows zero."""
    import math

    import warp as wp
    from kdd_warp.kernels import icp as K
    from kdd_warp.kernels import normal_equations as NE

    from kdd_warp import _warp

    n = 2000
    src, T, tgt, normals = noisy_pairs(np.random.default_rng(5), n, 10.0, 0.2, 1.0, 0.2)
    s, t, nm = (torch.tensor(a, dtype=torch.float64, device=device) for a in (src, tgt, normals))
    rows = 1 + partial_rows
    H, g = torch.zeros((rows, 6, 6), dtype=torch.float64, device=device), torch.zeros((rows, 6), dtype=torch.float64,
                                                                                     device=device)
    chi2, pairs = torch.zeros(rows, dtype=torch.float64, device=device), torch.zeros(rows, dtype=torch.int32,
                                                                                   device=device)
    out = NE.NormalEquations()
    out.H, out.g = _warp.to_warp(H, wp.spatial_matrixd), _warp.to_warp(g, wp.spatial_vectord)
    out.chi2, out.pairs = _warp.to_warp(chi2), _warp.to_warp(pairs)
    with _warp.scoped(s) as wdevice:
        bad = torch.zeros(3, dtype=torch.int32, device=device)
        wp.launch(K.OVERLOADS[wp.vec3d], threads, device=wdevice,
                  inputs=[_warp.to_warp(s, wp.vec3d), _warp.to_warp(t, wp.vec3d), _warp.to_warp(nm, wp.vec3d),
                          wp.mat44d(*T.ravel().tolist()), wp.float64(0.5), threads, out, _warp.to_warp(bad)])
        assert not bad.any()
        if partial_rows:
            assert int(pairs[0]) == 0 and int(pairs.sum()) == n
            wp.launch(NE.fold_partials, math.ceil(partial_rows / 4), device=wdevice, inputs=[out, 4])
    ref = reference_normal_equations(src, tgt, normals, T, 0.5)
    np.testing.assert_allclose(H[0].cpu().numpy(), ref[0], rtol=1e-9, atol=1e-9 * np.abs(ref[0]).max())
    np.testing.assert_allclose(g[0].cpu().numpy(), ref[1], rtol=1e-9, atol=1e-9 * np.abs(ref[1]).max())
    np.testing.assert_allclose(float(chi2[0]), ref[2], rtol=1e-9)
    assert int(pairs[0]) == n and not pairs[1:].any() and not H[1:].any() and not chi2[1:].any()


def test_normal_equations_adversarial(device):
    """Zero residuals, huge residuals (weights → 0), coordinates at kilometres, a single pair."""
    rng = np.random.default_rng(1)
    src = rng.normal(size=(64, 3)) + 5000.0
    T = random_transform(rng, 0.1, 1.0)
    tgt = src @ T[:3, :3].T + T[:3, 3]
    tgt[:8] += 1e6
    s, t = torch.tensor(src, device=device), torch.tensor(tgt, device=device)
    H, g, chi2 = icp_normal_equations(s, t, T, 0.5)
    ref = reference_normal_equations(src, tgt, None, T, 0.5)
    np.testing.assert_allclose(H.cpu().numpy(), ref[0], rtol=1e-9, atol=1e-9 * np.abs(ref[0]).max())
    # zero residuals: g is the sum of rounding errors of T·p, bounded by n · |x| · 4 ulp(|x|)
    x_max = np.abs(tgt[8:]).max()
    np.testing.assert_allclose(g.cpu().numpy(), ref[1], rtol=1e-9, atol=64 * x_max * 4 * np.spacing(x_max))
    H1, g1, _ = icp_normal_equations(s[:1], t[:1], T, 0.5)
    ref1 = reference_normal_equations(src[:1], tgt[:1], None, T, 0.5)
    np.testing.assert_allclose(H1.cpu().numpy(), ref1[0], rtol=1e-9, atol=1e-9 * np.abs(ref1[0]).max())


def test_normal_equations_empty(device):
    e = torch.zeros((0, 3), device=device)
    H, g, chi2 = icp_normal_equations(e, e, np.eye(4), 1.0)
    assert H.shape == (6, 6) and not H.any() and not g.any() and float(chi2) == 0.0


def test_normal_equations_bad_input():
    p = torch.rand(10, 3)
    with pytest.raises(ValueError, match="tgt_points"):
        icp_normal_equations(p, p[:5], np.eye(4), 1.0)
    with pytest.raises(ValueError, match="src_points"):
        icp_normal_equations(p.new_full((10, 3), float("nan")), p, np.eye(4), 1.0)
    with pytest.raises(TypeError, match="src_points"):
        icp_normal_equations(p.int(), p, np.eye(4), 1.0)
    with pytest.raises(ValueError, match="kernel_scale"):
        icp_normal_equations(p, p, np.eye(4), 0.0)
    with pytest.raises(ValueError, match="transform"):
        icp_normal_equations(p, p, np.eye(3), 1.0)
    with pytest.raises(ValueError, match="transform"):
        icp_normal_equations(p, p, 2 * np.eye(4), 1.0)
    with pytest.raises(ValueError, match="tgt_normals"):
        icp_normal_equations(p, p, np.eye(4), 1.0, tgt_normals=p[:3])


def test_rotation_angle_equals_the_array_formula():
    """The scalar fast path gives :func:`rotation_angles`' value bitwise (near 0 and π, and off rotations where the
    clip acts), and the angle of a known rotation."""
    rng = np.random.default_rng(5)
    for _ in range(2000):
        R = se3_exp(np.r_[0.0, 0.0, 0.0, rng.normal(size=3) * 10.0 ** rng.uniform(-9, 0.5)])[:3, :3]
        for M in (R, R + rng.normal(size=(3, 3)) * 1e-3, -np.eye(3) + rng.normal(size=(3, 3)) * 1e-9):
            assert rotation_angle(M) == float(rotation_angles(M))
    assert rotation_angle(se3_exp(np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.7])[:3, :3]) == pytest.approx(0.7, abs=1e-12)
    assert np.isnan(rotation_angle(np.full((3, 3), np.nan)))


def test_se3_exp_log_roundtrip():
    rng = np.random.default_rng(2)
    for angle in (0.0, 1e-9, 0.3, 3.0):
        T = random_transform(rng, angle, 5.0)
        np.testing.assert_allclose(se3_exp(se3_log(T)), T, atol=1e-12)


@pytest.mark.parametrize("plane", [False, True])
def test_icp_recovers_rigid_transform(device, plane):
    rng = np.random.default_rng(3)
    pts, nrm = scene(rng)
    for _ in range(3):
        T = random_transform(rng, np.deg2rad(4.0), 0.15)
        src = (pts - T[:3, 3]) @ T[:3, :3]  # T · src = pts
        tgt = torch.tensor(pts, device=device)
        result = icp(torch.tensor(src, device=device), tgt, np.eye(4), 0.5, max_iterations=100, tolerance=1e-10,
                     target_normals=torch.tensor(nrm, device=device) if plane else None)
        assert result.converged and not result.info["degenerate"]
        E = np.linalg.inv(T) @ result.transformation
        assert np.linalg.norm(E[:3, 3]) < 1e-5
        assert np.linalg.norm(se3_log(E)[3:]) < 1e-5
        assert result.fitness > 0.99 and result.inlier_rmse < 1e-4


def test_icp_init_guess_is_used(device):
    rng = np.random.default_rng(4)
    pts, _ = scene(rng)
    T = random_transform(rng, 0.8, 3.0)  # far beyond the basin from identity
    src = (pts - T[:3, 3]) @ T[:3, :3]
    init = T @ random_transform(rng, np.deg2rad(1.0), 0.05)
    result = icp(torch.tensor(src, device=device), torch.tensor(pts, device=device), init, 0.5, tolerance=1e-10)
    assert result.converged
    np.testing.assert_allclose(result.transformation, T, atol=1e-5)


def test_icp_degenerate_is_flagged(device):
    rng = np.random.default_rng(5)
    plane = np.c_[rng.uniform(-5, 5, (2000, 2)), np.zeros(2000)]
    normals = np.tile([0.0, 0.0, 1.0], (2000, 1))
    shifted = plane + [0.1, 0.0, 0.05]
    result = icp(torch.tensor(shifted, device=device), torch.tensor(plane, device=device), None, 0.5,
                 target_normals=torch.tensor(normals, device=device))
    assert not result.converged and result.info["degenerate"]
    assert np.isfinite(result.transformation).all()
    far = icp(torch.tensor(plane + 100.0, device=device), torch.tensor(plane, device=device), None, 0.5)
    assert not far.converged and far.info["degenerate"]
    np.testing.assert_array_equal(far.transformation, np.eye(4))
    empty = icp(torch.zeros((0, 3), device=device), torch.tensor(plane, device=device))
    assert not empty.converged and empty.inliers.shape == (0, 2)


def test_icp_bad_input():
    p = torch.rand(10, 3)
    with pytest.raises(ValueError, match="max_correspondence_distance"):
        icp(p, p, None, -1.0)
    with pytest.raises(ValueError, match="init"):
        icp(p, p, np.full((4, 4), np.nan))
    with pytest.raises(TypeError, match="max_iterations"):
        icp(p, p, max_iterations=2.5)
    with pytest.raises(ValueError, match="target_normals"):
        icp(p, p, target_normals=p[:2])
    with pytest.raises(ValueError, match="target"):
        icp(p, p[:, :2])


@pytest.mark.parametrize("cloud", ["uniform", "duplicates", "empty_supports", "far_queries"])
def test_support_index_matches_brute_force(device, cloud):
    """The index built once answers like a float64 brute-force radius search, query after query."""
    from kdd_warp.ops.neighbors import SupportIndex

    rng = np.random.default_rng(11)
    supports = rng.uniform(-5, 5, (2000, 3))
    if cloud == "duplicates":
        supports = np.repeat(supports[:300], 4, axis=0)
    elif cloud == "empty_supports":
        supports = supports[:0]
    radius, h = 0.8, 4
    index = SupportIndex(torch.tensor(supports, device=device), radius, cell=0.3 if cloud == "uniform" else None)
    for shift in (0.0, 0.3):  # two query rounds on the same grid
        queries = rng.uniform(-6, 6, (500, 3)) + shift + (100.0 if cloud == "far_queries" else 0.0)
        idx, d2, counts = index.query(torch.tensor(queries, device=device), h)
        assert idx.shape == (500, h) and idx.device.type == device.split(":")[0]
        s32, q32 = supports.astype(np.float32).astype(np.float64), queries.astype(np.float32).astype(np.float64)
        d = np.linalg.norm(q32[:, None] - s32[None], axis=-1) if len(supports) else np.zeros((500, 0))
        idx = idx.cpu().numpy()
        for i in range(500):
            within = np.nonzero(d[i] <= radius)[0]
            expected = within[np.lexsort((within, d[i, within]))][:h]
            got = idx[i][idx[i] < len(supports)]
            np.testing.assert_allclose(d[i, got], d[i, expected], atol=1e-5)  # same distances (ties may swap)
            assert len(got) == len(expected)
        assert (idx[idx < len(supports)] >= 0).all()


def test_icp_builds_one_grid_per_call(device, monkeypatch):
    """The target's index is built once per icp() call, not once per iteration."""
    import kdd_warp.ops.icp as icp_module

    built = []
    real = icp_module.NearestIndex

    def counting(*args, **kwargs):
        built.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(icp_module, "NearestIndex", counting)
    rng = np.random.default_rng(12)
    tgt = torch.tensor(rng.uniform(-3, 3, (3000, 3)), device=device)
    T = se3_exp(np.array([0.1, -0.05, 0.02, 0.01, 0.0, 0.02]))
    src = (tgt - torch.tensor(T[:3, 3], device=device)) @ torch.tensor(T[:3, :3], device=device)
    result = icp(src, tgt, None, 0.5, max_iterations=30)
    assert result.info["iterations"] > 2 and len(built) == 1
    np.testing.assert_allclose(result.transformation, T, atol=1e-4)


@pytest.mark.parametrize("plane", [False, True])
def test_fused_nearest_system_equals_brute_force_pairs(device, plane):
    """icp()'s fused launch = the normal equations of float32 brute-force nearest pairs within the radius."""
    from kdd_warp.ops.icp import nearest_system
    from kdd_warp.structures.gauss_newton import DeviceGaussNewton

    rng = np.random.default_rng(13)
    tgt = rng.uniform(-4, 4, (1500, 3))
    tgt[:100] = tgt[100:200]  # duplicate targets: ties go to the lower index
    src = rng.uniform(-4.5, 4.5, (700, 3))
    normals = rng.normal(size=tgt.shape) if plane else None
    if plane:
        normals[::7] = 0.0  # mixed point-to-point pairs
    T = se3_exp(np.array([0.1, -0.2, 0.05, 0.02, -0.01, 0.03]))
    radius, kernel = 0.35, 0.2
    t = lambda a: None if a is None else torch.tensor(a, dtype=torch.float64, device=device)  # noqa: E731
    gn = DeviceGaussNewton(device)
    _, _, system = nearest_system(t(src), t(tgt), t(normals), radius, kernel, gn)
    H, g, chi2, pairs = gn.evaluate(system, T)
    x = (src @ T[:3, :3].T + T[:3, 3]).astype(np.float32).astype(np.float64)
    d2 = ((x[:, None] - tgt.astype(np.float32).astype(np.float64)[None]) ** 2).sum(-1)
    rows = np.nonzero(d2.min(1) <= radius**2)[0]
    cols = d2[rows].argmin(1)  # first minimum: the lower index
    assert 50 < pairs == rows.size < 700
    Hr, gr, chi2r = icp_normal_equations(t(src[rows]), t(tgt[cols]), T, kernel,
                                         None if normals is None else t(normals[cols]))
    torch.testing.assert_close(H, Hr, rtol=1e-7, atol=1e-9 * float(Hr.abs().max()))
    torch.testing.assert_close(g, gr, rtol=1e-7, atol=1e-9 * float(gr.abs().max()))
    assert abs(float(chi2) - float(chi2r)) <= 1e-7 * float(chi2r)


def brute_force_pairs(src, tgt, T, radius):
    """Rows of ``src`` with a target within ``radius`` after ``T`` and their nearest targets (float32 distances,
    ties to the lower index, as the search)."""
    x = (src @ T[:3, :3].T + T[:3, 3]).astype(np.float32).astype(np.float64)
    d2 = ((x[:, None] - tgt.astype(np.float32).astype(np.float64)[None]) ** 2).sum(-1)
    rows = np.nonzero(d2.min(1) <= radius**2)[0]
    return rows, d2[rows].argmin(1)


def test_icp_default_kernel_scale_is_distance_over_nine(device):
    """With ``kernel_scale=None`` the result is the optimum of the Geman-McClure objective with the documented
    ``κ = max_correspondence_distance / 9``: a float64 numpy Gauss-Newton step from it (brute-force pairs, the
    loop-free assembly above) moves it by < 1e-7, while the optima of κ = τ/3 or τ/27 lie > 1e-4 away (outliers
    0.3 m off one side make the optimum depend on κ)."""
    rng = np.random.default_rng(21)
    tgt = rng.uniform(-2, 2, (1200, 3))
    src = tgt[:900] + rng.normal(0, 0.01, (900, 3))
    src[:150] += [0.3, 0.0, 0.0]  # one-sided outliers within the distance
    radius = 0.5
    result = icp(torch.tensor(src, device=device), torch.tensor(tgt, device=device), None, radius,
                 max_iterations=200, tolerance=1e-12)
    assert result.converged

    def step(kernel):
        rows, cols = brute_force_pairs(src, tgt, result.transformation, radius)
        H, g, _ = reference_normal_equations(src[rows], tgt[cols], None, result.transformation, kernel)
        return np.linalg.norm(np.linalg.solve(H, -g))

    assert step(radius / 9.0) < 1e-7
    assert step(radius / 3.0) > 1e-4 and step(radius / 27.0) > 1e-4


def test_noisy_near_degenerate_plane_is_flagged(device):
    """One plane with mm noise and normals tilted by ~3 µrad (float32-estimated normals look like this): the
    point-to-plane system has λ_min / λ_max between 1e-16 and 1e-10 (numpy float64 eigenvalues of the brute-force
    system), positive but below the rank tolerance, so the run stops as degenerate with the estimate unchanged
    instead of taking a step along the plane's unconstrained directions."""
    rng = np.random.default_rng(22)
    plane = np.c_[rng.uniform(-5, 5, (2000, 2)), rng.normal(0, 1e-3, 2000)]
    normals = np.c_[rng.normal(0, 3e-6, (2000, 2)), np.ones(2000)]
    src = plane[::2] + [0.05, -0.03, 0.02]
    rows, cols = brute_force_pairs(src, plane, np.eye(4), 0.5)
    H, _, _ = reference_normal_equations(src[rows], plane[cols], normals[cols], np.eye(4), 0.5 / 9)
    eig = np.linalg.eigvalsh(H)
    assert 1e-16 < eig[0] / eig[-1] < 1e-10
    result = icp(torch.tensor(src, device=device), torch.tensor(plane, device=device), None, 0.5,
                 target_normals=torch.tensor(normals, device=device))
    assert result.info["degenerate"] and not result.converged and result.info["iterations"] == 1
    np.testing.assert_array_equal(result.transformation, np.eye(4))


def test_results_are_named_tuples():
    """The normal equations and the nearest query name their fields; unpacking keeps working."""
    from kdd_warp.ops.icp import nearest_system
    from kdd_warp.structures.gauss_newton import DeviceGaussNewton
    from kdd_warp.structures.nearest import NearestIndex

    rng = np.random.default_rng(23)
    p = torch.tensor(rng.uniform(-1, 1, (50, 3)))
    ne = icp_normal_equations(p, p + 0.01, np.eye(4), 0.1)
    H, g, chi2 = ne
    assert ne.H is H and ne.g is g and ne.chi2 is chi2 and H.shape == (6, 6)
    found = NearestIndex(p, 0.5).query(p)
    assert found.index is found[0] and (found.index == torch.arange(50)).all() and (found.d2 == 0).all()
    gn = DeviceGaussNewton("cpu")
    system = gn.evaluate(nearest_system(p, p + 0.01, None, 0.5, 0.1, gn).launch, np.eye(4))
    assert system.pairs == 50
    torch.testing.assert_close(system.H, icp_normal_equations(p, p + 0.01, np.eye(4), 0.1).H, rtol=1e-12, atol=0)
