"""The hysteresis refitted with the creep in the model, and the held-out sweep predicted with and without it.

The sweeps the hysteresis is fitted from take seconds: the fastest creep (0.1 s to 1 s) moves during them,
and a fit without creep bends the PI weights to absorb it.  With the creep identified from the holds, the
weights are refitted on the same sweep with every play operator's column passed through D(s) and then
the creep ``C`` (the model is ``C[D[offset + sum_i w_i p_i]]``, still linear in the weights and the offset,
still the constrained least squares of :func:`piezo_ident.identify.hysteresis.weights.constrained_weights`).

Refitting the weights alone keeps the radii the creep-free fit chose, and those are bent by the creep too
(measured on a device creeping 1 %/decade: 44 nm RMS on the held-out sweep at 20 nm of noise).  Since the
creep is a linear filter in series after D(s), its exact inverse (:meth:`Creep.inverse_sos`) applied to the
measured output gives the output of the creep-free model plus the noise (:func:`uncreep`): the whole
hysteresis fit (radii, weights, delay, memory) then runs on that as it would on a device without creep
(:func:`refit_section`; 21 nm on the same sweep, which is what fit-all does).
"""

from __future__ import annotations

import numpy as np

from piezo_ident.models.creep import Creep
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.hysteresis import PIModel, delayed


def _through(columns: np.ndarray, dynamics: Dynamics, creep: Creep | None, ts: float) -> np.ndarray:
    """Each column (at rest at its first sample) through D(s) (sensor convention) and then the creep."""
    from scipy.signal import lfilter, lfilter_zi

    b, a = dynamics.sensor_tf(ts)
    out = np.empty_like(columns)
    for i in range(columns.shape[1]):
        c = columns[:, i]
        zi = lfilter_zi(b, a) * c[0] if len(a) > 1 else np.zeros(max(len(a), len(b)) - 1)
        f = lfilter(b, a, c, zi=zi)[0]
        out[:, i] = creep.simulate(f, ts) if creep is not None else f
    return out


def predict(hysteresis: PIModel, dynamics: Dynamics, creep: Creep | None, u_v, ts: float) -> np.ndarray:
    """The path's output for input ``u_v`` (V): hysteresis, D(s), creep (None: the fast model alone)."""
    from piezo_ident.models.play import play_bank

    p = play_bank(delayed(u_v, hysteresis.delay_samples), hysteresis.radii, hysteresis.initial_state)
    cols = np.column_stack([p, np.ones(p.shape[0])])
    return _through(cols, dynamics, creep, ts) @ np.r_[hysteresis.weights, hysteresis.offset]


def refit_weights(hysteresis: PIModel, dynamics: Dynamics, creep: Creep, u_v, y_um, ts: float) -> PIModel:
    """The PI weights and offset refitted on a sweep with the creep in the model (radii, state, delay kept).

    Parameters
    ----------
    hysteresis : PIModel
        The fit without creep (its radii, initial state and delay are kept).
    dynamics : Dynamics
    creep : Creep
    u_v, y_um : array_like, shape (N,)
        The sweep's input and the measured output of the path.
    ts : float

    Returns
    -------
    PIModel
    """
    from dataclasses import replace

    from piezo_ident.identify.hysteresis.weights import constrained_weights
    from piezo_ident.models.play import play_bank

    p = play_bank(delayed(u_v, hysteresis.delay_samples), hysteresis.radii, hysteresis.initial_state)
    phi = _through(p, dynamics, creep, ts)
    # the offset passes C too: a constant c at rest comes out as C(0) c
    w, c, _ = constrained_weights(phi, np.asarray(y_um, float))
    return replace(hysteresis, weights=np.asarray(w), offset=float(c) / creep.static_factor)


def held_out_rms(hysteresis: PIModel, dynamics: Dynamics, creep: Creep | None, u_v, y_um, ts: float) -> float:
    """RMS of the measured output about the prediction of a held-out record, a constant offset removed (µm).

    Counted from where the input has reached both its extremes (the operators' memory of whatever came
    before the record is wiped there) plus one second (the creep of that history has mostly settled).
    """
    u = np.asarray(u_v, float)
    wiped = max(int(np.argmax(u)), int(np.argmin(u))) + int(round(1.0 / ts))
    if wiped >= u.size - 10:
        wiped = 0
    e = (np.asarray(y_um, float) - predict(hysteresis, dynamics, creep, u, ts))[wiped:]
    return float(np.sqrt(np.mean((e - e.mean()) ** 2)))


def uncreep(y_um, creep: Creep, ts: float) -> np.ndarray:
    """The measured output through the creep's exact inverse: what the device without its creep would give.

    The record is taken as starting at rest (fully crept at its first sample: ``y[0] / C(0)``), the
    inverse run as sections (:meth:`Creep.inverse_sos`), exact to rounding for any time constant.
    """
    from scipy.signal import sosfilt, sosfilt_zi

    y = np.asarray(y_um, dtype=float)
    sos = creep.inverse_sos(ts)
    if sos.shape[0] == 0:
        return y.copy()
    return sosfilt(sos, y, zi=sosfilt_zi(sos) * y[0])[0]


def refit_section(section: dict, dynamics: Dynamics | None, creep: Creep, u_v, y_um, ts: float,
                  operating_voltage_v: float, check=None) -> dict:
    """A path's ``hysteresis`` section refitted, radii and all, on its sweep with the creep removed.

    The fit's own settings (``section["fit"]["settings"]``: operators, delay, start, invertibility, voltage
    limits) are used again on :func:`uncreep` of the sweep's output; the initial state is put at rest at
    the operating voltage (as fit-all does) and the inverse recomputed.

    Parameters
    ----------
    section : dict
        The path's hysteresis section from the fit without creep.
    dynamics : Dynamics or None
        The path's D(s) (the one the section was fitted with).
    creep : Creep
        The creep of the path's output axis.
    u_v, y_um : array_like
        The sweep's input and the measured output of the path.
    ts : float
    operating_voltage_v : float
    check : (array_like, array_like), optional
        The held-out sweep's input and measured output: its validation metrics (on its output with the
        creep removed) replace the section's.

    Returns
    -------
    dict
        The new section (``fit.creep_removed`` says how it was fitted).
    """
    from dataclasses import replace

    from piezo_ident.identify.hysteresis.pifit import PIFit

    settings = dict(section.get("fit", {}).get("settings", {}))
    settings.pop("dynamics", None)
    keys = ("n_operators", "delay", "start_s", "monotone", "invertible", "voltage_limits_v", "max_delay_s",
            "min_slope_fraction")
    kw = {k: settings[k] for k in keys if k in settings}
    if "voltage_limits_v" in kw:
        kw["voltage_limits_v"] = tuple(kw["voltage_limits_v"])
    fitter = PIFit(dynamics=dynamics, **kw)
    fitter.fit(u_v, uncreep(y_um, creep, ts), ts, recording="the sweep with the creep removed")
    model = fitter.model_
    model = replace(model, initial_state=np.full(model.n_operators, float(operating_voltage_v)))
    new = dict(section)
    new.update(model.to_dict())
    new["metrics"] = fitter.metrics_.to_dict()
    if check is not None:
        start = kw.get("start_s")
        u_c, y_c = np.asarray(check[0], float), np.asarray(check[1], float)
        if start is not None and start >= u_c.size * ts / 2:
            start = None
        val = fitter.evaluate(u_c, uncreep(y_c, creep, ts), ts, start_s=start,
                              recording="the held-out sweep with the creep removed")
        new["validation"] = dict(section.get("validation", {}), **val.to_dict())
    if "inverse" in section:
        new["inverse"] = model.inverse().to_dict()
    new["fit"] = dict(section.get("fit", {}), creep_removed=(
        "refitted (radii, weights, offset) on the sweep's output through the inverse of the axis's creep; "
        f"initial state at rest at the operating voltage {operating_voltage_v:g} V"))
    new["refitted_with_creep"] = True
    return new
