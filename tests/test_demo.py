"""The main job: `piezo-ident demo` (excite, simulate-plan, fit-all, synth-imc, validate, export), and the
committed report it regenerates."""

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


def _uncertainty_table(md: str) -> dict:
    """Rows of the experiment page's uncertainty table: {(path, parameter, n): [value, std, relative std]}."""
    part = md.split("## The experiment", 1)[1].split("\n## ", 1)[0]
    rows, seen = {}, {}
    for line in part.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[1] in ("pole", "zero", "K"):
            n = seen[(cells[0], cells[1])] = seen.get((cells[0], cells[1]), 0) + 1
            rows[(cells[0], cells[1], n)] = cells[2:]
    return rows


def _numbers(cell: str) -> list[float]:
    return [float(x) for x in re.findall(r"[-+]?\d+(?:\.\d+)?", cell)]


#: what each figure the demo saved shows: {file name: {"title": suptitle, "axes": [per-axes dict]}}
FIGURES: dict = {}


def _recording_save_figure(original):
    def save(fig, path, *args, **kwargs):
        FIGURES[Path(path).name] = {
            "title": fig._suptitle.get_text() if fig._suptitle is not None else "",
            "axes": [{"title": ax.get_title(), "xlabel": ax.get_xlabel(), "ylabel": ax.get_ylabel(),
                      "legend": ax.get_legend() is not None, "n_artists": len(ax.lines) + len(ax.collections),
                      "lines": [(line.get_label(), line.get_zorder()) for line in ax.lines]}
                     for ax in fig.axes],
        }
        return original(fig, path, *args, **kwargs)
    return save


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    import sys

    import piezo_ident.report.common as common
    import piezo_ident.report.demo  # its figure modules, so their save_figure can be watched

    out = tmp_path_factory.mktemp("demo")
    original = common.save_figure
    watched = [m for name, m in list(sys.modules.items())
               if name.startswith("piezo_ident.report") and getattr(m, "save_figure", None) is original]
    with pytest.MonkeyPatch.context() as mp:
        for module in watched:
            mp.setattr(module, "save_figure", _recording_save_figure(original))
        # every figure drawn in this process, where save_figure is watched (test_worker: the other's are the same)
        mp.setattr(piezo_ident.report.demo, "FIGURES_ELSEWHERE", False)
        result = CliRunner().invoke(main, ["demo", "--out", str(out), "--json"])
    return out, result


@pytest.mark.slow  # the whole demo: 30-60 s, once for the module
def test_demo_passes_and_writes_everything(demo_run):
    out, result = demo_run
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["passed"] is True
    said = [line for line in result.stderr.splitlines() if line.startswith("warning:")]
    assert said and len(said) == len(set(said)), said       # each warning once (the comparison designs' too)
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
    # the chain: the plan written and played, every path fitted, the controller exported
    assert sorted(p.name for p in (out / "export").iterdir()) == ["piezo_controller.c", "piezo_controller.h",
                                                                 "piezo_controller.m"]
    assert summary["plan_fit"]["complete"] is True and len(summary["plan_fit"]["paths"]) == 4
    assert (out / "plan" / "plan.json").is_file()


@pytest.mark.slow  # the whole demo: 30-60 s, once for the module
def test_the_demo_plays_the_embedded_dataset(demo_run):
    """The demo's recorded plan (excite + simulate-plan on truth.json, seed 2012, in .mat) holds the embedded
    dataset's recordings: the same planned inputs, the same outputs to the 10 pm the CSV files are printed at."""
    import numpy as np

    from piezo_ident.io.plan import load_recordings, read_plan

    out, _ = demo_run
    embedded = ROOT / "datasets" / "paper-cantilever"
    mine, theirs = load_recordings(out / "plan"), load_recordings(embedded)
    plan = read_plan(embedded)
    assert [e.inputs_sha256 for e in read_plan(out / "plan").experiments] == [e.inputs_sha256 for e in plan.experiments]
    for e in plan.experiments:
        a, b = mine[e.file.replace(".csv.gz", ".mat")], theirs[e.file]
        for col in ("y", "z"):
            np.testing.assert_allclose(a[col], b[col], rtol=0, atol=6e-6, err_msg=f"{e.file} {col}")


@pytest.mark.slow  # the whole demo: 30-60 s, once for the module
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


@pytest.mark.slow  # the whole demo: 30-60 s, once for the module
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


@pytest.mark.slow  # the whole demo: 30-60 s, once for the module
def test_committed_report_is_what_the_demo_makes(demo_run):
    """The report in reports/ regenerates: same figures, same headline numbers (within a sample or a few nm)."""
    out, _ = demo_run
    committed = (COMMITTED / "report.md").read_text()
    fresh = (out / "report.md").read_text()
    assert re.findall(r"\]\((figures/[^)]+)\)", committed) == re.findall(r"\]\((figures/[^)]+)\)", fresh)
    for f in re.findall(r"\]\((figures/[^)]+)\)", committed):
        assert (COMMITTED / f).is_file(), f"reports/paper-cantilever/{f} is missing: regenerate the report"
    old, new = _uncertainty_table(committed), _uncertainty_table(fresh)
    assert old.keys() == new.keys() and len(old) >= 12
    for key in old:
        # the same plan, the same seed: the same fits up to the floating point of another machine
        (va, sa, ra), (vb, sb, rb) = (_numbers(c) for c in old[key]), (_numbers(c) for c in new[key])
        assert vb == pytest.approx(va, rel=1e-3), (key, old[key], new[key])
        assert sb == pytest.approx(sa, rel=0.02), (key, old[key], new[key])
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


def _strings(doc):
    if isinstance(doc, dict):
        for v in doc.values():
            yield from _strings(v)
    elif isinstance(doc, list):
        for v in doc:
            yield from _strings(v)
    elif isinstance(doc, str):
        yield doc


@pytest.mark.slow  # the whole demo: 30-60 s, once for the module
def test_provenance_names_files_never_a_machine_path_nor_the_staging_folder(demo_run):
    """Issue #11: the model's `source` fields held absolute paths and `dynamics_source` the demo's staging folder."""
    out, result = demo_run
    assert result.exit_code == 0, result.output
    machine = [str(out), str(out.resolve()), str(ROOT), "/tmp/", ".piezo-ident-"]
    for path in sorted(out.rglob("*")):
        if path.suffix not in (".json", ".md", ".html"):
            continue
        text = path.read_text()
        for fragment in machine:
            assert fragment not in text, f"{path.name} holds {fragment!r}"
        if path.suffix == ".json":
            for s in _strings(json.loads(text)):
                assert not Path(s).is_absolute() and "\\\\" not in s, f"{path.name} holds the path {s!r}"
    model = json.loads((out / "model.json").read_text())
    y = model["axes"]["y"]
    assert y["dynamics"]["source"] == ["steps_y.mat"]
    assert {s["source"] for s in y["dynamics"]["steps"]} == {"steps_y.mat"}
    assert y["dynamics"]["broadband_check"]["file"] == "broadband_y.mat"
    assert y["hysteresis"]["source"] == "hysteresis_y.mat"
    assert y["hysteresis"]["validation"]["source"] == "hysteresis_y_check.mat"
    assert y["hysteresis"]["fit"]["dynamics_source"] == "steps_y.mat (the step fit of fit-all)"
    assert model["axes"]["z"]["coupling"]["y"]["dynamics"]["source"] == ["steps_y.mat"]
    assert model["plan_fit"]["plan_dir"] == "plan"


@pytest.mark.slow  # the whole demo: 30-60 s, once for the module
def test_figures_label_every_axis_with_its_unit_and_show_the_compensated_curve(demo_run):
    """Issue #11: the compensated characteristic hid under its unit-slope line (no legend entry), the static
    design's figure carried the full design's title, some axes had no label."""
    out, result = demo_run
    assert result.exit_code == 0, result.output
    links = re.findall(r"\]\(figures/([^)]+)\)", (out / "report.md").read_text())
    assert set(links) <= set(FIGURES), set(links) - set(FIGURES)
    unit = re.compile(r"[\[(][^\])]+[\])]")
    for name in links:
        for ax in FIGURES[name]["axes"]:
            if ax["n_artists"]:
                assert unit.search(ax["xlabel"]) and unit.search(ax["ylabel"]), (name, ax["title"], ax)
    for ax in FIGURES["fig7_compensated.png"]["axes"]:
        assert ax["legend"], ax["title"]
        lines = dict(ax["lines"])
        if "unit slope (ideal)" in lines:           # a direct panel: the measured curve is drawn above the line
            assert lines["measured, compensated"] > lines["unit slope (ideal)"], ax
    for ax in FIGURES["hysteresis_y_compensated.png"]["axes"]:
        lines = dict(ax["lines"])
        measured = [z for label, z in lines.items() if label.startswith("measured against")]   # each panel's points
        assert len(measured) == 1 and measured[0] > lines["ideal: output = reference"], ax
    assert "static design" in FIGURES["fig9_static_design.png"]["title"]
    assert "static design" not in FIGURES["fig9_closed_loop_steps.png"]["title"]
    # the paper's "the static error is null", said as the paper says it, not as a JSON null
    paper = _paper_table((out / "report.md").read_text())["static error y / z"][0]
    assert paper != "null" and "0" in paper and "the static error is null" in paper


@pytest.mark.slow  # the whole demo: 30-60 s, once for the module
def test_the_demo_runs_the_second_device_and_links_its_page(demo_run):
    """Issue #12: the second embedded device (the resonant stage of datasets/resonant-stage), identified from a
    broadband record and an FRF and controlled at 5 ms, beside the paper's cantilever: on its own page in
    DIR/resonant-stage, linked from the cantilever's; its spec met on the true device (within 15 %, overshoot
    <= 5 %)."""
    out, result = demo_run
    assert result.exit_code == 0, result.output
    stage = json.loads(result.stdout.strip().splitlines()[-1])["resonant_stage"]
    assert stage["passed"] is True and stage["settling_time_s"] == 0.005
    for kind in ("broadband", "frf"):
        for ax in ("y", "z"):
            a = stage["validation"][kind][ax]
            assert a["worst_settling_time_s"] <= 1.15 * 0.005 + 0.5e-4, (kind, ax, a)
            assert a["overshoot_pct"] <= 5.0
            assert abs(stage["identification"][ax][kind]["frequency_error"]) < 0.01
    md = (out / "report.md").read_text()
    assert "## The second embedded device: a resonant stage" in md
    assert "[resonant-stage/report.html](resonant-stage/report.html)" in md
    assert '<a href="resonant-stage/report.html">' in (out / "report.html").read_text()
    page = out / "resonant-stage" / "report.md"
    assert page.is_file() and (out / "resonant-stage" / "report.html").is_file()
    assert "# piezo-ident report: a resonant flexure stage" in page.read_text()
    assert (out / "resonant-stage" / "export" / "piezo_controller.c").is_file()
