"""Unit tests of bridge/vehicle_telemetry.py and the STATUSTEXT chunking of vehicle_state.

The builders are checked against hand-computed NED values (an identity attitude in
ENU/FLU reads as yaw +90 deg in NED, bridge/frames.py), the scheduler against a
fake clock.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.frames import PX4_SITL_HOME
from bridge.vehicle_modes import FlightMode
from bridge.vehicle_state import (
    CommanderStatus,
    MissionState,
    Note,
    VehicleState,
    statustext_messages,
)
from bridge.vehicle_telemetry import (
    CAPABILITIES,
    TelemetryContext,
    TelemetryScheduler,
    attitude_quaternion,
    autopilot_version,
    ee_error_named,
    ee_error_vector,
    global_position_int,
    heartbeat,
    local_position_ned,
    sys_status,
)

STATE = VehicleState(
    valid=True,
    p_WB_W_m=np.array([1.0, 2.0, 3.0]),  # 1 m east, 2 m north, 3 m up
    R_WB=np.eye(3),
    v_WB_W_m_s=np.array([0.5, 0.0, -0.25]),
    omega_B_rad_s=np.array([0.1, 0.2, 0.3]),
    ee_position_error_W_m=np.array([0.03, 0.0, 0.04]),
    ee_orientation_error_rad=0.01,
)


def ctx(*, state=STATE, armed=False, mode=FlightMode.HOLD, ok=True) -> TelemetryContext:
    status = CommanderStatus(
        armed=armed,
        mode=mode,
        mission=None,
        mission_state=MissionState.NO_MISSION,
        home_W_m=np.array([0.0, 0.0, 1.0]),
    )
    return TelemetryContext(
        time_boot_ms=1234,
        state=state,
        state_ok=ok,
        armable=ok and not armed,
        status=status,
        reached=0,
        origin=PX4_SITL_HOME,
    )


def test_heartbeat_is_a_px4_octorotor_with_armed_bit_and_custom_mode() -> None:
    (hb,) = heartbeat(ctx(armed=True, mode=FlightMode.MISSION))
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_OCTOROTOR, mavlink.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 0x04040000 and hb.system_status == mavlink.MAV_STATE_ACTIVE
    assert heartbeat(ctx(state=None))[0].system_status == mavlink.MAV_STATE_UNINIT
    assert heartbeat(ctx(armed=True, ok=False))[0].system_status == mavlink.MAV_STATE_CRITICAL


def test_autopilot_version_advertises_what_the_vehicle_does() -> None:
    (av,) = autopilot_version(ctx())
    for cap in ("MISSION_INT", "PARAM_FLOAT", "COMMAND_INT", "MAVLINK2"):
        assert av.capabilities & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{cap}")
    assert not av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    assert av.capabilities == CAPABILITIES


def test_positions_and_attitude_are_ned() -> None:
    (lp,) = local_position_ned(ctx())
    assert [lp.x, lp.y, lp.z] == pytest.approx([2.0, 1.0, -3.0])
    assert [lp.vx, lp.vy, lp.vz] == pytest.approx([0.0, 0.5, 0.25])
    (aq,) = attitude_quaternion(ctx())
    c = math.cos(math.pi / 4)
    assert [aq.q1, aq.q2, aq.q3, aq.q4] == pytest.approx([c, 0.0, 0.0, c])  # yaw +90 deg
    assert [aq.rollspeed, aq.pitchspeed, aq.yawspeed] == pytest.approx([0.1, -0.2, -0.3])
    (gp,) = global_position_int(ctx())
    assert gp.relative_alt == 2000 and gp.alt == 491000 and gp.hdg == 9000
    assert gp.lat > 473977420 and gp.vy == 50


def test_no_position_messages_without_a_state() -> None:
    assert local_position_ned(ctx(state=None)) == [] and global_position_int(ctx(state=None)) == []


def test_sys_status_prearm_bit_tells_whether_arming_would_pass() -> None:
    (ok,) = sys_status(ctx())
    (bad,) = sys_status(ctx(ok=False))
    assert ok.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
    assert not bad.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK


def test_end_effector_error_messages() -> None:
    epos, eori = ee_error_named(ctx())
    assert (epos.name, epos.value) == ("EE_EPOS", pytest.approx(0.05))
    assert (eori.name, eori.value) == ("EE_EORI", pytest.approx(0.01))
    (dv,) = ee_error_vector(ctx())
    assert dv.name == "EE_EP_NED" and [dv.x, dv.y, dv.z] == pytest.approx([0.0, 0.03, -0.04])


# ------------------------------------------------------------------- scheduler


def test_scheduler_default_rates_and_set_interval() -> None:
    s = TelemetryScheduler()
    assert s.interval_us(mavlink.MAVLINK_MSG_ID_HEARTBEAT) == 1_000_000
    assert s.interval_us(mavlink.MAVLINK_MSG_ID_ODOMETRY) == -1
    first = s.due(0.0)
    assert (
        mavlink.MAVLINK_MSG_ID_HEARTBEAT in first and mavlink.MAVLINK_MSG_ID_ODOMETRY not in first
    )
    assert mavlink.MAVLINK_MSG_ID_HEARTBEAT not in s.due(0.5)
    assert mavlink.MAVLINK_MSG_ID_HEARTBEAT in s.due(1.0)
    ok, _ = s.set_interval(mavlink.MAVLINK_MSG_ID_ODOMETRY, 20_000)
    assert ok == mavlink.MAV_RESULT_ACCEPTED
    sent = sum(mavlink.MAVLINK_MSG_ID_ODOMETRY in s.due(1.0 + 0.01 * k) for k in range(100))
    assert sent == 50  # 50 Hz over 1 s
    assert s.set_interval(mavlink.MAVLINK_MSG_ID_ODOMETRY, 1)[0] == mavlink.MAV_RESULT_ACCEPTED
    assert s.interval_us(mavlink.MAVLINK_MSG_ID_ODOMETRY) == 10_000  # clamped to 100 Hz
    s.set_interval(mavlink.MAVLINK_MSG_ID_ODOMETRY, 0)
    assert s.interval_us(mavlink.MAVLINK_MSG_ID_ODOMETRY) == -1  # default again
    s.set_interval(mavlink.MAVLINK_MSG_ID_SYS_STATUS, -1)
    assert s.interval_us(mavlink.MAVLINK_MSG_ID_SYS_STATUS) == -1


def test_scheduler_refusals() -> None:
    s = TelemetryScheduler()
    assert s.set_interval(mavlink.MAVLINK_MSG_ID_HEARTBEAT, 5e5)[0] == mavlink.MAV_RESULT_DENIED
    assert s.set_interval(9999, 1e5)[0] == mavlink.MAV_RESULT_UNSUPPORTED
    assert s.set_interval(mavlink.MAVLINK_MSG_ID_ODOMETRY, math.nan)[0] == mavlink.MAV_RESULT_DENIED


# ------------------------------------------------------------------- statustext


def test_short_statustext_is_one_message() -> None:
    (m,) = statustext_messages(Note("hello", mavlink.MAV_SEVERITY_INFO), 7)
    assert (m.text, m.id, m.severity) == ("hello", 0, mavlink.MAV_SEVERITY_INFO)


def test_long_statustext_is_chunked_and_terminated() -> None:
    text = "x" * 100  # exactly two full chunks: an empty one ends it
    msgs = statustext_messages(Note(text), 7)
    assert [(m.id, m.chunk_seq, len(m.text)) for m in msgs] == [(7, 0, 50), (7, 1, 50), (7, 2, 0)]
    msgs = statustext_messages(Note("y" * 70), 8)
    assert "".join(m.text for m in msgs) == "y" * 70 and len(msgs) == 2


def test_sys_status_reports_no_geofence_and_no_fence_breach() -> None:
    # MAVProxy's fence module says "fence breach" when the GEOFENCE health bit is clear,
    # present or not; we have no geofence: not present, not enabled, and no error.
    fence = mavlink.MAV_SYS_STATUS_GEOFENCE
    for c in (ctx(), ctx(ok=False), ctx(state=None), ctx(armed=True)):
        (m,) = sys_status(c)
        assert not m.onboard_control_sensors_present & fence
        assert not m.onboard_control_sensors_enabled & fence
        assert m.onboard_control_sensors_health & fence
    # the components we have are healthy only with a valid state; absent ones always
    (ok,), (bad,) = sys_status(ctx()), sys_status(ctx(ok=False))
    gyro, rc = mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO, mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    assert (
        ok.onboard_control_sensors_health & gyro and not bad.onboard_control_sensors_health & gyro
    )
    assert bad.onboard_control_sensors_health & rc and not bad.onboard_control_sensors_present & rc
    assert ok.voltage_battery == 65535 and ok.battery_remaining == -1  # no battery, as PX4
