"""Command parameters checked as the MAVLink spec and PX4 define them (pure).

Every COMMAND_LONG / COMMAND_INT the vehicle acts on passes `check_command` first;
a malformed one is answered MAV_RESULT_DENIED with a STATUSTEXT giving the reason
(`bridge.vehicle`), before anything reads it. The definitions are those of
MAVLink's ``common.xml`` (pymavlink carries them: ``enums["MAV_CMD"][id].param``):

* a parameter the spec gives values to takes exactly those: MAV_BOOL params
  ("values not equal to 0 or 1 are invalid"), ids and enumerations as whole
  numbers in their range, an interval as -1, 0 or a positive number;
* NaN only where the spec or PX4 gives it a meaning: yaw (param 4 of NAV_TAKEOFF,
  NAV_LAND, NAV_LOITER_UNLIM: "NaN to use the current system yaw heading mode"),
  NAV_TAKEOFF's altitude (PX4: ``MIS_TAKEOFF_ALT`` above home) and a position
  (PX4: "here"); and an unset optional value (MAVSDK sends NaN for every param
  it does not set, e.g. ARM_DISARM's param2);
* reserved parameters are ignored whatever they hold, as PX4 does (MAVSDK sends
  NaN, QGroundControl and MAVProxy 0).

This vehicle flies straight up and down where it is (`controller.autopilot.commander`),
so a takeoff, land or loiter *position* other than "here" (NaN, or 0 from clients
that zero unused fields) is refused rather than ignored; a yaw is accepted and
ignored (the vehicle keeps its heading), as PX4 does without a magnetometer. The
altitude of a takeoff is checked against the mission limits by the commander,
which knows home.

==========================  =================================================
command                     parameters accepted
==========================  =================================================
400 COMPONENT_ARM_DISARM    p1 0 or 1; p2 0, 21196 (force) or NaN
176 DO_SET_MODE             p1 mode flags 0-255; p2, p3 custom modes 0-255
300 MISSION_START           p1 first item >= 0; p2 last item >= 0 or NaN
193 DO_PAUSE_CONTINUE       p1 0 (pause) or 1 (continue)
17 NAV_LOITER_UNLIM         p4 yaw; p5-p7 here
22 NAV_TAKEOFF              p1 pitch, p3 flags: ignored if finite; p4 yaw;
                            p5, p6 here; p7 altitude AMSL or NaN
21 NAV_LAND                 p1 abort altitude >= 0 or NaN; p2 precision land 0
                            or NaN; p4 yaw; p5, p6 here; p7 finite or NaN
511 SET_MESSAGE_INTERVAL    p1 message id; p2 -1, 0 or > 0 us; p7 0-2 or NaN
510 GET_MESSAGE_INTERVAL    p1 message id
512 REQUEST_MESSAGE         p1 message id; p7 0-2 or NaN
520 REQUEST_AUTOPILOT_CAP.  p1 0 or 1
420 INJECT_FAILURE          p1 a FAILURE_UNIT, p2 a FAILURE_TYPE, p3 instance >= 0
==========================  =================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

ARM_FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM p2 that forces (PX4, MAVSDK kill())
MAX_MESSAGE_ID = 2**24 - 1  # MAVLink 2 message ids are 24 bits


def param_int(x: float) -> int:
    """A command parameter as an integer; NaN (MAVSDK's "unused") and infinities give -1."""
    return int(x) if math.isfinite(x) else -1


def _enum_values(name: str) -> frozenset[float]:
    """The values of a MAVLink enumeration (pymavlink's ``*_ENUM_END`` left out)."""
    entries = mavlink.enums[name].items()
    return frozenset(float(v) for v, e in entries if not e.name.endswith("ENUM_END"))


_FAILURE_UNITS = _enum_values("FAILURE_UNIT")
_FAILURE_TYPES = _enum_values("FAILURE_TYPE")

Params = tuple[float, ...]


def command_name(command: int) -> str:
    """``NAV_TAKEOFF`` for 22 (the MAV_CMD name without its prefix), else the number."""
    entry = mavlink.enums["MAV_CMD"].get(command)
    if entry is None or entry.name.endswith("ENUM_END"):
        return str(command)
    return entry.name.removeprefix("MAV_CMD_")


def check_command(command: int, p: Params) -> str | None:
    """Why the params 1-7 ``p`` of ``command`` are malformed, or None if they are not.

    Commands without a rule here are not checked (the vehicle answers them
    UNSUPPORTED).
    """
    rule = _RULES.get(command)
    return None if rule is None else rule(p)


# ------------------------------------------------------------------ the pieces


def _show(x: float) -> str:
    return f"{x:g}"


def _whole(x: float, name: str, lo: float, hi: float) -> str | None:
    if not (math.isfinite(x) and x == int(x) and lo <= x <= hi):
        return f"{name} {_show(x)} is not a whole number in [{lo:g}, {hi:g}]"
    return None


def _one_of(x: float, name: str, allowed: tuple[float, ...], nan_ok: bool = False) -> str | None:
    if (nan_ok and math.isnan(x)) or x in allowed:
        return None
    values = " or ".join(_show(v) for v in allowed) + (" or NaN" if nan_ok else "")
    return f"{name} {_show(x)} is not {values}"


def _finite_or_nan(x: float, name: str) -> str | None:
    return None if math.isnan(x) or math.isfinite(x) else f"{name} {_show(x)} is not finite"


def _here(x: float, name: str) -> str | None:
    if math.isnan(x) or x == 0.0:
        return None
    return f"{name} {_show(x)}: only here (NaN) is supported, the vehicle moves straight up/down"


def _first(*reasons: str | None) -> str | None:
    return next((r for r in reasons if r is not None), None)


def _message_id(x: float) -> str | None:
    return _whole(x, "param1 (message id)", 0, MAX_MESSAGE_ID)


def _target(x: float) -> str | None:
    return None if math.isnan(x) else _whole(x, "param7 (target address)", 0, 2)


# ------------------------------------------------------------------- the rules


def _arm(p: Params) -> str | None:
    return _first(
        _one_of(p[0], "param1 (arm)", (0.0, 1.0)),
        _one_of(p[1], "param2 (force)", (0.0, float(ARM_FORCE_MAGIC)), nan_ok=True),
    )


def _set_mode(p: Params) -> str | None:
    return _first(
        _whole(p[0], "param1 (mode flags)", 0, 255),
        _whole(p[1], "param2 (custom mode)", 0, 255),
        _whole(p[2], "param3 (custom sub mode)", 0, 255),
    )


def _mission_start(p: Params) -> str | None:
    return _first(
        _whole(p[0], "param1 (first item)", 0, 65535),
        None if math.isnan(p[1]) else _whole(p[1], "param2 (last item)", 0, 65535),
    )


def _pause_continue(p: Params) -> str | None:
    return _one_of(p[0], "param1 (continue)", (0.0, 1.0))


def _position(p: Params, *, altitude: bool) -> str | None:
    z = _here(p[6], "param7 (altitude)") if altitude else None
    return _first(
        _finite_or_nan(p[3], "param4 (yaw)"),
        _here(p[4], "param5 (latitude)"),
        _here(p[5], "param6 (longitude)"),
        z,
    )


def _loiter(p: Params) -> str | None:
    return _position(p, altitude=True)


def _takeoff(p: Params) -> str | None:
    return _first(
        _finite_or_nan(p[0], "param1 (pitch)"),
        _finite_or_nan(p[2], "param3 (flags)"),
        _position(p, altitude=False),
        _finite_or_nan(p[6], "param7 (altitude)"),
    )


def _land(p: Params) -> str | None:
    abort = None if math.isnan(p[0]) or (math.isfinite(p[0]) and p[0] >= 0.0) else "x"
    return _first(
        abort and f"param1 (abort altitude) {_show(p[0])} is not >= 0 or NaN",
        _one_of(p[1], "param2 (precision land mode)", (0.0,), nan_ok=True),
        _position(p, altitude=False),
        _finite_or_nan(p[6], "param7 (ground altitude)"),
    )


def _set_interval(p: Params) -> str | None:
    interval = p[1]
    bad = not math.isfinite(interval) or (interval < 0.0 and interval != -1.0)
    return _first(
        _message_id(p[0]),
        f"param2 (interval) {_show(interval)} is not -1, 0 or > 0 us" if bad else None,
        _target(p[6]),
    )


def _get_interval(p: Params) -> str | None:
    return _message_id(p[0])


def _request_message(p: Params) -> str | None:
    return _first(_message_id(p[0]), _target(p[6]))


def _request_capabilities(p: Params) -> str | None:
    return _one_of(p[0], "param1 (request)", (0.0, 1.0))


def _inject_failure(p: Params) -> str | None:
    unit, kind = p[0], p[1]
    return _first(
        None if unit in _FAILURE_UNITS else f"param1 (unit) {_show(unit)} is not a FAILURE_UNIT",
        None if kind in _FAILURE_TYPES else f"param2 (type) {_show(kind)} is not a FAILURE_TYPE",
        _whole(p[2], "param3 (instance)", 0, 255),
    )


_RULES: dict[int, Callable[[Params], str | None]] = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: _arm,
    mavlink.MAV_CMD_DO_SET_MODE: _set_mode,
    mavlink.MAV_CMD_MISSION_START: _mission_start,
    mavlink.MAV_CMD_DO_PAUSE_CONTINUE: _pause_continue,
    mavlink.MAV_CMD_NAV_LOITER_UNLIM: _loiter,
    mavlink.MAV_CMD_NAV_TAKEOFF: _takeoff,
    mavlink.MAV_CMD_NAV_LAND: _land,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: _set_interval,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: _get_interval,
    mavlink.MAV_CMD_REQUEST_MESSAGE: _request_message,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _request_capabilities,
    mavlink.MAV_CMD_INJECT_FAILURE: _inject_failure,
}
