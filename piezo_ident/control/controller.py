"""The controller (CONTROLLER.json, docs/realtime-loop.md): build, check, load, save, replay.

Per axis and per sample ``k`` the real-time target runs six lines:

1. read the sensor ``m_k`` (sampled before ``U_k`` is applied);
2. ``yhat_k`` = output of ``internal_model`` at ``k`` from ``v_0 ... v_{k-1}`` (``b[0] == 0``);
3. ``e_k = r_k - (m_k - yhat_k)``;
4. ``v_k`` = output of ``imc_controller`` for the input ``e_k``;
5. ``p_{i,k} = max(v_k - radii_i, min(v_k + radii_i, p_{i,k-1}))``, ``p_{i,-1} = initial_state_i``;
   ``U_k = clip(offset + sum_i weights_i p_{i,k}, voltage_limits)``;
6. apply ``U_k``, held until ``k + 1``.

Axes are named by the user (one or more, ``[A-Za-z][A-Za-z0-9_]*``).  Version 2 (an N x N IMC): an axis
``a`` may carry ``cross`` terms keyed by any other axis ``o`` (:class:`CrossTerm`): line 2 adds the output
of every ``cross.o.internal_model`` (input ``v_o``, strictly causal) to ``yhat_a``, line 4 adds the output
of every ``cross.o.imc_controller`` (input ``e_o``) to ``v_a``, and every axis's ``e_k`` is formed before
any ``v_k``.  A controller with any cross term is written as version 2, one without as version 1; both
are read.

:meth:`Controller.replay` runs these lines as the project's one definition of them
(:mod:`piezo_ident.control.realtime`, compiled; the closed-loop simulation runs the same function).
:meth:`Controller.to_tf` hands the filters to python-control.  Both filters
are checked on construction, and so on every read: ``a[0] == 1``, the internal
model strictly causal, every pole strictly inside the unit circle.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from piezo_ident import __version__
from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.errors import InputError, ModelError
from piezo_ident.models.hysteresis import PIModel

CONTROLLER_SCHEMA = "piezo-ident/controller"
#: the newest format: version 2 adds the cross terms of an N x N IMC, version 3 the limits in the loop
#: (``forward``); a file is written in the lowest version that holds what it uses
CONTROLLER_VERSION = 3
CONTROLLER_VERSIONS = (1, 2, 3)

#: an axis name (contract section 1): a letter, then letters, digits or underscores
AXIS_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
_AXIS_KEYS = ("compensator", "voltage_limits", "imc_controller", "internal_model", "cross", "forward",
              "reference_slew")
_CROSS_KEYS = ("imc_controller", "internal_model")


@dataclass(frozen=True)
class CrossTerm:
    """The cross terms of one axis ``a`` from the other axis ``o`` (docs/realtime-loop.md, version 2).

    Parameters
    ----------
    imc_controller : DiscreteTF
        ``Q_ao(z)``: the other axis's error ``e_o`` (µm) to a contribution to ``v_a`` (µm); stable.
    internal_model : DiscreteTF
        ``Ĝ_ao(z)``: the other axis's ``v_o`` (µm) to a contribution to ``yhat_a`` (µm), the coupling path in
        the compensated domain; strictly causal (``b[0] == 0``), stable.
    extra : dict
        Free keys written beside the two filters (the design record of the cross path).

    Raises
    ------
    ModelError
        An internal model that is not strictly causal, or a filter with a pole on or outside the unit circle.
    """

    imc_controller: DiscreteTF
    internal_model: DiscreteTF | None
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        for key in _CROSS_KEYS:
            if not isinstance(getattr(self, key), DiscreteTF) and not (key == "internal_model" and
                                                                       self.internal_model is None):
                raise ModelError(f"the cross {key} must be a discrete transfer function")
        if self.internal_model is not None and not self.internal_model.is_strictly_causal:
            raise ModelError(f"the cross internal model must be strictly causal: its b[0] is "
                             f"{self.internal_model.b[0]:g}, not exactly 0")
        for key in _CROSS_KEYS:
            if getattr(self, key) is not None:
                _check_stable(getattr(self, key), f"cross {key}")
        clash = set(self.extra) & set(_CROSS_KEYS)
        if clash:
            raise ModelError(f"extra keys {sorted(clash)} clash with the cross terms' keys")

    def to_dict(self) -> dict:
        d = {"imc_controller": self.imc_controller.to_dict()}
        if self.internal_model is not None:
            d["internal_model"] = self.internal_model.to_dict()
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CrossTerm":
        g = d.get("internal_model")
        return cls(DiscreteTF.from_dict(d["imc_controller"]), None if g is None else DiscreteTF.from_dict(g),
                   extra={k: v for k, v in d.items() if k not in _CROSS_KEYS})
_TOP_KEYS = ("schema", "version", "producer", "sample_time", "axes", "feedback")


@dataclass(frozen=True)
class AxisController:
    """The controller of one axis (docs/realtime-loop.md).

    Parameters
    ----------
    compensator : PIModel
        The hysteresis compensator from µm to V: the inverse of the axis PI model tared at its operating voltage
        (eq. 4-5; :func:`piezo_ident.control.imc.tared`), so its input is the deflection from rest; no delay.
    voltage_limits_v : tuple of float
        ``(low, high)`` amplifier limits in V, ``low < high``.
    imc_controller : DiscreteTF
        ``Q(z)``: error e (µm) to compensator input v (µm); stable.
    internal_model : DiscreteTF or None
        ``Ĝ(z)``: v (µm) to predicted sensor sample yhat (µm); strictly causal (``b[0] == 0``), stable.
        None exactly when the controller is feedforward only (``feedback=False``, version 3).
    extra : dict
        Free keys written next to the keys of docs/realtime-loop.md (continuous-time forms, design inputs, ...).
    cross : dict
        ``{other axis: CrossTerm}`` (version 2); empty for the decentralised loop of version 1.
        :class:`Controller` checks that every key names another of its axes.
    forward : PIModel, optional
        Version 3, the limits in the loop: the hysteresis model (µm from V, no delay) whose exact inverse is
        the compensator.  The internal models (own and cross) are then fed ``w_k`` = its output at the
        applied, clipped ``U_k``, and when ``U_k`` was clipped the compensator's play operators advance with
        ``w_k`` instead of ``v_k``.  None: the version-1/2 loop (``w_k = v_k``).
    reference_slew_um_per_s : float, optional
        Version 3: the rate ρ (µm/s, > 0) at which the reference the loop follows, ``r'_k``, may move:
        ``r'_k = r'_{k-1} + clip(r_k - r'_{k-1}, -ρT, ρT)``, ``r'_{-1} = m_0`` (where the stage is as the
        loop starts; 0 feedforward only); lines 3 (and, feedforward only, ``e_k``) read ``r'_k``.  None: ``r'_k = r_k``.

    Raises
    ------
    ModelError
        A rule of docs/realtime-loop.md broken, among them a pole of ``imc_controller`` or
        ``internal_model`` on or outside the unit circle (:meth:`DiscreteTF.is_stable`): IMC runs
        both filters open loop, so an unstable one diverges whatever the plant does.
    """

    compensator: PIModel
    voltage_limits_v: tuple[float, float]
    imc_controller: DiscreteTF
    internal_model: DiscreteTF | None
    extra: dict = field(default_factory=dict, compare=False, repr=False)
    cross: dict = field(default_factory=dict)
    forward: PIModel | None = None
    reference_slew_um_per_s: float | None = None

    def __post_init__(self) -> None:
        if self.reference_slew_um_per_s is not None:
            rho = self.reference_slew_um_per_s
            if isinstance(rho, bool) or not isinstance(rho, (int, float)) or not (math.isfinite(rho) and rho > 0):
                raise ModelError(f"reference_slew must be a finite rate > 0 in µm/s, not {rho!r}")
            object.__setattr__(self, "reference_slew_um_per_s", float(rho))
        if not isinstance(self.compensator, PIModel):
            raise ModelError("the compensator must be a PIModel")
        if self.compensator.delay_samples:
            raise ModelError("the compensator cannot have a delay (the real-time loop has none)")
        if self.forward is not None:
            if not isinstance(self.forward, PIModel):
                raise ModelError("the forward model must be a PIModel")
            if self.forward.delay_samples:
                raise ModelError("the forward model cannot have a delay (the real-time loop has none)")
        try:
            lo, hi = (float(v) for v in self.voltage_limits_v)
        except (TypeError, ValueError):
            raise ModelError("voltage_limits must be two numbers [low, high] in V") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ModelError(f"voltage_limits must be finite with low < high, not [{lo:g}, {hi:g}] V")
        if self.internal_model is not None and not self.internal_model.is_strictly_causal:
            raise ModelError(f"the internal model must be strictly causal: its b[0] is "
                             f"{self.internal_model.b[0]:g}, not exactly 0")
        for key in ("imc_controller", "internal_model"):
            if key == "imc_controller" and not isinstance(self.imc_controller, DiscreteTF):
                raise ModelError("the imc_controller must be a discrete transfer function")
            if getattr(self, key) is not None:
                _check_stable(getattr(self, key), key)
        clash = set(self.extra) & set(_AXIS_KEYS)
        if clash:
            raise ModelError(f"extra keys {sorted(clash)} clash with CONTROLLER.json's own axis keys")
        if not isinstance(self.cross, dict):
            raise ModelError("the cross terms must be a dict {other axis: CrossTerm}")
        for other, term in self.cross.items():
            if not (isinstance(other, str) and other):
                raise ModelError(f"the cross terms must be keyed by an axis name, not {other!r}")
            if not isinstance(term, CrossTerm):
                raise ModelError(f"the cross terms from axis {other} are not a CrossTerm")
        object.__setattr__(self, "voltage_limits_v", (lo, hi))
        object.__setattr__(self, "cross", dict(self.cross))

    def to_tf(self, sample_time_s: float) -> dict:
        """The two filters of this axis as python-control transfer functions.

        Parameters
        ----------
        sample_time_s : float
            The loop sample time in s (the controller's; :meth:`Controller.to_tf` passes it).

        Returns
        -------
        dict
            ``{"imc_controller": Q, "internal_model": Ĝ}``, each a discrete ``control.TransferFunction``
            (:meth:`piezo_ident.control.discrete.DiscreteTF.to_tf`); ``Q * Ĝ`` is the nominal closed loop of
            a version-1 axis.  With cross terms also ``"cross": {other axis: {"imc_controller": Q_ao,
            "internal_model": Ĝ_ao}}``.
        """
        tfs = {"imc_controller": self.imc_controller.to_tf(sample_time_s)}
        if self.internal_model is not None:
            tfs["internal_model"] = self.internal_model.to_tf(sample_time_s)
        if self.cross:
            tfs["cross"] = {o: {key: getattr(t, key).to_tf(sample_time_s) for key in _CROSS_KEYS
                                if getattr(t, key) is not None} for o, t in self.cross.items()}
        return tfs

    def to_dict(self) -> dict:
        """This axis as its CONTROLLER.json object (plus the extra keys)."""
        c = self.compensator
        d = {
            "compensator": {"radii": [float(x) for x in c.radii], "weights": [float(x) for x in c.weights],
                            "offset": float(c.offset) + 0.0, "initial_state": [float(x) for x in c.initial_state]},
            "voltage_limits": [float(v) for v in self.voltage_limits_v],
            "imc_controller": self.imc_controller.to_dict(),
        }
        if self.internal_model is not None:
            d["internal_model"] = self.internal_model.to_dict()
        if self.cross:
            d["cross"] = {o: t.to_dict() for o, t in self.cross.items()}
        if self.forward is not None:
            f = self.forward
            d["forward"] = {"radii": [float(x) for x in f.radii], "weights": [float(x) for x in f.weights],
                            "offset": float(f.offset) + 0.0, "initial_state": [float(x) for x in f.initial_state]}
        if self.reference_slew_um_per_s is not None:
            d["reference_slew"] = self.reference_slew_um_per_s
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict, where: str = "axis") -> "AxisController":
        """From one ``axes.<ax>`` object of CONTROLLER.json (already schema-checked)."""
        comp = d["compensator"]
        try:
            compensator = PIModel(radii=comp["radii"], weights=comp["weights"], offset=comp.get("offset", 0.0),
                                  initial_state=comp.get("initial_state"), input_unit="um", output_unit="V")
            cross = {}
            for other, term in (d.get("cross") or {}).items():
                try:
                    cross[other] = CrossTerm.from_dict(term)
                except ModelError as exc:
                    raise ModelError(f"its cross terms from axis {other}: {exc}") from None
            fwd = d.get("forward")
            forward = None if fwd is None else PIModel(
                radii=fwd["radii"], weights=fwd["weights"], offset=fwd.get("offset", 0.0),
                initial_state=fwd.get("initial_state"), input_unit="V", output_unit="um")
            return cls(compensator=compensator, voltage_limits_v=tuple(d["voltage_limits"]),
                       imc_controller=DiscreteTF.from_dict(d["imc_controller"]),
                       internal_model=(DiscreteTF.from_dict(d["internal_model"]) if "internal_model" in d
                                       else None),
                       extra={k: v for k, v in d.items() if k not in _AXIS_KEYS}, cross=cross, forward=forward,
                       reference_slew_um_per_s=d.get("reference_slew"))
        except ModelError as exc:
            raise ModelError(f"{where}: {exc}") from None


def _has_sections(ax: dict) -> bool:
    """True when an axis object of a document has a filter given as ``{"sos": ...}``."""
    terms = [ax] + [t for t in (ax.get("cross") or {}).values() if isinstance(t, dict)]
    return any(isinstance(t.get(key), dict) and "sos" in t[key] for t in terms
               for key in ("imc_controller", "internal_model"))


def _check_stable(tf: DiscreteTF, key: str) -> None:
    """Refuse a filter with a pole on or outside the unit circle: the target would run it into overflow."""
    if tf.is_stable():
        return
    poles = tf.poles()
    worst = complex(poles[np.argmax(np.abs(poles))])
    at = f"{worst.real:.4g}" if abs(worst.imag) < 1e-12 * max(1.0, abs(worst)) else \
        f"{worst.real:.4g}{worst.imag:+.4g}j"
    raise ModelError(f"the {key} filter is unstable: it has a pole at z = {at} (modulus {abs(worst):.4g}), and "
                     f"every pole of {key} must lie strictly inside the unit circle")


@dataclass(frozen=True)
class Controller:
    """A complete controller: a sample time and one :class:`AxisController` per axis.

    Parameters
    ----------
    sample_time_s : float
        Loop sample time in s.
    axes : dict
        ``{axis: AxisController}``: one or more axes named ``[A-Za-z][A-Za-z0-9_]*`` (the paper's ``y``, ``z``;
        ``x``; ``x``, ``y``, ``z``; ...), in the order the loop runs them.
    extra : dict
        Free top-level keys (design, producer details, ...).
    producer : str, optional
        Who made the file ("piezo-ident X.Y.Z"); a file read back keeps its own.
    feedback : bool
        False: feedforward only (version 3, no sensor): lines 1-3 are skipped, ``e_k = r_k``, and no axis has
        an internal model.
    """

    sample_time_s: float
    axes: dict
    extra: dict = field(default_factory=dict, compare=False, repr=False)
    producer: str | None = field(default=None, compare=False, repr=False)
    feedback: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.feedback, bool):
            raise ModelError("feedback must be true or false")
        for name, ax in self.axes.items():
            models = [ax.internal_model] + [t.internal_model for t in ax.cross.values()] \
                if isinstance(ax, AxisController) else []
            if self.feedback and any(g is None for g in models):
                raise ModelError(f"axis {name} of the controller has no internal model; a controller without a "
                                 f"sensor says feedback false")
            if not self.feedback and any(g is not None for g in models):
                raise ModelError(f"axis {name} of a feedforward-only controller (feedback false) has an internal "
                                 f"model; without a sensor there is none")
        ts = float(self.sample_time_s)
        if not (math.isfinite(ts) and ts > 0):
            raise ModelError(f"the controller sample time must be positive, not {self.sample_time_s!r}")
        if not self.axes:
            raise ModelError("a controller needs at least one axis")
        for name, ax in self.axes.items():
            if not (isinstance(name, str) and AXIS_NAME.fullmatch(name)):
                raise ModelError(f"the axis name {name!r} must be a letter followed by letters, digits or _")
            if not isinstance(ax, AxisController):
                raise ModelError(f"axis {name} of the controller is not an AxisController")
        for name, ax in self.axes.items():
            for other in ax.cross:
                if other == name:
                    raise ModelError(f"axis {name} of the controller has cross terms from its own axis; "
                                     f"cross terms are keyed by the other axis")
                if other not in self.axes:
                    raise ModelError(f"axis {name} of the controller has cross terms from axis {other}, which "
                                     f"the controller does not have (its axes are {', '.join(sorted(self.axes))})")
        clash = set(self.extra) & set(_TOP_KEYS)
        if clash:
            raise ModelError(f"extra keys {sorted(clash)} clash with CONTROLLER.json's own top-level keys")
        object.__setattr__(self, "sample_time_s", ts)
        object.__setattr__(self, "axes", dict(self.axes))

    @property
    def version(self) -> int:
        """The format version this controller is written in: 3 with ``forward``, 2 with cross terms, else 1."""
        if self.uses_version_3:
            return 3
        return 2 if self.is_mimo else 1

    @property
    def uses_version_3(self) -> bool:
        """True when feedforward only, an axis carries ``forward`` or a filter is in sections (version 3)."""
        def filters(ax):
            for f in [ax.imc_controller, ax.internal_model] + [g for t in ax.cross.values()
                                                               for g in (t.imc_controller, t.internal_model)]:
                if f is not None:
                    yield f

        return (not self.feedback or any(ax.forward is not None or ax.reference_slew_um_per_s is not None
                                         or any(f.is_sections for f in filters(ax)) for ax in self.axes.values()))

    @property
    def is_mimo(self) -> bool:
        """True when any axis carries cross terms (a 2x2 IMC, docs/realtime-loop.md, version 2)."""
        return any(ax.cross for ax in self.axes.values())

    def to_dict(self) -> dict:
        """CONTROLLER.json as a dict (docs/realtime-loop.md, plus producer and the extra keys)."""
        d = {
            "schema": CONTROLLER_SCHEMA,
            "version": self.version,
            # a file read back keeps the producer it was made by, so its hash does not change on upgrade
            "producer": self.producer or f"piezo-ident {__version__}",
            "sample_time": self.sample_time_s,
            "axes": {name: ax.to_dict() for name, ax in self.axes.items()},
        }
        if not self.feedback:
            d["feedback"] = False
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "controller") -> "Controller":
        """Check a CONTROLLER.json document and build the controller.

        Parameters
        ----------
        d : dict
            The parsed JSON document.
        source : str
            Name used in error messages (usually the file name).

        Returns
        -------
        Controller

        Raises
        ------
        ModelError
            When the document is not a piezo-ident controller, has an unknown
            version, does not match the shipped JSON Schema, or breaks a rule the
            schema cannot state (``a[0] == 1``, ``internal_model.b[0] == 0``, every pole of
            ``imc_controller`` and ``internal_model`` strictly inside the unit circle,
            ``low < high``, as many weights as radii; for version 2 the same for every cross
            term, which must be keyed by another axis of the file).
        """
        if not isinstance(d, dict):
            raise ModelError(f"{source} does not hold a JSON object")
        if d.get("schema") != CONTROLLER_SCHEMA:
            raise ModelError(f"{source} is not a piezo-ident controller file (schema {d.get('schema')!r}, "
                             f"expected {CONTROLLER_SCHEMA!r})")
        version = d.get("version")
        if version not in CONTROLLER_VERSIONS or isinstance(version, bool):
            raise ModelError(f"{source} has controller format version {version!r}; "
                             f"this piezo-ident reads versions 1, 2 and 3")
        axes_doc = d.get("axes") if isinstance(d.get("axes"), dict) else {}
        crossed = sorted(n for n, ax in axes_doc.items() if isinstance(ax, dict) and "cross" in ax)
        if version == 1 and crossed:
            raise ModelError(f"{source} says version 1 but axis {crossed[0]} has cross terms; a controller with "
                             f"cross terms is version 2")
        forwarded = sorted(n for n, ax in axes_doc.items() if isinstance(ax, dict) and "forward" in ax)
        if version in (1, 2) and forwarded:
            raise ModelError(f"{source} says version {version} but axis {forwarded[0]} has a forward model; a "
                             f"controller with the limits in the loop is version 3")
        if version in (1, 2) and d.get("feedback") is False:
            raise ModelError(f"{source} says version {version} but feedback false; a feedforward-only controller "
                             f"is version 3")
        slewed = sorted(n for n, ax in axes_doc.items() if isinstance(ax, dict) and "reference_slew" in ax)
        if version in (1, 2) and slewed:
            raise ModelError(f"{source} says version {version} but axis {slewed[0]} has a reference_slew; a "
                             f"controller with a slew-limited reference is version 3")
        sectioned = sorted(n for n, ax in axes_doc.items() if isinstance(ax, dict) and _has_sections(ax))
        if version in (1, 2) and sectioned:
            raise ModelError(f"{source} says version {version} but axis {sectioned[0]} has a filter in second-order "
                             f"sections; a controller with sections is version 3")
        _check_schema(d, source)
        axes = {name: AxisController.from_dict(ax, where=f"{source}, axis {name}")
                for name, ax in d["axes"].items()}
        extra = {k: v for k, v in d.items() if k not in _TOP_KEYS}
        producer = d.get("producer") if isinstance(d.get("producer"), str) else None
        try:
            return cls(sample_time_s=float(d["sample_time"]), axes=axes, extra=extra, producer=producer,
                       feedback=d.get("feedback", True) is not False)
        except ModelError as exc:
            raise ModelError(f"{source}: {exc}") from None

    def to_tf(self) -> dict:
        """Every axis's filters as python-control transfer functions, at this controller's sample time.

        Returns
        -------
        dict
            ``{axis: {"imc_controller": Q, "internal_model": Ĝ}}`` (:meth:`AxisController.to_tf`).

        Examples
        --------
        >>> import control                                           # doctest: +SKIP
        >>> tfs = load_controller("controller.json").to_tf()         # doctest: +SKIP
        >>> control.bode_plot(tfs["y"]["imc_controller"])            # doctest: +SKIP
        """
        return {name: ax.to_tf(self.sample_time_s) for name, ax in self.axes.items()}

    def replay(self, r: dict, m: dict) -> dict:
        """Run the six real-time lines open loop on given reference and sensor sequences.

        It runs the project's one definition of the loop (:func:`piezo_ident.control.realtime.controller_step`,
        the lines the closed-loop simulation runs too), all filters at rest and the play operators at
        ``initial_state`` before ``k = 0``; no plant is involved: ``m`` is taken as measured.
        With cross terms (version 2) every axis's ``e_k`` is formed before any ``v_k``.

        Parameters
        ----------
        r : dict
            ``{axis: reference r_k}``, each shape (N,), in µm; axes of this controller (with cross terms,
            the axes they name too).
        m : dict
            ``{axis: sensor samples m_k}``, same axes and lengths as ``r``, in µm.

        Returns
        -------
        dict
            ``{'v': {axis: v_k}, 'w': {axis: w_k}, 'u': {axis: U_k}, 'yhat': {axis: yhat_k}, 'e': {axis: e_k}}``,
            each shape (N,); v, w, yhat, e in µm, U in V (``w``, the internal models' input, is ``v`` unless the
            axis carries ``forward``).

        Raises
        ------
        InputError
            When an axis is unknown, missing from ``m``, the lengths differ, or an axis's cross
            terms name an axis that is not given.
        """
        if set(r) != set(m):
            raise InputError(f"the reference has axes {sorted(r)} but the measurement has {sorted(m)}")
        rr, mm = {}, {}
        for name in r:
            if name not in self.axes:
                raise InputError(f"the controller has no axis {name!r} (it has {sorted(self.axes)})")
            rr[name] = np.asarray(r[name], dtype=np.float64).ravel()
            mm[name] = np.asarray(m[name], dtype=np.float64).ravel()
            if rr[name].shape != mm[name].shape:
                raise InputError(f"axis {name}: the reference has {rr[name].size} samples but the measurement "
                                 f"{mm[name].size}")
            for other in self.axes[name].cross:
                if other not in r:
                    raise InputError(f"axis {name} has cross terms from axis {other}: give the reference and the "
                                     f"measurement of {other} too")
        sizes = {x.size for x in rr.values()}
        if len(sizes) > 1 and self.is_mimo:
            raise InputError("the axes of a controller with cross terms need sequences of one common length")
        return _replay(self, rr, mm)


def _replay(controller: "Controller", r: dict, m: dict) -> dict:
    """The loop's lines (control.realtime, the one definition) on every axis in ``r``, open loop.

    Axes of one common length run together; without cross terms, axes of different lengths run one by one.
    """
    from piezo_ident.control.realtime import pack_controller, replay_packed

    names = list(r)
    groups = [names] if len({r[a].size for a in names}) <= 1 else [[a] for a in names]
    out = {key: {} for key in ("v", "w", "u", "yhat", "e")}
    for group in groups:
        pc = pack_controller(controller, group)
        res = replay_packed(pc, np.stack([r[a] for a in group], axis=1).reshape(-1, len(group)),
                            np.stack([m[a] for a in group], axis=1).reshape(-1, len(group)))
        for key in out:
            for i, a in enumerate(group):
                out[key][a] = res[key][:, i].copy()
    return {key: {a: out[key][a] for a in names} for key in out}


def limits_in_loop(controller: Controller) -> Controller:
    """The same controller with the limits in the loop (version 3): every axis's ``forward`` the exact
    inverse of its compensator, i.e. the tared hysteresis model the compensator inverts.

    Parameters
    ----------
    controller : Controller

    Returns
    -------
    Controller
        Every :class:`AxisController` with ``forward`` set (an existing one is kept).

    Raises
    ------
    ModelError
        When a compensator cannot be inverted.
    """
    from dataclasses import replace

    axes = {}
    for name, ax in controller.axes.items():
        fwd = ax.forward
        if fwd is None:
            fwd = replace(ax.compensator.inverse(), input_unit="V", output_unit="um")
        axes[name] = replace(ax, forward=fwd)
    return replace(controller, axes=axes)


def sections_where_needed(controller: Controller, near_one: float | None = None) -> Controller:
    """The same controller with every filter in second-order sections where it needs them (version 3).

    Every ``imc_controller`` and ``internal_model`` (own and cross) passes through
    :func:`piezo_ident.control.discrete.for_target`: sections when above second order or with a pole
    within ``near_one`` of ``z = 1`` (default :data:`piezo_ident.control.discrete.NEAR_ONE`), else as it is.

    Returns
    -------
    Controller
        Version 3 when any filter became sections, else the same filters.
    """
    from dataclasses import replace

    from piezo_ident.control.discrete import NEAR_ONE, for_target

    limit = NEAR_ONE if near_one is None else float(near_one)

    def target(tf):
        return None if tf is None else for_target(tf, limit)

    axes = {}
    for name, ax in controller.axes.items():
        cross = {o: replace(t, imc_controller=target(t.imc_controller), internal_model=target(t.internal_model))
                 for o, t in ax.cross.items()}
        axes[name] = replace(ax, imc_controller=target(ax.imc_controller), internal_model=target(ax.internal_model),
                             cross=cross)
    return replace(controller, axes=axes)


def controller_schema() -> dict:
    """The JSON Schema (draft 2020-12) of CONTROLLER.json shipped with the package."""
    from piezo_ident.io.schema import CONTROLLER_SCHEMA_FILE, load_schema

    return load_schema(CONTROLLER_SCHEMA_FILE)


def _check_schema(d: dict, source: str) -> None:
    from piezo_ident.io.schema import CONTROLLER_SCHEMA_FILE, check_document

    check_document(d, CONTROLLER_SCHEMA_FILE, source, "controller")


def load_controller(path: str | os.PathLike) -> Controller:
    """Read and check a CONTROLLER.json.

    Raises
    ------
    InputError
        When the file is missing or not valid JSON.
    ModelError
        When it is not a piezo-ident controller of a known version or does not match the schema.
    """
    from piezo_ident.io.modelfile import read_json

    return Controller.from_dict(read_json(path, "controller file"), source=str(path))


def save_controller(controller: Controller, path: str | os.PathLike) -> None:
    """Write a controller to ``path`` atomically (``allow_nan=False``).

    Raises
    ------
    InputError
        When the file cannot be written (its directory is missing, read-only or full);
        an existing file is then left untouched.
    ModelError
        When the controller holds values JSON cannot carry.
    """
    from piezo_ident.io.modelfile import write_json_atomic

    d = controller.to_dict()
    try:
        write_json_atomic(path, d)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        if isinstance(exc, (InputError, ModelError)):
            raise
        raise ModelError(f"the controller cannot be written: {exc}") from None
