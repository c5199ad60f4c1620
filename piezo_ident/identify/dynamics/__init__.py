"""Fit D(s) (zeros, poles, D(0) = 1) and the static gain K to step recordings (paper section IV-B, eq. 7-8).

The model (:mod:`.layout`): one form for every kind of data, the static gain K and
``D(s) = n(s) / d(s)`` with ``D(0) = 1`` and stability by construction, no more zeros than poles;
the result carries the covariance of the roots (:mod:`.uncertainty`).

Estimation from steps: the steps are found and the records turned into residual rows (:mod:`.rows`:
every sample of each transient, block means of the settled parts; an exact linear map of data and
model).  Several starts (:mod:`.starts`: Steiglitz-McBride, rise time and overshoot, a grid of poles),
each completed by linear least squares, rank the candidates; the best few are refined by
``scipy.optimize.least_squares`` on the output error of all parameters jointly (:mod:`.refine`, which
also reports a refinement that stopped at its budget).  The statistics (fit percentage, residual RMS,
noise) are over every sample (:mod:`.metrics`); :mod:`.checks` refuses what the data cannot support and
words the warnings.  :class:`StepFit` (:mod:`.stepfit`) holds the fitted values; :mod:`.orders` picks
the orders (2/2, BIC for coupling paths and as a fallback, the check for a third pole);
:func:`fit_step_dynamics` (:mod:`.result`) assembles the MODEL.json section; :func:`fit_axis_dynamics`
(:mod:`.from_files`) is the file layer the CLI and the pipeline call.
"""

from piezo_ident.identify.dynamics.checks import OrdersNotSupported
from piezo_ident.identify.dynamics.from_files import AxisDynamicsFit, fit_axis_dynamics
from piezo_ident.identify.dynamics.metrics import FitMetrics
from piezo_ident.identify.dynamics.records import StepRecord, as_step_records
from piezo_ident.identify.dynamics.result import DynamicsFitResult, fit_step_dynamics
from piezo_ident.identify.dynamics.stepfit import StepFit
from piezo_ident.identify.dynamics.uncertainty import DynamicsUncertainty, RootUncertainty

__all__ = [
    "AxisDynamicsFit",
    "DynamicsFitResult",
    "DynamicsUncertainty",
    "FitMetrics",
    "OrdersNotSupported",
    "RootUncertainty",
    "StepFit",
    "StepRecord",
    "as_step_records",
    "fit_axis_dynamics",
    "fit_step_dynamics",
]
