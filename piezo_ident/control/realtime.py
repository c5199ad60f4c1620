"""The real-time loop, defined once: the controller of N named axes as flat arrays, and its step, compiled.

This module is the project's one definition of the lines of docs/realtime-loop.md (contract section 3).
:func:`controller_step` runs them for every axis at sample ``k``; the closed-loop simulation
(:mod:`piezo_ident.simulate.loop`) calls it between reading the plant's sensor and advancing the plant,
:meth:`piezo_ident.control.controller.Controller.replay` calls it on given sensor samples
(:func:`replay_packed`), and the C and MATLAB exports and the test reference are held to it by the tests.

Per sample ``k``, for axes ``a = 0 .. N-1`` (in the controller's order)::

    (reference_slew, version 3: r_a below is r'_a, the reference limited to move rho_a T per sample,
     from r'_a = m_a,0 before k = 0, or 0 feedforward only)
    (feedback false, version 3: lines 1-3 skipped, e_a = r_a, no internal model)
    2.-3. for every a:  yhat_a = G[a][a](v_a) + sum_{o != a, present} G[a][o](v_o)   (samples up to k-1)
                        e_a = r_a - (m_a - yhat_a)
    4.-5. for every a:  v_a = Q[a][a](e_a) + sum_{o != a, present} Q[a][o](e_o)
                        U_a = clip(offset_a + sum_i weights_a,i p_a,i(v_a), limits_a)

``Q[a][o]`` and ``G[a][o]`` form an N x N table of filters: the diagonal holds each axis's own
``imc_controller`` and ``internal_model``, the entry ``(a, o)`` the cross terms ``cross.o`` of axis ``a``
(version 2; absent entries are skipped, so a version-1 controller runs exactly the version-1 lines).
The sums run own term first, then the other axes in the controller's order.  Every filter keeps the
history of its own output (a sum of filters is not the history of any of them).

Layout of the packed arrays (written and read by the names below only; numba freezes them as constants):
one ``int64`` array ``[CTRL_N_AXES, ...]``, then one record of ``AXIS_INTS`` per axis at
``CTRL_HEADER + a * AXIS_INTS``, then the table, entry ``(a, o)`` at :func:`term_record`; one ``float64``
array of the numbers the records point into.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from piezo_ident.errors import ModelError
from piezo_ident.models.play import play

# ---------------------------------------------------------------------------------------------- packed layout
#: a fingerprint of this module's source: numba caches a compiled kernel by its own file only, so a kernel of
#: another module that inlines these lines (simulate.loop._closed_loop) is stale after an edit here; packed
#: arrays carry the fingerprint; a kernel compiled with another one refuses them, and is recompiled once
LAYOUT_ID = zlib.crc32(Path(__file__).read_bytes())
CTRL_N_AXES = 0
CTRL_LAYOUT = 1
CTRL_FEEDBACK = 2         # 0: feedforward only (version 3): no sensor, e_k = r_k, no internal models
CTRL_HEADER = 3
# one axis: its compensator and voltage limits
AXIS_N_OPS = 0            # compensator play operators n
AXIS_RADII = 1            # float offsets: radii[n]
AXIS_WEIGHTS = 2          # weights[n]
AXIS_STATE = 3            # play states[n] (initial state; evolves in the kernel's copy)
AXIS_OFFSET = 4           # compensator offset (1)
AXIS_U_LOW = 5            # controller voltage limits (1 each)
AXIS_U_HIGH = 6
AXIS_FWD = 7              # 1 when the axis carries `forward` (version 3: the limits in the loop), else 0
AXIS_FWD_N_OPS = 8        # forward model: play operators n
AXIS_FWD_RADII = 9        # float offsets: radii[n]
AXIS_FWD_WEIGHTS = 10     # weights[n]
AXIS_FWD_STATE = 11       # play states[n] (initial state; evolves in the kernel's copy)
AXIS_FWD_OFFSET = 12      # offset (1)
AXIS_SLEW = 13            # 1 when the axis carries `reference_slew` (version 3), else 0
AXIS_SLEW_F = 14          # float offsets: [rho T, r'_{k-1}] (the second evolves in the kernel's copy)
AXIS_INTS = 15
# a filter record: FILTER_INTS ints: a direct form (b[nb] then a[na], in powers of z^-1; a[0] == 1 is never
# read) when FILTER_NSEC is 0, else FILTER_NSEC second-order sections (b0 b1 b2 a1 a2 each; version 3), with
# two states per section in the working copy
FILTER_B = 0              # float offset of b
FILTER_NB = 1
FILTER_A = 2              # float offset of a
FILTER_NA = 3
FILTER_NSEC = 4           # sections (0: the direct form)
FILTER_SOS = 5            # float offset of the sections [5 * nsec]
FILTER_W = 6              # float offset of their states [2 * nsec] (zeros; evolve in the kernel's copy)
FILTER_INTS = 7
# one entry (a, o) of the table: the filters of axis a fed by axis o (o == a: the axis's own)
TERM_PRESENT = 0          # 1 when the entry holds filters (always on the diagonal)
TERM_Q = 1                # filter record of the imc_controller: e_o -> added to v_a
TERM_G = TERM_Q + FILTER_INTS  # filter record of the internal_model: v_o -> added to yhat_a (b[0] == 0, not read)
TERM_INTS = TERM_G + FILTER_INTS


def _put(floats: list[float], values) -> int:
    """Append ``values`` to the float array under construction; their offset."""
    offset = len(floats)
    floats.extend(float(v) for v in np.ravel(values))
    return offset


def _filter_record(floats: list[float], tf) -> list[int]:
    rec = [0] * FILTER_INTS
    if tf is None:                      # no filter (a feedforward controller's internal model): never read
        return rec
    if tf.sos is not None:
        sos = np.asarray(tf.sos)
        rec[FILTER_NSEC] = int(sos.shape[0])
        rec[FILTER_SOS] = _put(floats, np.column_stack([sos[:, :3], sos[:, 4:]]))
        rec[FILTER_W] = _put(floats, np.zeros(2 * sos.shape[0]))
        return rec
    rec[FILTER_B], rec[FILTER_NB] = _put(floats, tf.b), int(tf.b.size)
    rec[FILTER_A], rec[FILTER_NA] = _put(floats, tf.a), int(tf.a.size)
    return rec


@njit(inline="always", cache=True)
def axis_record(ci, a):  # pragma: no cover - compiled
    """Offset of axis ``a``'s record in the controller ints."""
    return CTRL_HEADER + a * AXIS_INTS


@njit(inline="always", cache=True)
def term_record(ci, a, o):  # pragma: no cover - compiled
    """Offset of the table entry ``(a, o)`` (filters of axis ``a`` fed by axis ``o``) in the controller ints."""
    n = ci[CTRL_N_AXES]
    return CTRL_HEADER + n * AXIS_INTS + (a * n + o) * TERM_INTS


@dataclass(frozen=True)
class PackedController:
    """A controller of N axes as flat arrays (layout: the ``CTRL_*``, ``AXIS_*``, ``TERM_*``, ``FILTER_*`` names).

    Attributes
    ----------
    ints, floats : numpy.ndarray
        The records and the numbers.
    sample_time_s : float
    axes : tuple of str
        The axis names in the order of the records.
    """

    ints: np.ndarray
    floats: np.ndarray
    sample_time_s: float
    axes: tuple = ("y", "z")

    @property
    def n_axes(self) -> int:
        return int(self.ints[CTRL_N_AXES])

    @property
    def has_cross(self) -> bool:
        """True when any off-diagonal entry of the table holds filters (version 2)."""
        n = self.n_axes
        return any(self.ints[CTRL_HEADER + n * AXIS_INTS + (a * n + o) * TERM_INTS + TERM_PRESENT]
                   for a in range(n) for o in range(n) if o != a)


def pack_controller(controller, axes=None) -> PackedController:
    """Pack a :class:`~piezo_ident.control.controller.Controller` into flat arrays.

    The kernel relies on what :class:`~piezo_ident.control.controller.AxisController` and
    :class:`~piezo_ident.control.discrete.DiscreteTF` already guarantee: ``a[0] == 1`` exactly and
    ``internal_model.b[0] == 0`` exactly (it never reads that coefficient), for the cross terms too.

    Parameters
    ----------
    controller : Controller
    axes : sequence of str, optional
        The axes to pack, in this order (default: the controller's own order).  Every axis named by a
        cross term of a packed axis must be packed too.

    Returns
    -------
    PackedController

    Raises
    ------
    ModelError
        When an axis is missing from the controller, or a cross term names an axis not packed.
    """
    names = tuple(controller.axes) if axes is None else tuple(axes)
    for name in names:
        if name not in controller.axes:
            raise ModelError(f"the controller has no axis {name} (it has {', '.join(controller.axes)})")
    n = len(names)
    ints = [0] * (CTRL_HEADER + n * AXIS_INTS + n * n * TERM_INTS)
    ints[CTRL_N_AXES] = n
    ints[CTRL_LAYOUT] = LAYOUT_ID
    ints[CTRL_FEEDBACK] = int(getattr(controller, "feedback", True))
    floats: list[float] = []
    for a, name in enumerate(names):
        c = controller.axes[name]
        comp = c.compensator
        base = CTRL_HEADER + a * AXIS_INTS
        ints[base + AXIS_N_OPS] = comp.n_operators
        ints[base + AXIS_RADII] = _put(floats, comp.radii)
        ints[base + AXIS_WEIGHTS] = _put(floats, comp.weights)
        ints[base + AXIS_STATE] = _put(floats, comp.initial_state)
        ints[base + AXIS_OFFSET] = _put(floats, comp.offset)
        ints[base + AXIS_U_LOW] = _put(floats, c.voltage_limits_v[0])
        ints[base + AXIS_U_HIGH] = _put(floats, c.voltage_limits_v[1])
        fwd = c.forward
        if fwd is not None:
            ints[base + AXIS_FWD] = 1
            ints[base + AXIS_FWD_N_OPS] = fwd.n_operators
            ints[base + AXIS_FWD_RADII] = _put(floats, fwd.radii)
            ints[base + AXIS_FWD_WEIGHTS] = _put(floats, fwd.weights)
            ints[base + AXIS_FWD_STATE] = _put(floats, fwd.initial_state)
            ints[base + AXIS_FWD_OFFSET] = _put(floats, fwd.offset)
        rho = getattr(c, "reference_slew_um_per_s", None)
        if rho is not None:
            ints[base + AXIS_SLEW] = 1
            ints[base + AXIS_SLEW_F] = _put(floats, [slew_step(rho, controller.sample_time_s), 0.0])
        for other in c.cross:
            if other not in names:
                raise ModelError(f"axis {name} has cross terms from axis {other}, which is not in the loop")
        for o, oname in enumerate(names):
            term = c if o == a else c.cross.get(oname)
            if term is None:
                continue
            rec = CTRL_HEADER + n * AXIS_INTS + (a * n + o) * TERM_INTS
            ints[rec + TERM_PRESENT] = 1
            ints[rec + TERM_Q:rec + TERM_Q + FILTER_INTS] = _filter_record(floats, term.imc_controller)
            ints[rec + TERM_G:rec + TERM_G + FILTER_INTS] = _filter_record(floats, term.internal_model)
    return PackedController(np.asarray(ints, dtype=np.int64), np.asarray(floats, dtype=np.float64),
                            float(controller.sample_time_s), names)


def slew_step(rho_um_per_s: float, sample_time_s: float) -> float:
    """``rho T``: how far (µm) the followed reference may move in one sample (the exports use this number)."""
    return float(rho_um_per_s) * float(sample_time_s)


# ---------------------------------------------------------------------------------------------- the lines
@njit(inline="always", cache=True)
def followed_reference(cf, ci, cwork, a, rk, start, k):  # pragma: no cover - compiled
    """``r'_k`` of axis ``a`` for the reference ``rk``: ``rk`` itself without ``reference_slew``; with it
    ``rk`` when within ``rho T`` of ``r'_{k-1}``, else ``r'_{k-1} +- rho T`` (its state moves on: call once per k).

    ``r'_{-1}`` is ``start`` (at ``k == 0``): the sensor's ``m_0`` with a sensor, 0 feedforward only.
    """
    rec = axis_record(ci, a)
    if not ci[rec + AXIS_SLEW]:
        return rk
    fo = ci[rec + AXIS_SLEW_F]
    step = cf[fo]
    prev = start if k == 0 else cwork[fo + 1]
    if rk > prev + step:
        rk = prev + step
    elif rk < prev - step:
        rk = prev - step
    cwork[fo + 1] = rk
    return rk


@njit(inline="always", cache=True)
def max_operators(ci):  # pragma: no cover - compiled
    """The most play operators of any compensator (at least 1): the size of the kernels' scratch."""
    n = 1
    for a in range(ci[CTRL_N_AXES]):
        n = max(n, ci[CTRL_HEADER + a * AXIS_INTS + AXIS_N_OPS])
    return n


@njit(inline="always", cache=True)
def clip(x, lo, hi):  # pragma: no cover - compiled
    """``x`` limited to ``[lo, hi]``."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@njit(inline="always", cache=True)
def weighted_plays(x, f, work, ro, wo, so, nop, acc):  # pragma: no cover - compiled
    """``acc + sum_i w_i p_i`` after moving the play operators (radii ``f[ro:]``, states ``work[so:]``) to ``x``."""
    for i in range(nop):
        s = play(x, f[ro + i], work[so + i])
        work[so + i] = s
        acc += f[wo + i] * s
    return acc


@njit(inline="always", cache=True)
def filter_output(cf, ci, rec, acc, x, y, k, xcol, ycol):  # pragma: no cover - compiled
    """``acc + sum_{j>=1} b_j x[k-j, xcol] - sum_{j>=1} a_j y[k-j, ycol]`` of the filter record at ``ci[rec:]``.

    ``acc`` carries the ``b_0 x_k`` term (0 for a strictly causal filter); samples before k = 0 are 0.
    ``y`` holds the filter's own past output.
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
def sections_output(cf, cwork, ci, rec, x):  # pragma: no cover - compiled
    """The output at k of the sections of the filter record at ``ci[rec:]`` for the input ``x``; no state moves.

    A strictly causal cascade (one section with ``b0 = 0``) gives its output for any ``x`` (0 is passed)."""
    so = ci[rec + FILTER_SOS]
    wo = ci[rec + FILTER_W]
    for i in range(ci[rec + FILTER_NSEC]):
        x = cf[so + 5 * i] * x + cwork[wo + 2 * i]
    return x


@njit(inline="always", cache=True)
def sections_advance(cf, cwork, ci, rec, x):  # pragma: no cover - compiled
    """The sections' states move on with the input ``x`` (transposed direct form II); returns the output."""
    so = ci[rec + FILTER_SOS]
    wo = ci[rec + FILTER_W]
    for i in range(ci[rec + FILTER_NSEC]):
        c = so + 5 * i
        w = wo + 2 * i
        y = cf[c] * x + cwork[w]
        cwork[w] = cf[c + 1] * x - cf[c + 3] * y + cwork[w + 1]
        cwork[w + 1] = cf[c + 2] * x - cf[c + 4] * y
        x = y
    return x


@njit(inline="always", cache=True)
def predict(cf, ci, cwork, rec, x, own, k, xcol, col):  # pragma: no cover - compiled
    """Output at k of a strictly causal filter (an internal model) from the past of its input ``x[:, xcol]``."""
    if ci[rec + FILTER_NSEC]:
        return sections_output(cf, cwork, ci, rec, 0.0)
    return filter_output(cf, ci, rec, 0.0, x, own, k, xcol, col)


@njit(inline="always", cache=True)
def run_filter(cf, ci, cwork, rec, x, own, k, xcol, col):  # pragma: no cover - compiled
    """Output at k of a filter (an IMC controller) for its input ``x[k, xcol]``; sections move on."""
    if ci[rec + FILTER_NSEC]:
        return sections_advance(cf, cwork, ci, rec, x[k, xcol])
    return filter_output(cf, ci, rec, cf[ci[rec + FILTER_B]] * x[k, xcol], x, own, k, xcol, col)


@njit(inline="always", cache=True)
def compensate(cf, ci, cwork, scratch, rec, vk, out_w, k, a):  # pragma: no cover - compiled
    """Line 5 of one axis: the play operators of its compensator, the weighted sum, the clip: U_k.

    With ``forward`` (version 3) also ``w_k`` = the forward model at the applied ``U_k`` into ``out_w[k, a]``,
    and, when ``U_k`` was clipped, the compensator's play operators advance with ``w_k`` instead of ``v_k``
    (from their states at ``k - 1``, kept in ``scratch``).  Without it ``w_k = v_k``.
    """
    nop = ci[rec + AXIS_N_OPS]
    ro = ci[rec + AXIS_RADII]
    wo = ci[rec + AXIS_WEIGHTS]
    so = ci[rec + AXIS_STATE]
    fwd = ci[rec + AXIS_FWD]
    if fwd:
        for i in range(nop):
            scratch[i] = cwork[so + i]
    u = weighted_plays(vk, cf, cwork, ro, wo, so, nop, cf[ci[rec + AXIS_OFFSET]])
    uk = clip(u, cf[ci[rec + AXIS_U_LOW]], cf[ci[rec + AXIS_U_HIGH]])
    if not fwd:
        out_w[k, a] = vk
        return uk
    w = weighted_plays(uk, cf, cwork, ci[rec + AXIS_FWD_RADII], ci[rec + AXIS_FWD_WEIGHTS], ci[rec + AXIS_FWD_STATE],
                       ci[rec + AXIS_FWD_N_OPS], cf[ci[rec + AXIS_FWD_OFFSET]])
    out_w[k, a] = w
    if uk != u:
        for i in range(nop):
            cwork[so + i] = scratch[i]
        weighted_plays(w, cf, cwork, ro, wo, so, nop, 0.0)
    return uk


@njit(inline="always", cache=True)
def controller_step(ci, cf, cwork, scratch, own, r, m, out_v, out_w, out_u, out_yhat, out_e,
                    k):  # pragma: no cover - compiled
    """Lines 2-5 of every axis at sample ``k`` (line 1, ``m[k]``, is read; line 6 is the caller's).

    ``own`` (shape (N, 2 n_axes^2)) holds every filter's own output: column ``2 (a n + o)`` for ``Q[a][o]``,
    the next one for ``G[a][o]``.  ``cwork`` is the working copy of ``cf`` in which the play states evolve,
    ``scratch`` room for one compensator's states.  The internal models are fed ``out_w``: ``w = v``, or with
    ``forward`` the forward model at the applied voltage (version 3).
    """
    n_ax = ci[CTRL_N_AXES]
    if not ci[CTRL_FEEDBACK]:           # feedforward only: lines 1-3 skipped, e_k = r_k
        for a in range(n_ax):
            out_yhat[k, a] = 0.0
            out_e[k, a] = followed_reference(cf, ci, cwork, a, r[k, a], 0.0, k)
    # 2.-3. the prediction and the error of every axis (a cross Q needs the other axis's e_k)
    for a in range(n_ax if ci[CTRL_FEEDBACK] else 0):
        col = 2 * (a * n_ax + a) + 1
        yhat = predict(cf, ci, cwork, term_record(ci, a, a) + TERM_G, out_w, own, k, a, col)
        own[k, col] = yhat
        for o in range(n_ax):
            rec = term_record(ci, a, o)
            if o != a and ci[rec + TERM_PRESENT]:
                col = 2 * (a * n_ax + o) + 1
                g = predict(cf, ci, cwork, rec + TERM_G, out_w, own, k, o, col)
                own[k, col] = g
                yhat += g
        out_yhat[k, a] = yhat
        out_e[k, a] = followed_reference(cf, ci, cwork, a, r[k, a], m[k, a], k) - (m[k, a] - yhat)
    # 4.-5. v_k and the compensator of every axis
    for a in range(n_ax):
        col = 2 * (a * n_ax + a)
        vk = run_filter(cf, ci, cwork, term_record(ci, a, a) + TERM_Q, out_e, own, k, a, col)
        own[k, col] = vk
        for o in range(n_ax):
            rec = term_record(ci, a, o)
            if o != a and ci[rec + TERM_PRESENT]:
                col = 2 * (a * n_ax + o)
                q = run_filter(cf, ci, cwork, rec + TERM_Q, out_e, own, k, o, col)
                own[k, col] = q
                vk += q
        out_v[k, a] = vk
        out_u[k, a] = compensate(cf, ci, cwork, scratch, axis_record(ci, a), vk, out_w, k, a)
    # the internal models in sections take this sample's w (a direct form reads it from out_w's history)
    for a in range(n_ax if ci[CTRL_FEEDBACK] else 0):
        for o in range(n_ax):
            rec = term_record(ci, a, o)
            if ci[rec + TERM_PRESENT] and ci[rec + TERM_G + FILTER_NSEC]:
                sections_advance(cf, cwork, ci, rec + TERM_G, out_w[k, o])


@njit(cache=True, nogil=True, error_model="numpy")
def _replay(ci, cf, r, m, out_v, out_w, out_u, out_yhat, out_e):  # pragma: no cover - compiled
    """The controller alone on given sensor samples ``m`` (shape (N, n_axes)), from rest; 0, or 1 when stale."""
    if ci[CTRL_LAYOUT] != LAYOUT_ID:
        return 1
    n_ax = ci[CTRL_N_AXES]
    cwork = cf.copy()
    scratch = np.empty(max_operators(ci))
    own = np.zeros((r.shape[0], 2 * n_ax * n_ax))
    for k in range(r.shape[0]):
        controller_step(ci, cf, cwork, scratch, own, r, m, out_v, out_w, out_u, out_yhat, out_e, k)
    return 0


def check_layout(status: int, kernel) -> None:
    """Raise when a compiled kernel was built from another version of this module (``status`` 1)."""
    if status:
        import inspect

        where = Path(inspect.getfile(kernel.py_func)).parent / "__pycache__"
        raise ModelError(f"the compiled loop was cached from another version of this package and could not be "
                         f"recompiled; delete the cache files (*.nbi, *.nbc) in {where} and run again")


def replay_packed(pc: PackedController, r: np.ndarray, m: np.ndarray) -> dict:
    """Run the loop's lines on references ``r`` and sensor samples ``m`` (shape (N, n_axes), µm), from rest.

    Returns
    -------
    dict
        ``{'v', 'w', 'u', 'yhat', 'e'}``, each shape (N, n_axes); µm, U in V (``w``: the internal models'
        input, ``v`` without ``forward``).
    """
    r = np.ascontiguousarray(r, dtype=np.float64)
    m = np.ascontiguousarray(m, dtype=np.float64)
    out = {key: np.zeros(r.shape) for key in ("v", "w", "u", "yhat", "e")}
    args = (pc.ints, pc.floats, r, m, out["v"], out["w"], out["u"], out["yhat"], out["e"])
    if _replay(*args):
        _replay.recompile()
        check_layout(_replay(*args), _replay)
    return out
