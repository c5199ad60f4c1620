"""Creep that a step fit's D(s) took as slow pole-zero pairs: measured, and moved out of D(s) into the creep.

The step train's holds (0.3 s) show the fastest creep (time constants of 0.1 s to 1 s), and the step fit of
D(s) takes it as a pair of a real zero ``-z`` and a real pole ``-p`` slower than 10 rad/s with ``z > p``: a
first-order creep lag, ``1 + c / (1 + s / p)`` has its zero at ``-(1 + c) p``.  With D(0) = 1 such a pair holds
``z / p - 1`` of creep beyond D's fast response.  The model's linear part is D(s) C(s) either way, but the
creep fit then sees less creep than there is, and its lags and the pair compete.  :func:`without_slow_pairs`
writes D(s) without them (D(0) = 1 again), for the creep fit to take that creep on its own lags.
"""

from __future__ import annotations

import numpy as np

#: a zero or pole slower than this (rad/s) is creep-like (the step fit's limit, the creep grid's 0.1 s)
from piezo_ident.identify.dynamics.checks import CREEP_ROOT_RAD_S

MEANING = ("creep that the step fit of D(s) took as slow pole-zero pairs (zero, pole, rad/s) and the share of the "
           "step they hold beyond D's fast response")


def _roots(section: dict, key: str) -> list[complex] | None:
    try:
        return [complex(*r) if isinstance(r, (list, tuple)) else complex(r) for r in section.get(key, [])]
    except TypeError:
        return None


def slow_pairs(section: dict | None) -> list[tuple[int, int]]:
    """Indices ``(zero, pole)`` in a dynamics section of its creep-like pairs, slowest with slowest."""
    if not isinstance(section, dict):
        return []
    zeros, poles = _roots(section, "zeros"), _roots(section, "poles")
    if zeros is None or poles is None:
        return []

    def slow(roots):
        idx = [i for i, r in enumerate(roots) if r.imag == 0 and r.real < 0 and -r.real < CREEP_ROOT_RAD_S]
        return sorted(idx, key=lambda i: -roots[i].real)

    return [(i, j) for i, j in zip(slow(zeros), slow(poles)) if -zeros[i].real > -poles[j].real]


def creep_in_dynamics(section: dict | None) -> dict | None:
    """The creep a dynamics section holds as slow pole-zero pairs (``pairs_rad_s``, ``share``), None without any.

    ``share`` is the product of the pairs' ``z / p`` less one: exact for D(s) C(s) of a creep whose lags are all
    slower than 10 rad/s (its zeros and poles are then the pairs), close when faster lags move the zeros.
    """
    pairs = slow_pairs(section)
    if not pairs:
        return None
    zeros, poles = _roots(section, "zeros"), _roots(section, "poles")
    zp = [(zeros[i].real, poles[j].real) for i, j in pairs]
    return {"pairs_rad_s": [[z, p] for z, p in zp], "share": float(np.prod([z / p for z, p in zp]) - 1.0),
            "meaning": MEANING}


def without_slow_pairs(section: dict) -> dict | None:
    """The dynamics section with its creep-like pairs removed (D(0) = 1 kept), None when it has none.

    The gain is rescaled, the orders lowered, the roots' standard deviations and joint covariance kept for the
    roots that stay (re-indexed); ``creep_pairs_moved`` records what was taken out.  The step fit's metrics
    stay those of the D(s) it fitted (with the pairs).
    """
    from piezo_ident.models.dynamics import Dynamics

    pairs = slow_pairs(section)
    if not pairs:
        return None
    info = creep_in_dynamics(section)
    d = Dynamics.from_dict(section)
    gone_z, gone_p = {i for i, _ in pairs}, {j for _, j in pairs}
    keep_z = [i for i in range(d.zeros.size) if i not in gone_z]
    keep_p = [j for j in range(d.poles.size) if j not in gone_p]
    gain = d.gain * float(np.prod([section["zeros"][i][0] / section["poles"][j][0] for i, j in pairs]))
    new_d = Dynamics(zeros=d.zeros[keep_z], poles=d.poles[keep_p], gain=gain, delay_s=d.delay_s)
    out = dict(section)
    out.update({k: v for k, v in new_d.to_dict().items() if k in ("gain", "zeros", "poles", "num", "den")})
    if isinstance(section.get("orders"), dict):
        out["orders"] = {"zeros": len(keep_z), "poles": len(keep_p)}
    unc = section.get("uncertainty")
    if isinstance(unc, dict):
        unc = dict(unc)
        for key, keep in (("zeros_std", keep_z), ("poles_std", keep_p)):
            if isinstance(unc.get(key), list) and len(unc[key]) == (d.zeros.size if key == "zeros_std" else d.poles.size):
                unc[key] = [unc[key][i] for i in keep]
        cov = unc.get("covariance")
        if isinstance(cov, dict) and isinstance(cov.get("parameters"), list):
            new_index = {"zero": {old: new for new, old in enumerate(keep_z)},
                         "pole": {old: new for new, old in enumerate(keep_p)}}
            rows, labels = [], []
            for k, lab in enumerate(cov["parameters"]):
                if isinstance(lab, list) and len(lab) == 3 and lab[0] in new_index:
                    if lab[1] in new_index[lab[0]]:
                        rows.append(k)
                        labels.append([lab[0], new_index[lab[0]][lab[1]], lab[2]])
                else:
                    rows, labels = None, None
                    break
            if rows is None:
                unc.pop("covariance")
            else:
                m = np.asarray(cov.get("matrix"), dtype=float)
                unc["covariance"] = dict(cov, parameters=labels, matrix=m[np.ix_(rows, rows)].tolist())
        out["uncertainty"] = unc
    out["creep_pairs_moved"] = dict(info, meaning="slow pole-zero pairs of the step fit moved into the axis's "
                                                  "creep (its lags fitted them from the holds); " + MEANING)
    return out
