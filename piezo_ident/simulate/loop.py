"""The closed loop of both axes against the coupled nonlinear plant, compiled.

One kernel call runs, at every sample ``k`` and for both axes at once, the
contract's six real-time lines (contract section 3) against the 2-DOF plant
of :mod:`piezo_ident.simulate.plant` (paper eq. 6)::

    plant, per path (in -> out):  m_out += C x_k + D h_{k-1}              (sensor, before U_k)
    sensor, per axis:             m_k = quantise(sum_paths + d_k + noise_k)
    controller, per axis:         yhat_k = Ĝ(v_0..v_{k-1});  e_k = r_k - (m_k - yhat_k)
                                  v_k = Q(e_k);  U_k = clip(comp(v_k), controller limits)
    plant, per path:              h_k = PI(clip(U_{k - delay}, plant limits));  x_{k+1} = A x_k + B h_k

``(A, B, C, D)`` is the ZOH sampling of each path's ``D(s)`` with the sensor
convention of :meth:`piezo_ident.models.dynamics.Dynamics.state_space`; each path
starts at rest at its hysteresis rest output, the controller's filters start
at rest (zeros) and its play operators at the compensator's initial state,
exactly as :meth:`piezo_ident.control.controller.Controller.replay`.

The plant and the controller are packed once into flat ``int64`` and
``float64`` arrays (:func:`pack_plant`, :func:`pack_controller`); the kernel
(:func:`_closed_loop`) knows nothing of the dataclasses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from piezo_ident.errors import InputError, ModelError

AXES = ("y", "z")

# plant: ints[0] = number of paths, then per path _PLANT_INTS ints:
#   in_axis, out_axis, n_ops, delay_samples, nx, float offset
# floats at that offset: radii[n], weights[n], p0[n], pi_offset, A[nx*nx] (row major), B[nx], C[nx], D, x0[nx], h_rest
# floats[0:2] = plant voltage limits (low, high)
_PLANT_INTS = 6
# controller: per axis (y then z) _CTRL_INTS ints: n_ops, nqb, nqa, ngb, nga, float offset
# floats at that offset: radii[n], weights[n], p0[n], comp_offset, v_low, v_high, qb[nqb], qa[nqa], gb[ngb], ga[nga]
_CTRL_INTS = 6


@dataclass(frozen=True)
class PackedPlant:
    """The plant as flat arrays for the kernel (see the module source for the layout)."""

    ints: np.ndarray
    floats: np.ndarray
    sample_time_s: float
    noise_std_um: np.ndarray  # shape (2,): y, z
    quantum_um: float


@dataclass(frozen=True)
class PackedController:
    """The controller of both axes as flat arrays for the kernel."""

    ints: np.ndarray
    floats: np.ndarray
    sample_time_s: float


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
    ints = [len(paths)]
    floats: list[float] = [float(plant.voltage_limits_v[0]), float(plant.voltage_limits_v[1])]
    for in_ax, out_ax, path in paths:
        h = path.hysteresis
        a, b, c, d = path.dynamics.state_space(ts)
        a = np.atleast_2d(np.asarray(a, dtype=float))
        b = np.asarray(b, dtype=float).ravel()
        c = np.asarray(c, dtype=float).ravel()
        nx = b.size
        h_rest = h.offset + float(h.weights @ h.initial_state)
        # at rest with the hysteresis output held at h_rest: x = A x + B h_rest.  Least squares: a static
        # D(s) comes back from tf2ss with a dummy state (A = 1, B = C = 0), for which x0 = 0.
        x0 = np.linalg.lstsq(np.eye(nx) - a, b * h_rest, rcond=None)[0] if nx else np.zeros(0)
        ints += [AXES.index(in_ax), AXES.index(out_ax), h.n_operators, h.delay_samples, nx, len(floats)]
        floats += list(h.radii) + list(h.weights) + list(h.initial_state) + [h.offset]
        floats += list(a.ravel()) + list(b) + list(c) + [float(d)] + list(x0) + [h_rest]
    noise = np.array([float(plant.noise_std_um.get(ax, 0.0)) for ax in AXES])
    return PackedPlant(np.asarray(ints, dtype=np.int64), np.asarray(floats, dtype=np.float64), ts,
                       noise, float(plant.quantum_um))


def pack_controller(controller) -> PackedController:
    """Pack a :class:`piezo_ident.control.controller.Controller` (axes ``y`` and ``z``) into flat arrays.

    The kernel relies on what :class:`~piezo_ident.control.controller.AxisController` and
    :class:`~piezo_ident.control.discrete.DiscreteTF` already guarantee: ``a[0] == 1`` exactly and
    ``internal_model.b[0] == 0`` exactly (it never reads that coefficient).

    Raises
    ------
    ModelError
        When the controller lacks an axis.
    """
    ints: list[int] = []
    floats: list[float] = []
    for ax in AXES:
        if ax not in controller.axes:
            raise ModelError(f"the controller has no axis {ax}; the 2-DOF loop needs both y and z")
        c = controller.axes[ax]
        comp, q, g = c.compensator, c.imc_controller, c.internal_model
        ints += [comp.n_operators, q.b.size, q.a.size, g.b.size, g.a.size, len(floats)]
        floats += list(comp.radii) + list(comp.weights) + list(comp.initial_state) + [comp.offset]
        floats += [float(c.voltage_limits_v[0]), float(c.voltage_limits_v[1])]
        floats += list(q.b) + list(q.a) + list(g.b) + list(g.a)
    return PackedController(np.asarray(ints, dtype=np.int64), np.asarray(floats, dtype=np.float64),
                            float(controller.sample_time_s))


@njit(cache=True, nogil=True, error_model="numpy")
def _closed_loop(pi, pf, ci, cf, r, d, noise, quantum,
                 out_m, out_y, out_v, out_u, out_yhat, out_e):  # pragma: no cover - compiled
    n = r.shape[0]
    n_paths = pi[0]
    plo = pf[0]
    phi = pf[1]
    work = pf.copy()  # the play states and x evolve in this copy; pf is read only
    hprev = np.empty(n_paths)
    max_nx = 1
    for p in range(n_paths):
        base = 1 + p * 6
        nop = pi[base + 2]
        nx = pi[base + 4]
        off = pi[base + 5]
        if nx > max_nx:
            max_nx = nx
        xo = off + 3 * nop + 1 + nx * nx + 2 * nx + 1
        hprev[p] = pf[xo + nx]  # h_{-1} = the hysteresis rest output (x starts at x0 in the copy)
    xtmp = np.empty(max_nx)
    cwork = cf.copy()
    for k in range(n):
        # 1. sensor: read before U_k is applied
        for ax in range(2):
            out_y[k, ax] = d[k, ax]
        for p in range(n_paths):
            base = 1 + p * 6
            oax = pi[base + 1]
            nop = pi[base + 2]
            nx = pi[base + 4]
            off = pi[base + 5]
            ao = off + 3 * nop + 1
            co = ao + nx * nx + nx
            do = co + nx
            xo = do + 1
            acc = pf[do] * hprev[p]
            for j in range(nx):
                acc += pf[co + j] * work[xo + j]
            out_y[k, oax] += acc
        for ax in range(2):
            mk = out_y[k, ax] + noise[k, ax]
            if quantum > 0.0:
                mk = np.round(mk / quantum) * quantum
            out_m[k, ax] = mk
        # 2.-5. the controller of each axis
        for ax in range(2):
            base = ax * 6
            nop = ci[base]
            nqb = ci[base + 1]
            nqa = ci[base + 2]
            ngb = ci[base + 3]
            nga = ci[base + 4]
            off = ci[base + 5]
            ro = off
            wo = off + nop
            so = off + 2 * nop
            oo = off + 3 * nop
            qbo = oo + 3
            qao = qbo + nqb
            gbo = qao + nqa
            gao = gbo + ngb
            acc = 0.0
            for j in range(1, ngb):
                if k - j >= 0:
                    acc += cf[gbo + j] * out_v[k - j, ax]
            for j in range(1, nga):
                if k - j >= 0:
                    acc -= cf[gao + j] * out_yhat[k - j, ax]
            out_yhat[k, ax] = acc
            ek = r[k, ax] - (out_m[k, ax] - acc)
            out_e[k, ax] = ek
            acc = cf[qbo] * ek
            for j in range(1, nqb):
                if k - j >= 0:
                    acc += cf[qbo + j] * out_e[k - j, ax]
            for j in range(1, nqa):
                if k - j >= 0:
                    acc -= cf[qao + j] * out_v[k - j, ax]
            vk = acc
            out_v[k, ax] = vk
            uk = cf[oo]
            for i in range(nop):
                s = cwork[so + i]
                lo = vk - cf[ro + i]
                hi = vk + cf[ro + i]
                if s < lo:
                    s = lo
                elif s > hi:
                    s = hi
                cwork[so + i] = s
                uk += cf[wo + i] * s
            if uk < cf[oo + 1]:
                uk = cf[oo + 1]
            elif uk > cf[oo + 2]:
                uk = cf[oo + 2]
            out_u[k, ax] = uk
        # 6. U_k is applied and held: the plant moves to k + 1
        for p in range(n_paths):
            base = 1 + p * 6
            iax = pi[base]
            nop = pi[base + 2]
            delay = pi[base + 3]
            nx = pi[base + 4]
            off = pi[base + 5]
            uin = out_u[k - delay, iax] if k >= delay else out_u[0, iax]
            if uin < plo:
                uin = plo
            elif uin > phi:
                uin = phi
            h = pf[off + 3 * nop]
            so = off + 2 * nop
            for i in range(nop):
                s = work[so + i]
                rad = pf[off + i]
                lo = uin - rad
                hi = uin + rad
                if s < lo:
                    s = lo
                elif s > hi:
                    s = hi
                work[so + i] = s
                h += pf[off + nop + i] * s
            ao = off + 3 * nop + 1
            bo = ao + nx * nx
            xo = bo + 2 * nx + 1
            for i in range(nx):
                acc = pf[bo + i] * h
                for j in range(nx):
                    acc += pf[ao + i * nx + j] * work[xo + j]
                xtmp[i] = acc
            for i in range(nx):
                work[xo + i] = xtmp[i]
            hprev[p] = h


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
    _closed_loop(plant.ints, plant.floats, controller.ints, controller.floats, r, d, noise_um,
                 float(quantum_um), out["m"], out["y_true"], out["v"], out["u"], out["yhat"], out["e"])
    return out


def simulate_closed_loop(controller, plant, reference, *, disturbance=None,
                         rng: np.random.Generator | None = None, noise_um=None) -> ClosedLoopResult:
    """Run the contract's six-line loop on both axes against the coupled nonlinear plant.

    Parameters
    ----------
    controller : Controller
        The controller (axes ``y`` and ``z``), contract section 3.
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
    Paper fig. 8 and eq. 6; contract section 3.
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
