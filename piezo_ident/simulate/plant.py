"""The simulated 2-DOF piezocantilever: hysteresis, dynamics, coupling, sensor.

Each output axis ``o`` is the sum of paths from each input axis ``i``
(paper eq. 6)::

    m_o = sum_i D_io( H_io( clip(U_i) ) ) + noise, quantised

with the direct paths ``(y, y)`` and ``(z, z)`` and the coupling paths
``(z, y)`` (U_z -> y) and ``(y, z)`` (U_y -> z).  The inputs are held by a
zero-order hold at ``sample_time_s``; the sensor sample ``m_k`` is read
before ``U_k`` is applied (docs/realtime-loop.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from piezo_ident.models.dynamics import Dynamics, paper_dynamics
from piezo_ident.errors import InputError, ModelError
from piezo_ident.models.hysteresis import PIModel

AXES = ("y", "z")


@dataclass(frozen=True)
class PlantPath:
    """One input-to-output path: a PI hysteresis followed by D(s)."""

    hysteresis: PIModel
    dynamics: Dynamics


@dataclass(frozen=True)
class Cantilever:
    """A 2-DOF piezocantilever with additive output coupling.

    Parameters
    ----------
    paths : dict
        ``{(input_axis, output_axis): PlantPath}``; the direct paths are required.
    sample_time_s : float
        ZOH sample time.
    noise_std_um : dict
        Gaussian sensor-noise standard deviation per output axis, in µm.
    quantum_um : float
        Sensor quantisation step in µm (0 for none).
    voltage_limits_v : tuple
        Amplifier limits applied to each input, in V.
    """

    paths: dict
    sample_time_s: float = 2e-4
    noise_std_um: dict = field(default_factory=lambda: {"y": 0.02, "z": 0.02})
    quantum_um: float = 0.01
    voltage_limits_v: tuple = (-10.0, 10.0)

    def __post_init__(self) -> None:
        for ax in AXES:
            if (ax, ax) not in self.paths:
                raise ModelError(f"the plant has no direct path for axis {ax}")
        if not self.sample_time_s > 0:
            raise ModelError("the plant sample time must be positive")

    def direct(self, axis: str) -> PlantPath:
        return self.paths[(axis, axis)]

    def path_list(self) -> list[tuple[str, str, PlantPath]]:
        """Paths in a fixed order: ``(input_axis, output_axis, path)``."""
        return [(i, o, self.paths[(i, o)]) for o in AXES for i in AXES if (i, o) in self.paths]

    def noiseless_output(self, u: dict) -> dict:
        """Sensor outputs before noise and quantisation, for inputs ``{'y': U_y, 'z': U_z}`` in V."""
        from scipy.signal import lfilter, lfilter_zi

        lo, hi = self.voltage_limits_v
        n = None
        clipped = {}
        for ax in AXES:
            arr = np.asarray(u.get(ax, 0.0), dtype=float)
            clipped[ax] = arr
            if arr.ndim == 1:
                n = arr.size if n is None else n
                if arr.size != n:
                    raise InputError("the two input sequences must have the same length")
        if n is None:
            raise InputError("give at least one input sequence")
        for ax in AXES:
            clipped[ax] = np.clip(np.broadcast_to(clipped[ax], (n,)), lo, hi)
        out = {ax: np.zeros(n) for ax in AXES}
        for i, o, path in self.path_list():
            h = path.hysteresis.output(clipped[i])
            h_rest = path.hysteresis.offset + float(path.hysteresis.weights @ path.hysteresis.initial_state)
            b, a = path.dynamics.sensor_tf(self.sample_time_s)
            # a static D (no poles) has no filter state
            zi = lfilter_zi(b, a) * h_rest if len(a) > 1 else np.zeros(max(len(a), len(b)) - 1)
            out[o] += lfilter(b, a, h, zi=zi)[0]
        return out

    def measure(self, y: dict, rng: np.random.Generator) -> dict:
        """Add sensor noise and quantisation to noiseless outputs."""
        res = {}
        for ax in AXES:
            m = y[ax] + rng.normal(0.0, self.noise_std_um.get(ax, 0.0), size=y[ax].shape)
            if self.quantum_um > 0:
                m = np.round(m / self.quantum_um) * self.quantum_um
            res[ax] = m
        return res

    def simulate(self, u: dict, rng: np.random.Generator | None = None) -> dict:
        """Open-loop measured outputs for inputs ``{'y': U_y, 'z': U_z}`` (V); noiseless when ``rng`` is None."""
        y = self.noiseless_output(u)
        return y if rng is None else self.measure(y, rng)

    def to_model(self) -> dict:
        """The plant as a MODEL.json document (the truth file of a simulated dataset)."""
        from piezo_ident.io.modelfile import new_model

        model = new_model()
        for i, o, path in self.path_list():
            ax = model["axes"].setdefault(o, {})
            sec = {"hysteresis": path.hysteresis.to_dict(), "dynamics": path.dynamics.to_dict()}
            if i == o:
                ax.update(sec)
            else:
                ax.setdefault("coupling", {})[i] = sec
        for ax in AXES:
            model["axes"][ax]["sensor"] = {"noise_std_um": float(self.noise_std_um.get(ax, 0.0)),
                                          "quantum_um": float(self.quantum_um),
                                          "sample_time": float(self.sample_time_s)}
            model["axes"][ax]["voltage_limits"] = [float(v) for v in self.voltage_limits_v]
        return model

    @classmethod
    def from_model(cls, model: dict, sample_time_s: float | None = None) -> "Cantilever":
        """Build the plant described by a MODEL.json document (coupling paths where present)."""
        from piezo_ident.io.modelfile import (axis_sample_time, delay_in_samples, hysteresis_delay_s,
                                              model_sample_time, voltage_limits)

        ts = sample_time_s if sample_time_s is not None else model_sample_time(model)
        if ts is None:
            raise ModelError("the model does not say its sample time; give one")

        def path(sec: dict, axis_ts: float | None, where: str) -> PlantPath:
            # a delay counts samples of the recording its hysteresis was fitted from: convert it to the plant's
            h = PIModel.from_dict(sec["hysteresis"])
            delay, _ = delay_in_samples(hysteresis_delay_s(sec["hysteresis"], axis_ts or ts, where), ts)
            if delay != h.delay_samples:
                h = replace(h, delay_samples=delay)
            return PlantPath(h, Dynamics.from_dict(sec["dynamics"]))

        paths = {}
        noise, quantum, limits = {}, 0.0, {}
        for o in AXES:
            ax = model.get("axes", {}).get(o)
            if not ax or "hysteresis" not in ax or "dynamics" not in ax:
                raise ModelError(f"the model has no complete hysteresis and dynamics for axis {o}")
            axis_ts = axis_sample_time(ax, o)
            try:
                paths[(o, o)] = path(ax, axis_ts, f"axes.{o}.hysteresis")
                for i, sec in ax.get("coupling", {}).items():
                    if "hysteresis" in sec and "dynamics" in sec:
                        paths[(i, o)] = path(sec, axis_ts, f"axes.{o}.coupling.{i}.hysteresis")
            except ModelError as exc:
                raise ModelError(f"axis {o} of the model: {exc}") from None
            # the sensor section when present, else what fit-dynamics estimated from the steps
            sensor = ax.get("sensor") or ax["dynamics"]
            noise[o] = float(sensor.get("noise_std_um", 0.0))
            quantum = max(quantum, float(sensor.get("quantum_um", 0.0)))
            limits[o] = voltage_limits(ax, o)
        if limits["y"] != limits["z"]:
            # one amplifier range for both inputs (the compiled loop clips both to it): refuse rather than
            # clip one axis to the other's range
            raise ModelError(f"the simulated plant has one voltage range for both axes, but the model gives "
                             f"y {list(limits['y'])} V and z {list(limits['z'])} V (axes.<axis>.voltage_limits, "
                             f"default [-10, 10]); give both axes the same range")
        return cls(paths=paths, sample_time_s=float(ts), noise_std_um=noise, quantum_um=quantum,
                   voltage_limits_v=limits["y"])


def paper_cantilever(sample_time_s: float = 2e-4) -> Cantilever:
    """The simulated cantilever behind the embedded dataset (parameters chosen like the paper's device).

    About 30 µm at 10 V on each axis with a hysteresis loop about 9 % of the
    range wide, D_y and D_z of paper eq. 8 (D(0) = 1), coupling of a few %
    of the direct range with its own hysteresis, 20 nm sensor noise and
    10 nm quantisation (the Keyence sensors), ±10 V amplifiers.
    """
    d = paper_dynamics()
    hy = PIModel(radii=[0.0, 0.8, 1.9, 3.1, 4.4, 5.8, 7.3],
                 weights=[2.2, 0.35, 0.25, 0.18, 0.12, 0.08, 0.05])
    hz = PIModel(radii=[0.0, 0.6, 1.5, 2.6, 3.7, 5.0, 6.6, 8.2],
                 weights=[2.0, 0.40, 0.30, 0.20, 0.14, 0.10, 0.06, 0.04])
    # U_y -> z: about 0.6 µm at 10 V (2 %); U_z -> y: about 1.3 µm at 10 V (4 %).
    c_yz = PIModel(radii=[0.0, 1.2, 3.5], weights=[0.045, 0.012, 0.008])
    c_zy = PIModel(radii=[0.0, 1.0, 3.0, 6.0], weights=[0.095, 0.02, 0.015, 0.01])
    dc_yz = Dynamics(zeros=[], poles=[-2100.0, -180.0])
    dc_zy = Dynamics(zeros=[-6000.0], poles=[-1900.0, -160.0])
    return Cantilever(
        paths={("y", "y"): PlantPath(hy, d["y"]), ("z", "z"): PlantPath(hz, d["z"]),
               ("y", "z"): PlantPath(c_yz, dc_yz), ("z", "y"): PlantPath(c_zy, dc_zy)},
        sample_time_s=sample_time_s,
    )
