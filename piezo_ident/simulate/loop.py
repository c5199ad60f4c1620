"""The closed loop of N named axes against the coupled nonlinear plant, compiled.

One kernel call runs, at every sample ``k`` and for every axis at once, the real-time lines of
docs/realtime-loop.md against the plant of :mod:`piezo_ident.simulate.plant` (paper eq. 6)::

    plant, per path (in -> out):  m_out += C x_k + D w_{k-1}              (sensor, before U_k)
    sensor, per axis:             m_k = quantise(sum_paths + d_k + noise_k)
    controller, every axis:       lines 2-5 (:func:`piezo_ident.control.realtime.controller_step`)
    plant, per path:              h_k = PI(clip(U_{k - delay}, plant limits));  w_k = h_{k - m}
                                  x_{k+1} = A x_k + B w_k

The controller's lines are not written here: they are :mod:`piezo_ident.control.realtime`'s, the one
definition that :meth:`~piezo_ident.control.controller.Controller.replay` runs too.

``(A, B, C, D)`` and ``m`` are the ZOH sampling of each path's ``D(s) exp(-s delay_s)`` with the sensor
convention (:meth:`piezo_ident.models.dynamics.Dynamics.sampled`): the whole samples ``m`` of the delay
are a ring buffer of past hysteresis outputs (``delay`` is the hysteresis model's own input delay), the
fraction of a sample is one more state of ``x``.  Each path starts at rest at its hysteresis rest output
(the ring buffer full of it), the controller's filters start at rest (zeros) and its play operators at
the compensator's initial state.  Before ``k = 0`` the loop was at rest: a path with a hysteresis delay
sees, for its first ``delay`` samples, the voltage the controller applies at rest (:func:`rest_voltage`),
not ``U_0``.

The plant is packed once into flat ``int64`` and ``float64`` arrays (:func:`pack_plant`; the controller:
:func:`pack_controller`); the kernel (:func:`_closed_loop`) knows nothing of the dataclasses.  The layout
is the named offsets below (``PLANT_*``, ``PATH_*``): one record of ints per path, holding sizes and the
offset of each block of numbers, written and read by those names only.  Axes are indices ``0 .. N-1`` in
the plant's order (:attr:`~piezo_ident.simulate.plant.Cantilever.axes`).  The play operators are
:func:`piezo_ident.models.play.play`, inlined.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from piezo_ident.errors import InputError, ModelError
from piezo_ident.control.realtime import (CTRL_LAYOUT, CTRL_N_AXES, LAYOUT_ID, PackedController, check_layout, clip,
                                          controller_step, max_operators, pack_controller, weighted_plays)

# ---------------------------------------------------------------------------------------------- packed layout
# plant ints: [PLANT_N_PATHS, PLANT_N_AXES] then one record of PATH_INTS per path at PLANT_HEADER + p * PATH_INTS
PLANT_N_PATHS = 0
PLANT_N_AXES = 1
PLANT_HEADER = 2
PATH_IN_AXIS = 0          # index of the input axis in the plant's axes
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
# plant floats: each axis's voltage limits (low, high) first, then the voltage of each axis before k = 0
PLANT_U_LIMITS = 0        # [low_0, high_0, low_1, high_1, ...]: the amplifier of each input axis
# then u_rest[n_axes] at 2 n_axes: what a delayed hysteresis path sees before the first sample


def _put(floats: list[float], values) -> int:
    """Append ``values`` to the float array under construction; their offset."""
    offset = len(floats)
    floats.extend(float(v) for v in np.ravel(values))
    return offset


@dataclass(frozen=True)
class PackedPlant:
    """The plant as flat arrays for the kernel (layout: the ``PLANT_*`` and ``PATH_*`` offsets)."""

    ints: np.ndarray
    floats: np.ndarray
    sample_time_s: float
    noise_std_um: np.ndarray  # shape (n_axes,), in the order of axes
    quantum_um: float
    axes: tuple = ("y", "z")


@dataclass(frozen=True)
class ClosedLoopResult:
    """A closed-loop simulation of every axis.

    Every signal is a dict ``{axis: array (N,)}`` over the plant's axes, in their order.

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
    w : dict or None
        The internal models' input in µm: ``v``, or with ``forward`` (version 3) the forward model at the
        applied voltage.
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
    w: dict | None = None

    @property
    def n_samples(self) -> int:
        return int(self.t.size)

    @property
    def axes(self) -> tuple:
        """The axis names, in the plant's order."""
        return tuple(self.r)


def pack_plant(plant, sample_time_s: float | None = None, rest_voltage_v: dict | None = None) -> PackedPlant:
    """Pack a :class:`piezo_ident.simulate.plant.Cantilever` (N axes) into the kernel's flat arrays.

    Parameters
    ----------
    plant : Cantilever
        The coupled plant (direct paths and any coupling paths).
    sample_time_s : float, optional
        Sample time for the ZOH discretisation; the plant's own when omitted.
    rest_voltage_v : dict, optional
        ``{axis: V}``, the voltage applied before ``k = 0`` (what a path with a hysteresis delay sees for its
        first samples); default the operating voltage of that axis's range
        (:func:`piezo_ident.io.modelfile.operating_voltage`).

    Returns
    -------
    PackedPlant
    """
    from piezo_ident.io.modelfile import operating_voltage

    ts = float(plant.sample_time_s if sample_time_s is None else sample_time_s)
    axes = tuple(plant.axes)
    paths = plant.path_list()
    ints = [0] * PLANT_HEADER
    ints[PLANT_N_PATHS] = len(paths)
    ints[PLANT_N_AXES] = len(axes)
    floats: list[float] = []
    _put(floats, [plant.limits(ax) for ax in axes])
    rest = rest_voltage_v or {}
    _put(floats, [float(rest.get(ax, operating_voltage(plant.limits(ax)))) for ax in axes])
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
        rec[PATH_IN_AXIS], rec[PATH_OUT_AXIS] = axes.index(in_ax), axes.index(out_ax)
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
    noise = np.array([float(plant.noise_std_um.get(ax, 0.0)) for ax in axes])
    return PackedPlant(np.asarray(ints, dtype=np.int64), np.asarray(floats, dtype=np.float64), ts,
                       noise, float(plant.quantum_um), axes)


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
    """Line 1 of every axis: the true deflection and the sensor sample, read before U_k is applied."""
    n_ax = pi[PLANT_N_AXES]
    for ax in range(n_ax):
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
    for ax in range(n_ax):
        mk = out_y[k, ax] + noise[k, ax]
        if quantum > 0.0:
            mk = np.round(mk / quantum) * quantum
        out_m[k, ax] = mk


@njit(inline="always", cache=True)
def _advance(pi, pf, work, hprev, xtmp, out_u, k):  # pragma: no cover - compiled
    """Line 6: U_k is applied and held, every path of the plant moves to k + 1."""
    rest = PLANT_U_LIMITS + 2 * pi[PLANT_N_AXES]
    for p in range(pi[PLANT_N_PATHS]):
        rec = PLANT_HEADER + p * PATH_INTS
        iax = pi[rec + PATH_IN_AXIS]
        delay = pi[rec + PATH_DELAY]
        uin = clip(out_u[k - delay, iax] if k >= delay else pf[rest + iax], pf[PLANT_U_LIMITS + 2 * iax],
                   pf[PLANT_U_LIMITS + 2 * iax + 1])
        h = weighted_plays(uin, pf, work, pi[rec + PATH_RADII], pi[rec + PATH_WEIGHTS], pi[rec + PATH_STATE],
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
                 out_m, out_y, out_v, out_w, out_u, out_yhat, out_e):  # pragma: no cover - compiled
    """The loop of every axis: sense, the controller's lines (control.realtime), advance the plant; 0, or 1
    when compiled against another version of control.realtime (a stale cache)."""
    if ci[CTRL_LAYOUT] != LAYOUT_ID:
        return 1
    n_ax = ci[CTRL_N_AXES]
    work, hprev, xtmp = _plant_state(pi, pf)
    cwork = cf.copy()
    scratch = np.empty(max_operators(ci))
    own = np.zeros((r.shape[0], 2 * n_ax * n_ax))
    for k in range(r.shape[0]):
        _sense(pi, pf, work, hprev, d, noise, quantum, out_m, out_y, k)
        controller_step(ci, cf, cwork, scratch, own, r, out_m, out_v, out_w, out_u, out_yhat, out_e, k)
        _advance(pi, pf, work, hprev, xtmp, out_u, k)
    return 0


def _as_columns(x, axes: tuple, n: int | None, what: str) -> np.ndarray:
    """``{axis: sequence or scalar}`` (a missing axis: 0) or an (N, n_axes) array -> contiguous (N, n_axes) float64."""
    if isinstance(x, dict):
        unknown = set(x) - set(axes)
        if unknown:
            raise InputError(f"the {what} has unknown axes {sorted(unknown)}; the axes are {', '.join(axes)}")
        cols = [np.asarray(x.get(ax, 0.0), dtype=np.float64) for ax in axes]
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
        if arr.ndim == 1 and len(axes) == 1:
            arr = arr[:, None]
        if arr.ndim != 2 or arr.shape[1] != len(axes) or (n is not None and arr.shape[0] != n):
            raise InputError(f"the {what} must be an array of shape (N, {len(axes)}) "
                             f"(columns {', '.join(axes)})")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"the {what} holds NaN or infinite values")
    return np.ascontiguousarray(arr, dtype=np.float64)


def rest_voltage(controller) -> dict:
    """``{axis: V}``: the voltage the controller applies at rest, before ``k = 0`` (the loop at rest has
    ``v = 0``): its compensator at 0 from its initial state, clipped to its limits."""
    out = {}
    for name, ax in controller.axes.items():
        comp = ax.compensator
        p = np.maximum(-comp.radii, np.minimum(comp.radii, comp.initial_state))
        lo, hi = ax.voltage_limits_v
        out[name] = min(hi, max(lo, comp.offset + float(comp.weights @ p)))
    return out


def run_packed(plant: PackedPlant, controller: PackedController, r: np.ndarray, d: np.ndarray,
               noise_um: np.ndarray, quantum_um: float) -> dict:
    """One kernel call on packed arrays; returns the raw (N, n_axes) arrays ``m, y_true, v, w, u, yhat, e``."""
    if tuple(controller.axes) != tuple(plant.axes):
        raise ModelError(f"the packed controller's axes {list(controller.axes)} are not the plant's "
                         f"{list(plant.axes)}")
    out = {name: np.zeros(r.shape) for name in ("m", "y_true", "v", "w", "u", "yhat", "e")}
    args = (plant.ints, plant.floats, controller.ints, controller.floats, r, d, noise_um, float(quantum_um),
            out["m"], out["y_true"], out["v"], out["w"], out["u"], out["yhat"], out["e"])
    if _closed_loop(*args):
        # compiled (and cached) against another control.realtime: numba keys the cache by this file only
        _closed_loop.recompile()
        check_layout(_closed_loop(*args), _closed_loop)
    return out


def simulate_closed_loop(controller, plant, reference, *, disturbance=None,
                         rng: np.random.Generator | None = None, noise_um=None) -> ClosedLoopResult:
    """Run the real-time loop of docs/realtime-loop.md on every axis against the coupled nonlinear plant.

    Parameters
    ----------
    controller : Controller
        The controller, docs/realtime-loop.md; it has exactly the plant's axes.
    plant : Cantilever
        The coupled plant; its sample time must equal the controller's.
    reference : dict or array_like
        ``{axis: r}`` (each shape (N,) or a scalar; an axis not given: 0) or an array of shape
        (N, n_axes), columns in the plant's axis order, in µm.
    disturbance : dict or array_like, optional
        Output disturbance added to the deflection, same forms as ``reference``, in µm.
    rng : numpy.random.Generator, optional
        Draws the sensor noise (the plant's ``noise_std_um``); quantisation to the plant's
        ``quantum_um`` is then applied.  Without ``rng`` and ``noise_um`` the sensor is ideal.
    noise_um : array_like, shape (N, n_axes), optional
        Explicit additive sensor noise in µm (quantisation is then applied); overrides ``rng``.

    Returns
    -------
    ClosedLoopResult

    Raises
    ------
    ModelError
        When the sample times differ or the controller's axes are not the plant's.
    InputError
        When the signals have the wrong shape or hold NaN.

    References
    ----------
    Paper fig. 8 and eq. 6; docs/realtime-loop.md.
    """
    ts_c, ts_p = float(controller.sample_time_s), float(plant.sample_time_s)
    if not np.isclose(ts_c, ts_p, rtol=1e-9, atol=0.0):
        raise ModelError(f"the controller runs at {ts_c:g} s but the plant at {ts_p:g} s")
    axes = tuple(plant.axes)
    for ax in axes:
        if ax not in controller.axes:
            raise ModelError(f"the controller has no axis {ax}; the plant's axes are {', '.join(axes)}")
    extra = [ax for ax in controller.axes if ax not in axes]
    if extra:
        raise ModelError(f"the controller has axis {extra[0]}, which the plant does not have "
                         f"(its axes are {', '.join(axes)})")
    r = _as_columns(reference, axes, None, "reference")
    n = r.shape[0]
    if n == 0:
        raise InputError("the reference has no samples")
    d = np.zeros((n, len(axes))) if disturbance is None else _as_columns(disturbance, axes, n, "disturbance")
    pp = pack_plant(plant, ts_c, rest_voltage(controller))
    pc = pack_controller(controller, axes)
    quantum = 0.0
    if noise_um is not None:
        noise = _as_columns(noise_um, axes, n, "sensor noise")
        quantum = pp.quantum_um
    elif rng is not None:
        noise = rng.standard_normal((n, len(axes))) * pp.noise_std_um
        quantum = pp.quantum_um
    else:
        noise = np.zeros((n, len(axes)))
    raw = run_packed(pp, pc, r, d, noise, quantum)

    def split(a: np.ndarray) -> dict:
        return {ax: a[:, i].copy() for i, ax in enumerate(axes)}

    return ClosedLoopResult(t=np.arange(n) * ts_c, r=split(r), m=split(raw["m"]), y_true=split(raw["y_true"]),
                            d=split(d), v=split(raw["v"]), u=split(raw["u"]), yhat=split(raw["yhat"]),
                            e=split(raw["e"]), sample_time_s=ts_c, w=split(raw["w"]))
