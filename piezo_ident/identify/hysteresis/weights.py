"""The PI weights and offset by constrained least squares (cvxpy + OSQP), status checked.

The model is linear in the weights (paper eq. 2); the analytic inverse of eq. 4-5 needs
``w_1 >= eps`` and every partial sum ``S_k = sum_{j<=k} w_j >= eps``; optionally ``w_i >= 0`` for
``i >= 2`` (monotone loops).  The problem is a strictly convex quadratic program: when its unconstrained
optimum (the least-squares solution) already meets every constraint, that point is its solution (no
constraint binds, the KKT conditions hold with zero multipliers) and is taken exactly as it is; OSQP
solves the problem when a constraint binds.  cvxpy is imported only then.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.linalg import solve_triangular

from piezo_ident.errors import FitError
from piezo_ident.identify.hysteresis.metrics import line_fit


def _cvxpy():
    """cvxpy, imported where the constrained solve needs it (a plain lazy import: about 0.7 s the first time)."""
    import cvxpy

    return cvxpy


def _osqp_polish_key() -> str:
    """OSQP 1.x renamed the ``polish`` setting ``polishing``."""
    import osqp

    try:
        major = int(str(osqp.__version__).split(".")[0])
    except (AttributeError, ValueError):
        major = 1
    return "polishing" if major >= 1 else "polish"


def _column_norms(phi: np.ndarray) -> np.ndarray:
    """The column norms of ``[phi, 1]`` bit for bit as ``np.linalg.norm(a, axis=0)`` gives them for a row-major
    ``a``: the squares of a row-major (M, n + 1) array summed over its rows (numpy adds the rows one after the
    other; the columns of a column-major array, or of a single-column one, it sums pairwise: other roundings)."""
    m, n = phi.shape
    sq = np.empty((m, n + 1))
    np.multiply(phi, phi, out=sq[:, :n])
    sq[:, n] = 1.0
    return np.sqrt(np.add.reduce(sq, axis=0))


def constrained_weights(phi: np.ndarray, target: np.ndarray, *, invertible: bool = True, monotone: bool = False,
                        min_slope_fraction: float = 1e-3, always_solve: bool = False):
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
    always_solve : bool
        Solve with OSQP even when the least-squares solution meets every constraint (the two agree to
        OSQP's tolerance; for checks).

    Returns
    -------
    weights : numpy.ndarray, shape (n,)
    offset : float
    solver : dict
        ``status``, ``solver`` (``'least squares, no constraint binding'`` or ``'OSQP'``), ``attempt`` (0: no
        solver run) and the objective, for the record.

    Raises
    ------
    FitError
        When OSQP fails twice (default then tighter settings), or the solution
        violates the constraints.

    References
    ----------
    Paper eq. 2 (linear in the weights) and eq. 5 (the partial sums must stay positive).
    """
    m, n = phi.shape
    # [A; ridge | target; 0] (below) in one array: A = [phi, 1] is written once, scaled in place.  In
    # column-major order, as LAPACK takes it: numpy's QR would otherwise copy it into that order first, and
    # the Householder reduction of the copy took about twice as long (a tall matrix of 200 000 rows).
    aug = np.empty((m + n, n + 2), order="F")
    a = aug[:m, : n + 1]
    a[:, :n] = phi
    a[:, n] = 1.0
    scale = _column_norms(phi) / np.sqrt(m)
    scale[scale == 0] = 1.0
    # The output in its own unit (RMS 1) before the solver: OSQP's tolerances are absolute, so the same
    # recording in nm instead of um would otherwise ask for 1000x more digits (and stop at its iteration
    # limit); the weights and offset are scaled back at the end.
    target = np.asarray(target, dtype=np.float64)
    unit = float(np.sqrt(np.mean(target ** 2)))
    unit = unit if np.isfinite(unit) and unit > 0 else 1.0
    target = target / unit
    slope = abs(line_fit(phi[:, 0], target)[1][0])
    eps = float(min_slope_fraction * slope)
    if invertible and eps <= 0:
        raise FitError("the output does not follow the input (best straight line has zero slope), "
                       "so no invertible model can be fitted")
    a /= scale
    # A relative ridge of 1e-8 (the scaled columns have squared norm m) fixes the weight of an operator
    # the data never move (its column is constant) at 0 instead of an arbitrary value; it changes
    # well-determined weights by about 1e-8 relative, and it makes R below nonsingular.
    # R of [A; ridge | target; 0] holds R of A and Q^T target: the exact reduction to n + 1 rows
    # (Q itself, m x (n + 1), is never formed)
    aug[m:, : n + 1] = np.sqrt(1e-8 * m) * np.eye(n, n + 1)
    aug[:m, n + 1] = target
    aug[m:, n + 1] = 0.0
    r_aug = np.linalg.qr(aug, mode="r")
    del aug, a
    r, rhs = r_aug[: n + 1, : n + 1], r_aug[: n + 1, n + 1]
    # Whitened variables xi = R v (v: the scaled weights and offset): the objective is ||xi - rhs||^2,
    # perfectly conditioned for OSQP; the ill-conditioning of the play regressors (neighbouring
    # operators are strongly correlated) moves into the few linear constraints.
    free = solve_triangular(r, rhs) / scale
    if not always_solve and _feasible(free[:n], eps, invertible, monotone):
        res = phi @ free[:n] + free[n] - target
        return free[:n] * unit, float(free[n]) * unit, {
            "solver": "least squares, no constraint binding", "status": "optimal", "attempt": 0, "eps": eps * unit,
            "rms_residual": float(np.sqrt(np.mean(res ** 2))) * unit, "partial_sums_projected_by": 0.0}
    r_inv = np.linalg.solve(r, np.eye(n + 1))
    to_w = np.eye(n, n + 1) / scale[:n, None]          # v -> weights
    rows_g, rows_h = [], []
    if invertible:
        rows_g.append(np.tril(np.ones((n, n))) @ to_w)   # partial sums S_k >= eps
        rows_h.append(np.full(n, eps))
    if monotone and n > 1:
        rows_g.append(to_w[1:])                          # w_i >= 0, i >= 2
        rows_h.append(np.zeros(n - 1))
    cp = _cvxpy()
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
        # cvxpy's own warnings ("Solution may be inaccurate", ...) stay here: the status says it, and a
        # failed attempt is retried or reported as a FitError in our words
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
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
    x_hat = np.asarray(xi.value, dtype=float)
    x = (r_inv @ x_hat) / scale
    weights, offset = x[:n], float(x[n])
    projected = 0.0
    if invertible:
        # OSQP meets S_k >= eps to its tolerance, not exactly: a shortfall within it is projected onto the
        # constraint (so that the model written is invertible with the margin eps exactly); a larger one is a
        # solver failure.  Its stopping rule, on the normalised rows g_k xi >= h_k: a residual of at most
        # eps_abs + eps_rel * max(|g xi|, |h|) (infinity norms), times a factor 10 for cvxpy's own rescaling.
        # In units of S_k that is the row's norm times it.
        rows = np.tril(np.ones((n, n))) @ to_w @ r_inv
        row_norm = np.linalg.norm(rows, axis=1)
        row_norm[row_norm == 0] = 1.0
        gx = (rows / row_norm[:, None]) @ x_hat
        reach = max(float(np.max(np.abs(gx))), float(np.max(np.abs(eps / row_norm))))
        allowed = 10.0 * (opts["eps_abs"] + opts["eps_rel"] * reach) * row_norm
        weights, projected = _project_partial_sums(weights, eps, allowed)
    if monotone and n > 1:
        # OSQP meets w_i >= 0 to its tolerance; make it exact (the change is below 1e-9 of w_1)
        tiny = weights[1:] < 0
        if np.any(weights[1:][tiny] < -1e-9 * max(abs(weights[0]), 1e-300)):
            raise FitError("OSQP returned negative weights although monotone loops were required")
        weights[1:][tiny] = 0.0
    res = phi @ weights + offset - target
    return weights * unit, offset * unit, {"solver": "OSQP", "status": str(status), "attempt": len(errors) + 1,
                                           "eps": eps * unit, "rms_residual": float(np.sqrt(np.mean(res ** 2))) * unit,
                                           "partial_sums_projected_by": projected * unit}


def _feasible(weights: np.ndarray, eps: float, invertible: bool, monotone: bool) -> bool:
    """Whether ``weights`` (in the output's own unit, as the solver sees them) meet the constraints: every partial
    sum >= ``eps`` (``invertible``), every weight after the first >= 0 (``monotone``).  The weights written are
    these times the unit, which keeps every sign and changes the sums by rounding only."""
    if invertible and not np.all(np.cumsum(weights) >= eps):
        return False
    return not (monotone and weights.size > 1 and np.any(weights[1:] < 0))


def _project_partial_sums(weights: np.ndarray, eps: float, allowed: np.ndarray) -> tuple[np.ndarray, float]:
    """Weights whose partial sums ``S_k`` are all >= ``eps`` exactly, from a solver's answer that meets it to tolerance.

    The projection is in the partial sums (the constrained quantities): each ``S_k`` below ``eps`` is raised to
    it (plus a few rounding units, so that the cumulative sum of the new weights is >= ``eps`` again in floating
    point; so are those on it, whose differences could round them under it), the others are kept, and the
    weights are their differences.

    Parameters
    ----------
    weights : numpy.ndarray, shape (n,)
    eps : float
        The bound (> 0).
    allowed : numpy.ndarray, shape (n,)
        The largest shortfall of each ``S_k`` that is the solver's tolerance (not a failure).

    Returns
    -------
    weights : numpy.ndarray, shape (n,)
    largest_shortfall : float
        By how much the lowest partial sum was raised (0 when none was below ``eps``).

    Raises
    ------
    FitError
        A shortfall beyond ``allowed``, or (a bug) a projection that does not meet the bound.
    """
    sums = np.cumsum(weights)
    short = eps - sums
    if not np.any(short > 0):
        return weights.copy(), 0.0
    beyond = short > allowed
    if np.any(beyond):
        k = int(np.argmax(beyond))
        raise FitError(f"OSQP returned weights whose partial sums go below {eps:g} by more than its tolerance "
                       f"(the sum of the first {k + 1} weights is {sums[k]:g}, {short[k]:.3g} below, more than "
                       f"{allowed[k]:.3g}); the fit is not usable")
    # every sum under the bound, or on it (whose differences could round it under), is set a hair above it
    raised = np.maximum(sums, eps * (1.0 + 1e-9))
    new = np.diff(raised, prepend=0.0)
    if np.any(np.cumsum(new) < eps):
        raise FitError("the projection of the PI weights onto their invertibility constraint did not meet it")
    return new, float(np.max(short))
