"""The vehicle's commander: arming, modes and mission progress, as a pure state machine.

It answers the COMMAND_LONG / COMMAND_INT commands that change what the vehicle
does, each with a COMMAND_ACK result and, when it refuses, a STATUSTEXT saying
why (MAV_RESULT_DENIED); commands it does not know are MAV_RESULT_UNSUPPORTED.
The endpoint answers the telemetry commands (511, 512, ...) itself.

========================  =====================================================
command                   behaviour
========================  =====================================================
400 COMPONENT_ARM_DISARM  p1 = 1 arms if a vehicle state arrived within
                          ``state_timeout_s``, is finite and marked valid
                          (p2 = 21196 forces: only a state is needed). p1 = 0
                          disarms on the ground; in the air only forced. Home is
                          set at the first valid state and at each arming.
176 DO_SET_MODE           p1 must carry MAV_MODE_FLAG_CUSTOM_MODE_ENABLED; p2, p3
                          the PX4 main/sub mode (`bridge.vehicle_modes`).
300 MISSION_START         as DO_SET_MODE to MISSION; p1 (first item) must be 0.
193 DO_PAUSE_CONTINUE     p1 = 0 holds, p1 = 1 continues the mission.
17 NAV_LOITER_UNLIM       hold.
22 NAV_TAKEOFF            armed only; p7 altitude AMSL [m], NaN: home +
                          MIS_TAKEOFF_ALT. Mode TAKEOFF, then HOLD within 0.2 m.
21 NAV_LAND               armed only; mode LAND; disarms once the state reports
                          ON_GROUND.
========================  =====================================================

Entering MISSION needs a stored mission, arming and a valid state; starting it
(not resuming a held one) also needs the end-effector within MIS_START_TOL /
MIS_START_ATOL of the mission's start pose, if the state reports that pose. A
mission that is flying refuses new uploads and clears (``busy``). While it flies,
the controller's ``mission_time_s`` drives the progress: each item passed is
announced once with MISSION_ITEM_REACHED, and when the last one is reached the
mission is COMPLETE (the mode stays MISSION, holding the final pose, as PX4's
does); entering MISSION again restarts it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bridge.vehicle_modes import FlightMode, mode_from_px4
from bridge.vehicle_state import (
    ArmEvent,
    CommanderStatus,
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
    VehicleEvent,
    VehicleState,
)
from mission.encoding import EndEffectorMission
from mission.validation import start_pose_error

ARM_FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM p2 that forces (PX4, MAVSDK kill())
TAKEOFF_DONE_M = 0.2

Output = Outgoing | Note | VehicleEvent


@dataclass(frozen=True)
class CommandReply:
    """What a command produced: the COMMAND_ACK result and what else follows."""

    result: int
    outputs: list[Output] = field(default_factory=list)


def param_int(x: float) -> int:
    """A command parameter as an integer; NaN (MAVSDK's "unused") and infinities give -1."""
    return int(x) if math.isfinite(x) else -1


def _denied(text: str) -> CommandReply:
    return CommandReply(mavlink.MAV_RESULT_DENIED, [Note(text)])


def _accepted(*outputs: Output) -> CommandReply:
    return CommandReply(mavlink.MAV_RESULT_ACCEPTED, list(outputs))


class Commander:
    """Arming, mode and mission state of the vehicle (see the module docstring).

    Parameters
    ----------
    setting : ``name -> value`` of the vehicle parameters it uses
        (MIS_TAKEOFF_ALT, MIS_START_TOL, MIS_START_ATOL), read when needed.
    origin_alt_msl_m : altitude of the world origin [m], to read takeoff p7.
    state_timeout_s : a vehicle state older than this is no state [s].
    """

    def __init__(
        self,
        *,
        setting: Callable[[str], float],
        origin_alt_msl_m: float,
        state_timeout_s: float = 0.5,
    ) -> None:
        self.setting = setting
        self.origin_alt_msl_m = origin_alt_msl_m
        self.state_timeout_s = state_timeout_s
        self.armed = False
        self.mode = FlightMode.HOLD
        self.mission: EndEffectorMission | None = None
        self.mission_state = MissionState.NO_MISSION
        self.reached = 0  # items of the running mission reached so far
        self.home_W_m: np.ndarray | None = None
        self.state: VehicleState | None = None
        self._state_time_s = -math.inf
        self._takeoff_z_m = math.nan

    # ----------------------------------------------------------------- queries

    def status(self) -> CommanderStatus:
        """Immutable snapshot for the controller."""
        return CommanderStatus(
            armed=self.armed,
            mode=self.mode,
            mission=self.mission,
            mission_state=self.mission_state,
            home_W_m=None if self.home_W_m is None else self.home_W_m.copy(),
        )

    @property
    def busy(self) -> str | None:
        """Why the stored mission may not change now, or None."""
        if self.mode is FlightMode.MISSION and self.mission_state is MissionState.ACTIVE:
            return "a mission is flying (switch to HOLD first)"
        return None

    def state_problem(self, now_s: float, *, forced: bool = False) -> str | None:
        """Why the vehicle state does not allow arming or starting, or None."""
        s = self.state
        if s is None:
            return "no vehicle state yet"
        age = now_s - self._state_time_s
        if age > self.state_timeout_s:
            return f"vehicle state is {age:.1f} s old"
        if forced:
            return None
        if not s.finite():
            return "vehicle state is not finite"
        if not s.valid:
            return "state estimate not valid"
        return None

    # ------------------------------------------------------------------ inputs

    def on_state(self, state: VehicleState, now_s: float) -> list[Output]:
        """A new vehicle state: mission progress, end of takeoff, disarm after landing."""
        self.state, self._state_time_s = state, now_s
        out: list[Output] = []
        if self.home_W_m is None and state.valid and state.finite():
            # PX4 sets home once the estimate is good, and again at each arming.
            self.home_W_m = np.array(state.p_WB_W_m, dtype=float)
        if (
            self.mode is FlightMode.MISSION
            and self.mission_state is MissionState.ACTIVE
            and self.mission is not None
            and math.isfinite(state.mission_time_s)
        ):
            n = self.mission.reached_count(state.mission_time_s)
            for seq in range(self.reached, n):
                out.append(Outgoing(mavlink.MAVLink_mission_item_reached_message(seq)))
            self.reached = max(self.reached, n)
            if self.reached == len(self.mission.items):
                self.mission_state = MissionState.COMPLETE
                out.append(Note("mission complete", mavlink.MAV_SEVERITY_INFO))
        if (
            self.mode is FlightMode.TAKEOFF
            and abs(float(state.p_WB_W_m[2]) - self._takeoff_z_m) <= TAKEOFF_DONE_M
        ):
            self.mode = FlightMode.HOLD
            out.append(HoldEvent())
        if self.mode is FlightMode.LAND and self.armed and state.landed is LandedState.ON_GROUND:
            self.armed = False
            self.mode = FlightMode.HOLD
            out += [
                ArmEvent(False, reason="landed"),
                Note("landed: disarmed", mavlink.MAV_SEVERITY_INFO),
            ]
        return out

    def on_mission(self, event: MissionAcceptedEvent | MissionClearedEvent) -> None:
        """The mission protocol stored a new mission or cleared it."""
        if isinstance(event, MissionAcceptedEvent):
            self.mission, self.mission_state = event.mission, MissionState.NOT_STARTED
        else:
            self.mission, self.mission_state = None, MissionState.NO_MISSION
        self.reached = 0

    def set_current(self, seq: int) -> list[Output]:
        """MISSION_SET_CURRENT: only 0 (restart) is possible, and not while flying."""
        if self.busy is not None:
            return [Note(f"set current refused: {self.busy}")]
        if self.mission is None or seq != 0:
            return [Note("set current refused: only item 0 of a stored mission")]
        self.mission_state, self.reached = MissionState.NOT_STARTED, 0
        return []

    def command(self, command: int, p: tuple[float, ...], now_s: float) -> CommandReply:
        """Handle one command; ``p`` holds params 1-7 (x, y of COMMAND_INT as floats)."""
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(p, now_s)
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            if not param_int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return _denied(f"mode {p[0]:g} refused: only PX4 custom modes")
            mode = mode_from_px4(param_int(p[1]), param_int(p[2]))
            if mode is None:
                return _denied(f"mode {param_int(p[1])}/{param_int(p[2])} not available")
            return self._enter(mode, now_s, p)
        if command == mavlink.MAV_CMD_MISSION_START:
            if p[0] != 0:
                return _denied("mission start: only from item 0")
            return self._enter(FlightMode.MISSION, now_s, p)
        if command == mavlink.MAV_CMD_DO_PAUSE_CONTINUE:
            return self._enter(FlightMode.MISSION if p[0] == 1 else FlightMode.HOLD, now_s, p)
        if command == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            return self._enter(FlightMode.HOLD, now_s, p)
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self._enter(FlightMode.TAKEOFF, now_s, p)
        if command == mavlink.MAV_CMD_NAV_LAND:
            return self._enter(FlightMode.LAND, now_s, p)
        return CommandReply(mavlink.MAV_RESULT_UNSUPPORTED)

    # --------------------------------------------------------------- internals

    def _arm_disarm(self, p: tuple[float, ...], now_s: float) -> CommandReply:
        forced = param_int(p[1]) == ARM_FORCE_MAGIC
        if p[0] == 1:
            if self.armed:
                return _accepted()
            problem = self.state_problem(now_s, forced=forced)
            if problem is not None:
                return _denied(f"arming refused: {problem}")
            assert self.state is not None
            self.armed = True
            self.home_W_m = np.array(self.state.p_WB_W_m, dtype=float)
            return _accepted(ArmEvent(True, forced=forced, reason="command"))
        if p[0] == 0:
            if not self.armed:
                return _accepted()
            landed = self.state is not None and self.state.landed is LandedState.ON_GROUND
            if not (landed or forced):
                return _denied("disarming refused: in the air (land, or force)")
            self.armed = False
            out: list[Output] = [ArmEvent(False, forced=forced, reason="command")]
            if self.mode is FlightMode.MISSION and self.mission_state is MissionState.ACTIVE:
                self.mission_state = MissionState.PAUSED
            self.mode = FlightMode.HOLD
            return _accepted(*out)
        return _denied(f"arm/disarm: param1 {p[0]:g} is neither 0 nor 1")

    def _enter(self, mode: FlightMode, now_s: float, p: tuple[float, ...]) -> CommandReply:
        if mode is FlightMode.HOLD:
            if self.mode is FlightMode.MISSION and self.mission_state is MissionState.ACTIVE:
                self.mission_state = MissionState.PAUSED
            self.mode = FlightMode.HOLD
            return _accepted(HoldEvent())
        if mode is FlightMode.MISSION and self.mission is None:
            return _denied("mission refused: no mission uploaded")
        if not self.armed:
            return _denied(f"{mode.name.lower()} refused: arm first")
        problem = self.state_problem(now_s)
        if problem is not None:
            return _denied(f"{mode.name.lower()} refused: {problem}")
        assert self.state is not None
        if mode is FlightMode.MISSION:
            return self._enter_mission()
        if mode is FlightMode.TAKEOFF:
            home_z = float(self.home_W_m[2]) if self.home_W_m is not None else 0.0
            z = (
                p[6] - self.origin_alt_msl_m
                if math.isfinite(p[6])
                else home_z + self.setting("MIS_TAKEOFF_ALT")
            )
            self._takeoff_z_m = z
            self.mode = FlightMode.TAKEOFF
            return _accepted(TakeoffEvent(z))
        self.mode = FlightMode.LAND
        return _accepted(LandEvent())

    def _enter_mission(self) -> CommandReply:
        m = self.mission
        assert m is not None  # checked by _enter
        if self.mode is FlightMode.MISSION and self.mission_state is MissionState.ACTIVE:
            return _accepted()
        resume = self.mission_state is MissionState.PAUSED
        if not resume:
            s = self.state
            assert s is not None
            if np.all(np.isfinite(s.p_WE_W_m)) and np.all(np.isfinite(s.R_WE)):
                d, a = start_pose_error(m, s.p_WE_W_m, s.R_WE)
                tol_d, tol_a = self.setting("MIS_START_TOL"), self.setting("MIS_START_ATOL")
                if d > tol_d or a > tol_a:
                    return _denied(
                        f"mission refused: end-effector {d:.2f} m / {math.degrees(a):.0f} deg "
                        f"from the start pose (max {tol_d:.2f} m / {math.degrees(tol_a):.0f} deg)"
                    )
            self.reached = 0
        self.mode, self.mission_state = FlightMode.MISSION, MissionState.ACTIVE
        return _accepted(MissionStartEvent(m, resume=resume))
