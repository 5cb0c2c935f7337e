"""Contact law checks: one pair in a tiny kernel, then Chung & Ooi (2011) impact benchmarks 1-3.

Theory: Hertz elastic impact (NOTES.md, `pipeline.dem.hertz_impact`) and the Chung & Ooi table
in NOTES.md; restitution with and without the clamp of the normal force (NOTES.md values).
Tolerance for the Hertz numbers: 1 % (issue 3); contact duration is resolved to one step.
"""

import math

import numpy as np
import pytest

from pipeline.dem import Simulation, hertz_impact, sphere_mass
from pipeline.scenario import scenario_from_text

SQ56 = math.sqrt(5.0 / 6.0)


def _pure_pair(ti, delta, n, v_rel, hist, R, m, E, G, beta, mu, dt, clamp):
    from kernels.contact import hertz_mindlin

    out = ti.Vector.field(3, ti.f64, shape=4)

    @ti.kernel
    def k():
        fn, fn_el, ft, h = hertz_mindlin(delta, ti.Vector(n), ti.Vector(v_rel), ti.Vector(hist),
                                         R, m, m / 3.5, E, G, beta, mu, dt, clamp)
        out[0] = ti.Vector([fn, fn_el, 0.0])
        out[1] = ft
        out[2] = h

    k()
    o = out.to_numpy()
    return o[0, 0], o[0, 1], o[1], o[2]


def test_hertz_mindlin_one_pair(taichi):
    """Elastic force, damping sign and size, tangential spring and Coulomb cap on one pair."""
    from kernels.contact import damping_beta

    R, m, E, G, dt = 0.01, 0.02, 1e9, 4e8, 1e-7
    delta = 1e-4
    beta = damping_beta(0.5)
    # approaching along n at 1 m/s: elastic + damping, both repulsive
    fn, fn_el, ft, h = _pure_pair(taichi, delta, [0, 0, 1], [0, 0, -1.0], [0, 0, 0], R, m, E, G,
                                  beta, 0.5, dt, 0)
    assert fn_el == pytest.approx(4 / 3 * E * math.sqrt(R) * delta**1.5, rel=1e-12)
    s_n = 2 * E * math.sqrt(R * delta)
    assert fn - fn_el == pytest.approx(-2 * SQ56 * beta * math.sqrt(s_n * m) * 1.0, rel=1e-12)
    assert fn > fn_el > 0
    # sticking tangential spring: h = old (projected) + v_t dt, F = -St h - gamma_t v_t
    s_t = 8 * G * math.sqrt(R * delta)
    fn, fn_el, ft, h = _pure_pair(taichi, delta, [0, 0, 1], [1e-3, 0, 0], [1e-9, 0, 3e-9], R, m,
                                  E, G, beta, 0.5, dt, 0)
    assert h == pytest.approx([1e-9 + 1e-3 * dt, 0, 0], rel=1e-12)   # normal part projected out
    gt = -2 * SQ56 * beta * math.sqrt(s_t * m)
    x = gt * dt / (m / 3.5)  # the damping integrated over the step for the slip (3.5/m: turning)
    assert ft[0] == pytest.approx(-s_t * h[0] - gt * (1 - math.exp(-x)) / x * 1e-3, rel=1e-12)
    # sliding: |Ft| = mu |Fn| and the history is reset to the limit
    fn, fn_el, ft, h = _pure_pair(taichi, delta, [0, 0, 1], [0.0, 0, 0], [1e-3, 0, 0], R, m, E,
                                  G, beta, 0.3, dt, 0)
    assert np.linalg.norm(ft) == pytest.approx(0.3 * abs(fn), rel=1e-12)
    assert np.linalg.norm(h) == pytest.approx(0.3 * abs(fn) / s_t, rel=1e-12)
    # separating fast: attraction allowed by default, clamped to 0 on request
    fn, *_ = _pure_pair(taichi, delta, [0, 0, 1], [0, 0, 50.0], [0, 0, 0], R, m, E, G, beta, 0.3,
                        dt, 0)
    assert fn < 0
    fn, *_ = _pure_pair(taichi, delta, [0, 0, 1], [0, 0, 50.0], [0, 0, 0], R, m, E, G, beta, 0.3,
                        dt, 1)
    assert fn == 0.0


def _scenario(materials, interactions, particles, dt, duration, deck=None, dem_extra=""):
    mats = "\n".join(f"  {k}: {{density: {v[2]}, youngs_modulus: {v[0]}, poisson: {v[1]}}}"
                     for k, v in materials.items())
    ints = "\n".join(f"  - {{materials: [{a}, {b}], restitution: {e}, friction: {mu}, "
                     f"rolling_friction: {mur}}}" for a, b, e, mu, mur in interactions)
    parts = "\n".join(f"  - {{material: {m}, radius: {r}, position: {list(p)}, "
                      f"velocity: {list(v)}}}" for m, r, p, v in particles)
    deck_txt = f"deck: {deck}\n" if deck else ""
    return scenario_from_text(
        f"dem: {{duration: {duration}, time_step: {dt}, output_interval: {duration}, "
        f"gravity: [0, 0, 0]{dem_extra}}}\nmaterials:\n{mats}\ninteractions:\n{ints}\n"
        f"{deck_txt}particles:\n{parts}\n")


def _track(sim, overlap_of, n_steps):
    """Step-by-step max overlap, max |Fz| per contact and contact duration (steps * dt)."""
    dmax = fmax = steps_in = None
    for _ in range(n_steps):
        sim.advance(1)
        pos, force = sim.by_id("pos", "force")
        d, f = overlap_of(pos, force)
        if dmax is None:
            dmax, fmax, steps_in = np.zeros_like(d), np.zeros_like(d), np.zeros_like(d)
        inside = d > 0
        dmax = np.maximum(dmax, d)
        fmax = np.maximum(fmax, np.where(inside, f, 0))
        steps_in += inside
    return dmax, fmax, steps_in * sim.dt


def test_slip_damping_is_the_exact_step_integral(taichi):
    """`slip_damping` returns gamma (1 - exp(-x)) / x, x = gamma dt / m_slip, for x from 1e-9
    to 30, against numpy's expm1 (which keeps the digits that 1 - exp(-x) cancels), within
    the error of its two forms: up to x = 0.125 the power series to its 11th term (4 units of
    eps), above it 1 - exp(-x), which loses the digits of x (about eps / x, 4 units of eps / x
    allowed); and it never exceeds m_slip / dt."""
    from kernels.contact import SLIP_SERIES_MAX, slip_damping

    edge = SLIP_SERIES_MAX * (1 + np.array([-1e-12, 0.0, 1e-12]))
    x = np.r_[np.geomspace(1e-9, 30.0, 200), np.linspace(0.0, 0.125, 101)[1:], edge]
    out = taichi.field(taichi.f64, shape=len(x))
    xs = taichi.field(taichi.f64, shape=len(x))
    xs.from_numpy(x)

    @taichi.kernel
    def k():
        for q in range(len(x)):
            out[q] = slip_damping(xs[q], 1.0, 1.0)   # m_slip = dt = 1: gamma = x

    k()
    got = out.to_numpy()
    want = -np.expm1(-x)
    eps = np.finfo(float).eps
    bound = np.where(x <= SLIP_SERIES_MAX, 4 * eps, 4 * eps / np.minimum(x, 1.0))
    assert np.all(np.abs(got - want) / want < bound)
    assert np.all(got <= 1.0)


def test_chung_ooi_1_two_spheres_head_on(taichi):
    """Test 1: equal spheres at +-10 m/s, glass and limestone, elastic (e = 1, mu = 0)."""
    R = 0.01
    mats = {"glass": (48e9, 0.20, 2800), "limestone": (20e9, 0.25, 2500)}
    parts = [("glass", R, (0, 0, -R), (0, 0, 10.0)), ("glass", R, (0, 0, R), (0, 0, -10.0)),
             ("limestone", R, (0.1, 0, -R), (0, 0, 10.0)),
             ("limestone", R, (0.1, 0, R), (0, 0, -10.0))]
    ints = [("glass", "glass", 1.0, 0.0, 0.0), ("limestone", "limestone", 1.0, 0.0, 0.0),
            ("glass", "limestone", 1.0, 0.0, 0.0)]
    dt = 1e-7
    sim = Simulation(_scenario(mats, ints, parts, dt, 1e-4))

    def overlap(pos, force):
        d = np.array([2 * R - (pos[1, 2] - pos[0, 2]), 2 * R - (pos[3, 2] - pos[2, 2])])
        return d, np.array([abs(force[1, 2]), abs(force[3, 2])])

    dmax, fmax, tc = _track(sim, overlap, 700)
    vel = sim.by_id("vel")
    for k, name in enumerate(mats):
        E, nu, rho = mats[name]
        m = sphere_mass(R, rho)
        d_th, f_th, t_th = hertz_impact(m / 2, R / 2, E / (2 * (1 - nu**2)), 20.0)
        assert dmax[k] == pytest.approx(d_th, rel=0.01)
        assert fmax[k] == pytest.approx(f_th, rel=0.01)
        assert tc[k] == pytest.approx(t_th, rel=0.01)
        assert abs(vel[2 * k, 2]) == pytest.approx(10.0, rel=1e-3)  # elastic rebound
    # the published glass numbers (NOTES.md table)
    assert (fmax[0], dmax[0], tc[0]) == pytest.approx((10.70e3, 274.1e-6, 40.3e-6), rel=0.01)




RIGID = (1e25, 0.3, 7800)  # a rigid plane: E* = E_s/(1 - nu_s^2) to 1e-14


def test_chung_ooi_2_sphere_on_rigid_plane(taichi):
    """Test 2: sphere on a rigid plane at 0.2 m/s, Al and Mg alloys, elastic."""
    R = 0.1
    mats = {"al": (70e9, 0.30, 2699), "mg": (40e9, 0.35, 1800), "rigid": RIGID}
    parts = [("al", R, (-0.5, 0, R), (0, 0, -0.2)), ("mg", R, (0.5, 0, R), (0, 0, -0.2))]
    ints = [("al", "rigid", 1.0, 0.0, 0.0), ("mg", "rigid", 1.0, 0.0, 0.0),
            ("al", "mg", 1.0, 0.0, 0.0)]
    deck = "{material: rigid, length: 2.0, width: 2.0, thickness: 0.05}"
    dt = 1e-6
    sim = Simulation(_scenario(mats, ints, parts, dt, 2e-3, deck))

    def overlap(pos, force):
        return R - pos[:2, 2], force[:2, 2]

    dmax, fmax, tc = _track(sim, overlap, 1200)
    for k, name in enumerate(("al", "mg")):
        E, nu, rho = mats[name]
        d_th, f_th, t_th = hertz_impact(sphere_mass(R, rho), R, E / (1 - nu**2), 0.2)
        assert dmax[k] == pytest.approx(d_th, rel=0.01)
        assert fmax[k] == pytest.approx(f_th, rel=0.01)
        assert tc[k] == pytest.approx(t_th, rel=0.01)
    assert (fmax[0], dmax[0], tc[0]) == pytest.approx((11.37e3, 49.7e-6, 731.7e-6), rel=0.01)


E_IN = (0.1, 0.3, 0.5, 0.7, 0.9, 1.0)
#: realised restitution with Fn clamped at >= 0 (NOTES.md, computed two independent ways)
E_CLAMPED = {0.1: 0.253, 0.3: 0.397, 0.5: 0.550, 0.7: 0.718, 0.9: 0.902, 1.0: 1.0}


def _restitution_run(clamp):
    """Test 3: alumina spheres at 3.9 m/s on a cast-iron deck, one material copy per e."""
    R = 0.0025
    mats = {f"al2o3_{k}": (380e9, 0.23, 4000) for k in range(len(E_IN))}
    mats["iron"] = (100e9, 0.25, 7000)
    parts = [(f"al2o3_{k}", R, (0.02 * k - 0.05, 0, R), (0, 0, -3.9)) for k in range(len(E_IN))]
    ints = [(f"al2o3_{k}", "iron", e, 0.0, 0.0) for k, e in enumerate(E_IN)]
    ints += [(f"al2o3_{i}", f"al2o3_{j}", 1.0, 0.0, 0.0)
             for i in range(len(E_IN)) for j in range(i + 1, len(E_IN))]
    deck = "{material: iron, length: 0.2, width: 0.2, thickness: 0.01}"
    extra = f", clamp_normal_force: {'true' if clamp else 'false'}"
    sim = Simulation(_scenario(mats, ints, parts, 1e-8, 2e-5, deck, extra))
    sim.advance(2000)  # elastic t_c = 11.4 us, x 1.51 for e = 0.1 (NOTES.md): < 2000 steps
    pos, vel = sim.by_id("pos", "vel")
    vz = vel[:, 2]
    assert np.all(pos[:, 2] > R)  # all have left the deck
    return vz / 3.9


def test_chung_ooi_3_restitution_attraction_allowed(taichi):
    """Default (no clamp): realised restitution = input e (NOTES.md: to 1e-5 in the limit)."""
    e_out = _restitution_run(clamp=False)
    for e_in, e in zip(E_IN, e_out):
        assert e == pytest.approx(e_in, abs=2e-3)


def test_chung_ooi_3_restitution_clamped(taichi):
    """clamp_normal_force: realised e follows the NOTES.md table (0.1 -> 0.253, ...)."""
    e_out = _restitution_run(clamp=True)
    for e_in, e in zip(E_IN, e_out):
        assert e == pytest.approx(E_CLAMPED[e_in], abs=3e-3)


def _pinched(dt, duration=0.3):
    """Three 3 mm soft, light spheres on a steel plate under a heavy adhesive 18 mm sphere
    (0.05 N on each, 300 times its weight; JKR 5 J/m^2): the load of a CCF sphere under a root.
    Returns the small spheres' spins at the last two steps [rad/s]."""
    r, R, ring = 0.0015, 0.009, 0.004
    z_big = r + math.sqrt((R + r) ** 2 - ring**2) + 2e-5
    small = "\n".join(f"  - {{material: ccf, radius: {r}, position: [{ring * math.cos(a)}, "
                      f"{ring * math.sin(a)}, {r + 1e-6}]}}" for a in (0, 2 * math.pi / 3,
                                                                          4 * math.pi / 3))
    sim = Simulation(scenario_from_text(f"""
dem: {{duration: {duration}, time_step: {dt}, output_interval: {duration}, gravity: [0, 0, -9.81],
      min_steps_per_contact: 1}}
materials:
  ccf: {{density: 250, youngs_modulus: 2.6e6, poisson: 0.3}}
  heavy: {{density: 5000, youngs_modulus: 1.35e7, poisson: 0.35}}
  steel: {{density: 7850, youngs_modulus: 2.0e11, poisson: 0.3}}
interactions:
  - {{materials: [ccf, steel], restitution: 0.3, friction: 0.5, rolling_friction: 0.05}}
  - {{materials: [ccf, ccf], restitution: 0.2, friction: 0.6, rolling_friction: 0.1}}
  - {{materials: [heavy, ccf], restitution: 0.2, friction: 0.5, rolling_friction: 0.1,
     surface_energy: 5.0}}
  - {{materials: [heavy, steel], restitution: 0.45, friction: 0.5, rolling_friction: 0.05}}
deck: {{material: steel, length: 0.05, width: 0.05}}
particles:
{small}
  - {{material: heavy, radius: {R}, position: [0, 0, {z_big}]}}
"""))
    sim.advance(int(round(duration / dt)))
    w0 = sim.by_id("omega")[:3]
    sim.advance(1)
    return w0, sim.by_id("omega")[:3]


def test_pinched_sphere_settles_at_a_coarse_step(taichi):
    """The tangential damping must stay stable where a contact's slip mass is small: at 12 us
    (the quick study's step for 3 mm CCF) the explicit EDEM damping left these spheres spinning
    at about 150 rad/s after 0.3 s, reversing at every step; with `slip_damping` they follow
    the slow rocking of the heavy sphere (1.16 rad/s) as at half the step (1.24 rad/s), where
    the explicit law is stable (the same model, second method)."""
    spins = []
    for dt in (12e-6, 6e-6):
        w0, w1 = _pinched(dt)
        assert np.all(np.einsum("ij,ij->i", w0, w1) >= 0.0), dt      # no period-2 cycle
        spins.append(np.linalg.norm(w1, axis=1))
    assert np.all(spins[1] < 3.0)                                   # [rad/s] the reference
    assert np.allclose(spins[0], spins[1], rtol=0.25)               # the rocking's phase drifts
