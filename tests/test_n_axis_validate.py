"""validate for any number of axes: a one-axis stack, a three-axis stage with six coupling paths (issue 20).

The devices (tests/_n_axis_devices.py) are validated on their own model with the controller synth-imc designs
for them; the acceptance of the issue: the stack meets 10 ms within 10 %, static error <= 10 nm, overshoot
<= 5 %; the stage meets 20 ms within 10 %, any axis moves any other by at most 0.3 % of its step, static
<= 10 nm.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main as cli
from piezo_ident.control.imc import synthesize_controller
from piezo_ident.simulate.validate import format_table, validate_controller

from _n_axis_devices import single_stack, three_axis_stage


def _run(model, spec, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = synthesize_controller(model, spec, **kw).controller
        return validate_controller(c, model, rng=np.random.default_rng(1))


def test_single_stack_meets_the_spec():
    v = _run(single_stack(), 0.01)
    assert v.passed, v.reasons
    s = v.axes["x"]
    assert list(v.axes) == ["x"]
    # within 10 % of the spec (the validation's own limit, half a sample of rounding)
    assert s.worst_settling_time_s <= 1.1 * 0.01 + 0.5e-4
    assert abs(s.worst_static_error_um) <= 0.010
    assert s.overshoot_pct <= 5.0
    assert s.coupling == {}
    assert "–" in format_table(v)


def test_three_axis_stage_meets_the_spec_and_the_coupling_target():
    v = _run(three_axis_stage(), 0.02)
    assert v.passed, v.reasons
    assert list(v.axes) == ["x", "y", "z"]
    for ax, s in v.axes.items():
        assert s.worst_settling_time_s <= 1.1 * 0.02 + 1e-4
        assert abs(s.worst_static_error_um) <= 0.010
        # every other axis is measured, each at most 0.3 % of the step
        assert sorted(s.coupling) == sorted(set("xyz") - {ax})
        for o, c in s.coupling.items():
            assert c["peak_ratio"] <= 0.003, (ax, o, c)
    assert "z step -> x" in format_table(v)


def test_three_axis_cross_terms_lower_the_measured_coupling():
    """Without cross terms the same stage couples by percent; with them below 0.3 % (the cancellation is real)."""
    with_cross = _run(three_axis_stage(), 0.02)
    without = _run(three_axis_stage(), 0.02, decouple="off")
    for ax in "xyz":
        assert without.axes[ax].coupling_peak_ratio > 0.01
        assert with_cross.axes[ax].coupling_peak_ratio < 0.2 * without.axes[ax].coupling_peak_ratio


def test_the_experiments_cover_every_axis():
    v = _run(three_axis_stage(), 0.02)
    assert set(v.experiments) == {"step_x", "step_y", "step_z", "series", "disturbance"}
    dist = [m for m in v.metrics["disturbance"]]
    assert [m.axis for m in dist] == ["x", "y", "z"]
    assert {m.axis for m in v.metrics["series"]} == {"x", "y", "z"}


def test_controller_without_an_axis_of_the_model_is_refused(tmp_path):
    m = three_axis_stage()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = synthesize_controller(m, 0.02, axes=("x", "y")).controller
    from piezo_ident.errors import ModelError

    with pytest.raises(ModelError, match="axis z"):
        validate_controller(c, m)


def test_cli_validate_three_axes_and_the_report(tmp_path):
    mp, cp = tmp_path / "m.json", tmp_path / "c.json"
    mp.write_text(json.dumps(three_axis_stage()))
    r = CliRunner().invoke(cli, ["synth-imc", str(mp), "--settling-time", "0.02", "-o", str(cp)])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["validate", str(cp), "--model", str(mp), "--report", str(tmp_path / "rep"),
                                 "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert set(s["axes"]) == {"x", "y", "z"}
    assert set(s["axes"]["x"]["coupling"]) == {"y", "z"}
    for f in ("steps.png", "series.png", "disturbance.png", "validation.md"):
        assert (tmp_path / "rep" / f).is_file()
