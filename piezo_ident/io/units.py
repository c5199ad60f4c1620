"""Units in column headers and options: parsing and the factors to the project's units.

Every number the library computes with is in s, V, µm (and Hz for frequencies).
A column header may state its unit at its end (``y [nm]``, ``u_y (mV)``,
``t[ms]``, and the time suffixes ``t_ms``, ``time_us``); such a unit is read
and converted, or refused with one sentence, never ignored:

* the time in s (:data:`TIME_UNITS_TO_S`);
* an input voltage in V (:data:`VOLTAGE_UNITS_TO_V`);
* a deflection in µm (:data:`OUTPUT_UNITS_TO_UM`), or a sensor output in volts
  converted with the sensor's gain in µm/V (``--sensor-gain``);
* a frequency in Hz (:data:`FREQUENCY_UNITS_TO_HZ`).

A bracket holding only digits (``Out1[2]``, a signal index) is part of the
name, not a unit.
"""

from __future__ import annotations

import math
import numbers
import re

from piezo_ident.errors import InputError

__all__ = [
    "OUTPUT_UNITS_TO_UM",
    "VOLTAGE_UNITS_TO_V",
    "TIME_UNITS_TO_S",
    "FREQUENCY_UNITS_TO_HZ",
    "split_unit",
    "check_output_options",
    "time_factor",
    "input_factor",
    "output_factor",
    "frequency_factor",
    "response_factor",
    "implausible_scale",
    "implausible_sample_time",
    "check_plausible_scale",
    "check_sample_time_agrees",
]

#: Factor from each accepted output (length) unit to µm.
OUTPUT_UNITS_TO_UM: dict[str, float] = {"m": 1e6, "mm": 1e3, "um": 1.0, "µm": 1.0, "μm": 1.0, "nm": 1e-3}

#: Factor from each accepted voltage unit to V (input columns, and sensor outputs with ``--sensor-gain``).
VOLTAGE_UNITS_TO_V: dict[str, float] = {"V": 1.0, "mV": 1e-3, "kV": 1e3, "uV": 1e-6, "µV": 1e-6, "μV": 1e-6}

#: Factor from each time unit accepted in a column header (``t [ms]``, ``time_us``) to s; keys are lower case.
TIME_UNITS_TO_S: dict[str, float] = {"s": 1.0, "sec": 1.0, "ms": 1e-3, "msec": 1e-3, "us": 1e-6, "µs": 1e-6,
                                     "μs": 1e-6, "ns": 1e-9, "min": 60.0}

#: Factor from each frequency unit accepted in a header (``f [kHz]``) to Hz.
FREQUENCY_UNITS_TO_HZ: dict[str, float] = {"Hz": 1.0, "hz": 1.0, "kHz": 1e3, "khz": 1e3, "MHz": 1e6,
                                           "rad/s": 1.0 / (2.0 * math.pi)}

_LENGTHS = "m, mm, um or nm"
_VOLTS = "V, mV, kV or uV"

# a unit at the end of a column name: "y [um]", "y (mm)", "t[ms]"; and the time suffixes "t_ms", "time_us"
_UNIT_RE = re.compile(r"^(?P<base>.*?)\s*[\[(]\s*(?P<unit>[^\[\]()]*?)\s*[\])]$")
_TIME_SUFFIX_RE = re.compile(r"^(?P<base>t|time)_(?P<unit>s|ms|us|ns)$", re.IGNORECASE)


def split_unit(name: str) -> tuple[str, str | None]:
    """``"y [um]"`` -> ``("y", "um")``; ``"t_ms"`` -> ``("t", "ms")``; a name without a unit -> ``(name, None)``.

    An empty bracket or one of digits only (a signal index such as ``Out1[2]``) is no unit.
    """
    m = _UNIT_RE.match(name) or _TIME_SUFFIX_RE.match(name)
    if m is None or not m.group("base").strip():
        return name, None
    unit = m.group("unit").strip()
    if not unit or unit.isdigit():
        return name, None
    return m.group("base").strip(), unit


def check_output_options(output_unit: str | None, sensor_gain_um_per_v: float | None, src: str) -> None:
    """Refuse an unknown ``--output-unit``, a sensor gain that is not a nonzero number, or both together."""
    if output_unit is not None:
        _length_factor(output_unit, src)
    if sensor_gain_um_per_v is not None:
        gain = sensor_gain_um_per_v
        if isinstance(gain, bool) or not isinstance(gain, numbers.Real) or not math.isfinite(gain) or gain == 0:
            raise InputError(f"The sensor gain given for {src} must be a nonzero number of µm per V "
                             f"(--sensor-gain), not {gain!r}.")
        if output_unit is not None:
            raise InputError(f"For {src}, give either the output unit (--output-unit, a length) or the sensor "
                             f"gain (--sensor-gain, for a sensor output in V), not both.")


def time_factor(name: str, src: str, what: str = "Recording") -> float:
    """Factor to s of time column ``name``: its header unit, else 1 (the column is taken as seconds)."""
    return _header_factor(name, src, what, "time", TIME_UNITS_TO_S, f"a time unit ({', '.join(TIME_UNITS_TO_S)})",
                          fold=True)


def input_factor(name: str, src: str, what: str = "Recording") -> float:
    """Factor to V of input-voltage column ``name``: its header unit, else 1 (the column is taken as volts)."""
    return _header_factor(name, src, what, "input", VOLTAGE_UNITS_TO_V, f"a voltage ({_VOLTS})")


def frequency_factor(name: str, src: str, what: str = "Frequency response") -> float:
    """Factor to Hz of frequency column ``name``: its header unit, else 1 (the column is taken in Hz)."""
    return _header_factor(name, src, what, "frequency", FREQUENCY_UNITS_TO_HZ, "a frequency (Hz, kHz or rad/s)")


def _header_factor(name: str, src: str, what: str, column: str, factors: dict[str, float], accepted: str,
                   fold: bool = False) -> float:
    unit = split_unit(name)[1]
    if unit is None:
        return 1.0
    key = unit.lower() if fold else unit   # time units are matched without case: every key is lower case
    if key not in factors:
        raise InputError(f"{what} {src}: {column} column '{name}' has the unit '{unit}', which is not {accepted}.")
    return factors[key]


def output_factor(name: str, src: str, output_unit: str | None = None,
                  sensor_gain_um_per_v: float | None = None, what: str = "Recording") -> float:
    """Factor to µm of output column ``name``.

    The header's unit, the stated ``output_unit`` and the sensor gain must agree:
    a length unit converts to µm; a voltage (``y [V]``, ``y [mV]``) is a sensor
    output, converted to V and multiplied by ``sensor_gain_um_per_v`` (refused
    without it); without a header unit the stated unit applies, or the gain
    (the column is then in V), or µm.

    Raises
    ------
    InputError
        An unknown unit, a voltage without a sensor gain, or a header contradicting the options.
    """
    return _output_unit_factor(split_unit(name)[1], f"column '{name}'", src, output_unit, sensor_gain_um_per_v,
                               what)


def response_factor(name: str, src: str, output_unit: str | None = None,
                    sensor_gain_um_per_v: float | None = None, what: str = "Frequency response") -> float:
    """Factor to µm/V of a response column (``re``, ``im``, ``mag``): output unit per V of input.

    The header may state ``<output unit>/<voltage>`` (``mag [nm/V]``, ``re [um/mV]``)
    or the output unit alone (``mag [nm]``, per V); the output unit follows
    :func:`output_factor`.
    """
    unit = split_unit(name)[1]
    per = 1.0
    if unit is not None and "/" in unit:
        unit, _, denominator = (part.strip() for part in unit.partition("/"))
        if denominator not in VOLTAGE_UNITS_TO_V:
            raise InputError(f"{what} {src}: column '{name}' has the unit '{split_unit(name)[1]}', which is not "
                             f"an output unit per input voltage (e.g. um/V).")
        per = VOLTAGE_UNITS_TO_V[denominator]
    return _output_unit_factor(unit, f"column '{name}'", src, output_unit, sensor_gain_um_per_v, what) / per


def _output_unit_factor(header: str | None, where: str, src: str, output_unit: str | None,
                        sensor_gain_um_per_v: float | None, what: str) -> float:
    gain = sensor_gain_um_per_v
    if header is None:
        if gain is not None:
            return float(gain)
        return 1.0 if output_unit is None else _length_factor(output_unit, src)
    if header in OUTPUT_UNITS_TO_UM:
        factor = OUTPUT_UNITS_TO_UM[header]
        if gain is not None:
            raise InputError(f"{what} {src}: {where} is in {header} by its header, but a sensor gain was given "
                             f"(--sensor-gain, for a sensor output in V): leave it out.")
        if output_unit is not None and _length_factor(output_unit, src) != factor:
            raise InputError(f"{what} {src}: {where} is in {header} by its header, but the output unit "
                             f"was given as {output_unit} (--output-unit): make them agree.")
        return factor
    if header in VOLTAGE_UNITS_TO_V:
        if output_unit is not None:
            raise InputError(f"{what} {src}: {where} is a sensor output in {header} by its header, but the output "
                             f"unit was given as {output_unit} (--output-unit): give the sensor gain in µm/V "
                             f"(--sensor-gain) instead.")
        if gain is None:
            raise InputError(f"{what} {src}: {where} is a sensor output in {header}, not a deflection: give the "
                             f"sensor gain in µm/V (--sensor-gain) to convert it to µm.")
        return VOLTAGE_UNITS_TO_V[header] * float(gain)
    raise InputError(f"{what} {src}: {where} has the unit '{header}', which is neither a length ({_LENGTHS}) "
                     f"nor a sensor voltage ({_VOLTS}, with --sensor-gain).")


def _length_factor(unit: str, src: str) -> float:
    key = str(unit).strip()
    if key not in OUTPUT_UNITS_TO_UM:
        raise InputError(f"Unknown output unit {unit!r} for {src}: use {_LENGTHS}.")
    return OUTPUT_UNITS_TO_UM[key]


# ---------------------------------------------------------------------------------------------------------
# Plausible scales of a piezo positioner's recording.  A unit mistake is a factor of 1000 (mV for V, nm for
# µm, ms for s) or more, so the bounds below sit well outside what any piezo stage records and well inside
# what a factor of 1000 makes of a typical one:
#
# * static gain on an axis's own path: piezo stacks, tubes, benders and flexure-amplified stages give from
#   about 0.05 µm/V (a short stack on a 150 V amplifier) to about 20 µm/V (a long bender, an amplified stage
#   of 1.5 mm on 100 V); outside 10 nm/V .. 1 mm/V it is not a piezo positioner read in the right units
#   (the paper's 3 µm/V read with its µm taken as nm is 3 nm/V, its V taken as mV 3 mm/V);
# * deflection range: nanometres (a short stack's small-signal step) to about a millimetre (the longest
#   amplified actuators); over 10 mm it is nm (or a sensor's counts) read as µm;
# * input span: the usual amplifiers give 10 V to 1 kV, high-voltage ones a few kV; over 2 kV it is taken
#   for mV read as V unless the voltage limits the user stated (``--voltage-limits``, the model file, the
#   plan) cover it, as a 10 kV amplifier is real;
# * sample time: 1 µs (a 1 MHz acquisition, faster than any stage's dynamics need) to 1 s (slower than any
#   hysteresis or step fit can use); outside it the time column's unit is wrong.
#
# A user whose device really is outside these bounds states it with ``--trust-units``.
# ---------------------------------------------------------------------------------------------------------

#: more than a piezo actuator gives: about 1 mm/V (long stacks and amplified actuators stay well below)
MAX_PLAUSIBLE_GAIN_UM_PER_V = 1000.0
#: less than a piezo positioner gives on its own axis: 10 nm/V
MIN_PLAUSIBLE_GAIN_UM_PER_V = 1e-2
#: more than a piezo actuator moves: 10 mm
MAX_PLAUSIBLE_RANGE_UM = 10_000.0
#: more than a piezo amplifier gives, unless stated limits say so: 2 kV
MAX_PLAUSIBLE_INPUT_V = 2000.0
#: the fastest sample time of a piezo-stage recording: 1 µs (1 MHz)
MIN_PLAUSIBLE_SAMPLE_TIME_S = 1e-6
#: the slowest sample time a fit of a piezo stage can use: 1 s
MAX_PLAUSIBLE_SAMPLE_TIME_S = 1.0
#: how the refusals say that the user may overrule them
TRUST_HINT = "give --trust-units if the recording's scale is right"


def _fixed_header(column: str, unit: str) -> str:
    """``'u_y [mV]'``: column ``column`` (its own unit dropped) with ``unit`` written in its header."""
    return f"'{split_unit(column)[0]} [{unit}]'"


def implausible_scale(src: str, output_col: str, *, output_range_um: float, input_col: str | None = None,
                      input_range_v: float | None = None, gain_um_per_v: float | None = None,
                      header_unit: str | None = None, output_unit: str | None = None,
                      sensor_gain_um_per_v: float | None = None, coupling: bool = False,
                      input_header_unit: str | None = None, limits_stated: bool = False) -> str | None:
    """A sentence naming the likely unit mistake when a recording's scale is implausible for a piezo actuator.

    Checked in this order, the first that applies is said: an input span over 2 kV (mV read as V) that no
    stated voltage limits cover, an output range over 10 mm (nm read as µm), a static gain over 1 mm/V
    (V read as mV when the input's header states mV, else nm read as µm), a gain below 10 nm/V on an axis's
    own path (µm read as nm when the output's header states nm, mm or m read as µm otherwise).  The bounds
    are argued in the comment above :data:`MAX_PLAUSIBLE_GAIN_UM_PER_V`.

    Parameters
    ----------
    src : str
        The recording's name.
    output_col : str
        The output column.
    output_range_um : float
        Peak-to-peak output, in µm (after the conversion).
    input_col : str, optional
    input_range_v : float, optional
        Peak-to-peak input, in V.
    gain_um_per_v : float, optional
        The static gain (the dynamics fit's K, or the hysteresis's output range over its input range).
    header_unit, output_unit, sensor_gain_um_per_v : optional
        How the output was converted: the unit its header states, ``--output-unit``, ``--sensor-gain``.
    coupling : bool
        A coupling path (no lower bound on its gain).
    input_header_unit : str, optional
        The unit the input column's header states (``mV`` for ``u_y [mV]``).
    limits_stated : bool
        Whether voltage limits were stated (on the command line, in the model file or the plan) and the input
        keeps to them: then no input span is implausible.

    Returns
    -------
    str or None
        The sentence (without the hint that ``--trust-units`` overrules it), or None for a plausible scale.
    """
    header = header_unit
    where = f"Recording {src}, output column '{output_col}'"
    in_col = input_col or "u"
    if sensor_gain_um_per_v is not None:
        how = f"(converted with the sensor gain {sensor_gain_um_per_v:g} µm/V)"
        check = "check the sensor gain (--sensor-gain, in µm per V of the sensor's output)"
        big_fix = small_fix = check
    elif header is not None:
        how = f"(in {header} by its header)"
        big_fix = small_fix = f"check the unit in the header of column '{output_col}'"
        if header == "nm":
            small_fix = (f"if it is in µm, correct its header to {_fixed_header(output_col, 'um')} "
                         f"(or give --output-unit um with the unit left out of the header)")
    elif output_unit is not None:
        how = f"(in {output_unit}, as --output-unit says)"
        big_fix = small_fix = "check --output-unit"
    else:
        how = "(read as µm: no unit in its header nor --output-unit)"
        big_fix = (f"if it is in nm, give --output-unit nm (or write the unit in its header, e.g. "
                   f"{_fixed_header(output_col, 'nm')})")
        small_fix = "if it is in mm or m, give --output-unit mm (or m)"
    if input_range_v is not None and input_range_v > MAX_PLAUSIBLE_INPUT_V and not limits_stated:
        col = f" '{input_col}'" if input_col else ""
        return (f"Recording {src}: the input column{col} spans {input_range_v:.4g} V, more than a piezo amplifier "
                f"gives (about {MAX_PLAUSIBLE_INPUT_V / 1000:g} kV at most): if it is in mV, write the unit in its "
                f"header (e.g. {_fixed_header(in_col, 'mV')}); if the amplifier does give that, state its range "
                f"with --voltage-limits LO HI.")
    if output_range_um > MAX_PLAUSIBLE_RANGE_UM:
        return (f"{where} spans {output_range_um:.4g} µm ({output_range_um / 1000:.3g} mm) {how}, more than a "
                f"piezo actuator moves (about {MAX_PLAUSIBLE_RANGE_UM / 1000:g} mm at most): {big_fix}.")
    if gain_um_per_v is not None and abs(gain_um_per_v) > MAX_PLAUSIBLE_GAIN_UM_PER_V:
        fix = big_fix
        if input_header_unit is not None and VOLTAGE_UNITS_TO_V.get(input_header_unit, 1.0) < 1.0:
            fix = (f"the input column '{in_col}' is in {input_header_unit} by its header: if its values are in V, "
                   f"correct the header to {_fixed_header(in_col, 'V')}")
        return (f"{where} gives a static gain of {gain_um_per_v:.4g} µm/V ({gain_um_per_v / 1000:.3g} mm/V) {how}, "
                f"more than a piezo actuator gives (about {MAX_PLAUSIBLE_GAIN_UM_PER_V / 1000:g} mm/V at most): "
                f"{fix}.")
    if (gain_um_per_v is not None and not coupling and 0 < abs(gain_um_per_v) < MIN_PLAUSIBLE_GAIN_UM_PER_V):
        return (f"{where} gives a static gain of {gain_um_per_v:.3g} µm/V ({gain_um_per_v * 1000:.3g} nm/V) {how}, "
                f"less than a piezo positioner gives on its own axis (about {MIN_PLAUSIBLE_GAIN_UM_PER_V * 1000:g} "
                f"nm/V at least): {small_fix}.")
    return None


def implausible_sample_time(src: str, time_col: str, sample_time_s: float) -> str | None:
    """A sentence naming the likely unit mistake of a time column whose sample time no piezo recording has.

    Outside :data:`MIN_PLAUSIBLE_SAMPLE_TIME_S` .. :data:`MAX_PLAUSIBLE_SAMPLE_TIME_S` (1 µs .. 1 s); the
    sentence says which unit the header states (or that it states none) and what to write instead.
    """
    unit = split_unit(time_col)[1]
    base = split_unit(time_col)[0]
    stated = f"in {unit} by its header" if unit is not None else "read as s: no unit in its header"
    if sample_time_s < MIN_PLAUSIBLE_SAMPLE_TIME_S:
        fix = (f"if it is in s, write '{base}' or '{base} [s]' as its header" if unit is not None else
               "check the time column")
        return (f"Recording {src}: time column '{time_col}' ({stated}) gives a sample time of {sample_time_s:.4g} s "
                f"({sample_time_s * 1e6:.3g} µs), faster than a piezo-stage recording is sampled "
                f"({MIN_PLAUSIBLE_SAMPLE_TIME_S * 1e6:g} µs at least): {fix}.")
    if sample_time_s > MAX_PLAUSIBLE_SAMPLE_TIME_S:
        fix = (f"if it is in ms, write the unit in its header (e.g. '{base} [ms]')" if unit is None else
               "check the unit in its header")
        return (f"Recording {src}: time column '{time_col}' ({stated}) gives a sample time of {sample_time_s:.4g} s, "
                f"slower than a piezo stage can be fitted from ({MAX_PLAUSIBLE_SAMPLE_TIME_S:g} s at most): {fix}.")
    return None


def check_plausible_scale(data, gain_um_per_v: float | None = None, *, output_unit: str | None = None,
                          sensor_gain_um_per_v: float | None = None, limits=None,
                          trust_units: bool = False, check_gain: bool = True) -> None:
    """Refuse a recording whose scale no piezo actuator has, naming the likely unit mistake.

    Parameters
    ----------
    data : piezo_ident.io.recording.AxisData
        The recording.
    gain_um_per_v : float, optional
        Its static gain in µm/V (default: the output's range over the input's).
    output_unit, sensor_gain_um_per_v : optional
        The recording options it was read with.
    limits : piezo_ident.io.limits.StatedLimits, optional
        The voltage limits in use: stated limits that the input keeps to allow any input span (item 8 of the
        bounds: a 10 kV amplifier is real).
    trust_units : bool
        ``--trust-units``: the user says the scale is right; nothing is checked.
    check_gain : bool
        Also check the static gain (False: only the input span and the output range, for a record whose
        gain is known only once it is fitted).

    Raises
    ------
    InputError
        The sentence of :func:`implausible_scale` and how to overrule it.
    """
    if trust_units:
        return
    msg = _scale_message(data, gain_um_per_v, output_unit, sensor_gain_um_per_v, limits, check_gain)
    if msg:
        raise InputError(f"{msg[:-1]}; {TRUST_HINT}.")


def _scale_message(data, gain_um_per_v, output_unit, sensor_gain_um_per_v, limits, check_gain=True) -> str | None:
    from pathlib import Path

    import numpy as np

    y_range = float(np.ptp(data.output_um))
    u_range = float(np.ptp(data.input_v))
    if gain_um_per_v is None and u_range > 0 and check_gain:
        gain_um_per_v = y_range / u_range
    if not check_gain:
        gain_um_per_v = None
    covered = False
    if limits is not None and getattr(limits, "stated", False):
        lo, hi = limits.limits_v
        tol = 0.01 * (hi - lo)
        covered = bool(np.min(data.input_v) >= lo - tol and np.max(data.input_v) <= hi + tol)
    header_units = data.recording.header_units
    return implausible_scale(Path(data.source).name, data.output_col, output_range_um=y_range,
                             input_col=data.input_col, input_range_v=u_range, gain_um_per_v=gain_um_per_v,
                             header_unit=header_units.get(data.output_col), output_unit=output_unit,
                             sensor_gain_um_per_v=sensor_gain_um_per_v, coupling=data.from_axis is not None,
                             input_header_unit=header_units.get(data.input_col), limits_stated=covered)


#: two sample times of one model this far apart (either way) are a unit mistake, not two rates of one rig:
#: a time unit's factor is 60 (min) or 1000 (ms, µs); a rig records its steps and its sines at rates a few times
#: apart at most (a 10 kHz step train, a 1 kHz sine)
SAMPLE_TIME_RATIO_LIMIT = 30.0


def check_sample_time_agrees(model_doc: dict | None, sample_time_s: float, *, src: str, time_col: str | None,
                             replacing: str, trust_units: bool = False) -> None:
    """Refuse a recording whose time column gives a sample time far from the model's other sections'.

    Parameters
    ----------
    model_doc : dict or None
        The model file written into (None: nothing to compare).
    sample_time_s : float
        The recording's sample time, in s.
    src : str
        The recording's name.
    time_col : str or None
        Its time column (None: the sample time was given, ``--sample-time``, and is not checked).
    replacing : str
        The section the fit replaces (``axes.y.dynamics``), which is not compared.
    trust_units : bool
        ``--trust-units``: not checked.

    Raises
    ------
    InputError
        A section of the model states a sample time :data:`SAMPLE_TIME_RATIO_LIMIT` or more times larger or
        smaller; the sentence names both sample times.
    """
    if trust_units or time_col is None or not isinstance(model_doc, dict):
        return
    for where, ts in _section_sample_times(model_doc):
        if where == replacing:
            continue
        ratio = max(ts, sample_time_s) / min(ts, sample_time_s)
        if ratio >= SAMPLE_TIME_RATIO_LIMIT:
            unit = split_unit(time_col)[1]
            stated = f"in {unit} by its header" if unit is not None else "read as s: no unit in its header"
            raise InputError(
                f"Recording {src}: time column '{time_col}' ({stated}) gives a sample time of {sample_time_s:.4g} s, "
                f"but {where} of the model file was fitted at {ts:.4g} s, {ratio:.3g} times "
                f"{'longer' if ts > sample_time_s else 'shorter'}: check the unit of the time column (write it in "
                f"its header, e.g. '{split_unit(time_col)[0]} [ms]'); {TRUST_HINT}.")


def _section_sample_times(model_doc: dict):
    """``(where, sample_time_s)`` of every dynamics and hysteresis section that states one, coupling paths too."""
    axes = model_doc.get("axes") if isinstance(model_doc.get("axes"), dict) else {}
    for ax, sec in axes.items():
        if not isinstance(sec, dict):
            continue
        places = [(f"axes.{ax}.{part}", sec.get(part)) for part in ("dynamics", "hysteresis")]
        coupling = sec.get("coupling") if isinstance(sec.get("coupling"), dict) else {}
        for frm, path in coupling.items():
            if isinstance(path, dict):
                places += [(f"axes.{ax}.coupling.{frm}.{part}", path.get(part)) for part in ("dynamics", "hysteresis")]
        for where, part in places:
            ts = part.get("sample_time") if isinstance(part, dict) else None
            if isinstance(ts, (int, float)) and not isinstance(ts, bool) and math.isfinite(ts) and ts > 0:
                yield where, float(ts)
