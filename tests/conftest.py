"""Shared pytest fixtures: a Taichi session per test (init before, ``ti.reset()`` after)."""

import os

import pytest

# Tests run short: kernels compiled without Taichi's advanced optimisation compile ~3x faster
# and give the same bits (kernels.init_taichi). Set here so spawned run processes follow.
os.environ.setdefault("SCREENLAB_QUICK_COMPILE", "1")


def _threads():
    """CPU threads per test process: the cores shared among pytest-xdist's workers (all of
    them without xdist), so that parallel workers do not oversubscribe the machine."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    return max(1, (os.cpu_count() or 1) // workers) if workers > 1 else None


@pytest.fixture
def taichi():
    """Initialise Taichi on the CPU in f64 for one test and reset it afterwards."""
    from kernels import init_taichi
    import taichi as ti

    init_taichi(arch="cpu", threads=_threads())
    yield ti
    ti.reset()
