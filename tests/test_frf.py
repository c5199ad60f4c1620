"""Frequency-response files (io/frf.py, contract section 1): every variant reads back the response, every bad
file is one sentence naming the file, the column and the first bad row; FRF files are told from recordings."""

from __future__ import annotations

import gzip

import numpy as np
import pandas as pd
import pytest
import scipy.io
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident.errors import InputError, PiezoIdentWarning
from piezo_ident.io.frf import FrequencyResponse, columns_kind, file_kind, read_frequency_response

F_HZ = np.logspace(1, np.log10(5000.0), 60)


def plant_response(f_hz: np.ndarray) -> np.ndarray:
    """A lightly damped mode at 800 Hz (ζ = 0.04), K = 2.5 µm/V, a 0.1 ms delay: G(j 2π f) in µm/V."""
    s = 2j * np.pi * f_hz
    w = 2 * np.pi * 800.0
    return 2.5 * w ** 2 / (s ** 2 + 2 * 0.04 * w * s + w ** 2) * np.exp(-s * 1e-4)


G = plant_response(F_HZ)
COH = np.linspace(0.99, 0.6, F_HZ.size)


def write(path, columns: dict):
    pd.DataFrame(columns).to_csv(path, index=False, float_format="%.17g")
    return path


def err(words, path, **kw) -> str:
    with pytest.raises(InputError) as info:
        read_frequency_response(path, **kw)
    msg = str(info.value)
    assert "\n" not in msg and msg.endswith("."), msg
    for w in [str(path), *words]:
        assert w in msg, (w, msg)
    return msg


# --------------------------------------------------------------------------- good files, every variant

# exact: the file holds every double to 17 digits, and the conversions are single multiplications
EXACT = dict(rtol=1e-13, atol=0.0)
# through magnitude and phase: cos/sin and 10**(dB/20) round to a few ulp of |G| (about 1e-15 µm/V here)
POLAR = dict(rtol=1e-12, atol=1e-14)


def test_re_im(tmp_path):
    fr = read_frequency_response(write(tmp_path / "frf.csv", {"f": F_HZ, "re": G.real, "im": G.imag}))
    assert isinstance(fr, FrequencyResponse) and fr.n_points == F_HZ.size and fr.coherence is None
    np.testing.assert_array_equal(fr.frequency_hz, F_HZ)
    np.testing.assert_allclose(fr.response_um_per_v, G, **EXACT)
    np.testing.assert_allclose(fr.omega_rad_s, 2 * np.pi * F_HZ, **EXACT)
    assert fr.columns == {"f": "f", "re": "re", "im": "im"}
    assert not fr.response_um_per_v.flags.writeable and not fr.frequency_hz.flags.writeable


@pytest.mark.parametrize("columns", [
    {"f": F_HZ, "mag": np.abs(G), "phase_deg": np.degrees(np.unwrap(np.angle(G)))},
    {"f": F_HZ, "mag": np.abs(G), "phase_rad": np.angle(G)},
    {"f": F_HZ, "mag_db": 20 * np.log10(np.abs(G)), "phase_deg": np.degrees(np.angle(G))},
    {"f": F_HZ, "mag [dB]": 20 * np.log10(np.abs(G)), "phase [deg]": np.degrees(np.angle(G))},
    {"Frequency (Hz)": F_HZ, "Mag": np.abs(G), "Phase [rad]": np.angle(G)},
], ids=["mag+deg", "mag+rad", "dB+deg", "mag [dB]+phase [deg]", "named with units"])
def test_magnitude_and_phase(tmp_path, columns):
    fr = read_frequency_response(write(tmp_path / "frf.csv", columns))
    np.testing.assert_allclose(fr.response_um_per_v, G, **POLAR)
    np.testing.assert_allclose(fr.magnitude_um_per_v, np.abs(G), **POLAR)


@pytest.mark.parametrize("header, scale", [("f [Hz]", 1.0), ("f [kHz]", 1e-3), ("F (rad/s)", 2 * np.pi),
                                           ("freq", 1.0)])
def test_frequency_units(tmp_path, header, scale):
    fr = read_frequency_response(write(tmp_path / "frf.csv", {header: F_HZ * scale, "re": G.real, "im": G.imag}))
    np.testing.assert_allclose(fr.frequency_hz, F_HZ, **EXACT)


@pytest.mark.parametrize("headers, scale, kw", [
    (("re [nm/V]", "im [nm/V]"), 1e3, {}),
    (("re [um/mV]", "im [um/mV]"), 1e-3, {}),
    (("re [mm]", "im [mm]"), 1e-3, {}),
    (("re", "im"), 1e3, {"output_unit": "nm"}),
    (("re [nm/V]", "im [nm/V]"), 1e3, {"output_unit": "nm"}),
    (("re [V/V]", "im [V/V]"), 0.1, {"sensor_gain_um_per_v": 10.0}),
    (("re", "im"), 0.1, {"sensor_gain_um_per_v": 10.0}),
], ids=["nm/V", "um/mV", "mm", "--output-unit nm", "agreeing", "sensor V/V", "sensor, no unit"])
def test_output_units(tmp_path, headers, scale, kw):
    path = write(tmp_path / "frf.csv", {"f": F_HZ, headers[0]: G.real * scale, headers[1]: G.imag * scale})
    np.testing.assert_allclose(read_frequency_response(path, **kw).response_um_per_v, G, **EXACT)


def test_magnitude_in_db_takes_the_stated_output_unit(tmp_path):
    path = write(tmp_path / "frf.csv", {"f": F_HZ, "mag_db": 20 * np.log10(np.abs(G) * 1e3),
                                        "phase_rad": np.angle(G)})
    np.testing.assert_allclose(read_frequency_response(path, output_unit="nm").response_um_per_v, G, **POLAR)


@pytest.mark.parametrize("header, scale", [("coherence", 1.0), ("Coh", 1.0), ("coherence [%]", 100.0),
                                           ("coherence [-]", 1.0)])
def test_coherence(tmp_path, header, scale):
    fr = read_frequency_response(write(tmp_path / "frf.csv", {"f": F_HZ, "re": G.real, "im": G.imag,
                                                              header: COH * scale}))
    np.testing.assert_allclose(fr.coherence, COH, **EXACT)
    assert fr.columns["coherence"] == header


def test_other_formats(tmp_path):
    scipy.io.savemat(tmp_path / "frf.mat", {"f": F_HZ, "re": G.real, "im": G.imag, "coherence": COH})
    pd.DataFrame({"f": F_HZ, "mag": np.abs(G), "phase_rad": np.angle(G)}).to_parquet(tmp_path / "frf.parquet")
    lines = ["# exported by an analyser", "f re im"] + [f"{a:.17g} {b:.17g} {c:.17g}" for a, b, c in zip(F_HZ, G.real, G.imag)]
    (tmp_path / "frf.txt").write_text("\n".join(lines) + "\n")
    with gzip.open(tmp_path / "frf.csv.gz", "wt") as fh:
        fh.write("f;re;im\n" + "".join(f"{a:.17g};{b:.17g};{c:.17g}\n".replace(".", ",")
                                       for a, b, c in zip(F_HZ, G.real, G.imag)))
    for name, tol in (("frf.mat", EXACT), ("frf.parquet", POLAR), ("frf.txt", EXACT), ("frf.csv.gz", EXACT)):
        fr = read_frequency_response(tmp_path / name)
        np.testing.assert_allclose(fr.response_um_per_v, G, **tol, err_msg=name)
    assert read_frequency_response(tmp_path / "frf.mat").coherence is not None


def test_re_im_win_over_magnitude_and_phase(tmp_path):
    path = write(tmp_path / "frf.csv", {"f": F_HZ, "re": G.real, "im": G.imag, "mag": np.abs(G) * 0 + 1.0,
                                        "phase_deg": np.zeros(F_HZ.size)})
    fr = read_frequency_response(path)
    np.testing.assert_allclose(fr.response_um_per_v, G, **EXACT)
    assert set(fr.columns) == {"f", "re", "im"}


@settings(max_examples=40, deadline=None)
@given(mag=st.lists(st.floats(1e-6, 1e4), min_size=2, max_size=30),
       phase=st.lists(st.floats(-20.0, 20.0), min_size=30, max_size=30))
def test_polar_and_cartesian_forms_agree(tmp_path_factory, mag, phase):
    d = tmp_path_factory.mktemp("polar")
    f = np.arange(1, len(mag) + 1) * 3.0
    g = np.asarray(mag) * np.exp(1j * np.asarray(phase[:len(mag)]))
    cart = read_frequency_response(write(d / "c.csv", {"f": f, "re": g.real, "im": g.imag}))
    polar = read_frequency_response(write(d / "p.csv", {"f": f, "mag": np.abs(g), "phase_rad": np.angle(g)}))
    # both are the same doubles up to a few ulp of |G|
    np.testing.assert_allclose(polar.response_um_per_v, cart.response_um_per_v, rtol=0,
                               atol=1e-14 * float(np.max(np.abs(g))) + 1e-300)


# --------------------------------------------------------------------------- bad files


def _base(**over):
    cols = {"f": F_HZ.copy(), "mag": np.abs(G), "phase_deg": np.degrees(np.angle(G)), "coherence": COH.copy()}
    for name, (row, value) in over.items():
        cols[name] = np.asarray(cols[name], dtype=object)
        cols[name][row] = value
    return cols


@pytest.mark.parametrize("over, words", [
    ({"f": (4, F_HZ[2])}, ["'f'", "not strictly increasing at data row 5"]),
    ({"f": (0, 0.0)}, ["'f'", "positive", "data row 1", "0 Hz"]),
    ({"f": (0, -5.0)}, ["'f'", "positive", "-5 Hz"]),
    ({"mag": (6, -0.2)}, ["'mag'", "negative magnitude (-0.2) at data row 7"]),
    ({"coherence": (2, 1.2)}, ["'coherence'", "above 1 (1.2) at data row 3"]),
    ({"coherence": (11, -0.1)}, ["'coherence'", "below 0 (-0.1) at data row 12"]),
    ({"phase_deg": (3, "nan")}, ["'phase_deg'", "NaN", "data row 4"]),
    ({"mag": (5, "inf")}, ["'mag'", "infinite", "data row 6"]),
    ({"phase_deg": (8, "abc")}, ["'phase_deg'", "non-numeric value 'abc' at data row 9"]),
], ids=["not increasing", "zero", "negative", "negative magnitude", "coherence above 1",
        "coherence below 0", "NaN", "inf", "non-numeric"])
def test_bad_values_name_column_and_row(tmp_path, over, words):
    err(words, write(tmp_path / "bad.csv", _base(**over)))


def test_coherence_in_percent_above_100(tmp_path):
    cols = {"f": F_HZ, "re": G.real, "im": G.imag, "coherence [%]": COH * 100}
    cols["coherence [%]"][5] = 101.0
    err(["'coherence [%]'", "above 100 % (101) at data row 6"], write(tmp_path / "bad.csv", cols))


@pytest.mark.parametrize("columns, words", [
    ({"freq_hz": F_HZ, "re": G.real, "im": G.imag}, ["no frequency column 'f'", "columns present: freq_hz, re, im"]),
    ({"f": F_HZ, "re": G.real}, ["'re' but no 'im'"]),
    ({"f": F_HZ, "im": G.imag}, ["'im' but no 're'"]),
    ({"f": F_HZ, "mag": np.abs(G)}, ["'mag' but no phase column ('phase_deg' or 'phase_rad')"]),
    ({"f": F_HZ, "phase_deg": np.angle(G)}, ["'phase_deg' but no magnitude column"]),
    ({"f": F_HZ, "gain": np.abs(G)}, ["no response columns", "'re' and 'im'"]),
    ({"f": F_HZ, "mag": np.abs(G), "phase_deg": np.angle(G), "phase_rad": np.angle(G)}, ["two phase columns"]),
    ({"f": F_HZ, "freq": F_HZ, "re": G.real, "im": G.imag}, ["two columns for the same quantity", "'f', 'freq'"]),
    ({"f": F_HZ, "mag": np.abs(G), "phase": np.angle(G)}, ["'phase'", "degrees or radians", "phase_deg"]),
    ({"f": F_HZ, "mag": np.abs(G), "phase_deg [rad]": np.angle(G)}, ["in deg by its name but in rad by its unit"]),
    ({"f": F_HZ, "mag": np.abs(G), "phase [turns]": np.angle(G)}, ["'turns'", "not a phase unit"]),
    ({"f [s]": F_HZ, "re": G.real, "im": G.imag}, ["'f [s]'", "'s'", "not a frequency"]),
    ({"f": F_HZ, "mag [inch/V]": np.abs(G), "phase_deg": np.angle(G)}, ["'mag [inch/V]'", "'inch'",
                                                                       "neither a length"]),
    ({"f": F_HZ, "re [um/A]": G.real, "im [um/A]": G.imag}, ["'re [um/A]'", "'um/A'", "per input voltage"]),
    ({"f": F_HZ, "mag_db [V]": np.abs(G), "phase_deg": np.angle(G)}, ["'mag_db [V]'", "not dB"]),
    ({"f": F_HZ, "re": G.real, "im": G.imag, "coherence [dB]": COH}, ["'coherence [dB]'", "in %"]),
    ({"f": F_HZ, "re [V/V]": G.real, "im [V/V]": G.imag}, ["'re [V/V]'", "sensor output in V", "--sensor-gain"]),
    ({"f": F_HZ[:1], "re": G.real[:1], "im": G.imag[:1]}, ["1 frequencies; at least 2"]),
], ids=["no f", "re alone", "im alone", "mag alone", "phase alone", "no response", "two phases", "two f",
        "phase without unit", "deg vs rad", "turns", "f in s", "inch", "per ampere", "dB column in V",
        "coherence in dB", "sensor volts, no gain", "one point"])
def test_bad_columns_are_one_sentence(tmp_path, columns, words):
    err(words, write(tmp_path / "bad.csv", columns))


def test_bad_options_and_files(tmp_path):
    path = write(tmp_path / "frf.csv", {"f": F_HZ, "re [nm/V]": G.real, "im [nm/V]": G.imag})
    err(["'re [nm/V]'", "in nm by its header", "given as um"], path, output_unit="um")
    err(["'inch'", "m, mm, um or nm"], path, output_unit="inch")
    err(["not both"], path, output_unit="nm", sensor_gain_um_per_v=2.0)
    err(["Frequency response", "does not exist"], tmp_path / "nope.csv")
    (tmp_path / "empty.csv").write_text("")
    err(["Frequency response", "is empty"], tmp_path / "empty.csv")
    binary = tmp_path / "frf_binary.csv"
    pd.DataFrame({"f": F_HZ, "re": G.real, "im": G.imag}).to_parquet(binary)
    err(["Frequency response", "is not a text recording"], binary)
    scipy.io.savemat(tmp_path / "short.mat", {"f": F_HZ, "re": G.real, "im": G.imag[:-1]})
    err(["different lengths", "'im' 59"], tmp_path / "short.mat")


# --------------------------------------------------------------------------- FRF file or time recording?


def test_file_kind(tmp_path):
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    frf = write(tmp_path / "frf.csv", {"f [Hz]": F_HZ, "mag": np.abs(G), "phase_deg": np.angle(G)})
    assert file_kind(frf) == "frequency_response"
    assert file_kind(repo / "datasets" / "paper-cantilever" / "step_y_10V.csv.gz") == "time"
    no_time = write(tmp_path / "rec.csv", {"u_y": np.arange(10.0), "y": np.arange(10.0)})
    assert file_kind(no_time) == "time"
    with pytest.raises(InputError, match="does not exist"):
        file_kind(tmp_path / "nope.csv")


@pytest.mark.parametrize("names, kind", [
    (["f", "re", "im"], "frequency_response"),
    (["F [kHz]", "Mag [dB]", "Phase [deg]", "Coherence"], "frequency_response"),
    (["f", "freq", "re", "im"], "frequency_response"),            # an FRF file with a problem the reader names
    (["f", "re"], "frequency_response"),                          # the reader says 'im' is missing
    (["t", "u_y", "y"], "time"),
    (["time [ms]", "f", "re", "im"], "time"),                     # a time column: a recording with odd names
    (["u_y", "y", "f"], "time"),                                  # 'f' alone (a force?) is no response
    (["1", "2", "3"], "time"),
])
def test_columns_kind(names, kind):
    assert columns_kind(names) == kind


def test_a_repeated_frequency_is_averaged_with_a_warning(tmp_path):
    """Issue 21: a repeated sweep point (same frequency in consecutive rows) is averaged, and said so."""
    cols = _base()
    f = np.insert(F_HZ, 9, F_HZ[8])
    g2 = G[8] * 1.1
    mag = np.insert(np.abs(G), 9, np.abs(g2))
    ph = np.insert(np.degrees(np.angle(G)), 9, np.degrees(np.angle(g2)))
    coh = np.insert(COH, 9, COH[8])
    path = write(tmp_path / "rep.csv", {"f": f, "mag": mag, "phase_deg": ph, "coherence": coh})
    with pytest.warns(PiezoIdentWarning, match="repeats 1 frequencies"):
        frf = read_frequency_response(path)
    assert frf.n_points == F_HZ.size
    np.testing.assert_allclose(frf.response_um_per_v[8], G[8] * 1.05, rtol=1e-12)
    np.testing.assert_allclose(frf.frequency_hz, F_HZ, rtol=1e-15)
    assert not frf.coherence.flags.writeable


def test_degrees_in_a_radian_column_are_refused(tmp_path):
    """Issue 21 review: degrees in 'phase_rad' fitted to garbage with exit 0; now refused with the fix."""
    f = np.geomspace(10.0, 2000.0, 60)
    s = 2j * np.pi * f
    g = 1.0 / (1 + 2 * 0.05 * s / 628.3 + (s / 628.3) ** 2) * np.exp(-s * 2e-4)     # a mode and a delay
    path = write(tmp_path / "deg.csv", {"f": f, "mag": np.abs(g), "phase_rad": np.degrees(np.unwrap(np.angle(g)))})
    err(["'phase_rad'", "degrees", "phase_deg"], path)


def test_a_radian_column_in_radians_is_read():
    """The degree check does not refuse a true radian phase that winds beyond 2 pi (a delay)."""
    import tempfile
    from pathlib import Path

    ph = np.unwrap(np.angle(G)) - 2 * np.pi * F_HZ * 2e-3
    with tempfile.TemporaryDirectory() as d:
        frf = read_frequency_response(write(Path(d) / "rad.csv", {"f": F_HZ, "mag": np.abs(G), "phase_rad": ph}))
    np.testing.assert_allclose(np.angle(frf.response_um_per_v), np.angle(np.abs(G) * np.exp(1j * ph)), atol=1e-9)


def test_columns_named_for_their_quantities_and_rad_per_s(tmp_path):
    """Issue 21: an analyser's own column names, its frequency in rad/s."""
    path = write(tmp_path / "own.csv", {"Omega": 2 * np.pi * F_HZ, "Gain": np.abs(G), "Ph": np.degrees(np.angle(G))})
    frf = read_frequency_response(path, columns={"f": "Omega", "mag": "Gain", "phase_deg": "Ph"},
                                  frequency_unit="rad/s")
    np.testing.assert_allclose(frf.frequency_hz, F_HZ, rtol=1e-13)
    np.testing.assert_allclose(frf.response_um_per_v, G, rtol=1e-12)
    err(["'Nope'", "named for mag"], path, columns={"f": "Omega", "mag": "Nope", "phase_deg": "Ph"})
    err(["'volume'", "not a frequency-response quantity"], path, columns={"volume": "Gain"})
