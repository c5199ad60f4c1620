"""Finite-difference derivatives of the dynamics fits (the parts of a Jacobian no closed form gives)."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

RELATIVE_STEP = 1e-6


def finite_differences(fun: Callable[[np.ndarray], np.ndarray | float], x: np.ndarray, indices: Iterable[int], *,
                       central: bool = False, base: np.ndarray | float | None = None) -> np.ndarray:
    """The derivatives of ``fun`` with respect to ``x[i]``, ``i`` in ``indices``.

    Parameters
    ----------
    fun : callable
        ``fun(x)``: a scalar or an array of any shape.
    x : ndarray, shape (n,)
        Where the derivatives are taken.
    indices : iterable of int
        Which components of ``x`` to move (each by ``1e-6 max(1, |x_i|)``).
    central : bool
        Central differences (two evaluations per index) instead of forward ones.
    base : array_like, optional
        ``fun(x)`` when the caller has it already (forward differences only).

    Returns
    -------
    ndarray, shape ``fun(x).shape + (len(indices),)``
        One derivative per index, along the last axis.
    """
    x = np.asarray(x, dtype=float)
    if not central and base is None:
        base = fun(x)
    columns = []
    for i in indices:
        h = RELATIVE_STEP * max(1.0, abs(x[i]))
        xp = x.copy()
        xp[i] += h
        if central:
            xm = x.copy()
            xm[i] -= h
            columns.append((np.asarray(fun(xp)) - np.asarray(fun(xm))) / (2 * h))
        else:
            columns.append((np.asarray(fun(xp)) - base) / h)
    if not columns:
        return np.zeros(np.shape(fun(x)) + (0,))
    return np.stack(columns, axis=-1)
