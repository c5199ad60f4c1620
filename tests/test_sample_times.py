"""One function decides a model's sample time; every section's delay counts samples at its own rate.

A hysteresis recorded at 0.1 ms with a 4-sample (0.4 ms) delay and steps recorded at 0.2 ms: the design
and the validation plant at 0.2 ms must both use a 2-sample delay (0.4 ms), not 4 samples (0.8 ms).
"""

from __future__ import annotations

import warnings

import pytest

from piezo_ident.control.imc import synthesize_controller
from piezo_ident.errors import ModelError
from piezo_ident.io.modelfile import (delay_in_samples, hysteresis_delay_s, model_sample_time,
                                      section_sample_time)
from piezo_ident.simulate.plant import Cantilever, paper_cantilever
from piezo_ident.simulate.validate import build_plant


def mixed_rate_model(delay_samples: int = 4) -> dict:
    """The paper's device with both hysteresis sections fitted from a 0.1 ms sine, the rest at 0.2 ms."""
    model = paper_cantilever(2e-4).to_model()
    for ax in ("y", "z"):
        sec = model["axes"][ax]
        sec["hysteresis"]["delay_samples"] = delay_samples
        sec["hysteresis"]["sample_time"] = 1e-4
        sec["dynamics"]["sample_time"] = 2e-4
    return model


def test_section_sample_time_reads_validates_and_is_none_when_absent():
    assert section_sample_time({"sample_time": 2e-4}) == 2e-4
    assert section_sample_time({}) is None
    assert section_sample_time(None) is None
    for bad in (0, -1e-4, "fast", True, float("inf")):
        with pytest.raises(ModelError, match="sample_time"):
            section_sample_time({"sample_time": bad}, "axes.y.dynamics")


def test_the_model_sample_time_is_the_sensor_then_dynamics_and_axes_must_agree():
    model = mixed_rate_model()
    assert model_sample_time(model) == 2e-4          # sensor section of the truth file
    for ax in ("y", "z"):
        del model["axes"][ax]["sensor"]
    assert model_sample_time(model) == 2e-4          # dynamics, not the 0.1 ms hysteresis
    model["axes"]["z"]["dynamics"]["sample_time"] = 5e-4
    with pytest.raises(ModelError, match="different sample times"):
        model_sample_time(model)


def test_a_delay_counts_samples_of_its_own_recording():
    sec = {"delay_samples": 4, "sample_time": 1e-4}
    assert hysteresis_delay_s(sec, 2e-4) == pytest.approx(4e-4)
    assert hysteresis_delay_s({"delay_samples": 4}, 2e-4) == pytest.approx(8e-4)   # no own rate: the default
    assert hysteresis_delay_s({}, None) == 0.0
    assert delay_in_samples(4e-4, 2e-4) == (2, pytest.approx(2.0))
    with pytest.raises(ModelError, match="no sample time"):
        hysteresis_delay_s({"delay_samples": 3}, None)


def test_design_and_validation_plant_use_the_delay_in_seconds():
    model = mixed_rate_model(4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        syn = synthesize_controller(model, 0.02)
    assert syn.controller.sample_time_s == pytest.approx(2e-4)
    for ax in ("y", "z"):
        assert syn.designs[ax].delay_samples == 2
    plant = build_plant(model, 2e-4)
    for path in plant.paths.values():
        if path.hysteresis.delay_samples:
            assert path.hysteresis.delay_samples == 2
    assert Cantilever.from_model(model).direct("y").hysteresis.delay_samples == 2


def test_a_delay_that_is_not_whole_samples_at_the_loop_rate_is_a_warning():
    model = mixed_rate_model(3)                      # 0.3 ms at 0.2 ms = 1.5 samples
    with pytest.warns(Warning, match="1.5 samples"):
        synthesize_controller(model, 0.02)
