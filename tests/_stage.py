"""A made-up nanopositioning stage with a lightly damped mode, a slow real pole and an input delay, and its data.

Axis y: ``D(s)`` with a mode at 300 Hz (zeta 0.04) and a real pole at 15 Hz, an input delay of 2.6 samples at
10 kHz (0.26 ms), a mild Prandtl-Ishlinskii hysteresis (about 3 µm/V); axis z: the paper's D_z with its
hysteresis, no delay; small coupling both ways.  The data are simulated by the project's plant
(:class:`piezo_ident.simulate.plant.Cantilever`, whose sampling the fractional-delay tests check against a
fine-step lsim), with 10 nm sensor noise:

* ``step_y.csv``: one 5 V step of U_y (0.3 s);
* ``prbs_y.csv``: a PRBS of ±0.4 V about 0 V (1 s), small enough that no play operator but the first moves
  after the start (the hysteresis is then a gain: the linear fit's K is that gain);
* ``frf_y.csv``: the stage's sampled frequency response ``K G(e^(jωT))`` at 250 log-spaced frequencies up to
  4 kHz with 1 % relative complex noise and a coherence column, as a signal analyser measuring the rig would
  give it;
* ``sine_y.csv``: a 2 Hz sine of 8 V (for the hysteresis);
* ``truth.json``: the true plant as a MODEL.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from piezo_ident.models.dynamics import Dynamics, paper_dynamics
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.plant import Cantilever, PlantPath

TS = 1e-4
DELAY_SAMPLES = 2.6
MODE_HZ, MODE_ZETA, SLOW_HZ = 300.0, 0.04, 15.0
NOISE_UM = 0.01


def mode(f_hz: float, zeta: float) -> list[complex]:
    w = 2 * np.pi * f_hz
    p = complex(-zeta * w, w * np.sqrt(1 - zeta * zeta))
    return [p, p.conjugate()]


def stage_dynamics() -> Dynamics:
    return Dynamics([], mode(MODE_HZ, MODE_ZETA) + [-2 * np.pi * SLOW_HZ], delay_s=DELAY_SAMPLES * TS)


def stage() -> Cantilever:
    hy = PIModel(radii=[0.0, 0.5, 1.5, 3.0], weights=[2.6, 0.2, 0.15, 0.1])
    hz = PIModel(radii=[0.0, 0.8, 2.0], weights=[2.4, 0.25, 0.15])
    return Cantilever(
        paths={("y", "y"): PlantPath(hy, stage_dynamics()),
               ("z", "z"): PlantPath(hz, paper_dynamics()["z"]),
               ("y", "z"): PlantPath(PIModel([0.0], [0.03]), Dynamics([], [-2000.0, -200.0])),
               ("z", "y"): PlantPath(PIModel([0.0], [0.04]), Dynamics([], [-1800.0, -150.0]))},
        sample_time_s=TS, noise_std_um={"y": NOISE_UM, "z": NOISE_UM}, quantum_um=0.0)


def _csv(path: Path, t, u_y, u_z, y, z) -> Path:
    np.savetxt(path, np.column_stack([t, u_y, u_z, y, z]), delimiter=",", header="t,u_y,u_z,y,z", comments="",
               fmt=["%.6f", "%.6f", "%.6f", "%.6f", "%.6f"])
    return path


def _record(plant: Cantilever, u_y: np.ndarray, seed: int):
    u = {"y": u_y, "z": np.zeros(u_y.size)}
    m = plant.simulate(u, np.random.default_rng(seed))
    return np.arange(u_y.size) * TS, u["y"], u["z"], m["y"], m["z"]


def prbs(n: int, seed: int, amplitude_v: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.where(rng.random(n) < 0.5, -amplitude_v, amplitude_v)


def sampled_frf(plant: Cantilever, f_hz) -> np.ndarray:
    """``w_0 G(e^(jωT))`` of axis y with the sensor convention (the small-signal gain of the hysteresis)."""
    path = plant.direct("y")
    b, a = path.dynamics.sensor_tf(TS)
    zinv = np.exp(-2j * np.pi * np.asarray(f_hz) * TS)
    return path.hysteresis.weights[0] * np.polyval(b[::-1], zinv) / np.polyval(a[::-1], zinv)


def write_stage(out: Path) -> dict:
    """All the files of the module docstring in ``out``; their paths by name."""
    out.mkdir(parents=True, exist_ok=True)
    plant = stage()
    files = {}
    n = 3000
    u = np.where(np.arange(n) >= 300, 5.0, 0.0)
    files["step"] = _csv(out / "step_y.csv", *_record(plant, u, 1))
    files["prbs"] = _csv(out / "prbs_y.csv", *_record(plant, prbs(10_000, 2, 0.4), 2))
    t = np.arange(20_000) * TS
    files["sine"] = _csv(out / "sine_y.csv", *_record(plant, 8.0 * np.sin(2 * np.pi * 2.0 * t), 3))
    f = np.geomspace(5.0, 4000.0, 250)
    rng = np.random.default_rng(4)
    h = sampled_frf(plant, f) * (1 + 0.01 * (rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size)) / np.sqrt(2))
    coh = np.clip(0.995 - 0.02 * rng.random(f.size), 0, 1)
    np.savetxt(out / "frf_y.csv", np.column_stack([f, h.real, h.imag, coh]), delimiter=",",
               header="f,re,im,coherence", comments="", fmt="%.10g")
    files["frf"] = out / "frf_y.csv"
    files["truth"] = out / "truth.json"
    files["truth"].write_text(json.dumps(plant.to_model(), allow_nan=False))
    return files
