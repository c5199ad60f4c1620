"""Axis names: the user's, checked in one place (docs/file-formats.md, recordings).

An axis is named by the user: any name matching ``[A-Za-z][A-Za-z0-9_]*`` (``x``; the paper's ``y``, ``z``;
``x``, ``y``, ``z``; ``a1``, ``a2``, ``a3``).  Its input is the column ``u_<name>``, its output ``<name>``.
``DEFAULT_AXES`` (the paper's two) is what a command uses when it is not told.
"""

from __future__ import annotations

import re
from typing import Iterable

from piezo_ident.errors import InputError

__all__ = ["AXIS_NAME", "DEFAULT_AXES", "check_axis", "parse_axes", "input_column"]

#: the paper's two axes: the default of every command that needs one
DEFAULT_AXES = ("y", "z")
AXIS_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")


def check_axis(name, what: str = "axis") -> str:
    """``name`` as an axis name, or :class:`InputError` in one sentence.

    Parameters
    ----------
    name : str
    what : str
        What the name is, for the message (``"axis"``, ``"input axis"``).
    """
    text = str(name).strip() if name is not None else ""
    if not AXIS_NAME.fullmatch(text):
        raise InputError(f"the {what} must be a name of a letter followed by letters, digits or '_' "
                         f"(x, y, a1), not {str(name)!r}")
    return text


def parse_axes(value: str | Iterable[str], what: str = "axes") -> tuple[str, ...]:
    """``'x,y,z'`` (or a sequence of names) as a tuple of distinct axis names, in the order given.

    Raises
    ------
    InputError
        No name, a name that is not an axis name, or a name given twice.
    """
    names = [a.strip() for a in value.split(",")] if isinstance(value, str) else [str(a).strip() for a in value]
    names = [a for a in names if a]
    if not names:
        raise InputError(f"the {what} must name at least one axis (x, or y,z, or x,y,z)")
    for a in names:
        if not AXIS_NAME.fullmatch(a):
            raise InputError(f"the {what} must be names of a letter followed by letters, digits or '_' "
                             f"(x, or y,z, or a1,a2,a3), not {a!r}")
    twice = sorted({a for a in names if names.count(a) > 1})
    if twice:
        raise InputError(f"the {what} name the axis {twice[0]} twice")
    return tuple(names)


def input_column(axis: str) -> str:
    """The input column of an axis: ``u_<axis>``."""
    return f"u_{axis}"
