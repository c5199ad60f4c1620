"""The creep figure is drawn for a creeping hold and for a wandering one."""

import numpy as np

from piezo_ident.identify.creep import fit_creep
from piezo_ident.models.creep import per_decade
from piezo_ident.report.creep import plot_creep_hold
from test_creep_fit import fast, record


def test_creep_hold_figure(tmp_path):
    for name, rec in (("creep", record(fast(), per_decade(0.01))), ("wander", record(fast(), None, wander_um=0.3))):
        fit = fit_creep([rec])
        out = plot_creep_hold(rec, fit, tmp_path / f"{name}.png")
        assert out.stat().st_size > 10_000
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_draws_the_creep_figure_of_a_plan_with_holds(tmp_path):
    from types import SimpleNamespace

    from piezo_ident.identify.plan import design_plan
    from piezo_ident.report.creep import creep_figures
    from piezo_ident.simulate.plant import paper_cantilever

    plan = design_plan(creep=True, sample_time_s=1e-3)
    dev = paper_cantilever(1e-3)
    e = [x for x in plan.experiments if x.kind == "creep"][0]
    y = dev.simulate(e.inputs)
    rec = {**{f"u_{a}": e.inputs[a] for a in ("y", "z")},
           **{a: per_decade(0.01).simulate(y[a], 1e-3) + np.random.default_rng(0).normal(0, 0.02, y[a].size)
              for a in ("y", "z")}}
    figs = creep_figures(SimpleNamespace(plan=plan, recordings={e.file: rec}), dev, tmp_path)
    assert [p.name for p, _ in figs] == ["creep_y.png", "creep_z.png"]
    # a model that kept a creep for y: that one is drawn (fit_with_creep), z's fitted from the record
    model = {"axes": {"y": {"creep": per_decade(0.01).to_dict()}, "z": {}}}
    out = tmp_path / "with_model"
    out.mkdir()
    figs = creep_figures(SimpleNamespace(plan=plan, recordings={e.file: rec}, model=model), dev, out)
    assert [p.name for p, _ in figs] == ["creep_y.png", "creep_z.png"]
    assert creep_figures(SimpleNamespace(plan=design_plan(sample_time_s=1e-3), recordings={}), dev, tmp_path) == []


def test_the_figure_draws_the_creep_the_model_kept():
    # the model's creep against the record: offset, drift and fast scale refitted, the creep's lags fixed
    from piezo_ident.identify.creep import fit_with_creep
    from piezo_ident.models.creep import Creep

    truth = per_decade(0.01)
    rec = record(fast(), truth)
    kept = fit_with_creep(rec, Creep.from_dict(truth.to_dict()), "kept")
    none = fit_with_creep(rec, Creep(truth.time_constants_s, np.zeros(truth.weights.size)), "none")
    # block means of 10 samples of 20 nm white noise: 6.3 nm; the creep left out: far more
    assert kept.repeatable and kept.total == truth.weights.sum() and kept.wander_um <= 0.008
    assert none.wander_um > 5 * kept.wander_um
    assert abs(kept.fast_scale - 1.0) < 1e-3 and abs(kept.drift_um_per_s[rec.name]) < 1e-3
