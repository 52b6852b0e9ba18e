"""Actuator models of the plant hardware: rotor ESCs and the arm servos' failsafe.

Pure numpy (no sockets or clocks).

* Rotors: PX4's normalised motor commands u in [0, 1] become thrust through
  the plant's own motor curve (`MotorCurve`): rotor speed omega = u omega_max
  as in Gazebo's motor model, thrust f = gamma_t omega^2 = f_max u^2 and drag
  torque gamma_d omega^2 = c f. It defaults to the rotor constants of
  ``bridge/robot.toml``, which the controller's allocation also reads; set on
  its own (``[motor]`` of `plant.config_file`) it simulates motors that differ
  from what the controller believes. A disarmed autopilot gives zero thrust
  whatever the channels say. The first order motor lag, when configured, is
  MuJoCo's actuator filter (``plant/mjcf.py``).
* Arm servos (`ArmServos`): when the torque command is stale (`bridge.lockstep.ArmWatchdog`)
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

Array = np.ndarray

#: Default bandwidth of the hold failsafe [rad/s] (4 Hz).
HOLD_BANDWIDTH_RAD_S = 2.0 * math.pi * 4.0


class MotorCurveError(ValueError):
    """An impossible motor curve."""


@dataclass(frozen=True)
class MotorCurve:
    """The rotors' curve: command u in [0, 1] -> speed omega = u omega_max -> thrust and drag.

    Attributes
    ----------
    thrust_coefficient_n_s2 : gamma_t, thrust f = gamma_t omega^2 [N s^2].
    drag_coefficient_nm_s2 : gamma_d, drag torque gamma_d omega^2 [N m s^2] about the rotor axis.
    max_speed_rad_s : omega_max, the speed at u = 1 [rad/s].
    """

    thrust_coefficient_n_s2: float
    drag_coefficient_nm_s2: float
    max_speed_rad_s: float

    def __post_init__(self) -> None:
        for name in ("thrust_coefficient_n_s2", "drag_coefficient_nm_s2", "max_speed_rad_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (math.isfinite(value) and value > 0.0):
                raise MotorCurveError(f"{name} must be finite and > 0, got {value!r}")
            object.__setattr__(self, name, float(value))

    @classmethod
    def from_description(cls, desc) -> MotorCurve:
        """The rotor constants of a `bridge.robot_description.RobotDescription`."""
        return cls(
            thrust_coefficient_n_s2=desc.thrust_coefficient_n_s2,
            drag_coefficient_nm_s2=desc.drag_coefficient_nm_s2,
            max_speed_rad_s=desc.max_speed_rad_s,
        )

    @property
    def max_thrust_n(self) -> float:
        """f_max = gamma_t omega_max^2 [N] (the MuJoCo actuator's ctrl range)."""
        return self.thrust_coefficient_n_s2 * self.max_speed_rad_s**2

    @property
    def drag_to_thrust_m(self) -> float:
        """c = gamma_d / gamma_t [m]: drag torque per newton of thrust (the actuator's gear)."""
        return self.drag_coefficient_nm_s2 / self.thrust_coefficient_n_s2

    def thrust_n(self, u: Array) -> Array:
        """Thrusts f = gamma_t (u omega_max)^2 = f_max u^2 [N] of commands u (clipped to [0, 1])."""
        u = np.clip(u, 0.0, 1.0)
        return self.max_thrust_n * u * u  # f_max u u: the controller's allocation's own bits


class RotorMotors:
    """Motor commands (8,) in [0, 1] -> rotor thrust (8,) [N], zero unless armed.

    Parameters
    ----------
    desc : `bridge.robot_description.RobotDescription` (its rotor constants: the default curve).
    curve : the plant's own `MotorCurve`; None: the description's.
    """

    def __init__(self, desc, curve: MotorCurve | None = None) -> None:
        self.curve = curve or MotorCurve.from_description(desc)

    def forces_n(self, motors: Array | None, *, armed: bool) -> Array:
        """Rotor thrusts (8,) [N]; ``motors`` None (no command yet) gives zero."""
        if motors is None or not armed:
            return np.zeros(8)
        return self.curve.thrust_n(np.asarray(motors, dtype=float))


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


class ArmServos:
    """The arm servos: the commanded torques, or their failsafe while the command is stale.

    Parameters
    ----------
    gains : the hold failsafe's gains.
    hold : True: hold the pose at the onset of staleness; False: go limp (zero torque).
    """

    def __init__(self, gains: HoldGains, *, hold: bool) -> None:
        self.gains = gains
        self.hold = hold
        self._q_hold: Array | None = None  # the pose held since the onset, None while fresh

    def torque_nm(
        self, *, stale: bool, q_rad: Array, dq_rad_s: Array, commanded_nm: Array
    ) -> Array:
        """Joint torques (6,) [N m] over the next frame, from the servos' encoders q, dq (6,)."""
        if not stale:
            self._q_hold = None
            return commanded_nm
        if self._q_hold is None:
            self._q_hold = q_rad.copy()
        if not self.hold:
            return np.zeros(6)
        return hold_torque_nm(
            q_rad=q_rad, dq_rad_s=dq_rad_s, q_hold_rad=self._q_hold, gains=self.gains
        )
