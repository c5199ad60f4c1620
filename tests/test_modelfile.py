"""The atomic writers of modelfile: a failure leaves the old file and no temporary file behind."""

from __future__ import annotations

import errno
import json
import os

import pytest
from click.testing import CliRunner

from piezo_ident.errors import InputError
from piezo_ident.io.modelfile import write_bytes_atomic, write_json_atomic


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
