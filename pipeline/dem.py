"""Stage 2 driver: a validated `Scenario` -> a Taichi `Engine` -> recorded particle states.

The host owns time, the deck motion, output cadence and files; the kernels own the physics
(`kernels.engine`). Taichi must be initialised first (`kernels.init_taichi`).

Time-step rules
---------------------------------
- Rayleigh step of a sphere: T_R = pi R sqrt(rho/G) / (0.1631 nu + 0.8766) ([EDEM]);
  ``rayleigh_fraction`` takes that fraction of the smallest sphere's T_R.
- Hertz contact duration t_c = 2.868 (m*^2 / (R* E*^2 v))^(1/5) (Johnson 1985). The step must give
  at least ``min_steps_per_contact`` (default 10) steps per contact at the largest impact speed
  the scenario can produce, estimated as

      v_p    = max initial sphere speed + sqrt(2 |g| H) + v_deck
      sphere-sphere impacts: 2 v_p;   sphere-deck impacts: v_p + v_deck

  with H the height of the domain (highest sphere top minus the deck's lowest point) and v_deck
  the deck's peak speed: sum over harmonics of 2 pi f |a| for translations, plus 2 pi f |theta|
  times the largest lever arm from the motion centre to a deck corner for rotations.
  The shortest contact is that of the smallest sphere of each material pair (t_c scales with R).

Periodic width (``deck.periodic_width``)
----------------------------------------
The deck frame's x axis is the lab x axis (the inclination and the bent sections are rotations
about x), so a deck periodic across its width is a domain periodic in lab x over [-W/2, W/2)
(``Engine(period_x=W)``). The engine gets the plates with no edges across x
(`PERIODIC_PLATE_WIDTH`; the aperture lattice repeats across W, `pipeline.scenario`) and no
side walls; particles re-enter at the other side with their velocity, contacts act through the
boundary. Deck motions in x, y, z and rx keep every x alike; ry and rz are refused. Output
positions (`Simulation.snapshot`, particles.parquet) are wrapped into [-W/2, W/2): a clump's
centre, a fibre's centre of mass (of its spheres joined across the boundary) and free spheres;
`Simulation.by_id` and VTK files give the engine's positions (members of a straddling clump
beyond the boundary, free spheres up to half the skin past it between neighbour-list builds).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from pipeline.config import ConfigError
from pipeline.scenario import Scenario

PARQUET_COLUMNS = ["time", "id", "x", "y", "z", "vx", "vy", "vz", "wx", "wy", "wz"]


# ---------------------------------------------------------------------------- physics helpers
def rayleigh_step(radius, density, shear_modulus, poisson):
    """Rayleigh time step T_R = pi R sqrt(rho/G) / (0.1631 nu + 0.8766) [s] ([EDEM])."""
    return math.pi * radius * math.sqrt(density / shear_modulus) / (0.1631 * poisson + 0.8766)


def hertz_impact(m_star, R_star, E_star, v):
    """Elastic Hertz impact at normal speed v [m/s]: (delta_max [m], F_max [N], t_c [s]).

    delta_max = (15 m* v^2 / (16 E* sqrt(R*)))^(2/5), F_max = (4/3) E* sqrt(R*) delta_max^(3/2),
    t_c = 2.868 (m*^2 / (R* E*^2 v))^(1/5) (Johnson 1985).
    """
    d = (15.0 * m_star * v * v / (16.0 * E_star * math.sqrt(R_star))) ** 0.4
    f = 4.0 / 3.0 * E_star * math.sqrt(R_star) * d**1.5
    tc = 2.868 * (m_star**2 / (R_star * E_star**2 * v)) ** 0.2
    return d, f, tc


def sphere_mass(radius, density):
    """Mass of a sphere [kg]."""
    return density * 4.0 / 3.0 * math.pi * radius**3


# ---------------------------------------------------------------------------- deck layout
#: plate width given to the engine on a periodic deck [m]: no plate edge across x anywhere a
#: sphere can be (the aperture lattice, which repeats across the period, is cut throughout)
PERIODIC_PLATE_WIDTH = 1.0e6


def wrap_x(x, width):
    """x [m] wrapped into [-width/2, width/2) (periodic deck width)."""
    x = np.asarray(x, float)
    out = x - width * np.floor((x + 0.5 * width) / width)
    return np.where(out >= 0.5 * width, out - width, out)


def periodic_images(pos, radius, width):
    """Spheres (pos (k, 3) [m], radius (k,) [m]) with their two images across a periodic width
    (shifted by +-width in x): (pos (3k, 3), radius (3k,))."""
    pos = np.asarray(pos, float).reshape(-1, 3)
    shift = np.array([width, 0.0, 0.0])
    return np.vstack([pos, pos + shift, pos - shift]), np.tile(np.asarray(radius, float), 3)


def _rot_x(a):
    from kernels.deck import inclined_rot
    return inclined_rot(a)


def deck_plates(deck, mat_index):
    """Plate segments of a deck (dicts for `kernels.deck.DeckGeometry.set_plates`)."""
    from kernels.deck import PATTERNS

    def holes(aps):
        if aps is None:
            return dict(hole_radius=0.0, pitch=1.0, pattern=PATTERNS["none"])
        return dict(hole_radius=0.5 * aps.diameter, pitch=aps.pitch, pattern=PATTERNS[aps.pattern])

    a = deck.inclination_rad
    m = mat_index[deck.material]
    main = dict(origin=np.zeros(3), rot=_rot_x(a), length=deck.length, width=deck.width,
                thickness=deck.thickness, material=m, **holes(deck.apertures))
    plates = [main]
    down = np.array([0.0, math.cos(a), -math.sin(a)])  # downhill direction of the main plate
    if deck.feed_length > 0:
        edge = -0.5 * deck.length * down
        plates.append(dict(origin=edge - np.array([0, 0.5 * deck.feed_length, 0]), rot=np.eye(3),
                           length=deck.feed_length, width=deck.width, thickness=deck.thickness,
                           material=m, **holes(None)))
    if deck.discharge_length > 0:
        edge = 0.5 * deck.length * down
        plates.append(dict(origin=edge + np.array([0, 0.5 * deck.discharge_length, 0]),
                           rot=np.eye(3), length=deck.discharge_length, width=deck.width,
                           thickness=deck.thickness, material=m, **holes(None)))
    for st in deck.stack:
        plates.append(dict(main, origin=np.asarray(st.offset, float), **holes(st.apertures)))
    return plates


def deck_walls(deck, mat_index):
    """Plane walls of a deck (dicts for `kernels.deck.DeckGeometry.set_walls`)."""
    m = mat_index[deck.material]
    a = deck.inclination_rad
    down = np.array([0.0, math.cos(a), -math.sin(a)])
    walls = []
    if deck.side_walls:
        walls.append(dict(point=[-0.5 * deck.width, 0, 0], normal=[1, 0, 0], material=m))
        walls.append(dict(point=[0.5 * deck.width, 0, 0], normal=[-1, 0, 0], material=m))
    if deck.end_walls in ("feed", "both"):
        if deck.feed_length > 0:
            p = -0.5 * deck.length * down - np.array([0, deck.feed_length, 0])
            walls.append(dict(point=p, normal=[0, 1, 0], material=m))
        else:
            walls.append(dict(point=-0.5 * deck.length * down, normal=down, material=m))
    if deck.end_walls in ("discharge", "both"):
        if deck.discharge_length > 0:
            p = 0.5 * deck.length * down + np.array([0, deck.discharge_length, 0])
            walls.append(dict(point=p, normal=[0, -1, 0], material=m))
        else:
            walls.append(dict(point=0.5 * deck.length * down, normal=-down, material=m))
    return walls


def plate_corners(plates):
    """(k, 3) corner points (top and bottom faces) of all plates, deck frame [m]."""
    pts = []
    for p in plates:
        R = np.asarray(p["rot"])
        for sx in (-0.5, 0.5):
            for sy in (-0.5, 0.5):
                for z in (0.0, -p["thickness"]):
                    pts.append(p["origin"] + R @ np.array([sx * p["width"], sy * p["length"], z]))
    return np.array(pts)


def deck_peak_speed(motion, corners):
    """Peak speed of any deck point [m/s] (upper bound: amplitudes of all harmonics added)."""
    if motion is None or len(motion.frequency_hz) == 0:
        return 0.0
    w = 2.0 * math.pi * np.asarray(motion.frequency_hz)[:, None]
    rates = np.abs(np.asarray(motion.amplitude)) * w            # (n, 6)
    lever = np.max(np.linalg.norm(corners - np.asarray(motion.centre), axis=1)) if len(corners) else 0
    return float(np.sum(np.linalg.norm(rates[:, :3], axis=1))
                 + np.sum(np.linalg.norm(rates[:, 3:], axis=1)) * lever)


@dataclass(frozen=True)
class TimeStepCheck:
    """How the time step was chosen and checked."""
    dt: float                 # [s] the step used
    rayleigh: float           # [s] Rayleigh step of the smallest sphere
    v_impact_pp: float        # [m/s] assumed largest sphere-sphere impact speed
    v_impact_wall: float      # [m/s] assumed largest sphere-deck impact speed
    t_contact: float          # [s] shortest Hertz contact at those speeds (inf if none)
    steps_per_contact: float  # [-]


def scenario_spheres(sc: Scenario):
    """All spheres at t = 0, free ones and members of clumps and fibres: (material tuple,
    radius (n,), position (n, 3), velocity (n, 3)) [m], [m/s]."""
    from pipeline.templates import quaternion_to_rotation

    P = sc.particles
    mats, rad, pos, vel = [list(P.material)], [P.radius], [P.position], [P.velocity]
    for b in sc.bodies:
        tpl = sc.templates[b.template]
        local, r = tpl.local_spheres()
        arm = local @ quaternion_to_rotation(b.quaternion).T
        mats.append([tpl.material] * len(r))
        rad.append(r)
        pos.append(b.position + arm)
        vel.append(b.velocity + np.cross(np.broadcast_to(b.angular_velocity, arm.shape), arm))
    return (tuple(m for ms in mats for m in ms), np.concatenate(rad),
            np.vstack(pos).reshape(-1, 3), np.vstack(vel).reshape(-1, 3))


#: fraction of a fibre's critical step used (kernels/bond.py measured stable up to 0.25 with
#: bond damping <= 0.7, or <= 0.3 with local damping 0.7: FibreTemplate.critical_time_step)
FIBRE_STEP_FRACTION = 0.25


def choose_time_step(sc: Scenario, plates=()):
    """The time step of a scenario, refused (ConfigError) if it cannot resolve a contact.

    Spheres of every template count (bodies may be fed later). With fibres the step is also at
    most `FIBRE_STEP_FRACTION` of each fibre's critical bond step: a ``rayleigh_fraction`` step
    is cut to it, an explicit ``time_step`` above it is refused.
    """
    from kernels.contact import effective_moduli

    p_mat, p_rad, p_pos, p_vel = scenario_spheres(sc)
    mats = sc.materials
    r_min = {}
    for m, r in zip(p_mat, p_rad):
        r_min[m] = min(r_min.get(m, np.inf), float(r))
    for tpl in sc.templates.values():
        r_min[tpl.material] = min(r_min.get(tpl.material, np.inf),
                                  float(np.min(tpl.local_spheres()[1])))
    t_r = min(rayleigh_step(r, mats[m].density, mats[m].shear_modulus, mats[m].poisson)
              for m, r in r_min.items())
    dt = sc.dem.time_step if sc.dem.time_step is not None else sc.dem.rayleigh_fraction * t_r
    for tpl in sc.templates.values():
        if tpl.kind != "fibre":
            continue
        limit = FIBRE_STEP_FRACTION * tpl.shape.critical_time_step(tpl.youngs_modulus,
                                                                   tpl.shear_modulus)
        if sc.dem.time_step is None:
            dt = min(dt, limit)
        elif dt > limit:
            raise ConfigError("dem.time_step", f"{dt:.3g} s exceeds {FIBRE_STEP_FRACTION:g} of "
                              f"the critical bond step of fibre {tpl.name}: use <= {limit:.3g} s")
    corners = plate_corners(plates) if len(plates) else np.zeros((0, 3))
    v_deck = deck_peak_speed(sc.deck.motion if sc.deck else None, corners)
    v0 = float(np.max(np.linalg.norm(p_vel, axis=1))) if len(p_rad) else 0.0
    tops = [p_pos[:, 2] + p_rad, corners[:, 2]]
    top = float(np.max(np.concatenate(tops))) if len(p_rad) + len(corners) else 0.0
    bottom = (float(np.min(corners[:, 2])) if len(corners)
              else float(np.min(p_pos[:, 2] - p_rad)) if len(p_rad) else top)
    if sc.dem.domain_min is not None:
        bottom = min(bottom, float(sc.dem.domain_min[2]))
    g = float(np.linalg.norm(sc.dem.gravity))
    v_ff = math.sqrt(2.0 * g * max(top - bottom, 0.0))
    v_p = v0 + v_ff + v_deck
    v_pp, v_w = 2.0 * v_p, v_p + v_deck
    t_c = math.inf
    names = sorted(r_min)
    for i, a in enumerate(names):
        ma, ra = mats[a], r_min[a]
        mass_a = sphere_mass(ra, ma.density)
        for b in names[i:]:
            mb, rb = mats[b], r_min[b]
            Es, _ = effective_moduli(ma.youngs_modulus, ma.poisson, mb.youngs_modulus, mb.poisson)
            mass_b = sphere_mass(rb, mb.density)
            if v_pp > 0:
                t_c = min(t_c, hertz_impact(mass_a * mass_b / (mass_a + mass_b),
                                            ra * rb / (ra + rb), Es, v_pp)[2])
        if sc.deck is not None and v_w > 0:
            md = mats[sc.deck.material]
            Es, _ = effective_moduli(ma.youngs_modulus, ma.poisson, md.youngs_modulus, md.poisson)
            t_c = min(t_c, hertz_impact(mass_a, ra, Es, v_w)[2])
    steps = t_c / dt
    need = sc.dem.min_steps_per_contact
    if steps < need:
        key = "dem.time_step" if sc.dem.time_step is not None else "dem.rayleigh_fraction"
        raise ConfigError(key, f"unstable time step: {dt:.3g} s gives {steps:.1f} steps per Hertz "
                          f"contact (t_c = {t_c:.3g} s at impact speeds up to {max(v_pp, v_w):.3g}"
                          f" m/s), need >= {need:g}: use a step <= {t_c / need:.3g} s")
    if sc.dem.output_interval < dt:
        raise ConfigError("dem.output_interval", f"{sc.dem.output_interval:g} s is shorter than "
                          f"the time step {dt:.3g} s")
    return TimeStepCheck(dt, t_r, v_pp, v_w, t_c, steps)


def check_scenario(sc: Scenario):
    """All checks that need no Taichi (deck layout, periodic width, time step); raises
    ConfigError."""
    idx = {m: k for k, m in enumerate(sc.materials)}
    plates = deck_plates(sc.deck, idx) if sc.deck else []
    if len(plates) > 6:
        raise ConfigError("deck.stack", f"at most 6 plate segments in all, got {len(plates)}")
    check_period(sc)
    return choose_time_step(sc, plates)


def grid_sizes(sc: Scenario):
    """(largest sphere radius [m], Verlet skin [m]) of a scenario, template spheres included."""
    _, all_r, _, _ = scenario_spheres(sc)
    radii = [all_r] + [t.local_spheres()[1] for t in sc.templates.values()]
    r_max = float(np.max(np.concatenate(radii)))
    return r_max, (sc.dem.skin if sc.dem.skin is not None else 0.2 * r_max)


def check_period(sc: Scenario):
    """ConfigError("deck.width") when a periodic width holds fewer than 3 neighbour cells
    (2 x largest radius + skin each): the minimum image must be unique."""
    if sc.deck is None or not sc.deck.periodic_width:
        return
    r_max, skin = grid_sizes(sc)
    cell = 2.0 * r_max + skin
    if sc.deck.width < 3.0 * cell * (1.0 - 1e-12):
        raise ConfigError("deck.width", f"{sc.deck.width:g} m is too narrow for a periodic width: "
                          f"at least 3 neighbour cells of {cell:.4g} m (2 x largest sphere radius "
                          f"+ skin), {3 * cell:.4g} m")


# ---------------------------------------------------------------------------- simulation
class Simulation:
    """A scenario ready to run: engine built, spheres and deck uploaded.

    Parameters
    ----------
    sc : Scenario
    capacity : int or None
        Sphere capacity, members of clumps and fibres included (default: the scenario's
        count). Give room here for particles inserted during the run (`insert`, `add_feed`).
    pair_capacity : int or None
        Initial neighbour-list storage (default 16 per sphere); it grows when too small.
    body_capacity, bond_capacity : int or None
        Most clumps alive at once and most fibre bonds (default: the scenario's counts).
    regions : sequence of (3,) points or None
        Extra points the neighbour grid must cover (e.g. the corners of a feed box).
    motion_margin : float or None
        Room [m] left around the deck for its motion (default: the sum of the scenario motion's
        translation amplitudes). Runs given the same margin share one grid.

    Attributes
    ----------
    engine : kernels.engine.Engine
        Clump and fibre hooks are installed by `pipeline.bodies.Bodies` when the first body
        exists (``engine.force_hooks``, ``engine.integrate_hooks``).
    bodies : pipeline.bodies.Bodies
    records : dict id -> pipeline.bodies.ParticleRecord
        Every particle ever inserted (see `particle_table`).
    time : float
        Current simulated time [s].
    step_info : TimeStepCheck

    Particle API (for studies)
    --------------------------
    ``insert(species, positions, ...)``, ``insert_random(species, count, box_min, box_max, ...)``
    and ``add_feed(times, species, count, box_min, box_max, ...)`` add particles;
    ``remove(ids)`` freezes them; ``particle_table()`` gives id -> kind, species, material,
    mass; ``snapshot()`` the rows of the current state. ``host_state()`` /
    ``restore_host_state()`` carry the host side through a checkpoint (`pipeline.checkpoint`).
    """

    def __init__(self, sc: Scenario, capacity=None, pair_capacity=None, body_capacity=None,
                 bond_capacity=None, regions=None, radii=None, motion_margin=None):
        from kernels.contact import damping_beta, effective_moduli
        from kernels.engine import Engine
        from kernels.neighbour import two_level_split

        self.sc = sc
        names = list(sc.materials)
        self.mat_index = {m: k for k, m in enumerate(names)}
        self.plates = deck_plates(sc.deck, self.mat_index) if sc.deck else []
        self.walls = deck_walls(sc.deck, self.mat_index) if sc.deck else []
        check_period(sc)
        #: periodic width W [m] across x (0 = side walls or open sides; see the module docstring)
        self.period = float(sc.deck.width) if sc.deck is not None and sc.deck.periodic_width else 0.0
        self.step_info = choose_time_step(sc, self.plates)
        self.dt = self.step_info.dt
        P = sc.particles
        self.regions = list(regions or [])
        self.motion_margin = motion_margin
        _, all_r, _, _ = scenario_spheres(sc)
        r_max, skin = grid_sizes(sc)
        lo, hi = self._domain(r_max)
        self.domain = (lo, hi)   # the engine's box [m]; spheres below lo[2] are frozen
        small = 0.0
        if sc.dem.neighbour_grid == "auto":
            small = two_level_split(np.concatenate([all_r, np.asarray(radii if radii is not None else [], float)]),
                                    skin, r_max)
        self.engine = Engine(max(capacity or len(all_r), 1), lo, hi, r_max, skin=skin,
                             clamp_normal_force=sc.dem.clamp_normal_force,
                             rolling_model=sc.dem.rolling_model, resort_every=sc.dem.resort_every,
                             pair_capacity=pair_capacity, period_x=self.period or None,
                             small_radius=small)
        M = len(names)
        tabs = {k: np.zeros((M, M)) for k in ("E", "G", "beta", "mu", "mu_r", "gamma")}
        for i, a in enumerate(names):
            for j, b in enumerate(names):
                ma, mb = sc.materials[a], sc.materials[b]
                E, G = effective_moduli(ma.youngs_modulus, ma.poisson, mb.youngs_modulus,
                                        mb.poisson)
                tabs["E"][i, j], tabs["G"][i, j] = E, G
                it = sc.interactions.get(frozenset((a, b)))
                if it is not None:
                    tabs["beta"][i, j] = damping_beta(it.restitution)
                    tabs["mu"][i, j] = it.friction
                    tabs["mu_r"][i, j] = it.rolling_friction
                    tabs["gamma"][i, j] = it.surface_energy
        # JKR cohesion acts between spheres only: deck contacts ignore gamma (kernels.engine)
        try:
            self.engine.set_pair_table(tabs["E"], tabs["G"], tabs["beta"], tabs["mu"],
                                       tabs["mu_r"], tabs["gamma"])
        except ValueError as err:  # JKR range beyond the skin
            raise ConfigError("dem.skin", str(err)) from None
        self.engine.deck.set_plates([dict(p, width=PERIODIC_PLATE_WIDTH) for p in self.plates]
                                    if self.period else self.plates)
        self.engine.deck.set_walls(self.walls)
        self.engine.set_gravity(sc.dem.gravity)
        self.motion = sc.deck.motion if sc.deck else None
        if self.motion is not None:
            self.engine.set_deck_centre(self.motion.centre)
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                for z in (lo[2], hi[2])])
            self.engine.deck_lever = float(np.max(np.linalg.norm(corners - self.motion.centre,
                                                                 axis=1)))
        dens = np.array([sc.materials[m].density for m in P.material])
        mass = dens * 4.0 / 3.0 * np.pi * P.radius**3
        self.engine.set_particles(pos=P.position, vel=P.velocity, omega=P.angular_velocity,
                                  radius=P.radius, inv_mass=1.0 / mass,
                                  inv_inertia=1.0 / (0.4 * mass * P.radius**2),
                                  mat=np.array([self.mat_index[m] for m in P.material],
                                               dtype=np.int32).reshape(-1))
        self.time = 0.0
        self.step_count = 0
        self._update_pose(0.0)
        self._init_bodies(sc, body_capacity, bond_capacity)

    def _domain(self, r_max):
        sc = self.sc
        if sc.dem.domain_min is not None:
            return sc.dem.domain_min, sc.dem.domain_max
        _, rad, pos, _ = scenario_spheres(sc)
        pts = [pos - rad[:, None], pos + rad[:, None]] + [np.asarray(b, float).reshape(1, 3)
                                                          for b in self.regions]
        if self.plates:
            pts.append(plate_corners(self.plates))
        pts = np.vstack(pts)
        margin = 4.0 * r_max
        if self.motion_margin is not None:
            margin += self.motion_margin
        elif self.sc.deck is not None and self.sc.deck.motion is not None:
            margin += float(np.sum(np.abs(self.sc.deck.motion.amplitude[:, :3])))
        lo = pts.min(axis=0) - margin
        hi = pts.max(axis=0) + margin
        lo[2] -= 4.0 * r_max  # room below the deck before spheres are frozen
        return lo, hi

    def _update_pose(self, t):
        if self.motion is None:
            return
        q = self.motion.displacement(t)
        qd = self.motion.velocity(t)
        self.engine.set_deck_pose(theta=q[3:], u=q[:3], du=qd[:3], w=qd[3:])

    # ------------------------------------------------------------------ particles
    def _init_bodies(self, sc, body_capacity, bond_capacity):
        from pipeline.bodies import Bodies, ParticleRecord

        P = sc.particles
        n_clumps = sum(sc.templates[b.template].kind in ("clump", "root") for b in sc.bodies)
        n_bonds = sum(sc.templates[b.template].shape.count - 1 for b in sc.bodies
                      if sc.templates[b.template].kind == "fibre")
        self.bodies = Bodies(self.engine, sc.templates, self.mat_index,
                             max(body_capacity or n_clumps, 1), max(bond_capacity or n_bonds, 1),
                             sc.dem.local_damping)
        if self.bodies.bf is not None and self.period:   # bonds by nearest image (compile-time)
            self.bodies.bf.periodic = True
            self.bodies.bf.period[None] = self.period
        species = P.species or P.material
        self.records = {}
        self._sphere_id = []   # particle id of each sphere pid
        for k in range(len(P)):
            m = sphere_mass(P.radius[k], sc.materials[P.material[k]].density)
            self.records[k] = ParticleRecord(k, "sphere", species[k], P.material[k], m,
                                             np.array([k]))
            self._sphere_id.append(k)
        self._next_id = len(P)
        self._dropped = set()
        self._frozen_seen = None   # the engine's frozen count at the last full accounting check
        self._quiet = self._quiet_region = None   # `nothing_to_report`'s kernel and its region
        self._feeds = []
        for b in sc.bodies:
            self._add_one(sc.templates[b.template], b.position, b.quaternion, b.velocity,
                          b.angular_velocity, b.clamped_links)

    def _add_one(self, tpl, X, q, V, W, clamped=()):
        if tpl.kind == "sphere":
            return self.insert_spheres([tpl.name], [tpl.material], [tpl.radius], [X], [V], [W])[0]
        pid = self._next_id
        rec = self.bodies.add(tpl, X, q, V, W, pid, clamped)
        self._sphere_id += [pid] * len(rec.pids)
        self.records[pid] = rec
        self._next_id += 1
        return pid

    def insert_spheres(self, species, materials, radii, positions, velocities=None,
                       angular_velocities=None):
        """Insert free spheres of any radii now, in one upload; return their ids.

        species, materials : (k,) names; radii (k,) [m]; positions (k, 3) [m]; velocities,
        angular_velocities (k, 3) [m/s], [rad/s] (default 0). No overlap check.
        """
        from pipeline.bodies import ParticleRecord

        r = np.asarray(radii, float).reshape(-1)
        k = len(r)
        if self.engine.state.n + k > self.engine.state.capacity:
            raise ValueError(f"insert: {k} spheres exceed the sphere capacity "
                             f"{self.engine.state.capacity}: pass a larger capacity")
        m = np.array([sphere_mass(ri, self.sc.materials[mi].density) for ri, mi in zip(r, materials)])
        zero = np.zeros((k, 3))
        row0 = self.engine.append_particles(
            pos=np.asarray(positions, float).reshape(k, 3),
            vel=zero if velocities is None else np.asarray(velocities, float).reshape(k, 3),
            omega=zero if angular_velocities is None else np.asarray(angular_velocities, float).reshape(k, 3),
            radius=r, inv_mass=1.0 / m, inv_inertia=1.0 / (0.4 * m * r**2),
            mat=np.array([self.mat_index[mi] for mi in materials], dtype=np.int32))
        ids = list(range(self._next_id, self._next_id + k))
        for i, pid in enumerate(ids):
            self.records[pid] = ParticleRecord(pid, "sphere", species[i], materials[i], float(m[i]),
                                               np.array([row0 + i]))
        self._sphere_id += ids
        self._next_id += k
        return ids

    def add(self, tpl, position, orientation=(1.0, 0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0),
            angular_velocity=(0.0, 0.0, 0.0)):
        """Insert one particle of the template object ``tpl`` (a `BodyTemplate`, also one not in
        the scenario's templates, e.g. a sphere of any radius) now; return its id. Centre of
        mass at ``position`` [m], template-frame orientation (w, x, y, z). No overlap check."""
        n_sph = len(tpl.local_spheres()[1])
        if self.engine.state.n + n_sph > self.engine.state.capacity:
            raise ValueError(f"insert: {tpl.name} ({n_sph} spheres) exceeds the sphere capacity "
                             f"{self.engine.state.capacity}: pass a larger capacity")
        return self._add_one(tpl, *(np.asarray(a, float) for a in (position, orientation, velocity,
                                                                   angular_velocity)))

    def _template(self, species):
        if species not in self.sc.templates:
            raise ConfigError("species", f"unknown template {species!r}; defined: "
                              f"{', '.join(self.sc.templates) or 'none'}")
        return self.sc.templates[species]

    def insert(self, species, positions, orientations=None, velocities=None,
               angular_velocities=None):
        """Insert particles of template ``species`` now; return their ids.

        positions (k, 3) centres of mass [m]; orientations (k, 4) quaternions (w, x, y, z) of
        the template frame (default identity); velocities, angular_velocities (k, 3) [m/s],
        [rad/s] (default 0). No overlap check (see `insert_random`). Raises ValueError when a
        capacity (spheres, bodies, bonds) would be exceeded.
        """
        tpl = self._template(species)
        pos = np.asarray(positions, float).reshape(-1, 3)
        k = len(pos)
        q = (np.tile([1.0, 0, 0, 0], (k, 1)) if orientations is None
             else np.asarray(orientations, float).reshape(k, 4))
        v = np.zeros((k, 3)) if velocities is None else np.asarray(velocities, float).reshape(k, 3)
        w = (np.zeros((k, 3)) if angular_velocities is None
             else np.asarray(angular_velocities, float).reshape(k, 3))
        n_sph = len(tpl.local_spheres()[1])
        if self.engine.state.n + k * n_sph > self.engine.state.capacity:
            raise ValueError(f"insert: {k} x {species} ({n_sph} spheres each) exceed the sphere "
                             f"capacity {self.engine.state.capacity}: pass a larger capacity")
        return [self._add_one(tpl, pos[i], q[i], v[i], w[i]) for i in range(k)]

    def insert_random(self, species, count, box_min, box_max, seed=0, velocity=(0, 0, 0),
                      orientation="random"):
        """Insert ``count`` particles of ``species`` at random places in the box where their
        bounding spheres overlap no live sphere (random sequential addition,
        numpy default_rng(seed)); random orientations are uniform. Returns the ids, or raises
        ConfigError("feed", ...) when the box is too full."""
        from pipeline.scenario import random_box, random_quaternions

        tpl = self._template(species)
        rb = tpl.bounding_radius
        lo, hi = np.asarray(box_min, float), np.asarray(box_max, float)
        ob_p, ob_r = self.obstacles(lo, hi, rb)
        p, _ = random_box(count, rb, rb, lo, hi, seed, "feed", ob_p if len(ob_r) else None,
                          list(ob_r) if len(ob_r) else None)
        rng = np.random.default_rng([seed, 1])
        q = random_quaternions(rng, count) if orientation == "random" else None
        return self.insert(species, p, q, np.tile(np.asarray(velocity, float), (count, 1)))

    def obstacles(self, lo, hi, reach):
        """Live spheres that a particle reaching ``reach`` [m] from a centre in the box [lo, hi]
        could overlap: (centres (j, 3), radii (j,)) [m]; on a periodic width their images
        across x are included."""
        d = self.engine.state.download("pos", "radius", "alive")
        live = d["alive"] > 0
        pos, rad = d["pos"][live], d["radius"][live]
        if self.period:
            pos, rad = periodic_images(pos, rad, self.period)
        reach = float(reach) + rad[:, None]
        near = np.all(pos > np.asarray(lo) - reach, axis=1) & np.all(pos < np.asarray(hi) + reach,
                                                                     axis=1)
        return pos[near], rad[near]

    def add_feed(self, times, species, count, box_min, box_max, velocity=(0, 0, 0), seed=0,
                 orientation="random"):
        """Schedule insertions: at each time in ``times`` [s] (to the nearest step), `insert_random`
        ``count`` particles of ``species`` in the box (seed + k for the k-th insertion). The ids
        inserted are appended to ``feed_ids`` as (time, ids)."""
        for k, t in enumerate(sorted(float(t) for t in times)):
            step = max(int(round(t / self.dt)), self.step_count)
            self._feeds.append((step, species, int(count), box_min, box_max, velocity, seed + k,
                                orientation))
        self._feeds.sort(key=lambda f: f[0])
        if not hasattr(self, "feed_ids"):
            self.feed_ids = []

    def _run_feeds(self):
        while self._feeds and self._feeds[0][0] <= self.step_count:
            _, sp, cnt, lo, hi, v, seed, ori = self._feeds.pop(0)
            self.feed_ids.append((self.time, self.insert_random(sp, cnt, lo, hi, seed, v, ori)))

    def remove(self, ids, keep_rows=False):
        """Freeze particles (e.g. those that left the screen) so they cost nothing: their spheres
        leave the contact search and the integration, a clump leaves the body arrays and a
        fibre's bonds are cut. With ``keep_rows`` their last state stays in the output rows;
        otherwise they have no more rows."""
        rows = []
        clumps = []
        for i in ids:
            rec = self.records[int(i)]
            if not rec.alive:
                continue
            rec.alive = False
            if rec.kind == "clump":
                clumps.append(rec.id)
            elif rec.kind == "fibre":
                self.bodies.cut_bonds(rec)
            rows.append(rec.pids)
            if not keep_rows:
                self._dropped.add(rec.id)
        if clumps:
            self.bodies.remove_clumps(clumps)
        if rows:
            self.engine.set_alive(self.bodies.row_map()[np.concatenate(rows)], 0)

    def rows_of(self, pid):
        """Current engine rows of particle ``pid``'s spheres (member / link order)."""
        return self.bodies.row_map()[self.records[int(pid)].pids]

    def particle_table(self):
        """pandas DataFrame, one row per particle ever inserted: id, kind (sphere | clump |
        fibre), species, material, "mass [kg]", active (False once removed or frozen)."""
        import pandas as pd

        alive = self.engine.state.alive.to_numpy()[self.bodies.row_map()]  # by pid
        recs = sorted(self.records.values(), key=lambda r: r.id)
        return pd.DataFrame({
            "id": np.array([r.id for r in recs], np.int64),
            "kind": [r.kind for r in recs], "species": [r.species for r in recs],
            "material": [r.material for r in recs],
            "mass [kg]": np.array([r.mass for r in recs]),
            "active": [bool(r.alive and alive[r.pids].all()) for r in recs]})

    def host_state(self):
        """The host side of this simulation as plain arrays (no pickles; `pipeline.checkpoint`):
        particle records (ragged pids as flat arrays + sizes, strings as str arrays), the
        sphere -> particle id map, the next id, the dropped ids, pending feeds and ``feed_ids``,
        and the `Bodies` state under ``bodies.``."""
        from pipeline.bodies import _flat

        recs = list(self.records.values())   # dict order kept
        out = {"rec_id": np.array([r.id for r in recs], np.int64),
               "rec_kind": np.array([r.kind for r in recs], str),
               "rec_species": np.array([r.species for r in recs], str),
               "rec_material": np.array([r.material for r in recs], str),
               "rec_mass": np.array([r.mass for r in recs], float),
               "rec_sizes": np.array([len(r.pids) for r in recs], np.int64),
               "rec_pids": _flat([r.pids for r in recs]),
               "rec_bonds": np.array([r.bonds for r in recs], np.int64).reshape(-1, 2),
               "rec_alive": np.array([r.alive for r in recs], bool),
               "sphere_id": np.asarray(self._sphere_id, np.int64),
               "next_id": np.array(self._next_id, np.int64),
               "dropped": np.array(sorted(self._dropped), np.int64)}
        f = self._feeds   # (step, species, count, box_min, box_max, velocity, seed, orientation)
        out.update({"feed_step": np.array([e[0] for e in f], np.int64),
                    "feed_species": np.array([e[1] for e in f], str),
                    "feed_count": np.array([e[2] for e in f], np.int64),
                    "feed_box_min": np.array([e[3] for e in f], float).reshape(-1, 3),
                    "feed_box_max": np.array([e[4] for e in f], float).reshape(-1, 3),
                    "feed_velocity": np.array([e[5] for e in f], float).reshape(-1, 3),
                    "feed_seed": np.array([e[6] for e in f], np.int64),
                    "feed_orientation": np.array([e[7] for e in f], str)})
        done = getattr(self, "feed_ids", None)
        out["fed"] = np.array(done is not None)
        done = done or []
        out["fed_time"] = np.array([t for t, _ in done], float)
        out["fed_sizes"] = np.array([len(ids) for _, ids in done], np.int64)
        out["fed_ids"] = _flat([ids for _, ids in done])
        out.update({f"bodies.{k}": v for k, v in self.bodies.state().items()})
        return out

    def restore_host_state(self, data):
        """Overwrite the host state with a `host_state` of a simulation of the same scenario
        (it replaces the records, bodies and pending feeds this one was built with)."""
        from pipeline.bodies import ParticleRecord, _split

        pids = _split(data["rec_pids"], data["rec_sizes"])
        self.records = {}
        for k, i in enumerate(data["rec_id"]):
            self.records[int(i)] = ParticleRecord(
                int(i), str(data["rec_kind"][k]), str(data["rec_species"][k]),
                str(data["rec_material"][k]), float(data["rec_mass"][k]), pids[k],
                tuple(int(b) for b in data["rec_bonds"][k]), bool(data["rec_alive"][k]))
        self._sphere_id = [int(i) for i in data["sphere_id"]]
        self._next_id = int(data["next_id"])
        self._dropped = {int(i) for i in data["dropped"]}
        self._frozen_seen = None
        self._feeds = [(int(s), str(sp), int(c), lo, hi, v, int(seed), str(o)) for
                       s, sp, c, lo, hi, v, seed, o in
                       zip(data["feed_step"], data["feed_species"], data["feed_count"],
                           np.array(data["feed_box_min"], float),
                           np.array(data["feed_box_max"], float),
                           np.array(data["feed_velocity"], float), data["feed_seed"],
                           data["feed_orientation"])]
        if bool(data["fed"]):
            ids = _split(data["fed_ids"], data["fed_sizes"])
            self.feed_ids = [(float(t), [int(i) for i in a])
                             for t, a in zip(data["fed_time"], ids)]
        elif hasattr(self, "feed_ids"):
            del self.feed_ids
        self.bodies.restore({k[len("bodies."):]: v for k, v in data.items()
                             if k.startswith("bodies.")}, self.records)

    def advance(self, n_steps):
        """Advance n_steps steps of dt (feeds insert at their steps)."""
        from kernels.engine import POSE_ROWS

        eng = self.engine
        dt = self.dt
        left = int(n_steps)
        while left > 0:
            self._run_feeds()
            chunk = min(left, POSE_ROWS)
            if self._feeds:
                chunk = max(1, min(chunk, self._feeds[0][0] - self.step_count))
            left -= chunk
            t = (self.step_count + np.arange(chunk)) * dt
            if self.motion is not None:
                # deck poses of a chunk of steps at once: rows (theta, u, du, w)
                q = self.motion.displacement(t)
                qd = self.motion.velocity(t)
                poses = np.hstack([q[:, 3:], q[:, :3], qd[:, :3], qd[:, 3:]])
            else:
                poses = np.tile(eng.pose, (chunk, 1))
            eng.advance(self.time, dt, poses)
            self.step_count += chunk
            self.time = self.step_count * dt
        self._run_feeds()
        below = self.bodies.clumps_below(eng.kill_z)
        if below:  # clumps that fell out of the domain: frozen like free spheres are
            self.remove(below, keep_rows=True)
            self._frozen_seen = None   # the accounting has news (`nothing_to_report`)

    def nothing_to_report(self, pose, region):
        """True when the accounting's check can find no event now (`kernels.region`): nothing
        frozen since the last call that returned False (the engine's spheres below the domain
        floor, the clumps `advance` froze there), and every live free sphere and clump centre
        inside the quiet region. One kernel launch instead of reading every particle's state.

        Parameters
        ----------
        pose : (centre (3,), R (3, 3), u (3,)) of the deck now (`pipeline.accounting.deck_pose`)
        region : (lo, hi, origin, rot, half_len, half_wid, thick, end_y) in the deck frame
            (`pipeline.accounting.Detector.quiet_region`; the same object while it holds)
        """
        from kernels.region import QuietTest

        eng = self.engine
        if self._quiet is None:
            cf = self.bodies.cf
            self._quiet = QuietTest(eng.state, cf.X if cf is not None else eng.state.pos, eng.frozen)
        if region is not self._quiet_region:
            self._quiet.set_region(*region)
            self._quiet_region = region
        if self._frozen_seen is not None:
            c, R, u = pose
            if self._quiet.count(eng.state.n, len(self.bodies.body_ids),
                                 np.concatenate([c, np.ravel(R), u]), self._frozen_seen) == 0:
                return True
        self._frozen_seen = int(eng.frozen[None])
        return False

    def by_id(self, *names):
        """Arrays of the named per-sphere fields ordered by sphere (pid: the arrays are re-sorted
        in space now and then, so raw field index != pid). One array, or a tuple for several.
        For plain scenarios pid = particle id; `sphere_ids` maps pid -> particle id."""
        st = self.engine.state
        d = st.download("pid", *names)
        order = np.argsort(d["pid"], kind="stable")
        out = tuple(d[k][order] for k in names)
        return out[0] if len(out) == 1 else out

    @property
    def sphere_ids(self):
        """(n,) particle id of each sphere, indexed by pid."""
        return np.asarray(self._sphere_id, np.int64)

    def snapshot(self):
        """Rows of the current state, one per free sphere and per body: dict of column -> array,
        sorted by id (a clump's row is its centre of mass, a fibre's its mass-weighted mean);
        beside the output columns, ``alive`` (int32): 0 for a particle any of whose spheres
        the engine froze (e.g. below the domain floor)."""
        st = self.engine.state
        r = st.rows()  # columns: pid, body, pos, vel, omega, alive, chain
        pid = r[:, 0].astype(np.int64)
        pos, vel, om = r[:, 2:5], r[:, 5:8], r[:, 8:11]
        keep = r[:, 1] < 0                       # clump members: their body's row instead
        if self.bodies.fibres:
            keep &= r[:, 12] < 0
        owner = self.sphere_ids[pid]
        dead = np.bincount(owner, r[:, 11] == 0, minlength=len(self.records)) > 0   # by particle id
        ids = owner[keep]
        row_of = np.empty(len(pid), np.int64)
        row_of[pid] = np.arange(len(pid))
        if self.period and self.bodies.fibres:
            pos = self._join_fibres(pos, row_of)
        cols = [pos[keep], vel[keep], om[keep]]
        if self._dropped:
            m = ~np.isin(ids, list(self._dropped))
            ids, cols = ids[m], [c[m] for c in cols]
        b_ids, bX, bV, bW = self.bodies.rows(pos, vel, om, self._dropped, row_of)
        if len(b_ids):
            ids = np.concatenate([ids, b_ids])
            cols = [np.vstack([c, b]) for c, b in zip(cols, (bX, bV, bW))]
        order = np.argsort(ids, kind="stable")
        out = {"time": np.full(len(ids), self.time), "id": ids[order].astype(np.int64)}
        flat = np.hstack(cols)[order]
        if self.period:
            flat[:, 0] = wrap_x(flat[:, 0], self.period)
        for k, name in enumerate(PARQUET_COLUMNS[2:]):
            out[name] = flat[:, k].copy()
        out["alive"] = (~dead[out["id"]]).astype(np.int32)
        return out

    def _join_fibres(self, pos, row_of):
        """Engine-row positions (n, 3) with each fibre's spheres moved by whole periods so that
        consecutive links are nearest images (a fibre straddling the periodic boundary in one
        piece: its mean is its centre of mass)."""
        fib = self.bodies.fibres
        rows = row_of[np.concatenate([r.pids for r in fib])]
        start = np.concatenate([[0], np.cumsum([len(r.pids) for r in fib])[:-1]])
        W = self.period
        step = np.diff(pos[rows, 0], prepend=0.0)
        jump = -W * np.round(step / W)
        jump[start] = 0.0
        shift = np.cumsum(jump)
        shift -= np.repeat(shift[start], [len(r.pids) for r in fib])
        out = pos.copy()
        out[rows, 0] += shift
        return out

    def run(self, progress=False, on_output=None):
        """Run the whole scenario; return a pandas DataFrame with `PARQUET_COLUMNS`.

        Rows at t = 0 and every ``output_interval`` (to the nearest step) up to ``duration``.
        ``on_output(sim)`` is called at each output time (e.g. to write VTK).
        """
        import pandas as pd

        sc = self.sc
        n_total = int(round(sc.dem.duration / self.dt))
        every = max(1, int(round(sc.dem.output_interval / self.dt)))
        frames = [self.snapshot()]
        if on_output:
            on_output(self)
        t_wall = time.perf_counter()
        last = t_wall
        done = 0
        while done < n_total:
            k = min(every, n_total - done)
            self.advance(k)
            done += k
            frames.append(self.snapshot())
            if on_output:
                on_output(self)
            if progress and (time.perf_counter() - last >= 1.0 or done == n_total):
                last = time.perf_counter()
                frac = done / n_total
                el = time.perf_counter() - t_wall
                eta = el / frac * (1 - frac) if frac > 0 else 0
                sys.stderr.write(f"\r  DEM {100 * frac:5.1f} %  t = {self.time:.4g} s  "
                                 f"elapsed {el:.0f} s  eta {eta:.0f} s ")
                sys.stderr.flush()
        if progress:
            sys.stderr.write("\n")
        cols = {c: np.concatenate([f[c] for f in frames]) for c in PARQUET_COLUMNS}
        return pd.DataFrame(cols, columns=PARQUET_COLUMNS)


def write_vtk(path, sim):
    """Write the live spheres of ``sim`` (members of clumps and fibres too; ``id`` = the particle
    they belong to) as a legacy-VTK polydata file (ParaView: Glyph by radius)."""
    from pipeline.output import write_text

    st = sim.engine.state
    d = st.download("pid", "pos", "vel", "radius", "alive")
    live = d["alive"] > 0
    d = {k: v[live] for k, v in d.items()}
    d["pid"] = sim.sphere_ids[d["pid"]]
    n = len(d["pid"])
    lines = ["# vtk DataFile Version 3.0", f"screenlab DEM t={sim.time:.9g}", "ASCII",
             "DATASET POLYDATA", f"POINTS {n} double"]
    lines += [f"{p[0]:.9g} {p[1]:.9g} {p[2]:.9g}" for p in d["pos"]]
    lines += [f"VERTICES {n} {2 * n}"] + [f"1 {i}" for i in range(n)]
    lines += [f"POINT_DATA {n}", "SCALARS radius double 1", "LOOKUP_TABLE default"]
    lines += [f"{r:.9g}" for r in d["radius"]]
    lines += ["SCALARS id int 1", "LOOKUP_TABLE default"] + [str(int(i)) for i in d["pid"]]
    lines += ["VECTORS velocity double"] + [f"{v[0]:.9g} {v[1]:.9g} {v[2]:.9g}" for v in d["vel"]]
    write_text(path, "\n".join(lines) + "\n")


def run_scenario(sc: Scenario, out_dir, config_path=None, progress=False, vtk=False):
    """Run a scenario and write DIR/particles.parquet (atomically), config copy and hash.

    Returns the DataFrame of recorded rows.
    """
    from pathlib import Path

    from pipeline.output import write_json, write_parquet, write_provenance, write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sim = Simulation(sc)
    if vtk:
        (out / "vtk").mkdir(exist_ok=True)
        counter = [0]

        def hook(s):
            write_vtk(out / "vtk" / f"particles_{counter[0]:06d}.vtk", s)
            counter[0] += 1
    else:
        hook = None
    t0 = time.perf_counter()
    frame = sim.run(progress=progress, on_output=hook)
    wall = time.perf_counter() - t0
    write_parquet(out / "particles.parquet", frame)
    info = sim.step_info
    extra = {"dem": {"time_step_s": info.dt, "rayleigh_step_s": info.rayleigh,
                     "steps_per_contact": info.steps_per_contact,
                     "impact_speed_assumed_m_s": max(info.v_impact_pp, info.v_impact_wall),
                     "steps": sim.step_count, "spheres": sim.engine.state.n,
                     "particles": len(sim.records),
                     "wall_time_s": wall, "list_builds": sim.engine.nb.builds,
                     "list_grows": sim.engine.nb.grows}}
    if config_path is not None:
        write_provenance(out, config_path, extra)
    else:
        import hashlib
        write_text(out / "config.yaml", sc.text)
        extra["config_sha256"] = hashlib.sha256(sc.text.encode()).hexdigest()
        write_json(out / "provenance.json", extra)
    return frame
