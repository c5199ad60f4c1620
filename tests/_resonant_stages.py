"""Made-up nanopositioning stages with lightly damped modes, and models of them a few % off.

The truth is a :class:`Cantilever` of two uncoupled axes, each the paper cantilever's hysteresis followed
by a D(s) with modes; the model is the same file with the modes' frequencies moved (what a fit that
missed them by that much would say), so that a controller designed from the model is judged on the truth.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np

from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.simulate.plant import Cantilever, PlantPath, paper_cantilever

TS = 1e-4                       # 10 kHz
STEP_UM = {"y": 1.0, "z": 1.0}  # small steps: the fast specs ask for several times the step in v


def mode(f_hz: float, zeta: float) -> list[complex]:
    w = 2 * math.pi * f_hz
    p = complex(-zeta * w, w * math.sqrt(1 - zeta * zeta))
    return [p, p.conjugate()]


def mode_and_slow_pole(f_hz: float = 300.0, zeta: float = 0.04) -> Dynamics:
    """A mode at 300 Hz (zeta 0.04) and a slow real pole at 15 Hz."""
    return Dynamics(zeros=[], poles=mode(f_hz, zeta) + [-2 * math.pi * 15.0])


def two_mode_stage(f1_hz: float = 400.0, f2_hz: float = 2500.0) -> Dynamics:
    """Modes at 400 Hz (zeta 0.03) and 2.5 kHz (zeta 0.02), a real pole at 80 Hz."""
    return Dynamics(zeros=[], poles=mode(f1_hz, 0.03) + mode(f2_hz, 0.02) + [-2 * math.pi * 80.0])


def stage(dyn: dict, delay_samples: int = 0, noise_um: float = 0.002) -> Cantilever:
    """Two uncoupled axes: the paper cantilever's hysteresis (with a delay of whole samples) and ``dyn[axis]``."""
    base = paper_cantilever(TS)
    paths = {(ax, ax): PlantPath(replace(base.direct(ax).hysteresis, delay_samples=delay_samples), dyn[ax])
             for ax in ("y", "z")}
    return Cantilever(paths=paths, sample_time_s=TS, noise_std_um={"y": noise_um, "z": noise_um},
                      quantum_um=noise_um / 2)


def model_of(truth: Cantilever, dyn: dict) -> dict:
    """The truth's MODEL.json with the dynamics of each axis replaced by ``dyn[axis]`` (the fitted model)."""
    model = truth.to_model()
    for ax, d in dyn.items():
        model["axes"][ax]["dynamics"] = d.to_dict()
    return model


def synth(model: dict, spec_s: float, design: str = "full"):
    from piezo_ident.control.imc import synthesize_controller

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        return synthesize_controller(model, spec_s, design=design)


def validate(controller, truth: Cantilever, spec_s: float):
    from piezo_ident.simulate.validate import validate_controller

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        return validate_controller(controller, truth.to_model(), rng=np.random.default_rng(0), step_um=STEP_UM,
                                   segment_s=max(10 * spec_s, 0.05))
