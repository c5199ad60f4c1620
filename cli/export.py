"""``piezo-ident export``: CONTROLLER.json as C99, a MATLAB script, or normalised JSON (issue #7)."""

from __future__ import annotations

import click

from .common import PiezoCommand, emit, json_option


@click.command("export", cls=PiezoCommand)
@click.argument("controller_path", metavar="CONTROLLER.json", type=click.Path(dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(["json", "c", "matlab"]), required=True,
              help="c: piezo_controller.h/.c (PATH is a directory); matlab: a .m script; json: the file normalised.")
@click.option("-o", "--output", "out_path", required=True, metavar="PATH", type=click.Path(),
              help="Output directory (c, created if missing) or file (json, matlab; an existing directory gets the default name).")
@click.option("--float", "use_float", is_flag=True,
              help="C code in single precision (float arithmetic and arguments), for single-precision FPUs.")
@json_option
def export(controller_path: str, fmt: str, out_path: str, use_float: bool, as_json: bool) -> None:
    """Export CONTROLLER.json as C99, MATLAB or normalised JSON.

    \b
    The C files implement the six-line loop of docs/realtime-loop.md for both axes:
      piezo_controller_reset(&s);  then once per sample
      piezo_controller_step(&s, r_y, r_z, m_y, m_z, &u_y, &u_z);
    no malloc, no recursion, only <stddef.h>. Nothing is written when anything fails.
    """
    from pathlib import Path

    from piezo_ident.control.controller import load_controller
    from piezo_ident.export import export_controller
    from piezo_ident.io.files import check_output_file, check_output_folder

    if use_float and fmt != "c":
        raise click.UsageError("--float applies to --format c only")
    # where it goes depends on the format (a folder for C, a file or a folder for the others): checked first
    if fmt == "c" or Path(out_path).is_dir():
        check_output_folder(out_path, "into --output")
    else:
        check_output_file(out_path, "--output")
    controller = load_controller(controller_path)
    result = export_controller(controller, fmt, out_path, float_type="float" if use_float else "double",
                               source=controller_path)
    files = ", ".join(str(f) for f in result.files)
    emit(result.to_dict(), as_json, f"wrote {files} ({fmt}{', float' if use_float else ''}; "
                                    f"controller sha256 {result.controller_sha256[:16]}...)")
