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
from piezo_ident.identify.dynamics.checks import check_poles_resolved
from piezo_ident.identify.dynamics.compressed import CompressedProblem, PoleBeyondRange, pole_beyond_range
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
    best = refine(starts, prob, lay, lo, hi, max_nfev)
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
    return Refinement(theta, converged=bool(best.status > 0), n_evaluations=int(best.nfev))


def refine(starts, prob: Problem, lay: Layout, lo: np.ndarray, hi: np.ndarray, max_nfev: int):
    """Nonlinear least squares from each start until two agree; the best ``OptimizeResult`` (or None).

    Raises
    ------
    OrdersNotSupported
        Only with :data:`CUT_BEYOND_RANGE` (off by default): when the best refinement certainly ends with a
        pole the sample time cannot resolve
        (:func:`pole_beyond_range`), found before every refinement ran to its end: the verdict the
        full refinements give (:class:`~piezo_ident.identify.dynamics.checks.OrdersNotSupported` from
        :func:`~piezo_ident.identify.dynamics.checks.check_poles_resolved`), for less work.
    """
    results: dict = {}
    cut = False                       # a refinement was stopped with a pole parameter beyond its range
    for k in range(len(starts)):
        if not cut and _agreed(results, k) >= 2:
            break
        results[k] = _refine_one(starts[k], prob, lay, lo, hi, max_nfev, stop_beyond_range=CUT_BEYOND_RANGE)
        cut = cut or isinstance(results[k], PoleBeyondRange)
    if cut:
        # every start was refined (a superset of those the loop without cuts refines): if one of the cut ones
        # is lower than every other result, the best ends with its pole beyond the range whatever the others do
        # (its cost only falls further; beyond the range, its pole parameter stays where it is)
        ts = prob.sample_time_s
        beyond = [(r.cost, r.theta if isinstance(r, PoleBeyondRange) else r.x) for r in results.values()
                  if r is not None and (isinstance(r, PoleBeyondRange) or pole_beyond_range(r.x, lay, ts))]
        rest = [r.cost for r in results.values() if r is not None and not isinstance(r, PoleBeyondRange)
                and not pole_beyond_range(r.x, lay, ts)]
        cost, theta = min(beyond, key=lambda b: b[0])
        if not rest or cost < min(rest) * (1.0 - AGREEMENT_RTOL):
            check_poles_resolved(lay.poles(np.clip(theta[: lay.np_], lo[: lay.np_], hi[: lay.np_])), ts, lay.np_)
        # undecided: the cut refinements to their end, then the same choice as without cuts
        for k, r in results.items():
            if isinstance(r, PoleBeyondRange):
                results[k] = _refine_one(starts[k], prob, lay, lo, hi, max_nfev, stop_beyond_range=False)
    best, agreed = None, 0
    for k in range(len(starts)):
        if agreed >= 2 or k not in results:
            break
        best, agreed = _better(best, agreed, results[k])
    return best


#: two refinements whose costs are this close (relative) reached the same optimum
AGREEMENT_RTOL = 1e-7
#: cut a refinement once a pole parameter is beyond its range (False, the default: every refinement to its end).
#: Off because its early verdict is the full search's only when the cut start lies among the starts the full
#: search refines before two agree, and when the transient window is not widened afterwards: neither is known
#: before the refinements end (a review built starts where the cut verdict refuses a candidate the full search
#: accepts).  On the embedded steps and the simulated plants of tests/test_dynamics_order_prune.py the two agree
#: to the last bit, for a few % less CPU; kept as an option for that measurement, not used by any command.
CUT_BEYOND_RANGE = False


def _better(best, agreed: int, res):
    """One step of the choice among refinements: ``(best, agreed)`` after ``res`` (None: it failed)."""
    if res is None:
        return best, agreed
    if best is not None and abs(res.cost - best.cost) <= AGREEMENT_RTOL * best.cost:
        agreed = max(agreed, 1) + 1
    if best is None or res.cost < best.cost - AGREEMENT_RTOL * best.cost:
        best, agreed = res, 1
    return best, agreed


def _agreed(results: dict, k: int) -> int:
    """How many of the refinements before ``k`` reached the best optimum (all of them complete)."""
    best, agreed = None, 0
    for j in range(k):
        best, agreed = _better(best, agreed, results[j])
    return agreed


def _refine_one(theta, prob: Problem, lay: Layout, lo, hi, max_nfev: int, stop_beyond_range: bool):
    """One refinement: its ``OptimizeResult``, None when it failed, or :class:`PoleBeyondRange` when cut."""
    from scipy.optimize import least_squares

    theta = np.clip(theta, lo + 1e-9, hi - 1e-9)
    small = CompressedProblem(prob, lay, stop_beyond_range=stop_beyond_range)
    try:
        # Levenberg-Marquardt (MINPACK): its QR needs no threaded LAPACK, which matters for
        # records of many steps; the pole range is kept by clipping inside the model
        # on n + 1 rows instead of the m fitted ones: the same iterates (module compressed)
        res = least_squares(small.residual, theta, jac=small.jacobian, x_scale="jac",
                            method="lm", max_nfev=max_nfev, xtol=1e-10, ftol=1e-10, gtol=1e-10)
    except PoleBeyondRange as cut:
        return cut
    except (ValueError, np.linalg.LinAlgError, FloatingPointError):
        return None
    if not np.all(np.isfinite(res.fun)):
        return None
    return res
