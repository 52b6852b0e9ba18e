"""Vehicle parameters: the controller gains and key scenario values, with units and bounds.

The MAVLink parameter protocol (PARAM_REQUEST_LIST / READ / SET / VALUE) serves a
fixed table of :class:`ParamSpec`: each a float (``MAV_PARAM_TYPE_REAL32``, the
vehicle advertises MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT) with a unit, a default,
inclusive bounds and a description, as PX4 declares its gains
(``mc_pos_control`` ``*_params.yaml``). A set that is not finite or lies outside
the bounds is refused: the value stays, the reply carries the current value
(the MAVLink way of saying "not taken") and a STATUSTEXT says why.

Names follow PX4's ``GROUP_NAME`` upper case, at most 16 characters:

=================  ===========================================================
``MB_*``           model-based law, Table III: ``MB_KPP_X`` = K_pP[x],
                   ``MB_KQV_3`` = K_qV[3], ``MB_KPSI_P`` = k_psi,P, ...
``MB_CLIK_*``      its CLIK (eq. 16-19): ``MB_CLIK_KP_1..6``, ``_KV_1..6``, ``_KN``
``AD_*``           adaptive term (eq. 47/56): ``AD_BETA``, ``AD_RHO``, ``AD_Q_1..12``,
                   ``AD_QC_1..12``
``PID_*``          PID baseline, Table IV: ``PID_KPP_X``, ``PID_ATT_PPI_PSI``
                   (K_phiP of the PI on psi), ``PID_KQI_6``, ``PID_CLIK_KP_1``, ...
``MIS_*``          mission acceptance (mission/validation.py) and takeoff
``COM_*``          link-loss failsafe, PX4's names and defaults
                   (`bridge.vehicle_commander`): ``COM_DL_LOSS_T``,
                   ``COM_OF_LOSS_T``, ``COM_FAIL_ACT_T``
``SYS_FAILURE_EN``  failure injection allowed (0, PX4's default: refused until a
                   launcher or an operator enables it), `controller.vehicle_glue`
``CA_FAILURE_MODE`` motor failure handling, PX4's: 0 ignore, 1 allocate around a
                   failed motor (`controller.allocation`)
=================  ===========================================================

Gain bounds are a sanity envelope, 1/100 to 10 times the value in
``controller/gains.toml`` (0 to 10 times where 0 is allowed); the controller's own
configuration checks (``controller.config``) are stricter where they need to be.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from controller.config import ControllerConfig
from mission.validation import MissionLimits

#: MAVLink PARAM_VALUE/PARAM_SET param_id is char[16].
MAX_NAME_LENGTH = 16
MAV_PARAM_TYPE_REAL32 = 9


class ParamError(ValueError):
    """A parameter table is inconsistent (configuration time)."""


@dataclass(frozen=True, kw_only=True)
class ParamSpec:
    """One parameter.

    Attributes
    ----------
    name : MAVLink param_id, <= 16 characters.
    default : initial value (float32).
    min, max : inclusive bounds.
    unit : unit of the value ("" for dimensionless).
    description : one line.
    path : where the value lives in `controller.config.ControllerConfig`, e.g.
        ``("model_based", "K_pP", 0)``; None for values outside it.
    integer : only whole numbers are taken (an enumeration such as ``CA_FAILURE_MODE``).
    """

    name: str
    default: float
    min: float
    max: float
    unit: str
    description: str
    path: tuple[str | int, ...] | None = None
    integer: bool = False


@dataclass(frozen=True)
class SetResult:
    """Outcome of :meth:`ParamStore.set`: accepted or not, the value now held and why."""

    accepted: bool
    value: float
    reason: str = ""


def _f32(x: float) -> float:
    return float(np.float32(x))


class ParamStore:
    """The parameter table and its current values (float32), by name and index.

    Parameters
    ----------
    specs : the table, in the order of its indices.

    Raises
    ------
    ParamError
        For duplicate or too long names, or a default outside its bounds.
    """

    def __init__(self, specs: Sequence[ParamSpec]) -> None:
        self.specs = tuple(specs)
        self._index = {}
        for i, s in enumerate(self.specs):
            if len(s.name) > MAX_NAME_LENGTH or not s.name:
                raise ParamError(f"parameter name {s.name!r} is not 1..16 characters")
            if s.name in self._index:
                raise ParamError(f"parameter {s.name} is declared twice")
            if not (s.min <= s.default <= s.max):
                raise ParamError(f"{s.name}: default {s.default} outside [{s.min}, {s.max}]")
            self._index[s.name] = i
        self._values = [_f32(s.default) for s in self.specs]

    def __len__(self) -> int:
        return len(self.specs)

    def index(self, name: str) -> int | None:
        """Index of ``name``, or None if there is no such parameter."""
        return self._index.get(name)

    def get(self, name: str) -> float:
        """Current value of ``name`` (KeyError if unknown)."""
        return self._values[self._index[name]]

    def value_at(self, index: int) -> float:
        """Current value of the parameter at ``index``."""
        return self._values[index]

    def set(self, name: str, value: float) -> SetResult:
        """Set ``name`` to ``value`` (rounded to float32) if finite and within bounds.

        Returns
        -------
        SetResult
            ``accepted`` False with the unchanged value and the reason otherwise.

        Raises
        ------
        KeyError
            If ``name`` is not a parameter.
        """
        i = self._index[name]
        s, current = self.specs[i], self._values[i]
        unit = f" {s.unit}" if s.unit else ""
        if not math.isfinite(value):
            return SetResult(False, current, f"{name} {value} refused: not a finite number")
        v = _f32(value)
        if not s.min <= v <= s.max:
            return SetResult(
                False,
                current,
                f"{name} {value:g} refused: outside [{s.min:g}, {s.max:g}]{unit}",
            )
        if s.integer and v != int(v):
            return SetResult(False, current, f"{name} {value:g} refused: not a whole number")
        self._values[i] = v
        return SetResult(True, v)


# -------------------------------------------------------------- the vehicle's table


def _gain(
    name: str, default: float, unit: str, description: str, path: tuple, *, allow_zero: bool
) -> ParamSpec:
    d = _f32(default)
    lo = 0.0 if allow_zero or d == 0.0 else _f32(d / 100.0)
    hi = _f32(10.0 * d) if d > 0.0 else 1.0
    return ParamSpec(
        name=name, default=d, min=lo, max=hi, unit=unit, description=description, path=path
    )


def _vector(
    prefix: str,
    values: Iterable[float],
    suffixes: Sequence[str],
    unit: str,
    what: str,
    path: tuple,
    *,
    allow_zero: bool = False,
) -> list[ParamSpec]:
    return [
        _gain(
            f"{prefix}_{sfx}",
            float(v),
            unit,
            f"{what}[{sfx}]",
            (*path, i),
            allow_zero=allow_zero,
        )
        for i, (v, sfx) in enumerate(zip(values, suffixes, strict=True))
    ]


_XYZ = ("X", "Y", "Z")
_YPR = ("PSI", "THE", "PHI")
_SIX = tuple(str(i) for i in range(1, 7))


def _clik_specs(prefix: str, clik, path: tuple) -> list[ParamSpec]:
    return [
        *_vector(f"{prefix}_KP", clik.K_p, _SIX, "1/s^2", "CLIK K_p (eq. 19)", (*path, "K_p")),
        *_vector(f"{prefix}_KV", clik.K_v, _SIX, "1/s", "CLIK K_v (eq. 19)", (*path, "K_v")),
        _gain(
            f"{prefix}_KN",
            clik.k_N,
            "1/s",
            "CLIK null-space damping k_N (eq. 19)",
            (*path, "k_N"),
            allow_zero=False,
        ),
    ]


def gain_param_specs(config: ControllerConfig) -> list[ParamSpec]:
    """Parameters of every gain of Tables III-IV held in ``config``, defaults from it."""
    mb, ad, pid = config.model_based, config.adaptive, config.pid
    specs: list[ParamSpec] = [
        *_vector(
            "MB_KPP", mb.K_pP, _XYZ, "1/s^2", "position K_p,P (eq. 23)", ("model_based", "K_pP")
        ),
        *_vector(
            "MB_KPV", mb.K_pV, _XYZ, "1/s", "position K_p,V (eq. 23)", ("model_based", "K_pV")
        ),
        *_vector("MB_KQP", mb.K_qP, _SIX, "1/s^2", "joint K_q,P (eq. 25)", ("model_based", "K_qP")),
        *_vector("MB_KQV", mb.K_qV, _SIX, "1/s", "joint K_q,V (eq. 25)", ("model_based", "K_qV")),
    ]
    for i, axis in enumerate(_YPR):
        specs.append(
            _gain(
                f"MB_K{axis}_P",
                mb.K_phiP[i],
                "1/s^2",
                f"attitude k_{axis.lower()},P (eq. 24, 31)",
                ("model_based", "K_phiP", i),
                allow_zero=False,
            )
        )
        specs.append(
            _gain(
                f"MB_K{axis}_V",
                mb.K_phiV[i],
                "1/s",
                f"attitude k_{axis.lower()},V (eq. 24, 32)",
                ("model_based", "K_phiV", i),
                allow_zero=False,
            )
        )
    specs += _clik_specs("MB_CLIK", mb.clik, ("model_based", "clik"))
    specs += [
        _gain(
            "AD_BETA",
            ad.beta,
            "",
            "adaptation gain beta (eq. 47)",
            ("adaptive", "beta"),
            allow_zero=False,
        ),
        _gain(
            "AD_RHO",
            ad.rho,
            "",
            "projection radius rho (eq. 56)",
            ("adaptive", "rho"),
            allow_zero=False,
        ),
        *_vector(
            "AD_Q",
            ad.Q_velocity,
            tuple(str(i) for i in range(1, 13)),
            "",
            "velocity block of Q (eq. 47)",
            ("adaptive", "Q_velocity"),
            allow_zero=True,
        ),
        *_vector(
            "AD_QC",
            ad.Q_cross,
            tuple(str(i) for i in range(1, 13)),
            "",
            "cross block Q12 of Q (eq. 47, 52)",
            ("adaptive", "Q_cross"),
            allow_zero=True,
        ),
        *_vector("PID_KPP", pid.K_pP, _XYZ, "N/m", "position K_p,P (eq. 37)", ("pid", "K_pP")),
        *_vector("PID_KPD", pid.K_pD, _XYZ, "N s/m", "position K_p,D (eq. 37)", ("pid", "K_pD")),
        *_vector("PID_KPI", pid.K_pI, _XYZ, "N/(m s)", "position K_p,I (eq. 37)", ("pid", "K_pI")),
        *_vector(
            "PID_ATT_PPI",
            pid.K_phiP_PI,
            _YPR,
            "1/s",
            "attitude PI K_phi,P (eq. 38)",
            ("pid", "K_phiP_PI"),
        ),
        *_vector(
            "PID_ATT_IPI",
            pid.K_phiI_PI,
            _YPR,
            "1/s^2",
            "attitude PI K_phi,I (eq. 38)",
            ("pid", "K_phiI_PI"),
        ),
        *_vector(
            "PID_ATT_P",
            pid.K_phiP_PID,
            _YPR,
            "N m/rad",
            "attitude PID K_phi,P (eq. 39)",
            ("pid", "K_phiP_PID"),
        ),
        *_vector(
            "PID_ATT_D",
            pid.K_phiD_PID,
            _YPR,
            "N m s/rad",
            "attitude PID K_phi,D (eq. 39)",
            ("pid", "K_phiD_PID"),
        ),
        *_vector(
            "PID_ATT_I",
            pid.K_phiI_PID,
            _YPR,
            "N m/(rad s)",
            "attitude PID K_phi,I (eq. 39)",
            ("pid", "K_phiI_PID"),
        ),
        *_vector("PID_KQP", pid.K_qP, _SIX, "N m/rad", "joint K_q,P (eq. 40)", ("pid", "K_qP")),
        *_vector("PID_KQD", pid.K_qD, _SIX, "N m s/rad", "joint K_q,D (eq. 40)", ("pid", "K_qD")),
        *_vector("PID_KQI", pid.K_qI, _SIX, "N m/(rad s)", "joint K_q,I (eq. 40)", ("pid", "K_qI")),
    ]
    specs += _clik_specs("PID_CLIK", pid.clik, ("pid", "clik"))
    return specs


_LIMITS = MissionLimits()


def mission_param_specs() -> list[ParamSpec]:
    """Mission acceptance limits (mission/validation.py), start tolerances and takeoff height."""

    def spec(name: str, default: float, lo: float, hi: float, unit: str, text: str) -> ParamSpec:
        return ParamSpec(
            name=name, default=_f32(default), min=lo, max=hi, unit=unit, description=text
        )

    return [
        spec("MIS_MAX_SPEED", _LIMITS.max_speed_m_s, 0.05, 5.0, "m/s", "end-effector speed limit"),
        spec(
            "MIS_MAX_ACC",
            _LIMITS.max_acceleration_m_s2,
            0.05,
            20.0,
            "m/s^2",
            "end-effector acceleration limit",
        ),
        spec(
            "MIS_MAX_RATE",
            _LIMITS.max_angular_rate_rad_s,
            0.05,
            10.0,
            "rad/s",
            "end-effector angular rate limit",
        ),
        spec(
            "MIS_MAX_ANG_ACC",
            _LIMITS.max_angular_acceleration_rad_s2,
            0.05,
            50.0,
            "rad/s^2",
            "end-effector angular acceleration limit",
        ),
        spec("MIS_MAX_DUR", _LIMITS.max_duration_s, 1.0, 3600.0, "s", "longest mission"),
        spec("MIS_MIN_ALT", 0.3, 0.0, 20.0, "m", "lowest vehicle altitude a mission may need"),
        spec(
            "MIS_START_TOL",
            0.1,
            0.005,
            2.0,
            "m",
            "end-effector distance from the start pose allowed at start",
        ),
        spec(
            "MIS_START_ATOL",
            0.35,
            0.01,
            3.1416,
            "rad",
            "end-effector angle from the start pose allowed at start",
        ),
        spec(
            "MIS_TAKEOFF_ALT",
            2.0,
            0.5,
            20.0,
            "m",
            "takeoff height above home when the command gives none",
        ),
    ]


def failsafe_param_specs() -> list[ParamSpec]:
    """Link-loss times of `bridge.vehicle_commander` (PX4's names, defaults and ranges)."""
    return [
        ParamSpec(
            name="COM_DL_LOSS_T",
            default=10.0,
            min=0.0,
            max=300.0,
            unit="s",
            description="ground-station link loss time before the failsafe; 0 = off",
        ),
        ParamSpec(
            name="COM_OF_LOSS_T",
            default=1.0,
            min=0.0,
            max=60.0,
            unit="s",
            description="API (MAVSDK) link loss time before the failsafe; 0 = off",
        ),
        ParamSpec(
            name="COM_FAIL_ACT_T",
            default=5.0,
            min=0.0,
            max=25.0,
            unit="s",
            description="link-loss failsafe: hold this long, then land",
        ),
    ]


def failure_param_specs() -> list[ParamSpec]:
    """Failures: PX4's ``SYS_FAILURE_EN`` (injection allowed) and ``CA_FAILURE_MODE``."""
    return [
        ParamSpec(
            name="SYS_FAILURE_EN",
            default=0.0,
            min=0.0,
            max=1.0,
            unit="",
            description="failure injection (MAV_CMD_INJECT_FAILURE): 0 refused, 1 applied",
            integer=True,
        ),
        ParamSpec(
            name="CA_FAILURE_MODE",
            default=1.0,
            min=0.0,
            max=1.0,
            unit="",
            description="motor failure: 0 ignore, 1 remove the failed motor from the allocation",
            integer=True,
        ),
    ]


def vehicle_param_store(config: ControllerConfig) -> ParamStore:
    """The vehicle's table: every gain of ``config``, the ``MIS_*``, ``COM_*`` and ``CA_*`` values."""
    return ParamStore(
        [
            *gain_param_specs(config),
            *mission_param_specs(),
            *failsafe_param_specs(),
            *failure_param_specs(),
        ]
    )


def mission_limits(store: ParamStore) -> MissionLimits:
    """`MissionLimits` with the ``MIS_*`` values of ``store`` (the rest default)."""
    return dataclasses.replace(
        _LIMITS,
        max_speed_m_s=store.get("MIS_MAX_SPEED"),
        max_acceleration_m_s2=store.get("MIS_MAX_ACC"),
        max_angular_rate_rad_s=store.get("MIS_MAX_RATE"),
        max_angular_acceleration_rad_s2=store.get("MIS_MAX_ANG_ACC"),
        max_duration_s=store.get("MIS_MAX_DUR"),
    )


def apply_param(
    config: ControllerConfig, path: tuple[str | int, ...], value: float
) -> ControllerConfig:
    """A copy of ``config`` with the value at ``path`` (a `ParamSpec.path`) replaced.

    The frozen dataclasses are rebuilt along the path with `dataclasses.replace`;
    an array element is set on a copy, so the old configuration stays valid for
    whoever still holds it (the running law can swap configurations atomically).
    """
    return _replaced(config, path, value)


def _replaced(obj: object, path: tuple[str | int, ...], value: float) -> object:
    head, *rest = path
    if isinstance(head, int):
        if rest:
            raise ParamError(f"path {path} goes below an array element")
        arr = np.array(obj, dtype=float)
        arr[head] = value
        return arr
    new = _replaced(getattr(obj, head), tuple(rest), value) if rest else value
    return dataclasses.replace(obj, **{head: new})  # type: ignore[type-var]
