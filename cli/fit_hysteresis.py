"""`piezo-ident fit-hysteresis` (placeholder until issue #3 lands)."""

from __future__ import annotations

import click

from .common import not_landed


@click.command("fit-hysteresis", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def fit_hysteresis() -> None:
    """Fit a Prandtl-Ishlinskii hysteresis model (and its inverse) to a sine recording."""
    not_landed("fit-hysteresis", 3)
