"""Every file the project writes goes through here: one atomic writer and the JSON helpers.

The guarantee ("every write is atomic", docs/file-formats.md): a run that fails at
any point leaves an existing file as it was and no partial or temporary file
behind; a new file gets the permissions ``open()`` would have given it; a
file-system failure (missing or read-only directory, full disk, a directory in
the way) is one :class:`~piezo_ident.errors.InputError` sentence naming the file.

* :func:`atomic_path` is the writer: it hands out a temporary path in the
  target's directory and renames it over the target once the caller has
  written it.  :func:`write_bytes_atomic`, :func:`write_text_atomic` and
  :func:`write_json_atomic` write through it; a figure library writes to the
  path it yields (:func:`piezo_ident.report.common.save_figure`).
* :func:`staged_directory` does the same for a set of files: they are made in a
  staging directory and moved into place together (the export's C files, the
  demo's model, controllers and report); :func:`write_files_atomic` writes
  ``{name: content}`` through it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from piezo_ident.errors import InputError, ModelError

__all__ = ["atomic_path", "check_output_file", "check_output_folder", "gzip_bytes", "json_text", "mode_from_umask", "read_json", "staged_directory",
           "to_json_types", "write_bytes_atomic", "write_files_atomic", "write_json_atomic", "write_text_atomic"]


# --------------------------------------------------------------------------- JSON


def to_json_types(obj: Any) -> Any:
    """``obj`` with numpy scalars and arrays as plain JSON types (tuples as lists, keys as str).

    Raises
    ------
    ModelError
        On a NaN or infinite number (JSON cannot carry it; ``allow_nan=False`` everywhere).
    """
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): to_json_types(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_json_types(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_json_types(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        if not math.isfinite(f):
            raise ModelError("refusing to write a NaN or infinite number to JSON")
        return f
    return obj


def json_text(data: Any, *, sort_keys: bool = False) -> str:
    """The project's JSON text of ``data``: plain types, indent 2, no NaN, ASCII, a final newline.

    Floats are written as Python's shortest round-trip representation, so ``json.loads`` gives the
    same doubles back bit for bit.
    """
    return json.dumps(to_json_types(data), indent=2, allow_nan=False, sort_keys=sort_keys) + "\n"


def read_json(path: str | os.PathLike, what: str = "file") -> dict:
    """Read a JSON object, with one clear sentence when it is missing or malformed.

    Raises
    ------
    InputError
        Missing file, invalid JSON (NaN and Infinity literals included), or not a JSON object.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{what} {path} does not exist")

    def _refuse(constant: str):
        raise InputError(f"{what} {path} contains {constant}, which is not a JSON number")

    try:
        data = json.loads(path.read_text(encoding="utf-8"), parse_constant=_refuse)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{what} {path} is not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(f"{what} {path} does not hold a JSON object")
    return data


# --------------------------------------------------------------------------- one file


def mode_from_umask(mode: int) -> int:
    """``mode`` less the process umask: what ``open()`` would have given a new file (mkstemp gives 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    return mode & ~umask


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed over ``path`` when the block ends without error.

    The temporary file (``.<name>.XXXX.tmp`` in the same directory, so the rename is atomic) is
    synced to disk and given the mode ``open()`` would give before the rename; on any error it is
    removed and ``path`` is left as it was.

    Raises
    ------
    InputError
        When the directory does not exist or is not a directory, or the file cannot be written
        there (permissions, a full disk, a directory of that name): also for an OSError raised
        inside the block.
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        why = "is not a directory" if directory.exists() else "does not exist"
        raise InputError(f"cannot write {path}: {directory} {why}")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
        os.close(fd)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from exc
    try:
        yield Path(tmp)
        _sync(tmp)
        os.chmod(tmp, mode_from_umask(0o666))
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            # read-only or full disk, or a directory in the way: one sentence, the old file intact
            raise InputError(f"cannot write {path}: {exc.strerror or exc}") from exc
        raise


# --------------------------------------------------------------------------- before the work


def _probe(directory: Path, target: Path, what: str) -> None:
    """Make and remove a temporary file in ``directory``: the one test of writing there that holds for every cause
    (permissions, a read-only file system, a full disk's inodes) and every user (``os.access`` says yes to root)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".piezo-ident-probe.", suffix=".tmp", dir=directory)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise InputError(f"cannot write {what} {target}: {exc.strerror or exc} in {directory}") from None


def check_output_file(path: str | os.PathLike, what: str = "the output file") -> None:
    """Refuse, before any work, a file location that :func:`atomic_path` could not write.

    Its folder must exist and take a new file; the name must not be a directory.  Nothing is left behind.

    Raises
    ------
    InputError
        One sentence naming the file and why.
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise InputError(f"cannot write {what} {path}: it is a directory")
    if not directory.is_dir():
        why = "is not a directory" if directory.exists() else "does not exist"
        raise InputError(f"cannot write {what} {path}: its folder {directory} {why}")
    _probe(directory, path, what)


def check_output_folder(path: str | os.PathLike, what: str = "into the output folder") -> None:
    """Refuse, before any work, a folder that :func:`staged_directory` could not write into (or create).

    An existing folder must take a new file; a missing one is created later with its missing parents, so
    its nearest existing parent must be a folder that takes one.  Nothing is created here.

    Raises
    ------
    InputError
        One sentence naming the folder and why.
    """
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise InputError(f"cannot write {what} {path}: it is a file, not a folder")
        _probe(path, path, what)
        return
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"cannot write {what} {path}: {parent} is a file, not a folder")
    _probe(parent, path, what)


def _sync(file: str | os.PathLike) -> None:
    fd = os.open(file, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_path`).

    Raises
    ------
    InputError
        When the file cannot be written; an existing file is then left untouched.
    """
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def gzip_bytes(data: bytes, compresslevel: int = 9) -> bytes:
    """``data`` gzip-compressed with no time stamp and no file name in the header: the same bytes every run
    (a dataset regenerates bit for bit)."""
    import gzip
    import io

    packed = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=packed, mtime=0, compresslevel=compresslevel) as gz:
        gz.write(data)
    return packed.getvalue()


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` as UTF-8 to ``path`` atomically (:func:`atomic_path`); ``\\n`` line ends on every system."""
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | os.PathLike, data: dict, *, sort_keys: bool = False) -> None:
    """Write ``data`` as :func:`json_text` to ``path`` atomically (:func:`atomic_path`).

    Raises
    ------
    InputError
        When the file cannot be written; an existing file is then left untouched.
    ModelError
        When ``data`` holds a NaN or infinite number (nothing is written).
    """
    write_text_atomic(path, json_text(data, sort_keys=sort_keys))


# --------------------------------------------------------------------------- a set of files


@contextmanager
def staged_directory(directory: str | os.PathLike, *, create: bool = True) -> Iterator[Path]:
    """An empty staging directory whose entries are moved into ``directory`` when the block ends without error.

    When ``directory`` does not exist (and ``create``), the staging directory is created beside it
    and renamed into place: atomic, and its missing parents are made (and removed again on failure).
    When it exists, the staging directory is made inside it and each entry replaces its namesake
    (a directory replaces a directory whole) only after the block has written everything; other
    entries of ``directory`` are kept.  On any error the staging directory is removed and
    ``directory`` is left as it was.

    Raises
    ------
    InputError
        When ``directory`` (or a parent) is a file, or the staging directory cannot be made or
        moved (permissions, a full disk).  An OSError inside the block propagates as it is.
    """
    directory = Path(directory)
    created: list[Path] = []
    staging: Path | None = None
    new = not directory.exists()
    try:
        if new:
            if not create:
                raise InputError(f"cannot write into {directory}: it does not exist")
            p, missing = directory.parent, []
            while not p.exists() and p != p.parent:
                missing.append(p)
                p = p.parent
            if not p.is_dir():
                raise InputError(f"cannot create the directory {directory}: {p} is not a directory")
            for d in reversed(missing):
                d.mkdir()
                created.append(d)
            staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".tmp", dir=directory.parent))
        else:
            if not directory.is_dir():
                raise InputError(f"cannot write into {directory}: it is not a directory")
            staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".tmp", dir=directory))
    except OSError as exc:
        _remove(staging, created)
        raise _cannot_write_into(directory, exc) from None
    except BaseException:
        _remove(staging, created)
        raise
    try:
        yield staging
    except BaseException:
        _remove(staging, created)
        raise
    try:
        if new:
            os.chmod(staging, mode_from_umask(0o777))
            os.rename(staging, directory)
        else:
            for item in sorted(staging.iterdir()):
                target = directory / item.name
                if item.is_dir() and target.is_dir() and not target.is_symlink():
                    shutil.rmtree(target)
                os.replace(item, target)
            os.rmdir(staging)
    except OSError as exc:
        _remove(staging if staging.exists() else None, created)
        raise _cannot_write_into(directory, exc) from None


def write_files_atomic(files: Mapping[str, str | bytes], directory: str | os.PathLike, *,
                       create: bool = True) -> list[Path]:
    """Write ``{name: content}`` into ``directory`` together (:func:`staged_directory`).

    ``str`` contents are written as UTF-8 with ``\\n`` line ends, ``bytes`` as they are; each file is
    synced to disk before any is moved into place.

    Returns
    -------
    list of pathlib.Path
        The files written, in the order of ``files``.

    Raises
    ------
    InputError
        When a file cannot be written (nothing new is left behind, old files stay as they were).
    """
    directory = Path(directory)
    with staged_directory(directory, create=create) as staging:
        try:
            for name, content in files.items():
                with open(staging / name, "wb") as fh:
                    fh.write(content.encode("utf-8") if isinstance(content, str) else content)
                    fh.flush()
                    os.fsync(fh.fileno())
        except OSError as exc:
            raise _cannot_write_into(directory, exc) from None
    return [directory / name for name in files]


def _cannot_write_into(directory: Path, exc: OSError) -> InputError:
    where = exc.filename or directory
    return InputError(f"cannot write into {directory} ({where}: {exc.strerror or exc})")


def _remove(staging: Path | None, created: list[Path]) -> None:
    if staging is not None:
        shutil.rmtree(staging, ignore_errors=True)
    for d in reversed(created):
        try:
            d.rmdir()
        except OSError:
            pass


def scratch_directory(prefix: str) -> Path:
    """A new private temporary folder (the caller removes it): the one place outside a staged write that makes one.

    Parameters
    ----------
    prefix : str
        The start of its name, saying who made it (e.g. ``"piezo-ident-worker-"``).

    Returns
    -------
    Path
        The folder, in the system's temporary directory, readable and writable by this user only.
    """
    return Path(tempfile.mkdtemp(prefix=prefix))
