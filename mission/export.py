"""End-effector missions as ground-station files (QGC WPL 110), so an operator uploads them.

``amsitl mission export helix|FILE --out plan.waypoints`` writes the mission's
items (`mission.encoding`) as a QGC WPL 110 text file: a ``QGC WPL 110`` line,
then one line per item, 12 tab-separated fields::

    seq  current  frame  command  param1..param4  x  y  z  autocontinue

Two stations, two readers, one rule for x, y. MAVProxy's ``wp load``
(pymavlink ``MAVWPLoader``, whitespace-split) and QGroundControl's plan import
(``MissionItem::load``, tab-split) both read x, y as doubles and, when they
send MISSION_ITEM_INT, multiply them by 1e7 and truncate for every item with a
position: QGC for any frame but MAV_FRAME_MISSION (``PlanManager``), MAVProxy
for commands that have a location (``wp_to_mission_item_int``), which our
LOCAL_ENU commands 31000 and 31005 have. That is the global-frame scale,
although common.xml gives local frames 1e4; so the file holds the int32 (0.1 mm)
of the item times 1e-7, picked so that the station's ``int(x * 1e7)`` is that
int32 exactly. Items in MAV_FRAME_MISSION (x = y = 0) are written as integers,
which both send unscaled. Params and z are float32 values, written exactly.

The stations differ in one thing: QGC takes the first line of a 110 file as
the planned home position and does not upload it (``MissionController::
_loadTextMissionFile``), MAVProxy uploads every line. ``station = "qgc"``
therefore puts a home line (NAV_WAYPOINT at the plant's geodetic origin) first;
``"mavproxy"`` (the default) does not. Either way, what the vehicle receives is
`mission.encoding.encode`'s items bit for bit (tested for MAVProxy's reader).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from bridge.mission_items import MissionItem
from mission.encoding import MAV_FRAME_MISSION

HEADER = "QGC WPL 110"
#: The stations' scale of x, y (param5, param6) into MISSION_ITEM_INT.
STATION_SCALE = 1e7
STATIONS = ("mavproxy", "qgc")
_MAV_CMD_NAV_WAYPOINT = 16
_MAV_FRAME_GLOBAL = 0


class ExportError(ValueError):
    """A mission that cannot be written for the station asked for."""


def station_value(x: int) -> float:
    """The double a station turns back into ``x`` by ``int(value * 1e7)`` (truncation).

    Parameters
    ----------
    x : int32 field of a MISSION_ITEM_INT (0.1 mm for our local-frame items).
    """
    value = x / STATION_SCALE
    toward = math.inf if x >= 0 else -math.inf  # truncation loses towards 0: step away
    for _ in range(4):
        if int(value * STATION_SCALE) == x:
            return value
        value = math.nextafter(value, toward)
    raise ExportError(f"no double turns back into {x} by int(x * 1e7)")  # never for int32


def _number(v: float) -> str:
    """Shortest text that parses back to the same double (float32 values stay exact)."""
    return repr(float(v))


def waypoint_lines(
    items: Sequence[MissionItem], *, station: str = "mavproxy", home=None
) -> list[str]:
    """The lines of the QGC WPL 110 file of ``items`` for ``station`` (mavproxy | qgc).

    ``home`` (`bridge.frames.GeodeticOrigin`, default PX4's SITL home) is the
    planned home line a QGC file starts with.
    """
    if station not in STATIONS:
        raise ExportError(f"station must be one of {STATIONS}, got {station!r}")
    lines = [HEADER]
    if station == "qgc":
        from bridge.frames import PX4_SITL_HOME

        h = home or PX4_SITL_HOME
        fields = [0, 0, _MAV_FRAME_GLOBAL, _MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0]
        lines.append(
            "\t".join(map(str, fields))
            + f"\t{_number(h.lat_deg)}\t{_number(h.lon_deg)}\t{_number(h.alt_msl_m)}\t1"
        )
    offset = 1 if station == "qgc" else 0
    for it in items:
        if it.frame == MAV_FRAME_MISSION:
            x, y = str(it.x), str(it.y)
        else:
            x, y = _number(station_value(it.x)), _number(station_value(it.y))
        fields = [
            str(it.seq + offset),
            str(it.current),
            str(it.frame),
            str(it.command),
            *(_number(p) for p in (it.param1, it.param2, it.param3, it.param4)),
            x,
            y,
            _number(it.z),
            str(it.autocontinue),
        ]
        lines.append("\t".join(fields))
    return lines


def write_waypoints(
    items: Sequence[MissionItem], path: str | Path, *, station: str = "mavproxy"
) -> Path:
    """Write ``items`` as a QGC WPL 110 file for ``station``; the path written."""
    path = Path(path)
    text = "\n".join(waypoint_lines(items, station=station)) + "\n"
    path.write_text(text)
    return path
