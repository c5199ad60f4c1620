"""validate on devices as real recordings give them: a falling characteristic, a sensor offset, a unipolar amplifier."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.simulate.plant import Cantilever, PlantPath, paper_cantilever
from piezo_ident.simulate.experiments import reachable_um, rest_um, step_amplitudes
from piezo_ident.simulate.validate import validate_controller

SPEC_S = 0.02
SEGMENT_S = 0.1


def _plant(sign: float = 1.0, offset: float = 0.0) -> Cantilever:
    base = paper_cantilever()
    paths = dict(base.paths)
    for ax in ("y", "z"):
        h = base.direct(ax).hysteresis
        paths[(ax, ax)] = PlantPath(type(h)(h.radii, sign * h.weights, offset=offset), base.direct(ax).dynamics)
    return Cantilever(paths=paths)


def _validate(plant: Cantilever):
    from piezo_ident.control.imc import synthesize_controller

    model = plant.to_model()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        ctrl = synthesize_controller(model, SPEC_S).controller
        return validate_controller(ctrl, model, segment_s=SEGMENT_S)


def test_reach_and_steps_are_relative_to_rest_and_signed():
    rising, falling, offset = _plant(), _plant(-1.0), _plant(offset=-100.0)
    assert rest_um(offset) == {"y": -100.0, "z": -100.0}
    assert reachable_um(offset, "y") == pytest.approx(reachable_um(rising, "y"), rel=1e-12)
    assert reachable_um(falling, "y") == pytest.approx(-reachable_um(rising, "y"), rel=1e-12)
    # a sensor offset used to make validate refuse: "axis y of the plant does not move at its upper voltage limit"
    assert step_amplitudes(offset) == step_amplitudes(rising) == {"y": 23.0, "z": 11.0}
    assert step_amplitudes(falling) == {"y": -23.0, "z": -11.0}


def test_falling_device_is_validated_like_the_rising_one():
    # the loop is odd in the hysteresis: negated plant -> negated steps, same settling (within one
    # sample: the same sensor noise is added, not negated).  It used to be refused ("does not move").
    up, down = _validate(_plant()), _validate(_plant(-1.0))
    ts = paper_cantilever().sample_time_s
    for ax in ("y", "z"):
        assert down.axes[ax].step_um == pytest.approx(-up.axes[ax].step_um, rel=1e-12)
        assert abs(down.axes[ax].settling_time_s - up.axes[ax].settling_time_s) <= ts * 1.0001
        assert abs(down.axes[ax].static_error_um) < 0.05
    assert down.passed and up.passed


def test_references_start_at_the_rest_deflection():
    from piezo_ident.simulate.experiments import step_experiment
    from piezo_ident.control.imc import synthesize_controller

    plant = _plant(offset=-100.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        ctrl = synthesize_controller(plant.to_model(), SPEC_S).controller
    exp = step_experiment(ctrl, plant, "y", 23.0, duration_s=0.05, step_time_s=0.01)
    r = exp.result.r
    assert r["y"][0] == r["z"][0] == -100.0
    assert r["y"][-1] == pytest.approx(-77.0)


def test_sensor_offset_starts_bumplessly_and_validates_like_no_offset():
    # the compensator inverted the untared model: with a -100 µm offset the loop's first sample
    # (v = 0) asked 32 V and the 23 µm y step settled in 67 ms instead of 20 ms
    from piezo_ident.control.imc import synthesize_controller
    from piezo_ident.simulate.experiments import step_experiment

    plant = _plant(offset=-100.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        ctrl = synthesize_controller(plant.to_model(), SPEC_S).controller
    for ax in ("y", "z"):
        assert abs(float(ctrl.axes[ax].compensator.output(np.array([0.0]))[0])) < 1e-9   # v = 0 asks 0 V
    exp = step_experiment(ctrl, plant, "y", 23.0, duration_s=0.05, step_time_s=0.01)
    k0 = int(round(0.01 / plant.sample_time_s))
    assert np.max(np.abs(exp.result.u["y"][:k0])) < 0.05          # at rest before the step: no kick
    with_offset, without = _validate(plant), _validate(_plant())
    assert with_offset.passed and without.passed
    ts = plant.sample_time_s
    for ax in ("y", "z"):
        assert abs(with_offset.axes[ax].settling_time_s - without.axes[ax].settling_time_s) <= ts * 1.0001
        assert abs(with_offset.axes[ax].static_error_um) < 0.05


def test_pi_model_at_rest():
    from piezo_ident.models.hysteresis import PIModel

    h = PIModel(radii=[0.0, 1.0, 2.5], weights=[2.0, 0.6, 0.4], initial_state=[5.0, 4.0, 2.5])
    r = h.at_rest(0.0)
    np.testing.assert_array_equal(r.initial_state, [0.0, 1.0, 2.5])
    # resting there changes nothing: the first output at 0 V is the same
    assert r.output(np.zeros(3))[0] == h.output(np.zeros(3))[0]
    np.testing.assert_array_equal(r.at_rest(0.0).initial_state, r.initial_state)


def test_validation_starts_with_the_actuator_resting_at_0_v():
    # a model fitted on a sine that began at 5 V keeps that first state: the plant used to start there with
    # D at rest on its output while U = 0, an 11.8 µm kick at k = 0 that was then read as "coupling"
    from piezo_ident.models.hysteresis import PIModel
    from piezo_ident.control.imc import synthesize_controller
    from piezo_ident.simulate.experiments import step_experiment
    from piezo_ident.simulate.validate import build_plant

    model = _plant().to_model()
    for ax in ("y", "z"):
        h = PIModel.from_dict(model["axes"][ax]["hysteresis"])
        model["axes"][ax]["hysteresis"]["initial_state"] = [5.0] * h.n_operators   # resting at 5 V
    plant = build_plant(model, paper_cantilever().sample_time_s)
    for _, _, path in plant.path_list():
        np.testing.assert_array_equal(path.hysteresis.initial_state, path.hysteresis.at_rest(0.0).initial_state)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        ctrl = synthesize_controller(model, SPEC_S).controller
    exp = step_experiment(ctrl, plant, "y", 23.0, duration_s=0.05, step_time_s=0.01)
    assert abs(exp.result.y_true["z"][0] - exp.result.r["z"][0]) < 0.05


def _unipolar_plant() -> Cantilever:
    """The paper's device behind a 0..100 V amplifier: every path's hysteresis stretched 10x in voltage."""
    from piezo_ident.models.hysteresis import PIModel

    base = paper_cantilever()
    paths = {k: PlantPath(PIModel(radii=10.0 * p.hysteresis.radii, weights=p.hysteresis.weights / 10.0), p.dynamics)
             for k, p in base.paths.items()}
    return Cantilever(paths=paths, voltage_limits_v=(0.0, 100.0))


def test_operating_voltage():
    from piezo_ident.io.modelfile import operating_voltage

    assert operating_voltage((-10.0, 10.0)) == 0.0
    assert operating_voltage((-5.0, 15.0)) == 0.0        # 0 V in the middle half of the range
    assert operating_voltage((0.0, 100.0)) == 50.0
    assert operating_voltage((-20.0, 150.0)) == 65.0
    assert operating_voltage((-2.0, 100.0)) == 49.0


def test_unipolar_amplifier_works_around_the_middle_of_its_range():
    # at 0 V a 0..100 V stack cannot move down: resting there, the series experiment held an axis at 0 V
    # against the other's coupling and left static errors of 1.5-18 um; the controller now starts at,
    # and the experiments step from, the operating point at 50 V (mid-range, where 0 V is for +-10 V)
    from piezo_ident.control.imc import synthesize_controller

    plant = _unipolar_plant()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        ctrl = synthesize_controller(plant.to_model(), SPEC_S).controller
    for ax in ("y", "z"):
        assert float(ctrl.axes[ax].compensator.output(np.array([0.0]))[0]) == pytest.approx(50.0, abs=1e-9)
    assert rest_um(plant)["y"] == pytest.approx(float(plant.direct("y").hysteresis.output(np.array([50.0]))[0]) +
                                                float(plant.paths[("z", "y")].hysteresis.output(np.array([50.0]))[0]))
    unipolar, bipolar = _validate(plant), _validate(paper_cantilever())
    assert unipolar.passed, [a.__dict__ for a in unipolar.axes.values()]
    ts = plant.sample_time_s
    for ax in ("y", "z"):
        assert abs(unipolar.axes[ax].settling_time_s - bipolar.axes[ax].settling_time_s) <= 2 * ts * 1.0001
        assert abs(unipolar.axes[ax].static_error_um) < 0.05
