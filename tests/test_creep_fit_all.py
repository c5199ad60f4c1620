"""fit-all on a recorded plan with the step-hold record, on a device creeping 1 % of the step per decade."""

import warnings

import numpy as np
import pytest

from piezo_ident.identify.fit_all import fit_plan
from piezo_ident.identify.plan import write_experiment_plan
from piezo_ident.io.plan import load_experiment, read_plan, write_outputs
from piezo_ident.identify.creep_joint import held_out_rms
from piezo_ident.identify.creep_pairs import creep_in_dynamics
from piezo_ident.models.creep import Creep, per_decade
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.plan import simulate_plan
from piezo_ident.simulate.plant import paper_cantilever


@pytest.mark.slow
def test_fit_all_fits_the_creep_and_refits_the_hysteresis_with_it(tmp_path):
    ts, truth = 1e-3, per_decade(0.01)
    plan_dir = tmp_path / "plan"
    write_experiment_plan(plan_dir, sample_time_s=ts, creep=True)
    dev = paper_cantilever(ts)
    noise = float(dev.noise_std_um["y"])
    assert noise == pytest.approx(0.02)
    simulate_plan(plan_dir, dev, np.random.default_rng(5))
    # the creep in series after the sensor's noise: the noise passes C too (3.5 % more of it, low-passed)
    plan = read_plan(plan_dir)
    for e in plan.experiments:
        rec = load_experiment(plan_dir, plan, e)
        write_outputs(plan_dir / e.file, {a: truth.simulate(rec[a], ts) for a in ("y", "z")})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = fit_plan(plan_dir, tmp_path / "model.json", workers=1)
    for a in ("y", "z"):
        sec, done = fit.model["axes"][a].get("creep"), fit.model["axes"][a]["creep_fit"]
        assert sec is not None, done["conclusion"]
        assert abs(sum(sec["weights"]) - truth.weights.sum()) <= 3 * sec["total_std"]
        rms = done["held_out_rms_um"]
        # the held-out sweep within twice the noise (20 nm): 20.1-20.6 nm measured (seed 5), against 64-68 nm for
        # the fast model alone; it was 44 nm when only the weights were refitted (the radii kept the creep's bend)
        assert rms["with_creep"] <= 2 * noise and rms["fast_model_alone"] > 2 * rms["with_creep"], rms
        assert set(done["hysteresis_refitted_with_creep"]) == {a, f"{'z' if a == 'y' else 'y'}->{a}"}
        # the step fit's D(s) took the fastest creep (0.1 s and 0.32 s lags: 1 %) as a slow pair (1.1 % measured),
        # moved into the creep: the creep's total is then 3.8 % +- 1.0 % (y) and 4.0 % +- 0.4 % (z) for 3.5 %
        moved = done["dynamics_pairs_moved"][a]
        assert 0.005 <= moved["share"] <= 0.02, moved
        assert creep_in_dynamics(fit.model["axes"][a]["dynamics"]) is None
        assert fit.model["axes"][a]["dynamics"]["creep_pairs_moved"]["share"] == moved["share"]
    # a sweep after a hold: 20 s at 60 % of the range, then the check sweep, predicted from the record's start
    # (the hold's creep goes on under the sweep), a record the fit never saw
    check = next(e for e in plan.experiments if e.kind == "hysteresis_check" and e.axis == "y")
    sweep = np.asarray(load_experiment(plan_dir, plan, check)["u_y"], float)
    n_hold = int(round(20.0 / ts))
    u = {"y": np.r_[np.full(n_hold, 6.0), sweep], "z": np.zeros(n_hold + sweep.size)}
    y = truth.simulate(dev.simulate(u, np.random.default_rng(11))["y"], ts)
    sec = fit.model["axes"]["y"]
    h, d = PIModel.from_dict(sec["hysteresis"]), Dynamics.from_dict(sec["dynamics"])
    after = held_out_rms(h, d, Creep.from_dict(sec["creep"]), u["y"], y, ts)
    without = held_out_rms(h, d, None, u["y"], y, ts)
    # measured 24.6 nm, 179 nm with the model's creep left out (the true model: 22 nm)
    assert after <= 2 * noise and without > 2 * after, (after, without)
