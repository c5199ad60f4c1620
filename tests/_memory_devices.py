"""Recordings that start with the operator memory of what a device did before them (tests of the memory fix).

A plan's files are played in order, so each sweep starts in the operator states the file before left, and a
user's recording starts after whatever the actuator did before.  :func:`record` plays a history on a device
path from the centred state, keeps its operator states, and records a new input from them (D(s) at rest at
the first sample, as when the device rested before the recording), with the embedded sensor's noise.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.signal import lfilter, lfilter_zi

from piezo_ident.identify.plan import design_plan
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.models.play import pi_output
from piezo_ident.simulate.plant import PlantPath, paper_cantilever

TS = 2e-4
NOISE_UM, QUANTUM_UM = 0.02, 0.01
#: the RMS error of a model at the noise level: 20 nm of noise and 10 nm of quantisation
NOISE_RMS = float(np.sqrt(NOISE_UM ** 2 + QUANTUM_UM ** 2 / 12))


def paper_y() -> PlantPath:
    """The embedded device's y path (7 operators up to 7.3 V, poles -2328 and -172 rad/s, no delay)."""
    return paper_cantilever().direct("y")


def made_up() -> PlantPath:
    """Another device: other radii and weights, a real zero and other poles, and a 3-sample delay of its own."""
    h = PIModel(radii=[0.0, 0.7, 1.6, 2.8, 4.1, 5.6, 7.8], weights=[1.9, 0.4, 0.28, 0.2, 0.15, 0.1, 0.06],
                delay_samples=3)
    return PlantPath(h, Dynamics(zeros=[-9000.0], poles=[-2800.0, -260.0]))


DEVICES = {"paper": paper_y, "made_up": made_up}


def plan_inputs(duration="short", voltage_limits=None) -> dict:
    """The input U_y of each file of a y-only plan, by kind: steps, broadband, hysteresis, hysteresis_check."""
    plan = design_plan(axes=("y",), duration=duration, voltage_limits=voltage_limits)
    return {e.kind: e.inputs["y"] for e in plan.experiments}


def ramps(levels, n_per: int = 2000) -> np.ndarray:
    """Straight moves between ``levels`` (V), ``n_per`` samples each, then a rest at the last one."""
    out = [np.linspace(a, b, n_per, endpoint=False) for a, b in zip(levels[:-1], levels[1:])]
    return np.concatenate(out + [np.full(n_per, float(levels[-1]))])


def record(path: PlantPath, history: np.ndarray, u: np.ndarray, seed: int) -> np.ndarray:
    """The measured output (µm) of ``u`` played after ``history`` on ``path`` (see the module docstring)."""
    h = path.hysteresis
    z = h.at_rest(float(history[0])).initial_state
    _, z = pi_output(np.asarray(history, dtype=float), h.radii, h.weights, h.offset, z, return_state=True)
    h = replace(h, initial_state=z).at_rest(float(u[0]))
    out = h.output(u)
    rest = h.offset + float(h.weights @ h.initial_state)
    b, a = path.dynamics.sensor_tf(TS)
    y = lfilter(b, a, out, zi=lfilter_zi(b, a) * rest)[0]
    y = y + np.random.default_rng(seed).normal(0.0, NOISE_UM, y.size)
    return np.round(y / QUANTUM_UM) * QUANTUM_UM
