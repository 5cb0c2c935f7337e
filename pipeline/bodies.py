"""Host side of particles in a `pipeline.dem.Simulation`: ids, species, clumps and fibres.

Every particle has an id (the ``id`` column of particles.parquet) and a species (the template
name, or the material name for plain scenario spheres). A particle is one of

* a free sphere: one engine row (body = chain = -1);
* a rigid clump: one row per member (body = a unique label, never reused; inv_mass = 1/M of the
  body, so member contacts use the body's mass) and one entry of `kernels.clump.ClumpFields`,
  integrated by `kernels.clump.clump_step` inside the engine's step (``Engine.body_steps``);
* a fibre: one row per sphere (chain = fibre label, link = index along it; inv_mass = 1/segment
  mass, 0 for clamped links) and one beam bond per consecutive pair in
  `kernels.bond.BondFields` (bond forces inside the engine's step). Fibre spheres are free spheres to the
  engine's integrator (gravity, semi-implicit Euler, floor freeze).

Storage has fixed capacities (spheres, bodies, bonds) with live counts; insertion appends,
removal freezes (alive = 0) and, for clumps, compacts the body arrays. The host keeps sphere
*pids* (they travel with the spheres); the engine's spatial re-sort calls `Bodies.follow`
(a ``permute_hook``) so the clump and bond kernels' sphere indices follow the new order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.templates import quaternion_to_rotation, rotation_to_quaternion

CLUMP_KINDS = ("clump", "root")


@dataclass
class ParticleRecord:
    """One particle: id, kind (sphere | clump | fibre), species, material, mass [kg], the pids
    of its spheres (`Bodies.row_map` gives their current engine rows), and for fibres the range
    of its bonds."""
    id: int
    kind: str
    species: str
    material: str
    mass: float
    pids: np.ndarray
    bonds: tuple = (0, 0)
    alive: bool = True


def _put_rows(f, start, a):
    """Write rows [start, start + len(a)) of a Taichi field from a host array."""
    buf = f.to_numpy()
    a = np.asarray(a)
    buf[start:start + len(a)] = a
    f.from_numpy(buf)


def _cross(w, r):
    return np.cross(np.broadcast_to(w, r.shape), r)


class Bodies:
    """Clump and fibre storage of one simulation (created by `pipeline.dem.Simulation`).

    Parameters
    ----------
    engine : kernels.engine.Engine
    templates : dict of name -> pipeline.scenario.BodyTemplate
    mat_index : dict material name -> table row
    body_capacity, bond_capacity : int
        Most clumps and fibre bonds alive at once.
    local_damping : float
        Cundall alpha on fibre spheres (0 off).
    """

    def __init__(self, engine, templates, mat_index, body_capacity, bond_capacity,
                 local_damping=0.0):
        from kernels.bodies import Bonds as BondFields
        from kernels.bodies import Clumps as ClumpFields

        self.engine = engine
        self.templates = templates
        self.mat_index = mat_index
        self.alpha = float(local_damping)
        names = [n for n, t in templates.items() if t.kind in CLUMP_KINDS]
        self.clump_tpl = {n: k for k, n in enumerate(names)}
        self.body_capacity = int(body_capacity)
        self.cf = None
        if names:
            counts = [templates[n].shape.count for n in names]
            self.max_slots = self.body_capacity * max(counts)
            self.cf = ClumpFields(self.body_capacity, len(names), sum(counts), self.max_slots)
            self.cf.set_templates([templates[n].shape.principal_positions for n in names],
                                  [templates[n].shape.radii for n in names])
            self.cf.count[None] = 0
        self.bond_capacity = int(bond_capacity)
        self.bf = None
        if any(t.kind == "fibre" for t in templates.values()):
            self.bf = BondFields(self.bond_capacity)
            self.bf.count[None] = 0
        self.body_ids = []    # particle id of clump b (b = row of ClumpFields)
        self.body_pids = []   # sphere pids of clump b's members
        self.n_body_labels = 0
        self.n_chains = 0
        self.n_bonds = 0
        self.breakable = False
        self.fibres = []      # ParticleRecord of every fibre
        self.frozen = {}      # clump id -> (X, V, omega) at removal
        self._last_broken = 0
        self._hooked = False
        self._g = None

    # ------------------------------------------------------------------ hooks
    def _hook(self):
        if self._hooked:
            return
        from kernels.bodies import BodySteps

        self.steps = BodySteps(self.engine.state, self.cf, self.bf)
        self.steps.set_gravity(self.engine.gravity)
        self.steps.set_local_damping(self.alpha)
        self.engine.body_steps = self.steps      # run inside the engine's step kernel
        if self.bf is not None:
            self.engine.step_hooks.append(self._split_broken)
        self.engine.permute_hooks.append(self.follow)
        self._hooked = True

    def follow(self, eng, new_index):
        """Permute hook: re-point clump members and bonds after a re-sort (new_index[old] = new)."""
        from kernels.bond import remap_bonds
        from kernels.clump import remap_clumps

        if self.cf is not None and self.body_pids:
            remap_clumps(self.cf, new_index, sum(len(p) for p in self.body_pids))
        if self.bf is not None and self.n_bonds:
            remap_bonds(self.bf, new_index)

    def row_map(self):
        """(n,) current engine row of each sphere pid."""
        st = self.engine.state
        pid = st.pid.to_numpy()[: st.n]
        inv = np.empty(st.n, np.int64)
        inv[pid] = np.arange(st.n)
        return inv

    def _split_broken(self, eng, t, dt):
        """Step hook: give the fibre pieces of bonds broken in this step their own chains."""
        from kernels import bond

        if not self.breakable:
            return
        nb = self.bf.n_broken[None]
        if nb > self._last_broken:
            st = eng.state
            bond.split_broken_chains(self.bf, st.chain, st.link, st.n)
            self._last_broken = nb
            eng._need_build = True  # the two ends may now touch

    # ------------------------------------------------------------- insertion
    def add(self, tpl, X, q_place, V, W, pid, clamped=()):
        """Insert one clump or fibre of template ``tpl`` (BodyTemplate) with its centre of mass
        at X [m], template-frame orientation q_place (w, x, y, z), velocity V [m/s], angular
        velocity W [rad/s] (world). Returns its ParticleRecord (id ``pid``)."""
        X, V, W = (np.asarray(a, float) for a in (X, V, W))
        Rp = quaternion_to_rotation(q_place)
        mi = self.mat_index[tpl.material]
        eng = self.engine
        if tpl.kind in CLUMP_KINDS:
            return self._add_clump(tpl, X, Rp, V, W, pid, mi)
        shape = tpl.shape
        n = shape.count
        if self.n_bonds + n - 1 > self.bond_capacity:
            raise ValueError(f"bond capacity {self.bond_capacity} exceeded: pass a larger "
                             "bond_capacity to Simulation")
        local, radii = tpl.local_spheres()
        arm = local @ Rp.T
        m = shape.masses.copy()
        inv_m = 1.0 / m
        inv_i = 1.0 / (0.4 * m * radii**2)
        cl = np.asarray(clamped, int)
        inv_m[cl] = 0.0
        inv_i[cl] = 0.0
        chain = self.n_chains
        self.n_chains += 1
        vel = V + _cross(W, arm)
        vel[cl] = 0.0
        om = np.tile(W, (n, 1))
        om[cl] = 0.0
        pos = X + arm
        row0 = eng.append_particles(pos=pos, vel=vel, omega=om, radius=radii, inv_mass=inv_m,
                                    inv_inertia=inv_i, mat=np.full(n, mi),
                                    chain=np.full(n, chain), link=np.arange(n))
        rows = np.arange(row0, row0 + n)
        # bonds appended after the live ones (BondFields.set_bonds would reset all of them)
        bf = self.bf
        k = n - 1
        b0 = self.n_bonds
        st = shape.bond_stiffness(tpl.youngs_modulus, tpl.shear_modulus)
        d = pos[1:] - pos[:-1]
        length = np.linalg.norm(d, axis=1)
        cols = {"i": rows[:-1], "j": rows[1:], "phase": np.arange(k) % 2, "broken": np.zeros(k),
                "rest_length": length, "kn": st.axial, "ks": st.shear, "kb": st.bending,
                "kt": st.twisting, "area": st.area, "second_moment": st.second_moment,
                "polar_moment": st.polar_moment, "radius": st.radius, "zeta": tpl.bond_damping,
                "sigma_c": tpl.tensile_strength, "tau_c": tpl.shear_strength}
        for name, v in cols.items():
            f = getattr(bf, name)
            _put_rows(f, b0, np.broadcast_to(np.asarray(v, f.to_numpy().dtype), (k,)))
        _put_rows(bf.normal, b0, d / length[:, None])
        for name in ("fs", "mt", "mb"):
            _put_rows(getattr(bf, name), b0, np.zeros((k, 3)))
        self.n_bonds += k
        bf.count[None] = self.n_bonds
        bf.next_chain[None] = max(bf.next_chain[None], self.n_chains)
        self.n_chains = max(self.n_chains, bf.next_chain[None])
        self.breakable |= tpl.tensile_strength > 0 or tpl.shear_strength > 0
        rec = ParticleRecord(pid, "fibre", tpl.name, tpl.material, float(m.sum()), rows.copy(),
                             (b0, b0 + k))
        self.fibres.append(rec)
        self._hook()
        return rec

    def _add_clump(self, tpl, X, Rp, V, W, pid, mi):
        shape = tpl.shape
        mp = shape.mass_properties
        b = len(self.body_ids)
        if b + 1 > self.body_capacity:
            raise ValueError(f"body capacity {self.body_capacity} exceeded: pass a larger "
                             "body_capacity to Simulation")
        Rb = Rp @ mp.principal_axes  # principal frame -> world
        if np.linalg.det(Rb) < 0:    # principal axes of a left-handed eigenbasis
            raise ValueError(f"template {tpl.name}: principal axes are not a rotation")
        p = shape.principal_positions
        arm = p @ Rb.T
        n = shape.count
        label = self.n_body_labels
        self.n_body_labels += 1
        inertia = mp.principal_moments
        row0 = self.engine.append_particles(
            pos=X + arm, vel=V + _cross(W, arm), omega=np.tile(W, (n, 1)), radius=shape.radii,
            inv_mass=np.full(n, 1.0 / mp.mass),
            # members' own inertia only bounds the rolling-friction torque: the body's least
            inv_inertia=np.full(n, 1.0 / float(np.min(inertia))),
            mat=np.full(n, mi), body=np.full(n, label))
        rows = np.arange(row0, row0 + n)
        cf = self.cf
        first = sum(len(r) for r in self.body_pids)
        L = Rb @ (inertia * (Rb.T @ W))
        for name, v in (("template", [self.clump_tpl[tpl.name]]), ("mass", [mp.mass]),
                        ("inertia", [inertia]), ("X", [X]), ("V", [V]),
                        ("q", [rotation_to_quaternion(Rb)]), ("L", [L]), ("omega", [W]),
                        ("first", [first])):
            _put_rows(getattr(cf, name), b, np.asarray(v))
        _put_rows(cf.sphere_of, first, rows.astype(np.int32))
        self.body_ids.append(pid)
        self.body_pids.append(rows.copy())  # pid = row at insertion
        cf.count[None] = b + 1
        self._hook()
        return ParticleRecord(pid, "clump", tpl.name, tpl.material, float(mp.mass), rows)

    # --------------------------------------------------------------- removal
    def remove_clumps(self, ids):
        """Freeze clumps (members alive = 0) and compact the body arrays; their last centre
        state is kept in ``frozen``. Returns the pids frozen."""
        ids = set(int(i) for i in ids)
        drop = [b for b, i in enumerate(self.body_ids) if i in ids]
        if not drop:
            return np.zeros(0, int)
        cf = self.cf
        nb = len(self.body_ids)
        names = ("template", "mass", "inertia", "X", "V", "q", "L", "omega")
        data = {k: getattr(cf, k).to_numpy()[:nb] for k in names}
        for b in drop:
            self.frozen[self.body_ids[b]] = (data["X"][b], data["V"][b], data["omega"][b])
        keep = [b for b in range(nb) if b not in set(drop)]
        rows = np.concatenate([self.body_pids[b] for b in drop])
        self.body_ids = [self.body_ids[b] for b in keep]
        self.body_pids = [self.body_pids[b] for b in keep]
        for k in names:
            _put_rows(getattr(cf, k), 0, data[k][keep])
        if keep:
            sizes = [len(r) for r in self.body_pids]
            _put_rows(cf.first, 0, np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32))
            inv = self.row_map()
            _put_rows(cf.sphere_of, 0, inv[np.concatenate(self.body_pids)].astype(np.int32))
        cf.count[None] = len(keep)
        return rows

    def cut_bonds(self, rec):
        """Stop computing a fibre's bonds (broken = 2: no chain split)."""
        a, b = rec.bonds
        if b > a:
            _put_rows(self.bf.broken, a, np.full(b - a, 2, np.int32))

    def clumps_below(self, z):
        """Ids of live clumps whose centre lies below z [m]."""
        if not self.body_ids:
            return []
        from kernels.clump import lowest_centre

        if lowest_centre(self.cf, len(self.body_ids)) >= z:
            return []
        X = self.cf.X.to_numpy()[: len(self.body_ids)]
        return [i for i, x in zip(self.body_ids, X) if x[2] < z]

    # ---------------------------------------------------------------- output
    def rows(self, pos, vel, omega, dropped=(), row_of=None):
        """Output rows of bodies: (ids, X, V, omega) arrays; clumps from the body state (frozen
        ones from their last state), fibres as mass-weighted means of their spheres (``pos``,
        ``vel``, ``omega`` in engine row order; ``row_of`` = `row_map`, computed if None)."""
        ids, X, V, Wv = [], [], [], []
        if self.body_ids:
            from kernels.clump import clump_rows

            nb = len(self.body_ids)
            ids += self.body_ids
            rows = np.empty((nb, 9))
            clump_rows(self.cf, nb, rows)
            X.append(rows[:, 0:3])
            V.append(rows[:, 3:6])
            Wv.append(rows[:, 6:9])
        fro = [i for i in self.frozen if i not in dropped]
        if fro:
            ids += fro
            X.append(np.array([self.frozen[i][0] for i in fro]))
            V.append(np.array([self.frozen[i][1] for i in fro]))
            Wv.append(np.array([self.frozen[i][2] for i in fro]))
        fib = [r for r in self.fibres if r.id not in dropped]
        if fib:
            row_of = self.row_map() if row_of is None else row_of
            rows = row_of[np.concatenate([r.pids for r in fib])]
            owner = np.repeat(np.arange(len(fib)), [len(r.pids) for r in fib])
            m = np.concatenate([self.templates[r.species].shape.masses for r in fib])
            tot = np.bincount(owner, m)
            for arr, out in ((pos, X), (vel, V), (omega, Wv)):
                a = arr[rows] * m[:, None]
                out.append(np.column_stack([np.bincount(owner, a[:, c]) for c in range(3)])
                           / tot[:, None])
            ids += [r.id for r in fib]
        if not ids:
            z = np.zeros((0, 3))
            return np.zeros(0, np.int64), z, z, z
        return np.asarray(ids, np.int64), np.vstack(X), np.vstack(V), np.vstack(Wv)

    # ------------------------------------------------------------ checkpoints
    def state(self) -> dict:
        """Everything needed to continue these bodies exactly, as plain arrays (no pickles):
        every Taichi field of the clump and bond storage (``cf.NAME``, ``bf.NAME``) and the
        host lists (ragged ones as flat arrays + sizes). Keys are relative (the caller
        prefixes them); `restore` reads them back."""
        out = {}
        for prefix, obj in (("cf", self.cf), ("bf", self.bf)):
            for name, f in _taichi_fields(obj):
                out[f"{prefix}.{name}"] = f.to_numpy()
        out["body_ids"] = np.asarray(self.body_ids, np.int64)
        out["body_sizes"] = np.asarray([len(p) for p in self.body_pids], np.int64)
        out["body_pids"] = _flat(self.body_pids)
        out["counters"] = np.array([self.n_body_labels, self.n_chains, self.n_bonds,
                                    int(self.breakable), self._last_broken, int(self._hooked),
                                    self.body_capacity, self.bond_capacity], np.int64)
        out["fibre_ids"] = np.asarray([r.id for r in self.fibres], np.int64)
        ids = list(self.frozen)   # dict order kept: it is the order of `rows`
        out["frozen_ids"] = np.asarray(ids, np.int64)
        for k, name in enumerate(("X", "V", "omega")):
            out[f"frozen_{name}"] = np.array([self.frozen[i][k] for i in ids], float).reshape(-1, 3)
        return out

    def check_state(self, data):
        """Raise ValueError unless ``data`` (a `state`) fits this storage (same templates and
        capacities, no clumps/fibres lost); return the (field, array) pairs to upload. Changes
        nothing."""
        c = [int(v) for v in data["counters"]]
        hooked, body_cap, bond_cap = c[5], c[6], c[7]
        if (body_cap, bond_cap) != (self.body_capacity, self.bond_capacity):
            raise ValueError(f"body/bond capacity {body_cap}/{bond_cap} in the checkpoint, "
                             f"{self.body_capacity}/{self.bond_capacity} here")
        if self._hooked and not hooked:
            raise ValueError("this simulation has clumps or fibres, the checkpoint has none")
        saved = {k.split(".")[0] for k in data if "." in k}
        pairs = []
        for prefix, obj in (("cf", self.cf), ("bf", self.bf)):
            if obj is None and prefix in saved:
                raise ValueError(f"the checkpoint has {'clump' if prefix == 'cf' else 'bond'} "
                                 "storage, this simulation's templates have none")
            for name, f in _taichi_fields(obj):
                a = data.get(f"{prefix}.{name}")
                here = _numpy_shape(f)
                if a is None or a.shape != here:
                    raise ValueError(f"body field {prefix}.{name}: "
                                     f"{'missing' if a is None else a.shape} in the checkpoint, "
                                     f"{here} here")
                pairs.append((f, a))
        return pairs

    def restore(self, data, records) -> None:
        """Overwrite these bodies with a `state` (keys relative, as `state` wrote them) of
        bodies built from the same templates and capacities; ``records`` (id ->
        ParticleRecord, already restored) supplies the fibre records, shared with the
        simulation's. Installs the engine hooks if the saved bodies had them. Raises ValueError
        (`check_state`) when the storage does not match, before changing anything."""
        pairs = self.check_state(data)
        labels, chains, bonds, breakable, last_broken, hooked = (int(v) for v in
                                                                 data["counters"][:6])
        for f, a in pairs:
            f.from_numpy(a)
        self.body_ids = [int(i) for i in data["body_ids"]]
        self.body_pids = _split(data["body_pids"], data["body_sizes"])
        self.n_body_labels, self.n_chains, self.n_bonds = labels, chains, bonds
        self.breakable = bool(breakable)
        self._last_broken = last_broken
        self.fibres = [records[int(i)] for i in data["fibre_ids"]]
        self.frozen = {int(i): (x, v, w) for i, x, v, w in
                       zip(data["frozen_ids"], np.array(data["frozen_X"], float),
                           np.array(data["frozen_V"], float), np.array(data["frozen_omega"], float))}
        if hooked:
            self._hook()


def _taichi_fields(obj):
    """(name, field) of every Taichi field attribute of ``obj`` (None: none), sorted by name."""
    if obj is None:
        return []
    from taichi.lang.field import Field

    return sorted((k, v) for k, v in vars(obj).items() if isinstance(v, Field))


def _numpy_shape(f):
    """Shape of ``f.to_numpy()`` without running a kernel."""
    ndim = getattr(f, "ndim", 0)
    return tuple(f.shape) + ((f.n,) if ndim == 1 else (f.n, f.m) if ndim == 2 else ())


def _flat(arrays):
    """One int64 array of a list of int arrays (see `_split`)."""
    return (np.concatenate([np.asarray(a, np.int64) for a in arrays]) if len(arrays)
            else np.zeros(0, np.int64))


def _split(flat, sizes):
    """Inverse of `_flat`: a list of int64 arrays of the given sizes."""
    ends = np.cumsum(np.asarray(sizes, np.int64))
    return [np.array(a, np.int64) for a in np.split(np.asarray(flat, np.int64), ends[:-1])] \
        if len(ends) else []

