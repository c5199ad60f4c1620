"""The closed loop of both axes against the coupled nonlinear plant, compiled.

One kernel call runs, at every sample ``k`` and for both axes at once, the
six real-time lines of docs/realtime-loop.md against the 2-DOF plant
of :mod:`piezo_ident.simulate.plant` (paper eq. 6)::

    plant, per path (in -> out):  m_out += C x_k + D w_{k-1}              (sensor, before U_k)
    sensor, per axis:             m_k = quantise(sum_paths + d_k + noise_k)
    controller, per axis:         yhat_k = Ĝ(v_0..v_{k-1}) [+ Ĝ_cross(v_other)];  e_k = r_k - (m_k - yhat_k)
                                  (both axes' e_k first, then)
                                  v_k = Q(e_k) [+ Q_cross(e_other)];  U_k = clip(comp(v_k), controller limits)
    plant, per path:              h_k = PI(clip(U_{k - delay}, plant limits));  w_k = h_{k - m}
                                  x_{k+1} = A x_k + B w_k

``(A, B, C, D)`` and ``m`` are the ZOH sampling of each path's ``D(s) exp(-s delay_s)`` with the sensor
convention (:meth:`piezo_ident.models.dynamics.Dynamics.sampled`): the whole samples ``m`` of the delay
are a ring buffer of past hysteresis outputs (``delay`` is the hysteresis model's own input delay), the
fraction of a sample is one more state of ``x``.  Each path starts at rest at its hysteresis rest output
(the ring buffer full of it), the controller's filters start at rest (zeros) and its play operators at
the compensator's initial state, exactly as :meth:`piezo_ident.control.controller.Controller.replay`.
The bracketed cross terms are those of a version-2 controller (a 2x2 IMC), run by
:func:`_closed_loop_mimo`; a version-1 controller runs :func:`_closed_loop`, the version-1 lines as they
were (its cross records are zero filters, ``b = [0]``, ``a = [1]``, never read).  A version-2 controller
with one axis without cross terms gets zero filters there, which add exactly 0.

The plant and the controller are packed once into flat ``int64`` and
``float64`` arrays (:func:`pack_plant`, :func:`pack_controller`); the kernel
(:func:`_closed_loop`) knows nothing of the dataclasses.  The layout is the
named offsets below (``PLANT_*``, ``PATH_*``, ``AXIS_*``, ``FILTER_*``): one
record of ints per path and per axis, holding sizes and the offset of each
block of numbers, written and read by those names only.  The play operators
are :func:`piezo_ident.models.play.play`, inlined.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from piezo_ident.errors import InputError, ModelError
from piezo_ident.models.play import play

AXES = ("y", "z")

# ---------------------------------------------------------------------------------------------- packed layout
# Both objects are packed into one int64 array (sizes, and the start of every block of numbers) and one float64
# array (the numbers).  The names below are the only place the layout is written down: pack_plant and
# pack_controller fill records by them, the kernel reads by them (numba freezes them as constants).
#
# plant ints: [PLANT_N_PATHS] then one record of PATH_INTS per path at PLANT_HEADER + p * PATH_INTS
PLANT_N_PATHS = 0
PLANT_HEADER = 1
PATH_IN_AXIS = 0          # 0 = y, 1 = z
PATH_OUT_AXIS = 1
PATH_N_OPS = 2            # play operators n
PATH_DELAY = 3            # input delay in samples
PATH_NX = 4               # states of the sampled D(s)
PATH_RADII = 5            # float offsets of the path's blocks: radii[n]
PATH_WEIGHTS = 6          # weights[n]
PATH_STATE = 7            # play states[n] (initial state; evolves in the kernel's copy)
PATH_OFFSET = 8           # PI offset (1)
PATH_A = 9                # A[nx * nx], row major
PATH_B = 10               # B[nx]
PATH_C = 11               # C[nx]
PATH_D = 12               # D (1)
PATH_X = 13               # x[nx] (rest state; evolves in the kernel's copy)
PATH_H_REST = 14          # hysteresis rest output (1): h_{-1}
PATH_W_DELAY = 15         # whole samples m of the delay of D(s) exp(-s delay_s)
PATH_W_BUF = 16           # ring buffer[m] of h_{k-m} .. h_{k-1} (at rest: h_rest; evolves in the kernel's copy)
PATH_INTS = 17
# plant floats: the plant's voltage limits first
PLANT_U_LOW = 0
PLANT_U_HIGH = 1
# a filter record: FILTER_INTS ints (b[nb] then a[na], in powers of z^-1; a[0] == 1 is never read)
FILTER_B = 0              # float offset of b
FILTER_NB = 1
FILTER_A = 2              # float offset of a
FILTER_NA = 3
FILTER_INTS = 4
# controller ints: one record of AXIS_INTS per axis (y, then z) at ax * AXIS_INTS; the cross terms of a 2x2
# controller (docs/realtime-loop.md, version 2) from the other axis are the records AXIS_QX and AXIS_GX (zero
# filters for a version-1 axis).
AXIS_N_OPS = 0            # compensator play operators n
AXIS_RADII = 1            # float offsets: radii[n]
AXIS_WEIGHTS = 2          # weights[n]
AXIS_STATE = 3            # play states[n] (initial state; evolves in the kernel's copy)
AXIS_OFFSET = 4           # compensator offset (1)
AXIS_U_LOW = 5            # controller voltage limits (1 each)
AXIS_U_HIGH = 6
AXIS_CROSS = 7            # 1 when the axis has cross terms (version 2), else 0
AXIS_Q = 8                # filter record of imc_controller Q(z): e -> v
AXIS_G = AXIS_Q + FILTER_INTS  # filter record of internal_model G^(z): v -> yhat (b[0] == 0, never read)
AXIS_QX = AXIS_G + FILTER_INTS  # filter record of cross.<other>.imc_controller: e_other -> added to v
AXIS_GX = AXIS_QX + FILTER_INTS  # filter record of cross.<other>.internal_model: v_other -> added to yhat (b[0] == 0)
AXIS_INTS = AXIS_GX + FILTER_INTS


def _put(floats: list[float], values) -> int:
    """Append ``values`` to the float array under construction; their offset."""
    offset = len(floats)
    floats.extend(float(v) for v in np.ravel(values))
    return offset


def _filter_record(floats: list[float], tf) -> list[int]:
    rec = [0] * FILTER_INTS
    rec[FILTER_B], rec[FILTER_NB] = _put(floats, tf.b), int(tf.b.size)
    rec[FILTER_A], rec[FILTER_NA] = _put(floats, tf.a), int(tf.a.size)
    return rec


@dataclass(frozen=True)
class PackedPlant:
    """The plant as flat arrays for the kernel (layout: the ``PLANT_*`` and ``PATH_*`` offsets)."""

    ints: np.ndarray
    floats: np.ndarray
    sample_time_s: float
    noise_std_um: np.ndarray  # shape (2,): y, z
    quantum_um: float


@dataclass(frozen=True)
class PackedController:
    """The controller of both axes as flat arrays for the kernel (layout: the ``AXIS_*`` and ``FILTER_*`` offsets)."""

    ints: np.ndarray
    floats: np.ndarray
    sample_time_s: float

    @property
    def has_cross(self) -> bool:
        """True when an axis has cross terms: the version-2 kernel runs it."""
        return bool(self.ints[AXIS_CROSS] or self.ints[AXIS_INTS + AXIS_CROSS])


@dataclass(frozen=True)
class ClosedLoopResult:
    """A closed-loop simulation of both axes.

    Every signal is a dict ``{'y': array (N,), 'z': array (N,)}``.

    Attributes
    ----------
    t : numpy.ndarray, shape (N,)
        Sample times ``k T`` in s.
    r : dict
        References in µm.
    m : dict
        Sensor samples ``m_k`` in µm (noise and quantisation included), read before ``U_k``.
    y_true : dict
        The true deflection at the sensor instant: plant output plus output disturbance,
        without sensor noise and quantisation, in µm.
    d : dict
        The output disturbance in µm.
    v, yhat, e : dict
        Compensator input, internal-model prediction and IMC error, in µm.
    u : dict
        The voltage ``U_k`` the controller applies, in V (before the plant's own limits).
    sample_time_s : float
    """

    t: np.ndarray
    r: dict
    m: dict
    y_true: dict
    d: dict
    v: dict
    u: dict
    yhat: dict
    e: dict
    sample_time_s: float

    @property
    def n_samples(self) -> int:
        return int(self.t.size)


def pack_plant(plant, sample_time_s: float | None = None) -> PackedPlant:
    """Pack a :class:`piezo_ident.simulate.plant.Cantilever` into the kernel's flat arrays.

    Parameters
    ----------
    plant : Cantilever
        The coupled plant (direct paths and any coupling paths).
    sample_time_s : float, optional
        Sample time for the ZOH discretisation; the plant's own when omitted.

    Returns
    -------
    PackedPlant
    """
    ts = float(plant.sample_time_s if sample_time_s is None else sample_time_s)
    paths = plant.path_list()
    ints = [0] * PLANT_HEADER
    ints[PLANT_N_PATHS] = len(paths)
    floats: list[float] = [0.0, 0.0]
    floats[PLANT_U_LOW], floats[PLANT_U_HIGH] = (float(v) for v in plant.voltage_limits_v)
    for in_ax, out_ax, path in paths:
        h = path.hysteresis
        sp = path.dynamics.sampled(ts)
        a = np.atleast_2d(np.asarray(sp.a, dtype=float))
        b = np.asarray(sp.b, dtype=float).ravel()
        c = np.asarray(sp.c, dtype=float).ravel()
        d = float(sp.d)
        nx = b.size
        h_rest = h.offset + float(h.weights @ h.initial_state)
        # at rest with the hysteresis output held at h_rest: x = A x + B h_rest
        x0 = np.linalg.solve(np.eye(nx) - a, b * h_rest) if nx else np.zeros(0)
        rec = [0] * PATH_INTS
        rec[PATH_IN_AXIS], rec[PATH_OUT_AXIS] = AXES.index(in_ax), AXES.index(out_ax)
        rec[PATH_N_OPS], rec[PATH_DELAY], rec[PATH_NX] = h.n_operators, h.delay_samples, nx
        rec[PATH_RADII] = _put(floats, h.radii)
        rec[PATH_WEIGHTS] = _put(floats, h.weights)
        rec[PATH_STATE] = _put(floats, h.initial_state)
        rec[PATH_OFFSET] = _put(floats, h.offset)
        rec[PATH_A] = _put(floats, a)
        rec[PATH_B] = _put(floats, b)
        rec[PATH_C] = _put(floats, c)
        rec[PATH_D] = _put(floats, d)
        rec[PATH_X] = _put(floats, x0)
        rec[PATH_H_REST] = _put(floats, h_rest)
        rec[PATH_W_DELAY] = int(sp.delay_samples)
        rec[PATH_W_BUF] = _put(floats, np.full(int(sp.delay_samples), h_rest))
        ints += rec
    noise = np.array([float(plant.noise_std_um.get(ax, 0.0)) for ax in AXES])
    return PackedPlant(np.asarray(ints, dtype=np.int64), np.asarray(floats, dtype=np.float64), ts,
                       noise, float(plant.quantum_um))


def pack_controller(controller) -> PackedController:
    """Pack a :class:`piezo_ident.control.controller.Controller` (axes ``y`` and ``z``) into flat arrays.

    The kernel relies on what :class:`~piezo_ident.control.controller.AxisController` and
    :class:`~piezo_ident.control.discrete.DiscreteTF` already guarantee: ``a[0] == 1`` exactly and
    ``internal_model.b[0] == 0`` exactly (it never reads that coefficient), for the cross terms too.

    Raises
    ------
    ModelError
        When the controller lacks an axis.
    """
    from piezo_ident.control.discrete import DiscreteTF

    ints: list[int] = []
    floats: list[float] = []
    zero = DiscreteTF([0.0], [1.0])
    for ax in AXES:
        if ax not in controller.axes:
            raise ModelError(f"the controller has no axis {ax}; the 2-DOF loop needs both y and z")
    for i, ax in enumerate(AXES):
        c = controller.axes[ax]
        cross = c.cross.get(AXES[1 - i])
        comp = c.compensator
        rec = [0] * AXIS_INTS
        rec[AXIS_N_OPS] = comp.n_operators
        rec[AXIS_RADII] = _put(floats, comp.radii)
        rec[AXIS_WEIGHTS] = _put(floats, comp.weights)
        rec[AXIS_STATE] = _put(floats, comp.initial_state)
        rec[AXIS_OFFSET] = _put(floats, comp.offset)
        rec[AXIS_U_LOW] = _put(floats, c.voltage_limits_v[0])
        rec[AXIS_U_HIGH] = _put(floats, c.voltage_limits_v[1])
        rec[AXIS_CROSS] = int(cross is not None)
        rec[AXIS_Q:AXIS_Q + FILTER_INTS] = _filter_record(floats, c.imc_controller)
        rec[AXIS_G:AXIS_G + FILTER_INTS] = _filter_record(floats, c.internal_model)
        rec[AXIS_QX:AXIS_QX + FILTER_INTS] = _filter_record(floats, zero if cross is None else cross.imc_controller)
        rec[AXIS_GX:AXIS_GX + FILTER_INTS] = _filter_record(floats, zero if cross is None else cross.internal_model)
        ints += rec
    return PackedController(np.asarray(ints, dtype=np.int64), np.asarray(floats, dtype=np.float64),
                            float(controller.sample_time_s))


@njit(inline="always", cache=True)
def _filter_output(cf, ci, rec, acc, x, y, k, xcol, ycol):  # pragma: no cover - compiled
    """``acc + sum_{j>=1} b_j x[k-j, xcol] - sum_{j>=1} a_j y[k-j, ycol]`` of the filter record at ``ci[rec:]``.

    ``acc`` carries the ``b_0 x_k`` term (0 for a strictly causal filter); samples before k = 0 are 0.
    ``y`` is the filter's own past output: a filter whose output is summed with another's (the cross
    terms of a 2x2 controller) needs an output history of its own.
    """
    bo = ci[rec + FILTER_B]
    nb = ci[rec + FILTER_NB]
    ao = ci[rec + FILTER_A]
    na = ci[rec + FILTER_NA]
    for j in range(1, nb):
        if k - j >= 0:
            acc += cf[bo + j] * x[k - j, xcol]
    for j in range(1, na):
        if k - j >= 0:
            acc -= cf[ao + j] * y[k - j, ycol]
    return acc


@njit(inline="always", cache=True)
def _plant_state(pi, pf):  # pragma: no cover - compiled
    """The plant's working copy (play states and x evolve in it; pf is read only), h_{-1} per path, scratch."""
    n_paths = pi[PLANT_N_PATHS]
    work = pf.copy()
    hprev = np.empty(n_paths)
    max_nx = 1
    for p in range(n_paths):
        rec = PLANT_HEADER + p * PATH_INTS
        max_nx = max(max_nx, pi[rec + PATH_NX])
        hprev[p] = pf[pi[rec + PATH_H_REST]]  # h_{-1} = the hysteresis rest output (x starts at x0 in the copy)
    return work, hprev, np.empty(max_nx)


@njit(inline="always", cache=True)
def _sense(pi, pf, work, hprev, d, noise, quantum, out_m, out_y, k):  # pragma: no cover - compiled
    """Line 1 of both axes: the true deflection and the sensor sample, read before U_k is applied."""
    for ax in range(2):
        out_y[k, ax] = d[k, ax]
    for p in range(pi[PLANT_N_PATHS]):
        rec = PLANT_HEADER + p * PATH_INTS
        nx = pi[rec + PATH_NX]
        co = pi[rec + PATH_C]
        xo = pi[rec + PATH_X]
        acc = pf[pi[rec + PATH_D]] * hprev[p]
        for j in range(nx):
            acc += pf[co + j] * work[xo + j]
        out_y[k, pi[rec + PATH_OUT_AXIS]] += acc
    for ax in range(2):
        mk = out_y[k, ax] + noise[k, ax]
        if quantum > 0.0:
            mk = np.round(mk / quantum) * quantum
        out_m[k, ax] = mk


@njit(inline="always", cache=True)
def _clip(x, lo, hi):  # pragma: no cover - compiled
    """``x`` limited to ``[lo, hi]``."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@njit(inline="always", cache=True)
def _weighted_plays(x, f, work, ro, wo, so, nop, acc):  # pragma: no cover - compiled
    """``acc + sum_i w_i p_i`` after moving the play operators (radii ``f[ro:]``, states ``work[so:]``) to ``x``."""
    for i in range(nop):
        s = play(x, f[ro + i], work[so + i])
        work[so + i] = s
        acc += f[wo + i] * s
    return acc


@njit(inline="always", cache=True)
def _compensate(cf, ci, cwork, rec, vk):  # pragma: no cover - compiled
    """Line 5 of one axis: the play operators of its compensator, the weighted sum, the clip: U_k."""
    nop = ci[rec + AXIS_N_OPS]
    ro = ci[rec + AXIS_RADII]
    wo = ci[rec + AXIS_WEIGHTS]
    so = ci[rec + AXIS_STATE]
    uk = _weighted_plays(vk, cf, cwork, ro, wo, so, nop, cf[ci[rec + AXIS_OFFSET]])
    return _clip(uk, cf[ci[rec + AXIS_U_LOW]], cf[ci[rec + AXIS_U_HIGH]])


@njit(inline="always", cache=True)
def _advance(pi, pf, work, hprev, xtmp, out_u, k):  # pragma: no cover - compiled
    """Line 6: U_k is applied and held, every path of the plant moves to k + 1."""
    plo = pf[PLANT_U_LOW]
    phi = pf[PLANT_U_HIGH]
    for p in range(pi[PLANT_N_PATHS]):
        rec = PLANT_HEADER + p * PATH_INTS
        iax = pi[rec + PATH_IN_AXIS]
        delay = pi[rec + PATH_DELAY]
        uin = _clip(out_u[k - delay, iax] if k >= delay else out_u[0, iax], plo, phi)
        h = _weighted_plays(uin, pf, work, pi[rec + PATH_RADII], pi[rec + PATH_WEIGHTS], pi[rec + PATH_STATE],
                            pi[rec + PATH_N_OPS], pf[pi[rec + PATH_OFFSET]])
        md = pi[rec + PATH_W_DELAY]
        if md > 0:                       # w_k = h_{k-m} from the ring buffer, h_k in its place
            slot = pi[rec + PATH_W_BUF] + k % md
            w = work[slot]
            work[slot] = h
            h = w
        nx = pi[rec + PATH_NX]
        ao = pi[rec + PATH_A]
        bo = pi[rec + PATH_B]
        xo = pi[rec + PATH_X]
        for i in range(nx):
            acc = pf[bo + i] * h
            for j in range(nx):
                acc += pf[ao + i * nx + j] * work[xo + j]
            xtmp[i] = acc
        for i in range(nx):
            work[xo + i] = xtmp[i]
        hprev[p] = h


@njit(cache=True, nogil=True, error_model="numpy")
def _closed_loop(pi, pf, ci, cf, r, d, noise, quantum,
                 out_m, out_y, out_v, out_u, out_yhat, out_e):  # pragma: no cover - compiled
    """The version-1 loop: each axis on its own (its v and yhat are the histories of its two filters)."""
    work, hprev, xtmp = _plant_state(pi, pf)
    cwork = cf.copy()
    for k in range(r.shape[0]):
        _sense(pi, pf, work, hprev, d, noise, quantum, out_m, out_y, k)
        for ax in range(2):
            rec = ax * AXIS_INTS
            yhat = _filter_output(cf, ci, rec + AXIS_G, 0.0, out_v, out_yhat, k, ax, ax)
            out_yhat[k, ax] = yhat
            ek = r[k, ax] - (out_m[k, ax] - yhat)
            out_e[k, ax] = ek
            vk = _filter_output(cf, ci, rec + AXIS_Q, cf[ci[rec + AXIS_Q + FILTER_B]] * ek, out_e, out_v, k, ax, ax)
            out_v[k, ax] = vk
            out_u[k, ax] = _compensate(cf, ci, cwork, rec, vk)
        _advance(pi, pf, work, hprev, xtmp, out_u, k)


@njit(cache=True, nogil=True, error_model="numpy")
def _closed_loop_mimo(pi, pf, ci, cf, r, d, noise, quantum,
                      out_m, out_y, out_v, out_u, out_yhat, out_e):  # pragma: no cover - compiled
    """The version-2 loop: both axes' e_k before either v_k, every filter with its own output history."""
    n = r.shape[0]
    work, hprev, xtmp = _plant_state(pi, pf)
    cwork = cf.copy()
    g_own = np.zeros((n, 2))
    gx_own = np.zeros((n, 2))
    q_own = np.zeros((n, 2))
    qx_own = np.zeros((n, 2))
    for k in range(n):
        _sense(pi, pf, work, hprev, d, noise, quantum, out_m, out_y, k)
        # 2.-3. the prediction and the error of both axes (the cross Q of each needs the other's e_k)
        for ax in range(2):
            rec = ax * AXIS_INTS
            g = _filter_output(cf, ci, rec + AXIS_G, 0.0, out_v, g_own, k, ax, ax)
            gx = _filter_output(cf, ci, rec + AXIS_GX, 0.0, out_v, gx_own, k, 1 - ax, ax)
            g_own[k, ax] = g
            gx_own[k, ax] = gx
            yhat = g + gx
            out_yhat[k, ax] = yhat
            out_e[k, ax] = r[k, ax] - (out_m[k, ax] - yhat)
        # 4.-5. v_k and the compensator of each axis
        for ax in range(2):
            rec = ax * AXIS_INTS
            q = _filter_output(cf, ci, rec + AXIS_Q, cf[ci[rec + AXIS_Q + FILTER_B]] * out_e[k, ax], out_e, q_own,
                               k, ax, ax)
            qx = _filter_output(cf, ci, rec + AXIS_QX, cf[ci[rec + AXIS_QX + FILTER_B]] * out_e[k, 1 - ax], out_e,
                                qx_own, k, 1 - ax, ax)
            q_own[k, ax] = q
            qx_own[k, ax] = qx
            vk = q + qx
            out_v[k, ax] = vk
            out_u[k, ax] = _compensate(cf, ci, cwork, rec, vk)
        _advance(pi, pf, work, hprev, xtmp, out_u, k)


def _as_n2(x, n: int | None, what: str) -> np.ndarray:
    """``{'y': a, 'z': b}`` (scalars broadcast) or an (N, 2) array -> contiguous (N, 2) float64."""
    if isinstance(x, dict):
        unknown = set(x) - set(AXES)
        if unknown:
            raise InputError(f"the {what} has unknown axes {sorted(unknown)}; use y and z")
        cols = [np.asarray(x.get(ax, 0.0), dtype=np.float64) for ax in AXES]
        if n is None:
            sizes = {c.size for c in cols if c.ndim == 1}
            if len(sizes) != 1:
                raise InputError(f"the {what} needs sequences of one common length per axis")
            n = sizes.pop()
        try:
            arr = np.stack([np.broadcast_to(c, (n,)) for c in cols], axis=1)
        except ValueError:
            raise InputError(f"the {what} must have {n} samples per axis") from None
    else:
        arr = np.asarray(x, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 2 or (n is not None and arr.shape[0] != n):
            raise InputError(f"the {what} must be an array of shape (N, 2) (columns y, z)")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"the {what} holds NaN or infinite values")
    return np.ascontiguousarray(arr, dtype=np.float64)


def run_packed(plant: PackedPlant, controller: PackedController, r: np.ndarray, d: np.ndarray,
               noise_um: np.ndarray, quantum_um: float) -> dict:
    """One kernel call on packed arrays; returns the raw (N, 2) arrays ``m, y_true, v, u, yhat, e``."""
    n = r.shape[0]
    out = {name: np.zeros((n, 2)) for name in ("m", "y_true", "v", "u", "yhat", "e")}
    kernel = _closed_loop_mimo if controller.has_cross else _closed_loop
    kernel(plant.ints, plant.floats, controller.ints, controller.floats, r, d, noise_um,
           float(quantum_um), out["m"], out["y_true"], out["v"], out["u"], out["yhat"], out["e"])
    return out


def simulate_closed_loop(controller, plant, reference, *, disturbance=None,
                         rng: np.random.Generator | None = None, noise_um=None) -> ClosedLoopResult:
    """Run the six-line loop of docs/realtime-loop.md on both axes against the coupled nonlinear plant.

    Parameters
    ----------
    controller : Controller
        The controller (axes ``y`` and ``z``), docs/realtime-loop.md.
    plant : Cantilever
        The coupled plant; its sample time must equal the controller's.
    reference : dict or array_like
        ``{'y': r_y, 'z': r_z}`` (each shape (N,) or a scalar) or an array of shape (N, 2), in µm.
    disturbance : dict or array_like, optional
        Output disturbance added to the deflection, same forms as ``reference``, in µm.
    rng : numpy.random.Generator, optional
        Draws the sensor noise (the plant's ``noise_std_um``); quantisation to the plant's
        ``quantum_um`` is then applied.  Without ``rng`` and ``noise_um`` the sensor is ideal.
    noise_um : array_like, shape (N, 2), optional
        Explicit additive sensor noise in µm (quantisation is then applied); overrides ``rng``.

    Returns
    -------
    ClosedLoopResult

    Raises
    ------
    ModelError
        When the sample times differ or the controller lacks an axis.
    InputError
        When the signals have the wrong shape or hold NaN.

    References
    ----------
    Paper fig. 8 and eq. 6; docs/realtime-loop.md.
    """
    ts_c, ts_p = float(controller.sample_time_s), float(plant.sample_time_s)
    if not np.isclose(ts_c, ts_p, rtol=1e-9, atol=0.0):
        raise ModelError(f"the controller runs at {ts_c:g} s but the plant at {ts_p:g} s")
    r = _as_n2(reference, None, "reference")
    n = r.shape[0]
    if n == 0:
        raise InputError("the reference has no samples")
    d = np.zeros((n, 2)) if disturbance is None else _as_n2(disturbance, n, "disturbance")
    pp = pack_plant(plant, ts_c)
    pc = pack_controller(controller)
    quantum = 0.0
    if noise_um is not None:
        noise = _as_n2(noise_um, n, "sensor noise")
        quantum = pp.quantum_um
    elif rng is not None:
        noise = rng.standard_normal((n, 2)) * pp.noise_std_um
        quantum = pp.quantum_um
    else:
        noise = np.zeros((n, 2))
    raw = run_packed(pp, pc, r, d, noise, quantum)

    def split(a: np.ndarray) -> dict:
        return {ax: a[:, i].copy() for i, ax in enumerate(AXES)}

    return ClosedLoopResult(t=np.arange(n) * ts_c, r=split(r), m=split(raw["m"]), y_true=split(raw["y_true"]),
                            d=split(d), v=split(raw["v"]), u=split(raw["u"]), yhat=split(raw["yhat"]),
                            e=split(raw["e"]), sample_time_s=ts_c)
