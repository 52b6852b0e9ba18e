"""The MuJoCo plant core: eq. (74) friction stays stable where the explicit step would not."""

from __future__ import annotations

import mujoco
import numpy as np

from plant.disturbances import joint_friction_torque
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
