"""MODEL.json: one file per device, every axis and every part, merged atomically.

Layout (docs/file-formats.md, MODEL.json names the per-axis keys users rely on)::

    {"schema": "piezo-ident/model", "version": 1, "producer": "piezo-ident 0.1.0",
     "axes": {"y": {"hysteresis": {...}, "dynamics": {...},
                    "coupling": {"z": {"hysteresis": {...}, "dynamics": {...}}},
                    "sensor": {"noise_std_um": ..., "quantum_um": ...}},
              "z": {...}}}

``axes.<out>.coupling.<in>`` is the cross path from input axis ``<in>`` to
the output of axis ``<out>`` (paper eq. 6, ``c_y`` and ``c_z``).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from piezo_ident import __version__
from piezo_ident.errors import ModelError
from piezo_ident.io.files import read_json, to_json_types, write_json_atomic
from piezo_ident.io.schema import MODEL_SCHEMA_FILE, check_document

# The writer and the JSON helpers live in io.files; their old names here are the same objects, for code
# written against them (new code imports piezo_ident.io.files).
from piezo_ident.io.files import mode_from_umask, write_bytes_atomic  # noqa: E402,F401  isort:skip
from piezo_ident.io.files import to_json_types as _clean  # noqa: E402,F401  isort:skip

MODEL_SCHEMA = "piezo-ident/model"
MODEL_VERSION = 1
AXES = ("y", "z")


def new_model() -> dict:
    """An empty model document."""
    return {"schema": MODEL_SCHEMA, "version": MODEL_VERSION, "producer": f"piezo-ident {__version__}", "axes": {}}


def check_model(data: dict, source: str = "model") -> dict:
    """Check a model document against the shipped schema (``piezo_ident/data/model.schema.json``) and return it.

    Every reader walks ``axes.<axis>(.coupling.<in>).<part>`` with dict methods and reads the
    documented keys (docs/file-formats.md) as numbers and lists: the schema guarantees those shapes, once, here.

    Raises
    ------
    ModelError
        When it is not a piezo-ident model, has another format version, or does not match the
        schema (the message names ``source`` and the place in the document).
    """
    if not isinstance(data, dict):
        raise ModelError(f"{source} does not hold a JSON object")
    if data.get("schema") != MODEL_SCHEMA:
        raise ModelError(f"{source} is not a piezo-ident model file (schema {data.get('schema')!r})")
    if data.get("version") != MODEL_VERSION or isinstance(data.get("version"), bool):
        raise ModelError(f"{source} has model format version {data.get('version')!r}; "
                         f"this piezo-ident reads version {MODEL_VERSION}")
    check_document(data, MODEL_SCHEMA_FILE, source, "model")
    data.setdefault("axes", {})
    return data


def voltage_limits(axis_section: dict, axis: str, default: tuple[float, float] = (-10.0, 10.0)) -> tuple[float, float]:
    """``voltage_limits`` of one axis of a model document as ``(low, high)`` in V, or ``default`` when absent.

    Raises
    ------
    ModelError
        When the entry is not two finite numbers with low < high.
    """
    limits = axis_section.get("voltage_limits")
    if limits is None:
        return default
    try:
        lo, hi = (float(v) for v in limits)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError
    except (TypeError, ValueError):
        raise ModelError(f"axis {axis}: voltage_limits must be [low, high] in V with low < high") from None
    return lo, hi


def operating_voltage(limits: tuple[float, float]) -> float:
    """The voltage an axis rests at between experiments and where its controller starts, in V.

    0 V when it lies in the middle half of the amplifier range (a bipolar amplifier such as the
    paper's ±10 V), else the middle of the range (a unipolar 0–100 V stack: at 0 V it could not
    move down, e.g. to hold its position against the other axis's coupling).

    Parameters
    ----------
    limits : (float, float)
        ``(low, high)`` amplifier limits in V.

    Returns
    -------
    float
    """
    lo, hi = (float(v) for v in limits)
    quarter = 0.25 * (hi - lo)
    return 0.0 if lo + quarter <= 0.0 <= hi - quarter else 0.5 * (lo + hi)


# where a section states the sample time of the recording it was fitted from, in the order the loop's
# default sample time is looked for (a plant's truth file has a sensor section; fits write their own)
SAMPLE_TIME_PARTS = ("sensor", "dynamics", "hysteresis")


def section_sample_time(section: dict, where: str = "the model's section") -> float | None:
    """The sample time one model section states (its ``sample_time`` key) in s, or None when absent.

    Raises
    ------
    ModelError
        When the key is there but not a positive finite number.
    """
    if not isinstance(section, dict) or section.get("sample_time") is None:
        return None
    value = section["sample_time"]
    try:
        if isinstance(value, bool):
            raise TypeError
        ts = float(value)
    except (TypeError, ValueError):
        raise ModelError(f"{where}: sample_time must be a number of seconds, not {value!r}") from None
    if not (math.isfinite(ts) and ts > 0):
        raise ModelError(f"{where}: sample_time must be positive, not {value!r}")
    return ts


def axis_sample_time(axis_section: dict, axis: str) -> float | None:
    """The sample time of one axis: the first section of :data:`SAMPLE_TIME_PARTS` that states one."""
    for part in SAMPLE_TIME_PARTS:
        ts = section_sample_time(axis_section.get(part), f"axes.{axis}.{part}")
        if ts is not None:
            return ts
    return None


def model_sample_time(model: dict, axes=None) -> float | None:
    """The one sample time of a model document: the default sample time of its controller and plant.

    Each axis (of ``axes``; default every axis of the model) gives :func:`axis_sample_time`; the axes must agree.  Sections fitted from recordings at
    other rates keep their own sample time, which converts their delays (:func:`hysteresis_delay_s`).

    Returns
    -------
    float or None
        In s; None when no section states one.

    Raises
    ------
    ModelError
        When two axes state different sample times.
    """
    known = {}
    for ax in (tuple(model.get("axes", {})) if axes is None else axes):
        sec = model.get("axes", {}).get(ax)
        ts = axis_sample_time(sec, ax) if isinstance(sec, dict) else None
        if ts is not None:
            known[ax] = ts
    if not known:
        return None
    values = sorted(set(known.values()))
    if values[-1] / values[0] - 1.0 > 1e-9:
        raise ModelError("the axes of the model were fitted at different sample times ("
                         + ", ".join(f"{a}: {t:g} s" for a, t in known.items()) + "); give one with --sample-time")
    return values[0]


def hysteresis_delay_s(section: dict, default_sample_time_s: float | None, where: str = "the hysteresis") -> float:
    """The delay of a hysteresis section in s: ``delay_samples`` counted at the section's own sample time.

    ``delay_samples`` counts samples of the recording the hysteresis was fitted from, which need not be the
    rate of the steps or of the loop; ``default_sample_time_s`` serves a section that states no sample time.
    """
    n = section.get("delay_samples", 0) or 0
    if not n:
        return 0.0
    ts = section_sample_time(section, where) or default_sample_time_s
    if ts is None:
        raise ModelError(f"{where} has a delay of {n} samples but no sample time to count them in")
    return float(n) * ts


def delay_in_samples(delay_s: float, sample_time_s: float) -> tuple[int, float]:
    """A delay in s as whole samples of ``sample_time_s``: ``(rounded, exact)``."""
    exact = float(delay_s) / float(sample_time_s)
    return int(round(exact)), exact


def load_model(path: str | os.PathLike) -> dict:
    """Load and check a MODEL.json."""
    return check_model(read_json(path, "model file"), str(path))


def path_section(model: dict, axis: str, coupling_from: str | None = None) -> dict:
    """The object holding one path's parts: ``axes.<axis>``, or ``axes.<axis>.coupling.<coupling_from>``
    for a cross path; ``{}`` when the model has none."""
    ax = model.get("axes", {}).get(axis, {})
    return ax.get("coupling", {}).get(coupling_from, {}) if coupling_from else ax


def get_section(model: dict, axis: str, part: str, source: str = "the model",
                coupling_from: str | None = None) -> dict:
    """``axes.<axis>.<part>`` (of the coupling path from ``coupling_from`` when given), or a clear
    :class:`ModelError` when it is absent."""
    holder = path_section(model, axis, coupling_from)
    sec = holder.get(part)
    if not isinstance(sec, dict):
        where = f"the coupling path from {coupling_from} to {axis}" if coupling_from else f"axis {axis}"
        raise ModelError(f"{source} has no {part} for {where}; {next_fit(holder, part)}")
    return sec


def next_fit(path: dict, missing: str = "hysteresis") -> str:
    """What to fit next for a path without ``missing``, as a clause (``"run fit-hysteresis ... first"``).

    A dynamics section fitted from a frequency response alone (``static_gain`` K and D(s), no hysteresis) is
    completed by the hysteresis fit of a sine recording, which uses that D(s).
    """
    if missing == "hysteresis":
        has_dyn = isinstance(path.get("dynamics"), dict)
        return ("run fit-hysteresis on a sine recording of it first" + (" (it uses the dynamics already in the "
                "model)" if has_dyn else ""))
    if missing == "dynamics":
        return "run fit-dynamics on a step, broadband or frequency-response recording of it first"
    return "run fit-hysteresis first"


def source_name(path) -> str:
    """How MODEL.json names a file a section was made from: its name alone.

    Never the absolute path of the machine that made it, nor a temporary staging folder (the demo
    writes its model into one and moves it into place); the recordings beside a model are found by
    their names.
    """
    return Path(str(path)).name


def name_sources(section):
    """``section`` with every ``source`` and ``dynamics_source`` value (a path, or a list of them) reduced
    to the file name (:func:`source_name`), in nested dicts and lists too; returns the same object."""
    if isinstance(section, dict):
        for key, value in section.items():
            if key in ("source", "dynamics_source") and isinstance(value, (str, os.PathLike)):
                section[key] = source_name(value)
            elif key in ("source", "dynamics_source") and isinstance(value, list):
                section[key] = [source_name(v) if isinstance(v, (str, os.PathLike)) else v for v in value]
            else:
                name_sources(value)
    elif isinstance(section, list):
        for item in section:
            name_sources(item)
    return section


def update_model(path: str | os.PathLike, axis: str, part: str, section: dict,
                 coupling_from: str | None = None, axis_fields: dict | None = None) -> dict:
    """Replace one section of MODEL.json (creating the file if needed), keep the rest, atomically.

    Parameters
    ----------
    path : path-like
        The model file.
    axis : str
        The output axis.
    part : str
        ``'hysteresis'``, ``'dynamics'``, ``'sensor'`` ... (or, with ``coupling_from``,
        the part of the coupling path).
    section : dict
        The new content.
    coupling_from : str, optional
        Store under ``axes.<axis>.coupling.<coupling_from>.<part>`` instead.
    axis_fields : dict, optional
        Keys set on ``axes.<axis>`` itself in the same write (e.g. ``voltage_limits``).

    Returns
    -------
    dict
        The whole document as written.
    """
    path = Path(path)
    model = load_model(path) if path.exists() else new_model()
    model["producer"] = f"piezo-ident {__version__}"
    ax = model["axes"].setdefault(axis, {})
    if coupling_from is None:
        ax[part] = section
    else:
        ax.setdefault("coupling", {}).setdefault(coupling_from, {})[part] = section
    ax.update(axis_fields or {})
    check_model(to_json_types(model), str(path))  # never write a file that would be refused on reading
    write_json_atomic(path, model)
    return model
