"""Steps in an input column, and the sensor noise and quantum seen around them.

A step recording (paper section II-B, fig. 3) holds an input voltage that is
constant, jumps to a new level (in one sample, or over a few samples of an
amplifier slew) and stays there.  :func:`find_steps` finds every such jump,
the input levels on both sides and the output levels before and after it, so
that the dynamic fit can model the record as a baseline plus one scaled
step response per jump, and the static gain K = Δy / ΔU can be read from the
data.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from piezo_ident.errors import InputError

#: a change of the input level counts as a step when it exceeds this fraction of the input range (ripple on a
#: measured input below it is not a step, nor a flicker of one quantum of a 10-bit or finer converter; an
#: experiment's smallest step is well above it)
STEP_FRACTION = 0.005
#: ... and this many standard deviations of the input's noise: a step of 5 standard deviations is found, while
#: on the median-filtered input (below) the noise alone changes the level by at most about 2.6 of them over
#: a million samples (measured, Gaussian noise)
STEP_NOISE_FACTOR = 3.2
#: a step's change takes at most this many samples (an amplifier's slew; a longer run of one sign is a ramp or
#: a sweep, not a step)
MAX_SLEW_SAMPLES = 20
#: samples needed before the first step (the baseline) and after every step
MIN_BASELINE_SAMPLES = 5
MIN_SEGMENT_SAMPLES = 5
#: share of a segment's end used as its settled level
SETTLED_SHARE = 0.2


@dataclass(frozen=True)
class Step:
    """One step of the input and what the output did around it.

    Attributes
    ----------
    start_index : int
        First sample ``k`` whose input ``u_k`` differs from the old level (the input applied
        after the sensor sample ``m_k``; docs/realtime-loop.md).
    end_index : int
        First sample at the new level (``start_index`` for a jump within one sample).
    time_s : float
        Time of ``start_index`` in s (on the recording's time axis).
    segment_end : int
        One past the last sample before the next step (or the record's end).
    level_before_v, level_after_v : float
        Input levels (medians) on both sides, V.
    baseline_um : float
        Mean output before the step (the whole pre-step segment for the first step,
        the settled end of the previous segment otherwise), µm.
    settled_um : float
        Mean output over the last 20 % of the segment after the step, µm.
    """

    start_index: int
    end_index: int
    time_s: float
    segment_end: int
    level_before_v: float
    level_after_v: float
    baseline_um: float
    settled_um: float

    @property
    def delta_v(self) -> float:
        """Input change ΔU in V."""
        return self.level_after_v - self.level_before_v

    @property
    def delta_um(self) -> float:
        """Output change read from the data (settled minus baseline), µm."""
        return self.settled_um - self.baseline_um

    @property
    def static_gain_um_per_v(self) -> float:
        """K = Δy / ΔU read from the data, µm/V."""
        return self.delta_um / self.delta_v

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(delta_v=self.delta_v, delta_um=self.delta_um, static_gain=self.static_gain_um_per_v)
        return d


def _robust_std(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def find_steps(input_v, output_um, sample_time_s: float, source: str = "the recording",
               start_time_s: float = 0.0) -> list[Step]:
    """Find the steps of an input column and the output levels around them.

    An input whose noise matters (3.2 of its standard deviations over 0.5 % of
    its range) is median-filtered over 11 samples first (which keeps every
    step, every monotone slew and every level held 6 samples or more, and
    takes most of the noise off).  A step is a run of changes of
    the filtered input of one sign (pauses of up to 5 samples inside it, 20
    samples in all at most: an amplifier's slew, not a ramp or a sweep) whose
    total exceeds 0.5 % of the input range and 3.2 standard deviations of the
    input noise (robust, from the sample-to-sample changes), followed by at
    least 5 samples at the new level.  So the
    steps of a step train are found down to 5 times the input's noise.

    Parameters
    ----------
    input_v : array_like, shape (N,)
        Input voltage in V.
    output_um : array_like, shape (N,)
        Measured output in µm.
    sample_time_s : float
        Sample time in s.
    source : str
        Name of the recording, for messages.
    start_time_s : float
        Time of the first sample (the steps' ``time_s`` are ``start_time_s + k T``).

    Returns
    -------
    list of Step
        In time order.

    Raises
    ------
    InputError
        No step in the input, or no baseline before the first step.
    """
    u = np.asarray(input_v, dtype=float).ravel()
    y = np.asarray(output_um, dtype=float).ravel()
    if u.shape != y.shape:
        raise InputError(f"Recording {source}: the input and output columns have different lengths ({u.size}, {y.size})")
    n = u.size
    if n < MIN_BASELINE_SAMPLES + MIN_SEGMENT_SAMPLES:
        raise InputError(f"Recording {source} has only {n} samples; a step recording needs a baseline and a settled step")
    span = float(np.ptp(u))
    if span == 0.0:
        raise InputError(f"Recording {source}: there is no step in the input column, it stays at {u[0]:.6g} V")
    noise = STEP_NOISE_FACTOR * input_noise_std(u)
    threshold = max(STEP_FRACTION * span, noise)
    # an input whose noise is below the threshold is taken as it is (every step to the sample, also one at the
    # very start); a noisier one is median-filtered first
    events = _level_changes(u, threshold, filtered=noise >= STEP_FRACTION * span)
    # an event needs a settled segment after it; short pulses are merged into the next event
    kept: list[tuple[int, int]] = []
    for j, (i0, i1) in enumerate(events):
        nxt = events[j + 1][0] + 1 if j + 1 < len(events) else n
        if nxt - (i1 + 1) >= MIN_SEGMENT_SAMPLES:
            kept.append((i0 + 1, i1 + 1))
    if not kept:
        raise InputError(
            f"Recording {source}: there is no step in the input column (no jump of more than {threshold:.3g} V "
            f"followed by {MIN_SEGMENT_SAMPLES} samples at a new level; the input spans {span:.3g} V)"
        )
    if kept[0][0] < MIN_BASELINE_SAMPLES:
        raise InputError(
            f"Recording {source}: the first step is at sample {kept[0][0]}, which leaves no baseline before it "
            f"(at least {MIN_BASELINE_SAMPLES} samples at the initial level are needed)"
        )
    steps: list[Step] = []
    prev_end = 0
    prev_settled_from = 0
    for j, (k0, k1) in enumerate(kept):
        seg_end = kept[j + 1][0] if j + 1 < len(kept) else n
        before = u[prev_end:k0]
        after = u[k1:seg_end]
        if j == 0:
            base = float(np.mean(y[:k0]))
        else:
            base = float(np.mean(y[prev_settled_from:k0]))
        tail_from = seg_end - max(1, int(round(SETTLED_SHARE * (seg_end - k1))))
        settled = float(np.mean(y[tail_from:seg_end]))
        lb, la = float(np.median(before)), float(np.median(after))
        if la == lb:
            continue
        steps.append(Step(start_index=k0, end_index=k1, time_s=float(start_time_s) + k0 * float(sample_time_s), segment_end=seg_end,
                          level_before_v=lb, level_after_v=la, baseline_um=base, settled_um=settled))
        prev_end, prev_settled_from = k1, tail_from
    if not steps:
        raise InputError(f"Recording {source}: there is no step in the input column")
    return steps


def input_noise_std(input_v) -> float:
    """Standard deviation of an input's sample-to-sample noise, V (robust: steps and slow changes do not count).

    ``1.4826 MAD(diff(u)) / sqrt(2)``: 0 for an input that holds exact levels (a generated one).
    """
    return _robust_std(np.diff(np.asarray(input_v, dtype=float).ravel())) / np.sqrt(2.0)


def _level_changes(u: np.ndarray, threshold: float, filtered: bool = True) -> list[list[int]]:
    """``[first, last]`` indices into ``diff(u)`` of every change of level of ``u`` by more than ``threshold``.

    Runs of one sign of the median-filtered input's changes (pauses of up to ``MIN_SEGMENT_SAMPLES`` inside);
    a run longer than ``MAX_SLEW_SAMPLES`` is cut to its steepest ``MAX_SLEW_SAMPLES`` (noise can lengthen a
    step's run by a few samples of the same sign).  A change counts when the filtered input is level, within
    ``threshold``, over ``MIN_SEGMENT_SAMPLES`` on both sides of it: a sweep or a ramp is not.  The filter
    mirrors the input at its ends (repeating the end sample would turn an end sample's noise into a step).
    """
    from scipy.ndimage import median_filter

    w = MIN_SEGMENT_SAMPLES
    m = median_filter(u, size=2 * w + 1, mode="mirror") if filtered and u.size > 2 * w + 1 else u
    d = np.diff(m)
    n = m.size
    runs: list[list[int]] = []
    for i in np.flatnonzero(d != 0.0):
        sign = d[i] > 0
        if runs and sign == (d[runs[-1][0]] > 0) and i - runs[-1][1] <= w:
            runs[-1][1] = int(i)
        else:
            runs.append([int(i), int(i)])
    events = []
    for i0, i1 in runs:
        if i1 - i0 >= MAX_SLEW_SAMPLES:
            starts = np.arange(i0, i1 + 2 - MAX_SLEW_SAMPLES)
            change = m[starts + MAX_SLEW_SAMPLES] - m[starts]
            j = int(starts[np.argmax(np.abs(change))])
            i0, i1 = j, j + MAX_SLEW_SAMPLES - 1
        total = m[i1 + 1] - m[i0]
        level_before = abs(m[i0] - m[max(i0 - w, 0)]) <= threshold
        level_after = abs(m[min(i1 + 1 + w, n - 1)] - m[i1 + 1]) <= threshold
        if abs(total) > threshold and level_before and level_after:
            # the change itself: from the first sample off the old level to the first at the new one (by half the
            # threshold: a clean jump is found to the sample, a noisy one to within the filter's noise)
            seg = m[i0:i1 + 2]
            off = np.flatnonzero(np.abs(seg - m[i0]) > 0.5 * threshold)
            on = np.flatnonzero(np.abs(seg - m[i1 + 1]) <= 0.5 * threshold)
            first = i0 + int(off[0]) - 1 if off.size else i0
            last = i0 + int(on[on >= (off[0] if off.size else 0)][0]) - 1 if on.size else i1
            events.append([max(first, i0), max(last, first, i0)])
    return events


def unit_step_inputs(input_v, steps: list[Step]) -> np.ndarray:
    """One normalised input per step: 0 before it, the normalised transition, 1 after it.

    Parameters
    ----------
    input_v : array_like, shape (N,)
        Input voltage in V.
    steps : list of Step

    Returns
    -------
    ndarray, shape (len(steps), N)
        ``w_j`` such that the input is approximately ``u_0 + Σ_j ΔU_j w_j``.
    """
    u = np.asarray(input_v, dtype=float).ravel()
    w = np.zeros((len(steps), u.size))
    for j, st in enumerate(steps):
        w[j, st.end_index:] = 1.0
        if st.end_index > st.start_index:
            ramp = (u[st.start_index:st.end_index] - st.level_before_v) / st.delta_v
            w[j, st.start_index:st.end_index] = np.clip(ramp, 0.0, 1.0)
    return w


def step_increments(input_v, steps: list[Step]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The normalised step inputs of :func:`unit_step_inputs` as their nonzero sample-to-sample increments.

    ``w_j = cumsum`` of its increments, so a linear model's response to ``w_j`` is the sum of
    its unit-step responses shifted to ``positions`` and scaled by ``values``.  This is O(number of
    steps) in memory where the dense ``w`` is O(steps x samples).

    Parameters
    ----------
    input_v : array_like, shape (N,)
        Input voltage in V.
    steps : list of Step

    Returns
    -------
    positions : ndarray of int, shape (n,)
        Sample index of each increment.
    values : ndarray of float, shape (n,)
        Increment of the normalised input (they sum to 1 per step).
    step_index : ndarray of int, shape (n,)
        Index into ``steps`` of each increment.
    """
    u = np.asarray(input_v, dtype=float).ravel()
    pos, val, idx = [], [], []
    for j, st in enumerate(steps):
        w = np.ones(st.end_index - st.start_index + 1)
        if st.end_index > st.start_index:
            w[:-1] = np.clip((u[st.start_index:st.end_index] - st.level_before_v) / st.delta_v, 0.0, 1.0)
        dw = np.diff(np.concatenate([[0.0], w]))
        keep = dw != 0.0
        pos.append(np.arange(st.start_index, st.end_index + 1)[keep])
        val.append(dw[keep])
        idx.append(np.full(int(np.sum(keep)), j))
    if not pos:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64)
    return (np.concatenate(pos).astype(np.int64), np.concatenate(val),
            np.concatenate(idx).astype(np.int64))


def estimate_quantum(output_um) -> float:
    """The sensor's quantisation step: the smallest nonzero difference of output levels, µm.

    Returns 0 when the levels are not integer multiples of that difference
    (an unquantised or finely resolved signal).

    Parameters
    ----------
    output_um : array_like, shape (N,)
    """
    y = np.asarray(output_um, dtype=float).ravel()
    scale = max(float(np.max(np.abs(y))), 1e-300)
    levels = np.unique(np.round(y / scale, 12)) * scale
    if levels.size < 2:
        return 0.0
    gaps = np.diff(levels)
    gaps = gaps[gaps > 1e-9 * scale]
    if gaps.size == 0:
        return 0.0
    q = float(np.min(gaps))
    q = float(np.median(gaps[gaps < 1.5 * q]))  # the typical one-level gap, free of float round-off
    q = float(f"{q:.9g}")
    multiples = (levels - levels[0]) / q
    if np.max(np.abs(multiples - np.round(multiples))) > 1e-3:
        return 0.0
    return q


def estimate_noise_std(output_um, steps: list[Step], quantum_um: float = 0.0) -> float:
    """Sensor noise standard deviation before quantisation, µm.

    From the baseline before the first step when it has at least 20 samples
    (else from the sample-to-sample differences of the whole record), with
    Sheppard's correction ``σ² = σ_measured² - q²/12`` for the quantisation.

    Parameters
    ----------
    output_um : array_like, shape (N,)
    steps : list of Step
    quantum_um : float
    """
    y = np.asarray(output_um, dtype=float).ravel()
    k0 = steps[0].start_index if steps else y.size
    if k0 >= 20:
        var = float(np.var(y[:k0], ddof=1))
    else:
        var = (_robust_std(np.diff(y)) / np.sqrt(2.0)) ** 2
    return float(np.sqrt(max(var - quantum_um**2 / 12.0, 0.0)))
