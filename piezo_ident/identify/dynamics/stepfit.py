"""StepFit: the output-error fit of D(s) and K to step recordings (paper section IV-B, eq. 7-8)."""

from __future__ import annotations

import warnings

import numpy as np

from piezo_ident.errors import NotFittedError, PiezoIdentWarning
from piezo_ident.identify.dynamics.checks import (OrdersNotSupported, check_enough_samples, check_orders,
                                                  check_poles_resolved, check_step_sizes, creep_like_message,
                                                  creep_like_roots, dead_time_samples, misfit, unsettled_steps)
from piezo_ident.identify.dynamics.layout import Layout
from piezo_ident.identify.dynamics.metrics import FitMetrics, fit_percent, overall_fit, static_gain, validation_metrics
from piezo_ident.identify.dynamics.records import as_step_records
from piezo_ident.identify.dynamics.refine import Refinement, estimate
from piezo_ident.identify.dynamics.rows import Problem, refit_levels, resolved_for, rough_tau_samples
from piezo_ident.identify.dynamics.starts import StartCache
from piezo_ident.identify.dynamics.uncertainty import (coloured_noise_covariance, dynamics_uncertainty,
                                                       parameter_covariance, poorly_determined,
                                                       poorly_determined_warning)
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.threads import one_blas_thread


class StepFit:
    """Output-error fit of D(s) with D(0) = 1 and of the static gain K to step recordings.

    Parameters
    ----------
    n_zeros, n_poles : int
        Orders of D(s) (paper eq. 8: 2 and 2).  ``n_zeros <= n_poles``, any order the data carry.
    fit_delay : bool
        Fit an input delay too, between 0 and the dead time the data show (the samples after each step
        before its output leaves the noise, :func:`~piezo_ident.identify.dynamics.checks.dead_time_samples`).
    n_starts : int
        How many of the best starting points are refined by nonlinear least squares.
    max_nfev : int
        Function-evaluation budget of each refinement.

    Attributes
    ----------
    dynamics_ : Dynamics
        The fitted D(s) (with its ``delay_s``); D(0) = 1 exactly by construction.
    delay_s_, delay_std_s_ : float
        The input delay in s and its standard deviation (0 and 0 without ``fit_delay``).
    dead_time_samples_ : int
        The dead time the data show (the bound of the delay), in samples.
    static_gain_ : float
        K in µm/V: the least-squares slope ``Σ α_j ΔU_j / Σ ΔU_j²`` of the fitted step amplitudes
        against the input steps (one step: α / ΔU).
    static_gain_std_ : float
    static_gain_data_ : float
        K read directly from the data: settled mean after minus baseline mean of each step, same
        weighting.
    metrics_ : FitMetrics
    zeros_std_, poles_std_ : list of RootUncertainty
    roots_covariance_ : dict
        Joint covariance of the roots' real and imaginary parts (``parameters``, ``matrix``),
        written to ``uncertainty.covariance``; ``synth-imc`` propagates it to the frequency response.
    gain_std_ : float
        Standard deviation of the high-frequency gain ``k`` of D(s).
    noise_std_um_, quantum_um_ : float
        Sensor noise (before quantisation, from the residual with the quantisation variance
        q²/12 removed; from the baseline when ``misfit_`` is set) and quantisation step
        (smallest gap between output levels).
    misfit_ : str or None
        Set (and warned) when the residual RMS exceeds ``MISFIT_NOISE_RATIO`` times the
        baseline's noise: the model structure does not describe the step.
    not_converged_ : str or None
        Set (and warned) when the least-squares refinement stopped at its ``max_nfev`` budget
        before meeting its tolerances: the result is a valid D(s) but not the best fit.
    noise_std_baseline_um_ : float
        Sensor noise estimated from the baseline before the first step (used for the
        step-size check before fitting).
    steps_ : list of list of Step
        The steps found, per recording.
    sample_time_s_ : float
    sources_ : list of str
    poorly_determined_ : list of str
        Roots whose relative standard deviation exceeds 50 % (a warning was issued).
    unsettled_ : list of str
        Steps that did not settle inside their record (a warning was issued).

    References
    ----------
    Paper section IV-B and eq. 7-8 (D identified from the raw step response).
    """

    def __init__(self, n_zeros: int = 2, n_poles: int = 2, *, fit_delay: bool = False, n_starts: int = 4,
                 max_nfev: int = 400):
        self.n_zeros = n_zeros
        self.n_poles = n_poles
        self.fit_delay = fit_delay
        self.n_starts = n_starts
        self.max_nfev = max_nfev

    def fit(self, data, sample_time_s: float | None = None, *, starts: StartCache | None = None,
            uncertainty: bool = True) -> "StepFit":
        """Fit the model to one or several step recordings.

        Parameters
        ----------
        data : AxisData, StepRecord, ``(input_v, output_um[, sample_time_s])``, or a list of them
            Input in V, output in µm.  All recordings share D(s); each has its own baseline
            and each step its own amplitude.
        sample_time_s : float, optional
            Sample time for array data without one.
        starts : StartCache, optional
            Shared by the fits of several orders to the same ``data`` (an order search): the starting
            points' common parts are computed once (:class:`~piezo_ident.identify.dynamics.starts.StartCache`).
        uncertainty : bool
            Compute the covariance and what comes from it (standard deviations, the static gain, the
            sensor noise, the poorly-determined and unsettled warnings) now; False leaves them to
            :meth:`complete` (an order search ranks candidates by their fit and BIC alone and completes
            the chosen one).

        Returns
        -------
        StepFit
            self.

        Raises
        ------
        InputError
            No step, no baseline, a step too small against the noise, unusable arrays.
        FitError
            Orders the data cannot support (more parameters than informative samples,
            a pole faster than the sample time resolves), or no refinement succeeded.

        Notes
        -----
        The optimiser and the covariance work on compressed rows
        (:mod:`piezo_ident.identify.dynamics.rows`): every sample of each step's transient
        window, and sqrt(n)-weighted means of n-sample blocks of the settled parts,
        ``metrics_.n_rows_fitted`` rows in all (covariance: :mod:`piezo_ident.identify.dynamics.uncertainty`).
        ``metrics_`` (fit %, residual RMS, ``n_samples``), ``noise_std_um_`` and ``predictions_``
        are over every sample of the records.
        """
        with one_blas_thread():
            nz, npl = int(self.n_zeros), int(self.n_poles)
            check_orders(nz, npl)
            prob = Problem.from_records(as_step_records(data, sample_time_s))
            self.noise_std_baseline_um_, self.quantum_um_ = check_step_sizes(prob)
            omega_lo, omega_hi = prob.omega_range()
            self.dead_time_samples_ = dead = dead_time_samples(prob, self.noise_std_baseline_um_, self.quantum_um_)
            lay = Layout(nz, npl, float(np.sqrt(omega_lo * omega_hi)), len(prob.records), prob.n_steps,
                         max_delay_samples=float(dead) if self.fit_delay else None)
            check_enough_samples(prob, lay)
            lo, hi = lay.bounds(omega_lo, omega_hi)
            lay.lo_den, lay.hi_den = lo[:npl], hi[:npl]
            prob.set_rows(resolved_for(rough_tau_samples(prob), prob.n_steps))
            found = estimate(prob, lay, lo, hi, omega_lo, omega_hi, n_starts=self.n_starts, max_nfev=self.max_nfev,
                             delay_starts=np.unique(np.round(np.linspace(0.0, dead - 1.0, min(dead, 8)))), cache=starts)
            self._finish(prob, lay, found)
            self._pending = (prob, lay, found)
            if uncertainty:
                self.complete()
            return self

    def complete(self) -> "StepFit":
        """The covariance and what comes from it, for a fit made with ``uncertainty=False`` (else nothing to do).

        Returns
        -------
        StepFit
            self.
        """
        pending = getattr(self, "_pending", None)
        if pending is not None:
            _uncertainty(self, *pending)
            self._pending = None
        return self

    def predict(self, data, sample_time_s: float | None = None) -> list[np.ndarray]:
        """Model outputs (µm) for recordings, with baselines and step amplitudes re-fitted linearly.

        Parameters
        ----------
        data : as in :meth:`fit`

        Returns
        -------
        list of ndarray
            One prediction per recording.
        """
        return self._linear_refit(as_step_records(data, sample_time_s))[0]

    def validate(self, data, sample_time_s: float | None = None) -> dict:
        """Fit metrics of the fitted D(s) on other recordings.

        D(s) is kept; each recording's baseline and each step's amplitude are re-estimated by
        linear least squares (the static gain of a PI hysteresis depends on the step, paper
        section IV-B), so the metrics measure the shape of the response.

        Returns
        -------
        dict
            ``fit_percent``, ``residual_rms_um``, ``n_samples``, ``per_record_fit_percent``,
            ``static_gain`` (from the re-fitted amplitudes), ``static_gain_data``, ``steps``,
            ``source``.
        """
        self._check_fitted()
        records = as_step_records(data, sample_time_s)
        return validation_metrics(records, *self._linear_refit(records))

    def bic(self) -> float:
        """Bayesian information criterion ``N ln(RSS / N) + p ln N`` of the fit (for order selection)."""
        self._check_fitted(complete=False)
        n, p = self.metrics_.n_samples, self.metrics_.n_parameters
        return float(n * np.log(max(self.metrics_.residual_rms_um, 1e-300) ** 2) + p * np.log(n))

    def section(self) -> dict:
        """The ``axes.<axis>.dynamics`` section of MODEL.json (docs/file-formats.md, MODEL.json, plus provenance)."""
        self._check_fitted()
        return step_section(self)

    def to_tf(self, pade: int | None = None):
        """The fitted path ``K D(s)`` (times a Padé approximant of order ``pade`` of its delay) for python-control.

        See :meth:`piezo_ident.models.dynamics.Dynamics.to_tf`.
        """
        self._check_fitted()
        return self.dynamics_.to_tf(self.static_gain_, pade=pade)

    # ------------------------------------------------------------------ internals

    def _check_fitted(self, complete: bool = True) -> None:
        if not hasattr(self, "dynamics_"):
            raise NotFittedError("this StepFit is not fitted yet; call fit() first")
        if complete:
            self.complete()               # what a fit with uncertainty=False left for later

    def _finish(self, prob: Problem, lay: Layout, found: Refinement) -> None:
        """The fitted D(s) and the fit on every sample (what ranks a candidate); warnings about its fit."""
        ts, theta = prob.sample_time_s, found.theta
        poles = lay.poles(theta[lay.den_slice])
        check_poles_resolved(poles, ts, lay.np_)
        zeros = lay.zeros(theta[lay.num_slice])
        delay_s = lay.delay_samples(theta) * ts
        n, p = prob.n_rows, lay.size
        if n <= p:
            raise OrdersNotSupported(f"the data cannot support {lay.nz} zeros and {lay.np_} poles: {p} parameters, "
                                     f"{n} samples")
        # the reported fit is on every sample of every record, not on the fitted rows
        alpha = theta[lay.alpha_slice]
        preds = prob.full_outputs(*lay.sensor_tf(theta, ts), theta[lay.y0_slice], alpha)
        full_resid = np.concatenate([pr - r.output_um for pr, r in zip(preds, prob.records)])
        self.dynamics_ = Dynamics(zeros=zeros, poles=poles, delay_s=delay_s)
        self.metrics_ = m = FitMetrics(
            fit_percent=overall_fit(prob.records, preds), residual_rms_um=float(np.sqrt(np.mean(full_resid**2))),
            n_samples=int(full_resid.size), n_parameters=int(p),
            per_record_fit_percent=[fit_percent(r.output_um, pr - r.output_um) for r, pr in zip(prob.records, preds)],
            n_rows_fitted=int(n), resolved_samples_per_step=int(prob.resolved))
        self.delay_s_ = float(delay_s)
        baseline_rms = float(np.hypot(self.noise_std_baseline_um_, self.quantum_um_ / np.sqrt(12.0)))
        self.misfit_ = misfit(m.residual_rms_um, m.fit_percent, baseline_rms, lay.nz, lay.np_)
        self.amplitudes_um_, self.baselines_um_ = alpha.copy(), theta[lay.y0_slice].copy()
        self.steps_, self.sample_time_s_, self.sources_ = prob.steps, float(ts), [r.source for r in prob.records]
        self.predictions_, self.records_, self.theta_ = preds, prob.records, theta
        self._full_resid, self._roots = full_resid, (zeros, poles)
        self.not_converged_ = found.not_converged(lay, m.fit_percent, self.max_nfev)
        for message in (self.not_converged_, self.misfit_):
            if message is not None:
                warnings.warn(message, PiezoIdentWarning, stacklevel=3)

    def _linear_refit(self, records):
        """Per record: D kept, its baseline and step amplitudes by (row-compressed) linear least squares."""
        self._check_fitted()
        return refit_levels(self.dynamics_, records)


def _uncertainty(fit: StepFit, prob: Problem, lay: Layout, found: Refinement) -> None:
    """The covariance of a step fit's parameters and what follows from it (:meth:`StepFit.complete`); warnings
    about what they cannot tell."""
    ts, theta, full_resid = prob.sample_time_s, found.theta, fit._full_resid
    resid = prob.residual(theta, lay)
    jac = prob.jacobian(theta, lay, central=True)
    cov, s2_all = parameter_covariance(resid, jac, full_resid)
    bounds = np.cumsum([0] + [r.output_um.size for r in prob.records])
    coloured = coloured_noise_covariance(jac, prob.row_a, prob.row_b, prob.row_slices, prob.weight,
                                         [full_resid[lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:])])
    if np.mean(np.diag(coloured) / np.maximum(np.diag(cov), 1e-300)) > 1.0:
        cov = coloured                    # coloured noise: neighbouring samples tell less than white ones
    unc = dynamics_uncertainty(lay, theta, cov, *fit._roots)
    alpha = theta[lay.alpha_slice]
    fit.static_gain_, fit.static_gain_std_, fit.static_gain_data_ = static_gain(
        [s for st in prob.steps for s in st], alpha, cov[lay.alpha_slice, lay.alpha_slice])
    fit.zeros_std_, fit.poles_std_, fit.gain_std_ = unc.zeros_std, unc.poles_std, unc.gain_std
    fit.delay_std_s_ = (float(np.sqrt(max(cov[lay.delay_slice, lay.delay_slice][0, 0], 0.0))) * ts
                         if lay.n_delay else 0.0)
    fit.roots_covariance_ = unc.roots_covariance
    # sensor noise from the residual of every sample (many more than the baseline), quantisation removed,
    # unless the residual is mostly model error: then the baseline before the step is the noise
    fit.noise_std_um_ = (float(fit.noise_std_baseline_um_) if fit.misfit_ is not None
                          else float(np.sqrt(max(s2_all - fit.quantum_um_**2 / 12.0, 0.0))))
    fit.covariance_ = cov
    fit.poorly_determined_ = poorly_determined(unc)
    if fit.poorly_determined_:
        warnings.warn(poorly_determined_warning(fit.poorly_determined_, unc, lay.nz, lay.np_,
                                                misfit=fit.misfit_ is not None), PiezoIdentWarning, stacklevel=4)
    rhp, slow = creep_like_roots(fit.dynamics_)
    fit.creep_like_ = rhp + slow
    if fit.creep_like_:
        warnings.warn(creep_like_message(rhp, slow), PiezoIdentWarning, stacklevel=4)
    fit.unsettled_ = unsettled_steps(fit.dynamics_, prob)
    if fit.unsettled_:
        warnings.warn(
            "the step does not settle inside the record: " + "; ".join(fit.unsettled_)
            + "; the static gain and the slowest pole are extrapolated, record longer after the step",
            PiezoIdentWarning, stacklevel=4)


def step_section(fit: "StepFit") -> dict:
    """The MODEL.json section of a fitted :class:`StepFit` (:meth:`StepFit.section`)."""
    d = fit.dynamics_.to_dict()
    d.update({
        "static_gain": fit.static_gain_,
        "static_gain_std": fit.static_gain_std_,
        "static_gain_data": fit.static_gain_data_,
        "sample_time": fit.sample_time_s_,
        "orders": {"zeros": int(fit.n_zeros), "poles": int(fit.n_poles)},
        "delay_s": fit.delay_s_,
        "delay_std_s": fit.delay_std_s_,
        "delay_fitted": bool(fit.fit_delay),
        "dead_time_samples": int(fit.dead_time_samples_),
        "metrics": fit.metrics_.to_dict(),
        "uncertainty": {
            "gain_std": fit.gain_std_,
            "zeros_std": [u.to_list() for u in fit.zeros_std_],
            "poles_std": [u.to_list() for u in fit.poles_std_],
            "poorly_determined": list(fit.poorly_determined_),
            "covariance": fit.roots_covariance_,
        },
        "noise_std_um": fit.noise_std_um_,
        "noise_std_baseline_um": fit.noise_std_baseline_um_,
        "quantum_um": fit.quantum_um_,
        "steps": [dict(s.to_dict(), source=src) for src, st in zip(fit.sources_, fit.steps_) for s in st],
        "source": list(fit.sources_),
        "method": "output error on the ZOH-sampled model (sensor read before the new input), D(0) = 1 by construction",
    })
    if fit.misfit_ is not None:
        d["misfit"] = fit.misfit_
    if fit.not_converged_ is not None:
        d["not_converged"] = fit.not_converged_
    return d
