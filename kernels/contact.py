"""Contact laws as pure Taichi functions of one pair's state (no fields, no loops).

Each law is a ``@ti.func`` that takes the pair's geometry, relative velocity, properties and
history and returns forces and the new history, so it can be tested on one pair in a tiny kernel
and applied to all pairs elsewhere (``kernels.engine``).

Conventions for every function here
-----------------------------------
- ``n`` is the unit contact normal pointing **towards sphere i** (from j, or from the wall, to i).
- ``v_rel`` is the velocity of i's material point at the contact minus j's (or the wall's) there.
- ``delta > 0`` is the overlap [m] (the JKR law also takes a gap, delta < 0, down to -delta_c);
  forces returned act **on i**; j receives the opposite.

References: EDEM help "Hertz-Mindlin (no slip)" and LIGGGHTS 3.8 ``hertz tangential history``
([EDEM], [LIGGGHTS] 3.8 source); Chung & Ooi (2011) Granular Matter 13:643 for the impact benchmarks;
EDEM help "Hertz-Mindlin with JKR" and Johnson, Kendall & Roberts (1971) Proc. R. Soc. A 324:301
for the cohesion law (`jkr_hertz_mindlin`).
"""


import math

import taichi as ti

SQRT_5_6 = math.sqrt(5.0 / 6.0)  # 0.912870929..., EDEM and LIGGGHTS damping constant


def damping_beta(restitution):
    """EDEM damping ratio beta = ln e / sqrt(ln^2 e + pi^2) [-] (negative for e < 1, 0 for e = 1).

    Parameters
    ----------
    restitution : float
        Coefficient of restitution e, 0 < e <= 1 [-].
    """
    if not 0.0 < restitution <= 1.0:
        raise ValueError(f"restitution: {restitution} is not in (0, 1]")
    ln_e = math.log(restitution)
    return ln_e / math.sqrt(ln_e * ln_e + math.pi * math.pi)


def effective_moduli(E_i, nu_i, E_j, nu_j):
    """Effective Young's and shear moduli of a pair [Pa] ([EDEM]).

    1/E* = (1-nu_i^2)/E_i + (1-nu_j^2)/E_j and
    1/G* = 2(2-nu_i)(1+nu_i)/E_i + 2(2-nu_j)(1+nu_j)/E_j  (= (2-nu_i)/G_i + (2-nu_j)/G_j).

    Returns
    -------
    (E_star, G_star) : tuple of float [Pa]
    """
    inv_E = (1.0 - nu_i**2) / E_i + (1.0 - nu_j**2) / E_j
    inv_G = 2.0 * (2.0 - nu_i) * (1.0 + nu_i) / E_i + 2.0 * (2.0 - nu_j) * (1.0 + nu_j) / E_j
    return 1.0 / inv_E, 1.0 / inv_G


@ti.func
def hertz_mindlin(delta, n, v_rel, hist, R_star, m_star, m_slip, E_star, G_star, beta, mu, dt,
                  clamp_normal):
    """EDEM Hertz-Mindlin (no slip) force on i for one step, with tangential history.

    Parameters
    ----------
    delta : f64
        Normal overlap [m], > 0.
    n : vec3
        Unit normal towards i [-].
    v_rel : vec3
        Relative velocity of the contact points, i minus j [m/s].
    hist : vec3
        Tangential spring displacement of the previous step [m] (zero for a new contact).
    R_star, m_star : f64
        Effective radius [m] and mass [kg]: 1/R* = 1/R_i + 1/R_j, 1/m* = 1/m_i + 1/m_j
        (a wall contact uses R* = R_i, m* = m_i).
    m_slip : f64
        Effective mass of the tangential slip [kg], see `slip_damping`.
    E_star, G_star : f64
        Effective moduli [Pa], see `effective_moduli`.
    beta : f64
        ln e / sqrt(ln^2 e + pi^2) [-], see `damping_beta`.
    mu : f64
        Static (Coulomb) friction coefficient [-].
    dt : f64
        Time step [s].
    clamp_normal : i32
        0 (LIGGGHTS default, ``limitForce off``): the damped normal force may turn
        slightly attractive near the end of a contact; the contact then ends when the overlap
        returns to zero and the realised restitution equals the input e. 1: Fn >= 0, which
        raises the realised restitution for small e (e_in 0.1 -> 0.253, docs/verification.md).

    Returns
    -------
    fn : f64
        Signed normal force [N] along n (positive = repulsive), elastic + damping.
    fn_el : f64
        Elastic Hertz part (4/3) E* sqrt(R*) delta^1.5 [N].
    ft : vec3
        Tangential force on i [N] (spring + damping while sticking, Coulomb limit when sliding).
    hist_new : vec3
        Updated tangential displacement [m], in the current tangent plane.

    Notes
    -----
    Sn = 2E* sqrt(R* delta), St = 8G* sqrt(R* delta); damping -2 sqrt(5/6) beta sqrt(S m*) v
    in each direction (EDEM), the tangential one integrated over the step by `slip_damping`.
    The old history is projected into the current tangent plane, then incremented by v_t dt;
    when |St h| > mu |Fn| the spring is reset to the Coulomb limit and damping is dropped
    (LIGGGHTS ``tangential history``).
    """
    sqrt_rd = ti.sqrt(R_star * delta)
    s_n = 2.0 * E_star * sqrt_rd
    s_t = 8.0 * G_star * sqrt_rd
    vn = v_rel.dot(n)
    vt = v_rel - vn * n
    fn_el = (4.0 / 3.0) * E_star * sqrt_rd * delta
    gamma_n = -2.0 * SQRT_5_6 * beta * ti.sqrt(s_n * m_star)
    fn = fn_el - gamma_n * vn
    if clamp_normal:
        fn = ti.max(fn, 0.0)
    ft, h = tangential(hist, n, vt, s_t, beta, m_star, m_slip, mu * ti.abs(fn), dt)
    return fn, fn_el, ft, h


@ti.func
def slip_damping(gamma, m_slip, dt):
    """Tangential damping coefficient [N s/m] that the explicit step can carry.

    EDEM's coefficient gamma = 2 sqrt(5/6) |beta| sqrt(S_t m*) is written with the pair's
    translational mass m*, but the slip at a contact point also turns both spheres: its effective
    mass is m_slip, 1/m_slip = 1/m_i + 1/m_j + c_i^2/I_i + c_j^2/I_j (3.5/m for a solid sphere on
    a wall). Applied explicitly, the damping alone changes the slip velocity by the factor
    1 - x per step, x = gamma dt / m_slip; with x near 1 on each of two contacts (a small sphere
    pinched between the plate and a heavy or adhesive body, loaded far beyond its impact loads)
    the slip and spin reverse at every step for ever, a period-2 limit cycle that the Rayleigh
    step and the Hertz contact time do not see. Here the damping over one step is integrated
    exactly for the slip alone, factor exp(-x): the coefficient becomes
    gamma (1 - exp(-x)) / x, = gamma (1 - x/2 + ...) on resolved contacts (x << 1: the explicit
    law to first order) and never more than m_slip / dt. Up to x = 0.125 (resolved contacts:
    about 0.05 on the bench beds) the factor is its power series (`_slip_series`).

    Parameters
    ----------
    gamma : f64
        EDEM tangential damping coefficient [N s/m], >= 0.
    m_slip : f64
        Effective mass of the contact slip [kg] (see above), > 0.
    dt : f64
        Time step [s].
    """
    x = gamma * dt / m_slip
    factor = _slip_series(x)   # resolved contacts: x about 0.05
    if x > SLIP_SERIES_MAX:
        factor = (1.0 - ti.exp(-x)) / x
    return gamma * factor


SLIP_SERIES_MAX = 0.125   # x up to which `_slip_series` is used (its first term left out: 5e-19)
_SLIP_COEF = [1.0 / math.factorial(k + 1) for k in range(11)]


@ti.func
def _slip_series(x):
    """(1 - exp(-x)) / x = sum over k of (-x)^k / (k + 1)!, k = 0..10, for 0 <= x <= 0.125
    (to the last bits: the series alternates with falling terms; the first left out is below
    5e-19). Evaluated by pairs of terms (Estrin's scheme), so that it waits on four products
    in a row rather than eleven; cheaper than exp and its division, and without the
    cancellation of 1 - exp(-x)."""
    c = ti.static(_SLIP_COEF)
    y = -x
    y2 = y * y
    y4 = y2 * y2
    y8 = y4 * y4
    q0 = (c[0] + c[1] * y) + (c[2] + c[3] * y) * y2
    q1 = (c[4] + c[5] * y) + (c[6] + c[7] * y) * y2
    q2 = (c[8] + c[9] * y) + c[10] * y2
    return (q0 + q1 * y4) + q2 * y8


@ti.func
def tangential(hist, n, vt, s_t, beta, m_star, m_slip, ft_limit, dt):
    """Mindlin tangential force (no slip) with Coulomb sliding: (ft [N], history [m]).

    The shear history is projected into the current tangent plane and incremented by v_t dt;
    force -S_t h - gamma_t v_t while |S_t h| <= ft_limit, else the spring force scaled to the
    Coulomb limit (no damping) and the history reset to match (LIGGGHTS ``tangential history``).
    gamma_t is EDEM's coefficient made stable for the step by `slip_damping` (m_slip [kg]).
    """
    h = hist - hist.dot(n) * n
    h += vt * dt
    gamma_t = slip_damping(-2.0 * SQRT_5_6 * beta * ti.sqrt(s_t * m_star), m_slip, dt)
    ft_spring = -s_t * h
    ft = ft_spring - gamma_t * vt
    # squares compared: the magnitude's square root only for a sliding contact
    if ft_spring.norm_sqr() > ft_limit * ft_limit:
        ft = ft_spring * (ft_limit / ft_spring.norm())
        h = ft * (-1.0 / s_t)
    return ft, h


@ti.func
def rolling_standard(mu_r, fn, r_i, omega_i, inv_inertia_i, dt):
    """EDEM "standard rolling friction" torque on i: tau = -mu_r Fn R_i omega_i/|omega_i| [N m].

    Parameters
    ----------
    mu_r : f64
        Rolling friction coefficient [-].
    fn : f64
        Normal force [N]; only its repulsive part counts.
    r_i : f64
        Distance from i's centre to the contact point [m].
    omega_i : vec3
        Angular velocity of i [rad/s] (its own, not relative).
    inv_inertia_i, dt : f64
        1/I_i [1/(kg m^2)] and time step [s]: the torque is capped at the value that stops the
        spin within this step, so it never reverses the rotation (constant-torque chatter).
        That holds for one contact; the sum over a sphere's contacts is capped by
        `rolling_total`.
    """
    tau = ti.Vector([0.0, 0.0, 0.0])
    w = omega_i.norm()
    if w > 0.0 and fn > 0.0:
        mag = mu_r * fn * r_i
        if inv_inertia_i > 0.0:
            mag = ti.min(mag, w / (inv_inertia_i * dt))
        tau = (-mag / w) * omega_i
    return tau


@ti.func
def rolling_total(tau, omega_i, inv_inertia_i, dt):
    """Sum of the rolling torques on sphere i [N m], capped so that it cannot reverse the spin.

    Each law above caps its own torque at the value that stops the spin within one step; with
    several contacts the capped torques add up and could reverse it. Here the component of the
    total against omega_i is limited to |omega_i| / (dt / I_i), which stops the spin in this step;
    the component across omega_i (the relative model's, from partners spinning otherwise) is
    kept. For the standard model, whose torques all lie along -omega_i, this is the per-contact
    cap applied to the sum. Called by the engine for spheres with two or more rolling contacts.

    Parameters
    ----------
    tau : vec3
        Sum of the contacts' rolling torques on i [N m].
    omega_i : vec3
        Angular velocity of i [rad/s].
    inv_inertia_i, dt : f64
        1/I_i [1/(kg m^2)] (0: not capped) and time step [s].
    """
    out = tau
    w = omega_i.norm()
    if w > 0.0 and inv_inertia_i > 0.0:
        e = omega_i * (1.0 / w)
        along = tau.dot(e)             # < 0: against the spin
        lim = w / (inv_inertia_i * dt)
        if along < -lim:
            out = tau - (along + lim) * e
    return out


@ti.func
def rolling_relative(mu_r, fn_el, R_star, omega_i, omega_j, n, inv_inertia_i, inv_inertia_j, dt):
    """Relative-velocity rolling friction torque on i (LIGGGHTS ``cdt`` / EDEM RVD) [N m].

    tau_i = -mu_r Fn_el R* w_r/|w_r| with w_r the relative angular velocity omega_i - omega_j
    with its torsional component (along n) removed; j receives -tau_i. Capped so it cannot
    reverse w_r within one step (one contact; the sum over a sphere's contacts: `rolling_total`).
    """
    tau = ti.Vector([0.0, 0.0, 0.0])
    w_rel = omega_i - omega_j
    w_r = w_rel - w_rel.dot(n) * n
    w = w_r.norm()
    if w > 0.0 and fn_el > 0.0:
        mag = mu_r * fn_el * R_star
        inv_sum = inv_inertia_i + inv_inertia_j
        if inv_sum > 0.0:
            mag = ti.min(mag, w / (inv_sum * dt))
        tau = (-mag / w) * w_r
    return tau


# ----------------------------------------------------------------------------- JKR cohesion
@ti.func
def jkr_contact_radius(delta, R_star, E_star, gamma):
    """Contact radius a of the EDEM JKR law on its stable branch, and whether the pair interacts.

    Solves delta = a^2/R* - 2 sqrt(pi gamma a / E*) (EDEM "Hertz-Mindlin with JKR") for the
    largest root a. With b = sqrt(a) this is the quartic b^4 - c b - R* delta = 0,
    c = 2 R* sqrt(pi gamma / E*), solved in closed form (Ferrari): the resolvent cubic
    m^3 + R* delta m - c^2/8 = 0 has one real root m > 0 by Cardano (written without
    cancellation for either sign of delta), then b = (sqrt(2m) + sqrt(2c/sqrt(2m) - 2m)) / 2.

    Parameters
    ----------
    delta : f64
        Overlap [m]; negative = gap.
    R_star, E_star : f64
        Effective radius [m] and Young's modulus [Pa].
    gamma : f64
        Surface energy [J/m^2] >= 0; 0 gives the Hertz radius sqrt(R* delta) for delta > 0.

    Returns
    -------
    a : f64
        Contact radius [m] (0 when out of range).
    inside : i32
        1 when delta >= -delta_c (the cubic's discriminant is >= 0, exactly the range where the
        stable branch exists, delta_c = 3 a_c^2 / R*, a_c^3 = pi gamma R*^2 / (4 E*)), else 0.
    """
    c = 2.0 * R_star * ti.sqrt(math.pi * gamma / E_star)
    p = R_star * delta
    h = c * c / 16.0                      # -Q/2 of the cubic m^3 + p m + Q, Q = -c^2/8
    disc = h * h + (p / 3.0) ** 3
    a = 0.0
    inside = 0
    if gamma <= 0.0:  # Hertz: a = sqrt(R* delta) while overlapping
        if delta > 0.0:
            inside = 1
            a = ti.sqrt(p)
    elif disc >= 0.0:
        inside = 1
        u = ti.pow(h + ti.sqrt(disc), 1.0 / 3.0)
        v = -p / (3.0 * u)                 # u v = -p/3
        m = u + v
        if p > 0.0:
            m = 2.0 * h / (u * u + p / 3.0 + v * v)  # = -Q / (u^2 - u v + v^2), no cancellation
        s = ti.sqrt(2.0 * m)
        b = 0.5 * (s + ti.sqrt(ti.max(2.0 * c / s - 2.0 * m, 0.0)))
        a = b * b
    return a, inside


@ti.func
def jkr_hertz_mindlin(delta, n, v_rel, hist, R_star, m_star, m_slip, E_star, G_star, beta, mu,
                      gamma, dt, clamp_normal):
    """EDEM "Hertz-Mindlin with JKR cohesion" force on i for one step (gamma >= 0).

    Same arguments and returns as `hertz_mindlin`, plus ``gamma`` the surface energy [J/m^2];
    ``delta`` may be negative down to -delta_c (the caller checks ``inside``, returned last).

    Notes
    -----
    Normal elastic force (EDEM help, "Hertz-Mindlin with JKR"; Johnson, Kendall & Roberts 1971
    with work of adhesion 2 gamma):

        F_JKR = -4 sqrt(pi gamma E*) a^(3/2) + 4 E* a^3 / (3 R*),
        delta = a^2 / R* - 2 sqrt(pi gamma a / E*),

    one single-valued branch for loading and unloading (no approach/retraction hysteresis:
    EDEM's first JKR model, not "JKR V2"), attractive down to delta = -delta_c,
    delta_c = 3 a_c^2/R*, a_c^3 = pi gamma R*^2/(4 E*), where the force jumps from
    -(5/3) pi gamma R* to zero. gamma = 0 is Hertz-Mindlin (equal to `hertz_mindlin` up to
    rounding; the engine uses `hertz_mindlin` itself when no pair is cohesive). Its minimum
    (force-controlled pull-off) is
    -3 pi gamma R* = -(3/2) pi (2 gamma) R*; EDEM's help page prints "(3/2) pi gamma R*", which
    does not follow from its own equations (its "8/9 f_c" at delta = 0 does: f_c = 3 pi gamma R*).

    Damping and tangential spring as in `hertz_mindlin` with the JKR contact radius a in place
    of the Hertz radius sqrt(R* delta): S_n = 2 E* a, S_t = 8 G* a. Coulomb limit
    mu |Fn + f_c| with f_c = 3 pi gamma R*: EDEM bases its JKR friction on "the positive
    repulsive part of the JKR normal force" (the stored help page is cut off before the
    formula); F_JKR + f_c (= F_JKR + 2 x EDEM's printed pull-off) is >= 0 on the whole curve
    and 0 for gamma = 0, so it is taken here. (Thornton 1991, J. Phys. D 24:1942, uses
    mu (F + 2 f_c), a larger limit.) The returned ``fn_el`` is the load F_JKR + f_c >= 0, used
    by the rolling-friction laws; ``fn`` is the net force.
    With ``clamp_normal`` the damped force is never more attractive than F_JKR itself.
    """
    a, inside = jkr_contact_radius(delta, R_star, E_star, gamma)
    a32 = a * ti.sqrt(a)
    f_jkr = (-4.0 * ti.sqrt(math.pi * gamma * E_star) * a32
             + 4.0 * E_star * a * a * a / (3.0 * R_star))
    f_c = 3.0 * math.pi * gamma * R_star
    s_n = 2.0 * E_star * a
    s_t = 8.0 * G_star * a
    vn = v_rel.dot(n)
    vt = v_rel - vn * n
    gamma_n = -2.0 * SQRT_5_6 * beta * ti.sqrt(s_n * m_star)
    fn = f_jkr - gamma_n * vn
    if clamp_normal:
        fn = ti.max(fn, ti.min(f_jkr, 0.0))
    ft, h = tangential(hist, n, vt, s_t, beta, m_star, m_slip, mu * ti.abs(fn + f_c), dt)
    return fn, f_jkr + f_c, ft, h, inside


def jkr_closed_form(a, R_star, E_star, gamma):
    """Host closed form of the JKR curve parametrised by the contact radius (for tests/tables).

    Returns (delta [m], F [N]) with delta = a^2/R* - 2 sqrt(pi gamma a/E*) and
    F = -4 sqrt(pi gamma E*) a^1.5 + 4 E* a^3/(3 R*) (see `jkr_hertz_mindlin`).
    """
    delta = a * a / R_star - 2.0 * math.sqrt(math.pi * gamma * a / E_star)
    force = (-4.0 * math.sqrt(math.pi * gamma * E_star) * a**1.5
             + 4.0 * E_star * a**3 / (3.0 * R_star))
    return delta, force


def jkr_reach(R_star, E_star, gamma):
    """Largest gap with a JKR force, delta_c = 3 a_c^2 / R*, a_c^3 = pi gamma R*^2/(4 E*) [m]
    (the minimum of delta(a), where d delta/da = 0); 0 for gamma = 0."""
    if gamma <= 0.0:
        return 0.0
    a_c = (math.pi * gamma * R_star**2 / (4.0 * E_star)) ** (1.0 / 3.0)
    return 3.0 * a_c * a_c / R_star


# ----------------------------------------------------------------------------- lanes of pairs
# The CPU pair sweep evaluates its contacts LANES at a time: each quantity of a pair is a
# vector of LANES values (one per pair), each vector of a pair a 3 x LANES matrix (column l:
# pair l). Element-wise code of that form compiles to the CPU's vector instructions (LLVM's SLP
# vectoriser), which the pair-at-a-time law does not get: its square roots and divisions then
# run LANES at once. The lane functions below compute each pair's results by the operations of
# the one-pair laws above, in the same order, so they give the same bits; a branch of those
# laws becomes a select between both sides.
LANES = 4


@ti.func
def lane_dot(A, B):
    """Per-lane dot product of two 3 x LANES matrices: a LANES vector."""
    return ti.Vector([(A[0, l] * B[0, l] + A[1, l] * B[1, l]) + A[2, l] * B[2, l]
                      for l in ti.static(range(LANES))])


@ti.func
def lane_cross(A, B):
    """Per-lane cross product A x B of two 3 x LANES matrices."""
    return ti.Matrix([[A[(c + 1) % 3, l] * B[(c + 2) % 3, l] - A[(c + 2) % 3, l] * B[(c + 1) % 3, l]
                       for l in ti.static(range(LANES))] for c in ti.static(range(3))])


@ti.func
def lane_scale(s, A):
    """Column l of A times s[l] (s: LANES vector, A: 3 x LANES)."""
    return ti.Matrix([[s[l] * A[c, l] for l in ti.static(range(LANES))]
                      for c in ti.static(range(3))])


@ti.func
def lane_select(mask, A, B):
    """Column l of A where mask[l], else of B."""
    return ti.Matrix([[ti.select(mask[l], A[c, l], B[c, l]) for l in ti.static(range(LANES))]
                      for c in ti.static(range(3))])


@ti.func
def hertz_mindlin_lanes(delta, n, v_rel, hist, R_star, m_star, m_slip, E_star, G_star, beta, mu,
                        dt, clamp_normal):
    """`hertz_mindlin` for LANES pairs: LANES vectors for its scalars, 3 x LANES matrices for
    its vectors (``dt`` and ``clamp_normal`` shared). Same returns, in lanes."""
    sqrt_rd = ti.sqrt(R_star * delta)
    s_n = 2.0 * E_star * sqrt_rd
    s_t = 8.0 * G_star * sqrt_rd
    vn = lane_dot(v_rel, n)
    vt = v_rel - lane_scale(vn, n)
    fn_el = (4.0 / 3.0) * E_star * sqrt_rd * delta
    gamma_n = -2.0 * SQRT_5_6 * beta * ti.sqrt(s_n * m_star)
    fn = fn_el - gamma_n * vn
    if clamp_normal:
        fn = ti.max(fn, 0.0)
    # `tangential`
    h = hist - lane_scale(lane_dot(hist, n), n)
    h += vt * dt
    gamma = -2.0 * SQRT_5_6 * beta * ti.sqrt(s_t * m_star)
    # `slip_damping`
    x = gamma * dt / m_slip
    factor = _slip_series(x)
    if (x > SLIP_SERIES_MAX).any():   # unresolved contacts only: exp for those lanes
        for l in ti.static(range(LANES)):
            if x[l] > SLIP_SERIES_MAX:
                factor[l] = (1.0 - ti.exp(-x[l])) / x[l]
    gamma_t = gamma * factor
    ft_spring = -lane_scale(s_t, h)
    ft = ft_spring - lane_scale(gamma_t, vt)
    ft_limit = mu * ti.abs(fn)
    spring2 = lane_dot(ft_spring, ft_spring)
    sliding = spring2 > ft_limit * ft_limit
    ft = lane_select(sliding, lane_scale(ft_limit / ti.sqrt(spring2), ft_spring), ft)
    h = lane_select(sliding, lane_scale(-1.0 / s_t, ft), h)
    return fn, fn_el, ft, h


@ti.func
def rolling_standard_lanes(mu_r, fn, r_i, omega_i, inv_inertia_i, dt):
    """`rolling_standard` for LANES pairs (omega_i: 3 x LANES)."""
    w = ti.sqrt(lane_dot(omega_i, omega_i))
    mag = mu_r * fn * r_i
    mag = ti.select(inv_inertia_i > 0.0, ti.min(mag, w / (inv_inertia_i * dt)), mag)
    return lane_scale(ti.select((w > 0.0) & (fn > 0.0), -mag / w, 0.0), omega_i)


@ti.func
def rolling_relative_lanes(mu_r, fn_el, R_star, omega_i, omega_j, n, inv_inertia_i,
                           inv_inertia_j, dt):
    """`rolling_relative` for LANES pairs (omega_i, omega_j, n: 3 x LANES)."""
    w_rel = omega_i - omega_j
    w_r = w_rel - lane_scale(lane_dot(w_rel, n), n)
    w = ti.sqrt(lane_dot(w_r, w_r))
    mag = mu_r * fn_el * R_star
    inv_sum = inv_inertia_i + inv_inertia_j
    mag = ti.select(inv_sum > 0.0, ti.min(mag, w / (inv_sum * dt)), mag)
    return lane_scale(ti.select((w > 0.0) & (fn_el > 0.0), -mag / w, 0.0), w_r)
