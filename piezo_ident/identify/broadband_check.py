"""The broadband cross-check of D(s): the step fit's D against a small multisine, through the fitted hysteresis.

A plan's ``broadband_<a>`` file drives input ``a`` with a multisine of 10 % of the range around the operating
voltage.  Fitted as it is (:func:`~piezo_ident.identify.dynamics.fit_broadband` from ``U_a`` to the output),
its gain is the small-signal one, and the hysteresis's minor loops (the operators whose radius is below the
multisine's amplitude move, the others do not) bias a linear fit: on the embedded device the slow pole comes
out 5 % off and the fit explains 46 % of the output.  Through the fitted PI model the record is linear
again: the output is ``D(s)`` applied to the model's own output ``w = H(U)`` (µm), so a fit from ``w`` to
the output must give a gain of 1 and the step fit's D(s) -- a check of D independent of the step train (other
signal, other amplitudes, every frequency line at once) and of the hysteresis's small-signal slope.

Only the steady periods after the first are used: by then every operator that moves at all has been moved
by the multisine, so the PI model's output no longer depends on the state the file started in (an operator
that never moves adds a constant, which the fit's offset takes); the dynamics' own transient is estimated
with the fit (its initial state).

The check fits the step fit's orders and delay (a like-for-like comparison) and reports the gain against 1,
each pole and zero against the step fit's in combined standard deviations, and the largest difference of
the two frequency responses over the multisine's band in % of D(0) = 1 (a relative difference says little
far above the poles, where |D| is small).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ident.models.dynamics import Dynamics

#: a root or the gain further than this many combined standard deviations from the step fit is a disagreement
#: (a 3-sigma event has a probability of 0.3 % for a correct model and correct deviations)
AGREEMENT_SIGMA = 3.0


@dataclass(frozen=True)
class BroadbandCheck:
    """The step fit's D(s) checked against a broadband record (module docstring).

    Attributes
    ----------
    file : str
        The broadband file.
    estimate : DynamicsEstimate
        The broadband fit (from the hysteresis model's output to the measured output).
    first_sample, n_samples : int
        The samples fitted (the steady periods after the first).
    gain_sigma : float
        ``|K - 1| / std(K)``: the gain from the hysteresis output to the output against D(0) = 1.
    roots : list of dict
        Per pole and zero of the step fit: ``kind``, ``step`` and ``broadband`` values ``[re, im]`` with their
        standard deviations, and ``sigma``, the larger of the real and imaginary parts' differences in
        combined standard deviations.
    band_hz : (float, float)
        The multisine's band.
    max_difference_pct, rms_difference_pct : float
        Largest and RMS ``|G_bb(jw) - D(jw)|`` over the multisine's lines, in % of D(0) = 1.
    """

    file: str
    estimate: object
    first_sample: int
    n_samples: int
    gain_sigma: float
    roots: list
    band_hz: tuple
    max_difference_pct: float
    rms_difference_pct: float

    @property
    def max_sigma(self) -> float:
        """The largest disagreement of a root or the gain, in combined standard deviations."""
        return float(max([self.gain_sigma] + [r["sigma"] for r in self.roots]))

    @property
    def agrees(self) -> bool:
        """Every root and the gain within ``AGREEMENT_SIGMA`` combined standard deviations."""
        return self.max_sigma <= AGREEMENT_SIGMA

    def sentence(self) -> str:
        """One line: the frequency responses' difference and the worst root."""
        worst = max(self.roots, key=lambda r: r["sigma"], default=None)
        root = "" if worst is None else (f", worst {worst['kind']} {_fmt(worst['broadband'])} vs "
                                         f"{_fmt(worst['step'])} rad/s ({worst['sigma']:.1f} σ)")
        e = self.estimate
        return (f"D(jw) within {self.max_difference_pct:.2g} % of D(0) of the step fit's over {self.band_hz[0]:.3g}-"
                f"{self.band_hz[1]:.3g} Hz (RMS {self.rms_difference_pct:.2g} %), gain {e.static_gain:.4f} ± "
                f"{e.static_gain_std:.2g} (1 expected){root}")

    def to_dict(self) -> dict:
        e = self.estimate
        return {"file": self.file, "method": ("broadband fit from the fitted hysteresis model's output to the "
                                              "measured output, the step fit's orders and delay, steady periods "
                                              "after the first"),
                "first_sample": int(self.first_sample), "n_samples": int(self.n_samples),
                "gain": float(e.static_gain), "gain_std": float(e.static_gain_std), "gain_sigma": self.gain_sigma,
                "zeros": [[float(z.real), float(z.imag)] for z in e.dynamics.zeros],
                "poles": [[float(p.real), float(p.imag)] for p in e.dynamics.poles],
                "delay_s": float(e.delay_s), "fit_percent": float(e.metrics["fit_percent"]),
                "residual_rms_um": float(e.metrics["residual_rms_um"]), "roots": self.roots,
                "band_hz": [float(f) for f in self.band_hz], "max_difference_pct": self.max_difference_pct,
                "rms_difference_pct": self.rms_difference_pct, "max_sigma": self.max_sigma,
                "agrees": bool(self.agrees), "agreement_sigma": AGREEMENT_SIGMA}


def _fmt(root) -> str:
    re_, im = root
    return f"{re_:.4g}" if im == 0 else f"{re_:.4g}{im:+.4g}j"


def steady_samples(details: dict, n: int) -> tuple[int, int]:
    """``(first, end)`` of the steady periods after the first (all of the file when the plan does not say)."""
    try:
        period = int(details["period_samples"])
        first = int(details["first_steady_sample"]) + period
        end = int(details["first_steady_sample"]) + int(details["steady_periods"]) * period
    except (KeyError, TypeError, ValueError):
        return 0, n
    if not 0 <= first < end <= n:
        return 0, n
    return first, end


def check_broadband(file: str, input_v, output_um, sample_time_s: float, hysteresis, dynamics_section: dict,
                    details: dict) -> BroadbandCheck:
    """Fit a broadband record through the fitted hysteresis and compare its D(s) with the step fit's.

    Parameters
    ----------
    file : str
        Name of the broadband file (for the record).
    input_v, output_um : array_like, shape (N,)
        The input driven (V) and the measured output (µm) of the path.
    sample_time_s : float
    hysteresis : PIModel
        The path's fitted hysteresis (its delay included).
    dynamics_section : dict
        The path's dynamics section from the step fit (roots, their ``uncertainty``, ``delay_s``).
    details : dict
        The plan's details of the file (``first_steady_sample``, ``period_samples``, ``steady_periods``,
        ``lines_hz``).

    Returns
    -------
    BroadbandCheck

    Raises
    ------
    InputError, FitError
        As :func:`~piezo_ident.identify.dynamics.fit_broadband`.
    """
    from scipy.optimize import linear_sum_assignment

    from piezo_ident.identify.dynamics import fit_broadband

    u = np.asarray(input_v, dtype=float)
    y = np.asarray(output_um, dtype=float)
    first, end = steady_samples(details, u.size)
    w = hysteresis.output(u)
    step = Dynamics.from_dict(dynamics_section)
    delay = float(dynamics_section.get("delay_s") or 0.0)
    est = fit_broadband(w[first:end], y[first:end], sample_time_s, n_zeros=step.zeros.size,
                        n_poles=step.poles.size, max_delay_s=delay)
    unc = dynamics_section.get("uncertainty", {})
    roots = []
    for kind, mine, theirs, mine_std, theirs_std in (
            ("pole", step.poles, est.dynamics.poles, unc.get("poles_std"), est.uncertainty.get("poles_std")),
            ("zero", step.zeros, est.dynamics.zeros, unc.get("zeros_std"), est.uncertainty.get("zeros_std"))):
        if not len(mine):
            continue
        cost = np.abs(np.subtract.outer(mine, theirs))
        rows, cols = linear_sum_assignment(cost)
        for i, j in zip(rows, cols):
            a, b = complex(mine[i]), complex(theirs[j])
            sa = _std(mine_std, i)
            sb = _std(theirs_std, j)
            parts = [abs(a.real - b.real) / max(np.hypot(sa[0], sb[0]), 1e-300)]
            if abs(a.imag) > 0 or abs(b.imag) > 0:
                parts.append(abs(a.imag - b.imag) / max(np.hypot(sa[1], sb[1]), 1e-300))
            roots.append({"kind": kind, "step": [a.real, a.imag], "step_std": list(sa),
                          "broadband": [b.real, b.imag], "broadband_std": list(sb), "sigma": float(max(parts))})
    gain_sigma = float(abs(est.static_gain - 1.0) / max(est.static_gain_std, 1e-300))
    lines = np.asarray(details.get("lines_hz") or [], dtype=float)
    if lines.size == 0:
        lines = np.geomspace(1.0 / (u.size * sample_time_s), 0.4 / sample_time_s, 200)
    s = 2j * np.pi * lines
    # the difference in % of D(0) = 1: where |D| is small (far above the poles) a relative difference says little
    diff = 100.0 * np.abs(est.frequency_response(lines) - step(s) * np.exp(-s * delay))
    return BroadbandCheck(file=file, estimate=est, first_sample=first, n_samples=end - first, gain_sigma=gain_sigma,
                          roots=roots, band_hz=(float(lines[0]), float(lines[-1])),
                          max_difference_pct=float(np.max(diff)), rms_difference_pct=float(np.sqrt(np.mean(diff**2))))


def _std(table, i) -> tuple[float, float]:
    try:
        re_, im = table[i]
        return float(re_), float(im)
    except (TypeError, IndexError, ValueError):
        return 0.0, 0.0
