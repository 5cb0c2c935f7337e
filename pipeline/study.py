"""A study: one machine config and what to compute from it, run stage by stage.

Stage 1 settings live under the optional ``stage1:`` key of a study YAML::

    stage1:
      sweep_hz: [0.5, 80]          # band of the amplitude-frequency curve [Hz]
      sweep_points: 400            # base grid (refined near every resonance)
      resonance_margin: 0.2        # warn when |f/f_n - 1| < margin
      points:                      # body points to trace, offsets from the centre of mass [m]
        feed_end: [0, -0.75, 0.1]

Each stage writes its results into the output folder (atomic writes), so a later stage
can be rerun without the earlier ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pipeline import DOF_NAMES
from pipeline.config import ConfigError, Machine, as_float, as_vector, check_keys, load_yaml, parse_machine, require
from pipeline.metrics import FINES, PRODUCT
from pipeline.motion import DeckMotion
from pipeline.response import Harmonic, amplitude_frequency, compare_methods, steady_state
from pipeline.stop_rule import StopRule, parse_until
from pipeline.rigid_body import (ModalResult, matrices, modal_damping_ratios, modes, resonance_warnings,
                                 safe_band)


@dataclass(frozen=True)
class Stage1Settings:
    """What stage 1 computes besides modes and the steady state."""

    sweep_hz: tuple[float, float] | None = None
    sweep_points: int = 400
    resonance_margin: float = 0.2
    points: dict[str, np.ndarray] = field(default_factory=lambda: {"centre of mass": np.zeros(3)})


def parse_stage1(data: dict | None, where: str = "stage1") -> Stage1Settings:
    """Validate the optional ``stage1:`` section."""
    if data is None:
        return Stage1Settings()
    if not isinstance(data, dict):
        raise ConfigError(where, "must be a mapping")
    check_keys(data, {"sweep_hz", "sweep_points", "resonance_margin", "points"}, where)
    sweep = None
    if data.get("sweep_hz") is not None:
        lo, hi = as_vector(data["sweep_hz"], f"{where}.sweep_hz", 2, nonnegative=True)
        if hi <= lo:
            raise ConfigError(f"{where}.sweep_hz", f"upper limit {hi:g} must exceed lower limit {lo:g}")
        sweep = (float(lo), float(hi))
    n = data.get("sweep_points", 400)
    if isinstance(n, bool) or not isinstance(n, int) or n < 10:
        raise ConfigError(f"{where}.sweep_points", f"must be an integer >= 10, got {n!r}")
    margin = as_float(data.get("resonance_margin", 0.2), f"{where}.resonance_margin", positive=True)
    points = {"centre of mass": np.zeros(3)}
    raw = data.get("points") or {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}.points", "must be a mapping of name: [x, y, z]")
    for name, value in raw.items():
        points[str(name)] = as_vector(value, f"{where}.points.{name}")
    return Stage1Settings(sweep, n, margin, points)


@dataclass(frozen=True)
class Stage1Result:
    """Everything stage 1 computes for a machine."""

    machine: Machine
    settings: Stage1Settings
    modal: ModalResult
    damping_ratios: np.ndarray     # (6,) modal damping ratios [-]
    harmonics: list[Harmonic]      # exact steady state
    modal_harmonics: list[Harmonic]  # [TLIVS]'s modal-decoupled approximation
    motion: DeckMotion

    def modal_json(self) -> dict:
        """The binding ``screenlab modal --json`` object, plus extras."""
        m = self.modal
        excitation = [h.frequency_hz for h in self.harmonics]
        out = {
            "natural_frequencies_hz": [float(f) for f in m.natural_frequencies_hz],
            "mode_shapes": [[float(v) for v in row] for row in m.mode_shapes],
            "dominant_dof": list(m.dominant_dof),
            "energy_share": [[float(v) for v in row] for row in m.energy_share],
            "damping_ratio": [None if not np.isfinite(z) else float(z) for z in self.damping_ratios],
            "excitation_hz": excitation,
            "resonance_warnings": [
                {"excitation_hz": r.exciter_hz, "mode": r.mode, "natural_hz": r.natural_hz, "ratio": r.ratio}
                for r in resonance_warnings(m.natural_frequencies_hz, excitation, self.settings.resonance_margin)],
        }
        if excitation:
            n, lo, hi = safe_band(m.natural_frequencies_hz, excitation[0], self.settings.resonance_margin)
            out["safe_band"] = {"above_mode": n, "low_hz": lo, "high_hz": None if np.isinf(hi) else hi,
                                "margin": self.settings.resonance_margin}
        return out

    def response_json(self) -> dict:
        """The binding ``screenlab response --json`` object, plus the modal approximation."""
        diff = compare_methods(self.machine) if self.harmonics else None
        return {
            "harmonics": [h.as_dict() for h in self.harmonics],
            "modal_approximation": {
                "harmonics": [h.as_dict() for h in self.modal_harmonics],
                "max_abs_difference": None if diff is None else [float(v) for v in diff.max_abs_difference],
                "max_rel_difference": None if diff is None else [float(v) for v in diff.max_rel_difference],
            },
        }

    def point_paths(self, samples: int = 400) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Times over one common period and each configured point's displacement (n, 3) [m]."""
        period = self.motion.period
        t = np.linspace(0.0, period if np.isfinite(period) else 1.0, samples)
        return t, {name: self.motion.point_displacement(p[None, :], t)[:, 0, :]
                   for name, p in self.settings.points.items()}


def run_stage1(config: dict) -> Stage1Result:
    """Stage 1 of a study given as a parsed YAML mapping."""
    machine = parse_machine(config)
    settings = parse_stage1(config.get("stage1"))
    modal = modes(machine)
    zeta = modal_damping_ratios(modal, matrices(machine).damping)
    try:
        exact = steady_state(machine, "exact")
    except np.linalg.LinAlgError:
        raise ConfigError("exciters", "an excitation frequency coincides with an undamped natural "
                          "frequency: the steady state is unbounded (add damping or move the frequency)") from None
    approx = steady_state(machine, "modal")
    return Stage1Result(machine, settings, modal, zeta, exact, approx, DeckMotion.from_response(exact))


def default_sweep_band(result: Stage1Result) -> tuple[float, float]:
    """A band covering every mode and 1.5x the highest excitation frequency [Hz]."""
    top = max([f for f in result.modal.natural_frequencies_hz] + [h.frequency_hz for h in result.harmonics])
    return 0.0, 1.5 * top


def write_stage1(result: Stage1Result, folder: str | Path) -> list[Path]:
    """Write stage 1's JSON, CSV and PNG files into ``folder``; returns the paths."""
    from pipeline import output, report

    folder = Path(folder)
    written = [output.write_json(folder / "modal.json", result.modal_json()),
               output.write_json(folder / "response.json", result.response_json())]
    if result.machine.exciters:
        lo, hi = result.settings.sweep_hz or default_sweep_band(result)
        sweep = amplitude_frequency(result.machine, max(lo, 1e-3), hi, result.settings.sweep_points)
        written.append(output.write_csv(folder / "sweep.csv", report.sweep_frame(sweep)))
        written.append(output.save_figure(folder / "sweep.png", report.sweep_figure(sweep)))
        t, paths = result.point_paths()
        written.append(output.write_csv(folder / "trajectory.csv", report.trajectory_frame(t, paths)))
        written.append(output.save_figure(folder / "trajectory.png", report.trajectory_figure(paths)))
    return written


def load_and_run_stage1(path: str | Path) -> Stage1Result:
    """Read a study file and run stage 1."""
    return run_stage1(load_yaml(path))


__all__ = ["DOF_NAMES", "Stage1Settings", "Stage1Result", "parse_stage1", "run_stage1", "write_stage1",
           "load_and_run_stage1", "parse_stage2", "run_dem", "run_study", "build_scenario", "run_motion"]


# =============================================================================== stage 2
# (study keys: see STAGE2_DOC below, appended to the module docstring)

STAGE2_DOC = """
Stage 2 (DEM) keys of a study
-----------------------------
::

    dem:                            # as a DEM scenario's dem: (pipeline/scenario.py), plus
      duration: 1.5                 # simulated time of every run [s]
      rayleigh_fraction: 0.15       # or time_step [s]
      output_interval: 0.02         # frames in particles.parquet [s]
      check_interval: 0.001         # accounting checks (event time resolution) [s], default 1 ms
      checkpoint_interval: 0.25     # simulated time between checkpoints [s], default duration/4
      threads: 1                    # Taichi CPU threads per run (default 1: one run per core)
      until: {product_fraction: 0.9}  # optional: stop a run before duration, the longest it may
                                    # last (pipeline/stop_rule.py: share of the product off the
                                    # top deck; steady state of a continuous feed; empty deck)
      drive_start: 2.0              # optional [s]: the deck stands still until then, so that the
      drive_ramp: 0.1               # charge lands and comes to rest first, and every run of a seed
                                    # starts its drive from the same bed (the runs share one
                                    # neighbour grid, so they are bit for bit alike until then);
                                    # the motion grows to full amplitude over drive_ramp [s]
                                    # (default 0.1 s with a drive_start; pipeline.motion)
    report:                         # optional: the separation stage 3 measures
      product: ginseng              # species that should ride over the deck (eta is its recovery)
      fines: ccf                    # species that should pass the apertures
      eta_at: 5.0                   # [s] also tabulate eta at this time
      compare: [product_recovery_at [-], T50 [s]]   # measures tested against the still deck
                                    # (one family for Holm's correction; default: the standard set)
                                    # (default product/fines: ginseng and ccf when the feed has them)
    materials_file: materials/ginseng_ccf.yaml   # relative to the study file; or inline
                                                 # materials: and interactions: (scenario style)
    deck:                           # scenario-style deck (pipeline/scenario.py), no motion:, plus
      centre_of_mass: [0, 0, -0.069]  # where the body's centre of mass (stage 1's origin, the
                                    # rotation centre) sits in the deck frame [m]; the deck frame's
                                    # origin is the centre of the inclined top plate's upper surface
      bed_height: 0.1               # stage-3 bed layer height above the deck [m]
      periodic_width: true          # optional: a strip periodic across x in [-W/2, W/2) (no
                                    # side_walls; feed box within it); runs whose motion has ry
                                    # or rz are refused before anything runs
    feed:                           # initial charge in a feed box (the mixture falls by gravity)
      box_min: [-0.14, -0.37, 0.10] # deck frame [m]
      box_max: [0.14, -0.17, 0.30]
      seed: 1                       # numpy default_rng seed of sizes and positions
      velocity: [0, 0, 0]           # [m/s]
      rate: 0.5                     # optional feed rate [kg/s]: batches of rate x interval of
      interval: 0.05                #   mass every interval [s] (default: all at t = 0)
      species:
        - {name: ginseng, material: ginseng, count: 60,    # or mass: [kg]
           length: {mean: 0.05, std: 0.007, min: 0.036, max: 0.064},   # normal, truncated [m]
           shape: {kind: root, head_radius: 0.009, tip_radius: 0.003},  # at the mean length
           classes: 5}              # size classes of the length distribution (one template each)
        - {name: ccf, material: ccf, count: 1500,           # single spheres:
           diameter: {mean: 0.003, std: 0.0002}}             #   diameter distribution [m]
        # shape kinds (pipeline/scenario.py templates): root (tapered multi-sphere clump, scaled
        # with its length) and fibre {diameter, segments, youngs_modulus, bond_damping, strength}
        # (bonded spheres of fixed diameter, of the class length)
    runs: [x, y, z, rx, ry, rz, coupled]   # default all seven
    seeds: [1, 2]                   # optional: repeat every run with these feed seeds
                                    # (run folders <dof>_s<seed>); default [feed.seed]
    adhesion: true                  # optional JKR cohesion between particles: the materials_file's
                                    # adhesion: list (or give such a list here); default none
    imposed:                        # optional what-if: single-DOF runs of these DOFs get this
      x: {amplitude: 1.5e-4, phase_rad: 0}   # harmonic [m | rad] instead of stage 1's, at stage 1's
                                    # dominant frequency unless frequency_hz is given
    imposed: matched                # or: beside every single-DOF run a what-if run <dof>_matched,
                                    # that DOF alone at stage 1's dominant frequency with the peak
                                    # acceleration of the coupled motion at the deck centre
                                    # (translations) or at the deck's outer corners (rotations)

Each run drives the deck with stage 1's exact steady state of that DOF alone (amplitude and
phase as computed, ``DeckMotion.only(dof)``), or the full coupled motion, about
``deck.centre_of_mass``; run.json ``drive`` says which (stage 1, still, imposed).
"""

__doc__ += STAGE2_DOC

RUN_NAMES = DOF_NAMES + ("coupled",)
# a study's dem: keys beyond a scenario's (pipeline.scenario.parse_dem); ``until`` (a stop rule,
# a mapping {product_fraction, window, tolerance}) is read by run_dem
_DEM_EXTRA = {"check_interval", "checkpoint_interval", "threads", "until", "drive_start", "drive_ramp"}


SHAPE_KINDS = ("root", "fibre")


@dataclass(frozen=True)
class Species:
    """One feed species. Spheres: ``d_*`` is the diameter distribution [m]. Shaped species
    (``shape`` = {kind: root | fibre, ...}): ``d_*`` is the LENGTH distribution [m], discretised
    into ``classes`` equal-width size classes, one body template each (see `class_templates`)."""

    name: str
    material: str
    count: int | None
    mass: float | None            # [kg] total, instead of count
    d_mean: float                 # [m] diameter (spheres) or length (shaped)
    d_std: float                  # [m]
    d_min: float                  # [m]
    d_max: float                  # [m]
    shape: dict | None = None     # template keys of pipeline/scenario.py at the mean length
    classes: int = 1


@dataclass(frozen=True)
class Feed:
    box_min: np.ndarray
    box_max: np.ndarray
    seed: int
    velocity: np.ndarray
    species: tuple
    rate: float | None = None     # [kg/s]; None: everything is an initial charge at t = 0
    interval: float = 0.05        # [s] between feed batches when ``rate`` is given


@dataclass(frozen=True)
class Stage2Spec:
    """The DEM part of a study, validated."""

    dem: dict                     # the scenario dem: mapping (without the stage-2 extras)
    check_interval: float         # [s]
    checkpoint_interval: float    # [s]
    threads: int
    materials: dict               # scenario materials: mapping
    interactions: list            # scenario interactions: list
    deck: dict                    # scenario deck: mapping without centre_of_mass / bed_height
    centre_of_mass: np.ndarray    # (3,) [m] deck frame
    bed_height: float
    feed: Feed
    runs: tuple
    seeds: tuple
    imposed: dict = field(default_factory=dict)   # DOF -> {amplitude, phase_rad, frequency_hz}
    until: StopRule = field(default_factory=StopRule)   # when a run may stop before dem.duration
    product: str = "ginseng"      # report.product: the species eta is the recovery of
    fines: str = "ccf"            # report.fines: the species that should pass the apertures
    eta_at: float | None = None   # report.eta_at [s]
    matched: bool = False         # imposed: matched -- add the matched-intensity what-if runs
    compare: tuple | None = None  # report.compare: measures of the differences table (None: default)
    drive_start: float = 0.0      # [s] dem.drive_start: every run's deck is still until then
    drive_ramp: float = 0.0       # [s] dem.drive_ramp: envelope to full amplitude after drive_start


def parse_report(data, species_names, key: str = "report") -> tuple[str, str, float | None, tuple | None]:
    """``report:`` {product, fines, eta_at, compare} -> (product, fines, eta_at, compare); the
    species must be feed species. Without the keys: ``ginseng`` and ``ccf`` when the feed has
    them; ``compare`` (the measures of the differences table, one family for Holm's correction)
    None = the report's default set."""
    from pipeline.config import REPORT_KEYS
    from pipeline.metrics import COMPARABLE

    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(key, "must be a mapping with product, fines, eta_at and compare")
    check_keys(data, REPORT_KEYS, key)
    names = list(species_names)
    roles = []
    for role, default in (("product", PRODUCT), ("fines", FINES)):
        name = data.get(role, default if default in names else None)
        if name is None:
            raise ConfigError(f"{key}.{role}", f"missing: name the {role} species, one of {', '.join(names)}")
        if name not in names:
            raise ConfigError(f"{key}.{role}", f"{name!r} is not a feed species; the feed has {', '.join(names)}")
        roles.append(str(name))
    if roles[0] == roles[1]:
        raise ConfigError(f"{key}.fines", f"must differ from the product ({roles[0]!r})")
    eta_at = data.get("eta_at")
    eta_at = None if eta_at is None else as_float(eta_at, f"{key}.eta_at", positive=True)
    compare = data.get("compare")
    if compare is not None:
        if not isinstance(compare, list) or not compare:
            raise ConfigError(f"{key}.compare", "must be a non-empty list of efficiency-table columns")
        for i, col in enumerate(compare):
            if col not in COMPARABLE:
                raise ConfigError(f"{key}.compare[{i}]", f"unknown measure {col!r}; use any of {', '.join(COMPARABLE)}")
        compare = tuple(compare)
    return roles[0], roles[1], eta_at, compare


def _parse_imposed(data) -> dict:
    """``imposed:`` {dof: {amplitude [m | rad], phase_rad, frequency_hz}} -> dict (see STAGE2_DOC)."""
    from pipeline.config import as_dof

    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("imposed", "must be a mapping of DOF -> {amplitude, phase_rad, frequency_hz}")
    out = {}
    for dof, item in data.items():
        key = f"imposed.{dof}"
        as_dof(dof, key)
        if not isinstance(item, dict):
            raise ConfigError(key, "must be a mapping {amplitude, phase_rad, frequency_hz}")
        check_keys(item, {"amplitude", "phase_rad", "frequency_hz"}, key)
        f = item.get("frequency_hz")
        out[str(dof)] = {"amplitude": as_float(require(item, "amplitude", key), f"{key}.amplitude", positive=True),
                         "phase_rad": as_float(item.get("phase_rad", 0.0), f"{key}.phase_rad"),
                         "frequency_hz": None if f is None else as_float(f, f"{key}.frequency_hz", positive=True)}
    return out


def _int(value, key, minimum=None):
    if isinstance(value, bool) or not isinstance(value, int) or (minimum is not None and value < minimum):
        raise ConfigError(key, f"must be an integer{'' if minimum is None else f' >= {minimum}'}, got {value!r}")
    return value


def _distribution(d, key):
    """{mean, std, min, max} (or a number) -> (mean, std, min, max) [m]; truncated normal."""
    if isinstance(d, (int, float)) and not isinstance(d, bool):
        d = {"mean": d, "std": 0.0}
    if not isinstance(d, dict):
        raise ConfigError(key, "must be a number or {mean, std, min, max}")
    check_keys(d, {"mean", "std", "min", "max"}, key)
    mean = as_float(require(d, "mean", key), f"{key}.mean", positive=True)
    std = as_float(d.get("std", 0.0), f"{key}.std", nonnegative=True)
    lo = as_float(d.get("min", max(mean - 3 * std, 0.5 * mean)), f"{key}.min", positive=True)
    hi = as_float(d.get("max", mean + 3 * std), f"{key}.max", positive=True)
    if not lo <= mean <= hi:
        raise ConfigError(key, f"need min <= mean <= max, got {lo:g}, {mean:g}, {hi:g}")
    return mean, std, lo, hi


def _parse_species(item, key, materials) -> Species:
    if not isinstance(item, dict):
        raise ConfigError(key, "must be a mapping {name, material, diameter | length + shape, count | mass}")
    check_keys(item, {"name", "material", "diameter", "length", "shape", "classes", "count", "mass"}, key)
    name = str(require(item, "name", key))
    mat = str(require(item, "material", key))
    if mat not in materials:
        raise ConfigError(f"{key}.material", f"unknown material {mat!r}; defined: {', '.join(materials)}")
    has_n, has_m = item.get("count") is not None, item.get("mass") is not None
    if has_n == has_m:
        raise ConfigError(f"{key}.count", "give exactly one of count or mass")
    count = _int(item["count"], f"{key}.count", 1) if has_n else None
    mass = as_float(item["mass"], f"{key}.mass", positive=True) if has_m else None
    shape = item.get("shape")
    if shape is None:
        for k in ("length", "classes"):
            if k in item:
                raise ConfigError(f"{key}.{k}", "only for a shaped species (give shape: {kind: root | fibre})")
        dist = _distribution(require(item, "diameter", key), f"{key}.diameter")
        return Species(name, mat, count, mass, *dist)
    if not isinstance(shape, dict) or shape.get("kind") not in SHAPE_KINDS:
        raise ConfigError(f"{key}.shape", f"must be a mapping with kind: {' | '.join(SHAPE_KINDS)}")
    if "length" in shape:
        raise ConfigError(f"{key}.shape.length", "give the length distribution as the species' length:")
    if "diameter" in item:
        raise ConfigError(f"{key}.diameter", "a shaped species takes length: (its size distribution), not diameter")
    dist = _distribution(require(item, "length", key), f"{key}.length")
    classes = _int(item.get("classes", 5), f"{key}.classes", 1)
    sp = Species(name, mat, count, mass, *dist, shape=dict(shape), classes=classes)
    class_templates(sp, materials, key)   # every class must be a valid template
    return sp


def class_lengths(sp: Species) -> np.ndarray:
    """(classes,) representative lengths [m]: the centres of equal-width bins over [min, max]."""
    edges = np.linspace(sp.d_min, sp.d_max, sp.classes + 1)
    return 0.5 * (edges[1:] + edges[:-1]) if sp.classes > 1 else np.array([sp.d_mean])


def class_templates(sp: Species, materials: dict, key: str = "feed.species") -> dict:
    """Body templates (pipeline/scenario.py ``BodyTemplate``) of a shaped species, one per size
    class, named ``<species>#<k>``. A root is scaled geometrically with its length (the shape's
    head_radius / tip_radius are those of a root of the MEAN length); a fibre keeps its diameter
    and segment count and takes the class length."""
    from pipeline.scenario import parse_materials, parse_templates

    mats = parse_materials(materials)
    out = {}
    for k, length in enumerate(class_lengths(sp)):
        t = dict(sp.shape, material=sp.material, length=float(length))
        if t["kind"] == "root":
            scale = length / sp.d_mean
            for r in ("head_radius", "tip_radius"):
                if r in t:
                    t[r] = as_float(t[r], f"{key}.shape.{r}", positive=True) * scale
        try:
            out.update(parse_templates({f"{sp.name}#{k}": t}, mats))
        except ConfigError as e:
            raise ConfigError(f"{key}.shape", f"class {k} (length {length:g} m): {e}") from None
    return out


def parse_stage2(config: dict, base: str | Path = ".") -> Stage2Spec:
    """Validate the DEM keys of a study (see the module docstring); ConfigError on bad input."""
    from pipeline.config import check_study_keys, parse_exciters
    from pipeline.scenario import merge_adhesion, parse_deck, parse_dem, parse_interactions, parse_materials

    check_study_keys(config)
    base = Path(base)
    dem = require(config, "dem", "")
    if not isinstance(dem, dict):
        raise ConfigError("dem", "must be a mapping")
    dem = dict(dem)
    extras = {k: dem.pop(k) for k in list(dem) if k in _DEM_EXTRA}
    if extras.get("until") is not None and not isinstance(extras["until"], dict):
        raise ConfigError("dem.until", "must be a mapping {product_fraction, window, tolerance}")
    settings = parse_dem(dem)
    check = as_float(extras.get("check_interval", 1e-3), "dem.check_interval", positive=True)
    ckpt = as_float(extras.get("checkpoint_interval", settings.duration / 4), "dem.checkpoint_interval",
                    positive=True)
    threads = _int(extras.get("threads", 1), "dem.threads", 1)
    drive_start = as_float(extras.get("drive_start", 0.0), "dem.drive_start", nonnegative=True)
    drive_ramp = as_float(extras.get("drive_ramp", 0.1 if drive_start > 0 else 0.0), "dem.drive_ramp",
                          nonnegative=True)
    try:   # the rule of DeckMotion.starting, checked before any run
        DeckMotion.still().starting(drive_start, drive_ramp)
    except ValueError as err:
        raise ConfigError("dem.drive_ramp", str(err)) from None
    if drive_start + drive_ramp >= settings.duration:
        raise ConfigError("dem.drive_start", f"the drive would reach full amplitude at "
                          f"{drive_start + drive_ramp:g} s, not before dem.duration {settings.duration:g} s")
    if check > settings.output_interval:
        raise ConfigError("dem.check_interval", f"{check:g} s exceeds output_interval {settings.output_interval:g} s")
    if config.get("materials_file") is not None:
        if config.get("materials") is not None:
            raise ConfigError("materials_file", "give materials_file or inline materials, not both")
        path = base / str(config["materials_file"])
        mdata = load_yaml(path)
        check_keys(mdata, {"materials", "interactions", "adhesion"}, str(path))
        materials, interactions = mdata.get("materials"), mdata.get("interactions") or []
        listed = mdata.get("adhesion")
    else:
        materials, interactions = require(config, "materials", ""), config.get("interactions") or []
        listed = None
    # adhesion (JKR cohesion between particles) is an option: `adhesion: true` applies the
    # materials file's adhesion list, or give the list {materials: [a, b], surface_energy} here
    adhesion = config.get("adhesion")
    if adhesion is True:
        if not listed:
            raise ConfigError("adhesion", "true needs an adhesion: list in the materials_file")
        adhesion = listed
    elif adhesion is False:
        adhesion = None
    interactions = merge_adhesion(interactions, adhesion, "adhesion")
    mats = parse_materials(materials)
    parse_interactions(interactions, mats)
    deck = require(config, "deck", "")
    if not isinstance(deck, dict):
        raise ConfigError("deck", "must be a mapping")
    deck = dict(deck)
    if "motion" in deck:
        raise ConfigError("deck.motion", "set by stage 1 for every run; do not give it in a study")
    com = as_vector(deck.pop("centre_of_mass", [0.0, 0.0, 0.0]), "deck.centre_of_mass")
    bed = as_float(deck.pop("bed_height", 0.1), "deck.bed_height", positive=True)
    parsed = parse_deck(deck)
    if parsed.material not in mats:
        raise ConfigError("deck.material", f"unknown material {parsed.material!r}; defined: {', '.join(mats)}")
    matched = config.get("imposed") == "matched"
    imposed = {} if matched else _parse_imposed(config.get("imposed"))
    if parsed.periodic_width:
        _check_periodic_study(parsed, imposed, config)
    f = require(config, "feed", "")
    if not isinstance(f, dict):
        raise ConfigError("feed", "must be a mapping")
    check_keys(f, {"box_min", "box_max", "seed", "velocity", "species", "rate", "interval"}, "feed")
    bmin = as_vector(require(f, "box_min", "feed"), "feed.box_min")
    bmax = as_vector(require(f, "box_max", "feed"), "feed.box_max")
    if np.any(bmax <= bmin):
        raise ConfigError("feed.box_max", "must exceed box_min in x, y and z")
    check_feed_box(bmin, bmax, parsed)
    seed = _int(f.get("seed", 0), "feed.seed")
    vel = as_vector(f.get("velocity", [0.0, 0.0, 0.0]), "feed.velocity")
    raw = require(f, "species", "feed")
    if not isinstance(raw, list) or not raw:
        raise ConfigError("feed.species", "must be a non-empty list")
    species = tuple(_parse_species(s, f"feed.species[{i}]", materials) for i, s in enumerate(raw))
    names = [s.name for s in species]
    if len(set(names)) != len(names):
        raise ConfigError("feed.species", "species names must be unique")
    rate = None if f.get("rate") is None else as_float(f["rate"], "feed.rate", positive=True)
    interval = as_float(f.get("interval", 0.05), "feed.interval", positive=True)
    if rate is not None and interval > settings.duration:
        raise ConfigError("feed.interval", f"{interval:g} s exceeds dem.duration {settings.duration:g} s")
    runs = config.get("runs", list(RUN_NAMES))
    if not isinstance(runs, list) or not runs:
        raise ConfigError("runs", f"must be a non-empty list of {', '.join(RUN_NAMES)}")
    for r in runs:
        if r not in RUN_NAMES:
            raise ConfigError("runs", f"unknown run {r!r}; use any of {', '.join(RUN_NAMES)}")
        if runs.count(r) > 1:
            raise ConfigError("runs", f"lists {r!r} twice")
    seeds = config.get("seeds", [seed])
    if not isinstance(seeds, list) or not seeds:
        raise ConfigError("seeds", "must be a non-empty list of integers")
    seeds = tuple(_int(s, "seeds") for s in seeds)
    until = parse_until(extras.get("until"), continuous=rate is not None)
    if not parse_exciters(config.get("exciters")) and not set(runs) <= set(imposed):
        raise ConfigError("exciters", "missing: the DEM runs need a deck driven by stage 1's exciters "
                          "(or an imposed: harmonic for every run)")
    product, fines, eta_at, compare = parse_report(config.get("report"), names)
    if eta_at is not None and eta_at > settings.duration:
        raise ConfigError("report.eta_at", f"{eta_at:g} s is after dem.duration {settings.duration:g} s")
    return Stage2Spec(dem, check, ckpt, threads, materials, interactions, deck, com, bed,
                      Feed(bmin, bmax, seed, vel, species, rate, interval), tuple(runs), seeds,
                      imposed, until, product, fines, eta_at, matched, compare,
                      drive_start=drive_start, drive_ramp=drive_ramp)


MATCHED = "_matched"   # suffix of a matched-intensity what-if run: "<dof>_matched"


def run_dof(run: str) -> str:
    """The DOF (or 'coupled') a run drives: its name without the what-if suffix."""
    return run[:-len(MATCHED)] if run.endswith(MATCHED) else run


def check_feed_box(box_min: np.ndarray, box_max: np.ndarray, deck) -> None:
    """Refuse a feed box (deck frame [m]) that lies beside the top deck (no overlap with its
    extent across, x, or along, y) or entirely below its upper surface (the deck's profile,
    `deck_meta`, bent ends included): nothing fed there would reach the deck."""
    half = 0.5 * deck.width
    if box_max[0] <= -half or box_min[0] >= half:
        raise ConfigError("feed.box_min", f"the feed box (x from {box_min[0]:g} to {box_max[0]:g} m) lies "
                          f"beside the deck (x from {-half:g} to {half:g} m)")
    prof = np.array(deck_meta(deck, 0.1)["profile"], float)   # (k, 2) [y, z] of the upper surface
    lo, hi = max(box_min[1], prof[0, 0]), min(box_max[1], prof[-1, 0])
    if hi <= lo:
        raise ConfigError("feed.box_min", f"the feed box (y from {box_min[1]:g} to {box_max[1]:g} m) lies "
                          f"beyond the deck's ends (y from {prof[0, 0]:g} to {prof[-1, 0]:g} m)")
    ys = np.r_[lo, hi, prof[(prof[:, 0] > lo) & (prof[:, 0] < hi), 0]]
    lowest = float(np.interp(ys, prof[:, 0], prof[:, 1]).min())   # the surface is piecewise linear
    if box_max[2] <= lowest:
        raise ConfigError("feed.box_max", f"the feed box lies entirely below the deck: its top z = "
                          f"{box_max[2]:g} m, the deck surface over it z >= {lowest:g} m")

def _check_periodic_study(deck, imposed: dict, config: dict) -> None:
    """A periodic deck width: no ry/rz what-if (`pipeline.scenario.periodic_motion`), and the
    feed box within the period [-W/2, W/2] across x (particles placed whole inside it then
    overlap no image)."""
    from pipeline.scenario import PERIODIC_BREAKING

    for dof in PERIODIC_BREAKING:
        if dof in imposed:
            raise ConfigError(f"imposed.{dof}", f"DOF {dof} breaks the periodic width "
                              f"(deck.periodic_width): the deck's "
                              f"{'height' if dof == 'ry' else 'in-plane velocity'} would vary "
                              "across x; a periodic deck allows x, y, z and rx only")
    f = config.get("feed") or {}
    half = 0.5 * deck.width
    for key in ("box_min", "box_max"):
        x = as_vector(require(f, key, "feed"), f"feed.{key}")[0]
        if not -half - 1e-12 <= x <= half + 1e-12:
            raise ConfigError(f"feed.{key}", f"x = {x:g} m lies outside the periodic width "
                              f"[{-half:g}, {half:g}] m (deck.periodic_width)")


def select_runs(spec: Stage2Spec, selection: str | None) -> tuple:
    """The runs named in ``--runs a,b``, exactly; by default the study's ``runs`` plus, with
    ``imposed: matched``, the what-if twin ``<dof>_matched`` of each of its single-DOF runs (on a
    periodic deck width not of ry and rz, whose motion would break the periodicity)."""
    from pipeline.scenario import PERIODIC_BREAKING, parse_deck

    twins = DOF_NAMES
    if parse_deck(dict(spec.deck)).periodic_width:
        twins = tuple(d for d in DOF_NAMES if d not in PERIODIC_BREAKING)
    if not selection:
        twin_runs = tuple(r + MATCHED for r in spec.runs if r in twins) if spec.matched else ()
        return tuple(dict.fromkeys(spec.runs + twin_runs))
    out = tuple(dict.fromkeys(s.strip() for s in selection.split(",") if s.strip()))
    known = RUN_NAMES + (tuple(d + MATCHED for d in twins) if spec.matched else ())
    for r in out:
        if r not in known:
            raise ConfigError("--runs", f"unknown run {r!r}; use any of {', '.join(known)}")
    return out


def matched_what_ifs(spec: Stage2Spec, stage1_motion: DeckMotion) -> dict:
    """``imposed`` entries of the matched-intensity what-ifs: each DOF alone, at stage 1's dominant
    frequency, with the coupled motion's peak acceleration at the deck centre (translations) or at
    the deck's outer corners (rotations; :func:`pipeline.motion.matched_amplitudes`)."""
    from pipeline.motion import matched_amplitudes
    from pipeline.scenario import parse_deck

    deck = deck_meta(parse_deck(dict(spec.deck)), spec.bed_height)
    ends = np.array([deck["profile"][0], deck["profile"][-1]])          # (2, [y, z]) deck frame
    corners = np.array([[sx * deck["width"] / 2, y, z] for sx in (-1, 1) for y, z in ends])
    coupled = replace(stage1_motion, centre=np.asarray(spec.centre_of_mass, float))
    amp = matched_amplitudes(coupled, np.zeros(3), corners)
    f = coupled.dominant_frequency_hz
    return {d + MATCHED: {"amplitude": amp[d], "phase_rad": 0.0, "frequency_hz": f} for d in DOF_NAMES}


def run_motion(stage1_motion: DeckMotion, run: str, centre, imposed: dict | None = None) -> DeckMotion:
    """The deck motion of one run: one DOF of stage 1's steady state, or all ('coupled'); a DOF
    in ``imposed`` (`Stage2Spec.imposed`) gets that harmonic instead (a what-if), at stage 1's
    dominant frequency unless it names one; a DOF stage 1 leaves still (`drive_label`) an exactly
    still deck."""
    from dataclasses import replace

    drive = drive_label(stage1_motion, run, imposed)
    if drive.startswith("imposed"):
        h = imposed[run]
        f = h["frequency_hz"]
        if f is None:
            f = stage1_motion.dominant_frequency_hz
        return DeckMotion.from_harmonics([{"dof": run_dof(run), "amplitude": h["amplitude"], "frequency_hz": f,
                                           "phase_rad": h["phase_rad"]}], centre)
    if drive.startswith("still"):
        m = DeckMotion.still()
    else:
        m = stage1_motion if run == "coupled" else stage1_motion.only(run)
    return replace(m, centre=np.asarray(centre, float))


def shared_grid_margin(spec: Stage2Spec, stage1_motion: DeckMotion) -> float | None:
    """With a ``drive_start``, the room [m] every run of the study leaves around the deck for
    its motion: the largest of the runs' translation amplitudes (what `pipeline.dem.Simulation`
    adds for its own motion). One neighbour grid for all runs makes their charges settle bit for
    bit alike before the drive starts. None without a drive_start (each run its own room)."""
    if spec.drive_start <= 0:
        return None
    names = RUN_NAMES + tuple(spec.imposed)
    return max(float(np.sum(np.abs(run_motion(stage1_motion, r, spec.centre_of_mass,
                                              spec.imposed).amplitude[:, :3]))) for r in names)


def check_periodic_runs(spec: Stage2Spec, stage1_motion: DeckMotion, runs) -> None:
    """On a periodic deck width, refuse (ConfigError naming the run and the DOF) any of ``runs``
    whose deck motion has ry or rz (`pipeline.scenario.periodic_motion`), before anything runs.
    Stage 1's numerical zeros (a DOF it leaves still) pass."""
    from pipeline.scenario import parse_deck, periodic_motion

    if not parse_deck(spec.deck).periodic_width:
        return
    for run in runs:
        periodic_motion(run_motion(stage1_motion, run, spec.centre_of_mass, spec.imposed), f"runs: {run}")


def drive_label(stage1_motion: DeckMotion, run: str, imposed: dict | None = None) -> str:
    """How a run's deck moves: 'stage 1', 'imposed' (what-if), 'imposed (matched)' (a
    matched-intensity what-if) or 'still (stage 1)' when stage 1 leaves the DOF still
    (amplitude below 1e-9 of the largest of its kind, translation or rotation)."""
    if imposed and run in imposed:
        return "imposed (matched)" if run.endswith(MATCHED) else "imposed"
    if run == "coupled":
        return "stage 1"
    amplitude = np.sum(stage1_motion.amplitude, axis=0)   # (6,) peak bound per DOF [m, rad]
    j = DOF_NAMES.index(run)
    kind = amplitude[:3] if j < 3 else amplitude[3:]
    return "still (stage 1)" if amplitude[j] <= 1e-9 * max(kind.max(), 1e-300) else "stage 1"


def motion_to_dict(m: DeckMotion) -> dict:
    """run.json ``motion``; ``start`` and ``ramp`` only for a drive that starts late or ramps up."""
    d = {"frequency_hz": m.frequency_hz.tolist(), "amplitude": m.amplitude.tolist(),
         "phase_rad": m.phase_rad.tolist(), "centre": m.centre.tolist(), "active": m.active.tolist()}
    if m.start > 0 or m.ramp > 0:
        d.update(start=m.start, ramp=m.ramp)
    return d


def motion_from_dict(d: dict) -> DeckMotion:
    return DeckMotion(np.array(d["frequency_hz"], float), np.array(d["amplitude"], float).reshape(-1, 6),
                      np.array(d["phase_rad"], float).reshape(-1, 6), np.array(d["centre"], float),
                      np.array(d["active"], bool), float(d.get("start", 0.0)), float(d.get("ramp", 0.0)))


@dataclass(frozen=True)
class FeedPlan:
    """Every particle one run feeds, in particle-id order (the order `pipeline.dem.Simulation`
    numbers them: batch 0's spheres, batch 0's bodies, then each later batch as inserted)."""

    species: np.ndarray           # (n,) species name
    material: tuple               # (n,) material name
    template: tuple               # (n,) body template name ("" for a free sphere)
    radius: np.ndarray            # (n,) sphere radius, or a body's bounding radius [m]
    mass: np.ndarray              # (n,) [kg]
    size: np.ndarray              # (n,) equivalent-sphere diameter [m]
    batch: np.ndarray             # (n,) feed batch (0 = at t = 0)
    time: np.ndarray              # (n,) feed time [s]
    position: np.ndarray          # (n, 3) [m], batch 0 only (later batches: placed when fed)
    orientation: np.ndarray       # (n, 4) (w, x, y, z), batch 0 only
    templates: dict               # name -> pipeline.scenario.BodyTemplate

    @property
    def batches(self) -> int:
        return int(self.batch.max()) + 1


def _truncated_normal(rng, mean, std, lo, hi, n):
    """n draws of a normal truncated to [lo, hi] (by rejection; [TLIVS]: normal size distribution)."""
    if std == 0:
        return np.full(n, mean)
    d = np.empty(0)
    while len(d) < n:
        draw = rng.normal(mean, std, 2 * n)
        d = np.r_[d, draw[(draw >= lo) & (draw <= hi)]]
    return d[:n]


def _draw_sizes(rng, s: Species, mass_of) -> np.ndarray:
    """Sizes [m] of species ``s``: ``s.count`` draws, or draws until their mass (``mass_of(size)``
    [kg]) reaches ``s.mass``."""
    if s.count is not None:
        return _truncated_normal(rng, s.d_mean, s.d_std, s.d_min, s.d_max, s.count)
    d, total = [], 0.0
    while total < s.mass:
        d.append(_truncated_normal(rng, s.d_mean, s.d_std, s.d_min, s.d_max, 1)[0])
        total += mass_of(d[-1])
    return np.array(d)


def place_in_box(shapes, lo, hi, rng, obstacles=None, key="feed"):
    """Random sequential addition in the box [lo, hi]: particle k is the member spheres
    ``shapes[k] = (offsets (m, 3) from its centre [m], radii (m,) [m])`` (one sphere: zero offset),
    already oriented; placed largest first where none of its spheres overlaps a sphere placed
    before or an obstacle sphere ((j, 3) centres, (j,) radii) and all lie inside the box.
    Returns the centres (n, 3) [m]."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = np.array([np.max(np.linalg.norm(o, axis=1) + r) for o, r in shapes])
    ob_p, ob_r = (np.zeros((0, 3)), np.zeros(0)) if obstacles is None else obstacles
    m_tot = sum(len(r) for _, r in shapes)
    all_p = np.vstack([ob_p, np.full((m_tot, 3), np.nan)])
    all_r = np.concatenate([ob_r] + [r for _, r in shapes])
    # cell grid of the largest sphere diameter: an overlap can only be with spheres in the 27
    # cells around a candidate sphere (the same decisions as a test against all spheres)
    h = 2.0 * float(all_r.max())
    grid: dict = {}
    for j, p in enumerate(ob_p):
        grid.setdefault(tuple(np.floor(p / h).astype(int)), []).append(j)
    first = len(ob_r) + np.concatenate([[0], np.cumsum([len(r) for _, r in shapes])[:-1]]).astype(int)
    pos = np.full((len(shapes), 3), np.nan)
    for n_done, k in enumerate(np.argsort(-size, kind="stable")):
        off, rad = shapes[k]
        low, high = lo - np.min(off - rad[:, None], axis=0), hi - np.max(off + rad[:, None], axis=0)
        if np.any(high < low):
            raise ConfigError(f"{key}.box_max", f"the feed box is thinner than a particle of {2 * size[k]:g} m")
        for _ in range(500):
            p = rng.uniform(low, high)
            cells = np.floor((p + off) / h).astype(int)
            clear = True
            for c, q, r in zip(cells, p + off, rad):
                near = [j for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                        for j in grid.get((c[0] + dx, c[1] + dy, c[2] + dz), ())]
                if near and np.any(np.sum((all_p[near] - q) ** 2, axis=1) < (all_r[near] + r) ** 2):
                    clear = False
                    break
            if clear:
                break
        else:
            raise ConfigError(key, f"could not place particle {n_done + 1} of {len(shapes)} in the feed "
                              "box without overlap: use a larger box, fewer particles or a lower feed rate")
        pos[k] = p
        for i, (c, q) in enumerate(zip(cells, p + off)):
            all_p[first[k] + i] = q
            grid.setdefault((c[0], c[1], c[2]), []).append(first[k] + i)
    return pos


def _shapes(plan_templates, templates, radius, quat):
    """place_in_box shapes of particles: member offsets rotated by their orientation."""
    from pipeline.templates import quaternion_to_rotation

    out = []
    for t, r, q in zip(templates, radius, quat):
        if t == "":
            out.append((np.zeros((1, 3)), np.array([r])))
        else:
            local, radii = plan_templates[t].local_spheres()
            out.append((local @ quaternion_to_rotation(q).T, radii))
    return out


def total_steps(duration: float, dt: float, out_every: int, check_every: int) -> int:
    """Steps of a run of ``duration`` [s] at step ``dt`` [s]: the whole number of output
    intervals (``out_every`` steps) nearest to it, one more if those end more than one accounting
    check (``check_every`` steps) before it, so that a capped run reaches ``report.eta_at``."""
    n = out_every * max(1, int(round(duration / (out_every * dt))))
    return n + out_every if n * dt < duration - check_every * dt else n


def feed_steps(batches: int, interval: float, dt: float, check_every: int) -> np.ndarray:
    """(batches,) the step at which each feed batch enters, every ``interval`` [s] at step ``dt``
    [s], rounded to the accounting-check grid (``check_every`` steps); batch 0 at step 0."""
    return check_every * np.round(np.arange(batches) * interval / (check_every * dt)).astype(int)


def plan_feed(feed: Feed, materials: dict, seed: int) -> FeedPlan:
    """What one run feeds: sizes from a truncated normal per species (a shaped species' lengths
    fall into its size classes), then either everything as an initial charge at t = 0 or, with
    ``feed.rate``, batches every ``feed.interval`` holding rate x interval of mass each (the
    particles in random order, so the species stay mixed). Batch 0 is placed here (random
    sequential addition in the feed box, random orientations); later batches when fed
    (`feed_batch`)."""
    from pipeline.scenario import random_quaternions

    rng = np.random.default_rng(seed)
    templates, cols = {}, {k: [] for k in ("species", "material", "template", "radius", "mass", "size")}
    for s in feed.species:
        rho = float(materials[s.material]["density"])
        if s.shape is None:
            d = _draw_sizes(rng, s, lambda x: rho * np.pi / 6.0 * x**3)
            unit = [("", 0.5 * x, rho * np.pi / 6.0 * x**3, x) for x in d]
        else:
            tpls = class_templates(s, materials)
            templates.update(tpls)
            edges = np.linspace(s.d_min, s.d_max, s.classes + 1)
            props = [(n, t.bounding_radius, t.mass, (6.0 * t.mass / (np.pi * rho)) ** (1.0 / 3.0))
                     for n, t in tpls.items()]

            def cls(length):
                return props[int(np.clip(np.searchsorted(edges, length, side="right") - 1, 0, s.classes - 1))]
            unit = [cls(x) for x in _draw_sizes(rng, s, lambda x: cls(x)[2])]
        for t, r, m, x in unit:
            cols["species"].append(s.name)
            cols["material"].append(s.material)
            cols["template"].append(t)
            cols["radius"].append(r)
            cols["mass"].append(m)
            cols["size"].append(x)
    n = len(cols["mass"])
    mass = np.array(cols["mass"], float)
    batch = np.zeros(n, np.int64)
    if feed.rate is not None:
        perm = rng.permutation(n)
        before = np.cumsum(mass[perm]) - mass[perm]
        batch[perm] = np.floor(before / (feed.rate * feed.interval) + 1e-9).astype(np.int64)
    is_body = np.array([t != "" for t in cols["template"]])
    order = np.lexsort((np.arange(n), is_body, batch))   # the Simulation's id order: batch, spheres first
    radius = np.array(cols["radius"], float)[order]
    batch = batch[order]
    pick = lambda k: np.array(cols[k])[order]   # noqa: E731
    tmpl = pick("template")
    first = batch == 0
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    bodies0 = first & (tmpl != "")
    quat[bodies0] = random_quaternions(rng, int(bodies0.sum()))
    pos = np.full((n, 3), np.nan)
    pos[first] = place_in_box(_shapes(templates, tmpl[first], radius[first], quat[first]),
                              feed.box_min, feed.box_max, rng)
    return FeedPlan(pick("species"), tuple(pick("material")), tuple(tmpl), radius,
                    mass[order], pick("size").astype(float), batch, batch * feed.interval, pos, quat, templates)


def species_models(feed: Feed) -> dict:
    """How each species is modelled, in words (run.json ``model``)."""
    out = {}
    for s in feed.species:
        if s.shape is None:
            out[s.name] = "single spheres, diameter normal {:g} +- {:g} m".format(s.d_mean, s.d_std)
        else:
            extra = {k: v for k, v in s.shape.items() if k != "kind"}
            out[s.name] = (f"{s.shape['kind']} bodies of multi-spheres, length normal {s.d_mean:g} +- "
                           f"{s.d_std:g} m in {s.classes} size classes, {extra}")
    if feed.rate is not None:
        out["feed"] = f"{feed.rate:g} kg/s in batches every {feed.interval:g} s"
    return out


def feed_info(plan: FeedPlan):
    """The binding particle_info table (pipeline/metrics.py) of a plan (pandas)."""
    import pandas as pd

    return pd.DataFrame({"id": np.arange(len(plan.mass), dtype=np.int64), "species": plan.species,
                         "mass": plan.mass, "size": plan.size, "feed_time": plan.time})


def build_scenario(spec: Stage2Spec, motion: DeckMotion | None, seed: int, plan: FeedPlan | None = None):
    """A `pipeline.scenario.Scenario` of one run (batch 0 of its feed), plus its particle_info
    table (pandas): every particle the run will feed."""
    from dataclasses import replace

    from pipeline.scenario import (BodyPlacement, Particles, Scenario, parse_deck, parse_dem,
                                   parse_interactions, parse_materials, periodic_motion)

    plan = plan_feed(spec.feed, spec.materials, seed) if plan is None else plan
    mats = parse_materials(spec.materials)
    inter = parse_interactions(spec.interactions, mats)
    deck = parse_deck(spec.deck)
    if deck.periodic_width:   # numerical zeros of ry, rz frozen; real ry, rz motion refused
        motion = periodic_motion(motion, "deck.motion")
    deck = replace(deck, motion=motion)
    tmpl = np.array(plan.template)
    sph = (plan.batch == 0) & (tmpl == "")
    bod = (plan.batch == 0) & (tmpl != "")
    n = int(sph.sum())
    particles = Particles(tuple(np.array(plan.material)[sph]), plan.radius[sph], plan.position[sph],
                          np.tile(spec.feed.velocity, (n, 1)), np.zeros((n, 3)), tuple(plan.species[sph]))
    bodies = tuple(BodyPlacement(t, p, q, np.asarray(spec.feed.velocity, float), np.zeros(3))
                   for t, p, q in zip(tmpl[bod], plan.position[bod], plan.orientation[bod]))
    sc = Scenario(parse_dem(spec.dem), mats, inter, deck, particles, "study", templates=plan.templates,
                  bodies=bodies)
    used = sorted(set(plan.material))
    for i, a in enumerate(used):
        for b in used[i:]:
            sc.interaction(a, b)
        sc.interaction(a, deck.material)
    return sc, feed_info(plan)


def feed_simulation(sc, plan: FeedPlan, feed: Feed, motion_margin: float | None = None):
    """The `pipeline.dem.Simulation` of a run's scenario, with room for the whole feed plan:
    its spheres, clumps and fibre bonds, the feed box as a region of the domain, every
    sphere's radius for the neighbour grids, and ``motion_margin`` [m] of room for the deck's
    motion (default: the scenario's own)."""
    from pipeline.dem import Simulation

    members = plan_members(plan)
    kinds = np.array(["sphere" if t == "" else plan.templates[t].kind for t in plan.template])
    radii = np.concatenate([[r] if t == "" else plan.templates[t].local_spheres()[1]
                            for t, r in zip(plan.template, plan.radius)])
    return Simulation(sc, capacity=int(members.sum()), body_capacity=int(np.sum(kinds != "sphere")),
                      bond_capacity=int(np.sum((members - 1)[kinds == "fibre"])),
                      regions=[feed.box_min, feed.box_max], radii=radii, motion_margin=motion_margin)


def plan_members(plan: FeedPlan) -> np.ndarray:
    """(n,) spheres of each particle of the feed plan (1 for a sphere, a body's member count)."""
    return np.array([1 if t == "" else len(plan.templates[t].local_spheres()[1]) for t in plan.template])


def feed_batch(sim, plan: FeedPlan, k: int, feed: Feed, seed: int) -> list:
    """Insert batch k (> 0) of ``plan`` into ``sim`` now: random sequential addition in the feed
    box around the spheres already there, random orientations (numpy default_rng([seed, k]):
    the same draws after a resume). Returns the ids, which are the plan's."""
    from pipeline.scenario import random_quaternions

    idx = np.flatnonzero(plan.batch == k)
    if len(idx) == 0:
        return []
    lo, hi = feed.box_min, feed.box_max
    obstacles = sim.obstacles(lo, hi, float(plan.radius[idx].max()))   # + periodic images
    rng = np.random.default_rng([seed, k])
    quat = random_quaternions(rng, len(idx))
    tmpl = [plan.template[j] for j in idx]
    pos = place_in_box(_shapes(plan.templates, tmpl, plan.radius[idx], quat), lo, hi, rng,
                       obstacles, "feed.rate")
    free = np.array([plan.template[j] == "" for j in idx])   # the plan puts them first
    ids = []
    if free.any():   # free spheres in one upload
        js = idx[free]
        ids += sim.insert_spheres(plan.species[js], [plan.material[j] for j in js], plan.radius[js],
                                  pos[free], np.tile(feed.velocity, (len(js), 1)))
    for i in np.flatnonzero(~free):
        ids.append(sim.add(plan.templates[plan.template[idx[i]]], pos[i], quat[i], feed.velocity))
    if ids != list(idx):
        raise RuntimeError(f"feed batch {k}: the simulation numbered the particles {ids[:3]}..., "
                           f"the plan {list(idx[:3])}...")
    return ids


def deck_meta(deck, bed_height: float) -> dict:
    """run.json ``deck`` of the top deck (pipeline/metrics.py): a bent deck as its profile;
    ``periodic_width`` true on a periodic width (stage 3 then marks lateral measures n/a)."""
    a = deck.inclination_rad
    hy, hz = 0.5 * deck.length * math.cos(a), 0.5 * deck.length * math.sin(a)
    prof = [[-hy, hz], [hy, -hz]]
    if deck.feed_length > 0:
        prof.insert(0, [-hy - deck.feed_length, hz])
    if deck.discharge_length > 0:
        prof.append([hy + deck.discharge_length, -hz])
    return {"length": deck.length + deck.feed_length + deck.discharge_length, "width": deck.width,
            "inclination_deg": deck.inclination_deg, "centre": [0.0, 0.0, 0.0], "bed_height": bed_height,
            "profile": prof, "periodic_width": bool(deck.periodic_width)}


class RunInterrupted(RuntimeError):
    """A run stopped on SIGINT/SIGTERM (or a test's stop time) after writing its checkpoint."""


CHECKPOINT = "checkpoint.npz"
STOP = "STOP"   # in the runs folder: a run was interrupted by a signal; queued runs do not start
SEGMENTS = ".frames"


def run_dem(folder, study: str, run: str, seed: int, motion: dict, threads: int | None = None,
            progress: bool = True, stop_after: float | None = None, drive: str = "stage 1",
            arch: str = "cpu", vtk: bool = False, grid_margin: float | None = None) -> dict:
    """One DEM run of a study into ``folder`` (an executor job; see pipeline/executor.py).

    Writes the run-folder format of pipeline/metrics.py: particles.parquet, particle_info.parquet,
    events.parquet, run.json, plus config.yaml and provenance.json. Continues from
    ``folder/checkpoint.npz`` when one of the same job exists (or from the previous checkpoint,
    ``checkpoint.prev.npz``, when the newest is damaged; when both are, the run starts afresh
    and says so on stderr: `pipeline.checkpoint.load_latest`). Checkpoints every
    ``dem.checkpoint_interval`` of simulated time and on SIGINT/SIGTERM.

    Parameters
    ----------
    study : path of the study YAML
    run : x, y, z, rx, ry, rz or coupled (names the DOF in run.json)
    seed : feed seed
    motion : `motion_to_dict` of the run's deck motion
    drive : how it moves, in words (`drive_label`; run.json ``drive``)
    arch : Taichi backend (cpu, gpu, cuda, vulkan; kernels.init_taichi)
    vtk : also write ``folder/vtk/particles_<frame>.vtk`` at every output frame (ParaView)
    stop_after : simulated time [s] after which to checkpoint and stop (tests of resuming)
    grid_margin : room [m] for the deck's motion in the neighbour grid's domain, shared by the
        runs of a study with a drive_start (`shared_grid_margin`); None: this run's own motion

    Returns
    -------
    dict: spheres, steps, time step, wall time (all sessions of this run added) and counts.
    """
    import hashlib
    import json
    import signal
    import sys
    import threading
    import time

    import pandas as pd

    from kernels import init_taichi
    from pipeline import checkpoint as CK
    from pipeline import output
    from pipeline.accounting import Detector, deck_pose, geometry_from_plates
    from pipeline.dem import PARQUET_COLUMNS, check_scenario, write_vtk
    from pipeline.executor import file_digest
    from pipeline.metrics import write_run_tables
    from pipeline.stop_rule import REST_COLUMNS, at_rest, bed_motion, left_times, stop_reason

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    stop_marker = folder.parent / STOP
    if stop_marker.exists():   # another run of this study was interrupted: do not start new ones
        raise RunInterrupted(f"run {run}: not started, the study was interrupted ({stop_marker})")
    study = Path(study)
    text = study.read_text()
    config = load_yaml(study)
    spec = parse_stage2(config, study.parent)
    m = motion_from_dict(motion)
    plan = plan_feed(spec.feed, spec.materials, seed)
    sc, info = build_scenario(spec, m, seed, plan)
    check_scenario(sc)
    ident = {"inputs": [file_digest(p) for p in study_inputs(study)], "run": run, "seed": seed,
             "motion": motion}
    if grid_margin is not None:
        ident["grid_margin"] = grid_margin
    key = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()
    init_taichi(arch=arch, threads=threads or spec.threads)
    sim = feed_simulation(sc, plan, spec.feed, grid_margin)
    n_spheres = int(plan_members(plan).sum())
    lo, hi = (np.array(v, float) for v in sim.domain)
    hi = hi + np.array([0.0, 0.0, 1.0])   # nothing is "thrown out" upwards
    det = Detector(geometry_from_plates(sim.plates, sc.deck, lo, hi), len(info))
    dt = sim.dt
    check_every = max(1, int(round(spec.check_interval / dt)))
    # feed batches start on the check grid; particle_info records the step they entered at
    feed_step = feed_steps(plan.batches, spec.feed.interval, dt, check_every)
    info["feed_time"] = feed_step[plan.batch] * dt
    out_every = check_every * max(1, int(round(sc.dem.output_interval / (check_every * dt))))
    ckpt_every = out_every * max(1, int(round(spec.checkpoint_interval / (out_every * dt))))
    n_total = total_steps(sc.dem.duration, dt, out_every, check_every)
    stop_step = None if stop_after is None else out_every * max(1, int(round(stop_after / (out_every * dt))))
    seg_dir = folder / SEGMENTS
    ck_path = folder / CHECKPOINT
    frames: list = []
    segments = 0
    wall_before = 0.0
    resumed_from = None
    latest = CK.load_latest(ck_path, required=("key", "segments", "wall_s"))
    for line in latest.notes:   # stale temporary files removed, damaged checkpoints passed over
        sys.stderr.write(f"  run {run}: {line}\n")
    if latest.data is not None and str(latest.data["key"]) == key:
        data = latest.data
        CK.restore_engine(sim, data)
        det.restore(data)
        segments = int(data["segments"])
        wall_before = float(data["wall_s"])
        resumed_from = sim.time
    else:   # none, another job's or unreadable: start afresh
        CK.discard(ck_path)
    if resumed_from is None:
        if seg_dir.exists():
            for p in seg_dir.glob("*.parquet"):
                p.unlink()
    else:
        for p in seg_dir.glob("*.parquet"):
            if int(p.stem.split("_")[1]) >= segments:
                p.unlink()   # written after the checkpoint: the resumed run writes them again
    seg_dir.mkdir(exist_ok=True)

    def particles_now():
        """Snapshot rows (one per particle: a clump's centre of mass, a fibre's mean) and each
        row's engine flag: 0 when any of its spheres was frozen (e.g. below the domain floor)."""
        snap = sim.snapshot()
        return snap, snap["alive"]

    def frame():
        if vtk:
            write_vtk(folder / "vtk" / f"particles_{sim.step_count // out_every:06d}.vtk", sim)
        snap, _ = particles_now()
        keep = ~det.gone[snap["id"]]
        return pd.DataFrame({c: snap[c][keep] for c in PARQUET_COLUMNS})

    def check():
        pose = deck_pose(sim.motion, sim.time)
        region = det.quiet_region()
        if region is not None and sim.nothing_to_report(pose, region):
            return   # no particle can have an event: the states need not be read
        snap, alive = particles_now()
        pos = np.column_stack([snap["x"], snap["y"], snap["z"]])
        gone = det.check(sim.time, snap["id"], pos, alive, pose)
        if len(gone):
            sim.remove(gone)

    def flush():
        nonlocal segments, frames
        if frames:
            output.write_parquet(seg_dir / f"part_{segments:05d}.parquet", pd.concat(frames, ignore_index=True))
            segments += 1
            frames = []

    t_wall = time.perf_counter()

    saved_at = {"step": sim.step_count if resumed_from is not None else -1}

    def save_checkpoint():
        if saved_at["step"] == sim.step_count:   # already saved at this step (the previous one is kept)
            return
        saved_at["step"] = sim.step_count
        flush()
        arrays = CK.engine_state(sim)
        arrays.update(det.state())
        arrays.update(key=np.array(key), segments=np.array(segments),
                      motion_before=np.array(motion_before),
                      wall_s=np.array(wall_before + time.perf_counter() - t_wall))
        if frame_before is not None:
            arrays.update({f"frame_before_{c}": frame_before[c].to_numpy() for c in REST_COLUMNS})
        CK.save(ck_path, arrays)

    stop = {"signal": None}
    stop_why = None   # the stop rule's reason (pipeline/stop_rule.py), None: runs to dem.duration
    still = m.is_still
    # the rest rule compares two successive frame intervals: the last frame and its motion
    motion_before, frame_before = math.inf, None
    if resumed_from is not None and "frame_before_id" in latest.data:
        motion_before = float(latest.data["motion_before"])
        frame_before = pd.DataFrame({c: latest.data[f"frame_before_{c}"] for c in REST_COLUMNS})
    old = {}
    if threading.current_thread() is threading.main_thread():
        def handler(signum, _frame):
            stop["signal"] = signum
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, handler)
    try:
        if resumed_from is None:
            check()
            frames.append(frame())
        last_print = time.perf_counter()
        start_step = sim.step_count
        next_batch = int(np.sum(feed_step <= sim.step_count))   # batch 0 is in the scenario
        species, mass, fed_at = (info[c].to_numpy() for c in ("species", "mass", "feed_time"))
        left_at = left_times(len(info), det.rows)   # when each particle left the top deck
        seen = len(det.rows)
        while sim.step_count < n_total:
            sim.advance(check_every)
            check()
            k = sim.step_count
            while next_batch < plan.batches and feed_step[next_batch] <= k:
                feed_batch(sim, plan, next_batch, spec.feed, seed)
                next_batch += 1
            if k % out_every == 0:
                frames.append(frame())
                left_times(len(info), det.rows[seen:], left_at)
                seen = len(det.rows)
                motion_now = bed_motion(frames[-1], frame_before, out_every * dt)
                stop_why = stop_reason(sim.time, spec.until, spec.product, species, mass, fed_at, left_at,
                                       np.arange(0, k + 1, out_every) * dt,
                                       resting=still and at_rest(motion_now, motion_before))
                motion_before, frame_before = motion_now, frames[-1][list(REST_COLUMNS)]
                if stop_why is not None:
                    break
            if k % ckpt_every == 0 and k < n_total:
                save_checkpoint()
            if stop["signal"] is not None or (stop_step is not None and k >= stop_step and k < n_total):
                save_checkpoint()
                if stop["signal"] is not None:
                    output.write_text(stop_marker, f"interrupted by signal {stop['signal']}\n")
                why = f"signal {stop['signal']}" if stop["signal"] is not None else "stop_after"
                raise RunInterrupted(f"run {run}: stopped ({why}) at t = {sim.time:.4g} s; checkpoint "
                                     f"{ck_path}; continue with --resume")
            now = time.perf_counter()
            if progress and (now - last_print > 10.0 or k == n_total):
                last_print = now
                frac = k / n_total
                rate = (k - start_step) / max(now - t_wall, 1e-9)
                eta = (n_total - k) / max(rate, 1e-9)
                sys.stderr.write(f"  run {run} (seed {seed}): {100 * frac:5.1f} %  t = {sim.time:.3f} of "
                                 f"{n_total * dt:.3f} s  elapsed {now - t_wall:.0f} s  eta {eta:.0f} s\n")
                sys.stderr.flush()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    flush()
    wall = wall_before + time.perf_counter() - t_wall
    parts = sorted(seg_dir.glob("part_*.parquet"))
    output.write_parquet(folder / "particles.parquet", pd.concat([pd.read_parquet(p) for p in parts],
                                                                 ignore_index=True))
    events = det.events()
    meta = {"dof": run_dof(run), "duration": sim.step_count * dt, "deck": deck_meta(sc.deck, spec.bed_height), "seed": seed,
            "max_duration_s": n_total * dt,
            "stop_reason": stop_why.reason if stop_why else f"dem.duration ({n_total * dt:g} s)",
            "measure_from_s": stop_why.measure_from if stop_why else None,
            "roles": {"product": spec.product, "fines": spec.fines},
            "time_step_s": dt, "rayleigh_step_s": sim.step_info.rayleigh,
            "steps_per_contact": sim.step_info.steps_per_contact, "check_interval_s": check_every * dt,
            "output_interval_s": out_every * dt, "steps": sim.step_count, "particles": len(info),
            "spheres": n_spheres, "wall_time_s": wall, "resumed_from_s": resumed_from, "motion": motion,
            "model": species_models(spec.feed), "feed_batches": plan.batches, "drive": drive}
    write_run_tables(folder, info, events, meta)
    output.write_text(folder / "config.yaml", text)
    output.write_json(folder / "provenance.json", {"config": str(study), "config_sha256": hashlib.sha256(
        text.encode()).hexdigest(), "run": run, "seed": seed, "time_step_s": dt, "wall_time_s": wall,
        "versions": output.versions()})
    for p in parts:
        p.unlink()
    seg_dir.rmdir()
    CK.discard(ck_path)
    counts = events.groupby(["event", "deck"]).size()
    return {"run": run, "seed": seed, "particles": len(info), "spheres": n_spheres,
            "steps": sim.step_count, "time_step_s": dt,
            "wall_time_s": wall, "events": {f"{e}[{d}]": int(c) for (e, d), c in counts.items()}}


def study_inputs(study: str | Path) -> tuple:
    """The files a DEM run of the study reads: the study and, if it names one, its
    ``materials_file`` (as `parse_stage2` finds it). Their contents key the run's completion
    marker and checkpoints (`pipeline.executor.Job`), so editing either reruns it on --resume."""
    study = Path(study).absolute()
    mf = load_yaml(study).get("materials_file")
    return (str(study),) + ((str(study.parent / str(mf)),) if mf is not None else ())


def resolve_study_files(study: dict, base: str | Path) -> dict:
    """A copy of ``study`` with a relative ``materials_file`` made absolute against ``base``
    (the study file's folder, where :func:`parse_stage2` looks for it), for a copy of the study
    written elsewhere (an optimisation's evaluation folder, `with_overrides`), from where the
    relative path would not resolve."""
    out = dict(study)
    mf = out.get("materials_file")
    if isinstance(mf, str) and not Path(mf).is_absolute():
        out["materials_file"] = str((Path(base) / mf).resolve())
    return out


def with_overrides(study: Path, overrides: list, out: Path) -> Path:
    """``--set KEY=VALUE``: a copy of the study with existing keys replaced (VALUE read as YAML,
    KEY a key path such as ``dem.duration`` or ``feed.species[1].count``), written to
    ``out/<study>.yaml`` (``materials_file`` made absolute); returns its path."""
    import yaml

    from pipeline import output
    from pipeline.config import parse_key_path, parse_yaml, set_key_path

    config = load_yaml(study)
    for item in overrides:
        key, sep, value = str(item).partition("=")
        if not sep or not key.strip():
            raise ConfigError("--set", f"must be KEY=VALUE, got {item!r}")
        tokens = parse_key_path(key.strip(), "--set")
        set_key_path(config, tokens, parse_yaml(f"v: {value}", "--set")["v"], f"--set {key.strip()}")
    config = resolve_study_files(config, study.parent)
    path = out / study.name
    text = f"# {study} with --set {' '.join(map(str, overrides))}\n" + yaml.safe_dump(config, sort_keys=False)
    output.write_text(path, text)
    return path.absolute()


def share_run(src: Path, dst: Path, run: str) -> Path:
    """Copy the finished run folder ``src`` to ``dst`` as the run ``run`` (run.json ``dof``,
    ``shared_with``): for runs whose deck motion and seed are the same (DOFs stage 1 leaves still)."""
    import json
    import shutil

    from pipeline import output

    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    meta = json.loads((dst / "run.json").read_text())
    meta.update(dof=run, shared_with=src.name)
    output.write_json(dst / "run.json", meta)
    return dst


def run_names(spec: Stage2Spec, runs) -> list[tuple[str, str, int]]:
    """(folder name, run, seed) of every DEM run: ``<run>`` or, with several seeds, ``<run>_s<seed>``."""
    if len(spec.seeds) == 1:
        return [(r, r, spec.seeds[0]) for r in runs]
    return [(f"{r}_s{s}", r, s) for r in runs for s in spec.seeds]


def run_study(study: str | Path, out: str | Path, runs: str | None = None, resume: bool = False,
              scheduler=None, threads: int | None = None, workers: int | None = None,
              figures: bool = True, seeds: str | None = None, log=print, arch: str = "cpu",
              vtk: bool = False, overrides: list | None = None) -> dict:
    """Stage 1 -> one DEM job per selected run (pipeline.executor) -> stage 3, into ``out``.

    ``out/stage1`` (modes, response, sweep, trajectory), ``out/runs/<name>`` (run folders),
    ``out/stage3`` (tables, figures, report.md/.html), ``out/provenance.json`` (config hash,
    versions, seeds, time step and wall time per run). Without ``resume`` every selected run
    starts afresh (old checkpoints and completion markers are removed); with it finished runs
    are kept and interrupted ones continue from their checkpoint.
    """
    import json
    import shutil
    import time
    from dataclasses import replace

    from pipeline import output, report
    from pipeline.executor import MARKER, Job, JobError, failed_runs, run_jobs

    study = Path(study).absolute()
    out = Path(out)
    t0 = time.perf_counter()
    if overrides:
        study = with_overrides(study, overrides, out)
    config = load_yaml(study)
    spec = parse_stage2(config, study.parent)   # bad DEM keys fail before stage 1 and Taichi
    selected = select_runs(spec, runs)
    from kernels import _ARCHS

    if arch not in _ARCHS:
        raise ConfigError("--arch", f"unknown Taichi backend {arch!r}; use one of {', '.join(_ARCHS)}")
    if seeds:
        try:
            spec = replace(spec, seeds=tuple(int(v) for v in seeds.split(",") if v.strip()))
        except ValueError:
            raise ConfigError("--seeds", f"must be comma-separated integers, got {seeds!r}") from None
    stage1 = run_stage1(config)
    from pipeline.dem import check_scenario

    if spec.matched:
        spec = replace(spec, imposed={**spec.imposed, **matched_what_ifs(spec, stage1.motion)})
    check_periodic_runs(spec, stage1.motion, selected)
    for seed in spec.seeds:   # feed placement and time-step checks before any DEM starts
        check_scenario(build_scenario(spec, run_motion(stage1.motion, "coupled", spec.centre_of_mass), seed)[0])
    write_stage1(stage1, out / "stage1")
    log(f"stage 1: {', '.join(f'{f:.2f}' for f in stage1.modal.natural_frequencies_hz)} Hz; "
        f"deck motion about the centre of mass at {spec.centre_of_mass.tolist()} m (deck frame)")
    drives = {r: drive_label(stage1.motion, r, spec.imposed) for _, r, _ in run_names(spec, selected)}
    for run in sorted(set(drives) - {"coupled"}, key=lambda r: (RUN_NAMES.index(run_dof(r)), r)):
        drive = drives[run]
        a = np.sum(stage1.motion.amplitude[:, DOF_NAMES.index(run_dof(run))])
        if drive.startswith("still"):
            log(f"stage 1: DOF {run} does not move (amplitude {a:.1e}): its run is the still-deck reference")
        elif drive.startswith("imposed"):
            h = spec.imposed[run]
            log(f"stage 2: run {run}: DOF {run_dof(run)} alone, the {drive} what-if harmonic of amplitude "
                f"{h['amplitude']:.4g} (stage 1: {a:.4g}) at {h['frequency_hz'] or stage1.motion.dominant_frequency_hz:.4g} Hz")
    (out / "runs" / STOP).unlink(missing_ok=True)
    grid_margin = shared_grid_margin(spec, stage1.motion)
    jobs, shared, first = [], {}, {}   # shared: run name -> (job it copies, run)
    inputs = study_inputs(study)
    for name, run, seed in run_names(spec, selected):
        folder = out / "runs" / name
        if not resume and folder.exists():
            shutil.rmtree(folder)
        m = run_motion(stage1.motion, run, spec.centre_of_mass, spec.imposed)
        if spec.drive_start > 0 and not m.is_still:
            m = m.starting(spec.drive_start, spec.drive_ramp)
        same = (seed, json.dumps(motion_to_dict(m), sort_keys=True))   # still DOFs: one run per seed
        if same in first:
            shared[name] = (first[same], run)
            continue
        first[same] = name
        kwargs = {"study": str(study), "run": run, "seed": seed, "motion": motion_to_dict(m), "threads": threads,
                  "drive": drives[run], "arch": arch, "vtk": vtk}
        if grid_margin is not None:   # (absent otherwise: the job keys of studies without stay as they were)
            kwargs["grid_margin"] = grid_margin
        jobs.append(Job(name, run_dem, folder, kwargs, inputs=inputs))
    t1 = time.perf_counter()
    results = run_jobs(jobs, workers=workers, scheduler=scheduler, raise_on_failure=False,
                       log=lambda s: log(f"stage 2: {s}"))
    t2 = time.perf_counter()
    failed = [r for r in results if r.status == "failed"]
    if failed and ((out / "runs" / STOP).exists() or len(failed) == len(results)):
        raise JobError(failed)   # interrupted, or nothing to report
    ok = {r.name for r in results if r.status != "failed"}
    run_folders = {j.name: j.folder for j in jobs if j.name in ok}
    for name, (src, run) in shared.items():
        if src in ok:
            log(f"stage 2: {name}: the same deck motion and seed as {src}: its run is shared, not repeated")
            run_folders[name] = share_run(out / "runs" / src, out / "runs" / name, run)
    run_folders = {name: run_folders[name] for name, _, _ in run_names(spec, selected) if name in run_folders}
    s3 = report.stage3(run_folders, out / "stage3", title=f"screenlab: {study.stem}", figures=figures,
                       eta_at=spec.eta_at, compare=spec.compare, failed=failed_runs(out / "runs"))
    t3 = time.perf_counter()
    per_run = {}
    for j, r in zip(jobs, results):
        res = r.result or {}
        per_run[j.name] = {"run": j.kwargs["run"], "seed": j.kwargs["seed"], "status": r.status,
                           "time_step_s": res.get("time_step_s"), "wall_time_s": res.get("wall_time_s"),
                           "particles": res.get("particles"), "spheres": res.get("spheres"),
                           "steps": res.get("steps")}
    for name, (src, run) in shared.items():
        per_run[name] = dict(per_run[src], run=run, status="shared", shared_with=src, wall_time_s=0.0)
    output.write_provenance(out, study, {"stages": ["stage1", "stage2", "stage3"], "runs": per_run,
                                         "seeds": list(spec.seeds), "scheduler": None if scheduler is None
                                         else str(scheduler),
                                         "wall_time_s": {"stage1": t1 - t0, "stage2": t2 - t1, "stage3": t3 - t2,
                                                         "total": t3 - t0}})
    log(f"stage 3: {out / 'stage3' / 'report.md'}; total {t3 - t0:.0f} s")
    if failed:   # the report lists them; the command still fails (exit 1)
        raise JobError(failed)
    return {"table": s3["table"], "comparison": s3["comparison"], "runs": per_run, "wall_s": t3 - t0,
            "marker": MARKER}
