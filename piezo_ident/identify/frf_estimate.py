"""Non-parametric frequency responses from broadband records: what ``piezo-ident frf`` writes.

Two estimators, chosen by the input:

* **periodic input** (a multisine repeated over whole periods, the period found as the shortest lag at
  which the input repeats to 1e-6 of its RMS, or given): the first period is dropped (the transient), the
  spectra of the remaining periods are averaged per excited line, ``H = mean(Y) / mean(U)``; the coherence
  is that of the periods, ``|sum Y U*|^2 / (sum |U|^2 sum |Y|^2)``.  No leakage: a line sits on a bin.
* **any other input**: H1 with Welch's method (Hann window, 50 % overlap, segments of about an eighth of the
  record), ``H = Puy / Puu``, coherence ``|Puy|^2 / (Puu Pyy)``, on the bins within 60 dB of the strongest
  input bin.

Several records (realisations of the same experiment) are averaged: their period spectra (periodic) or their
Welch spectra (H1) pooled.  The response is the sampled one (ZOH input, sensor read before the input):
fit it with ``fit-dynamics FRF.csv --sample-time T``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import InputError

#: input bins within this fraction of the strongest bin's power are excited (60 dB)
LINE_THRESHOLD = 1e-6
#: an input repeats with period P when u[k + P] matches u[k] to this fraction of its RMS
PERIOD_RTOL = 1e-6


@dataclass(frozen=True)
class FrfEstimate:
    """A measured frequency response and its coherence.

    Attributes
    ----------
    frequency_hz : ndarray, shape (M,)
    response : ndarray of complex, shape (M,)
        Output unit per V (µm/V).
    coherence : ndarray, shape (M,)
    averages : int
        Periods (periodic) or Welch segments averaged, over all records.
    method : str
        ``"periodic"`` or ``"h1-welch"``.
    sample_time_s : float
    """

    frequency_hz: np.ndarray
    response: np.ndarray
    coherence: np.ndarray
    averages: int
    method: str
    sample_time_s: float


def input_period(u: np.ndarray) -> int | None:
    """The shortest period (samples) over which ``u`` repeats at least twice, or None."""
    u = np.asarray(u, dtype=float)
    n = u.size
    rms = float(np.sqrt(np.mean((u - np.mean(u)) ** 2)))
    if rms == 0 or n < 8:
        return None
    size = 1 << int(np.ceil(np.log2(2 * n)))
    fu = np.fft.rfft(u - np.mean(u), size)
    acf = np.fft.irfft(fu * np.conj(fu), size)[: n // 2 + 1]
    for p in np.argsort(-acf[2:])[:20] + 2:
        p = int(p)
        if 2 * p <= n and np.max(np.abs(u[p:] - u[:-p])) <= PERIOD_RTOL * rms * 10 + 1e-12 * rms:
            # the smallest divisor-period that also repeats
            for q in range(2, p // 2 + 1):
                if p % q == 0:
                    r = p // q
                    if np.max(np.abs(u[r:] - u[:-r])) <= PERIOD_RTOL * rms * 10 + 1e-12 * rms:
                        return r
            return p
    return None


def estimate_frf(records, sample_time_s: float, period_samples: int | None = None) -> FrfEstimate:
    """The frequency response of ``records`` (module docstring).

    Parameters
    ----------
    records : sequence of (ndarray, ndarray)
        ``(input_v, output_um)`` of each realisation, same sample time.
    sample_time_s : float
    period_samples : int, optional
        The input's period; found from the first record when not given (None: not periodic).

    Returns
    -------
    FrfEstimate

    Raises
    ------
    InputError
        An empty or constant input, a period that does not fit the record twice, too few excited lines.
    """
    recs = [(np.asarray(u, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()) for u, y in records]
    if not recs:
        raise InputError("give at least one broadband recording to estimate a frequency response from")
    for u, y in recs:
        if u.size != y.size:
            raise InputError(f"the input has {u.size} samples but the output {y.size}")
        if np.ptp(u) == 0:
            raise InputError("the input is constant: it excites nothing")
    period = period_samples if period_samples is not None else input_period(recs[0][0])
    if period is not None:
        return _periodic(recs, sample_time_s, int(period))
    return _welch(recs, sample_time_s)


def _periodic(recs, ts: float, p: int) -> FrfEstimate:
    su = sy = None
    uu = yy = uy = None
    count = 0
    for u, y in recs:
        m = u.size // p
        if m < 2:
            raise InputError(f"a period of {p} samples does not fit twice into a record of {u.size} samples")
        first = 1 if m >= 3 else 0                    # the first period holds the transient
        for k in range(first, m):
            fu = np.fft.rfft(u[k * p:(k + 1) * p])
            fy = np.fft.rfft(y[k * p:(k + 1) * p])
            if su is None:
                su, sy = np.zeros_like(fu), np.zeros_like(fy)
                uu, yy, uy = np.zeros(fu.size), np.zeros(fu.size), np.zeros(fu.size, dtype=complex)
            su += fu
            sy += fy
            uu += np.abs(fu) ** 2
            yy += np.abs(fy) ** 2
            uy += fy * np.conj(fu)
            count += 1
    f = np.fft.rfftfreq(p, ts)
    power = np.abs(su) ** 2
    keep = (f > 0) & (power > LINE_THRESHOLD * power.max()) & (yy > 0)
    if np.count_nonzero(keep) < 3:
        raise InputError(f"the periodic input excites {np.count_nonzero(keep)} frequency lines: at least 3 are needed")
    h = sy[keep] / su[keep]
    coh = np.clip(np.abs(uy[keep]) ** 2 / (uu[keep] * yy[keep]), 0.0, 1.0) if count > 1 else np.ones(h.size)
    return FrfEstimate(f[keep], h, np.sqrt(coh), count, "periodic", float(ts))


def _welch(recs, ts: float) -> FrfEstimate:
    from scipy.signal import csd, welch

    n = min(u.size for u, _ in recs)
    seg = int(min(2 ** np.round(np.log2(max(n / 8, 64))), n))
    puu = pyy = puy = None
    for u, y in recs:
        uc, yc = u - np.mean(u), y - np.mean(y)
        f, a = welch(uc, fs=1.0 / ts, nperseg=seg)
        _, b = welch(yc, fs=1.0 / ts, nperseg=seg)
        _, c = csd(uc, yc, fs=1.0 / ts, nperseg=seg)
        puu, pyy, puy = (a, b, c) if puu is None else (puu + a, pyy + b, puy + c)
    keep = (f > 0) & (puu > LINE_THRESHOLD * puu.max()) & (pyy > 0)
    if np.count_nonzero(keep) < 3:
        raise InputError(f"the input excites {np.count_nonzero(keep)} frequency lines: at least 3 are needed")
    h = puy[keep] / puu[keep]
    coh = np.clip(np.abs(puy[keep]) ** 2 / (puu[keep] * pyy[keep]), 0.0, 1.0)
    segments = sum(max((u.size - seg) // (seg // 2) + 1, 1) for u, _ in recs)
    return FrfEstimate(f[keep], h, np.sqrt(coh), int(segments), "h1-welch", float(ts))


def write_frf_csv(est: FrfEstimate, path) -> None:
    """Write ``f``, ``re``, ``im``, ``coherence`` (the FRF file format ``fit-dynamics`` reads), atomically."""
    import pandas as pd

    from piezo_ident.io.files import atomic_path

    table = pd.DataFrame({"f": est.frequency_hz, "re": est.response.real, "im": est.response.imag,
                          "coherence": est.coherence})
    with atomic_path(path) as tmp:
        table.to_csv(tmp, index=False, float_format="%.17g")


def frf_from_files(paths, axis: str, out_path, *, from_axis=None, period_samples=None, **load) -> FrfEstimate:
    """Read the recordings, estimate their response into ``axis`` and write it to ``out_path`` (``piezo-ident frf``).

    ``load`` are the recording options of :func:`piezo_ident.io.recording.load_axis_data`.
    """
    from piezo_ident.io.recording import load_axis_data

    if period_samples is not None and period_samples < 2:
        raise InputError(f"the period must be at least 2 samples, not {period_samples}")
    data = [load_axis_data(p, axis, from_axis=from_axis, **load) for p in paths]
    ts = {round(d.sample_time_s, 15) for d in data}
    if len(ts) > 1:
        raise InputError(f"the recordings have different sample times ({', '.join(f'{t:g}' for t in sorted(ts))} s)")
    est = estimate_frf([(d.input_v, d.output_um) for d in data], data[0].sample_time_s, period_samples)
    write_frf_csv(est, out_path)
    return est
