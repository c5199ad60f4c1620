"""C fragments both C99 writers share (version 1 in :mod:`.c`, version 2 in :mod:`.c_mimo`).

``REAL`` and ``ZERO`` are substituted by the writer (``double``/``float`` and the literal 0 of that type).
The compensator of line 5 (play operators, weighted sum from the offset, clip) and the two entry points are
the same for both versions; only the filters around them differ.
"""

from __future__ import annotations

from piezo_ident.export.c_literals import _literal

# The leading fields of axis_params_t: compensator, limits, Q(z) and G^(z) of the axis itself.
PARAMS_HEAD = """    size_t n_operators;
    const {real} *radii;          /* compensator play-operator radii (um) */
    const {real} *weights;        /* compensator weights (V/um) */
    const {real} *initial_state;  /* operator states before the first sample (um) */
    {real} offset;                /* compensator offset (V) */
    {real} u_min, u_max;          /* voltage limits (V) */
    size_t nb_q; const {real} *b_q; size_t na_q; const {real} *a_q;      /* IMC controller Q(z) */
    size_t nb_g; const {real} *b_g; size_t na_g; const {real} *a_g;      /* internal model G^(z) */"""

PUSH = """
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
"""

COMPENSATE = """
/* Line 5: u_k = the compensator's play operators at v, weighted from the offset, clipped to the limits. */
static REAL compensate(const axis_params_t *P, piezo_controller_axis_state_t *S, REAL v)
{
    REAL u = P->offset;
    size_t i;
    for (i = 0; i < P->n_operators; ++i) {
        REAL lo = v - P->radii[i];
        REAL hi = v + P->radii[i];
        REAL p = S->p[i];
        if (p < lo) {
            p = lo;
        } else if (p > hi) {
            p = hi;
        }
        S->p[i] = p;
        u += P->weights[i] * p;
    }
    if (u < P->u_min) {
        u = P->u_min;
    } else if (u > P->u_max) {
        u = P->u_max;
    }
    return u;
}
"""

RESET = """
void piezo_controller_reset(piezo_controller_state_t *s)
{
    axis_reset(&y_params, &s->y);
    axis_reset(&z_params, &s->z);
}
"""


def params_head(p: dict, ax: str, float_type: str) -> str:
    """The leading values of one axis's ``axis_params_t`` initialiser (the fields of :data:`PARAMS_HEAD`).

    Parameters
    ----------
    p : dict
        The axis's parts (:func:`piezo_ident.export.c._axis_parts`).
    ax : {'y', 'z'}
        The axis (the prefix of its arrays).
    float_type : {'double', 'float'}
        The type the literals are rounded to.

    Returns
    -------
    str
        Four lines, each ending with a comma.
    """
    return f"""    {len(p["radii"])}, {ax}_radii, {ax}_weights, {ax}_initial_state,
    {_literal(p["offset"], float_type)}, {_literal(p["u_min"], float_type)}, {_literal(p["u_max"], float_type)},
    {len(p["b_q"])}, {ax}_b_q, {len(p["a_q"])}, {ax}_a_q,
    {len(p["b_g"])}, {ax}_b_g, {len(p["a_g"])}, {ax}_a_g,"""
