"""The embedded dataset ``datasets/paper-cantilever/``: recordings like the paper's experiments.

Made with :func:`piezo_ident.simulate.plant.paper_cantilever` (section II-B of the paper):
per axis a 0.1 Hz sine at 10 V and at 5 V (the other axis at 0 V) and a 10 V
step of 0.2 s with a 20 ms baseline; the true parameters beside them in
``truth.json``.  Regenerate bit-for-bit with::

    python -m piezo_ident.simulate.dataset --out datasets/paper-cantilever --seed 2011
"""

from __future__ import annotations

import argparse
import gzip
import io
import re
from pathlib import Path

import numpy as np

from piezo_ident.io.files import write_bytes_atomic, write_json_atomic
from piezo_ident.simulate.plant import AXES, Cantilever, paper_cantilever

DEFAULT_SEED = 2011
SINE_FREQ_HZ = 0.1
SINE_PERIODS = 2
STEP_DURATION_S = 0.2
STEP_BASELINE_S = 0.02


def _csv_gz(path: Path, columns: dict[str, np.ndarray], fmts: dict[str, str]) -> None:
    buf = io.StringIO()
    names = list(columns)
    buf.write(",".join(names) + "\n")
    data = np.column_stack([columns[c] for c in names])
    np.savetxt(buf, data, delimiter=",", fmt=[fmts[c] for c in names])
    raw = re.sub(r"-(0\.0+)(?=,|\n)", r"\1", buf.getvalue()).encode("ascii")
    packed = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=packed, mtime=0, compresslevel=9) as gz:
        gz.write(raw)
    write_bytes_atomic(path, packed.getvalue())   # an interrupted run leaves no truncated recording


FORMATS = {"t": "%.4f", "u_y": "%.6f", "u_z": "%.6f", "y": "%.2f", "z": "%.2f"}


def recordings(plant: Cantilever, rng: np.random.Generator) -> dict[str, dict[str, np.ndarray]]:
    """The experiments of the dataset as ``{file stem: {column: samples}}``."""
    ts = plant.sample_time_s
    out = {}
    n_sine = int(round(SINE_PERIODS / SINE_FREQ_HZ / ts))
    t = np.arange(n_sine) * ts
    for ax in AXES:
        for amp in (10.0, 5.0):
            u = {a: np.zeros(n_sine) for a in AXES}
            u[ax] = amp * np.sin(2 * np.pi * SINE_FREQ_HZ * t)
            m = plant.simulate(u, rng)
            out[f"sine_{ax}_{amp:g}V"] = {"t": t, "u_y": u["y"], "u_z": u["z"], "y": m["y"], "z": m["z"]}
    n_step = int(round(STEP_DURATION_S / ts))
    t = np.arange(n_step) * ts
    for ax in AXES:
        u = {a: np.zeros(n_step) for a in AXES}
        u[ax] = np.where(t >= STEP_BASELINE_S - ts / 2, 10.0, 0.0)
        m = plant.simulate(u, rng)
        out[f"step_{ax}_10V"] = {"t": t, "u_y": u["y"], "u_z": u["z"], "y": m["y"], "z": m["z"]}
    return out


def make_paper_dataset(out_dir: str | Path, seed: int = DEFAULT_SEED) -> list[Path]:
    """Write the embedded dataset into ``out_dir`` (created if needed).

    Parameters
    ----------
    out_dir : path-like
        Target folder.
    seed : int
        Seed of the ``numpy.random.Generator`` (PCG64) behind all sensor noise.

    Returns
    -------
    list of Path
        The files written: one ``.csv.gz`` per experiment and ``truth.json``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    plant = paper_cantilever()
    rng = np.random.default_rng(seed)
    written = []
    for stem, cols in recordings(plant, rng).items():
        path = out_dir / f"{stem}.csv.gz"
        _csv_gz(path, cols, FORMATS)
        written.append(path)
    truth = plant.to_model()
    truth["generator"] = {"function": "piezo_ident.simulate.dataset.make_paper_dataset", "seed": int(seed)}
    write_json_atomic(out_dir / "truth.json", truth)
    written.append(out_dir / "truth.json")
    return written


def default_dataset_dir() -> Path | None:
    """``datasets/paper-cantilever`` of a source checkout, when there is one."""
    here = Path(__file__).resolve().parents[2] / "datasets" / "paper-cantilever"   # piezo_ident/simulate/ -> root
    return here if (here / "truth.json").exists() else None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="datasets/paper-cantilever")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = parser.parse_args(argv)
    for p in make_paper_dataset(args.out, args.seed):
        print(p)


if __name__ == "__main__":
    main()
