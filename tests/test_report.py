"""Stage 3 report: efficiency table from hand-made runs, the paper-comparison rule, and a
self-contained HTML page with the PNGs embedded."""

import base64
import json
import math
import re

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from pipeline import metrics as M
from pipeline import report
from synthetic_run import accounting_case, study_case

SQ = math.sqrt(15 / 16)   # spread of 4 equal lanes over their band, relative to uniform


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    return report.stage3(study_case(root / "runs"), root / "stage3", figures=False), root


def test_efficiency_table_by_hand(study):
    res, root = study
    t = pd.read_csv(root / "stage3" / "efficiency.csv")
    assert t["run"].tolist() == ["x", "y", "z", "rx", "ry", "rz", "coupled"]
    # 189 of 225 ginseng (0.05 kg) over the end; 122 of 200 CCF (1 g) through, 6 over the end
    assert t["product_recovery [-]"].to_numpy() == pytest.approx(np.full(7, 189 / 225), rel=1e-12)
    assert t["fines_removal [-]"].to_numpy() == pytest.approx(np.full(7, 0.61), rel=1e-12)
    assert t["product_purity [-]"].iloc[0] == pytest.approx(9.45 / 9.456, rel=1e-12)
    assert t["newton_efficiency [-]"].iloc[0] == pytest.approx(0.84 + 0.61 - 1, rel=1e-12)
    assert t["hancock_efficiency [-]"].iloc[0] == pytest.approx(0.84 - 0.006 / 0.2, rel=1e-12)
    m = t.set_index("run")
    assert m.loc["x", "lateral_spread [-]"] == pytest.approx(SQ, rel=1e-9)
    assert m.loc["y", "lateral_spread [-]"] == pytest.approx(SQ / 2, rel=1e-9)
    assert m.loc["ry", "lateral_spread [-]"] == pytest.approx(math.sqrt((0.25**2 + 0.35**2) / 2) / (0.8 / math.sqrt(12)), rel=1e-9)
    assert m.loc["y", "transport_speed [m/s]"] == pytest.approx(0.3, rel=1e-9)
    assert m.loc["x", "transport_speed [m/s]"] == pytest.approx(0.1, rel=1e-9)
    assert m.loc["z", "stratification [m]"] == pytest.approx(0.004, rel=1e-9)
    assert m.loc["y", "drift_speed [m/s]"] == pytest.approx(0.0, abs=1e-12)   # the hand-made beds do not move
    assert m.loc["rx", "middle_accumulation [-]"] == pytest.approx(1.0, rel=1e-12)
    assert m.loc["y", "middle_accumulation [-]"] == pytest.approx(0.0, abs=1e-12)
    assert m.loc["ry", "side_concentration [-]"] == pytest.approx(1.0, rel=1e-12)
    assert m.loc["y", "side_concentration [-]"] == pytest.approx(-1.0, rel=1e-12)
    assert m.loc["rz", "annularity [-]"] == pytest.approx(1.0, rel=1e-12)
    md = (root / "stage3" / "efficiency.md").read_text()
    assert md.count("\n") == 2 + 7 and "| product_recovery [-] |" in md.splitlines()[0] + " |"
    bal = pd.read_csv(root / "stage3" / "accounting.csv")
    assert (bal["mass_residual [kg]"].abs() < 1e-12).all()


def test_paper_comparison_verdicts(study):
    res, root = study
    c = res["comparison"]
    assert c["verdict"].tolist() == ["reproduced", "not reproduced"] + ["reproduced"] * 6   # 84.0 % vs 87.7 / 90.1
    assert "3.7" in c["reference"].iloc[0] and "6.1" in c["reference"].iloc[1]
    assert pd.read_csv(root / "stage3" / "comparison.csv")["verdict"].tolist() == c["verdict"].tolist()


def _table(**over):
    base = {"lateral_spread [-]": 0.5, "transport_speed [m/s]": 0.1, "stratification [m]": 0.0,
            "middle_accumulation [-]": 0.0, "side_concentration [-]": 0.0, "annularity [-]": 0.0}
    rows = []
    for dof in ("x", "y", "z", "rx", "ry", "rz"):
        row = {"run": dof, "dof": dof, "product_recovery [-]": 0.5} | base
        row.update(over.get(dof, {}))
        rows.append(row)
    return pd.DataFrame(rows)


def test_comparison_rule_margins():
    t = _table(x={"lateral_spread [-]": 0.54}, y={"transport_speed [m/s]": 0.111},
               z={"stratification [m]": 0.00011}, rx={"middle_accumulation [-]": 0.09},
               ry={"side_concentration [-]": 0.5}, rz={"annularity [-]": -0.5})
    v = report.paper_comparison(t).set_index("item")["verdict"]
    assert v["x: lateral_spread [-]"] == "not reproduced"        # 8 % above the median < 10 %
    assert v["y: transport_speed [m/s]"] == "reproduced"         # 11 % above
    assert v["z: stratification [m]"] == "reproduced"            # 0.11 mm > 0.1 mm
    assert v["rx: middle_accumulation [-]"] == "not reproduced"  # 0.09 < 0.10
    assert v["ry: side_concentration [-]"] == "reproduced"
    assert v["rz: annularity [-]"] == "not reproduced"           # a heaped centre
    assert v.iloc[0].startswith("not assessed")                   # no coupled run
    # a negative measure never reproduces, however far above the others
    t2 = _table(y={"transport_speed [m/s]": -0.01}, **{d: {"transport_speed [m/s]": -0.5} for d in ("x", "z", "rx", "ry", "rz")})
    assert report.paper_comparison(t2).set_index("item")["verdict"]["y: transport_speed [m/s]"] == "not reproduced"
    # a missing run is not assessed
    assert report.paper_comparison(_table().iloc[:5]).set_index("item")["verdict"]["rz: annularity [-]"].startswith("not assessed")
    # a DOF stage 1 leaves still is not assessed; an imposed one is marked as a what-if
    t3 = t.assign(drive=["still (stage 1)", "stage 1", "stage 1", "stage 1", "imposed", "still (stage 1)"])
    v3 = report.paper_comparison(t3).set_index("item")["verdict"]
    assert v3["x: lateral_spread [-]"].startswith("not assessed: stage 1 leaves this DOF still")
    assert v3["ry: side_concentration [-]"] == "reproduced (imposed what-if motion)"
    assert v3["y: transport_speed [m/s]"] == "reproduced"


def test_html_is_one_self_contained_file(tmp_path):
    runs = study_case(tmp_path / "runs", dofs=("z", "coupled"))
    report.stage3(runs, tmp_path / "s3")
    html = (tmp_path / "s3" / "report.html").read_text()
    imgs = re.findall(r"<img [^>]*src='([^']*)'", html)
    # measures + passage + (velocity, distribution) per run
    assert len(imgs) == 2 + 2 * 2 and all(s.startswith("data:image/png;base64,") for s in imgs)
    for s in imgs:
        assert base64.b64decode(s.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert "href=" not in html and "<table>" in html and "[TLIVS]" in html
    md = (tmp_path / "s3" / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(links) == 6 and all((tmp_path / "s3" / link).is_file() for link in links)
    assert (tmp_path / "s3" / "z" / "velocity_field.csv").is_file()
    prov = (tmp_path / "s3" / "provenance.json").read_text()
    assert '"run.json"' in prov and len(re.findall(r"[0-9a-f]{64}", prov)) == 6


def test_velocity_field_csv_matches_the_field(tmp_path):
    runs = study_case(tmp_path / "runs", dofs=("y",))
    report.stage3(runs, tmp_path / "s3", figures=False)
    f = pd.read_csv(tmp_path / "s3" / "y" / "velocity_field.csv")
    assert sorted(f["time [s]"].unique()) == [0.5, 1.0, 1.5]      # nearest frames to 1/6, 1/2, 5/6 of 2 s
    full = f[f["count"] > 0]
    assert full["v1_s [m/s]"].to_numpy() == pytest.approx(np.full(len(full), 0.3), abs=1e-12)
    assert full["v2 [m/s]"].to_numpy() == pytest.approx(np.full(len(full), 0.02), abs=1e-12)
    assert full["mass [kg]"].sum() == pytest.approx(3 * (36 * 0.05 + 72 * 0.001), rel=1e-12)


def test_markdown_table_format():
    md = report.markdown_table_sig(pd.DataFrame({"a [-]": [0.123456, float("nan")], "b": ["x|y", "z"]}))
    assert md.splitlines() == ["| a [-] | b |", "|---|---|", "| 0.1235 | x\\|y |", "| – | z |"]


def test_discover_runs_in_dof_order(tmp_path):
    study_case(tmp_path / "runs", dofs=("coupled", "rz", "x"))
    (tmp_path / "runs" / "notes").mkdir()
    found = report.discover_runs(tmp_path / "runs")
    assert list(found) == ["x", "rz", "coupled"] and found["rz"] == tmp_path / "runs" / "rz"
    with pytest.raises(report.ConfigError, match="no run folders"):
        report.discover_runs(tmp_path / "runs" / "notes")


def test_repeated_seeds_mean_and_scatter():
    a = _table(y={"transport_speed [m/s]": 0.13})
    b = _table(y={"transport_speed [m/s]": 0.10})           # a second seed: mean 0.115, 15 % above 0.1
    b["run"] = b["run"] + "_seed2"
    both = pd.concat([a, b], ignore_index=True)
    v = report.paper_comparison(both).set_index("item")
    assert v.loc["y: transport_speed [m/s]", "model"] == "0.115"
    assert v.loc["y: transport_speed [m/s]", "verdict"] == "reproduced"
    assert report.paper_comparison(b).set_index("item").loc["y: transport_speed [m/s]", "verdict"] == "not reproduced"
    sc = report.scatter_table(both).set_index(["dof", "measure"])
    assert sc.loc[("y", "transport_speed [m/s]"), "n"] == 2
    assert sc.loc[("y", "transport_speed [m/s]"), "std"] == pytest.approx(0.03 / 2 ** 0.5, rel=1e-12)
    assert sc.loc[("x", "transport_speed [m/s]"), "std"] == pytest.approx(0.0, abs=1e-15)


def test_differences_from_the_still_deck_paired_by_seed_with_holm():
    """Three seeds each of a still deck (x, shared by ry) and of z: the runs of one seed are a
    pair (scipy's ttest_rel on them); ry's copies are not more reference samples; Holm's
    correction over the table; rows without a seed column pair by the run name's suffix."""
    rows = []
    for seed, (still, z, y) in enumerate([(0.36, 0.33, 0.40), (0.37, 0.34, 0.37), (0.38, 0.36, 0.35)], start=1):
        rows += [{"run": f"x_s{seed}", "dof": "x", "drive": "still (stage 1)", "shared_with": "", "seed": seed,
                  "fines_removal [-]": still},
                 {"run": f"ry_s{seed}", "dof": "ry", "drive": "still (stage 1)", "shared_with": f"x_s{seed}",
                  "seed": seed, "fines_removal [-]": still},
                 {"run": f"z_s{seed}", "dof": "z", "drive": "stage 1", "shared_with": "", "seed": seed,
                  "fines_removal [-]": z},
                 {"run": f"y_s{seed}", "dof": "y", "drive": "stage 1", "shared_with": "", "seed": seed,
                  "fines_removal [-]": y}]
    d = report.difference_table(pd.DataFrame(rows)).set_index(["dof", "measure"])
    assert list(d.index) == [("y", "fines_removal [-]"), ("z", "fines_removal [-]")]   # ry: a copy of the reference
    r = d.loc[("z", "fines_removal [-]")]
    ref = stats.ttest_rel([0.33, 0.34, 0.36], [0.36, 0.37, 0.38])     # differences -0.03, -0.03, -0.02
    assert r["test"] == "paired t" and r["n"] == 3
    assert r["difference"] == pytest.approx(-0.0266667, rel=1e-5)
    assert (r["t"], r["p"]) == pytest.approx((ref.statistic, ref.pvalue), rel=1e-9)
    p_y = d.loc[("y", "fines_removal [-]"), "p"]
    lo, hi = sorted([r["p"], p_y])                                   # Holm with m = 2: 2 p_(1), max(2 p_(1), p_(2))
    assert r["p (Holm)"] == pytest.approx(2 * lo if r["p"] == lo else max(2 * lo, hi), rel=1e-12)
    low, high = ref.confidence_interval(0.95)
    assert (r["ci95 low"], r["ci95 high"]) == pytest.approx((low, high), rel=1e-9)
    assert not r["resolved"]                                           # t = -8, 2 dof: p = 0.015
    for r, v in zip([r for r in rows if r["dof"] == "z"], (0.300, 0.311, 0.322)):
        r["fines_removal [-]"] = v             # differences -0.060, -0.059, -0.058: t = -103.9
    d = report.difference_table(pd.DataFrame(rows)).set_index(["dof", "measure"])
    assert d.loc[("z", "fines_removal [-]"), "resolved"] and not d.loc[("y", "fines_removal [-]"), "resolved"]
    assert report.difference_table(pd.DataFrame(rows[:4])).empty    # one still run: no scatter
    old = pd.DataFrame([r for r in rows if r["dof"] != "ry"]).drop(columns=["shared_with", "seed"])
    d_old = report.difference_table(old).set_index(["dof", "measure"])
    assert d_old.loc[("z", "fines_removal [-]"), "t"] == pytest.approx(d.loc[("z", "fines_removal [-]"), "t"], rel=1e-12)
    unpaired = pd.DataFrame(rows).assign(seed=[1, 1, 4, 4, 2, 2, 5, 5, 3, 3, 6, 6])   # no seed in common
    r = report.difference_table(unpaired).set_index(["dof", "measure"]).loc[("z", "fines_removal [-]")]
    ref = stats.ttest_ind([0.300, 0.311, 0.322], [0.36, 0.37, 0.38], equal_var=False)
    assert r["test"] == "Welch t" and r["p"] == pytest.approx(ref.pvalue, rel=1e-9)


def test_dof_curves_hold_a_final_run_beyond_its_end(tmp_path):
    """Two seeds of one DOF, ending at 2 s and 3 s: the mean eta(t) reaches 3 s only where the
    run that ended at 2 s can no longer change (its top deck empty), holding its final 0.8
    (8 of 10 roots off, tests/synthetic_run.py); otherwise it stops at the shorter run's 2 s."""
    def run(name, longer=False, **meta):
        folder = accounting_case(tmp_path / name)
        if longer:   # the last frame (2 s) again at 3 s: nothing moved in between
            frames = pd.read_parquet(folder / "particles.parquet")
            last = frames[frames["time"] == 2.0].assign(time=3.0)
            pd.concat([frames, last]).to_parquet(folder / "particles.parquet", index=False)
            meta["duration"] = 3.0
        path = folder / "run.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), **meta}))
        return M.analyse_run(folder)

    longer = run("b", longer=True)
    assert longer.known_until() == 3.0
    for name, stop, end in (("final", M.EMPTY, 3.0), ("cut", "dem.duration (2 s)", 2.0)):
        shorter = run(name, stop_reason=stop)
        assert shorter.known_until("fines_passage [-]") == (math.inf if stop == M.EMPTY else 2.0)
        c = report.dof_curves([shorter, longer], "product_recovery [-]")
        assert c["time [s]"].iloc[-1] == pytest.approx(end, rel=1e-12)
        assert c["min"].iloc[-1] == pytest.approx(0.8, rel=1e-12) == c["max"].iloc[-1]
        assert (c["n"] == 2).all()
