"""DEM particle state: fixed-capacity Taichi fields with a live count, plus property tables.

Fields are allocated once (a new shape recompiles every kernel); ``n`` spheres of
``capacity`` are live. Hot per-sphere data (read every step by the contact loop) is kept apart
from cold data (the persistent id ``pid``).

Per-sphere fields (index i < n)
-------------------------------
pos, vel, omega : vec3  position [m], velocity [m/s], angular velocity [rad/s] (world frame)
radius          : f64   [m]
inv_mass        : f64   1/m [1/kg]; 0 = fixed sphere. Clump members carry 1/M of their body.
inv_inertia     : f64   1/I [1/(kg m^2)] of the sphere (scalar, I = 2/5 m R^2)
mat             : i32   material id (row of the property tables)
body            : i32   clump id, -1 = free sphere (members of one clump never touch)
chain, link     : i32   fibre id (-1 = none) and index along the fibre (bonded neighbours
                        |link_i - link_j| <= 1 of one chain do not touch: the bond acts)
alive           : i32   1 = simulated; 0 = left the domain (frozen, out of the contact search)
force, torque   : vec3  accumulators [N], [N m] about the sphere's centre (rewritten each step)
pid             : i32   persistent particle id, travels with the sphere when the array is re-sorted

Material-pair tables (index [mi, mj], symmetric)
-------------------------------------------------
E_star, G_star [Pa], beta [-] (from restitution), mu [-] (static friction), mu_r [-] (rolling),
gamma [J/m^2] (JKR surface energy, 0 = no cohesion; see `kernels.contact.jkr_hertz_mindlin`).
"""


import numpy as np
import taichi as ti
from kernels import LOOPS

MAX_MATERIALS = 16

#: per-sphere fields that a spatial re-sort must permute, with their vector width (0 = scalar)
SPHERE_FIELDS = {
    "pos": 3, "vel": 3, "omega": 3, "radius": 0, "inv_mass": 0, "inv_inertia": 0,
    "mat": 0, "body": 0, "chain": 0, "link": 0, "alive": 0, "pid": 0,
}
_INT_FIELDS = {"mat", "body", "chain", "link", "alive", "pid"}


@ti.data_oriented
class State:
    """Fixed-capacity sphere state (see module docstring for the fields).

    Parameters
    ----------
    capacity : int
        Maximum number of spheres; ``n`` (host int) is the live count.
    """

    def __init__(self, capacity):
        self.capacity = int(capacity)
        self.n = 0
        cap = self.capacity
        vec = lambda: ti.Vector.field(3, ti.f64)  # noqa: E731
        self.pos, self.vel, self.omega = vec(), vec(), vec()
        self.force, self.torque = vec(), vec()
        self.radius = ti.field(ti.f64)
        self.inv_mass = ti.field(ti.f64)
        self.inv_inertia = ti.field(ti.f64)
        self.mat = ti.field(ti.i32)
        self.body = ti.field(ti.i32)
        self.chain = ti.field(ti.i32)
        self.link = ti.field(ti.i32)
        self.alive = ti.field(ti.i32)
        self.pid = ti.field(ti.i32)
        # Hot data read for every neighbour j in the contact loop lies together in one record per
        # sphere (array of structures: one or two cache lines per neighbour instead of seven).
        # pos and radius first: a listed pair that is apart touches only the first 32 bytes
        ti.root.dense(ti.i, cap).place(self.pos, self.radius, self.vel, self.omega,
                                       self.inv_mass, self.inv_inertia, self.mat, self.alive)
        ti.root.dense(ti.i, cap).place(self.force, self.torque)
        ti.root.dense(ti.i, cap).place(self.body, self.chain, self.link, self.pid)
        m = MAX_MATERIALS
        self.n_materials = 0
        self.E_star = ti.field(ti.f64, shape=(m, m))
        self.G_star = ti.field(ti.f64, shape=(m, m))
        self.beta = ti.field(ti.f64, shape=(m, m))
        self.mu = ti.field(ti.f64, shape=(m, m))
        self.mu_r = ti.field(ti.f64, shape=(m, m))
        self.gamma = ti.field(ti.f64, shape=(m, m))  # zero-initialised: no cohesion

    # ---------------------------------------------------------------- host side
    def upload(self, **arrays):
        """Copy host arrays (length n, the same for all) into the fields; others keep their values.

        Keys are field names of `SPHERE_FIELDS`; vectors are (n, 3). Missing per-sphere keys
        get defaults on first upload: body = chain = link = -1, alive = 1, pid = index.
        """
        lengths = {len(np.asarray(a)) for a in arrays.values()}
        if len(lengths) != 1:
            raise ValueError("upload: arrays of different lengths")
        n = lengths.pop()
        if n > self.capacity:
            raise ValueError(f"upload: {n} spheres exceed capacity {self.capacity}")
        defaults = {"body": -1, "chain": -1, "link": -1, "alive": 1}
        for name, width in SPHERE_FIELDS.items():
            if name in arrays:
                a = np.asarray(arrays[name])
            elif name == "pid":
                a = np.arange(n)
            elif name in defaults:
                a = np.full(n, defaults[name])
            else:
                continue
            dtype = np.int32 if name in _INT_FIELDS else np.float64
            full = np.zeros((self.capacity, 3) if width else self.capacity, dtype=dtype)
            full[:n] = a
            getattr(self, name).from_numpy(full)
        self.n = n

    def append(self, **arrays):
        """Write k new spheres at rows n..n+k-1 (keys as in `upload`, same defaults) and return
        the first new row; n grows by k. Costs one host copy of each field (insertions are rare)."""
        lengths = {len(np.asarray(a)) for a in arrays.values()}
        if len(lengths) != 1:
            raise ValueError("append: arrays of different lengths")
        k = lengths.pop()
        start = self.n
        if start + k > self.capacity:
            raise ValueError(f"append: {start + k} spheres exceed capacity {self.capacity}")
        defaults = {"body": -1, "chain": -1, "link": -1, "alive": 1}
        for name in SPHERE_FIELDS:
            if name in arrays:
                a = np.asarray(arrays[name])
            elif name == "pid":
                a = np.arange(start, start + k)
            elif name in defaults:
                a = np.full(k, defaults[name])
            else:
                continue
            f = getattr(self, name)
            full = f.to_numpy()
            full[start:start + k] = a
            f.from_numpy(full)
        self.n = start + k
        return start

    @ti.kernel
    def _rows(self, n: ti.i32, out: ti.types.ndarray()):
        ti.loop_config(serialize=LOOPS.serial)
        for i in range(n):
            out[i, 0] = ti.cast(self.pid[i], ti.f64)
            out[i, 1] = ti.cast(self.body[i], ti.f64)
            for c in ti.static(range(3)):
                out[i, 2 + c] = self.pos[i][c]
                out[i, 5 + c] = self.vel[i][c]
                out[i, 8 + c] = self.omega[i][c]
            out[i, 11] = ti.cast(self.alive[i], ti.f64)
            out[i, 12] = ti.cast(self.chain[i], ti.f64)

    def rows(self):
        """(n, 13) array of pid, body, pos, vel, omega, alive, chain of the spheres in use, in
        one kernel launch (much faster than one ``to_numpy`` per field)."""
        out = np.empty((self.n, 13), dtype=np.float64)
        if self.n:
            self._rows(self.n, out)
        return out

    def download(self, *names):
        """Return a dict of numpy copies of the live part (first n) of the named fields."""
        return {k: getattr(self, k).to_numpy()[: self.n] for k in names}

    def set_pair_table(self, E_star, G_star, beta, mu, mu_r, gamma=None):
        """Upload the material-pair tables, each an (M, M) symmetric array, M <= MAX_MATERIALS.

        ``gamma`` (surface energy [J/m^2]) defaults to zeros (no cohesion). Use
        `kernels.engine.Engine.set_pair_table` when gamma > 0: the engine must also widen the
        neighbour-list margin by the JKR reach.
        """
        if gamma is None:
            gamma = np.zeros_like(np.asarray(E_star, float))
        if np.any(np.asarray(gamma) < 0.0):
            raise ValueError("gamma: surface energies must be >= 0")
        M = np.asarray(E_star).shape[0]
        if M > MAX_MATERIALS:
            raise ValueError(f"materials: at most {MAX_MATERIALS} supported, got {M}")
        for name, a in (("E_star", E_star), ("G_star", G_star), ("beta", beta), ("mu", mu),
                        ("mu_r", mu_r), ("gamma", gamma)):
            full = np.zeros((MAX_MATERIALS, MAX_MATERIALS))
            full[:M, :M] = a
            getattr(self, name).from_numpy(full)
        self.n_materials = M
