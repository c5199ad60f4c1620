"""The experiment plan: what to record on the rig so that every fit is well determined (docs/file-formats.md, the experiment plan).

:func:`design_plan` returns a :class:`~piezo_ident.io.plan.Plan` of, per input axis ``a`` of the device (any
number of axes, named by the user; every other input resting at its operating voltage in every file, so each
file shows the direct path ``a -> a`` and every cross path ``a -> o``):

``hysteresis_<a>``
    A slow, smooth sweep between turning points (raised-cosine moves, zero speed at every reversal, a
    full-range sweep in ``SWEEP_FULL_RANGE_S``): the first loading curve and the major loop, then
    first-order reversal curves from the top (down to 50, 0, -50 % of the range) and from the bottom
    (up to -50, 0, 50 %), then a decaying alternation back to rest.  The reversals at many levels on
    both branches determine the PI radii (where each operator starts to move) and their weights, and the
    major loop the full range the compensator must cover.  Fits the hysteresis of both paths.
``hysteresis_<a>_check``
    Another slow sweep, with different reversal levels and minor loops away from the centre; held out
    (validates the hysteresis of both paths, never fitted).  It starts with a full swing, which wipes the
    operators' memory, so the comparison does not depend on the state the device was in.
``steps_<a>``
    A step train: a rest baseline, then eleven steps between levels at 30 to 90 % of each side's range, in
    both directions, of six sizes from 25 to 90 % of the whole range (none smaller: a cross path of 2 % of
    the range must still stand 5 noise deviations out of the noise, or the step fit refuses the file), each
    held ``STEP_HOLD_S``; genuine one-sample steps (their high-frequency content determines the fast poles),
    ending at rest.  Fits D(s) and K of both paths; the fast pole's standard deviation is a third of what
    the paper's single 10 V step gives.
``broadband_<a>``
    A periodic multisine (flat amplitudes, phases clipped for a low crest factor) of modest amplitude
    (10 % of each side's range) around the operating
    voltage, lines from ``1 / BROADBAND_PERIOD_S`` to 40 % of the sample rate (80 % of Nyquist), faded in
    and out over one period each (raised cosine) so that it starts and ends at rest.  For a broadband or
    frequency-response fit of the small-signal dynamics (fast and lightly damped modes); the step train
    carries the dynamics fit on its own.

Every file starts and ends at rest at the operating voltage and stays within the voltage limits; the
hysteresis sweeps cover the whole range (each side of the operating voltage scaled to its own limit).
``duration`` scales the sweeps' duration, the number of step blocks and of multisine periods: ``'short'``
(x0.5, 70 s of rig time for two axes), ``'default'`` (x1, 135 s), ``'long'`` (x2, 265 s); the rig time is the
same per axis whatever their number (67 s per axis by default, within 90 s).  The step hold time is a
property of the device (its slowest pole), not of the duration option.

What the options cost, measured on the embedded device (sensor noise 20 nm) with seeds 0 and 1
(``tests/test_plan_identification.py`` holds the checks)::

    option   rig time  fast pole std (y, z)   slow pole std   static map RMS / max (% of range)   20 ms spec
    short      70 s      1.08 %, 1.87 %          0.02 %           0.003-0.004 / 0.016-0.023            met
    default   135 s      0.89 %, 1.56 %          0.016 %          0.001-0.005 / 0.005-0.025            met
    long      265 s      0.62 %, 1.07 %          0.011 %          0.002-0.004 / 0.015-0.020            met

The poles' deviations fall as one over the root of the number of steps; the static map is at the limit of
the 15-operator model already with the short plan (the held-out error against the recording is the sensor
noise with every option).  The paper's single 10 V step gives deviations three times the default plan's.
"""

from __future__ import annotations

import math

import numpy as np

from piezo_ident.errors import InputError
from piezo_ident.io.modelfile import operating_voltage
from piezo_ident.io.axes import parse_axes
from piezo_ident.io.plan import AXES, INPUT_RESOLUTION_V, Plan, PlanExperiment, inputs_checksum, quantize_inputs

__all__ = ["design_plan", "Plan", "PlanExperiment", "DURATIONS"]

DURATIONS = {"short": 0.5, "default": 1.0, "long": 2.0}
MIN_SCALE, MAX_SCALE = 0.25, 4.0
#: sample times the plan can use: below 1 µs no rig samples, above 10 ms a step is only a few samples of a
#: piezo's dynamics (and the files of a 1 µs plan already hold 1e8 rows)
MIN_SAMPLE_TIME_S, MAX_SAMPLE_TIME_S = 1e-6, 1e-2
#: rest at the operating voltage at the start and the end of every file
REST_S = 0.2
#: a sweep over the whole voltage range takes this long at scale 1 (mean speed range / 3 s; the paper's
#: 0.1 Hz, 10 V sine sweeps the range in 5 s): slow against any piezo's dynamics, which the hysteresis
#: fit accounts for anyway
SWEEP_FULL_RANGE_S = 3.0
#: no move, however small, is faster than this
MIN_MOVE_S = 0.1
#: turning points of the fitted sweep, as fractions of the range on each side of the operating voltage
HYSTERESIS_TURNS = (1.0, -1.0, 1.0,                 # first loading curve, major loop
                    0.5, 1.0, 0.0, 1.0, -0.5, 1.0,  # reversal curves from the top
                    -1.0, -0.5, -1.0, 0.0, -1.0, 0.5, -1.0,   # ... and from the bottom
                    1.0, -0.6, 0.4, -0.2, 0.1, 0.0)            # decaying back to rest
#: turning points of the held-out sweep: a full swing (memory wiped), then other levels and off-centre minor loops
CHECK_TURNS = (1.0, -1.0, 0.6, -0.2, 0.3, -0.7, 0.8, 0.1, 0.5, -0.9, -0.4, -0.6, 0.7, -0.4, 0.2, -0.1, 0.0)
#: step levels (fractions of the range on each side), in blocks that each end at rest
STEP_BLOCKS = ((0.9, -0.9, 0.0), (0.5, -0.5, 0.0), (-0.7, 0.3, -0.3, 0.7, 0.0))
#: each step level is held this long: many time constants of a piezo's slowest pole (1/172 rad/s = 6 ms for
#: the paper's; the fit warns when a step has not settled)
STEP_HOLD_S = 0.3
STEP_BASELINE_S = 0.2
BROADBAND_AMPLITUDE = 0.1
BROADBAND_PERIOD_S = 0.4
BROADBAND_PERIODS = 6
#: highest multisine line as a fraction of the sample rate (Nyquist is 0.5)
BROADBAND_MAX_FRACTION = 0.4
#: lines: every harmonic up to this one, then about this ratio apart (log spacing)
BROADBAND_DENSE_HARMONICS = 10
BROADBAND_LINE_RATIO = 1.05
#: the multisine's phases are random, from this fixed seed, so that a plan is the same every time
BROADBAND_SEED = 20110
#: clipping iterations that lower the multisine's crest factor
BROADBAND_CREST_ITERATIONS = 60


def _scale(duration) -> tuple[str, float]:
    if isinstance(duration, str):
        key = duration.strip().lower()
        if key in DURATIONS:
            return key, DURATIONS[key]
        try:
            value = float(key)
        except ValueError:
            raise InputError(f"the duration must be short, default, long or a scale factor, not {duration!r}") from None
    else:
        value = float(duration)
    if not (math.isfinite(value) and MIN_SCALE <= value <= MAX_SCALE):
        raise InputError(f"the duration scale must be between {MIN_SCALE:g} and {MAX_SCALE:g}, not {duration!r}")
    named = [k for k, v in DURATIONS.items() if v == value]
    return (named[0] if named else f"x{value:g}"), value


def _limits(voltage_limits, axes) -> dict:
    if voltage_limits is None:
        voltage_limits = (-10.0, 10.0)
    if not isinstance(voltage_limits, dict):
        voltage_limits = {ax: voltage_limits for ax in axes}
    unknown = [ax for ax in voltage_limits if ax not in axes]
    if unknown:
        raise InputError(f"voltage limits are given for the axis {unknown[0]}, which is not one of the plan's axes "
                         f"({', '.join(axes)})")
    out = {}
    for ax in axes:
        lim = voltage_limits.get(ax, (-10.0, 10.0))
        try:
            lo, hi = (float(v) for v in lim)
        except (TypeError, ValueError):
            raise InputError(f"the voltage limits of axis {ax} must be two numbers LOW HIGH in V, not {lim!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise InputError(f"the voltage limits of axis {ax} must be LOW < HIGH in V, not {lo:g} and {hi:g}")
        out[ax] = (lo, hi)
    return out


def _level(fraction: float, limits: tuple[float, float], op: float) -> float:
    """A fraction of the range on its side of the operating voltage (+1: the high limit, -1: the low)."""
    lo, hi = limits
    return op + fraction * ((hi - op) if fraction >= 0 else (op - lo))


def _moves(levels, start: float, limits, ts: float, sweep_s: float) -> tuple[np.ndarray, list]:
    """Raised-cosine moves through ``levels`` from ``start`` (zero speed at every turning point), and the
    index at which each level is reached."""
    span = limits[1] - limits[0]
    parts, reached, here, n_done = [], [], start, 0
    for target in levels:
        dur = max(MIN_MOVE_S, sweep_s * abs(target - here) / span)
        n = max(2, int(round(dur / ts)))
        x = np.arange(1, n + 1) / n
        parts.append(here + (target - here) * 0.5 * (1.0 - np.cos(np.pi * x)))
        n_done += n
        reached.append(n_done - 1)
        here = target
    return np.concatenate(parts), reached


def _rest(n: int, op: float) -> np.ndarray:
    return np.full(n, op)


def _sweep(turns, limits, op, ts, sweep_s, rest_n) -> tuple[np.ndarray, dict]:
    levels = [_level(f, limits, op) for f in turns]
    moves, reached = _moves(levels, op, limits, ts, sweep_s)
    u = np.concatenate([_rest(rest_n, op), moves, _rest(rest_n, op)])
    turn_samples = [rest_n + k for k in reached]
    # after the swing to one limit and then the other, every operator's state is known (p_i = low + r_i for
    # every radius up to half the range): samples from there on do not depend on the device's history
    wiped = turn_samples[1] + 1
    return u, {"turning_points_v": levels, "turning_point_samples": turn_samples, "full_range_sweep_s": sweep_s,
               "memory_wiped_sample": wiped, "memory_wiped_s": wiped * ts}


def _steps(blocks, limits, op, ts, rest_n, hold_s: float) -> tuple[np.ndarray, list]:
    levels = [_level(f, limits, op) for block in blocks for f in block]
    hold = int(round(hold_s / ts))
    base = max(20, int(round(STEP_BASELINE_S / ts)))
    u = np.concatenate([_rest(base, op)] + [np.full(hold, v) for v in levels] + [_rest(rest_n, op)])
    return u, levels


def _multisine_lines(ts: float, period_n: int) -> np.ndarray:
    """Harmonic numbers: every one up to ``BROADBAND_DENSE_HARMONICS``, then about log-spaced."""
    k_max = int(np.floor(BROADBAND_MAX_FRACTION * period_n))
    lines, k = [], 1
    while k <= k_max:
        lines.append(k)
        k = k + 1 if k < BROADBAND_DENSE_HARMONICS else max(k + 1, int(round(k * BROADBAND_LINE_RATIO)))
    return np.array(lines, dtype=int)


def _low_crest_multisine(lines: np.ndarray, period_n: int) -> tuple[np.ndarray, float]:
    """One period of ``sum_l cos(2 pi l k / N + phi_l)`` with phases chosen for a low crest factor.

    Random phases (fixed seed), then clipping iterations: clip the peaks, keep the phases of the clipped
    signal's spectrum at the lines, restore flat amplitudes (Van der Ouderaa et al., 1988).
    """
    rng = np.random.default_rng(BROADBAND_SEED)
    phase = rng.uniform(0.0, 2 * np.pi, lines.size)
    best, best_crest = None, np.inf
    for _ in range(BROADBAND_CREST_ITERATIONS):
        spec = np.zeros(period_n // 2 + 1, dtype=complex)
        spec[lines] = 0.5 * period_n * np.exp(1j * phase)
        x = np.fft.irfft(spec, period_n)
        peak = float(np.max(np.abs(x)))
        crest = peak / float(np.sqrt(np.mean(x ** 2)))
        if crest < best_crest:
            best, best_crest = x, crest
        phase = np.angle(np.fft.rfft(np.clip(x, -0.8 * peak, 0.8 * peak))[lines])
    return best, best_crest


def _multisine(limits, op, ts, periods: int, rest_n: int) -> tuple[np.ndarray, dict]:
    """Faded-in, steady (``periods``) and faded-out periods of a random-phase multisine, at rest around it."""
    period_n = max(8, int(round(BROADBAND_PERIOD_S / ts)))
    lines = _multisine_lines(ts, period_n)
    if lines.size < 3:
        raise InputError(f"a sample time of {ts:g} s leaves only {lines.size} multisine lines below "
                         f"{BROADBAND_MAX_FRACTION:g} of the sample rate; the plan needs a faster sample time")
    best, best_crest = _low_crest_multisine(lines, period_n)
    amp = BROADBAND_AMPLITUDE * min(limits[1] - op, op - limits[0])
    one = best / np.max(np.abs(best)) * amp
    fade = 0.5 * (1.0 - np.cos(np.pi * np.arange(period_n) / period_n))
    signal = np.concatenate([one * fade, np.tile(one, periods), one * fade[::-1]])
    u = np.concatenate([_rest(rest_n, op), op + signal, _rest(rest_n, op)])
    details = {"period_s": period_n * ts, "period_samples": period_n, "steady_periods": periods,
               "fade_periods": [1, 1], "first_steady_sample": rest_n + period_n,
               "lines_hz": [float(f) for f in lines / (period_n * ts)], "amplitude_v": float(amp),
               "crest_factor": best_crest, "band_hz": [float(lines[0] / (period_n * ts)),
                                                        float(lines[-1] / (period_n * ts))]}
    return u, details


def _sections(axis: str, kind: str, others: tuple) -> tuple[tuple, tuple]:
    part = "dynamics" if kind in ("steps", "broadband") else "hysteresis"
    sections = (f"axes.{axis}.{part}",) + tuple(f"axes.{o}.coupling.{axis}.{part}" for o in others)
    return ((), sections) if kind == "hysteresis_check" else (sections, ())


#: ``{held}``: ", U_z held" (every other input); ``{cross}`` / ``{coupling}``: " and of U_y -> z" /
#: " and of the coupling U_y -> z" (every cross path); both empty for a device of one axis
PURPOSE = {
    "hysteresis": ("slow sweep of U_{a} over its whole range (major loop and reversal curves at many levels)"
                   "{held}: fits the hysteresis of {a}{coupling}"),
    "hysteresis_check": ("another slow sweep of U_{a} (other reversal levels, off-centre minor loops){held}: "
                         "held out, validates the hysteresis of {a}{cross}"),
    "steps": ("step train on U_{a} (several sizes, both directions){held}: fits D(s) and K of {a}{coupling}, "
              "every pole"),
    "broadband": ("small multisine on U_{a} around its operating voltage ({band}){held}: the "
                  "small-signal dynamics of {a}{cross} for a broadband fit"),
}


def _purpose(kind: str, axis: str, others: tuple, band: str) -> str:
    paths = " and ".join(f"U_{axis} -> {o}" for o in others)
    held = f", {', '.join(f'U_{o}' for o in others)} held" if others else ""
    return PURPOSE[kind].format(a=axis, band=band, held=held, cross=f" and of {paths}" if others else "",
                                coupling=f" and of the coupling {paths}" if others else "")


def design_plan(*, sample_time_s: float = 2e-4, voltage_limits=None, axes=AXES, duration="default",
                step_hold_s: float | None = None, drive=None, creep: bool = False) -> Plan:
    """Design the experiments that identify the device (hysteresis, dynamics and coupling of every path).

    Parameters
    ----------
    sample_time_s : float
        Sample time of the rig in s (1 µs to 10 ms).
    voltage_limits : (float, float) or dict, optional
        Amplifier limits in V, one pair for every input or one per axis ``{'y': (lo, hi), 'z': (lo, hi)}``
        (default ±10 V).  Each input rests at :func:`~piezo_ident.io.modelfile.operating_voltage` of its
        limits (0 V on a bipolar amplifier, mid-range on a unipolar one).
    axes : str or sequence of str
        The device's axes, named by the user (``'x'``, ``('y', 'z')`` by default, ``'a1,a2,a3'``): each is
        driven in its own files, every other input held at its operating voltage there.  Every file holds
        the input of every axis and is recorded with the output of every axis.
    duration : {'short', 'default', 'long'} or float
        Scale of the sweeps' duration, of the number of step blocks and of multisine periods
        (0.5, 1, 2; any factor from 0.25 to 4).
    step_hold_s : float, optional
        How long each step level is held (default ``STEP_HOLD_S``, 0.3 s): several times the device's
        slowest time constant.
    drive : str or sequence of str, optional
        The axes to drive, a subset of ``axes`` (default: all of them); the others are held in every file.
    creep : bool
        Add the step-hold record for creep (:func:`creep_experiment`, 98 s for all axes at once: 233 s of rig
        time for two axes with the default duration).

    Returns
    -------
    Plan
        Experiments in the order to play them (per axis: steps, broadband, hysteresis, held-out check).

    Raises
    ------
    InputError
        An axis name that is not one (or given twice), limits that are not LOW < HIGH, a sample time outside 1 µs .. 10 ms, a duration
        scale outside 0.25 .. 4.

    References
    ----------
    Paper section II-B (the characterisation: sines at two amplitudes, steps, the other input at 0 V),
    eq. 2 (PI model) and eq. 6 (additive coupling: each file drives one input and shows both outputs).
    """
    try:
        ts = float(sample_time_s)
    except (TypeError, ValueError):
        raise InputError(f"the sample time must be a number of seconds, not {sample_time_s!r}") from None
    if not (math.isfinite(ts) and MIN_SAMPLE_TIME_S <= ts <= MAX_SAMPLE_TIME_S):
        raise InputError(f"the plan needs a sample time from {MIN_SAMPLE_TIME_S:g} s to {MAX_SAMPLE_TIME_S:g} s, "
                         f"not {sample_time_s!r} s")
    axes = parse_axes(axes)
    driven = axes if drive is None else parse_axes(drive, "driven axes")
    strays = [a for a in driven if a not in axes]
    if strays:
        raise InputError(f"the driven axis {strays[0]} is not one of the plan's axes ({', '.join(axes)})")
    label, scale = _scale(duration)
    limits = _limits(voltage_limits, axes)
    op = {ax: operating_voltage(limits[ax]) for ax in axes}
    hold = STEP_HOLD_S if step_hold_s is None else float(step_hold_s)
    if not (math.isfinite(hold) and hold >= 20 * ts):
        raise InputError(f"each step must be held at least 20 samples ({20 * ts:g} s), not {step_hold_s!r} s")
    rest_n = max(20, int(round(REST_S / ts)))
    sweep_s = SWEEP_FULL_RANGE_S * scale
    n_blocks = max(1, int(round(len(STEP_BLOCKS) * scale)))
    blocks = []
    for i in range(n_blocks):                 # past the three blocks they repeat mirrored, then as they were
        sign = -1.0 if (i // len(STEP_BLOCKS)) % 2 else 1.0
        blocks.append(tuple(sign * f for f in STEP_BLOCKS[i % len(STEP_BLOCKS)]))
    periods = max(2, int(round(BROADBAND_PERIODS * scale)))

    experiments = []
    for ax in driven:
        others = tuple(b for b in axes if b != ax)
        lim, o = limits[ax], op[ax]
        made = {}
        u, levels = _steps(blocks, lim, o, ts, rest_n, hold)
        made["steps"] = (u, {"levels_v": levels, "hold_s": hold, "baseline_s": STEP_BASELINE_S,
                             "step_sizes_v": list(np.abs(np.diff([o] + levels)))})
        u, det = _multisine(lim, o, ts, periods, rest_n)
        made["broadband"] = (u, det)
        made["hysteresis"] = _sweep(HYSTERESIS_TURNS, lim, o, ts, sweep_s, rest_n)
        made["hysteresis_check"] = _sweep(CHECK_TURNS, lim, o, ts, sweep_s, rest_n)
        for kind, (u, det) in made.items():
            inputs = {b: _on_grid(u, lim) if b == ax else _on_grid(np.full(u.size, op[b]), limits[b]) for b in axes}
            _check_inside(inputs, limits, kind)
            fits, validates = _sections(ax, kind, others)
            band = (f"{det['band_hz'][0]:g} to {det['band_hz'][1]:g} Hz" if kind == "broadband" else "")
            name = f"{kind}_{ax}.csv" if kind != "hysteresis_check" else f"hysteresis_{ax}_check.csv"
            experiments.append(PlanExperiment(
                file=name, kind=kind, axis=ax, purpose=_purpose(kind, ax, others, band),
                fits=fits, validates=validates, n_samples=int(u.size), duration_s=float(u.size * ts),
                inputs=inputs, inputs_sha256=inputs_checksum(*(inputs[b] for b in axes)), details=det))
    if creep:
        experiments.append(creep_experiment(limits, op, axes, ts, driven=driven))
    design = {"function": "piezo_ident.identify.plan.design_plan", "step_hold_s": hold,
              "full_range_sweep_s": sweep_s, "step_blocks": n_blocks, "broadband_periods": periods,
              "rest_s": rest_n * ts}
    holds_s = CREEP_REST_S + sum(CREEP_HOLDS_S)
    per_axis = sum(e.duration_s for e in experiments if e.kind != "creep") / len(driven)
    if creep:
        design["creep"] = True
        design["creep_trade_off"] = (
            f"step holds for creep included ({holds_s:g} s, all axes at once): creep from 0.1 s to a minute after "
            f"a step is identified (and a feedforward-only controller can hold a position), for "
            f"{holds_s / len(driven):.0f} s more rig time per axis than the {per_axis:.0f} s per axis without them")
    else:
        design["creep_trade_off"] = (
            f"no step holds for creep: {per_axis:.0f} s of rig time per axis, creep is not identified (D(s) takes "
            f"the part of it its 0.3 s holds show); piezo-ident excite --creep adds {holds_s:g} s of holds for all "
            f"axes at once, for a creep model and feedforward-only operation")
    return Plan(sample_time_s=ts, voltage_limits_v=limits, operating_voltage_v=op, axes=driven, duration=label,
                scale=scale, experiments=tuple(experiments), design=design)


def _on_grid(u: np.ndarray, limits: tuple[float, float]) -> np.ndarray:
    """``u`` on the 1 µV grid the files are printed at, and not past a limit by the rounding."""
    lo, hi = quantize_inputs(limits)
    lo, hi = (lo if lo >= limits[0] else lo + INPUT_RESOLUTION_V), (hi if hi <= limits[1] else hi - INPUT_RESOLUTION_V)
    return np.clip(quantize_inputs(u), lo, hi)


def _check_inside(inputs: dict, limits: dict, kind: str) -> None:
    # the design keeps every level inside; this guards the arithmetic (a rounding to 1 µV past a limit)
    for ax, u in inputs.items():
        lo, hi = limits[ax]
        if u.min() < lo - 1e-9 or u.max() > hi + 1e-9 or u[0] != u[-1]:
            raise AssertionError(f"the {kind} design left the limits or its rest on axis {ax}")


def write_experiment_plan(plan_dir, *, fmt: str = "csv", compress: bool = True, **design) -> tuple[Plan, list]:
    """Design a plan (:func:`design_plan` with ``design``) and write it into ``plan_dir`` (the ``excite`` command).

    ``compress``: as :func:`piezo_ident.io.plan.write_plan` (``.mat`` files only).

    Returns
    -------
    (Plan, list of Path)
        The plan (its file names with the chosen format's extension) and the files written, ``plan.json`` last.

    Raises
    ------
    InputError
        Bad design settings, an unknown format, a PLAN_DIR that is a file or not empty; nothing is written then.
    """
    from dataclasses import replace

    from piezo_ident.io.plan import FORMATS, check_plan_dir, write_plan

    if fmt not in FORMATS:
        raise InputError(f"the plan format must be one of {', '.join(FORMATS)}, not {fmt!r}")
    check_plan_dir(plan_dir)                   # before the design, not after it
    plan = design_plan(**design)
    plan = replace(plan, experiments=tuple(replace(e, file=e.file.rsplit(".", 1)[0] + f".{fmt}")
                                           for e in plan.experiments))
    return plan, write_plan(plan, plan_dir, fmt, compress=compress)


def plan_summary(plan: Plan) -> dict:
    """The short summary of a plan (for ``--json``): settings, rig time, and per file its duration and use."""
    return {"sample_time": plan.sample_time_s,
            "voltage_limits": {ax: list(v) for ax, v in plan.voltage_limits_v.items()},
            "operating_voltage": dict(plan.operating_voltage_v), "axes": list(plan.axes),
            "duration": plan.duration, "scale": plan.scale, "total_duration_s": round(plan.total_duration_s, 9),
            "experiments": [{"file": e.file, "duration_s": e.duration_s, "n_samples": e.n_samples,
                             "purpose": e.purpose, "fits": list(e.fits), "validates": list(e.validates)}
                            for e in plan.experiments]}


#: the step-hold record for creep: levels (fractions of each side's range) and how long each is held (s):
#: four steps of three sizes (30, 60, 90, 120 % of a side), both directions, 98 s; the first step's creep
#: is seen for the whole record (0.1 s to 98 s), the others' for 18 to 30 s
CREEP_LEVELS = (0.6, -0.6, 0.3, 0.0)
CREEP_HOLDS_S = (30.0, 30.0, 20.0, 18.0)
CREEP_REST_S = 2.0
#: the sensor noise the plan's creep accuracy is stated for (µm)
CREEP_DESIGN_NOISE_UM = 0.02


def creep_experiment(limits: dict, op: dict, axes, ts: float, driven=None) -> PlanExperiment:
    """The step-hold experiment for creep: every driven input (``driven``, default all ``axes``) steps together
    through ``CREEP_LEVELS``, the others held.

    One file for all axes (its rig time counts once): each output sees its own input's creep and, through
    the coupling (a few % of the range), a few % of the other's, which the fit attributes to the direct
    path.  Starts with ``CREEP_REST_S`` at rest (the fit needs the device settled before the first step)
    and ends at rest.  ``details`` states what a longer record would buy and the accuracy of each creep
    weight at ``CREEP_DESIGN_NOISE_UM`` of white sensor noise (on a 30 µm/10 V fast response).
    """
    from piezo_ident.identify.creep import design_accuracy

    parts_n = [int(round(CREEP_REST_S / ts))] + [int(round(h / ts)) for h in CREEP_HOLDS_S]
    driven = tuple(axes) if driven is None else tuple(driven)
    inputs, levels_v = {}, {}
    for ax in axes:
        lim, o = limits[ax], op[ax]
        if ax in driven:
            lv = [o] + [_level(f, lim, o) for f in CREEP_LEVELS]
        else:
            lv = [o] * (len(CREEP_LEVELS) + 1)
        inputs[ax] = _on_grid(np.concatenate([np.full(n, v) for n, v in zip(parts_n, lv)]), lim)
        levels_v[ax] = [float(v) for v in lv[1:]]
    _check_inside(inputs, limits, "creep")
    first = driven[0]
    gain = 30.0 / ((limits[first][1] - limits[first][0]) / 2)          # µm/V of a 30 µm side
    fast = (inputs[first] - op[first]) * gain
    acc = design_accuracy(fast, ts, CREEP_DESIGN_NOISE_UM)
    longer = np.concatenate([np.full(2 * n if i else n, v) for i, (n, v) in
                             enumerate(zip(parts_n, [0.0] + [f for f in CREEP_LEVELS]))]) * 30.0
    acc2 = design_accuracy(longer, ts, CREEP_DESIGN_NOISE_UM)
    n = inputs[first].size
    w, w2 = np.asarray(acc["weights_std"]), np.asarray(acc2["weights_std"])
    details = {"levels_v": levels_v, "holds_s": list(CREEP_HOLDS_S), "rest_s": CREEP_REST_S,
               "trade_off": (f"{n * ts:g} s for every axis at once, four steps in both directions held "
                             f"{min(CREEP_HOLDS_S):g}-{max(CREEP_HOLDS_S):g} s: the first step's creep is seen from "
                             f"0.1 s to {n * ts - CREEP_REST_S:g} s, and the steps' alternating signs tell lags up to "
                             f"100 s from a linear drift; at {CREEP_DESIGN_NOISE_UM * 1e3:g} nm of white noise the "
                             f"100 s lag's weight is {w[-1] / w[2]:.1f}x less certain than the 1 s lag's; holds twice "
                             f"as long (another {sum(CREEP_HOLDS_S):g} s) would take the 100 s lag's deviation from "
                             f"{w[-1]:.1e} to {w2[-1]:.1e} and the 1 s lag's from {w[2]:.1e} to {w2[2]:.1e}. A "
                             f"wander of the holds (disturbances of 1-10 s periods) multiplies every deviation by "
                             f"about its RMS over the sensor noise"),
               "accuracy": acc, "accuracy_with_holds_doubled": acc2}
    sections = tuple(f"axes.{a}.creep" for a in driven)
    return PlanExperiment(
        file="creep_holds.csv", kind="creep", axis=first,
        purpose=(f"steps of U_{', U_'.join(driven)} together, held 18-30 s each at several levels in both directions: "
                 f"fits the creep of {', '.join(driven)} (told from drift by the steps' signs)"),
        fits=sections, validates=(), n_samples=int(n), duration_s=float(n * ts), inputs=inputs,
        inputs_sha256=inputs_checksum(*(inputs[b] for b in axes)), details=details)
