"""Errors of a hysteresis model against a measured output, and the straight line they are compared with."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import FitError, InputError
from piezo_ident.models.hysteresis import delayed


@dataclass(frozen=True)
class FitMetrics:
    """Errors of a hysteresis model against a measured output.

    All errors are ``measured - model`` over the evaluated samples, in the
    output unit (µm) and in % of the measured output range; the ``line_*``
    entries are the same for the best straight line ``a u + b`` (same delay),
    the uncompensated reference.
    """

    rms_error_um: float
    max_error_um: float
    rms_error_pct: float
    max_error_pct: float
    line_rms_error_um: float
    line_max_error_um: float
    line_rms_error_pct: float
    line_max_error_pct: float
    output_range_um: float
    n_samples: int
    first_sample: int
    dynamics_accounted: bool

    def to_dict(self) -> dict:
        return {k: (bool(v) if isinstance(v, (bool, np.bool_)) else
                    int(v) if isinstance(v, (int, np.integer)) else float(v))
                for k, v in self.__dict__.items()}


def line_fit(u: np.ndarray, y: np.ndarray):
    """The best straight line ``a u + b`` through ``(u, y)``: returns ``(residual, [a, b])``."""
    a = np.column_stack([u, np.ones_like(u)])
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return y - a @ coef, coef


def fit_metrics(u: np.ndarray, y: np.ndarray, pred: np.ndarray, first: int, delay: int,
                dynamics_accounted: bool, keep: np.ndarray | None = None) -> FitMetrics:
    """:class:`FitMetrics` of the prediction ``pred`` of ``y`` from sample ``max(first, delay)`` on (inside ``keep``).

    Parameters
    ----------
    u, y, pred : numpy.ndarray, shape (N,)
        Input in V, measured and predicted output in µm.
    first, delay : int
        First evaluated sample; the model's delay in samples (the straight line gets the same delay).
    dynamics_accounted : bool
        For the record.
    keep : numpy.ndarray of bool, shape (N,), optional
        The samples evaluated (default: all); transients left out of the fit are left out here too.

    Raises
    ------
    InputError
        Fewer than 2 samples to evaluate.
    FitError
        A constant measured output.
    """
    first = int(max(first, delay, 0))
    sel = np.arange(first, y.size) if keep is None else first + np.flatnonzero(keep[first:])
    ys, ps = y[sel], pred[sel]
    if ys.size < 2:
        raise InputError("too few samples remain after the start-up and the transients to evaluate the model")
    rng = float(np.ptp(ys))
    if rng <= 0:
        raise FitError("the measured output does not vary, so there is nothing to compare the model with")
    err = ys - ps
    line_err, _ = line_fit(delayed(u, delay)[sel], ys)
    pct = 100.0 / rng
    return FitMetrics(
        rms_error_um=float(np.sqrt(np.mean(err ** 2))), max_error_um=float(np.max(np.abs(err))),
        rms_error_pct=float(np.sqrt(np.mean(err ** 2)) * pct), max_error_pct=float(np.max(np.abs(err)) * pct),
        line_rms_error_um=float(np.sqrt(np.mean(line_err ** 2))), line_max_error_um=float(np.max(np.abs(line_err))),
        line_rms_error_pct=float(np.sqrt(np.mean(line_err ** 2)) * pct),
        line_max_error_pct=float(np.max(np.abs(line_err)) * pct),
        output_range_um=rng, n_samples=int(ys.size), first_sample=first, dynamics_accounted=bool(dynamics_accounted),
    )
