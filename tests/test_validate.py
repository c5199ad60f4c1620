"""Acceptance of issue 5 (validate): the paper's experiments on the true plant, model error, bad inputs, CLI."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident.control.controller import Controller, save_controller
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.errors import InputError, ModelError, PiezoIdentWarning
from piezo_ident.simulate.metrics import StepEvent, settling_time, step_metrics
from piezo_ident.io.files import write_json_atomic
from piezo_ident.simulate.plant import Cantilever, PlantPath, paper_cantilever
from piezo_ident.simulate.validate import format_table, validate_controller

SPEC_S = 0.02
SEGMENT_S = 0.1  # 5 x the spec after each step: enough for a 10 % tail and short tests


def synth(model: dict, design: str = "full", sample_time_s=None):
    from piezo_ident.control.imc import synthesize_controller

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        return synthesize_controller(model, SPEC_S, design=design, sample_time_s=sample_time_s)


@pytest.fixture(scope="module")
def truth_model() -> dict:
    return paper_cantilever().to_model()


@pytest.fixture(scope="module")
def full(truth_model):
    return synth(truth_model, "full")


@pytest.fixture(scope="module")
def full_result(full, truth_model):
    return validate_controller(full.controller, truth_model, rng=np.random.default_rng(0), segment_s=SEGMENT_S)


# ----------------------------------------------------------------------------- metrics on known signals
def test_settling_time_of_a_first_order_response_is_3_tau_in_the_5_percent_band():
    ts, tau = 1e-4, 5e-3
    t = np.arange(2000) * ts
    y = 2.0 * (1 - np.exp(-t / tau))
    t_s, final = settling_time(y, 2.0, 0.05, ts)
    # last sample outside 5 %: exp(-t/tau) > 0.05 -> t < 3 tau (within one sample)
    assert abs(t_s - tau * math.log(20)) <= ts
    assert abs(final - 2.0) < 1e-6
    # a response that restarts at 0.1 s settles 3 tau after that; one oscillating by 10 % never settles
    again = settling_time(np.concatenate([y[:1000], y[:1000]]), 2.0, 0.05, ts)[0]
    assert abs(again - (0.1 + tau * math.log(20))) <= ts
    assert settling_time(y + 0.2 * np.sin(2 * np.pi * 200 * t), 2.0, 0.05, ts)[0] == math.inf


@settings(max_examples=40, deadline=None)
@given(tau=st.floats(1e-3, 2e-2), band=st.floats(0.01, 0.2), size=st.floats(-30, 30).filter(lambda x: abs(x) > 0.1))
def test_settling_time_of_first_order_steps_is_tau_ln_one_over_band(tau, band, size):
    ts = 2e-4
    t = np.arange(int(12 * tau / ts) + 10) * ts
    y = size * (1 - np.exp(-t / tau))
    t_s, final = settling_time(y, size, band, ts)
    assert abs(final - size) < 1e-4 * abs(size)
    # the final value is the tail mean (off by < 1e-4 of the step), so allow one sample more
    assert abs(t_s - tau * math.log(1 / band)) <= 2 * ts


def test_step_metrics_overshoot_undershoot_and_coupling_on_made_up_signals():
    from piezo_ident.simulate.loop import ClosedLoopResult

    n, ts = 1000, 1e-4
    t = np.arange(n) * ts
    k0 = 100
    tt = np.clip(t - t[k0], 0, None)
    # a damped oscillation that overshoots by about 20 %, with a dip below 0 right after the step
    y = 10 * (1 - np.exp(-tt / 2e-3) * np.cos(tt / 1e-3)) - 3 * (tt / 1e-4) * np.exp(-tt / 1e-4)
    z = np.where(np.arange(n) >= k0, 0.3 * tt / 2e-3 * np.exp(-tt / 2e-3), 0.0)
    r = {"y": np.where(np.arange(n) >= k0, 10.0, 0.0), "z": np.zeros(n)}
    zeros = {"y": np.zeros(n), "z": np.zeros(n)}
    res = ClosedLoopResult(t=t, r=r, m={"y": y, "z": z}, y_true={"y": y, "z": z}, d=zeros, v=zeros, u=zeros,
                           yhat=zeros, e=zeros, sample_time_s=ts)
    m = step_metrics(res, StepEvent("y", "reference", k0, n, 10.0))
    over = np.max(y - m.static_error_um - 10.0) / 10 * 100
    assert m.overshoot_pct == pytest.approx(over, rel=1e-9) and 15 < m.overshoot_pct < 25
    assert m.undershoot_pct == pytest.approx(-np.min(y[k0:]) / 10 * 100, rel=1e-9) and m.undershoot_pct > 0
    assert m.coupling_peak_um == pytest.approx(0.3 / math.e, rel=1e-3)
    assert m.coupling_peak_ratio == pytest.approx(0.3 / math.e / 10, rel=1e-3)
    assert abs(m.static_coupling_um) < 1e-3


# ----------------------------------------------------------------------------- acceptance on the true plant
def test_full_design_meets_the_spec_on_the_true_plant(full_result):
    res = full_result
    assert res.passed, res.reasons
    assert res.settling_band == 0.05 and res.settling_time_s == SPEC_S  # read from the controller
    for ax in ("y", "z"):
        s = res.axes[ax]
        assert s.settling_time_s <= 1.1 * SPEC_S, (ax, s.settling_time_s)
        assert s.worst_settling_time_s <= 1.1 * SPEC_S, (ax, s.worst_settling_time_s)
        assert abs(s.static_error_um) < 0.05
        assert abs(s.worst_static_error_um) < 0.05
        assert s.coupling_peak_ratio < 0.02
    # the paper's step sizes, and the series and disturbance runs were measured too
    assert res.axes["y"].step_um == 23.0 and res.axes["z"].step_um == 11.0
    assert len(res.metrics["series"]) == 10 and len(res.metrics["disturbance"]) == 2
    table = format_table(res)
    assert "coupl. peak" in table and "23" in table
    json.dumps(res.to_dict(), allow_nan=False)


def test_full_design_with_a_first_order_shape(full_result):
    """The paper: the closed loop behaves like a first-order system (no overshoot to speak of)."""
    for ax in ("y", "z"):
        assert full_result.axes[ax].overshoot_pct < 1.0


def test_static_design_is_reported_missing_the_spec_with_the_reason(truth_model):
    syn = synth(truth_model, "static")
    res = validate_controller(syn.controller, truth_model, segment_s=SEGMENT_S)
    assert not res.passed
    assert res.design == "static"
    text = " ".join(res.reasons)
    assert "settles in" in text and "more than 10% over the 20 ms spec" in text
    assert "static design" in text  # the reason: Q = F/K keeps D's poles
    for ax in ("y", "z"):
        assert 0.025 < res.axes[ax].settling_time_s < 0.035  # about 30 ms (issue 5)


@pytest.mark.parametrize("factor", [0.8, 1.2])
def test_model_error_of_20_percent_on_the_poles_still_settles_without_static_error(full, factor):
    """IMC robustness: a plant whose poles are 20 % off the design model's still settles, no static error;
    the design's robustness figure predicted it (|ΔG/G| < 1/|T| at every frequency)."""
    from piezo_ident.control.imc import model_error

    base = paper_cantilever()
    paths = dict(base.paths)
    for ax in ("y", "z"):
        p = base.direct(ax)
        paths[(ax, ax)] = PlantPath(p.hysteresis, Dynamics(zeros=p.dynamics.zeros, poles=p.dynamics.poles * factor))
    true = Cantilever(paths=paths)
    for ax in ("y", "z"):
        rob = full.designs[ax].robustness
        err = model_error(full.designs[ax].dynamics, true.direct(ax).dynamics, rob.omega_rad_s, true.sample_time_s)
        assert np.max(err) > 0.05  # a real model error
        assert rob.tolerates(err)
    res = validate_controller(full.controller, true.to_model(), segment_s=SEGMENT_S)
    for ms in res.metrics.values():
        for m in ms:
            assert m.settled, m
            assert abs(m.static_error_um) < 0.05, m
            assert m.settling_time_s < 1.5 * SPEC_S


# ----------------------------------------------------------------------------- bad input
def test_bad_inputs(full, truth_model):
    ctrl = full.controller
    fast = synth(truth_model, "full", sample_time_s=1e-4).controller
    with pytest.raises(ModelError, match="sample time of 0.0001 s but the model was fitted at 0.0002 s"):
        validate_controller(fast, truth_model, segment_s=SEGMENT_S)
    no_z = json.loads(json.dumps(truth_model))
    del no_z["axes"]["z"]
    with pytest.raises(ModelError, match="axis z"):
        validate_controller(ctrl, no_z, segment_s=SEGMENT_S)
    no_dyn = json.loads(json.dumps(truth_model))
    del no_dyn["axes"]["y"]["dynamics"]
    with pytest.raises(ModelError, match="axis y"):
        validate_controller(ctrl, no_dyn, segment_s=SEGMENT_S)
    bare = Controller(ctrl.sample_time_s, ctrl.axes)
    bare = Controller(ctrl.sample_time_s, {ax: type(a)(a.compensator, a.voltage_limits_v, a.imc_controller,
                                                       a.internal_model) for ax, a in bare.axes.items()})
    with pytest.raises(InputError, match="settling-time spec"):
        validate_controller(bare, truth_model, segment_s=SEGMENT_S)
    with pytest.raises(InputError, match="three samples"):
        validate_controller(ctrl, truth_model, settling_time_s=4e-4)
    with pytest.raises(InputError, match="band"):
        validate_controller(ctrl, truth_model, settling_band=1.5)


def test_resampled_model_is_accepted_when_asked(truth_model):
    fast = synth(truth_model, "full", sample_time_s=1e-4).controller
    res = validate_controller(fast, truth_model, resample=True, segment_s=SEGMENT_S)
    assert res.plant.sample_time_s == 1e-4
    assert res.passed, res.reasons


def test_small_plant_gets_smaller_steps_with_a_warning():
    base = paper_cantilever()
    paths = dict(base.paths)
    for ax in ("y", "z"):
        h = base.direct(ax).hysteresis
        paths[(ax, ax)] = PlantPath(type(h)(h.radii, h.weights * 0.5), base.direct(ax).dynamics)
    small = Cantilever(paths=paths)
    syn = synth(small.to_model())
    with pytest.warns(PiezoIdentWarning, match="23 µm step on y is beyond"):
        res = validate_controller(syn.controller, small.to_model(), segment_s=SEGMENT_S)
    assert res.axes["y"].step_um < 0.8 * 15.0 + 1e-9


# ----------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def files(tmp_path_factory, full, truth_model):
    d = tmp_path_factory.mktemp("validate")
    write_json_atomic(d / "model.json", truth_model)
    save_controller(full.controller, d / "full.json")
    save_controller(synth(truth_model, "static").controller, d / "static.json")
    return d


def run(*args):
    from piezo_ident.cli.main import main

    return CliRunner().invoke(main, [str(a) for a in args])


def test_cli_full_design_passes_and_writes_the_report(files):
    out = files / "report"
    res = run("validate", files / "full.json", "--model", files / "model.json", "--report", out)
    assert res.exit_code == 0, res.output
    assert "PASSED" in res.output and "coupl. peak" in res.output
    md = (out / "validation.md").read_text()
    assert "| axis |" in md and "steps.png" in md and "series.png" in md
    for png in ("steps.png", "series.png", "disturbance.png"):
        assert (out / png).stat().st_size > 10_000
    # every file gets the mode open() gives (not mkstemp's 0600) and no temporary file stays behind
    from piezo_ident.io.files import mode_from_umask

    for f in ("validation.md", "steps.png", "series.png", "disturbance.png"):
        assert (out / f).stat().st_mode & 0o777 == mode_from_umask(0o666), f
    assert sorted(p.name for p in out.iterdir()) == ["disturbance.png", "series.png", "steps.png", "validation.md"]
    res = run("validate", files / "full.json", "--model", files / "model.json", "--json", "--seed", 3)
    assert res.exit_code == 0
    summary = json.loads(res.output)
    assert summary["passed"] is True and summary["coupling_paths"] == ["y->z", "z->y"]
    assert summary["axes"]["y"]["settling_time_s"] <= 0.022


def test_cli_static_design_exits_1_with_the_reason(files):
    res = run("validate", files / "static.json", "--model", files / "model.json")
    assert res.exit_code == 1
    assert "MISSED THE SPEC" in res.output and "static design" in res.output


def test_cli_bad_inputs_exit_2_with_one_sentence(files):
    doc = json.loads((files / "full.json").read_text())
    doc["version"] = 7
    (files / "v7.json").write_text(json.dumps(doc))
    res = run("validate", files / "v7.json", "--model", files / "model.json")
    assert res.exit_code == 2 and "version 7" in res.output and "Traceback" not in res.output
    doc = json.loads((files / "full.json").read_text())
    del doc["axes"]["y"]["imc_controller"]
    (files / "noq.json").write_text(json.dumps(doc))
    res = run("validate", files / "noq.json", "--model", files / "model.json")
    assert res.exit_code == 2 and "schema" in res.output and "Traceback" not in res.output
    res = run("validate", files / "missing.json", "--model", files / "model.json")
    assert res.exit_code == 2 and "does not exist" in res.output
    model = json.loads((files / "model.json").read_text())
    del model["axes"]["z"]
    (files / "no_z.json").write_text(json.dumps(model))
    res = run("validate", files / "full.json", "--model", files / "no_z.json")
    assert res.exit_code == 2 and "axis z" in res.output
    res = run("validate", files / "full.json")
    assert res.exit_code == 2 and "--model" in res.output


@settings(max_examples=40, deadline=None)
@given(tau=st.floats(1e-3, 2e-2), band=st.floats(0.01, 0.2), size=st.floats(-30, 30).filter(lambda x: abs(x) > 0.1))
def test_whole_sample_settling_time_is_the_interpolated_one_rounded_up_to_the_next_sample(tau, band, size):
    """metrics.settling_time (validate) and settling.step_metrics (design) on the same samples and final value."""
    from piezo_ident.control.settling import step_metrics as design_step_metrics

    ts = 2e-4
    t = np.arange(int(12 * tau / ts) + 10) * ts
    y = size * (1 - np.exp(-t / tau))
    whole, final = settling_time(y, size, band, ts)
    interpolated = design_step_metrics(y, ts, band=band, reference=size, final=final).settling_time_s
    assert interpolated <= whole < interpolated + ts


def test_absurd_experiment_lengths_are_refused_before_anything_is_allocated(full, truth_model):
    ctrl = full.controller
    # 1000 s spec -> 5000 s segments = 2.5e7 samples per run: refused in one sentence, not a MemoryError
    with pytest.raises(InputError, match="too long to simulate"):
        validate_controller(ctrl, truth_model, settling_time_s=1e3)
    for bad in (math.nan, math.inf):
        with pytest.raises(InputError, match="finite"):
            validate_controller(ctrl, truth_model, segment_s=bad)


def test_report_on_a_read_only_disk_is_one_input_error(full_result, tmp_path, monkeypatch):
    import errno
    import os

    from piezo_ident.report.validation import write_validation_report

    def refuse(src, dst):
        raise OSError(errno.EROFS, "Read-only file system", str(dst))

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(InputError, match="cannot write .*steps.png: Read-only file system"):
        write_validation_report(full_result, tmp_path / "rep")
    assert list((tmp_path / "rep").iterdir()) == []
