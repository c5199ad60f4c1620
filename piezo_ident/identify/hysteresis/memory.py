"""The operator memory a recording starts with, and the sample after which the input has wiped it.

A recording rarely starts with the device in a known state: a user's actuator was driven before (the
previous file of a plan, yesterday's run, a bias set by hand), so at the first sample every play operator
holds a state left by that history.  What is known of the state of an operator of radius ``r``
(paper eq. 1) is only that it lies within ``r`` of the input: ``p_0 in [u_0 - r, u_0 + r]``.  The fit
estimates it from the one-parameter family of :func:`~piezo_ident.identify.hysteresis.bank.initial_state`
(the states after one monotone move to ``u_0``), which holds a device at rest after a demagnetising
sweep or after a single move, but not the staircase memory of an arbitrary history (several reversals:
steps of several sizes, a multisine around the operating voltage).

The input itself wipes that memory.  A play step is a clip, so the state after any input is a clip of the
initial state, ``p_k = clip(p_0, a_k, b_k)``: it no longer depends on ``p_0`` once the trajectories
started from the two ends of the interval, ``u_0 - r`` and ``u_0 + r``, have met (they meet once the input
has travelled ``2 r`` in one direction, or has gone to its extremes on both sides).  From then on the
operator's state is what the input made it, whatever the history.  :func:`wiped_sample` finds that sample
exactly, from the input alone; operators of smaller radii are wiped no later (tested as a property).

The fit uses it twice (:mod:`~piezo_ident.identify.hysteresis.pifit`):

* the delay is also scored on the rows after the wiping (:func:`~piezo_ident.identify.hysteresis.delay.scan_delay`):
  a start the initial-state family cannot represent is otherwise what the delay is chosen to absorb (69
  samples instead of 0 on a plan's sweep that starts with the memory its step train and multisine left);
* when the samples before the wiping misfit against the rest, the radii and weights are fitted on the
  samples after it (which no initial state affects), and a state per operator, constrained to the states a
  play bank can reach, is fitted to the samples before it (:func:`estimate_memory`).  It is kept when it
  fits them (the weights are then solved on every sample with it); when it does not, and no transient at
  the start accounts for the misfit either, those samples are left out with a warning naming their time
  range (:func:`start_cause`).

Why the states are estimated rather than those samples left out at once: they often hold the recording's
only first loading curve, and a device's memory is, within the model, exactly one state per operator; when
such a state fits, nothing is lost.  Why not jointly with the radii: a state per operator changes meaning
whenever a radius moves, so the radii (and the delay) come from the samples after the wiping, which no state
affects, and the states are then fitted with the radii held; they cannot bias the radii or the delay.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from piezo_ident.models.play import kernel_input, play

#: a state per operator is tried when the RMS error before the wiping exceeds this many times the one after it
#: (or a transient was found at the start); on a recording whose start the one-parameter state fits, the
#: two agree to about 1 % (thousands of samples of the same noise)
TRY_RMS_FACTOR = 1.1
#: the samples before the wiping misfit when their RMS error exceeds this many times the one after it ...
MISFIT_RMS_FACTOR = 1.5
#: ... and their largest error exceeds this many times the largest after it (a memory misfit is
#: systematic: it lifts the whole stretch, not a few samples)
MISFIT_MAX_FACTOR = 1.5
#: a state per operator replaces the one-parameter state when it lowers the squared error before the
#: wiping by more than this many noise variances per extra unknown (the noise variance from the samples
#: after the wiping), as the delay scan's choice is made within 4 noise variances
NOISE_VARIANCES_PER_UNKNOWN = 4.0
#: the wiping is looked for only when the stretch after it holds at least this fraction of the fitted
#: samples and two turning points of the input (a rising and a falling branch): else there is not
#: enough after it to judge by, and the fit uses every sample as it would without this check
MIN_AFTER_FRACTION = 0.2


@njit(cache=True, nogil=True)
def _wiped(u, r):
    lo = u[0] - r
    hi = u[0] + r
    for k in range(u.shape[0]):
        lo = play(u[k], r, lo)
        hi = play(u[k], r, hi)
        if lo == hi:
            return k
    return u.shape[0]


def wiped_sample(u_v, radius_v: float) -> int:
    """The first sample at which the state of a play operator of radius ``radius_v`` is the input's alone.

    Parameters
    ----------
    u_v : array_like, shape (N,)
        Input in V, from the recording's first sample.
    radius_v : float
        Radius in V (>= 0).

    Returns
    -------
    int
        The index ``k`` of the first sample after which (inclusive) the operator's state is the same for
        every state it may have had before the first sample (within ``radius_v`` of ``u_v[0]``); ``N``
        when the input never wipes it.  0 for radius 0.

    References
    ----------
    Paper eq. 1 (the play operator).
    """
    u = kernel_input(u_v)
    if u.size == 0:
        return 0
    return int(_wiped(u, float(radius_v)))


def enough_after(u: np.ndarray, first: int, wiped: int) -> bool:
    """Whether the stretch after ``wiped`` is long and varied enough to judge the samples before it by.

    At least :data:`MIN_AFTER_FRACTION` of the samples from ``first`` on, and two turning points of the input
    (a rising and a falling branch) larger than 5 % of its span.
    """
    from piezo_ident.identify.hysteresis.checks import reversals

    n_fit = u.size - first
    if wiped <= first or n_fit <= 0 or u.size - wiped < MIN_AFTER_FRACTION * n_fit:
        return False
    after = u[wiped:]
    return reversals(after, 0.05 * float(np.ptp(u[first:]))) >= 2


def _before_after(err: np.ndarray, first: int, wiped: int, keep: np.ndarray | None):
    """The finite errors of ``first .. wiped - 1`` and of ``wiped ..`` (inside ``keep``); None when either has < 16."""
    ok = np.isfinite(err)
    if keep is not None:
        ok &= keep
    idx = np.arange(err.size)
    e_b, e_a = err[ok & (idx >= first) & (idx < wiped)], err[ok & (idx >= wiped)]
    if e_b.size < 16 or e_a.size < 16:
        return None
    return e_b, e_a


def rms_ratio(err: np.ndarray, first: int, wiped: int, keep: np.ndarray | None = None) -> float:
    """The RMS error before the wiping over the one after it (1 when either part is too short to tell)."""
    parts = _before_after(err, first, wiped, keep)
    if parts is None:
        return 1.0
    e_b, e_a = parts
    return float(np.sqrt(np.mean(e_b ** 2)) / max(np.sqrt(np.mean(e_a ** 2)), 1e-300))


def memory_misfit(err: np.ndarray, first: int, wiped: int, keep: np.ndarray | None = None) -> tuple[float, float] | None:
    """Whether the samples before the wiping misfit against those after it: ``(rms_before, rms_after)`` or None.

    A model run from an initial state that represents the device's memory fits before the wiping as well
    as after it; one that does not leaves an error that lasts until the input has swept the operators
    concerned.  The samples ``first .. wiped - 1`` misfit when their RMS error exceeds
    :data:`MISFIT_RMS_FACTOR` times the RMS error after the wiping and their largest error
    :data:`MISFIT_MAX_FACTOR` times the largest after it (both, so that neither a few outliers nor a
    slightly larger noise passes for a memory).

    Parameters
    ----------
    err : numpy.ndarray, shape (N,)
        Measured minus predicted output in µm (NaN where not evaluated, e.g. before the delay).
    first : int
        First fitted sample.
    wiped : int
        The output sample from which every operator's state is the input's.
    keep : numpy.ndarray of bool, shape (N,), optional
        Samples to count (outside the transients after jumps).

    Returns
    -------
    (float, float) or None
        The RMS errors before and after, in µm, when the samples before misfit; else None.
    """
    parts = _before_after(err, first, wiped, keep)
    if parts is None:
        return None
    e_b, e_a = parts
    rms_b, rms_a = float(np.sqrt(np.mean(e_b ** 2))), float(np.sqrt(np.mean(e_a ** 2)))
    if (rms_b > MISFIT_RMS_FACTOR * rms_a
            and float(np.max(np.abs(e_b))) > MISFIT_MAX_FACTOR * float(np.max(np.abs(e_a)))):
        return rms_b, rms_a
    return None


def reachable_steps(radii: np.ndarray) -> np.ndarray:
    """The widths ``r_i - r_{i-1}`` (``r_0`` for the first) that bound the steps of a reachable state.

    A state vector is what a play bank can hold after some input ending at ``u_0`` when
    ``|p_0 - u_0| <= r_0`` and ``|p_i - p_{i-1}| <= r_i - r_{i-1}`` (radii ascending): the memory curve
    of a Prandtl-Ishlinskii model is 1-Lipschitz in the radius and within ``r`` of the input.
    """
    return np.diff(np.concatenate([[0.0], radii]))


def estimate_memory(u: np.ndarray, y: np.ndarray, model, filt, first: int, wiped: int,
                    keep: np.ndarray | None = None, max_rows: int = 20_000) -> np.ndarray:
    """The operator states at the first sample, one per operator, that best fit the samples before the wiping.

    Radii, weights, offset and delay stay those of ``model``; the states are bounded to the ones a play
    bank can reach (:func:`reachable_steps`: parametrised by their steps, each within its bound), and
    fitted by bounded nonlinear least squares (scipy ``least_squares``, trust-region reflective) on the
    rows ``first .. wiped - 1``, from the model's own initial state moved slightly inside the bounds
    (on a bound an operator may clamp at the first sample, and its derivative be zero from there).
    Only those rows depend on the states: after ``wiped`` every operator's state is the input's.

    Parameters
    ----------
    u, y : numpy.ndarray, shape (N,)
        Input in V and measured output in µm (in the fit's sign: see ``PIFit``).
    model : PIModel
        Radii ascending from 0.
    filt : SensorFilter
        The sensor model the regressors pass through.
    first, wiped : int
        First fitted sample and the wiping sample (regressor rows; the output is ``delay`` samples later).
    keep : numpy.ndarray of bool, shape (N,), optional
        Output samples that count (outside the transients after jumps).
    max_rows : int
        Rows used at most (evenly spaced).

    Returns
    -------
    numpy.ndarray, shape (n,)
        The states, in V (the model's initial state when there are too few rows to fit them).
    """
    from scipy.optimize import least_squares

    from piezo_ident.identify.hysteresis.bank import regressors, sample_rows

    d = model.delay_samples
    r, w, c = model.radii, model.weights, float(model.offset)
    u0 = float(u[0])
    mask = np.zeros(u.size, dtype=bool)
    mask[first:max(first, min(wiped, u.size - d))] = True
    if keep is not None:
        mask[: u.size - d] &= keep[d:]
    rows = sample_rows(u.size, first, d, max_rows, mask)
    width = reachable_steps(r)
    start = np.clip(model.initial_state, u0 - r, u0 + r)
    if rows.size < 16 or not np.any(width > 0):
        return start
    free = np.flatnonzero(width > 0)
    target = y[rows + d]
    steps0 = np.diff(np.concatenate([[u0], start]))
    steps0 = np.clip(steps0, -width, width) * 0.98           # strictly inside the bounds

    def states(x):
        s = steps0.copy()
        s[free] = x
        s[width == 0] = 0.0
        return u0 + np.cumsum(s)

    last: dict = {}

    def run(x):
        # one pass of the bank gives the residual and its Jacobian (least_squares asks for both at a point)
        key = x.tobytes()
        if last.get("key") != key:
            phi, _, d_q = regressors(u, r, None, filt, rows, derivatives=True, states=states(x))
            # d res / d p_i = w_i d_q[:, i];  p_i = u0 + sum_{j <= i} step_j
            g = np.cumsum((d_q * w)[:, ::-1], axis=1)[:, ::-1]
            last.update(key=key, res=phi @ w + c - target, jac=g[:, free])
        return last

    def fun(x):
        return run(x)["res"]

    def jac(x):
        return run(x)["jac"]

    sol = least_squares(fun, steps0[free], jac=jac, bounds=(-width[free], width[free]), method="trf",
                        x_scale="jac", ftol=0.01 / rows.size, xtol=1e-10, gtol=1e-10, max_nfev=100)
    if not np.isfinite(sol.cost):
        return start
    return states(sol.x)


@dataclass(frozen=True)
class MemoryOutcome:
    """How a fit or an evaluation dealt with the memory a recording starts with.

    Attributes
    ----------
    wiped : int or None
        The output sample from which every operator's state is the input's (the wiping row plus the
        delay); None when the input never wipes them.
    initial_state : str
        ``'estimated'`` (the one-parameter family fits), ``'estimated per operator'`` (the samples before
        the wiping misfit with it, and a reachable state per operator fits them) or ``'left out'``
        (neither fits them: ``window`` is left out of the fit and its errors).
    window : Transient or None
        The samples left out (``memory=True``).
    """

    wiped: int | None = None
    initial_state: str = "estimated"
    window: object = None

    def record(self, sample_time_s: float) -> dict:
        """As plain JSON values, times in s (for the model file's ``fit.memory``)."""
        return {"wiped_s": None if self.wiped is None else float(self.wiped * sample_time_s),
                "initial_state": self.initial_state,
                "excluded_s": None if self.window is None else [float(t) for t in self.window.seconds(sample_time_s)]}


def start_cause(err_family: np.ndarray, err_memory: np.ndarray, first: int, wiped: int, keep: np.ndarray,
                start_windows: list, n_states: int) -> str:
    """What the start of a recording (the samples before the wiping) fits with.

    Returns
    -------
    str
        ``'memory'`` when the state per operator (``err_memory``) fits them better than the one-parameter
        state (``err_family``) by more than :data:`NOISE_VARIANCES_PER_UNKNOWN` noise variances per extra
        unknown and leaves no misfit (:func:`memory_misfit`); else ``'settling'`` when the transients found
        at the start (``start_windows``) account for the misfit of the one-parameter state (a
        rate-dependent transient after the start: what the model cannot follow lasts a time, not until
        the input has swept the range); else ``'family'`` when the one-parameter state leaves no misfit;
        else ``'unexplained'``.

    Parameters
    ----------
    err_family, err_memory : numpy.ndarray, shape (N,)
        Measured minus predicted output (µm) with either state, NaN where not evaluated.
    first, wiped : int
        First fitted sample and the output sample from which the memory is wiped.
    keep : numpy.ndarray of bool, shape (N,)
        Outside the transients after the input's jumps.
    start_windows : list of Transient
        The transients found at the start with the one-parameter state.
    n_states : int
        Number of operators (the state per operator has ``n_states - 1`` more unknowns).
    """
    from piezo_ident.identify.hysteresis.transients import output_mask

    fam, mem = _before_after(err_family, first, wiped, keep), _before_after(err_memory, first, wiped, keep)
    if fam is not None and mem is not None:
        sigma2 = float(np.mean(mem[1] ** 2))
        gain = float(fam[0] @ fam[0] - mem[0] @ mem[0])
        if gain > NOISE_VARIANCES_PER_UNKNOWN * max(n_states - 1, 1) * sigma2 and memory_misfit(
                err_memory, first, wiped, keep) is None:
            return "memory"
    if start_windows and memory_misfit(err_family, first, wiped, keep & output_mask(keep.size, start_windows)) is None:
        return "settling"
    if memory_misfit(err_family, first, wiped, keep) is None:
        return "family"
    return "unexplained"


def memory_window(err: np.ndarray, first: int, wiped: int, keep: np.ndarray):
    """The samples ``first .. wiped - 1`` as a window left out, with the largest errors before and after."""
    from piezo_ident.identify.hysteresis.transients import Transient

    e = np.nan_to_num(np.abs(err), nan=0.0) * keep
    return Transient(first, wiped, None, float(np.max(e[first:wiped], initial=0.0)),
                     float(np.max(e[wiped:], initial=0.0)), memory=True)


def warn_memory(window, sample_time_s: float, *, recording: str = "the recording", fitted: bool = True,
                stacklevel: int = 3) -> None:
    """Say, in the user's words, that the start of a recording was left out and why."""
    import warnings

    from piezo_ident.errors import PiezoIdentWarning

    if window is None:
        return
    t0, t1 = window.seconds(sample_time_s)
    left = "the fit and of its errors" if fitted else "the errors"
    warnings.warn(f"{recording} fits worse before its input has swept the whole range ({t0:.4g}-{t1:.4g} s: "
                  f"errors up to {window.max_error_um:.3g} µm against at most {window.settled_um:.3g} µm after) "
                  f"than any operator state the actuator could have brought from before the recording explains, "
                  f"so those {t1 - t0:.3g} s are left out of {left}; if the actuator was still moving or settling "
                  f"when the recording started, let it rest first, or start the recording with a sweep over the "
                  f"whole range", PiezoIdentWarning, stacklevel=stacklevel)
