"""Coupling (issue 5): the validation plant carries the model's cross paths, and the IMC loop rejects them."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.simulate.plant import paper_cantilever
from piezo_ident.simulate.validate import build_plant, validate_controller

SEGMENT_S = 0.1


@pytest.fixture(scope="module")
def setup():
    from piezo_ident.control.imc import synthesize_controller

    truth = paper_cantilever()
    model = truth.to_model()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        # the decentralised controller, which rejects the coupling as a disturbance (the 2x2 IMC that cancels it
        # is tests/test_mimo_design.py)
        ctrl = synthesize_controller(model, 0.02, decouple="off").controller
    coupled = validate_controller(ctrl, model, rng=np.random.default_rng(0), segment_s=SEGMENT_S)
    uncoupled_model = json.loads(json.dumps(model))
    for ax in ("y", "z"):
        del uncoupled_model["axes"][ax]["coupling"]
    uncoupled = validate_controller(ctrl, uncoupled_model, rng=np.random.default_rng(0), segment_s=SEGMENT_S)
    return truth, model, ctrl, coupled, uncoupled


def test_validation_plant_carries_the_models_coupling_paths(setup):
    truth, model, *_ = setup
    plant = build_plant(model, truth.sample_time_s)
    assert set(plant.paths) == {("y", "y"), ("z", "z"), ("y", "z"), ("z", "y")}
    for key, path in truth.paths.items():
        np.testing.assert_array_equal(plant.paths[key].hysteresis.weights, path.hysteresis.weights)
        np.testing.assert_allclose(plant.paths[key].dynamics.poles, path.dynamics.poles)
    # the sensor of the model: noise and quantisation
    assert plant.noise_std_um == {"y": 0.02, "z": 0.02} and plant.quantum_um == 0.01


def test_validate_measures_the_coupling_of_the_true_plant(setup):
    *_, coupled, uncoupled = setup
    for ax in ("y", "z"):
        with_c = coupled.axes[ax].coupling_peak_um
        without = uncoupled.axes[ax].coupling_peak_um
        # the cross path moves the other axis by a tenth of a micrometre or more; without it only the
        # sensor noise fed back through the loop moves it (nm)
        assert with_c > 0.1, (ax, with_c)
        assert with_c > 10 * without, (ax, with_c, without)
    assert coupled.to_dict()["coupling_paths"] == ["y->z", "z->y"]
    assert uncoupled.to_dict()["coupling_paths"] == []


def test_imc_loop_rejects_the_coupling(setup):
    truth, _, _, coupled, _ = setup
    for step_ax, other in (("y", "z"), ("z", "y")):
        exp = coupled.experiments[f"step_{step_ax}"]
        m = coupled.metrics[f"step_{step_ax}"][0]
        # open loop, the cross path would leave this static deflection on the other axis at the final voltage
        u_final = exp.result.u[step_ax][-1]
        cross = truth.paths[(step_ax, other)].hysteresis.output(exp.result.u[step_ax])[-1]
        assert u_final > 1.0 and cross > 0.2
        # closed loop, the static coupling is within the sensor noise (0.02 µm) and far below the open-loop value
        assert abs(m.static_coupling_um) < 0.02, m
        assert abs(m.static_coupling_um) < 0.1 * cross
        # and the peak is a fraction of the open-loop coupling: the loop rejects it while it builds up
        assert m.coupling_peak_um < cross
