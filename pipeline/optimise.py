"""Design-optimisation workflow ([ZS2560] Section 4, made general), driven by an ``optimise:`` section.

Steps of :func:`run_optimisation`:

1. design: an orthogonal array ([ZS2560]: L27, 12 factors at 3 levels) or a Latin hypercube
   over the design variables, each a study key given by a dotted/indexed path such as
   ``springs[0].stiffness[2]`` or ``exciters[0].frequency_hz``;
2. every design point is run through the *evaluator* (a callable ``study dict -> {name: number}``),
   each result cached on disk under a hash of the variable values (atomic JSON), so a finished
   evaluation is never recomputed;
3. range analysis ([ZS2560] Fig. 10) for an orthogonal design;
4. surrogates of every output the objective and the constraints name: the BP network ([ZS2560]
   Eqs. 11-12) and the quadratic / Gaussian-process cross-checks, each with test errors and a
   trust flag; the objective's surrogate is composed from its terms' (and assessed on the same
   test set);
5. search: the Table 6 GA on the network, DE on the network, DE on the best cross-check
   (constraints as penalties on their surrogates);
6. every candidate optimum is RE-EVALUATED with the real evaluator; the reported optimum is the
   best feasible *real* value (candidates and design points) -- a surrogate's claim is never the
   result;
7. finite-difference sensitivities at the optimum on the surrogates and, if the budget allows,
   on the real model.
Optional infill (``search.refine_rounds``): the re-evaluated optima join the training set and
steps 4-6 repeat; the test set is never trained on.

Sensitivity. [ZS2560] Eq. 14 is printed as ``(G(X - dx e) - G(X)) / dx``, which is the
*negative* of the derivative; here the forward difference ``(G(X + dx e) - G(X)) / dx`` is used
(backward at an upper bound), with dx = ``step_fraction * (upper - lower)``, and the
variables are ranked by the scaled sensitivity ``dG/dx * (upper - lower)`` (change of G across a
variable's range), since raw derivatives of a position [m] and a stiffness [N/m] are not comparable.

``optimise:`` section (all keys; defaults in brackets)::

    optimise:
      evaluator: stage1                    # built-in evaluator name (CLI); tests pass a callable
      variables:
        - name: k_front_z                  # [path]
          path: springs[0].stiffness[2]    # or paths: [p1, {path: p2, scale: -1}, ...]
          bounds: [2.4e5, 3.6e5]           # SI units of the key
          levels: [2.4e5, 3.0e5, 3.6e5]    # optional explicit levels [n_levels equally spaced]
      objective: {name: gap_hz, sense: maximise}
      # or terms: {name: weight, name2: {weight: w, transform: abs|square|none}}; one surrogate
      # is fitted per term's output and G composed from their predictions
      constraints: [{name: pitch_mrad, max: 1.0}]   # max and/or min
      design: {kind: orthogonal, array: L27, n_levels: 3}  # or {kind: lhs, n_samples: 30, seed}
      surrogate: {hidden: null, test_fraction: 0.259, restarts: 8, reg: 1e-3, trust_factor: 2,
                  max_nrmse: 0.3, seed: 0}
      search: {population: 200, generations: 200, p_crossover: 0.8, p_mutation: 0.1, n_bits: 16,
               n_points: 2, pressure: 2.0, n_elite: 2, de: true, seed: 0,
               refine_rounds: 0}           # rounds of infill: re-evaluated optima join the training set
      sensitivity: {step_fraction: 0.01, real: true}
      budget: 60                           # max real evaluations (cache hits are free)
"""
from __future__ import annotations

import copy
import functools
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from pipeline import output
from pipeline.config import ConfigError, as_float, check_keys, get_key_path, parse_key_path, set_key_path
from pipeline.design import (RangeAnalysis, choose_array, column_order, latin_hypercube, level_values,
                             levels_to_values, orthogonal_array, plot_range_analysis, range_analysis)
from pipeline.search import de_search, genetic_algorithm, plot_convergence
from pipeline.surrogate import (BPNetwork, GaussianProcess, QuadraticRS,
                                assess_surrogates, split_indices)

Evaluator = Callable[[dict], dict]

# ----------------------------------------------------------------------------- paths
def parse_path(path: str, key: str = "path") -> list:
    """``"springs[0].stiffness[2]"`` -> ``["springs", 0, "stiffness", 2]`` (:func:`pipeline.config.parse_key_path`)."""
    return parse_key_path(path, key)


def set_path(data: Any, tokens: list, value: float, key: str) -> None:
    """Set the number at ``tokens`` (which must already exist and be a number)."""
    old = get_key_path(data, tokens, key)
    if isinstance(old, bool) or not isinstance(old, (int, float)):
        raise ConfigError(key, f"{'.'.join(map(str, tokens))} is not a number in the study")
    set_key_path(data, tokens, float(value), key)


# ----------------------------------------------------------------------------- spec
@dataclass
class Variable:
    """One design variable: a number written to one or more study keys.

    ``targets`` are (path tokens, scale): the key is set to ``scale * value`` (e.g. scale -1
    mirrors a spring position).
    """
    name: str
    targets: list
    lower: float
    upper: float
    levels: np.ndarray
    baseline: float


_TRANSFORMS = {"none": lambda v: v, "abs": np.abs, "square": np.square}


@dataclass
class Objective:
    """G = sum_k weight_k * T_k(output_k), minimised or maximised.

    ``terms`` maps an output name to (weight, transform), transform one of "none", "abs",
    "square". A surrogate is fitted to each output and G is composed from their predictions,
    so a smooth signed output under "abs" stays smooth for the surrogates (a V-shaped |.|
    at the optimum is what surrogates learn worst).
    """
    terms: dict
    sense: str = "minimise"

    @property
    def sign(self) -> float:
        return 1.0 if self.sense == "minimise" else -1.0

    def compose(self, values: dict):
        """G from output values (numbers or arrays) by name."""
        return sum(w * _TRANSFORMS[t](np.asarray(values[n], float)) for n, (w, t) in self.terms.items())

    def value(self, outputs: dict) -> float:
        return float(self.compose(outputs))

    @property
    def label(self) -> str:
        parts = []
        for n, (w, t) in self.terms.items():
            core = n if t == "none" else f"{t}({n})"
            parts.append(core if w == 1.0 else f"{w:g}*{core}")
        return " + ".join(parts)


@dataclass
class Constraint:
    """``min <= output[name] <= max`` (either bound optional)."""
    name: str
    min: float | None = None
    max: float | None = None

    def violation(self, v: float) -> float:
        out = 0.0
        if self.max is not None:
            out += max(0.0, v - self.max)
        if self.min is not None:
            out += max(0.0, self.min - v)
        return out


@dataclass
class OptimiseSpec:
    """Parsed ``optimise:`` section (see the module docstring for the keys)."""
    variables: list
    objective: Objective
    constraints: list
    design: dict
    surrogate: dict
    search: dict
    sensitivity: dict
    budget: int
    evaluator: str | None = None
    dem: dict | None = None          # parsed optimise.dem (:func:`parse_dem_section`), or None

    @property
    def names(self):
        return [v.name for v in self.variables]

    @property
    def lower(self):
        return np.array([v.lower for v in self.variables])

    @property
    def upper(self):
        return np.array([v.upper for v in self.variables])

    @property
    def outputs_needed(self):
        return list(dict.fromkeys(list(self.objective.terms) + [c.name for c in self.constraints]))


_DEFAULT_SURROGATE = dict(hidden=None, test_fraction=7 / 27, restarts=8, reg=1e-3,
                          trust_factor=2.0, max_nrmse=0.3, seed=0)
_DEFAULT_SEARCH = dict(population=200, generations=200, p_crossover=0.8, p_mutation=0.1,
                       n_bits=16, n_points=2, pressure=2.0, n_elite=2, seed=0, de=True,
                       refine_rounds=0)
_DEFAULT_SENS = dict(step_fraction=0.01, real=True)


def _merge(user, default, where):
    if user is None:
        return dict(default)
    if not isinstance(user, dict):
        raise ConfigError(where, "must be a mapping")
    check_keys(user, set(default), where)
    return {**default, **user}


def parse_optimise(study: dict) -> OptimiseSpec:
    """Read and check ``study["optimise"]``; the variables' keys must exist in the study."""
    sec = study.get("optimise") if isinstance(study, dict) else None
    if not isinstance(sec, dict):
        raise ConfigError("optimise", "missing (a mapping with variables, objective, budget)")
    check_keys(sec, {"evaluator", "variables", "objective", "constraints", "design", "surrogate",
                     "search", "sensitivity", "budget", "dem"}, "optimise")
    dem = parse_dem_section(sec.get("dem"), sec.get("evaluator")) if "dem" in sec else None
    raw = sec.get("variables")
    if not isinstance(raw, list) or not raw:
        raise ConfigError("optimise.variables", "must be a non-empty list")
    variables, seen = [], set()
    design = _merge(sec.get("design"), dict(kind="orthogonal", array=None, n_levels=3,
                                            n_samples=None, seed=0), "optimise.design")
    if design["kind"] not in ("orthogonal", "lhs"):
        raise ConfigError("optimise.design.kind", f"must be orthogonal or lhs, got {design['kind']!r}")
    for i, v in enumerate(raw):
        key = f"optimise.variables[{i}]"
        if not isinstance(v, dict):
            raise ConfigError(key, "must be a mapping with name, path and bounds")
        check_keys(v, {"name", "path", "paths", "bounds", "levels"}, key)
        paths = v.get("paths", [v["path"]] if "path" in v else None)
        if not paths or not isinstance(paths, list):
            raise ConfigError(f"{key}.path", "missing (a study key such as springs[0].stiffness[2])")
        targets = []
        for j, p in enumerate(paths):
            pk = f"{key}.paths[{j}]" if "paths" in v else f"{key}.path"
            scale = 1.0
            if isinstance(p, dict):
                check_keys(p, {"path", "scale"}, pk)
                scale = as_float(p.get("scale", 1.0), f"{pk}.scale")
                p = p.get("path")
            tok = parse_path(p, pk)
            base = get_key_path(study, tok, pk)
            if isinstance(base, bool) or not isinstance(base, (int, float)):
                raise ConfigError(pk, f"{p} is not a number in the study")
            targets.append((tok, scale))
        name = v.get("name", paths[0] if isinstance(paths[0], str) else f"x{i + 1}")
        if name in seen:
            raise ConfigError(f"{key}.name", f"duplicate variable name {name!r}")
        seen.add(name)
        b = v.get("bounds")
        if not isinstance(b, list) or len(b) != 2:
            raise ConfigError(f"{key}.bounds", "must be [lower, upper]")
        lo, hi = as_float(b[0], f"{key}.bounds[0]"), as_float(b[1], f"{key}.bounds[1]")
        if hi <= lo:
            raise ConfigError(f"{key}.bounds", f"upper {hi:g} must exceed lower {lo:g}")
        if v.get("levels") is not None:
            lev = np.array([as_float(x, f"{key}.levels") for x in v["levels"]])
            if np.any(lev < lo) or np.any(lev > hi):
                raise ConfigError(f"{key}.levels", "must lie within the bounds")
            if len(lev) != int(design["n_levels"]):
                raise ConfigError(f"{key}.levels", f"needs {design['n_levels']} values (design.n_levels)")
        else:
            lev = level_values(lo, hi, int(design["n_levels"]))
        tok0, s0 = targets[0]
        variables.append(Variable(name, targets, lo, hi, lev, float(get_key_path(study, tok0, key)) / s0))
    obj = sec.get("objective")
    if isinstance(obj, str):
        obj = {"name": obj}
    if not isinstance(obj, dict):
        raise ConfigError("optimise.objective", "must be an output name or {name, sense} or {terms, sense}")
    check_keys(obj, {"name", "terms", "sense"}, "optimise.objective")
    sense = obj.get("sense", "minimise")
    sense = {"minimize": "minimise", "maximize": "maximise"}.get(sense, sense)
    if sense not in ("minimise", "maximise"):
        raise ConfigError("optimise.objective.sense", f"must be minimise or maximise, got {sense!r}")
    if "terms" in obj:
        if not isinstance(obj["terms"], dict) or not obj["terms"]:
            raise ConfigError("optimise.objective.terms", "must map output names to weights")
        terms = {}
        for k, w in obj["terms"].items():
            tk = f"optimise.objective.terms.{k}"
            t = "none"
            if isinstance(w, dict):
                check_keys(w, {"weight", "transform"}, tk)
                t = w.get("transform", "none")
                if t not in _TRANSFORMS:
                    raise ConfigError(f"{tk}.transform", f"must be one of {', '.join(_TRANSFORMS)}, got {t!r}")
                w = w.get("weight", 1.0)
            terms[str(k)] = (as_float(w, tk), t)
    elif "name" in obj:
        terms = {str(obj["name"]): (1.0, "none")}
    else:
        raise ConfigError("optimise.objective.name", "missing")
    constraints = []
    for i, c in enumerate(sec.get("constraints") or []):
        key = f"optimise.constraints[{i}]"
        if not isinstance(c, dict) or "name" not in c:
            raise ConfigError(key, "must be a mapping with name and min and/or max")
        check_keys(c, {"name", "min", "max"}, key)
        if c.get("min") is None and c.get("max") is None:
            raise ConfigError(key, "needs min or max")
        constraints.append(Constraint(str(c["name"]),
                                      None if c.get("min") is None else as_float(c["min"], f"{key}.min"),
                                      None if c.get("max") is None else as_float(c["max"], f"{key}.max")))
    if "budget" not in sec:
        raise ConfigError("optimise.budget", "missing (maximum number of real evaluations)")
    budget = sec["budget"]
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ConfigError("optimise.budget", f"must be a positive integer, got {budget!r}")
    spec = OptimiseSpec(variables, Objective(terms, sense), constraints, design,
                        _merge(sec.get("surrogate"), _DEFAULT_SURROGATE, "optimise.surrogate"),
                        _merge(sec.get("search"), _DEFAULT_SEARCH, "optimise.search"),
                        _merge(sec.get("sensitivity"), _DEFAULT_SENS, "optimise.sensitivity"),
                        budget, sec.get("evaluator"), dem)
    if spec.evaluator == "dem":
        from pipeline.study import parse_stage2

        if spec.dem is None:
            spec.dem = parse_dem_section({}, "dem")
        parse_stage2(evaluation_base(study, spec), ".")   # bad DEM keys fail before any run
    return spec


def evaluation_base(study: dict, spec: OptimiseSpec) -> dict:
    """A deep copy of ``study`` without its ``optimise`` section, with ``optimise.dem`` applied.

    ``optimise.dem`` sets the study's own stage-2 keys: ``runs``, ``seeds`` and ``dem.threads``,
    so every evaluation folder holds a plain study (``screenlab run`` reproduces it).
    """
    out = copy.deepcopy({k: v for k, v in study.items() if k != "optimise"})
    if spec.dem:
        out["runs"] = list(spec.dem["runs"])
        if spec.dem["seeds"] is not None:
            out["seeds"] = list(spec.dem["seeds"])
        if spec.dem["threads"] is not None:
            if not isinstance(out.get("dem"), dict):
                raise ConfigError("dem", "missing: the dem evaluator needs the study's DEM section")
            out["dem"]["threads"] = int(spec.dem["threads"])
    return out


def apply_values(study: dict, spec: OptimiseSpec, x) -> dict:
    """:func:`evaluation_base` of ``study`` with the variables set to x."""
    out = evaluation_base(study, spec)
    for var, val in zip(spec.variables, np.asarray(x, float)):
        for tok, scale in var.targets:
            set_path(out, tok, scale * float(val), var.name)
    return out


# ----------------------------------------------------------------------------- cache
def _canonical_hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _file_hashes(study: dict) -> dict:
    """SHA-256 of the files a study names (``materials_file``), by path; {} if none."""
    from pipeline.executor import file_digest

    mf = study.get("materials_file") if isinstance(study, dict) else None
    if mf is None or not Path(str(mf)).is_file():
        return {}
    return {str(mf): file_digest(mf)}


class CachedEvaluator:
    """Runs the real evaluator once per distinct point; results kept as JSON on disk.

    The key is the SHA-256 of the variable values (exact float repr, by name) together with the
    hash of the base study (:func:`evaluation_base`, so a changed machine or ``optimise.dem`` is
    not served stale results) and of the contents of the files it names (``materials_file``).
    ``n_calls`` counts real evaluator calls, ``n_hits`` cache hits.

    An evaluator with the attribute ``uses_folder = True`` (the DEM evaluator) is called as
    ``evaluator(study, folder=...)`` with its own folder ``<cache>/jobs/<key>`` -- the same
    folder whether it runs here or as an executor job, so a half-finished evaluation continues
    in it (a temporary folder without a cache).
    """

    def __init__(self, evaluator: Evaluator, study: dict, spec: OptimiseSpec,
                 cache_dir: str | Path | None):
        self.evaluator = evaluator
        self.study = study
        self.spec = spec
        self.dir = Path(cache_dir) if cache_dir is not None else None
        base = evaluation_base(study, spec)
        files = _file_hashes(base)
        self.base_hash = _canonical_hash({"study": base, "files": files} if files else base)
        self.memory = {}
        self.n_calls = 0
        self.n_hits = 0
        self._tmp = None

    def folder(self, k: str) -> Path:
        """The evaluation folder of key ``k`` (executor job folder)."""
        if self.dir is not None:
            return self.dir / "jobs" / k
        if self._tmp is None:
            import tempfile as _tempfile

            self._tmp = Path(_tempfile.mkdtemp(prefix="screenlab-opt-"))
        return self._tmp / k

    def key(self, x) -> str:
        vals = {n: float(v) for n, v in zip(self.spec.names, np.asarray(x, float))}
        return _canonical_hash({"base": self.base_hash, "variables": vals})

    def cached(self, x) -> bool:
        k = self.key(x)
        return k in self.memory or (self.dir is not None and (self.dir / f"{k}.json").is_file())

    def __call__(self, x) -> dict:
        k = self.key(x)
        if k in self.memory:
            self.n_hits += 1
            return self.memory[k]
        if self.dir is not None and (self.dir / f"{k}.json").is_file():
            rec = json.loads((self.dir / f"{k}.json").read_text())
            self.memory[k] = rec["outputs"]
            self.n_hits += 1
            return rec["outputs"]
        t0 = time.perf_counter()
        study = apply_values(self.study, self.spec, x)
        if getattr(self.evaluator, "uses_folder", False):
            out = self.evaluator(study, folder=self.folder(k))
        else:
            out = self.evaluator(study)
        return self._store(k, x, out, time.perf_counter() - t0)

    def _store(self, k, x, out, elapsed) -> dict:
        self.n_calls += 1
        out = {str(n): float(v) for n, v in dict(out).items()}
        missing = [n for n in self.spec.outputs_needed if n not in out]
        if missing:
            raise ConfigError("optimise.objective", f"the evaluator returned no {', '.join(missing)}; "
                              f"it gives {', '.join(sorted(out))}")
        if self.dir is not None:
            output.write_json(self.dir / f"{k}.json",
                              {"variables": dict(zip(self.spec.names, map(float, x))),
                               "outputs": out, "elapsed_s": elapsed})
        self.memory[k] = out
        return out

    def map(self, X, workers: int = 1, scheduler=None) -> list[dict]:
        """Evaluate many points; the uncached ones run in parallel through the study executor.

        With ``workers > 1`` they run in a local ``spawn`` pool (a fork after Taichi
        init hangs), with ``scheduler`` (a Dask address or Client) on a Dask cluster — the
        same :func:`pipeline.executor.run_jobs` that runs a study's DEM jobs. The evaluator
        must therefore be a module-level function. Each result is cached as it is stored, and
        each job leaves a completion marker, so an interrupted batch resumes where it stopped.
        """
        X = [np.asarray(x, float) for x in X]
        todo = {}
        for x in X:
            if not self.cached(x):
                todo.setdefault(self.key(x), x)
        if (workers > 1 or scheduler is not None) and len(todo) > 1:
            from pipeline.executor import Job, _func_path, run_jobs

            func = _func_path(self.evaluator)
            jobs = [Job(k[:16], evaluate_job, self.folder(k),
                        {"evaluator": func, "study": apply_values(self.study, self.spec, x)})
                    for k, x in todo.items()]
            results = run_jobs(jobs, workers=workers if workers > 1 else None, scheduler=scheduler,
                               raise_on_failure=False)
            for (k, x), r in zip(todo.items(), results):
                if r.status != "failed":      # the finished ones are cached even if another failed
                    self._store(k, x, r.result["outputs"], r.result["elapsed_s"])
            failed = [r for r in results if r.status == "failed"]
            if failed:
                from pipeline.executor import JobError

                raise JobError(failed)
        return [self(x) for x in X]


def evaluate_job(folder, evaluator: str, study: dict) -> dict:
    """Executor job: run the evaluator ``module:function`` on ``study`` (its outputs as JSON)."""
    from pipeline.executor import resolve

    t0 = time.perf_counter()
    func = resolve(evaluator)
    out = func(study, folder=folder) if getattr(func, "uses_folder", False) else func(study)
    return {"outputs": {str(n): float(v) for n, v in dict(out).items()}, "elapsed_s": time.perf_counter() - t0}


# ----------------------------------------------------------------------------- workflow
@dataclass
class OptimisationResult:
    """Everything a design engineer reads from one optimisation.

    Attributes
    ----------
    design : DataFrame, one row per design run: variable values, 1-based levels (orthogonal),
        every evaluator output, "objective"
    range_analysis : RangeAnalysis of the objective (orthogonal designs) or None
    surrogates : dict output name -> SurrogateReport ("objective" for G), after the last
        refinement round (infill points added to the training set; same test set)
    surrogates_initial : the same on the initial design alone ([ZS2560]'s 20 / 7 split)
    searches : dict label -> SearchResult (on the surrogates)
    candidates : DataFrame, one row per re-evaluated candidate: "source", variables,
        "predicted", "actual", "error", "feasible"
    optimum : dict with "x" (name -> value), "objective", "outputs", "source", "feasible"
    baseline : dict, same for the study's own values (re-evaluated)
    sensitivity : DataFrame, index variable names: "dG/dx network", "dG/dx <cross-check>",
        "dG/dx real", "scaled real" (= dG/dx * (upper - lower)), "rank"
    n_real_evaluations, n_cache_hits : counts
    notes : list of str (e.g. untrusted network, skipped real sensitivities)
    scatter : :func:`scatter_analysis` (objective with a ``<name>_std`` output, e.g. the DEM
        evaluator's seeds), or None
    """
    spec: OptimiseSpec
    design: pd.DataFrame
    range_analysis: RangeAnalysis | None
    surrogates: dict
    searches: dict
    candidates: pd.DataFrame
    optimum: dict
    baseline: dict
    sensitivity: pd.DataFrame
    n_real_evaluations: int
    n_cache_hits: int
    notes: list = field(default_factory=list)
    surrogates_initial: dict = field(default_factory=dict)
    scatter: dict | None = None

    def summary(self) -> dict:
        """JSON-ready summary."""
        rep = self.surrogates["objective"]
        return {
            "objective": self.spec.objective.label, "sense": self.spec.objective.sense,
            "design_runs": len(self.design),
            "surrogate_errors": json.loads(rep.errors.to_json(orient="index")),
            "surrogate_errors_initial": json.loads(
                self.surrogates_initial["objective"].errors.to_json(orient="index")),
            "network_trusted": rep.network_trusted,
            "candidates": json.loads(self.candidates.to_json(orient="records")),
            "optimum": self.optimum, "baseline": self.baseline,
            "sensitivity": json.loads(self.sensitivity.to_json(orient="index")),
            "n_real_evaluations": self.n_real_evaluations, "n_cache_hits": self.n_cache_hits,
            "notes": self.notes, "scatter": self.scatter,
        }


def _empty_columns(spec: OptimiseSpec):
    """The orthogonal array's columns left without a factor (rows as in :func:`_design_points`),
    (n_runs, m) 0-based levels, or None. Their range analysis is a noise reference (Taguchi)."""
    des = spec.design
    d = len(spec.variables)
    if des["kind"] != "orthogonal":
        return None
    n_lev = int(des["n_levels"])
    name = str(des["array"]) if des["array"] else choose_array(d, n_lev)[0]
    A = orthogonal_array(name)[:, column_order(name)]
    if name.upper().startswith("L18") and n_lev == 3:
        A = A[:, 1:]
    return A[:, d:] if A.shape[1] > d else None


# 95 % quantile of the studentized range: the range of k level means that pure noise exceeds
# in 5 % of experiments (scipy.stats.studentized_range; its ppf integrates numerically, ~1 s).
@functools.lru_cache(maxsize=64)
def _q95(k: int, df: int) -> float:
    from scipy.stats import studentized_range

    return float(studentized_range.ppf(0.95, k, max(int(df), 1)))


def scatter_analysis(spec: OptimiseSpec, design: pd.DataFrame, ra: RangeAnalysis | None,
                     empty=None, extra_std=()) -> dict | None:
    """Run-to-run scatter of the objective against the design's spread and factor ranges.

    Needs an objective of one term ``name`` (transform none) whose evaluator also returns
    ``name_std`` (sample std over ``n_seeds`` repeated runs per point, e.g. the DEM evaluator's
    feed seeds). With sigma the pooled per-run std (df = N (n_seeds - 1)), a design point's mean
    has the standard error sigma / sqrt(n_seeds) and a level mean of a k-level factor
    sigma_L = sigma / sqrt(n_seeds N / k). A factor's range (max - min of its k level means)
    counts as above the scatter when it exceeds q95(k, df) sigma_L, the 95 % point of the
    studentized range (what pure noise exceeds in 5 % of experiments); otherwise its effect is
    within the scatter. Empty columns of the array give the same range from noise and
    interactions alone. Everything is in units of G (weight applied). ``extra_std``: the
    ``name_std`` of further evaluations (re-evaluated optima, present design), pooled into sigma
    with the design's (more degrees of freedom; ``sigma_design`` keeps the design's alone).

    Returns None when the objective or outputs do not allow it, else a dict (JSON-ready).
    """
    terms = spec.objective.terms
    if len(terms) != 1:
        return None
    (name, (w, tr)), = terms.items()
    if tr != "none" or f"{name}_std" not in design or "n_seeds" not in design:
        return None
    n_seeds = int(round(float(design["n_seeds"].min())))
    std_d = design[f"{name}_std"].to_numpy(float) * abs(w)
    std = np.r_[std_d, np.asarray(list(extra_std), float) * abs(w)]
    std = std[np.isfinite(std)]
    N = len(design)
    df = len(std) * (n_seeds - 1)
    sigma = float(np.sqrt(np.mean(std**2)))
    G = design["objective"].to_numpy(float)
    out = {"output": name, "n_seeds": n_seeds, "n_points": N, "n_pooled": int(len(std)), "df": df,
           "sigma_run": sigma, "sigma_design": float(np.sqrt(np.nanmean(std_d**2))),
           "se_point": sigma / np.sqrt(n_seeds),
           "design_min": float(G.min()), "design_max": float(G.max()),
           "design_range": float(G.max() - G.min()),
           "per_point_std_min": float(np.nanmin(std)), "per_point_std_max": float(np.nanmax(std))}
    if ra is not None:
        k = int(spec.design["n_levels"])
        sig_l = sigma / np.sqrt(n_seeds * N / k)
        q95 = _q95(k, int(df))
        thr = q95 * sig_l
        out.update(se_level_mean=sig_l, q95=q95, noise_range_95=thr)
        factors = {}
        for n, r in ra.table.iterrows():
            factors[str(n)] = {"range": float(r["range"]), "ratio_to_noise_95": float(r["range"] / thr),
                               "above_scatter": bool(r["range"] > thr)}
        out["factors"] = factors
        if empty is not None:
            e = range_analysis(empty, G, [f"empty column {j + 1}" for j in range(empty.shape[1])])
            out["empty_columns"] = {str(n): float(r["range"]) for n, r in e.table.iterrows()}
    return out


def _design_points(spec: OptimiseSpec):
    d = len(spec.variables)
    des = spec.design
    if des["kind"] == "orthogonal":
        n_lev = int(des["n_levels"])
        if des["array"]:
            try:
                A = orthogonal_array(str(des["array"]))
            except ValueError as exc:
                raise ConfigError("optimise.design.array", str(exc)) from None
            A = A[:, column_order(str(des["array"]))]
            name = str(des["array"]).upper()
            if name.startswith("L18") and n_lev == 3:
                A = A[:, 1:]
            if A.shape[1] < d:
                raise ConfigError("optimise.design.array", f"{des['array']} has {A.shape[1]} columns, "
                                  f"{d} variables need more")
            A = A[:, :d]
            if int(A.max()) + 1 != n_lev:
                raise ConfigError("optimise.design.array", f"{des['array']} is not a {n_lev}-level array")
        else:
            try:
                name, A = choose_array(d, n_lev)
            except ValueError as exc:
                raise ConfigError("optimise.design", str(exc)) from None
        return A, levels_to_values(A, [v.levels for v in spec.variables])
    n = int(des["n_samples"] or max(10 * d, 2 * d + 2))
    u = latin_hypercube(n, d, seed=int(des["seed"]))
    return None, spec.lower + u * (spec.upper - spec.lower)


def _fd_sensitivity(G: Callable, x, lower, upper, step_fraction):
    """Forward differences (backward at the upper bound); see the module docstring (Eq. 14)."""
    x = np.asarray(x, float)
    g0 = G(x[None, :])[0]
    out = np.empty(len(x))
    for i in range(len(x)):
        h = step_fraction * (upper[i] - lower[i])
        if x[i] + h > upper[i]:
            h = -h
        xp = x.copy()
        xp[i] += h
        out[i] = (G(xp[None, :])[0] - g0) / h
    return out


class ComposedModel:
    """G predicted from one surrogate per objective term (see :class:`Objective`)."""

    def __init__(self, objective: Objective, models: dict):
        self.objective = objective
        self.models = models

    def predict(self, X):
        X = np.atleast_2d(X)
        return np.asarray(self.objective.compose({n: m.predict(X) for n, m in self.models.items()}),
                          float).reshape(len(X))


_KINDS = ("network", "quadratic", "gp")


def _fit_all(spec, X, Y, train_idx, test_idx):
    """Per-output surrogates on ``train_idx`` and the composed objective's report."""
    sp = spec.surrogate
    reps = {}
    for name in spec.outputs_needed:
        models = {"network": BPNetwork(hidden=sp["hidden"], restarts=int(sp["restarts"]),
                                       reg=float(sp["reg"]), seed=int(sp["seed"])),
                  "quadratic": QuadraticRS(), "gp": GaussianProcess(seed=int(sp["seed"]))}
        for m in models.values():
            m.fit(X[train_idx], Y[name][train_idx], spec.lower, spec.upper)
        reps[name] = assess_surrogates(models, X, Y[name], train_idx, test_idx,
                                       float(sp["trust_factor"]), float(sp["max_nrmse"]))
    composed = {k: ComposedModel(spec.objective, {n: reps[n].models[k] for n in spec.objective.terms})
                for k in _KINDS}
    G = np.asarray(spec.objective.compose(Y), float)
    reps = {"objective": assess_surrogates(composed, X, G, train_idx, test_idx,
                                           float(sp["trust_factor"]), float(sp["max_nrmse"])),
            **reps}
    return reps


def _search_all(spec, reps):
    """GA and DE on the network, DE on the objective's best cross-check (penalised)."""
    obj = spec.objective
    rep = reps["objective"]
    se = spec.search
    cc = rep.best_crosscheck

    def penalised(kind):
        def f(Xq):
            Xq = np.atleast_2d(Xq)
            v = obj.sign * rep.models[kind].predict(Xq)
            for c in spec.constraints:
                pc = reps[c.name].models[kind].predict(Xq)
                viol = np.array([c.violation(p) for p in pc])
                v = v + 100.0 * reps["_g_scale"] * viol / reps["_c_scale"][c.name]
            return v
        return f

    ga_kw = {k: se[k] for k in ("population", "generations", "p_crossover", "p_mutation", "n_bits",
                                "n_points", "pressure", "n_elite")}
    out = {"ga/network": genetic_algorithm(penalised("network"), spec.lower, spec.upper,
                                           seed=int(se["seed"]), vectorised=True, **ga_kw)}
    if se["de"]:
        out["de/network"] = de_search(penalised("network"), spec.lower, spec.upper,
                                      seed=int(se["seed"]), vectorised=True)
        out[f"de/{cc}"] = de_search(penalised(cc), spec.lower, spec.upper, seed=int(se["seed"]),
                                    vectorised=True)
    return out


def run_optimisation(study: dict, evaluator: Evaluator, cache_dir: str | Path | None = None,
                     spec: OptimiseSpec | None = None, workers: int = 1,
                     scheduler=None) -> OptimisationResult:
    """Run the whole workflow (module docstring) on ``study`` with ``evaluator``.

    Parameters
    ----------
    study : the study mapping, with its ``optimise`` section
    evaluator : callable(study dict) -> {output name: number}
    cache_dir : folder of the evaluation cache (None: in memory only)
    workers : processes for the design's (and real sensitivities') evaluations
    scheduler : Dask scheduler address or ``distributed.Client`` for them instead (None: local)
    """
    spec = spec or parse_optimise(study)
    ev = CachedEvaluator(evaluator, study, spec, cache_dir)
    notes = []
    lo, hi = spec.lower, spec.upper
    obj = spec.objective

    def budget_left():
        return spec.budget - ev.n_calls

    def feasible(o):
        return all(c.violation(o[c.name]) <= 0 for c in spec.constraints)

    A, X = _design_points(spec)
    n_new = sum(not ev.cached(x) for x in X)
    if n_new > spec.budget:
        raise ConfigError("optimise.budget", f"{spec.budget} evaluations cannot run the "
                          f"{len(X)}-run design ({n_new} not cached)")
    outs = ev.map(X, workers, scheduler)
    G = np.array([obj.value(o) for o in outs])
    design = pd.DataFrame(X, columns=spec.names)
    if A is not None:
        for j, n in enumerate(spec.names):
            design[f"level {n}"] = A[:, j] + 1
    design = pd.concat([design, pd.DataFrame(outs)], axis=1)
    design["objective"] = G
    ra = range_analysis(A, G, spec.names, minimise=obj.sense == "minimise") if A is not None else None

    sp = spec.surrogate
    tr, te = split_indices(len(X), float(sp["test_fraction"]), int(sp["seed"]))
    Xall, outs_all = X.copy(), list(outs)
    rows, searches, reps = [], {}, {}
    rounds = int(spec.search["refine_rounds"])
    for rnd in range(rounds + 1):
        Y = {n: np.array([o[n] for o in outs_all]) for n in spec.outputs_needed}
        reps = _fit_all(spec, Xall, Y, tr, te)
        reps["_g_scale"] = float(np.std(G)) or 1.0
        reps["_c_scale"] = {c.name: (float(np.std(Y[c.name])) or 1.0) for c in spec.constraints}
        found = _search_all(spec, reps)
        if rnd == 0:
            initial = {k: v for k, v in reps.items() if not k.startswith("_")}
        # The candidates (and, in the last round, the present design) that the budget allows run as one
        # batch through the executor: in parallel, as the design did (DEM evaluations are slow).
        planned, batch = set(), []
        for s in found.values():
            k = ev.key(s.x)
            if ev.cached(s.x) or k in planned or budget_left() - len(planned) >= 1:
                if not ev.cached(s.x):
                    planned.add(k)
                batch.append(s.x)
        x0 = np.array([v.baseline for v in spec.variables])
        if rnd == rounds and not ev.cached(x0) and ev.key(x0) not in planned and budget_left() - len(planned) >= 1:
            batch.append(x0)
        ev.map(batch, workers, scheduler)
        new = []
        for label, s in found.items():
            searches[label if rnd == 0 else f"{label} (round {rnd})"] = s
            kind = label.split("/")[1]
            pred = float(reps["objective"].models[kind].predict(s.x[None, :])[0])
            if not ev.cached(s.x) and budget_left() < 1:
                notes.append(f"budget spent: {label} optimum of round {rnd} not re-evaluated")
                continue
            o = ev(s.x)
            act = obj.value(o)
            rows.append({"round": rnd, "source": label, **dict(zip(spec.names, s.x)),
                         "predicted": pred, "actual": act, "error": pred - act,
                         "feasible": feasible(o)})
            new.append((s.x, o))
        if rnd < rounds:
            # Infill: the re-evaluated candidates join the training set (the test set stays).
            for x, o in new:
                tr = np.append(tr, len(Xall))
                Xall = np.vstack([Xall, x])
                outs_all.append(o)
    reps.pop("_g_scale"), reps.pop("_c_scale")
    candidates = pd.DataFrame(rows)
    rep = reps["objective"]
    if not rep.network_trusted:
        e = rep.errors
        notes.append(f"network not trusted: test rmse {e.loc['network', 'test rmse']:.4g} "
                     f"(nrmse {e.loc['network', 'test nrmse [-]']:.3g}) vs {rep.best_crosscheck} "
                     f"{e.loc[rep.best_crosscheck, 'test rmse']:.4g} (nrmse "
                     f"{e.loc[rep.best_crosscheck, 'test nrmse [-]']:.3g})")
    if min(rep.errors["test nrmse [-]"]) > float(sp["max_nrmse"]):
        notes.append("no surrogate is predictive (every test nrmse > "
                     f"{float(sp['max_nrmse']):g}): their optima are suggestions only; the "
                     "reported optimum is the best re-evaluated point")

    # Baseline: the study's own values (re-evaluated, if affordable).
    x0 = np.array([v.baseline for v in spec.variables])
    baseline = {}
    if ev.cached(x0) or budget_left() >= 1:
        o0 = ev(x0)
        baseline = {"x": dict(zip(spec.names, map(float, x0))), "objective": obj.value(o0),
                    "outputs": o0, "feasible": feasible(o0)}

    # Best feasible real value among candidates and design runs.
    pool = [(f"{r['source']} round {r['round']}" if rounds else r["source"],
             np.array([r[n] for n in spec.names])) for r in rows] + \
           [(f"design run {i + 1}", X[i]) for i in range(len(X))]
    scored = []
    for src, x in pool:
        o = ev(x)                           # all cached by now
        scored.append((not feasible(o), obj.sign * obj.value(o), src, x, o))
    scored.sort(key=lambda t: (t[0], t[1]))
    _, _, src, xb, ob = scored[0]
    optimum = {"x": dict(zip(spec.names, map(float, xb))), "objective": obj.value(ob),
               "outputs": ob, "source": src, "feasible": feasible(ob)}
    if not optimum["feasible"]:
        notes.append("no feasible point found: the optimum violates a constraint")

    step = float(spec.sensitivity["step_fraction"])
    sens = pd.DataFrame(index=spec.names)
    for kind in ("network", rep.best_crosscheck):
        sens[f"dG/dx {kind}"] = _fd_sensitivity(rep.models[kind].predict, xb, lo, hi, step)
    n_need = sum(not ev.cached(x) for x in _fd_points(xb, lo, hi, step))
    if spec.sensitivity["real"] and n_need <= budget_left():
        ev.map(_fd_points(xb, lo, hi, step), workers, scheduler)
        sens["dG/dx real"] = _fd_sensitivity(lambda Xq: np.array([obj.value(ev(x)) for x in Xq]),
                                             xb, lo, hi, step)
        ref = "dG/dx real"
    else:
        if spec.sensitivity["real"]:
            notes.append(f"real-model sensitivities skipped: need {n_need} evaluations, "
                         f"{budget_left()} left in the budget")
        ref = "dG/dx network" if rep.network_trusted else f"dG/dx {rep.best_crosscheck}"
    scaled = sens[ref].to_numpy() * (hi - lo)
    sens["scaled " + ref.split()[-1]] = scaled
    order = np.argsort(-np.abs(scaled), kind="stable")
    rank = np.empty(len(order), int)
    rank[order] = np.arange(1, len(order) + 1)
    sens["rank"] = rank
    # the scatter of every distinct evaluated point beyond the design joins the pooled sigma
    term = next(iter(obj.terms))
    seen = {ev.key(x) for x in X}
    extra = []
    for x in [x for _, x in pool[:len(rows)]] + ([x0] if baseline else []):
        k = ev.key(x)
        if k not in seen and f"{term}_std" in ev(x):
            seen.add(k)
            extra.append(ev(x)[f"{term}_std"])
    scatter = scatter_analysis(spec, design, ra, _empty_columns(spec) if A is not None else None, extra)
    if scatter is not None and scatter.get("factors"):
        weak = [n for n, f in scatter["factors"].items() if not f["above_scatter"]]
        if len(weak) == len(scatter["factors"]):
            notes.append("every factor's range is within the run-to-run scatter (95 % studentized range "
                         f"{scatter['noise_range_95']:.3g}): the design does not resolve the factor effects; "
                         "more seeds per point or longer runs are needed")
        elif weak:
            notes.append(f"factor range within the run-to-run scatter: {', '.join(weak)}")
    return OptimisationResult(spec, design, ra, reps, searches, candidates, optimum, baseline,
                              sens, ev.n_calls, ev.n_hits, notes, initial, scatter)


def _fd_points(x, lower, upper, step_fraction):
    pts = [np.asarray(x, float)]
    for i in range(len(x)):
        h = step_fraction * (upper[i] - lower[i])
        if x[i] + h > upper[i]:
            h = -h
        xp = np.array(x, float)
        xp[i] += h
        pts.append(xp)
    return pts


def write_outputs(result: OptimisationResult, out_dir: str | Path) -> list[Path]:
    """Write design.csv, candidates.csv, sensitivity.csv, surrogate_errors.csv, summary.json and
    the range-analysis and convergence figures to ``out_dir``; returns the paths."""
    out = Path(out_dir)
    paths = []

    def csv(df, name, index=False):
        paths.append(output.write_csv(out / name, df, index=index))

    csv(result.design, "design.csv")
    csv(result.candidates, "candidates.csv")
    csv(result.sensitivity, "sensitivity.csv", index=True)
    errs = pd.concat({k: r.errors for k, r in result.surrogates.items()})
    csv(errs, "surrogate_errors.csv", index=True)
    errs0 = pd.concat({k: r.errors for k, r in result.surrogates_initial.items()})
    csv(errs0, "surrogate_errors_initial.csv", index=True)
    if result.range_analysis is not None:
        csv(pd.concat([result.range_analysis.means, result.range_analysis.table], axis=1),
            "range_analysis.csv", index=True)
        fig = plot_range_analysis(result.range_analysis, "mean G")
        fig.suptitle(f"G = {result.spec.objective.label}", fontsize=9)
        fig.tight_layout()
        paths.append(output.save_figure(out / "range_analysis.png", fig, dpi=110))
    first = {k: v for k, v in result.searches.items() if "(round" not in k}
    fig = plot_convergence(first, "penalised objective (minimised)")
    fig.axes[0].set_title("searches on the surrogates of the initial design", fontsize=9)
    paths.append(output.save_figure(out / "convergence.png", fig, dpi=110))
    paths.append(output.write_json(out / "summary.json", result.summary()))
    return paths


# ----------------------------------------------------------------------------- evaluators
G_ACC = 9.81   # m/s^2, for the static sag


def stage1_evaluator(study: dict) -> dict:
    """Stage-1 outputs of a study, the numbers an ``optimise:`` section can name.

    Returns (all floats)
    --------------------
    f1_hz ... f6_hz : rigid-body natural frequencies, ascending [Hz]
    f_max_hz : highest of them [Hz]
    operating_hz : frequency of the first harmonic of the steady state [Hz]
    gap_hz : min_i |operating_hz - f_i|, the distance to the nearest rigid-body mode [Hz]
    isolation_ratio : operating_hz / f_max_hz [-]
    amplitude_mm : |(x, y, z)| complex amplitude of the centre of mass at operating_hz [mm]
    pitch_mrad : rx amplitude (pitching about the cross-deck axis) [mrad]
    feed_rocking_um, discharge_rocking_um : |theta x l| at ``stage1.points.feed_end`` /
        ``discharge_end``: the part of those points' motion due to rotation [um]
        (norm of the complex amplitude vector; the peak when the components are in phase,
        as in an undamped machine)
    end_rocking_um : the larger of the two [um]
    feed_pitch_um, discharge_pitch_um : signed vertical motion of those points due to rotation,
        (theta x l)_z, projected on the phase of the centre of mass's vertical motion
        (Re[(theta x l)_z exp(-i arg z)]) [um]: smooth where the amplitudes have a V at zero;
        |feed_pitch_um| equals the vertical part of feed_rocking_um in an undamped machine
    pitch_signed_mrad : rx projected the same way [mrad]
    rocking_ratio : end_rocking / amplitude [-]
    static_sag_mm : downward static deflection of the centre of mass under gravity, K q = -m g e_z [mm]
    """
    from pipeline.config import parse_machine
    from pipeline.response import steady_state
    from pipeline.rigid_body import modes, stiffness_matrix
    from pipeline.study import parse_stage1

    machine = parse_machine(study)
    settings = parse_stage1(study.get("stage1"))
    f = np.asarray(modes(machine).natural_frequencies_hz, float)
    harm = steady_state(machine)
    if not harm:
        raise ConfigError("exciters", "the stage-1 evaluator needs at least one exciter")
    h = harm[0]
    Q = np.asarray(h.complex)
    out = {f"f{i + 1}_hz": float(v) for i, v in enumerate(f)}
    out.update(f_max_hz=float(f.max()), operating_hz=float(h.frequency_hz),
               gap_hz=float(np.min(np.abs(h.frequency_hz - f))),
               isolation_ratio=float(h.frequency_hz / f.max()),
               amplitude_mm=1e3 * float(np.linalg.norm(Q[:3])),
               pitch_mrad=1e3 * float(abs(Q[3])))
    # unit phasor of the vertical motion (1 if the centre does not move vertically)
    ref = np.exp(-1j * np.angle(Q[2])) if abs(Q[2]) > 0 else 1.0
    out["pitch_signed_mrad"] = 1e3 * float((Q[3] * ref).real)
    for end in ("feed_end", "discharge_end"):
        if end not in settings.points:
            raise ConfigError(f"stage1.points.{end}", "missing: the stage-1 evaluator reports rocking there")
        l = settings.points[end]
        rot = np.cross(Q[3:], l)              # complex (3,): theta x l
        out[f"{end.split('_')[0]}_rocking_um"] = 1e6 * float(np.linalg.norm(rot))
        out[f"{end.split('_')[0]}_pitch_um"] = 1e6 * float((rot[2] * ref).real)
    out["end_rocking_um"] = max(out["feed_rocking_um"], out["discharge_rocking_um"])
    out["rocking_ratio"] = out["end_rocking_um"] * 1e-3 / out["amplitude_mm"]
    K = stiffness_matrix(machine.springs)
    q = np.linalg.lstsq(K, np.array([0, 0, -machine.body.mass * G_ACC, 0, 0, 0]), rcond=None)[0]
    out["static_sag_mm"] = -1e3 * float(q[2])
    return out


def fem_evaluator(study: dict) -> dict:
    """Structural FE outputs of a study (its ``structure:`` section, :mod:`pipeline.structure`).

    Returns (all floats)
    --------------------
    max_elastic_deformation_mm : largest elastic deformation of the box at the exciter frequency
        (displacement minus its least-squares rigid-body part, peak over a cycle) [mm]
    side_plate_max_elastic_deformation_mm : the same over the side plates only [mm]
    f7_hz ... f10_hz : the first four elastic natural frequencies [Hz]
    rigid_check_pct : largest |difference| of the six rigid-body modes from the 6-DOF model with
        the FE mass and inertia [%]
    mass_kg : FE mass of the box [kg]
    """
    from pipeline.structure import analyse

    j = analyse(study).to_json()
    out = {"max_elastic_deformation_mm": 1e3 * j["max_elastic_deformation_m"],
           "side_plate_max_elastic_deformation_mm": 1e3 * j["side_plate_max_elastic_deformation_m"],
           "rigid_check_pct": 100 * j["rigid_body_check"]["max_abs_relative_difference"],
           "mass_kg": j["mass_properties"]["mass_kg"]}
    out.update({f"f{i + 7}_hz": float(f) for i, f in enumerate(j["elastic_frequencies_hz"][:4])})
    return out


def parse_dem_section(data, evaluator: str | None = None) -> dict:
    """Check ``optimise.dem``: which DEM runs and feed seeds one evaluation runs.

    Keys (defaults in brackets): ``runs`` ([coupled]; any of x, y, z, rx, ry, rz, coupled),
    ``seeds`` (the study's ``seeds``, else [feed.seed]; several seeds give the run-to-run
    scatter), ``threads`` (the study's ``dem.threads``). Returns a dict with those three keys
    (None where the study's own value is kept).
    """
    from pipeline.study import RUN_NAMES

    where = "optimise.dem"
    if evaluator is not None and evaluator != "dem":
        raise ConfigError(where, f"only used by evaluator: dem (this section's evaluator is {evaluator!r})")
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(where, "must be a mapping with runs, seeds, threads")
    check_keys(data, {"runs", "seeds", "threads"}, where)
    runs = data.get("runs", ["coupled"])
    if isinstance(runs, str):
        runs = [runs]
    if not isinstance(runs, list) or not runs:
        raise ConfigError(f"{where}.runs", f"must be a non-empty list of {', '.join(RUN_NAMES)}")
    for r in runs:
        if r not in RUN_NAMES:
            raise ConfigError(f"{where}.runs", f"unknown run {r!r}; use any of {', '.join(RUN_NAMES)}")
    if len(set(runs)) != len(runs):
        raise ConfigError(f"{where}.runs", "lists a run twice")
    seeds = data.get("seeds")
    if seeds is not None:
        if not isinstance(seeds, list) or not seeds:
            raise ConfigError(f"{where}.seeds", "must be a non-empty list of integers")
        for v in seeds:
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"{where}.seeds", f"must be non-negative integers, got {v!r}")
        if len(set(seeds)) != len(seeds):
            raise ConfigError(f"{where}.seeds", "lists a seed twice (a repeated seed repeats the same run)")
    threads = data.get("threads")
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ConfigError(f"{where}.threads", f"must be an integer >= 1, got {threads!r}")
    return {"runs": tuple(runs), "seeds": None if seeds is None else tuple(seeds), "threads": threads}


# outputs of one DEM run that the dem evaluator averages over the seeds: name -> stage-3 column
DEM_OUTPUTS = {"recovery": "product_recovery [-]", "ccf_removal": "fines_removal [-]",
               "purity": "product_purity [-]", "newton_efficiency": "newton_efficiency [-]",
               "mean_transport_speed": "transport_speed [m/s]", "drift_speed": "drift_speed [m/s]",
               "bed_mass": "bed_mass [kg]"}


def dem_evaluator(study: dict, folder: str | Path | None = None) -> dict:
    """DEM outputs of a study: stage 1, its DEM run(s) for every feed seed, stage-3 metrics.

    The study is written to ``folder/study.yaml`` (its ``materials_file`` must be absolute:
    :func:`pipeline.study.resolve_study_files`); stage 1 gives the deck motion; every (run, seed) of the
    study's ``runs`` and ``seeds`` (set by ``optimise.dem``) is one :func:`pipeline.study.run_dem`
    executor job in ``folder/runs/<run>_s<seed>`` (run here one after another: the evaluations
    are the parallel unit). A finished run leaves its completion marker and is not rerun; an
    interrupted one continues from its checkpoint -- so a half-finished evaluation resumes.
    Stage 3 (:func:`pipeline.metrics.analyse_run`, the numbers of the stage-3 efficiency
    table) reads every run folder; ``folder/metrics.csv`` holds its rows.

    Returns (floats; for the first run listed, and prefixed ``<run>_`` for every further run)
    ----------------------------------------------------------------------------------------
    recovery : ginseng recovery, [TLIVS] Eq. 57, mean over the seeds [-]
    ccf_removal, purity, newton_efficiency : mean over the seeds [-]
    mean_transport_speed, drift_speed : bed velocity down the deck, mean over the seeds [m/s]
    bed_mass : mean mass in the bed layer [kg]
    <name>_std : sample standard deviation over the seeds (only with two or more seeds)
    recovery_s<seed>, ccf_removal_s<seed> : the single runs' values
    n_seeds : number of seeds
    operating_hz, amplitude_y_mm, amplitude_z_mm, pitch_mrad, peak_acceleration_g : stage 1,
        the centre of mass's steady state (first harmonic; peak |acceleration| of the centre
        over one period, in units of 9.81 m/s^2)
    dem_wall_s : wall time of the DEM runs, all sessions added [s]
    """
    import sys
    import tempfile

    import yaml

    from pipeline.executor import Job, execute
    from pipeline.metrics import analyse_run
    from pipeline.study import STOP, motion_to_dict, parse_stage2, run_dem, run_motion, run_stage1, study_inputs

    folder = Path(folder) if folder is not None else Path(tempfile.mkdtemp(prefix="screenlab-dem-eval-"))
    mf = study.get("materials_file")
    if mf is not None and not Path(str(mf)).is_absolute():
        raise ConfigError("materials_file", f"{mf!r} is relative: the dem evaluator writes the study into "
                          "its own folder; give an absolute path (screenlab optimise resolves it)")
    spec = parse_stage2(study, ".")
    stage1 = run_stage1(study)
    if not stage1.harmonics:
        raise ConfigError("exciters", "the dem evaluator needs at least one exciter")
    motions = {r: run_motion(stage1.motion, r, spec.centre_of_mass) for r in spec.runs}
    study, spec, dt = _stable_time_step(study, spec, motions)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "study.yaml"
    text = yaml.safe_dump(study, sort_keys=False)
    if not path.is_file() or path.read_text() != text:
        output.write_text(path, text)
    (folder / "runs" / STOP).unlink(missing_ok=True)   # a signal stopped an earlier session
    rows, wall = [], 0.0
    for run in spec.runs:
        for seed in spec.seeds:
            name = f"{run}_s{seed}"
            job = Job(name, run_dem, folder / "runs" / name,
                      {"study": str(path), "run": run, "seed": seed, "motion": motion_to_dict(motions[run]),
                       "threads": None, "progress": False}, inputs=study_inputs(path))
            res = execute(job)
            _reset_taichi()
            if res.status == "failed":
                raise RuntimeError(f"DEM run {name} of {folder}: {res.error}")
            row = analyse_run(job.folder, name).row()
            row.update(seed=seed, wall_s=float((res.result or {}).get("wall_time_s", 0.0)))
            rows.append(row)
            wall += row["wall_s"]
            if res.status == "done":
                sys.stderr.write(f"  dem evaluation {folder.name[:12]}: {name} in {row['wall_s']:.0f} s, "
                                 f"recovery {row['product_recovery [-]']:.3f}\n")
    table = pd.DataFrame(rows)
    output.write_csv(folder / "metrics.csv", table)
    out = {}
    for i, run in enumerate(spec.runs):
        pre = "" if i == 0 else f"{run}_"
        t = table[table["dof"] == run]
        for name, col in DEM_OUTPUTS.items():
            v = t[col].to_numpy(float)
            out[pre + name] = float(np.mean(v))
            if len(v) > 1:
                out[f"{pre}{name}_std"] = float(np.std(v, ddof=1))
        for _, r in t.iterrows():
            out[f"{pre}recovery_s{r['seed']}"] = float(r["product_recovery [-]"])
            out[f"{pre}ccf_removal_s{r['seed']}"] = float(r["fines_removal [-]"])
    h = stage1.harmonics[0]
    w = 2 * np.pi * h.frequency_hz
    Q = np.asarray(h.complex)
    ph = np.linspace(0, 2 * np.pi, 361)
    acc = np.abs(w**2 * (Q[None, :3] * np.exp(1j * ph)[:, None]).real)   # (361, 3) [m/s^2]
    out.update(n_seeds=float(len(spec.seeds)), operating_hz=float(h.frequency_hz),
               amplitude_y_mm=1e3 * float(abs(Q[1])), amplitude_z_mm=1e3 * float(abs(Q[2])),
               pitch_mrad=1e3 * float(abs(Q[3])),
               peak_acceleration_g=float(np.max(np.linalg.norm(acc, axis=1))) / G_ACC,
               dem_wall_s=wall, time_step_s=dt)
    return out


dem_evaluator.uses_folder = True


def _stable_time_step(study: dict, spec, motions: dict):
    """Check every (run, seed) scenario (feed placement, time step) before any DEM run starts.

    The time step is a numerical setting, not a design variable: where a design point moves
    the deck faster than the study's ``dem.time_step`` allows (the engine wants at least
    ``dem.min_steps_per_contact`` steps per Hertz contact at the largest impact speed,
    pipeline/dem.py), the point runs with the largest accepted step (3 significant digits,
    rounded down) instead of failing, and the evaluator reports the step used
    (``time_step_s``). Points that the study's step suits run with it unchanged.
    Returns (study, stage-2 spec, dt [s]).
    """
    from dataclasses import replace

    from pipeline.dem import check_scenario
    from pipeline.study import build_scenario, parse_stage2

    scenarios = [build_scenario(spec, motions[r], seed)[0] for r in spec.runs for seed in spec.seeds]
    t_c, dts, refused = np.inf, [], False
    for sc in scenarios:
        try:
            chk = check_scenario(sc)
        except ConfigError as exc:
            if exc.key != "dem.time_step" or "unstable time step" not in exc.reason:
                raise
            refused = True
            chk = check_scenario(replace(sc, dem=replace(sc.dem, time_step=1e-12)))   # reads t_c
        t_c = min(t_c, chk.t_contact)
        dts.append(chk.dt)
    if not refused:
        return study, spec, float(min(dts))
    x = t_c / scenarios[0].dem.min_steps_per_contact
    e = 10.0 ** (np.floor(np.log10(x)) - 2)
    dt = float(np.floor(x / e) * e)
    study = copy.deepcopy(study)
    study["dem"]["time_step"] = dt
    spec = parse_stage2(study, ".")
    for r in spec.runs:
        for seed in spec.seeds:
            check_scenario(build_scenario(spec, motions[r], seed)[0])
    return study, spec, dt


def _reset_taichi() -> None:
    """``ti.reset()`` after a run in this process, so the next run's ``ti.init`` starts clean."""
    import taichi as ti

    ti.reset()


EVALUATORS: dict[str, Evaluator] = {"stage1": stage1_evaluator, "dem": dem_evaluator, "fem": fem_evaluator}


def get_evaluator(name: str | None) -> Evaluator:
    """Built-in evaluator by name (``optimise.evaluator``)."""
    if name is None:
        raise ConfigError("optimise.evaluator", f"missing; one of {', '.join(EVALUATORS)}")
    if name not in EVALUATORS:
        raise ConfigError("optimise.evaluator", f"unknown {name!r}; one of {', '.join(EVALUATORS)}")
    return EVALUATORS[name]


# ----------------------------------------------------------------------------- report
def format_report(result: OptimisationResult) -> str:
    """Plain-text summary: design, surrogate errors, predicted vs re-evaluated, sensitivities."""
    spec = result.spec
    lines = [f"objective: {spec.objective.sense} G = {spec.objective.label}"]
    for c in spec.constraints:
        lines.append(f"constraint: {'' if c.min is None else f'{c.min:g} <= '}{c.name}"
                     f"{'' if c.max is None else f' <= {c.max:g}'}")
    d = result.design
    kind = spec.design["kind"]
    lines.append(f"design: {kind} ({spec.design['array'] or ''}), {len(d)} runs; objective "
                 f"min {d['objective'].min():.4g}, max {d['objective'].max():.4g}")
    if result.range_analysis is not None:
        t = result.range_analysis.table.sort_values("rank")
        lines.append("range analysis ([ZS2560] Fig. 10), factors by range: " +
                     ", ".join(f"{n} {r['range']:.3g} (best level {int(r['best_level'])})"
                               for n, r in t.iterrows()))
    with pd.option_context("display.width", 160, "display.max_columns", 20,
                           "display.float_format", "{:.4g}".format):
        sc = result.scatter
        if sc is not None:
            n = sc["output"]
            cols = spec.names + [n, f"{n}_std"] + sorted(c for c in d if c.startswith(f"{n}_s")
                                                         and c[len(n) + 2:].isdigit())
            lines.append(f"design table: {n} = mean over {sc['n_seeds']} seeds, {n}_std = their "
                         "sample standard deviation:")
            lines.append(d[cols].to_string())
            lines.append(f"run-to-run scatter of {n}: sigma per run {sc['sigma_run']:.3g} (pooled over "
                         f"{sc['n_pooled']} evaluations, {sc['df']} dof; design points alone "
                         f"{sc['sigma_design']:.3g}, per point {sc['per_point_std_min']:.3g}-"
                         f"{sc['per_point_std_max']:.3g}), "
                         f"standard error of a point's mean {sc['se_point']:.3g}; design range of G "
                         f"{sc['design_range']:.3g} ({sc['design_min']:.3g} to {sc['design_max']:.3g})")
            if "factors" in sc:
                lines.append(f"factor ranges vs the scatter: a level mean has standard error "
                             f"{sc['se_level_mean']:.3g}; pure noise gives a range above "
                             f"{sc['noise_range_95']:.3g} in 5 % of experiments (studentized range "
                             f"q95 = {sc['q95']:.3g}):")
                for f, v in sc["factors"].items():
                    lines.append(f"  {f}: range {v['range']:.3g} = {v['ratio_to_noise_95']:.2f} x noise "
                                 f"-> {'ABOVE' if v['above_scatter'] else 'WITHIN'} the scatter")
                for f, v in (sc.get("empty_columns") or {}).items():
                    lines.append(f"  {f} (no factor: noise + interactions): range {v:.3g}")
        stages = [("initial design", result.surrogates_initial)]
        if int(spec.search["refine_rounds"]) > 0:
            stages.append((f"after {spec.search['refine_rounds']} infill rounds", result.surrogates))
        for when, reps in stages:
            for name, rep in reps.items():
                lines.append(f"surrogate test errors for {name}, {when} ({len(rep.train_idx)} train / "
                             f"{len(rep.test_idx)} test; network trusted: {rep.network_trusted}):")
                lines.append(rep.errors.to_string())
        cols = ["round", "source", "predicted", "actual", "error", "feasible"]
        lines.append("search optima, predicted by the surrogate vs re-evaluated with the real model:")
        lines.append(result.candidates[[c for c in cols if c in result.candidates]].to_string(index=False))
        o, b = result.optimum, result.baseline
        lines.append(f"optimum ({o['source']}, re-evaluated, feasible={o['feasible']}): "
                     f"G = {o['objective']:.6g}" + (f"; present design G = {b['objective']:.6g}" if b else ""))
        tab = pd.DataFrame({"optimum": o["x"], **({"present": b["x"]} if b else {}),
                            "lower": dict(zip(spec.names, spec.lower)),
                            "upper": dict(zip(spec.names, spec.upper))})
        lines.append(tab.to_string())
        outs = pd.DataFrame({"optimum": o["outputs"], **({"present": b["outputs"]} if b else {})})
        lines.append(outs.to_string())
        lines.append("sensitivities dG/dx at the optimum (forward differences; [ZS2560] Eq. 14 "
                     "with its sign corrected), ranked by |dG/dx| x range:")
        lines.append(result.sensitivity.sort_values("rank").to_string())
    lines.append(f"real evaluations: {result.n_real_evaluations} (budget {spec.budget}), "
                 f"cache hits: {result.n_cache_hits}")
    lines += [f"NOTE: {n}" for n in result.notes]
    return "\n".join(lines)
