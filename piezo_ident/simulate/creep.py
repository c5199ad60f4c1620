"""A simulated device with creep: each path's D(s) times the creep of its output axis, exactly."""

from __future__ import annotations

from dataclasses import replace

from piezo_ident.models.creep import Creep


def creeping_plant(plant, creep):
    """The plant with creep in series on every path into each axis: ``D(s) C(s) / C(0)``, hysteresis times ``C(0)``.

    Parameters
    ----------
    plant : piezo_ident.simulate.plant.Cantilever
        Any plant whose ``paths`` are ``{(input, output): PlantPath}``.
    creep : Creep, dict of Creep, or dict
        One creep for every axis, ``{axis: Creep}``, or a MODEL.json document (``axes.<axis>.creep``;
        axes without it are left as they are).

    Returns
    -------
    The same kind of plant.  The closed-loop kernel samples D(s) as a cascade of sections, so the slow
    pole-zero pairs run exactly there.
    """
    if isinstance(creep, Creep):
        per_axis = {o: creep for _, o in plant.paths}
    elif isinstance(creep, dict) and "axes" in creep:
        per_axis = {a: Creep.from_dict(sec["creep"]) for a, sec in creep["axes"].items() if sec.get("creep")}
    else:
        per_axis = dict(creep)
    paths = {}
    for (i, o), p in plant.paths.items():
        if o not in per_axis:
            paths[(i, o)] = p
            continue
        d, k = per_axis[o].with_dynamics(p.dynamics)
        h = replace(p.hysteresis, weights=p.hysteresis.weights * k, offset=p.hysteresis.offset * k)
        paths[(i, o)] = replace(p, hysteresis=h, dynamics=d)
    return replace(plant, paths=paths)
