"""The radii of the PI model by variable projection, from several starts, with swap moves.

An outer nonlinear least-squares search (scipy ``least_squares``, trust-region reflective) over the
radius gaps (``r_1 = 0``, ``r_{k+1} - r_k >= delta``, the top radius kept a little inside the
input's half span) and the initial-state parameter ``u_prev``, with the weights solved exactly
inside (unconstrained least squares during the search, Kaufman's Jacobian, the play-operator
derivatives tracked by the compiled kernel).  The radius problem has local minima, so it starts
from the uniform grid over the input range and from two data-driven grids (forward selection on a
fine grid; equal-weight quantiles of a non-negative fine-grid fit), keeps the best, and then tries
"swap" moves (the least useful operator moved to the best place on a fine grid).

Long records: the search runs on at most ``search_samples`` samples (at least two input cycles)
and ``search_rows`` evenly spaced rows of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import FitError
from piezo_ident.identify.hysteresis.bank import initial_state, regressors, sample_rows, stepped_samples
from piezo_ident.identify.hysteresis.checks import turning_points
from piezo_ident.identify.hysteresis.delay import cholesky, cholesky_solve, scan_delay
from piezo_ident.identify.hysteresis.memory import wiped_sample


@dataclass(frozen=True)
class RadiiSearch:
    """What :func:`search_radii` found.

    Attributes
    ----------
    radii : numpy.ndarray, shape (n,)
        Ascending, ``radii[0] == 0``, in V.
    u_prev : float
        The initial-state parameter, in V (see :func:`piezo_ident.identify.hysteresis.bank.initial_state`).
    delay_samples : int
    delay_range : (int, int) or None
        The delays that fit about as well (``delay='auto'`` only).
    converged : bool
        Whether the last solve of the search met its tolerances (not its evaluation budget).
    evaluations : int
        Residual evaluations of the whole search.
    """

    radii: np.ndarray
    u_prev: float
    delay_samples: int
    delay_range: tuple[int, int] | None
    converged: bool = True
    evaluations: int = 0

    def record(self) -> dict:
        """The search's outcome, as plain JSON values (for the model file's ``fit.solver``)."""
        return {"method": "scipy least_squares (trf), variable projection", "converged": bool(self.converged),
                "evaluations": int(self.evaluations)}


def search_end(u: np.ndarray, first: int, search_samples: int) -> int:
    """End of the stretch the radii search runs on: at most ``search_samples`` samples, but at least
    two full input cycles when the record has them (the kernel runs over every sample up to it)."""
    if u.size - first <= search_samples:
        return u.size
    turns = turning_points(u[first:], 0.05 * float(np.ptp(u[first:])))
    end = first + search_samples
    if len(turns) >= 5:
        end = max(end, first + turns[4] + 1)
    return int(min(u.size, end))


def search_radii(u, y, first, filt, n, max_delay, *, delay="auto", search_rows=5_000, search_samples=100_000,
                 max_iterations=60, swap_passes=2, mask=None, scans: dict | None = None) -> RadiiSearch:
    """Variable projection over the radius gaps (and u_prev), after the delay scan.

    Parameters
    ----------
    u, y : numpy.ndarray, shape (N,)
        Input in V and measured output in µm.
    first : int
        First fitted sample.
    filt : tuple
        The sensor filter (:func:`piezo_ident.identify.hysteresis.bank.sensor_filter`).
    n : int
        Number of operators.
    max_delay : int
        Longest delay scanned (samples), or the given delay.
    delay : 'auto' or int
    search_rows, search_samples, max_iterations, swap_passes : int
        See :class:`piezo_ident.identify.hysteresis.PIFit`.
    mask : numpy.ndarray of bool, shape (N,), optional
        Only these samples are fitted (training cycles).
    scans : dict, optional
        For several calls on the same data, filter and mask: keeps the delay and the starting
        u_prev found with each scanning grid (they depend on nothing else, and candidates up to
        n = 10 share one grid).

    Returns
    -------
    RadiiSearch
    """
    from scipy.optimize import least_squares

    end = search_end(u, first, search_samples)
    rows = sample_rows(end, first, max_delay, search_rows, mask)
    radii = initial_radii(u, n)
    h0 = 0.5 * float(np.ptp(u))
    r_max = top_radius(u, n)
    # the delay is scanned with a fine uniform grid of operators, flexible enough to fit any loop
    # of the data, so that wrong starting radii do not pass for a delay
    grid = np.linspace(0.0, r_max, max(4 * n, 40))
    # from this row on the input has wiped every grid operator's memory of the time before the recording
    wiped = wiped_sample(u, r_max)
    if n == 1:
        d, _, d_range = scan_delay(u, y, grid, filt, rows, max_delay, delay, wiped)
        return RadiiSearch(radii, float(u[0]), d, d_range)
    key = (grid.tobytes(), rows.tobytes())
    if scans is None or key not in scans:
        banks: dict = {}
        d, u_prev, d_range = scan_delay(u, y, grid, filt, rows, max_delay, delay, wiped, banks)
        # the grid's regressors at the u_prev found (the density start's fine grid is this grid)
        scan = (d, u_prev, d_range, banks.get(initial_state(float(u[0]), grid, u_prev)[0].tobytes()))
        if scans is not None:
            scans[key] = scan
    else:
        scan = scans[key]
    d, u_prev, d_range, grid_phi = scan
    target = y[rows + d]
    # the search's banks step only where they must (without a sensor model: the rows and the turning points)
    u_s, rows_s = stepped_samples(u, rows, filt)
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
        g = np.diff(np.concatenate([[0.0], spread(np.sort(r_free), delta, r_max)]))
        return np.clip(np.append(g, q0), lb, ub)

    def unpack(x):
        r = np.concatenate([[0.0], np.cumsum(x[: n - 1])])
        return r, float(x[n - 1])

    # The regressors and their derivatives come from one pass of the bank (the derivatives cost it about
    # twice the regressors alone): least_squares asks for the Jacobian at the points it accepts, nearly
    # every point it tries, and always right after their residual.
    last: dict = {}

    def residual(x):
        key = x.tobytes()
        if last.get("key") != key:
            r, q0 = unpack(x)
            a, d_r, d_q = regressors(u_s, r, q0, filt, rows_s, derivatives=True, ones=True)
            col = np.linalg.norm(a, axis=0)
            col[col == 0] = 1.0
            a_s = a / col
            gram = a_s.T @ a_s
            gram[np.diag_indices_from(gram)] += 1e-9 * np.trace(gram) / gram.shape[0]
            cho = cholesky(gram, lower=False)
            if cho is None:
                raise FitError("the regressors of the radii search are linearly dependent")
            coef = cholesky_solve(cho, a_s.T @ target, lower=False) / col
            over = r[-1] - r_max
            res = np.append(a @ coef - target, penalty * max(over, 0.0))
            last.clear()
            last.update(key=key, res=res, a_s=a_s, cho=cho, w=coef[:n], over=over, d_r=d_r, d_q=d_q)
        return last["res"]

    def jacobian(x):
        residual(x)
        if "jac" not in last:
            w, a_s, cho, d_r, d_q = last["w"], last["a_s"], last["cho"], last["d_r"], last["d_q"]
            # d(A w)/d r_k = w_k d_r[:, k];  r_k = sum_{j<k} g_j
            dr_cols = d_r * w
            g = np.cumsum(dr_cols[:, ::-1], axis=1)[:, ::-1][:, 1:]
            g = np.column_stack([g, d_q @ w])
            # Kaufman's variable-projection Jacobian: (I - P_A) d(A w)/d theta
            jac = g - a_s @ cholesky_solve(cho, a_s.T @ g, lower=False)
            pen_row = np.zeros(n_x)
            if last["over"] > 0:
                pen_row[: n - 1] = penalty
            last["jac"] = np.vstack([jac, pen_row])
        return last["jac"]

    # stop when a step improves the sum of squares by less than 1 % of one noise variance (the cost is
    # about rows / 2 noise variances): far below what the data resolve
    ftol = 0.01 / rows.size

    def solve(x_start, max_nfev):
        return least_squares(residual, x_start, jac=jacobian,
                             bounds=(lb, ub), method="trf", tr_solver="lsmr", x_scale="jac",
                             max_nfev=max_nfev, ftol=ftol, xtol=1e-8, gtol=1e-8)

    # a short run from every start (the uniform grid first), then the best one to convergence
    starts = [radii[1:], greedy_start(u, y, rows, d, u_prev, filt, n, r_max),
              density_start(u, y, rows, d, u_prev, filt, n, r_max, grid_phi=(grid, grid_phi))]
    best = None
    evaluations = 0
    for start in starts:
        sol = solve(to_x(start, u_prev), max(5, max_iterations // 6))
        evaluations += sol.nfev
        if best is None or sol.cost < best.cost:
            best = sol
    if best.status == 0:        # stopped by the evaluation budget, not converged
        best = solve(best.x, max_iterations)
        evaluations += best.nfev
    # swap moves: a radius stuck where it does little cannot cross the others to where it is
    # needed, so move the least useful operator to the best place on a fine grid and re-polish
    fine = np.linspace(0.0, r_max, max(8 * n, 80) + 1)[1:]
    for _ in range(swap_passes):
        r, q0 = unpack(best.x)
        phi_cur = regressors(u_s, r, q0, filt, rows_s)
        phi_fine = regressors(u_s, fine, q0, filt, rows_s)
        i_out, j_in = swap_candidate(phi_cur, phi_fine, target)
        if i_out is None:
            break
        r_new = np.append(np.delete(r[1:], i_out - 1), fine[j_in])
        sol = solve(to_x(r_new, q0), max(5, max_iterations // 3))
        evaluations += sol.nfev
        if sol.cost < best.cost * (1.0 - 1e-6):
            best = sol
        else:
            break
    if best.status == 0:        # a swap that gained but stopped at its budget: polish it
        best = solve(best.x, max_iterations)
        evaluations += best.nfev
    if not np.isfinite(best.cost):
        raise FitError("the radii search of the hysteresis fit ended on a non-finite residual; "
                       "check the recording for extreme values")
    radii, u_prev = unpack(best.x)
    return RadiiSearch(radii, u_prev, d, d_range, converged=best.status > 0, evaluations=evaluations)


def top_radius(u: np.ndarray, n: int) -> float:
    """The largest radius the search of ``n`` radii allows (the penalty's threshold) and the delay grid's top.

    ``h (1 - 0.5 / max(n, 10))`` with h the input's half span: every operator still moves at the input's
    turning points.
    """
    return 0.5 * float(np.ptp(u)) * (1.0 - 0.5 / max(n, 10))


def initial_radii(u: np.ndarray, n: int) -> np.ndarray:
    """The uniform starting grid ``0, h/n, ..., (n-1) h/n`` over the input's half span h."""
    half_span = 0.5 * float(np.ptp(u))
    return np.arange(n) * half_span / n


def greedy_start(u, y, rows, delay, u_prev, filt, n, r_max) -> np.ndarray:
    """A second starting point: n - 1 radii picked from a fine uniform grid by forward selection.

    Starting with the linear operator and the offset, the grid operator (of ``8 n``, at least 80,
    radii spaced uniformly over ``(0, r_max]``) that most reduces the residual is added, n - 1
    times (orthogonal matching pursuit).  The uniform grid is the first start; the better of the
    two searches is kept (the radius problem has local minima).
    """
    m = max(8 * n, 80)
    fine = np.linspace(0.0, r_max, m + 1)
    phi = regressors(u, fine, u_prev, filt, rows)
    target = y[rows + delay]
    cand = phi[:, 1:].copy()
    cand -= cand.mean(axis=0)
    q, _ = np.linalg.qr(np.column_stack([phi[:, 0], np.ones(rows.size)]))
    # the candidates and the residual, kept orthogonal to the chosen columns (each new direction is
    # projected out once: modified Gram-Schmidt)
    res = target - q @ (q.T @ target)
    c = cand - q @ (q.T @ cand)
    chosen: list[int] = []
    for _ in range(n - 1):
        norm2 = np.einsum("ij,ij->j", c, c)
        gain = np.where(norm2 > 1e-12 * norm2.max(), (c.T @ res) ** 2 / np.maximum(norm2, 1e-300), -1.0)
        gain[chosen] = -1.0
        j = int(np.argmax(gain))
        if gain[j] <= 0:
            break
        chosen.append(j)
        v = c[:, j] / np.sqrt(norm2[j])
        v -= q @ (q.T @ v)
        v /= np.linalg.norm(v)
        q = np.column_stack([q, v])
        res -= v * (v @ res)
        c -= np.outer(v, v @ c)
    radii = np.sort(fine[1:][chosen])
    if radii.size < n - 1:
        radii = np.sort(np.concatenate([radii, np.linspace(0.0, r_max, n)[1: n - radii.size]]))
    return radii


def density_start(u, y, rows, delay, u_prev, filt, n, r_max, grid_phi=None) -> np.ndarray:
    """A third starting point: radii at the quantiles of the weight density of a fine-grid fit.

    A non-negative least-squares fit on ``4 n`` (at least 40) uniformly spaced radii shows where
    along the radius axis the loop needs weight; the n - 1 free radii start at the midpoints of
    equal-weight bins of that density.  ``grid_phi``: ``(radii, regressors)`` already at hand (at
    ``rows``, from ``u_prev``, a column of ones after them may follow), used when ``radii`` are those radii.
    """
    from scipy.optimize import nnls

    m = max(4 * n, 40)
    fine = np.linspace(0.0, r_max, m)
    have, phi = grid_phi if grid_phi is not None else (None, None)
    if phi is not None and have is not None and np.array_equal(have, fine) and phi.shape[0] == rows.size:
        phi = phi[:, :m]
    else:
        phi = regressors(u, fine, u_prev, filt, rows)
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


def spread(r: np.ndarray, delta: float, r_max: float) -> np.ndarray:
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


def swap_candidate(phi: np.ndarray, phi_fine: np.ndarray, target: np.ndarray):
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
