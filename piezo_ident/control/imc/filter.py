"""The IMC filter F(z) and the search for its time constant τ (paper eq. 10).

The filter ``F(z)`` (:func:`filter_tf`) is the step-invariant (ZOH) image of
``F(s) = 1 / (τs + 1)^n`` advanced by one sample (the sample that ``Ĝ₊``'s
``z^-1`` delays again): its poles are the n-fold ``α = exp(-T/τ)``, ``F(1) = 1``,
and for ``n = 1`` it is ``(1 - α) / (1 - α z^-1)``.  When Q inverts every
sampled zero of Ĝ (``Ĝ₊ = z^-1``), the nominal response at ``t = kT`` is
exactly that of ``F(s)``: ``1 - exp(-t/τ) Σ_{j<n} (t/τ)^j / j!``.  (The
filter used to be ``((1 - α) / (1 - α z^-1))^n``, a cascade of first-order
step-invariant sections: the same for ``n = 1``, but for ``n >= 2`` not the
image of the ``F(s)`` that CONTROLLER.json reports; it led ``F(s)`` by about
half a sample per order and had a larger gain at the Nyquist frequency.)

``τ`` comes from the spec: for the full design the largest ``τ`` whose nominal
closed loop ``F Ĝ₊`` (sampled step response, settling time = last time outside
``± band`` of the final value, interpolated between samples) settles within
the spec (:func:`solve_tau`); for the static design the paper's first-order rule
``τ = t_s / ln(1 / band)`` (20 ms in the 5 % band: ``τ ≈ 20/3`` ms).
"""

from __future__ import annotations

import math

import numpy as np

from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.control.settling import StepMetrics, step_metrics
from piezo_ident.errors import ModelError

#: a settling time shorter than this many sample periods is refused
MIN_SETTLING_SAMPLES = 10
#: the longest step response a design is judged on (and the longest experiment simulated)
MAX_HORIZON_SAMPLES = 2_000_000


def filter_tf(tau_s: float, order: int, sample_time_s: float) -> DiscreteTF:
    """``F(z)``: the step-invariant image of ``1 / (τs + 1)^n`` advanced by one sample.

    Parameters
    ----------
    tau_s : float
        Time constant τ in s.
    order : int
        ``n`` >= 1.
    sample_time_s : float
        Sample time T in s.

    Returns
    -------
    DiscreteTF
        ``F(1) = 1`` to rounding, not strictly causal (``b[0] > 0``); its unit-step response at
        sample ``k`` is the prototype's at ``t = (k + 1) T``.

    Notes
    -----
    ``z^-1 F(z)`` is the ZOH image of ``F(s)``: ``(1 - z^-1) Σ_k s(kT) z^-k`` with
    ``s(t) = P(n, t/τ)`` the prototype's step response (the regularised lower incomplete gamma
    function, accurate where ``1 - exp(-x) Σ_j x^j/j!`` would cancel, T << τ).  Its denominator
    is ``(1 - α z^-1)^n``, ``α = exp(-T/τ)``; the numerator, of degree ``n - 1`` in ``z^-1``, is
    the first ``n`` terms of ``(1 - α z^-1)^n (1 - z^-1) Σ_k s((k+1)T) z^-k``.  For ``n = 1``
    it is ``(1 - α) / (1 - α z^-1)``.
    """
    from scipy.special import gammainc

    x = sample_time_s / tau_s
    alpha = math.exp(-x)
    a = np.array([1.0])
    for _ in range(order):
        a = np.convolve(a, [1.0, -alpha])
    s = gammainc(order, x * np.arange(1, order + 1))
    b = np.convolve(np.convolve(a, [1.0, -1.0]), s)[:order]
    # F(1) = 1 on the coefficients as stored (for n = 1 this makes b exactly [1 - α])
    b[np.argmax(np.abs(b))] += np.sum(a) - np.sum(b)
    return DiscreteTF(b, a)


def continuous_filter(tau_s: float, order: int) -> tuple[np.ndarray, np.ndarray]:
    """``F(s) = 1 / (τs + 1)^n``: ``(num, den)`` in descending powers of s."""
    den = np.poly(np.full(order, -1.0 / tau_s)) * tau_s ** order
    return np.array([1.0]), den


def _slowest_time_constant_s(tfs, sample_time_s: float) -> float:
    slow = 0.0
    for tf in tfs:
        if not tf.is_stable():
            return math.inf
        p = tf.poles()
        if p.size:
            r = float(np.max(np.abs(p)))
            if r > 0:
                slow = max(slow, -sample_time_s / math.log(r))
    return slow


def _step_response(tfs, n: int) -> np.ndarray:
    from scipy.signal import lfilter

    y = np.ones(n)
    for tf in tfs:
        y = lfilter(tf.b, tf.a, y)
    return y


def check_spec(settling_time_s: float, sample_time_s: float, settling_band: float = 0.05, name: str = "") -> None:
    """Refuse a settling-time spec, sample time or band that no design can be judged against.

    Parameters
    ----------
    settling_time_s, sample_time_s : float
        The spec and the loop sample time, in s.
    settling_band : float
        Fraction of the step.
    name : str
        Prefix of the messages (``"axis y: "``).

    Raises
    ------
    ModelError
        A non-positive or non-finite value, a band outside (0, 1), a spec shorter than
        ``MIN_SETTLING_SAMPLES`` samples, or one so long that its step response would need
        more than ``MAX_HORIZON_SAMPLES`` samples.
    """
    ts, spec, band = float(sample_time_s), float(settling_time_s), float(settling_band)
    if not (math.isfinite(ts) and ts > 0):
        raise ModelError(f"{name}the sample time must be a positive number of seconds, not {sample_time_s!r}")
    if not (0.0 < band < 1.0):
        raise ModelError(f"{name}the settling band must be between 0 and 1 (a fraction such as 0.05), not {band:g}")
    if not (math.isfinite(spec) and spec > 0):
        raise ModelError(f"{name}the settling time must be a positive number of seconds, not {settling_time_s!r}")
    if spec < MIN_SETTLING_SAMPLES * ts:
        raise ModelError(f"{name}a settling time of {spec * 1e3:.4g} ms is only {spec / ts:.3g} sample periods of "
                         f"{ts * 1e3:.4g} ms; ask for at least {MIN_SETTLING_SAMPLES} sample periods "
                         f"({MIN_SETTLING_SAMPLES * ts * 1e3:.4g} ms)")
    if 5.0 * spec / ts > MAX_HORIZON_SAMPLES:
        raise ModelError(f"{name}a settling time of {spec:g} s is {spec / ts:.3g} sample periods of {ts * 1e3:.4g} ms, "
                         f"too long to design and check at that sample time (at most "
                         f"{MAX_HORIZON_SAMPLES * ts / 5:g} s); use a longer sample time")


def horizon(settling_time_s: float, sample_time_s: float, tfs) -> int:
    """Samples of step response to judge a loop on: 5 spec lengths or 12 of its slowest time constants."""
    slow = _slowest_time_constant_s(tfs, sample_time_s)
    if not math.isfinite(slow):
        raise ModelError("the designed loop has a pole on or outside the unit circle")
    t = max(5.0 * settling_time_s, 12.0 * slow)
    return int(min(max(64, math.ceil(t / sample_time_s) + 1), MAX_HORIZON_SAMPLES))


def nominal_settling(tfs, settling_time_s: float, sample_time_s: float,
                     band: float) -> tuple[StepMetrics, np.ndarray]:
    """Metrics and samples of the unit-step response of the series ``tfs``, final value their static gain.

    Parameters
    ----------
    tfs : sequence of DiscreteTF
        The loop, e.g. ``[F, Ĝ₊]`` or ``[Q, Ĝ]``.
    settling_time_s : float
        The spec, which sets the horizon (:func:`horizon`).
    sample_time_s, band : float
        T in s, and the settling band (fraction of the step).

    Returns
    -------
    (StepMetrics, ndarray)
    """
    n = horizon(settling_time_s, sample_time_s, tfs)
    y = _step_response(tfs, n)
    final = float(np.prod([tf.dc_gain() for tf in tfs]))
    return step_metrics(y, sample_time_s, band=band, final=final), y


def solve_tau(plus: DiscreteTF, order: int, settling_time_s: float, sample_time_s: float,
              band: float) -> float | None:
    """The largest τ (s) whose nominal loop ``F_τ Ĝ₊`` settles within the spec (None when none does).

    A geometric grid of 48 values from ``T/50`` to the spec, then bisection (geometric mean) to a
    relative width of 1e-10 between the last τ that settles and the next that does not.
    """
    def settles(tau: float) -> bool:
        m, _ = nominal_settling([filter_tf(tau, order, sample_time_s), plus], settling_time_s, sample_time_s, band)
        return m.settling_time_s <= settling_time_s * (1.0 - 1e-9)  # rounding margin for the final Q Ĝ

    lo_tau = sample_time_s / 50.0
    if not settles(lo_tau):
        return None
    grid = np.geomspace(lo_tau, settling_time_s, 48)
    ok = np.array([settles(t) for t in grid])
    last = int(np.flatnonzero(ok)[-1])
    if last == grid.size - 1:
        return float(grid[-1])
    lo, hi = float(grid[last]), float(grid[last + 1])
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        if settles(mid):
            lo = mid
        else:
            hi = mid
        if hi / lo - 1.0 < 1e-10:
            break
    return lo

