"""The linear dynamic part D(s) of an axis (paper eq. 6-8), with D(0) = 1.

``D(s) = gain * prod(s - zeros) / prod(s - poles)``, zeros and poles in rad/s.
The measured output of an axis is D(s) applied to its hysteresis output.

Sampling convention (contract section 3): the sensor sample ``m_k`` is read
at ``t = kT`` *before* the new input ``u_k`` is applied, so it sees the
input ``u_{k-1}`` held over the previous interval.  For a biproper D(s)
this is the left limit ``y(kT-) = C x_k + D u_{k-1}``: the sampled model is
strictly causal (``b[0] == 0``).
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
    """

    zeros: np.ndarray
    poles: np.ndarray
    gain: float | None = None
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
        object.__setattr__(self, "zeros", z)
        object.__setattr__(self, "poles", p)
        object.__setattr__(self, "gain", float(k if self.gain is None else self.gain))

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

    def to_tf(self):
        """D(s) as a continuous ``control.TransferFunction`` of python-control.

        Returns
        -------
        control.TransferFunction
            ``num(s) / den(s)`` (:attr:`num`, :attr:`den`, descending powers of s), D(0) = 1.

        Notes
        -----
        ``control.sample_system(D.to_tf(), T, method="zoh")`` is python-control's ZOH model,
        ``y_k = C x_k + D u_k``; the project's sensor convention (:meth:`sensor_tf`, the internal
        model) reads the sensor before the new input, ``m_k = C x_k + D u_{k-1}``.  The two
        agree for a strictly proper D(s); for the internal model itself convert
        ``internal_model_tf(...)`` with :meth:`piezo_ident.control.discrete.DiscreteTF.to_tf`.
        """
        import control

        return control.tf(self.num, self.den)

    def state_space(self, sample_time_s: float):
        """ZOH state-space matrices ``(A, B, C, D)`` of D sampled at ``sample_time_s``.

        The sensor sample at ``k`` is ``C x_k + D u_{k-1}`` (see module docstring),
        with ``x_{k+1} = A x_k + B u_k``.
        """
        from scipy.signal import cont2discrete, tf2ss

        if not sample_time_s > 0:
            raise ModelError("the sample time must be positive")
        a, b, c, d = tf2ss(self.num, self.den)
        ad, bd, cd, dd, _ = cont2discrete((a, b, c, d), float(sample_time_s), method="zoh")
        return ad, bd.ravel(), cd.ravel(), float(np.asarray(dd).ravel()[0])

    def sensor_tf(self, sample_time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Strictly causal sampled model ``(b, a)`` in powers of z^-1, sensor read before the new input.

        ``m(z) = [C (zI - A)^-1 B + D z^-1] u(z)`` (ZOH), so ``b[0] == 0`` exactly.
        """
        return sensor_tf_coefficients(self.num, self.den, sample_time_s)

    def to_dict(self) -> dict:
        """The contract's ``dynamics`` section (model.json, section 4)."""
        d = {
            "gain": float(self.gain),
            "zeros": [[float(x.real), float(x.imag)] for x in self.zeros],
            "poles": [[float(x.real), float(x.imag)] for x in self.poles],
            "num": [float(x) for x in self.num],
            "den": [float(x) for x in self.den],
        }
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Dynamics":
        """Build from a ``dynamics`` section; other keys are kept in ``extra``."""
        try:
            known = {"gain", "zeros", "poles", "num", "den"}
            return cls(
                zeros=np.asarray(d["zeros"], dtype=float).reshape(-1, 2),
                poles=np.asarray(d["poles"], dtype=float).reshape(-1, 2),
                gain=d.get("gain"),
                extra={k: v for k, v in d.items() if k not in known},
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ModelError):
                raise
            raise ModelError(f"the dynamics section is not valid: {exc}") from None


def sensor_tf_coefficients(num, den, sample_time_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Strictly causal ZOH model ``(b, a)`` of ``num(s)/den(s)``, sensor read before the new input.

    The function behind :meth:`Dynamics.sensor_tf`, usable on raw coefficients
    without building a :class:`Dynamics`.  The step fitter's inner loop uses its own
    compiled, frequency-scaled twin (``piezo_ident.identify.dynamics.layout.sensor_tf_x``; a
    property test holds the two together).

    Parameters
    ----------
    num, den : array_like, shape (m+1,), (n+1,)
        Coefficients in descending powers of s, ``m <= n``.
    sample_time_s : float
        Sample time in s.

    Returns
    -------
    b, a : ndarray
        Coefficients in powers of z^-1 with ``a[0] == 1`` and ``b[0] == 0``:
        ``m(z) = [C (zI - A)^-1 B + D z^-1] u(z)``.
    """
    if not sample_time_s > 0:
        raise ModelError("the sample time must be positive")
    numd, dend = _zoh(np.atleast_1d(np.asarray(num, dtype=float)), np.atleast_1d(np.asarray(den, dtype=float)),
                      float(sample_time_s))
    numd = np.concatenate([np.zeros(dend.size - numd.size), numd])
    dd = numd[0] / dend[0]
    b = np.concatenate([numd - dd * dend, [0.0]]) + np.concatenate([[0.0], dd * dend])
    b[0] = 0.0
    a = np.concatenate([dend, [0.0]])
    a = np.trim_zeros(a, "b")
    return b / a[0], a / a[0]


def _zoh(num: np.ndarray, den: np.ndarray, sample_time_s: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH model of ``num(s)/den(s)``: ``(numd, dend)`` in powers of z^-1 (what scipy's ``cont2discrete`` gives).

    The controllable canonical form ``(A, B, C, D)`` sampled through the exponential of the block
    matrix ``[[A, B], [0, 0]] T`` (Van Loan), then ``dend = det(zI - A_d)`` and
    ``numd = det(zI - A_d + B_d C) + (D - 1) dend``; without scipy.signal, whose import is slow.
    """
    from scipy.linalg import expm

    num, den = num / den[0], den / den[0]
    n = den.size - 1
    if n == 0:
        return num[-1:].copy(), np.ones(1)
    num = np.concatenate([np.zeros(n + 1 - num.size), num])
    d_ff = num[0]
    c = num[1:] - d_ff * den[1:]
    m = np.zeros((n + 1, n + 1))
    m[0, :n] = -den[1:]
    m[1:n, : n - 1] = np.eye(n - 1)
    m[0, n] = 1.0
    e = expm(m * sample_time_s)
    a_d, b_d = e[:n, :n], e[:n, n]
    dend = np.real(np.poly(a_d))
    numd = np.real(np.poly(a_d - np.outer(b_d, c))) + (d_ff - 1.0) * dend
    return numd, dend


def paper_dynamics() -> dict[str, Dynamics]:
    """D_y and D_z of paper eq. 8, renormalised to D(0) = 1 exactly.

    The paper's printed gains give D_y(0) = 1.0065 and D_z(0) = 0.9766.
    """
    dz_zeros = np.roots([1.0, 8997.0, 3e7])
    return {
        "y": Dynamics(zeros=[-7461.0, 3601.0], poles=[-2328.0, -172.0]),
        "z": Dynamics(zeros=dz_zeros, poles=[-1992.0, -165.0]),
    }
