"""Checkpoints of simulations with clumps and fibres (pipeline/checkpoint.py): a run stopped,
written to disk, read back into a new Simulation of the same scenario and continued equals the
run done in one go, bit for bit (every engine, clump and bond field, the output rows and the
particle table), through removals, frozen clumps, broken bonds, re-sorts and feeds on both
sides of the checkpoint. A checkpoint of another scenario is refused."""

import numpy as np
import pandas as pd
import pytest

from dem_beads import bead_materials
from pipeline import checkpoint as CK
from pipeline.dem import Simulation
from pipeline.scenario import parse_scenario

R = 0.003
BOX = ([-0.03, -0.03, 0.008], [0.03, 0.03, 0.02])   # feed box above the bed [m]
CAPS = dict(capacity=120, body_capacity=10, bond_capacity=30, regions=list(BOX))


def scenario(n_free=4, kinds=("db", "rt", "weak", "strong"), templates=None, x0=-0.02):
    """Free spheres, two dumbbells (kind clump), a tap root (kind root), a weak fibre that
    breaks and a strong one (the bodies of template ``kinds``; templates ``templates``, default
    ``kinds``), on a deck vibrating vertically (0.1 mm at 40 Hz, Gamma = 0.64: the bed stays
    in contact). The free spheres: a row of three touching from x = x0 [m], a fourth on top of
    the first two."""
    dumbbell = {"kind": "clump", "material": "bead",
                "spheres": [{"position": [0, 0, 0], "radius": R},
                            {"position": [0.004, 0, 0], "radius": R}]}
    fibre = {"kind": "fibre", "material": "bead", "length": 0.012, "diameter": 0.002,
             "segments": 5, "bond_damping": 0.3}
    names = kinds if templates is None else templates
    templates = {"db": dumbbell,
                 "rt": {"kind": "root", "material": "bead", "length": 0.016,
                        "head_radius": 0.003, "tip_radius": 0.0015},
                 "weak": dict(fibre, strength=2e3), "strong": fibre}
    row = [[x0 + 2 * R * k, 0.012, R] for k in range(3)]       # touching, on the deck
    top = [x0 + R, 0.012, R + np.sqrt(3) * R * 0.999]          # resting on spheres 0 and 1
    free = [{"material": "bead", "radius": R, "position": p, "velocity": [0.02 * k, -0.05, 0]}
            for k, p in enumerate((row + [top])[:n_free])]
    bodies = [{"template": "db", "position": [-0.01, -0.006, R + 0.0002], "velocity": [0.05, 0, 0]},
              {"template": "db", "position": [0.002, -0.006, R + 0.0002],
               "orientation": {"euler_deg": [0, 10, 40]}, "angular_velocity": [0, 0, 5]},
              {"template": "rt", "position": [0.012, 0.004, 0.0035]},
              {"template": "weak", "position": [-0.008, 0.004, 0.0042],
               "orientation": {"euler_deg": [0, 30, 0]}, "velocity": [0, 0, -0.8]},
              {"template": "strong", "position": [0.0, 0.02, 0.0012],
               "orientation": {"euler_deg": [0, 0, 30]}}]
    motion = {"harmonics": [{"dof": "z", "amplitude": 0.0001, "frequency_hz": 40.0,
                             "phase_rad": -np.pi / 2}]}
    data = {"dem": {"duration": 0.01, "rayleigh_fraction": 0.1, "output_interval": 0.01,
                    "gravity": [0, 0, -9.81], "resort_every": 1, "skin": 0.0003},
            **bead_materials(e=0.5, mu=0.5, mu_r=0.01),
            "deck": {"material": "steel", "length": 0.08, "width": 0.08, "side_walls": True,
                     "motion": motion},
            "templates": {k: templates[k] for k in names},
            "particles": free + [b for b in bodies if b["template"] in kinds]}
    return parse_scenario(data)


def _ids(sim, species):
    t = sim.particle_table()
    return [int(i) for i in t.loc[t["species"] == species, "id"]]


def _script(sim, at_checkpoint):
    """Feeds on both sides of the checkpoint, removals before it (dropped rows and a frozen
    clump with its row kept) and after it (`_after_checkpoint`); ``at_checkpoint(sim)`` is
    called at step 300."""
    sim.add_feed([0.0005, 0.0022], "db", 2, *BOX, velocity=(0, 0, -0.3), seed=5)
    sim.add_feed([0.002], "weak", 1, *BOX, seed=9)
    sim.advance(150)
    db = _ids(sim, "db")
    sim.remove([db[0], _ids(sim, "strong")[0]])        # rows dropped (keep_rows False)
    sim.remove(_ids(sim, "rt"), keep_rows=True)        # frozen, as advance freezes clumps
    sim.advance(150)
    return _after_checkpoint(at_checkpoint(sim))


def _after_checkpoint(sim):
    sim.advance(120)
    sim.remove([_ids(sim, "db")[1], _ids(sim, "weak")[0]])   # through the restored lists
    sim.advance(130)
    return sim


def test_resumed_clumps_and_fibres_equal_the_run_done_in_one_go(taichi, tmp_path):
    """Run A goes on after writing its checkpoint at step 300 (reading the fields changes
    nothing); run B is a new Simulation of the same scenario restored from that file. After 250
    more steps every array of both (engine_state: sphere, neighbour-list, clump and bond fields
    and the host state), the output rows and the particle table are identical."""
    seen = {}

    def checkpoint(sim):
        seen.update(step=sim.step_count, broken=int(sim.bodies.bf.n_broken[None]),
                    feeds=len(sim._feeds), path=CK.save(tmp_path / "ck.npz", CK.engine_state(sim)))
        return sim

    sim_a = _script(Simulation(scenario(), **CAPS), checkpoint)
    # the checkpoint held what it must: broken bonds, pending feeds, tangential contact
    # history, spheres re-sorted (pid != row)
    assert seen["step"] == 300 and seen["broken"] > 0 and seen["feeds"] == 2
    data = CK.load(seen["path"])
    n, n_pairs = (int(v) for v in data["host"][:2])
    assert np.any(data["nb.hist"][:n_pairs] != 0)
    assert not np.array_equal(data["state.pid"][:n], np.arange(n))
    sim_b = Simulation(scenario(), **CAPS)
    before = sim_b.engine.state.pos.to_numpy()
    CK.restore_engine(sim_b, data)
    assert not np.array_equal(before, sim_b.engine.state.pos.to_numpy())   # it moved on
    _after_checkpoint(sim_b)
    assert len(sim_b.feed_ids) == 3 and sim_b.bodies.cf.count[None] > 0
    assert sim_b.bodies.frozen and sim_b._dropped
    fa, fb = CK.engine_state(sim_a), CK.engine_state(sim_b)
    assert fa.keys() == fb.keys()
    differ = [k for k in fa if not np.array_equal(fa[k], fb[k], equal_nan=fa[k].dtype.kind == "f")]
    assert not differ, differ
    for k in ("pos", "vel", "omega", "force", "torque", "alive", "pid", "body", "chain"):
        assert np.array_equal(getattr(sim_a.engine.state, k).to_numpy(),
                              getattr(sim_b.engine.state, k).to_numpy()), k
    ra, rb = sim_a.snapshot(), sim_b.snapshot()
    assert ra.keys() == rb.keys()
    for k in ra:
        assert np.array_equal(ra[k], rb[k]), k
    pd.testing.assert_frame_equal(sim_a.particle_table(), sim_b.particle_table(), check_exact=True)
    assert sim_a.feed_ids == sim_b.feed_ids
    # not trivial: removed ones have no rows, the frozen root keeps its row, bonds broke
    gone = {_ids(sim_a, "db")[0], _ids(sim_a, "strong")[0]}
    assert not gone & set(ra["id"]) and set(_ids(sim_a, "rt")) <= set(ra["id"])
    assert sim_a.bodies.bf.n_broken[None] >= seen["broken"]


def test_resumed_team_of_threads_equals_the_run_done_in_one_go(tmp_path):
    """The settling bead bed on two threads, where the team does the list builds between the
    host's re-sorts (every fifth build): a run restored from its checkpoint at step 1500, with
    tangential histories in its list, gives the state of the run done in one go after 900
    more steps. So the team starts from the restored list and deck pose, not from the fresh
    engine's."""
    import taichi as ti
    from kernels import init_taichi
    from test_dem_engine import bed

    sc = bed(count=120, resort_every=5, top=0.015)
    init_taichi(threads=2)
    try:
        sim_a = Simulation(sc)
        sim_a.engine.team_min_spheres = 0
        sim_a.advance(1500)
        data = CK.load(CK.save(tmp_path / "ck.npz", CK.engine_state(sim_a)))
        n_pairs = int(data["host"][1])
        assert np.any(data["nb.hist"][:n_pairs] != 0)
        sim_a.advance(900)
        sim_b = Simulation(sc)
        sim_b.engine.team_min_spheres = 0
        CK.restore_engine(sim_b, data)
        sim_b.advance(900)
        assert sim_a.engine.team == 2 and sim_a.engine.launches < sim_a.engine.nb.builds / 2
        fa, fb = CK.engine_state(sim_a), CK.engine_state(sim_b)
        differ = [k for k in fa
                  if not np.array_equal(fa[k], fb[k], equal_nan=fa[k].dtype.kind == "f")]
        assert not differ, differ
    finally:
        ti.reset()


def test_checkpoint_of_another_scenario_is_refused(taichi, tmp_path):
    """Other particle counts, other initial positions or other capacities: refused with the
    reason, nothing changed (spheres only: the check does not depend on the bodies, and it compiles less)."""
    sim = Simulation(scenario(n_free=4, kinds=()), capacity=20)
    sim.advance(5)
    path = CK.save(tmp_path / "ck.npz", CK.engine_state(sim))
    other = Simulation(scenario(n_free=3, kinds=()), capacity=20)
    pos = other.engine.state.pos.to_numpy()
    with pytest.raises(CK.CheckpointMismatch,
                       match=r"scenario spheres and bodies \[4, 0\] in the checkpoint, \[3, 0\] here"):
        CK.restore_engine(other, CK.load(path))
    assert np.array_equal(pos, other.engine.state.pos.to_numpy())   # refused before any change
    assert other.step_count == 0 and len(other.records) == 3
    moved = Simulation(scenario(n_free=4, kinds=(), x0=-0.0201), capacity=20)  # same counts
    with pytest.raises(CK.CheckpointMismatch, match="hash of the scenario's spheres"):
        CK.restore_engine(moved, CK.load(path))
    roomier = Simulation(scenario(n_free=4, kinds=()), capacity=200)   # 256 rows, not 64
    with pytest.raises(CK.CheckpointMismatch, match=r"capacities \[64, 1, 1\] in the checkpoint, "
                                                    r"\[256, 1, 1\] here"):
        CK.restore_engine(roomier, CK.load(path))


def test_bodies_fed_before_the_checkpoint_are_hooked_after_restore(taichi, tmp_path):
    """A scenario with no bodies at t = 0 (its new Simulation computes no clumps or bonds): a
    clump and a fibre fed before the checkpoint are integrated after the restore exactly as in
    the run that goes on."""
    sc = scenario(n_free=4, kinds=(), templates=("db", "weak"))
    low = ([-0.025, -0.025, 0.004], [0.025, 0.025, 0.018])
    caps = CAPS   # the shapes of the first test: its compiled kernels are reused
    sim_a = Simulation(sc, **caps)
    sim_a.add_feed([0.0], "db", 1, *low, velocity=(0, 0, -2.0), seed=1)
    sim_a.add_feed([0.0], "weak", 1, *low, velocity=(0, 0, -2.0), seed=2)
    sim_a.advance(100)
    path = CK.save(tmp_path / "ck.npz", CK.engine_state(sim_a))
    sim_b = Simulation(sc, **caps)
    assert sim_b.engine.body_steps is None and sim_a.engine.body_steps is not None
    CK.restore_engine(sim_b, CK.load(path))
    assert sim_b.engine.body_steps is not None and sim_b.engine.has_bodies and sim_b.engine.has_chains
    for s in (sim_a, sim_b):
        s.advance(150)
    ra, rb = sim_a.snapshot(), sim_b.snapshot()
    assert list(ra["id"]) == [0, 1, 2, 3, 4, 5]
    for k in ra:
        assert np.array_equal(ra[k], rb[k]), k
    fa, fb = CK.engine_state(sim_a), CK.engine_state(sim_b)
    differ = [k for k in fa if not np.array_equal(fa[k], fb[k], equal_nan=fa[k].dtype.kind == "f")]
    assert not differ, differ
    pd.testing.assert_frame_equal(sim_a.particle_table(), sim_b.particle_table(), check_exact=True)


# ----------------------------------------------------------------------------- damaged files
def _arrays(t):
    return {"host": np.arange(8, dtype=np.int64), "host_f": np.array([0.0, t]), "key": np.array("job")}


def test_save_keeps_the_previous_checkpoint_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "checkpoint.npz"
    CK.save(path, _arrays(0.1))
    assert not CK.previous(path).exists()
    CK.save(path, _arrays(0.2))
    assert CK.previous(path) == tmp_path / "checkpoint.prev.npz"
    assert CK.load(path)["host_f"][1] == 0.2 and CK.load(CK.previous(path))["host_f"][1] == 0.1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.npz", "checkpoint.prev.npz"]
    latest = CK.load_latest(path)
    assert latest.path == path and latest.notes == () and latest.data["host_f"][1] == 0.2


def test_truncated_checkpoint_falls_back_to_the_previous_one(tmp_path):
    path = tmp_path / "checkpoint.npz"
    CK.save(path, _arrays(0.1))
    CK.save(path, _arrays(0.2))
    path.write_bytes(path.read_bytes()[:200])                 # a write cut short
    stale = tmp_path / ".checkpoint.npz.k3j9.tmp"             # a killed write's temporary file
    stale.write_bytes(b"\0" * 10)
    other = tmp_path / ".particles.parquet.k3j9.tmp"         # not a checkpoint's: left alone
    other.write_bytes(b"x")
    latest = CK.load_latest(path, required=("key",))
    assert latest.path == CK.previous(path) and latest.data["host_f"][1] == 0.1
    assert latest.notes[0] == f"removed the temporary file {stale} of an interrupted checkpoint write"
    assert latest.notes[1].startswith(f"{path}: damaged checkpoint (BadZipFile")
    assert latest.notes[2] == f"continuing from the previous checkpoint {CK.previous(path)} (t = 0.1 s)"
    assert not stale.exists() and other.exists() and not path.exists()
    CK.save(path, _arrays(0.3))          # the good previous one stays the previous one
    assert CK.load(CK.previous(path))["host_f"][1] == 0.1


def test_both_damaged_or_incomplete_means_a_fresh_start(tmp_path):
    path = tmp_path / "checkpoint.npz"
    np.savez(path, host=np.arange(8), host_f=np.zeros(2))     # readable, but no "key" array
    CK.previous(path).write_bytes(b"")
    latest = CK.load_latest(path, required=("key",))
    assert latest.data is None and latest.path is None
    assert latest.notes[0] == f"{path}: damaged checkpoint (no key array); removed"
    assert latest.notes[1].startswith(f"{CK.previous(path)}: damaged checkpoint (")
    assert latest.notes[2] == "no readable checkpoint is left: the run starts afresh from t = 0"
    assert CK.load_latest(path) == CK.Latest(None, None, ())   # nothing left: a plain fresh start
    with pytest.raises(CK.CheckpointDamaged, match="nope.npz: damaged checkpoint"):
        CK.load(tmp_path / "nope.npz")
