"""`piezo-ident fit-dynamics` (placeholder until issue #4 lands)."""

from __future__ import annotations

import click

from .common import not_landed


@click.command("fit-dynamics", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def fit_dynamics() -> None:
    """Fit D(s) (zeros, poles, D(0) = 1) to step recordings."""
    not_landed("fit-dynamics", 4)
