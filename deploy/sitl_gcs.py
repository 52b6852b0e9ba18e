"""``amsitl sitl --gcs``: plant and controller for an operator at a ground station.

The launcher (`deploy.sitl.Launcher`) runs the plant and the controller as in
every SITL run, with no mission client: the controller comes up disarmed in
HOLD at its start gate, and the plant waits at its t = 0 hover for as long as
the operator needs (``amsitl plant --start-timeout 0``). The station uploads a
mission (`mission.export` writes one for it), arms and switches to mission
mode; the gate opens then, so the helix and eq. (73)'s clocks start with the
mission exactly as in ``amsitl sitl``'s own runs. Paced at real time by default
(``--speed-factor``), because a person is flying it.

The ground-station link is PX4's: the vehicle sends to UDP 127.0.0.1:14550,
where QGroundControl listens by default (MAVProxy: ``--master=udpin:127.0.0.1:14550``);
MAVSDK's API link stays on 14540+N. Ctrl-C (or SIGTERM) is the run's normal
end: both processes are stopped, and ``results.json`` covers what was flown
(truth metrics from t = 0, the gate's opening, to the last control step), with
each mission the vehicle completed: its sim time and the figures it sent.

This module holds what only this mode needs: the operator's banner and the
missions read back from the controller's log lines.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

GCS_PORT = 14550  # PX4's ground-station port (QGroundControl's default)
_ACCEPTED = re.compile(r"mission accepted: (\w+), (\d+) items, ([\d.]+) s")
_COMPLETE = re.compile(r"mission complete at sim t=([\d.]+) s: (.+)$")


def banner(*, gcs_port: int, api_port: int, speed_factor: float | None) -> list[str]:
    """What the operator needs to connect, one sentence per line."""
    pace = "unpaced" if speed_factor is None else f"{speed_factor:g}x real time"
    return [
        f"ground station link: UDP 127.0.0.1:{gcs_port} (QGroundControl finds it by itself; "
        f"MAVProxy: mavproxy.py --master=udpin:127.0.0.1:{gcs_port})",
        f"MAVSDK: udpin://127.0.0.1:{api_port}; paced at {pace}",
        "the vehicle waits disarmed in HOLD at its t = 0 hover: upload a mission "
        "(amsitl mission export), arm, switch to mission mode; Ctrl-C ends the run",
    ]


def missions_flown(controller_lines: Iterable[str]) -> list[dict]:
    """The missions the controller accepted and completed, from its log lines, in order.

    Each: ``kind``, ``items``, ``duration_s`` (mission time), ``complete_sim_t_s``
    (None if it did not complete) and ``figures_from_vehicle`` (its STATUSTEXT,
    parsed by `bridge.tracking_figures.parse_figures`, or None).
    """
    from bridge.tracking_figures import parse_figures

    out: list[dict] = []
    for line in controller_lines:
        if m := _ACCEPTED.search(line):
            out.append(
                {
                    "kind": m[1],
                    "items": int(m[2]),
                    "duration_s": float(m[3]),
                    "complete_sim_t_s": None,
                    "figures_from_vehicle": None,
                }
            )
        elif (m := _COMPLETE.search(line)) and out:
            figures = parse_figures(m[2])
            out[-1]["complete_sim_t_s"] = float(m[1])
            out[-1]["figures_from_vehicle"] = None if figures is None else vars(figures)
    return out
