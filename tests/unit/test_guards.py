"""plant/guards.py: the physics guards (divergence, absurd states) and crash detection."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from bridge.robot_description import RobotDescription
from plant.guards import (
    DEFAULT_STATE_BOUNDS,
    CrashConfig,
    CrashConfigError,
    CrashDetector,
    StateBounds,
    physics_fault,
)
from plant.physics import Plant


@pytest.fixture(scope="module")
def desc() -> RobotDescription:
    return RobotDescription.load()


def test_physics_fault_is_none_in_normal_stepping(desc) -> None:
    plant = Plant(desc)
    plant.step(20)
    assert physics_fault(plant.data) is None


def test_physics_fault_sees_mujocos_silent_reset(desc, tmp_path, monkeypatch) -> None:
    # Given a plant whose velocity blows up (MuJoCo: > 1e10 is "huge")
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT in the working directory
    plant = Plant(desc)
    plant.step(10)
    plant.data.qvel[6] = 1e12
    # When it steps, MuJoCo resets the data (time back to 0) and carries on
    plant.step(1)
    assert plant.data.time < 0.005
    # Then the guard says so, naming the quantity and the DOF
    fault = physics_fault(plant.data)
    assert fault is not None and "QVEL" in fault and "DOF 6" in fault


def test_physics_fault_sees_non_finite_state_without_autoreset(desc, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    plant = Plant(desc)
    plant.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
    plant.data.qpos[0] = math.nan
    assert physics_fault(plant.data) == "non-finite qpos or qvel"


@pytest.mark.parametrize(
    ("index", "value", "words"),
    [
        (("qpos", 2), 1.6e5, "vehicle position 1.6e+05 m from the origin, outside the workspace"),
        (("qpos", 0), -1001.0, "outside the workspace (limit 1000 m)"),
        (("qvel", 1), 250.0, "vehicle speed 250 m/s (limit 200 m/s)"),
        (("qvel", 5), -300.0, "vehicle angular rate 300 rad/s (limit 200 rad/s)"),
        (("qvel", 11), 5000.0, "joint 6 rate 5e+03 rad/s (limit 2000 rad/s)"),
    ],
)
def test_physics_fault_trips_on_physically_absurd_states(desc, index, value, words) -> None:
    """Finite states MuJoCo accepts (< 1e10) that no vehicle reaches: a sim that lost it."""
    plant = Plant(desc)
    name, i = index
    getattr(plant.data, name)[i] = value
    fault = physics_fault(plant.data)
    assert fault is not None and words in fault


def test_physics_fault_passes_the_bounds_edges_and_flight(desc) -> None:
    plant = Plant(desc)
    B = DEFAULT_STATE_BOUNDS
    plant.data.qpos[0:3] = [B.max_distance_m * 0.999, 0.0, 0.0]
    plant.data.qvel[0:3] = [0.0, 0.0, -B.max_speed_m_s * 0.999]
    plant.data.qvel[3:6] = [B.max_body_rate_rad_s * 0.999, 0.0, 0.0]
    plant.data.qvel[6:] = -B.max_joint_rate_rad_s * 0.999
    assert physics_fault(plant.data) is None
    assert physics_fault(plant.data, StateBounds(max_joint_rate_rad_s=10.0)) == (
        "joint 1 rate 2e+03 rad/s (limit 10 rad/s)"
    )


def test_physics_fault_trips_on_any_mujoco_warning(desc) -> None:
    plant = Plant(desc)
    plant.data.warning[mujoco.mjtWarning.mjWARN_CONTACTFULL].number = 1
    assert physics_fault(plant.data) == "MuJoCo warning: mjWARN_CONTACTFULL (info 0)"


def test_crash_config_is_validated() -> None:
    for kw in ({"max_impact_speed_m_s": 0.0}, {"max_impact_speed_m_s": math.nan}):
        with pytest.raises(CrashConfigError, match="impact speed"):
            CrashConfig(**kw)
    with pytest.raises(CrashConfigError, match="tilt"):
        CrashConfig(max_tilt_rad=4.0)


def test_crash_on_a_fast_floor_impact_and_none_when_hovering(desc) -> None:
    # Given the vehicle at the hover keyframe with zero thrust (it falls 2 m)
    plant = Plant(desc)
    detector = CrashDetector(plant.model)
    crash = None
    for k in range(1, 200):
        plant.set_controls(np.zeros(8), np.zeros(6))
        plant.step(5)
        crash = detector.update(plant.data, k * 5000)
        if crash:
            break
    # Then the first floor contact is a crash, at the free-fall impact speed (> 2 m/s)
    assert crash is not None and "hit the floor" in crash.reason, crash
    assert 0.4e6 < crash.t_us < 0.7e6
    # and it is reported once (latched)
    assert detector.update(plant.data, crash.t_us + 5000) is None
    assert detector.crash == crash


def test_touchdown_below_the_speed_limit_is_not_a_crash(desc) -> None:
    # Given a limit above the free-fall impact speed (about 5.4 m/s from 2 m)
    plant = Plant(desc)
    detector = CrashDetector(plant.model, CrashConfig(max_impact_speed_m_s=50.0))
    plant.set_controls(np.zeros(8), np.zeros(6))
    # When the vehicle falls until it touches the floor
    for k in range(1, 200):
        plant.step(5)
        detector.update(plant.data, k * 5000)
        if plant.data.ncon:
            break
    # Then it touched, and that is no crash
    assert plant.data.ncon and detector.crash is None


def test_tilt_past_the_limit_is_a_crash(desc) -> None:
    plant = Plant(desc)
    detector = CrashDetector(plant.model, CrashConfig(max_tilt_rad=math.radians(90)))
    plant.data.qpos[3:7] = [math.cos(0.8), math.sin(0.8), 0.0, 0.0]  # 91.7 deg roll
    crash = detector.update(plant.data, 5000)
    assert crash is not None and "tilted 92 deg" in crash.reason
    plant.data.qpos[3:7] = [math.cos(0.7), math.sin(0.7), 0.0, 0.0]  # 80 deg
    assert CrashDetector(plant.model).update(plant.data, 5000) is None
