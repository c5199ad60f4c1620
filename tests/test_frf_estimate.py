"""piezo-ident frf: non-parametric responses from periodic multisines and from PRBS records, into fit-dynamics."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main
from piezo_ident.errors import InputError
from piezo_ident.identify.frf_estimate import estimate_frf, input_period
from tests._dyn_plants import TS, prbs, record, two_mode_stage

GAIN = 1.5


def _multisine_periods(period: int, periods: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    k = np.arange(1, period // 2 - 1)
    spec = np.zeros(period // 2 + 1, dtype=complex)
    spec[k] = np.exp(2j * np.pi * rng.random(k.size))
    one = np.fft.irfft(spec, period)
    return np.tile(one / np.max(np.abs(one)), periods)


def _sampled_truth(f_hz):
    b, a = two_mode_stage().sensor_tf(TS)
    z = np.exp(-2j * np.pi * np.asarray(f_hz) * TS)
    return GAIN * np.polyval(b[::-1], z) / np.polyval(a[::-1], z)


def test_periodic_multisine_is_averaged_over_periods():
    u = _multisine_periods(1024, 6)
    _, y = record(two_mode_stage(), GAIN, 0, u, 0.002, seed=1)
    assert input_period(u) == 1024
    est = estimate_frf([(u, y)], TS)
    assert est.method == "periodic" and est.averages == 5
    truth = _sampled_truth(est.frequency_hz)
    low = est.frequency_hz < 1000.0
    rel = np.abs(est.response[low] / truth[low] - 1)
    # below 1 kHz, 5 periods of 2 nm noise against lines of tens of nm: well under 1 %
    assert np.median(rel) < 0.01, np.median(rel)
    assert np.all((est.coherence >= 0) & (est.coherence <= 1))


def test_prbs_gives_the_h1_estimate_with_coherence():
    u = prbs(2**15, seed=2)
    _, y = record(two_mode_stage(), GAIN, 0, u, 0.01, seed=3)
    est = estimate_frf([(u, y)], TS)
    assert est.method == "h1-welch"
    truth = _sampled_truth(est.frequency_hz)
    low = est.frequency_hz < 600      # high SNR (the response falls 40 dB by 5 kHz; 10 nm of noise)
    assert np.median(np.abs(est.response[low] / truth[low] - 1)) < 0.03
    assert np.median(est.coherence[low]) > 0.9


def test_a_constant_input_is_refused():
    with pytest.raises(InputError, match="constant"):
        estimate_frf([(np.ones(100), np.zeros(100))], TS)


def test_frf_command_writes_a_file_fit_dynamics_reads(tmp_path):
    u = _multisine_periods(512, 5, seed=4)
    _, y = record(two_mode_stage(), GAIN, 3, u, 0.002, seed=5)
    t = np.arange(u.size) * TS
    data = tmp_path / "ms.csv"
    pd.DataFrame({"t": t, "u_y": u, "y": y}).to_csv(data, index=False, float_format="%.17g")
    out = tmp_path / "frf.csv"
    res = CliRunner().invoke(main, ["frf", str(data), "--axis", "y", "-o", str(out), "--json"],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output.strip().splitlines()[-1])
    assert summary["method"] == "periodic" and summary["averages"] == 4
    table = pd.read_csv(out)
    assert list(table.columns) == ["f", "re", "im", "coherence"]
    res = CliRunner().invoke(main, ["fit-dynamics", str(out), "--axis", "y", "-o", str(tmp_path / "m.json"),
                                    "--sample-time", str(TS), "--json"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    fit = json.loads(res.output.strip().splitlines()[-1])
    assert abs(fit["static_gain"] / GAIN - 1) < 0.02
    assert abs(fit["delay_s"] - 3 * TS) < TS


def test_frf_command_bad_input_is_exit_2(tmp_path):
    data = tmp_path / "c.csv"
    pd.DataFrame({"t": np.arange(50) * TS, "u_y": np.ones(50), "y": np.zeros(50)}).to_csv(data, index=False)
    res = CliRunner().invoke(main, ["frf", str(data), "--axis", "y", "-o", str(tmp_path / "f.csv")])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert not (tmp_path / "f.csv").exists()
