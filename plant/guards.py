"""Physics guards of the plant: divergence of the simulation, and crash detection.

Pure (no sockets, clocks or files): the plant shell (`plant.node`) and the
in-process run (`deploy.scenario`) judge the MuJoCo state after each frame.

`physics_fault` reads MuJoCo's warning counters after a frame: on a NaN,
infinite or huge (> 1e10) position, velocity or acceleration MuJoCo prints
"Nan, Inf or huge value in QACC/QVEL/QPOS", *resets the data* (time 0,
``qpos0``) and carries on. It also trips on any other MuJoCo warning and on a
finite but physically absurd state (`StateBounds`: far outside the workspace,
speeds and rates no vehicle reaches). The plant must not continue from either,
so the shell exits (`plant.node.EXIT_DIVERGED`) and the in-process run ends
with a ``diverged`` outcome (`deploy.scenario.Outcome`). `CrashDetector` reports the vehicle
hitting the floor faster than a limit, or tilting past a limit (a flip).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

_STATE_WARNINGS = {
    mujoco.mjtWarning.mjWARN_BADQPOS: "QPOS",
    mujoco.mjtWarning.mjWARN_BADQVEL: "QVEL",
    mujoco.mjtWarning.mjWARN_BADQACC: "QACC",
}


@dataclass(frozen=True)
class StateBounds:
    """Bounds of a physically possible state of the aerial manipulator (docs/assumptions.md).

    Far beyond anything flight, a crash or a limp arm produces, and far below
    what breaks the sensor models (the ISA barometer holds to 11 km) or MuJoCo
    (1e10): a state outside them is a simulation that has lost the vehicle.

    Attributes
    ----------
    max_distance_m : vehicle CoM distance from the world origin [m] (the workspace is a few m).
    max_speed_m_s : vehicle CoM speed [m/s] (free fall from 1 km reaches ~140 m/s in vacuum;
        multirotors fly below ~40 m/s).
    max_body_rate_rad_s : vehicle angular rate [rad/s] (PX4's acro limit is 1800 deg/s = 31 rad/s).
    max_joint_rate_rad_s : any arm joint rate [rad/s] (servos turn below ~10 rad/s; a limp wrist
        under eq. (74) stays below ~20 rad/s, one without friction below ~700 rad/s).
    """

    max_distance_m: float = 1000.0
    max_speed_m_s: float = 200.0
    max_body_rate_rad_s: float = 200.0
    max_joint_rate_rad_s: float = 2000.0


DEFAULT_STATE_BOUNDS = StateBounds()


def physics_fault(data: mujoco.MjData, bounds: StateBounds = DEFAULT_STATE_BOUNDS) -> str | None:
    """Why the physics state can no longer be trusted after a step; None if it can.

    The one divergence test of the plant process (`plant.node`) and the
    in-process run (`deploy.scenario.run_in_process`). MuJoCo's check of
    qpos/qvel/qacc (NaN, Inf or > 1e10) resets the data and leaves its warning
    counter at 1 (the reset clears the counters, then the check counts
    itself), so any non-zero counter means "reset during the step". A NaN
    control (mjWARN_BADCTRL: MuJoCo zeroes the controls) means an invalid value
    got past the plant's validation, which is a bug worth stopping for too; so
    is any other MuJoCo warning (full contact or constraint buffers, a bad
    inertia). Non-finite qpos/qvel covers MuJoCo's auto-reset being off, and
    ``bounds`` a state that is finite but physically absurd.
    """
    counts = data.warning.number  # one array read: each data.warning[i] costs ~1 us
    if counts.any():
        for warning, what in _STATE_WARNINGS.items():
            if counts[warning]:
                return (
                    f"MuJoCo warning: a NaN, Inf or huge value in {what} at DOF "
                    f"{data.warning[warning].lastinfo}; MuJoCo reset the state"
                )
        if counts[mujoco.mjtWarning.mjWARN_BADCTRL]:
            return (
                "MuJoCo warning: a NaN, Inf or huge control reached actuator "
                f"{data.warning[mujoco.mjtWarning.mjWARN_BADCTRL].lastinfo}"
            )
        warning = mujoco.mjtWarning(int(np.flatnonzero(counts)[0]))
        return f"MuJoCo warning: {warning.name} (info {data.warning[warning].lastinfo})"
    qpos, qvel = data.qpos.tolist(), data.qvel.tolist()  # floats: math below is ~10x numpy's
    if not all(map(math.isfinite, qpos + qvel)):
        return "non-finite qpos or qvel"
    x, y, z = qpos[0:3]
    if (r := math.sqrt(x * x + y * y + z * z)) > bounds.max_distance_m:
        return (
            f"vehicle position {r:.3g} m from the origin, outside the workspace "
            f"(limit {bounds.max_distance_m:g} m)"
        )
    vx, vy, vz, wx, wy, wz = qvel[0:6]
    if (v := math.sqrt(vx * vx + vy * vy + vz * vz)) > bounds.max_speed_m_s:
        return f"vehicle speed {v:.3g} m/s (limit {bounds.max_speed_m_s:g} m/s)"
    if (w := math.sqrt(wx * wx + wy * wy + wz * wz)) > bounds.max_body_rate_rad_s:
        return f"vehicle angular rate {w:.3g} rad/s (limit {bounds.max_body_rate_rad_s:g} rad/s)"
    dq = max(map(abs, qvel[6:]))
    if dq > bounds.max_joint_rate_rad_s:
        i = [abs(v) for v in qvel[6:]].index(dq)
        return f"joint {i + 1} rate {dq:.3g} rad/s (limit {bounds.max_joint_rate_rad_s:g} rad/s)"
    return None


class CrashConfigError(ValueError):
    """An impossible crash-detection setting."""


@dataclass(frozen=True)
class CrashConfig:
    """What counts as a crash.

    Attributes
    ----------
    max_impact_speed_m_s : the vehicle touching the floor faster than this [m/s]
        (its speed at the end of the last frame without floor contact).
    max_tilt_rad : tilt of the body z axis from the world z axis beyond this [rad]
        (pi/2: upside down past horizontal, a flip).
    """

    max_impact_speed_m_s: float = 2.0
    max_tilt_rad: float = math.pi / 2

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_impact_speed_m_s) and self.max_impact_speed_m_s > 0.0):
            raise CrashConfigError(
                f"max impact speed must be finite and > 0 m/s, got {self.max_impact_speed_m_s}"
            )
        if not 0.0 < self.max_tilt_rad <= math.pi:
            raise CrashConfigError(
                f"max tilt must be in (0, 180] deg, got {math.degrees(self.max_tilt_rad):g} deg"
            )


@dataclass(frozen=True)
class Crash:
    """A crash: when [us, simulated] and why."""

    t_us: int
    reason: str


class CrashDetector:
    """Latches the first crash of a run (floor impact too fast, or tilt too large).

    Parameters
    ----------
    model : the MuJoCo model (``plant/mjcf.py``: a ``floor`` geom that only the
        robot's geoms touch, a free-flying ``vehicle`` body whose free joint is
        qpos[0:7], qvel[0:6]).
    config : the limits.
    """

    def __init__(self, model: mujoco.MjModel, config: CrashConfig | None = None) -> None:
        self.config = config or CrashConfig()
        self._floor = model.geom("floor").id
        self._speed_before = 0.0  # speed at the end of the last frame without floor contact
        self.crash: Crash | None = None

    def update(self, data: mujoco.MjData, t_us: int) -> Crash | None:
        """Judge the state after a frame at simulated time ``t_us`` [us]; a new crash or None."""
        v = data.qvel[0:3]
        speed = math.sqrt(v.dot(v))  # np.linalg.norm's arithmetic without its checks (~1.3 us)
        _, x, y, _ = data.qpos[3:7].tolist()  # quaternion w, x, y, z at qpos[3:7]
        tilt = math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (x * x + y * y))))
        ncon = data.ncon
        touching = bool(ncon) and bool(np.any(data.contact.geom[:ncon] == self._floor))
        reason = None
        if touching and self._speed_before > self.config.max_impact_speed_m_s:
            reason = (
                f"hit the floor at {self._speed_before:.2f} m/s "
                f"(limit {self.config.max_impact_speed_m_s:.2f} m/s)"
            )
        elif tilt > self.config.max_tilt_rad:
            reason = (
                f"tilted {math.degrees(tilt):.0f} deg "
                f"(limit {math.degrees(self.config.max_tilt_rad):.0f} deg)"
            )
        if not touching:
            self._speed_before = speed
        if reason is None or self.crash is not None:
            return None
        self.crash = Crash(t_us=t_us, reason=reason)
        return self.crash
