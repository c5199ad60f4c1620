"""One 10 V step of a first-order device (pole -250 rad/s, 3 µm/V, 20 nm noise, 10 nm quantum) at 0.2 ms.

Shared by the fit-dynamics and the IMC robustness tests: the default 2/2 fit of this step is where a
second pole runs away or lands on a zero.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from piezo_ident.models.dynamics import Dynamics

TS = 2e-4
TRUTH = Dynamics([], [-250.0])


def first_order_step(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Input (V) and sensor samples (µm) of the step, contract sensor convention."""
    b, a = TRUTH.sensor_tf(TS)
    u = np.concatenate([np.zeros(100), np.full(900, 10.0)])
    rng = np.random.default_rng(seed)
    y = np.round((0.5 + 3.0 * lfilter(b, a, u) + rng.normal(0, 0.02, u.size)) / 0.01) * 0.01
    return u, y
