"""The second embedded device (issue #12): the resonant stage's dataset, its identification from each kind of
data, and its chain to a controller validated on the true device.

Tolerances:

* the dataset regenerates bit for bit from its seed (the same bytes in every file);
* the stepped sine of the noiseless device is its sampled response up to what is left of the start transient
  after the analyser's settling time, ``exp(-zeta omega_n T_settle)`` of the steady response;
* the mode from each kind within 1 % of the truth in frequency (the issue's acceptance) and, like the damping
  and the delay, within 3 of the fit's own standard deviations (the small-signal records are exactly linear
  and the noise white, so the stated uncertainty must cover the error); the FRF fit's delay within 0.05
  samples instead: its weights come from the coherence, which the fitter floors at ``1 - coh^2 = 1e-3``, and a
  zero beyond the band would trade against part of a sample of delay;
* the FRF fit's relative complex error over the band up to 1.5 x the mode within 2 x the measurement's own
  noise there (the truth against the measured points), as the issue asks of an FRF fit;
* the two kinds agree within 3 combined standard deviations in the mode's frequency and damping;
* on the true device: every step settles within 15 % of the 5 ms spec (plus half a sample), overshoot <= 5 %,
  static error within the 2 nm sensor noise.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from piezo_ident.errors import InputError
from piezo_ident.simulate import stage_dataset as sd

ROOT = Path(__file__).resolve().parents[1]
DATASET = ROOT / "datasets" / "resonant-stage"
COMMITTED = ROOT / "reports" / "paper-cantilever" / "resonant-stage"
TS = sd.SAMPLE_TIME_S


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_dataset_regenerates_bit_for_bit_from_its_seed(tmp_path):
    written = sd.make_stage_dataset(tmp_path, seed=sd.DEFAULT_SEED)
    committed = sorted(p.name for p in DATASET.iterdir() if p.name != "README.md")
    assert sorted(p.name for p in written) == committed
    for name in committed:
        assert _digest(tmp_path / name) == _digest(DATASET / name), f"{name} does not regenerate"
    assert json.loads((DATASET / "truth.json").read_text())["generator"]["seed"] == sd.DEFAULT_SEED
    # another seed: other noise, the same device
    other = tmp_path / "other"
    sd.make_stage_dataset(other, seed=1)
    assert _digest(other / "frf_y.csv") != _digest(DATASET / "frf_y.csv")
    assert (other / "truth.json").read_text().replace('"seed": 1', "") == \
        (DATASET / "truth.json").read_text().replace(f'"seed": {sd.DEFAULT_SEED}', "")


def test_the_truth_is_the_device_the_readme_describes():
    from piezo_ident.io.modelfile import load_model
    from piezo_ident.simulate.plant import Cantilever

    plant = Cantilever.from_model(load_model(DATASET / "truth.json"))
    assert plant.sample_time_s == TS and plant.voltage_limits_v == (-10.0, 10.0)
    readme = (DATASET / "README.md").read_text()
    for ax, (f_hz, zeta) in sd.MODES.items():
        d = plant.direct(ax).dynamics
        pair = d.poles[d.poles.imag > 0]
        assert pair.size == 1
        assert abs(pair[0]) / (2 * math.pi) == pytest.approx(f_hz, rel=1e-12)
        assert -pair[0].real / abs(pair[0]) == pytest.approx(zeta, rel=1e-12)
        assert d.delay_s == pytest.approx(sd.DELAY_SAMPLES * TS, rel=1e-12)
        assert f"{f_hz:g} Hz, ζ {zeta:g}" in readme
        assert plant.noise_std_um[ax] == sd.NOISE_UM
    assert ("z", "y") in plant.paths and ("y", "z") in plant.paths          # the small unmodelled coupling
    for fact in ("2.4 samples", "seed 2718", "180 Hz", "±0.5 V", "10 Hz to 4 kHz", "2 nm"):
        assert fact in readme, fact


def test_the_small_signal_records_stay_below_every_operator_but_the_first():
    """The README's claim that the broadband records and the FRFs see w_0 D(s): their input never leaves the
    first operator's range, so each PI model is a gain there."""
    from piezo_ident.io.recording import read_recording

    plant = sd.resonant_stage()
    for ax in ("y", "z"):
        rec = read_recording(DATASET / f"broadband_{ax}.csv.gz")
        u = rec[f"u_{ax}"]
        radii = plant.direct(ax).hysteresis.radii
        assert np.max(np.abs(u)) == pytest.approx(sd.SMALL_SIGNAL_V) and sd.SMALL_SIGNAL_V < np.min(radii[1:])
        assert rec.sample_time_s == pytest.approx(TS)
        other = rec["u_z" if ax == "y" else "u_y"]
        assert np.all(other == 0.0)
        # the PRBS: the 13-bit maximum-length sequence (4096 ones in its 8191 bits), repeated
        period = 2 ** sd.PRBS_BITS - 1
        bits = (u > 0).astype(int)
        assert np.array_equal(bits[: u.size - period], bits[period:]) and int(np.sum(bits[:period])) == 4096


def test_the_stepped_sine_is_the_sampled_response_up_to_the_transient_left():
    from piezo_ident.report.stage import _sampled

    quiet = replace(sd.resonant_stage(), noise_std_um={"y": 0.0, "z": 0.0}, quantum_um=0.0)
    for ax in ("y", "z"):
        frf = sd.stepped_sine(quiet, ax, np.random.default_rng(0))
        f = frf["f"]
        assert np.all(np.diff(f) > 0) and f[0] == pytest.approx(sd.FRF_BAND_HZ[0], rel=0.02)
        assert f[-1] == pytest.approx(sd.FRF_BAND_HZ[1], rel=0.02) and f.size > 0.9 * sd.FRF_POINTS
        path = quiet.direct(ax)
        g = _sampled(path.dynamics, path.hysteresis.weights[0], TS, f)
        slowest = min(-p.real for p in path.dynamics.poles)
        left = math.exp(-slowest * sd.FRF_SETTLE_MIN_S)
        assert np.max(np.abs((frf["re"] + 1j * frf["im"]) / g - 1.0)) < left, ax
        assert np.all(frf["coherence"] > 1 - 1e-6)


# ------------------------------------------------------------------------------------------- identification
@pytest.fixture(scope="module")
def fits():
    from piezo_ident.identify.dynamics import fit_axis_dynamics

    out = {}
    for ax in ("y", "z"):
        out[("broadband", ax)] = fit_axis_dynamics(DATASET / f"broadband_{ax}.csv.gz", ax)
        out[("frf", ax)] = fit_axis_dynamics(DATASET / f"frf_{ax}.csv", ax, sample_time_s=TS)
    return out


def test_each_kind_is_recognised_and_finds_one_mode_per_axis(fits):
    for (kind, ax), fit in fits.items():
        assert fit.kind == kind
        modes = [m for m in fit.estimate.modes if m["damping"] < 0.2]
        assert len(modes) == 1, (kind, ax, fit.estimate.modes)
        zeros = fit.estimate.dynamics.zeros
        # whatever zeros a fit takes lie far beyond the band (the truth has none)
        assert np.all(np.abs(zeros) > 10 * 2 * math.pi * sd.FRF_BAND_HZ[1]), (kind, ax, zeros)
    # the broadband fits find the true structure: the mode, and on y the amplifier's pole
    assert fits[("broadband", "y")].section["orders"] == {"zeros": 0, "poles": 3}
    assert fits[("broadband", "z")].section["orders"] == {"zeros": 0, "poles": 2}


def test_the_mode_and_the_delay_from_each_kind_are_the_truth_within_the_fits_uncertainty(fits):
    errs = sd.identification_errors(fits)
    for ax in ("y", "z"):
        for kind in ("broadband", "frf"):
            e = errs[ax][kind]
            assert abs(e["frequency_error"]) < 0.01, (ax, kind, e)
            assert abs(e["frequency_sigmas"]) <= 3 and abs(e["damping_sigmas"]) <= 3, (ax, kind, e)
            if kind == "broadband":
                assert abs(e["delay_sigmas"]) <= 3, (ax, kind, e)
            else:
                assert abs(e["delay_error_samples"]) <= 0.05, (ax, kind, e)
    # the real pole of y (the amplifier's, 180 Hz) from the broadband record
    est = fits[("broadband", "y")].estimate
    real = est.dynamics.poles[est.dynamics.poles.imag == 0]
    std = np.array(est.uncertainty["poles_std"])[est.dynamics.poles.imag == 0, 0]
    assert abs(-real[0] - 2 * math.pi * sd.AMPLIFIER_POLE_HZ["y"]) <= 3 * std[0]


def test_the_frf_fit_is_at_the_measurement_noise_up_to_1_5_times_the_mode(fits):
    from piezo_ident.report.stage import _sampled

    plant = sd.resonant_stage()
    for ax in ("y", "z"):
        fit = fits[("frf", ax)]
        frf, est = fit.data[0], fit.estimate
        band = frf.frequency_hz <= 1.5 * sd.MODES[ax][0]
        f, h = frf.frequency_hz[band], frf.response_um_per_v[band]
        path = plant.direct(ax)
        noise = np.sqrt(np.mean(np.abs(_sampled(path.dynamics, path.hysteresis.weights[0], TS, f) / h - 1) ** 2))
        err = np.sqrt(np.mean(np.abs(_sampled(est.delayed_dynamics, est.static_gain, TS, f) / h - 1) ** 2))
        assert err <= 2 * noise, (ax, err, noise)


def test_the_two_kinds_agree_within_their_uncertainties(fits):
    for ax in ("y", "z"):
        b = sd.main_mode(fits[("broadband", ax)].estimate)
        f = sd.main_mode(fits[("frf", ax)].estimate)
        for key, std in (("frequency_hz", "frequency_std_hz"), ("damping", "damping_std")):
            assert abs(b[key] - f[key]) <= 3 * math.hypot(b[std], f[std]), (ax, key, b, f)


# ------------------------------------------------------------------------------------------- the chain
def test_a_dataset_folder_without_its_files_is_one_sentence_naming_them(tmp_path):
    from piezo_ident.pipeline_stage import run_resonant_stage

    (tmp_path / "truth.json").write_text("{}")
    with pytest.raises(InputError, match=r"lacks broadband_y\.csv\.gz, broadband_z\.csv\.gz, frf_y\.csv"):
        run_resonant_stage(tmp_path, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    (tmp_path / "file").write_text("")
    with pytest.raises(InputError, match="it is a file"):
        run_resonant_stage(DATASET, tmp_path / "file")


def test_without_a_source_checkout_the_demo_regenerates_the_dataset_into_its_folder(tmp_path, monkeypatch):
    import piezo_ident.pipeline_stage as ps

    calls = []
    monkeypatch.setattr(sd, "default_stage_dir", lambda: None)
    monkeypatch.setattr(ps, "run_resonant_stage", lambda data, out, **kw: calls.append((data, out)) or
                        ps.StageResult(out, data, ps.SPEC_S))
    lines = []
    res = ps.run_demo_stage(tmp_path, report=False, progress=lines.append)
    data = tmp_path / "resonant-stage" / "dataset"
    assert calls == [(data, tmp_path / "resonant-stage")] and res.seconds["total"] > 0
    assert _digest(data / "frf_z.csv") == _digest(DATASET / "frf_z.csv")
    assert "regenerating the resonant stage's dataset" in lines[0] and "seed 2718" in lines[0]


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    from piezo_ident.pipeline_stage import run_demo_stage

    out = tmp_path_factory.mktemp("demo")
    return out, run_demo_stage(out)


@pytest.mark.slow
def test_the_chain_meets_the_fast_spec_on_the_true_device(chain):
    from piezo_ident.pipeline_stage import SPEC_S, STEP_UM

    out, res = chain
    assert res.out_dir == out / "resonant-stage" and res.passed
    for kind, val in res.validation.items():
        assert val.passed, (kind, val.reasons)
        assert res.synthesis[kind].meets_spec
        for ax, a in val.axes.items():
            assert a.step_um == pytest.approx(STEP_UM[ax])
            assert a.worst_settling_time_s <= 1.15 * SPEC_S + 0.5 * TS, (kind, ax, a)
            assert a.disturbance_settling_time_s <= 1.15 * SPEC_S + 0.5 * TS
            assert a.overshoot_pct <= 5.0
            assert abs(a.worst_static_error_um) <= sd.NOISE_UM, (kind, ax, a)
    from piezo_ident.control.imc.voltage import NEGLIGIBLE_STEP_LOSS

    for des in res.synthesis["broadband"].designs.values():
        assert des.resonance is not None and des.resonance.robust
        # a full-range step stays within ±10 V at 5 ms (to the last µV the synthesis does not warn about)
        assert des.voltage.max_step_um >= (1 - NEGLIGIBLE_STEP_LOSS) * des.voltage.step_um
    # the hysteresis: at the sensor noise, no delay of its own (the delay is D's)
    for ax, fit in res.hysteresis_fits.items():
        assert fit.section["delay_samples"] == 0
        assert fit.fitter.metrics_.rms_error_um < 1.25 * sd.NOISE_UM
        assert fit.section["validation"]["rms_error_um"] < 1.25 * sd.NOISE_UM
    # the faster specs: the design decides per mode and says when it is no longer robust
    survey = {(r["spec_s"], r["axis"]): r for r in res.survey}
    assert not survey[(0.001, "y")]["robust"] and survey[(0.001, "y")]["suggested_s"] > 0.001
    assert all(r["max_step_um"] <= r["full_range_um"] + 1e-9 for r in res.survey)
    assert survey[(0.003, "y")]["max_step_um"] < survey[(0.003, "y")]["full_range_um"]


@pytest.mark.slow
def test_the_chain_writes_models_controllers_export_and_its_page(chain):
    out, res = chain
    stage = out / "resonant-stage"
    model = json.loads((stage / "model.json").read_text())
    frf = json.loads((stage / "model_frf.json").read_text())
    for ax in ("y", "z"):
        assert model["axes"][ax]["dynamics"]["kind"] == "broadband"
        assert model["axes"][ax]["dynamics"]["source"] == [f"broadband_{ax}.csv.gz"]
        assert frf["axes"][ax]["dynamics"]["kind"] == "frf"
        assert frf["axes"][ax]["hysteresis"] == model["axes"][ax]["hysteresis"]
    for name in ("controller.json", "controller_frf.json", "export/piezo_controller.c",
                 "export/piezo_controller.h", "export/piezo_controller.m", "report.md", "report.html"):
        assert (stage / name).is_file(), name
    md = (stage / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert sorted(links) == ["figures/stage_bode.png", "figures/stage_closed_loop_steps.png",
                             "figures/stage_y_broadband.png", "figures/stage_z_broadband.png"]
    for section in ("## Dynamics from the FRF and from the broadband record", "## Closed loop at 5 ms",
                    "## Faster specs", "## Beside the paper's cantilever", "| y | **truth** |"):
        assert section in md, section
    html = (stage / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(links)
    for path in stage.rglob("*"):
        if path.suffix in (".json", ".md", ".html"):
            text = path.read_text()
            assert str(out) not in text and str(ROOT) not in text and "/tmp/" not in text, path.name
    summary = json.loads(json.dumps(res.summary(), allow_nan=False))
    assert summary["passed"] is True and set(summary["identification"]) == {"y", "z"}
    assert res.seconds["total"] > 0


@pytest.mark.slow
def test_the_committed_page_is_what_the_chain_makes(chain):
    """reports/paper-cantilever/resonant-stage regenerates: the same figures, tables of the same shape, the
    same settling times (within a sample) and identified modes (within 0.01 Hz)."""
    out, _ = chain
    fresh = (out / "resonant-stage" / "report.md").read_text()
    committed = (COMMITTED / "report.md").read_text()
    assert re.findall(r"\]\((figures/[^)]+)\)", committed) == re.findall(r"\]\((figures/[^)]+)\)", fresh)
    for f in re.findall(r"\]\((figures/[^)]+)\)", committed):
        assert (COMMITTED / f).is_file(), f
    rows = [ln for ln in fresh.splitlines() if ln.startswith("| ")]
    old = [ln for ln in committed.splitlines() if ln.startswith("| ")]
    assert len(rows) == len(old)
    for a, b in zip(old, rows):
        na, nb = re.findall(r"[-+]?\d+(?:\.\d+)?", a), re.findall(r"[-+]?\d+(?:\.\d+)?", b)
        assert len(na) == len(nb), (a, b)
        tol = 0.15 if " ms" in a else 0.01
        for x, y in zip(na, nb):
            assert abs(float(x) - float(y)) <= tol or x == y, (a, b)
