"""The joint (MISO) fit's variable-projection Jacobian and its partial-fraction simulation of each path.

On noise-free records of a known linear two-input device the projected residual vanishes at the truth, where
Kaufman's Jacobian ``(I - P) dA c`` is the exact derivative of the projected residual: it must match central
differences of :meth:`_Problem.projected` to the finite differences' own error (1e-4 of each column's largest
entry: its columns are forward differences of step 1e-6 relative).
"""

from __future__ import annotations

import numpy as np

from piezo_ident.identify.dynamics.miso import _Problem
from piezo_ident.identify.dynamics.rational import RationalForm
from piezo_ident.models.dynamics import Dynamics
from tests._broadband_stages import simulate
from tests._frf_stages import Stage, mode

TS = 2e-4


def _records():
    paths = {"a": Stage("a", Dynamics(zeros=[], poles=mode(120.0, 0.05) + [complex(-900.0)]), 1.4, 1.3 * TS),
             "b": Stage("b", Dynamics(zeros=[complex(-3000.0)], poles=[complex(-400.0), complex(-1500.0)]), 0.2,
                        0.6 * TS)}
    rng = np.random.default_rng(4)
    recs = []
    for r in range(2):
        u = {k: rng.standard_normal(3000) for k in paths}
        y = sum(simulate(st, u[k] - u[k][0], TS, 0.0, 0, offset_um=0.0) for k, st in paths.items()) + 0.1 * r
        recs.append((u, y))
    return paths, recs


def test_kaufman_jacobian_is_the_derivative_of_the_projected_residual_at_an_exact_fit():
    paths, recs = _records()
    forms, params = [], []
    for st in paths.values():
        form, theta = RationalForm.from_roots(st.dynamics.zeros, st.dynamics.poles, 2 * np.pi * 100.0)
        forms.append(form)
        params += list(theta) + [st.delay_s / TS]
    params = np.array(params)
    prob = _Problem(forms, recs, TS, 0, np.full(params.size, np.inf))
    r = prob.projected(params)
    assert np.max(np.abs(r)) < 1e-9 * np.ptp(recs[0][1])          # the truth fits exactly
    jac = prob.jacobian(params)
    num = np.empty_like(jac)
    for k in range(params.size):
        h = 1e-5 * max(1.0, abs(params[k]))
        up, down = params.copy(), params.copy()
        up[k] += h
        down[k] -= h
        num[:, k] = (prob.projected(up) - prob.projected(down)) / (2 * h)
    # per parameter: within 1e-4 of its column's largest entry (the Jacobian's own forward differences, step 1e-6
    # relative, against central ones of step 1e-5)
    assert np.all(np.max(np.abs(jac - num), axis=0) <= 1e-4 * np.max(np.abs(num), axis=0))
