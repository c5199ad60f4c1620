"""Foundation: D(s) and its sampling convention, the play operator, the simulated plant, the embedded
dataset, the CLI shell and the installed layout."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident import __version__
from piezo_ident.models.dynamics import Dynamics, paper_dynamics
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.models.play import pi_output, play_bank
from piezo_ident.simulate.plant import Cantilever, paper_cantilever

REPO = Path(__file__).resolve().parents[1]
TS = 2e-4


# --------------------------------------------------------------------------- (a) D(s)


def _all_test_dynamics() -> dict[str, Dynamics]:
    d = dict(paper_dynamics())
    d["strictly proper"] = Dynamics(zeros=[], poles=[-2100.0, -180.0])
    d["relative degree 1"] = Dynamics(zeros=[-6000.0], poles=[-1900.0, -160.0])
    d["non-minimum phase"] = Dynamics(zeros=[4000.0], poles=[-900.0 + 1500j, -900.0 - 1500j])
    return d


@pytest.mark.parametrize("name", list(_all_test_dynamics()))
def test_dc_gain_is_one(name):
    import control

    dyn = _all_test_dynamics()[name]
    assert abs(dyn(0.0) - 1.0) < 1e-12
    assert control.dcgain(dyn.to_tf()) == pytest.approx(1.0, abs=1e-12)
    b, a = dyn.sensor_tf(TS)
    assert b[0] == 0.0 and a[0] == 1.0
    assert np.sum(b) / np.sum(a) == pytest.approx(1.0, abs=1e-9)


def _sensor_vs_control(dyn: Dynamics, u: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """(m from sensor_tf, the same computed from python-control's ZOH response).

    python-control's ZOH model gives ``y_k = C x_k + D u_k``: the output at ``t = kT`` just after the
    hold switched to ``u_k``.  The sensor reads the left limit ``m_k = y(kT-) = C x_k + D u_{k-1}``
    (contract section 3), hence ``m_k = y_k - D (u_k - u_{k-1})`` with ``u_{-1} = 0`` (at rest).
    """
    import control
    from scipy.signal import lfilter

    sysd = control.sample_system(dyn.to_tf(), ts, method="zoh")
    feedthrough = float(np.asarray(control.ss(sysd).D).ravel()[0])
    t = np.arange(u.size) * ts
    y = np.asarray(control.forced_response(sysd, T=t, U=u).outputs).ravel()
    u_prev = np.concatenate([[0.0], u[:-1]])
    b, a = dyn.sensor_tf(ts)
    return lfilter(b, a, u), y - feedthrough * (u - u_prev)


@pytest.mark.parametrize("name", list(_all_test_dynamics()))
def test_sensor_step_response_matches_python_control_zoh(name):
    import control
    from scipy.signal import lfilter

    dyn = _all_test_dynamics()[name]
    n = 400
    sysd = control.sample_system(dyn.to_tf(), TS, method="zoh")
    resp = control.step_response(sysd, T=np.arange(n) * TS)
    y = np.asarray(resp.outputs).ravel()
    feedthrough = float(np.asarray(control.ss(sysd).D).ravel()[0])
    b, a = dyn.sensor_tf(TS)
    m = lfilter(b, a, np.ones(n))
    # for a unit step u_k - u_{k-1} is 1 at k = 0 and 0 afterwards
    expected = y.copy()
    expected[0] -= feedthrough
    np.testing.assert_allclose(m, expected, rtol=0, atol=1e-9)
    assert m[0] == 0.0  # read before the step is applied
    assert m[-1] == pytest.approx(1.0, abs=1e-3)  # settled to D(0) = 1 after 80 ms


@pytest.mark.parametrize("name", ["y", "z"])
def test_sensor_response_to_arbitrary_input_matches_python_control(name):
    dyn = paper_dynamics()[name]
    u = np.random.default_rng(7).uniform(-10, 10, 300)
    m, expected = _sensor_vs_control(dyn, u, TS)
    np.testing.assert_allclose(m, expected, rtol=0, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(
    poles=st.lists(st.floats(-20000.0, -20.0), min_size=1, max_size=3),
    zeros=st.lists(st.floats(-30000.0, -50.0) | st.floats(50.0, 30000.0), max_size=3),
)
def test_sensor_convention_holds_for_random_dynamics(poles, zeros):
    zeros = zeros[: len(poles)]
    dyn = Dynamics(zeros=zeros, poles=poles)
    assert abs(dyn(0.0) - 1.0) < 1e-9
    u = np.random.default_rng(1).uniform(-1, 1, 120)
    m, expected = _sensor_vs_control(dyn, u, TS)
    # python-control samples the transfer-function form: with nearly repeated poles and slow zeros it is
    # off by up to 1e-8 of the peak against a 40-digit partial-fraction reference (poles -12025, -12323,
    # -12419, zeros -54, 50, 50: 1.005e-8), the project's cascade by 3e-11 (tests/test_delay_integration.py
    # holds ours to that reference on those cases); a convention error (a sample late, the feedthrough
    # read after the input) is of the order of the output itself
    np.testing.assert_allclose(m, expected, rtol=0, atol=1e-7 * max(1.0, np.abs(expected).max()))


# --------------------------------------------------------------------------- (b) play operator


def test_play_bank_and_pi_output_hand_computed():
    # radius 0 follows u; radius 1 starts at 0.5 and is dragged only when |u - p| would exceed 1:
    #   u = 1   : p in [0, 2]     -> stays 0.5
    #   u = 2   : p in [1, 3]     -> pushed up to 1
    #   u = 0.5 : p in [-0.5, 1.5]-> stays 1
    #   u = -1  : p in [-2, 0]    -> pushed down to 0
    #   u = 0   : p in [-1, 1]    -> stays 0
    u = np.array([1.0, 2.0, 0.5, -1.0, 0.0])
    p = play_bank(u, [0.0, 1.0], initial_state=[0.0, 0.5])
    np.testing.assert_array_equal(p, [[1.0, 0.5], [2.0, 1.0], [0.5, 1.0], [-1.0, 0.0], [0.0, 0.0]])
    # H = 0.1 + 2 p_0 + 0.5 p_1
    expected = [2.35, 4.6, 1.6, -1.9, 0.1]
    np.testing.assert_allclose(pi_output(u, [0.0, 1.0], [2.0, 0.5], 0.1, [0.0, 0.5]), expected, atol=1e-15)
    model = PIModel(radii=[0.0, 1.0], weights=[2.0, 0.5], offset=0.1, initial_state=[0.0, 0.5])
    np.testing.assert_allclose(model.output(u), expected, atol=1e-15)


def test_play_operator_wipes_out_memory_on_a_large_excursion():
    # after u sweeps beyond +-r every initial state is forgotten: p = u - r on the way up
    u = np.linspace(0.0, 6.0, 61)
    radii = np.array([0.5, 1.5, 3.0])
    for p0 in ([-3.0, 2.0, 0.0], [1.0, -1.0, 3.0]):
        p = play_bank(u, radii, initial_state=p0)
        np.testing.assert_allclose(p[-1], 6.0 - radii, atol=1e-15)


# --------------------------------------------------------------------------- (c) the plant


def _drive(axis: str, u_axis: np.ndarray) -> dict[str, np.ndarray]:
    u = {a: np.zeros(u_axis.size) for a in ("y", "z")}
    u[axis] = u_axis
    return u


@pytest.mark.parametrize("axis", ["y", "z"])
def test_plant_about_30_um_at_10_v_and_coupling_of_a_few_percent(axis):
    plant = paper_cantilever()
    other = "z" if axis == "y" else "y"
    step = plant.simulate(_drive(axis, np.full(2500, 10.0)))  # 0.5 s: settled (slowest pole 165 rad/s)
    assert 27.0 < step[axis][-1] < 33.0
    t = np.arange(20000) * TS  # two periods of 0.5 Hz
    sine = plant.simulate(_drive(axis, 10.0 * np.sin(2 * np.pi * 0.5 * t)))
    ratio = np.ptp(sine[other]) / np.ptp(sine[axis])
    assert 0.01 < ratio < 0.06, ratio
    # a hysteresis loop, not a line: at u = 0 the falling branch (t = 3 s) lies above the rising one (t = 2 s)
    width = sine[axis][15000] - sine[axis][10000]
    assert 1.0 < width < 0.3 * np.ptp(sine[axis]), width


def test_plant_clips_voltages_and_reads_sensor_before_the_new_input():
    plant = paper_cantilever()
    u = np.r_[np.zeros(10), np.full(490, 20.0)]
    over = plant.simulate(_drive("y", u))
    at_limit = plant.simulate(_drive("y", np.clip(u, -10.0, 10.0)))
    np.testing.assert_array_equal(over["y"], at_limit["y"])
    assert over["y"][10] == 0.0  # the step applied at k = 10 is seen from k = 11 on
    assert abs(over["y"][11]) > 0.01  # (D_y has a right-half-plane zero: the first move is downwards)


def test_plant_sensor_noise_and_quantisation():
    plant = paper_cantilever()
    rest = plant.simulate(_drive("y", np.zeros(20000)), rng=np.random.default_rng(5))
    for ax in ("y", "z"):
        # 20 nm Gaussian plus uniform rounding of a 10 nm quantum: sqrt(0.02^2 + 0.01^2/12) = 20.2 nm
        assert 0.0185 < np.std(rest[ax]) < 0.0220
        assert abs(np.mean(rest[ax])) < 1e-3
        q = rest[ax] / 0.01
        np.testing.assert_allclose(q, np.round(q), atol=1e-9)
    again = plant.simulate(_drive("y", np.zeros(20000)), rng=np.random.default_rng(5))
    np.testing.assert_array_equal(again["y"], rest["y"])  # all randomness through the Generator


# --------------------------------------------------------------------------- (d) the dataset


@pytest.mark.slow
def test_dataset_regenerates_bit_for_bit(tmp_path):
    # the recorded plan (excite + simulate-plan, csv.gz), the paper's experiment, truth.json and README.md: 20 s
    from piezo_ident.simulate.dataset import make_paper_dataset

    shipped = REPO / "datasets" / "paper-cantilever"
    written = make_paper_dataset(tmp_path / "ds")
    names = sorted(p.name for p in written)
    assert names == sorted(p.name for p in shipped.iterdir())
    for name in names:
        assert (tmp_path / "ds" / name).read_bytes() == (shipped / name).read_bytes(), name


def test_the_dataset_is_the_recorded_default_plan():
    """Every file plan.json lists is there and passes the plan's checks (inputs, length, sample time, y and z),
    and the plan is the one excite writes by default (same files, same inputs)."""
    from piezo_ident.identify.plan import design_plan
    from piezo_ident.io.plan import load_recordings, read_plan

    shipped = REPO / "datasets" / "paper-cantilever"
    plan = read_plan(shipped)
    recs = load_recordings(shipped, plan)
    fresh = design_plan()
    assert [e.file for e in plan.experiments] == [e.file + ".gz" for e in fresh.experiments]
    assert [e.inputs_sha256 for e in plan.experiments] == [e.inputs_sha256 for e in fresh.experiments]
    for rec in recs.values():
        assert {"y", "z"} <= set(rec.columns)


def test_dataset_reads_back_through_the_recording_reader():
    from piezo_ident.io.recording import load_axis_data

    d = load_axis_data(REPO / "datasets" / "paper-cantilever" / "sine_y_10V.csv.gz", "y")
    assert d.n_samples == 100000 and d.sample_time_s == pytest.approx(TS, rel=1e-9)
    assert 27.0 < d.output_um.max() < 33.0
    truth = json.loads((REPO / "datasets" / "paper-cantilever" / "truth.json").read_text())
    assert truth["schema"] == "piezo-ident/model" and set(truth["axes"]) == {"y", "z"}


# --------------------------------------------------------------------------- (e) the CLI shell


def test_cli_help_and_version():
    from piezo_ident.cli.main import main

    runner = CliRunner()
    res = runner.invoke(main, ["--help"])
    assert res.exit_code == 0
    for name in main.list_commands(None):
        assert name in res.output
    res = runner.invoke(main, ["--version"])
    assert res.exit_code == 0
    assert __version__ in res.output and "piezo-ident" in res.output


def test_every_command_has_help_text():
    from piezo_ident.cli.main import main

    expected = {"fit-hysteresis", "fit-dynamics", "synth-imc", "validate", "export", "demo"}
    assert expected <= set(main.list_commands(None))
    runner = CliRunner()
    for name in main.list_commands(None):
        cmd = main.get_command(None, name)
        assert cmd.help and cmd.help.strip(), name
        assert cmd.get_short_help_str().strip(), name
        res = runner.invoke(main, [name, "--help"])
        assert res.exit_code == 0, (name, res.output)
        assert "Usage:" in res.output and cmd.help.split()[0] in res.output


HEAVY = ("scipy", "cvxpy", "control", "matplotlib", "pandas", "numba")


def test_cli_import_stays_light():
    code = (
        "import sys, json; import piezo_ident.cli.main; "
        f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert json.loads(out.stdout) == []


# --------------------------------------------------------------------------- (f) the wheel


def _build_wheel(src: Path, out: Path) -> Path | None:
    base = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(src)]
    for extra in (["--no-build-isolation"], []):  # the venv's setuptools first; else an isolated build
        try:
            proc = subprocess.run(base + extra, capture_output=True, text=True, timeout=240)
        except subprocess.TimeoutExpired:
            continue
        wheels = sorted(out.glob("piezo_ident-*.whl"))
        if proc.returncode == 0 and wheels:
            return wheels[0]
    return None


def test_wheel_installs_cli_inside_the_package(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(
        REPO, src,
        ignore=shutil.ignore_patterns(".git", ".venv", ".ci-venv", "__pycache__", "*.egg-info", "build", "dist",
                                      ".pytest_cache", ".hypothesis", "datasets", "reports", "out", "*.nbi", "*.nbc"),
    )
    wheel = _build_wheel(src, tmp_path / "wheels")
    if wheel is None:
        pytest.skip("could not build a wheel here (no network for an isolated build, and the venv's setuptools "
                    "is older than pyproject's build requirement)")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "piezo_ident/cli/main.py" in names
    assert not any(n.startswith("cli/") for n in names)
    for module in (REPO / "cli").glob("*.py"):
        assert f"piezo_ident/cli/{module.name}" in names, module.name
    # every subpackage of the source tree is shipped (the package list in pyproject is explicit)
    for init in (REPO / "piezo_ident").rglob("__init__.py"):
        rel = init.relative_to(REPO).as_posix()
        assert rel in names, rel
    entry = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry).decode()
    assert "piezo-ident = piezo_ident.cli.main:run" in text


def test_plant_from_model_refuses_malformed_voltage_limits():
    from piezo_ident.errors import ModelError

    doc = paper_cantilever().to_model()
    assert Cantilever.from_model(doc).voltage_limits_v == (-10.0, 10.0)
    for bad in ([-10.0], [10.0, -10.0], "ab", [0.0, float("inf")]):
        doc["axes"]["z"]["voltage_limits"] = bad
        with pytest.raises(ModelError, match="axis z: voltage_limits"):
            Cantilever.from_model(doc)


def test_plant_from_model_gives_each_axis_its_own_voltage_range():
    # each input is clipped to its own amplifier's range, in open loop and in the compiled closed loop
    # (tests/test_loop.py checks the kernel against the independent loop with two ranges)
    doc = paper_cantilever().to_model()
    doc["axes"]["y"]["voltage_limits"] = [0.0, 100.0]
    plant = Cantilever.from_model(doc)
    assert plant.limits("y") == (0.0, 100.0) and plant.limits("z") == (-10.0, 10.0)
    assert plant.to_model()["axes"]["y"]["voltage_limits"] == [0.0, 100.0]
    u = {"y": np.linspace(-20.0, 50.0, 400), "z": np.linspace(-20.0, 50.0, 400)}
    wide = Cantilever(paths=plant.paths, sample_time_s=plant.sample_time_s, voltage_limits_v=(-1e3, 1e3))
    want = wide.noiseless_output({"y": np.clip(u["y"], 0.0, 100.0), "z": np.clip(u["z"], -10.0, 10.0)})
    got = plant.noiseless_output(u)
    assert all(np.array_equal(got[a], want[a]) for a in ("y", "z"))
    doc["axes"]["z"]["voltage_limits"] = [0.0, 100.0]
    assert Cantilever.from_model(doc).voltage_limits_v == (0.0, 100.0)
    del doc["axes"]["y"]["voltage_limits"], doc["axes"]["z"]["voltage_limits"]
    assert Cantilever.from_model(doc).voltage_limits_v == (-10.0, 10.0)
    from piezo_ident.errors import ModelError

    doc["axes"]["y"]["coupling"]["q"] = doc["axes"]["y"]["coupling"]["z"]
    with pytest.raises(ModelError, match="axis y of the model has a coupling from q, which is not an axis"):
        Cantilever.from_model(doc)
    with pytest.raises(ModelError, match="name the axes y but its axes are y, z"):
        Cantilever(paths=plant.paths, voltage_limits_v={"y": (0.0, 1.0)})
    with pytest.raises(ModelError, match="of axis z must be finite with LOW < HIGH"):
        Cantilever(paths=plant.paths, voltage_limits_v={"y": (0.0, 1.0), "z": (2.0, 1.0)})


@pytest.mark.parametrize("argv, code, out, err", [
    (["--version"], 0, "piezo-ident, version", ""),
    (["fit-hysteresis", "nothere.csv", "--axis", "y", "-o", "m.json"], 2, "", "nothere.csv does not exist"),
])
def test_the_console_script_says_everything_and_keeps_the_exit_code(tmp_path, argv, code, out, err):
    """run() ends the process the usual way: what was printed arrives, the code is click's."""
    import subprocess
    import sys

    script = f"import sys; sys.argv = ['piezo-ident'] + {argv!r}; from piezo_ident.cli.main import run; run()"
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True)
    assert proc.returncode == code, proc.stderr
    assert out in proc.stdout and err in proc.stderr
    assert "Traceback" not in proc.stderr


def _console(argv: list, **kwargs):
    import subprocess
    import sys

    script = f"import sys; sys.argv = ['piezo-ident'] + {argv!r}; from piezo_ident.cli.main import run; run()"
    return subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE, text=True, **kwargs)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full here")
@pytest.mark.parametrize("argv", [["--version"], ["--help"], ["excite", "--help"]])
def test_a_full_standard_output_is_one_sentence_and_exit_1(argv):
    with open("/dev/full", "w") as full:
        proc = _console(argv, stdout=full)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert err.strip() == "Error: cannot write to the standard output: No space left on device."


@pytest.mark.parametrize("argv", [["--help"], ["excite", "-o", "plan"]])
def test_a_reader_that_leaves_ends_the_command_quietly(argv, tmp_path):
    import subprocess

    from piezo_ident.cli.common import BROKEN_PIPE_EXIT

    proc = _console(argv, stdout=subprocess.PIPE, cwd=tmp_path)
    proc.stdout.close()                       # before the command writes: its write finds no reader
    _, err = proc.communicate(timeout=60)
    assert proc.returncode in (BROKEN_PIPE_EXIT, 0)   # 0 only if it wrote into the pipe before it was closed
    assert err == ""
    assert "Traceback" not in err and "Error" not in err


@pytest.mark.parametrize("command", [["validate", "c.json", "--model", "m.json"], ["demo"],
                                     ["simulate-plan", "plan", "--device", "truth.json"]])
def test_a_negative_seed_is_refused_by_the_option(command, tmp_path):
    from click.testing import CliRunner

    from piezo_ident.cli.main import main

    result = CliRunner().invoke(main, command + ["--seed", "-1"])
    assert result.exit_code == 2 and "--seed" in result.output and "Traceback" not in result.output


def test_every_command_says_a_failing_standard_output_as_such():
    # the commands' --help is printed while their arguments are parsed: PiezoCommand words its failure
    from piezo_ident.cli.common import PiezoCommand
    from piezo_ident.cli.main import main

    commands = [main.get_command(None, name) for name in main.list_commands(None)]
    assert commands and all(isinstance(c, PiezoCommand) for c in commands)


def test_group_help_lists_every_command_without_importing_one():
    import subprocess
    import sys

    code = ("import sys\n"
            "from click.testing import CliRunner\n"
            "from piezo_ident.cli.main import COMMANDS, main\n"
            "out = CliRunner().invoke(main, ['--help']).output\n"
            "assert all(name in out and line in out for name, (_, _, line) in COMMANDS.items()), out\n"
            "loaded = sorted(m for m in sys.modules if m.startswith('piezo_ident.cli.') and\n"
            "                m.rsplit('.', 1)[1] in {mod for mod, _, _ in COMMANDS.values()})\n"
            "print(loaded)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_every_listed_command_is_its_modules_command_and_unknown_ones_are_refused():
    from piezo_ident.cli.main import COMMANDS, main

    for name, (_, _, line) in COMMANDS.items():
        cmd = main.get_command(None, name)
        assert cmd is not None and cmd.name == name and cmd.get_short_help_str() == line
        assert len(f"  {name:<16}{line}") <= 80, name          # one line of an 80-column --help
    res = CliRunner().invoke(main, ["fit-hysterisis"])
    assert res.exit_code == 2 and "fit-hysterisis" in res.output
