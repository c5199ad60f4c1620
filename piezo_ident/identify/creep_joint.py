"""The hysteresis refitted with the creep in the model, and the held-out sweep predicted with and without it.

The sweeps the hysteresis is fitted from take seconds: the fastest creep (0.1 s to 1 s) moves during them,
and a fit without creep bends the PI weights to absorb it.  With the creep identified from the holds, the
weights are refitted on the same sweep with every play operator's column passed through D(s) and then
the creep ``C`` (the model is ``C[D[offset + sum_i w_i p_i]]``, still linear in the weights and the offset,
still the constrained least squares of :func:`piezo_ident.identify.hysteresis.weights.constrained_weights`).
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
