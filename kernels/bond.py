"""Beam bonds between consecutive spheres of a fibre (parallel-bond / Euler-Bernoulli beam).

Model
-----
A bond joins spheres i (link k) and j (link k+1) of one chain.  It is the parallel bond
of Potyondy & Cundall (2004, Int. J. Rock Mech. Min. Sci. 41:1329, Eqs. 6-13) with the
stiffnesses of an Euler-Bernoulli beam of the fibre's section, as used for flexible
fibres by Guo et al. (2013, Powder Technol. 249:386, "Validation and time step
determination of discrete element modeling of flexible fibers").  With n = unit vector
i -> j, L0 the rest length, bond point x_c = midpoint of the centres, and the relative
motion of j with respect to i:

* axial (total form, no drift):  F_n = -k_n (|x_j - x_i| - L0) n,          k_n = E A / L0
* shear (incremental):           dF_s = -k_s du_s,  du_s = tangential part of the
  relative velocity of the two spheres' material points at x_c, times dt
* twisting (incremental):        dM_t = -k_t (w_j - w_i).n n dt,            k_t = G J / L0
* bending (incremental):         dM_b = -k_b (w_j - w_i)_perp dt,          k_b = E I / L0

with A = pi d^2/4, I = pi d^4/64, J = 2 I.  The shear stiffness is chosen as
**k_s = 12 E I / L0^3**, not G A / L0, for this reason: in a plane with transverse
displacements w and rotations theta of the two nodes, the shear displacement at the
midpoint is u_s = w_j - w_i - L0 (theta_i + theta_j)/2, and the Euler-Bernoulli beam
element's strain energy (Hermite cubics) splits exactly as

    U = (E I / 2 L0) (theta_j - theta_i)^2 + (12 E I / 2 L0^3) u_s^2

(expand U = 1/2 u^T K u of the standard 4x4 element matrix).  So a chain of these
bonds has exactly the stiffness matrix of an Euler-Bernoulli finite-element beam, whose
nodal deflections are exact for nodal loads: the cantilever test needs no fitted
factor.  (G A / L0 would add Timoshenko-like shear flexibility that a slender fibre
does not have and, for L0 ~ d, would be 3-4 times stiffer in shear than the beam.)

The load on j is F = F_n + F_s + F_damp and the moment M = M_t + M_b + M_damp; sphere j
receives F and M + (x_c - x_j) x F, sphere i receives -F and -M + (x_c - x_i) x (-F),
so the bond conserves linear and angular momentum.  Each step the stored F_s, M_t, M_b
are first rotated with the bond: by the minimal rotation taking last step's n to the
current n, then about n by the pair's mean spin (w_i + w_j).n dt, and re-projected
(F_s, M_b perpendicular to n, M_t along n) -- PC2004 Sec. 2.4 and the usual
objectivity correction of incremental bonds.

Damping: a dashpot in parallel with each spring, c = 2 zeta sqrt(k m*) for the axial
and shear parts (m* = reduced mass of the pair) and c = 2 zeta sqrt(k I*) for bending
and twisting (I* = reduced moment of inertia, spheres I = 2/5 m r^2), zeta the bond's
damping ratio; dashpot forces are not stored in the history.

Breakage (PC2004 Eq. 11-12): with the spring parts, sigma = T/A + |M_b| r/I (T = axial
tension) and tau = |F_s|/A + |M_t| r/J; when sigma >= sigma_c or tau >= tau_c the bond
breaks for good (``broken[b] = 1``, ``n_broken[None] += 1``) and stops acting in that
step.  ``split_broken_chains`` then gives the spheres beyond the break a new chain id, so
the engine's rule "no contacts between bonded neighbours" (same chain, |dlink| <= 1)
lets the two ends touch again.

Quasi-static settling: ``local_damping`` (PC2004 Eq. 3) is offered for fibres; see there.

Periodic width: with ``periodic = True`` (a compile-time switch, set before the first kernel
that uses the bonds is compiled) and ``period[None]`` = W the bond vector is the nearest image
across x, so a fibre straddling the boundary keeps its shape while its spheres are wrapped one
by one. Without it (default) the kernels are compiled exactly as before.

Determinism: every bond is computed exactly once per step and bonds sharing a sphere
are in different phases (phase = link of sphere i mod 2), each phase a separate loop,
so each sphere receives its bond loads in a fixed order whatever the thread count.
"""

import numpy as np
import taichi as ti

vec3 = ti.types.vector(3, ti.f64)


class BondFields:
    """Fixed-capacity Taichi fields for beam bonds (live count ``count[None]``).

    Per bond b: sphere indices ``i``, ``j``; ``phase`` (0/1); ``rest_length`` [m];
    stiffnesses ``kn``, ``ks`` [N/m], ``kb``, ``kt`` [N m/rad]; section ``area`` [m^2],
    ``second_moment`` I [m^4], ``polar_moment`` J [m^4], ``radius`` [m]; ``zeta``
    damping ratio [-]; strengths ``sigma_c``, ``tau_c`` [Pa] (<= 0: unbreakable);
    history ``fs`` [N], ``mt``, ``mb`` [N m] and last ``normal``; ``broken`` (0 intact,
    1 broken, 2 broken and chain split); diagnostics ``tension`` [N], ``sigma``,
    ``tau`` [Pa] of the last step. ``periodic`` (bool, compile-time) and ``period[None]``:
    periodic width W [m] in x (module docstring).
    """

    def __init__(self, max_bonds: int):
        n = max(1, max_bonds)
        self.count = ti.field(ti.i32, shape=())
        self.periodic = False
        self.period = ti.field(ti.f64, shape=())
        self.n_broken = ti.field(ti.i32, shape=())
        self.next_chain = ti.field(ti.i32, shape=())
        self.i = ti.field(ti.i32, n)
        self.j = ti.field(ti.i32, n)
        self.phase = ti.field(ti.i32, n)
        self.broken = ti.field(ti.i32, n)
        for name in ("rest_length", "kn", "ks", "kb", "kt", "area", "second_moment", "polar_moment",
                     "radius", "zeta", "sigma_c", "tau_c", "tension", "sigma", "tau"):
            setattr(self, name, ti.field(ti.f64, n))
        self.fs = ti.Vector.field(3, ti.f64, n)
        self.mt = ti.Vector.field(3, ti.f64, n)
        self.mb = ti.Vector.field(3, ti.f64, n)
        self.normal = ti.Vector.field(3, ti.f64, n)

    def set_bonds(self, i, j, link_i, stiffness, zeta=0.0, sigma_c=0.0, tau_c=0.0, next_chain=0) -> None:
        """Upload bonds; call :func:`reset_bonds` afterwards.

        Parameters
        ----------
        i, j : (nb,) int
            Sphere indices, j the next link after i.
        link_i : (nb,) int
            Link index of sphere i (sets the phase).
        stiffness : BeamBondStiffness or sequence of them (pipeline.templates)
        zeta, sigma_c, tau_c : float or (nb,)
            Damping ratio [-], tensile and shear strength [Pa] (<= 0: unbreakable).
        next_chain : int
            First unused chain id (for :func:`split_broken_chains`).
        """
        nb = len(i)
        st = list(stiffness) if isinstance(stiffness, (list, tuple)) else [stiffness] * nb
        cols = {
            "i": np.asarray(i, np.int32), "j": np.asarray(j, np.int32),
            "phase": (np.asarray(link_i, np.int64) % 2).astype(np.int32),
            "kn": [s.axial for s in st], "ks": [s.shear for s in st], "kb": [s.bending for s in st],
            "kt": [s.twisting for s in st], "area": [s.area for s in st],
            "second_moment": [s.second_moment for s in st], "polar_moment": [s.polar_moment for s in st],
            "radius": [s.radius for s in st],
            "zeta": np.broadcast_to(np.asarray(zeta, float), (nb,)),
            "sigma_c": np.broadcast_to(np.asarray(sigma_c, float), (nb,)),
            "tau_c": np.broadcast_to(np.asarray(tau_c, float), (nb,)),
        }
        for name, values in cols.items():
            f = getattr(self, name)
            buf = f.to_numpy()
            buf[:nb] = np.asarray(values)
            f.from_numpy(buf)
        self.count[None] = nb
        self.n_broken[None] = 0
        self.next_chain[None] = next_chain


@ti.kernel
def reset_bonds(bf: ti.template(), pos: ti.template(), rest_from_positions: ti.template()):
    """Zero the history and set each bond's normal (and, if asked, its rest length) from ``pos``."""
    for b in range(bf.count[None]):
        d = _bond_vector(bf, pos, bf.i[b], bf.j[b])
        bf.normal[b] = d.normalized()
        if ti.static(rest_from_positions):
            bf.rest_length[b] = d.norm()
        bf.fs[b] = vec3(0.0, 0.0, 0.0)
        bf.mt[b] = vec3(0.0, 0.0, 0.0)
        bf.mb[b] = vec3(0.0, 0.0, 0.0)
        bf.broken[b] = 0


@ti.func
def _bond_vector(bf: ti.template(), pos: ti.template(), i, j):
    """x_j - x_i [m], the nearest image across the periodic width ``bf.period`` (if
    ``bf.periodic``)."""
    d = pos[j] - pos[i]
    if ti.static(bf.periodic):
        W = bf.period[None]
        d[0] -= W * ti.round(d[0] / W)
    return d


@ti.func
def _arm_j(bf: ti.template(), pos: ti.template(), xc, i, j, d):
    """The bond point xc from sphere j's centre [m], or from j's image next to i across a
    periodic width."""
    arm = xc - pos[j]
    if ti.static(bf.periodic):
        arm = xc - (pos[i] + d)
    return arm


@ti.func
def _rotate(v: vec3, k: vec3, c: ti.f64) -> vec3:
    """Rotate v by the rotation taking unit a to unit b, k = a x b, c = a . b (Rodrigues)."""
    out = v
    if c > -1.0 + 1e-12:
        out = c * v + k.cross(v) + k * (k.dot(v) / (1.0 + c))
    return out


@ti.func
def _spin(v: vec3, n: vec3, ca: ti.f64, sa: ti.f64) -> vec3:
    """Rotate v about unit n by the angle whose cosine and sine are ``ca``, ``sa``."""
    return ca * v + sa * n.cross(v) + (1.0 - ca) * n * n.dot(v)


@ti.func
def _one_bond(bf: ti.template(), b, pos: ti.template(), vel: ti.template(), omega: ti.template(),
              radius: ti.template(), inv_mass: ti.template(), force: ti.template(), torque: ti.template(),
              dt: ti.f64):
    i = bf.i[b]
    j = bf.j[b]
    d = pos[j] - pos[i]
    if ti.static(bf.periodic):
        d = _bond_vector(bf, pos, i, j)
    dist = d.norm()
    n = d / dist
    # carry the history with the bond: minimal rotation old n -> n, then the pair's mean spin
    n_old = bf.normal[b]
    k = n_old.cross(n)
    c = n_old.dot(n)
    spin = 0.5 * (omega[i] + omega[j]).dot(n) * dt
    # the spin per step is tiny: a series is exact to round-off below 1e-2 rad and saves the trig
    s2 = spin * spin
    ca = 1.0 - 0.5 * s2 * (1.0 - s2 / 12.0)
    sa = spin * (1.0 - s2 / 6.0 * (1.0 - s2 / 20.0))
    if ti.abs(spin) > 1e-2:
        ca = ti.cos(spin)
        sa = ti.sin(spin)
    fs = _spin(_rotate(bf.fs[b], k, c), n, ca, sa)
    mt = _spin(_rotate(bf.mt[b], k, c), n, ca, sa)
    mb = _spin(_rotate(bf.mb[b], k, c), n, ca, sa)
    fs -= fs.dot(n) * n
    mb -= mb.dot(n) * n
    mt = mt.dot(n) * n
    # relative motion of j's material point at the bond point with respect to i's
    xc = pos[i] + 0.5 * d
    vc = (vel[j] + omega[j].cross(_arm_j(bf, pos, xc, i, j, d))) - (vel[i] + omega[i].cross(xc - pos[i]))
    vn = vc.dot(n) * n
    vs = vc - vn
    wr = omega[j] - omega[i]
    wn = wr.dot(n) * n
    ws = wr - wn
    fs -= bf.ks[b] * vs * dt
    mt -= bf.kt[b] * wn * dt
    mb -= bf.kb[b] * ws * dt
    stretch = dist - bf.rest_length[b]
    tension = bf.kn[b] * stretch
    sigma = tension / bf.area[b] + mb.norm() * bf.radius[b] / bf.second_moment[b]
    tau = fs.norm() / bf.area[b] + mt.norm() * bf.radius[b] / bf.polar_moment[b]
    bf.tension[b] = tension
    bf.sigma[b] = sigma
    bf.tau[b] = tau
    if (bf.sigma_c[b] > 0.0 and sigma >= bf.sigma_c[b]) or (bf.tau_c[b] > 0.0 and tau >= bf.tau_c[b]):
        bf.broken[b] = 1
        ti.atomic_add(bf.n_broken[None], 1)
        bf.fs[b] = vec3(0.0, 0.0, 0.0)
        bf.mt[b] = vec3(0.0, 0.0, 0.0)
        bf.mb[b] = vec3(0.0, 0.0, 0.0)
    else:
        bf.fs[b] = fs
        bf.mt[b] = mt
        bf.mb[b] = mb
        bf.normal[b] = n
        # dashpots in parallel with the springs
        zeta = bf.zeta[b]
        fd = vec3(0.0, 0.0, 0.0)
        md = vec3(0.0, 0.0, 0.0)
        if zeta > 0.0:
            im = inv_mass[i] + inv_mass[j]
            ii = inv_mass[i] / (0.4 * radius[i] ** 2) + inv_mass[j] / (0.4 * radius[j] ** 2)
            if im > 0.0:
                fd = -2.0 * zeta * (ti.sqrt(bf.kn[b] / im) * vn + ti.sqrt(bf.ks[b] / im) * vs)
                md = -2.0 * zeta * (ti.sqrt(bf.kt[b] / ii) * wn + ti.sqrt(bf.kb[b] / ii) * ws)
        f = -tension * n + fs + fd
        m = mt + mb + md
        force[j] = force[j] + f
        force[i] = force[i] - f
        torque[j] = torque[j] + (m + _arm_j(bf, pos, xc, i, j, d).cross(f))
        torque[i] = torque[i] + (-m - (xc - pos[i]).cross(f))


@ti.func
def bond_forces_func(bf: ti.template(), pos: ti.template(), vel: ti.template(), omega: ti.template(),
                     radius: ti.template(), inv_mass: ti.template(), force: ti.template(),
                     torque: ti.template(), dt: ti.f64):
    """Add all intact bonds' loads to ``force``/``torque`` (ti.func: call inside a kernel)."""
    for b in range(bf.count[None]):
        bond_of_phase(bf, b, 0, pos, vel, omega, radius, inv_mass, force, torque, dt)
    for b in range(bf.count[None]):
        bond_of_phase(bf, b, 1, pos, vel, omega, radius, inv_mass, force, torque, dt)


@ti.func
def bond_of_phase(bf: ti.template(), b, phase, pos: ti.template(), vel: ti.template(),
                  omega: ti.template(), radius: ti.template(), inv_mass: ti.template(),
                  force: ti.template(), torque: ti.template(), dt: ti.f64):
    """Bond b's loads (`bond_forces_func`) if it is intact and of colour ``phase``."""
    if bf.phase[b] == phase and bf.broken[b] == 0:
        _one_bond(bf, b, pos, vel, omega, radius, inv_mass, force, torque, dt)


@ti.kernel
def bond_forces(bf: ti.template(), pos: ti.template(), vel: ti.template(), omega: ti.template(),
                radius: ti.template(), inv_mass: ti.template(), force: ti.template(), torque: ti.template(),
                dt: ti.f64):
    """Step (c): add the fibre bonds' forces [N] and torques about the sphere centres [N m].

    Parameters
    ----------
    bf : BondFields
    pos, vel, omega : per-sphere ti.Vector.field(3, f64) at time t_n [m], [m/s], [rad/s]
    radius, inv_mass : per-sphere ti.field(f64) [m], [1/kg] (0: fixed sphere)
    force, torque : per-sphere ti.Vector.field(3, f64), accumulated into
    dt : float
        Time step [s] (history increment).
    """
    bond_forces_func(bf, pos, vel, omega, radius, inv_mass, force, torque, dt)


@ti.func
def local_damping_func(vel: ti.template(), omega: ti.template(), force: ti.template(), torque: ti.template(),
                       chain: ti.template(), n_spheres: ti.i32, alpha: ti.f64):
    """Cundall's local (non-viscous) damping on fibre spheres (ti.func: call inside a kernel)."""
    for i in range(n_spheres):
        if chain[i] >= 0:
            f = force[i]
            t = torque[i]
            force[i] = f - alpha * ti.abs(f) * ti.math.sign(vel[i])
            torque[i] = t - alpha * ti.abs(t) * ti.math.sign(omega[i])


@ti.kernel
def local_damping(vel: ti.template(), omega: ti.template(), force: ti.template(), torque: ti.template(),
                  chain: ti.template(), n_spheres: ti.i32, alpha: ti.f64):
    """Optional quasi-static relaxation of fibres: F_k -= alpha |F_k| sign(v_k) per component.

    Potyondy & Cundall (2004) Eq. 3 (PFC's default alpha = 0.7).  It removes a fixed
    fraction of the work of the *total* unbalanced load (bonds, contacts and gravity),
    damping every mode alike, so a bonded structure reaches static equilibrium in a few
    periods of its slowest mode, which bond dashpots (stiffness-proportional, weak on
    slow modes) cannot do.  It is not a physical dissipation: use it to settle, not
    for dynamics.  Call after gravity, before the integration; only spheres with
    ``chain >= 0`` are affected.

    Parameters
    ----------
    vel, omega : per-sphere velocity [m/s] and angular velocity [rad/s]
    force, torque : per-sphere total load [N], [N m], modified in place
    chain : per-sphere chain id (-1: not a fibre sphere)
    n_spheres : live sphere count
    alpha : damping coefficient in [0, 1)
    """
    local_damping_func(vel, omega, force, torque, chain, n_spheres, alpha)


@ti.kernel
def split_broken_chains(bf: ti.template(), chain: ti.template(), link: ti.template(), n_spheres: ti.i32):
    """Give the spheres beyond each newly broken bond a new chain id (serial; call when
    ``n_broken`` grew).  Order-independent: each break splits the chain that holds j."""
    ti.loop_config(serialize=True)
    for b in range(bf.count[None]):
        if bf.broken[b] == 1:
            j = bf.j[b]
            old = chain[j]
            first = link[j]
            new = bf.next_chain[None]
            bf.next_chain[None] = new + 1
            for s in range(n_spheres):
                if chain[s] == old and link[s] >= first:
                    chain[s] = new
            bf.broken[b] = 2


@ti.kernel
def remap_bonds(bf: ti.template(), new_index: ti.template()):
    """After the engine re-orders its spheres (``new_index[old] = new``), follow them."""
    for b in range(bf.count[None]):
        bf.i[b] = new_index[bf.i[b]]
        bf.j[b] = new_index[bf.j[b]]
