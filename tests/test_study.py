"""Study orchestration (pipeline/study.py): the stage-2 schema, bad configs as one-line errors
(exit code 2), per-run deck motions from stage 1, and `screenlab run` through a real Dask
LocalCluster on loopback."""

import copy
import json

import numpy as np
import pytest
import yaml

from tiny_study import ROOT, tiny_config, write_tiny


def _cli(args, capsys):
    from pipeline.cli import main

    code = main(args)
    return code, capsys.readouterr()


BAD = [
    (lambda c: c["dem"].pop("duration"), "dem.duration: missing"),
    (lambda c: c.__setitem__("runs", ["z", "up"]), "runs: unknown run 'up'"),
    (lambda c: c["feed"]["species"][0].pop("count"), "feed.species[0].count: give exactly one of count or mass"),
    (lambda c: c["feed"]["species"][1].__setitem__("material", "sand"), "feed.species[1].material: unknown material"),
    (lambda c: c["deck"].__setitem__("motion", {"harmonics": []}), "deck.motion: set by stage 1"),
    (lambda c: c["feed"].__setitem__("box_max", [0, 0, 0]), "feed.box_max: must exceed box_min"),
    (lambda c: c["dem"].__setitem__("check_interval", 0.5), "dem.check_interval"),
    (lambda c: c.__setitem__("materials_file", "nope.yaml"), "nope.yaml: file not found"),
    (lambda c: c["deck"].__setitem__("centre_of_mass", [0, 0]), "deck.centre_of_mass: must be a list of 3"),
    (lambda c: c["feed"]["species"][0]["diameter"].__setitem__("min", 0.05), "feed.species[0].diameter: need min"),
    (lambda c: c["feed"].__setitem__("box_max", [-0.04, -0.06, 0.021]), "feed.box_max: the feed box is thinner"),
    (lambda c: c["feed"]["species"][0].__setitem__("shape", {"kind": "cube"}), "feed.species[0].shape: must be a mapping with kind"),
    (lambda c: c["feed"]["species"][0].__setitem__("shape", {"kind": "root", "head_radius": 0.005, "tip_radius": 0.002}),
     "feed.species[0].diameter: a shaped species takes length"),
    (lambda c: c["feed"]["species"][0].update(shape={"kind": "root", "head_radius": 0.012, "tip_radius": 0.004},
                                              length=0.012, diameter=None) or c["feed"]["species"][0].pop("diameter"),
     "feed.species[0].shape: class 0 (length 0.012 m): templates.ginseng#0.length: must exceed head_radius + tip_radius"),
    (lambda c: c["feed"].__setitem__("rate", -1.0), "feed.rate: must be positive"),
    (lambda c: c["feed"]["species"][1].__setitem__("classes", 3), "feed.species[1].classes: only for a shaped species"),
    (lambda c: c.__setitem__("imposed", {"up": {"amplitude": 1e-3}}), "imposed.up: unknown DOF"),
    (lambda c: c.__setitem__("adhesion", [{"materials": ["ccf", "sand"], "surface_energy": 1.0}]),
     "adhesion[0].materials: no interactions entry for [ccf, sand]"),
    (lambda c: c.__setitem__("imposed", {"x": {"amplitude": -1e-3}}), "imposed.x.amplitude: must be positive"),
    # unknown keys anywhere (a typo is refused with the closest valid key), empty or missing
    # exciters, a feed box below or beside the deck
    (lambda c: c.__setitem__("runs", ["z", "coupled", "z"]), "runs: lists 'z' twice"),
    (lambda c: c.__setitem__("exciter", c.pop("exciters")), "exciter: unknown key; did you mean 'exciters'?"),
    (lambda c: c.__setitem__("exciters", []), "exciters: an empty list: nothing would drive the deck"),
    (lambda c: c.pop("exciters"), "exciters: missing: the DEM runs need a deck driven"),
    (lambda c: c["dem"].__setitem__("durration", 1.0), "dem.durration: unknown key; did you mean 'duration'?"),
    (lambda c: c["dem"].__setitem__("until", 0.5), "dem.until: must be a mapping"),
    (lambda c: c["dem"].update(drive_start=0.05, drive_ramp=0.0), "dem.drive_ramp: must be > 0 with a late start"),
    (lambda c: c["dem"].update(drive_start=0.12, drive_ramp=0.04), "dem.drive_start: the drive would reach full "
     "amplitude at 0.16 s, not before dem.duration 0.15 s"),
    (lambda c: c["deck"].__setitem__("widht", 0.1), "deck.widht: unknown key; did you mean 'width'?"),
    (lambda c: c["feed"].__setitem__("sead", 1), "feed.sead: unknown key; did you mean 'seed'?"),
    (lambda c: c["feed"]["species"][1].__setitem__("cont", 4), "feed.species[1].cont: unknown key; did you mean 'count'?"),
    (lambda c: c.__setitem__("stage1", {"sweep_point": 100}), "stage1.sweep_point: unknown key; did you mean 'sweep_points'?"),
    (lambda c: c["springs"][0].__setitem__("stifness", [1, 1, 1]), "springs[0].stifness: unknown key; did you mean 'stiffness'?"),
    (lambda c: c["exciters"][0].__setitem__("phase", 0.1), "exciters[0].phase: unknown key; did you mean 'phase_rad'?"),
    (lambda c: c.__setitem__("imposed", {"x": {"amplitud": 1e-3}}), "imposed.x.amplitud: unknown key; did you mean 'amplitude'?"),
    (lambda c: c.__setitem__("report", {"eta": 1.0}), "report.eta: unknown key; did you mean 'eta_at'?"),
    (lambda c: c["feed"].update(box_min=[-0.045, -0.07, -0.2], box_max=[0.045, 0.085, -0.1]),
     "feed.box_max: the feed box lies entirely below the deck"),
    (lambda c: c["feed"].update(box_min=[-0.045, 0.2, 0.02], box_max=[0.045, 0.3, 0.06]),
     "feed.box_min: the feed box (y from 0.2 to 0.3 m) lies beyond the deck's ends"),
    (lambda c: c["feed"].update(box_min=[0.06, -0.07, 0.02], box_max=[0.1, 0.085, 0.06]),
     "feed.box_min: the feed box (x from 0.06 to 0.1 m) lies beside the deck"),
]


@pytest.mark.parametrize("mutate, message", BAD)
def test_bad_study_one_line_exit_2(tmp_path, capsys, mutate, message):
    cfg = tiny_config()
    mutate(cfg)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    code, out = _cli(["run", str(path), "--out", str(tmp_path / "out")], capsys)
    assert code == 2
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], out.err
    assert not (tmp_path / "out" / "runs").exists()   # refused before any DEM started


def test_bad_runs_option(tmp_path, capsys):
    path = write_tiny(tmp_path)
    code, out = _cli(["run", str(path), "--out", str(tmp_path / "o"), "--runs", "z,spin"], capsys)
    assert code == 2 and out.err.strip().count("\n") == 0 and "--runs: unknown run 'spin'" in out.err
    code, out = _cli(["run", str(path), "--out", str(tmp_path / "o"), "--set", "dem.duratoin=0.1"], capsys)
    assert code == 2 and out.err.strip().count("\n") == 0 and "--set dem.duratoin: no key 'duratoin' in dem" in out.err
    code, out = _cli(["run", str(path), "--out", str(tmp_path / "o"), "--arch", "tpu"], capsys)
    assert code == 2 and out.err.strip().count("\n") == 0 and "--arch: unknown Taichi backend 'tpu'" in out.err


def walled_quick():
    """studies/tlivs_quick.yaml with side walls instead of the periodic width (every DOF allowed)."""
    from pipeline.config import load_yaml

    cfg = load_yaml(ROOT / "studies" / "tlivs_quick.yaml")
    cfg["deck"].update(periodic_width=False, side_walls=True)
    return cfg


def test_run_motion_is_stage1_dof_alone():
    from pipeline import study as S
    from pipeline.config import load_yaml

    cfg = load_yaml(ROOT / "studies" / "tlivs_quick.yaml")
    s1 = S.run_stage1(cfg)
    spec = S.parse_stage2(cfg, ROOT / "studies")
    assert spec.runs == ("x", "y", "z", "rx", "ry", "rz", "coupled")
    t = np.linspace(0, 0.05, 7)
    full = s1.motion.displacement(t)
    for j, dof in enumerate(("x", "y", "z", "rx", "ry", "rz")):
        m = S.run_motion(s1.motion, dof, spec.centre_of_mass)
        q = m.displacement(t)
        if dof in ("x", "ry", "rz"):                        # ~1e-28 in stage 1: exactly still
            assert not np.any(q) and m.frequency_hz.size == 0
        else:
            assert np.array_equal(q[:, j], full[:, j])      # amplitude and phase of stage 1
            assert not np.any(np.delete(q, j, axis=1))      # every other DOF still
        assert np.allclose(m.centre, [0, 0, -0.069])
        back = S.motion_from_dict(json.loads(json.dumps(S.motion_to_dict(m))))
        assert np.array_equal(back.displacement(t), q)
    assert np.array_equal(S.run_motion(s1.motion, "coupled", spec.centre_of_mass).displacement(t), full)
    # TLIVS is symmetric with the force through the centre of mass: x, ry, rz do not move
    assert [S.drive_label(s1.motion, d) for d in ("x", "y", "z", "rx", "ry", "rz", "coupled")] == \
        ["still (stage 1)", "stage 1", "stage 1", "stage 1", "still (stage 1)", "still (stage 1)", "stage 1"]


def test_imposed_what_if_motion():
    """``imposed:`` drives a DOF with the harmonic given (at stage 1's frequency unless named)."""
    from pipeline import study as S
    from pipeline.config import load_yaml

    cfg = walled_quick()   # rz: not on a periodic strip
    cfg["imposed"] = {"x": {"amplitude": 1.0e-3, "phase_rad": 0.5}, "rz": {"amplitude": 2e-3, "frequency_hz": 20}}
    s1 = S.run_stage1(cfg)
    spec = S.parse_stage2(cfg, ROOT / "studies")
    t = np.linspace(0, 0.05, 9)
    f0 = 293.0 / (2 * np.pi)      # the exciter's 293 rad/s
    q = S.run_motion(s1.motion, "x", spec.centre_of_mass, spec.imposed).displacement(t)
    assert np.allclose(q[:, 0], 1e-3 * np.cos(2 * np.pi * f0 * t + 0.5), rtol=0, atol=1e-6 * 1e-3)
    assert not np.any(q[:, 1:])
    q = S.run_motion(s1.motion, "rz", spec.centre_of_mass, spec.imposed).displacement(t)
    assert np.allclose(q[:, 5], 2e-3 * np.cos(2 * np.pi * 20 * t), rtol=0, atol=1e-15)
    assert S.drive_label(s1.motion, "x", spec.imposed) == "imposed"
    assert np.array_equal(S.run_motion(s1.motion, "z", spec.centre_of_mass, spec.imposed).displacement(t),
                          S.run_motion(s1.motion, "z", spec.centre_of_mass).displacement(t))


def test_matched_what_ifs_beside_the_stage1_runs():
    """``imposed: matched``: every single-DOF run of the study gets a twin <dof>_matched driven by that
    DOF alone at stage 1's frequency; its peak acceleration equals the coupled motion's at the deck
    centre (translations) or the deck's outer corners (rotations)."""
    from pipeline import study as S
    from pipeline.config import load_yaml

    cfg = walled_quick()   # rotations: not on a periodic strip
    cfg["imposed"] = "matched"
    s1 = S.run_stage1(cfg)
    spec = S.parse_stage2(cfg, ROOT / "studies")
    assert S.select_runs(spec, None) == spec.runs + tuple(d + "_matched" for d in S.DOF_NAMES)
    assert S.select_runs(spec, "x,rz,coupled") == ("x", "rz", "coupled")   # --runs: exactly these
    assert S.select_runs(spec, "rz_matched,x") == ("rz_matched", "x")
    imposed = S.matched_what_ifs(spec, s1.motion)
    coupled = S.run_motion(s1.motion, "coupled", spec.centre_of_mass)
    centre = np.zeros((1, 3))
    deck = cfg["deck"]                 # the quick deck: an incline at 15 deg with flat ends, 0.08 m wide
    a, h = np.radians(deck["inclination_deg"]), deck["length"] / 2
    feed, discharge = deck["bent"]["feed_length"], deck["bent"]["discharge_length"]
    ends = [(-(h * np.cos(a) + feed), h * np.sin(a)), (h * np.cos(a) + discharge, -h * np.sin(a))]
    corners = np.array([[sx * deck["width"] / 2, y, z] for sx in (-1, 1) for y, z in ends])
    for run in ("x_matched", "z_matched", "rx_matched", "rz_matched"):
        m = S.run_motion(s1.motion, run, spec.centre_of_mass, imposed)
        assert S.drive_label(s1.motion, run, imposed) == "imposed (matched)"
        j = S.DOF_NAMES.index(S.run_dof(run))
        assert np.count_nonzero(m.amplitude) == 1 and m.amplitude[0, j] > 0
        assert m.frequency_hz[0] == pytest.approx(293.0 / (2 * np.pi), rel=1e-4)
        where = centre if j < 3 else corners
        assert m.peak_acceleration(where).max() == pytest.approx(coupled.peak_acceleration(where).max(), rel=1e-5)
    from pipeline.config import ConfigError

    bad = dict(cfg, imposed="matching")
    with pytest.raises(ConfigError, match="imposed"):
        S.parse_stage2(bad, ROOT / "studies")


@pytest.mark.parametrize("report, message", [
    ({"product": "wheat"}, "report.product: 'wheat' is not a feed species"),
    ({"product": "ccf", "fines": "ccf"}, "report.fines: must differ"),
    ({"compare": ["eta"]}, "report.compare[0]: unknown measure 'eta'"),
    ({"colour": 1}, "report"),
])
def test_bad_report_keys(report, message):
    from pipeline import study as S
    from pipeline.config import ConfigError, load_yaml

    cfg = dict(load_yaml(ROOT / "studies" / "tlivs_quick.yaml"), report=report)
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        S.parse_stage2(cfg, ROOT / "studies")


def test_other_species_names_with_their_roles():
    """A feed whose species are not called ginseng and ccf must name its product and fines."""
    from pipeline import study as S
    from pipeline.config import ConfigError, load_yaml

    cfg = load_yaml(ROOT / "studies" / "tlivs_quick.yaml")
    cfg.pop("report")
    for sp, name in zip(cfg["feed"]["species"], ("potato", "soil")):
        sp["name"] = name
    with pytest.raises(ConfigError, match="report.product: missing"):
        S.parse_stage2(cfg, ROOT / "studies")
    spec = S.parse_stage2(dict(cfg, report={"product": "potato", "fines": "soil", "eta_at": 2.0}), ROOT / "studies")
    assert (spec.product, spec.fines, spec.eta_at) == ("potato", "soil", 2.0)


def test_feed_sizes_follow_the_normal_distribution():
    from pipeline import study as S

    cfg = tiny_config()
    cfg["feed"]["species"][1].update(count=3000, diameter={"mean": 0.003, "std": 0.0002})
    cfg["feed"]["box_min"], cfg["feed"]["box_max"] = [-0.5, -0.5, 0.0], [0.5, 0.5, 0.2]
    spec = S.parse_stage2(cfg, ROOT)
    plan = S.plan_feed(spec.feed, spec.materials, 5)
    names, r, pos = plan.species, plan.radius, plan.position
    d = 2 * r[names == "ccf"]
    # mean and std of 3000 draws: standard errors 3.7e-6 m and 2.6e-6 m
    assert abs(d.mean() - 0.003) < 4 * 0.0002 / np.sqrt(3000)
    assert abs(d.std() - 0.0002) < 4 * 0.0002 / np.sqrt(2 * 3000)
    gap = np.linalg.norm(pos[:, None] - pos[None], axis=-1) - (r[:, None] + r[None])
    assert (gap[np.triu_indices(len(r), 1)] >= 0).all()                  # no overlaps
    assert (pos - r[:, None] >= spec.feed.box_min).all() and (pos + r[:, None] <= spec.feed.box_max).all()
    by_mass = copy.deepcopy(cfg)
    by_mass["feed"]["species"][0] = {"name": "ginseng", "material": "ginseng", "mass": 0.05,
                                     "diameter": {"mean": 0.016, "std": 0.002}}
    spec = S.parse_stage2(by_mass, ROOT)
    plan = S.plan_feed(spec.feed, spec.materials, 1)
    m = plan.mass[plan.species == "ginseng"]
    assert 0.05 <= m.sum() < 0.05 + m.max()


def test_feed_places_root_clumps_without_overlap():
    """Roots are placed member sphere by member sphere (not by bounding spheres, which would
    fill the box 5x sooner): no member sphere of one particle overlaps another particle's, all
    lie inside the feed box, and the lengths fall into the size classes of the normal draw."""
    from pipeline import study as S
    from pipeline.templates import quaternion_to_rotation

    cfg = tiny_config()
    cfg["feed"]["species"][0] = {"name": "ginseng", "material": "ginseng", "count": 12, "classes": 3,
                                 "length": {"mean": 0.03, "std": 0.004, "min": 0.024, "max": 0.036},
                                 "shape": {"kind": "root", "head_radius": 0.006, "tip_radius": 0.0025}}
    spec = S.parse_stage2(cfg, ROOT)
    plan = S.plan_feed(spec.feed, spec.materials, 4)
    centres, radii, owner = [], [], []
    for k, (t, p, q) in enumerate(zip(plan.template, plan.position, plan.orientation)):
        if t:
            local, r = plan.templates[t].local_spheres()
            centres.append(p + local @ quaternion_to_rotation(q).T)
        else:
            r = np.array([plan.radius[k]])
            centres.append(p[None])
        radii.append(r)
        owner += [k] * len(r)
    c, r, owner = np.vstack(centres), np.concatenate(radii), np.array(owner)
    gap = np.linalg.norm(c[:, None] - c[None], axis=-1) - (r[:, None] + r[None])
    other = owner[:, None] != owner[None]
    assert (gap[other] >= 0).all()
    assert (c - r[:, None] >= spec.feed.box_min - 1e-12).all() and (c + r[:, None] <= spec.feed.box_max + 1e-12).all()
    assert (plan.species[np.array(plan.template) != ""] == "ginseng").all()
    # classes: centres of 3 equal bins over [24, 36] mm; a root's radii scale with its length
    lengths = S.class_lengths(spec.feed.species[0])
    assert np.allclose(lengths, [0.026, 0.030, 0.034])
    for t in {t for t in plan.template if t}:
        k = int(t.split("#")[1])
        assert plan.templates[t].shape.radii[0] == pytest.approx(0.006 * lengths[k] / 0.03, rel=1e-12)


def test_run_study_on_dask_local_cluster(tmp_path):
    """Two tiny runs through a real dask.distributed LocalCluster (worker processes, loopback),
    then stage 3; the same runs locally give the same accounting."""
    distributed = pytest.importorskip("distributed")
    from pipeline import study as S

    path = write_tiny(tmp_path, duration=0.05, checkpoint_interval=0.05)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        res = S.run_study(path, tmp_path / "dask", scheduler=cluster.scheduler_address, figures=False,
                          log=lambda s: None)
    assert set(res["runs"]) == {"z", "coupled"}
    assert all(r["status"] == "done" for r in res["runs"].values())
    for name in ("z", "coupled"):
        folder = tmp_path / "dask" / "runs" / name
        assert (folder / "DONE.json").is_file() and (folder / "run.json").is_file()
        assert json.loads((folder / "run.json").read_text())["dof"] == name
    assert (tmp_path / "dask" / "stage3" / "report.md").is_file()
    assert (tmp_path / "dask" / "stage1" / "modal.json").is_file()
    prov = json.loads((tmp_path / "dask" / "provenance.json").read_text())
    assert prov["runs"]["z"]["time_step_s"] > 0 and prov["runs"]["z"]["wall_time_s"] > 0
    assert prov["scheduler"].startswith("tcp://127.0.0.1")
    table = res["table"].set_index("run")
    assert table.loc["z", "dof"] == "z"
    # resume: finished runs are not recomputed (their DONE markers match)
    local = S.run_study(path, tmp_path / "dask", resume=True, workers=0, figures=False, log=lambda s: None)
    assert all(r["status"] == "skipped" for r in local["runs"].values())


def test_resume_reruns_the_runs_of_an_edited_study_or_materials_file(tmp_path):
    """--resume keeps a finished run only while the files it read are unchanged: an edited
    materials file (another friction) or study (another duration) runs it again; the first
    run's results are not reported as the edited study's."""
    from pipeline import study as S

    materials = tmp_path / "materials.yaml"
    materials.write_text((ROOT / "studies" / "materials" / "ginseng_ccf.yaml").read_text())
    cfg = tiny_config(duration=0.02, checkpoint_interval=0.02)
    cfg.update(runs=["z"], materials_file="materials.yaml")   # relative to the study's folder
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    run = lambda: S.run_study(path, tmp_path / "o", resume=True, workers=0, figures=False,
                              log=lambda s: None)["runs"]["z"]
    assert run()["status"] == "done"
    assert run()["status"] == "skipped"
    materials.write_text(materials.read_text().replace("friction: 0.50, rolling", "friction: 0.30, rolling"))
    assert run()["status"] == "done"
    cfg["dem"]["duration"] = 0.03
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    assert run()["status"] == "done"
    meta = json.loads((tmp_path / "o" / "runs" / "z" / "run.json").read_text())
    assert meta["duration"] == pytest.approx(0.03, abs=0.001)   # (ends on a whole number of steps)


def test_still_dofs_share_one_still_deck_run(tmp_path):
    """x and ry do not move in TLIVS's stage 1: one exactly still DEM run serves both."""
    import pandas as pd

    from pipeline import study as S

    cfg = tiny_config(checkpoint_interval=0.02)
    cfg["runs"] = ["x", "ry"]
    path = tmp_path / "still.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    logs = []
    res = S.run_study(path, tmp_path / "o", workers=0, figures=False, log=logs.append,
                      overrides=["dem.duration=0.02"])   # --set: a study copy in the output folder
    assert S.load_yaml(tmp_path / "o" / "still.yaml")["dem"]["duration"] == 0.02
    assert res["runs"]["x"]["status"] == "done" and res["runs"]["ry"]["status"] == "shared"
    assert any("ry: the same deck motion and seed as x" in s for s in logs)
    runs = tmp_path / "o" / "runs"
    meta = {n: json.loads((runs / n / "run.json").read_text()) for n in ("x", "ry")}
    assert meta["ry"]["dof"] == "ry" and meta["ry"]["shared_with"] == "x"
    assert meta["x"]["duration"] == pytest.approx(0.02, abs=1e-4)
    assert meta["x"]["drive"] == "still (stage 1)" and meta["x"]["motion"]["frequency_hz"] == []
    assert pd.read_parquet(runs / "x" / "particles.parquet").equals(pd.read_parquet(runs / "ry" / "particles.parquet"))
    t = res["table"].set_index("run")
    assert t.loc["ry", "dof"] == "ry" and t.loc["ry", "fines_removal [-]"] == t.loc["x", "fines_removal [-]"]
    assert t.loc["ry", "shared_with"] == "x" and t.loc["x", "shared_with"] == ""   # a copy, not a sample


def test_runs_with_a_drive_start_share_their_charge_bit_for_bit(tmp_path):
    """dem.drive_start: the still deck (x) and a driven run (z) of one seed are the same run, bit
    for bit, until the drive starts (one neighbour grid for both); then z's deck moves and the
    runs part. (Each run with its own room for its motion would not be alike: on the quick
    study's bed the still deck's run with its own grid and with the shared one part within 0.2 s.)"""
    import pandas as pd

    from pipeline import study as S

    cfg = tiny_config(duration=0.06, drive_start=0.03, drive_ramp=0.01, checkpoint_interval=0.03)
    cfg["runs"] = ["x", "z"]
    path = tmp_path / "start.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    S.run_study(path, tmp_path / "o", workers=0, figures=False, log=lambda s: None)
    runs = tmp_path / "o" / "runs"
    meta = json.loads((runs / "z" / "run.json").read_text())
    assert meta["motion"]["start"] == 0.03 and meta["motion"]["ramp"] == 0.01
    assert "start" not in json.loads((runs / "x" / "run.json").read_text())["motion"]   # a still deck
    x, z = (pd.read_parquet(runs / n / "particles.parquet") for n in ("x", "z"))
    before = 0.03 + 1e-9
    pd.testing.assert_frame_equal(x[x["time"] <= before].reset_index(drop=True),
                                  z[z["time"] <= before].reset_index(drop=True), check_exact=True)
    last = x["time"].max()
    assert not np.array_equal(x[x["time"] == last][["z"]].to_numpy(), z[z["time"] == last][["z"]].to_numpy())
    ev = {n: pd.read_parquet(runs / n / "events.parquet") for n in ("x", "z")}
    pd.testing.assert_frame_equal(ev["x"][ev["x"]["time"] <= before].reset_index(drop=True),
                                  ev["z"][ev["z"]["time"] <= before].reset_index(drop=True), check_exact=True)


def test_adhesion_is_an_option():
    """`adhesion: true` applies the materials file's JKR surface energies (ginseng-CCF 5 J/m^2);
    without it no pair is cohesive."""
    from pipeline import study as S

    cfg = tiny_config()
    sc, _ = S.build_scenario(S.parse_stage2(cfg, ROOT), None, 1)
    assert all(it.surface_energy == 0.0 for it in sc.interactions.values())
    cfg["adhesion"] = True
    sc, _ = S.build_scenario(S.parse_stage2(cfg, ROOT), None, 1)
    gamma = {k: it.surface_energy for k, it in sc.interactions.items()}
    assert gamma[frozenset(("ccf", "ginseng"))] == 5.0 and gamma[frozenset(("ginseng",))] == 0.0
    cfg["adhesion"] = [{"materials": ["ccf", "ccf"], "surface_energy": 0.5}]
    sc, _ = S.build_scenario(S.parse_stage2(cfg, ROOT), None, 1)
    assert sc.interactions[frozenset(("ccf",))].surface_energy == 0.5


def test_singular_steady_state_is_bad_input(monkeypatch):
    """An excitation exactly at an undamped natural frequency (a singular dynamic stiffness) is
    the study's doing: a ConfigError naming exciters, not an internal error."""
    from pipeline import study as S
    from pipeline.config import ConfigError, load_yaml

    def singular(machine, method="exact"):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(S, "steady_state", singular)
    with pytest.raises(ConfigError, match="^exciters: an excitation frequency coincides with an undamped"):
        S.run_stage1(load_yaml(ROOT / "studies" / "zs2560.yaml"))


def test_a_run_reaches_its_duration_to_a_check():
    """Whole output intervals nearest to dem.duration, one more where those fall short by more
    than one accounting check (a capped run must reach report.eta_at = dem.duration)."""
    from pipeline.study import total_steps

    dt, check, out = 1.2e-5, 83, 4150           # the quick study: checks 0.996 ms, frames 49.8 ms
    assert total_steps(9.0, dt, out, check) == 181 * out            # 9.0138 s: nearest, past 9 s
    assert total_steps(0.02, dt, 830, check) == 2 * 830             # 0.01992 s: within a check
    n = total_steps(8.99, 3.49e-6, 14350, 287)                      # nearest 179 x 50.08 ms = 8.965 s
    assert n == 180 * 14350 and n * 3.49e-6 >= 8.99
    assert total_steps(1e-4, dt, 830, check) == 830                 # at least one interval
