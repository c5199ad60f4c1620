"""The frequency-response fit of high orders: vector fitting to find every mode, the order against the noise.

What :func:`piezo_ident.identify.dynamics.frequency.fit_frequency_response` does (docs/dynamics-fits.md):

1. **Band and weights.**  Only the points in ``band_hz`` are fitted.  The error minimised is
   ``w_k (G_k - H_k) / |G_ref,k|`` (``relative``, the default, and ``coherence``, which multiplies in
   ``coh / sqrt(1 - coh^2)``) or ``(G_k - H_k) / rms|H|`` (``absolute``).  ``G_ref`` is the model of the
   previous pass, not the data: dividing by the noisy ``|H|`` biases K low by about the relative noise
   variance (points measured high weigh less); dividing by the model does not.
2. **Delay.**  A grid of delays (a quarter turn at the top frequency apart): vector fitting of a probe order
   on the delay-corrected data, the delay of the smallest residual kept.
3. **Orders.**  Two chains of vector fits (:mod:`.vectfit`): even pole counts, each one started from the
   previous one's relocated poles and a new lightly damped pair at the frequency of the largest smoothed
   residual (so a mode the data show is found where it is missing), and the same for odd counts (a real pole
   more).  The zeros are those of each rational model within ten times the top frequency.
4. **Noise and choice.**  The richest fit's residual gives the noise variance; the correlation of its
   neighbouring residuals (:func:`~piezo_ident.identify.dynamics.noise.correlation_inflation`) gives the
   number of independent points.  Each candidate is scored by ``RSS / (kappa s^2) + p ln(N / kappa)``
   (BIC with that variance); ties within 2 go to fewer parameters.
5. **Refinement.**  Weighted nonlinear least squares (the project's Levenberg-Marquardt) of K, D(s) (D(0) = 1
   exactly, stable poles) and the delay from the vector-fitting start; twice with the weights recomputed on
   the refined model.
"""

from __future__ import annotations

import warnings

import numpy as np

from piezo_ident.errors import FitError, InputError, PiezoIdentWarning
from piezo_ident.identify.dynamics import vectfit as vf
from piezo_ident.identify.dynamics.order_search import BIC_TIE
from piezo_ident.identify.dynamics.rational import RationalForm

#: the FRF fit tries up to this many poles by default
FRF_MAX_POLES = 24
#: the weightings
WEIGHTINGS = ("relative", "absolute", "coherence")
#: relocation runs on at most this many points (every k-th); the residues and the criterion on all of them
RELOCATION_POINTS = 1200
#: relocation iterations per candidate of a chain, and at the chosen order on every point
CHAIN_ITERATIONS = 4
FINAL_ITERATIONS = 3
#: a chain stops after this many pole counts in a row that lower its cost by less than CHAIN_GAIN (relative)
CHAIN_PATIENCE = 3
CHAIN_GAIN = 0.002
#: a zero beyond this multiple of the top frequency is not carried by the band (it only scales the response)
ZERO_BAND_FACTOR = 10.0
#: a pole is kept within this multiple of the top frequency
POLE_BAND_FACTOR = 10.0
#: weighted passes of the refinement (the first on the vector-fitting model's weights)
REFINE_PASSES = 2
#: the fit's residual above this multiple of the model-free noise estimate is warned about
NOISE_WARN_RATIO = 2.0
#: the smallest relative noise of a response the order search assumes (per complex point; a response computed
#: from a model, or written with 7 significant digits, is exact to about this)
RELATIVE_PRECISION = 1e-7


def check_weighting(weighting: str | None, has_coherence: bool) -> str:
    """The weighting to use: the given one (checked) or the default (``coherence`` when given, else relative)."""
    if weighting is None:
        return "coherence" if has_coherence else "relative"
    if weighting not in WEIGHTINGS:
        raise InputError(f"the weighting must be one of {', '.join(WEIGHTINGS)}, not {weighting!r}")
    if weighting == "coherence" and not has_coherence:
        raise InputError("coherence weighting needs a coherence column in the frequency response")
    return weighting


def band_mask(frequency_hz: np.ndarray, band_hz) -> np.ndarray:
    """The points within ``band_hz = (lo, hi)`` Hz (all when None); refuses a band with fewer than 3 points."""
    f = np.asarray(frequency_hz, dtype=float)
    if band_hz is None:
        return np.ones(f.size, dtype=bool)
    lo, hi = (float(v) for v in band_hz)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo < hi):
        raise InputError(f"the band must be two frequencies LO < HI in Hz, not {lo:g} {hi:g}")
    keep = (f >= lo) & (f <= hi)
    if np.count_nonzero(keep) < 3:
        raise InputError(f"the band {lo:g}-{hi:g} Hz holds {np.count_nonzero(keep)} of the measured frequencies "
                         f"({f[0]:g}-{f[-1]:g} Hz): at least 3 are needed")
    return keep


class VFSearch:
    """The delay, the candidate orders and the chosen start for one frequency response (module docstring).

    Parameters
    ----------
    data : _FrfData
        In-band data; ``data.weight`` the base weights (coherence or ones).
    weighting : str
        One of :data:`WEIGHTINGS`.
    max_poles : int
    """

    def __init__(self, data, weighting: str, max_poles: int):
        self.data, self.weighting = data, weighting
        self.max_poles = int(max_poles)
        d = data
        self.top = float(d.omega[-1])
        self.half = np.exp(1j * d.omega * d.sample_time_s / 2) if d.sampled else np.ones(d.omega.size)
        self.scale = float(np.sqrt(np.mean(np.abs(d.h) ** 2)))
        step = max(1, int(np.ceil(d.omega.size / RELOCATION_POINTS)))
        self.sub = np.arange(0, d.omega.size, step)
        self.omega_max = POLE_BAND_FACTOR * self.top
        lo, hi = d.pole_range()
        self.omega_max = min(self.omega_max, hi)

    # ------------------------------------------------------------------ weights
    def vf_weight(self, ref: np.ndarray) -> np.ndarray:
        """Equation weights of the vector fit against the reference magnitude ``|G_ref|``."""
        if self.weighting == "absolute":
            return np.full(ref.size, 1.0 / self.scale)
        return self.data.weight / np.maximum(np.abs(ref), 1e-300)

    def corrected(self, tau: float) -> np.ndarray:
        d = self.data
        return d.h * np.exp(1j * d.omega * tau) * self.half

    # ------------------------------------------------------------------ one fit
    def fit(self, hd: np.ndarray, w: np.ndarray, n_poles: int, poles=None, iterations=CHAIN_ITERATIONS,
            peaks=()) -> vf.VectorFit:
        d, sub = self.data, self.sub
        if poles is None:
            poles = vf.starting_poles(float(d.omega[0]), float(d.omega[-1]), n_poles, peaks)
        with np.errstate(all="ignore"):
            poles = vf.relocate(d.s[sub], hd[sub], w[sub], poles, iterations, self.omega_max)
            return vf.fit_residues(d.s, hd, w, poles)

    def delay(self, peaks) -> float:
        """The delay of the grid with the smallest residual of a probe-order vector fit (decimated points)."""
        d = self.data
        grid = d.delay_grid
        if grid.size <= 1:
            return float(grid[0]) if grid.size else 0.0
        n_probe = int(np.clip(2 * len(peaks) + 3, 4, min(self.max_poles, 12)))
        sub = self.sub
        best = (np.inf, 0.0)
        for tau in grid:
            hd = self.corrected(tau)
            w = self.vf_weight(np.abs(d.h))
            with np.errstate(all="ignore"):
                try:
                    poles = vf.relocate(d.s[sub], hd[sub], w[sub],
                                        vf.starting_poles(float(d.omega[0]), self.top, n_probe, peaks), 3,
                                        self.omega_max)
                    cost = vf.fit_residues(d.s[sub], hd[sub], w[sub], poles).cost
                except np.linalg.LinAlgError:
                    continue
            if cost < best[0]:
                best = (cost, float(tau))
        return best[1]

    def rescan_delay(self, tau: float, fit: vf.VectorFit, steps: int = 6) -> float:
        """The delay on a grid an eighth turn (at the top frequency) apart around ``tau``, at the chosen order."""
        d = self.data
        step = 0.25 * np.pi / self.top
        grid = tau + step * np.arange(-steps, steps + 1)
        grid = grid[(grid >= 0) & (grid <= d.max_delay_s + 1e-15)]
        w = self.vf_weight(np.abs(fit(d.s)))
        best = (np.inf, tau)
        for t in grid:
            hd = self.corrected(t)
            with np.errstate(all="ignore"):
                try:
                    p = vf.relocate(d.s[self.sub], hd[self.sub], w[self.sub], fit.poles, 3, self.omega_max)
                    cost = vf.fit_residues(d.s, hd, w, p).cost
                except np.linalg.LinAlgError:
                    continue
            if cost < best[0]:
                best = (cost, float(t))
        return best[1]

    def candidates(self, tau: float, peaks, n_zeros: int | None, orders) -> list:
        """``(n_poles, VectorFit)`` for every pole count of ``orders`` (two warm-started chains)."""
        d = self.data
        hd = self.corrected(tau)
        w = self.vf_weight(np.abs(d.h))
        fits = {}
        for parity in (0, 1):
            counts = sorted(n for n in orders if n % 2 == parity)
            prev, stale = None, 0
            for n in counts:
                if stale >= CHAIN_PATIENCE:
                    break
                if prev is None or n - prev.poles.size not in (0, 2):
                    start = None
                else:
                    start = np.concatenate([prev.poles, self._new_pair(prev, hd, w)])
                try:
                    fit = self.fit(hd, w, n, poles=start, peaks=peaks)
                except np.linalg.LinAlgError:
                    continue
                gain = prev is not None and fit.cost < (1.0 - CHAIN_GAIN) * prev.cost
                if start is not None and not gain:   # the chain is stuck: try Gustavsen's own start, keep the better
                    try:
                        fresh = self.fit(hd, w, n, peaks=peaks)
                        if fresh.cost < fit.cost:
                            fit = fresh
                    except np.linalg.LinAlgError:
                        pass
                    gain = fit.cost < (1.0 - CHAIN_GAIN) * prev.cost
                stale = 0 if (prev is None or gain) else stale + 1
                fits[n] = fit
                prev = fit
        return sorted(fits.items())

    def _new_pair(self, fit: vf.VectorFit, hd, w) -> np.ndarray:
        """A lightly damped pair at the frequency where the smoothed weighted residual is largest."""
        d = self.data
        r = np.abs(w * (fit(d.s) - hd)) ** 2
        k = max(1, d.omega.size // 100)
        smooth = np.convolve(r, np.ones(2 * k + 1) / (2 * k + 1), mode="same")
        b = float(d.omega[int(np.argmax(smooth))])
        return np.array([complex(-vf.STARTING_DAMPING * b, b), complex(-vf.STARTING_DAMPING * b, -b)])

    def final(self, tau: float, n_poles: int, start: vf.VectorFit, peaks) -> vf.VectorFit:
        """The chosen order relocated on every point, with weights on its own model."""
        d = self.data
        hd = self.corrected(tau)
        best = start
        for poles in (start.poles, None):
            w = self.vf_weight(np.abs(start(d.s)))
            p0 = vf.starting_poles(float(d.omega[0]), self.top, n_poles, peaks) if poles is None else poles
            with np.errstate(all="ignore"):
                try:
                    p = vf.relocate(d.s, hd, w, p0, FINAL_ITERATIONS if poles is not None else 8, self.omega_max)
                    fit = vf.fit_residues(d.s, hd, w, p)
                except np.linalg.LinAlgError:
                    continue
            if fit.cost < best.cost * (1 + 1e-9) or best is start:
                best = fit
        return best


def zeros_for(fit: vf.VectorFit, top: float, n_zeros: int | None, n_poles: int) -> np.ndarray:
    """The zeros of a vector fit that the band carries (or the ``n_zeros`` smallest, pairs kept whole)."""
    z = fit.zeros()
    z = z[np.argsort(np.abs(z), kind="stable")]
    groups, i = [], 0
    while i < z.size:                       # a pair stays together
        if abs(z[i].imag) > vf.REAL_TOL * abs(z[i]) and i + 1 < z.size:
            groups.append(z[i:i + 2])
            i += 2
        else:
            groups.append(z[i:i + 1])
            i += 1
    out = []
    for g in groups:
        if n_zeros is None:
            if np.abs(g[0]) > ZERO_BAND_FACTOR * top:
                break
            if len(out) + g.size <= n_poles:
                out += list(g)
        elif len(out) + g.size <= n_zeros:
            out += list(g)
        if n_zeros is not None and len(out) == n_zeros:
            break
    out = np.array(out, dtype=complex)
    if n_zeros is not None and out.size < n_zeros:
        return None
    return vf.conjugate_closed(out) if out.size else out


#: scores of vector fits (not full optima) within this of the lowest tie: the fewest parameters win
VF_TIE = 10.0


def scores(cands: list, sigma2: float, kappa: float, n_res: int) -> list[float]:
    """``RSS / (kappa s^2) + p ln(N / kappa)`` of each ``(n_parameters, cost)``: BIC with a known variance."""
    return [c / (kappa * sigma2) + p * np.log(max(n_res / kappa, 2.0)) for p, c in cands]


def choose(cands: list, sigma2: float, kappa: float, n_res: int) -> int:
    """Index of the chosen candidate: the lowest :func:`scores`, ties (:data:`VF_TIE`) to fewer parameters."""
    score = scores(cands, sigma2, kappa, n_res)
    low = min(score)
    tied = [i for i, s in enumerate(score) if s <= low + max(BIC_TIE, VF_TIE)]
    return min(tied, key=lambda i: cands[i][0])


def warn_above_noise(rms: float, noise: float, n_zeros: int, n_poles: int, max_poles: int,
                     most_tried: int | None = None, sampled: bool = True) -> None:
    """Warn that the residual is well above the model-free noise estimate, with what to do.

    When the search tried more poles than it kept, more poles are not the advice: they did not pay for their
    parameters, so the structure left is more likely the measurement's (a smooth error from point to point, which
    the neighbour differences do not see as noise) than modes the model lacks.

    Parameters
    ----------
    rms, noise : float
        The fit's weighted residual RMS and the model-free noise estimate (relative).
    n_zeros, n_poles : int
        The fitted orders.
    max_poles : int
        The most poles allowed.
    most_tried : int, optional
        The most poles the order search fitted (None when the user gave the order).
    sampled : bool
        The fit models the sampled rig (else a rig's response fitted as continuous is one cause of such a
        residual, and ``--sample-time`` its remedy).
    """
    if not (noise > 0 and rms > NOISE_WARN_RATIO * max(noise, RELATIVE_PRECISION)):
        return                          # (a residual at the precision of exact data is no structure)
    head = (f"the fit with {n_zeros} zeros and {n_poles} poles leaves a residual {rms / noise:.1f} times the noise "
            f"the data show (neighbour differences)")
    if most_tried is None:
        more = (f"try more poles (--poles {min(n_poles + 2, max_poles)}), " if n_poles < max_poles else "")
        tail = (f": it misses structure in the response; {more}narrow the fit to the control band (--band LO HI), "
                "or check the measurement (nonlinearity, leakage)")
    elif n_poles < most_tried:
        tail = (f"; fits of up to {most_tried} poles were tried and their extra poles did not pay for their "
                "parameters, so what is left is more likely the measurement's than modes the model lacks: check it "
                "(transients left in a stepped sine, leakage, nonlinearity, drift"
                + ("" if sampled else "; a response measured on a sampled rig needs --sample-time")
                + "), narrow the fit to the control band (--band LO HI), or give --poles N for modes you know the "
                "device has")
    else:
        tail = (f": it misses structure in the response, and {most_tried} poles were the most the order search tried"
                + ("" if most_tried >= max_poles else " (the points carry no more parameters: more points would let "
                   "it try more)")
                + "; narrow the fit to the control band (--band LO HI), or check the measurement (nonlinearity, "
                "leakage)")
    warnings.warn(head + tail, PiezoIdentWarning, stacklevel=4)


#: a left-half-plane zero beyond this multiple of the top frequency changes the band by little: the
#: refinement's delay and poles absorb it (it made the refinement slow to converge: a flat valley)
FAR_ZERO_FACTOR = 3.0
#: a zero and a pole closer than this fraction of the pole's magnitude cancel (neither is carried by the data)
CANCEL_TOL = 0.02


def simplify(zeros: np.ndarray, poles: np.ndarray, top: float, forced: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Start roots without what the band cannot tell from a delay or from nothing: ``(zeros, poles, delay_s)``.

    A right-half-plane zero beyond the top frequency is a delay to the band (``1 - s/z ~ exp(-s/z)``): it goes
    into the delay as ``Re(1/z)``; so does a real pole beyond twice the top frequency (``1/|p|``).  A zero next to a pole (within :data:`CANCEL_TOL`) cancels it: both go.
    Forced orders keep every root.
    """
    if forced:
        return zeros, poles, 0.0
    zeros, poles = list(zeros), list(poles)
    extra = 0.0
    kept = []
    for z in zeros:
        if z.real > 0 and abs(z) > top:
            extra += float((1.0 / z).real)
        else:
            kept.append(z)
    zeros = kept
    fast = [p for p in poles if p.imag == 0 and abs(p) > 2.0 * top]
    for p in fast[: max(len(poles) - len(zeros) - 1, 0)]:       # a fast real pole is a lag: kept proper
        extra += 1.0 / abs(p)
        poles.remove(p)
    changed = True
    while changed:
        changed = False
        for z in list(zeros):
            if z.imag < 0:
                continue
            near = [p for p in poles if (p.imag >= 0) == (z.imag >= 0) and abs(p - z) < CANCEL_TOL * abs(p)
                    and (abs(p.imag) > 0) == (abs(z.imag) > 0)]
            if near and len(poles) > 1 + (1 if z.imag > 0 else 0):
                p = near[0]
                for r in ((z, z.conjugate()) if z.imag > 0 else (z,)):
                    zeros.remove(min(zeros, key=lambda q: abs(q - r)))
                for r in ((p, p.conjugate()) if p.imag > 0 else (p,)):
                    poles.remove(min(poles, key=lambda q: abs(q - r)))
                changed = True
                break
    return (vf.conjugate_closed(np.array(zeros, dtype=complex)), vf.conjugate_closed(np.array(poles, dtype=complex)),
            max(extra, 0.0))


def prune(zeros, poles, omega_lo: float, top: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Drop cancelling zero/pole pairs, and real pairs below the band: ``(zeros, poles, gain factor)``.

    A real zero and a real pole both below a third of the lowest frequency act on the band as their ratio
    ``p / z`` (a gain), which the band cannot split from K: both go and K takes the factor.  A zero within
    :data:`CANCEL_TOL` of a pole goes with it (factor ``p / z`` too, about 1).
    """
    zeros, poles = list(np.asarray(zeros, dtype=complex)), list(np.asarray(poles, dtype=complex))
    factor = 1.0
    changed = True
    while changed and len(poles) > 1:
        changed = False
        slow_z = [z for z in zeros if z.imag == 0 and abs(z) < omega_lo / 3]
        slow_p = [p for p in poles if p.imag == 0 and abs(p) < omega_lo / 3]
        far = [z for z in zeros if z.real < 0 and z.imag >= 0 and abs(z) > FAR_ZERO_FACTOR * top]
        if far and len(zeros) > 0:
            z = far[0]
            zeros.remove(z)
            if z.imag > 0:
                zeros.remove(min(zeros, key=lambda q: abs(q - z.conjugate())))
            changed = True
            continue
        if slow_z and slow_p:
            z, p = slow_z[0], slow_p[0]
            factor *= float((p / z).real)
            zeros.remove(z)
            poles.remove(p)
            changed = True
            continue
        for z in zeros:
            if z.imag < 0:
                continue
            near = [p for p in poles if (p.imag > 0) == (z.imag > 0) and p.imag >= 0
                    and abs(p - z) < CANCEL_TOL * abs(p)]
            if near and len(poles) > (2 if z.imag > 0 else 1):
                p = near[0]
                factor *= float((p / z).real) if z.imag == 0 else float(abs(p / z) ** 2)
                for r, bag in ((z, zeros), (p, poles)):
                    bag.remove(r)
                    if r.imag > 0:
                        bag.remove(min(bag, key=lambda q: abs(q - r.conjugate())))
                changed = True
                break
    return (vf.conjugate_closed(np.array(zeros, dtype=complex)), vf.conjugate_closed(np.array(poles, dtype=complex)),
            factor)


def form_start(fit: vf.VectorFit, zeros: np.ndarray, omega_ref: float, poles=None):
    """``(form, theta, K)`` of D(s) = the vector fit's poles and the chosen zeros, K from the fit at s = 0."""
    form, theta = RationalForm.from_roots(zeros, fit.poles if poles is None else poles, omega_ref)
    k = fit.static_gain()
    if not (np.isfinite(k) and k != 0):
        raise FitError("the vector fit has no finite static gain")
    return form, theta, k
