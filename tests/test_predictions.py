"""synth-imc's prediction is the loop simulation on the model: validate on the same model measures it (issue 22)."""

from __future__ import annotations

import json
import math
import warnings

import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main as cli
from piezo_ident.control.controller import load_controller
from piezo_ident.simulate.plant import paper_cantilever
from piezo_ident.simulate.predict import synthesize_and_predict
from piezo_ident.simulate.validate import validate_controller

from _n_axis_devices import coupled_paper_device, single_stack


def _close(predicted: float, measured: float, pct_points: float = 0.05) -> bool:
    """Within 10 % of the measurement or ``pct_points`` percentage points (the sensor noise the loop feeds back)."""
    return abs(predicted - measured) <= max(0.10 * abs(measured), pct_points / 100.0)


def _check(model, spec):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = synthesize_and_predict(model, spec)
        v = validate_controller(p.controller, model)
    for a, s in v.axes.items():
        q = p.prediction.axes[a]
        assert abs(q["settling_time_s"] - s.settling_time_s) <= 0.10 * s.settling_time_s, a
        # the overshoot the 20 nm sensor noise adds through the loop (0.056 % of the 11 µm z step at 20 ms, the
        # prediction's ideal sensor has none) is above 0.05 points: 0.1 points for the overshoot
        assert _close(q["overshoot_pct"] / 100, s.overshoot_pct / 100, pct_points=0.1), a
        assert _close(q["coupling_peak_ratio"], s.coupling_peak_ratio), a
        # the validation's nominal column is the loop's own number, not the linearised one
        assert s.nominal_coupling_peak_ratio == pytest.approx(q["coupling_peak_ratio"], rel=1e-12)
    return p, v


@pytest.mark.slow
@pytest.mark.parametrize("spec", [0.02, 0.005])
def test_prediction_holds_on_the_embedded_device(spec):
    p, v = _check(paper_cantilever().to_model(), spec)
    # the linearised model cannot see the coupling of the y step (the cross terms cancel its line); the loop can
    lin = p.synthesis.coupling.predicted["y"]
    assert lin < 1e-9 < v.axes["y"].coupling_peak_ratio


@pytest.mark.slow
def test_prediction_holds_with_8_percent_coupling():
    _check(coupled_paper_device(2.0), 0.02)


def test_controller_carries_the_loop_prediction(tmp_path):
    m = tmp_path / "m.json"
    m.write_text(json.dumps(single_stack()))
    out = tmp_path / "c.json"
    r = CliRunner().invoke(cli, ["synth-imc", str(m), "--settling-time", "0.01", "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    pred = s["prediction"]
    x = pred["axes"]["x"]
    assert abs(x["settling_time_s"] - 0.01) <= 0.1 * 0.01
    steps = pred["steps"]["x"]
    assert len(steps) >= 5 and all(st["meets_spec"] for st in steps[:3])
    c = load_controller(out)
    assert c.extra["prediction"]["axes"]["x"]["step_um"] == pytest.approx(x["step_um"])
    assert math.isfinite(c.extra["prediction"]["limit_s"])
