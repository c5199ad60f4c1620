"""Simulated devices the experiment plan is tried on (tests of issue #14): the embedded one and made-up ones.

Each differs from the embedded device in what the plan must determine without being told: other poles and
zeros and another hysteresis, a strong (8 %) cross coupling, a lightly damped mechanical mode (three poles),
an input delay of a fraction of a sample more than two.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.plant import Cantilever, PlantPath, paper_cantilever


def other_poles() -> Cantilever:
    """Poles and zeros unlike the paper's (a faster and a slower mode, complex zeros on y), a wider loop."""
    hy = PIModel(radii=[0.0, 0.5, 1.4, 2.6, 4.0, 6.0, 8.5], weights=[1.6, 0.45, 0.3, 0.25, 0.2, 0.12, 0.08])
    hz = PIModel(radii=[0.0, 1.0, 2.2, 3.5, 5.5, 7.5], weights=[2.6, 0.3, 0.25, 0.15, 0.1, 0.05])
    dy = Dynamics(zeros=np.roots([1.0, 9000.0, 4.5e7]), poles=[-3500.0, -140.0])
    dz = Dynamics(zeros=[-9000.0, 5000.0], poles=[-1200.0, -320.0])
    base = paper_cantilever()
    return replace(base, paths={**base.paths, ("y", "y"): PlantPath(hy, dy), ("z", "z"): PlantPath(hz, dz)})


def strong_coupling() -> Cantilever:
    """The embedded device with each cross path scaled to about 8 % of the direct range."""
    base = paper_cantilever()
    paths = dict(base.paths)
    for (i, o), scale in ((("y", "z"), 4.0), (("z", "y"), 2.0)):
        h = paths[(i, o)].hysteresis
        paths[(i, o)] = replace(paths[(i, o)], hysteresis=replace(h, weights=h.weights * scale))
    return replace(base, paths=paths)


def lightly_damped() -> Cantilever:
    """A mechanical mode at 250 Hz with 5 % damping on y (three poles), and one at 400 Hz, 8 %, on z."""
    base = paper_cantilever()

    def mode(f_hz, zeta, slow):
        w = 2 * np.pi * f_hz
        return Dynamics(zeros=[], poles=[complex(-zeta * w, w * np.sqrt(1 - zeta**2)),
                                         complex(-zeta * w, -w * np.sqrt(1 - zeta**2)), slow])

    paths = dict(base.paths)
    paths[("y", "y")] = replace(paths[("y", "y")], dynamics=mode(250.0, 0.05, -200.0))
    paths[("z", "z")] = replace(paths[("z", "z")], dynamics=mode(400.0, 0.08, -250.0))
    return replace(base, paths=paths)


def delayed() -> Cantilever:
    """The embedded device behind an input delay of 2.6 samples (0.52 ms: an amplifier and a converter), on
    every path (one dead time for the whole rig)."""
    base = paper_cantilever()
    delay_s = 2.6 * base.sample_time_s
    paths = {k: replace(p, dynamics=replace(p.dynamics, delay_s=delay_s)) for k, p in base.paths.items()}
    return replace(base, paths=paths)


def unipolar() -> Cantilever:
    """The embedded device on a 0-100 V amplifier: every radius 5x, every weight / 5 (the same output range)."""
    base = paper_cantilever()
    paths = {k: replace(p, hysteresis=replace(p.hysteresis, radii=p.hysteresis.radii * 5,
                                              weights=p.hysteresis.weights / 5))
             for k, p in base.paths.items()}
    return replace(base, paths=paths, voltage_limits_v=(0.0, 100.0))


DEVICES = {"paper": paper_cantilever, "other_poles": other_poles, "strong_coupling": strong_coupling,
           "lightly_damped": lightly_damped}
