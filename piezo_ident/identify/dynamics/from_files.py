"""The file layer of the dynamics fit: data files and MODEL.json in, the fitted section out.

:func:`fit_axis_dynamics` takes step recordings, a broadband recording or a frequency-response file and
decides by the data which fit they call for (:mod:`piezo_ident.identify.dynamics.kinds`: an FRF file by its
columns; a time recording whose input is a few clean steps -> the step fit; any other input -> the
broadband fit), unless ``kind`` forces one.  The numerical fits take arrays
(:func:`~piezo_ident.identify.dynamics.result.fit_step_dynamics`,
:func:`~piezo_ident.identify.dynamics.broadband.fit_broadband`,
:func:`~piezo_ident.identify.dynamics.frequency.fit_frequency_response`); this is the one thin layer that
reads the files and refuses a foreign model file before minutes of fitting.  Writing the section is the
caller's (``update_model(model_path, fit.axis, "dynamics", fit.section, coupling_from=fit.from_axis)``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from piezo_ident.errors import FitError, InputError
from piezo_ident.identify.dynamics.kinds import check_kind, time_record_kind
from piezo_ident.identify.dynamics.result import fit_step_dynamics, summary_text


@dataclass(frozen=True)
class AxisDynamicsFit:
    """The dynamics of one path fitted from data files (what ``fit-dynamics`` writes and prints).

    Attributes
    ----------
    fitter : StepFit or None
        The step fit (D(s) in ``fitter.dynamics_``, K in ``fitter.static_gain_``); None for the other kinds.
    section : dict
        What goes to ``axes.<axis>.dynamics`` (or ``axes.<axis>.coupling.<from_axis>.dynamics``)
        of MODEL.json.
    summary : dict
        The short result summary (for ``--json``), with ``kind``, ``model``, ``axis`` and ``from_axis``.
    axis, from_axis : str
        Output axis, and input axis of a coupling path (None for the direct path).
    data : list
        The recordings fitted (AxisData), or the frequency response (one FrequencyResponse).
    validation_data : list of AxisData or None
        The recordings a step fit was validated on.
    kind : {'step', 'broadband', 'frf'}
        The fit made.
    estimate : DynamicsEstimate or None
        The broadband or frequency-response fit.
    kind_reason : str
        Why this kind (the data's rule, or "given").
    voltage_limits : StatedLimits or None
        The input range the recordings were checked against (None for a frequency response), see
        :func:`piezo_ident.io.limits.stated_limits`.
    """

    fitter: object
    section: dict
    summary: dict
    axis: str
    from_axis: str | None
    data: list
    validation_data: list | None
    kind: str = "step"
    estimate: object = None
    kind_reason: str = field(default="", compare=False)
    voltage_limits: object = field(default=None, compare=False)

    def axis_fields(self) -> dict | None:
        """The fields of ``axes.<axis>`` to write with the section (:func:`piezo_ident.io.limits.limits_fields`)."""
        from piezo_ident.io.limits import limits_fields

        return limits_fields(self.voltage_limits, self.from_axis)

    @property
    def where(self) -> str:
        """The section's place in MODEL.json, e.g. ``axes.z.coupling.y.dynamics``."""
        return f"axes.{self.axis}.coupling.{self.from_axis}.dynamics" if self.from_axis else f"axes.{self.axis}.dynamics"

    @property
    def dynamics(self):
        """The fitted D(s) with its input delay (:class:`~piezo_ident.models.dynamics.Dynamics`)."""
        return self.fitter.dynamics_ if self.fitter is not None else self.estimate.delayed_dynamics

    @property
    def static_gain(self) -> float:
        """K in µm/V."""
        return float(self.fitter.static_gain_ if self.fitter is not None else self.estimate.static_gain)

    def to_tf(self, pade: int | None = None):
        """The fitted path ``K D(s)`` (times a Padé approximant of order ``pade`` of its delay) for python-control.

        See :meth:`piezo_ident.models.dynamics.Dynamics.to_tf`.
        """
        return self.dynamics.to_tf(self.static_gain, pade=pade)

    @property
    def fit_percent(self) -> float:
        return float(self.fitter.metrics_.fit_percent if self.fitter is not None
                     else self.estimate.metrics["fit_percent"])

    def text(self, verbose: bool = False) -> str:
        """A tfest/compare-style summary (D(s), K, the delay, the roots with their std, fit, noise)."""
        if self.fitter is not None:
            return summary_text(self.fitter, self.section, verbose)
        from piezo_ident.identify.dynamics.orders import candidates_text

        what = "the frequency response" if self.kind == "frf" else "the broadband record"
        lines = [self.estimate.text(what)]
        sel = self.section["order_selection"]
        z, p = sel["chosen"]
        if not sel["forced"]:
            n = sum(1 for c in sel["candidates"] if "error" not in c)
            lines.append(f"  orders {z}/{p} chosen by BIC among {n} fitted candidates"
                         + ("" if verbose else " (--verbose lists them)"))
        if verbose:
            lines.append(candidates_text(sel, *(("rel. RMS %", 100.0, "/noise") if self.kind == "frf"
                                                  else ("RMS nm", 1e3, "xcorr"))))
        return "\n".join(lines)


def fit_axis_dynamics(data_paths, axis: str, *, model_path=None, from_axis: str | None = None,
                      n_zeros: int | None = None, n_poles: int | None = None, validate_paths=(),
                      time_col=None, input_col=None, output_col=None, output_unit: str | None = None,
                      sample_time_s: float | None = None, sensor_gain_um_per_v: float | None = None,
                      kind: str = "auto", delay: str = "auto",
                      voltage_limits_v: tuple[float, float] | None = None, band_hz=None,
                      weighting: str | None = None, frf_columns: dict | None = None,
                      frequency_unit: str | None = None,
                      trust_units: bool = False) -> AxisDynamicsFit:
    """Fit K, D(s) and an input delay of one path to data files (the library side of ``fit-dynamics``).

    The kind of data decides the fit (``kind='auto'``, :mod:`piezo_ident.identify.dynamics.kinds`):

    * a frequency-response file (columns ``f`` and ``re``/``im`` or a magnitude and phase, no time column)
      -> :func:`~piezo_ident.identify.dynamics.frequency.fit_frequency_response`;
    * time recordings whose input is piecewise constant with at most 50 steps -> the step fit (all files
      together: one D(s), a baseline per file, an amplitude per step);
    * any other time recording (chirp, multisine, PRBS, noise) -> the broadband fit (one file), which
      refuses an input not rich enough for the model.

    Parameters
    ----------
    data_paths : path-like or sequence of path-like
        The data files (see above).
    axis : str
        Output axis.
    model_path : path-like, optional
        The MODEL.json the section is for: when it exists it must be a piezo-ident model (checked
        before fitting); named in the summary.
    from_axis : str, optional
        Input axis of a coupling path (e.g. ``'y'`` with ``axis='z'``: U_y -> z).  Equal to ``axis``
        (or None): the direct path.
    n_zeros, n_poles : int, optional
        Orders of D(s); those not given are chosen from the data (BIC against the noise level).
    validate_paths : sequence of path-like
        Other step recordings (same columns) for the validation metrics of a step fit.
    time_col, input_col, output_col, output_unit, sample_time_s, sensor_gain_um_per_v
        The recording options (see :func:`piezo_ident.io.recording.load_axis_data`).  For a frequency
        response, ``output_unit`` and ``sensor_gain_um_per_v`` as for recordings, and ``sample_time_s``
        says it was measured on the sampled rig at that sample time (compared as the ZOH-sampled model,
        and written as the model's sample time); without it the response is continuous-time.
    kind : {'auto', 'step', 'broadband', 'frf'}
        Force the fit instead of the rule above.
    delay : {'auto', 'fit', 'none'}
        The input delay: fitted when the data show one (``'auto'``: the step fit when a dead time pays for
        its parameter, the other fits up to 20 samples), always, or never.
    voltage_limits_v : (float, float), optional
        The amplifier's input range in V (default: the model file's, else the plan's when the recordings are
        files of a plan, else ±10 V); a time recording whose input leaves the default range is refused, one
        that leaves a stated range warned about (:func:`piezo_ident.io.limits.check_input_range`).  The
        section records the input range the recordings covered (``input_range_v``).
    band_hz : (float, float), optional
        Fit a frequency response only within this band (Hz); its error there is the headline.
    weighting : {'relative', 'absolute', 'coherence'}, optional
        The error a frequency-response fit minimises (default: coherence when the file has one, else relative).
    frf_columns : dict, optional
        Columns of a frequency-response file named for its quantities (``{"f": "Freq", "re": "Real"}``).
    frequency_unit : {'hz', 'rad/s'}, optional
        The unit of a frequency column without a header unit.
    trust_units : bool
        Accept a time recording whose scale no piezo actuator has (refused otherwise, naming the likely unit
        mistake: :func:`piezo_ident.io.units.check_plausible_scale`), or whose sample time is far from the
        model's other sections' (:func:`piezo_ident.io.units.check_sample_time_agrees`).

    Returns
    -------
    AxisDynamicsFit

    Raises
    ------
    InputError
        A file that cannot be read or fitted (no step and not broadband either, an input not rich enough,
        an FRF with frequencies not increasing ...), mixed kinds of files, several broadband or FRF files.
    ModelError
        ``model_path`` exists but is not a piezo-ident model.
    FitError
        Orders the data cannot carry, or no fit converged.
    """
    from pathlib import Path

    from piezo_ident.identify.dynamics.orders import DELAY_MODES
    from piezo_ident.io.frf import file_kind
    from piezo_ident.io.modelfile import load_model
    from piezo_ident.io.axes import check_axis
    from piezo_ident.io.recording import load_axis_data

    check_kind(kind)
    if delay not in DELAY_MODES:
        raise InputError(f"the delay must be one of {', '.join(DELAY_MODES)}, not {delay!r}")
    paths = _paths(data_paths)
    if not paths:
        raise InputError("give at least one step recording, broadband recording or frequency-response file "
                         "to fit the dynamics to")
    axis = check_axis(axis)
    if from_axis is not None:
        from_axis = check_axis(from_axis, "input axis")
    if from_axis == axis:
        from_axis = None
    kw = dict(from_axis=from_axis, input_col=input_col, output_col=output_col, time_col=time_col,
              output_unit=output_unit, sample_time_s=sample_time_s, sensor_gain_um_per_v=sensor_gain_um_per_v,
              trust_units=trust_units)
    records = None
    if (frf_columns or frequency_unit is not None) and kind == "auto":
        kind = "frf"                       # columns named for a frequency response: it is one
    if kind != "frf":
        try:
            records = [load_axis_data(p, axis, **kw) for p in paths]
        except InputError as exc:
            # not time recordings of this axis: a frequency-response file? (decided by its columns)
            if kind != "auto":
                raise
            try:
                is_frf = any(file_kind(p) == "frequency_response" for p in paths)
            except InputError:
                raise exc from None
            if not is_frf:
                raise
    if records is None:
        if len(paths) > 1:
            raise InputError(f"give one frequency-response file on its own, not {len(paths)} files "
                             f"({', '.join(str(p) for p in paths)})")
        if any(v is not None for v in (time_col, input_col, output_col)) or validate_paths:
            raise InputError(f"{paths[0]} is a frequency response: --time-col, --input-col, --output-col and "
                             "--validate apply to time recordings only")
        if model_path is not None and Path(model_path).exists():
            load_model(model_path)
        return _fit_frf(paths[0], axis, from_axis, model_path, n_zeros, n_poles, output_unit, sample_time_s,
                        sensor_gain_um_per_v, delay, "given" if kind == "frf" else "its columns are a frequency response",
                        band_hz=band_hz, weighting=weighting, frf_columns=frf_columns, frequency_unit=frequency_unit)
    if frf_columns or frequency_unit is not None:
        raise InputError("--freq-col, --response-col and --freq-unit apply to frequency-response files, not to "
                         "time recordings")
    if band_hz is not None or weighting is not None:
        raise InputError("--band and --weighting apply to frequency-response files; for a broadband recording, "
                         "estimate its response first (piezo-ident frf) and fit that")
    validation = [load_axis_data(p, axis, **kw) for p in _paths(validate_paths)] or None
    model_doc = None
    if model_path is not None and Path(model_path).exists():
        model_doc = load_model(model_path)  # refuse a foreign file before fitting, not after
    units = dict(output_unit=output_unit, sensor_gain_um_per_v=sensor_gain_um_per_v, trust_units=trust_units)
    replacing = f"axes.{axis}.coupling.{from_axis}.dynamics" if from_axis else f"axes.{axis}.dynamics"
    limits = _checked_limits(paths[0], records + (validation or []), from_axis or axis, voltage_limits_v,
                             model_doc, model_path, units, replacing)
    return _with_limits(_fit_records(records, validation, axis, from_axis, model_path, n_zeros, n_poles, kind,
                                     delay, units, limits), limits, records)


def _checked_limits(first_path, records, in_axis, given, model_doc, model_path, units, replacing):
    """The input range in use, with every recording's input checked against it (refused or warned).

    Before it, what a unit mistake would give (:func:`piezo_ident.io.units.check_plausible_scale` without the
    gain, which the kind of fit decides, and :func:`piezo_ident.io.units.check_sample_time_agrees`).
    """
    from pathlib import Path

    from piezo_ident.io.limits import check_input_range, stated_limits
    from piezo_ident.io.units import check_plausible_scale, check_sample_time_agrees

    limits = stated_limits(first_path, in_axis, given=given, model_doc=model_doc,
                           model_name=None if model_path is None else Path(model_path).name)
    for rec in records:
        check_plausible_scale(rec, limits=limits, check_gain=False, **units)
        check_sample_time_agrees(model_doc, rec.sample_time_s, src=Path(rec.source).name,
                                 time_col=rec.recording.time_col, replacing=replacing,
                                 trust_units=units["trust_units"])
        check_input_range(rec.input_v, limits, recording=f"recording {Path(rec.source).name}", column=rec.input_col,
                          stacklevel=4)
    return limits


def _with_limits(fit: AxisDynamicsFit, limits, records) -> AxisDynamicsFit:
    """The fit with the input range its recordings covered recorded (``input_range_v``) and its limits attached."""
    from dataclasses import replace

    import numpy as np

    from piezo_ident.io.limits import input_range

    fit.section["input_range_v"] = input_range(np.concatenate([r.input_v for r in records]))
    return replace(fit, voltage_limits=limits)


def _fit_records(records, validation, axis, from_axis, model_path, n_zeros, n_poles, kind, delay, units,
                 limits) -> AxisDynamicsFit:
    """The step or broadband fit of time recordings (``kind`` 'auto' decides by the data).

    ``units`` are the keyword arguments of :func:`piezo_ident.io.units.check_plausible_scale` (the recording
    options and ``trust_units``): the static gain is checked against a piezo actuator's.
    """
    from piezo_ident.identify.dynamics.checks import creep_like_message, creep_like_roots
    from piezo_ident.io.modelfile import name_sources
    from piezo_ident.io.units import check_plausible_scale

    kinds = {}
    if kind == "auto":
        kinds = {r.source: time_record_kind(r.input_v, r.output_um, r.sample_time_s, r.source) for r in records}
        found = {k.kind for k in kinds.values()}
        if len(found) > 1:
            detail = "; ".join(f"{src}: {k.kind} ({k.reason})" for src, k in kinds.items())
            raise InputError(f"the recordings are of different kinds ({detail}): fit step recordings together, "
                             "or one broadband recording, or force one with --kind")
        kind = found.pop()
    if kind == "broadband":
        if len(records) > 1:
            raise InputError(f"a broadband fit takes one recording, not {len(records)} "
                             f"({', '.join(r.source for r in records)}); fit them one at a time")
        if validation:
            raise InputError("--validate takes the step recordings of a step fit; a broadband fit is checked "
                             "by its own residual (fit %, the residual-input cross-correlation)")
        reason = kinds[records[0].source].reason if kinds else "given"
        fit = _fit_broadband(records[0], axis, from_axis, model_path, n_zeros, n_poles, delay, reason,
                             auto=bool(kinds))
        check_plausible_scale(records[0], fit.static_gain, limits=limits, **units)
        return fit
    reason = "; ".join(k.reason for k in kinds.values()) if kinds else "given"
    for rec in records + (validation or []):
        # a step recording's output range over its input range is the static gain, overshoot aside
        check_plausible_scale(rec, limits=limits, **units)
    result = fit_step_dynamics(records, n_zeros=n_zeros, n_poles=n_poles, coupling=from_axis is not None,
                               validate=validation, delay=delay)
    rhp, slow = creep_like_roots(result.fitter.dynamics_)
    if rhp:
        raise InputError(creep_like_message(rhp, slow))
    section = name_sources(result.section)     # provenance by file name, never a machine's absolute path
    summary = dict(result.summary)
    if model_path is not None:
        summary["model"] = str(model_path)
    summary.update(axis=axis, from_axis=from_axis)
    return AxisDynamicsFit(result.fitter, section, summary, axis, from_axis, records, validation, "step",
                           kind_reason=reason)


def _estimate_summary(est, kind: str, section: dict, axis, from_axis, model_path) -> dict:
    d = est.dynamics
    summary = {"kind": kind, "gain": d.gain, "zeros": section["zeros"], "poles": section["poles"],
               "static_gain": est.static_gain, "static_gain_std": est.static_gain_std, "delay_s": est.delay_s,
               "delay_std_s": est.delay_std_s, "fit_percent": est.metrics.get("fit_percent"),
               "orders": est.orders, "modes": section["modes"], "uncertainty": section["uncertainty"],
               "metrics": section["metrics"], "sample_time": est.sample_time_s,
               "order_selection": section["order_selection"], "axis": axis, "from_axis": from_axis}
    if model_path is not None:
        summary["model"] = str(model_path)
    return summary


def _estimate_section(est, kind: str, source: str, forced: bool) -> dict:
    from piezo_ident.io.modelfile import source_name

    source = source_name(source)                  # provenance by file name
    section = est.section()
    section.pop("candidates", None)
    section.update(kind=kind, source=[source], order_selection=est.order_selection(forced))
    return section


def _max_delay(delay: str):
    return 0.0 if delay == "none" else None


def _fit_frf(path, axis, from_axis, model_path, n_zeros, n_poles, output_unit, sample_time_s, sensor_gain, delay,
             reason, band_hz=None, weighting=None, frf_columns=None, frequency_unit=None) -> AxisDynamicsFit:
    from piezo_ident.identify.dynamics.frequency import fit_frequency_response
    from piezo_ident.io.frf import read_frequency_response

    frf = read_frequency_response(path, output_unit=output_unit, sensor_gain_um_per_v=sensor_gain,
                                  columns=frf_columns, frequency_unit=frequency_unit)
    try:
        est = fit_frequency_response(frf.frequency_hz, frf.response_um_per_v, coherence=frf.coherence,
                                     n_zeros=n_zeros, n_poles=n_poles, sample_time_s=sample_time_s,
                                     sampled=sample_time_s is not None, max_delay_s=_max_delay(delay),
                                     band_hz=band_hz, weighting=weighting)
    except (InputError, FitError) as exc:
        raise type(exc)(f"Frequency response {frf.source}: {exc}") from None
    from piezo_ident.identify.dynamics.frf_checks import check_direct_gain

    check_direct_gain(est.static_gain, from_axis is not None, f"the frequency response {frf.source}")
    section = _estimate_section(est, "frf", frf.source, n_zeros is not None and n_poles is not None)
    section["sampled"] = sample_time_s is not None
    summary = _estimate_summary(est, "frf", section, axis, from_axis, model_path)
    return AxisDynamicsFit(None, section, summary, axis, from_axis, [frf], None, "frf", est, reason)


def _fit_broadband(rec, axis, from_axis, model_path, n_zeros, n_poles, delay, reason, auto) -> AxisDynamicsFit:
    from piezo_ident.identify.dynamics.broadband import fit_broadband

    try:
        est = fit_broadband(rec.input_v, rec.output_um, rec.sample_time_s, n_zeros=n_zeros, n_poles=n_poles,
                            max_delay_s=_max_delay(delay))
    except InputError as exc:
        why = str(exc)
        if auto and "rich enough" in why:
            # neither a step recording nor a usable broadband one: say both
            raise InputError(f"Recording {rec.source} is not a step recording ({reason}), and as a broadband "
                             f"recording {why}") from None
        raise InputError(f"Recording {rec.source}: {why}") from None
    from piezo_ident.identify.dynamics.frf_checks import check_direct_gain

    check_direct_gain(est.static_gain, from_axis is not None, f"the broadband record {rec.source}")
    section = _estimate_section(est, "broadband", rec.source, n_zeros is not None and n_poles is not None)
    summary = _estimate_summary(est, "broadband", section, axis, from_axis, model_path)
    return AxisDynamicsFit(None, section, summary, axis, from_axis, [rec], None, "broadband", est, reason)


def _paths(value) -> list:
    if value is None:
        return []
    if isinstance(value, (str, os.PathLike)):
        return [value]
    return list(value)
