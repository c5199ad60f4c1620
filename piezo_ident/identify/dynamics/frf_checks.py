"""Checks of a frequency response before its fit and of the fitted model after it: refusals and warnings.

Before: a response whose phase *leads* over the band while its magnitude falls is the conjugate of a stage's
(``e^{+j w t}`` convention, or ``im`` of the wrong sign): a refusal that says how to fix the file.
After: near-cancelling zero/pole pairs, poorly determined roots, a lightly damped "mode" at the top of a band
measured on a sampled rig but fitted as continuous (a ZOH and a sample delay look like one), a negative static
gain on a direct path: warnings that say what to do.
"""

from __future__ import annotations

import warnings

import numpy as np

from piezo_ident.errors import FitError, InputError, PiezoIdentWarning

#: net phase lead (rad) over the band that no stage with a falling magnitude shows
CONJUGATE_LEAD_RAD = 0.5 * np.pi
#: the convention is judged on the points within 40 dB of the largest magnitude
STRONG_FRACTION = 0.01
#: a zero this close to a pole (fraction of the pole's magnitude) cancels it
CANCEL_TOL = 0.02
#: a mode above this fraction of the top frequency with a damping below ZOH_DAMPING, fitted as continuous,
#: has the signature of a sampled rig's ZOH and sample delay
ZOH_TOP_FRACTION = 0.7
ZOH_DAMPING = 0.005


def check_phase_convention(frequency_hz, response) -> None:
    """Refuse a response whose phase leads by more than 90 degrees over the band while its magnitude falls."""
    h = np.asarray(response, dtype=complex)
    strong = np.abs(h) >= STRONG_FRACTION * np.max(np.abs(h))     # a noisy top decade's phase wanders
    if np.count_nonzero(strong) < 4:
        return
    frequency_hz = np.asarray(frequency_hz, dtype=float)[strong]
    h = h[strong]
    phase = np.unwrap(np.angle(h))
    k = max(2, h.size // 20)
    lead = float(np.median(phase[-k:]) - np.median(phase[:k]))
    falls = float(np.median(np.abs(h[-k:]))) < float(np.median(np.abs(h[:k])))
    if lead > CONJUGATE_LEAD_RAD and falls:
        f = np.asarray(frequency_hz, dtype=float)
        raise InputError(f"the phase leads by {np.degrees(lead):.0f} degrees from {f[0]:g} to {f[-1]:g} Hz while the "
                         "magnitude falls: a stage lags there, so the response looks like the conjugate convention "
                         "(exp(+jwt)); negate the phase (or the 'im' column) and fit again")


def cancelling_pairs(zeros, poles, tol: float = CANCEL_TOL) -> list[tuple[complex, complex]]:
    """``(zero, pole)`` pairs (upper members) closer than ``tol`` of the pole's magnitude."""
    out = []
    for z in zeros:
        if z.imag < 0:
            continue
        for p in poles:
            if p.imag >= 0 and abs(z - p) < tol * abs(p):
                out.append((complex(z), complex(p)))
                break
    return out


def check_fitted_frf(est, *, forced: bool, sampled: bool, top_hz: float) -> None:
    """Warn (or, for forced orders, refuse) what the fitted model shows that the data do not carry."""
    from piezo_ident.identify.dynamics.rational import format_root

    d = est.dynamics
    pairs = cancelling_pairs(d.zeros, d.poles)
    if pairs:
        what = ", ".join(f"zero {format_root(z)} by pole {format_root(p)} rad/s" for z, p in pairs)
        if forced:
            raise FitError(f"the data cannot carry {d.zeros.size} zeros and {d.poles.size} poles: the fit cancels "
                           f"{what}; use fewer zeros and poles")
        warnings.warn(f"near-cancelling zero and pole ({what}): the data do not determine them; a lower order "
                      "fits as well", PiezoIdentWarning, stacklevel=4)
    poor = [r for r in (est.uncertainty.get("poorly_determined") or []) if _magnitude(r) <= 2 * np.pi * top_hz]
    poor_poles = [p for p in poor if p.startswith("pole")]
    # poles poorly determined by a converged fit that misses structure (residual well above the noise) say
    # "too few poles", not "too many": only a fit at the noise level, or one that did not converge, is refused
    ratio = est.metrics.get("noise_ratio")
    at_noise = ratio is None or ratio <= 2.0 or not est.metrics.get("converged", True)
    if forced and poor_poles and at_noise:
        raise FitError(f"the data cannot carry {d.zeros.size} zeros and {d.poles.size} poles: "
                       f"{'; '.join(poor_poles[:2])} {'is' if len(poor_poles) == 1 else 'are'} not determined by the "
                       "band; use fewer poles")
    if poor:
        warnings.warn(f"poorly determined roots ({'; '.join(poor[:3])}{' ...' if len(poor) > 3 else ''}): the data "
                      "hardly constrain them; give fewer poles, or measure that band with more averages",
                      PiezoIdentWarning, stacklevel=4)
    if not sampled:
        for m in est.modes:
            if m["frequency_hz"] > ZOH_TOP_FRACTION * top_hz and m["damping"] < ZOH_DAMPING:
                warnings.warn(f"a mode at {m['frequency_hz']:.4g} Hz with damping {m['damping']:.2g}, near the top of "
                              f"the band ({top_hz:.4g} Hz): a response measured on a sampled rig shows its "
                              "zero-order hold and sample delay like this; if it was, give its sample time "
                              "(--sample-time T) so that the model is compared as sampled", PiezoIdentWarning,
                              stacklevel=4)
                break


def check_direct_gain(static_gain: float, coupling: bool, what: str) -> None:
    """Warn about a negative static gain on a direct path (a coupling path may well be negative)."""
    if coupling or not static_gain < 0:
        return
    warnings.warn(f"the static gain of {what} is negative (K = {static_gain:.4g}) on a direct path: the output or "
                  "the input has the wrong sign, or the response is the conjugate convention; check the columns "
                  "(a cross path, --from-axis, may be negative)", PiezoIdentWarning, stacklevel=4)


def _magnitude(text: str) -> float:
    """|root| of a ``poorly_determined`` entry (``"pole -1.2+3.4j rad/s (std ...)"``)."""
    try:
        return abs(complex(text.split()[1].replace("+-", "-")))
    except (IndexError, ValueError):
        return 0.0
