"""C literals and arrays of the C99 export: exact round trip of every double (and of every float in float mode)."""

from __future__ import annotations

import numpy as np

from piezo_ident.errors import ModelError

C_AXES = ("y", "z")


def _literal(x: float, float_type: str) -> str:
    """A C literal that converts back to exactly ``x`` (rounded to float first in float mode)."""
    if float_type == "float":
        x = float(np.float32(x))
        if not np.isfinite(x):
            raise ModelError(f"the parameter {x!r} does not fit in a float")
    text = "%.17g" % x
    if not any(c in text for c in ".en"):
        text += ".0"
    return text + ("f" if float_type == "float" else "")


def _array(name: str, values, float_type: str, ctype: str) -> str:
    values = list(values)
    body = ",\n    ".join(", ".join(_literal(v, float_type) for v in values[i:i + 4])
                          for i in range(0, len(values), 4))
    return f"static const {ctype} {name}[{len(values)}] = {{\n    {body}\n}};\n"
