"""The result of the frequency-response and broadband fits: one dataclass and its MODEL.json section."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.models.dynamics import Dynamics


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


@dataclass(frozen=True)
class DynamicsEstimate:
    """A fitted ``G(s) = K D(s) exp(-s delay_s)`` with D(0) = 1, from a frequency response or a broadband record.

    Attributes
    ----------
    static_gain, static_gain_std : float
        K and its standard deviation, output unit per V (µm/V).
    dynamics : Dynamics
        D(s), D(0) = 1 exactly.
    delay_s, delay_std_s : float
        The input delay in s (>= 0) and its standard deviation.
    uncertainty : dict
        As :func:`root_uncertainty` (the shape the step fit writes; ``synth-imc`` reads ``covariance``).
    metrics : dict
        Fit quality (fit %, residual RMS, noise estimate, relative complex error...), see the fitter.
    candidates : list of dict
        The orders tried and their criteria (:meth:`Candidate.to_dict`); one entry when forced.
    method : str
        How the fit was made, in one sentence.
    sample_time_s : float or None
        Sample time of the data (None for a frequency response without one).
    modes : list of dict
        The complex pole pairs as frequency (Hz) and damping with standard deviations.
    """

    static_gain: float
    static_gain_std: float
    dynamics: Dynamics
    delay_s: float
    delay_std_s: float
    uncertainty: dict
    metrics: dict
    candidates: list
    method: str
    sample_time_s: float | None = None
    modes: list = field(default_factory=list)

    @property
    def orders(self) -> dict:
        return {"zeros": int(self.dynamics.zeros.size), "poles": int(self.dynamics.poles.size)}

    def frequency_response(self, frequency_hz) -> np.ndarray:
        """``K D(j 2 pi f) exp(-j 2 pi f delay_s)`` (continuous time) at the frequencies in Hz."""
        s = 2j * np.pi * np.asarray(frequency_hz, dtype=float)
        return self.static_gain * self.dynamics(s) * np.exp(-s * self.delay_s)

    def section(self) -> dict:
        """The ``axes.<axis>.dynamics`` section of MODEL.json (contract section 4)."""
        d = Dynamics(self.dynamics.zeros, self.dynamics.poles, self.dynamics.gain).to_dict()
        d.update({"static_gain": float(self.static_gain), "static_gain_std": float(self.static_gain_std),
                  "delay_s": float(self.delay_s), "delay_std_s": float(self.delay_std_s),
                  "orders": self.orders, "metrics": _jsonable(self.metrics),
                  "uncertainty": _jsonable(self.uncertainty), "modes": _jsonable(self.modes),
                  "candidates": _jsonable(self.candidates), "method": self.method})
        if self.sample_time_s is not None:
            d["sample_time"] = float(self.sample_time_s)
        return d


def warn_not_converged(what: str, message: str) -> None:
    """Say in our words that an optimiser stopped before converging."""
    warnings.warn(f"the {what} stopped before converging ({message}); the model may not be the best one the data "
                  "allow: check its fit, or give the orders explicitly", PiezoIdentWarning, stacklevel=3)
