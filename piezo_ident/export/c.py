"""C99 writer: the real-time loop of docs/realtime-loop.md for any number of named axes (versions 1, 2 and 3).

The generated ``piezo_controller.h`` / ``piezo_controller.c`` are self-contained: no ``malloc``, no
recursion, no library call, only ``<stddef.h>``; every parameter is a ``static const`` array printed
with ``%.17g`` (a double round-trips exactly; in ``float`` mode the value is first rounded to the
nearest float, printed with ``%.17g`` and an ``f`` suffix, so the float literal is exact too).

The code is the loop of :func:`piezo_ident.control.realtime.controller_step`, the project's one
definition, line for line and in its order of operations: per sample, the prediction and the error of
every axis (line 2 sums the axis's own internal model and every cross internal model, each from past
samples only), then ``v`` and the voltage of every axis (line 4 sums the axis's own IMC controller and
every cross IMC controller, each fed the error of its source axis), then the internal models take the
new ``v``.  The N x N table of filters is ``axis_params_t.q[o]`` / ``.g[o]`` of axis ``a`` (``o == a``:
the axis's own; ``NULL``: no term).  Every filter keeps its own state (a sum of filters is not the
history of any of them): a direct form (``a[0] = 1``) holds its past inputs and outputs, a cascade of
second-order sections (transposed direct form II) two states per section.

Entry points: ``piezo_controller_step_axes(s, r, m, u)`` with arrays ``r[N]``, ``m[N]`` (µm) and
``u[N]`` (V), indexed by ``PIEZO_CONTROLLER_AXIS_<name>``; for a controller of the axes ``y`` and
``z`` also the paper's ``piezo_controller_step(s, r_y, r_z, m_y, m_z, &u_y, &u_z)``.

Precision: ``float_type='float'`` makes *everything* single precision, the arguments included, so that
a target with a single-precision FPU (Cortex-M4F) never touches software-emulated double; user code
that compiles against either variant uses ``piezo_controller_real_t``.  The float build runs every
cross IMC controller as second-order sections factored in double precision from the file's ``b``
and ``a`` (:func:`filter_sections`): the cross controller carries the poles of the cross path and of
the other axis's loop with two poles near ``z = 1``, where a float direct form loses percents of its
static gain (and the N x N loop its integral action).  The double build keeps the file's direct form,
the arithmetic of the compiled loop (to 1e-12, tests).
"""

from __future__ import annotations

import numpy as np

from piezo_ident import __version__
from piezo_ident.errors import ModelError
from piezo_ident.export.c_literals import _array, _literal


def filter_sections(b, a) -> np.ndarray:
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


#: the old name (the float build's cross controllers)
cross_sections = filter_sections


def _filter(tf: dict, what: str, strictly_causal: bool, sections: bool) -> dict:
    """One filter of the file as the C writer's parts: a direct form, or sections (the file's, or when ``sections``)."""
    if "sos" in tf:
        rows = [[float(x) for x in row] for row in tf["sos"]]
        if any(row[3] != 1.0 for row in rows):
            raise ModelError(f"{what}: every second-order section needs a0 = 1")
        if strictly_causal and not any(row[0] == 0.0 for row in rows):
            raise ModelError(f"{what}: the internal model must be strictly causal (one section with b0 = 0)")
        return {"sos": [x for row in rows for x in row[:3] + row[4:]], "order": 2 * len(rows)}
    b = [float(x) for x in tf["b"]]
    a = [float(x) for x in tf["a"]]
    if a[0] != 1.0:
        raise ModelError(f"{what}: the transfer function needs a[0] = 1")
    if strictly_causal and b[0] != 0.0:
        raise ModelError(f"{what}: the internal model must be strictly causal (b[0] = 0)")
    f = {"b": b, "a": a, "order": len(a) - 1}
    if sections:
        f["sos"] = [float(x) for x in filter_sections(b, a).ravel()]
    return f


def _axis_parts(doc: dict, axis: str, names: list, float_type: str) -> dict:
    ax = doc["axes"][axis]
    comp = ax["compensator"]
    radii = [float(x) for x in comp["radii"]]
    weights = [float(x) for x in comp["weights"]]
    state = [float(x) for x in comp.get("initial_state") or [0.0] * len(radii)]
    if not (len(radii) == len(weights) == len(state)) or not radii:
        raise ModelError(f"axis {axis}: the compensator needs as many weights and initial states as radii")
    parts = {"radii": radii, "weights": weights, "initial_state": state, "offset": float(comp.get("offset", 0.0)),
             "u_min": float(ax["voltage_limits"][0]), "u_max": float(ax["voltage_limits"][1])}
    fwd = ax.get("forward")
    if fwd is not None:
        f_radii = [float(x) for x in fwd["radii"]]
        f_state = [float(x) for x in fwd.get("initial_state") or [0.0] * len(f_radii)]
        parts["forward"] = {"radii": f_radii, "weights": [float(x) for x in fwd["weights"]], "initial_state": f_state,
                            "offset": float(fwd.get("offset", 0.0))}
        if not (len(f_radii) == len(parts["forward"]["weights"]) == len(f_state)) or not f_radii:
            raise ModelError(f"axis {axis}: the forward model needs as many weights and initial states as radii")
    rho = ax.get("reference_slew")
    # version 3: rho T, what the followed reference may move per sample (0: no limit); the same product as
    # control.realtime.slew_step
    parts["slew_step"] = 0.0 if rho is None else float(rho) * float(doc["sample_time"])
    if rho is not None and not parts["slew_step"] > 0.0:
        raise ModelError(f"axis {axis}: reference_slew must be > 0 um/s")
    if not parts["u_min"] < parts["u_max"]:
        raise ModelError(f"axis {axis}: the voltage limits must be [low, high] with low < high")
    cross = ax.get("cross") or {}
    unknown = sorted(set(cross) - set(names) - {axis}) + sorted(set(cross) & {axis})
    if unknown:
        raise ModelError(f"axis {axis}: cross terms from axis {unknown[0]}, which is not another axis of the file")
    # the row of the table: (source axis, imc_controller, internal_model); own first
    parts["q"], parts["g"] = {}, {}
    for o in names:
        term = ax if o == axis else cross.get(o)
        if term is None:
            continue
        where = f"axis {axis}" + ("" if o == axis else f", cross terms from {o}")
        parts["q"][o] = _filter(term["imc_controller"], where, False, float_type == "float" and o != axis)
        if "internal_model" in term:                 # none without a sensor (feedback false, version 3)
            parts["g"][o] = _filter(term["internal_model"], where, True, False)
    return parts


def render_c(doc: dict, *, sha256: str, float_type: str = "double",
             source: tuple[str, str] | None = None) -> dict[str, str]:
    """The two C files of a controller document.

    Parameters
    ----------
    doc : dict
        A schema-checked CONTROLLER.json document (one or more axes).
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
        When a section is inconsistent, or two axes' C names collide.

    References
    ----------
    docs/realtime-loop.md.
    """
    names = list(doc.get("axes", {}))
    if not names:
        raise ModelError("the C export needs a controller with at least one axis")
    real = "float" if float_type == "float" else "double"
    parts = {ax: _axis_parts(doc, ax, names, real) for ax in names}
    filters = [f for p in parts.values() for key in ("q", "g") for f in p[key].values()]
    sizes = {
        "OPERATORS": max(len(p["radii"]) for p in parts.values()),
        "FORWARD_OPERATORS": max([1] + [len(p["forward"]["radii"]) for p in parts.values() if "forward" in p]),
        "INPUTS": max([1] + [len(f["b"]) - 1 for f in filters if "sos" not in f]),
        "OUTPUTS": max([1] + [len(f["a"]) - 1 for f in filters if "sos" not in f]),
        "SECTIONS": max([1] + [len(f["sos"]) // 5 for f in filters if "sos" in f]),
    }
    sample_time_s = float(doc["sample_time"])
    comment = _header_comment(doc, sha256, real, source, sample_time_s, parts)
    feedback = doc.get("feedback", True) is not False
    sizes["FEEDBACK"] = int(feedback)
    return {"piezo_controller.h": _header(comment, real, sizes, sample_time_s, sha256, names),
            "piezo_controller.c": _source(comment, real, parts, names)}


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
        f"Sample time: {sample_time_s!r} s; call piezo_controller_step_axes once per sample.",
        "Arithmetic: " + real + (" (every operation, arguments included)" if real == "float" else "") + ".",
        "Axes (index: name, operators, IMC controller order, internal model order, cross terms from):",
    ]
    for i, (ax, p) in enumerate(parts.items()):
        others = [o for o in p["q"] if o != ax]
        g_order = p["g"][ax]["order"] if ax in p["g"] else "none"
        lines.append(f"  {i}: {ax}, {len(p['radii'])}, {p['q'][ax]['order']}, {g_order}, "
                     f"{', '.join(others) if others else 'none'}")
    lines += [
        "",
        "Per axis, at every sample k (docs/realtime-loop.md; r, m, v in um, u in V):",
        "  1. read the sensor m_k (sampled before u_k is applied);",
        "  2. yhat_k = internal model from v_0 ... v_{k-1} (b[0] = 0), plus every cross internal",
        "     model of the axis, fed the v of its source axis, from samples up to k-1;",
        "  3. e_k = r_k - (m_k - yhat_k);  (every axis's e_k before any v_k)",
        "  4. v_k = IMC controller for input e_k, plus every cross IMC controller, fed the e_k of its",
        "     source axis;",
        "  5. p_i = max(v_k - radius_i, min(v_k + radius_i, p_i)),",
        "     u_k = clip(offset + sum_i weight_i * p_i, u_min, u_max);",
        "  6. apply u_k, held until sample k+1.",
        "Version 3, feedback false (PIEZO_CONTROLLER_FEEDBACK 0): no sensor, lines 1-3 skipped, e_k = r_k.",
        "Version 3, an axis with a reference slew rate rho (slew_step = rho T > 0): where r_k is read, the",
        "  followed reference r'_k = r'_{k-1} + clip(r_k - r'_{k-1}, -rho T, rho T) is read, from",
        "  r'_{-1} = m_0 (the first sensor reading; 0 with feedback false).",
        "Version 3, an axis with a forward model (the hysteresis model the compensator inverts): every",
        "  internal model fed by the axis takes w_k = forward(u_k) of the applied, clipped u_k instead of",
        "  v_k, and when u_k was clipped the compensator's operators move with w_k instead of v_k.",
        "Transfer functions: a[0] x_k + a[1] x_{k-1} + ... = b[0] e_k + b[1] e_{k-1} + ..., a[0] = 1;",
        "or (version 3) second-order sections in cascade, transposed direct form II, b0 b1 b2 a1 a2 each.",
        "Inputs must be finite: a NaN stays in the filter states until piezo_controller_reset.",
        "No malloc, no recursion, no library call; the state is one plain struct.",
    ]
    return "/*\n" + "\n".join((" * " + s).rstrip() for s in lines) + "\n */\n"


def _header(comment: str, real: str, sizes: dict, sample_time_s: float, sha256: str, names: list) -> str:
    feedback = sizes.pop("FEEDBACK", 1)
    defines = "\n".join(f"#define PIEZO_CONTROLLER_MAX_{k} {v}" for k, v in sizes.items())
    defines += ("\n\n/* 1: the IMC loop with a sensor; 0: feedforward only (version 3): m is not read, e = r. */"
                f"\n#define PIEZO_CONTROLLER_FEEDBACK {feedback}")
    axes = "\n".join(f"#define PIEZO_CONTROLLER_AXIS_{ax} {i}" for i, ax in enumerate(names))
    legacy = ""
    if sorted(names) == ["y", "z"]:
        legacy = f"""
/* The paper's two-axis signature (the same step): references, sensor readings, voltages by name. */
void piezo_controller_step(piezo_controller_state_t *s, {real} r_y, {real} r_z, {real} m_y, {real} m_z,
                           {real} *u_y, {real} *u_z);
"""
    return f"""{comment}
#ifndef PIEZO_CONTROLLER_H
#define PIEZO_CONTROLLER_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {{
#endif

/* The arithmetic type of this build: the arguments of piezo_controller_step_axes have this type. */
typedef {real} piezo_controller_real_t;

#define PIEZO_CONTROLLER_SAMPLE_TIME_S {"%.17g" % sample_time_s}
#define PIEZO_CONTROLLER_SHA256 "{sha256}"   /* of the normalised CONTROLLER.json */
#define PIEZO_CONTROLLER_GENERATOR "piezo-ident {__version__}"
#define PIEZO_CONTROLLER_USES_FLOAT {1 if real == "float" else 0}

/* The axes: the index of each in the arrays r, m, u of piezo_controller_step_axes. */
#define PIEZO_CONTROLLER_N_AXES {len(names)}
{axes}

/* Array sizes of the state (the largest over the filters, at least 1). */
{defines}

/* The state of one filter between two samples. */
typedef struct {{
    {real} x[PIEZO_CONTROLLER_MAX_INPUTS];      /* direct form: past inputs x_{{k-1}}, x_{{k-2}}, ... */
    {real} y[PIEZO_CONTROLLER_MAX_OUTPUTS];     /* direct form: past outputs */
    {real} w[PIEZO_CONTROLLER_MAX_SECTIONS][2]; /* sections: the two states of each */
}} piezo_controller_filter_state_t;

/* The state of one axis: its compensator and the filters of its row, by source axis. */
typedef struct {{
    {real} p[PIEZO_CONTROLLER_MAX_OPERATORS];                /* play-operator states p_i after the last sample */
    {real} pf[PIEZO_CONTROLLER_MAX_FORWARD_OPERATORS];       /* version 3: the forward model's play states */
    {real} r_followed;                                       /* version 3: r'_{{k-1}} (reference slew) */
    int r_started;                                           /* 0 until the first sample after a reset */
    piezo_controller_filter_state_t q[PIEZO_CONTROLLER_N_AXES]; /* IMC controllers (own at the axis's index) */
    piezo_controller_filter_state_t g[PIEZO_CONTROLLER_N_AXES]; /* internal models (own at the axis's index) */
}} piezo_controller_axis_state_t;

/* The whole controller state: allocate one (static or on the stack), reset it once, then step it. */
typedef struct {{
    piezo_controller_axis_state_t axis[PIEZO_CONTROLLER_N_AXES];
}} piezo_controller_state_t;

/* Put the state where the controller starts: operator initial states, zero filter states. */
void piezo_controller_reset(piezo_controller_state_t *s);

/* One sample of every axis: references r (um) and sensor readings m (um, read before the new voltage is
 * applied) in, voltages u (V) out, indexed by PIEZO_CONTROLLER_AXIS_<name>. Call once per
 * PIEZO_CONTROLLER_SAMPLE_TIME_S. */
void piezo_controller_step_axes(piezo_controller_state_t *s, const {real} r[PIEZO_CONTROLLER_N_AXES],
                                const {real} m[PIEZO_CONTROLLER_N_AXES], {real} u[PIEZO_CONTROLLER_N_AXES]);
{legacy}
#ifdef __cplusplus
}}
#endif

#endif /* PIEZO_CONTROLLER_H */
"""


def _source(comment: str, real: str, parts: dict, names: list) -> str:
    fl = "float" if real == "float" else "double"
    zero = _literal(0.0, fl)
    arrays, filters, axes = [], [], []
    taken: set = set()

    def array(name: str, values) -> str:
        if name in taken:
            raise ModelError(f"the C names of two axes collide ({name}); rename an axis")
        taken.add(name)
        arrays.append(_array(name, values, fl, real))
        return name

    for ax in names:
        p = parts[ax]
        for key in ("radii", "weights", "initial_state"):
            array(f"{ax}_{key}", p[key])
        fwd = p.get("forward")
        if fwd is not None:
            for key in ("radii", "weights", "initial_state"):
                array(f"{ax}_forward_{key}", fwd[key])
            fwd_init = (f"{len(fwd['radii'])}, {ax}_forward_radii, {ax}_forward_weights, {ax}_forward_initial_state, "
                        f"{_literal(fwd['offset'], fl)},")
        else:
            fwd_init = f"0, NULL, NULL, NULL, {zero},"
        refs = {}
        for kind in ("q", "g"):
            for o, f in p[kind].items():
                stem = f"{ax}_" if o == ax else f"{ax}_from_{o}_"
                fname = f"{stem}{kind}"
                if "sos" in f:
                    init = f"0, NULL, 0, NULL, {len(f['sos']) // 5}, {array(f'{stem}sos_{kind}', f['sos'])}"
                else:
                    init = (f"{len(f['b'])}, {array(f'{stem}b_{kind}', f['b'])}, "
                            f"{len(f['a'])}, {array(f'{stem}a_{kind}', f['a'])}, 0, NULL")
                filters.append(f"static const filter_t {fname}_filter = {{{init}}};\n")
                refs[kind, o] = f"&{fname}_filter"
        row = {kind: ", ".join(refs.get((kind, o), "NULL") for o in names) for kind in ("q", "g")}
        axes.append(f"""    {{ /* {ax} */
        {len(p["radii"])}, {ax}_radii, {ax}_weights, {ax}_initial_state,
        {_literal(p["offset"], fl)}, {_literal(p["u_min"], fl)}, {_literal(p["u_max"], fl)},
        {fwd_init}
        {_literal(p["slew_step"], fl)},
        {{{row["q"]}}},
        {{{row["g"]}}}
    }}""")
    legacy = _LEGACY if sorted(names) == ["y", "z"] else ""
    body = f"""{comment}
#include "piezo_controller.h"

#define N_AXES PIEZO_CONTROLLER_N_AXES

/* A filter: a direct form (a[0] = 1) when n_sections is 0, else second-order sections b0 b1 b2 a1 a2. */
typedef struct {{
    size_t nb; const REAL *b; size_t na; const REAL *a;
    size_t n_sections; const REAL *sos;
}} filter_t;

/* The parameters of one axis: compensator, limits, and its row of the table of filters by source axis
 * (NULL: no term; the axis's own at its own index). */
typedef struct {{
    size_t n_operators;
    const REAL *radii;          /* compensator play-operator radii (um) */
    const REAL *weights;        /* compensator weights (V/um) */
    const REAL *initial_state;  /* operator states before the first sample (um) */
    REAL offset;                /* compensator offset (V) */
    REAL u_min, u_max;          /* voltage limits (V) */
    size_t n_forward;           /* version 3: the forward model (V to um; 0 operators: none) */
    const REAL *forward_radii, *forward_weights, *forward_initial_state;
    REAL forward_offset;
    REAL slew_step;             /* version 3: rho T (um per sample) of the followed reference; 0: r' = r */
    const filter_t *q[N_AXES];  /* IMC controllers: input e of the source axis, added to v */
    const filter_t *g[N_AXES];  /* internal models: input v of the source axis, added to yhat (b[0] = 0) */
}} axis_params_t;

{"".join(arrays)}
{"".join(filters)}
static const axis_params_t params[N_AXES] = {{
{("," + chr(10)).join(axes)}
}};
"""
    return (body + _CODE + legacy).replace("REAL", real).replace("ZERO", zero)


# The loop itself, the same for every controller (REAL and ZERO are substituted).
_CODE = """
/* Shift a history by one sample: h[0] becomes x, the oldest value drops out. */
static void push(REAL *h, size_t n, REAL x)
{
    size_t i;
    if (n == 0) {
        return;
    }
    for (i = n - 1; i > 0; --i) {
        h[i] = h[i - 1];
    }
    h[0] = x;
}

/* The output at k of a filter for the input x (the state is not changed). */
static REAL filter_output(const filter_t *F, const piezo_controller_filter_state_t *S, REAL x)
{
    size_t i;
    if (F->n_sections == 0) {
        REAL acc = F->b[0] * x;
        for (i = 1; i < F->nb; ++i) {
            acc += F->b[i] * S->x[i - 1];
        }
        for (i = 1; i < F->na; ++i) {
            acc -= F->a[i] * S->y[i - 1];
        }
        return acc;
    }
    for (i = 0; i < F->n_sections; ++i) {
        const REAL *c = F->sos + 5 * i;
        x = c[0] * x + S->w[i][0];
    }
    return x;
}

/* The state moves on with the input x and the output y of this sample. */
static void filter_advance(const filter_t *F, piezo_controller_filter_state_t *S, REAL x, REAL y)
{
    size_t i;
    if (F->n_sections == 0) {
        push(S->x, F->nb - 1, x);
        push(S->y, F->na - 1, y);
        return;
    }
    for (i = 0; i < F->n_sections; ++i) {
        const REAL *c = F->sos + 5 * i;
        REAL out = c[0] * x + S->w[i][0];
        S->w[i][0] = c[1] * x - c[3] * out + S->w[i][1];
        S->w[i][1] = c[2] * x - c[4] * out;
        x = out;
    }
}

/* acc + sum_i weights_i p_i after moving the play operators p (radii) to x */
static REAL plays(size_t n, const REAL *radii, const REAL *weights, REAL *state, REAL x, REAL acc)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        REAL lo = x - radii[i];
        REAL hi = x + radii[i];
        REAL p = state[i];
        if (p < lo) {
            p = lo;
        } else if (p > hi) {
            p = hi;
        }
        state[i] = p;
        acc += weights[i] * p;
    }
    return acc;
}

/* Line 5: u_k = the compensator's play operators at v, weighted from the offset, clipped to the limits.
 * *w: the internal models' input, v; with a forward model (version 3) its output at u_k, and when u_k
 * was clipped the compensator's operators move with w instead of v (from their states before). */
static REAL compensate(const axis_params_t *P, piezo_controller_axis_state_t *S, REAL v, REAL *w)
{
    REAL before[PIEZO_CONTROLLER_MAX_OPERATORS];
    REAL u, uc;
    size_t i;
    for (i = 0; P->n_forward > 0 && i < P->n_operators; ++i) {
        before[i] = S->p[i];
    }
    u = plays(P->n_operators, P->radii, P->weights, S->p, v, P->offset);
    uc = u < P->u_min ? P->u_min : (u > P->u_max ? P->u_max : u);
    if (P->n_forward == 0) {
        *w = v;
        return uc;
    }
    *w = plays(P->n_forward, P->forward_radii, P->forward_weights, S->pf, uc, P->forward_offset);
    if (uc != u) {
        for (i = 0; i < P->n_operators; ++i) {
            S->p[i] = before[i];
        }
        (void)plays(P->n_operators, P->radii, P->weights, S->p, *w, ZERO);
    }
    return uc;
}

/* Version 3, a reference slew rate: r'_k = r_k within slew_step of r'_{k-1}, else r'_{k-1} +- slew_step. */
static REAL followed_reference(const axis_params_t *P, piezo_controller_axis_state_t *S, REAL r, REAL start)
{
    if (P->slew_step > ZERO) {
        if (!S->r_started) {    /* r'_{-1}: m_0 with a sensor, 0 feedforward only */
            S->r_followed = start;
            S->r_started = 1;
        }
        if (r > S->r_followed + P->slew_step) {
            r = S->r_followed + P->slew_step;
        } else if (r < S->r_followed - P->slew_step) {
            r = S->r_followed - P->slew_step;
        }
        S->r_followed = r;
    }
    return r;
}

static void filter_reset(piezo_controller_filter_state_t *S)
{
    size_t i;
    for (i = 0; i < PIEZO_CONTROLLER_MAX_INPUTS; ++i) {
        S->x[i] = ZERO;
    }
    for (i = 0; i < PIEZO_CONTROLLER_MAX_OUTPUTS; ++i) {
        S->y[i] = ZERO;
    }
    for (i = 0; i < PIEZO_CONTROLLER_MAX_SECTIONS; ++i) {
        S->w[i][0] = ZERO;
        S->w[i][1] = ZERO;
    }
}

void piezo_controller_reset(piezo_controller_state_t *s)
{
    size_t a, i;
    for (a = 0; a < N_AXES; ++a) {
        for (i = 0; i < PIEZO_CONTROLLER_MAX_OPERATORS; ++i) {
            s->axis[a].p[i] = i < params[a].n_operators ? params[a].initial_state[i] : ZERO;
        }
        for (i = 0; i < PIEZO_CONTROLLER_MAX_FORWARD_OPERATORS; ++i) {
            s->axis[a].pf[i] = i < params[a].n_forward ? params[a].forward_initial_state[i] : ZERO;
        }
        s->axis[a].r_followed = ZERO;
        s->axis[a].r_started = 0;
        for (i = 0; i < N_AXES; ++i) {
            filter_reset(&s->axis[a].q[i]);
            filter_reset(&s->axis[a].g[i]);
        }
    }
}

void piezo_controller_step_axes(piezo_controller_state_t *s, const REAL r[N_AXES], const REAL m[N_AXES],
                                REAL u[N_AXES])
{
    REAL e[N_AXES], v[N_AXES], w[N_AXES];
    size_t a, o;
#if PIEZO_CONTROLLER_FEEDBACK
    REAL g[N_AXES][N_AXES];

    /* 2.-3. the prediction (own internal model, then every cross one) and the error of every axis */
    for (a = 0; a < N_AXES; ++a) {
        const axis_params_t *P = &params[a];
        piezo_controller_axis_state_t *S = &s->axis[a];
        REAL yhat;
        g[a][a] = filter_output(P->g[a], &S->g[a], ZERO);
        yhat = g[a][a];
        for (o = 0; o < N_AXES; ++o) {
            if (o != a && P->g[o] != NULL) {
                g[a][o] = filter_output(P->g[o], &S->g[o], ZERO);
                yhat += g[a][o];
            }
        }
        e[a] = followed_reference(P, S, r[a], m[a]) - (m[a] - yhat);
    }
#else
    /* feedforward only: no sensor, lines 1-3 skipped */
    (void)m;
    for (a = 0; a < N_AXES; ++a) {
        e[a] = followed_reference(&params[a], &s->axis[a], r[a], ZERO);
    }
#endif
    /* 4.-5. v (own IMC controller, then every cross one) and the voltage of every axis */
    for (a = 0; a < N_AXES; ++a) {
        const axis_params_t *P = &params[a];
        piezo_controller_axis_state_t *S = &s->axis[a];
        REAL q = filter_output(P->q[a], &S->q[a], e[a]);
        filter_advance(P->q[a], &S->q[a], e[a], q);
        v[a] = q;
        for (o = 0; o < N_AXES; ++o) {
            if (o != a && P->q[o] != NULL) {
                q = filter_output(P->q[o], &S->q[o], e[o]);
                filter_advance(P->q[o], &S->q[o], e[o], q);
                v[a] += q;
            }
        }
        u[a] = compensate(P, S, v[a], &w[a]);
    }
#if PIEZO_CONTROLLER_FEEDBACK
    /* the internal models take this sample's w (v, or the forward model at u) */
    for (a = 0; a < N_AXES; ++a) {
        for (o = 0; o < N_AXES; ++o) {
            if (params[a].g[o] != NULL) {
                filter_advance(params[a].g[o], &s->axis[a].g[o], w[o], g[a][o]);
            }
        }
    }
#else
    (void)w;
#endif
}
"""

_LEGACY = """
void piezo_controller_step(piezo_controller_state_t *s, REAL r_y, REAL r_z, REAL m_y, REAL m_z,
                           REAL *u_y, REAL *u_z)
{
    REAL r[N_AXES], m[N_AXES], u[N_AXES];
    r[PIEZO_CONTROLLER_AXIS_y] = r_y;
    r[PIEZO_CONTROLLER_AXIS_z] = r_z;
    m[PIEZO_CONTROLLER_AXIS_y] = m_y;
    m[PIEZO_CONTROLLER_AXIS_z] = m_z;
    piezo_controller_step_axes(s, r, m, u);
    *u_y = u[PIEZO_CONTROLLER_AXIS_y];
    *u_z = u[PIEZO_CONTROLLER_AXIS_z];
}
"""
