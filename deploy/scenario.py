"""The paper's case study (Sec. 6) as a typed scenario, and its in-process run.

Plant at 1 kHz, controller at 200 Hz with zero-order hold, measurement noise on
the pose feed, rates from the configured estimator (controller/observer.py), the
helix reference.
Everything runs in one process, deterministically for a seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controller.allocation import Allocation
from controller.clik import orientation_error
from controller.config import ControllerConfig
from controller.laws import Status, make_law
from controller.model import RobotModel
from controller.observer import generalized_input, make_estimator
from mission.trajectory import HelixTrajectory
from plant.description import RobotDescription
from plant.disturbances import DisturbanceConfig
from plant.physics import MeasurementNoise, Plant

LAWS = ("adaptive", "model_based", "pid")


@dataclass(frozen=True)
class Scenario:
    """Scenario settings; defaults are the paper's Sec. 6 (see docs/assumptions.md)."""

    seed: int = 0
    duration_s: float | None = None  # None: the trajectory's (60 s)
    physics_rate_hz: float = 1000.0
    control_rate_hz: float = 200.0
    noise: MeasurementNoise | None = field(default_factory=MeasurementNoise)
    disturbances: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    true_velocities: bool = False  # feed the law the true dxi instead of the filtered one (tests)


@dataclass
class RunLog:
    """Per-control-step time series (N samples at the control rate)."""

    t_s: list = field(default_factory=list)
    p_e: list = field(default_factory=list)
    p_e_d: list = field(default_factory=list)
    ee_pos_err_m: list = field(default_factory=list)
    ee_ori_err_rad: list = field(default_factory=list)
    vehicle_pos_err_m: list = field(default_factory=list)
    vehicle_att_err_rad: list = field(default_factory=list)
    joint_err_rad: list = field(default_factory=list)
    rotor_forces_n: list = field(default_factory=list)
    joint_torques_nm: list = field(default_factory=list)
    disturbance_n: list = field(default_factory=list)
    delta_hat_norm: list = field(default_factory=list)
    status: list = field(default_factory=list)
    saturated: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """The log as numpy arrays."""
        return {k: np.asarray(v) for k, v in self.__dict__.items()}


def make_trajectory(robot: RobotModel, xi0: np.ndarray) -> HelixTrajectory:
    """The paper's helix starting at the end-effector pose of xi0."""
    p0, R0 = robot.end_effector_pose(xi0)
    return HelixTrajectory(p0_W_m=p0, R0_WE=R0)


def run_in_process(
    law_name: str, scenario: Scenario = Scenario(), *, desc=None, config=None
) -> RunLog:
    """Fly the helix with one law, plant and controller in this process."""
    desc = desc or RobotDescription.load()
    config = config or ControllerConfig.load()
    robot = RobotModel(desc)
    plant = Plant(
        desc, disturbances=scenario.disturbances, timestep_s=1.0 / scenario.physics_rate_hz
    )
    law = make_law(law_name, robot=robot, config=config)
    steps_per_control = round(scenario.physics_rate_hz / scenario.control_rate_hz)
    dt_c = steps_per_control / scenario.physics_rate_hz
    xi0 = plant.xi()
    traj = make_trajectory(robot, xi0)
    duration = traj.total_duration_s if scenario.duration_s is None else scenario.duration_s
    rng = np.random.default_rng(scenario.seed)
    std = scenario.noise.std_vector() if scenario.noise else None
    estimator = make_estimator(config, robot)
    allocation = Allocation(desc)

    def applied_input(xi: np.ndarray, rotor_forces_n: np.ndarray, tau_nm: np.ndarray):
        return generalized_input(xi, allocation.wrench_from_forces(rotor_forces_n), tau_nm)

    xi_meas0 = xi0 + (rng.normal(size=12) * std if std is not None else 0.0)
    hold = plant.applied_controls()
    estimator.reset(xi_meas0, applied_input(xi_meas0, hold[:8], hold[8:]))
    law.reset(xi_meas0)
    log = RunLog()
    n_control = math.floor(duration / dt_c + 1e-9)
    for k in range(n_control):
        t = k * dt_c
        xi_true = plant.xi()
        xi_meas = xi_true + rng.normal(size=12) * std if std is not None else xi_true
        xi_hat, xi_dot = estimator.update(xi_meas)
        if scenario.true_velocities:
            xi_hat, xi_dot = xi_meas, plant.xi_dot()
        ref = traj.at(t)
        law.set_state(np.array(xi_hat), np.array(xi_dot))
        law.set_reference(ref)
        status = law.update(dt_c)
        out = law.output
        if status != Status.NONFINITE_INPUT:
            plant.set_controls(out.rotor_forces_n, out.joint_torques_nm)
            tau_applied = np.clip(out.joint_torques_nm, -desc.max_torque_nm, desc.max_torque_nm)
            estimator.set_input(applied_input(xi_hat, out.rotor_forces_n, tau_applied))
        # Log the true errors at this instant.
        p_e, R_e = robot.end_effector_pose(xi_true)
        log.t_s.append(t)
        log.p_e.append(p_e)
        log.p_e_d.append(ref.p_W_m)
        log.ee_pos_err_m.append(float(np.linalg.norm(ref.p_W_m - p_e)))
        log.ee_ori_err_rad.append(float(np.linalg.norm(orientation_error(R_e, ref.R_WE))))
        e = out.xi_r - xi_true
        e[3] = math.remainder(e[3], 2 * math.pi)
        log.vehicle_pos_err_m.append(float(np.linalg.norm(e[0:3])))
        log.vehicle_att_err_rad.append(float(np.linalg.norm(e[3:6])))
        log.joint_err_rad.append(float(np.linalg.norm(e[6:12])))
        applied = plant.applied_controls()
        log.rotor_forces_n.append(applied[:8])
        log.joint_torques_nm.append(applied[8:])
        log.delta_hat_norm.append(out.delta_hat_norm)
        log.status.append(int(status))
        log.saturated.append(out.saturated)
        plant.step(steps_per_control)
        log.disturbance_n.append(plant.disturbance_W[0:3].copy())
    return log


def metrics(log: RunLog, *, t_w_s: float = 20.0) -> dict:
    """The figures of `amsitl reproduce` (results.json) from one run's log."""
    a = log.arrays()
    after = a["t_s"] >= t_w_s

    def rms(x):
        return float(np.sqrt(np.mean(np.square(x))))

    return {
        "ee_pos_err_peak_after_20s_m": float(np.max(a["ee_pos_err_m"][after]))
        if after.any()
        else None,
        "ee_pos_err_rms_m": rms(a["ee_pos_err_m"]),
        "ee_ori_err_peak_after_20s_rad": float(np.max(a["ee_ori_err_rad"][after]))
        if after.any()
        else None,
        "ee_ori_err_rms_rad": rms(a["ee_ori_err_rad"]),
        "lowlevel_rms": {
            "vehicle_position_m": rms(a["vehicle_pos_err_m"]),
            "vehicle_attitude_rad": rms(a["vehicle_att_err_rad"]),
            "joints_rad": rms(a["joint_err_rad"]),
        },
        "thrust_min_n": float(np.min(a["rotor_forces_n"])),
        "thrust_max_n": float(np.max(a["rotor_forces_n"])),
        "torque_max_nm": float(np.max(np.abs(a["joint_torques_nm"]))),
        "disturbance_peak_n": dict(
            zip("xyz", np.max(np.abs(a["disturbance_n"]), axis=0).tolist(), strict=True)
        ),
        "saturated_steps": int(np.sum(a["saturated"])),
        "guard_steps": int(np.sum(a["status"] != 0)),
        "control_steps": len(a["t_s"]),
    }
