"""Fit D(s) (zeros, poles, D(0) = 1) and the static gain K to step recordings.

The model of a step recording (paper eq. 7 with the static hysteresis
folded into K, section IV-B)::

    m_k = y0 + sum_j alpha_j * (D w_j)_k + noise,     alpha_j = K_j * dU_j

where ``w_j`` is the normalised j-th input step (0 before it, 1 after it)
and ``D w`` is D(s) sampled exactly as the project's sensor sees it: ZOH
input, sensor read *before* the new input (``b[0] = 0``; the same model as
:meth:`piezo_ident.models.dynamics.Dynamics.sensor_tf`, computed in the inner loop by
:func:`_sensor_tf_x`).  On the fitted rows ``D w`` comes from the cumulative
unit-step response (:func:`_block_step_columns`); on every sample from
``scipy.signal.lfilter``.

Parametrisation (D(0) = 1 and stability by construction)::

    D(s) = n(x) / d(x),  x = s / omega_ref,
    n(x) = 1 + c_1 x + ... + c_m x^m                  (any sign: non-minimum-phase zeros allowed)
    d(x) = prod_quadratic (1 + e^(ta - tb) x + e^(-tb) x^2) * [1 + e^(-t) x]

i.e. quadratic factors ``s^2 + a1 s + a0`` with ``a1 = omega_ref e^ta > 0``
and ``a0 = omega_ref^2 e^tb > 0`` (stable; real or complex pairs, and the
optimiser moves freely between them), plus one real pole ``-omega_ref e^t``
for an odd number of poles.  Since ``n(0) = d(0) = 1``, D(0) = 1 exactly.

Estimation: several starts (a Steiglitz-McBride output-error estimate in
discrete time mapped to continuous-time poles through the matrix logarithm
``p = ln(z) / T``, a first/second-order guess from the rise time and the
overshoot, and a grid of log-spaced poles), each with the numerator and the
levels solved by linear least squares for its poles; the best few are
refined by ``scipy.optimize.least_squares`` on the output error of all
parameters jointly, and the best result is kept.

Long step trains: the optimiser does not see every sample.  It fits "rows":
every sample of a transient window after each step (12 times a low
estimate of the slowest time constant, the 63 % rise time of the step
responses averaged over all steps; widened and refined again when the
fitted slowest pole is slower; 200 to 5000 samples), and means over blocks of
the settled rest (block length 10 % of the time since the step, at most
1024 samples), weighted by the square root of the block length.  The blocks
cover every sample and the model is block-averaged exactly like the data
(from the cumulative sum of its step response), so this is an exact linear
map of data and model, not an approximation of the model: only the
within-block detail of the settled parts is dropped, which carries no
information on D(s) once the transient has decayed.  A 1e6-sample record of
50 steps becomes about 2e4 rows.

Statistics: the fit percentage, the residual RMS and the noise estimate are
computed on every sample (the model is simulated over the whole record
after the fit).  Standard deviations come from ``s^2 (J^T J)^-1`` at the
optimum, with ``J`` on the fitted rows and ``s^2`` the larger of
``RSS / (rows - parameters)`` on those rows and of the same on all samples;
with white noise this is the all-sample covariance (a block mean of n
samples has variance sigma^2 / n, its weight sqrt(n) restores it), and when
block means scatter more than white noise implies (drift, coloured noise)
the rows' ``s^2`` grows with them instead of the result being over-confident.  Propagated
to the roots to first order.
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from piezo_ident.models.dynamics import Dynamics
from piezo_ident.errors import FitError, InputError, NotFittedError, PiezoIdentWarning
from piezo_ident.identify.steps import estimate_noise_std, estimate_quantum, find_steps, step_increments


class OrdersNotSupported(FitError):
    """The data cannot carry the orders asked for (too few samples, a pole faster than the sample time)."""


#: a root whose standard deviation exceeds this fraction of its magnitude is reported as poorly determined
POORLY_DETERMINED_REL_STD = 0.5
#: a step response that is farther than this from its final value at the end of its segment has not settled
SETTLED_TOLERANCE = 0.02
#: steps smaller than this many noise standard deviations are refused; below WARN_SNR they are warned about
MIN_SNR = 5.0
WARN_SNR = 20.0
#: a pole with |p| T above this decays within one sample: the data cannot show it
MAX_POLE_TIMES_TS = 4.0
#: informative samples (after the first step) needed per parameter
SAMPLES_PER_PARAMETER = 5
#: a residual RMS above this multiple of the baseline's noise means D(s) does not describe the step
#: (with a 20-sample baseline, white noise alone exceeds 2x with a probability of about 3e-4)
MISFIT_NOISE_RATIO = 2.0
#: higher orders a direct path's default 2/2 fit is compared with (the lower ones show as poorly determined roots)
HIGHER_ORDER_CANDIDATES = ((0, 3), (1, 3))
#: a BIC this much lower is very strong evidence for the other order (Kass and Raftery, 1995)
BIC_MARGIN = 10.0
#: the higher-order check fits its candidates on at most this many samples (the first steps of a long
#: step train): 49 steps of 1e6 samples took 21 s for a check whose verdict a few steps already give
HIGHER_ORDER_CHECK_SAMPLES = 100_000
#: candidate orders (zeros, poles) for a coupling path when none are given
COUPLING_ORDER_CANDIDATES = ((0, 1), (0, 2), (1, 2), (2, 2))


@dataclass(frozen=True)
class StepRecord:
    """Input and measured output of one step recording.

    Parameters
    ----------
    input_v : ndarray, shape (N,)
        Input voltage in V.
    output_um : ndarray, shape (N,)
        Measured output in µm.
    sample_time_s : float
        Sample time in s.
    source : str
        Where the data came from, for messages and provenance.
    start_time_s : float
        Time of the first sample in s.
    """

    input_v: np.ndarray
    output_um: np.ndarray
    sample_time_s: float
    source: str = "array"
    start_time_s: float = 0.0


def as_step_records(data, sample_time_s: float | None = None) -> list[StepRecord]:
    """Normalise the accepted data forms to a list of :class:`StepRecord`.

    Parameters
    ----------
    data : AxisData, StepRecord, tuple ``(input_v, output_um[, sample_time_s])``, or a list of these
    sample_time_s : float, optional
        For tuples without a sample time.

    Raises
    ------
    InputError
        Unusable data, or recordings with different sample times.
    """
    if isinstance(data, (StepRecord, tuple)) or hasattr(data, "input_v"):
        data = [data]
    records = []
    for i, item in enumerate(list(data)):
        if isinstance(item, StepRecord):
            rec = item
        elif hasattr(item, "input_v") and hasattr(item, "output_um"):
            t = getattr(item, "time_s", None)
            rec = StepRecord(np.asarray(item.input_v, float), np.asarray(item.output_um, float),
                             float(item.sample_time_s), str(getattr(item, "source", f"recording {i + 1}")),
                             float(t[0]) if t is not None and len(t) else 0.0)
        elif isinstance(item, tuple) and len(item) in (2, 3):
            ts = item[2] if len(item) == 3 else sample_time_s
            if ts is None:
                raise InputError("give the sample time of array data (sample_time_s=...)")
            rec = StepRecord(np.asarray(item[0], float).ravel(), np.asarray(item[1], float).ravel(), float(ts),
                             f"array {i + 1}")
        else:
            raise InputError(f"cannot fit dynamics to {type(item).__name__}: give AxisData, StepRecord or (u, y) arrays")
        if not (np.isfinite(rec.sample_time_s) and rec.sample_time_s > 0):
            raise InputError(f"Recording {rec.source}: the sample time must be positive, not {rec.sample_time_s}")
        if rec.input_v.shape != rec.output_um.shape or rec.input_v.ndim != 1:
            raise InputError(f"Recording {rec.source}: input and output must be 1-D arrays of one length")
        if not (np.all(np.isfinite(rec.input_v)) and np.all(np.isfinite(rec.output_um))):
            raise InputError(f"Recording {rec.source}: the data contain NaN or infinite values")
        records.append(rec)
    if not records:
        raise InputError("no recording to fit")
    ts0 = records[0].sample_time_s
    for rec in records[1:]:
        if abs(rec.sample_time_s - ts0) > 0.01 * ts0:
            raise InputError(f"Recording {rec.source} has sample time {rec.sample_time_s:g} s but {records[0].source} has "
                             f"{ts0:g} s; fit recordings of one sample time together")
    return records


@dataclass(frozen=True)
class RootUncertainty:
    """A zero or pole with the standard deviations of its real and imaginary parts (rad/s)."""

    value: complex
    std_re: float
    std_im: float

    @property
    def relative_std(self) -> float:
        return float(np.hypot(self.std_re, self.std_im) / max(abs(self.value), 1e-300))

    def to_list(self) -> list[float]:
        return [float(self.std_re), float(self.std_im)]


@dataclass(frozen=True)
class FitMetrics:
    """What tfest/compare users read: fit percentage, residual RMS, sizes.

    ``fit_percent``, ``residual_rms_um`` and ``n_samples`` are over every sample of the records;
    ``n_rows_fitted`` is the number of rows the optimiser and the covariance used (each transient
    sample, block means of the settled parts), ``resolved_samples_per_step`` how many samples after
    each step were kept one by one.
    """

    fit_percent: float
    residual_rms_um: float
    n_samples: int
    n_parameters: int
    per_record_fit_percent: list = field(default_factory=list)
    n_rows_fitted: int = 0
    resolved_samples_per_step: int = 0

    def to_dict(self) -> dict:
        return {"fit_percent": self.fit_percent, "residual_rms_um": self.residual_rms_um,
                "n_samples": self.n_samples, "n_parameters": self.n_parameters,
                "per_record_fit_percent": list(self.per_record_fit_percent),
                "n_rows_fitted": self.n_rows_fitted, "resolved_samples_per_step": self.resolved_samples_per_step}


def _fit_percent(y: np.ndarray, r: np.ndarray) -> float:
    dev = np.linalg.norm(y - np.mean(y))
    return float(100.0 * (1.0 - np.linalg.norm(r) / dev)) if dev > 0 else float("nan")


# --------------------------------------------------------------------------- parametrisation


class _Layout:
    """Map between the parameter vector and D(s), baselines and step amplitudes."""

    def __init__(self, n_zeros: int, n_poles: int, omega_ref: float, n_records: int, n_steps: int):
        self.nz, self.np_ = n_zeros, n_poles
        self.n_quad, self.n_lin = n_poles // 2, n_poles % 2
        self.omega = float(omega_ref)
        self.n_records, self.n_steps = n_records, n_steps
        self.n_dyn = n_poles + n_zeros
        self.size = self.n_dyn + n_records + n_steps
        self.lo_den = np.full(n_poles, -np.inf)     # pole-parameter range, enforced by clipping
        self.hi_den = np.full(n_poles, np.inf)

    # slices of the parameter vector
    @property
    def den_slice(self):
        return slice(0, self.np_)

    @property
    def num_slice(self):
        return slice(self.np_, self.n_dyn)

    @property
    def y0_slice(self):
        return slice(self.n_dyn, self.n_dyn + self.n_records)

    @property
    def alpha_slice(self):
        return slice(self.n_dyn + self.n_records, self.size)

    def den_x(self, td: np.ndarray) -> np.ndarray:
        """d(x), descending powers of x, d(0) = 1."""
        d = np.array([1.0])
        for q in range(self.n_quad):
            ta, tb = td[2 * q], td[2 * q + 1]
            d = np.polymul(d, [np.exp(-tb), np.exp(ta - tb), 1.0])
        if self.n_lin:
            d = np.polymul(d, [np.exp(-td[-1]), 1.0])
        return d

    def num_x(self, c: np.ndarray) -> np.ndarray:
        """n(x), descending powers of x, n(0) = 1."""
        return np.concatenate([np.asarray(c, float)[::-1], [1.0]])

    def x_to_s(self, p: np.ndarray) -> np.ndarray:
        m = p.size - 1
        return p * self.omega ** -np.arange(m, -1, -1, dtype=float)

    def tf_s(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` in descending powers of s, den monic."""
        den = self.x_to_s(self.den_x(theta[self.den_slice]))
        num = self.x_to_s(self.num_x(theta[self.num_slice]))
        return num / den[0], den / den[0]

    def sensor_tf(self, theta: np.ndarray, sample_time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The sampled sensor model ``(b, a)`` of D for these parameters."""
        td = np.clip(theta[self.den_slice], self.lo_den, self.hi_den)
        return _sensor_tf_x(self.num_x(theta[self.num_slice]), self.den_x(td), self.omega, sample_time_s,
                            self.poles(td))

    def poles(self, td: np.ndarray) -> np.ndarray:
        out = []
        for q in range(self.n_quad):
            a1 = self.omega * np.exp(td[2 * q])
            a0 = self.omega**2 * np.exp(td[2 * q + 1])
            disc = a1 * a1 - 4.0 * a0
            if disc >= 0:
                sq = np.sqrt(disc)
                # numerically stable pair: the large one from the formula, the small one from a0
                big = -(a1 + sq) / 2.0
                out += [complex(big), complex(a0 / big)]
            else:
                im = np.sqrt(-disc) / 2.0
                out += [complex(-a1 / 2.0, im), complex(-a1 / 2.0, -im)]
        if self.n_lin:
            out.append(complex(-self.omega * np.exp(td[-1])))
        return np.array(out, dtype=complex)

    def theta_den_from_poles(self, poles) -> np.ndarray | None:
        """Parameters of d for the given poles (conjugate-closed, stable), paired into factors."""
        p = np.asarray(poles, dtype=complex)
        if p.size != self.np_ or np.any(p.real >= 0):
            return None
        cplx = [z for z in p if z.imag > 1e-12 * abs(z)]
        reals = sorted([z.real for z in p if abs(z.imag) <= 1e-12 * abs(z)], key=abs)
        factors = [(-2.0 * z.real, abs(z) ** 2) for z in cplx]
        if len(factors) > self.n_quad:
            return None
        lin = None
        if self.n_lin:
            # leave the fastest real pole alone in the first-order factor
            if not reals:
                return None
            lin = -reals.pop()
        while len(factors) < self.n_quad:
            r1, r2 = reals.pop(0), reals.pop(0)
            factors.append((-(r1 + r2), r1 * r2))
        td = []
        for a1, a0 in factors:
            td += [np.log(a1 / self.omega), np.log(a0 / self.omega**2)]
        if lin is not None:
            td.append(np.log(lin / self.omega))
        return np.array(td, dtype=float)


@njit(cache=True, nogil=True)
def _expm_small(m):
    """exp(m) for a small dense matrix: Taylor series of order 18 after scaling to norm 1/4, then squaring.

    Compiled and free of LAPACK calls: a BLAS-threaded matrix exponential of a 4x4 matrix
    costs milliseconds on a loaded machine, this one microseconds.
    """
    n = m.shape[0]
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += abs(m[i, j])
        norm = max(norm, row)
    squarings = 0
    if norm > 0.25:
        squarings = int(np.ceil(np.log2(norm / 0.25)))
    a = m / (2.0 ** squarings)
    e = np.eye(n)
    term = np.eye(n)
    for k in range(1, 19):
        term = (term @ a) / k
        e = e + term
    for _ in range(squarings):
        e = e @ e
    return e


def _sensor_tf_x(num_x: np.ndarray, den_x: np.ndarray, omega: float, sample_time_s: float,
                 poles: np.ndarray | None = None):
    """Sensor model ``(b, a)`` of ``n(x)/d(x)``, ``x = s/omega`` (same as :func:`piezo_ident.models.dynamics.sensor_tf_coefficients`).

    The controllable canonical form in the scaled variable keeps the matrix
    exponential well conditioned; ``a = prod(1 - exp(p T) z^-1)`` and
    ``b = (a * h)[:n + 2]`` from the first ``n + 2`` samples ``h`` of the
    sensor's impulse response, exactly.
    """
    den = np.asarray(den_x, float) / den_x[0]
    num = np.asarray(num_x, float) / den_x[0]
    n = den.size - 1
    num = np.concatenate([np.zeros(n + 1 - num.size), num])
    d_ff = num[0]
    c = num[1:] - d_ff * den[1:]
    m = np.zeros((n + 1, n + 1))
    m[0, :n] = -den[1:]
    m[1:n, : n - 1] += np.eye(n - 1)
    m[0, n] = 1.0
    e = _expm_small(m * (omega * sample_time_s))
    phi, gam = e[:n, :n], e[:n, n]
    h = np.zeros(n + 2)
    x = gam.copy()
    h[1] = float(np.sum(c * x)) + d_ff
    for k in range(2, n + 2):
        x = phi @ x
        h[k] = float(np.sum(c * x))
    if poles is None:
        poles = np.roots(den) * omega
    a = np.real(np.poly(np.exp(np.asarray(poles) * sample_time_s)))
    b = np.convolve(a, h)[: n + 2]
    b[0] = 0.0
    return b, a


# --------------------------------------------------------------------------- the fitter


# --------------------------------------------------------------------------- compressed rows
#
# A long step train is tens of thousands of settled samples per step that inform only the level.  The
# fit therefore works on "rows": every sample of the first `resolved` samples after each step (the
# transient, RESOLVED_TIME_CONSTANTS slowest time constants of a first estimate), and means over blocks
# of the rest whose length grows with the time since the step (BLOCK_GROWTH of it, at most MAX_BLOCK
# samples).  The blocks cover the whole record, and the model is averaged over each block exactly like
# the data (from the cumulative sum of its step response), so the compression is an exact linear map of
# data and model: no approximation of the model, only the within-block detail of the settled tail is
# dropped.  A block mean of n samples is weighted by sqrt(n), which keeps its information on the level
# (white noise: variance sigma^2 / n).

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
def _block_step_columns(row_a, row_b, inc_pos, inc_val, inc_col, n_cols, dev_cumsum, final_value):
    """Block means of shifted, scaled unit-step responses: the model's step columns on the fitted rows.

    ``out[r, c] = mean over k in [row_a[r], row_b[r]) of sum_q val_q s(k - pos_q)`` for the increments
    ``q`` of column ``c``, with ``s(l) = final_value + dev(l)`` (0 for ``l < 0``), ``dev`` known through
    ``dev_cumsum[m] = sum_{l < m} dev(l)`` and zero beyond its length.
    """
    m_rows = row_a.size
    n_dev = dev_cumsum.size - 1
    out = np.zeros((m_rows, n_cols))
    for q in range(inc_pos.size):
        p, v, c = inc_pos[q], inc_val[q], inc_col[q]
        # rows are in time order: skip those that end before the increment ...
        for r in range(np.searchsorted(row_b, p, side="right"), m_rows):
            lo = row_a[r] - p
            if lo >= n_dev:
                # ... and past the computed response it is at its final value (here and in every later row)
                for rr in range(r, m_rows):
                    out[rr, c] += v * final_value
                break
            hi = row_b[r] - p
            if lo < 0:
                lo = 0
            hc = hi if hi < n_dev else n_dev
            out[r, c] += v * ((hi - lo) * final_value + dev_cumsum[hc] - dev_cumsum[lo]) / (row_b[r] - row_a[r])
    return out


def _step_response_cumsum(b, a, n_max: int, first_length: int = 4096) -> tuple[np.ndarray, float]:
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


def _row_blocks(n: int, step_starts, resolved: int) -> np.ndarray:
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
class _Problem:
    """The step records and the fitted rows (see the comment above :data:`RESOLVED_TIME_CONSTANTS`)."""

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

    @classmethod
    def from_records(cls, records: list) -> "_Problem":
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

    def set_rows(self, resolved: int) -> None:
        """(Re)build the fitted rows with ``resolved`` samples kept one by one after each step."""
        self.resolved = int(resolved)
        self.row_a, self.row_b, self.row_slices = [], [], []
        ys, ws, start = [], [], 0
        for rec, st in zip(self.records, self.steps):
            edges = _row_blocks(rec.output_um.size, [s.start_index for s in st], self.resolved)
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

    def transient_windows(self) -> tuple["_Problem", list[int]]:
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
        out = _Problem(records, steps, incs, offsets, self.sample_time_s)
        out.set_rows(self.resolved)
        return out, first

    def step_columns(self, b, a) -> np.ndarray:
        """(n_rows, n_steps): block means of each normalised step input filtered by ``b/a``."""
        dev, final = _step_response_cumsum(b, a, self.n_max)
        if len(self.records) == 1:
            pos, val, col = self.increments[0]
            return _block_step_columns(self.row_a[0], self.row_b[0], pos, val, col, self.n_steps, dev, final)
        out = np.zeros((self.n_rows, self.n_steps))
        for r, (pos, val, col) in enumerate(self.increments):
            out[self.row_slices[r]] = _block_step_columns(self.row_a[r], self.row_b[r], pos, val, col,
                                                          self.n_steps, dev, final)
        return out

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


def _tau_samples(poles, sample_time_s: float) -> float:
    """Slowest decay time constant of the poles, in samples."""
    p = np.asarray(poles, dtype=complex)
    if p.size == 0:
        return 0.0
    return float(1.0 / max(np.min(np.abs(p.real)), 1e-300) / sample_time_s)


def _rough_tau_samples(prob: "_Problem") -> float:
    """63 % rise time in samples of the normalised step responses averaged over all steps.

    A low estimate of the slowest time constant (an oscillation or a creep decays after it), from
    data averaged over the steps so that noise on small steps does not fake an overshoot.  Low is
    the safe side: :meth:`StepFit.fit` widens the transient window when the fit is slower.
    """
    length = min(s.segment_end - s.start_index for st in prob.steps for s in st)
    mean = np.zeros(length)
    for rec, st in zip(prob.records, prob.steps):
        for s in st:
            mean += (rec.output_um[s.start_index: s.start_index + length] - s.baseline_um) / s.delta_um
    mean /= prob.n_steps
    above = np.flatnonzero(mean >= 0.632)
    return float(above[0] + 1) if above.size else float(length)


def _resolved_for(tau_samples: float, n_steps: int) -> int:
    cap = max(MIN_RESOLVED, min(MAX_RESOLVED, RESOLVED_ROW_BUDGET // max(n_steps, 1)))
    return int(np.clip(np.ceil(RESOLVED_TIME_CONSTANTS * tau_samples), MIN_RESOLVED, cap))


class StepFit:
    """Output-error fit of D(s) with D(0) = 1 and of the static gain K to step recordings.

    Parameters
    ----------
    n_zeros, n_poles : int
        Orders of D(s) (paper eq. 8: 2 and 2).  ``n_zeros <= n_poles``.
    n_starts : int
        How many of the best starting points are refined by nonlinear least squares.
    max_nfev : int
        Function-evaluation budget of each refinement.

    Attributes
    ----------
    dynamics_ : Dynamics
        The fitted D(s); D(0) = 1 exactly by construction.
    static_gain_ : float
        K in µm/V: the least-squares slope ``Σ α_j ΔU_j / Σ ΔU_j²`` of the fitted step amplitudes
        against the input steps (one step: α / ΔU).
    static_gain_std_ : float
    static_gain_data_ : float
        K read directly from the data: settled mean after minus baseline mean of each step, same
        weighting.
    metrics_ : FitMetrics
    zeros_std_, poles_std_ : list of RootUncertainty
    roots_covariance_ : dict
        Joint covariance of the roots' real and imaginary parts (``parameters``, ``matrix``),
        written to ``uncertainty.covariance``; ``synth-imc`` propagates it to the frequency response.
    gain_std_ : float
        Standard deviation of the high-frequency gain ``k`` of D(s).
    noise_std_um_, quantum_um_ : float
        Sensor noise (before quantisation, from the residual with the quantisation variance
        q²/12 removed; from the baseline when ``misfit_`` is set) and quantisation step
        (smallest gap between output levels).
    misfit_ : str or None
        Set (and warned) when the residual RMS exceeds ``MISFIT_NOISE_RATIO`` times the
        baseline's noise: the model structure does not describe the step.
    noise_std_baseline_um_ : float
        Sensor noise estimated from the baseline before the first step (used for the
        step-size check before fitting).
    steps_ : list of list of Step
        The steps found, per recording.
    sample_time_s_ : float
    sources_ : list of str
    poorly_determined_ : list of str
        Roots whose relative standard deviation exceeds 50 % (a warning was issued).
    unsettled_ : list of str
        Steps that did not settle inside their record (a warning was issued).

    References
    ----------
    Paper section IV-B and eq. 7-8 (D identified from the raw step response).
    """

    def __init__(self, n_zeros: int = 2, n_poles: int = 2, *, n_starts: int = 4, max_nfev: int = 400):
        self.n_zeros = n_zeros
        self.n_poles = n_poles
        self.n_starts = n_starts
        self.max_nfev = max_nfev

    # ------------------------------------------------------------------ public

    def fit(self, data, sample_time_s: float | None = None) -> "StepFit":
        """Fit the model to one or several step recordings.

        Parameters
        ----------
        data : AxisData, StepRecord, ``(input_v, output_um[, sample_time_s])``, or a list of them
            Input in V, output in µm.  All recordings share D(s); each has its own baseline
            and each step its own amplitude.
        sample_time_s : float, optional
            Sample time for array data without one.

        Returns
        -------
        StepFit
            self.

        Raises
        ------
        InputError
            No step, no baseline, a step too small against the noise, unusable arrays.
        FitError
            Orders the data cannot support (more parameters than informative samples,
            a pole faster than the sample time resolves), or no converged fit.

        Notes
        -----
        The optimiser and the covariance work on compressed rows (module docstring): every
        sample of each step's transient window, and sqrt(n)-weighted means of n-sample blocks of
        the settled parts, ``metrics_.n_rows_fitted`` rows in all.  The covariance is
        ``s^2 (J^T J)^-1`` with ``J`` on those rows and ``s^2`` the larger of the residual variance
        on those rows and on all samples.  ``metrics_`` (fit %, residual RMS, ``n_samples``),
        ``noise_std_um_`` and ``predictions_`` are over every sample of the records.
        """
        nz, npl = int(self.n_zeros), int(self.n_poles)
        if npl < 1:
            raise InputError(f"D(s) needs at least one pole, not {npl}")
        if nz < 0:
            raise InputError(f"the number of zeros cannot be negative ({nz})")
        if nz > npl:
            raise InputError(f"{nz} zeros and {npl} poles: D(s) must be proper (no more zeros than poles)")
        prob = self._problem(as_step_records(data, sample_time_s))
        ts = prob.sample_time_s
        n_steps = prob.n_steps
        omega_lo, omega_hi = self._omega_range(prob)
        omega_ref = float(np.sqrt(omega_lo * omega_hi))
        lay = _Layout(nz, npl, omega_ref, len(prob.records), n_steps)
        informative = sum(rec.input_v.size - st[0].start_index for rec, st in zip(prob.records, prob.steps))
        if informative < SAMPLES_PER_PARAMETER * lay.size:
            raise OrdersNotSupported(
                f"the data cannot support {nz} zeros and {npl} poles: {lay.size} parameters but only "
                f"{informative} samples after the steps (at least {SAMPLES_PER_PARAMETER} per parameter); "
                "record longer steps or lower the orders"
            )
        lo, hi = self._bounds(lay, omega_lo, omega_hi)
        lay.lo_den, lay.hi_den = lo[:npl], hi[:npl]
        alpha0 = np.array([s.delta_um for st in prob.steps for s in st])
        prob.set_rows(_resolved_for(_rough_tau_samples(prob), n_steps))

        # --- starts: poles from several guesses, numerator and levels by linear least squares
        candidates = []
        windows, first_piece = prob.transient_windows()
        for poles in self._start_poles(windows, lay, omega_lo, omega_hi, alpha0):
            td = lay.theta_den_from_poles(poles)
            if td is None:
                continue
            td = np.clip(td, lo[: npl] + 1e-9, hi[: npl] - 1e-9)
            start = self._linear_start(windows, first_piece, lay, td, alpha0)
            if start is not None:
                candidates.append(start)
        if not candidates:
            raise FitError("no usable starting point for the dynamic fit")
        candidates.sort(key=lambda c: c[0])
        chosen = []
        for cost, theta in candidates:
            if all(np.max(np.abs(theta[: npl] - t[: npl])) > 0.05 for _, t in chosen):
                chosen.append((cost, theta))
            if len(chosen) >= self.n_starts:
                break

        best = self._refine([theta for _, theta in chosen], prob, lay, lo, hi)
        if best is None:
            raise FitError("the output-error refinement of D(s) failed from every starting point")
        # the rows were chosen from a rough time constant; if the fit is slower, resolve more and refine
        resolved = _resolved_for(_tau_samples(lay.poles(np.clip(best.x[:npl], lo[:npl], hi[:npl])), ts), n_steps)
        if resolved > prob.resolved:
            prob.set_rows(resolved)
            again = self._refine([best.x], prob, lay, lo, hi)
            if again is None:
                raise FitError("the output-error refinement of D(s) failed on the longer transient window")
            best = again
        theta = best.x.copy()
        theta[:npl] = np.clip(theta[:npl], lo[:npl], hi[:npl])
        self._finish(prob, lay, theta)
        return self

    def _refine(self, starts, prob, lay, lo, hi):
        """Nonlinear least squares from each start until two agree; the best result (or None)."""
        from scipy.optimize import least_squares

        best, agreed = None, 0
        for theta in starts:
            if agreed >= 2:    # two starts reached the same optimum: it is not a local accident
                break
            theta = np.clip(theta, lo + 1e-9, hi - 1e-9)
            try:
                # Levenberg-Marquardt (MINPACK): its QR needs no threaded LAPACK, which matters for
                # records of many steps; the pole range is kept by clipping inside the model
                res = least_squares(self._residual, theta, jac=self._jacobian, args=(prob, lay), x_scale="jac",
                                    method="lm", max_nfev=self.max_nfev, xtol=1e-10, ftol=1e-10, gtol=1e-10)
            except (ValueError, np.linalg.LinAlgError, FloatingPointError):
                continue
            if not np.all(np.isfinite(res.fun)):
                continue
            if best is not None and abs(res.cost - best.cost) <= 1e-7 * best.cost:
                agreed = max(agreed, 1) + 1
            if best is None or res.cost < best.cost - 1e-7 * best.cost:
                best, agreed = res, 1
        return best

    def predict(self, data, sample_time_s: float | None = None) -> list[np.ndarray]:
        """Model outputs (µm) for recordings, with baselines and step amplitudes re-fitted linearly.

        Parameters
        ----------
        data : as in :meth:`fit`

        Returns
        -------
        list of ndarray
            One prediction per recording.
        """
        return self._linear_refit(as_step_records(data, sample_time_s))[0]

    def validate(self, data, sample_time_s: float | None = None) -> dict:
        """Fit metrics of the fitted D(s) on other recordings.

        D(s) is kept; each recording's baseline and each step's amplitude are re-estimated by
        linear least squares (the static gain of a PI hysteresis depends on the step, paper
        section IV-B), so the metrics measure the shape of the response.

        Returns
        -------
        dict
            ``fit_percent``, ``residual_rms_um``, ``n_samples``, ``per_record_fit_percent``,
            ``static_gain`` (from the re-fitted amplitudes), ``static_gain_data``, ``steps``,
            ``source``.
        """
        self._check_fitted()
        records = as_step_records(data, sample_time_s)
        preds, steps, alphas = self._linear_refit(records)
        ys = np.concatenate([r.output_um for r in records])
        res = np.concatenate([p - r.output_um for p, r in zip(preds, records)])
        du = np.array([s.delta_v for st in steps for s in st])
        return {
            "fit_percent": self._overall_fit(records, preds),
            "residual_rms_um": float(np.sqrt(np.mean(res**2))),
            "n_samples": int(ys.size),
            "per_record_fit_percent": [_fit_percent(r.output_um, p - r.output_um) for p, r in zip(preds, records)],
            "static_gain": float(alphas @ du / (du @ du)),
            "static_gain_data": float(np.array([s.delta_um for st in steps for s in st]) @ du / (du @ du)),
            "steps": [s.to_dict() for st in steps for s in st],
            "source": [r.source for r in records],
        }

    def bic(self) -> float:
        """Bayesian information criterion ``N ln(RSS / N) + p ln N`` of the fit (for order selection)."""
        self._check_fitted()
        n, p = self.metrics_.n_samples, self.metrics_.n_parameters
        return float(n * np.log(max(self.metrics_.residual_rms_um, 1e-300) ** 2) + p * np.log(n))

    def section(self) -> dict:
        """The ``axes.<axis>.dynamics`` section of MODEL.json (contract section 4, plus provenance)."""
        self._check_fitted()
        d = self.dynamics_.to_dict()
        d.update({
            "static_gain": self.static_gain_,
            "static_gain_std": self.static_gain_std_,
            "static_gain_data": self.static_gain_data_,
            "sample_time": self.sample_time_s_,
            "orders": {"zeros": int(self.n_zeros), "poles": int(self.n_poles)},
            "metrics": self.metrics_.to_dict(),
            "uncertainty": {
                "gain_std": self.gain_std_,
                "zeros_std": [u.to_list() for u in self.zeros_std_],
                "poles_std": [u.to_list() for u in self.poles_std_],
                "poorly_determined": list(self.poorly_determined_),
                "covariance": self.roots_covariance_,
            },
            "noise_std_um": self.noise_std_um_,
            "noise_std_baseline_um": self.noise_std_baseline_um_,
            "quantum_um": self.quantum_um_,
            "steps": [dict(s.to_dict(), source=src) for src, st in zip(self.sources_, self.steps_) for s in st],
            "source": list(self.sources_),
            "method": "output error on the ZOH-sampled model (sensor read before the new input), D(0) = 1 by construction",
        })
        if self.misfit_ is not None:
            d["misfit"] = self.misfit_
        return d

    # ------------------------------------------------------------------ internals

    def _check_fitted(self) -> None:
        if not hasattr(self, "dynamics_"):
            raise NotFittedError("this StepFit is not fitted yet; call fit() first")

    def _problem(self, records: list[StepRecord]) -> _Problem:
        prob = _Problem.from_records(records)
        steps = prob.steps
        q = max(estimate_quantum(r.output_um) for r in records)
        noise = float(np.sqrt(np.mean([estimate_noise_std(r.output_um, st, q) ** 2 for r, st in zip(records, steps)])))
        sigma_eff = max(noise, q / np.sqrt(12.0))
        for rec, st in zip(records, steps):
            for s in st:
                if sigma_eff > 0:
                    snr = abs(s.delta_um) / sigma_eff
                    where = f"Recording {rec.source}: the step at t = {s.time_s:.6g} s changes the output by {s.delta_um:.3g} µm"
                    if snr < MIN_SNR:
                        raise InputError(f"{where}, only {snr:.1f} times the noise std ({sigma_eff:.3g} µm): "
                                         "too small to identify the dynamics")
                    if snr < WARN_SNR:
                        warnings.warn(f"{where}, only {snr:.1f} times the noise std ({sigma_eff:.3g} µm): "
                                      "expect poorly determined zeros and poles", PiezoIdentWarning, stacklevel=3)
                elif s.delta_um == 0:
                    raise InputError(f"Recording {rec.source}: the output does not respond to the step at t = {s.time_s:.6g} s")
        self.noise_std_baseline_um_, self.quantum_um_ = noise, q
        return prob

    @staticmethod
    def _omega_range(prob: _Problem) -> tuple[float, float]:
        ts = prob.sample_time_s
        longest = max((s.segment_end - s.end_index) for st in prob.steps for s in st) * ts
        return 0.1 / longest, 20.0 / ts

    @staticmethod
    def _bounds(lay: _Layout, omega_lo: float, omega_hi: float) -> tuple[np.ndarray, np.ndarray]:
        lo = np.full(lay.size, -np.inf)
        hi = np.full(lay.size, np.inf)
        w = lay.omega
        for q in range(lay.n_quad):
            lo[2 * q], hi[2 * q] = np.log(1e-3 * omega_lo / w), np.log(2 * omega_hi / w)
            lo[2 * q + 1], hi[2 * q + 1] = 2 * np.log(omega_lo / w), 2 * np.log(omega_hi / w)
        if lay.n_lin:
            lo[lay.np_ - 1], hi[lay.np_ - 1] = np.log(omega_lo / w), np.log(omega_hi / w)
        return lo, hi

    @staticmethod
    def _rows_model(prob: _Problem, lay: _Layout, theta: np.ndarray, columns: np.ndarray | None = None) -> np.ndarray:
        """The model on the fitted rows (block means, unweighted)."""
        if columns is None:
            columns = prob.step_columns(*lay.sensor_tf(theta, prob.sample_time_s))
        y0 = theta[lay.y0_slice]
        out = columns @ theta[lay.alpha_slice]
        for r, sl in enumerate(prob.row_slices):
            out[sl] += y0[r]
        return out

    def _residual(self, theta, prob, lay) -> np.ndarray:
        return prob.weight * (self._rows_model(prob, lay, theta) - prob.y)

    def _jacobian(self, theta, prob, lay, central: bool = False) -> np.ndarray:
        jac = np.zeros((prob.n_rows, lay.size))
        columns = prob.step_columns(*lay.sensor_tf(theta, prob.sample_time_s))
        jac[:, lay.y0_slice] = prob.weight[:, None] * prob.level_columns()
        jac[:, lay.alpha_slice] = prob.weight[:, None] * columns
        base = None if central else self._rows_model(prob, lay, theta, columns)
        for i in range(lay.n_dyn):
            h = 1e-6 * max(1.0, abs(theta[i]))
            tp = theta.copy()
            tp[i] += h
            if central:
                tm = theta.copy()
                tm[i] -= h
                jac[:, i] = (self._rows_model(prob, lay, tp) - self._rows_model(prob, lay, tm)) / (2 * h)
            else:
                jac[:, i] = (self._rows_model(prob, lay, tp) - base) / h
        jac[:, : lay.n_dyn] *= prob.weight[:, None]
        return jac

    def _linear_start(self, prob, first_piece, lay, td, alpha0):
        """Numerator and levels by linear least squares for given poles: (cost, theta) or None.

        ``prob`` is the window problem of :meth:`_Problem.transient_windows`; each piece's level is
        projected out (Frisch-Waugh), the level of a record's first piece is its baseline.
        """
        denx = lay.den_x(td)
        poles = lay.poles(td)
        regs = []
        for i in range(lay.nz + 1):
            numx = np.zeros(i + 1)
            numx[0] = 1.0                      # x^i
            b, a = _sensor_tf_x(numx, denx, lay.omega, prob.sample_time_s, poles)
            regs.append(prob.step_columns(b, a) @ alpha0)
        R = np.column_stack(regs)
        if not np.all(np.isfinite(R)):
            return None
        w2 = prob.weight**2
        Rc, yc = R.copy(), prob.y.copy()
        for sl in prob.row_slices:                  # remove each piece's weighted mean
            ws = w2[sl] / np.sum(w2[sl])
            Rc[sl] -= ws @ R[sl]
            yc[sl] -= ws @ prob.y[sl]
        gamma, *_ = np.linalg.lstsq(prob.weight[:, None] * Rc, prob.weight * yc, rcond=None)
        if not abs(gamma[0]) > 1e-12:
            return None
        rest = prob.y - R @ gamma
        levels = np.array([np.sum(w2[sl] * rest[sl]) / np.sum(w2[sl]) for sl in prob.row_slices])
        cost = float(np.sum(w2 * (rest - np.concatenate([np.full(sl.stop - sl.start, lv)
                                                           for sl, lv in zip(prob.row_slices, levels)])) ** 2))
        theta = np.concatenate([td, gamma[1:] / gamma[0], levels[first_piece], gamma[0] * alpha0])
        return cost, theta

    def _start_poles(self, prob, lay, omega_lo, omega_hi, alpha0):
        """Candidate pole sets: Steiglitz-McBride, rise time/overshoot, a log-spaced grid."""
        ts = prob.sample_time_s
        npl = lay.np_
        out = []
        sm = _steiglitz_mcbride_poles(prob, npl, alpha0)
        if sm is not None:
            out.append(_to_continuous(sm, ts, omega_lo, omega_hi))
        rt = _rise_overshoot_poles(prob, npl)
        if rt is not None:
            out.append(rt)
        top = min(omega_hi / 4.0, 3.0 / ts)
        bottom = max(omega_lo * 3.0, 1e-6)
        n_grid = 10 if npl <= 3 else 6
        grid = -np.geomspace(bottom, top, n_grid)
        out += [np.array(c, dtype=complex) for c in itertools.combinations_with_replacement(grid, npl)]
        if npl >= 2:
            for wn in np.geomspace(bottom, top, n_grid):
                for zeta in (0.15, 0.4, 0.7):
                    pair = [complex(-zeta * wn, wn * np.sqrt(1 - zeta**2)), complex(-zeta * wn, -wn * np.sqrt(1 - zeta**2))]
                    rest = [complex(-min(5.0 * wn * (k + 1), top)) for k in range(npl - 2)]
                    out.append(np.array(pair + rest))
        return out

    def _finish(self, prob: _Problem, lay: _Layout, theta: np.ndarray) -> None:
        from scipy.signal import lfilter

        ts = prob.sample_time_s
        poles = lay.poles(theta[lay.den_slice])
        for p in poles:
            if abs(p) * ts > MAX_POLE_TIMES_TS or abs(p.imag) * ts > np.pi:
                raise OrdersNotSupported(
                    f"the data cannot support {lay.np_} poles: the fitted pole at {_fmt_root(p)} rad/s is faster "
                    f"than the sample time {ts:g} s resolves (|p|·T = {abs(p) * ts:.2g}); use fewer poles"
                )
        zeros = _clean_roots(np.roots(lay.num_x(theta[lay.num_slice])) * lay.omega) if lay.nz else np.zeros(0, complex)
        dyn = Dynamics(zeros=zeros, poles=poles)
        resid = self._residual(theta, prob, lay)
        n, p = resid.size, lay.size
        if n <= p:
            raise OrdersNotSupported(f"the data cannot support {lay.nz} zeros and {lay.np_} poles: {p} parameters, "
                                     f"{n} samples")
        jac = self._jacobian(theta, prob, lay, central=True)
        # the reported fit is on every sample of every record, not on the fitted rows
        alpha = theta[lay.alpha_slice]
        preds = prob.full_outputs(*lay.sensor_tf(theta, ts), theta[lay.y0_slice], alpha)
        full_resid = np.concatenate([pr - r.output_um for pr, r in zip(preds, prob.records)])
        n_all = int(full_resid.size)
        s2_all = float(full_resid @ full_resid) / max(n_all - p, 1)
        # J on the fitted rows: every transient sample, sqrt(n)-weighted block means of the settled parts.
        # With white noise the rows' s2 and the all-sample s2 both estimate sigma^2; if block means scatter
        # more than white noise implies (drift, coloured noise) the rows' s2 grows: take the larger
        s2 = max(float(resid @ resid) / (n - p), s2_all)
        # s^2 (J^T J)^-1 with the columns scaled to unit norm (pseudo-inverse if rank-deficient)
        scale = np.linalg.norm(jac, axis=0)
        scale[scale == 0] = 1.0
        js = jac / scale
        cov = s2 * np.linalg.pinv(js.T @ js, rcond=1e-13, hermitian=True) / np.outer(scale, scale)
        zstd = _zero_uncertainty(zeros, theta[lay.num_slice], cov[lay.num_slice, lay.num_slice], lay)
        pstd = _pole_uncertainty(poles, theta[lay.den_slice], cov[lay.den_slice, lay.den_slice], lay)
        gain_std = _gain_std(lay, theta, cov)
        self.roots_covariance_ = _roots_covariance(zeros, poles, theta, cov, lay)
        steps_flat = [s for st in prob.steps for s in st]
        du = np.array([s.delta_v for s in steps_flat])
        k_static = float(alpha @ du / (du @ du))
        ca = cov[lay.alpha_slice, lay.alpha_slice]
        k_std = float(np.sqrt(max(du @ ca @ du, 0.0)) / (du @ du))

        self.dynamics_ = dyn
        self.static_gain_ = k_static
        self.static_gain_std_ = k_std
        dy = np.array([s.delta_um for s in steps_flat])
        self.static_gain_data_ = float(dy @ du / (du @ du))     # same weighting as static_gain_
        self.metrics_ = FitMetrics(
            fit_percent=self._overall_fit(prob.records, preds),
            residual_rms_um=float(np.sqrt(np.mean(full_resid**2))),
            n_samples=n_all, n_parameters=int(p),
            per_record_fit_percent=[_fit_percent(r.output_um, pr - r.output_um) for r, pr in zip(prob.records, preds)],
            n_rows_fitted=int(n), resolved_samples_per_step=int(prob.resolved),
        )
        self.zeros_std_, self.poles_std_, self.gain_std_ = zstd, pstd, gain_std
        # sensor noise from the residual of every sample (many more than the baseline), quantisation removed,
        # unless the residual is mostly model error: then the baseline before the step is the noise
        baseline_rms = float(np.hypot(self.noise_std_baseline_um_, self.quantum_um_ / np.sqrt(12.0)))
        ratio = self.metrics_.residual_rms_um / baseline_rms if baseline_rms > 0 else 1.0
        self.misfit_ = None
        if ratio > MISFIT_NOISE_RATIO:
            self.misfit_ = (f"D(s) with {lay.nz} zeros and {lay.np_} poles does not describe the step: its residual "
                            f"({1000 * self.metrics_.residual_rms_um:.3g} nm RMS, fit {self.metrics_.fit_percent:.2f} %) "
                            f"is {ratio:.1f} times the sensor noise of the baseline before the step "
                            f"({1000 * baseline_rms:.3g} nm); try more poles (--poles {lay.np_ + 1}, e.g. for a "
                            f"resonance) or check the recording for drift")
            self.noise_std_um_ = float(self.noise_std_baseline_um_)
        else:
            self.noise_std_um_ = float(np.sqrt(max(s2_all - self.quantum_um_**2 / 12.0, 0.0)))
        self.amplitudes_um_ = alpha.copy()
        self.baselines_um_ = theta[lay.y0_slice].copy()
        self.steps_ = prob.steps
        self.sample_time_s_ = float(ts)
        self.sources_ = [r.source for r in prob.records]
        self.predictions_ = preds
        self.records_ = prob.records
        self.theta_ = theta
        self.covariance_ = cov

        poor = []
        for kind, roots in (("zero", zstd), ("pole", pstd)):
            for ru in roots:
                if ru.value.imag < 0:
                    continue
                if not ru.relative_std <= POORLY_DETERMINED_REL_STD:
                    poor.append(f"{kind} {_fmt_root(ru.value)} rad/s (std {np.hypot(ru.std_re, ru.std_im):.3g}, "
                                f"{100 * ru.relative_std:.0f} %)")
        self.poorly_determined_ = poor
        cancel = []
        for zu in zstd:
            if zu.value.imag < 0 or not pstd:
                continue
            pu = min(pstd, key=lambda q: abs(zu.value - q.value))
            gap = abs(zu.value - pu.value)
            spread = np.hypot(zu.std_re, zu.std_im) + np.hypot(pu.std_re, pu.std_im)
            if gap < 0.3 * abs(pu.value) and gap < max(0.05 * abs(pu.value), spread):
                cancel.append(f"zero {_fmt_root(zu.value)} and pole {_fmt_root(pu.value)}")
        if self.misfit_ is not None:
            warnings.warn(self.misfit_, PiezoIdentWarning, stacklevel=3)
        if poor:
            # with a misfit, a too low order is the likelier cause: do not advise a lower one
            hint = (f" ({'; '.join(cancel)} nearly cancel: the data support a lower order)"
                    if cancel and self.misfit_ is None else "")
            advice = (f"; a model with fewer zeros/poles (now {lay.nz}/{lay.np_}) or a cleaner step would pin them down"
                      if self.misfit_ is None else "; the model does not describe the step (see the warning above)")
            warnings.warn(
                "the data do not determine these parameters of D(s) well (relative std over "
                f"{100 * POORLY_DETERMINED_REL_STD:.0f} %): " + "; ".join(poor) + hint + advice,
                PiezoIdentWarning, stacklevel=3)

        b, a = dyn.sensor_tf(ts)
        longest = max(s.segment_end - s.end_index for s in steps_flat)
        unit = lfilter(b, a, np.ones(longest + 1))
        unsettled = []
        for rec, st in zip(prob.records, prob.steps):
            for s in st:
                reached = unit[s.segment_end - s.end_index]
                if abs(reached - 1.0) > SETTLED_TOLERANCE:
                    unsettled.append(f"{rec.source} at t = {s.time_s:.6g} s ({100 * reached:.1f} % of its final value "
                                     f"after {(s.segment_end - s.start_index) * ts:.4g} s)")
        self.unsettled_ = unsettled
        if unsettled:
            warnings.warn(
                "the step does not settle inside the record: " + "; ".join(unsettled)
                + "; the static gain and the slowest pole are extrapolated, record longer after the step",
                PiezoIdentWarning, stacklevel=3)

    def _linear_refit(self, records):
        """Per record: D kept, its baseline and step amplitudes by (row-compressed) linear least squares."""
        self._check_fitted()
        tau = _tau_samples(self.dynamics_.poles, 1.0)          # in s; D is continuous: any sample time
        preds, steps, alphas = [], [], []
        for rec in records:
            b, a = self.dynamics_.sensor_tf(rec.sample_time_s)
            prob = _Problem.from_records([rec])
            st = prob.steps[0]
            prob.set_rows(_resolved_for(tau / rec.sample_time_s, len(st)))
            A = prob.weight[:, None] * np.column_stack([prob.level_columns(), prob.step_columns(b, a)])
            coef, *_ = np.linalg.lstsq(A, prob.weight * prob.y, rcond=None)
            preds.append(prob.full_outputs(b, a, coef[:1], coef[1:])[0])
            steps.append(st)
            alphas.append(coef[1:])
        return preds, steps, np.concatenate(alphas)

    @staticmethod
    def _overall_fit(records, preds) -> float:
        num = sum(float(np.sum((p - r.output_um) ** 2)) for p, r in zip(preds, records))
        den = sum(float(np.sum((r.output_um - np.mean(r.output_um)) ** 2)) for r in records)
        return float(100.0 * (1.0 - np.sqrt(num / den))) if den > 0 else float("nan")


# --------------------------------------------------------------------------- starts


def _steiglitz_mcbride_poles(prob: _Problem, npl: int, alpha0, iterations: int = 8):
    """Discrete-time output-error poles by Steiglitz-McBride iterations on ``y - baseline`` vs the scaled steps.

    ``prob`` is the window problem of :meth:`_Problem.transient_windows`: each piece starts at rest
    at the baseline of its first step.
    """
    from scipy.signal import lfilter

    pairs = []
    for rec, st, (pos, val, col) in zip(prob.records, prob.steps, prob.increments):
        d = np.zeros(rec.output_um.size)
        np.add.at(d, pos, val * alpha0[col])
        pairs.append((np.cumsum(d), rec.output_um - st[0].baseline_um))
    a = np.array([1.0])
    for _ in range(iterations):
        rows, rhs = [], []
        for u, y in pairs:
            uf, yf = lfilter([1.0], a, u), lfilter([1.0], a, y)
            n = yf.size
            k = np.arange(npl + 1, n)
            cols = [-yf[k - i] for i in range(1, npl + 1)] + [uf[k - i] for i in range(1, npl + 2)]
            rows.append(np.column_stack(cols))
            rhs.append(yf[k])
        A, bb = np.vstack(rows), np.concatenate(rhs)
        if not np.all(np.isfinite(A)):
            return None
        coef, *_ = np.linalg.lstsq(A, bb, rcond=None)
        a_new = np.concatenate([[1.0], coef[:npl]])
        z = np.roots(a_new)
        if np.any(np.abs(z) >= 1.0):   # keep the prefilter stable
            z = np.where(np.abs(z) >= 1.0, 0.999 * z / np.abs(z), z)
            a_new = np.real(np.poly(z))
        a = a_new
    return np.roots(a)


def _to_continuous(zd: np.ndarray, ts: float, omega_lo: float, omega_hi: float) -> np.ndarray:
    """``p = ln(z) / T`` for discrete poles, made stable, conjugate-closed and within range."""
    out = []
    for z in zd:
        if abs(z) < np.exp(-omega_hi * ts):
            z = np.exp(-omega_hi * ts / 2)
        if abs(z.imag) < 1e-12 or z.real <= 0 and abs(z.imag) < 1e-9:
            p = complex(np.log(max(abs(z), 1e-300)) / ts)
        else:
            p = complex(np.log(complex(z)) / ts)
        if p.real > -omega_lo:
            p = complex(-omega_lo * 2, p.imag)
        out.append(p)
    out = np.array(out)
    # conjugate-closed: real poles stay, complex ones paired exactly
    res = [p for p in out if p.imag == 0]
    res += [complex(p.real, s * p.imag) for p in out if p.imag > 0 for s in (1, -1)]
    return np.array(res) if len(res) == len(out) else np.real(out).astype(complex)


def _rise_overshoot_poles(prob: _Problem, npl: int):
    """A first/second-order guess from the first step: overshoot and peak time, or the 63 % rise time."""
    rec, st = prob.records[0], prob.steps[0][0]
    ts = rec.sample_time_s
    seg = rec.output_um[st.end_index: st.segment_end]
    if seg.size < 5 or st.delta_um == 0:
        return None
    v = (seg - st.baseline_um) / st.delta_um
    peak = int(np.argmax(v))
    over = float(v[peak] - 1.0)
    if over > 0.02 and peak > 0:
        lm = np.log(over)
        zeta = -lm / np.sqrt(np.pi**2 + lm**2)
        wd = np.pi / (peak * ts + ts)
        wn = wd / np.sqrt(1 - zeta**2)
        poles = [complex(-zeta * wn, wd), complex(-zeta * wn, -wd)]
        base = wn
    else:
        above = np.flatnonzero(v >= 0.632)
        if above.size == 0:
            return None
        base = 1.0 / ((above[0] + 1) * ts)
        poles = [complex(-base)]
    k = 1
    while len(poles) < npl:
        poles.append(complex(-min(5.0 * k * base, 3.0 / ts)))
        k += 1
    if len(poles) > npl:  # one pole asked, underdamped data: use the decay rate
        poles = [complex(-abs(poles[0]))]
    return np.array(poles)


# --------------------------------------------------------------------------- uncertainties


def _clean_roots(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, dtype=complex)
    out, used = [], np.zeros(r.size, bool)
    for i, z in enumerate(r):
        if used[i]:
            continue
        used[i] = True
        if abs(z.imag) <= 1e-9 * max(abs(z), 1e-300):
            out.append(complex(z.real))
            continue
        cands = [j for j in range(r.size) if not used[j]]
        j = min(cands, key=lambda j: abs(r[j] - z.conjugate()))
        used[j] = True
        zz = complex(z.real, abs(z.imag))
        out += [zz, zz.conjugate()]
    return np.array(out, dtype=complex)


def _to_uncertainty(roots, grads, cov) -> list[RootUncertainty]:
    out = []
    for r, g in zip(roots, grads):
        jr = np.vstack([g.real, g.imag])
        c = jr @ cov @ jr.T
        out.append(RootUncertainty(complex(r), float(np.sqrt(max(c[0, 0], 0.0))), float(np.sqrt(max(c[1, 1], 0.0)))))
    return out


def _zero_grads(zeros, c, lay: _Layout) -> list[np.ndarray]:
    """d zero / d theta[num_slice] for each zero."""
    grads = []
    for z in zeros:
        x = z / lay.omega
        dn = sum(i * c[i - 1] * x ** (i - 1) for i in range(1, lay.nz + 1))
        dn = dn if abs(dn) > 1e-300 else 1e-300
        grads.append(np.array([-(x**i) / dn * lay.omega for i in range(1, lay.nz + 1)], dtype=complex))
    return grads


def _zero_uncertainty(zeros, c, cov, lay: _Layout) -> list[RootUncertainty]:
    return _to_uncertainty(zeros, _zero_grads(zeros, c, lay), cov)


def _pole_uncertainty(poles, td, cov, lay: _Layout) -> list[RootUncertainty]:
    return _to_uncertainty(poles, _pole_grads(poles, td, lay), cov)


def _roots_covariance(zeros, poles, theta: np.ndarray, cov: np.ndarray, lay: _Layout) -> dict:
    """Joint covariance of the zeros' and poles' real and imaginary parts (rad/s)², cross terms included.

    One entry per real root (its real part) and two per conjugate pair (the member with
    a positive imaginary part); ``parameters`` names them as ``[kind, index, part]``, the
    index into the section's ``zeros`` or ``poles``.  A zero and a pole that nearly cancel
    move together: their separate standard deviations overstate what D(s) can be off by.
    """
    rows, labels = [], []
    for kind, roots, grads, sl in (
            ("zero", zeros, _zero_grads(zeros, theta[lay.num_slice], lay), lay.num_slice),
            ("pole", poles, _pole_grads(poles, theta[lay.den_slice], lay), lay.den_slice)):
        for i, (r, g) in enumerate(zip(roots, grads)):
            if r.imag < 0:
                continue
            full = np.zeros(lay.n_dyn, dtype=complex)
            full[sl] = g
            rows.append(full.real)
            labels.append([kind, i, "re"])
            if r.imag > 0:
                rows.append(full.imag)
                labels.append([kind, i, "im"])
    if not rows:
        return {"parameters": [], "matrix": []}
    jr = np.array(rows)
    c = jr @ cov[: lay.n_dyn, : lay.n_dyn] @ jr.T
    c = 0.5 * (c + c.T)
    return {"parameters": labels, "matrix": [[float(x) for x in row] for row in c]}


def _pole_grads(poles, td, lay: _Layout) -> list[np.ndarray]:
    """d pole / d theta[den_slice] for each pole."""
    grads = []
    for k, p in enumerate(poles):
        g = np.zeros(lay.np_, dtype=complex)
        q = k // 2
        if q < lay.n_quad:
            a1 = lay.omega * np.exp(td[2 * q])
            a0 = lay.omega**2 * np.exp(td[2 * q + 1])
            dq = 2 * p + a1
            if abs(dq) < 1e-6 * abs(p):
                dq = 1e-6 * abs(p)
            g[2 * q] = -p * a1 / dq
            g[2 * q + 1] = -a0 / dq
        else:
            g[-1] = p
        grads.append(g)
    return grads


def _gain_std(lay: _Layout, theta: np.ndarray, cov: np.ndarray) -> float:
    def gain(t):
        num, _ = lay.tf_s(t)
        return num[0]

    g = np.zeros(lay.size)
    for i in range(lay.n_dyn):
        h = 1e-6 * max(1.0, abs(theta[i]))
        tp, tm = theta.copy(), theta.copy()
        tp[i] += h
        tm[i] -= h
        g[i] = (gain(tp) - gain(tm)) / (2 * h)
    return float(np.sqrt(max(g @ cov @ g, 0.0)))


def _fmt_root(r: complex) -> str:
    r = complex(r)
    if abs(r.imag) <= 1e-9 * max(abs(r), 1e-300):
        return f"{r.real:+.5g}"
    return f"{r.real:+.5g}{r.imag:+.5g}j"


# --------------------------------------------------------------------------- one call for the CLI


@dataclass(frozen=True)
class DynamicsFitResult:
    """What ``fit-dynamics`` writes and prints."""

    fitter: StepFit
    section: dict
    summary: dict

    def text(self) -> str:
        """A tfest/compare-style summary."""
        f = self.fitter
        d = f.dynamics_
        lines = [f"D(s) = {d.gain:.6g} · " + _poly_text(d.zeros) + " / " + _poly_text(d.poles) + "   (D(0) = 1)"]
        lines.append(f"  static gain K = {f.static_gain_:.6g} ± {f.static_gain_std_:.2g} µm/V "
                     f"(from the data: {f.static_gain_data_:.6g} µm/V)")
        for kind, roots in (("zero", f.zeros_std_), ("pole", f.poles_std_)):
            for ru in roots:
                lines.append(f"  {kind} {_fmt_root(ru.value):>22} rad/s  ± {ru.std_re:.3g} (re) ± {ru.std_im:.3g} (im)")
        lines.append(f"  gain {d.gain:.6g} ± {f.gain_std_:.3g}")
        m = f.metrics_
        lines.append(f"  fit {m.fit_percent:.2f} %, residual RMS {1000 * m.residual_rms_um:.3g} nm, "
                     f"{sum(len(s) for s in f.steps_)} step(s) in {len(f.sources_)} recording(s), "
                     f"sample time {f.sample_time_s_:g} s")
        lines.append(f"  sensor noise {1000 * f.noise_std_um_:.3g} nm, quantum {1000 * f.quantum_um_:.3g} nm")
        if "validation" in self.section:
            v = self.section["validation"]
            lines.append(f"  validation: fit {v['fit_percent']:.2f} %, residual RMS {1000 * v['residual_rms_um']:.3g} nm")
        return "\n".join(lines)


def _poly_text(roots) -> str:
    if len(roots) == 0:
        return "1"
    parts = []
    for r in roots:
        if r.imag < 0:
            continue
        if r.imag == 0:
            parts.append(f"(s {'-' if r.real > 0 else '+'} {abs(r.real):.5g})")
        else:
            parts.append(f"(s² {'+' if r.real < 0 else '-'} {abs(2 * r.real):.5g}s + {abs(r) ** 2:.5g})")
    return "".join(parts)


def fit_step_dynamics(data, *, n_zeros: int | None = None, n_poles: int | None = None, coupling: bool = False,
                      validate=None) -> DynamicsFitResult:
    """Fit D(s) and K to step recordings and assemble the model-file section (the ``fit-dynamics`` command).

    Parameters
    ----------
    data : AxisData or list of AxisData (or the array forms of :meth:`StepFit.fit`)
    n_zeros, n_poles : int, optional
        Orders.  Default 2 and 2 (paper eq. 8) for a direct path; when neither is given and the
        data cannot support 2/2 (a first-order device, say), they are chosen by BIC as for a
        coupling path, with a warning.  For a coupling path
        (``coupling=True``) the orders not given are chosen by the Bayesian information
        criterion among (zeros, poles) = (0, 1), (0, 2), (1, 2), (2, 2): a cross path of a
        few % of the range is often too small against the noise to support 2/2.
    coupling : bool
        The data are a cross path (U_y -> z or U_z -> y).
    validate : AxisData or list, optional
        Other recordings; their metrics go to ``section['validation']``.

    Returns
    -------
    DynamicsFitResult

    Raises
    ------
    InputError, FitError
        As :meth:`StepFit.fit`.
    """
    if not coupling or (n_zeros is not None and n_poles is not None):
        try:
            fitter = StepFit(2 if n_zeros is None else n_zeros, 2 if n_poles is None else n_poles).fit(data)
            chosen = None
        except OrdersNotSupported as exc:
            # the default 2/2 is the paper's structure, not the user's choice: a first-order device often
            # cannot support it (a second pole beyond what the sample time resolves); choose a lower order
            if coupling or n_zeros is not None or n_poles is not None:
                raise
            fitter, chosen = _select_orders(data, None, None)
            z, p = chosen["chosen"]
            warnings.warn(f"the default orders 2/2 do not fit these data ({exc}); the orders were chosen by BIC "
                          f"among {', '.join(f'{a}/{b}' for a, b in COUPLING_ORDER_CANDIDATES)}: {z} zero"
                          f"{'' if z == 1 else 's'} and {p} pole{'' if p == 1 else 's'} (give --zeros and --poles "
                          f"to fix them)", PiezoIdentWarning, stacklevel=2)
    else:
        fitter, chosen = _select_orders(data, n_zeros, n_poles)
    section = fitter.section()
    if chosen is not None:
        section["order_selection"] = chosen
    elif not coupling and n_zeros is None and n_poles is None:
        better = _higher_order_check(data, fitter)
        if better is not None:
            section["order_check"] = better
    if validate is not None:
        section["validation"] = fitter.validate(validate)
    summary = {
        "gain": fitter.dynamics_.gain,
        "zeros": section["zeros"], "poles": section["poles"],
        "static_gain": fitter.static_gain_, "static_gain_data": fitter.static_gain_data_,
        "fit_percent": fitter.metrics_.fit_percent, "residual_rms_um": fitter.metrics_.residual_rms_um,
        "uncertainty": section["uncertainty"], "noise_std_um": fitter.noise_std_um_,
        "quantum_um": fitter.quantum_um_, "sample_time": fitter.sample_time_s_,
        "n_steps": len(section["steps"]), "orders": section["orders"],
    }
    if "validation" in section:
        summary["validation"] = {k: section["validation"][k] for k in ("fit_percent", "residual_rms_um", "static_gain")}
    if chosen is not None:
        summary["order_selection"] = chosen
    return DynamicsFitResult(fitter, section, summary)


def _higher_order_check(data, fitter: StepFit) -> dict | None:
    """Fit ``HIGHER_ORDER_CANDIDATES`` beside the default 2/2 and warn when one is clearly better.

    A third pole (a second mechanical mode, an amplifier pole) fitted with 2/2 often comes
    out as a pair of complex right-half-plane zeros with a residual at the noise level; the
    full IMC design then keeps them as an all-pass and asks for far more voltage than the
    device needs.  The default stays 2/2 (the paper's structure); the user is told which
    orders the data prefer.

    Returns
    -------
    dict or None
        ``{"criterion": "BIC", "suggested": [z, p], "candidates": [...]}`` when a candidate's BIC is
        more than ``BIC_MARGIN`` below the 2/2 fit's (a warning was issued), else None.
    """
    base, data = fitter.bic(), as_step_records(data, fitter.sample_time_s_)
    subset = _first_samples(data, HIGHER_ORDER_CHECK_SAMPLES)
    if subset is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PiezoIdentWarning)
            try:
                base, data = StepFit(fitter.n_zeros, fitter.n_poles).fit(subset).bic(), subset
            except (FitError, InputError):
                pass                                   # the subset cut a step short: check on everything
    cands = []
    for z, p in HIGHER_ORDER_CANDIDATES:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PiezoIdentWarning)
            try:
                f = StepFit(z, p).fit(data)
            except (FitError, InputError):
                continue
        cands.append({"zeros": z, "poles": p, "bic": f.bic()})
    if not cands:
        return None
    best = min(cands, key=lambda c: c["bic"])
    if not best["bic"] < base - BIC_MARGIN:
        return None
    z, p = best["zeros"], best["poles"]
    warnings.warn(f"the data prefer {z} zero{'' if z == 1 else 's'} and {p} poles to the default 2/2 (BIC lower by "
                  f"{base - best['bic']:.0f}); the 2/2 fit may stand in for the extra pole with spurious zeros that the "
                  f"IMC design then keeps: rerun with --zeros {z} --poles {p}", PiezoIdentWarning, stacklevel=3)
    return {"criterion": "BIC", "suggested": [z, p], "default_bic": base,
            "candidates": cands}


def _first_samples(records: list[StepRecord], n_max: int) -> list[StepRecord] | None:
    """The records cut to their first ``n_max`` samples in all, or None when they are no longer than that."""
    if sum(r.input_v.size for r in records) <= n_max:
        return None
    out, left = [], n_max
    for r in records:
        if left <= 0:
            break
        k = min(left, r.input_v.size)
        out.append(StepRecord(r.input_v[:k], r.output_um[:k], r.sample_time_s, r.source, r.start_time_s))
        left -= k
    return out


def _select_orders(data, n_zeros, n_poles):
    cands = [(z, p) for z, p in COUPLING_ORDER_CANDIDATES
             if (n_zeros is None or z == n_zeros) and (n_poles is None or p == n_poles)]
    if not cands:
        cands = [(n_zeros if n_zeros is not None else 0, n_poles if n_poles is not None else 2)]
    results = []
    errors = []
    for z, p in cands:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                f = StepFit(z, p).fit(data)
            except FitError as exc:
                errors.append(str(exc))
                continue
        results.append((f.bic(), z, p, f, caught))
    if not results:
        raise FitError(errors[0] if errors else "no order could be fitted")
    results.sort(key=lambda r: r[0])
    bic, z, p, f, caught = results[0]
    for w in caught:
        if issubclass(w.category, PiezoIdentWarning):
            warnings.warn(w.message, w.category, stacklevel=3)
    chosen = {"criterion": "BIC", "chosen": [z, p],
              "candidates": [{"zeros": rz, "poles": rp, "bic": rb} for rb, rz, rp, _, _ in results]}
    return f, chosen
