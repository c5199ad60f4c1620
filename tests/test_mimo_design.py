"""The 2x2 IMC design (issue #13): cross terms that cancel the coupling paths of MODEL.json.

What is checked, and against what:

- the nominal loop ``G Q`` on the identified (linearised) model: off the diagonal the residual is zero where
  ``G_aa`` has nothing that cannot be inverted, and equals the lower bound ``(1 - β) |W(ζ)|`` that no stable
  causal cross controller beats where it has one outer zero ``ζ = 1/β`` (to 1e-4 of the bound: the programme
  runs on a finite horizon); ``Ĝ(1) Q(1) = I`` to rounding (integral action of the 2x2 loop);
- the predicted coupling against the compiled closed loop on a linear plant (to 1e-9 of the step);
- the closed loop on nonlinear devices (the paper cantilever, an 8 % coupling device, cross paths 25 % off):
  the coupling peak on the noise-free deflection, settling within 10 % of the spec, static error <= 50 nm;
- bad input: one sentence, exit 2, nothing written.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, assume, given, settings, strategies as st

from piezo_ident.cli.main import main
from piezo_ident.control.imc import design_imc, synthesize_controller
from piezo_ident.control.imc.coupling import CrossPath, cross_internal_model
from piezo_ident.control.imc.mimo import design_cross_controller
from piezo_ident.errors import ModelError, PiezoIdentWarning
from piezo_ident.models.dynamics import Dynamics, paper_dynamics
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.loop import simulate_closed_loop
from piezo_ident.simulate.plant import Cantilever, PlantPath, paper_cantilever
from piezo_ident.simulate.validate import validate_controller

TS = 2e-4
SPEC = 0.02
#: settling within 10 % of the spec, plus half a sample (settling times are whole samples)
SETTLING_LIMIT = 1.1 * SPEC + 0.5 * TS


def synth(model, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        return synthesize_controller(model, SPEC, **kw)


def coupled_device(share: float = 0.08, base: Cantilever | None = None) -> Cantilever:
    """The paper cantilever with both coupling paths scaled to ``share`` of the direct range at 10 V."""
    pc = base or paper_cantilever(TS)
    paths = dict(pc.paths)
    for (i, o), p in pc.paths.items():
        if i != o:
            direct = pc.paths[(o, o)].hysteresis
            d10 = float(np.ptp(direct.output(np.array([0.0, 10.0]))))
            c10 = float(np.ptp(p.hysteresis.output(np.array([0.0, 10.0]))))
            k = share * d10 / c10
            paths[(i, o)] = PlantPath(replace(p.hysteresis, weights=p.hysteresis.weights * k,
                                              offset=p.hysteresis.offset * k), p.dynamics)
    return replace(pc, paths=paths)


def off_cross_paths(device: Cantilever, gain: float, pole: float) -> Cantilever:
    """The device with its cross paths' gain and poles scaled (what a wrong coupling fit would say)."""
    paths = dict(device.paths)
    for (i, o), p in device.paths.items():
        if i != o:
            h = p.hysteresis
            d = p.dynamics
            paths[(i, o)] = PlantPath(replace(h, weights=h.weights * gain, offset=h.offset * gain),
                                      Dynamics(zeros=d.zeros, poles=d.poles * pole))
    return replace(device, paths=paths)


@pytest.fixture(scope="module")
def paper():
    return synth(paper_cantilever(TS).to_model())


# --------------------------------------------------------------------------------------------- the nominal loop

def test_nominal_loop_is_diagonal_but_for_the_unavoidable_residual(paper):
    c = paper.coupling
    assert c.decoupled and paper.controller.version == 2
    y_from_z, z_from_y = c.mimo.cross[("y", "z")], c.mimo.cross[("z", "y")]
    # D_z is minimum phase and both paths share the sensor's delay: cancelled exactly
    assert z_from_y.method == "exact" and z_from_y.residual_peak <= 1e-12
    # D_y has its zero at +3601 rad/s: the residual is the bound no stable causal Q_yz beats
    assert y_from_z.method == "minimax"
    assert y_from_z.residual_bound > 0
    assert y_from_z.residual_peak >= y_from_z.residual_bound * (1 - 1e-9)
    assert y_from_z.residual_peak <= y_from_z.residual_bound * (1 + 1e-4)
    # the prediction on the identified model is that residual; without cross terms 0.8 and 1.7 %
    assert c.predicted["z"] == pytest.approx(y_from_z.residual_peak, rel=1e-6)
    assert c.predicted["y"] <= 1e-12
    assert c.predicted_decentralised["y"] > 0.006 and c.predicted_decentralised["z"] > 0.012


def test_integral_action_of_the_2x2_loop(paper):
    ctrl = paper.controller
    axes = ("y", "z")
    g = np.array([[ctrl.axes[a].internal_model.dc_gain() if a == o else ctrl.axes[a].cross[o].internal_model.dc_gain()
                   for o in axes] for a in axes])
    q = np.array([[ctrl.axes[a].imc_controller.dc_gain() if a == o else ctrl.axes[a].cross[o].imc_controller.dc_gain()
                   for o in axes] for a in axes])
    np.testing.assert_allclose(g @ q, np.eye(2), atol=1e-12)
    # the diagonal is the SISO Q divided by 1 - kappa(1)
    kappa = g[0, 1] * g[1, 0] / (g[0, 0] * g[1, 1])
    for a in axes:
        assert paper.coupling.mimo.diagonal_scale[a] == pytest.approx(1.0 / (1.0 - kappa), rel=1e-12)


def test_diagonal_keeps_the_siso_targets(paper):
    """G Q on the diagonal is T_a (1 - κ) / (1 - κ(1)): the SISO target to a few κ (κ(1) = 9e-4 here)."""
    ctrl = paper.controller
    for a, o in (("y", "z"), ("z", "y")):
        n = 500
        r = {a: np.ones(n), o: np.zeros(n)}
        g = {(a, a): ctrl.axes[a].internal_model, (o, o): ctrl.axes[o].internal_model,
             (a, o): ctrl.axes[a].cross[o].internal_model, (o, a): ctrl.axes[o].cross[a].internal_model}
        q = {(a, a): ctrl.axes[a].imc_controller, (o, o): ctrl.axes[o].imc_controller,
             (a, o): ctrl.axes[a].cross[o].imc_controller, (o, a): ctrl.axes[o].cross[a].imc_controller}
        from piezo_ident.control.imc.coupling import linear_loop

        y = linear_loop(q, g, g, r)
        siso = paper.designs[a].nominal.response[:n]
        assert np.max(np.abs(y[a] - siso)) < 1e-4    # measured 1.3e-5 (y), 3.2e-5 (z)
        assert y[a][-1] == pytest.approx(1.0, abs=1e-6)    # 100 ms after the step: no static error


def test_cross_terms_strictly_causal_stable_and_of_modest_order(paper):
    for a, ax in paper.controller.axes.items():
        for o, term in ax.cross.items():
            assert term.internal_model.b[0] == 0.0 and term.internal_model.is_stable()
            assert term.imc_controller.is_stable()
            # the order of the minimum-phase inverse: poles of G_ao, Q_oo and the zeros of Ĝ₋_a
            assert term.imc_controller.a.size - 1 <= 8 and term.internal_model.a.size - 1 <= 2


@lru_cache(maxsize=None)
def _other_axis(spec: float):
    return design_imc(Dynamics(zeros=[], poles=[-2000.0, -170.0]), spec, TS)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(zero=st.floats(1500.0, 9000.0), pole=st.floats(100.0, 400.0), cross_pole=st.floats(80.0, 600.0),
       gain=st.floats(0.005, 0.1), spec=st.sampled_from([0.01, 0.02, 0.04]))
def test_minimax_residual_reaches_the_interpolation_bound(zero, pole, cross_pole, gain, spec):
    """Any stable causal Q_ao leaves a residual r with sum r_k β^k = W(ζ): its peak is >= (1 - β)|W(ζ)|.
    The design reaches that bound and beats the minimum-phase inverse."""
    da = Dynamics(zeros=[-7000.0, zero], poles=[-2300.0, -pole])
    a = design_imc(da, spec, TS)
    o = _other_axis(spec)
    dyn = Dynamics(zeros=[], poles=[-2500.0, -cross_pole])
    path = CrossPath(out_axis="a", in_axis="o", gain=gain, nonlinearity_um=0.0, range_um=1.0, dynamics=dyn,
                     delay_samples=0, internal_model=cross_internal_model(dyn, gain, TS, 0))
    d = design_cross_controller(path, a.noninvertible, a.invertible, o.imc_controller, a.nominal.response.size)
    # the bound is for one outer zero; a fast zero can also leave a sampling zero outside the circle
    assume(d.residual_bound is not None)
    assert d.residual_bound > 0
    # reached to 3 %: the bound itself needs a flat residual of unbounded length, the numerator of Q_ao has a
    # fixed degree (measured: 0.02 % on the paper's y axis, up to 1.6 % for slow filters)
    assert d.residual_bound * (1 - 1e-6) <= d.residual_peak <= d.residual_bound * 1.03
    # the minimum-phase inverse (Y = N/D) leaves (1 - A) N/D: larger
    from piezo_ident.control.discrete import DiscreteTF, series

    g = path.internal_model
    w = series(DiscreteTF(g.b[1:], g.a), o.imc_controller)
    s = w.filter(np.ones(a.nominal.response.size))
    plain = s - DiscreteTF(a.noninvertible.b[1:], a.noninvertible.a).filter(s)
    assert d.residual_peak < np.max(np.abs(plain))


def test_prediction_is_the_closed_loop_on_a_linear_plant():
    """Linear hysteresis (one play operator of radius 0): the compensated loop is linear, the compiled loop
    (noise-free, no quantisation) reproduces the prediction for both designs."""
    d = paper_dynamics()
    lin = lambda k: PIModel(radii=[0.0], weights=[k])  # noqa: E731
    plant = Cantilever(paths={("y", "y"): PlantPath(lin(3.0), d["y"]), ("z", "z"): PlantPath(lin(3.0), d["z"]),
                              ("z", "y"): PlantPath(lin(0.15), Dynamics(zeros=[-6000.0], poles=[-1900.0, -160.0])),
                              ("y", "z"): PlantPath(lin(0.09), Dynamics(zeros=[], poles=[-2100.0, -180.0]))},
                       sample_time_s=TS, noise_std_um={"y": 0.0, "z": 0.0}, quantum_um=0.0)
    model = plant.to_model()
    for decouple in ("on", "off"):
        res = synth(model, decouple=decouple)
        n = 600
        for a, o in (("y", "z"), ("z", "y")):
            r = {a: np.full(n, 2.0), o: np.zeros(n)}
            r[a][:1] = 0.0
            sim = simulate_closed_loop(res.controller, plant, r)
            peak = float(np.max(np.abs(sim.y_true[o]))) / 2.0
            assert peak == pytest.approx(res.coupling.predicted[a], rel=1e-6, abs=1e-9), (decouple, a)


# --------------------------------------------------------------------------------------------- nonlinear devices

def _check_acceptance(val, share_note: str):
    assert val.passed, (share_note, val.reasons)
    for ax, s in val.axes.items():
        assert s.coupling_peak_ratio <= 0.003, (share_note, ax, s.coupling_peak_ratio)
        assert s.worst_settling_time_s <= SETTLING_LIMIT, (share_note, ax, s.worst_settling_time_s)
        assert abs(s.worst_static_error_um) <= 0.05, (share_note, ax, s.worst_static_error_um)


def test_eight_percent_coupling_device():
    """Issue #13: a device whose cross paths move the other axis by 8 % of its range.  Without cross terms
    the coupling peaks at 3 % and the series misses the spec; with them <= 0.3 %, 22 ms, 50 nm."""
    device = coupled_device(0.08)
    model = device.to_model()
    mimo, dec = synth(model), synth(model, decouple="off")
    v_mimo = validate_controller(mimo.controller, model, rng=np.random.default_rng(0))
    v_dec = validate_controller(dec.controller, model, rng=np.random.default_rng(0))
    _check_acceptance(v_mimo, "8 % device")
    assert not v_dec.passed
    for ax in ("y", "z"):
        assert v_dec.axes[ax].coupling_peak_ratio > 0.025
        assert v_mimo.axes[ax].coupling_peak_ratio < 0.1 * v_dec.axes[ax].coupling_peak_ratio


@pytest.mark.parametrize("gain, pole", [(1.25, 1.0), (0.75, 1.0), (1.0, 1.25), (1.0, 0.75), (1.25, 0.75), (0.75, 1.25)])
def test_cross_paths_25_percent_off_still_beat_the_decentralised_design(gain, pole):
    """The design believes cross paths 25 % off in gain and/or poles; on the true device (8 % coupling) the loop
    is stable, settles no slower than the decentralised design, and couples less (the decentralised design does
    not use the paths; it misses the 20 ms spec on this device, 23.4 ms)."""
    device = coupled_device(0.08)
    wrong = off_cross_paths(device, gain, pole).to_model()
    truth = device.to_model()
    mimo = synth(wrong)
    dec = synth(truth, decouple="off")
    v_mimo = validate_controller(mimo.controller, truth, rng=np.random.default_rng(1))
    v_dec = validate_controller(dec.controller, truth, rng=np.random.default_rng(1))
    rob = mimo.coupling.mimo.robustness
    assert rob.cross_min > 0.25 and rob.paths_min > 0.25    # the margins said so
    for ax in ("y", "z"):
        s = v_mimo.axes[ax]
        assert math.isfinite(s.worst_settling_time_s), (gain, pole, ax)
        assert s.worst_settling_time_s <= v_dec.axes[ax].worst_settling_time_s + TS, (gain, pole, ax)
        assert abs(s.worst_static_error_um) <= 0.05
        assert s.coupling_peak_ratio < 0.5 * v_dec.axes[ax].coupling_peak_ratio, (gain, pole, ax)


def test_margins_are_reported_in_the_controller_and_mean_it(paper):
    d = paper.controller.to_dict()["coupling"]
    rob = d["robustness"]
    for key in ("small_gain_min", "paths_relative_error_min", "cross_relative_error_min"):
        assert rob[key] > 0
    # the small-gain figure: T(1) = I, so 1/max sv(T) <= 1, and the loop tolerates 90 % of it
    assert 0.5 < rob["small_gain_min"] <= 1.0 + 1e-9
    # cross paths as big as 30x themselves before the loop could go unstable (κ ~ 1e-3)
    assert rob["cross_relative_error_min"] > 10.0
    assert d["decoupled"] is True and d["nominal_peak"]["z"] < 0.002


def test_cross_paths_twice_as_large_as_modelled_are_still_stable():
    """A check of the cross margin in closed loop: the true cross paths at 300 % of the model (error 200 %,
    inside the reported margin) keep the loop stable and settling."""
    device = coupled_device(0.04)
    mimo = synth(device.to_model())
    assert mimo.coupling.mimo.robustness.cross_min > 2.0
    big = off_cross_paths(device, 3.0, 1.0).to_model()
    val = validate_controller(mimo.controller, big, rng=np.random.default_rng(0))
    for s in val.axes.values():
        assert math.isfinite(s.worst_settling_time_s) and abs(s.worst_static_error_um) < 0.05


# --------------------------------------------------------------------------------------------- options and bad input

def test_decouple_off_gives_version_1_with_the_coupling_predicted(paper):
    res = synth(paper_cantilever(TS).to_model(), decouple="off")
    assert res.controller.version == 1 and not res.coupling.decoupled
    assert res.coupling.predicted == pytest.approx(paper.coupling.predicted_decentralised, rel=1e-9)


def test_no_coupling_paths(tmp_path):
    model = paper_cantilever(TS).to_model()
    for ax in ("y", "z"):
        model["axes"][ax].pop("coupling")
    res = synth(model)
    assert res.controller.version == 1 and res.coupling is None
    with pytest.raises(ModelError, match="no coupling path"):
        synth(model, decouple="on")


def test_coupling_target_warns_and_exits_1(tmp_path):
    model_path = tmp_path / "model.json"
    model_path.write_text(json.dumps(paper_cantilever(TS).to_model()))
    out = tmp_path / "c.json"
    runner = CliRunner()
    res = runner.invoke(main, ["synth-imc", str(model_path), "--settling-time", "0.02", "-o", str(out),
                               "--coupling-target", "0.003", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["version"] == 3 and summary["coupling"]["meets_target"] is True
    assert summary["coupling"]["predicted_peak"]["z"] < 0.003
    assert "robustness" in summary["coupling"]
    res = runner.invoke(main, ["synth-imc", str(model_path), "--settling-time", "0.02", "-o", str(out),
                               "--decouple", "off", "--coupling-target", "0.003"])
    assert res.exit_code == 1
    assert "more than the 0.3 % target" in res.stderr and "MISSED" in res.stdout
    assert json.loads(out.read_text())["version"] == 3    # the file is still written (limits in the loop)


def test_coupling_paths_at_another_sample_time_are_refused(tmp_path):
    model = paper_cantilever(TS).to_model()
    model["axes"]["y"]["coupling"]["z"]["dynamics"]["sample_time"] = 1e-4
    model_path = tmp_path / "model.json"
    model_path.write_text(json.dumps(model))
    out = tmp_path / "c.json"
    res = CliRunner().invoke(main, ["synth-imc", str(model_path), "--settling-time", "0.02", "-o", str(out)])
    assert res.exit_code == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip() and not ln.startswith("warning:")]
    assert len(lines) == 1, res.stderr
    assert "coupling path from z to y" in lines[0] and "0.0001 s" in lines[0] and "0.0002 s" in lines[0]
    assert "axes.y.coupling.z.dynamics" in lines[0]
    assert not out.exists()
    # without cross terms the design does not use the path's discrete model: it goes through
    res = CliRunner().invoke(main, ["synth-imc", str(model_path), "--settling-time", "0.02", "-o", str(out),
                                    "--decouple", "off"])
    assert res.exit_code == 0 and out.exists()


def test_bad_options():
    model = paper_cantilever(TS).to_model()
    with pytest.raises(ModelError, match="decouple must be one of"):
        synth(model, decouple="maybe")
    with pytest.raises(ModelError, match="coupling target must be a positive"):
        synth(model, coupling_target=-0.1)


def test_hysteresis_parts_compare_with_the_direct_hysteresis():
    """Sines decimated 10x for every hysteresis fit (direct and coupling at 2 ms, the steps at 0.2 ms): like
    with like, nothing to refuse; a coupling hysteresis at another rate than the direct one is refused."""
    model = paper_cantilever(TS).to_model()
    for a, o in (("y", "z"), ("z", "y")):
        model["axes"][a]["hysteresis"]["sample_time"] = 2e-3
        model["axes"][a]["coupling"][o]["hysteresis"]["sample_time"] = 2e-3
        model["axes"][a]["dynamics"]["sample_time"] = TS
        model["axes"][a]["coupling"][o]["dynamics"]["sample_time"] = TS
    res = synth(model)
    assert res.controller.version == 2
    model["axes"]["z"]["coupling"]["y"]["hysteresis"]["sample_time"] = 1e-3
    with pytest.raises(ModelError, match=r"axes\.z\.coupling\.y\.hysteresis\) was fitted at a sample time of 0.001 s "
                                         r"but the direct path of axis z \(axes\.z\.hysteresis\) at 0.002 s"):
        synth(model)


@pytest.mark.slow
def test_eight_percent_coupling_device_through_the_whole_chain(tmp_path):
    """Issue #13 acceptance, the demo's chain on a made-up device (cross paths 8 % of the range): the default
    plan played on it (excite, simulate-plan), every path identified (fit-all), the 2x2 IMC validated on the
    true device.  Measured: coupling 0.02 % (y step) and 0.25 % (z step), worst settling 20.2 ms, static errors
    <= 5 nm; decentralised 3.1 % and the series' z step in 23.4 ms."""
    from piezo_ident.io.files import write_json_atomic
    from piezo_ident.pipeline import run_pipeline

    device = coupled_device(0.08)
    write_json_atomic(tmp_path / "truth.json", device.to_model())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        res = run_pipeline(None, tmp_path / "out", report=False, device_model=tmp_path / "truth.json", play_seed=7)
    assert res.plan_fit.complete and len(res.plan_fit.hysteresis) == 4       # both cross paths fitted
    _check_acceptance(res.validation["full on device"], "8 % device, identified")
    dec = res.validation["decentralised on device"]
    assert not dec.passed
    for ax in ("y", "z"):
        assert res.validation["full on device"].axes[ax].coupling_peak_ratio < 0.1 * dec.axes[ax].coupling_peak_ratio
