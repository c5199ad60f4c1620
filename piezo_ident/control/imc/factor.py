"""The internal model Ĝ(z) and its factorisation Ĝ = Ĝ₊ Ĝ₋ (paper fig. 8; Morari and Zafiriou ch. 5).

``Ĝ(z)`` is ``K D(s) exp(-s delay_s)`` sampled with the project's sensor convention
(:meth:`piezo_ident.models.dynamics.Dynamics.sensor_tf`: ZOH, the sensor sample ``m_k`` is read before
``U_k`` is applied, so ``Ĝ`` is strictly causal, ``b[0] == 0``; the input delay of D exactly, its
fraction of a sample too), times ``z^-d`` for a hysteresis delay of ``d`` samples.

``Ĝ₊`` holds what the IMC filter must not invert: the ``z^-1`` of the sensor convention and every
delay (whole samples as ``z^-m``; the fraction of a sample of ``delay_s`` shows as one more sampled zero
on the negative real axis, :func:`fractional_delay_zeros`, always put into ``Ĝ₊`` with its static gain),
every sampled zero outside the unit circle (the image of a non-minimum-phase zero of D(s),
or a sampling zero) as a discrete all-pass factor ``(1 - ζ z^-1) / (1 - z^-1 / ζ̄)``, and, replaced
by their static gain ``(1 - ζ z^-1) / (1 - ζ)``, zeros too close to the unit circle or in the left
half of the z-plane (inverting those makes ``Q`` ring at up to the Nyquist frequency).
``Ĝ₊(1) = 1`` and ``Ĝ₋ = Ĝ / Ĝ₊``, so ``Ĝ₋(1) = K``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.models.dynamics import Dynamics

#: sampled zeros with a modulus above this are not inverted (on or too close to the unit circle)
UNIT_CIRCLE_RADIUS = 0.99
#: sampled zeros in the left half of the z-plane with a modulus above this make Q ring: not inverted
RINGING_RADIUS = 0.2


@dataclass(frozen=True)
class Factorisation:
    """``Ĝ = Ĝ₊ Ĝ₋``: what the IMC filter leaves in the loop and what it inverts.

    Attributes
    ----------
    plus : DiscreteTF
        ``Ĝ₊(z)``: delays, the all-pass of the outer zeros, the static gain of the ringing ones; ``Ĝ₊(1) = 1``.
    minus : DiscreteTF
        ``Ĝ₋(z)``: the invertible rest, with the poles of Ĝ and ``Ĝ₋(1) = Ĝ(1)``.
    inverted_zeros, allpass_zeros, removed_zeros : ndarray of complex
        Sampled zeros of Ĝ that ``1 / Ĝ₋`` cancels, that go into the all-pass factor, and that are
        replaced by their static gain.
    """

    plus: DiscreteTF
    minus: DiscreteTF
    inverted_zeros: np.ndarray = field(repr=False)
    allpass_zeros: np.ndarray = field(repr=False)
    removed_zeros: np.ndarray = field(repr=False)


def _poly_from_roots(roots) -> np.ndarray:
    """Coefficients of prod(1 - r z^-1) in powers of z^-1 (real)."""
    roots = np.asarray(roots, dtype=complex)
    return np.real(np.poly(roots)) if roots.size else np.array([1.0])


def internal_model_tf(dynamics: Dynamics, sample_time_s: float, *, static_gain: float = 1.0,
                      delay_samples: int = 0) -> DiscreteTF:
    """``Ĝ(z) = K z^-d D e^(-s delay_s)`` sampled with the sensor convention (ZOH, strictly causal), ``Ĝ(1) = K``.

    Parameters
    ----------
    dynamics : Dynamics
        D(s), D(0) = 1, any order, with its input delay ``delay_s`` (sampled exactly).
    sample_time_s : float
        Sample time in s.
    static_gain : float
        K of paper eq. 7 (1 when the compensator is the exact inverse of the hysteresis).
    delay_samples : int
        Extra input delay in samples (the hysteresis model's ``delay_samples``).

    Returns
    -------
    DiscreteTF
        With ``b[0] == 0`` exactly.
    """
    b, a = dynamics.sensor_tf(sample_time_s)
    b = np.concatenate([np.zeros(int(delay_samples)), b])
    b = b * (static_gain * np.sum(a) / np.sum(b))  # D(0) = 1 exactly, not to rounding of the ZOH
    b[: 1 + int(delay_samples)] = 0.0
    return DiscreteTF.normalised(b, a)


def fractional_delay_zeros(dynamics: Dynamics, sample_time_s: float) -> np.ndarray:
    """The sampled zero that the fraction of a sample of ``dynamics.delay_s`` adds to Ĝ (none or one).

    A strictly proper D(s) sampled with a delay of ``(m + f) T``, ``0 < f < 1``, has one more zero than
    without the fraction (at ``-f / (1 - f)`` for a first-order D at small ``pT``: from the origin at
    ``f = 0`` to minus infinity as ``f -> 1``, where it becomes one more sample of delay).  It is the
    zero of the sampled model with the fraction that is left over when each zero of the model without it
    is matched to its nearest one.  A biproper D(s) gains no zero (the sensor reads the left limit).

    Parameters
    ----------
    dynamics : Dynamics
    sample_time_s : float

    Returns
    -------
    ndarray of complex, shape (0,) or (1,)
    """
    from dataclasses import replace

    from piezo_ident.models.sampling import split_delay

    m, frac = split_delay(dynamics.delay_s, sample_time_s)
    if frac == 0.0 or dynamics.relative_degree == 0:
        return np.zeros(0, dtype=complex)

    def zeros_of(delay_s):
        b, _ = replace(dynamics, delay_s=delay_s, extra={}).sensor_tf(sample_time_s)
        b = np.trim_zeros(np.where(np.abs(b) > 1e-13 * np.max(np.abs(b)), b, 0.0))
        return list(np.roots(b)) if b.size > 1 else []

    with_frac, without = zeros_of(dynamics.delay_s), zeros_of(m * sample_time_s)
    for z in without:
        if not with_frac:
            break
        with_frac.pop(int(np.argmin([abs(w - z) for w in with_frac])))
    left = [w for w in with_frac if abs(w.imag) <= 1e-9 * max(abs(w), 1.0) and w.real < 0]
    return np.array(left[:1], dtype=complex).real.astype(complex)


def factorise(g: DiscreteTF, delay_zeros=()) -> Factorisation:
    """Split Ĝ into Ĝ₊ (delay, all-pass of outer zeros, static gain of ringing zeros) and Ĝ₋.

    Parameters
    ----------
    g : DiscreteTF
        The internal model (:func:`internal_model_tf`), strictly causal.
    delay_zeros : array_like of complex
        Sampled zeros that are the image of a fractional input delay (:func:`fractional_delay_zeros`):
        the zero of Ĝ nearest to each goes into Ĝ₊ with its static gain, wherever it lies.

    Returns
    -------
    Factorisation
        With ``Ĝ₊ Ĝ₋ = Ĝ`` to rounding and ``Ĝ₊(1) = 1``.
    """
    b = g.b
    scale = np.max(np.abs(b))
    nz = np.flatnonzero(np.abs(b) > 1e-13 * scale)
    n_delay = int(nz[0])
    c = b[n_delay: int(nz[-1]) + 1]
    zeros = list(np.roots(c)) if c.size > 1 else []
    inverted, allpass, removed = [], [], []
    for dz in np.asarray(delay_zeros, dtype=complex).ravel():
        if zeros:
            removed.append(zeros.pop(int(np.argmin([abs(z - dz) for z in zeros]))))
    for z in zeros:
        mod = abs(z)
        ringing = z.real < 0 and mod > RINGING_RADIUS
        if mod <= UNIT_CIRCLE_RADIUS and not ringing:
            inverted.append(z)
        elif mod > 1.0 and z.real >= 0 and abs(1.0 / z) <= UNIT_CIRCLE_RADIUS:
            allpass.append(z)
        else:
            removed.append(z)
    inverted, allpass, removed = (np.array(x, dtype=complex) for x in (inverted, allpass, removed))
    reflected = 1.0 / allpass.conj() if allpass.size else np.zeros(0, dtype=complex)
    p_num = _poly_from_roots(np.concatenate([allpass, removed]))
    p_den = _poly_from_roots(reflected)
    p_num = p_num * (np.sum(p_den) / np.sum(p_num))  # Ĝ₊(1) = 1
    plus = DiscreteTF.normalised(np.concatenate([np.zeros(n_delay), p_num]), p_den)
    m_num = _poly_from_roots(np.concatenate([inverted, reflected]))
    k = g.dc_gain()
    m_num = m_num * (k * np.sum(g.a) / np.sum(m_num))  # Ĝ₋(1) = Ĝ(1) = K
    minus = DiscreteTF.normalised(m_num, g.a)
    return Factorisation(plus=plus, minus=minus, inverted_zeros=inverted, allpass_zeros=allpass,
                         removed_zeros=removed)


def filter_order(dynamics: Dynamics, sample_time_s: float) -> int:
    """Order n of the full design's filter F: the relative degree of D(s) seen at the sample rate (at least 1).

    A zero above the Nyquist frequency ``π / T`` changes ``|D(jω)|`` by less than a factor
    ``√2`` anywhere the loop runs, so it does not count: a step fit often places a
    poorly determined zero pair far out (at ten times the Nyquist frequency, say), and
    counting it would lower ``n`` and make ``Q = F / Ĝ₋`` ask for a high-frequency gain
    (voltage, noise) the true plant does not need.  Poles always count, so ``F / D₋(s)``
    stays proper.

    Parameters
    ----------
    dynamics : Dynamics
        D(s), zeros and poles in rad/s.
    sample_time_s : float
        Loop sample time, in s.

    Returns
    -------
    int
        ``max(1, n_poles - n_zeros below the Nyquist frequency)``.
    """
    nyquist = math.pi / float(sample_time_s)
    n_zeros = int(np.count_nonzero(np.abs(dynamics.zeros) < nyquist))
    return max(1, int(dynamics.poles.size) - n_zeros)

