"""Recordings as real users export them: decimal commas, units in the header, BOMs (audit of real data)."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_ident.errors import InputError
from piezo_ident.recording import load_axis_data, read_recording

TS = 1e-3
N = 60


def _cols(n: int = N):
    t = np.arange(n) * TS
    u = 5.0 + 5.0 * np.sin(2 * np.pi * 20.0 * t)
    return t, u, 3.0 * u - 0.25


def _rows(sep: str, comma: bool, t, u, y, nl: str = "\n") -> str:
    def f(x):
        s = f"{x:.9f}"
        return s.replace(".", ",") if comma else s
    return nl.join(sep.join(f(x) for x in row) for row in zip(t, u, y)) + nl


@pytest.mark.parametrize("sep, suffix", [(";", ".csv"), ("\t", ".csv"), ("\t", ".txt"), (" ", ".dat")])
def test_decimal_comma_with_header(tmp_path, sep, suffix):
    t, u, y = _cols()
    path = tmp_path / f"excel{suffix}"
    path.write_text(sep.join(["t", "u_y", "y"]) + "\r\n" + _rows(sep, True, t, u, y, "\r\n"))
    d = load_axis_data(path, "y")
    assert d.sample_time_s == pytest.approx(TS, rel=1e-9)
    np.testing.assert_allclose(d.output_um, y, atol=1e-9)


def test_decimal_comma_headerless_with_bom(tmp_path):
    t, u, y = _cols()
    path = tmp_path / "nohead.csv"
    path.write_bytes(b"\xef\xbb\xbf" + _rows(";", True, t, u, y).encode())
    d = load_axis_data(path, "y", time_col="1", input_col="2", output_col="3")
    assert d.n_samples == N
    np.testing.assert_allclose(d.input_v, u, atol=1e-9)


def test_headerless_text_with_bom_keeps_its_first_row(tmp_path):
    # the BOM used to make the first data row a header: one sample silently lost
    t, u, y = _cols()
    path = tmp_path / "nohead.dat"
    path.write_bytes(b"\xef\xbb\xbf" + _rows("\t", False, t, u, y).encode())
    rec = read_recording(path, time_col="1")
    assert rec.n_samples == N
    assert rec.columns == ["2", "3"]


def test_comma_separated_file_is_not_taken_for_decimal_commas(tmp_path):
    t, u, y = _cols()
    path = tmp_path / "plain.csv"
    path.write_text("t,u_y,y\n" + _rows(",", False, t, u, y))
    np.testing.assert_allclose(load_axis_data(path, "y").output_um, y, atol=1e-9)


def test_mixed_decimal_marks_are_refused_by_cell(tmp_path):
    t, u, y = _cols()
    text = "t;u_y;y\n" + _rows(";", True, t, u, y)
    lines = text.splitlines()
    lines[40] = lines[40].replace(",", ".", 1).replace(";", ";1.2.3", 1)
    path = tmp_path / "mixed.csv"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"mixed.csv.*column 'u_y'.*data row 40"):
        load_axis_data(path, "y")
