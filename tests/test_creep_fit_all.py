"""fit-all on a recorded plan with the step-hold record, on a device creeping 1 % of the step per decade."""

import warnings

import numpy as np
import pytest

from piezo_ident.identify.fit_all import fit_plan
from piezo_ident.identify.plan import write_experiment_plan
from piezo_ident.io.plan import load_experiment, read_plan, write_outputs
from piezo_ident.models.creep import per_decade
from piezo_ident.simulate.plan import simulate_plan
from piezo_ident.simulate.plant import paper_cantilever


@pytest.mark.slow
def test_fit_all_fits_the_creep_and_refits_the_hysteresis_with_it(tmp_path):
    ts, truth = 1e-3, per_decade(0.01)
    plan_dir = tmp_path / "plan"
    write_experiment_plan(plan_dir, sample_time_s=ts, creep=True)
    simulate_plan(plan_dir, paper_cantilever(ts), np.random.default_rng(5))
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
        # 44 nm with creep, 64-68 nm without, at 20 nm of noise: the whole chain's step fit of D(s) (0.3 s holds)
        # has taken the fastest creep as a pole-zero pair near 5 rad/s, which the creep fit cannot undo; with the
        # true D(s) the same sweep is predicted within 22 nm (tests/test_creep_joint.py)
        assert rms["with_creep"] <= 2.5 * 0.02 and rms["fast_model_alone"] > 1.3 * rms["with_creep"], rms
