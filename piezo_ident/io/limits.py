"""The voltage range an input is stated to have, and the checks that the data and the model keep to it.

The voltage limits of an axis are the amplifier's: synth-imc designs the compensator for them and clips
its output to them, validate clips the simulated plant's input to them.  Nothing in a recording says what
they are, so a fit takes them from, in this order, the command line (``--voltage-limits``), the model file
(``axes.<axis>.voltage_limits``), the experiment plan the recording belongs to (``plan.json`` beside it,
which holds the limits the plan was made for), else the default ±10 V of the paper's amplifier.

A recording whose input leaves that range is never passed silently (a unipolar 0..100 V stack fitted
without ``--voltage-limits`` used to get a ±10 V design that missed by tens of µm):

* when the range is only the default, the fit is refused (:func:`check_input_range`): the model file would
  have no limits and every later step would assume ±10 V; the user names the amplifier's range;
* when the range was stated (on the command line, in the model file or in the plan), the recording goes
  beyond what the user said: a warning, as the user may have stated a narrower safe range on purpose.

Each fit records the input range it covered (``input_range_v`` of its section), so that synth-imc and
validate can say when the model's stated limits contradict its own data (:func:`limits_contradictions`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from piezo_ident.errors import InputError, ModelError, PiezoIdentWarning

#: the limits assumed when nothing states them (the paper's ±10 V amplifier)
DEFAULT_LIMITS_V = (-10.0, 10.0)
#: an input this far outside the limits (a fraction of their span) is still inside them: the rounding of
#: a file's numbers, the noise of a measured input voltage
TOLERANCE_FRACTION = 0.01


@dataclass(frozen=True)
class StatedLimits:
    """The input range in use for a fit, and where it came from.

    Attributes
    ----------
    limits_v : (float, float)
        ``(low, high)`` in V.
    source : {'given', 'model', 'plan', 'default'}
    where : str
        The source in words, for messages (``'--voltage-limits'``, ``'the model file MODEL.json'``, ...).
    """

    limits_v: tuple[float, float]
    source: str
    where: str

    @property
    def stated(self) -> bool:
        """Whether someone stated them (not the default); stated limits are stored in the model file."""
        return self.source != "default"


def voltage_pair(value, what: str, error: type = InputError) -> tuple[float, float]:
    """``(low, high)`` in V as floats from two numbers, or ``error`` naming ``what`` (two numbers, finite, low < high).

    Parameters
    ----------
    value : sequence of two numbers
    what : str
        How the message names the value (``'--voltage-limits'``, ``"the plant's voltage limits of axis z"``).
    error : type
        The exception raised (:class:`InputError`; a model's own values are a ModelError).

    Returns
    -------
    tuple of float
    """
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise error(f"{what} must be two numbers LOW HIGH in V, not {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise error(f"{what} must be finite with LOW < HIGH, not {lo:g} {hi:g} V")
    return lo, hi


def limits_fields(limits: StatedLimits | None, from_axis: str | None) -> dict | None:
    """The fields of ``axes.<axis>`` a fit writes with its section: the stated voltage limits of a direct path.

    Limits given on the command line or found in the recording's plan are the amplifier's, and synth-imc
    and validate clip to them, so they are stored.  None for a coupling path (its input is the other
    axis), for the default limits, and for limits the model file already holds.
    """
    if from_axis or limits is None or limits.source not in ("given", "plan"):
        return None
    return {"voltage_limits": [float(v) for v in limits.limits_v]}


def plan_limits(recording_path, axis: str) -> tuple[float, float] | None:
    """The voltage limits of input ``axis`` that ``plan.json`` beside a recording states, when it is one of its files.

    Returns None when there is no readable plan there, or the recording is not one of its experiments
    (a plan that cannot be read is not this function's to refuse: ``fit-all`` does).
    """
    from piezo_ident.io.plan import PLAN_FILE, read_plan

    path = Path(recording_path)
    if not (path.parent / PLAN_FILE).is_file():
        return None
    try:
        plan = read_plan(path.parent)
    except InputError:
        return None
    if path.name not in {e.file for e in plan.experiments}:
        return None
    limits = plan.voltage_limits_v.get(axis)
    return None if limits is None else (float(limits[0]), float(limits[1]))


def stated_limits(recording_path, axis: str, *, given=None, model_doc: dict | None = None,
                  model_name: str | None = None) -> StatedLimits:
    """The input range of axis ``axis`` for a fit of ``recording_path`` (the order in the module docstring).

    Parameters
    ----------
    recording_path : path-like
        The fitted recording (its folder is looked in for ``plan.json``).
    axis : {'y', 'z'}
        The input axis.
    given : (float, float), optional
        ``--voltage-limits``, in V.
    model_doc : dict, optional
        The model document written into.
    model_name : str, optional
        How messages name the model file.

    Returns
    -------
    StatedLimits

    Raises
    ------
    InputError
        Given limits that are not two finite numbers LOW < HIGH.
    ModelError
        The model file's limits of the axis are not valid.
    """
    from piezo_ident.io.modelfile import voltage_limits

    if given is not None:
        return StatedLimits(voltage_pair(given, "--voltage-limits"), "given", "--voltage-limits")
    section = ((model_doc or {}).get("axes") or {}).get(axis) or {}
    if section.get("voltage_limits") is not None:
        return StatedLimits(voltage_limits(section, axis), "model",
                            f"the model file {model_name or ''}".rstrip())
    from_plan = plan_limits(recording_path, axis)
    if from_plan is not None:
        return StatedLimits(from_plan, "plan", f"the plan {Path(recording_path).parent / 'plan.json'}")
    return StatedLimits(DEFAULT_LIMITS_V, "default", "the default")


def input_range(u_v) -> list[float]:
    """``[min, max]`` of an input in V, as plain floats (the ``input_range_v`` a fit section records)."""
    u = np.asarray(u_v, dtype=float)
    return [float(np.min(u)), float(np.max(u))]


def _outside(rng, limits) -> bool:
    lo, hi = limits
    tol = TOLERANCE_FRACTION * (hi - lo)
    return rng[0] < lo - tol or rng[1] > hi + tol


def check_input_range(u_v, stated: StatedLimits, *, recording: str, column: str, stacklevel: int = 3) -> None:
    """Refuse or warn when a recording's input leaves the input range in use (see the module docstring).

    Parameters
    ----------
    u_v : array_like, shape (N,)
        The input, in V.
    stated : StatedLimits
    recording : str
        How the message names the recording (its file name).
    column : str
        The input column's name.

    Raises
    ------
    InputError
        The input leaves the default range and nothing states another.

    Warns
    -----
    PiezoIdentWarning
        The input leaves a stated range.
    """
    rng = input_range(u_v)
    if not _outside(rng, stated.limits_v):
        return
    lo, hi = stated.limits_v
    seen = f"{recording}: the input {column} goes from {rng[0]:.4g} to {rng[1]:.4g} V"
    if not stated.stated:
        raise InputError(f"{seen}, outside the default range of {lo:g} to {hi:g} V, and nothing states the "
                         f"amplifier's range of this axis: give it with --voltage-limits LO HI (for example "
                         f"--voltage-limits {_round_out(rng, False)} {_round_out(rng, True)}), as synth-imc "
                         f"and validate would otherwise design for {lo:g} to {hi:g} V")
    warnings.warn(f"{seen}, outside the range of {lo:g} to {hi:g} V stated by {stated.where}: the compensator "
                  f"will be clipped to that range; if the amplifier's range is wider, give it with "
                  f"--voltage-limits LO HI", PiezoIdentWarning, stacklevel=stacklevel)


def _round_out(rng, up: bool) -> str:
    """An end of ``rng`` moved outwards to a multiple of the power of ten below its span (the example option)."""
    step = 10.0 ** math.floor(math.log10(max(rng[1] - rng[0], 1e-12)))
    v = math.ceil(rng[1] / step) * step if up else math.floor(rng[0] / step) * step
    return f"{v:g}"


def limits_contradictions(model: dict, axis: str) -> list[str]:
    """Sentences saying where the voltage limits of an axis contradict the input range its fits covered.

    Every section of the model whose input is axis ``axis`` (its direct hysteresis and dynamics, the
    coupling paths from it onto the other axis) and that records ``input_range_v`` is compared with
    ``axes.<axis>.voltage_limits`` (the default ±10 V when absent): an input range that goes beyond the
    limits (by more than :data:`TOLERANCE_FRACTION` of their span) contradicts them, as the amplifier
    could not have driven it.

    Parameters
    ----------
    model : dict
        A checked model document.
    axis : {'y', 'z'}
        The input axis.

    Returns
    -------
    list of str
        One sentence per contradicting section (empty when none).

    Raises
    ------
    ModelError
        Limits that are not valid.
    """
    from piezo_ident.io.modelfile import voltage_limits

    axes = model.get("axes") or {}
    own = axes.get(axis) or {}
    limits = voltage_limits(own, axis, DEFAULT_LIMITS_V)
    stated = own.get("voltage_limits") is not None
    places = [(f"axes.{axis}.{part}", own.get(part)) for part in ("hysteresis", "dynamics")]
    for out, sec in axes.items():
        if out != axis and isinstance(sec, dict):
            coupling = (sec.get("coupling") or {}).get(axis) or {}
            places += [(f"axes.{out}.coupling.{axis}.{part}", coupling.get(part)) for part in ("hysteresis", "dynamics")]
    what = (f"the voltage limits of axis {axis}, {limits[0]:g} to {limits[1]:g} V" if stated else
            f"axis {axis}, which states no voltage limits (so {limits[0]:g} to {limits[1]:g} V is assumed)")
    fix = (f"give the amplifier's range with --voltage-limits LO HI to fit-hysteresis or fit-dynamics of axis "
           f"{axis}, or set axes.{axis}.voltage_limits in the model file")
    found = []
    for where, sec in places:
        if not isinstance(sec, dict):
            continue
        if sec.get("input_range_v") is not None:
            try:
                rng = [float(v) for v in sec["input_range_v"]]
                if len(rng) != 2:
                    raise ValueError
            except (TypeError, ValueError):
                raise ModelError(f"{where}.input_range_v must be [min, max] in V") from None
            if _outside(rng, limits):
                found.append(f"{where} was fitted on inputs from {rng[0]:.4g} to {rng[1]:.4g} V, outside {what}: {fix}")
        elif isinstance(sec.get("radii"), list) and sec["radii"]:
            # a model file written before the fits recorded their input range: a fitted radius is below half
            # the input's span, so radii over half the limits' span say the input was wider than the limits
            try:
                r_top = max(float(r) for r in sec["radii"])
            except (TypeError, ValueError):
                continue
            if 2.0 * r_top > (1.0 + TOLERANCE_FRACTION) * (limits[1] - limits[0]):
                found.append(f"{where} has radii up to {r_top:.4g} V, so it was fitted on inputs spanning at least "
                             f"{2.0 * r_top:.4g} V, wider than {what}: {fix}")
    return found


def check_model_limits(model: dict, axis: str, *, stacklevel: int = 3) -> None:
    """Refuse or warn when an axis's voltage limits contradict the input range its fits covered.

    Used by synth-imc (which designs for the limits) and validate (whose plant is clipped to them).

    Raises
    ------
    ModelError
        The axis states no limits (so ±10 V is assumed) and a fit's inputs went beyond them: the design or
        the simulation would be for another amplifier than the one the model was fitted on.

    Warns
    -----
    PiezoIdentWarning
        The axis states limits and a fit's inputs went beyond them (perhaps a narrower safe range on purpose).
    """
    found = limits_contradictions(model, axis)
    if not found:
        return
    own = ((model.get("axes") or {}).get(axis) or {})
    if own.get("voltage_limits") is None:
        raise ModelError(found[0])
    for sentence in found:
        warnings.warn(sentence, PiezoIdentWarning, stacklevel=stacklevel)


def warn_controller_limits(controller_limits: dict, model_limits: dict, *, stacklevel: int = 3) -> None:
    """Warn when a controller clips an axis to other voltage limits than the model's amplifier has.

    Parameters
    ----------
    controller_limits, model_limits : dict
        ``{axis: (low, high)}`` in V.
    """
    for ax, (c_lo, c_hi) in controller_limits.items():
        if ax not in model_limits:
            continue
        m_lo, m_hi = model_limits[ax]
        tol = TOLERANCE_FRACTION * (m_hi - m_lo)
        if abs(c_lo - m_lo) > tol or abs(c_hi - m_hi) > tol:
            warnings.warn(f"the controller clips axis {ax} to {c_lo:g} to {c_hi:g} V but the model's amplifier "
                          f"range is {m_lo:g} to {m_hi:g} V, so it was designed for another amplifier: synthesise "
                          f"it again from a model whose voltage limits are the amplifier's",
                          PiezoIdentWarning, stacklevel=stacklevel)
