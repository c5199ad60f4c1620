"""The hysteresis fit's speed-ups change no bit: each faster way against the way it replaced.

The old ways are written out here (a few lines each) and compared bit for bit on data the fit meets.
"""

from __future__ import annotations

import numpy as np
import pytest

from piezo_ident.identify.hysteresis.bank import regressors, sensor_filter
from piezo_ident.identify.hysteresis.weights import _column_norms, constrained_weights
from piezo_ident.models.dynamics import paper_dynamics

TS = 2e-4


def _bank(m: int, n: int, seed: int, dynamics=None) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    k = np.arange(m)
    u = 8 * np.sin(2 * np.pi * k / max(m / 3.3, 50)) + 0.3 * np.cumsum(rng.normal(0, 0.05, m))
    radii = np.concatenate([[0.0], np.sort(rng.uniform(0.2, 6.0, n - 1))])
    phi = regressors(u, radii, float(u[0]) + 1.0, sensor_filter(dynamics, TS), np.arange(m, dtype=np.int64))
    y = phi @ rng.uniform(-0.1, 1.0, n) + rng.normal(0, 0.01, m)
    return phi, y


@pytest.mark.parametrize("m, n", [(40, 1), (3000, 7), (50_000, 15), (20_000, 20)])
def test_column_major_reduction_is_the_row_major_one(m, n):
    """constrained_weights builds [A; ridge | target; 0] column-major: the same scale and the same R."""
    phi, y = _bank(m, n, m + n, paper_dynamics()["y"])
    a_row = np.column_stack([phi, np.ones(m)])
    scale_row = np.linalg.norm(a_row, axis=0) / np.sqrt(m)
    assert np.array_equal(scale_row, _column_norms(phi) / np.sqrt(m))
    assert np.array_equal(scale_row, _column_norms(np.asfortranarray(phi)) / np.sqrt(m))
    aug = np.zeros((m + n, n + 2))
    aug[:m, : n + 1] = a_row / scale_row
    aug[m:, : n + 1] = np.sqrt(1e-8 * m) * np.eye(n, n + 1)
    aug[:m, n + 1] = y
    assert np.array_equal(np.linalg.qr(aug, mode="r"), np.linalg.qr(np.asfortranarray(aug), mode="r"))


def test_constrained_weights_unchanged():
    """Where no constraint is active, the weights are the least-squares solution of the row-major reduction."""
    phi, y = _bank(20_000, 6, 5)
    w, c, info = constrained_weights(phi, y)
    assert info["status"] == "optimal"
    m, n = phi.shape
    a = np.column_stack([phi, np.ones(m)])
    scale = np.linalg.norm(a, axis=0) / np.sqrt(m)
    unit = float(np.sqrt(np.mean(y ** 2)))
    aug = np.vstack([np.column_stack([a / scale, y / unit]),
                     np.column_stack([np.sqrt(1e-8 * m) * np.eye(n, n + 1), np.zeros(n)])])
    r_aug = np.linalg.qr(aug, mode="r")
    # the unconstrained optimum of the same reduction: the constraints are inactive on this data
    v = np.linalg.solve(r_aug[: n + 1, : n + 1], r_aug[: n + 1, n + 1])
    x = v / scale * unit
    assert np.allclose(w, x[:n], rtol=1e-6, atol=1e-9)
    assert c == pytest.approx(x[n], rel=1e-6, abs=1e-9)
