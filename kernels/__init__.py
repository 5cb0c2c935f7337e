"""Taichi kernels only: DEM state, contact laws, neighbour search, integration, deck geometry.

Nothing here does file I/O or printing. Taichi is initialised only by `init_taichi`,
never at import time.

Field updates are written ``f[i] = f[i] + x``, never ``f[i] += x``. Taichi compiles an
augmented assignment to a field element as an atomic add unless the index is the parallel
loop's own, which it is not in the loops of a team of threads
(`kernels.engine.Engine._steps_team`): there each f64 component became a compare-and-swap
loop, a locked instruction that also stalls the loads around it (15 % of a step on the
standard bench bed, docs/benchmarks.md). Where threads do share a value (counters, the
largest displacement) the atomic is spelt out: ``ti.atomic_add``, ``ti.atomic_max``.
"""

from __future__ import annotations

import os

_ARCHS = ("cpu", "gpu", "cuda", "vulkan", "metal")


QUICK_COMPILE_ENV = "SCREENLAB_QUICK_COMPILE"


class LoopMode:
    """How the outer loops of the kernels that run between steps (list builds, accounting
    checks, output rows) are compiled: ``serial`` (set by `init_taichi`) when Taichi runs on
    one CPU thread. A parallel loop is handed to Taichi's thread pool even then, which costs
    about 80 us per loop on the development machine, more than most of these loops' work; a
    serial loop runs inline. The loops are order-independent, so the results are the same bits.
    Kernels read it when they compile (``ti.loop_config(serialize=LOOPS.serial)``), and Taichi's
    kernel cache keeps the two kinds apart."""

    serial = False


LOOPS = LoopMode()


def init_taichi(arch="cpu", threads=None, debug=False, cache_dir=None, quick_compile=None):
    """Initialise Taichi once for this process (the only place that calls ``ti.init``).

    Parameters
    ----------
    arch : {"cpu", "gpu", "cuda", "vulkan", "metal"}
        Backend. ``cpu`` is the default and the one the tests use.
    threads : int or None
        CPU threads (``cpu_max_num_threads``); None lets Taichi choose (all cores).
    debug : bool
        Taichi debug mode: bounds checks on every field access (slow, for tests of kernels).
    cache_dir : str or None
        Offline kernel cache folder; None uses Taichi's default (``~/.cache/taichi``).
        A warm cache cuts compilation from ~10 s to ~1 s (docs/benchmarks.md).
    quick_compile : bool or None
        Taichi's advanced IR optimisation off: kernels compile about 3x faster and run about
        1.3x slower, with the same results bit for bit (docs/benchmarks.md). For short runs
        and the tests. None reads the environment variable ``SCREENLAB_QUICK_COMPILE``
        (``1`` = on), so that worker processes follow their parent.

    Notes
    -----
    Default float is f64: an all-f32 build saves 3 % of a step on the standard bench bed
    (docs/benchmarks.md, "Precision"), and f32 positions lose a 1e-6 m overlap on a 1.5 m
    deck. Call ``ti.reset()`` before re-initialising.

    Fast math is off: with it, LLVM may reassociate and contract floating-point operations
    differently in differently shaped loops, so the one-launch and the per-step paths of
    `kernels.engine.Engine.advance` (and the same code on another CPU) part after a few
    thousand steps. Without it they agree bit for bit, at no measured cost
    (docs/benchmarks.md).

    Taichi's CPU pass ``make_cpu_multithreading_loop`` is off. That pass makes a loop
    of fewer than 512 iterations a single task, so the team of threads of
    `kernels.engine.Engine._steps_team`, one iteration per thread, would run on one thread.
    Without the pass, each loop's tasks are sized by Taichi's runtime (``ti.loop_config``).
    """
    import taichi as ti

    if arch not in _ARCHS:
        raise ValueError(f"arch: unknown Taichi backend {arch!r}, expected one of {_ARCHS}")
    kwargs = dict(
        arch=getattr(ti, arch),
        default_fp=ti.f64,
        default_ip=ti.i32,
        debug=bool(debug),
        offline_cache=True,
        fast_math=False,
        make_cpu_multithreading_loop=False,
        log_level=ti.WARN,
    )
    if quick_compile is None:
        quick_compile = os.environ.get(QUICK_COMPILE_ENV, "") == "1"
    if quick_compile:
        kwargs["advanced_optimization"] = False
    if threads is not None and arch == "cpu":
        kwargs["cpu_max_num_threads"] = int(threads)
    LOOPS.serial = arch == "cpu" and threads is not None and int(threads) == 1
    if cache_dir is not None:
        os.makedirs(cache_dir, exist_ok=True)
        kwargs["offline_cache_file_path"] = str(cache_dir)
    ti.init(**kwargs)
    return ti
