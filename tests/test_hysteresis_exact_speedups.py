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


def _sine_problem(rng, seed: int, sizes: tuple[int, int], f_lo: float):
    """``(n_samples, u, filt, grid, y)``: two sines, with the paper's y sensor dynamics for odd seeds, and an
    output of 10 of the 40 grid radii with random weights plus noise."""
    n_samples = int(rng.choice(list(sizes)))
    t = np.arange(n_samples) * TS
    u = 9 * np.sin(2 * np.pi * rng.uniform(f_lo, 3) * t) + 0.5 * np.sin(2 * np.pi * 7 * t)
    filt = sensor_filter(paper_dynamics()["y"] if seed % 2 else None, TS)
    grid = np.linspace(0.0, 8.0, 40)
    y = regressors(u, grid[::4], 0.5, filt, np.arange(n_samples, dtype=np.int64)) @ rng.uniform(0, 1, 10)
    return n_samples, u, filt, grid, y + rng.normal(0, 0.01, n_samples)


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


def _delay_sse_before(u, grid, u_prev, filt, rows, target, max_delay, scan_values=8_000_000):
    """delay.delay_sse as it was before its bank was shared (np.searchsorted and np.setdiff1d throughout)."""
    from piezo_ident.identify.hysteresis.delay import lsq_sse

    n_delays = max_delay + 1
    end = rows + max_delay
    shift = int(np.median(np.diff(rows))) if rows.size > 1 else 1
    grams: dict = {}
    sse = np.empty(n_delays)
    span = int(end[-1] - end[0] + n_delays)
    per_block = n_delays if span * (grid.size + 1) <= scan_values else max(
        1, scan_values // (rows.size * (grid.size + 1)))
    for lo in range(0, n_delays, per_block):
        block = range(lo, min(n_delays, lo + per_block))
        lo_row = int(end[0]) - block[-1]
        marks = np.zeros(int(end[-1]) - lo_row + shift + 1, dtype=bool)
        for d in block:
            marks[end - d - lo_row] = True
            if d >= shift:
                marks[end - d + shift - lo_row] = True
        union = np.flatnonzero(marks) + lo_row
        a_all = regressors(u, grid, u_prev, filt, union, ones=True)
        for d in block:
            idx = np.searchsorted(union, end - d)
            step = idx[1] - idx[0] if idx.size > 1 else 1
            a = a_all[idx[0]: idx[-1] + 1: step] if idx.size > 1 and np.all(np.diff(idx) == step) else a_all[idx]
            gram = None
            if d - shift in grams:
                here, there = end - d, end - d + shift
                add = np.searchsorted(union, np.setdiff1d(here, there, assume_unique=True))
                rem = np.searchsorted(union, np.setdiff1d(there, here, assume_unique=True))
                if add.size + rem.size < rows.size // 4:
                    gram = grams[d - shift] + a_all[add].T @ a_all[add] - a_all[rem].T @ a_all[rem]
            if gram is None:
                gram = a.T @ a
            grams[d] = gram
            grams.pop(d - shift, None)
            sse[d] = lsq_sse(a, target, gram)
    return sse


@pytest.mark.parametrize("seed", range(6))
def test_delay_scan_bank_shared_same_bits(seed, monkeypatch):
    """delay_sse with the index shortcuts, and on the rows after the wiping from the whole scan's bank."""
    import piezo_ident.identify.hysteresis.delay as delay
    from piezo_ident.identify.hysteresis.bank import sample_rows

    rng = np.random.default_rng(seed)
    n_samples, u, filt, grid, y = _sine_problem(rng, seed, (4000, 30_000), 0.5)
    max_delay = int(rng.choice([10, 40]))
    mask = None
    if seed % 3 == 0:           # rows not evenly spaced: a left-out stretch and a few single samples
        mask = np.ones(n_samples, bool)
        mask[rng.integers(0, n_samples, 5)] = False
        mask[n_samples // 3: n_samples // 3 + n_samples // 10] = False
    scan_values = 200_000 if seed == 4 else 8_000_000      # several passes of the bank
    monkeypatch.setattr(delay, "_SCAN_VALUES", scan_values)
    rows = sample_rows(n_samples, 0, max_delay, 2000, mask)
    after = rows[rows >= n_samples // 3]
    target, target_after = y[rows + max_delay], y[after + max_delay]
    bank = delay.delay_bank(u, grid, 0.5, filt, rows, max_delay)
    assert (bank is None) == (seed == 4)
    for b in (None, bank):
        assert np.array_equal(delay.delay_sse(u, grid, 0.5, filt, rows, target, max_delay, b),
                              _delay_sse_before(u, grid, 0.5, filt, rows, target, max_delay, scan_values))
        assert np.array_equal(delay.delay_sse(u, grid, 0.5, filt, after, target_after, max_delay, b),
                              _delay_sse_before(u, grid, 0.5, filt, after, target_after, max_delay, scan_values))


def test_density_start_from_the_scan_bank():
    """The density start takes the delay scan's grid regressors at the u_prev found: the same start."""
    from piezo_ident.identify.hysteresis.bank import initial_state, sample_rows
    from piezo_ident.identify.hysteresis.delay import scan_delay
    from piezo_ident.identify.hysteresis.radii import density_start, top_radius

    _, y = _bank(20_000, 6, 11, paper_dynamics()["y"])
    rng = np.random.default_rng(11)
    u = 8 * np.sin(2 * np.pi * np.arange(20_000) / (20_000 / 3.3)) + 0.3 * np.cumsum(rng.normal(0, 0.05, 20_000))
    filt = sensor_filter(paper_dynamics()["y"], TS)
    n = 7
    r_max = top_radius(u, n)
    grid = np.linspace(0.0, r_max, max(4 * n, 40))
    rows = sample_rows(u.size, 0, 20, 3000)
    banks: dict = {}
    d, u_prev, _ = scan_delay(u, y, grid, filt, rows, 20, "auto", None, banks)
    phi = banks[initial_state(float(u[0]), grid, u_prev)[0].tobytes()]
    assert np.array_equal(phi[:, :-1], regressors(u, grid, u_prev, filt, rows))
    assert np.array_equal(density_start(u, y, rows, d, u_prev, filt, n, r_max, grid_phi=(grid, phi)),
                          density_start(u, y, rows, d, u_prev, filt, n, r_max))


@pytest.mark.parametrize("seed", range(6))
def test_delay_scan_of_both_row_sets_from_class_blocks_same_bits(seed):
    """The delay scan of every row and of those after the wiping, in one pass over class blocks of the bank,
    against each set scanned alone the way before (_delay_sse_before: rows s apart in the bank of every sample)."""
    import piezo_ident.identify.hysteresis.delay as delay
    from piezo_ident.identify.hysteresis.bank import sample_rows

    rng = np.random.default_rng(100 + seed)
    n_samples, u, filt, grid, y = _sine_problem(rng, seed, (5000, 40_000), 0.3)
    max_delay = int(rng.choice([7, 30, 100]))          # fewer delays than the row spacing, or several per class
    rows = sample_rows(n_samples, int(rng.integers(0, 50)), max_delay, int(rng.choice([300, 2500])))
    after = rows[rows >= int(rng.uniform(0.1, 0.7) * n_samples)]
    bank = delay.delay_bank(u, grid, 0.5, filt, rows, max_delay)
    sets = [(rows, y[rows + max_delay]), (after, y[after + max_delay])]
    # class blocks when the bank holds every sample of its stretch (max_delay + 1 >= the row spacing)
    spacing = int(rows[1] - rows[0])
    assert delay._even_stretch(bank, sets, grid, max_delay) == (max_delay + 1 >= spacing)
    both = delay.delay_sse_sets(u, grid, 0.5, filt, sets, max_delay, bank)
    for (r, target), got in zip(sets, both):
        assert np.array_equal(got, _delay_sse_before(u, grid, 0.5, filt, r, target, max_delay))
        assert np.array_equal(got, delay._delay_sse_one(u, grid, 0.5, filt, r, target, max_delay, bank))
    # a set off the first one's lattice (its rows of a delay in another class) is scanned on its own
    off = after[:-1] + 1
    mixed = [sets[0], (off, y[off + max_delay])]
    assert not delay._even_stretch(bank, mixed, grid, max_delay)
    assert np.array_equal(delay.delay_sse_sets(u, grid, 0.5, filt, mixed, max_delay, bank)[1],
                          _delay_sse_before(u, grid, 0.5, filt, off, y[off + max_delay], max_delay))
