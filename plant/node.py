"""The plant process (``amsitl plant``): MuJoCo behind PX4's simulator protocol and Zenoh.

The plant is hardware (ARCHITECTURE.md): it listens on TCP 127.0.0.1:4560+N
for one autopilot, speaks MAVLink 2 as system 1, component 200
(`bridge.hil`), and publishes the arm on Zenoh ``am/<N>/arm/*``
(`bridge.zenoh_link`, the plant listens on ``tcp/127.0.0.1:7447+N``).

Frame k (simulated time t_k = k * frame period, time_usec = t_k in us):

1. the frame is built from the state at t_k (`FrameBuilder`): HIL_SENSOR
   (id 0, all fields unless a sensor failed), HIL_STATE_QUATERNION (truth), ODOMETRY (the noisy pose
   of the paper's "motion capture" feed, one draw of
   `plant.physics.PoseFeedNoise` per frame from frame 0, the in-process run's
   draws; velocities NaN = not measured), HIL_GPS every 100 ms and HEARTBEAT
   every 1 s of simulated time; the joint state (noisy q of the same draw)
   goes out on Zenoh, before the MAVLink frame: it opens the frame for the
   arm's answer (`bridge.arm_gate`). HIL_SENSOR goes first in every mode (PX4 stamps
   ODOMETRY with the clock HIL_SENSOR advances). Sending the pose first in
   strict mode, to let our controller start while the rest is encoded, was
   measured and gained nothing on a loaded 2-core machine;
2. the lockstep machine (`bridge.lockstep.Lockstep`) says when frame k+1 may
   be simulated; meanwhile HIL_ACTUATOR_CONTROLS and torque commands are read;
3. the controls are applied with zero-order hold for the frame (rotors from the
   last valid actuator message, zero unless armed, zero while the peer is lost;
   arm torques from the last command, or the watchdog's failsafe when stale),
   through the failures in force (`plant.failures`), and the physics advances
   frame period / 1 ms steps;
4. the physics guards run: a MuJoCo divergence (NaN/Inf/huge state, after
   which MuJoCo silently resets the data) ends the process with
   `EXIT_DIVERGED`; a crash (floor impact too fast, tilt past the limit) is
   reported once and, with ``on_crash = "exit"``, ends it with `EXIT_CRASHED`.

Failure injection: MAV_CMD_INJECT_FAILURE (420) arrives as COMMAND_LONG on the
HIL link addressed to the plant (target system 1, component 200, or 0 for
either); every such command is answered with COMMAND_ACK (command 420, the
MAV_RESULT, target = the sender) on the same link, right away. Other
COMMAND_LONGs (PX4's SET_MESSAGE_INTERVAL) need no reply and get none. The
unit mapping and the effects are in `plant.failures`.

A reconnecting autopilot is sent the last frame again, and its joint state
(published before the new peer subscribed). With ``record_path`` the plant
writes the truth of each frame (`TruthRecord`, used by ``amsitl sitl``) at exit
and, atomically, every ``RECORD_CHECKPOINT_S`` of wall time while it runs, so a
SIGKILLed plant leaves the record of all but its last second.

The shell owns sockets, clocks, signals and the health line; the pure parts
(frame contents, the receive path `PeerInput`, lockstep, watchdog, actuator
maps, failures) are tested alone.

Exit codes: 0 done (duration, signal), 3 strict lockstep timeout, 4 no
autopilot / cannot listen, 6 physics diverged, 7 crashed (``on_crash = "exit"``);
``amsitl plant`` adds 2 for a bad setting.
"""

from __future__ import annotations

import enum
import math
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import TextIO

import mujoco
import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bridge.arm_messages import SEQ_MODULO, JointState, TorqueCmd
from bridge.geometry import rotation_from_ypr
from bridge.hil import (
    SIM_COMPONENT_ID,
    SIM_SYSTEM_ID,
    ActuatorCommand,
    HilDecoder,
    HilEncoder,
    PoseFeed,
    Rejection,
    VehicleTruth,
    encode_heartbeat,
    encode_hil_gps,
    encode_hil_sensor,
    encode_hil_state_quaternion,
    encode_odometry,
)
from bridge.lockstep import (
    Action,
    ArmWatchdog,
    Lockstep,
    LockstepConfig,
    Mode,
    OnTimeout,
    Reason,
    StaleAction,
)
from bridge.robot_description import RobotDescription
from plant.disturbances import DisturbanceConfig
from plant.failures import (
    MAV_CMD_INJECT_FAILURE,
    ODOMETRY_QUALITY_OK,
    CrashConfig,
    CrashDetector,
    FailureState,
    physics_fault,
)
from plant.hil_port import HELLO_TIMEOUT_S, HilPort
from plant.mjcf import DEFAULT_INTEGRATOR, IntegratorError, Payload, check_integrator
from plant.motor import HOLD_BANDWIDTH_RAD_S, HoldGains, RotorMotors, hold_torque_nm
from plant.physics import MeasurementNoise, Plant, PoseFeedNoise
from plant.sensors import (
    SensorConfig,
    sample_barometer,
    sample_gps,
    sample_imu,
    sample_magnetometer,
    vehicle_kinematics,
)

BASE_PORT = 4560  # PX4's simulator port; instance N listens on 4560 + N
EXIT_OK = 0
EXIT_STRICT_TIMEOUT = 3
EXIT_NO_PEER = 4  # no autopilot within the connect timeout, or the ports are unavailable
EXIT_DIVERGED = 6  # MuJoCo's state went NaN/Inf/huge (and MuJoCo reset it): results invalid
EXIT_CRASHED = 7  # the vehicle crashed and on_crash is "exit"
#: Longest single wait [s]: bounds the reaction to a signal or a new connection.
_WAIT_SLICE_S = 0.05
#: Refused connections said in the log one by one (the rest only counted): no log flood.
_REFUSALS_LOGGED = 5


class PlantConfigError(ValueError):
    """An impossible plant-process setting."""


class OnCrash(enum.StrEnum):
    """What a detected crash leads to."""

    CONTINUE = "continue"  # report it once (stderr, health), keep simulating
    EXIT = "exit"  # report it and stop with EXIT_CRASHED


@dataclass(frozen=True)
class PlantNodeConfig:
    """Settings of the plant process (units in the names; see the module notes).

    Attributes
    ----------
    instance : vehicle instance N (TCP 4560+N, Zenoh 7447+N, keys am/<N>/...).
    host : address the TCP server binds.
    port : TCP port; None = 4560 + instance.
    zenoh_listen : Zenoh endpoint the plant listens on; None = ``tcp/<host>:7447+N``.
    lockstep : lockstep settings (mode, frame period, speed factor, timeout).
    physics_step_us : physics step [us]; must divide the frame period.
    duration_s : simulated time after which the process stops; None = never.
    seed : seed of the pose-feed noise (sensor noise uses an independent stream).
    noise : pose-feed noise (paper Sec. 6); None = noise-free.
    sensors : IMU / mag / baro / GPS models.
    disturbances : eq. (73)-(74) settings.
    stale_after_us : arm command age [us, simulated] beyond which it is stale.
    stale_action : hold or limp.
    hold_bandwidth_rad_s : bandwidth of the hold failsafe.
    connect_timeout_s : wall time to wait for the first autopilot; None = forever.
    hello_timeout_s : wall time a connection has to deliver its first valid MAVLink
        frame before it is dropped (`plant.hil_port`); inf = no limit.
    ready_timeout_s : strict mode: wall time to wait for the controller to answer the
        arm link's handshake before frame 0 (a joint state put before it is lost).
    health_period_s : wall time between health lines.
    record_path : write the truth of every simulated frame and the health
        counters to this ``.npz`` every second and at exit (`TruthRecord`); None = no record.
    zenoh_config, zenoh_credentials : Zenoh config file (access control, TLS:
        deploy/zenoh/) and credentials file, passed to `bridge.zenoh_link.ArmLink.open`.
    rerun : Rerun sink spec (`bridge.rerun_sink.parse_sink`) for the plant's share of
        the run (true pose, rotor thrusts, joint torques, disturbance); None = off.
    recording_id : Rerun recording id shared with the other processes of the run.
    failure_injection : accept MAV_CMD_INJECT_FAILURE (False: every one DENIED).
    crash : what counts as a crash (`plant.failures.CrashConfig`).
    on_crash : continue (report only) or exit with `EXIT_CRASHED`.
    integrator : MuJoCo integrator (`plant.mjcf.INTEGRATORS`).
    payload : an unmodelled point mass on the last link (`plant.mjcf.Payload`); None: none.
    """

    instance: int = 0
    host: str = "127.0.0.1"
    port: int | None = None
    zenoh_listen: str | None = None
    lockstep: LockstepConfig = field(default_factory=LockstepConfig)
    physics_step_us: int = 1000
    duration_s: float | None = None
    seed: int = 0
    noise: MeasurementNoise | None = field(default_factory=MeasurementNoise)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    disturbances: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    stale_after_us: int = 20_000
    stale_action: StaleAction = StaleAction.HOLD
    hold_bandwidth_rad_s: float = HOLD_BANDWIDTH_RAD_S
    connect_timeout_s: float | None = 30.0
    hello_timeout_s: float = HELLO_TIMEOUT_S
    ready_timeout_s: float = 10.0
    health_period_s: float = 2.0
    record_path: str | None = None
    zenoh_config: str | None = None
    zenoh_credentials: str | None = None
    rerun: str | None = None
    recording_id: str | None = None
    failure_injection: bool = True
    crash: CrashConfig = field(default_factory=CrashConfig)
    on_crash: OnCrash = OnCrash.CONTINUE
    integrator: str = DEFAULT_INTEGRATOR
    payload: Payload | None = None

    def __post_init__(self) -> None:
        try:
            check_integrator(self.integrator)
        except IntegratorError as exc:
            raise PlantConfigError(str(exc)) from None
        object.__setattr__(self, "stale_action", StaleAction(self.stale_action))
        object.__setattr__(self, "on_crash", OnCrash(self.on_crash))
        if self.instance < 0:
            raise PlantConfigError(f"instance must be >= 0, got {self.instance}")
        period = self.lockstep.frame_period_us
        if self.physics_step_us <= 0 or period % self.physics_step_us:
            raise PlantConfigError(
                f"physics step {self.physics_step_us} us must divide the frame period {period} us"
            )
        if self.duration_s is not None and not self.duration_s >= 0.0:
            raise PlantConfigError(f"duration_s must be >= 0, got {self.duration_s}")
        if not self.hello_timeout_s > 0.0:
            raise PlantConfigError(f"hello timeout must be > 0 s, got {self.hello_timeout_s}")
        if self.stale_after_us < 0:
            raise PlantConfigError(f"stale_after_us must be >= 0, got {self.stale_after_us}")
        if self.rerun is not None:
            from bridge.rerun_sink import RerunSinkError, parse_sink

            try:
                parse_sink(self.rerun)
            except RerunSinkError as exc:
                raise PlantConfigError(f"--rerun: {exc}") from None

    @property
    def tcp_port(self) -> int:
        """The TCP port the plant listens on."""
        return BASE_PORT + self.instance if self.port is None else self.port

    @property
    def zenoh_endpoint(self) -> str:
        """The Zenoh endpoint the plant listens on."""
        from bridge.zenoh_link import default_endpoint

        if self.zenoh_listen is not None:
            return self.zenoh_listen
        return default_endpoint(self.instance, host=self.host)


# ------------------------------------------------------------------ frame (pure)


def pose_feed_message(
    t_us: int,
    xi_meas: np.ndarray,
    noise: MeasurementNoise | None,
    *,
    quality: int = ODOMETRY_QUALITY_OK,
) -> mavlink.MAVLink_odometry_message:
    """ODOMETRY of the noisy pose xi_meas (12,) at frame time ``t_us`` [us].

    The "motion capture" feed: position and attitude only (velocities NaN, not
    measured), with the feed's standard deviations on the covariance diagonal.
    The in-process run builds the same message to model the wire
    (`deploy.scenario`), so this is the one place the pose feed is encoded.
    ``quality < 0`` (the feed failed, `plant.failures`) marks the covariance
    unknown as well.
    """
    nan3 = np.full(3, math.nan)
    if quality < 0:
        pos_std = att_std = math.nan
    else:
        pos_std = noise.vehicle_position_m if noise else 0.0
        att_std = noise.vehicle_orientation_rad if noise else 0.0
    pose = PoseFeed(
        p_WB_W_m=xi_meas[0:3],
        R_WB=rotation_from_ypr(xi_meas[3:6]),
        v_WB_W_m_s=nan3,
        omega_B_rad_s=nan3,
        position_std_m=pos_std,
        orientation_std_rad=att_std,
    )
    return encode_odometry(time_usec=t_us, pose=pose, quality=quality)


class FrameBuilder:
    """Builds the bytes and the joint state of frame k from the plant state (no I/O).

    Parameters
    ----------
    plant : the physics.
    config : the plant settings.
    failures : the failures the sensors and the pose feed go through (default:
        a `FailureState` of the config's seed, with none in force).
    """

    def __init__(
        self, plant: Plant, config: PlantNodeConfig, failures: FailureState | None = None
    ) -> None:
        self.plant = plant
        self.config = config
        self.failures = failures or FailureState(seed=config.seed, enabled=config.failure_injection)
        self.encoder = HilEncoder()
        self.pose_noise = PoseFeedNoise(config.noise, config.seed)
        self.sensor_rng = np.random.default_rng([config.seed, 1])  # independent of the pose feed
        period = config.lockstep.frame_period_us
        self.frame_dt_s = period * 1e-6
        self.gps_every = max(1, round(100_000 / period))
        self.heartbeat_every = max(1, round(1_000_000 / period))

    def pose(self, k: int) -> tuple[bytes, JointState]:
        """Frame ``k``'s pose feed: the ODOMETRY bytes and the joint state (one noise draw)."""
        cfg = self.config
        t_us = k * cfg.lockstep.frame_period_us
        xi_meas = self.pose_noise.sample(self.plant.xi())  # qpos only: no mj_forward needed
        feed = self.failures.pose(xi_meas)  # after the draw: failures leave the noise stream alone
        data = self.encoder.pack(pose_feed_message(t_us, feed.xi, cfg.noise, quality=feed.quality))
        return data, JointState(seq=k % SEQ_MODULO, t_us=t_us, q_rad=xi_meas[6:12])

    def sensors(self, k: int) -> bytes:
        """Frame ``k``'s HIL_SENSOR, HIL_STATE_QUATERNION and, when due, HIL_GPS and HEARTBEAT."""
        cfg, plant = self.config, self.plant
        t_us = k * cfg.lockstep.frame_period_us
        mujoco.mj_forward(plant.model, plant.data)  # derived quantities of the current state
        kin = vehicle_kinematics(plant.model, plant.data)
        sens, rng = cfg.sensors, self.sensor_rng
        imu = sample_imu(
            R_WB=kin.R_WB,
            a_WB_W_m_s2=kin.a_WB_W_m_s2,
            omega_B_rad_s=kin.omega_B_rad_s,
            dt_s=self.frame_dt_s,
            config=sens,
            rng=rng,
        )
        mag = sample_magnetometer(R_WB=kin.R_WB, dt_s=self.frame_dt_s, config=sens, rng=rng)
        baro = sample_barometer(p_WB_W_m=kin.p_WB_W_m, config=sens, rng=rng)
        readings = self.failures.hil_sensor(imu, mag, baro)
        msgs = [
            encode_hil_sensor(time_usec=t_us, **vars(readings)),  # always: PX4's clock
            encode_hil_state_quaternion(
                time_usec=t_us, truth=VehicleTruth(**vars(kin)), origin=sens.home
            ),
        ]
        if k % self.gps_every == 0:
            gps = sample_gps(p_WB_W_m=kin.p_WB_W_m, v_WB_W_m_s=kin.v_WB_W_m_s, config=sens, rng=rng)
            gps = self.failures.gps(gps)  # drawn first either way: the noise stream stays aligned
            if gps is not None:
                msgs.append(encode_hil_gps(time_usec=t_us, **vars(gps)))
        if k % self.heartbeat_every == 0:
            msgs.append(encode_heartbeat())
        return b"".join(self.encoder.pack(m) for m in msgs)

    def build(self, k: int) -> tuple[bytes, JointState]:
        """Frame ``k``: the MAVLink bytes (sensors first, they drive PX4's clock) and joint state."""
        sensors = self.sensors(k)
        pose, joint_state = self.pose(k)
        return sensors + pose, joint_state


#: Wall time between checkpoints of the truth record [s].
RECORD_CHECKPOINT_S = 1.0


class TruthRecord:
    """The ground truth of each simulated frame, for the launcher's results (no I/O but `save`).

    One row per frame advanced: the frame time [us], the true configuration xi
    (12,) at that time, the controls applied over the frame (14,: rotor thrusts
    [N] after MuJoCo's clipping, joint torques [N m]) and the aerodynamic force
    of eq. (73) (3,) [N] in the frame's last physics step. These are the plant
    side of `deploy.scenario.RunLog.record`; the controller logs the other side.
    """

    def __init__(self) -> None:
        self.t_us: list[int] = []
        self.xi: list[np.ndarray] = []
        self.applied: list[np.ndarray] = []
        self.disturbance_n: list[np.ndarray] = []

    def add(self, t_us: int, xi: np.ndarray, applied: np.ndarray, disturbance_n: np.ndarray):
        """Append one frame (arrays are copied by the caller)."""
        self.t_us.append(t_us)
        self.xi.append(xi)
        self.applied.append(applied)
        self.disturbance_n.append(disturbance_n)

    def save(self, path: str, health: dict) -> None:
        """Write the record and the health counters (JSON) to ``path`` (.npz), atomically."""
        import json
        import os

        n = len(self.t_us)
        tmp = f"{path}.tmp.npz"
        np.savez(
            tmp,
            t_us=np.asarray(self.t_us, dtype=np.int64),
            xi=np.asarray(self.xi, dtype=float).reshape(n, 12),
            applied=np.asarray(self.applied, dtype=float).reshape(n, 14),
            disturbance_n=np.asarray(self.disturbance_n, dtype=float).reshape(n, 3),
            health=np.array(json.dumps(health)),
        )
        os.replace(tmp, path)  # a reader never sees half a file


# ------------------------------------------------------------ receive path (pure)


@dataclass
class InputCounters:
    """Counters of the plant's receive path (monotonic over the process's lifetime)."""

    actuators: int = 0  # HIL_ACTUATOR_CONTROLS received, valid or not
    rejected_actuators: int = 0  # of which not applied (bad values, or from the future)
    future_actuators: int = 0  # of the rejected: strict mode, time_usec after the last frame
    failure_commands: int = 0  # MAV_CMD_INJECT_FAILURE to the plant (each one ACKed)
    ignored_commands: int = 0  # other COMMAND_LONGs, or addressed to someone else


@dataclass
class Inbound:
    """What one chunk of the autopilot's stream asks of the shell.

    Attributes
    ----------
    actuator_times_us : one entry per HIL_ACTUATOR_CONTROLS, valid or not, in
        order: the ``time_usec`` it answers, or -1 when it must not count as an
        answer (it still resets the px4 brake: every path that receives one does).
    command : the newest valid actuator command, None if none.
    replies : frames (COMMAND_ACK) to send back on the link now.
    log : sentences for the log (each failure command and its result).
    """

    actuator_times_us: list[int] = field(default_factory=list)
    command: ActuatorCommand | None = None
    replies: bytes = b""
    log: list[str] = field(default_factory=list)


class PeerInput:
    """The plant's MAVLink receive path without the socket: bytes in, validated effects out.

    Framing and CRC (`bridge.hil.HilDecoder`), actuator validation
    (`bridge.hil.decode_hil_actuator_controls`: finite, in [0, 1]) and failure
    commands (answered with COMMAND_ACK). Nothing invalid leaves it: a
    rejected actuator message only counts, a refused command only changes the
    ACK. In strict mode an actuator message stamped after the last frame sent
    answers a frame that does not exist yet and is rejected too (its stamp
    would otherwise mark every later frame answered); px4 mode does not check
    stamps (a PX4 without lockstep stamps with its own clock).

    Parameters
    ----------
    failures : where MAV_CMD_INJECT_FAILURE goes.
    encoder : the plant's encoder (ACKs share the frames' sequence numbers).
    strict : strict lockstep (stamps checked).
    """

    def __init__(self, failures: FailureState, *, encoder: HilEncoder, strict: bool) -> None:
        self.failures = failures
        self.encoder = encoder
        self.strict = strict
        self.decoder = HilDecoder()
        self.counters = InputCounters()

    def new_stream(self) -> None:
        """A new connection: the parser drops any half frame and keeps its counters."""
        self.decoder.restart()

    def feed(self, data: bytes, *, last_frame_t_us: int) -> Inbound:
        """Parse ``data``; ``last_frame_t_us`` is the time of the last frame sent [us]."""
        out = Inbound()
        replies: list[bytes] = []
        c = self.counters
        for msg in self.decoder.feed(data):
            kind = msg.get_type()
            if kind == "HIL_ACTUATOR_CONTROLS":
                c.actuators += 1
                t_us = int(msg.time_usec)
                if self.strict and t_us > last_frame_t_us:
                    c.rejected_actuators += 1
                    c.future_actuators += 1
                    out.actuator_times_us.append(-1)
                    continue
                out.actuator_times_us.append(t_us)
                cmd = self.decoder.decode_actuator_controls(msg)
                if isinstance(cmd, Rejection):
                    c.rejected_actuators += 1
                    continue
                out.command = cmd
            elif kind == "COMMAND_LONG":
                ack = self._command(msg, out.log)
                if ack is not None:
                    replies.append(self.encoder.pack(ack))
            # HEARTBEAT, anything else: nothing to do
        out.replies = b"".join(replies)
        return out

    def _command(
        self, msg: mavlink.MAVLink_command_long_message, log: list[str]
    ) -> mavlink.MAVLink_command_ack_message | None:
        """The ACK of a command to the plant; None for commands that need no reply."""
        ours = msg.target_system in (0, SIM_SYSTEM_ID) and msg.target_component in (
            0,
            SIM_COMPONENT_ID,
        )
        if msg.command != MAV_CMD_INJECT_FAILURE or not ours:
            self.counters.ignored_commands += 1  # PX4's SET_MESSAGE_INTERVAL needs no reply
            return None
        self.counters.failure_commands += 1
        outcome = self.failures.inject(msg.param1, msg.param2, msg.param3)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        log.append(
            f"failure injection from {src[0]}:{src[1]}: {outcome.text} -> {outcome.result.name}"
        )
        return mavlink.MAVLink_command_ack_message(
            MAV_CMD_INJECT_FAILURE, int(outcome.result), 0, 0, *src
        )


# ------------------------------------------------------------------ the shell


class PlantNode:
    """The plant process: owns the sockets, the Zenoh link, the clock and the signals.

    Parameters
    ----------
    config : the settings.
    desc : robot description (default: ``bridge/robot.toml``).
    log : where health lines and errors go (stderr).
    """

    def __init__(
        self,
        config: PlantNodeConfig,
        *,
        desc: RobotDescription | None = None,
        log: TextIO | None = None,
    ) -> None:
        self.config = config
        self.log = log or sys.stderr
        desc = desc or RobotDescription.load()
        self.plant = Plant(
            desc,
            disturbances=config.disturbances,
            timestep_s=config.physics_step_us * 1e-6,
            integrator=config.integrator,
            payload=config.payload,
        )
        self.failures = FailureState(seed=config.seed, enabled=config.failure_injection)
        self.frames = FrameBuilder(self.plant, config, self.failures)
        self.input = PeerInput(
            self.failures,
            encoder=self.frames.encoder,
            strict=config.lockstep.mode is Mode.STRICT,
        )
        self.crash = CrashDetector(self.plant.model, config.crash)
        self.lock = Lockstep(config.lockstep)
        self.watchdog = ArmWatchdog(max_age_us=config.stale_after_us)
        self.motors = RotorMotors(desc)
        self.substeps = config.lockstep.frame_period_us // config.physics_step_us
        full_m = np.zeros((self.plant.model.nv, self.plant.model.nv))
        mujoco.mj_fullM(self.plant.model, self.plant.data, full_m)
        self.hold_gains = HoldGains.from_inertia(
            np.diag(full_m)[6:], bandwidth_rad_s=config.hold_bandwidth_rad_s
        )
        self.k = 0
        self.stop_reason = ""
        self._stop = False
        self.hil_port: HilPort | None = None  # the HIL TCP listener and its one slot
        self._resend_joint_state = False  # a new peer needs the last joint state once matched
        self._link = None
        self._closed_link = None  # the link once closed: its final counters
        self._motors: np.ndarray | None = None
        self._armed = False
        self._tau = np.zeros(6)
        self._tau_t_us = -1
        self._q_hold: np.ndarray | None = None
        self._last_frame = b""
        self._wall0 = self._cpu0 = math.nan
        self._next_health = math.inf
        self.dropped_torques = 0  # torque commands the failed servo bus did not deliver
        self.diverged = ""  # why the physics stopped being trustworthy, if it did
        self._last_joint_state: JointState | None = None
        self.record = TruthRecord() if config.record_path else None
        self._next_record_s = -math.inf  # the first frame writes one: the file exists early
        self.recorder = None  # bridge.rerun_log.RunRecorder when config.rerun is set

    # -------------------------------------------------------------- lifecycle
    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask the loop to end at the next frame boundary or wait slice (signal-safe)."""
        self._stop = True
        self.stop_reason = self.stop_reason or reason

    def _install_signals(self) -> None:
        def handler(signum: int, _frame: object) -> None:
            self.request_stop(signal.Signals(signum).name)

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, handler)

    def run(self, *, install_signals: bool = True) -> int:
        """Serve until the duration ends, a signal, or a strict timeout; the exit code."""
        if install_signals:
            self._install_signals()
        from bridge.zenoh_link import AnswerPolicy, ArmLink, Role

        cfg = self.config
        # A torque answers the frame being answered (strict, arm in lockstep) or a recent one.
        exact = cfg.lockstep.mode is Mode.STRICT and cfg.lockstep.require_torques
        try:
            try:
                self.hil_port = HilPort(
                    socket.create_server((cfg.host, cfg.tcp_port), backlog=4),
                    hello_timeout_s=cfg.hello_timeout_s,
                    send_timeout_s=cfg.lockstep.timeout_s,  # bounds a blocked send
                )
                self._link = ArmLink.open(
                    instance=cfg.instance,
                    role=Role.PLANT,
                    listen=[cfg.zenoh_endpoint],
                    answers=AnswerPolicy.EXACT if exact else AnswerPolicy.LATEST,
                    config_file=cfg.zenoh_config,
                    credentials_file=cfg.zenoh_credentials,
                )
            except Exception as exc:  # port in use, bad address: say so, no traceback
                self._say(
                    f"error: cannot listen on {cfg.host}:{cfg.tcp_port} / "
                    f"{cfg.zenoh_endpoint}: {exc}"
                )
                return EXIT_NO_PEER
            self._say(
                f"listening on tcp {cfg.host}:{cfg.tcp_port}, zenoh {cfg.zenoh_endpoint}, "
                f"lockstep {cfg.lockstep.mode}"
            )
            if cfg.rerun:
                self.recorder = _open_recorder(cfg, self.plant.desc, health=self._health_series)
            return self._serve()
        finally:
            self._health(final=True)
            self._close()
            if self.record is not None:
                self.record.save(self.config.record_path, self.health_counters())
            if self.recorder is not None:
                self.recorder.close()

    def _close(self) -> None:
        if self.hil_port is not None:
            self.hil_port.close()
        if self._link is not None:
            self._link.close()
            self._closed_link = self._link
            self._link = None

    # ------------------------------------------------------------- main loop
    def _serve(self) -> int:
        cfg = self.config
        if not self._wait_first_peer():
            if self._stop:
                return EXIT_OK
            self._say(f"error: no autopilot connected within {cfg.connect_timeout_s} s")
            return EXIT_NO_PEER
        if (
            cfg.lockstep.mode is Mode.STRICT
            and cfg.lockstep.require_torques
            and not self._wait_subscriber()
        ):
            self._say(
                "warning: no controller answered the arm link's handshake yet; "
                "the first joint states may be lost"
            )
        self._wall0, self._cpu0 = time.monotonic(), time.process_time()
        self._next_health = self._wall0 + cfg.health_period_s
        duration_us = None if cfg.duration_s is None else round(cfg.duration_s * 1e6)
        self._send_frame()
        while not self._stop:
            if duration_us is not None and self.lock.stats.sim_time_us >= duration_us:
                self.request_stop("duration reached")
                break
            decision = self.lock.poll(time.monotonic())
            if decision.action is Action.WAIT:
                self._wait_io(decision.until_s, decision.reason)
                continue
            if decision.action is Action.TIMEOUT:
                if self._timeout_is_fatal():
                    return EXIT_STRICT_TIMEOUT
                continue
            code = self._advance()
            if code is not None:
                return code
            self._send_frame()
            if time.monotonic() >= self._next_health:
                self._health()
            if self.record is not None and time.monotonic() >= self._next_record_s:
                # Flushed as the run goes (O(n) rewrite, ~1 ms per 1000 frames, each 1 s).
                self._next_record_s = time.monotonic() + RECORD_CHECKPOINT_S
                self.record.save(self.config.record_path, self.health_counters())
        self._say(f"stopping: {self.stop_reason}")
        return EXIT_OK

    def _wait_subscriber(self) -> bool:
        """Wait for the controller to answer the arm link's handshake (strict, before frame 0).

        The port is served meanwhile.

        False after ``ready_timeout_s``; a peer dropped meanwhile ends the wait (its
        successor is sent frame 0 when it connects).
        """
        deadline = time.monotonic() + self.config.ready_timeout_s
        while not self._link.wait_ready(0.0):
            if self._stop or self.hil_port.peer is None:
                return True
            if time.monotonic() >= deadline:
                return False
            self._wait_io(min(deadline, time.monotonic() + 0.01), Reason.READY)
        return True

    def _timeout_is_fatal(self) -> bool:
        lk = self.config.lockstep
        t_s = self.lock.stats.sim_time_us * 1e-6
        if lk.mode is Mode.STRICT and lk.on_timeout is OnTimeout.EXIT:
            self._say(
                f"error: strict lockstep timeout: frame t={t_s:.3f} s missing "
                f"{self.lock.missing()} after {lk.timeout_s} s (peer "
                f"{'connected' if self.hil_port.peer else 'gone'}); exiting"
            )
            return True
        self._say(f"warning: lockstep timeout at t={t_s:.3f} s: failsafe until the peer answers")
        return False

    def _advance(self) -> int | None:
        """Apply the controls for frame k and simulate to frame k+1; an exit code to stop."""
        t_us = self.lock.stats.sim_time_us
        data = self.plant.data
        lost = self.lock.degraded or self.hil_port.peer is None
        forces = self.motors.forces_n(None if lost else self._motors, armed=self._armed)
        forces = self.failures.rotor_thrusts_n(forces)  # a stuck rotor ignores arming and links
        episodes = self.watchdog.episodes
        if self.watchdog.update(t_us):
            q, dq = data.qpos[7:13], data.qvel[6:12]
            if self.watchdog.episodes > episodes:
                self._say(
                    f"arm torque command stale at t={t_us * 1e-6:.3f} s "
                    f"(older than {self.config.stale_after_us} us): {self.config.stale_action}"
                )
            if self._q_hold is None:
                self._q_hold = q.copy()
            if self.config.stale_action is StaleAction.HOLD:
                tau = hold_torque_nm(
                    q_rad=q, dq_rad_s=dq, q_hold_rad=self._q_hold, gains=self.hold_gains
                )
            else:
                tau = np.zeros(6)
        else:
            self._q_hold = None
            tau = self._tau
        plant = self.plant
        plant.set_controls(forces, tau)
        observed = self.record is not None or self.recorder is not None
        if observed:
            xi, applied = plant.xi(), plant.applied_controls()
        plant.step(self.substeps)
        if observed:
            disturbance = plant.disturbance_W[0:3].copy()
            if self.record is not None:
                self.record.add(t_us, xi, applied, disturbance)
            if self.recorder is not None:  # buffered: a few us per frame
                self.recorder.log_step(
                    t_s=t_us * 1e-6,
                    xi=xi,
                    rotor_forces_n=applied[:8],
                    joint_torques_nm=applied[8:],
                    disturbance_n=disturbance,
                )
        self.k += 1
        return self._guard(t_us + self.config.lockstep.frame_period_us)

    def _guard(self, t_us: int) -> int | None:
        """The physics guards after the step to ``t_us``; an exit code to stop."""
        fault = physics_fault(self.plant.data)
        if fault is not None:
            self.diverged = fault
            self.stop_reason = "physics diverged"
            self._say(
                f"error: physics diverged in the frame ending at t={t_us * 1e-6:.3f} s: {fault}; "
                f"exiting (code {EXIT_DIVERGED}): a reset state is not the vehicle's"
            )
            return EXIT_DIVERGED
        crash = self.crash.update(self.plant.data, t_us)
        if crash is None:
            return None
        exiting = self.config.on_crash is OnCrash.EXIT
        self._say(
            f"{'error' if exiting else 'warning'}: vehicle crashed at t={t_us * 1e-6:.3f} s: "
            f"{crash.reason}" + (f"; exiting (code {EXIT_CRASHED})" if exiting else "; continuing")
        )
        if exiting:
            self.stop_reason = "crashed"
            return EXIT_CRASHED
        return None

    def _send_frame(self) -> None:
        data, joint_state = self.frames.build(self.k)
        self._last_frame, self._last_joint_state = data, joint_state
        self._link.send(joint_state)  # first: it opens the frame for the arm's answer
        self._write(data)
        self.lock.frame_sent(t_us=joint_state.t_us, wall_s=time.monotonic())

    # -------------------------------------------------------------------- I/O
    def _write(self, data: bytes) -> None:
        if not self.hil_port.send(data):
            self._say("autopilot send failed; dropping it")
            self._peer_lost()

    def _wait_first_peer(self) -> bool:
        timeout = self.config.connect_timeout_s
        deadline = math.inf if timeout is None else time.monotonic() + timeout
        while not self._stop and self.hil_port.peer is None:
            now = time.monotonic()
            if now >= deadline:
                return False
            readable, _, _ = select.select(
                [self.hil_port.listener], [], [], min(_WAIT_SLICE_S, deadline - now)
            )
            if readable:
                self._accept()
        return self.hil_port.peer is not None

    def _accept(self) -> None:
        port = self.hil_port
        for _ in range(16):  # the old peer may have closed just before: read up to its EOF
            if port.peer is None or not select.select([port.peer], [], [], 0.0)[0]:
                break
            self._read_peer()
        refused = port.counters.refused
        addr = port.accept(time.monotonic())
        if port.counters.refused > refused and refused < _REFUSALS_LOGGED:
            more = "; further refusals only counted" if refused + 1 == _REFUSALS_LOGGED else ""
            self._say(f"refused a connection: the autopilot slot is taken{more}")
        if addr is None:
            return
        self.input.new_stream()
        self.lock.reset()
        self._motors, self._armed = None, False
        self._say(f"autopilot connected from {addr[0]}:{addr[1]}")
        if self._last_frame:  # a reconnecting peer needs the frame it must answer
            self._write(self._last_frame)
            # ... and its joint state once the (new) controller has echoed our handshake
            # (sent from the wait, never waited for)
            self._link.expect_peer()
            self._resend_joint_state = True

    def _peer_lost(self) -> None:
        """The port dropped the peer: no more motor commands from it."""
        self._motors, self._armed = None, False
        self._resend_joint_state = False
        self._say("autopilot disconnected")

    def _wait_io(self, until_s: float, reason: Reason) -> None:
        """Wait (at most one slice) for what ``reason`` says is missing, reading everything."""
        port = self.hil_port
        now = time.monotonic()
        timeout = max(0.0, min(until_s - now, port.hello_deadline_s - now, _WAIT_SLICE_S))
        self._drain_torques()
        if self._resend_joint_state and self._link.wait_ready(0.0):
            self._resend_joint_state = False
            self._link.send(self._last_joint_state)
        if reason is Reason.TORQUES:
            msg = self._link.recv(timeout)
            if msg is not None:
                self._on_torque(msg)
            timeout = 0.0
        readable, _, _ = select.select(port.sockets(), [], [], timeout)
        for s in readable:
            if s is port.listener:
                self._accept()
            elif s is port.peer:  # not one dropped or replaced meanwhile
                self._read_peer()
        if port.silent_overdue(time.monotonic()):
            self._say(
                f"dropped a connection that sent no valid MAVLink frame within "
                f"{port.hello_timeout_s} s"
            )
            self._peer_lost()
        self._drain_torques()

    def _read_peer(self) -> None:
        data = self.hil_port.recv()  # never blocks
        if data is None:
            self._peer_lost()
            return
        if not data:
            return
        frames = self.input.decoder.stats.frames
        inbound = self.input.feed(data, last_frame_t_us=self.lock.stats.sim_time_us)
        if self.input.decoder.stats.frames > frames:
            self.hil_port.delivered()  # a valid frame: the peer holds the slot from now
        for t_us in inbound.actuator_times_us:
            self.lock.actuators_received(t_us)  # every path resets the brake
        if inbound.command is not None:
            self._motors, self._armed = inbound.command.motors, inbound.command.armed
        for line in inbound.log:
            self._say(line)
        if inbound.replies:
            self._write(inbound.replies)

    def _drain_torques(self) -> None:
        while (msg := self._link.recv(0.0)) is not None:
            self._on_torque(msg)

    def _on_torque(self, msg: TorqueCmd) -> None:
        self.lock.torques_received(msg.t_us)  # the simulation link works even if the servos fail
        if self.failures.arm_stream_off:
            self.dropped_torques += 1  # never reaches the servos: the watchdog will see it stale
            return
        self.watchdog.command_received(msg.t_us)
        if msg.t_us >= self._tau_t_us:
            self._tau, self._tau_t_us = np.array(msg.tau_arm_nm), msg.t_us

    # ----------------------------------------------------------------- health
    def health_line(self) -> str:
        """One line: sim time, sim/wall ratio, counters."""
        s = self.lock.stats
        wall = time.monotonic() - self._wall0 if math.isfinite(self._wall0) else 0.0
        sim = s.sim_time_us * 1e-6
        ratio = sim / wall if wall > 0 else 0.0
        dec, port = self.input.decoder.stats, self.hil_port.counters
        return (
            f"health sim={sim:.3f}s wall={wall:.3f}s ratio={ratio:.2f}x frames={s.frames} "
            f"answers={s.answers} torques={s.torque_answers} brakes={s.brakes} "
            f"timeouts={s.timeouts} stale_arm={self.watchdog.episodes} "
            f"rejected_actuators={self.input.counters.rejected_actuators} "
            f"failures={len(self.failures.active())} crashed={int(self.crash.crash is not None)} "
            f"connections={port.connections} refused={port.refused} "
            f"silent_dropped={port.silent_dropped} garbage={dec.garbage_bytes} "
            f"bad_crc={dec.bad_crc} unknown_id={dec.unknown_id} "
            f"{self._arm_link_stats().summary()}"
        )

    def health_counters(self) -> dict:
        """The health line's figures as a dict (for results.json)."""
        s = self.lock.stats
        wall = time.monotonic() - self._wall0 if math.isfinite(self._wall0) else 0.0
        sim = s.sim_time_us * 1e-6
        return {
            "sim_time_s": sim,
            "wall_s": wall,
            "sim_wall_ratio": sim / wall if wall > 0 else 0.0,
            "frames": s.frames,
            "answers": s.answers,
            "torque_answers": s.torque_answers,
            "brakes": s.brakes,
            "timeouts": s.timeouts,
            "stale_arm": self.watchdog.episodes,
            "rejected_actuators": self.input.counters.rejected_actuators,
            "future_actuators": self.input.counters.future_actuators,
            "failure_commands": self.input.counters.failure_commands,
            "failure_commands_refused": self.failures.refused,
            "failures_active": self.failures.active(),
            "dropped_torques": self.dropped_torques,
            "crash": "" if self.crash.crash is None else self.crash.crash.reason,
            "crash_t_s": None if self.crash.crash is None else self.crash.crash.t_us * 1e-6,
            "diverged": self.diverged,
            "connections": self.hil_port.counters.connections,
            "dropped_connections": self.hil_port.counters.dropped,
            "refused_connections": self.hil_port.counters.refused,
            "silent_connections_dropped": self.hil_port.counters.silent_dropped,
            # the HIL parser's counters, over every connection (`bridge.hil.DecoderStats`)
            "hil_frames": self.input.decoder.stats.frames,
            "hil_garbage_bytes": self.input.decoder.stats.garbage_bytes,
            "hil_bad_crc": self.input.decoder.stats.bad_crc,
            "hil_unknown_id": self.input.decoder.stats.unknown_id,
            "stop_reason": self.stop_reason,
            "arm_link": self._arm_link_stats().as_dict(),  # torque_cmd received, refused by reason
            # CPU time [s] of all threads (Zenoh's included) since frame 0, for the benchmark
            "cpu_loop_s": time.process_time() - self._cpu0 if math.isfinite(self._cpu0) else 0.0,
        }

    def _arm_link_stats(self):
        """The torque_cmd stream's `bridge.zenoh_link.LinkStats`, closed or not."""
        from bridge.zenoh_link import link_stats

        return link_stats(self._link or self._closed_link)

    def _health(self, *, final: bool = False) -> None:
        if not math.isfinite(self._wall0):
            return
        self._say(("final " if final else "") + self.health_line())
        self._next_health = time.monotonic() + self.config.health_period_s

    def _health_series(self) -> tuple[int, ...]:
        """The health counters Rerun plots (`PLANT_HEALTH_SERIES`' order)."""
        s, rejects = self.lock.stats, self._link.stats().rejected_total if self._link else 0
        return (s.brakes, s.timeouts, self.watchdog.episodes, self.input.counters.rejected_actuators,
                rejects, self.dropped_torques, len(self.failures.active()))  # fmt: skip

    def _say(self, text: str) -> None:
        print(f"amsitl plant[{self.config.instance}]: {text}", file=self.log, flush=True)
        if self.recorder is not None:
            self.recorder.log_text(self.lock.stats.sim_time_us * 1e-6, "events/plant", text)


#: The plant's health counters as Rerun series (`PlantNode._health_series`).
PLANT_HEALTH_SERIES = ("brakes", "timeouts", "stale_arm", "rejected_actuators", "arm_rejects",
                       "dropped_torques", "failures_active")  # fmt: skip


def _open_recorder(cfg: PlantNodeConfig, desc, *, health):
    """The plant's Rerun recorder (imported only when asked for: rerun is slow to import)."""
    from bridge.rerun_log import RunRecorder, new_recording_id
    from bridge.rerun_sink import parse_sink
    from bridge.rerun_state import HEALTH_PLANT

    rec = RunRecorder(
        sink=parse_sink(cfg.rerun).for_process("plant"),
        recording_id=cfg.recording_id or new_recording_id(),
        desc=desc,
        vehicle_panels=True,
    )
    rec.state.add_probe(HEALTH_PLANT, PLANT_HEALTH_SERIES, health)
    return rec


def run_plant(config: PlantNodeConfig) -> int:
    """Run the plant process to completion; the exit code."""
    return PlantNode(config).run()
