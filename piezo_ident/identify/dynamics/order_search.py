"""Order selection of the dynamics fits: candidate orders, BIC, the noise-level stop and the tie rule."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from piezo_ident.errors import FitError

#: BIC differences below this are a tie ("not worth more than a bare mention", Kass and Raftery 1995)
BIC_TIE = 2.0


@dataclass
class Candidate:
    """One candidate order of an order search: its criterion, its residual against the noise, or why it failed.

    ``noise_ratio`` is the residual RMS over the noise level estimated independently of the model
    (1 for a residual that is noise alone); ``at_noise_level`` says whether it passed that test.
    """

    n_zeros: int
    n_poles: int
    n_parameters: int = 0
    bic: float | None = None
    residual_rms: float | None = None
    noise_ratio: float | None = None
    at_noise_level: bool = False
    error: str | None = None
    payload: object = field(default=None, repr=False, compare=False)
    delay: bool = False          # an input delay fitted that the other candidates may lack (step fit)

    def to_dict(self) -> dict:
        out = {"zeros": int(self.n_zeros), "poles": int(self.n_poles), "n_parameters": int(self.n_parameters)}
        for key in ("bic", "residual_rms", "noise_ratio"):
            v = getattr(self, key)
            out[key] = float(v) if v is not None and np.isfinite(v) else None
        out["at_noise_level"] = bool(self.at_noise_level)
        if self.error is not None:
            out["error"] = self.error
        return out


def bic(cost: float, n_residuals: int, n_parameters: int) -> float:
    """Bayesian information criterion ``N ln(RSS / N) + p ln N`` (Gaussian errors of unknown variance)."""
    return float(n_residuals * np.log(max(cost, 1e-300) / n_residuals) + n_parameters * np.log(n_residuals))


def order_grid(max_poles: int, n_zeros: int | None = None, n_poles: int | None = None) -> list[tuple[int, int]]:
    """Candidate ``(zeros, poles)`` in search order: fewer parameters first, then fewer zeros (more poles).

    ``n_zeros`` or ``n_poles`` fix that part of the order.
    """
    poles = [n_poles] if n_poles is not None else range(1, max_poles + 1)
    out = [(z, p) for p in poles for z in range(p + 1) if n_zeros is None or z == n_zeros]
    return sorted(out, key=lambda zp: (zp[0] + zp[1], zp[0]))


def search_orders(orders, fit_one, *, patience: int = 2, patience_at_noise: int = 0) -> tuple[Candidate, list[Candidate]]:
    """Fit candidate orders level by level (``zeros + poles``) and choose one by BIC.

    Parameters
    ----------
    orders : list of (int, int)
        From :func:`order_grid`.
    fit_one : callable
        ``fit_one(n_zeros, n_poles) -> Candidate`` (``error`` set when that order cannot be fitted).
    patience : int
        The search also ends after this many levels without a BIC below the best one so far.
    patience_at_noise : int
        Once a candidate's residual is at the noise level, the search ends after this many more levels
        without a lower BIC (0: at the end of that level).

    Returns
    -------
    chosen, tried : Candidate, list of Candidate

    Notes
    -----
    The search ends after the first level at which a candidate's residual is at the noise level
    (a higher order can only fit the noise), or ``patience_at_noise`` levels later when a noise
    estimate is too coarse to tell a missing fast zero (the step fit's, from its baseline).  Among the candidates tried, those within
    :data:`BIC_TIE` of the lowest BIC tie; of these the one with the fewest parameters is chosen,
    then the one with the fewest zeros: a lightly damped mode (two poles) is preferred to a pair of
    zeros that merely shapes the response around it.
    """
    tried: list[Candidate] = []
    levels: dict[int, list] = {}
    for zp in orders:
        levels.setdefault(zp[0] + zp[1], []).append(zp)
    best, stale, noise_reached = np.inf, 0, False
    for level in sorted(levels):
        here = [fit_one(z, p) for z, p in levels[level]]
        tried += here
        ok = [c for c in here if c.error is None]
        level_best = min((c.bic for c in ok), default=np.inf)
        if any(c.at_noise_level for c in ok):
            if patience_at_noise == 0:
                break
            noise_reached = True
        if level_best < best - BIC_TIE:
            best, stale = level_best, 0
        else:
            stale += 1
            if stale >= patience and np.isfinite(best):
                break
        if noise_reached and stale >= patience_at_noise:
            break
    return choose_candidate(tried), tried


def choose_candidate(tried: list) -> Candidate:
    """The lowest BIC; among those within :data:`BIC_TIE` of it, the fewest parameters, then the fewest zeros,
    then no delay (a fast pole before a delay the other candidates do without)."""
    ok = [c for c in tried if c.error is None]
    if not ok:
        reasons = "; ".join(sorted({c.error for c in tried if c.error}))
        raise FitError(f"no candidate order could be fitted ({reasons})")
    lowest = min(c.bic for c in ok)
    tied = [c for c in ok if c.bic <= lowest + BIC_TIE]
    return min(tied, key=lambda c: (c.n_parameters, c.n_zeros, c.delay))
