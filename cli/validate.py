"""`piezo-ident validate` (placeholder until issue #5 lands)."""

from __future__ import annotations

import click

from .common import not_landed


@click.command("validate", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def validate() -> None:
    """Simulate the closed loop on the coupled nonlinear plant and report the metrics."""
    not_landed("validate", 5)
