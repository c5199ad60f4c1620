"""Discrete transfer functions in powers of ``z^-1``: the filters the real-time target runs.

:class:`DiscreteTF` is the one representation of ``imc_controller`` and ``internal_model`` (docs/realtime-loop.md
section 3) and of every factor the IMC design works with.  It evaluates, filters, and converts to a
``control.TransferFunction`` of python-control (:meth:`DiscreteTF.to_tf`) for users who continue
the analysis there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import ModelError


def _coeffs(x, what: str) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64).ravel().copy()
    except (TypeError, ValueError):
        raise ModelError(f"{what} must be a list of numbers") from None
    if arr.size == 0:
        raise ModelError(f"{what} must hold at least one coefficient")
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{what} must hold finite numbers")
    return arr


@dataclass(frozen=True)
class DiscreteTF:
    """A discrete transfer function in powers of ``z^-1`` with ``a[0] == 1``.

    ``a[0] x_k + a[1] x_{k-1} + ... = b[0] e_k + b[1] e_{k-1} + ...``

    Parameters
    ----------
    b : array_like, shape (nb,)
        Numerator coefficients (powers of z^-1).
    a : array_like, shape (na,)
        Denominator coefficients, ``a[0] == 1`` exactly (use :meth:`normalised` otherwise).
    """

    b: np.ndarray
    a: np.ndarray

    def __post_init__(self) -> None:
        b = _coeffs(self.b, "the numerator b")
        a = _coeffs(self.a, "the denominator a")
        if a[0] != 1.0:
            raise ModelError(f"a transfer function needs a[0] = 1, not {a[0]:g}")
        # read-only: the poles are computed once (poles()), so the coefficients must not change under them
        b, a = b.copy(), a.copy()
        b.setflags(write=False)
        a.setflags(write=False)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "a", a)

    @classmethod
    def normalised(cls, b, a) -> "DiscreteTF":
        """Build from any ``(b, a)`` with ``a[0] != 0``, dividing both by ``a[0]``."""
        a = _coeffs(a, "the denominator a")
        if a[0] == 0.0:
            raise ModelError("a transfer function needs a[0] != 0")
        a0 = a[0]
        a = a / a0
        a[0] = 1.0
        return cls(_coeffs(b, "the numerator b") / a0, a)

    @property
    def is_strictly_causal(self) -> bool:
        """True when ``b[0] == 0`` exactly (the output at k depends on inputs before k only)."""
        return bool(self.b[0] == 0.0)

    def dc_gain(self) -> float:
        """The static gain ``H(z = 1) = sum(b) / sum(a)`` (inf when ``sum(a) == 0``)."""
        den = float(np.sum(self.a))
        num = float(np.sum(self.b))
        return math.inf if den == 0.0 else num / den

    def evaluate(self, z) -> np.ndarray:
        """``H(z)`` at complex points ``z`` (array_like)."""
        zi = 1.0 / np.asarray(z, dtype=complex)
        return np.polyval(self.b[::-1], zi) / np.polyval(self.a[::-1], zi)

    def freqresp(self, omega_rad_s, sample_time_s: float) -> np.ndarray:
        """``H(e^{j omega T})`` for angular frequencies ``omega_rad_s`` (rad/s)."""
        return self.evaluate(np.exp(1j * np.asarray(omega_rad_s, dtype=float) * float(sample_time_s)))

    def filter(self, x) -> np.ndarray:
        """Output for the input sequence ``x`` (shape (N,)), starting at rest."""
        from scipy.signal import lfilter

        return lfilter(self.b, self.a, np.asarray(x, dtype=np.float64))

    def poles(self) -> np.ndarray:
        """Poles in the z-plane (computed once per filter: the IMC design asks for them thousands of times)."""
        p = self.__dict__.get("_poles")
        if p is None:
            p = np.roots(np.trim_zeros(self.a, "b")) if self.a.size > 1 else np.zeros(0, dtype=complex)
            object.__setattr__(self, "_poles", p)
        return p.copy()

    def zeros(self) -> np.ndarray:
        """Finite zeros in the z-plane (leading zeros of ``b`` are delays, not zeros)."""
        b = np.trim_zeros(np.trim_zeros(self.b, "f"), "b")
        return np.roots(b) if b.size > 1 else np.zeros(0, dtype=complex)

    def is_stable(self) -> bool:
        """True when every pole (:meth:`poles`) lies strictly inside the unit circle.

        The poles are the eigenvalues of the companion matrix (``numpy.roots``), exact to rounding
        for separate poles; a cluster of ``n`` poles within about ``eps^(1/n)`` of the circle (a
        slow filter of high order: ``(1 - α z^-1)^3`` with ``1 - α < 1e-5``) is at the limit of
        what double-precision coefficients can say, there neither this nor any test on the
        stored coefficients in floating point is reliable.

        Returns
        -------
        bool
        """
        p = self.poles()
        return bool(p.size == 0 or np.max(np.abs(p)) < 1.0)

    def to_tf(self, sample_time_s: float):
        """This filter as a discrete ``control.TransferFunction`` of python-control.

        ``b`` and ``a`` are in powers of ``z^-1``; python-control wants descending powers of ``z``.
        Both are multiplied by ``z^N``, ``N = max(len(b), len(a)) - 1``: the shorter one is padded
        with zeros at the end, so that ``b = [0, 0.4], a = [1, -0.6]`` becomes ``0.4 / (z - 0.6)``
        and ``b = [1], a = [1, -0.5, 0.06]`` becomes ``z^2 / (z^2 - 0.5 z + 0.06)``.

        Parameters
        ----------
        sample_time_s : float
            Sample time in s (the ``dt`` of the result).

        Returns
        -------
        control.TransferFunction
            With ``H(e^{jωT})`` equal to :meth:`freqresp` and the same step response as :meth:`filter`.

        Raises
        ------
        ModelError
            A sample time that is not a positive number of seconds.
        """
        import control

        ts = float(sample_time_s)
        if not (math.isfinite(ts) and ts > 0):
            raise ModelError(f"the sample time must be a positive number of seconds, not {sample_time_s!r}")
        n = max(self.b.size, self.a.size)
        num = np.concatenate([self.b, np.zeros(n - self.b.size)])
        den = np.concatenate([self.a, np.zeros(n - self.a.size)])
        return control.tf(num, den, ts)

    def to_dict(self) -> dict:
        """``{"b": [...], "a": [...]}`` as plain floats."""
        return {"b": [float(x) for x in self.b], "a": [float(x) for x in self.a]}

    @classmethod
    def from_dict(cls, d: dict) -> "DiscreteTF":
        """From ``{"b": [...], "a": [...]}`` (``a[0]`` must be 1)."""
        return cls(d["b"], d["a"])


def series(*tfs: DiscreteTF) -> DiscreteTF:
    """The product ``H_1(z) H_2(z) ...`` of discrete transfer functions (coefficients convolved)."""
    b, a = np.array([1.0]), np.array([1.0])
    for tf in tfs:
        b, a = np.convolve(b, tf.b), np.convolve(a, tf.a)
    return DiscreteTF(b, a)
