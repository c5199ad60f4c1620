"""The filter chosen at the voltage limits: :func:`synthesize_at_limits`.

With the limits in the loop (contract version 3, ``forward``) a step whose voltage the amplifier clips
does not wind up: the internal models see what the stage got.  But while ``U`` is clipped the loop
runs open: ``e = r`` and ``v = Q r``, so the part of ``Q r`` the limits cut off is never made up, and
once ``U`` is back inside the limits that deficit dies out with the device's own slowest pole (on the
paper's device a 5.8 ms time constant).  A faster filter asks for more overdrive, loses more of it
and so settles a large step *more slowly*: on the paper's device the 23 µm step takes 17.4 ms with the
2 ms filter and 15.2 ms with the 5 ms one.

So, when a spec is faster than the limits allow (a step of the study saturates and misses the spec),
each axis's filter is chosen by what the loop does at the limits, measured: the filters designed for
the spec and for the slower settling times of a fixed grid (:func:`candidate_specs`) are each run on
the study's steps (:data:`STEP_FRACTIONS` of the axis's reach and the
validation's own step) on the model (hysteresis, coupling, clipping; ideal sensor), and the one with
the shortest mean settling time over those steps wins, unless the spec's own filter is within the
validation's tolerance (10 %) of it (a step overshooting more than :data:`MAX_OVERSHOOT_PCT`
disqualifies a filter).  A faster spec's candidates include every slower spec's grid points, so asking
for a faster spec never gives a mean more than that tolerance slower; the steps the spec does reach, and
what the others get, are then what :func:`piezo_ident.simulate.predict.predict` reports.  The price,
said in a warning: the small steps settle in the chosen filter's time, not in the spec's.

That price is what a slew-rate limit on the reference avoids (contract version 3, ``reference_slew``):
the spec's own filter follows a reference that moves at most ρ µm/s, so a small step keeps the spec's
speed and a large one is shaped into a ramp the limits can follow.  :func:`choose_slew` measures, on
the same steps, the spec's filters behind the rates of a fixed grid (the axis's reach over the design
times of :func:`candidate_specs`, and no limit): the rate with the shortest mean settling time over the
studied steps (none overshooting more than :data:`MAX_OVERSHOOT_PCT`; the largest rate among equals).
Per axis, the slew limit replaces the filter choice; the filter choice remains for an axis on which no
rate settles the studied steps faster on average than none.  Measured on the paper's device at a 2 ms spec: y's steps of 3.0 / 7.4 / 14.8 / 23 / 23.7 /
28.1 µm settle in 2.6 / 4.0 / 6.4 / 12.0 / 13.0 / 18.4 ms behind 2.6 mm/s (the filter choice: 6.8 /
6.8 / 8.8 / 13.6 / 14.0 / 16.6 ms); only the largest step, 95 % of the reach, where the headroom left
at the limit is what bounds it, settles more slowly.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import PiezoIdentWarning

#: the step sizes studied, as fractions of what each axis reaches from rest to its upper voltage limit
STEP_FRACTIONS = (0.1, 0.25, 0.5, 0.8, 0.95)
#: the grid of design settling times: ``MIN_SETTLING_SAMPLES`` samples times integer powers of this
GRID_RATIO = 2.0 ** 0.25
#: a filter whose studied steps overshoot more than this (%) is not chosen
MAX_OVERSHOOT_PCT = 5.0


@dataclass(frozen=True)
class AxisChoice:
    """The filter chosen for one axis at the limits.

    ``designed_for_s``: the settling time the chosen filter is designed for (the spec when kept);
    ``mean_settling_s`` its mean settling time over the studied steps, ``spec_mean_settling_s`` that of
    the spec's own filter; ``candidates``: ``[(designed for, mean settling, worst overshoot %), ...]``.
    """

    axis: str
    spec_s: float
    designed_for_s: float
    mean_settling_s: float
    spec_mean_settling_s: float
    candidates: tuple = ()

    @property
    def changed(self) -> bool:
        return self.designed_for_s != self.spec_s

    def to_dict(self) -> dict:
        return {"spec": self.spec_s, "designed_for": self.designed_for_s,
                "mean_settling_time": self.mean_settling_s, "spec_mean_settling_time": self.spec_mean_settling_s,
                "candidates": [{"designed_for": c, "mean_settling_time": t, "max_overshoot_pct": o}
                               for c, t, o in self.candidates]}


def candidate_specs(spec_s: float, sample_time_s: float, upper_s: float) -> list[float]:
    """The spec, then every point of the fixed grid above it up to ``upper_s`` (s).

    The grid, ``MIN_SETTLING_SAMPLES · T · GRID_RATIO^k``, does not depend on the spec: a faster spec's
    candidates hold every slower spec's grid points.
    """
    from piezo_ident.control.imc.filter import MIN_SETTLING_SAMPLES

    base = MIN_SETTLING_SAMPLES * sample_time_s
    out = [float(spec_s)]
    k = max(0, math.floor(math.log(spec_s / base) / math.log(GRID_RATIO)) - 1)
    while True:
        g = base * GRID_RATIO ** k
        if g > upper_s * (1.0 + 1e-9):
            return out
        if g > spec_s * (1.0 + 1e-9):
            out.append(float(g))
        k += 1


@dataclass(frozen=True)
class SlewChoice:
    """The reference slew rate chosen for one axis at the limits.

    ``rate_um_per_s``: the chosen ρ (µm/s); ``settling_s``/``overshoot_pct``: each studied step's
    (``sizes_um``) with it; ``spec_settling_s``: the same steps with the spec's filter and no limit;
    ``candidates``: ``[(ρ or None, mean settling, worst overshoot %), ...]``.
    """

    axis: str
    rate_um_per_s: float
    sizes_um: tuple
    settling_s: tuple
    overshoot_pct: tuple
    spec_settling_s: tuple
    candidates: tuple = ()

    @property
    def mean_settling_s(self) -> float:
        return float(np.mean(self.settling_s))

    def to_dict(self) -> dict:
        return {"reference_slew": self.rate_um_per_s, "steps_um": list(self.sizes_um),
                "settling_time": list(self.settling_s), "overshoot_pct": list(self.overshoot_pct),
                "spec_settling_time": list(self.spec_settling_s), "mean_settling_time": self.mean_settling_s,
                "candidates": [{"reference_slew": c, "mean_settling_time": t, "max_overshoot_pct": o}
                               for c, t, o in self.candidates]}


def with_slew(controller, rates: dict):
    """The controller with ``reference_slew`` set on the axes of ``rates`` (``{axis: µm/s}``)."""
    from dataclasses import replace

    axes = {a: (replace(ax, reference_slew_um_per_s=rates[a]) if a in rates else ax)
            for a, ax in controller.axes.items()}
    return replace(controller, axes=axes)


def choose_slew(controller, plant, sizes: dict, spec_s: float, band: float, axes, base: dict | None = None) -> dict:
    """``{axis: SlewChoice}``: per axis of ``axes``, the rate of the fixed grid settling the studied steps fastest.

    The grid: the axis's reach over ``MIN_SETTLING_SAMPLES · T · GRID_RATIO^k`` up to the slowest settling
    time of the spec's own study (``base``, :func:`_study` of ``controller``), and no limit.  A rate whose
    steps overshoot more than :data:`MAX_OVERSHOOT_PCT` is not chosen; among equal means the largest rate.
    An axis for which no rate settles faster on average than no limit is left out.
    """
    from piezo_ident.simulate.experiments import reachable_um

    ts = float(controller.sample_time_s)
    base = _study(controller, plant, sizes, spec_s, band) if base is None else base
    upper = max(t for a in axes for t, *_ in base[a] if math.isfinite(t))
    grid = _grid_below(upper, ts)
    runs = {None: base}
    for t in grid:
        rates = {a: abs(reachable_um(plant, a)) / t for a in axes}
        runs[t] = (rates, _study(with_slew(controller, rates), plant, {a: sizes[a] for a in axes}, spec_s, band))
    out = {}
    for a in axes:
        table = [(None, base[a])] + [(runs[t][0][a], runs[t][1][a]) for t in grid]
        scored = [(rho, float(np.mean([r[0] for r in rows])), float(max(r[1] for r in rows)), rows)
                  for rho, rows in table]
        ok = [row for row in scored if row[2] <= MAX_OVERSHOOT_PCT and math.isfinite(row[1])]
        if not ok:
            continue
        best = min(ok, key=lambda row: (round(row[1], 9), -(row[0] or math.inf)))
        if best[0] is None:
            continue
        rows = best[3]
        out[a] = SlewChoice(axis=a, rate_um_per_s=float(best[0]), sizes_um=tuple(float(x) for x in sizes[a]),
                            settling_s=tuple(r[0] for r in rows), overshoot_pct=tuple(r[1] for r in rows),
                            spec_settling_s=tuple(r[0] for r in base[a]),
                            candidates=tuple((c, t, o) for c, t, o, _ in scored))
    return out


def _grid_below(upper_s: float, sample_time_s: float) -> list[float]:
    """The fixed grid ``MIN_SETTLING_SAMPLES · T · GRID_RATIO^k`` (k >= 0) up to ``upper_s``."""
    from piezo_ident.control.imc.filter import MIN_SETTLING_SAMPLES

    base = MIN_SETTLING_SAMPLES * sample_time_s
    out, k = [], 0
    while base * GRID_RATIO ** k <= upper_s * (1.0 + 1e-9):
        out.append(float(base * GRID_RATIO ** k))
        k += 1
    return out


def _study(controller, plant, sizes: dict, spec_s: float, band: float) -> dict:
    """``{axis: [(settling s, overshoot %, saturated, static error µm), ...]}`` over ``sizes[axis]``."""
    from piezo_ident.simulate.experiments import step_experiment
    from piezo_ident.simulate.metrics import step_metrics

    seg = max(5.0 * spec_s, 0.1)
    pre = 0.1 * seg
    out = {}
    for a, ss in sizes.items():
        lo, hi = controller.axes[a].voltage_limits_v
        rows = []
        for size in ss:
            e = step_experiment(controller, plant, a, size, duration_s=pre + seg, step_time_s=pre)
            m = step_metrics(e.result, e.events[0], band=band)
            u = e.result.u[a]
            rows.append((m.settling_time_s if m.settled else math.inf, m.overshoot_pct,
                         bool(np.any((u <= lo) | (u >= hi))), m.static_error_um))
        out[a] = rows
    return out


def study_sizes(plant, step_fractions) -> dict:
    """``{axis: [µm, ...]}``: the fractions of each axis's reach and the validation's own step, by size."""
    from piezo_ident.simulate.experiments import reachable_um, step_amplitudes

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        own = step_amplitudes(plant)
    out = {}
    for a in plant.axes:
        reach = reachable_um(plant, a)
        sizes = sorted({round(f * reach, 6) for f in step_fractions} | {round(own[a], 6)}, key=abs)
        out[a] = [s for s in sizes if s != 0.0]
    return out


def synthesize_at_limits(model: dict, settling_time_s: float, *, tolerance: float = 0.10, step_fractions=None,
                         **kwargs):
    """:func:`piezo_ident.control.imc.synthesize_controller`, each axis chosen at the limits.

    Per axis whose studied steps saturate and miss the spec: a slew-rate limit on the reference in front of
    the spec's own filter (:func:`choose_slew`), or, when no rate settles the studied steps faster on average
    than none, the filter designed for a slower settling time (:func:`_choose`).

    Parameters
    ----------
    model : dict
        A MODEL.json document.
    settling_time_s : float
        The spec (what the loop is judged by; the filters may be designed for slower settling times).
    tolerance : float
        Relative margin on the spec when deciding whether a step meets it (as the validation).
    step_fractions : sequence of float, optional
        The study's step sizes as fractions of each axis's reach (default
        :data:`STEP_FRACTIONS`, the study of :func:`piezo_ident.simulate.predict.predict`).
    **kwargs
        Passed to ``synthesize_controller`` (``forward`` must be true: without the limits in the loop a
        saturating spec is refused there).

    Returns
    -------
    (SynthesisResult, dict)
        The synthesis and ``{axis: SlewChoice or AxisChoice}``; the controller's ``design.at_limits``
        records the choice.

    Warns
    -----
    PiezoIdentWarning
        For each axis given a slew limit: the rate and what each studied step gets with it and without;
        for each axis whose filter is designed for a slower settling time than the spec: which, and the
        mean settling times with it and with the spec's own filter.
    """
    from dataclasses import replace

    from piezo_ident.control.imc import synthesize_controller
    from piezo_ident.simulate.validate import build_plant

    fractions = STEP_FRACTIONS if step_fractions is None else step_fractions
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        syn = synthesize_controller(model, settling_time_s, **kwargs)
    choice: dict = {}
    if kwargs.get("forward") and fractions:
        ctrl = syn.controller
        ts = float(ctrl.sample_time_s)
        band = float(kwargs.get("settling_band") or 0.05)
        limit = (1.0 + tolerance) * settling_time_s + 0.5 * ts
        plant = build_plant(model, ts, resample=True, axes=tuple(ctrl.axes))
        sizes = study_sizes(plant, fractions)
        base = _study(ctrl, plant, sizes, settling_time_s, band)
        slow = [a for a, rows in base.items() if any(sat and not t <= limit for t, _, sat, _ in rows)]
        if slow:
            choice = choose_slew(ctrl, plant, sizes, settling_time_s, band, slow, base)
            rest = [a for a in slow if a not in choice]     # no rate helps: the filter chosen at the limits
            if rest:
                choice.update(_choose(model, settling_time_s, tolerance, kwargs, plant, sizes, base, rest, band))
    chosen = {a: ch.designed_for_s for a, ch in choice.items() if isinstance(ch, AxisChoice) and ch.changed}
    rates = {a: ch.rate_um_per_s for a, ch in choice.items() if isinstance(ch, SlewChoice)}
    if not chosen and not rates:               # the spec's own filters: what their synthesis said
        for w in said:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    elif chosen:
        syn = synthesize_controller(model, settling_time_s, axis_settling_time_s=chosen, **kwargs)
    if rates:
        syn = replace(syn, controller=with_slew(syn.controller, rates))
    for a, ch in choice.items():
        if isinstance(ch, SlewChoice):
            ms = lambda ts_: "/".join(f"{1e3 * t:.3g}" for t in ts_)  # noqa: E731
            warnings.warn(f"axis {a}: a {settling_time_s * 1e3:.3g} ms filter saturates on large steps and then "
                          f"settles them slowly (the deficit the limits cut off dies out with the device's own "
                          f"dynamics); its reference is slew-limited to {ch.rate_um_per_s / 1e3:.3g} µm/ms "
                          f"(reference_slew), which settles the studied steps of "
                          f"{'/'.join(f'{x:.3g}' for x in ch.sizes_um)} µm in {ms(ch.settling_s)} ms, against "
                          f"{ms(ch.spec_settling_s)} ms without the limit (synth-imc --spec-filters keeps no "
                          f"limit)", PiezoIdentWarning, stacklevel=2)
        elif ch.changed:
            warnings.warn(f"axis {a}: a {ch.spec_s * 1e3:.3g} ms filter saturates on large steps and then settles "
                          f"them slowly (the deficit the limits cut off dies out with the device's own dynamics) or "
                          f"overshoots them; its filter is designed for {ch.designed_for_s * 1e3:.3g} ms instead, "
                          f"which settles the studied steps ({100 * min(fractions):.0f} to "
                          f"{100 * max(fractions):.0f} % of the reach) in {ch.mean_settling_s * 1e3:.3g} ms on "
                          f"average, against {ch.spec_mean_settling_s * 1e3:.3g} ms with the "
                          f"{ch.spec_s * 1e3:.3g} ms filter; small steps then settle in about "
                          f"{ch.designed_for_s * 1e3:.3g} ms (synth-imc --spec-filters keeps the spec's own)",
                          PiezoIdentWarning, stacklevel=2)
    if choice:
        extra = dict(syn.controller.extra)
        design = dict(extra.get("design", {}))
        design["at_limits"] = {a: ch.to_dict() for a, ch in choice.items()}
        extra["design"] = design
        syn = replace(syn, controller=replace(syn.controller, extra=extra))
    return syn, choice


def _choose(model: dict, settling_time_s: float, tolerance: float, kwargs, plant, sizes, base, slow, band) -> dict:
    """``{axis: AxisChoice}`` for the axes ``slow`` (a studied step saturates and misses the spec)."""
    from piezo_ident.control.imc import synthesize_controller

    ts = float(plant.sample_time_s)
    spec = float(settling_time_s)
    upper = max(t for a in slow for t, *_ in base[a] if math.isfinite(t))
    runs = {spec: base}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        for c in candidate_specs(spec, ts, upper)[1:]:
            cand = synthesize_controller(model, spec, axis_settling_time_s={a: c for a in slow}, **kwargs)
            runs[c] = _study(cand.controller, plant, {a: sizes[a] for a in slow}, spec, band)
    choice = {}
    for a in slow:
        table = []
        for c, study in runs.items():
            rows = study[a]
            table.append((c, float(np.mean([t for t, *_ in rows])), float(max(o for _, o, *_ in rows))))
        ok = [row for row in table if row[2] <= MAX_OVERSHOOT_PCT and math.isfinite(row[1])] or table
        best = min(ok, key=lambda row: (row[1], row[0]))
        if table[0] in ok and table[0][1] <= (1.0 + tolerance) * best[1]:
            best = table[0]       # the spec's own filter, unless another settles clearly faster on average
        choice[a] = AxisChoice(axis=a, spec_s=spec, designed_for_s=best[0], mean_settling_s=best[1],
                               spec_mean_settling_s=table[0][1], candidates=tuple(table))
    return choice
