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
                          MIS_TAKEOFF_ALT; the target height must lie within
                          [MIS_MIN_ALT, the workspace top] (`mission.
                          validation.MissionLimits`, 30 m). Mode TAKEOFF, then
                          HOLD within 0.2 m.
21 NAV_LAND               armed only; mode LAND; disarms once the state reports
                          ON_GROUND.
========================  =====================================================

Parameters reach this machine already checked against the MAVLink definitions
(`bridge.command_checks`); what needs the vehicle's state (home, limits) is
checked here.

Entering MISSION needs a stored mission, arming and a valid state; starting it
(not resuming a held one) also needs the end-effector within MIS_START_TOL /
MIS_START_ATOL of the mission's start pose, if the state reports that pose. A
mission that is flying refuses new uploads and clears (``busy``). While it flies,
the controller's ``mission_time_s`` drives the progress: each item passed is
announced once with MISSION_ITEM_REACHED, and when the last one is reached the
mission is COMPLETE (the mode stays MISSION, holding the final pose, as PX4's
does); entering MISSION again restarts it.

Link-loss failsafe (after PX4's commander and failsafe framework). Each link
has a role, GCS or API. A link has a *peer* once a HEARTBEAT of type
MAV_TYPE_GCS arrived on it (the MAVLink way of a ground station, or MAVSDK as
one, saying "I am connected"). PX4 counts exactly those for ``COM_DL_LOSS_T``:
its receiver records a heartbeat's type only for MAV_TYPE_GCS or its own system
(``MavlinkReceiver::handle_message_heartbeat``) and ``Commander::dataLinkCheck``
takes ``_datalink_last_heartbeat_gcs`` from ``telemetry.heartbeat_type_gcs``
alone (PX4-Autopilot ``src/modules/commander/Commander.cpp``); a heartbeat of
any other type (a camera, a companion computer, a stray peer) neither arms nor
feeds it. So a GCS link stays alive on GCS heartbeats only (its loss time must
exceed the ground station's heartbeat period, 1 s); an API link, whose loss time
is short, is kept alive by any accepted message once it has a peer (the PING
probes of `bridge.vehicle` answer for an idle MAVSDK). A link that never had a
peer is never watched, so a script that only sends commands, or no client at
all, never trips it. A *role*
is lost once nothing arrived on any of its watched links for longer than its
loss time: ``COM_DL_LOSS_T`` (default 10 s, PX4's value) for GCS,
``COM_OF_LOSS_T`` (default 1 s, PX4's offboard-loss value) for API; 0 turns the
check off. As in PX4, which takes the last heartbeat of *any* ground station,
one ground station leaving (MAVProxy closed) while another one stays is no
loss. Each loss and each return is announced by STATUSTEXT. When a role is lost
while a mission flies:

==========  =============================================================
HOLD        at once: mode HOLD, mission PAUSED, ``HoldEvent(reason)``,
            STATUSTEXT (critical) "failsafe: GCS link lost: hold, land in 5 s"
LAND        ``COM_FAIL_ACT_T`` (default 5 s, PX4's hold delay) later, if a
            lost link is still lost and nobody took over: mode LAND,
            ``LandEvent(reason)``, STATUSTEXT
link back   the failsafe ends (no LAND if it had not started yet), announced;
            the vehicle *stays* in HOLD (or keeps landing) until the operator
            sends a mode: resuming the mission continues it where it was held.
            This is PX4's choice (its link-loss actions clear only on a mode
            change or disarm): a link that flickers must not restart a
            mission by itself.
takeover    an accepted mode command or a disarm (over any link) ends the
            failsafe too, as PX4's user takeover; a mission started or
            resumed while a link is already lost does not trigger it (the
            operator decided), only a loss during the flight does.
==========  =============================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from bridge.command_checks import ARM_FORCE_MAGIC, param_int
from bridge.mavlink_enums import MODE_FLAG_CUSTOM_MODE_ENABLED, Command, CommandResult, Severity
from bridge.vehicle_autopilot import CommandReply, LinkRole, Output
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
    TakeoffEvent,
    VehicleState,
    item_reached,
)
from mission.encoding import EndEffectorMission
from mission.validation import MissionLimits, start_pose_error

TAKEOFF_DONE_M = 0.2
#: Highest vehicle altitude a takeoff may aim at: the top of the mission workspace [m].
WORKSPACE_TOP_M = MissionLimits().workspace_max_W_m[2]


#: Loss time parameter of each role [s] (`controller.autopilot.parameters`).
LOSS_TIME_PARAM = {LinkRole.GCS: "COM_DL_LOSS_T", LinkRole.API: "COM_OF_LOSS_T"}
#: Hold before the failsafe lands [s].
HOLD_TIME_PARAM = "COM_FAIL_ACT_T"


def _denied(text: str) -> CommandReply:
    return CommandReply(CommandResult.DENIED, [Note(text)])


def _accepted(*outputs: Output) -> CommandReply:
    return CommandReply(CommandResult.ACCEPTED, list(outputs))


class Commander:
    """Arming, mode and mission state of the vehicle (see the module docstring).

    It implements `bridge.vehicle_autopilot.Autopilot`, the interface the vehicle
    endpoint drives.

    Parameters
    ----------
    setting : ``name -> value`` of the vehicle parameters it uses
        (MIS_TAKEOFF_ALT, MIS_MIN_ALT, MIS_START_TOL, MIS_START_ATOL, and COM_DL_LOSS_T,
        COM_OF_LOSS_T, COM_FAIL_ACT_T when it has links), read when needed.
    origin_alt_msl_m : altitude of the world origin [m], to read takeoff p7.
    state_timeout_s : a vehicle state older than this is no state [s].
    link_roles : the role of each link the endpoint serves, by link index, for
        the link-loss failsafe (none: no failsafe).
    """

    def __init__(
        self,
        *,
        setting: Callable[[str], float],
        origin_alt_msl_m: float,
        state_timeout_s: float = 0.5,
        link_roles: Sequence[LinkRole] = (),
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
        self._link_roles = tuple(link_roles)
        self._heard_s: list[float | None] = [None] * len(self._link_roles)  # None: no peer
        self._lost: set[LinkRole] = set()
        self._failsafe = ""  # reason of the failsafe under way
        self.link_losses = 0  # roles lost so far (all roles, all episodes)
        self._failsafe_since_s = math.nan

    # ----------------------------------------------------------------- queries

    def status(self) -> CommanderStatus:
        """Immutable snapshot for the controller."""
        return CommanderStatus(
            armed=self.armed,
            mode=self.mode,
            mission=self.mission,
            mission_state=self.mission_state,
            home_W_m=None if self.home_W_m is None else self.home_W_m.copy(),
            failsafe=self._failsafe,
            links_lost=tuple(role.name for role in LinkRole if role in self._lost),
        )

    @property
    def link_roles(self) -> tuple[LinkRole, ...]:
        """The role of each watched link, by link index (empty: no failsafe)."""
        return self._link_roles

    def loss_time_s(self, role: LinkRole) -> float:
        """Loss time of ``role`` [s] (``COM_DL_LOSS_T`` / ``COM_OF_LOSS_T``; 0: not watched)."""
        return self.setting(LOSS_TIME_PARAM[role]) if role in self._link_roles else 0.0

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
                out.append(item_reached(seq))
            self.reached = max(self.reached, n)
            if self.reached == len(self.mission.items):
                self.mission_state = MissionState.COMPLETE
                out.append(Note("mission complete", Severity.INFO))
        if (
            self.mode is FlightMode.TAKEOFF
            and abs(float(state.p_WB_W_m[2]) - self._takeoff_z_m) <= TAKEOFF_DONE_M
        ):
            self.mode = FlightMode.HOLD
            out.append(HoldEvent())
        if self.mode is FlightMode.LAND and self.armed and state.landed is LandedState.ON_GROUND:
            self.armed = False
            self.mode = FlightMode.HOLD
            self._failsafe = ""
            out += [
                ArmEvent(False, reason="landed"),
                Note("landed: disarmed", Severity.INFO),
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
        reply = self._command(command, p, now_s)
        arming = command == Command.COMPONENT_ARM_DISARM and p[0] == 1
        if self._failsafe and reply.result == CommandResult.ACCEPTED and not arming:
            # PX4's user takeover: the operator's mode (or disarm) ends the failsafe.
            reason, self._failsafe = self._failsafe, ""
            reply.outputs.append(Note(f"failsafe ({reason}) ended: operator took over"))
        return reply

    # ------------------------------------------------------ link-loss failsafe

    def link_heard(self, link: int, now_s: float, *, gcs_heartbeat: bool = True) -> list[Output]:
        """An accepted message arrived on ``link`` (its index).

        ``gcs_heartbeat``: it is a HEARTBEAT of type MAV_TYPE_GCS. Only such a
        heartbeat makes a link that has no peer yet one that is watched, and only
        such heartbeats keep a GCS link alive; any message keeps a watched API
        link alive (module notes).
        """
        role = self._link_roles[link]
        if not gcs_heartbeat and (role is LinkRole.GCS or self._heard_s[link] is None):
            return []
        self._heard_s[link] = now_s
        if role not in self._lost:
            return []
        self._lost.discard(role)
        out: list[Output] = [Note(f"{role.name} link regained", Severity.INFO)]
        if self._failsafe and not self._lost:
            self._failsafe = ""
            if self.mode is FlightMode.LAND:
                text = "failsafe over: still landing; send a mode to take over"
            else:
                text = "failsafe over: holding; resume the mission to continue"
            out.append(Note(text))
        return out

    def tick(self, now_s: float) -> list[Output]:
        """Detect lost roles and run the failsafe's timer (call it every endpoint pass)."""
        out: list[Output] = []
        for role in LinkRole:
            heard = [
                t
                for r, t in zip(self._link_roles, self._heard_s, strict=True)
                if r is role and t is not None
            ]
            if not heard or role in self._lost:
                continue
            timeout_s = self.setting(LOSS_TIME_PARAM[role])
            silent_s = now_s - max(heard)
            if timeout_s <= 0.0 or silent_s <= timeout_s:
                continue
            self._lost.add(role)
            self.link_losses += 1
            out.append(Note(f"{role.name} link lost: nothing for {silent_s:.1f} s"))
            if self._flying_mission and not self._failsafe:
                out += self._failsafe_hold(f"{role.name} link lost", now_s)
        if (
            self._failsafe
            and self.mode is FlightMode.HOLD
            and now_s - self._failsafe_since_s >= self.setting(HOLD_TIME_PARAM)
        ):
            self.mode = FlightMode.LAND
            out += [
                LandEvent(self._failsafe),
                Note(f"failsafe: {self._failsafe}: landing", Severity.CRITICAL),
            ]
        return out

    @property
    def _flying_mission(self) -> bool:
        return (
            self.armed
            and self.mode is FlightMode.MISSION
            and self.mission_state is MissionState.ACTIVE
        )

    def _failsafe_hold(self, reason: str, now_s: float) -> list[Output]:
        self.mode, self.mission_state = FlightMode.HOLD, MissionState.PAUSED
        self._failsafe, self._failsafe_since_s = reason, now_s
        hold_s = self.setting(HOLD_TIME_PARAM)
        return [
            HoldEvent(reason),
            Note(f"failsafe: {reason}: hold, land in {hold_s:.0f} s", Severity.CRITICAL),
        ]

    # --------------------------------------------------------------- internals

    def _command(self, command: int, p: tuple[float, ...], now_s: float) -> CommandReply:
        if command == Command.COMPONENT_ARM_DISARM:
            return self._arm_disarm(p, now_s)
        if command == Command.DO_SET_MODE:
            if not param_int(p[0]) & MODE_FLAG_CUSTOM_MODE_ENABLED:
                return _denied(f"mode {p[0]:g} refused: only PX4 custom modes")
            mode = mode_from_px4(param_int(p[1]), param_int(p[2]))
            if mode is None:
                return _denied(f"mode {param_int(p[1])}/{param_int(p[2])} not available")
            return self._enter(mode, now_s, p)
        if command == Command.MISSION_START:
            if p[0] != 0:
                return _denied("mission start: only from item 0")
            return self._enter(FlightMode.MISSION, now_s, p)
        if command == Command.DO_PAUSE_CONTINUE:
            return self._enter(FlightMode.MISSION if p[0] == 1 else FlightMode.HOLD, now_s, p)
        if command == Command.NAV_LOITER_UNLIM:
            return self._enter(FlightMode.HOLD, now_s, p)
        if command == Command.NAV_TAKEOFF:
            return self._enter(FlightMode.TAKEOFF, now_s, p)
        if command == Command.NAV_LAND:
            return self._enter(FlightMode.LAND, now_s, p)
        return CommandReply(CommandResult.UNSUPPORTED)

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
            low, high = self.setting("MIS_MIN_ALT"), WORKSPACE_TOP_M
            if not low <= z <= high:
                return _denied(
                    f"takeoff refused: altitude {z:g} m outside [{low:g}, {high:g}] m "
                    "(MIS_MIN_ALT, the workspace top)"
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
