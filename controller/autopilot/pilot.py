"""The controller process's vehicle side: the endpoint's events applied to the flight.

The vehicle endpoint (`bridge.vehicle`, wired to this autopilot by
`controller.autopilot.endpoint`) runs in its own thread on UDP (GCS
``udpout:127.0.0.1:14550``, API ``udpout:127.0.0.1:14540+N``). Each control step
publishes the state from the estimate; its events are applied before the frame's
control step (`controller.autopilot.navigator.FlightPlan`):

* arm / disarm: motors and arm torques are zero while disarmed and the loop
  does not run; arming again restarts the estimator and the law at the next
  sample, holding the end-effector where it is;
* mission start: the decoded mission's trajectory, its clock starting at that
  step (a resume continues it); hold: the current reference pose, the mission
  clock stopped; takeoff / land: a straight end-effector move up / down to
  0.1 m above the ground, then hold (the airframe has no landing gear, so it
  never reports ON_GROUND: disarm with force after a land);
* parameters: applied to the running law at once (the law's `set_gains`);
* at the end of a mission, one STATUSTEXT with its tracking figures
  (`mission.figures.figures_text`);
* failure injection (MAV_CMD_INJECT_FAILURE, 420, e.g. MAVSDK's
  ``failure.inject``): forwarded to the plant on the TCP link before this
  frame's answer, the plant's COMMAND_ACK relayed to the requester, FAILED
  after 1 s without one; DENIED with ``failure_injection`` off
  (`controller.autopilot.failures`). A motor OFF or STUCK the plant accepted is taken
  out of the allocation while ``CA_FAILURE_MODE`` is 1 (`controller.allocation`),
  a stuck one at the thrust of the controls sent last.

`VehicleSide` is a part of `controller.node.ControllerNode` (a mixin): it works on
the node's loop, flight plan and links, whose attributes it declares.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from bridge.geometry import body_rate_from_euler_rates, rotation_from_ypr
from bridge.mavlink_enums import Command, Severity
from bridge.vehicle_state import (
    ArmEvent,
    CommandRequest,
    HoldEvent,
    LandEvent,
    MissionAcceptedEvent,
    MissionClearedEvent,
    MissionStartEvent,
    ParamEvent,
    TakeoffEvent,
    VehicleState,
)
from controller.autopilot.failures import FailureForwarder, motor_failures_after
from controller.autopilot.navigator import LAND_EE_HEIGHT_M, FlightPlan
from controller.loop import MAX_PREDICTED_STEPS, ControlLoop, sim_time_s
from controller.model import RobotModel

if TYPE_CHECKING:
    from bridge.robot_description import RobotDescription
    from bridge.vehicle import VehicleEndpoint
    from controller.config import ControllerConfig
    from controller.node_config import ControllerNodeConfig

_NAN3 = np.full(3, math.nan)
_NAN3.flags.writeable = False


class VehicleSide:
    """The vehicle endpoint, failure forwarding and flight plan of the controller process."""

    # What it uses of `controller.node.ControllerNode`.
    config: ControllerNodeConfig
    desc: RobotDescription
    gains: ControllerConfig
    loop: ControlLoop
    plan: FlightPlan
    vehicle: VehicleEndpoint | None  # once running
    failures: FailureForwarder | None
    recorder: object | None  # controller.viewer_log.ControllerViewerLog with --rerun
    armed: bool
    gate_open: bool
    _model: RobotModel
    _xi_meas: np.ndarray
    _last_ref: object | None
    _last_t_us: int
    _held_thrusts_n: dict[int, float]
    _answered_motors: np.ndarray
    _say: Callable[[str], None]
    _send: Callable[[object], None]  # to the plant (`controller.plant_link.PlantLink`)
    _apply_param: Callable[[ParamEvent], None]
    _log_path: Callable[..., None]

    def _open_vehicle(self) -> None:
        """Start the endpoint (heartbeats from now on) with failure forwarding."""
        from controller.autopilot.endpoint import make_vehicle_endpoint

        cfg = self.config
        self.vehicle = make_vehicle_endpoint(
            cfg.endpoint_config(),
            controller_config=self.gains,
            desc=self.desc,
        )
        # --failure-injection is SYS_FAILURE_EN's start value (set before the thread runs)
        self.vehicle.params.set("SYS_FAILURE_EN", float(cfg.failure_injection))
        self._open_failure_forwarder()
        if self.recorder is not None:
            self.recorder.watch_vehicle(self.vehicle)
        self.vehicle.start()
        gcs, api, *extra = cfg.vehicle_links
        more = f", also {', '.join(extra)}" if extra else ""
        self._say(f"vehicle endpoint: GCS {gcs}, API {api} (MAVSDK: udpin://{api[7:]}){more}")

    def _open_failure_forwarder(self) -> None:
        """Let the controller answer MAV_CMD_INJECT_FAILURE: it goes to the plant."""
        vehicle = self.vehicle
        self.failures = FailureForwarder(
            enabled=self.config.failure_injection,
            send=self._send,
            answer=vehicle.answer,
            notify=vehicle.notify,
            say=self._say,
            applied=self._on_failure_applied,
        )
        vehicle.forward(Command.INJECT_FAILURE)

    def _on_failure_applied(self, params: tuple[float, float, float], forces_n) -> None:
        failed = motor_failures_after(self._held_thrusts_n, params, forces_n)
        if failed != self._held_thrusts_n:
            self._held_thrusts_n = failed
            self._update_allocation()

    def _update_allocation(self) -> None:
        """Allocate around the failed motors if ``CA_FAILURE_MODE`` is 1 (PX4's)."""
        mode = self.vehicle.params.get("CA_FAILURE_MODE") if self.vehicle is not None else 1.0
        rotors = self._held_thrusts_n if mode == 1.0 else {}
        if rotors == self.loop.allocation.held_thrusts_n:
            return
        try:
            self.loop.set_failed_rotors(rotors)
        except ValueError as exc:  # e.g. every motor off: nothing to allocate to
            text = f"allocation unchanged: {exc}"
            self._say(text)
            if self.vehicle is not None:
                self.vehicle.notify(text, Severity.CRITICAL)
            return
        names = ", ".join(
            f"motor {i + 1}" + (f" (stuck at {f:.2f} N)" if f > 0.0 else "")
            for i, f in sorted(rotors.items())
        )
        text = f"allocation: rotors out: {names or 'none'}"
        self._say(text)
        if self.vehicle is not None:
            self.vehicle.notify(text, Severity.WARNING)

    def _answered_thrusts_n(self) -> np.ndarray:
        """Thrusts (8,) [N] the plant produced for the last answer (what a STUCK holds).

        Its motor commands through the float32 wire and the motor map, the failed rotors
        at their held thrusts. Taken when an injection is forwarded, not per frame: by
        then (strict lockstep) the ACK of every injection the plant applied before that
        answer's frame has arrived, so the held thrusts are those it flew with.
        """
        wire = self._answered_motors.astype(np.float32).astype(float)
        produced = self.loop.allocation.force_from_command(wire)
        for i, held in self._held_thrusts_n.items():
            produced[i] = held
        return produced

    def _service_vehicle(self, t_us: int) -> None:
        """Apply the endpoint's events (before this frame's control step)."""
        if self.vehicle is None:
            return
        for event in self.vehicle.poll_events():
            self._apply(event, sim_time_s(t_us))

    def _apply(self, event, t: float) -> None:
        if self.failures is not None and isinstance(event, CommandRequest):
            # the only command the endpoint forwards to us (420)
            self.failures.request(
                event, now_s=time.monotonic(), t_sim_s=t, forces_n=self._answered_thrusts_n()
            )
        elif isinstance(event, ParamEvent):
            self._apply_param(event)
        elif isinstance(event, MissionAcceptedEvent):
            m = event.mission
            self._say(
                f"mission accepted: {m.kind.name.lower()}, {len(m.items)} items, "
                f"{m.duration_s:.1f} s"
            )
        elif isinstance(event, MissionClearedEvent):
            self._say("mission cleared")
        elif self.config.autostart:
            self._say(f"ignored {type(event).__name__}: --autostart flies on its own")
        elif isinstance(event, ArmEvent):
            self.armed = event.armed
            if event.armed:
                # Restart the estimator and the law at the next sample (no stale state),
                # holding the end-effector where it is until told otherwise.
                self.loop.started = False
                self._last_ref = None
                self._set_plan(self.plan.hold, t, self._pose_now())
            self._say(f"{'armed' if event.armed else 'disarmed'} ({event.reason or 'command'})")
        elif isinstance(event, MissionStartEvent):
            self._set_plan(self.plan.start, event.mission, resume=event.resume, t_s=t)
            self._log_path(self.plan.trajectory, t0=t)
            self.gate_open = True
            what = "resumed" if event.resume else "started"
            self._say(
                f"mission {what} at sim t={t:.3f} s "
                f"(mission time {self.plan.mission_time_s(t):.3f} s)"
            )
        elif isinstance(event, HoldEvent):
            self._set_plan(self.plan.hold, t, self._pose_now())
            self.gate_open = self.gate_open or self.armed
            held = self.plan.mission_time_s(t)
            self._say(
                f"hold at sim t={t:.3f} s"
                + (f" (mission held at {held:.3f} s)" if math.isfinite(held) else "")
            )
        elif isinstance(event, TakeoffEvent | LandEvent):
            p, R = self._pose_now()
            if isinstance(event, TakeoffEvent):
                target = p + np.array([0.0, 0.0, event.altitude_W_m - self._xi_meas[2]])
            else:
                target = np.array([p[0], p[1], LAND_EE_HEIGHT_M])
            self._set_plan(self.plan.move, t, (p, R), target)
            self.gate_open = self.gate_open or self.armed
            self._say(f"{type(event).__name__[:-5].lower()}: end-effector to z={target[2]:.2f} m")

    def _set_plan(self, change, *args, **kwargs) -> None:
        change(*args, **kwargs)
        self.loop.trajectory = self.plan.trajectory

    def _pose_now(self) -> tuple[np.ndarray, np.ndarray]:
        """The end-effector pose to hold: the current reference, else the measured pose."""
        if self._last_ref is not None and self.loop.started:
            return np.array(self._last_ref.p_W_m), np.array(self._last_ref.R_WE)
        return self._model.end_effector_pose(self._xi_meas)

    def _publish_measured(self, xi: np.ndarray) -> None:
        """The state while the loop does not run: the measured pose, at rest."""
        if self.vehicle is None:
            return
        ok = bool(np.all(np.isfinite(xi)))
        p_e, R_e = self._model.end_effector_pose(xi) if ok else (_NAN3, np.full((3, 3), math.nan))
        self.vehicle.publish(
            VehicleState(
                valid=ok,
                p_WB_W_m=np.array(xi[0:3]),
                R_WB=rotation_from_ypr(xi[3:6]) if ok else np.full((3, 3), math.nan),
                v_WB_W_m_s=np.zeros(3),
                omega_B_rad_s=np.zeros(3),
                p_WE_W_m=p_e,
                R_WE=R_e,
                mission_time_s=self.plan.mission_time_s(max(self._last_t_us, 0) * 1e-6),
            )
        )

    def _publish_estimate(
        self,
        t: float,
        xi: np.ndarray,
        xi_dot: np.ndarray,
        pose_e: tuple[np.ndarray, np.ndarray],
        e_p: np.ndarray,
        e_o: float,
    ) -> None:
        """The state of a control step: the estimate ``xi``, ``xi_dot`` (12,), the
        end-effector pose (p, R) and its errors (eq. 18; ``e_o`` the vector part's norm)."""
        p_e, R_e = pose_e
        if self.vehicle is None:
            return
        ypr = xi[3:6]
        self.vehicle.publish(
            VehicleState(
                valid=bool(
                    np.all(np.isfinite(xi)) and self.loop.invalid_samples < MAX_PREDICTED_STEPS
                ),
                p_WB_W_m=xi[0:3],
                R_WB=rotation_from_ypr(ypr),
                v_WB_W_m_s=xi_dot[0:3],
                omega_B_rad_s=body_rate_from_euler_rates(ypr, xi_dot[3:6]),
                p_WE_W_m=p_e,
                R_WE=R_e,
                ee_position_error_W_m=e_p,
                ee_orientation_error_rad=2.0 * math.asin(min(1.0, e_o)),
                mission_time_s=self.plan.mission_time_s(t),
            )
        )
