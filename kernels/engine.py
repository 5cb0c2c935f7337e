"""The DEM step: contacts (each pair once, summed into both spheres), deck contacts,
integration of free spheres.

Integration contract (shared with the clump and bond kernels, ``kernels/clump.py``,
``kernels/bond.py``), one step of length dt:

(a)+(b) ``contacts``: force[i], torque[i] are *overwritten* with the sum of all contact forces
        on sphere i and their torques about i's centre (sphere-sphere from the half list, each
        pair once: summed straight into the lower-indexed sphere, and into the other if it lies
        in the same block of ``pair_block`` spheres, else gathered by it from the pair buffer,
        `Engine._pair_sweep`; then deck
        plates/walls). No float atomics, and blocks fixed by the sphere indices: results do not
        depend on the thread count. The rolling-resistance torques are summed apart and, for a
        sphere with two or more of them, the sum is capped so it cannot reverse the spin within
        the step (``kernels.contact.rolling_total``) before it joins torque[i]. Deck seams count
        each shared plate edge once (``kernels.deck``).
(c)     bond forces of fibres (``body_steps.forces_func``) and ``force_hooks``: callables
        ``hook(engine, t, dt)``, *add* into force/torque.   <-- BOND CALL POINT
(d)+(e) ``integrate``: semi-implicit Euler for free spheres (body < 0, inv_mass > 0):
        v += (F/m + g) dt, x += v dt, w += T/I dt (without bonds, in the contact loop right
        after the sphere's sum: no other sum reads it). Gravity is applied as an acceleration by
        each integrator, because the member masses of an overlapping clump do not add up to the
        clump's mass. Spheres with body >= 0 are skipped here:
        clumps (``body_steps.integrate_func``) and ``integrate_hooks`` (``hook(engine, t, dt)``)
        gather member forces to the body, integrate it (adding g) and scatter member
        pos/vel/omega. ``body_steps`` runs inside the one step kernel launch; hooks are
        Python callables between separate launches.
        After the hooks, the engine tracks member displacements for the Verlet rebuild.
        <-- CLUMP CALL POINT
Spatial re-sort: with clumps or fibres present the arrays are re-sorted only if
``permute_hooks`` are registered; each gets ``(engine, new_index)`` with
``new_index[old] = new`` right after the permutation.

Cohesion: sphere pairs whose materials have a surface energy gamma > 0 use the JKR law
(``kernels.contact.jkr_hertz_mindlin``), attractive out to a small gap delta_c. While no pair is
cohesive (``cohesion_reach == 0``) the step kernel is compiled with the Hertz-Mindlin loop alone
(a compile-time switch: same code, speed and results, bitwise, as before cohesion existed);
otherwise a second instance runs every pair through the JKR law (gamma = 0 pairs get
Hertz-Mindlin from it). The surface energies are a runtime table: changing them never
recompiles. Deck contacts never adhere.

Periodic width (``period_x`` = W > 0): the domain is periodic in x over [-W/2, W/2). Sphere
pairs interact through the boundary (minimum image in the list build and in the pair
geometry, `kernels.neighbour.min_image`); the deck's plates and walls are the host's business
(it gives plates a width without edges and no side walls, `pipeline.dem`). Positions are
wrapped back into [-W/2, W/2) at every list build (`_wrap`: free and fibre spheres one by one,
a clump by its centre with its members following), so between builds a sphere may be up to
half the skin outside, and a clump member up to the clump's size. Velocities are never changed.
Like cohesion it is a compile-time switch: without a period the kernels are compiled exactly
as before.

Launches: the host hands `advance` the deck poses of a chunk of steps (the pose table, on the
device once per chunk). On the CPU one launch runs all the steps of the chunk, up to a step
that breaks a bond (`_steps_team`): one task per thread of a team (`kernels.team.Team`; a
team of one on one thread, and below ``team_min_spheres``), each with the same share of
each step's pairs, spheres, bonds and clumps, a barrier after each phase; the team does the
list builds too, all but those that re-sort the arrays (`_team_rebuild`): a sleeping pool
thread takes up to a millisecond to wake, so each launch or parallel loop of a build would
cost that much. Otherwise (a GPU, timing mode, hooks, ``batched=False``) each step is one
launch of parallel loops (`_step`). All run the same
functions in the same order, each pair, sphere, bond and clump on one thread; with Taichi's
fast math off (`kernels.init_taichi`) they give the same bits.

The deck moves rigidly: the host passes its pose (rotation matrix Rd, translation u about the
centre c) and rates (u', w) for each step; a point fixed to the deck at rest position X is at
c + Rd (X - c) + u and moves with u' + w x (x - c - u).
"""


import math
import os
import time

import numpy as np
import taichi as ti

from kernels import clump as clump_kernels
from kernels import LOOPS
from kernels.contact import (LANES, hertz_mindlin, hertz_mindlin_lanes, jkr_hertz_mindlin,
                             jkr_reach, lane_cross, lane_scale, lane_select, rolling_relative,
                             rolling_relative_lanes, rolling_standard, rolling_standard_lanes,
                             rolling_total)
from kernels.deck import MAX_PLATES, N_WALL_SLOTS, SLOTS_PER_PLATE, DeckGeometry, plate_contacts
from kernels.neighbour import Neighbours, _pow2, _serial_scan, min_image
from kernels.state import SPHERE_FIELDS, State
from kernels.team import Team

ROLLING_MODELS = ("standard", "relative")
POSE_ROWS = 4096   # rows of the deck pose table: steps per host chunk
TEAM_MIN_SPHERES = 500   # smaller beds on several CPU threads: a team of one thread
# spheres per block of the CPU pair sweep: a pair of two spheres of one block is summed straight
# into them, only the others go through the pair buffer (`Engine._pair_sweep`)
PAIR_BLOCK = 256
SWEEP_PHASE, SUM_PHASE = 0, 1   # the team's claimed phases (`Team.claim`)
CHUNK = 256   # half-list entries per claimed chunk of a sweep without blocks
_FIELD_NAMES = tuple(SPHERE_FIELDS)


@ti.func
def _lanes_of(f: ti.template(), idx):
    """LANES values of per-sphere field f at the spheres idx (a LANES vector)."""
    return ti.Vector([f[idx[l]] for l in ti.static(range(LANES))])


@ti.func
def _lanes_of3(f: ti.template(), idx):
    """3 x LANES matrix of per-sphere vector field f at the spheres idx (column l: idx[l])."""
    return ti.Matrix([[f[idx[l]][c] for l in ti.static(range(LANES))]
                      for c in ti.static(range(3))])


@ti.func
def _column(M, l: ti.template()):
    """Column l of a 3 x LANES matrix: one pair's vector."""
    return ti.Vector([M[q, l] for q in ti.static(range(3))])


@ti.func
def _table_lanes(f: ti.template(), ma, mb):
    """LANES values of material-pair table f for the materials ma, mb (LANES vectors)."""
    return ti.Vector([f[ma[l], mb[l]] for l in ti.static(range(LANES))])


@ti.data_oriented
class Engine:
    """Sphere DEM engine on fixed-capacity fields.

    Parameters
    ----------
    capacity : int
        Maximum number of spheres.
    lo, hi : (3,) float
        Domain box [m] of the neighbour grid; spheres below ``lo[2]`` are frozen (alive = 0).
    max_radius : float
        Largest sphere radius [m] (sets the grid spacing).
    skin : float
        Verlet skin [m]; default 0.1 x the largest diameter.
    clamp_normal_force : bool
        Clamp the damped normal force at >= 0 (see `kernels.contact.hertz_mindlin`).
    rolling_model : {"standard", "relative"}
        EDEM standard rolling friction (default) or the relative-velocity variant.
    resort_every : int
        Re-sort the sphere arrays in cell order every this many list builds (0 = never). Done
        only while no sphere belongs to a clump or fibre (their kernels index members).
    pair_capacity : int or None
        Initial list storage; default 16 entries per sphere.
    period_x : float or None
        Periodic width W [m]: x is periodic over [-W/2, W/2) (module docstring); None or 0 =
        not periodic. ValueError when W holds fewer than 3 neighbour cells (2 R_max + skin).
    batched : bool or None
        On the CPU, run many steps in one kernel launch: on the team of all threads a whole
        pose chunk with its list builds, up to a bond break (`_steps_team`). It saves the
        per-step launch and the thread pool's wake-ups. None or True: so; False: one launch
        of parallel loops per step (as on a GPU, always).
    small_radius : float
        Spheres up to this radius [m] also get a fine neighbour grid (`kernels.neighbour`,
        `kernels.neighbour.two_level_split`); 0 = one grid.
    parallel_scans : bool or None
        The list build's prefix sums and cell fills in parallel; None = on GPU backends, where
        a serial loop would run on one GPU thread (`kernels.neighbour.CellGrid`).
    pair_block : int or None
        Spheres per block of the pair sweep (`_pair_sweep`); None = ``PAIR_BLOCK`` on the CPU,
        1 on a GPU (every pair through the pair buffer).
    """

    def __init__(self, capacity, lo, hi, max_radius, skin=None, clamp_normal_force=False,
                 rolling_model="standard", resort_every=25, pair_capacity=None, period_x=None, batched=None,
                 small_radius=0.0, parallel_scans=None, pair_block=None):
        if rolling_model not in ROLLING_MODELS:
            raise ValueError(f"rolling_model: {rolling_model!r} not in {ROLLING_MODELS}")
        self.clamp = bool(clamp_normal_force)
        self.rolling_relative = rolling_model == "relative"
        self.skin = float(skin if skin is not None else 0.2 * max_radius)
        self.max_radius = float(max_radius)
        capacity = _pow2(capacity)  # shared compiled kernels for similar sizes
        self.state = State(capacity)
        self.tmp = State(capacity)  # scratch for re-sorting
        self._state_fields = [getattr(self.state, k) for k in _FIELD_NAMES]
        self._tmp_fields = [getattr(self.tmp, k) for k in _FIELD_NAMES]
        self.deck = DeckGeometry()
        self.wall_hist = ti.Vector.field(3, ti.f64, shape=(N_WALL_SLOTS, capacity))
        self.tmp_wall_hist = ti.Vector.field(3, ti.f64, shape=(N_WALL_SLOTS, capacity))
        self.wall_touch = ti.field(ti.i32, shape=capacity)
        # 1 while a sphere has a pair contact in this step (set by the pair sweep, cleared by the
        # sphere's sum): most spheres of a sparse bed skip their list entries altogether
        self.in_contact = ti.field(ti.i32, shape=capacity)
        self.deck_cand = ti.field(ti.i32, shape=capacity)
        self.deck_lever = 0.0   # [m] largest distance from the motion centre to a deck point
        self._deck_ref = None   # deck pose (6,) (theta, u) at the last candidate update
        self.deck_ref = ti.Vector.field(6, ti.f64, shape=())   # the same, on the device
        self.tmp_wall_touch = ti.field(ti.i32, shape=capacity)
        self.kill_z = float(lo[2])
        cell = 2.0 * max_radius + self.skin
        self.period_x = float(period_x or 0.0)
        self.periodic = self.period_x > 0.0
        self.nb = Neighbours(self.state, lo, hi, cell, self.skin,
                             pair_capacity or 16 * capacity, period=self.period_x,
                             small_radius=small_radius, parallel_scans=parallel_scans)
        self.resort_every = int(resort_every)
        self.force_hooks = []
        self.integrate_hooks = []
        # clump and fibre work inside the step kernel (kernels.bodies.BodySteps, or None), and
        # host callbacks hook(engine, t, dt) after each launch (e.g. splitting broken fibres:
        # a one-launch batch of steps ends after the step that broke a bond)
        self.body_steps = None
        self.step_hooks = []
        # hook(engine, new_index) after a spatial re-sort: new_index[old] = new sphere index
        # (e.g. kernels.clump.remap_clumps / kernels.bond remap)
        self.permute_hooks = []
        self.new_index = ti.field(ti.i32, shape=capacity)
        self.has_bodies = False
        self.pose_R = ti.Matrix.field(3, 3, ti.f64, shape=())
        self.pose_u = ti.Vector.field(3, ti.f64, shape=())
        self.pose_c = ti.Vector.field(3, ti.f64, shape=())
        self.pose_du = ti.Vector.field(3, ti.f64, shape=())
        self.pose_w = ti.Vector.field(3, ti.f64, shape=())
        # deck poses of up to POSE_ROWS steps (theta, u, du, w per row), loaded once per chunk
        self.pose_table = ti.field(ti.f64, shape=(POSE_ROWS, 12))
        cfg = ti.lang.impl.current_cfg()
        self.batched = batched
        self.on_cpu = cfg.arch == ti.cpu
        self.pair_block = int(pair_block or (PAIR_BLOCK if self.on_cpu else 1))
        # the sums of the pairs within a block, besides force and torque: rolling torques and
        # their count, and 1 while a sphere has such sums in this step (`_sweep_block`)
        self.roll_sum = ti.Vector.field(3, ti.f64, shape=capacity)
        self.roll_count = ti.field(ti.i32, shape=capacity)
        self.block_summed = ti.field(ti.i32, shape=capacity)
        # CPU threads that share one launch of many steps (`_steps_team`)
        self.team = 1
        if self.on_cpu and not cfg.make_cpu_multithreading_loop:
            self.team = min(int(cfg.cpu_max_num_threads), os.cpu_count() or 1)
        self._teams = {}   # kernels.team.Team per size, made at its first launch
        # below this many spheres the team is one thread: its phases are then too short to pay
        # for the traffic of their data between the cores (docs/benchmarks.md)
        self.team_min_spheres = TEAM_MIN_SPHERES
        self.team_done = ti.field(ti.i32, shape=())
        self.team_builds = ti.field(ti.i32, shape=())   # list builds of the last team launch
        self.grav = ti.Vector.field(3, ti.f64, shape=())
        self.kill_z_f = ti.field(ti.f64, shape=())
        self.kill_z_f[None] = self.kill_z
        # spheres the integration has frozen below kill_z, a running count: the host's accounting
        # runs its full check whenever it has changed (kernels.region)
        self.frozen = ti.field(ti.i32, shape=())
        # physics options are runtime flags (one compiled kernel serves every setting)
        self.opt_clamp = ti.field(ti.i32, shape=())
        self.opt_rolling_rel = ti.field(ti.i32, shape=())
        self.opt_clamp[None] = int(self.clamp)
        self.opt_rolling_rel[None] = int(self.rolling_relative)
        # JKR cohesion: largest gap with a force [m] (0 = no cohesive pair, see set_pair_table)
        self.cohesion_reach = 0.0
        self.reach_f = ti.field(ti.f64, shape=())
        self._disp2 = 0.0
        self.set_gravity([0.0, 0.0, -9.81])
        self.timers = {"neighbours": 0.0, "contacts": 0.0, "integration": 0.0, "hooks": 0.0}
        self.timing = False
        self._need_build = True
        self._list_unfinished = False   # the team's build overflowed the list storage
        self.steps = 0
        self.launches = 0   # step-kernel launches (steps / launches: the batching achieved)
        self.set_deck_pose()

    # --------------------------------------------------------------- set-up
    def set_particles(self, **arrays):
        """Upload spheres (see `kernels.state.State.upload`); clears contact history."""
        self.state.upload(**arrays)
        self.wall_touch.fill(0)
        self.wall_hist.fill(0.0)
        self.nb.n_pairs = 0
        self.nb.hist.fill(0.0)
        body = self.state.body.to_numpy()[: self.state.n]
        chain = self.state.chain.to_numpy()[: self.state.n]
        self.has_bodies = bool((body >= 0).any())
        self.has_chains = bool((chain >= 0).any())
        self._need_build = True

    def append_particles(self, **arrays):
        """Add spheres after the live ones (keys as in `set_particles`); returns the first new
        row. Contact history of existing spheres is kept; the list is rebuilt next step."""
        start = self.state.append(**arrays)
        if np.any(np.asarray(arrays.get("body", [-1])) >= 0):
            self.has_bodies = True
        if np.any(np.asarray(arrays.get("chain", [-1])) >= 0):
            self.has_chains = True
        self._need_build = True
        return start

    def set_alive(self, rows, value=0):
        """Set ``alive`` of the sphere rows (0 freezes them: out of contacts and integration)."""
        a = self.state.alive.to_numpy()
        a[np.asarray(rows, int)] = int(value)
        self.state.alive.from_numpy(a)
        self._need_build = True

    def set_deck_centre(self, centre):
        """Centre of the deck's rigid-body motion (rotations are about it) [m], deck frame."""
        self.pose_c[None] = [float(c) for c in centre]

    def set_gravity(self, g):
        """Gravitational acceleration [m/s^2], world frame."""
        self.gravity = np.asarray(g, float)
        self.grav[None] = self.gravity.tolist()

    def set_pair_table(self, E_star, G_star, beta, mu, mu_r, gamma=None):
        """Upload the material-pair tables (see `kernels.state.State.set_pair_table`) and set the
        JKR reach: the largest gap delta_c at which a cohesive pair (gamma > 0) still interacts,
        for the largest sphere pair (R* = max_radius / 2; delta_c grows as R*^(1/3)).

        Sphere pairs are tested out to r_i + r_j + reach, and the Verlet list is rebuilt once
        any sphere moved (skin - reach)/2, so a pair that was not listed (gap > skin at the
        build) cannot come within reach before the next build. Raises ValueError when the
        reach exceeds half the skin (give a larger skin).
        """
        self.state.set_pair_table(E_star, G_star, beta, mu, mu_r, gamma)
        reach = 0.0
        if gamma is not None:
            g = np.asarray(gamma, float)
            E = np.asarray(E_star, float)
            for i, j in zip(*np.nonzero(g > 0.0)):
                reach = max(reach, jkr_reach(0.5 * self.max_radius, E[i, j], g[i, j]))
        if reach >= 0.5 * self.skin:
            raise ValueError(f"surface_energy: the JKR range {reach:.3g} m exceeds half the "
                             f"neighbour skin {self.skin:.3g} m; give a larger dem.skin")
        self.cohesion_reach = reach
        self.reach_f[None] = reach
        self._need_build = True

    def set_deck_pose(self, theta=(0, 0, 0), u=(0, 0, 0), du=(0, 0, 0), w=(0, 0, 0)):
        """Deck pose for the next step: rotation vector theta [rad] about the centre, its
        translation u [m], translation rate du [m/s] and angular velocity w [rad/s].

        A deck point at rest position X is at c + R(theta)(X - c) + u, R by Rodrigues' formula
        (exact rotation, so the small-rotation pose never distorts the deck). Kept as ``pose``
        (12 floats), the pose of every step until the next call.
        """
        self.pose = np.concatenate([np.asarray(a, float).reshape(3) for a in (theta, u, du, w)])

    # -------------------------------------------------------------- kernels
    @ti.func
    def _pair(self, a, b, d, dt, hk):
        """Force on a, torques on a and b (tangential force, then rolling resistance: qa, qb),
        new history, for the overlapping pair (a, b) at separation d = x_a - x_b [m] (the sweep
        calls it only for pairs within reach, `_sweep_entry`) with history hk."""
        s = self.state
        ra = s.radius[a]
        rb = s.radius[b]
        rsum = ra + rb
        dist = ti.sqrt(d.dot(d))
        delta = rsum - dist
        n = d * (1.0 / dist)   # one division, not three
        ca = ra - 0.5 * delta  # centre to contact point [m]
        cb = rb - 0.5 * delta
        wa = s.omega[a]
        wb = s.omega[b]
        v_rel = (s.vel[a] - ca * wa.cross(n)) - (s.vel[b] + cb * wb.cross(n))
        ma, mb = s.mat[a], s.mat[b]
        r_star = ra * rb / rsum
        m_star = 1.0 / (s.inv_mass[a] + s.inv_mass[b])
        m_slip = self._slip_mass(a, b, ca, cb)
        fn, fn_el, ft, h = hertz_mindlin(delta, n, v_rel, hk, r_star, m_star, m_slip,
                                         s.E_star[ma, mb], s.G_star[ma, mb], s.beta[ma, mb],
                                         s.mu[ma, mb], dt, self.opt_clamp[None])
        ta, tb, qa, qb = self._torques(a, b, n, ft, ca, cb, wa, wb, r_star, s.mu_r[ma, mb],
                                       fn_el, fn, dt)
        return fn * n + ft, ta, tb, qa, qb, h

    @ti.func
    def _pair_lanes(self, a, b, d, dt, hk):
        """`_pair` for LANES pairs at once (`kernels.contact`, "lanes of pairs"): a, b are
        LANES vectors of sphere indices, d and hk 3 x LANES matrices (column l: pair l); the same
        results in lanes, bit for bit."""
        s = self.state
        ra, rb = _lanes_of(s.radius, a), _lanes_of(s.radius, b)
        rsum = ra + rb
        dist = ti.sqrt(ti.Vector([(d[0, l] * d[0, l] + d[1, l] * d[1, l]) + d[2, l] * d[2, l]
                                  for l in ti.static(range(LANES))]))
        delta = rsum - dist
        n = lane_scale(1.0 / dist, d)
        ca = ra - 0.5 * delta
        cb = rb - 0.5 * delta
        wa, wb = _lanes_of3(s.omega, a), _lanes_of3(s.omega, b)
        va, vb = _lanes_of3(s.vel, a), _lanes_of3(s.vel, b)
        v_rel = (va - lane_scale(ca, lane_cross(wa, n))) - (vb + lane_scale(cb, lane_cross(wb, n)))
        ma, mb = _lanes_of(s.mat, a), _lanes_of(s.mat, b)
        ima, imb = _lanes_of(s.inv_mass, a), _lanes_of(s.inv_mass, b)
        iia, iib = _lanes_of(s.inv_inertia, a), _lanes_of(s.inv_inertia, b)
        r_star = ra * rb / rsum
        m_star = 1.0 / (ima + imb)
        m_slip = 1.0 / (ima + imb + ca * ca * iia + cb * cb * iib)   # `_slip_mass`
        fn, fn_el, ft, h = hertz_mindlin_lanes(
            delta, n, v_rel, hk, r_star, m_star, m_slip, _table_lanes(s.E_star, ma, mb),
            _table_lanes(s.G_star, ma, mb), _table_lanes(s.beta, ma, mb),
            _table_lanes(s.mu, ma, mb), dt, self.opt_clamp[None])
        # `_torques`
        mur = _table_lanes(s.mu_r, ma, mb)
        nxf = lane_cross(n, ft)
        ta = lane_scale(-ca, nxf)
        tb = lane_scale(-cb, nxf)
        zero = ti.Matrix.zero(ti.f64, 3, LANES)
        qa = zero
        qb = zero
        if self.opt_rolling_rel[None]:
            tr = rolling_relative_lanes(mur, fn_el, r_star, wa, wb, n, iia, iib, dt)
            qa = tr
            qb = -tr
        else:
            qa = rolling_standard_lanes(mur, fn, ca, wa, iia, dt)
            qb = rolling_standard_lanes(mur, fn, cb, wb, iib, dt)
        rolls = mur > 0.0
        return (lane_scale(fn, n) + ft, ta, tb, lane_select(rolls, qa, zero),
                lane_select(rolls, qb, zero), h)

    @ti.func
    def _slip_mass(self, a, b, ca, cb):
        """Effective mass of a contact's tangential slip [kg]: 1/m_slip = 1/m_a + 1/m_b
        + c_a^2/I_a + c_b^2/I_b (each sphere translates and turns)."""
        s = self.state
        return 1.0 / (s.inv_mass[a] + s.inv_mass[b] + ca * ca * s.inv_inertia[a]
                      + cb * cb * s.inv_inertia[b])

    @ti.func
    def _torques(self, a, b, n, ft, ca, cb, wa, wb, r_star, mur, load_relative, load_standard, dt):
        """Torques on a and b [N m] of one contact: those of the tangential force at the contact
        point (ta, tb) and the rolling resistance (qa, qb: ``rolling_relative`` with
        ``load_relative``, or ``rolling_standard`` with ``load_standard`` [N]). The rolling
        torques are kept apart: the contact loop caps each sphere's total (`rolling_total`)."""
        s = self.state
        nxf = n.cross(ft)
        ta = -ca * nxf
        tb = -cb * nxf
        qa = ti.Vector([0.0, 0.0, 0.0])
        qb = ti.Vector([0.0, 0.0, 0.0])
        if mur > 0.0:
            if self.opt_rolling_rel[None]:
                tr = rolling_relative(mur, load_relative, r_star, wa, wb, n, s.inv_inertia[a],
                                      s.inv_inertia[b], dt)
                qa = tr
                qb = -tr
            else:
                qa = rolling_standard(mur, load_standard, ca, wa, s.inv_inertia[a], dt)
                qb = rolling_standard(mur, load_standard, cb, wb, s.inv_inertia[b], dt)
        return ta, tb, qa, qb

    @ti.func
    def _pair_jkr(self, a, b, d, dt, hk):
        """`_pair` when some material pair is cohesive: Hertz-Mindlin with JKR
        (`kernels.contact.jkr_hertz_mindlin`, surface energy gamma of the pair's materials; pairs
        with gamma = 0 get Hertz-Mindlin from it) down to the gap delta_c, for a pair within
        that reach. Kept apart from `_pair`, so runs without cohesion compile and compute
        exactly as before."""
        s = self.state
        fa = ti.Vector([0.0, 0.0, 0.0])
        ta = ti.Vector([0.0, 0.0, 0.0])
        tb = ti.Vector([0.0, 0.0, 0.0])
        qa = ti.Vector([0.0, 0.0, 0.0])
        qb = ti.Vector([0.0, 0.0, 0.0])
        hnew = ti.Vector([0.0, 0.0, 0.0])
        ra = s.radius[a]
        rb = s.radius[b]
        rsum = ra + rb
        ma, mb = s.mat[a], s.mat[b]
        gam = s.gamma[ma, mb]
        dist = ti.sqrt(d.dot(d))
        delta = rsum - dist
        n = d * (1.0 / dist)
        ca = ra - 0.5 * delta  # centre to contact point [m] (beyond the surface in a gap)
        cb = rb - 0.5 * delta
        wa = s.omega[a]
        wb = s.omega[b]
        v_rel = (s.vel[a] - ca * wa.cross(n)) - (s.vel[b] + cb * wb.cross(n))
        r_star = ra * rb / rsum
        m_star = 1.0 / (s.inv_mass[a] + s.inv_mass[b])
        m_slip = self._slip_mass(a, b, ca, cb)
        fn, load, ft, h, inside = jkr_hertz_mindlin(
            delta, n, v_rel, hk, r_star, m_star, m_slip, s.E_star[ma, mb], s.G_star[ma, mb],
            s.beta[ma, mb], s.mu[ma, mb], gam, dt, self.opt_clamp[None])
        if inside:
            hnew = h
            fa = fn * n + ft
            # rolling laws take the load F_JKR + 3 pi gamma R* (>= 0), not the net force
            ta, tb, qa, qb = self._torques(a, b, n, ft, ca, cb, wa, wb, r_star,
                                           s.mu_r[ma, mb], load,
                                           fn + 3.0 * math.pi * gam * r_star, dt)
        return fa, ta, tb, qa, qb, hnew

    @ti.func
    def _wall(self, i, n, delta, slot, wmat, dt, x_cen, du, w_deck):
        """Force, torque of the tangential force and rolling torque on sphere i from a deck
        surface (normal n towards i, overlap delta)."""
        s = self.state
        ri = s.radius[i]
        c = ri - delta  # centre to contact point [m]
        xc = s.pos[i] - c * n
        wi = s.omega[i]
        v_deck = du + w_deck.cross(xc - x_cen)
        v_rel = s.vel[i] - c * wi.cross(n) - v_deck
        mi = s.mat[i]
        m_slip = 1.0 / (s.inv_mass[i] + c * c * s.inv_inertia[i])
        fn, fn_el, ft, h = hertz_mindlin(delta, n, v_rel, self.wall_hist[slot, i], ri,
                                         1.0 / s.inv_mass[i], m_slip, s.E_star[mi, wmat],
                                         s.G_star[mi, wmat], s.beta[mi, wmat], s.mu[mi, wmat], dt,
                                         self.opt_clamp[None])
        self.wall_hist[slot, i] = h
        f = fn * n + ft
        t = -c * n.cross(ft)
        tr = ti.Vector([0.0, 0.0, 0.0])
        mur = s.mu_r[mi, wmat]
        if mur > 0.0:
            if self.opt_rolling_rel[None]:
                tr = rolling_relative(mur, fn_el, ri, wi, w_deck, n, s.inv_inertia[i], 0.0, dt)
            else:
                tr = rolling_standard(mur, fn, c, wi, s.inv_inertia[i], dt)
        return f, t, tr

    @ti.func
    def _pair_sweep(self, n, hist: ti.template(), buf: ti.template(), half: ti.template(), dt,
                    cohesion: ti.template(), periodic: ti.template()):
        """Every listed pair once, from its lower-indexed sphere a (entry k: a -> b of the half
        list), block by block of ``pair_block`` spheres (`_sweep_block`; with blocks of one,
        entry by entry). The results on a (force, torque of the tangential force, rolling
        torque) go straight into a's sums (force, torque, ``roll_sum`` and ``roll_count``), in
        the block's list order, and so do those on b if b lies in a's block; else b's results
        go into b's entry of the pair (the mirror b -> a) in ``buf``, its ``touch`` set to 1
        when any is nonzero (most listed pairs are apart) and b marked ``in_contact``, for b's
        sum to gather (`_sphere_sum`). With blocks of one (no sums within a block: the GPU's
        sweep, entry by entry in parallel) a's results go likewise into entry k. The new
        history goes into ``hist``; ``touch`` of entry k is 2 while a's results went straight
        into its sums (then it is the history flag alone). A pair out of reach reads nothing
        but its flag: a history is nonzero only where ``touch`` is set (after the last step, or
        by the list build), so only there is it reset. A pair acts only while both spheres are
        alive: the contacts of a sphere that has left the domain end with the step it left in.

        The blocks are fixed by the sphere indices, never by the thread count: each sphere's sums
        are made in the same order, so the same bits, on any number of threads."""
        if ti.static(self.pair_block == 1):
            for c in range(self.nb.n_half[None]):
                self._sweep_entry(c, 0, hist, buf, half, dt, cohesion, periodic)
        else:
            for blk in range(self._blocks(n)):
                self._sweep_block(blk, n, hist, buf, half, dt, cohesion, periodic)

    @ti.func
    def _blocks(self, n):
        """Blocks of the pair sweep for n spheres."""
        return (n + ti.static(self.pair_block - 1)) // ti.static(self.pair_block)

    @ti.func
    def _sweep_block(self, blk, n, hist: ti.template(), buf: ti.template(), half: ti.template(),
                     dt, cohesion: ti.template(), periodic: ti.template()):
        """Block blk of `_pair_sweep`: the half-list entries of its spheres (contiguous: the half
        list is in sphere order), in one flat loop (a loop per sphere, 2 to 3 entries each, and
        its sphere's data read once were 13 % slower). Without cohesion the pairs in reach go to
        the contact law ``LANES`` at a time (`_pair_lanes`), then each to its sums in list
        order, as one at a time."""
        i0 = blk * ti.static(self.pair_block)
        i1 = ti.min(i0 + ti.static(self.pair_block), n)
        e0 = self.nb.half_off[i0]
        e1 = self.nb.half_off[i1]
        if ti.static(cohesion):
            for c in range(e0, e1):
                self._sweep_entry(c, i1, hist, buf, half, dt, cohesion, periodic)
        else:
            # the entries in reach, listed without a branch in the block's own stretch of
            # ``half.near``, then through the law LANES at a time
            listed = e0   # the end of the list
            for c in range(e0, e1):
                half[listed].near = c
                near, _ = self._entry_in_reach(c, hist, buf, half, cohesion, periodic)
                listed += near
            for q in range((listed - e0 + LANES - 1) // LANES):
                g = e0 + q * LANES
                slots = ti.Vector([half[ti.min(g + l, listed - 1)].near
                                   for l in ti.static(range(LANES))])
                self._lanes_step(slots, ti.min(listed - g, LANES), i1, hist, buf, half, dt,
                                 periodic)

    @ti.func
    def _separation(self, a, b, periodic: ti.template()):
        """x_a - x_b [m], the nearest image across a periodic width."""
        d = self.state.pos[a] - self.state.pos[b]
        if ti.static(periodic):
            d = min_image(d, self.nb.period_f[None], self.nb.inv_period_f[None])
        return d

    @ti.func
    def _entry_in_reach(self, c, hist: ti.template(), buf: ti.template(), half: ti.template(),
                        cohesion: ti.template(), periodic: ti.template()):
        """(1, x_a - x_b) if the pair of half-list entry c acts in this step: both spheres
        alive and overlapping (for the JKR law, within its reach); else 0, and a contact it had
        ends (its flags and history reset: a history is nonzero only where ``touch`` is set,
        after the last step or by the list build, so a pair apart reads nothing else)."""
        s = self.state
        k = half[c].k
        a = half[c].i
        b = half[c].j
        near = 0
        d = ti.Vector([0.0, 0.0, 0.0])
        if s.alive[a]:
            d = self._separation(a, b, periodic)
            reach = s.radius[a] + s.radius[b]
            if ti.static(cohesion):
                reach += self.reach_f[None]
            if d.dot(d) < reach * reach and s.alive[b]:
                near = 1
        if not near and buf[k].touch:
            buf[k].touch = 0
            buf[buf[k].mirror].touch = 0
            hist[k] = ti.Vector([0.0, 0.0, 0.0])
        return near, d

    @ti.func
    def _sweep_entry(self, c, end, hist: ti.template(), buf: ti.template(), half: ti.template(),
                     dt, cohesion: ti.template(), periodic: ti.template()):
        """Entry c of the half list, one pair at a time: the pair's step of `_pair_sweep`;
        ``end`` is the end of the block of its sphere a (a pair with b < end lies within the
        block)."""
        near, d = self._entry_in_reach(c, hist, buf, half, cohesion, periodic)
        if near:
            k = half[c].k
            a = half[c].i
            b = half[c].j
            hk = hist[k]
            # some material pair is cohesive: the JKR law for all (a compile-time choice)
            pair = ti.static(self._pair_jkr if cohesion else self._pair)
            fa, ta, tb, qa, qb, h = pair(a, b, d, dt, hk)
            self._pair_results(k, a, b, end, fa, ta, tb, qa, qb, hk, h, hist, buf)

    @ti.func
    def _lanes_step(self, slots, valid, end, hist: ti.template(), buf: ti.template(),
                    half: ti.template(), dt, periodic: ti.template()):
        """The pairs of the half-list entries ``slots[:valid]`` (in reach; ``end``: the end of
        their block), through the law LANES at a time (`_pair_lanes`; the lanes past ``valid``
        repeat another pair of the group and are dropped), then each to its sums in turn
        (`_pair_results`)."""
        k = ti.Vector([half[slots[l]].k for l in ti.static(range(LANES))])
        a = ti.Vector([half[slots[l]].i for l in ti.static(range(LANES))])
        b = ti.Vector([half[slots[l]].j for l in ti.static(range(LANES))])
        d = ti.Matrix.zero(ti.f64, 3, LANES)
        hk = ti.Matrix.zero(ti.f64, 3, LANES)
        for l in ti.static(range(LANES)):
            dl = self._separation(a[l], b[l], periodic)
            hl = hist[k[l]]
            for q in ti.static(range(3)):
                d[q, l] = dl[q]
                hk[q, l] = hl[q]
        fa, ta, tb, qa, qb, h = self._pair_lanes(a, b, d, dt, hk)
        for l in ti.static(range(LANES)):
            if l < valid:
                self._pair_results(k[l], a[l], b[l], end, _column(fa, l), _column(ta, l),
                                   _column(tb, l), _column(qa, l), _column(qb, l),
                                   _column(hk, l), _column(h, l), hist, buf)

    @ti.func
    def _pair_results(self, k, a, b, end, fa, ta, tb, qa, qb, hk, h, hist: ti.template(),
                      buf: ti.template()):
        """The results of the pair of half-list entry k (a -> b, b < end: within a's block):
        the new history h (was hk), the flags, and each side's force, torque and rolling torque
        into its sums or its buffer entry (`_pair_sweep`)."""
        if (h != hk).any():
            hist[k] = h
        touch = ti.cast((fa != 0.0).any() or (ta != 0.0).any() or (tb != 0.0).any()
                        or (qa != 0.0).any() or (qb != 0.0).any(), ti.i32)
        # the reaction on b is -fa (negation is exact)
        if ti.static(self.pair_block > 1):
            # a lies in this block: its side goes straight into its sums, and so does b's if
            # b lies in it too; else b's side waits in b's entry for its gather
            buf[k].touch = 2 * touch
            if touch:
                self._add_to_sums(a, fa, ta, qa)
            if b < end:
                if touch:
                    self._add_to_sums(b, -fa, tb, qb)
            else:
                m = buf[k].mirror
                buf[m].touch = touch
                if touch:
                    self._buffer(b, m, -fa, tb, qb, buf)
        else:
            m = buf[k].mirror
            buf[k].touch = touch
            buf[m].touch = touch
            if touch:
                self._buffer(a, k, fa, ta, qa, buf)
                self._buffer(b, m, -fa, tb, qb, buf)

    @ti.func
    def _buffer(self, i, k, f, t, q, buf: ti.template()):
        """One contact's force f [N], torque t and rolling torque q [N m] on sphere i kept in
        i's list entry k of ``buf`` for i's gather (`_sphere_sum`), and i marked ``in_contact``
        (two threads may both mark one sphere in the sweep: the same value)."""
        self.in_contact[i] = 1
        buf[k].f = f
        buf[k].t = t
        buf[k].q = q

    @ti.func
    def _add_to_sums(self, i, f, t, q):
        """One contact's force f [N], torque t and rolling torque q [N m] added to sphere i's
        sums made as its block is swept (`_sweep_block`): the first of the step starts them
        (and sets ``block_summed``), so a sphere without such a contact costs nothing."""
        s = self.state
        rolls = ti.cast(q.norm_sqr() > 0.0, ti.i32)
        if self.block_summed[i]:
            s.force[i] = s.force[i] + f
            s.torque[i] = s.torque[i] + t
            self.roll_sum[i] = self.roll_sum[i] + q
            self.roll_count[i] = self.roll_count[i] + rolls
        else:
            self.block_summed[i] = 1
            s.force[i] = f
            s.torque[i] = t
            self.roll_sum[i] = q
            self.roll_count[i] = rolls

    @ti.func
    def _contact_loop(self, n, dt, nbr: ti.template(), hist: ti.template(), buf: ti.template(),
                      half: ti.template(), integrate: ti.template(), cohesion: ti.template(),
                      periodic: ti.template()):
        """Each sphere's force and torque: the pair results of `_pair_sweep` (the sums made as
        its block was swept, then the buffered results gathered in list order), then the deck
        contacts; with ``integrate``, the free sphere is then integrated
        (`_integrate_sphere`)."""
        self._pair_sweep(n, hist, buf, half, dt, cohesion, periodic)
        for i in range(n):
            self._sphere_sum(i, dt, buf, integrate)

    @ti.func
    def _sphere_sum(self, i, dt, buf: ti.template(), integrate: ti.template()):
        """Sphere i's step of `_contact_loop`: its force and torque, then its integration."""
        s = self.state
        zero = ti.Vector([0.0, 0.0, 0.0])
        F = ti.Vector([0.0, 0.0, 0.0])
        T = ti.Vector([0.0, 0.0, 0.0])
        Tr = ti.Vector([0.0, 0.0, 0.0])  # rolling resistance, capped as a total below
        n_roll = 0
        if ti.static(self.pair_block > 1):
            if self.block_summed[i]:   # the sums made as i's block was swept
                self.block_summed[i] = 0   # for the next step's sweep
                F = s.force[i]
                T = s.torque[i]
                Tr = self.roll_sum[i]
                n_roll = self.roll_count[i]
        contact = self.in_contact[i]
        if contact:
            self.in_contact[i] = 0   # for the next step's sweep
        if s.alive[i]:
            # gather i's side of each buffered pair from its own entries, in list order
            if contact:
                for k in range(self.nb.off[i], self.nb.off[i + 1]):
                    if buf[k].touch == 1:
                        F += buf[k].f
                        T += buf[k].t
                        q = buf[k].q
                        Tr += q
                        if q.norm_sqr() > 0.0:
                            n_roll += 1
            # deck contacts only for a candidate (most spheres are far from every deck surface
            # until the next list build): not even the sphere's position in the deck frame
            old_touch = self.wall_touch[i]
            cand = self.deck_cand[i] | old_touch
            touch = 0
            if cand != 0:
                F, T, Tr, n_roll, touch = self._deck_sum(i, cand, old_touch, dt, F, T, Tr,
                                                         n_roll)
            ended = old_touch & ~touch
            if ended != 0:
                for sl in range(N_WALL_SLOTS):
                    if (ended >> sl) & 1:
                        self.wall_hist[sl, i] = zero
            self.wall_touch[i] = touch
            if n_roll > 1:  # one contact's law caps itself; the sum needs its own cap
                Tr = rolling_total(Tr, s.omega[i], s.inv_inertia[i], dt)
        s.force[i] = F
        s.torque[i] = T + Tr
        if ti.static(integrate):
            self._integrate_sphere(i, dt)

    @ti.func
    def _deck_sum(self, i, cand, old_touch, dt, F, T, Tr, n_roll):
        """Sphere i's deck contacts, candidate slots ``cand`` (bit mask): plate contacts (2 slots
        per plate) then walls, in the deck's rest frame, in one loop over slots so the
        wall-contact law is inlined only once. Each adds to the sums so far: force F, torque T
        of the tangential forces, rolling torque Tr and count of rolling torques n_roll, which
        it returns with the mask of the slots touched."""
        s = self.state
        g = self.deck
        Rd = self.pose_R[None]
        u = self.pose_u[None]
        centre = self.pose_c[None]
        du = self.pose_du[None]
        w_deck = self.pose_w[None]
        touch = 0
        ri = s.radius[i]
        x_cen = centre + u
        p_d = centre + Rd.transpose() @ (s.pos[i] - x_cen)
        n_pl = g.n_plates[None]
        n2s = ti.Vector([0.0, 0.0, 1.0])
        d2s = 1e300
        p_l = ti.Vector([0.0, 0.0, 0.0])
        for c in range(SLOTS_PER_PLATE * n_pl + g.n_walls[None]):
            slot_bit = c
            if c >= SLOTS_PER_PLATE * n_pl:
                slot_bit = MAX_PLATES * SLOTS_PER_PLATE + c - SLOTS_PER_PLATE * n_pl
            if not (cand >> slot_bit) & 1:
                continue
            nq = ti.Vector([0.0, 0.0, 1.0])
            dq = 1e300
            rot = ti.Matrix.identity(ti.f64, 3)
            wmat = 0
            slot = c
            pl = -1
            if c < SLOTS_PER_PLATE * n_pl:
                pl = c // SLOTS_PER_PLATE
                rot = g.rot[pl]
                wmat = g.plate_mat[pl]
                if c % SLOTS_PER_PLATE == 0:
                    p_l = g.local(pl, p_d)
                    n1, d1, n2, d2 = g.contacts(pl, p_l, ri)
                    nq = n1
                    dq = d1
                    n2s = n2
                    d2s = d2
                else:
                    nq = n2s
                    dq = d2s
            else:
                wl = c - SLOTS_PER_PLATE * n_pl
                slot = MAX_PLATES * SLOTS_PER_PLATE + wl
                wmat = g.wall_mat[wl]
                nq = g.wall_normal[wl]
                dq = (p_d - g.wall_point[wl]).dot(nq)
                if dq <= 0.0:  # centre beyond the wall plane: escaped, no contact
                    dq = 1e300
            if dq < ri and pl >= 0 and (g.seam_lo[pl] >= 0 or g.seam_hi[pl] >= 0):
                keep, shared = g.seam_rule(pl, p_l, nq, dq, ri)
                if keep == 0:
                    dq = 1e300  # not a point of the deck's surface (kernels.deck)
                elif c % SLOTS_PER_PLATE == 0 and not (old_touch >> slot) & 1:
                    self._seam_handover(i, pl, slot, shared, old_touch, touch)
            if dq < ri:
                nw = Rd @ (rot @ nq)
                f, t, tr = self._wall(i, nw, ri - dq, slot, wmat, dt, x_cen, du, w_deck)
                F += f
                T += t
                Tr += tr
                if tr.norm_sqr() > 0.0:
                    n_roll += 1
                touch |= 1 << slot
        return F, T, Tr, n_roll, touch

    @ti.func
    def _seam_handover(self, i, pl, slot, shared, old_touch, touch):
        """Shear history of a contact of sphere i that begins on plate pl's face slot while the
        same contact leaves the seam neighbour's face slot: it is one contact crossing the seam
        (`kernels.deck.DeckGeometry.seam_rule`). The neighbour is ``shared`` (higher index,
        which drops it this step) or a lower-index neighbour that held it last step and not
        this step (processed already)."""
        g = self.deck
        src = -1
        if shared >= 0:
            src = shared
        else:
            for e in range(2):
                m = g.seam_lo[pl]
                if e == 1:
                    m = g.seam_hi[pl]
                ms = m * SLOTS_PER_PLATE
                if m >= 0 and m < pl and (old_touch >> ms) & 1 and not (touch >> ms) & 1:
                    src = m
        if src >= 0 and (old_touch >> (src * SLOTS_PER_PLATE)) & 1:
            self.wall_hist[slot, i] = self.wall_hist[src * SLOTS_PER_PLATE, i]

    @ti.func
    def _record_displacement(self, d):
        """max_disp2 = max(max_disp2, |d|^2) for a sphere's displacement d [m] since the list
        build. The atomic (a compare-and-swap loop on an f64, several ns) only where d beats the
        value read: max_disp2 only grows between builds, so a stale read costs one needless
        atomic and never a missed maximum."""
        d2 = d.dot(d)
        if d2 > self.nb.max_disp2[None]:
            ti.atomic_max(self.nb.max_disp2[None], d2)

    @ti.func
    def _integrate_sphere(self, i, dt):
        """Semi-implicit Euler step of free sphere i from its force and torque; records its
        displacement since the list build and freezes it below the domain."""
        s = self.state
        if s.alive[i] and s.body[i] < 0 and s.inv_mass[i] > 0.0:
            v = s.vel[i] + (s.force[i] * s.inv_mass[i] + self.grav[None]) * dt
            x = s.pos[i] + v * dt
            s.vel[i] = v
            s.pos[i] = x
            s.omega[i] = s.omega[i] + s.torque[i] * s.inv_inertia[i] * dt
            self._record_displacement(x - self.nb.x_ref[i])
            if x.z < self.kill_z_f[None]:
                s.alive[i] = 0
                ti.atomic_add(self.frozen[None], 1)

    @ti.func
    def _integrate_loop(self, n, dt):
        for i in range(n):
            self._integrate_sphere(i, dt)

    @ti.func
    def _one_step(self, n, dt, nbr: ti.template(), hist: ti.template(), buf: ti.template(),
                  half: ti.template(), integrate: ti.template(), cohesion: ti.template(),
                  bonds: ti.template(), clumps: ti.template(), periodic: ti.template()):
        # without bonds, each free sphere is integrated as soon as its force is summed: no other
        # sphere's sum reads its state, and one parallel loop fewer costs less on several threads
        self._contact_loop(n, dt, nbr, hist, buf, half, ti.static(integrate and not bonds),
                           cohesion, periodic)
        if ti.static(integrate):
            # the order of the integration contract: (c) bonds, (d)+(e) spheres, then clumps
            # body_steps is read at compile time; it is set once, before the first step that
            # has bonds or clumps (the flags are part of the compiled kernel's key)
            if ti.static(bonds):
                self.body_steps.forces_func(n, dt)
                self._integrate_loop(n, dt)
            if ti.static(clumps):
                self.body_steps.integrate_func(dt)
                self._track_loop(n)

    @ti.kernel
    def _step(self, n: ti.i32, dt: ti.f64, row: ti.i32, nbr: ti.template(),
              hist: ti.template(), buf: ti.template(), half: ti.template(),
              integrate: ti.template(), cohesion: ti.template(), bonds: ti.template(),
              clumps: ti.template(), periodic: ti.template()) -> ti.f64:
        """One step with the deck pose of row ``row`` of the pose table (parallel loops)."""
        self._pose_row(row)  # serial part, once per step
        self._one_step(n, dt, nbr, hist, buf, half, integrate, cohesion, bonds, clumps, periodic)
        return self.nb.max_disp2[None]

    @ti.kernel
    def _steps_team(self, n: ti.i32, dt: ti.f64, row0: ti.i32, count: ti.i32,
                    disp_limit: ti.f64, lever: ti.f64, builds_allowed: ti.i32,
                    nbr: ti.template(), hist: ti.template(), old_nbr: ti.template(),
                    old_hist: ti.template(), buf: ti.template(), half: ti.template(),
                    cohesion: ti.template(), bonds: ti.template(), clumps: ti.template(),
                    periodic: ti.template(), team: ti.template()) -> ti.i32:
        """Up to ``count`` steps in one launch, poses from rows row0, row0 + 1, ..., on the
        CPU threads of ``team`` (`kernels.team.Team`): one task per thread for the whole
        launch. Each thread takes its share (`Team.share`) of each step's phases (the pair
        sweep and the spheres' sums, then what is left of the others' shares, `Team.claim`;
        with fibres the bonds of each colour, then the spheres' integration; with clumps the
        clumps), with a barrier after each: a phase reads what the one before wrote. Each
        pair, sphere, bond and clump is computed by one thread, in the order of `_step`: the
        same results, bit for bit. Bonds of frozen spheres are cut
        by one thread, in bond order (`kernels.bodies.BodySteps.cut_frozen`). The launch ends
        after a step that broke a bond (the host splits the fibre).

        Before a step that needs a list build (the host's test in `advance`: the Verlet limit
        ``disp_limit`` [m], or the deck half a skin from its pose at the last build, ``lever``
        [m] as in `_deck_travel`) the team builds the list itself (`_team_rebuild`), up to
        ``builds_allowed`` times (the host does the builds that re-sort). It stops before a
        build it may not do, or that overflowed the list storage (``nb.overflow``: the host
        grows it and finishes the build). Returns the steps done, or -1 when the team did
        not meet at a barrier (its threads were not all running: the state is then half a
        step on); ``team_builds`` holds the builds done."""
        team.start()
        self.team_builds[None] = 0
        broken = 0
        if ti.static(bonds):
            broken = self.body_steps.bf.n_broken[None]
        ti.loop_config(block_dim=1)
        for member in range(ti.static(team.size)):
            done = 0
            builds = 0
            for k in range(count):
                # max_disp2 is final here, the same for every thread, until the next sphere loop
                if (2.0 * ti.sqrt(self.nb.max_disp2[None]) >= disp_limit
                        or self._travel(row0 + k, lever) >= 0.5 * self.nb.skin_f[None]):
                    if builds == builds_allowed:
                        break
                    if self._team_rebuild(team, member, row0 + k, n, nbr, hist, old_nbr,
                                          old_hist, buf, half, clumps, periodic):
                        break
                    builds += 1
                if member == 0:
                    self._pose_row(row0 + k)   # read only after the barrier below
                self._team_sweep(team, member, n, hist, buf, half, dt, cohesion, periodic)
                if team.barrier():
                    break
                self._team_sums(team, member, n, dt, buf, ti.static(not bonds))
                if team.barrier():
                    break
                if ti.static(bonds):
                    if self._team_bonds(team, member, n, dt):
                        break
                if ti.static(clumps):
                    c0, c1 = team.share(member, self.body_steps.cf.count[None])
                    for b in range(c0, c1):
                        self.body_steps.integrate_one(b, dt)
                        self._track_clump(b)
                    if team.barrier():
                        break
                done = k + 1
                if ti.static(bonds):
                    if self.body_steps.bf.n_broken[None] != broken:
                        break   # the host splits the fibre (a step hook) before the next step
            if member == 0:
                self.team_done[None] = done
                self.team_builds[None] = builds
        if team.failed():
            self.team_done[None] = -1
        return self.team_done[None]

    @ti.func
    def _team_sweep(self, team: ti.template(), member, n, hist: ti.template(), buf: ti.template(),
                    half: ti.template(), dt, cohesion: ti.template(), periodic: ti.template()):
        """Member ``member``'s part of `_pair_sweep` (`_steps_team`): the blocks (without
        blocks, runs of ``CHUNK`` half-list entries) of its share, then those left in the others'
        (`Team.claim`)."""
        team.reset_claims(member, SUM_PHASE)   # no member claims sums until the next barrier
        blocked = ti.static(self.pair_block > 1)
        count = self._blocks(n) if blocked else (self.nb.n_half[None] + CHUNK - 1) // CHUNK
        src = 0
        while src < ti.static(team.size):
            c = team.claim(member, (member + src) % ti.static(team.size), SWEEP_PHASE, count)
            if c < 0:
                src += 1
            elif ti.static(blocked):
                self._sweep_block(c, n, hist, buf, half, dt, cohesion, periodic)
            else:
                for e in range(c * CHUNK, ti.min((c + 1) * CHUNK, self.nb.n_half[None])):
                    self._sweep_entry(e, 0, hist, buf, half, dt, cohesion, periodic)

    @ti.func
    def _team_sums(self, team: ti.template(), member, n, dt, buf: ti.template(),
                   integrate: ti.template()):
        """Member ``member``'s part of the spheres' sums (`_sphere_sum`; with ``integrate``,
        and their integration) in `_steps_team`: the blocks of the pair sweep in its share,
        then those left in the others' (`Team.claim`)."""
        team.reset_claims(member, SWEEP_PHASE)   # no member claims in the sweep until its barrier
        block = ti.static(self.pair_block)
        src = 0
        while src < ti.static(team.size):
            c = team.claim(member, (member + src) % ti.static(team.size), SUM_PHASE,
                           self._blocks(n))
            if c < 0:
                src += 1
            else:
                for i in range(c * block, ti.min((c + 1) * block, n)):
                    self._sphere_sum(i, dt, buf, integrate)

    @ti.func
    def _team_bonds(self, team: ti.template(), member, n, dt):
        """Step (c) and the spheres' integration with fibres, by the team (`_steps_team`): the
        bonds of frozen spheres cut by member 0, each colour of bonds shared out, then each
        sphere's local damping and integration. Returns the failure flag of the barriers."""
        bs = self.body_steps
        stop = 0
        for _ in range(1):   # a block to break out of
            if member == 0:
                for b in range(bs.bf.count[None]):
                    bs.cut_frozen(b)
            stop = team.barrier()
            if stop:
                break
            c0, c1 = team.share(member, bs.bf.count[None])
            for b in range(c0, c1):
                bs.bond_one(b, 0, dt)
            stop = team.barrier()
            if stop:
                break
            for b in range(c0, c1):
                bs.bond_one(b, 1, dt)
            stop = team.barrier()
            if stop:
                break
            damped = bs.alpha[None] > 0.0
            c0, c1 = team.share(member, n)
            for i in range(c0, c1):
                if damped:
                    bs.damp_one(i)
                self._integrate_sphere(i, dt)
            stop = team.barrier()
        return stop

    @ti.func
    def _travel(self, row, lever):
        """`_deck_travel` of pose-table row ``row`` from ``deck_ref`` [m]."""
        dth = 0.0
        du = 0.0
        for c in ti.static(range(3)):
            a = self.pose_table[row, c] - self.deck_ref[None][c]
            b = self.pose_table[row, 3 + c] - self.deck_ref[None][3 + c]
            dth += a * a
            du += b * b
        return ti.sqrt(du) + ti.sqrt(dth) * lever

    @ti.func
    def _team_rebuild(self, team: ti.template(), member, row, n, nbr: ti.template(),
                      hist: ti.template(), old_nbr: ti.template(), old_hist: ti.template(),
                      buf: ti.template(), half: ti.template(), clumps: ti.template(),
                      periodic: ti.template()):
        """`rebuild` without a re-sort, then `_deck_candidates` for pose row ``row``, by the
        team: the same functions on the same items, so the same list and candidates. The
        parallel phases split their items among the team (`Team.share`), member 0 runs
        the serial ones (prefix sums, the counting sort's fill), a barrier after each phase.
        Returns 1 when the team must stop: a barrier failed, or the list does not fit its
        storage (``nb.overflow``; the old list is saved and the grids are filled)."""
        nb = self.nb
        stop = 0
        for _ in range(1):   # a block to break out of
            if ti.static(periodic):
                W = nb.period_f[None]
                c0, c1 = team.share(member, n)
                for i in range(c0, c1):
                    self._wrap_one(i, -0.5 * W, W)
                if ti.static(clumps):
                    cf = self.body_steps.cf
                    c0, c1 = team.share(member, cf.count[None])
                    for b in range(c0, c1):
                        clump_kernels.wrap_clump(cf, self.state.pos, b, -0.5 * W, W)
                stop = team.barrier()
                if stop:
                    break
            # save the list (`Neighbours.save_old`) and empty the buckets
            c0, c1 = team.share(member, n + 1)
            for i in range(c0, c1):
                nb.old_off[i] = nb.off[i]
            c0, c1 = team.share(member, nb.total[None])
            for k in range(c0, c1):
                nb.save_old_entry(k, nbr, hist, old_nbr, old_hist)
            for grid in ti.static(nb.grids()):
                c0, c1 = team.share(member, ti.static(grid.n_used + 1))
                for b in range(c0, c1):
                    grid.count[b] = 0
            stop = team.barrier()
            if stop:
                break
            for grid in ti.static(nb.grids()):   # `Neighbours.bin`
                c0, c1 = team.share(member, n)
                for i in range(c0, c1):
                    grid.bin_one(i, ti.static(grid.n_used), nb.small_radius_f[None], periodic)
            stop = team.barrier()
            if stop:
                break
            if member == 0:
                for grid in ti.static(nb.grids()):
                    _serial_scan(grid.count, grid.start, ti.static(grid.n_used + 1))
                    for i in range(n):
                        grid.place_one(i)
            stop = team.barrier()
            if stop:
                break
            for grid in ti.static(nb.grids()):
                c0, c1 = team.share(member, n)
                for m in range(c0, c1):
                    grid.copy_binned(m)
            stop = team.barrier()
            if stop:
                break
            c0, c1 = team.share(member, n)   # `Neighbours.build_lists`
            for i in range(c0, c1):
                nb.count_one(i, nbr, hist, old_nbr, old_hist, periodic, ti.static(nb.two_level),
                             True)
            stop = team.barrier()
            if stop:
                break
            if member == 0:
                nb.count_total(n, ti.static(nbr.shape[0]))
            stop = team.barrier()
            if stop or nb.overflow[None]:
                stop = 1
                break
            for i in range(c0, c1):
                nb.fill_one(i, nbr, hist, old_nbr, old_hist, periodic, ti.static(nb.two_level))
            stop = team.barrier()
            if stop:
                break
            for i in range(c0, c1):
                nb.mirror_one(i, nbr, buf)
            stop = team.barrier()
            if stop:
                break
            if member == 0:
                nb.half_total(n)
                nb.max_disp2[None] = 0.0
                self._pose_row(row)
                self.deck_ref[None] = ti.Vector([self.pose_table[row, c]
                                                 for c in ti.static(range(6))])
            stop = team.barrier()
            if stop:
                break
            for i in range(c0, c1):
                nb.half_one(i, nbr, hist, buf, half)
                self._deck_candidates_of(i, nb.skin_f[None])
            stop = team.barrier()
        return stop

    @ti.func
    def _track_clump(self, b):
        """`_track_loop` for the member spheres of clump b."""
        s = self.state
        cf = self.body_steps.cf
        for m in range(cf.tpl_count[cf.template[b]]):
            i = cf.sphere_of[cf.first[b] + m]
            if s.alive[i]:
                self._record_displacement(s.pos[i] - self.nb.x_ref[i])

    @ti.kernel
    def _load_poses(self, poses: ti.types.ndarray(dtype=ti.f64, ndim=2), rows: ti.i32):
        ti.loop_config(serialize=LOOPS.serial)
        for k, q in ti.ndrange(rows, 12):
            self.pose_table[k, q] = poses[k, q]

    @ti.func
    def _pose_row(self, row):
        q = ti.Vector([self.pose_table[row, c] for c in ti.static(range(12))])
        self._set_pose(q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7], q[8], q[9], q[10], q[11])

    @ti.func
    def _set_pose(self, th0, th1, th2, u0, u1, u2, du0, du1, du2, w0, w1, w2):
        """Deck pose fields from the rotation vector (Rodrigues' formula) and the rates."""
        th = ti.Vector([th0, th1, th2])
        ang = th.norm()
        Rm = ti.Matrix.identity(ti.f64, 3)
        if ang > 0.0:
            k = th / ang
            K = ti.Matrix([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
            Rm = Rm + ti.sin(ang) * K + (1.0 - ti.cos(ang)) * (K @ K)
        self.pose_R[None] = Rm
        self.pose_u[None] = ti.Vector([u0, u1, u2])
        self.pose_du[None] = ti.Vector([du0, du1, du2])
        self.pose_w[None] = ti.Vector([w0, w1, w2])

    @ti.kernel
    def _deck_candidates(self, n: ti.i32, margin: ti.f64, th0: ti.f64, th1: ti.f64, th2: ti.f64,
                         u0: ti.f64, u1: ti.f64, u2: ti.f64):
        """Bit mask per sphere of the deck slots it may touch before the next list build: those
        within R + margin now (margin = skin: the sphere moves < skin/2 and the deck < skin/2
        between builds, both enforced by the host)."""
        self._set_pose(th0, th1, th2, u0, u1, u2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.deck_ref[None] = ti.Vector([th0, th1, th2, u0, u1, u2])
        ti.loop_config(serialize=LOOPS.serial)
        for i in range(n):
            self._deck_candidates_of(i, margin)

    @ti.func
    def _deck_candidates_of(self, i, margin):
        """`_deck_candidates` of sphere i, for the deck pose of the pose fields."""
        s = self.state
        g = self.deck
        Rd = self.pose_R[None]
        centre = self.pose_c[None]
        x_cen = centre + self.pose_u[None]
        cand = 0
        if s.alive[i]:
            rr = s.radius[i] + margin
            p_d = centre + Rd.transpose() @ (s.pos[i] - x_cen)
            for pl in range(g.n_plates[None]):
                rot = g.rot[pl]
                p_l = rot.transpose() @ (p_d - g.origin[pl])
                n1, d1, n2, d2 = plate_contacts(p_l, rr, g.half_len[pl], g.half_wid[pl],
                                                g.thick[pl], g.hole_r[pl], g.pitch[pl],
                                                g.pattern[pl])
                if d1 < rr or d2 < rr:
                    cand |= 3 << (pl * SLOTS_PER_PLATE)
            for wl in range(g.n_walls[None]):
                dq = (p_d - g.wall_point[wl]).dot(g.wall_normal[wl])
                if dq < rr and dq > -margin:
                    cand |= 1 << (MAX_PLATES * SLOTS_PER_PLATE + wl)
        self.deck_cand[i] = cand

    @ti.kernel
    def _integrate(self, n: ti.i32, dt: ti.f64) -> ti.f64:
        self._integrate_loop(n, dt)
        return self.nb.max_disp2[None]

    @ti.func
    def _track_loop(self, n):
        """Largest displacement of clump members since the list build (the Verlet criterion)."""
        s = self.state
        for i in range(n):
            if s.alive[i] and s.body[i] >= 0:
                self._record_displacement(s.pos[i] - self.nb.x_ref[i])

    @ti.kernel
    def _track_members(self, n: ti.i32) -> ti.f64:
        self._track_loop(n)
        return self.nb.max_disp2[None]

    @ti.kernel
    def _wrap(self, n: ti.i32, clumps: ti.template()):
        """Periodic width: x of free and fibre spheres back into [-W/2, W/2); a clump's centre
        likewise, its members shifted with it (the scatter keeps them at centre + arm)."""
        W = self.nb.period_f[None]
        x0 = -0.5 * W
        ti.loop_config(serialize=LOOPS.serial)
        for i in range(n):
            self._wrap_one(i, x0, W)
        if ti.static(clumps):
            clump_kernels.wrap_clumps_func(self.body_steps.cf, self.state.pos, x0, W)

    @ti.func
    def _wrap_one(self, i, x0, W):
        """`_wrap` for sphere i, if it is free or in a fibre (clump members follow their clump)."""
        s = self.state
        if s.body[i] < 0:
            x = s.pos[i][0]
            s.pos[i][0] = x - W * ti.floor((x - x0) / W)

    @ti.kernel
    def _inverse_perm(self, n: ti.i32):
        ti.loop_config(serialize=LOOPS.serial)
        for k in range(n):
            self.new_index[self.nb.perm[k]] = k

    @ti.kernel
    def _permute(self, n: ti.i32):
        ti.loop_config(serialize=LOOPS.serial)
        for k in range(n):
            o = self.nb.perm[k]
            for q in ti.static(range(len(_FIELD_NAMES))):
                self._tmp_fields[q][k] = self._state_fields[q][o]
            for sl in range(N_WALL_SLOTS):
                self.tmp_wall_hist[sl, k] = self.wall_hist[sl, o]
            self.tmp_wall_touch[k] = self.wall_touch[o]
        ti.loop_config(serialize=LOOPS.serial)
        for k in range(n):
            for q in ti.static(range(len(_FIELD_NAMES))):
                self._state_fields[q][k] = self._tmp_fields[q][k]
            for sl in range(N_WALL_SLOTS):
                self.wall_hist[sl, k] = self.tmp_wall_hist[sl, k]
            self.wall_touch[k] = self.tmp_wall_touch[k]

    # ------------------------------------------------------------------ host
    def rebuild(self, list_only=False):
        """Rebuild the grid and the Verlet list (re-sorting now and then), growing on overflow.
        ``list_only``: the team's build found the storage too small (`_steps_team`); its wrap,
        saved list and grids stand, only the list is built."""
        nb = self.nb
        n = self.state.n
        resort = False
        if not list_only:
            if self.periodic:
                bodies = self.body_steps
                self._wrap(n, bodies is not None and bodies.cf is not None)
            nb.save_old()
            nb.bin()
            resort = self._resort_due()
            if resort:
                nb._cell_order_perm(n)
                self._permute(n)
                nb.bin()
                if self.permute_hooks:
                    self._inverse_perm(n)
                    for hook in self.permute_hooks:
                        hook(self, self.new_index)
        ok, total = nb.build_lists(resorted=resort)
        while not ok:
            nb.grow(total)
            ok, total = nb.build_lists(resorted=resort)
        self._need_build = False

    def _team_of(self, size):
        """The `kernels.team.Team` of ``size`` threads (made once: its fields are the
        kernels' template arguments)."""
        if size not in self._teams:
            self._teams[size] = Team(size)
        return self._teams[size]

    def _resort_due(self):
        """True when the next list build re-sorts the arrays."""
        return self._builds_before_resort() == 0

    def _builds_before_resort(self):
        """List builds before the next one that re-sorts the arrays (every ``resort_every``
        builds; with clumps or fibres only if permute hooks make their kernels follow; never:
        2^30)."""
        follows = self.permute_hooks or not (self.has_bodies or self.has_chains)
        if self.resort_every > 0 and follows:
            return -self.nb.builds % self.resort_every
        return 1 << 30

    def _deck_travel(self, poses):
        """Upper bound of how far any deck point moved since the last candidate update [m], for
        each pose row (k, 12) (theta, u, ...): |u - u_ref| + |theta - theta_ref| x lever."""
        if self._deck_ref is None:
            return np.full(len(poses), math.inf)
        dth = np.sqrt(np.sum((poses[:, 0:3] - self._deck_ref[0:3]) ** 2, axis=1))
        du = np.sqrt(np.sum((poses[:, 3:6] - self._deck_ref[3:6]) ** 2, axis=1))
        return du + dth * self.deck_lever

    def _tic(self):
        if self.timing:
            ti.sync()
        return time.perf_counter()

    def _toc(self, key, t0):
        if self.timing:
            ti.sync()
            self.timers[key] += time.perf_counter() - t0

    def step(self, t, dt, pose=None):
        """Advance the state by one step dt [s] from time t [s] with the current deck pose
        (`set_deck_pose`), or with ``pose`` = 12 floats (theta, u, du, w) for this step."""
        self.advance(t, dt, np.asarray(self.pose if pose is None else pose, float).reshape(1, 12))

    def advance(self, t, dt, poses):
        """Advance len(poses) steps of dt [s] from time t [s]; row k of ``poses`` (k, 12) is the
        deck pose (theta, u, du, w) of step k.

        The rows go to the device once (the pose table); the host works only at list builds.
        With ``batched`` the steps between two list builds run in one kernel launch, on one
        CPU thread or on the team of threads (`_steps_team`), which ends early after a step
        that broke a bond; otherwise one launch per step (Python launch overhead is ~0.1-0.3
        ms). Step hooks run after each launch. Force or integrate hooks and timing mode launch
        the phases of each step separately. All paths do the same operations in the same
        order: the same results, bit for bit.
        """
        poses = np.ascontiguousarray(poses, dtype=np.float64).reshape(-1, 12)
        for first in range(0, len(poses), POSE_ROWS):
            block = poses[first:first + POSE_ROWS]
            self._load_poses(block, len(block))
            self._advance_block(t + first * dt, dt, block)

    def _advance_block(self, t, dt, block):
        half_skin = 0.5 * self.skin
        # the JKR reach eats into the skin (0 without cohesion): see set_pair_table
        disp_limit = self.skin - self.cohesion_reach
        fused = not (self.force_hooks or self.integrate_hooks or self.timing)
        bodies = self.body_steps
        bonds = bodies is not None and bodies.bf is not None
        clumps = bodies is not None and bodies.cf is not None
        batched = fused and self.on_cpu and self.batched is not False
        # compile-time switches: runs without a cohesive pair use the Hertz-Mindlin kernel alone
        # (unchanged code, compile time and speed); gamma values themselves are runtime data
        flags = (self.cohesion_reach > 0.0, fused and bonds, fused and clumps, self.periodic)
        travel = self._deck_travel(block)
        row = 0
        while row < len(block):
            t0 = self._tic()
            n = self.state.n
            if (self._need_build or self._list_unfinished
                    or 2.0 * math.sqrt(self._disp2) >= disp_limit or travel[row] >= half_skin):
                self.rebuild(list_only=self._list_unfinished)
                self._list_unfinished = False
                self._disp2 = 0.0
                self._deck_ref = block[row, 0:6].copy()
                self._deck_candidates(n, self.skin, *block[row, 0:6].tolist())
                travel = self._deck_travel(block)
            self._toc("neighbours", t0)
            if batched:   # the team builds the lists itself
                nb = self.nb
                team = self._team_of(self.team if n >= self.team_min_spheres else 1)
                # from the host's list length and deck pose of the last build (a checkpoint
                # restores them on the host only)
                nb.total[None] = nb.n_pairs
                self.deck_ref.from_numpy(np.asarray(self._deck_ref, float))
                done = self._steps_team(n, dt, row, len(block) - row, disp_limit,
                                        self.deck_lever, self._builds_before_resort(),
                                        nb.nbr, nb.hist, nb.old_nbr, nb.old_hist, nb.buf,
                                        nb.half, *flags, team)
                if done < 0:
                    raise RuntimeError(
                        f"the {team.size} CPU threads of a step did not all run at once (a "
                        f"barrier waited {team.spin_limit[None]} spins); run on fewer "
                        "threads (--threads) or on a less busy machine")
                built = self.team_builds[None]
                if built:
                    nb.builds += built
                    nb.n_pairs = nb.total[None]
                    self._deck_ref = self.deck_ref.to_numpy()
                    travel = self._deck_travel(block)
                self._list_unfinished = bool(nb.overflow[None])
                # no step done: the first needed a build the team may not do (a re-sort)
                self._need_build = done == 0
                self._disp2 = nb.max_disp2[None]
                for hook in self.step_hooks:
                    hook(self, t + (row + done - 1) * dt, dt)
            else:
                self._disp2 = self._step_phases(t + row * dt, dt, row, fused, bonds, clumps, flags)
                done = 1
            self.steps += done
            self.launches += 1
            row += done

    def _step_phases(self, t, dt, row, fused, bonds, clumps, flags):
        """One step of pose-table row ``row``: one launch, or the phases apart (hooks, timing
        mode: synchronised timers at the cost of more launches). Returns max |d|^2 [m^2]."""
        n = self.state.n
        bodies = self.body_steps
        t0 = self._tic()
        d2 = self._step(n, dt, row, self.nb.nbr, self.nb.hist, self.nb.buf, self.nb.half, fused,
                        *flags)
        self._toc("contacts", t0)
        if not fused:
            t0 = self._tic()
            if bonds:
                bodies.fibre_forces(n, dt)
            for hook in self.force_hooks:  # (c) BOND CALL POINT: bond forces add here
                hook(self, t, dt)
            self._toc("hooks", t0)
            t0 = self._tic()
            d2 = self._integrate(n, dt)
            self._toc("integration", t0)
            if self.integrate_hooks or clumps:
                t0 = self._tic()
                if clumps:
                    bodies.clumps(dt)
                for hook in self.integrate_hooks:  # CLUMP CALL POINT: gather, integrate, scatter
                    hook(self, t, dt)
                d2 = self._track_members(n)
                self._toc("hooks", t0)
        for hook in self.step_hooks:
            hook(self, t, dt)
        return d2
