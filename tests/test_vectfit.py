"""Vector fitting (identify/dynamics/vectfit.py): exact recovery of a rational response, zeros, constraints."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_ident.identify.dynamics import vectfit as vf
from piezo_ident.models.dynamics import Dynamics
from tests._frf_stages import mode

POLES = mode(300.0, 0.01) + mode(1200.0, 0.02) + [-2 * np.pi * 50.0]
ZEROS = mode(800.0, 0.03)


def _data():
    d = Dynamics(zeros=ZEROS, poles=POLES)
    s = 2j * np.pi * np.geomspace(5.0, 5000.0, 600)
    return s, 2.0 * d(s)


def test_noise_free_rational_response_poles_and_zeros_recovered():
    s, h = _data()
    fit = vf.vector_fit(s, h, 1.0 / np.abs(h), 5, iterations=10)
    for p in POLES:                                   # every pole to 1e-6 relative, pairs exact conjugates
        assert min(abs(fit.poles - p)) < 1e-6 * abs(p)
    assert np.all(fit.poles.real < 0)
    upper = fit.poles[fit.poles.imag > 0]
    assert all(np.any(fit.poles == u.conjugate()) for u in upper)
    z = fit.zeros(max_magnitude=1e6)
    for q in ZEROS:
        assert min(abs(z - q)) < 1e-5 * abs(q)
    assert fit.static_gain() == pytest.approx(2.0, rel=1e-8)


def test_unstable_starting_poles_are_reflected():
    s, h = _data()
    start = np.array([complex(+50, 2000), complex(+50, -2000), complex(+10, 7000), complex(+10, -7000), -100 + 0j])
    poles = vf.relocate(s, h, 1.0 / np.abs(h), start, iterations=10)
    assert np.all(poles.real < 0)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_residue_costs_from_one_qr_match_each_constrained_fit(degree):
    s, h = _data()
    w = 1.0 / np.abs(h)
    poles = np.array(POLES, dtype=complex)
    top = float(abs(s[-1]))
    one = vf.fit_residues(s, h * (1 + 0.01 * np.cos(np.arange(s.size))), w, poles, relative_degree=degree,
                          scale=top)
    many = vf.residue_costs(s, h * (1 + 0.01 * np.cos(np.arange(s.size))), w, poles, [degree], top)
    assert many[0] == pytest.approx(one.cost, rel=1e-6, abs=1e-12)
    if degree >= 1:
        assert one.d == 0.0
    if degree >= 2:
        assert abs(np.sum(one.residues)) < 1e-8 * np.sum(np.abs(one.residues))


def test_the_true_relative_degree_fits_exactly_and_one_more_does_not():
    s, h = _data()                                   # 2 zeros, 5 poles: relative degree 3
    cost = vf.residue_costs(s, h, 1.0 / np.abs(h), np.array(POLES, dtype=complex), [3, 4], float(abs(s[-1])))
    assert cost[0] < 1e-16 * s.size and cost[1] > 1e-6
