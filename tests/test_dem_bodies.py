"""Clumps and fibres inside the engine (pipeline.dem.Simulation), against closed forms:
a dumbbell at rest on a flat deck (height from its geometry and Hertz), torque-free spin
(angular momentum and energy), a dumbbell across an aperture its spheres would pass, a fibre
cantilever (Euler-Bernoulli), a fibre dropped on the deck (no bonded self-contact, energy
bounded), mass kept by the feed API. Soft beads (E = 5 MPa) keep the steps few."""

import math

import numpy as np
import pytest

from pipeline.config import ConfigError
from pipeline.dem import Simulation
from pipeline.scenario import parse_scenario

G = 9.81
RHO, E, NU = 1100.0, 5e6, 0.3
R = 0.003


def scenario(particles, templates, deck=None, duration=0.1, gravity=(0, 0, -G), e=0.3, mu=0.5,
             rayleigh_fraction=0.05, **dem):
    data = {
        "dem": dict(duration=duration, rayleigh_fraction=rayleigh_fraction,
                    output_interval=duration, gravity=list(gravity), **dem),
        "materials": {"bead": {"density": RHO, "youngs_modulus": E, "poisson": NU},
                      "steel": {"density": 7800, "youngs_modulus": 2e11, "poisson": 0.3}},
        "interactions": [
            {"materials": ["bead", "steel"], "restitution": e, "friction": mu},
            {"materials": ["bead", "bead"], "restitution": e, "friction": mu}],
        "templates": templates,
        "particles": particles,
    }
    if deck is not None:
        data["deck"] = dict({"material": "steel", "length": 0.1, "width": 0.1}, **deck)
    return parse_scenario(data)


def dumbbell(distance):
    return {"kind": "clump", "material": "bead",
            "spheres": [{"position": [0, 0, 0], "radius": R},
                        {"position": [distance, 0, 0], "radius": R}]}


def e_star_steel():
    return 1 / ((1 - NU**2) / E + (1 - 0.3**2) / 2e11)


def hertz_overlap(force, radius):
    """Static Hertz overlap under a normal force [N]: F = (4/3) E* sqrt(R) delta^1.5 [m]."""
    return (3 * force / (4 * e_star_steel() * math.sqrt(radius))) ** (2 / 3)


def lens_volume(radius, d):
    """Volume of the union of two spheres of one radius at centre distance d < 2R [m^3]."""
    return 2 * 4 / 3 * math.pi * radius**3 - math.pi * (4 * radius + d) * (2 * radius - d)**2 / 12


def member_rows(sim, pid):
    return sim.rows_of(pid)


def test_dumbbell_comes_to_rest_flat_at_its_geometric_height(taichi):
    """Dropped tilted by 25 deg, it settles lying flat: both members at z = R - delta with delta
    the Hertz overlap under half its weight each (one row per clump, at its centre)."""
    d = 0.004
    sc = scenario([{"template": "db", "position": [0, 0, R + 0.001],
                    "orientation": {"euler_deg": [0, 25, 0]}}], {"db": dumbbell(d)}, deck={},
                  rayleigh_fraction=0.1)
    sim = Simulation(sc)
    sim.advance(int(0.2 / sim.dt))
    rows = sim.snapshot()
    assert list(rows["id"]) == [0]
    mass = RHO * lens_volume(R, d)
    assert sim.records[0].mass == pytest.approx(mass, rel=1e-4)
    z_expected = R - hertz_overlap(mass * G / 2, R)
    pos = sim.engine.state.pos.to_numpy()[member_rows(sim, 0)]
    print(f"rest height {rows['z'][0]:.9g} m vs theory {z_expected:.9g} m")
    assert rows["z"][0] == pytest.approx(z_expected, abs=2e-8), (rows["z"][0], z_expected)
    assert abs(pos[0, 2] - pos[1, 2]) < 1e-7      # flat
    assert np.linalg.norm([rows["vx"][0], rows["vy"][0], rows["vz"][0]]) < 1e-4


def _kabsch(p, q):
    """Rotation R minimising |q - p R^T| (rows are points about their centroid)."""
    h = p.T @ q
    u, _, vt = np.linalg.svd(h)
    dfix = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1, 1, dfix]) @ u.T


def test_torque_free_spin_conserves_angular_momentum_in_the_engine(taichi):
    """A triaxial three-sphere clump spinning off its principal axes without gravity or contacts:
    the world angular momentum R I R^T omega, with R recovered from the engine's member spheres
    and omega from the output row, stays constant; so does the energy omega.L/2."""
    tpl = {"kind": "clump", "material": "bead",
           "spheres": [{"position": [0, 0, 0], "radius": 0.003},
                       {"position": [0.005, 0, 0], "radius": 0.002},
                       {"position": [0, 0.004, 0.001], "radius": 0.0025}]}
    sc = scenario([{"template": "tri", "position": [0, 0, 0],
                    "orientation": {"euler_deg": [10, 20, 30]},
                    "angular_velocity": [30.0, 5.0, 8.0]}], {"tri": tpl}, gravity=(0, 0, 0),
                  rayleigh_fraction=0.2)
    sim = Simulation(sc)
    shape = sc.templates["tri"].shape
    inertia = shape.mass_properties.principal_moments
    p = shape.principal_positions

    def momentum():
        row = sim.snapshot()
        x = sim.engine.state.pos.to_numpy()[member_rows(sim, 0)]
        rot = _kabsch(p, x - np.array([row["x"][0], row["y"][0], row["z"][0]]))
        assert np.allclose(x - x.mean(0), (p - p.mean(0)) @ rot.T, atol=1e-12)
        w = np.array([row["wx"][0], row["wy"][0], row["wz"][0]])
        L = rot @ (inertia * (rot.T @ w))
        return L, 0.5 * w @ L, w

    L0, e0, w0 = momentum()
    assert np.allclose(w0, [30.0, 5.0, 8.0])
    n = int(0.1 / sim.dt)
    sim.advance(n)
    L1, e1, w1 = momentum()
    assert np.linalg.norm(w1 - w0) > 1.0          # omega has moved in the world (tumbling)
    print(f"|dL|/|L| = {np.linalg.norm(L1 - L0) / np.linalg.norm(L0):.3g}, "
          f"dE/E = {(e1 - e0) / e0:.3g} after {n} steps")
    assert np.linalg.norm(L1 - L0) < 1e-9 * np.linalg.norm(L0), (L0, L1)
    assert e1 == pytest.approx(e0, rel=1e-5), (e0, e1)


def test_dumbbell_bridges_an_aperture_its_spheres_would_pass(taichi):
    """Holes of radius a = 1.2 R: a single sphere of radius R falls through; a dumbbell of two
    touching spheres laid across a hole rests with each sphere on the far rim edge, its centre at
    z = sqrt(R^2 - (a - R)^2) (less the Hertz overlap)."""
    a = 1.2 * R
    deck = {"apertures": {"diameter": 2 * a, "pitch": 0.02, "pattern": "square"},
            "thickness": 0.002}
    h = math.sqrt(R**2 - (a - R) ** 2)
    parts = [{"material": "bead", "radius": R, "position": [0.04, 0.0, R + 0.0005]},
             {"template": "db", "position": [0.0, 0.0, h + 0.0005]}]
    sim = Simulation(scenario(parts, {"db": dumbbell(2 * R)}, deck=deck))
    sim.advance(int(0.2 / sim.dt))
    rows = sim.snapshot()
    assert list(rows["id"]) == [0, 1]
    assert rows["z"][0] < -0.002 - R                    # the single sphere passed
    print(f"bridge height {rows['z'][1]:.9g} m vs sqrt(R^2-(a-R)^2) = {h:.9g} m; single sphere "
          f"z = {rows['z'][0]:.4g} m")
    assert rows["z"][1] == pytest.approx(h, rel=2e-3)   # the dumbbell rests across the hole
    assert math.hypot(rows["x"][1], rows["y"][1]) < 1e-4


def test_fibre_cantilever_matches_euler_bernoulli(taichi):
    """An 11-sphere fibre (d = 1 mm, E = 4 MPa) clamped at sphere 0, settled under gravity with
    local damping: the tip sags by the Euler-Bernoulli deflection of a cantilever of length
    10 s under the point loads m g at its nodes, sum_k P a_k^2 (3 L - a_k) / (6 E I)."""
    Ef, D, N = 4e6, 1e-3, 11
    data_t = {"f": {"kind": "fibre", "material": "bead", "length": N * D, "diameter": D,
                    "segments": N, "youngs_modulus": Ef, "bond_damping": 0.3}}
    sc = scenario([{"template": "f", "position": [N * D / 2, 0, 0], "clamped_links": [0]}],
                  data_t, local_damping=0.7, rayleigh_fraction=0.2)
    sim = Simulation(sc)
    tpl = sc.templates["f"].shape
    s = tpl.bond_length
    i2 = math.pi * D**4 / 64
    length = (N - 1) * s
    arm = np.arange(1, N) * s
    theory = float(np.sum(tpl.masses[0] * G * arm**2 * (3 * length - arm) / (6 * Ef * i2)))
    rows = member_rows(sim, 0)
    assert sim.dt == pytest.approx(0.25 * tpl.critical_time_step(Ef, Ef / 2.6))  # bond-limited
    sim.advance(int(0.05 / sim.dt))  # about 4 periods of the first mode
    tip = -sim.engine.state.pos.to_numpy()[rows[-1], 2]
    print(f"tip deflection {tip:.6g} m vs Euler-Bernoulli {theory:.6g} m ({tip / theory - 1:+.2%})")
    assert tip == pytest.approx(theory, rel=0.01), (tip, theory)
    assert tip / length < 0.01  # small deflection: linear theory applies
    clamp = sim.engine.state.pos.to_numpy()[rows[0]]
    assert np.allclose(clamp, [s / 2, 0, 0], atol=1e-15)


def test_fibre_dropped_on_deck_neither_self_contacts_nor_explodes(taichi):
    """A fibre of overlapping spheres (spacing 2/3 of d) dropped on the deck: bonded neighbours
    are not in the contact list (their overlap would blow the fibre apart), bond lengths stay
    within 1 % of rest, and kinetic + potential energy never exceed the initial value (the
    bonds' elastic energy is >= 0)."""
    D, N, Lf = 0.002, 15, 0.02
    sc = scenario([{"template": "f", "position": [0, 0, 0.004],
                    "orientation": {"euler_deg": [0, 10, 20]}}],
                  {"f": {"kind": "fibre", "material": "bead", "length": Lf, "diameter": D,
                         "segments": N, "bond_damping": 0.3}}, deck={},
                  resort_every=1)  # re-sort at every list build: bonds must follow
    sim = Simulation(sc)
    tpl = sc.templates["f"].shape
    m = tpl.masses

    def energy():
        st = sim.engine.state
        rows = member_rows(sim, 0)  # current rows: the arrays are re-sorted
        x, v, w = (f.to_numpy()[rows] for f in (st.pos, st.vel, st.omega))
        return float(np.sum(0.5 * m * (v**2).sum(1) + 0.5 * 0.4 * m * tpl.radius**2
                            * (w**2).sum(1) + m * G * x[:, 2]))

    e0 = energy()
    worst = -np.inf
    for _ in range(10):
        sim.advance(int(0.005 / sim.dt))
        worst = max(worst, energy() - e0)
        x = sim.engine.state.pos.to_numpy()[member_rows(sim, 0)]
        stretch = np.linalg.norm(np.diff(x, axis=0), axis=1) / tpl.bond_length - 1
        assert np.max(np.abs(stretch)) < 0.01
    print(f"max energy gain {worst:.3g} J (E0 = {e0:.4g} J)")
    assert worst <= 1e-9 * abs(e0), worst
    rows = member_rows(sim, 0)
    x = sim.engine.state.pos.to_numpy()[rows]
    assert np.all(x[:, 2] > 0.95 * tpl.radius) and np.all(x[:, 2] < 0.004)  # landed, on top
    nb = sim.engine.nb
    off, nbr = nb.off.to_numpy(), nb.nbr.to_numpy()
    for k, i in enumerate(rows):
        listed = set(nbr[off[i]:off[i + 1]])
        assert not listed & {rows[k - 1] if k else -1, rows[k + 1] if k + 1 < N else -1}


def test_feed_inserts_bodies_and_keeps_mass(taichi):
    """Clumps, fibres and spheres fed three times into a box over a walled deck: the particle
    table's masses are the closed-form ones (lens volume, cylinder, sphere), the engine holds the
    same total mass, every particle has one row, and removed ones stop being computed."""
    d = 0.004
    Lf, Df = 0.012, 0.002
    templates = {"db": dumbbell(d),
                 "f": {"kind": "fibre", "material": "bead", "length": Lf, "diameter": Df,
                       "segments": 6, "bond_damping": 0.3},
                 "s": {"kind": "sphere", "material": "bead", "radius": 0.002}}
    sc = scenario([], templates, deck={"side_walls": True, "end_walls": "both"},
                  duration=0.03, resort_every=1)
    box = ([-0.04, -0.04, 0.005], [0.04, 0.04, 0.03])
    sim = Simulation(sc, capacity=400, body_capacity=20, bond_capacity=60,
                     regions=[box[0], box[1]])
    for k, sp in enumerate(("db", "f", "s")):
        sim.add_feed([0.0, 0.01, 0.02], sp, 3, *box, velocity=(0, 0, -0.1), seed=10 * k)
    sim.advance(int(0.03 / sim.dt))
    table = sim.particle_table()
    assert len(table) == 27 and sorted(table["id"]) == list(range(27))
    exact = {"db": RHO * lens_volume(R, d), "f": RHO * math.pi * Df**2 / 4 * Lf,
             "s": RHO * 4 / 3 * math.pi * 0.002**3}
    for sp, m in exact.items():
        got = table.loc[table["species"] == sp, "mass [kg]"].to_numpy()
        assert len(got) == 9
        assert np.allclose(got, m, rtol=1e-4), (sp, got[0], m)
    st = sim.engine.state
    inv_m = st.inv_mass.to_numpy()[: st.n]
    body = st.body.to_numpy()[: st.n]
    n_b = sim.bodies.cf.count[None]
    engine_mass = (sim.bodies.cf.mass.to_numpy()[:n_b].sum()
                   + np.sum(1.0 / inv_m[body < 0]))
    print(f"engine mass {engine_mass:.9g} kg vs closed form {9 * sum(exact.values()):.9g} kg")
    assert engine_mass == pytest.approx(9 * sum(exact.values()), rel=1e-4)
    rows = sim.snapshot()
    assert sorted(rows["id"]) == list(range(27))
    assert not np.array_equal(st.pid.to_numpy()[: st.n], np.arange(st.n))  # re-sorted
    assert np.all(rows["z"] > -0.001) and np.all(rows["z"] < 0.031)
    # freeze one clump and one fibre: no more rows, out of the body arrays and the contacts
    clump_id = int(table.loc[table["species"] == "db", "id"].iloc[0])
    fibre_id = int(table.loc[table["species"] == "f", "id"].iloc[0])
    sim.remove([clump_id, fibre_id])
    assert sim.bodies.cf.count[None] == n_b - 1
    sim.advance(100)
    rows = sim.snapshot()
    assert clump_id not in rows["id"] and fibre_id not in rows["id"] and len(rows["id"]) == 25
    alive = st.alive.to_numpy()
    assert not alive[sim.rows_of(clump_id)].any()
    assert not alive[sim.rows_of(fibre_id)].any()
    assert (~sim.particle_table()["active"]).sum() == 2


@pytest.mark.parametrize("bad, key", [
    ({"templates": {"x": {"kind": "blob", "material": "bead"}}}, "templates.x.kind"),
    ({"templates": {"x": {"kind": "clump", "material": "wood", "spheres": []}}},
     "templates.x.material"),
    ({"templates": {"x": {"kind": "fibre", "material": "bead", "length": 0.01,
                          "diameter": 0.001, "segments": 1}}}, "templates.x.segments"),
    ({"particles": [{"template": "nope", "position": [0, 0, 0]}]}, "particles[0].template"),
    ({"particles": [{"template": "db", "position": [0, 0, 0], "clamped_links": [0]}]},
     "particles[0].clamped_links"),
    ({"particles": [{"template": "db", "position": [0, 0, 0], "orientation": [0, 0, 0, 0]}]},
     "particles[0].orientation"),
])
def test_body_keys_are_validated(bad, key):
    data = {"dem": {"duration": 0.01, "rayleigh_fraction": 0.05, "output_interval": 0.01},
            "materials": {"bead": {"density": RHO, "youngs_modulus": E, "poisson": NU}},
            "interactions": [{"materials": ["bead", "bead"], "restitution": 0.5,
                              "friction": 0.5}],
            "templates": {"db": dumbbell(0.004)},
            "particles": [{"template": "db", "position": [0, 0, 0]}]}
    data.update(bad)
    with pytest.raises(ConfigError) as err:
        parse_scenario(data)
    assert str(err.value).startswith(key), str(err.value)


def test_random_bodies_generator_places_without_overlap():
    data = {"dem": {"duration": 0.01, "rayleigh_fraction": 0.05, "output_interval": 0.01},
            "materials": {"bead": {"density": RHO, "youngs_modulus": E, "poisson": NU}},
            "interactions": [{"materials": ["bead", "bead"], "restitution": 0.5,
                              "friction": 0.5}],
            "templates": {"db": dumbbell(0.004), "root": {"kind": "root", "material": "bead",
                                                         "length": 0.03, "head_radius": 0.004,
                                                         "tip_radius": 0.0015}},
            "particles": [{"generate": "random_bodies", "template": "db", "count": 10,
                           "box_min": [0, 0, 0], "box_max": [0.05, 0.05, 0.05], "seed": 1},
                          {"generate": "random_bodies", "template": "root", "count": 5,
                           "box_min": [0, 0, 0], "box_max": [0.1, 0.1, 0.1], "seed": 2}]}
    sc = parse_scenario(data)
    assert len(sc.bodies) == 15 and len(sc.particles) == 0
    rb = np.array([sc.templates[b.template].bounding_radius for b in sc.bodies])
    x = np.array([b.position for b in sc.bodies])
    dist = np.linalg.norm(x[:, None] - x[None], axis=2) + np.eye(15)
    assert np.all(dist >= rb[:, None] + rb[None] - 1e-12)
    assert np.all(x - rb[:, None] >= 0) and np.all(x[:10] + rb[:10, None] <= 0.05)
    q = np.array([b.quaternion for b in sc.bodies])
    assert np.allclose(np.linalg.norm(q, axis=1), 1) and np.ptp(q[:, 0]) > 0.1  # random


def test_fibre_leaving_the_domain_is_frozen_whole(taichi):
    """A tilted fibre falling through the domain floor: its first sphere is frozen by the engine,
    the rest follow within a step per link instead of hanging from it, and clumps below the
    floor are frozen (out of the body arrays) with their row kept."""
    sc = scenario([{"template": "f", "position": [0, 0, 0.0], "orientation": {"euler_deg":
                                                                             [0, 20, 0]}},
                   {"template": "db", "position": [0.03, 0, 0.0]}],
                  {"f": {"kind": "fibre", "material": "bead", "length": 0.01, "diameter": 0.002,
                         "segments": 6, "bond_damping": 0.3}, "db": dumbbell(0.004)},
                  domain={"min": [-0.05, -0.05, -0.01], "max": [0.05, 0.05, 0.02]},
                  rayleigh_fraction=0.1)
    sim = Simulation(sc)
    assert list(sim.snapshot()["alive"]) == [1, 1]
    sim.advance(int(0.06 / sim.dt))   # free fall 17.7 mm: all of it is below -0.01 m
    st = sim.engine.state
    rows = sim.rows_of(0)
    assert not st.alive.to_numpy()[rows].any()
    x = st.pos.to_numpy()[rows]
    stretch = np.linalg.norm(np.diff(x, axis=0), axis=1) / sc.templates["f"].shape.bond_length
    assert np.allclose(stretch, 1.0, atol=0.01)           # frozen whole, not pulled apart
    assert sim.bodies.cf.count[None] == 0                 # the clump left the body arrays
    snap = sim.snapshot()
    assert list(snap["id"]) == [0, 1] and snap["z"][1] < -0.01
    assert list(snap["alive"]) == [0, 0]   # the accounting's left_domain flag (pipeline.accounting)
    assert x[:, 2].min() < -0.01 < x[:, 2].max()  # frozen as it crossed, where it was
    assert list(sim.particle_table()["active"]) == [False, False]


def test_one_launch_per_step_equals_separate_launches_bitwise(taichi):
    """Clumps and fibres are computed inside the engine's one step kernel (`Engine.body_steps`).
    The engine's timing mode launches contacts, bonds, integration, clumps and the member
    tracking separately, the way the hooks did before: both orders of launches must give the
    same state bit for bit, with fibres that break (tensile strength low enough that the drop
    breaks some bonds: the host's chain split runs after the step) and with local damping."""
    templates = {"db": dumbbell(0.004),
                 "f": {"kind": "fibre", "material": "bead", "length": 0.012, "diameter": 0.002,
                       "segments": 6, "bond_damping": 0.3, "strength": 5e3},
                 "s": {"kind": "sphere", "material": "bead", "radius": 0.002}}
    box = ([-0.04, -0.04, 0.004], [0.04, 0.04, 0.02])   # low: the impacts come early

    def run(separate):
        sc = scenario([], templates, deck={"side_walls": True, "end_walls": "both"},
                      duration=0.008, resort_every=1, local_damping=0.2)
        sim = Simulation(sc, capacity=400, body_capacity=20, bond_capacity=60,
                         regions=[box[0], box[1]])
        for k, sp in enumerate(("db", "f", "s")):
            sim.add_feed([0.0, 0.002], sp, 4, *box, velocity=(0, 0, -1.0), seed=10 * k)
        sim.engine.timing = separate
        sim.advance(int(0.008 / sim.dt))
        return sim, sim.by_id("pos", "vel", "omega")

    fused, a = run(False)
    apart, b = run(True)
    broken = int(fused.bodies.bf.n_broken[None])
    print(f"bonds broken: {broken}; bodies {fused.bodies.cf.count[None]}")
    assert broken > 0 and broken == int(apart.bodies.bf.n_broken[None])
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    assert np.array_equal(fused.bodies.cf.X.to_numpy(), apart.bodies.cf.X.to_numpy())
