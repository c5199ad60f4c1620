"""Creep from step-hold records, told apart from drift and disturbances (docs/creep.md).

The measured output of a hold record is modelled as::

    y = y0_r + (1 + g) (x - x0) + sum_j c_j (L_j[x] - x0) + v_r t + e

with ``x`` the fast model's output (hysteresis through D(s), from the model already fitted), ``L_j`` the
creep lags of :mod:`piezo_ident.models.creep`, ``c_j >= 0`` the creep weights, ``g`` a correction of the
fast model's scale (the sweeps the hysteresis was fitted from are slow enough to hold part of the fastest
creep: this is the joint part of the fit), and per record ``r`` an offset ``y0_r`` and a linear drift
``v_r``.  Linear in every unknown: a bounded least squares (``scipy.optimize.lsq_linear``) on block means
(``BLOCK_S``; creep is slower than 0.1 s).

Creep and drift are told apart in three ways:

1. A lag whose column the drift columns explain (``R^2 >= MAX_DRIFT_R2``: a hold in one direction only,
   a time constant longer than the record) cannot be separated from drift: it is left out and named.
2. Creep follows the step: the fitted creep is split into the response to each step (linear, so exactly)
   and each step's share is refitted on its own.  Creep is repeatable when every share is positive and
   they agree (``MAX_SHARE_SPREAD``); a disturbance fitted as creep gives shares of either sign.
3. The total creep must stand out of its own uncertainty (``MIN_TOTAL_Z`` standard deviations), with the
   covariance from the residuals' own correlation (Newey-West), not from white noise: a wander with
   1-10 s periods is 10 to 100 correlated samples per period.

When creep is not repeatable or not significant, the fit says so and returns no creep: the holds'
wander and the drift are reported as such.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from piezo_ident.errors import FitError, InputError
from piezo_ident.identify.creep_pairs import creep_in_dynamics, without_slow_pairs
from piezo_ident.models.creep import DEFAULT_TIME_CONSTANTS_S, Creep

#: the fit runs on means of blocks this long (s)
BLOCK_S = 0.01
#: a hold shorter than this (s) is not a hold
MIN_HOLD_S = 1.0
#: a lag whose column the drift columns explain this well cannot be told from drift
MAX_DRIFT_R2 = 0.98
#: steps' creep shares may differ by this fraction of their mean (std / mean) and still be one creep
MAX_SHARE_SPREAD = 0.5
#: the total creep must be this many of its standard deviations from zero
MIN_TOTAL_Z = 3.0
#: steps needed to call creep repeatable (at least one in each direction)
MIN_STEPS = 3
#: a block moves when the fast output changes by more than this fraction of its range
MOVE_FRACTION = 1e-3


@dataclass(frozen=True)
class HoldRecord:
    """One record with holds: the measured output and the fast model's output for its input.

    Parameters
    ----------
    name : str
        For messages (the file name).
    fast_um : array_like, shape (N,)
        The fast model's output (hysteresis through D(s), every path into the axis), µm.
    measured_um : array_like, shape (N,)
        The measured output, µm.
    sample_time_s : float
    """

    name: str
    fast_um: np.ndarray
    measured_um: np.ndarray
    sample_time_s: float


@dataclass(frozen=True)
class CreepFit:
    """The result of :func:`fit_creep`.

    ``creep`` is None when the records show no repeatable, significant creep (``conclusion`` says why).
    ``weights_std`` is the standard deviation of each weight (0 for a lag left out), ``total``/``total_std``
    the sum of the weights; ``drift_um_per_s`` and ``offset_um`` per record; ``fast_scale`` is ``1 + g``;
    ``shares`` the creep share of each step (1 for a creep that is the same in every hold);
    ``wander_um`` the RMS of the block residual, ``noise_um`` the sensor noise from the full-rate residual.
    """

    creep: Creep | None
    candidate: Creep
    weights_std: np.ndarray
    total: float
    total_std: float
    fast_scale: float
    drift_um_per_s: dict
    offset_um: dict
    shares: np.ndarray
    step_sizes_um: np.ndarray
    unseparable_s: tuple
    wander_um: float
    noise_um: float
    conclusion: str
    notes: tuple = field(default_factory=tuple)

    @property
    def repeatable(self) -> bool:
        return self.creep is not None

    def to_section(self) -> dict | None:
        """The ``creep`` section of MODEL.json (None when there is no creep to write)."""
        if self.creep is None:
            return None
        sec = self.creep.to_dict()
        sec.update({"weights_std": [float(s) for s in self.weights_std], "total_std": float(self.total_std),
                    "fast_scale": float(self.fast_scale),
                    "drift_um_per_s": {k: float(v) for k, v in self.drift_um_per_s.items()},
                    "step_shares": [float(s) for s in self.shares],
                    "unseparable_time_constants_s": [float(t) for t in self.unseparable_s],
                    "wander_um": float(self.wander_um), "noise_um": float(self.noise_um),
                    "conclusion": self.conclusion, "notes": list(self.notes)})
        return sec


def _blocks(a: np.ndarray, n: int) -> np.ndarray:
    m = a.shape[0] // n
    return a[: m * n].reshape(m, n, *a.shape[1:]).mean(axis=1)


def _holds(xb: np.ndarray, block_s: float) -> list[tuple[int, int]]:
    """Runs of blocks (start, end) where the fast output rests, at least ``MIN_HOLD_S`` long."""
    span = float(np.ptp(xb)) or 1.0
    still = np.r_[True, np.abs(np.diff(xb)) <= MOVE_FRACTION * span]
    runs, start = [], None
    for k, s in enumerate(still):
        if s and start is None:
            start = k
        if (not s or k == still.size - 1) and start is not None:
            end = k if not s else k + 1
            if (end - start) * block_s >= MIN_HOLD_S:
                runs.append((start, end))
            start = None
    return runs


def _step_pieces(x: np.ndarray, starts: list[int]) -> list[np.ndarray]:
    """``x - x[starts[0]]`` split at ``starts`` into one piece per step (their sum is it exactly)."""
    bounds = list(starts) + [x.size]
    pieces = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        p = np.zeros_like(x)
        p[a:b] = x[a:b] - x[a]
        if b < x.size:
            p[b:] = x[b] - x[a]
        pieces.append(p)
    return pieces


def _hac_cov(X: np.ndarray, r: np.ndarray, groups: list[slice]) -> np.ndarray:
    """Newey-West covariance of least-squares coefficients, Bartlett weights, lags within each group."""
    xtx_inv = np.linalg.pinv(X.T @ X)
    S = np.zeros((X.shape[1], X.shape[1]))
    for g in groups:
        xr = X[g] * r[g, None]
        rr = r[g] - r[g].mean()
        n = rr.size
        acf = np.correlate(rr, rr, "full")[n - 1:] / max(float(rr @ rr), 1e-300)
        below = np.nonzero(acf < np.exp(-1.0))[0]
        lag = int(min(max(2 * (below[0] if below.size else n), 1), n // 4))
        S += xr.T @ xr
        for l in range(1, lag + 1):
            w = 1.0 - l / (lag + 1.0)
            G = xr[l:].T @ xr[:-l]
            S += w * (G + G.T)
    return xtx_inv @ S @ xtx_inv


def fit_creep(records, *, time_constants_s=DEFAULT_TIME_CONSTANTS_S, block_s: float = BLOCK_S) -> CreepFit:
    """Fit the creep of one axis from its step-hold records, jointly with the fast model's scale.

    Parameters
    ----------
    records : sequence of HoldRecord
        Every record of the axis with holds (the same sample time).
    time_constants_s : array_like
        The lags' grid (default two per decade, 0.1 s to 100 s).
    block_s : float
        Length of the block means the fit runs on, s.

    Returns
    -------
    CreepFit

    Raises
    ------
    InputError
        No record, records of different sample times or too short for one block.
    FitError
        The bounded least squares failed.
    """
    from scipy.optimize import lsq_linear

    records = list(records)
    if not records:
        raise InputError("the creep fit needs at least one record with holds")
    ts = float(records[0].sample_time_s)
    if any(abs(r.sample_time_s - ts) > 1e-9 * ts for r in records):
        raise InputError("the creep fit's records must have one sample time")
    n_blk = max(1, int(round(block_s / ts)))
    bs = n_blk * ts
    grid = Creep(time_constants_s, np.zeros(len(np.ravel(time_constants_s))))
    tau = grid.time_constants_s
    rows, notes = [], []
    noise = []
    for rec in records:
        x = np.asarray(rec.fast_um, float).ravel()
        y = np.asarray(rec.measured_um, float).ravel()
        if x.size != y.size or x.size < 4 * n_blk:
            raise InputError(f"{rec.name}: the record is too short for the creep fit or its columns differ")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise InputError(f"{rec.name}: the record has samples that are not finite numbers")
        lags = grid.lag_responses(x, ts)
        xb, yb, lb = _blocks(x, n_blk), _blocks(y, n_blk), _blocks(lags, n_blk)
        tb = (np.arange(xb.size) + 0.5) * bs
        holds = _holds(xb, bs)
        if not holds or holds[0][0] > 0 or holds[0][1] * bs < 0.5:
            notes.append(f"{rec.name} does not rest before its first step: whatever it did before is in its "
                         f"first holds (fitted as drift); record at least 2 s at rest first")
        starts = [a for a, _ in holds[1:]] if holds and holds[0][0] == 0 else [a for a, _ in holds]
        # a step begins where the still run before its hold ended
        move_starts = []
        for a in starts:
            k = a - 1
            while k > 0 and abs(xb[k] - xb[k - 1]) > MOVE_FRACTION * (float(np.ptp(xb)) or 1.0):
                k -= 1
            move_starts.append(max(k, 0))
        rows.append({"name": rec.name, "x": x, "xb": xb, "yb": yb, "lb": lb, "tb": tb, "starts": move_starts})
        d = np.diff(y - x)
        noise.append(float(np.median(np.abs(d - np.median(d)))) / 0.6745 / np.sqrt(2.0))
    R = len(rows)
    J = tau.size
    # columns: J lags, fast scale, then per record offset and drift
    blocks_X, blocks_y, groups, n0 = [], [], [], 0
    for r, row in enumerate(rows):
        xb, yb, lb, tb = row["xb"], row["yb"], row["lb"], row["tb"]
        X = np.zeros((xb.size, J + 1 + 2 * R))
        X[:, :J] = lb
        X[:, J] = xb - xb[0]
        X[:, J + 1 + 2 * r] = 1.0
        X[:, J + 2 + 2 * r] = tb
        blocks_X.append(X)
        blocks_y.append(yb - xb)
        groups.append(slice(n0, n0 + xb.size))
        n0 += xb.size
    X, yv = np.vstack(blocks_X), np.concatenate(blocks_y)
    nuis = X[:, J + 1:]
    q, _ = np.linalg.qr(nuis)
    keep = np.ones(J, bool)
    for j in range(J):
        col = X[:, j]
        ss = float(col @ col)
        fitted = q @ (q.T @ col)
        r2 = float(fitted @ fitted) / ss if ss > 0 else 1.0
        keep[j] = ss > 0 and r2 < MAX_DRIFT_R2
    unseparable = tuple(float(t) for t in tau[~keep])
    if unseparable:
        notes.append(f"the records cannot tell creep with time constants {', '.join(f'{t:g}' for t in unseparable)} "
                     f"s from a linear drift (record holds in both directions, longer than the slowest creep "
                     f"to model): those lags are left out")
    cols = np.r_[np.nonzero(keep)[0], np.arange(J, X.shape[1])]
    Xk = X[:, cols]
    scale = np.sqrt(np.sum(Xk**2, axis=0))
    scale[scale == 0] = 1.0
    lo = np.r_[np.zeros(int(keep.sum())), np.full(Xk.shape[1] - int(keep.sum()), -np.inf)]
    sol = lsq_linear(Xk / scale, yv, bounds=(lo * scale, np.full(Xk.shape[1], np.inf)), method="bvls",
                     lsq_solver="exact")
    if not sol.success:
        raise FitError(f"the creep fit's bounded least squares did not converge ({sol.message})")
    beta = sol.x / scale
    resid = yv - Xk @ beta
    cov = _hac_cov(Xk, resid, groups)
    nk = int(keep.sum())
    c = np.zeros(J)
    c[keep] = beta[:nk]
    c_std = np.zeros(J)
    c_std[keep] = np.sqrt(np.maximum(np.diag(cov)[:nk], 0.0))
    total = float(c.sum())
    total_std = float(np.sqrt(max(np.sum(cov[:nk, :nk]), 0.0)))
    fast_scale = 1.0 + float(beta[nk])
    drift = {rows[r]["name"]: float(beta[nk + 2 + 2 * r]) for r in range(R)}
    offset = {rows[r]["name"]: float(beta[nk + 1 + 2 * r]) for r in range(R)}
    candidate = Creep(tau, c)
    shares, sizes = _step_shares(rows, candidate, X[:, J + 1:], yv - X[:, J] * beta[nk], n_blk, ts)
    if total <= 0:
        shares = np.full(shares.size, np.nan)        # no creep to share
    wander = float(np.sqrt(np.mean(resid**2)))
    noise_um = float(np.median(noise))
    conclusion, ok = _conclude(total, total_std, shares, sizes, wander, noise_um, drift)
    return CreepFit(creep=candidate if ok else None, candidate=candidate, weights_std=c_std, total=total,
                    total_std=total_std, fast_scale=fast_scale, drift_um_per_s=drift, offset_um=offset,
                    shares=shares, step_sizes_um=sizes, unseparable_s=unseparable, wander_um=wander,
                    noise_um=noise_um, conclusion=conclusion, notes=tuple(notes))


def fit_with_creep(record: HoldRecord, creep: Creep, conclusion: str, *, block_s: float = BLOCK_S) -> CreepFit:
    """The hold record's offset, drift and fast scale for a given creep (the model's), as a CreepFit to draw.

    What fit-all kept (the creep the hysteresis was refitted with) against one record: the same columns as
    :func:`fit_creep` with the creep's lags fixed, an ordinary least squares.
    """
    ts = float(record.sample_time_s)
    n_blk = max(1, int(round(block_s / ts)))
    x = np.asarray(record.fast_um, float).ravel()
    y = np.asarray(record.measured_um, float).ravel()
    xb, yb = _blocks(x, n_blk), _blocks(y, n_blk)
    lag = _blocks(creep.lag_responses(x, ts), n_blk) @ creep.weights
    tb = (np.arange(xb.size) + 0.5) * n_blk * ts
    X = np.column_stack([xb - xb[0], np.ones(xb.size), tb])
    beta, *_ = np.linalg.lstsq(X, yb - xb - lag, rcond=None)
    resid = yb - xb - lag - X @ beta
    total = float(np.sum(creep.weights))
    std = creep.extra.get("weights_std")
    return CreepFit(creep=creep, candidate=creep, weights_std=np.asarray(std if std else np.zeros(creep.weights.size)),
                    total=total, total_std=float(creep.extra.get("total_std", 0.0)), fast_scale=1.0 + float(beta[0]),
                    drift_um_per_s={record.name: float(beta[2])}, offset_um={record.name: float(beta[1])},
                    shares=np.zeros(0), step_sizes_um=np.zeros(0), unseparable_s=(),
                    wander_um=float(np.sqrt(np.mean(resid**2))), noise_um=float("nan"), conclusion=conclusion)


def _step_shares(rows, creep: Creep, nuis: np.ndarray, target: np.ndarray, n_blk: int, ts: float):
    """Each step's share of the fitted creep, refitted beside the drift columns (1 each for a repeatable creep).

    ``target`` is the measured output less the fast model (fitted creep + drift + residual), in blocks.
    """
    cols, sizes = [], []
    n0 = 0
    for row in rows:
        x, nb = row["x"], row["xb"].size
        for piece in _step_pieces(x, [k * n_blk for k in row["starts"]]):
            z = np.zeros(nuis.shape[0])
            z[n0:n0 + nb] = _blocks(creep.lag_responses(piece, ts) @ creep.weights, n_blk)
            cols.append(z)
            sizes.append(float(piece[-1]))
        n0 += nb
    if not cols:
        return np.zeros(0), np.zeros(0)
    Z = np.column_stack(cols)
    sol, *_ = np.linalg.lstsq(np.hstack([Z, nuis]), target, rcond=None)
    return sol[: Z.shape[1]], np.asarray(sizes)


def _conclude(total, total_std, shares, sizes, wander, noise, drift) -> tuple[str, bool]:
    drift_txt = ", ".join(f"{k} {v * 1e3:+.2f} nm/s" for k, v in drift.items())
    big = np.abs(sizes) > 0.05 * (np.max(np.abs(sizes)) if sizes.size else 1.0)
    sh = shares[big]
    directions = set(np.sign(sizes[big]).tolist())
    if sh.size < MIN_STEPS or directions != {-1.0, 1.0}:
        return (f"cannot tell creep from drift: {sh.size} steps in {'both directions' if len(directions) == 2 else 'one direction'};"
                f" record holds after at least {MIN_STEPS} steps in both directions (drift {drift_txt})", False)
    if not total > 0 or total < MIN_TOTAL_Z * total_std:
        return (f"no significant creep: total {total * 100:.2f} % +- {total_std * 100:.2f} % of the step; the holds "
                f"wander by {wander * 1e3:.1f} nm RMS ({wander / max(noise, 1e-12):.0f}x the sensor noise); drift "
                f"{drift_txt}", False)
    mean = float(np.mean(sh))
    spread = float(np.std(sh)) / mean if mean > 0 else np.inf
    if np.any(sh <= 0) or spread > MAX_SHARE_SPREAD:
        return (f"no repeatable creep: the steps' creep shares are {', '.join(f'{s:.2f}' for s in sh)} (a creep "
                f"that follows the step gives about 1 each); the holds wander by {wander * 1e3:.1f} nm RMS "
                f"({wander / max(noise, 1e-12):.0f}x the sensor noise), fitted as disturbance; drift {drift_txt}",
                False)
    return (f"creep {total * 100:.2f} % +- {total_std * 100:.2f} % of the step, repeatable over {sh.size} steps "
            f"(shares {min(sh):.2f} to {max(sh):.2f}); drift {drift_txt}", True)


def design_accuracy(fast_um: np.ndarray, sample_time_s: float, noise_um: float, *,
                    time_constants_s=DEFAULT_TIME_CONSTANTS_S, block_s: float = BLOCK_S) -> dict:
    """Standard deviations of the creep weights a hold record of ``fast_um`` gives at white sensor noise.

    The fit's columns (lags, fast scale, offset, drift) for the planned fast output; white noise of
    ``noise_um`` per sample is ``noise_um / sqrt(n)`` per block of ``n`` samples.  A coloured wander
    (disturbances of 1-10 s periods) is not white: it multiplies these by about its RMS over the noise.

    Returns
    -------
    dict
        ``weights_std`` (per lag), ``total_std`` (their sum), both as fractions of the step, and the grid.
    """
    ts = float(sample_time_s)
    n_blk = max(1, int(round(block_s / ts)))
    grid = Creep(time_constants_s, np.zeros(len(np.ravel(time_constants_s))))
    x = np.asarray(fast_um, float).ravel()
    xb = _blocks(x, n_blk)
    X = np.column_stack([_blocks(grid.lag_responses(x, ts), n_blk), xb - xb[0], np.ones(xb.size),
                         (np.arange(xb.size) + 0.5) * n_blk * ts])
    cov = np.linalg.pinv(X.T @ X) * (noise_um**2 / n_blk)
    J = grid.time_constants_s.size
    return {"time_constants_s": [float(t) for t in grid.time_constants_s],
            "weights_std": [float(s) for s in np.sqrt(np.maximum(np.diag(cov)[:J], 0.0))],
            "total_std": float(np.sqrt(max(np.sum(cov[:J, :J]), 0.0))), "noise_um": float(noise_um)}


def fit_plan_creep(doc: dict, plan, recordings: dict) -> list[str]:
    """Fit the creep of every driven axis from the plan's step-hold records into ``doc`` (fit-all's step).

    The fast model is ``doc``'s own (every path's hysteresis and D(s), fitted before), played on each
    record's inputs; a repeatable creep goes into ``axes.<axis>.creep``, what the fit concluded in any case
    into ``axes.<axis>.creep_fit``.

    Returns
    -------
    list of str
        One line per axis (for fit-all's progress), none without step-hold records.
    """
    holds = [e for e in plan.experiments if e.kind == "creep" and e.file in recordings]
    if not holds:
        return []
    lines = []
    for ax in plan.axes:
        def records():
            recs = []
            for e in holds:
                x = _fast_output(doc, ax, recordings[e.file], plan.sample_time_s)
                if x is None:
                    return None
                recs.append(HoldRecord(e.file, x, recordings[e.file][ax], plan.sample_time_s))
            return recs

        if records() is None:
            return [f"creep not fitted: the fast model of {ax} is incomplete (its hysteresis and dynamics "
                    f"are needed first)"]
        # the creep the step fit's D(s) took as slow pairs goes to the creep's lags, if the holds show a creep
        moved = _move_slow_pairs(doc, ax)
        fit = fit_creep(records())
        if moved and fit.creep is None:
            _restore(doc, ax, moved)
            moved = {}
            fit = fit_creep(records())
        sec = doc["axes"][ax]
        sec.pop("creep", None)
        joint = {}
        if fit.creep is not None:
            fit, joint = _alternate(doc, ax, fit, plan, recordings, records, moved.get(ax))
            sec["creep"] = fit.to_section()
        if moved:
            joint["dynamics_pairs_moved"] = {k: _path(doc, ax, k)["dynamics"]["creep_pairs_moved"] for k in moved}
        in_d = creep_in_dynamics(sec.get("dynamics"))
        if in_d is not None:
            joint["creep_in_dynamics"] = in_d
            joint["total_with_dynamics"] = float((1.0 + fit.total) * (1.0 + in_d["share"]) - 1.0)
        sec["creep_fit"] = {**joint, "conclusion": fit.conclusion, "notes": list(fit.notes),
                            "total": float(fit.total), "total_std": float(fit.total_std),
                            "drift_um_per_s": {k: float(v) for k, v in fit.drift_um_per_s.items()},
                            "wander_um": float(fit.wander_um), "noise_um": float(fit.noise_um)}
        lines.append(f"creep {ax}: {fit.conclusion}")
        lines.extend(f"creep {ax}: {n}" for n in fit.notes)
    return lines


def _path(doc: dict, ax: str, src: str) -> dict:
    sec = doc["axes"][ax]
    return sec if src == ax else sec["coupling"][src]


def _move_slow_pairs(doc: dict, ax: str) -> dict:
    """Every path into ``ax`` whose D(s) has creep-like pairs gets D(s) without them; ``{source: old section}``."""
    sec = doc["axes"][ax]
    moved = {}
    for src in [ax] + list(sec.get("coupling", {})):
        part = _path(doc, ax, src)
        new = without_slow_pairs(part["dynamics"]) if isinstance(part.get("dynamics"), dict) else None
        if new is not None:
            moved[src] = part["dynamics"]
            part["dynamics"] = new
    return moved


def _restore(doc: dict, ax: str, moved: dict) -> None:
    for src, old in moved.items():
        _path(doc, ax, src)["dynamics"] = old


#: rounds of (hysteresis with the creep removed, creep from the new fast model) at most
MAX_ROUNDS = 3
#: the rounds stop when the creep's total moves by less than this many of its standard deviations
ROUND_TOLERANCE = 0.25


def _alternate(doc: dict, ax: str, fit: CreepFit, plan, recordings: dict, records,
               fast_dynamics: dict | None = None) -> tuple[CreepFit, dict]:
    """Every path into ``ax`` refitted on its sweep with the creep removed, then the creep refitted from the
    new fast model, until the creep's total settles (``ROUND_TOLERANCE``, at most ``MAX_ROUNDS``).

    The creep-free hysteresis fits bend their radii and weights to absorb the creep the sweeps show, and
    the creep fit absorbs their level errors at the holds (in its slowest lag); each round takes out some
    of both.  A round whose creep is no longer repeatable ends the rounds with the previous one.

    ``fast_dynamics`` is the direct path's D(s) section of the fast model alone (the step fit's, before its
    slow pairs moved into the creep), for the held-out comparison.

    Returns
    -------
    (CreepFit, dict)
        The last creep fit (the hysteresis in ``doc`` was fitted with its creep, or with the one before it
        when the rounds stopped on the tolerance) and the ``creep_fit`` entries about the joint fit.
    """
    from piezo_ident.identify.creep_joint import held_out_rms
    from piezo_ident.models.dynamics import Dynamics
    from piezo_ident.models.hysteresis import PIModel

    sec = doc["axes"][ax]
    files = {(e.kind, e.axis): e.file for e in plan.experiments if e.kind.startswith("hysteresis")}
    ts = plan.sample_time_s
    before = dict(sec["hysteresis"])
    totals, done = [float(fit.total)], {}
    for _ in range(MAX_ROUNDS):
        saved, failed = _refit_paths(doc, ax, fit.creep, plan, recordings, files)
        if failed:
            done["refit_failed"] = failed
        if not saved:
            break
        done["hysteresis_refitted_with_creep"] = sorted(saved)
        new = fit_creep(records())
        if new.creep is None:
            done["rounds_note"] = f"the creep refitted after the hysteresis was not repeatable ({new.conclusion})"
            break
        settled = abs(new.total - fit.total) <= ROUND_TOLERANCE * new.total_std
        fit = new
        totals.append(float(fit.total))
        if settled:
            break
    done["creep_totals_by_round"] = totals
    check = recordings.get(files.get(("hysteresis_check", ax)))
    if check is not None and "hysteresis_refitted_with_creep" in done:
        u, y = check[f"u_{ax}"], check[ax]
        dyn = Dynamics.from_dict(sec["dynamics"])
        alone = Dynamics.from_dict(fast_dynamics) if fast_dynamics is not None else dyn
        done["held_out_rms_um"] = {
            "with_creep": held_out_rms(PIModel.from_dict(sec["hysteresis"]), dyn, fit.creep, u, y, ts),
            "fast_model_alone": held_out_rms(PIModel.from_dict(before), alone, None, u, y, ts)}
    return fit, done


def _refit_paths(doc: dict, ax: str, creep: Creep, plan, recordings: dict, files: dict) -> tuple[list, list]:
    """Every fitted path into ``ax`` refitted on its recorded sweep with ``creep`` removed.

    Returns the paths done and, for a path whose refit failed (its section is kept), why.
    """
    from piezo_ident.identify.creep_joint import refit_section
    from piezo_ident.models.dynamics import Dynamics

    sec = doc["axes"][ax]
    paths = [(ax, sec)] + [(src, part) for src, part in sec.get("coupling", {}).items()]
    done, failed = [], []
    for src, part in paths:
        sweep = recordings.get(files.get(("hysteresis", src)))
        if sweep is None or "hysteresis" not in part:
            continue
        chk = recordings.get(files.get(("hysteresis_check", src)))
        dyn = Dynamics.from_dict(part["dynamics"]) if "dynamics" in part else None
        name = f"{src}->{ax}" if src != ax else ax
        try:
            part["hysteresis"] = refit_section(
                part["hysteresis"], dyn, creep, sweep[f"u_{src}"], sweep[ax], plan.sample_time_s,
                float(plan.operating_voltage_v[src]), None if chk is None else (chk[f"u_{src}"], chk[ax]))
        except (InputError, FitError) as exc:
            failed.append(f"{name}: {exc}")
            continue
        done.append(name)
    return done, failed


def _fast_output(doc: dict, ax: str, rec, ts: float) -> np.ndarray | None:
    """Output ``ax`` of ``doc``'s fast model (every fitted path into it: hysteresis, then D(s) with its delay,
    at rest before the first sample) for the inputs of ``rec``; None when the direct path is not fitted."""
    from piezo_ident.identify.creep_joint import predict
    from piezo_ident.models.dynamics import Dynamics
    from piezo_ident.models.hysteresis import PIModel

    sec = doc["axes"].get(ax, {})
    paths = [(ax, sec)] + list(sec.get("coupling", {}).items())
    total = None
    for src, part in paths:
        if "hysteresis" not in part or "dynamics" not in part:
            if src == ax:
                return None
            continue                                # a cross path found negligible: nothing to add
        y = predict(PIModel.from_dict(part["hysteresis"]), Dynamics.from_dict(part["dynamics"]), None,
                    np.asarray(rec[f"u_{src}"], dtype=float), ts)
        total = y if total is None else total + y
    return total
