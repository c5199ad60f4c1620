"""The residual rows of a step fit: the steps found, the transient windows, block means of the settled parts.

A long step train is tens of thousands of settled samples per step that inform only the level.  The
fit therefore works on "rows": every sample of the first ``resolved`` samples after each step (the
transient, RESOLVED_TIME_CONSTANTS slowest time constants of an estimate: first the 63 % rise time of
the step responses averaged over all steps, widened and refined again when the fitted slowest pole is
slower), and means over blocks of the rest whose length grows with the time since the step
(BLOCK_GROWTH of it, at most MAX_BLOCK samples).  The blocks cover the whole record, and the model is
averaged over each block exactly like the data (from the cumulative sum of its step response,
:func:`block_step_columns`), so the compression is an exact linear map of data and model: no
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
from piezo_ident.identify.dynamics.numdiff import finite_differences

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
def block_step_columns(row_a, row_b, rec_rows, inc_pos, inc_val, inc_col, rec_incs, n_cols, dev_cumsum, final_value):
    """Block means of shifted, scaled unit-step responses: the model's step columns on the fitted rows.

    For each record ``r`` (its rows ``rec_rows[r]:rec_rows[r + 1]``, its increments
    ``rec_incs[r]:rec_incs[r + 1]``, positions within the record):
    ``out[row, c] = mean over k in [row_a[row], row_b[row]) of sum_q val_q s(k - pos_q)`` for the increments
    ``q`` of column ``c``, with ``s(l) = final_value + dev(l)`` (0 for ``l < 0``), ``dev`` known through
    ``dev_cumsum[m] = sum_{l < m} dev(l)`` and zero beyond its length.  All records in one call: a window
    problem has one record per step.
    """
    n_dev = dev_cumsum.size - 1
    out = np.zeros((row_a.size, n_cols))
    for rec in range(rec_rows.size - 1):
        r0, r1 = rec_rows[rec], rec_rows[rec + 1]
        ra, rb = row_a[r0:r1], row_b[r0:r1]
        for q in range(rec_incs[rec], rec_incs[rec + 1]):
            p, v, c = inc_pos[q], inc_val[q], inc_col[q]
            # rows are in time order: skip those that end before the increment ...
            for r in range(np.searchsorted(rb, p, side="right"), r1 - r0):
                lo = ra[r] - p
                if lo >= n_dev:
                    # ... and past the computed response it is at its final value (here and in every later row)
                    for rr in range(r, r1 - r0):
                        out[r0 + rr, c] += v * final_value
                    break
                hi = rb[r] - p
                if lo < 0:
                    lo = 0
                hc = hi if hi < n_dev else n_dev
                out[r0 + r, c] += v * ((hi - lo) * final_value + dev_cumsum[hc] - dev_cumsum[lo]) / (rb[r] - ra[r])
    return out


def step_response_cumsum(b, a, n_max: int, first_length: int = 4096) -> tuple[np.ndarray, float]:
    """``(cumsum of s - s_final with a leading 0, s_final)`` of the unit-step response of ``b/a``.

    Computed until the response has settled to RESPONSE_SETTLED_RTOL over the last quarter of the
    computed length (then the rest is its final value), or for all ``n_max`` samples.
    """
    from scipy.signal import lfilter

    final = float(np.sum(b) / np.sum(a))
    length = int(min(n_max, first_length))
    while True:
        s = lfilter(b, a, np.ones(length))
        if length >= n_max:
            break
        tail = s[-max(length // 4, 16):]
        if np.max(np.abs(tail - final)) <= RESPONSE_SETTLED_RTOL * max(1.0, float(np.max(np.abs(s)))):
            break
        length = int(min(n_max, 4 * length))
    return np.concatenate([[0.0], np.cumsum(s - final)]), final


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
    last_columns: tuple = None  # (key, columns) of the last parameters the model was evaluated at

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
        bounds = np.cumsum([0] + [inc[0].size for inc in self.increments])
        self.stacked = (np.concatenate(self.row_a), np.concatenate(self.row_b),
                        np.array([0] + [sl.stop for sl in self.row_slices], dtype=np.int64),
                        *(np.concatenate([inc[k] for inc in self.increments]) for k in range(3)),
                        bounds.astype(np.int64))
        self.last_columns = None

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
        return block_step_columns(*self.stacked, self.n_steps, dev, final)

    def columns_at(self, theta: np.ndarray, lay) -> np.ndarray:
        """:meth:`step_columns` of the parameters ``theta``; the last ones are kept (the optimiser asks for the
        Jacobian where it has just evaluated the residual)."""
        key = (id(lay), theta.tobytes())
        if self.last_columns is not None and self.last_columns[0] == key:
            return self.last_columns[1]
        columns = self.step_columns(*lay.sensor_tf(theta, self.sample_time_s))
        self.last_columns = (key, columns)
        return columns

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
        if columns is None:
            columns = self.columns_at(theta, lay)
        y0 = theta[lay.y0_slice]
        out = columns @ theta[lay.alpha_slice]
        for r, sl in enumerate(self.row_slices):
            out[sl] += y0[r]
        return out

    def residual(self, theta: np.ndarray, lay) -> np.ndarray:
        """Weighted residual on the fitted rows: what the least squares minimise."""
        return self.weight * (self.model(theta, lay) - self.y)

    def jacobian(self, theta: np.ndarray, lay, central: bool = False) -> np.ndarray:
        """d residual / d theta: exact for the levels and amplitudes, finite differences for D(s)."""
        jac = np.zeros((self.n_rows, lay.size))
        columns = self.columns_at(theta, lay)
        jac[:, lay.y0_slice] = self.weight[:, None] * self.level_columns()
        jac[:, lay.alpha_slice] = self.weight[:, None] * columns
        base = None if central else self.model(theta, lay, columns)
        jac[:, : lay.n_dyn] = finite_differences(lambda t: self.model(t, lay), theta, range(lay.n_dyn),
                                                 central=central, base=base)
        jac[:, : lay.n_dyn] *= self.weight[:, None]
        return jac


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
