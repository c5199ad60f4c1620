"""Fit ``G(s) = K D(s) exp(-s delay_s)`` (D(0) = 1) to a measured frequency response.

Method, and why:

1. **Start: vector fitting over a grid of delays.**  For each delay on a grid (phase steps of a
   quarter turn at the top frequency, up to ``max_delay_s``) the delay is taken out of the data and
   the poles are found by vector fitting (Gustavsen and Semlyen 1999): Sanathanan-Koerner
   iterations written in a partial-fraction basis, in its relaxed form (Gustavsen 2006), which stays
   well conditioned over decades of frequency; its starting pole pairs sit at the resonance peaks of
   ``|H|`` (a lightly damped mode in a noisy top decade is otherwise missed), the rest spread over the band.  With the
   poles fixed, K and the numerator of the asked number of zeros follow by linear least squares.
   The three best delays of the grid give the starts of step 2.
2. **Refinement: weighted nonlinear least squares on the relative complex error** ``G(jw)/H - 1``
   of K, D(s) and the delay jointly (``scipy.optimize.least_squares``, bounded).  Relative error: a stage's response spans
   decades in magnitude and an absolute complex error would fit the low-frequency plateau and
   ignore the high-frequency decades (or, weighted by 1/f, over-weight them); the relative error
   weights each point by its own magnitude, like a log-magnitude/phase error, and its variance
   is uniform for measurement noise proportional to the response.  Where a coherence is given the
   points are weighted by ``coh / sqrt(1 - coh^2)``: the relative variance of an H1 estimate grows
   with ``(1 - coh^2) / coh^2`` (Bendat and Piersol), floored at ``1 - coh^2 = 1e-3``.
3. **Order** (when not forced): candidates by increasing ``zeros + poles``, fewer zeros first; BIC
   on the weighted relative error; the search ends at the first level whose residual is at the
   noise level, estimated without the model from the second differences of the residual along
   frequency (robust median; a residual that is noise alone has the same RMS, one with a missed
   mode or misplaced zeros has structure and a larger RMS).  Ties go to fewer parameters, then
   to fewer zeros, so a lightly damped mode is not replaced by a pair of zeros.

The standard deviations come from ``s^2 (J^T J)^-1`` at the optimum, ``s^2`` the weighted residual
variance (so they hold when the weights are right up to a common factor), mapped to the roots and
to the modes' frequencies and dampings to first order.
"""

from __future__ import annotations

import numpy as np

from piezo_ident.errors import FitError, InputError
from piezo_ident.identify.dynamics.vectfit import real_realisation, resonance_peaks
from piezo_ident.identify.dynamics.estimate import DynamicsEstimate, warn_not_converged
from piezo_ident.identify.dynamics.frf_sampled import SampledModel, start_points
from piezo_ident.identify.dynamics.numdiff import forward_points
from piezo_ident.identify.dynamics.order_search import Candidate, bic, order_grid, search_orders
from piezo_ident.identify.dynamics.rational import (RationalForm, continuous_response, covariance, format_root,
                                                    least_squares_qr, levenberg_marquardt, root_uncertainty,
                                                    sampled_response)
from piezo_ident.identify.dynamics.sampled import sampled_ratios
from piezo_ident.threads import one_blas_thread

#: candidate orders go up to this many poles by default
MAX_POLES = 8
#: complex points needed per real parameter (K, delay, zeros, poles)
POINTS_PER_PARAMETER = 2
#: 1 - coh^2 is floored here: beyond it an FRF's error is set by leakage and nonlinearity, not by the coherence
COHERENCE_FLOOR = 1e-3
#: residual RMS up to this multiple of the model-free noise estimate counts as the noise level
NOISE_RATIO_LIMIT = 1.3
#: vector-fitting iterations per delay of the grid
VF_ITERATIONS = 8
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
            # refinement on the exact ZOH model over every in-band point (frf_sampled)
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


def search_frf_orders(data: "_FrfData", n_zeros, n_poles, max_poles):
    """Check the asked orders and fit them (or search them): ``(fitter, chosen, tried)``."""
    _check_orders(n_zeros, n_poles)
    forced = n_zeros is not None and n_poles is not None
    limit = data.max_parameters()
    if forced and n_zeros + n_poles + 2 > limit:
        raise FitError(f"{data.omega.size} points cannot carry {n_zeros} zeros and {n_poles} poles: "
                       f"{n_zeros + n_poles + 2} parameters need at least {POINTS_PER_PARAMETER * (n_zeros + n_poles + 2)} "
                       "points")
    orders = [zp for zp in order_grid(max(int(max_poles), n_poles or 0), n_zeros, n_poles) if sum(zp) + 2 <= limit]
    if not orders:
        raise FitError(f"{data.omega.size} points are too few for any order asked")
    fitter = _OrderFitter(data, strict=forced)
    if forced:
        chosen = fitter(n_zeros, n_poles)
        if chosen.error is not None:
            raise FitError(chosen.error)
        tried = [chosen]
    else:
        chosen, tried = search_orders(orders, fitter)
    return fitter, chosen, tried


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
        # e^(-j w T) of the sampled model, as sampled_response forms it
        self.zinv = np.exp(-1j * omega * sample_time_s) if sampled else None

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


# --------------------------------------------------------------------------- starts


def _vf_basis(s: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """Real partial-fraction basis: 1/(s-a) for a real pole, the pair's two real combinations for a complex one."""
    cols = []
    for p in poles:
        if p.imag < 0:
            continue
        if p.imag == 0:
            cols.append(1.0 / (s - p))
        else:
            cols += [1.0 / (s - p) + 1.0 / (s - p.conjugate()), 1j / (s - p) - 1j / (s - p.conjugate())]
    return np.column_stack(cols)


def _clean_poles(p: np.ndarray) -> np.ndarray:
    """Conjugate-closed and stable (unstable poles reflected), complex ones as exact pairs."""
    out = []
    p = np.asarray(p, dtype=complex)
    p = np.where(p.real >= 0, complex(0, 0) - np.abs(p.real) - 1e-9 * np.abs(p) + 1j * p.imag, p)
    upper = [z for z in p if z.imag > 1e-9 * abs(z)]
    reals = [complex(z.real) for z in p if abs(z.imag) <= 1e-9 * abs(z)]
    for z in upper:
        out += [z, z.conjugate()]
    out += reals
    out = out[: p.size]
    while len(out) < p.size:            # a pair lost its partner to rounding: fill with real poles
        out.append(complex(reals[0] if reals else -abs(p[0])))
    return np.array(out, dtype=complex)


def vector_fit_poles(s: np.ndarray, h: np.ndarray, weight: np.ndarray, n_poles: int,
                     iterations: int = VF_ITERATIONS, peaks: np.ndarray | None = None) -> np.ndarray:
    """Poles of a rational fit to ``h(s)`` by vector fitting (relocation of the zeros of sigma).

    ``weight`` multiplies each equation (``w / |h|`` for a relative error).  Poles start as
    lightly damped pairs spread logarithmically over the band (a real one more for an odd count),
    the first ones at the resonance peaks of ``|h|`` (``peaks``, rad/s: :func:`resonance_peaks` when not given).
    """
    w_abs = np.abs(s.imag)
    lo, hi = w_abs[0], w_abs[-1]
    n_pairs = n_poles // 2
    peaks = (resonance_peaks(w_abs, h) if peaks is None else np.asarray(peaks, dtype=float))[:n_pairs]
    rest = n_pairs - peaks.size
    im = np.geomspace(lo, hi, rest) if rest > 1 else np.array([np.sqrt(lo * hi)] * rest)
    im = np.concatenate([peaks, im])
    poles = [complex(-0.01 * b, b) for b in im]
    poles = [q for p in poles for q in (p, p.conjugate())]
    if n_poles % 2:
        poles.append(complex(-np.sqrt(lo * hi)))
    poles = np.array(poles, dtype=complex)
    ones, minus_h, w_col = np.ones(s.size), -h, weight[:, None]
    row_w = np.linalg.norm(weight * h) / s.size
    br = np.zeros(2 * s.size + 1)
    br[-1] = row_w * s.size
    for _ in range(iterations):
        phi = _vf_basis(s, poles)
        n = phi.shape[1]
        # relaxed vector fitting (Gustavsen 2006): sigma = dt + sum ct phi, with sum Re(sigma) fixed
        a = np.column_stack([phi, ones, minus_h[:, None] * phi, minus_h]) * w_col
        relax = np.zeros(2 * n + 2)
        relax[n + 1:2 * n + 1] = np.sum(phi.real, axis=0)
        relax[-1] = s.size
        sol = least_squares_qr(np.vstack([a.real, a.imag, row_w * relax]), br)
        dt = sol[-1]
        if not abs(dt) > 1e-8:
            dt = 1.0
        ct = sol[n + 1: 2 * n + 1] / dt
        # sigma(s) = 1 + ct^T (sI - A)^-1 b: its zeros are eig(A - b ct^T)
        amat, bvec = real_realisation(poles)
        new = np.linalg.eigvals(amat - np.outer(bvec, ct))
        if not np.all(np.isfinite(new)):
            break
        poles = _clean_poles(new)
    return poles


def numerator_fit(data: _FrfData, hd: np.ndarray, poles: np.ndarray, n_zeros: int):
    """K and the zeros for fixed poles by linear least squares on the relative error: ``(K, zeros, cost)`` or None."""
    x = data.s / data.omega_ref
    den = np.prod(1.0 - data.s[:, None] / poles[None, :], axis=1)
    rows = (x[:, None] ** np.arange(n_zeros + 1)[None, :]) / (den * hd)[:, None] * data.weight[:, None]
    ar = np.vstack([rows.real, rows.imag])
    br = np.concatenate([data.weight, np.zeros(data.weight.size)])
    g = least_squares_qr(ar, br)
    if not (np.all(np.isfinite(g)) and abs(g[0]) > 0):
        return None
    cost = float(np.sum((ar @ g - br) ** 2))
    zeros = np.roots((g / g[0])[::-1]) * data.omega_ref if n_zeros else np.zeros(0, complex)
    if zeros.size != n_zeros or np.any(zeros == 0) or not np.all(np.isfinite(zeros)):
        return None
    return float(g[0].real), _clean_zeros(zeros), cost


def _clean_zeros(z: np.ndarray) -> np.ndarray:
    out, used = [], np.zeros(z.size, bool)
    for i, r in enumerate(z):
        if used[i]:
            continue
        used[i] = True
        if abs(r.imag) <= 1e-7 * abs(r):
            out.append(complex(r.real))
            continue
        j = min((j for j in range(z.size) if not used[j]), key=lambda j: abs(z[j] - r.conjugate()), default=None)
        if j is None:
            out.append(complex(r.real))
            continue
        used[j] = True
        m = 0.5 * (r + z[j].conjugate())
        out += [complex(m.real, abs(m.imag)), complex(m.real, -abs(m.imag))]
    return np.array(out, dtype=complex)


# --------------------------------------------------------------------------- one order


def local_noise(r: np.ndarray) -> float:
    """RMS of the noise in a complex sequence ordered by frequency, from its robust second differences.

    ``|r[k+1] - 2 r[k] + r[k-1]|^2`` of white complex noise of variance ``s^2`` is exponential with
    mean ``6 s^2``, median ``6 s^2 ln 2``; a smooth trend (model error) is removed by the differences,
    and the median ignores the few points of a sharp one.
    """
    d = r[2:] - 2.0 * r[1:-1] + r[:-2]
    return float(np.sqrt(np.median(np.abs(d) ** 2) / (6.0 * np.log(2.0))))


class _OrderFitter:
    """Fits one order at a time (vector-fitting poles cached per pole count) and builds the result."""

    def __init__(self, data: _FrfData, strict: bool):
        self.data, self.strict = data, strict
        self._vf: dict[int, list] = {}
        self._delays = None

    def _delayed(self) -> list:
        """Per delay of the grid: ``(tau, hd, weight / |hd|, resonance peaks of |hd|)``, the same for every order."""
        if self._delays is None:
            d = self.data
            half = np.exp(1j * d.omega * d.sample_time_s / 2) if d.sampled else 1.0
            self._delays = []
            for tau in d.delay_grid:
                hd = d.h * np.exp(1j * d.omega * tau) * half
                with np.errstate(all="ignore"):
                    self._delays.append((tau, hd, d.weight / np.abs(hd), resonance_peaks(d.omega, hd)))
        return self._delays

    def _vf_poles(self, n_poles: int) -> list:
        if n_poles not in self._vf:
            d = self.data
            out = []
            for tau, hd, w, peaks in self._delayed():
                with np.errstate(all="ignore"):
                    try:
                        out.append((tau, hd, vector_fit_poles(d.s, hd, w, n_poles, peaks=peaks)))
                    except np.linalg.LinAlgError:
                        continue
            self._vf[n_poles] = out
        return self._vf[n_poles]

    def starts(self, n_zeros: int, n_poles: int) -> list:
        """The best three delays of the grid, each with its vector-fitting poles and least-squares numerator."""
        ranked = []
        for tau, hd, poles in self._vf_poles(n_poles):
            with np.errstate(all="ignore"):
                num = numerator_fit(self.data, hd, poles, n_zeros)
            if num is not None:
                ranked.append((num[2], tau, num[0], num[1], poles))
        ranked.sort(key=lambda r: r[0])
        picked = []
        step = self.data.delay_grid[1] if self.data.delay_grid.size > 1 else 1.0
        for r in ranked:
            if all(abs(r[1] - q[1]) > 1.5 * step for q in picked):
                picked.append(r)
            if len(picked) == 3:
                break
        return picked

    def residual(self, form, k_unit, x, d=None):
        d = self.data if d is None else d
        if d.sampled:
            return self._sampled_residuals(form, k_unit, np.asarray(x, dtype=float)[None, :], d)[0]
        g = d.model(form, x[:-2], x[-2] * k_unit, x[-1] * d.delay_unit)
        r = d.weight * (g / d.h - 1.0)
        return np.concatenate([r.real, r.imag])

    @staticmethod
    def _sampled_residuals(form, k_unit, xs, d):
        """The residuals of the sampled model at each row of ``xs`` (one compiled call for all rows)."""
        ratios = sampled_ratios(form, xs[:, :-2], xs[:, -1] * d.delay_unit, d.sample_time_s, d.zinv)
        r = d.weight * ((xs[:, -2] * k_unit)[:, None] * ratios / d.h - 1.0)
        return np.hstack([r.real, r.imag])

    def jacobian(self, form, k_unit, x, d=None, base=None):
        """d residual / d x: forward differences for the sampled model (``base``: the residual at x, when known)."""
        d = self.data if d is None else d
        if d.sampled:
            base = self.residual(form, k_unit, x, d) if base is None else base
            jac = np.zeros((base.size, x.size))
            gain = x.size - 2
            moved = [i for i in range(x.size) if not (i == gain and x[i] != 0.0)]
            steps, xs = forward_points(x, moved, relative_step=1e-7)
            moved_r = self._sampled_residuals(form, k_unit, xs, d)
            for k, i in enumerate(moved):
                jac[:, i] = (moved_r[k] - base) / steps[k]
            if x[gain] != 0.0:              # the gain: the response is proportional to it
                jac[:, gain] = (base + np.concatenate([d.weight, np.zeros_like(d.weight)])) / x[gain]
            return jac
        logd, dlog = form.log_response(x[:-2], d.s)
        gh = d.weight * x[-2] * k_unit * np.exp(logd - d.s * x[-1] * d.delay_unit) / d.h
        cols = np.column_stack([dlog, np.full(d.s.size, 1.0 / x[-2]), -d.s * d.delay_unit]) * gh[:, None]
        return np.vstack([cols.real, cols.imag])

    def __call__(self, n_zeros: int, n_poles: int) -> Candidate:
        d = self.data
        n_par = n_zeros + n_poles + 2
        best = None
        for _, tau, k0, zeros, poles in self.starts(n_zeros, n_poles):
            try:
                form, theta = RationalForm.from_roots(zeros, poles, d.omega_ref)
            except FitError:
                continue
            k_unit = abs(k0) if k0 != 0 else 1.0
            x0 = np.concatenate([theta, [k0 / k_unit, tau / d.delay_unit]])
            lower, upper = np.full(x0.size, -np.inf), np.full(x0.size, np.inf)
            lower[:-2], upper[:-2] = form.bounds(*d.pole_range())
            x0[:-2] = np.clip(x0[:-2], lower[:-2] + 1e-9, upper[:-2] - 1e-9)
            lower[-1], upper[-1] = 0.0, d.max_delay_s / d.delay_unit
            try:
                res = levenberg_marquardt(lambda x: self.residual(form, k_unit, x),
                                          lambda x, r: self.jacobian(form, k_unit, x, base=r),
                                          x0, lower=lower, upper=upper, max_iter=100)
            except (FitError, np.linalg.LinAlgError, ValueError):
                continue
            if best is None or res.cost < best[1].cost:
                best = (form, res, k_unit)
        if best is None:
            return Candidate(n_zeros, n_poles, n_par, error=f"no usable start for {n_zeros} zeros and {n_poles} poles")
        form, res, k_unit = best
        error = self._check(form, res.x)
        r = res.residual[: d.omega.size] + 1j * res.residual[d.omega.size:]
        noise = local_noise(r[d.weight > 0]) if d.noise_level is None else d.noise_level
        rms = float(np.sqrt(np.mean(np.abs(r) ** 2)))
        ratio = rms / noise if noise > 0 else np.inf
        return Candidate(n_zeros, n_poles, n_par, bic=bic(res.cost, 2 * d.omega.size, n_par), residual_rms=rms,
                         noise_ratio=ratio, at_noise_level=bool(ratio <= NOISE_RATIO_LIMIT and error is None),
                         error=error, payload=(form, res, k_unit))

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

    def estimate(self, chosen: Candidate, tried: list) -> DynamicsEstimate:
        d = self.data
        form, res, k_unit = chosen.payload
        if not res.converged:
            warn_not_converged("frequency-response fit", res.message)
        x = res.x
        theta, gain, delay = x[:-2], x[-2] * k_unit, x[-1] * d.delay_unit
        m = 2 * d.omega.size
        cov, s2 = covariance(self.jacobian(form, k_unit, x), res.cost, m)
        unc, modes = root_uncertainty(form, theta, cov[: form.size, : form.size])
        g = d.model(form, theta, gain, delay)
        rel = g / d.h - 1.0
        r = d.weight * rel
        noise = local_noise(r[d.weight > 0]) if d.noise_level is None else d.noise_level
        metrics = {
            "relative_error_rms": float(np.sqrt(np.mean(np.abs(rel) ** 2))),
            "weighted_residual_rms": float(np.sqrt(np.mean(np.abs(r) ** 2))),
            "noise_estimate": noise,
            "noise_ratio": chosen.noise_ratio,
            "fit_percent": float(100.0 * (1.0 - np.linalg.norm(g - d.h) / max(np.linalg.norm(d.h - np.mean(d.h)),
                                                                               1e-300))),
            "n_points": int(d.omega.size), "n_parameters": int(chosen.n_parameters),
            "band_hz": [float(d.omega[0] / (2 * np.pi)), float(d.omega[-1] / (2 * np.pi))],
            "converged": bool(res.converged), "iterations": int(res.iterations),
        }
        method = ("frequency response: vector fitting over a grid of delays for the start, then Levenberg-Marquardt "
                  "on the relative complex error G/H - 1" + (" (coherence-weighted)" if np.ptp(d.weight) > 0 else "")
                  + " of K, D(s) and the delay jointly" + (", the model sampled exactly (ZOH, sensor convention)"
                                                           if d.sampled else ""))
        return DynamicsEstimate(
            static_gain=float(gain), static_gain_std=float(np.sqrt(max(cov[-2, -2], 0.0)) * k_unit),
            dynamics=form.dynamics(theta), delay_s=float(delay),
            delay_std_s=float(np.sqrt(max(cov[-1, -1], 0.0)) * d.delay_unit), uncertainty=unc, metrics=metrics,
            candidates=[c.to_dict() for c in tried], method=method, sample_time_s=d.sample_time_s, modes=modes)
