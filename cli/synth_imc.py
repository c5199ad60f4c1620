"""`piezo-ident synth-imc` (placeholder until issue #5 lands)."""

from __future__ import annotations

import click

from .common import not_landed


@click.command("synth-imc", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def synth_imc() -> None:
    """Synthesise the IMC controller from a settling-time spec."""
    not_landed("synth-imc", 5)
