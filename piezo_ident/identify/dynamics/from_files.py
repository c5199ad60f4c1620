"""The file layer of the dynamics fit: recordings and MODEL.json in, the fitted section out.

The numerical fit (:func:`piezo_ident.identify.dynamics.result.fit_step_dynamics`,
:class:`piezo_ident.identify.dynamics.stepfit.StepFit`) takes arrays; this is the one thin layer that
reads the recording files of a path and refuses a foreign model file before minutes of fitting.
Writing the section is the caller's (``update_model(model_path, fit.axis, "dynamics", fit.section,
coupling_from=fit.from_axis)``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from piezo_ident.errors import InputError
from piezo_ident.identify.dynamics.result import fit_step_dynamics, summary_text
from piezo_ident.identify.dynamics.stepfit import StepFit


@dataclass(frozen=True)
class AxisDynamicsFit:
    """The dynamics of one path fitted from recording files (what ``fit-dynamics`` writes and prints).

    Attributes
    ----------
    fitter : StepFit
        The fitted model (D(s) in ``fitter.dynamics_``, K in ``fitter.static_gain_``).
    section : dict
        What goes to ``axes.<axis>.dynamics`` (or ``axes.<axis>.coupling.<from_axis>.dynamics``)
        of MODEL.json.
    summary : dict
        The short result summary (for ``--json``), with ``model``, ``axis`` and ``from_axis``.
    axis, from_axis : str
        Output axis, and input axis of a coupling path (None for the direct path).
    data : list of AxisData
        The recordings fitted.
    validation_data : list of AxisData or None
        The recordings the fit was validated on.
    """

    fitter: StepFit
    section: dict
    summary: dict
    axis: str
    from_axis: str | None
    data: list
    validation_data: list | None

    @property
    def where(self) -> str:
        """The section's place in MODEL.json, e.g. ``axes.z.coupling.y.dynamics``."""
        return f"axes.{self.axis}.coupling.{self.from_axis}.dynamics" if self.from_axis else f"axes.{self.axis}.dynamics"

    def text(self) -> str:
        """A tfest/compare-style summary (D(s), K, the roots with their std, fit, noise)."""
        return summary_text(self.fitter, self.section)


def fit_axis_dynamics(data_paths, axis: str, *, model_path=None, from_axis: str | None = None,
                      n_zeros: int | None = None, n_poles: int | None = None, validate_paths=(),
                      time_col=None, input_col=None, output_col=None, output_unit: str | None = None,
                      sample_time_s: float | None = None,
                      sensor_gain_um_per_v: float | None = None) -> AxisDynamicsFit:
    """Fit D(s) and K of one path to step recording files (the library side of ``fit-dynamics``).

    Parameters
    ----------
    data_paths : path-like or sequence of path-like
        Step recordings of the path (see :func:`piezo_ident.io.recording.load_axis_data`), fitted
        together: one D(s), a baseline per file, an amplitude per step.
    axis : {'y', 'z'}
        Output axis.
    model_path : path-like, optional
        The MODEL.json the section is for: when it exists it must be a piezo-ident model (checked
        before fitting); named in the summary.
    from_axis : {'y', 'z'}, optional
        Input axis of a coupling path (e.g. ``'y'`` with ``axis='z'``: U_y -> z); its orders, when
        not given, are chosen by BIC.  Equal to ``axis`` (or None): the direct path.
    n_zeros, n_poles : int, optional
        Orders of D(s) (see :func:`piezo_ident.identify.dynamics.result.fit_step_dynamics`).
    validate_paths : sequence of path-like
        Other step recordings (same columns) for the validation metrics.
    time_col, input_col, output_col, output_unit, sample_time_s, sensor_gain_um_per_v
        The recording options (see :func:`piezo_ident.io.recording.load_axis_data`).

    Returns
    -------
    AxisDynamicsFit

    Raises
    ------
    InputError
        A recording that cannot be read or fitted (no step, no baseline, a step lost in the noise).
    ModelError
        ``model_path`` exists but is not a piezo-ident model.
    FitError
        Orders the data cannot support, or every refinement failed.
    """
    from pathlib import Path

    from piezo_ident.io.modelfile import load_model, name_sources
    from piezo_ident.io.recording import load_axis_data
    from piezo_ident.io.units import warn_implausible_scale

    paths = _paths(data_paths)
    if not paths:
        raise InputError("give at least one step recording to fit the dynamics to")
    if from_axis == axis:
        from_axis = None
    kw = dict(from_axis=from_axis, input_col=input_col, output_col=output_col, time_col=time_col,
              output_unit=output_unit, sample_time_s=sample_time_s, sensor_gain_um_per_v=sensor_gain_um_per_v)
    records = [load_axis_data(p, axis, **kw) for p in paths]
    validation = [load_axis_data(p, axis, **kw) for p in _paths(validate_paths)] or None
    if model_path is not None and Path(model_path).exists():
        load_model(model_path)  # refuse a foreign file before fitting, not after
    for rec in records + (validation or []):
        # a step recording's output range over its input range is the static gain, overshoot aside
        warn_implausible_scale(rec, output_unit=output_unit, sensor_gain_um_per_v=sensor_gain_um_per_v)
    result = fit_step_dynamics(records, n_zeros=n_zeros, n_poles=n_poles, coupling=from_axis is not None,
                               validate=validation)
    name_sources(result.section)     # provenance by file name, never a machine's absolute path
    summary = dict(result.summary)
    if model_path is not None:
        summary["model"] = str(model_path)
    summary.update(axis=axis, from_axis=from_axis)
    return AxisDynamicsFit(result.fitter, result.section, summary, axis, from_axis, records, validation)


def _paths(value) -> list:
    if value is None:
        return []
    if isinstance(value, (str, os.PathLike)):
        return [value]
    return list(value)
