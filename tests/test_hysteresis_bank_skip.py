"""The fit's play bank without a sensor model steps only at its rows and the input's turning points.

On a strictly monotone stretch of the input the play states after its last sample are those of one step
from its first (:mod:`piezo_ident.identify.hysteresis.bank`), so the kernel skips the samples inside such
stretches that are not rows.  That may not change a single bit: the regressors and their derivatives are
compared with a reference that steps every sample (the public play bank and the derivatives' definition).
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piezo_ident.identify.hysteresis.bank import initial_state, regressors, sensor_filter, stepped_samples
from piezo_ident.models.play import play_bank

IDENTITY = sensor_filter(None, 2e-4)


def _reference(u, radii, z0, dr0, dq0, rows):
    """Every sample stepped (play_bank), and the derivatives from their definition: d/dr_i is dr0_i until the
    operator first moves, then -1 after each move up and +1 after each move down; d/du_prev is dq0_i until
    its first move, 0 after."""
    p = play_bank(u, radii, z0)
    prev = np.vstack([z0, p[:-1]])
    up, down = p > prev, p < prev
    d_r = np.empty_like(p)
    d_q = np.empty_like(p)
    cur_r, cur_q = dr0.copy(), dq0.copy()
    for k in range(u.size):
        cur_r = np.where(up[k], -1.0, np.where(down[k], 1.0, cur_r))
        cur_q = np.where(up[k] | down[k], 0.0, cur_q)
        d_r[k], d_q[k] = cur_r, cur_q
    return p[rows], d_r[rows], d_q[rows]


def _inputs(kind: str, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 2e-4
    if kind == "slow sine":                       # 5000 samples a period: long monotone stretches
        return 10.0 * np.sin(2 * np.pi * t + rng.uniform(0, 6))
    if kind == "quantised walk":                  # plateaus (repeated values) and reversals of every size
        return np.round(np.cumsum(rng.normal(0.0, 0.05, n)), 2)
    if kind == "tiny steps":                      # increments near the rounding unit of the radii
        return 3.0 + np.cumsum(rng.choice([-1.0, 0.0, 1.0, 1.0], n)) * 4e-16
    if kind == "nested sweep":                    # minor loops inside a major one
        return 7.0 * np.sin(2 * np.pi * 1.3 * t) + 3.0 * np.sin(2 * np.pi * 4.1 * t + rng.uniform(0, 6))
    raise AssertionError(kind)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(["slow sine", "quantised walk", "tiny steps", "nested sweep"]),
       n_ops=st.integers(1, 20), seed=st.integers(0, 2 ** 16), offset=st.floats(-15.0, 15.0),
       step=st.integers(1, 300), start=st.integers(0, 50))
def test_skipping_monotone_stretches_changes_no_bit(kind, n_ops, seed, offset, step, start):
    u = _inputs(kind, 6_000, seed)
    rng = np.random.default_rng(seed + 1)
    span = float(np.ptp(u))
    radii = np.sort(rng.uniform(0.0, 0.6 * span, n_ops))
    radii[0] = 0.0
    if kind == "tiny steps":
        radii[1:] = np.sort(rng.choice([1e-15, 2e-15, 0.5, 1.0], n_ops - 1))
    rows = np.arange(start, u.size, step, dtype=np.int64)
    u_prev = float(u[0]) + offset * max(span, 1e-12)
    phi, d_r, d_q = regressors(u, radii, u_prev, IDENTITY, rows, derivatives=True)
    ref = _reference(u, radii, *initial_state(float(u[0]), radii, u_prev), rows)
    for got, want in zip((phi, d_r, d_q), ref):
        assert np.array_equal(got, want)
    # the same rows from states given per operator, some outside the band the first sample allows
    states = u[0] + rng.uniform(-1.5, 1.5, n_ops) * (radii + 0.1 * max(span, 1e-12))
    phi_s, d_r_s, d_q_s = regressors(u, radii, None, IDENTITY, rows, derivatives=True, states=states)
    ref_s = _reference(u, radii, states, np.zeros(n_ops), np.ones(n_ops), rows)
    for got, want in zip((phi_s, d_r_s, d_q_s), ref_s):
        assert np.array_equal(got, want)
    assert np.array_equal(phi, regressors(u, radii, u_prev, IDENTITY, rows))


def test_no_skip_with_a_negative_radius():
    # one step from a stretch's first sample equals the steps only when u - r <= u + r; a negative radius (which
    # no fit produces) keeps every sample stepped
    u = _inputs("slow sine", 3_000, 3)
    radii = np.array([0.0, -0.5, 2.0])
    rows = np.arange(0, u.size, 97, dtype=np.int64)
    got = regressors(u, radii, 1.0, IDENTITY, rows, derivatives=True)
    for g, want in zip(got, _reference(u, radii, *initial_state(float(u[0]), radii, 1.0), rows)):
        assert np.array_equal(g, want)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(["slow sine", "quantised walk", "tiny steps", "nested sweep"]),
       n_ops=st.integers(1, 12), seed=st.integers(0, 2 ** 16), step=st.integers(1, 200), start=st.integers(0, 30))
def test_the_stepped_samples_give_the_same_regressors(kind, n_ops, seed, step, start):
    u = _inputs(kind, 4_000, seed)
    rng = np.random.default_rng(seed + 2)
    radii = np.sort(rng.uniform(0.0, 0.6 * max(float(np.ptp(u)), 1e-12), n_ops))
    radii[0] = 0.0
    rows = np.arange(start, u.size, step, dtype=np.int64)
    u_s, rows_s = stepped_samples(u, rows, IDENTITY)
    assert u_s[0] == u[0] and np.array_equal(u_s[rows_s], u[rows]) and u_s.size <= rows[-1] + 1
    u_prev = float(u[0]) + rng.uniform(-2, 2)
    for got, want in zip(regressors(u_s, radii, u_prev, IDENTITY, rows_s, derivatives=True),
                         regressors(u, radii, u_prev, IDENTITY, rows, derivatives=True)):
        assert np.array_equal(got, want)


def test_with_a_sensor_model_every_sample_is_stepped():
    u = _inputs("slow sine", 1_000, 1)
    rows = np.arange(0, u.size, 10, dtype=np.int64)
    from piezo_ident.models.dynamics import paper_dynamics

    u_s, rows_s = stepped_samples(u, rows, sensor_filter(paper_dynamics()["y"], 2e-4))
    assert u_s is u and rows_s is rows
