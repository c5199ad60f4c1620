"""Conversions to python-control: DiscreteTF.to_tf, the controller's and the design's filters, D(s)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.control.imc import design_imc, synthesize_controller
from piezo_ident.errors import ModelError, PiezoIdentWarning
from piezo_ident.models.dynamics import paper_dynamics
from piezo_ident.simulate.plant import paper_cantilever

control = pytest.importorskip("control")

TS = 2e-4


def _stable_den(poles) -> np.ndarray:
    return np.real(np.poly(poles)) if len(poles) else np.array([1.0])


def _check_same(tf: DiscreteTF, sys, ts: float, n: int = 60) -> None:
    """Frequency response on a grid up to Nyquist, and the step response, of ours and python-control's."""
    assert sys.dt == ts
    omega = np.geomspace(1e-3, 0.999, 40) * math.pi / ts
    ours = tf.freqresp(omega, ts)
    theirs = np.asarray(sys(np.exp(1j * omega * ts))).ravel()
    np.testing.assert_allclose(theirs, ours, rtol=1e-9, atol=1e-12 * np.max(np.abs(ours)))
    resp = control.forced_response(sys, T=np.arange(n) * ts, U=np.ones(n))
    y = np.asarray(resp.outputs).ravel()
    np.testing.assert_allclose(y, tf.filter(np.ones(n)), rtol=1e-9, atol=1e-12 * np.max(np.abs(y)))


@settings(max_examples=60, deadline=None)
@given(b=st.lists(st.one_of(st.just(0.0), st.floats(0.05, 2.0), st.floats(-2.0, -0.05)), min_size=1, max_size=6),
       poles=st.lists(st.floats(-0.95, 0.95), min_size=0, max_size=5),
       delay=st.integers(0, 3))
def test_z_inverse_coefficients_of_any_lengths_are_aligned(b, poles, delay):
    b = [0.0] * delay + b
    if not any(b):
        b[-1] = 1.0
    tf = DiscreteTF(b, _stable_den(poles))
    _check_same(tf, tf.to_tf(TS), TS)


def test_alignment_on_two_worked_examples():
    # b = [0, 0.4], a = [1, -0.6]: 0.4 / (z - 0.6); b = [1], a = [1, -0.5, 0.06]: z^2 / (z^2 - 0.5 z + 0.06)
    sys = DiscreteTF([0.0, 0.4], [1.0, -0.6]).to_tf(TS)
    assert sys.dt == TS
    np.testing.assert_allclose(sys.poles(), [0.6])
    assert sys.zeros().size == 0                     # one sample of delay, no zero
    sys = DiscreteTF([1.0], [1.0, -0.5, 0.06]).to_tf(TS)
    np.testing.assert_allclose(np.sort(sys.poles().real), [0.2, 0.3])
    np.testing.assert_allclose(sys.zeros(), [0.0, 0.0])
    with pytest.raises(ModelError, match="positive"):
        DiscreteTF([1.0], [1.0]).to_tf(0.0)


@pytest.fixture(scope="module")
def paper_synthesis():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)  # full-range steps saturate: not the subject
        return synthesize_controller(paper_cantilever().to_model(), 0.02, decouple="off")


def test_the_controller_filters_per_axis(paper_synthesis):
    ctrl = paper_synthesis.controller
    tfs = ctrl.to_tf()
    assert set(tfs) == set(ctrl.axes)
    for ax, pair in tfs.items():
        assert set(pair) == {"imc_controller", "internal_model"}
        _check_same(ctrl.axes[ax].imc_controller, pair["imc_controller"], ctrl.sample_time_s, n=300)
        _check_same(ctrl.axes[ax].internal_model, pair["internal_model"], ctrl.sample_time_s, n=300)
        # the nominal closed loop Q Ĝ: unit static gain, and its step response the design's prediction
        loop = pair["imc_controller"] * pair["internal_model"]
        assert control.dcgain(loop) == pytest.approx(1.0, abs=1e-9)
        nominal = paper_synthesis.designs[ax].nominal.response
        y = np.asarray(control.forced_response(loop, T=np.arange(300) * TS, U=np.ones(300)).outputs).ravel()
        np.testing.assert_allclose(y, nominal[:300], atol=1e-9)


@pytest.mark.parametrize("design", ["full", "static"])
def test_the_design_transfer_functions(design):
    d = paper_dynamics()["y"]
    des = design_imc(d, 0.02, TS, design=design)
    tfs = des.to_tf()
    for key in ("imc_controller", "internal_model", "filter", "noninvertible", "invertible"):
        _check_same(getattr(des, key), tfs[key], TS)
    w = np.array([10.0, 300.0, 3000.0])
    np.testing.assert_allclose(np.asarray(tfs["dynamics"](1j * w)).ravel(), d(1j * w), rtol=1e-12)
    # Ĝ = Ĝ₊ Ĝ₋ in python-control too
    z = np.exp(1j * w * TS)
    np.testing.assert_allclose(np.asarray((tfs["noninvertible"] * tfs["invertible"])(z)).ravel(),
                               np.asarray(tfs["internal_model"](z)).ravel(), rtol=1e-9)


def test_the_cross_terms_convert_too():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        ctrl = synthesize_controller(paper_cantilever().to_model(), 0.02).controller
    tfs = ctrl.to_tf()
    for a, o in (("y", "z"), ("z", "y")):
        pair = tfs[a]["cross"][o]
        assert set(pair) == {"imc_controller", "internal_model"}
        term = ctrl.axes[a].cross[o]
        _check_same(term.imc_controller, pair["imc_controller"], ctrl.sample_time_s, n=300)
        _check_same(term.internal_model, pair["internal_model"], ctrl.sample_time_s, n=300)
