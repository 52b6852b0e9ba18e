"""The MuJoCo plant core: eq. (74) friction stays stable where the explicit step would not.

And the step's disturbances, applied through cached views, give the formulas' bits.
"""

from __future__ import annotations

import mujoco
import numpy as np

from controller.coordinates import rotation_from_quat_wxyz
from plant.disturbances import DisturbanceConfig, joint_friction_torque
from plant.physics import Plant


def test_a_free_fall_onto_the_floor_does_not_diverge(desc):
    """Motors off from 2 m: the floor impact whips the wrist past 6 rad/s; MuJoCo stays sane."""
    plant = Plant(desc)
    plant.set_controls(np.zeros(8), np.zeros(6))
    peak_dq = 0.0
    for _ in range(1500):
        plant.step(1)
        peak_dq = max(peak_dq, float(np.abs(plant.data.qvel[6:]).max()))
    assert plant.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0
    assert np.all(np.isfinite(plant.data.qvel)) and plant.t_s > 1.49  # not silently reset
    assert peak_dq > 6.0  # the regime where the uncapped explicit friction diverges


def test_friction_cap_is_inactive_at_flight_speeds(desc):
    """Below the cap the plant applies eq. (74) exactly."""
    plant = Plant(desc)
    plant.data.qvel[6:] = np.array([0.5, -0.4, 0.3, 0.6, -0.8, 1.0])
    plant.step(1)
    dq_before = plant.data.qvel[6:].copy()
    plant.step(1)
    np.testing.assert_array_equal(plant.data.qfrc_applied[6:], joint_friction_torque(dq_before))


def test_joint_inertia_indices_read_the_diagonal_of_m(desc):
    plant = Plant(desc)
    full = np.zeros((plant.model.nv, plant.model.nv))
    mujoco.mj_fullM(plant.model, plant.data, full)
    np.testing.assert_array_equal(plant.data.M[plant._joint_madr], np.diag(full)[6:])


# ------------------------------------------- the step's fast paths equal the reference


def _reference_step(plant: Plant) -> np.ndarray:
    """One step with eq. (73)-(74) applied as the plain numpy reference; d of eq. (73)."""
    data, dist = plant.data, plant.disturbances
    qvel = data.qvel
    R = rotation_from_quat_wxyz(data.qpos[3:7])
    d = dist.aerodynamic_wrench(data.time, qvel[0:3], R @ qvel[3:6])
    data.xfrc_applied[plant._vehicle] = -d
    dq = qvel[6:]
    cap = data.M[plant._joint_madr] * np.abs(dq) / plant.model.opt.timestep
    data.qfrc_applied[6:] = np.clip(dist.joint_friction_torque(dq), -cap, cap)
    mujoco.mj_step(plant.model, data)
    return d


def _random_state(plant: Plant, rng: np.random.Generator) -> None:
    """A random pose and twist (unnormalised quaternion, joints up to 30 rad/s, some zeros)."""
    data = plant.data
    data.qpos[0:3] = rng.normal(size=3) + np.array([0.0, 0.0, 2.0])
    data.qpos[3:7] = rng.normal(size=4)
    data.qpos[7:] = rng.uniform(-1.0, 1.0, size=6)
    data.qvel[:] = rng.normal(size=12) * 10.0 ** rng.uniform(-2.0, 1.5, size=12)
    data.qvel[rng.random(12) < 0.1] = rng.choice([0.0, -0.0])
    data.time = float(rng.uniform(0.0, 60.0))
    mujoco.mj_forward(plant.model, data)  # M of this state, as after a step


def test_step_applies_the_disturbances_bit_for_bit_as_the_numpy_reference(desc):
    """Cached MjData views and the skipped rotation before the onset: the formulas' bits."""
    dist = DisturbanceConfig(t_w_s=10.0)  # half the random times before the onset, half after
    fast, ref = Plant(desc, disturbances=dist), Plant(desc, disturbances=dist)
    rng = np.random.default_rng(7)
    capped = 0
    for _ in range(300):
        _random_state(fast, np.random.default_rng(seed := int(rng.integers(2**32))))
        _random_state(ref, np.random.default_rng(seed))
        dq = ref.data.qvel[6:].copy()
        capped += int(
            np.any(
                np.abs(dist.joint_friction_torque(dq))
                > np.abs(ref._M.take(ref._joint_madr) * dq / 1e-3)
            )
        )
        fast.step(1)
        d = _reference_step(ref)
        for name in ("qpos", "qvel", "xfrc_applied", "qfrc_applied"):
            assert getattr(fast.data, name).tobytes() == getattr(ref.data, name).tobytes(), name
        assert fast.disturbance_W.tobytes() == d.tobytes()
    assert capped > 10  # the friction cap was exercised
