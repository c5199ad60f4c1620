"""Identification of the linear dynamics ``G(s) = K D(s) exp(-s delay_s)`` of an axis, D(0) = 1.

One model form for every kind of data: the static gain K, ``D(s)`` with ``D(0) = 1``, stable poles, no more
zeros than poles, an input delay where the data show one, and the covariance of the roots.

From step recordings (paper section IV-B, eq. 7-8): the steps are found and the records turned into residual
rows (:mod:`.rows`: every sample of each transient, block means of the settled parts; an exact linear map of
data and model) over the parametrisation of :mod:`.layout`.  Several starts (:mod:`.starts`:
Steiglitz-McBride, rise time and overshoot, a grid of poles) rank the candidates; the best few are refined by
least squares on the output error (:mod:`.refine`, which reports a refinement stopped at its budget).
:mod:`.metrics` and :mod:`.uncertainty` give the statistics, :mod:`.checks` refuses what the data cannot
support, :class:`StepFit` (:mod:`.stepfit`) holds the fitted values, :mod:`.orders` picks the step fit's
orders and :func:`fit_step_dynamics` (:mod:`.result`) assembles the MODEL.json section.

From a frequency response (:func:`fit_frequency_response`, :mod:`.frequency`) or a broadband record (chirp,
multisine, PRBS: :func:`fit_broadband`, :mod:`.broadband`): D as factors with D(0) = 1 and an exact ZOH
sampling with a fractional delay (:mod:`.rational`), the order searched to the noise level
(:mod:`.order_search`), the result a :class:`DynamicsEstimate` (:mod:`.estimate`).

:func:`fit_axis_dynamics` (:mod:`.from_files`) is the file layer the CLI and the pipeline call.
"""

from piezo_ident.identify.dynamics.broadband import excitation_lines, fit_broadband
from piezo_ident.identify.dynamics.checks import OrdersNotSupported
from piezo_ident.identify.dynamics.estimate import DynamicsEstimate
from piezo_ident.identify.dynamics.frequency import fit_frequency_response
from piezo_ident.identify.dynamics.from_files import AxisDynamicsFit, fit_axis_dynamics
from piezo_ident.identify.dynamics.metrics import FitMetrics
from piezo_ident.identify.dynamics.rational import sample_dynamics
from piezo_ident.identify.dynamics.records import StepRecord, as_step_records
from piezo_ident.identify.dynamics.result import DynamicsFitResult, fit_step_dynamics
from piezo_ident.identify.dynamics.stepfit import StepFit
from piezo_ident.identify.dynamics.uncertainty import DynamicsUncertainty, RootUncertainty

__all__ = [
    "AxisDynamicsFit",
    "DynamicsEstimate",
    "DynamicsFitResult",
    "DynamicsUncertainty",
    "FitMetrics",
    "OrdersNotSupported",
    "RootUncertainty",
    "StepFit",
    "StepRecord",
    "as_step_records",
    "excitation_lines",
    "fit_axis_dynamics",
    "fit_broadband",
    "fit_frequency_response",
    "fit_step_dynamics",
    "sample_dynamics",
]
