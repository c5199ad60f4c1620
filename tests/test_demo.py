"""The main job: `piezo-ident demo` on the embedded dataset, and the committed report it regenerates."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main

ROOT = Path(__file__).resolve().parent.parent
COMMITTED = ROOT / "reports" / "paper-cantilever"


def _paper_table(md: str) -> dict[str, list[str]]:
    """Rows of the 'Beside the paper' table: {quantity: [paper, full design, static design]}."""
    part = md.split("## Beside the paper", 1)[1]
    rows = {}
    for line in part.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and not set(cells[0]) <= {"-"} and cells[0] != "quantity":
            rows[cells[0]] = cells[1:]
    return rows


def _numbers(cell: str) -> list[float]:
    return [float(x) for x in re.findall(r"[-+]?\d+(?:\.\d+)?", cell)]


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    result = CliRunner().invoke(main, ["demo", "--out", str(out), "--json"])
    return out, result


def test_demo_passes_and_writes_everything(demo_run):
    out, result = demo_run
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["passed"] is True
    for name in ("model.json", "controller.json", "controller_static.json", "controller_decentralised.json",
                 "report.md", "report.html"):
        assert (out / name).is_file(), name
    # the paper's headline numbers, on the identified model and on the simulated device (truth.json)
    for run in ("full", "full on device"):
        for ax in ("y", "z"):
            a = summary["validation"][run][ax]
            assert a["settling_time_s"] <= 0.022, (run, ax, a["settling_time_s"])
            assert abs(a["static_error_um"]) < 0.05
            assert a["coupling_peak_ratio"] < 0.02
    for ax in ("y", "z"):  # the paper's static design: about 30 ms, not 20
        assert summary["validation"]["static"][ax]["settling_time_s"] > 0.025


def test_demo_cancels_the_coupling_on_the_device(demo_run):
    """Issue #13 acceptance on the embedded dataset's chain, the simulated true device (truth.json), noise-free
    deflection: coupling peak <= 0.3 % of the step on both axes (the decentralised design: 0.8 and 1.7 %),
    settling within 10 % of the 20 ms spec, static error <= 50 nm."""
    out, result = demo_run
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert json.loads((out / "controller.json").read_text())["version"] == 2
    assert json.loads((out / "controller_decentralised.json").read_text())["version"] == 1
    for ax in ("y", "z"):
        a = summary["validation"]["full on device"][ax]
        d = summary["validation"]["decentralised on device"][ax]
        assert a["coupling_peak_ratio"] <= 0.003, (ax, a["coupling_peak_ratio"])
        assert a["worst_settling_time_s"] <= 1.1 * 0.02 + 0.5 * 2e-4, (ax, a["worst_settling_time_s"])
        assert abs(a["worst_static_error_um"]) <= 0.05, (ax, a["worst_static_error_um"])
        assert a["coupling_peak_ratio"] < 0.25 * d["coupling_peak_ratio"], (ax, a, d)
        # what synth-imc predicted on the identified model is what the device shows, within the sensor noise
        # the loop feeds back (20 nm on a 23 or 11 µm step: 0.1 to 0.2 %)
        assert abs(a["nominal_coupling_peak_ratio"] - a["coupling_peak_ratio"]) < 0.02 / abs(a["step_um"]) * 1.5


def test_report_links_every_figure_and_embeds_them(demo_run):
    out, _ = demo_run
    md = (out / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(links) >= 10
    for rel in links:
        assert (out / rel).is_file(), rel
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(links)
    assert "src=\"figures/" not in html  # self-contained


def test_committed_report_is_what_the_demo_makes(demo_run):
    """The report in reports/ regenerates: same figures, same headline numbers (within a sample or a few nm)."""
    out, _ = demo_run
    committed = (COMMITTED / "report.md").read_text()
    fresh = (out / "report.md").read_text()
    assert re.findall(r"\]\((figures/[^)]+)\)", committed) == re.findall(r"\]\((figures/[^)]+)\)", fresh)
    for f in re.findall(r"\]\((figures/[^)]+)\)", committed):
        assert (COMMITTED / f).is_file(), f"reports/paper-cantilever/{f} is missing: regenerate the report"
    old, new = _paper_table(committed), _paper_table(fresh)
    assert old.keys() == new.keys()
    for key in old:
        for a, b in zip(old[key][1:], new[key][1:]):
            na, nb = _numbers(a), _numbers(b)
            assert len(na) == len(nb), (key, a, b)
            # ms within about one sample (0.2 ms), nm within 2 nm, % within 0.05 percentage points
            tol = 0.25 if "ms" in a else 2.0 if "nm" in a else 0.05
            for x, y in zip(na, nb):
                assert abs(x - y) <= tol, (key, a, b)


def test_a_source_checkout_runs_the_demo_on_its_embedded_dataset():
    # after the move to piezo_ident/simulate/ this looked one folder too high and found nothing, so every demo
    # regenerated the dataset first (25 s of a 3-minute run on a loaded machine)
    from piezo_ident.simulate.dataset import default_dataset_dir

    assert default_dataset_dir() == ROOT / "datasets" / "paper-cantilever"
