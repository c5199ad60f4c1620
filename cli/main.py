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

from .common import PiezoGroup
from .demo import demo
from .excite import excite
from .export import export
from .fit_all import fit_all
from .fit_dynamics import fit_dynamics
from .fit_hysteresis import fit_hysteresis
from .frf import frf
from .simulate_plan import simulate_plan
from .synth_imc import synth_imc
from .validate import validate


@click.group(cls=PiezoGroup, context_settings={"help_option_names": ["-h", "--help"]})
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


for _cmd in (fit_hysteresis, fit_dynamics, frf, synth_imc, validate, export, demo, excite, simulate_plan, fit_all):
    main.add_command(_cmd)


def run() -> None:
    """The console script: :func:`main`, then the process ends without Python's tear-down of everything the
    command loaded (half a second to a second after a fit or the demo, which the user would wait for).

    Every file a command writes is written and closed (atomically) before it returns, and its temporary
    folders are removed by then; what it printed is flushed here.  An exception click does not turn into
    an exit takes the usual way out (its traceback).
    """
    import sys

    from .common import stdout_failure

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
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):   # a closed pipe (piezo-ident ... | head): nothing more to say
            pass
    os._exit(code)


if __name__ == "__main__":
    main()
