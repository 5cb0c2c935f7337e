"""Vibratory conveying of a single particle: a point mass with Coulomb friction on the moving
inclined deck, an independent estimate of the transport speed the DEM beds reach.

The classic sliding-and-throw model of vibratory conveyors (e.g. Sloot & Kruyt, Powder Technol.
87 (1996) 203): the particle follows the deck while the contact can push and holds by friction,
slides when the friction it needs exceeds mu N, and flies when the deck would have to pull it
down (N < 0). It lands without bounce (normal restitution 0) and the landing impulse brakes its
tangential slip by Coulomb's law (|dv_t| <= mu |v_n|). Rolling, the bed and the particle's
size are left out: a bed of rolling roots is not a point mass, so the model bounds rather than
reproduces the DEM (docs/studies/tlivs.md).

Frame: the deck's plate frame at the deck point -- t down the incline (0, cos a, -sin a), n the
plate's outward normal (0, sin a, cos a) (docs/conventions.md); velocities relative to the deck.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Conveying:
    """Result of :func:`conveying_speed`.

    speed : mean tangential velocity relative to the deck, down the incline [m/s]
    throw_number : peak normal deck acceleration over g cos a [-] (> 1: the particle flies)
    flight_share : share of the time in flight [-]
    deck_speed : peak tangential deck velocity [m/s]
    """

    speed: float
    throw_number: float
    flight_share: float
    deck_speed: float


def plate_axes(inclination_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(t, n): unit vectors down the incline and normal to the plate [-], world frame."""
    a = math.radians(inclination_deg)
    return np.array([0.0, math.cos(a), -math.sin(a)]), np.array([0.0, math.sin(a), math.cos(a)])


def conveying_speed(motion, point, inclination_deg: float, mu: float, g: float = 9.81,
                    cycles: int = 120, steps_per_cycle: int = 2000, settle_cycles: int = 40) -> Conveying:
    """Mean transport speed of a point mass on the deck point ``point`` [m] moving with
    ``motion`` (a `pipeline.motion.DeckMotion`), plate inclined ``inclination_deg`` [deg],
    friction coefficient ``mu`` [-], gravity ``g`` [m/s^2] along -z.

    Semi-implicit Euler in the deck frame, ``steps_per_cycle`` steps per period of the motion's
    dominant frequency; the speed is averaged over ``cycles`` periods after ``settle_cycles``.
    A still deck (no frequency) uses a period of 1 s.
    """
    f = motion.dominant_frequency_hz if motion.frequency_hz.size else 1.0
    dt = 1.0 / (f * steps_per_cycle)
    n_steps = (cycles + settle_cycles) * steps_per_cycle
    time = np.arange(n_steps) * dt
    t_hat, n_hat = plate_axes(inclination_deg)
    p = np.asarray(point, float).reshape(1, 3)
    acc = motion.point_acceleration(p, time)[:, 0, :]
    vel = motion.point_velocity(p, time)[:, 0, :]
    a_t, a_n = acc @ t_hat, acc @ n_hat
    g_t, g_n = g * math.sin(math.radians(inclination_deg)), -g * math.cos(math.radians(inclination_deg))
    v_t, v_n, gap = 0.0, 0.0, 0.0
    speeds = np.empty(n_steps)
    flying = np.zeros(n_steps, bool)
    for k in range(n_steps):
        load = a_n[k] - g_n                     # N/m the contact must give to follow the deck
        if gap <= 0.0 and v_n <= 0.0 and load >= 0.0:
            v_n, gap = 0.0, 0.0
            drive = g_t - a_t[k]                # relative tangential acceleration without friction
            if v_t == 0.0 and abs(drive) <= mu * load:
                pass                            # sticks: static friction holds it
            else:
                s = math.copysign(1.0, v_t if v_t != 0.0 else drive)
                v_new = v_t + (drive - s * mu * load) * dt
                v_t = 0.0 if v_new * s < 0.0 else v_new    # friction stops the slip, never reverses it
        else:
            flying[k] = True
            v_t += (g_t - a_t[k]) * dt
            v_n += (g_n - a_n[k]) * dt
            gap += v_n * dt
            if gap <= 0.0:                      # lands: no bounce, Coulomb impulse on the slip
                brake = mu * abs(v_n)
                v_t = 0.0 if abs(v_t) <= brake else v_t - math.copysign(brake, v_t)
                v_n, gap = 0.0, 0.0
        speeds[k] = v_t
    keep = slice(settle_cycles * steps_per_cycle, None)
    throw = float(np.max(a_n) / (g * math.cos(math.radians(inclination_deg))))
    return Conveying(speed=float(np.mean(speeds[keep])), throw_number=throw,
                     flight_share=float(np.mean(flying[keep])),
                     deck_speed=float(np.max(np.abs(vel @ t_hat))))
