"""Unit tests of controller/autopilot/commander.py and bridge/vehicle_modes.py.

Pure: commands with their seven params, vehicle states and a fake clock in;
COMMAND_ACK results, events and STATUSTEXT notes out.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.command_checks import ARM_FORCE_MAGIC
from bridge.vehicle_modes import FlightMode, base_mode, custom_mode, mode_from_custom
from bridge.vehicle_state import (
    ArmEvent,
    HoldEvent,
    LandedState,
    LandEvent,
    MissionAcceptedEvent,
    MissionClearedEvent,
    MissionStartEvent,
    MissionState,
    Note,
    Outgoing,
    TakeoffEvent,
)
from controller.autopilot.commander import Commander
from tests.support.commander import (
    MISSION,
    NAN7,
    ORIGIN_ALT_M,
    P_E,
    SETTINGS,
    arm,
    params,
    state,
)


@pytest.fixture
def cmd() -> Commander:
    c = Commander(setting=SETTINGS.__getitem__, origin_alt_msl_m=ORIGIN_ALT_M, state_timeout_s=0.5)
    c.on_state(state(), 0.0)
    return c


def set_mode(c: Commander, mode: FlightMode, now: float = 0.1):
    main, sub = mode.value
    return c.command(mavlink.MAV_CMD_DO_SET_MODE, params(129, main, sub), now)


def texts(reply) -> list[str]:
    return [o.text for o in reply.outputs if isinstance(o, Note)]


# ------------------------------------------------------------------------- modes


def test_px4_custom_mode_encoding() -> None:
    # px4_custom_mode.h: main << 16 | sub << 24; AUTO = 4, LOITER = 3, MISSION = 4.
    assert custom_mode(FlightMode.HOLD) == (4 << 16) | (3 << 24) == 0x03040000
    assert custom_mode(FlightMode.MISSION) == 0x04040000
    assert all(mode_from_custom(custom_mode(m)) is m for m in FlightMode)
    assert mode_from_custom(3 << 16) is None  # POSCTL: not a mode of this vehicle
    assert base_mode(armed=True) & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert base_mode(armed=False) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


# ----------------------------------------------------------------------- arming


def test_arming_needs_a_fresh_valid_state() -> None:
    c = Commander(setting=SETTINGS.__getitem__, origin_alt_msl_m=ORIGIN_ALT_M)
    reply = c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params(1), 0.0)
    assert reply.result == mavlink.MAV_RESULT_DENIED
    assert texts(reply) == ["arming refused: no vehicle state yet"]
    c.on_state(state(valid=False), 1.0)
    reply = c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params(1), 1.1)
    assert texts(reply) == ["arming refused: state estimate not valid"]
    c.on_state(state(p_WB_W_m=np.array([math.nan, 0, 0])), 2.0)
    assert "not finite" in texts(c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params(1), 2.1))[0]
    c.on_state(state(), 3.0)
    reply = c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params(1), 3.7)  # 0.7 s old
    assert texts(reply) == ["arming refused: vehicle state is 0.7 s old"] and not c.armed
    reply = c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params(1), 3.2)
    assert reply.result == mavlink.MAV_RESULT_ACCEPTED and c.armed
    assert reply.outputs == [ArmEvent(True, forced=False, reason="command")]


def test_forced_arming_skips_validity_but_not_the_state() -> None:
    c = Commander(setting=SETTINGS.__getitem__, origin_alt_msl_m=ORIGIN_ALT_M)
    assert arm(c, force=True) == mavlink.MAV_RESULT_DENIED
    c.on_state(state(valid=False), 0.0)
    assert arm(c, force=True) == mavlink.MAV_RESULT_ACCEPTED


def test_home_is_set_at_the_first_valid_state_and_at_arming(cmd) -> None:
    assert cmd.home_W_m.tolist() == [0.0, 0.0, 2.0]
    cmd.on_state(state(p_WB_W_m=np.array([1.0, 2.0, 3.0])), 0.05)
    assert cmd.home_W_m.tolist() == [0.0, 0.0, 2.0]
    arm(cmd)
    assert cmd.home_W_m.tolist() == [1.0, 2.0, 3.0]


def test_disarm_in_the_air_needs_force(cmd) -> None:
    arm(cmd)
    reply = cmd.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params(0), 0.2)
    assert reply.result == mavlink.MAV_RESULT_DENIED and cmd.armed
    reply = cmd.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params(0, ARM_FORCE_MAGIC), 0.2)
    assert reply.result == mavlink.MAV_RESULT_ACCEPTED and not cmd.armed
    cmd.on_state(state(landed=LandedState.ON_GROUND), 0.3)
    arm(cmd, now=0.35)
    assert cmd.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params(0), 0.4).result == 0


def test_arm_param1_must_be_0_or_1(cmd) -> None:
    assert cmd.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params(0.5), 0.1).result == (
        mavlink.MAV_RESULT_DENIED
    )


# ---------------------------------------------------------------------- mission


def test_start_needs_a_mission_and_arming(cmd) -> None:
    reply = set_mode(cmd, FlightMode.MISSION)
    assert reply.result == mavlink.MAV_RESULT_DENIED
    assert texts(reply) == ["mission refused: no mission uploaded"]
    cmd.on_mission(MissionAcceptedEvent(MISSION))
    reply = set_mode(cmd, FlightMode.MISSION)
    assert texts(reply) == ["mission refused: arm first"]
    arm(cmd)
    reply = set_mode(cmd, FlightMode.MISSION)
    assert reply.result == mavlink.MAV_RESULT_ACCEPTED
    assert reply.outputs == [MissionStartEvent(MISSION, resume=False)]
    assert (cmd.mode, cmd.mission_state) == (FlightMode.MISSION, MissionState.ACTIVE)
    assert cmd.busy is not None


def test_start_refused_far_from_the_start_pose(cmd) -> None:
    arm(cmd)
    cmd.on_mission(MissionAcceptedEvent(MISSION))
    cmd.on_state(state(p_WE_W_m=P_E + np.array([0.0, 0.3, 0.0])), 0.2)
    reply = cmd.command(mavlink.MAV_CMD_MISSION_START, params(0, 0), 0.3)
    assert reply.result == mavlink.MAV_RESULT_DENIED
    assert texts(reply)[0].startswith("mission refused: end-effector 0.30 m / 0 deg")


def test_progress_reached_items_and_completion(cmd) -> None:
    arm(cmd)
    cmd.on_mission(MissionAcceptedEvent(MISSION))
    cmd.command(mavlink.MAV_CMD_MISSION_START, params(0, 0), 0.1)
    out = cmd.on_state(state(mission_time_s=0.0), 0.2)  # header and waypoint 1 at t = 0
    assert [o.msg.seq for o in out if isinstance(o, Outgoing)] == [0, 1]
    assert cmd.on_state(state(mission_time_s=1.0), 0.3) == []
    out = cmd.on_state(state(mission_time_s=2.0), 0.4)
    assert [o.msg.get_type() for o in out if isinstance(o, Outgoing)] == ["MISSION_ITEM_REACHED"]
    assert cmd.mission_state is MissionState.COMPLETE and cmd.busy is None
    assert cmd.mode is FlightMode.MISSION  # holds the final pose in MISSION, as PX4
    # Entering MISSION again restarts it from the start.
    reply = set_mode(cmd, FlightMode.MISSION, 0.5)
    assert reply.outputs == [MissionStartEvent(MISSION, resume=False)] and cmd.reached == 0


def test_hold_pauses_and_mission_resumes(cmd) -> None:
    arm(cmd)
    cmd.on_mission(MissionAcceptedEvent(MISSION))
    set_mode(cmd, FlightMode.MISSION)
    reply = set_mode(cmd, FlightMode.HOLD)
    assert reply.outputs == [HoldEvent()] and cmd.mission_state is MissionState.PAUSED
    assert cmd.busy is None  # a held mission may be replaced
    reply = cmd.command(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, params(1), 0.2)
    assert reply.outputs == [MissionStartEvent(MISSION, resume=True)]
    reply = cmd.command(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, params(0), 0.3)
    assert reply.outputs == [HoldEvent()] and cmd.mode is FlightMode.HOLD


def test_clearing_forgets_the_mission(cmd) -> None:
    arm(cmd)
    cmd.on_mission(MissionAcceptedEvent(MISSION))
    cmd.on_mission(MissionClearedEvent())
    assert cmd.mission is None and cmd.mission_state is MissionState.NO_MISSION
    assert texts(set_mode(cmd, FlightMode.MISSION)) == ["mission refused: no mission uploaded"]


def test_mission_start_only_from_item_0(cmd) -> None:
    arm(cmd)
    cmd.on_mission(MissionAcceptedEvent(MISSION))
    reply = cmd.command(mavlink.MAV_CMD_MISSION_START, params(1, 2), 0.1)
    assert reply.result == mavlink.MAV_RESULT_DENIED


# ----------------------------------------------------------- other commands


def test_unknown_mode_and_unknown_command(cmd) -> None:
    reply = cmd.command(mavlink.MAV_CMD_DO_SET_MODE, params(129, 3, 0), 0.1)  # POSCTL
    assert reply.result == mavlink.MAV_RESULT_DENIED and texts(reply) == ["mode 3/0 not available"]
    reply = cmd.command(mavlink.MAV_CMD_DO_SET_MODE, params(81, 4, 4), 0.1)  # no custom bit
    assert reply.result == mavlink.MAV_RESULT_DENIED
    assert cmd.command(31999, params(), 0.1).result == mavlink.MAV_RESULT_UNSUPPORTED
    assert cmd.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, params(), 0.1).result == (
        mavlink.MAV_RESULT_UNSUPPORTED
    )


def test_takeoff_then_hold_once_reached(cmd) -> None:
    assert cmd.command(mavlink.MAV_CMD_NAV_TAKEOFF, params(), 0.1).result == (
        mavlink.MAV_RESULT_DENIED
    )
    arm(cmd)
    reply = cmd.command(mavlink.MAV_CMD_NAV_TAKEOFF, params(), 0.1)  # NaN altitude
    assert reply.outputs == [TakeoffEvent(2.0 + 2.5)] and cmd.mode is FlightMode.TAKEOFF
    assert cmd.on_state(state(p_WB_W_m=np.array([0, 0, 4.0])), 0.2) == []
    assert cmd.on_state(state(p_WB_W_m=np.array([0, 0, 4.4])), 0.3) == [HoldEvent()]
    reply = cmd.command(mavlink.MAV_CMD_NAV_TAKEOFF, params(*NAN7[:6], ORIGIN_ALT_M + 3.0), 0.35)
    assert reply.outputs == [TakeoffEvent(3.0)]  # p7 is AMSL


@pytest.mark.parametrize("z_m", [3.4e38, 30.01, 0.29, -1.0])
def test_takeoff_outside_the_mission_altitudes_is_denied(cmd, z_m) -> None:
    # MIS_MIN_ALT (0.3 m) to the workspace top (30 m); the 3.4e38 m first
    arm(cmd)
    reply = cmd.command(mavlink.MAV_CMD_NAV_TAKEOFF, params(*NAN7[:6], ORIGIN_ALT_M + z_m), 0.1)
    assert reply.result == mavlink.MAV_RESULT_DENIED and cmd.mode is FlightMode.HOLD
    assert "takeoff refused: altitude" in reply.outputs[0].text
    for z_ok in (0.31, 29.99):
        reply = cmd.command(
            mavlink.MAV_CMD_NAV_TAKEOFF, params(*NAN7[:6], ORIGIN_ALT_M + z_ok), 0.1
        )
        assert [e.altitude_W_m for e in reply.outputs] == [pytest.approx(z_ok)]


def test_land_then_disarm_on_the_ground(cmd) -> None:
    arm(cmd)
    reply = cmd.command(mavlink.MAV_CMD_NAV_LAND, params(), 0.1)
    assert reply.outputs == [LandEvent()] and cmd.mode is FlightMode.LAND
    out = cmd.on_state(state(landed=LandedState.ON_GROUND), 0.2)
    assert ArmEvent(False, reason="landed") in out and not cmd.armed
