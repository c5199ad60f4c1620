"""Simulated nanopositioning stages measured as frequency responses (issue 21): 2-6 modes, creep, delay, noise.

Each stage: ``K D(s) exp(-s delay)`` with a slow real pole/zero pair below 10 Hz that lifts the gain by 10-20 %
towards 0 Hz (creep), lightly damped modes (some with an antiresonance zero pair before them, as a
collocated stage has), and a delay of 50-250 µs.  The measurement: 4000 log-spaced points from 1 Hz to
5 kHz, circular complex noise relative to the response (``rel_noise`` RMS), optionally correlated between
neighbouring points (an AR(1) along frequency, as Welch windows make it).  The truth is simulated with
:class:`Dynamics` only, not the fit's code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ident.identify.dynamics.rational import RationalForm, zoh_sensor_tf
from piezo_ident.models.dynamics import Dynamics


def mode(f_hz: float, zeta: float) -> list[complex]:
    w = 2 * np.pi * f_hz
    p = complex(-zeta * w, w * np.sqrt(1 - zeta * zeta))
    return [p, p.conjugate()]


@dataclass(frozen=True)
class Stage:
    name: str
    dynamics: Dynamics
    gain: float
    delay_s: float

    def modes_hz(self) -> list[float]:
        return sorted(abs(p) / (2 * np.pi) for p in self.dynamics.poles if p.imag > 0)

    def response(self, f_hz) -> np.ndarray:
        s = 2j * np.pi * np.asarray(f_hz, dtype=float)
        return self.gain * self.dynamics(s) * np.exp(-s * self.delay_s)


def _creep(f_pole_hz: float, rise: float) -> tuple[list[complex], list[complex]]:
    """A slow pole/zero pair: the gain at 0 Hz is ``1 + rise`` times that above the zero."""
    wp = 2 * np.pi * f_pole_hz
    return [complex(-wp * (1 + rise))], [complex(-wp)]


def stages() -> list[Stage]:
    """The benchmark's stages, 2 to 6 modes."""
    out = []
    specs = [
        ("2 modes", [(420.0, 0.02), (1650.0, 0.015)], [], 2.0, 0.15, 2.5, 80e-6),
        ("3 modes", [(310.0, 0.012), (980.0, 0.02), (2600.0, 0.03)], [(700.0, 0.02)], 1.2, 0.12, 3.0, 150e-6),
        ("4 modes", [(180.0, 0.01), (640.0, 0.015), (1400.0, 0.02), (3300.0, 0.025)], [(520.0, 0.02)], 0.8,
         0.18, 1.5, 230e-6),
        ("5 modes", [(150.0, 0.008), (450.0, 0.012), (900.0, 0.02), (1900.0, 0.02), (3800.0, 0.03)],
         [(380.0, 0.015), (1500.0, 0.02)], 3.0, 0.10, 4.0, 120e-6),
        ("6 modes", [(120.0, 0.01), (330.0, 0.01), (700.0, 0.015), (1250.0, 0.02), (2200.0, 0.02),
                     (4100.0, 0.03)], [(270.0, 0.015), (1000.0, 0.02)], 1.5, 0.20, 2.0, 60e-6),
    ]
    for name, modes, antires, gain, rise, f_creep, delay in specs:
        cz, cp = _creep(f_creep, rise)
        zeros = cz + [r for f, z in antires for r in mode(f, z)]
        poles = cp + [r for f, z in modes for r in mode(f, z)]
        out.append(Stage(name, Dynamics(zeros=zeros, poles=poles), gain, delay))
    return out


def measure(stage: Stage, rel_noise: float, seed: int, n_points: int = 4000, f_lo: float = 1.0,
            f_hi: float = 5000.0, rho: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(f_hz, g0, h)``: the truth and its noisy measurement (AR(1) along frequency with ``rho``)."""
    rng = np.random.default_rng(seed)
    f = np.geomspace(f_lo, f_hi, n_points)
    g0 = stage.response(f)
    e = (rng.standard_normal(n_points) + 1j * rng.standard_normal(n_points)) / np.sqrt(2)
    if rho:
        for k in range(1, n_points):
            e[k] = rho * e[k - 1] + np.sqrt(1 - rho * rho) * e[k]
    return f, g0, g0 * (1 + rel_noise * e)


def in_band_error(g, h) -> float:
    """RMS of ``|g / h - 1|``: the relative complex error of a model ``g`` against the data ``h``."""
    return float(np.sqrt(np.mean(np.abs(np.asarray(g) / np.asarray(h) - 1.0) ** 2)))


def matched_mode_errors(est, stage: Stage) -> list[float]:
    """Relative frequency error of the fitted mode nearest each true mode."""
    fitted = [m["frequency_hz"] for m in est.modes]
    return [min(abs(f - t) for f in fitted) / t if fitted else np.inf for t in stage.modes_hz()]


def sampled_response(stage: Stage, f_hz, sample_time_s: float) -> np.ndarray:
    """The stage measured on the sampled rig (ZOH input, sensor read before the new input), exactly.

    From the project's state space of the sampled path (:meth:`Dynamics.sampled`: ``m_k = C x_k + D w_{k-1}``,
    ``w_k = u_{k-m}``), ``z^-m (C (zI - A)^-1 B + D z^-1)`` solved point by point: not the fit's partial fractions.
    """
    dyn = Dynamics(zeros=stage.dynamics.zeros, poles=stage.dynamics.poles, delay_s=stage.delay_s)
    path = dyn.sampled(sample_time_s)
    z = np.exp(2j * np.pi * np.asarray(f_hz, dtype=float) * sample_time_s)
    n = path.b.size
    lhs = z[:, None, None] * np.eye(n)[None] - path.a[None]
    x = np.linalg.solve(lhs, np.broadcast_to(path.b.astype(complex), (z.size, n))[..., None])[..., 0]
    return stage.gain * z ** (-int(path.delay_samples)) * (x @ path.c + path.d / z)


def measure_sampled(stage: Stage, rel_noise: float, seed: int, sample_time_s: float, n_points: int = 4000,
                    f_lo: float = 1.0, top_fraction: float = 0.98) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(f_hz, g0, h)`` of :func:`measure` for the sampled rig, up to ``top_fraction`` of the Nyquist frequency."""
    rng = np.random.default_rng(seed)
    f = np.geomspace(f_lo, top_fraction * 0.5 / sample_time_s, n_points)
    g0 = sampled_response(stage, f, sample_time_s)
    e = (rng.standard_normal(n_points) + 1j * rng.standard_normal(n_points)) / np.sqrt(2)
    return f, g0, g0 * (1 + rel_noise * e)


def polynomial_response(form: RationalForm, theta: np.ndarray, static_gain: float, delay_s: float,
                        omega_rad_s: np.ndarray, sample_time_s: float) -> np.ndarray:
    """The ZOH-sampled response ``K b(e^-jwT) / a(e^-jwT)`` from the polynomials of
    :func:`~piezo_ident.identify.dynamics.rational.zoh_sensor_tf`: an independent reference for the partial
    fractions, exact to rounding at a few well separated poles."""
    b, a = zoh_sensor_tf(form, theta, delay_s, sample_time_s)
    zinv = np.exp(-1j * np.asarray(omega_rad_s, dtype=float) * sample_time_s)
    return static_gain * np.polyval(b[::-1], zinv) / np.polyval(a[::-1], zinv)
