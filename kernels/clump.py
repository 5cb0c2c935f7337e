"""Rigid multi-sphere clumps: gather member loads, integrate the body, scatter the members.

Storage (flat, JAX-MD style), all in :class:`ClumpFields`:

* templates ``t``: ``tpl_offset[t]``, ``tpl_count[t]`` index the member arrays
  ``member_pos`` (member centre in the body's principal frame relative to the centre of
  mass [m]) and ``member_radius`` [m]; filled from ``pipeline.templates.ClumpTemplate``
  (``principal_positions``, ``radii``).
* bodies ``b`` (live count ``count[None]``): centre ``X`` [m], velocity ``V`` [m/s],
  orientation quaternion ``q`` = (w, x, y, z) (body/principal frame -> world), world
  angular momentum ``L`` [kg m^2/s], angular velocity ``omega`` [rad/s] (derived),
  ``mass`` [kg], principal ``inertia`` [kg m^2] (3,), ``template`` id, ``first``: body
  b's member k is sphere ``sphere_of[first[b] + k]`` of the engine's sphere arrays.
  ``F``, ``T``: the last gathered force [N] and torque about X [N m] (diagnostics).

One step (``integrate_clumps``), after contacts/bonds have filled the member
``force``/``torque`` (torque about the sphere centre) and *without* gravity on members:

1. gather:  F = sum_i F_i + M g,   T = sum_i [T_i + (x_i - X) x F_i]
2. translation (semi-implicit Euler): V += F/M dt, X += V dt
3. rotation: L += T dt (world frame, exact for torque-free motion), then the orientation
   is advanced by an exact rotation, q <- exp(w dt) q (left multiplication: w is a world
   vector), where w = R I^-1 R^T L.  ``order = 1`` evaluates w at the old orientation
   (the issue's scheme, first order in dt).  ``order = 2`` (default) evaluates w at the
   half-step orientation q* = exp(w(q) dt/2) q -- an explicit midpoint rule for
   dq/dt = 1/2 w(q) q at L fixed, second order in dt for the same cost of one extra
   3x3 product; tests/test_clump.py measures both orders (energy error ratio at dt and
   dt/2 ~ 2 vs ~ 4).  L is never touched by the orientation update, so the world
   angular momentum is conserved exactly in torque-free motion with either scheme.
4. scatter: x_i = X + R p_i, v_i = V + w x (R p_i), omega_i = w, with w = R I^-1 R^T L at
   the new orientation.

Results do not depend on the thread count: each body gathers its own members in a fixed
order (no float atomics).

Periodic width (`wrap_clumps_func`, called by the engine at each neighbour-list build): the
centre X is wrapped into [x0, x0 + W) in x and the members are shifted with it, so a clump
straddling the boundary keeps its shape (members at X + R p_i, some of them beyond the
boundary).
"""


import math

import numpy as np
import taichi as ti
from kernels import LOOPS

vec3 = ti.types.vector(3, ti.f64)
vec4 = ti.types.vector(4, ti.f64)
mat3 = ti.types.matrix(3, 3, ti.f64)


class ClumpFields:
    """Fixed-capacity Taichi fields for clumps (see the module docstring).

    Parameters
    ----------
    max_bodies : int
        Capacity of the body arrays.
    max_templates : int
        Capacity of the template index arrays.
    max_members : int
        Capacity of the flat template member arrays (sum of template sizes).
    max_slots : int
        Capacity of ``sphere_of`` (sum over bodies of their member count).
    """

    def __init__(self, max_bodies: int, max_templates: int, max_members: int, max_slots: int):
        nb = max(1, max_bodies)
        self.count = ti.field(ti.i32, shape=())
        self.X = ti.Vector.field(3, ti.f64, nb)
        self.V = ti.Vector.field(3, ti.f64, nb)
        self.q = ti.Vector.field(4, ti.f64, nb)
        self.L = ti.Vector.field(3, ti.f64, nb)
        self.omega = ti.Vector.field(3, ti.f64, nb)
        self.F = ti.Vector.field(3, ti.f64, nb)
        self.T = ti.Vector.field(3, ti.f64, nb)
        self.mass = ti.field(ti.f64, nb)
        self.inertia = ti.Vector.field(3, ti.f64, nb)
        self.template = ti.field(ti.i32, nb)
        self.first = ti.field(ti.i32, nb)
        self.tpl_offset = ti.field(ti.i32, max(1, max_templates))
        self.tpl_count = ti.field(ti.i32, max(1, max_templates))
        self.member_pos = ti.Vector.field(3, ti.f64, max(1, max_members))
        self.member_radius = ti.field(ti.f64, max(1, max_members))
        self.sphere_of = ti.field(ti.i32, max(1, max_slots))

    def set_templates(self, positions, radii) -> None:
        """Upload templates: ``positions[t]`` (n_t, 3) in the principal frame [m], ``radii[t]`` (n_t,)."""
        counts = np.array([len(r) for r in radii], dtype=np.int32)
        offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
        _put(self.tpl_offset, offsets)
        _put(self.tpl_count, counts)
        _put(self.member_pos, np.concatenate(positions, axis=0))
        _put(self.member_radius, np.concatenate(radii))

    def set_bodies(self, template, mass, inertia, X, V, q, omega, first, sphere_of) -> None:
        """Upload bodies; ``omega`` [rad/s] (world) is converted to L = R I R^T omega.

        Parameters
        ----------
        template : (nb,) int; mass : (nb,) [kg]; inertia : (nb, 3) principal [kg m^2];
        X, V : (nb, 3) [m], [m/s]; q : (nb, 4) (w, x, y, z); omega : (nb, 3) [rad/s];
        first : (nb,) int; sphere_of : (slots,) int sphere indices.
        """
        q = np.asarray(q, float)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        inertia = np.asarray(inertia, float)
        omega = np.asarray(omega, float)
        ang = np.empty_like(omega)
        for b in range(len(q)):
            r = _rot_np(q[b])
            ang[b] = r @ (inertia[b] * (r.T @ omega[b]))
        self.count[None] = len(q)
        _put(self.template, np.asarray(template, np.int32))
        _put(self.mass, np.asarray(mass, float))
        _put(self.inertia, inertia)
        _put(self.X, np.asarray(X, float))
        _put(self.V, np.asarray(V, float))
        _put(self.q, q)
        _put(self.L, ang)
        _put(self.omega, omega)
        _put(self.first, np.asarray(first, np.int32))
        _put(self.sphere_of, np.asarray(sphere_of, np.int32))


def _put(f, a: np.ndarray) -> None:
    buf = f.to_numpy()
    buf[: len(a)] = a
    f.from_numpy(buf)


def _rot_np(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# ------------------------------------------------------------------------------ quaternions
@ti.func
def quat_mul(a: vec4, b: vec4) -> vec4:
    """Hamilton product a b of quaternions (w, x, y, z)."""
    return vec4(
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    )


@ti.func
def quat_exp(rotvec: vec3) -> vec4:
    """Unit quaternion of the rotation by angle |rotvec| about rotvec (exact)."""
    angle = rotvec.norm()
    half = 0.5 * angle
    # sin(half)/angle -> 1/2 as angle -> 0 (series avoids 0/0)
    s = 0.5 - angle * angle / 48.0
    if angle > 1e-6:
        s = ti.sin(half) / angle
    return vec4(ti.cos(half), s * rotvec[0], s * rotvec[1], s * rotvec[2])


@ti.func
def quat_to_mat(q: vec4) -> mat3:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return mat3(
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    )


@ti.func
def world_omega(q: vec4, inertia: vec3, L: vec3) -> vec3:
    """w = R I^-1 R^T L [rad/s] for principal moments ``inertia``."""
    r = quat_to_mat(q)
    return r @ ((r.transpose() @ L) / inertia)


# ------------------------------------------------------------------------------ the step
@ti.func
def _gather(cf: ti.template(), b, pos: ti.template(), force: ti.template(), torque: ti.template(),
            gravity: vec3):
    f = cf.mass[b] * gravity
    t = vec3(0.0, 0.0, 0.0)
    n = cf.tpl_count[cf.template[b]]
    for k in range(n):
        i = cf.sphere_of[cf.first[b] + k]
        f += force[i]
        t += torque[i] + (pos[i] - cf.X[b]).cross(force[i])
    cf.F[b] = f
    cf.T[b] = t


@ti.func
def _scatter(cf: ti.template(), b, pos: ti.template(), vel: ti.template(), omega: ti.template()):
    r = quat_to_mat(cf.q[b])
    w = cf.omega[b]
    base = cf.tpl_offset[cf.template[b]]
    n = cf.tpl_count[cf.template[b]]
    for k in range(n):
        i = cf.sphere_of[cf.first[b] + k]
        arm = r @ cf.member_pos[base + k]
        pos[i] = cf.X[b] + arm
        vel[i] = cf.V[b] + w.cross(arm)
        omega[i] = w


@ti.func
def clump_step(cf: ti.template(), pos: ti.template(), vel: ti.template(), omega: ti.template(),
               force: ti.template(), torque: ti.template(), dt: ti.f64, gravity: vec3,
               order: ti.template()):
    """Gather, integrate and scatter every live clump (ti.func: call inside a kernel)."""
    for b in range(cf.count[None]):
        clump_step_one(cf, b, pos, vel, omega, force, torque, dt, gravity, order)


@ti.func
def clump_step_one(cf: ti.template(), b, pos: ti.template(), vel: ti.template(),
                   omega: ti.template(), force: ti.template(), torque: ti.template(), dt: ti.f64,
                   gravity: vec3, order: ti.template()):
    """Clump b's part of `clump_step`."""
    _gather(cf, b, pos, force, torque, gravity)
    # translation, semi-implicit Euler like the free spheres
    cf.V[b] = cf.V[b] + cf.F[b] / cf.mass[b] * dt
    cf.X[b] = cf.X[b] + cf.V[b] * dt
    # rotation: world angular momentum, then an exact rotation of the orientation
    cf.L[b] = cf.L[b] + cf.T[b] * dt
    q0 = cf.q[b]
    w = world_omega(q0, cf.inertia[b], cf.L[b])
    if ti.static(order == 2):
        qh = quat_mul(quat_exp(0.5 * dt * w), q0)
        w = world_omega(qh, cf.inertia[b], cf.L[b])
    q1 = quat_mul(quat_exp(dt * w), q0)
    q1 = q1 / q1.norm()  # remove round-off drift of |q|
    cf.q[b] = q1
    cf.omega[b] = world_omega(q1, cf.inertia[b], cf.L[b])
    _scatter(cf, b, pos, vel, omega)


@ti.func
def wrap_clumps_func(cf: ti.template(), pos: ti.template(), x0, W):
    """Wrap every clump's centre x into [x0, x0 + W) and shift its members by the same amount
    [m] (ti.func: call inside a kernel). A centre already inside is left bit for bit."""
    ti.loop_config(serialize=LOOPS.serial)
    for b in range(cf.count[None]):
        wrap_clump(cf, pos, b, x0, W)


@ti.func
def wrap_clump(cf: ti.template(), pos: ti.template(), b, x0, W):
    """`wrap_clumps_func` for clump b."""
    x = cf.X[b][0]
    shift = -W * ti.floor((x - x0) / W)
    if shift != 0.0:
        cf.X[b][0] = x + shift
        for k in range(cf.tpl_count[cf.template[b]]):
            i = cf.sphere_of[cf.first[b] + k]
            pos[i][0] = pos[i][0] + shift


@ti.kernel
def integrate_clumps(cf: ti.template(), pos: ti.template(), vel: ti.template(), omega: ti.template(),
                     force: ti.template(), torque: ti.template(), dt: ti.f64, gravity: vec3,
                     order: ti.template()):
    """One time step of all clumps (module docstring, steps 1-4).

    Parameters
    ----------
    cf : ClumpFields
    pos, vel, omega : ti.Vector.field(3, f64), per sphere
        Overwritten for clump members [m], [m/s], [rad/s].
    force, torque : ti.Vector.field(3, f64), per sphere
        Member loads from contacts and bonds [N], [N m about the sphere centre]; gravity
        must NOT be included for members (it is applied here at the centre of mass).
    dt : float
        Time step [s].
    gravity : vector(3)
        [m/s^2].
    order : int (compile-time)
        1 or 2, orientation scheme (module docstring).
    """
    clump_step(cf, pos, vel, omega, force, torque, dt, gravity, order)


@ti.kernel
def clump_rows(cf: ti.template(), n: ti.i32, out: ti.types.ndarray()):
    """Rows X, V, omega of the first n clumps into out (n, 9), in one launch (output, checks)."""
    ti.loop_config(serialize=LOOPS.serial)
    for b in range(n):
        for c in ti.static(range(3)):
            out[b, c] = cf.X[b][c]
            out[b, 3 + c] = cf.V[b][c]
            out[b, 6 + c] = cf.omega[b][c]


@ti.kernel
def lowest_centre(cf: ti.template(), n: ti.i32) -> ti.f64:
    """The lowest centre height z of the first n clumps [m] (the largest f64 for none): one
    launch, where reading every centre to the host would cost several (it is asked after every
    batch of steps)."""
    z = math.inf
    ti.loop_config(serialize=LOOPS.serial)
    for b in range(n):
        ti.atomic_min(z, cf.X[b][2])
    return z


@ti.kernel
def scatter_clumps(cf: ti.template(), pos: ti.template(), vel: ti.template(), omega: ti.template()):
    """Place every clump's members from the body state (initialisation, after a restart)."""
    for b in range(cf.count[None]):
        cf.omega[b] = world_omega(cf.q[b], cf.inertia[b], cf.L[b])
        _scatter(cf, b, pos, vel, omega)


@ti.kernel
def remap_clumps(cf: ti.template(), new_index: ti.template(), n_slots: ti.i32):
    """After the engine re-orders its spheres (``new_index[old] = new``), follow them."""
    ti.loop_config(serialize=LOOPS.serial)
    for k in range(n_slots):
        cf.sphere_of[k] = new_index[cf.sphere_of[k]]


@ti.kernel
def clump_kinetic_energy(cf: ti.template()) -> ti.f64:
    """Sum over clumps of 1/2 M V.V + 1/2 omega.L [J] (diagnostics, e.g. energy checks)."""
    e = 0.0
    for b in range(cf.count[None]):
        e += 0.5 * cf.mass[b] * cf.V[b].dot(cf.V[b]) + 0.5 * cf.omega[b].dot(cf.L[b])
    return e
