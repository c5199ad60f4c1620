"""Which orders of D(s), and whether an input delay, the step fit uses: chosen from the data by default.

The same search as the frequency-response and broadband fits (:mod:`piezo_ident.identify.dynamics.order_search`:
one logic for all): candidates ``(zeros, poles)`` up to ``MAX_STEP_POLES`` poles, level by level of
``zeros + poles``, fewer zeros first; each fitted by :class:`StepFit` and scored by the Bayesian information
criterion ``N ln(RSS / N) + p ln N`` on every sample.  The search ends one level after a candidate's residual
reached the noise level (``NOISE_RATIO_LIMIT`` times the sensor noise of the baseline before the steps,
quantisation included) without a lower BIC -- one level more than the frequency-response fits, because the
baseline's noise estimate is too coarse to tell a fast zero the BIC still sees (the paper's D_y: 1/2 is at
the noise level, 2/2 lower by 50) -- or after two levels without a lower BIC.  Among the candidates tried,
those within ``BIC_TIE`` of the lowest tie; of these the one with the fewest parameters, then the fewest
zeros, then without a delay, is chosen: a lightly damped mode (two poles) is never replaced by a pair of
zeros that merely shapes the response around it (the default 2/2 did that, with a spurious right-half-plane
zero).

The delay: with ``delay="auto"`` each order is also fitted with an input delay when the data show a dead time
(the output still within the noise at the first sample after each step,
:func:`~piezo_ident.identify.dynamics.checks.dead_time_samples`), and the delay is kept only when its BIC is
lower by more than ``BIC_TIE`` (one parameter more must pay for itself); ``"fit"`` always fits one, ``"none"``
never.  Given orders (``n_zeros`` and ``n_poles``) are fitted as asked, the delay decided the same way.

A long record (over ``ORDER_SEARCH_SAMPLES`` samples) is searched on its first samples (a few steps already
tell the order), and the chosen order is then fitted on everything.
"""

from __future__ import annotations

import warnings

import numpy as np

from piezo_ident.errors import FitError, InputError, PiezoIdentWarning
from piezo_ident.identify.dynamics.order_search import BIC_TIE, Candidate, order_grid, search_orders
from piezo_ident.identify.dynamics.records import as_step_records, first_samples
from piezo_ident.identify.dynamics.starts import StartCache
from piezo_ident.identify.dynamics.stepfit import StepFit

#: candidate orders go up to this many poles
MAX_STEP_POLES = 6
#: a residual RMS up to this multiple of the baseline's noise counts as the noise level (with a baseline of
#: 100 samples the noise estimate itself scatters by about 7 %: 1.15 is two of those plus what quantisation adds)
NOISE_RATIO_LIMIT = 1.15
#: the orders of a long record are searched on at most this many samples (49 steps of 1e6 samples: minutes)
ORDER_SEARCH_SAMPLES = 100_000
#: each candidate's refinement gets this evaluation budget; the chosen one is refitted with the full one when
#: it stopped there (candidates that need more are the ill-fitting ones: 3 s of a 8 s search went to one)
SEARCH_MAX_NFEV = 120
#: the delay modes
DELAY_MODES = ("auto", "fit", "none")


def choose_orders(data, n_zeros: int | None, n_poles: int | None, coupling: bool = False,
                  delay: str = "auto") -> tuple[StepFit, dict]:
    """The fit of the chosen orders (and delay) and the table of candidates it was chosen from.

    Parameters
    ----------
    data : as :meth:`StepFit.fit`
    n_zeros, n_poles : int or None
        Orders given by the user; those not given are chosen (module docstring).
    coupling : bool
        The data are a cross path (same search; recorded in the table).
    delay : {'auto', 'fit', 'none'}
        Whether to fit an input delay (module docstring).

    Returns
    -------
    fitter : StepFit
        Fitted on all the data.
    extra : dict
        ``{"order_selection": {...}}``: ``criterion``, ``chosen`` ``[z, p]``, ``delay`` (fitted or not),
        ``forced`` (the user gave both orders), ``noise_ratio_limit``, ``searched_samples`` and
        ``candidates`` (zeros, poles, delay, parameters, BIC, residual RMS, its ratio to the noise, at the
        noise level, error), the table ``--verbose`` prints.

    Raises
    ------
    InputError
        As :meth:`StepFit.fit` (no step, a step lost in the noise ...), an unknown delay mode.
    FitError
        No candidate could be fitted; OrdersNotSupported for orders the user gave.
    """
    if delay not in DELAY_MODES:
        raise InputError(f"the delay must be one of {', '.join(DELAY_MODES)}, not {delay!r}")
    records = as_step_records(data)
    forced = n_zeros is not None and n_poles is not None
    subset = None if forced else first_samples(records, ORDER_SEARCH_SAMPLES)
    search = _Search(subset or records, delay, strict=forced)
    try:
        if forced:
            chosen = search(int(n_zeros), int(n_poles))
            tried = [chosen]
            if chosen.error is not None:
                raise search.errors[(int(n_zeros), int(n_poles))]
        else:
            orders = order_grid(max(MAX_STEP_POLES, n_poles or 0), n_zeros, n_poles)
            chosen, tried = search_orders(orders, search, patience_at_noise=1)
    except InputError:
        if subset is None:
            raise
        # the first samples cut a step short: search on everything
        subset, search = None, _Search(records, delay, strict=forced)
        chosen, tried = search_orders(order_grid(max(MAX_STEP_POLES, n_poles or 0), n_zeros, n_poles), search,
                                      patience_at_noise=1)
    fitter, caught = chosen.payload
    use_delay = bool(fitter.fit_delay)
    if subset is not None or fitter.not_converged_ is not None:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            fitter = StepFit(chosen.n_zeros, chosen.n_poles, fit_delay=use_delay).fit(records)
    else:
        with warnings.catch_warnings(record=True) as later:
            warnings.simplefilter("always")
            fitter.complete()             # the candidates were ranked without their uncertainty
        caught = list(caught) + list(later)
    for w in caught:                      # the chosen fit's warnings (the other candidates' are dropped)
        if issubclass(w.category, PiezoIdentWarning):
            warnings.warn(w.message, w.category, stacklevel=3)
    table = [row for zp in search.order for row in search.rows[zp]]
    selection = {"criterion": "BIC", "chosen": [int(chosen.n_zeros), int(chosen.n_poles)], "delay": use_delay,
                 "forced": forced, "coupling": bool(coupling), "noise_ratio_limit": NOISE_RATIO_LIMIT,
                 "bic_tie": BIC_TIE, "searched_samples": int(sum(r.input_v.size for r in (subset or records))),
                 "candidates": table}
    return fitter, {"order_selection": selection}


class _Search:
    """``fit_one(z, p)`` of the order search: StepFit without and (when the mode says) with a delay."""

    def __init__(self, records, delay: str, strict: bool):
        self.records, self.delay, self.strict = records, delay, strict
        self.rows: dict = {}
        self.order: list = []
        self.errors: dict = {}
        self.dead_time = dead_time_of(records) if delay == "auto" else None
        self.starts = StartCache()             # every candidate's starting points share their common parts

    def _fit(self, z: int, p: int, fit_delay: bool):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            f = StepFit(z, p, fit_delay=fit_delay, max_nfev=400 if self.strict else SEARCH_MAX_NFEV).fit(
                self.records, starts=self.starts, uncertainty=False)
        return f, caught

    def _row(self, z, p, fit_delay, f=None, error=None) -> dict:
        row = {"zeros": z, "poles": p, "delay": bool(fit_delay)}
        if f is None:
            row["error"] = error
            return row
        base = float(np.hypot(f.noise_std_baseline_um_, f.quantum_um_ / np.sqrt(12.0)))
        ratio = f.metrics_.residual_rms_um / base if base > 0 else None
        row.update(n_parameters=int(f.metrics_.n_parameters), bic=float(f.bic()),
                   residual_rms_um=float(f.metrics_.residual_rms_um), noise_ratio=ratio,
                   at_noise_level=bool(ratio is not None and ratio <= NOISE_RATIO_LIMIT),
                   fit_percent=float(f.metrics_.fit_percent))
        if f.fit_delay:
            row["delay_s"] = float(f.delay_s_)
        return row

    def __call__(self, z: int, p: int) -> Candidate:
        self.order.append((z, p))
        self.rows[(z, p)] = rows = []
        fits = []
        variants = {"none": (False,), "fit": (True,), "auto": (False, True)}[self.delay]
        for fit_delay in variants:
            if fit_delay and self.delay == "auto" and self.dead_time < 2:
                break                               # the output moves at the first sample: no dead time to fit
            try:
                f, caught = self._fit(z, p, fit_delay)
            except FitError as exc:
                rows.append(self._row(z, p, fit_delay, error=str(exc)))
                self.errors[(z, p)] = exc
                continue
            rows.append(self._row(z, p, fit_delay, f))
            fits.append((f, caught, rows[-1]))
        if not fits:
            return Candidate(z, p, error=rows[-1]["error"] if rows else "no fit")
        # a delay must lower the BIC by more than a tie to be kept
        best = fits[0]
        for cand in fits[1:]:
            if cand[2]["bic"] < best[2]["bic"] - (BIC_TIE if not best[0].fit_delay else 0.0):
                best = cand
        f, caught, row = best
        row["chosen_variant"] = True
        return Candidate(z, p, row["n_parameters"], bic=row["bic"], residual_rms=row["residual_rms_um"],
                         noise_ratio=row["noise_ratio"], at_noise_level=row["at_noise_level"], payload=(f, caught),
                         delay=bool(f.fit_delay))


def dead_time_of(records) -> int:
    """The dead time of step records in samples (:func:`~piezo_ident.identify.dynamics.checks.dead_time_samples`)."""
    from piezo_ident.identify.dynamics.checks import check_step_sizes, dead_time_samples
    from piezo_ident.identify.dynamics.rows import Problem

    prob = Problem.from_records(records)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)     # the fits say it again
        noise, q = check_step_sizes(prob)
    return dead_time_samples(prob, noise, q)


def candidates_text(selection: dict, rms_label: str = "RMS nm", rms_scale: float = 1e3,
                    ratio_label: str = "/noise") -> str:
    """The candidates table of an order selection, one line per fitted variant (for ``--verbose``).

    ``selection`` is an ``order_selection`` section: ``chosen`` ``[z, p]``, ``delay`` and ``candidates`` rows
    (``zeros``, ``poles``, ``delay``, ``n_parameters``, ``bic``, ``residual_rms_um`` or ``residual_rms``,
    ``noise_ratio``, ``error``); ``rms_scale`` converts the residual RMS to ``rms_label``; ``ratio_label`` heads
    the ``noise_ratio`` column (for a broadband record it is the residual-input correlation over its expected
    value, not a residual over the noise).
    """
    lines = ["  orders tried (BIC: lower is better; * chosen):",
             f"    {'zeros':>5} {'poles':>5} {'delay':>9} {'params':>6} {'BIC':>12} {rms_label:>10} {ratio_label:>7}"]
    chosen = selection.get("chosen")
    marked = False
    for row in selection.get("candidates", []):
        here = [row.get("zeros"), row.get("poles")] == chosen and "error" not in row and \
            bool(row.get("delay", selection.get("delay"))) == bool(selection.get("delay"))
        mark = "*" if here and not marked else " "
        marked = marked or here
        if "delay" not in row:
            delay = "fitted"
        else:
            delay = (f"{row['delay_s'] * 1e3:.3g} ms" if row.get("delay") and "delay_s" in row
                     else ("fitted" if row.get("delay") else "none"))
        if "error" in row:
            lines.append(f"  {mark} {row['zeros']:>5} {row['poles']:>5} {delay:>9}  not fitted: {row['error']}")
            continue
        ratio = row.get("noise_ratio")
        rms = row.get("residual_rms_um", row.get("residual_rms"))
        lines.append(f"  {mark} {row['zeros']:>5} {row['poles']:>5} {delay:>9} {row['n_parameters']:>6} "
                     f"{row['bic']:>12.1f} {'' if rms is None else f'{rms * rms_scale:.3g}':>10} "
                     f"{'' if ratio is None else f'{ratio:.2f}':>7}")
    return "\n".join(lines)
