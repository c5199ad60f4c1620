"""Finite-difference derivatives of the dynamics fits (the parts of a Jacobian no closed form gives)."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

RELATIVE_STEP = 1e-6


def finite_differences(fun: Callable[[np.ndarray], np.ndarray | float], x: np.ndarray, indices: Iterable[int], *,
                       central: bool = False, base: np.ndarray | float | None = None,
                       vectorised: bool = False) -> np.ndarray:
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
    vectorised : bool
        ``fun`` takes a list of points and returns their values stacked along its last axis: every point
        in one call.

    Returns
    -------
    ndarray, shape ``fun(x).shape + (len(indices),)``
        One derivative per index, along the last axis.
    """
    x = np.asarray(x, dtype=float)
    steps, points = [], []
    for i in indices:
        h = step_size(x[i])
        for sign in ((1.0, -1.0) if central else (1.0,)):
            moved = x.copy()
            moved[i] += sign * h
            points.append(moved)
        steps.append(h)
    with_base = not central and base is None
    if with_base:
        points.insert(0, x)
    if vectorised:
        values = np.asarray(fun(points)) if points else None
        value = (lambda k: values[..., k])
    else:
        done = [np.asarray(fun(p)) for p in points]
        value = done.__getitem__
    if not steps:
        if base is None:
            base = value(0) if with_base else (np.asarray(fun([x]))[..., 0] if vectorised else fun(x))
        return np.zeros(np.shape(base) + (0,))
    first = 1 if with_base else 0
    if not central:
        base = value(0) if with_base else base
        columns = [(value(first + k) - base) / h for k, h in enumerate(steps)]
    else:
        columns = [(value(2 * k) - value(2 * k + 1)) / (2 * h) for k, h in enumerate(steps)]
    return np.stack(columns, axis=-1)


def step_size(value: float, relative_step: float = RELATIVE_STEP) -> float:
    """The finite-difference step of a parameter at ``value``: ``relative_step * max(1, |value|)``."""
    return relative_step * max(1.0, abs(float(value)))


def forward_points(x: np.ndarray, indices: Iterable[int],
                   relative_step: float = RELATIVE_STEP) -> tuple[np.ndarray, np.ndarray]:
    """The steps and moved points of forward differences (:func:`finite_differences`'), for callers that evaluate
    and difference them themselves.

    Returns
    -------
    steps : ndarray, shape (k,)
        :func:`step_size` of each ``x[i]``, ``i`` in ``indices``.
    points : ndarray, shape (k, x.size)
        Row ``j``: ``x`` with ``x[indices[j]]`` moved by ``steps[j]``.
    """
    x = np.asarray(x, dtype=float)
    idx = [int(i) for i in indices]
    steps = np.array([step_size(x[i], relative_step) for i in idx])
    points = np.repeat(x[None, :], len(idx), axis=0)
    points[np.arange(len(idx)), idx] += steps
    return steps, points
