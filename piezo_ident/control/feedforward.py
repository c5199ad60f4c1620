"""Feedforward only (no sensor): per axis ``v_k`` = a filter of the reference ``r_k``, then the compensator.

The filter is the IMC design's ``Q(z)`` (the minimum-phase part of D(s) inverted behind the settling-time
filter: the output follows the filtered reference) in cascade with the exact inverse ``1 / C(z)`` of the
axis's creep (:mod:`piezo_ident.models.creep`), all as second-order sections: the creep inverse has poles
within 2e-6 of z = 1 at 0.2 ms, which one polynomial in z^-1 does not survive.  The controller document is
contract version 3 with ``"feedback": false``: steps 1-3 of the loop are skipped, ``e_k = r_k``, and there
is no internal model.

Without feedback nothing corrects a model error: the creep is compensated as well as it was identified,
and a drift of the device is not compensated at all (docs/creep.md).
"""

from __future__ import annotations


import numpy as np

from piezo_ident.errors import ModelError
from piezo_ident.models.creep import Creep


def design_feedforward(model: dict, settling_time_s: float, *, sample_time_s: float | None = None,
                       axes=None, settling_band: float = 0.05):
    """The feedforward-only controller of a model: ``Q(z)`` of the full IMC design and the creep inverse.

    Parameters
    ----------
    model : dict
        A MODEL.json document; ``axes.<axis>.creep`` where identified (none: the filter is ``Q(z)`` alone).
    settling_time_s : float
        Settling time of the reference filter, s.
    sample_time_s : float, optional
        Defaults to the model's.
    axes : sequence of str, optional
        Default: every axis of the model.
    settling_band : float

    Returns
    -------
    piezo_ident.control.controller.Controller
        ``feedback=False`` (version 3): per axis the compensator, the limits and ``imc_controller`` in
        sections; no internal model, no cross terms (nothing measures the coupling to cancel).

    Raises
    ------
    ModelError
        An axis without hysteresis or dynamics, a creep section that is not valid, an unstable filter.
    """
    from dataclasses import replace

    from piezo_ident.control.discrete import DiscreteTF, for_target, series
    from piezo_ident.control.imc.synthesis import synthesize_controller

    kw = {} if axes is None else {"axes": tuple(axes)}
    synth = synthesize_controller(model, settling_time_s, sample_time_s=sample_time_s, design="full",
                                  settling_band=settling_band, decouple="off", **kw)
    ctrl = synth.controller
    ts = float(ctrl.sample_time_s)
    out = {}
    for a, ax in ctrl.axes.items():
        q = ax.imc_controller
        sec = model["axes"][a].get("creep")
        if sec:
            q = series(DiscreteTF.from_sos(_as_sos(q) if q.sos is None else q.sos),
                       DiscreteTF.from_sos(Creep.from_dict(sec).inverse_sos(ts)))
        q = for_target(q)
        if not q.is_stable():
            raise ModelError(f"axis {a}: the feedforward filter has a pole on or outside the unit circle")
        out[a] = replace(ax, imc_controller=q, internal_model=None, cross={})
    return replace(ctrl, axes=out, feedback=False)


def with_creep(controller, model: dict):
    """The IMC controller with each axis's creep in its internal model, and its inverse in front of ``Q``.

    With the creep ``C_a`` of axis ``a`` in series on everything that reaches its output, every internal model
    into ``a`` (its own and each ``cross`` term) becomes ``C_a(z) Ĝ(z)`` and every ``Q`` fed by ``e_a`` (axis
    ``a``'s own ``imc_controller`` and the ``cross.a`` terms of the other axes) ``Q(z) / C_a(z)``: the nominal
    loop ``Q Ĝ`` is the same, and on a device that creeps as modelled the internal model cancels the creep
    exactly.  All of it in sections (contract version 3: the creep's poles lie within 2e-6 of z = 1).

    Parameters
    ----------
    controller : piezo_ident.control.controller.Controller
    model : dict
        The MODEL.json document; axes without ``creep`` are left as they are.

    Returns
    -------
    Controller
    """
    from dataclasses import replace

    from piezo_ident.control.discrete import DiscreteTF, series

    ts = float(controller.sample_time_s)
    creep = {a: Creep.from_dict(model["axes"][a]["creep"]) for a in controller.axes
             if model.get("axes", {}).get(a, {}).get("creep")}
    if not creep:
        return controller
    def causal(tf: DiscreteTF) -> DiscreteTF:
        # an internal model's b[0] = 0 as a section of its own (z^-1), the rest factored: sections that stay
        # strictly causal to the bit (factoring b with its leading zero can round it away)
        if tf.sos is not None or tf.b[0] != 0.0:
            return tf
        rest = DiscreteTF(tf.b[1:], tf.a)
        return series(DiscreteTF.from_sos([[0.0, 1.0, 0.0, 1.0, 0.0, 0.0]]), DiscreteTF.from_sos(_as_sos(rest)))

    c = {a: DiscreteTF.from_sos(cr.sos(ts)) for a, cr in creep.items()}
    ci = {a: DiscreteTF.from_sos(cr.inverse_sos(ts)) for a, cr in creep.items()}
    axes = {}
    for a, ax in controller.axes.items():
        im = series(c[a], causal(ax.internal_model)) if a in c else ax.internal_model
        q = series(ax.imc_controller, ci[a]) if a in ci else ax.imc_controller
        cross = {}
        for o, term in ax.cross.items():
            cross[o] = replace(term, internal_model=(series(c[a], causal(term.internal_model)) if a in c
                                                    else term.internal_model),
                               imc_controller=series(term.imc_controller, ci[o]) if o in ci else term.imc_controller)
        axes[a] = replace(ax, internal_model=im, imc_controller=q, cross=cross)
    return replace(controller, axes=axes)


def _as_sos(tf) -> np.ndarray:
    """Sections of a polynomial filter (:func:`scipy.signal.tf2sos`, b and a padded to one length)."""
    from scipy.signal import tf2sos

    size = max(tf.b.size, tf.a.size)
    return np.asarray(tf2sos(np.pad(tf.b, (0, size - tf.b.size)), np.pad(tf.a, (0, size - tf.a.size))), float)
