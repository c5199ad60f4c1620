"""Recordings as real users export them: decimal commas, units in the header, BOMs (audit of real data)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from piezo_ident.errors import InputError
from piezo_ident.io.recording import load_axis_data, read_recording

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


@pytest.mark.parametrize("header_end", ["", ","])
def test_separator_at_the_end_of_every_data_row(tmp_path, header_end):
    # pandas used to take 't' as row names and shift u_y -> t, y -> u_y, NaN -> y
    t, u, y = _cols()
    path = tmp_path / "trailing.csv"
    path.write_text("t,u_y,y" + header_end + "\n" + "".join(f"{float(a)!r},{float(b)!r},{float(c)!r},\n" for a, b, c in zip(t, u, y)))
    rec = read_recording(path)
    assert rec.columns == ["u_y", "y"]
    np.testing.assert_array_equal(rec["u_y"], u)
    np.testing.assert_array_equal(rec["y"], y)


def test_headerless_csv_with_trailing_separator_is_headerless(tmp_path):
    t, u, y = _cols()
    path = tmp_path / "nohead.csv"
    path.write_text("".join(f"{float(a)!r},{float(b)!r},{float(c)!r},\n" for a, b, c in zip(t, u, y)))
    d = load_axis_data(path, "y", time_col="1", input_col="2", output_col="3")
    assert d.n_samples == N
    np.testing.assert_array_equal(d.output_um, y)


def test_data_rows_with_an_unnamed_extra_value_are_refused(tmp_path):
    t, u, y = _cols()
    path = tmp_path / "extra.csv"
    path.write_text("t,u_y,y\n" + "".join(f"{float(a)!r},{float(b)!r},{float(c)!r},7\n" for a, b, c in zip(t, u, y)))
    with pytest.raises(InputError, match=r"extra.csv: its data rows have 4 fields but the header names 3"):
        load_axis_data(path, "y")


def test_parquet_with_the_time_as_named_index(tmp_path):
    pd = pytest.importorskip("pandas")
    t, u, y = _cols()
    path = tmp_path / "indexed.parquet"
    pd.DataFrame({"u_y": u, "y": y}, index=pd.Index(t, name="t")).to_parquet(path)
    d = load_axis_data(path, "y")
    assert d.recording.time_col == "t"
    np.testing.assert_array_equal(d.time_s, t)


# --------------------------------------------------------------------------- units in the header


def _write(path, names, t, u, y):
    path.write_text(",".join(names) + "\n" + "".join(f"{float(a)!r},{float(b)!r},{float(c)!r}\n"
                                                     for a, b, c in zip(t, u, y)))


@pytest.mark.parametrize("tname, scale", [("t [s]", 1.0), ("t [ms]", 1e3), ("Time (ms)", 1e3), ("time_us", 1e6),
                                          ("t[ms]", 1e3), ("TIME [s]", 1.0)])
def test_time_unit_in_the_header_is_applied(tmp_path, tname, scale):
    # 'time_ms' given with --time-col used to be read as seconds: a 1 ms recording became 1 s
    t, u, y = _cols()
    path = tmp_path / "units.csv"
    _write(path, [tname, "u_y [V]", "y [um]"], t * scale + 12.5 * scale, u, y)
    for kw in ({}, {"time_col": tname}):
        d = load_axis_data(path, "y", **kw)
        assert d.recording.time_col == tname
        assert d.sample_time_s == pytest.approx(TS, rel=1e-9)
        assert d.time_s[0] == pytest.approx(12.5)
        np.testing.assert_array_equal(d.input_v, u)


@pytest.mark.parametrize("unit, factor", [("nm", 1e-3), ("mm", 1e3), ("um", 1.0), ("µm", 1.0), ("m", 1e6)])
def test_output_unit_in_the_header_is_applied(tmp_path, unit, factor):
    t, u, y = _cols()
    path = tmp_path / "units.csv"
    _write(path, ["t", "u_y", f"y ({unit})"], t, u, y)
    np.testing.assert_allclose(load_axis_data(path, "y").output_um, y * factor, rtol=1e-15)
    np.testing.assert_allclose(load_axis_data(path, "y", output_unit=unit.replace("µ", "u")).output_um,
                               y * factor, rtol=1e-15)


def test_output_unit_contradicting_the_header_is_refused(tmp_path):
    t, u, y = _cols()
    path = tmp_path / "units.csv"
    _write(path, ["t", "u_y", "y [mm]"], t, u, y)
    with pytest.raises(InputError, match=r"units.csv: column 'y \[mm\]' is in mm by its header.*given as um"):
        load_axis_data(path, "y", output_unit="um")


def test_a_non_time_unit_on_the_time_column_is_refused(tmp_path):
    t, u, y = _cols()
    path = tmp_path / "units.csv"
    _write(path, ["t [samples]", "u_y", "y"], np.arange(N), u, y)
    with pytest.raises(InputError, match=r"time column 't \[samples\]' has the unit 'samples'"):
        load_axis_data(path, "y", time_col="t [samples]")


def test_a_sensor_voltage_output_needs_the_sensor_gain(tmp_path):
    # 'y [V]' was read as µm as it stood (issue #11): a sensor's volts are only µm through its gain
    t, u, y = _cols()
    path = tmp_path / "units.csv"
    _write(path, ["t", "u_y", "y [V]"], t, u, y)
    with pytest.raises(InputError, match=r"units.csv: column 'y \[V\]' is a sensor output in V.*--sensor-gain"):
        load_axis_data(path, "y")
    np.testing.assert_allclose(load_axis_data(path, "y", sensor_gain_um_per_v=2.5).output_um, 2.5 * y, rtol=1e-15)


def test_cli_reads_header_units(tmp_path):
    from click.testing import CliRunner

    from piezo_ident.cli.main import main as cli

    t = np.arange(4000) * TS
    u = 5.0 + 5.0 * np.sin(2 * np.pi * 2.0 * t)
    path = tmp_path / "sine.csv"
    _write(path, ["time [ms]", "u_y [V]", "y [nm]"], t * 1e3, u, 3000.0 * u)
    res = CliRunner().invoke(cli, ["fit-hysteresis", str(path), "--axis", "y", "-o", str(tmp_path / "m.json"),
                                   "--operators", "2", "--voltage-limits", "0", "10", "--json"])
    assert res.exit_code == 0, res.output
    import json
    hyst = json.loads((tmp_path / "m.json").read_text())["axes"]["y"]["hysteresis"]
    assert hyst["sample_time"] == pytest.approx(TS)
    assert sum(hyst["weights"]) == pytest.approx(3.0, rel=1e-3)


# --------------------------------------------------------------------------- odd bad inputs


@pytest.mark.parametrize("which", ["output_col", "input_col"])
def test_the_time_column_cannot_be_a_signal(tmp_path, which):
    # --output-col t used to fit the time as the deflection, exit 0
    t, u, y = _cols()
    path = tmp_path / "rec.csv"
    _write(path, ["t", "u_y", "y"], t, u, y)
    with pytest.raises(InputError, match=r"rec.csv: column 't' is its time column"):
        load_axis_data(path, "y", **{which: "t"})
    assert load_axis_data(path, "y", output_col="1", time_col="none", sample_time_s=TS).output_col == "1"


def test_an_output_overflowing_in_its_unit_conversion_is_named(tmp_path):
    t, u, y = _cols()
    path = tmp_path / "huge.csv"
    y = y * 1e303
    _write(path, ["t", "u_y", "y"], t, u, y)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy overflow warning either
        with pytest.raises(InputError, match=r"huge.csv: column 'y' has an infinite value \(inf\) once converted "
                                             r"to µm at data row 1"):
            load_axis_data(path, "y", output_unit="m")


def test_a_unitless_time_column_in_ms_is_warned_about_or_refused(tmp_path):
    from piezo_ident.errors import PiezoIdentWarning

    t, u, y = _cols()
    path = tmp_path / "ms.csv"
    _write(path, ["time", "u_y", "y"], t * 1e3, u, y)       # 0, 1, 2, ... ms in a column without a unit: 1 s
    with pytest.raises(InputError, match=r"ms.csv: time column 'time' \(read as s: no unit in its header\) gives a "
                                         r"sample time of 1 s, slower than a piezo stage can be fitted from.*"
                                         r"'time \[ms\]'.*--trust-units"):
        load_axis_data(path, "y", time_col="time")
    assert load_axis_data(path, "y", time_col="time", trust_units=True).sample_time_s == pytest.approx(1.0)
    # 0.2 ms read as s is 0.2 s: slow but possible (a creep record), so a warning, not a refusal
    _write(path, ["time", "u_y", "y"], t * 200.0, u, y)
    with pytest.warns(PiezoIdentWarning, match=r"ms.csv: time column 'time' gives a sample time of 0.2 s.*'time \[ms\]'"):
        d = load_axis_data(path, "y", time_col="time")
    assert d.sample_time_s == pytest.approx(0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _write(path, ["time [ms]", "u_y", "y"], t * 1e3, u, y)
        assert load_axis_data(path, "y").sample_time_s == pytest.approx(TS)


# --------------------------------------------------------------------------- units in any header (issue #11)


@pytest.mark.parametrize("name, split", [
    ("y [um]", ("y", "um")), ("u_y (mV)", ("u_y", "mV")), ("t[ms]", ("t", "ms")), ("time_us", ("time", "us")),
    ("Out1[2]", ("Out1[2]", None)), ("y []", ("y []", None)), ("y", ("y", None)), ("[V]", ("[V]", None)),
])
def test_split_unit(name, split):
    from piezo_ident.io.units import split_unit

    assert split_unit(name) == split


@pytest.mark.parametrize("header, scale", [("u_y [mV]", 1e3), ("u_y (kV)", 1e-3), ("u_y [uV]", 1e6),
                                           ("u_y [µV]", 1e6), ("u_y [V]", 1.0)])
def test_input_voltage_units_are_converted_to_volts(tmp_path, header, scale):
    t, u, y = _cols()
    path = tmp_path / "units.csv"
    _write(path, ["t", header, "y"], t, u * scale, y)
    d = load_axis_data(path, "y")
    np.testing.assert_allclose(d.input_v, u, rtol=1e-15)
    assert d.input_col == "u_y" and d.recording.units == {"u_y": "V", "y": "um"}


def test_an_input_in_another_unit_is_refused(tmp_path):
    t, u, y = _cols()
    path = tmp_path / "units.csv"
    _write(path, ["t", "u_y [A]", "y"], t, u, y)
    with pytest.raises(InputError, match=r"units.csv: input column 'u_y \[A\]' has the unit 'A', which is not a "
                                         r"voltage"):
        load_axis_data(path, "y")


def test_a_signal_index_in_brackets_is_part_of_the_name(tmp_path):
    # dSPACE/Simulink names such as 'Out1[2]' are not units: read as they are, by their full name
    t, u, y = _cols()
    path = tmp_path / "idx.csv"
    _write(path, ["t", "In1[1]", "Out1[2]"], t, u, y)
    d = load_axis_data(path, "y", input_col="In1[1]", output_col="Out1[2]")
    np.testing.assert_array_equal(d.output_um, y)


def test_columns_read_as_they_are_report_their_stated_unit(tmp_path):
    t, u, y = _cols()
    path = tmp_path / "rec.csv"
    _write(path, ["t [ms]", "temp [degC]", "y"], t * 1e3, u, y)
    rec = read_recording(path)
    assert rec.units == {"temp [degC]": "degC", "y": ""}


def test_sensor_gain_must_be_a_nonzero_number(tmp_path):
    t, u, y = _cols()
    path = tmp_path / "rec.csv"
    _write(path, ["t", "u_y", "y [V]"], t, u, y)
    for gain in (0.0, float("nan"), float("inf"), True):
        with pytest.raises(InputError, match="nonzero number of µm per V"):
            load_axis_data(path, "y", sensor_gain_um_per_v=gain)
    # an inverted sensor: a negative gain is a sign, not a mistake
    np.testing.assert_allclose(load_axis_data(path, "y", sensor_gain_um_per_v=-2.0).output_um, -2.0 * y)
