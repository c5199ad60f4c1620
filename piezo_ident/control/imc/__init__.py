"""Internal-model control (IMC) design per axis, from a settling-time spec (paper section IV-C, fig. 8, eq. 9-10).

With the hysteresis compensated by its exact inverse, each axis is the linear
system ``G = K D`` (paper eq. 7, ``K = 1`` by construction).  The IMC loop of
fig. 8 puts a model ``Ĝ`` in parallel with the plant and feeds the difference
back through ``Q``; with a perfect model the closed loop is ``T = Q Ĝ``, open
loop in effect, and for any model error the loop stays stable as long as the
multiplicative error stays below ``1 / |T|`` (small-gain theorem on eq. 9).

Where the design is done, and why
---------------------------------
The design is done **in discrete time**, on the internal model the real-time
target runs: ``Ĝ(z)`` is ``K D(s)`` sampled with the sensor convention (ZOH,
strictly causal) times ``z^-d`` for a hysteresis delay of ``d`` samples.  The
designed ``Q(z)`` then gives the nominal closed loop ``T(z) = F(z) Ĝ₊(z)``
exactly, at the samples the target sees, with no discretisation error to
argue about; a continuous design discretised afterwards (Tustin, ZOH) would not
give ``Q Ĝ = F D₊`` exactly and can move the zeros that were cancelled.

The modules, in the order a design uses them
--------------------------------------------
:mod:`~piezo_ident.control.imc.factor`
    ``Ĝ(z)`` (:func:`internal_model_tf`), ``Ĝ = Ĝ₊ Ĝ₋`` (:func:`factorise`), the filter order.
:mod:`~piezo_ident.control.imc.filter`
    ``F(z)`` (:func:`filter_tf`), the search for its τ, the checks on the spec.
:mod:`~piezo_ident.control.imc.robustness`
    ``1 / |T|`` and the fit's 1-σ model error (:func:`robustness_figure`, :func:`model_error`).
:mod:`~piezo_ident.control.imc.voltage`
    The voltage a full-range step asks for (:func:`voltage_demand`), the tared hysteresis (:func:`tared`).
:mod:`~piezo_ident.control.imc.modes`
    The lightly damped modes of D(s), their fitted uncertainty, the plants a design is checked on.
:mod:`~piezo_ident.control.imc.robust`
    The IMC loop against a perturbed plant (compiled) and the check of a design on those plants.
:mod:`~piezo_ident.control.imc.resonant`
    The full design's per-mode decision: cancel, notch, wide notch or keep.
:mod:`~piezo_ident.control.imc.design`
    One axis: :func:`design_imc` -> :class:`IMCDesign` (the registry of designs: full, cancel, static).
:mod:`~piezo_ident.control.imc.synthesis`
    The whole controller from a MODEL.json document: :func:`synthesize_controller`.
"""

from piezo_ident.control.imc.design import DESIGNS, IMCDesign, NominalPrediction, design_imc, format_apart
from piezo_ident.control.imc.factor import (RINGING_RADIUS, UNIT_CIRCLE_RADIUS, Factorisation, factorise,
                                            filter_order, fractional_delay_zeros, internal_model_tf)
from piezo_ident.control.imc.filter import (MAX_HORIZON_SAMPLES, MIN_SETTLING_SAMPLES, check_spec, continuous_filter,
                                            filter_tf, solve_tau)
from piezo_ident.control.imc.modes import Mode, find_modes, perturbed_plants
from piezo_ident.control.imc.resonant import ModeDecision, ResonanceReport
from piezo_ident.control.imc.robust import MAX_OVERSHOOT, ROBUST_TOLERANCE, Check, check_design
from piezo_ident.control.imc.robustness import Robustness, model_error, model_uncertainty, robustness_figure
from piezo_ident.control.imc.synthesis import SynthesisResult, synthesize_controller
from piezo_ident.control.imc.voltage import (MIN_FEASIBLE_STEP_SHARE, NEGLIGIBLE_STEP_LOSS, VoltageDemand, tared,
                                             voltage_demand)

__all__ = [
    "DESIGNS", "IMCDesign", "NominalPrediction", "design_imc", "format_apart",
    "RINGING_RADIUS", "UNIT_CIRCLE_RADIUS", "Factorisation", "factorise", "filter_order", "fractional_delay_zeros",
    "internal_model_tf",
    "MAX_HORIZON_SAMPLES", "MIN_SETTLING_SAMPLES", "check_spec", "continuous_filter", "filter_tf", "solve_tau",
    "Mode", "find_modes", "perturbed_plants", "ModeDecision", "ResonanceReport",
    "MAX_OVERSHOOT", "ROBUST_TOLERANCE", "Check", "check_design",
    "Robustness", "model_error", "model_uncertainty", "robustness_figure",
    "SynthesisResult", "synthesize_controller",
    "MIN_FEASIBLE_STEP_SHARE", "NEGLIGIBLE_STEP_LOSS", "VoltageDemand", "tared", "voltage_demand",
]
