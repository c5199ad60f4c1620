"""Jumps of the input and the transients a static hysteresis model cannot follow.

A real recording often rests, jumps to a voltage and only then oscillates, or starts with the actuator
still settling.  A PI model (paper eq. 2) is rate independent: without the linear dynamics D(s) it
cannot produce the output's transient after a jump, and those samples bias the whole fit (a 0 -> 8 V
jump before a 1 Hz sine on the paper's cantilever made the held-out RMS error 2.5 times that of a
fit of the steady part alone).  With D(s) known the play regressors pass through it and the transient
is part of the model; these functions then find nothing to exclude, unless D(s) does not explain it.

:func:`find_jumps` finds where the input jumps; :func:`measure_transients` finds, from the residual
of a fit, how long after each jump (and after the first fitted sample) the error stays far above what
the model leaves elsewhere; the fit leaves those samples out and fits again (the play operators still
run through them, so the states after the transient are the ones the input made).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import PiezoIdentWarning

#: a jump changes the input by at least this fraction of its span ...
JUMP_FRACTION = 0.05
#: ... in samples whose increments each exceed this many times the median increment ...
JUMP_TYPICAL_FACTOR = 10.0
#: ... within at most this many samples (a slewed amplifier, an anti-aliasing filter)
JUMP_MAX_SAMPLES = 50
#: a transient is looked for in the first 5 % of the record after a jump or the start (as long as
#: half the time to the next jump at most) ...
HEAD_FRACTION = 0.05
#: ... where the error exceeds this many times the largest error everywhere else
TRANSIENT_FACTOR = 2.0
#: a transient this many times the settled error may widen its window in a later pass (a weaker one,
#: a start-up the model nearly follows, would widen only because the samples left out are fitted less)
STRONG_FACTOR = 4.0


@dataclass(frozen=True)
class Jump:
    """A jump of the input from ``before_v`` (the sample before ``start``) to ``after_v`` (sample ``end``).

    ``start`` is the first sample that moved; ``end`` the first at the new value (``start`` for a jump
    within one sample period; later for a slewed one).
    """

    start: int
    end: int
    before_v: float
    after_v: float


@dataclass(frozen=True)
class Transient:
    """Output samples ``start .. end - 1`` that the model does not follow, after a jump or at the start.

    Attributes
    ----------
    start, end : int
        Output sample indices (``end`` excluded).
    jump : Jump or None
        The jump it follows (None: the start of the recording).
    max_error_um : float
        Largest error of the fit there, in µm (the output unit).
    settled_um : float
        Largest error of the fit outside every head, in µm (what it was compared with).
    memory : bool
        A start that neither a settling transient nor any operator memory explains, up to where the input
        has swept its range (see :mod:`~piezo_ident.identify.hysteresis.memory`); warned about there.
    """

    start: int
    end: int
    jump: Jump | None
    max_error_um: float
    settled_um: float = 0.0
    memory: bool = False

    @property
    def strong(self) -> bool:
        """Its error exceeds :data:`STRONG_FACTOR` times the settled error (clearly not a misfit)."""
        return self.max_error_um >= STRONG_FACTOR * self.settled_um

    def seconds(self, sample_time_s: float) -> tuple[float, float]:
        """The time range ``(t_start, t_end)`` in s from the first sample."""
        return self.start * sample_time_s, self.end * sample_time_s


def find_jumps(u: np.ndarray, first: int = 0) -> list[Jump]:
    """The jumps of the input after sample ``first``.

    A jump is a run of at most :data:`JUMP_MAX_SAMPLES` samples whose increments each exceed
    :data:`JUMP_TYPICAL_FACTOR` times the median increment (and 0.5 % of the span), and that moves the
    input by at least :data:`JUMP_FRACTION` of its span.  A sine or triangle never qualifies at any
    frequency (its increments are all within a few times their median); a step train does at every
    step (its median increment is 0).

    Parameters
    ----------
    u : numpy.ndarray, shape (N,)
        Input in V.
    first : int
        First fitted sample.

    Returns
    -------
    list of Jump
        In time order.
    """
    x = np.asarray(u[first:], dtype=np.float64)
    if x.size < 3:
        return []
    span = float(np.ptp(x))
    if span <= 0:
        return []
    du = np.abs(np.diff(x))
    threshold = max(JUMP_TYPICAL_FACTOR * float(np.median(du)), 0.005 * span)
    fast = np.flatnonzero(du > threshold)
    jumps = []
    if not fast.size:
        return jumps
    # runs of consecutive fast increments: increment k moves x[k] to x[k + 1]
    breaks = np.flatnonzero(np.diff(fast) > 1)
    for lo, hi in zip(np.concatenate([[0], breaks + 1]), np.concatenate([breaks, [fast.size - 1]])):
        a, b = int(fast[lo]), int(fast[hi]) + 1
        if b - a <= JUMP_MAX_SAMPLES and abs(x[b] - x[a]) >= JUMP_FRACTION * span:
            jumps.append(Jump(first + a + 1, first + b, float(x[a]), float(x[b])))
    return jumps


def measure_transients(err: np.ndarray, first: int, jumps: list[Jump],
                       known: list[Transient] | None = None) -> list[Transient]:
    """Where the error of a fit stays far above its settled level after each jump and after ``first``.

    The record is cut into segments at ``first`` and at every jump.  Each segment's head (its first
    :data:`HEAD_FRACTION` of the record, at least 16 samples, at most half the segment) is where a
    transient is looked for; the settled level is the largest error outside every head.  A head's
    transient ends at its last error above :data:`TRANSIENT_FACTOR` times that level, and the window
    left out is twice as long as that (an exponential tail that left the threshold at time t is below
    the settled level by 2 t unless it started over 2.25 times the threshold), within the segment's
    first half.  A model error that merely grows with the amplitude (a decaying sine) is not taken
    for a transient: it does not exceed twice the largest error of the rest.  With ``known`` windows
    (from the fit before, which left them out) only errors after their end count: inside them the
    model was not fitted, and its errors there would widen them for that reason alone.

    Parameters
    ----------
    err : numpy.ndarray, shape (N,)
        Measured minus predicted output, in µm; NaN where not evaluated (before the delay).
    first : int
        First fitted sample.
    jumps : list of Jump
    known : list of Transient, optional
        The windows left out of the fit that gave ``err``.

    Returns
    -------
    list of Transient
        At most one per segment, in time order.
    """
    n = err.size
    known_end = {t.start: t.end for t in (known or [])}
    starts = [first] + [j.start for j in jumps]
    ends = starts[1:] + [n]
    owners = [None] + list(jumps)
    e = np.nan_to_num(np.abs(err), nan=0.0)
    head_len = max(16, int(HEAD_FRACTION * (n - first)))
    heads = [(s, s + min(head_len, (t - s) // 2)) for s, t in zip(starts, ends)]
    rest = np.ones(n, dtype=bool)
    rest[:first] = False
    for a, b in heads:
        rest[a:b] = False
    rest &= np.isfinite(err)
    if np.count_nonzero(rest) < 16:
        return []
    level = float(np.max(e[rest]))
    threshold = TRANSIENT_FACTOR * level
    found = []
    for (a, b), t, jump in zip(heads, ends, owners):
        above = np.flatnonzero(e[a:b] > threshold)
        above = above[above >= known_end.get(a, a) - a]
        if not above.size:
            continue
        end = min(a + 2 * (int(above[-1]) + 1), a + (t - a) // 2)
        found.append(Transient(a, end, jump, float(np.max(e[a:b])), level))
    return found


def settled_error(err: np.ndarray, keep: np.ndarray) -> float:
    """The largest error outside the transients, in µm."""
    e = np.abs(err[keep])
    e = e[np.isfinite(e)]
    return float(np.max(e)) if e.size else 0.0


def merge(old: list[Transient], new: list[Transient]) -> list[Transient]:
    """The windows of ``old`` widened by ``new`` (same start: the longer one), in time order."""
    by_start = {t.start: t for t in old}
    for t in new:
        have = by_start.get(t.start)
        if have is None or t.end > have.end:
            by_start[t.start] = Transient(t.start, t.end, t.jump,
                                          max(t.max_error_um, have.max_error_um if have else 0.0), t.settled_um)
    return [by_start[k] for k in sorted(by_start)]


def same_windows(a: list[Transient], b: list[Transient]) -> bool:
    return [(t.start, t.end) for t in a] == [(t.start, t.end) for t in b]


def output_mask(n: int, transients: list[Transient]) -> np.ndarray:
    """True at the output samples outside every transient."""
    keep = np.ones(n, dtype=bool)
    for t in transients:
        keep[t.start:t.end] = False
    return keep


def row_mask(n: int, transients: list[Transient], max_delay: int) -> np.ndarray:
    """True at the regressor rows whose target, at any delay up to ``max_delay``, is outside every transient.

    A row ``r`` is fitted to ``y[r + d]`` (the delay scan to ``y[r + max_delay]``), so the rows
    ``start - max_delay .. end - 1`` of each transient are left out.
    """
    keep = np.ones(n, dtype=bool)
    for t in transients:
        keep[max(0, t.start - max_delay):t.end] = False
    return keep


def describe(transients: list[Transient], sample_time_s: float, limit: int = 3) -> str:
    """``'0.3-0.342 s (after the jump from 0 to 8 V), ...'``, at most ``limit`` ranges and a count of the rest."""
    parts = []
    for t in transients[:limit]:
        t0, t1 = t.seconds(sample_time_s)
        why = ("before the input had swept its range" if t.memory else "at the start" if t.jump is None else
               f"after the jump from {t.jump.before_v:.3g} to {t.jump.after_v:.3g} V")
        parts.append(f"{t0:.4g}-{t1:.4g} s ({why})")
    more = len(transients) - limit
    return ", ".join(parts) + (f" and {more} more" if more > 0 else "")


def warn_transients(transients: list[Transient], sample_time_s: float, *, dynamics_known: bool,
                    settled_um: float, recording: str = "the recording", fitted: bool = True,
                    stacklevel: int = 3) -> None:
    """Say which time ranges were left out and why, in the user's words.

    Parameters
    ----------
    transients : list of Transient
    sample_time_s : float
        In s.
    dynamics_known : bool
        Whether the play regressors passed through D(s) (then D(s) did not explain the transient).
    settled_um : float
        The largest error elsewhere, in µm.
    recording : str
        How the message names the recording.
    fitted : bool
        Whether the recording was fitted (else only its errors were computed: a validation).
    """
    transients = [t for t in transients if not t.memory]
    if not transients:
        return
    worst = max(t.max_error_um for t in transients)
    share = sum(t.end - t.start for t in transients)
    if dynamics_known:
        what = "transients that the dynamics in the model file do not explain"
        advice = "check the dynamics with fit-dynamics on a step recording"
    else:
        what = ("transients (the actuator or its sensor settling, after a jump of the input or at the start) "
                "that a hysteresis model alone cannot follow")
        advice = ("to fit the actuator's transients instead, run fit-dynamics on a step recording first: "
                  "fit-hysteresis then accounts for its dynamics")
    left = "the fit and of its errors" if fitted else "the errors"
    warnings.warn(f"{recording} holds {what}: {describe(transients, sample_time_s)}, with errors up to "
                  f"{worst:.3g} µm against at most {settled_um:.3g} µm elsewhere; these "
                  f"{share * sample_time_s:.3g} s are left out of {left}; {advice}",
                  PiezoIdentWarning, stacklevel=stacklevel)
