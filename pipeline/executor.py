"""Run independent jobs (DEM runs of a study, variants of a sweep) locally or on Dask.

A job is a named call ``func(folder, **kwargs)`` that writes its results into its own
``folder`` and returns a small JSON-able dict (or None).  :func:`run_jobs` runs a list of them:

* locally, in parallel (default), each job in a fresh ``spawn``-ed process of its own: a
  fork-based pool can hang after ``ti.init`` in the parent; with spawn every worker starts
  clean and a job that needs Taichi calls ``kernels`` ``init_taichi`` itself;
* on a Dask distributed cluster when a scheduler address (``tcp://host:8786``) or a
  ``distributed.Client`` is given (the optional extra ``screenlab[dask]``; imported only then).
  The job folders must then be on a file system that the workers and this process share.

A finished job leaves a completion marker ``folder/DONE.json`` (written atomically after the
job returned, with its result and provenance: job key, host, pid, start/finish time, wall time,
package versions).  A job whose marker exists with the same key (a hash of the function name,
its arguments and the contents of the files it names as inputs) is never recomputed; a marker
with another key (the job's inputs changed) is stale and the job runs again.  An interrupted job has no marker and runs again.  A job that
raises is reported by name (:class:`JobError`) after all other jobs have finished, and its
folder keeps ``FAILED.txt``: the error on the first line, then the job, host and time, then
the traceback (:func:`failed_runs` lists them; the file goes when the job next runs).

Sweeps
======
A study may hold a ``sweep:`` section expanding any dotted key over a list or a range::

    sweep:
      mode: product                 # or zip (equal lengths, taken element by element)
      parameters:
        exciters[0].frequency_hz: [55.0, 60.5, 66.0]
        deck.inclination_deg: {start: 10, stop: 20, step: 5}     # 10, 15, 20 (stop included)
        exciters[0].mass_radius: {start: 0.02, stop: 0.03, num: 3}   # linspace, ends included

:func:`expand_sweep` returns one :class:`Variant` per combination: the config with those
values set (and without ``sweep``) and a folder-safe name such as
``frequency_hz-55__inclination_deg-10``.  Keys must already exist in the study (a typo is an
error, not a new key); ``a.b[2].c`` and ``a.b.2.c`` both index lists.
"""

from __future__ import annotations

import copy
import datetime as _dt
import hashlib
import importlib
import itertools
import json
import math
import os
import re
import socket
import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from pipeline.config import ConfigError, check_keys, parse_key_path, set_key_path

MARKER = "DONE.json"
FAILED = "FAILED.txt"
MAX_VARIANTS = 10000
DASK_MISSING = "needs dask and distributed, which are not installed: pip install 'screenlab[dask]'"


def require_dask() -> None:
    """ConfigError (``--scheduler``, one line) unless the optional Dask extra is installed."""
    try:
        import dask  # noqa: F401
        import distributed  # noqa: F401
    except ImportError:
        raise ConfigError("--scheduler", DASK_MISSING) from None


class JobError(RuntimeError):
    """One or more jobs failed; ``str(error)`` names each failed job and its error."""

    def __init__(self, failed: list["JobResult"]):
        self.failed = failed
        parts = [f"job '{r.name}' failed: {r.error}" for r in failed]
        super().__init__("; ".join(parts))


# ----------------------------------------------------------------------------- jobs
def _func_path(func: str | Callable) -> str:
    if isinstance(func, str):
        if ":" not in func:
            raise ConfigError("job.func", f"must be 'module:function', got {func!r}")
        return func
    qual = getattr(func, "__qualname__", "")
    if "<" in qual or not getattr(func, "__module__", None):
        raise ConfigError("job.func", f"{func!r} is not a module-level function (a worker must import it)")
    return f"{func.__module__}:{qual}"


def resolve(path: str) -> Callable:
    """The function named ``module:function``."""
    module, _, name = path.partition(":")
    obj = importlib.import_module(module)
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


@dataclass(frozen=True)
class Job:
    """``func(folder, **kwargs)``; ``func`` is a module-level function or ``"module:function"``.

    kwargs must be JSON-serialisable (they are hashed into the job key and recorded).
    ``inputs`` are files the job reads (a study and its materials file): their contents are part
    of the key, so a finished job whose input files changed since is run again.
    """

    name: str
    func: str
    folder: Path
    kwargs: dict = field(default_factory=dict)
    inputs: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "func", _func_path(self.func))
        object.__setattr__(self, "folder", Path(self.folder).absolute())  # a Dask worker has another cwd
        if not self.name or not re.fullmatch(r"[A-Za-z0-9._=+-]+", self.name):
            raise ConfigError("job.name", f"{self.name!r}: use letters, digits and . _ = + - only")

    def key(self) -> str:
        """SHA-256 of the function path, the canonical JSON of the arguments and, if the job has
        ``inputs``, each input file's SHA-256 (`file_digest`)."""
        ident = {"func": self.func, "kwargs": self.kwargs}
        if self.inputs:
            ident["inputs"] = self.input_digests()
        try:
            text = json.dumps(ident, sort_keys=True, default=str)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"job {self.name}.kwargs", f"must be JSON-serialisable ({exc})") from None
        return hashlib.sha256(text.encode()).hexdigest()

    def input_digests(self) -> dict:
        """Path -> `file_digest` of each of ``inputs``."""
        return {str(p): file_digest(p) for p in self.inputs}


def file_digest(path) -> str:
    """SHA-256 of a file's bytes (hex), or ``"missing"``."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except FileNotFoundError:
        return "missing"


@dataclass(frozen=True)
class JobResult:
    """What happened to one job: status ``done``, ``skipped`` (marker found) or ``failed``."""

    name: str
    status: str
    folder: Path
    result: Any = None
    wall_s: float = 0.0
    error: str | None = None
    traceback: str | None = None


def finished(job: Job) -> dict | None:
    """The job's completion marker if it exists and matches the job's key, else None."""
    path = job.folder / MARKER
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if data.get("key") == job.key() else None


def execute(job: Job) -> JobResult:
    """Run one job in this process (the worker side); never raises for a job's own error."""
    from pipeline import output

    done = finished(job)
    if done is not None:
        return JobResult(job.name, "skipped", job.folder, done.get("result"), done.get("wall_s", 0.0))
    started = _dt.datetime.now(_dt.timezone.utc)
    t0 = time.perf_counter()
    key = job.key()   # of the inputs as the job reads them, should they change while it runs
    inputs = job.input_digests()
    try:
        job.folder.mkdir(parents=True, exist_ok=True)
        (job.folder / FAILED).unlink(missing_ok=True)   # an earlier failure: this try replaces it
        result = resolve(job.func)(job.folder, **job.kwargs)
        wall = time.perf_counter() - t0
        try:
            json.dumps(result, default=output._jsonable)
        except (TypeError, ValueError):
            raise TypeError(f"the job returned {type(result).__name__}, not a JSON-serialisable dict") from None
        record = {"job": job.name, "key": key, "func": job.func, "kwargs": job.kwargs, "inputs": inputs,
                  "result": result,
                  "wall_s": wall, "started_utc": started.isoformat(timespec="seconds"),
                  "finished_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                  "host": socket.gethostname(), "pid": os.getpid(), "versions": output.versions()}
        # last, atomically: the job is complete (str() for paths among the arguments)
        output.write_text(job.folder / MARKER, json.dumps(record, indent=2, default=lambda v: _json_default(v)) + "\n")
        return JobResult(job.name, "done", job.folder, result, wall)
    except Exception as exc:  # reported with the job's name by run_jobs
        return JobResult(job.name, "failed", job.folder, None, time.perf_counter() - t0,
                         f"{type(exc).__name__}: {exc}", traceback.format_exc())


def write_failure(r: JobResult) -> Path:
    """``FAILED.txt`` of a failed job in its folder: the error, where and when, the traceback."""
    from pipeline import output

    when = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    text = (f"{r.error}\njob '{r.name}' ({r.folder}) failed after {r.wall_s:.1f} s; recorded {when}\n\n"
            f"{r.traceback or '(no traceback: the worker process was lost)'}\n")
    return output.write_text(Path(r.folder) / FAILED, text)


def failed_runs(root: str | Path) -> dict[str, str]:
    """Folder name -> error line of every job folder under ``root`` that holds ``FAILED.txt``
    (e.g. a study's ``runs`` folder), sorted by name; the traceback is in that file."""
    out = {}
    for path in sorted(Path(root).glob(f"*/{FAILED}")):
        try:
            out[path.parent.name] = path.read_text().splitlines()[0]
        except (OSError, IndexError):
            out[path.parent.name] = f"(unreadable {path})"
    return out


def _json_default(value):
    from pipeline import output

    try:
        return output._jsonable(value)
    except TypeError:
        return str(value)


def run_jobs(jobs: list[Job], workers: int | None = None, scheduler: Any = None,
             raise_on_failure: bool = True, log: Callable[[str], None] | None = None) -> list[JobResult]:
    """Run ``jobs``, skipping finished ones; results in the order of ``jobs``.

    Parameters
    ----------
    jobs : independent jobs with unique names and folders
    workers : local processes (default: min(pending jobs, CPU count)); 0 runs them one after
        another in this process (for debugging)
    scheduler : Dask scheduler address or ``distributed.Client``; None runs locally
    raise_on_failure : raise :class:`JobError` naming every failed job (after all finished)
    log : called with one line per job as it finishes (e.g. ``print``)
    """
    names = [j.name for j in jobs]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ConfigError("jobs", f"duplicate job names: {', '.join(sorted(dup))}")
    folders = [j.folder.resolve() for j in jobs]
    if len(set(folders)) != len(folders):
        raise ConfigError("jobs", "two jobs share one output folder")
    log = log or (lambda line: None)
    results: dict[str, JobResult] = {}
    pending = []
    for job in jobs:
        done = finished(job)
        if done is not None:
            results[job.name] = JobResult(job.name, "skipped", job.folder, done.get("result"), done.get("wall_s", 0.0))
            log(f"{job.name}: already finished ({job.folder / MARKER})")
        else:
            pending.append(job)

    def note(r: JobResult):
        results[r.name] = r
        where = ""
        if r.status == "failed":
            try:
                where = f"; traceback in {write_failure(r)}"
            except OSError as exc:   # the job's folder is gone or read-only: still report the job
                where = f"; traceback not kept ({exc})"
        log(f"{r.name}: {r.status} in {r.wall_s:.1f} s" + (f" ({r.error}{where})" if r.error else ""))

    if pending and scheduler is not None:
        _run_dask(pending, scheduler, note)
    elif pending and workers == 0:
        for job in pending:
            note(execute(job))
    elif pending:
        _run_local(pending, workers or min(len(pending), os.cpu_count() or 1), note)
    out = [results[j.name] for j in jobs]
    failed = [r for r in out if r.status == "failed"]
    if failed and raise_on_failure:
        raise JobError(failed)
    return out


def _run_local(pending: list[Job], n: int, note: Callable[[JobResult], None]) -> None:
    """``n`` jobs at a time, each in a fresh spawned process (a one-worker pool per job: each DEM
    run does its own ti.init with nothing left over; the same on every Python version, where
    a shared pool's ``max_tasks_per_child`` needs Python 3.11)."""
    import multiprocessing
    import time
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = multiprocessing.get_context("spawn")
    queue, running = list(pending), {}   # future -> (job, its pool, start time)
    try:
        while queue or running:
            while queue and len(running) < n:
                job = queue.pop(0)
                pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx)
                running[pool.submit(execute, job)] = (job, pool, time.monotonic())
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in done:
                job, pool, start = running.pop(fut)
                pool.shutdown(wait=True)
                try:
                    note(fut.result())
                except Exception as exc:  # the worker process itself died (killed, out of memory)
                    note(JobResult(job.name, "failed", job.folder, None, time.monotonic() - start,
                                   f"worker lost: {type(exc).__name__}: {exc}"))
    finally:
        for _, pool, _ in running.values():   # interrupted (Ctrl-C): queued jobs do not start
            pool.shutdown(wait=False, cancel_futures=True)


def _run_dask(pending: list[Job], scheduler: Any, note: Callable[[JobResult], None]) -> None:
    require_dask()
    from distributed import Client, as_completed

    own = not isinstance(scheduler, Client)
    try:
        client = Client(scheduler, set_as_default=False, timeout="20s") if own else scheduler
    except OSError as exc:
        raise ConfigError("--scheduler", f"cannot reach Dask scheduler {scheduler!r} ({exc})") from None
    try:
        futures = {client.submit(execute, job, key=f"screenlab-{job.name}-{uuid.uuid4().hex[:8]}", pure=False): job
                   for job in pending}
        for fut in as_completed(list(futures), loop=client.loop):
            job = futures[fut]
            try:
                note(fut.result())
            except Exception as exc:  # lost worker, unpicklable result
                note(JobResult(job.name, "failed", job.folder, None, 0.0, f"dask: {type(exc).__name__}: {exc}"))
    finally:
        if own:
            client.close()


# ----------------------------------------------------------------------------- sweeps
@dataclass(frozen=True)
class Variant:
    """One combination of a sweep: its name, the swept values and the resulting config."""

    name: str
    values: dict
    config: dict


def set_dotted(config: dict, key: str, value: Any, where: str = "sweep") -> None:
    """Set an existing entry ``a.b[0].c`` (or ``a.b.0.c``) of a nested mapping in place."""
    set_key_path(config, parse_key_path(key, where), value, where)


def _values(spec: Any, where: str) -> list:
    if isinstance(spec, list):
        if not spec:
            raise ConfigError(where, "an empty list")
        return spec
    if isinstance(spec, dict):
        check_keys(spec, {"start", "stop", "step", "num"}, where)
        if "start" not in spec or "stop" not in spec or (("step" in spec) == ("num" in spec)):
            raise ConfigError(where, "a range needs start, stop and exactly one of step, num")
        nums = {k: spec[k] for k in spec}
        for k, v in nums.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{where}.{k}", f"must be a number, got {v!r}")
        a, b = nums["start"], nums["stop"]
        if "num" in nums:
            n = nums["num"]
            if not isinstance(n, int) or n < 1:
                raise ConfigError(f"{where}.num", f"must be a positive integer, got {n!r}")
            return [a] if n == 1 else [a + (b - a) * i / (n - 1) for i in range(n)]
        step = nums["step"]
        if step == 0 or (b - a) * step < 0:
            raise ConfigError(f"{where}.step", f"{step!r} does not lead from {a!r} to {b!r}")
        n = int(math.floor((b - a) / step + 1e-9)) + 1
        if n > MAX_VARIANTS:
            raise ConfigError(where, f"{n} values; at most {MAX_VARIANTS}")
        ints = all(isinstance(v, int) for v in (a, b, step))
        return [a + i * step if ints else round(a + i * step, 12) for i in range(n)]
    raise ConfigError(where, f"must be a list of values or a range {{start, stop, step|num}}, got {spec!r}")


def _label(value: Any) -> str:
    text = f"{value:g}" if isinstance(value, float) else str(value)
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", text)


def expand_sweep(config: dict, where: str = "sweep") -> list[Variant]:
    """The variants of a study's ``sweep:`` section (one unchanged variant ``base`` if none)."""
    section = config.get("sweep")
    base = {k: v for k, v in config.items() if k != "sweep"}
    if section is None:
        return [Variant("base", {}, copy.deepcopy(base))]
    if not isinstance(section, dict):
        raise ConfigError(where, "must be a mapping with mode and parameters")
    check_keys(section, {"mode", "parameters"}, where)
    mode = section.get("mode", "product")
    if mode not in ("product", "zip"):
        raise ConfigError(f"{where}.mode", f"must be product or zip, got {mode!r}")
    params = section.get("parameters")
    if not isinstance(params, dict) or not params:
        raise ConfigError(f"{where}.parameters", "must map at least one dotted key to a list or range")
    keys = list(params)
    lists = [_values(params[k], f"{where}.parameters.{k}") for k in keys]
    for k in keys:  # every key must exist before anything is expanded
        set_dotted(copy.deepcopy(base), k, None, f"{where}.parameters.{k}")
    if mode == "zip":
        lengths = {len(v) for v in lists}
        if len(lengths) > 1:
            raise ConfigError(f"{where}.parameters", "zip needs lists of equal length, got "
                              + ", ".join(f"{k}: {len(v)}" for k, v in zip(keys, lists)))
        combos = list(zip(*lists))
    else:
        total = math.prod(len(v) for v in lists)
        if total > MAX_VARIANTS:
            raise ConfigError(f"{where}.parameters", f"{total} combinations; at most {MAX_VARIANTS}")
        combos = list(itertools.product(*lists))
    leaves = [str(parse_key_path(k, where)[-1]) for k in keys]
    short = [leaf if leaves.count(leaf) == 1 else re.sub(r"[^A-Za-z0-9]+", "_", k) for k, leaf in zip(keys, leaves)]
    variants, seen = [], set()
    for combo in combos:
        cfg = copy.deepcopy(base)
        for k, v in zip(keys, combo):
            set_dotted(cfg, k, v, f"{where}.parameters.{k}")
        name = "__".join(f"{s}-{_label(v)}" for s, v in zip(short, combo))
        if name in seen:
            raise ConfigError(f"{where}.parameters", f"two variants are both named {name!r} (repeated values?)")
        seen.add(name)
        variants.append(Variant(name, dict(zip(keys, combo)), cfg))
    return variants


def variant_jobs(variants: list[Variant], func: str | Callable, out: str | Path, **common) -> list[Job]:
    """One job per variant: ``func(out/<variant name>, config=<variant config>, **common)``."""
    return [Job(v.name, func, Path(out) / v.name, {"config": v.config, **common}) for v in variants]
