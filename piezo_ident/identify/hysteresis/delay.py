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
from piezo_ident.identify.hysteresis.bank import regressors, sample_rows
from piezo_ident.identify.hysteresis.checks import reversals
from piezo_ident.models.hysteresis import PIModel

#: ``delay="auto"`` warns when delays more than 2 samples apart all leave a residual within this
#: relative margin of the best one (the real Model_Vi_Do.dat: 1 to 6 samples within 1 %).
DELAY_AMBIGUITY_RTOL = 0.01


def range_basis(a: np.ndarray) -> np.ndarray:
    """Orthonormal basis of the numerical range of ``a`` (a fine operator grid has nearly collinear
    columns; a plain QR would add arbitrary directions for them)."""
    a = a / np.maximum(np.linalg.norm(a, axis=0), 1e-300)
    gram = a.T @ a
    vals, vecs = np.linalg.eigh(gram)
    keep = vals > 1e-20 * vals[-1]
    return (a @ vecs[:, keep]) / np.sqrt(vals[keep])


def projection_sse(a: np.ndarray, target: np.ndarray) -> float:
    """Residual sum of squares of the least-squares fit of ``target`` by the columns of ``a``."""
    basis = range_basis(a)
    res = target - basis @ (basis.T @ target)
    return float(res @ res)


def scan_u_prev(u, y, grid, filt, rows, delay, target=None) -> tuple[float, float]:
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
        phi, _, _ = regressors(u, grid, q0, filt, rows)
        sse = projection_sse(np.column_stack([phi, np.ones(rows.size)]), target)
        if sse < best_sse * (1 - 1e-9):
            best_sse, u_prev = sse, float(q0)
    return best_sse, u_prev


def scan_delay(u, y, grid, filt, rows, max_delay, delay="auto"):
    """The delay and the starting u_prev: returns ``(delay, u_prev, delay_range)``.

    ``delay_range`` is ``(lo, hi)``, the delays within :data:`DELAY_AMBIGUITY_RTOL` of the best
    residual (None for a given delay).  The delays are scored with the u_prev scanned at delay 0,
    not with an arbitrary guess: the start-up mismatch a wrong initial state leaves is what the
    delay would otherwise be chosen to absorb (an exact, noise-free PI recording starting off its
    loop came out 19 samples late).  u_prev is then scanned again at the chosen delay.
    """
    if delay != "auto":
        d = int(delay)
        return d, scan_u_prev(u, y, grid, filt, rows, d)[1], None
    u_prev = scan_u_prev(u, y, grid, filt, rows, 0)[1]
    # Every candidate is scored on the SAME output samples (the regressors move, not the target):
    # shifting the target instead compares residuals over different noise samples, whose spread
    # (about sqrt(2 / rows) of the residual) then decides the delay.
    target_rows = rows + max_delay
    t = y[target_rows]
    ones = np.ones(rows.size)
    sse = np.array([projection_sse(np.column_stack([regressors(u, grid, u_prev, filt, target_rows - d)[0], ones]), t)
                    for d in range(max_delay + 1)])
    n_params = grid.size + 1
    # the shortest delay whose residual is within 4 noise variances of the best: where the data
    # hardly tell delays apart (slow input, low signal-to-noise), do not chase the noise
    sigma2 = sse.min() / max(rows.size - n_params, 1)
    d = int(np.flatnonzero(sse <= sse.min() + 4.0 * sigma2)[0])
    close = np.flatnonzero(sse <= (1.0 + DELAY_AMBIGUITY_RTOL) * sse.min())
    delay_range = (int(close[0]), int(close[-1]))
    return d, (u_prev if d == 0 else scan_u_prev(u, y, grid, filt, rows, d)[1]), delay_range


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


def best_u_prev(u, y, first, filt, model: PIModel, max_rows: int) -> float:
    """1-D search of the initial-state parameter with everything else fixed (for held-out data)."""
    from scipy.optimize import minimize_scalar

    d = model.delay_samples
    rows = sample_rows(u.size, first, d, max_rows)
    target = y[rows + d]

    def sse(q0):
        phi, _, _ = regressors(u, model.radii, q0, filt, rows)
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
