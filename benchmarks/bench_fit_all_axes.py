"""fit-all on a device of two axes (the embedded one) and of three (a simulated XYZ stage): seconds per path.

Each device gets the same plan per axis (``excite --axes ..., --duration 0.25``) played with seed 0; fit-all
runs with its default workers (two processes on a machine with two cores).  Wall-clock and CPU time (this
process and its children) per fitted path, and the 3-axis / 2-axis ratio of both.  Run the devices
alternately ``--repeat`` times: the machine's load changes between runs.

    python benchmarks/bench_fit_all_axes.py [--repeat 2] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def _devices():
    from _axes_plan_devices import stage

    from piezo_ident.simulate.plant import paper_cantilever

    return {"2 axes (paper)": paper_cantilever(), "3 axes (stage)": stage()}


def _one(device, duration: float) -> dict:
    from piezo_ident.identify.fit_all import fit_plan
    from piezo_ident.identify.plan import write_experiment_plan
    from piezo_ident.simulate.plan import simulate_plan

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "plan"
        write_experiment_plan(d, axes=device.axes, duration=duration)
        simulate_plan(d, device, np.random.default_rng(0))
        c0, w0 = os.times(), time.perf_counter()
        fit = fit_plan(d, Path(tmp) / "model.json")
        wall, c1 = time.perf_counter() - w0, os.times()
    cpu = (c1.user + c1.system + c1.children_user + c1.children_system
           - c0.user - c0.system - c0.children_user - c0.children_system)
    n = len(fit.paths)
    return {"paths": n, "complete": fit.complete, "wall_s": wall, "cpu_s": cpu, "wall_per_path_s": wall / n,
            "cpu_per_path_s": cpu / n, "load": os.getloadavg()[0]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--duration", type=float, default=0.25)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    devices = _devices()
    runs = {k: [] for k in devices}
    for _ in range(args.repeat):
        for name, dev in devices.items():
            runs[name].append(_one(dev, args.duration))
            if not args.json:
                print(name, json.dumps(runs[name][-1]), flush=True)
    med = {k: {m: float(np.median([r[m] for r in v])) for m in ("wall_per_path_s", "cpu_per_path_s")}
           for k, v in runs.items()}
    two, three = med["2 axes (paper)"], med["3 axes (stage)"]
    out = {"runs": runs, "median": med, "ratio_wall_per_path": three["wall_per_path_s"] / two["wall_per_path_s"],
           "ratio_cpu_per_path": three["cpu_per_path_s"] / two["cpu_per_path_s"]}
    print(json.dumps(out) if args.json else
          f"3 axes / 2 axes per path: wall {out['ratio_wall_per_path']:.2f}, CPU {out['ratio_cpu_per_path']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
