"""Recordings: time series of one device from CSV, Parquet, MATLAB and plain-text files (docs/file-formats.md, recordings).

One type, :class:`Recording`, holds the time vector, the sample time, the named
signals (float64; inputs in V, outputs in µm) and their units.  :func:`read_recording`
reads any supported file (the formats of :mod:`piezo_ident.io.readers`);
:func:`load_axis_data` picks the input voltage and the measured deflection of
one axis, which is what the fitters consume.

A column may always be given by its 1-based position (``"5"``) when no column
has that name, and by its name without the unit at its end (``"y"`` for
``"y [nm]"``).  Such a unit is read, never ignored (:mod:`piezo_ident.io.units`):
a time unit (``t [ms]``, ``time_us``) is converted to s, a voltage on an input
column (``u_y [mV]``) to V, a length on an output column to µm; an output in
volts (``y [V]``, a sensor's output) needs the sensor gain in µm/V; any other
unit on these columns is refused.  Every problem raises
:class:`~piezo_ident.errors.InputError` with one sentence that names the file,
the column and the first bad row.  Rows are *data rows* counted from 1, not
counting a header line.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Iterable, Mapping

import numpy as np

from piezo_ident.errors import InputError, PiezoIdentWarning
from piezo_ident.io.axes import check_axis
from piezo_ident.io.readers import check_finite, list_names, read_table
from piezo_ident.io.units import (OUTPUT_UNITS_TO_UM, TIME_UNITS_TO_S, TRUST_HINT, check_output_options,
                                  implausible_sample_time, input_factor, output_factor, split_unit, time_factor)

__all__ = [
    "Recording",
    "AxisData",
    "read_recording",
    "load_axis_data",
    "OUTPUT_UNITS_TO_UM",
    "JITTER_TOLERANCE",
]

#: Largest accepted relative deviation of one time step from the mean step (docs/file-formats.md, recordings).
JITTER_TOLERANCE = 0.01

#: A sample time read from a unitless time column at or above this (s) is warned about: ms, not s?
SLOW_SAMPLE_TIME_S = 0.05

#: Relative range of an input below which it counts as never changing.
EXCITATION_RTOL = 1e-9

_NO_TIME = "none"
_DEFAULT_TIME_COL = "t"


@dataclass(frozen=True, eq=False)
class Recording:
    """A uniformly sampled recording read from one file.

    Attributes
    ----------
    source : str
        The file it was read from, as given by the caller.
    time_s : ndarray, shape (N,)
        Sample times in s, strictly increasing and uniform (jitter < 1 %).
    sample_time_s : float
        Sample time in s (mean step of ``time_s``).
    signals : dict of str to ndarray, shape (N,)
        Column name (as requested by the caller) -> float64 samples.  Output
        columns are already converted to µm.
    units : dict of str to str
        Column name -> unit: ``"um"`` for converted outputs, ``"s"`` for the
        time, ``""`` for columns taken as they are in the file.
    time_col : str or None
        Name of the time column in the file, or None when the time was built
        from the sample time.
    header_units : dict of str to str
        Column name -> the unit its header in the file states (``"nm"`` for ``y [nm]``), for the
        columns whose header states one.
    """

    source: str
    time_s: np.ndarray
    sample_time_s: float
    signals: dict[str, np.ndarray]
    units: dict[str, str]
    time_col: str | None = None
    header_units: dict[str, str] = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        """Number of samples N."""
        return int(self.time_s.shape[0])

    @property
    def columns(self) -> list[str]:
        """Names of the signals, in file order."""
        return list(self.signals)

    def __getitem__(self, name) -> np.ndarray:
        key = str(name)
        if key in self.signals:
            return self.signals[key]
        if self.time_col is not None and key == self.time_col:
            return self.time_s
        raise InputError(
            f"Recording {self.source} has no column '{key}' (columns present: {list_names(self.signals)})."
        )

    def __contains__(self, name) -> bool:
        return str(name) in self.signals


@dataclass(frozen=True, eq=False)
class AxisData:
    """Input voltage and measured deflection of one path, ready for a fitter.

    Attributes
    ----------
    recording : Recording
        The recording they come from.
    input_v : ndarray, shape (N,)
        Input voltage in V.
    output_um : ndarray, shape (N,)
        Measured deflection in µm.
    input_col, output_col : str
        The column names used.
    axis : str
        The output axis (``"y"``, ``"a1"``: any axis name).
    from_axis : str or None
        The input axis of a coupling path, or None for the direct path.
    """

    recording: Recording
    input_v: np.ndarray
    output_um: np.ndarray
    input_col: str
    output_col: str
    axis: str = ""
    from_axis: str | None = None

    @property
    def sample_time_s(self) -> float:
        """Sample time in s."""
        return self.recording.sample_time_s

    @property
    def source(self) -> str:
        """The file the data was read from."""
        return self.recording.source

    @property
    def time_s(self) -> np.ndarray:
        """Sample times in s, shape (N,)."""
        return self.recording.time_s

    @property
    def n_samples(self) -> int:
        """Number of samples N."""
        return self.recording.n_samples


# --------------------------------------------------------------------------- public functions


def read_recording(
    path: str | os.PathLike,
    *,
    time_col: str | None = None,
    sample_time_s: float | None = None,
    columns: Iterable[str | int] | None = None,
    output_columns: Iterable[str | int] = (),
    output_unit: str | None = None,
    input_columns: Iterable[str | int] = (),
    sensor_gain_um_per_v: float | None = None,
    min_samples: int = 2,
    trust_units: bool = False,
) -> Recording:
    """Read a recording and check that it is usable.

    Parameters
    ----------
    path : str or path-like
        CSV, ``.csv.gz``, Parquet, ``.mat`` or whitespace-separated text file.
    time_col : str, optional
        Name of the time column in s.  Default ``"t"`` when the file has it;
        ``"none"`` builds the time from ``sample_time_s`` as ``k * Ts``.
    sample_time_s : float, optional
        Sample time in s, for files without a time column.  When the file also
        has a time column, both must agree within 1 %.
    columns : iterable of str or int, optional
        Signals to keep (names, or 1-based positions).  Default: every column
        except the time column.  Only these are checked.
    output_columns : iterable of str or int
        Columns measured in ``output_unit``; they are converted to µm (and added
        to ``columns`` when missing there).
    output_unit : {"m", "mm", "um", "nm"}, optional
        Unit of the output columns.  Default: the unit in the column's header
        (``y [nm]``, ``y (mm)``), else µm.  A header unit that contradicts it is
        an error.
    input_columns : iterable of str or int
        Input-voltage columns: a voltage unit in their header (``u_y [mV]``,
        ``u [kV]``) is converted to V, any other unit refused (and they are
        added to ``columns`` when missing there).
    sensor_gain_um_per_v : float, optional
        Gain of the sensor in µm/V, for output columns that hold the sensor's
        voltage: a header ``y [V]`` (or ``y [mV]``) needs it, a header without a
        unit is then taken as V.  Not together with ``output_unit``.
    min_samples : int
        Fewest samples accepted (at least 2).
    trust_units : bool
        Accept a time column whose sample time is outside 1 µs .. 1 s (refused otherwise, as a unit
        mistake: :func:`piezo_ident.io.units.implausible_sample_time`).

    Returns
    -------
    Recording

    Raises
    ------
    InputError
        Missing file, unknown format, missing column, non-numeric cell, NaN or
        infinite value, time not strictly increasing or not uniform, sample
        time contradicting the time column, too few samples, unknown unit,
        a sensor voltage without a gain.
        The message names the file, the column and the first bad (1-based
        data) row.
    """
    src = str(path)
    check_output_options(output_unit, sensor_gain_um_per_v, src)
    table = read_table(path, src)

    # ---- which columns
    outputs = [str(c).strip() for c in output_columns]
    inputs = [str(c).strip() for c in input_columns]
    if columns is None:
        requested: list[str] | None = None
    else:
        requested = [str(c).strip() for c in columns]
        requested += [c for c in inputs + outputs if c not in requested]

    # ---- time column
    tname: str | None
    if time_col is not None and str(time_col).strip().lower() == _NO_TIME:
        tname = None
    elif time_col is not None:
        tname = table.resolve(str(time_col).strip(), what="time column")
    else:
        tname = _default_time_col(table.names)
    if tname is None and sample_time_s is None and time_col is not None:
        raise InputError(
            f"Recording {src} is read without a time column, so it needs a sample time in s (--sample-time)."
        )
    if tname is None and sample_time_s is None:
        raise InputError(
            f"Recording {src} has no time column '{_DEFAULT_TIME_COL}' "
            f"(columns present: {list_names(table.names)}): give the time column (--time-col) "
            f"or the sample time in s (--sample-time)."
        )
    if sample_time_s is not None:
        sample_time_s = float(sample_time_s)
        if not (math.isfinite(sample_time_s) and sample_time_s > 0):
            raise InputError(
                f"The sample time given for {src} must be a positive number of seconds, not {sample_time_s!r}."
            )

    if requested is None:
        keys = [n for n in table.names if n != tname]
        resolved = list(keys)
        if not keys:
            raise InputError(
                f"Recording {src} has no signal columns besides the time (columns present: {list_names(table.names)})."
            )
    else:
        keys = requested
        resolved = [table.resolve(k, what="column") for k in keys]
        for k, r in zip(keys, resolved):
            if tname is not None and r == tname:
                raise InputError(
                    f"Recording {src}: column '{k}' is its time column, so it cannot also be the input or the "
                    f"output (to use it as a signal, read the file with --time-col none and --sample-time).")

    # ---- units: read, or refused, before any number is
    file_name = dict(zip(keys, resolved))
    factors: dict[str, tuple[float, str, str]] = {}   # key -> (factor, unit after it, "to V"/"to µm")
    for k in keys:
        if k in outputs:
            factors[k] = (output_factor(file_name[k], src, output_unit, sensor_gain_um_per_v), "um", "µm")
        elif k in inputs:
            factors[k] = (input_factor(file_name[k], src), "V", "V")
    t_factor = time_factor(tname, src) if tname is not None and tname not in table.timestamps else 1.0

    # ---- numbers, lengths, finiteness
    time_raw = table.numeric(tname) if tname is not None else None
    raw = {k: table.numeric(r) for k, r in zip(keys, resolved)}
    if columns is None:
        # a struct may carry parameter vectors next to the signals: keep the signals' length only
        n_ref = len(time_raw) if time_raw is not None else _modal_length(raw)
        raw = {k: v for k, v in raw.items() if len(v) == n_ref}
    lengths = {k: len(v) for k, v in raw.items()}
    if time_raw is not None:
        lengths = {tname: len(time_raw), **lengths}
    if len(set(lengths.values())) > 1:
        desc = ", ".join(f"'{k}' {n}" for k, n in lengths.items())
        raise InputError(f"Recording {src} has columns of different lengths ({desc} rows).")
    n = next(iter(lengths.values()))
    min_needed = max(int(min_samples), 2)
    if n < min_needed:
        raise InputError(f"Recording {src} has {n} samples; at least {min_needed} are needed.")

    checked = ([(tname, time_raw)] if time_raw is not None else []) + [
        (r, raw[k]) for k, r in zip(keys, resolved) if k in raw
    ]
    check_finite(checked, f"Recording {src}")

    # ---- time
    if time_raw is not None:
        time_s = time_raw if tname in table.timestamps else time_raw * t_factor
        ts = _check_time(time_s, src, tname)
        implausible = None if trust_units else implausible_sample_time(src, tname, ts)
        if implausible:
            raise InputError(f"{implausible[:-1]}; {TRUST_HINT}.")
        if sample_time_s is not None and abs(ts - sample_time_s) > JITTER_TOLERANCE * sample_time_s:
            raise InputError(
                f"Recording {src}: time column '{tname}' gives a sample time of {ts:.6g} s "
                f"but {sample_time_s:.6g} s was given (--sample-time)."
            )
        if (sample_time_s is None and ts >= SLOW_SAMPLE_TIME_S and split_unit(tname)[1] is None
                and tname not in table.timestamps):
            warnings.warn(
                f"Recording {src}: time column '{tname}' gives a sample time of {ts:.6g} s, slow for a piezo "
                f"actuator: if it is not in seconds, name its unit in the header (e.g. '{tname} [ms]') or "
                f"give --time-col none --sample-time S", PiezoIdentWarning, stacklevel=2)
    else:
        ts = float(sample_time_s)
        time_s = np.arange(n, dtype=np.float64) * ts

    # ---- units
    signals: dict[str, np.ndarray] = {}
    units: dict[str, str] = {}
    for k in raw:
        v = raw[k]
        if k in factors:
            factor, units[k], to = factors[k]
            with np.errstate(over="ignore"):
                v = v * factor
            check_finite([(file_name[k], v)], f"Recording {src}", after=f"once converted to {to}")
        else:
            units[k] = split_unit(file_name[k])[1] or ""   # taken as it is: its stated unit, if any
        v = np.ascontiguousarray(v, dtype=np.float64)
        v.setflags(write=False)
        signals[k] = v
    time_s = np.ascontiguousarray(time_s, dtype=np.float64)
    time_s.setflags(write=False)
    header_units = {k: split_unit(file_name[k])[1] for k in signals if split_unit(file_name[k])[1] is not None}
    return Recording(source=src, time_s=time_s, sample_time_s=float(ts), signals=signals, units=units, time_col=tname,
                     header_units=header_units)


def load_axis_data(
    path: str | os.PathLike,
    axis: str,
    *,
    from_axis: str | None = None,
    input_col: str | int | None = None,
    output_col: str | int | None = None,
    time_col: str | None = None,
    output_unit: str | None = None,
    sample_time_s: float | None = None,
    sensor_gain_um_per_v: float | None = None,
    min_samples: int = 16,
    require_excitation: bool = True,
    trust_units: bool = False,
) -> AxisData:
    """Read the input voltage and the measured deflection of one axis.

    The keyword arguments map 1:1 onto the CLI options of
    :func:`piezo_ident.cli.common.recording_options`.

    Parameters
    ----------
    path : str or path-like
        Recording file (see :func:`read_recording`).
    axis : str
        Output axis (any axis name, :mod:`piezo_ident.io.axes`).
    from_axis : str, optional
        Input axis of a coupling path (paper eq. 6); default: ``axis``.
    input_col : str or int, optional
        Input-voltage column in V (or a voltage unit in its header); default ``u_<from_axis or axis>``.
    output_col : str or int, optional
        Deflection column; default ``<axis>``.
    time_col, output_unit, sample_time_s, sensor_gain_um_per_v, min_samples
        As in :func:`read_recording`.
    require_excitation : bool
        Refuse an input that never changes (nothing to identify).
    trust_units : bool
        As in :func:`read_recording`.

    Returns
    -------
    AxisData

    Raises
    ------
    InputError
        Unknown axis, any problem of :func:`read_recording`, or an input that
        never changes.
    """
    axis = check_axis(axis)
    if from_axis is not None:
        from_axis = check_axis(from_axis, "input axis")
    in_col = f"u_{from_axis or axis}" if input_col is None else str(input_col).strip()
    out_col = axis if output_col is None else str(output_col).strip()
    if in_col == out_col:
        raise InputError(f"The input and the output column of {path} are both '{in_col}'.")
    rec = read_recording(
        path,
        time_col=time_col,
        sample_time_s=sample_time_s,
        columns=[in_col, out_col],
        input_columns=[in_col],
        output_columns=[out_col],
        output_unit=output_unit,
        sensor_gain_um_per_v=sensor_gain_um_per_v,
        min_samples=min_samples,
        trust_units=trust_units,
    )
    u = rec[in_col]
    y = rec[out_col]
    if require_excitation:
        span = float(np.ptp(u))
        scale = float(np.max(np.abs(u)))
        if span <= EXCITATION_RTOL * scale or span == 0.0:
            raise InputError(
                f"Recording {rec.source}: input column '{in_col}' never changes "
                f"(it stays at {u[0]:.6g} V over all {rec.n_samples} rows), so there is nothing to identify."
            )
        if float(np.ptp(y)) == 0.0:
            warnings.warn(
                f"Recording {rec.source}: output column '{out_col}' never changes (is it the right column?)",
                PiezoIdentWarning, stacklevel=2,
            )
    return AxisData(
        recording=rec, input_v=u, output_um=y, input_col=in_col, output_col=out_col,
        axis=axis, from_axis=from_axis,
    )


# --------------------------------------------------------------------------- checks


def _default_time_col(names: list[str]) -> str | None:
    """``t``, else the one column named ``t`` or ``time`` with a time unit (``t [ms]``, ``Time (s)``, ``time_us``)."""
    if _DEFAULT_TIME_COL in names:
        return _DEFAULT_TIME_COL
    def timed(name: str) -> bool:
        base, unit = split_unit(name)
        return base.lower() in ("t", "time") and unit is not None and unit.lower() in TIME_UNITS_TO_S

    found = [c for c in names if timed(c)]
    return found[0] if len(found) == 1 else None


def _check_time(t: np.ndarray, src: str, name: str) -> float:
    dt = np.diff(t)
    nonpos = dt <= 0
    if nonpos.any():
        i = int(np.argmax(nonpos)) + 1
        raise InputError(
            f"Recording {src}: time column '{name}' is not strictly increasing at data row {i + 1} "
            f"({t[i]:.9g} s after {t[i - 1]:.9g} s)."
        )
    # the median step is the reference: one gap must not shift it and hide where the gap is
    ref = float(np.median(dt))
    jitter = np.abs(dt - ref) >= JITTER_TOLERANCE * ref
    if jitter.any():
        i = int(np.argmax(jitter)) + 1
        raise InputError(
            f"Recording {src}: time column '{name}' is not uniformly sampled at data row {i + 1} "
            f"(step {dt[i - 1]:.6g} s against a typical step of {ref:.6g} s; at most 1 % jitter is accepted; "
            f"a rounded time column can be replaced by --time-col none --sample-time S)."
        )
    return float((t[-1] - t[0]) / (len(t) - 1))


def _modal_length(raw: Mapping[str, np.ndarray]) -> int:
    lengths = [len(v) for v in raw.values()]
    return max(set(lengths), key=lambda n: (lengths.count(n), n))
