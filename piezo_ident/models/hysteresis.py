"""The Prandtl-Ishlinskii (PI) hysteresis model and its exact inverse.

A PI model (paper eq. 2) is a weighted sum of play operators plus an offset::

    H[u](k) = offset + sum_i w_i * p_i[u](k - delay)

Its inverse (the compensator, paper eq. 3-5, after Kuhnen and Janocha) is
again a PI model, computed analytically by :meth:`PIModel.inverse`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from piezo_ident.errors import ModelError
from piezo_ident.models.play import pi_output


def delayed(u, delay_samples: int) -> np.ndarray:
    """``u`` delayed by ``delay_samples`` samples: ``u_{k-d}``, with ``u_0`` before the first sample.

    Parameters
    ----------
    u : array_like, shape (N,)
        Input samples.
    delay_samples : int
        The delay d >= 0 (0 returns the input as it is).

    Returns
    -------
    numpy.ndarray, shape (N,)

    References
    ----------
    docs/file-formats.md, MODEL.json (``delay_samples`` of the hysteresis model).
    """
    u = np.asarray(u, dtype=np.float64).ravel()
    d = int(delay_samples)
    if d <= 0 or u.size == 0:
        return u
    return np.concatenate([np.full(min(d, u.size), u[0]), u[: max(u.size - d, 0)]])


def _vec(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).ravel().copy()


@dataclass(frozen=True)
class PIModel:
    """A Prandtl-Ishlinskii model: ``offset + sum_i weights_i * play_{radii_i}[u]``.

    Parameters
    ----------
    radii : array_like, shape (n,)
        Play-operator radii, ascending, ``radii[0] == 0`` for an invertible
        model, in the input unit (V for the actuator model).
    weights : array_like, shape (n,)
        Operator weights (output unit per input unit, e.g. µm/V).
    offset : float
        Output offset, in the output unit.
    initial_state : array_like, shape (n,), optional
        Operator states before the first sample (zeros when omitted).
    delay_samples : int
        Input-to-output delay in samples (``u_0`` is used before the first sample).
    input_unit, output_unit : str
        Units of the input and output, for the record.
    """

    radii: np.ndarray
    weights: np.ndarray
    offset: float = 0.0
    initial_state: np.ndarray | None = None
    delay_samples: int = 0
    input_unit: str = "V"
    output_unit: str = "um"
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        radii = _vec(self.radii)
        weights = _vec(self.weights)
        if radii.shape != weights.shape or radii.size == 0:
            raise ModelError("a PI model needs as many weights as radii, and at least one operator")
        if not (np.all(np.isfinite(radii)) and np.all(np.isfinite(weights))):
            raise ModelError("PI radii and weights must be finite numbers")
        if np.any(radii < 0):
            raise ModelError("PI radii must be non-negative")
        state = np.zeros_like(radii) if self.initial_state is None else _vec(self.initial_state)
        if state.shape != radii.shape:
            raise ModelError("the PI initial state needs one entry per operator")
        if not (np.isfinite(float(self.offset)) and np.all(np.isfinite(state))):
            raise ModelError("the PI offset and initial state must be finite numbers")
        if int(self.delay_samples) < 0:
            raise ModelError(f"the delay of a PI model must be a number of samples >= 0, not {self.delay_samples}")
        object.__setattr__(self, "radii", radii)
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "initial_state", state)
        object.__setattr__(self, "offset", float(self.offset))
        object.__setattr__(self, "delay_samples", int(self.delay_samples))

    @property
    def n_operators(self) -> int:
        """Number of play operators."""
        return int(self.radii.size)

    def output(self, u, *, apply_delay: bool = True) -> np.ndarray:
        """Model output for an input sequence.

        Parameters
        ----------
        u : array_like, shape (N,)
            Input samples, in ``input_unit``.
        apply_delay : bool
            Shift the input by ``delay_samples`` (padding with ``u[0]``).

        Returns
        -------
        numpy.ndarray, shape (N,)
            Output samples, in ``output_unit``.
        """
        u = delayed(u, self.delay_samples if apply_delay else 0)
        return pi_output(u, self.radii, self.weights, self.offset, self.initial_state)

    def __call__(self, u) -> np.ndarray:
        return self.output(u)

    def at_rest(self, u: float = 0.0) -> "PIModel":
        """The model with its operators in the state they take when the input rests at ``u``.

        ``p_i = clip(z_i, u - r_i, u + r_i)``: what the first sample at ``u`` does to the initial
        state.  A fitted model starts in the state of its recording's first sample (a sine that began
        at 5 V); a simulation or a compensator that starts with the actuator at 0 V needs this one.

        Parameters
        ----------
        u : float
            The input it rests at, in ``input_unit``.

        Returns
        -------
        PIModel
        """
        u = float(u)
        return replace(self, initial_state=np.clip(self.initial_state, u - self.radii, u + self.radii))

    def partial_sums(self) -> np.ndarray:
        """Cumulative weights ``S_k = sum_{j<=k} w_j`` (the slopes of the initial loading curve)."""
        return np.cumsum(self.weights)

    def is_decreasing(self) -> bool:
        """True for a falling characteristic (first weight negative): the output falls as the input rises."""
        return bool(self.weights[0] < 0.0)

    def negated(self) -> "PIModel":
        """The model of ``-H[u]``: weights and offset negated (same radii, state and delay)."""
        return replace(self, weights=-self.weights, offset=-self.offset)

    def invertibility_problem(self) -> str | None:
        """Why the analytic inverse does not exist, or ``None`` when it does.

        The inverse exists for a strictly increasing model (``w_1 > 0`` and every
        partial sum ``S_k > 0``) and, by symmetry, for a strictly decreasing one
        (``w_1 < 0`` and every ``S_k < 0``: a device whose output falls as the
        voltage rises).
        """
        if np.any(np.diff(self.radii) < 0):
            return "its radii are not in ascending order"
        if self.radii[0] != 0.0:
            return f"its first radius is {self.radii[0]:g}, not 0 (eq. 4-5 need a linear first operator)"
        if self.weights[0] == 0.0:
            return "its first weight is 0, not positive (or negative, for a falling characteristic)"
        sign, word = (-1.0, "negative") if self.is_decreasing() else (1.0, "positive")
        sums = sign * self.partial_sums()
        bad = np.flatnonzero(sums <= 0.0)
        if bad.size:
            k = int(bad[0])
            return (f"the sum of its first {k + 1} weights is {sign * sums[k]:g}, not {word} like the first weight "
                    f"(the model is not strictly {'de' if sign < 0 else 'in'}creasing there)")
        return None

    def is_invertible(self) -> bool:
        """True when the analytic inverse of eq. 4-5 exists."""
        return self.invertibility_problem() is None

    def inverse(self) -> "PIModel":
        """The exact inverse model (the hysteresis compensator).

        Returns
        -------
        PIModel
            A PI model from the output unit back to the input unit, with the
            inverse initial state, such that ``self(inverse(v)) == v`` for
            every input ``v`` (delay excluded: the delay cannot be inverted).

        Raises
        ------
        ModelError
            When the model is not invertible (see :meth:`invertibility_problem`).

        References
        ----------
        Paper eq. 4-5; Kuhnen and Janocha (2001). The initial state follows
        ``z'_0i = S_i z_0i + sum_{j>i} w_j z_0j``.  A decreasing model
        ``H = -G`` has the inverse ``H^-1[v] = G^-1[-v]``, again a PI model
        (weights and initial state of ``G^-1`` negated), because the play
        operator is odd: ``p_r[-v; -z] = -p_r[v; z]``.
        """
        why = self.invertibility_problem()
        if why is not None:
            raise ModelError(f"the hysteresis model cannot be inverted: {why}")
        if self.is_decreasing():
            g_inv = self.negated().inverse()
            return replace(g_inv, weights=-g_inv.weights, initial_state=-g_inv.initial_state)
        w, r, z0 = self.weights, self.radii, self.initial_state
        s = self.partial_sums()
        n = w.size
        r_inv = np.array([np.sum(w[: k + 1] * (r[k] - r[: k + 1])) for k in range(n)])
        w_inv = np.empty(n)
        w_inv[0] = 1.0 / w[0]
        w_inv[1:] = -w[1:] / (s[1:] * s[:-1])
        tail = np.concatenate([np.cumsum(w[::-1] * z0[::-1])[::-1][1:], [0.0]])  # sum_{j>i} w_j z_0j
        z_inv = s * z0 + tail
        # The model is offset + H0[u]; its inverse is H0^{-1}[v - offset].  Play operators
        # commute with shifts (p_r[v - c] = p_r[v] - c when the state is shifted too), so
        # the shift moves into the initial state and a constant offset.
        return PIModel(
            radii=r_inv,
            weights=w_inv,
            offset=-self.offset * float(np.sum(w_inv)),
            initial_state=z_inv + self.offset,
            delay_samples=0,
            input_unit=self.output_unit,
            output_unit=self.input_unit,
        )

    def to_dict(self) -> dict:
        """The ``hysteresis`` section of MODEL.json (docs/file-formats.md)."""
        d = {
            "radii": [float(x) for x in self.radii],
            "weights": [float(x) for x in self.weights],
            "offset": float(self.offset),
            "initial_state": [float(x) for x in self.initial_state],
            "delay_samples": int(self.delay_samples),
            "input_unit": self.input_unit,
            "output_unit": self.output_unit,
        }
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PIModel":
        """Build a model from a ``hysteresis`` section; extra keys are kept in ``extra``."""
        try:
            known = {"radii", "weights", "offset", "initial_state", "delay_samples", "input_unit", "output_unit"}
            return cls(
                radii=d["radii"],
                weights=d["weights"],
                offset=d.get("offset", 0.0),
                initial_state=d.get("initial_state"),
                delay_samples=d.get("delay_samples", 0),
                input_unit=d.get("input_unit", "V"),
                output_unit=d.get("output_unit", "um"),
                extra={k: v for k, v in d.items() if k not in known},
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ModelError):
                raise
            raise ModelError(f"the hysteresis section is not valid: {exc}") from None
