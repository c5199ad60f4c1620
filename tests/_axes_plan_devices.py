"""Simulated devices of one and of three axes (issue #20): the chain must take any number of named axes.

- ``stack``: a single piezo stack, axis ``x``, with a lightly damped mode at 1.1 kHz (5 %) and a slow pole;
- ``stage``: a three-axis stage ``x``, ``y``, ``z`` with different dynamics per axis (two real poles, a real
  zero and two poles, a 400 Hz mode) and six cross paths of 3 to 9 % of the direct range, each with its own
  hysteresis and dynamics.

Sensor noise 20 nm and 10 nm quantisation, ±10 V amplifiers, as the embedded device.
"""

from __future__ import annotations

import numpy as np

from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.plant import Cantilever, PlantPath

#: the cross paths of the stage, ``(input, output): fraction of the output's direct range``
STAGE_CROSS = {("x", "y"): 0.03, ("x", "z"): 0.09, ("y", "x"): 0.05, ("y", "z"): 0.04,
               ("z", "x"): 0.07, ("z", "y"): 0.06}


def _mode(f_hz: float, zeta: float, *real) -> Dynamics:
    w = 2 * np.pi * f_hz
    pair = [complex(-zeta * w, w * np.sqrt(1 - zeta ** 2)), complex(-zeta * w, -w * np.sqrt(1 - zeta ** 2))]
    return Dynamics(zeros=[], poles=pair + list(real))


def stack() -> Cantilever:
    """One stack, axis x: 1.1 kHz mode (5 % damping) and a slow pole at 600 rad/s, about 30 µm at 10 V."""
    h = PIModel(radii=[0.0, 0.7, 1.7, 2.9, 4.2, 5.7, 7.4], weights=[2.1, 0.38, 0.26, 0.19, 0.13, 0.08, 0.05])
    return Cantilever(paths={("x", "x"): PlantPath(h, _mode(1100.0, 0.05, -600.0))}, noise_std_um={"x": 0.02})


def _direct_hysteresis() -> dict:
    return {"x": PIModel(radii=[0.0, 0.8, 1.9, 3.1, 4.4, 5.8, 7.3], weights=[2.2, 0.35, 0.25, 0.18, 0.12, 0.08, 0.05]),
            "y": PIModel(radii=[0.0, 0.6, 1.5, 2.6, 3.7, 5.0, 6.6, 8.2],
                         weights=[2.0, 0.40, 0.30, 0.20, 0.14, 0.10, 0.06, 0.04]),
            "z": PIModel(radii=[0.0, 0.5, 1.4, 2.6, 4.0, 6.0, 8.5], weights=[1.6, 0.45, 0.3, 0.25, 0.2, 0.12, 0.08])}


def stage() -> Cantilever:
    """Three axes x, y, z; different dynamics per axis; six cross paths of 3-9 % with their own hysteresis."""
    direct = _direct_hysteresis()
    dyn = {"x": Dynamics(zeros=[], poles=[-2100.0, -180.0]),
           "y": Dynamics(zeros=[-6000.0], poles=[-1900.0, -260.0]),
           "z": _mode(400.0, 0.08, -250.0)}
    paths = {(a, a): PlantPath(direct[a], dyn[a]) for a in ("x", "y", "z")}
    cross_poles = iter([[-1500.0, -200.0], [-2500.0, -150.0], [-1800.0, -300.0], [-3000.0, -220.0],
                        [-1200.0, -170.0], [-2200.0, -240.0]])
    for (i, o), frac in STAGE_CROSS.items():
        # the coupling's own loop: three operators, its range ``frac`` of the output's direct range at 10 V
        shape = np.array([0.7, 0.2, 0.1])
        scale = frac * range_um(direct[o]) / range_um(PIModel(radii=[0.0, 1.2, 3.5], weights=shape))
        paths[(i, o)] = PlantPath(PIModel(radii=[0.0, 1.2, 3.5], weights=shape * scale),
                                  Dynamics(zeros=[], poles=next(cross_poles)))
    return Cantilever(paths=paths, noise_std_um={a: 0.02 for a in ("x", "y", "z")})


def range_um(h: PIModel, limits=(-10.0, 10.0)) -> float:
    """The static range of a PI model over a full swing between the limits (after its memory is wiped)."""
    u = np.concatenate([np.linspace(0.0, limits[1], 500), np.linspace(limits[1], limits[0], 1000),
                        np.linspace(limits[0], limits[1], 1000)])
    return float(np.ptp(h.at_rest(0.0).output(u)[500:]))


DEVICES = {"stack": stack, "stage": stage}


def multisine_realisations(device: Cantilever, n_realisations: int, seed: int = 0, *, periods: int = 4,
                           amplitude_v: float = 1.0) -> list:
    """Records of random-phase multisines played on every input at once, independent phases per input and per
    realisation (uncorrelated), lines of the plan's broadband design (2.5 Hz to 40 % of the sample rate),
    faded in from rest over one period: ``[({axis: U}, {axis: m})]`` with sensor noise."""
    from piezo_ident.identify.plan import BROADBAND_PERIOD_S, _multisine_lines

    ts = device.sample_time_s
    period_n = int(round(BROADBAND_PERIOD_S / ts))
    lines = _multisine_lines(ts, period_n)
    rng = np.random.default_rng(seed)
    fade = 0.5 * (1.0 - np.cos(np.pi * np.arange(period_n) / period_n))
    out = []
    for _ in range(n_realisations):
        u = {}
        for a in device.axes:
            spec = np.zeros(period_n // 2 + 1, dtype=complex)
            spec[lines] = np.exp(1j * rng.uniform(0.0, 2 * np.pi, lines.size))
            one = np.fft.irfft(spec, period_n)
            one *= amplitude_v / np.max(np.abs(one))
            u[a] = np.concatenate([np.zeros(200), one * fade, np.tile(one, periods)])
        out.append((u, device.simulate(u, rng)))
    return out


def renamed(device: Cantilever, names: dict) -> Cantilever:
    """The device with its axes renamed (``{'x': 'a1', ...}``): names are the user's."""
    from dataclasses import replace

    return replace(device, paths={(names[i], names[o]): p for (i, o), p in device.paths.items()},
                   noise_std_um={names[a]: v for a, v in device.noise_std_um.items()}, axes=None)


def write_records(records: list, folder, stem: str = "multisine", ts: float = 2e-4) -> list:
    """Each record as a CSV file ``<stem>_<k>.csv`` with columns t, u_<axis> of every input, <axis> of every
    output (the outputs to 10 pm); the paths."""
    import pandas as pd
    from pathlib import Path

    out = []
    for k, (u, m) in enumerate(records):
        n = next(iter(u.values())).size
        frame = {"t": np.arange(n) * ts, **{f"u_{a}": v for a, v in u.items()}, **dict(m)}
        path = Path(folder) / f"{stem}_{k + 1}.csv"
        pd.DataFrame(frame).to_csv(path, index=False, float_format="%.8g")
        out.append(path)
    return out
