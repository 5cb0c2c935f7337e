"""Small per-step kernels the engine needs for clumps and fibres beyond ``clump.py``/``bond.py``.

* frozen fibre spheres (`BodySteps.fibre_forces`): a fibre sphere frozen by the domain floor
  (alive = 0, engine integrator) would hold the rest of its fibre like an anchor; each step
  every bond touching a frozen
  sphere is cut (broken = 2: no chain split needed) and its other sphere frozen too, so a
  fibre that leaves the domain stops being computed within one step per link.
* fibre local damping (`BodySteps.fibre_forces`): Cundall's local damping (Potyondy &
  Cundall 2004 Eq. 3) on the *total* load of fibre spheres including gravity, although the engine applies gravity as an
  acceleration inside its integrator: the load is damped as F + m g and stored back as
  F' - m g, so the integrator's + m g gives the damped total.
"""

import taichi as ti

from kernels import bond, clump

vec3 = ti.types.vector(3, ti.f64)


@ti.data_oriented
class Bonds(bond.BondFields):
    """`kernels.bond.BondFields` usable as an attribute inside `BodySteps` kernels."""


@ti.data_oriented
class Clumps(clump.ClumpFields):
    """`kernels.clump.ClumpFields` usable as an attribute inside `BodySteps` kernels."""


@ti.data_oriented
class BodySteps:
    """The per-step body work. The engine's step kernel calls `forces_func` and
    `integrate_func` inside its own launch (`kernels.engine.Engine.body_steps`): a kernel launch
    costs ~0.1 ms in Python here, more than the work of a few hundred clump spheres. The kernels
    `fibre_forces` and `clumps` run the same functions alone (the engine's timing mode).

    Parameters
    ----------
    state : kernels.state.State
    cf : kernels.clump.ClumpFields or None
    bf : kernels.bond.BondFields or None
    """

    def __init__(self, state, cf=None, bf=None):
        self.s = state
        self.cf = cf
        self.bf = bf
        self.g = ti.Vector.field(3, ti.f64, shape=())
        self.alpha = ti.field(ti.f64, shape=())

    def set_gravity(self, g):
        """Gravitational acceleration [m/s^2] used for clumps and fibre local damping."""
        self.g[None] = [float(v) for v in g]

    def set_local_damping(self, alpha):
        """Cundall's local damping coefficient alpha [-] of fibre spheres (0: off)."""
        self.alpha[None] = float(alpha)

    @ti.func
    def forces_func(self, n, dt):
        """Step (c) for fibres: cut bonds of frozen spheres (module docstring), add bond loads
        (`kernels.bond.bond_forces_func`), then local damping when alpha > 0."""
        bf = self.bf
        for b in range(bf.count[None]):
            self.cut_frozen(b)
        bond.bond_forces_func(bf, self.s.pos, self.s.vel, self.s.omega, self.s.radius,
                              self.s.inv_mass, self.s.force, self.s.torque, dt)
        if self.alpha[None] > 0.0:
            for i in range(n):
                self.damp_one(i)

    @ti.func
    def cut_frozen(self, b):
        """Bond b cut (broken = 2) if one of its spheres is frozen, and the other frozen too.
        Called for b = 0, 1, ... in turn, a frozen sphere cuts a whole fibre in one pass."""
        s = self.s
        bf = self.bf
        if bf.broken[b] == 0:
            i = bf.i[b]
            j = bf.j[b]
            if s.alive[i] == 0 or s.alive[j] == 0:
                s.alive[i] = 0
                s.alive[j] = 0
                bf.broken[b] = 2

    @ti.func
    def bond_one(self, b, phase, dt):
        """Bond b's loads on its two spheres if it is intact and of colour ``phase`` (0 or 1:
        no two bonds of one colour share a sphere, `kernels.bond.bond_forces_func`)."""
        s = self.s
        bond.bond_of_phase(self.bf, b, phase, s.pos, s.vel, s.omega, s.radius, s.inv_mass,
                           s.force, s.torque, dt)

    @ti.func
    def damp_one(self, i):
        """Cundall's local damping of fibre sphere i's load (module docstring)."""
        s = self.s
        if s.chain[i] >= 0 and s.alive[i] and s.inv_mass[i] > 0.0:
            alpha = self.alpha[None]
            mg = self.g[None] / s.inv_mass[i]
            f = s.force[i] + mg
            f -= alpha * ti.abs(f) * ti.math.sign(s.vel[i])
            s.force[i] = f - mg
            t = s.torque[i]
            s.torque[i] = t - alpha * ti.abs(t) * ti.math.sign(s.omega[i])

    @ti.func
    def integrate_func(self, dt):
        """Steps (d)+(e) for clumps: `kernels.clump.clump_step` (order 2) with gravity at the
        centre of mass."""
        s = self.s
        clump.clump_step(self.cf, s.pos, s.vel, s.omega, s.force, s.torque, dt, self.g[None], 2)

    @ti.func
    def integrate_one(self, b, dt):
        """Clump b's part of `integrate_func`."""
        s = self.s
        clump.clump_step_one(self.cf, b, s.pos, s.vel, s.omega, s.force, s.torque, dt,
                             self.g[None], 2)

    @ti.kernel
    def fibre_forces(self, n: ti.i32, dt: ti.f64):
        self.forces_func(n, dt)

    @ti.kernel
    def clumps(self, dt: ti.f64):
        self.integrate_func(dt)
