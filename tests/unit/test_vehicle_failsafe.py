"""Unit tests of the commander's link-loss failsafe (controller/autopilot/commander.py).

Pure, with a fake clock: the test says when each link was heard and calls
``tick(now)``; it checks every transition: no peer -> never lost; lost while
idle -> announced only; lost while a mission flies -> HOLD, then LAND after
COM_FAIL_ACT_T; link back -> announced, the vehicle stays in HOLD (or keeps
landing) until the operator resumes; takeover and disarm end the failsafe.
"""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.vehicle_autopilot import LinkRole
from bridge.vehicle_modes import FlightMode
from bridge.vehicle_state import (
    HoldEvent,
    LandEvent,
    MissionAcceptedEvent,
    MissionStartEvent,
    MissionState,
    Note,
)
from controller.autopilot.commander import Commander
from tests.support.commander import MISSION, ORIGIN_ALT_M, SETTINGS, arm, params, state

GCS, API = 0, 1
FAILSAFE = {"COM_DL_LOSS_T": 10.0, "COM_OF_LOSS_T": 1.0, "COM_FAIL_ACT_T": 5.0}


@pytest.fixture
def settings() -> dict[str, float]:
    return {**SETTINGS, **FAILSAFE}


@pytest.fixture
def cmd(settings) -> Commander:
    """A commander with a GCS and an API link, both heard at t = 0, state fresh."""
    c = Commander(
        setting=settings.__getitem__,
        origin_alt_msl_m=ORIGIN_ALT_M,
        state_timeout_s=1e9,  # the fake clock runs for many seconds; the state stays fresh
        link_roles=(LinkRole.GCS, LinkRole.API),
    )
    c.on_state(state(), 0.0)
    c.link_heard(GCS, 0.0)
    c.link_heard(API, 0.0)
    return c


def fly(c: Commander, now: float = 0.1) -> None:
    arm(c, now)
    c.on_mission(MissionAcceptedEvent(MISSION))
    reply = c.command(mavlink.MAV_CMD_MISSION_START, params(0, 0), now)
    assert reply.result == mavlink.MAV_RESULT_ACCEPTED


def notes(out) -> list[str]:
    return [o.text for o in out if isinstance(o, Note)]


def events(out) -> list:
    return [o for o in out if isinstance(o, HoldEvent | LandEvent | MissionStartEvent)]


def hear(c: Commander, link: int, t0: float, t1: float, step: float = 0.5) -> list:
    """Keep ``link`` alive from t0 to t1 (the other link as the caller left it); ticks."""
    out, t = [], t0
    while t <= t1:
        out += c.link_heard(link, t)
        out += c.tick(t)
        t += step
    return out


def test_a_link_that_never_had_a_peer_is_never_lost(settings) -> None:
    c = Commander(
        setting=settings.__getitem__,
        origin_alt_msl_m=ORIGIN_ALT_M,
        state_timeout_s=1e9,
        link_roles=(LinkRole.GCS, LinkRole.API),
    )
    c.on_state(state(), 0.0)
    fly(c)
    assert c.tick(1000.0) == [] and c.status().links_lost == ()


@pytest.mark.parametrize("role", [LinkRole.GCS, LinkRole.API])
def test_only_a_gcs_heartbeat_makes_a_link_watched(settings, role) -> None:
    settings["COM_OF_LOSS_T"] = settings["COM_DL_LOSS_T"]  # one timeline for both roles
    c = Commander(
        setting=settings.__getitem__,
        origin_alt_msl_m=ORIGIN_ALT_M,
        state_timeout_s=1e9,
        link_roles=(role,),
    )
    c.on_state(state(), 0.0)
    # a script's command, or a HEARTBEAT of another type (a camera, a stray peer):
    # no connected ground station yet (the endpoint passes gcs_heartbeat False for both)
    c.link_heard(0, 0.0, gcs_heartbeat=False)
    fly(c)
    assert c.tick(100.0) == [] and c.mode is FlightMode.MISSION
    c.link_heard(0, 100.0)  # its GCS HEARTBEAT: watched from now on
    c.link_heard(0, 109.0, gcs_heartbeat=False)
    if role is LinkRole.GCS:  # PX4: only GCS heartbeats feed COM_DL_LOSS_T
        assert events(c.tick(110.05)) == [HoldEvent("GCS link lost")]
    else:  # any message keeps an API link alive
        assert c.tick(119.0) == []
        assert events(c.tick(119.05)) == [HoldEvent("API link lost")]


def test_one_ground_station_leaving_while_another_stays_is_no_loss(settings) -> None:
    # PX4 takes the last heartbeat of any ground station: MAVProxy closing while the
    # operator's ground station keeps beating on another link must not hold the mission.
    c = Commander(
        setting=settings.__getitem__,
        origin_alt_msl_m=ORIGIN_ALT_M,
        state_timeout_s=1e9,
        link_roles=(LinkRole.GCS, LinkRole.API, LinkRole.GCS),
    )
    c.on_state(state(), 0.0)
    for link in range(3):
        c.link_heard(link, 0.0)
    fly(c)
    out = []
    for k in range(61):  # 30 s: links 0 and 1 beat, link 2 (MAVProxy) is silent after t = 0
        out += c.link_heard(0, 0.5 * k) + c.link_heard(1, 0.5 * k) + c.tick(0.5 * k)
    assert events(out) == [] and c.status().links_lost == ()
    # Only when the last ground station goes quiet too is the GCS lost.
    assert events(hear(c, 1, 30.0, 40.05, step=0.05)) == [HoldEvent("GCS link lost")]


def test_loss_while_idle_is_announced_without_failsafe(cmd) -> None:
    assert cmd.tick(10.0) == [Note("API link lost: nothing for 10.0 s")]  # API: > 1 s
    cmd.link_heard(API, 10.0)
    assert cmd.tick(10.0) == []
    out = cmd.tick(10.01)  # GCS: 10.01 s > 10 s
    assert out == [Note("GCS link lost: nothing for 10.0 s")] and cmd.mode is FlightMode.HOLD
    assert cmd.status().links_lost == ("GCS",) and cmd.status().failsafe == ""
    assert cmd.link_heard(GCS, 11.0) == [Note("GCS link regained", mavlink.MAV_SEVERITY_INFO)]
    assert cmd.status().links_lost == ()


def test_silence_up_to_the_loss_time_is_not_a_loss(cmd) -> None:
    fly(cmd)
    assert hear(cmd, API, 0.0, 9.5) == []  # GCS silent 9.5 s of its 10 s
    assert cmd.tick(10.0) == [] and cmd.mode is FlightMode.MISSION


def test_api_loss_during_a_mission_holds_then_lands(cmd) -> None:
    fly(cmd)
    cmd.link_heard(GCS, 1.0)
    out = cmd.tick(1.05)  # API silent 1.05 s > COM_OF_LOSS_T
    assert events(out) == [HoldEvent("API link lost")]
    assert notes(out) == [
        "API link lost: nothing for 1.1 s",
        "failsafe: API link lost: hold, land in 5 s",
    ]
    assert (cmd.mode, cmd.mission_state) == (FlightMode.HOLD, MissionState.PAUSED)
    assert cmd.status().failsafe == "API link lost" and cmd.busy is None
    # Hold for COM_FAIL_ACT_T (the GCS link stays alive), then land.
    assert events(hear(cmd, GCS, 1.5, 6.0)) == []
    out = cmd.tick(6.05)
    assert events(out) == [LandEvent("API link lost")] and cmd.mode is FlightMode.LAND
    assert notes(out) == ["failsafe: API link lost: landing"]
    assert events(hear(cmd, GCS, 6.5, 30.0)) == []  # lands once


def test_gcs_loss_uses_its_own_time(cmd) -> None:
    fly(cmd)
    assert events(hear(cmd, API, 0.0, 10.0)) == []
    out = cmd.link_heard(API, 10.05) + cmd.tick(10.05)
    assert events(out) == [HoldEvent("GCS link lost")]


def test_link_back_during_hold_cancels_the_land_and_stays_in_hold(cmd) -> None:
    fly(cmd)
    cmd.link_heard(GCS, 1.0)
    cmd.tick(1.05)
    out = cmd.link_heard(API, 3.0)
    assert notes(out) == [
        "API link regained",
        "failsafe over: holding; resume the mission to continue",
    ]
    assert cmd.status().failsafe == "" and cmd.mode is FlightMode.HOLD
    both = [*hear(cmd, API, 3.0, 20.0)]
    assert events(both) == [] and cmd.mode is FlightMode.HOLD  # never lands, never resumes
    # The operator resumes: the mission continues where it was held.
    reply = cmd.command(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, params(1), 20.0)
    assert reply.outputs == [MissionStartEvent(MISSION, resume=True)]


def test_link_back_during_land_keeps_landing(cmd) -> None:
    fly(cmd)
    cmd.link_heard(GCS, 1.0)
    cmd.tick(1.05)
    hear(cmd, GCS, 1.5, 6.5)
    assert cmd.mode is FlightMode.LAND
    out = cmd.link_heard(API, 7.0)
    assert notes(out)[-1] == "failsafe over: still landing; send a mode to take over"
    assert cmd.mode is FlightMode.LAND


def test_operator_takeover_ends_the_failsafe(cmd) -> None:
    fly(cmd)
    cmd.link_heard(GCS, 1.0)
    cmd.tick(1.05)  # API lost: hold
    # Over the GCS link the operator resumes the mission while the API link is still lost.
    reply = cmd.command(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, params(1), 2.0)
    assert reply.outputs[0] == MissionStartEvent(MISSION, resume=True)
    assert "failsafe (API link lost) ended: operator took over" in notes(reply.outputs)
    assert events(hear(cmd, GCS, 2.0, 30.0)) == []  # no land, no second hold
    assert cmd.mode is FlightMode.MISSION


def test_mission_started_with_a_link_already_lost_is_not_held(cmd) -> None:
    cmd.link_heard(GCS, 1.0)
    cmd.tick(1.05)  # API lost while idle
    fly(cmd, 1.1)
    assert events(hear(cmd, GCS, 1.5, 20.0)) == [] and cmd.mode is FlightMode.MISSION


def test_forced_disarm_ends_the_failsafe(cmd) -> None:
    fly(cmd)
    cmd.link_heard(GCS, 1.0)
    cmd.tick(1.05)
    reply = cmd.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params(0, 21196), 2.0)
    assert reply.result == mavlink.MAV_RESULT_ACCEPTED and not cmd.armed
    assert cmd.status().failsafe == "" and events(hear(cmd, GCS, 2.0, 20.0)) == []


def test_arming_again_does_not_count_as_takeover(cmd) -> None:
    fly(cmd)
    cmd.link_heard(GCS, 1.0)
    cmd.tick(1.05)
    assert cmd.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params(1), 2.0).result == 0
    assert cmd.status().failsafe == "API link lost"


def test_zero_loss_time_turns_the_check_off(cmd, settings) -> None:
    settings["COM_OF_LOSS_T"] = 0.0
    fly(cmd)
    assert events(hear(cmd, GCS, 0.0, 20.0)) == [] and cmd.mode is FlightMode.MISSION


def test_zero_hold_time_lands_at_the_next_tick(cmd, settings) -> None:
    settings["COM_FAIL_ACT_T"] = 0.0
    fly(cmd)
    cmd.link_heard(GCS, 1.0)
    out = cmd.tick(1.05)
    assert events(out) == [HoldEvent("API link lost"), LandEvent("API link lost")]


def test_a_completed_mission_is_not_flying(cmd) -> None:
    fly(cmd)
    cmd.on_state(state(mission_time_s=2.0), 0.5)
    assert cmd.mission_state is MissionState.COMPLETE
    cmd.link_heard(GCS, 1.0)
    assert events(cmd.tick(1.6)) == []
