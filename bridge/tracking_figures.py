"""The tracking-figures STATUSTEXT: how well a mission was flown, in one line.

The controller sends it once at the end of a mission
(`controller.autopilot.navigator` accumulates the figures); the mission client
(`mission.client`) and the launcher read it back. At most 50 characters::

    EE pk 2.93cm rms 0.99cm ori pk 0.050 rms 0.020

``pk`` is the peak of |p_e,d - p_e| [cm], ``rms`` its RMS, ``ori`` the same two
figures of the norm of the orientation error [rad] (eq. 18).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_FIGURES_RX = re.compile(
    r"^EE pk (?P<pk>[0-9.]+)cm rms (?P<rms>[0-9.]+)cm "
    r"ori pk (?P<opk>[0-9.]+) rms (?P<orms>[0-9.]+)$"
)


@dataclass(frozen=True)
class TrackingFigures:
    """End-effector tracking figures of one mission [m, rad] (`controller.autopilot.navigator`)."""

    pos_peak_m: float
    pos_rms_m: float
    ori_peak_rad: float
    ori_rms_rad: float


def figures_text(f: TrackingFigures) -> str:
    """The STATUSTEXT of ``f`` (<= 50 characters for errors below 10 m and pi rad)."""
    return (
        f"EE pk {100.0 * f.pos_peak_m:.2f}cm rms {100.0 * f.pos_rms_m:.2f}cm "
        f"ori pk {f.ori_peak_rad:.3f} rms {f.ori_rms_rad:.3f}"
    )


def parse_figures(text: str) -> TrackingFigures | None:
    """The figures in a STATUSTEXT written by :func:`figures_text`, or None if it is not one."""
    m = _FIGURES_RX.match(text.strip())
    if m is None:
        return None
    return TrackingFigures(
        pos_peak_m=float(m["pk"]) / 100.0,
        pos_rms_m=float(m["rms"]) / 100.0,
        ori_peak_rad=float(m["opk"]),
        ori_rms_rad=float(m["orms"]),
    )
