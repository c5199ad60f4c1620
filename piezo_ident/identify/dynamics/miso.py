"""Every path into one output fitted jointly from broadband records with several inputs (MISO).

A recording with several inputs ``u_<name>`` that all move (multisines played on every input at once, with
uncorrelated phases; noise; PRBS) shows the output as the sum of every path into it (paper eq. 6)::

    y_k = c_r + sum_i K_i (b_i / a_i)(u_i - u_i,0)_k + e_k

with ``b_i / a_i`` the exact ZOH model of ``D_i(s) exp(-s delay_i)`` (D_i(0) = 1, sensor read before the new
input: :func:`~piezo_ident.identify.dynamics.rational.zoh_sensor_tf`), ``c_r`` the output at rest of record
``r`` and ``u_i,0`` the input's first sample.  Several records (realisations of the multisine, or any files of
the same device) are fitted together.  Method:

1. **Start: the MIMO frequency response.**  Per frequency bin, the Welch cross spectra of every record
   (Hann window) summed over the records, ``S_uu G = S_uy`` solved for the row ``G`` of every input at once
   (the H1 estimate of several inputs; it needs inputs that are not fully correlated, which uncorrelated
   multisines or several realisations give).  Each path's response on the excited bins is fitted by
   :func:`~piezo_ident.identify.dynamics.frequency.fit_frequency_response` (ZOH-sampled model, orders by BIC,
   an input delay when the data show one): the orders and the starting roots of every path.
2. **One least squares over all inputs**, in the time domain on every sample of every record after the
   first ``skip`` (the start of a record that was not at rest): the roots and delays of every path are the
   nonlinear parameters; the gains ``K_i`` and the offsets ``c_r`` enter linearly and are eliminated for
   each trial of them (variable projection, Kaufman's Jacobian), so the optimiser (the project's bounded
   Levenberg-Marquardt, bounds keeping every pole stable and within the band) moves only the roots and the
   delays.  Each path is simulated in its partial fractions (:mod:`.modal`: exact ZOH at any order).
3. **Uncertainty**: ``s^2 (J^T J)^-1`` of the full parameter vector (roots, delays, gains, offsets: forward
   differences at the optimum), mapped to each path's roots, modes, gain and delay.

The result is one :class:`~piezo_ident.identify.dynamics.estimate.DynamicsEstimate` per input: the direct
path goes to ``axes.<axis>.dynamics``, the others to ``axes.<axis>.coupling.<from>.dynamics`` of MODEL.json
(:func:`write_miso_model`, one atomic write).
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from piezo_ident.errors import FitError, InputError
from piezo_ident.identify.dynamics.estimate import DynamicsEstimate
from piezo_ident.threads import one_blas_thread

__all__ = ["MisoFit", "fit_miso", "fit_miso_files", "moving_inputs", "write_miso_model", "joint_fit_wanted",
           "fit_and_write_miso"]

#: bins whose input power (trace of S_uu) is at least this fraction of the strongest bin's are fitted
BIN_THRESHOLD = 1e-3
#: the largest delay tried by the start, in samples
MAX_DELAY_SAMPLES = 20
#: relative range of an input below which it does not move (held at its operating voltage)
STILL_RTOL = 1e-9
#: the optimiser (the project's bounded Levenberg-Marquardt) stops when a step changes the cost by less than this
#: fraction, or after MAX_ITERATIONS iterations
FTOL = 1e-10
MAX_ITERATIONS = 60


@dataclass(frozen=True)
class MisoFit:
    """Every path into one output axis, fitted jointly (:func:`fit_miso`).

    Attributes
    ----------
    axis : str
        The output axis.
    inputs : tuple of str
        The input axes, in the order of the fit.
    paths : dict
        ``{input axis: DynamicsEstimate}``: ``K_i``, ``D_i(s)`` (D(0) = 1), the delay, their uncertainty.
    sample_time_s : float
    offsets_um : tuple of float
        ``c_r`` of each record (the output at rest), µm.
    metrics : dict
        ``residual_rms_um``, ``fit_percent`` (100 (1 - |e| / |y - mean y|) over the fitted samples),
        ``n_samples``, ``n_records``, ``n_parameters``, ``skip_samples``, ``converged``, ``evaluations``.
    sources : tuple of str
        The files (or names) of the records.
    """

    axis: str
    inputs: tuple
    paths: dict
    sample_time_s: float
    offsets_um: tuple
    metrics: dict
    sources: tuple = field(default=())

    def predict(self, inputs_v: dict, offset_um: float = 0.0) -> np.ndarray:
        """The model's output (µm) for inputs ``{axis: U}`` (V) starting at rest at their first samples."""
        from piezo_ident.identify.dynamics.modal import modal_response

        missing = [a for a in self.inputs if a not in inputs_v]
        if missing:
            raise InputError(f"the MISO model of {self.axis} needs the input u_{missing[0]}")
        out = None
        for a in self.inputs:
            u = np.asarray(inputs_v[a], dtype=float)
            est = self.paths[a]
            x = modal_response(est.dynamics.zeros, est.dynamics.poles, est.static_gain, est.delay_s,
                               self.sample_time_s, u - u[0])
            out = x if out is None else out + x
        return out + offset_um

    def sections(self) -> dict:
        """``{input axis: dynamics section}`` for MODEL.json (the direct path's under the output's own axis)."""
        out = {}
        for a, est in self.paths.items():
            sec = est.section()
            sec["fit"] = {"kind": "miso", "output_axis": self.axis, "inputs": list(self.inputs),
                          "sources": [Path(s).name for s in self.sources], "joint": {
                              k: (float(v) if isinstance(v, (float, np.floating)) else v)
                              for k, v in self.metrics.items()}}
            out[a] = sec
        return out

    def summary(self) -> dict:
        """The short result summary (``--json``)."""
        return {"kind": "miso", "axis": self.axis, "inputs": list(self.inputs),
                "files": [str(s) for s in self.sources], "metrics": dict(self.metrics),
                "paths": {a: {"static_gain": e.static_gain, "static_gain_std": e.static_gain_std,
                              "orders": e.orders, "delay_s": e.delay_s,
                              "poles": [[float(p.real), float(p.imag)] for p in e.dynamics.poles],
                              "zeros": [[float(z.real), float(z.imag)] for z in e.dynamics.zeros]}
                          for a, e in self.paths.items()}}

    def text(self) -> str:
        """A few lines per path, then the joint fit."""
        lines = []
        for a, est in self.paths.items():
            label = self.axis if a == self.axis else f"U_{a} -> {self.axis}"
            lines.append(f"path {label}:")
            lines += ["  " + line for line in est.text("the joint fit").splitlines()[:-1]]
        m = self.metrics
        lines.append(f"joint fit of {len(self.inputs)} inputs over {m['n_records']} records: fit {m['fit_percent']:.2f} %, "
                     f"residual RMS {1e3 * m['residual_rms_um']:.3g} nm over {m['n_samples']} samples")
        return "\n".join(lines)


# --------------------------------------------------------------------------- the fit

def fit_miso(records: list, axis: str, sample_time_s: float, *, n_zeros: int | None = None,
             n_poles: int | None = None, orders: dict | None = None, skip_samples: int = 0,
             sources=()) -> MisoFit:
    """Fit every path into ``axis`` jointly from records with several moving inputs (module docstring).

    Parameters
    ----------
    records : list of (dict, ndarray)
        ``({input axis: U (V), shape (N_r,)}, y (µm), shape (N_r,))`` per record; every record has the same
        inputs.
    axis : str
        The output axis (its own input, when among the inputs, is the direct path).
    sample_time_s : float
    n_zeros, n_poles : int, optional
        Force the orders of the direct path (the others are chosen from the data).
    orders : dict, optional
        ``{input axis: (n_zeros, n_poles)}``: force the orders of these paths (any path, the direct one too).
    skip_samples : int
        Samples at the start of each record left out of the cost (a record that does not start at rest).
    sources : sequence of str
        Names of the records, for the result.

    Returns
    -------
    MisoFit

    Raises
    ------
    InputError
        No record, records with other inputs, fewer than two moving inputs, records too short.
    FitError
        A path the frequency-response start cannot fit, or inputs so correlated that the paths cannot be
        told apart.
    """
    with one_blas_thread():
        from piezo_ident.identify.dynamics.rational import levenberg_marquardt

        inputs, data = _check_records(records, skip_samples)
        ts = float(sample_time_s)
        forced = {axis: (n_zeros, n_poles), **(orders or {})}
        starts = _starts(data, inputs, ts, forced, axis)
        forms = [s[0] for s in starts]
        theta0 = np.concatenate([np.append(th, dly / ts) for _, th, dly, _ in starts])
        lo = np.concatenate([np.append(b[0], 0.0) for _, _, _, b in starts])
        hi = np.concatenate([np.append(b[1], MAX_DELAY_SAMPLES) for _, _, _, b in starts])
        margin = 1e-9 * np.maximum(1.0, np.abs(np.where(np.isfinite(lo), lo, 0.0)))
        inside_lo = np.where(np.isfinite(lo), lo + margin, lo)
        inside_hi = np.where(np.isfinite(hi), hi - 1e-9 * np.maximum(1.0, np.abs(np.where(np.isfinite(hi), hi, 0.0))), hi)
        theta0 = np.clip(theta0, inside_lo, inside_hi)
        problem = _Problem(forms, data, ts, skip_samples, hi)
        try:
            res = levenberg_marquardt(problem.projected, problem.jacobian, theta0, lower=lo, upper=hi,
                                      max_iter=MAX_ITERATIONS, ftol=FTOL)
        except np.linalg.LinAlgError as exc:
            raise FitError(f"the joint fit failed ({exc})") from None
        return problem.result(res, axis, inputs, starts, tuple(str(s) for s in sources))


def _check_records(records, skip: int):
    if not records:
        raise InputError("give at least one record to fit")
    inputs = tuple(records[0][0])
    data = []
    for n, (u, y) in enumerate(records):
        if tuple(u) != inputs:
            raise InputError(f"record {n + 1} has the inputs {', '.join(u)}, record 1 {', '.join(inputs)}: every "
                             f"record of a joint fit needs the same inputs")
        y = np.asarray(y, dtype=float)
        cols = {a: np.asarray(u[a], dtype=float) for a in inputs}
        if any(c.shape != y.shape for c in cols.values()) or y.ndim != 1:
            raise InputError(f"record {n + 1}: every input and the output must be one column of the same length")
        if y.size < skip + 64:
            raise InputError(f"record {n + 1} has {y.size} samples: too few to fit (at least {skip + 64})")
        data.append((cols, y))
    if len(inputs) < 2:
        raise InputError("a joint (MISO) fit needs records with at least two moving inputs")
    return inputs, data


def _starts(data, inputs, ts, forced: dict, axis: str) -> list:
    """Per input: ``(form, theta, delay_s, (lower, upper))`` from its path's fitted frequency response.

    Each path's response up to 0.3 times the sample rate, the half sample of the ZOH taken out, is fitted in
    ``s`` by vector fitting (:mod:`.frf_refine`: orders up to 24 chosen against the noise, every pole within
    what the sample time resolves): a start, the time-domain fit makes the model exact.  The direct path
    (input ``axis``) is fitted on its absolute error, the cross paths on their coherence (:func:`_weighting`).
    """
    from piezo_ident.identify.dynamics.broadband_start import TOP_FRACTION
    from piezo_ident.identify.dynamics.frequency import (MAX_POLE_TIMES_TS, POLE_BAND_FACTOR, _FrfData,
                                                         _OrderFitter)
    from piezo_ident.identify.dynamics.frf_refine import fit_frf
    from piezo_ident.identify.dynamics.frf_search import FRF_MAX_POLES
    from piezo_ident.identify.dynamics.rational import RationalForm

    f, g, coh = mimo_frequency_response(data, inputs, ts)
    band = f <= TOP_FRACTION / ts
    f, g, coh = f[band], g[band], None if coh is None else coh[band]
    out = []
    for k, a in enumerate(inputs):
        nz, npl = forced.get(a, (None, None))
        c = None if coh is None else np.maximum(coh[:, k], 1e-6)
        try:
            fd = _FrfData.build(f, g[:, k] * np.exp(1j * np.pi * f * ts), c, ts, False, MAX_DELAY_SAMPLES * ts)
            fd.cap_to_sample_time = True
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")      # a start: the joint time-domain fit says what holds
                est = fit_frf(fd, n_zeros=nz, n_poles=npl, max_poles=max(FRF_MAX_POLES, npl or 0),
                              weighting=_weighting(a == axis, c is not None), band_hz=None,
                              order_fitter=_OrderFitter, averages=None if c is None else 1, coherence=c)
        except (FitError, InputError, np.linalg.LinAlgError, ValueError) as exc:
            raise FitError(f"the path from U_{a}: its frequency response cannot be fitted ({exc})") from None
        omega_ref = float(np.sqrt(2 * np.pi * f[0] * 2 * np.pi * f[-1]))
        form, theta = RationalForm.from_roots(est.dynamics.zeros, est.dynamics.poles, omega_ref)
        bounds = form.bounds(2 * np.pi * f[0] / 100.0, min(POLE_BAND_FACTOR * 2 * np.pi * f[-1],
                                                           MAX_POLE_TIMES_TS / ts))
        out.append((form, theta, float(min(est.delay_s, MAX_DELAY_SAMPLES * ts)), bounds))
    return out


def _weighting(direct: bool, has_coherence: bool) -> str:
    """The start's weighting: absolute for the direct path (the time-domain error of a flat multisine is its
    absolute error line by line), coherence for the weak cross paths (their lines are mostly noise)."""
    if direct or not has_coherence:
        return "absolute"
    return "coherence"


def input_period(u: np.ndarray) -> int | None:
    """The period in samples of a periodic input (a multisine played several times), or None.

    The smallest lag of at least 16 samples at which the record matches itself shifted, to 1 % of its
    power, over at least two periods.
    """
    x = np.asarray(u, dtype=float) - np.mean(u)
    n = x.size
    if n < 64 or not np.any(x):
        return None
    spec = np.fft.rfft(x, 2 * n)
    r = np.fft.irfft(np.abs(spec) ** 2)[:n // 2]
    r = r / (r[0] * (n - np.arange(n // 2)) / n)          # unbiased, normalised
    cand = np.flatnonzero((r[16:] > 0.99)) + 16
    if not cand.size:
        return None
    lag = int(cand[0])
    # the local maximum of the run starting there
    end = lag
    while end + 1 < r.size and r[end + 1] >= r[end]:
        end += 1
    return end


def _periodic_response(data, inputs, period: int):
    """Per excited line of the period: the records' averaged DFTs solved jointly, ``(lines, G, coherence)``, or
    None when the records are too few or too alike to separate the inputs on the lines.

    The coherence of each path and line is ``snr / (1 + snr)`` with ``snr = |G|^2 / var G``, the variance from
    the output's spread over the periods (the noise) or, with more records than inputs, about the joint
    solution (noise and nonlinear distortion), through ``(U^H U)^-1``: the fit then weighs each line by its
    standard deviation."""
    n_in = len(inputs)
    us, ys, noise = [], [], []
    for u, y in data:
        k = y.size // period - 1                  # whole periods, the first (a fade-in, a transient) dropped
        if k < 2:
            return None
        sl = slice(y.size - k * period, y.size)
        us.append(np.stack([np.fft.rfft(u[a][sl].reshape(k, period), axis=1).mean(axis=0) for a in inputs]))
        per = np.fft.rfft(y[sl].reshape(k, period), axis=1)
        ys.append(per.mean(axis=0))
        noise.append(np.sum(np.abs(per - per.mean(axis=0)) ** 2, axis=0) / ((k - 1) * k))
    uu, yy = np.stack(us), np.stack(ys)           # (records, inputs, bins), (records, bins)
    power = np.sum(np.abs(uu) ** 2, axis=(0, 1))
    power[0] = 0.0
    lines = np.flatnonzero(power > BIN_THRESHOLD * power.max())
    if len(data) < n_in or lines.size < 8:
        return None
    a = np.transpose(uu[:, :, lines], (2, 0, 1))   # (lines, records, inputs)
    sv = np.linalg.svd(a, compute_uv=False)
    if np.median(sv[:, -1] / sv[:, 0]) < 1e-4:
        return None
    g = np.stack([np.linalg.lstsq(a[i], yy[:, lines[i]], rcond=None)[0] for i in range(lines.size)])
    var_y = np.mean(np.stack(noise), axis=0)[lines]
    if len(data) > n_in:
        # more records than inputs: the spread about the joint solution is the noise *and* the nonlinear
        # distortion (periodic, so the periods cannot see it), the larger of the two kept
        fit_res = yy[:, lines].T - np.einsum("lri,li->lr", a, g)
        var_y = np.maximum(var_y, np.sum(np.abs(fit_res) ** 2, axis=1) / (len(data) - n_in))
    inv = np.linalg.inv(np.conj(np.transpose(a, (0, 2, 1))) @ a)
    var_g = np.maximum(var_y[:, None] * np.real(np.diagonal(inv, axis1=1, axis2=2)), 1e-300)
    snr = np.abs(g) ** 2 / var_g
    return lines, g, snr / (1.0 + snr)


def mimo_frequency_response(data, inputs, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Every path's frequency response at once on the excited frequencies: ``(f_hz, G, coherence)``, ``G`` of
    shape (bins, inputs), the coherence of each (None from the H1 estimate).

    Periodic inputs (as many realisations as inputs or more): per line of the period, the records' DFTs
    averaged over whole periods and ``Y = U G`` solved over the records (exact lines, no leakage).  Otherwise
    the H1 estimate of several inputs: Welch cross spectra (Hann) summed over the records, ``S_uu G = S_uy``.

    Raises
    ------
    FitError
        Inputs so correlated on the excited bins that the paths cannot be told apart.
    """
    from scipy.signal import csd

    periods = {input_period(u[a]) for u, _ in data for a in inputs}
    if len(periods) == 1 and None not in periods:
        period = periods.pop()
        found = _periodic_response(data, inputs, period)
        if found is not None:
            lines, g, coh = found
            f = lines / (period * ts)
            keep = f < 0.45 / ts
            return f[keep], g[keep], coh[keep]

    n_in = len(inputs)
    seg = int(2 ** np.floor(np.log2(max(64, min(y.size for _, y in data) // 4))))
    suu, suy = None, None
    for u, y in data:
        us = [u[a] - np.mean(u[a]) for a in inputs]
        yc = y - np.mean(y)
        f, _ = csd(us[0], us[0], fs=1.0 / ts, window="hann", nperseg=seg)
        m = np.zeros((f.size, n_in, n_in), dtype=complex)
        v = np.zeros((f.size, n_in), dtype=complex)
        for i in range(n_in):
            for j in range(n_in):
                m[:, i, j] = csd(us[i], us[j], fs=1.0 / ts, window="hann", nperseg=seg)[1]
            v[:, i] = csd(us[i], yc, fs=1.0 / ts, window="hann", nperseg=seg)[1]
        suu, suy = (m, v) if suu is None else (suu + m, suy + v)
    power = np.real(np.trace(suu, axis1=1, axis2=2))
    keep = (f > 0) & (f < 0.45 / ts) & (power >= BIN_THRESHOLD * power.max())
    if np.count_nonzero(keep) < 8:
        raise FitError(f"the inputs excite only {np.count_nonzero(keep)} frequency bins: too few for a fit")
    cond = np.linalg.cond(suu[keep])
    if np.median(cond) > 1e6:
        raise FitError("the inputs are (nearly) the same signal on the excited frequencies: the paths cannot be "
                       "told apart; play uncorrelated signals on the inputs, or several realisations")
    keep[keep] &= cond < 1e8
    g = np.linalg.solve(suu[keep], suy[keep][..., None])[..., 0]
    return f[keep], g, None


class _Problem:
    """The joint output-error problem: the nonlinear parameters are each path's roots and delay (samples)."""

    def __init__(self, forms, data, ts, skip, upper):
        self.forms, self.data, self.ts, self.skip, self.upper = forms, data, ts, skip, upper
        self.sizes = [fm.size + 1 for fm in forms]
        self.inputs = list(data[0][0])

    def _split(self, params):
        out, k = [], 0
        for fm, n in zip(self.forms, self.sizes):
            out.append((params[k:k + fm.size], float(params[k + fm.size]) * self.ts))
            k += n
        return out

    def regressors(self, params) -> list:
        """Per record: the matrix of every path's unit-gain response (columns in the inputs' order)."""
        from piezo_ident.identify.dynamics.modal import modal_response

        roots = [(fm.roots(th), dly) for fm, (th, dly) in zip(self.forms, self._split(params))]
        out = []
        for u, _ in self.data:
            cols = [modal_response(z, p, 1.0, dly, self.ts, u[ax] - u[ax][0])[self.skip:]
                    for ((z, p), dly), ax in zip(roots, self.inputs)]
            out.append(np.column_stack(cols))
        return out

    def _linear(self, xs):
        """Gains and offsets by linear least squares over every record at once."""
        n_in, n_rec = len(self.inputs), len(self.data)
        rows, rhs = [], []
        for r, (x, (_, y)) in enumerate(zip(xs, self.data)):
            ind = np.zeros((x.shape[0], n_rec))
            ind[:, r] = 1.0
            rows.append(np.hstack([x, ind]))
            rhs.append(y[self.skip:])
        a, b = np.vstack(rows), np.concatenate(rhs)
        coef = np.linalg.lstsq(a, b, rcond=None)[0]
        return coef[:n_in], coef[n_in:], a, b

    def projected(self, params) -> np.ndarray:
        """The residual with the gains and offsets eliminated: ``A c - b``, ``c`` its least squares."""
        _, _, a, b = self._linear(self.regressors(params))
        q, _ = np.linalg.qr(a)
        return -(b - q @ (q.T @ b))

    def path_columns(self, i: int, params) -> np.ndarray:
        """Path ``i``'s unit-gain response over every record (stacked) for the parameters ``params``."""
        from piezo_ident.identify.dynamics.modal import modal_response

        th, dly = self._split(params)[i]
        z, p = self.forms[i].roots(th)
        ax = self.inputs[i]
        return np.concatenate([modal_response(z, p, 1.0, dly, self.ts, u[ax] - u[ax][0])[self.skip:]
                               for u, _ in self.data])

    def jacobian(self, params, r=None) -> np.ndarray:
        """Kaufman's variable-projection Jacobian ``(I - P) (dA / dtheta) c``, ``dA`` by forward differences of the
        one column each parameter moves."""
        gains, _, a, b = self._linear(self.regressors(params))
        q, _ = np.linalg.qr(a)
        jac = np.empty((a.shape[0], params.size))
        k = 0
        for i, n in enumerate(self.sizes):
            for j in range(k, k + n):
                h = 1e-6 * max(1.0, abs(params[j]))
                h = h if params[j] + h <= self.upper[j] else -h
                moved = params.copy()
                moved[j] += h
                d = (self.path_columns(i, moved) - a[:, i]) * (gains[i] / h)
                jac[:, j] = d - q @ (q.T @ d)
            k += n
        return jac

    def result(self, res, axis, inputs, starts, sources) -> MisoFit:
        from piezo_ident.identify.dynamics.rational import covariance, root_uncertainty

        params = res.x
        gains, offsets, a, b = self._linear(self.regressors(params))
        coef = np.concatenate([gains, offsets])
        r = a @ coef - b
        cost = float(r @ r)
        # the full Jacobian: roots and delays (gains, offsets held; forward differences, backward at an upper
        # bound), then the linear parameters (the regressors themselves)
        base = a[:, :len(gains)] @ gains
        jn = np.zeros((r.size, params.size))
        for k in range(params.size):
            h = 1e-6 * max(1.0, abs(params[k]))
            h = h if params[k] + h <= self.upper[k] else -h
            p = params.copy()
            p[k] += h
            jn[:, k] = (np.vstack(self.regressors(p)) @ gains - base) / h
        cov, _ = covariance(np.hstack([jn, a]), cost, r.size)
        n_nl = params.size
        paths, k = {}, 0
        n = r.size
        for i, (ax, (fm, _, _, _), size) in enumerate(zip(inputs, starts, self.sizes)):
            th, dly = params[k:k + fm.size], float(params[k + fm.size]) * self.ts
            c_th = cov[k:k + fm.size, k:k + fm.size]
            unc, modes = root_uncertainty(fm, th, c_th)
            g_std = float(np.sqrt(max(cov[n_nl + i, n_nl + i], 0.0)))
            d_std = float(np.sqrt(max(cov[k + fm.size, k + fm.size], 0.0))) * self.ts
            paths[ax] = DynamicsEstimate(
                static_gain=float(gains[i]), static_gain_std=g_std, dynamics=fm.dynamics(th), delay_s=dly,
                delay_std_s=d_std, uncertainty=unc,
                metrics={"residual_rms_um": float(np.sqrt(cost / n)), "n_samples": int(n),
                         "fit_percent": _fit_percent(r, b, offsets, a), "joint_fit": True},
                candidates=[], method=("joint MISO output-error fit over every input (variable projection), "
                                       "started from the MIMO H1 frequency response"),
                sample_time_s=self.ts, modes=modes)
            k += size
        metrics = {"residual_rms_um": float(np.sqrt(cost / n)), "fit_percent": _fit_percent(r, b, offsets, a),
                   "n_samples": int(n), "n_records": len(self.data), "n_parameters": int(n_nl + a.shape[1]),
                   "skip_samples": int(self.skip), "converged": bool(res.converged), "evaluations": int(res.iterations)}
        return MisoFit(axis=axis, inputs=tuple(inputs), paths=paths, sample_time_s=self.ts,
                       offsets_um=tuple(float(c) for c in offsets), metrics=metrics, sources=sources)


def _fit_percent(r, b, offsets, a) -> float:
    n_in = a.shape[1] - len(offsets)
    centred = b - a[:, n_in:] @ offsets
    return float(100.0 * (1.0 - np.linalg.norm(r) / max(np.linalg.norm(centred - centred.mean()), 1e-300)))


# --------------------------------------------------------------------------- files

def moving_inputs(path) -> tuple:
    """The input axes whose column ``u_<name>`` (a unit in the header allowed) moves in a recording; an input
    held constant (at its operating voltage) does not."""
    from piezo_ident.io.readers import read_table
    from piezo_ident.io.units import split_unit

    table = read_table(path)
    out = []
    for name in table.names:
        m = re.fullmatch(r"u_([A-Za-z][A-Za-z0-9_]*)", split_unit(str(name).strip())[0])
        if not m:
            continue
        v = np.asarray(table.numeric(name), dtype=float)
        v = v[np.isfinite(v)]
        if v.size and np.ptp(v) > STILL_RTOL * max(float(np.max(np.abs(v))), 1.0):
            out.append(m.group(1))
    return tuple(out)


def fit_miso_files(data_paths, axis: str, *, n_zeros=None, n_poles=None, time_col=None, output_unit=None,
                   sample_time_s=None, sensor_gain_um_per_v=None) -> MisoFit:
    """:func:`fit_miso` on recordings (``fit-dynamics DATA... --axis NAME`` with several moving inputs).

    Every file must hold the same moving inputs ``u_<name>`` and the output ``<axis>``; they are fitted
    together (realisations of the same experiment, or any broadband records of the device).

    Raises
    ------
    InputError
        A file that cannot be read, files of different inputs or sample times, fewer than two moving inputs.
    FitError
        As :func:`fit_miso`.
    """
    from piezo_ident.io.axes import check_axis
    from piezo_ident.io.recording import JITTER_TOLERANCE, read_recording

    axis = check_axis(axis)
    paths = [Path(p) for p in ([data_paths] if isinstance(data_paths, (str, os.PathLike)) else data_paths)]
    if not paths:
        raise InputError("give at least one recording")
    inputs = moving_inputs(paths[0])
    records, ts = [], None
    for p in paths:
        here = moving_inputs(p)
        if set(here) != set(inputs):
            raise InputError(f"{p} moves the inputs {', '.join(here) or 'none'} but {paths[0]} moves "
                             f"{', '.join(inputs)}: fit files of the same experiment together")
        cols = [f"u_{a}" for a in inputs]
        rec = read_recording(p, time_col=time_col, sample_time_s=sample_time_s, columns=cols + [axis],
                             input_columns=cols, output_columns=[axis], output_unit=output_unit,
                             sensor_gain_um_per_v=sensor_gain_um_per_v)
        if ts is not None and abs(rec.sample_time_s - ts) > JITTER_TOLERANCE * ts:
            raise InputError(f"{p} has a sample time of {rec.sample_time_s:g} s, {paths[0]} one of {ts:g} s")
        ts = rec.sample_time_s if ts is None else ts
        records.append(({a: rec[f"u_{a}"] for a in inputs}, rec[axis]))
    if len(inputs) < 2:
        raise InputError(f"{paths[0]} moves {'only u_' + inputs[0] if inputs else 'no input'}: a joint fit needs "
                         f"several moving inputs (fit one path with --from-axis)")
    return fit_miso(records, axis, ts, n_zeros=n_zeros, n_poles=n_poles, sources=[str(p) for p in paths])


def write_miso_model(model_path, fit: MisoFit) -> dict:
    """Write every path of ``fit`` into MODEL.json in one atomic write (the rest of the file kept).

    The direct path (input ``fit.axis``) goes to ``axes.<axis>.dynamics``, every other to
    ``axes.<axis>.coupling.<from>.dynamics``.
    """
    from piezo_ident import __version__
    from piezo_ident.io.files import to_json_types, write_json_atomic
    from piezo_ident.io.modelfile import check_model, load_model, new_model

    path = Path(model_path)
    model = load_model(path) if path.exists() else new_model()
    model["producer"] = f"piezo-ident {__version__}"
    ax = model["axes"].setdefault(fit.axis, {})
    for a, sec in fit.sections().items():
        if a == fit.axis:
            ax["dynamics"] = sec
        else:
            ax.setdefault("coupling", {}).setdefault(a, {})["dynamics"] = sec
    model = to_json_types(model)
    check_model(model, str(path))
    write_json_atomic(path, model)
    return model


def joint_fit_wanted(data_paths, *, from_axis=None, input_col=None, kind: str = "auto") -> bool:
    """Whether ``fit-dynamics DATA...`` makes the joint fit: no single path asked for (``from_axis``,
    ``input_col``), a time-domain kind (``auto`` or ``broadband``), and a first file in which several inputs
    ``u_<name>`` move.  A file that cannot be read as a table is left to the single-path fit (its message)."""
    if from_axis is not None or input_col is not None or kind not in ("auto", "broadband"):
        return False
    paths = [data_paths] if isinstance(data_paths, (str, os.PathLike)) else list(data_paths)
    if not paths:
        return False
    try:
        return len(moving_inputs(paths[0])) > 1
    except InputError:
        return False


def fit_and_write_miso(data_paths, axis: str, model_path, *, validate_paths=(), plot_dir=None, **options) -> MisoFit:
    """:func:`fit_miso_files`, then :func:`write_miso_model` (the ``fit-dynamics`` command's joint fit).

    Raises
    ------
    InputError
        ``validate_paths`` or ``plot_dir`` given (not made for a joint fit), or as :func:`fit_miso_files`;
        MODEL.json is not touched then.
    """
    if validate_paths:
        raise InputError("--validate is not made for a joint fit of several inputs; hold a realisation out and "
                         "compare it with the model instead")
    if plot_dir is not None:
        raise InputError("--plot is not made for a joint fit of several inputs")
    path = Path(model_path)
    if path.is_dir():
        raise InputError(f"cannot write the model to {path}: it is a directory")
    if path.exists():
        from piezo_ident.io.modelfile import load_model

        load_model(path)            # a foreign file is refused before the fit, not after it
    fit = fit_miso_files(data_paths, axis, **options)
    write_miso_model(path, fit)
    return fit
