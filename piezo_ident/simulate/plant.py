"""The simulated piezo device of N named axes: hysteresis, dynamics, coupling, sensor.

Each output axis ``o`` is the sum of paths from each input axis ``i``
(paper eq. 6)::

    m_o = sum_i D_io( H_io( clip(U_i) ) ) + noise, quantised

with a direct path ``(a, a)`` for every axis and any coupling paths ``(i, o)``
(``U_i -> o``, keyed ``(input, output)``): the paper's 2-DOF cantilever has the axes
``y``, ``z`` and the coupling paths ``(z, y)`` and ``(y, z)``; a single stack has one
axis; an XYZ stage three axes and up to six coupling paths.  The inputs are held by a
zero-order hold at ``sample_time_s``; the sensor sample ``m_k`` is read before ``U_k``
is applied (docs/realtime-loop.md).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace

import numpy as np

from piezo_ident.models.dynamics import Dynamics, paper_dynamics
from piezo_ident.errors import InputError, ModelError
from piezo_ident.models.hysteresis import PIModel

#: the paper's two axes: the default where one is needed (the embedded datasets' writers import it as AXES)
DEFAULT_AXES = ("y", "z")
AXES = DEFAULT_AXES
_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
_DEFAULT_NOISE_UM = 0.02


@dataclass(frozen=True)
class PlantPath:
    """One input-to-output path: a PI hysteresis followed by D(s)."""

    hysteresis: PIModel
    dynamics: Dynamics


@dataclass(frozen=True)
class Cantilever:
    """A piezo device of N named axes with additive output coupling (the paper's 2-DOF cantilever, a stack, a stage).

    Parameters
    ----------
    paths : dict
        ``{(input_axis, output_axis): PlantPath}``; a direct path ``(a, a)`` for every axis.
    sample_time_s : float
        ZOH sample time.
    noise_std_um : dict, optional
        Gaussian sensor-noise standard deviation per output axis, in µm (an axis not named has none);
        default 0.02 µm on every axis.
    quantum_um : float
        Sensor quantisation step in µm (0 for none).
    voltage_limits_v : tuple or dict
        Amplifier limits applied to each input, in V: ``(low, high)`` for every axis, or ``{axis: (low, high)}``
        naming each axis's own amplifier (see :meth:`limits`).
    axes : tuple of str, optional
        The axis names in order; default: the direct paths' axes in the order of ``paths``.  Names match
        ``[A-Za-z][A-Za-z0-9_]*``.
    """

    paths: dict
    sample_time_s: float = 2e-4
    noise_std_um: dict | None = None
    quantum_um: float = 0.01
    voltage_limits_v: tuple | dict = (-10.0, 10.0)
    axes: tuple | None = None

    def __post_init__(self) -> None:
        for key in self.paths:
            if not (isinstance(key, tuple) and len(key) == 2):
                raise ModelError(f"the plant's paths are keyed (input axis, output axis), not {key!r}")
        axes = tuple(i for (i, o) in self.paths if i == o) if self.axes is None else tuple(self.axes)
        if not axes:
            raise ModelError("the plant needs at least one axis with a direct path")
        if len(set(axes)) != len(axes):
            raise ModelError(f"the plant's axes {list(axes)} name an axis twice")
        for ax in axes:
            if not (isinstance(ax, str) and _NAME.fullmatch(ax)):
                raise ModelError(f"the axis name {ax!r} must be a letter followed by letters, digits or _")
            if (ax, ax) not in self.paths:
                raise ModelError(f"the plant has no direct path for axis {ax}")
        for i, o in self.paths:
            if i not in axes or o not in axes:
                raise ModelError(f"the plant has a path from {i} to {o} but its axes are {', '.join(axes)}")
        if not self.sample_time_s > 0:
            raise ModelError("the plant sample time must be positive")
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "voltage_limits_v", _checked_limits(self.voltage_limits_v, axes))
        if self.noise_std_um is None:
            object.__setattr__(self, "noise_std_um", {ax: _DEFAULT_NOISE_UM for ax in axes})

    def direct(self, axis: str) -> PlantPath:
        return self.paths[(axis, axis)]

    def limits(self, axis: str) -> tuple[float, float]:
        """The voltage limits of ``axis``'s amplifier.

        Parameters
        ----------
        axis : str
            One of :attr:`axes`.

        Returns
        -------
        tuple of float
            ``(low, high)`` in V.
        """
        v = self.voltage_limits_v
        return v[axis] if isinstance(v, dict) else v

    def path_list(self) -> list[tuple[str, str, PlantPath]]:
        """Paths in a fixed order (by output axis, then input axis): ``(input_axis, output_axis, path)``."""
        return [(i, o, self.paths[(i, o)]) for o in self.axes for i in self.axes if (i, o) in self.paths]

    def noiseless_output(self, u: dict, rest_voltage_v: dict | None = None) -> dict:
        """Sensor outputs before noise and quantisation, for inputs ``{axis: U}`` in V (a missing axis: 0 V).

        A path with a hysteresis delay sees, before the first sample, ``u_0`` (a recording that starts at
        rest, contract section 4), or the voltage ``rest_voltage_v[axis]`` when given (a closed loop at rest
        before ``k = 0``, :func:`piezo_ident.simulate.loop.rest_voltage`).
        """
        n = None
        clipped = {}
        unknown = sorted(set(u) - set(self.axes))
        if unknown:
            raise InputError(f"the plant has no axis {unknown[0]} (its axes are {', '.join(self.axes)})")
        for ax in self.axes:
            arr = np.asarray(u.get(ax, 0.0), dtype=float)
            clipped[ax] = arr
            if arr.ndim == 1:
                n = arr.size if n is None else n
                if arr.size != n:
                    raise InputError("the input sequences must have the same length")
        if n is None:
            raise InputError("give at least one input sequence")
        for ax in self.axes:
            clipped[ax] = np.clip(np.broadcast_to(clipped[ax], (n,)), *self.limits(ax))
        hysteresis_um = {}
        for i, o, path in self.path_list():
            hyst = path.hysteresis
            if rest_voltage_v is not None and i in rest_voltage_v and hyst.delay_samples:
                pad = np.full(hyst.delay_samples, float(np.clip(rest_voltage_v[i], *self.limits(i))))
                hysteresis_um[(i, o)] = hyst.output(np.concatenate([pad, clipped[i]])[:n], apply_delay=False)
            else:
                hysteresis_um[(i, o)] = hyst.output(clipped[i])
        return self.through_dynamics(hysteresis_um)

    def through_dynamics(self, hysteresis_um: dict) -> dict:
        """Sensor outputs before noise from each path's hysteresis output.

        Each path's output goes through its D(s) from rest at the hysteresis output of its initial state; the
        paths are summed per output axis.

        Parameters
        ----------
        hysteresis_um : dict
            ``{(input, output): h}``, each path's hysteresis output in µm (its input clipped to the voltage
            limits, its delay applied), all of one length.

        Returns
        -------
        dict
            ``{axis: m}`` in µm, the noiseless sensor outputs.
        """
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
        """Add sensor noise and quantisation to noiseless outputs."""
        res = {}
        for ax in self.axes:
            m = y[ax] + rng.normal(0.0, self.noise_std_um.get(ax, 0.0), size=y[ax].shape)
            if self.quantum_um > 0:
                m = np.round(m / self.quantum_um) * self.quantum_um
            res[ax] = m
        return res

    def simulate(self, u: dict, rng: np.random.Generator | None = None) -> dict:
        """Open-loop measured outputs for inputs ``{axis: U}`` (V); noiseless when ``rng`` is None."""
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
        for ax in self.axes:
            model["axes"][ax]["sensor"] = {"noise_std_um": float(self.noise_std_um.get(ax, 0.0)),
                                          "quantum_um": float(self.quantum_um),
                                          "sample_time": float(self.sample_time_s)}
            model["axes"][ax]["voltage_limits"] = [float(v) for v in self.limits(ax)]
        return model

    @classmethod
    def from_model(cls, model: dict, sample_time_s: float | None = None, axes=None) -> "Cantilever":
        """Build the plant described by a MODEL.json document (coupling paths where present).

        ``axes`` (default: every axis of the model, in its order) selects the axes to simulate; coupling
        paths from an axis not simulated are left out.
        """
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
        names = tuple(model.get("axes", {}) if axes is None else axes)
        if not names:
            raise ModelError("the model has no axes")
        for o in names:
            ax = model.get("axes", {}).get(o)
            if not ax or "hysteresis" not in ax or "dynamics" not in ax:
                raise ModelError(f"the model has no complete hysteresis and dynamics for axis {o}")
            axis_ts = axis_sample_time(ax, o)
            strays = [i for i in ax.get("coupling", {}) if i not in model.get("axes", {})]
            if strays:
                # a coupling from an input the device does not have: a typo or a missing axis, not a path to drop
                raise ModelError(f"axis {o} of the model has a coupling from {strays[0]}, which is not an axis of "
                                 f"the model (its axes are {', '.join(model.get('axes', {}))})")
            try:
                paths[(o, o)] = path(ax, axis_ts, f"axes.{o}.hysteresis")
                for i, sec in ax.get("coupling", {}).items():
                    if i in names and "hysteresis" in sec and "dynamics" in sec:
                        paths[(i, o)] = path(sec, axis_ts, f"axes.{o}.coupling.{i}.hysteresis")
            except ModelError as exc:
                raise ModelError(f"axis {o} of the model: {exc}") from None
            # the sensor section when present, else what fit-dynamics estimated from the steps
            sensor = ax.get("sensor") or ax["dynamics"]
            noise[o] = float(sensor.get("noise_std_um", 0.0))
            quantum = max(quantum, float(sensor.get("quantum_um", 0.0)))
            limits[o] = voltage_limits(ax, o)
        # one range for every axis where they agree (the common case), else each axis its own amplifier's
        same = len({tuple(v) for v in limits.values()}) == 1
        return cls(paths=paths, sample_time_s=float(ts), noise_std_um=noise, quantum_um=quantum,
                   voltage_limits_v=limits[names[0]] if same else limits, axes=names)


def _checked_limits(limits, axes: tuple) -> tuple | dict:
    """``(low, high)`` as floats, or ``{axis: (low, high)}`` for exactly ``axes``; a ModelError otherwise."""
    from piezo_ident.io.limits import voltage_pair

    def pair(v, where: str) -> tuple[float, float]:
        return voltage_pair(v, f"the plant's voltage limits{where}", ModelError)

    if not isinstance(limits, dict):
        return pair(limits, "")
    missing = [a for a in axes if a not in limits]
    extra = [a for a in limits if a not in axes]
    if missing or extra:
        raise ModelError(f"the plant's voltage limits name the axes {', '.join(map(str, limits))} but its axes are "
                         f"{', '.join(axes)}")
    return {a: pair(limits[a], f" of axis {a}") for a in axes}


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
