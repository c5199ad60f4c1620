"""The one atomic writer (io/files.py): a failure leaves the old file and no temporary file behind.

Also: every other module writes through it (no temporary file, rename or direct write of its own), and
``io.modelfile``'s old names for it are the same objects.
"""

from __future__ import annotations

import ast
import errno
import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from piezo_ident.errors import InputError, ModelError
from piezo_ident.io.files import (atomic_path, mode_from_umask, staged_directory, write_bytes_atomic,
                                  write_files_atomic, write_json_atomic)

ROOT = Path(__file__).resolve().parents[1]


def _left_over(directory):
    return sorted(p.name for p in directory.iterdir() if p.name.endswith(".tmp"))


def test_write_json_atomic_round_trip_and_mode(tmp_path):
    out = tmp_path / "m.json"
    write_json_atomic(out, {"a": 1.5, "b": [1, 2]})
    assert json.loads(out.read_text()) == {"a": 1.5, "b": [1, 2]}
    umask = os.umask(0)
    os.umask(umask)
    assert (out.stat().st_mode & 0o777) == (0o666 & ~umask)


def test_full_disk_is_one_input_error_and_the_old_file_stays(tmp_path, monkeypatch):
    out = tmp_path / "m.json"
    out.write_text('{"old": true}\n')

    def no_space(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", no_space)
    with pytest.raises(InputError, match=r"cannot write .*m\.json: No space left on device"):
        write_json_atomic(out, {"new": True})
    assert out.read_text() == '{"old": true}\n'
    assert _left_over(tmp_path) == []


def test_a_directory_in_the_way_is_an_input_error(tmp_path):
    (tmp_path / "m.json").mkdir()
    with pytest.raises(InputError, match=r"cannot write .*m\.json"):
        write_bytes_atomic(tmp_path / "m.json", b"x")
    assert _left_over(tmp_path) == []


def test_missing_directory_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        write_bytes_atomic(tmp_path / "nowhere" / "m.json", b"x")


def test_cli_reports_an_unworded_os_error_in_one_sentence(tmp_path, monkeypatch):
    """An OSError the library did not word (e.g. ENOSPC inside a plot library) is one sentence, exit 2."""
    from piezo_ident.cli.main import main
    import piezo_ident.identify.hysteresis.from_files as cmd

    def boom(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system", str(tmp_path / "model.json"))

    monkeypatch.setattr(cmd, "fit_axis_hysteresis", boom)
    data = tmp_path / "d.csv"
    data.write_text("t,u_y,y\n" + "".join(f"{i * 2e-4:.4f},{(i % 50) / 5:.3f},{(i % 50) * 3:.3f}\n" for i in range(400)))
    result = CliRunner().invoke(main, ["fit-hysteresis", str(data), "--axis", "y", "-o", str(tmp_path / "model.json")])
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.output.splitlines() if ln.startswith("Error")]
    assert lines and "Read-only file system" in lines[0]
    assert "Traceback" not in result.output
    assert not (tmp_path / "model.json").exists()


def test_an_error_inside_the_block_leaves_the_old_file(tmp_path):
    out = tmp_path / "fig.png"
    out.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(out) as tmp:
            tmp.write_bytes(b"half a fig")
            raise RuntimeError("the plot library failed")
    assert out.read_bytes() == b"old" and _left_over(tmp_path) == []
    with pytest.raises(InputError, match=r"cannot write .*fig\.png: No space left on device"):
        with atomic_path(out):
            raise OSError(errno.ENOSPC, "No space left on device")
    assert out.read_bytes() == b"old" and _left_over(tmp_path) == []


def test_nan_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "m.json"
    out.write_text("{}\n")
    with pytest.raises(ModelError, match="NaN"):
        write_json_atomic(out, {"x": float("nan")})
    assert out.read_text() == "{}\n" and _left_over(tmp_path) == []


def test_save_figure_writes_a_png_with_the_open_mode(tmp_path, monkeypatch):
    from piezo_ident.report.common import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    out = save_figure(fig, tmp_path / "line.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_mode & 0o777 == mode_from_umask(0o666)
    # a full disk while saving: the old figure stays, nothing else appears, one sentence
    monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left")))
    before = out.read_bytes()
    fig, ax = plt.subplots()
    with pytest.raises(InputError, match=r"cannot write .*line\.png: No space left"):
        save_figure(fig, out)
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["line.png"]


def test_files_into_a_new_directory_appear_together_or_not_at_all(tmp_path, monkeypatch):
    target = tmp_path / "a" / "b" / "out"
    written = write_files_atomic({"x.txt": "x\n", "y.bin": b"\x00\x01"}, target)
    assert written == [target / "x.txt", target / "y.bin"]
    assert (target / "x.txt").read_bytes() == b"x\n" and (target / "y.bin").read_bytes() == b"\x00\x01"
    assert target.stat().st_mode & 0o777 == mode_from_umask(0o777)
    assert (target / "x.txt").stat().st_mode & 0o777 == mode_from_umask(0o666)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"] and os.listdir(tmp_path / "a" / "b") == ["out"]
    # a failure on the second file: no new directory, not even its parents
    import piezo_ident.io.files as files

    real_open = open

    def failing_open(path, *args, **kwargs):
        if str(path).endswith("second"):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(files, "open", failing_open, raising=False)
    with pytest.raises(InputError, match=r"cannot write into .*new.*No space left on device"):
        write_files_atomic({"first": "1", "second": "2"}, tmp_path / "p" / "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]
    # into an existing directory: the old files stay as they were, other files are kept
    with pytest.raises(InputError):
        write_files_atomic({"x.txt": "new", "second": "2"}, target)
    assert sorted(os.listdir(target)) == ["x.txt", "y.bin"] and (target / "x.txt").read_text() == "x\n"


def test_staged_directory_replaces_files_and_folders_and_keeps_the_rest(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("user's")
    (out / "figures").mkdir()
    (out / "figures" / "old.png").write_text("old")
    (out / "model.json").write_text("old")
    with staged_directory(out) as staging:
        (staging / "figures").mkdir()
        (staging / "figures" / "new.png").write_text("new")
        write_json_atomic(staging / "model.json", {"new": 1})
    assert sorted(os.listdir(out)) == ["figures", "keep.txt", "model.json"]
    assert os.listdir(out / "figures") == ["new.png"] and json.loads((out / "model.json").read_text()) == {"new": 1}
    # an error in the block (e.g. a fit failing half way): nothing of it reaches the folder
    with pytest.raises(ValueError):
        with staged_directory(out) as staging:
            write_json_atomic(staging / "model.json", {"newer": 1})
            raise ValueError("the fit failed")
    assert sorted(os.listdir(out)) == ["figures", "keep.txt", "model.json"]
    assert json.loads((out / "model.json").read_text()) == {"new": 1}
    with pytest.raises(InputError, match="not a directory"):
        with staged_directory(out / "keep.txt"):
            pass


def test_modelfile_names_are_the_writer_itself():
    from piezo_ident.io import files, modelfile

    for name in ("write_json_atomic", "write_bytes_atomic", "read_json", "mode_from_umask"):
        assert getattr(modelfile, name) is getattr(files, name), name
    assert modelfile._clean is files.to_json_types


# what only io/files.py may do: make temporary files, rename, or write a file by itself
_MODULE_CALLS = {("os", "replace"), ("os", "rename"), ("os", "renames"), ("shutil", "move"), ("tempfile", "mkstemp"),
                 ("tempfile", "mkdtemp"), ("tempfile", "NamedTemporaryFile")}
_METHOD_CALLS = {"write_text", "write_bytes"}


def _writes(tree: ast.AST) -> list[tuple[int, str]]:
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        fn = node.func
        if isinstance(fn, ast.Attribute):
            owner = fn.value.id if isinstance(fn.value, ast.Name) else None
            if (owner, fn.attr) in _MODULE_CALLS or fn.attr in _METHOD_CALLS:
                found.append((node.lineno, f"{owner or '...'}.{fn.attr}"))
        elif isinstance(fn, ast.Name) and fn.id == "open":
            mode = node.args[1] if len(node.args) > 1 else next((k.value for k in node.keywords if k.arg == "mode"),
                                                                 None)
            if isinstance(mode, ast.Constant) and isinstance(mode.value, str) and set(mode.value) & set("wax+"):
                found.append((node.lineno, f"open(..., {mode.value!r})"))
    return found


def test_every_module_writes_through_the_one_writer():
    offenders = {}
    for path in sorted((ROOT / "piezo_ident").rglob("*.py")) + sorted((ROOT / "cli").glob("*.py")):
        if path == ROOT / "piezo_ident" / "io" / "files.py":
            continue
        found = _writes(ast.parse(path.read_text()))
        if found:
            offenders[str(path.relative_to(ROOT))] = found
    assert offenders == {}, offenders
