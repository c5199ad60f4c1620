"""The C99 export: compiled with strict flags, driven by a harness, compared with Controller.replay.

Sequences are closed-loop recordings of the controller against the coupled
paper cantilever (``piezo_ident.simulate.loop.simulate_closed_loop``, sensor noise and
quantisation included): what the firmware would see.  The C code replays the
recorded ``r`` and ``m`` open loop, exactly as :meth:`Controller.replay` does.

Tolerances
----------
double: ``|U_C - U_py| <= 1e-12 * max|U_py|`` (both are IEEE double with the
same operations; only the order of the weighted sum differs).  Measured: a
few 1e-15 V.

float, open-loop replay: below twice a first-order rounding-error bound
computed from the controller and the double trajectory
(:func:`float_error_bound`, derivation in its docstring; the factor 2 covers
the neglected second-order terms).  That bound is a worst case and grows
linearly with the horizon, because the IMC loop holds an integrator (Q(1)
Ĝ(1) = 1) that integrates rounding errors; rounding the coefficients to float
also moves its pole off z = 1.  The observed replay error is 0.1-3 mV after
0.5 s (a regression guard asserts < 1e-3 of the voltage range).

float, closed loop: what the drift means on a real target.  The C code runs
inside a per-sample simulation of the coupled plant (ctypes): the feedback
closes the integrator, and the float build positions like the double build
within half a sensor quantum (measured <= 0.9 nm, bounded over 8 s); the
double build reproduces ``simulate_closed_loop`` to 1e-9 µm.
"""

from __future__ import annotations

import re
import subprocess
import warnings

import numpy as np
import pytest
from scipy.signal import lfilter

from piezo_ident.control.controller import AxisController, Controller
from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.models.dynamics import Dynamics, paper_dynamics
from piezo_ident.errors import InputError, ModelError, PiezoIdentWarning
from piezo_ident.export import controller_sha256, export_controller, normalised_json
from piezo_ident.export.harness import CHarness, find_cc
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.loop import simulate_closed_loop
from piezo_ident.simulate.plant import paper_cantilever

TS = 2e-4
N = 2500  # 0.5 s at 5 kHz
CC = find_cc()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc, gcc or clang) on the PATH: C export not compiled")


# --------------------------------------------------------------------------- controllers

def static_controller() -> Controller:
    """The paper's static design Q = F/K with K = 1 after compensation, F first order (tau = 20/3 ms)."""
    pc = paper_cantilever(TS)
    lam = np.exp(-TS / (0.02 / 3))
    axes = {}
    for ax in "yz":
        path = pc.paths[(ax, ax)]
        bg, ag = path.dynamics.sensor_tf(TS)
        axes[ax] = AxisController(path.hysteresis.inverse(), (-10.0, 10.0),
                                  DiscreteTF([1.0 - lam], [1.0, -lam]), DiscreteTF(bg, ag))
    return Controller(TS, axes)


def hand_built_controller() -> Controller:
    """Different orders per axis, offsets, non-zero initial states, limits that clip on both sides.

    y: compensator of a PI model with offset and initial state; Q = A_G F / B_G(1) with a
    double pole (second-order Q); Ĝ of D_y.  z: FIR Q (a = [1]); Ĝ of third order.
    """
    pc = paper_cantilever(TS)
    d = paper_dynamics()
    hy = pc.paths[("y", "y")].hysteresis
    hy = PIModel(hy.radii, hy.weights, offset=0.3, initial_state=[0.5, 0.4, 0.2, 0.0, 0.0, -0.1, 0.05])
    bg, ag = d["y"].sensor_tf(TS)
    lam = np.exp(-TS / (0.02 / 6))
    bq = np.convolve(ag, [(1.0 - lam) ** 2]) / bg.sum()
    y = AxisController(hy.inverse(), (-1.5, 8.2), DiscreteTF(bq, [1.0, -2.0 * lam, lam * lam]), DiscreteTF(bg, ag))
    hz = pc.paths[("z", "z")].hysteresis
    hz = PIModel(hz.radii, hz.weights, offset=-0.2, initial_state=np.linspace(0.3, -0.2, hz.radii.size))
    dz = Dynamics(zeros=d["z"].zeros, poles=np.concatenate([d["z"].poles, [-5000.0]]))
    bg, ag = dz.sensor_tf(TS)
    z = AxisController(hz.inverse(), (-1.4, 10.0), DiscreteTF([0.6, 0.4], [1.0]), DiscreteTF(bg, ag))
    return Controller(TS, {"y": y, "z": z}, extra={"note": "hand-built for the export tests"})


def imc_controller(decouple: str = "off") -> Controller:
    """The project's IMC design for the paper cantilever at 20 ms (decentralised: version 1)."""
    from piezo_ident.control.imc import synthesize_controller

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)  # about full-range steps; not the subject here
        return synthesize_controller(paper_cantilever(TS).to_model(), 0.02, decouple=decouple).controller


def mimo_controller() -> Controller:
    """The 2x2 IMC of the paper cantilever (cross terms: version 2)."""
    c = imc_controller("on")
    assert c.version == 2
    return c


CONTROLLERS = {"static": static_controller, "hand_built": hand_built_controller, "imc": imc_controller,
               "mimo": mimo_controller}
#: the float error bound below is derived for the version-1 loop
V1 = [name for name in CONTROLLERS if name != "mimo"]


def sequences(controller: Controller, seed: int = 7):
    """Closed-loop r and m (µm) of the paper's experiments: steps of 23 µm (y), 11 µm (z), then others,
    and a 2 µm output disturbance on y; sensor noise and quantisation from the plant."""
    k = np.arange(N)
    r = {"y": np.where(k < 50, 0.0, np.where(k < 1200, 23.0, 8.0)),
         "z": np.where(k < 300, 0.0, np.where(k < 1800, 11.0, -3.0))}
    dist = {"y": np.where(k >= 2000, 2.0, 0.0), "z": np.zeros(N)}
    res = simulate_closed_loop(controller, paper_cantilever(controller.sample_time_s), r, disturbance=dist,
                               rng=np.random.default_rng(seed))
    return res.r, res.m


# --------------------------------------------------------------------------- builds (cached per module)

@pytest.fixture(scope="module")
def builds(tmp_path_factory):
    cache = {}

    def get(name: str, float_type: str = "double"):
        key = (name, float_type)
        if key not in cache:
            controller = CONTROLLERS[name]()
            out = tmp_path_factory.mktemp(f"c_{name}_{float_type}")
            result = export_controller(controller, "c", out, float_type=float_type)
            extra = ("-Wdouble-promotion", "-Wconversion", "-Wshadow") if float_type == "float" else ("-Wshadow",)
            harness = CHarness.build(out, cc=CC, extra_flags=extra)
            r, m = sequences(controller)
            cache[key] = (controller, result, harness, r, m)
        return cache[key]

    return get


# --------------------------------------------------------------------------- the float error bound

U32 = 2.0 ** -24  # unit roundoff of IEEE single precision (round to nearest)


def _gamma(n: int) -> float:
    return n * U32 / (1.0 - n * U32)


def float_error_bound(ax: AxisController, r, m, ref) -> np.ndarray:
    """First-order bound on |U_float - U_double| per sample, for one axis.

    Derivation.  Every float operation is ``fl(a o b) = (a o b)(1 + d)``, |d| <= u = 2^-24, and
    storing a coefficient c as float gives c(1 + d).  A sum of n products with stored
    coefficients has an absolute error <= gamma_{n+2} * sum |c_i x_i| (gamma_n = n u / (1 - n u)).
    Call eps_G, eps_e, eps_Q the local errors of lines 2, 3 and 4 at each sample (line 3 includes
    the rounding of r and m to float); the computed trajectory then obeys

        A_Q dv = B_Q de + eps_Q,   A_G dyhat = B_G dv + eps_G,   de = dyhat + eps_e,

    so (A_Q A_G - B_Q B_G) dv = B_Q eps_G + B_Q A_G eps_e + A_G eps_Q and
    |dv_k| <= sum_j |h_G|_{k-j} eps_G_j + |h_e|_{k-j} eps_e_j + |h_Q|_{k-j} eps_Q_j with the
    impulse responses h of those three transfer functions (their l1 norm grows with k when
    Q(1) G(1) = 1: the IMC loop holds an integrator, so the bound grows with the horizon).
    The play operator is a clamp, 1-Lipschitz in each argument, so
    dp_i,k <= max(u |p_i,-1|, max_{j<=k} (dv_j + u r_i + u (|v_j| + r_i))); the weighted sum adds
    sum |w_i| dp_i + gamma_{n+2} (|offset| + sum |w_i p_i|); the clip is 1-Lipschitz and its
    limits are rounded (u |limit|).  Second-order terms (u^2) are dropped.
    """
    r = np.asarray(r, float)
    m = np.asarray(m, float)
    v, yhat, e = ref["v"], ref["yhat"], ref["e"]
    n = r.size
    bq, aq = ax.imc_controller.b, ax.imc_controller.a
    bg, ag = ax.internal_model.b, ax.internal_model.a

    def past(x, i):
        return np.concatenate([np.zeros(i), x[:-i]]) if i else x

    def local(terms):
        return _gamma(len(terms) + 2) * np.sum([np.abs(t) for t in terms], axis=0) if terms else np.zeros(n)

    eps_g = local([bg[i] * past(v, i) for i in range(1, bg.size)] + [ag[i] * past(yhat, i) for i in range(1, ag.size)])
    eps_e = _gamma(2) * (np.abs(r) + np.abs(m) + np.abs(m - yhat) + np.abs(e))
    eps_q = local([bq[i] * past(e, i) for i in range(bq.size)] + [aq[i] * past(v, i) for i in range(1, aq.size)])
    den = np.polysub(np.convolve(aq, ag)[::-1], np.convolve(bq, bg)[::-1])[::-1]  # coefficients in z^-1
    den = np.trim_zeros(den, "b")
    assert den[0] == 1.0
    imp = np.zeros(n)
    imp[0] = 1.0
    h_g = np.abs(lfilter(bq, den, imp))
    h_e = np.abs(lfilter(np.convolve(bq, ag), den, imp))
    h_q = np.abs(lfilter(ag, den, imp))
    dv = (np.convolve(h_g, eps_g)[:n] + np.convolve(h_e, eps_e)[:n] + np.convolve(h_q, eps_q)[:n])

    comp = ax.compensator
    radii, w, p0 = comp.radii, comp.weights, comp.initial_state
    # the double trajectory of the play operators
    p = np.empty((n, radii.size))
    state = p0.copy()
    for k in range(n):
        state = np.maximum(v[k] - radii, np.minimum(v[k] + radii, state))
        p[k] = state
    dlo = dv[:, None] + U32 * radii[None, :] + U32 * (np.abs(v)[:, None] + radii[None, :])
    dp = np.maximum(np.maximum.accumulate(dlo, axis=0), U32 * np.abs(p0)[None, :])
    du = dp @ np.abs(w) + _gamma(radii.size + 2) * (abs(comp.offset) + np.abs(p) @ np.abs(w))
    lim = U32 * max(abs(x) for x in ax.voltage_limits_v)
    return np.maximum(du, lim)


# --------------------------------------------------------------------------- tests

@needs_cc
@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_c_double_matches_replay(builds, name):
    controller, _, harness, r, m = builds(name)
    ref = controller.replay(r, m)
    u_c = harness.replay(r, m)
    for ax in "yz":
        scale = np.max(np.abs(ref["u"][ax]))
        np.testing.assert_allclose(u_c[ax], ref["u"][ax], rtol=0.0, atol=1e-12 * scale,
                                   err_msg=f"{name}, axis {ax}")


@needs_cc
def test_hand_built_exercises_clipping_and_operators(builds):
    # the comparison above means something only if both clip sides and the operators were used
    controller, _, _, r, m = builds("hand_built")
    ref = controller.replay(r, m)
    hits = {}
    for ax in "yz":
        lo, hi = controller.axes[ax].voltage_limits_v
        hits[ax] = (np.sum(ref["u"][ax] == lo), np.sum(ref["u"][ax] == hi))
    assert hits["y"][1] > 0 and hits["z"][0] > 0
    for ax in "yz":
        comp = controller.axes[ax].compensator
        state, moved = comp.initial_state.copy(), np.zeros(comp.radii.size, bool)
        for vk in ref["v"][ax]:
            new = np.maximum(vk - comp.radii, np.minimum(vk + comp.radii, state))
            moved |= new != state
            state = new
        # y (23 µm step) moves every play operator; z (11 µm) the ones with radius below ~11 µm
        assert moved.all() if ax == "y" else moved.sum() >= comp.radii.size // 2, (ax, moved)


@needs_cc
@pytest.mark.parametrize("name", V1)
def test_c_float_within_derived_bound(builds, name, record_property):
    controller, _, harness, r, m = builds(name, "float")
    ref = controller.replay(r, m)
    u_c = harness.replay(r, m)
    for ax in "yz":
        ax_ref = {key: ref[key][ax] for key in ("v", "yhat", "e")}
        bound = float_error_bound(controller.axes[ax], r[ax], m[ax], ax_ref)
        err = np.abs(u_c[ax] - ref["u"][ax])
        assert np.all(err <= 2.0 * bound), (name, ax, float(np.max(err / bound)))
        span = np.ptp(controller.axes[ax].voltage_limits_v)
        record_property(f"{name}_{ax}_float_max_err_V", float(err.max()))
        record_property(f"{name}_{ax}_float_bound_V", float(bound.max()))
        # Observed: a few mV after 0.5 s, growing with time (the IMC loop's integrator integrates the
        # rounding, and rounding the coefficients moves its pole off z = 1); the worst-case bound grows
        # linearly with the horizon.  Regression guard at 1e-3 of the voltage range (20 mV of 20 V).
        assert err.max() < 1e-3 * span, (name, ax, float(err.max()))


@needs_cc
def test_c_step_timing_harness_runs(builds):
    """The harness benchmarks/bench_export_c.py times with runs (the time itself is reported there, not tested:
    it depends on the machine's load)."""
    controller, _, harness, r, m = builds("static")
    ns = harness.ns_per_step(r, m, repeats=2)
    assert ns > 0.0 and np.isfinite(ns)


@needs_cc
def test_c_literals_round_trip_exactly(builds):
    for float_type in ("double", "float"):
        controller, result, _, _, _ = builds("hand_built", float_type)
        source = (result.files[1]).read_text()
        for ax in "yz":
            a = controller.axes[ax]
            expect = {"radii": a.compensator.radii, "weights": a.compensator.weights,
                      "initial_state": a.compensator.initial_state, "b_q": a.imc_controller.b,
                      "a_q": a.imc_controller.a, "b_g": a.internal_model.b, "a_g": a.internal_model.a}
            for key, values in expect.items():
                body = re.search(rf"{ax}_{key}\[(\d+)\] = \{{(.*?)\}};", source, re.S)
                assert body, (ax, key)
                got = np.array([float(t.strip().rstrip("f")) for t in body.group(2).split(",")])
                assert int(body.group(1)) == len(values)
                want = np.asarray(values, float)
                if float_type == "float":
                    assert all(t.strip().endswith("f") for t in body.group(2).split(","))
                    want = want.astype(np.float32).astype(float)
                assert np.array_equal(got, want), (float_type, ax, key)


@needs_cc
def test_c_header_names_the_controller_and_version(builds, tmp_path):
    from piezo_ident import __version__

    controller, result, _, _, _ = builds("hand_built")
    header = result.files[0].read_text()
    source = result.files[1].read_text()
    digest = controller_sha256(controller.to_dict())
    assert result.controller_sha256 == digest
    for text in (header, source):
        assert digest in text and f"piezo-ident {__version__}" in text
    assert f'#define PIEZO_CONTROLLER_SHA256 "{digest}"' in header
    # the hash is `sha256sum` of the --format json output
    js = export_controller(controller, "json", tmp_path / "c.json")
    import hashlib

    assert hashlib.sha256(js.files[0].read_bytes()).hexdigest() == digest
    assert js.files[0].read_text() == normalised_json(controller.to_dict())


@needs_cc
def test_c_is_self_contained(builds):
    _, result, _, _, _ = builds("hand_built")
    header, source = (f.read_text() for f in result.files)
    includes = set(re.findall(r"#include\s*([<\"][^>\"]+[>\"])", header + source))
    assert includes <= {"<stddef.h>", "<math.h>", '"piezo_controller.h"'}
    code = re.sub(r"/\*.*?\*/", "", source, flags=re.S)
    for word in ("malloc", "calloc", "realloc", "free(", "printf"):
        assert word not in code
    # no mutable file-scope data: every file-scope object is static const (the state is the caller's)
    assert not re.search(r"^static\s+(?!const)[\w\s\*]+?\w+\s*(\[[^\]]*\])?\s*[=;]", code, re.M)
    # per axis 7 arrays (compensator, Q, G) and 2 filters; one table of the axes' parameters
    assert len(re.findall(r"^static const double \w+", code, re.M)) == 14
    assert len(re.findall(r"^static const filter_t \w+", code, re.M)) == 4
    assert len(re.findall(r"^static const axis_params_t \w+", code, re.M)) == 1
    # no recursion: no function body calls the function it belongs to
    for name, body in re.findall(r"^\w[\w\s\*]*?\b(\w+)\([^;{]*\)\s*\{(.*?)^\}", code, re.S | re.M):
        assert not re.search(rf"\b{name}\s*\(", body), name
    assert "void piezo_controller_reset(piezo_controller_state_t *s);" in header
    assert ("void piezo_controller_step(piezo_controller_state_t *s, double r_y, double r_z, double m_y, "
            "double m_z,\n                           double *u_y, double *u_z);") in header


@needs_cc
def test_c_float_signature_uses_float(builds):
    _, result, _, _, _ = builds("hand_built", "float")
    header = result.files[0].read_text()
    assert "typedef float piezo_controller_real_t;" in header
    assert "float r_y, float r_z, float m_y, float m_z" in header and "float *u_y, float *u_z" in header


@needs_cc
def test_c_reset_restarts_and_state_is_plain(builds, tmp_path):
    # a user program: reset, run, reset again -> the same voltages (the reset restores initial states)
    _, result, _, _, _ = builds("hand_built")
    d = result.files[0].parent
    (tmp_path / "user.c").write_text(r"""
#include <stdio.h>
#include "piezo_controller.h"
static piezo_controller_state_t s;  /* static storage, no allocation */
int main(void)
{
    double a[2][50], uy, uz;
    int pass, k;
    for (pass = 0; pass < 2; ++pass) {
        piezo_controller_reset(&s);
        for (k = 0; k < 50; ++k) {
            piezo_controller_step(&s, 5.0, -2.0, 0.1 * k, -0.05 * k, &uy, &uz);
            a[pass][k] = uy + 1000.0 * uz;
        }
    }
    for (k = 0; k < 50; ++k) {
        if (a[0][k] != a[1][k]) { printf("differ at %d\n", k); return 1; }
    }
    printf("ok\n");
    return 0;
}
""")
    exe = tmp_path / "user"
    subprocess.run([CC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-I", str(d), "-o", str(exe),
                    str(tmp_path / "user.c"), str(d / "piezo_controller.c")], check=True, capture_output=True)
    out = subprocess.run([str(exe)], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok"


@needs_cc
def test_c_takes_any_axes_and_keeps_the_paper_signature_for_y_and_z(tmp_path):
    """One axis or three: the array entry point only; the axes y and z: also the paper's signature."""
    c = hand_built_controller()
    one = Controller(TS, {"x": c.axes["y"]})
    header = export_controller(one, "c", tmp_path / "one").files[0].read_text()
    assert "#define PIEZO_CONTROLLER_N_AXES 1" in header and "#define PIEZO_CONTROLLER_AXIS_x 0" in header
    assert "piezo_controller_step_axes(" in header and "double r_y" not in header
    three = Controller(TS, {"a1": c.axes["y"], "a2": c.axes["y"], "a3": c.axes["z"]})
    header = export_controller(three, "c", tmp_path / "three").files[0].read_text()
    assert "#define PIEZO_CONTROLLER_AXIS_a3 2" in header
    for d in ("one", "three"):
        CHarness.build(tmp_path / d, cc=CC, extra_flags=("-Wshadow",))
    header = export_controller(c, "c", tmp_path / "yz").files[0].read_text()
    assert "void piezo_controller_step_axes(piezo_controller_state_t *s, const double r[PIEZO_CONTROLLER_N_AXES]," \
        in header


def test_c_refuses_an_existing_file_and_float_elsewhere(tmp_path):
    f = tmp_path / "file"
    f.write_text("keep")
    with pytest.raises(InputError, match="existing file"):
        export_controller(hand_built_controller(), "c", f)
    assert f.read_text() == "keep"
    with pytest.raises(InputError, match="C export only"):
        export_controller(hand_built_controller(), "json", tmp_path / "x.json", float_type="float")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


@needs_cc
def test_broken_compiler_is_one_sentence(tmp_path):
    export_controller(hand_built_controller(), "c", tmp_path)
    with pytest.raises(InputError, match="does not compile"):
        CHarness.build(tmp_path, cc=CC, extra_flags=("-DPIEZO_BROKEN", "-include", "/nonexistent/header.h"))


# --------------------------------------------------------------------------- the C code in the closed loop

class _Plant:
    """The coupled paper cantilever stepped one sample at a time (conventions of piezo_ident.simulate.loop)."""

    def __init__(self, plant):
        self.paths = []
        for in_ax, out_ax, path in plant.path_list():
            h = path.hysteresis
            a, b, c, d = path.dynamics.state_space(plant.sample_time_s)
            a = np.atleast_2d(a)
            h_rest = h.offset + float(h.weights @ h.initial_state)
            x = np.linalg.solve(np.eye(b.size) - a, b * h_rest)
            assert h.delay_samples == 0
            self.paths.append({"in": in_ax, "out": out_ax, "h": h, "A": a, "B": b, "C": c, "D": d, "x": x,
                               "p": h.initial_state.copy(), "h_prev": h_rest})
        self.limits = {ax: plant.limits(ax) for ax in plant.axes}

    def deflection(self) -> dict:
        y = {"y": 0.0, "z": 0.0}
        for p in self.paths:
            y[p["out"]] += float(p["C"] @ p["x"]) + p["D"] * p["h_prev"]
        return y

    def apply(self, u: dict) -> None:
        for p in self.paths:
            lo, hi = self.limits[p["in"]]
            uk = min(hi, max(lo, u[p["in"]]))
            h = p["h"]
            p["p"] = np.maximum(uk - h.radii, np.minimum(uk + h.radii, p["p"]))
            hk = h.offset + float(h.weights @ p["p"])
            p["x"] = p["A"] @ p["x"] + p["B"] * hk
            p["h_prev"] = hk


def _c_library(c_dir, tmp_path, float_type):
    import ctypes

    (tmp_path / "size.c").write_text('#include "piezo_controller.h"\n'
                                     "size_t state_size(void) { return sizeof(piezo_controller_state_t); }\n")
    so = tmp_path / f"libpiezo_{float_type}.so"
    subprocess.run([CC, "-std=c99", "-O2", "-shared", "-fPIC", "-I", str(c_dir), "-o", str(so),
                    str(c_dir / "piezo_controller.c"), str(tmp_path / "size.c")], check=True, capture_output=True)
    lib = ctypes.CDLL(str(so))
    real = ctypes.c_float if float_type == "float" else ctypes.c_double
    lib.state_size.restype = ctypes.c_size_t
    lib.piezo_controller_step.argtypes = [ctypes.c_void_p, real, real, real, real,
                                          ctypes.POINTER(real), ctypes.POINTER(real)]
    lib.piezo_controller_reset.argtypes = [ctypes.c_void_p]
    return lib, real


def _c_closed_loop(lib, real, plant, r, noise, quantum):
    import ctypes

    state = ctypes.create_string_buffer(lib.state_size())
    lib.piezo_controller_reset(state)
    pl = _Plant(plant)
    uy, uz = real(), real()
    n = r["y"].size
    out = {"y_true": {"y": np.empty(n), "z": np.empty(n)}, "u": {"y": np.empty(n), "z": np.empty(n)}}
    for k in range(n):
        y = pl.deflection()
        m = {ax: y[ax] + noise[k, i] for i, ax in enumerate("yz")}
        if quantum > 0:
            m = {ax: np.round(m[ax] / quantum) * quantum for ax in m}
        lib.piezo_controller_step(state, r["y"][k], r["z"][k], m["y"], m["z"], ctypes.byref(uy), ctypes.byref(uz))
        u = {"y": uy.value, "z": uz.value}
        for ax in "yz":
            out["y_true"][ax][k], out["u"][ax][k] = y[ax], u[ax]
        pl.apply(u)
    return out


@needs_cc
@pytest.mark.parametrize("name", ["static", "imc", "mimo"])
def test_c_in_the_closed_loop(builds, name, tmp_path):
    """The float build positions like the double one: the drift of the open-loop replay does not survive
    the feedback (the plant closes the IMC loop's integrator).  The double build in the loop reproduces
    the project's closed-loop simulation."""
    controller, result_d, _, _, _ = builds(name)
    _, result_f, _, _, _ = builds(name, "float")
    plant = paper_cantilever(TS)
    n = 10_000  # 2 s
    k = np.arange(n)
    r = {"y": np.where((k // 2500) % 2 == 1, 23.0, 3.0), "z": np.where(((k + 1250) // 2500) % 2 == 1, 11.0, -2.0)}
    noise = np.random.default_rng(3).standard_normal((n, 2)) * 0.02
    sim = simulate_closed_loop(controller, plant, r, noise_um=noise)
    runs = {}
    for float_type, result in (("double", result_d), ("float", result_f)):
        lib, real = _c_library(result.files[0].parent, tmp_path, float_type)
        runs[float_type] = _c_closed_loop(lib, real, plant, r, noise, plant.quantum_um)
    for ax in "yz":
        np.testing.assert_allclose(runs["double"]["y_true"][ax], sim.y_true[ax], rtol=0, atol=1e-9)
        # float vs double: position within half a sensor quantum (5 nm of 10 nm) at every sample.
        # Measured: <= 0.9 nm, not growing over 8 s (with quantisation; 0.25 nm without, where no
        # sensor sample can flip a quantisation level).
        dy = np.abs(runs["float"]["y_true"][ax] - runs["double"]["y_true"][ax])
        assert dy.max() < 0.5 * plant.quantum_um, (name, ax, float(dy.max()))
