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
    assert creep_figures(SimpleNamespace(plan=design_plan(sample_time_s=1e-3), recordings={}), dev, tmp_path) == []
