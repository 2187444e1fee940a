"""kdd_warp ``kpconv`` vs the torch gather formulation (tests/kpconv_reference.py): forward + backward
(gradients w.r.t. features and weights) time and peak memory, at the two TCKDD sizes.

Run: ``pytest bench/bench_kpconv.py -s`` (devices: cpu, plus cuda when available; override with
``KDD_WARP_BENCH_DEVICES=cuda``). Peak memory is the growth during one forward + backward above what is
live before it: on CUDA ``torch.cuda.max_memory_allocated`` after ``reset_peak_memory_stats``; on the CPU
the process high-water mark ``VmHWM`` (reset through ``/proc/self/clear_refs``) minus ``VmRSS`` before,
measured in a fresh process per implementation with ``MALLOC_MMAP_THRESHOLD_=65536`` so that glibc
returns every freed block of 64 KiB or more to the system (RSS then follows the live tensors).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from kpconv_reference import kpconv_reference

from kdd_warp.models.kernel_points import kernel_points
from kdd_warp.ops.kpconv import kpconv
from kdd_warp.ops.neighbors import radius_search

CASES = {  # name: (M, H, C_in, C_out, radius)
    "M30k_H34_C64": (30_000, 34, 64, 64, 0.9),
    "M2k_H39_C512": (2_000, 39, 512, 512, 14.4),
}
IMPLS = {"kdd_warp": kpconv, "torch_gather": kpconv_reference}
DEVICES = os.environ.get("KDD_WARP_BENCH_DEVICES", "cpu" + (",cuda" if torch.cuda.is_available() else "")).split(",")
MEMORY: dict[tuple[str, str], dict[str, int]] = {}


def make_inputs(case: str, device: str, seed: int = 0):
    """A jittered ground plane whose density gives about 1.3 H neighbours within the radius."""
    m, h, c_in, c_out, radius = CASES[case]
    g = torch.Generator().manual_seed(seed)
    spacing = radius * math.sqrt(math.pi / (1.3 * h))
    side = math.ceil(math.sqrt(m))
    ij = torch.stack(torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij"), -1).reshape(-1, 2)[:m]
    pts = torch.cat([ij * spacing, torch.zeros(m, 1)], 1) + torch.randn(m, 3, generator=g) * 0.1 * spacing
    pts = pts.float().to(device)
    neighbors = radius_search(pts, pts, radius, h, [m], [m])[0]
    features = torch.randn(m, c_in, generator=g).to(device).requires_grad_()
    weights = (torch.randn(15, c_in, c_out, generator=g) / math.sqrt(15 * c_in)).to(device).requires_grad_()
    kp = kernel_points(15, radius).to(device)
    return pts, pts, neighbors, features, kp, weights, radius * 2 / 3


def step(impl, inputs):
    q, s, nb, f, kp, w, sigma = inputs
    f.grad = w.grad = None
    out = impl(q, s, nb, f, kp, w, sigma, "positive")
    out.backward(torch.ones_like(out))
    return out


def _status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def peak_bytes(impl, inputs, device: str) -> int:
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        step(impl, inputs)
        torch.cuda.synchronize()
        return torch.cuda.max_memory_allocated() - base
    Path("/proc/self/clear_refs").write_text("5")
    base = _status_kib("VmRSS")
    step(impl, inputs)
    return (_status_kib("VmHWM") - base) * 1024


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("impl", list(IMPLS))
def test_fwd_bwd_time(benchmark, device, case, impl):
    inputs = make_inputs(case, device)
    step(IMPLS[impl], inputs)  # warm-up (Warp compile, allocator)
    benchmark.group = f"kpconv fwd+bwd {case} {device}"
    benchmark.name = impl
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    benchmark.pedantic(lambda: (step(IMPLS[impl], inputs), sync()), rounds=5 if device == "cpu" else 20,
                       warmup_rounds=1)


def _peak_in_fresh_process(case: str, impl: str) -> int:
    tests = str(Path(__file__).resolve().parents[1] / "tests")
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536",
           "PYTHONPATH": os.pathsep.join([tests, os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, __file__, case, impl]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True, cwd=Path(__file__).parent)
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("case", list(CASES))
def test_peak_memory(device, case):
    if device == "cpu":
        peaks = {name: _peak_in_fresh_process(case, name) for name in IMPLS}
    else:
        inputs = make_inputs(case, device)
        for impl in IMPLS.values():
            step(impl, inputs)  # warm-up, and gradients allocated once
        peaks = {name: peak_bytes(impl, inputs, device) for name, impl in IMPLS.items()}
    MEMORY[(case, device)] = peaks
    ratio = peaks["torch_gather"] / max(1, peaks["kdd_warp"])
    print(f"\npeak memory {case} {device}: kdd_warp {peaks['kdd_warp'] / 2**20:.1f} MiB, "
          f"torch_gather {peaks['torch_gather'] / 2**20:.1f} MiB, ratio x{ratio:.2f}")
    assert peaks["kdd_warp"] > 0 and peaks["torch_gather"] > 0


if __name__ == "__main__":  # one CPU peak-memory measurement: bench_kpconv.py CASE IMPL
    inputs = make_inputs(sys.argv[1], "cpu")
    step(IMPLS[sys.argv[2]], inputs)  # warm-up: Warp compile, gradients allocated
    print(peak_bytes(IMPLS[sys.argv[2]], inputs, "cpu"))
