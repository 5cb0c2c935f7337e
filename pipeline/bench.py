"""`screenlab bench dem`: particle-steps per second of the standard bed (docs/benchmarks.md), 1 and 2 threads,
compile time apart, per-phase split, and the same bed in LIGGGHTS when it is installed;
``--bed bidisperse``: 3 mm spheres among 20 mm ones (7 % by number), the size ratio of the
studies' CCF and roots, timed with one neighbour grid and with two (`kernels.neighbour`);
``--bed quick``: the default study's own bed (root clumps and CCF on the periodic strip).

Standard bed: spheres of 4 mm (E = 5 MPa, nu = 0.3, rho = 1100, e = 0.5, mu = 0.5, mu_r = 0.01)
in a walled box on a deck inclined 15 deg that vibrates vertically 0.5 mm at 46.6 Hz,
dt = 5 % of the Rayleigh step (8.12 us), about 11 layers. The bed starts as a jittered lattice
(4.2 mm spacing, drawn with default_rng(0)), settles for whole periods (at least ``--settle``
seconds) on the vibrating deck (2 threads); that state is then timed over one vibration period
(the contact count varies strongly within a cycle) for every thread count, and handed to
LIGGGHTS, which times the same state over the same period.

LIGGGHTS (Debian ``liggghts``) gets the identical bed in the deck's frame: gravity rotated by
15 deg, an STL box moved by ``move/mesh wiggle`` along the world vertical, the same contact law
(``hertz tangential history``, ``rolling_friction cdt``), skin and time step.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

SPACING = 0.0042
RADIUS = 0.002
LAYERS = 11
INCL_DEG = 15.0
AMP = 0.0005
FREQ = 46.6


def bed_geometry(n):
    """Lattice of n spheres in the plate frame: (positions (n, 3) plate frame, width, length)."""
    per_layer = math.ceil(n / LAYERS)
    nx = max(2, int(round(math.sqrt(per_layer / 2.0))))
    ny = math.ceil(per_layer / nx)
    W, L = nx * SPACING, ny * SPACING
    rng = np.random.default_rng(0)
    k = np.arange(n)
    i, j, l = k % nx, (k // nx) % ny, k // (nx * ny)
    pos = np.stack([(i + 0.5) * SPACING - W / 2, (j + 0.5) * SPACING - L / 2,
                    RADIUS + 0.0001 + l * SPACING], axis=1)
    pos += rng.uniform(-5e-5, 5e-5, pos.shape)
    return pos, W, L


LARGE_RADIUS = 0.01     # [m] bidisperse bed: 20 mm spheres ...
SMALL_RADIUS = 0.0015   # [m] ... among 3 mm ones
LARGE_SHARE = 0.07      # [-] by number
LARGE_SPACING = 0.023   # [m] lattice of the large spheres


def bidisperse_geometry(n):
    """n spheres, 7 % of radius 10 mm on a 23 mm lattice of 4 layers, the rest of radius
    1.5 mm at random points of a 3.15 mm lattice clear of them (drawn with default_rng(0)):
    (positions (n, 3) plate frame, radii (n,), width, length)."""
    from scipy.spatial import cKDTree

    n_l = max(1, int(round(LARGE_SHARE * n)))
    n_s = n - n_l
    a = LARGE_SPACING
    nx = max(2, int(round(math.sqrt(math.ceil(n_l / 4) / 2.0))))
    ny = math.ceil(math.ceil(n_l / 4) / nx)
    W, L = nx * a, ny * a
    k = np.arange(n_l)
    big = np.stack([(k % nx + 0.5) * a - W / 2, ((k // nx) % ny + 0.5) * a - L / 2,
                    LARGE_RADIUS + 1e-4 + (k // (nx * ny)) * a], axis=1)
    h = 2.1 * SMALL_RADIUS
    pts = np.empty((0, 3))
    top = big[:, 2].max() + LARGE_RADIUS
    while len(pts) < n_s:   # lattice points clear of the large spheres, more layers if needed
        axes = [np.arange(-W / 2 + SMALL_RADIUS, W / 2 - SMALL_RADIUS, h),
                np.arange(-L / 2 + SMALL_RADIUS, L / 2 - SMALL_RADIUS, h),
                np.arange(SMALL_RADIUS + 1e-4, top, h)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        dist, _ = cKDTree(big).query(grid)
        pts = grid[dist > LARGE_RADIUS + SMALL_RADIUS + 1e-4]
        top += 4 * h
    rng = np.random.default_rng(0)
    small = pts[np.sort(rng.choice(len(pts), n_s, replace=False))]
    return (np.vstack([big, small]), np.r_[np.full(n_l, LARGE_RADIUS), np.full(n_s, SMALL_RADIUS)],
            W, L)


def bed_scenario(n, bed="standard"):
    """The standard or bidisperse bed as a Scenario (deck frame = world frame at rest):
    (scenario, positions in the plate frame, radii, width, length)."""
    from kernels.deck import inclined_rot
    from pipeline.scenario import Particles, parse_scenario

    if bed == "bidisperse":
        local, radii, W, L = bidisperse_geometry(n)
    else:
        (local, W, L), radii = bed_geometry(n), np.full(n, RADIUS)
    pos = local @ inclined_rot(math.radians(INCL_DEG)).T
    data = {
        "dem": {"duration": 1.0, "rayleigh_fraction": 0.05, "output_interval": 1.0,
                "gravity": [0, 0, -9.81]},
        "materials": {"bead": {"density": 1100, "youngs_modulus": 5e6, "poisson": 0.3},
                      "steel": {"density": 7800, "youngs_modulus": 2e11, "poisson": 0.3}},
        "interactions": [{"materials": ["bead", "bead"], "restitution": 0.5, "friction": 0.5,
                          "rolling_friction": 0.01},
                         {"materials": ["bead", "steel"], "restitution": 0.5, "friction": 0.5,
                          "rolling_friction": 0.01}],
        "deck": {"material": "steel", "length": L, "width": W, "inclination_deg": INCL_DEG,
                 "side_walls": True, "end_walls": "both",
                 # sin phase: the deck starts at rest position moving up, like LIGGGHTS' wiggle
                 "motion": {"harmonics": [{"dof": "z", "amplitude": AMP, "frequency_hz": FREQ,
                                           "phase_rad": -math.pi / 2}]}},
        "particles": [{"material": "bead", "radius": RADIUS, "position": pos[0].tolist()}],
    }
    sc = parse_scenario(data)
    parts = Particles(("bead",) * n, radii, pos, np.zeros((n, 3)), np.zeros((n, 3)))
    return dataclasses.replace(sc, particles=parts), local, radii, W, L


def period_steps(dt):
    """Steps in one vibration period (timings cover whole periods: the bed's contact count
    changes a lot within a cycle at a throw number of 4.4)."""
    return int(round(1.0 / (FREQ * dt)))


def _settled_state(n, settle_s, bed="standard", arch="cpu"):
    """Settle the bed with 2 threads for a whole number of periods (at least settle_s); return
    the scenario, (pos, vel, omega) by id and the time."""
    import taichi as ti

    from kernels import init_taichi
    from pipeline.dem import Simulation

    sc = bed_scenario(n, bed)[0]
    init_taichi(arch=arch, threads=2)
    try:
        sim = Simulation(sc)
        per = period_steps(sim.dt)
        sim.advance(per * max(1, int(math.ceil(settle_s * FREQ))))
        state = sim.by_id("pos", "vel", "omega")
        t = sim.time
    finally:
        ti.reset()
    return sc, state, t


def time_taichi(sc, state, t0, threads, steps, phase_steps=50, grid="auto", arch="cpu"):
    """Rates of one case: dict with compile_s, rate (particle-steps/s), phase shares; ``grid``
    is the scenario's dem.neighbour_grid (auto or single), ``arch`` the Taichi backend."""
    import taichi as ti

    from kernels import init_taichi
    from pipeline.dem import Simulation

    init_taichi(arch=arch, threads=threads)
    try:
        sim = Simulation(dataclasses.replace(sc, dem=dataclasses.replace(sc.dem, neighbour_grid=grid)))
        pos, vel, om = state
        sim.engine.state.upload(pos=pos, vel=vel, omega=om)
        sim.engine._need_build = True
        sim.time = t0
        sim.step_count = int(round(t0 / sim.dt))
        n = len(pos)
        c0 = time.perf_counter()
        sim.advance(1)
        ti.sync()
        compile_s = time.perf_counter() - c0
        sim.advance(5)
        ti.sync()
        eng = sim.engine
        builds0 = eng.nb.builds
        w0 = time.perf_counter()
        sim.advance(steps)
        ti.sync()
        wall = time.perf_counter() - w0
        builds = eng.nb.builds - builds0
        eng.timing = True
        sim.advance(2)  # compiles the split kernels
        eng.timers = {k: 0.0 for k in eng.timers}
        p0 = time.perf_counter()
        sim.advance(phase_steps)
        ph_wall = time.perf_counter() - p0
        o0 = time.perf_counter()
        sim.snapshot()
        out_s = time.perf_counter() - o0
        phases = {k: v / phase_steps for k, v in eng.timers.items()}
        phases["host"] = ph_wall / phase_steps - sum(phases.values())
        return {"n": n, "arch": arch, "threads": threads, "grid": grid, "two_level": eng.nb.two_level,
                "compile_s": compile_s,
                "rate": n * steps / wall, "step_ms": 1e3 * wall / steps,
                "phase_ms": {k: 1e3 * v for k, v in phases.items()},
                "output_ms_per_snapshot": 1e3 * out_s, "list_builds": builds}
    finally:
        ti.reset()


# --------------------------------------------------------------------------- quick bed
QUICK_STUDY = "studies/tlivs_quick.yaml"


def quick_bed(study, settle_s, run="coupled", seed=1):
    """The Simulation of one run of a study, as `pipeline.study.run_dem` builds it, advanced by
    ``settle_s`` [s] with its feed batches inserted as they fall due (``feed.rate``)."""
    from pipeline.config import load_yaml
    from pipeline.study import (build_scenario, feed_batch, feed_simulation, feed_steps,
                                parse_stage2, plan_feed, run_motion, run_stage1)

    config = load_yaml(study)
    spec = parse_stage2(config, os.path.dirname(os.path.abspath(study)))
    motion = run_motion(run_stage1(config).motion, run, spec.centre_of_mass)
    plan = plan_feed(spec.feed, spec.materials, seed)
    sim = feed_simulation(build_scenario(spec, motion, seed, plan)[0], plan, spec.feed)
    due = feed_steps(plan.batches, spec.feed.interval, sim.dt, max(1, int(round(spec.check_interval / sim.dt))))
    for k in range(1, plan.batches):      # batch 0 is in the scenario
        if due[k] * sim.dt > settle_s:
            break
        sim.advance(int(due[k]) - sim.step_count)
        feed_batch(sim, plan, k, spec.feed, seed)
    sim.advance(max(0, int(round(settle_s / sim.dt)) - sim.step_count))
    return sim


def time_quick_bed(study, threads, settle_s, steps):
    """Settle the bed of the study's coupled run for ``settle_s`` [s], then time ``steps`` steps
    from the same state with batched launches (a team's chunk of steps) and one launch per step.
    Returns one dict per launch path: spheres, rate [sphere-steps/s], ms/step, list builds."""
    import taichi as ti

    from kernels import init_taichi
    from pipeline import checkpoint as CK

    init_taichi(threads=threads)
    try:
        sim = quick_bed(study, settle_s)
        state = CK.engine_state(sim)
        rows = []
        for batched in (True, False):
            CK.restore_engine(sim, state)
            sim.engine.batched = batched
            sim.advance(10)   # compiles this path's kernel
            ti.sync()
            b0, l0 = sim.engine.nb.builds, sim.engine.launches
            w0 = time.perf_counter()
            sim.advance(steps)
            ti.sync()
            wall = time.perf_counter() - w0
            n = sim.engine.state.n
            rows.append({"bed": "quick", "threads": threads, "batched": batched, "n": n,
                         "t_s": sim.time, "rate": n * steps / wall, "step_ms": 1e3 * wall / steps,
                         "list_builds": sim.engine.nb.builds - b0,
                         "launches": sim.engine.launches - l0})
        return rows
    finally:
        ti.reset()


def run_quick_bench(args):
    """``screenlab bench dem --bed quick``: the default study's bed, both launch paths."""
    study = args.study or QUICK_STUDY
    steps = args.steps or 5000
    settle = args.settle if args.settle is not None else 1.5
    print(f"quick bed: the coupled run of {study}, seed 1, settled {settle:g} s, then {steps} steps "
          f"timed from the same state with each launch path")
    rows = []
    for th in args.threads:
        for r in time_quick_bed(study, th, settle, steps):
            rows.append(r)
            print(f"threads={th} {'batched launches' if r['batched'] else 'one launch per step':19s}: "
                  f"{r['n']} spheres, {r['rate'] / 1e6:.2f} M sphere-steps/s ({r['step_ms']:.3f} ms/step), "
                  f"{r['list_builds']} list builds, {r['launches']} launches", flush=True)
    if args.json:
        from pipeline.output import write_json

        write_json(args.json, {"taichi": rows})
    return 0


# ------------------------------------------------------------------------------ LIGGGHTS
def liggghts_command():
    """The LIGGGHTS executable, or None."""
    for name in ("liggghts", "lmp_auto", "lmp_debian"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _stl_box(W, L, H):
    """ASCII STL of an open box (floor z = 0 and four walls up to H) in the plate frame."""
    x0, x1, y0, y1 = -W / 2, W / 2, -L / 2, L / 2
    quads = [[(x0, y0, 0), (x1, y0, 0), (x1, y1, 0), (x0, y1, 0)],
             [(x0, y0, 0), (x0, y1, 0), (x0, y1, H), (x0, y0, H)],
             [(x1, y0, 0), (x1, y0, H), (x1, y1, H), (x1, y1, 0)],
             [(x0, y0, 0), (x0, y0, H), (x1, y0, H), (x1, y0, 0)],
             [(x0, y1, 0), (x1, y1, 0), (x1, y1, H), (x0, y1, H)]]
    out = ["solid box"]
    for q in quads:
        for tri in ((q[0], q[1], q[2]), (q[0], q[2], q[3])):
            out.append(" facet normal 0 0 0\n  outer loop")
            out += [f"   vertex {p[0]:.9g} {p[1]:.9g} {p[2]:.9g}" for p in tri]
            out.append("  endloop\n endfacet")
    out.append("endsolid box")
    return "\n".join(out) + "\n"


def liggghts_input(state, radii, W, L, dt, steps):
    """Data file, input script and STL of the bed, in the deck's (plate) frame, from the settled
    Taichi state (positions, velocities, spins), so both codes time the same state. The skin is
    Taichi's (0.2 x the largest radius). Binning is ``neighbor ... bin`` for every bed: LIGGGHTS
    3.8 refuses its size-aware ``multi`` style together with mesh walls."""
    from kernels.deck import inclined_rot

    a = math.radians(INCL_DEG)
    rot = inclined_rot(a)               # columns: plate axes in the world frame
    pos, vel, om = (np.asarray(x) @ rot for x in state)   # world -> plate coordinates
    n = len(pos)
    H = 0.2
    lo = pos.min(axis=0) - 0.01
    hi = pos.max(axis=0) + 0.01
    data = ["LIGGGHTS data file, standard bed", "", f"{n} atoms", "2 atom types", "",
            f"{min(lo[0], -W / 2 - 0.01):.6g} {max(hi[0], W / 2 + 0.01):.6g} xlo xhi",
            f"{min(lo[1], -L / 2 - 0.01):.6g} {max(hi[1], L / 2 + 0.01):.6g} ylo yhi",
            f"-0.01 {max(hi[2], H):.6g} zlo zhi", "", "Atoms", ""]
    data += [f"{k + 1} 1 {2 * r:.6g} 1100 {p[0]:.12g} {p[1]:.12g} {p[2]:.12g}"
             for k, (p, r) in enumerate(zip(pos, radii))]
    data += ["", "Velocities", ""]
    data += [f"{k + 1} {v[0]:.12g} {v[1]:.12g} {v[2]:.12g} {w[0]:.12g} {w[1]:.12g} {w[2]:.12g}"
             for k, (v, w) in enumerate(zip(vel, om))]
    script = f"""atom_style granular
atom_modify map array
boundary f f f
processors * * 1
newton off
communicate single vel yes
units si
read_data bed.data
neighbor {0.2 * np.max(radii):.6g} bin
neigh_modify delay 0
hard_particles yes
fix m1 all property/global youngsModulus peratomtype 5e6 2e11
fix m2 all property/global poissonsRatio peratomtype 0.3 0.3
fix m3 all property/global coefficientRestitution peratomtypepair 2 0.5 0.5 0.5 0.5
fix m4 all property/global coefficientFriction peratomtypepair 2 0.5 0.5 0.5 0.5
fix m5 all property/global coefficientRollingFriction peratomtypepair 2 0.01 0.01 0.01 0.01
pair_style gran model hertz tangential history rolling_friction cdt
pair_coeff * *
timestep {dt:.9g}
fix grav all gravity 9.81 vector 0 {math.sin(a):.9f} {-math.cos(a):.9f}
fix cad all mesh/surface file box.stl type 2
fix walls all wall/gran model hertz tangential history rolling_friction cdt mesh n_meshes 1 meshes cad
fix shake all move/mesh mesh cad wiggle amplitude 0 {-AMP * math.sin(a):.9g} {AMP * math.cos(a):.9g} period {1 / FREQ:.9g}
fix integr all nve/sphere
thermo 1000
run {steps}
"""
    return "\n".join(data) + "\n", script, _stl_box(W, L, H)


def time_liggghts(state, radii, W, L, threads, steps, dt):
    """Run LIGGGHTS from the settled state with `threads` MPI ranks; particle-steps/s."""
    exe = liggghts_command()
    if exe is None:
        return None
    data, script, stl = liggghts_input(state, radii, W, L, dt, steps)
    with tempfile.TemporaryDirectory() as tmp:
        for name, text in (("bed.data", data), ("in.bed", script), ("box.stl", stl)):
            with open(os.path.join(tmp, name), "w") as f:
                f.write(text)
        cmd = [exe, "-in", "in.bed", "-echo", "none", "-log", "none"]
        if threads > 1:
            mpirun = shutil.which("mpirun")
            if mpirun is None:
                return None
            cmd = [mpirun, "--allow-run-as-root", "--oversubscribe", "-np", str(threads)] + cmd
        proc = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, timeout=3600)
    loops = re.findall(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms",
                       proc.stdout)
    if proc.returncode != 0 or not loops:
        sys.stderr.write(f"LIGGGHTS failed (rc {proc.returncode}): {proc.stdout[-800:]}"
                         f"{proc.stderr[-800:]}\n")
        return None
    if os.environ.get("SCREENLAB_BENCH_LOG"):
        sys.stderr.write(proc.stdout[-3000:])
    wall, _, nsteps, atoms = loops[-1]
    return {"n": int(atoms), "threads": threads, "rate": int(atoms) * int(nsteps) / float(wall),
            "atoms_left": int(atoms)}


# ------------------------------------------------------------------------------ command
def run_bench(args):
    """Entry point of ``screenlab bench dem``; prints the table, returns the exit code."""
    if args.bed == "quick":
        return run_quick_bench(args)
    settle = args.settle if args.settle is not None else 0.05
    # the bidisperse bed is timed with one grid and with two, from the same state
    grids = ("single", "auto") if args.bed == "bidisperse" else ("auto",)
    rows = []
    lig_rows = []
    use_lig = not args.no_liggghts and liggghts_command() is not None
    what = ("standard bed: 4 mm spheres" if args.bed == "standard" else
            "bidisperse bed: 3 mm spheres among 20 mm ones (7 % by number)")
    print(f"{what}, 15 deg deck, z 0.5 mm at 46.6 Hz, dt = 5 % Rayleigh; "
          f"settle >= {settle} s (whole periods), then both codes time the same state "
          f"over {'one period' if not args.steps else f'{args.steps} steps'}")
    if not use_lig:
        print("LIGGGHTS: not run (" + ("--no-liggghts" if args.no_liggghts else "not installed")
              + ")")
    from pipeline.dem import choose_time_step

    arch = getattr(args, "arch", "cpu")
    threads = args.threads if arch == "cpu" else [None]   # a GPU: one case per size
    if arch != "cpu":
        print(f"backend {arch}: threads do not apply; LIGGGHTS runs on the CPU")
    for n in args.sizes:
        sc, state, t0 = _settled_state(n, settle, args.bed, arch)
        dt = choose_time_step(sc, []).dt
        steps = args.steps or period_steps(dt)
        W, L, radii = sc.deck.width, sc.deck.length, sc.particles.radius
        for th in threads:
            # best of --repeat runs of each code, alternating (the machine is shared: the
            # least disturbed run is the closest to the code's own speed)
            tries = {g: [] for g in grids}
            lig_tries = []
            for _ in range(max(1, args.repeat)):
                for g in grids:
                    tries[g].append(time_taichi(sc, state, t0, th, steps, phase_steps=steps, grid=g,
                                                arch=arch))
                if use_lig:
                    lr = time_liggghts(state, radii, W, L, th or 2, steps, dt)
                    if lr is not None:
                        lig_tries.append(lr)
            lr = None
            if lig_tries:
                lr = max(lig_tries, key=lambda x: x["rate"])
                lr["rates_all"] = [x["rate"] for x in lig_tries]
                lig_rows.append(lr)
            best = {}
            for g in grids:
                r = best[g] = max(tries[g], key=lambda x: x["rate"])
                r["rates_all"] = [x["rate"] for x in tries[g]]
                rows.append(r)
                print(_bench_line(args.bed, n, th, r, lr), flush=True)
            if len(grids) > 1:
                print(f"N={n:6d} threads={th}: two grids / one grid = "
                      f"{best['auto']['rate'] / best['single']['rate']:.2f}", flush=True)
    if args.json:
        from pipeline.output import write_json

        write_json(args.json, {"bed": args.bed, "taichi": rows, "liggghts": lig_rows})
    return 0


def _bench_line(bed, n, threads, r, lr):
    """One printed row: rate, compile time, per-phase split, LIGGGHTS and the ratio."""
    ph = r["phase_ms"]
    grid = f" grid={'two' if r['two_level'] else 'one'}" if bed == "bidisperse" else ""
    where = f"threads={threads}" if r["arch"] == "cpu" else f"arch={r['arch']}"
    line = (f"N={n:6d} {where}{grid}: {r['rate'] / 1e6:6.2f} M particle-steps/s "
            f"({r['step_ms']:.2f} ms/step), compile+first step {r['compile_s']:.1f} s; "
            f"{r['list_builds']} list builds; split of a step in timing mode (each phase a "
            f"launch of its own, synchronised, slower than the timed run) [ms]: "
            + ", ".join(f"{k} {v:.3f}" for k, v in ph.items())
            + f"; snapshot {r['output_ms_per_snapshot']:.1f} ms")
    if lr is not None:
        line += (f" | LIGGGHTS {lr['rate'] / 1e6:.2f} M/s, ratio taichi/liggghts "
                 f"{r['rate'] / lr['rate']:.2f}")
    if len(r["rates_all"]) > 1:
        line += " | all runs [M/s]: taichi " + ", ".join(f"{x / 1e6:.2f}" for x in r["rates_all"])
        if lr is not None:
            line += "; liggghts " + ", ".join(f"{x / 1e6:.2f}" for x in lr["rates_all"])
    return line
