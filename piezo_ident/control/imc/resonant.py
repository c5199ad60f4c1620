"""The full IMC design of a plant with lightly damped modes: cancel each mode only where that is robust.

``Q = F / Ĝ₋`` with every pole of D in Ĝ₋ makes the nominal loop ``T = F Ĝ₊`` exact by cancelling
the poles of the plant with zeros of Q.  For a lightly damped mode that cancellation is fragile:
with the true mode a few % off the loop keeps a pole near the mode, and when F's bandwidth is near
the mode (a few-ms spec on a few-hundred-Hz mode) the loop rings out of the band, or goes unstable.
Three ways to treat a mode (per mode, :data:`TREATMENTS`):

``cancel``
    The mode stays in Ĝ₋ (inverted): ``T`` has no trace of it, and the loop tolerates a model error
    ``Δ`` while ``|T Δ|`` is small, i.e. where F is far below or far above the mode.
``notch``
    The mode goes to Ĝ₊ (not inverted, ``Ĝ₊`` gets its poles at unit DC gain) and F gets a pair
    of zeros on the unit circle at the mode's damped frequency: ``T = F Ĝ₊`` is small around the
    mode, so the mode is hardly excited and ``|T Δ|`` stays small however the mode moves there.
``wide notch``
    As ``notch`` with two zero pairs at ``ω_d (1 ± δω/√2)`` (equiripple over the frequency error
    ``± δω``), and two more orders of F to keep Q(s) proper.
``keep``
    The mode goes to Ĝ₊ and F alone must attenuate it (F's order stays the relative degree of the
    whole D(s)): only for specs slow against the mode.

The decision (:func:`robust_full_design`): the all-cancel design at the τ that meets the spec
(:func:`piezo_ident.control.imc.filter.solve_tau`) is checked on the plants of
:func:`piezo_ident.control.imc.modes.perturbed_plants` (:func:`piezo_ident.control.imc.robust.check_design`:
settling within ``1 + ROBUST_TOLERANCE`` of the spec and overshoot at most ``MAX_OVERSHOOT`` on each).
Robust: it is the design, unchanged (a plant without modes never gets here).  Otherwise every
combination of treatments of the modes that broke it (the others stay cancelled) gets the largest
τ whose nominal loop meets the spec and whose perturbed loops pass the check, and of those that pass,
the one asking the least voltage (the peak of ``Q``'s unit-step response) is chosen.  None passes:
the all-cancel design is kept, marked as not robust, with the reason and the fastest spec
a robust design reaches.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from piezo_ident.control.discrete import DiscreteTF, series
from piezo_ident.control.imc.factor import filter_order
from piezo_ident.control.imc.filter import MAX_HORIZON_SAMPLES, filter_tf, nominal_settling, solve_tau
from piezo_ident.control.imc.modes import Mode, find_modes, perturbed_plants
from piezo_ident.control.imc.robust import (MAX_OVERSHOOT, ROBUST_TOLERANCE, Check, check_design,
                                            horizon_samples, true_plants)
from piezo_ident.control.settling import finite_or_none

TREATMENTS = ("cancel", "notch", "wide notch", "keep")
#: at most this many modes get a treatment other than cancel searched together (4^n candidates)
MAX_MODES_SEARCHED = 3
#: spec multiples tried to say what a robust design reaches when none meets the spec
SUGGESTION_FACTORS = (1.25, 1.5, 2.0, 3.0, 4.0, 6.0)


@dataclass(frozen=True)
class Structure:
    """A candidate before its τ: the treatment of each mode and the factors they give."""

    treatments: tuple
    plus: object            # DiscreteTF Ĝ₊ (unit DC)
    minus: object           # DiscreteTF Ĝ₋ (DC K)
    order: int              # of the low-pass part of F
    shaping: object         # DiscreteTF: the notch zeros of F (unit DC), or None
    kept: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=complex))   # poles of D left in Ĝ₊
    notches_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(0))         # F's notch frequencies

    def filter(self, tau_s: float, sample_time_s: float) -> DiscreteTF:
        f = filter_tf(tau_s, self.order, sample_time_s)
        return f if self.shaping is None else series(f, self.shaping)

    def unscaled_q(self, tau_s: float, sample_time_s: float) -> tuple[DiscreteTF, DiscreteTF]:
        """``(F, Q)`` with ``Q = F / Ĝ₋`` before its DC scaling."""
        f = self.filter(tau_s, sample_time_s)
        q = series(f, DiscreteTF(self.minus.a, [1.0]))
        return f, DiscreteTF.normalised(q.b, np.convolve(q.a, self.minus.b))

    def q(self, tau_s: float, sample_time_s: float, g: DiscreteTF) -> tuple[DiscreteTF, DiscreteTF]:
        """``(F, Q)`` with ``Q = F / Ĝ₋`` scaled so that ``Q(1) Ĝ(1) = 1`` (as :func:`design_imc` scales it)."""
        f, q = self.unscaled_q(tau_s, sample_time_s)
        return f, DiscreteTF(q.b / (q.dc_gain() * g.dc_gain()), q.a)


def _poly(roots) -> np.ndarray:
    roots = np.asarray(roots, dtype=complex)
    return np.real(np.poly(roots)) if roots.size else np.array([1.0])


def _notch(angles) -> DiscreteTF:
    """Zeros on the unit circle at ``e^{±jθ}`` for each θ, unit DC gain."""
    b = np.array([1.0])
    for th in angles:
        b = np.convolve(b, [1.0, -2.0 * math.cos(th), 1.0])
    return DiscreteTF(b / np.sum(b), [1.0])


def build_structure(p, modes: list[Mode], treatments: tuple) -> Structure:
    """The factors of the candidate that treats ``modes[k]`` by ``treatments[k]`` (module docstring).

    Parameters
    ----------
    p : piezo_ident.control.imc.design._Problem
        The axis, its factorisation ``Ĝ = Ĝ₊ Ĝ₋`` (every pole in Ĝ₋) and the spec.
    modes : list of Mode
    treatments : tuple of str
        One of :data:`TREATMENTS` per mode.
    """
    ts = p.ts
    order = filter_order(p.dynamics, ts)
    kept = [m for m, t in zip(modes, treatments) if t != "cancel"]
    if not kept:
        return Structure(tuple(treatments), p.fac.plus, p.fac.minus, order, None)
    kept_idx = set()
    for m in kept:
        kept_idx.add(m.index)
        kept_idx.add(int(np.argmin(np.abs(p.dynamics.poles - np.conj(m.pole))
                                   + (np.arange(p.dynamics.poles.size) == m.index) * 1e300)))
    rest = [x for i, x in enumerate(p.dynamics.poles) if i not in kept_idx]
    a_rest = _poly(np.exp(np.asarray(rest, dtype=complex) * ts))
    a_mode = _poly(np.exp(np.asarray([p.dynamics.poles[i] for i in sorted(kept_idx)], dtype=complex) * ts))
    m_num = p.fac.minus.b * (p.fac.minus.dc_gain() * np.sum(a_rest) / np.sum(p.fac.minus.b))
    minus = DiscreteTF.normalised(m_num, a_rest)
    plus = series(p.fac.plus, DiscreteTF(np.array([np.sum(a_mode)]), a_mode))
    angles = []
    for m, t in zip(modes, treatments):
        theta = m.pole.imag * ts
        if t == "notch":
            angles.append(theta)
        elif t == "wide notch":
            half = m.frequency_error / math.sqrt(2.0)
            angles += [theta * (1.0 - half), min(theta * (1.0 + half), 0.999 * math.pi)]
            order += 2
    shaping = _notch(angles) if angles else None
    kept_poles = np.array([p.dynamics.poles[i] for i in sorted(kept_idx)], dtype=complex)
    return Structure(tuple(treatments), plus, minus, order, shaping, kept_poles, np.array(angles) / ts)


@dataclass(frozen=True)
class Candidate:
    """A structure with its τ, its check, and the voltage it asks for (peak of Q's unit-step response)."""

    structure: Structure
    tau_s: float | None
    check: Check | None
    peak_v_per_step: float

    @property
    def robust(self) -> bool:
        return self.tau_s is not None and self.check is not None and self.check.robust

    def to_dict(self, modes: list[Mode]) -> dict:
        c = self.check
        return {"treatments": {m.label: t for m, t in zip(modes, self.structure.treatments)},
                "tau": self.tau_s, "filter_order": self.structure.order, "robust": self.robust,
                "worst_settling_time": None if c is None else finite_or_none(c.worst_settling_time_s),
                "worst_overshoot": None if c is None else c.worst_overshoot,
                "peak_v_per_step": finite_or_none(self.peak_v_per_step)}


def _peak(q: DiscreteTF, n: int) -> float:
    return float(np.max(np.abs(q.filter(np.ones(n)))))


def _evaluate(s: Structure, tau: float, p, g, plants, stop_early: bool) -> tuple[bool, Check | None, DiscreteTF]:
    f, q = s.q(tau, p.ts, g)
    m, _ = nominal_settling([f, s.plus], p.spec, p.ts, p.band)
    if not (m.settling_time_s <= p.spec * (1.0 - 1e-9) and m.overshoot <= MAX_OVERSHOOT):
        return False, None, q
    if not q.is_stable():
        return False, None, q
    c = check_design(q, g, plants, p.spec, p.ts, p.band, stop_early=stop_early)
    return c.robust, c, q


def search_tau(s: Structure, p, g, plants) -> Candidate:
    """The largest τ whose nominal loop meets the spec and whose perturbed loops pass the check.

    A geometric grid of 40 values from ``T/50`` to the spec, then bisection (geometric mean) to a relative
    width of 1e-4 between the largest τ that passes and the next grid value, which does not.
    """
    grid = np.geomspace(p.ts / 50.0, p.spec, 40)
    ok = [(_evaluate(s, float(t), p, g, plants, True)[0]) for t in grid]
    good = np.flatnonzero(ok)
    if good.size == 0:
        return Candidate(s, None, None, math.inf)
    last = int(good[-1])
    lo = float(grid[last])
    if last < grid.size - 1:
        hi = float(grid[last + 1])
        while hi / lo - 1.0 > 1e-4:
            mid = math.sqrt(lo * hi)
            if _evaluate(s, mid, p, g, plants, True)[0]:
                lo = mid
            else:
                hi = mid
    _, check, q = _evaluate(s, lo, p, g, plants, False)
    return Candidate(s, lo, check, _peak(q, horizon_samples(p.spec, p.ts, plants, q)))


@dataclass(frozen=True)
class ModeDecision:
    """What the design did with one mode, and why."""

    mode: Mode
    treatment: str
    why: str
    worst_settling_time_s: float
    worst_overshoot: float

    def to_dict(self) -> dict:
        d = self.mode.to_dict()
        d.update({"treatment": self.treatment, "why": self.why,
                  "worst_settling_time": finite_or_none(self.worst_settling_time_s),
                  "worst_overshoot": self.worst_overshoot})
        return d


@dataclass(frozen=True)
class ResonanceReport:
    """The modes of D(s), what the design did with each, and the design's check on the perturbed plants.

    Attributes
    ----------
    modes : tuple of ModeDecision
    check : Check
        The chosen design on every plant (nominal first).
    robust : bool
    tolerance, max_overshoot : float
        The check's limits (fraction of the spec, fraction of the step).
    candidates : tuple of dict
        Every candidate searched (treatments, τ, robust, worst settling and overshoot, peak voltage per step).
    reason : str or None
        Why the spec is not met robustly, with what would meet it.
    suggested_settling_time_s : float or None
        The fastest of the spec multiples tried that a robust design meets (when the spec is not).
    """

    modes: tuple
    check: Check
    robust: bool
    tolerance: float
    max_overshoot: float
    candidates: tuple = field(default=())
    reason: str | None = None
    suggested_settling_time_s: float | None = None

    def to_dict(self) -> dict:
        return {"robust": bool(self.robust), "tolerance": self.tolerance, "max_overshoot": self.max_overshoot,
                "reason": self.reason, "suggested_settling_time": self.suggested_settling_time_s,
                "modes": [m.to_dict() for m in self.modes], "check": self.check.to_dict(),
                "candidates": list(self.candidates)}

    def summary(self) -> dict:
        return {"robust": bool(self.robust), "reason": self.reason,
                "worst_settling_time_s": finite_or_none(self.check.worst_settling_time_s),
                "worst_overshoot": self.check.worst_overshoot, "worst_plant": self.check.worst_label,
                "suggested_settling_time_s": self.suggested_settling_time_s,
                "modes": [{"frequency_hz": d.mode.frequency_hz, "damping": d.mode.damping,
                           "treatment": d.treatment, "why": d.why,
                           "worst_settling_time_s": finite_or_none(d.worst_settling_time_s),
                           "worst_overshoot": d.worst_overshoot} for d in self.modes]}


def _per_mode(check: Check, plants_meta, k: int) -> tuple[float, float]:
    """Worst settling time and overshoot of a check over the plants that move mode ``k``."""
    cases = [c for c, pm in zip(check.cases, plants_meta) if k in pm.modes] or list(check.cases[:1])
    return max(c.settling_time_s for c in cases), max(c.overshoot for c in cases)


def _ms(x: float) -> str:
    return "never" if not math.isfinite(x) else f"{x * 1e3:.3g} ms"


def _fmt(settle: float, over: float) -> str:
    if not math.isfinite(settle):
        return "does not settle" if math.isfinite(over) else "is unstable"
    return f"settles in {_ms(settle)} with {100 * over:.2g} % overshoot"


def _mode_decisions(modes, chosen: Candidate, cancel_check: Check, meta, spec: float) -> tuple:
    out = []
    for k, m in enumerate(modes):
        t = chosen.structure.treatments[k]
        err = f"±{100 * m.frequency_error:.3g} % in frequency, damping ±{m.damping_error:.2g}"
        ws, wo = _per_mode(chosen.check, meta, k) if chosen.check is not None else (math.inf, math.inf)
        cs, co = _per_mode(cancel_check, meta, k)
        if t == "cancel":
            why = f"cancelled (inverted in Q): with the mode off by {err} the loop {_fmt(ws, wo)}"
        else:
            what = {"notch": "kept in Ĝ₊ with a notch of F at the mode",
                    "wide notch": "kept in Ĝ₊ with a wide notch of F over the mode's frequency error",
                    "keep": "kept in Ĝ₊, F slow at the mode"}[t]
            why = (f"{what}, because cancelled, the loop with the mode off by {err} {_fmt(cs, co)} "
                   f"(spec {spec * 1e3:.3g} ms); kept, the worst such loop {_fmt(ws, wo)}")
        out.append(ModeDecision(m, t, why, ws, wo))
    return tuple(out)


def _search(p, g, modes, plants, meta, cancel: Structure, cancel_check: Check) -> list[Candidate]:
    at_risk = [k for k in range(len(modes))
               if _per_mode(cancel_check, meta, k)[0] > (1 + ROBUST_TOLERANCE) * p.spec
               or _per_mode(cancel_check, meta, k)[1] > MAX_OVERSHOOT]
    at_risk = at_risk[:MAX_MODES_SEARCHED] or list(range(min(len(modes), MAX_MODES_SEARCHED)))
    cands = []
    for combo in itertools.product(TREATMENTS, repeat=len(at_risk)):
        treatments = ["cancel"] * len(modes)
        for k, t in zip(at_risk, combo):
            treatments[k] = t
        s = cancel if all(t == "cancel" for t in treatments) else build_structure(p, modes, tuple(treatments))
        cands.append(search_tau(s, p, g, plants))
    return cands


def _decide(p, g, modes: list[Mode]):
    """``(τ₀, cancel structure, its candidate, every candidate searched, perturbed plants' meta)``.

    ``τ₀`` is None when the non-invertible part alone misses the spec; the search is skipped (one
    candidate) when cancelling every mode is robust at ``τ₀``.
    """
    order = filter_order(p.dynamics, p.ts)
    tau0 = solve_tau(p.fac.plus, order, p.spec, p.ts, p.band)
    cancel = Structure(("cancel",) * len(modes), p.fac.plus, p.fac.minus, order, None)
    if tau0 is None:
        return None, cancel, None, [], []
    meta = perturbed_plants(p.dynamics, modes)
    plants = true_plants(meta, p.static_gain, p.delay_samples, p.ts)
    _, q0 = cancel.q(tau0, p.ts, g)
    check0 = check_design(q0, g, plants, p.spec, p.ts, p.band)
    first = Candidate(cancel, tau0, check0, _peak(q0, horizon_samples(p.spec, p.ts, plants, q0)))
    if check0.robust:
        return tau0, cancel, first, [first], meta
    return tau0, cancel, first, [first] + _search(p, g, modes, plants, meta, cancel, check0), meta


def robust_full_design(p, g):
    """The full design that cancels each mode only where that is robust (module docstring).

    Parameters
    ----------
    p : piezo_ident.control.imc.design._Problem
    g : DiscreteTF
        The internal model Ĝ(z).

    Returns
    -------
    tau_s, candidate, report : float or None, Candidate or None, ResonanceReport or None
        The chosen τ and structure (``Candidate.structure``); ``report`` None when D(s) has no
        complex poles; all None but ``tau_s`` when the non-invertible part alone misses the spec.
    """
    modes = find_modes(p.dynamics)
    if not modes:
        order = filter_order(p.dynamics, p.ts)
        tau0 = solve_tau(p.fac.plus, order, p.spec, p.ts, p.band)
        return tau0, Candidate(Structure((), p.fac.plus, p.fac.minus, order, None), tau0, None, math.nan), None
    tau0, cancel, first, cands, meta = _decide(p, g, modes)
    if tau0 is None:
        return None, None, None
    check0 = first.check
    records = tuple(c.to_dict(modes) for c in cands)
    robust = [c for c in cands if c.robust]
    if robust:
        best = first if first.robust else min(robust, key=lambda c: c.peak_v_per_step)
        rep = ResonanceReport(_mode_decisions(modes, best, check0, meta, p.spec), best.check, True,
                              ROBUST_TOLERANCE, MAX_OVERSHOOT, records)
        return best.tau_s, best, rep
    suggestion = _suggest(p, g, modes)
    reason = (f"no design meets the {p.spec * 1e3:.4g} ms spec robustly: cancelling the modes, the loop with "
              f"{check0.worst_label} {_fmt(check0.worst_settling_time_s, check0.worst_overshoot)}, and no notch "
              f"or slower filter at the modes keeps every perturbed loop within {100 * ROBUST_TOLERANCE:.0f} % "
              f"of the spec with at most {100 * MAX_OVERSHOOT:.0f} % overshoot")
    reason += (f"; a robust design reaches {suggestion * 1e3:.3g} ms, ask for that" if suggestion is not None
               else f"; no spec up to {SUGGESTION_FACTORS[-1]:g} times slower is met robustly either: identify "
                    f"the modes better (their frequency and damping) or damp them mechanically")
    rep = ResonanceReport(_mode_decisions(modes, first, check0, meta, p.spec), check0, False, ROBUST_TOLERANCE,
                          MAX_OVERSHOOT, records, reason, suggestion)
    return tau0, first, rep


def _suggest(p, g, modes: list[Mode]) -> float | None:
    """The first of the spec multiples :data:`SUGGESTION_FACTORS` that a robust full design meets."""
    from dataclasses import replace

    for factor in SUGGESTION_FACTORS:
        q = replace(p, spec=p.spec * factor)
        if 5.0 * q.spec / q.ts > MAX_HORIZON_SAMPLES:
            break
        tau0, _, _, cands, _ = _decide(q, g, modes)
        if tau0 is not None and any(c.robust for c in cands):
            return q.spec
    return None


def checked_report(p, q: DiscreteTF, treatment: str) -> ResonanceReport | None:
    """The check of a design that treats every mode one way (``cancel``, or ``keep`` for the static design).

    Parameters
    ----------
    p : piezo_ident.control.imc.design._Problem
    q : DiscreteTF
        ``Q(z)`` before its DC scaling.
    treatment : str

    Returns
    -------
    ResonanceReport or None
        None when D(s) has no complex poles.
    """
    modes = find_modes(p.dynamics)
    if not modes:
        return None
    g = p.g
    q = DiscreteTF(q.b / (q.dc_gain() * g.dc_gain()), q.a)
    meta = perturbed_plants(p.dynamics, modes)
    plants = true_plants(meta, p.static_gain, p.delay_samples, p.ts)
    check = check_design(q, g, plants, p.spec, p.ts, p.band)
    what = "cancelled (inverted in Q)" if treatment == "cancel" else "left in the loop (Q = F/K)"
    decisions = []
    for k, m in enumerate(modes):
        ws, wo = _per_mode(check, meta, k)
        err = f"±{100 * m.frequency_error:.3g} % in frequency, damping ±{m.damping_error:.2g}"
        decisions.append(ModeDecision(m, treatment, f"{what}: with the mode off by {err} the loop {_fmt(ws, wo)}",
                                      ws, wo))
    reason = None
    if not check.robust:
        reason = (f"the loop with {check.worst_label} {_fmt(check.worst_settling_time_s, check.worst_overshoot)}, "
                  f"beyond {100 * ROBUST_TOLERANCE:.0f} % of the {p.spec * 1e3:.4g} ms spec or "
                  f"{100 * MAX_OVERSHOOT:.0f} % overshoot; the full design decides per mode whether to cancel it")
    return ResonanceReport(tuple(decisions), check, bool(check.robust), ROBUST_TOLERANCE, MAX_OVERSHOOT, (), reason)
