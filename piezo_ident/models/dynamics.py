"""The linear dynamic part D(s) of an axis (paper eq. 6-8), with D(0) = 1, and its input delay.

``D(s) = gain * prod(s - zeros) / prod(s - poles)``, zeros and poles in rad/s, any order (zeros <= poles).
The measured output of an axis is ``D(s) exp(-s delay_s)`` applied to its hysteresis output (docs/realtime-loop.md
section 4; ``delay_s`` >= 0, 0 by default).

Sampling convention (docs/realtime-loop.md): the sensor sample ``m_k`` is read at ``t = kT`` *before* the
new input ``u_k`` is applied, so it sees the input ``u_{k-1}`` held over the previous interval.  For a
biproper D(s) this is the left limit ``y(kT-) = C x_k + D u_{k-1}``: the sampled model is strictly causal
(``b[0] == 0``).  Every sampled form (:meth:`Dynamics.sensor_tf`, :meth:`Dynamics.state_space`,
:meth:`Dynamics.sampled`) includes the delay exactly, its fraction of a sample too, through the one ZOH
implementation of :mod:`piezo_ident.models.sampling`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from piezo_ident.errors import ModelError


def _roots(a) -> np.ndarray:
    a = np.asarray(a)
    if a.size == 0:
        return np.zeros(0, dtype=complex)
    if a.ndim == 2 and a.shape[1] == 2:  # [[re, im], ...]
        a = a[:, 0] + 1j * a[:, 1]
    return np.asarray(a, dtype=complex).ravel()


def _conjugate_closed(r: np.ndarray) -> bool:
    return np.allclose(np.sort_complex(r), np.sort_complex(r.conj()), rtol=1e-9, atol=1e-9)


@dataclass(frozen=True)
class Dynamics:
    """A continuous-time transfer function with unit DC gain.

    Parameters
    ----------
    zeros, poles : array_like of complex, or of ``[re, im]`` pairs
        In rad/s; complex ones in conjugate pairs; poles in the open left half-plane.
    gain : float, optional
        High-frequency factor ``k``; computed so that D(0) = 1 when omitted.
        When given it must give D(0) = 1 to 1e-9.
    delay_s : float, optional
        Input delay in s (>= 0): the path is ``D(s) exp(-s delay_s)``.  :meth:`__call__`, :attr:`num` and
        :attr:`den` are the rational part D(s) alone; the sampled forms include the delay, :meth:`to_tf`
        a Padé approximant of it when asked.
    extra : dict, optional
        Other keys of the model-file section (kept on a round trip).
    """

    zeros: np.ndarray
    poles: np.ndarray
    gain: float | None = None
    delay_s: float = 0.0
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        z, p = _roots(self.zeros), _roots(self.poles)
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(p))):
            raise ModelError("zeros and poles of D(s) must be finite")
        if z.size > p.size:
            raise ModelError(f"D(s) has {z.size} zeros and {p.size} poles: it must be proper")
        if not (_conjugate_closed(z) and _conjugate_closed(p)):
            raise ModelError("complex zeros and poles of D(s) must come in conjugate pairs")
        if np.any(p.real >= 0):
            raise ModelError("D(s) must be stable: every pole needs a negative real part")
        if np.any(np.abs(z) == 0):
            raise ModelError("D(s) has a zero at s = 0, so D(0) = 1 is impossible")
        dc = np.real(np.prod(-z) / np.prod(-p))
        k = 1.0 / dc
        if self.gain is not None and not np.isclose(float(self.gain) * dc, 1.0, rtol=1e-9, atol=0):
            raise ModelError(f"D(s) must have D(0) = 1, but gain {self.gain:g} gives D(0) = {self.gain * dc:.6g}")
        try:
            delay = float(self.delay_s)
        except (TypeError, ValueError):
            raise ModelError(f"the delay of D(s) must be a number of seconds, not {self.delay_s!r}") from None
        if not (np.isfinite(delay) and delay >= 0.0):
            raise ModelError(f"the delay of D(s) must be >= 0 s, not {delay:g} s")
        object.__setattr__(self, "zeros", z)
        object.__setattr__(self, "poles", p)
        object.__setattr__(self, "gain", float(k if self.gain is None else self.gain))
        object.__setattr__(self, "delay_s", delay)

    @property
    def num(self) -> np.ndarray:
        """Numerator coefficients in descending powers of s."""
        return self.gain * np.real(np.poly(self.zeros)) if self.zeros.size else np.array([self.gain])

    @property
    def den(self) -> np.ndarray:
        """Denominator coefficients in descending powers of s (monic)."""
        return np.real(np.poly(self.poles))

    @property
    def relative_degree(self) -> int:
        return int(self.poles.size - self.zeros.size)

    def __call__(self, s) -> np.ndarray:
        """Evaluate D at complex frequencies ``s`` (rad/s)."""
        s = np.asarray(s, dtype=complex)
        return np.polyval(self.num, s) / np.polyval(self.den, s)

    def to_tf(self, static_gain: float = 1.0, pade: int | None = None):
        """``K D(s)``, and its delay as a Padé approximant, as a continuous ``control.TransferFunction``.

        Parameters
        ----------
        static_gain : float
            K, the path's static gain (output unit per V, µm/V by default): D(s) has D(0) = 1, K is kept
            beside it by the fits (``static_gain`` of a model-file section, ``StepFit.static_gain_``,
            ``DynamicsEstimate.static_gain``).  The default 1 gives D(s) alone.
        pade : int, optional
            Order N of the Padé approximant of ``exp(-s delay_s)`` (python-control's ``pade``) that
            multiplies the result.  None leaves the delay out: a transfer function of python-control has no
            exact delay.  A delay of 0 needs no approximant (any N gives the same result).

        Returns
        -------
        control.TransferFunction
            ``K num(s) / den(s)`` (:attr:`num`, :attr:`den`, descending powers of s), static gain K,
            times the N-th order Padé approximant of the delay when ``pade`` is given (its static gain is
            1, so the whole has static gain K).

        Raises
        ------
        ModelError
            K not a finite number, or ``pade`` not a positive whole number.

        Notes
        -----
        ``control.sample_system(D.to_tf(), T, method="zoh")`` is python-control's ZOH model,
        ``y_k = C x_k + D u_k``; the project's sensor convention (:meth:`sensor_tf`, the internal
        model) reads the sensor before the new input, ``m_k = C x_k + D u_{k-1}``.  The two
        agree for a strictly proper D(s); for the internal model itself convert
        ``internal_model_tf(...)`` with :meth:`piezo_ident.control.discrete.DiscreteTF.to_tf`.
        The exact delay is in the sampled forms (:meth:`sensor_tf`, :meth:`sampled`), not an approximant.
        """
        import control

        try:
            k = float(static_gain)
        except (TypeError, ValueError):
            k = float("nan")
        if not np.isfinite(k):
            raise ModelError(f"the static gain K must be a finite number, not {static_gain!r}")
        tf = control.tf(k * self.num, self.den)
        if pade is None or self.delay_s == 0.0:
            if pade is not None:
                _check_pade(pade)
            return tf
        num, den = control.pade(self.delay_s, _check_pade(pade))
        return tf * control.tf(num, den)

    def realisation(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """A continuous realisation ``(A, B, C, D)`` of D(s) (without the delay): a cascade of sections.

        Each section is 1 at s = 0 and scaled by its own frequency
        (:func:`piezo_ident.models.sampling.cascade_realisation`); empty matrices for a static D = 1.
        """
        from piezo_ident.models.sampling import cascade_realisation

        if self.poles.size == 0:
            return np.zeros((0, 0)), np.zeros(0), np.zeros(0), 1.0
        return cascade_realisation(self.zeros, self.poles)

    def sampled(self, sample_time_s: float):
        """``D(s) exp(-s delay_s)`` sampled for a loop: whole samples of delay, then a state space.

        Returns
        -------
        piezo_ident.models.sampling.SampledPath
            ``delay_samples`` and ``(a, b, c, d)`` with ``w_k = u_{k - delay_samples}``,
            ``x_{k+1} = a x_k + b w_k``, ``m_k = c x_k + d w_{k-1}``; the fraction of a sample is one
            state of ``x``.
        """
        from piezo_ident.models.sampling import sampled_path

        check_sample_time(sample_time_s)
        return sampled_path(*self.realisation(), sample_time_s, self.delay_s)

    def state_space(self, sample_time_s: float):
        """ZOH state-space matrices ``(A, B, C, D)`` of ``D(s) exp(-s delay_s)`` sampled at ``sample_time_s``.

        The sensor sample at ``k`` is ``C x_k + D u_{k-1}`` (see module docstring), with
        ``x_{k+1} = A x_k + B u_k``; a delay is part of the states (whole samples as a shift register,
        the fraction as in :meth:`sampled`).
        """
        return self.sampled(sample_time_s).with_delay_states()

    def sensor_tf(self, sample_time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Strictly causal sampled model ``(b, a)`` in powers of z^-1, sensor read before the new input.

        ``m(z) = z^-m [C (zI - A)^-1 (G0 + G1 z^-1) + D z^-1] u(z)`` (ZOH, delay ``(m + f) T``:
        :mod:`piezo_ident.models.sampling`), so ``b[0] == 0`` exactly and ``b`` starts with ``m``
        more zeros; ``a[0] == 1``.
        """
        from piezo_ident.models.sampling import zoh_sensor_tf_ss

        check_sample_time(sample_time_s)
        return zoh_sensor_tf_ss(*self.realisation(), self.poles, sample_time_s, self.delay_s,
                                strictly_proper=self.relative_degree > 0)

    def to_dict(self) -> dict:
        """The ``dynamics`` section of MODEL.json (docs/file-formats.md)."""
        d = {
            "gain": float(self.gain),
            "zeros": [[float(x.real), float(x.imag)] for x in self.zeros],
            "poles": [[float(x.real), float(x.imag)] for x in self.poles],
            "num": [float(x) for x in self.num],
            "den": [float(x) for x in self.den],
        }
        if self.delay_s > 0.0:
            d["delay_s"] = float(self.delay_s)
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Dynamics":
        """Build from a ``dynamics`` section; other keys are kept in ``extra``."""
        try:
            known = {"gain", "zeros", "poles", "num", "den", "delay_s"}
            return cls(
                zeros=np.asarray(d["zeros"], dtype=float).reshape(-1, 2),
                poles=np.asarray(d["poles"], dtype=float).reshape(-1, 2),
                gain=d.get("gain"),
                delay_s=d.get("delay_s") or 0.0,
                extra={k: v for k, v in d.items() if k not in known},
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ModelError):
                raise
            raise ModelError(f"the dynamics section is not valid: {exc}") from None


def sensor_tf_coefficients(num, den, sample_time_s: float, delay_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Strictly causal ZOH model ``(b, a)`` of ``num(s)/den(s) exp(-s delay_s)``, sensor read before the new input.

    :meth:`Dynamics.sensor_tf` on raw coefficients, without building a :class:`Dynamics` (no D(0) = 1
    needed): a controllable canonical realisation in ``x = s / omega`` (omega the geometric mean of the
    poles' magnitudes) through the same ZOH of :mod:`piezo_ident.models.sampling`.

    Parameters
    ----------
    num, den : array_like, shape (m+1,), (n+1,)
        Coefficients in descending powers of s, ``m <= n``.
    sample_time_s : float
        Sample time in s.
    delay_s : float
        Input delay in s.

    Returns
    -------
    b, a : ndarray
        Coefficients in powers of z^-1 with ``a[0] == 1`` and ``b[0] == 0``.
    """
    from piezo_ident.models.sampling import canonical_realisation, zoh_sensor_tf_ss

    check_sample_time(sample_time_s)
    num = np.trim_zeros(np.atleast_1d(np.asarray(num, dtype=float)), "f")
    den = np.trim_zeros(np.atleast_1d(np.asarray(den, dtype=float)), "f")
    if num.size > den.size:
        raise ModelError("num(s)/den(s) must be proper")
    poles = np.roots(den) if den.size > 1 else np.zeros(0, dtype=complex)
    mags = np.abs(poles[np.abs(poles) > 0])
    omega = float(np.exp(np.mean(np.log(mags)))) if mags.size else 1.0
    n = den.size - 1
    scale = omega ** np.arange(n, -1, -1, dtype=float)          # p(omega x) in descending powers of x
    num_x = num * scale[den.size - num.size:]
    den_x = den * scale
    if n == 0:
        return zoh_sensor_tf_ss(np.zeros((0, 0)), np.zeros(0), np.zeros(0), num_x[-1] / den_x[0], poles,
                                sample_time_s, delay_s)
    return zoh_sensor_tf_ss(*canonical_realisation(num_x, den_x, omega), poles, sample_time_s, delay_s,
                            strictly_proper=num.size < den.size)


def _check_pade(order) -> int:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise ModelError(f"the Padé order of the delay must be a whole number >= 1, not {order!r}")
    return int(order)


def check_sample_time(sample_time_s: float) -> None:
    """Raise :class:`ModelError` unless ``sample_time_s`` is a positive finite number of seconds."""
    try:
        ok = bool(np.isfinite(float(sample_time_s)) and float(sample_time_s) > 0)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ModelError(f"the sample time must be positive, not {sample_time_s!r}")


def paper_dynamics() -> dict[str, Dynamics]:
    """D_y and D_z of paper eq. 8, renormalised to D(0) = 1 exactly.

    The paper's printed gains give D_y(0) = 1.0065 and D_z(0) = 0.9766.
    """
    dz_zeros = np.roots([1.0, 8997.0, 3e7])
    return {
        "y": Dynamics(zeros=[-7461.0, 3601.0], poles=[-2328.0, -172.0]),
        "z": Dynamics(zeros=dz_zeros, poles=[-1992.0, -165.0]),
    }
