"""One call from step recordings to the model-file section: :func:`fit_step_dynamics`."""

from __future__ import annotations

from dataclasses import dataclass

from piezo_ident.identify.dynamics.orders import candidates_text, choose_orders
from piezo_ident.identify.dynamics.stepfit import StepFit
from piezo_ident.identify.dynamics.text import fmt_root, poly_text
from piezo_ident.threads import one_blas_thread


@dataclass(frozen=True)
class DynamicsFitResult:
    """A fitted StepFit, its ``dynamics`` section of MODEL.json and the summary ``fit-dynamics`` prints.

    Attributes
    ----------
    fitter : StepFit
        Fitted (D(s) in ``fitter.dynamics_``, K in ``fitter.static_gain_``).
    section : dict
        The section (:meth:`StepFit.section` plus ``order_selection``, the candidates the orders were
        chosen from, and ``validation`` when it applies).
    summary : dict
        The short result summary (for ``--json``).
    """

    fitter: StepFit
    section: dict
    summary: dict

    def text(self, verbose: bool = False) -> str:
        """A tfest/compare-style summary (with the table of candidate orders when ``verbose``)."""
        return summary_text(self.fitter, self.section, verbose)


def fit_step_dynamics(data, *, n_zeros: int | None = None, n_poles: int | None = None, coupling: bool = False,
                      validate=None, delay: str = "auto") -> DynamicsFitResult:
    """Fit D(s) and K to step recordings and assemble the model-file section (the ``fit-dynamics`` command).

    Parameters
    ----------
    data : AxisData or list of AxisData (or the array forms of :meth:`StepFit.fit`)
    n_zeros, n_poles : int, optional
        Orders; those not given are chosen from the data, up to 6 poles, by the Bayesian information
        criterion checked against the sensor noise, a mode preferred to zeros on ties
        (:mod:`piezo_ident.identify.dynamics.orders`).  The paper's device comes out 2/2 (eq. 8).
    coupling : bool
        The data are a cross path (U_y -> z or U_z -> y); same order search.
    validate : AxisData or list, optional
        Other recordings; their metrics go to ``section['validation']``.
    delay : {'auto', 'fit', 'none'}
        The input delay: fitted when the data show a dead time and it pays for its parameter
        (``'auto'``), always (``'fit'``), never (``'none'``).

    Returns
    -------
    DynamicsFitResult

    Raises
    ------
    InputError, FitError
        As :meth:`StepFit.fit`.
    """
    with one_blas_thread():
        fitter, extra = choose_orders(data, n_zeros, n_poles, coupling, delay)
        section = fitter.section()
        section.update(extra, kind="step")
        if validate is not None:
            section["validation"] = fitter.validate(validate)
        summary = {
            "gain": fitter.dynamics_.gain,
            "zeros": section["zeros"], "poles": section["poles"],
            "static_gain": fitter.static_gain_, "static_gain_data": fitter.static_gain_data_,
            "fit_percent": fitter.metrics_.fit_percent, "residual_rms_um": fitter.metrics_.residual_rms_um,
            "uncertainty": section["uncertainty"], "noise_std_um": fitter.noise_std_um_,
            "quantum_um": fitter.quantum_um_, "sample_time": fitter.sample_time_s_,
            "n_steps": len(section["steps"]), "orders": section["orders"], "delay_s": fitter.delay_s_,
            "kind": "step",
        }
        if "validation" in section:
            summary["validation"] = {k: section["validation"][k] for k in ("fit_percent", "residual_rms_um", "static_gain")}
        if "order_selection" in section:
            summary["order_selection"] = section["order_selection"]
        return DynamicsFitResult(fitter, section, summary)


def summary_text(fitter: StepFit, section: dict, verbose: bool = False) -> str:
    """The few lines ``fit-dynamics`` prints: D(s), K, the roots with their std, fit and noise (and the candidates)."""
    f = fitter
    d = f.dynamics_
    lines = [f"D(s) = {d.gain:.6g} · " + poly_text(d.zeros) + " / " + poly_text(d.poles) + "   (D(0) = 1)"]
    lines.append(f"  static gain K = {f.static_gain_:.6g} ± {f.static_gain_std_:.2g} µm/V "
                 f"(from the data: {f.static_gain_data_:.6g} µm/V)")
    for kind, roots in (("zero", f.zeros_std_), ("pole", f.poles_std_)):
        for ru in roots:
            lines.append(f"  {kind} {fmt_root(ru.value):>22} rad/s  ± {ru.std_re:.3g} (re) ± {ru.std_im:.3g} (im)")
    lines.append(f"  gain {d.gain:.6g} ± {f.gain_std_:.3g}")
    if f.fit_delay:
        lines.append(f"  input delay {1e3 * f.delay_s_:.4g} ± {1e3 * f.delay_std_s_:.2g} ms "
                     f"({f.delay_s_ / f.sample_time_s_:.3g} samples)")
    m = f.metrics_
    lines.append(f"  fit {m.fit_percent:.2f} %, residual RMS {1000 * m.residual_rms_um:.3g} nm, "
                 f"{sum(len(s) for s in f.steps_)} step(s) in {len(f.sources_)} recording(s), "
                 f"sample time {f.sample_time_s_:g} s")
    lines.append(f"  sensor noise {1000 * f.noise_std_um_:.3g} nm, quantum {1000 * f.quantum_um_:.3g} nm")
    if "validation" in section:
        v = section["validation"]
        lines.append(f"  validation: fit {v['fit_percent']:.2f} %, residual RMS {1000 * v['residual_rms_um']:.3g} nm")
    sel = section.get("order_selection")
    if sel is not None and not sel.get("forced"):
        z, p = sel["chosen"]
        lines.append(f"  orders {z}/{p}{' with a delay' if sel.get('delay') else ''} chosen by BIC among "
                     f"{sum(1 for c in sel['candidates'] if 'error' not in c)} fitted candidates"
                     + ("" if verbose else " (--verbose lists them)"))
    if verbose and sel is not None:
        lines.append(candidates_text(sel))
    return "\n".join(lines)
