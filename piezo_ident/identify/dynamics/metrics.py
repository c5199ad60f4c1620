"""How well a fitted D(s) and K describe recordings: fit percentage, residual RMS, the static gain."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FitMetrics:
    """What tfest/compare users read: fit percentage, residual RMS, sizes.

    ``fit_percent``, ``residual_rms_um`` and ``n_samples`` are over every sample of the records;
    ``n_rows_fitted`` is the number of rows the optimiser and the covariance used (each transient
    sample, block means of the settled parts), ``resolved_samples_per_step`` how many samples after
    each step were kept one by one.
    """

    fit_percent: float
    residual_rms_um: float
    n_samples: int
    n_parameters: int
    per_record_fit_percent: list = field(default_factory=list)
    n_rows_fitted: int = 0
    resolved_samples_per_step: int = 0

    def to_dict(self) -> dict:
        return {"fit_percent": self.fit_percent, "residual_rms_um": self.residual_rms_um,
                "n_samples": self.n_samples, "n_parameters": self.n_parameters,
                "per_record_fit_percent": list(self.per_record_fit_percent),
                "n_rows_fitted": self.n_rows_fitted, "resolved_samples_per_step": self.resolved_samples_per_step}


def fit_percent(y: np.ndarray, r: np.ndarray) -> float:
    """``100 (1 - |r| / |y - mean(y)|)`` for the output ``y`` and the residual ``r`` (NaN for a constant y)."""
    dev = np.linalg.norm(y - np.mean(y))
    return float(100.0 * (1.0 - np.linalg.norm(r) / dev)) if dev > 0 else float("nan")


def overall_fit(records, preds) -> float:
    """The fit percentage over every sample of several records, each about its own mean."""
    num = sum(float(np.sum((p - r.output_um) ** 2)) for p, r in zip(preds, records))
    den = sum(float(np.sum((r.output_um - np.mean(r.output_um)) ** 2)) for r in records)
    return float(100.0 * (1.0 - np.sqrt(num / den))) if den > 0 else float("nan")


def static_gain(steps_flat: list, amplitudes_um: np.ndarray, amplitudes_cov: np.ndarray) -> tuple[float, float, float]:
    """``(K, std of K, K from the data)`` in µm/V: the least-squares slope of step amplitudes against input steps.

    ``K = Σ α_j ΔU_j / Σ ΔU_j²`` with the fitted amplitudes ``α_j`` (covariance ``amplitudes_cov``);
    the data's K uses the measured settled changes of the steps with the same weighting.
    """
    du = np.array([s.delta_v for s in steps_flat])
    k_static = float(amplitudes_um @ du / (du @ du))
    k_std = float(np.sqrt(max(du @ amplitudes_cov @ du, 0.0)) / (du @ du))
    dy = np.array([s.delta_um for s in steps_flat])
    return k_static, k_std, float(dy @ du / (du @ du))


def validation_metrics(records, preds, steps, amplitudes_um) -> dict:
    """The metrics of :meth:`StepFit.validate` from re-fitted predictions (see there)."""
    ys = np.concatenate([r.output_um for r in records])
    res = np.concatenate([p - r.output_um for p, r in zip(preds, records)])
    du = np.array([s.delta_v for st in steps for s in st])
    return {
        "fit_percent": overall_fit(records, preds),
        "residual_rms_um": float(np.sqrt(np.mean(res**2))),
        "n_samples": int(ys.size),
        "per_record_fit_percent": [fit_percent(r.output_um, p - r.output_um) for p, r in zip(preds, records)],
        "static_gain": float(amplitudes_um @ du / (du @ du)),
        "static_gain_data": float(np.array([s.delta_um for st in steps for s in st]) @ du / (du @ du)),
        "steps": [s.to_dict() for st in steps for s in st],
        "source": [r.source for r in records],
    }
