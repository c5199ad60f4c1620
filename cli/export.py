"""`piezo-ident export` (placeholder until issue #7 lands)."""

from __future__ import annotations

import click

from .common import not_landed


@click.command("export", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def export() -> None:
    """Export CONTROLLER.json as C99, MATLAB or normalised JSON."""
    not_landed("export", 7)
