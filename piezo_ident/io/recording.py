"""Recordings: reading time series from CSV, Parquet, MATLAB and plain-text files (contract section 1).

One type, :class:`Recording`, holds the time vector, the sample time, the named
signals (float64, outputs converted to µm) and their units.  :func:`read_recording`
reads any supported file; :func:`load_axis_data` picks the input voltage and the
measured deflection of one axis, which is what the fitters consume.

Supported formats, chosen by the file name:

* ``.csv`` and ``.csv.gz``: comma- (or semicolon-/tab-) separated with a header
  line; a file whose first line is all numbers has no header and its columns
  are named ``"1"``, ``"2"``, ... (1-based).  With a semicolon, tab or
  whitespace separator, decimal commas (``1,25``) are read too.
* ``.parquet`` / ``.pq``.
* ``.mat`` (MATLAB v5/v7 via :func:`scipy.io.loadmat`): plain top-level
  vectors, a struct of vectors (columns named by field), or a dSPACE-like
  struct with ``X.Data`` (time, column ``"t"``) and ``Y(i).Data`` named by
  ``Y(i).Name``.  A matrix variable ``M`` of k columns gives ``M_1`` ... ``M_k``.
* whitespace-separated text (``.dat``, ``.txt``, ``.tsv`` or any other text
  file): without a header the columns are ``"1"``, ``"2"``, ...; a first line
  that is not all numbers is the header.  Leading lines starting with ``#`` or
  ``%`` are comments.

A column may always be given by its 1-based position (``"5"``) when no column
has that name, and by its name without the unit at its end (``"y"`` for
``"y [nm]"``).  Such a unit is applied: a length unit on an output column is
converted to µm, a time unit (``t [ms]``, ``time_us``) to s.  Every problem raises :class:`~piezo_ident.errors.InputError`
with one sentence that names the file, the column and the first bad row.  Rows
are *data rows* counted from 1, not counting a header line.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from piezo_ident.errors import InputError, PiezoIdentWarning

__all__ = [
    "Recording",
    "AxisData",
    "read_recording",
    "load_axis_data",
    "OUTPUT_UNITS_TO_UM",
    "JITTER_TOLERANCE",
]

#: Factor from each accepted output unit to µm.
OUTPUT_UNITS_TO_UM: dict[str, float] = {"m": 1e6, "mm": 1e3, "um": 1.0, "µm": 1.0, "μm": 1.0, "nm": 1e-3}

#: Largest accepted relative deviation of one time step from the mean step (contract section 1).
JITTER_TOLERANCE = 0.01

#: A sample time read from a unitless time column at or above this (s) is warned about: ms, not s?
SLOW_SAMPLE_TIME_S = 0.05

#: Relative range of an input below which it counts as never changing.
EXCITATION_RTOL = 1e-9

_AXES = ("y", "z")
_NO_TIME = "none"
_DEFAULT_TIME_COL = "t"
#: Factor from each time unit accepted in a column header (``t [ms]``, ``time_us``) to s.
TIME_UNITS_TO_S: dict[str, float] = {"s": 1.0, "sec": 1.0, "ms": 1e-3, "msec": 1e-3, "us": 1e-6, "µs": 1e-6,
                                     "μs": 1e-6, "ns": 1e-9, "min": 60.0}
# a unit at the end of a column name: "y [um]", "y (mm)", "t[ms]"; and the time suffixes "t_ms", "time_us"
_UNIT_RE = re.compile(r"^(?P<base>.*?)\s*[\[(]\s*(?P<unit>[^\[\]()]*?)\s*[\])]$")
_TIME_SUFFIX_RE = re.compile(r"^(?P<base>t|time)_(?P<unit>s|ms|us|ns)$", re.IGNORECASE)
_TEXT_EXTS = (".dat", ".txt", ".tsv", ".asc", ".prn")
#: Lines read ahead to find the separator, the header and a decimal comma.
_SNIFF_LINES = 20
_REFUSED_TEXT_EXTS = (".json", ".xml", ".html", ".htm", ".yaml", ".yml", ".toml", ".md")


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
    """

    source: str
    time_s: np.ndarray
    sample_time_s: float
    signals: dict[str, np.ndarray]
    units: dict[str, str]
    time_col: str | None = None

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
            f"Recording {self.source} has no column '{key}' (columns present: {_list(self.signals)})."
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
        The output axis (``"y"`` or ``"z"``).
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
    min_samples: int = 2,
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
    min_samples : int
        Fewest samples accepted (at least 2).

    Returns
    -------
    Recording

    Raises
    ------
    InputError
        Missing file, unknown format, missing column, non-numeric cell, NaN or
        infinite value, time not strictly increasing or not uniform, sample
        time contradicting the time column, too few samples, unknown unit.
        The message names the file, the column and the first bad (1-based
        data) row.
    """
    src = str(path)
    if output_unit is not None:
        _unit_factor(output_unit, src)
    table = _read_table(Path(path), src)

    # ---- which columns
    outputs = [str(c).strip() for c in output_columns]
    if columns is None:
        requested: list[str] | None = None
    else:
        requested = [str(c).strip() for c in columns]
        requested += [c for c in outputs if c not in requested]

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
            f"(columns present: {_list(table.names)}): give the time column (--time-col) "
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
                f"Recording {src} has no signal columns besides the time (columns present: {_list(table.names)})."
            )
    else:
        keys = requested
        resolved = [table.resolve(k, what="column") for k in keys]
        for k, r in zip(keys, resolved):
            if tname is not None and r == tname:
                raise InputError(
                    f"Recording {src}: column '{k}' is its time column, so it cannot also be the input or the "
                    f"output (to use it as a signal, read the file with --time-col none and --sample-time).")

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
    _check_finite(checked, src)

    # ---- time
    if time_raw is not None:
        time_s = time_raw if tname in table.timestamps else time_raw * _time_factor(tname, src)
        ts = _check_time(time_s, src, tname)
        if sample_time_s is not None and abs(ts - sample_time_s) > JITTER_TOLERANCE * sample_time_s:
            raise InputError(
                f"Recording {src}: time column '{tname}' gives a sample time of {ts:.6g} s "
                f"but {sample_time_s:.6g} s was given (--sample-time)."
            )
        if (sample_time_s is None and ts >= SLOW_SAMPLE_TIME_S and _split_unit(tname)[1] is None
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
    file_name = dict(zip(keys, resolved))
    for k in raw:
        v = raw[k]
        if k in outputs:
            with np.errstate(over="ignore"):
                v = v * _output_factor(output_unit, file_name[k], src)
            _check_finite([(file_name[k], v)], src, after="once converted to µm")
            units[k] = "um"
        else:
            units[k] = ""
        v = np.ascontiguousarray(v, dtype=np.float64)
        v.setflags(write=False)
        signals[k] = v
    time_s = np.ascontiguousarray(time_s, dtype=np.float64)
    time_s.setflags(write=False)
    return Recording(source=src, time_s=time_s, sample_time_s=float(ts), signals=signals, units=units, time_col=tname)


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
    min_samples: int = 16,
    require_excitation: bool = True,
) -> AxisData:
    """Read the input voltage and the measured deflection of one axis.

    The keyword arguments map 1:1 onto the CLI options of
    :func:`piezo_ident.cli.common.recording_options`.

    Parameters
    ----------
    path : str or path-like
        Recording file (see :func:`read_recording`).
    axis : {"y", "z"}
        Output axis.
    from_axis : {"y", "z"}, optional
        Input axis of a coupling path (paper eq. 6); default: ``axis``.
    input_col : str or int, optional
        Input-voltage column in V; default ``u_<from_axis or axis>``.
    output_col : str or int, optional
        Deflection column; default ``<axis>``.
    time_col, output_unit, sample_time_s, min_samples
        As in :func:`read_recording`.
    require_excitation : bool
        Refuse an input that never changes (nothing to identify).

    Returns
    -------
    AxisData

    Raises
    ------
    InputError
        Unknown axis, any problem of :func:`read_recording`, or an input that
        never changes.
    """
    if axis not in _AXES:
        raise InputError(f"Axis must be 'y' or 'z', not {axis!r}.")
    if from_axis is not None and from_axis not in _AXES:
        raise InputError(f"The input axis must be 'y' or 'z', not {from_axis!r}.")
    in_col = f"u_{from_axis or axis}" if input_col is None else str(input_col).strip()
    out_col = axis if output_col is None else str(output_col).strip()
    if in_col == out_col:
        raise InputError(f"The input and the output column of {path} are both '{in_col}'.")
    rec = read_recording(
        path,
        time_col=time_col,
        sample_time_s=sample_time_s,
        columns=[in_col, out_col],
        output_columns=[out_col],
        output_unit=output_unit,
        min_samples=min_samples,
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


def _split_unit(name: str) -> tuple[str, str | None]:
    """``"y [um]"`` -> ``("y", "um")``; ``"t_ms"`` -> ``("t", "ms")``; a name without a unit -> ``(name, None)``."""
    m = _UNIT_RE.match(name) or _TIME_SUFFIX_RE.match(name)
    if m is None or not m.group("base"):
        return name, None
    return m.group("base").strip(), m.group("unit").strip()


def _default_time_col(names: list[str]) -> str | None:
    """``t``, else the one column named ``t`` or ``time`` with a time unit (``t [ms]``, ``Time (s)``, ``time_us``)."""
    if _DEFAULT_TIME_COL in names:
        return _DEFAULT_TIME_COL
    def timed(name: str) -> bool:
        base, unit = _split_unit(name)
        return base.lower() in ("t", "time") and unit is not None and unit.lower() in TIME_UNITS_TO_S

    found = [c for c in names if timed(c)]
    return found[0] if len(found) == 1 else None


def _time_factor(name: str, src: str) -> float:
    unit = _split_unit(name)[1]
    if unit is None:
        return 1.0
    key = unit.lower()                     # every key is lower case
    if key not in TIME_UNITS_TO_S:
        raise InputError(f"Recording {src}: time column '{name}' has the unit '{unit}', which is not a time "
                         f"unit ({', '.join(TIME_UNITS_TO_S)}).")
    return TIME_UNITS_TO_S[key]


def _output_factor(unit: str | None, name: str, src: str) -> float:
    """Factor to µm of output column ``name``: the stated unit, else the header's, else 1."""
    header = _split_unit(name)[1]
    header_factor = OUTPUT_UNITS_TO_UM.get(header) if header is not None else None
    if unit is None:
        return 1.0 if header_factor is None else header_factor
    factor = _unit_factor(unit, src)
    if header_factor is not None and header_factor != factor:
        raise InputError(f"Recording {src}: column '{name}' is in {header} by its header, but the output unit "
                         f"was given as {unit} (--output-unit): make them agree.")
    return factor


def _unit_factor(unit: str, src: str) -> float:
    key = str(unit).strip()
    if key not in OUTPUT_UNITS_TO_UM:
        raise InputError(f"Unknown output unit {unit!r} for {src}: use m, mm, um or nm.")
    return OUTPUT_UNITS_TO_UM[key]


def _check_finite(cols: list[tuple[str, np.ndarray]], src: str, after: str = "") -> None:
    first: tuple[int, str, float] | None = None
    for name, v in cols:
        bad = ~np.isfinite(v)
        if bad.any():
            i = int(np.argmax(bad))
            if first is None or i < first[0]:
                first = (i, name, float(v[i]))
    if first is not None:
        i, name, val = first
        what = "a missing or NaN value" if math.isnan(val) else f"an infinite value ({val})"
        when = f" {after}" if after else ""
        raise InputError(f"Recording {src}: column '{name}' has {what}{when} at data row {i + 1}.")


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


def _list(names: Iterable[str]) -> str:
    names = list(names)
    shown = ", ".join(names[:40])
    if len(names) > 40:
        shown += f", ... ({len(names)} in all)"
    return shown or "none"


# --------------------------------------------------------------------------- tables


class _Table:
    """Columns of a file before checking: name -> raw values, in file order."""

    def __init__(self, src: str, names: list[str], getter, headerless: bool = False,
                 timestamps: frozenset = frozenset()):
        self.src = src
        self.names = names
        self._get = getter
        self.headerless = headerless
        self.timestamps = timestamps  # datetime/timedelta columns, already in s

    def resolve(self, name: str, what: str) -> str:
        if name in self.names:
            return name
        if name.isdigit() and 1 <= int(name) <= len(self.names):
            return self.names[int(name) - 1]
        # dSPACE signal names are block paths: accept the last path component when unique
        base = [c for c in self.names if _basename(c) == name]
        if len(base) == 1:
            return base[0]
        folded = [c for c in self.names if c.lower() == name.lower()]
        if len(folded) == 1:
            return folded[0]
        # a unit in the header: "y" is "y [um]"
        for same in (lambda a, b: a == b, lambda a, b: a.lower() == b.lower()):
            united = [c for c in self.names if _split_unit(c)[1] is not None and same(_split_unit(c)[0], name)]
            if len(united) == 1:
                return united[0]
        hint = " (a file without a header has its columns numbered from 1)" if self.headerless else ""
        raise InputError(
            f"Recording {self.src} has no {what} '{name}' (columns present: {_list(self.names)}){hint}."
        )

    def numeric(self, name: str) -> np.ndarray:
        return self._get(name)


def _basename(name: str) -> str:
    return name.replace('"', "").rstrip("/").rsplit("/", 1)[-1].strip()


def _read_table(path: Path, src: str) -> _Table:
    if not path.exists():
        raise InputError(f"Recording {src} does not exist.")
    if path.is_dir():
        raise InputError(f"Recording {src} is a directory, not a file.")
    name = path.name.lower()
    try:
        if path.stat().st_size == 0:
            raise InputError(f"Recording {src} is empty.")
        if name.endswith((".csv", ".csv.gz")):
            return _read_text(path, src, kind="csv")
        if name.endswith((".parquet", ".pq")):
            return _read_parquet(path, src)
        if name.endswith(".mat"):
            return _read_mat(path, src)
        if name.endswith(_REFUSED_TEXT_EXTS):
            raise _unknown_format(src, path)
        if name.endswith(_TEXT_EXTS) or name.endswith(tuple(e + ".gz" for e in _TEXT_EXTS)):
            return _read_text(path, src, kind="whitespace")
        if _looks_like_text(path):
            return _read_text(path, src, kind="whitespace")
        raise _unknown_format(src, path)
    except InputError:
        raise
    except PermissionError as exc:
        raise InputError(f"Recording {src} cannot be opened: permission denied.") from exc
    except Exception as exc:  # noqa: BLE001
        # Only the third-party readers run in this block, and a corrupt file makes them raise almost
        # anything (zlib.error, struct.error, EOFError, MemoryError for absurd sizes, pandas/pyarrow
        # parse errors): each one means "this file cannot be read", which is bad input, not a bug.
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(f"Recording {src} cannot be read: {msg.rstrip('.')}.") from exc


def _unknown_format(src: str, path: Path) -> InputError:
    ext = "".join(path.suffixes[-2:]) or "no extension"
    return InputError(
        f"Recording {src} has an unknown format ({ext}): use CSV, .csv.gz, Parquet, MATLAB .mat "
        f"or whitespace-separated text."
    )


def _looks_like_text(path: Path) -> bool:
    with open(path, "rb") as fh:
        head = fh.read(8192)
    if b"\x00" in head:
        return False
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as exc:
        # a multi-byte character cut at the end of the block is still text
        return exc.start >= len(head) - 3
    return True


def _open_text(path: Path):
    if path.name.lower().endswith(".gz"):
        import gzip

        return gzip.open(path, "rt", encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _decimal_comma(rows: list[list[str]]) -> bool:
    """True when the data cells use a decimal comma (``1,25``; European spreadsheets).

    Only asked when the column separator is not a comma.  Some cell must have a
    comma, and every non-empty cell must be a number once it is read as a point.
    """
    cells = [tok for row in rows for tok in row if tok]
    return (any("," in tok for tok in cells)
            and all(tok.count(",") <= 1 and _is_number(tok.replace(",", ".")) for tok in cells))


def _read_text(path: Path, src: str, kind: str) -> _Table:
    import pandas as pd

    skip = 0
    lines: list[str] = []
    with _open_text(path) as fh:
        for line in fh:
            stripped = line.strip().lstrip("\ufeff")
            if not stripped or stripped.startswith(("#", "%")):
                if not lines:
                    skip += 1
                continue
            lines.append(stripped)
            if len(lines) == _SNIFF_LINES:
                break
    if not lines:
        raise InputError(f"Recording {src} contains no data.")
    first = lines[0]
    if kind == "csv":
        # ';' and tab first: a file separated by them may have decimal commas
        sep = next((s for s in (";", "\t", ",") if s in first), ",")
        split = lambda text: [tok.strip().strip('"') for tok in text.split(sep)]  # noqa: E731
        opts = dict(sep=sep, skipinitialspace=True)
    else:
        sep = r"\s+"
        split = str.split
        opts = dict(sep=sep)
    tokens = split(first)
    while kind == "csv" and len(tokens) > 1 and not tokens[-1]:
        tokens.pop()  # a separator at the end of the line (spreadsheet exports)
    comma = sep != "," and _decimal_comma([tokens])
    headerless = all(_is_number(tok.replace(",", ".") if comma else tok) for tok in tokens)
    if sep != "," and _decimal_comma([split(text) for text in (lines if headerless else lines[1:])]):
        opts["decimal"] = ","
    if kind == "csv":
        # Data rows one field longer than the header: pandas would silently take the first column as
        # row names and shift every other column onto the next name.  An empty last field is a
        # trailing separator (dropped); anything else cannot be matched to the names.
        rows = [split(text) for text in lines[0 if headerless else 1:]]
        if rows and all(len(r) == len(tokens) + 1 for r in rows):
            if not all(not r[-1] for r in rows):
                raise InputError(
                    f"Recording {src}: its data rows have {len(tokens) + 1} fields but the header names "
                    f"{len(tokens)} columns ({_list(tokens)}), so the values cannot be matched to the names: "
                    f"name every column in the header.")
            opts["index_col"] = False
    if headerless:
        df = pd.read_csv(path, header=None, skiprows=skip, names=[str(i + 1) for i in range(len(tokens))],
                         encoding_errors="replace", **opts)
    else:
        df = pd.read_csv(path, header=0, skiprows=skip, encoding_errors="replace", **opts)
        df.columns = [str(c).strip() for c in df.columns]
        # columns with neither a name nor a value (a separator at the end of every line)
        empty = [c for c in df.columns if c.startswith("Unnamed: ") and df[c].isna().all()]
        df = df.drop(columns=empty)
    return _frame_table(df, src, headerless, decimal=opts.get("decimal", "."))


def _read_parquet(path: Path, src: str) -> _Table:
    import pandas as pd

    df = pd.read_parquet(path)
    if any(name is not None for name in df.index.names):
        df = df.reset_index()  # a named index (pandas' to_parquet keeps e.g. the time as index) is a column
    df.columns = [str(c) for c in df.columns]
    return _frame_table(df, src, headerless=False)


def _frame_table(df, src: str, headerless: bool, decimal: str = ".") -> _Table:
    from pandas.api import types as pdt

    names = list(df.columns)
    dtypes = [df.dtypes.iloc[i] for i in range(len(names))]
    stamps = frozenset(c for c, dt in zip(names, dtypes)
                       if pdt.is_datetime64_any_dtype(dt) or pdt.is_timedelta64_dtype(dt))

    def get(name: str) -> np.ndarray:
        col = df[name]
        if isinstance(col, type(df)):  # duplicated header name
            col = col.iloc[:, 0]
        return _series_to_float(col, src, name, decimal)

    return _Table(src, names, get, headerless, stamps)


def _series_to_float(col, src: str, name: str, decimal: str = ".") -> np.ndarray:
    import pandas as pd
    from pandas.api import types as pdt

    if pdt.is_bool_dtype(col.dtype):
        return _not_numeric(src, name, 0, col.iloc[0] if len(col) else "")
    if pdt.is_datetime64_any_dtype(col.dtype):
        # absolute timestamps (also time-zone aware): seconds since the first sample
        return (col - col.iloc[0]).dt.total_seconds().to_numpy(dtype=np.float64) if len(col) else np.zeros(0)
    if pdt.is_timedelta64_dtype(col.dtype):
        return col.dt.total_seconds().to_numpy(dtype=np.float64)
    if pdt.is_numeric_dtype(col.dtype) and not pdt.is_complex_dtype(col.dtype):
        return col.to_numpy(dtype=np.float64, na_value=np.nan)
    # pandas leaves a whole column as text when one cell does not parse, decimal commas included
    text = col.astype("string").str.replace(",", ".", regex=False) if decimal == "," else col
    coerced = pd.to_numeric(text, errors="coerce")
    bad = (coerced.isna() & col.notna()).to_numpy()
    if bad.any():
        i = int(np.argmax(bad))
        return _not_numeric(src, name, i, col.iloc[i])
    return coerced.to_numpy(dtype=np.float64, na_value=np.nan)


def _not_numeric(src: str, name: str, i: int, value) -> np.ndarray:
    text = str(value).strip()
    if len(text) > 30:
        text = text[:27] + "..."
    raise InputError(f"Recording {src}: column '{name}' has a non-numeric value '{text}' at data row {i + 1}.")


# --------------------------------------------------------------------------- MATLAB


def _read_mat(path: Path, src: str) -> _Table:
    import scipy.io

    try:
        data = scipy.io.loadmat(path, simplify_cells=True)
    except NotImplementedError as exc:  # v7.3 = HDF5
        raise InputError(
            f"Recording {src} is a MATLAB v7.3 (HDF5) file, which is not supported: save it with "
            f"save(..., '-v7') or export it to CSV."
        ) from exc
    top = {k: v for k, v in data.items() if not k.startswith("__")}
    cols: dict[str, object] = {}
    if _is_dspace(top):
        _add_dspace(top, cols)
    else:
        for key, val in top.items():
            if isinstance(val, dict) and _is_dspace(val):
                _add_dspace(val, cols)
            else:
                _add_mat_value(key, val, cols, prefix="")
    if not cols:
        raise InputError(f"Recording {src} contains no numeric vectors (variables: {_list(top)}).")

    def get(name: str) -> np.ndarray:
        return _mat_to_float(cols[name], src, name)

    return _Table(src, list(cols), get)


def _is_dspace(d: dict) -> bool:
    x, y = d.get("X"), d.get("Y")
    if not isinstance(x, dict) or "Data" not in x:
        return False
    items = [y] if isinstance(y, dict) else y
    if isinstance(items, np.ndarray) and items.dtype == object:
        items = list(items)
    return isinstance(items, list) and bool(items) and all(isinstance(i, dict) and "Data" in i for i in items)


def _add_dspace(d: dict, cols: dict) -> None:
    y = d["Y"]
    items = [y] if isinstance(y, dict) else list(y)
    cols["t"] = d["X"]["Data"]
    for i, item in enumerate(items):
        name = item.get("Name")
        name = str(name).strip() if isinstance(name, str) and name.strip() else f"Y{i + 1}"
        if name in cols:
            name = f"{name}#{i + 1}"
        cols[name] = item["Data"]


def _add_mat_value(key: str, val, cols: dict, prefix: str) -> None:
    name = f"{prefix}{key}"
    if isinstance(val, dict):
        for k, v in val.items():
            before = len(cols)
            _add_mat_value(k, v, cols, prefix="")
            if len(cols) == before and isinstance(v, np.ndarray) and v.ndim >= 1:
                # same field name as an earlier signal: qualify it
                _add_mat_value(k, v, cols, prefix=f"{name}.")
        return
    if not isinstance(val, np.ndarray) or val.dtype.kind not in "biufc" or val.ndim == 0 or val.size < 2:
        return  # scalars (e.g. a sample time), strings and cells are not signals
    if val.ndim == 1:
        if name not in cols:
            cols[name] = val
        return
    if val.ndim == 2:
        mat = val if val.shape[0] >= val.shape[1] else val.T  # samples along the longer dimension
        for j in range(mat.shape[1]):
            cname = f"{name}_{j + 1}"
            if cname not in cols:
                cols[cname] = mat[:, j]


def _mat_to_float(val, src: str, name: str) -> np.ndarray:
    arr = np.asarray(val)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim > 1 and sum(d > 1 for d in arr.shape) <= 1:
        arr = arr.reshape(-1)
    if arr.ndim != 1:
        raise InputError(f"Recording {src}: column '{name}' is a {arr.shape} array, not a vector.")
    if arr.dtype.kind == "c":
        bad = np.nonzero(arr.imag != 0)[0]
        if bad.size:
            raise InputError(f"Recording {src}: column '{name}' has a complex value at data row {int(bad[0]) + 1}.")
        arr = arr.real
    if arr.dtype.kind not in "biuf":
        raise InputError(f"Recording {src}: column '{name}' is not numeric.")
    return arr.astype(np.float64)
