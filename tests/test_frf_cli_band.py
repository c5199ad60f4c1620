"""fit-dynamics on a frequency-response file: --band, --weighting, the headline, and a negative K warned."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
from click.testing import CliRunner

from piezo_ident.cli.main import main
from tests._frf_stages import measure, stages


def _write(path: Path, f, h) -> Path:
    pd.DataFrame({"f": f, "re": h.real, "im": h.imag}).to_csv(path, index=False, float_format="%.17g")
    return path


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_band_and_weighting_are_used_and_said(tmp_path):
    f, _, h = measure(stages()[0], 0.02, seed=11, n_points=600)
    path = _write(tmp_path / "frf.csv", f, h)
    out = tmp_path / "model.json"
    res = _run("fit-dynamics", path, "--axis", "y", "-o", out, "--band", 1, 1000, "--weighting", "absolute",
               "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output.strip().splitlines()[-1])
    assert summary["metrics"]["weighting"] == "absolute"
    assert summary["metrics"]["band_hz"][1] <= 1000.0
    res = _run("fit-dynamics", path, "--axis", "y", "-o", out, "--band", 1, 1000)
    assert res.exit_code == 0, res.output
    assert "in-band error" in res.output and "absolute" not in res.output and "relative weighting" in res.output


def test_an_empty_band_is_one_sentence_exit_2(tmp_path):
    f, _, h = measure(stages()[0], 0.02, seed=12, n_points=200)
    path = _write(tmp_path / "frf.csv", f, h)
    res = CliRunner().invoke(main, ["fit-dynamics", str(path), "--axis", "y", "-o", str(tmp_path / "m.json"),
                                    "--band", "6000", "7000"])
    assert res.exit_code == 2
    assert "band" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "m.json").exists()


def test_a_negative_direct_gain_is_warned(tmp_path):
    f, _, h = measure(stages()[0], 0.01, seed=13, n_points=400)
    path = _write(tmp_path / "frf.csv", f, -h)
    res = _run("fit-dynamics", path, "--axis", "y", "-o", tmp_path / "m.json")
    assert res.exit_code == 0, res.output
    assert "negative" in res.output and "sign" in res.output


def test_own_column_names_and_rad_per_s_through_the_cli(tmp_path):
    f, _, h = measure(stages()[0], 0.02, seed=14, n_points=400)
    path = tmp_path / "analyser.csv"
    pd.DataFrame({"Omega": 2 * 3.141592653589793 * f, "Real": h.real, "Imag": h.imag}).to_csv(
        path, index=False, float_format="%.17g")
    res = _run("fit-dynamics", path, "--axis", "y", "-o", tmp_path / "m.json", "--freq-col", "Omega",
               "--freq-unit", "rad/s", "--response-col", "re=Real", "--response-col", "im=Imag", "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output.strip().splitlines()[-1])
    assert abs(summary["metrics"]["band_hz"][1] - f[-1]) < 1e-6 * f[-1]
    bad = CliRunner().invoke(main, ["fit-dynamics", str(path), "--axis", "y", "-o", str(tmp_path / "m2.json"),
                                    "--response-col", "re"])
    assert bad.exit_code == 2 and "QUANTITY=NAME" in bad.output
