"""The deck's rigid-body motion handed from stage 1 to stage 2.

A :class:`DeckMotion` is a sum of harmonics per DOF, q_j(t) = Σ_k A_kj cos(2π f_k t + φ_kj),
of the body's centre (``centre``, in the deck frame in which the DEM works).  Pure
functions of time: position, velocity and acceleration of q and of any body point
(u + θ × l, small rotations, docs/conventions.md).  ``only(...)`` keeps selected DOFs, which is how
a per-DOF DEM run is driven by one DOF's motion alone.

A drive may start late (``start``, ``ramp``): the deck is still until ``start`` and its motion
then grows over ``ramp`` seconds by the envelope e(t) = (1 - cos(π (t - start) / ramp)) / 2, so
that the deck's position and velocity stay continuous (a screen started under load with its
charge at rest; the motor's run-up through the suspension's modes is not modelled).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from fractions import Fraction
from math import gcd, lcm

import numpy as np

from pipeline import DOF_NAMES
from pipeline.config import ConfigError, as_dof, as_float, check_keys, require


@dataclass(frozen=True)
class DeckMotion:
    """Harmonic rigid motion.

    frequency_hz : (n,) [Hz]
    amplitude : (n, 6) [m, rad]
    phase_rad : (n, 6) [rad]
    centre : (3,) [m] position of the body's centre of mass (the rotation centre)
    active : (6,) bool, the DOFs that move
    start : [s] the deck is still before this time (default 0)
    ramp : [s] duration of the envelope that brings the motion to full amplitude after
        ``start`` (default 0: full amplitude at once; a late start needs ramp > 0)
    """

    frequency_hz: np.ndarray
    amplitude: np.ndarray
    phase_rad: np.ndarray
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    active: np.ndarray = field(default_factory=lambda: np.ones(6, bool))
    start: float = 0.0
    ramp: float = 0.0

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_harmonics(cls, items: list[dict] | None, centre=(0.0, 0.0, 0.0), where: str = "motion.harmonics") -> "DeckMotion":
        """From ``[{dof, amplitude, frequency_hz, phase_rad}, ...]`` (the scenario format)."""
        freq, amp, phase = [], [], []
        for i, item in enumerate(items or []):
            key = f"{where}[{i}]"
            if not isinstance(item, dict):
                raise ConfigError(key, "must be a mapping with dof, amplitude, frequency_hz")
            check_keys(item, {"dof", "amplitude", "frequency_hz", "phase_rad"}, key)
            j = as_dof(require(item, "dof", key), f"{key}.dof")
            a = np.zeros(6)
            p = np.zeros(6)
            a[j] = as_float(require(item, "amplitude", key), f"{key}.amplitude", nonnegative=True)
            p[j] = as_float(item.get("phase_rad", 0.0), f"{key}.phase_rad")
            freq.append(as_float(require(item, "frequency_hz", key), f"{key}.frequency_hz", positive=True))
            amp.append(a)
            phase.append(p)
        return cls(np.array(freq, float), np.array(amp, float).reshape(-1, 6),
                   np.array(phase, float).reshape(-1, 6), np.asarray(centre, float))

    @classmethod
    def from_response(cls, harmonics, centre=(0.0, 0.0, 0.0)) -> "DeckMotion":
        """From stage 1's list of :class:`pipeline.response.Harmonic`."""
        return cls(np.array([h.frequency_hz for h in harmonics], float),
                   np.array([h.amplitude for h in harmonics], float).reshape(-1, 6),
                   np.array([h.phase_rad for h in harmonics], float).reshape(-1, 6),
                   np.asarray(centre, float))

    @classmethod
    def still(cls) -> "DeckMotion":
        """No motion."""
        return cls(np.zeros(0), np.zeros((0, 6)), np.zeros((0, 6)))

    def only(self, *dofs: str) -> "DeckMotion":
        """The same motion with every DOF not named in ``dofs`` frozen."""
        active = np.zeros(6, bool)
        for d in dofs:
            active[as_dof(d, "dof")] = True
        return replace(self, active=active)

    @property
    def is_still(self) -> bool:
        """True when no active DOF has a non-zero amplitude (the deck never moves)."""
        return not np.any(self.amplitude[:, self.active] != 0.0)

    def starting(self, start: float, ramp: float) -> "DeckMotion":
        """The same motion, still before ``start`` [s], brought to full amplitude over ``ramp`` [s]."""
        if start < 0 or ramp < 0:
            raise ValueError(f"start and ramp must be >= 0 (got {start:g} s, {ramp:g} s)")
        if start > 0 and ramp == 0:
            raise ValueError("must be > 0 with a late start (a deck that jumps to full amplitude "
                             "jumps in position)")
        return replace(self, start=float(start), ramp=float(ramp))

    @property
    def steady(self) -> "DeckMotion":
        """The motion without its late start: the steady state at every time."""
        return replace(self, start=0.0, ramp=0.0)

    # ------------------------------------------------------------------ evaluation
    def _envelope(self, t: np.ndarray) -> tuple:
        """e(t) and its first two time derivatives [1, 1/s, 1/s²] of the late start."""
        tau = np.clip((t - self.start) / self.ramp, 0.0, 1.0)
        inside = (t > self.start) & (t < self.start + self.ramp)
        k = np.pi / self.ramp
        e = 0.5 * (1.0 - np.cos(np.pi * tau))
        de = np.where(inside, 0.5 * k * np.sin(np.pi * tau), 0.0)
        dde = np.where(inside, 0.5 * k * k * np.cos(np.pi * tau), 0.0)
        return e, de, dde

    def _series(self, t, derivative: int) -> np.ndarray:
        h = self._harmonic(t, derivative)
        if self.ramp == 0.0:
            return h
        t = np.asarray(t, float)
        e, de, dde = (v[..., None] for v in self._envelope(t))
        if derivative == 0:
            q = e * h
        elif derivative == 1:
            q = e * h + de * self._harmonic(t, 0)
        else:
            q = e * h + 2.0 * de * self._harmonic(t, 1) + dde * self._harmonic(t, 0)
        # exactly +0.0 before the start: the deck stands as still as a deck without motion
        return np.where(t[..., None] > self.start, q, 0.0)

    def _harmonic(self, t, derivative: int) -> np.ndarray:
        t = np.asarray(t, float)
        omega = 2 * np.pi * self.frequency_hz                           # (n,)
        arg = np.multiply.outer(t, omega)[..., None] + self.phase_rad   # (..., n, 6)
        factor = omega[:, None] ** derivative
        if derivative == 0:
            terms = np.cos(arg)
        elif derivative == 1:
            terms = -np.sin(arg)
        else:
            terms = -np.cos(arg)
        q = np.sum(self.amplitude * factor * terms, axis=-2)           # (..., 6)
        return q * self.active

    def displacement(self, t) -> np.ndarray:
        """q(t), shape (..., 6) [m, rad] for t of shape (...) [s]."""
        return self._series(t, 0)

    def velocity(self, t) -> np.ndarray:
        """q'(t), shape (..., 6) [m/s, rad/s]."""
        return self._series(t, 1)

    def acceleration(self, t) -> np.ndarray:
        """q''(t), shape (..., 6) [m/s², rad/s²]."""
        return self._series(t, 2)

    def _point(self, q: np.ndarray, points) -> np.ndarray:
        lever = np.asarray(points, float) - self.centre
        return q[..., None, :3] + np.cross(q[..., None, 3:], lever)

    def point_displacement(self, points, t) -> np.ndarray:
        """u + θ × l of body points (k, 3) [m] at times (...) -> (..., k, 3) [m]."""
        return self._point(self.displacement(t), points)

    def point_velocity(self, points, t) -> np.ndarray:
        """Small-rotation velocity u' + θ' × l of body points -> (..., k, 3) [m/s]."""
        return self._point(self.velocity(t), points)

    def point_acceleration(self, points, t) -> np.ndarray:
        """u'' + θ'' × l of body points -> (..., k, 3) [m/s²]."""
        return self._point(self.acceleration(t), points)

    @property
    def period(self) -> float:
        """Common period [s] of all harmonics (exact for rational speed ratios)."""
        if len(self.frequency_hz) == 0:
            return np.inf
        fractions = [Fraction(float(f)).limit_denominator(10_000) for f in self.frequency_hz]
        # gcd of rationals a/b: gcd(numerators) / lcm(denominators)
        num = 0
        den = 1
        for fr in fractions:
            num = gcd(num, fr.numerator)
            den = lcm(den, fr.denominator)
        return float(Fraction(den, num))

    def peak_acceleration(self, points, samples: int = 4096) -> np.ndarray:
        """Largest magnitude of the acceleration [m/s²] of each body point (k, 3) [m] over one
        common period of the steady state, (k,), sampled at ``samples`` instants (relative error
        below 1e-6)."""
        if len(self.frequency_hz) == 0:
            return np.zeros(len(np.atleast_2d(points)))
        t = np.arange(samples) * (self.period / samples)
        a = self.steady.point_acceleration(np.atleast_2d(points), t)   # (samples, k, 3)
        return np.linalg.norm(a, axis=-1).max(axis=0)

    @property
    def dominant_frequency_hz(self) -> float:
        """Frequency [Hz] of the harmonic with the largest amplitude of any DOF."""
        return float(self.frequency_hz[np.argmax(np.max(self.amplitude * self.active, axis=1))])

    def describe(self) -> list[str]:
        """One line per active DOF: amplitude and phase of each harmonic."""
        lines = []
        for j, name in enumerate(DOF_NAMES):
            if not self.active[j] or not np.any(self.amplitude[:, j]):
                continue
            parts = [f"{a:.4g}@{f:.4g}Hz,{p:+.3f}rad" for f, a, p in
                     zip(self.frequency_hz, self.amplitude[:, j], self.phase_rad[:, j]) if a]
            lines.append(f"{name}: " + "; ".join(parts))
        return lines


def matched_amplitudes(motion: DeckMotion, centre_point, corners) -> dict:
    """Amplitude [m | rad] of each DOF alone, at ``motion``'s dominant frequency, whose peak
    acceleration equals that of the whole ``motion``: at ``centre_point`` (3,) [m] for the
    translations, at the worst of ``corners`` (k, 3) [m] for the rotations (a rotation does
    not move the rotation centre, so it is matched where it acts most).

    A translation of amplitude A accelerates every point by A w²; a rotation of amplitude
    theta about e_j accelerates a point at lever l by theta w² |e_j x l|.
    """
    omega2 = (2 * np.pi * motion.dominant_frequency_hz) ** 2
    a_centre = float(motion.peak_acceleration(np.asarray(centre_point, float)[None, :])[0])
    corners = np.atleast_2d(np.asarray(corners, float))
    a_corner = float(motion.peak_acceleration(corners).max())
    lever = corners - np.asarray(motion.centre, float)
    out = {}
    for j, name in enumerate(DOF_NAMES):
        if j < 3:
            out[name] = a_centre / omega2
        else:
            arm = np.linalg.norm(np.cross(np.eye(3)[j - 3], lever), axis=1).max()
            out[name] = a_corner / (omega2 * arm) if arm > 0 else 0.0
    return out
