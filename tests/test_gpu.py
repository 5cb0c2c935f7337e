"""Checks for a GPU backend, skipped where Taichi finds none (as in CI). On a machine with a
GPU: ``python -m pytest -o addopts="" tests/test_gpu.py`` (docs/benchmarks.md, "On a GPU").

The GPU list build (parallel prefix sums and cell fills) must list what the CPU's serial build
lists, entry for entry, and a bed must follow the CPU's trajectory: the same lists and the same
f64 arithmetic, up to the order and contraction of floating-point operations."""

import functools
import subprocess
import sys

import numpy as np
import pytest

from test_dem_engine import _bed_state, cloud_lists

PROBE = ("import taichi as ti; ti.init(arch=ti.gpu, log_level=ti.ERROR); "
         "print(ti.lang.impl.current_cfg().arch.name)")


@functools.cache
def gpu_backend():
    """The GPU backend Taichi starts here, or None. Probed in a child process: without a GPU,
    Taichi falls back to the CPU, or on some machines crashes while probing the drivers."""
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=300)
    name = out.stdout.strip().splitlines()[-1] if out.returncode == 0 and out.stdout.strip() else ""
    return name if name and name not in ("x64", "arm64") else None


def _on(arch, work):
    """work() with Taichi on ``arch``; skips the test where there is no GPU backend."""
    import taichi as ti
    from kernels import init_taichi

    if arch != "cpu" and gpu_backend() is None:
        pytest.skip("no GPU backend here")
    init_taichi(arch=arch)
    try:
        return work()
    finally:
        ti.reset()


def test_gpu_lists_equal_the_cpu_lists():
    """The bidisperse periodic cloud: the GPU's parallel build against the CPU's serial one."""
    from kernels.neighbour import parallel_scans_default

    gpu = _on("gpu", lambda: (parallel_scans_default(), cloud_lists(None, 0.12)))
    cpu = _on("cpu", lambda: cloud_lists(None, 0.12))
    assert gpu[0]
    for a, b in zip(cpu, gpu[1]):
        assert np.array_equal(a, b)


def test_gpu_bed_follows_the_cpu_bed():
    """The walled bead bed, 300 steps with re-sorts: positions within 1e-9 m and velocities
    within 1e-6 m/s of the CPU's (the tolerance for another summation order)."""
    if gpu_backend() is None:
        pytest.skip("no GPU backend here")
    cpu, _ = _bed_state()
    gpu, info = _bed_state(arch="gpu")
    assert info[1] > 2
    assert np.max(np.abs(cpu[0] - gpu[0])) < 1e-9
    assert np.max(np.abs(cpu[1] - gpu[1])) < 1e-6
