"""The control loop core: estimator, law, trajectory and applied-input bookkeeping.

Pure (no sockets, clocks or files). The in-process runner
(`deploy.scenario.run_in_process`) and the controller process
(`controller.node`) both drive one `ControlLoop`, so the two share every line
of control logic; they differ only in where the measurement comes from and
where the commands go.

One control step (``ControlLoop.step(t_us, xi_meas)``):

1. the first finite measurement starts the loop: the estimator and the law are
   reset at rest at that measurement, with the input that balances gravity
   there (u0 = g(xi), eq. 11 at rest) as the input applied before t = 0 — the
   controller knows no more than its own model and its first sample;
2. the estimator predicts with the input applied over the last period and
   corrects with ``xi_meas`` (a non-finite sample is skipped: prediction only,
   `controller.observer`); the first finite sample after `MAX_PREDICTED_STEPS`
   or more skipped ones re-anchors the estimate at it (``reanchor``: the pose
   taken, the predicted rates kept);
3. the law runs on the estimate and the reference at t;
4. unless the law reports non-finite inputs (outputs then held), the rotor
   forces go through the actuator channel: with ``float32_motor_commands`` the
   command u = sqrt(f / f_max) is rounded to float32 as on the
   HIL_ACTUATOR_CONTROLS wire and the force is what the plant's motor model
   makes of it (f = f_max u^2); the estimator is told the input the plant will
   really apply (forces after the channel, joint torques clipped to the
   servo limits).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.allocation import Allocation
from controller.config import ControllerConfig
from controller.filters import FirstOrderDifferentiator
from controller.interfaces import EndEffectorReference, ReferenceTrajectory, Status
from controller.laws import make_law
from controller.model import RobotModel
from controller.observer import generalized_input, make_estimator

Array = np.ndarray

#: Invalid samples (prediction only) after which a valid one re-anchors the estimate:
#: 0.1 s at 200 Hz. Shorter gaps are corrected as usual (measured harmless).
MAX_PREDICTED_STEPS = 20


def sim_time_s(t_us: int) -> float:
    """Simulated time [s] of a frame time [us]: the one conversion both runners use."""
    return t_us * 1e-6


def float32_motor_channel(allocation: Allocation, forces_n: Array) -> tuple[Array, Array]:
    """Rotor forces (8,) [N] -> (commands u (8,) as float32 values, forces the plant applies).

    u = sqrt(f / f_max) rounded to float32 (HIL_ACTUATOR_CONTROLS ``controls``),
    then f = f_max u^2 as `plant.motor.RotorMotors` computes it from the decoded
    float32, so the in-process run and the processes apply the same bits.
    """
    u = allocation.command_from_force(forces_n).astype(np.float32).astype(np.float64)
    return u, allocation.force_from_command(u)


@dataclass(frozen=True)
class LoopOutput:
    """What one control step produces, and what is logged about it.

    Attributes
    ----------
    rotor_forces_n : (8,) thrusts the plant should apply [N] (held when not ``applied``).
    motor_commands : (8,) normalised commands u in [0, 1] of those thrusts.
    joint_torques_nm : (6,) arm torques [N m], as commanded (the servos clip them).
    status : the law's status this step.
    applied : False when the outputs are held from the previous step.
    ref : the end-effector reference at this step.
    xi_r : (12,) the law's configuration reference.
    delta_hat_norm : norm of the adaptive estimate.
    saturated : some rotor force was limited.
    payload_estimate_kg : the estimator's payload mass the law flew with [kg]
        (`controller.payload`; 0 without the estimate).
    """

    rotor_forces_n: Array
    motor_commands: Array
    joint_torques_nm: Array
    status: Status
    applied: bool
    ref: EndEffectorReference
    xi_r: Array
    delta_hat_norm: float
    saturated: bool
    payload_estimate_kg: float = 0.0


class ControlLoop:
    """Estimator + law + trajectory, stepped at the control rate on simulated time.

    Parameters
    ----------
    law_name : one of `controller.laws.LAW_NAMES`.
    robot : the controller's model.
    config : gains and estimator settings (``config.dt_s`` is the step).
    trajectory : the end-effector reference flown (``at(t_s)``; e.g. the paper's
        helix, `controller.case_study.case_study_helix`); the caller's choice.
    float32_motor_commands : model the float32 motor-command wire (see module notes).
    """

    def __init__(
        self,
        law_name: str,
        *,
        robot: RobotModel,
        config: ControllerConfig,
        trajectory: ReferenceTrajectory,
        float32_motor_commands: bool = False,
    ) -> None:
        self.robot = robot
        self.config = config
        self.dt_s = config.dt_s
        self.period_us = round(1e6 * config.dt_s)
        self.law = make_law(law_name, robot=robot, config=config)
        self.estimator = make_estimator(config, robot)
        # The PID's model-free joint rates (pid.joint_rates = "first_order"): the paper's
        # first-order filter on the measured joint angles (their noise is small).
        self.joint_rate_filter = (
            FirstOrderDifferentiator(n=6, tau_s=config.velocity_filter_tau_s)
            if law_name == "pid" and config.pid.joint_rates == "first_order"
            else None
        )
        self.allocation = self.law.allocation  # one: a rotor taken out is out of both
        self.trajectory = trajectory
        self.float32_motor_commands = float32_motor_commands
        self._tau_max = np.asarray(robot.desc.max_torque_nm, dtype=float)
        self._forces: Array | None = None
        self._motors: Array | None = None
        self._tau: Array | None = None
        self.started = False
        self.invalid_samples = 0  # consecutive non-finite samples, up to this step
        self.reanchors = 0  # estimate re-anchored after an outage (monotonic)

    # ------------------------------------------------------------------ start
    def applied_input(self, xi: Array, rotor_forces_n: Array, tau_nm: Array) -> Array:
        """Generalised input u (12,) of eq. (12) of rotor forces (8,) and joint torques (6,)."""
        return generalized_input(xi, self.allocation.wrench_from_forces(rotor_forces_n), tau_nm)

    def reset(self, xi0: Array, u0: Array | None = None) -> None:
        """Start at rest at xi0 (12,) with u0 (12,) applied before (default g(xi0))."""
        xi0 = np.asarray(xi0, dtype=float)
        self.estimator.reset(xi0, self.robot.gravity(xi0) if u0 is None else u0)
        if self.joint_rate_filter is not None:
            self.joint_rate_filter.reset(xi0[6:12])
        self.law.reset(xi0)
        self.started = True
        self.invalid_samples = 0  # a fresh start is no return from an outage

    def set_failed_rotors(self, rotors) -> None:
        """Allocate around ``rotors`` from the next step on; () restores all.

        ``rotors``: indices 0-7 of rotors that are off, or a mapping index -> the
        thrust [N] it is stuck at (`controller.allocation.Allocation.set_failed_rotors`).
        The estimator's model of the applied input follows (the forces it is given
        hold the failed rotors at their thrusts).
        """
        self.allocation.set_failed_rotors(rotors)

    # ------------------------------------------------------------------- step
    def step(
        self, t_s: float, xi_meas: Array, *, true_rates: Array | None = None
    ) -> LoopOutput | None:
        """One control step at simulated time ``t_s`` [s] with the measured pose (12,).

        ``true_rates`` (12,), a test hook, feeds the law (xi_meas, true dxi)
        instead of the estimate (the estimator still runs).

        Returns None while there is nothing to command yet (no finite measurement,
        or the first steps' inputs were not finite).
        """
        valid = bool(np.isfinite(xi_meas).all())
        if not self.started:
            if not valid:
                return None
            self.reset(xi_meas)
        if valid and self.invalid_samples >= MAX_PREDICTED_STEPS:
            self.estimator.reanchor(xi_meas)
            self.reanchors += 1
        self.invalid_samples = 0 if valid else self.invalid_samples + 1
        xi_hat, xi_dot = self.estimator.update(xi_meas)
        if self.joint_rate_filter is not None:
            xi_dot = np.array(xi_dot)
            xi_dot[6:12] = self.joint_rate_filter.update(xi_meas[6:12], self.dt_s)
        if true_rates is not None:
            xi_hat, xi_dot = xi_meas, true_rates
        ref = self.trajectory.at(t_s)
        law = self.law
        est = self.estimator
        law.set_state(np.array(xi_hat), np.array(xi_dot), est.unmodelled, est.payload_kg)
        law.set_reference(ref)
        status = law.update(self.dt_s)
        out = law.output
        applied = status != Status.NONFINITE_INPUT
        if applied:
            forces = out.rotor_forces_n
            if self.float32_motor_commands:
                motors, forces = float32_motor_channel(self.allocation, forces)
            else:
                motors = self.allocation.command_from_force(forces)
            self._forces, self._motors, self._tau = forces, motors, out.joint_torques_nm
            tau_applied = self._tau.clip(-self._tau_max, self._tau_max)
            self.estimator.set_input(self.applied_input(xi_hat, forces, tau_applied))
        elif self._forces is None:
            return None
        return LoopOutput(
            rotor_forces_n=self._forces,
            motor_commands=self._motors,
            joint_torques_nm=self._tau,
            status=status,
            applied=applied,
            ref=ref,
            xi_r=np.array(out.xi_r),
            delta_hat_norm=float(out.delta_hat_norm),
            saturated=bool(out.saturated),
            payload_estimate_kg=float(est.payload_kg),
        )
