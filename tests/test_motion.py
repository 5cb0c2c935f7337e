"""DeckMotion: derivatives, body points, DOF selection and period."""

import numpy as np
import pytest

from pipeline.config import ConfigError
from pipeline.motion import DeckMotion


def sample_motion():
    return DeckMotion(np.array([10.0, 15.0]), np.array([[1e-3, 2e-3, 3e-3, 1e-3, 2e-3, 5e-4],
                                                         [5e-4, 0, 1e-3, 0, 1e-3, 0]]),
                      np.array([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [1.0, 0, -1.0, 0, 2.0, 0]]),
                      centre=np.array([0.1, 0.2, -0.3]))


def test_derivatives_match_finite_differences():
    m = sample_motion()
    t = np.linspace(0, 0.2, 7)
    h = 1e-6
    np.testing.assert_allclose(m.velocity(t), (m.displacement(t + h) - m.displacement(t - h)) / (2 * h), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(m.acceleration(t), (m.velocity(t + h) - m.velocity(t - h)) / (2 * h), rtol=1e-6, atol=1e-6)


def test_point_motion_is_small_rotation_about_centre():
    m = sample_motion()
    points = np.array([[0.5, -0.7, 0.1], [0.1, 0.2, -0.3]])
    t = 0.013
    q = m.displacement(t)
    expected = q[:3] + np.cross(q[3:], points - m.centre)
    np.testing.assert_allclose(m.point_displacement(points, t), expected, rtol=1e-14)
    np.testing.assert_allclose(m.point_displacement(points, t)[1], q[:3], rtol=1e-14)  # the centre itself


def test_a_late_start_is_still_then_smooth_then_the_steady_motion():
    """A drive starting at 0.05 s over a 0.04 s ramp: exactly +0.0 before the start (the
    deck stands like a deck without motion), the steady motion after the ramp, and in between
    velocity and acceleration the derivatives of the displacement (finite differences)."""
    steady = sample_motion()
    m = steady.starting(0.05, 0.04)
    before = np.linspace(0.0, 0.05, 6)
    for f in (m.displacement, m.velocity, m.acceleration):
        q = f(before)
        assert np.all(q == 0.0) and not np.any(np.signbit(q))
    after = np.linspace(0.09, 0.3, 9)
    np.testing.assert_array_equal(m.displacement(after), steady.displacement(after))
    np.testing.assert_array_equal(m.velocity(after), steady.velocity(after))
    t = np.linspace(0.051, 0.089, 9)   # inside the ramp
    h = 1e-7
    np.testing.assert_allclose(m.velocity(t), (m.displacement(t + h) - m.displacement(t - h)) / (2 * h),
                               rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(m.acceleration(t), (m.velocity(t + h) - m.velocity(t - h)) / (2 * h),
                               rtol=1e-5, atol=1e-6)
    # position and velocity continuous at both ends of the ramp: across 2 ns they change by
    # less than 2 ns x (velocity < 1 m/s, acceleration < 50 m/s^2)
    for edge in (0.05, 0.09):
        for f in (m.displacement, m.velocity):
            np.testing.assert_allclose(f(edge - 1e-9), f(edge + 1e-9), atol=1e-7)
    # the envelope halves the motion half-way through the ramp
    np.testing.assert_allclose(m.displacement(0.07), 0.5 * steady.displacement(0.07), rtol=1e-12)
    np.testing.assert_array_equal(m.peak_acceleration(np.zeros((1, 3))),
                                  steady.peak_acceleration(np.zeros((1, 3))))
    with pytest.raises(ValueError, match="must be > 0 with a late start"):
        steady.starting(0.05, 0.0)


def test_only_freezes_other_dofs():
    m = sample_motion().only("z", "rx")
    q = m.displacement(np.linspace(0, 0.1, 11))
    assert np.all(q[:, [0, 1, 4, 5]] == 0)
    assert np.any(q[:, 2] != 0) and np.any(q[:, 3] != 0)
    with pytest.raises(ConfigError, match="unknown DOF"):
        m.only("pitch")


def test_period_of_rational_speed_ratios():
    m = sample_motion()  # 10 Hz and 15 Hz -> 5 Hz fundamental
    assert m.period == pytest.approx(0.2)
    np.testing.assert_allclose(m.displacement(0.037), m.displacement(0.037 + m.period), atol=1e-15)


def test_from_harmonics_scenario_format():
    m = DeckMotion.from_harmonics([{"dof": "z", "amplitude": 0.001, "frequency_hz": 46.6, "phase_rad": 0.5}])
    assert m.displacement(0.0)[2] == pytest.approx(0.001 * np.cos(0.5))
    with pytest.raises(ConfigError, match=r"motion.harmonics\[0\].dof"):
        DeckMotion.from_harmonics([{"dof": "w", "amplitude": 0.001, "frequency_hz": 46.6}])


def test_peak_acceleration_of_a_circular_and_an_elliptic_motion():
    """y = A cos wt, z = A sin wt: |a| = A w^2 at every instant; y = A cos, z = B cos (in phase):
    a straight line, peak w^2 sqrt(A^2 + B^2)."""
    from pipeline.motion import DeckMotion

    w = 2 * np.pi * 46.6
    circ = DeckMotion(np.array([46.6]), np.array([[0, 2e-4, 2e-4, 0, 0, 0]]), np.array([[0, 0, -np.pi / 2, 0, 0, 0]]))
    assert circ.peak_acceleration([[0.3, -0.2, 0.1]])[0] == pytest.approx(2e-4 * w ** 2, rel=1e-9)
    line = DeckMotion(np.array([46.6]), np.array([[0, 3e-4, 4e-4, 0, 0, 0]]), np.zeros((1, 6)))
    assert line.peak_acceleration([[0.0, 0.0, 0.0]])[0] == pytest.approx(5e-4 * w ** 2, rel=1e-9)


def test_matched_amplitudes_by_hand():
    """y = z = A cos wt (a straight line at 45 deg) plus rx = theta cos wt about c = (0, 0, -0.1),
    all in phase, so every point moves on a line and its peak acceleration is w^2 times the
    length of its amplitude vector u + theta e_x x l. Deck centre (0, 0, 0): l = (0, 0, 0.1),
    amplitude (0, A - 0.1 theta, A). Corners (+-0.4, +-0.75, 0): l = (x, y, 0.1), amplitude
    (0, A - 0.1 theta, A + theta y), worst at y = +0.75. A DOF alone at the dominant frequency
    gets that peak: translations A_j w^2 = a_centre, rotations theta_j w^2 max|e_j x l| = a_corner."""
    from pipeline.motion import DeckMotion, matched_amplitudes

    f, A, th = 46.6, 2e-4, 1e-4
    m = DeckMotion(np.array([f]), np.array([[0, A, A, th, 0, 0]]), np.zeros((1, 6)),
                   centre=np.array([0.0, 0.0, -0.1]))
    corners = np.array([[sx * 0.4, sy * 0.75, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    amp = matched_amplitudes(m, np.zeros(3), corners)
    for d in ("x", "y", "z"):
        assert amp[d] == pytest.approx(np.hypot(A - 0.1 * th, A), rel=1e-6)
    corner = np.hypot(A - 0.1 * th, A + 0.75 * th)
    arms = {"rx": np.hypot(0.75, 0.1), "ry": np.hypot(0.4, 0.1), "rz": np.hypot(0.4, 0.75)}
    for d, arm in arms.items():
        assert amp[d] == pytest.approx(corner / arm, rel=1e-6)
    # the matched rx what-if reproduces the corner peak it was matched to
    alone = DeckMotion(np.array([f]), np.array([[0, 0, 0, amp["rx"], 0, 0]]), np.zeros((1, 6)), centre=m.centre)
    assert alone.peak_acceleration(corners).max() == pytest.approx(m.peak_acceleration(corners).max(), rel=1e-6)
