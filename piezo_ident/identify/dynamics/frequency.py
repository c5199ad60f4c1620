"""Fit ``G(s) = K D(s) exp(-s delay_s)`` (D(0) = 1) to a measured frequency response.

The checks of the data (:class:`_FrfData`), the band and the weighting are here; the method is in
:mod:`.frf_search` (vector fitting with pole relocation for the delay, the orders up to 24 poles and the start,
the order chosen against the noise of the richest fit) and :mod:`.frf_refine` (Levenberg-Marquardt of K, D(s)
and the delay on the weighted complex error, weights on the model, what the band cannot tell pruned).

A response measured on the sampled rig (ZOH input, the sensor read before the new input) is not rational in s
near the Nyquist frequency: its search runs on the points below 0.3 times the sample rate with the ZOH's half
sample and sinc taken out (:func:`~piezo_ident.identify.dynamics.frf_sampled.start_points`), and the chosen
model is refined on every in-band point as its exact ZOH-sampled response, in partial fractions
(:mod:`.frf_sampled`), where the roots beyond the band it does not need are dropped and a mode above the
search's band is added (:func:`~piezo_ident.identify.dynamics.frf_refine.fit_frf`).

Relative error (the default): a stage's response spans decades in magnitude and an absolute complex error
would fit the low-frequency plateau and ignore the high-frequency decades; the relative error weights each point
by its own magnitude, like a log-magnitude/phase error.  Where a coherence is given the points are weighted by
``coh / sqrt(1 - coh^2)``: the relative variance of an H1 estimate grows with ``(1 - coh^2) / coh^2`` (Bendat
and Piersol), floored at ``1 - coh^2 = 1e-3``.
"""

from __future__ import annotations

import numpy as np

from piezo_ident.errors import FitError, InputError
from piezo_ident.identify.dynamics.estimate import DynamicsEstimate
from piezo_ident.identify.dynamics.frf_sampled import SampledModel, start_points
from piezo_ident.identify.dynamics.rational import RationalForm, continuous_response, format_root
from piezo_ident.threads import one_blas_thread

#: complex points needed per real parameter (K, delay, zeros, poles)
POINTS_PER_PARAMETER = 2
#: 1 - coh^2 is floored here: beyond it an FRF's error is set by leakage and nonlinearity, not by the coherence
COHERENCE_FLOOR = 1e-3
#: a fitted pole beyond this multiple of the top measured frequency is not carried by the data
POLE_BAND_FACTOR = 10.0
#: a pole with |p| T above this decays within one sample: sampled data cannot show it
MAX_POLE_TIMES_TS = 4.0


def fit_frequency_response(frequency_hz, response, *, coherence=None, n_zeros: int | None = None,
                           n_poles: int | None = None, max_poles: int | None = None,
                           sample_time_s: float | None = None, sampled: bool = False,
                           max_delay_s: float | None = None, band_hz=None, weighting: str | None = None,
                           averages: int | None = None, check_convention: bool = True) -> DynamicsEstimate:
    """Fit K, D(s) (D(0) = 1) and an input delay to a measured frequency response.

    Parameters
    ----------
    frequency_hz : array_like, shape (M,)
        Strictly increasing positive frequencies in Hz.
    response : array_like of complex, shape (M,)
        The response, output unit per V (µm/V).
    coherence : array_like, shape (M,), optional
        Coherence (0..1) of each point; weights the fit (module docstring).
    n_zeros, n_poles : int, optional
        Force the orders; the ones not given are chosen from the data (module docstring).
    max_poles : int, optional
        Largest number of poles tried when ``n_poles`` is not given (default 24).
    sample_time_s : float, optional
        Sample time of the rig, stored in the result (and used when ``sampled``).
    sampled : bool
        The response was measured on the sampled rig (sensor read before the new input, ZOH input):
        the model is compared as its exact ZOH-sampled response.  Needs ``sample_time_s``.
    max_delay_s : float, optional
        Largest delay tried (default: 20 sample times when known, else 4 periods of the top frequency).
    band_hz : (float, float), optional
        Fit only the points within this band (Hz); the metrics are those of the band.
    weighting : {'relative', 'absolute', 'coherence'}, optional
        The error minimised (:mod:`.frf_search`); default ``coherence`` when a coherence is given, else
        ``relative``.
    averages : int, optional
        Number of averages of an H1 estimate whose ``coherence`` is given: the noise level then follows
        from the coherence.
    check_convention : bool
        Refuse a response that looks like the conjugate phase convention (a measured file's); False for a
        response the caller estimated itself (the joint fit's start), whose weak paths' phase wanders.

    Returns
    -------
    DynamicsEstimate
        ``metrics``: ``relative_error_rms`` (of ``G/H - 1`` over all points), ``weighted_residual_rms``,
        ``noise_estimate`` (relative, model-free), ``noise_ratio``, ``fit_percent``, ``n_points``,
        ``n_parameters``, ``band_hz``, ``converged``, ``iterations``.

    Raises
    ------
    InputError
        Frequencies not strictly increasing or not positive, non-finite values, a coherence outside
        0..1, arrays of different lengths, ``sampled`` without a sample time.
    FitError
        Too few points for the order, a fitted pole beyond what the data show, no usable start.

    References
    ----------
    Paper eq. 6-8 (the form of D(s)); docs/file-formats.md, MODEL.json (``static_gain``, ``delay_s``).
    """
    with one_blas_thread():
        from piezo_ident.identify.dynamics.frf_refine import fit_frf
        from piezo_ident.identify.dynamics.frf_search import FRF_MAX_POLES, band_mask, check_weighting

        from piezo_ident.identify.dynamics.frf_checks import check_fitted_frf, check_phase_convention

        _FrfData.build(frequency_hz, response, coherence, sample_time_s, sampled, max_delay_s)   # checks all points
        if check_convention:
            check_phase_convention(frequency_hz, response)
        _check_orders(n_zeros, n_poles)
        weighting = check_weighting(weighting, coherence is not None)
        f = np.asarray(frequency_hz, dtype=float).ravel()
        h = np.asarray(response, dtype=complex).ravel()
        keep = band_mask(f, band_hz)
        coh = None if coherence is None else np.asarray(coherence, dtype=float).ravel()[keep]
        data = _FrfData.build(f[keep], h[keep], coh, sample_time_s, sampled, max_delay_s)
        if weighting == "relative" and coh is not None:
            data.weight = np.ones(data.omega.size)
        max_poles = FRF_MAX_POLES if max_poles is None else int(max_poles)
        if n_zeros is not None and n_poles is not None and n_zeros + n_poles + 2 > data.max_parameters():
            raise FitError(f"{data.omega.size} points cannot carry {n_zeros} zeros and {n_poles} poles: "
                           f"{n_zeros + n_poles + 2} parameters need at least "
                           f"{POINTS_PER_PARAMETER * (n_zeros + n_poles + 2)} points")
        if sampled:
            # the search in s on the points where D(s) shows through the ZOH (its distortion taken out), the
            # refinement on the exact ZOH model over every in-band point (frf_sampled); absolute weighting is not
            # offered there: on the simulated stages it left the modes above the plateau's decades unfitted
            if weighting == "absolute":
                raise InputError("a response measured on the sampled rig is fitted with relative or coherence "
                                 "weighting, not absolute")
            low, h_low = start_points(f[keep], h[keep], sample_time_s)
            search = _FrfData.build(f[keep][low], h_low, None if coh is None else coh[low], sample_time_s, False,
                                    data.max_delay_s)
            search.cap_to_sample_time = True
            search.weight = data.weight[low].copy()
            est = fit_frf(search, n_zeros=n_zeros, n_poles=n_poles, max_poles=max(max_poles, n_poles or 0),
                          weighting=weighting, band_hz=band_hz, order_fitter=_OrderFitter, full=(2 * np.pi * f, h),
                          averages=averages, coherence=None if coh is None else coh[low], target=data)
        else:
            est = fit_frf(data, n_zeros=n_zeros, n_poles=n_poles, max_poles=max(max_poles, n_poles or 0),
                          weighting=weighting, band_hz=band_hz, order_fitter=_OrderFitter, full=(2 * np.pi * f, h),
                          averages=averages,
                          coherence=coh)
        check_fitted_frf(est, forced=n_zeros is not None and n_poles is not None, sampled=bool(sampled),
                         top_hz=float(f[keep][-1]))
        return est


def _check_orders(n_zeros, n_poles) -> None:
    for name, v in (("n_zeros", n_zeros), ("n_poles", n_poles)):
        if v is not None and (int(v) != v or v < 0):
            raise InputError(f"{name} must be a whole number >= 0, not {v}")
    if n_poles is not None and n_poles < 1:
        raise InputError("D(s) needs at least one pole")
    if n_zeros is not None and n_poles is not None and n_zeros > n_poles:
        raise InputError(f"{n_zeros} zeros and {n_poles} poles: D(s) must be proper (no more zeros than poles)")


class _FrfData:
    """Validated frequency-response data, weights and the delay grid."""

    def __init__(self, omega, h, weight, sample_time_s, sampled, max_delay_s):
        self.omega, self.h, self.weight = omega, h, weight
        self.noise_level = None        # expected RMS of the weighted residual when known (else model-free)
        # poles kept within what the sample time resolves even for a continuous model (a sampled record's start)
        self.cap_to_sample_time = False
        self.s = 1j * omega
        self.sample_time_s, self.sampled = sample_time_s, sampled
        self.omega_ref = float(np.sqrt(omega[0] * omega[-1]))
        top = omega[-1]
        self.max_delay_s = max_delay_s
        step = 0.5 * np.pi / top
        self.delay_grid = np.arange(0.0, max_delay_s + 0.5 * step, step)
        self.delay_unit = sample_time_s if sampled else 1.0 / top

    @classmethod
    def build(cls, frequency_hz, response, coherence, sample_time_s, sampled, max_delay_s) -> "_FrfData":
        f = np.asarray(frequency_hz, dtype=float).ravel()
        h = np.asarray(response, dtype=complex).ravel()
        if f.size != h.size:
            raise InputError(f"the frequency response has {f.size} frequencies but {h.size} response values")
        if f.size < 3:
            raise InputError(f"a frequency response needs at least 3 points, not {f.size}")
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(h))):
            bad = int(np.flatnonzero(~(np.isfinite(f) & np.isfinite(h)))[0])
            raise InputError(f"the frequency response has a NaN or infinite value at point {bad + 1}")
        if f[0] <= 0:
            raise InputError(f"frequencies must be positive: the first is {f[0]:g} Hz")
        if np.any(np.diff(f) <= 0):
            k = int(np.flatnonzero(np.diff(f) <= 0)[0])
            raise InputError(f"frequencies must be strictly increasing: point {k + 2} ({f[k + 1]:g} Hz) follows "
                             f"{f[k]:g} Hz")
        if np.any(h == 0):
            raise InputError(f"the response is exactly zero at point {int(np.flatnonzero(h == 0)[0]) + 1}: a relative "
                             "error cannot be formed there; drop that point")
        weight = np.ones(f.size)
        if coherence is not None:
            coh = np.asarray(coherence, dtype=float).ravel()
            if coh.size != f.size:
                raise InputError(f"the coherence has {coh.size} values but the response {f.size}")
            if not np.all(np.isfinite(coh)) or np.any((coh < 0) | (coh > 1)):
                k = int(np.flatnonzero(~(np.isfinite(coh) & (coh >= 0) & (coh <= 1)))[0])
                raise InputError(f"the coherence must lie in 0..1, but point {k + 1} ({f[k]:g} Hz) has {coh[k]:g}")
            if np.all(coh == 0):
                raise InputError("the coherence is zero at every point: the response carries no information")
            c2 = coh**2
            weight = np.sqrt(c2 / np.maximum(1.0 - c2, COHERENCE_FLOOR))
            weight = weight / np.sqrt(np.mean(weight[weight > 0] ** 2))
        if sample_time_s is not None and not (np.isfinite(sample_time_s) and sample_time_s > 0):
            raise InputError(f"the sample time must be positive, not {sample_time_s}")
        if sampled:
            if sample_time_s is None:
                raise InputError("a response measured on the sampled rig needs its sample time (sample_time_s=...)")
            if f[-1] > 0.5 / sample_time_s * (1 + 1e-9):
                raise InputError(f"the response goes up to {f[-1]:g} Hz, beyond the Nyquist frequency "
                                 f"{0.5 / sample_time_s:g} Hz of the sample time {sample_time_s:g} s")
        if max_delay_s is None:
            max_delay_s = 20.0 * sample_time_s if sample_time_s else 4.0 / f[-1]
        if not (np.isfinite(max_delay_s) and max_delay_s >= 0):
            raise InputError(f"the largest delay must be >= 0 s, not {max_delay_s}")
        return cls(2 * np.pi * f, h, weight, None if sample_time_s is None else float(sample_time_s),
                   bool(sampled), float(max_delay_s))

    def pole_range(self) -> tuple[float, float]:
        """Range of pole magnitudes (rad/s) the fit may use: two decades below the band to beyond its top."""
        hi = POLE_BAND_FACTOR * self.omega[-1]
        if self.sampled or self.cap_to_sample_time:
            hi = min(hi, MAX_POLE_TIMES_TS / self.sample_time_s)
        return self.omega[0] / 100.0, hi

    def max_parameters(self) -> int:
        return int(np.count_nonzero(self.weight > 0) // POINTS_PER_PARAMETER)

    def model(self, form: RationalForm, theta: np.ndarray, gain: float, delay_s: float) -> np.ndarray:
        if self.sampled:
            if getattr(self, "_zoh", None) is None:
                self._zoh = SampledModel(self.omega, self.sample_time_s)
            return self._zoh.response(form, theta, gain, delay_s)
        return continuous_response(form, theta, gain, delay_s, self.omega)


_NOT_SAMPLED = "a response of the sampled rig is refined on its exact sampled model, not as a continuous one"


class _OrderFitter:
    """One model's residual, Jacobian and checks on the data (the refinement's ``order_fitter``).

    Continuous models only: a response of the sampled rig is refined on the partial fractions of
    :mod:`.frf_sampled` (exact at 24 poles).
    """

    def __init__(self, data: _FrfData, strict: bool):
        self.data, self.strict = data, strict

    def residual(self, form, k_unit, x, d=None):
        d = self.data if d is None else d
        if d.sampled:
            raise FitError(_NOT_SAMPLED)
        g = d.model(form, x[:-2], x[-2] * k_unit, x[-1] * d.delay_unit)
        r = d.weight * (g / d.h - 1.0)
        return np.concatenate([r.real, r.imag])

    def jacobian(self, form, k_unit, x, d=None, base=None):
        """d residual / d x (continuous models)."""
        d = self.data if d is None else d
        if d.sampled:
            raise FitError(_NOT_SAMPLED)
        logd, dlog = form.log_response(x[:-2], d.s)
        gh = d.weight * x[-2] * k_unit * np.exp(logd - d.s * x[-1] * d.delay_unit) / d.h
        cols = np.column_stack([dlog, np.full(d.s.size, 1.0 / x[-2]), -d.s * d.delay_unit]) * gh[:, None]
        return np.vstack([cols.real, cols.imag])

    def _check(self, form: RationalForm, x: np.ndarray) -> str | None:
        """Why the data cannot carry this order (a pole beyond the measured band), or None."""
        d = self.data
        _, poles = form.roots(x[:-2])
        top = d.omega[-1]
        for p in poles:
            if abs(p) > 0.99 * POLE_BAND_FACTOR * top:
                return (f"the data cannot carry {form.np_} poles: the fitted pole at {format_root(p)} rad/s lies "
                        f"beyond {POLE_BAND_FACTOR:g} times the top measured frequency ({top / (2 * np.pi):.4g} Hz); "
                        "use fewer poles")
            if d.sampled and (abs(p) * d.sample_time_s > 0.99 * MAX_POLE_TIMES_TS
                              or abs(p.imag) * d.sample_time_s > np.pi):
                return (f"the data cannot carry {form.np_} poles: the fitted pole at {format_root(p)} rad/s is faster "
                        f"than the sample time {d.sample_time_s:g} s resolves; use fewer poles")
        return None
