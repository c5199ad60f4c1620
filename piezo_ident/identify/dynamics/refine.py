"""From the starting points to the best parameters: nonlinear least squares, and whether they converged.

The best few starts (:func:`piezo_ident.identify.dynamics.starts.ranked_starts`) are refined by
``scipy.optimize.least_squares`` (Levenberg-Marquardt) on the output error of all parameters jointly
until two agree; the rows were chosen from a rough time constant, so when the fitted slowest pole is
slower the transient window is widened and the best result refined again.  The optimiser's status is
kept: a refinement that stopped at its evaluation budget is not an optimum, and the fitter says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import FitError
from piezo_ident.identify.dynamics.compressed import CompressedProblem
from piezo_ident.identify.dynamics.layout import Layout
from piezo_ident.identify.dynamics.rows import Problem, resolved_for, tau_samples
from piezo_ident.identify.dynamics.starts import StartCache, ranked_starts


@dataclass(frozen=True)
class Refinement:
    """The best parameters found and how the optimiser stopped.

    Attributes
    ----------
    theta : ndarray, shape (lay.size,)
        The parameters, pole parameters clipped to their range.
    converged : bool
        The optimiser met its tolerances; False when it stopped at ``max_nfev`` evaluations
        (``scipy.optimize.least_squares`` status 0).
    n_evaluations : int
        Residual evaluations of the final refinement.
    """

    theta: np.ndarray
    converged: bool
    n_evaluations: int

    def not_converged(self, lay: Layout, fit_percent: float, max_nfev: int) -> str | None:
        """What to tell the user when the refinement did not converge (None when it did)."""
        if self.converged:
            return None
        return (f"the least-squares refinement of D(s) ({lay.nz} zeros, {lay.np_} poles) stopped at its budget of "
                f"{max_nfev} evaluations of the model before converging (fit {fit_percent:.2f} %): the zeros and poles "
                "may be off the best fit and their standard deviations unreliable; try fewer zeros/poles, a longer or "
                f"cleaner step recording, or from Python StepFit(max_nfev={2 * max_nfev})")


def estimate(prob: Problem, lay: Layout, lo: np.ndarray, hi: np.ndarray, omega_lo: float, omega_hi: float, *,
             n_starts: int, max_nfev: int, delay_starts=(0.0,), cache: StartCache | None = None) -> Refinement:
    """Rank the starts, refine the best, widen the transient window if the fit is slower, refine again.

    ``prob`` must have its rows set; they are rebuilt (``prob.set_rows``) when the window is widened.
    ``cache``: the starts' shared parts (:class:`~piezo_ident.identify.dynamics.starts.StartCache`).

    Raises
    ------
    FitError
        No start, or every refinement failed.
    """
    npl = lay.np_
    starts = ranked_starts(prob, lay, lo, hi, omega_lo, omega_hi, n_starts, delay_starts, cache)
    nested = []
    if cache is not None and not lay.n_delay:
        # an order search: the smaller orders' optima first (nested: as good at least).  Not with a delay: its
        # cost is flat along the delay, and from there the refinements ran to their budget without agreeing
        nested = cache.nested_starts(lay, lo, hi, prob.sample_time_s)
    # the nested starts begin in one basin and agree easily: at least one fresh start must be tried too
    best = refine(nested + starts, prob, lay, lo, hi, max_nfev, min_tried=len(nested) + 1 if nested else 0)
    if best is None:
        raise FitError("the output-error refinement of D(s) failed from every starting point")
    # the rows were chosen from a rough time constant; if the fit is slower, resolve more and refine
    resolved = resolved_for(tau_samples(lay.poles(np.clip(best.x[:npl], lo[:npl], hi[:npl])), prob.sample_time_s),
                            prob.n_steps)
    if resolved > prob.resolved:
        prob.set_rows(resolved)
        again = refine([best.x], prob, lay, lo, hi, max_nfev)
        if again is None:
            raise FitError("the output-error refinement of D(s) failed on the longer transient window")
        best = again
    theta = best.x.copy()
    theta[:npl] = np.clip(theta[:npl], lo[:npl], hi[:npl])
    if lay.n_delay:
        theta[lay.delay_slice] = lay.delay_samples(theta)     # the folded value itself
    if cache is not None:
        cache.remember(lay, theta)
    return Refinement(theta, converged=bool(best.status > 0), n_evaluations=int(best.nfev))


def refine(starts, prob: Problem, lay: Layout, lo: np.ndarray, hi: np.ndarray, max_nfev: int,
           min_tried: int = 0):
    """Nonlinear least squares from each start until two agree (and at least ``min_tried`` were tried); the best
    ``OptimizeResult`` (or None)."""
    best, agreed = None, 0
    for tried, theta in enumerate(starts):
        if agreed >= 2 and tried >= min_tried:    # two starts reached the same optimum: not a local accident
            break
        best, agreed = _better(best, agreed, _refine_one(theta, prob, lay, lo, hi, max_nfev))
    return best


#: two refinements whose costs are this close (relative) reached the same optimum
AGREEMENT_RTOL = 1e-7


def _better(best, agreed: int, res):
    """One step of the choice among refinements: ``(best, agreed)`` after ``res`` (None: it failed)."""
    if res is None:
        return best, agreed
    if best is not None and abs(res.cost - best.cost) <= AGREEMENT_RTOL * best.cost:
        agreed = max(agreed, 1) + 1
    if best is None or res.cost < best.cost - AGREEMENT_RTOL * best.cost:
        best, agreed = res, 1
    return best, agreed


def _refine_one(theta, prob: Problem, lay: Layout, lo, hi, max_nfev: int):
    """One refinement: its ``OptimizeResult``, or None when it failed."""
    from scipy.optimize import least_squares

    theta = np.clip(theta, lo + 1e-9, hi - 1e-9)
    small = CompressedProblem(prob, lay)
    try:
        # Levenberg-Marquardt (MINPACK): its QR needs no threaded LAPACK, which matters for
        # records of many steps; the pole range is kept by clipping inside the model
        # on n + 1 rows instead of the m fitted ones: the same iterates (module compressed)
        res = least_squares(small.residual, theta, jac=small.jacobian, x_scale="jac",
                            method="lm", max_nfev=max_nfev, xtol=1e-10, ftol=1e-10, gtol=1e-10)
    except (ValueError, np.linalg.LinAlgError, FloatingPointError):
        return None
    if not np.all(np.isfinite(res.fun)):
        return None
    return res
