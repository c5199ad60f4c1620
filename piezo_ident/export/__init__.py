"""Export a controller for the real-time target: C99, MATLAB/Simulink, normalised JSON.

:func:`export_controller` is the one entry point (the ``export`` command calls
it).  Every writer renders its files into memory first; the files are then
written together by :func:`piezo_ident.io.files.write_files_atomic` (a staging
directory renamed into place), so a failed export leaves no partial file behind.

Writers
-------
``json``
    The controller file (docs/realtime-loop.md), schema-checked, with sorted keys
    and two-space indentation: :func:`normalised_json`.  Its SHA-256 names the
    controller in the headers of the other formats.
``c``
    ``piezo_controller.h`` and ``piezo_controller.c``: the loop of every
    axis in self-contained C99 (:mod:`piezo_ident.export.c`).
``matlab``
    A ``.m`` script with the compensator parameters and the ``tf`` objects of
    Q and Ĝ for Simulink users (:mod:`piezo_ident.export.matlab`).
"""

from __future__ import annotations

import hashlib
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from piezo_ident.errors import InputError, PiezoIdentWarning
from piezo_ident.io.files import json_text, to_json_types, write_files_atomic

FORMATS = ("json", "c", "matlab")
FLOAT_TYPES = ("double", "float")

# Default file names when PATH is an existing directory (json, matlab) or inside the C directory.
DEFAULT_NAMES = {"json": "controller.json", "matlab": "piezo_controller.m"}
C_FILES = ("piezo_controller.h", "piezo_controller.c")


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_controller` wrote.

    Attributes
    ----------
    files : list of pathlib.Path
        The files written, in a stable order.
    format : str
        ``'json'``, ``'c'`` or ``'matlab'``.
    float_type : str
        Arithmetic of the C code (``'double'`` or ``'float'``); ``'double'`` for the other formats.
    controller_sha256 : str
        SHA-256 (hex) of the normalised controller JSON, as written in the file headers.
    """

    files: list[Path] = field(default_factory=list)
    format: str = "json"
    float_type: str = "double"
    controller_sha256: str = ""

    def to_dict(self) -> dict:
        """A JSON-ready summary (the ``--json`` output of the command)."""
        return {"format": self.format, "float_type": self.float_type,
                "controller_sha256": self.controller_sha256, "files": [str(f) for f in self.files]}


def controller_document(controller) -> dict:
    """The document of a controller, schema-checked.

    Parameters
    ----------
    controller : piezo_ident.control.controller.Controller or mapping
        A controller object, or a CONTROLLER.json document (checked against
        the schema by ``Controller.from_dict``).

    Returns
    -------
    dict
        ``Controller.to_dict()``: plain JSON types.

    Raises
    ------
    ModelError
        When the document does not follow docs/realtime-loop.md.
    """
    from piezo_ident.control.controller import Controller

    if isinstance(controller, Mapping):
        controller = Controller.from_dict(dict(controller))
    elif not isinstance(controller, Controller):
        raise InputError(f"cannot export a {type(controller).__name__}: give a Controller or a CONTROLLER.json document")
    return to_json_types(controller.to_dict())


def normalised_json(doc: dict) -> str:
    """The normalised text of a controller document: sorted keys, indent 2, no NaN, final newline.

    Floats are written as Python's shortest round-trip representation, so
    ``json.loads`` gives back the same doubles bit for bit.
    """
    return json_text(doc, sort_keys=True)


def controller_sha256(doc: dict) -> str:
    """SHA-256 (hex) of :func:`normalised_json` of ``doc``: ``sha256sum`` of the ``--format json`` output."""
    return hashlib.sha256(normalised_json(doc).encode("utf-8")).hexdigest()


def export_controller(controller, fmt: str, out_path, *, float_type: str = "double",
                      source=None) -> ExportResult:
    """Write a controller as C99, a MATLAB script, or normalised JSON.

    Parameters
    ----------
    controller : piezo_ident.control.controller.Controller or mapping
        The controller (a CONTROLLER.json document is schema-checked first).
    fmt : {'json', 'c', 'matlab'}
        Output format.
    out_path : path-like
        ``c``: a directory (created when missing, with its parents) that
        receives ``piezo_controller.h`` and ``piezo_controller.c``; an existing
        file there is refused.  ``json`` and ``matlab``: the output file, or an
        existing directory that receives ``controller.json`` /
        ``piezo_controller.m``; its parent directory must exist.
    float_type : {'double', 'float'}
        Arithmetic of the C code (``'float'`` for single-precision FPUs);
        only ``fmt='c'`` accepts ``'float'``.
    source : path-like, optional
        The CONTROLLER.json the controller was read from: its name and
        SHA-256 are recorded in the C and MATLAB headers.

    Returns
    -------
    ExportResult
        The files written and the controller hash.

    Raises
    ------
    InputError
        Unknown format or float type, an output path that cannot be used or
        written (nothing is left behind).
    ModelError
        A controller that fails the schema, or (C) whose axis names collide as C names.

    References
    ----------
    docs/realtime-loop.md (the six-line loop); paper section IV (dSPACE at 0.2 ms).
    """
    if fmt not in FORMATS:
        raise InputError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if float_type not in FLOAT_TYPES:
        raise InputError(f"unknown float type {float_type!r}; choose 'double' or 'float'")
    if float_type != "double" and fmt != "c":
        raise InputError(f"the float type applies to the C export only, not to --format {fmt}")
    doc = controller_document(controller)
    text = normalised_json(doc)
    digest = hashlib.sha256(text.encode("utf-8")).hexdigest()
    provenance = _provenance(source)

    out_path = Path(out_path)
    if fmt == "json":
        target = _file_target(out_path, DEFAULT_NAMES["json"])
        files = {target.name: text}
        written = write_files_atomic(files, target.parent, create=False)
    elif fmt == "matlab":
        from .matlab import render_matlab

        target = _file_target(out_path, DEFAULT_NAMES["matlab"])
        if not (target.suffix == ".m" and re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", target.stem)):
            warnings.warn(f"MATLAB can run {target.name} only through run(); a script called by its name needs "
                          "a name of letters, digits and underscores starting with a letter, ending in .m",
                          PiezoIdentWarning, stacklevel=2)
        files = {target.name: render_matlab(doc, sha256=digest, script_name=target.stem, source=provenance)}
        written = write_files_atomic(files, target.parent, create=False)
    else:
        from .c import render_c

        if out_path.exists() and not out_path.is_dir():
            raise InputError(f"the output {out_path} is an existing file; --format c writes a directory of C files")
        files = render_c(doc, sha256=digest, float_type=float_type, source=provenance)
        written = write_files_atomic(files, out_path, create=True)
    return ExportResult(files=written, format=fmt, float_type=float_type, controller_sha256=digest)


def _provenance(source) -> tuple[str, str] | None:
    """(file name, SHA-256 of its bytes) of the source CONTROLLER.json, when known and readable."""
    if source is None:
        return None
    path = Path(source)
    try:
        return path.name, hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _file_target(out_path: Path, default_name: str) -> Path:
    if out_path.is_dir():
        return out_path / default_name
    if not out_path.parent.is_dir():
        why = "is not a directory" if out_path.parent.exists() else "does not exist"
        raise InputError(f"cannot write {out_path}: {out_path.parent} {why}")
    return out_path


__all__ = ["ExportResult", "FORMATS", "controller_document", "controller_sha256", "export_controller",
           "normalised_json"]
