"""Shared fixtures. ``KDD_WARP_TEST_DEVICES`` (comma-separated, e.g. ``cuda``) picks the devices the
device-parametrised tests run on; by default ``cpu``, plus ``cuda`` when available."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from real_pairs import DATA


def _devices() -> list[str]:
    env = os.environ.get("KDD_WARP_TEST_DEVICES")
    if env:
        return [d.strip() for d in env.split(",") if d.strip()]
    return ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


DEVICES = _devices()


def pytest_collection_modifyitems(config, items):
    """Tests of kernels (those taking the ``device`` fixture) carry the ``kernel`` mark: the GPU run
    selects them with ``-m kernel``."""
    for item in items:
        if "device" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.kernel)


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    """Every device under test; use it for any test of a kernel."""
    return request.param


@pytest.fixture
def warp_cpu() -> None:
    """For tests that compare a device with Warp's CPU back-end: skipped where it is not installed (the GPU
    machine's bundle is CUDA-only; ``tests/test_parity.py`` compares with stored CPU outputs there)."""
    import warp as wp

    from kdd_warp import _warp

    _warp.init()
    if not wp.is_cpu_available():
        pytest.skip("Warp's CPU back-end is not installed here")


@pytest.fixture
def data_file():
    """``need(relative_path) -> Path`` into ``../shared/data`` that skips the test, naming the file, where it is
    missing (the folder may exist and be empty, as on the GPU machine)."""

    def need(relative_path: str) -> Path:
        path = DATA / relative_path
        if not path.is_file():
            pytest.skip(f"real data not found: {path}")
        return path

    return need
