"""Discrete transfer functions in powers of ``z^-1``: the filters the real-time target runs.

:class:`DiscreteTF` is the one representation of ``imc_controller`` and ``internal_model`` (docs/realtime-loop.md
section 3) and of every factor the IMC design works with.  It evaluates, filters, and converts to a
``control.TransferFunction`` of python-control (:meth:`DiscreteTF.to_tf`) for users who continue
the analysis there.

A filter is held either as one polynomial pair ``(b, a)`` or, when ``sos`` is set, as second-order
sections in cascade (contract version 3, scipy's layout ``[b0, b1, b2, 1, a1, a2]`` per row).  With
sections they are the filter: evaluation, poles, the static gain, filtering and the file form use
them, and ``b``, ``a`` are their product expanded, for reading only (a filter of high order or with
poles near ``z = 1`` is broken by rounding as one polynomial: a creep inverse with time constants up to
100 s at 0.2 ms has ``sum(a) = -5.6e-16``).  :meth:`DiscreteTF.from_zpk` builds sections from poles and
zeros without a polynomial in between; :func:`for_target` writes sections wherever a filter needs them.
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
    sos: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.sos is not None:
            sos = _sections(self.sos)
            object.__setattr__(self, "sos", sos)
            bb, aa = np.array([1.0]), np.array([1.0])
            for row in sos:
                bb, aa = np.convolve(bb, row[:3]), np.convolve(aa, row[3:])
            object.__setattr__(self, "b", bb)
            object.__setattr__(self, "a", aa)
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

    @classmethod
    def from_sos(cls, sos) -> "DiscreteTF":
        """From second-order sections ``[[b0, b1, b2, 1, a1, a2], ...]`` (shape (n, 6))."""
        return cls(np.zeros(1), np.ones(1), sos=sos)

    @classmethod
    def from_zpk(cls, zeros, poles, gain: float, delay_samples: int = 0) -> "DiscreteTF":
        """Sections from z-plane zeros, poles (complex ones in conjugate pairs) and a gain, never a polynomial.

        A real pole gets a first-order section of its own (``1 + a1 = 1 - p`` is then exact, where two
        poles near 1 in one section would lose their product ``(1 - p1)(1 - p2)`` to rounding), a
        complex pair a second-order one; each real zero joins the nearest real pole left, each complex
        pair of zeros a complex pair of poles, what is left the sections in order.  ``gain`` multiplies
        the first section.  ``delay_samples`` whole samples of delay are sections ``z^-1`` (``b0 = 0``).

        Raises
        ------
        ModelError
            More zeros than poles, or complex values without their conjugates.
        """
        zeros = np.asarray(zeros, dtype=complex).ravel()
        poles = np.asarray(poles, dtype=complex).ravel()
        if zeros.size > poles.size:
            raise ModelError("a causal filter needs no more zeros than poles")

        def split(x, what):
            real = sorted(float(v.real) for v in x if v.imag == 0.0)
            upper = [v for v in x if v.imag > 0.0]
            if len(upper) != sum(1 for v in x if v.imag < 0.0):
                raise ModelError(f"the complex {what} must come in conjugate pairs")
            return real, upper

        rz, cz = split(zeros, "zeros")
        rp, cp = split(poles, "poles")
        rows = []
        for pc in cp:                                    # complex pole pairs, with a complex zero pair if any
            den = [1.0, -2.0 * pc.real, abs(pc) ** 2]
            if cz:
                zc = cz.pop(0)
                num = [1.0, -2.0 * zc.real, abs(zc) ** 2]
            elif len(rz) >= 2:
                z1, z2 = rz.pop(), rz.pop()
                num = [1.0, -(z1 + z2), z1 * z2]
            elif rz:
                num = [1.0, -rz.pop(), 0.0]
            else:
                num = [1.0, 0.0, 0.0]
            rows.append(num + den)
        for p in rp:                                     # real poles, one section each, with the nearest real zero
            den = [1.0, -p, 0.0]
            if rz:
                i = int(np.argmin([abs(z - p) for z in rz]))
                num = [1.0, -rz.pop(i), 0.0]
            elif cz:
                raise ModelError("a complex pair of zeros needs a complex pair of poles to share a section")
            else:
                num = [1.0, 0.0, 0.0]
            rows.append(num + den)
        if not rows:
            rows.append([1.0, 0.0, 0.0, 1.0, 0.0, 0.0])
        sos = np.array(rows, dtype=float)
        sos[0, :3] *= float(gain)
        delays = np.tile([0.0, 1.0, 0.0, 1.0, 0.0, 0.0], (int(delay_samples), 1))
        return cls.from_sos(np.vstack([sos, delays]) if delay_samples else sos)

    @property
    def is_sections(self) -> bool:
        """True when the filter is held as second-order sections (contract version 3)."""
        return self.sos is not None

    @property
    def order(self) -> int:
        """The number of poles (the length of ``a`` less one; two per section)."""
        return 2 * int(self.sos.shape[0]) if self.sos is not None else int(self.a.size) - 1

    @property
    def is_strictly_causal(self) -> bool:
        """True when ``b[0] == 0`` exactly (with sections: one section has ``b0 == 0``)."""
        if self.sos is not None:
            return bool(np.any(self.sos[:, 0] == 0.0))
        return bool(self.b[0] == 0.0)

    def dc_gain(self) -> float:
        """The static gain ``H(z = 1) = sum(b) / sum(a)`` (inf when ``sum(a) == 0``); per section with sections."""
        if self.sos is not None:
            g = 1.0
            for row in self.sos:
                den = float(np.sum(row[3:]))
                if den == 0.0:
                    return math.inf
                g *= float(np.sum(row[:3])) / den
            return g
        den = float(np.sum(self.a))
        num = float(np.sum(self.b))
        return math.inf if den == 0.0 else num / den

    def evaluate(self, z) -> np.ndarray:
        """``H(z)`` at complex points ``z`` (array_like)."""
        zi = 1.0 / np.asarray(z, dtype=complex)
        if self.sos is not None:
            h = np.ones_like(zi)
            for row in self.sos:
                h = h * np.polyval(row[2::-1], zi) / np.polyval(row[:2:-1], zi)
            return h
        return np.polyval(self.b[::-1], zi) / np.polyval(self.a[::-1], zi)

    def freqresp(self, omega_rad_s, sample_time_s: float) -> np.ndarray:
        """``H(e^{j omega T})`` for angular frequencies ``omega_rad_s`` (rad/s)."""
        return self.evaluate(np.exp(1j * np.asarray(omega_rad_s, dtype=float) * float(sample_time_s)))

    def filter(self, x) -> np.ndarray:
        """Output for the input sequence ``x`` (shape (N,)), starting at rest."""
        from scipy.signal import lfilter, sosfilt

        if self.sos is not None:
            return sosfilt(np.array(self.sos), np.asarray(x, dtype=np.float64))
        return lfilter(self.b, self.a, np.asarray(x, dtype=np.float64))

    def poles(self) -> np.ndarray:
        """Poles in the z-plane (computed once per filter: the IMC design asks for them thousands of times)."""
        p = self.__dict__.get("_poles")
        if p is None and self.sos is not None:
            p = np.concatenate([np.roots(np.trim_zeros(row[3:], "b")) if np.any(row[4:] != 0) else
                                np.zeros(0, dtype=complex) for row in self.sos]).astype(complex)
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
        """``{"b": [...], "a": [...]}`` as plain floats, or ``{"sos": [[...], ...]}`` for sections."""
        if self.sos is not None:
            return {"sos": [[float(x) for x in row] for row in self.sos]}
        return {"b": [float(x) for x in self.b], "a": [float(x) for x in self.a]}

    @classmethod
    def from_dict(cls, d: dict) -> "DiscreteTF":
        """From ``{"b": [...], "a": [...]}`` (``a[0]`` must be 1) or ``{"sos": [[b0, b1, b2, 1, a1, a2], ...]}``."""
        if "sos" in d:
            return cls.from_sos(d["sos"])
        return cls(d["b"], d["a"])


def _sections(x) -> np.ndarray:
    try:
        sos = np.array(x, dtype=np.float64, ndmin=2)
    except (TypeError, ValueError):
        raise ModelError("second-order sections must be rows of six numbers [b0, b1, b2, a0, a1, a2]") from None
    if sos.ndim != 2 or sos.shape[1] != 6 or sos.shape[0] == 0:
        raise ModelError("second-order sections must be rows of six numbers [b0, b1, b2, a0, a1, a2]")
    if not np.all(np.isfinite(sos)):
        raise ModelError("second-order sections must hold finite numbers")
    if np.any(sos[:, 3] != 1.0):
        raise ModelError("every second-order section needs a0 = 1")
    sos = sos.copy()
    sos.setflags(write=False)
    return sos


def _as_sections(tf: DiscreteTF) -> np.ndarray:
    """Sections of a filter: its own, or factored from ``(b, a)`` (:func:`scipy.signal.tf2sos`)."""
    from scipy.signal import tf2sos

    if tf.sos is not None:
        return np.asarray(tf.sos)
    if not np.any(tf.b != 0.0):
        return np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
    size = max(tf.b.size, tf.a.size)
    sos = tf2sos(np.pad(tf.b, (0, size - tf.b.size)), np.pad(tf.a, (0, size - tf.a.size)))
    # tf2sos keeps the leading zeros of b as a section with b0 = 0 only when they are whole sections
    return np.asarray(sos, dtype=float)


def series(*tfs: DiscreteTF) -> DiscreteTF:
    """The product ``H_1(z) H_2(z) ...`` of discrete transfer functions.

    Coefficients convolved; when any factor is in sections, the sections of all factors in cascade.
    """
    if any(tf.sos is not None for tf in tfs):
        return DiscreteTF.from_sos(np.vstack([_as_sections(tf) for tf in tfs]))
    b, a = np.array([1.0]), np.array([1.0])
    for tf in tfs:
        b, a = np.convolve(b, tf.b), np.convolve(a, tf.a)
    return DiscreteTF(b, a)


#: a pole this close to z = 1 (|1 - p|) makes a writer use sections (a creep pole at 0.2 ms and 0.2 s: 1e-3)
NEAR_ONE = 1e-2


def needs_sections(tf: DiscreteTF, near_one: float = NEAR_ONE) -> bool:
    """True when a filter held as one polynomial is above second order or has a pole within ``near_one`` of 1."""
    if tf.sos is not None:
        return False
    if tf.a.size > 3:
        return True
    p = tf.poles()
    return bool(p.size and np.min(np.abs(1.0 - p)) < near_one)


def for_target(tf: DiscreteTF, near_one: float = NEAR_ONE) -> DiscreteTF:
    """The filter as a writer puts it into CONTROLLER.json: in sections when :func:`needs_sections`, else as is.

    Factoring ``(b, a)`` keeps what the polynomial still holds; a filter whose polynomial is already
    broken by rounding must be built in sections from its poles and zeros (:meth:`DiscreteTF.from_zpk`).
    A strictly causal filter stays strictly causal (a section with ``b0 = 0`` in front when the factoring
    does not give one).
    """
    if not needs_sections(tf, near_one):
        return tf
    sos = _as_sections(tf)
    if tf.is_strictly_causal and not np.any(sos[:, 0] == 0.0):
        # b = z^-d b'(z): factor b' and put the delay in a section of its own
        d = int(np.argmax(tf.b != 0.0))
        inner = DiscreteTF(tf.b[d:], tf.a)
        rows = [_as_sections(inner)] + [np.array([[0.0, 1.0, 0.0, 1.0, 0.0, 0.0]])] * d
        sos = np.vstack(rows)
    return DiscreteTF.from_sos(sos)
