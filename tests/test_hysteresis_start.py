"""Hysteresis fits on recordings as real devices give them: a start off the loop."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.hysteresis import PIModel
from piezo_ident.hysteresis_fit import PIFit

TS = 1e-3
T = np.arange(8000) * TS
U = 5.0 + 5.0 * np.sin(2 * np.pi * 1.0 * T)          # starts mid-range, 0..10 V
TRUTH = PIModel(radii=[0.0, 1.0, 2.0, 3.0], weights=[2.0, 0.5, 0.3, 0.2], offset=-100.0)


def _fit(y, **kw) -> PIFit:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        return PIFit(n_operators=kw.pop("n", 6), voltage_limits_v=(0.0, 10.0), **kw).fit(U, y, TS)


@pytest.mark.parametrize("delay", [0, 3])
def test_delay_is_not_taken_for_a_start_off_the_loop(delay):
    # All operator states at 0 while u starts at 5 V: the first sample jumps onto the loop.  The delay
    # used to be scanned with the initial state guessed as "u has always been u[0]", and came out
    # 19 samples (truth 0) with a 3.4 % max error on this exact, noise-free recording.
    y = TRUTH.output(np.concatenate([np.full(delay, U[0]), U[: U.size - delay]]))
    f = _fit(y)
    assert f.model_.delay_samples == delay
    assert f.metrics_.max_error_pct < 1e-3


def test_start_up_transient_is_warned_with_a_start_that_removes_it():
    # the real Model_Vi_Do.dat starts with the sensor settling (6.2 µm error against 0.9 µm after):
    # it then is the reported max error, with no hint that --start exists
    y = TRUTH.output(U) - 20.0 * np.exp(-np.arange(U.size) / 3.0)
    with pytest.warns(PiezoIdentWarning, match=r"start-up transient.*--start (\S+) \(start_s\)") as rec:
        PIFit(n_operators=6, voltage_limits_v=(0.0, 10.0)).fit(U, y, TS)
    msg = next(str(w.message) for w in rec if "start-up transient" in str(w.message))
    start = float(msg.split("--start ")[1].split()[0])
    assert 0.0 < start <= 0.3   # the input's first turning point after the transient (0.25 s)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", PiezoIdentWarning)
        f = PIFit(n_operators=6, voltage_limits_v=(0.0, 10.0), start_s=start).fit(U, y, TS)
    assert not [w for w in seen if "start-up transient" in str(w.message)]
    assert f.metrics_.max_error_pct < 1e-3
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", PiezoIdentWarning)
        PIFit(n_operators=6, voltage_limits_v=(0.0, 10.0)).fit(U, TRUTH.output(U), TS)
    assert not [w for w in seen if "start-up transient" in str(w.message)]


def test_poorly_determined_delay_is_warned_only_when_it_matters():
    f = PIFit(voltage_limits_v=(0.0, 10.0))
    u = 5.0 + 5.0 * np.sin(2 * np.pi * 1.0 * np.arange(8000) * 0.005)   # 1 Hz at 200 Hz, as the real run
    f.delay_range_ = (2, 6)
    with pytest.warns(PiezoIdentWarning, match=r"delay is poorly determined: every delay from 2 to 6 samples "
                                               r"\(10-30 ms\).*up to 13 % of the amplitude at 1 Hz"):
        f._warn_delay_range(u, 0.005, 4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        f.delay_range_ = (0, 5)          # 1 ms at 0.1 Hz (the embedded dataset): 0.3 % of the amplitude
        f._warn_delay_range(5.0 * np.sin(2 * np.pi * 0.1 * np.arange(50_000) * 2e-4), 2e-4, 0)
        f.delay_range_ = (3, 4)
        f._warn_delay_range(u, 0.005, 4)
