"""The embedded dataset ``datasets/paper-cantilever/``: the recorded default plan of a simulated cantilever.

Made with :func:`piezo_ident.simulate.plant.paper_cantilever` (a device chosen to look like the paper's) by
the same code a user runs on the rig, then recorded:

1. the default experiment plan of ``piezo-ident excite`` (:func:`piezo_ident.identify.plan.write_experiment_plan`,
   gzip-compressed CSV), played on the device with seed ``PLAN_SEED``
   (:func:`piezo_ident.simulate.plan.simulate_plan`): ``plan.json`` and its eight recorded files;
2. the paper's own experiment (section II-B), kept for comparison: per axis a 0.1 Hz sine at 10 V and at 5 V
   (the other axis at 0 V) and one 10 V step of 0.2 s with a 20 ms baseline, seed ``DEFAULT_SEED``;

the true parameters beside them in ``truth.json`` and a ``README.md`` saying all this.  Regenerate every file
bit for bit with::

    python -m piezo_ident.simulate.dataset --out datasets/paper-cantilever
"""

from __future__ import annotations

import argparse
import io
import re
from pathlib import Path

import numpy as np

from piezo_ident.io.files import gzip_bytes, staged_directory, write_bytes_atomic, write_json_atomic, write_text_atomic
from piezo_ident.simulate.plant import AXES, Cantilever, paper_cantilever

#: seed of the paper's experiment (the sines and steps)
DEFAULT_SEED = 2011
#: seed the default plan is played with (``piezo-ident simulate-plan --seed``): another one than the paper
#: experiment's, so that the two never share a noise sample
PLAN_SEED = 2012
#: the plan's file format in the dataset (compressed: 6 MB instead of 29 MB)
PLAN_FORMAT = "csv.gz"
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
    write_bytes_atomic(path, gzip_bytes(raw))   # an interrupted run leaves no truncated recording


FORMATS = {"t": "%.4f", "u_y": "%.6f", "u_z": "%.6f", "y": "%.2f", "z": "%.2f"}


def recordings(plant: Cantilever, rng: np.random.Generator) -> dict[str, dict[str, np.ndarray]]:
    """The paper's experiment (section II-B) as ``{file stem: {column: samples}}``: sines and one step per axis."""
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
    for ax in AXES:
        out[f"step_{ax}_10V"] = paper_step(plant, ax, rng)
    return out


def paper_step(plant: Cantilever, axis: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The paper's step experiment on one input: 10 V at 20 ms, 0.2 s, the other input at 0 V (``{column: samples}``)."""
    ts = plant.sample_time_s
    n_step = int(round(STEP_DURATION_S / ts))
    t = np.arange(n_step) * ts
    u = {a: np.zeros(n_step) for a in AXES}
    u[axis] = np.where(t >= STEP_BASELINE_S - ts / 2, 10.0, 0.0)
    m = plant.simulate(u, rng)
    return {"t": t, "u_y": u["y"], "u_z": u["z"], "y": m["y"], "z": m["z"]}


def write_paper_experiment(out_dir: str | Path, plant: Cantilever | None = None, seed: int = DEFAULT_SEED) -> list[Path]:
    """Write the paper's experiment (:func:`recordings`) into ``out_dir`` as ``<stem>.csv.gz`` files."""
    out_dir = Path(out_dir)
    plant = paper_cantilever() if plant is None else plant
    written = []
    for stem, cols in recordings(plant, np.random.default_rng(seed)).items():
        path = out_dir / f"{stem}.csv.gz"
        _csv_gz(path, cols, FORMATS)
        written.append(path)
    return written


def record_default_plan(plan_dir: str | Path, device, seed: int = PLAN_SEED, fmt: str = PLAN_FORMAT, *,
                        compress: bool = True):
    """``piezo-ident excite`` (the default plan) into a new or empty ``plan_dir``, then ``simulate-plan`` on ``device``.

    ``compress``: the played ``.mat`` files compressed (:func:`piezo_ident.io.plan.write_outputs`).

    Returns
    -------
    (Plan, SimulatedPlan)
    """
    from piezo_ident.identify.plan import write_experiment_plan
    from piezo_ident.simulate.plan import simulate_plan

    # simulate-plan rewrites every file at once (compressed again when the format compresses): the first
    # write need not spend its CPU on zlib (a .mat plan: 0.7 s of the demo's excite step)
    plan, _ = write_experiment_plan(plan_dir, fmt=fmt, compress=False)
    return plan, simulate_plan(plan_dir, device, np.random.default_rng(seed), compress=compress)


def make_paper_dataset(out_dir: str | Path, seed: int = DEFAULT_SEED, plan_seed: int = PLAN_SEED) -> list[Path]:
    """Write the embedded dataset into ``out_dir`` (created if needed; files of these names are replaced).

    Parameters
    ----------
    out_dir : path-like
        Target folder.
    seed : int
        Seed of the ``numpy.random.Generator`` (PCG64) behind the paper experiment's sensor noise.
    plan_seed : int
        Seed of the plan's play (:func:`record_default_plan`).

    Returns
    -------
    list of Path
        The files written: the plan's (``plan.json`` and its recordings), the paper experiment's
        ``.csv.gz`` files, ``truth.json`` and ``README.md``.
    """
    out_dir = Path(out_dir)
    plant = paper_cantilever()
    truth = plant.to_model()
    truth["generator"] = {"function": "piezo_ident.simulate.dataset.make_paper_dataset", "seed": int(seed),
                          "plan_seed": int(plan_seed)}
    with staged_directory(out_dir) as staging:
        write_json_atomic(staging / "truth.json", truth)
        plan, _ = record_default_plan(staging / "plan", staging / "truth.json", plan_seed)
        for item in sorted((staging / "plan").iterdir()):
            item.rename(staging / item.name)
        (staging / "plan").rmdir()
        write_paper_experiment(staging, plant, seed)
        write_text_atomic(staging / "README.md", readme(plan, seed, plan_seed))
        names = sorted(p.name for p in staging.iterdir())
    return [out_dir / n for n in names]


def readme(plan, seed: int = DEFAULT_SEED, plan_seed: int = PLAN_SEED) -> str:
    """The dataset's README.md: what it is, how it was made, its files."""
    rows = "\n".join(f"| `{e.file}` | {e.duration_s:.1f} s, {e.n_samples} rows | {e.purpose} |" for e in plan.experiments)
    return f"""# `paper-cantilever`: a simulated 2-DOF piezocantilever, its recorded experiment plan

Simulated, not measured: `piezo_ident.simulate.plant.paper_cantilever()`, a 2-DOF piezocantilever chosen
to look like the paper's device (36-layer cantilever, dSPACE at 0.2 ms, Keyence sensors). `truth.json`
holds its true parameters as a piezo-ident model file, so every identification can be checked against them.

Two experiments on it:

1. **The recorded default plan** (what `piezo-ident demo` fits): `plan.json` and its {len(plan.experiments)} files,
   {plan.total_duration_s:.0f} s of rig time. Made exactly as a user makes one, with the device in place of the rig:

   ```
   piezo-ident excite -o plan --format {PLAN_FORMAT}
   piezo-ident simulate-plan plan --device datasets/paper-cantilever/truth.json --seed {plan_seed}
   ```

   (the files of `plan/` then moved here, beside `truth.json`). Fit them with
   `piezo-ident fit-all datasets/paper-cantilever -o model.json`.
2. **The paper's own experiment** (section II-B), kept for comparison: per axis a 0.1 Hz sine at 10 V and at
   5 V and one 10 V step (seed {seed}).

Regenerate every file bit for bit (numpy's PCG64 generator):

```
python -m piezo_ident.simulate.dataset --out datasets/paper-cantilever
```

## The device

| part | y axis | z axis |
|---|---|---|
| hysteresis (PI, eq. 2) | 7 operators, radii 0 … 7.3 V, ≈ 29.6 µm at 10 V | 8 operators, radii 0 … 8.2 V, ≈ 29.4 µm at 10 V |
| dynamics D(s) (eq. 8, renormalised to D(0) = 1) | zeros −7461, +3601 (non-minimum phase); poles −2328, −172 rad/s | zeros −4498.5 ± 3124.7j; poles −1992, −165 rad/s |
| coupling onto this axis (eq. 6) | from U_z: ≈ 1.3 µm at 10 V (4 %), own PI (4 operators), poles −1900, −160, zero −6000 | from U_y: ≈ 0.6 µm at 10 V (2 %), own PI (3 operators), poles −2100, −180 |
| sensor | 20 nm Gaussian noise, 10 nm quantisation | same |

Inputs are held by a zero-order hold at 0.2 ms (5 kHz) and limited to ±10 V; the
sensor sample at step k is read before the input of step k is applied.

## Files

The plan's files (CSV, gzip; columns `t` s, `u_y` V, `u_z` V as `excite` wrote them, `y` µm, `z` µm as
`simulate-plan` recorded them; the files were played in this order, each from rest at 0 V):

| file | length | purpose |
|---|---|---|
{rows}

The paper's experiment (CSV, gzip; columns `t` s, `u_y` V, `u_z` V, `y` µm, `z` µm):

| file | experiment |
|---|---|
| `sine_y_10V.csv.gz`, `sine_y_5V.csv.gz` | U_y = A sin(2π·0.1 Hz·t), U_z = 0; 2 periods (20 s, 100 000 rows). Column `z` is the coupling U_y → z. |
| `sine_z_10V.csv.gz`, `sine_z_5V.csv.gz` | the same on U_z; column `y` is the coupling U_z → y. |
| `step_y_10V.csv.gz`, `step_z_10V.csv.gz` | a 10 V step at t = 20 ms on one input, 0.2 s (1000 rows). |
| `truth.json` | the true plant (hysteresis, dynamics, coupling, sensor) as a model file. |
"""


def default_dataset_dir() -> Path | None:
    """``datasets/paper-cantilever`` of a source checkout, when there is one."""
    here = Path(__file__).resolve().parents[2] / "datasets" / "paper-cantilever"   # piezo_ident/simulate/ -> root
    return here if (here / "truth.json").exists() and (here / "plan.json").exists() else None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="datasets/paper-cantilever")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the paper's experiment")
    parser.add_argument("--plan-seed", type=int, default=PLAN_SEED, help="seed of the plan's play")
    args = parser.parse_args(argv)
    for p in make_paper_dataset(args.out, args.seed, args.plan_seed):
        print(p)


if __name__ == "__main__":
    main()
