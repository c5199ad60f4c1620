"""Any spec is safe (issue 22): with the limits in the loop a too-fast spec does not wind up on full-range steps."""

from __future__ import annotations

import warnings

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
    """Issue 22: on the paper's 23 / 11 µm steps the 2 ms spec settles no slower than the 5 ms spec, overshoot
    <= 5 %.  The 2 ms filter alone saturates and settles them in 17.4 / 15.6 ms (5 ms: 15.2 / 8.2 ms); chosen at
    the limits (measured: y's filter designed for 6.7 ms, z's for 5.7 ms) they settle in 13.6 / 7.8 ms."""
    res = {spec: _run(spec) for spec in (0.005, 0.002)}
    fast, slow = res[0.002][1], res[0.005][1]
    for ax in ("y", "z"):
        f, s = fast.axes[ax], slow.axes[ax]
        assert f.overshoot_pct <= 5.0 and s.overshoot_pct <= 5.0
        assert f.settling_time_s <= s.settling_time_s, (ax, f.settling_time_s, s.settling_time_s)
        choice = res[0.002][0].controller.extra["design"]["at_limits"][ax]
        assert choice["designed_for"] > 0.002          # the 2 ms filter itself is what was slower
        assert choice["mean_settling_time"] < choice["spec_mean_settling_time"]
    # the filters the 2 ms spec's own design would use are slower on these steps: the choice is what fixes it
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


def test_synth_imc_says_the_choice_and_can_keep_the_spec_filters(tmp_path):
    import json

    from click.testing import CliRunner

    from piezo_ident.cli.main import main as cli

    mp, cp = tmp_path / "m.json", tmp_path / "c.json"
    mp.write_text(json.dumps(paper_cantilever().to_model()))
    r = CliRunner().invoke(cli, ["synth-imc", str(mp), "--settling-time", "0.002", "-o", str(cp)])
    assert r.exit_code == 0, r.output
    assert "its filter is designed for" in r.output and "--spec-filters" in r.output
    rec = json.loads(cp.read_text())["design"]["at_limits"]
    assert rec["y"]["designed_for"] > 0.002 and rec["y"]["mean_settling_time"] < rec["y"]["spec_mean_settling_time"]
    r = CliRunner().invoke(cli, ["synth-imc", str(mp), "--settling-time", "0.002", "-o", str(cp), "--spec-filters"])
    assert r.exit_code == 0, r.output
    assert "its filter is designed for" not in r.output
    assert "at_limits" not in json.loads(cp.read_text())["design"]
