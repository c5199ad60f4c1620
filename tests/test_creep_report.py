"""The creep figure is drawn for a creeping hold and for a wandering one."""

import numpy as np

from piezo_ident.identify.creep import fit_creep
from piezo_ident.models.creep import per_decade
from piezo_ident.report.creep import plot_creep_hold
from test_creep_fit import fast, record


def test_creep_hold_figure(tmp_path):
    for name, rec in (("creep", record(fast(), per_decade(0.01))), ("wander", record(fast(), None, wander_um=0.3))):
        fit = fit_creep([rec])
        out = plot_creep_hold(rec, fit, tmp_path / f"{name}.png")
        assert out.stat().st_size > 10_000
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
