"""The start of a broadband fit: the record's frequency response fitted by vector fitting, any order up to 24.

:func:`start_data` estimates the record's non-parametric frequency response: per line of the period, the
DFTs averaged over whole periods (the first dropped: the transient) for a periodic input (a multisine played
several times: exact lines, no leakage); else the H1 estimate (Welch, Hann window, segments of about N/32
samples) on the excited bins.  The response, with the half sample of the zero-order hold taken out
(``H e^(j w T / 2)``: the sampled model of a continuous ``G`` is ``G e^(-j w T / 2)`` to first order in
``w T``), is what the frequency-response fit of :mod:`.frf_refine` fits in ``s`` (vector fitting with
pole relocation, conjugate pairs, stable poles, a delay, orders up to 24 chosen against the noise), with
every pole kept within what the sample time resolves.  Only a start: the time-domain output-error fit
(:mod:`.broadband`) then fits the exact ZOH model on every sample, so the approximation near the Nyquist
frequency costs iterations, not accuracy.  Points up to 0.3 times the sample rate are used: above it the
response of a sampled model is not rational in s (aliasing of the ZOH), and the fit would spend poles there.
"""

from __future__ import annotations

import warnings

import numpy as np

from piezo_ident.errors import FitError, InputError
from piezo_ident.identify.dynamics.order_search import Candidate

#: input spectrum lines count down to this fraction of the strongest bin's power (60 dB)
LINE_THRESHOLD = 1e-6
#: the start uses at most this many lines (half log-spaced, half evenly spaced)
START_MAX_POINTS = 2000
#: the top of the fitted band, as a fraction of the sample rate
TOP_FRACTION = 0.3


def _periodic(u, y, period: int):
    """``(f index, H, coherence, averages)`` per excited line of the period, or None when too few periods."""
    k = u.size // period
    if k < 3:
        return None
    first = 1                                       # the first period holds the transient
    fu = np.fft.rfft(u[first * period: k * period].reshape(k - first, period), axis=1)
    fy = np.fft.rfft(y[first * period: k * period].reshape(k - first, period), axis=1)
    su, sy = fu.mean(axis=0), fy.mean(axis=0)
    power = np.abs(su) ** 2
    power[0] = 0.0
    idx = np.flatnonzero(power > LINE_THRESHOLD * power.max())
    if idx.size < 3:
        return None
    h = sy[idx] / su[idx]
    # the output's spread over the periods is its noise: the coherence of the averaged line
    var = np.sum(np.abs(fy[:, idx] - sy[idx]) ** 2, axis=0) / max((k - first - 1) * (k - first), 1)
    snr = np.abs(sy[idx]) ** 2 / np.maximum(var, 1e-300)
    return idx, h, np.sqrt(snr / (1.0 + snr)), k - first


def start_data(rec, max_delay_s: float):
    """The frequency response of the record as data of the continuous fit: ``(data, coherence, averages)``.

    Raises
    ------
    InputError
        Fewer than 3 excited lines below 0.3 times the sample rate.
    """
    from scipy.signal import csd, welch

    from piezo_ident.identify.dynamics.frequency import _FrfData
    from piezo_ident.identify.frf_estimate import input_period

    fs = 1.0 / rec.ts
    uc, yc = rec.u - np.mean(rec.u), rec.y - np.mean(rec.y)
    period = input_period(rec.u)
    found = _periodic(uc, yc, period) if period is not None else None
    if found is not None:
        idx, h, coh, periods = found
        f = idx * fs / period
        averages = 1                                # the coherence is that of the averaged line already
        line_noise = ("periods", int(periods))
    else:
        seg = int(min(2 ** np.round(np.log2(max(rec.n / 32, 256))), rec.n))
        f, puu = welch(uc, fs=fs, nperseg=seg)
        _, pyy = welch(yc, fs=fs, nperseg=seg)
        _, puy = csd(uc, yc, fs=fs, nperseg=seg)
        keep = np.flatnonzero((f > 0) & (puu > LINE_THRESHOLD * np.max(puu)) & (pyy > 0))
        f, h = f[keep], puy[keep] / puu[keep]
        coh = np.sqrt(np.clip(np.abs(puy[keep]) ** 2 / (puu[keep] * pyy[keep]), 0.0, 1.0))
        averages = max((rec.n - seg) // (seg // 2) + 1, 1)
        line_noise = ("segments", int(averages))
    band = f <= TOP_FRACTION * fs
    f, h, coh = f[band], h[band], coh[band]
    if f.size < 3:
        raise InputError("the input excites fewer than 3 frequency lines below 0.3 times the sample rate")
    if f.size > START_MAX_POINTS:
        half = START_MAX_POINTS // 2
        pick = np.union1d(np.round(np.geomspace(1, f.size, half)).astype(int) - 1,
                          np.round(np.linspace(0, f.size - 1, half)).astype(int))
        f, h, coh = f[pick], h[pick], coh[pick]
    coh = np.maximum(coh, 1e-6)
    data = _FrfData.build(f, h * np.exp(1j * np.pi * f * rec.ts), coh, rec.ts, False, max_delay_s)
    data.cap_to_sample_time = True
    # how each line's noise is known: from the spread over this many periods (the coherence of the averaged
    # line), or from this many Welch segments (the coherence of one segment)
    data.line_noise = line_noise
    return data, coh, int(averages)


class StartFitter:
    """The frequency-response fit of one order (or of the orders it chooses), as the time-domain search's start.

    ``__call__(n_zeros, n_poles)`` returns a :class:`Candidate` whose payload is ``(form, theta, K, delay_s)``
    (or its error); :meth:`choose` the fit's own choice of orders up to ``max_poles``.
    """

    def __init__(self, data, coherence, averages: int, max_delay_s: float):
        self.data, self.coherence, self.averages = data, coherence, averages
        self.max_delay_s = max_delay_s
        self._done: dict = {}

    def _fit(self, n_zeros, n_poles, max_poles: int):
        from piezo_ident.identify.dynamics.frequency import _OrderFitter
        from piezo_ident.identify.dynamics.frf_refine import fit_frf
        from piezo_ident.identify.dynamics.rational import RationalForm

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")         # a start: the time-domain fit says what holds
            est = fit_frf(self.data, n_zeros=n_zeros, n_poles=n_poles, max_poles=max_poles, weighting="coherence",
                          band_hz=None, order_fitter=_OrderFitter, averages=self.averages, coherence=self.coherence)
        form, theta = RationalForm.from_roots(est.dynamics.zeros, est.dynamics.poles, self.data.omega_ref)
        nz, npl = form.nz, form.np_
        cand = Candidate(nz, npl, nz + npl + 2, payload=(form, theta, float(est.static_gain),
                                                         float(min(est.delay_s, self.max_delay_s))))
        self._done[(nz, npl)] = cand
        return cand

    def __call__(self, n_zeros: int, n_poles: int) -> Candidate:
        if (n_zeros, n_poles) in self._done:
            return self._done[(n_zeros, n_poles)]
        try:
            cand = self._fit(n_zeros, n_poles, max(n_poles, 1))
        except (FitError, InputError, np.linalg.LinAlgError, ValueError) as exc:
            cand = Candidate(n_zeros, n_poles, n_zeros + n_poles + 2, error=str(exc))
        self._done[(n_zeros, n_poles)] = cand
        return cand

    def choose(self, max_poles: int) -> Candidate:
        """The frequency-response fit's own orders (up to ``max_poles`` poles)."""
        try:
            return self._fit(None, None, max_poles)
        except (FitError, InputError, np.linalg.LinAlgError, ValueError) as exc:
            raise FitError(f"the record's frequency response cannot be fitted for a start ({exc})") from None
