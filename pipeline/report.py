"""Stage 3 and stage-1 figures and tables.

Plot functions take data and return a matplotlib Figure (tests check the data, not
pixels); the caller saves it with :func:`pipeline.output.save_figure`.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # no display: figures are files

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from pipeline import DOF_NAMES
from pipeline.response import Sweep

_UNIT = {"x": "mm", "y": "mm", "z": "mm", "rx": "mrad", "ry": "mrad", "rz": "mrad"}


def markdown_table(frame: pd.DataFrame, digits: int = 3) -> str:
    """A DataFrame as a GitHub Markdown table (floats to ``digits`` decimals, NaN/None as '–')."""
    def cell(value):
        if value is None or (isinstance(value, float) and np.isnan(value)):
            return "–"
        if isinstance(value, (float, np.floating)):
            return f"{value:.{digits}f}"
        return str(value)

    lines = ["| " + " | ".join(map(str, frame.columns)) + " |", "|" + "---|" * len(frame.columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join(lines) + "\n"


def sweep_frame(sweep: Sweep) -> pd.DataFrame:
    """Amplitude–frequency table: ``frequency [Hz]`` and one column per DOF [m] / [rad]."""
    data = {"frequency [Hz]": sweep.frequency_hz}
    for j, name in enumerate(DOF_NAMES):
        data[f"{name} [{'m' if j < 3 else 'rad'}]"] = sweep.amplitude[:, j]
    return pd.DataFrame(data)


def sweep_figure(sweep: Sweep, title: str = "") -> plt.Figure:
    """Amplitude–frequency curves, translations and rotations, with the modes marked."""
    fig, axes = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for ax, dofs, unit in ((axes[0], range(3), "mm"), (axes[1], range(3, 6), "mrad")):
        values = sweep.amplitude[:, list(dofs)] * 1e3
        top = values.max()
        for j in dofs:
            curve = sweep.amplitude[:, j] * 1e3
            if top > 0 and curve.max() > 1e-9 * top:  # a DOF the excitation does not move is left out
                ax.semilogy(sweep.frequency_hz, curve, label=DOF_NAMES[j])
        if top > 0:
            ax.set_ylim(bottom=max(values[values > 0].min(), top * 1e-8) / 2)
        ax.set_ylabel(f"amplitude [{unit}]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="upper right", ncol=3)
        for n, fn in enumerate(sweep.natural_frequencies_hz):
            if sweep.frequency_hz[0] <= fn <= sweep.frequency_hz[-1]:
                ax.axvline(fn, color="grey", ls="--", lw=0.8)
                if ax is axes[0]:
                    # alternate heights so that close modes stay legible
                    ax.annotate(f"{n + 1}: {fn:.2f} Hz", (fn, 0.98 - 0.2 * (n % 2)), xycoords=("data", "axes fraction"),
                                rotation=90, va="top", ha="right", fontsize=7, color="grey")
        ax.axvline(sweep.operating_hz, color="red", lw=1.2)
    axes[0].set_title(title or "Amplitude–frequency response (modes dashed, operating frequency red)")
    axes[1].set_xlabel("excitation frequency [Hz]")
    fig.tight_layout()
    return fig


def trajectory_frame(times: np.ndarray, paths: dict[str, np.ndarray]) -> pd.DataFrame:
    """Long table of point paths: ``point, time [s], ux [m], uy [m], uz [m]``."""
    rows = [pd.DataFrame({"point": name, "time [s]": times, "ux [m]": p[:, 0], "uy [m]": p[:, 1], "uz [m]": p[:, 2]})
            for name, p in paths.items()]
    return pd.concat(rows, ignore_index=True)


def trajectory_figure(paths: dict[str, np.ndarray], title: str = "") -> plt.Figure:
    """Point trajectories over one period: side view (y–z) and top view (x–y), in mm."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    for name, p in paths.items():
        mm = p * 1e3
        axes[0].plot(mm[:, 1], mm[:, 2], label=name)
        axes[1].plot(mm[:, 0], mm[:, 1], label=name)
    for ax, (a, b), view in ((axes[0], ("y", "z"), "side view"), (axes[1], ("x", "y"), "top view")):
        ax.set_xlabel(f"u{a} [mm]")
        ax.set_ylabel(f"u{b} [mm]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.set_title(view)
    axes[0].legend(fontsize=8)
    fig.suptitle(title or "Trajectories over one period")
    fig.tight_layout()
    return fig


# ============================================================================= stage 3
# Tables, figures and the report of the DEM runs of a study (pipeline/metrics.py computes
# the numbers).  Everything below only adds to the stage-1 functions above.
import base64
import html as _html
import math
from dataclasses import dataclass
from pathlib import Path

from pipeline.config import ConfigError
from pipeline.statistics import RESOLVED_P, with_holm

RUN_ORDER = DOF_NAMES + ("coupled",)

# [TLIVS], section "Empirical test": ginseng screened out 6.14 kg -> 87.7 % (EDEM simulation),
# 6.31 kg -> 90.1 % (prototype); "a simulation error of no more than 5 % can indicate the
# correctness of the established model" (read as 5 percentage points, like their 2.4 %).
PAPER_SIMULATION = 0.877
PAPER_PROTOTYPE = 0.901
PAPER_TOLERANCE = 0.05

# The six per-DOF findings of [TLIVS] (conclusions, Figs. 8-13) and the measure expressing each.
FINDINGS = {
    "x": ("lateral_spread [-]", "x-translation mainly promotes the dispersion of MMs evenly across the width (Fig. 8)"),
    "y": ("transport_speed [m/s]", "y-translation mainly increases the velocity of MMs towards the outlet (Fig. 9)"),
    "z": ("stratification [m]", "z-translation mainly causes MMs to stratify, CCF under ginseng (Fig. 10)"),
    "rx": ("middle_accumulation [-]", "rotation about x stacks MMs in the middle of the screen surface (Fig. 11)"),
    "ry": ("side_concentration [-]", "rotation about y moves MMs to the side plates, U-shaped free zone in the middle (Fig. 12)"),
    "rz": ("annularity [-]", "rotation about z forms an annular structure around the centre of the screen (Fig. 13)"),
}
# margin by which the DOF's measure must exceed the median of the other single-DOF runs:
# ("rel", f): by f x |median| (positive-scale measures); ("abs", a): by a (same unit)
FINDING_MARGIN = {
    "lateral_spread [-]": ("rel", 0.10),
    "transport_speed [m/s]": ("rel", 0.10),
    "stratification [m]": ("abs", 1e-4),       # 0.1 mm, a tenth of [TLIVS]'s 1 mm CCF sphere
    "middle_accumulation [-]": ("abs", 0.10),  # contrast indices lie in [-1, 1]
    "side_concentration [-]": ("abs", 0.10),
    "annularity [-]": ("abs", 0.10),
}

FINDING_RULE = (
    "A DOF's finding counts as reproduced when its run's measure is positive and exceeds the median "
    "of the same measure over the other single-DOF runs by the margin: 10 % of that median for "
    "lateral spread and transport speed, 0.1 mm for stratification, 0.10 for the contrast indices "
    "(middle accumulation, side concentration, annularity, which lie in [-1, 1] with 0 = uniform). "
    "Where a DOF has several runs (repeated seeds) their mean is used. "
    "Otherwise it is not reproduced; a missing run or measure is not assessed. The coupled run's "
    "ginseng recovery ([TLIVS] Eq. 57) reproduces the paper when it lies within 5 percentage points "
    "of its value, the paper's own criterion.")


MEASURES_TEXT = (
    "Top deck as a two-product separation. eta (product_recovery) = m_s/M ([TLIVS] Eq. 57): product mass "
    "discharged over the discharge end of the top deck by the end of the run over the product mass fed; "
    "product still on the deck counts as not recovered. product_recovery_at: eta at the report's eta_at time. "
    "T50, T90: the first time eta reaches 50 % and 90 % (blank: not within the run). fines_removal: fines mass "
    "through the top deck over the fines fed. fines_passage_rate: the passage hazard k_p [1/s] of the fines, "
    "passages over the mass-weighted time at risk in the second half of the run, or in the measuring window "
    "after a steady state (discharge and loss are "
    "competing outcomes, not passage). purity: product share of the overflow. Newton efficiency = eta + "
    "fines_removal - 1; Hancock efficiency = product minus fines recovery to the overflow (they differ by "
    "the fines still on the deck or lost). Bed measures, from the frames of the run's second half, particles "
    "over the top deck and within bed_height of it: transport_speed = mass-weighted mean velocity down the "
    "slope relative to the moving deck; drift_speed = the same from the displacements between frames; "
    "stratification = mean underside height of the product minus that of the fines [m] (> 0: fines under "
    "the product); lateral_spread = standard deviation across the width over that of a uniform spread "
    "(1 = even); middle_accumulation, side_concentration, annularity = contrasts (rho_a - rho_b)/(rho_a + "
    "rho_b) of bed mass per area between the middle third of the length and the end thirds, the outer "
    "quarters of the width and the middle half, the ring R/3..R and the central disk (0 = uniform). stop: "
    "why the run ended (the study's dem.until rule, or its duration).")
RECOVERY_TEXT = (
    "eta(t) = product discharged by t / product fed by t, and the fines' passage by t / fines fed by t. One line "
    "per DOF: the mean over its seeds, the band from the lowest to the highest seed, up to the end of the "
    "shortest of them (a run that stopped early says nothing of later times). The number of seeds is in the legend.")
DIFFERENCE_RULE = (
    "Each driven DOF against the still deck. The runs of one seed share their initial charge, so they "
    "are compared in pairs: the per-seed differences give the mean difference, its 95 % confidence "
    "interval and a two-sided paired t-test (independent samples, Welch's t, where fewer than two "
    "seeds are common). The p-values are adjusted by Holm's method over every comparison of the "
    f"table; a difference is resolved where the adjusted p < {RESOLVED_P:g}.")


def _run_key(name_dof):
    name, dof = name_dof
    return (RUN_ORDER.index(dof) if dof in RUN_ORDER else len(RUN_ORDER), name)


def efficiency_table(runs) -> pd.DataFrame:
    """One row per run (:class:`pipeline.metrics.RunMetrics`), in DOF order, coupled last."""
    rows = [r.row() for r in runs]
    rows.sort(key=lambda r: _run_key((r["run"], r["dof"])))
    return pd.DataFrame(rows)


def _fmt(value) -> str:
    if isinstance(value, (float, np.floating)):
        if not np.isfinite(value):
            return "–"
        return f"{value:.4g}"
    return str(value)


def markdown_table_sig(frame: pd.DataFrame) -> str:
    """A DataFrame as a GitHub-flavoured Markdown table, numbers to 4 significant digits
    (stage-3 values span mm to kg; :func:`markdown_table` gives fixed decimals), '|' escaped."""
    cols = [str(c) for c in frame.columns]
    lines = ["| " + " | ".join(c.replace("|", "\\|") for c in cols) + " |",
             "|" + "|".join("---" for _ in cols) + "|"]
    for _, row in frame.iterrows():
        lines.append("| " + " | ".join(_fmt(v).replace("|", "\\|") for v in row.tolist()) + " |")
    return "\n".join(lines) + "\n"


def html_table(frame: pd.DataFrame) -> str:
    """A DataFrame as an HTML table (4 significant digits, escaped)."""
    head = "".join(f"<th>{_html.escape(str(c))}</th>" for c in frame.columns)
    body = "".join("<tr>" + "".join(f"<td>{_html.escape(_fmt(v))}</td>" for v in row.tolist()) + "</tr>"
                   for _, row in frame.iterrows())
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


# ----------------------------------------------------------------------------- paper comparison
def _per_dof_mean(table: pd.DataFrame, col: str) -> pd.Series:
    """Mean of ``col`` over the runs of each DOF (repeated seeds), finite values only."""
    t = table[["dof", col]].copy()
    t[col] = t[col].astype(float)
    t = t[np.isfinite(t[col])]
    return t.groupby("dof")[col].mean()


def _verdict(dof: str, table: pd.DataFrame) -> tuple[float, float, str]:
    col, _ = FINDINGS[dof]
    if col not in table or not (table["dof"] == dof).any():
        return float("nan"), float("nan"), "not assessed (no run)"
    means = _per_dof_mean(table[table["dof"].isin(DOF_NAMES)], col)
    value = float(means.get(dof, float("nan")))
    others = means.drop(dof, errors="ignore")
    if not np.isfinite(value) or others.empty:
        return value, float("nan"), "not assessed (no value or no other DOF to compare)"
    ref = float(np.median(others))
    drives = set(table.loc[table["dof"] == dof, "drive"]) if "drive" in table else {"stage 1"}
    if all(str(d).startswith("still") for d in drives):
        return value, ref, "not assessed: stage 1 leaves this DOF still (an imposed: what-if can drive it)"
    kind, m = FINDING_MARGIN[col]
    margin = m * abs(ref) if kind == "rel" else m
    ok = value > 0 and value - ref >= margin
    return value, ref, ("reproduced" if ok else "not reproduced") + (" (imposed what-if motion)"
                                                                    if "imposed" in drives else "")


def _in_run_order(frame: pd.DataFrame) -> pd.DataFrame:
    """Rows sorted by their ``dof`` in RUN_ORDER (stable: the order within a DOF is kept)."""
    if frame.empty:
        return frame
    order = frame["dof"].map(lambda d: RUN_ORDER.index(d) if d in RUN_ORDER else len(RUN_ORDER))
    return frame.iloc[np.argsort(order.to_numpy(), kind="stable")].reset_index(drop=True)


def scatter_table(table: pd.DataFrame, columns=None) -> pd.DataFrame:
    """Run-to-run scatter where a DOF has several runs (repeated seeds): per DOF, drive and
    measure ``n``, ``mean`` and ``std`` (sample standard deviation, ddof = 1; NaN for one run)."""
    columns = list(columns or ["product_recovery [-]", "fines_removal [-]", "fines_passage_rate [1/s]",
                               "newton_efficiency [-]"]
                   + [c for c, _ in FINDINGS.values()])
    rows = []
    drive = table["drive"] if "drive" in table else pd.Series("stage 1", index=table.index)
    for (dof, how), g in table.groupby([table["dof"], drive], sort=False):
        for col in columns:
            if col in g:
                v = g[col].astype(float).to_numpy()
                v = v[np.isfinite(v)]
                rows.append({"dof": dof, "drive": how, "measure": col, "n": len(v),
                             "mean": v.mean() if len(v) else np.nan,
                             "std": v.std(ddof=1) if len(v) > 1 else np.nan})
    return _in_run_order(pd.DataFrame(rows))


STILL_DRIVE = "still (stage 1)"
MATCHED_DRIVE = "imposed (matched)"   # pipeline/study.py drive_label of a matched-intensity what-if


def _seeds(table: pd.DataFrame) -> pd.Series:
    """Each row's feed seed: the ``seed`` column, else the ``_s<seed>`` suffix of its run name."""
    if "seed" in table:
        return pd.to_numeric(table["seed"], errors="coerce")
    return pd.to_numeric(table["run"].astype(str).str.extract(r"_s(\d+)$")[0], errors="coerce")


def difference_table(table: pd.DataFrame, columns=None, alpha: float = RESOLVED_P) -> pd.DataFrame:
    """Each driven DOF against the still-deck reference where both have repeated seeds.

    The runs of one seed share their initial charge, so a driven run and the still run of the
    same seed are a pair: the difference of a measure is tested on the per-seed differences
    (paired t, :func:`pipeline.statistics.paired_difference`) over the seeds both have. Where
    fewer than two seeds are common, the two sets of runs are compared as independent samples
    (Welch t). Copies of the still run (``shared_with`` set) are the same sample, never more.
    p-values are adjusted by Holm's method over every comparison of the table, and a difference
    is ``resolved`` where the adjusted p < ``alpha``.

    Columns: ``dof, drive, measure, test, n, mean, still mean, difference, ci95 low, ci95 high,
    t, p, p (Holm), resolved``. Empty when there is no still run or fewer than two runs a side.
    """
    from pipeline.statistics import paired_difference, welch_difference

    columns = list(columns or ["product_recovery [-]", "product_recovery_at [-]", "T50 [s]", "fines_removal [-]",
                               "fines_passage_rate [1/s]"] + [c for c, _ in FINDINGS.values()])
    if "drive" not in table:
        return pd.DataFrame()
    table = table.assign(_seed=_seeds(table))
    drive = table["drive"].astype(str)
    shared = table.get("shared_with", pd.Series("", index=table.index)).fillna("").astype(str)
    ref = table[(drive == STILL_DRIVE) & (shared == "")]
    if len(ref) < 2:
        return pd.DataFrame()
    driven = table[~drive.str.startswith("still")]
    rows = []
    for (dof, _), g in driven.groupby(["dof", "drive"], sort=False):
        if len(g) < 2:
            continue
        for col in columns:
            if col not in g:
                continue
            a = g[["_seed", col]].astype(float).dropna()
            b = ref[["_seed", col]].astype(float).dropna()
            pairs = a.drop_duplicates("_seed").merge(b.drop_duplicates("_seed"), on="_seed", suffixes=("_a", "_b"))
            if len(pairs) >= 2:
                d = paired_difference(pairs[f"{col}_a"], pairs[f"{col}_b"])
            elif len(a) >= 2 and len(b) >= 2:
                d = welch_difference(a[col], b[col])
            else:
                continue
            rows.append({"dof": dof, "drive": str(g["drive"].iloc[0]), "measure": col, "test": d.test, "n": d.n,
                         "mean": d.mean_a, "still mean": d.mean_b, "difference": d.difference,
                         "ci95 low": d.ci_low, "ci95 high": d.ci_high, "t": d.t, "p": d.p})
    out = pd.DataFrame(rows)
    if out.empty:
        return out
    return _in_run_order(with_holm(out, alpha))


def paper_comparison(table: pd.DataFrame) -> pd.DataFrame:
    """[TLIVS]'s results beside the model's, with a plain verdict by :data:`FINDING_RULE`.

    Columns ``item, paper, model, reference, verdict``; ``reference`` is the median of the other
    single-DOF runs (findings) or the paper's number (efficiency).
    """
    rows = []
    matched = table["drive"].astype(str) == MATCHED_DRIVE if "drive" in table else pd.Series(False, index=table.index)
    what_ifs, table = table[matched], table[~matched]
    coupled = table[table["dof"] == "coupled"]
    eta = float(coupled["product_recovery [-]"].astype(float).mean()) if not coupled.empty else float("nan")
    for label, ref in (("simulation", PAPER_SIMULATION), ("prototype", PAPER_PROTOTYPE)):
        if np.isfinite(eta):
            verdict = "reproduced" if abs(eta - ref) <= PAPER_TOLERANCE else "not reproduced"
        else:
            verdict = "not assessed (no coupled run)"
        rows.append({"item": f"coupled ginseng recovery eta = m_s/M (Eq. 57) vs {label}",
                     "paper": f"{100 * ref:.1f} % ({label})",
                     "model": f"{100 * eta:.1f} %" if np.isfinite(eta) else "–",
                     "reference": f"|difference| <= {100 * PAPER_TOLERANCE:.0f} points"
                                  + (f" (is {100 * abs(eta - ref):.1f})" if np.isfinite(eta) else ""),
                     "verdict": verdict})
    for dof, (col, text) in FINDINGS.items():
        value, ref, verdict = _verdict(dof, table)
        rows.append({"item": f"{dof}: {col}", "paper": text, "model": _fmt(value),
                     "reference": f"median of other DOFs {_fmt(ref)}", "verdict": verdict})
    for dof, (col, text) in FINDINGS.items():   # the matched-intensity what-ifs among themselves
        if (what_ifs["dof"] == dof).any():
            value, ref, verdict = _verdict(dof, what_ifs)
            rows.append({"item": f"{dof} (matched what-if): {col}", "paper": text, "model": _fmt(value),
                         "reference": f"median of the other matched DOFs {_fmt(ref)}", "verdict": verdict})
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------- figures
def velocity_field_figure(fields, deck, title: str = "") -> plt.Figure:
    """[TLIVS] Figs. 8-13: v1 (in-plane) as arrows, v2 (normal) as colour, one panel per instant.

    The deck is drawn with the slope coordinate s (feed -> discharge) to the right and xi
    across; the colour scale is symmetric about 0 and common to all panels.
    """
    n = len(fields)
    fig, axes = plt.subplots(n, 1, figsize=(8, 3.2 * n + 0.6), squeeze=False)
    finite = [np.nanmax(np.abs(f.v2)) for f in fields if np.isfinite(f.v2).any()]
    vmax = max(finite) if finite and max(finite) > 0 else 1.0
    mesh = None
    for ax, f in zip(axes[:, 0], fields):
        mesh = ax.pcolormesh(f.s_edges, f.xi_edges, f.v2.T, cmap="coolwarm", vmin=-vmax, vmax=vmax, shading="flat")
        sc, xc = 0.5 * (f.s_edges[1:] + f.s_edges[:-1]), 0.5 * (f.xi_edges[1:] + f.xi_edges[:-1])
        S, X = np.meshgrid(sc, xc, indexing="ij")
        ok = np.isfinite(f.v1[..., 0])
        if ok.any() and np.any(np.hypot(f.v1[..., 0][ok], f.v1[..., 1][ok]) > 0):   # quiver cannot autoscale zeros
            ax.quiver(S[ok], X[ok], f.v1[..., 1][ok], f.v1[..., 0][ok], angles="xy", pivot="mid", width=0.003)
        ax.add_patch(plt.Rectangle((-deck.length / 2, -deck.width / 2), deck.length, deck.width, fill=False, lw=1.5))
        ax.set_aspect("equal")
        ax.set_xlim(-deck.length / 2, deck.length / 2)
        ax.set_ylim(-deck.width / 2, deck.width / 2)
        ax.set_ylabel("xi, across [m]")
        ax.set_title(f"t = {f.time:.3g} s", fontsize=9)
    axes[-1, 0].set_xlabel("s, down the deck [m]  (feed → discharge)")
    if mesh is not None:
        fig.colorbar(mesh, ax=axes[:, 0].tolist(), label="v2, normal to the deck [m/s]", shrink=0.8)
    fig.suptitle(title or "Velocity field: v1 arrows (in-plane), v2 colour (normal)")
    return fig


def distribution_figure(bed: pd.DataFrame, deck, title: str = "") -> plt.Figure:
    """Where the bed is: areal mass density over the deck, lateral and radial profiles, heights."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    ax = axes[0, 0]
    frames = max(1, bed["time"].nunique()) if not bed.empty else 1
    H, se, xe = np.histogram2d(bed["s"], bed["xi"], bins=(30, 16), range=[[-deck.length / 2, deck.length / 2],
                               [-deck.width / 2, deck.width / 2]], weights=bed["mass"])
    area = (se[1] - se[0]) * (xe[1] - xe[0])
    im = ax.pcolormesh(se, xe, (H / area / frames).T, cmap="viridis")
    fig.colorbar(im, ax=ax, label="bed mass per area [kg/m²]")
    ax.set_aspect("equal")
    ax.set_xlabel("s [m]")
    ax.set_ylabel("xi [m]")
    ax.set_title("top view (time-averaged)")
    ax = axes[0, 1]
    for sp, g in bed.groupby("species"):
        h, e = np.histogram(g["xi"], bins=16, range=(-deck.width / 2, deck.width / 2), weights=g["mass"])
        ax.step(0.5 * (e[1:] + e[:-1]), h / (e[1] - e[0]) / frames, where="mid", label=sp)
    ax.set_xlabel("xi, across [m]")
    ax.set_ylabel("mass per width [kg/m]")
    ax.set_title("lateral profile (x, ry)")
    ax.legend()
    ax = axes[1, 0]
    R = min(deck.width, deck.length) / 2
    r = np.hypot(bed["xi"], bed["s"])
    h, e = np.histogram(r, bins=12, range=(0, R), weights=bed["mass"])
    ax.bar(0.5 * (e[1:] + e[:-1]), h / (np.pi * (e[1:] ** 2 - e[:-1] ** 2)) / frames, width=e[1] - e[0], alpha=0.7)
    ax.set_xlabel("r from the deck centre [m]")
    ax.set_ylabel("mass per area [kg/m²]")
    ax.set_title("radial profile (rz)")
    ax = axes[1, 1]
    under = 1e3 * (bed["n"] - bed["size"] / 2)
    lo, hi = (float(under.min()), float(under.max())) if len(under) else (0.0, 1.0)
    edges = np.linspace(lo - 0.5, hi + 0.5, 31) if hi - lo < 1e-3 else np.linspace(lo, hi, 31)  # common bins
    for sp, g in bed.groupby("species"):
        ax.hist(1e3 * (g["n"] - g["size"] / 2), bins=edges, weights=g["mass"] / g["mass"].sum(), alpha=0.6, label=sp)
    ax.set_xlabel("underside height above the deck [mm]")
    ax.set_ylabel("mass fraction [-]")
    ax.set_title("stratification (z)")
    ax.legend()
    fig.suptitle(title or "Bed distribution")
    fig.tight_layout()
    return fig


def measures_figure(table: pd.DataFrame) -> plt.Figure:
    """The six per-DOF measures of every run; the DOF whose finding a measure expresses in red."""
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5))
    for ax, (dof, (col, _)) in zip(axes.ravel(), FINDINGS.items()):
        vals = table[col].astype(float).to_numpy() if col in table else np.full(len(table), np.nan)
        colors = ["tab:red" if d == dof else "tab:grey" for d in table["dof"]]
        ax.bar(table["run"].astype(str), np.nan_to_num(vals), color=colors)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(f"{col} — {dof}", fontsize=9)
        ax.tick_params(axis="x", rotation=45, labelsize=8)
    fig.suptitle("Per-DOF distribution measures (red: the DOF whose [TLIVS] finding it expresses)")
    fig.tight_layout()
    return fig


def dof_curves(runs, column: str, points: int = 201) -> pd.DataFrame:
    """One curve per DOF over its seeds: ``column`` of each run's :attr:`RunMetrics.curves`
    interpolated onto a common grid from 0 to the earliest time up to which every seed's curve is
    known (:meth:`RunMetrics.known_until`): a run that stopped early says nothing of what came
    later, unless its measure could no longer change, and then it holds its final value.
    Columns ``dof, time [s], mean, min, max, n``."""
    frames = []
    by_dof: dict = {}
    for r in runs:
        if not r.shared_with:                    # a copy is the same sample
            label = f"{r.dof} (matched)" if r.drive == MATCHED_DRIVE else r.dof
            by_dof.setdefault(label, []).append(r)
    for dof in sorted(by_dof, key=lambda d: (RUN_ORDER.index(d.split()[0]) if d.split()[0] in RUN_ORDER
                                             else len(RUN_ORDER), d)):
        rs = by_dof[dof]
        end = min(r.known_until(column) for r in rs)
        if math.isinf(end):                      # every seed final: as long as the longest run
            end = max(r.accounting.t_end for r in rs)
        grid = np.linspace(0.0, end, points)
        # beyond its last time np.interp holds a curve's last value: a final run's final value
        values = np.array([np.interp(grid, c["time [s]"], c[column]) for c in (r.curves for r in rs)])
        with np.errstate(all="ignore"):
            frames.append(pd.DataFrame({"dof": dof, "time [s]": grid, "mean": np.nanmean(values, axis=0),
                                        "min": np.nanmin(values, axis=0), "max": np.nanmax(values, axis=0),
                                        "n": len(rs)}))
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(
        columns=["dof", "time [s]", "mean", "min", "max", "n"])


def recovery_figure(runs) -> plt.Figure:
    """eta(t) of the product and the fines' passage curve, one line per DOF (mean over its
    seeds, band from the lowest to the highest seed), and where along the deck the fines passed."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    product, fines = runs[0].roles if runs else ("product", "fines")
    for ax, column in zip(axes[:2], ("product_recovery [-]", "fines_passage [-]")):
        curves = dof_curves(runs, column)
        for dof, g in curves.groupby("dof", sort=False):
            line, = ax.plot(g["time [s]"], g["mean"], label=f"{dof} ({int(g['n'].iloc[0])})")
            if g["n"].iloc[0] > 1:
                ax.fill_between(g["time [s]"], g["min"], g["max"], color=line.get_color(), alpha=0.2, lw=0)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("fraction of the mass fed [-]")
        ax.grid(True, alpha=0.3)
    axes[0].set_title(f"eta(t): {product} over the discharge end / fed ([TLIVS] Eq. 57)", fontsize=9)
    axes[1].set_title(f"{fines} through the top deck / fed", fontsize=9)
    axes[0].legend(fontsize=8, title="DOF (seeds)")
    for r in sorted(runs, key=lambda r: _run_key((r.name, r.dof))):
        if f"{fines} [kg/m]" in r.profile and not r.shared_with:
            mid = 0.5 * (r.profile["s_start [m]"] + r.profile["s_end [m]"])
            axes[2].plot(mid, r.profile[f"{fines} [kg/m]"], marker=".", label=r.name)
    axes[2].set_title(f"where {fines} passed the top deck", fontsize=9)
    axes[2].set_xlabel("s, down the deck [m]")
    axes[2].set_ylabel(f"{fines} through per length [kg/m]")
    axes[2].grid(True, alpha=0.3)
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------- report documents
@dataclass(frozen=True)
class Block:
    """One piece of a report: kind ``h1``/``h2``/``p``/``table``/``image``; ``value`` is the
    text, a DataFrame or an image path; ``caption`` for images."""

    kind: str
    value: object
    caption: str = ""


def render_markdown(blocks, folder: Path) -> str:
    """Markdown with images linked relative to ``folder``."""
    out = []
    for b in blocks:
        if b.kind == "h1":
            out.append(f"# {b.value}\n")
        elif b.kind == "h2":
            out.append(f"## {b.value}\n")
        elif b.kind == "p":
            out.append(f"{b.value}\n")
        elif b.kind == "table":
            out.append(markdown_table_sig(b.value))
        elif b.kind == "image":
            rel = Path(b.value).resolve().relative_to(Path(folder).resolve())
            out.append(f"![{b.caption}]({rel.as_posix()})\n")
    return "\n".join(out)


def render_html(blocks, title: str) -> str:
    """One self-contained HTML page: the PNGs are embedded as base64 data URIs."""
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{_html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse;font-size:12px;margin:1em 0}td,th{border:1px solid #bbb;padding:2px 6px}"
             "th{background:#eee}img{max-width:100%}figure{margin:1em 0}</style></head><body>"]
    for b in blocks:
        if b.kind in ("h1", "h2"):
            parts.append(f"<{b.kind}>{_html.escape(str(b.value))}</{b.kind}>")
        elif b.kind == "p":
            parts.append(f"<p>{_html.escape(str(b.value))}</p>")
        elif b.kind == "table":
            parts.append(html_table(b.value))
        elif b.kind == "image":
            data = base64.b64encode(Path(b.value).read_bytes()).decode("ascii")
            parts.append(f"<figure><img alt='{_html.escape(b.caption)}' src='data:image/png;base64,{data}'>"
                         f"<figcaption>{_html.escape(b.caption)}</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts)


def stage3(run_folders: dict, out: str | Path, window=None, title: str = "screenlab screening report",
           figures: bool = True, eta_at: float | None = None, compare=None, failed: dict | None = None) -> dict:
    """Stage 3 of a study: metrics of every run, tables, figures, report.md and report.html.

    Parameters
    ----------
    run_folders : {run name: run folder} (each in the format of :mod:`pipeline.metrics`)
    out : the stage-3 folder; written: ``efficiency.csv``/``.md``, ``comparison.csv``,
        ``accounting.csv``, ``differences.csv``, ``curves.csv`` (eta(t) and the fines' passage
        per DOF over its seeds), ``measures.png``, ``recovery.png``, per run
        ``<run>/velocity.png``, ``<run>/distribution.png``, ``<run>/curves.csv``,
        ``<run>/passage.csv``, ``<run>/residence.csv``, ``<run>/velocity_field.csv``, then
        ``report.md``, ``report.html``, ``provenance.json``.
    window : (t_min, t_max) [s] of the frames the distribution measures use (default: each
        run's second half)
    figures : False writes the tables and the report without PNGs (matplotlib takes ~1-2 s
        per figure on a busy 2-core machine)
    eta_at : [s] also tabulate eta at this time (``product_recovery_at [-]``; a study's
        ``report.eta_at``)
    compare : measures of the differences from the still deck (a study's ``report.compare``;
        None: :func:`difference_table`'s default set)
    failed : {run: error line} of the study's runs that failed (listed first in the report;
        their tracebacks are in ``runs/<run>/FAILED.txt``)

    Returns
    -------
    dict with ``table`` (efficiency DataFrame), ``comparison`` and ``paths``.
    """
    from pipeline import metrics as M
    from pipeline import output

    out = Path(out)
    runs = [M.analyse_run(folder, name, window, eta_at=eta_at) for name, folder in run_folders.items()]
    if not runs:
        raise ConfigError("stage3", "no runs to report")
    table = efficiency_table(runs)
    comparison = paper_comparison(table)
    differences = difference_table(table, compare)
    paths = [output.write_csv(out / "efficiency.csv", table),
             output.write_text(out / "efficiency.md", markdown_table_sig(table)),
             output.write_csv(out / "comparison.csv", comparison),
             *([output.write_csv(out / "differences.csv", differences)] if not differences.empty else []),
             output.write_csv(out / "accounting.csv", pd.concat(
                 [r.accounting.balance.assign(run=r.name) for r in runs], ignore_index=True))]
    img = (lambda path, make, dpi=100: output.save_figure(path, make(), dpi=dpi)) if figures else (lambda *a, **k: None)
    img_measures = img(out / "measures.png", lambda: measures_figure(table))
    img_recovery = img(out / "recovery.png", lambda: recovery_figure(runs))
    paths.append(output.write_csv(out / "curves.csv", pd.concat(
        [dof_curves(runs, c).assign(curve=c) for c in ("product_recovery [-]", "fines_passage [-]")],
        ignore_index=True)))

    blocks = [Block("h1", title),
              Block("p", f"{len(runs)} DEM runs: " + ", ".join(f"{r.name} (DOF {r.dof})" for r in
                                                             sorted(runs, key=lambda r: _run_key((r.name, r.dof))))
                    + f". Product: {runs[0].roles[0]}; fines: {runs[0].roles[1]}."),
              *([Block("h2", "Failed runs"),
                 Block("p", "These runs failed and are not in the tables below; each run folder's FAILED.txt "
                            "holds the traceback (runs/<run>/FAILED.txt)."),
                 Block("table", pd.DataFrame({"run": list(failed), "error": list(failed.values())}))]
                if failed else []),
              Block("h2", "What the measures mean"), Block("p", MEASURES_TEXT),
              Block("h2", "Efficiency table"), Block("table", table[[c for c in table.columns if c in (
                  "run", "dof", "drive", "seed", "product_recovery [-]", "product_recovery_at [-]", "T50 [s]",
                  "T90 [s]", "fines_removal [-]", "fines_passage_rate [1/s]", "product_purity [-]",
                  "newton_efficiency [-]", "hancock_efficiency [-]", "transport_speed [m/s]", "drift_speed [m/s]",
                  "on_deck [kg]", "t_end [s]", "stop")]]),
              Block("h2", "Paper comparison ([TLIVS])"), Block("p", FINDING_RULE), Block("table", comparison),
              *([Block("h2", "Run-to-run scatter (repeated seeds)"),
                 Block("p", "Per DOF with several runs: mean and sample standard deviation. A difference "
                            "between DOFs smaller than a few standard deviations is not resolved."),
                 Block("table", scatter_table(table))] if table["dof"].duplicated().any() else []),
              *([Block("h2", "Differences from the still deck (repeated seeds)"),
                 Block("p", DIFFERENCE_RULE),
                 Block("table", differences)] if not differences.empty else []),
              Block("h2", "Per-DOF distribution measures"),
              Block("table", table[["run", "dof", "drive"] + [c for c, _ in FINDINGS.values()] + ["bed_mass [kg]"]]),
              Block("image", img_measures, "per-DOF measures"),
              Block("h2", "Recovery and passage over time"),
              Block("p", RECOVERY_TEXT),
              Block("image", img_recovery, "eta(t) and the fines' passage per DOF"),
              Block("h2", "Mass balance (every particle accounted for)"),
              Block("table", pd.concat([r.accounting.balance.assign(run=r.name) for r in runs], ignore_index=True)[
                  ["run", "species", "fed mass [kg]", "on_deck mass [kg]", "passed mass [kg]", "discharged mass [kg]",
                   "left mass [kg]", "mass_residual [kg]"]])]
    for r in sorted(runs, key=lambda r: _run_key((r.name, r.dof))):
        sub = out / r.name
        vel = img(sub / "velocity.png", lambda: velocity_field_figure(
            r.fields, r.deck, f"{r.name} (DOF {r.dof}): v1 arrows, v2 colour"), 90)
        dist = img(sub / "distribution.png", lambda: distribution_figure(
            r.bed, r.deck, f"{r.name} (DOF {r.dof}): bed distribution"), 90)
        field_rows = []
        for f in r.fields:
            sc, xc = 0.5 * (f.s_edges[1:] + f.s_edges[:-1]), 0.5 * (f.xi_edges[1:] + f.xi_edges[:-1])
            S, X = np.meshgrid(sc, xc, indexing="ij")
            field_rows.append(pd.DataFrame({"time [s]": f.time, "s [m]": S.ravel(), "xi [m]": X.ravel(),
                                            "v1_xi [m/s]": f.v1[..., 0].ravel(), "v1_s [m/s]": f.v1[..., 1].ravel(),
                                            "v2 [m/s]": f.v2.ravel(), "mass [kg]": f.mass.ravel(),
                                            "count": f.count.ravel()}))
        paths += [output.write_csv(sub / "curves.csv", r.curves),
                  output.write_csv(sub / "passage.csv", r.passage),
                  output.write_csv(sub / "residence.csv", r.residence),
                  output.write_csv(sub / "decks.csv", r.decks),
                  output.write_csv(sub / "passage_along_deck.csv", r.profile),
                  output.write_csv(sub / "velocity_field.csv", pd.concat(field_rows, ignore_index=True))]
        blocks += [Block("h2", f"Run {r.name} (DOF {r.dof})"),
                   Block("p", "Residence times (feed to outcome) and the events on every deck:"),
                   Block("table", r.residence), Block("table", r.decks),
                   Block("image", vel, f"{r.name}: velocity field at three instants"),
                   Block("image", dist, f"{r.name}: bed distribution")]
    blocks = [b for b in blocks if not (b.kind == "image" and b.value is None)]
    paths += [b.value for b in blocks if b.kind == "image"]
    paths.append(output.write_text(out / "report.md", render_markdown(blocks, out)))
    paths.append(output.write_text(out / "report.html", render_html(blocks, title)))
    inputs = {}
    for name, folder in run_folders.items():
        folder = Path(folder)
        inputs[name] = {"folder": str(folder), **{f: output.file_hash(folder / f) for f in
                                                    ("run.json", "particle_info.parquet", "events.parquet")},
                        "particles.parquet bytes": (folder / "particles.parquet").stat().st_size}
    paths.append(output.write_json(out / "provenance.json", {"stage": "stage3", "inputs": inputs, "window": window,
                                                             "versions": output.versions()}))
    return {"table": table, "comparison": comparison, "paths": paths}


def discover_runs(root: str | Path) -> dict:
    """{run name: folder} of the run folders (holding ``run.json``) directly under ``root``,
    in DOF order (x, y, z, rx, ry, rz, coupled, then others by name)."""
    import json

    root = Path(root)
    found = []
    for sub in sorted(p for p in root.iterdir() if (p / "run.json").is_file()) if root.is_dir() else []:
        try:
            dof = json.loads((sub / "run.json").read_text()).get("dof", "")
        except (json.JSONDecodeError, AttributeError):
            dof = ""
        found.append((sub.name, dof, sub))
    if not found:
        raise ConfigError(str(root), "no run folders (subfolders with run.json)")
    found.sort(key=lambda item: _run_key((item[0], item[1])))
    return {name: folder for name, _, folder in found}


def read_efficiency_table(path: str | Path) -> pd.DataFrame:
    """A study's efficiency table from its output folder, its stage3 folder or the CSV itself."""
    path = Path(path)
    for cand in (path, path / "stage3" / "efficiency.csv", path / "efficiency.csv"):
        if cand.is_file():
            try:
                table = pd.read_csv(cand)
            except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError):
                raise ConfigError(str(cand), "not a readable CSV table") from None
            if "run" not in table.columns:
                raise ConfigError(str(cand), "column 'run' is missing (not an efficiency table)")
            return table
    raise ConfigError(str(path), "no efficiency table (stage3/efficiency.csv); run the study's stage 3 first")


COMPARE_COLUMNS = ("product_recovery [-]", "fines_removal [-]", "product_purity [-]", "newton_efficiency [-]",
                   "hancock_efficiency [-]", "transport_speed [m/s]", "drift_speed [m/s]")


def compare_tables(tables: dict, columns=COMPARE_COLUMNS) -> pd.DataFrame:
    """Several studies' efficiency tables side by side: one row per run, one column per
    (measure, study) named ``"<measure> <study>"``; a run missing from a study is blank."""
    if len(tables) < 1:
        raise ConfigError("compare", "give at least one study folder")
    order = []
    for label, t in tables.items():
        for run in t["run"]:
            if run not in order:
                order.append(run)
    dof = {}
    for t in tables.values():
        if "dof" in t:
            for run, d in zip(t["run"], t["dof"]):
                dof.setdefault(run, d)
    order.sort(key=lambda run: _run_key((run, dof.get(run, ""))))
    out = pd.DataFrame({"run": order})
    for col in columns:
        for label, t in tables.items():
            if col in t.columns:
                out[f"{col} {label}"] = out["run"].map(dict(zip(t["run"], t[col])))
    return out
