"""The nuisances of the fit: the input-to-output delay and the operator states at the first sample.

The delay is scanned with a fine operator grid (flexible enough to fit any loop, so wrong radii do
not pass for a delay); the shortest delay within four noise variances of the best residual wins.
The initial states come from the one-parameter family ``z0_i = clip(u_prev, u_0 - r_i, u_0 + r_i)``
(the states after a monotone move from ``u_prev`` to ``u_0``; ``u_prev = u_0`` is the centred state).
"""

from __future__ import annotations

import warnings

import numpy as np

from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.identify.hysteresis.bank import initial_state, regressors, sample_rows
from piezo_ident.identify.hysteresis.checks import reversals
from piezo_ident.models.hysteresis import PIModel

#: ``delay="auto"`` warns when delays more than 2 samples apart all leave a residual within this
#: relative margin of the best one (the real Model_Vi_Do.dat: 1 to 6 samples within 1 %).
DELAY_AMBIGUITY_RTOL = 0.01
#: regressor values the delay scan holds at once (64 MB)
_SCAN_VALUES = 8_000_000


def _lapack(name: str):
    from scipy.linalg import get_lapack_funcs

    fn = _LAPACK.get(name)
    if fn is None:
        fn = _LAPACK[name] = get_lapack_funcs((name,), (np.empty((1, 1)),))[0]
    return fn


_LAPACK: dict = {}


def cholesky(g: np.ndarray, lower: bool) -> np.ndarray | None:
    """The Cholesky factor of ``g`` (float64) as ``scipy.linalg.cho_factor(g, lower, check_finite=False)[0]``
    gives it (LAPACK's potrf, the other triangle left as it was), or None where that raises (not positive
    definite).  Called directly: the fits factor thousands of small matrices, and scipy's wrappers (its checks
    and batching) cost about as much as the factorisation."""
    c, info = _lapack("potrf")(g, lower=lower, overwrite_a=False, clean=False)
    if info > 0:
        return None
    if info < 0:
        raise ValueError(f"LAPACK potrf: illegal value in argument {-info}")
    return c


def cholesky_solve(c: np.ndarray, b: np.ndarray, lower: bool) -> np.ndarray:
    """``scipy.linalg.cho_solve((c, lower), b, check_finite=False)`` by LAPACK's potrs directly (see :func:`cholesky`)."""
    x, info = _lapack("potrs")(c, b, lower=lower, overwrite_b=False)
    if info != 0:
        raise ValueError(f"LAPACK potrs: illegal value in argument {-info}")
    return x


def lsq_sse(a: np.ndarray, target: np.ndarray, gram: np.ndarray | None = None) -> float:
    """Residual sum of squares of the least-squares fit of ``target`` by the columns of ``a``.

    The coefficients come from the normal equations of the column-scaled ``a`` (``gram = a.T @ a``
    when given), the residual is then formed explicitly, so the coefficients' rounding errors enter
    the sum only squared.  Directions whose eigenvalue is below 1e-20 of the largest (a fine
    operator grid has nearly collinear columns) are left out, as a numerical range.
    """
    if gram is None:
        gram = a.T @ a
    norm = np.sqrt(np.diag(gram))
    norm[norm == 0] = 1.0
    g = gram / np.outer(norm, norm)
    rhs = (a.T @ target) / norm
    coef = None
    chol = cholesky(g, lower=True)
    if chol is not None and np.min(np.abs(np.diag(chol))) ** 2 > 1e-12:
        coef = cholesky_solve(chol, rhs, lower=True)
    if coef is None:
        vals, vecs = np.linalg.eigh(g)
        keep = vals > 1e-20 * vals[-1]
        coef = vecs[:, keep] @ ((vecs[:, keep].T @ rhs) / vals[keep])
    res = target - a @ (coef / norm)
    return float(res @ res)


def scan_u_prev(u, y, grid, filt, rows, delay, target=None, banks: dict | None = None) -> tuple[float, float]:
    """Starting value of the initial-state parameter u_prev: the best of a coarse scan (grid, LS).

    Its gradient is zero wherever every operator has been clamped before the first fitted row, so
    the search cannot start from an arbitrary value.  Returns ``(sse, u_prev)``; the target is
    ``y[rows + delay]`` unless given.  Values giving the same initial states (every operator
    clamped on the same side) are scored once: the first of them is kept, as a strict
    improvement is needed to move on.  ``banks`` (a dict, for several scans of the same ``u``, ``grid``,
    ``filt`` and ``rows``) keeps the regressors of each value: they do not depend on the delay.
    """
    h0 = 0.5 * float(np.ptp(u))
    if target is None:
        target = y[rows + delay]
    best_sse, u_prev = np.inf, float(u[0])
    seen = set()
    for q0 in u[0] + h0 * np.linspace(-2.0, 2.0, 9):
        key = initial_state(float(u[0]), grid, float(q0))[0].tobytes()
        if key in seen:
            continue
        seen.add(key)
        a = None if banks is None else banks.get(key)
        if a is None:
            a = regressors(u, grid, q0, filt, rows, ones=True)
            if banks is not None:
                banks[key] = a
        sse = lsq_sse(a, target)
        if sse < best_sse * (1 - 1e-9):
            best_sse, u_prev = sse, float(q0)
    return best_sse, u_prev


class DelayBank:
    """The grid's regressors (and a column of ones) at every row a delay scan needs.

    Attributes
    ----------
    union : numpy.ndarray of int64, shape (K,)
        The rows, ascending.
    a_all : numpy.ndarray, shape (K, n + 1)
        The regressors there (a row's values do not depend on which other rows the bank wrote), from one
        pass of the bank, made when first asked for unless given.

    Without a sensor model the bank steps only at the rows it writes and the input's turning points
    (:mod:`~piezo_ident.identify.hysteresis.bank`), so :meth:`class_block` computes every s-th row on its own
    instead of copying it out of :attr:`a_all` (then never made): the same values, without the matrix of
    every sample.
    """

    def __init__(self, union: np.ndarray, a_all: np.ndarray | None = None, source: tuple | None = None):
        self.union = union
        self._a_all = a_all
        self._source = source               # (u, grid, u_prev, filt) when a_all is made on demand

    @property
    def a_all(self) -> np.ndarray:
        if self._a_all is None:
            u, grid, u_prev, filt = self._source
            self._a_all = regressors(u, grid, u_prev, filt, self.union, ones=True)
        return self._a_all

    def class_block(self, c: int, shift: int) -> np.ndarray:
        """``a_all[c::shift]``, contiguous."""
        if self._a_all is None and self._source is not None and self._source[3].is_identity:
            u, grid, u_prev, filt = self._source
            return regressors(u, grid, u_prev, filt, np.ascontiguousarray(self.union[c::shift]), ones=True)
        return np.ascontiguousarray(self.a_all[c::shift])

    def positions(self, samples: np.ndarray) -> np.ndarray:
        """Where ``samples`` (ascending, all in :attr:`union`) are in it."""
        if self.union.size and int(self.union[-1]) - int(self.union[0]) + 1 == self.union.size:
            return samples - self.union[0]          # every row from the first on: no search needed
        return np.searchsorted(self.union, samples)

    def covers(self, samples: np.ndarray) -> bool:
        """Whether every one of ``samples`` (ascending) is a row of :attr:`union`."""
        if samples.size == 0:
            return True
        pos = np.searchsorted(self.union, samples)
        return bool(pos[-1] < self.union.size and np.array_equal(self.union[np.minimum(pos, self.union.size - 1)],
                                                                 samples))


def _not_in(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The elements of ``a`` that are not in ``b`` (both ascending, unique): ``np.setdiff1d(a, b, True)``."""
    if b.size == 0:
        return a
    pos = np.minimum(np.searchsorted(b, a), b.size - 1)
    return a[b[pos] != a]


def _block_rows(rows: np.ndarray, max_delay: int, block: range, shift: int) -> np.ndarray:
    """The rows of every delay of ``block``, and of the delay one row spacing shorter (its Gram update)."""
    end = rows + max_delay
    lo_row = int(end[0]) - block[-1]
    marks = np.zeros(int(end[-1]) - lo_row + shift + 1, dtype=bool)
    for d in block:
        marks[end - d - lo_row] = True
        if d >= shift:
            marks[end - d + shift - lo_row] = True
    return np.flatnonzero(marks) + lo_row


def _row_shift(rows: np.ndarray) -> int:
    return int(np.median(np.diff(rows))) if rows.size > 1 else 1


def _per_block(rows: np.ndarray, grid: np.ndarray, max_delay: int) -> int:
    """Delays whose regressors one pass of the bank holds (all, unless they would exceed :data:`_SCAN_VALUES`)."""
    n_delays = max_delay + 1
    end = rows + max_delay
    span = int(end[-1] - end[0] + n_delays)
    return n_delays if span * (grid.size + 1) <= _SCAN_VALUES else max(
        1, _SCAN_VALUES // (rows.size * (grid.size + 1)))


def delay_bank(u, grid, u_prev, filt, rows, max_delay) -> DelayBank | None:
    """The regressors every delay of :func:`delay_sse` needs, when one pass of the bank holds them (else None).

    Nothing is computed here: :attr:`DelayBank.a_all` makes that one pass when first asked for, and
    :meth:`DelayBank.class_block` (what :func:`delay_sse_sets` asks for) passes over one class of rows at a time
    without a sensor model.
    """
    if _per_block(rows, grid, max_delay) < max_delay + 1:
        return None
    union = _block_rows(rows, max_delay, range(0, max_delay + 1), _row_shift(rows))
    return DelayBank(union, source=(u, grid, u_prev, filt))


def delay_sse(u, grid, u_prev, filt, rows, target, max_delay, bank: DelayBank | None = None) -> np.ndarray:
    """SSE of the fit of ``target`` by ``[phi(rows + max_delay - d), 1]`` for every d = 0..max_delay.

    One pass of the play bank gives the regressors of every delay (a few passes when they would not
    fit in memory); the Gram matrix of delay d is the one of ``d - s`` (s the row spacing) plus and
    minus the few rows where the two row sets differ, so only about s of them are formed in full.
    ``bank`` (:func:`delay_bank`, e.g. of a superset of ``rows`` with the same spacing) is used when it holds
    every row needed: the values are the same, from no further pass of the bank.
    """
    return delay_sse_sets(u, grid, u_prev, filt, [(rows, target)], max_delay, bank)[0]


def delay_sse_sets(u, grid, u_prev, filt, sets, max_delay, bank: DelayBank | None = None) -> list[np.ndarray]:
    """:func:`delay_sse` of several row sets (``sets``: ``(rows, target)`` pairs), the same values to the bit.

    When ``bank`` holds every sample of a stretch and every set's rows are evenly spaced with one spacing s
    (the rows of a recording without left-out samples, and those after the wiping), the bank's rows are
    first copied class by class (every s-th row: the rows of delays d, d + s, d + 2 s, ... are then one
    contiguous block each, instead of rows s apart in a matrix of every sample), and each delay is scored on
    every set while its rows are in the cache; the arithmetic is that of :func:`_delay_sse_one`.
    """
    fast = bank is not None and _even_stretch(bank, sets, grid, max_delay)
    if not fast:
        return [_delay_sse_one(u, grid, u_prev, filt, rows, target, max_delay, bank) for rows, target in sets]
    n_delays = max_delay + 1
    shift = _row_shift(sets[0][0])
    first = int(bank.union[0])
    out = [np.empty(n_delays) for _ in sets]
    # delays d, d + s, d + 2 s, ... take their rows from one class of the bank's rows (every s-th): one class at
    # a time, copied once into a contiguous block, which then stays in the cache for all of them
    for d0 in range(min(shift, n_delays)):
        grams: list[np.ndarray | None] = [None] * len(sets)
        c = (int(sets[0][0][0]) + max_delay - d0 - first) % shift
        block = bank.class_block(c, shift)
        for d in range(d0, n_delays, shift):
            for k, (rows, target) in enumerate(sets):
                m = rows.size
                o = (int(rows[0]) + max_delay - d - first) // shift      # where the set's first row is in the block
                a = block[o: o + m]
                prev, gram = grams[k], None
                # the rows of delay d are those of d - s but one: row o added, row o + m removed (_delay_sse_one)
                if prev is not None and 2 < m // 4:
                    gram = prev + block[o: o + 1].T @ block[o: o + 1] - block[o + m: o + m + 1].T @ block[o + m: o + m + 1]
                if gram is None:
                    gram = a.T @ a
                grams[k] = gram
                out[k][d] = lsq_sse(a, target, gram)
    return out


def _even_stretch(bank: DelayBank, sets, grid, max_delay: int) -> bool:
    """Whether :func:`delay_sse_sets` can score ``sets`` from class copies of ``bank`` (see there)."""
    union = bank.union
    if union.size == 0 or int(union[-1]) - int(union[0]) + 1 != union.size:
        return False
    shift = None
    for rows, _ in sets:
        if rows.size < 2 or _per_block(rows, grid, max_delay) < max_delay + 1:
            return False
        step = np.diff(rows)
        if shift is None:
            shift = int(step[0])
        if shift < 1 or not np.all(step == shift) or (int(rows[0]) - int(sets[0][0][0])) % shift:
            return False            # (every set on the first one's lattice: one class block serves them all)
        if int(rows[0]) < int(union[0]) or int(rows[-1]) + max_delay > int(union[-1]):
            return False
    return True


def _delay_sse_one(u, grid, u_prev, filt, rows, target, max_delay, bank: DelayBank | None = None) -> np.ndarray:
    """:func:`delay_sse` of one row set, any spacing, from ``bank`` when it covers the rows, else its own passes."""
    n_delays = max_delay + 1
    end = rows + max_delay
    shift = _row_shift(rows)
    grams: dict[int, np.ndarray] = {}
    sse = np.empty(n_delays)
    per_block = _per_block(rows, grid, max_delay)
    for lo in range(0, n_delays, per_block):
        block = range(lo, min(n_delays, lo + per_block))
        union = _block_rows(rows, max_delay, block, shift)
        here_bank = bank if bank is not None and per_block == n_delays and bank.covers(union) else None
        if here_bank is None:
            here_bank = DelayBank(union, regressors(u, grid, u_prev, filt, union, ones=True))
        a_all = here_bank.a_all
        for d in block:
            idx = here_bank.positions(end - d)
            step = idx[1] - idx[0] if idx.size > 1 else 1
            if idx.size > 1 and np.all(np.diff(idx) == step):
                a = a_all[idx[0]: idx[-1] + 1: step]           # evenly spaced: a view, not a copy
            else:
                a = a_all[idx]
            gram = None
            if d - shift in grams:
                here, there = end - d, end - d + shift
                add = here_bank.positions(_not_in(here, there))
                rem = here_bank.positions(_not_in(there, here))
                if add.size + rem.size < rows.size // 4:
                    gram = grams[d - shift] + a_all[add].T @ a_all[add] - a_all[rem].T @ a_all[rem]
            if gram is None:
                gram = a.T @ a
            grams[d] = gram
            grams.pop(d - shift, None)          # each Gram matrix serves the next delay of its class only
            sse[d] = lsq_sse(a, target, gram)
    return sse


def _shortest_close(sse: np.ndarray, n_rows: int, n_params: int) -> tuple[int, float]:
    """The shortest delay whose residual is within 4 noise variances of the best, and that tolerance."""
    sigma2 = sse.min() / max(n_rows - n_params, 1)
    return int(np.flatnonzero(sse <= sse.min() + 4.0 * sigma2)[0]), 4.0 * sigma2


def scan_delay(u, y, grid, filt, rows, max_delay, delay="auto", wiped: int | None = None, banks: dict | None = None):
    """The delay and the starting u_prev: returns ``(delay, u_prev, delay_range)``.

    ``delay_range`` is ``(lo, hi)``, the delays within :data:`DELAY_AMBIGUITY_RTOL` of the best
    residual (None for a given delay).  The delays are scored with the u_prev scanned at delay 0,
    not with an arbitrary guess: the start-up mismatch a wrong initial state leaves is what the
    delay would otherwise be chosen to absorb (an exact, noise-free PI recording starting off its
    loop came out 19 samples late).  u_prev is then scanned again at the chosen delay.

    ``wiped`` (a row index, see :mod:`~piezo_ident.identify.hysteresis.memory`) is where the input
    has wiped the memory of every grid operator: from there on the regressors do not depend on the
    initial state at all.  A recording that starts with a memory no u_prev represents (the previous
    file of a plan: steps and a multisine) leaves a mismatch before it that the delay absorbs (69
    samples instead of 0 on such a plan's sweep), so the delays are then also scored on the rows
    from ``wiped`` on alone, and when those contradict the choice made on every row (its residual
    there more than :data:`DELAY_AMBIGUITY_RTOL` and 4 noise variances above their best; on that plan's
    sweep it was 55 000 noise variances, 14 times the residual) their choice is taken.  When they do
    not, every row decides, as they determine the delay best (a sine that starts from the centred state;
    a weak coupling path, whose residual hardly depends on the delay).

    ``banks`` (a dict) receives the grid's regressors (with a column of ones) at ``rows`` of each u_prev
    scanned, by :func:`~piezo_ident.identify.hysteresis.bank.initial_state` (see :func:`scan_u_prev`).
    """
    banks = {} if banks is None else banks
    if delay != "auto":
        d = int(delay)
        return d, scan_u_prev(u, y, grid, filt, rows, d, banks=banks)[1], None
    u_prev = scan_u_prev(u, y, grid, filt, rows, 0, banks=banks)[1]
    # Every candidate is scored on the SAME output samples (the regressors move, not the target):
    # shifting the target instead compares residuals over different noise samples, whose spread
    # (about sqrt(2 / rows) of the residual) then decides the delay.
    bank = delay_bank(u, grid, u_prev, filt, rows, max_delay)
    n_params = grid.size + 1
    after = rows[rows >= wiped] if wiped is not None else rows[:0]
    score_after = after.size >= 4 * n_params and after.size < rows.size
    # the rows after the wiping are rows of the whole scan's bank (the same regressors): both sets in one scan
    sets = [(rows, y[rows + max_delay])] + ([(after, y[after + max_delay])] if score_after else [])
    sses = delay_sse_sets(u, grid, u_prev, filt, sets, max_delay, bank)
    sse = sses[0]
    # the shortest delay whose residual is within 4 noise variances of the best: where the data
    # hardly tell delays apart (slow input, low signal-to-noise), do not chase the noise
    d, _ = _shortest_close(sse, rows.size, n_params)
    if score_after:
        sse_after = sses[1]
        d_after, tol = _shortest_close(sse_after, after.size, n_params)
        if sse_after[d] > max(sse_after.min() + tol, (1.0 + DELAY_AMBIGUITY_RTOL) * sse_after.min()):
            d, sse = d_after, sse_after
    close = np.flatnonzero(sse <= (1.0 + DELAY_AMBIGUITY_RTOL) * sse.min())
    delay_range = (int(close[0]), int(close[-1]))
    return d, (u_prev if d == 0 else scan_u_prev(u, y, grid, filt, rows, d, banks=banks)[1]), delay_range


def warn_delay_range(u: np.ndarray, ts: float, delay: int, delay_range: tuple[int, int]) -> None:
    """Warn when delays that fit about equally well differ enough to matter for the compensator.

    A delay the compensator does not invert, wrong by dd samples, leaves a tracking error of about
    2 pi f dd T of the amplitude at the input frequency f; warned when that exceeds 1 %.
    """
    lo, hi = delay_range
    f_in = reversals(u, 0.05 * float(np.ptp(u))) / (2.0 * u.size * ts)
    share = 2.0 * np.pi * f_in * (hi - lo) * ts
    if hi - lo < 2 or share < 0.01:
        return
    warnings.warn(f"the delay is poorly determined: every delay from {lo} to {hi} samples "
                  f"({lo * ts * 1e3:.3g}-{hi * ts * 1e3:.3g} ms) leaves a residual within "
                  f"{100 * DELAY_AMBIGUITY_RTOL:g} % of the best, as a delay widens the loop like hysteresis "
                  f"does at one frequency; {delay} was chosen, and a compensator off by that range would "
                  f"miss by up to {100 * share:.2g} % of the amplitude at {f_in:.3g} Hz: give --delay N if "
                  f"the sensor's delay is known (from a step recording or its data sheet), or record "
                  f"several frequencies", PiezoIdentWarning, stacklevel=3)


def best_u_prev(u, y, first, filt, model: PIModel, max_rows: int, keep: np.ndarray | None = None) -> float:
    """1-D search of the initial-state parameter with everything else fixed (for held-out data; rows in ``keep``)."""
    from scipy.optimize import minimize_scalar

    d = model.delay_samples
    rows = sample_rows(u.size, first, d, max_rows, keep)
    target = y[rows + d]

    def sse(q0):
        res = regressors(u, model.radii, q0, filt, rows) @ model.weights + model.offset - target
        return float(res @ res)

    span = float(np.ptp(u))
    r_max = float(model.radii.max())
    lo, hi = u[0] - r_max - 1e-9 * span, u[0] + r_max + 1e-9 * span
    grid = np.linspace(lo, hi, 21)
    best = grid[int(np.argmin([sse(g) for g in grid]))]
    step = (hi - lo) / 20
    res = minimize_scalar(sse, bounds=(max(lo, best - step), min(hi, best + step)), method="bounded",
                          options={"xatol": 1e-6 * max(span, 1e-12)})
    return float(res.x) if res.fun <= sse(best) else float(best)
