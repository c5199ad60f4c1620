"""Tables from files: CSV/text sniffing, Parquet and MATLAB ``.mat``, before any check of their meaning.

:func:`read_table` turns a file into a :class:`Table` (column names in file
order and a reader of each column as float64).  Recordings
(:mod:`piezo_ident.io.recording`) and frequency responses
(:mod:`piezo_ident.io.frf`) both read their files through it; each file kind
then checks its own columns.  The format is chosen by the file name:

* ``.csv`` and ``.csv.gz``: comma- (or semicolon-/tab-) separated with a header
  line; a file whose first line is all numbers has no header and its columns
  are named ``"1"``, ``"2"``, ... (1-based).  With a semicolon, tab or
  whitespace separator, decimal commas (``1,25``) are read too.  A binary file
  under a text name is refused ("not a text recording").
* ``.parquet`` / ``.pq``.
* ``.mat`` (MATLAB v5/v7 via :func:`scipy.io.loadmat`): plain top-level
  vectors, a struct of vectors (columns named by field), or a dSPACE-like
  struct with ``X.Data`` (time, column ``"t"``) and ``Y(i).Data`` named by
  ``Y(i).Name``.  A matrix variable ``M`` of k columns gives ``M_1`` ... ``M_k``.
* whitespace-separated text (``.dat``, ``.txt``, ``.tsv`` or any other text
  file): without a header the columns are ``"1"``, ``"2"``, ...; a first line
  that is not all numbers is the header.  Leading lines starting with ``#`` or
  ``%`` are comments.

Every problem raises :class:`~piezo_ident.errors.InputError` with one sentence
that names the file (as ``"<what> <file>"``), the column and the first bad
data row (counted from 1, not counting a header line).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Iterable

import numpy as np

from piezo_ident.errors import InputError
from piezo_ident.io.units import split_unit

__all__ = ["Table", "read_table", "list_names", "check_finite"]

_TEXT_EXTS = (".dat", ".txt", ".tsv", ".asc", ".prn")
#: Lines read ahead to find the separator, the header and a decimal comma.
_SNIFF_LINES = 20
_REFUSED_TEXT_EXTS = (".json", ".xml", ".html", ".htm", ".yaml", ".yml", ".toml", ".md")
# bytes that do not occur in text (tab, line feed, vertical tab, form feed and carriage return do)
_CONTROL_BYTES = tuple(set(range(0x20)) - {0x09, 0x0A, 0x0B, 0x0C, 0x0D}) + (0x7F,)


def read_table(path: str | os.PathLike, src: str | None = None, what: str = "Recording") -> Table:
    """Read the columns of a file, without checking what they mean.

    Parameters
    ----------
    path : str or path-like
        CSV, ``.csv.gz``, Parquet, ``.mat`` or whitespace-separated text file.
    src : str, optional
        How messages name the file (default ``str(path)``).
    what : str
        What the file is, for messages: ``"Recording"``, ``"Frequency response"``.

    Returns
    -------
    Table

    Raises
    ------
    InputError
        Missing, empty, binary-under-a-text-name, corrupt or unreadable file, unknown format.
    """
    return _read_any(Path(path), f"{what} {str(path) if src is None else src}")


def list_names(names: Iterable[str]) -> str:
    """Column names for a message: comma-separated, at most 40 of them, ``"none"`` when there are none."""
    names = list(names)
    shown = ", ".join(names[:40])
    if len(names) > 40:
        shown += f", ... ({len(names)} in all)"
    return shown or "none"


def check_finite(cols: list[tuple[str, np.ndarray]], label: str, after: str = "") -> None:
    """Refuse the first NaN or infinite value over ``(name, values)`` columns (the lowest data row first).

    ``label`` names the file (``"Recording x.csv"``); ``after`` says when the value became bad
    (``"once converted to µm"``).
    """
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
        raise InputError(f"{label}: column '{name}' has {what}{when} at data row {i + 1}.")


class Table:
    """Columns of a file before checking: name -> raw values, in file order."""

    def __init__(self, label: str, names: list[str], getter, headerless: bool = False,
                 timestamps: frozenset = frozenset()):
        self.label = label  # "Recording <file>": how messages name the file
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
            united = [c for c in self.names if split_unit(c)[1] is not None and same(split_unit(c)[0], name)]
            if len(united) == 1:
                return united[0]
        hint = " (a file without a header has its columns numbered from 1)" if self.headerless else ""
        raise InputError(
            f"{self.label} has no {what} '{name}' (columns present: {list_names(self.names)}){hint}."
        )

    def numeric(self, name: str) -> np.ndarray:
        return self._get(name)


def _basename(name: str) -> str:
    return name.replace('"', "").rstrip("/").rsplit("/", 1)[-1].strip()


def _read_any(path: Path, label: str) -> Table:
    if not path.exists():
        raise InputError(f"{label} does not exist.")
    if path.is_dir():
        raise InputError(f"{label} is a directory, not a file.")
    name = path.name.lower()
    try:
        if path.stat().st_size == 0:
            raise InputError(f"{label} is empty.")
        if name.endswith((".csv", ".csv.gz")):
            return _read_text(path, label, kind="csv")
        if name.endswith((".parquet", ".pq")):
            return _read_parquet(path, label)
        if name.endswith(".mat"):
            return _read_mat(path, label)
        if name.endswith(_REFUSED_TEXT_EXTS):
            raise _unknown_format(label, path)
        if name.endswith(_TEXT_EXTS) or name.endswith(tuple(e + ".gz" for e in _TEXT_EXTS)):
            return _read_text(path, label, kind="whitespace")
        if _looks_like_text(path):
            return _read_text(path, label, kind="whitespace")
        raise _unknown_format(label, path)
    except InputError:
        raise
    except PermissionError as exc:
        raise InputError(f"{label} cannot be opened: permission denied.") from exc
    except Exception as exc:  # noqa: BLE001
        # Only the third-party readers run in this block, and a corrupt file makes them raise almost
        # anything (zlib.error, struct.error, EOFError, MemoryError for absurd sizes, pandas/pyarrow
        # parse errors): each one means "this file cannot be read", which is bad input, not a bug.
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(f"{label} cannot be read: {msg.rstrip('.')}.") from exc


def _unknown_format(label: str, path: Path) -> InputError:
    ext = "".join(path.suffixes[-2:]) or "no extension"
    return InputError(
        f"{label} has an unknown format ({ext}): use CSV, .csv.gz, Parquet, MATLAB .mat "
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


def _check_text(path: Path, label: str) -> None:
    """Refuse a binary file (a Parquet, MATLAB or spreadsheet file under a text name) before pandas reads it."""
    with _open_bytes(path) as fh:
        head = fh.read(8192)
    if head.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise InputError(f"{label} is UTF-16 text, which is not read: save it as UTF-8 (or plain ASCII) text.")
    control = sum(head.count(bytes([c])) for c in _CONTROL_BYTES)
    if b"\x00" in head or control > 0.01 * len(head):
        kind = "comma-separated" if path.name.lower().endswith((".csv", ".csv.gz")) else "whitespace-separated"
        raise InputError(f"{label} is not a text recording (it holds binary data): save it as {kind} text, or "
                         f"give a Parquet or MATLAB file its own extension (.parquet, .mat).")


def _open_bytes(path: Path):
    if path.name.lower().endswith(".gz"):
        import gzip

        return gzip.open(path, "rb")
    return open(path, "rb")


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


def _read_text(path: Path, label: str, kind: str) -> Table:
    import pandas as pd

    _check_text(path, label)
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
        raise InputError(f"{label} contains no data.")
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
                    f"{label}: its data rows have {len(tokens) + 1} fields but the header names "
                    f"{len(tokens)} columns ({list_names(tokens)}), so the values cannot be matched to the names: "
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
    return _frame_table(df, label, headerless, decimal=opts.get("decimal", "."))


def _read_parquet(path: Path, label: str) -> Table:
    import pandas as pd

    df = pd.read_parquet(path)
    if any(name is not None for name in df.index.names):
        df = df.reset_index()  # a named index (pandas' to_parquet keeps e.g. the time as index) is a column
    df.columns = [str(c) for c in df.columns]
    return _frame_table(df, label, headerless=False)


def _frame_table(df, label: str, headerless: bool, decimal: str = ".") -> Table:
    from pandas.api import types as pdt

    names = list(df.columns)
    dtypes = [df.dtypes.iloc[i] for i in range(len(names))]
    stamps = frozenset(c for c, dt in zip(names, dtypes)
                       if pdt.is_datetime64_any_dtype(dt) or pdt.is_timedelta64_dtype(dt))

    def get(name: str) -> np.ndarray:
        col = df[name]
        if isinstance(col, type(df)):  # duplicated header name
            col = col.iloc[:, 0]
        return _series_to_float(col, label, name, decimal)

    return Table(label, names, get, headerless, stamps)


def _series_to_float(col, label: str, name: str, decimal: str = ".") -> np.ndarray:
    import pandas as pd
    from pandas.api import types as pdt

    if pdt.is_bool_dtype(col.dtype):
        return _not_numeric(label, name, 0, col.iloc[0] if len(col) else "")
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
        return _not_numeric(label, name, i, col.iloc[i])
    return coerced.to_numpy(dtype=np.float64, na_value=np.nan)


def _not_numeric(label: str, name: str, i: int, value) -> np.ndarray:
    text = str(value).strip()
    if len(text) > 30:
        text = text[:27] + "..."
    raise InputError(f"{label}: column '{name}' has a non-numeric value '{text}' at data row {i + 1}.")


# --------------------------------------------------------------------------- MATLAB


def _read_mat(path: Path, label: str) -> Table:
    import scipy.io

    try:
        data = scipy.io.loadmat(path, simplify_cells=True)
    except NotImplementedError as exc:  # v7.3 = HDF5
        raise InputError(
            f"{label} is a MATLAB v7.3 (HDF5) file, which is not supported: save it with "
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
        raise InputError(f"{label} contains no numeric vectors (variables: {list_names(top)}).")

    def get(name: str) -> np.ndarray:
        return _mat_to_float(cols[name], label, name)

    return Table(label, list(cols), get)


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


def _mat_to_float(val, label: str, name: str) -> np.ndarray:
    arr = np.asarray(val)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim > 1 and sum(d > 1 for d in arr.shape) <= 1:
        arr = arr.reshape(-1)
    if arr.ndim != 1:
        raise InputError(f"{label}: column '{name}' is a {arr.shape} array, not a vector.")
    if arr.dtype.kind == "c":
        bad = np.nonzero(arr.imag != 0)[0]
        if bad.size:
            raise InputError(f"{label}: column '{name}' has a complex value at data row {int(bad[0]) + 1}.")
        arr = arr.real
    if arr.dtype.kind not in "biuf":
        raise InputError(f"{label}: column '{name}' is not numeric.")
    return arr.astype(np.float64)
