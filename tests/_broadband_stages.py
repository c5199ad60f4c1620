"""Simulated stages recorded with a periodic multisine (issue 21: broadband fits of 4-6 modes, orders above 8).

The truth is simulated exactly and independently of the fitter's code: the stage's ``K D(s) exp(-s delay)`` as
a sum of first-order complex sections (its partial fractions, from products of root differences: no
polynomial), each sampled exactly with a zero-order hold and the sensor read before the new input, and
filtered by ``scipy.signal.lfilter`` with complex coefficients.  A direct-form polynomial of 12 poles at a
20 kHz sample time is too ill-conditioned to simulate (its rounded coefficients move the slow modes), which
is why the sections.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from piezo_ident.models.dynamics import Dynamics
from tests._frf_stages import Stage, mode, stages

#: sample time of the records (20 kHz)
TS = 5e-5


def six_mode_stage() -> Stage:
    """Six modes (12 poles), two antiresonance pairs (4 zeros), a delay of 2.4 samples."""
    poles = [r for f, z in [(120, .01), (330, .01), (700, .015), (1250, .02), (2200, .02), (4100, .03)]
             for r in mode(f, z)]
    zeros = [r for f, z in [(270, .015), (1000, .02)] for r in mode(f, z)]
    return Stage("6 modes", Dynamics(zeros=zeros, poles=poles), 1.5, 2.4 * TS)


def four_mode_stage() -> Stage:
    """tests/_frf_stages.py's four modes with the creep pair (9 poles, 3 zeros)."""
    return stages()[2]


def five_mode_stage() -> Stage:
    """tests/_frf_stages.py's five modes with the creep pair (11 poles, 5 zeros)."""
    return stages()[3]


def periodic_multisine(period: int, periods: int, f_lo: float, f_hi: float, ts: float, seed: int) -> np.ndarray:
    """A random-phase multisine with every line of the period in ``[f_lo, f_hi]`` Hz, peak 1 V, repeated."""
    rng = np.random.default_rng(seed)
    k = np.arange(1, period // 2)
    f = k / (period * ts)
    lines = k[(f >= f_lo) & (f <= f_hi)]
    spec = np.zeros(period // 2 + 1, complex)
    spec[lines] = np.exp(1j * rng.uniform(0, 2 * np.pi, lines.size))
    u = np.fft.irfft(spec, period)
    return np.tile(u / np.max(np.abs(u)), periods)


def partial_fractions(stage: Stage) -> tuple[np.ndarray, np.ndarray, float]:
    """``(poles, residues, direct)`` of ``K D(s)`` (distinct poles), from products of root differences."""
    z = np.asarray(stage.dynamics.zeros, dtype=complex)
    p = np.asarray(stage.dynamics.poles, dtype=complex)
    res = []
    for i, pi in enumerate(p):
        others = np.delete(p, i)
        res.append(stage.gain * -pi * np.prod(1 - pi / z) / np.prod(1 - pi / others))
    direct = stage.gain * float(np.real(np.prod(p) / np.prod(z))) * (-1) ** (p.size - z.size) if z.size == p.size \
        else 0.0
    return p, np.array(res), direct


def simulate(stage: Stage, u: np.ndarray, ts: float, noise_um: float, seed: int, offset_um: float = 0.2
             ) -> np.ndarray:
    """Sensor samples of ``offset + K D(s) u(t - delay)`` from rest (ZOH input, sensor read before the new
    input), with white noise of ``noise_um`` RMS."""
    steps = stage.delay_s / ts
    m = int(np.floor(steps + 1e-9))
    f = max(steps - m, 0.0)
    w = np.concatenate([np.zeros(m), np.asarray(u, dtype=float)])[: len(u)]
    poles, res, direct = partial_fractions(stage)
    y = np.zeros(len(u))
    for p, r in zip(poles, res):
        if p.imag < 0:
            continue
        lam = np.exp(p * ts)
        late = np.exp(p * (1 - f) * ts)
        g0, g1 = (late - 1) / p, late * (np.exp(p * f * ts) - 1) / p
        x = lfilter([0.0, g0, g1], [1.0, -lam], w.astype(complex))
        y += (2.0 if p.imag > 0 else 1.0) * np.real(r * x)
    y[1:] += direct * w[:-1]
    rng = np.random.default_rng(seed)
    return offset_um + y + noise_um * rng.standard_normal(y.size)
