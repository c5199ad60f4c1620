"""How zeros, poles and D(s) are written in messages and summaries."""

from __future__ import annotations


def fmt_root(r: complex) -> str:
    """A zero or pole in rad/s: ``-172.3`` or ``-1500+2500j``."""
    r = complex(r)
    if abs(r.imag) <= 1e-9 * max(abs(r), 1e-300):
        return f"{r.real:+.5g}"
    return f"{r.real:+.5g}{r.imag:+.5g}j"


def poly_text(roots) -> str:
    """The monic polynomial with these roots as factors: ``(s + 172.3)(s² + 3000s + 8.5e+06)``."""
    if len(roots) == 0:
        return "1"
    parts = []
    for r in roots:
        if r.imag < 0:
            continue
        if r.imag == 0:
            parts.append(f"(s {'-' if r.real > 0 else '+'} {abs(r.real):.5g})")
        else:
            parts.append(f"(s² {'+' if r.real < 0 else '-'} {abs(2 * r.real):.5g}s + {abs(r) ** 2:.5g})")
    return "".join(parts)
