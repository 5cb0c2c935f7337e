"""Time-step convergence of a study's measures: the evidence for a step longer than the paper's.

A DEM step is a fraction of the Rayleigh step of the smallest sphere. The paper chose 5 %;
EDEM's guidance is 10-40 % (20 % usual). A longer step is legitimate only where the measures
do not change: this module runs the same runs and seeds at several fractions and compares
every measure with the runs at the smallest fraction, pair by pair (same run, same seed: the
same initial charge), with the paired test of :mod:`pipeline.statistics` and Holm's correction
over the whole table. The step adopted is the largest fraction none of whose measures differs
(adjusted p >= 0.01) from the reference.

``screenlab converge STUDY --fractions 0.05,0.1,0.2,0.3 --runs coupled,x --seeds 1,2,3``
writes ``out/<study>_converge/rayleigh_<f>/`` (a study output folder per fraction) and
``convergence.csv`` / ``convergence.md`` with the table and the fraction adopted.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from pipeline.config import ConfigError, load_yaml
from pipeline.statistics import RESOLVED_P, paired_difference, with_holm

MEASURES = ("product_recovery [-]", "T50 [s]", "fines_removal [-]", "fines_passage_rate [1/s]",
            "transport_speed [m/s]")


def fraction_study(study: Path, fraction: float, out: Path, min_steps_per_contact: float | None = None) -> Path:
    """A copy of ``study`` in ``out`` whose DEM step is ``fraction`` of the Rayleigh step (and, if
    given, whose guard ``dem.min_steps_per_contact`` is lowered to ``min_steps_per_contact``)."""
    import yaml

    from pipeline import output
    from pipeline.study import resolve_study_files

    if not 0 < fraction <= 1:
        raise ConfigError("--fractions", f"each must lie in (0, 1], got {fraction:g}")
    config = load_yaml(study)
    dem = dict(config.get("dem") or {})
    dem.pop("time_step", None)
    dem["rayleigh_fraction"] = float(fraction)
    if min_steps_per_contact is not None:
        dem["min_steps_per_contact"] = float(min_steps_per_contact)
    config = resolve_study_files(dict(config, dem=dem), study.parent)
    path = out / study.name
    output.write_text(path, f"# {study} at {100 * fraction:g} % of the Rayleigh step\n"
                      + yaml.safe_dump(config, sort_keys=False))
    return path.absolute()


def convergence_table(tables: dict, measures=MEASURES, alpha: float = RESOLVED_P) -> pd.DataFrame:
    """Each fraction's measures against the smallest fraction's, paired by run and seed.

    Parameters
    ----------
    tables : {fraction [-]: efficiency table (pipeline.report.efficiency_table) of its runs}
    measures : columns to compare

    Returns
    -------
    DataFrame ``fraction, measure, n, mean, reference mean, difference, ci95 low, ci95 high,
    p, p (Holm), resolved`` (one row per fraction above the reference and measure; pairs are
    the (run, seed) present in both with finite values, at least two).
    """
    ref_f = min(tables)
    key = ["run", "seed"]
    ref = tables[ref_f]
    rows = []
    for f in sorted(tables):
        if f == ref_f:
            continue
        both = tables[f].merge(ref, on=key, suffixes=("", " ref"))
        for m in measures:
            if m not in both:
                continue
            pair = both[[m, f"{m} ref"]].astype(float).dropna()
            if len(pair) < 2:
                continue
            d = paired_difference(pair[m], pair[f"{m} ref"])
            rows.append({"fraction": f, "measure": m, "n": d.n, "mean": d.mean_a, "reference mean": d.mean_b,
                         "difference": d.difference, "ci95 low": d.ci_low, "ci95 high": d.ci_high, "p": d.p})
    out = pd.DataFrame(rows)
    return with_holm(out, alpha) if not out.empty else out


def adopted_fraction(table: pd.DataFrame, fractions) -> float:
    """The largest fraction such that neither it nor any smaller one has a resolved difference
    from the reference (the smallest fraction)."""
    chosen = min(fractions)
    for f in sorted(fractions):
        if f == chosen:
            continue
        rows = table[table["fraction"] == f] if not table.empty else table
        if rows.empty or rows["resolved"].any():
            break
        chosen = f
    return chosen


def run_convergence(study, out, fractions, runs: str | None = None, seeds: str | None = None,
                    log=print, min_steps_per_contact: float | None = None, **run_options) -> dict:
    """Run the study's ``runs`` and ``seeds`` at every fraction (each a full study output folder)
    and write ``convergence.csv``/``.md``. Returns ``{"table", "adopted", "tables", "notes"}``.

    A fraction whose step the study's resolution guard (``dem.min_steps_per_contact``, default
    10 steps per Hertz contact) refuses is left out with a note, or, with
    ``min_steps_per_contact``, run with the guard lowered to it for that fraction only: the
    study's other fractions keep their own guard (and a resumed convergence its finished runs).
    A fraction with a lowered guard can be adopted only as evidence for lowering the guard."""
    from pipeline import output
    from pipeline.report import markdown_table_sig
    from pipeline.study import run_study

    study, out = Path(study).absolute(), Path(out)
    fractions = sorted({float(f) for f in fractions})
    if len(fractions) < 2:
        raise ConfigError("--fractions", "give at least two fractions (the smallest is the reference)")
    tables = {}
    notes = []
    lowered = []   # fractions run with the study's guard lowered
    for f in fractions:
        folder = out / f"rayleigh_{f:g}"
        log(f"convergence: {100 * f:g} % of the Rayleigh step -> {folder}")
        try:
            res = run_study(fraction_study(study, f, folder), folder, runs=runs, seeds=seeds, log=log, **run_options)
        except ConfigError as err:
            if "unstable time step" not in err.reason:
                raise
            if min_steps_per_contact is None:   # the study's own guard refuses this step
                notes.append(f"{100 * f:g} %: refused by the study's resolution guard ({err.reason})")
                log(f"convergence: {notes[-1]}")
                continue
            notes.append(f"{100 * f:g} %: run with dem.min_steps_per_contact lowered to "
                         f"{min_steps_per_contact:g} (the study's guard refuses it: {err.reason})")
            log(f"convergence: {notes[-1]}")
            res = run_study(fraction_study(study, f, folder, min_steps_per_contact), folder, runs=runs,
                            seeds=seeds, log=log, **run_options)
            lowered.append(f)
        tables[f] = res["table"]
    if min(fractions) not in tables or len(tables) < 2:
        raise ConfigError("--fractions", "the reference (smallest) fraction and at least one other must "
                          "run: " + "; ".join(notes))
    fractions = sorted(tables)
    table = convergence_table(tables)
    # a step the study's own guard refuses is evidence, not a choice: adopted only within the guard
    adopted = adopted_fraction(table, [f for f in fractions if f not in lowered])
    beyond = adopted_fraction(table, fractions)
    if beyond > adopted:
        notes.append(f"no resolved difference up to {100 * beyond:g} % with the guard lowered: evidence "
                     "for lowering dem.min_steps_per_contact, if the differences' sizes allow it")
    text = (f"# Time-step convergence of {study.name}\n\nReference: {100 * fractions[0]:g} % of the Rayleigh "
            f"step. Pairs: the same run and seed at each fraction (the same initial charge). Paired t, 95 % "
            f"interval, Holm-adjusted p over the table; resolved where p (Holm) < {RESOLVED_P:g}.\n\n"
            + (markdown_table_sig(table) if not table.empty else "(no pairs)\n")
            + f"\nAdopted: {100 * adopted:g} % of the Rayleigh step (the largest fraction within the study's "
              "resolution guard with no resolved difference from the reference, nor any smaller one). Not "
              "resolved is not the same as equal: read the differences and their intervals.\n"
            + "".join(f"\n- {n}" for n in notes) + ("\n" if notes else ""))
    output.write_csv(out / "convergence.csv", table)
    output.write_text(out / "convergence.md", text)
    log(f"convergence: adopted {100 * adopted:g} % of the Rayleigh step ({out / 'convergence.md'})")
    return {"table": table, "adopted": adopted, "tables": tables, "notes": notes}
