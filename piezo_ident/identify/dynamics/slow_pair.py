"""A slow real pole/zero pair (creep, a gain that rises below the first modes) that a broadband start missed.

The start of a broadband fit is a vector fit of the record's frequency response up to 0.3 times the sample
rate.  Near that top the response of the sampled rig is not rational in ``s`` (the zero-order hold, a
fraction of a sample of delay), and the fit spends its real poles and zeros there: a creep pair at the
bottom of the band, seen by a few of a thousand lines, is then left out, and the time-domain refinement
started without it stays in that basin (K is then the gain above the pair, 10-20 % low on a creeping stage).

:func:`detect_slow_pair` looks for it where it shows: the magnitude of the ratio of the measured response to
the start's model on the lowest lines (below a tenth of the first mode), fitted by
``|c (1 + j w / wz) / (1 + j w / wp)|`` for ``wp`` on a log grid (linear least squares in ``c^2`` and
``c^2 / wz^2`` for each; the magnitude only, since a slightly wrong delay has a pair's phase at low
frequency), and kept when it explains the ratio significantly better than a constant (a drop of the chi-square, with each line's noise from its
coherence, of more than :data:`MIN_CHI2_DROP`).  :func:`with_slow_pair` puts the pair into a start: in place
of its fastest real pole and zero (same orders), or added to it (one zero and one pole more).  The
output-error fit then decides, by its own cost and criterion, whether the pair stays.
"""

from __future__ import annotations

import numpy as np

from piezo_ident.errors import FitError
from piezo_ident.identify.dynamics.order_search import Candidate

#: a pair is proposed when it lowers the chi-square of the low lines' ratio by more than this (5 sigma)
MIN_CHI2_DROP = 25.0
#: the low lines: below this fraction of the lowest fitted mode, and at most this many decades above the first
LOW_FRACTION = 0.1
LOW_DECADES = 1.5
#: the grid of the pole (rad/s), relative to the first line
GRID_LO, GRID_HI, GRID_POINTS = 0.25, 30.0, 48
#: at least this many low lines (a pair and its level are three numbers)
MIN_LINES = 3
#: a periodic record's line noise needs this many periods (fewer: its spread is too poorly known for 5 sigma)
MIN_PERIODS = 5
#: the relative noise of a line is taken as at least this (a noise-free record has coherence 1)
MIN_RELATIVE_NOISE = 1e-4
#: the smallest rise proposed: |log(wz / wp)| (2 %)
MIN_RISE = 0.02


def _low_lines(omega: np.ndarray, poles: np.ndarray) -> np.ndarray:
    modes = np.abs(poles[np.abs(poles.imag) > 0])
    top = LOW_FRACTION * float(np.min(modes)) if modes.size else float(omega[-1])
    top = min(top, float(omega[0]) * 10.0**LOW_DECADES)
    return np.flatnonzero(omega <= top)


def detect_slow_pair(omega: np.ndarray, h: np.ndarray, coherence: np.ndarray, model: np.ndarray, zeros: np.ndarray,
                     poles: np.ndarray, *, averages: int = 1) -> tuple[float, float] | None:
    """``(wp, wz)`` (rad/s, both negative real roots' magnitudes) of a slow pair the start misses, or None.

    Parameters
    ----------
    omega, h : ndarray
        The start's lines (rad/s) and the measured response there.
    coherence : ndarray
        Their coherence (the noise of each line relative to its response).
    model : ndarray
        The fitted model's response at ``omega`` (on the sampled rig, as ``h`` was measured).
    zeros, poles : ndarray
        The model's roots (rad/s): a pair it already has below the low lines' top is not proposed again.
    averages : int, optional
        Welch segments behind each line's coherence (the noise of their average is that of one segment over
        the square root of this); 1 when the coherence is already that of the averaged line.

    Returns
    -------
    (float, float) or None
        The pair's pole and zero magnitudes, when the pair lowers the chi-square of the low lines' magnitude
        ratio by more than :data:`MIN_CHI2_DROP` and rises by at least :data:`MIN_RISE`; None otherwise.
    """
    idx = _low_lines(omega, poles)
    if idx.size < MIN_LINES:
        return None
    top = float(omega[idx[-1]])
    if np.any((poles.imag == 0) & (np.abs(poles) < top)) or np.any((zeros.imag == 0) & (np.abs(zeros) < top)):
        return None
    w = omega[idx]
    m2 = np.abs(h[idx] / model[idx]) ** 2
    c2 = np.maximum(np.asarray(coherence, dtype=float)[idx] ** 2, 1e-12)
    # |r|^2 of a line whose complex relative noise is s: its standard deviation is about sqrt(2) |r|^2 s
    rel = np.sqrt((1.0 - c2) / c2 / max(int(averages), 1))
    sigma = np.sqrt(2.0) * m2 * np.maximum(rel, MIN_RELATIVE_NOISE)

    def chi2(wp: float) -> tuple[float, float, float]:
        # the magnitude only: a delay or ZOH phase the start got slightly wrong has the phase of a pair at
        # low frequency, not its magnitude; |c (1 + j w / wz) / (1 + j w / wp)|^2 (1 + w^2 / wp^2) is linear
        # in c^2 and c^2 / wz^2
        g = 1.0 + (w / wp) ** 2
        a = np.column_stack([np.ones(w.size), w**2]) / (sigma * g)[:, None]
        b = m2 * g / (sigma * g)
        coef, *_ = np.linalg.lstsq(a, b, rcond=None)
        cost = float(np.sum((a @ coef - b) ** 2))
        return cost, float(coef[0]), float(np.sqrt(coef[0] / coef[1])) if coef[0] > 0 and coef[1] > 0 else np.inf

    level = np.sum(m2 / sigma**2) / np.sum(1.0 / sigma**2)          # a constant ratio: no pair
    base = float(np.sum((m2 - level) ** 2 / sigma**2))
    best = (np.inf, None, None)
    for wp in np.geomspace(GRID_LO * omega[0], GRID_HI * omega[0], GRID_POINTS):
        cost, c, wz = chi2(float(wp))
        if c > 0 and np.isfinite(wz) and wz > 0 and abs(np.log(wz / wp)) >= MIN_RISE and cost < best[0]:
            best = (cost, float(wp), float(wz))
    if best[1] is None or base - best[0] <= MIN_CHI2_DROP:
        return None
    return best[1], best[2]


def with_slow_pair(cand: Candidate, pair: tuple[float, float], *, replace: bool) -> Candidate | None:
    """A start with a slow pair: in place of the start's fastest real pole and zero, or added to it.

    Parameters
    ----------
    cand : Candidate
        The start, payload ``(form, theta, K, delay)``.
    pair : (float, float)
        ``(wp, wz)`` of :func:`detect_slow_pair` (rad/s).
    replace : bool
        True: the pair takes the place of the fastest real pole and zero (the same orders); False: it is added
        (one zero and one pole more).

    Returns
    -------
    Candidate or None
        The new start (K scaled to keep the gain above the pair; the time-domain fit re-solves it linearly), or
        None when ``cand`` failed, has no real pole or zero to replace, or the roots do not form a model.
    """
    from piezo_ident.identify.dynamics.rational import RationalForm

    if cand.error is not None:
        return None
    form, theta, k0, delay0 = cand.payload
    zeros, poles = (np.array(v, dtype=complex) for v in form.roots(theta))
    wp, wz = pair
    if replace:
        rp = np.flatnonzero(poles.imag == 0)
        rz = np.flatnonzero(zeros.imag == 0)
        if rp.size == 0 or rz.size == 0:
            return None
        poles[rp[np.argmax(np.abs(poles[rp]))]] = -wp
        zeros[rz[np.argmax(np.abs(zeros[rz]))]] = -wz
    else:
        poles = np.append(poles, -wp)
        zeros = np.append(zeros, -wz)
    try:
        new, th = RationalForm.from_roots(zeros, poles, form.omega_ref)
    except FitError:
        return None
    return Candidate(new.nz, new.np_, new.nz + new.np_ + 2, payload=(new, th, k0 * wz / wp, delay0))
