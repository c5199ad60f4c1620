"""Compiled hot loops: the play-operator bank and the Prandtl-Ishlinskii output.

These functions know nothing of files, JSON or models: plain float64 arrays
in, arrays out.  They are compiled with numba (``cache=True``, so a CLI run
loads the machine code from ``__pycache__`` instead of recompiling).

The play operator (paper eq. 1, docs/realtime-loop.md, line 5) is::

    p[k, i] = max(u[k] - r[i], min(u[k] + r[i], p[k-1, i])),   p[-1, i] = p0[i]
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(inline="always", cache=True)
def play(u: float, r: float, p_prev: float) -> float:
    """One play operator step: ``max(u - r, min(u + r, p_prev))`` (the one copy every compiled loop inlines)."""
    lo = u - r
    if p_prev < lo:
        return lo
    hi = u + r
    if p_prev > hi:
        return hi
    return p_prev


@njit(cache=True, nogil=True)
def _play_bank(u, radii, p0, out):
    n = radii.shape[0]
    state = p0.copy()
    for k in range(u.shape[0]):
        uk = u[k]
        for i in range(n):
            s = play(uk, radii[i], state[i])
            state[i] = s
            out[k, i] = s
    return state


@njit(cache=True, nogil=True)
def _pi_output(u, radii, weights, offset, p0, out):
    n = radii.shape[0]
    state = p0.copy()
    for k in range(u.shape[0]):
        uk = u[k]
        acc = offset
        for i in range(n):
            s = play(uk, radii[i], state[i])
            state[i] = s
            acc += weights[i] * s
        out[k] = acc
    return state


def kernel_input(a, dtype=np.float64) -> np.ndarray:
    """``a`` as the compiled kernels take an array they only read: contiguous, of ``dtype``, read-only.

    numba types a read-only array apart from a writable one, and each type is a compilation of its own, cached
    and loaded by every process that meets it: recordings are read-only, arrays computed from them are not, so
    a kernel fed both would be compiled twice (and a command load both).  A read-only view (no copy) gives every
    caller the one signature.

    Parameters
    ----------
    a : array_like
    dtype : numpy dtype
        The element type the kernel takes (float64 by default).

    Returns
    -------
    numpy.ndarray
        ``a`` itself when it is already such an array, else a contiguous copy or a read-only view of it.
    """
    a = np.ascontiguousarray(a, dtype=dtype)
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


def play_bank(u, radii, initial_state=None) -> np.ndarray:
    """Outputs of a bank of play operators driven by one input.

    Parameters
    ----------
    u : array_like, shape (N,)
        Input samples (for example voltage in V).
    radii : array_like, shape (n,)
        Radii of the operators, each >= 0, in the unit of ``u``.
    initial_state : array_like, shape (n,), optional
        Operator states before the first sample (``p[-1]``); zeros when omitted.

    Returns
    -------
    numpy.ndarray, shape (N, n)
        ``p[k, i]``, the state of operator ``i`` after sample ``k``.

    References
    ----------
    Paper eq. 1; docs/realtime-loop.md, step 5.
    """
    u = kernel_input(u).ravel()
    radii = kernel_input(radii).ravel()
    p0 = kernel_input(np.zeros(radii.shape) if initial_state is None else np.ravel(initial_state))
    if p0.shape != radii.shape:
        raise ValueError("the initial state must have one entry per operator")
    out = np.empty((u.shape[0], radii.shape[0]))
    _play_bank(u, radii, p0, out)
    return out


def pi_output(u, radii, weights, offset: float = 0.0, initial_state=None,
              return_state: bool = False):
    """Output of a Prandtl-Ishlinskii model ``offset + sum_i w_i p_i[u]``.

    Parameters
    ----------
    u : array_like, shape (N,)
        Input samples.
    radii, weights : array_like, shape (n,)
        Operator radii (>= 0) and weights.
    offset : float
        Constant added to the output.
    initial_state : array_like, shape (n,), optional
        Operator states before the first sample; zeros when omitted.
    return_state : bool
        Also return the operator states after the last sample.

    Returns
    -------
    y : numpy.ndarray, shape (N,)
    state : numpy.ndarray, shape (n,)
        Only when ``return_state`` is true.

    References
    ----------
    Paper eq. 2.
    """
    u = kernel_input(u).ravel()
    radii = kernel_input(radii).ravel()
    weights = kernel_input(weights).ravel()
    if weights.shape != radii.shape:
        raise ValueError("weights and radii must have the same length")
    p0 = kernel_input(np.zeros(radii.shape) if initial_state is None else np.ravel(initial_state))
    if p0.shape != radii.shape:
        raise ValueError("the initial state must have one entry per operator")
    out = np.empty(u.shape[0])
    state = _pi_output(u, radii, weights, float(offset), p0, out)
    return (out, state) if return_state else out
