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

Disarmed (no ``--autostart``; arming commands come with the mission issue) the
answers carry zero motors, the armed bit clear and zero torques, and the loop
does not run.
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
from bridge.hil import HilDecoder, HilEncoder, Rejection, decode_odometry
from bridge.hil import encode_hil_actuator_controls as _encode_actuators
from controller.config import DEFAULT_PATH, ControllerConfig
from controller.coordinates import ypr_from_rotation
from controller.loop import ControlLoop, LoopOutput, sim_time_s
from controller.model import RobotModel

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
    frame_timeout_s : wall time without any byte from the plant before giving up [s].
    joint_state_timeout_s : wall time to wait for a frame's joint state [s].
    float32_motor_commands : model the float32 wire in the loop (always true on a real link).
    log_path : write the per-step log and counters (.npz) here at exit; None = no log.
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
    frame_timeout_s: float = 10.0
    joint_state_timeout_s: float = 1.0
    float32_motor_commands: bool = True
    log_path: str | None = None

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


# ---------------------------------------------------------------- the shell


class ControllerNode:
    """The controller process: owns the socket, the Zenoh link and the signals.

    Parameters
    ----------
    config : the settings.
    desc : robot description (default: ``plant/robot.toml``; the controller's model of it).
    trajectory : end-effector reference; None = the paper's helix (`controller.loop`).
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
        from plant.description import RobotDescription

        self.config = config
        self.log = log or sys.stderr
        gains = ControllerConfig.load(config.gains_path)
        self.loop = ControlLoop(
            config.law,
            robot=RobotModel(desc or RobotDescription.load()),
            config=gains,
            trajectory=trajectory,
            float32_motor_commands=config.float32_motor_commands,
        )
        self.counters = ControllerCounters()
        self.record = ControllerRecord() if config.log_path else None
        self.armed = config.autostart
        self.stop_reason = ""
        self._stop = False
        self._sock: socket.socket | None = None
        self._link = None
        self._decoder = HilDecoder()
        self._encoder = HilEncoder(component_id=AUTOPILOT_COMPONENT_ID)
        self._pending: dict[int, JointState] = {}
        self._last_t_us = -1
        self._next_control_us = 0
        self._seq: int | None = None
        self._motors = np.zeros(8)
        self._tau = np.zeros(6)
        self._duration_us = None if config.duration_s is None else round(config.duration_s * 1e6)
        self._done = False
        self._cpu0 = math.nan  # process CPU time [s] at the first frame
        self._send_error = ""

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
            code = self._connect()
            if code == EXIT_OK:
                code = self._serve()
            return code
        finally:
            self._close()
            self._say("final " + self.counters_line())
            if self.record is not None:
                cpu = time.process_time() - self._cpu0 if math.isfinite(self._cpu0) else 0.0
                counters = {**vars(self.counters), "cpu_loop_s": cpu}
                self.record.save(self.config.log_path, counters)

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._link is not None:
            self._link.close()
            self._link = None

    def _connect(self) -> int:
        from bridge.zenoh_link import ArmLink, Role

        cfg = self.config
        deadline = time.monotonic() + cfg.connect_timeout_s
        # Zenoh first: the plant publishes frame 0's joint state as soon as the TCP link
        # is up and its publisher matches, and a put before our subscription is lost.
        self._link = ArmLink.open(
            instance=cfg.instance, role=Role.CONTROLLER, connect=[cfg.zenoh_endpoint]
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
            self._say("error: the plant's arm link (Zenoh torque_cmd subscriber) never appeared")
            return EXIT_NO_PLANT
        # PX4's greeting; the plant needs no reply and skips it.
        self._send(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
        self._say(
            f"connected to {cfg.host}:{cfg.tcp_port}, zenoh {cfg.zenoh_endpoint}; law {cfg.law}, "
            f"{'armed (autostart)' if self.armed else 'disarmed (no --autostart)'}"
        )
        return EXIT_OK

    # ------------------------------------------------------------- main loop
    def _serve(self) -> int:
        sock, cfg = self._sock, self.config
        last_rx = time.monotonic()
        while not self._stop:
            readable, _, _ = select.select([sock], [], [], _WAIT_SLICE_S)
            if not readable:
                if time.monotonic() - last_rx > cfg.frame_timeout_s:
                    return self._plant_gone(f"no data from the plant for {cfg.frame_timeout_s} s")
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
            for msg in self._decoder.feed(data):
                if msg.get_type() == "ODOMETRY":
                    self._on_frame(msg)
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
        if self.armed and t_us >= self._next_control_us:
            self._control(t_us, msg, joint_state)
        self._answer(t_us)

    def _control(self, t_us: int, msg, joint_state: JointState | None) -> None:
        c = self.counters
        if joint_state is None:
            c.missing_joint_state += 1
            q = np.full(6, math.nan)
        else:
            q = joint_state.q_rad
        xi_meas = xi_from_pose_message(msg, q)
        if not np.all(np.isfinite(xi_meas[0:6])):
            c.invalid_pose += 1
        # Control instants on simulated time; not re-anchored, so the rate holds on average.
        self._next_control_us = max(self._next_control_us + self.loop.period_us, t_us + 1)
        out = self.loop.step(sim_time_s(t_us), xi_meas)
        c.control_steps += 1
        if out is None:
            return
        c.guard_steps += int(out.status != 0)
        self._motors, self._tau = out.motor_commands, out.joint_torques_nm
        if self.record is not None:
            self.record.add(t_us, out)

    def _answer(self, t_us: int) -> None:
        armed = self.armed and self.loop.started
        motors = self._motors if armed else np.zeros(8)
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

    # ---------------------------------------------------------------- report
    def counters_line(self) -> str:
        """One line of the counters."""
        return "counters " + " ".join(f"{k}={v}" for k, v in vars(self.counters).items())

    def _say(self, text: str) -> None:
        print(f"amsitl controller[{self.config.instance}]: {text}", file=self.log, flush=True)


def run_controller(config: ControllerNodeConfig, *, trajectory=None) -> int:
    """Run the controller process to completion; the exit code."""
    return ControllerNode(config, trajectory=trajectory).run()
