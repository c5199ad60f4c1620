"""Frequency-response files: a measured G(jω) from a signal analyser or a swept sine (docs/file-formats.md, recordings).

A frequency-response (FRF) file is a table read like a recording (CSV, ``.csv.gz``,
Parquet, MATLAB ``.mat``, whitespace-separated text: :mod:`piezo_ident.io.readers`)
with the columns, matched by name without regard to case:

* ``f`` (also ``freq``, ``frequency``): the frequency in Hz, positive and increasing (a frequency
  repeated in consecutive rows, a repeated sweep, is averaged with a warning); a header unit ``[kHz]``,
  ``[MHz]`` or ``[rad/s]`` is converted;
* the response, output per V of input, either as ``re`` and ``im`` (also ``real``,
  ``imag``), or as a magnitude ``mag`` (linear, >= 0; ``mag [dB]`` is in dB) or
  ``mag_db`` (dB) with a phase ``phase_deg`` or ``phase_rad`` (or ``phase`` with its
  unit ``[deg]`` / ``[rad]`` in the header); ``re``/``im`` win when both forms are there;
* optionally ``coherence`` (also ``coh``), within 0..1 (``[%]`` within 0..100).

The output unit is µm unless stated, as for recordings: in the header of a
response column (``mag [nm/V]``, ``re [um/mV]``, or the output unit alone,
``mag [nm]``), by ``output_unit`` (``--output-unit``), or as a sensor in volts
(``mag [V/V]``) with ``sensor_gain_um_per_v``.  The result is always in µm/V.
Every problem raises :class:`~piezo_ident.errors.InputError` with one sentence
naming the file, the column and the first bad data row.

:func:`file_kind` tells such a file from a time recording by its columns.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import InputError
from piezo_ident.io.readers import Table, check_finite, list_names, read_table
from piezo_ident.io.units import check_output_options, frequency_factor, response_factor, split_unit

__all__ = ["FrequencyResponse", "read_frequency_response", "file_kind", "columns_kind", "frequency_response_columns"]

WHAT = "Frequency response"
#: Fewest frequencies accepted.
MIN_POINTS = 2

# quantity -> accepted base names (lower case), in the order they are looked for
_NAMES = {
    "f": ("f", "freq", "frequency"),
    "re": ("re", "real"),
    "im": ("im", "imag"),
    "mag": ("mag", "magnitude"),
    "mag_db": ("mag_db", "magnitude_db"),
    "phase_deg": ("phase_deg",),
    "phase_rad": ("phase_rad",),
    "phase": ("phase",),
    "coherence": ("coherence", "coh"),
}
_DEG_UNITS = ("deg", "°", "degree", "degrees")
_RAD_UNITS = ("rad", "radian", "radians")
_TIME_NAMES = ("t", "time")


@dataclass(frozen=True, eq=False)
class FrequencyResponse:
    """A measured frequency response G(j 2π f) read from one file.

    Attributes
    ----------
    source : str
        The file it was read from, as given by the caller.
    frequency_hz : ndarray, shape (N,)
        Frequencies in Hz, positive and strictly increasing.
    response_um_per_v : ndarray of complex, shape (N,)
        The response at each frequency in µm of output per V of input.
    coherence : ndarray, shape (N,), or None
        The measurement's coherence (0..1) at each frequency, when the file has it.
    columns : dict of str to str
        Quantity (``"f"``, ``"re"``, ``"im"``, ``"mag"``, ``"mag_db"``, ``"phase"``,
        ``"coherence"``) -> the file's column it was read from.
    """

    source: str
    frequency_hz: np.ndarray
    response_um_per_v: np.ndarray
    coherence: np.ndarray | None
    columns: dict[str, str]

    @property
    def n_points(self) -> int:
        """Number of frequencies N."""
        return int(self.frequency_hz.shape[0])

    @property
    def omega_rad_s(self) -> np.ndarray:
        """Angular frequencies 2π f in rad/s, shape (N,)."""
        return 2.0 * np.pi * self.frequency_hz

    @property
    def magnitude_um_per_v(self) -> np.ndarray:
        """|G| in µm/V, shape (N,)."""
        return np.abs(self.response_um_per_v)

    @property
    def phase_rad(self) -> np.ndarray:
        """The phase of G in rad, unwrapped along the frequencies, shape (N,)."""
        return np.unwrap(np.angle(self.response_um_per_v))


def frequency_response_columns(names: list[str], label: str = "The table") -> dict[str, str]:
    """The columns of ``names`` that hold each FRF quantity: ``{quantity: column}`` (absent ones left out).

    Raises
    ------
    InputError
        When two columns hold the same quantity (``f`` and ``freq``); ``label`` names the file.
    """
    found: dict[str, str] = {}
    for quantity, bases in _NAMES.items():
        hits = [c for c in names if split_unit(c)[0].strip().lower() in bases]
        if quantity == "mag":   # 'mag [dB]' is a level in dB
            hits = [c for c in hits if (split_unit(c)[1] or "").lower() != "db"]
        elif quantity == "mag_db":
            hits += [c for c in names if split_unit(c)[0].strip().lower() in _NAMES["mag"]
                     and (split_unit(c)[1] or "").lower() == "db"]
        if len(hits) > 1:
            raise InputError(f"{label} has two columns for the same quantity "
                             f"({', '.join(repr(h) for h in hits)}): keep one.")
        if hits:
            found[quantity] = hits[0]
    return found


def columns_kind(names: list[str]) -> str:
    """``"frequency_response"`` for columns that make an FRF file, else ``"time"`` (a recording).

    An FRF file has a frequency column (``f``), at least one response column
    (``re``, ``im``, ``mag``, ``mag_db`` or a phase) and no time column (``t``, ``time``,
    with or without a unit).
    """
    try:
        found = frequency_response_columns(names)
    except InputError:
        found = {"f": "", "re": ""}   # two frequency columns: an FRF file with a problem the reader will name
    has_time = any(split_unit(c)[0].strip().lower() in _TIME_NAMES for c in names)
    has_response = bool(set(found) & {"re", "im", "mag", "mag_db", "phase_deg", "phase_rad", "phase"})
    return "frequency_response" if "f" in found and has_response and not has_time else "time"


def file_kind(path: str | os.PathLike) -> str:
    """Whether a file is a frequency response (``"frequency_response"``) or a time recording (``"time"``).

    Decided by its columns (:func:`columns_kind`), so that one command can take either.

    Raises
    ------
    InputError
        When the file cannot be read as a table at all (missing, empty, binary, unknown format).
    """
    return columns_kind(read_table(path, str(path), what="File").names)


#: the quantities a column can be named for (``columns=`` of :func:`read_frequency_response`)
QUANTITIES = ("f", "re", "im", "mag", "mag_db", "phase_deg", "phase_rad", "coherence")
#: frequency units a column without a header unit can be declared in
FREQUENCY_UNITS = {"hz": 1.0, "rad/s": 1.0 / (2.0 * math.pi)}


def read_frequency_response(path: str | os.PathLike, *, output_unit: str | None = None,
                            sensor_gain_um_per_v: float | None = None, columns: dict | None = None,
                            frequency_unit: str | None = None) -> FrequencyResponse:
    """Read and check a frequency-response file.

    Parameters
    ----------
    path : str or path-like
        CSV, ``.csv.gz``, Parquet, ``.mat`` or whitespace-separated text file (see the module).
    output_unit : {"m", "mm", "um", "nm"}, optional
        Unit of the output in the response (per V); default: the header's, else µm.
    sensor_gain_um_per_v : float, optional
        Gain in µm/V of a sensor whose voltage the response was measured in (``mag [V/V]``).
    columns : dict, optional
        Columns named for quantities of :data:`QUANTITIES` (``{"f": "Freq", "mag": "Gain", "phase_deg":
        "Ph"}``): these replace the names looked for; a response named here replaces the other form.
    frequency_unit : {"hz", "rad/s"}, optional
        The unit of a frequency column without a header unit (default Hz).

    Returns
    -------
    FrequencyResponse
        In Hz and µm/V.

    Raises
    ------
    InputError
        Missing file or column, an incomplete response (``re`` without ``im``, a
        magnitude without a phase), non-numeric, NaN or infinite values,
        frequencies not positive or not strictly increasing, a negative magnitude,
        a coherence outside 0..1, an unknown unit, fewer than 2 frequencies.  The
        message names the file, the column and the first bad (1-based data) row.
    """
    src = str(path)
    label = f"{WHAT} {src}"
    check_output_options(output_unit, sensor_gain_um_per_v, src)
    table = read_table(path, src, what=WHAT)
    cols = frequency_response_columns(table.names, label)
    if columns:
        cols = _named_columns(cols, dict(columns), table.names, label)
    if frequency_unit is not None and frequency_unit.lower() not in FREQUENCY_UNITS:
        raise InputError(f"{label}: the frequency unit must be hz or rad/s, not {frequency_unit!r}.")
    used = _choose(cols, table, label)

    raw = {q: table.numeric(c) for q, c in used.items()}
    lengths = {used[q]: len(v) for q, v in raw.items()}
    if len(set(lengths.values())) > 1:
        desc = ", ".join(f"'{k}' {n}" for k, n in lengths.items())
        raise InputError(f"{label} has columns of different lengths ({desc} rows).")
    n = len(raw["f"])
    if n < MIN_POINTS:
        raise InputError(f"{label} has {n} frequencies; at least {MIN_POINTS} are needed.")
    check_finite([(used[q], v) for q, v in raw.items()], label)

    f_hz = raw["f"] * frequency_factor(used["f"], src, WHAT)
    if frequency_unit is not None:
        if split_unit(used["f"])[1] is not None:
            raise InputError(f"{label}: column '{used['f']}' states its unit in the header; drop the frequency "
                             "unit option or the header's.")
        f_hz = f_hz * FREQUENCY_UNITS[frequency_unit.lower()]
    _check_frequencies(f_hz, used["f"], label)
    if "re" in used:
        re = raw["re"] * response_factor(used["re"], src, output_unit, sensor_gain_um_per_v, WHAT)
        im = raw["im"] * response_factor(used["im"], src, output_unit, sensor_gain_um_per_v, WHAT)
        response = re + 1j * im
    else:
        if "mag" in used:
            mag = raw["mag"]
            _check_at_least(mag, 0.0, used["mag"], label, "a negative magnitude")
            mag = mag * response_factor(used["mag"], src, output_unit, sensor_gain_um_per_v, WHAT)
        else:
            unit = split_unit(used["mag_db"])[1]
            if unit is not None and unit.lower() != "db":
                raise InputError(f"{label}: column '{used['mag_db']}' has the unit '{unit}', which is not dB.")
            # a level in dB carries no output unit: the stated one (or µm) applies, as to a unitless 'mag'
            with np.errstate(over="ignore"):
                mag = 10.0 ** (raw["mag_db"] / 20.0) * response_factor("mag", src, output_unit,
                                                                      sensor_gain_um_per_v, WHAT)
        factor = _phase_factor(used["phase"], cols, label)
        if factor == 1.0:
            _check_not_degrees(raw["phase"], used["phase"], label)
        phase = raw["phase"] * factor
        response = mag * np.exp(1j * phase)
    check_finite([(used.get("re") or used.get("mag") or used["mag_db"], np.abs(response))], label,
                 after="once converted to µm/V")
    coherence = None
    if "coherence" in used:
        scale = _coherence_factor(used["coherence"], label)
        _check_at_least(raw["coherence"], 0.0, used["coherence"], label, "a coherence below 0")
        _check_at_most(raw["coherence"], 1.0 / scale, used["coherence"], label,
                       "a coherence above " + ("100 %" if scale != 1.0 else "1"))
        coherence = _frozen(raw["coherence"] * scale)
    f_hz, response, coherence = _merge_repeats(f_hz, response, coherence, used["f"], label)
    coherence = None if coherence is None else _frozen(np.asarray(coherence, dtype=float))
    names = {q if not q.startswith("phase") else "phase": c for q, c in used.items()}
    return FrequencyResponse(source=src, frequency_hz=_frozen(f_hz), response_um_per_v=_frozen(response),
                             coherence=coherence, columns=names)


def _named_columns(found: dict[str, str], named: dict[str, str], names: list[str], label: str) -> dict[str, str]:
    """``found`` with the user's named columns in place (checked to exist); a named response form wins."""
    for quantity, column in named.items():
        if quantity not in QUANTITIES:
            raise InputError(f"{label}: '{quantity}' is not a frequency-response quantity "
                             f"({', '.join(QUANTITIES)}).")
        if column not in names:
            raise InputError(f"{label} has no column '{column}' (named for {quantity}; columns present: "
                             f"{list_names(names)}).")
    out = dict(found)
    if {"re", "im"} & set(named):
        for q in ("mag", "mag_db", "phase_deg", "phase_rad", "phase"):
            out.pop(q, None)
    if {"mag", "mag_db", "phase_deg", "phase_rad"} & set(named):
        for q in ("re", "im"):
            out.pop(q, None)
    if {"phase_deg", "phase_rad"} & set(named):
        for q in ("phase_deg", "phase_rad", "phase"):
            out.pop(q, None)
    if {"mag", "mag_db"} & set(named):
        for q in ("mag", "mag_db"):
            out.pop(q, None)
    out.update(named)
    return out


def _choose(cols: dict[str, str], table: Table, label: str) -> dict[str, str]:
    """The columns to read: ``f``, then ``re`` + ``im`` or a magnitude + ``phase``, then ``coherence``."""
    present = f"(columns present: {list_names(table.names)})"
    if "f" not in cols:
        raise InputError(f"{label} has no frequency column 'f' in Hz {present}.")
    used = {"f": cols["f"]}
    if "re" in cols or "im" in cols:
        missing = "im" if "re" in cols else "re"
        if missing not in cols:
            raise InputError(f"{label} has a column '{cols['re' if missing == 'im' else 'im']}' but no "
                             f"'{missing}' to go with it {present}.")
        used.update(re=cols["re"], im=cols["im"])
    else:
        mags = [q for q in ("mag", "mag_db") if q in cols]
        phases = [q for q in ("phase_deg", "phase_rad", "phase") if q in cols]
        if not mags and not phases:
            raise InputError(f"{label} has no response columns: give 're' and 'im', or 'mag' (or 'mag_db') with "
                             f"'phase_deg' (or 'phase_rad') {present}.")
        if not mags or not phases:
            have = cols[(mags or phases)[0]]
            what = "phase column ('phase_deg' or 'phase_rad')" if mags else "magnitude column ('mag' or 'mag_db')"
            raise InputError(f"{label} has a column '{have}' but no {what} to go with it {present}.")
        if len(phases) > 1:
            raise InputError(f"{label} has two phase columns ({', '.join(repr(cols[p]) for p in phases)}): "
                             f"keep one.")
        used[mags[0]] = cols[mags[0]]
        used["phase"] = cols[phases[0]]
    if "coherence" in cols:
        used["coherence"] = cols["coherence"]
    return used


def _phase_factor(name: str, cols: dict[str, str], label: str) -> float:
    """Factor to rad of the phase column: by its name (``phase_deg``/``phase_rad``) and its header unit."""
    base, unit = split_unit(name)
    by_name = {"phase_deg": "deg", "phase_rad": "rad"}.get(base.strip().lower())
    if by_name is None:                       # a column named for the quantity by the caller
        by_name = "deg" if cols.get("phase_deg") == name else "rad" if cols.get("phase_rad") == name else None
    by_unit = None
    if unit is not None:
        key = unit.lower()
        by_unit = "deg" if key in _DEG_UNITS else "rad" if key in _RAD_UNITS else None
        if by_unit is None:
            raise InputError(f"{label}: column '{name}' has the unit '{unit}', which is not a phase unit "
                             f"(deg or rad).")
    if by_name and by_unit and by_name != by_unit:
        raise InputError(f"{label}: column '{name}' is in {by_name} by its name but in {by_unit} by its unit: "
                         f"make them agree.")
    kind = by_name or by_unit
    if kind is None:
        raise InputError(f"{label}: column '{name}' does not say whether the phase is in degrees or radians: "
                         f"name it 'phase_deg' or 'phase_rad' (or give its unit, 'phase [deg]').")
    return math.pi / 180.0 if kind == "deg" else 1.0


def _merge_repeats(f_hz, response, coherence, name: str, label: str):
    """Average the points measured at one frequency (a repeated sweep), with a warning that says so."""
    same = np.diff(f_hz) == 0
    if not same.any():
        return f_hz, response, coherence
    import warnings

    from piezo_ident.errors import PiezoIdentWarning

    start = np.concatenate([[0], np.flatnonzero(~same) + 1])
    counts = np.diff(np.concatenate([start, [f_hz.size]]))
    merged_f = f_hz[start]
    merged_h = np.add.reduceat(response, start) / counts
    merged_c = None if coherence is None else np.add.reduceat(np.asarray(coherence), start) / counts
    warnings.warn(f"{label}: column '{name}' repeats {int(np.sum(counts > 1))} frequencies (first "
                  f"{merged_f[np.argmax(counts > 1)]:.9g} Hz); the response at each is averaged "
                  f"({f_hz.size} rows, {merged_f.size} frequencies)", PiezoIdentWarning, stacklevel=3)
    if merged_f.size < MIN_POINTS:
        raise InputError(f"{label} has {merged_f.size} distinct frequencies; at least {MIN_POINTS} are needed.")
    return merged_f, merged_h, merged_c


def _check_not_degrees(phase: np.ndarray, name: str, label: str) -> None:
    """Refuse a radian column that holds degrees: values beyond 2 pi whose steps look random as radians.

    A phase in radians (wrapped or not) moves between neighbouring points by well under a radian once its
    whole turns are taken out; degrees read as radians move by the number of degrees, a random angle after
    taking out the turns.  Refused: the median step (turns out) above 1 rad as radians and below 0.1 rad
    read as degrees, with values beyond 2 pi.  (Degrees so densely sampled that they step by less than a
    degree look like a fast-winding radian phase and are not caught.)
    """
    if phase.size < 4 or np.max(np.abs(phase)) <= 2 * math.pi:
        return

    def step(p):
        d = np.diff(p)
        return float(np.median(np.abs((d + math.pi) % (2 * math.pi) - math.pi)))

    if step(phase) > 1.0 and step(np.radians(phase)) < 0.1:
        raise InputError(f"{label}: column '{name}' is read in radians but holds {np.min(phase):.4g} to "
                         f"{np.max(phase):.4g}, which step between rows like degrees: name it 'phase_deg' "
                         "(or give its unit, 'phase [deg]').")


def _coherence_factor(name: str, label: str) -> float:
    unit = split_unit(name)[1]
    if unit is None or unit == "-":
        return 1.0
    if unit == "%":
        return 0.01
    raise InputError(f"{label}: column '{name}' has the unit '{unit}'; a coherence has none (0..1) or is in %.")


def _check_frequencies(f_hz: np.ndarray, name: str, label: str) -> None:
    if f_hz[0] <= 0.0:
        raise InputError(f"{label}: column '{name}' must hold positive frequencies, but the first, at data row 1, "
                         f"is {f_hz[0]:.6g} Hz.")
    step = np.diff(f_hz)
    if np.any(step < 0):
        i = int(np.argmax(step < 0)) + 1
        raise InputError(f"{label}: column '{name}' is not strictly increasing at data row {i + 1} "
                         f"({f_hz[i]:.9g} Hz after {f_hz[i - 1]:.9g} Hz).")


def _check_at_least(v: np.ndarray, low: float, name: str, label: str, what: str) -> None:
    bad = v < low
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{label}: column '{name}' has {what} ({v[i]:.6g}) at data row {i + 1}.")


def _check_at_most(v: np.ndarray, high: float, name: str, label: str, what: str) -> None:
    bad = v > high
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{label}: column '{name}' has {what} ({v[i]:.6g}) at data row {i + 1}.")


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a
