"""The generated MJCF is tested like code (MuJoCo Menagerie's model_test.py habit)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from plant.mjcf import JOINT_ACTUATORS, ROTOR_ACTUATORS, generate_mjcf


def warnings_of(data) -> dict[str, int]:
    return {
        mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(data.warning) if w.number > 0
    }


def test_loads_without_warning_and_names_are_as_documented(desc, mj_model):
    model = mujoco.MjModel.from_xml_string(generate_mjcf(desc))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert warnings_of(data) == {}
    names = [model.actuator(i).name for i in range(model.nu)]
    assert names == ROTOR_ACTUATORS + JOINT_ACTUATORS
    for site in ["imu", "ee", *ROTOR_ACTUATORS]:
        assert model.site(site).id >= 0
    assert model.nq == 13 and model.nv == 12 and model.nu == 14
    assert model.opt.timestep == 0.001


def test_no_contact_between_arm_and_vehicle(mj_model):
    """Every robot geom has contype 0: robot-robot pairs never collide, only the floor does."""
    floor = mj_model.geom("floor").id
    for g in range(mj_model.ngeom):
        if g == floor:
            continue
        assert mj_model.geom_contype[g] == 0
        assert mj_model.geom_conaffinity[g] & mj_model.geom_contype[floor]


def test_random_commands_for_10_s_raise_no_warning(mj_model):
    data = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, data, mj_model.key("hover").id)
    rng = np.random.default_rng(3)
    lo, hi = mj_model.actuator_ctrlrange.T
    for k in range(10_000):
        if k % 20 == 0:
            data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(mj_model, data)
    assert warnings_of(data) == {}
    assert np.all(np.isfinite(data.qpos))


def test_hover_keyframe_holds_for_1_s(mj_model):
    data = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, data, mj_model.key("hover").id)
    qpos0 = data.qpos.copy()
    for _ in range(1000):
        mujoco.mj_step(mj_model, data)
    assert np.linalg.norm(data.qpos[:3] - qpos0[:3]) < 1e-3
    assert np.max(np.abs(data.qpos[7:] - qpos0[7:])) < 1e-3
    # Attitude stays level to well under a milliradian too.
    assert 2 * np.arccos(min(1.0, abs(float(np.dot(data.qpos[3:7], qpos0[3:7]))))) < 1e-3
    assert warnings_of(data) == {}


def test_hover_keyframe_is_the_gravity_balance_from_the_model(mj_model, robot, desc, allocation):
    """Keyframe ctrl = [Gamma^+ (f_z, mu_b), g_q] from the Pinocchio model's g(xi), eq. (12)-(13)."""
    key = mj_model.key("hover")
    g = robot.gravity(desc.initial_xi())
    # Level attitude: u_f = [0, 0, f_z] and u_mu = T^T mu_b with T(0) the axis swap of eq. (9).
    mu_B = np.array([g[5], g[4], g[3]])
    f = allocation.forces_from_wrench(g[2], mu_B)
    np.testing.assert_allclose(key.ctrl[:8], f, atol=1e-10)
    np.testing.assert_allclose(key.ctrl[8:], g[6:], atol=1e-12)
    assert np.all((f > 0) & (f < desc.max_rotor_force_n))


def _free_motion_energy_change(desc, seed: int, *, integrator: str, timestep_s: float) -> float:
    """Relative kinetic-energy change over 1 s of torque-free motion without gravity."""
    from plant.mjcf import load_model

    model = load_model(desc, integrator=integrator, timestep_s=timestep_s)
    model.opt.gravity[:] = 0.0
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("hover").id)
    data.ctrl[:] = 0.0
    rng = np.random.default_rng(seed)
    data.qvel[:] = rng.normal(scale=[0.5] * 3 + [1.0] * 3 + [2.0] * 6)  # no joint limit in 1 s
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))

    def kinetic():
        mujoco.mj_fullM(model, data, M)
        return 0.5 * data.qvel @ M @ data.qvel

    e0 = kinetic()
    for _ in range(round(1.0 / timestep_s)):
        mujoco.mj_step(model, data)
    return (kinetic() - e0) / e0


@pytest.mark.parametrize("seed", [0, 1])
def test_free_motion_conserves_kinetic_energy(desc, seed):
    """A model that does spurious work (a wrong Coriolis term, a force in the wrong frame)
    drifts whatever the step; an integrator's error vanishes with it.

    RK4, the reference: < 1e-6 over 1 s (measured 3e-10, 5e-11). The default, implicit
    (first order, numerically dissipative): < 5e-3 over 1 s at 1 ms (measured -2.0e-3,
    -2.6e-3), and halving the step halves it (measured 0.504, 0.504).
    """
    assert abs(_free_motion_energy_change(desc, seed, integrator="RK4", timestep_s=1e-3)) < 1e-6
    full, half = (
        _free_motion_energy_change(desc, seed, integrator="implicit", timestep_s=h)
        for h in (1e-3, 5e-4)
    )
    assert abs(full) < 5e-3
    assert half / full == pytest.approx(0.5, abs=0.05)
