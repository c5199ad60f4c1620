"""Identification of a Prandtl-Ishlinskii model from a recording (paper eq. 2): the estimator.

:class:`PIFit` takes arrays and returns results; it has three nested parts, each in its module:

* **weights and offset** by constrained least squares (:mod:`.weights`, cvxpy + OSQP);
* **radii** by variable projection from several starts, with swap moves (:mod:`.radii`);
* **nuisances**: the input-to-output delay and the operator states at the first sample
  (:mod:`.delay`); ``start_s`` in addition excludes a start-up transient (e.g. a settling sensor).

The final weights use up to ``final_rows`` rows of the whole record, the metrics every sample.
When the linear dynamics D(s) of the axis are known the play regressors are passed through the
sampled sensor model before the weights are fitted, which is still linear in them (:mod:`.bank`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from piezo_ident.errors import FitError, InputError, NotFittedError, PiezoIdentWarning
from piezo_ident.identify.hysteresis.bank import initial_state, model_output, regressors, sample_rows, sensor_filter
from piezo_ident.identify.hysteresis.checks import check_data, check_excitation, holdout_mask
from piezo_ident.identify.hysteresis.delay import best_u_prev, warn_delay_range
from piezo_ident.identify.hysteresis.memory import (TRY_RMS_FACTOR, MemoryOutcome, enough_after, estimate_memory,
                                                    memory_window, rms_ratio, start_cause, warn_memory, wiped_sample)
from piezo_ident.identify.hysteresis.metrics import FitMetrics, fit_metrics, line_fit
from piezo_ident.identify.hysteresis.radii import search_radii, top_radius
from piezo_ident.identify.hysteresis.transients import (find_jumps, measure_transients, merge, output_mask, row_mask,
                                                        same_windows, settled_error, warn_transients)
from piezo_ident.identify.hysteresis.weights import constrained_weights
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.threads import one_blas_thread

AUTO_OPERATOR_CANDIDATES = (2, 3, 4, 6, 8, 10, 12, 15, 20)
#: fits at most, when transients after jumps are found and left out (see :meth:`PIFit.fit`)
MAX_PASSES = 3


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
        ``'estimated'`` or ``'estimated per operator'`` (see ``memory``), followed by
        ``', start-up before S s excluded'`` with ``start_s``.
    operator_table : list of dict
        With ``n_operators='auto'``: the candidates and their held-out errors.
    settings : dict
        The fitter's settings, for the record.
    solver : dict
        What the constrained least-squares solve reported, and under ``radii_search`` whether the
        radii search converged and how many evaluations it took.
    excluded_s : list of [float, float]
        The time ranges (s from the first sample) left out: transients the model does not follow (see
        :mod:`piezo_ident.identify.hysteresis.transients`) and a start no operator memory explains
        (``memory.window``).
    memory : MemoryOutcome
        How the memory the recording starts with was dealt with
        (:mod:`piezo_ident.identify.hysteresis.memory`).
    """

    model: PIModel
    metrics: FitMetrics
    sample_time_s: float
    dynamics_accounted: bool
    initial_state_method: str
    operator_table: list = field(default_factory=list)
    settings: dict = field(default_factory=dict)
    solver: dict = field(default_factory=dict)
    excluded_s: list = field(default_factory=list)
    memory: MemoryOutcome = field(default_factory=MemoryOutcome)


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

    def fit(self, u_v, y_um, sample_time_s: float, *, recording: str = "the recording") -> "PIFit":
        """Identify the model from one recording.

        Parameters
        ----------
        u_v : array_like, shape (N,)
            Applied input voltage in V.
        y_um : array_like, shape (N,)
            Measured output in µm.
        sample_time_s : float
            Sample time in s.
        recording : str
            How warnings name the recording (e.g. its file name).

        Returns
        -------
        PIFit
            ``self``, with ``model_``, ``metrics_``, ``result_``, ``delay_samples_``, ``operator_table_``, ``transients_`` set.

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
            period, clipped output; transients left out (with their time ranges).

        Notes
        -----
        Transients are left out (:mod:`.transients`), the memory at the start estimated (:mod:`.memory`).

        References
        ----------
        Paper eq. 2 (model), eq. 4-5 (the conditions that keep it invertible).
        """
        with one_blas_thread():
            u, y_meas, ts = check_data(u_v, y_um, sample_time_s)
            self._validate_settings()
            first = self._first_sample(u.size, ts)
            check_excitation(u[first:], y_meas[first:], invertible=self.invertible,
                             voltage_limits_v=self.voltage_limits_v)
            filt = sensor_filter(self.dynamics, ts)
            max_delay = self._max_delay(u.size - first, ts)
            # A falling characteristic is fitted as the rising one of -y (the constraints of eq. 4-5 are
            # written for it) and negated at the end; every step of the fit is odd in y.
            falling = self.invertible and float(line_fit(u[first:], y_meas[first:])[1][0]) < 0
            y = -y_meas if falling else y_meas

            (n, table, found, model, solver, transients), memory = _fit_passes(self, u, y, first, filt, max_delay, ts)
            if self.delay == "auto" and self.invertible and found.delay_range is not None:
                warn_delay_range(u[first:], ts, found.delay_samples, found.delay_range)
            if not found.converged:
                warnings.warn(f"the search for the operator radii stopped at its budget of {self.max_iterations} "
                              f"evaluation{'s' if self.max_iterations != 1 else ''} before converging, so the model may fit slightly worse than it "
                              f"could; allow more evaluations or fit fewer operators (--operators)",
                              PiezoIdentWarning, stacklevel=2)
            solver = dict(solver, radii_search=found.record())
            if falling:
                model = model.negated()
            pred = model_output(model, u, ts, self.dynamics)
            keep = output_mask(u.size, transients)
            metrics = fit_metrics(u, y_meas, pred, first, found.delay_samples, self.dynamics is not None, keep)
            warn_transients(transients, ts, dynamics_known=self.dynamics is not None,
                            settled_um=settled_error((y_meas - pred)[first:], keep[first:]), recording=recording)
            warn_memory(memory.window, ts, recording=recording)
            self.model_ = model
            self.metrics_ = metrics
            self.delay_samples_ = found.delay_samples
            self.delay_range_ = found.delay_range
            self.operator_table_ = table
            self.sample_time_s_ = ts
            self.result_ = HysteresisFit(
                model=model, metrics=metrics, sample_time_s=ts, dynamics_accounted=self.dynamics is not None,
                initial_state_method=(memory.initial_state if self.start_s is None
                                      else f"{memory.initial_state}, start-up before {self.start_s:g} s excluded"),
                operator_table=table, settings=self.get_params(), solver=solver,
                excluded_s=[list(t.seconds(ts)) for t in transients], memory=memory)
            self.transients_ = transients
            return self

    def evaluate(self, u_v, y_um, sample_time_s: float | None = None, start_s: float | None = None, *,
                 recording: str = "the validation recording") -> FitMetrics:
        """Errors of the fitted model on another recording (held-out validation).

        The operator states at its first sample are estimated as in :meth:`fit` (weights, radii and
        delay stay fixed); ``start_s`` excludes its start-up from the metrics, and transients the model
        does not follow are left out as in :meth:`fit` (with a warning naming their time ranges).

        Parameters
        ----------
        u_v, y_um : array_like, shape (N,)
            Input in V and measured output in µm.
        sample_time_s : float, optional
            Its sample time (default: the fitted recording's); used by D(s).
        start_s : float, optional
            Exclude the samples before this time.
        recording : str
            How warnings name the recording.

        Returns
        -------
        FitMetrics
        """
        model = self._fitted()
        ts = self.sample_time_s_ if sample_time_s is None else sample_time_s
        u, y, ts = check_data(u_v, y_um, ts)
        first = 0 if start_s is None else min(int(round(start_s / ts)), u.size - 2)
        return _evaluate(self, model, u, y, ts, first, recording)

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

    # ----------------------------------------------------------------- the parts

    def _search(self, u, y, first, filt, n, max_delay, mask=None, scans=None):
        return search_radii(u, y, first, filt, n, max_delay, delay=self.delay, search_rows=self.search_rows,
                            search_samples=self.search_samples, max_iterations=self.max_iterations,
                            swap_passes=self.swap_passes, mask=mask, scans=scans)

    def _weights(self, phi, target):
        return constrained_weights(phi, target, invertible=self.invertible, monotone=self.monotone,
                                   min_slope_fraction=self.min_slope_fraction)

    def _final_weights(self, u, y, first, filt, found, keep=None, states=None):
        delay = found.delay_samples
        rows = sample_rows(u.size, first, delay, self.final_rows, keep)
        phi = regressors(u, found.radii, found.u_prev, filt, rows, states=states)
        weights, offset, solver = self._weights(phi, y[rows + delay])
        z0 = initial_state(float(u[0]), found.radii, found.u_prev)[0] if states is None else states
        model = PIModel(radii=found.radii, weights=weights, offset=offset, initial_state=z0, delay_samples=delay)
        if self.invertible and not model.is_invertible():
            raise FitError(f"the constrained fit returned a model that cannot be inverted "
                           f"({model.invertibility_problem()})")
        return model, solver


def fit_hysteresis(u_v, y_um, sample_time_s: float, **settings) -> HysteresisFit:
    """Fit a PI model; shorthand for ``PIFit(**settings).fit(u_v, y_um, sample_time_s).result_``."""
    with one_blas_thread():
        return PIFit(**settings).fit(u_v, y_um, sample_time_s).result_


def _fit_passes(fitter: PIFit, u, y, first, filt, max_delay, ts):
    """The fit, repeated without the transients it finds, then the memory stage.

    Returns ``((n, operator_table, search, model, solver, transients), memory)``.  The transients after the
    input's jumps (and at the start) that the model does not follow are left out and the fit repeated,
    until the windows stop growing (at most :data:`MAX_PASSES` fits; one when there are none, as on a
    plain sine or when D(s) explains them).  After the first pass only strong transients may widen (see
    :attr:`~piezo_ident.identify.hysteresis.transients.Transient.strong`).  Then :func:`_memory_stage`.
    """
    jumps = find_jumps(u, first)
    transients: list = []
    for n_pass in range(1, MAX_PASSES + 1):
        keep = row_mask(u.size, transients, max_delay) if transients else None
        n, table, found, model, solver = _fit_pass(fitter, u, y, first, filt, max_delay, keep)
        if n_pass == MAX_PASSES:
            break
        err = y - model_output(model, u, ts, fitter.dynamics)
        err[:max(first, found.delay_samples)] = np.nan
        found_now = measure_transients(err, first, jumps, transients)
        grown = merge(transients, found_now if n_pass == 1 else [t for t in found_now if t.strong])
        if same_windows(grown, transients):
            break
        transients = grown
    return _memory_stage(fitter, u, y, first, filt, max_delay, ts, (n, table, found, model, solver, transients))


def _error(model: PIModel, u, y, ts: float, dynamics, first: int) -> np.ndarray:
    """Measured minus predicted output (µm), NaN before the first fitted sample and the delay."""
    err = y - model_output(model, u, ts, dynamics)
    err[:max(first, model.delay_samples)] = np.nan
    return err


def _start(fitter: PIFit, model: PIModel, u, y, ts: float, first: int, transients: list, wiped: int):
    """``(err, keep, after_jumps, at_start)`` when the start is worth a state per operator, else None.

    It is when the stretch after the wiping (row ``wiped``) can judge it, and either a transient was found
    at the start or the RMS error before the wiping exceeds :data:`~piezo_ident.identify.hysteresis.memory.TRY_RMS_FACTOR`
    times the one after it (``keep`` leaves out the transients after the input's jumps).
    """
    end = wiped + model.delay_samples
    if not enough_after(u, first, wiped) or end >= u.size:
        return None
    after_jumps = [t for t in transients if t.jump is not None]
    at_start = [t for t in transients if t.jump is None]
    keep = output_mask(u.size, after_jumps)
    err = _error(model, u, y, ts, fitter.dynamics, first)
    if not at_start and rms_ratio(err, first, end, keep) <= TRY_RMS_FACTOR:
        return None
    return err, keep, after_jumps, at_start


def _memory_stage(fitter: PIFit, u, y, first, filt, max_delay, ts, passes):
    """The passes' result, or a better one when the recording starts with a memory the fit's state misses.

    ``wiped`` is where the input has wiped every fitted operator's memory of the time before the
    recording (:func:`~piezo_ident.identify.hysteresis.memory.wiped_sample`).  When the samples before it
    misfit against those after it, or a transient was found at the start, the radii and weights are
    fitted on the samples after it alone (which no initial state affects), a reachable state per
    operator is fitted to the samples before it, and then (:func:`~piezo_ident.identify.hysteresis.memory.start_cause`):

    * ``memory``: that state fits them; the weights are solved again on every sample with it;
    * ``settling`` (the transient at the start accounts for the misfit) or ``family`` (the one-parameter
      state fits them as well): the passes' result as it was;
    * ``unexplained``: neither; the samples before the wiping are left out, with a warning.

    Returns ``(passes, MemoryOutcome)``.
    """
    n, table, found, model, solver, transients = passes
    d = model.delay_samples
    # the delay scan's grid reaches a little higher than the fitted radii: it too must see wiped rows only
    wiped = wiped_sample(u, max(float(model.radii.max()), top_radius(u, n)))
    start = _start(fitter, model, u, y, ts, first, transients, wiped)
    if start is None:
        return passes, MemoryOutcome(wiped=wiped + d if wiped + d < u.size else None)
    err, keep, after_jumps, at_start = start
    window = memory_window(err, first, wiped + d, keep)
    n2, table2, found2, model2, solver2 = _fit_pass(fitter, u, y, first, filt, max_delay,
                                                    row_mask(u.size, [window] + after_jumps, max_delay))
    d2 = model2.delay_samples
    wiped2 = min(wiped_sample(u, max(float(model2.radii.max()), top_radius(u, n2))), u.size - d2 - 1)
    states = estimate_memory(u, y, model2, filt, first, wiped2, keep, max(fitter.search_rows, 5_000))
    err2 = _error(replace(model2, initial_state=states), u, y, ts, fitter.dynamics, first)
    cause = start_cause(err, err2, first, wiped2 + d2, keep, at_start, n2)
    if cause in ("settling", "family"):
        return passes, MemoryOutcome(wiped=wiped + d)
    outcome = MemoryOutcome(wiped=wiped2 + d2)
    if cause == "memory":
        rows_keep = row_mask(u.size, after_jumps, max_delay) if after_jumps else None
        model3, solver3 = fitter._final_weights(u, y, first, filt, found2, rows_keep, states=states)
        return (n2, table2, found2, model3, solver3, after_jumps), replace(outcome, initial_state="estimated per operator")
    window = memory_window(err2, first, wiped2 + d2, keep)
    return ((n2, table2, found2, model2, solver2, sorted([window] + after_jumps, key=lambda t: t.start)),
            replace(outcome, initial_state="left out", window=window))


def _evaluate(fitter: PIFit, model: PIModel, u, y, ts: float, first: int, recording: str) -> FitMetrics:
    """:meth:`PIFit.evaluate` on checked arrays: the initial state estimated, transients left out, the metrics.

    The initial state is the best of the one-parameter family; when the samples before the input has
    wiped the operators' memory misfit with it (or a transient was found at the start), a reachable state
    per operator is fitted to them and kept if it fits, else they are left out as in :func:`_memory_stage`.
    """
    filt = sensor_filter(fitter.dynamics, ts)
    transients: list = []
    for n_pass in range(2):
        keep = row_mask(u.size, transients, model.delay_samples) if transients else None
        u_prev = best_u_prev(u, y, first, filt, model, fitter.search_rows, keep)
        z0, _, _ = initial_state(float(u[0]), model.radii, u_prev)
        m = replace(model, initial_state=z0)
        pred = model_output(m, u, ts, fitter.dynamics)
        if n_pass:
            break
        err = y - pred
        err[:max(first, m.delay_samples)] = np.nan
        transients = measure_transients(err, first, find_jumps(u, first))
        if not transients:
            break
    m, transients, window = _evaluate_memory(fitter, m, u, y, ts, first, filt, transients)
    pred = model_output(m, u, ts, fitter.dynamics)
    keep = output_mask(u.size, transients)
    warn_transients(transients, ts, dynamics_known=fitter.dynamics is not None,
                    settled_um=settled_error((y - pred)[first:], keep[first:]), recording=recording,
                    fitted=False)
    warn_memory(window, ts, recording=recording, fitted=False)
    return fit_metrics(u, y, pred, first, m.delay_samples, fitter.dynamics is not None, keep)


def _evaluate_memory(fitter: PIFit, m: PIModel, u, y, ts: float, first: int, filt, transients):
    """The memory stage of an evaluation: ``(model with its initial state, transients, window left out)``."""
    d = m.delay_samples
    wiped = wiped_sample(u, float(m.radii.max()))
    start = _start(fitter, m, u, y, ts, first, transients, wiped)
    if start is None:
        return m, transients, None
    err, keep, after_jumps, at_start = start
    mm = replace(m, initial_state=estimate_memory(u, y, m, filt, first, wiped, keep, max(fitter.search_rows, 5_000)))
    err2 = _error(mm, u, y, ts, fitter.dynamics, first)
    cause = start_cause(err, err2, first, wiped + d, keep, at_start, m.n_operators)
    if cause == "memory":
        return mm, after_jumps, None
    if cause in ("settling", "family"):
        return m, transients, None
    window = memory_window(err2, first, wiped + d, keep)
    return mm, sorted([window] + after_jumps, key=lambda t: t.start), window


def _fit_pass(fitter: PIFit, u, y, first, filt, max_delay, keep):
    """One fit with the rows ``keep`` (None: all): ``(n, operator_table, search, model, solver)``."""
    table: list[dict] = []
    if fitter.n_operators == "auto":
        n, table = _choose_n(fitter, u, y, first, filt, max_delay, keep)
    else:
        n = int(fitter.n_operators)
    found = fitter._search(u, y, first, filt, n, max_delay, mask=keep)
    model, solver = fitter._final_weights(u, y, first, filt, found, keep)
    return n, table, found, model, solver


def _choose_n(fitter: PIFit, u, y, first, filt, max_delay, keep=None):
    """Pick n by the error on held-out cycles (or interleaved blocks when there are too few cycles)."""
    train = holdout_mask(u, first)
    val = ~train
    val[:first] = False
    if keep is not None:
        train &= keep
        val &= keep
    table = []
    scans: dict = {}
    rng = float(np.ptp(y[first:]))
    for n in AUTO_OPERATOR_CANDIDATES:
        found = fitter._search(u, y, first, filt, n, max_delay, mask=train, scans=scans)
        d = found.delay_samples
        rows_t = sample_rows(u.size, first, d, fitter.final_rows, train)
        phi = regressors(u, found.radii, found.u_prev, filt, rows_t)
        w, c, _ = fitter._weights(phi, y[rows_t + d])
        rows_v = sample_rows(u.size, first, d, fitter.final_rows, val)
        phi_v = regressors(u, found.radii, found.u_prev, filt, rows_v)
        err_v = y[rows_v + d] - (phi_v @ w + c)
        err_t = y[rows_t + d] - (phi @ w + c)
        table.append({"n_operators": n, "train_rms_pct": float(100 * np.sqrt(np.mean(err_t ** 2)) / rng),
                      "heldout_rms_pct": float(100 * np.sqrt(np.mean(err_v ** 2)) / rng),
                      "heldout_max_pct": float(100 * np.max(np.abs(err_v)) / rng)})
    best = min(row["heldout_rms_pct"] for row in table)
    # the smallest n within 2 % (relative) of the best held-out error: more operators buy nothing
    chosen = next(row["n_operators"] for row in table if row["heldout_rms_pct"] <= 1.02 * best)
    for row in table:
        row["chosen"] = row["n_operators"] == chosen
    return chosen, table
