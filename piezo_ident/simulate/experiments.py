"""The paper's closed-loop experiments (section IV-D, fig. 9 and 10) on a simulated plant.

- ``step_<axis>`` for every axis: a step on that axis's reference, the others held (fig. 9: on the
  paper's device ``y_r = 23 µm`` and ``z_r = 11 µm``, the direct and the coupled axes);
- ``series``: a series of simultaneous steps on every axis (fig. 10);
- ``disturbance``: every axis held at a reference, then a step output
  disturbance on each axis in turn (the rejection the IMC structure promises, eq. 9).

The axes are the plant's (any number, the user's names); the paper's y and z keep its sizes and levels.

Each experiment is one call of the compiled loop (:func:`piezo_ident.simulate.loop.simulate_closed_loop`)
and lists the steps it applied, so that :mod:`piezo_ident.simulate.metrics` can measure them.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import InputError, PiezoIdentWarning
from piezo_ident.control.imc import MAX_HORIZON_SAMPLES
from piezo_ident.simulate.loop import ClosedLoopResult, simulate_closed_loop
from piezo_ident.simulate.metrics import StepEvent
from piezo_ident.io.modelfile import operating_voltage

#: paper section IV-D
PAPER_STEP_UM = {"y": 23.0, "z": 11.0}
#: the default step of an axis the paper does not name, as a fraction of what it reaches from rest
DEFAULT_STEP_FRACTION = 0.5
#: levels of the series, as fractions of each axis's step amplitude (steps of 25 to 100 %)
SERIES_LEVELS = {"y": (0.5, 1.0, 0.25, 0.75, 0.0), "z": (1.0, 0.5, 0.0, 0.75, 0.25)}
#: the levels of the other axes: this pattern, turned by one segment per axis
SERIES_PATTERN = (0.5, 1.0, 0.25, 0.75, 0.0)
#: disturbance experiment: hold level and disturbance size, as fractions of the step amplitude
DISTURBANCE_HOLD = 0.5
DISTURBANCE_SIZE = 0.1


def plant_axes(plant) -> tuple[str, ...]:
    """The axes of a plant, in its order."""
    return tuple(plant.axes)


def series_levels(axes) -> dict:
    """The series' levels of every axis (fractions of its step): the paper's for y and z, else turned."""
    out = {}
    for k, ax in enumerate(axes):
        n = len(SERIES_PATTERN)
        out[ax] = SERIES_LEVELS.get(ax, tuple(SERIES_PATTERN[(j + k) % n] for j in range(n)))
    return out


@dataclass(frozen=True)
class Experiment:
    """One simulated experiment: the closed-loop run and the steps applied in it."""

    name: str
    title: str
    result: ClosedLoopResult
    events: tuple[StepEvent, ...]


def _n(duration_s: float, ts: float, what: str = "time") -> int:
    if not np.isfinite(duration_s):
        raise InputError(f"the {what} must be a finite number of seconds, not {duration_s!r}")
    return int(round(duration_s / ts))


def _check_duration(duration_s: float, ts: float, what: str) -> int:
    """``duration_s`` in samples: at least 20, and no longer than the horizon a design is checked on."""
    n = _n(duration_s, ts, what)
    if n < 20:
        raise InputError(f"the {what} must last at least 20 samples ({20 * ts:g} s), not {duration_s!r} s")
    if n > MAX_HORIZON_SAMPLES:
        raise InputError(f"the {what} of {duration_s:g} s is {n} samples of {ts:g} s, too long to simulate (at most "
                         f"{MAX_HORIZON_SAMPLES} samples, {MAX_HORIZON_SAMPLES * ts:g} s); ask for a shorter "
                         f"settling time or segment")
    return n


def rest_um(plant) -> dict:
    """The static deflection of each axis with both inputs at the operating voltage, µm.

    The operating voltage is 0 V on a bipolar amplifier (:func:`piezo_ident.io.modelfile.operating_voltage`);
    the deflection there includes the sensor offset of a real device.  Every experiment starts
    there and steps relative to it: a sensor that reads −100 µm at rest must not be asked to go
    to 0 µm first.
    """
    out = {ax: 0.0 for ax in plant_axes(plant)}
    for i, o, path in plant.path_list():
        u_op = operating_voltage(plant.limits(i))
        out[o] += float(path.hysteresis.output(np.array([u_op]), apply_delay=False)[0])
    return out


def reachable_um(plant, axis: str) -> float:
    """The static displacement of an axis's direct path from the operating voltage to the upper limit, µm.

    On the initial loading curve; negative for a falling characteristic.
    """
    path = plant.direct(axis)
    limits = plant.limits(axis)
    u = np.linspace(operating_voltage(limits), float(limits[1]), 401)
    h = path.hysteresis.output(u, apply_delay=False)
    return float(h[-1] - h[0])


def step_amplitudes(plant, step_um: dict | None = None, *, max_fraction: float = 0.8) -> dict:
    """The paper's step sizes (23 µm on y, 11 µm on z), capped at ``max_fraction`` of what each axis reaches.

    On a device with other axes than the paper's y and z (and for an axis ``step_um`` leaves out) each
    axis steps by :data:`DEFAULT_STEP_FRACTION` of what it reaches.
    A plant smaller than the paper's device cannot follow a 23 µm step; the
    step is then reduced (with a :class:`PiezoIdentWarning`) instead of
    measuring the voltage limit.
    """
    paper = set(plant_axes(plant)) == set(PAPER_STEP_UM)
    step_um = dict((PAPER_STEP_UM if paper else {}) if step_um is None else step_um)
    out = {}
    for ax in plant_axes(plant):
        reach = reachable_um(plant, ax)
        amp = float(step_um[ax]) if ax in step_um else DEFAULT_STEP_FRACTION * abs(reach)
        cap = max_fraction * abs(reach)
        if not cap > 0:
            raise InputError(f"axis {ax} of the plant does not move between its operating voltage and its upper limit "
                             f"{plant.limits(ax)[1]:g} V")
        if abs(amp) > cap:
            warnings.warn(f"a {abs(amp):g} µm step on {ax} is beyond {max_fraction:.0%} of the {abs(reach):.3g} µm "
                          f"the plant moves from its operating voltage to {plant.limits(ax)[1]:g} V; using {cap:.3g} µm",
                          PiezoIdentWarning, stacklevel=2)
            amp = math.copysign(cap, amp)
        # a falling characteristic moves the other way at the upper limit: so do the steps
        out[ax] = amp if reach > 0 else -amp
    return out


def step_experiment(controller, plant, axis: str, step_um: float, *, duration_s: float, step_time_s: float,
                    rng: np.random.Generator | None = None) -> Experiment:
    """A reference step on one axis, the others held at rest (paper fig. 9).

    Parameters
    ----------
    controller : Controller
    plant : Cantilever
    axis : str
    step_um : float
        Step size in µm.
    duration_s, step_time_s : float
        Length of the run and time of the step, in s.
    rng : numpy.random.Generator, optional
        Sensor noise (ideal sensor when omitted).

    Returns
    -------
    Experiment
    """
    ts = float(plant.sample_time_s)
    n = _check_duration(duration_s, ts, "step experiment")
    k0 = _n(step_time_s, ts, "step time")
    if not 0 < k0 < n - 20:
        raise InputError(f"the step time {step_time_s:g} s must leave samples before and at least 20 after it")
    rest = rest_um(plant)
    r = {ax: np.full(n, rest[ax]) for ax in rest}
    r[axis][k0:] += step_um
    res = simulate_closed_loop(controller, plant, r, rng=rng)
    held = "".join(f", {o}_r = 0" for o in rest if o != axis)
    return Experiment(name=f"step_{axis}", title=f"{axis}_r = {step_um:.3g} µm step{held}",
                      result=res, events=(StepEvent(axis, "reference", k0, n, float(step_um)),))


def series_experiment(controller, plant, levels_um: dict, *, segment_s: float, start_s: float,
                      rng: np.random.Generator | None = None) -> Experiment:
    """A series of steps on every axis at the same instants (paper fig. 10).

    Parameters
    ----------
    levels_um : dict
        ``{axis: [...]}`` reference levels in µm, one per segment, same count per axis, every axis;
        relative to the rest deflection (:func:`rest_um`), where the run starts; the first level
        is applied at ``start_s``.
    segment_s : float
        Duration of each level in s.
    """
    ts = float(plant.sample_time_s)
    axes = plant_axes(plant)
    counts = {len(levels_um[ax]) for ax in axes}
    if len(counts) != 1 or 0 in counts:
        raise InputError("the series needs the same, non-zero number of levels on every axis")
    n_seg = _check_duration(segment_s, ts, "series segment")
    k0 = max(1, _n(start_s, ts, "start time"))
    n_levels = counts.pop()
    n = k0 + n_levels * n_seg
    rest = rest_um(plant)
    r = {ax: np.full(n, rest[ax]) for ax in axes}
    events = []
    for ax in axes:
        prev = 0.0
        for i, level in enumerate(levels_um[ax]):
            a, b = k0 + i * n_seg, k0 + (i + 1) * n_seg
            r[ax][a:b] = rest[ax] + level
            if level != prev:
                events.append(StepEvent(ax, "reference", a, b, float(level - prev)))
            prev = level
    res = simulate_closed_loop(controller, plant, r, rng=rng)
    events.sort(key=lambda e: (e.start, e.axis))
    title = "series of steps on both axes" if len(axes) == 2 else f"series of steps on {', '.join(axes)}"
    return Experiment(name="series", title=title, result=res, events=tuple(events))


def disturbance_experiment(controller, plant, hold_um: dict, disturbance_um: dict, *, segment_s: float,
                           start_s: float, rng: np.random.Generator | None = None) -> Experiment:
    """Every axis held at ``hold_um``; a step output disturbance on each axis in turn (the plant's order).

    Layout: rest until ``start_s``, the references step to ``hold_um`` and settle for
    ``segment_s``; then ``disturbance_um[a]`` is added to the first axis's output for the
    rest of the run, ``segment_s`` later that of the next axis, and so on.
    """
    ts = float(plant.sample_time_s)
    axes = plant_axes(plant)
    n_seg = _check_duration(segment_s, ts, "disturbance segment")
    k0 = max(1, _n(start_s, ts, "start time"))
    n = k0 + (len(axes) + 1) * n_seg
    rest = rest_um(plant)
    r = {ax: np.full(n, rest[ax]) for ax in axes}
    d = {ax: np.zeros(n) for ax in axes}
    events = []
    for i, ax in enumerate(axes):
        r[ax][k0:] += hold_um[ax]
        k = k0 + (i + 1) * n_seg
        d[ax][k:] = disturbance_um[ax]
        events.append(StepEvent(ax, "disturbance", k, n, float(disturbance_um[ax])))
    res = simulate_closed_loop(controller, plant, r, disturbance=d, rng=rng)
    return Experiment(name="disturbance", title=f"step output disturbance on {', then on '.join(axes)}", result=res,
                      events=tuple(events))


def paper_experiments(controller, plant, *, settling_time_s: float, rng: np.random.Generator | None = None,
                      step_um: dict | None = None, segment_s: float | None = None) -> dict[str, Experiment]:
    """The four experiments of paper section IV-D, sized for a settling-time spec.

    Parameters
    ----------
    controller : Controller
    plant : Cantilever
        Its sample time must equal the controller's.
    settling_time_s : float
        The spec; each step is followed for ``segment_s`` (default ``max(5 spec, 0.1 s)``).
    rng : numpy.random.Generator, optional
        Sensor noise for every run (ideal sensor when omitted).
    step_um : dict, optional
        Step sizes per axis (default the paper's 23 and 11 µm), capped by :func:`step_amplitudes`.
    segment_s : float, optional

    Returns
    -------
    dict
        ``step_<axis>`` for every axis, ``series``, ``disturbance`` -> :class:`Experiment`.

    References
    ----------
    Paper section IV-D, fig. 9 and 10.
    """
    if not (np.isfinite(settling_time_s) and settling_time_s > 0):
        raise InputError(f"the settling time must be positive, not {settling_time_s!r}")
    seg = max(5.0 * settling_time_s, 0.1) if segment_s is None else float(segment_s)
    pre = 0.1 * seg
    amp = step_amplitudes(plant, step_um)
    axes = plant_axes(plant)
    exps = {}
    for ax in axes:
        exps[f"step_{ax}"] = step_experiment(controller, plant, ax, amp[ax], duration_s=pre + seg,
                                             step_time_s=pre, rng=rng)
    levels = {ax: [f * amp[ax] for f in lv] for ax, lv in series_levels(axes).items()}
    exps["series"] = series_experiment(controller, plant, levels, segment_s=seg, start_s=pre, rng=rng)
    exps["disturbance"] = disturbance_experiment(
        controller, plant, {ax: DISTURBANCE_HOLD * amp[ax] for ax in axes},
        {ax: DISTURBANCE_SIZE * amp[ax] for ax in axes}, segment_s=seg, start_s=pre, rng=rng)
    return exps
