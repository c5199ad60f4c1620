"""Which fit a file's data call for: a few clean steps, a broadband record, or a frequency response.

The rule (what ``fit-dynamics`` does unless ``--kind`` says otherwise):

1. **Frequency response**: a file whose columns are ``f`` with a response (``re``/``im``, ``mag``/``mag_db``
   with a phase) and no time column (:func:`piezo_ident.io.frf.file_kind`) -> the frequency-response fit.
2. **Steps**: a time recording whose input is piecewise constant -- the steps :func:`find_steps` finds
   rebuild the input to within ``STEP_INPUT_RTOL`` of its range (or ``STEP_INPUT_NOISE_FACTOR`` times its
   noise) at every sample -- with at most
   ``MAX_STEP_FIT_STEPS`` steps -> the step fit (each step its own amplitude, so the static hysteresis
   folds into K; the steps need not settle: their responses superpose).
3. **Broadband**: any other time recording (chirp, multisine, PRBS or random input, a step train of more
   than ``MAX_STEP_FIT_STEPS`` steps) -> the broadband fit, which refuses an input not rich enough for the
   model (:func:`~piezo_ident.identify.dynamics.broadband.excitation_lines`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import InputError

#: the steps must rebuild the input to this fraction of its range (an amplifier's slew within a few samples is kept)
STEP_INPUT_RTOL = 0.02
#: ... or to this many standard deviations of a measured input's noise, whichever is more
STEP_INPUT_NOISE_FACTOR = 7.0
#: more steps than this in one record are a broadband excitation (a PRBS), not a step recording
MAX_STEP_FIT_STEPS = 50
#: the kinds of data
KINDS = ("step", "broadband", "frf")


@dataclass(frozen=True)
class RecordKind:
    """What a time recording is, and why.

    Attributes
    ----------
    kind : {'step', 'broadband'}
    reason : str
        One clause saying why (for messages: "there is no step in the input column ...", "its 812 steps ...").
    n_steps : int
        Steps found (0 when none).
    """

    kind: str
    reason: str
    n_steps: int = 0


def time_record_kind(input_v, output_um, sample_time_s: float, source: str = "the recording") -> RecordKind:
    """Whether a time recording is a step recording or a broadband one (module docstring, rules 2-3).

    Parameters
    ----------
    input_v, output_um : array_like, shape (N,)
        Input in V and output in µm.
    sample_time_s : float
        Sample time in s.
    source : str
        The file, for the reason given.

    Returns
    -------
    RecordKind
    """
    from piezo_ident.identify.steps import find_steps, input_noise_std, unit_step_inputs

    u = np.asarray(input_v, dtype=float).ravel()
    try:
        steps = find_steps(u, output_um, sample_time_s, source)
    except InputError as exc:
        reason = str(exc).split(": ", 1)[-1] if str(exc).startswith("Recording") else str(exc)
        return RecordKind("broadband", reason)
    span = float(np.ptp(u))
    rebuilt = steps[0].level_before_v + np.array([s.delta_v for s in steps]) @ unit_step_inputs(u, steps)
    off = float(np.max(np.abs(rebuilt - u)))
    # a measured input's noise is no departure from its levels: up to 7 of its standard deviations (more than
    # the largest of a million Gaussian samples)
    if off > max(STEP_INPUT_RTOL * span, STEP_INPUT_NOISE_FACTOR * input_noise_std(u)):
        k = int(np.argmax(np.abs(rebuilt - u)))
        return RecordKind("broadband", f"the input is not piecewise constant (at t = {k * sample_time_s:.6g} s it is "
                                       f"{off:.3g} V off the steps found, {100 * off / span:.2g} % of its range)",
                          len(steps))
    if len(steps) > MAX_STEP_FIT_STEPS:
        return RecordKind("broadband", f"its {len(steps)} steps are more than a step fit takes "
                                       f"({MAX_STEP_FIT_STEPS}): a random step sequence", len(steps))
    return RecordKind("step", f"{len(steps)} step{'s' if len(steps) != 1 else ''} of a piecewise-constant input",
                      len(steps))


def check_kind(kind: str) -> str:
    """``kind`` if it is one of ``KINDS`` or ``'auto'``, else an InputError."""
    if kind not in KINDS + ("auto",):
        raise InputError(f"the kind of data must be auto, {', '.join(KINDS[:-1])} or {KINDS[-1]}, not {kind!r}")
    return kind
