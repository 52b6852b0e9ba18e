"""``amsitl check``: build the robot in both engines and show that they agree.

Prints the figures a newcomer wants to see first: masses, the hover controls,
the MuJoCo-vs-Pinocchio agreement at random states and a 1 s hover hold.
Exit code 0 only if every check passes.
"""

from __future__ import annotations

import mujoco
import numpy as np

from bridge import geometry as co
from bridge.robot_description import RobotDescription
from controller.allocation import Allocation
from controller.model import RobotModel
from plant.mjcf import load_model


def run_model_check(*, states: int = 20, seed: int = 0) -> int:
    """Run the checks and print one line per figure; returns the process exit code."""
    desc = RobotDescription.load()
    robot, mj_model, alloc = RobotModel(desc), load_model(desc), Allocation(desc)
    mj_model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    data = mujoco.MjData(mj_model)
    rng = np.random.default_rng(seed)
    worst = {"M": 0.0, "g": 0.0, "ddxi": 0.0, "p_e": 0.0}
    for _ in range(states):
        xi = np.concatenate((rng.uniform(-2, 2, 3), rng.uniform(-1, 1, 3), rng.uniform(-2, 2, 6)))
        xi_dot = rng.normal(size=12)
        data.qpos[:] = co.mujoco_qpos_from_xi(xi)
        data.qvel[:] = co.mujoco_qvel_from_xi_dot(xi, xi_dot)
        data.ctrl[:] = rng.uniform(*mj_model.actuator_ctrlrange.T)
        mujoco.mj_forward(mj_model, data)
        J = co.mujoco_velocity_map(xi)
        M_mj = np.zeros((12, 12))
        mujoco.mj_fullM(mj_model, data, M_mj)
        t = robot.terms(xi, xi_dot)
        u = J.T @ data.qfrc_actuator
        ddxi_model = np.linalg.solve(t.M, u - t.c - t.g)
        ddxi_mj = co.xi_ddot_from_mujoco(xi, xi_dot, data.qacc)
        worst["M"] = max(worst["M"], np.linalg.norm(t.M - J.T @ M_mj @ J) / np.linalg.norm(t.M))
        worst["ddxi"] = max(
            worst["ddxi"], np.linalg.norm(ddxi_model - ddxi_mj) / np.linalg.norm(ddxi_mj)
        )
        worst["p_e"] = max(worst["p_e"], float(np.linalg.norm(t.p_e - data.site("ee").xpos)))
        g_pin = robot.gravity(xi)
        data.qvel[:] = 0.0
        mujoco.mj_forward(mj_model, data)
        worst["g"] = max(
            worst["g"], np.linalg.norm(g_pin - J.T @ data.qfrc_bias) / np.linalg.norm(g_pin)
        )

    hover = load_model(desc)
    hd = mujoco.MjData(hover)
    mujoco.mj_resetDataKeyframe(hover, hd, hover.key("hover").id)
    qpos0 = hd.qpos.copy()
    for _ in range(1000):
        mujoco.mj_step(hover, hd)
    drift_mm = 1e3 * float(np.linalg.norm(hd.qpos[:3] - qpos0[:3]))
    drift_q_mrad = 1e3 * float(np.max(np.abs(hd.qpos[7:] - qpos0[7:])))

    print(
        f"total mass: Pinocchio {robot.total_mass_kg:.4f} kg, MuJoCo {np.sum(mj_model.body_mass):.4f} kg"
    )
    print(
        f"rotor f_max {desc.max_rotor_force_n:.2f} N, hover thrust/rotor {hover.key('hover').ctrl[:8].round(3)} N"
    )
    print(f"hover joint torques {hover.key('hover').ctrl[8:].round(4)} N m")
    print(
        f"allocation: |Gamma Gamma^+ - I| = {np.abs(alloc.gamma @ alloc.gamma_inv - np.eye(4)).max():.1e}"
    )
    print(
        f"MuJoCo vs Pinocchio over {states} random states: M {worst['M']:.1e}, g {worst['g']:.1e}, "
        f"forward dynamics {worst['ddxi']:.1e} (relative), ee position {worst['p_e']:.1e} m"
    )
    print(
        f"hover keyframe over 1 s: vehicle drift {drift_mm:.2e} mm, joints {drift_q_mrad:.2e} mrad"
    )
    ok = max(worst["M"], worst["g"], worst["ddxi"]) < 1e-8 and drift_mm < 1.0 and drift_q_mrad < 1.0
    print("model check:", "PASS" if ok else "FAIL")
    return 0 if ok else 1
