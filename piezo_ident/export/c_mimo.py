"""The C99 source of a version-2 controller (cross terms, a 2x2 IMC): :func:`mimo_source`.

:mod:`piezo_ident.export.c` writes the header and calls this for a controller with cross terms.
Per sample, in the order of the compiled loop (:func:`piezo_ident.simulate.loop._closed_loop`) and of
:meth:`piezo_ident.control.controller.Controller.replay`:

1. ``axis_predict`` for y, then z: ``g = Ĝ_aa(v_a)``, ``gx = Ĝ_ao(v_o)`` (both from samples up to k-1),
   ``yhat = g + gx``, ``e = r - (m - yhat)``;
2. ``axis_control`` for y, then z: ``q = Q_aa(e_a)``, ``qx = Q_ao(e_o)``, ``v = q + qx``, the play
   operators, the weighted sum from the offset, the clip;
3. ``axis_push``: every history shifted by one sample, once both axes are done.

The cross IMC controller ``Q_ao`` is of higher order than the others (the poles of the cross path, of
``Q_oo`` and the zeros of ``Ĝ₋_a``: 7 on the paper's device) with two poles near ``z = 1``; in single
precision its direct form would lose the static gain by percents (the sum of its denominator
coefficients is ~5e-5), and the 2x2 loop its integral action (the float build then positioned 13 nm
off the double one on the paper's device).  The single-precision build therefore runs it as a
cascade of second-order sections (transposed direct form II), factored in double precision from the
file's ``b`` and ``a`` (:func:`cross_sections`): within 1 nm of the double build in closed loop.  The
double build keeps the file's direct form, the arithmetic of the compiled loop and of
``Controller.replay`` (to 1e-12).  Every other filter is in direct form in both builds.
"""

from __future__ import annotations

import numpy as np

MIMO_STATE_FIELDS = """    REAL p[PIEZO_CONTROLLER_MAX_OPERATORS];     /* play-operator states p_i after the last sample */
    REAL e[PIEZO_CONTROLLER_MAX_E_HISTORY];     /* e_{k-1}, ...: input of Q and of the other axis's cross Q */
    REAL v[PIEZO_CONTROLLER_MAX_V_HISTORY];     /* v_{k-1}, ... (um): input of G^ and of the other axis's cross G^ */
    REAL q[PIEZO_CONTROLLER_MAX_Q_HISTORY];     /* past outputs of Q (um) */
    REAL yhat[PIEZO_CONTROLLER_MAX_YHAT_HISTORY]; /* past outputs of G^ (um) */
    CROSS_STATE
    REAL gx[PIEZO_CONTROLLER_MAX_GX_HISTORY];   /* past outputs of the cross G^ (um) */"""

_KEYS = ("radii", "weights", "initial_state", "b_q", "a_q", "b_g", "a_g", "b_gx", "a_gx")
_STATE_DIRECT = "REAL qx[PIEZO_CONTROLLER_MAX_QX_HISTORY];   /* past outputs of the cross Q (um) */"
_STATE_SECTIONS = "REAL wx[PIEZO_CONTROLLER_MAX_QX_SECTIONS][2]; /* the cross Q's sections: their two states (um) */"


def state_fields(real: str) -> str:
    """The fields of ``piezo_controller_axis_state_t`` for a version-2 controller."""
    cross = _STATE_SECTIONS if real == "float" else _STATE_DIRECT
    return MIMO_STATE_FIELDS.replace("CROSS_STATE", cross).replace("REAL", real)


def history_sizes(parts: dict, real: str) -> dict:
    """``PIEZO_CONTROLLER_MAX_*`` of a version-2 controller (at least 1 each)."""
    sizes = {"OPERATORS": max(len(p["radii"]) for p in parts.values())}
    for key in ("e", "v", "q", "yhat", "gx"):
        sizes[f"{key.upper()}_HISTORY"] = max(1, max(p[f"n_{key}"] for p in parts.values()))
    if real == "float":
        sizes["QX_SECTIONS"] = max(cross_sections(p["b_qx"], p["a_qx"]).shape[0] for p in parts.values())
    else:
        sizes["QX_HISTORY"] = max(1, max(len(p["a_qx"]) - 1 for p in parts.values()))
    return sizes


def cross_sections(b, a) -> np.ndarray:
    """Second-order sections ``[b0, b1, b2, a1, a2]`` (one row each) of ``b(z^-1) / a(z^-1)``, ``a[0] = 1``.

    The poles and zeros are paired by :func:`scipy.signal.tf2sos` (nearest pairs, the sections ordered
    towards the unit circle); the overall gain sits in the first section.  The cascade is the same
    transfer function as ``(b, a)`` to the accuracy of the roots (1e-12 relative on the frequency
    response for separated roots).
    """
    from scipy.signal import tf2sos

    b = np.atleast_1d(np.asarray(b, dtype=float))
    a = np.atleast_1d(np.asarray(a, dtype=float))
    if not np.any(b != 0.0):
        return np.zeros((1, 5))
    size = max(b.size, a.size)
    sos = tf2sos(np.pad(b, (0, size - b.size)), np.pad(a, (0, size - a.size)))
    return np.column_stack([sos[:, :3], sos[:, 4:]])


def mimo_source(comment: str, real: str, parts: dict) -> str:
    """``piezo_controller.c`` of a version-2 controller.

    Parameters
    ----------
    comment : str
        The header comment (:func:`piezo_ident.export.c._header_comment`).
    real : {'double', 'float'}
    parts : dict
        ``{axis: parts}`` of :func:`piezo_ident.export.c._axis_parts` with the history lengths of
        :func:`piezo_ident.export.c._mimo_sizes`.

    Returns
    -------
    str
    """
    from piezo_ident.export.c_fragments import COMPENSATE, PARAMS_HEAD, PUSH, RESET, params_head
    from piezo_ident.export.c_literals import C_AXES, _array, _literal

    fl = "float" if real == "float" else "double"
    zero = _literal(0.0, fl)
    arrays, params = [], []
    sections = real == "float"
    for ax in C_AXES:
        p = parts[ax]
        p["sos_qx"] = cross_sections(p["b_qx"], p["a_qx"]).ravel()
        p["n_sections"] = p["sos_qx"].size // 5
    for ax in C_AXES:
        p = parts[ax]
        for key in _KEYS + (("sos_qx",) if sections else ("b_qx", "a_qx")):
            arrays.append(_array(f"{ax}_{key}", p[key], fl, real))
        cross = (f"{p['n_sections']}, {ax}_sos_qx," if sections else
                 f"{len(p['b_qx'])}, {ax}_b_qx, {len(p['a_qx'])}, {ax}_a_qx, {len(p['a_qx']) - 1},")
        params.append(f"""static const axis_params_t {ax}_params = {{
{params_head(p, ax, fl)}
    {cross}
    {len(p["b_gx"])}, {ax}_b_gx, {len(p["a_gx"])}, {ax}_a_gx,
    {p["n_e"]}, {p["n_v"]}, {p["n_q"]}, {p["n_yhat"]}, {p["n_gx"]}
}};
""")
    cross_param = (_PARAM_SECTIONS if sections else _PARAM_DIRECT).replace("{real}", real)
    now_extra = f"\n    {real} wx[PIEZO_CONTROLLER_MAX_QX_SECTIONS][2];" if sections else ""
    body = f"""{comment}
#include "piezo_controller.h"

/* The parameters of one axis (pointers to the static const arrays below); "x" marks the cross terms
 * from the other axis. */
typedef struct {{
{PARAMS_HEAD.format(real=real)}
    {cross_param}
    size_t nb_gx; const {real} *b_gx; size_t na_gx; const {real} *a_gx;  /* cross internal model (input v_o) */
    size_t n_e, n_v, n_q, n_yhat, n_gx;                                  /* history lengths of this axis */
}} axis_params_t;

/* The values of one axis at sample k, kept until both axes are done. */
typedef struct {{
    {real} g, gx, e, q, qx, v;{now_extra}
}} axis_now_t;

{"".join(arrays)}
{"".join(params)}
"""
    step = _STEP_CODE.replace("CROSS_Q", _CROSS_SECTIONS if sections else _CROSS_DIRECT)
    step = step.replace("CROSS_RESET", _RESET_SECTIONS if sections else _RESET_DIRECT)
    step = step.replace("CROSS_PUSH", _PUSH_SECTIONS if sections else _PUSH_DIRECT)
    step = PUSH + step.replace("COMPENSATE", COMPENSATE).replace("RESET_ENTRY", RESET)
    return body + step.replace("REAL", real).replace("ZERO", zero)


_PARAM_DIRECT = ("size_t nb_qx; const REAL *b_qx; size_t na_qx; const REAL *a_qx; size_t n_qx;  "
                 "/* cross IMC controller (input e_o) */").replace("REAL", "{real}")
_PARAM_SECTIONS = "size_t n_sections; const {real} *sos_qx;  /* cross IMC controller (input e_o): b0 b1 b2 a1 a2 */"

_CROSS_DIRECT = """
/* The cross IMC controller in the file's direct form: input e_o (the other axis's error history). */
static REAL cross_q(const axis_params_t *P, const piezo_controller_axis_state_t *S,
                    const piezo_controller_axis_state_t *O, REAL x, axis_now_t *N)
{
    (void)N;
    return past(P->nb_qx, P->b_qx, O->e, P->na_qx, P->a_qx, S->qx, P->b_qx[0] * x);
}
"""
_CROSS_SECTIONS = """
/* The cross IMC controller: its second-order sections in cascade (transposed direct form II). The
 * new states are written to N->wx and become the axis's once both axes are done. */
static REAL cross_q(const axis_params_t *P, const piezo_controller_axis_state_t *S,
                    const piezo_controller_axis_state_t *O, REAL x, axis_now_t *N)
{
    size_t i;
    (void)O;
    for (i = 0; i < P->n_sections; ++i) {
        const REAL *c = P->sos_qx + 5 * i;
        REAL y = c[0] * x + S->wx[i][0];
        N->wx[i][0] = c[1] * x - c[3] * y + S->wx[i][1];
        N->wx[i][1] = c[2] * x - c[4] * y;
        x = y;
    }
    return x;
}
"""
_RESET_DIRECT = "fill(S->qx, PIEZO_CONTROLLER_MAX_QX_HISTORY);"
_RESET_SECTIONS = """for (i = 0; i < PIEZO_CONTROLLER_MAX_QX_SECTIONS; ++i) {
        S->wx[i][0] = ZERO;
        S->wx[i][1] = ZERO;
    }"""
_PUSH_DIRECT = "(void)i;\n    push(S->qx, P->n_qx, N->qx);"
_PUSH_SECTIONS = """for (i = 0; i < P->n_sections; ++i) {
        S->wx[i][0] = N->wx[i][0];
        S->wx[i][1] = N->wx[i][1];
    }"""


_STEP_CODE = """
static void fill(REAL *h, size_t n)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        h[i] = ZERO;
    }
}

static void axis_reset(const axis_params_t *P, piezo_controller_axis_state_t *S)
{
    size_t i;
    for (i = 0; i < PIEZO_CONTROLLER_MAX_OPERATORS; ++i) {
        S->p[i] = i < P->n_operators ? P->initial_state[i] : ZERO;
    }
    fill(S->e, PIEZO_CONTROLLER_MAX_E_HISTORY);
    fill(S->v, PIEZO_CONTROLLER_MAX_V_HISTORY);
    fill(S->q, PIEZO_CONTROLLER_MAX_Q_HISTORY);
    fill(S->yhat, PIEZO_CONTROLLER_MAX_YHAT_HISTORY);
    CROSS_RESET
    fill(S->gx, PIEZO_CONTROLLER_MAX_GX_HISTORY);
}

/* sum_{i>=1} b[i] x[i-1] - sum_{i>=1} a[i] y[i-1]: a filter's output from past samples only */
static REAL past(size_t nb, const REAL *b, const REAL *x, size_t na, const REAL *a, const REAL *y, REAL acc)
{
    size_t i;
    for (i = 1; i < nb; ++i) {
        acc += b[i] * x[i - 1];
    }
    for (i = 1; i < na; ++i) {
        acc -= a[i] * y[i - 1];
    }
    return acc;
}

CROSS_Q
/* Lines 2-3 of one axis: the prediction (own and cross internal model) and the error. */
static void axis_predict(const axis_params_t *P, const piezo_controller_axis_state_t *S,
                         const piezo_controller_axis_state_t *O, REAL r, REAL m, axis_now_t *N)
{
    N->g = past(P->nb_g, P->b_g, S->v, P->na_g, P->a_g, S->yhat, ZERO);
    N->gx = past(P->nb_gx, P->b_gx, O->v, P->na_gx, P->a_gx, S->gx, ZERO);
    N->e = r - (m - (N->g + N->gx));
}

COMPENSATE
/* Lines 4-5 of one axis: v from its own error and the other axis's, the compensator; returns u_k. */
static REAL axis_control(const axis_params_t *P, piezo_controller_axis_state_t *S,
                         const piezo_controller_axis_state_t *O, REAL e, REAL e_other, axis_now_t *N)
{
    REAL v;

    N->q = past(P->nb_q, P->b_q, S->e, P->na_q, P->a_q, S->q, P->b_q[0] * e);
    N->qx = cross_q(P, S, O, e_other, N);
    v = N->q + N->qx;
    N->v = v;
    return compensate(P, S, v);
}

static void axis_push(const axis_params_t *P, piezo_controller_axis_state_t *S, const axis_now_t *N)
{
    size_t i;
    push(S->e, P->n_e, N->e);
    push(S->v, P->n_v, N->v);
    push(S->q, P->n_q, N->q);
    push(S->yhat, P->n_yhat, N->g);
    CROSS_PUSH
    push(S->gx, P->n_gx, N->gx);
}

RESET_ENTRY
void piezo_controller_step(piezo_controller_state_t *s, REAL r_y, REAL r_z, REAL m_y, REAL m_z,
                           REAL *u_y, REAL *u_z)
{
    axis_now_t ny, nz;
    /* both axes' errors before either v (docs/realtime-loop.md, version 2) */
    axis_predict(&y_params, &s->y, &s->z, r_y, m_y, &ny);
    axis_predict(&z_params, &s->z, &s->y, r_z, m_z, &nz);
    *u_y = axis_control(&y_params, &s->y, &s->z, ny.e, nz.e, &ny);
    *u_z = axis_control(&z_params, &s->z, &s->y, nz.e, ny.e, &nz);
    axis_push(&y_params, &s->y, &ny);
    axis_push(&z_params, &s->z, &nz);
}
"""
