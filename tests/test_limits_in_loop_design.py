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
