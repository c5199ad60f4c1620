"""The step recordings a dynamics fit takes: :class:`StepRecord` and the accepted data forms."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import InputError


@dataclass(frozen=True)
class StepRecord:
    """Input and measured output of one step recording.

    Parameters
    ----------
    input_v : ndarray, shape (N,)
        Input voltage in V.
    output_um : ndarray, shape (N,)
        Measured output in µm.
    sample_time_s : float
        Sample time in s.
    source : str
        Where the data came from, for messages and provenance.
    start_time_s : float
        Time of the first sample in s.
    """

    input_v: np.ndarray
    output_um: np.ndarray
    sample_time_s: float
    source: str = "array"
    start_time_s: float = 0.0


def as_step_records(data, sample_time_s: float | None = None) -> list[StepRecord]:
    """Normalise the accepted data forms to a list of :class:`StepRecord`.

    Parameters
    ----------
    data : AxisData, StepRecord, tuple ``(input_v, output_um[, sample_time_s])``, or a list of these
    sample_time_s : float, optional
        For tuples without a sample time.

    Returns
    -------
    list of StepRecord

    Raises
    ------
    InputError
        Unusable data, or recordings with different sample times.
    """
    if isinstance(data, (StepRecord, tuple)) or hasattr(data, "input_v"):
        data = [data]
    records = []
    for i, item in enumerate(list(data)):
        if isinstance(item, StepRecord):
            rec = item
        elif hasattr(item, "input_v") and hasattr(item, "output_um"):
            t = getattr(item, "time_s", None)
            rec = StepRecord(np.asarray(item.input_v, float), np.asarray(item.output_um, float),
                             float(item.sample_time_s), str(getattr(item, "source", f"recording {i + 1}")),
                             float(t[0]) if t is not None and len(t) else 0.0)
        elif isinstance(item, tuple) and len(item) in (2, 3):
            ts = item[2] if len(item) == 3 else sample_time_s
            if ts is None:
                raise InputError("give the sample time of array data (sample_time_s=...)")
            rec = StepRecord(np.asarray(item[0], float).ravel(), np.asarray(item[1], float).ravel(), float(ts),
                             f"array {i + 1}")
        else:
            raise InputError(f"cannot fit dynamics to {type(item).__name__}: give AxisData, StepRecord or (u, y) arrays")
        if not (np.isfinite(rec.sample_time_s) and rec.sample_time_s > 0):
            raise InputError(f"Recording {rec.source}: the sample time must be positive, not {rec.sample_time_s}")
        if rec.input_v.shape != rec.output_um.shape or rec.input_v.ndim != 1:
            raise InputError(f"Recording {rec.source}: input and output must be 1-D arrays of one length")
        if not (np.all(np.isfinite(rec.input_v)) and np.all(np.isfinite(rec.output_um))):
            raise InputError(f"Recording {rec.source}: the data contain NaN or infinite values")
        records.append(rec)
    if not records:
        raise InputError("no recording to fit")
    ts0 = records[0].sample_time_s
    for rec in records[1:]:
        if abs(rec.sample_time_s - ts0) > 0.01 * ts0:
            raise InputError(f"Recording {rec.source} has sample time {rec.sample_time_s:g} s but {records[0].source} has "
                             f"{ts0:g} s; fit recordings of one sample time together")
    return records


def first_samples(records: list[StepRecord], n_max: int) -> list[StepRecord] | None:
    """The records cut to their first ``n_max`` samples in all, or None when they are no longer than that."""
    if sum(r.input_v.size for r in records) <= n_max:
        return None
    out, left = [], n_max
    for r in records:
        if left <= 0:
            break
        k = min(left, r.input_v.size)
        out.append(StepRecord(r.input_v[:k], r.output_um[:k], r.sample_time_s, r.source, r.start_time_s))
        left -= k
    return out
