"""plant/motor.py: the plant's own motor curve (u -> omega -> thrust, drag), and a mismatched one."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from bridge.robot_description import GRAVITY_M_S2, RobotDescription
from controller.allocation import Allocation
from plant.mjcf import generate_mjcf
from plant.motor import ArmServos, HoldGains, MotorCurve, MotorCurveError, RotorMotors
from plant.node import PlantNode
from plant.node_config import PlantNodeConfig

U = np.array([0.0, 1e-9, 0.1, 0.25, 0.5, 0.6180339887, 0.9, 1.0])


@pytest.fixture(scope="module")
def desc() -> RobotDescription:
    return RobotDescription.load()


def test_default_curve_is_the_robot_toml_rotors_bit_for_bit(desc) -> None:
    curve = MotorCurve.from_description(desc)
    # By hand from bridge/robot.toml: f = gamma_t (u omega_max)^2, c = gamma_d / gamma_t.
    assert curve.thrust_n(np.array([0.5]))[0] == pytest.approx(8.54858e-6 * 600.0**2, rel=1e-12)
    assert curve.max_thrust_n == pytest.approx(8.54858e-6 * 1200.0**2, rel=1e-12)  # 12.31 N
    assert curve.drag_to_thrust_m == pytest.approx(1.36777e-7 / 8.54858e-6, rel=1e-12)  # 0.016 m
    # ... and the very bits the controller's allocation believes (today's numbers).
    own = Allocation(desc).force_from_command(U)
    assert curve.thrust_n(U).tobytes() == own.tobytes()
    assert RotorMotors(desc).forces_n(U, armed=True).tobytes() == own.tobytes()
    assert generate_mjcf(desc, motor=curve) == generate_mjcf(desc)
    assert curve.thrust_n(np.array([-0.1, 1.2])).tolist() == [0.0, curve.max_thrust_n]  # clipped


@pytest.mark.parametrize(
    "field", ["thrust_coefficient_n_s2", "drag_coefficient_nm_s2", "max_speed_rad_s"]
)
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf])
def test_impossible_curves_are_refused(desc, field: str, value: float) -> None:
    with pytest.raises(MotorCurveError, match=field):
        dataclasses.replace(MotorCurve.from_description(desc), **{field: value})


def _com_velocity_after_one_step(node: PlantNode, u: np.ndarray) -> np.ndarray:
    """System CoM velocity (3,) [m/s] after 1 ms from the hover keyframe at rest, rotors at u."""
    plant = node.plant
    tau = plant.model.key("hover").ctrl[8:]
    plant.set_controls(node.motors.forces_n(u, armed=True), tau)
    plant.step(1)
    mujoco.mj_forward(plant.model, plant.data)
    mujoco.mj_subtreeVel(plant.model, plant.data)
    return plant.data.subtree_linvel[plant.model.body("vehicle").id].copy()


def test_a_weaker_motor_lowers_the_plants_thrust_while_the_controller_is_unchanged(desc) -> None:
    nominal = MotorCurve.from_description(desc)
    weak = dataclasses.replace(
        nominal, thrust_coefficient_n_s2=0.95 * nominal.thrust_coefficient_n_s2
    )
    same, mismatched = PlantNode(PlantNodeConfig()), PlantNode(PlantNodeConfig(motor=weak))
    # The controller's belief comes from the description alone: it does not change.
    controller = Allocation(desc)
    assert controller.max_force_n == nominal.max_thrust_n
    # The commands the controller sends for hover (the keyframe's thrusts balance gravity).
    u_hover = controller.command_from_force(same.plant.model.key("hover").ctrl[:8])
    f_believed = controller.force_from_command(u_hover)
    np.testing.assert_array_equal(same.motors.forces_n(u_hover, armed=True), f_believed)
    np.testing.assert_allclose(
        mismatched.motors.forces_n(u_hover, armed=True), 0.95 * f_believed, rtol=1e-12
    )
    # MuJoCo gets the plant's curve: thrust range 0.95 f_max, the same drag torque
    # gamma_d omega^2 per rotor (c = gamma_d / gamma_t grows as gamma_t shrinks).
    gear = mismatched.plant.model.actuator_gear[:8]
    assert mismatched.plant.model.actuator_ctrlrange[0, 1] == pytest.approx(
        0.95 * controller.max_force_n
    )
    np.testing.assert_allclose(
        np.abs(gear[:, 5]) * mismatched.motors.forces_n(u_hover, armed=True),
        np.abs(same.plant.model.actuator_gear[:8, 5]) * f_believed,
        rtol=1e-12,
    )
    # The whole vehicle then sinks at 5 % of g where the nominal plant hovers (1 ms from rest).
    v_same = _com_velocity_after_one_step(same, u_hover)
    v_weak = _com_velocity_after_one_step(mismatched, u_hover)
    assert abs(v_same[2]) < 1e-9
    assert v_weak[2] == pytest.approx(-0.05 * GRAVITY_M_S2 * 1e-3, rel=1e-3)


# ------------------------------------------------------------ arm servo failsafe


def test_hold_gains_place_each_joint_critically_damped_at_the_bandwidth() -> None:
    m = np.array([0.5, 0.2, 0.1, 0.01, 0.005, 1e-4])
    gains = HoldGains.from_inertia(m, bandwidth_rad_s=10.0)
    np.testing.assert_allclose(gains.kp, m * 100.0)  # K_p = M_ii omega^2
    np.testing.assert_allclose(gains.kd, m * 20.0)  # K_d = 2 zeta M_ii omega, zeta = 1
    with pytest.raises(ValueError, match="positive"):
        HoldGains.from_inertia(np.zeros(6))


def test_servos_pass_fresh_commands_and_hold_the_onset_pose_when_stale() -> None:
    gains = HoldGains(kp=np.full(6, 2.0), kd=np.full(6, 0.5))
    servos, limp = ArmServos(gains, hold=True), ArmServos(gains, hold=False)
    tau_cmd, q0, q1, dq = np.arange(6.0), np.full(6, 0.1), np.full(6, 0.3), np.full(6, -1.0)
    for s in (servos, limp):
        assert s.torque_nm(stale=False, q_rad=q0, dq_rad_s=dq, commanded_nm=tau_cmd) is tau_cmd
    # Stale at q0: the pose at the onset is held, tau = K_p (q_hold - q) - K_d dq (by hand).
    out = servos.torque_nm(stale=True, q_rad=q0, dq_rad_s=dq, commanded_nm=tau_cmd)
    np.testing.assert_allclose(out, np.full(6, 0.5))  # 2 (0.1 - 0.1) - 0.5 (-1)
    out = servos.torque_nm(stale=True, q_rad=q1, dq_rad_s=dq, commanded_nm=tau_cmd)
    np.testing.assert_allclose(out, np.full(6, 2.0 * (0.1 - 0.3) + 0.5))  # still q0's pose
    assert not limp.torque_nm(stale=True, q_rad=q0, dq_rad_s=dq, commanded_nm=tau_cmd).any()
    # A fresh command ends the episode: the next one holds the pose of its own onset.
    servos.torque_nm(stale=False, q_rad=q1, dq_rad_s=dq, commanded_nm=tau_cmd)
    out = servos.torque_nm(stale=True, q_rad=q1, dq_rad_s=np.zeros(6), commanded_nm=tau_cmd)
    np.testing.assert_allclose(out, np.zeros(6))
