"""The CUDA side checked without a GPU: every kernel module compiles for sm_90 with NVRTC.

Warp's NVRTC works on a machine without a CUDA driver, so a codegen error that only the CUDA back-end hits
(or a kernel too large for sm_90) fails here, in CI, instead of on the first GPU call.
"""

from __future__ import annotations

import importlib
import pkgutil

import kdd_warp.kernels
import pytest
import warp as wp

from kdd_warp._warp import init

MODULES = sorted(m.name for m in pkgutil.iter_modules(kdd_warp.kernels.__path__))
for _name in MODULES:
    importlib.import_module(f"kdd_warp.kernels.{_name}")
# wp.func-only modules (linalg) have nothing to compile: their functions are built into the modules calling them
KERNEL_MODULES = [n for n in MODULES if wp.get_module(f"kdd_warp.kernels.{n}").kernels]
ARCH = 90


@pytest.fixture(scope="module")
def nvrtc() -> None:
    init()
    if ARCH not in wp._src.context.runtime.nvrtc_supported_archs:
        pytest.skip(f"this Warp build has no NVRTC for sm_{ARCH}")


def test_every_kernel_module_is_compiled():
    assert {"hashgrid", "subsample", "kpconv", "icp", "voxel_map", "ransac", "gauss_newton"} <= set(KERNEL_MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_no_adjoints(name):
    """Nothing in kdd_warp uses Warp's autodiff: generating adjoints would only cost compile time (~7x)."""
    module = importlib.import_module(f"kdd_warp.kernels.{name}")
    assert wp.get_module(module.__name__).options["enable_backward"] is False


@pytest.mark.parametrize("name", KERNEL_MODULES)
def test_compiles_for_sm90(name, nvrtc, tmp_path):
    module = importlib.import_module(f"kdd_warp.kernels.{name}")
    artifacts = wp.compile_aot_module(module, arch=ARCH, module_dir=tmp_path)
    assert artifacts and all(p.suffix == ".cubin" and p.stat().st_size > 0 for p in artifacts)
