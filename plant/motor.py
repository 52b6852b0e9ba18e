"""Actuator models of the plant hardware: rotor ESCs and the arm servos' failsafe.

Pure numpy (no sockets or clocks).

* Rotors: PX4's normalised motor commands u in [0, 1] become thrust through
  the map of `controller.allocation.Allocation.force_from_command`
  (f = f_max u^2, rotor speed proportional to u as in Gazebo's motor model);
  a disarmed autopilot gives zero thrust whatever the channels say. The first
  order motor lag, when configured, is MuJoCo's actuator filter
  (``plant/mjcf.py``).
* Arm servos: when the torque command is stale (`bridge.lockstep.ArmWatchdog`)
  the servo either goes limp (zero torque) or holds the pose reached at the
  onset with a joint-space PD, tau = K_p (q_hold - q) - K_d dq, from the
  servos' own encoders (the true joint state). The gains place each joint,
  taken alone with its diagonal inertia M_ii, at a critically damped
  bandwidth omega: K_p = M_ii omega^2, K_d = 2 zeta M_ii omega. The torque is
  held over a whole frame, so omega dt must stay small (4 Hz at 5 ms: 0.13).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.allocation import Allocation

Array = np.ndarray

#: Default bandwidth of the hold failsafe [rad/s] (4 Hz).
HOLD_BANDWIDTH_RAD_S = 2.0 * math.pi * 4.0


class RotorMotors:
    """Motor commands (8,) in [0, 1] -> rotor thrust (8,) [N], zero unless armed.

    Parameters
    ----------
    desc : `bridge.robot_description.RobotDescription` (f_max of the rotors).
    """

    def __init__(self, desc) -> None:
        self._allocation = Allocation(desc)

    def forces_n(self, motors: Array | None, *, armed: bool) -> Array:
        """Rotor thrusts (8,) [N]; ``motors`` None (no command yet) gives zero."""
        if motors is None or not armed:
            return np.zeros(8)
        return self._allocation.force_from_command(np.asarray(motors, dtype=float))


@dataclass(frozen=True)
class HoldGains:
    """Joint-space PD gains of the hold failsafe: K_p (6,) [N m/rad], K_d (6,) [N m s/rad]."""

    kp: Array
    kd: Array

    @classmethod
    def from_inertia(
        cls,
        joint_inertia_kg_m2: Array,
        *,
        bandwidth_rad_s: float = HOLD_BANDWIDTH_RAD_S,
        damping_ratio: float = 1.0,
    ) -> HoldGains:
        """Gains K_p = M_ii omega^2, K_d = 2 zeta M_ii omega from the inertia diagonal (6,)."""
        m = np.asarray(joint_inertia_kg_m2, dtype=float)
        if not (bandwidth_rad_s > 0.0 and damping_ratio > 0.0 and np.all(m > 0.0)):
            raise ValueError("hold gains need positive inertia, bandwidth and damping ratio")
        return cls(kp=m * bandwidth_rad_s**2, kd=2.0 * damping_ratio * m * bandwidth_rad_s)


def hold_torque_nm(*, q_rad: Array, dq_rad_s: Array, q_hold_rad: Array, gains: HoldGains) -> Array:
    """Failsafe torque (6,) [N m] holding ``q_hold_rad``: K_p (q_hold - q) - K_d dq."""
    return gains.kp * (np.asarray(q_hold_rad) - q_rad) - gains.kd * np.asarray(dq_rad_s)
