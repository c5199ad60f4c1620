"""The file side of the hysteresis fit: recordings and MODEL.json sections in, a fitted path out.

The numerical fit (:class:`~piezo_ident.identify.hysteresis.pifit.PIFit`) takes arrays and returns
results; only this module reads files: :func:`fit_axis_hysteresis` (what ``fit-hysteresis`` does),
:func:`load_hysteresis` (a model file's hysteresis section), the CLI's parsers and the summary it prints.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from piezo_ident.errors import InputError, ModelError
from piezo_ident.identify.hysteresis.pifit import PIFit
from piezo_ident.models.hysteresis import PIModel


def load_hysteresis(model: dict, axis: str, coupling_from: str | None = None, source: str = "the model") -> PIModel:
    """The hysteresis of ``axes.<axis>`` (or of its coupling path from ``coupling_from``) of a model document.

    Raises
    ------
    ModelError
        When the model holds no hysteresis there, or it is not valid.
    """
    from piezo_ident.io.modelfile import get_section

    return PIModel.from_dict(get_section(model, axis, "hysteresis", source, coupling_from=coupling_from))


@dataclass(frozen=True)
class AxisHysteresisFit:
    """What ``fit-hysteresis`` produces: the fitted path, its model-file section and a summary.

    Attributes
    ----------
    fitter : PIFit
        The fitted estimator (``fitter.model_``, ``fitter.metrics_``).
    section : dict
        The ``hysteresis`` section for MODEL.json (docs/file-formats.md, MODEL.json keys plus
        ``units``, ``metrics``, ``validation``, ``inverse``, ``sample_time``,
        ``source``, ``fit``).
    summary : dict
        The short result summary (for ``--json``).
    axis, from_axis : str
        Output axis, and input axis of a coupling path (None for the direct path).
    data, validation_data : AxisData
        The recordings used (validation may be None).
    dynamics : Dynamics or None
        The D(s) accounted for.
    dynamics_source : str or None
        Where it came from.
    voltage_limits : StatedLimits or None
        The input range in use and where it came from (:func:`piezo_ident.io.limits.stated_limits`); a
        direct path's stated limits (``voltage_limits.stated``) belong in ``axes.<axis>.voltage_limits``
        (see :meth:`axis_fields`).
    """

    fitter: PIFit
    section: dict
    summary: dict
    axis: str
    from_axis: str | None
    data: object
    validation_data: object
    dynamics: object
    dynamics_source: str | None
    voltage_limits: object = None

    def axis_fields(self) -> dict | None:
        """The fields of ``axes.<axis>`` to write with the section (:func:`piezo_ident.io.limits.limits_fields`)."""
        from piezo_ident.io.limits import limits_fields

        return limits_fields(self.voltage_limits, self.from_axis)

    @property
    def where(self) -> str:
        """The section's place in MODEL.json, e.g. ``axes.z.coupling.y.hysteresis``."""
        return (f"axes.{self.axis}.coupling.{self.from_axis}.hysteresis" if self.from_axis
                else f"axes.{self.axis}.hysteresis")

    def text(self, model_path=None) -> str:
        """The few lines ``fit-hysteresis`` prints (see :func:`summary_text`)."""
        return summary_text(self, model_path)


def _auto_or_whole(value, message: str) -> int | str:
    """``'auto'`` or the whole number of a CLI string; ``message`` (with ``{value}``) when it is neither."""
    text = str(value).strip().lower()
    if text == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise InputError(message.format(value=repr(value))) from None


def parse_operators(value) -> int | str:
    """``'auto'`` or a positive integer, from a CLI string."""
    n = _auto_or_whole(value, "--operators must be a whole number or 'auto', not {value}")
    if n != "auto" and not 1 <= n <= 100:
        raise InputError(f"--operators must be between 1 and 100, not {n}")
    return n


def parse_delay(value) -> int | str:
    """``'auto'`` or a number of samples >= 0, from a CLI string."""
    d = _auto_or_whole(value, "--delay must be 'auto' or a whole number of samples, not {value}")
    if d != "auto" and d < 0:
        raise InputError(f"--delay must be >= 0 samples, not {d}")
    return d


def fit_axis_hysteresis(data_path, axis: str, *, model_path=None, from_axis: str | None = None,
                        validate_path=None, operators="15", delay="auto", start_s: float | None = None,
                        monotone: bool = False, with_dynamics: bool = False,
                        voltage_limits_v: tuple[float, float] | None = None,
                        time_col=None, input_col=None, output_col=None, output_unit: str | None = None,
                        sample_time_s: float | None = None,
                        sensor_gain_um_per_v: float | None = None,
                        trust_units: bool = False) -> AxisHysteresisFit:
    """Fit the hysteresis of one path from a recording file (the library side of ``fit-hysteresis``).

    Parameters
    ----------
    data_path : path-like
        The recording (see :func:`piezo_ident.io.recording.load_axis_data`).
    axis : str
        Output axis.
    model_path : path-like, optional
        An existing MODEL.json: its dynamics for this path (when present) are
        accounted for, and its ``voltage_limits`` are the stated input range.
    from_axis : str, optional
        Input axis of a coupling path (e.g. ``'y'`` with ``axis='z'``: U_y -> z);
        such a path is fitted with free-sign weights (``invertible=False``).
    validate_path : path-like, optional
        A held-out recording (same columns) for the validation metrics.
    operators : int, 'auto' or str
    delay : int, 'auto' or str
    start_s : float, optional
        Start-up to exclude, in s; also excluded from the validation metrics when it is shorter than
        half the validation recording (else they use every sample of it).
    monotone, with_dynamics : bool
        ``with_dynamics`` requires dynamics for this path in ``model_path``.
    voltage_limits_v : (float, float), optional
        Stated input range (default: the model file's, else the plan's when the recording is a file of a
        plan, else ±10 V: :func:`piezo_ident.io.limits.stated_limits`).  A recording whose input leaves
        the default range is refused, one that leaves a stated range warned about
        (:func:`piezo_ident.io.limits.check_input_range`).
    time_col, input_col, output_col, output_unit, sample_time_s, sensor_gain_um_per_v
        The recording options (docs/file-formats.md, recordings; :func:`piezo_ident.io.recording.load_axis_data`).
    trust_units : bool
        Accept a scale no piezo actuator has (refused otherwise, naming the likely unit mistake:
        :func:`piezo_ident.io.units.check_plausible_scale`, a sample time far from the model's other sections:
        :func:`piezo_ident.io.units.check_sample_time_agrees`).

    Returns
    -------
    AxisHysteresisFit

    Raises
    ------
    InputError, ModelError, FitError
    """
    from piezo_ident.io.modelfile import load_model, path_section, source_name
    from piezo_ident.io.recording import load_axis_data
    from piezo_ident.io.axes import check_axis
    from piezo_ident.models.dynamics import Dynamics

    axis = check_axis(axis)
    if from_axis is not None:
        from_axis = check_axis(from_axis, "input axis")
    if from_axis == axis:
        from_axis = None
    n_ops = parse_operators(operators)
    d = parse_delay(delay)
    rec_kw = dict(time_col=time_col, input_col=input_col, output_col=output_col, output_unit=output_unit,
                  sample_time_s=sample_time_s, sensor_gain_um_per_v=sensor_gain_um_per_v, trust_units=trust_units)
    model_doc = None
    if model_path is not None and Path(model_path).exists():
        model_doc = load_model(model_path)
    dynamics, dyn_source = None, None
    if model_doc is not None:
        holder = path_section(model_doc, axis, from_axis)
        if isinstance(holder.get("dynamics"), dict):
            dynamics = Dynamics.from_dict(holder["dynamics"])
            dyn_source = source_name(model_path)
    if with_dynamics and dynamics is None:
        where = f"the coupling path from {from_axis} to {axis}" if from_axis else f"axis {axis}"
        if model_doc is None:
            raise ModelError(f"--with-dynamics needs dynamics for {where} in the model file, "
                             f"but {model_path} does not exist yet; run fit-dynamics first")
        raise ModelError(f"--with-dynamics needs dynamics for {where}, but model file {model_path} has none; "
                         "run fit-dynamics first")
    data = load_axis_data(data_path, axis, from_axis=from_axis, **rec_kw)
    val = load_axis_data(validate_path, axis, from_axis=from_axis, **rec_kw) if validate_path else None
    from piezo_ident.io.limits import check_input_range, input_range, stated_limits
    from piezo_ident.io.units import check_plausible_scale, check_sample_time_agrees

    limits = stated_limits(data_path, from_axis or axis, given=voltage_limits_v, model_doc=model_doc,
                           model_name=None if model_path is None else Path(model_path).name)
    replacing = f"axes.{axis}.coupling.{from_axis}.hysteresis" if from_axis else f"axes.{axis}.hysteresis"
    for rec in (data, val):
        if rec is not None:
            # the unit mistake first: its sentence says more than "outside the range" does
            check_plausible_scale(rec, output_unit=output_unit, sensor_gain_um_per_v=sensor_gain_um_per_v,
                                  limits=limits, trust_units=trust_units)
            check_sample_time_agrees(model_doc, rec.sample_time_s, src=Path(rec.source).name,
                                     time_col=rec.recording.time_col, replacing=replacing, trust_units=trust_units)
            check_input_range(rec.input_v, limits, recording=f"recording {Path(rec.source).name}",
                              column=rec.input_col)
    invertible = from_axis is None
    fitter = PIFit(n_operators=n_ops, delay=d, start_s=start_s, monotone=monotone, invertible=invertible,
                   dynamics=dynamics, voltage_limits_v=limits.limits_v)
    fitter.fit(data.input_v, data.output_um, data.sample_time_s, recording=f"recording {Path(data.source).name}")
    val_metrics = None
    if val is not None:
        val_start = start_s if start_s is not None and start_s < val.n_samples * val.sample_time_s / 2 else None
        val_metrics = fitter.evaluate(val.input_v, val.output_um, val.sample_time_s, start_s=val_start,
                                      recording=f"validation recording {Path(val.source).name}")
    model = fitter.model_
    res = fitter.result_
    memory_s = [] if res.memory.window is None else [list(res.memory.window.seconds(data.sample_time_s))]
    units = {"input": "V", "output": "um", "radii": "V", "weights": "um/V", "offset": "um",
             "initial_state": "V", "delay_samples": "samples", "sample_time": "s"}
    section = model.to_dict()
    section["units"] = units
    section["metrics"] = fitter.metrics_.to_dict()
    if val_metrics is not None:
        section["validation"] = dict(val_metrics.to_dict(), source=Path(val.source).name)
    if invertible:
        section["inverse"] = model.inverse().to_dict()
    section["sample_time"] = float(data.sample_time_s)
    section["source"] = Path(data.source).name
    section["input_range_v"] = input_range(data.input_v)
    section["fit"] = {
        "method": "variable projection over the radii; weights by constrained least squares (the least-squares "
                  "solution where it meets every constraint, else cvxpy/OSQP: see solver)",
        "settings": fitter.get_params(),
        "n_operators": int(model.n_operators),
        "delay": "estimated" if d == "auto" else "given",
        "initial_state": res.initial_state_method,
        "dynamics_accounted": bool(res.dynamics_accounted),
        "dynamics_source": dyn_source,
        "input_column": data.input_col, "output_column": data.output_col,
        "transients_excluded_s": [w for w in res.excluded_s if w not in memory_s],
        "memory": res.memory.record(data.sample_time_s),
        "voltage_limits_from": limits.source,
        "solver": res.solver,
        "operator_table": res.operator_table,
    }
    path_name = f"{from_axis}->{axis}" if from_axis else axis
    summary = {
        "axis": axis, "from_axis": from_axis, "path": path_name, "n_operators": int(model.n_operators),
        "delay_samples": int(model.delay_samples), "dynamics_accounted": bool(res.dynamics_accounted),
        "invertible": bool(model.is_invertible()), "metrics": fitter.metrics_.to_dict(),
        "validation": None if val_metrics is None else val_metrics.to_dict(),
        "operator_table": res.operator_table, "source": Path(data.source).name,
        "transients_excluded_s": [w for w in res.excluded_s if w not in memory_s],
        "memory_excluded_s": memory_s[0] if memory_s else None,
        "memory": res.memory.record(data.sample_time_s),
        "voltage_limits_v": list(limits.limits_v), "voltage_limits_from": limits.source,
    }
    return AxisHysteresisFit(fitter=fitter, section=section, summary=summary, axis=axis, from_axis=from_axis,
                             data=data, validation_data=val, dynamics=dynamics, dynamics_source=dyn_source,
                             voltage_limits=limits)


def summary_text(fit: AxisHysteresisFit, model_path=None) -> str:
    """The few lines ``fit-hysteresis`` prints."""
    s = fit.summary
    m = s["metrics"]
    lines = [f"fit-hysteresis {s['path']}: {s['n_operators']} operators, delay {s['delay_samples']} samples, "
             f"dynamics {'accounted for' if s['dynamics_accounted'] else 'not accounted for'}"
             + ("" if s["from_axis"] else f", {'invertible' if s['invertible'] else 'NOT invertible'}")]
    if s["operator_table"]:
        lines.append("  operators  train RMS %  held-out RMS %  held-out max %")
        for row in s["operator_table"]:
            mark = "  <- chosen" if row.get("chosen") else ""
            lines.append(f"  {row['n_operators']:>9}  {row['train_rms_pct']:11.3f}  {row['heldout_rms_pct']:14.3f}"
                         f"  {row['heldout_max_pct']:14.3f}{mark}")

    def fmt(label, mm):
        return (f"  {label:<10} RMS {mm['rms_error_um']:.4g} µm ({mm['rms_error_pct']:.3g} %), "
                f"max {mm['max_error_um']:.4g} µm ({mm['max_error_pct']:.3g} %) of {mm['output_range_um']:.4g} µm; "
                f"straight line: RMS {mm['line_rms_error_pct']:.3g} %, max {mm['line_max_error_pct']:.3g} %")

    if s.get("transients_excluded_s"):
        ranges = ", ".join(f"{a:.4g}-{b:.4g} s" for a, b in s["transients_excluded_s"][:5])
        more = len(s["transients_excluded_s"]) - 5
        lines.append(f"  transients left out of the fit: {ranges}" + (f" and {more} more" if more > 0 else ""))
    if s.get("memory_excluded_s"):
        a, b = s["memory_excluded_s"]
        lines.append(f"  start left out of the fit (before the input had swept its range): {a:.4g}-{b:.4g} s")
    elif (s.get("memory") or {}).get("initial_state") == "estimated per operator":
        lines.append(f"  start: the operator states the actuator's history left, fitted per operator up to "
                     f"{s['memory']['wiped_s']:.4g} s (where the input had swept its range)")
    if s.get("voltage_limits_from") == "plan":
        lo, hi = s["voltage_limits_v"]
        lines.append(f"  voltage limits {lo:g} to {hi:g} V, from the plan the recording belongs to")
    lines.append(fmt("fit", m))
    if s["validation"]:
        lines.append(fmt("validation", s["validation"]))
    if model_path is not None:
        lines.append(f"wrote {fit.where} to {model_path}")
    return "\n".join(lines)
