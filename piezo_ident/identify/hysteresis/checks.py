"""Checks of a recording before a hysteresis fit: consistent arrays, a persistently exciting input.

Also the input's turning points (a noise-proof count of direction changes, compiled), which the
excitation check and the held-out split share.
"""

from __future__ import annotations

import warnings

import numpy as np
from numba import njit

from piezo_ident.errors import InputError, PiezoIdentWarning
from piezo_ident.identify.hysteresis.metrics import line_fit
from piezo_ident.models.play import kernel_input


@njit(cache=True, nogil=True)
def _turning_kernel(u, threshold, out):
    count, direction = 0, 0
    i_hi = 0
    i_lo = 0
    for k in range(u.shape[0]):
        x = u[k]
        if direction >= 0:
            if x > u[i_hi]:
                i_hi = k
            if u[i_hi] - x > threshold:
                if direction > 0:
                    out[count] = i_hi
                    count += 1
                direction = -1
                i_lo = k
        if direction <= 0:
            if x < u[i_lo]:
                i_lo = k
            if x - u[i_lo] > threshold:
                if direction < 0:
                    out[count] = i_lo
                    count += 1
                direction = 1
                i_hi = k
    return count


def turning_points(u: np.ndarray, threshold: float) -> list[int]:
    """Indices of the input's turning points (direction changes larger than ``threshold``)."""
    u = kernel_input(u)
    out = np.empty(u.size, dtype=np.int64)
    count = _turning_kernel(u, float(threshold), out)
    return [int(x) for x in out[:count]]


def reversals(u: np.ndarray, threshold: float) -> int:
    """Number of direction changes of ``u`` larger than ``threshold`` (a noise-proof turning-point count)."""
    return len(turning_points(u, threshold))


def check_data(u, y, sample_time_s):
    """``(u, y, sample_time_s)`` as float64 vectors and a float, or an :class:`InputError` saying what is wrong."""
    u = np.asarray(u, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    if u.shape != y.shape:
        raise InputError(f"the input has {u.size} samples but the output has {y.size}")
    if u.size < 16:
        raise InputError(f"the recording has only {u.size} samples; a hysteresis fit needs at least 16")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise InputError("the input or the output contains NaN or infinite values")
    if not (sample_time_s is not None and np.isfinite(sample_time_s) and sample_time_s > 0):
        raise InputError(f"the sample time must be a positive number of seconds, not {sample_time_s!r}")
    return u, y, float(sample_time_s)


def check_excitation(u: np.ndarray, y: np.ndarray, *, invertible: bool,
                     voltage_limits_v: tuple[float, float]) -> None:
    """Refuse an input that cannot identify a hysteresis model; warn about one that identifies it poorly.

    Parameters
    ----------
    u, y : numpy.ndarray, shape (N,)
        Input in V and measured output in µm (the fitted samples).
    invertible : bool
        Whether an invertible model is wanted (the output must follow the input).
    voltage_limits_v : (float, float)
        The stated input range, in V.

    Raises
    ------
    InputError
        A constant input or output, an input that never turns, an output that does not follow it.

    Warns
    -----
    PiezoIdentWarning
        Less than one full period, a falling characteristic, less than half the stated range, a
        clipped output.
    """
    span = float(np.ptp(u))
    scale = max(float(np.max(np.abs(u))), 1e-12)
    if span <= 1e-9 * scale or span == 0.0:
        raise InputError(f"the input stays at {u[0]:.6g} V, so it is not persistently exciting: "
                         "record a periodic sweep (e.g. a 0.1 Hz sine) over the working range")
    if np.ptp(y) == 0.0:
        raise InputError("the measured output never changes, so there is no hysteresis to identify")
    n_rev = reversals(u, 0.05 * span)
    if n_rev == 0:
        raise InputError("the input never changes direction (by more than 5 % of its span), so it is not "
                         "persistently exciting for a hysteresis model: record at least one full "
                         "up-and-down sweep")
    if n_rev < 2:
        warnings.warn(f"the input changes direction only {n_rev} time(s): less than one full period, "
                      "so part of the hysteresis loop is not seen", PiezoIdentWarning, stacklevel=3)
    if invertible:
        slope = float(line_fit(u, y)[1][0])
        if slope == 0:
            raise InputError("the output does not follow the input (best straight-line slope 0), so there "
                             "is no invertible hysteresis model to fit: check the input and output columns")
        if slope < 0:
            warnings.warn(f"the output falls as the input rises (best straight-line slope {slope:.3g} per V): "
                          "fitted as a falling characteristic (a negative first weight and every partial sum of the weights negative), whose "
                          "inverse falls too; the compensator expects references in the same signed "
                          "output coordinate as the recording", PiezoIdentWarning, stacklevel=3)
    lo, hi = (float(v) for v in voltage_limits_v)
    if span < 0.5 * (hi - lo):
        warnings.warn(f"the input covers {span:.3g} V, less than half of the stated range "
                      f"[{lo:g}, {hi:g}] V; the model is only valid inside [{u.min():.3g}, {u.max():.3g}] V",
                      PiezoIdentWarning, stacklevel=3)
    for name, ext in (("maximum", float(np.max(y))), ("minimum", float(np.min(y)))):
        at = np.flatnonzero(y == ext)
        if at.size >= 10 and np.ptp(u[at]) > 0.05 * span:
            warnings.warn(f"the output sits at its {name} {ext:.6g} for {at.size} samples while the input "
                          f"moves by {np.ptp(u[at]):.3g} V: it looks clipped (sensor or amplifier at its "
                          "limit); those samples bias the fit", PiezoIdentWarning, stacklevel=3)


def holdout_mask(u: np.ndarray, first: int) -> np.ndarray:
    """Training mask: alternate full input cycles when there are at least four, else alternate blocks.

    A cycle runs from one turning point of the input to the next-but-one, so
    every cycle holds a rising and a falling branch.
    """
    n = u.size
    span = float(np.ptp(u[first:]))
    turns = turning_points(u, 0.05 * span)
    turns = [t for t in turns if t > first]
    edges = [first] + turns[1::2] + [n]
    mask = np.zeros(n, dtype=bool)
    if len(edges) - 1 >= 4:
        for j in range(len(edges) - 1):
            if j % 2 == 0:
                mask[edges[j]:edges[j + 1]] = True
    else:
        block = max(1, (n - first) // 40)
        idx = np.arange(n)
        mask = ((idx - first) // block) % 2 == 0
    return mask
