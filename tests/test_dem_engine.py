"""Engine-level checks: energy conservation (e = 1, mu = 0), results independent of the thread
count, spatial re-sort does not change the physics, neighbour-list overflow grows the storage and
redoes the step, the cell order numbers each cell once with its z-rows in a row, the list skips
clump members and bonded fibre neighbours, each pair's two list entries hold its two sides'
results, and a team of threads sharing one launch of many steps gives the bits of one launch
per step (with clumps, a periodic width and cohesion too), list builds included (two grids; a
build that overflows the storage, which the host finishes)."""


import numpy as np
import pytest

from dem_beads import E, NU, RHO, bead_materials
from pipeline.dem import Simulation
from pipeline.scenario import parse_scenario

G = 9.81
L, W = 0.06, 0.04


def bed(count=60, e=0.5, mu=0.5, mu_r=0.02, resort_every=25, duration=0.05, seed=3,
        top=0.05):
    data = {
        "dem": {"duration": duration, "rayleigh_fraction": 0.05, "output_interval": duration,
                "gravity": [0, 0, -G], "resort_every": resort_every},
        **bead_materials(e, mu, mu_r),
        "deck": {"material": "steel", "length": L, "width": W, "side_walls": True,
                 "end_walls": "both"},
        "particles": [{"generate": "random_box", "count": count, "material": "bead",
                       "radius": [0.0015, 0.0025], "box_min": [-W / 2, -L / 2, 0.0],
                       "box_max": [W / 2, L / 2, top], "seed": seed,
                       "velocity": [0.0, 0.0, -0.3]}],
    }
    return parse_scenario(data)


def total_energy(sim):
    """Kinetic + gravitational + Hertz elastic energy (8/15) E* sqrt(R*) delta^2.5 [J]."""
    pos, vel, om, rad = sim.by_id("pos", "vel", "omega", "radius")
    m = RHO * 4 / 3 * np.pi * rad**3
    ke = 0.5 * np.sum(m * np.sum(vel**2, axis=1)) + 0.5 * np.sum(0.4 * m * rad**2
                                                                  * np.sum(om**2, axis=1))
    pe = np.sum(m * G * pos[:, 2])
    e_pp = 1 / (2 * (1 - NU**2) / E)
    e_w = 1 / ((1 - NU**2) / E + (1 - 0.09) / 2e11)
    d = pos[:, None, :] - pos[None, :, :]
    dist = np.linalg.norm(d, axis=2)
    rs = rad[:, None] + rad[None, :]
    ov = np.triu(np.clip(rs - dist, 0, None), 1)
    rstar = rad[:, None] * rad[None, :] / rs
    el = np.sum(8 / 15 * e_pp * np.sqrt(rstar) * ov**2.5)
    for gap in (pos[:, 2], pos[:, 0] + W / 2, W / 2 - pos[:, 0], pos[:, 1] + L / 2,
                L / 2 - pos[:, 1]):
        ovw = np.clip(rad - gap, 0, None)
        el += np.sum(8 / 15 * e_w * np.sqrt(rad) * ovw**2.5)
    return ke + pe + el


def test_energy_conserved_elastic_frictionless_bed(taichi):
    """e = 1, mu = 0, mu_r = 0: 60 spheres bouncing in a walled box keep their total energy
    to 0.5 % over 0.1 s (semi-implicit Euler is symplectic: no drift, only O(dt) wobble)."""
    sim = Simulation(bed(count=60, e=1.0, mu=0.0, mu_r=0.0, duration=0.1))
    e0 = total_energy(sim)
    errs = []
    for _ in range(10):
        sim.advance(int(0.01 / sim.dt))
        errs.append(abs(total_energy(sim) - e0))
    # compare with the energy that moves around: kinetic energy gained in the fall
    pos, vel, rad = sim.by_id("pos", "vel", "radius")
    m = RHO * 4 / 3 * np.pi * rad**3
    ke = 0.5 * np.sum(m * np.sum(vel**2, axis=1))
    assert ke > 0.1 * abs(e0)  # the bed is really moving
    assert max(errs) < 5e-3 * abs(e0)


def _bed_state(threads=None, resort_every=1, pair_capacity=None, steps=300, top=0.015, arch="cpu",
               batched=None, team_min_spheres=0, pair_block=16):
    import taichi as ti
    from kernels import init_taichi

    init_taichi(arch=arch, threads=threads)
    try:
        sim = Simulation(bed(count=120, resort_every=resort_every, top=top),
                         pair_capacity=pair_capacity)
        sim.engine.batched = batched
        sim.engine.team_min_spheres = team_min_spheres   # 0: all threads, even for 120 spheres
        sim.engine.pair_block = pair_block   # 16: 8 blocks, pairs within and across them
        sim.advance(steps)
        out = sim.by_id("pos", "vel", "omega")
        info = (sim.engine.nb.grows, sim.engine.nb.builds, sim.engine.nb.n_pairs,
                sim.engine.launches, tuple(sorted(sim.engine._teams)))   # the teams' sizes
    finally:
        ti.reset()
    return out, info


def test_results_independent_of_thread_count():
    """Gather form, serial cell fill, integer-only atomics: 1 and 2 threads give identical bits."""
    a, _ = _bed_state(threads=1)
    b, info = _bed_state(threads=2)
    assert info[1] > 2  # several list builds (with re-sorts) happened
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_pair_blocks_change_only_the_order_of_the_sums():
    """Blocks of the pair sweep sum a pair within a block straight into its spheres, the others
    through the buffer: blocks of one sphere (every pair buffered and gathered by each side in
    list order), of 16 and of 256 (one block) give the same forces and torques to rounding
    after the first step (1e-14 of the largest: a few units of rounding), and the same list."""
    import taichi as ti
    from kernels import init_taichi

    init_taichi(threads=1)
    try:
        sim = Simulation(bed(count=120, top=0.015))
        sim.advance(10000)   # most beads have landed: a bed in contact
        state = sim.by_id("pos", "vel", "omega")
    finally:
        ti.reset()
    got, flags = [], []
    for block in (1, 16, 256):
        init_taichi(threads=1)
        try:
            sim = Simulation(bed(count=120, top=0.015))
            sim.engine.pair_block = block
            sim.engine.state.upload(**dict(zip(("pos", "vel", "omega"), state)))
            sim.engine._need_build = True
            sim.advance(1)
            eng = sim.engine
            got.append((eng.state.force.to_numpy()[:120], eng.state.torque.to_numpy()[:120],
                        eng.nb.nbr.to_numpy()[: eng.nb.n_pairs]))
            flags.append(np.bincount(eng.nb.buf.to_numpy()["touch"][: eng.nb.n_pairs],
                                     minlength=3))
        finally:
            ti.reset()
    # touching pairs buffered (flag 1, on both sides) and within a block (2): all buffered in
    # blocks of one, some of each in blocks of 16, none buffered in one block
    assert flags[0][2] == 0 and flags[0][1] > 0 and flags[1][1] > 0 and flags[1][2] > 0
    assert flags[2][1] == 0 and 2 * flags[2][2] == flags[0][1]
    (f1, t1, l1), *others = got
    assert np.count_nonzero(np.linalg.norm(f1, axis=1) > 0) > 50   # most spheres touch
    for f, t, lst in others:
        assert np.array_equal(lst, l1)
        assert np.abs(f - f1).max() <= 1e-14 * np.abs(f1).max()
        assert np.abs(t - t1).max() <= 1e-14 * np.abs(t1).max()


def test_team_of_threads_gives_the_bits_of_one_launch_per_step():
    """On two threads the steps between two re-sorts run in one launch, its threads meeting
    at a barrier after each phase (`kernels.engine.Engine._steps_team`): the same bits as one
    launch per step on two threads and as a team of one thread."""
    one, _ = _bed_state(threads=1)
    team, (_, builds, _, launches, size) = _bed_state(threads=2)
    per_step, (_, builds_b, _, launches_b, _) = _bed_state(threads=2, batched=False)
    assert size == (2,) and launches == builds < 50 and builds == builds_b and launches_b == 300
    for x, y, z in zip(one, team, per_step):
        assert np.array_equal(x, y) and np.array_equal(y, z)


def test_team_builds_the_lists_and_the_host_finishes_a_build_that_overflows():
    """Without re-sorts the team also does the list builds (`_team_rebuild`): one launch for
    3000 steps, plus one per build that found the list storage full (66 entries at the first
    build, 128 stored, 190 needed as the bed settles); the host grows the storage and finishes
    that build. The bits of one launch per step, where the host does every build, and of a
    team of one thread."""
    run = dict(resort_every=0, pair_capacity=66, steps=3000)
    team, (grows, builds, n_pairs, launches, size) = _bed_state(threads=2, **run)
    one, (grows_a, builds_a, n_pairs_a, launches_a, size_a) = _bed_state(threads=1, **run)
    per_step, (grows_b, builds_b, *_) = _bed_state(threads=2, batched=False, **run)
    assert size == (2,) and size_a == (1,) and builds == builds_a == builds_b > 20
    assert n_pairs == n_pairs_a > 128 and grows == grows_a == grows_b >= 1
    assert launches == launches_a == 1 + grows
    for x, y, z in zip(team, one, per_step):
        assert np.array_equal(x, y) and np.array_equal(x, z)


def test_small_bed_on_several_threads_is_a_team_of_one():
    """Below ``team_min_spheres`` spheres the team on two threads is one thread (its own list
    builds, no barriers to wait at): the bits of the team of two, in one launch."""
    from kernels.engine import TEAM_MIN_SPHERES

    run = dict(threads=2, resort_every=0, steps=600)
    small, (_, builds, _, launches, size) = _bed_state(team_min_spheres=TEAM_MIN_SPHERES, **run)
    team, (_, builds_t, _, launches_t, size_t) = _bed_state(**run)
    assert TEAM_MIN_SPHERES > 120 and size == (1,) and size_t == (2,)
    assert launches == launches_t == 1
    assert builds == builds_t > 3
    for x, y in zip(small, team):
        assert np.array_equal(x, y)


def test_team_that_cannot_meet_fails_loudly(monkeypatch):
    """A team of more threads than Taichi runs at once would wait at its first barrier for
    ever: after the spin limit the step fails with a clear error instead of hanging."""
    import taichi as ti
    from kernels import init_taichi, team

    monkeypatch.setattr(team, "TEAM_SPIN_LIMIT", 1 << 16)
    init_taichi(threads=2)
    try:
        sim = Simulation(bed(count=40))
        sim.engine.team = 3  # three tasks for two threads: the third starts only too late
        sim.engine.team_min_spheres = 0
        with pytest.raises(RuntimeError, match="did not all run at once"):
            sim.advance(20)
    finally:
        ti.reset()


def test_resort_does_not_change_the_physics():
    """Re-sorting the arrays in cell order only changes summation order: states agree to 1e-9 m."""
    a, _ = _bed_state(resort_every=1)
    b, _ = _bed_state(resort_every=0)
    assert np.max(np.abs(a[0] - b[0])) < 1e-9
    assert np.max(np.abs(a[1] - b[1])) < 1e-6


@pytest.mark.parametrize("threads", [None, 1])   # two passes; one thread: one scan (_count_fill)
def test_neighbour_overflow_grows_and_redoes_the_step(threads):
    """A list storage of 64 entries overflows on the first build; the host grows it and redoes
    the build: the run is bit-identical to one with ample storage."""
    a, (grows, _, n_pairs, _, _) = _bed_state(threads=threads, pair_capacity=64)
    b, (grows_b, *_) = _bed_state(threads=threads, pair_capacity=1 << 16)
    assert n_pairs > 64 and grows >= 1 and grows_b == 0
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_cell_order_numbers_every_cell_once_with_z_rows_in_a_row(taichi):
    """`CellGrid.flat` maps the 7 x 5 x 3 cells (a narrower last strip of columns) one to one
    onto 0..104; each z-row is a run of consecutive indices (the scan reads a row's buckets
    as one run), and the columns of a strip follow one another."""
    import taichi as ti

    from kernels.neighbour import TILE, CellGrid
    from kernels.state import State

    dims = (7, 5, 3)
    grid = CellGrid(State(8), np.zeros(3), np.array(dims) - 0.5, 1.0, 0.0)
    assert grid.dims_host == dims
    out = ti.field(ti.i32, shape=dims)

    @ti.kernel
    def number():
        for c in ti.grouped(out):
            out[c] = grid.flat(c)

    number()
    idx = out.to_numpy()
    assert np.array_equal(np.sort(idx.ravel()), np.arange(idx.size))
    assert np.all(np.diff(idx, axis=2) == 1)
    for x in range(dims[0] - 1):
        if (x + 1) % TILE:   # x and x + 1 in one strip: neighbouring columns
            assert np.all(idx[x + 1, :, 0] == idx[x, :, 0] + dims[2])


@pytest.mark.parametrize("threads", [1, 2])
def test_list_matches_brute_force_and_skips_clumps_and_bonds(threads):
    """The CSR list holds exactly the pairs within r_i + r_j + skin (brute force), minus members
    of one clump and bonded neighbours of one fibre; clump members are not integrated here. One
    thread builds it in one scan; two count first (without a branch per candidate, the
    exclusions tested only for spheres of clumps and fibres), then fill."""
    import taichi as ti
    from kernels import init_taichi

    init_taichi(threads=threads)
    try:
        _check_list_against_brute_force()
    finally:
        ti.reset()


def _check_list_against_brute_force():
    from kernels.engine import Engine

    rng = np.random.default_rng(1)
    n = 40
    pos = rng.uniform(0, 0.02, (n, 3))
    rad = np.full(n, 0.002)
    body = np.full(n, -1)
    body[:4] = 0
    chain = np.full(n, -1)
    link = np.full(n, -1)
    chain[10:16] = 7
    link[10:16] = np.arange(6)
    eng = Engine(n, lo=[-0.01] * 3, hi=[0.03] * 3, max_radius=0.002, skin=0.001)
    eng.state.set_pair_table(*([np.zeros((1, 1))] * 5))
    eng.set_particles(pos=pos, vel=np.zeros((n, 3)), omega=np.zeros((n, 3)), radius=rad,
                      inv_mass=np.ones(n), inv_inertia=np.ones(n), mat=np.zeros(n, int),
                      body=body, chain=chain, link=link)
    eng.resort_every = 0
    eng.rebuild()
    off = eng.nb.off.to_numpy()[: n + 1]
    nbr = eng.nb.nbr.to_numpy()
    got = {(i, int(j)) for i in range(n) for j in nbr[off[i]:off[i + 1]]}
    want = set()
    for i in range(n):
        for j in range(n):
            if i == j or np.linalg.norm(pos[i] - pos[j]) >= 0.005:
                continue
            if body[i] >= 0 and body[i] == body[j]:
                continue
            if chain[i] >= 0 and chain[i] == chain[j] and abs(link[i] - link[j]) <= 1:
                continue
            want.add((i, j))
    assert got == want
    assert (12, 10) in got or np.linalg.norm(pos[12] - pos[10]) >= 0.005  # |link| = 2 may touch
    # the half list: each pair once, as its lower-indexed sphere's entry, in list order; each
    # entry's mirror is the pair's entry in the other sphere's list
    half = eng.nb.half.to_numpy()
    mirror = eng.nb.buf.to_numpy()["mirror"]
    n_half = eng.nb.n_half[None]
    owner = np.repeat(np.arange(n), np.diff(off))
    entries = np.arange(off[n])
    lower = nbr[: off[n]] > owner
    assert 2 * n_half == off[n] and np.array_equal(half["k"][:n_half], entries[lower])
    assert np.array_equal(half["i"][:n_half], owner[lower])
    m = mirror[entries]
    assert np.array_equal(owner[m], nbr[entries]) and np.array_equal(nbr[m], owner)
    assert np.array_equal(mirror[m], entries)
    eng.set_gravity([0, 0, -G])
    eng.step(0.0, 1e-4)
    p = eng.state.pos.to_numpy()[:n]
    assert np.array_equal(p[:4], pos[:4])         # clump members: left to the clump integrator
    assert np.all(p[4:, 2] < pos[4:, 2])           # free spheres fall


@pytest.mark.parametrize("frozen", [0, 1])
def test_a_frozen_sphere_ends_its_contacts(taichi, frozen):
    """Two pressed spheres push each other apart (equal and opposite forces). When one is frozen
    by the integration (below the domain: its ``alive`` set to 0 in the step, not by
    `set_alive`, so the list is not rebuilt), the pair stops acting at the next step: the
    other sphere feels no force from it, whichever of the two is the pair's lower index."""
    from kernels.engine import Engine

    R = 0.002
    eng = Engine(2, lo=[-0.02, -0.02, -0.02], hi=[0.02, 0.02, 0.02], max_radius=R, skin=0.0005)
    eng.state.set_pair_table(*(np.full((1, 1), v) for v in (1e7, 4e6, -0.3, 0.5, 0.0)))
    eng.set_gravity([0.0, 0.0, 0.0])
    eng.set_particles(pos=np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2 * R - 1e-5]]),
                      vel=np.zeros((2, 3)), omega=np.zeros((2, 3)), radius=np.full(2, R),
                      inv_mass=np.full(2, 1e4), inv_inertia=np.full(2, 1e9), mat=np.zeros(2, int))
    eng.step(0.0, 1e-7)
    f = eng.state.force.to_numpy()[:2]
    assert f[1, 2] > 0.0 and np.array_equal(f[0], -f[1])
    alive = eng.state.alive.to_numpy()
    alive[frozen] = 0
    eng.state.alive.from_numpy(alive)   # as `_integrate_sphere` does below kill_z
    eng.step(1e-7, 1e-7)
    assert eng.nb.builds == 1   # the same list
    assert np.all(eng.state.force.to_numpy()[1 - frozen] == 0.0)
    assert not eng.nb.buf.to_numpy()["touch"][: eng.nb.n_pairs].any()


@pytest.mark.parametrize("block", [1, 16])
def test_each_side_of_a_pair_holds_its_own_results(taichi, block):
    """After every step each listed pair's two entries agree. A pair within a block of the
    sweep is flagged (2) on its lower side only, the other never. A pair across two blocks
    puts its higher side's results through the buffer (flag 1) and its lower side's straight
    into the lower sphere, flagged 2 while they touch; in blocks of one sphere (every pair
    buffered, on both sides) both sides are flagged 1 or neither, and the higher side holds
    exactly minus the other's force. Checked while a dense cloud of beads collides, so contacts
    begin and end between list builds: blocks of one sphere and of 16 (both kinds)."""
    sim = Simulation(bed(count=150, top=0.015))
    sim.engine.pair_block = block   # before the first step compiles the sweep
    nb = sim.engine.nb
    touching = {1: 0, 2: 0}
    ended = 0
    before = None
    for _ in range(40):
        sim.advance(50)
        buf = nb.buf.to_numpy()
        k = np.arange(nb.n_pairs)
        m = buf["mirror"][k]
        assert np.array_equal(buf["mirror"][m], k)
        n = sim.engine.state.n
        owner = np.repeat(np.arange(n), np.diff(nb.off.to_numpy()[: n + 1]))
        other = nb.nbr.to_numpy()[k]
        within = owner // block == other // block
        flag = buf["touch"][k]
        lower = other > owner
        across = ~within & lower
        assert np.array_equal(flag[across], (2 if block > 1 else 1) * flag[m[across]])
        assert set(flag[within & lower]) <= {0, 2} and not flag[within & ~lower].any()
        assert set(flag[~within & ~lower]) <= {0, 1}
        on = np.flatnonzero((flag == 1) & lower)   # both sides buffered (blocks of one)
        assert np.array_equal(buf["f"][m[on]], -buf["f"][on])
        for v in (1, 2):
            touching[v] += np.count_nonzero(flag == v)
        flags = flag.astype(bool)
        if before is not None and nb.builds == before[0]:   # the same list: contacts that ended
            ended += np.count_nonzero(before[1] & ~flags)
        before = (nb.builds, flags)
    assert touching[1] > 0 and ended > 0
    assert (touching[2] > 0) == (block > 1)


@pytest.mark.parametrize("period", [0.0, 0.12])
def test_two_level_list_matches_brute_force(taichi, period):
    """A bidisperse cloud (1.5 mm spheres among 10 mm ones), with and without a periodic
    width: the two-level grids list exactly the pairs within r_i + r_j + skin (minimum image)."""
    from kernels.engine import Engine
    from kernels.neighbour import two_level_split

    rng = np.random.default_rng(2)
    n_s, n_l = 600, 30
    n = n_s + n_l
    box = np.array([0.12, 0.08, 0.04])
    pos = rng.uniform(0, 1, (n, 3)) * box - [0.06, 0.04, 0.0]
    rad = np.r_[rng.uniform(0.0013, 0.0017, n_s), rng.uniform(0.008, 0.01, n_l)]
    skin = 0.002
    small = two_level_split(rad, skin, rad.max())
    assert 0.0016 < small < 0.0017   # all small spheres in the fine grid
    eng = Engine(n, lo=[-0.07, -0.05, -0.01], hi=[0.07, 0.05, 0.07], max_radius=rad.max(),
                 skin=skin, period_x=period or None, small_radius=small)
    assert eng.nb.two_level
    eng.state.set_pair_table(*([np.zeros((1, 1))] * 5))
    eng.set_particles(pos=pos, vel=np.zeros((n, 3)), omega=np.zeros((n, 3)), radius=rad,
                      inv_mass=np.ones(n), inv_inertia=np.ones(n), mat=np.zeros(n, int))
    eng.resort_every = 0
    eng.rebuild()
    off = eng.nb.off.to_numpy()[: n + 1]
    nbr = eng.nb.nbr.to_numpy()
    got = [(i, int(j)) for i in range(n) for j in nbr[off[i]:off[i + 1]]]
    d = pos[:, None, :] - pos[None, :, :]
    if period:
        d[..., 0] -= period * np.round(d[..., 0] / period)
    near = np.linalg.norm(d, axis=2) < rad[:, None] + rad[None, :] + skin
    np.fill_diagonal(near, False)
    assert len(got) == len(set(got))
    assert set(got) == set(zip(*np.nonzero(near)))
    assert near[:n_s, :n_s].sum() > 200 and near[:n_s, n_s:].sum() > 50   # both kinds of pair


def cloud_engine(parallel, period=0.0, box=(0.12, 0.08, 0.04), speed=0.0):
    """A bidisperse cloud of 630 spheres (600 of 1.5 mm, 30 of 9 mm; 40 of them dead, indices
    shuffled) in a box of size ``box`` [m], on an Engine of the current backend (``parallel``:
    the list build's path, None = the backend's default), moving at random velocities of up to
    ``speed`` [m/s] per component, not re-sorted."""
    from kernels.engine import Engine
    from kernels.neighbour import parallel_scans_default, two_level_split

    rng = np.random.default_rng(3)
    n_s, n_l = 600, 30
    n = n_s + n_l
    pos = rng.uniform(0, 1, (n, 3)) * box - np.array([0.5, 0.5, 0.0]) * box
    rad = np.r_[rng.uniform(0.0013, 0.0017, n_s), rng.uniform(0.008, 0.01, n_l)]
    order = rng.permutation(n)   # index order unlike the spatial one
    alive = np.ones(n, int)
    alive[rng.choice(n, 40, replace=False)] = 0
    eng = Engine(n, lo=[-0.07, -0.05, -0.01], hi=[0.07, 0.05, 0.07], max_radius=rad.max(),
                 skin=0.002, period_x=period or None,
                 small_radius=two_level_split(rad, 0.002, rad.max()), parallel_scans=parallel)
    assert eng.nb.two_level
    assert eng.nb.grid.parallel == (parallel_scans_default() if parallel is None else parallel)
    eng.state.set_pair_table(*([np.zeros((1, 1))] * 5))
    eng.set_particles(pos=pos[order], vel=rng.uniform(-speed, speed, (n, 3)),
                      omega=np.zeros((n, 3)), radius=rad[order], inv_mass=np.ones(n),
                      inv_inertia=np.ones(n), mat=np.zeros(n, int), alive=alive)
    eng.resort_every = 0
    return eng


def cloud_lists(parallel, period=0.0, box=(0.12, 0.08, 0.04)):
    """The lists of `cloud_engine`: (grid starts, grid spheres, fine starts, fine spheres,
    offsets, list entries, half list) as arrays."""
    eng = cloud_engine(parallel, period, box)
    eng.rebuild()
    nb = eng.nb
    n = eng.state.n
    return [nb.grid.start.to_numpy()[: nb.grid.n_used + 2], nb.grid.spheres.to_numpy()[:n],
            nb.fine.start.to_numpy()[: nb.fine.n_used + 2], nb.fine.spheres.to_numpy()[:n],
            nb.off.to_numpy()[: n + 1], nb.nbr.to_numpy()[: nb.n_pairs],
            nb.half.to_numpy()["k"][: nb.n_half[None]]]


@pytest.mark.parametrize("period", [0.0, 0.12])
def test_team_builds_two_level_lists_with_the_bits_of_one_thread(period):
    """The bidisperse cloud in motion (two grids, dead spheres, indices unlike the spatial
    order), with and without a periodic width, 600 steps in one call: the team's own list
    builds, on one and on two threads, give the state of one launch per step, where the host
    does each build."""
    import taichi as ti
    from kernels import init_taichi

    runs = []
    for threads, batched in ((1, None), (2, None), (2, False)):
        init_taichi(threads=threads)
        try:
            eng = cloud_engine(None, period, speed=2.0)
            eng.team_min_spheres = 0
            eng.batched = batched
            eng.set_pair_table(*(np.full((1, 1), v) for v in (1.0e8, 4.0e7, -0.3, 0.4, 0.01)))
            eng.advance(0.0, 1e-5, np.zeros((600, 12)))
            runs.append(([getattr(eng.state, k).to_numpy() for k in ("pos", "vel", "omega")],
                         eng.nb.builds, eng.launches, eng.team))
        finally:
            ti.reset()
    (one, builds_one, launches_one, _), (team, builds, launches, size), \
        (per_step, builds_b, launches_b, _) = runs
    assert size == 2 and builds == builds_one == builds_b > 3 and launches_b == 600
    assert launches == launches_one == 1
    for x, y, z in zip(one, team, per_step):
        assert np.array_equal(x, y) and np.array_equal(x, z)


def test_two_threads_build_the_one_thread_lists():
    """On several threads the list is counted, keeping each sphere's first KEPT neighbours,
    then filled from those, or by a second scan for a sphere with more (the 9 mm spheres of the
    cloud, packed 8 times denser, have over KEPT): the same offsets, entries and half list as
    one thread's one scan."""
    import taichi as ti
    from kernels import init_taichi
    from kernels.neighbour import KEPT

    lists = []
    for threads in (1, 2):
        init_taichi(threads=threads)
        try:
            lists.append(cloud_lists(False, box=(0.06, 0.04, 0.02)))
        finally:
            ti.reset()
    assert np.diff(lists[0][4]).max() > KEPT and np.median(np.diff(lists[0][4])) < KEPT
    for a, b in zip(*lists):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("period", [0.0, 0.12])
def test_parallel_scans_build_the_serial_lists(taichi, period):
    """The GPU path of the list build, forced on the CPU: chunked prefix sums, a cell fill by
    integer atomics, each cell sorted back. Over 3 scan chunks, with the large spheres unheld
    by the fine grid and 40 dead spheres: every bucket, offset and list entry equals the
    serial build's."""
    from kernels.neighbour import SCAN_CHUNK

    serial, parallel = cloud_lists(False, period), cloud_lists(True, period)
    assert serial[0][-1] == 630 and serial[4][-1] > 1000 and 630 > 2 * SCAN_CHUNK
    for a, b in zip(serial, parallel):
        assert np.array_equal(a, b)


def test_parallel_scans_do_not_change_a_run(monkeypatch):
    """The walled bead bed of 120 spheres, 300 steps with re-sorts, list builds by the serial
    and by the parallel path: identical bits (integers only, the same lists)."""
    from kernels import neighbour

    a, info = _bed_state()
    monkeypatch.setattr(neighbour, "parallel_scans_default", lambda: True)
    b, _ = _bed_state()
    assert info[1] > 2
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_two_level_split_only_where_it_pays():
    """One size: one grid. 3 mm among 20 mm spheres (7 % by number): the small ones get a fine
    grid. Similar sizes (1.5-2.5 mm): one grid (fine cells would not be half the coarse)."""
    from kernels.neighbour import two_level_split

    assert two_level_split(np.full(100, 0.002), 0.0004, 0.002) == 0.0
    r = np.r_[np.full(930, 0.0015), np.full(70, 0.01)]
    assert two_level_split(r, 0.002, 0.01) == 0.0015
    assert two_level_split(np.linspace(0.0015, 0.0025, 100), 0.0005, 0.0025) == 0.0


def _bidisperse_bed(grid, steps=400):
    """60 small (1.5 mm) and 6 large (6 mm) beads dropped into the walled box."""
    import taichi as ti
    from kernels import init_taichi

    init_taichi()
    try:
        data = {
            "dem": {"duration": 0.05, "rayleigh_fraction": 0.05, "output_interval": 0.05,
                    "gravity": [0, 0, -G], "neighbour_grid": grid},
            **bead_materials(0.5, 0.5, 0.02),
            "deck": {"material": "steel", "length": L, "width": W, "side_walls": True,
                     "end_walls": "both"},
            "particles": [{"generate": "random_box", "count": 6, "material": "bead",
                           "radius": 0.006, "box_min": [-W / 2, -L / 2, 0.0],
                           "box_max": [W / 2, L / 2, 0.02], "seed": 4},
                          {"generate": "random_box", "count": 120, "material": "bead",
                           "radius": 0.0015, "box_min": [-W / 2, -L / 2, 0.022],
                           "box_max": [W / 2, L / 2, 0.04], "seed": 5}],
        }
        sim = Simulation(parse_scenario(data))
        sim.advance(steps)
        return sim.by_id("pos", "vel"), sim.engine.nb.two_level
    finally:
        ti.reset()


def test_two_level_grid_does_not_change_the_physics():
    """The same bed with one grid and with two: the lists hold the same pairs in another order,
    so only the summation order differs: states agree to 1e-9 m and 1e-6 m/s."""
    (pa, va), two = _bidisperse_bed("auto")
    (pb, vb), one = _bidisperse_bed("single")
    assert two and not one
    assert np.max(np.abs(pa - pb)) < 1e-9
    assert np.max(np.abs(va - vb)) < 1e-6


def test_resort_with_clumps_calls_permute_hooks(taichi):
    """With clump members present the arrays are re-sorted only when a permute hook follows;
    the hook gets new_index[old] = new, consistent with the persistent ids."""
    from kernels.engine import Engine

    rng = np.random.default_rng(2)
    n = 50
    pos = rng.uniform(0, 0.03, (n, 3))
    body = np.full(n, -1)
    body[5:9] = 1
    eng = Engine(n, lo=[-0.01] * 3, hi=[0.04] * 3, max_radius=0.002, resort_every=1)
    eng.state.set_pair_table(*([np.zeros((1, 1))] * 5))
    eng.set_particles(pos=pos, vel=np.zeros((n, 3)), omega=np.zeros((n, 3)),
                      radius=np.full(n, 0.002), inv_mass=np.ones(n), inv_inertia=np.ones(n),
                      mat=np.zeros(n, int), body=body)
    eng.rebuild()
    assert np.array_equal(eng.state.pid.to_numpy()[:n], np.arange(n))  # no hook: no re-sort
    got = []
    eng.permute_hooks.append(lambda e, new_index: got.append(new_index.to_numpy()[:n]))
    eng.rebuild()
    pid = eng.state.pid.to_numpy()[:n]
    assert len(got) == 1 and not np.array_equal(pid, np.arange(n))
    assert np.array_equal(pid[got[0]], np.arange(n))
    assert np.allclose(eng.state.pos.to_numpy()[:n][got[0]], pos)


def test_one_launch_batches_equal_one_launch_per_step(taichi):
    """The steps between two list builds in one serial launch (``batched``) and one launch per
    step give the same bits: clumps, a fibre whose bond breaks (the batch ends after that step
    for the host's split), feeds, removals and a vibrating deck (tests/test_checkpoint.py)."""
    import test_checkpoint as TC
    from pipeline import checkpoint as CK

    runs = {}
    for batched in (True, False):
        sim = Simulation(TC.scenario(), **TC.CAPS)
        sim.engine.batched = batched
        TC._script(sim, lambda s: s)
        runs[batched] = (CK.engine_state(sim), sim.engine.steps, sim.engine.launches,
                         int(sim.bodies.bf.n_broken[None]))
    (a, steps_a, launches_a, broken_a), (b, steps_b, launches_b, broken_b) = runs[True], runs[False]
    assert broken_a == broken_b > 0 and steps_a == steps_b == 550
    assert launches_b == steps_b and launches_a < steps_a / 5   # batches of several steps
    differ = [k for k in a if not np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f")]
    assert not differ, differ


def _three_ways(sc, script, counts):
    """``script(sim)`` on a Simulation of scenario ``sc`` (test_checkpoint's capacities) on the
    team of two threads, with one launch per step on two threads, and on one thread: for each,
    (engine_state, launches, team size, counts(sim))."""
    import taichi as ti
    import test_checkpoint as TC
    from kernels import init_taichi
    from pipeline import checkpoint as CK

    runs = []
    for threads, batched in ((2, None), (2, False), (1, None)):
        init_taichi(threads=threads)
        try:
            sim = Simulation(sc, **TC.CAPS)
            sim.engine.batched = batched
            sim.engine.team_min_spheres = 0
            script(sim)
            runs.append((CK.engine_state(sim), sim.engine.launches, sim.engine.team,
                         counts(sim)))
        finally:
            ti.reset()
    return runs


def _same_state(a, b):
    differ = [k for k in a if not np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f")]
    assert not differ, differ


def test_team_of_threads_runs_clumps_with_the_bits_of_one_launch_per_step():
    """Clumps on two threads, fed and removed, on a vibrating deck: the team's third phase (each
    clump integrated by one thread, its members' displacements tracked) and its own list builds
    (a re-sort every third build is the host's) give the bits of one launch per step on two
    threads and of a team of one thread."""
    import dataclasses

    import test_checkpoint as TC

    def script(sim):
        sim.add_feed([0.0005, 0.0022], "db", 2, *TC.BOX, velocity=(0, 0, -0.3), seed=5)
        sim.advance(150)
        sim.remove([TC._ids(sim, "db")[0]])
        sim.advance(150)

    sc = TC.scenario(kinds=("db", "rt"))
    sc = dataclasses.replace(sc, dem=dataclasses.replace(sc.dem, resort_every=3))
    (team, launches, size, (clumps, builds)), (per_step, launches_b, _, (_, builds_b)), \
        (one, launches_c, _, (_, builds_c)) = _three_ways(
            sc, script, lambda sim: (sim.bodies.cf.count[None], sim.engine.nb.builds))
    assert size == 2 and clumps >= 4 and launches_b == 300 and builds == builds_b == builds_c
    assert launches == launches_c < builds_c < 60   # a launch per re-sort
    _same_state(team, per_step)
    _same_state(team, one)


def test_team_of_threads_runs_fibres_with_the_bits_of_one_launch_per_step():
    """Fibres (one that breaks), clumps and free spheres on a vibrating deck, fed and removed,
    with local damping, on two threads: the team's fibre phases (bonds of frozen spheres cut by
    one thread, each colour of bonds shared out, then damping and integration) give the bits of
    one launch per step on two threads and of a team of one thread. Each team launch ends at a
    step that broke a bond."""
    import dataclasses

    import test_checkpoint as TC

    sc = TC.scenario()
    sc = dataclasses.replace(sc, dem=dataclasses.replace(sc.dem, local_damping=0.1))
    (team, launches, size, (broken, steps)), (per_step, launches_b, _, (broken_b, _)), \
        (one, launches_c, _, (broken_c, _)) = _three_ways(
            sc, lambda sim: TC._script(sim, lambda s: s),
            lambda sim: (int(sim.bodies.bf.n_broken[None]), sim.engine.steps))
    assert size == 2 and broken == broken_b == broken_c > 0
    assert launches == launches_c < steps / 5 and launches_b == steps
    _same_state(team, per_step)
    _same_state(team, one)


def _periodic_cohesive_run(threads, batched):
    """The periodic slab of tests/test_periodic.py with a cohesive (JKR) pair table: 300 steps
    in one `advance` call, by particle id."""
    import taichi as ti
    import test_periodic as TP
    from kernels import init_taichi

    init_taichi(threads=threads)
    try:
        rng = np.random.default_rng(2)
        n = 80
        eng = TP._engine(n)
        eng.team_min_spheres = 0
        eng.set_pair_table(*(np.full((1, 1), v) for v in (1.0e8, 4.0e7, -0.3, 0.4, 0.01, 0.2)))
        eng.batched = batched
        x = rng.uniform([-TP.W / 2, -0.02, -0.006], [TP.W / 2, 0.02, 0.006], (n, 3))
        TP._spheres(eng, x, rng.normal(0.0, 0.2, (n, 3)))
        eng.advance(0.0, 1e-6, np.zeros((300, 12)))
        return (TP._by_pid(eng, "pos", "vel", "omega"), eng.launches, eng.team,
                eng.cohesion_reach, eng.nb.builds)
    finally:
        ti.reset()


def test_team_of_threads_with_a_period_and_cohesion():
    """The team with the compile-time switches of a periodic width and a cohesive pair table:
    the bits of one launch per step and of one thread."""
    one, launches_one, _, _, builds_one = _periodic_cohesive_run(1, None)
    team, launches, size, reach, builds = _periodic_cohesive_run(2, None)
    per_step, launches_b, _, _, builds_b = _periodic_cohesive_run(2, False)
    assert size == 2 and reach > 0 and launches_b == 300
    # the team, of one or two threads, wraps and builds the lists itself
    assert launches == launches_one == 1 and builds == builds_one == builds_b > 1
    assert np.abs(one[1]).max() > 0.1   # moving spheres, not a frozen slab
    for x, y, z in zip(one, team, per_step):
        assert np.array_equal(x, y) and np.array_equal(y, z)


@pytest.mark.parametrize("relative, clamp", [(False, False), (True, False), (False, True)])
def test_law_in_lanes_gives_the_bits_of_the_one_pair_law(taichi, relative, clamp):
    """The sweep's law for LANES pairs at once (`Engine._pair_lanes`) against the one-pair law
    (`Engine._pair`) on 64 random overlapping pairs of two materials (one without rolling
    friction), random velocities, spins and shear histories: sticking and sliding contacts,
    slip damping by its series and, for the stiff pairs of light spheres, by exp; standard and
    relative rolling friction; with and without the clamped normal force. Every result is the
    same, bit for bit."""
    import taichi as ti
    from kernels.contact import LANES, SLIP_SERIES_MAX
    from kernels.engine import Engine

    rng = np.random.default_rng(7)
    n, pairs = 128, 64
    radius = rng.uniform(0.001, 0.004, n)
    pos = rng.uniform(-0.01, 0.01, (n, 3))
    a, b = np.arange(0, n, 2), np.arange(1, n, 2)
    u = rng.normal(size=(pairs, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    gap = (radius[a] + radius[b]) * rng.uniform(0.95, 0.9999, pairs)
    pos[b] = pos[a] - u * gap[:, None]
    inv_mass = rng.uniform(10.0, 2e4, n)
    inv_mass[b[:8]] = 1e7   # light spheres: the slip damping beyond the series
    mat = rng.integers(0, 2, n)
    G = np.array([[4e6, 1e7], [1e7, 8e7]])
    eng = Engine(n, lo=[-0.05] * 3, hi=[0.05] * 3, max_radius=0.004, skin=0.0005,
                 clamp_normal_force=clamp, rolling_model="relative" if relative else "standard")
    eng.state.set_pair_table(np.array([[1e7, 3e7], [3e7, 2e8]]), G,
                             np.full((2, 2), -0.3), np.array([[0.5, 0.3], [0.3, 0.2]]),
                             np.array([[0.02, 0.0], [0.0, 0.05]]))
    eng.set_particles(pos=pos, vel=rng.normal(0, 0.5, (n, 3)), omega=rng.normal(0, 200, (n, 3)),
                      radius=radius, inv_mass=inv_mass, inv_inertia=inv_mass * 1e5, mat=mat)
    hist = ti.Vector.field(3, ti.f64, shape=pairs)
    hist.from_numpy(rng.normal(0, 2e-5, (pairs, 3)))
    dt = 1e-6
    one = ti.Vector.field(3, ti.f64, shape=(6, pairs))
    lanes = ti.Vector.field(3, ti.f64, shape=(6, pairs))

    @ti.kernel
    def run():
        s = eng.state
        for p in range(pairs):
            d = s.pos[2 * p] - s.pos[2 * p + 1]
            out = eng._pair(2 * p, 2 * p + 1, d, dt, hist[p])
            for r in ti.static(range(6)):
                one[r, p] = out[r]
        for g in range(pairs // LANES):
            ia = ti.Vector([2 * (g * LANES + l) for l in ti.static(range(LANES))])
            ib = ia + 1
            d = ti.Matrix.zero(ti.f64, 3, LANES)
            hk = ti.Matrix.zero(ti.f64, 3, LANES)
            for l in ti.static(range(LANES)):
                dl = s.pos[ia[l]] - s.pos[ib[l]]
                for q in ti.static(range(3)):
                    d[q, l] = dl[q]
                    hk[q, l] = hist[g * LANES + l][q]
            out = eng._pair_lanes(ia, ib, d, dt, hk)
            for r in ti.static(range(6)):
                for l in ti.static(range(LANES)):
                    lanes[r, g * LANES + l] = ti.Vector([out[r][q, l] for q in ti.static(range(3))])

    run()
    got, want = lanes.to_numpy(), one.to_numpy()
    assert np.array_equal(got, want)
    # the cases are there: rolling torques and pairs without, and slip damping by its series
    # and by exp (x = gamma_t dt / m_slip, `slip_damping`, from the pairs' data)
    delta = radius[a] + radius[b] - gap
    r_star = radius[a] * radius[b] / (radius[a] + radius[b])
    m_star = 1.0 / (inv_mass[a] + inv_mass[b])
    ca, cb = radius[a] - 0.5 * delta, radius[b] - 0.5 * delta
    inv_slip = inv_mass[a] + inv_mass[b] + 1e5 * (ca * ca * inv_mass[a] + cb * cb * inv_mass[b])
    s_t = 8.0 * G[mat[a], mat[b]] * np.sqrt(r_star * delta)
    x = 2.0 * np.sqrt(5.0 / 6.0) * 0.3 * np.sqrt(s_t * m_star) * dt * inv_slip
    assert np.count_nonzero(x > SLIP_SERIES_MAX) > 0 and np.count_nonzero(x <= SLIP_SERIES_MAX) > 0
    rolling = np.linalg.norm(want[3], axis=1) > 0
    assert 8 < np.count_nonzero(rolling) < pairs - 8   # mu_r = 0 for the pairs of two materials
    assert np.count_nonzero(np.linalg.norm(want[0], axis=1) > 0.0) > pairs // 2
