"""Step-fit standard deviations that hold under coloured noise (identify/dynamics/uncertainty.py, issue #21)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.linalg import toeplitz
from scipy.signal import lfilter

from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.identify.dynamics import StepFit
from piezo_ident.identify.dynamics.uncertainty import ar_noise_model, coloured_noise_covariance
from piezo_ident.models.dynamics import paper_dynamics

TS = 2e-4


def ar1(rho: float, std: float, n: int, rng) -> np.ndarray:
    return lfilter([np.sqrt(1 - rho**2) * std], [1, -rho], rng.normal(0, 1, n))


def test_ar_noise_model_recovers_an_ar1_and_leaves_white_noise_white():
    rng = np.random.default_rng(3)
    a, s2 = ar_noise_model([ar1(0.8, 1.0, 60_000, rng), ar1(0.8, 1.0, 40_000, rng)])
    # 1e5 samples: the Yule-Walker coefficient's std is sqrt((1 - rho^2) / n) = 0.002
    assert a[1] == pytest.approx(-0.8, abs=0.01)
    assert np.all(np.abs(a[2:]) < 0.02)
    assert s2 == pytest.approx(1 - 0.8**2, rel=0.02)
    a, s2 = ar_noise_model([rng.normal(0, 2.0, 100_000)])
    assert np.all(np.abs(a[1:]) < 0.02) and s2 == pytest.approx(4.0, rel=0.02)


def test_sandwich_is_the_brute_force_one_on_a_small_problem():
    # rows: 5 single samples then blocks of 3, 4 and 8; the AR model's Sigma built as a dense matrix
    rng = np.random.default_rng(5)
    lengths = np.array([1, 1, 1, 1, 1, 3, 4, 8])
    rb = np.cumsum(lengths)
    ra = rb - lengths
    n = int(rb[-1])
    weight = np.sqrt(lengths.astype(float))
    jac = rng.normal(size=(lengths.size, 3))
    resid = ar1(0.7, 1.0, 5000, rng)
    cov = coloured_noise_covariance(jac, [ra], [rb], [slice(0, lengths.size)], weight, [resid])
    a, s2 = ar_noise_model([resid])
    amat = toeplitz(np.r_[a, np.zeros(n - a.size)], np.r_[a[0], np.zeros(n - 1)])     # lower triangular
    ainv = np.linalg.inv(amat)
    sigma = s2 * ainv @ ainv.T
    w = np.zeros((lengths.size, n))
    for r, (lo, hi) in enumerate(zip(ra, rb)):
        w[r, lo:hi] = weight[r] / (hi - lo)
    bread = np.linalg.inv(jac.T @ jac)
    brute = bread @ jac.T @ w @ sigma @ w.T @ jac @ bread
    np.testing.assert_allclose(cov, brute, rtol=1e-9, atol=1e-12 * np.abs(brute).max())


@pytest.mark.slow
def test_reported_std_matches_the_scatter_under_ar1_noise(rho=0.8):
    # a staircase through the paper's D_y, AR(1) sensor noise of 20 nm; the std over 30 realisations against
    # the mean reported std (a 30-sample std has a sampling error of about 13 %; the slow pole's is wider,
    # its estimates scatter with heavier tails: 0.75-0.95 over 30-60 white or AR(1) realisations).  Before the
    # AR sandwich these ratios were 2.9 (K), 1.8 (fast pole) and 2.0 (slow pole); white noise is
    # test_dynamics_fit's test_reported_std_matches_the_scatter_over_noise_realisations
    dyn = paper_dynamics()["y"]
    u = np.concatenate([np.zeros(200)] + [np.full(600, lv) for lv in (4.0, 9.0, 2.0, 7.0, 0.0, 5.0)])
    b, a = dyn.sensor_tf(TS)
    clean = 0.7 + 3.0 * lfilter(b, a, u)
    gains, fast, sd_gain, sd_fast, slow, sd_slow = [], [], [], [], [], []
    for seed in range(30):
        e = ar1(rho, 0.02, u.size, np.random.default_rng(1000 + seed))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PiezoIdentWarning)
            f = StepFit(n_zeros=2, n_poles=2).fit((u, clean + e, TS))
        poles = np.asarray(f.dynamics_.poles)
        i, j = int(np.argmax(np.abs(poles))), int(np.argmin(np.abs(poles)))
        gains.append(f.static_gain_)
        sd_gain.append(f.static_gain_std_)
        fast.append(poles[i].real)
        sd_fast.append(f.poles_std_[i].std_re)
        slow.append(poles[j].real)
        sd_slow.append(f.poles_std_[j].std_re)
    for est, sd in ((gains, sd_gain), (fast, sd_fast), (slow, sd_slow)):
        ratio = np.std(est, ddof=1) / np.mean(sd)
        assert 0.5 < ratio < 1.6, ratio
