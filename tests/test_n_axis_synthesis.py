"""synth-imc for any number of named axes: one stack, a three-axis stage with six coupling paths."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main as cli
from piezo_ident.control.controller import Controller, load_controller
from piezo_ident.control.imc import synthesize_controller
from piezo_ident.control.imc.coupling import linear_loop

from _n_axis_devices import single_stack, three_axis_stage


def _synth(model, spec, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return synthesize_controller(model, spec, **kw)


def test_one_axis_model_gets_a_one_axis_controller():
    res = _synth(single_stack(), 0.01)
    assert list(res.controller.axes) == ["x"]
    assert res.controller.version == 1 and res.coupling is None
    d = res.designs["x"]
    # the nominal loop settles at the spec to one sample of 0.1 ms
    assert abs(d.nominal.settling_time_s - 0.01) <= 1e-4
    assert d.nominal.overshoot <= 0.05


def test_three_axes_get_the_3x3_imc_with_every_cross_term():
    res = _synth(three_axis_stage(), 0.02)
    c = res.controller
    assert list(c.axes) == ["x", "y", "z"] and c.version == 2
    # every identified path has its cross term, keyed by the axis it comes from
    assert {(a, o) for a, ax in c.axes.items() for o in ax.cross} == \
        {(o, i) for (i, o) in res.coupling.paths}
    assert len(res.coupling.paths) == 6
    for d in res.designs.values():
        assert abs(d.nominal.settling_time_s - 0.02) <= 2e-4


def test_3x3_cross_terms_cancel_the_linearised_coupling():
    res = _synth(three_axis_stage(), 0.02)
    dec = _synth(three_axis_stage(), 0.02, decouple="off")
    for ax in "xyz":
        # cross terms take the coupling from a few % down below 0.1 % of the step (linearised model)
        assert res.coupling.predicted[ax] < 1e-3
        assert dec.coupling.predicted_decentralised[ax] > 0.01
        assert res.coupling.predicted[ax] < 0.05 * res.coupling.predicted_decentralised[ax]
    assert dec.controller.version == 1


def test_3x3_static_gain_is_the_identity():
    """G^(1) Q(1) = I over the three axes: no static error and no static coupling (integral action)."""
    res = _synth(three_axis_stage(), 0.02)
    q = res.coupling.mimo.controller_tfs()
    g = {(a, a): d.internal_model for a, d in res.designs.items()}
    g.update({(a, o): p.internal_model for (o, a), p in res.coupling.paths.items()})
    n = 2000
    for a in "xyz":
        r = {x: np.full(n, 1.0 if x == a else 0.0) for x in "xyz"}
        y = linear_loop(q, g, g, r, axes=("x", "y", "z"))
        for o in "xyz":
            assert y[o][-1] == pytest.approx(1.0 if o == a else 0.0, abs=1e-9)


def test_controller_file_round_trips_for_three_axes(tmp_path):
    res = _synth(three_axis_stage(), 0.02)
    path = tmp_path / "c.json"
    from piezo_ident.control.controller import save_controller

    save_controller(res.controller, path)
    back = load_controller(path)
    assert list(back.axes) == ["x", "y", "z"]
    assert sorted(back.axes["x"].cross) == ["y", "z"]
    assert isinstance(back, Controller)


@pytest.mark.parametrize("make,spec,axes", [(single_stack, "0.01", ["x"]), (three_axis_stage, "0.02", ["x", "y", "z"])])
def test_cli_designs_every_axis_of_the_model(tmp_path, make, spec, axes):
    m = tmp_path / "model.json"
    m.write_text(json.dumps(make()))
    out = tmp_path / "c.json"
    r = CliRunner().invoke(cli, ["synth-imc", str(m), "--settling-time", spec, "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert list(s["axes"]) == axes
    assert list(json.loads(out.read_text())["axes"]) == axes


def test_paper_model_without_z_gets_a_y_controller(tmp_path):
    """The paper's model with axis z removed is a one-axis model now (was 'no axis z'); y's coupling from z is
    left out with the axis."""
    from piezo_ident.simulate.plant import paper_cantilever

    doc = paper_cantilever().to_model()
    del doc["axes"]["z"]
    res = _synth(doc, 0.02)
    assert list(res.controller.axes) == ["y"] and res.coupling is None
