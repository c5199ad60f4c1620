"""Feedforward only (no sensor): per axis ``v_k`` = a filter of the reference ``r_k``, then the compensator.

The filter is the IMC design's ``Q(z)`` (the minimum-phase part of D(s) inverted behind the settling-time
filter: the output follows the filtered reference) in cascade with the exact inverse ``1 / C(z)`` of the
axis's creep (:mod:`piezo_ident.models.creep`), all as second-order sections: the creep inverse has poles
within 2e-6 of z = 1 at 0.2 ms, which one polynomial in z^-1 does not survive.  The controller document is
contract version 3 with ``"feedback": false``: steps 1-3 of the loop are skipped, ``e_k = r_k``, and there
is no internal model.

Without feedback nothing corrects a model error: the creep is compensated as well as it was identified,
and a drift of the device is not compensated at all (docs/creep.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import ModelError
from piezo_ident.models.creep import Creep


@dataclass(frozen=True)
class FeedforwardAxis:
    """One axis of a feedforward-only controller: the reference filter as sections, the compensator, the limits."""

    sos: np.ndarray
    compensator: object
    voltage_limits: tuple
    creep: Creep | None

    def to_dict(self) -> dict:
        return {"compensator": self.compensator.to_dict(), "voltage_limits": [float(v) for v in self.voltage_limits],
                "imc_controller": {"sos": [[float(c) for c in row] for row in self.sos]}}


@dataclass(frozen=True)
class FeedforwardController:
    """A feedforward-only controller (contract version 3, ``"feedback": false``)."""

    sample_time_s: float
    axes: dict

    def to_dict(self) -> dict:
        """The CONTROLLER.json document."""
        from piezo_ident import __version__

        return {"schema": "piezo-ident/controller", "version": 3, "producer": f"piezo-ident {__version__}",
                "sample_time": float(self.sample_time_s), "feedback": False,
                "axes": {a: ax.to_dict() for a, ax in self.axes.items()}}

    def run(self, r: dict) -> dict:
        """The voltages ``U`` (V) for references ``r`` (µm, each at rest at its first sample): steps 4-6.

        Returns ``{axis: U}``, each clipped to the axis's limits.
        """
        from scipy.signal import sosfilt, sosfilt_zi

        out = {}
        for a, ax in self.axes.items():
            ra = np.asarray(r[a], dtype=float)
            v = sosfilt(ax.sos, ra, zi=sosfilt_zi(ax.sos) * ra[0])[0]
            comp = ax.compensator.at_rest(float(v[0]))
            out[a] = np.clip(comp.output(v), *ax.voltage_limits)
        return out


def design_feedforward(model: dict, settling_time_s: float, *, sample_time_s: float | None = None,
                       axes=("y", "z")) -> FeedforwardController:
    """The feedforward-only controller of a model: ``Q(z)`` of the full IMC design and the creep inverse.

    Parameters
    ----------
    model : dict
        A MODEL.json document; ``axes.<axis>.creep`` where identified (none: the filter is ``Q(z)`` alone).
    settling_time_s : float
        Settling time of the reference filter, s.
    sample_time_s : float, optional
        Defaults to the model's.
    axes : sequence of str

    Returns
    -------
    FeedforwardController

    Raises
    ------
    ModelError
        An axis without hysteresis or dynamics, a creep section that is not valid.
    """
    from scipy.signal import tf2sos

    from piezo_ident.control.imc.synthesis import synthesize_controller

    synth = synthesize_controller(model, settling_time_s, sample_time_s=sample_time_s, design="full",
                                  axes=axes, decouple="off")
    ctrl = synth.controller
    ts = float(ctrl.sample_time_s)
    out = {}
    for a in axes:
        ax = ctrl.axes[a]
        q = ax.imc_controller
        sections = [tf2sos(np.asarray(q.b, float), np.asarray(q.a, float))]
        sec = model["axes"][a].get("creep")
        creep = Creep.from_dict(sec) if sec else None
        if creep is not None:
            sections.append(creep.inverse_sos(ts))
        sos = np.vstack(sections)
        if any(np.any(np.abs(np.roots(row[3:])) >= 1.0) for row in sos if np.any(row[4:] != 0)):
            raise ModelError(f"axis {a}: the feedforward filter has a pole on or outside the unit circle")
        out[a] = FeedforwardAxis(sos=sos, compensator=ax.compensator, voltage_limits=tuple(ax.voltage_limits_v),
                                 creep=creep)
    return FeedforwardController(sample_time_s=ts, axes=out)
