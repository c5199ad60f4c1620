"""Starting points of the nonlinear fit: candidate poles, each completed by linear least squares.

Several guesses of the poles (a Steiglitz-McBride output-error estimate in discrete time mapped to
continuous-time poles through ``p = ln(z) / T``, a first/second-order guess from the rise time and
the overshoot, and a grid of log-spaced real poles and damped pairs), each with the numerator and the
levels solved by linear least squares for its poles on the transient windows of the steps; the best
few distinct ones are refined (:mod:`piezo_ident.identify.dynamics.refine`).  With a delay parameter the
guesses are made without delay, and the best ``DELAY_START_POLES`` of them are tried again at each delay
of a grid up to the dead time.
"""

from __future__ import annotations

import itertools

import numpy as np
from numba import njit

from piezo_ident.errors import FitError
from piezo_ident.identify.dynamics.compressed import householder_r
from piezo_ident.identify.dynamics.layout import Layout, sensor_tf_x
from piezo_ident.identify.dynamics.rows import Problem

#: with a delay parameter, this many of the best pole guesses are tried again at each delay of the grid
DELAY_START_POLES = 8
#: a :class:`StartCache` keeps at most this many regressor values (8 bytes each) for the other candidates
CACHE_FLOATS = 4_000_000
#: a small least-squares problem is solved from its R factor unless a diagonal entry is below this fraction of
#: the largest (numerically rank deficient: numpy's minimum-norm lstsq then)
RANK_RTOL = 1e-10


class StartCache:
    """The parts of the starting points that every candidate order of one order search shares.

    An order search fits about 20 candidate orders to the same records; their starting points share the
    transient windows (which depend on the records and the resolved length only), the candidate poles of
    each number of poles (:func:`start_poles`, a Steiglitz-McBride estimate among them), and each candidate
    pole set's regressors (the windows' step responses to each power of the numerator through those poles,
    the same for every number of zeros).  Each is computed for the first candidate that needs it and reused
    by the others: the starts are the same as without the cache.  Use one cache for one set of records.
    """

    def __init__(self, max_floats: int = CACHE_FLOATS):
        self.max_floats = max_floats
        self.windows: dict = {}
        self.poles: dict = {}
        self.regressors: dict = {}
        self.floats = 0
        self.fitted: dict = {}

    def remember(self, lay: Layout, theta: np.ndarray) -> None:
        """Keep a candidate's refined parameters: the starts of the candidates that nest it
        (:meth:`nested_starts`)."""
        self.fitted[(lay.nz, lay.np_, lay.n_delay)] = (lay.poles(theta[lay.den_slice]), np.array(theta, dtype=float))

    def nested_starts(self, lay: Layout, lo: np.ndarray, hi: np.ndarray, sample_time_s: float) -> list[np.ndarray]:
        """Starts from the refined candidates one zero or one pole smaller (:meth:`remember`), when there are.

        One zero more: the smaller fit with the new numerator coefficient 0 (a zero at infinity: the same model,
        the same cost).  One pole more: the smaller fit with a real pole three times faster than its fastest (at
        most 2 / T) added: near the smaller fit, with the lag of that pole more.  The first starts where the
        smaller order ended (its refinement ends at least as good as the smaller optimum); the search still tries
        at least one of its own starts after these (``min_tried`` of :func:`.refine.refine`), since both begin
        in the smaller fit's basin.
        """
        out = []
        for nz, npl in ((lay.nz - 1, lay.np_), (lay.nz, lay.np_ - 1)):
            got = self.fitted.get((nz, npl, lay.n_delay))
            if got is None or nz < 0 or npl < 1:
                continue
            poles, theta = got
            rest = theta[npl + nz:]                            # delay, levels and step amplitudes
            if rest.size != lay.size - lay.np_ - lay.nz:
                continue
            num = theta[npl: npl + nz]
            if nz < lay.nz:
                den, num = theta[:npl], np.append(num, 0.0)
            else:
                fastest = float(np.max(np.abs(poles))) if poles.size else 1.0 / sample_time_s
                den = lay.theta_den_from_poles(np.append(poles, -min(3.0 * fastest, 2.0 / sample_time_s)))
                if den is None:
                    continue
            out.append(np.clip(np.concatenate([den, num, rest]), lo + 1e-9, hi - 1e-9))
        return out

    def windows_of(self, prob: Problem) -> "Windows":
        key = prob.resolved
        if key not in self.windows:
            self.windows[key] = Windows(prob)
        return self.windows[key]

    def poles_of(self, win: "Windows", lay: Layout, omega_lo: float, omega_hi: float) -> list:
        key = (win.resolved, lay.np_, omega_lo, omega_hi)
        if key not in self.poles:
            self.poles[key] = start_poles(win.prob, lay, omega_lo, omega_hi, win.alpha0)
        return self.poles[key]

    def regressors_of(self, win: "Windows", lay: Layout, td: np.ndarray, delay_samples: float) -> tuple:
        """``(regressors, centred)``, each of shape ``(lay.nz + 1, rows)``: :meth:`Windows.regressor` of the powers
        ``0 .. lay.nz`` and :meth:`Windows.centred` of each, as rows."""
        key = (win.resolved, lay.omega, td.tobytes(), float(delay_samples))
        regs = self.regressors.get(key)
        if regs is None or regs[0].shape[0] <= lay.nz:
            have = 0 if regs is None else regs[0].shape[0]
            new = [win.regressor(lay, td, power, delay_samples) for power in range(have, lay.nz + 1)]
            more = (np.array(new), np.array([win.centred(reg) for reg in new]))
            regs = more if regs is None else (np.concatenate([regs[0], more[0]]), np.concatenate([regs[1], more[1]]))
            if key in self.regressors or self.floats < self.max_floats:
                self.floats += 2 * win.prob.n_rows * len(new)
                self.regressors[key] = regs
        return regs[0][: lay.nz + 1], regs[1][: lay.nz + 1]


class Windows:
    """The window problem of a step fit's problem (:meth:`Problem.transient_windows`) as the linear starts
    use it: each piece's weighted mean removed from the output, the pieces as index arrays."""

    def __init__(self, prob: Problem):
        self.resolved = prob.resolved
        win, self.first_piece = prob.transient_windows()
        self.prob = win
        self.alpha0 = np.array([s.delta_um for st in prob.steps for s in st])
        self.starts = np.array([sl.start for sl in win.row_slices])
        self.piece = np.repeat(np.arange(len(win.row_slices)), [sl.stop - sl.start for sl in win.row_slices])
        self.w2 = win.weight**2
        self.w2_sum = np.add.reduceat(self.w2, self.starts)
        self.ws = self.w2 / self.w2_sum[self.piece]
        self.wyc = win.weight * (win.y - np.add.reduceat(self.ws * win.y, self.starts)[self.piece])

    def centred(self, column: np.ndarray) -> np.ndarray:
        """A regressor with each piece's weighted mean removed, times the rows' weights (the levels projected out)."""
        return self.prob.weight * (column - np.add.reduceat(self.ws * column, self.starts)[self.piece])

    def regressor(self, lay: Layout, td: np.ndarray, power: int, delay_samples: float) -> np.ndarray:
        """The windows' response (block means, steps scaled by their size) to ``x^power / d(x)`` with delay."""
        win = self.prob
        numx = np.zeros(power + 1)
        numx[0] = 1.0                      # x^power
        b, a = sensor_tf_x(numx, lay.den_x(td), lay.omega, win.sample_time_s, lay.poles(td),
                           delay_samples * win.sample_time_s)
        return win.step_models([(b, a)], self.alpha0)[:, 0]


def ranked_starts(prob: Problem, lay: Layout, lo: np.ndarray, hi: np.ndarray, omega_lo: float, omega_hi: float,
                  n_starts: int, delay_starts=(0.0,), cache: StartCache | None = None) -> list[np.ndarray]:
    """The ``n_starts`` best distinct starting parameter vectors (lowest linear-least-squares cost first).

    Parameters
    ----------
    prob : Problem
        The fit's problem, rows set (its transient windows rank the starts).
    lay : Layout
    lo, hi : ndarray, shape (lay.size,)
        Parameter range (:meth:`Layout.bounds`).
    omega_lo, omega_hi : float
        Range of the pole speeds in rad/s.
    n_starts : int
    delay_starts : sequence of float
        Delays in samples to start from (used when ``lay`` has a delay parameter).
    cache : StartCache, optional
        What the other candidate orders of the same records computed already (None: a fresh one).

    Raises
    ------
    FitError
        No candidate pole set gave a usable start.
    """
    cache = cache if cache is not None else StartCache()
    npl = lay.np_
    win = cache.windows_of(prob)
    candidates = []
    for poles in cache.poles_of(win, lay, omega_lo, omega_hi):
        td = lay.theta_den_from_poles(poles)
        if td is None:
            continue
        td = np.clip(td, lo[: npl] + 1e-9, hi[: npl] - 1e-9)
        start = linear_start(win, lay, td, cache.regressors_of(win, lay, td, 0.0), 0.0)
        if start is not None:
            candidates.append(start)
    if not candidates:
        raise FitError("no usable starting point for the dynamic fit")
    candidates.sort(key=lambda c: c[0])
    if lay.n_delay:
        for delay in (d for d in delay_starts if d > 0):
            for _, theta in candidates[:DELAY_START_POLES]:
                td = theta[:npl]
                start = linear_start(win, lay, td, cache.regressors_of(win, lay, td, float(delay)), float(delay))
                if start is not None:
                    candidates.append(start)
        candidates.sort(key=lambda c: c[0])
    chosen = []
    dyn = np.r_[: npl, lay.delay_slice]            # distinct in the poles or the delay
    for cost, theta in candidates:
        if all(np.max(np.abs(theta[dyn] - t[dyn])) > 0.05 for _, t in chosen):
            chosen.append((cost, theta))
        if len(chosen) >= n_starts:
            break
    return [theta for _, theta in chosen]


def linear_start(win: Windows, lay: Layout, td, regressors: tuple, delay_samples: float = 0.0):
    """Numerator and levels by linear least squares for given poles (and delay): (cost, theta) or None.

    ``regressors`` are ``(regressors, centred)`` of the powers ``0 .. lay.nz`` as rows
    (:meth:`StartCache.regressors_of`: :meth:`Windows.regressor` and :meth:`Windows.centred` of it, each piece's
    level projected out, Frisch-Waugh); the level of a record's first piece is its baseline.  The arithmetic in
    one compiled call (:func:`_linear_start`); numpy's minimum-norm ``lstsq`` when the centred regressors are
    numerically rank deficient.
    """
    rt, ct = regressors
    status, gamma, levels, cost = _linear_start(rt, ct, win.wyc, win.prob.y, win.w2, win.starts, win.w2_sum)
    if status == _RANK_DEFICIENT:
        gamma = np.linalg.lstsq(ct.T, win.wyc, rcond=None)[0]
        status, gamma, levels, cost = _linear_start(rt, ct, win.wyc, win.prob.y, win.w2, win.starts, win.w2_sum,
                                                    gamma)
    if status != _OK:
        return None
    theta = np.concatenate([td, gamma[1:] / gamma[0], [delay_samples] * lay.n_delay, levels[win.first_piece],
                            gamma[0] * win.alpha0])
    return cost, theta


_OK, _NOT_FINITE, _RANK_DEFICIENT, _NO_GAIN = 0, 1, 2, 3


@njit(cache=True, nogil=True)
def _linear_start(rt, ct, wyc, y, w2, starts, w2_sum, gamma=None):
    """``(status, gamma, levels, cost)`` of :func:`linear_start`: ``gamma`` minimising ``‖ctᵀ gamma - wyc‖``
    (from the R factor of ``[ctᵀ wyc]``, as :func:`least_squares_small`; given: kept), the rest ``y - rtᵀ
    gamma``, each piece's weighted mean of it and the weighted squares about those means."""
    q, n = rt.shape
    levels = np.zeros(starts.size)
    for k in range(q):
        for i in range(n):
            if not np.isfinite(rt[k, i]):
                return _NOT_FINITE, np.zeros(q), levels, 0.0
    if gamma is None:
        at = np.empty((q + 1, n))
        at[:q] = ct
        at[q] = wyc
        t = householder_r(at)
        dmax, dmin = 0.0, np.inf
        for k in range(q):
            dmax, dmin = max(dmax, abs(t[k, k])), min(dmin, abs(t[k, k]))
        if dmin <= RANK_RTOL * dmax:
            return _RANK_DEFICIENT, np.zeros(q), levels, 0.0
        gamma = np.empty(q)
        for k in range(q - 1, -1, -1):            # back substitution
            acc = t[k, q]
            for j in range(k + 1, q):
                acc -= t[k, j] * gamma[j]
            gamma[k] = acc / t[k, k]
    if not abs(gamma[0]) > 1e-12:
        return _NO_GAIN, gamma, levels, 0.0
    rest = y.copy()
    for k in range(q):
        g = gamma[k]
        for i in range(n):
            rest[i] -= rt[k, i] * g
    cost = 0.0
    for p in range(starts.size):
        hi = starts[p + 1] if p + 1 < starts.size else n
        acc = 0.0
        for i in range(starts[p], hi):
            acc += w2[i] * rest[i]
        levels[p] = acc / w2_sum[p]
        for i in range(starts[p], hi):
            d = rest[i] - levels[p]
            cost += w2[i] * d * d
    return _OK, gamma, levels, cost


def least_squares_small(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``argmin ‖a x - b‖`` for a tall ``a`` of a few columns: from the R factor of ``[a b]`` (compiled
    Householder QR), ``numpy.linalg.lstsq`` (minimum norm) when ``a`` is numerically rank deficient."""
    k = a.shape[1]
    at = np.empty((k + 1, a.shape[0]))           # [a b] transposed, as the QR kernel takes it
    at[:k] = a.T
    at[k] = b
    t = householder_r(at)
    d = np.abs(np.diag(t)[:k])
    if d.min() <= RANK_RTOL * d.max():
        return np.linalg.lstsq(a, b, rcond=None)[0]
    from scipy.linalg import solve_triangular

    return solve_triangular(t[:k, :k], t[:k, k], check_finite=False)


def start_poles(prob: Problem, lay: Layout, omega_lo: float, omega_hi: float, alpha0) -> list[np.ndarray]:
    """Candidate pole sets: Steiglitz-McBride, rise time/overshoot, a log-spaced grid."""
    ts = prob.sample_time_s
    npl = lay.np_
    out = []
    sm = steiglitz_mcbride_poles(prob, npl, alpha0)
    if sm is not None:
        out.append(to_continuous(sm, ts, omega_lo, omega_hi))
    rt = rise_overshoot_poles(prob, npl)
    if rt is not None:
        out.append(rt)
    top = min(omega_hi / 4.0, 3.0 / ts)
    bottom = max(omega_lo * 3.0, 1e-6)
    n_grid = 10 if npl <= 3 else 6
    grid = -np.geomspace(bottom, top, n_grid)
    out += [np.array(c, dtype=complex) for c in itertools.combinations_with_replacement(grid, npl)]
    if npl >= 2:
        for wn in np.geomspace(bottom, top, n_grid):
            for zeta in (0.15, 0.4, 0.7):
                pair = [complex(-zeta * wn, wn * np.sqrt(1 - zeta**2)), complex(-zeta * wn, -wn * np.sqrt(1 - zeta**2))]
                rest = [complex(-min(5.0 * wn * (k + 1), top)) for k in range(npl - 2)]
                out.append(np.array(pair + rest))
    return out


def steiglitz_mcbride_poles(prob: Problem, npl: int, alpha0, iterations: int = 8):
    """Discrete-time output-error poles by Steiglitz-McBride iterations on ``y - baseline`` vs the scaled steps.

    ``prob`` is the window problem of :meth:`Problem.transient_windows`: each piece starts at rest
    at the baseline of its first step.
    """
    from scipy.signal import lfilter

    pairs = []
    for rec, st, (pos, val, col) in zip(prob.records, prob.steps, prob.increments):
        d = np.zeros(rec.output_um.size)
        np.add.at(d, pos, val * alpha0[col])
        pairs.append((np.cumsum(d), rec.output_um - st[0].baseline_um))
    a = np.array([1.0])
    for _ in range(iterations):
        rows, rhs = [], []
        for u, y in pairs:
            uf, yf = lfilter([1.0], a, u), lfilter([1.0], a, y)
            n = yf.size
            k = np.arange(npl + 1, n)
            cols = [-yf[k - i] for i in range(1, npl + 1)] + [uf[k - i] for i in range(1, npl + 2)]
            rows.append(np.column_stack(cols))
            rhs.append(yf[k])
        A, bb = np.vstack(rows), np.concatenate(rhs)
        if not np.all(np.isfinite(A)):
            return None
        coef = least_squares_small(A, bb)
        a_new = np.concatenate([[1.0], coef[:npl]])
        z = np.roots(a_new)
        if np.any(np.abs(z) >= 1.0):   # keep the prefilter stable
            z = np.where(np.abs(z) >= 1.0, 0.999 * z / np.abs(z), z)
            a_new = np.real(np.poly(z))
        a = a_new
    return np.roots(a)


def to_continuous(zd: np.ndarray, ts: float, omega_lo: float, omega_hi: float) -> np.ndarray:
    """``p = ln(z) / T`` for discrete poles, made stable, conjugate-closed and within range."""
    out = []
    for z in zd:
        if abs(z) < np.exp(-omega_hi * ts):
            z = np.exp(-omega_hi * ts / 2)
        if abs(z.imag) < 1e-12 or z.real <= 0 and abs(z.imag) < 1e-9:
            p = complex(np.log(max(abs(z), 1e-300)) / ts)
        else:
            p = complex(np.log(complex(z)) / ts)
        if p.real > -omega_lo:
            p = complex(-omega_lo * 2, p.imag)
        out.append(p)
    out = np.array(out)
    # conjugate-closed: real poles stay, complex ones paired exactly
    res = [p for p in out if p.imag == 0]
    res += [complex(p.real, s * p.imag) for p in out if p.imag > 0 for s in (1, -1)]
    return np.array(res) if len(res) == len(out) else np.real(out).astype(complex)


def rise_overshoot_poles(prob: Problem, npl: int):
    """A first/second-order guess from the first step: overshoot and peak time, or the 63 % rise time."""
    rec, st = prob.records[0], prob.steps[0][0]
    ts = rec.sample_time_s
    seg = rec.output_um[st.end_index: st.segment_end]
    if seg.size < 5 or st.delta_um == 0:
        return None
    v = (seg - st.baseline_um) / st.delta_um
    peak = int(np.argmax(v))
    over = float(v[peak] - 1.0)
    if over > 0.02 and peak > 0:
        lm = np.log(over)
        zeta = -lm / np.sqrt(np.pi**2 + lm**2)
        wd = np.pi / (peak * ts + ts)
        wn = wd / np.sqrt(1 - zeta**2)
        poles = [complex(-zeta * wn, wd), complex(-zeta * wn, -wd)]
        base = wn
    else:
        above = np.flatnonzero(v >= 0.632)
        if above.size == 0:
            return None
        base = 1.0 / ((above[0] + 1) * ts)
        poles = [complex(-base)]
    k = 1
    while len(poles) < npl:
        poles.append(complex(-min(5.0 * k * base, 3.0 / ts)))
        k += 1
    if len(poles) > npl:  # one pole asked, underdamped data: use the decay rate
        poles = [complex(-abs(poles[0]))]
    return np.array(poles)
