"""The frequency-response fit end to end: band, weights, the vector-fitting search, refinement, the result.

:func:`fit_frf` is what :func:`~piezo_ident.identify.dynamics.frequency.fit_frequency_response` runs; the method
is in :mod:`.frf_search`.  The refinement is the project's Levenberg-Marquardt on the residual of
:class:`~piezo_ident.identify.dynamics.frequency._OrderFitter` with the weights of the chosen weighting put
on the model of the previous pass (a per-point rotation by the phase of H makes ``w (G/H - 1) |H| / |G_ref|``
and ``w (G - H) / |G_ref|`` the same least-squares problem).
"""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np

from piezo_ident.errors import FitError
from piezo_ident.identify.dynamics import frf_search as fs
from piezo_ident.identify.dynamics import noise as nz
from piezo_ident.identify.dynamics.estimate import DynamicsEstimate, warn_not_converged
from piezo_ident.identify.dynamics.frf_sampled import SampledFit, SampledModel
from piezo_ident.identify.dynamics.order_search import Candidate
from piezo_ident.identify.dynamics.rational import RationalForm, covariance, levenberg_marquardt, root_uncertainty


def _weighted(data, weighting: str, ref: np.ndarray, scale: float):
    """A shallow copy of ``data`` whose weights make the residual that of ``weighting`` against ``|ref|``."""
    out = copy.copy(data)
    if weighting == "absolute":
        out.weight = np.abs(data.h) / scale
    else:
        out.weight = data.weight * np.abs(data.h) / np.maximum(np.abs(ref), 1e-300)
    return out


def response_terms(form, theta: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``D(s)`` and ``d log D / d theta`` of :class:`RationalForm` by products (no complex logarithm).

    The same values as :meth:`RationalForm.log_response` (``exp`` of its first output); the logarithm of every
    factor at every point was most of the refinement's time.
    """
    s = np.asarray(s, dtype=complex)
    num = np.ones(s.size, dtype=complex)
    den = np.ones(s.size, dtype=complex)
    jac = np.zeros((s.size, form.size), dtype=complex)
    i = 0
    for _ in range(form.n_pq):
        wn, zeta = form.omega_ref * np.exp(theta[i]), np.exp(theta[i + 1])
        u = s / wn
        f = 1.0 + 2.0 * zeta * u + u * u
        den *= f
        jac[:, i] = (2.0 * zeta * u + 2.0 * u * u) / f
        jac[:, i + 1] = -2.0 * zeta * u / f
        i += 2
    if form.n_pl:
        u = s / (form.omega_ref * np.exp(theta[i]))
        f = 1.0 + u
        den *= f
        jac[:, i] = u / f
        i += 1
    for q in range(form.n_zq):
        y = s / form.zero_scales[q]
        f = 1.0 + theta[i] * y + theta[i + 1] * y * y
        num *= f
        jac[:, i] = y / f
        jac[:, i + 1] = y * y / f
        i += 2
    if form.n_zl:
        y = s / form.zero_scales[-1]
        f = 1.0 + theta[i] * y
        num *= f
        jac[:, i] = y / f
    return num / den, jac


class _Continuous:
    """Residual and Jacobian of ``w (K D(s) e^(-s tau) / H - 1)`` for the continuous model (fast path)."""

    def __init__(self, data):
        self.data = data

    def residual(self, form, k_unit, x, d):
        dd, _ = response_terms(form, x[:-2], d.s)
        r = d.weight * (x[-2] * k_unit * dd * np.exp(-d.s * x[-1] * d.delay_unit) / d.h - 1.0)
        return np.concatenate([r.real, r.imag])

    def jacobian(self, form, k_unit, x, d, base=None):
        dd, dlog = response_terms(form, x[:-2], d.s)
        gh = d.weight * x[-2] * k_unit * dd * np.exp(-d.s * x[-1] * d.delay_unit) / d.h
        cols = np.column_stack([dlog, np.full(d.s.size, 1.0 / x[-2]), -d.s * d.delay_unit]) * gh[:, None]
        return np.vstack([cols.real, cols.imag])


def refine(data, weighting: str, form, theta, k0: float, tau: float, ref: np.ndarray, scale: float,
           order_fitter, passes: int = fs.REFINE_PASSES):
    """Levenberg-Marquardt of ``[theta, K, delay]`` in ``passes`` passes, weights on the previous model;
    ``order_fitter`` is the frequency fit's class of one order's fitter (passed in: that module calls this
    one)."""
    fitter = order_fitter(data, strict=True)
    fast = SampledFit(data) if data.sampled else _Continuous(data)
    k_unit = abs(k0) if k0 != 0 else 1.0
    x = np.concatenate([theta, [k0 / k_unit, tau / data.delay_unit]])
    lower, upper = np.full(x.size, -np.inf), np.full(x.size, np.inf)
    lower[:-2], upper[:-2] = form.bounds(*data.pole_range())
    x[:-2] = np.clip(x[:-2], lower[:-2] + 1e-9, upper[:-2] - 1e-9)
    lower[-1], upper[-1] = 0.0, data.max_delay_s / data.delay_unit
    x[-1] = np.clip(x[-1], lower[-1], upper[-1])
    res, wd = None, None
    for _ in range(max(int(passes), 1)):
        wd = _weighted(data, weighting, ref, scale)
        res = levenberg_marquardt(lambda v: fast.residual(form, k_unit, v, wd),
                                  lambda v, r: fast.jacobian(form, k_unit, v, wd, base=r),
                                  x, lower=lower, upper=upper, max_iter=60 if res is None else 20)
        x = res.x
        ref = data.model(form, x[:-2], x[-2] * k_unit, x[-1] * data.delay_unit)
    return fitter, _at_precision(res), k_unit, wd


#: a Gauss-Newton step that would lower the cost by less than this fraction of one residual's variance is no step:
#: the parameters are within sqrt(0.01) = 0.1 of their standard deviations of the optimum
PRECISION_DECREASE = 1e-2


def _at_precision(res):
    """``res``, converged when no step lowered the cost and the best one would lower it by nothing that counts.

    The partial fractions of a sampled model of many poles lose digits where the response is many decades below
    its plateau (a 19-pole stage measured to 1e-11 of its static gain: 4e-7 of the response there, the terms of
    the sum being larger than it), so the cost moves by 1e-8 of itself from one evaluation to the next and the
    optimiser stops at a gradient the noise of the evaluation hides.  When the Gauss-Newton decrease
    ``g^T (J^T J)^-1 g`` there is below :data:`PRECISION_DECREASE` of the variance of one residual, the
    parameters are within a tenth of their standard deviations of the minimum: converged.  On exact data the
    variance is that of :data:`~.frf_search.RELATIVE_PRECISION` at least.
    """
    if res.converged or res.message != "no step lowers the cost":
        return res
    j, r = res.jacobian, res.residual
    g = j.T @ r
    try:
        gain = float(g @ np.linalg.lstsq(j.T @ j, g, rcond=None)[0])
    except np.linalg.LinAlgError:
        return res
    # the residuals are relative: on exact data their variance is rounding, below any measurement's precision
    s2 = max(res.cost / max(r.size - res.x.size, 1), 0.5 * fs.RELATIVE_PRECISION ** 2)
    if gain < PRECISION_DECREASE * s2:
        return replace(res, converged=True, message="at the precision of the model's evaluation")
    return res


def fit_frf(data, *, n_zeros, n_poles, max_poles: int, weighting: str, band_hz, order_fitter, full=None,
            averages: int | None = None, coherence=None, target=None) -> DynamicsEstimate:
    """Fit one frequency response (in-band ``data``) by the method of :mod:`.frf_search`.

    Parameters
    ----------
    data : _FrfData
        The in-band points, base weights (coherence or ones).
    n_zeros, n_poles : int or None
        Forced orders (each may be None: chosen).
    max_poles : int
    weighting : str
        One of :data:`~piezo_ident.identify.dynamics.frf_search.WEIGHTINGS`.
    band_hz : (float, float) or None
        As asked (recorded).
    order_fitter : type
        The frequency fit's fitter of one order (``frequency._OrderFitter``), which builds the estimate.
    full : (omega, h) or None
        All measured points, for the error outside the band.
    averages : int, optional
        Averages of an H1 estimate with ``coherence``: the noise level then comes from the coherence.
    coherence : ndarray, optional
        In-band coherence.
    target : _FrfData, optional
        The data the chosen model is refined on and scored against, when not ``data`` itself: a response of the
        sampled rig (:mod:`.frf_sampled`), whose points below 0.3 times the sample rate, the ZOH's distortion
        taken out, are ``data`` (the search, the orders and the start).
    """
    d = data
    search = fs.VFSearch(d, weighting, max_poles)
    from piezo_ident.identify.dynamics.vectfit import resonance_peaks

    peaks = resonance_peaks(d.omega, d.h)
    tau = search.delay(peaks)
    n_res = 2 * int(np.count_nonzero(d.weight > 0))
    limit = n_res // 2 // 2                                   # parameters the points carry (2 points each)
    if n_poles is not None:
        orders = [int(n_poles)]
    else:
        orders = [n for n in range(1, int(max_poles) + 1) if 2 * n + 2 <= limit]
    if not orders:
        raise FitError(f"{d.omega.size} points are too few for any order asked")
    cands = search.candidates(tau, peaks, n_zeros, orders)
    if not cands:
        raise FitError(f"no usable start for {n_zeros} zeros and {n_poles} poles")
    hd = search.corrected(tau)
    w_vf = search.vf_weight(np.abs(d.h))
    # noise: the richest candidate's residual, and how correlated it is
    rich_n, rich_fit = max(cands, key=lambda c: c[0])
    rich_r = w_vf * (rich_fit(d.s) - hd)
    kappa = nz.correlation_inflation(rich_r[d.weight > 0])
    # at least the relative precision no measurement goes below: on exact data (a response computed from a
    # transfer function) the richest fit's residual is rounding, and the BIC would pay any order to fit it
    sigma2 = max(rich_fit.cost / max(n_res - (2 * rich_n + 2), 1), 0.5 * fs.RELATIVE_PRECISION ** 2)
    if averages is not None and coherence is not None and weighting != "absolute":
        level = nz.coherence_noise(d.weight, coherence, averages)
        sigma2 = max(sigma2, 0.5 * level**2)       # per real residual
    # every zero count of every pole count: the residues with the relative degree constrained (linear)
    rows, usable = [], []
    for n, fit in cands:
        counts = [z for z in (range(n + 1) if n_zeros is None else [int(n_zeros)]) if z <= n]
        with np.errstate(all="ignore"):
            costs = fs.vf.residue_costs(d.s, hd, w_vf, fit.poles, [n - z for z in counts], search.top)
        for n_z, cost in zip(counts, costs):
            usable.append((n, n_z, fit))
            rows.append((n + n_z + 2, cost))
    pick = fs.choose(rows, sigma2, kappa, n_res) if len(rows) > 1 else 0
    n_sel, nz_sel, fit_sel = usable[pick]
    tau = search.rescan_delay(tau, fit_sel)
    fit_sel = search.final(tau, n_sel, fit_sel, peaks)
    hd = search.corrected(tau)
    with np.errstate(all="ignore"):
        fit_sel = fs.vf.fit_residues(d.s, hd, search.vf_weight(np.abs(fit_sel(d.s))), fit_sel.poles,
                                     relative_degree=n_sel - nz_sel, scale=search.top)
    zeros_sel = fs.zeros_for(fit_sel, search.top, nz_sel, n_sel)
    if zeros_sel is None:
        raise FitError(f"no usable start for {nz_sel} zeros and {n_sel} poles")
    zeros_sel, poles_sel, extra = fs.simplify(zeros_sel, fit_sel.poles, search.top, n_zeros is not None
                                              or n_poles is not None)
    t = d if target is None else target
    form, theta, k0 = fs.form_start(fit_sel, zeros_sel, t.omega_ref, poles_sel)
    n_sel = poles_sel.size
    tau0 = min(tau + extra, t.max_delay_s)
    ref0 = (fit_sel(d.s) * np.exp(-d.s * tau) / search.half if target is None
            else t.model(form, theta, k0, tau0))
    scale = search.scale if target is None else float(np.sqrt(np.mean(np.abs(t.h) ** 2)))
    try:
        fitter, res, k_unit, wd = refine(t, weighting, form, theta, k0, tau0, ref0, scale, order_fitter)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise FitError(f"the refinement of {zeros_sel.size} zeros and {n_sel} poles failed ({exc})") from None
    forced_any = n_zeros is not None or n_poles is not None
    for _ in range(2):                 # what the refinement made of roots the band cannot tell: prune, refit
        if forced_any:
            break
        x = res.x
        z0, p0 = form.roots(x[:-2])
        z1, p1, factor = fs.prune(z0, p0, float(t.omega[0]), float(t.omega[-1]))
        if z1.size == z0.size and p1.size == p0.size:
            break
        try:
            form1, theta1 = RationalForm.from_roots(z1, p1, t.omega_ref)
            ref = t.model(form, x[:-2], x[-2] * k_unit, x[-1] * t.delay_unit)
            fitter, res, k_unit, wd = refine(t, weighting, form1, theta1, x[-2] * k_unit * factor,
                                             x[-1] * t.delay_unit, ref, scale, order_fitter, passes=1)
            form = form1
        except (FitError, np.linalg.LinAlgError, ValueError):
            break
    if not forced_any:                 # on the exact model of the rig, or the continuous one: the same rules
        fitter, res, k_unit, wd, form = _exact_steps(t, weighting, (fitter, res, k_unit, wd, form), scale,
                                                     order_fitter, max_poles, float(d.omega[-1]))
    error = fitter._check(form, res.x)
    if error is not None and n_zeros is not None and n_poles is not None:
        raise FitError(error)
    score = fs.scores(rows, sigma2, kappa, n_res)
    table = []
    for (n, n_z, _), (npar, cost), sc in zip(usable, rows, score):
        rms = float(np.sqrt(2.0 * cost / n_res))
        table.append(Candidate(int(n_z), int(n), int(npar), bic=float(sc), residual_rms=rms,
                               noise_ratio=float(rms / np.sqrt(2 * sigma2)) if sigma2 > 0 else None,
                               at_noise_level=bool(sigma2 > 0 and rms <= 1.3 * np.sqrt(2 * sigma2))))
    chosen = Candidate(int(zeros_sel.size), int(n_sel), int(zeros_sel.size + n_sel + 2), payload=(form, res, k_unit))
    return _estimate(fitter, wd, chosen, table, weighting=weighting, band_hz=band_hz, full=full,
                     sigma_rich=float(np.sqrt(2 * sigma2)), kappa=kappa, max_poles=max_poles,
                     most_tried=None if n_poles is not None else max((c.n_poles for c in table), default=n_sel))


#: the exact model's residual above this multiple of its model-free noise: a mode the start did not see is looked for
MISSING_MODE_RATIO = 1.15
#: modes added on the exact model at most
MAX_ADDED_MODES = 3
#: a complex zero pair in the band damped more than this is tried without (it may stand for part of the delay)
DAMPED_ZERO = 0.15
#: the band's top decade starts at this fraction of its top frequency: a real left-half-plane zero there is tried
#: without (the same trade), and its real or well-damped poles count as near the top
REAL_ZERO_DECADE = 0.1


def _exact_steps(t, weighting, state, scale, order_fitter, max_poles: int, start_top: float):
    """On the exact (sampled) model: drop the roots it does not need, add the modes it misses.

    The start was fitted in s below 0.3 times the sample rate (``start_top``, rad/s), where the ZOH's aliases
    still show: it may carry roots beyond the band that only bend the response there (with as many zeros as
    poles, the fraction of the delay is not even determined by a sampled response), and it cannot see a mode
    above that band.  The roots beyond the band (all at once, else a group at a time, the delay taking their
    share) and the well-damped zero pairs in it (damping above :data:`DAMPED_ZERO`: their phase lead trades
    with the delay) are dropped while the BIC allows (``simpler_wins``), a root the sample time cannot resolve
    always; then, while the residual is above :data:`MISSING_MODE_RATIO` times its own model-free noise, a
    lightly damped pole pair (alone, or with a zero pair below it, the antiresonance of a collocated stage) is
    tried where the smoothed residual above ``start_top`` is largest, kept when the BIC falls and the new pair
    is a mode: its damping off the bound and no zero cancelling it (below ``start_top`` the search in s has
    chosen the orders already).
    """
    fitter, res, k_unit, wd, form = state
    top = float(t.omega[-1])

    def refit(zeros, poles, x, ref_form, passes=1, extra=0.0, factor=1.0):
        form1, theta1 = RationalForm.from_roots(zeros, poles, t.omega_ref)
        ref = t.model(ref_form, x[:-2], x[-2] * k_unit, x[-1] * t.delay_unit)
        delay = float(np.clip(x[-1] * t.delay_unit + extra, 0.0, t.max_delay_s))
        out = refine(t, weighting, form1, theta1, x[-2] * k_unit * factor, delay, ref, scale, order_fitter,
                     passes=passes)
        return out + (form1,)

    def cost_on(state, ref):
        """The cost of ``state``'s model with the weights of the model ``ref``: two models on one criterion."""
        x = state[1].x
        g = t.model(state[4], x[:-2], x[-2] * state[2], x[-1] * t.delay_unit)
        return float(np.sum(np.abs(t.weight * (g - t.h) / np.maximum(np.abs(ref), 1e-300)) ** 2))

    def model_of(state):
        x = state[1].x
        return t.model(state[4], x[:-2], x[-2] * state[2], x[-1] * t.delay_unit)

    def simpler_wins(rich, simple) -> bool:
        """BIC on the simpler model's weights, each point scaled by its own noise: the simpler is kept unless the
        richer lowers the cost by more than ``ln(N)`` per parameter.

        The weights are those of the model without the roots in question (with the richer model's, a spurious
        peak where the data are mostly noise would lower its own weights there and look like a gain), and each
        residual is divided by the local noise of the simpler model's residual (:func:`_local_variance`): where
        the noise swamps the response (an H1 estimate of few averages keeps a coherence near 0.5 there, so its
        weights do not fall) the relative noise is tens of times the plateau's, and one variance for all points
        would let a pair of poles fitted to that noise pass for a mode.
        """
        ref = model_of(simple)
        w = t.weight / np.maximum(np.abs(ref), 1e-300)
        r_simple, r_rich = w * (model_of(simple) - t.h), w * (model_of(rich) - t.h)
        var = _local_variance(r_simple)
        c_simple, c_rich = float(np.sum(np.abs(r_simple) ** 2 / var)), float(np.sum(np.abs(r_rich) ** 2 / var))
        n = 2 * t.omega.size
        s2 = c_rich / max(n - rich[1].x.size, 1)
        return bool(c_simple - c_rich < max(rich[4].size - simple[4].size, 0) * np.log(n) * s2)

    def far_groups(roots):
        """Index groups (a pair, or a real root) of the roots beyond the band, largest first."""
        far = [i for i in np.argsort(-np.abs(roots)) if abs(roots[i]) > top and roots[i].imag >= 0]
        return [[int(i)] + ([int(np.argmin(np.abs(roots - roots[i].conjugate())))] if roots[i].imag > 0 else [])
                for i in far]

    def damped_zero_pairs(zeros):
        """Index groups of the zeros in the band that trade with a delay: the well-damped complex pairs (an
        antiresonance is lightly damped) and the real left-half-plane zeros in its top decade (a creep zero is
        slow); each is a candidate the BIC decides on."""
        pairs = [[int(i), int(np.argmin(np.abs(zeros - zeros[i].conjugate())))] for i in range(zeros.size)
                 if zeros[i].imag > 0 and abs(zeros[i]) <= top and abs(zeros[i].real) > DAMPED_ZERO * abs(zeros[i])]
        real = [[int(i)] for i in range(zeros.size)
                if zeros[i].imag == 0 and zeros[i].real < 0 and REAL_ZERO_DECADE * top < abs(zeros[i]) <= top]
        return pairs + real

    def damped_top_poles(poles):
        """Indices of the real and well-damped poles in the band's top decade or beyond (not a mode)."""
        return [int(i) for i in range(poles.size) if abs(poles[i]) > REAL_ZERO_DECADE * top
                and (poles[i].imag == 0 or abs(poles[i].real) > DAMPED_ZERO * abs(poles[i]))]

    def drop_far_roots(state):
        """The roots beyond the band all at once, else one group (a pair or a real root) at a time, largest first.

        To the band, a zero factor ``1 - s/z`` is ``exp(-s/z)`` and a pole factor ``1/(1 - s/p)`` is ``exp(s/p)``:
        the delay takes ``Re(1/z)`` or ``-Re(1/p)`` for each root dropped.  A model with a root the sample time
        cannot resolve (``_check``) takes the first option that has none, whatever the BIC says.
        """
        while True:
            res, form = state[1], state[4]
            x = res.x
            bad = state[0]._check(form, x) is not None      # a root the sample time cannot resolve: it must go
            z0, p0 = form.roots(x[:-2])
            options = [(g, []) for g in far_groups(z0)] + [([], g) for g in far_groups(p0)]
            if len(options) > 1:
                options.insert(0, (sum((o[0] for o in options), []), sum((o[1] for o in options), [])))
            trade = damped_zero_pairs(z0)
            options += [(g, []) for g in trade]
            top_z, top_p = sum(trade, []), damped_top_poles(p0)
            if top_z and top_p:                # zeros and poles near the top that only shape it together
                options.append((sorted(set(top_z) | {i for g in far_groups(z0) for i in g}),
                                sorted(set(top_p) | {i for g in far_groups(p0) for i in g})))
            for gz, gp in options:
                zeros, poles = np.delete(z0, gz), np.delete(p0, gp)
                if poles.size < max(zeros.size, 1):
                    continue
                extra = float(np.sum(1.0 / z0[gz]).real - np.sum(1.0 / p0[gp]).real)
                try:
                    tried = refit(zeros, poles, x, form, extra=extra)
                except (FitError, np.linalg.LinAlgError, ValueError):
                    continue
                if tried[0]._check(tried[4], tried[1].x) is None and (bad or simpler_wins(state, tried)):
                    state = tried
                    break
            else:
                return state

    def prune(state):
        """The rules of :func:`~piezo_ident.identify.dynamics.frf_search.prune` (slow real pairs, cancellations)."""
        res, form = state[1], state[4]
        z0, p0 = form.roots(res.x[:-2])
        z1, p1, factor = fs.prune(z0, p0, float(t.omega[0]), top)
        if z1.size == z0.size and p1.size == p0.size:
            return state
        try:
            tried = refit(z1, p1, res.x, form, factor=factor)
        except (FitError, np.linalg.LinAlgError, ValueError):
            return state
        return tried if tried[0]._check(tried[4], tried[1].x) is None else state

    state = drop_far_roots(state)
    for _ in range(MAX_ADDED_MODES):
        fitter, res, k_unit, wd, form = state
        m = t.omega.size
        r = res.residual[:m] + 1j * res.residual[m:]
        used = wd.weight > 0
        noise = nz.difference_noise(r[used])
        rms = float(np.sqrt(np.mean(np.abs(r[used]) ** 2)))
        above = t.omega > start_top
        if not (noise > 0 and rms > MISSING_MODE_RATIO * noise) or form.np_ + 2 > max_poles or not above.any():
            break
        k = max(1, m // 100)
        smooth = np.convolve(np.abs(r) ** 2, np.ones(2 * k + 1) / (2 * k + 1), mode="same")
        b = float(t.omega[int(np.argmax(np.where(above, smooth, -np.inf)))])
        x = res.x
        z0, p0 = form.roots(x[:-2])
        pair = [complex(-0.01 * b, b), complex(-0.01 * b, -b)]
        anti = [complex(-0.01 * 0.9 * b, 0.9 * b), complex(-0.01 * 0.9 * b, -0.9 * b)]
        best = None
        for zeros in (z0, np.concatenate([z0, anti])):
            try:
                tried = refit(zeros, np.concatenate([p0, pair]), x, form, passes=2)
            except (FitError, np.linalg.LinAlgError, ValueError):
                continue
            if tried[0]._check(tried[4], tried[1].x) is None and not simpler_wins(tried, state) \
                    and _new_mode(tried[4], tried[1].x, b) and (best is None or cost_on(tried, model_of(state))
                                                                < cost_on(best, model_of(state))):
                best = tried
        if best is None:
            break
        state = drop_far_roots(prune(best))
    # a zero the refinement brought onto a pole (or a slow real pair) is no root of the device either
    pruned = prune(state)
    return state if pruned is state else drop_far_roots(pruned)


#: points each side in the running median of the local noise
LOCAL_NOISE_HALF_WIDTH = 25


def _local_variance(r: np.ndarray) -> np.ndarray:
    """Variance of each point of a complex residual ordered by frequency, from its neighbours' second differences.

    ``|r[k+1] - 2 r[k] + r[k-1]|^2 / 6`` estimates the local complex variance (a smooth trend drops out); its
    running median over :data:`LOCAL_NOISE_HALF_WIDTH` points each side, over ``ln 2`` (the median of an
    exponential), is robust to a sharp feature; floored at a thousandth of the overall median (exact data).
    """
    from scipy.ndimage import median_filter

    r = np.asarray(r, dtype=complex)
    if r.size < 5:
        return np.full(r.size, max(float(np.mean(np.abs(r) ** 2)), 1e-300))
    d = np.abs(r[2:] - 2.0 * r[1:-1] + r[:-2]) ** 2 / 6.0
    d = np.concatenate([d[:1], d, d[-1:]])
    size = min(2 * LOCAL_NOISE_HALF_WIDTH + 1, d.size)
    var = median_filter(d, size=size, mode="nearest") / np.log(2.0)
    return np.maximum(var, 1e-3 * max(float(np.median(var)), 1e-300))


def _new_mode(form, x, near: float) -> bool:
    """Whether the pole pair nearest ``near`` (rad/s) is a mode: damping off its lower bound, no zero cancelling it."""
    zeros, poles = form.roots(x[:-2])
    upper = poles[poles.imag > 0]
    if upper.size == 0:
        return False
    p = upper[int(np.argmin(np.abs(np.abs(upper) - near)))]
    if -p.real / abs(p) <= 1.01e-4:
        return False
    return not np.any(np.abs(zeros - p) < fs.CANCEL_TOL * abs(p))


def _estimate(fitter, wd, chosen, table, *, weighting, band_hz, full, sigma_rich, kappa, max_poles,
              most_tried=None) -> DynamicsEstimate:
    d = fitter.data
    form, res, k_unit = chosen.payload
    if not res.converged:
        warn_not_converged("frequency-response fit", res.message)
    x = res.x
    theta, gain, delay = x[:-2], x[-2] * k_unit, x[-1] * d.delay_unit
    m = 2 * d.omega.size
    jac = (SampledFit(d) if d.sampled else _Continuous(d)).jacobian(form, k_unit, x, wd)
    cov_white, _ = covariance(jac, res.cost, m)
    cov = nz.sandwich_covariance(jac, res.residual)
    # the wider of the two per parameter: the sandwich's own scatter must not make a white-noise fit overconfident
    widen = np.sqrt(np.maximum(np.diag(cov), 0.0) / np.maximum(np.diag(cov_white), 1e-300))
    widen = np.maximum(widen, 1.0)
    cov = cov_white * np.outer(widen, widen)
    unc, modes = root_uncertainty(form, theta, cov[: form.size, : form.size])
    g = d.model(form, theta, gain, delay)
    rel = g / d.h - 1.0
    r = res.residual[: d.omega.size] + 1j * res.residual[d.omega.size:]
    used = wd.weight > 0
    rms = float(np.sqrt(np.mean(np.abs(r[used]) ** 2)))
    free = nz.difference_noise(r[used])
    fs.warn_above_noise(rms, free, form.nz, form.np_, max_poles, most_tried, sampled=bool(d.sampled))
    in_band = float(np.sqrt(np.mean(np.abs(rel) ** 2)))
    metrics = {
        "in_band_error": in_band, "relative_error_rms": in_band,
        "weighting": weighting, "weighted_residual_rms": rms, "noise_estimate": free,
        "noise_ratio": float(rms / free) if free > 0 else None,
        "noise_from_richest_fit": sigma_rich, "noise_correlation_inflation": float(kappa),
        "fit_percent": float(100.0 * (1.0 - np.linalg.norm(g - d.h) / max(np.linalg.norm(d.h - np.mean(d.h)),
                                                                           1e-300))),
        "n_points": int(d.omega.size), "n_parameters": int(chosen.n_parameters),
        "band_hz": [float(d.omega[0] / (2 * np.pi)), float(d.omega[-1] / (2 * np.pi))],
        "band_asked_hz": None if band_hz is None else [float(v) for v in band_hz],
        "converged": bool(res.converged), "iterations": int(res.iterations),
    }
    if full is not None and full[0].size > d.omega.size:
        from piezo_ident.identify.dynamics.rational import continuous_response

        omega_all, h_all = full

        g_all = (SampledModel(omega_all, d.sample_time_s).response(form, theta, gain, delay) if d.sampled
                 else continuous_response(form, theta, gain, delay, omega_all))
        metrics["error_all_points"] = float(np.sqrt(np.mean(np.abs(g_all / h_all - 1.0) ** 2)))
    method = (f"frequency response: vector fitting (pole relocation, stable conjugate pairs) over a grid of delays "
              f"for the start and the order, then Levenberg-Marquardt on the {weighting} complex error of K, D(s) "
              "and the delay jointly, weights on the model" + (", the model sampled exactly (ZOH, sensor convention)"
                                                              if d.sampled else ""))
    return DynamicsEstimate(
        static_gain=float(gain), static_gain_std=float(np.sqrt(max(cov[-2, -2], 0.0)) * k_unit),
        dynamics=form.dynamics(theta), delay_s=float(delay),
        delay_std_s=float(np.sqrt(max(cov[-1, -1], 0.0)) * d.delay_unit), uncertainty=unc, metrics=metrics,
        candidates=[c.to_dict() for c in table], method=method, sample_time_s=d.sample_time_s, modes=modes)
