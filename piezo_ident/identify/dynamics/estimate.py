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
        D(s), D(0) = 1 exactly, with the input delay (``dynamics.delay_s == delay_s``, as the step fit's
        ``StepFit.dynamics_``).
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

    def __post_init__(self) -> None:
        # one convention for every fit: the Dynamics carries the delay it was fitted with
        if self.dynamics.delay_s != float(self.delay_s):
            d = self.dynamics
            object.__setattr__(self, "dynamics", Dynamics(d.zeros, d.poles, d.gain, delay_s=float(self.delay_s),
                                                          extra=d.extra))

    @property
    def orders(self) -> dict:
        return {"zeros": int(self.dynamics.zeros.size), "poles": int(self.dynamics.poles.size)}

    def frequency_response(self, frequency_hz) -> np.ndarray:
        """``K D(j 2 pi f) exp(-j 2 pi f delay_s)`` (continuous time) at the frequencies in Hz."""
        s = 2j * np.pi * np.asarray(frequency_hz, dtype=float)
        return self.static_gain * self.dynamics(s) * np.exp(-s * self.delay_s)

    @property
    def delayed_dynamics(self) -> Dynamics:
        """D(s) with its delay (``Dynamics.delay_s``): what the plant, the internal model and the loop sample.

        The same object as :attr:`dynamics` (kept for the callers that name it so).
        """
        return self.dynamics

    def to_tf(self, pade: int | None = None):
        """The fitted path ``K D(s)`` (times a Padé approximant of order ``pade`` of its delay) for python-control.

        See :meth:`piezo_ident.models.dynamics.Dynamics.to_tf`.
        """
        return self.dynamics.to_tf(self.static_gain, pade=pade)

    def order_selection(self, forced: bool = False) -> dict:
        """The candidates the orders were chosen from, in the shape of the step fit's ``order_selection``."""
        return {"criterion": "BIC", "chosen": [self.orders["zeros"], self.orders["poles"]], "delay": True,
                "forced": bool(forced), "candidates": _jsonable(self.candidates)}

    def section(self) -> dict:
        """The ``axes.<axis>.dynamics`` section of MODEL.json (docs/file-formats.md, MODEL.json)."""
        d = Dynamics(self.dynamics.zeros, self.dynamics.poles, self.dynamics.gain).to_dict()
        d.update({"static_gain": float(self.static_gain), "static_gain_std": float(self.static_gain_std),
                  "delay_s": float(self.delay_s), "delay_std_s": float(self.delay_std_s),
                  "orders": self.orders, "metrics": _jsonable(self.metrics),
                  "uncertainty": _jsonable(self.uncertainty), "modes": _jsonable(self.modes),
                  "candidates": _jsonable(self.candidates), "method": self.method})
        if self.sample_time_s is not None:
            d["sample_time"] = float(self.sample_time_s)
        return d

    def text(self, what: str = "the data") -> str:
        """A few lines like the step fit's: D(s), K, the delay, the modes, the roots with their std, the fit."""
        from piezo_ident.identify.dynamics.text import fmt_root, poly_text

        d, u, m = self.dynamics, self.uncertainty, self.metrics
        lines = [f"D(s) = {d.gain:.6g} · " + poly_text(d.zeros) + " / " + poly_text(d.poles) + "   (D(0) = 1)",
                 f"  static gain K = {self.static_gain:.6g} ± {self.static_gain_std:.2g} µm/V",
                 f"  input delay {1e3 * self.delay_s:.4g} ± {1e3 * self.delay_std_s:.2g} ms"
                 + (f" ({self.delay_s / self.sample_time_s:.3g} samples)" if self.sample_time_s else "")]
        for mode in self.modes:
            lines.append(f"  mode {mode['frequency_hz']:.5g} ± {mode['frequency_std_hz']:.2g} Hz, damping "
                         f"{mode['damping']:.3g} ± {mode['damping_std']:.2g}")
        for kind, roots, stds in (("zero", d.zeros, u.get("zeros_std", [])), ("pole", d.poles, u.get("poles_std", []))):
            for r, sd in zip(roots, stds):
                lines.append(f"  {kind} {fmt_root(r):>22} rad/s  ± {sd[0]:.3g} (re) ± {sd[1]:.3g} (im)")
        if "in_band_error" in m:
            lo, hi = m["band_hz"]
            lines.append(f"  in-band error {100 * m['in_band_error']:.3g} % RMS (|G/H - 1| over {m['n_points']} points "
                         f"of {what}, {lo:.4g}-{hi:.4g} Hz; noise {100 * m['noise_estimate']:.3g} %), "
                         f"{m['weighting']} weighting, fit {m['fit_percent']:.2f} %")
            if m.get("error_all_points") is not None:
                lines.append(f"  error over all measured points {100 * m['error_all_points']:.3g} % RMS")
        elif "relative_error_rms" in m:
            lines.append(f"  fit {m['fit_percent']:.2f} %, relative error {100 * m['relative_error_rms']:.3g} % RMS "
                         f"over {m['n_points']} points of {what}")
        else:
            lines.append(f"  fit {m['fit_percent']:.2f} %, residual RMS {1e3 * m['residual_rms_um']:.3g} nm over "
                         f"{m['n_samples']} samples of {what}"
                         + ("" if self.sample_time_s is None else f", sample time {self.sample_time_s:g} s"))
        return "\n".join(lines)


def warn_not_converged(what: str, message: str) -> None:
    """Say in our words that an optimiser stopped before converging."""
    warnings.warn(f"the {what} stopped before converging ({message}); the model may not be the best one the data "
                  "allow: check its fit, or give the orders explicitly", PiezoIdentWarning, stacklevel=3)
