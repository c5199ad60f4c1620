"""``piezo-ident simulate-plan``: play a plan on a simulated device (what the rig does), for demos and tests."""

from __future__ import annotations

import click

from .common import PiezoCommand, emit, json_option, writable_folder


@click.command("simulate-plan", cls=PiezoCommand)
@click.argument("plan_dir", metavar="PLAN_DIR", type=click.Path(), callback=writable_folder)
@click.option("--device", "device_path", required=True, type=click.Path(dir_okay=False), metavar="MODEL.json",
              help="The simulated device: a model file with every axis of the plan (e.g. a dataset's truth.json).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Seed of the sensor noise (0 or more).")
@json_option
def simulate_plan(plan_dir, device_path, seed, as_json) -> None:
    """Play every file of PLAN_DIR on a simulated device and write its outputs into the files.

    The device (hysteresis, dynamics, coupling paths, sensor noise and
    quantisation of the model file) rests at the plan's operating voltages
    and plays the files in the plan's order; the measured outputs (µm) are
    written into each file as one column per axis (y and z for the paper's
    device), other columns kept.
    """
    import numpy as np

    from piezo_ident.simulate.plan import simulate_plan as play

    result = play(plan_dir, device_path, np.random.default_rng(seed))
    summary = dict(result.to_dict(), device=str(device_path), seed=seed)
    emit(summary, as_json, f"played {len(result.files)} files ({result.total_duration_s:.0f} s of rig time) on "
                           f"{device_path}; wrote {', '.join(result.device.axes)} into each file of {plan_dir}")
