"""validate on the user's own motions (issue 22): steps of chosen sizes, a reference file, a raster scan."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main as cli
from piezo_ident.control.imc import synthesize_controller
from piezo_ident.simulate.tracking import dominant_frequency, scan_wave, span_um, tracking_metrics
from piezo_ident.simulate.validate import build_plant, format_tracking, validate_controller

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
    assert "scan prefiltered" in (tmp_path / "rep" / "validation.md").read_text()
    pre = s["tracking_prefiltered"]["scan_x"][0]
    assert pre["rms_error_of_range"] < s["tracking"]["scan_x"][0]["rms_error_of_range"]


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
    paper's static design at 20 ms misses by about 17 %.  With the scan prefiltered (the loop's lag inverted
    over the period) the full design tracks to under 1 % (measured 0.04 % / 0.04 %; what synth-imc writes at 2 ms,
    the same filters behind slew limits the scan does not reach, the same), the paper's static design to about
    3.3 %."""
    from piezo_ident.simulate.plant import paper_cantilever
    from piezo_ident.simulate.predict import synthesize_and_predict

    m = paper_cantilever().to_model()
    scan = {"kind": "triangle", "frequency_hz": 10.0, "amplitude_um": None}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        full = validate_controller(synthesize_controller(m, 0.002, forward=True).controller, m, scan=scan)
        chosen = validate_controller(synthesize_and_predict(m, 0.002, forward=True).controller, m, scan=scan)
        static = validate_controller(synthesize_controller(m, 0.02, design="static").controller, m, scan=scan)
    for ax in ("y", "z"):
        f, s = full.tracking[f"scan_{ax}"][0], static.tracking[f"scan_{ax}"][0]
        assert f.rms_error_of_range < 0.02
        assert s.rms_error_of_range > 5 * f.rms_error_of_range
        pf, pc, ps = (v.tracking_prefiltered[f"scan_{ax}"][0] for v in (full, chosen, static))
        assert pf.rms_error_of_range <= 0.01 and pc.rms_error_of_range <= 0.01
        assert abs(pf.phase_lag_deg) < 0.1 and abs(pc.phase_lag_deg) < 0.1
        assert pf.rms_error_of_range < 0.1 * f.rms_error_of_range
        assert ps.rms_error_of_range < 0.5 * s.rms_error_of_range
    assert "prefiltered" in "\n".join(format_tracking(full))


def test_prefiltered_reference_is_followed_without_lag(stack):
    """The nominal loop T = Ĝ Q driven by the prefiltered sine gives the sine back in periodic steady state, to
    rounding; unfiltered it lags (the test that the inverse is T's own)."""
    from piezo_ident.control.prefilter import periodic_prefilter, reference_response

    _, c = stack
    ts = c.sample_time_s
    p = 200                                          # 50 Hz at 0.1 ms
    r = np.tile(3.0 * np.sin(2 * np.pi * np.arange(p) / p) + 1.0, 40)
    rp = periodic_prefilter(c, "x", r, p)
    ax = c.axes["x"]
    y = ax.internal_model.filter(ax.imc_controller.filter(rp))
    assert np.max(np.abs(y[-p:] - r[-p:])) < 1e-9 * 3.0
    lagged = ax.internal_model.filter(ax.imc_controller.filter(r))
    assert np.max(np.abs(lagged[-p:] - r[-p:])) > 1e-3
    t1 = reference_response(c, "x", [2 * np.pi * 50.0])[0]
    assert abs(t1) < 1.0 + 1e-6 and np.angle(t1) < 0    # a lag, which the prefilter inverts
    assert reference_response(c, "x", [0.0])[0] == pytest.approx(1.0, abs=1e-9)


def test_prefilter_refuses_what_is_not_periodic(stack):
    from piezo_ident.control.prefilter import periodic_prefilter

    _, c = stack
    with pytest.raises(ValueError, match="whole number of periods"):
        periodic_prefilter(c, "x", np.zeros(250), 100)
    with pytest.raises(ValueError, match="does not repeat"):
        periodic_prefilter(c, "x", np.arange(200.0), 100)
    with pytest.raises(ValueError, match="no axis q"):
        periodic_prefilter(c, "q", np.zeros(200), 100)


def test_a_reference_faster_than_the_slew_limit_is_said():
    import warnings as _w
    from types import SimpleNamespace

    from piezo_ident.errors import PiezoIdentWarning
    from piezo_ident.simulate.tracking import warn_if_slew_limited

    ctrl = SimpleNamespace(sample_time_s=1e-4, axes={"y": SimpleNamespace(reference_slew_um_per_s=1000.0),
                                                     "z": SimpleNamespace(reference_slew_um_per_s=None)})
    slow = np.arange(100) * 0.05          # 0.05 µm per 0.1 ms: 500 µm/s, under the limit
    fast = np.arange(100) * 0.2           # 2000 µm/s
    with _w.catch_warnings(record=True) as said:
        _w.simplefilter("always")
        warn_if_slew_limited(ctrl, {"y": slow, "z": fast}, "the scan")
        assert not said                    # y under its limit, z without one
        warn_if_slew_limited(ctrl, {"y": fast}, "the scan")
    assert len(said) == 1 and issubclass(said[0].category, PiezoIdentWarning)
    assert "2 µm/ms" in str(said[0].message) and "1 µm/ms" in str(said[0].message)


def test_validate_scan_out_writes_one_prefiltered_period_per_axis(tmp_path):
    import pandas as pd
    from click.testing import CliRunner

    from piezo_ident.cli.main import main
    from piezo_ident.control.controller import load_controller
    from piezo_ident.control.prefilter import periodic_prefilter

    rep = Path(__file__).resolve().parents[1] / "reports" / "paper-cantilever"
    ctrl, model = rep / "controller.json", rep / "model.json"
    out = tmp_path / "scans"
    res = CliRunner().invoke(main, ["validate", str(ctrl), "--model", str(model), "--scan", "triangle",
                                    "--frequency", "25", "--amplitude", "10", "--scan-out", str(out), "--json"])
    assert res.exit_code in (0, 1), res.output
    summary = json.loads(res.output)
    controller = load_controller(ctrl)
    assert sorted(f["axis"] for f in summary["scan_files"]) == sorted(controller.axes)
    for f in summary["scan_files"]:
        ax = f["axis"]
        table = pd.read_csv(f["path"])
        assert list(table.columns) == ["t", f"r_{ax}", f"scan_{ax}"]
        n = len(table)
        assert n == round(1 / (25 * controller.sample_time_s))            # one period, whole samples
        assert table[f"scan_{ax}"].abs().max() == pytest.approx(10.0, rel=1e-3)
        expect = periodic_prefilter(controller, ax, table[f"scan_{ax}"].to_numpy(), n)
        np.testing.assert_allclose(table[f"r_{ax}"], expect, atol=1e-6)   # printed to 9 digits
    res = CliRunner().invoke(main, ["validate", str(ctrl), "--model", str(model), "--scan-out", str(out)])
    assert res.exit_code == 2 and "--scan-out goes with --scan" in res.output
