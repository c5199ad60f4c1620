"""An independent plain-Python closed loop (contract section 3 six lines + the plant of N axes), for the tests.

Both versions of the contract: with cross terms (version 2) the errors of every axis are formed before
any v, and every filter keeps its own output history.

Nothing here uses the project's kernels or discretisation: the play operators are
per-sample max/min, the ZOH is computed with a matrix exponential of a companion
realisation written here, and the controller follows the contract text literally.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm


def zoh_companion(num, den, ts):
    """Controllable-canonical realisation of num/den (descending powers of s), ZOH-sampled."""
    den0 = float(den[0])
    den = np.asarray(den, float) / den0
    num = np.asarray(num, float) / den0
    n = den.size - 1
    num = np.concatenate([np.zeros(n + 1 - num.size), num])
    d = num[0]
    # strictly proper part: num - d*den
    sp = num - d * den  # sp[0] == 0
    a = np.zeros((n, n))
    a[0, :] = -den[1:]
    a[1:, :-1] = np.eye(n - 1)
    b = np.zeros(n)
    b[0] = 1.0
    c = sp[1:].copy()
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = a * ts
    m[:n, n] = b * ts
    e = expm(m)
    return e[:n, :n], e[:n, n], c, d


def play_step(state, radii, v):
    out = []
    for s, r in zip(state, radii):
        out.append(max(v - r, min(v + r, s)))
    return out


def reference_loop(plant, ctrl, r, dist, noise, quantum):
    """Per-sample reference of the closed loop of N axes; r, dist, noise of shape (N, n_axes) (plant axis order)."""
    axes = tuple(plant.axes)
    na = len(axes)
    n = r.shape[0]
    ts = plant.sample_time_s
    plant_limits = [plant.limits(a) for a in axes]    # each input axis's amplifier
    paths = []
    for (i, o), path in plant.paths.items():
        h = path.hysteresis
        a, b, c, d = zoh_companion(path.dynamics.num, path.dynamics.den, ts)
        h_rest = h.offset + sum(w * s for w, s in zip(h.weights, h.initial_state))
        x = np.linalg.solve(np.eye(b.size) - a, b * h_rest)
        paths.append(dict(i=axes.index(i), o=axes.index(o), h=h, a=a, b=b, c=c, d=d, x=x,
                          p=list(h.initial_state), hprev=h_rest))
    cs = [ctrl.axes[ax] for ax in axes]
    cstate = [list(c.compensator.initial_state) for c in cs]
    u_rest = [rest_voltage(c) for c in cs]
    M = np.zeros((n, na)); Y = np.zeros((n, na)); V = np.zeros((n, na)); U = np.zeros((n, na))
    YH = np.zeros((n, na)); E = np.zeros((n, na))
    # every filter's own output history (version 2: yhat and v are sums of filters), keyed (axis, source axis)
    GO = {}; QO = {}
    for a_ in range(na):
        GO[a_, a_] = np.zeros(n); QO[a_, a_] = np.zeros(n)
        for o_name in cs[a_].cross:
            GO[a_, axes.index(o_name)] = np.zeros(n); QO[a_, axes.index(o_name)] = np.zeros(n)

    def terms(a_):
        """(source axis index, imc_controller, internal_model) of axis a_: its own first, then cross in axis order."""
        out = [(a_, cs[a_].imc_controller, cs[a_].internal_model)]
        for o_ in range(na):
            t = cs[a_].cross.get(axes[o_])
            if o_ != a_ and t is not None:
                out.append((o_, t.imc_controller, t.internal_model))
        return out

    def filt(tf, x, y, k):
        acc = 0.0
        for j in range(len(tf.b)):
            acc += tf.b[j] * (x[k - j] if k - j >= 0 else 0.0)
        for j in range(1, len(tf.a)):
            acc -= tf.a[j] * (y[k - j] if k - j >= 0 else 0.0)
        return acc

    for k in range(n):
        for ax in range(na):
            y = dist[k, ax]
            for p in paths:
                if p["o"] == ax:
                    y += float(p["c"] @ p["x"]) + p["d"] * p["hprev"]
            Y[k, ax] = y
            m = y + noise[k, ax]
            if quantum > 0:
                m = np.round(m / quantum) * quantum
            M[k, ax] = m
        for ax in range(na):       # lines 2-3 of every axis first
            yh = 0.0
            for o_, _, g in terms(ax):
                GO[ax, o_][k] = filt(g, V[:, o_], GO[ax, o_], k)   # b[0] == 0: V[k] is not used
                yh += GO[ax, o_][k]
            YH[k, ax] = yh
            E[k, ax] = r[k, ax] - (M[k, ax] - yh)
        for ax in range(na):
            c = cs[ax]
            v = 0.0
            for o_, q, _ in terms(ax):
                QO[ax, o_][k] = filt(q, E[:, o_], QO[ax, o_], k)
                v += QO[ax, o_][k]
            V[k, ax] = v
            cstate[ax] = play_step(cstate[ax], c.compensator.radii, v)
            u = c.compensator.offset + sum(w * s for w, s in zip(c.compensator.weights, cstate[ax]))
            lo, hi = c.voltage_limits_v
            U[k, ax] = min(hi, max(lo, u))
        for p in paths:
            dl = p["h"].delay_samples
            uin = U[k - dl, p["i"]] if k >= dl else u_rest[p["i"]]
            lo_p, hi_p = plant_limits[p["i"]]
            uin = min(hi_p, max(lo_p, uin))
            p["p"] = play_step(p["p"], p["h"].radii, uin)
            h = p["h"].offset + sum(w * s for w, s in zip(p["h"].weights, p["p"]))
            p["x"] = p["a"] @ p["x"] + p["b"] * h
            p["hprev"] = h
    return dict(m=M, y_true=Y, v=V, u=U, yhat=YH, e=E)


def rest_voltage(c):
    """The voltage the loop applies at rest (before k = 0, v = 0): the compensator at 0, clipped."""
    comp = c.compensator
    u = comp.offset + sum(w * max(-r, min(r, s)) for w, r, s in zip(comp.weights, comp.radii, comp.initial_state))
    lo, hi = c.voltage_limits_v
    return min(hi, max(lo, u))


def reference_loop_fine(plant, ctrl, r, dist, noise, quantum, fine: int = 40):
    """The closed loop with every path's ``D(s) exp(-s delay_s)`` simulated ``fine`` times finer than the loop.

    Independent of the project's sampling of a delay: each path is a modal realisation (partial fractions of
    ``num/den``, distinct poles: ``x_i' = p_i x_i + u``, ``y = sum r_i x_i + k u``, exact ZOH per pole), which
    stays accurate over the many fine steps where a companion form of six poles drifts; the residues come from
    the roots directly; its input over a fine step is the hysteresis output of the loop sample the delayed time
    falls in (``delay_s`` must be a whole number of fine steps), so the delay, whole samples and fraction, is
    exact.  The sensor reads the left limit ``y(kT-)``: ``C x(kT) + D`` times the input of the last fine step.
    """
    axes = ("y", "z")
    n = r.shape[0]
    ts = plant.sample_time_s
    plant_limits = [plant.limits(a) for a in axes]    # each input axis's amplifier
    paths = []
    for (i, o), path in plant.paths.items():
        h = path.hysteresis
        dyn = path.dynamics
        poles = dyn.poles
        # residues r_i = k prod(p_i - z) / prod_{j != i}(p_i - p_j), from the roots themselves
        res = np.array([dyn.gain * np.prod(pi - dyn.zeros) / np.prod([pi - pj for j, pj in enumerate(poles) if j != i_])
                        for i_, pi in enumerate(poles)])
        direct = [dyn.gain] if dyn.zeros.size == poles.size else []
        step = ts / fine
        a = np.diag(np.exp(poles * step))
        b = (np.exp(poles * step) - 1.0) / poles
        c = res
        d = float(np.real(direct[0])) if len(direct) else 0.0
        shift = path.dynamics.delay_s / ts * fine
        assert abs(shift - round(shift)) < 1e-6, "the delay must be a whole number of fine steps"
        h_rest = h.offset + sum(w * s for w, s in zip(h.weights, h.initial_state))
        x = np.linalg.solve(np.eye(b.size) - a, b * h_rest)
        paths.append(dict(i=axes.index(i), o=axes.index(o), h=h, a=a, b=b, c=c, d=d, x=x, shift=int(round(shift)),
                          p=list(h.initial_state), rest=h_rest, H=[]))

    def held(p, j):                 # the path's input over fine step j (global fine index)
        k = (j - p["shift"]) // fine
        return p["H"][k] if k >= 0 else p["rest"]

    cs = [ctrl.axes[ax] for ax in axes]
    cstate = [list(c.compensator.initial_state) for c in cs]
    u_rest = [rest_voltage(c) for c in cs]
    M = np.zeros((n, 2)); Y = np.zeros((n, 2)); V = np.zeros((n, 2)); U = np.zeros((n, 2))
    YH = np.zeros((n, 2)); E = np.zeros((n, 2))
    for k in range(n):
        for p in paths:             # the interval [(k-1)T, kT): inputs of samples up to k-1 only
            if k > 0:
                for j in range((k - 1) * fine, k * fine):
                    p["x"] = p["a"] @ p["x"] + p["b"] * held(p, j)
        for ax in range(2):
            y = dist[k, ax]
            for p in paths:
                if p["o"] == ax:
                    y += float(np.real(p["c"] @ p["x"])) + p["d"] * held(p, k * fine - 1)
            Y[k, ax] = y
            m = y + noise[k, ax]
            if quantum > 0:
                m = np.round(m / quantum) * quantum
            M[k, ax] = m
        for ax in range(2):
            c = cs[ax]
            gb, ga = c.internal_model.b, c.internal_model.a
            qb, qa = c.imc_controller.b, c.imc_controller.a
            yh = sum(gb[j] * V[k - j, ax] for j in range(1, len(gb)) if k - j >= 0)
            yh -= sum(ga[j] * YH[k - j, ax] for j in range(1, len(ga)) if k - j >= 0)
            YH[k, ax] = yh
            e = r[k, ax] - (M[k, ax] - yh)
            E[k, ax] = e
            v = sum(qb[j] * E[k - j, ax] for j in range(len(qb)) if k - j >= 0)
            v -= sum(qa[j] * V[k - j, ax] for j in range(1, len(qa)) if k - j >= 0)
            V[k, ax] = v
            cstate[ax] = play_step(cstate[ax], c.compensator.radii, v)
            u = c.compensator.offset + sum(w * s for w, s in zip(c.compensator.weights, cstate[ax]))
            lo, hi = c.voltage_limits_v
            U[k, ax] = min(hi, max(lo, u))
        for p in paths:
            dl = p["h"].delay_samples
            uin = U[k - dl, p["i"]] if k >= dl else u_rest[p["i"]]
            lo_p, hi_p = plant_limits[p["i"]]
            uin = min(hi_p, max(lo_p, uin))
            p["p"] = play_step(p["p"], p["h"].radii, uin)
            p["H"].append(p["h"].offset + sum(w * s for w, s in zip(p["h"].weights, p["p"])))
    return dict(m=M, y_true=Y, v=V, u=U, yhat=YH, e=E)


def reference_replay(doc, r, m):
    """The contract's six lines (section 3, versions 1-3) on a CONTROLLER.json document of N axes, open loop.

    Written from the contract text alone, on the JSON lists: per axis a, line 2 is the output of a's
    internal_model (input v_a) plus that of every cross.o.internal_model (input v_o), line 4 the output of
    a's imc_controller (input e_a) plus that of every cross.o.imc_controller (input e_o), summed in the
    order of r's axes; every filter keeps its own output history; every e_k is formed before any v_k.
    Version 3: an axis with ``forward`` feeds its internal models (own and cross, wherever they take its v)
    w_k = forward(U_k) of the applied, clipped U_k, and when U_k was clipped its compensator's play
    operators move from their states at k-1 with w_k instead of v_k; an axis with ``reference_slew`` (rho)
    reads r'_k = r'_{k-1} + clip(r_k - r'_{k-1}, -rho T, rho T), r'_{-1} = m_0 (0 feedforward only), where
    it reads r_k.
    r, m: {axis: sequence}; returns {'u': {axis: array}, 'v': ..., 'w': ..., 'e': ..., 'yhat': ...}.
    """
    axes = list(r)
    n = len(r[axes[0]])

    def tf(d):
        if "sos" in d:                                  # version 3: sections, kept as (None, rows)
            return None, [[float(x) for x in row] for row in d["sos"]]
        return [float(x) for x in d["b"]], [float(x) for x in d["a"]]

    filt = {}   # (axis, name) -> (b, a, input signal name, input axis)
    for a in axes:
        ax = doc["axes"][a]
        if "internal_model" in ax:
            filt[(a, "G")] = tf(ax["internal_model"]) + ("w", a)     # version 3: w (v without forward)
        filt[(a, "Q")] = tf(ax["imc_controller"]) + ("e", a)
        for o, term in (ax.get("cross") or {}).items():
            if "internal_model" in term:
                filt[(a, "Gx", o)] = tf(term["internal_model"]) + ("w", o)
            filt[(a, "Qx", o)] = tf(term["imc_controller"]) + ("e", o)
    sig = {name: {a: [0.0] * n for a in axes} for name in ("v", "w", "e", "yhat", "u")}
    own = {key: [0.0] * n for key in filt}
    def initial(model):
        return [float(x) for x in (model.get("initial_state") or [0.0] * len(model["radii"]))]

    state = {a: initial(doc["axes"][a]["compensator"]) for a in axes}
    fstate = {a: initial(doc["axes"][a]["forward"]) for a in axes if "forward" in doc["axes"][a]}

    sec = {}   # key -> per section: (its input history, its output history), direct form I each

    def sections_output(key, k):
        _, rows, name, src = filt[key]
        if key not in sec:
            sec[key] = [([0.0] * n, [0.0] * n) for _ in rows]
        x = sig[name][src]
        # an internal model's input at k is not known yet: strictly causal, its b0 * x_k term is 0 anyway
        xk = x[k] if name == "e" else 0.0
        for (xin, yout), row in zip(sec[key], rows):
            xin[k] = xk
            acc = row[0] * xk
            for i in (1, 2):
                acc += row[i] * (xin[k - i] if k - i >= 0 else 0.0)
                acc -= row[3 + i] * (yout[k - i] if k - i >= 0 else 0.0)
            yout[k] = acc
            xk = acc
        return xk

    def sections_input(key, k):
        """An internal model in sections, once w_k is known: the cascade again with the true input (its
        output does not change: one section has b0 = 0)."""
        _, rows, name, src = filt[key]
        x = sig[name][src][k]
        for (xin, yout), row in zip(sec[key], rows):
            xin[k] = x
            acc = row[0] * x
            for i in (1, 2):
                acc += row[i] * (xin[k - i] if k - i >= 0 else 0.0)
                acc -= row[3 + i] * (yout[k - i] if k - i >= 0 else 0.0)
            yout[k] = acc
            x = acc

    def output(key, k):
        b, a_, name, src = filt[key]
        if b is None:
            return sections_output(key, k)
        x = sig[name][src]
        acc = b[0] * x[k] if name == "e" else 0.0      # the internal models are strictly causal: b[0] == 0
        for i in range(1, len(b)):
            acc += b[i] * (x[k - i] if k - i >= 0 else 0.0)
        for i in range(1, len(a_)):
            acc -= a_[i] * (own[key][k - i] if k - i >= 0 else 0.0)
        own[key][k] = acc
        return acc

    followed = {a: 0.0 for a in axes}                    # version 3, reference_slew: r'_{k-1}

    def reference(a, k):
        rho = doc["axes"][a].get("reference_slew")
        if rho is None:
            return float(r[a][k])
        if k == 0 and doc.get("feedback", True) is not False:
            followed[a] = float(m[a][0])                 # r'_{-1} = m_0: where the stage is as the loop starts
        step = float(rho) * float(doc["sample_time"])
        followed[a] += min(step, max(-step, float(r[a][k]) - followed[a]))
        return followed[a]

    for k in range(n):
        for a in axes:                                   # lines 1-3, every axis
            if doc.get("feedback", True) is False:      # version 3, feedforward only: e_k = r_k
                sig["yhat"][a][k] = 0.0
                sig["e"][a][k] = reference(a, k)
                continue
            yh = output((a, "G"), k)
            for o in axes:
                if (a, "Gx", o) in filt:
                    yh += output((a, "Gx", o), k)
            sig["yhat"][a][k] = yh
            sig["e"][a][k] = reference(a, k) - (float(m[a][k]) - yh)
        for a in axes:                                   # lines 4-5, every axis
            v = output((a, "Q"), k)
            for o in axes:
                if (a, "Qx", o) in filt:
                    v += output((a, "Qx", o), k)
            sig["v"][a][k] = v
            comp = doc["axes"][a]["compensator"]
            before = state[a]
            state[a] = play_step(state[a], comp["radii"], v)
            u = float(comp.get("offset", 0.0)) + sum(w * s for w, s in zip(comp["weights"], state[a]))
            lo, hi = doc["axes"][a]["voltage_limits"]
            sig["u"][a][k] = min(hi, max(lo, u))
            sig["w"][a][k] = v
            if a in fstate:                              # version 3: w_k = forward(U_k); clipped: p moves with w
                fwd = doc["axes"][a]["forward"]
                fstate[a] = play_step(fstate[a], fwd["radii"], sig["u"][a][k])
                w = float(fwd.get("offset", 0.0)) + sum(x * s for x, s in zip(fwd["weights"], fstate[a]))
                sig["w"][a][k] = w
                if not lo <= u <= hi:
                    state[a] = play_step(before, comp["radii"], w)
        for key, (b, _, name, _) in filt.items():        # internal models in sections take w_k
            if b is None and name == "w":
                sections_input(key, k)
    return {name: {a: np.array(sig[name][a]) for a in axes} for name in sig}
