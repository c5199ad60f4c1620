"""Which orders of D(s) to fit: the paper's 2/2, BIC among candidates, and the check for a third pole.

A direct path is fitted with 2 zeros and 2 poles (paper eq. 8) unless the user gives the orders; when
the data cannot support the default (a first-order device, say) the orders are chosen by the Bayesian
information criterion among ``COUPLING_ORDER_CANDIDATES``, with a warning.  A coupling path (a few % of
the range, often too small against the noise to support 2/2) has its orders chosen by BIC.  A default
2/2 fit is compared with ``HIGHER_ORDER_CANDIDATES`` and the user is told when one is clearly better.
"""

from __future__ import annotations

import warnings

from piezo_ident.errors import FitError, InputError, PiezoIdentWarning
from piezo_ident.identify.dynamics.checks import OrdersNotSupported
from piezo_ident.identify.dynamics.records import as_step_records, first_samples
from piezo_ident.identify.dynamics.stepfit import StepFit

#: higher orders a direct path's default 2/2 fit is compared with (the lower ones show as poorly determined roots)
HIGHER_ORDER_CANDIDATES = ((0, 3), (1, 3))
#: a BIC this much lower is very strong evidence for the other order (Kass and Raftery, 1995)
BIC_MARGIN = 10.0
#: the higher-order check fits its candidates on at most this many samples (the first steps of a long
#: step train): 49 steps of 1e6 samples took 21 s for a check whose verdict a few steps already give
HIGHER_ORDER_CHECK_SAMPLES = 100_000
#: candidate orders (zeros, poles) for a coupling path when none are given
COUPLING_ORDER_CANDIDATES = ((0, 1), (0, 2), (1, 2), (2, 2))


def choose_orders(data, n_zeros: int | None, n_poles: int | None, coupling: bool) -> tuple[StepFit, dict]:
    """The fit of the chosen orders and what to add to its section about the choice.

    Parameters
    ----------
    data : as :meth:`StepFit.fit`
    n_zeros, n_poles : int or None
        Orders given by the user (None: chosen here, see the module docstring).
    coupling : bool
        The data are a cross path.

    Returns
    -------
    fitter : StepFit
        Fitted.
    extra : dict
        ``{"order_selection": ...}`` when the orders were chosen by BIC, ``{"order_check": ...}``
        when a higher order is clearly better than the default 2/2, else empty.

    Raises
    ------
    InputError, FitError
        As :meth:`StepFit.fit`; OrdersNotSupported for orders the user gave.
    """
    if coupling and (n_zeros is None or n_poles is None):
        fitter, chosen = select_orders(data, n_zeros, n_poles)
        return fitter, {"order_selection": chosen}
    try:
        fitter = StepFit(2 if n_zeros is None else n_zeros, 2 if n_poles is None else n_poles).fit(data)
    except OrdersNotSupported as exc:
        # the default 2/2 is the paper's structure, not the user's choice: a first-order device often
        # cannot support it (a second pole beyond what the sample time resolves); choose a lower order
        if coupling or n_zeros is not None or n_poles is not None:
            raise
        fitter, chosen = select_orders(data, None, None)
        z, p = chosen["chosen"]
        warnings.warn(f"the default orders 2/2 do not fit these data ({exc}); the orders were chosen by BIC "
                      f"among {', '.join(f'{a}/{b}' for a, b in COUPLING_ORDER_CANDIDATES)}: {z} zero"
                      f"{'' if z == 1 else 's'} and {p} pole{'' if p == 1 else 's'} (give --zeros and --poles "
                      f"to fix them)", PiezoIdentWarning, stacklevel=3)
        return fitter, {"order_selection": chosen}
    if not coupling and n_zeros is None and n_poles is None:
        better = higher_order_check(data, fitter)
        if better is not None:
            return fitter, {"order_check": better}
    return fitter, {}


def select_orders(data, n_zeros: int | None, n_poles: int | None) -> tuple[StepFit, dict]:
    """Fit the candidate orders allowed by the given ones; the fit of lowest BIC and the table of candidates.

    The chosen fit's warnings are re-issued (the other candidates' are dropped).
    """
    cands = [(z, p) for z, p in COUPLING_ORDER_CANDIDATES
             if (n_zeros is None or z == n_zeros) and (n_poles is None or p == n_poles)]
    if not cands:
        cands = [(n_zeros if n_zeros is not None else 0, n_poles if n_poles is not None else 2)]
    results = []
    errors = []
    for z, p in cands:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                f = StepFit(z, p).fit(data)
            except FitError as exc:
                errors.append(str(exc))
                continue
        results.append((f.bic(), z, p, f, caught))
    if not results:
        raise FitError(errors[0] if errors else "no order could be fitted")
    results.sort(key=lambda r: r[0])
    bic, z, p, f, caught = results[0]
    for w in caught:
        if issubclass(w.category, PiezoIdentWarning):
            warnings.warn(w.message, w.category, stacklevel=4)
    chosen = {"criterion": "BIC", "chosen": [z, p],
              "candidates": [{"zeros": rz, "poles": rp, "bic": rb} for rb, rz, rp, _, _ in results]}
    return f, chosen


def higher_order_check(data, fitter: StepFit) -> dict | None:
    """Fit ``HIGHER_ORDER_CANDIDATES`` beside the default 2/2 and warn when one is clearly better.

    A third pole (a second mechanical mode, an amplifier pole) fitted with 2/2 often comes
    out as a pair of complex right-half-plane zeros with a residual at the noise level; the
    full IMC design then keeps them as an all-pass and asks for far more voltage than the
    device needs.  The default stays 2/2 (the paper's structure); the user is told which
    orders the data prefer.  On a long record (over ``HIGHER_ORDER_CHECK_SAMPLES``) the
    candidates are fitted on its first samples, against a 2/2 fit of the same samples.

    Returns
    -------
    dict or None
        ``{"criterion": "BIC", "suggested": [z, p], "candidates": [...]}`` when a candidate's BIC is
        more than ``BIC_MARGIN`` below the 2/2 fit's (a warning was issued), else None.
    """
    base, data = fitter.bic(), as_step_records(data, fitter.sample_time_s_)
    subset = first_samples(data, HIGHER_ORDER_CHECK_SAMPLES)
    if subset is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PiezoIdentWarning)
            try:
                base, data = StepFit(fitter.n_zeros, fitter.n_poles).fit(subset).bic(), subset
            except (FitError, InputError):
                pass                                   # the subset cut a step short: check on everything
    cands = []
    for z, p in HIGHER_ORDER_CANDIDATES:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PiezoIdentWarning)
            try:
                f = StepFit(z, p).fit(data)
            except (FitError, InputError):
                continue
        cands.append({"zeros": z, "poles": p, "bic": f.bic()})
    if not cands:
        return None
    best = min(cands, key=lambda c: c["bic"])
    if not best["bic"] < base - BIC_MARGIN:
        return None
    z, p = best["zeros"], best["poles"]
    warnings.warn(f"the data prefer {z} zero{'' if z == 1 else 's'} and {p} poles to the default 2/2 (BIC lower by "
                  f"{base - best['bic']:.0f}); the 2/2 fit may stand in for the extra pole with spurious zeros that the "
                  f"IMC design then keeps: rerun with --zeros {z} --poles {p}", PiezoIdentWarning, stacklevel=4)
    return {"criterion": "BIC", "suggested": [z, p], "default_bic": base,
            "candidates": cands}
