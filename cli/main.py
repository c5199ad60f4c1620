"""``piezo-ident``: the console script.

Each command lives in its own module of this package, imports only click at
module level, and calls one function of :mod:`piezo_ident`.
"""

from __future__ import annotations

import os

# The fits and designs call LAPACK on tiny matrices thousands of times; a threaded BLAS makes each
# call 10-100x slower on a busy 2-core machine.  Set before numpy is first imported; a user's own
# setting wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import click  # noqa: E402

from piezo_ident import __version__  # noqa: E402

from .common import BROKEN_PIPE_EXIT, PiezoGroup  # noqa: E402

#: every command: its module in this package (imported when the command runs or its own help is asked for,
#: not for the group's --help), its function there, and the line the group's --help lists it with
COMMANDS = {
    "demo": ("demo", "demo", "Run the whole workflow on the embedded simulated device."),
    "excite": ("excite", "excite", "Write the experiments to play on the rig (a plan)."),
    "export": ("export", "export", "Export CONTROLLER.json as C99, MATLAB or normalised JSON."),
    "fit-all": ("fit_all", "fit_all", "Fit every path from the recordings of a plan."),
    "fit-dynamics": ("fit_dynamics", "fit_dynamics", "Fit K, D(s) and a delay: steps, records or an FRF."),
    "fit-hysteresis": ("fit_hysteresis", "fit_hysteresis", "Fit a Prandtl-Ishlinskii model and its inverse."),
    "frf": ("frf", "frf", "Estimate frequency responses from broadband records."),
    "simulate-plan": ("simulate_plan", "simulate_plan", "Play a plan on a simulated device."),
    "synth-imc": ("synth_imc", "synth_imc", "Synthesise the IMC controller from a settling-time spec."),
    "validate": ("validate", "validate", "Simulate the closed loop on the nonlinear coupled plant."),
}


class CommandsOnDemand(PiezoGroup):
    """The group of :data:`COMMANDS`: a command's module is imported when the command is looked up, and the
    group's own ``--help`` lists the commands from :data:`COMMANDS` without importing any (``piezo-ident --help``
    pays for click and this module only)."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        import importlib

        module, function, line = COMMANDS[name]
        command = getattr(importlib.import_module(f"{__package__}.{module}"), function)
        command.short_help = line
        return command

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        with formatter.section("Commands"):
            formatter.write_dl([(name, COMMANDS[name][2]) for name in self.list_commands(ctx)])


@click.group(cls=CommandsOnDemand, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="piezo-ident")
def main() -> None:
    """From raw recordings of a piezo micropositioner to a verified IMC controller.

    \b
    The workflow (paper: Rakotondrabe et al., 2-DOF piezoactuator):
      excite          the experiments to record on the rig (an experiment plan)
      fit-all         every path's hysteresis and dynamics from the recorded plan
      synth-imc       IMC controller from a settling-time spec -> CONTROLLER.json
      validate        closed loop on the coupled nonlinear 2-DOF plant
      export          C99 / MATLAB / JSON for the real-time target
    The single fits: fit-hysteresis (Prandtl-Ishlinskii model and its exact
    inverse), fit-dynamics (D(s) with D(0) = 1 from steps, broadband records or
    frequency responses). 'piezo-ident simulate-plan' plays a plan on a
    simulated device; 'piezo-ident demo' runs it all on the embedded dataset.
    """


def run() -> None:
    """The console script: :func:`main`, with a reader of the standard output that went away (``piezo-ident
    demo | head -1``) or a full disk behind it ending the command quietly (exit 1) instead of with a traceback
    at the interpreter's exit.  The process then ends the usual way (Python's own tear-down)."""
    import sys

    from .common import silence_stdout, stdout_failure

    try:
        main()
        code = 0
    except SystemExit as exc:
        if exc.code is None or isinstance(exc.code, int):
            code = exc.code or 0
        else:
            print(exc.code, file=sys.stderr)
            code = 1
    except OSError as exc:                      # the standard output failing before a command ran (--help)
        code = stdout_failure(exc)
        if code is None:
            raise
    try:
        sys.stdout.flush()
    except (OSError, ValueError):               # a closed pipe: nothing more to say, and nothing at exit either
        silence_stdout()
        code = code or BROKEN_PIPE_EXIT
    sys.exit(code)


if __name__ == "__main__":
    main()
