"""Hysteresis with creep, held out: the check sweep of a creeping device predicted within twice the noise."""

import warnings

import numpy as np
import pytest

from piezo_ident.identify.creep import HoldRecord, fit_creep
from piezo_ident.identify.creep_joint import held_out_rms, predict, refit_weights
from piezo_ident.identify.hysteresis.pifit import fit_hysteresis
from piezo_ident.identify.plan import design_plan
from piezo_ident.models.creep import per_decade
from piezo_ident.simulate.plant import paper_cantilever

TS = 1e-3
NOISE_UM = 0.02


@pytest.mark.slow
def test_held_out_sweep_predicted_within_twice_the_noise_with_creep_in_the_model():
    plan = design_plan(sample_time_s=TS, creep=True)
    dev, truth = paper_cantilever(TS), per_decade(0.01)
    rng = np.random.default_rng(0)
    exps = {e.kind: e for e in plan.experiments if e.axis == "y"}

    def measured(kind):
        u = exps[kind].inputs
        return u, truth.simulate(dev.simulate(u)["y"], TS) + rng.normal(0.0, NOISE_UM, u["y"].size)

    (uh, yh), (uc, yc), (uk, yk) = measured("hysteresis"), measured("hysteresis_check"), measured("creep")
    d = dev.direct("y").dynamics
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        h0 = fit_hysteresis(uh["y"], yh, TS, dynamics=d).model
    cz = dev.paths[("z", "y")]
    fast = predict(h0, d, None, uk["y"], TS) + predict(cz.hysteresis, cz.dynamics, None, uk["z"], TS)
    fit = fit_creep([HoldRecord("creep_holds", fast, yk, TS)])
    assert fit.repeatable, fit.conclusion
    assert abs(fit.total - truth.weights.sum()) <= 3 * fit.total_std
    h = refit_weights(h0, d, fit.creep, uh["y"], yh, TS)
    with_creep = held_out_rms(h, d, fit.creep, uc["y"], yc, TS)
    alone = held_out_rms(h0, d, None, uc["y"], yc, TS)
    assert with_creep <= 2 * NOISE_UM
    assert alone > with_creep * 1.5
