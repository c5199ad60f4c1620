"""The second embedded dataset ``datasets/resonant-stage/``: a made-up 2-axis flexure stage with resonances.

The device (:func:`resonant_stage`) is a nanopositioning stage, not the paper's cantilever: on each axis a
lightly damped mode of the flexure (y: 780 Hz, zeta 0.03; z: 1350 Hz, zeta 0.02), on y also the first-order
lag of the amplifier into the stack's capacitance (180 Hz), an input delay of 2.4 samples at 10 kHz on both
(0.24 ms: a sample of computation and the sensor's digital filter), a Prandtl-Ishlinskii hysteresis of about
13 / 12 µm over 0..10 V, a small coupling carrying the other axis's mode, 2 nm capacitive-sensor noise.

Recorded like a user would on the rig, per driven axis ``a`` (the other input at 0 V, both outputs in each
time recording):

* ``broadband_<a>.csv.gz``: a PRBS (maximum-length sequence, 13 bits, one bit per sample) of ±0.5 V, 1 s;
* ``frf_<a>.csv``: the stepped-sine frequency response a signal analyser gives (:func:`stepped_sine`):
  ±0.5 V sines at 120 log-spaced frequencies from 10 Hz to 4 kHz, each settled, then measured over 8
  blocks of whole periods; ``re``/``im`` are the mean of the blocks' ratios, ``coherence`` their
  repeatability (:math:`|\\bar Y|^2 / \\overline{|Y|^2}`);
* ``sine_<a>_10V.csv.gz``, ``sine_<a>_5V.csv.gz``: two periods of a 1 Hz sine of 10 V and 5 V (the
  hysteresis fit and its held-out check);
* ``truth.json``: the device as a MODEL.json.

Both small-signal experiments stay within ±0.5 V of rest, below every PI operator's radius but the first
(0.7 V and 0.6 V): there the hysteresis is the gain of its first operator, and the broadband and
frequency-response fits see ``w_0 D(s) exp(-s delay)``.  Regenerate bit for bit with::

    python -m piezo_ident.simulate.stage_dataset --out datasets/resonant-stage --seed 2718
"""

from __future__ import annotations

import argparse
import io
import math
from pathlib import Path

import numpy as np

from piezo_ident.io.files import staged_directory, write_json_atomic, write_text_atomic
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.dataset import _csv_gz
from piezo_ident.simulate.plant import AXES, Cantilever, PlantPath

DEFAULT_SEED = 2718
NAME = "resonant-stage"
SAMPLE_TIME_S = 1e-4
DELAY_SAMPLES = 2.4
#: (frequency Hz, damping) of each axis's mode; the real pole of axis y (Hz)
MODES = {"y": (780.0, 0.03), "z": (1350.0, 0.02)}
AMPLIFIER_POLE_HZ = {"y": 180.0}
NOISE_UM = 0.002
QUANTUM_UM = 0.0005
#: the small-signal experiments' amplitude, V
SMALL_SIGNAL_V = 0.5
PRBS_BITS = 13
BROADBAND_S = 1.0
SINE_HZ = 1.0
SINE_PERIODS = 2
SINE_AMPLITUDES_V = (10.0, 5.0)
#: the stepped sine: frequencies, blocks, and the analyser's settle / block rules
FRF_BAND_HZ = (10.0, 4000.0)
FRF_POINTS = 120
FRF_BLOCKS = 8
FRF_BLOCK_MIN_S = 0.0125
FRF_BLOCK_MIN_PERIODS = 2
FRF_SETTLE_MIN_S = 0.05
FRF_SETTLE_PERIODS = 10

FORMATS = {"t": "%.4f", "u_y": "%.6f", "u_z": "%.6f", "y": "%.4f", "z": "%.4f"}


def mode_poles(frequency_hz: float, damping: float) -> list[complex]:
    """The pole pair of a mode of natural frequency ``frequency_hz`` (Hz) and damping ratio ``damping``."""
    w = 2 * math.pi * frequency_hz
    p = complex(-damping * w, w * math.sqrt(1.0 - damping * damping))
    return [p, p.conjugate()]


def stage_dynamics(axis: str) -> Dynamics:
    """D(s) of an axis's direct path, with its input delay (D(0) = 1)."""
    poles = mode_poles(*MODES[axis])
    if axis in AMPLIFIER_POLE_HZ:
        poles.append(-2 * math.pi * AMPLIFIER_POLE_HZ[axis])
    return Dynamics([], poles, delay_s=DELAY_SAMPLES * SAMPLE_TIME_S)


def resonant_stage() -> Cantilever:
    """The made-up 2-axis flexure stage of this dataset (module docstring), as the project's plant."""
    hy = PIModel(radii=[0.0, 0.7, 1.6, 2.8, 4.2, 5.8], weights=[1.05, 0.12, 0.08, 0.06, 0.04, 0.03])
    hz = PIModel(radii=[0.0, 0.6, 1.5, 2.6, 4.0, 5.6, 7.2], weights=[0.95, 0.10, 0.07, 0.05, 0.04, 0.03, 0.02])
    delay = DELAY_SAMPLES * SAMPLE_TIME_S
    # the cross paths: a linear 0.6 % / 0.5 % of the range, through the output axis's mode (the same flexure)
    cz_y = PlantPath(PIModel([0.0], [0.008]), Dynamics([], mode_poles(*MODES["y"]), delay_s=delay))
    cy_z = PlantPath(PIModel([0.0], [0.006]), Dynamics([], mode_poles(*MODES["z"]), delay_s=delay))
    return Cantilever(paths={("y", "y"): PlantPath(hy, stage_dynamics("y")),
                             ("z", "z"): PlantPath(hz, stage_dynamics("z")),
                             ("z", "y"): cz_y, ("y", "z"): cy_z},
                      sample_time_s=SAMPLE_TIME_S, noise_std_um={ax: NOISE_UM for ax in AXES},
                      quantum_um=QUANTUM_UM, voltage_limits_v=(-10.0, 10.0))


def prbs(n: int, amplitude_v: float, bits: int = PRBS_BITS) -> np.ndarray:
    """``n`` samples of the maximum-length sequence of ``bits`` bits (repeated), as ±``amplitude_v``."""
    from scipy.signal import max_len_seq

    seq = max_len_seq(bits)[0].astype(float)
    return amplitude_v * (2.0 * np.resize(seq, n) - 1.0)


def _record(plant: Cantilever, axis: str, u: np.ndarray, rng: np.random.Generator) -> dict:
    inputs = {ax: (u if ax == axis else np.zeros(u.size)) for ax in AXES}
    m = plant.simulate(inputs, rng)
    return {"t": np.arange(u.size) * plant.sample_time_s, "u_y": inputs["y"], "u_z": inputs["z"],
            "y": m["y"], "z": m["z"]}


def stepped_sine(plant: Cantilever, axis: str, rng: np.random.Generator) -> dict:
    """The frequency response of ``axis`` measured as a stepped-sine analyser does, on the sampled plant.

    At each frequency the plant starts at rest and is driven by ``SMALL_SIGNAL_V sin(2 pi f t)``; after
    ``max(FRF_SETTLE_PERIODS periods, FRF_SETTLE_MIN_S)`` the output is split into ``FRF_BLOCKS`` blocks of
    a whole number of periods (at least ``FRF_BLOCK_MIN_PERIODS`` and ``FRF_BLOCK_MIN_S``; the frequency is
    moved onto the block's DFT line).  Each block's ratio of output to input Fourier coefficients is one
    measurement of the response; ``re``/``im`` are their mean and the coherence ``|mean Y|^2 / mean |Y|^2``
    (the ordinary coherence of a repeated input).

    Returns
    -------
    dict
        ``{'f': Hz, 're', 'im': µm/V, 'coherence'}``, frequencies strictly increasing.
    """
    ts = plant.sample_time_s
    rows: dict[int, tuple] = {}
    for f_wanted in np.geomspace(*FRF_BAND_HZ, FRF_POINTS):
        periods = max(FRF_BLOCK_MIN_PERIODS, math.ceil(FRF_BLOCK_MIN_S * f_wanted))
        block = int(round(periods / (f_wanted * ts)))
        f = periods / (block * ts)
        key = int(round(f * 1e6))
        if key in rows:
            continue
        settle = int(math.ceil(max(FRF_SETTLE_PERIODS / f, FRF_SETTLE_MIN_S) / ts))
        k = np.arange(settle + FRF_BLOCKS * block)
        u = SMALL_SIGNAL_V * np.sin(2 * math.pi * f * k * ts)
        y = plant.simulate({ax: (u if ax == axis else np.zeros(k.size)) for ax in AXES}, rng)[axis]
        e = np.exp(-2j * math.pi * f * ts * np.arange(block))
        ub = u[settle:].reshape(FRF_BLOCKS, block) @ e
        yb = y[settle:].reshape(FRF_BLOCKS, block) @ e
        h = yb / ub
        coherence = float(np.abs(np.mean(yb)) ** 2 / np.mean(np.abs(yb) ** 2))
        rows[key] = (f, complex(np.mean(h)), coherence)
    out = sorted(rows.values())
    return {"f": np.array([r[0] for r in out]), "re": np.array([r[1].real for r in out]),
            "im": np.array([r[1].imag for r in out]), "coherence": np.array([r[2] for r in out])}


def recordings(plant: Cantilever, rng: np.random.Generator) -> dict[str, dict[str, np.ndarray]]:
    """Every file of the dataset but the truth, as ``{file name: {column: values}}``, in the order recorded."""
    ts = plant.sample_time_s
    out = {}
    n_bb = int(round(BROADBAND_S / ts))
    n_sine = int(round(SINE_PERIODS / SINE_HZ / ts))
    t = np.arange(n_sine) * ts
    for ax in AXES:
        out[f"broadband_{ax}.csv.gz"] = _record(plant, ax, prbs(n_bb, SMALL_SIGNAL_V), rng)
        out[f"frf_{ax}.csv"] = stepped_sine(plant, ax, rng)
        for amp in SINE_AMPLITUDES_V:
            out[f"sine_{ax}_{amp:g}V.csv.gz"] = _record(plant, ax, amp * np.sin(2 * math.pi * SINE_HZ * t), rng)
    return out


def _frf_csv(cols: dict) -> str:
    buf = io.StringIO()
    buf.write("f,re,im,coherence\n")
    np.savetxt(buf, np.column_stack([cols[c] for c in ("f", "re", "im", "coherence")]), delimiter=",",
               fmt=["%.6f", "%.9e", "%.9e", "%.6f"])
    return buf.getvalue()


def make_stage_dataset(out_dir: str | Path, seed: int = DEFAULT_SEED) -> list[Path]:
    """Write the recordings and ``truth.json`` of the resonant stage into ``out_dir`` (created if needed).

    Parameters
    ----------
    out_dir : path-like
        Target folder; its other files (the README) are left alone.
    seed : int
        Seed of the ``numpy.random.Generator`` (PCG64) behind all sensor noise.

    Returns
    -------
    list of Path
        The files written.
    """
    out_dir = Path(out_dir)
    plant = resonant_stage()
    rng = np.random.default_rng(seed)
    written = []
    with staged_directory(out_dir) as staging:   # every file or none; the folder's other files are kept
        for name, cols in recordings(plant, rng).items():
            if name.endswith(".csv.gz"):
                _csv_gz(staging / name, cols, FORMATS)
            else:
                write_text_atomic(staging / name, _frf_csv(cols))
            written.append(name)
        truth = plant.to_model()
        truth["generator"] = {"function": "piezo_ident.simulate.stage_dataset.make_stage_dataset",
                              "seed": int(seed)}
        write_json_atomic(staging / "truth.json", truth)
        written.append("truth.json")
    return [out_dir / name for name in written]


def main_mode(estimate) -> dict | None:
    """The least damped complex pole pair of a fit (an entry of ``DynamicsEstimate.modes``), None when none."""
    return min(estimate.modes, key=lambda m: m["damping"]) if estimate.modes else None


def identification_errors(dynamics_fits: dict) -> dict:
    """Fits of this dataset against its device: mode frequency and damping (relative error), delay (samples).

    Parameters
    ----------
    dynamics_fits : dict
        ``{(kind, axis): AxisDynamicsFit}`` of broadband or frequency-response fits (with an ``estimate``).

    Returns
    -------
    dict
        ``{axis: {kind: {...}}}``: ``frequency_hz``, ``frequency_error`` (relative), ``damping``,
        ``damping_error`` (relative), ``delay_samples``, ``delay_error_samples``, each error also in the fit's
        own standard deviations (``*_sigmas``), and the fit's ``orders``.
    """
    out = {}
    for (kind, ax), fit in dynamics_fits.items():
        est, (f0, z0) = fit.estimate, MODES[ax]
        m = main_mode(est)
        if m is None:
            out.setdefault(ax, {})[kind] = {"orders": dict(est.orders), "mode": None}
            continue
        delay = est.delay_s / SAMPLE_TIME_S
        out.setdefault(ax, {})[kind] = {
            "frequency_hz": m["frequency_hz"], "frequency_error": m["frequency_hz"] / f0 - 1.0,
            "frequency_sigmas": (m["frequency_hz"] - f0) / m["frequency_std_hz"],
            "damping": m["damping"], "damping_error": m["damping"] / z0 - 1.0,
            "damping_sigmas": (m["damping"] - z0) / m["damping_std"],
            "delay_samples": delay, "delay_error_samples": delay - DELAY_SAMPLES,
            "delay_sigmas": (est.delay_s - DELAY_SAMPLES * SAMPLE_TIME_S) / est.delay_std_s,
            "orders": dict(est.orders)}
    return out


def default_stage_dir() -> Path | None:
    """``datasets/resonant-stage`` of a source checkout, when there is one."""
    here = Path(__file__).resolve().parents[2] / "datasets" / NAME   # piezo_ident/simulate/ -> root
    return here if (here / "truth.json").exists() else None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=f"datasets/{NAME}")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = parser.parse_args(argv)
    for p in make_stage_dataset(args.out, args.seed):
        print(p)


if __name__ == "__main__":
    main()
