"""Made-up positioning stages and their measurements for the frequency-response and broadband fit tests.

The truth is simulated without the code under test: frequency responses from :class:`Dynamics` itself,
time records through :meth:`Dynamics.sensor_tf` (the project's ZOH sensor model) with the input delayed
by whole samples.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from piezo_ident.models.dynamics import Dynamics, paper_dynamics

TS = 1e-4                      # 10 kHz


def mode(f_hz: float, zeta: float) -> list[complex]:
    w = 2 * np.pi * f_hz
    p = complex(-zeta * w, w * np.sqrt(1 - zeta * zeta))
    return [p, p.conjugate()]


def two_mode_stage() -> Dynamics:
    """Modes at 400 Hz (zeta 0.03) and 2.5 kHz (zeta 0.02), a real pole at 80 Hz."""
    return Dynamics(zeros=[], poles=mode(400.0, 0.03) + mode(2500.0, 0.02) + [-2 * np.pi * 80.0])


def mode_and_slow_pole() -> Dynamics:
    """A mode at 300 Hz (zeta 0.04) and a slow real pole at 15 Hz."""
    return Dynamics(zeros=[], poles=mode(300.0, 0.04) + [-2 * np.pi * 15.0])


def paper_dy() -> Dynamics:
    """The paper's D_y: zeros -7461 and +3601 (non-minimum phase), poles -2328 and -172 rad/s."""
    return paper_dynamics()["y"]


def noisy_frf(dyn: Dynamics, gain: float, delay_s: float, f_hz, rel_noise: float, seed: int):
    """``K D(j w) e^(-j w delay) (1 + eps)`` with circular complex Gaussian ``eps`` of RMS ``rel_noise``."""
    rng = np.random.default_rng(seed)
    s = 2j * np.pi * np.asarray(f_hz)
    g0 = gain * dyn(s) * np.exp(-s * delay_s)
    eps = rel_noise * (rng.standard_normal(s.size) + 1j * rng.standard_normal(s.size)) / np.sqrt(2)
    return g0, g0 * (1 + eps)


def prbs(n: int, seed: int, hold: int = 1, amplitude_v: float = 1.0, offset_v: float = 0.0) -> np.ndarray:
    """A random binary sequence switching at most every ``hold`` samples (white up to fs / (2 hold))."""
    rng = np.random.default_rng(seed)
    levels = np.where(rng.random(n // hold + 1) < 0.5, -amplitude_v, amplitude_v)
    return offset_v + np.repeat(levels, hold)[:n]


def multisine(n: int, freqs_hz, ts: float = TS, amplitude_v: float = 1.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * ts
    phases = rng.uniform(0, 2 * np.pi, len(freqs_hz))
    u = sum(np.cos(2 * np.pi * f * t + ph) for f, ph in zip(freqs_hz, phases))
    return amplitude_v * u / np.max(np.abs(u))


def record(dyn: Dynamics, gain: float, delay_samples: int, u: np.ndarray, noise_um: float, seed: int,
           offset_um: float = 0.0, before_v=None, ts: float = TS) -> tuple[np.ndarray, np.ndarray]:
    """Sensor samples of ``offset + K D(s) u(t - delay)`` (ZOH input, sensor read before the new input).

    With ``before_v`` the plant is driven from rest by that input first and those samples are dropped:
    the record starts with the plant in motion (an unknown initial state).
    """
    rng = np.random.default_rng(seed)
    b, a = dyn.sensor_tf(ts)
    b = np.concatenate([np.zeros(delay_samples), b])
    skip = 0 if before_v is None else len(before_v)
    u_all = u if before_v is None else np.concatenate([before_v, u])
    y = offset_um + gain * lfilter(b, a, u_all)
    y = y[skip:]
    return u, y + noise_um * rng.standard_normal(y.size)
