"""The plant core: MuJoCo stepping at 1 kHz with the paper's disturbances and noise.

Pure simulation (no sockets, clocks or files): the in-process runner and the
plant process shell both drive this class. Controls are held (zero-order hold)
between `set_controls` calls; every `step` applies the aerodynamic wrench -d of
eq. (73) at the vehicle CoM, evaluated from the state at the start of the step,
and the joint friction of eq. (74) as a joint damping that MuJoCo integrates
implicitly (`Plant._apply_joint_friction`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from bridge.geometry import (
    rotation_from_quat_wxyz,
    xi_dot_from_mujoco,
    xi_from_mujoco,
)
from bridge.robot_description import RobotDescription
from plant.disturbances import DisturbanceConfig
from plant.mjcf import DEFAULT_INTEGRATOR, Payload, generate_mjcf
from plant.motor import MotorCurve


@dataclass(frozen=True)
class MeasurementNoise:
    """Zero-mean Gaussian noise of the pose feed (paper Sec. 6), standard deviations."""

    vehicle_position_m: float = 1e-3
    vehicle_orientation_rad: float = 5e-3
    joint_rad: float = 5e-4

    def std_vector(self) -> np.ndarray:
        """(12,) per-component std of xi = [p_b, phi_b, q]."""
        return np.repeat(
            [self.vehicle_position_m, self.vehicle_orientation_rad, self.joint_rad], [3, 3, 6]
        )


class PoseFeedNoise:
    """The noise of the pose feed: the one definition of its random draws.

    Sample k of a run is xi_k + N(0, diag(std)^2), with one draw of 12 normals
    per sample from ``numpy.random.default_rng(seed)`` and nothing else drawn
    from that generator. The plant process draws one sample per frame from
    frame 0 (`plant.frame_builder.FrameBuilder`) and the in-process run one per control
    step from step 0 (`deploy.scenario.run_in_process`); with a 5 ms frame both
    see the same sequence, which is what makes the two runs identical.

    Parameters
    ----------
    noise : standard deviations; None = noise-free (the generator is not used).
    seed : seed of the generator.
    """

    def __init__(self, noise: MeasurementNoise | None, seed: int) -> None:
        self.noise = noise
        self._std = None if noise is None else noise.std_vector()
        self._rng = np.random.default_rng(seed)

    def sample(self, xi: np.ndarray) -> np.ndarray:
        """The next noisy sample (12,) of the true configuration xi (12,)."""
        if self._std is None:
            return np.array(xi, dtype=float)
        return xi + self._rng.normal(size=12) * self._std


class Plant:
    """The aerial manipulator in MuJoCo.

    Parameters
    ----------
    desc : robot description.
    disturbances : eq. (73)-(74) settings (paper defaults).
    timestep_s : physics step (1 ms).
    integrator : MuJoCo integrator (`plant.mjcf.INTEGRATORS`; default ``implicit``).
    payload : an unmodelled point mass on the last link (`plant.mjcf.Payload`); None: none.
    motor : the rotors' curve (`plant.motor.MotorCurve`); None: the description's.
    """

    def __init__(
        self,
        desc: RobotDescription,
        *,
        disturbances: DisturbanceConfig | None = None,
        timestep_s: float = 0.001,
        integrator: str = DEFAULT_INTEGRATOR,
        payload: Payload | None = None,
        motor: MotorCurve | None = None,
    ) -> None:
        self.desc = desc
        self.model = mujoco.MjModel.from_xml_string(
            generate_mjcf(
                desc, timestep_s=timestep_s, integrator=integrator, payload=payload, motor=motor
            )
        )
        # Sensors are read only by the HIL shell (it asks for them explicitly).
        self.data = mujoco.MjData(self.model)
        self.disturbances = disturbances or DisturbanceConfig()
        self._vehicle = self.model.body("vehicle").id
        self._ee = self.model.site("ee").id
        self.disturbance_W = np.zeros(6)  # d of eq. (73) applied (as -d) in the last step
        self._cache_step_views()
        self.reset()

    def _cache_step_views(self) -> None:
        """Views into MjData and scratch buffers `step` uses (1000 calls per simulated s).

        MjData's arrays never move, so views taken once stay valid; each attribute
        lookup on MjData builds a new numpy wrapper (~0.1 us), each temporary ~0.3 us.
        """
        data = self.data
        self._quat = data.qpos[3:7]
        self._v_W = data.qvel[0:3]
        self._omega_B = data.qvel[3:6]
        self._dq = data.qvel[6:]
        self._xfrc_vehicle = data.xfrc_applied[self._vehicle]
        self._joint_damping = self.model.dof_damping[6:]  # this plant's own model: ours to set
        self._ctrl_lo, self._ctrl_hi = self.model.actuator_ctrlrange.T.copy()

    @property
    def timestep_s(self) -> float:
        """Physics step [s]."""
        return float(self.model.opt.timestep)

    @property
    def t_s(self) -> float:
        """Simulated time [s]."""
        return float(self.data.time)

    def reset(self) -> None:
        """Back to the ``hover`` keyframe at t = 0."""
        mujoco.mj_resetDataKeyframe(self.model, self.data, self.model.key("hover").id)
        mujoco.mj_forward(self.model, self.data)
        self.disturbance_W = np.zeros(6)

    def set_controls(self, rotor_forces_n: np.ndarray, joint_torques_nm: np.ndarray) -> None:
        """Rotor thrusts (8,) [N] and joint torques (6,) [N m], held until the next call.

        MuJoCo clips them to the actuator ranges ([0, f_max], +-max torque).
        """
        self.data.ctrl[:8] = rotor_forces_n
        self.data.ctrl[8:] = joint_torques_nm

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps."""
        model, data, dist = self.model, self.data, self.disturbances
        aerodynamic, friction = dist.aerodynamic_enabled, dist.joint_friction_enabled
        mj_step = mujoco.mj_step  # bound once: the loop runs 1000 times per simulated second
        for _ in range(n):
            if aerodynamic:
                self._apply_aerodynamic_wrench(dist)
            if friction:
                self._apply_joint_friction(dist)
            mj_step(model, data)

    def _apply_aerodynamic_wrench(self, dist: DisturbanceConfig) -> None:
        """Apply -d of eq. (73) at the vehicle CoM (world force and torque), d from this state."""
        t_s = self.data.time
        if t_s < dist.t_w_s:
            d = np.zeros(6)  # before the onset: no rotation needed
        else:
            omega_W = rotation_from_quat_wxyz(self._quat).dot(self._omega_B)
            d = dist.aerodynamic_wrench(t_s, self._v_W, omega_W)
        np.negative(d, out=self._xfrc_vehicle)
        self.disturbance_W = d

    def _apply_joint_friction(self, dist: DisturbanceConfig) -> None:
        """Eq. (74), tau_f = -F ||dq|| dq with F = f I, as the joint damping b = f ||dq_k||.

        MuJoCo's damping force is -b dq; with b from the state at the start of step
        k it is eq. (74) there. Applied explicitly, eq. (74)'s slope 2 f ||dq|| makes
        the step unstable on the light wrist above ~6 rad/s (1/(M^-1)_ii ~ 1.3e-4
        kg m^2): a limp arm gets there within a second. ``implicitfast``, ``implicit``
        and ``Euler`` integrate damping implicitly, dq_k+1 = (M + h B)^-1 (M dq_k + h
        tau), and with B >= 0 friction then only ever removes kinetic energy, at any
        speed and step. The coefficient is lagged one step, so the step differs from
        the explicit one by O(h^2) per step (first order, as eq. (74) applied
        explicitly: tests/unit/test_physics.py). RK4 evaluates the damping at its
        four stages, explicitly: stable only below ~3x the explicit speed limit.
        """
        dq = self._dq
        self._joint_damping.fill(dist.joint_friction_gain * math.sqrt(dq.dot(dq)))

    # ------------------------------------------------------------------ state
    def xi(self) -> np.ndarray:
        """True configuration xi (12,)."""
        return xi_from_mujoco(self.data.qpos)

    def xi_dot(self) -> np.ndarray:
        """True rates dxi (12,)."""
        return xi_dot_from_mujoco(self.xi(), self.data.qvel)

    def end_effector_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """True end-effector position (3,) [m] and orientation (3, 3) at the current qpos."""
        mujoco.mj_kinematics(self.model, self.data)  # mj_step leaves poses of the step's start
        return self.data.site_xpos[self._ee].copy(), self.data.site_xmat[self._ee].reshape(
            3, 3
        ).copy()

    def applied_controls(self) -> np.ndarray:
        """The controls (14,) after MuJoCo's clipping to the actuator ranges."""
        return np.clip(self.data.ctrl, self._ctrl_lo, self._ctrl_hi)
