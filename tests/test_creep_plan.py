"""The plan's step-hold record for creep, its rig time and accuracy, and the creep fit from it (fit-all's step)."""

import numpy as np
import pytest

from piezo_ident.identify.creep import fit_plan_creep
from piezo_ident.identify.plan import design_plan
from piezo_ident.models.creep import per_decade
from piezo_ident.simulate.plant import paper_cantilever


def test_plan_with_creep_holds_stays_within_four_minutes_and_states_its_accuracy():
    plan = design_plan(creep=True)
    assert plan.total_duration_s <= 240.0
    exp = [e for e in plan.experiments if e.kind == "creep"]
    assert len(exp) == 1 and exp[0].fits == ("axes.y.creep", "axes.z.creep")
    d = exp[0].details
    assert len(d["accuracy"]["weights_std"]) == 7 and d["accuracy"]["total_std"] < 1e-3
    assert "trade_off" in d and "twice" in d["trade_off"]
    u = exp[0].inputs["y"]
    steps = np.diff(u)[np.abs(np.diff(u)) > 0]
    assert np.any(steps > 0) and np.any(steps < 0) and len(set(np.round(np.abs(steps), 3))) >= 3
    assert u[0] == u[-1] == 0.0 and np.all(u[: int(1.9 / plan.sample_time_s)] == 0.0)
    assert design_plan().total_duration_s == pytest.approx(135.0)


def _recordings(plan, creep, seed=0):
    rng = np.random.default_rng(seed)
    dev = paper_cantilever(plan.sample_time_s)
    exp = [e for e in plan.experiments if e.kind == "creep"][0]
    u = {a: exp.inputs[a] for a in ("y", "z")}
    x = dev.simulate(u)
    sig = {f"u_{a}": u[a] for a in u}
    for a in ("y", "z"):
        y = creep.simulate(x[a], plan.sample_time_s) if creep is not None else x[a]
        sig[a] = y + rng.normal(0.0, 0.02, y.size)
    return dev, {exp.file: sig}


@pytest.mark.slow
@pytest.mark.parametrize("creeping", [True, False])
def test_fit_plan_creep_finds_the_creep_of_a_creeping_device_and_none_where_there_is_none(creeping):
    plan = design_plan(creep=True, sample_time_s=1e-3)
    truth = per_decade(0.01) if creeping else None
    dev, recs = _recordings(plan, truth)
    doc = dev.to_model()
    lines = fit_plan_creep(doc, plan, recs)
    assert len(lines) >= 2
    for a in ("y", "z"):
        fit = doc["axes"][a]["creep_fit"]
        if creeping:
            sec = doc["axes"][a]["creep"]
            # the coupling's share (a few % of the range) is attributed to the direct path: 5 % of the total
            assert sec["static_factor"] - 1 == pytest.approx(truth.weights.sum(), rel=0.05)
        else:
            assert "creep" not in doc["axes"][a], fit["conclusion"]
            assert "no significant creep" in fit["conclusion"]


def test_excite_creep_writes_the_hold_record(tmp_path):
    import json

    from click.testing import CliRunner

    from piezo_ident.cli.main import main as cli

    res = CliRunner().invoke(cli, ["excite", "-o", str(tmp_path / "plan"), "--sample-time", "0.001", "--creep",
                                   "--duration", "short"])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "plan" / "plan.json").read_text())
    assert [e["file"] for e in doc["experiments"] if e.get("kind") == "creep"] == ["creep_holds.csv"]
    assert "creep_holds.csv" in res.output


def test_plan_json_says_the_creep_trade_off_with_and_without_holds(tmp_path):
    from piezo_ident.identify.plan import design_plan

    without, with_holds = design_plan(), design_plan(creep=True)
    per_axis = sum(e.duration_s for e in without.experiments) / len(without.axes)
    text = without.design["creep_trade_off"]
    assert "no step holds" in text and "--creep" in text and f"{per_axis:.0f} s" in text
    text = with_holds.design["creep_trade_off"]
    holds = next(e for e in with_holds.experiments if e.kind == "creep").duration_s
    assert "included" in text and f"{holds:g} s" in text and f"{per_axis:.0f} s per axis" in text
