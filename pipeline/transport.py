"""Conveying of one particle on the vibrating deck: the throw-and-slide model.

A second method for the transport speed, beside the DEM bed's (`pipeline.report`): a point
mass on the deck's inclined plane at one deck point, moved by the deck's motion at that point,
with Coulomb friction. It is the classical model of vibratory conveying, and it answers what a
single particle does, without the bed: what the throw is, how long the particle flies, and at
what speed it travels along the deck.

Model (deck axes: s down the slope towards the discharge end, s = (0, cos α, -sin α); n the
plate's normal, n = (0, sin α, cos α); α the inclination [rad]):

* the deck point's acceleration a(t) [m/s²] (stage 1's motion at that point: a translation; the
  plane's tilt changes with rx by its amplitude, ~1e-4 rad on [TLIVS]'s screen, which is
  neglected) gives, per unit mass, the drive along the slope f(t) = g sin α - a·s and the
  normal load N(t) = g cos α + a·n while the particle rests on the plate;
* in contact: sticking while |f| <= μ N, else sliding with dv/dt = f - μ N sign(v) (the same μ
  static and sliding); the particle lifts off when N < 0 (the deck falls away faster than
  gravity's normal component: a throw number Γ = max(-a·n) / (g cos α) > 1);
* in flight: relative motion under f and -N, until its height above the plate returns to 0;
* landing: plastic in the normal direction, with a Coulomb impulse on the slip: the slip
  speed drops by μ times the normal speed at impact, and at most to 0 (Routh's law);
* the speed is the mean relative velocity along the slope over whole periods of the steady
  state (``measure`` periods after ``settle``), the deck's own motion averaging to zero.

Fixed steps of T / ``steps_per_period`` (T the motion's period) with the loads at each step's
middle; events (lift-off, landing, sticking) fall on the step grid, so times are exact to one
step and speeds to about one step's share of a flight (tests/test_transport.py checks them
against the closed forms: sliding on a still incline, the lift-off phase sin ωt = 1/Γ and the
landing of the free-flight equation, and the speed of a sticking particle thrown by a linear
vibration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.motion import DeckMotion

G = 9.81  # [m/s²], as the DEM's gravity
STICKING = 1e4  # [-] a friction coefficient at which the particle never slides in contact


@dataclass(frozen=True)
class Conveying:
    """The periodic steady state of one particle on the deck.

    speed : mean velocity along the slope relative to the deck [m/s] (+ = towards discharge)
    speed_check : the same over the ``measure`` periods before (a steady state: equal)
    throw_number : Γ, peak of the deck's normal acceleration away from the particle over
        g cos α [-]; > 1: the particle is thrown
    flight_share : share of the time in flight [-]
    slide_share : share of the time sliding on the plate [-]
    lift_off_phase : phase ωt [rad] in [0, 2π) of the last lift-off of the steady state, with
        ω = 2π/T; nan when the particle never leaves the plate
    period : T [s]
    """

    speed: float
    speed_check: float
    throw_number: float
    flight_share: float
    slide_share: float
    lift_off_phase: float
    period: float

    @property
    def steady(self) -> bool:
        """The two measuring windows agree (0.1 %, or 1e-6 m/s): a periodic steady state, not a
        particle still speeding up (a slope steeper than the friction holds)."""
        return math.isclose(self.speed, self.speed_check, rel_tol=1e-3, abs_tol=1e-6)


def deck_loads(motion: DeckMotion, point, inclination_rad: float, t) -> tuple[np.ndarray, np.ndarray]:
    """Per unit mass, at times t (n,) [s]: the drive along the slope f = g sin α - a·s and the
    normal load N = g cos α + a·n [m/s²] at deck point ``point`` (3,) [m] (module docstring)."""
    a = motion.steady.point_acceleration(np.atleast_2d(np.asarray(point, float)), np.asarray(t, float))[:, 0, :]
    ca, sa = math.cos(inclination_rad), math.sin(inclination_rad)
    along = a[:, 1] * ca - a[:, 2] * sa
    normal = a[:, 1] * sa + a[:, 2] * ca
    return G * sa - along, G * ca + normal


def convey(drive, load, period: float, mu: float, gravity_normal: float, settle: int = 30,
           measure: int = 10) -> Conveying:
    """Integrate one particle over ``settle + 2 * measure`` periods of the loads ``drive`` f
    and ``load`` N (each (k,) [m/s²], sampled at the middles of k equal steps of one period
    ``period`` [s]); friction coefficient ``mu`` [-], ``gravity_normal`` = g cos α [m/s²] (for
    the throw number); see the module docstring."""
    f = np.asarray(drive, float).tolist()
    n_load = np.asarray(load, float).tolist()
    k = len(f)
    dt = period / k
    contact, v, h, vn, x = True, 0.0, 0.0, 0.0, 0.0
    x_at = {}
    flying = sliding = 0
    lift = math.nan
    for p in range(settle + 2 * measure):
        if p in (settle, settle + measure):
            x_at[p] = x
        last = p >= settle + measure           # the periods measured
        for j in range(k):
            fj, nj = f[j], n_load[j]
            if contact and nj < 0.0:           # the deck falls away: lift-off
                contact, h, vn = False, 0.0, 0.0
                lift = 2.0 * math.pi * j / k
            if contact:
                if v != 0.0 or abs(fj) > mu * nj:
                    sense = math.copysign(1.0, v if v != 0.0 else fj)
                    v_new = v + (fj - mu * nj * sense) * dt
                    # a slip that reverses within the step stops there (it sticks, or slips
                    # back from rest at the next step)
                    v = 0.0 if v * v_new < 0.0 else v_new
                    sliding += last
            else:
                vn -= nj * dt
                h += vn * dt
                v += fj * dt
                flying += last
                if h <= 0.0:                   # lands: plastic, a Coulomb impulse on the slip
                    v = math.copysign(max(abs(v) - mu * abs(vn), 0.0), v)
                    contact, h, vn = True, 0.0, 0.0
            x += v * dt
    span = measure * period
    return Conveying(speed=(x - x_at[settle + measure]) / span,
                     speed_check=(x_at[settle + measure] - x_at[settle]) / span,
                     throw_number=max(gravity_normal - nj for nj in n_load) / gravity_normal,
                     flight_share=flying / (measure * k), slide_share=sliding / (measure * k),
                     lift_off_phase=lift, period=period)


def deck_conveying(motion: DeckMotion, point, inclination_rad: float, mu: float,
                   steps_per_period: int = 2000, settle: int = 30, measure: int = 10) -> Conveying:
    """`convey` at deck point ``point`` (3,) [m] of the steady ``motion``, on a plate inclined
    ``inclination_rad`` [rad], friction ``mu`` [-], ``steps_per_period`` steps per common period
    of the motion."""
    period = motion.period
    t = (np.arange(steps_per_period) + 0.5) * (period / steps_per_period)
    drive, load = deck_loads(motion, point, inclination_rad, t)
    return convey(drive, load, period, mu, G * math.cos(inclination_rad), settle, measure)


def scaled(motion: DeckMotion, factor: float) -> DeckMotion:
    """The same motion with every amplitude multiplied by ``factor`` [-]."""
    from dataclasses import replace

    return replace(motion, amplitude=np.asarray(motion.amplitude, float) * factor)


def amplitude_for_speed(motion: DeckMotion, point, inclination_rad: float, mu: float,
                        speed: float, steps_per_period: int = 2000, low: float = 0.1,
                        high: float = 10.0) -> float | None:
    """The factor [-] on every amplitude of ``motion`` at which `deck_conveying` gives
    ``speed`` [m/s] (the first, scanning up from ``low`` to ``high`` in 5 % steps, then bisected
    to 1e-3); None when no factor in that range reaches it."""
    from scipy.optimize import brentq

    def gap(k):
        return deck_conveying(scaled(motion, k), point, inclination_rad, mu, steps_per_period).speed - speed

    k0, g0 = low, gap(low)
    while k0 < high:
        k1 = min(high, k0 * 1.05)
        g1 = gap(k1)
        if g0 * g1 <= 0.0:
            return float(brentq(gap, k0, k1, xtol=1e-3))
        k0, g0 = k1, g1
    return None
