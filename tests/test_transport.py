"""The throw-and-slide model of one particle (pipeline/transport.py) against closed forms."""

import math

import numpy as np
from scipy.optimize import brentq

from pipeline.transport import G, convey

K = 4000                     # steps per period
F_HZ = 46.6
W = 2.0 * math.pi * F_HZ
T = 1.0 / F_HZ


def _mid():
    return (np.arange(K) + 0.5) * (T / K)


def _linear_loads(alpha, a_s, a_n, phase=0.0):
    """Loads of a deck point vibrating along s by a_s cos(wt + phase) and along n by
    a_n cos(wt + phase) (displacements [m]; accelerations -w^2 times them)."""
    c = np.cos(W * _mid() + phase)
    return G * math.sin(alpha) + W**2 * a_s * c, G * math.cos(alpha) - W**2 * a_n * c


def test_still_incline_slides_at_the_closed_form_rate_or_sticks():
    """No vibration: with mu < tan(alpha) the particle slides with g (sin a - mu cos a), exactly
    (constant loads); with mu > tan(alpha) it stays."""
    alpha, mu = math.radians(25.0), 0.3
    f, n = _linear_loads(alpha, 0.0, 0.0)
    r = convey(f, n, T, mu, G * math.cos(alpha), settle=2, measure=3)
    acc = G * (math.sin(alpha) - mu * math.cos(alpha))
    # mean speed over periods 5..8 (t from 5T to 8T) of uniform acceleration from rest
    # x is summed from the step-end velocities: exact to a step over the time (4e-5)
    assert math.isclose(r.speed, acc * 6.5 * T, rel_tol=1e-4)
    assert math.isclose(r.speed_check, acc * 3.5 * T, rel_tol=1e-4)
    assert r.flight_share == 0.0 and r.slide_share == 1.0 and math.isnan(r.lift_off_phase)
    assert not r.steady
    still = convey(*_linear_loads(alpha, 0.0, 0.0), T, 0.5, G * math.cos(alpha))
    assert still.speed == 0.0 and still.slide_share == 0.0


def _landing(a_n, g_n, t0):
    """Closed form of a throw from a plate moving normally by a_n cos(wt) under gravity g_n
    normal to it: lift-off at t0 with the plate's velocity; the landing time t1 solves
    z_p(t1) = z_plate(t1) (brentq on the first sign change of the gap after t0)."""
    z = lambda t: a_n * math.cos(W * t)                          # noqa: E731
    v0 = -a_n * W * math.sin(W * t0)
    gap = lambda t: z(t0) + v0 * (t - t0) - 0.5 * g_n * (t - t0) ** 2 - z(t)   # noqa: E731
    ts = t0 + np.linspace(1e-6, 1.5 * T, 20000)
    g = np.array([gap(t) for t in ts])
    first = np.flatnonzero((g[:-1] > 0) & (g[1:] <= 0))[0]
    return brentq(gap, ts[first], ts[first + 1], xtol=1e-14)


def _lift_off(gamma):
    """wt0 in [0, 2 pi) where the plate's downward acceleration reaches the normal gravity:
    cos(wt0) = 1/Gamma, with the plate above its rest and still rising."""
    return 2.0 * math.pi - math.acos(1.0 / gamma)


def test_lift_off_at_one_over_gamma_and_landing_of_the_flight_equation():
    """A horizontal plate vibrating normally with throw number Gamma = a w^2 / g = 2.5: the
    particle lifts off at cos(wt0) = 1/Gamma and flies for the time the free-flight equation
    gives; no transport (nothing acts along the plate)."""
    gamma = 2.5
    a_n = gamma * G / W**2
    f, n = _linear_loads(0.0, 0.0, a_n)
    r = convey(f, n, T, 0.5, G, settle=10, measure=5)
    wt0 = _lift_off(gamma)
    assert math.isclose(r.throw_number, gamma, rel_tol=1e-4)
    assert abs(r.lift_off_phase - wt0) <= 2.0 * math.pi / K * 1.01
    flight = (_landing(a_n, G, wt0 / W) - wt0 / W) / T
    assert 0.5 < flight < 1.0                  # lands within the period: one throw a cycle
    assert abs(r.flight_share - flight) <= 2.0 / K
    assert r.speed == 0.0 and r.slide_share == 0.0


def test_sticking_particle_on_a_linear_conveyor_moves_at_the_closed_form_speed():
    """A plate inclined 10 deg vibrating along a line 30 deg above the slope (a linear
    conveyor), Gamma = 1.8 normal to it, friction so high that the particle sticks in contact
    and its slip stops at landing: per period it gains what it flies relative to the plate,
    from lift-off with the plate's velocity to landing (the closed-form flight of the normal
    motion), under gravity's slope component: s_rel = -[s(t1) - s(t0) - s'(t0)(t1 - t0)]
    + g sin(a) (t1 - t0)^2 / 2."""
    alpha, beta, gamma = math.radians(10.0), math.radians(30.0), 1.8
    amp = gamma * G * math.cos(alpha) / (W**2 * math.sin(beta))
    a_s, a_n = amp * math.cos(beta), amp * math.sin(beta)
    r = convey(*_linear_loads(alpha, a_s, a_n), T, 1e4, G * math.cos(alpha), settle=20, measure=5)
    t0 = _lift_off(gamma) / W
    t1 = _landing(a_n, G * math.cos(alpha), t0)
    s = lambda t: a_s * math.cos(W * t)                          # noqa: E731
    ds0 = -a_s * W * math.sin(W * t0)
    rel = -(s(t1) - s(t0) - ds0 * (t1 - t0)) + 0.5 * G * math.sin(alpha) * (t1 - t0) ** 2
    assert r.speed > 0.01                      # thrown down the slope (+s) as the plate rises
    # first order in the step: 1.4e-3 low with 1000 steps a period, 8e-5 with 4000, 5e-5 with 16000
    assert math.isclose(r.speed, rel / T, rel_tol=5e-4)
    assert math.isclose(r.speed, r.speed_check, rel_tol=1e-6) and r.steady
    assert r.slide_share == 0.0


def test_command_on_the_quick_study(capsys):
    """``screenlab transport``: the coupled motion's throw number at the deck centre is the
    peak of the deck's normal acceleration away from the plate over g cos(alpha), sampled
    independently; the friction is the study's ginseng on steel; a study without a deck needs
    --inclination and a friction (one line, exit 2)."""
    import json

    from pipeline.cli import main
    from pipeline.config import load_yaml
    from pipeline.study import run_stage1
    from tests.tiny_study import ROOT

    study = ROOT / "studies" / "tlivs_quick.yaml"
    assert main(["transport", str(study), "--json", "--steps", "400"]) == 0
    out = json.loads(capsys.readouterr().out)
    config = load_yaml(study)
    motion = run_stage1(config).motion
    alpha = math.radians(15.0)
    t = np.linspace(0.0, motion.period, 20001)
    a = motion.point_acceleration(np.array([config["stage1"]["points"]["deck_centre"]]), t)[:, 0, :]
    gamma = np.max(-(a[:, 1] * math.sin(alpha) + a[:, 2] * math.cos(alpha))) / (G * math.cos(alpha))
    assert math.isclose(out["motions"]["coupled"]["throw_number"], gamma, rel_tol=1e-3)
    assert out["mu"] == 0.5 and out["mu_source"] == "ginseng on steel"
    assert set(out["motions"]) == {"coupled", "y alone", "z alone", "rx alone"}
    assert main(["transport", str(ROOT / "studies" / "zs2560.yaml")]) == 2
    assert "--inclination" in capsys.readouterr().err
    assert main(["transport", str(ROOT / "studies" / "zs2560.yaml"), "--inclination", "0"]) == 2
    assert "--mu" in capsys.readouterr().err
    assert main(["transport", str(study), "--mu", "-0.1"]) == 2
    assert "--mu: must be >= 0" in capsys.readouterr().err
