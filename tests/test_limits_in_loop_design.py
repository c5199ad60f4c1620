"""Any spec is safe (issue 22): with the limits in the loop a too-fast spec does not wind up on full-range steps."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from piezo_ident.errors import ModelError
from piezo_ident.simulate.plant import paper_cantilever
from piezo_ident.simulate.predict import synthesize_and_predict
from piezo_ident.simulate.validate import validate_controller


def _run(spec, forward=True):
    m = paper_cantilever().to_model()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = synthesize_and_predict(m, spec, forward=forward)
        return p, validate_controller(p.controller, m)


@pytest.mark.slow
@pytest.mark.parametrize("spec", [0.005, 0.002])
def test_paper_steps_do_not_wind_up(spec):
    p, v = _run(spec)
    assert p.controller.version == 3
    for ax, s in v.axes.items():          # the paper's 23 µm (y) and 11 µm (z) steps
        assert s.overshoot_pct <= 5.0, (ax, s.overshoot_pct)
        assert abs(s.static_error_um) <= 0.010
    # synth-imc says which steps reach the spec, measured: the full-range ones saturate and do not; at 5 ms the
    # smallest (a tenth of the range) does
    for ax, steps in p.prediction.steps.items():
        assert not steps[-1].meets_spec and steps[-1].saturated
        assert steps[0].meets_spec or spec < 0.005
        assert all(st.overshoot_pct <= 5.0 and st.settling_time_s < 0.025 for st in steps)


@pytest.mark.slow
def test_without_the_limits_in_the_loop_it_winds_up():
    """The same 5 ms design in the version-2 loop overshoots the 23 µm y step (the windup the forward model removes)."""
    _, v = _run(0.005, forward=False)
    assert v.axes["y"].overshoot_pct > 5.0


def test_one_ms_is_refused_naming_the_fastest_spec():
    with pytest.raises(ModelError, match=r"at least 10 sample periods \(2 ms\)"):
        _run(0.001)


@pytest.mark.slow
def test_a_faster_spec_is_not_slower_at_the_limits():
    """Issue 22: the 2 ms spec settles no slower than the 5 ms spec, overshoot <= 5 %, on the paper's 23 / 11 µm
    steps and on every smaller step of the study.  Without a slew limit (the spec's filters) the 2 ms loop settles
    the 23 / 11 µm steps in 17.4 / 15.4 ms (5 ms: 15.2 / 8.2); the filters chosen at the limits gave 13.6 / 7.8 ms but
    small steps then took 6.8 / 5.8 ms.  Behind the slew limits chosen (measured: y 2.62 µm/ms, z 3.68 µm/ms at
    2 ms; 3.70 / 6.19 at 5 ms) the paper's steps take 12.0 / 4.0 ms at 2 ms (12.2 / 6.0 ms at 5 ms) and the tenth
    of the reach 2.6 / 2.4 ms (5.4 / 5.2).  Above the paper's steps (80 and 95 % of the reach) the 2 ms spec is
    0.2 to 0.8 ms slower: one rate cannot suit them all (see the module docstring of limits_choice)."""
    res = {spec: _run(spec) for spec in (0.005, 0.002)}
    fast, slow = res[0.002][1], res[0.005][1]
    for ax in ("y", "z"):
        f, s = fast.axes[ax], slow.axes[ax]
        assert f.overshoot_pct <= 5.0 and s.overshoot_pct <= 5.0
        assert f.settling_time_s <= s.settling_time_s, (ax, f.settling_time_s, s.settling_time_s)
        paper = abs(s.step_um)                                       # 23 µm (y), 11 µm (z)
        fs, ss = res[0.002][0].prediction.steps[ax], res[0.005][0].prediction.steps[ax]
        for a, b in zip(fs, ss):
            assert a.step_um == b.step_um and a.overshoot_pct <= 5.0 and b.overshoot_pct <= 5.0
            if abs(a.step_um) <= paper + 1e-6:
                assert a.settling_time_s <= b.settling_time_s, (ax, a.step_um, a.settling_time_s, b.settling_time_s)
        choice = res[0.002][0].controller.extra["design"]["at_limits"][ax]
        assert res[0.002][0].controller.axes[ax].reference_slew_um_per_s == choice["reference_slew"] > 0
        assert choice["mean_settling_time"] < np.mean(choice["spec_settling_time"])
        assert fs[0].settling_time_s <= 1.5 * 0.002                  # the smallest step keeps the spec's speed
    # without the slew limit the 2 ms spec's own filters are slower than the 5 ms spec on the 23 µm step
    m = paper_cantilever().to_model()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        own = validate_controller(synthesize_and_predict(m, 0.002, forward=True, at_limits=False).controller, m)
    assert own.axes["y"].settling_time_s > slow.axes["y"].settling_time_s


def test_candidate_specs_are_a_fixed_grid():
    """A faster spec's candidates hold every grid point of a slower spec's (what makes the choice monotone)."""
    from piezo_ident.simulate.limits_choice import candidate_specs

    ts = 2e-4
    a, b = candidate_specs(0.002, ts, 0.02), candidate_specs(0.005, ts, 0.02)
    assert a[0] == 0.002 and b[0] == 0.005
    assert set(b[1:]) <= set(a[1:])
    assert all(0.005 < g <= 0.02 for g in b[1:]) and sorted(a) == a


@pytest.mark.slow
def test_the_filter_choice_remains_for_an_axis_no_rate_helps():
    """The fallback (an axis on which no slew rate settles the studied steps faster on average than none): the
    filters designed for slower settling times, measured at the limits; on the paper's device at 2 ms it picks
    slower filters for both axes with a shorter mean settling time over the study (y 11.1 ms, z 10.2 ms, against
    13.6 / 13.1 ms with the 2 ms filters)."""
    from piezo_ident.control.imc import synthesize_controller
    from piezo_ident.simulate.limits_choice import _choose, _study, study_sizes, STEP_FRACTIONS
    from piezo_ident.simulate.validate import build_plant

    m = paper_cantilever().to_model()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ctrl = synthesize_controller(m, 0.002, forward=True).controller
        plant = build_plant(m, ctrl.sample_time_s, resample=True, axes=tuple(ctrl.axes))
        sizes = study_sizes(plant, STEP_FRACTIONS)
        base = _study(ctrl, plant, sizes, 0.002, 0.05)
        choice = _choose(m, 0.002, 0.10, {"forward": True}, plant, sizes, base, ["y", "z"], 0.05)
    for ax, ch in choice.items():
        assert ch.changed and ch.designed_for_s > 0.002
        assert ch.mean_settling_s < ch.spec_mean_settling_s
        assert all(o <= 5.0 for c, t, o in ch.candidates if c == ch.designed_for_s)


def test_synth_imc_says_the_choice_and_can_keep_the_spec_filters(tmp_path):
    import json

    from click.testing import CliRunner

    from piezo_ident.cli.main import main as cli

    mp, cp = tmp_path / "m.json", tmp_path / "c.json"
    mp.write_text(json.dumps(paper_cantilever().to_model()))
    r = CliRunner().invoke(cli, ["synth-imc", str(mp), "--settling-time", "0.002", "-o", str(cp)])
    assert r.exit_code == 0, r.output
    assert "its reference is slew-limited to" in r.output and "--spec-filters" in r.output
    # the 23 µm step at the limits takes about 12 ms: the text says validate will call it missed
    assert "the validation's step misses the spec on y" in r.output and "will say MISSED" in r.output
    assert "(as a step: behind its reference_slew of" in r.output            # the voltage line is the raw step's
    doc = json.loads(cp.read_text())
    rec = doc["design"]["at_limits"]
    assert doc["version"] == 3 and doc["axes"]["y"]["reference_slew"] == rec["y"]["reference_slew"] > 0
    assert rec["y"]["mean_settling_time"] < sum(rec["y"]["spec_settling_time"]) / len(rec["y"]["spec_settling_time"])
    r = CliRunner().invoke(cli, ["synth-imc", str(mp), "--settling-time", "0.002", "-o", str(cp), "--spec-filters"])
    assert r.exit_code == 0, r.output
    assert "slew-limited" not in r.output
    doc = json.loads(cp.read_text())
    assert "at_limits" not in doc["design"] and all("reference_slew" not in a for a in doc["axes"].values())
