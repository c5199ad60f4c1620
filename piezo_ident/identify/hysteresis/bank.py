"""The compiled play bank of the fit: operator outputs and their derivatives, seen through D(s).

For every operator ``i`` the kernel tracks the state ``p_i`` (paper eq. 1, one step by
:func:`piezo_ident.models.play.play`), and on request its derivative with respect to the radius
``r_i`` and with respect to the initial-state parameter ``u_prev`` (see :func:`initial_state`).
When the axis dynamics are known the signals pass through the sampled sensor model
``Dynamics.sensor_tf`` (at rest at their values before the first sample), so the regressors stay
linear in the weights.

The sensor model runs as a cascade of second-order sections (any order; a high-order polynomial in
direct form loses accuracy with poles near the unit circle), over a vector of operators at each
sample, so the loops run in SIMD registers; operator chunks run in parallel threads (:func:`fit_bank`).

Without a sensor model the kernel steps only at the rows it writes and at the input's turning points (where
``u[k] - u[k-1]`` and ``u[k+1] - u[k]`` do not have the same strict sign).  On a strictly rising stretch
``u_a < ... < u_b`` the state after ``u_b`` is that of the one step ``play(u_b, r, p_a)``, bit for bit: a state
stays within ``[u_k - r, u_k + r]`` after each step, and ``u_k - r``, ``u_k + r`` rounded are non-decreasing in
``u_k``, so the upper clip never acts and the state is ``max(p_a, max_k (u_k - r)) = max(p_a, u_b - r)``; an
operator the stretch moved, it moved up at ``u_b`` too (d/dr = -1, d/du_prev = 0), one it did not move stays
as it was (a falling stretch likewise).  A sine of 50 000 samples a period then costs the bank about its rows
instead of every sample, with the same values.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numba import njit

from piezo_ident.models.hysteresis import PIModel
from piezo_ident.models.play import kernel_input, play

#: filter states below this are flushed to 0 (a decaying state would become a subnormal number,
#: about 100x slower); far below any value the fit resolves
_TINY = 1e-150
#: how often (samples) the flush runs: a state cannot fall from 1e-150 through the subnormal
#: range and stay there for long in 64 samples
_FLUSH_EVERY = 64


@dataclass(frozen=True)
class SensorFilter:
    """The sampled sensor model as second-order sections (identity when ``sos`` has no rows).

    Attributes
    ----------
    sos : numpy.ndarray, shape (L, 6)
        ``[b0, b1, b2, 1, a1, a2]`` per section, in powers of z^-1 (direct form II transposed).
    zi : numpy.ndarray, shape (L, 2)
        The section states at rest at a unit input of the cascade.
    """

    sos: np.ndarray
    zi: np.ndarray

    @property
    def is_identity(self) -> bool:
        return self.sos.shape[0] == 0


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
def _section(x, z0, z1, width, b0, b1, b2, a1, a2):
    """One second-order section (direct form II transposed) on the signals ``x[:width]``, in place."""
    for j in range(width):
        v = x[j]
        y = b0 * v + z0[j]
        z0[j] = b1 * v - a1 * y + z1[j]
        z1[j] = b2 * v - a2 * y
        x[j] = y


@njit(cache=True, nogil=True, error_model="numpy")
def _bank_chunk(u, radii, p0, dr0, dq0, sos, zi, rows, phi, d_r, d_q, i0, i1):
    """Operators ``i0 .. i1 - 1`` of :func:`fit_bank`."""
    derivs = d_r.shape[0] > 0
    m = i1 - i0
    # the signals: x[:n] the states p, x[n:2n] their d/dr, x[2n:] their d/du_prev, with n = m padded
    # to a multiple of 8 (idle operators), so the loops over them run in SIMD registers
    n = (m + 7) // 8 * 8
    width = 3 * n if derivs else n
    n_sec = sos.shape[0]
    r = np.zeros(n)
    s = np.zeros(n)
    sr = np.zeros(n)
    sq = np.zeros(n)
    r[:m] = radii[i0:i1]
    s[:m] = p0[i0:i1]
    sr[:m] = dr0[i0:i1]
    sq[:m] = dq0[i0:i1]
    x = np.zeros(3 * n)
    z = np.empty((2 * n_sec, 3 * n))
    for j in range(n):
        x[j] = s[j]
        x[n + j] = sr[j]
        x[2 * n + j] = sq[j]
    for t in range(2 * n_sec):
        c = zi[t // 2, t % 2]
        for j in range(3 * n):
            z[t, j] = c * x[j]
    nxt = 0
    n_rows = rows.shape[0]
    last = u.shape[0] - 1
    # the skip below needs lo = u - r <= hi = u + r (every radius >= 0) and no filter
    skip = n_sec == 0
    for j in range(m):
        if not r[j] >= 0.0:
            skip = False
    k = 0
    while k <= last and nxt < n_rows:
        uk = u[k]
        if derivs:
            for j in range(n):
                old = s[j]
                new = play(uk, r[j], old)
                moved = new != old
                # the side that clamped, from the returned value: pushed up to u - r (d/dr = -1) or
                # down to u + r (d/dr = +1); either way the state no longer depends on u_prev
                sr[j] = (-1.0 if new > old else 1.0) if moved else sr[j]
                sq[j] = 0.0 if moved else sq[j]
                s[j] = new
            for j in range(n):
                x[j] = s[j]
                x[n + j] = sr[j]
                x[2 * n + j] = sq[j]
        else:
            for j in range(n):
                new = play(uk, r[j], s[j])
                s[j] = new
                x[j] = new
        if n_sec and k % _FLUSH_EVERY == 0:
            for t in range(2 * n_sec):
                for j in range(width):
                    if abs(z[t, j]) < _TINY:
                        z[t, j] = 0.0
            if width == 3 * n:
                # every operator has moved (d/du_prev = 0 from then on) and the filter has forgotten the
                # time before: the d/du_prev signals are exactly 0 from here on, so they leave the loop
                dead = True
                for j in range(2 * n, 3 * n):
                    if x[j] != 0.0:
                        dead = False
                for t in range(2 * n_sec):
                    for j in range(2 * n, 3 * n):
                        if z[t, j] != 0.0:
                            dead = False
                if dead:
                    width = 2 * n
        for sec in range(n_sec):
            _section(x, z[2 * sec], z[2 * sec + 1], width,
                     sos[sec, 0], sos[sec, 1], sos[sec, 2], sos[sec, 4], sos[sec, 5])
        if rows[nxt] == k:
            for j in range(m):
                phi[nxt, i0 + j] = x[j]
            if derivs:
                for j in range(m):
                    d_r[nxt, i0 + j] = x[n + j]
                    d_q[nxt, i0 + j] = x[2 * n + j]
            nxt += 1
        k += 1
        # Without a filter, the samples inside a strictly monotone stretch of the input that are not rows are
        # skipped: over such a stretch the play states (and their derivatives) after its last sample are those
        # of one step from its first (module docstring), bit for bit, so only the rows and the input's turning
        # points need a step.  Sample k is inside when u[k] - u[k-1] and u[k+1] - u[k] have the same strict sign.
        if skip and nxt < n_rows and k < rows[nxt]:
            stop = rows[nxt]
            rise = u[k] - u[k - 1]
            while k < stop:
                ahead = u[k + 1] - u[k]
                if (rise > 0.0 and ahead > 0.0) or (rise < 0.0 and ahead < 0.0):
                    k += 1
                    rise = ahead
                else:
                    break


def fit_bank(u, radii, p0, dr0, dq0, sos, zi, rows, phi, d_r, d_q, n_threads: int = 1) -> None:
    """Play bank, optionally with derivatives, through second-order sections, sampled at ``rows``.

    For operator i the state p_i and, when ``d_r`` has rows, its derivative wrt r_i (``d_r``)
    and wrt the initial-state parameter u_prev (``d_q``) are tracked, then passed through the
    sections ``sos`` (none: no filter), started at rest at their values before the first sample
    (``zi`` are the section states at rest at a unit input).  Only the rows listed (ascending) in
    ``rows`` are written.  The operators are split into at most ``n_threads`` chunks of at least 16
    operators (a multiple of 8), run by the compiled kernel in parallel threads (it releases the GIL).

    Python threads rather than numba's ``parallel=True``: a parallel region cost about 4 ms of CPU
    per call on top of 1-6 ms of work (its OpenMP threads spin after each region), and the radii
    search calls the bank about a hundred times; loading that parallel kernel from the cache also
    cost a fresh process about 0.1 s.
    """
    # the inputs read-only, whoever made them: one compiled signature (models.play.kernel_input)
    u, radii, p0, dr0, dq0, sos, zi = (kernel_input(a) for a in (u, radii, p0, dr0, dq0, sos, zi))
    rows = kernel_input(rows, np.int64)
    n = radii.shape[0]
    # Chunks of at least 16 operators: the loop over the samples costs about as much as 10 operators (a
    # chunk of 8 takes 90 % of the time of one of 16), so splitting 15 operators in two would buy 10 % of
    # wall time for 80 % more CPU.  A second thread pays only for work well above the cost of handing it
    # over (about 0.1 ms).
    work = (int(rows[-1]) + 1 if rows.size else 0) * n
    n_chunks = max(1, min(n_threads, n // _MIN_CHUNK, work // _WORK_PER_THREAD + 1))
    size = ((n + n_chunks - 1) // n_chunks + 7) // 8 * 8
    bounds = [(i0, min(n, i0 + size)) for i0 in range(0, n, size)] or [(0, 0)]
    if len(bounds) == 1:
        _bank_chunk(u, radii, p0, dr0, dq0, sos, zi, rows, phi, d_r, d_q, 0, n)
        return
    pool = _thread_pool(len(bounds) - 1)
    others = [pool.submit(_bank_chunk, u, radii, p0, dr0, dq0, sos, zi, rows, phi, d_r, d_q, i0, i1)
              for i0, i1 in bounds[1:]]
    i0, i1 = bounds[0]
    _bank_chunk(u, radii, p0, dr0, dq0, sos, zi, rows, phi, d_r, d_q, i0, i1)
    for job in others:
        job.result()


#: operator-samples below which the bank runs in one thread (about 0.5 ms of work)
_WORK_PER_THREAD = 200_000
#: the fewest operators a chunk of the bank gets to itself
_MIN_CHUNK = 16
_POOL: dict = {}


def _thread_pool(workers: int):
    """The threads that run the bank's further chunks (made once per process, reused)."""
    from concurrent.futures import ThreadPoolExecutor

    pool = _POOL.get("pool")
    if pool is None or _POOL.get("workers", 0) < workers:
        pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="piezo-ident-bank")
        _POOL["pool"], _POOL["workers"] = pool, workers
    return pool


def bank_threads() -> int:
    """Threads the bank may use: one while other interpreters work beside this one
    (:func:`piezo_ident.io.worker.cores_shared`), else numba's setting (``NUMBA_NUM_THREADS``, or
    ``numba.set_num_threads``).

    ``numba.get_num_threads`` starts numba's threading layer, which this kernel does not need, so it is
    asked only once that layer runs (e.g. after ``set_num_threads``); else the configured number.
    """
    from numba.np.ufunc import parallel

    from piezo_ident.io.worker import cores_shared

    if cores_shared():
        return 1

    if getattr(parallel, "_is_initialized", False):       # a private flag of numba's: absent, the configured number
        return int(numba.get_num_threads())
    return int(numba.config.NUMBA_NUM_THREADS)


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
def _sos_filter(h, sos, z, out):
    """One signal through the sections (states ``z``, shape (L, 2), updated in place)."""
    n_sec = sos.shape[0]
    for k in range(h.shape[0]):
        v = h[k]
        for sec in range(n_sec):
            y = sos[sec, 0] * v + z[sec, 0]
            z[sec, 0] = sos[sec, 1] * v - sos[sec, 4] * y + z[sec, 1]
            z[sec, 1] = sos[sec, 2] * v - sos[sec, 5] * y
            v = y
        out[k] = v


def _quadratics(roots: np.ndarray, n_delays: int = 0) -> list[np.ndarray]:
    """``roots`` (and ``n_delays`` factors z^-1) as factors ``[1, c1, c2]`` in powers of z^-1, two at a time."""
    tol = 1e-12 * max(1.0, float(np.max(np.abs(roots)))) if roots.size else 0.0
    pairs = sorted((r for r in roots if r.imag > tol), key=lambda r: -abs(r))
    real = sorted((float(r.real) for r in roots if abs(r.imag) <= tol), key=lambda r: -abs(r))
    out = [np.array([1.0, -2.0 * p.real, abs(p) ** 2]) for p in pairs]
    linear = [np.array([0.0, 1.0])] * n_delays + [np.array([1.0, -x]) for x in real]
    for i in range(0, len(linear), 2):
        out.append(np.convolve(linear[i], linear[i + 1] if i + 1 < len(linear) else np.array([1.0, 0.0])))
    return out


def tf_to_sections(b, a) -> SensorFilter:
    """Second-order sections of ``b(z^-1) / a(z^-1)``, and their states at rest at a unit input.

    Every section gets a unit DC gain except the first, which carries the DC gain of ``b/a``; the
    cascade is ``b/a`` itself (same poles, zeros and gain).

    Parameters
    ----------
    b, a : array_like
        Numerator and denominator in powers of z^-1, ``a[0] != 0``; no zero at z = 1 (a DC gain of 0).

    Returns
    -------
    SensorFilter
    """
    b = np.trim_zeros(np.asarray(b, dtype=np.float64), "b")
    a = np.trim_zeros(np.asarray(a, dtype=np.float64), "b")
    b, a = b / a[0], a / a[0]
    if b.size <= 1 and a.size == 1:
        if b.size == 1 and b[0] != 1.0:
            return SensorFilter(np.array([[b[0], 0.0, 0.0, 1.0, 0.0, 0.0]]), np.zeros((1, 2)))
        return SensorFilter(np.zeros((0, 6)), np.zeros((0, 2)))
    lead = int(np.flatnonzero(b)[0])
    num = _quadratics(np.roots(b[lead:]), lead)
    den = _quadratics(np.roots(a))
    n_sec = max(len(num), len(den))
    num += [np.array([1.0, 0.0, 0.0])] * (n_sec - len(num))
    den += [np.array([1.0, 0.0, 0.0])] * (n_sec - len(den))
    dc = float(np.sum(b) / np.sum(a))
    sos = np.zeros((n_sec, 6))
    zi = np.zeros((n_sec, 2))
    level = 1.0
    for i, (bb, aa) in enumerate(zip(num, den)):
        bb = bb * (float(np.sum(aa)) / float(np.sum(bb))) * (dc if i == 0 else 1.0)
        g = float(np.sum(bb) / np.sum(aa))
        sos[i, :3], sos[i, 3:] = bb, aa
        # at rest at input v: y = g v, z1 = (b2 - a2 g) v, z0 = (b1 + b2 - (a1 + a2) g) v
        zi[i] = level * np.array([bb[1] + bb[2] - (aa[1] + aa[2]) * g, bb[2] - aa[2] * g])
        level *= g
    return SensorFilter(sos, zi)


def sensor_filter(dynamics, sample_time_s: float) -> SensorFilter:
    """The sampled sensor model of ``dynamics`` (any order), or the identity when it is None.

    Parameters
    ----------
    dynamics : Dynamics or None
    sample_time_s : float
        Sample time in s.

    Returns
    -------
    SensorFilter
        ``Dynamics.sensor_tf`` as second-order sections.
    """
    if dynamics is None:
        return SensorFilter(np.zeros((0, 6)), np.zeros((0, 2)))
    return tf_to_sections(*dynamics.sensor_tf(sample_time_s))


def initial_state(u0: float, radii: np.ndarray, u_prev: float):
    """States after a monotone move from ``u_prev`` to ``u0`` and their derivatives (wrt r_i, u_prev).

    Returns
    -------
    z0, dr, dq : numpy.ndarray, shape (n,)
        ``clip(u_prev, u0 - r, u0 + r)`` and its derivatives.
    """
    lo, hi = u0 - radii, u0 + radii
    z0 = np.clip(u_prev, lo, hi)
    dr = np.where(u_prev < lo, -1.0, np.where(u_prev > hi, 1.0, 0.0))
    dq = np.where((u_prev >= lo) & (u_prev <= hi) & (radii > 0), 1.0, 0.0)
    return z0, dr, dq


def sample_rows(n_samples: int, first: int, max_delay: int, max_rows: int,
                mask: np.ndarray | None = None) -> np.ndarray:
    """At most ``max_rows`` evenly spaced rows of ``first .. n_samples - max_delay`` (inside ``mask``)."""
    rows = np.arange(first, n_samples - max_delay)
    if mask is not None:
        rows = rows[mask[rows]]
    step = max(1, int(np.ceil(rows.size / max_rows)))
    return np.ascontiguousarray(rows[::step], dtype=np.int64)


def regressors(u: np.ndarray, radii: np.ndarray, u_prev: float | None, filt: SensorFilter, rows: np.ndarray,
               derivatives: bool = False, ones: bool = False, states: np.ndarray | None = None):
    """The play regressors at ``rows`` through the sensor filter, and on request their derivatives.

    Parameters
    ----------
    u : numpy.ndarray, shape (N,)
        Input in V.
    radii : numpy.ndarray, shape (n,)
        In V.
    u_prev : float
        The initial-state parameter (see :func:`initial_state`), in V.
    filt : SensorFilter
    rows : numpy.ndarray of int64, shape (M,)
        Ascending sample indices.
    derivatives : bool
        Also return the derivatives wrt the radii and wrt ``u_prev``.
    ones : bool
        Append a column of ones to ``phi`` (the offset's regressor).
    states : numpy.ndarray, shape (n,), optional
        The operator states before the first sample, one per operator, instead of the family of
        ``u_prev`` (which is then ignored); ``d_q[:, i]`` is then the derivative wrt ``states[i]``
        (see :mod:`~piezo_ident.identify.hysteresis.memory`), ``d_r`` wrt the radii at fixed states.

    Returns
    -------
    phi : numpy.ndarray, shape (M, n) or (M, n + 1)
        Or ``(phi, d_r, d_q)``, ``d_r`` and ``d_q`` of shape (M, n), with ``derivatives``.
    """
    if states is None:
        z0, dr0, dq0 = initial_state(float(u[0]), radii, u_prev)
    else:
        z0 = np.ascontiguousarray(states, dtype=np.float64)
        dr0, dq0 = np.zeros(radii.size), np.ones(radii.size)
    n = radii.size
    phi = np.empty((rows.size, n + 1 if ones else n))
    d_r = np.empty((rows.size if derivatives else 0, n))
    d_q = np.empty((rows.size if derivatives else 0, n))
    fit_bank(u, np.ascontiguousarray(radii, dtype=np.float64), z0, dr0, dq0, filt.sos, filt.zi, rows,
             phi, d_r, d_q, bank_threads())
    if ones:
        phi[:, n] = 1.0
    return (phi, d_r, d_q) if derivatives else phi


def stepped_samples(u: np.ndarray, rows: np.ndarray, filt: SensorFilter) -> tuple[np.ndarray, np.ndarray]:
    """``(u_s, rows_s)``: the input at the samples the bank steps for ``rows`` and where ``rows`` are among them.

    Without a sensor model those are the first sample, the rows and the input's turning points up to the last row
    (module docstring): :func:`regressors` of ``(u_s, rows_s)`` are those of ``(u, rows)``, the same values, and a
    bank that runs many times on the same rows (the radii search) then does not scan the samples in between each
    time.  With a sensor model every sample is stepped: ``(u, rows)`` themselves.
    """
    if not filt.is_identity or rows.size == 0:
        return u, rows
    end = int(rows[-1]) + 1
    d = np.diff(u[:end])
    keep = np.ones(end, dtype=bool)
    # sample k (0 < k < end - 1) is skipped where u[k] - u[k-1] and u[k+1] - u[k] have the same strict sign
    keep[1:-1] = ~(((d[:-1] > 0.0) & (d[1:] > 0.0)) | ((d[:-1] < 0.0) & (d[1:] < 0.0)))
    keep[rows] = True
    kept = np.flatnonzero(keep)
    return np.ascontiguousarray(u[kept]), np.searchsorted(kept, rows).astype(np.int64)


def filter_output(h: np.ndarray, rest: float, filt: SensorFilter) -> np.ndarray:
    """The hysteresis output ``h`` seen through the sensor filter (at rest at ``rest`` before the start)."""
    if filt.is_identity:
        return h
    out = np.empty(h.size)
    _sos_filter(kernel_input(h), kernel_input(filt.sos), filt.zi * rest, out)    # its state is written
    return out


def model_output(model: PIModel, u_v, sample_time_s: float | None = None, dynamics=None) -> np.ndarray:
    """Predicted measured output: the PI model, then D(s) when given (at rest before the first sample).

    Parameters
    ----------
    model : PIModel
    u_v : array_like, shape (N,)
        Input voltage in V.
    sample_time_s : float, optional
        Needed with ``dynamics``.
    dynamics : Dynamics, optional

    Returns
    -------
    numpy.ndarray, shape (N,)
        Output in µm.
    """
    h = model.output(u_v)
    if dynamics is None:
        return h
    rest = model.offset + float(model.weights @ model.initial_state)
    return filter_output(h, rest, sensor_filter(dynamics, float(sample_time_s)))
