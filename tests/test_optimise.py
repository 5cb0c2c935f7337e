"""The optimisation workflow on analytic evaluators with known optima (pipeline/optimise.py)."""
import json

import numpy as np
import pytest

from pipeline.config import ConfigError
from pipeline.config import get_key_path as get_path
from pipeline.optimise import (CachedEvaluator, apply_values, parse_optimise, parse_path,
                               run_optimisation, write_outputs)

A_OPT, B_OPT = 1.3e5, 15.2       # known optimum of the analytic objective below
C_SLOPE = 3.0                    # dG/dc, exact: G is linear in c


def base_study(design=None, constraints=None, budget=60, sense="minimise", search=None):
    return {
        "body": {"mass": 100.0, "inertia": [1.0, 2.0, 3.0]},
        "springs": [{"position": [0.0, 1.0, -0.5], "stiffness": [1e5, 1e5, 2e5]},
                    {"position": [0.0, -1.0, -0.5], "stiffness": [1e5, 1e5, 2e5]}],
        "exciters": [{"kind": "harmonic", "force": [0, 0, 1], "frequency_hz": 16.0}],
        "optimise": {
            "variables": [
                {"name": "kz", "paths": ["springs[0].stiffness[2]", "springs[1].stiffness[2]"],
                 "bounds": [0.5e5, 2.5e5]},
                {"name": "f", "path": "exciters[0].frequency_hz", "bounds": [12.0, 18.0]},
                {"name": "y", "paths": ["springs[0].position[1]",
                                        {"path": "springs[1].position[1]", "scale": -1}],
                 "bounds": [0.5, 1.5]},
            ],
            "objective": {"name": "G", "sense": sense},
            "constraints": constraints or [],
            "design": design or {"kind": "orthogonal", "array": "L27"},
            "search": search or {"population": 80, "generations": 80},
            "budget": budget,
        },
    }


class Analytic:
    """G = ((kz - A)/1e5)^2 + 0.5 (f - B)^2 + C y; counts its calls; checks the tied paths."""

    def __init__(self, fail_after=None):
        self.calls = 0
        self.fail_after = fail_after

    def __call__(self, s):
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise RuntimeError("simulated crash")
        self.calls += 1
        k0, k1 = s["springs"][0]["stiffness"][2], s["springs"][1]["stiffness"][2]
        y0, y1 = s["springs"][0]["position"][1], s["springs"][1]["position"][1]
        assert k0 == k1 and y0 == -y1 and "optimise" not in s
        f = s["exciters"][0]["frequency_hz"]
        G = ((k0 - A_OPT) / 1e5) ** 2 + 0.5 * (f - B_OPT) ** 2 + C_SLOPE * y0
        return {"G": G, "kz_over_1e5": k0 / 1e5, "neg_G": -G}


def test_paths():
    assert parse_path("springs[0].stiffness[2]") == ["springs", 0, "stiffness", 2]
    assert parse_path("exciters[0].frequency_hz") == ["exciters", 0, "frequency_hz"]
    s = base_study()
    assert get_path(s, parse_path("springs[1].position[2]"), "k") == -0.5
    for bad in ["springs[0]..x", "springs[0]stiffness", ".a", "a.", "[0]"]:
        with pytest.raises(ConfigError):
            parse_path(bad)


def test_apply_values_sets_tied_and_mirrored_keys():
    s = base_study()
    spec = parse_optimise(s)
    t = apply_values(s, spec, [1.7e5, 13.0, 0.8])
    assert t["springs"][1]["stiffness"][2] == 1.7e5 and t["springs"][1]["position"][1] == -0.8
    assert s["springs"][1]["stiffness"][2] == 2e5          # the base is untouched
    assert [v.baseline for v in spec.variables] == [2e5, 16.0, 1.0]


@pytest.mark.parametrize("mutate, key", [
    (lambda o: o["variables"][0].update(paths=["springs[5].stiffness[2]"]), "optimise.variables[0].paths[0]"),
    (lambda o: o["variables"][1].update(bounds=[18.0, 12.0]), "optimise.variables[1].bounds"),
    (lambda o: o["variables"][1].update(path="exciters[0].kind"), "optimise.variables[1].path"),
    (lambda o: o.pop("budget"), "optimise.budget"),
    (lambda o: o.update(objective={"name": "G", "sense": "best"}), "optimise.objective.sense"),
    (lambda o: o.update(design={"kind": "orthogonal", "array": "L9", "n_levels": 2}), "optimise.design.array"),
    (lambda o: o.update(colour="red"), "optimise.colour"),
])
def test_bad_sections_name_the_key(mutate, key):
    s = base_study()
    mutate(s["optimise"])
    with pytest.raises(ConfigError) as e:
        run_optimisation(s, Analytic())
    assert str(e.value).startswith(key + ":")


def test_budget_smaller_than_design_is_refused():
    with pytest.raises(ConfigError, match="optimise.budget"):
        run_optimisation(base_study(budget=20), Analytic())


def test_workflow_recovers_known_optimum_after_reevaluation(tmp_path):
    ev = Analytic()
    res = run_optimisation(base_study(), ev, cache_dir=tmp_path / "cache")
    assert len(res.design) == 27 and res.range_analysis is not None
    # Range analysis: the level means of y differ by C * 0.5 per level exactly (G linear in y).
    np.testing.assert_allclose(np.diff(res.range_analysis.means.loc["y"].to_numpy()), C_SLOPE * 0.5)
    x = res.optimum["x"]
    # Known optimum kz = 1.3e5, f = 15.2, y = 0.5 (lower bound), G* = 1.5.
    # Stated tolerances: 1 % of each range in location, 1e-3 in G.
    assert abs(x["kz"] - A_OPT) < 0.01 * 2e5
    assert abs(x["f"] - B_OPT) < 0.01 * 6
    assert abs(x["y"] - 0.5) < 0.01 * 1
    assert abs(res.optimum["objective"] - C_SLOPE * 0.5) < 1e-3
    # The reported optimum is a real evaluation, not a surrogate value.
    assert res.optimum["objective"] == pytest.approx(ev.__class__()(apply_values(
        base_study(), res.spec, list(x.values())))["G"], rel=0, abs=0)
    assert set(res.candidates["source"]) == {"ga/network", "de/network", f"de/{res.surrogates['objective'].best_crosscheck}"}
    assert np.all(np.isfinite(res.candidates["actual"]))
    # Real-model sensitivity: dG/dy = C exactly (forward difference of a linear function).
    assert res.sensitivity.loc["y", "dG/dx real"] == pytest.approx(C_SLOPE, rel=1e-9)
    assert res.sensitivity.loc["y", "dG/dx quadratic"] == pytest.approx(C_SLOPE, rel=1e-3)
    # Every real call is counted once: 27 design + candidates + baseline + sensitivities.
    assert ev.calls == res.n_real_evaluations <= 60
    paths = write_outputs(res, tmp_path / "out")
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["optimum"]["x"] == x
    assert all(p.exists() for p in paths)


def test_cache_prevents_recomputation_and_resumes(tmp_path):
    cache = tmp_path / "cache"
    ev1 = Analytic(fail_after=10)
    with pytest.raises(RuntimeError):
        run_optimisation(base_study(), ev1, cache_dir=cache)
    assert ev1.calls == 10 and len(list(cache.glob("*.json"))) == 10
    assert not list(cache.glob(".tmp-*"))             # atomic writes leave no partial file
    ev2 = Analytic()
    r2 = run_optimisation(base_study(), ev2, cache_dir=cache)
    assert r2.n_cache_hits >= 10
    first = ev2.calls
    ev3 = Analytic()
    r3 = run_optimisation(base_study(), ev3, cache_dir=cache)
    assert ev3.calls == 0 and r3.n_real_evaluations == 0
    assert r3.optimum == r2.optimum
    # A changed base study is a different machine: nothing is served from the cache.
    s = base_study()
    s["body"]["mass"] = 200.0
    spec = parse_optimise(s)
    assert not CachedEvaluator(Analytic(), s, spec, cache).cached([2e5, 16.0, 1.0])
    assert first == r2.n_real_evaluations


def test_constraint_moves_optimum_to_its_bound():
    # kz <= 1.0e5 (output kz_over_1e5 <= 1): constrained optimum kz = 1.0e5, f = 15.2, y = 0.5.
    ev = Analytic()
    res = run_optimisation(base_study(constraints=[{"name": "kz_over_1e5", "max": 1.0}]), ev)
    assert res.optimum["feasible"]
    assert res.optimum["outputs"]["kz_over_1e5"] <= 1.0
    assert abs(res.optimum["x"]["kz"] - 1.0e5) < 0.02 * 2e5
    assert abs(res.optimum["x"]["f"] - B_OPT) < 0.02 * 6


def test_maximise_with_latin_hypercube():
    s = base_study(design={"kind": "lhs", "n_samples": 30, "seed": 2}, sense="maximise")
    s["optimise"]["objective"] = {"name": "neg_G", "sense": "maximise"}
    res = run_optimisation(s, Analytic())
    assert res.range_analysis is None and len(res.design) == 30
    assert abs(res.optimum["objective"] + C_SLOPE * 0.5) < 5e-3


# ----------------------------------------------------------------------------- stage 1, ZS2560
from pathlib import Path

import yaml

from pipeline.cli import main
from pipeline.config import load_study
from pipeline.motion import DeckMotion
from pipeline.optimise import stage1_evaluator
from pipeline.response import steady_state
from pipeline.config import parse_machine

ROOT = Path(__file__).resolve().parents[1]
ZS = ROOT / "studies" / "zs2560_optimise.yaml"


def test_stage1_evaluator_outputs_against_independent_computations():
    s = load_study(ZS)
    out = stage1_evaluator(s)
    # Rocking at the ends, recomputed in the time domain from the rotational DOFs alone
    # (DeckMotion sampling over a period, not the complex algebra of the evaluator).
    motion = DeckMotion.from_response(steady_state(parse_machine(s))).only("rx", "ry", "rz")
    t = np.linspace(0, 1 / 16, 2001)
    for end, name in (("feed_end", "feed"), ("discharge_end", "discharge")):
        l = np.array(s["stage1"]["points"][end], float)
        u = motion.point_displacement(l[None, :], t)[:, 0, :]
        peak = np.max(np.linalg.norm(u, axis=1))
        assert out[f"{name}_rocking_um"] == pytest.approx(1e6 * peak, rel=1e-5)
        assert abs(out[f"{name}_pitch_um"]) == pytest.approx(1e6 * np.max(np.abs(u[:, 2])), rel=1e-5)
    # Pure rx rotation (left-right symmetric machine): (theta x l)_z = rx * l_y at y = -/+3 m.
    assert out["feed_pitch_um"] == pytest.approx(-3e3 * out["pitch_signed_mrad"], rel=1e-12)
    assert out["discharge_pitch_um"] == pytest.approx(3e3 * out["pitch_signed_mrad"], rel=1e-12)
    assert out["gap_hz"] == pytest.approx(16.0 - out["f6_hz"], rel=1e-12)
    # Static sag: symmetric springs (sum k_z y = sum k_z x = 0, equal heights) decouple z, so
    # the sag is m g / sum k_z exactly.
    sym = copy_study_symmetric(s)
    o2 = stage1_evaluator(sym)
    assert o2["static_sag_mm"] == pytest.approx(1e3 * 7290 * 9.81 / 4.0e6, rel=1e-12)
    assert o2["pitch_mrad"] < 1e-9 * out["pitch_mrad"] + 1e-15      # no z-rx coupling: no pitch


def copy_study_symmetric(s):
    import copy as _copy
    t = _copy.deepcopy(s)
    for sp, (x, y) in zip(t["springs"], [(1.54, 2.4), (-1.54, 2.4), (1.54, -2.4), (-1.54, -2.4)]):
        sp["position"] = [x, y, 0.0]
    return t


def test_zs2560_study_section():
    s = load_study(ZS)
    spec = parse_optimise(s)
    assert len(spec.variables) == 12 and spec.evaluator == "stage1"
    # The present design is the middle level of every factor.
    for v in spec.variables:
        assert v.levels[1] == pytest.approx(v.baseline, rel=1e-12), v.name
    # Mirrored left/right springs stay mirrored for any values.
    x = spec.lower + np.random.default_rng(0).random(12) * (spec.upper - spec.lower)
    t = apply_values(s, spec, x)
    p = [np.array(sp["position"]) for sp in t["springs"]]
    k = [np.array(sp["stiffness"]) for sp in t["springs"]]
    np.testing.assert_allclose(p[1], p[0] * [-1, 1, 1])
    np.testing.assert_allclose(p[3], p[2] * [-1, 1, 1])
    np.testing.assert_array_equal(k[0], k[1])
    np.testing.assert_array_equal(k[2], k[3])
    # The rigid-body machine is studies/zs2560.yaml verbatim (its structure: section is the FE
    # stage's, which this stage-1 optimisation does not read).
    base = load_study(ROOT / "studies" / "zs2560.yaml")
    assert {k: v for k, v in s.items() if k != "optimise"} == {k: v for k, v in base.items() if k != "structure"}
    # The weights normalise each term by the present design's value: G(present) = 0.
    assert abs(spec.objective.value(stage1_evaluator(s))) < 1e-4


def test_zs2560_reduced_run_improves_on_present_design(tmp_path):
    s = load_study(ZS)
    s["optimise"]["search"] = {"population": 40, "generations": 40, "seed": 0, "refine_rounds": 0}
    s["optimise"]["surrogate"] = {"restarts": 2}
    ev_calls = []

    def counted(study):
        ev_calls.append(1)
        return stage1_evaluator(study)

    res = run_optimisation(s, counted, cache_dir=tmp_path / "c")
    assert len(res.design) == 27
    # Re-evaluation is real: each candidate's "actual" is the stage-1 value at its point.
    for _, row in res.candidates.iterrows():
        x = [row[n] for n in res.spec.names]
        assert row["actual"] == pytest.approx(res.spec.objective.value(
            stage1_evaluator(apply_values(s, res.spec, x))), rel=1e-12)
    assert res.optimum["feasible"] and res.optimum["outputs"]["static_sag_mm"] <= 21.5
    assert res.optimum["objective"] < res.baseline["objective"] - 0.5
    assert len(ev_calls) == res.n_real_evaluations <= res.spec.budget


def test_cli_optimise_small_study(tmp_path, capsys):
    s = yaml.safe_load(ZS.read_text())
    s["optimise"]["variables"] = s["optimise"]["variables"][8:9] + s["optimise"]["variables"][11:12]
    s["optimise"]["design"] = {"kind": "orthogonal", "array": "L9"}
    s["optimise"]["constraints"] = []
    s["optimise"]["search"] = {"population": 30, "generations": 30}
    s["optimise"]["surrogate"] = {"restarts": 2, "test_fraction": 0.25}
    s["optimise"]["budget"] = 20
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(s))
    assert main(["optimise", str(path), "--out", str(tmp_path / "o")]) == 0
    text = capsys.readouterr().out
    assert "re-evaluated" in text and "sensitivities" in text
    summary = json.loads((tmp_path / "o" / "optimise" / "summary.json").read_text())
    assert summary["design_runs"] == 9
    # Second run: everything from the cache.
    assert main(["optimise", str(path), "--out", str(tmp_path / "o")]) == 0
    assert "real evaluations: 0" in capsys.readouterr().out
    # Bad input: one line, exit code 2.
    s["optimise"]["variables"][0]["path"] = "springs[9].stiffness[2]"
    s["optimise"]["variables"][0].pop("paths", None)
    path.write_text(yaml.safe_dump(s))
    assert main(["optimise", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "optimise.variables[0].path" in err[0]


def test_parallel_evaluation_equals_serial(tmp_path):
    s = load_study(ZS)
    spec = parse_optimise(s)
    X = spec.lower + np.random.default_rng(1).random((4, 12)) * (spec.upper - spec.lower)
    par = CachedEvaluator(stage1_evaluator, s, spec, tmp_path / "p")
    outs = par.map(X, workers=2)
    assert par.n_calls == 4 and len(list((tmp_path / "p").glob("*.json"))) == 4
    ser = [stage1_evaluator(apply_values(s, spec, x)) for x in X]
    for a, b in zip(outs, ser):
        assert a == pytest.approx(b, rel=1e-12)
    again = CachedEvaluator(stage1_evaluator, s, spec, tmp_path / "p")
    again.map(X, workers=2)
    assert again.n_calls == 0


def test_evaluations_on_a_dask_cluster_equal_serial(tmp_path):
    """--scheduler: the design's evaluations go through the executor to a real LocalCluster."""
    LocalCluster = pytest.importorskip("distributed").LocalCluster   # the screenlab[dask] extra

    s = load_study(ZS)
    spec = parse_optimise(s)
    X = spec.lower + np.random.default_rng(2).random((3, 12)) * (spec.upper - spec.lower)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, host="127.0.0.1",
                      protocol="tcp", dashboard_address=None) as cluster:
        ev = CachedEvaluator(stage1_evaluator, s, spec, tmp_path / "d")
        outs = ev.map(X, scheduler=cluster.scheduler_address)
    assert ev.n_calls == 3 and len(list((tmp_path / "d" / "jobs").glob("*/DONE.json"))) == 3
    for a, x in zip(outs, X):
        assert a == pytest.approx(stage1_evaluator(apply_values(s, spec, x)), rel=1e-12)


# ----------------------------------------------------------------------------- DEM evaluator
TLIVS_OPT = ROOT / "studies" / "tlivs_optimise.yaml"


def _tiny_dem_study(tmp_path, seeds=(3, 4)):
    """tests/tiny_study.py's DEM study (44 spheres), fed with 1.2 m/s down the deck over its
    discharge half so that within 0.06 s some roots leave over the discharge end (recovery
    strictly between 0 and 1), with a one-variable dem optimise section."""
    import sys

    sys.path.insert(0, str(ROOT / "tests"))
    from tiny_study import tiny_config

    cfg = tiny_config(duration=0.06)
    cfg["feed"]["velocity"] = [0.0, 1.2, 0.0]
    cfg["feed"]["box_min"][1] = 0.02
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    s = load_study(path)                       # floats as the CLI reads them
    s["optimise"] = {"evaluator": "dem", "dem": {"runs": ["coupled"], "seeds": list(seeds)},
                     "variables": [{"name": "f_hz", "path": "exciters[0].frequency_hz",
                                    "bounds": [42.0, 51.2]}],
                     "objective": {"name": "recovery", "sense": "maximise"}, "budget": 12}
    return s


def test_dem_evaluator_equals_a_direct_study_run_caches_and_resumes(tmp_path):
    """The dem evaluator at f = 50 Hz gives, seed by seed, exactly the stage-3 numbers of the
    same run done directly (pipeline.study.run_dem on a hand-edited study + metrics.analyse_run);
    a second call runs no DEM; an evaluation cut off half-way (one run finished, one stopped at
    a checkpoint) continues and ends with the same outputs."""
    import taichi as ti

    from pipeline import metrics as M
    from pipeline import study as S
    from pipeline.optimise import dem_evaluator

    s = _tiny_dem_study(tmp_path)
    spec = parse_optimise(s)
    ev = CachedEvaluator(dem_evaluator, s, spec, tmp_path / "cache")
    out = ev([50.0])
    folder = ev.folder(ev.key([50.0]))
    assert (folder / "study.yaml").is_file() and (folder / "metrics.csv").is_file()
    # second path: the study edited by hand, stage 1, one run_dem, stage-3 metrics
    import copy

    direct = copy.deepcopy({k: v for k, v in s.items() if k != "optimise"})
    direct["exciters"][0]["frequency_hz"] = 50.0
    dpath = tmp_path / "direct.yaml"
    dpath.write_text(yaml.safe_dump(direct, sort_keys=False))
    d = load_study(dpath)
    m = S.run_motion(S.run_stage1(d).motion, "coupled", S.parse_stage2(d, tmp_path).centre_of_mass)
    S.run_dem(tmp_path / "direct", str(dpath), "coupled", 3, S.motion_to_dict(m), progress=False)
    ti.reset()
    sep = M.analyse_run(tmp_path / "direct").separation
    assert 0.0 < sep.recovery < 1.0                      # a run that discriminates
    assert out["recovery_s3"] == pytest.approx(sep.recovery, abs=1e-12)
    assert out["ccf_removal_s3"] == pytest.approx(sep.fines_removal, abs=1e-12)
    r3, r4 = out["recovery_s3"], out["recovery_s4"]
    assert out["recovery"] == pytest.approx((r3 + r4) / 2, rel=1e-12)
    assert out["recovery_std"] == pytest.approx(abs(r3 - r4) / np.sqrt(2), rel=1e-12, abs=1e-15)
    assert out["n_seeds"] == 2 and out["operating_hz"] == 50.0
    meta = json.loads((folder / "runs" / "coupled_s4" / "run.json").read_text())
    assert meta["motion"]["frequency_hz"] == [50.0] and meta["seed"] == 4
    # cache: the same point again, and from disk by an evaluator that must not be called
    assert ev([50.0]) == out and ev.n_calls == 1 and ev.n_hits == 1

    def boom(study, folder=None):
        raise AssertionError("a cached point was re-evaluated")

    assert CachedEvaluator(boom, s, spec, tmp_path / "cache")([50.0]) == out
    # half-finished evaluation: no cache entry, seed 3 finished, seed 4 stopped at a checkpoint
    done3 = (folder / "runs" / "coupled_s3" / "DONE.json").stat().st_mtime_ns
    kw = json.loads((folder / "runs" / "coupled_s4" / "DONE.json").read_text())["kwargs"]
    (tmp_path / "cache" / f"{ev.key([50.0])}.json").unlink()
    import shutil

    shutil.rmtree(folder / "runs" / "coupled_s4")
    with pytest.raises(S.RunInterrupted):
        S.run_dem(folder / "runs" / "coupled_s4", kw["study"], "coupled", 4, kw["motion"],
                  progress=False, stop_after=0.03)
    ti.reset()
    again = CachedEvaluator(dem_evaluator, s, spec, tmp_path / "cache")
    out2 = again([50.0])
    assert again.n_calls == 1
    assert (folder / "runs" / "coupled_s3" / "DONE.json").stat().st_mtime_ns == done3   # not rerun
    meta = json.loads((folder / "runs" / "coupled_s4" / "run.json").read_text())
    assert meta["resumed_from_s"] == pytest.approx(0.03, abs=0.011)
    assert {k: v for k, v in out2.items() if k != "dem_wall_s"} == \
        {k: v for k, v in out.items() if k != "dem_wall_s"}


@pytest.mark.parametrize("mutate, message", [
    (lambda s: s["optimise"]["dem"].update(runs=["coupled", "spin"]), "optimise.dem.runs: unknown run 'spin'"),
    (lambda s: s["optimise"]["dem"].update(runs=[]), "optimise.dem.runs: must be a non-empty list"),
    (lambda s: s["optimise"]["dem"].update(seeds=[1, 1]), "optimise.dem.seeds: lists a seed twice"),
    (lambda s: s["optimise"]["dem"].update(seeds=[1.5]), "optimise.dem.seeds: must be non-negative integers"),
    (lambda s: s["optimise"]["dem"].update(threads=0), "optimise.dem.threads: must be an integer >= 1"),
    (lambda s: s["optimise"]["dem"].update(colour=1), "optimise.dem.colour: unknown key"),
    (lambda s: s["optimise"].update(dem=[1, 2]), "optimise.dem: must be a mapping"),
    (lambda s: s["optimise"].update(evaluator="stage1"), "optimise.dem: only used by evaluator: dem"),
    (lambda s: s["dem"].pop("duration"), "dem.duration: missing"),   # the study's DEM keys, before any run
])
def test_bad_dem_sections_one_line(tmp_path, capsys, mutate, message):
    s = _tiny_dem_study(tmp_path)
    mutate(s)
    with pytest.raises(ConfigError) as e:
        parse_optimise(s)
    assert str(e.value).startswith(message) and "\n" not in str(e.value)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(s, sort_keys=False))
    assert main(["optimise", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not (tmp_path / "o" / "optimise" / "cache" / "jobs").exists()   # refused before any DEM run


def test_dem_evaluator_refuses_a_relative_materials_file(tmp_path):
    from pipeline.optimise import dem_evaluator
    from pipeline.study import resolve_study_files

    s = _tiny_dem_study(tmp_path)
    rel = {k: v for k, v in s.items() if k != "optimise"}
    rel["materials_file"] = "materials/ginseng_ccf.yaml"
    with pytest.raises(ConfigError, match="^materials_file: 'materials/ginseng_ccf.yaml' is relative"):
        dem_evaluator(rel, tmp_path / "e")
    fixed = resolve_study_files(rel, ROOT / "studies")
    assert fixed["materials_file"] == str(ROOT / "studies" / "materials" / "ginseng_ccf.yaml")
    assert rel["materials_file"] == "materials/ginseng_ccf.yaml"          # the input is untouched


def test_cache_key_follows_the_materials_file_contents(tmp_path):
    s = _tiny_dem_study(tmp_path)
    mat = tmp_path / "mat.yaml"
    mat.write_text((ROOT / "studies" / "materials" / "ginseng_ccf.yaml").read_text())
    s["materials_file"] = str(mat)
    spec = parse_optimise(s)
    k1 = CachedEvaluator(None, s, spec, None).key([46.0])
    mat.write_text(mat.read_text().replace("density: 1050", "density: 1100"))
    assert CachedEvaluator(None, s, spec, None).key([46.0]) != k1


def _plate_height(y, length, incl_deg):
    """Upper surface of studies/tlivs_optimise.yaml's bent top deck at rest (deck frame) [m]: horizontal
    feed section at the top of the incline, inclined section through the origin."""
    a = np.radians(incl_deg)
    return np.where(y < -0.5 * length * np.cos(a), 0.5 * length * np.sin(a), -y * np.tan(a))


def test_tlivs_optimise_keeps_its_feed_clearance_and_margins():
    """studies/tlivs_optimise.yaml (the earlier walled quick-study deck, its header): ginseng as
    equivalent spheres, the feed clears the deck at every inclination level (a box 0.02 m lower
    would not at 20 deg); the frequency levels keep > 12 % from every mode; the present design
    is the middle level."""
    from pipeline import study as S
    from pipeline.study import resolve_study_files

    s = load_study(TLIVS_OPT)
    assert [sp["name"] for sp in s["feed"]["species"]] == ["ginseng", "ccf"]
    assert all("shape" not in sp for sp in s["feed"]["species"])     # the sphere variant
    spec = parse_optimise(resolve_study_files(s, TLIVS_OPT.parent))
    assert spec.evaluator == "dem" and spec.dem["runs"] == ("coupled",) and len(spec.dem["seeds"]) >= 2
    assert spec.names == ["f_hz", "m_unb_kg", "incl_deg"] and spec.design["array"] == "L9"
    for v in spec.variables:
        assert v.levels[1] == pytest.approx(v.baseline, rel=1e-12), v.name
    # feed: lowest particle bottom above the deck surface below it, at 10, 15, 20 deg
    lower = {**s["feed"], **{b: np.subtract(s["feed"][b], [0, 0, 0.02]).tolist() for b in ("box_min", "box_max")}}
    for box, ok in ((s["feed"], True), (lower, False)):
        cfg = {**s, "feed": box, "materials_file": str(ROOT / "studies" / "materials" / "ginseng_ccf.yaml")}
        gaps = []
        for incl in (10.0, 15.0, 20.0):
            spec2 = S.parse_stage2({**cfg, "deck": {**cfg["deck"], "inclination_deg": incl}}, ".")
            plan = S.plan_feed(spec2.feed, spec2.materials, 1)
            r, pos = plan.radius, plan.position
            gaps.append(np.min(pos[:, 2] - r - _plate_height(pos[:, 1], s["deck"]["length"], incl)))
        assert (min(gaps) > 0.01) if ok else (gaps[-1] < 0 < gaps[0]), gaps
    # frequency levels: >= 12 % from every rigid-body mode (the margins the comments state)
    fn = np.array(S.run_stage1(s).modal.natural_frequencies_hz)
    for f in spec.variables[0].levels:
        assert np.min(np.abs(f / fn - 1)) > 0.12, f
    # amplitude scaling: stage 1 is linear in the unbalance, so the amplitude scales with the mass
    amp = []
    for m in spec.variables[1].levels:
        t = apply_values(s, spec, [46.6324, m, 15.0])
        amp.append(np.abs(S.run_stage1(t).harmonics[0].complex))
    np.testing.assert_allclose(amp[0] / amp[1], 0.75, rtol=1e-9)
    np.testing.assert_allclose(amp[2] / amp[1], 1.25, rtol=1e-9)


def test_scatter_analysis_false_alarm_rate_is_five_percent():
    """With no factor effect at all (pure noise, 2 seeds per L9 point), a factor's range is
    called 'above the scatter' in 5 % of experiments (the studentized range's 95 % point):
    Monte Carlo over 600 experiments x 3 factors (standard error of the rate 0.005)."""
    import pandas as pd

    from pipeline.design import orthogonal_array, range_analysis
    from pipeline.optimise import scatter_analysis

    s = base_study(design={"kind": "orthogonal", "array": "L9"})
    s["optimise"]["objective"] = {"name": "recovery", "sense": "maximise"}
    spec = parse_optimise(s)
    A = orthogonal_array("L9")[:, :3]
    rng = np.random.default_rng(7)
    hits, n = 0, 600
    for _ in range(n):
        y = rng.normal(0.4, 0.05, (9, 2))
        d = pd.DataFrame({"recovery": y.mean(1), "recovery_std": y.std(1, ddof=1), "n_seeds": 2.0,
                          "objective": y.mean(1)})
        sc = scatter_analysis(spec, d, range_analysis(A, d["objective"].to_numpy(), spec.names, False))
        hits += sum(f["above_scatter"] for f in sc["factors"].values())
    assert 0.03 < hits / (3 * n) < 0.07              # +-4 standard errors
    # a real effect 10x the noise level is found, the two dead factors are not
    y = 0.4 + 0.01 * rng.standard_normal((9, 2)) + 0.2 * A[:, [0]]
    d = pd.DataFrame({"recovery": y.mean(1), "recovery_std": y.std(1, ddof=1), "n_seeds": 2.0,
                      "objective": y.mean(1)})
    sc = scatter_analysis(spec, d, range_analysis(A, d["objective"].to_numpy(), spec.names, False))
    assert sc["factors"]["kz"]["above_scatter"] and sc["df"] == 9
    assert sc["sigma_run"] == pytest.approx(np.sqrt(np.mean(d["recovery_std"] ** 2)), rel=1e-12)


def test_report_shows_the_scatter_block(tmp_path):
    from pipeline.optimise import format_report

    class Noisy(Analytic):
        def __call__(self, st):
            out = super().__call__(st)
            return {**out, "G_std": 0.5, "n_seeds": 2}

    res = run_optimisation(base_study(), Noisy())
    assert res.scatter is not None and res.scatter["se_point"] == pytest.approx(0.5 / np.sqrt(2))
    text = format_report(res)
    assert "run-to-run scatter of G" in text and "ABOVE the scatter" in text
    assert json.loads(json.dumps(res.summary()))["scatter"]["n_seeds"] == 2


def test_dem_evaluator_takes_the_largest_accepted_step_where_the_study_step_is_refused(tmp_path):
    """A design point that moves the deck too fast for the study's dem.time_step runs with the
    largest step the engine's check accepts (3 digits, rounded down): that step passes
    pipeline.dem.check_scenario for every seed, 1.1 % more fails for one; an accepted study
    step is kept as it is."""
    from dataclasses import replace

    from pipeline import study as S
    from pipeline.dem import check_scenario
    from pipeline.optimise import _stable_time_step, evaluation_base

    full = _tiny_dem_study(tmp_path)
    s = evaluation_base(full, parse_optimise(full))          # runs: [coupled], seeds: [3, 4]
    spec = S.parse_stage2(s, ".")
    motions = {"coupled": S.run_motion(S.run_stage1(s).motion, "coupled", spec.centre_of_mass)}
    same, _, dt1 = _stable_time_step(s, spec, motions)
    assert same is s and dt1 == s["dem"]["time_step"]
    s["dem"]["time_step"] = 4 * dt1
    spec4 = S.parse_stage2(s, ".")
    with pytest.raises(ConfigError, match="unstable time step"):
        check_scenario(S.build_scenario(spec4, motions["coupled"], 3)[0])
    new, spec2, dt = _stable_time_step(s, spec4, motions)
    assert new["dem"]["time_step"] == dt < 4 * dt1 and s["dem"]["time_step"] == 4 * dt1   # input untouched
    for seed in (3, 4):
        check_scenario(S.build_scenario(spec2, motions["coupled"], seed)[0])
    refused = 0                  # 3 significant digits rounded down: within 1 % of the bound
    for seed in (3, 4):
        sc = S.build_scenario(spec2, motions["coupled"], seed)[0]
        try:
            check_scenario(replace(sc, dem=replace(sc.dem, time_step=1.011 * dt)))
        except ConfigError as exc:
            refused += "unstable time step" in str(exc)
    assert refused >= 1
