"""The contract's controller (CONTROLLER.json, contract section 3): build, check, load, save, replay.

Per axis and per sample ``k`` the real-time target runs six lines:

1. read the sensor ``m_k`` (sampled before ``U_k`` is applied);
2. ``yhat_k`` = output of ``internal_model`` at ``k`` from ``v_0 ... v_{k-1}`` (``b[0] == 0``);
3. ``e_k = r_k - (m_k - yhat_k)``;
4. ``v_k`` = output of ``imc_controller`` for the input ``e_k``;
5. ``p_{i,k} = max(v_k - radii_i, min(v_k + radii_i, p_{i,k-1}))``, ``p_{i,-1} = initial_state_i``;
   ``U_k = clip(offset + sum_i weights_i p_{i,k}, voltage_limits)``;
6. apply ``U_k``, held until ``k + 1``.

:meth:`Controller.replay` is the project's reference implementation of these
lines (plain numpy, one sample at a time, filters at rest before ``k = 0``).
:meth:`Controller.to_tf` hands the filters to python-control.  Both filters
are checked on construction, and so on every read: ``a[0] == 1``, the internal
model strictly causal, every pole strictly inside the unit circle.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from piezo_ident import __version__
from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.errors import InputError, ModelError
from piezo_ident.models.hysteresis import PIModel

CONTROLLER_SCHEMA = "piezo-ident/controller"
CONTROLLER_VERSION = 1

_AXIS_KEYS = ("compensator", "voltage_limits", "imc_controller", "internal_model")
_TOP_KEYS = ("schema", "version", "producer", "sample_time", "axes")


@dataclass(frozen=True)
class AxisController:
    """The controller of one axis (contract section 3).

    Parameters
    ----------
    compensator : PIModel
        The hysteresis compensator from µm to V: the inverse of the axis PI model tared at its operating voltage
        (eq. 4-5; :func:`piezo_ident.control.imc.tared`), so its input is the deflection from rest; no delay.
    voltage_limits_v : tuple of float
        ``(low, high)`` amplifier limits in V, ``low < high``.
    imc_controller : DiscreteTF
        ``Q(z)``: error e (µm) to compensator input v (µm); stable.
    internal_model : DiscreteTF
        ``Ĝ(z)``: v (µm) to predicted sensor sample yhat (µm); strictly causal (``b[0] == 0``), stable.
    extra : dict
        Free keys written next to the contract keys (continuous-time forms, design inputs, ...).

    Raises
    ------
    ModelError
        A rule of contract section 3 broken, among them a pole of ``imc_controller`` or
        ``internal_model`` on or outside the unit circle (:meth:`DiscreteTF.is_stable`): IMC runs
        both filters open loop, so an unstable one diverges whatever the plant does.
    """

    compensator: PIModel
    voltage_limits_v: tuple[float, float]
    imc_controller: DiscreteTF
    internal_model: DiscreteTF
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.compensator, PIModel):
            raise ModelError("the compensator must be a PIModel")
        if self.compensator.delay_samples:
            raise ModelError("the compensator cannot have a delay (the contract's loop has none)")
        try:
            lo, hi = (float(v) for v in self.voltage_limits_v)
        except (TypeError, ValueError):
            raise ModelError("voltage_limits must be two numbers [low, high] in V") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ModelError(f"voltage_limits must be finite with low < high, not [{lo:g}, {hi:g}] V")
        if not self.internal_model.is_strictly_causal:
            raise ModelError(f"the internal model must be strictly causal: its b[0] is "
                             f"{self.internal_model.b[0]:g}, not exactly 0")
        for key in ("imc_controller", "internal_model"):
            _check_stable(getattr(self, key), key)
        clash = set(self.extra) & set(_AXIS_KEYS)
        if clash:
            raise ModelError(f"extra keys {sorted(clash)} clash with the contract's axis keys")
        object.__setattr__(self, "voltage_limits_v", (lo, hi))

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
            (:meth:`piezo_ident.control.discrete.DiscreteTF.to_tf`); ``Q * Ĝ`` is the nominal closed loop.
        """
        return {"imc_controller": self.imc_controller.to_tf(sample_time_s),
                "internal_model": self.internal_model.to_tf(sample_time_s)}

    def to_dict(self) -> dict:
        """This axis as the contract's JSON object (plus the extra keys)."""
        c = self.compensator
        d = {
            "compensator": {"radii": [float(x) for x in c.radii], "weights": [float(x) for x in c.weights],
                            "offset": float(c.offset) + 0.0, "initial_state": [float(x) for x in c.initial_state]},
            "voltage_limits": [float(v) for v in self.voltage_limits_v],
            "imc_controller": self.imc_controller.to_dict(),
            "internal_model": self.internal_model.to_dict(),
        }
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict, where: str = "axis") -> "AxisController":
        """From one ``axes.<ax>`` object of CONTROLLER.json (already schema-checked)."""
        comp = d["compensator"]
        try:
            compensator = PIModel(radii=comp["radii"], weights=comp["weights"], offset=comp.get("offset", 0.0),
                                  initial_state=comp.get("initial_state"), input_unit="um", output_unit="V")
            return cls(compensator=compensator, voltage_limits_v=tuple(d["voltage_limits"]),
                       imc_controller=DiscreteTF.from_dict(d["imc_controller"]),
                       internal_model=DiscreteTF.from_dict(d["internal_model"]),
                       extra={k: v for k, v in d.items() if k not in _AXIS_KEYS})
        except ModelError as exc:
            raise ModelError(f"{where}: {exc}") from None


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
        ``{'y': AxisController, 'z': AxisController}`` (any non-empty set of axis names).
    extra : dict
        Free top-level keys (design, producer details, ...).
    producer : str, optional
        Who made the file ("piezo-ident X.Y.Z"); a file read back keeps its own.
    """

    sample_time_s: float
    axes: dict
    extra: dict = field(default_factory=dict, compare=False, repr=False)
    producer: str | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        ts = float(self.sample_time_s)
        if not (math.isfinite(ts) and ts > 0):
            raise ModelError(f"the controller sample time must be positive, not {self.sample_time_s!r}")
        if not self.axes:
            raise ModelError("a controller needs at least one axis")
        for name, ax in self.axes.items():
            if not isinstance(ax, AxisController):
                raise ModelError(f"axis {name} of the controller is not an AxisController")
        clash = set(self.extra) & set(_TOP_KEYS)
        if clash:
            raise ModelError(f"extra keys {sorted(clash)} clash with the contract's top-level keys")
        object.__setattr__(self, "sample_time_s", ts)
        object.__setattr__(self, "axes", dict(self.axes))

    def to_dict(self) -> dict:
        """CONTROLLER.json as a dict (contract section 3, plus producer and the extra keys)."""
        d = {
            "schema": CONTROLLER_SCHEMA,
            "version": CONTROLLER_VERSION,
            # a file read back keeps the producer it was made by, so its hash does not change on upgrade
            "producer": self.producer or f"piezo-ident {__version__}",
            "sample_time": self.sample_time_s,
            "axes": {name: ax.to_dict() for name, ax in self.axes.items()},
        }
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
            ``low < high``, as many weights as radii).
        """
        if not isinstance(d, dict):
            raise ModelError(f"{source} does not hold a JSON object")
        if d.get("schema") != CONTROLLER_SCHEMA:
            raise ModelError(f"{source} is not a piezo-ident controller file (schema {d.get('schema')!r}, "
                             f"expected {CONTROLLER_SCHEMA!r})")
        if d.get("version") != CONTROLLER_VERSION or isinstance(d.get("version"), bool):
            raise ModelError(f"{source} has controller format version {d.get('version')!r}; "
                             f"this piezo-ident reads version {CONTROLLER_VERSION} only")
        _check_schema(d, source)
        axes = {name: AxisController.from_dict(ax, where=f"{source}, axis {name}")
                for name, ax in d["axes"].items()}
        extra = {k: v for k, v in d.items() if k not in _TOP_KEYS}
        producer = d.get("producer") if isinstance(d.get("producer"), str) else None
        return cls(sample_time_s=float(d["sample_time"]), axes=axes, extra=extra, producer=producer)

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
        """Run the contract's six lines open loop on given reference and sensor sequences.

        This is the reference implementation (plain numpy, one sample at a
        time, all filters at rest and the play operators at ``initial_state``
        before ``k = 0``); no plant is involved: ``m`` is taken as measured.

        Parameters
        ----------
        r : dict
            ``{axis: reference r_k}``, each shape (N,), in µm; axes of this controller.
        m : dict
            ``{axis: sensor samples m_k}``, same axes and lengths as ``r``, in µm.

        Returns
        -------
        dict
            ``{'v': {axis: v_k}, 'u': {axis: U_k}, 'yhat': {axis: yhat_k}, 'e': {axis: e_k}}``,
            each shape (N,); v, yhat, e in µm, U in V.

        Raises
        ------
        InputError
            When an axis is unknown, missing from ``m``, or the lengths differ.
        """
        if set(r) != set(m):
            raise InputError(f"the reference has axes {sorted(r)} but the measurement has {sorted(m)}")
        out = {"v": {}, "u": {}, "yhat": {}, "e": {}}
        for name in r:
            if name not in self.axes:
                raise InputError(f"the controller has no axis {name!r} (it has {sorted(self.axes)})")
            rr = np.asarray(r[name], dtype=np.float64).ravel()
            mm = np.asarray(m[name], dtype=np.float64).ravel()
            if rr.shape != mm.shape:
                raise InputError(f"axis {name}: the reference has {rr.size} samples but the measurement {mm.size}")
            v, u, yhat, e = _replay_axis(self.axes[name], rr, mm)
            out["v"][name], out["u"][name], out["yhat"][name], out["e"][name] = v, u, yhat, e
        return out


def _replay_axis(ax: AxisController, r: np.ndarray, m: np.ndarray):
    n = r.size
    bq, aq = ax.imc_controller.b, ax.imc_controller.a
    bg, ag = ax.internal_model.b, ax.internal_model.a
    comp = ax.compensator
    radii, weights, offset = comp.radii, comp.weights, comp.offset
    lo, hi = ax.voltage_limits_v
    p = comp.initial_state.copy()
    v = np.zeros(n)
    u = np.zeros(n)
    yhat = np.zeros(n)
    e = np.zeros(n)

    def past(x: np.ndarray, k: int, i: int) -> float:
        return x[k - i] if k - i >= 0 else 0.0

    for k in range(n):
        # line 2: yhat_k from v_0..v_{k-1} (bg[0] == 0, so v_k is never needed)
        acc = 0.0
        for i in range(1, bg.size):
            acc += bg[i] * past(v, k, i)
        for i in range(1, ag.size):
            acc -= ag[i] * past(yhat, k, i)
        yhat[k] = acc
        # line 3
        e[k] = r[k] - (m[k] - yhat[k])
        # line 4
        acc = 0.0
        for i in range(bq.size):
            acc += bq[i] * past(e, k, i)
        for i in range(1, aq.size):
            acc -= aq[i] * past(v, k, i)
        v[k] = acc
        # line 5
        p = np.maximum(v[k] - radii, np.minimum(v[k] + radii, p))
        u[k] = min(hi, max(lo, offset + float(weights @ p)))
    return v, u, yhat, e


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
