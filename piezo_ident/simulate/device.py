"""A simulated device of any number of named axes, played open loop (the rig of ``simulate-plan``).

Each output axis ``o`` is the sum of the paths from every input axis ``i`` (paper eq. 6, for N axes)::

    m_o = sum_i D_io( H_io( clip(U_i) ) ) + noise, quantised

with the paths keyed ``(input, output)`` as in :class:`piezo_ident.simulate.plant.Cantilever` (the paper's
two axes, which the closed-loop kernel runs); a :class:`Device` is what the open-loop experiments of a plan
are played on, for one axis (a single stack), the paper's two or three (an XYZ stage, a tip/tilt mirror
with three actuators).  The inputs are held by a zero-order hold at ``sample_time_s``; the sensor sample
``m_k`` is read before ``U_k`` is applied.  For the paper's device it gives the Cantilever's outputs bit for
bit (the same operations in the same order, the noise drawn axis by axis in the same order).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from piezo_ident.errors import InputError, ModelError
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.plant import PlantPath

__all__ = ["Device", "PlantPath"]


@dataclass(frozen=True)
class Device:
    """A piezo device of N named axes with additive output coupling, simulated open loop.

    Parameters
    ----------
    paths : dict
        ``{(input_axis, output_axis): PlantPath}``; every axis has its direct path ``(a, a)``, and the axes
        are those of the direct paths, in their order.
    sample_time_s : float
        ZOH sample time in s.
    noise_std_um : dict
        Gaussian sensor-noise standard deviation per output axis, in µm (0 when absent).
    quantum_um : float
        Sensor quantisation step in µm (0 for none).
    voltage_limits_v : tuple
        Amplifier limits applied to every input, in V.
    """

    paths: dict
    sample_time_s: float = 2e-4
    noise_std_um: dict = field(default_factory=dict)
    quantum_um: float = 0.01
    voltage_limits_v: tuple = (-10.0, 10.0)

    def __post_init__(self) -> None:
        axes = self.axes
        if not axes:
            raise ModelError("the device has no direct path (input, output) of any axis")
        strays = [k for k in self.paths if k[0] not in axes or k[1] not in axes]
        if strays:
            i, o = strays[0]
            raise ModelError(f"the device's path U_{i} -> {o} joins an axis without a direct path")
        if not self.sample_time_s > 0:
            raise ModelError("the device sample time must be positive")

    @property
    def axes(self) -> tuple:
        """The device's axes: those of the direct paths, in the order of ``paths``."""
        return tuple(i for (i, o) in self.paths if i == o)

    @classmethod
    def of(cls, plant) -> "Device":
        """A Device with the paths, sample time, sensor and limits of another plant (a Cantilever)."""
        axes = tuple(getattr(plant, "axes", None) or sorted({o for (_, o) in plant.paths}))
        order = [(a, a) for a in axes] + [k for k in plant.paths if k[0] != k[1]]
        return cls(paths={k: plant.paths[k] for k in order}, sample_time_s=float(plant.sample_time_s),
                   noise_std_um=dict(plant.noise_std_um), quantum_um=float(plant.quantum_um),
                   voltage_limits_v=tuple(plant.voltage_limits_v))

    def path_list(self) -> list:
        """Paths in a fixed order, output by output, each output's inputs in the axes' order:
        ``(input_axis, output_axis, path)``."""
        axes = self.axes
        return [(i, o, self.paths[(i, o)]) for o in axes for i in axes if (i, o) in self.paths]

    def noiseless_output(self, u: dict) -> dict:
        """Sensor outputs before noise and quantisation, ``{axis: m}`` in µm, for inputs ``{axis: U}`` in V
        (an input not given rests at 0 V)."""
        lo, hi = self.voltage_limits_v
        unknown = [a for a in u if a not in self.axes]
        if unknown:
            raise InputError(f"the device has no input {unknown[0]} (its axes are {', '.join(self.axes)})")
        arrays = {ax: np.asarray(u.get(ax, 0.0), dtype=float) for ax in self.axes}
        lengths = {a.size for a in arrays.values() if a.ndim == 1}
        if not lengths:
            raise InputError("give at least one input sequence")
        if len(lengths) > 1:
            raise InputError("the input sequences must all have the same length")
        n = lengths.pop()
        clipped = {ax: np.clip(np.broadcast_to(a, (n,)), lo, hi) for ax, a in arrays.items()}
        return self.through_dynamics({(i, o): path.hysteresis.output(clipped[i]) for i, o, path in self.path_list()})

    def through_dynamics(self, hysteresis_um: dict) -> dict:
        """Sensor outputs before noise, ``{axis: m}`` in µm, from each path's hysteresis output
        ``{(input, output): h}`` (the input clipped to the voltage limits, the path's delay applied): each
        through its D(s) from rest at the hysteresis output of its initial state, summed per output axis."""
        from scipy.signal import lfilter, lfilter_zi

        n = next(iter(hysteresis_um.values())).size
        out = {ax: np.zeros(n) for ax in self.axes}
        for i, o, path in self.path_list():
            h_rest = path.hysteresis.offset + float(path.hysteresis.weights @ path.hysteresis.initial_state)
            b, a = path.dynamics.sensor_tf(self.sample_time_s)
            # a static D (no poles) has no filter state
            zi = lfilter_zi(b, a) * h_rest if len(a) > 1 else np.zeros(max(len(a), len(b)) - 1)
            out[o] += lfilter(b, a, hysteresis_um[(i, o)], zi=zi)[0]
        return out

    def measure(self, y: dict, rng: np.random.Generator) -> dict:
        """Sensor noise and quantisation added to noiseless outputs, axis by axis in the axes' order."""
        res = {}
        for ax in self.axes:
            m = y[ax] + rng.normal(0.0, self.noise_std_um.get(ax, 0.0), size=y[ax].shape)
            if self.quantum_um > 0:
                m = np.round(m / self.quantum_um) * self.quantum_um
            res[ax] = m
        return res

    def simulate(self, u: dict, rng: np.random.Generator | None = None) -> dict:
        """Open-loop measured outputs ``{axis: m}`` (µm) for inputs ``{axis: U}`` (V); noiseless when ``rng``
        is None."""
        y = self.noiseless_output(u)
        return y if rng is None else self.measure(y, rng)

    def to_model(self) -> dict:
        """The device as a MODEL.json document (the truth file of a simulated dataset)."""
        from piezo_ident.io.modelfile import new_model

        model = new_model()
        for i, o, path in self.path_list():
            ax = model["axes"].setdefault(o, {})
            sec = {"hysteresis": path.hysteresis.to_dict(), "dynamics": path.dynamics.to_dict()}
            if i == o:
                ax.update(sec)
            else:
                ax.setdefault("coupling", {})[i] = sec
        for ax in self.axes:
            model["axes"][ax]["sensor"] = {"noise_std_um": float(self.noise_std_um.get(ax, 0.0)),
                                          "quantum_um": float(self.quantum_um),
                                          "sample_time": float(self.sample_time_s)}
            model["axes"][ax]["voltage_limits"] = [float(v) for v in self.voltage_limits_v]
        return model

    @classmethod
    def from_model(cls, model: dict, sample_time_s: float | None = None) -> "Device":
        """The device a MODEL.json document describes: every axis of it, coupling paths where present.

        Raises
        ------
        ModelError
            No sample time, an axis without a complete hysteresis and dynamics, axes of different voltage
            ranges.
        """
        from piezo_ident.io.modelfile import (axis_sample_time, delay_in_samples, hysteresis_delay_s,
                                              model_sample_time, voltage_limits)

        ts = sample_time_s if sample_time_s is not None else model_sample_time(model)
        if ts is None:
            raise ModelError("the model does not say its sample time; give one")

        def path(sec: dict, axis_ts: float | None, where: str) -> PlantPath:
            # a delay counts samples of the recording its hysteresis was fitted from: convert it to the device's
            h = PIModel.from_dict(sec["hysteresis"])
            delay, _ = delay_in_samples(hysteresis_delay_s(sec["hysteresis"], axis_ts or ts, where), ts)
            if delay != h.delay_samples:
                h = replace(h, delay_samples=delay)
            return PlantPath(h, Dynamics.from_dict(sec["dynamics"]))

        axes = tuple(model.get("axes", {}))
        if not axes:
            raise ModelError("the model has no axes")
        direct, cross, noise, quantum, limits = {}, {}, {}, 0.0, {}
        for o in axes:
            ax = model["axes"][o]
            if "hysteresis" not in ax or "dynamics" not in ax:
                raise ModelError(f"the model has no complete hysteresis and dynamics for axis {o}")
            axis_ts = axis_sample_time(ax, o)
            try:
                direct[(o, o)] = path(ax, axis_ts, f"axes.{o}.hysteresis")
                for i, sec in ax.get("coupling", {}).items():
                    if "hysteresis" in sec and "dynamics" in sec:
                        cross[(i, o)] = path(sec, axis_ts, f"axes.{o}.coupling.{i}.hysteresis")
            except ModelError as exc:
                raise ModelError(f"axis {o} of the model: {exc}") from None
            sensor = ax.get("sensor") or ax["dynamics"]
            noise[o] = float(sensor.get("noise_std_um", 0.0))
            quantum = max(quantum, float(sensor.get("quantum_um", 0.0)))
            limits[o] = voltage_limits(ax, o)
        if len(set(limits.values())) > 1:
            raise ModelError(f"the simulated device has one voltage range for every input, but the model gives "
                             + ", ".join(f"{a} {list(v)} V" for a, v in limits.items())
                             + " (axes.<axis>.voltage_limits, default [-10, 10]); give every axis the same range")
        return cls(paths={**direct, **cross}, sample_time_s=float(ts), noise_std_um=noise, quantum_um=quantum,
                   voltage_limits_v=limits[axes[0]])
