"""The default plan identifies the device (issue #14): played on simulated devices, fitted by fit-all.

For the embedded device and three made-up ones (other poles and zeros; 8 % cross coupling; a lightly damped
mode, three poles) the default plan is played (:func:`simulate_plan`), every path fitted from its files by
:func:`~piezo_ident.identify.fit_all.fit_plan` (``piezo-ident fit-all``), and

- every pole of D(s) lies within two of its stated standard deviations of the true pole (real and imaginary
  part; a 95 % event each when the deviations are right: over 20 seeds 85-95 % of the embedded device's poles
  were, see the report of issue #14);
- the held-out static map (the fitted PI model on the held-out sweep against the device's true hysteresis
  output) is within 0.05 % of the output range, RMS; its maximum within 0.1 %;
- the controller synthesised from the fitted model (20 ms spec; what synth-imc designs by default: the 2x2
  IMC, its cross terms cancelling the fitted coupling paths) meets the spec within 10 % on the true device
  wherever the controller synthesised from the true model does, and is never more than 1 ms slower than that
  one;
- the coupling on the true device is within issue #13's target (0.3 % of the step on both axes, measured on
  the noise-free deflection) with that controller;
- a unipolar plan (``--voltage-limits 0 100``) on a unipolar device is fitted and controlled the same way;
- a device behind an input delay (2.6 samples on every path): the model carries a delay on every path and the
  controller meets the spec and the coupling target on the true device.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from _plan_devices import DEVICES, delayed, unipolar
from piezo_ident.control.imc import synthesize_controller
from piezo_ident.identify.fit_all import fit_plan
from piezo_ident.identify.plan import design_plan
from piezo_ident.io.plan import write_plan
from piezo_ident.simulate.plan import simulate_plan, static_map_error
from piezo_ident.simulate.validate import validate_controller

pytestmark = pytest.mark.slow
SPEC_S = 0.02


def _validate(model: dict, truth: dict):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # the voltage-demand warnings of a full-range step
        # synth-imc's default: the 2x2 IMC when the model has coupling paths (fit-all fits them)
        ctrl = synthesize_controller(model, SPEC_S).controller
        return validate_controller(ctrl, truth, rng=np.random.default_rng(0))


@pytest.fixture(scope="module", params=sorted(DEVICES))
def identified(request, tmp_path_factory):
    name = request.param
    device = DEVICES[name]()
    work = tmp_path_factory.mktemp(name)
    plan = design_plan()
    write_plan(plan, work / "plan")
    sim = simulate_plan(work / "plan", device, np.random.default_rng(0))
    fits = fit_plan(work / "plan", work / "model.json")
    return name, device, plan, sim, fits


def test_every_pole_is_within_two_standard_deviations(identified):
    name, device, _, _, fits = identified
    for ax in "yz":
        fitter = fits.dynamics[(ax, ax)].fitter
        true = device.paths[(ax, ax)].dynamics.poles
        assert len(fitter.poles_std_) == len(true), (name, ax, fitter.dynamics_.poles)
        for ru in fitter.poles_std_:
            p = min(true, key=lambda q: abs(q - ru.value))
            assert abs(ru.value.real - p.real) <= 2 * ru.std_re, (name, ax, ru, p)
            assert abs(ru.value.imag - p.imag) <= max(2 * ru.std_im, 1e-9 * abs(p)), (name, ax, ru, p)
            assert ru.relative_std < 0.1, (name, ax, ru)              # and determined, not merely wide


def test_the_held_out_static_map_is_within_half_a_permille_of_the_range(identified):
    name, _, plan, sim, fits = identified
    for ax in "yz":
        err = static_map_error(fits, sim, (ax, ax))
        assert err["rms_pct"] <= 0.05 and err["max_pct"] <= 0.1, (name, ax, err)
        # against the noisy held-out recording: the sensor noise (20 nm) and nothing more
        val = fits.hysteresis[(ax, ax)].section["validation"]
        assert val["rms_error_um"] <= 1.1 * np.hypot(0.02, 0.01 / np.sqrt(12)), (name, ax, val)


def test_the_controller_from_the_fitted_model_does_what_the_true_model_s_does(identified):
    name, device, _, _, fits = identified
    truth = device.to_model()
    fitted, reference = _validate(fits.model, truth), _validate(truth, truth)
    for ax in "yz":
        f, r = fitted.axes[ax], reference.axes[ax]
        assert f.settling_time_s <= 1.1 * SPEC_S + 1e-4, (name, ax, f)      # the single step: half a sample
        assert f.worst_settling_time_s <= r.worst_settling_time_s + 1e-3, (name, ax, f, r)
    if reference.passed:
        assert fitted.passed, (name, fitted.reasons)


def test_the_coupling_is_within_the_mimo_target(identified):
    name, device, _, _, fits = identified
    fitted = _validate(fits.model, device.to_model())
    assert fitted.decoupled, name                              # the 2x2 IMC: cross terms from the fitted paths
    for ax in "yz":
        # the true deflection (noise-free) of the other axis, its peak over the step
        assert fitted.axes[ax].coupling_peak_ratio <= 0.003, (name, ax, fitted.axes[ax].coupling_peak_ratio)


def test_the_cross_paths_are_identified_too(identified):
    name, device, _, sim, fits = identified
    noise = np.hypot(0.02, 0.01 / np.sqrt(12))
    for path in (("y", "z"), ("z", "y")):
        err = static_map_error(fits, sim, path)
        assert err["rms_pct"] <= 0.05, (name, path, err)     # of the output's range, like the direct paths
        step = fits.dynamics[path].fitter
        # a cross path is a few % of the range: the step fit's residual is the sensor noise
        assert step.metrics_.residual_rms_um <= 1.1 * noise, (name, path, step.metrics_)
        slow = min(step.dynamics_.poles, key=abs)
        true_slow = min(device.paths[path].dynamics.poles, key=abs)
        assert abs(slow - true_slow) <= 0.02 * abs(true_slow), (name, path, slow, true_slow)


def test_the_broadband_record_confirms_every_direct_d(identified):
    name, _, _, _, fits = identified
    for ax in "yz":
        bb = fits.paths[(ax, ax)].broadband
        assert bb is not None, (name, ax, fits.notes)
        assert bb.agrees, (name, ax, bb.sentence())
        assert bb.max_difference_pct <= 1.0, (name, ax, bb.sentence())


def test_a_unipolar_plan_is_fitted_and_controlled(tmp_path):
    """``excite --voltage-limits 0 100`` on a 0-100 V stack: the plan rests at 50 V, fit-all fits it, and the
    controller from the fitted model meets the spec on the true device."""
    device = unipolar()
    plan = design_plan(voltage_limits=(0.0, 100.0))
    assert plan.operating_voltage_v == {"y": 50.0, "z": 50.0}
    write_plan(plan, tmp_path / "plan")
    simulate_plan(tmp_path / "plan", device, np.random.default_rng(2))
    fits = fit_plan(tmp_path / "plan", tmp_path / "model.json")
    assert fits.complete
    for ax in "yz":
        assert fits.model["axes"][ax]["voltage_limits"] == [0.0, 100.0]
        assert fits.model["axes"][ax]["hysteresis"]["initial_state"] == [50.0] * len(
            fits.model["axes"][ax]["hysteresis"]["radii"])
    truth = device.to_model()
    fitted, reference = _validate(fits.model, truth), _validate(truth, truth)
    for ax in "yz":
        f, r = fitted.axes[ax], reference.axes[ax]
        assert f.settling_time_s <= 1.1 * SPEC_S + 1e-4, (ax, f)
        assert f.worst_settling_time_s <= r.worst_settling_time_s + 1e-3, (ax, f, r)
        assert abs(f.static_error_um) <= 0.05, (ax, f)


def test_the_short_plan_still_identifies_the_embedded_device(tmp_path):
    # half the rig time (70 s): the fast poles' deviations grow by about 1.2x, the static map stays well inside
    # 0.05 %.  Poles are checked at 3 sigma here: with four poles a 2-sigma check is a 4-in-5 event (seed 0
    # of this plan has one at 2.4 sigma), and this test is about the option, not the deviations
    device = DEVICES["paper"]()
    plan = design_plan(duration="short")
    assert plan.total_duration_s <= 90.0
    write_plan(plan, tmp_path / "plan")
    sim = simulate_plan(tmp_path / "plan", device, np.random.default_rng(0))
    fits = fit_plan(tmp_path / "plan", tmp_path / "model.json")
    for ax in "yz":
        for ru in fits.dynamics[(ax, ax)].fitter.poles_std_:
            p = min(device.paths[(ax, ax)].dynamics.poles, key=lambda q: abs(q - ru.value))
            assert abs(ru.value - p) <= 3 * np.hypot(ru.std_re, ru.std_im), (ax, ru, p)
        err = static_map_error(fits, sim, (ax, ax))
        assert err["rms_pct"] <= 0.05 and err["max_pct"] <= 0.1, (ax, err)
    truth = device.to_model()
    assert _validate(fits.model, truth).passed


def test_a_delayed_device_is_fitted_with_its_delay_and_controlled(tmp_path):
    """A dead time of 2.6 samples on every path: fit-all's model carries a delay on every path (the step fit
    chooses one when it pays), the delayed responses of the direct paths are the device's, and the 2x2 IMC from
    the fitted model meets the spec and the coupling target on the true device.

    A delay of a fraction of a sample trades against the zeros of D(s) (on this device the step fit finds
    0.43-0.45 ms with zeros moved to match): the parameters are not the device's one by one, the response is;
    hence the check on the response (1 % of D(0) up to 1 kHz, 35 times the 30 Hz closed-loop bandwidth), not on
    the delay or the zeros.
    """
    from piezo_ident.models.dynamics import Dynamics

    device = delayed()
    write_plan(design_plan(), tmp_path / "plan")
    sim = simulate_plan(tmp_path / "plan", device, np.random.default_rng(0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # the broadband check's roots, traded against the delay
        fits = fit_plan(tmp_path / "plan", tmp_path / "model.json")
    assert fits.complete
    f_hz = np.geomspace(1.0, 1000.0, 300)
    s = 2j * np.pi * f_hz
    for (i, o), true in device.paths.items():
        sec = fits.model["axes"][o]["dynamics"] if i == o else fits.model["axes"][o]["coupling"][i]["dynamics"]
        d = Dynamics.from_dict(sec)
        assert 0.0 < d.delay_s <= true.dynamics.delay_s + 3 * device.sample_time_s, ((i, o), d.delay_s)
        if i == o:
            diff = np.abs(d(s) * np.exp(-s * d.delay_s) - true.dynamics(s) * np.exp(-s * true.dynamics.delay_s))
            assert diff.max() <= 0.01, ((i, o), diff.max())
            err = static_map_error(fits, sim, (i, o))
            assert err["rms_pct"] <= 0.05 and err["max_pct"] <= 0.1, (o, err)
    truth = device.to_model()
    fitted, reference = _validate(fits.model, truth), _validate(truth, truth)
    assert fitted.decoupled and fitted.passed, fitted.reasons
    for ax in "yz":
        f, r = fitted.axes[ax], reference.axes[ax]
        assert f.settling_time_s <= 1.1 * SPEC_S + 1e-4, (ax, f)
        assert f.worst_settling_time_s <= r.worst_settling_time_s + 1e-3, (ax, f, r)
        assert f.coupling_peak_ratio <= 0.003, (ax, f.coupling_peak_ratio)
