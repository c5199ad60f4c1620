"""Functions the tests of piezo_ident.io.worker call in the other interpreter (importable there by name)."""

from __future__ import annotations

import os
import warnings

from piezo_ident.errors import InputError, PiezoIdentWarning


def where(tag: str, progress=None) -> tuple:
    """Says two lines and warns once; returns the process id it ran in and its tag."""
    progress(f"{tag}: first")
    warnings.warn(f"{tag}: a warning", PiezoIdentWarning)
    progress(f"{tag}: second")
    return os.getpid(), tag


def fails(pids: list) -> None:
    """Raises a library error (after noting the process it ran in, which a child cannot pass back)."""
    pids.append(os.getpid())
    raise InputError("the file x.csv has no column y")


def dies() -> None:
    """Ends its interpreter at once, without an answer (a crash, as a segfault of a compiled kernel would)."""
    os.kill(os.getpid(), 9)


def step_fit_section(seed: int) -> tuple:
    """The process id and the MODEL.json section of a step fit (orders chosen from the data) of a first-order
    step."""
    from _first_order_step import TS, first_order_step

    from piezo_ident.identify.dynamics import fit_step_dynamics

    u, y = first_order_step(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        return os.getpid(), fit_step_dynamics((u, y, TS)).section


def pid_of(tag: str) -> tuple:
    """The process id it ran in and its tag."""
    return os.getpid(), tag
