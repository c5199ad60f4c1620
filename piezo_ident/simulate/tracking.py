"""The user's own motions in the closed loop: steps of chosen sizes, a reference file, a raster scan.

:func:`step_size_experiments` steps each axis from rest by each size asked for (``validate --steps``);
:func:`reference_experiment` runs a reference read from a file (columns ``t``, ``r_<axis>``,
:func:`read_reference`); :func:`scan_experiment` a triangle or sine on one axis, the others held
(``validate --scan``).  :func:`tracking_metrics` measures a run: the tracking error ``y - r`` (the
true deflection, RMS and largest), relative to the axis's range (:func:`span_um`, from the lower to
the upper voltage limit on the loading curves), and for a periodic reference the amplitude ratio and
the phase lag of the fundamental (least squares over whole periods, the first period left out as
the start-up).  :func:`without_compensator` is the same loop with each hysteresis compensator replaced
by a straight line of the same range (what tracking loses without the compensation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from piezo_ident.errors import InputError
from piezo_ident.io.modelfile import operating_voltage
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.experiments import Experiment, plant_axes, rest_um, step_experiment
from piezo_ident.simulate.loop import simulate_closed_loop

SCANS = ("triangle", "sine")
#: periods of a scan: the first is the start-up, the others are measured
SCAN_PERIODS = 4
#: at most this many samples in a run of the user's (memory and time of one kernel call)
MAX_RUN_SAMPLES = 2_000_000


@dataclass(frozen=True)
class TrackingMetrics:
    """How one axis followed a reference over a run (lengths in µm, phase in degrees, lag positive).

    ``frequency_hz``, ``amplitude_ratio`` and ``phase_lag_deg`` are None for a reference that is not
    periodic; ``coupling_um`` is the largest ``|y - r|`` of every other axis held at one reference.
    """

    experiment: str
    axis: str
    range_um: float
    rms_error_um: float
    max_error_um: float
    frequency_hz: float | None = None
    amplitude_ratio: float | None = None
    phase_lag_deg: float | None = None
    coupling_um: dict = field(default_factory=dict)

    @property
    def rms_error_of_range(self) -> float:
        return self.rms_error_um / self.range_um

    @property
    def max_error_of_range(self) -> float:
        return self.max_error_um / self.range_um

    def to_dict(self) -> dict:
        return {"experiment": self.experiment, "axis": self.axis, "range_um": self.range_um,
                "rms_error_um": self.rms_error_um, "max_error_um": self.max_error_um,
                "rms_error_of_range": self.rms_error_of_range, "max_error_of_range": self.max_error_of_range,
                "frequency_hz": self.frequency_hz, "amplitude_ratio": self.amplitude_ratio,
                "phase_lag_deg": self.phase_lag_deg, "coupling_um": dict(self.coupling_um)}


def span_um(plant, axis: str) -> float:
    """The range of an axis: its static deflection at the upper voltage limit minus that at the lower, µm.

    Each on the loading curve from the operating voltage (the direct path's hysteresis).
    """
    lo, hi = plant.limits(axis)
    u_op = operating_voltage((lo, hi))
    h = plant.direct(axis).hysteresis
    up = h.output(np.linspace(u_op, hi, 401), apply_delay=False)[-1]
    down = h.output(np.linspace(u_op, lo, 401), apply_delay=False)[-1]
    return float(abs(up - down))


def scan_wave(kind: str, frequency_hz: float, amplitude_um: float, sample_time_s: float,
              periods: int = SCAN_PERIODS) -> np.ndarray:
    """A triangle or sine about 0 (µm), starting at 0 and rising, ``periods`` whole periods.

    Raises
    ------
    InputError
        An unknown kind, a frequency that is not positive or at or above the Nyquist frequency, an
        amplitude that is not positive and finite.
    """
    if kind not in SCANS:
        raise InputError(f"the scan must be one of {', '.join(SCANS)}, not {kind!r}")
    if not (math.isfinite(frequency_hz) and frequency_hz > 0):
        raise InputError(f"the scan frequency must be a positive number of Hz, not {frequency_hz!r}")
    if frequency_hz >= 0.5 / sample_time_s:
        raise InputError(f"a scan at {frequency_hz:g} Hz is at or above the Nyquist frequency "
                         f"{0.5 / sample_time_s:g} Hz of the controller")
    if not (math.isfinite(amplitude_um) and amplitude_um > 0):
        raise InputError(f"the scan amplitude must be a positive number of µm, not {amplitude_um!r}")
    n = int(round(periods / (frequency_hz * sample_time_s)))
    if n > MAX_RUN_SAMPLES:
        raise InputError(f"a scan of {periods} periods at {frequency_hz:g} Hz is {n} samples, more than the "
                         f"{MAX_RUN_SAMPLES} simulated; ask for a higher frequency")
    phase = (np.arange(n) * sample_time_s * frequency_hz) % 1.0
    if kind == "sine":
        return amplitude_um * np.sin(2 * np.pi * phase)
    return amplitude_um * np.where(phase < 0.25, 4 * phase, np.where(phase < 0.75, 2 - 4 * phase, 4 * phase - 4))


def _fundamental(x: np.ndarray, t: np.ndarray, f: float) -> complex:
    """Complex amplitude of ``x`` at ``f`` by least squares on ``[cos, sin, 1]``."""
    w = 2 * np.pi * f * t
    a = np.column_stack([np.cos(w), np.sin(w), np.ones_like(w)])
    c, *_ = np.linalg.lstsq(a, x, rcond=None)
    return complex(c[0], -c[1])


def tracking_metrics(exp: Experiment, axis: str, range_um: float, *, start: int = 0,
                     frequency_hz: float | None = None) -> TrackingMetrics:
    """The tracking of ``axis`` in a run, from sample ``start`` on (see the module docstring)."""
    res = exp.result
    if not 0 <= start < res.n_samples - 1:
        raise InputError("the run is too short to measure its tracking")
    sl = slice(start, None)
    err = res.y_true[axis][sl] - res.r[axis][sl]
    ratio = lag = None
    if frequency_hz is not None:
        t = res.t[sl]
        r1, y1 = _fundamental(res.r[axis][sl], t, frequency_hz), _fundamental(res.y_true[axis][sl], t, frequency_hz)
        if abs(r1) > 0:
            ratio = abs(y1) / abs(r1)
            lag = float(np.degrees(np.angle(r1 / y1))) if abs(y1) > 0 else None
    coupling = {}
    for o in res.r:
        if o != axis and np.all(res.r[o] == res.r[o][0]) and np.all(res.d[o] == 0.0):
            coupling[o] = float(np.max(np.abs(res.y_true[o][sl] - res.r[o][sl])))
    return TrackingMetrics(experiment=exp.name, axis=axis, range_um=float(range_um),
                           rms_error_um=float(np.sqrt(np.mean(err ** 2))), max_error_um=float(np.max(np.abs(err))),
                           frequency_hz=frequency_hz, amplitude_ratio=ratio, phase_lag_deg=lag, coupling_um=coupling)


def warn_if_slew_limited(controller, r: dict, what: str) -> None:
    """A warning for each axis whose reference ``r[axis]`` (µm per sample) moves faster than the controller's
    ``reference_slew`` lets the loop follow: the loop then tracks a slew-limited copy of it."""
    import warnings

    from piezo_ident.errors import PiezoIdentWarning

    ts = float(controller.sample_time_s)
    for axis, values in r.items():
        ax = controller.axes.get(axis)
        rho = None if ax is None else getattr(ax, "reference_slew_um_per_s", None)
        values = np.asarray(values, dtype=float)
        if rho is None or values.size < 2:
            continue
        fastest = float(np.max(np.abs(np.diff(values)))) / ts
        if fastest > rho * (1.0 + 1e-9):
            warnings.warn(f"axis {axis}: {what} moves at up to {fastest / 1e3:.3g} µm/ms, faster than the controller's "
                          f"reference_slew of {rho / 1e3:.3g} µm/ms: the loop follows a slew-limited copy of it (a "
                          f"controller from synth-imc --spec-filters has no limit)", PiezoIdentWarning, stacklevel=3)


def scan_experiment(controller, plant, axis: str, kind: str, frequency_hz: float, amplitude_um: float, *,
                    periods: int = SCAN_PERIODS, rng: np.random.Generator | None = None,
                    prefilter: bool = False) -> Experiment:
    """A triangle or sine of ``amplitude_um`` about the rest deflection on ``axis``, the others held at rest.

    With ``prefilter`` the loop is given the scan prefiltered by the inverse of its nominal reference
    response over the run (:func:`piezo_ident.control.prefilter.periodic_prefilter`); the result's ``r``
    is still the scan to be tracked (what the error is measured against), the loop's input is ``r'``.
    """
    ts = float(plant.sample_time_s)
    wave = scan_wave(kind, frequency_hz, amplitude_um, ts, periods)
    given = wave
    if prefilter:
        from piezo_ident.control.prefilter import periodic_prefilter

        given = periodic_prefilter(controller, axis, wave, wave.size)   # the run is whole periods of the scan
    rest = rest_um(plant)
    r = {ax: np.full(wave.size, rest[ax]) for ax in rest}
    r[axis] = r[axis] + given
    warn_if_slew_limited(controller, {axis: given}, f"the {kind} scan at {frequency_hz:g} Hz"
                         + (", prefiltered," if prefilter else ""))
    res = simulate_closed_loop(controller, plant, r, rng=rng)
    if prefilter:
        res = replace(res, r={**res.r, axis: rest[axis] + wave})
    how = ", prefiltered" if prefilter else ""
    title = f"{kind} on {axis}, {frequency_hz:g} Hz, ±{amplitude_um:.3g} µm{how}"
    return Experiment(name=f"scan_{axis}", title=title, result=res, events=())


def scan_metrics(exp: Experiment, plant, axis: str, frequency_hz: float, periods: int = SCAN_PERIODS
                 ) -> TrackingMetrics:
    """:func:`tracking_metrics` of a scan over its periods after the first."""
    start = int(round(1.0 / (frequency_hz * plant.sample_time_s)))
    return tracking_metrics(exp, axis, span_um(plant, axis), start=start, frequency_hz=frequency_hz)


def step_size_experiments(controller, plant, sizes_um: dict, *, settling_time_s: float,
                          rng: np.random.Generator | None = None) -> dict:
    """One step from rest per ``{axis: [size µm, ...]}``: ``{'steps_<axis>_<size>um': Experiment}``."""
    seg = max(5.0 * settling_time_s, 0.1)
    pre = 0.1 * seg
    axes = plant_axes(plant)
    out = {}
    for ax, sizes in sizes_um.items():
        if ax not in axes:
            raise InputError(f"--steps names axis {ax}, which the controller does not have "
                             f"(its axes: {', '.join(axes)})")
        for size in sizes:
            if not (math.isfinite(size) and size != 0.0):
                raise InputError(f"a step must be a non-zero number of µm, not {size!r}")
            e = step_experiment(controller, plant, ax, float(size), duration_s=pre + seg, step_time_s=pre, rng=rng)
            name = f"steps_{ax}_{size:g}um"
            out[name] = replace(e, name=name)
    return out


def read_reference(path, axes, sample_time_s: float) -> dict:
    """The reference of a file: ``{axis: r_k}`` (µm from rest) on the controller's samples.

    Columns ``t`` (s) and ``r_<axis>`` for one or more of ``axes`` (µm, or a unit in the header as for
    recordings); resampled linearly onto the controller's sample time when the file has another.

    Raises
    ------
    InputError
        Unreadable file, no ``r_<axis>`` column, a column for an axis the controller lacks.
    """
    from piezo_ident.io.readers import read_table
    from piezo_ident.io.recording import read_recording
    from piezo_ident.io.units import split_unit

    names = read_table(path, str(path), what="Reference").names
    cols = {}
    for name in names:
        base = split_unit(name)[0].strip()
        if base.startswith("r_"):
            cols[base[2:]] = name
    if not cols:
        raise InputError(f"Reference {path}: no column r_<axis> (columns: {', '.join(names)}); "
                         f"name them r_{', r_'.join(axes)}")
    unknown = sorted(set(cols) - set(axes))
    if unknown:
        raise InputError(f"Reference {path}: column r_{unknown[0]} names an axis the controller does not have "
                         f"(its axes: {', '.join(axes)})")
    rec = read_recording(path, output_columns=list(cols.values()), columns=list(cols.values()))
    t = rec.time_s
    n = int(math.floor((t[-1] - t[0]) / sample_time_s + 1e-9)) + 1
    if n > MAX_RUN_SAMPLES:
        raise InputError(f"Reference {path}: {n} samples at {sample_time_s:g} s, more than the {MAX_RUN_SAMPLES} "
                         f"simulated")
    tk = t[0] + np.arange(n) * sample_time_s
    return {ax: np.interp(tk, t, rec[name]) for ax, name in cols.items()}


def reference_experiment(controller, plant, reference: dict, *, name: str = "reference",
                         rng: np.random.Generator | None = None) -> Experiment:
    """The loop on ``{axis: r_k}`` (µm from rest; axes left out held at rest)."""
    rest = rest_um(plant)
    n = {np.asarray(v).size for v in reference.values()}
    if len(n) != 1:
        raise InputError("the reference columns must have the same length")
    n = n.pop()
    r = {ax: rest[ax] + (np.asarray(reference[ax], dtype=float) if ax in reference else np.zeros(n)) for ax in rest}
    warn_if_slew_limited(controller, {ax: r[ax] for ax in reference}, "the reference")
    res = simulate_closed_loop(controller, plant, r, rng=rng)
    return Experiment(name=name, title=f"reference on {', '.join(reference)}", result=res, events=())


def dominant_frequency(r: np.ndarray, sample_time_s: float) -> float | None:
    """The fundamental of a periodic reference: the frequency of its largest spectral line, when the reference
    holds at least two periods of it and that line carries most of its power (else None)."""
    x = np.asarray(r, dtype=float) - np.mean(r)
    if x.size < 8 or not np.any(x):
        return None
    spec = np.abs(np.fft.rfft(x)) ** 2
    k = int(np.argmax(spec[1:])) + 1
    if k < 2 or spec[k] < 0.5 * np.sum(spec[1:]):
        return None
    return k / (x.size * sample_time_s)


def without_compensator(controller, plant):
    """The same controller with each compensator a straight line: ``U = v · (span in V) / (span in µm)``.

    What tracking loses without the hysteresis compensation (the IMC and the limits as they are).
    """
    axes = {}
    for ax, c in controller.axes.items():
        lo, hi = plant.limits(ax)
        u_op = operating_voltage((lo, hi))
        gain_um_per_v = span_um(plant, ax) / (hi - lo)
        line = PIModel(radii=[0.0], weights=[1.0 / gain_um_per_v], offset=u_op)
        changes = {"compensator": line}
        if c.forward is not None:
            changes["forward"] = PIModel(radii=[0.0], weights=[gain_um_per_v], offset=-u_op * gain_um_per_v)
        axes[ax] = replace(c, **changes)
    return replace(controller, axes=axes)


def prefiltered_scans(controller, plant, kind: str, frequency_hz: float, amplitude_um: float | None = None,
                      axes=None) -> dict:
    """One period of a scan per axis, prefiltered for the loop: what a scan generator plays as ``r_k``.

    Per axis of ``axes`` (default every axis of the controller): the scan of ``kind`` about rest (amplitude
    ``amplitude_um``, default 40 % of the axis's range: a scan over 80 %), one period rounded to whole
    samples, and the reference whose nominal closed-loop response is that scan
    (:func:`piezo_ident.control.prefilter.periodic_prefilter`; repeat it period after period).

    Returns
    -------
    dict
        ``{axis: {"t": (n,), "scan": (n,), "reference": (n,), "frequency_hz": the period's frequency}}``, µm
        from rest and s.
    """
    from piezo_ident.control.prefilter import periodic_prefilter

    ts = float(controller.sample_time_s)
    out = {}
    for ax in (axes or list(controller.axes)):
        if ax not in controller.axes:
            raise InputError(f"the scan names axis {ax}, which the controller does not have "
                             f"(its axes: {', '.join(controller.axes)})")
        amp = float(amplitude_um) if amplitude_um else 0.4 * span_um(plant, ax)
        wave = scan_wave(kind, frequency_hz, amp, ts, periods=1)
        ref = periodic_prefilter(controller, ax, wave, wave.size)
        out[ax] = {"t": np.arange(wave.size) * ts, "scan": wave, "reference": ref,
                   "frequency_hz": 1.0 / (wave.size * ts)}
    return out


def scan_file_text(axis: str, scan: dict) -> str:
    """A :func:`prefiltered_scans` entry as CSV: ``t`` (s), ``r_<axis>`` (µm from rest, to play), ``scan_<axis>``."""
    rows = [f"t,r_{axis},scan_{axis}"]
    rows += [f"{t:.9g},{r:.9g},{s:.9g}" for t, r, s in zip(scan["t"], scan["reference"], scan["scan"])]
    return "\n".join(rows) + "\n"
