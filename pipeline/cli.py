"""Command line: ``screenlab <command> ...`` (also ``python -m pipeline``).

Exit codes and what a failure prints:

* bad input (a :class:`~pipeline.config.ConfigError`, raised before anything runs): one line,
  ``screenlab: error: <key>: <reason>``; exit code 2;
* a failed job (a DEM run of ``screenlab run``, an evaluation of ``screenlab optimise``): one
  line per failed job naming it, its error and its ``FAILED.txt`` (the traceback, in the job's
  folder); exit code 1;
* any other error (a bug, or an input no check caught): one line naming the error and the file
  that keeps its traceback, ``FAILED.txt`` in the command's output folder (``screenlab run``:
  the study's output folder), or ``screenlab-error.txt`` in the current folder for commands
  without one; exit code 1.

``--traceback`` (any command) also prints the tracebacks on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import traceback
from pathlib import Path

import numpy as np

from pipeline import DOF_NAMES, __version__
from pipeline.config import ConfigError, as_vector
from pipeline.executor import FAILED, JobError


def _stage1(args):
    from pipeline.study import load_and_run_stage1

    return load_and_run_stage1(args.config)


def cmd_modal(args) -> int:
    result = _stage1(args)
    data = result.modal_json()
    if args.json:
        print(json.dumps(data))
        return 0
    print(f"{'mode':>4} {'f [Hz]':>10} {'dominant':>8} {'zeta [-]':>10}  mode shape [x y z rx ry rz] (max |.| = 1)")
    for i in range(6):
        zeta = data["damping_ratio"][i]
        shape = " ".join(f"{v:+.4f}" for v in data["mode_shapes"][i])
        print(f"{i + 1:>4} {data['natural_frequencies_hz'][i]:10.4f} {data['dominant_dof'][i]:>8} "
              f"{'-' if zeta is None else f'{zeta:.3e}':>10}  [{shape}]")
    print("kinetic-energy share per DOF [%]:")
    for i, row in enumerate(data["energy_share"]):
        print(f"{i + 1:>4} " + " ".join(f"{n}={100 * v:5.1f}" for n, v in zip(DOF_NAMES, row)))
    if "safe_band" in data:
        band = data["safe_band"]
        high = "inf" if band["high_hz"] is None else f"{band['high_hz']:.2f}"
        print(f"excitation {data['excitation_hz'][0]:.3f} Hz lies above mode {band['above_mode']}; "
              f"band with {100 * band['margin']:.0f} % margin to the neighbouring modes: {band['low_hz']:.2f}-{high} Hz")
    for w in data["resonance_warnings"]:
        print(f"WARNING: excitation {w['excitation_hz']:.3f} Hz is within "
              f"{100 * abs(w['ratio'] - 1):.1f} % of mode {w['mode']} ({w['natural_hz']:.3f} Hz)")
    return 0


def cmd_response(args) -> int:
    from pipeline.response import harmonics_table

    result = _stage1(args)
    if args.json:
        print(json.dumps(result.response_json()))
        return 0
    if not result.harmonics:
        print("no exciters: the steady state is rest")
        return 0
    print("exact steady state, q_j(t) = A_j cos(2 pi f t + phase_j):")
    print(harmonics_table(result.harmonics))
    print("\n[TLIVS] modal-decoupled approximation (Eqs. 44-56):")
    print(harmonics_table(result.modal_harmonics))
    rel = result.response_json()["modal_approximation"]["max_rel_difference"]
    print("largest relative difference per DOF: " + " ".join(f"{n}={100 * v:.3g}%" for n, v in zip(DOF_NAMES, rel)))
    return 0


def _out_folder(args, default_name: str) -> Path:
    return Path(args.out) if args.out else Path("out") / default_name


def cmd_sweep(args) -> int:
    from pipeline import output, report
    from pipeline.response import amplitude_frequency
    from pipeline.study import default_sweep_band

    result = _stage1(args)
    if not result.machine.exciters:
        raise ConfigError("exciters", "a sweep needs at least one exciter")
    lo, hi = result.settings.sweep_hz or default_sweep_band(result)
    if args.f_min is not None:
        lo = args.f_min
    if args.f_max is not None:
        hi = args.f_max
    if hi <= lo or lo < 0:
        raise ConfigError("--f-min/--f-max", f"need 0 <= f_min < f_max, got {lo:g}, {hi:g}")
    sweep = amplitude_frequency(result.machine, max(lo, 1e-3), hi, args.points or result.settings.sweep_points)
    folder = _out_folder(args, Path(args.config).stem)
    csv = output.write_csv(folder / "sweep.csv", report.sweep_frame(sweep))
    png = output.save_figure(folder / "sweep.png", report.sweep_figure(sweep, f"{Path(args.config).stem}: amplitude–frequency"))
    print(f"wrote {csv} and {png} ({len(sweep.frequency_hz)} frequencies)")
    return 0


def cmd_trajectory(args) -> int:
    from pipeline import output, report

    result = _stage1(args)
    t, paths = result.point_paths(args.samples)
    for i, value in enumerate(args.point or []):
        paths[f"point {i + 1}"] = result.motion.point_displacement(
            as_vector(list(value), "--point")[None, :], t)[:, 0, :]
    folder = _out_folder(args, Path(args.config).stem)
    csv = output.write_csv(folder / "trajectory.csv", report.trajectory_frame(t, paths))
    png = output.save_figure(folder / "trajectory.png", report.trajectory_figure(paths, f"{Path(args.config).stem}: trajectories"))
    print(f"wrote {csv} and {png} (period {t[-1]:.6g} s)")
    for name, p in paths.items():
        span = (p.max(axis=0) - p.min(axis=0)) / 2 * 1e3
        print(f"  {name}: half peak-to-peak x={span[0]:.4g} y={span[1]:.4g} z={span[2]:.4g} mm")
    return 0


def cmd_rpix(args) -> int:
    import pandas as pd

    from pipeline import output, report
    from pipeline.config import load_machine
    from pipeline.motion import DeckMotion
    from pipeline.planar import SEED002_TABLE1
    from pipeline.response import steady_state
    from pipeline.trajectory import sample_trajectory, trajectory_figure, trajectory_r_pix

    plane = tuple(args.plane.split("-"))
    if len(plane) != 2 or not set(plane) <= {"x", "y", "z"} or plane[0] == plane[1]:
        raise ConfigError("--plane", f"must be two of x, y, z joined by '-', got {args.plane!r}")
    point = np.array(args.point, float) if args.point else np.zeros(3)
    if args.resolution < 1 or not args.line_width > 0:
        raise ConfigError("--resolution/--line-width", f"need resolution >= 1 and line width > 0, got "
                          f"{args.resolution}, {args.line_width:g}")
    rows, panels = [], []
    for path in args.studies:
        machine = load_machine(path)
        if not machine.exciters:
            raise ConfigError(f"{path}: exciters", "missing: without an exciter there is no trajectory")
        motion = DeckMotion.from_response(steady_state(machine))
        value = trajectory_r_pix(motion, point, plane, args.resolution, args.line_width, args.aspect)
        case = Path(path).stem.removeprefix("sifter_").rsplit("_", 1)
        paper = SEED002_TABLE1.get(tuple(case), (None, None))
        rows.append({"study": Path(path).stem, "R_pix [-]": value,
                     "[Sifter] simulation [-]": paper[0], "[Sifter] measurement [-]": paper[1]})
        panels.append((Path(path).stem, sample_trajectory(motion, point).plane(plane), value))
    table = pd.DataFrame(rows)
    folder = _out_folder(args, "rpix")
    written = [output.write_csv(folder / "rpix.csv", table),
               output.write_text(folder / "rpix.md", report.markdown_table(table)),
               output.save_figure(folder / "trajectories.png", trajectory_figure(
                   panels, labels=(f"u{plane[0]}", f"u{plane[1]}"),
                   title=f"R_pix (Eq. 15): {args.resolution} px, {args.line_width:g} px line, {args.aspect} aspect"))]
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _product_friction(config: dict, path: Path) -> tuple[float, str]:
    """The friction coefficient of the study's product material on its deck material, and a
    label naming them (`screenlab transport` without --mu)."""
    from pipeline.scenario import parse_interactions, parse_materials
    from pipeline.study import parse_stage2

    if "dem" not in config:
        raise ConfigError("--mu", "the study has no DEM materials: give the friction coefficient")
    spec = parse_stage2(config, path.parent)
    material = next(sp.material for sp in spec.feed.species if sp.name == spec.product)
    pair = frozenset((material, spec.deck["material"]))
    pairs = parse_interactions(spec.interactions, parse_materials(spec.materials))
    if pair not in pairs:
        raise ConfigError("--mu", f"no friction of {material} on {spec.deck['material']} in the study's interactions")
    return pairs[pair].friction, f"{material} on {spec.deck['material']}"


def cmd_transport(args) -> int:
    import math

    from pipeline import transport
    from pipeline.config import load_yaml

    config = load_yaml(args.config)
    result = _stage1(args)
    if not result.machine.exciters:
        raise ConfigError("exciters", "missing: without an exciter nothing is conveyed")
    if args.steps < 100:
        raise ConfigError("--steps", f"must be at least 100 steps a period, got {args.steps}")
    point = (as_vector(list(args.point), "--point") if args.point is not None
             else np.asarray(result.settings.points.get("deck_centre", (0.0, 0.0, 0.0)), float))
    incline = args.inclination if args.inclination is not None else (config.get("deck") or {}).get("inclination_deg")
    if incline is None:
        raise ConfigError("--inclination", "the study has no deck.inclination_deg: give the deck's inclination [deg]")
    if args.mu is not None and args.mu < 0:
        raise ConfigError("--mu", f"must be >= 0, got {args.mu:g}")
    mu, source = (args.mu, "--mu") if args.mu is not None else _product_friction(config, Path(args.config))
    alpha = math.radians(float(incline))
    motions = {"coupled": result.motion}
    for j, name in enumerate(DOF_NAMES):
        if np.any(np.abs(result.motion.amplitude[:, j]) > 1e-12):
            motions[f"{name} alone"] = result.motion.only(name)
    rows = {}
    for name, motion in motions.items():
        c = transport.deck_conveying(motion, point, alpha, mu, args.steps)
        rows[name] = {"throw_number": c.throw_number, "flight_share": c.flight_share,
                      "slide_share": c.slide_share, "speed_m_s": c.speed, "steady": c.steady}
    stick = transport.deck_conveying(result.motion, point, alpha, transport.STICKING, args.steps).speed
    out = {"point_m": point.tolist(), "inclination_deg": float(incline), "mu": mu, "mu_source": source,
           "motions": rows, "sticking_speed_m_s": stick}
    if args.target is not None:
        out["target_speed_m_s"] = args.target
        out["amplitude_factor_for_target"] = transport.amplitude_for_speed(
            result.motion, point, alpha, mu, args.target, args.steps)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"one particle at deck point {point.tolist()} m, plate inclined {float(incline):g} deg, "
          f"friction {mu:g} ({source}); speed along the slope relative to the deck (+ = to discharge)")
    print(f"{'motion':>12} {'throw number':>13} {'flight':>7} {'sliding':>8} {'speed [m/s]':>12}")
    for name, r in rows.items():
        print(f"{name:>12} {r['throw_number']:13.3f} {r['flight_share']:7.3f} {r['slide_share']:8.3f} "
              f"{r['speed_m_s']:12.4f}" + ("" if r["steady"] else "  not steady: still speeding up"))
    print(f"coupled, sticking while in contact (friction {transport.STICKING:g}): {stick:.4f} m/s")
    if args.target is not None:
        k = out["amplitude_factor_for_target"]
        print(f"{args.target:g} m/s needs every amplitude x {k:.3f}" if k is not None
              else f"{args.target:g} m/s is not reached with the amplitudes x 0.1 to x 10")
    return 0


def cmd_damping(args) -> int:
    from pipeline.config import load_study, require
    from pipeline.damping import CalibrationInput, calibrate, parse_calibration, report_lines

    inputs = (parse_calibration(require(load_study(args.study), "damping_calibration", ""))
              if args.study else CalibrationInput())
    print("\n".join(report_lines(calibrate(inputs))))
    return 0


def cmd_run(args) -> int:
    from pipeline import output
    from pipeline.study import load_and_run_stage1, write_stage1

    from pipeline.config import load_study

    folder = _out_folder(args, Path(args.study).stem)
    if "dem" in load_study(args.study):
        # stages 1 -> 2 -> 3 (pipeline/study.py)
        from pipeline.study import run_study

        res = run_study(args.study, folder, runs=args.runs, resume=args.resume, scheduler=args.scheduler,
                        threads=args.threads, workers=args.workers, figures=not args.no_figures,
                        seeds=args.seeds, arch=args.arch, vtk=args.vtk, overrides=args.set)
        cols = [c for c in ("run", "dof", "product_recovery [-]", "fines_removal [-]", "newton_efficiency [-]")
                if c in res["table"].columns]
        print(res["table"][cols].to_string(index=False))
        print(f"wrote {folder} (report: {folder / 'stage3' / 'report.html'})")
        return 0
    result = load_and_run_stage1(args.study)
    written = write_stage1(result, folder / "stage1")
    output.write_provenance(folder, args.study, {"stages": ["stage1"]})
    f = result.modal.natural_frequencies_hz
    print("stage 1: natural frequencies [Hz] " + ", ".join(f"{v:.3f}" for v in f))
    for h in result.harmonics:
        amp = h.amplitude
        print(f"stage 1: at {h.frequency_hz:.3f} Hz amplitudes x,y,z [mm] "
              + ", ".join(f"{1e3 * a:.4g}" for a in amp[:3]) + "; rx,ry,rz [mrad] "
              + ", ".join(f"{1e3 * a:.4g}" for a in amp[3:]))
    print(f"wrote {len(written)} files to {folder / 'stage1'}")
    return 0


def cmd_converge(args) -> int:
    from pipeline.convergence import run_convergence

    try:
        fractions = [float(v) for v in args.fractions.split(",") if v.strip()]
    except ValueError:
        raise ConfigError("--fractions", f"must be comma-separated numbers, got {args.fractions!r}") from None
    folder = _out_folder(args, Path(args.study).stem + "_converge")
    res = run_convergence(args.study, folder, fractions, runs=args.runs, seeds=args.seeds, resume=args.resume,
                          threads=args.threads, workers=args.workers, figures=False,
                          min_steps_per_contact=args.min_steps_per_contact)
    print(f"adopted {100 * res['adopted']:g} % of the Rayleigh step; table {folder / 'convergence.md'}")
    return 0


def cmd_optimise(args) -> int:
    from pipeline import output
    from pipeline.config import load_study
    from pipeline.optimise import format_report, get_evaluator, parse_optimise, run_optimisation, write_outputs
    from pipeline.study import resolve_study_files

    study = resolve_study_files(load_study(args.study), Path(args.study).parent)
    spec = parse_optimise(study)
    folder = _out_folder(args, Path(args.study).stem)
    cache = Path(args.cache) if args.cache else folder / "optimise" / "cache"
    result = run_optimisation(study, get_evaluator(spec.evaluator), cache_dir=cache, spec=spec,
                              workers=args.workers, scheduler=args.scheduler)
    written = write_outputs(result, folder / "optimise")
    output.write_provenance(folder, args.study, {"stages": ["optimise"]})
    print(format_report(result))
    print(f"wrote {len(written)} files to {folder / 'optimise'} (evaluation cache: {cache})")
    return 0


def cmd_fem(args) -> int:
    from pipeline import output
    from pipeline.fe import EngineUnavailable
    from pipeline.structure import format_report, load_and_analyse, write_fem

    try:
        result = load_and_analyse(args.study)
    except EngineUnavailable as exc:
        print(f"screenlab: error: {exc}", file=sys.stderr)
        return 1
    folder = _out_folder(args, Path(args.study).stem) / "fem"
    written = write_fem(result, folder)
    output.write_provenance(folder.parent, args.study, {"stages": ["fem"]})
    if args.json:
        print(json.dumps(result.to_json()))
        return 0
    print(format_report(result))
    print(f"wrote {len(written)} files to {folder}")
    return 0


def _study_label(path: Path) -> str:
    path = path.resolve()
    if path.is_file():
        path = path.parent
    if path.name == "stage3":
        path = path.parent
    return path.name


def cmd_compare(args) -> int:
    """Several studies' efficiency tables side by side (Markdown on stdout; CSV + MD with --out)."""
    from pipeline import output, report

    tables = {}
    for d in args.studies:
        label = base = _study_label(Path(d))
        k = 2
        while label in tables:
            label, k = f"{base}#{k}", k + 1
        tables[label] = report.read_efficiency_table(d)
    columns = args.columns.split(",") if args.columns else report.COMPARE_COLUMNS
    for c in columns:
        if not any(c in t.columns for t in tables.values()):
            raise ConfigError("--columns", f"no study has a column {c!r}")
    side = report.compare_tables(tables, columns)
    print(report.markdown_table_sig(side), end="")
    if args.out:
        csv = output.write_csv(Path(args.out) / "compare.csv", side)
        md = output.write_text(Path(args.out) / "compare.md", report.markdown_table_sig(side))
        print(f"wrote {csv} and {md}")
    return 0


def cmd_dem(args) -> int:
    """Stage 2 alone: run one DEM scenario (a scenario file, pipeline/scenario.py)."""
    from pipeline.dem import run_scenario
    from pipeline.scenario import load_scenario

    sc = load_scenario(args.scenario)  # bad input fails here, before Taichi starts
    from pipeline.dem import check_scenario

    check_scenario(sc)
    from kernels import _ARCHS, init_taichi

    if args.arch not in _ARCHS:
        raise ConfigError("--arch", f"unknown Taichi backend {args.arch!r}; use one of {', '.join(_ARCHS)}")

    init_taichi(arch=args.arch, threads=args.threads)
    frame = run_scenario(sc, args.out, config_path=args.scenario, progress=not args.quiet,
                         vtk=args.vtk)
    print(f"dem: {len(sc.particles)} spheres, {frame['time'].nunique()} output times, "
          f"wrote {Path(args.out) / 'particles.parquet'}")
    return 0


def cmd_bench(args) -> int:
    """Benchmarks (``screenlab bench dem``)."""
    from pipeline.bench import run_bench

    return run_bench(args)


class _Sub:
    """``add_parser`` of the subcommands, every one with the common options (``--traceback``)."""

    def __init__(self, sub):
        self.sub = sub
        self.common = argparse.ArgumentParser(add_help=False)
        self.common.add_argument("--traceback", action="store_true",
                                 help="on an error other than bad input, also print its traceback")

    def add_parser(self, *args, **kwargs):
        return self.sub.add_parser(*args, parents=[self.common], **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="screenlab", description="Vibrating-screen simulator (SI units).")
    parser.add_argument("--version", action="version", version=f"screenlab {__version__}")
    sub = _Sub(parser.add_subparsers(dest="command", required=True))

    p = sub.add_parser("modal", help="natural frequencies and mode shapes")
    p.add_argument("config")
    p.add_argument("--json", action="store_true", help="print the binding JSON object")
    p.set_defaults(func=cmd_modal)

    p = sub.add_parser("response", help="steady-state harmonic response")
    p.add_argument("config")
    p.add_argument("--json", action="store_true", help="print the binding JSON object")
    p.set_defaults(func=cmd_response)

    p = sub.add_parser("sweep", help="amplitude-frequency curve (CSV + PNG)")
    p.add_argument("config")
    p.add_argument("--f-min", type=float)
    p.add_argument("--f-max", type=float)
    p.add_argument("--points", type=int, help="base grid size (refined near resonances)")
    p.add_argument("--out", help="output folder (default out/<config name>)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("trajectory", help="trajectories of body points over one period (CSV + PNG)")
    p.add_argument("config")
    p.add_argument("--point", nargs=3, type=float, action="append", metavar=("X", "Y", "Z"),
                   help="extra body point, offset from the centre of mass [m] (repeatable)")
    p.add_argument("--samples", type=int, default=400)
    p.add_argument("--out", help="output folder (default out/<config name>)")
    p.set_defaults(func=cmd_trajectory)

    p = sub.add_parser("transport", help="conveying speed of one particle on the deck: the throw-and-slide model")
    p.add_argument("config")
    p.add_argument("--point", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="deck point, offset from the centre of mass [m] (default stage1.points.deck_centre)")
    p.add_argument("--mu", type=float, help="friction coefficient (default: the study's product on the deck)")
    p.add_argument("--inclination", type=float, help="plate inclination [deg] (default deck.inclination_deg)")
    p.add_argument("--target", type=float, help="also find the amplitude factor that gives this speed [m/s]")
    p.add_argument("--steps", type=int, default=2000, help="steps per period (default 2000)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_transport)

    p = sub.add_parser("rpix", help="trajectory complexity R_pix ([Sifter] Eq. 15) of several studies")
    p.add_argument("studies", nargs="+")
    p.add_argument("--point", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="body point [m] (default centre of mass)")
    p.add_argument("--plane", default="y-z", help="plane of the trajectory (default y-z, the side view)")
    p.add_argument("--resolution", type=int, default=400, help="pixels across the longer side of the path")
    p.add_argument("--line-width", type=float, default=4.0, help="line width [px]")
    p.add_argument("--aspect", choices=("equal", "fill"), default="equal")
    p.add_argument("--out", help="output folder (default out/rpix)")
    p.set_defaults(func=cmd_rpix)

    p = sub.add_parser("damping", help="[TLIVS] energy-equivalent damping calibration, correct beside the paper's")
    p.add_argument("study", nargs="?", help="study with a damping_calibration: section (default: the [TLIVS] data)")
    p.set_defaults(func=cmd_damping)

    p = sub.add_parser("dem", help="run one DEM scenario (writes DIR/particles.parquet)")
    p.add_argument("scenario")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--threads", type=int, help="CPU threads (default: all)")
    p.add_argument("--arch", default="cpu", help="Taichi backend (cpu, gpu, cuda, vulkan)")
    p.add_argument("--vtk", action="store_true", help="also write DIR/vtk/particles_*.vtk")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=cmd_dem)

    p = sub.add_parser("bench", help="benchmarks: `bench dem`")
    p.add_argument("what", choices=["dem"])
    p.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 50000],
                   help="sphere counts of the standard or bidisperse bed")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--steps", type=int, default=0, help="timed steps per case (default: one "
                   "vibration period, 2641 steps)")
    p.add_argument("--settle", type=float, default=None, help="settling time before timing [s] "
                   "(default 0.05 s; 1.5 s for --bed quick)")
    p.add_argument("--bed", choices=["standard", "bidisperse", "quick"], default="standard",
                   help="standard: the sphere bed of docs/benchmarks.md; bidisperse: 3 mm among "
                   "20 mm spheres, timed with one neighbour grid and with two; quick: the default "
                   "study's root clumps and CCF, timed with both launch paths")
    p.add_argument("--study", help="--bed quick: the study whose coupled run gives the bed "
                   "(default studies/tlivs_quick.yaml)")
    p.add_argument("--arch", default="cpu", choices=["cpu", "gpu", "cuda", "vulkan"],
                   help="Taichi backend of the standard and bidisperse beds (default cpu; on a GPU "
                   "one case per size, --threads ignored)")
    p.add_argument("--no-liggghts", action="store_true", help="skip LIGGGHTS even if installed")
    p.add_argument("--repeat", type=int, default=1, help="best of N alternating runs per case")
    p.add_argument("--json", help="also write the table as JSON to this file")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("run", help="run every stage of a study")
    p.add_argument("study")
    p.add_argument("--out", help="output folder (default out/<study name>)")
    p.add_argument("--runs", help="comma-separated runs, exactly these, e.g. z,rx,coupled,z_matched "
                   "(default: the study's runs:, with imposed: matched also their what-if twins)")
    p.add_argument("--resume", action="store_true", help="keep finished runs, continue interrupted ones "
                   "from their last checkpoint")
    p.add_argument("--scheduler", help="Dask scheduler address (tcp://host:8786); default: local processes")
    p.add_argument("--threads", type=int, help="Taichi CPU threads per run (default: the study's dem.threads)")
    p.add_argument("--arch", default="cpu", help="Taichi backend of the DEM runs: cpu (default), gpu, cuda, "
                   "vulkan (a GPU run: --workers 1)")
    p.add_argument("--workers", type=int, help="local parallel runs (default: CPU count)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override an existing study key for "
                   "this run, e.g. --set dem.duration=0.1 (repeatable; the study copy goes to the output folder)")
    p.add_argument("--vtk", action="store_true", help="also write runs/<run>/vtk/particles_*.vtk (ParaView) "
                   "at every output frame")
    p.add_argument("--no-figures", action="store_true", help="stage 3 without PNGs")
    p.add_argument("--seeds", help="comma-separated feed seeds, overriding the study's seeds: "
                   "(run folders <run>_s<seed>; repeated seeds show the run-to-run scatter)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("converge", help="time-step convergence: the study's runs at several fractions of "
                       "the Rayleigh step, compared pair by pair with the smallest")
    p.add_argument("study")
    p.add_argument("--fractions", default="0.05,0.1,0.2,0.3", help="fractions of the Rayleigh step "
                   "(default 0.05,0.1,0.2,0.3; the smallest is the reference)")
    p.add_argument("--runs", help="comma-separated runs (default: the study's runs:)")
    p.add_argument("--seeds", help="comma-separated feed seeds (default: the study's seeds:)")
    p.add_argument("--out", help="output folder (default out/<study name>_converge)")
    p.add_argument("--min-steps-per-contact", type=float, default=None,
                   help="run the fractions whose step the study's guard (dem.min_steps_per_contact) "
                   "refuses with the guard lowered to this (default: leave them out, with a note)")
    p.add_argument("--resume", action="store_true", help="keep finished runs")
    p.add_argument("--threads", type=int, help="Taichi CPU threads per run")
    p.add_argument("--workers", type=int, help="local parallel runs (default: CPU count)")
    p.set_defaults(func=cmd_converge)

    p = sub.add_parser("optimise", help="design optimisation driven by the study's optimise: section")
    p.add_argument("study")
    p.add_argument("--out", help="output folder (default out/<study name>)")
    p.add_argument("--cache", help="evaluation cache folder (default <out>/optimise/cache)")
    p.add_argument("--workers", type=int, default=1, help="parallel evaluation processes")
    p.add_argument("--scheduler", help="Dask scheduler address (tcp://host:port): evaluations run on that cluster")
    p.set_defaults(func=cmd_optimise)

    p = sub.add_parser("fem", help="finite-element modes and harmonic response of the screen box (structure:)")
    p.add_argument("study")
    p.add_argument("--json", action="store_true", help="print the binding JSON object")
    p.add_argument("--out", help="output folder (default out/<study name>; files go to its fem/)")
    p.set_defaults(func=cmd_fem)

    p = sub.add_parser("compare", help="several studies' efficiency tables side by side")
    p.add_argument("studies", nargs="+", help="study output folders (or their stage3 folders or efficiency.csv)")
    p.add_argument("--columns", help="comma-separated table columns (default: the efficiency measures)")
    p.add_argument("--out", help="folder for compare.csv and compare.md")
    p.set_defaults(func=cmd_compare)
    return parser


def failure_file(args) -> Path:
    """Where a failure of this command keeps its traceback: ``FAILED.txt`` in the command's output
    folder (``screenlab run``: the study's), else ``screenlab-error.txt`` in the current folder."""
    command = getattr(args, "command", None)
    if command in ("run", "optimise"):
        return _out_folder(args, Path(args.study).stem) / FAILED
    if command in ("sweep", "trajectory"):
        return _out_folder(args, Path(args.config).stem) / FAILED
    if command == "rpix":
        return _out_folder(args, "rpix") / FAILED
    if getattr(args, "out", None):   # dem, compare --out
        return Path(args.out) / FAILED
    return Path("screenlab-error.txt")


def _save_failure(path: Path, argv: list[str], text: str) -> Path:
    """Write the failure report ``text`` to ``path`` (a temporary file if that cannot be written)."""
    import datetime as dt
    import tempfile

    from pipeline import output

    when = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    body = f"{text.strip().splitlines()[-1]}\nscreenlab {' '.join(argv)}\n{when}\n\n{text}"
    try:
        return output.write_text(path, body)
    except OSError:
        fd, tmp = tempfile.mkstemp(prefix="screenlab-error-", suffix=".txt")
        with open(fd, "w") as fh:
            fh.write(body)
        return Path(tmp)


def _job_failures(exc: JobError, show: bool) -> None:
    for r in exc.failed:
        print(f"screenlab: error: job '{r.name}' failed: {r.error} (traceback: {Path(r.folder) / FAILED})",
              file=sys.stderr)
        if show and r.traceback:
            print(r.traceback, file=sys.stderr, end="" if r.traceback.endswith("\n") else "\n")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    show = getattr(args, "traceback", False)
    report = failure_file(args)
    try:
        if getattr(args, "scheduler", None):   # the optional extra, before anything runs
            from pipeline.executor import require_dask

            require_dask()
        if report.name == FAILED:
            report.unlink(missing_ok=True)   # a failure of an earlier try of this command
        return int(args.func(args) or 0)
    except BrokenPipeError:
        # `screenlab ... | head`: the reader left; not an error of ours.
        sys.stderr.close()
        return 0
    except ConfigError as exc:
        print(f"screenlab: error: {exc}", file=sys.stderr)
        return 2
    except JobError as exc:
        _job_failures(exc, show)
        return 1
    except Exception as exc:   # a bug, or bad input that no check caught: never silent, never "bad input"
        text = traceback.format_exc()
        path = _save_failure(report, argv, text)
        print(f"screenlab: error: {type(exc).__name__}: {exc} (not a known input error; traceback in "
              f"{path}{'' if show else ', or run with --traceback'})".replace("\n", " "), file=sys.stderr)
        if show:
            print(text, file=sys.stderr, end="")
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
