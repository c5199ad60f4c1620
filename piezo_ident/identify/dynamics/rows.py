"""The residual rows of a step fit: the steps found, the transient windows, block means of the settled parts.

A long step train is tens of thousands of settled samples per step that inform only the level.  The
fit therefore works on "rows": every sample of the first ``resolved`` samples after each step (the
transient, RESOLVED_TIME_CONSTANTS slowest time constants of an estimate: first the 63 % rise time of
the step responses averaged over all steps, widened and refined again when the fitted slowest pole is
slower), and means over blocks of the rest whose length grows with the time since the step
(BLOCK_GROWTH of it, at most MAX_BLOCK samples).  The blocks cover the whole record, and the model is
averaged over each block exactly like the data (from the cumulative sum of its step response,
:func:`block_step_sums`), so the compression is an exact linear map of data and model: no
approximation of the model, only the within-block detail of the settled tail is dropped, which
carries no information on D(s) once the transient has decayed.  A block mean of n samples is weighted
by sqrt(n), which keeps its information on the level (white noise: variance sigma^2 / n).  A 1e6-sample
record of 50 steps becomes about 2e4 rows.

The model of a step recording (paper eq. 7 with the static hysteresis folded into K, section IV-B)::

    m_k = y0 + sum_j alpha_j * (D w_j)_k + noise,     alpha_j = K_j * dU_j

where ``w_j`` is the normalised j-th input step (0 before it, 1 after it) and ``D w`` is D(s) sampled
as the sensor sees it (:meth:`piezo_ident.identify.dynamics.layout.Layout.sensor_tf`).  On the fitted
rows ``D w`` comes from the cumulative unit-step response; on every sample from ``scipy.signal.lfilter``
(:meth:`Problem.full_outputs`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from piezo_ident.identify.dynamics.records import StepRecord
from piezo_ident.identify.steps import find_steps, step_increments
from piezo_ident.identify.dynamics.numdiff import finite_differences, forward_points

#: samples after each step kept one by one, in slowest time constants of the current estimate ...
RESOLVED_TIME_CONSTANTS = 12.0
#: ... but at least MIN_RESOLVED and at most MAX_RESOLVED samples, and at most RESOLVED_ROW_BUDGET over all steps
MIN_RESOLVED = 200
MAX_RESOLVED = 5000
RESOLVED_ROW_BUDGET = 200_000
#: after the resolved part a block spans this fraction of the time since the step, at most MAX_BLOCK samples
BLOCK_GROWTH = 0.1
MAX_BLOCK = 1024
#: the step response is computed until it is this close (relative) to its final value
RESPONSE_SETTLED_RTOL = 1e-14


@njit(cache=True, nogil=True)
def block_step_sums(row_a, row_b, rec_rows, inc_pos, inc_w, inc_out, inc_resp, rec_incs, n_out, dev_cumsum, n_dev,
                    final):
    """Block means of shifted, weighted unit-step responses: the step columns (or the model) on the fitted rows.

    For each record ``r`` (its rows ``rec_rows[r]:rec_rows[r + 1]``, its increments
    ``rec_incs[r]:rec_incs[r + 1]``, positions within the record):
    ``out[row, inc_out[q]] += mean over k in [row_a[row], row_b[row]) of inc_w[q] s_j(k - inc_pos[q])``,
    ``j = inc_resp[q]``, with ``s_j(l) = final[j] + dev_j(l)`` (0 for ``l < 0``), ``dev_j`` known through
    ``dev_cumsum[j, m] = sum_{l < m} dev_j(l)`` for ``m <= n_dev[j]`` and zero beyond.  All records in one
    call (a window problem has one record per step); the step columns are one response with an output per
    step, the model of several parameter vectors (a Jacobian's) one response and one output per vector.
    """
    out = np.zeros((row_a.size, n_out))
    # past its computed response an increment adds its final value to every later row of its record: kept as
    # a difference (added at the first such row, removed after the record's last) and summed up at the end
    settled = np.zeros((row_a.size + 1, n_out))
    for rec in range(rec_rows.size - 1):
        r0, r1 = rec_rows[rec], rec_rows[rec + 1]
        ra, rb = row_a[r0:r1], row_b[r0:r1]
        for q in range(rec_incs[rec], rec_incs[rec + 1]):
            p, v, c, j = inc_pos[q], inc_w[q], inc_out[q], inc_resp[q]
            nd, fv = n_dev[j], final[j]
            # rows are in time order: skip those that end before the increment ...
            for r in range(np.searchsorted(rb, p, side="right"), r1 - r0):
                lo = ra[r] - p
                if lo >= nd:
                    # ... and past the computed response it is at its final value (here and in every later row)
                    settled[r0 + r, c] += v * fv
                    settled[r1, c] -= v * fv
                    break
                hi = rb[r] - p
                if lo < 0:
                    lo = 0
                hc = hi if hi < nd else nd
                out[r0 + r, c] += v * ((hi - lo) * fv + dev_cumsum[j, hc] - dev_cumsum[j, lo]) / (rb[r] - ra[r])
    for c in range(n_out):
        acc = 0.0
        for r in range(row_a.size):
            acc += settled[r, c]
            out[r, c] += acc
    return out


@njit(cache=True, nogil=True)
def settled_step_response(b, a, final, n_max, first_length, rtol):
    """The unit-step response of ``b / a`` (as ``lfilter(b, a, ones(n))``) until it has settled.

    Computed for ``first_length`` samples, then for twice as many (continuing, not restarting) until the
    last quarter of the computed samples is within ``rtol`` of the final value ``final`` (``sum(b) / sum(a)``;
    relative to the largest sample, at least 1), or for all ``n_max`` samples.
    """
    n = max(b.size, a.size)
    bb, aa = np.zeros(n), np.zeros(n)
    bb[: b.size] = b / a[0]
    aa[: a.size] = a / a[0]
    z = np.zeros(n)
    length = min(n_max, first_length)
    s = np.empty(length)
    k, peak = 0, 0.0
    while True:
        while k < length:
            y = bb[0] + z[0]
            for i in range(n - 2):
                z[i] = bb[i + 1] + z[i + 1] - aa[i + 1] * y
            if n > 1:
                z[n - 2] = bb[n - 1] - aa[n - 1] * y
            s[k] = y
            peak = max(peak, abs(y))
            k += 1
        if length >= n_max:
            break
        tail = 0.0
        for i in range(max(length - max(length // 4, 16), 0), length):
            tail = max(tail, abs(s[i] - final))
        if tail <= rtol * max(1.0, peak):
            break
        length = min(n_max, 2 * length)
        grown = np.empty(length)
        grown[:k] = s
        s = grown
    return s


@njit(cache=True, nogil=True)
def settled_step_cumsum(b, a, final, n_max, first_length, rtol):
    """``[0, cumsum(s - final)]`` of :func:`settled_step_response` (``np.cumsum``'s sequential sums)."""
    s = settled_step_response(b, a, final, n_max, first_length, rtol)
    out = np.empty(s.size + 1)
    out[0] = 0.0
    acc = 0.0
    for k in range(s.size):
        acc += s[k] - final
        out[k + 1] = acc
    return out


@njit(cache=True, nogil=True)
def weighted_transpose(columns, w, out):
    """``out[k, i] = w[i] * columns[i, k]``: weighted columns written as rows of a transposed Jacobian."""
    for i in range(columns.shape[0]):
        for k in range(columns.shape[1]):
            out[k, i] = w[i] * columns[i, k]


@njit(cache=True, nogil=True)
def weighted_differences(values, first, base, steps, w, out):
    """``out[k, i] = w[i] * ((values[i, first + k] - base[i]) / steps[k])``: forward differences, weighted, as
    rows of a transposed Jacobian (the arithmetic of :func:`~piezo_ident.identify.dynamics.numdiff.finite_differences`
    then the weighting, in the same order)."""
    for k in range(steps.size):
        h = steps[k]
        for i in range(base.size):
            out[k, i] = w[i] * ((values[i, first + k] - base[i]) / h)


def step_response_cumsum(b, a, n_max: int, first_length: int = 512) -> tuple[np.ndarray, float]:
    """``(cumsum of s - s_final with a leading 0, s_final)`` of the unit-step response of ``b/a``.

    Computed until the response has settled to RESPONSE_SETTLED_RTOL over the last quarter of the
    computed length (then the rest is its final value), or for all ``n_max`` samples
    (:func:`settled_step_response`).
    """
    b, a = np.asarray(b, dtype=float), np.asarray(a, dtype=float)
    final = float(np.sum(b) / np.sum(a))
    return settled_step_cumsum(b, a, final, int(n_max), int(first_length), RESPONSE_SETTLED_RTOL), final


def row_blocks(n: int, step_starts, resolved: int) -> np.ndarray:
    """Edges of the fitted rows of one record (``edges[0] = 0``, ``edges[-1] = n``)."""
    starts = [int(k) for k in step_starts]
    edges = [np.arange(0, starts[0], MAX_BLOCK)]          # the baseline: flat, in blocks
    for j, s0 in enumerate(starts):
        end = starts[j + 1] if j + 1 < len(starts) else n
        stop = min(end, s0 + resolved)
        edges.append(np.arange(s0, stop))
        k, tail = stop, []
        while k < end:
            tail.append(k)
            k += min(MAX_BLOCK, max(1, int(BLOCK_GROWTH * (k - s0))))
        edges.append(np.array(tail, dtype=np.int64))
    edges.append(np.array([n]))
    return np.concatenate(edges).astype(np.int64)


@dataclass
class Problem:
    """The step records and the fitted rows (module docstring), with the model and its residual on them."""

    records: list
    steps: list            # list (per record) of list of Step
    increments: list       # per record: (positions, values, global step index) of the normalised step inputs
    step_offsets: list     # per record: index of its first step in the alpha vector
    sample_time_s: float
    resolved: int = 0      # samples after each step fitted one by one
    row_a: list = field(default_factory=list)      # per record: first sample of each row
    row_b: list = field(default_factory=list)      # per record: one past its last sample
    row_slices: list = field(default_factory=list)  # per record: its rows in the stacked arrays
    y: np.ndarray = None       # block means of the output, all records stacked
    weight: np.ndarray = None  # sqrt(block length)
    n_max: int = 0
    stacked: tuple = None      # the rows and increments of all records as the kernel takes them
    tiled: dict = field(default_factory=dict)   # {n: the increments repeated for n responses}

    @classmethod
    def from_records(cls, records: list) -> "Problem":
        """Find the steps of each record and number them across the records (rows not set yet)."""
        steps, incs, offsets = [], [], []
        for rec in records:
            st = find_steps(rec.input_v, rec.output_um, rec.sample_time_s, rec.source, rec.start_time_s)
            pos, val, idx = step_increments(rec.input_v, st)
            offsets.append(sum(len(s) for s in steps))
            incs.append((pos, val, idx + offsets[-1]))
            steps.append(st)
        return cls(records, steps, incs, offsets, records[0].sample_time_s)

    @property
    def n_rows(self) -> int:
        return int(self.y.size)

    @property
    def n_steps(self) -> int:
        """Columns of the step amplitudes (a window problem keeps every step, one per piece)."""
        return sum(len(s) for s in self.steps)

    def omega_range(self) -> tuple[float, float]:
        """``(omega_lo, omega_hi)`` in rad/s: the pole speeds the records can show (their longest settled part, T)."""
        ts = self.sample_time_s
        longest = max((s.segment_end - s.end_index) for st in self.steps for s in st) * ts
        return 0.1 / longest, 20.0 / ts

    def set_rows(self, resolved: int) -> None:
        """(Re)build the fitted rows with ``resolved`` samples kept one by one after each step."""
        self.resolved = int(resolved)
        self.row_a, self.row_b, self.row_slices = [], [], []
        ys, ws, start = [], [], 0
        for rec, st in zip(self.records, self.steps):
            edges = row_blocks(rec.output_um.size, [s.start_index for s in st], self.resolved)
            a, b = edges[:-1], edges[1:]
            length = (b - a).astype(float)
            ys.append(np.add.reduceat(rec.output_um, a) / length)
            ws.append(np.sqrt(length))
            self.row_a.append(a)
            self.row_b.append(b)
            self.row_slices.append(slice(start, start + a.size))
            start += a.size
        self.y, self.weight = np.concatenate(ys), np.concatenate(ws)
        self.n_max = max(r.output_um.size for r in self.records)
        inc = [np.concatenate([i[k] for i in self.increments]) for k in range(3)]
        self.stacked = (np.concatenate(self.row_a), np.concatenate(self.row_b),
                        np.array([0] + [sl.stop for sl in self.row_slices], dtype=np.int64),
                        inc[0].astype(np.int64), inc[1].astype(float), inc[2].astype(np.int64),
                        np.cumsum([0] + [i[0].size for i in self.increments]).astype(np.int64))
        self.tiled = {}

    def transient_windows(self) -> tuple["Problem", list[int]]:
        """A problem for ranking starting points: each step's transient window as its own record.

        A window runs from a quarter of ``resolved`` before the step (at most back to the previous
        step) to ``resolved`` after it, so each starts ``RESOLVED_TIME_CONSTANTS`` rough time constants
        after the previous step, where that one has settled: its response is the level plus this
        step's alone, and the step responses are needed for ``resolved`` lags, not the record length.
        A record whose windows would cover half of it is kept whole.  Returns the problem (rows set)
        and, per original record, the index of its first piece.
        """
        from dataclasses import replace

        records, steps, incs, offsets, first = [], [], [], [], []
        pre = max(self.resolved // 4, 8)
        for rec, st, (pos, val, col), off in zip(self.records, self.steps, self.increments, self.step_offsets):
            n = rec.output_um.size
            starts = [s.start_index for s in st] + [n]
            windows = [(max(starts[j] - pre, starts[j - 1] if j else 0), min(starts[j + 1], starts[j] + self.resolved))
                       for j in range(len(st))]
            first.append(len(records))
            if sum(hi - lo for lo, hi in windows) >= n / 2:
                records.append(rec)
                steps.append(st)
                incs.append((pos, val, col))
                offsets.append(off)
                continue
            for j, (lo, hi) in enumerate(windows):
                mine = col == off + j
                records.append(StepRecord(rec.input_v[lo:hi], rec.output_um[lo:hi], rec.sample_time_s, rec.source,
                                          rec.start_time_s + lo * rec.sample_time_s))
                steps.append([replace(st[j], start_index=st[j].start_index - lo, end_index=st[j].end_index - lo,
                                      segment_end=hi - lo)])
                incs.append((pos[mine] - lo, val[mine], col[mine]))
                offsets.append(off + j)
        out = Problem(records, steps, incs, offsets, self.sample_time_s)
        out.set_rows(self.resolved)
        return out, first

    def step_columns(self, b, a) -> np.ndarray:
        """(n_rows, n_steps): block means of each normalised step input filtered by ``b/a``."""
        dev, final = step_response_cumsum(b, a, self.n_max)
        row_a, row_b, rec_rows, pos, val, col, rec_incs = self.stacked
        return block_step_sums(row_a, row_b, rec_rows, pos, val, col, np.zeros(pos.size, np.int64), rec_incs,
                               self.n_steps, dev[None, :], np.array([dev.size - 1]), np.array([final]))

    def step_models(self, responses: list, alpha: np.ndarray) -> np.ndarray:
        """(n_rows, len(responses)): ``step_columns(b, a) @ alpha`` for each ``(b, a)`` of ``responses``."""
        devs = [step_response_cumsum(b, a, self.n_max) for b, a in responses]
        n = len(devs)
        dev = np.zeros((n, max(d.size for d, _ in devs)))
        for j, (d, _) in enumerate(devs):
            dev[j, : d.size] = d
        row_a, row_b, rec_rows, pos, val, col, rec_incs = self.stacked
        if n not in self.tiled:
            # each record's increments once per response
            self.tiled[n] = (
                np.concatenate([np.tile(np.arange(rec_incs[r], rec_incs[r + 1]), n) for r in range(rec_incs.size - 1)]),
                np.concatenate([np.repeat(np.arange(n), rec_incs[r + 1] - rec_incs[r]) for r in range(rec_incs.size - 1)]))
        idx, which = self.tiled[n]
        return block_step_sums(row_a, row_b, rec_rows, pos[idx], val[idx] * alpha[col[idx]], which, which,
                               rec_incs * n, n, dev, np.array([d.size - 1 for d, _ in devs]),
                               np.array([f for _, f in devs]))

    def level_columns(self) -> np.ndarray:
        """(n_rows, n_records): 1 on the rows of each record."""
        out = np.zeros((self.n_rows, len(self.records)))
        for r, sl in enumerate(self.row_slices):
            out[sl, r] = 1.0
        return out

    def full_outputs(self, b, a, levels, amplitudes) -> list[np.ndarray]:
        """Model outputs on every sample of every record (levels + amplitude-scaled steps through ``b/a``)."""
        from scipy.signal import lfilter

        out = []
        for r, (rec, (pos, val, col)) in enumerate(zip(self.records, self.increments)):
            d = np.zeros(rec.output_um.size)
            np.add.at(d, pos, val * amplitudes[col])
            out.append(levels[r] + lfilter(b, a, np.cumsum(d)))
        return out

    def model(self, theta: np.ndarray, lay, columns: np.ndarray | None = None) -> np.ndarray:
        """The model on the fitted rows (block means, unweighted) for the parameters ``theta`` of ``lay``."""
        # the model alone: its step part in one sum, not through the step columns
        out = self.step_part(theta, lay) if columns is None else columns @ theta[lay.alpha_slice]
        return self.add_levels(out, theta, lay)

    def step_part(self, theta: np.ndarray, lay) -> np.ndarray:
        """The model's step part on the fitted rows (without the records' levels), a new array."""
        return self.step_models([lay.sensor_tf(theta, self.sample_time_s)], theta[lay.alpha_slice])[:, 0]

    def add_levels(self, out: np.ndarray, theta: np.ndarray, lay) -> np.ndarray:
        """``out`` (a step part on the fitted rows) with each record's level of ``theta`` added, in place."""
        y0 = theta[lay.y0_slice]
        for r, sl in enumerate(self.row_slices):
            out[sl] += y0[r]
        return out

    def residual(self, theta: np.ndarray, lay) -> np.ndarray:
        """Weighted residual on the fitted rows: what the least squares minimise."""
        return self.weight * (self.model(theta, lay) - self.y)

    def jacobian(self, theta: np.ndarray, lay, central: bool = False, base_steps: np.ndarray | None = None,
                 out_t: np.ndarray | None = None) -> np.ndarray:
        """d residual / d theta, (n_rows, lay.size): exact for the levels and amplitudes, finite differences for D(s).

        ``base_steps``: the step part of the model at ``theta`` (``step_models`` of its response), when the
        caller has it (forward differences then start from it).  ``out_t``: an array of shape
        (lay.size, n_rows) to write the transposed Jacobian into (the result is then its transpose, a view).
        """
        jt = np.empty((lay.size, self.n_rows)) if out_t is None else out_t
        w = self.weight
        columns = self.step_columns(*lay.sensor_tf(theta, self.sample_time_s))
        weighted_transpose(columns, w, jt[lay.alpha_slice])       # (w[:, None] * columns).T
        jt[lay.y0_slice] = 0.0
        for r, sl in enumerate(self.row_slices):
            jt[lay.n_dyn + r, sl] = w[sl]
        # the dynamic parameters by finite differences, the models of all the moved parameters in one sum
        alpha = theta[lay.alpha_slice]
        models = lambda points: self.step_models([lay.sensor_tf(t, self.sample_time_s) for t in points], alpha)
        if central:
            jt[: lay.n_dyn] = (w[:, None] * finite_differences(models, theta, range(lay.n_dyn), central=True,
                                                                vectorised=True)).T
            return jt.T
        # forward differences as finite_differences takes them, weighted and transposed in one compiled pass
        theta = np.asarray(theta, dtype=float)
        steps, points = forward_points(theta, range(lay.n_dyn))
        if base_steps is None:
            values = models([theta, *points])
            base, first = np.ascontiguousarray(values[:, 0]), 1
        else:
            values = models(list(points)) if len(points) else np.zeros((self.n_rows, 0))
            base, first = np.asarray(base_steps, dtype=float), 0
        weighted_differences(values, first, base, steps, w, jt[: lay.n_dyn])
        return jt.T


def tau_samples(poles, sample_time_s: float) -> float:
    """Slowest decay time constant of the poles, in samples."""
    p = np.asarray(poles, dtype=complex)
    if p.size == 0:
        return 0.0
    return float(1.0 / max(np.min(np.abs(p.real)), 1e-300) / sample_time_s)


def rough_tau_samples(prob: Problem) -> float:
    """63 % rise time in samples of the normalised step responses averaged over all steps.

    A low estimate of the slowest time constant (an oscillation or a creep decays after it), from
    data averaged over the steps so that noise on small steps does not fake an overshoot.  Low is
    the safe side: the fit widens the transient window when the fitted poles are slower.
    """
    length = min(s.segment_end - s.start_index for st in prob.steps for s in st)
    mean = np.zeros(length)
    for rec, st in zip(prob.records, prob.steps):
        for s in st:
            mean += (rec.output_um[s.start_index: s.start_index + length] - s.baseline_um) / s.delta_um
    mean /= prob.n_steps
    above = np.flatnonzero(mean >= 0.632)
    return float(above[0] + 1) if above.size else float(length)


def resolved_for(tau_samples: float, n_steps: int) -> int:
    """Samples kept one by one after each step for a slowest time constant of ``tau_samples`` samples."""
    cap = max(MIN_RESOLVED, min(MAX_RESOLVED, RESOLVED_ROW_BUDGET // max(n_steps, 1)))
    return int(np.clip(np.ceil(RESOLVED_TIME_CONSTANTS * tau_samples), MIN_RESOLVED, cap))


def refit_levels(dynamics, records: list[StepRecord]) -> tuple[list[np.ndarray], list, np.ndarray]:
    """Per record: ``dynamics`` kept, its baseline and step amplitudes by (row-compressed) linear least squares.

    Returns
    -------
    predictions : list of ndarray
        Model output in µm on every sample of each record.
    steps : list of list of Step
        The steps found, per record.
    amplitudes : ndarray
        The fitted step amplitudes in µm, all records in order.
    """
    tau = tau_samples(dynamics.poles, 1.0)          # in s; D is continuous: any sample time
    preds, steps, alphas = [], [], []
    for rec in records:
        b, a = dynamics.sensor_tf(rec.sample_time_s)
        prob = Problem.from_records([rec])
        st = prob.steps[0]
        prob.set_rows(resolved_for(tau / rec.sample_time_s, len(st)))
        A = prob.weight[:, None] * np.column_stack([prob.level_columns(), prob.step_columns(b, a)])
        coef, *_ = np.linalg.lstsq(A, prob.weight * prob.y, rcond=None)
        preds.append(prob.full_outputs(b, a, coef[:1], coef[1:])[0])
        steps.append(st)
        alphas.append(coef[1:])
    return preds, steps, np.concatenate(alphas)
