"""A periodic reference prefiltered so that the closed loop follows it without lag: :func:`periodic_prefilter`.

The loop's nominal reference response on axis ``a`` (a perfect model, the compensator the exact inverse,
no clipping) is the linear filter ``T_a(z) = Ĝ[a][a] Q[a][a] + Σ_o Ĝ[a][o] Q[o][a]`` (the axis's own IMC
term and what its error reaches through the cross terms of the other axes, docs/realtime-loop.md); it
lags a scan by the loop's delay and filter.  For a reference that repeats with a known period (a raster
scan: a triangle or sine), the lag can be removed before the loop: the reference given to the loop is
``r' = T_a⁻¹ r`` over the period, harmonic by harmonic (``R'_k = R_k / T_a(e^{jω_k T})``), so that in
periodic steady state the loop's nominal output is ``r`` itself.  Because the reference is periodic,
``T_a⁻¹`` may look ahead (its delay becomes an advance over the period): no causality is lost, the future
of the scan is known.  Harmonics where ``|T_a|`` is below :data:`MIN_GAIN` are passed unchanged (their
inverse would ask for a large, noise-prone correction; a triangle's harmonics fall as ``1/k²``).

The loop itself is not changed: the prefiltered reference is what the user's scan generator sends as
``r_k``.  What remains of the tracking error is what the nominal loop does not capture (the model's
error, the hysteresis the compensator leaves, the sensor noise, a clipped voltage).
"""

from __future__ import annotations

import math

import numpy as np

from piezo_ident.errors import InputError

#: harmonics at which the nominal loop's gain is below this are not inverted
MIN_GAIN = 0.5


def reference_response(controller, axis: str, omega_rad_s) -> np.ndarray:
    """``T_a(e^{jωT})``: the nominal response of ``axis`` to its own reference, at ``omega_rad_s`` (rad/s).

    Raises
    ------
    InputError
        When the controller has no such axis or is feedforward only.
    """
    if axis not in controller.axes:
        raise InputError(f"the controller has no axis {axis} (its axes: {', '.join(controller.axes)})")
    if not getattr(controller, "feedback", True):
        raise InputError("a feedforward-only controller has no internal model to prefilter the reference with")
    ts = float(controller.sample_time_s)
    c = controller.axes[axis]
    t = c.internal_model.freqresp(omega_rad_s, ts) * c.imc_controller.freqresp(omega_rad_s, ts)
    for o, oc in controller.axes.items():
        if o == axis:
            continue
        g = c.cross.get(o)                   # Ĝ[a][o]: v_o -> yhat_a
        q = oc.cross.get(axis)               # Q[o][a]: e_a -> v_o
        if g is not None and q is not None:
            t = t + g.internal_model.freqresp(omega_rad_s, ts) * q.imc_controller.freqresp(omega_rad_s, ts)
    return np.asarray(t)


def periodic_prefilter(controller, axis: str, r, period_samples: int) -> np.ndarray:
    """The reference ``r'`` whose nominal closed-loop response on ``axis`` is the periodic ``r``.

    Parameters
    ----------
    controller : Controller
    axis : str
    r : array_like, shape (N,)
        The reference (µm), periodic with ``period_samples`` samples; ``N`` a whole number of periods.
    period_samples : int
        Samples per period (>= 2).

    Returns
    -------
    numpy.ndarray, shape (N,)
        ``T_a⁻¹ r`` over the period, repeated (harmonics with ``|T_a| <`` :data:`MIN_GAIN` unchanged).

    Raises
    ------
    InputError
        A period that is not a whole divisor of the reference's length, or a reference that does not repeat.
    """
    r = np.asarray(r, dtype=float)
    p = int(period_samples)
    if p < 2 or r.size < p or r.size % p:
        raise InputError(f"a reference of {r.size} samples is not a whole number of periods of {p} samples")
    one = r[:p]
    if not np.allclose(r.reshape(-1, p), one, rtol=0.0, atol=1e-9 * max(1.0, float(np.max(np.abs(one))))):
        raise InputError("the reference does not repeat with the period given")
    spec = np.fft.rfft(one)
    omega = 2 * math.pi * np.arange(spec.size) / (p * float(controller.sample_time_s))
    t = reference_response(controller, axis, omega)
    ok = np.abs(t) >= MIN_GAIN
    spec = np.where(ok, spec / np.where(ok, t, 1.0), spec)
    return np.tile(np.fft.irfft(spec, n=p), r.size // p)
