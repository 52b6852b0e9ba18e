"""The vehicle's parameter table: the controller's gains and the autopilot's own settings.

Generated, not written: every gain comes from the field metadata of
`controller.config` (`Param`: PX4-style name, unit, bounds, description; a
section's `ParamGroup` prefix), with its value from the configuration in use; the
autopilot's settings are the fields of :class:`AutopilotSettings`, declared the
same way. `bridge.params.ParamStore` serves the table over MAVLink.

Names follow PX4's ``GROUP_NAME`` upper case, at most 16 characters:

=================  ===========================================================
``MB_*``           model-based law, Table III: ``MB_KPP_X`` = K_pP[x],
                   ``MB_KQV_3`` = K_qV[3], ``MB_KPSI_P`` = k_psi,P, ...
``MB_CLIK_*``      its CLIK (eq. 16-19): ``MB_CLIK_KP_1..6``, ``_KV_1..6``, ``_KN``
``AD_*``           adaptive term (eq. 47/56): ``AD_BETA``, ``AD_RHO``, ``AD_Q_1..12``,
                   ``AD_QC_1..12``
``PID_*``          PID baseline, Table IV: ``PID_KPP_X``, ``PID_ATT_PPI_PSI``
                   (K_phiP of the PI on psi), ``PID_KQI_6``, ``PID_CLIK_KP_1``, ...
``MIS_*``          mission acceptance (`mission.validation.MissionLimits`) and takeoff
``COM_*``          link-loss failsafe, PX4's names and defaults
                   (`controller.autopilot.commander`): ``COM_DL_LOSS_T``,
                   ``COM_OF_LOSS_T``, ``COM_FAIL_ACT_T``
``SYS_FAILURE_EN``  failure injection allowed (0, PX4's default: refused until a
                   launcher or an operator enables it), `controller.autopilot.failures`
``CA_FAILURE_MODE`` motor failure handling, PX4's: 0 ignore, 1 allocate around a
                   failed motor (`controller.allocation`)
=================  ===========================================================

Gain bounds are a sanity envelope, 1/100 to 10 times the value in
``controller/gains.toml`` (0 to 10 times where 0 is allowed); the controller's own
configuration checks (``controller.config``) are stricter where they need to be.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from bridge.params import ParamError, ParamSpec, ParamStore
from controller.config import PARAM, PARAM_GROUP, ControllerConfig, Param, ParamGroup
from mission.validation import MissionLimits

_LIMITS = MissionLimits()


def _f32(x: float) -> float:
    return float(np.float32(x))


def setting(
    name: str, unit: str, description: str, lo: float, hi: float, *, integer: bool = False
) -> dict:
    """Field metadata of an autopilot setting: a parameter with fixed bounds [lo, hi]."""
    spec = ParamSpec(
        name=name, default=0.0, min=lo, max=hi, unit=unit, description=description, integer=integer
    )
    return {PARAM: spec}


@dataclass(frozen=True)
class AutopilotSettings:
    """The autopilot's own parameters (defaults: PX4's, or `MissionLimits`')."""

    max_speed_m_s: float = field(
        default=_LIMITS.max_speed_m_s,
        metadata=setting("MIS_MAX_SPEED", "m/s", "end-effector speed limit", 0.05, 5.0),
    )
    max_acceleration_m_s2: float = field(
        default=_LIMITS.max_acceleration_m_s2,
        metadata=setting("MIS_MAX_ACC", "m/s^2", "end-effector acceleration limit", 0.05, 20.0),
    )
    max_angular_rate_rad_s: float = field(
        default=_LIMITS.max_angular_rate_rad_s,
        metadata=setting("MIS_MAX_RATE", "rad/s", "end-effector angular rate limit", 0.05, 10.0),
    )
    max_angular_acceleration_rad_s2: float = field(
        default=_LIMITS.max_angular_acceleration_rad_s2,
        metadata=setting(
            "MIS_MAX_ANG_ACC", "rad/s^2", "end-effector angular acceleration limit", 0.05, 50.0
        ),
    )
    max_duration_s: float = field(
        default=_LIMITS.max_duration_s,
        metadata=setting("MIS_MAX_DUR", "s", "longest mission", 1.0, 3600.0),
    )
    min_altitude_m: float = field(
        default=0.3,
        metadata=setting(
            "MIS_MIN_ALT", "m", "lowest vehicle altitude a mission may need", 0.0, 20.0
        ),
    )
    start_tolerance_m: float = field(
        default=0.1,
        metadata=setting(
            "MIS_START_TOL",
            "m",
            "end-effector distance from the start pose allowed at start",
            0.005,
            2.0,
        ),
    )
    start_tolerance_rad: float = field(
        default=0.35,
        metadata=setting(
            "MIS_START_ATOL",
            "rad",
            "end-effector angle from the start pose allowed at start",
            0.01,
            3.1416,
        ),
    )
    takeoff_altitude_m: float = field(
        default=2.0,
        metadata=setting(
            "MIS_TAKEOFF_ALT",
            "m",
            "takeoff height above home when the command gives none",
            0.5,
            20.0,
        ),
    )
    gcs_loss_time_s: float = field(
        default=10.0,
        metadata=setting(
            "COM_DL_LOSS_T",
            "s",
            "ground-station link loss time before the failsafe; 0 = off",
            0.0,
            300.0,
        ),
    )
    api_loss_time_s: float = field(
        default=1.0,
        metadata=setting(
            "COM_OF_LOSS_T",
            "s",
            "API (MAVSDK) link loss time before the failsafe; 0 = off",
            0.0,
            60.0,
        ),
    )
    failsafe_hold_s: float = field(
        default=5.0,
        metadata=setting(
            "COM_FAIL_ACT_T", "s", "link-loss failsafe: hold this long, then land", 0.0, 25.0
        ),
    )
    failure_injection: float = field(
        default=0.0,
        metadata=setting(
            "SYS_FAILURE_EN",
            "",
            "failure injection (MAV_CMD_INJECT_FAILURE): 0 refused, 1 applied",
            0.0,
            1.0,
            integer=True,
        ),
    )
    motor_failure_mode: float = field(
        default=1.0,
        metadata=setting(
            "CA_FAILURE_MODE",
            "",
            "motor failure: 0 ignore, 1 remove the failed motor from the allocation",
            0.0,
            1.0,
            integer=True,
        ),
    )


def _gain_spec(name: str, value: float, p: Param, description: str, path: tuple) -> ParamSpec:
    d = _f32(value)
    lo = _f32(d / p.below) if d != 0.0 else 0.0
    hi = _f32(p.above * d) if d > 0.0 else 1.0
    return ParamSpec(
        name=name, default=d, min=lo, max=hi, unit=p.unit, description=description, path=path
    )


def _expand(p: Param, prefix: str, value, path: tuple) -> list[ParamSpec]:
    """The parameters of one field: a scalar, or one per element of an array."""
    if not p.suffixes:
        return [_gain_spec(prefix + p.name, float(value), p, p.description, path)]
    values = np.asarray(value, dtype=float)
    if values.shape != (len(p.suffixes),):
        raise ParamError(f"{prefix + p.name}: {values.shape} values for {len(p.suffixes)} names")
    return [
        _gain_spec(prefix + p.name.format(sfx), v, p, f"{p.description}[{sfx}]", (*path, i))
        for i, (v, sfx) in enumerate(zip(values.tolist(), p.suffixes, strict=True))
    ]


def _section_specs(
    section: object, prefix: str, path: tuple, declared: dict[str, Param] | None = None
) -> list[ParamSpec]:
    specs: list[ParamSpec] = []
    for f in dataclasses.fields(section):  # type: ignore[arg-type]
        value, where = getattr(section, f.name), (*path, f.name)
        p = (declared or {}).get(f.name) or f.metadata.get(PARAM)
        grp: ParamGroup | None = f.metadata.get(PARAM_GROUP)
        if grp is not None:
            specs += _section_specs(value, f"{prefix}{grp.prefix}_", where, dict(grp.fields))
        elif isinstance(p, Param):
            specs += _expand(p, prefix, value, where)
    return specs


def gain_param_specs(config: ControllerConfig) -> list[ParamSpec]:
    """Parameters of every gain of Tables III-IV held in ``config``, defaults from it.

    Generated from the `controller.config.Param` metadata of its fields, in field
    order; each `ParamSpec.path` locates the value in ``config`` (`apply_param`).
    """
    return _section_specs(config, "", ())


def setting_param_specs(settings: AutopilotSettings | None = None) -> list[ParamSpec]:
    """Parameters of the autopilot's settings (``MIS_*``, ``COM_*``, ``SYS_*``, ``CA_*``)."""
    settings = settings or AutopilotSettings()
    return [
        dataclasses.replace(f.metadata[PARAM], default=_f32(getattr(settings, f.name)))
        for f in dataclasses.fields(settings)
    ]


def vehicle_param_store(config: ControllerConfig) -> ParamStore:
    """The vehicle's table: every gain of ``config``, then the autopilot's settings."""
    return ParamStore([*gain_param_specs(config), *setting_param_specs()])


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
    return _replaced(config, path, value)  # type: ignore[return-value]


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
