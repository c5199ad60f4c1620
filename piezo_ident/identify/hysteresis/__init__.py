"""Identification of a Prandtl-Ishlinskii hysteresis model (paper eq. 2) and its exact inverse's conditions.

Modules, by responsibility:

- :mod:`.pifit`: :class:`PIFit`, the estimator (arrays in, :class:`HysteresisFit` out);
- :mod:`.bank`: the compiled play bank with derivatives, filtered through D(s);
- :mod:`.weights`: the constrained weights (cvxpy + OSQP);
- :mod:`.radii`: the radii search (variable projection, starts, swap moves);
- :mod:`.delay`: the delay and initial-state scans;
- :mod:`.checks`, :mod:`.metrics`: the recording's checks, the errors of a model;
- :mod:`.from_files`: recordings and MODEL.json sections (:func:`fit_axis_hysteresis`).
"""

from piezo_ident.identify.hysteresis.bank import model_output
from piezo_ident.identify.hysteresis.from_files import (AxisHysteresisFit, fit_axis_hysteresis, load_hysteresis,
                                                        parse_delay, parse_operators, summary_text)
from piezo_ident.identify.hysteresis.metrics import FitMetrics
from piezo_ident.identify.hysteresis.pifit import AUTO_OPERATOR_CANDIDATES, HysteresisFit, PIFit, fit_hysteresis
from piezo_ident.identify.hysteresis.weights import constrained_weights

__all__ = ["AUTO_OPERATOR_CANDIDATES", "AxisHysteresisFit", "FitMetrics", "HysteresisFit", "PIFit",
           "constrained_weights", "fit_axis_hysteresis", "fit_hysteresis", "load_hysteresis", "model_output",
           "parse_delay", "parse_operators", "summary_text"]
