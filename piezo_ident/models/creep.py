"""Creep: the slow, logarithmic-in-time settling of a piezo after a step, as a linear filter in series.

The creep of a path is a sum of first-order lags on a logarithmic grid of time constants with
non-negative weights (Kuhnen's linear creep operator), applied to the fast model's output ``x`` (the
hysteresis output through D(s))::

    C(s) = 1 + sum_j c_j / (1 + tau_j s),        c_j >= 0,  tau_j > 0

so ``C(inf) = 1``: the fast response (what the sweeps and the short steps see) is the model without
creep, and after a step of ``x`` of size ``dx`` the output keeps moving by
``dx * sum_j c_j (1 - exp(-t / tau_j))``, in the direction of the step.  ``C(0) = 1 + sum_j c_j`` is the
static factor (the fully crept output over the fast one).  The output is linear in the weights, so a fit
of the weights is a constrained linear least squares (:mod:`piezo_ident.identify.creep`).

Sampled (zero-order hold, the sensor convention of :mod:`piezo_ident.models.dynamics`), each lag is
``L_k = a_j L_{k-1} + (1 - a_j) x_{k-1}`` with ``a_j = exp(-T / tau_j)``, exactly the continuous lag
driven by a held input.  Its poles ``a_j`` lie within ``T / tau_j`` of ``z = 1`` (2e-6 for 100 s at
0.2 ms): as one polynomial in z^-1 the filter is destroyed by rounding, so every sampled form here is a
cascade of first-order sections, each pole and zero computed as its distance ``delta = 1 - z`` from
``z = 1`` (full relative precision), in scipy's second-order-section layout.  The inverse ``1 / C(z)``
is the same sections with numerator and denominator swapped: C(z) is minimum phase (its zeros interlace
its poles on the real axis inside the unit circle), so the inverse is stable and exact to rounding.

Since C(s) is rational and in series, a creeping path is also ``D(s) C(s)`` (:meth:`Creep.with_dynamics`):
slow pole-zero pairs added to D(s), renormalised to D(0) = 1 with the static factor moved into the
hysteresis weights.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from piezo_ident.errors import ModelError
from piezo_ident.models.dynamics import check_sample_time as _check_ts

#: the default grid: two time constants per decade from 0.1 s to 100 s
DEFAULT_TIME_CONSTANTS_S = tuple(float(t) for t in np.logspace(-1, 2, 7))


def _vec(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).ravel().copy()


@dataclass(frozen=True)
class Creep:
    """The creep filter ``C(s) = 1 + sum_j weights_j / (1 + time_constants_s_j s)`` of one path.

    Parameters
    ----------
    time_constants_s : array_like, shape (J,)
        The lags' time constants in s, positive and strictly increasing (a logarithmic grid).
    weights : array_like, shape (J,)
        Their weights, >= 0, dimensionless: the fraction of a step each lag adds once settled.
    extra : dict, optional
        Other keys of the model-file section (uncertainties, drift, provenance), kept on a round trip.
    """

    time_constants_s: np.ndarray
    weights: np.ndarray
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        tau, c = _vec(self.time_constants_s), _vec(self.weights)
        if tau.size != c.size:
            raise ModelError(f"the creep has {tau.size} time constants but {c.size} weights")
        if not (np.all(np.isfinite(tau)) and np.all(np.isfinite(c))):
            raise ModelError("the creep's time constants and weights must be finite numbers")
        if np.any(tau <= 0) or np.any(np.diff(tau) <= 0):
            raise ModelError("the creep's time constants must be positive and strictly increasing")
        if np.any(c < 0):
            raise ModelError("the creep's weights must be >= 0 (creep follows the step's direction)")
        tau.setflags(write=False)
        c.setflags(write=False)
        object.__setattr__(self, "time_constants_s", tau)
        object.__setattr__(self, "weights", c)

    # ----------------------------------------------------------------- continuous time
    @property
    def static_factor(self) -> float:
        """``C(0) = 1 + sum(weights)``: the settled output over the fast one."""
        return 1.0 + float(np.sum(self.weights))

    def __call__(self, s) -> np.ndarray:
        """Evaluate C at complex frequencies ``s`` (rad/s)."""
        s = np.asarray(s, dtype=complex)
        return 1.0 + sum(c / (1.0 + t * s) for t, c in zip(self.time_constants_s, self.weights))

    def step_response(self, t_s) -> np.ndarray:
        """Output after a unit step of the fast output at t = 0: ``1 + sum_j c_j (1 - exp(-t / tau_j))``."""
        t = np.maximum(np.asarray(t_s, dtype=float), 0.0)
        return 1.0 + sum(c * -np.expm1(-t / tau) for tau, c in zip(self.time_constants_s, self.weights))

    def _active(self) -> tuple[np.ndarray, np.ndarray]:
        keep = self.weights > 0
        return self.time_constants_s[keep], self.weights[keep]

    def zeros_and_poles(self) -> tuple[np.ndarray, np.ndarray]:
        """Real zeros and poles of C(s) in rad/s (lags of weight 0 cancel and are left out).

        The zeros interlace the poles ``-1 / tau_j``: one between each two neighbours, one beyond the
        fastest; each is bracketed and found by Brent's method.
        """
        tau, c = self._active()
        order = np.argsort(1.0 / tau)
        sigma = 1.0 / tau[order]
        return -_interlaced_roots(sigma, c[order]), -sigma

    def with_dynamics(self, dynamics):
        """The creeping path as one D(s): ``D(s) C(s) / C(0)`` (D(0) = 1 kept) and the factor ``C(0)``.

        Returns
        -------
        (Dynamics, float)
            The combined dynamics (``dynamics``' delay kept) and ``C(0)``, by which the path's hysteresis
            weights and offset must be multiplied so that the path's output is unchanged.
        """
        from piezo_ident.models.dynamics import Dynamics

        z, p = self.zeros_and_poles()
        return (Dynamics(zeros=np.concatenate([dynamics.zeros, z]), poles=np.concatenate([dynamics.poles, p]),
                         delay_s=dynamics.delay_s), self.static_factor)

    # ----------------------------------------------------------------- sampled
    def _deltas(self, sample_time_s: float) -> np.ndarray:
        _check_ts(sample_time_s)
        return -np.expm1(-float(sample_time_s) / self.time_constants_s)

    def lag_responses(self, x, sample_time_s: float) -> np.ndarray:
        """The sampled lags ``L_j[x] - x_0`` of a sequence starting at rest (the fit's regressors).

        Parameters
        ----------
        x : array_like, shape (N,)
            The fast model's output (any unit), at rest at ``x[0]`` before the first sample.
        sample_time_s : float

        Returns
        -------
        numpy.ndarray, shape (N, J)
            Column j: ``L_k = a_j L_{k-1} + (1 - a_j) x_{k-1}`` minus ``x[0]`` (zero at rest).
        """
        from scipy.signal import lfilter

        x = np.asarray(x, dtype=float).ravel()
        d = self._deltas(sample_time_s)
        dx = x - x[0] if x.size else x
        out = np.empty((x.size, d.size))
        for j, dj in enumerate(d):
            out[:, j] = lfilter([0.0, dj], [1.0, dj - 1.0], dx)
        return out

    def simulate(self, x, sample_time_s: float) -> np.ndarray:
        """``C`` applied to the sampled fast output ``x`` (at rest, fully crept, at ``x[0]`` before it).

        Returns ``C(0) x_0 + (x - x_0) + sum_j c_j (L_j[x] - x_0)``, shape (N,).
        """
        x = np.asarray(x, dtype=float).ravel()
        if x.size == 0:
            return x.copy()
        return self.static_factor * x[0] + (x - x[0]) + self.lag_responses(x, sample_time_s) @ self.weights

    def sampled_zeros_poles(self, sample_time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Distances ``delta = 1 - z`` of the zeros and poles of C(z) from z = 1 (ascending poles).

        ``C(z) = 1 + sum_j c_j delta_j / (delta_j - delta)`` at ``z = 1 - delta``: the zeros interlace the
        poles as in continuous time (:meth:`zeros_and_poles`).
        """
        tau, c = self._active()
        d = -np.expm1(-float(sample_time_s) / tau)
        order = np.argsort(d)
        d, c = d[order], c[order]
        return _interlaced_roots(d, c), d

    def sos(self, sample_time_s: float) -> np.ndarray:
        """C(z) as first-order sections in scipy's layout ``[b0, b1, b2, 1, a1, a2]`` (b2 = a2 = 0).

        Section i is ``(1 - zeta_i z^-1) / (1 - a_i z^-1)``; their product is C(z) exactly (C(z) -> 1 as
        z^-1 -> 0).  No creep (all weights 0) is one section ``[1, 0, 0, 1, 0, 0]``.
        """
        _check_ts(sample_time_s)
        dz, dp = self.sampled_zeros_poles(sample_time_s)
        if dp.size == 0:
            return np.array([[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
        return np.array([[1.0, -(1.0 - z), 0.0, 1.0, -(1.0 - p), 0.0] for z, p in zip(dz, dp)])

    def inverse_sos(self, sample_time_s: float) -> np.ndarray:
        """``1 / C(z)``: the sections of :meth:`sos` with numerator and denominator swapped (stable, exact)."""
        s = self.sos(sample_time_s)
        return np.hstack([s[:, 3:], s[:, :3]])

    # ----------------------------------------------------------------- file
    def to_dict(self) -> dict:
        """The ``creep`` section of MODEL.json (docs/file-formats.md)."""
        d = {"time_constants_s": [float(t) for t in self.time_constants_s],
             "weights": [float(c) for c in self.weights],
             "static_factor": self.static_factor}
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Creep":
        """Build from a ``creep`` section; other keys are kept in ``extra``."""
        try:
            known = {"time_constants_s", "weights", "static_factor"}
            return cls(time_constants_s=d["time_constants_s"], weights=d["weights"],
                       extra={k: v for k, v in d.items() if k not in known})
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ModelError):
                raise
            raise ModelError(f"the creep section is not valid: {exc}") from None


def per_decade(fraction: float, time_constants_s=DEFAULT_TIME_CONSTANTS_S) -> Creep:
    """A creep of about ``fraction`` of the step per decade of time over the grid's span.

    Each lag adds its weight over about one decade around its time constant, so a grid of ``n`` lags per
    decade with weights ``fraction / n`` creeps by about ``fraction`` per decade from the first time
    constant to the last (less in the first and last half-decade).
    """
    tau = _vec(time_constants_s)
    if tau.size < 2:
        raise ModelError("a creep per decade needs at least two time constants")
    per = (tau.size - 1) / np.log10(tau[-1] / tau[0])
    return Creep(time_constants_s=tau, weights=np.full(tau.size, float(fraction) / per))


def _interlaced_roots(d: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Roots of ``g(x) = 1 + sum_j c_j d_j / (d_j - x)`` for ascending ``d > 0`` and ``c > 0``.

    One root in each interval ``(d_j, d_{j+1})`` (g runs from -inf to +inf there) and one above ``d_max``
    (g runs from -inf to 1; at ``d_max + 2 sum(c d)`` it is already positive).
    """
    from scipy.optimize import brentq

    if d.size == 0:
        return np.zeros(0)
    w = c * d

    def g(x: float) -> float:
        return 1.0 + float(np.sum(w / (d - x)))

    roots = []
    top = d[-1] + 2.0 * float(np.sum(w))
    for lo, hi, last in [(d[j], d[j + 1], False) for j in range(d.size - 1)] + [(d[-1], top, True)]:
        a = np.nextafter(lo, np.inf)
        b = hi if last else np.nextafter(hi, -np.inf)
        if g(a) >= 0.0:          # a weight too small to move its zero off its pole by one ulp: they cancel
            roots.append(lo)
        elif not last and g(b) <= 0.0:
            roots.append(hi)
        else:
            roots.append(brentq(g, a, b, xtol=1e-300, rtol=4 * np.finfo(float).eps, maxiter=500))
    return np.asarray(roots)
