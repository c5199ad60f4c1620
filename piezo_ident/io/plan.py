"""PLAN_DIR: the experiment plan on disk (docs/file-formats.md, the experiment plan) and the recordings made from it.

``piezo-ident excite -o PLAN_DIR`` writes one file per experiment (CSV with columns ``t`` and ``u_<axis>`` for
every axis of the plan, ``u_y``, ``u_z`` for the paper's device, plain or gzip-compressed ``.csv.gz``, or MATLAB
``.mat`` with those vectors) and ``PLAN_DIR/plan.json``::

    {"schema": "piezo-ident/plan", "version": 1, "sample_time": 0.0002,
     "voltage_limits": {"y": [-10.0, 10.0], "z": [-10.0, 10.0]},
     "experiments": [{"file": "steps_y.csv", "purpose": "...", "duration_s": 4.1, "n_samples": 20500,
                      "fits": ["axes.y.dynamics", "axes.z.coupling.y.dynamics"], "validates": [],
                      "inputs_sha256": "...", ...}]}

The user plays each file and writes the measured outputs ``<axis>`` (µm; ``y`` and ``z``) into it (same
rows, other columns kept).  :func:`load_experiment` then checks a recorded file against the plan: the inputs are the
planned ones (their checksum over the values rounded to the printed precision, 1 µV), the length is the
planned one (a cut or resampled file is refused), the time column gives the plan's sample time, and the
output columns are there.  Writes go to a staging directory that is renamed into place: a failed
``excite`` leaves nothing behind.
"""

from __future__ import annotations

import hashlib
import io
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from piezo_ident import __version__
from piezo_ident.errors import InputError
from piezo_ident.io.axes import DEFAULT_AXES
from piezo_ident.io.files import gzip_bytes, staged_directory
from piezo_ident.io.schema import PLAN_SCHEMA_FILE, check_document, load_schema
from piezo_ident.io.modelfile import (operating_voltage, read_json, write_bytes_atomic,
                                      write_json_atomic)

PLAN_SCHEMA = "piezo-ident/plan"
PLAN_VERSION = 1
PLAN_FILE = "plan.json"
AXES = DEFAULT_AXES
FORMATS = ("csv", "csv.gz", "mat")
#: the inputs are designed on, printed at and checked against this grid (CSV ``%.6f``)
INPUT_RESOLUTION_V = 1e-6
_STEPS_PER_V = 1_000_000
INPUT_FORMAT = "%.6f"
#: time column: 12 significant digits keep a 1 µs step uniform to 0.1 % for 100 s
TIME_FORMAT = "%.12g"
#: measured outputs written by :func:`write_outputs` (10 pm: far below any sensor's resolution)
OUTPUT_FORMAT = "%.5f"


@dataclass(frozen=True)
class PlanExperiment:
    """One file of the plan.

    Attributes
    ----------
    file : str
        File name inside PLAN_DIR (``steps_y.csv``).
    kind : {'hysteresis', 'hysteresis_check', 'steps', 'broadband'}
    axis : str
        The input driven; every other input rests at its operating voltage throughout.
    purpose : str
        One sentence: what the file is for.
    fits, validates : tuple of str
        The MODEL.json sections fitted from it (``axes.z.coupling.y.dynamics``), and the sections it is
        held-out validation for.
    n_samples : int
    duration_s : float
        ``n_samples`` times the plan's sample time.
    inputs : dict or None
        ``{axis: U}`` in V for every input of the plan (``{'y': U_y, 'z': U_z}``), shape (n_samples,), on the
        1 µV grid; None for a plan read from disk.
    inputs_sha256 : str
        :func:`inputs_checksum` of ``inputs``.
    details : dict
        What the design chose (turning points, step levels, band, ...), for the record.
    """

    file: str
    kind: str
    axis: str
    purpose: str
    fits: tuple
    validates: tuple
    n_samples: int
    duration_s: float
    inputs: dict | None = field(default=None, repr=False)
    inputs_sha256: str = ""
    details: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"file": self.file, "purpose": self.purpose, "kind": self.kind, "axis": self.axis,
                "duration_s": float(self.duration_s), "n_samples": int(self.n_samples),
                "fits": list(self.fits), "validates": list(self.validates),
                "inputs_sha256": self.inputs_sha256, "details": self.details}


@dataclass(frozen=True)
class Plan:
    """The experiment plan: what to play on the rig, at which sample time, within which limits.

    Attributes
    ----------
    sample_time_s : float
    voltage_limits_v : dict
        ``{axis: (low, high)}`` in V, every input in the plan's files (:attr:`inputs`), in their order.
    operating_voltage_v : dict
        ``{axis: V}``: where each input rests before, between and after the experiments
        (:func:`piezo_ident.io.modelfile.operating_voltage`).
    axes : tuple of str
        The inputs the plan drives (every input of a plan designed today; a plan written before axes were
        named by the user may drive fewer than its files hold).
    duration : str
        ``'short'``, ``'default'``, ``'long'`` or ``'x<scale>'``.
    scale : float
        Duration scale of the design (1 for the default plan).
    experiments : tuple of PlanExperiment
    design : dict
        The settings the design used, for the record.
    """

    sample_time_s: float
    voltage_limits_v: dict
    operating_voltage_v: dict
    axes: tuple
    duration: str
    scale: float
    experiments: tuple
    design: dict = field(default_factory=dict)

    @property
    def inputs(self) -> tuple:
        """Every input (and output) axis of the plan's files, in their order: ``u_<axis>`` in, ``<axis>`` out."""
        return tuple(self.voltage_limits_v)

    @property
    def total_duration_s(self) -> float:
        """Rig time of the whole plan in s (the files' durations, back to back)."""
        return float(sum(e.duration_s for e in self.experiments))

    def experiment(self, file: str) -> PlanExperiment:
        for e in self.experiments:
            if e.file == file:
                return e
        raise InputError(f"the plan has no experiment file {file!r} "
                         f"(it lists {', '.join(e.file for e in self.experiments)})")

    def to_dict(self) -> dict:
        """The ``plan.json`` document (docs/file-formats.md, the experiment plan, plus durations, fits and checksums)."""
        return {
            "schema": PLAN_SCHEMA, "version": PLAN_VERSION, "producer": f"piezo-ident {__version__}",
            "sample_time": float(self.sample_time_s),
            "voltage_limits": {ax: [float(v) for v in lim] for ax, lim in self.voltage_limits_v.items()},
            "operating_voltage": {ax: float(v) for ax, v in self.operating_voltage_v.items()},
            "axes": list(self.axes), "duration": self.duration, "scale": float(self.scale),
            "total_duration_s": round(self.total_duration_s, 9),
            "units": {"t": "s", **{f"u_{ax}": "V" for ax in self.inputs}, **{ax: "um" for ax in self.inputs}},
            "instructions": ("Play each file on the rig from its first sample, with the device at rest at its "
                             f"operating voltage before it; write the measured {_outputs_phrase(self.inputs)} "
                             "(in µm) into the same file (same rows, same name, other columns kept); then run "
                             "piezo-ident fit-all on this folder."),
            "input_resolution_v": INPUT_RESOLUTION_V,
            "design": self.design,
            "experiments": [e.to_dict() for e in self.experiments],
        }


# --------------------------------------------------------------------------- checksum

def quantize_inputs(u_v) -> np.ndarray:
    """Input samples on the 1 µV grid the plan is printed and checked at.

    Whole µV divided by 10^6 (a correctly rounded division): the same doubles as the printed ``%.6f`` text reads
    back as, so a plan read from its files equals the designed one exactly.
    """
    return np.round(np.asarray(u_v, dtype=float) * _STEPS_PER_V) / _STEPS_PER_V


def _outputs_phrase(axes) -> str:
    """``'outputs as columns y and z'``, ``'output as column x'``."""
    return f"output as column {_joined(axes)}" if len(axes) == 1 else f"outputs as columns {_joined(axes)}"


def inputs_checksum(*inputs) -> str:
    """SHA-256 (hex) of the input columns as whole µV (int64, little-endian), in the plan's order (u_y then u_z).

    Equal for any two files whose inputs agree to the printed precision, however they were printed.
    """
    h = hashlib.sha256()
    for u in inputs:
        q = np.round(np.asarray(u, dtype=float) * _STEPS_PER_V).astype("<i8")
        h.update(q.tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------- writing

def _csv_bytes(columns: dict[str, np.ndarray]) -> bytes:
    """``t,u_y,u_z`` (every input) as text: the time to 12 digits, the inputs to the µV they are designed on."""
    buf = io.StringIO()
    buf.write(",".join(columns) + "\n")
    # + 0.0 turns -0.0 into 0.0: "-0.000000" would read as an accident
    np.savetxt(buf, np.column_stack(list(columns.values())) + 0.0, delimiter=",",
               fmt=[TIME_FORMAT] + [INPUT_FORMAT] * (len(columns) - 1))
    return buf.getvalue().encode("ascii")


def _mat_bytes(columns: dict[str, np.ndarray], compress: bool = True) -> bytes:
    from scipy.io import savemat

    buf = io.BytesIO()
    savemat(buf, {k: np.asarray(v, dtype=float).reshape(-1, 1) for k, v in columns.items()}, do_compression=compress)
    return buf.getvalue()


def experiment_columns(plan: Plan, exp: PlanExperiment) -> dict[str, np.ndarray]:
    """``{'t', 'u_y', 'u_z'}`` (``u_<axis>`` of every input) of one planned file (time from 0 in steps of the
    sample time)."""
    if exp.inputs is None:
        raise InputError(f"the plan read from disk has no signals for {exp.file}; design it again")
    t = np.arange(exp.n_samples) * plan.sample_time_s
    return {"t": t, **{f"u_{ax}": exp.inputs[ax] for ax in plan.inputs}}


def check_plan_dir(plan_dir: str | os.PathLike) -> Path:
    """Refuse a PLAN_DIR that is a file or a directory with something in it."""
    d = Path(plan_dir)
    if d.exists() and not d.is_dir():
        raise InputError(f"cannot write the plan into {d}: it is a file, not a directory")
    if d.is_dir() and any(d.iterdir()):
        raise InputError(f"cannot write the plan into {d}: the directory is not empty (give a new or empty one, "
                         f"so that no earlier recording is overwritten)")
    parent = d.parent if str(d.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"cannot write the plan into {d}: {parent} does not exist")
    return d


def write_plan(plan: Plan, plan_dir: str | os.PathLike, fmt: str = "csv", *, compress: bool = True) -> list[Path]:
    """Write the plan's files and ``plan.json`` into a new (or empty) directory, all or nothing.

    Parameters
    ----------
    plan : Plan
        A designed plan (with its signals).
    plan_dir : path-like
        Created; an existing directory must be empty.
    fmt : {'csv', 'csv.gz', 'mat'}
    compress : bool
        ``.mat`` files zlib-compressed inside (MATLAB's compression, about a quarter of the size); False: written
        uncompressed, about twice as fast, for files that are rewritten at once (``simulate-plan`` after
        ``excite`` in the demo, which compresses them then).

    Returns
    -------
    list of Path
        The files written, ``plan.json`` last.

    Raises
    ------
    InputError
        An unknown format, a PLAN_DIR that is a file or not empty, or a directory that cannot be written
        (nothing is left behind then).
    """
    if fmt not in FORMATS:
        raise InputError(f"the plan format must be one of {', '.join(FORMATS)}, not {fmt!r}")
    target = check_plan_dir(plan_dir)
    wrong = [e.file for e in plan.experiments if not e.file.endswith(f".{fmt}")]
    if wrong:
        raise InputError(f"the plan's file {wrong[0]} does not end in .{fmt}, the format asked for")
    # an empty PLAN_DIR (checked above) or a new one: the files appear together or not at all
    with staged_directory(target) as staging:
        for exp in plan.experiments:
            cols = experiment_columns(plan, exp)
            data = _mat_bytes(cols, compress) if fmt == "mat" else _csv_bytes(cols)
            if fmt == "csv.gz":
                data = gzip_bytes(data)
            write_bytes_atomic(staging / exp.file, data)
        doc = plan.to_dict()
        doc["format"] = fmt
        write_json_atomic(staging / PLAN_FILE, doc)
    return [target / e.file for e in plan.experiments] + [target / PLAN_FILE]


# --------------------------------------------------------------------------- reading

def plan_schema() -> dict:
    """The JSON Schema (draft 2020-12) of ``plan.json`` shipped with the package."""
    return load_schema(PLAN_SCHEMA_FILE)


def _check_schema(doc: dict, source: str) -> None:
    check_document(doc, PLAN_SCHEMA_FILE, source, "plan", error=InputError)


def read_plan(plan_dir: str | os.PathLike) -> Plan:
    """Read ``PLAN_DIR/plan.json``, checked against the plan schema.

    Returns
    -------
    Plan
        Without signals (``inputs`` is None): the files hold them.

    Raises
    ------
    InputError
        No plan.json, not JSON, not a piezo-ident plan of a known version, not matching the schema,
        or listing a file twice.
    """
    d = Path(plan_dir)
    if not d.is_dir():
        raise InputError(f"the plan directory {d} does not exist" if not d.exists()
                         else f"{d} is a file, not a plan directory")
    path = d / PLAN_FILE
    if not path.exists():
        raise InputError(f"{d} has no {PLAN_FILE}: it is not an experiment plan (write one with "
                         f"piezo-ident excite -o DIR, record its files, then give that DIR)")
    doc = read_json(path, "plan file")
    if doc.get("schema") != PLAN_SCHEMA:
        raise InputError(f"{path} is not a piezo-ident plan (schema {doc.get('schema')!r})")
    if doc.get("version") != PLAN_VERSION:
        raise InputError(f"{path} has plan format version {doc.get('version')!r}; this piezo-ident reads "
                         f"version {PLAN_VERSION}")
    _check_schema(doc, str(path))
    files = [e["file"] for e in doc["experiments"]]
    twice = sorted({f for f in files if files.count(f) > 1})
    if twice:
        raise InputError(f"{path} lists the file {twice[0]} twice")
    ts = float(doc["sample_time"])
    limits = {ax: (float(v[0]), float(v[1])) for ax, v in doc["voltage_limits"].items()}
    for ax, (lo, hi) in limits.items():
        if not lo < hi:
            raise InputError(f"{path}: the voltage limits of axis {ax} must be [low, high] with low < high")
    op = {ax: float(doc.get("operating_voltage", {}).get(ax, operating_voltage(limits[ax]))) for ax in limits}
    exps = tuple(PlanExperiment(
        file=e["file"], kind=e.get("kind", ""), axis=e.get("axis", ""), purpose=e["purpose"],
        fits=tuple(e.get("fits", ())), validates=tuple(e.get("validates", ())),
        n_samples=int(e["n_samples"]), duration_s=float(e.get("duration_s", e["n_samples"] * ts)),
        inputs=None, inputs_sha256=e["inputs_sha256"], details=e.get("details", {})) for e in doc["experiments"])
    axes = tuple(doc.get("axes", sorted({e.axis for e in exps})))
    named = [a for e in exps for sec in e.fits + e.validates for a in sec.split(".")[1::2][:2]]
    strays = [a for a in axes + tuple(e.axis for e in exps if e.axis) + tuple(named) if a not in limits]
    if strays:
        raise InputError(f"{path} names the axis {strays[0]} but gives no voltage limits for it "
                         f"(voltage_limits has {', '.join(limits)})")
    return Plan(sample_time_s=ts, voltage_limits_v=limits, operating_voltage_v=op,
                axes=axes, duration=str(doc.get("duration", "")),
                scale=float(doc.get("scale", 1.0)), experiments=exps, design=doc.get("design", {}))


def load_experiment(plan_dir: str | os.PathLike, plan: Plan, exp: PlanExperiment, *, require_outputs: bool = True):
    """Read one file of the plan and check it against the plan.

    Parameters
    ----------
    plan_dir : path-like
    plan : Plan
        From :func:`read_plan`.
    exp : PlanExperiment
        One of ``plan.experiments``.
    require_outputs : bool
        Also require the measured columns ``<axis>`` of every input (``y`` and ``z``; µm, a unit in the
        header is converted).

    Returns
    -------
    piezo_ident.io.recording.Recording
        With signals ``u_<axis>`` (``u_y``, ``u_z``) and the outputs ``<axis>`` (``y``, ``z``) in µm.

    Raises
    ------
    InputError
        One sentence naming the file: missing or unreadable, a column missing, fewer or more rows than
        planned (cut or resampled), a sample time that disagrees with the plan's, or inputs that are not the
        planned ones (rounded to 1 µV).
    """
    from piezo_ident.io.recording import JITTER_TOLERANCE, read_recording

    path = Path(plan_dir) / exp.file
    if not path.exists():
        raise InputError(f"the plan's file {path} is missing")
    outputs = list(plan.inputs) if require_outputs else []
    in_cols = [f"u_{ax}" for ax in plan.inputs]
    try:
        rec = read_recording(path, columns=in_cols, output_columns=outputs)
    except InputError as exc:
        if any(f"has no column '{c}'" in str(exc) for c in outputs):
            # the plan's file as excite wrote it: inputs only
            raise InputError(f"{str(exc).rstrip('.')}: the file holds the plan's inputs but no measurement yet; "
                             f"record it on the rig (or play the plan on a simulated device with simulate-plan), "
                             f"adding the measured {_joined(plan.inputs)}, before fitting it") from None
        raise
    if rec.n_samples != exp.n_samples:
        raise InputError(f"{path} has {rec.n_samples} rows but the plan wrote {exp.n_samples}: a file that was cut, "
                         f"extended or resampled cannot be matched to its inputs; record it again from the plan's file")
    ts = plan.sample_time_s
    if abs(rec.sample_time_s - ts) > JITTER_TOLERANCE * ts:
        raise InputError(f"{path}: its time column gives a sample time of {rec.sample_time_s:.6g} s but the plan's "
                         f"is {ts:.6g} s; record at the plan's sample time (or make a plan for yours with "
                         f"excite --sample-time)")
    if inputs_checksum(*(rec[c] for c in in_cols)) != exp.inputs_sha256:
        where = _first_difference(plan, exp, rec)
        names = ", ".join(in_cols)
        raise InputError(f"{path}: the input{'s' if len(in_cols) > 1 else ''} {names} "
                         f"{'are' if len(in_cols) > 1 else 'is'} not the "
                         f"one{'s' if len(in_cols) > 1 else ''} the plan wrote{where}; keep the columns "
                         f"t, {names} of the plan's file as they are and add the measured {_joined(plan.inputs)}")
    return rec


def _joined(axes) -> str:
    """``'y and z'``, ``'x'``, ``'x, y and z'``."""
    names = list(axes)
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def _first_difference(plan: Plan, exp: PlanExperiment, rec) -> str:
    """`` (first at data row k, u_y ...)`` when the planned signals are at hand, else ``''``."""
    if exp.inputs is None:
        return " (their checksum over the values rounded to 1 µV differs)"
    for ax in plan.inputs:
        bad = np.flatnonzero(np.abs(quantize_inputs(rec[f"u_{ax}"]) - exp.inputs[ax]) > 0.5 * INPUT_RESOLUTION_V)
        if bad.size:
            k = int(bad[0])
            return (f" (first at data row {k + 1}: u_{ax} is {rec[f'u_{ax}'][k]:.6f} V, "
                    f"planned {exp.inputs[ax][k]:.6f} V)")
    return ""


def load_recordings(plan_dir: str | os.PathLike, plan: Plan | None = None) -> dict:
    """Every file of the plan, checked (:func:`load_experiment`): ``{file: Recording}``."""
    plan = read_plan(plan_dir) if plan is None else plan
    return {e.file: load_experiment(plan_dir, plan, e) for e in plan.experiments}


def write_outputs(path: str | os.PathLike, outputs: dict[str, np.ndarray], *, compress: bool = True) -> None:
    """Put measured output columns (µm) into a plan file, keeping its rows and every other column, atomically.

    Parameters
    ----------
    path : path-like
        A ``.csv``, ``.csv.gz`` or ``.mat`` file of a plan.
    outputs : dict
        ``{axis: ...}`` (``{'y': ..., 'z': ...}``), each of the file's length; existing columns of those names
        are replaced.
    compress : bool
        A ``.mat`` file written zlib-compressed inside (as :func:`write_plan`); False: about four times the
        size, written and read faster.
    """
    path = Path(path)
    if path.suffix == ".mat":
        from scipy.io import loadmat, savemat

        data = {k: v for k, v in loadmat(path).items() if not k.startswith("__")}
        data.update({k: np.asarray(v, dtype=float).reshape(-1, 1) for k, v in outputs.items()})
        buf = io.BytesIO()
        savemat(buf, data, do_compression=compress)
        write_bytes_atomic(path, buf.getvalue())
        return
    import pandas as pd

    frame = pd.read_csv(path, dtype=str, keep_default_na=False)
    for name, values in outputs.items():
        values = np.asarray(values, dtype=float)
        if values.shape != (len(frame),):
            raise InputError(f"{path} has {len(frame)} rows but {values.size} values of {name} were given")
        frame[name] = [OUTPUT_FORMAT % v for v in values]
    data = frame.to_csv(index=False, lineterminator="\n").encode("utf-8")
    write_bytes_atomic(path, gzip_bytes(data) if path.name.lower().endswith(".gz") else data)
