"""validate on the user's own motions (issue 22): steps of chosen sizes, a reference file, a raster scan."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main as cli
from piezo_ident.control.imc import synthesize_controller
from piezo_ident.simulate.tracking import dominant_frequency, scan_wave, span_um, tracking_metrics
from piezo_ident.simulate.validate import build_plant, validate_controller

from _n_axis_devices import single_stack


@pytest.fixture(scope="module")
def stack():
    m = single_stack()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = synthesize_controller(m, 0.01, forward=True).controller
    return m, c


def test_scan_waves_are_what_they_say():
    ts = 1e-4
    tri = scan_wave("triangle", 10.0, 2.0, ts, periods=2)
    assert tri.size == 2000 and tri[0] == 0.0
    assert np.max(tri) == pytest.approx(2.0) and np.min(tri) == pytest.approx(-2.0)
    assert np.max(np.abs(np.diff(tri))) == pytest.approx(4 * 2.0 * 10.0 * ts)   # constant slope 4 A f
    sine = scan_wave("sine", 10.0, 2.0, ts, periods=2)
    assert np.max(sine) == pytest.approx(2.0, rel=1e-6)
    assert dominant_frequency(sine, ts) == pytest.approx(10.0)
    for bad in (("square", 10.0, 1.0), ("sine", 0.0, 1.0), ("sine", 6000.0, 1.0), ("sine", 10.0, -1.0)):
        with pytest.raises(ValueError):
            scan_wave(*bad, ts)


def test_tracking_metrics_of_a_known_lag():
    """A deflection that is the reference delayed by d: amplitude ratio 1, phase lag 360 f d, RMS error known."""
    from types import SimpleNamespace

    from piezo_ident.simulate.experiments import Experiment

    ts, f, a, d = 1e-4, 10.0, 3.0, 5
    t = np.arange(4000) * ts
    r = a * np.sin(2 * np.pi * f * t)
    y = np.concatenate([np.zeros(d), r[:-d]])
    res = SimpleNamespace(t=t, r={"x": r}, y_true={"x": y}, d={"x": np.zeros_like(t)}, n_samples=t.size)
    m = tracking_metrics(Experiment("ref", "", res, ()), "x", 10.0, start=1000, frequency_hz=f)
    assert m.amplitude_ratio == pytest.approx(1.0, abs=1e-9)
    assert m.phase_lag_deg == pytest.approx(360 * f * d * ts, abs=1e-6)
    # |r(t) - r(t - d)| = 2 a sin(pi f d) |cos(...)|: RMS 2 a sin(pi f d T) / sqrt 2
    assert m.rms_error_um == pytest.approx(math.sqrt(2) * a * math.sin(math.pi * f * d * ts), rel=1e-3)


def test_user_steps_are_judged(stack):
    m, c = stack
    v = validate_controller(c, m, steps_um={"x": [0.5, 5.0]})
    user = {k: ms for k, ms in v.metrics.items() if k.startswith("steps_")}
    assert set(user) == {"steps_x_0.5um", "steps_x_5um"}
    for ms in user.values():
        assert ms[0].settling_time_s <= 1.1 * 0.01 + 0.5e-4
    assert v.passed


def test_scan_with_and_without_the_compensator(stack):
    m, c = stack
    v = validate_controller(c, m, scan={"kind": "triangle", "frequency_hz": 10.0, "amplitude_um": None})
    t = v.tracking["scan_x"][0]
    off = v.tracking_without_compensator["scan_x"][0]
    plant = build_plant(m, c.sample_time_s)
    assert t.range_um == pytest.approx(span_um(plant, "x"))
    assert 0 < t.rms_error_um < t.max_error_um
    assert t.phase_lag_deg > 0 and 0.9 < t.amplitude_ratio < 1.1
    assert off.rms_error_um > t.rms_error_um


def test_cli_reference_steps_scan_and_the_report(tmp_path, stack):
    m, _ = stack
    mp, cp, ref = tmp_path / "m.json", tmp_path / "c.json", tmp_path / "ref.csv"
    mp.write_text(json.dumps(m))
    r = CliRunner().invoke(cli, ["synth-imc", str(mp), "--settling-time", "0.01", "-o", str(cp)])
    assert r.exit_code == 0, r.output
    t = np.arange(3000) * 1e-4
    ref.write_text("t,r_x [nm]\n" + "".join(f"{a:.6g},{1000 * 4 * np.sin(2 * np.pi * 20 * a):.6g}\n" for a in t))
    r = CliRunner().invoke(cli, ["validate", str(cp), "--model", str(mp), "--reference", str(ref), "--steps",
                                 "0.5,5", "--scan", "sine", "--frequency", "20", "--amplitude", "3",
                                 "--report", str(tmp_path / "rep"), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    rx = s["tracking"]["reference"][0]
    assert rx["frequency_hz"] == pytest.approx(20.0, rel=0.02) and rx["amplitude_ratio"] > 0.8
    assert s["tracking"]["scan_x"][0]["phase_lag_deg"] > 0
    for f in ("reference.png", "scan_x.png", "validation.md"):
        assert (tmp_path / "rep" / f).is_file()
    assert "Tracking the user's references" in (tmp_path / "rep" / "validation.md").read_text()


@pytest.mark.parametrize("args,needle", [
    (["--steps", "a,b"], "step sizes"),
    (["--steps", "q=1"], "axis q"),
    (["--frequency", "10"], "--scan"),
    (["--scan", "sine"], "--frequency"),
    (["--reference", "missing.csv"], "missing.csv"),
])
def test_cli_bad_user_references(tmp_path, stack, args, needle):
    m, _ = stack
    mp, cp = tmp_path / "m.json", tmp_path / "c.json"
    mp.write_text(json.dumps(m))
    assert CliRunner().invoke(cli, ["synth-imc", str(mp), "--settling-time", "0.01", "-o", str(cp)]).exit_code == 0
    r = CliRunner().invoke(cli, ["validate", str(cp), "--model", str(mp)] + args)
    assert r.exit_code == 2, r.output
    assert needle in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_triangle_on_the_embedded_device():
    """A 10 Hz triangle over 80 % of the range: the full design at 2 ms (limits in the loop) tracks to under 2 %
    of the range RMS (measured 1.68 % on y, 1.22 % on z: the loop's lag, 3.8° and 2.8°, is most of it); the
    paper's static design at 20 ms misses by about 17 %."""
    from piezo_ident.simulate.plant import paper_cantilever

    m = paper_cantilever().to_model()
    scan = {"kind": "triangle", "frequency_hz": 10.0, "amplitude_um": None}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        full = validate_controller(synthesize_controller(m, 0.002, forward=True).controller, m, scan=scan)
        static = validate_controller(synthesize_controller(m, 0.02, design="static").controller, m, scan=scan)
    for ax in ("y", "z"):
        f, s = full.tracking[f"scan_{ax}"][0], static.tracking[f"scan_{ax}"][0]
        assert f.rms_error_of_range < 0.02
        assert s.rms_error_of_range > 5 * f.rms_error_of_range
