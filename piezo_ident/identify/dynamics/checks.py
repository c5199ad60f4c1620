"""What the data can and cannot tell: orders they support, step sizes against the noise, misfit, settling.

Checks before the fit refuse what cannot be identified (orders that are not proper, more parameters
than informative samples, steps lost in the noise); checks after it refuse poles faster than the
sample time resolves and describe what deserves a warning (a residual well above the sensor noise,
a step that does not settle inside its record).
"""

from __future__ import annotations

import warnings

import numpy as np

from piezo_ident.errors import FitError, InputError, PiezoIdentWarning
from piezo_ident.identify.dynamics.layout import Layout
from piezo_ident.identify.dynamics.rows import Problem
from piezo_ident.identify.dynamics.text import fmt_root
from piezo_ident.identify.steps import estimate_noise_std, estimate_quantum

#: a step response that is farther than this from its final value at the end of its segment has not settled
SETTLED_TOLERANCE = 0.02
#: steps smaller than this many noise standard deviations are refused; below WARN_SNR they are warned about
MIN_SNR = 5.0
WARN_SNR = 20.0
#: a pole with |p| T above this decays within one sample: the data cannot show it
MAX_POLE_TIMES_TS = 4.0
#: informative samples (after the first step) needed per parameter
SAMPLES_PER_PARAMETER = 5
#: the output has left its baseline when it is farther than this many noise standard deviations from it
DEAD_TIME_NOISE_FACTOR = 4.0
#: a residual RMS above this multiple of the baseline's noise means D(s) does not describe the step
#: (with a 20-sample baseline, white noise alone exceeds 2x with a probability of about 3e-4)
MISFIT_NOISE_RATIO = 2.0
#: a step whose output went this many times further than where it ended drifted back (holds of DRIFT_MIN_HOLD_S+)
DRIFT_BACK_RATIO = 3.0
#: holds at least this long (s) are checked for drifting back, on means of DRIFT_BLOCK_S (s)
DRIFT_MIN_HOLD_S = 1.0
DRIFT_BLOCK_S = 0.05


class OrdersNotSupported(FitError):
    """The data cannot carry the orders asked for (too few samples, a pole faster than the sample time)."""


def check_orders(n_zeros: int, n_poles: int) -> None:
    """Refuse orders that do not make a proper D(s) with at least one pole (InputError)."""
    if n_poles < 1:
        raise InputError(f"D(s) needs at least one pole, not {n_poles}")
    if n_zeros < 0:
        raise InputError(f"the number of zeros cannot be negative ({n_zeros})")
    if n_zeros > n_poles:
        raise InputError(f"{n_zeros} zeros and {n_poles} poles: D(s) must be proper (no more zeros than poles)")


def check_enough_samples(prob: Problem, lay: Layout) -> None:
    """Refuse more parameters than the samples after the steps can pin down (OrdersNotSupported)."""
    informative = sum(rec.input_v.size - st[0].start_index for rec, st in zip(prob.records, prob.steps))
    if informative < SAMPLES_PER_PARAMETER * lay.size:
        raise OrdersNotSupported(
            f"the data cannot support {lay.nz} zeros and {lay.np_} poles: {lay.size} parameters but only "
            f"{informative} samples after the steps (at least {SAMPLES_PER_PARAMETER} per parameter); "
            "record longer steps or lower the orders"
        )


def check_step_sizes(prob: Problem) -> tuple[float, float]:
    """Sensor noise of the baselines and quantisation step, both µm; each step checked against them.

    Raises
    ------
    InputError
        A step below ``MIN_SNR`` noise standard deviations, or one the output does not respond to.

    Warns
    -----
    PiezoIdentWarning
        A step below ``WARN_SNR`` noise standard deviations.
    """
    records, steps = prob.records, prob.steps
    q = max(estimate_quantum(r.output_um) for r in records)
    noise = float(np.sqrt(np.mean([estimate_noise_std(r.output_um, st, q) ** 2 for r, st in zip(records, steps)])))
    sigma_eff = max(noise, q / np.sqrt(12.0))
    for rec, st in zip(records, steps):
        for s in st:
            drifted_back(rec, s, sigma_eff)
            if sigma_eff > 0:
                snr = abs(s.delta_um) / sigma_eff
                where = f"Recording {rec.source}: the step at t = {s.time_s:.6g} s changes the output by {s.delta_um:.3g} µm"
                if snr < MIN_SNR:
                    raise InputError(f"{where}, only {snr:.1f} times the noise std ({sigma_eff:.3g} µm): "
                                     "too small to identify the dynamics")
                if snr < WARN_SNR:
                    # stacklevel 3: the caller of StepFit.fit
                    warnings.warn(f"{where}, only {snr:.1f} times the noise std ({sigma_eff:.3g} µm): "
                                  "expect poorly determined zeros and poles", PiezoIdentWarning, stacklevel=3)
            elif s.delta_um == 0:
                raise InputError(f"Recording {rec.source}: the output does not respond to the step at t = {s.time_s:.6g} s")
    return noise, q


def drifted_back(rec, step, noise_um: float) -> None:
    """Refuse a long hold whose output moved after the step and then drifted most of the way back.

    On means of ``DRIFT_BLOCK_S`` (an actuator's transients, resonances included, are averaged out), over a
    hold of at least ``DRIFT_MIN_HOLD_S``: when the output went ``DRIFT_BACK_RATIO`` times further from its
    baseline (and 10 noise deviations at least) than where it ended, the end of the hold is drift or creep of
    the record, not the settled step response.  Fitting it anyway gives a slow right-half-plane zero with a
    tiny static gain, or a model that does not describe the step.

    Raises
    ------
    InputError
        Such a step, with what to record instead.
    """
    ts = float(rec.sample_time_s)
    seg = np.asarray(rec.output_um[step.end_index:step.segment_end], dtype=float)
    if seg.size * ts < DRIFT_MIN_HOLD_S:
        return
    n = max(1, int(round(DRIFT_BLOCK_S / ts)))
    m = seg.size // n
    blocks = seg[: m * n].reshape(m, n).mean(axis=1) - step.baseline_um
    k = int(np.argmax(np.abs(blocks)))
    far, end = float(blocks[k]), float(step.delta_um)
    if abs(far) >= 10.0 * noise_um and abs(far) >= DRIFT_BACK_RATIO * abs(end):
        raise InputError(
            f"Recording {rec.source}: after the step at t = {step.time_s:.6g} s the output moved by {far:.3g} µm "
            f"(at {step.time_s + (step.end_index - step.start_index + (k + 0.5) * n) * ts:.3g} s) but ends the "
            f"hold {end:.3g} µm from its baseline: it drifted back, which is drift or creep of the record, not "
            f"the actuator's step response; fit D(s) from holds of under a second that start at rest (excite's "
            f"step train), and the creep from step-hold records in both directions (excite --creep, then fit-all)")


def dead_time_samples(prob: Problem, noise_std_um: float, quantum_um: float) -> int:
    """The samples after a step before its output visibly moves: an upper bound of the input delay.

    Per step, the first ``j >= 1`` with ``|m_{k0 + j} - baseline| > DEAD_TIME_NOISE_FACTOR`` noise standard
    deviations (either direction: a non-minimum-phase dip counts), ``k0`` the first sample of the new input;
    the smallest over the steps.  Without a delay the sensor sees the step at ``j = 1`` (read before the new
    input); a delay of ``d`` samples keeps it at the baseline up to ``j <= d``, so ``d`` is below the returned
    ``j``.  A high relative degree also rises slowly: the bound is an upper one, the fit decides.
    """
    thr = DEAD_TIME_NOISE_FACTOR * float(np.hypot(noise_std_um, quantum_um / np.sqrt(12.0)))
    best = None
    for rec, st in zip(prob.records, prob.steps):
        for s in st:
            seg = rec.output_um[s.start_index + 1: s.segment_end]
            moved = np.flatnonzero(np.abs(seg - s.baseline_um) > thr)
            j = int(moved[0]) + 1 if moved.size else int(seg.size)
            best = j if best is None else min(best, j)
    return max(int(best or 1), 1)


def check_poles_resolved(poles, sample_time_s: float, n_poles: int) -> None:
    """Refuse a fitted pole that decays within one sample (OrdersNotSupported)."""
    ts = sample_time_s
    for p in poles:
        if abs(p) * ts > MAX_POLE_TIMES_TS or abs(p.imag) * ts > np.pi:
            raise OrdersNotSupported(
                f"the data cannot support {n_poles} poles: the fitted pole at {fmt_root(p)} rad/s is faster "
                f"than the sample time {ts:g} s resolves (|p|·T = {abs(p) * ts:.2g}); use fewer poles"
            )


def misfit(residual_rms_um: float, fit_percent: float, baseline_rms_um: float, n_zeros: int,
           n_poles: int) -> str | None:
    """The misfit message when the residual exceeds ``MISFIT_NOISE_RATIO`` times the baseline's noise, else None."""
    ratio = residual_rms_um / baseline_rms_um if baseline_rms_um > 0 else 1.0
    if not ratio > MISFIT_NOISE_RATIO:
        return None
    return (f"D(s) with {n_zeros} zeros and {n_poles} poles does not describe the step: its residual "
            f"({1000 * residual_rms_um:.3g} nm RMS, fit {fit_percent:.2f} %) "
            f"is {ratio:.1f} times the sensor noise of the baseline before the step "
            f"({1000 * baseline_rms_um:.3g} nm); try more poles (--poles {n_poles + 1}, e.g. for a "
            f"resonance) or check the recording for drift")


def unsettled_steps(dynamics, prob: Problem) -> list[str]:
    """The steps whose response under ``dynamics`` is not within ``SETTLED_TOLERANCE`` at the end of their segment."""
    from scipy.signal import lfilter

    ts = prob.sample_time_s
    b, a = dynamics.sensor_tf(ts)
    longest = max(s.segment_end - s.end_index for st in prob.steps for s in st)
    unit = lfilter(b, a, np.ones(longest + 1))
    unsettled = []
    for rec, st in zip(prob.records, prob.steps):
        for s in st:
            reached = unit[s.segment_end - s.end_index]
            if abs(reached - 1.0) > SETTLED_TOLERANCE:
                unsettled.append(f"{rec.source} at t = {s.time_s:.6g} s ({100 * reached:.1f} % of its final value "
                                 f"after {(s.segment_end - s.start_index) * ts:.4g} s)")
    return unsettled


#: a zero or pole slower than this (rad/s; a time constant above 0.1 s) is the creep or the drift of a hold,
#: not the actuator's dynamics (the creep model's grid starts at 0.1 s)
CREEP_ROOT_RAD_S = 10.0


def creep_like_roots(dynamics) -> tuple[list[str], list[str]]:
    """Zeros and poles of a step fit slower than ``CREEP_ROOT_RAD_S``: ``(right-half-plane zeros, others)``.

    A hold that creeps or drifts (a minute of it, or a record that did not rest before its first step) pulls
    the step fit towards slow pole-zero pairs; a slow right-half-plane zero there (with a tiny static gain
    from D(0) = 1) is the drift's turn, not a non-minimum-phase actuator.  Each as a short text.
    """
    rhp, slow = [], []
    for kind, roots in (("zero", dynamics.zeros), ("pole", dynamics.poles)):
        for r in roots:
            if abs(r) < CREEP_ROOT_RAD_S:
                text = f"a {kind} at {fmt_root(r)} rad/s (time constant {1.0 / abs(r):.3g} s)"
                (rhp if kind == "zero" and r.real > 0 else slow).append(text)
    return rhp, slow


def creep_like_message(rhp: list[str], slow: list[str]) -> str:
    """What to say about :func:`creep_like_roots` (and what to record instead)."""
    what = "; ".join(rhp + slow)
    head = ("the step fit has a right-half-plane zero slower than the actuator can be ("
            if rhp else "the step fit's D(s) has roots slower than 0.1 s (")
    return (head + what + "): that is creep or drift of the holds, not the actuator's dynamics; fit D(s) from "
            "holds of under a second that start at rest (excite's step train), and the creep from step-hold "
            "records in both directions (excite --creep, then fit-all), or limit the fit with --band")
