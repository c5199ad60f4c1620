"""Recordings: every reader round-trips, every bad input is one clear sentence (library and CLI)."""

from __future__ import annotations

import gzip
import re

import click
import numpy as np
import pandas as pd
import pytest
import scipy.io
from click.testing import CliRunner

from piezo_ident.cli.common import AXIS, PiezoGroup, recording_options
from piezo_ident.errors import InputError
from piezo_ident.io.recording import AxisData, Recording, load_axis_data, read_recording

TS = 2e-4
N = 400


def _signals(n: int = N, ts: float = TS) -> dict[str, np.ndarray]:
    k = np.arange(n)
    t = k * ts
    u_y = 10.0 * np.sin(2 * np.pi * 5.0 * t)
    u_z = 5.0 * np.cos(2 * np.pi * 3.0 * t)
    return {"t": t, "u_y": u_y, "u_z": u_z, "y": 3.0 * u_y + 0.1, "z": 3.0 * u_z - 0.2}


def _write_csv(path, cols: dict, **kw) -> None:
    pd.DataFrame(cols).to_csv(path, index=False, float_format="%.17g", **kw)


def _write_text(path, rows: list[list[str]], header: list[str] | None = None) -> None:
    lines = ([" ".join(header)] if header else []) + ["\t".join(r) for r in rows]
    path.write_text("\n".join(lines) + "\n")


def _assert_recording_matches(rec: Recording, cols: dict, rtol: float = 0.0) -> None:
    np.testing.assert_allclose(rec.time_s, cols["t"], rtol=rtol, atol=1e-15)
    assert rec.sample_time_s == pytest.approx(TS, rel=1e-12)
    assert rec.n_samples == len(cols["t"])
    for name in ("u_y", "u_z", "y", "z"):
        np.testing.assert_allclose(rec[name], cols[name], rtol=rtol, atol=0)
        assert rec[name].dtype == np.float64


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("suffix", [".csv", ".csv.gz", ".parquet"])
def test_round_trip_tabular(tmp_path, suffix):
    cols = _signals()
    path = tmp_path / f"rec{suffix}"
    if suffix == ".parquet":
        pd.DataFrame(cols).to_parquet(path)
    else:
        _write_csv(path, cols)
    rec = read_recording(path)
    assert rec.source == str(path)
    assert rec.columns == ["u_y", "u_z", "y", "z"]
    assert rec.time_col == "t"
    _assert_recording_matches(rec, cols, rtol=0.0 if suffix == ".parquet" else 1e-15)


def test_round_trip_mat_struct(tmp_path):
    cols = _signals()
    path = tmp_path / "rec.mat"
    scipy.io.savemat(path, {"rec": cols, "Ts": TS, "note": "scalars and strings are not signals"})
    _assert_recording_matches(read_recording(path), cols)


def test_round_trip_mat_plain_vectors_as_columns_and_rows(tmp_path):
    cols = _signals()
    path = tmp_path / "rec.mat"
    # MATLAB vectors are 1xN or Nx1; both must work
    scipy.io.savemat(path, {k: (v[None, :] if k in ("t", "y") else v[:, None]) for k, v in cols.items()})
    _assert_recording_matches(read_recording(path), cols)


def test_round_trip_mat_dspace_struct(tmp_path):
    cols = _signals()
    names = ["u_y", "u_z", '"Model Root"/"Sensor"/y', "z"]
    y = np.zeros((1, 4), dtype=[("Name", "O"), ("Data", "O"), ("Type", "O")])
    for i, (name, key) in enumerate(zip(names, ["u_y", "u_z", "y", "z"])):
        y[0, i] = (name, cols[key][None, :], "Output")
    path = tmp_path / "capture.mat"
    scipy.io.savemat(path, {"capture": {"X": {"Name": "Time", "Data": cols["t"][None, :]}, "Y": y,
                                        "Description": "dSPACE-like export"}})
    rec = read_recording(path, columns=["u_y", "u_z", "y", "z"])
    _assert_recording_matches(rec, cols)
    # the full block path works too
    np.testing.assert_array_equal(read_recording(path, columns=[names[2]])[names[2]], cols["y"])


def test_round_trip_mat_dspace_top_level_single_signal(tmp_path):
    cols = _signals()
    y = np.zeros((1, 1), dtype=[("Name", "O"), ("Data", "O")])
    y[0, 0] = ("u_y", cols["u_y"])
    path = tmp_path / "one.mat"
    scipy.io.savemat(path, {"X": {"Data": cols["t"]}, "Y": y})
    rec = read_recording(path)
    assert rec.columns == ["u_y"]
    np.testing.assert_array_equal(rec["u_y"], cols["u_y"])


def test_round_trip_mat_matrix_variable(tmp_path):
    cols = _signals()
    data = np.column_stack([cols[k] for k in ("t", "u_y", "u_z", "y", "z")])
    path = tmp_path / "m.mat"
    scipy.io.savemat(path, {"data": data})
    rec = read_recording(path, time_col="data_1")
    assert rec.columns == ["data_2", "data_3", "data_4", "data_5"]
    np.testing.assert_array_equal(rec["data_4"], cols["y"])
    # 1-based positions work for a matrix too
    ax = load_axis_data(path, "y", time_col="1", input_col="2", output_col="4")
    np.testing.assert_array_equal(ax.output_um, cols["y"])


@pytest.mark.parametrize("suffix", [".dat", ".txt", ".tsv", ".log"])
def test_round_trip_headerless_text(tmp_path, suffix):
    cols = _signals()
    path = tmp_path / f"rec{suffix}"
    np.savetxt(path, np.column_stack([cols[k] for k in ("u_y", "u_z", "y", "z")]), fmt="%.17g")
    rec = read_recording(path, sample_time_s=TS)
    assert rec.columns == ["1", "2", "3", "4"]
    assert rec.time_col is None
    np.testing.assert_allclose(rec.time_s, np.arange(N) * TS, rtol=1e-15)
    np.testing.assert_allclose(rec["3"], cols["y"], rtol=1e-15)
    np.testing.assert_allclose(rec[3], cols["y"], rtol=1e-15)  # a column number as int works too


def test_text_with_header_and_comment_lines(tmp_path):
    cols = _signals()
    path = tmp_path / "rec.txt"
    body = "\n".join(" ".join(f"{cols[k][i]:.17g}" for k in ("t", "u_y", "y")) for i in range(N))
    path.write_text("% exported by a test\n# second comment\nt u_y y\n" + body + "\n")
    ax = load_axis_data(path, "y")
    np.testing.assert_allclose(ax.input_v, cols["u_y"], rtol=1e-15)
    assert ax.sample_time_s == pytest.approx(TS, rel=1e-12)


def test_headerless_csv_and_semicolon_csv(tmp_path):
    cols = _signals()
    p1 = tmp_path / "nohead.csv"
    np.savetxt(p1, np.column_stack([cols["t"], cols["u_y"], cols["y"]]), delimiter=",", fmt="%.17g")
    ax = load_axis_data(p1, "y", time_col="1", input_col="2", output_col="3")
    np.testing.assert_allclose(ax.output_um, cols["y"], rtol=1e-15)
    p2 = tmp_path / "semi.csv"
    _write_csv(p2, {"t": cols["t"], "u_y": cols["u_y"], "y": cols["y"]}, sep=";")
    np.testing.assert_allclose(load_axis_data(p2, "y").output_um, cols["y"], rtol=1e-15)


# --------------------------------------------------------------------------- mapping, units, time


def test_load_axis_data_defaults_and_coupling(tmp_path):
    cols = _signals()
    path = tmp_path / "rec.csv.gz"
    _write_csv(path, cols)
    d = load_axis_data(path, "z")
    assert isinstance(d, AxisData)
    assert (d.input_col, d.output_col, d.axis, d.from_axis) == ("u_z", "z", "z", None)
    np.testing.assert_allclose(d.input_v, cols["u_z"], rtol=1e-15)
    c = load_axis_data(path, "z", from_axis="y")
    assert (c.input_col, c.output_col) == ("u_y", "z")
    np.testing.assert_allclose(c.input_v, cols["u_y"], rtol=1e-15)
    np.testing.assert_allclose(c.output_um, cols["z"], rtol=1e-15)
    assert c.source == str(path) and c.sample_time_s == pytest.approx(TS) and c.n_samples == N


def test_column_mapping(tmp_path):
    cols = _signals()
    path = tmp_path / "renamed.csv"
    _write_csv(path, {"time": cols["t"], "V_in": cols["u_y"], "defl": cols["y"]})
    d = load_axis_data(path, "y", time_col="time", input_col="V_in", output_col="defl")
    np.testing.assert_allclose(d.output_um, cols["y"], rtol=1e-15)
    assert d.recording.time_col == "time"
    np.testing.assert_allclose(d.recording["time"], cols["t"], rtol=1e-15)


@pytest.mark.parametrize(("unit", "factor"), [("m", 1e6), ("mm", 1e3), ("um", 1.0), ("µm", 1.0), ("nm", 1e-3)])
def test_output_unit_conversion(tmp_path, unit, factor):
    cols = _signals()
    path = tmp_path / "rec.parquet"
    pd.DataFrame({"t": cols["t"], "u_y": cols["u_y"], "y": cols["y"] / factor}).to_parquet(path)
    d = load_axis_data(path, "y", output_unit=unit)
    np.testing.assert_allclose(d.output_um, cols["y"], rtol=1e-14)
    np.testing.assert_array_equal(d.input_v, cols["u_y"])  # the input is never scaled
    assert d.recording.units == {"u_y": "V", "y": "um"}


def test_time_none_uses_sample_time_and_matching_time_is_accepted(tmp_path):
    cols = _signals()
    path = tmp_path / "rec.csv"
    _write_csv(path, {**cols, "t": cols["t"] + 12.5})
    rec = read_recording(path, time_col="none", sample_time_s=1e-3)
    np.testing.assert_allclose(rec.time_s, np.arange(N) * 1e-3, rtol=1e-15)
    assert rec.time_col is None and "t" in rec.columns
    # a time column and a sample time that agree within 1 %: the time column is kept
    rec2 = read_recording(path, sample_time_s=TS * 1.005)
    assert rec2.time_s[0] == pytest.approx(12.5)
    assert rec2.sample_time_s == pytest.approx(TS, rel=1e-9)


def test_small_jitter_is_accepted(tmp_path):
    cols = _signals()
    rng = np.random.default_rng(3)
    t = cols["t"] + rng.uniform(-0.004, 0.004, N) * TS  # step deviations < 0.8 %
    path = tmp_path / "jitter.csv"
    _write_csv(path, {**cols, "t": t})
    assert read_recording(path).sample_time_s == pytest.approx(TS, rel=1e-4)


def test_output_arrays_are_read_only(tmp_path):
    path = tmp_path / "rec.csv"
    _write_csv(path, _signals())
    d = load_axis_data(path, "y")
    with pytest.raises(ValueError):
        d.output_um[0] = 1.0


def test_real_recording_without_header(REAL_DATA):
    d = load_axis_data(REAL_DATA / "Model_Vi_Do.dat", "y", input_col="1", output_col="5", sample_time_s=0.005)
    assert d.n_samples == 8027
    assert d.sample_time_s == 0.005
    assert d.time_s[-1] == pytest.approx(8026 * 0.005)
    assert np.all(np.isfinite(d.input_v)) and np.ptp(d.input_v) > 1.0


# --------------------------------------------------------------------------- bad input (library)


def _err(match_all: list[str], fn, *args, **kw) -> str:
    with pytest.raises(InputError) as info:
        fn(*args, **kw)
    msg = str(info.value)
    for part in match_all:
        assert part in msg, f"{part!r} not in {msg!r}"
    assert "\n" not in msg
    return msg


@pytest.fixture
def good_csv(tmp_path):
    path = tmp_path / "good.csv"
    _write_csv(path, _signals())
    return path


def test_missing_file(tmp_path):
    path = tmp_path / "nope.csv"
    _err([str(path), "does not exist"], load_axis_data, path, "y")
    _err([str(tmp_path), "directory"], read_recording, tmp_path)


def test_unknown_binary_format(tmp_path):
    path = tmp_path / "rec.bin"
    path.write_bytes(bytes(range(256)) * 8)
    _err([str(path), "unknown format", ".bin"], read_recording, path)
    js = tmp_path / "rec.json"
    js.write_text('{"t": [0, 1]}')
    _err([str(js), "unknown format"], read_recording, js)


def test_empty_and_corrupt_files(tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    _err([str(empty), "empty"], read_recording, empty)
    bad_gz = tmp_path / "bad.csv.gz"
    bad_gz.write_bytes(b"\x1f\x8b\x08\x00garbage-not-gzip" * 4)
    _err([str(bad_gz), "cannot be read"], read_recording, bad_gz)
    bad_mat = tmp_path / "bad.mat"
    bad_mat.write_bytes(b"not a mat file at all" * 20)
    _err([str(bad_mat), "cannot be read"], read_recording, bad_mat)
    bad_pq = tmp_path / "bad.parquet"
    bad_pq.write_bytes(b"PAR1 broken" * 10)
    _err([str(bad_pq), "cannot be read"], read_recording, bad_pq)


def test_mat_v73_is_refused_with_a_hint(tmp_path):
    path = tmp_path / "v73.mat"
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Sun Dec 13 2026 HDF5 schema 1.00 ."
    path.write_bytes(header.ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02IM" + b"\x00" * 512)
    _err([str(path), "v7.3", "-v7"], read_recording, path)


def test_missing_column_lists_columns_present(good_csv):
    msg = _err([str(good_csv), "'u_x'", "columns present: t, u_y, u_z, y, z"], load_axis_data, good_csv, "y",
               input_col="u_x")
    assert msg.endswith(".")
    _err([str(good_csv), "time column 'time'", "columns present"], read_recording, good_csv, time_col="time")


def test_missing_column_in_headerless_text_says_columns_are_numbered(tmp_path):
    path = tmp_path / "raw.dat"
    _write_text(path, [["0.1", "2", "3"]] * 20)
    _err([str(path), "'u_y'", "columns present: 1, 2, 3", "numbered from 1"], load_axis_data, path, "y",
         sample_time_s=0.01)
    _err([str(path), "'4'"], load_axis_data, path, "y", input_col="1", output_col="4", sample_time_s=0.01)


def test_no_time_column_and_no_sample_time(tmp_path):
    path = tmp_path / "raw.dat"
    _write_text(path, [[f"{i}", f"{2 * i}"] for i in range(20)])
    _err([str(path), "no time column", "columns present: 1, 2", "--time-col", "--sample-time"],
         load_axis_data, path, "y", input_col="1", output_col="2")


@pytest.mark.parametrize("bad", [0.0, -1e-3, float("nan"), float("inf")])
def test_bad_sample_time_value(good_csv, bad):
    _err([str(good_csv), "positive"], read_recording, good_csv, time_col="none", sample_time_s=bad)


def test_time_column_contradicts_sample_time(good_csv):
    _err([str(good_csv), "'t'", "0.0002 s", "0.0005 s"], read_recording, good_csv, sample_time_s=5e-4)


def test_non_numeric_cell_csv_names_row_and_column(tmp_path):
    cols = {k: [f"{x:.6g}" for x in v] for k, v in _signals(30).items()}
    cols["u_y"][16] = "12,5V"  # data row 17
    path = tmp_path / "bad.csv"
    pd.DataFrame(cols).to_csv(path, index=False, sep=";")
    _err([str(path), "column 'u_y'", "non-numeric value '12,5V'", "data row 17"], load_axis_data, path, "y")
    # a bad cell in a column nobody asked for is not an error
    assert load_axis_data(path, "z").n_samples == 30


def test_non_numeric_cell_headerless_text(tmp_path):
    rows = [[f"{i * 0.1:.3f}", f"{i * 0.5:.3f}"] for i in range(25)]
    rows[9][1] = "ERR"
    path = tmp_path / "raw.dat"
    _write_text(path, rows)
    _err([str(path), "column '2'", "'ERR'", "data row 10"], load_axis_data, path, "y", input_col="1",
         output_col="2", sample_time_s=0.005)


@pytest.mark.parametrize(("cell", "what"), [("", "missing or NaN"), ("nan", "missing or NaN"),
                                             ("inf", "infinite"), ("-inf", "infinite")])
def test_nan_and_inf_report_first_row(tmp_path, cell, what):
    cols = {k: [f"{x:.6g}" for x in v] for k, v in _signals(40).items()}
    cols["y"][22] = cell   # data row 23
    cols["u_y"][30] = cell  # later: not the one reported
    path = tmp_path / "nan.csv"
    pd.DataFrame(cols).to_csv(path, index=False)
    _err([str(path), "column 'y'", what, "data row 23"], load_axis_data, path, "y")


def test_nan_in_mat_and_parquet(tmp_path):
    cols = _signals(50)
    cols["u_z"] = cols["u_z"].copy()
    cols["u_z"][4] = np.nan
    pq = tmp_path / "nan.parquet"
    pd.DataFrame(cols).to_parquet(pq)
    _err([str(pq), "column 'u_z'", "data row 5"], load_axis_data, pq, "z")
    mat = tmp_path / "nan.mat"
    scipy.io.savemat(mat, cols)
    _err([str(mat), "column 'u_z'", "data row 5"], load_axis_data, mat, "z")


def test_time_not_increasing(tmp_path):
    cols = _signals(60)
    t = cols["t"].copy()
    t[41] = t[40]  # data row 42 repeats the time of row 41
    path = tmp_path / "t.csv"
    _write_csv(path, {**cols, "t": t})
    _err([str(path), "time column 't'", "not strictly increasing", "data row 42"], load_axis_data, path, "y")
    t2 = cols["t"][::-1].copy()
    _write_csv(path, {**cols, "t": t2})
    _err(["not strictly increasing", "data row 2"], load_axis_data, path, "y")


def test_time_not_uniform(tmp_path):
    cols = _signals(60)
    t = cols["t"].copy()
    t[33:] += 0.02 * TS  # the step into data row 34 is 2 % long
    path = tmp_path / "t.csv"
    _write_csv(path, {**cols, "t": t})
    _err([str(path), "time column 't'", "not uniformly sampled", "data row 34", "1 %"], load_axis_data, path, "y")


def test_time_with_a_gap(tmp_path):
    cols = _signals(60)
    keep = np.r_[0:20, 25:60]  # five samples dropped: data row 21 follows row 20 after a gap
    path = tmp_path / "gap.parquet"
    pd.DataFrame({k: v[keep] for k, v in cols.items()}).to_parquet(path)
    _err([str(path), "not uniformly sampled", "data row 21"], load_axis_data, path, "y")


def test_too_few_samples(tmp_path):
    path = tmp_path / "short.csv"
    _write_csv(path, _signals(10))
    _err([str(path), "10 samples", "at least 16"], load_axis_data, path, "y")
    _err([str(path), "at least 11"], read_recording, path, min_samples=11)
    header_only = tmp_path / "header.csv"
    header_only.write_text("t,u_y,y\n")
    _err([str(header_only), "0 samples"], load_axis_data, header_only, "y")


@pytest.mark.parametrize("level", [0.0, 3.7])
def test_input_that_never_changes(tmp_path, level):
    cols = _signals(100)
    path = tmp_path / "flat.csv"
    _write_csv(path, {**cols, "u_y": np.full(100, level)})
    _err([str(path), "column 'u_y'", "never changes", "nothing to identify"], load_axis_data, path, "y")
    # allowed when the caller says so (e.g. a noise-floor recording)
    assert load_axis_data(path, "y", require_excitation=False).n_samples == 100


def test_input_with_a_rounding_wiggle_only_is_not_excitation(tmp_path):
    cols = _signals(100)
    u = np.full(100, 5.0)
    u[50] = np.nextafter(5.0, 6.0)
    path = tmp_path / "wiggle.parquet"
    pd.DataFrame({**cols, "u_y": u}).to_parquet(path)
    _err(["never changes"], load_axis_data, path, "y")


def test_unknown_unit_and_axis(good_csv):
    _err([str(good_csv), "'inch'", "m, mm, um or nm"], load_axis_data, good_csv, "y", output_unit="inch")
    # any axis name is an axis (its columns must be there); a name that is not one is refused as such
    _err(["'u_x'"], load_axis_data, good_csv, "x")
    _err(["'u_q'"], load_axis_data, good_csv, "y", from_axis="q")
    _err(["axis", "'1x'"], load_axis_data, good_csv, "1x")
    _err(["input axis", "'q-1'"], load_axis_data, good_csv, "y", from_axis="q-1")


def test_same_input_and_output_column(good_csv):
    _err([str(good_csv), "'y'"], load_axis_data, good_csv, "y", input_col="y")


def test_columns_of_different_length_in_mat(tmp_path):
    path = tmp_path / "ragged.mat"
    scipy.io.savemat(path, {"t": np.arange(30) * TS, "u_y": np.arange(30.0), "y": np.arange(29.0)})
    _err([str(path), "different lengths", "'y' 29"], load_axis_data, path, "y")


def test_non_numeric_mat_variable(tmp_path):
    path = tmp_path / "cplx.mat"
    u = np.arange(30.0) + 0j
    u[7] = 1 + 2j
    scipy.io.savemat(path, {"t": np.arange(30) * TS, "u_y": u, "y": np.arange(30.0)})
    _err([str(path), "column 'u_y'", "complex", "data row 8"], load_axis_data, path, "y")


def test_getitem_of_missing_column_names_file(good_csv):
    rec = read_recording(good_csv)
    _err([str(good_csv), "'w'", "columns present: u_y, u_z, y, z"], rec.__getitem__, "w")


# --------------------------------------------------------------------------- bad input (CLI)


@click.group(cls=PiezoGroup)
def _cli() -> None:
    """Test group."""


@_cli.command("load")
@click.argument("data")
@click.option("--axis", type=AXIS, default="y")
@click.option("-o", "--out", "out", required=True)
@recording_options
def _load(data, axis, out, time_col, input_col, output_col, output_unit, sensor_gain_um_per_v,
          sample_time_s, trust_units) -> None:
    """Load one axis and write a summary JSON."""
    from piezo_ident.io.files import write_json_atomic

    d = load_axis_data(data, axis, time_col=time_col, input_col=input_col, output_col=output_col,
                       output_unit=output_unit, sensor_gain_um_per_v=sensor_gain_um_per_v,
                       sample_time_s=sample_time_s, trust_units=trust_units)
    write_json_atomic(out, {"n": d.n_samples, "ts": d.sample_time_s, "max_um": float(d.output_um.max())})
    click.echo(f"{d.n_samples} samples")


def _bad_files(tmp_path) -> dict[str, tuple[str, list[str], list[str]]]:
    """name -> (path, extra CLI args, parts the message must contain)."""
    cols = _signals(60)
    cases = {}

    def csv(name, **over):
        p = tmp_path / name
        c = {k: [f"{x:.9g}" for x in v] for k, v in cols.items()}
        for k, (row, val) in over.items():
            c[k][row] = val
        pd.DataFrame(c).to_csv(p, index=False)
        return str(p)

    cases["missing file"] = (str(tmp_path / "absent.csv"), [], ["absent.csv", "does not exist"])
    unk = tmp_path / "rec.xlsx"
    unk.write_bytes(b"PK\x03\x04" + bytes(300))
    cases["unknown format"] = (str(unk), [], ["rec.xlsx", "unknown format"])
    cases["missing column"] = (csv("mc.csv"), ["--input-col", "volts"], ["mc.csv", "'volts'", "t, u_y, u_z, y, z"])
    cases["non-numeric"] = (csv("nn.csv", y=(11, "abc")), [], ["nn.csv", "'y'", "'abc'", "data row 12"])
    cases["nan"] = (csv("nan.csv", u_y=(5, "nan")), [], ["nan.csv", "'u_y'", "data row 6"])
    cases["inf"] = (csv("inf.csv", y=(7, "inf")), [], ["inf.csv", "'y'", "infinite", "data row 8"])
    t = list(cols["t"])
    t[20] = t[19]
    cases["time not increasing"] = (csv("ti.csv", t=(20, f"{t[19]:.9g}")), [],
                                    ["ti.csv", "'t'", "not strictly increasing", "data row 21"])
    cases["time not uniform"] = (csv("tu.csv", t=(30, f"{cols['t'][30] + 0.3 * TS:.9g}")), [],
                                 ["tu.csv", "'t'", "not uniformly sampled", "data row 31"])
    short = tmp_path / "short.csv"
    _write_csv(short, _signals(8))
    cases["too few samples"] = (str(short), [], ["short.csv", "8 samples"])
    flat = tmp_path / "flat.csv"
    _write_csv(flat, {**_signals(60), "u_y": np.zeros(60)})
    cases["never changes"] = (str(flat), [], ["flat.csv", "'u_y'", "nothing to identify"])
    raw = tmp_path / "raw.dat"
    _write_text(raw, [[f"{i}", f"{i % 7}"] for i in range(40)])
    cases["no time"] = (str(raw), ["--input-col", "1", "--output-col", "2"],
                        ["raw.dat", "--time-col", "--sample-time"])
    return cases


@pytest.mark.parametrize("case", ["missing file", "unknown format", "missing column", "non-numeric", "nan", "inf",
                                  "time not increasing", "time not uniform", "too few samples", "never changes",
                                  "no time"])
@pytest.mark.parametrize("existing", [False, True], ids=["new-output", "existing-output"])
def test_cli_bad_input_exit_2_one_sentence_no_output(tmp_path, case, existing):
    path, extra, parts = _bad_files(tmp_path)[case]
    out = tmp_path / "out.json"
    if existing:
        out.write_text('{"kept": true}\n')
    res = CliRunner().invoke(_cli, ["load", path, "-o", str(out), *extra])
    assert res.exit_code == 2, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)
    err = res.stderr
    assert "Traceback" not in err and "Traceback" not in res.stdout
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert re.match(r"^Error: [A-Z].*\.$", lines[0]), lines[0]
    for part in parts:
        assert part in lines[0], (part, lines[0])
    assert res.stdout == ""
    if existing:
        assert out.read_text() == '{"kept": true}\n'
    else:
        assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("out")) == (["out.json"] if existing else [])


def test_cli_good_input_writes_output(tmp_path, good_csv):
    out = tmp_path / "out.json"
    res = CliRunner().invoke(_cli, ["load", str(good_csv), "-o", str(out), "--output-unit", "nm"])
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == f"{N} samples"
    import json

    summary = json.loads(out.read_text())
    assert summary["n"] == N
    assert summary["max_um"] == pytest.approx(_signals()["y"].max() * 1e-3, rel=1e-12)


def test_cli_bad_unit_is_a_usage_error(tmp_path, good_csv):
    out = tmp_path / "out.json"
    res = CliRunner().invoke(_cli, ["load", str(good_csv), "-o", str(out), "--output-unit", "inch"])
    assert res.exit_code == 2
    assert "Traceback" not in res.output
    assert not out.exists()


def test_gzip_text_recording(tmp_path):
    cols = _signals()
    path = tmp_path / "raw.dat.gz"
    with gzip.open(path, "wt") as fh:
        np.savetxt(fh, np.column_stack([cols["u_y"], cols["y"]]), fmt="%.17g")
    d = load_axis_data(path, "y", input_col="1", output_col="2", sample_time_s=TS)
    np.testing.assert_allclose(d.output_um, cols["y"], rtol=1e-15)


def test_time_none_without_sample_time(good_csv):
    _err([str(good_csv), "without a time column", "--sample-time"], read_recording, good_csv, time_col="none")


def test_output_that_never_changes_is_a_warning(tmp_path):
    from piezo_ident.errors import PiezoIdentWarning

    path = tmp_path / "dead_sensor.csv"
    _write_csv(path, {**_signals(50), "y": np.zeros(50)})
    with pytest.warns(PiezoIdentWarning, match="output column 'y' never changes"):
        load_axis_data(path, "y")
    res = CliRunner().invoke(_cli, ["load", str(path), "-o", str(tmp_path / "o.json")])
    assert res.exit_code == 0
    assert res.stderr.startswith("warning: Recording") and "'y' never changes" in res.stderr


def test_latin1_header_and_bom(tmp_path):
    cols = _signals(30)
    path = tmp_path / "excel.csv"
    body = "\n".join(f"{a:.17g};{b:.17g};{c:.17g}" for a, b, c in zip(cols["t"], cols["u_y"], cols["y"]))
    path.write_bytes("Zeit (s);Spannung;Weg \xb5m\n".encode("latin-1") + body.encode() + b"\n")
    d = load_axis_data(path, "y", time_col="1", input_col="2", output_col="3")
    np.testing.assert_allclose(d.output_um, cols["y"], rtol=1e-15)
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + b"t,u_y,y\n" + "\n".join(
        f"{a:.17g},{b:.17g},{c:.17g}" for a, b, c in zip(cols["t"], cols["u_y"], cols["y"])).encode())
    assert load_axis_data(bom, "y").recording.time_col == "t"


@pytest.mark.parametrize("tz", [None, "Europe/Paris"])
def test_parquet_timestamp_time_column(tmp_path, tz):
    cols = _signals(50)
    stamps = pd.Timestamp("2026-12-13 04:00:00", tz=tz) + pd.to_timedelta(cols["t"], unit="s")
    path = tmp_path / "stamped.parquet"
    pd.DataFrame({"t": stamps, "u_y": cols["u_y"], "y": cols["y"]}).to_parquet(path)
    d = load_axis_data(path, "y")
    np.testing.assert_allclose(d.time_s, cols["t"], atol=1e-9)
    assert d.sample_time_s == pytest.approx(TS, rel=1e-6)
