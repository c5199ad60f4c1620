"""`piezo-ident frf`: a measured frequency response (and coherence) from broadband records, as an FRF file."""

from __future__ import annotations

import click

from .common import PiezoCommand, AXIS, emit, json_option, recording_options, writable_file


@click.command("frf", cls=PiezoCommand)
@click.argument("data", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--axis", type=AXIS, required=True, help="Output axis whose column is the response.")
@click.option("-o", "--output", "out_path", required=True, type=click.Path(dir_okay=False), callback=writable_file, metavar="FRF.csv",
              help="The frequency-response file to write (columns f, re, im, coherence).")
@click.option("--from-axis", type=AXIS, default=None, help="Input axis of a cross path (default: --axis).")
@click.option("--period", "period_samples", type=int, default=None, metavar="N",
              help="Period of a periodic input in samples [default: found from the input; none: H1 with Welch].")
@recording_options
@json_option
def frf(data, axis, out_path, from_axis, period_samples, time_col, input_col, output_col, output_unit,
        sensor_gain_um_per_v, sample_time_s, trust_units, as_json) -> None:
    """Estimate the frequency response of broadband DATA into --axis and write it to FRF.csv.

    A periodic input (a multisine repeated over whole periods) is averaged
    over its periods (the first dropped) and over the files, one line per
    excited bin; any other input (chirp, PRBS, noise) gives the H1 estimate
    with Welch's method.  The coherence is written beside it.  The response
    is that of the sampled rig: fit it with fit-dynamics FRF.csv --axis A
    --sample-time T.
    """
    import numpy as np

    from piezo_ident.identify.frf_estimate import frf_from_files

    est = frf_from_files(list(data), axis, out_path, from_axis=from_axis, period_samples=period_samples,
                         time_col=time_col, input_col=input_col, output_col=output_col, output_unit=output_unit,
                         sample_time_s=sample_time_s, sensor_gain_um_per_v=sensor_gain_um_per_v,
                         trust_units=trust_units)
    summary = {"output": str(out_path), "method": est.method, "points": int(est.frequency_hz.size),
               "averages": int(est.averages), "band_hz": [float(est.frequency_hz[0]), float(est.frequency_hz[-1])],
               "sample_time": est.sample_time_s, "median_coherence": float(np.median(est.coherence))}
    emit(summary, as_json, f"{est.method} estimate: {est.frequency_hz.size} points, "
                           f"{est.frequency_hz[0]:.4g}-{est.frequency_hz[-1]:.4g} Hz, {est.averages} averages, "
                           f"median coherence {summary['median_coherence']:.3f}\n  wrote {out_path}; fit it with "
                           f"fit-dynamics {out_path} --axis {axis} --sample-time {est.sample_time_s:g}")
