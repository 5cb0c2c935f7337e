"""pipeline/convergence.py: the time-step convergence table on hand-made efficiency tables, the
adopted step, and the per-fraction study copy."""

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from pipeline.convergence import adopted_fraction, convergence_table, fraction_study
from tiny_study import ROOT, write_tiny


def _table(values, drift=0.0):
    """Runs x and coupled, seeds 1-3; eta of run r, seed s = values[r][s] + drift."""
    return pd.DataFrame([{"run": f"{r}_s{s}", "seed": s, "product_recovery [-]": v + drift}
                         for r, vs in values.items() for s, v in zip((1, 2, 3), vs)])


def test_paired_by_run_and_seed_with_holm_and_the_adopted_step():
    base = {"x": [0.10, 0.30, 0.20], "coupled": [0.60, 0.75, 0.70]}
    tables = {0.05: _table(base), 0.1: _table(base, 0.001), 0.2: _table(base, 0.05), 0.3: _table(base, 0.2)}
    tables[0.1].loc[0, "product_recovery [-]"] += 0.004            # some scatter in the differences
    tables[0.2].loc[1, "product_recovery [-]"] += 0.003
    tables[0.3].loc[2, "product_recovery [-]"] += 0.01
    t = convergence_table(tables, measures=("product_recovery [-]",)).set_index("fraction")
    assert list(t.index) == [0.1, 0.2, 0.3]
    a, b = tables[0.2]["product_recovery [-]"], tables[0.05]["product_recovery [-]"]
    ref = stats.ttest_rel(a, b)                                     # 6 pairs (2 runs x 3 seeds)
    assert t.loc[0.2, "n"] == 6 and t.loc[0.2, "p"] == pytest.approx(ref.pvalue, rel=1e-9)
    assert not t.loc[0.1, "resolved"] and t.loc[0.2, "resolved"] and t.loc[0.3, "resolved"]
    assert adopted_fraction(t.reset_index(), list(tables)) == 0.1
    t = t.reset_index()
    t.loc[t["fraction"] == 0.2, "resolved"] = False                  # 0.3 differs, so 0.3 is out
    assert adopted_fraction(t, list(tables)) == 0.2
    t.loc[t["fraction"] == 0.1, "resolved"] = True                   # a smaller step differs: stop there
    assert adopted_fraction(t, list(tables)) == 0.05


def test_fraction_study_sets_the_rayleigh_fraction(tmp_path):
    from pipeline import study as S
    from pipeline.config import ConfigError, load_yaml

    path = write_tiny(tmp_path)
    copy = fraction_study(path, 0.2, tmp_path / "f")
    spec = S.parse_stage2(load_yaml(copy), copy.parent)
    assert spec.dem["rayleigh_fraction"] == 0.2 and "time_step" not in spec.dem
    with pytest.raises(ConfigError, match="--fractions"):
        fraction_study(path, 1.5, tmp_path / "g")


def test_a_step_the_guard_refuses_is_left_out_or_run_with_the_guard_lowered(tmp_path, monkeypatch):
    """Fractions whose step breaks dem.min_steps_per_contact: without the option they are left
    out with a note; with it, only their copies get the lowered guard."""
    from pipeline import study as S
    from pipeline.config import ConfigError, load_yaml
    from pipeline.convergence import run_convergence

    base = {"x": [0.10, 0.30, 0.20], "coupled": [0.60, 0.75, 0.70]}
    seen = {}

    def fake_run_study(path, folder, **_):
        dem = load_yaml(path)["dem"]
        f = dem["rayleigh_fraction"]
        seen[f] = dem.get("min_steps_per_contact")
        if f > 0.15 and seen[f] is None:
            raise ConfigError("dem.rayleigh_fraction", "unstable time step: 9.3 steps per Hertz contact")
        table = _table(base)
        table["product_recovery [-]"] += np.random.default_rng(int(100 * f)).normal(0.0, 0.01, len(table))
        return {"table": table}   # scatter only: no fraction differs

    monkeypatch.setattr(S, "run_study", fake_run_study)
    path = write_tiny(tmp_path)
    res = run_convergence(path, tmp_path / "a", [0.05, 0.1, 0.2], log=lambda *_: None)
    assert list(res["tables"]) == [0.05, 0.1] and "20 %: refused" in res["notes"][0]
    assert "refused" in (tmp_path / "a" / "convergence.md").read_text()
    res = run_convergence(path, tmp_path / "b", [0.05, 0.1, 0.2], log=lambda *_: None, min_steps_per_contact=5)
    assert list(res["tables"]) == [0.05, 0.1, 0.2] and "lowered to 5" in res["notes"][0]
    assert seen == {0.05: None, 0.1: None, 0.2: 5.0}
    assert res["adopted"] == 0.1 and "up to 20 % with the guard lowered" in res["notes"][1]
    with pytest.raises(ConfigError, match="--fractions"):
        run_convergence(path, tmp_path / "c", [0.2, 0.3], log=lambda *_: None)
