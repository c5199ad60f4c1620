"""The coupling paths of a MODEL.json in the compensated domain, and what the 2x2 loop does with them.

The loop runs in the compensated domain: axis ``o`` applies ``U_o = H_o⁻¹(v_o)`` (its compensator),
and the coupling path ``U_o -> y_a`` of the model (``axes.<a>.coupling.<o>``: hysteresis ``H_ao``,
dynamics ``D_ao``) turns that into ``D_ao(H_ao(H_o⁻¹(v_o)))``.  :func:`cross_paths` linearises the
static map ``H_ao ∘ H_o⁻¹`` by its least-squares slope over the voltage range (what remains, the
residual hysteresis of the map, is a disturbance the loop rejects), so that the cross path is the
linear ``Ĝ_ao(z) = c_ao z^-d D_ao`` sampled like the direct paths (:func:`cross_internal_model`).

:func:`predict_coupling` is the coupling synth-imc predicts on the identified (linearised) model:
the peak, over a step of one axis, of the other axis's output; :func:`mimo_robustness` the stability
margins of the 2x2 loop (small gain on ``T = Ĝ Q``, a structured-singular-value bound for
independent errors on the four paths, and one for the cross paths alone).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.control.imc.factor import internal_model_tf
from piezo_ident.errors import ModelError
from piezo_ident.io.modelfile import (axis_sample_time, delay_in_samples, hysteresis_delay_s,
                                      operating_voltage, section_sample_time)
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.hysteresis import PIModel

#: a linearised cross gain below this (µm per µm) is no coupling: no cross term is made for it
NEGLIGIBLE_CROSS_GAIN = 1e-9
#: samples per branch of the voltage sweep the static map is linearised on
SWEEP_SAMPLES = 500


@dataclass(frozen=True)
class CrossPath:
    """One coupling path ``U_o -> y_a`` in the compensated domain, linearised.

    Attributes
    ----------
    out_axis, in_axis : str
        ``a`` (the axis whose output it moves) and ``o`` (the axis whose input drives it).
    gain : float
        ``c_ao``: least-squares slope of ``H_ao(H_o⁻¹(v))`` against ``v`` over the voltage range (µm/µm).
    nonlinearity_um : float
        The largest distance of that map from its line over the sweep, µm (what the loop must reject).
    range_um : float
        The range of ``v_o`` swept, µm.
    dynamics : Dynamics
        ``D_ao(s)``, D(0) = 1.
    delay_samples : int
        The hysteresis delay of the path in loop samples.
    internal_model : DiscreteTF
        ``Ĝ_ao(z)``: the cross internal model (strictly causal).
    """

    out_axis: str
    in_axis: str
    gain: float
    nonlinearity_um: float
    range_um: float
    dynamics: Dynamics = field(repr=False)
    delay_samples: int
    internal_model: DiscreteTF = field(repr=False)

    @property
    def key(self) -> str:
        return f"{self.in_axis}->{self.out_axis}"

    def to_dict(self) -> dict:
        return {"from_axis": self.in_axis, "to_axis": self.out_axis, "gain": self.gain,
                "gain_unit": "um/um (compensated input of the other axis to this output)",
                "nonlinearity_um": self.nonlinearity_um, "range_um": self.range_um,
                "delay_samples": self.delay_samples,
                "zeros": [[float(z.real), float(z.imag)] for z in self.dynamics.zeros],
                "poles": [[float(p.real), float(p.imag)] for p in self.dynamics.poles],
                "linearisation": "least-squares slope of H_ao(H_o^-1(v)) over a sweep of the voltage range "
                                 "(rest -> high -> low -> high -> rest)"}


def coupling_sections(model: dict, axes) -> dict:
    """``{(in_axis, out_axis): section}`` of every coupling path between ``axes`` with hysteresis and dynamics."""
    out = {}
    for a in axes:
        for o, sec in (model["axes"].get(a, {}).get("coupling") or {}).items():
            if o in axes and o != a and isinstance(sec, dict) and isinstance(sec.get("hysteresis"), dict) \
                    and isinstance(sec.get("dynamics"), dict):
                out[(o, a)] = sec
    return out


def check_sample_times(model: dict, sections: dict) -> None:
    """Refuse coupling paths fitted at another sample time than the direct paths of the axis they move.

    Like with like: a coupling path's dynamics against the axis's direct dynamics, its hysteresis against
    the direct hysteresis (slow sines are often recorded, or decimated, at another rate than steps), each
    against the axis's sample time when the direct part states none.

    Raises
    ------
    ModelError
        Naming the path, both sample times and what to do.
    """
    for (o, a), sec in sections.items():
        axis = model["axes"][a]
        fallback = axis_sample_time(axis, a)
        for part in ("dynamics", "hysteresis"):
            direct = section_sample_time(axis.get(part), f"axes.{a}.{part}") or fallback
            where = f"axes.{a}.coupling.{o}.{part}"
            ts = section_sample_time(sec[part], where)
            if direct is not None and ts is not None and abs(ts / direct - 1.0) > 1e-9:
                raise ModelError(f"the coupling path from {o} to {a} ({where}) was fitted at a sample time of "
                                 f"{ts:g} s but the direct path of axis {a} (axes.{a}.{part}) at {direct:g} s; fit "
                                 f"the coupling from recordings at {direct:g} s, or design without cross terms "
                                 f"(--decouple off)")


def static_cross_gain(coupling: PIModel, direct_tared: PIModel, limits_v: tuple) -> tuple[float, float, float]:
    """Least-squares slope of ``H_ao(H_o⁻¹(v))`` against ``v`` over the voltage range of the other axis.

    The voltage of the other axis sweeps rest -> high limit -> low limit -> high limit -> rest (the
    virgin branch and a full loop); ``v = H_o(U)`` is the compensator input that asks for ``U`` (the
    compensator is the exact inverse of ``H_o``), the cross output is ``H_ao(U) - H_ao(rest)``.

    Parameters
    ----------
    coupling : PIModel
        ``H_ao`` (V -> µm), at rest at the operating voltage.
    direct_tared : PIModel
        ``H_o`` tared at rest (V -> µm from rest), the model the compensator inverts.
    limits_v : tuple
        ``(low, high)`` voltage limits of the other axis, V.

    Returns
    -------
    gain, nonlinearity_um, range_um : float
        The slope (µm/µm), the largest distance of the map from its least-squares line, the range of v.
    """
    lo, hi = (float(x) for x in limits_v)
    u_op = operating_voltage((lo, hi))
    n = SWEEP_SAMPLES
    u = np.concatenate([np.linspace(u_op, hi, n), np.linspace(hi, lo, 2 * n)[1:], np.linspace(lo, hi, 2 * n)[1:],
                        np.linspace(hi, u_op, n)[1:]])
    v = direct_tared.output(u, apply_delay=False)
    x = coupling.output(u, apply_delay=False) - float(coupling.output(np.array([u_op]), apply_delay=False)[0])
    design = np.column_stack([v, np.ones_like(v)])
    coef, *_ = np.linalg.lstsq(design, x, rcond=None)
    return float(coef[0]), float(np.max(np.abs(design @ coef - x))), float(np.ptp(v))


def cross_internal_model(dynamics: Dynamics, gain: float, sample_time_s: float, delay_samples: int) -> DiscreteTF:
    """``Ĝ_ao(z) = c_ao z^-d D_ao`` sampled like the direct internal model (ZOH, sensor before input)."""
    return internal_model_tf(dynamics, sample_time_s, static_gain=gain, delay_samples=delay_samples)


def cross_paths(model: dict, sections: dict, tared: dict, limits: dict, sample_time_s: float,
                model_ts: dict) -> dict:
    """The linearised cross paths ``{(in_axis, out_axis): CrossPath}`` of a model (negligible ones left out).

    Parameters
    ----------
    model : dict
        The MODEL.json document (checked).
    sections : dict
        :func:`coupling_sections`.
    tared : dict
        ``{axis: PIModel}`` the tared direct hysteresis each compensator inverts.
    limits : dict
        ``{axis: (low, high)}`` voltage limits in V.
    sample_time_s : float
        Loop sample time in s.
    model_ts : dict
        ``{axis: sample time of its direct paths or None}`` (the delays of sections stating none count in it).

    Raises
    ------
    ModelError
        A coupling section that cannot be read.
    """
    out = {}
    for (o, a), sec in sections.items():
        where = f"axes.{a}.coupling.{o}"
        try:
            h = PIModel.from_dict(sec["hysteresis"]).at_rest(operating_voltage(limits[o]))
            dyn = Dynamics.from_dict(sec["dynamics"])
        except ModelError as exc:
            raise ModelError(f"the coupling path from {o} to {a} ({where}): {exc}") from None
        gain, resid, span = static_cross_gain(h, tared[o], limits[o])
        if not math.isfinite(gain) or abs(gain) < NEGLIGIBLE_CROSS_GAIN:
            continue
        hyst_ts = section_sample_time(sec["hysteresis"], f"{where}.hysteresis") or model_ts.get(a) or sample_time_s
        delay, _ = delay_in_samples(hysteresis_delay_s(sec["hysteresis"], hyst_ts, f"{where}.hysteresis"),
                                    sample_time_s)
        out[(o, a)] = CrossPath(out_axis=a, in_axis=o, gain=gain, nonlinearity_um=resid, range_um=span,
                                dynamics=dyn, delay_samples=int(delay),
                                internal_model=cross_internal_model(dyn, gain, sample_time_s, delay))
    return out


# ------------------------------------------------------------------------------------------- the linear 2x2 loop

def _filter_sum(tfs: dict, x: dict, axis: str) -> np.ndarray:
    """``sum_i H[(axis, i)] x_i`` over the entries of ``tfs`` that end on ``axis``."""
    out = 0.0
    for (o, i), tf in tfs.items():
        if o == axis:
            out = out + tf.filter(x[i])
    return np.asarray(out, dtype=float) * np.ones(len(next(iter(x.values()))))


def linear_loop(q: dict, ghat: dict, g: dict, reference: dict, axes=("y", "z")) -> dict:
    """The IMC loop of docs/realtime-loop.md on a linear plant, compensators left out (the compensated domain).

    The loop is ``v = Q (r - (G - Ĝ) v)``, ``y = G v``; ``G - Ĝ`` is strictly causal, so the
    iteration ``v <- Q (r - (G - Ĝ) v)`` from ``v = Q r`` makes one more sample exact at each pass
    and converges geometrically when ``Q (G - Ĝ)`` is small (the cross paths of a piezo stage);
    it stops when a pass changes ``v`` by less than 1e-13 of its size, and after ``N`` passes at
    the latest (then it is exact).

    Parameters
    ----------
    q, ghat, g : dict
        ``{(out_axis, in_axis): DiscreteTF}``: the controller's ``Q`` (error of ``in`` to ``v`` of ``out``), its
        internal model ``Ĝ`` (``v`` of ``in`` to the prediction of ``out``) and the plant ``G`` (``v`` of ``in`` to
        the output of ``out``); missing entries are zero.  ``Ĝ`` and ``G`` strictly causal.
    reference : dict
        ``{axis: r_k}`` in µm, same length N.
    axes : sequence of str

    Returns
    -------
    dict
        ``{axis: output y_k}`` (µm), the plant output at the sensor instants.
    """
    r = {a: np.asarray(reference[a], dtype=float) for a in axes}
    n = r[axes[0]].size
    v = {a: _filter_sum(q, r, a) for a in axes}
    for _ in range(n):
        feedback = {a: _filter_sum(g, v, a) - _filter_sum(ghat, v, a) for a in axes}
        v_new = {a: _filter_sum(q, {i: r[i] - feedback[i] for i in axes}, a) for a in axes}
        change = max(float(np.max(np.abs(v_new[a] - v[a]))) for a in axes)
        size = max(1.0, max(float(np.max(np.abs(v_new[a]))) for a in axes))
        v = v_new
        if change <= 1e-13 * size:
            break
    return {a: _filter_sum(g, v, a) for a in axes}


def predict_coupling(q: dict, ghat: dict, g: dict, n_samples: int, axes=("y", "z")) -> dict:
    """Peak of each axis's output over a unit step of the other axis's reference, on a linear plant.

    Returns
    -------
    dict
        ``{step axis: peak |y_other| / step}``, the convention of the validation's coupling column.
    """
    out = {}
    for a in axes:
        r = {x: np.full(n_samples, 1.0 if x == a else 0.0) for x in axes}
        y = linear_loop(q, ghat, g, r, axes)
        out[a] = float(max(np.max(np.abs(y[o])) for o in axes if o != a))
    return out


# ------------------------------------------------------------------------------------------ stability margins

@dataclass(frozen=True)
class LoopRobustness:
    """Stability margins of the 2x2 IMC loop (model error as relative errors, small-gain theorem).

    With a plant ``G`` instead of the internal model ``Ĝ`` the loop's characteristic equation is
    ``det(I + Q (G - Ĝ)) = 0``.

    Attributes
    ----------
    omega_rad_s : ndarray, shape (M,)
    small_gain : ndarray, shape (M,)
        ``1 / σ̄(T)``, ``T = Ĝ Q``: the largest output-multiplicative error ``G = (I + Δ) Ĝ`` (any 2x2 ``Δ``,
        ``σ̄(Δ)`` below it at every frequency) that keeps the loop stable.
    small_gain_min, small_gain_at_rad_s : float
    paths : ndarray, shape (M,)
        ``1 / μ``: independent relative errors ``G_ij = Ĝ_ij (1 + δ_ij)`` on all four paths, every ``|δ_ij|``
        below it, keep the loop stable (``μ`` bounded from above, so this is guaranteed).
    paths_min, paths_at_rad_s : float
    cross : ndarray, shape (M,)
        The same for errors on the cross paths alone (direct paths as modelled), exact ``μ`` (two blocks).
    cross_min, cross_at_rad_s : float
    """

    omega_rad_s: np.ndarray = field(repr=False)
    small_gain: np.ndarray = field(repr=False)
    small_gain_min: float
    small_gain_at_rad_s: float
    paths: np.ndarray = field(repr=False)
    paths_min: float
    paths_at_rad_s: float
    cross: np.ndarray = field(repr=False)
    cross_min: float
    cross_at_rad_s: float

    def to_dict(self) -> dict:
        hz = 1.0 / (2.0 * math.pi)
        return {"small_gain_min": self.small_gain_min, "small_gain_at_hz": self.small_gain_at_rad_s * hz,
                "paths_relative_error_min": self.paths_min, "paths_at_hz": self.paths_at_rad_s * hz,
                "cross_relative_error_min": self.cross_min, "cross_at_hz": self.cross_at_rad_s * hz,
                "note": "small_gain: 1/max singular value of T = G^ Q, the output-multiplicative model error the "
                        "2x2 loop tolerates; paths: independent relative errors on all four paths tolerated "
                        "(upper bound of the structured singular value); cross: relative errors of the cross "
                        "paths alone tolerated (exact for two blocks)",
                "omega_rad_s": self.omega_rad_s, "small_gain": self.small_gain,
                "paths_relative_error": self.paths, "cross_relative_error": self.cross}


def _matrix(tfs: dict, axes, omega: np.ndarray, ts: float) -> np.ndarray:
    """``(M, 2, 2)`` frequency responses of ``{(out, in): DiscreteTF}`` (zero where absent)."""
    m = np.zeros((omega.size, len(axes), len(axes)), dtype=complex)
    for i, a in enumerate(axes):
        for j, o in enumerate(axes):
            if (a, o) in tfs:
                m[:, i, j] = tfs[(a, o)].freqresp(omega, ts)
    return m


def _mu_upper(m: np.ndarray) -> np.ndarray:
    """Upper bounds of μ, diagonal complex perturbation, for a stack ``(M, n, n)``: σ̄ of the Osborne-scaled matrix.

    Any positive diagonal ``D`` gives ``μ(M) <= σ̄(D M D⁻¹)``; Osborne's iteration balances the row and
    column norms of the off-diagonal part, which brings ``D`` close to the best one.  The Perron bound
    ``ρ(|M|)`` and the unscaled ``σ̄(M)`` are upper bounds too: the smallest of the three is returned.
    """
    sv = lambda x: np.linalg.svd(x, compute_uv=False)[:, 0]  # noqa: E731
    best = np.minimum(sv(m), np.max(np.abs(np.linalg.eigvals(np.abs(m))), axis=1))
    d = np.ones(m.shape[:2])
    eye = np.eye(m.shape[1], dtype=bool)
    for _ in range(40):
        s = d[:, :, None] * m / d[:, None, :]
        off = np.where(eye[None], 0.0, np.abs(s) ** 2)
        rows, cols = np.sqrt(off.sum(axis=2)), np.sqrt(off.sum(axis=1))
        ok = (rows > 0) & (cols > 0)
        d = np.where(ok, d * np.sqrt(np.where(ok, cols, 1.0) / np.where(ok, rows, 1.0)), d)
        d = np.maximum(d / np.max(d, axis=1, keepdims=True), 1e-12)
    return np.minimum(best, sv(d[:, :, None] * m / d[:, None, :]))


def _mu_two_blocks(m: np.ndarray) -> np.ndarray:
    """μ of a stack ``(M, 2, 2)`` for two complex scalar blocks, exact: ``min_d σ̄(diag(d, 1) M diag(1/d, 1))``.

    The two singular values of the scaled matrix have ``σ₁² + σ₂² = |a|² + |d|² + x|b|² + |c|²/x``
    (``x = d²``) and ``σ₁ σ₂ = |det M|``, so ``σ̄`` is smallest where that sum is, at ``x = |c| / |b|``.
    """
    a, b, c, dd = m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1]
    s = np.abs(a) ** 2 + np.abs(dd) ** 2 + 2.0 * np.abs(b) * np.abs(c)
    det = np.abs(a * dd - b * c)
    return np.sqrt(0.5 * (s + np.sqrt(np.maximum(s * s - 4.0 * det * det, 0.0))))


def mimo_robustness(q: dict, ghat: dict, sample_time_s: float, axes=("y", "z")) -> LoopRobustness:
    """Stability margins of the 2x2 IMC loop on 300 log-spaced frequencies up to the Nyquist frequency.

    Parameters
    ----------
    q, ghat : dict
        ``{(out_axis, in_axis): DiscreteTF}`` of the controller (as :func:`linear_loop`).
    sample_time_s : float

    Returns
    -------
    LoopRobustness

    References
    ----------
    Morari and Zafiriou, Robust Process Control (1989), ch. 11 (MIMO IMC, robust stability); Doyle (1982) on μ.
    """
    ts = float(sample_time_s)
    nyq = math.pi / ts
    omega = np.geomspace(nyq * 1e-5, nyq, 300)
    qm, gm = _matrix(q, axes, omega, ts), _matrix(ghat, axes, omega, ts)
    paths = [(i, j) for i in range(len(axes)) for j in range(len(axes)) if (axes[i], axes[j]) in ghat]
    cross = [(i, j) for (i, j) in paths if i != j]
    t = gm @ qm
    sg = 1.0 / np.maximum(np.linalg.svd(t, compute_uv=False)[:, 0], 1e-300)

    def m_of(sel):
        # G - Ĝ = L diag(δ) R over the paths sel: L picks the output row, R = Ĝ_ij e_j^T
        left = np.zeros((len(axes), len(sel)))
        right = np.zeros((omega.size, len(sel), len(axes)), dtype=complex)
        for p, (i, j) in enumerate(sel):
            left[i, p] = 1.0
            right[:, p, j] = gm[:, i, j]
        return right @ qm @ left

    pm = 1.0 / np.maximum(_mu_upper(m_of(paths)), 1e-300)
    if len(cross) > 2:
        cm = 1.0 / np.maximum(_mu_upper(m_of(cross)), 1e-300)
    elif len(cross) == 2:
        cm = 1.0 / np.maximum(_mu_two_blocks(m_of(cross)), 1e-300)
    elif cross:
        cm = 1.0 / np.maximum(np.abs(m_of(cross)[:, 0, 0]), 1e-300)
    else:
        cm = np.full(omega.size, math.inf)
    i, j, c = int(np.argmin(sg)), int(np.argmin(pm)), int(np.argmin(cm))
    return LoopRobustness(omega_rad_s=omega, small_gain=sg, small_gain_min=float(sg[i]),
                          small_gain_at_rad_s=float(omega[i]), paths=pm, paths_min=float(pm[j]),
                          paths_at_rad_s=float(omega[j]), cross=cm, cross_min=float(cm[c]),
                          cross_at_rad_s=float(omega[c]))


def coupled_loop_gain(q: dict, ghat: dict, g: dict, sample_time_s: float, axes=("y", "z")) -> tuple[float, float]:
    """``max_ω σ̄(Q (G - Ĝ))`` and where (rad/s): below 1 the loop is stable on the plant ``G`` (small gain)."""
    ts = float(sample_time_s)
    nyq = math.pi / ts
    omega = np.geomspace(nyq * 1e-5, nyq, 300)
    qm, gm, pm = _matrix(q, axes, omega, ts), _matrix(ghat, axes, omega, ts), _matrix(g, axes, omega, ts)
    gains = np.array([float(np.linalg.svd(qm[k] @ (pm[k] - gm[k]), compute_uv=False)[0]) for k in range(omega.size)])
    k = int(np.argmax(gains))
    return float(gains[k]), float(omega[k])
