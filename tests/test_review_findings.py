"""Messages a review found misleading: each test failed before its fix.

- a broadband record the linear model explains poorly (a hysteretic device) passed the residual-input
  correlation test silently; it now gets a warning naming the fit %;
- a frequency response with too few points gave a sentence without the file's name;
- a delay's ± had no unit;
- synth-imc printed an infinite margin as "below 1e+300 (1e+302 %)" and claimed the coupling cancelled when the
  cross terms did not lower the predicted peak.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main
from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.identify.dynamics import fit_broadband
from piezo_ident.models.hysteresis import PIModel
from tests._dyn_plants import TS, prbs, record, two_mode_stage


def test_a_hysteretic_broadband_record_warns_that_the_linear_model_explains_little():
    u = np.random.default_rng(4).uniform(-1.0, 1.0, 20_000)      # random levels: the play operator is not linear
    # a strongly hysteretic device in front of the stage: a play operator as wide as a quarter of the input's span
    pi = PIModel(radii=np.array([0.0, 0.5]), weights=np.array([0.2, 1.0]), offset=0.0)
    h = pi.output(u)
    _, y = record(two_mode_stage(), 1.0, 0, h, 0.002, seed=5)
    with pytest.warns(PiezoIdentWarning, match=r"explains only [0-9.]+ % of the broadband record"):
        fit_broadband(u, y, TS)


def test_a_linear_broadband_record_does_not_warn():
    u = prbs(20_000, seed=4)
    u, y = record(two_mode_stage(), 1.5, 2, u, 0.02, seed=6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        est = fit_broadband(u, y, TS)
    assert est.metrics["fit_percent"] > 90.0
    text = est.text() if hasattr(est, "text") else ""
    if "input delay" in text:
        assert " ms" in text.split("input delay", 1)[1].split("\n", 1)[0].split("±", 1)[1]


def test_too_few_frequency_points_name_the_file(tmp_path):
    f = tmp_path / "short.csv"
    f.write_text("f,re,im\n10,1,0\n100,0.9,-0.3\n1000,0.1,-0.5\n")
    out = tmp_path / "m.json"
    res = CliRunner().invoke(main, ["fit-dynamics", str(f), "--axis", "y", "-o", str(out)])
    assert res.exit_code == 2, res.output
    assert "short.csv" in res.output and "Traceback" not in res.output
    assert not out.exists()


def test_synth_imc_margin_and_cancellation_wording():
    from types import SimpleNamespace

    from piezo_ident.cli.synth_imc import _coupling_state, _cross_margin

    assert "any size" in _cross_margin(1e300) and "e+" not in _cross_margin(1e300)
    assert _cross_margin(0.42) == "below 42 %"
    weak = SimpleNamespace(decoupled=True, predicted={"y": 0.0195, "z": 0.0195},
                           predicted_decentralised={"y": 0.0195, "z": 0.0195})
    assert "do not lower" in _coupling_state(weak)
    strong = SimpleNamespace(decoupled=True, predicted={"y": 0.0004, "z": 0.0013},
                             predicted_decentralised={"y": 0.008, "z": 0.017})
    assert _coupling_state(strong).startswith("cancelled") and "2x2 IMC" in _coupling_state(strong)


def test_a_settling_time_in_milliseconds_typed_as_seconds_is_said(tmp_path):
    """A new user typed --settling-time 20 meaning 20 ms: the design ran for 20 s without a word."""
    import warnings as _w

    from piezo_ident.control.imc.synthesis import synthesize_controller
    from piezo_ident.errors import PiezoIdentWarning
    from piezo_ident.io.modelfile import load_model

    from pathlib import Path

    model = load_model(Path(__file__).resolve().parents[1] / "reports" / "paper-cantilever" / "model.json")
    with _w.catch_warnings(record=True) as caught:
        _w.simplefilter("always")
        synthesize_controller(model, 20.0, axes=("y",), decouple="off")
    said = [str(w.message) for w in caught if issubclass(w.category, PiezoIdentWarning)]
    assert any("20 s is long" in m and "20 ms is 0.02" in m for m in said), said
    with _w.catch_warnings(record=True) as caught:
        _w.simplefilter("always")
        synthesize_controller(model, 0.02, axes=("y",), decouple="off")
    assert not any("is long for a piezo stage" in str(w.message) for w in caught)


def test_fit_all_on_a_plan_not_yet_recorded_says_to_record_it(tmp_path):
    """A new user ran fit-all on the plan excite wrote: the sentence named the missing column only."""
    runner = CliRunner()
    assert runner.invoke(main, ["excite", "-o", str(tmp_path / "plan"), "--duration", "short"]).exit_code == 0
    res = runner.invoke(main, ["fit-all", str(tmp_path / "plan"), "-o", str(tmp_path / "m.json")])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "no measurement yet" in res.output and "simulate-plan" in res.output
    assert not (tmp_path / "m.json").exists()
