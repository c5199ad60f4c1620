"""Devices and hand-made controllers of one and three axes for the tests of axes as data."""

from __future__ import annotations

import numpy as np

from piezo_ident.control.controller import AxisController, Controller, CrossTerm
from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.plant import Cantilever, PlantPath, paper_cantilever

TS = 2e-4


def stage3() -> Cantilever:
    """Three axes (x, y, z) with different dynamics, a delay, an offset, and six coupling paths of 3-9 %."""
    base = paper_cantilever()
    hy = base.direct("y").hysteresis
    hz = base.direct("z").hysteresis
    hx = PIModel(hy.radii, hy.weights * 0.9, offset=0.2, initial_state=np.linspace(0.1, -0.2, hy.n_operators),
                 delay_samples=1)
    dyn = {"x": Dynamics(zeros=[], poles=[[-700.0, 2400.0], [-700.0, -2400.0]]),
           "y": base.direct("y").dynamics, "z": base.direct("z").dynamics}
    paths = {("x", "x"): PlantPath(hx, dyn["x"]), ("y", "y"): PlantPath(hy, dyn["y"]),
             ("z", "z"): PlantPath(hz, dyn["z"])}
    gains = {("x", "y"): 0.03, ("x", "z"): 0.05, ("y", "x"): 0.07, ("y", "z"): 0.04, ("z", "x"): 0.09,
             ("z", "y"): 0.06}
    for (i, o), g in gains.items():
        paths[(i, o)] = PlantPath(PIModel([0.0, 1.5], [2.2 * g, 0.3 * g]), Dynamics(zeros=[], poles=[-1500.0, -200.0]))
    return Cantilever(paths=paths, sample_time_s=TS, noise_std_um={"x": 0.02, "y": 0.02, "z": 0.01},
                      quantum_um=0.0, voltage_limits_v=(-10.0, 10.0))


def axis_controller(plant: Cantilever, ax: str, tau_s: float = 0.004, limits=(-10.0, 10.0), cross=None):
    alpha = float(np.exp(-TS / tau_s))
    q = DiscreteTF([(1 - alpha) * 0.8, (1 - alpha) * 0.2], [1.0, -alpha])
    path = plant.direct(ax)
    b, a = path.dynamics.sensor_tf(TS)
    h = path.hysteresis
    comp = PIModel(h.radii, h.weights, h.offset, h.initial_state).inverse()
    return AxisController(comp, limits, q, DiscreteTF(b, a), cross=cross or {})


def full_cross_controller(plant: Cantilever) -> Controller:
    """Every axis with a cross term from every other axis (six on three axes): each a different filter."""
    axes = {}
    for n, ax in enumerate(plant.axes):
        cross = {}
        for m, o in enumerate(plant.axes):
            if o == ax:
                continue
            s = 0.01 * (1 + n + 2 * m)
            cross[o] = CrossTerm(DiscreteTF([-s, 0.5 * s], [1.0, -0.9]), DiscreteTF([0.0, s, -0.3 * s], [1.0, -0.7]))
        axes[ax] = axis_controller(plant, ax, cross=cross)
    return Controller(TS, axes)


def steps(axes, n: int, rng: np.random.Generator) -> dict:
    r = {}
    for ax in axes:
        x = np.zeros(n)
        for k0 in range(0, n, n // 5):
            x[k0:] = rng.uniform(-3, 22)
        r[ax] = x
    return r
