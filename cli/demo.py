"""`piezo-ident demo` (placeholder until issue #6 lands)."""

from __future__ import annotations

import click

from .common import not_landed


@click.command("demo", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def demo() -> None:
    """Run the whole pipeline on the embedded dataset."""
    not_landed("demo", 6)
