"""The point-mass conveying model against closed forms: sliding down a still incline, no drift on
a level deck shaken along itself, mirror symmetry of the sense of an elliptical motion, and the
throw number of a normal oscillation."""

import math

import numpy as np
import pytest

from pipeline.conveying import conveying_speed
from pipeline.motion import DeckMotion

G = 9.81


def harmonic(freq, **dofs):
    """DeckMotion of one frequency; dofs = {name: (amplitude, phase)}."""
    return DeckMotion.from_harmonics([{"dof": k, "amplitude": a, "frequency_hz": freq, "phase_rad": p}
                                      for k, (a, p) in dofs.items()])


@pytest.mark.parametrize("mu", [0.1, 0.5])
def test_still_incline_sticks_or_slides_at_g_sin_minus_mu_g_cos(mu):
    """Still deck at 15 deg: mu = 0.5 > tan 15 deg holds the particle; mu = 0.1 lets it slide
    with a = g (sin a - mu cos a), so its mean speed over [1 s, 4 s] is a x 2.5 s."""
    a = math.radians(15)
    r = conveying_speed(DeckMotion.still(), [0, 0, 0], 15.0, mu, cycles=3, settle_cycles=1,
                        steps_per_cycle=4000)
    expected = max(0.0, G * (math.sin(a) - mu * math.cos(a))) * 2.5
    assert r.speed == pytest.approx(expected, rel=1e-3, abs=1e-12)
    assert r.flight_share == 0.0


def test_level_deck_shaken_along_itself_does_not_convey():
    """A level deck moving y = A cos(wt), A w^2 = 4 mu g (the particle slides each half cycle):
    by symmetry no net transport. What remains is the time-stepping error, which depends on
    where the steps fall in the cycle: about 1e-3 of the deck's peak speed at 2000 steps per
    cycle, 5e-4 at 8000, ~1e-17 at 4000 (the two half cycles then mirror step for step)."""
    f, mu = 20.0, 0.4
    A = 4 * mu * G / (2 * math.pi * f) ** 2
    coarse, fine = (conveying_speed(harmonic(f, y=(A, 0.0)), [0, 0, 0], 0.0, mu, steps_per_cycle=k)
                    for k in (2000, 8000))
    assert coarse.deck_speed == pytest.approx(A * 2 * math.pi * f, rel=1e-6)
    assert abs(coarse.speed) < 2e-3 * coarse.deck_speed
    assert abs(fine.speed) < 1e-3 * coarse.deck_speed


def test_mirrored_elliptical_motion_conveys_the_other_way():
    """On a level deck an elliptical y-z motion and its mirror image y -> -y convey at opposite
    speeds (same magnitude, to 1e-9 of it); the sense of rotation sets the direction."""
    f, mu = 25.0, 0.5
    w = 2 * math.pi * f
    A = 2.0 * G / w**2                                   # throw number 2
    fwd = conveying_speed(harmonic(f, y=(A, math.pi / 2), z=(A, 0.0)), [0, 0, 0], 0.0, mu)
    back = conveying_speed(harmonic(f, y=(A, -math.pi / 2), z=(A, 0.0)), [0, 0, 0], 0.0, mu)
    assert abs(fwd.speed) > 0.05 * fwd.deck_speed
    assert back.speed == pytest.approx(-fwd.speed, rel=1e-9)


def test_throw_number_of_a_normal_oscillation():
    """z = A cos(wt) on a 15 deg deck: the normal acceleration A w^2 cos a over g cos a gives
    Gamma = A w^2 / g; the particle flies part of each cycle."""
    f, A = 46.6, 2.0e-4
    r = conveying_speed(harmonic(f, z=(A, 0.0)), [0, 0, 0], 15.0, 0.5, cycles=2, settle_cycles=0)
    assert r.throw_number == pytest.approx(A * (2 * math.pi * f) ** 2 / G, rel=1e-5)
    assert 0.0 < r.flight_share < 1.0
