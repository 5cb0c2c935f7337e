"""JKR cohesion (EDEM "Hertz-Mindlin with JKR", `kernels.contact.jkr_hertz_mindlin`).

Theory (closed forms, Johnson, Kendall & Roberts 1971 in EDEM's notation, surface energy gamma,
work of adhesion 2 gamma), parametrised by the contact radius a:

    delta(a) = a^2/R* - 2 sqrt(pi gamma a/E*),  F(a) = -4 sqrt(pi gamma E*) a^1.5 + 4 E* a^3/(3 R*)

- force minimum (force-controlled pull-off) -3 pi gamma R* at a^3 = 9 pi gamma R*^2/(4 E*);
- F(delta = 0) = -(8/3) pi gamma R* (EDEM: "drops to 8/9 f_c");
- largest gap delta_c = 3 a_c^2/R*, a_c^3 = pi gamma R*^2/(4 E*), force there -(5/3) pi gamma R*.

Tolerances: the pair function against the closed form 1e-10 (relative); the force minimum 1e-6;
the engine's hanging sphere brackets the pull-off within 1 %; its static overlap 1e-6.
"""

import math

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from pipeline.config import ConfigError
from pipeline.scenario import merge_adhesion, scenario_from_text

R_STAR, E_STAR, GAMMA = 1e-3, 2.747e6, 0.05          # [m], [Pa], [J/m^2]
RHO, E_MAT, NU, RADIUS = 1100.0, 5e6, 0.3, 2e-3      # two equal beads: R* = 1 mm


def _forces(ti, deltas, v_n=0.0, gamma=GAMMA, clamp=0):
    """Normal force, load and 'inside' flag of the JKR pair law for each overlap [m]."""
    from kernels.contact import damping_beta, jkr_hertz_mindlin

    d = np.ascontiguousarray(deltas, dtype=np.float64)
    out = np.zeros((len(d), 3))
    beta = damping_beta(0.5)

    @ti.kernel
    def k(d: ti.types.ndarray(), out: ti.types.ndarray(), vn: ti.f64, g: ti.f64, cl: ti.i32):
        for i in range(d.shape[0]):
            fn, load, ft, h, inside = jkr_hertz_mindlin(
                d[i], ti.Vector([0.0, 0.0, 1.0]), ti.Vector([0.0, 0.0, vn]),
                ti.Vector([0.0, 0.0, 0.0]), R_STAR, 1e-5, 3e-6, E_STAR, 0.4 * E_STAR, beta, 0.5, g,
                1e-6, cl)
            out[i, 0] = fn
            out[i, 1] = load
            out[i, 2] = ti.cast(inside, ti.f64)

    k(d, out, v_n, gamma, clamp)
    return out


def _a_c():
    return (math.pi * GAMMA * R_STAR**2 / (4 * E_STAR)) ** (1 / 3)


def test_jkr_force_overlap_curve_matches_closed_form(taichi):
    """F(delta) of the pair law equals the JKR curve at overlaps from the largest gap to deep
    compression (a from 1.001 a_c to 300 a_c), to 1e-10; its load is F + 3 pi gamma R*."""
    from kernels.contact import jkr_closed_form

    a = _a_c() * np.array([1.001, 1.01, 1.1, 1.5, 2.0, 3.0, 5.0, 10.0, 30.0, 300.0])
    delta, force = np.array([jkr_closed_form(x, R_STAR, E_STAR, GAMMA) for x in a]).T
    assert delta.min() < 0 < delta.max()                  # the tension range is covered
    out = _forces(taichi, delta)
    np.testing.assert_allclose(out[:, 0], force, rtol=1e-10, atol=0)
    np.testing.assert_allclose(out[:, 1], force + 3 * math.pi * GAMMA * R_STAR, rtol=1e-10)
    assert np.all(out[:, 2] == 1.0)


def test_jkr_pull_off_and_range(taichi):
    """Minimum of the force curve = -3 pi gamma R* (1e-6); F(0) = -(8/3) pi gamma R*;
    the force ends at delta_c = 3 a_c^2/R* with -(5/3) pi gamma R* just inside, 0 outside."""
    from kernels.contact import jkr_reach

    d_c = jkr_reach(R_STAR, E_STAR, GAMMA)
    assert d_c == pytest.approx(3 * _a_c() ** 2 / R_STAR, rel=1e-14)
    f_c = 3 * math.pi * GAMMA * R_STAR
    res = minimize_scalar(lambda x: _forces(taichi, [x * d_c])[0, 0], bounds=(-1.0, 1.0),
                          method="bounded", options={"xatol": 1e-9})
    assert res.fun == pytest.approx(-f_c, rel=1e-6)
    # where the closed form puts the minimum: a^3 = 9 pi gamma R*^2 / (4 E*), a gap
    a_min = (9 * math.pi * GAMMA * R_STAR**2 / (4 * E_STAR)) ** (1 / 3)
    d_min = a_min**2 / R_STAR - 2 * math.sqrt(math.pi * GAMMA * a_min / E_STAR)
    assert res.x * d_c == pytest.approx(d_min, rel=1e-3) and d_min < 0
    out = _forces(taichi, [0.0, -d_c * (1 - 1e-12), -d_c * (1 + 1e-9)])
    assert out[0, 0] == pytest.approx(-8 / 9 * f_c, rel=1e-12)
    assert out[1, 0] == pytest.approx(-5 / 3 * math.pi * GAMMA * R_STAR, rel=1e-4)
    assert out[1, 2] == 1.0 and out[2, 2] == 0.0


def test_jkr_damping_and_clamp(taichi):
    """Normal damping uses S_n = 2 E* a (the JKR contact radius); the clamp keeps the damped
    force from being more attractive than F_JKR, and gamma -> 0 tends to Hertz."""
    from kernels.contact import SQRT_5_6, damping_beta, jkr_closed_form

    a = 4 * _a_c()
    delta, force = jkr_closed_form(a, R_STAR, E_STAR, GAMMA)
    fn = _forces(taichi, [delta], v_n=0.5)[0, 0]       # separating at 0.5 m/s: more attraction
    beta = damping_beta(0.5)
    want = force + 2 * SQRT_5_6 * beta * math.sqrt(2 * E_STAR * a * 1e-5) * 0.5
    assert fn == pytest.approx(want, rel=1e-12) and fn < force
    assert _forces(taichi, [delta], v_n=0.5, clamp=1)[0, 0] == pytest.approx(min(force, 0.0),
                                                                              rel=1e-12)
    d = 1e-5
    hertz = 4 / 3 * E_STAR * math.sqrt(R_STAR) * d**1.5
    assert _forces(taichi, [d], gamma=1e-12)[0, 0] == pytest.approx(hertz, rel=1e-4)


def test_jkr_law_with_zero_gamma_is_hertz_mindlin(taichi):
    """gamma = 0 in the JKR law (pairs of a cohesive run whose materials do not adhere) gives
    the Hertz-Mindlin force, tangential force and history of `hertz_mindlin` (1e-12), while
    sticking and sliding, and no contact for a gap."""
    from kernels.contact import damping_beta, hertz_mindlin, jkr_hertz_mindlin

    ti_out = out = taichi.Vector.field(3, taichi.f64, shape=(2, 4))
    beta = damping_beta(0.4)

    @taichi.kernel
    def k(delta: taichi.f64, vx: taichi.f64, hx: taichi.f64, mu: taichi.f64):
        n = taichi.Vector([0.0, 0.0, 1.0])
        v = taichi.Vector([vx, 0.2 * vx, -0.3])
        hist = taichi.Vector([hx, -0.5 * hx, 1e-7])
        fn, fe, ft, h = hertz_mindlin(delta, n, v, hist, R_STAR, 1e-5, 3e-6, E_STAR, 0.4 * E_STAR,
                                      beta, mu, 1e-6, 0)
        out[0, 0] = taichi.Vector([fn, fe, 1.0])
        out[0, 1] = ft
        out[0, 2] = h
        fn, fe, ft, h, inside = jkr_hertz_mindlin(delta, n, v, hist, R_STAR, 1e-5, 3e-6, E_STAR,
                                                  0.4 * E_STAR, beta, mu, 0.0, 1e-6, 0)
        out[1, 0] = taichi.Vector([fn, fe, taichi.cast(inside, taichi.f64)])
        out[1, 1] = ft
        out[1, 2] = h

    for hx, mu in ((1e-9, 0.5), (1e-4, 0.3)):            # sticking, then sliding
        k(2e-5, 0.01, hx, mu)
        o = ti_out.to_numpy()
        np.testing.assert_allclose(o[1, :3], o[0, :3], rtol=1e-12, atol=1e-300)
    k(-1e-9, 0.01, 0.0, 0.5)
    assert ti_out.to_numpy()[1, 0, 2] == 0.0              # a gap: no contact without cohesion


def _hanging_engine(ti, g_frac_end, dt=2e-5, e=0.3):
    """A bead hanging under a fixed bead (gravity -z): gravity ramps slowly from 0 to
    g_frac_end x (3 pi gamma R*)/m, then holds. Returns (final gap-overlap [m], m g [N])."""
    from kernels.contact import damping_beta, effective_moduli
    from kernels.engine import Engine

    m = 4 / 3 * math.pi * RADIUS**3 * RHO
    E, G = effective_moduli(E_MAT, NU, E_MAT, NU)
    f_c = 3 * math.pi * GAMMA * (RADIUS / 2)
    eng = Engine(2, lo=[-0.01] * 3, hi=[0.01] * 3, max_radius=RADIUS, resort_every=0)
    one = np.ones((1, 1))
    eng.set_pair_table(E * one, G * one, damping_beta(e) * one, 0.5 * one, 0.0 * one,
                       GAMMA * one)
    # start at zero force: a0^3 = 9 pi gamma R*^2 / E*
    r_s = RADIUS / 2
    a0 = (9 * math.pi * GAMMA * r_s**2 / E) ** (1 / 3)
    d0 = a0**2 / r_s - 2 * math.sqrt(math.pi * GAMMA * a0 / E)
    pos = np.array([[0, 0, 0], [0, 0, -(2 * RADIUS - d0)]])
    eng.set_particles(pos=pos, vel=np.zeros((2, 3)), omega=np.zeros((2, 3)),
                      radius=np.full(2, RADIUS), inv_mass=[0.0, 1 / m],
                      inv_inertia=[0.0, 1 / (0.4 * m * RADIUS**2)], mat=[0, 0])
    ramp, hold = 8_000, 2_000           # contact period ~1.8 ms = 90 steps
    g_end = g_frac_end * f_c / m
    for k in range(ramp + hold):
        if k % 20 == 0:
            eng.set_gravity([0, 0, -g_end * min(1.0, k / ramp)])
        eng.step(k * dt, dt)
    z = eng.state.pos.to_numpy()[1, 2]
    return 2 * RADIUS + z, m * g_end, E


@pytest.mark.parametrize("frac, attached", [(0.99, True), (1.01, False)])
def test_hanging_bead_brackets_pull_off(taichi, frac, attached):
    """Full engine: a bead under a fixed bead stays attached with m g = 0.99 x 3 pi gamma R*
    and at the static JKR overlap (1e-6); with 1.01 x it detaches and falls."""
    from kernels.contact import jkr_closed_form

    delta, weight, E = _hanging_engine(taichi, frac)
    if attached:
        # static equilibrium on the stable branch: F(a) = -m g, solved for a > a_min
        a_min = (9 * math.pi * GAMMA * (RADIUS / 2) ** 2 / (4 * E)) ** (1 / 3)
        from scipy.optimize import brentq
        a = brentq(lambda x: jkr_closed_form(x, RADIUS / 2, E, GAMMA)[1] + weight, a_min,
                   10 * a_min)
        want = jkr_closed_form(a, RADIUS / 2, E, GAMMA)[0]
        assert want < 0                                    # held across a gap, in tension
        assert delta == pytest.approx(want, rel=1e-6)
    else:
        assert delta < -1e-4                               # fell far beyond delta_c (~2 um)


def test_approaching_pair_is_caught_at_the_jkr_range(taichi):
    """Two free beads drifting together with a skin only 2.3 x the JKR range: the attraction
    starts at the gap delta_c (within one step's travel), so the Verlet list (rebuilt after
    (skin - reach)/2 of motion) never misses a pair inside the range."""
    from kernels.contact import damping_beta, effective_moduli, jkr_reach
    from kernels.engine import Engine

    E, G = effective_moduli(E_MAT, NU, E_MAT, NU)
    d_c = jkr_reach(RADIUS / 2, E, GAMMA)
    skin = 2.3 * d_c
    eng = Engine(2, lo=[-0.01] * 3, hi=[0.01] * 3, max_radius=RADIUS, skin=skin,
                 resort_every=0)
    one = np.ones((1, 1))
    eng.set_pair_table(E * one, G * one, damping_beta(0.5) * one, 0.5 * one, 0 * one,
                       GAMMA * one)
    assert eng.cohesion_reach == pytest.approx(d_c, rel=1e-12)
    v, dt = 2e-3, 1e-5                                     # 20 nm per step each
    gap0 = 5 * skin
    m = 4 / 3 * math.pi * RADIUS**3 * RHO
    pos = np.array([[0, 0, 0], [0, 0, 2 * RADIUS + gap0]])
    eng.set_particles(pos=pos, vel=[[0, 0, v], [0, 0, -v]], omega=np.zeros((2, 3)),
                      radius=np.full(2, RADIUS), inv_mass=np.full(2, 1 / m),
                      inv_inertia=np.full(2, 1 / (0.4 * m * RADIUS**2)), mat=[0, 0])
    eng.set_gravity([0, 0, 0])
    first = None
    for k in range(int(gap0 / (2 * v * dt)) + 10):
        p = eng.state.pos.to_numpy()[:2, 2]
        eng.step(k * dt, dt)
        if eng.state.force.to_numpy()[0, 2] != 0.0:
            first = p[1] - p[0] - 2 * RADIUS              # the gap this step started from
            break
    assert eng.nb.builds > 2                               # the list was rebuilt on the way
    assert first is not None and d_c - 2 * v * dt <= first < d_c


def _bed(surface_energy, glue=False):
    """18 beads in a slightly overlapping jittered lattice on a steel deck (contacts from the
    first step), with `surface_energy` for bead-bead; ``glue``: add an unused cohesive material
    (so the engine takes its JKR loop for every pair)."""
    se = "" if surface_energy is None else f", surface_energy: {surface_energy}"
    glue_mat = "  glue: {density: 1000, youngs_modulus: 1.0e6, poisson: 0.3}" if glue else ""
    glue_int = ("  - {materials: [glue, glue], restitution: 0.5, friction: 0.5, "
                "surface_energy: 1.0}") if glue else ""
    rng = np.random.default_rng(4)
    g = np.stack(np.meshgrid(np.arange(3), np.arange(3), np.arange(2), indexing="ij"), -1)
    pos = (g.reshape(-1, 3) - [1, 1, 0]) * 0.0039 + [0, 0, 0.0022]
    pos += rng.uniform(-5e-5, 5e-5, pos.shape)
    parts = "\n".join(f"  - {{material: bead, radius: 0.002, position: {p.tolist()}}}"
                      for p in pos)
    return scenario_from_text(f"""
dem: {{duration: 0.01, rayleigh_fraction: 0.1, output_interval: 0.01, resort_every: 0}}
materials:
  bead: {{density: {RHO}, youngs_modulus: {E_MAT}, poisson: {NU}}}
  steel: {{density: 7800, youngs_modulus: 2.0e11, poisson: 0.3}}
{glue_mat}
interactions:
  - {{materials: [bead, bead], restitution: 0.5, friction: 0.5, rolling_friction: 0.02{se}}}
  - {{materials: [bead, steel], restitution: 0.5, friction: 0.5, rolling_friction: 0.02}}
{glue_int}
deck: {{material: steel, length: 0.03, width: 0.03, inclination_deg: 10, side_walls: true}}
particles:
{parts}
""")


def _run(sc, reach=None):
    from pipeline.dem import Simulation

    sim = Simulation(sc)
    eng = sim.engine
    if reach is not None:
        assert (eng.cohesion_reach > 0) == reach
    for k in range(300):
        eng.step(k * sim.dt, sim.dt)
    return eng.state.rows()


def test_zero_surface_energy_is_bitwise_hertz_mindlin(taichi):
    """gamma = 0 (explicit or default) runs the Hertz-Mindlin loop: a small bed gives bitwise
    the same state. (Against the code before cohesion existed this bed, and a 48-bead one over
    2000 steps, were compared once, bitwise equal; see the report of branch jkr.) With a
    cohesive material elsewhere in the table the JKR loop runs, and the gamma = 0 bead pairs
    follow the same trajectory to rounding (1e-12 m); gamma > 0 changes it."""
    base = _run(_bed(None), reach=False)
    assert np.array_equal(base, _run(_bed(0.0), reach=False))
    other = _run(_bed(None, glue=True), reach=True)
    np.testing.assert_allclose(other[:, 2:5], base[:, 2:5], rtol=0, atol=1e-12)
    sticky = _run(_bed(0.5), reach=True)
    assert np.abs(sticky[:, 2:5] - base[:, 2:5]).max() > 1e-9


def test_surface_energy_config():
    """surface_energy parses from interactions or an adhesion list; bad values are one-line
    ConfigErrors naming the key."""
    ints = [{"materials": ["a", "b"], "restitution": 0.5, "friction": 0.5}]
    merged = merge_adhesion(ints, [{"materials": ["b", "a"], "surface_energy": 5.0}])
    assert merged[0]["surface_energy"] == 5.0 and "surface_energy" not in ints[0]
    with pytest.raises(ConfigError, match=r"adhesion\[0\]\.surface_energy: must not be negative"):
        merge_adhesion(ints, [{"materials": ["a", "b"], "surface_energy": -1}])
    with pytest.raises(ConfigError, match=r"adhesion\[0\]\.materials: no interactions entry"):
        merge_adhesion(ints, [{"materials": ["a", "c"], "surface_energy": 1}])
    with pytest.raises(ConfigError, match="already given"):
        merge_adhesion([dict(ints[0], surface_energy=1.0)],
                       [{"materials": ["a", "b"], "surface_energy": 1}])
    sc = _bed(2.5)
    assert sc.interaction("bead", "bead").surface_energy == 2.5
    assert sc.interaction("bead", "steel").surface_energy == 0.0
    with pytest.raises(ConfigError, match=r"interactions\[0\]\.surface_energy"):
        _bed("-3")
    with pytest.raises(ConfigError, match=r"interactions\[0\]\.surface_energy"):
        _bed("soft")
    # the materials file of the ginseng study: its adhesion list reaches the interactions
    from pipeline.config import load_yaml
    from pipeline.scenario import parse_interactions, parse_materials

    data = load_yaml("studies/materials/ginseng_ccf.yaml")
    inter = parse_interactions(merge_adhesion(data["interactions"], data["adhesion"]),
                               parse_materials(data["materials"]))
    assert inter[frozenset(("ginseng", "ccf"))].surface_energy == 5.0
    assert inter[frozenset(("ginseng", "ginseng"))].surface_energy == 0.0
