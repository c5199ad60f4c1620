"""Simulated devices with any number of named axes, as MODEL.json documents (the truth a fit would recover).

Built from the library's model objects directly (PI hysteresis, D(s)), independent of any fit:

- :func:`single_stack`: one axis ``x``, a piezo stack with a lightly damped mode at 1.1 kHz behind an
  amplifier lag, 10 kHz sampling;
- :func:`three_axis_stage`: axes ``x``, ``y``, ``z`` with different dynamics on each axis (a real pair,
  a non-minimum-phase zero, a damped mode) and all six cross paths, 3-9 % of the receiving axis's range,
  each with its own hysteresis and dynamics.
"""

from __future__ import annotations

import math

from piezo_ident.io.modelfile import new_model
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.hysteresis import PIModel

RADII = [0.0, 0.8, 1.9, 3.1, 4.4, 5.8, 7.3]
SHAPE = [1.0, 0.16, 0.11, 0.08, 0.055, 0.036, 0.023]


def pi_model(scale_um_per_v: float, radii=RADII, shape=SHAPE) -> PIModel:
    """A PI hysteresis of the usual shape (a loop about a tenth of the range wide), ``scale`` µm/V initially."""
    return PIModel(radii=list(radii), weights=[scale_um_per_v * w for w in shape])


def mode(frequency_hz: float, damping: float) -> list[complex]:
    """The two poles of a mode (rad/s)."""
    w = 2 * math.pi * frequency_hz
    return [complex(-damping * w, w * math.sqrt(1 - damping ** 2)), complex(-damping * w, -w * math.sqrt(1 - damping ** 2))]


def model_document(paths: dict, sample_time_s: float, *, noise_std_um: float = 0.005, quantum_um: float = 0.001,
                   voltage_limits_v=(-10.0, 10.0)) -> dict:
    """A MODEL.json document of ``{(in_axis, out_axis): (PIModel, Dynamics)}``, direct paths required."""
    model = new_model()
    axes = list(dict.fromkeys(o for (_, o) in paths))
    for a in axes:
        h, d = paths[(a, a)]
        model["axes"][a] = {"hysteresis": h.to_dict(), "dynamics": d.to_dict(),
                            "sensor": {"noise_std_um": noise_std_um, "quantum_um": quantum_um,
                                       "sample_time": sample_time_s},
                            "voltage_limits": [float(v) for v in voltage_limits_v]}
    for (i, o), (h, d) in paths.items():
        if i != o:
            model["axes"][o].setdefault("coupling", {})[i] = {"hysteresis": h.to_dict(), "dynamics": d.to_dict()}
    return model


def single_stack() -> dict:
    """One axis ``x``: about 27 µm at 10 V, a 1.1 kHz mode (ζ = 0.05) behind a 400 Hz amplifier lag, 10 kHz."""
    dyn = Dynamics(zeros=[], poles=mode(1100.0, 0.05) + [complex(-2 * math.pi * 400.0, 0.0)])
    return model_document({("x", "x"): (pi_model(2.0), dyn)}, 1e-4)


#: the cross paths of the three-axis stage: (from, to) -> (share of the receiving axis's gain, dynamics' poles)
THREE_AXIS_CROSS = {("y", "x"): 0.03, ("z", "x"): 0.06, ("x", "y"): 0.09,
                    ("z", "y"): 0.04, ("x", "z"): 0.05, ("y", "z"): 0.08}


def three_axis_stage(coupling_factor: float = 1.0) -> dict:
    """Axes ``x``, ``y``, ``z`` (0.2 ms), six cross paths of 3-9 % (times ``coupling_factor``)."""
    gains = {"x": 2.2, "y": 1.8, "z": 1.5}
    direct = {"x": Dynamics(zeros=[], poles=[-2500.0, -400.0]),
              "y": Dynamics(zeros=[4000.0], poles=[-3000.0, -350.0]),
              "z": Dynamics(zeros=[], poles=mode(300.0, 0.3) + [-900.0])}
    paths = {(a, a): (pi_model(gains[a]), direct[a]) for a in gains}
    cross_poles = {"x": [-1800.0, -300.0], "y": [-2200.0, -250.0], "z": [-1500.0, -500.0]}
    for (i, o), share in THREE_AXIS_CROSS.items():
        # the cross path's own hysteresis (narrower loop) and dynamics between those of the two axes
        h = pi_model(coupling_factor * share * gains[o], radii=[0.0, 1.5, 4.0], shape=[1.0, 0.12, 0.06])
        paths[(i, o)] = (h, Dynamics(zeros=[], poles=cross_poles[i]))
    return model_document(paths, 2e-4)


def coupled_paper_device(scale: float = 2.0) -> dict:
    """The embedded device (paper-like cantilever) with its coupling paths ``scale`` times stronger.

    Its coupling is about 4 % (U_z -> y) and 2 % (U_y -> z) of the receiving axis's range; ``scale = 2``
    makes it 8 % and 4 %.
    """
    from dataclasses import replace

    from piezo_ident.simulate.plant import PlantPath, paper_cantilever

    p = paper_cantilever()
    paths = {k: (v if k[0] == k[1] else PlantPath(replace(v.hysteresis, weights=[scale * w for w in v.hysteresis.weights]),
                                                 v.dynamics))
             for k, v in p.paths.items()}
    return replace(p, paths=paths).to_model()
