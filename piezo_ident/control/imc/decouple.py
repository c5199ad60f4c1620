"""The coupling step of synth-imc: cross terms when the model has coupling paths, and what they achieve.

:func:`couple` takes the per-axis SISO designs and controllers of
:func:`piezo_ident.control.imc.synthesis.synthesize_controller` and, when MODEL.json holds coupling
paths, linearises them (:mod:`~piezo_ident.control.imc.coupling`), designs the cross terms of the N×N
IMC (:mod:`~piezo_ident.control.imc.mimo`, unless ``decouple='off'``), predicts the coupling peak on
the identified model for this controller and for the decentralised one, and reports the stability
margins of the N×N loop: :class:`CouplingResult`.  The number of axes is data: one axis has no
coupling step, two are the paper's 2x2 IMC, three or more the same design over every path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from piezo_ident.control.controller import CrossTerm
from piezo_ident.control.imc.coupling import (check_sample_times, coupled_loop_gain, coupling_sections, cross_paths,
                                              mimo_robustness, predict_coupling)
from piezo_ident.control.imc.mimo import MIMO_NOTE, MimoDesign, design_mimo, warn_if_missed
from piezo_ident.errors import ModelError

DECOUPLE = ("auto", "on", "off")


@dataclass(frozen=True)
class CouplingResult:
    """What the coupling step found and designed.

    Attributes
    ----------
    decoupled : bool
        True when the controller carries cross terms (version 2).
    paths : dict
        ``{(in_axis, out_axis): CrossPath}``, the linearised coupling paths of the model.
    mimo : MimoDesign or None
        The cross terms (None when not decoupled).
    predicted : dict
        ``{step axis: peak of the other axis / step}``, nominal, on the identified (linearised) model,
        for this controller.
    predicted_decentralised : dict
        The same for the decentralised (version-1) controller, for comparison.
    target : float or None
        The stated coupling target (fraction of the step).
    coupled_loop_gain, coupled_loop_gain_at_rad_s : float
        ``max σ̄(Q (G - Ĝ))`` of this controller on the identified cross paths (below 1: stable).
    """

    decoupled: bool
    paths: dict = field(repr=False)
    mimo: MimoDesign | None = field(repr=False)
    predicted: dict
    predicted_decentralised: dict
    target: float | None
    coupled_loop_gain: float
    coupled_loop_gain_at_rad_s: float

    @property
    def meets_target(self) -> bool:
        return self.target is None or all(p <= self.target for p in self.predicted.values())

    def summary(self) -> dict:
        """For the terminal and ``--json``."""
        s = {"decoupled": self.decoupled, "predicted_peak": dict(self.predicted),
             "predicted_peak_decentralised": dict(self.predicted_decentralised), "target": self.target,
             "meets_target": self.meets_target, "coupled_loop_gain": self.coupled_loop_gain,
             "paths": {p.key: {"gain": p.gain, "nonlinearity_um": p.nonlinearity_um} for p in self.paths.values()}}
        if self.mimo is not None:
            s["cross"] = {f"{o}->{a}": {"method": c.method, "residual_peak": c.residual_peak,
                                        "residual_bound": c.residual_bound}
                          for (a, o), c in self.mimo.cross.items()}
            if self.mimo.robustness is not None:
                r = self.mimo.robustness
                s["robustness"] = {"small_gain_min": r.small_gain_min, "small_gain_at_hz": r.small_gain_at_rad_s
                                   / (2 * math.pi), "paths_relative_error_min": r.paths_min,
                                   "paths_at_hz": r.paths_at_rad_s / (2 * math.pi),
                                   "cross_relative_error_min": r.cross_min,
                                   "cross_at_hz": r.cross_at_rad_s / (2 * math.pi)}
        return s

    def to_dict(self) -> dict:
        """The ``coupling`` record written at the top of CONTROLLER.json."""
        d = {"decoupled": self.decoupled,
             "nominal_peak": dict(self.predicted), "nominal_peak_decentralised": dict(self.predicted_decentralised),
             "nominal_peak_note": "per step axis: the peak of the other axis over a step of this axis's reference, "
                                  "as a fraction of the step, predicted on the identified model with the cross paths "
                                  "linearised (validate measures it on the nonlinear plant)",
             "target": self.target, "meets_target": self.meets_target,
             "coupled_loop_gain": self.coupled_loop_gain,
             "coupled_loop_gain_at_hz": self.coupled_loop_gain_at_rad_s / (2 * math.pi),
             "paths": {p.key: p.to_dict() for p in self.paths.values()}}
        if self.mimo is not None:
            d["method"] = MIMO_NOTE
            d["diagonal_scale"] = dict(self.mimo.diagonal_scale)
            if self.mimo.robustness is not None:
                d["robustness"] = self.mimo.robustness.to_dict()
        return d


def couple(model: dict, designs: dict, controllers: dict, tared: dict, limits: dict, sample_time_s: float,
           model_ts: dict, *, decouple: str = "auto",
           coupling_target: float | None = None) -> tuple[dict, CouplingResult | None]:
    """Cross terms for the controllers of any number of axes when the model has coupling paths (module docstring).

    Parameters
    ----------
    model : dict
        The checked MODEL.json document.
    designs, controllers : dict
        ``{axis: IMCDesign}`` and ``{axis: AxisController}`` of the SISO synthesis.
    tared, limits : dict
        ``{axis: tared direct PIModel}`` (what each compensator inverts) and ``{axis: (low, high)}`` in V.
    sample_time_s : float
    model_ts : dict
        ``{axis: sample time of its direct paths or None}``.
    decouple : {'auto', 'on', 'off'}
        ``'auto'``: cross terms when the model has coupling paths; ``'on'``: required; ``'off'``: none
        (the version-1 controller; the coupling is still predicted).
    coupling_target : float, optional
        Coupling peak allowed, as a fraction of the step; a prediction above it warns.

    Returns
    -------
    (dict, CouplingResult or None)
        The controllers (with cross terms and scaled diagonals when decoupled) and the result; None when the
        model has no coupling path between the axes.

    Raises
    ------
    ModelError
        ``decouple='on'`` without coupling paths, an unknown ``decouple``, a bad target, coupling paths fitted
        at another sample time than the direct paths (when decoupling), a coupling as strong as the direct paths.
    """
    if decouple not in DECOUPLE:
        raise ModelError(f"decouple must be one of {', '.join(DECOUPLE)}, not {decouple!r}")
    if coupling_target is not None and not (math.isfinite(coupling_target) and coupling_target > 0):
        raise ModelError(f"the coupling target must be a positive fraction of the step, not {coupling_target!r}")
    axes = list(designs)
    sections = coupling_sections(model, axes) if len(axes) > 1 else {}
    if not sections:
        if decouple == "on":
            raise ModelError("the model has no coupling path between the axes to cancel (axes.<axis>.coupling); "
                             "fit them with fit-dynamics and fit-hysteresis --from-axis, or leave --decouple off")
        return controllers, None
    decoupling = decouple != "off"
    if decoupling:
        check_sample_times(model, sections)
    paths = cross_paths(model, sections, tared, limits, sample_time_s, model_ts)
    g = {(a, a): designs[a].internal_model for a in axes}
    g.update({(a, o): p.internal_model for (o, a), p in paths.items()})
    q_dec = {(a, a): designs[a].imc_controller for a in axes}
    ghat_dec = {(a, a): designs[a].internal_model for a in axes}
    n = max(d.nominal.response.size for d in designs.values())
    predicted_dec = predict_coupling(q_dec, ghat_dec, g, n, axes)
    mimo = None
    if decoupling and paths:
        mimo = design_mimo(designs, paths, sample_time_s, n)
        q = mimo.controller_tfs()
        mimo = replace(mimo, robustness=mimo_robustness(q, g, sample_time_s, axes))
        predicted = predict_coupling(q, g, g, n, axes)
        gain, at = coupled_loop_gain(q, g, g, sample_time_s, axes)
        out = {}
        for a in axes:
            c = controllers[a]
            cross = {o: CrossTerm(imc_controller=d.imc_controller, internal_model=d.internal_model,
                                  extra={"design": d.to_dict()})
                     for (a_, o), d in mimo.cross.items() if a_ == a}
            out[a] = replace(c, imc_controller=mimo.diagonal[a], cross=cross)
        controllers = out
    else:
        predicted = predicted_dec
        gain, at = coupled_loop_gain(q_dec, ghat_dec, g, sample_time_s, axes)
    result = CouplingResult(decoupled=mimo is not None, paths=paths, mimo=mimo, predicted=predicted,
                            predicted_decentralised=predicted_dec, target=coupling_target,
                            coupled_loop_gain=gain, coupled_loop_gain_at_rad_s=at)
    warn_if_missed(predicted, coupling_target)
    return controllers, result
