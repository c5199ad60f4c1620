"""Fit ``G(s) = K D(s) exp(-s delay_s)`` (D(0) = 1) to a broadband recording (chirp, multisine, PRBS, noise).

Method, and why:

1. **Richness.**  The input's spectrum (Welch, Blackman-Harris window, 1024-sample segments) is
   searched for frequency lines within 60 dB of the strongest one (the peaks of each run of bins above
   that level, at most one per main-lobe width of 8 bins): a sine is one line, a multisine as many lines as it has tones, a PRBS or a chirp hundreds.
   Each line carries two real numbers (gain and phase), so ``n`` lines are persistently exciting of
   order ``2 n``; a model of ``z`` zeros and ``p`` poles with its static gain and delay needs
   ``2 n >= z + p + 2``.  An input poorer than that is refused (InputError) before any fit.
2. **Start and order: the record's own frequency response** (:mod:`.broadband_start`): per line of the
   period averaged over whole periods for a periodic input (a multisine), else the H1 estimate (Welch), the
   half sample of the ZOH taken out, up to 0.3 times the sample rate, fitted in ``s`` by vector fitting with
   pole relocation (:mod:`.frf_refine`; orders up to 24 chosen against the noise its coherence says):
   lightly damped modes that a time-domain start would need many iterations for, found cheaply.  Its delay
   grid stops one sample beyond the record's dead time (the first lag of the Wiener-Hopf impulse response
   above 10 % of its peak), so extra real poles cannot pass for a delay that the record does not show.
3. **Refinement: output error with the exact ZOH simulation** of the continuous model, in the time
   domain on every sample: ``y_k = offset + K D(q)(u - u_0)_k + free_k + e_k`` with the model simulated in its
   partial fractions (:mod:`.modal`: one complex first-order section per pole, exact ZOH with the fractional
   delay, sensor read before the new input; a direct-form polynomial of a dozen poles is too ill-conditioned
   to filter with) and the free response of an unknown initial state (modal: ``Re, Im`` of ``e^(pTk)``): the
   record need not start at rest.  The first ``max_delay / T + 2`` samples are not fitted: through the delay
   they also see inputs from before the record; from then on everything before the record acts through the
   initial state, exactly.  Output error is the maximum-likelihood criterion for white sensor noise and is
   unbiased for coloured noise too; the start puts it in the basin of the optimum, so a few iterations of
   Levenberg-Marquardt (the roots and the delay by forward differences, all of them in one compiled call;
   the gain, offset and initial state exact) converge.
4. **Order (when not forced).**  From the frequency-response choice: a mode fewer (two poles, with two or
   four zeros fewer), the choice, and it with one or two zeros fewer (a delay stands for far zeros); then a mode more at a time (two poles, with two zeros more or none), each
   started from the frequency-response fit of its orders, refined in the time domain, and the one with the
   lowest BIC (ties: fewer parameters, then fewer zeros) kept.  A candidate whose residual is at the noise
   level -- uncorrelated with the input over the last 50 samples, the cross-correlation test of Ljung
   (1999, section 16.6) at the 1 % level -- ends the search, as does a level that does not lower the BIC.

Standard deviations: ``s^2 (J^T J)^-1`` on all samples (central differences at the optimum),
mapped to the roots and the modes.
"""

from __future__ import annotations

import numpy as np

from piezo_ident.errors import FitError, InputError
from piezo_ident.identify.dynamics.estimate import DynamicsEstimate, warn_not_converged
from piezo_ident.identify.dynamics.broadband_start import StartFitter, start_data
from piezo_ident.identify.dynamics.frf_search import FRF_MAX_POLES
from piezo_ident.identify.dynamics.modal import free_columns, initial_state, modal_outputs, modal_terms
from piezo_ident.identify.dynamics.order_search import BIC_TIE, Candidate, bic, choose_candidate
from piezo_ident.identify.dynamics.rational import (covariance, format_root, least_squares_qr, levenberg_marquardt,
                                                    root_uncertainty)
from piezo_ident.identify.dynamics.numdiff import forward_points, step_size
from piezo_ident.threads import one_blas_thread

#: input spectrum lines count down to this fraction of the strongest bin's power (60 dB)
LINE_THRESHOLD = 1e-6
#: Welch segment of the richness count, and the main-lobe width of its Blackman-Harris window in bins
LINE_SEGMENT = 1024
LINE_LOBE_BINS = 8
#: the frequency-response start uses at most this many lines (log-spaced selection)
FRF_MAX_POINTS = 400
#: lags of the residual-input cross-correlation test, and its level
XCORR_LAGS = 50
XCORR_LEVEL = 0.01
#: samples per parameter needed
SAMPLES_PER_PARAMETER = 10
#: Levenberg-Marquardt iterations of a candidate of the order search, and of the final fit
SEARCH_ITERATIONS = 12
FINAL_ITERATIONS = 40


def excitation_lines(input_v, sample_time_s: float) -> int:
    """Number of distinct frequency lines the input excites (module docstring, step 1).

    Parameters
    ----------
    input_v : array_like, shape (N,)
        Input in V.
    sample_time_s : float
        Sample time in s.

    Returns
    -------
    int
        Lines above 0 Hz within 60 dB of the strongest, one per main-lobe width of the window.
    """
    from scipy.signal import welch

    u = np.asarray(input_v, dtype=float)
    seg = int(min(LINE_SEGMENT, u.size))
    _, p = welch(u - np.mean(u), fs=1.0 / sample_time_s, window="blackmanharris", nperseg=seg, detrend=False)
    if not np.max(p) > 0:
        return 0
    above = p > LINE_THRESHOLD * np.max(p)
    above[0] = False
    peak = np.r_[False, (p[1:-1] > p[:-2]) & (p[1:-1] >= p[2:]), False] & above
    lines, start = 0, None
    for k, a in enumerate(np.append(above, False)):
        if a and start is None:
            start = k
        elif not a and start is not None:
            # a run of bins above the threshold: its peaks, at most one per main-lobe width
            lines += max(1, min(int(np.sum(peak[start:k])), int(np.ceil((k - start) / LINE_LOBE_BINS))))
            start = None
    return lines


def fit_broadband(input_v, output_um, sample_time_s: float, *, n_zeros: int | None = None,
                  n_poles: int | None = None, max_poles: int = FRF_MAX_POLES,
                  max_delay_s: float | None = None) -> DynamicsEstimate:
    """Fit K, D(s) (D(0) = 1), an input delay and the initial state to a broadband recording.

    Parameters
    ----------
    input_v : array_like, shape (N,)
        Input voltage in V, held over each sample period (ZOH).
    output_um : array_like, shape (N,)
        Measured output in µm, each sample read before the new input is applied.
    sample_time_s : float
        Sample time in s.
    n_zeros, n_poles : int, optional
        Force the orders; those not given are chosen from the data (module docstring).
    max_poles : int
        Largest number of poles tried when ``n_poles`` is not given.
    max_delay_s : float, optional
        Largest delay tried (default 20 samples); 0 fits no delay (for a rig known to have none: a
        fraction of a sample of delay and zeros near the Nyquist frequency are otherwise hard to tell apart).

    Returns
    -------
    DynamicsEstimate
        ``metrics``: ``fit_percent``, ``residual_rms_um``, ``noise_estimate_um`` (the residual RMS when it
        passes the noise test), ``xcorr_chi2`` and ``xcorr_limit`` (the cross-correlation test),
        ``at_noise_level``, ``excitation_lines``, ``n_samples``, ``n_parameters``, ``converged``,
        ``iterations``, ``offset_um``.

    Raises
    ------
    InputError
        Unusable arrays or sample time; an input not rich enough for the asked orders (module
        docstring, step 1).
    FitError
        Orders the data cannot carry (too few samples, a pole faster than the sample time), no
        converged fit.

    References
    ----------
    Paper eq. 6-8 (the form of D(s)); docs/realtime-loop.md (the sensor convention).
    """
    with one_blas_thread():
        u, y, ts = _validate(input_v, output_um, sample_time_s)
        lines = excitation_lines(u, ts)
        need = None if n_zeros is None or n_poles is None else n_zeros + n_poles + 2
        if need is not None and 2 * lines < need:
            raise InputError(
                f"the input is not rich enough for {n_zeros} zeros and {n_poles} poles: their {need} parameters (with "
                f"the static gain and the delay) need at least {int(np.ceil(need / 2))} distinct excited frequencies "
                f"(persistent excitation of order {need}), but the input excites {lines} (lines within 60 dB of its "
                "strongest); use a chirp, multisine or PRBS, or fewer poles")
        if need is None and 2 * lines < 3:
            raise InputError(f"the input excites {lines} frequency line{'s' if lines != 1 else ''} (within 60 dB of its "
                             "strongest): not rich enough for even one pole with its gain and delay (3 parameters need "
                             "2 lines); use a chirp, multisine or PRBS")
        max_poles = int(min(max_poles, 2 * lines - 2))
        rec = _Record(u, y, ts, lines)
        if need is not None and need + n_poles + 1 > rec.n / SAMPLES_PER_PARAMETER:
            raise FitError(f"{rec.n} samples cannot carry {n_zeros} zeros and {n_poles} poles: with the initial state "
                           f"and the offset that is {need + n_poles + 1} parameters, at least {SAMPLES_PER_PARAMETER} "
                           "samples each")
        if max_delay_s is None:
            max_delay_s = 20.0 * ts
        data, coh, averages = start_data(rec, max_delay_s)
        # the delay cannot exceed the record's own dead time (a poorly excited top decade can hide the delay's
        # phase, and extra real poles then pass for a delay): the start's grid stops one sample beyond it
        dead = rec.dead_time_s(max_delay_s)
        data.delay_grid = data.delay_grid[data.delay_grid <= dead + 1.0001 * ts]
        starter = StartFitter(data, coh, averages, max_delay_s)
        oe = _OutputError(rec, max_delay_s, data.pole_range())
        if need is not None:
            start = starter(n_zeros, n_poles)
            if start.error is not None:
                raise FitError(f"no start for {n_zeros} zeros and {n_poles} poles from the record's frequency response "
                               f"({start.error})")
            best = oe(start)
            if best.error is not None:
                raise FitError(best.error)
            best, _ = _missed_slow_pair(oe, data, coh, best, [best], forced=True)
            return oe.estimate(best, [best])
        chosen = starter.choose(max_poles)
        cands = _search_time_domain(oe, starter, chosen, max_poles=max_poles)
        best = choose_candidate(cands)
        if not best.payload[1].converged:             # the search's iterations were not enough: on to convergence
            again = oe.resume(best)
            cands = [again if c is best else c for c in cands]
            best = again
        best, cands = _missed_slow_pair(oe, data, coh, best, cands, forced=False)
        return oe.estimate(best, cands)


def _missed_slow_pair(oe, data, coh, best: Candidate, cands: list, *, forced: bool) -> tuple[Candidate, list]:
    """``(best, cands)`` after a refit with a slow pole/zero pair (:mod:`.slow_pair`) where the fit's ratio to
    the record's lowest lines shows one it missed: in place of its fastest real pole and zero (forced orders:
    kept when its residual is smaller), and also added (chosen orders: kept by the criterion).  The ratio is
    to the model's exact response on the sampled rig (:class:`.frf_sampled.SampledModel`)."""
    from piezo_ident.identify.dynamics.frf_sampled import SampledModel
    from piezo_ident.identify.dynamics.slow_pair import MIN_PERIODS, detect_slow_pair, with_slow_pair

    how, count = data.line_noise                  # how start_data knows each line's noise
    if best.error is not None or (how == "periods" and count < MIN_PERIODS):
        return best, cands
    ts = oe.rec.ts
    form, res, k_unit = best.payload[:3]
    n = form.size
    theta, gain, delay = res.x[:n], res.x[n] * k_unit, res.x[n + 1] * ts
    zeros, poles = form.roots(theta)
    model = SampledModel(data.omega, ts).response(form, theta, gain, delay)
    h = data.h * np.exp(-0.5j * data.omega * ts)          # the start's lines, the half sample put back
    pair = detect_slow_pair(data.omega, h, coh, model, zeros, poles, averages=count if how == "segments" else 1)
    if pair is None:
        return best, cands
    start = Candidate(best.n_zeros, best.n_poles, best.n_parameters, payload=(form, theta, gain, delay))
    variants = [with_slow_pair(start, pair, replace=True)] + ([] if forced else [with_slow_pair(start, pair,
                                                                                               replace=False)])
    # the search's iterations first; only the one kept is refined to convergence
    fitted = [c for c in (oe(v, max_iter=SEARCH_ITERATIONS) for v in variants if v is not None) if c.error is None]
    if forced:
        same = [c for c in fitted if c.payload[1].cost < res.cost]
        if not same:
            return best, cands
        pick = min(same, key=lambda c: c.payload[1].cost)
        pick = pick if pick.payload[1].converged else oe.resume(pick)
        return (pick, cands) if pick.payload[1].cost < res.cost else (best, cands)
    for c in fitted:             # one candidate per pair of orders in the table: the better of the same orders
        same = [i for i, o in enumerate(cands) if (o.n_zeros, o.n_poles) == (c.n_zeros, c.n_poles)
                and o.error is None]
        if not same:
            cands = cands + [c]
        elif c.payload[1].cost < cands[same[0]].payload[1].cost:
            cands = cands[:same[0]] + [c] + cands[same[0] + 1:]
    pick = choose_candidate(cands)
    if any(pick is c for c in fitted) and not pick.payload[1].converged:
        again = oe.resume(pick)
        cands = [again if c is pick else c for c in cands]
        pick = again
    return pick, cands


def _search_time_domain(oe, starter, chosen: Candidate, *, max_poles: int, patience: int = 1) -> list:
    """Output-error fits from the frequency-response choice up (module docstring, step 4).

    First a mode fewer than the choice (with two or four zeros fewer: the start may cancel a mode by zeros),
    then the choice and the choice with one or two zeros fewer; level ``k`` adds ``2 k`` poles (a mode) to
    the choice, once with as many zeros more (a mode with its antiresonance) and once with the choice's zeros; each is started from the frequency-response fit of its
    orders and refined for at most SEARCH_ITERATIONS iterations (the chosen one is then refined to convergence).
    """
    z0, p0 = chosen.n_zeros, chosen.n_poles
    out, best, stale = [], np.inf, 0
    for extra in [-2] * (p0 > 2) + list(range(0, max_poles - p0 + 1, 2)):
        if extra < 0:           # a mode fewer, with its two zeros or four (a mode the start cancelled by zeros)
            orders = list(dict.fromkeys([(max(z0 - 2, 0), p0 - 2), (max(z0 - 4, 0), p0 - 2)]))
        elif extra == 0:        # the choice, and with one or two zeros fewer (a delay may stand for far zeros)
            orders = [(z, p0) for z in (z0, z0 - 1, z0 - 2) if z >= 0]
        else:
            orders = list(dict.fromkeys([(z0 + extra, p0 + extra), (z0, p0 + extra)]))
        fitted = [oe(oe.without_fast_poles(chosen if (z, p) == (z0, p0) else starter(z, p)),
                     max_iter=SEARCH_ITERATIONS) for z, p in orders]
        out += fitted
        ok = [c for c in fitted if c.error is None]
        if any(c.at_noise_level for c in ok):
            break
        level_best = min((c.bic for c in ok), default=np.inf)
        if level_best < best - BIC_TIE or extra <= 0:
            best, stale = min(best, level_best), 0
        else:
            stale += 1
            if stale >= patience:
                break
    for p in range(p0 - 1, 0, -1):           # nothing the record carries at the choice: fewer poles
        if any(c.error is None for c in out):
            break
        out += [oe(oe.without_fast_poles(starter(min(z0, p - 1), p)), max_iter=SEARCH_ITERATIONS)]
    return out


def _validate(input_v, output_um, sample_time_s):
    u = np.asarray(input_v, dtype=float).ravel()
    y = np.asarray(output_um, dtype=float).ravel()
    if u.size != y.size:
        raise InputError(f"input ({u.size} samples) and output ({y.size} samples) must have one length")
    if not (np.isfinite(sample_time_s) and sample_time_s > 0):
        raise InputError(f"the sample time must be positive, not {sample_time_s}")
    if u.size < 64:
        raise InputError(f"a broadband record needs at least 64 samples, not {u.size}")
    for name, a in (("input", u), ("output", y)):
        if not np.all(np.isfinite(a)):
            raise InputError(f"the {name} has a NaN or infinite value at sample {int(np.flatnonzero(~np.isfinite(a))[0]) + 1}")
    if np.ptp(u) == 0:
        raise InputError("the input is constant: it excites nothing")
    return u, y, float(sample_time_s)


class _Record:
    """The record and its centred input."""

    def __init__(self, u, y, ts, lines):
        self.u, self.y, self.ts, self.lines = u, y, ts, lines
        self.n = u.size
        self.du = u - u[0]
        self.y_scale = float(np.std(y)) or 1.0

    def dead_time_s(self, max_delay_s: float) -> float:
        """Dead time from the impulse response (Wiener-Hopf equations on the first lags): first lag above 10 %.

        An upper estimate of the delay: a response of high relative degree rises slowly after it.

        The sampled response without delay starts at lag 1 (sensor read before the new input).
        """
        from scipy.linalg import solve_toeplitz

        lags = int(np.ceil(max_delay_s / self.ts)) + 40
        u = self.u - np.mean(self.u)
        y = self.y - np.mean(self.y)
        size = 1 << int(np.ceil(np.log2(2 * self.n)))
        fu, fy = np.fft.rfft(u, size), np.fft.rfft(y, size)
        ruu = np.fft.irfft(fu * np.conj(fu), size)[:lags]
        ryu = np.fft.irfft(fy * np.conj(fu), size)[:lags]
        try:
            h = solve_toeplitz(ruu, ryu)
        except (np.linalg.LinAlgError, ValueError):
            return 0.0
        first = int(np.flatnonzero(np.abs(h) >= 0.1 * np.max(np.abs(h)))[0])
        return float(np.clip(first - 1, 0, max_delay_s / self.ts) * self.ts)


class _OutputError:
    """Time-domain output-error refinement of one candidate and the result (the modal simulation of
    :mod:`.modal`: exact ZOH, any order)."""

    def __init__(self, rec: _Record, max_delay_s: float, pole_range: tuple[float, float]):
        self.rec, self.max_delay_s, self.pole_range = rec, max_delay_s, pole_range
        # the first samples also see inputs from before the record, through the delay: not fitted
        # (from the (delay + 2)-th sample on, everything before the record acts through the initial state)
        self.first = int(min(np.ceil(max_delay_s / rec.ts) + 2, rec.n // 10))
        self.n_fit = rec.n - self.first

    # parameter vector: [theta (nz + np), K / k_unit, delay / T, offset / y_scale, x0 (n) / y_scale]
    def _parts(self, form, x, k_unit):
        p = form.size
        return x[:p], x[p] * k_unit, x[p + 1] * self.rec.ts, x[p + 2] * self.rec.y_scale, x[p + 3:] * self.rec.y_scale

    def _terms(self, form, theta, delay):
        zeros, poles = form.roots(theta)
        return modal_terms(zeros, poles, 1.0, delay, self.rec.ts)

    def models(self, form, xs, k_unit) -> np.ndarray:
        """The model (without the offset) at every row of ``xs``, shape (rows, N): one compiled call."""
        xs = np.atleast_2d(xs)
        terms, inits = [], []
        for x in xs:
            theta, k, delay, _, x0 = self._parts(form, x, k_unit)
            lam, g0, g1, c, d, m = self._terms(form, theta, delay)
            terms.append((lam, g0, g1, c * k, d * k, m))
            inits.append(initial_state(lam, x0))
        n_sec = max(t[0].size for t in terms)
        pack = [np.zeros((len(terms), n_sec), dtype=complex) for _ in range(5)]
        for r, ((lam, g0, g1, c, _, _), init) in enumerate(zip(terms, inits)):
            for arr, v in zip(pack, (lam, g0, g1, c, init)):
                arr[r, : v.size] = v
        return modal_outputs(pack[0], pack[1], pack[2], pack[3], np.array([t[4] for t in terms]),
                             np.array([t[5] for t in terms], dtype=np.int64), pack[4], self.rec.du)

    def model(self, form, x, k_unit):
        out = self.models(form, x, k_unit)[0]
        out += self._parts(form, x, k_unit)[3]
        return out

    def residual(self, form, x, k_unit):
        return (self.model(form, x, k_unit) - self.rec.y)[self.first:]

    def jacobian(self, form, x, k_unit, central=False):
        """Finite differences for the roots and the delay (all points in one compiled call), exact columns for the
        gain, the offset and the initial state."""
        rec = self.rec
        p = form.size
        theta, k, delay, _, _ = self._parts(form, x, k_unit)
        moved = [i for i in range(p + 2) if i != p]
        jac = np.empty((rec.n, x.size), order="F")
        unit = x.copy()                    # the gain's column: the model of unit gain and no initial state
        unit[p + 3:] = 0.0
        unit[p] = 1.0
        if central:
            steps = np.array([step_size(x[i]) for i in moved])
            pts = np.repeat(x[None, :], 2 * len(moved), axis=0)
            pts[2 * np.arange(len(moved)), moved] += steps
            pts[2 * np.arange(len(moved)) + 1, moved] -= steps
            vals = self.models(form, np.vstack([unit[None, :], pts]), k_unit)
            jac[:, moved] = ((vals[1::2] - vals[2::2]) / (2 * steps[:, None])).T
        else:
            steps, pts = forward_points(x, moved)
            vals = self.models(form, np.vstack([unit[None, :], x[None, :], pts]), k_unit)
            jac[:, moved] = ((vals[2:] - vals[1]) / steps[:, None]).T
        jac[:, p] = vals[0]
        jac[:, p + 2] = rec.y_scale
        lam = self._terms(form, theta, delay)[0]
        jac[:, p + 3:] = free_columns(lam, rec.n) * rec.y_scale
        return jac[self.first:]

    def __call__(self, cand: Candidate, max_iter: int = FINAL_ITERATIONS) -> Candidate:
        rec = self.rec
        if cand.error is not None:
            return cand
        form, theta, k0, delay0 = self._slowed(*cand.payload)
        theta = theta.copy()
        k_unit = abs(k0) if k0 != 0 else 1.0
        n_state = form.np_
        n_par = form.size + 3 + n_state
        if n_par * SAMPLES_PER_PARAMETER > self.n_fit:
            return Candidate(cand.n_zeros, cand.n_poles, n_par,
                             error=f"{rec.n} samples cannot carry {n_par} parameters")
        lower, upper = np.full(form.size + 3 + n_state, -np.inf), np.full(form.size + 3 + n_state, np.inf)
        lower[: form.size], upper[: form.size] = form.bounds(*self.pole_range)
        theta = np.clip(theta, lower[: form.size] + 1e-9, upper[: form.size] - 1e-9)
        delay0 = float(np.clip(delay0, 0.0, self.max_delay_s))
        # gain, offset and initial state for the start by linear least squares
        x_unit = np.concatenate([theta, [1.0, delay0 / rec.ts, 0.0], np.zeros(n_state)])
        forced = self.models(form, x_unit, 1.0)[0]
        lam = self._terms(form, theta, delay0)[0]
        lin = np.column_stack([forced, np.ones(rec.n), free_columns(lam, rec.n)])
        try:
            coef = least_squares_qr(lin[self.first:], rec.y[self.first:])
        except (np.linalg.LinAlgError, ValueError) as exc:
            return Candidate(cand.n_zeros, cand.n_poles, n_par, error=f"the output-error start failed ({exc})")
        k_unit = abs(coef[0]) if coef[0] != 0 else k_unit
        x0 = np.concatenate([theta, [coef[0] / k_unit, delay0 / rec.ts], coef[1:] / rec.y_scale])
        lower[form.size + 1], upper[form.size + 1] = 0.0, self.max_delay_s / rec.ts
        return self._run(cand, form, x0, k_unit, lower, upper, max_iter)

    def _slowed(self, form, theta, k0, delay0):
        """The start with every real pole beyond half the top of the pole range moved there (the lag it adds
        taken from the delay): the bounds hold a pair's frequency, not the fast root of an overdamped one."""
        from piezo_ident.identify.dynamics.rational import RationalForm

        zeros, poles = form.roots(theta)
        cap = 0.5 * self.pole_range[1]
        fast = (poles.imag == 0) & (np.abs(poles) > cap)
        if not np.any(fast):
            return form, theta, k0, delay0
        lag = float(np.sum(1.0 / cap - 1.0 / np.abs(poles[fast])))
        poles = np.where(fast, -cap + 0j, poles)
        poles[fast] *= 1.0 + 1e-3 * np.arange(np.count_nonzero(fast))      # distinct
        try:
            new, th = RationalForm.from_roots(zeros, poles, form.omega_ref)
        except FitError:
            return form, theta, k0, delay0
        return new, th, k0, max(delay0 - lag, 0.0)

    def without_fast_poles(self, cand: Candidate) -> Candidate:
        """The start with its real poles at the top of the pole range (a lag of a fraction of a sample that the
        vector fit put there for the ZOH or a delay) taken into the delay, and as many of its fastest zeros
        dropped as keep D(s) proper."""
        from piezo_ident.identify.dynamics.rational import RationalForm

        if cand.error is not None:
            return cand
        form, theta, k0, delay0 = cand.payload
        zeros, poles = form.roots(theta)
        fast = [p for p in poles if p.imag == 0 and abs(p) >= 0.9 * self.pole_range[1]]
        if not fast or len(fast) == poles.size:
            return cand
        keep = [p for p in poles if not any(p == q for q in fast)]
        zeros = sorted(zeros, key=abs)
        while len(zeros) > len(keep):
            last = zeros.pop()
            if last.imag != 0 and zeros:            # its partner goes with it
                zeros.pop(min(range(len(zeros)), key=lambda i: abs(zeros[i] - last.conjugate())))
        from piezo_ident.identify.dynamics.vectfit import conjugate_closed

        try:
            new, th = RationalForm.from_roots(conjugate_closed(np.array(zeros, dtype=complex)),
                                              np.array(keep, dtype=complex), form.omega_ref)
        except FitError:
            return cand
        delay = min(delay0 + sum(1.0 / abs(p) for p in fast), self.max_delay_s)
        return Candidate(new.nz, new.np_, new.nz + new.np_ + 2, payload=(new, th, k0, delay))

    def resume(self, cand: Candidate) -> Candidate:
        """``cand`` refined further from where its fit stopped (FINAL_ITERATIONS more iterations)."""
        form, res, k_unit, _, _ = cand.payload
        lower, upper = np.full(res.x.size, -np.inf), np.full(res.x.size, np.inf)
        lower[: form.size], upper[: form.size] = form.bounds(*self.pole_range)
        lower[form.size + 1], upper[form.size + 1] = 0.0, self.max_delay_s / self.rec.ts
        out = self._run(cand, form, res.x, k_unit, lower, upper, FINAL_ITERATIONS)
        # a refinement that failed, or whose model the checks refuse, leaves the candidate as it was
        return out if out.error is None and out.payload[1].cost <= res.cost else cand

    def _run(self, cand, form, x0, k_unit, lower, upper, max_iter) -> Candidate:
        n_par = x0.size
        try:
            res = levenberg_marquardt(lambda x: self.residual(form, x, k_unit),
                                      lambda x, r: self.jacobian(form, x, k_unit), x0, lower=lower, upper=upper,
                                      max_iter=max_iter, ftol=1e-9)
        except (FitError, np.linalg.LinAlgError, ValueError) as exc:
            return Candidate(cand.n_zeros, cand.n_poles, n_par, error=f"the output-error fit failed ({exc})")
        error = self._check(form, res.x)
        chi2, limit = self._xcorr(res.residual)
        return Candidate(cand.n_zeros, cand.n_poles, n_par, bic=bic(res.cost, self.n_fit, n_par),
                         residual_rms=float(np.sqrt(res.cost / self.n_fit)), noise_ratio=chi2 / XCORR_LAGS,
                         at_noise_level=bool(chi2 <= limit and error is None), error=error,
                         payload=(form, res, k_unit, chi2, limit))

    def _check(self, form, x) -> str | None:
        _, poles = form.roots(x[: form.size])
        ts = self.rec.ts
        for p in poles:
            if abs(p) * ts > 4.0 or abs(p.imag) * ts > np.pi:
                return (f"the data cannot carry {form.np_} poles: the fitted pole at {format_root(p)} rad/s is faster "
                        f"than the sample time {ts:g} s resolves; use fewer poles")
        return None

    def _xcorr(self, resid: np.ndarray) -> tuple[float, float]:
        """Ljung's residual-input cross-correlation statistic over lags 0..XCORR_LAGS-1 and its 1 % limit."""
        from scipy.linalg import solve_toeplitz
        from scipy.special import chdtri

        u = self.rec.u[self.first:] - np.mean(self.rec.u[self.first:])
        e = resid - np.mean(resid)
        n, m = u.size, XCORR_LAGS
        size = 1 << int(np.ceil(np.log2(2 * n)))
        fu, fe = np.fft.rfft(u, size), np.fft.rfft(e, size)
        ru = np.fft.irfft(fu * np.conj(fu), size)[:m] / n            # sum_k u_k u_{k-lag}
        reu = np.fft.irfft(fe * np.conj(fu), size)[:m] / n           # sum_k e_k u_{k-lag}
        var_e = float(e @ e) / n
        try:
            stat = float(n * reu @ solve_toeplitz(ru, reu) / max(var_e, 1e-300))
        except (np.linalg.LinAlgError, ValueError):
            stat = float("inf")
        return stat, float(chdtri(m, XCORR_LEVEL))

    def estimate(self, chosen: Candidate, tried: list) -> DynamicsEstimate:
        rec = self.rec
        form, res, k_unit, chi2, limit = chosen.payload
        if not res.converged:
            warn_not_converged("output-error fit of the broadband record", res.message)
        x = res.x
        theta, k, delay, offset, _ = self._parts(form, x, k_unit)
        offset -= k * rec.u[0]                    # the model works with u - u_0: the output at 0 V
        jac = self.jacobian(form, x, k_unit, central=True)
        cov, s2 = covariance(jac, res.cost, self.n_fit)
        unc, modes = root_uncertainty(form, theta, cov[: form.size, : form.size])
        p = form.size
        r = res.residual
        y_fit = rec.y[self.first:]
        rms = float(np.sqrt(np.mean(r**2)))
        at_noise = bool(chi2 <= limit)
        metrics = {
            "fit_percent": float(100.0 * (1.0 - np.linalg.norm(r) / max(np.linalg.norm(y_fit - np.mean(y_fit)), 1e-300))),
            "residual_rms_um": rms, "noise_estimate_um": rms if at_noise else None,
            "xcorr_chi2": float(chi2), "xcorr_limit": float(limit), "at_noise_level": at_noise,
            "excitation_lines": int(rec.lines), "n_samples": int(rec.n), "n_samples_fitted": int(self.n_fit), "n_parameters": int(chosen.n_parameters),
            "converged": bool(res.converged), "iterations": int(res.iterations), "offset_um": float(offset),
        }
        _warn_unexplained(metrics, at_noise)
        method = ("broadband record: start and order candidates from its H1 frequency response (vector fitting, "
                  "exact ZOH model), then output error on every sample with the exact ZOH simulation of K D(s) "
                  "exp(-s delay) (sensor convention), the initial state and the offset estimated jointly")
        return DynamicsEstimate(
            static_gain=float(k), static_gain_std=float(np.sqrt(max(cov[p, p], 0.0)) * k_unit),
            dynamics=form.dynamics(theta), delay_s=float(delay),
            delay_std_s=float(np.sqrt(max(cov[p + 1, p + 1], 0.0)) * rec.ts), uncertainty=unc, metrics=metrics,
            candidates=[c.to_dict() for c in tried], method=method, sample_time_s=rec.ts, modes=modes)


#: below this fit % a broadband model leaves more of the output unexplained than a linear stage measured with a
#: decent sensor would (10 % of the output's variation in RMS)
POOR_FIT_PERCENT = 90.0


def _warn_unexplained(metrics: dict, at_noise: bool) -> None:
    """Warn when the linear model explains little of the output, whatever the residual-input correlation says.

    The correlation test cannot see a nonlinear response: the best linear model of a hysteretic device leaves a
    residual uncorrelated with the input by construction, so the order search may stop "at the noise level" on a
    residual that is mostly hysteresis.  The fit % says what the test cannot.
    """
    import warnings

    from piezo_ident.errors import PiezoIdentWarning

    fit = metrics["fit_percent"]
    if fit >= POOR_FIT_PERCENT:
        return
    warnings.warn(f"the linear model explains only {fit:.1f} % of the broadband record (residual "
                  f"{1e3 * metrics['residual_rms_um']:.3g} nm RMS"
                  + (", uncorrelated with the input" if at_noise else "")
                  + "): either the sensor noise is that large, or the device is not linear at this amplitude "
                  "(hysteresis, drift); the dynamics and their standard deviations may then be biased: fit them "
                  "from step recordings, or through the hysteresis model (fit-all)", PiezoIdentWarning, stacklevel=4)

