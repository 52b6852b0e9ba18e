"""The controller process (``amsitl controller``): our autopilot on PX4's simulator link.

It takes PX4's place as the TCP *client* of the plant (127.0.0.1:4560+N),
retrying ``connect()`` as PX4 does, with TCP_NODELAY, and joins the arm link on
Zenoh (``am/<N>/arm/*``, connecting to the plant's ``tcp/127.0.0.1:7447+N``;
`controller.plant_link`). Its settings: `controller.node_config`.

Per frame of the plant (time t = the frame's ``time_usec``):

* the pose comes from ODOMETRY (the "motion capture" feed, decoded through
  `bridge.hil` / `bridge.frames`), the joint positions from the Zenoh
  ``joint_state`` stamped with the same t; HIL_SENSOR and HIL_STATE_QUATERNION
  are read and ignored (ground truth is for the plant's own record);
* at the control rate on simulated time (every frame when the frame period is
  the 5 ms control period) the `controller.loop.ControlLoop` runs; between
  control instants its last commands are held;
* every frame is answered: HIL_ACTUATOR_CONTROLS (motor commands u in [0, 1]
  as float32, armed bit 128 in ``mode``, lockstep bit in ``flags``) and a
  ``torque_cmd`` stamped with t, whose sequence number continues the plant's
  joint-state numbering (so a restarted controller is in sequence for the plant).

A pose the codec rejects, a non-finite one, or a joint state that does not
arrive within ``joint_state_timeout_s`` is counted and its sample skipped
(NaN: the estimator predicts only); the frame is still answered. A frame whose
time does not advance is counted and ignored. The connection closing before
``duration_s`` is reached is an error (exit code 5, with the sim time).

The vehicle (on by default): a PX4-like MAVLink endpoint (`bridge.vehicle`) on UDP
in its own thread, whose events are applied before the frame's control step
(`controller.autopilot.pilot`); parameters of the running law are applied at once
(the law's `set_gains`).

The start gate (strict lockstep, on unless ``--autostart`` or ``--no-start-gate``):
frame 0 is held unanswered, so the plant's world stays at its initial hover at
t = 0, until the vehicle is armed and told to fly (mission, hold or takeoff).
The case study's clocks (the helix and eq. 73's t) thus start with the mission
and the run is the in-process run (`deploy.scenario.run_in_process`) of the
uploaded trajectory. The plant's lockstep ``--timeout`` must cover the wait.

``--autostart`` arms at start and flies the paper's helix from t = 0 on its own
(the endpoint then serves telemetry and parameters; its arming and mode
commands are not followed).
"""

from __future__ import annotations

import math
import signal
import socket
import sys
import time
from typing import TYPE_CHECKING, TextIO

import numpy as np

from bridge.arm_messages import SEQ_MODULO, JointState, TorqueCmd
from bridge.geometry import orientation_error
from bridge.hil import encode_hil_actuator_controls as _encode_actuators
from bridge.mavlink_enums import Severity
from bridge.mavlink_stream import HilDecoder, HilEncoder
from bridge.pose_feed import xi_from_pose_message
from controller.autopilot.navigator import FlightPlan
from controller.autopilot.pilot import VehicleSide
from controller.gains_file import load_gains
from controller.loop import ControlLoop, LoopOutput, sim_time_s
from controller.model import RobotModel
from controller.plant_link import EXIT_OK, PlantLink
from controller.record import ControllerCounters, ControllerRecord
from mission.figures import figures_text
from mission.trajectory import HelixTrajectory

if TYPE_CHECKING:
    from controller.node_config import ControllerNodeConfig

EXIT_CONFIG = 2
#: PX4's autopilot identity on the simulator link (system 1, component 1).
AUTOPILOT_COMPONENT_ID = 1


# ---------------------------------------------------------------- live parameters


def _law_sections(law_name: str) -> tuple[str, ...]:
    """The `controller.config.ControllerConfig` sections the law ``law_name`` reads."""
    return ("pid",) if law_name == "pid" else ("model_based", "adaptive")


# ---------------------------------------------------------------- the shell


class ControllerNode(VehicleSide, PlantLink):
    """The controller process: owns the socket, the Zenoh link, the vehicle and the signals.

    Parameters
    ----------
    config : the settings.
    desc : robot description (default: ``bridge/robot.toml``; the controller's model of it).
    trajectory : end-effector reference flown with ``autostart``; None = the paper's
        helix from the initial hover's end-effector pose.
    log : where messages go (stderr).
    """

    def __init__(
        self,
        config: ControllerNodeConfig,
        *,
        desc=None,
        trajectory=None,
        log: TextIO | None = None,
    ) -> None:
        from bridge.robot_description import RobotDescription

        self.config = config
        self.log = log or sys.stderr
        self.desc = desc or RobotDescription.load()
        self.gains = load_gains(config.gains_path)
        robot = RobotModel(self.desc)
        if trajectory is None:
            p0, R0 = robot.end_effector_pose(self.desc.initial_xi())
            trajectory = HelixTrajectory(p0_W_m=p0, R0_WE=R0)
        self.loop = ControlLoop(
            config.law,
            robot=robot,
            config=self.gains,
            trajectory=trajectory,
            float32_motor_commands=config.float32_motor_commands,
        )
        # Telemetry's own model: the loop's Pinocchio data are never touched from here.
        self._model = RobotModel(self.desc)
        self.plan = FlightPlan(self.loop.trajectory)
        self.counters = ControllerCounters()
        self.record = ControllerRecord() if config.log_path else None
        self.armed = config.autostart
        self.gate_open = not config.gated
        self.vehicle = None  # bridge.vehicle.VehicleEndpoint once running
        self.failures = None  # controller.autopilot.failures.FailureForwarder with the vehicle
        self._vehicle_counters: dict[str, int] = {}  # the endpoint's, as last read
        self._held_thrusts_n: dict[int, float] = {}  # failed rotor -> the thrust [N] it is held at
        self._answered_motors = np.zeros(8)  # the motor commands of the last answer
        self.recorder = None  # controller.viewer_log.ControllerViewerLog with --rerun
        self.figures_sent = ""
        self.stop_reason = ""
        self._stop = False
        self._sock: socket.socket | None = None
        self._link = None
        self._closed_link = None  # the link once closed: its final counters
        self._decoder = HilDecoder()
        self._encoder = HilEncoder(component_id=AUTOPILOT_COMPONENT_ID)
        self._pending: dict[int, JointState] = {}
        self._held: tuple[int, np.ndarray, JointState | None] | None = None
        self._xi_meas = np.full(12, math.nan)
        self._last_ref = None
        self._last_t_us = -1
        self._next_control_us = 0
        self._seq: int | None = None
        self._motors = np.zeros(8)
        self._tau = np.zeros(6)
        self._duration_us = None if config.duration_s is None else round(config.duration_s * 1e6)
        self._done = False
        self._cpu0 = math.nan  # process CPU time [s] at the first frame
        self._send_error = ""
        self._next_checkpoint_s = -math.inf  # the first step writes one: the file exists early

    # -------------------------------------------------------------- lifecycle
    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask the loop to end at the next wait slice (signal-safe)."""
        self._stop = True
        self.stop_reason = self.stop_reason or reason

    def run(self, *, install_signals: bool = True) -> int:
        """Connect, fly until the duration, a signal or the plant's end; the exit code."""
        if install_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda s, _f: self.request_stop(signal.Signals(s).name))
        try:
            self._open_side_channels()
            code = self._connect()
            if code == EXIT_OK:
                code = self._serve()
            return code
        finally:
            self._close()
            self._say("final " + self.counters_line())
            if self.record is not None:
                self._save_log()

    def _save_log(self) -> None:
        """Write the per-step log and the counters so far (atomic replace)."""
        cpu = time.process_time() - self._cpu0 if math.isfinite(self._cpu0) else 0.0
        counters = {**self.all_counters(), "cpu_loop_s": cpu}
        self.record.save(self.config.log_path, counters)

    def _open_side_channels(self) -> None:
        """The vehicle endpoint (heartbeats from now on) and the Rerun recorder."""
        cfg = self.config
        if cfg.rerun:
            from controller.viewer_log import ControllerViewerLog

            self.recorder = ControllerViewerLog(
                cfg.rerun, recording_id=cfg.recording_id, counters=self.counters,
                link=lambda: self._link,
            )  # fmt: skip
            if cfg.autostart:
                self._log_path(self.loop.trajectory)
        if cfg.vehicle:
            self._open_vehicle()

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._link is not None:
            self._link.close()
            self._closed_link = self._link
            self._link = None
        if self.vehicle is not None:
            if self._done and self.plan.mission is not None:
                time.sleep(self.config.linger_s)  # the clients hear the end of the mission
            self.vehicle.stop()
            self._vehicle_counters = self.vehicle.link_counters()  # for the final counters
            self.vehicle = None
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None

    # ------------------------------------------------------------- main loop
    def _on_frame(self, msg) -> None:  # an ODOMETRY message (`bridge.hil`)
        t_us = int(msg.time_usec)
        c = self.counters
        if t_us <= self._last_t_us:
            c.stale_frames += 1
            return
        self._last_t_us = t_us
        if self._duration_us is not None and t_us >= self._duration_us:
            self._done = True
            return
        if c.frames == 0:
            self._cpu0 = time.process_time()
        c.frames += 1
        joint_state = self._joint_state(t_us)
        if self._seq is None:
            self._seq = joint_state.seq if joint_state is not None else 0
        q = np.full(6, math.nan) if joint_state is None else joint_state.q_rad
        xi_meas = xi_from_pose_message(msg, q)
        self._xi_meas = xi_meas
        self._service_vehicle(t_us)
        if not self.gate_open:
            self._held = (t_us, xi_meas, joint_state)
            self._publish_measured(xi_meas)
            return
        self._fly(t_us, xi_meas, joint_state)

    def _wait_at_gate(self) -> None:
        """One wait slice at the start gate: follow the vehicle, fly once it says so."""
        assert self._held is not None
        t_us, xi_meas, joint_state = self._held
        self._service_vehicle(t_us)
        if self.gate_open:
            self._held = None
            self._say(f"start gate open at sim t={t_us * 1e-6:.3f} s")
            self._fly(t_us, xi_meas, joint_state)
        else:
            self._publish_measured(xi_meas)  # keeps the state fresh for arming

    def _fly(self, t_us: int, xi_meas: np.ndarray, joint_state: JointState | None) -> None:
        out = None
        if self.armed and t_us >= self._next_control_us:
            out = self._control(t_us, xi_meas, joint_state)
        elif not self.armed:
            self._publish_measured(xi_meas)
        self._answer(t_us)
        if out is not None:  # after the answer: the plant steps while this is logged
            self._log_step(t_us, out)
        elif self.recorder is not None:
            self.recorder.tick(sim_time_s(t_us))

    def _control(
        self, t_us: int, xi_meas: np.ndarray, joint_state: JointState | None
    ) -> LoopOutput | None:
        """One control step on this frame: the commands `_answer` sends (None: none new)."""
        c = self.counters
        if joint_state is None:
            c.missing_joint_state += 1
        if not np.all(np.isfinite(xi_meas[0:6])):
            c.invalid_pose += 1
        # Control instants on simulated time; not re-anchored, so the rate holds on average.
        self._next_control_us = max(self._next_control_us + self.loop.period_us, t_us + 1)
        t = sim_time_s(t_us)
        invalid, reanchors = self.loop.invalid_samples, self.loop.reanchors
        out = self.loop.step(t, xi_meas)
        c.control_steps += 1
        if self.loop.reanchors > reanchors:  # the pose feed is back (`controller.loop`)
            c.reanchors += 1
            self._say(f"pose feed back after {invalid} invalid samples: estimate re-anchored")
        if out is None:
            return None
        c.guard_steps += int(out.status != 0)
        self._motors, self._tau = out.motor_commands, out.joint_torques_nm
        return out

    def _log_step(self, t_us: int, out: LoopOutput) -> None:
        """The step's record, telemetry, mission figures and Rerun log."""
        if self.record is not None:
            self.record.add(t_us, out)
            now = time.monotonic()
            if self.config.checkpoint_s > 0.0 and now >= self._next_checkpoint_s:
                # Flushed as the run goes: a killed process loses at most checkpoint_s.
                # Rewriting the whole log is O(n), ~1 ms per 1000 steps: negligible at 1 s.
                self._next_checkpoint_s = now + self.config.checkpoint_s
                self._save_log()
        self._last_ref = out.ref
        self._report(sim_time_s(t_us), out)

    def _answer(self, t_us: int) -> None:
        armed = self.armed and self.loop.started
        motors = self._motors if armed else np.zeros(8)
        self._answered_motors = motors  # what a STUCK injected before the next answer keeps
        tau = self._tau if armed else np.zeros(6)
        self._link.send(TorqueCmd(seq=self._seq, t_us=t_us, tau_arm_nm=tau))
        self._seq = (self._seq + 1) % SEQ_MODULO
        self._send(_encode_actuators(time_usec=t_us, motors=motors, armed=armed, lockstep=True))
        self.counters.answers += 1

    # ------------------------------------------------------------- the vehicle
    def _apply_param(self, event) -> None:
        from controller.autopilot.parameters import apply_param

        if event.name == "CA_FAILURE_MODE":
            self._update_allocation()
            return
        if event.name == "SYS_FAILURE_EN":
            if self.failures is not None:
                self.failures.enabled = event.value == 1.0
            self._say(f"failure injection {'on' if event.value == 1.0 else 'off'} (SYS_FAILURE_EN)")
            return
        if event.path is None:
            return  # the endpoint's own (MIS_*, COM_*)
        self.gains = apply_param(self.gains, event.path, event.value)
        if event.path[0] in _law_sections(self.config.law):
            self.loop.law.set_gains(self.gains)
            self._say(
                f"parameter {event.name} = {event.value:g}: live in the {self.config.law} law"
            )
        else:
            self._say(
                f"parameter {event.name} = {event.value:g}: stored (not used by {self.config.law})"
            )

    def _report(self, t: float, out: LoopOutput) -> None:
        """Publish the estimate, advance the mission's figures, log to Rerun."""
        xi, xi_dot = (np.array(a) for a in self.loop.estimator.reported_state())
        p_e, R_e = self._model.end_effector_pose(xi)
        e_p = out.ref.p_W_m - p_e
        e_o = float(np.linalg.norm(orientation_error(R_e, out.ref.R_WE)))
        e_p_norm = float(np.linalg.norm(e_p))
        figures = self.plan.record(t, e_p_norm, e_o)
        if figures is not None:
            self.figures_sent = figures_text(figures)
            self._say(f"mission complete at sim t={t:.3f} s: {self.figures_sent}")
            if self.vehicle is not None:
                self.vehicle.notify(self.figures_sent, Severity.INFO)
        self._publish_estimate(t, xi, xi_dot, (p_e, R_e), e_p, e_o)
        if self.recorder is not None:
            self.recorder.step(t, out, xi, e_p_norm, e_o)

    def _log_path(self, trajectory, *, t0: float = 0.0) -> None:
        if self.recorder is not None:
            self.recorder.path(trajectory, t0=t0)

    # ---------------------------------------------------------------- report
    def all_counters(self) -> dict:
        """The process's counters: failure injection's, the vehicle endpoint's and the
        joint_state stream's included."""
        more = vars(self.failures.counters) if self.failures is not None else {}
        if self.vehicle is not None:
            self._vehicle_counters = self.vehicle.link_counters()
        return {
            **vars(self.counters),
            **more,
            **self._vehicle_counters,
            "arm_link": self._arm_link_stats().as_dict(),
        }

    def counters_line(self) -> str:
        """One line of the counters."""
        flat = {k: v for k, v in self.all_counters().items() if k != "arm_link"}
        return (
            "counters "
            + " ".join(f"{k}={v}" for k, v in flat.items())
            + (" " + self._arm_link_stats().summary())
        )

    def _arm_link_stats(self):
        """The joint_state stream's `bridge.zenoh_link.LinkStats`, closed or not."""
        from bridge.zenoh_link import link_stats

        return link_stats(self._link or self._closed_link)

    def _say(self, text: str) -> None:
        print(f"amsitl controller[{self.config.instance}]: {text}", file=self.log, flush=True)
        if self.recorder is not None:
            self.recorder.say(sim_time_s(max(self._last_t_us, 0)), text)


def run_controller(config: ControllerNodeConfig, *, trajectory=None) -> int:
    """Run the controller process to completion; the exit code."""
    return ControllerNode(config, trajectory=trajectory).run()
