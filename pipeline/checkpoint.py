"""Checkpoints of a running DEM: the live rows of the engine's fields, contact history included.

A checkpoint is one compressed ``.npz`` file written atomically (temporary file, flushed to
disk, then ``os.replace``); the checkpoint it replaces is kept as ``<name>.prev.npz`` (`previous`). On
resuming, `load_latest` takes the newest readable one: a damaged newest file (a truncated
write, a full disk) is named, removed and passed over for the previous one; when neither can
be read, the run starts afresh (there is nothing to resume) and says so. Temporary files left by a
process killed while writing (``.checkpoint.npz.*.tmp``) are removed. It holds the whole engine state, not only positions and velocities: the sphere fields, the
tangential and rolling contact history of every listed pair (``nb.hist``), the wall-contact
history, the Verlet list itself (order of the neighbours = order of the force sums), its
reference positions and the host counters (list builds, steps, the displacement since the last
build); each field only for the spheres and list entries in use. What a list build rewrites
before reading (the cell grids, the permutation, the previous list) is not kept. Restoring it into a `Simulation` built
from the same scenario continues the run bit for bit: the resumed run performs exactly the
floating-point operations the uninterrupted one would have (tests/test_resume.py).

Clumps and fibres are included (format 2): every Taichi field of the clump and bond storage,
the host lists of `pipeline.bodies.Bodies` and the host state of the `Simulation` (particle
records, removed ids, pending feeds; `Simulation.host_state`), all as plain arrays (the file is
read with ``allow_pickle=False``). A checkpoint is refused (`CheckpointMismatch`) by a
simulation whose scenario or capacities differ (tests/test_checkpoint.py).
"""

from __future__ import annotations

import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_STATE = ("pos", "vel", "omega", "force", "torque", "radius", "inv_mass", "inv_inertia", "mat", "body",
          "chain", "link", "alive", "pid")
# the Verlet list and its reference positions; the grids, the permutation and the previous list
# are rebuilt at every list build before they are read
_NB = ("nbr", "hist", "off", "x_ref", "max_disp2")
_ENGINE = ("wall_hist", "wall_touch", "deck_cand")   # deck_cand: per-sphere deck-contact candidates
FORMAT = 2   # 1: spheres only; 2: + clumps, fibres and the Simulation's host state


class CheckpointMismatch(ValueError):
    """A checkpoint that does not belong to the simulation it is restored into."""


class CheckpointDamaged(ValueError):
    """A checkpoint file that cannot be read (truncated, not a zip archive, arrays missing)."""


def engine_state(sim) -> dict:
    """All arrays of ``sim`` (a `pipeline.dem.Simulation`) needed to continue it exactly."""
    eng = sim.engine
    n, n_pairs = eng.state.n, eng.nb.n_pairs
    # live rows only: spheres [0, n), list entries [0, n_pairs); the rest of each field is
    # never read before it is written again
    live = {"nbr": n_pairs, "hist": n_pairs, "off": n + 1, "x_ref": n, "max_disp2": None}
    out = {f"state.{k}": getattr(eng.state, k).to_numpy()[:n] for k in _STATE}
    out.update({f"nb.{k}": _rows(getattr(eng.nb, k).to_numpy(), live[k]) for k in _NB})
    out.update({f"engine.{k}": _rows(getattr(eng, k).to_numpy(), n, axis=1 if k == "wall_hist" else 0)
                for k in _ENGINE if hasattr(eng, k)})
    ref = getattr(eng, "_deck_ref", None)   # deck pose at the last candidate update
    out["deck_ref"] = np.full(6, np.nan) if ref is None else np.asarray(ref, float)
    out["host"] = np.array([eng.state.n, eng.nb.n_pairs, eng.nb.builds, eng.nb.grows, eng.nb.pair_capacity,
                            int(eng._need_build), eng.steps, sim.step_count], np.int64)
    out["host_f"] = np.array([eng._disp2, sim.time], float)
    out["engine.flags"] = np.array([int(eng.has_bodies), int(getattr(eng, "has_chains", False))],
                                   np.int64)
    out["format"] = np.array(FORMAT, np.int64)
    out.update({f"sig.{k}": v for k, v in signature(sim).items()})
    out.update({f"sim.{k}": v for k, v in sim.host_state().items()})
    return out


def signature(sim) -> dict:
    """What a simulation must share with the one a checkpoint came from (arrays)."""
    import hashlib

    from pipeline.dem import scenario_spheres

    sc = sim.sc
    b = sim.bodies
    mats, rad, pos, vel = scenario_spheres(sc)   # the scenario's spheres at t = 0
    h = hashlib.sha256("\n".join(mats).encode())
    for a in (rad, pos, vel):
        h.update(np.ascontiguousarray(a, float).tobytes())
    return {"capacity": np.array([sim.engine.state.capacity, b.body_capacity, b.bond_capacity],
                                 np.int64),
            "scenario_counts": np.array([len(sc.particles), len(sc.bodies)], np.int64),
            "materials": np.array(list(sc.materials), str),
            "templates": np.array([f"{n}:{t.kind}:{len(t.local_spheres()[1])}"
                                   for n, t in sc.templates.items()], str),
            "dt": np.array(sim.dt, float),
            "grid": np.array([*sim.engine.nb.grid_dims, sim.engine.nb.skin, sim.engine.kill_z],
                             float),
            "periodic": np.array(float(getattr(sim, "period", 0.0))),
            "initial": np.array(h.hexdigest())}


_SIG_WORDS = {"capacity": "sphere, body and bond capacities",
              "scenario_counts": "scenario spheres and bodies", "materials": "materials",
              "templates": "templates", "dt": "time step [s]",
              "grid": "neighbour grid (cells along x, y, z, skin [m], floor z [m]; other regions?)",
              "initial": "hash of the scenario's spheres at t = 0",
              "periodic": "periodic deck width [m] (0 = none)"}


def check_compatible(sim, data) -> None:
    """Raise `CheckpointMismatch` unless ``data`` comes from a simulation like ``sim``."""
    here = signature(sim)
    for k, v in here.items():
        saved = data.get(f"sig.{k}")
        if saved is None and k == "periodic":
            saved = np.array(0.0)   # written before periodic widths existed: none
        if saved is None:
            if int(data.get("format", 1)) >= 2:
                raise CheckpointMismatch(f"checkpoint: no {_SIG_WORDS[k]} recorded")
            continue   # format 1 (sphere runs): checked by the field shapes below
        if saved.shape != v.shape or not np.array_equal(saved, v):
            raise CheckpointMismatch(
                f"checkpoint of another simulation: {_SIG_WORDS[k]} "
                f"{saved.tolist()} in the checkpoint, {v.tolist()} here")


def restore_engine(sim, data) -> None:
    """Put a state from `engine_state` back into a Simulation built from the same scenario.

    ``sim`` is new (built with the same capacities and ``regions``; its ``__init__`` already
    inserted the scenario's bodies): everything is overwritten, records, bodies and pending
    feeds included, so do not schedule the feeds again after restoring (feeds scheduled
    before are replaced by the checkpoint's). The clump and bond hooks are installed when the
    checkpointed run had them. Raises `CheckpointMismatch` (before changing anything) when the
    checkpoint comes from another scenario, time step or capacities.
    """
    eng = sim.engine
    n, n_pairs, builds, grows, cap, need, steps, step_count = (int(v) for v in data["host"])
    check_compatible(sim, data)
    old = int(data.get("format", 1)) < 2
    if old and (eng.has_bodies or getattr(eng, "has_chains", False)):
        raise CheckpointMismatch("checkpoint: format 1 holds sphere runs only, this simulation "
                                 "has clumps or fibres")
    for k in _STATE:
        a, f = data[f"state.{k}"], getattr(eng.state, k)
        if a.shape[0] > f.shape[0] or a.shape[1:len(f.shape)] != f.shape[1:]:
            raise CheckpointMismatch(f"checkpoint of another simulation: sphere field {k} has "
                                     f"shape {a.shape} in the checkpoint, another here")
    host = {k[4:]: v for k, v in data.items() if k.startswith("sim.")}
    if "bodies.bf.count" in host and "bodies.bf.period" not in host:
        host["bodies.bf.period"] = np.array(0.0)   # bond storage of before periodic widths
    if not old:
        try:   # clump and bond storage of other shapes: refused before anything changes
            sim.bodies.check_state({k[7:]: v for k, v in host.items() if k.startswith("bodies.")})
        except ValueError as err:
            raise CheckpointMismatch(f"checkpoint of another simulation: {err}") from err
    if cap != eng.nb.pair_capacity:
        eng.nb._alloc_pairs(cap)
    for k in _STATE:
        _put(getattr(eng.state, k), data[f"state.{k}"])
    for k in _NB:
        _put(getattr(eng.nb, k), data[f"nb.{k}"])
    for k in _ENGINE:
        if hasattr(eng, k):
            _put(getattr(eng, k), data[f"engine.{k}"], axis=1 if k == "wall_hist" else 0)
    if hasattr(eng, "_deck_ref"):
        ref = data["deck_ref"]
        eng._deck_ref = None if np.isnan(ref).any() else np.asarray(ref, float).copy()
    eng.state.n = n
    eng.nb.n_pairs, eng.nb.builds, eng.nb.grows = n_pairs, builds, grows
    eng.nb.index_mirrors()
    eng._need_build = bool(need)
    eng.steps = steps
    eng._disp2 = float(data["host_f"][0])
    sim.step_count = step_count
    sim.time = step_count * sim.dt
    if not old:
        eng.has_bodies, eng.has_chains = (bool(v) for v in data["engine.flags"])
        sim.restore_host_state(host)


def _rows(a: np.ndarray, count, axis=0) -> np.ndarray:
    """The first ``count`` rows of ``a`` along ``axis`` (all of it for None)."""
    return a if count is None else np.take(a, np.arange(count), axis=axis)


def _put(field, a: np.ndarray, axis=0) -> None:
    """Write the saved rows ``a`` into the first rows of ``field`` (along ``axis``), zeros after
    them, as in a field that never held more (checkpoints written whole load as before)."""
    full = np.zeros_like(field.to_numpy())
    if a.shape == full.shape:
        field.from_numpy(a)
        return
    index = [slice(None)] * full.ndim
    index[axis] = slice(0, a.shape[axis])
    full[tuple(index)] = a
    field.from_numpy(full)


def previous(path: str | Path) -> Path:
    """Where the checkpoint before ``path`` is kept: ``checkpoint.npz`` -> ``checkpoint.prev.npz``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def save(path: str | Path, arrays: dict) -> Path:
    """Write ``arrays`` to ``path`` (.npz) atomically; the file it replaces becomes `previous`.

    Order: the new file is written in full under a temporary name and flushed to disk, then
    the current one moves to `previous`, then the new one into place; a process killed at any
    point leaves at least one complete checkpoint (and perhaps a temporary file, see
    `remove_stale`).
    """
    from pipeline.output import atomic_write

    path = Path(path)

    def write(tmp):
        with open(tmp, "wb") as fh:   # a file object: np.savez would append .npz to a name
            np.savez_compressed(fh, **arrays)   # fields are sized for the capacity: mostly zeros
            fh.flush()
            os.fsync(fh.fileno())
        if path.exists():
            os.replace(path, previous(path))

    return atomic_write(path, write)


def load(path: str | Path, required: tuple = ()) -> dict:
    """Read a checkpoint into a dict of arrays; `CheckpointDamaged` (naming the file) when it
    cannot be read or lacks one of the ``required`` arrays."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, zlib.error) as err:
        raise CheckpointDamaged(f"{path}: damaged checkpoint ({type(err).__name__}: {err})") from None
    missing = [k for k in ("host", "host_f", *required) if k not in data]
    if missing:
        raise CheckpointDamaged(f"{path}: damaged checkpoint (no {', '.join(missing)} array)")
    return data


def remove_stale(path: str | Path) -> list[Path]:
    """Remove the temporary files ``.<name>.*.tmp`` that an interrupted `save` of ``path`` left
    (call it only where no other process writes this checkpoint); returns them."""
    path = Path(path)
    stale = sorted(path.parent.glob(f".{path.name}.*.tmp"))
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def discard(path: str | Path) -> None:
    """Remove the checkpoint ``path`` and its `previous`."""
    for p in (Path(path), previous(path)):
        p.unlink(missing_ok=True)


@dataclass(frozen=True)
class Latest:
    """What `load_latest` found.

    Attributes
    ----------
    data : dict or None
        The arrays of the newest readable checkpoint; None when there is none (a fresh start).
    path : Path or None
        The file they came from (``path`` or its `previous`).
    notes : tuple of str
        One line per stale temporary file removed and per damaged file passed over, and what
        follows from it (empty when the newest checkpoint was read, or none exists).
    """

    data: dict | None
    path: Path | None
    notes: tuple = ()


def load_latest(path: str | Path, required: tuple = ()) -> Latest:
    """The newest readable checkpoint of ``path``: ``path`` itself, else its `previous`.

    Stale temporary files are removed first (`remove_stale`). A damaged file is named in
    ``notes`` and removed (so that the next `save` keeps the good previous one); when both are
    damaged, ``data`` is None and ``notes`` says that the run starts afresh (nothing readable is
    left to resume from: a fresh start is what the user would have to do by hand).
    """
    path = Path(path)
    notes = [f"removed the temporary file {p} of an interrupted checkpoint write" for p in remove_stale(path)]
    damaged = []
    for p in (path, previous(path)):
        if not p.is_file():
            continue
        try:
            data = load(p, required)
        except CheckpointDamaged as err:
            p.unlink()   # unusable; gone, a later save does not move it over a good previous one
            damaged.append(p)
            notes.append(f"{err}; removed")
            continue
        if damaged:
            notes.append(f"continuing from the previous checkpoint {p} (t = {float(data['host_f'][1]):.4g} s)")
        return Latest(data, p, tuple(notes))
    if damaged:
        notes.append("no readable checkpoint is left: the run starts afresh from t = 0")
    return Latest(None, None, tuple(notes))
