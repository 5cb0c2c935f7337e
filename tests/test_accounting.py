"""Accounting of a screening run (pipeline/accounting.py): event geometry against closed-form
positions, and exact per-particle bookkeeping on a small real DEM run."""

import math

import numpy as np
import pandas as pd
import pytest

from pipeline.accounting import Detector, Geometry, PlateBox, rotation


def _incline(angle_deg=15.0, length=0.2, width=0.1, thick=0.003, origin=(0, 0, 0)):
    from kernels.deck import inclined_rot

    return PlateBox(np.asarray(origin, float), np.asarray(inclined_rot(math.radians(angle_deg))), length / 2,
                    width / 2, thick)


def test_below_uses_vertical_projection():
    a = math.radians(15.0)
    box = _incline()
    # a point 1 cm under the middle of the plate (vertically), one just above the surface, and one
    # that fell past the upper edge: 5 mm up-slope of the edge (y < -L/2 cos a) and 4 cm below
    # the plane extended -- inside the plate's slope coordinates, yet never through the plate
    edge_y, edge_z = -0.1 * math.cos(a), 0.1 * math.sin(a)
    y_out = edge_y - 0.005
    z_out = -y_out * math.tan(a) - 0.04
    pts = np.array([[0.0, 0.0, -0.01], [0.0, 0.05, -0.05 * math.tan(a) + 1e-4], [0.0, y_out, z_out]])
    s_out = (pts[2] @ np.asarray(box.rot)[:, 1])
    assert abs(s_out) < box.half_len          # the trap: inside in slope coordinates
    assert box.below(pts).tolist() == [True, False, False]
    assert edge_z > 0


def test_detector_events_removal_and_pose():
    box0 = _incline()
    box1 = _incline(origin=(0, 0, -0.05))
    end0 = 0.1 * math.cos(math.radians(15)) + 0.02
    geom = Geometry([box0, box1], [end0, 0.1 * math.cos(math.radians(15))], (np.zeros(3), box0.rot[:, 2]),
                    np.array([-1.0, -1.0, -0.5]), np.array([1.0, 1.0, 1.0]))
    det = Detector(geom, 4)
    still = (np.zeros(3), np.eye(3), np.zeros(3))
    ids = np.arange(4)
    alive = np.ones(4, int)
    pos = np.array([[0, 0, 0.01], [0, 0, 0.01], [0, 0, 0.01], [0, 0, 0.01]], float)
    assert det.check(0.0, ids, pos, alive, still).size == 0
    pos[0] = [0, 0, -0.01]            # through the top deck
    pos[1] = [0, end0 + 0.01, -0.02]  # over the discharge end
    alive[2] = 0                      # frozen by the engine below the floor
    gone = det.check(0.1, ids, pos, alive, still)
    assert sorted(gone.tolist()) == [1, 2]
    # the deck moved up by 2 cm: particle 3 at z = 0.01 is now below the plate (in its rest frame)
    up = (np.zeros(3), np.eye(3), np.array([0.0, 0.0, 0.02]))
    pos[3] = [0.0, 0.0, 0.001]
    det.check(0.2, ids, pos, alive, up)
    # particle 0 leaves over the lower deck's end: discharged from deck 1 and removed
    pos[0] = [0.0, 0.2, -0.08]
    gone = det.check(0.3, ids, pos, alive, still)
    assert gone.tolist() == [0, 3] or gone.tolist() == [0]
    ev = det.events()
    got = {(int(r.id), r.event, int(r.deck)) for r in ev.itertuples()}
    assert {(0, "passed_deck", 0), (1, "discharged", 0), (2, "left_domain", -1), (3, "passed_deck", 0),
            (0, "discharged", 1)} <= got
    assert not ev.duplicated(["id", "event", "deck"]).any()
    # a removed particle gives no further events
    n = len(ev)
    det.check(0.4, ids, pos, np.zeros(4, int), still)
    assert len(det.events()) == n + 1 and det.events().iloc[-1].id == 3  # only 3 was still in


def test_a_particle_through_the_lowest_deck_leaves_at_once():
    """One deck: a sphere whose centre passed it is removed at that check with passed_deck(0) and
    left_domain, not followed in its fall; one above the deck stays; a run's second deck keeps
    what passed the first (the test above)."""
    box0 = _incline()
    geom = Geometry([box0], [0.2], (np.zeros(3), box0.rot[:, 2]), np.array([-1.0, -1.0, -0.5]),
                    np.array([1.0, 1.0, 1.0]))
    det = Detector(geom, 2)
    still = (np.zeros(3), np.eye(3), np.zeros(3))
    pos = np.array([[0, 0, -0.01], [0, 0, 0.01]], float)
    gone = det.check(0.1, np.arange(2), pos, np.ones(2, int), still)
    assert gone.tolist() == [0]
    assert [(r.id, r.event, r.deck, r.time) for r in det.events().itertuples()] == [
        (0, "passed_deck", 0, 0.1), (0, "left_domain", -1, 0.1)]


def test_rotation_is_rodrigues():
    th = np.array([0.0, 0.0, math.pi / 2])
    assert np.allclose(rotation(th) @ [1, 0, 0], [0, 1, 0])
    small = np.array([1e-4, -2e-4, 3e-4])
    assert np.allclose(rotation(small) @ [1, 2, 3], np.array([1, 2, 3]) + np.cross(small, [1, 2, 3]), atol=1e-7)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    import taichi as ti

    from pipeline import study as S
    from pipeline.config import load_yaml
    from tiny_study import write_tiny

    tmp = tmp_path_factory.mktemp("acc")
    path = write_tiny(tmp)
    cfg = load_yaml(path)
    spec = S.parse_stage2(cfg, tmp)
    m = S.run_motion(S.run_stage1(cfg).motion, "coupled", spec.centre_of_mass)
    res = S.run_dem(tmp / "run", str(path), "coupled", 3, S.motion_to_dict(m), progress=False)
    ti.reset()
    return tmp / "run", res


def test_small_dem_run_conserves_every_particle(small_run):
    from pipeline import metrics as M

    folder, res = small_run
    run = M.load_run(folder)
    acc = M.account(run)
    info, ev = run.info, run.events
    frames = pd.read_parquet(folder / "particles.parquet")
    # every event kind the run can produce happened at least once
    assert (ev.event == "passed_deck").any() and (ev.event == "discharged").any()
    # independent bookkeeping: every id is either in the last frame or has a removal event, not both
    last = set(frames.loc[frames.time == frames.time.max(), "id"])
    removed = set(ev.loc[ev.event.isin(["discharged", "left_domain"]), "id"])
    assert last.isdisjoint(removed)
    assert last | removed == set(info.index)
    # and never reappears after removal
    t_removed = ev[ev.event.isin(["discharged", "left_domain"])].groupby("id").time.min()
    seen_after = frames.merge(t_removed.rename("t_out"), left_on="id", right_index=True)
    assert (seen_after.time <= seen_after.t_out + 1e-12).all()
    # the balance: fed = on deck + passed + discharged + left, in count and mass, per species
    b = acc.balance.set_index("species")
    for sp in ("ccf", "ginseng", "all"):
        row = b.loc[sp]
        assert row["fed count"] == row["on_deck count"] + row["passed count"] + row["discharged count"] + row["left count"]
        assert row["mass_residual [kg]"] == pytest.approx(0.0, abs=1e-15)
    assert b.loc["all", "fed count"] == res["particles"] == len(info)
    # passing happened below the top deck's plane, discharge beyond its end (closed-form geometry)
    a = math.radians(15.0)
    p = ev[(ev.event == "passed_deck") & (ev.deck == 0)]
    assert (p.z < -p.y * math.tan(a)).all()
    d = ev[(ev.event == "discharged") & (ev.deck == 0)]
    assert (d.y > 0.1 * math.cos(a) + 0.02).all()


@pytest.fixture(scope="module")
def shaped_run(tmp_path_factory):
    """tiny_study.shaped_config: root clumps, bonded fibres and spheres fed at a rate."""
    import taichi as ti
    import yaml

    from pipeline import study as S
    from pipeline.config import load_yaml
    from tiny_study import shaped_config

    tmp = tmp_path_factory.mktemp("shaped")
    cfg = shaped_config(duration=0.1)
    path = tmp / "shaped.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    cfg = load_yaml(path)
    spec = S.parse_stage2(cfg, tmp)
    m = S.run_motion(S.run_stage1(cfg).motion, "coupled", spec.centre_of_mass)
    res = S.run_dem(tmp / "run", str(path), "coupled", 3, S.motion_to_dict(m), progress=False, vtk=True)
    ti.reset()
    return tmp / "run", res, spec


def test_shaped_and_fed_run_conserves_every_particle(shaped_run):
    from pipeline import metrics as M
    from pipeline import study as S

    folder, res, spec = shaped_run
    run = M.load_run(folder)
    info, ev = run.info, run.events
    frames = pd.read_parquet(folder / "particles.parquet")
    # the feed: batches of rate x interval = 2 g each (+- one particle; the last one the rest)
    # every 0.02 s, on the 1 ms check grid
    plan = S.plan_feed(spec.feed, spec.materials, 3)
    per_batch = info.groupby("feed_time").mass.sum()
    assert len(per_batch) == plan.batches >= 3
    assert per_batch.index.min() == 0.0 and np.allclose(np.diff(per_batch.index), 0.02, atol=1e-3)
    assert (np.abs(per_batch.to_numpy()[:-1] - 0.002) <= info.mass.max()).all()
    # a particle appears first at its feed time, none before
    first = frames.groupby("id").time.min()
    assert np.allclose(first.to_numpy(), info.loc[first.index, "feed_time"].to_numpy(), atol=1e-9)
    # roots are clumps: mass = the union mass of their class template (not a sphere's)
    roots = info[info.species == "ginseng"]
    tmass = {round(t.mass, 12) for t in plan.templates.values() if t.kind == "root"}
    assert {round(v, 12) for v in roots.mass} <= tmass and len(tmass) == 3
    assert res["spheres"] > res["particles"]
    # exact bookkeeping per particle, as for spheres
    last = set(frames.loc[frames.time == frames.time.max(), "id"])
    removed = set(ev.loc[ev.event.isin(["discharged", "left_domain"]), "id"])
    assert last.isdisjoint(removed) and last | removed == set(info.index)
    # VTK: one file per frame; the last holds every sphere of the particles still in the run
    vtk = sorted((folder / "vtk").glob("particles_*.vtk"))
    assert len(vtk) == frames.time.nunique()
    members = np.array([len(plan.templates[t].local_spheres()[1]) if t else 1 for t in plan.template])
    assert f"POINTS {members[sorted(last)].sum()} double" in vtk[-1].read_text()
    b = M.account(run).balance.set_index("species")
    for sp in ("ccf", "ginseng", "fibre", "all"):
        row = b.loc[sp]
        assert row["fed count"] == row["on_deck count"] + row["passed count"] + row["discharged count"] + row["left count"]
        assert row["mass_residual [kg]"] == pytest.approx(0.0, abs=1e-15)
