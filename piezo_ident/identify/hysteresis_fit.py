"""Identification of a Prandtl-Ishlinskii model from a recording (paper eq. 2).

The fit, :class:`PIFit`, has three nested parts:

* **weights and offset** by constrained least squares (cvxpy + OSQP): the
  model is linear in them, and the analytic inverse of eq. 4-5 needs
  ``w_1 >= eps`` and every partial sum ``S_k = sum_{j<=k} w_j >= eps``;
  optionally ``w_i >= 0`` for ``i >= 2`` (monotone loops);
* **radii** by variable projection: an outer nonlinear least-squares search
  (scipy ``least_squares``, trust-region reflective) over the radius gaps
  (``r_1 = 0``, ``r_{k+1} - r_k >= delta``, the top radius kept a little
  inside the input's half span) with the weights solved exactly inside
  (unconstrained least squares during the search, Kaufman's Jacobian, the
  play-operator derivatives tracked by the compiled kernel).  The radius
  problem has local minima, so it starts from the uniform grid over the
  input range and from two data-driven grids (forward selection on a fine
  grid; equal-weight quantiles of a non-negative fine-grid fit), keeps the
  best, and then tries "swap" moves (the least useful operator moved to the
  best place on a fine grid).  The final weights always come from the
  constrained problem;
* **nuisances**: the input-to-output delay (scanned with a fine operator
  grid; the shortest delay within four noise variances of the best residual
  wins) and the operator states at the first sample, from the one-parameter
  family ``z0_i = clip(u_prev, u_0 - r_i, u_0 + r_i)`` (the states after a
  monotone move from ``u_prev`` to ``u_0``; ``u_prev = u_0`` is the centred
  state), estimated with the radii; ``start_s`` in addition excludes a
  start-up transient (e.g. a settling sensor) from the fit.

Long records: the radii search runs on at most ``search_samples`` samples
(at least two input cycles) and ``search_rows`` evenly spaced rows of them;
the final weights use up to ``final_rows`` rows of the whole record, and the
metrics every sample.

When the linear dynamics D(s) of the axis are known they are accounted for:
the play regressors are passed through the sampled sensor model
``Dynamics.sensor_tf`` (initial condition at rest) before the weights are
fitted, which is still linear in the weights.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace

import numpy as np
from numba import njit, prange

from piezo_ident.errors import FitError, InputError, ModelError, NotFittedError, PiezoIdentWarning
from piezo_ident.models.hysteresis import PIModel, delayed

AUTO_OPERATOR_CANDIDATES = (2, 3, 4, 6, 8, 10, 12, 15, 20)
#: ``delay="auto"`` warns when delays more than 2 samples apart all leave a residual within this
#: relative margin of the best one (the real Model_Vi_Do.dat: 1 to 6 samples within 1 %).
DELAY_AMBIGUITY_RTOL = 0.01


# --------------------------------------------------------------------------- compiled kernel

@njit(cache=True, nogil=True)
def _fit_one(u, r, p0, dr0, dq0, fb, fa, zi_unit, rows, phi, d_r, d_q, i):
    """One operator of :func:`_fit_bank` (operator-major: its filter states stay in registers)."""
    m = fa.shape[0] - 1
    s, sr, sq = p0, dr0, dq0
    # filter states, at rest at the values before the first sample (orders up to 3 in scalars)
    zp0 = zi_unit[0] * s if m > 0 else 0.0
    zr0 = zi_unit[0] * sr if m > 0 else 0.0
    zq0 = zi_unit[0] * sq if m > 0 else 0.0
    zp1 = zi_unit[1] * s if m > 1 else 0.0
    zr1 = zi_unit[1] * sr if m > 1 else 0.0
    zq1 = zi_unit[1] * sq if m > 1 else 0.0
    zp2 = zi_unit[2] * s if m > 2 else 0.0
    zr2 = zi_unit[2] * sr if m > 2 else 0.0
    zq2 = zi_unit[2] * sq if m > 2 else 0.0
    b0 = fb[0]
    b1 = fb[1] if m > 0 else 0.0
    b2 = fb[2] if m > 1 else 0.0
    b3 = fb[3] if m > 2 else 0.0
    a1 = fa[1] if m > 0 else 0.0
    a2 = fa[2] if m > 1 else 0.0
    a3 = fa[3] if m > 2 else 0.0
    nxt = 0
    n_rows = rows.shape[0]
    for k in range(u.shape[0]):
        if nxt >= n_rows:
            break
        uk = u[k]
        lo = uk - r
        hi = uk + r
        if s < lo:
            s = lo
            sr = -1.0
            sq = 0.0
        elif s > hi:
            s = hi
            sr = 1.0
            sq = 0.0
        if m == 0:
            yp, yr, yq = s, sr, sq
        else:
            yp = b0 * s + zp0
            yr = b0 * sr + zr0
            yq = b0 * sq + zq0
            zp0 = b1 * s + zp1 - a1 * yp
            zr0 = b1 * sr + zr1 - a1 * yr
            zq0 = b1 * sq + zq1 - a1 * yq
            zp1 = b2 * s + zp2 - a2 * yp
            zr1 = b2 * sr + zr2 - a2 * yr
            zq1 = b2 * sq + zq2 - a2 * yq
            zp2 = b3 * s - a3 * yp
            zr2 = b3 * sr - a3 * yr
            zq2 = b3 * sq - a3 * yq
            # states decaying towards 0 (d_q after the first clamp) would become subnormal
            # numbers, which are about 100x slower: flush them to zero
            if abs(zq0) < 1e-150:
                zq0 = 0.0
            if abs(zq1) < 1e-150:
                zq1 = 0.0
            if abs(zq2) < 1e-150:
                zq2 = 0.0
            if abs(zp0) < 1e-150:
                zp0 = 0.0
            if abs(zp1) < 1e-150:
                zp1 = 0.0
            if abs(zp2) < 1e-150:
                zp2 = 0.0
        if rows[nxt] == k:
            phi[nxt, i] = yp
            d_r[nxt, i] = yr
            d_q[nxt, i] = yq
            nxt += 1


@njit(cache=True, nogil=True, parallel=True)
def _fit_bank(u, radii, p0, dr0, dq0, fb, fa, zi_unit, rows, phi, d_r, d_q):
    """Play bank with derivatives, optionally filtered by an IIR (order <= 3), sampled at ``rows``.

    For operator i the state p_i, its derivative wrt r_i (``d_r``) and wrt the
    initial-state parameter u_prev (``d_q``) are tracked.  When ``fa`` has more
    than one coefficient, the three signals pass through the filter ``fb/fa``
    (direct form II transposed, ``fb`` and ``fa`` of equal length, started at
    rest at the values before the first sample).  Only the rows listed
    (ascending) in ``rows`` are written.
    """
    for i in prange(radii.shape[0]):
        _fit_one(u, radii[i], p0[i], dr0[i], dq0[i], fb, fa, zi_unit, rows, phi, d_r, d_q, i)


# --------------------------------------------------------------------------- results

@dataclass(frozen=True)
class FitMetrics:
    """Errors of a hysteresis model against a measured output.

    All errors are ``measured - model`` over the evaluated samples, in the
    output unit (µm) and in % of the measured output range; the ``line_*``
    entries are the same for the best straight line ``a u + b`` (same delay),
    the uncompensated reference.
    """

    rms_error_um: float
    max_error_um: float
    rms_error_pct: float
    max_error_pct: float
    line_rms_error_um: float
    line_max_error_um: float
    line_rms_error_pct: float
    line_max_error_pct: float
    output_range_um: float
    n_samples: int
    first_sample: int
    dynamics_accounted: bool

    def to_dict(self) -> dict:
        return {k: (bool(v) if isinstance(v, (bool, np.bool_)) else
                    int(v) if isinstance(v, (int, np.integer)) else float(v))
                for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class HysteresisFit:
    """The result of :meth:`PIFit.fit`: model, metrics and how they were obtained.

    Attributes
    ----------
    model : PIModel
        The fitted model (radii in V, weights in µm/V, offset in µm, initial
        state, delay).
    metrics : FitMetrics
        Errors on the fitted recording (all samples after the start-up).
    sample_time_s : float
        Sample time of the fitted recording.
    dynamics_accounted : bool
        Whether the play regressors were passed through D(s).
    initial_state_method : str
        ``'estimated'``, or ``'estimated, start-up before S s excluded'``.
    operator_table : list of dict
        With ``n_operators='auto'``: the candidates and their held-out errors.
    settings : dict
        The fitter's settings, for the record.
    solver : dict
        What the constrained least-squares solve reported.
    """

    model: PIModel
    metrics: FitMetrics
    sample_time_s: float
    dynamics_accounted: bool
    initial_state_method: str
    operator_table: list = field(default_factory=list)
    settings: dict = field(default_factory=dict)
    solver: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- helpers

def _sensor_filter(dynamics, sample_time_s: float):
    """``(b, a, zi_unit)`` of the sampled D, or an identity filter when ``dynamics`` is None."""
    if dynamics is None:
        return np.array([1.0]), np.array([1.0]), np.zeros(1)
    from scipy.signal import lfilter_zi

    b, a = dynamics.sensor_tf(sample_time_s)
    m = max(b.size, a.size)
    if m > 4:
        raise ModelError(f"D(s) of order {m - 1} is not supported by the fit (at most 3 poles)")
    b = np.concatenate([b, np.zeros(m - b.size)])
    a = np.concatenate([a, np.zeros(m - a.size)])
    return b, a, np.ascontiguousarray(lfilter_zi(b, a), dtype=np.float64)


def _initial_state(u0: float, radii: np.ndarray, u_prev: float):
    """States after a monotone move from ``u_prev`` to ``u0`` and their derivatives (wrt r_i, u_prev)."""
    lo, hi = u0 - radii, u0 + radii
    z0 = np.clip(u_prev, lo, hi)
    dr = np.where(u_prev < lo, -1.0, np.where(u_prev > hi, 1.0, 0.0))
    dq = np.where((u_prev >= lo) & (u_prev <= hi) & (radii > 0), 1.0, 0.0)
    return z0, dr, dq


def _filter_output(h: np.ndarray, rest: float, filt) -> np.ndarray:
    """The hysteresis output ``h`` seen through the sensor filter (at rest at ``rest`` before the start)."""
    b, a, zi = filt
    if a.size == 1:
        return h
    from scipy.signal import lfilter

    return lfilter(b, a, h, zi=zi * rest)[0]


def _reversals(u: np.ndarray, threshold: float) -> int:
    """Number of direction changes of ``u`` larger than ``threshold`` (a noise-proof turning-point count)."""
    return len(_turning_points(u, threshold))


def _line_fit(u: np.ndarray, y: np.ndarray):
    a = np.column_stack([u, np.ones_like(u)])
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return y - a @ coef, coef


def model_output(model: PIModel, u_v, sample_time_s: float | None = None, dynamics=None) -> np.ndarray:
    """Predicted measured output: the PI model, then D(s) when given (at rest before the first sample).

    Parameters
    ----------
    model : PIModel
    u_v : array_like, shape (N,)
        Input voltage in V.
    sample_time_s : float, optional
        Needed with ``dynamics``.
    dynamics : Dynamics, optional

    Returns
    -------
    numpy.ndarray, shape (N,)
        Output in µm.
    """
    h = model.output(u_v)
    if dynamics is None:
        return h
    rest = model.offset + float(model.weights @ model.initial_state)
    return _filter_output(h, rest, _sensor_filter(dynamics, float(sample_time_s)))


def _metrics(u: np.ndarray, y: np.ndarray, pred: np.ndarray, first: int, delay: int,
             dynamics_accounted: bool) -> FitMetrics:
    first = int(max(first, delay, 0))
    ys, ps = y[first:], pred[first:]
    if ys.size < 2:
        raise InputError("too few samples remain after the start-up to evaluate the model")
    rng = float(np.ptp(ys))
    if rng <= 0:
        raise FitError("the measured output does not vary, so there is nothing to compare the model with")
    err = ys - ps
    line_err, _ = _line_fit(delayed(u, delay)[first:], ys)
    pct = 100.0 / rng
    return FitMetrics(
        rms_error_um=float(np.sqrt(np.mean(err ** 2))), max_error_um=float(np.max(np.abs(err))),
        rms_error_pct=float(np.sqrt(np.mean(err ** 2)) * pct), max_error_pct=float(np.max(np.abs(err)) * pct),
        line_rms_error_um=float(np.sqrt(np.mean(line_err ** 2))), line_max_error_um=float(np.max(np.abs(line_err))),
        line_rms_error_pct=float(np.sqrt(np.mean(line_err ** 2)) * pct),
        line_max_error_pct=float(np.max(np.abs(line_err)) * pct),
        output_range_um=rng, n_samples=int(ys.size), first_sample=first, dynamics_accounted=bool(dynamics_accounted),
    )


def _warn_start_up(u: np.ndarray, err: np.ndarray, first: int, ts: float) -> None:
    """Warn when the first 5 % of the record hold errors far above the rest: a start-up transient.

    The real recording Model_Vi_Do.dat starts with the sensor still settling: 6.2 µm of error in
    its first samples against at most 0.9 µm after them, which then is the "max error" reported.
    The start suggested is the input's first turning point after the transient (the transient's
    tail shows once its worst samples are dropped and the initial state refitted).
    """
    e = np.abs(err[first:])
    head = max(16, e.size // 20)
    if e.size < 4 * head:
        return
    rest = float(np.max(e[head:]))
    bad = np.flatnonzero(e[:head] > 2.0 * rest)
    if not bad.size:
        return
    last = int(bad[-1])
    turns = [k for k in _turning_points(u[first:], 0.05 * float(np.ptp(u[first:]))) if k > last]
    suggest = (first + (turns[0] if turns else 2 * last + 1) + 1) * ts
    warnings.warn(f"the largest errors are in the first {(first + last + 1) * ts:.3g} s (up to "
                  f"{float(np.max(e[:head])):.3g} against at most {rest:.3g} after): a start-up transient the model "
                  f"cannot follow, which then dominates the max error and biases the fit; exclude it with "
                  f"--start {suggest:.2g} (start_s)", PiezoIdentWarning, stacklevel=3)


def _check_data(u, y, sample_time_s):
    u = np.asarray(u, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    if u.shape != y.shape:
        raise InputError(f"the input has {u.size} samples but the output has {y.size}")
    if u.size < 16:
        raise InputError(f"the recording has only {u.size} samples; a hysteresis fit needs at least 16")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise InputError("the input or the output contains NaN or infinite values")
    if not (sample_time_s is not None and np.isfinite(sample_time_s) and sample_time_s > 0):
        raise InputError(f"the sample time must be a positive number of seconds, not {sample_time_s!r}")
    return u, y, float(sample_time_s)


# --------------------------------------------------------------------------- the fitter

class PIFit:
    """Fit a Prandtl-Ishlinskii model (radii, weights, offset, initial state, delay) to a recording.

    Parameters
    ----------
    n_operators : int or 'auto'
        Number of play operators (the first is the linear term, ``r_1 = 0``).
        ``'auto'`` chooses among :data:`AUTO_OPERATOR_CANDIDATES` by the error
        on held-out parts of the recording (see :attr:`operator_table_`).
    delay : 'auto' or int
        Input-to-output delay in samples; ``'auto'`` scans ``0 .. max_delay_s``.
    start_s : float, optional
        Exclude the samples before this time (s from the first sample) from the
        fit and its metrics (a start-up transient the model cannot explain);
        the operator states at the first sample are still estimated.
    monotone : bool
        Also require ``w_i >= 0`` for ``i >= 2`` (loops with monotone branches).
    invertible : bool
        Require ``w_1 >= eps`` and every partial sum ``S_k >= eps`` (eq. 4-5 need
        them). ``False`` for coupling paths, whose model is never inverted.
    dynamics : Dynamics, optional
        The axis dynamics D(s); when given, the play regressors pass through it.
    voltage_limits_v : (float, float)
        The stated input range, for the coverage warning.
    max_delay_s : float
        Longest delay tried by ``delay='auto'`` (at least 10 samples are tried).
    min_slope_fraction : float
        ``eps`` as a fraction of the slope of the best straight line.
    search_rows, final_rows : int
        Rows (subsampled evenly) used by the radii search and by the final
        constrained solve; metrics always use every sample.
    search_samples : int
        The radii search runs on the first ``search_samples`` samples after the
        start (extended to two full input cycles when the record has them); the
        delay and the weights are then solved on the whole record.
    max_iterations : int
        Evaluations of the radii search.
    swap_passes : int
        At most this many times, the least useful operator is moved to the best
        place on a fine grid and the search re-run (escapes local minima).
    """

    def __init__(self, n_operators: int | str = 15, delay: int | str = "auto", start_s: float | None = None,
                 monotone: bool = False, invertible: bool = True, dynamics=None,
                 voltage_limits_v: tuple[float, float] = (-10.0, 10.0), max_delay_s: float = 0.02,
                 min_slope_fraction: float = 1e-3, search_rows: int = 5_000, final_rows: int = 200_000,
                 search_samples: int = 100_000, max_iterations: int = 60, swap_passes: int = 2):
        self.n_operators = n_operators
        self.delay = delay
        self.start_s = start_s
        self.monotone = monotone
        self.invertible = invertible
        self.dynamics = dynamics
        self.voltage_limits_v = voltage_limits_v
        self.max_delay_s = max_delay_s
        self.min_slope_fraction = min_slope_fraction
        self.search_rows = search_rows
        self.final_rows = final_rows
        self.search_samples = search_samples
        self.swap_passes = swap_passes
        self.max_iterations = max_iterations

    # ----------------------------------------------------------------- public

    def fit(self, u_v, y_um, sample_time_s: float) -> "PIFit":
        """Identify the model from one recording.

        Parameters
        ----------
        u_v : array_like, shape (N,)
            Applied input voltage in V.
        y_um : array_like, shape (N,)
            Measured output in µm.
        sample_time_s : float
            Sample time in s.

        Returns
        -------
        PIFit
            ``self``, with ``model_``, ``metrics_``, ``result_``, ``delay_samples_``,
            ``operator_table_`` set.

        Raises
        ------
        InputError
            Inconsistent arrays, or an input that is not persistently exciting.
        FitError
            The constrained least-squares problem could not be solved.

        Warns
        -----
        PiezoIdentWarning
            Input amplitude below half the stated range, less than one full
            period, clipped output.

        References
        ----------
        Paper eq. 2 (model), eq. 4-5 (the conditions that keep it invertible).
        """
        u, y_meas, ts = _check_data(u_v, y_um, sample_time_s)
        self._validate_settings()
        first = self._first_sample(u.size, ts)
        self._check_excitation(u[first:], y_meas[first:])
        filt = _sensor_filter(self.dynamics, ts)
        max_delay = self._max_delay(u.size - first, ts)
        # A falling characteristic is fitted as the rising one of -y (the constraints of eq. 4-5 are
        # written for it) and negated at the end; every step of the fit is odd in y.
        falling = self.invertible and float(_line_fit(u[first:], y_meas[first:])[1][0]) < 0
        y = -y_meas if falling else y_meas

        table: list[dict] = []
        if self.n_operators == "auto":
            n, table = self._choose_n(u, y, first, filt, max_delay)
        else:
            n = int(self.n_operators)
        self.delay_range_ = None
        radii, u_prev, delay = self._search(u, y, first, filt, n, max_delay)
        if self.delay == "auto" and self.invertible and self.delay_range_ is not None:
            self._warn_delay_range(u[first:], ts, delay)
        model, solver = self._final_weights(u, y, first, filt, radii, u_prev, delay)
        if falling:
            model = model.negated()
        pred = model_output(model, u, ts, self.dynamics)
        metrics = _metrics(u, y_meas, pred, first, delay, self.dynamics is not None)
        _warn_start_up(u, y_meas - pred, metrics.first_sample, ts)
        self.model_ = model
        self.metrics_ = metrics
        self.delay_samples_ = delay
        self.operator_table_ = table
        self.sample_time_s_ = ts
        self.result_ = HysteresisFit(
            model=model, metrics=metrics, sample_time_s=ts, dynamics_accounted=self.dynamics is not None,
            initial_state_method=("estimated" if self.start_s is None
                                  else f"estimated, start-up before {self.start_s:g} s excluded"),
            operator_table=table, settings=self.get_params(), solver=solver)
        return self

    def evaluate(self, u_v, y_um, sample_time_s: float | None = None, start_s: float | None = None) -> FitMetrics:
        """Errors of the fitted model on another recording (held-out validation).

        The operator states at the first sample of that recording are estimated
        the same way as in :meth:`fit` (weights, radii and delay stay fixed);
        ``start_s`` excludes its start-up from the metrics.

        Parameters
        ----------
        u_v, y_um : array_like, shape (N,)
            Input in V and measured output in µm.
        sample_time_s : float, optional
            Its sample time (default: the fitted recording's); used by D(s).
        start_s : float, optional
            Exclude the samples before this time.

        Returns
        -------
        FitMetrics
        """
        model = self._fitted()
        ts = self.sample_time_s_ if sample_time_s is None else sample_time_s
        u, y, ts = _check_data(u_v, y_um, ts)
        first = 0 if start_s is None else min(int(round(start_s / ts)), u.size - 2)
        filt = _sensor_filter(self.dynamics, ts)
        u_prev = self._best_u_prev(u, y, first, filt, model)
        z0, _, _ = _initial_state(float(u[0]), model.radii, u_prev)
        m = replace(model, initial_state=z0)
        pred = model_output(m, u, ts, self.dynamics)
        return _metrics(u, y, pred, first, m.delay_samples, self.dynamics is not None)

    def score(self, u_v, y_um, sample_time_s: float | None = None) -> float:
        """Coefficient of determination R² of the model on a recording (1 is perfect)."""
        met = self.evaluate(u_v, y_um, sample_time_s)
        y = np.asarray(y_um, dtype=float)[met.first_sample:]
        return float(1.0 - met.rms_error_um ** 2 / np.var(y))

    def get_params(self) -> dict:
        """The settings, as plain JSON values."""
        return {
            "n_operators": self.n_operators, "delay": self.delay, "start_s": self.start_s,
            "monotone": bool(self.monotone), "invertible": bool(self.invertible),
            "dynamics": self.dynamics is not None,
            "voltage_limits_v": [float(v) for v in self.voltage_limits_v],
            "max_delay_s": float(self.max_delay_s), "min_slope_fraction": float(self.min_slope_fraction),
        }

    # ----------------------------------------------------------------- checks

    def _fitted(self) -> PIModel:
        if not hasattr(self, "model_"):
            raise NotFittedError("this PIFit has not been fitted yet; call fit(u, y, sample_time_s) first")
        return self.model_

    def _validate_settings(self) -> None:
        n = self.n_operators
        if not (n == "auto" or (isinstance(n, (int, np.integer)) and not isinstance(n, bool) and 1 <= n <= 100)):
            raise InputError(f"the number of operators must be an integer from 1 to 100 or 'auto', not {n!r}")
        d = self.delay
        if not (d == "auto" or (isinstance(d, (int, np.integer)) and not isinstance(d, bool) and d >= 0)):
            raise InputError(f"the delay must be 'auto' or a number of samples >= 0, not {d!r}")
        if self.start_s is not None and not (np.isfinite(self.start_s) and self.start_s >= 0):
            raise InputError(f"the start time must be >= 0 s, not {self.start_s!r}")
        lo, hi = (float(v) for v in self.voltage_limits_v)
        if not hi > lo:
            raise InputError(f"the voltage limits must be (low, high) with low < high, not {self.voltage_limits_v!r}")

    def _first_sample(self, n_samples: int, ts: float) -> int:
        if self.start_s is None:
            return 0
        first = int(round(self.start_s / ts))
        if first >= n_samples - 16:
            raise InputError(f"--start {self.start_s:g} s leaves fewer than 16 samples of the "
                             f"{n_samples * ts:g} s recording")
        return first

    def _max_delay(self, n_samples: int, ts: float) -> int:
        if self.delay != "auto":
            if int(self.delay) >= n_samples // 2:
                raise InputError(f"a delay of {self.delay} samples is longer than half the recording")
            return int(self.delay)
        return int(min(max(10, round(self.max_delay_s / ts)), n_samples // 10))

    def _check_excitation(self, u: np.ndarray, y: np.ndarray) -> None:
        span = float(np.ptp(u))
        scale = max(float(np.max(np.abs(u))), 1e-12)
        if span <= 1e-9 * scale or span == 0.0:
            raise InputError(f"the input stays at {u[0]:.6g} V, so it is not persistently exciting: "
                             "record a periodic sweep (e.g. a 0.1 Hz sine) over the working range")
        if np.ptp(y) == 0.0:
            raise InputError("the measured output never changes, so there is no hysteresis to identify")
        n_rev = _reversals(u, 0.05 * span)
        if n_rev == 0:
            raise InputError("the input never changes direction (by more than 5 % of its span), so it is not "
                             "persistently exciting for a hysteresis model: record at least one full "
                             "up-and-down sweep")
        if n_rev < 2:
            warnings.warn(f"the input changes direction only {n_rev} time(s): less than one full period, "
                          "so part of the hysteresis loop is not seen", PiezoIdentWarning, stacklevel=3)
        if self.invertible:
            slope = float(_line_fit(u, y)[1][0])
            if slope == 0:
                raise InputError("the output does not follow the input (best straight-line slope 0), so there "
                                 "is no invertible hysteresis model to fit: check the input and output columns")
            if slope < 0:
                warnings.warn(f"the output falls as the input rises (best straight-line slope {slope:.3g} per V): "
                              "fitted as a falling characteristic (w_1 < 0 and every partial sum < 0), whose "
                              "inverse falls too; the compensator expects references in the same signed "
                              "output coordinate as the recording", PiezoIdentWarning, stacklevel=3)
        lo, hi = (float(v) for v in self.voltage_limits_v)
        if span < 0.5 * (hi - lo):
            warnings.warn(f"the input covers {span:.3g} V, less than half of the stated range "
                          f"[{lo:g}, {hi:g}] V; the model is only valid inside [{u.min():.3g}, {u.max():.3g}] V",
                          PiezoIdentWarning, stacklevel=3)
        for name, ext in (("maximum", float(np.max(y))), ("minimum", float(np.min(y)))):
            at = np.flatnonzero(y == ext)
            if at.size >= 10 and np.ptp(u[at]) > 0.05 * span:
                warnings.warn(f"the output sits at its {name} {ext:.6g} for {at.size} samples while the input "
                              f"moves by {np.ptp(u[at]):.3g} V: it looks clipped (sensor or amplifier at its "
                              "limit); those samples bias the fit", PiezoIdentWarning, stacklevel=3)

    # ----------------------------------------------------------------- the numerical core

    def _rows(self, n_samples: int, first: int, max_delay: int, max_rows: int,
              mask: np.ndarray | None = None) -> np.ndarray:
        rows = np.arange(first, n_samples - max_delay)
        if mask is not None:
            rows = rows[mask[rows]]
        step = max(1, int(np.ceil(rows.size / max_rows)))
        return np.ascontiguousarray(rows[::step], dtype=np.int64)

    def _regressors(self, u, radii, u_prev, filt, rows):
        z0, dr0, dq0 = _initial_state(float(u[0]), radii, u_prev)
        n = radii.size
        phi = np.empty((rows.size, n))
        d_r = np.empty((rows.size, n))
        d_q = np.empty((rows.size, n))
        b, a, zi = filt
        _fit_bank(u, radii, z0, dr0, dq0, b, a, zi, rows, phi, d_r, d_q)
        return phi, d_r, d_q

    def _initial_radii(self, u: np.ndarray, n: int) -> np.ndarray:
        half_span = 0.5 * float(np.ptp(u))
        return np.arange(n) * half_span / n

    def _scan_delay(self, u, y, radii, filt, rows, max_delay) -> tuple[int, float]:
        """The delay and the starting u_prev: returns ``(delay, u_prev)``.

        The delays are scored with the u_prev scanned at delay 0, not with an arbitrary guess: the
        start-up mismatch a wrong initial state leaves is what the delay would otherwise be chosen to
        absorb (an exact, noise-free PI recording starting off its loop came out 19 samples late).
        u_prev is then scanned again at the chosen delay.
        """
        if self.delay != "auto":
            d = int(self.delay)
            return d, self._scan_u_prev(u, y, radii, filt, rows, d)[1]
        u_prev = self._scan_u_prev(u, y, radii, filt, rows, 0)[1]
        # Every candidate is scored on the SAME output samples (the regressors move, not the target):
        # shifting the target instead compares residuals over different noise samples, whose spread
        # (about sqrt(2 / rows) of the residual) then decides the delay.
        target_rows = rows + max_delay
        t = y[target_rows]
        ones = np.ones(rows.size)
        sse = np.array([_projection_sse(np.column_stack([self._regressors(u, radii, u_prev, filt,
                                                                          target_rows - d)[0], ones]), t)
                        for d in range(max_delay + 1)])
        n_params = radii.size + 1
        # the shortest delay whose residual is within 4 noise variances of the best: where the data
        # hardly tell delays apart (slow input, low signal-to-noise), do not chase the noise
        sigma2 = sse.min() / max(rows.size - n_params, 1)
        d = int(np.flatnonzero(sse <= sse.min() + 4.0 * sigma2)[0])
        close = np.flatnonzero(sse <= (1.0 + DELAY_AMBIGUITY_RTOL) * sse.min())
        self.delay_range_ = (int(close[0]), int(close[-1]))
        return d, (u_prev if d == 0 else self._scan_u_prev(u, y, radii, filt, rows, d)[1])

    def _warn_delay_range(self, u: np.ndarray, ts: float, delay: int) -> None:
        """Warn when delays that fit about equally well differ enough to matter for the compensator.

        A delay the compensator does not invert, wrong by dd samples, leaves a tracking error of about
        2 pi f dd T of the amplitude at the input frequency f; warned when that exceeds 1 %.
        """
        lo, hi = self.delay_range_
        f_in = _reversals(u, 0.05 * float(np.ptp(u))) / (2.0 * u.size * ts)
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

    def _scan_u_prev(self, u, y, grid, filt, rows, delay, target=None) -> tuple[float, float]:
        """Starting value of the initial-state parameter u_prev: the best of a coarse scan (grid, LS).

        Its gradient is zero wherever every operator has been clamped before the first fitted row, so
        the search cannot start from an arbitrary value.  Returns ``(sse, u_prev)``; the target is
        ``y[rows + delay]`` unless given.
        """
        h0 = 0.5 * float(np.ptp(u))
        if target is None:
            target = y[rows + delay]
        best_sse, u_prev = np.inf, float(u[0])
        for q0 in u[0] + h0 * np.linspace(-2.0, 2.0, 9):
            phi, _, _ = self._regressors(u, grid, q0, filt, rows)
            sse = _projection_sse(np.column_stack([phi, np.ones(rows.size)]), target)
            if sse < best_sse * (1 - 1e-9):
                best_sse, u_prev = sse, float(q0)
        return best_sse, u_prev

    def _search(self, u, y, first, filt, n, max_delay, mask=None, scans: dict | None = None):
        """Variable projection over the radius gaps (and u_prev): returns radii, u_prev, delay.

        ``scans`` (optional, for several calls on the same data, filter and mask) keeps the delay and
        the starting u_prev found with each scanning grid: they depend on nothing else, and candidates
        up to n = 10 share one grid.
        """
        from scipy.linalg import cho_factor, cho_solve
        from scipy.optimize import least_squares

        end = self._search_end(u, first)
        rows = self._rows(end, first, max_delay, self.search_rows, mask)
        radii = self._initial_radii(u, n)
        u_prev = float(u[0])
        h0 = 0.5 * float(np.ptp(u))
        r_max = h0 * (1.0 - 0.5 / max(n, 10))
        # the delay is scanned with a fine uniform grid of operators, flexible enough to fit any loop
        # of the data, so that wrong starting radii do not pass for a delay
        grid = np.linspace(0.0, r_max, max(4 * n, 40))
        if n == 1:
            return radii, u_prev, self._scan_delay(u, y, grid, filt, rows, max_delay)[0]
        key = (grid.tobytes(), rows.tobytes())
        if scans is None or key not in scans:
            scan = self._scan_delay(u, y, grid, filt, rows, max_delay)
            if scans is not None:
                scans[key] = scan
        else:
            scan = scans[key]
        delay, u_prev = scan
        target = y[rows + delay]
        # Parameters: the gaps g_j = r_{j+1} - r_j >= delta (2 % of the input's half span h0, 20 % of
        # the grid step for n >= 10, so no two operators nearly coincide: a near-duplicate pair acts as
        # a derivative and buys noise with huge opposite weights), r_1 = 0.  The largest radius should
        # stay below r_max = h0 (1 - 0.5 / max(n, 10)), so every operator moves at the turning points;
        # that is a penalty residual rather than a hard bound, so no gradient dies at the limit.
        delta = 0.2 * h0 / max(n, 10)
        y_scale = max(float(np.std(target)), 1e-12)
        penalty = 10.0 * np.sqrt(rows.size) * y_scale / h0
        # x = (the n - 1 gaps, u_prev)
        n_x = n
        lb = np.full(n_x, delta)
        ub = np.full(n_x, r_max)
        lb[-1], ub[-1] = u[0] - 2 * h0, u[0] + 2 * h0

        def to_x(r_free, q0):
            g = np.diff(np.concatenate([[0.0], _spread(np.sort(r_free), delta, r_max)]))
            return np.clip(np.append(g, q0), lb, ub)

        def unpack(x):
            r = np.concatenate([[0.0], np.cumsum(x[: n - 1])])
            return r, float(x[n - 1])

        cache: dict = {}

        def evaluate(x):
            key = x.tobytes()
            if key not in cache:
                cache.clear()
                r, q0 = unpack(x)
                phi, d_r, d_q = self._regressors(u, r, q0, filt, rows)
                a = np.column_stack([phi, np.ones(rows.size)])
                col = np.linalg.norm(a, axis=0)
                col[col == 0] = 1.0
                a_s = a / col
                gram = a_s.T @ a_s
                gram[np.diag_indices_from(gram)] += 1e-9 * np.trace(gram) / gram.shape[0]
                cho = cho_factor(gram)
                coef = cho_solve(cho, a_s.T @ target) / col
                res = a @ coef - target
                w = coef[:n]
                # d(A w)/d r_k = w_k d_r[:, k];  r_k = sum_{j<k} g_j
                dr_cols = d_r * w
                g = np.cumsum(dr_cols[:, ::-1], axis=1)[:, ::-1][:, 1:]
                g = np.column_stack([g, d_q @ w])
                # Kaufman's variable-projection Jacobian: (I - P_A) d(A w)/d theta
                jac = g - a_s @ cho_solve(cho, a_s.T @ g)
                over = r[-1] - r_max
                res = np.append(res, penalty * max(over, 0.0))
                pen_row = np.zeros(n_x)
                if over > 0:
                    pen_row[: n - 1] = penalty
                jac = np.vstack([jac, pen_row])
                cache[key] = (res, jac)
            return cache[key]

        def solve(x_start, max_nfev):
            return least_squares(lambda x: evaluate(x)[0], x_start, jac=lambda x: evaluate(x)[1],
                                 bounds=(lb, ub), method="trf", tr_solver="lsmr", x_scale="jac",
                                 max_nfev=max_nfev, ftol=1e-10, xtol=1e-10, gtol=1e-10)

        # a short run from every start (the uniform grid first), then the best one to convergence
        starts = [radii[1:], self._greedy_start(u, y, rows, delay, u_prev, filt, n, r_max),
                  self._density_start(u, y, rows, delay, u_prev, filt, n, r_max)]
        best = None
        for start in starts:
            sol = solve(to_x(start, u_prev), max(5, self.max_iterations // 6))
            if best is None or sol.cost < best.cost:
                best = sol
        if best.status == 0:        # stopped by the evaluation budget, not converged
            best = solve(best.x, self.max_iterations)
        # swap moves: a radius stuck where it does little cannot cross the others to where it is
        # needed, so move the least useful operator to the best place on a fine grid and re-polish
        fine = np.linspace(0.0, r_max, max(8 * n, 80) + 1)[1:]
        for _ in range(self.swap_passes):
            r, q0 = unpack(best.x)
            phi_cur, _, _ = self._regressors(u, r, q0, filt, rows)
            phi_fine, _, _ = self._regressors(u, fine, q0, filt, rows)
            i_out, j_in = _swap_candidate(phi_cur, phi_fine, target)
            if i_out is None:
                break
            r_new = np.append(np.delete(r[1:], i_out - 1), fine[j_in])
            sol = solve(to_x(r_new, q0), max(5, self.max_iterations // 3))
            if sol.cost < best.cost * (1.0 - 1e-6):
                best = sol
            else:
                break
        radii, u_prev = unpack(best.x)
        return radii, u_prev, delay

    def _greedy_start(self, u, y, rows, delay, u_prev, filt, n, r_max) -> np.ndarray:
        """A second starting point: n - 1 radii picked from a fine uniform grid by forward selection.

        Starting with the linear operator and the offset, the grid operator (of ``8 n``, at least 80,
        radii spaced uniformly over ``(0, r_max]``) that most reduces the residual is added, n - 1
        times (orthogonal matching pursuit).  The uniform grid is the first start; the better of the
        two searches is kept (the radius problem has local minima).
        """
        m = max(8 * n, 80)
        fine = np.linspace(0.0, r_max, m + 1)
        phi, _, _ = self._regressors(u, fine, u_prev, filt, rows)
        target = y[rows + delay]
        cand = phi[:, 1:].copy()
        cand -= cand.mean(axis=0)
        basis = np.column_stack([phi[:, 0], np.ones(rows.size)])
        q, _ = np.linalg.qr(basis)
        chosen: list[int] = []
        for _ in range(n - 1):
            res = target - q @ (q.T @ target)
            c = cand - q @ (q.T @ cand)
            norm2 = np.einsum("ij,ij->j", c, c)
            gain = np.where(norm2 > 1e-12 * norm2.max(), (c.T @ res) ** 2 / np.maximum(norm2, 1e-300), -1.0)
            gain[chosen] = -1.0
            j = int(np.argmax(gain))
            if gain[j] <= 0:
                break
            chosen.append(j)
            v = c[:, j] / np.sqrt(norm2[j])
            q = np.column_stack([q, v - q @ (q.T @ v)])
            q[:, -1] /= np.linalg.norm(q[:, -1])
        radii = np.sort(fine[1:][chosen])
        if radii.size < n - 1:
            radii = np.sort(np.concatenate([radii, np.linspace(0.0, r_max, n)[1: n - radii.size]]))
        return radii

    def _density_start(self, u, y, rows, delay, u_prev, filt, n, r_max) -> np.ndarray:
        """A third starting point: radii at the quantiles of the weight density of a fine-grid fit.

        A non-negative least-squares fit on ``4 n`` (at least 40) uniformly spaced radii shows where
        along the radius axis the loop needs weight; the n - 1 free radii start at the midpoints of
        equal-weight bins of that density.
        """
        from scipy.optimize import nnls

        m = max(4 * n, 40)
        fine = np.linspace(0.0, r_max, m)
        phi, _, _ = self._regressors(u, fine, u_prev, filt, rows)
        target = y[rows + delay]
        # columns: +linear, -linear (the first weight may take either sign in nnls), the rest, +-offset
        a = np.column_stack([phi[:, 0], -phi[:, 0], phi[:, 1:], np.ones(rows.size), -np.ones(rows.size)])
        scale = np.linalg.norm(a, axis=0)
        scale[scale == 0] = 1.0
        coef, _ = nnls(a / scale, target, maxiter=50 * m)
        w = coef[2: m + 1] / scale[2: m + 1]
        if not np.any(w > 0):
            return np.linspace(0.0, r_max, n)[1:]
        cum = np.concatenate([[0.0], np.cumsum(w)]) / np.sum(w)
        edges = np.concatenate([[0.5 * fine[1]], 0.5 * (fine[1:-1] + fine[2:]), [r_max]])
        q = (np.arange(1, n) - 0.5) / (n - 1)
        return np.interp(q, cum, edges)

    def _search_end(self, u: np.ndarray, first: int) -> int:
        """End of the stretch the radii search runs on: at most ``search_samples`` samples, but at least
        two full input cycles when the record has them (the kernel runs over every sample up to it)."""
        if u.size - first <= self.search_samples:
            return u.size
        turns = [t for t in _turning_points(u[first:], 0.05 * float(np.ptp(u[first:])))]
        end = first + self.search_samples
        if len(turns) >= 5:
            end = max(end, first + turns[4] + 1)
        return int(min(u.size, end))

    def _final_weights(self, u, y, first, filt, radii, u_prev, delay):
        rows = self._rows(u.size, first, delay, self.final_rows)
        phi, _, _ = self._regressors(u, radii, u_prev, filt, rows)
        weights, offset, solver = constrained_weights(
            phi, y[rows + delay], invertible=self.invertible, monotone=self.monotone,
            min_slope_fraction=self.min_slope_fraction)
        z0, _, _ = _initial_state(float(u[0]), radii, u_prev)
        model = PIModel(radii=radii, weights=weights, offset=offset, initial_state=z0, delay_samples=delay)
        if self.invertible and not model.is_invertible():
            raise FitError(f"the constrained fit returned a model that cannot be inverted "
                           f"({model.invertibility_problem()})")
        return model, solver

    def _best_u_prev(self, u, y, first, filt, model: PIModel) -> float:
        """1-D search of the initial-state parameter with everything else fixed (for held-out data)."""
        from scipy.optimize import minimize_scalar

        d = model.delay_samples
        rows = self._rows(u.size, first, d, self.search_rows)
        target = y[rows + d]

        def sse(q0):
            phi, _, _ = self._regressors(u, model.radii, q0, filt, rows)
            res = phi @ model.weights + model.offset - target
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

    def _choose_n(self, u, y, first, filt, max_delay):
        """Pick n by the error on held-out cycles (or interleaved blocks when there are too few cycles)."""
        train = _holdout_mask(u, first)
        val = ~train
        val[:first] = False
        table = []
        scans: dict = {}
        for n in AUTO_OPERATOR_CANDIDATES:
            radii, u_prev, delay = self._search(u, y, first, filt, n, max_delay, mask=train, scans=scans)
            rows_t = self._rows(u.size, first, delay, self.final_rows, train)
            phi, _, _ = self._regressors(u, radii, u_prev, filt, rows_t)
            w, c, _ = constrained_weights(phi, y[rows_t + delay], invertible=self.invertible,
                                          monotone=self.monotone, min_slope_fraction=self.min_slope_fraction)
            rows_v = self._rows(u.size, first, delay, self.final_rows, val)
            phi_v, _, _ = self._regressors(u, radii, u_prev, filt, rows_v)
            err_v = y[rows_v + delay] - (phi_v @ w + c)
            err_t = y[rows_t + delay] - (phi @ w + c)
            rng = float(np.ptp(y[first:]))
            table.append({"n_operators": n, "train_rms_pct": float(100 * np.sqrt(np.mean(err_t ** 2)) / rng),
                          "heldout_rms_pct": float(100 * np.sqrt(np.mean(err_v ** 2)) / rng),
                          "heldout_max_pct": float(100 * np.max(np.abs(err_v)) / rng)})
        best = min(row["heldout_rms_pct"] for row in table)
        # the smallest n within 2 % (relative) of the best held-out error: more operators buy nothing
        chosen = next(row["n_operators"] for row in table if row["heldout_rms_pct"] <= 1.02 * best)
        for row in table:
            row["chosen"] = row["n_operators"] == chosen
        return chosen, table


def _range_basis(a: np.ndarray) -> np.ndarray:
    """Orthonormal basis of the numerical range of ``a`` (a fine operator grid has nearly collinear
    columns; a plain QR would add arbitrary directions for them)."""
    a = a / np.maximum(np.linalg.norm(a, axis=0), 1e-300)
    gram = a.T @ a
    vals, vecs = np.linalg.eigh(gram)
    keep = vals > 1e-20 * vals[-1]
    return (a @ vecs[:, keep]) / np.sqrt(vals[keep])


def _projection_sse(a: np.ndarray, target: np.ndarray) -> float:
    """Residual sum of squares of the least-squares fit of ``target`` by the columns of ``a``."""
    basis = _range_basis(a)
    res = target - basis @ (basis.T @ target)
    return float(res @ res)


def _spread(r: np.ndarray, delta: float, r_max: float) -> np.ndarray:
    """Sorted radii moved apart so that consecutive ones (and the first from 0) differ by >= delta."""
    out = np.array(r, dtype=float)
    prev = 0.0
    for k in range(out.size):
        out[k] = max(out[k], prev + delta)
        prev = out[k]
    # pull back under r_max from the top when pushed over it, keeping the spacing
    top = r_max
    for k in range(out.size - 1, -1, -1):
        out[k] = min(out[k], top)
        top = out[k] - delta
    return out


def _swap_candidate(phi: np.ndarray, phi_fine: np.ndarray, target: np.ndarray):
    """The least useful operator (index >= 1) of ``phi`` and the fine-grid column that best replaces it.

    Returns ``(i_out, j_in)``, or ``(None, None)`` when no replacement reduces the residual.
    """
    m, n = phi.shape
    a = np.column_stack([phi, np.ones(m)])
    col = np.linalg.norm(a, axis=0)
    col[col == 0] = 1.0
    a_s = a / col
    gram = a_s.T @ a_s
    gram[np.diag_indices_from(gram)] += 1e-12 * np.trace(gram) / gram.shape[0]
    g_inv = np.linalg.inv(gram)
    coef = g_inv @ (a_s.T @ target)
    sse_full = float(np.sum((a_s @ coef - target) ** 2))
    # deleting column i raises the SSE by coef_i^2 / (G^-1)_ii
    increase = coef[1:n] ** 2 / np.diag(g_inv)[1:n]
    if increase.size == 0:
        return None, None
    best_i = int(np.argmin(increase)) + 1
    best_sse = sse_full + float(increase[best_i - 1])
    q, _ = np.linalg.qr(np.delete(a, best_i, axis=1))
    res = target - q @ (q.T @ target)
    cand = phi_fine - q @ (q.T @ phi_fine)
    norm2 = np.einsum("ij,ij->j", cand, cand)
    ok = norm2 > 1e-10 * max(float(norm2.max()), 1e-300)
    gain = np.where(ok, (cand.T @ res) ** 2 / np.where(ok, norm2, 1.0), -1.0)
    j = int(np.argmax(gain))
    # worth trying only when the best replacement beats keeping the current operator
    if best_sse - gain[j] >= sse_full * (1.0 - 1e-9):
        return None, None
    return best_i, j


def _holdout_mask(u: np.ndarray, first: int) -> np.ndarray:
    """Training mask: alternate full input cycles when there are at least four, else alternate blocks.

    A cycle runs from one turning point of the input to the next-but-one, so
    every cycle holds a rising and a falling branch.
    """
    n = u.size
    span = float(np.ptp(u[first:]))
    turns = _turning_points(u, 0.05 * span)
    turns = [t for t in turns if t > first]
    edges = [first] + turns[1::2] + [n]
    mask = np.zeros(n, dtype=bool)
    if len(edges) - 1 >= 4:
        for j in range(len(edges) - 1):
            if j % 2 == 0:
                mask[edges[j]:edges[j + 1]] = True
    else:
        block = max(1, (n - first) // 40)
        idx = np.arange(n)
        mask = ((idx - first) // block) % 2 == 0
    return mask


@njit(cache=True, nogil=True)
def _turning_kernel(u, threshold, out):
    count, direction = 0, 0
    i_hi = 0
    i_lo = 0
    for k in range(u.shape[0]):
        x = u[k]
        if direction >= 0:
            if x > u[i_hi]:
                i_hi = k
            if u[i_hi] - x > threshold:
                if direction > 0:
                    out[count] = i_hi
                    count += 1
                direction = -1
                i_lo = k
        if direction <= 0:
            if x < u[i_lo]:
                i_lo = k
            if x - u[i_lo] > threshold:
                if direction < 0:
                    out[count] = i_lo
                    count += 1
                direction = 1
                i_hi = k
    return count


def _turning_points(u: np.ndarray, threshold: float) -> list[int]:
    """Indices of the input's turning points (direction changes larger than ``threshold``)."""
    u = np.ascontiguousarray(u, dtype=np.float64)
    out = np.empty(u.size, dtype=np.int64)
    count = _turning_kernel(u, float(threshold), out)
    return [int(x) for x in out[:count]]


def _osqp_polish_key() -> str:
    """OSQP 1.x renamed the ``polish`` setting ``polishing``."""
    import osqp

    try:
        major = int(str(osqp.__version__).split(".")[0])
    except (AttributeError, ValueError):
        major = 1
    return "polishing" if major >= 1 else "polish"


def constrained_weights(phi: np.ndarray, target: np.ndarray, *, invertible: bool = True, monotone: bool = False,
                        min_slope_fraction: float = 1e-3):
    """Weights and offset by constrained least squares (cvxpy + OSQP).

    Minimises ``||phi w + c - target||^2`` subject to ``w_1 >= eps`` and
    ``sum_{j<=k} w_j >= eps`` for every k (``invertible``), and ``w_i >= 0``
    for ``i >= 2`` (``monotone``), with ``eps = min_slope_fraction`` times the
    slope of the best straight line through ``(phi[:, 0], target)``.

    Parameters
    ----------
    phi : numpy.ndarray, shape (M, n)
        Play-operator regressors (first column: the linear operator, r = 0).
    target : numpy.ndarray, shape (M,)
        Measured output, µm.
    invertible, monotone : bool
    min_slope_fraction : float

    Returns
    -------
    weights : numpy.ndarray, shape (n,)
    offset : float
    solver : dict
        ``status``, ``solver``, ``attempt`` and the objective, for the record.

    Raises
    ------
    FitError
        When OSQP fails twice (default then tighter settings), or the solution
        violates the constraints.

    References
    ----------
    Paper eq. 2 (linear in the weights) and eq. 5 (the partial sums must stay positive).
    """
    import cvxpy as cp

    m, n = phi.shape
    a = np.column_stack([phi, np.ones(m)])
    scale = np.linalg.norm(a, axis=0) / np.sqrt(m)
    scale[scale == 0] = 1.0
    slope = abs(_line_fit(phi[:, 0], target)[1][0])
    eps = float(min_slope_fraction * slope)
    if invertible and eps <= 0:
        raise FitError("the output does not follow the input (best straight line has zero slope), "
                       "so no invertible model can be fitted")
    # A relative ridge of 1e-8 (the scaled columns have squared norm m) fixes the weight of an operator
    # the data never move (its column is constant) at 0 instead of an arbitrary value; it changes
    # well-determined weights by about 1e-8 relative, and it makes R below nonsingular.
    ridge_rows = np.sqrt(1e-8 * m) * np.eye(n, n + 1)
    q, r = np.linalg.qr(np.vstack([a / scale, ridge_rows]))
    rhs = q.T @ np.concatenate([target, np.zeros(n)])
    # Whitened variables xi = R v (v: the scaled weights and offset): the objective is ||xi - rhs||^2,
    # perfectly conditioned for OSQP; the ill-conditioning of the play regressors (neighbouring
    # operators are strongly correlated) moves into the few linear constraints.
    r_inv = np.linalg.solve(r, np.eye(n + 1))
    to_w = np.eye(n, n + 1) / scale[:n, None]          # v -> weights
    rows_g, rows_h = [], []
    if invertible:
        rows_g.append(np.tril(np.ones((n, n))) @ to_w)   # partial sums S_k >= eps
        rows_h.append(np.full(n, eps))
    if monotone and n > 1:
        rows_g.append(to_w[1:])                          # w_i >= 0, i >= 2
        rows_h.append(np.zeros(n - 1))
    xi = cp.Variable(n + 1)
    cons = []
    if rows_g:
        g = np.vstack(rows_g) @ r_inv
        h = np.concatenate(rows_h)
        norm = np.linalg.norm(g, axis=1)
        norm[norm == 0] = 1.0
        cons.append((g / norm[:, None]) @ xi >= h / norm)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(xi - rhs)), cons)
    polish = {_osqp_polish_key(): True}
    attempts = [dict(eps_abs=1e-9, eps_rel=1e-9, max_iter=200_000, **polish),
                dict(eps_abs=1e-11, eps_rel=1e-11, max_iter=2_000_000, rho=1e-3, adaptive_rho=True,
                     scaling=25, **polish)]
    status, errors = None, []
    for k, opts in enumerate(attempts, start=1):
        try:
            problem.solve(solver=cp.OSQP, warm_start=False, **opts)
            status = problem.status
        except cp.error.SolverError as exc:
            status = f"solver error: {exc}"
        if status == cp.OPTIMAL and xi.value is not None:
            break
        errors.append(f"attempt {k}: {status}")
    else:
        raise FitError("the constrained least-squares problem for the PI weights was not solved by OSQP ("
                       + "; ".join(errors) + ")")
    x = (r_inv @ np.asarray(xi.value, dtype=float)) / scale
    weights, offset = x[:n], float(x[n])
    if invertible:
        sums = np.cumsum(weights)
        if np.any(sums < eps * (1 - 1e-6)):
            raise FitError(f"OSQP returned weights whose partial sums go below {eps:g} "
                           f"(smallest {sums.min():g}); the fit is not usable")
        weights = weights.copy()
    if monotone and n > 1:
        # OSQP meets w_i >= 0 to its tolerance; make it exact (the change is below 1e-9 of w_1)
        tiny = weights[1:] < 0
        if np.any(weights[1:][tiny] < -1e-9 * max(abs(weights[0]), 1e-300)):
            raise FitError("OSQP returned negative weights although monotone loops were required")
        weights[1:][tiny] = 0.0
    res = a[:, :n] @ weights + offset - target
    return weights, offset, {"solver": "OSQP", "status": str(status), "attempt": len(errors) + 1,
                             "eps": eps, "rms_residual": float(np.sqrt(np.mean(res ** 2)))}


# --------------------------------------------------------------------------- convenience

def fit_hysteresis(u_v, y_um, sample_time_s: float, **settings) -> HysteresisFit:
    """Fit a PI model; shorthand for ``PIFit(**settings).fit(u_v, y_um, sample_time_s).result_``."""
    return PIFit(**settings).fit(u_v, y_um, sample_time_s).result_


def load_hysteresis(model: dict, axis: str, coupling_from: str | None = None, source: str = "the model") -> PIModel:
    """The hysteresis of ``axes.<axis>`` (or of its coupling path from ``coupling_from``) of a model document.

    Raises
    ------
    ModelError
        When the model holds no hysteresis there, or it is not valid.
    """
    from piezo_ident.io.modelfile import get_section

    return PIModel.from_dict(get_section(model, axis, "hysteresis", source, coupling_from=coupling_from))


# --------------------------------------------------------------------------- one recording -> one model section

@dataclass(frozen=True)
class AxisHysteresisFit:
    """What ``fit-hysteresis`` produces: the fitted path, its model-file section and a summary.

    Attributes
    ----------
    fitter : PIFit
        The fitted estimator (``fitter.model_``, ``fitter.metrics_``).
    section : dict
        The ``hysteresis`` section for MODEL.json (contract section 4 keys plus
        ``units``, ``metrics``, ``validation``, ``inverse``, ``sample_time``,
        ``source``, ``fit``).
    summary : dict
        The short result summary (for ``--json``).
    axis, from_axis : str
        Output axis, and input axis of a coupling path (None for the direct path).
    data, validation_data : AxisData
        The recordings used (validation may be None).
    dynamics : Dynamics or None
        The D(s) accounted for.
    dynamics_source : str or None
        Where it came from.
    """

    fitter: PIFit
    section: dict
    summary: dict
    axis: str
    from_axis: str | None
    data: object
    validation_data: object
    dynamics: object
    dynamics_source: str | None


def parse_operators(value) -> int | str:
    """``'auto'`` or a positive integer, from a CLI string."""
    text = str(value).strip().lower()
    if text == "auto":
        return "auto"
    try:
        n = int(text)
    except ValueError:
        raise InputError(f"--operators must be a whole number or 'auto', not {value!r}") from None
    if not 1 <= n <= 100:
        raise InputError(f"--operators must be between 1 and 100, not {n}")
    return n


def parse_delay(value) -> int | str:
    """``'auto'`` or a number of samples >= 0, from a CLI string."""
    text = str(value).strip().lower()
    if text == "auto":
        return "auto"
    try:
        d = int(text)
    except ValueError:
        raise InputError(f"--delay must be 'auto' or a whole number of samples, not {value!r}") from None
    if d < 0:
        raise InputError(f"--delay must be >= 0 samples, not {d}")
    return d


def fit_axis_hysteresis(data_path, axis: str, *, model_path=None, from_axis: str | None = None,
                        validate_path=None, operators="15", delay="auto", start_s: float | None = None,
                        monotone: bool = False, with_dynamics: bool = False,
                        voltage_limits_v: tuple[float, float] | None = None,
                        time_col=None, input_col=None, output_col=None, output_unit: str | None = None,
                        sample_time_s: float | None = None,
                        sensor_gain_um_per_v: float | None = None) -> AxisHysteresisFit:
    """Fit the hysteresis of one path from a recording file (the library side of ``fit-hysteresis``).

    Parameters
    ----------
    data_path : path-like
        The recording (see :func:`piezo_ident.io.recording.load_axis_data`).
    axis : {'y', 'z'}
        Output axis.
    model_path : path-like, optional
        An existing MODEL.json: its dynamics for this path (when present) are
        accounted for, and its ``voltage_limits`` are the stated input range.
    from_axis : {'y', 'z'}, optional
        Input axis of a coupling path (e.g. ``'y'`` with ``axis='z'``: U_y -> z);
        such a path is fitted with free-sign weights (``invertible=False``).
    validate_path : path-like, optional
        A held-out recording (same columns) for the validation metrics.
    operators : int, 'auto' or str
    delay : int, 'auto' or str
    start_s : float, optional
        Start-up to exclude, in s; also excluded from the validation metrics when it is shorter than
        half the validation recording (else they use every sample of it).
    monotone, with_dynamics : bool
        ``with_dynamics`` requires dynamics for this path in ``model_path``.
    voltage_limits_v : (float, float), optional
        Stated input range (default: the model file's, else ±10 V).
    time_col, input_col, output_col, output_unit, sample_time_s, sensor_gain_um_per_v
        The recording options (contract section 1; :func:`piezo_ident.io.recording.load_axis_data`).

    Returns
    -------
    AxisHysteresisFit

    Raises
    ------
    InputError, ModelError, FitError
    """
    from piezo_ident.models.dynamics import Dynamics
    from piezo_ident.io.modelfile import load_model, path_section, voltage_limits
    from piezo_ident.io.recording import load_axis_data
    from pathlib import Path

    if axis not in ("y", "z"):
        raise InputError(f"the axis must be 'y' or 'z', not {axis!r}")
    if from_axis == axis:
        from_axis = None
    n_ops = parse_operators(operators)
    d = parse_delay(delay)
    rec_kw = dict(time_col=time_col, input_col=input_col, output_col=output_col, output_unit=output_unit,
                  sample_time_s=sample_time_s, sensor_gain_um_per_v=sensor_gain_um_per_v)
    model_doc = None
    if model_path is not None and Path(model_path).exists():
        model_doc = load_model(model_path)
    dynamics, dyn_source = None, None
    if model_doc is not None:
        holder = path_section(model_doc, axis, from_axis)
        if isinstance(holder.get("dynamics"), dict):
            dynamics = Dynamics.from_dict(holder["dynamics"])
            dyn_source = str(model_path)
    if with_dynamics and dynamics is None:
        where = f"the coupling path from {from_axis} to {axis}" if from_axis else f"axis {axis}"
        if model_doc is None:
            raise ModelError(f"--with-dynamics needs dynamics for {where} in the model file, "
                             f"but {model_path} does not exist yet; run fit-dynamics first")
        raise ModelError(f"--with-dynamics needs dynamics for {where}, but model file {model_path} has none; "
                         "run fit-dynamics first")
    if voltage_limits_v is None:
        in_axis = from_axis or axis
        voltage_limits_v = voltage_limits((model_doc or {}).get("axes", {}).get(in_axis, {}), in_axis)
    data = load_axis_data(data_path, axis, from_axis=from_axis, **rec_kw)
    val = load_axis_data(validate_path, axis, from_axis=from_axis, **rec_kw) if validate_path else None
    invertible = from_axis is None
    fitter = PIFit(n_operators=n_ops, delay=d, start_s=start_s, monotone=monotone, invertible=invertible,
                   dynamics=dynamics, voltage_limits_v=voltage_limits_v)
    fitter.fit(data.input_v, data.output_um, data.sample_time_s)
    val_metrics = None
    if val is not None:
        val_start = start_s if start_s is not None and start_s < val.n_samples * val.sample_time_s / 2 else None
        val_metrics = fitter.evaluate(val.input_v, val.output_um, val.sample_time_s, start_s=val_start)
    model = fitter.model_
    res = fitter.result_
    units = {"input": "V", "output": "um", "radii": "V", "weights": "um/V", "offset": "um",
             "initial_state": "V", "delay_samples": "samples", "sample_time": "s"}
    section = model.to_dict()
    section["units"] = units
    section["metrics"] = fitter.metrics_.to_dict()
    if val_metrics is not None:
        section["validation"] = dict(val_metrics.to_dict(), source=Path(val.source).name)
    if invertible:
        section["inverse"] = model.inverse().to_dict()
    section["sample_time"] = float(data.sample_time_s)
    section["source"] = Path(data.source).name
    section["fit"] = {
        "method": "variable projection over the radii; weights by constrained least squares (cvxpy/OSQP)",
        "settings": fitter.get_params(),
        "n_operators": int(model.n_operators),
        "delay": "estimated" if d == "auto" else "given",
        "initial_state": res.initial_state_method,
        "dynamics_accounted": bool(res.dynamics_accounted),
        "dynamics_source": dyn_source,
        "input_column": data.input_col, "output_column": data.output_col,
        "solver": res.solver,
        "operator_table": res.operator_table,
    }
    path_name = f"{from_axis}->{axis}" if from_axis else axis
    summary = {
        "axis": axis, "from_axis": from_axis, "path": path_name, "n_operators": int(model.n_operators),
        "delay_samples": int(model.delay_samples), "dynamics_accounted": bool(res.dynamics_accounted),
        "invertible": bool(model.is_invertible()), "metrics": fitter.metrics_.to_dict(),
        "validation": None if val_metrics is None else val_metrics.to_dict(),
        "operator_table": res.operator_table, "source": Path(data.source).name,
    }
    return AxisHysteresisFit(fitter=fitter, section=section, summary=summary, axis=axis, from_axis=from_axis,
                             data=data, validation_data=val, dynamics=dynamics, dynamics_source=dyn_source)


def summary_text(fit: AxisHysteresisFit, model_path=None) -> str:
    """The few lines ``fit-hysteresis`` prints."""
    s = fit.summary
    m = s["metrics"]
    lines = [f"fit-hysteresis {s['path']}: {s['n_operators']} operators, delay {s['delay_samples']} samples, "
             f"dynamics {'accounted for' if s['dynamics_accounted'] else 'not accounted for'}"
             + ("" if s["from_axis"] else f", {'invertible' if s['invertible'] else 'NOT invertible'}")]
    if s["operator_table"]:
        lines.append("  operators  train RMS %  held-out RMS %  held-out max %")
        for row in s["operator_table"]:
            mark = "  <- chosen" if row.get("chosen") else ""
            lines.append(f"  {row['n_operators']:>9}  {row['train_rms_pct']:11.3f}  {row['heldout_rms_pct']:14.3f}"
                         f"  {row['heldout_max_pct']:14.3f}{mark}")

    def fmt(label, mm):
        return (f"  {label:<10} RMS {mm['rms_error_um']:.4g} um ({mm['rms_error_pct']:.3g} %), "
                f"max {mm['max_error_um']:.4g} um ({mm['max_error_pct']:.3g} %) of {mm['output_range_um']:.4g} um; "
                f"straight line: RMS {mm['line_rms_error_pct']:.3g} %, max {mm['line_max_error_pct']:.3g} %")

    lines.append(fmt("fit", m))
    if s["validation"]:
        lines.append(fmt("validation", s["validation"]))
    if model_path is not None:
        where = f"axes.{fit.axis}.coupling.{fit.from_axis}.hysteresis" if fit.from_axis else f"axes.{fit.axis}.hysteresis"
        lines.append(f"wrote {where} to {model_path}")
    return "\n".join(lines)
