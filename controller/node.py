"""The controller process (``amsitl controller``): our autopilot on PX4's simulator link.

It takes PX4's place as the TCP *client* of the plant (127.0.0.1:4560+N),
retrying ``connect()`` as PX4 does, with TCP_NODELAY, and joins the arm link on
Zenoh (``am/<N>/arm/*``, connecting to the plant's ``tcp/127.0.0.1:7447+N``).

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

The vehicle (on by default, `bridge.vehicle`): a PX4-like MAVLink endpoint on
UDP (GCS ``udpout:127.0.0.1:14550``, API ``udpout:127.0.0.1:14540+N``) in its
own thread. Each control step publishes the state from the estimate; its events
are applied before the frame's control step (`mission.flight.FlightPlan`):

* arm / disarm: motors and arm torques are zero while disarmed and the loop
  does not run; arming again restarts the estimator and the law at the next
  sample, holding the end-effector where it is;
* mission start: the decoded mission's trajectory, its clock starting at that
  step (a resume continues it); hold: the current reference pose, the mission
  clock stopped; takeoff / land: a straight end-effector move up / down to
  0.1 m above the ground, then hold (the airframe has no landing gear, so it
  never reports ON_GROUND: disarm with force after a land);
* parameters: applied to the running law at once (`refresh_law`);
* at the end of a mission, one STATUSTEXT with its tracking figures
  (`mission.flight.figures_text`);
* failure injection (MAV_CMD_INJECT_FAILURE, 420, e.g. MAVSDK's
  ``failure.inject``): forwarded to the plant on the TCP link before this
  frame's answer, the plant's COMMAND_ACK relayed to the requester, FAILED
  after 1 s without one; DENIED with ``failure_injection`` off
  (`controller.vehicle_glue`). A motor OFF or STUCK the plant accepted is taken
  out of the allocation while ``CA_FAILURE_MODE`` is 1 (`controller.allocation`),
  a stuck one at the thrust of the controls sent last.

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
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bridge.arm_messages import SEQ_MODULO, JointState, TorqueCmd
from bridge.geometry import (
    body_rate_from_euler_rates,
    orientation_error,
    rotation_from_ypr,
    ypr_from_rotation,
)
from bridge.hil import HilDecoder, HilEncoder, Rejection, decode_odometry
from bridge.hil import encode_hil_actuator_controls as _encode_actuators
from controller.config import DEFAULT_PATH, ControllerConfig
from controller.loop import MAX_PREDICTED_STEPS, ControlLoop, LoopOutput, sim_time_s
from controller.model import RobotModel
from mission.flight import LAND_EE_HEIGHT_M, FlightPlan, figures_text

BASE_PORT = 4560
EXIT_OK = 0
EXIT_CONFIG = 2
EXIT_NO_PLANT = 4  # no plant within the connect timeout
EXIT_PLANT_GONE = 5  # the plant closed the link (or went silent) before the run ended
#: PX4's autopilot identity on the simulator link (system 1, component 1).
AUTOPILOT_COMPONENT_ID = 1
_WAIT_SLICE_S = 0.05
_CONNECT_RETRY_S = 0.01
LAWS = ("adaptive", "model_based", "pid")
_NAN3 = np.full(3, math.nan)
_NAN3.flags.writeable = False


class ControllerConfigError(ValueError):
    """An impossible controller-process setting."""


@dataclass(frozen=True)
class ControllerNodeConfig:
    """Settings of the controller process.

    Attributes
    ----------
    instance : vehicle instance N (TCP 4560+N, Zenoh 7447+N, keys am/<N>/...).
    host : the plant's address.
    port : the plant's TCP port; None = 4560 + instance.
    zenoh_connect : the plant's Zenoh endpoint; None = ``tcp/<host>:7447+N``.
    law : adaptive | model_based | pid.
    gains_path : the gains TOML (`controller.config`).
    autostart : arm at start (until the mission link exists).
    duration_s : stop cleanly at the first frame at or after this sim time; None = never.
    connect_timeout_s : wall time to reach the plant (TCP and Zenoh) [s].
    frame_timeout_s : wall time without any byte from the plant, once its first
        frame came, before giving up [s]; the plant's lockstep timeout (a
        strict-lockstep plant answered within it has no reason to be silent), so
        a stalled plant is reported within the same bound as a stalled
        controller. Until the first frame, ``connect_timeout_s`` applies.
    joint_state_timeout_s : wall time to wait for a frame's joint state [s].
    float32_motor_commands : model the float32 wire in the loop (always true on a real link).
    log_path : write the per-step log and counters (.npz) here, at exit and every
        ``checkpoint_s`` of wall time while flying (atomically: a reader, or a run whose
        controller was SIGKILLed, finds the last complete checkpoint); None = no log.
    checkpoint_s : wall time between checkpoints of the log [s]; 0 = only at exit.
    vehicle : run the MAVLink vehicle endpoint (`bridge.vehicle`).
    gcs_link, api_link : its links (``udpout:HOST:PORT`` / ``udpin:HOST:PORT``);
        None = PX4 SITL's ``udpout:127.0.0.1:14550`` and ``udpout:127.0.0.1:14540+N``.
    extra_links : more links of the same kinds (another ground station, a script).
    start_gate : hold frame 0 until armed and told to fly (see the module notes);
        ignored with ``autostart``.
    linger_s : after a run that flew a mission, keep the endpoint up this long [s]
        so that the last MISSION_CURRENT and STATUSTEXT reach the clients.
    rerun : Rerun sink spec (`bridge.rerun_sink`) for the controller's share of the
        run; None = off.
    recording_id : Rerun recording id shared with the other processes of the run.
    zenoh_config, zenoh_credentials : Zenoh JSON5 configuration and credentials files
        (`bridge.zenoh_link.ArmLink.open`); None = the built-in peer configuration.
    signing_key_file : the vehicle's MAVLink 2 signing key (`bridge.signing`); None = none.
    signing : signing mode per vehicle link (`vehicle_links` order: GCS, API, extra),
        ``off`` / ``optional`` / ``required``; empty = all off.
    failure_injection : ``SYS_FAILURE_EN``'s start value: forward MAV_CMD_INJECT_FAILURE
        to the plant (False, PX4's default ``SYS_FAILURE_EN = 0``: answer DENIED).
    """

    instance: int = 0
    host: str = "127.0.0.1"
    port: int | None = None
    zenoh_connect: str | None = None
    law: str = "adaptive"
    gains_path: str = str(DEFAULT_PATH)
    autostart: bool = False
    duration_s: float | None = None
    connect_timeout_s: float = 30.0
    frame_timeout_s: float = 1.0
    joint_state_timeout_s: float = 1.0
    float32_motor_commands: bool = True
    log_path: str | None = None
    checkpoint_s: float = 1.0
    vehicle: bool = True
    gcs_link: str | None = None
    api_link: str | None = None
    extra_links: tuple[str, ...] = ()
    start_gate: bool = True
    linger_s: float = 1.0
    rerun: str | None = None
    recording_id: str | None = None
    zenoh_config: str | None = None
    zenoh_credentials: str | None = None
    signing_key_file: str | None = None
    signing: tuple[str, ...] = ()
    failure_injection: bool = False

    def __post_init__(self) -> None:
        if self.instance < 0:
            raise ControllerConfigError(f"instance must be >= 0, got {self.instance}")
        if self.law not in LAWS:
            raise ControllerConfigError(f"law must be one of {LAWS}, got {self.law!r}")
        for name in ("connect_timeout_s", "frame_timeout_s", "joint_state_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ControllerConfigError(f"{name} must be finite and > 0, got {value}")
        if self.duration_s is not None and not self.duration_s >= 0.0:
            raise ControllerConfigError(f"duration_s must be >= 0, got {self.duration_s}")
        if not (math.isfinite(self.checkpoint_s) and self.checkpoint_s >= 0.0):
            raise ControllerConfigError(
                f"checkpoint_s must be finite and >= 0, got {self.checkpoint_s}"
            )
        if not (math.isfinite(self.linger_s) and self.linger_s >= 0.0):
            raise ControllerConfigError(f"linger_s must be finite and >= 0, got {self.linger_s}")
        for link in self.vehicle_links:
            kind, _, port = link.rpartition(":")
            if kind.split(":")[0] not in ("udpout", "udpin") or not port.isdigit():
                raise ControllerConfigError(
                    f"vehicle link {link!r} is not udpout:HOST:PORT or udpin:HOST:PORT"
                )
        if self.vehicle:
            from bridge.signing import SigningKeyError, load_key
            from bridge.vehicle import VehicleConfigError

            try:
                self.endpoint_config()
                if self.signing_key_file is not None:
                    load_key(self.signing_key_file)  # readable and well formed, or say so now
            except (VehicleConfigError, SigningKeyError) as exc:
                raise ControllerConfigError(f"vehicle: {exc}") from None
        if self.rerun is not None:
            from bridge.rerun_sink import RerunSinkError, parse_sink

            try:
                parse_sink(self.rerun)
            except RerunSinkError as exc:
                raise ControllerConfigError(f"--rerun: {exc}") from None

    @property
    def gated(self) -> bool:
        """Frame 0 waits at the start gate."""
        return self.start_gate and not self.autostart

    @property
    def vehicle_links(self) -> tuple[str, ...]:
        """The endpoint's links: GCS, API, then the extra ones."""
        from bridge.vehicle import API_PORT, GCS_PORT

        gcs = self.gcs_link or f"udpout:127.0.0.1:{GCS_PORT}"
        api = self.api_link or f"udpout:127.0.0.1:{API_PORT + self.instance}"
        return (gcs, api, *self.extra_links)

    def endpoint_config(self):
        """The vehicle endpoint's `bridge.vehicle.VehicleEndpointConfig`."""
        from bridge.vehicle import VehicleEndpointConfig

        return VehicleEndpointConfig(
            links=self.vehicle_links, signing_key_file=self.signing_key_file, signing=self.signing
        )

    @property
    def tcp_port(self) -> int:
        """The plant's TCP port."""
        return BASE_PORT + self.instance if self.port is None else self.port

    @property
    def zenoh_endpoint(self) -> str:
        """The plant's Zenoh endpoint."""
        from bridge.zenoh_link import default_endpoint

        if self.zenoh_connect is not None:
            return self.zenoh_connect
        return default_endpoint(self.instance, host=self.host)


# ---------------------------------------------------------------- decoding (pure)


def xi_from_pose_message(msg: mavlink.MAVLink_odometry_message, q_rad: np.ndarray) -> np.ndarray:
    """The measured configuration xi (12,) of an ODOMETRY pose and the joint positions (6,).

    NaN where the codec rejects the message (``q_rad`` NaN when missing): the
    loop skips such a sample. The in-process run calls this too (wire model).
    """
    decoded = decode_odometry(msg)
    xi = np.full(12, math.nan)
    if not isinstance(decoded, Rejection):
        pose = decoded[1]
        xi[0:3] = pose.p_WB_W_m
        xi[3:6] = ypr_from_rotation(pose.R_WB)
    xi[6:12] = q_rad
    return xi


@dataclass
class ControllerRecord:
    """The controller's side of each control step (see `deploy.scenario.RunLog.record`)."""

    t_us: list[int] = field(default_factory=list)
    ref_p_W_m: list[np.ndarray] = field(default_factory=list)
    ref_R_WE: list[np.ndarray] = field(default_factory=list)
    xi_r: list[np.ndarray] = field(default_factory=list)
    delta_hat_norm: list[float] = field(default_factory=list)
    status: list[int] = field(default_factory=list)
    saturated: list[bool] = field(default_factory=list)

    def add(self, t_us: int, out: LoopOutput) -> None:
        """Append one step."""
        self.t_us.append(t_us)
        self.ref_p_W_m.append(out.ref.p_W_m)
        self.ref_R_WE.append(out.ref.R_WE)
        self.xi_r.append(out.xi_r)
        self.delta_hat_norm.append(out.delta_hat_norm)
        self.status.append(int(out.status))
        self.saturated.append(out.saturated)

    def save(self, path: str, counters: dict) -> None:
        """Write the record and the counters (JSON) to ``path`` (.npz), atomically."""
        import json
        import os

        n = len(self.t_us)
        tmp = f"{path}.tmp.npz"
        np.savez(
            tmp,
            t_us=np.asarray(self.t_us, dtype=np.int64),
            ref_p_W_m=np.asarray(self.ref_p_W_m, dtype=float).reshape(n, 3),
            ref_R_WE=np.asarray(self.ref_R_WE, dtype=float).reshape(n, 3, 3),
            xi_r=np.asarray(self.xi_r, dtype=float).reshape(n, 12),
            delta_hat_norm=np.asarray(self.delta_hat_norm, dtype=float),
            status=np.asarray(self.status, dtype=np.int64),
            saturated=np.asarray(self.saturated, dtype=bool),
            counters=np.array(json.dumps(counters)),
        )
        os.replace(tmp, path)


@dataclass
class ControllerCounters:
    """Counters of the controller process (monotonic)."""

    frames: int = 0  # ODOMETRY frames taken
    control_steps: int = 0
    answers: int = 0
    invalid_pose: int = 0  # rejected or non-finite ODOMETRY
    missing_joint_state: int = 0
    stale_frames: int = 0  # time_usec not after the previous frame's
    guard_steps: int = 0  # law status other than OK
    reanchors: int = 0  # estimate restarted from the pose after an outage


# ---------------------------------------------------------------- live parameters


def refresh_law(law, config: ControllerConfig) -> None:
    """Make the running ``law`` use the gains of ``config``, keeping its state.

    What takes effect at the next step: the model-based gains K_P, K_V (eq. 23-25,
    31-32), the CLIK gains of the running law (eq. 19), the adaptive beta, rho and Q
    (eq. 47, 56: the estimate chi_hat is kept, projected into the new ball if rho
    shrank) and every PID gain (eq. 37-40: the integrators keep their values, so a
    new K_I scales the integral at once). Parameters of the other law are stored in
    the configuration and used only if that law is the one running.
    """
    from controller.adaptive import AdaptiveConfigError, AdaptiveTerm, lyapunov_q
    from controller.laws import ModelBasedLaw, PidLaw

    law.config = config
    if isinstance(law, ModelBasedLaw):
        g = config.model_based
        law.K_P = np.concatenate((g.K_pP, g.K_phiP, g.K_qP))
        law.K_V = np.concatenate((g.K_pV, g.K_phiV, g.K_qV))
        law.clik.gains = g.clik
        a, old = config.adaptive, law.adaptive
        try:
            q = lyapunov_q(q22=a.Q_velocity, q12=a.Q_cross, K_P=law.K_P, K_V=law.K_V)
        except AdaptiveConfigError:  # e.g. a K_V lowered below Q_cross / Q_velocity: keep Q
            q = np.array(old.q)
        if (
            (a.beta, a.rho) != (old.beta, old.rho)
            or not np.array_equal(old.q, q)
            or not np.array_equal(old.prediction_gain, a.prediction_gain)
        ):
            new = AdaptiveTerm(
                regressor=old.regressor,
                beta=a.beta,
                q=q,
                rho=a.rho,
                enabled=old.enabled,
                prediction_gain=a.prediction_gain,
            )
            chi = np.array(old.chi_hat)
            norm = float(np.linalg.norm(chi))
            new.reset(chi if norm <= a.rho else chi * (a.rho / norm))
            law.adaptive = new
    elif isinstance(law, PidLaw):
        law.gains = config.pid
        law.clik.gains = config.pid.clik


def _law_sections(law_name: str) -> tuple[str, ...]:
    """The `controller.config.ControllerConfig` sections the law ``law_name`` reads."""
    return ("pid",) if law_name == "pid" else ("model_based", "adaptive")


# ---------------------------------------------------------------- the shell


class ControllerNode:
    """The controller process: owns the socket, the Zenoh link, the vehicle and the signals.

    Parameters
    ----------
    config : the settings.
    desc : robot description (default: ``bridge/robot.toml``; the controller's model of it).
    trajectory : end-effector reference flown with ``autostart``; None = the paper's
        helix (`controller.loop`).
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
        self.gains = ControllerConfig.load(config.gains_path)
        self.loop = ControlLoop(
            config.law,
            robot=RobotModel(self.desc),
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
        self.failures = None  # controller.vehicle_glue.FailureForwarder with the vehicle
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
            from bridge.vehicle import make_vehicle_endpoint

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
        from controller.vehicle_glue import MAV_CMD_INJECT_FAILURE, FailureForwarder

        vehicle = self.vehicle
        if not hasattr(vehicle, "forward_commands"):  # an endpoint without the hook
            self._say("warning: the vehicle endpoint cannot forward commands: no failure injection")
            return
        self.failures = FailureForwarder(
            enabled=self.config.failure_injection,
            send=self._send,
            answer=vehicle.answer,
            notify=vehicle.notify,
            say=self._say,
            applied=self._on_failure_applied,
        )
        vehicle.forward_commands = vehicle.forward_commands | {MAV_CMD_INJECT_FAILURE}

    def _on_failure_applied(self, params: tuple[float, float, float], forces_n) -> None:
        from controller.vehicle_glue import motor_failures_after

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
                self.vehicle.notify(text, mavlink.MAV_SEVERITY_CRITICAL)
            return
        names = ", ".join(
            f"motor {i + 1}" + (f" (stuck at {f:.2f} N)" if f > 0.0 else "")
            for i, f in sorted(rotors.items())
        )
        text = f"allocation: rotors out: {names or 'none'}"
        self._say(text)
        if self.vehicle is not None:
            self.vehicle.notify(text, mavlink.MAV_SEVERITY_WARNING)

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

    def _connect(self) -> int:
        from bridge.zenoh_link import ArmLink, Role

        cfg = self.config
        deadline = time.monotonic() + cfg.connect_timeout_s
        # Zenoh first: the plant publishes frame 0's joint state as soon as the TCP link
        # is up and its publisher matches, and a put before our subscription is lost.
        self._link = ArmLink.open(
            instance=cfg.instance,
            role=Role.CONTROLLER,
            connect=[cfg.zenoh_endpoint],
            config_file=cfg.zenoh_config,
            credentials_file=cfg.zenoh_credentials,
        )
        while not self._stop:
            try:
                sock = socket.create_connection(
                    (cfg.host, cfg.tcp_port), timeout=max(0.01, deadline - time.monotonic())
                )
                break
            except OSError:
                if time.monotonic() >= deadline:
                    self._say(
                        f"error: no plant on {cfg.host}:{cfg.tcp_port} within "
                        f"{cfg.connect_timeout_s} s"
                    )
                    return EXIT_NO_PLANT
                time.sleep(_CONNECT_RETRY_S)  # PX4 retries every ~500 us; 10 ms is plenty
        else:
            return EXIT_OK
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(cfg.frame_timeout_s)  # bounds a blocked send
        self._sock = sock
        remaining = max(0.0, deadline - time.monotonic())
        if not self._link.wait_ready(remaining):
            self._say("error: the plant never answered the arm link's handshake (Zenoh)")
            return EXIT_NO_PLANT
        # PX4's greeting; the plant needs no reply and skips it.
        self._send(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
        if self.armed:
            state = "armed (autostart)"
        elif cfg.gated:
            state = "disarmed; holding the plant at its first frame until armed and started"
        else:
            state = "disarmed"
        self._say(
            f"connected to {cfg.host}:{cfg.tcp_port}, zenoh {cfg.zenoh_endpoint}; "
            f"law {cfg.law}, {state}"
        )
        return EXIT_OK

    # ------------------------------------------------------------- main loop
    def _serve(self) -> int:
        sock, cfg = self._sock, self.config
        last_rx = time.monotonic()
        silence_limit_s = cfg.connect_timeout_s  # the plant may still be opening its sinks
        while not self._stop:
            readable, _, _ = select.select([sock], [], [], _WAIT_SLICE_S)
            if self.failures is not None:
                self.failures.poll(time.monotonic())  # overdue ACKs: FAILED, even while stalled
            if self._held is not None:
                self._wait_at_gate()
                last_rx = time.monotonic()  # the plant waits for us, silently
            if not readable:
                if time.monotonic() - last_rx > silence_limit_s:
                    return self._plant_gone(f"no data from the plant for {silence_limit_s} s")
                continue
            try:
                data = sock.recv(65536)
            except OSError as exc:
                return self._plant_gone(f"connection error ({exc})")
            if not data:
                if self._done:
                    break
                return self._plant_gone("the plant closed the connection")
            last_rx = time.monotonic()
            silence_limit_s = cfg.frame_timeout_s
            for msg in self._decoder.feed(data):
                kind = msg.get_type()
                if kind == "ODOMETRY":
                    self._on_frame(msg)
                elif kind == "COMMAND_ACK" and self.failures is not None:
                    self.failures.on_ack(msg)
                if self._done:
                    self.request_stop("duration reached")
                    break
            if self._send_error:
                return self._plant_gone(self._send_error)
        self._say(f"stopping: {self.stop_reason}")
        return EXIT_OK

    def _plant_gone(self, why: str) -> int:
        t = max(self._last_t_us, 0) * 1e-6
        self._say(f"error: {why} at sim t={t:.3f} s; exiting")
        return EXIT_PLANT_GONE

    def _on_frame(self, msg: mavlink.MAVLink_odometry_message) -> None:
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

    def _answer(self, t_us: int) -> None:
        armed = self.armed and self.loop.started
        motors = self._motors if armed else np.zeros(8)
        self._answered_motors = motors  # what a STUCK injected before the next answer keeps
        tau = self._tau if armed else np.zeros(6)
        self._link.send(TorqueCmd(seq=self._seq, t_us=t_us, tau_arm_nm=tau))
        self._seq = (self._seq + 1) % SEQ_MODULO
        self._send(_encode_actuators(time_usec=t_us, motors=motors, armed=armed, lockstep=True))
        self.counters.answers += 1

    def _joint_state(self, t_us: int) -> JointState | None:
        """The joint state of frame ``t_us`` (waits up to the timeout); None if it never came."""
        js = self._pending.pop(t_us, None)
        if js is not None:
            return js
        deadline = time.monotonic() + self.config.joint_state_timeout_s
        while True:
            msg = self._link.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                return None
            if msg.t_us == t_us:
                return msg
            if msg.t_us > t_us:  # a later frame's: keep it for then
                self._pending[msg.t_us] = msg
                return None
            # older than this frame: a frame we already answered, drop it

    def _send(self, msg) -> None:
        try:
            self._sock.sendall(self._encoder.pack(msg))
        except OSError as exc:  # reset or a send blocked past the frame timeout
            self._send_error = self._send_error or f"send failed ({exc})"

    # ------------------------------------------------------------- the vehicle
    def _service_vehicle(self, t_us: int) -> None:
        """Apply the endpoint's events (before this frame's control step)."""
        if self.vehicle is None:
            return
        for event in self.vehicle.poll_events():
            self._apply(event, sim_time_s(t_us))

    def _apply(self, event, t: float) -> None:
        from bridge.vehicle import CommandRequest
        from bridge.vehicle_state import (
            ArmEvent,
            HoldEvent,
            LandEvent,
            MissionAcceptedEvent,
            MissionClearedEvent,
            MissionStartEvent,
            ParamEvent,
            TakeoffEvent,
        )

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

    def _apply_param(self, event) -> None:
        from bridge.params import apply_param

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
            refresh_law(self.loop.law, self.gains)
            self._say(
                f"parameter {event.name} = {event.value:g}: live in the {self.config.law} law"
            )
        else:
            self._say(
                f"parameter {event.name} = {event.value:g}: stored (not used by {self.config.law})"
            )

    def _report(self, t: float, out: LoopOutput) -> None:
        """Publish the estimate, advance the mission's figures, log to Rerun."""
        est = self.loop.estimator
        if hasattr(est, "xi"):  # the model observer keeps its estimate
            xi, xi_dot = np.array(est.xi), np.array(est.xi_dot)
        else:  # the paper's filter: the measurement itself, rates not exposed
            xi, xi_dot = np.array(self._xi_meas), np.zeros(12)
        p_e, R_e = self._model.end_effector_pose(xi)
        e_p = out.ref.p_W_m - p_e
        e_o = float(np.linalg.norm(orientation_error(R_e, out.ref.R_WE)))
        e_p_norm = float(np.linalg.norm(e_p))
        figures = self.plan.record(t, e_p_norm, e_o)
        if figures is not None:
            self.figures_sent = figures_text(figures)
            self._say(f"mission complete at sim t={t:.3f} s: {self.figures_sent}")
            if self.vehicle is not None:
                self.vehicle.notify(self.figures_sent, mavlink.MAV_SEVERITY_INFO)
        if self.vehicle is not None:
            from bridge.vehicle_state import VehicleState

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
        if self.recorder is not None:
            self.recorder.step(t, out, xi, e_p_norm, e_o)

    def _publish_measured(self, xi: np.ndarray) -> None:
        """The state while the loop does not run: the measured pose, at rest."""
        if self.vehicle is None:
            return
        from bridge.vehicle_state import VehicleState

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
