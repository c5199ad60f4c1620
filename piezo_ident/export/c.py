"""C99 writer: the six-line loop of docs/realtime-loop.md for the axes y and z (version 1, and version 2's cross terms).

The generated ``piezo_controller.h`` / ``piezo_controller.c`` are
self-contained: no ``malloc``, no recursion, no library call, only
``<stddef.h>``; every parameter is a ``static const`` array printed with
``%.17g`` (a double round-trips exactly; in ``float`` mode the value is first
rounded to the nearest float, printed with ``%.17g`` and an ``f`` suffix, so
the float literal is exact too).

The arithmetic is the real-time loop's (docs/realtime-loop.md), in the order of the compiled
closed loop (:func:`piezo_ident.simulate.loop._closed_loop`): the internal model and the
IMC controller as direct-form difference equations (``a[0] = 1``), the play
operators as ``max(v - r, min(v + r, p))``, the weighted sum accumulated from
the offset, then the clip.  ``Controller.replay`` adds the offset to a numpy
dot product instead, so with ``double`` the C code agrees with it to rounding
(tests: 1e-12 relative), not bit for bit.

Version 2 (cross terms, a 2x2 IMC): the loop is split in two passes per sample, as the real-time loop
asks: first the prediction and the error of both axes (line 2 adds the cross internal model, fed by
the other axis's past ``v``), then ``v`` and the voltage of both axes (line 4 adds the cross IMC
controller, fed by the other axis's ``e``), and only then are the histories shifted.  Every filter
keeps the history of its own output (``v`` and ``yhat`` are sums of two filters).  A version-1
controller gets the version-1 code, unchanged.

Precision and signature: ``float_type='float'`` makes *everything* single
precision, the arguments of :c:func:`piezo_controller_step` included
(``float r_y, ..., float *u_y``), so that a target with a single-precision
FPU (Cortex-M4F) never touches software-emulated double.  User code that
wants to compile against either variant uses ``piezo_controller_real_t``.
"""

from __future__ import annotations

from piezo_ident import __version__
from piezo_ident.errors import ModelError
from piezo_ident.export.c_fragments import COMPENSATE, PARAMS_HEAD, PUSH, RESET, params_head
from piezo_ident.export.c_literals import C_AXES, _array, _literal


def _axis_parts(doc: dict, axis: str) -> dict:
    ax = doc["axes"][axis]
    comp = ax["compensator"]
    radii = [float(x) for x in comp["radii"]]
    weights = [float(x) for x in comp["weights"]]
    state = [float(x) for x in comp.get("initial_state") or [0.0] * len(radii)]
    if not (len(radii) == len(weights) == len(state)) or not radii:
        raise ModelError(f"axis {axis}: the compensator needs as many weights and initial states as radii")
    q, g = ax["imc_controller"], ax["internal_model"]
    parts = {
        "radii": radii, "weights": weights, "initial_state": state,
        "offset": float(comp.get("offset", 0.0)),
        "u_min": float(ax["voltage_limits"][0]), "u_max": float(ax["voltage_limits"][1]),
        "b_q": [float(x) for x in q["b"]], "a_q": [float(x) for x in q["a"]],
        "b_g": [float(x) for x in g["b"]], "a_g": [float(x) for x in g["a"]],
    }
    if parts["a_q"][0] != 1.0 or parts["a_g"][0] != 1.0:
        raise ModelError(f"axis {axis}: the transfer functions need a[0] = 1")
    if parts["b_g"][0] != 0.0:
        raise ModelError(f"axis {axis}: the internal model must be strictly causal (b[0] = 0)")
    if not parts["u_min"] < parts["u_max"]:
        raise ModelError(f"axis {axis}: the voltage limits must be [low, high] with low < high")
    parts["n_e"] = len(parts["b_q"]) - 1
    parts["n_v"] = max(len(parts["b_g"]) - 1, len(parts["a_q"]) - 1)
    parts["n_yhat"] = len(parts["a_g"]) - 1
    other = C_AXES[1 - C_AXES.index(axis)]
    cross = (ax.get("cross") or {})
    unknown = sorted(set(cross) - {other})
    if unknown:
        raise ModelError(f"axis {axis}: cross terms from axis {unknown[0]}, which is not the other axis {other}")
    term = cross.get(other)
    zero_q, zero_g = {"b": [0.0], "a": [1.0]}, {"b": [0.0], "a": [1.0]}
    qx, gx = (term["imc_controller"], term["internal_model"]) if term else (zero_q, zero_g)
    parts.update({"b_qx": [float(x) for x in qx["b"]], "a_qx": [float(x) for x in qx["a"]],
                  "b_gx": [float(x) for x in gx["b"]], "a_gx": [float(x) for x in gx["a"]],
                  "has_cross": term is not None})
    if parts["a_qx"][0] != 1.0 or parts["a_gx"][0] != 1.0:
        raise ModelError(f"axis {axis}: the cross transfer functions need a[0] = 1")
    if parts["b_gx"][0] != 0.0:
        raise ModelError(f"axis {axis}: the cross internal model must be strictly causal (b[0] = 0)")
    return parts


def _mimo_sizes(parts: dict) -> None:
    """History lengths of a version-2 controller: each input history serves this axis's filter and the
    other axis's cross filter; each filter has an output history of its own."""
    for ax in C_AXES:
        p, o = parts[ax], parts[C_AXES[1 - C_AXES.index(ax)]]
        # double: the other axis's cross Q (direct form) reads this axis's e history too
        p["n_e"] = max(len(p["b_q"]), len(o["b_qx"])) - 1
        p["n_v"] = max(len(p["b_g"]), len(o["b_gx"])) - 1
        p["n_q"] = len(p["a_q"]) - 1
        p["n_yhat"] = len(p["a_g"]) - 1
        p["n_gx"] = len(p["a_gx"]) - 1


def render_c(doc: dict, *, sha256: str, float_type: str = "double",
             source: tuple[str, str] | None = None) -> dict[str, str]:
    """The two C files of a controller document.

    Parameters
    ----------
    doc : dict
        A schema-checked CONTROLLER.json document with the axes ``y`` and ``z``.
    sha256 : str
        SHA-256 of the normalised document, for the header comment.
    float_type : {'double', 'float'}
        Arithmetic and argument type of the generated code.
    source : (str, str), optional
        Name and SHA-256 of the CONTROLLER.json file it came from.

    Returns
    -------
    dict
        ``{'piezo_controller.h': text, 'piezo_controller.c': text}``.

    Raises
    ------
    ModelError
        When the axes are not exactly ``y`` and ``z`` or a section is inconsistent.

    References
    ----------
    docs/realtime-loop.md.
    """
    axes = sorted(doc.get("axes", {}))
    if axes != list(C_AXES):
        raise ModelError(f"the C export needs a controller with exactly the axes y and z "
                         f"(piezo_controller_step takes both); this one has {', '.join(axes) or 'none'}")
    real = "float" if float_type == "float" else "double"
    parts = {ax: _axis_parts(doc, ax) for ax in C_AXES}
    if any(p["has_cross"] for p in parts.values()):
        _mimo_sizes(parts)
        from piezo_ident.export.c_mimo import history_sizes

        sizes = history_sizes(parts, real)
        sample_time_s = float(doc["sample_time"])
        comment = _header_comment(doc, sha256, real, source, sample_time_s, parts)
        from piezo_ident.export.c_mimo import mimo_source, state_fields

        return {"piezo_controller.h": _header(comment, real, sizes, sample_time_s, sha256, state_fields(real)),
                "piezo_controller.c": mimo_source(comment, real, parts)}
    sizes = {
        "OPERATORS": max(len(p["radii"]) for p in parts.values()),
        "E_HISTORY": max(1, max(p["n_e"] for p in parts.values())),
        "V_HISTORY": max(1, max(p["n_v"] for p in parts.values())),
        "YHAT_HISTORY": max(1, max(p["n_yhat"] for p in parts.values())),
    }
    sample_time_s = float(doc["sample_time"])
    comment = _header_comment(doc, sha256, real, source, sample_time_s, parts)
    return {"piezo_controller.h": _header(comment, real, sizes, sample_time_s, sha256),
            "piezo_controller.c": _source(comment, real, parts)}


def _header_comment(doc, sha256, real, source, sample_time_s, parts) -> str:
    lines = [
        "Generated by piezo-ident %s; do not edit, regenerate with" % __version__,
        "    piezo-ident export CONTROLLER.json --format c -o DIR%s" % (" --float" if real == "float" else ""),
        "",
        "Controller: SHA-256 of its normalised JSON (`piezo-ident export --format json`):",
        "    " + sha256,
    ]
    if source is not None:
        lines += [f"Read from {source[0]}, SHA-256 of the file:", "    " + source[1]]
    lines += [
        f"Sample time: {sample_time_s!r} s; call piezo_controller_step once per sample.",
        "Arithmetic: " + real + (" (every operation, arguments included)" if real == "float" else "") + ".",
        "Operators: y %d, z %d; IMC controller order: y %d, z %d; internal model order: y %d, z %d." % (
            len(parts["y"]["radii"]), len(parts["z"]["radii"]),
            len(parts["y"]["a_q"]) - 1, len(parts["z"]["a_q"]) - 1,
            len(parts["y"]["a_g"]) - 1, len(parts["z"]["a_g"]) - 1),
        "",
        "Per axis, at every sample k (docs/realtime-loop.md; r, m, v in um, u in V):",
        "  1. read the sensor m_k (sampled before u_k is applied);",
        "  2. yhat_k = internal model (b_g, a_g) from v_0 ... v_{k-1} (b_g[0] = 0);",
        "  3. e_k = r_k - (m_k - yhat_k);",
        "  4. v_k = IMC controller (b_q, a_q) for input e_k;",
        "  5. p_i = max(v_k - radius_i, min(v_k + radius_i, p_i)),",
        "     u_k = clip(offset + sum_i weight_i * p_i, u_min, u_max);",
        "  6. apply u_k, held until sample k+1.",
    ]
    if any(p.get("has_cross") for p in parts.values()):
        lines += [
            "Version 2, cross terms (axis a, other axis o):",
            "  2. yhat_a,k += cross internal model (b_gx, a_gx) from v_o,0 ... v_o,k-1 (b_gx[0] = 0);",
            "  4. v_a,k += cross IMC controller (b_qx, a_qx) for input e_o,k;",
            "  both axes' e_k (line 3) are formed before either v_k (line 4).",
            "Cross orders: IMC controller y %d, z %d; internal model y %d, z %d." % (
                len(parts["y"]["a_qx"]) - 1, len(parts["z"]["a_qx"]) - 1,
                len(parts["y"]["a_gx"]) - 1, len(parts["z"]["a_gx"]) - 1),
        ]
    lines += [
        "Transfer functions: a[0] x_k + a[1] x_{k-1} + ... = b[0] e_k + b[1] e_{k-1} + ..., a[0] = 1.",
        "Inputs must be finite: a NaN stays in the filter states until piezo_controller_reset.",
        "No malloc, no recursion, no library call; the state is one plain struct.",
    ]
    return "/*\n" + "\n".join((" * " + s).rstrip() for s in lines) + "\n */\n"


_STATE_FIELDS = """    REAL p[PIEZO_CONTROLLER_MAX_OPERATORS];   /* play-operator states p_i after the last sample */
    REAL e[PIEZO_CONTROLLER_MAX_E_HISTORY];   /* e_{k-1}, e_{k-2}, ... */
    REAL v[PIEZO_CONTROLLER_MAX_V_HISTORY];   /* v_{k-1}, v_{k-2}, ... (um) */
    REAL yhat[PIEZO_CONTROLLER_MAX_YHAT_HISTORY]; /* yhat_{k-1}, yhat_{k-2}, ... (um) */"""


def _header(comment: str, real: str, sizes: dict, sample_time_s: float, sha256: str,
            state_fields: str | None = None) -> str:
    defines = "\n".join(f"#define PIEZO_CONTROLLER_MAX_{k} {v}" for k, v in sizes.items())
    fields = state_fields if state_fields is not None else _STATE_FIELDS.replace("REAL", real)
    return f"""{comment}
#ifndef PIEZO_CONTROLLER_H
#define PIEZO_CONTROLLER_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {{
#endif

/* The arithmetic type of this build: the arguments of piezo_controller_step have this type. */
typedef {real} piezo_controller_real_t;

#define PIEZO_CONTROLLER_SAMPLE_TIME_S {"%.17g" % sample_time_s}
#define PIEZO_CONTROLLER_SHA256 "{sha256}"   /* of the normalised CONTROLLER.json */
#define PIEZO_CONTROLLER_GENERATOR "piezo-ident {__version__}"
#define PIEZO_CONTROLLER_USES_FLOAT {1 if real == "float" else 0}

/* Array sizes of the state (the larger of the two axes, at least 1). */
{defines}

/* The state of one axis between two samples. */
typedef struct {{
{fields}
}} piezo_controller_axis_state_t;

/* The whole controller state: allocate one (static or on the stack), reset it once, then step it. */
typedef struct {{
    piezo_controller_axis_state_t y;
    piezo_controller_axis_state_t z;
}} piezo_controller_state_t;

/* Put the state where the controller starts: operator initial states, zero filter histories. */
void piezo_controller_reset(piezo_controller_state_t *s);

/* One sample of both axes: references r (um) and sensor readings m (um, read before the new
 * voltage is applied) in, voltages u (V) out. Call once per PIEZO_CONTROLLER_SAMPLE_TIME_S. */
void piezo_controller_step(piezo_controller_state_t *s, {real} r_y, {real} r_z, {real} m_y, {real} m_z,
                           {real} *u_y, {real} *u_z);

#ifdef __cplusplus
}}
#endif

#endif /* PIEZO_CONTROLLER_H */
"""


def _source(comment: str, real: str, parts: dict) -> str:
    zero = _literal(0.0, "float" if real == "float" else "double")
    fl = "float" if real == "float" else "double"
    arrays = []
    params = []
    for ax in C_AXES:
        p = parts[ax]
        for key in ("radii", "weights", "initial_state", "b_q", "a_q", "b_g", "a_g"):
            arrays.append(_array(f"{ax}_{key}", p[key], fl, real))
        params.append(f"""static const axis_params_t {ax}_params = {{
{params_head(p, ax, fl)}
    {p["n_e"]}, {p["n_v"]}, {p["n_yhat"]}
}};
""")
    body = f"""{comment}
#include "piezo_controller.h"

/* The parameters of one axis (pointers to the static const arrays below). */
typedef struct {{
{PARAMS_HEAD.format(real=real)}
    size_t n_e, n_v, n_yhat;      /* history lengths used by this axis */
}} axis_params_t;

{"".join(arrays)}
{"".join(params)}
"""
    code = PUSH + _STEP_CODE.replace("COMPENSATE", COMPENSATE).replace("RESET_ENTRY", RESET)
    return body + code.replace("REAL", real).replace("ZERO", zero)


# The loop itself, the same for every controller (REAL and ZERO are substituted).
_STEP_CODE = """
static void axis_reset(const axis_params_t *P, piezo_controller_axis_state_t *S)
{
    size_t i;
    for (i = 0; i < PIEZO_CONTROLLER_MAX_OPERATORS; ++i) {
        S->p[i] = i < P->n_operators ? P->initial_state[i] : ZERO;
    }
    for (i = 0; i < PIEZO_CONTROLLER_MAX_E_HISTORY; ++i) {
        S->e[i] = ZERO;
    }
    for (i = 0; i < PIEZO_CONTROLLER_MAX_V_HISTORY; ++i) {
        S->v[i] = ZERO;
    }
    for (i = 0; i < PIEZO_CONTROLLER_MAX_YHAT_HISTORY; ++i) {
        S->yhat[i] = ZERO;
    }
}
COMPENSATE
/* The six lines of docs/realtime-loop.md for one axis; returns u_k. */
static REAL axis_step(const axis_params_t *P, piezo_controller_axis_state_t *S, REAL r, REAL m)
{
    REAL yhat = ZERO, e, v, u;
    size_t i;

    /* 2. yhat_k from v_{k-1}, v_{k-2}, ... only (b_g[0] == 0) */
    for (i = 1; i < P->nb_g; ++i) {
        yhat += P->b_g[i] * S->v[i - 1];
    }
    for (i = 1; i < P->na_g; ++i) {
        yhat -= P->a_g[i] * S->yhat[i - 1];
    }
    /* 3. */
    e = r - (m - yhat);
    /* 4. v_k = Q(z) e_k */
    v = P->b_q[0] * e;
    for (i = 1; i < P->nb_q; ++i) {
        v += P->b_q[i] * S->e[i - 1];
    }
    for (i = 1; i < P->na_q; ++i) {
        v -= P->a_q[i] * S->v[i - 1];
    }
    /* 5. */
    u = compensate(P, S, v);
    push(S->e, P->n_e, e);
    push(S->v, P->n_v, v);
    push(S->yhat, P->n_yhat, yhat);
    return u;
}
RESET_ENTRY
void piezo_controller_step(piezo_controller_state_t *s, REAL r_y, REAL r_z, REAL m_y, REAL m_z,
                           REAL *u_y, REAL *u_z)
{
    *u_y = axis_step(&y_params, &s->y, r_y, m_y);
    *u_z = axis_step(&z_params, &s->z, r_z, m_z);
}
"""

