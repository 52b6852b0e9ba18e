"""The plant process (``amsitl plant``): MuJoCo behind PX4's simulator protocol and Zenoh.

The plant is hardware (ARCHITECTURE.md): it listens on TCP 127.0.0.1:4560+N
for one autopilot, speaks MAVLink 2 as system 1, component 200
(`bridge.hil`), and publishes the arm on Zenoh ``am/<N>/arm/*``
(`bridge.zenoh_link`, the plant listens on ``tcp/127.0.0.1:7447+N``).

Frame k (simulated time t_k = k * frame period, time_usec = t_k in us):

1. the frame is built from the state at t_k (`FrameBuilder`): HIL_SENSOR
   (id 0, all fields), HIL_STATE_QUATERNION (truth), ODOMETRY (the noisy pose
   of the paper's "motion capture" feed, xi + N(0, diag(std)^2) drawn from a
   generator seeded with ``seed``; velocities NaN = not measured), HIL_GPS
   every 100 ms and HEARTBEAT every 1 s of simulated time; the joint state
   (noisy q of the same draw) goes out on Zenoh;
2. the lockstep machine (`bridge.lockstep.Lockstep`) says when frame k+1 may
   be simulated; meanwhile HIL_ACTUATOR_CONTROLS and torque commands are read;
3. the controls are applied with zero-order hold for the frame (rotors from the
   last valid actuator message, zero unless armed, zero while the peer is lost;
   arm torques from the last command, or the watchdog's failsafe when stale)
   and the physics advances frame period / 1 ms steps.

The shell owns sockets, clocks, signals and the health line; the pure parts
(frame contents, lockstep, watchdog, actuator maps) are tested alone.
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

import mujoco
import numpy as np

from bridge.arm_messages import SEQ_MODULO, JointState, TorqueCmd
from bridge.hil import (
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
from controller.coordinates import rotation_from_ypr
from plant.description import RobotDescription
from plant.disturbances import DisturbanceConfig
from plant.motor import HOLD_BANDWIDTH_RAD_S, HoldGains, RotorMotors, hold_torque_nm
from plant.physics import MeasurementNoise, Plant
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
#: Longest single wait [s]: bounds the reaction to a signal or a new connection.
_WAIT_SLICE_S = 0.05


class PlantConfigError(ValueError):
    """An impossible plant-process setting."""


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
    ready_timeout_s : strict mode: wall time to wait for the controller's Zenoh
        subscription before frame 0 (a joint state put before it is lost).
    health_period_s : wall time between health lines.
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
    ready_timeout_s: float = 10.0
    health_period_s: float = 2.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "stale_action", StaleAction(self.stale_action))
        if self.instance < 0:
            raise PlantConfigError(f"instance must be >= 0, got {self.instance}")
        period = self.lockstep.frame_period_us
        if self.physics_step_us <= 0 or period % self.physics_step_us:
            raise PlantConfigError(
                f"physics step {self.physics_step_us} us must divide the frame period {period} us"
            )
        if self.duration_s is not None and not self.duration_s >= 0.0:
            raise PlantConfigError(f"duration_s must be >= 0, got {self.duration_s}")
        if self.stale_after_us < 0:
            raise PlantConfigError(f"stale_after_us must be >= 0, got {self.stale_after_us}")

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


def noisy_xi(xi: np.ndarray, noise: MeasurementNoise | None, rng: np.random.Generator):
    """The pose feed xi + N(0, diag(std)^2) (12,), one draw of 12 per frame.

    Same draw as ``deploy.scenario.run_in_process`` (``rng.normal(size=12) * std``).
    """
    if noise is None:
        return np.array(xi, dtype=float)
    return xi + rng.normal(size=12) * noise.std_vector()


class FrameBuilder:
    """Builds the bytes and the joint state of frame k from the plant state (no I/O).

    Parameters
    ----------
    plant : the physics.
    config : the plant settings.
    """

    def __init__(self, plant: Plant, config: PlantNodeConfig) -> None:
        self.plant = plant
        self.config = config
        self.encoder = HilEncoder()
        self.pose_rng = np.random.default_rng(config.seed)
        self.sensor_rng = np.random.default_rng([config.seed, 1])  # independent of the pose feed
        period = config.lockstep.frame_period_us
        self.frame_dt_s = period * 1e-6
        self.gps_every = max(1, round(100_000 / period))
        self.heartbeat_every = max(1, round(1_000_000 / period))

    def build(self, k: int) -> tuple[bytes, JointState]:
        """Frame ``k``: the MAVLink bytes to send and the joint state to publish."""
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
        msgs = [
            encode_hil_sensor(time_usec=t_us, **vars(imu), mag_B_gauss=mag, **vars(baro)),
            encode_hil_state_quaternion(
                time_usec=t_us, truth=VehicleTruth(**vars(kin)), origin=sens.home
            ),
        ]
        xi_meas = noisy_xi(plant.xi(), cfg.noise, self.pose_rng)
        nan3 = np.full(3, math.nan)
        noise = cfg.noise
        pose = PoseFeed(
            p_WB_W_m=xi_meas[0:3],
            R_WB=rotation_from_ypr(xi_meas[3:6]),
            v_WB_W_m_s=nan3,  # a pose feed: velocities are not measured
            omega_B_rad_s=nan3,
            position_std_m=noise.vehicle_position_m if noise else 0.0,
            orientation_std_rad=noise.vehicle_orientation_rad if noise else 0.0,
        )
        msgs.append(encode_odometry(time_usec=t_us, pose=pose))
        if k % self.gps_every == 0:
            gps = sample_gps(p_WB_W_m=kin.p_WB_W_m, v_WB_W_m_s=kin.v_WB_W_m_s, config=sens, rng=rng)
            msgs.append(encode_hil_gps(time_usec=t_us, **vars(gps)))
        if k % self.heartbeat_every == 0:
            msgs.append(encode_heartbeat())
        data = b"".join(self.encoder.pack(m) for m in msgs)
        return data, JointState(seq=k % SEQ_MODULO, t_us=t_us, q_rad=xi_meas[6:12])


# ------------------------------------------------------------------ the shell


@dataclass
class _Peer:
    """The connected autopilot (one at a time)."""

    sock: socket.socket
    decoder: HilDecoder = field(default_factory=HilDecoder)


class PlantNode:
    """The plant process: owns the sockets, the Zenoh link, the clock and the signals.

    Parameters
    ----------
    config : the settings.
    desc : robot description (default: ``plant/robot.toml``).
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
            desc, disturbances=config.disturbances, timestep_s=config.physics_step_us * 1e-6
        )
        self.frames = FrameBuilder(self.plant, config)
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
        self._listener: socket.socket | None = None
        self._peer: _Peer | None = None
        self._link = None
        self._motors: np.ndarray | None = None
        self._armed = False
        self._tau = np.zeros(6)
        self._tau_t_us = -1
        self._q_hold: np.ndarray | None = None
        self._last_frame = b""
        self._wall0 = math.nan
        self._next_health = math.inf
        self.connections = 0
        self.rejected_actuators = 0
        self.dropped_connections = 0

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
        from bridge.zenoh_link import ArmLink, Role

        cfg = self.config
        try:
            try:
                self._listener = socket.create_server((cfg.host, cfg.tcp_port), backlog=1)
                self._link = ArmLink.open(
                    instance=cfg.instance, role=Role.PLANT, listen=[cfg.zenoh_endpoint]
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
            return self._serve()
        finally:
            self._health(final=True)
            self._close()

    def _close(self) -> None:
        self._drop_peer(quiet=True)
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        if self._link is not None:
            self._link.close()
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
            and not self._link.wait_ready(cfg.ready_timeout_s)
        ):
            self._say("warning: no arm torque subscriber yet; the first joint states may be lost")
        self._wall0 = time.monotonic()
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
            self._advance()
            self._send_frame()
            if time.monotonic() >= self._next_health:
                self._health()
        self._say(f"stopping: {self.stop_reason}")
        return EXIT_OK

    def _timeout_is_fatal(self) -> bool:
        lk = self.config.lockstep
        t_s = self.lock.stats.sim_time_us * 1e-6
        if lk.mode is Mode.STRICT and lk.on_timeout is OnTimeout.EXIT:
            self._say(
                f"error: strict lockstep timeout: frame t={t_s:.3f} s missing "
                f"{self.lock.missing()} after {lk.timeout_s} s (peer "
                f"{'connected' if self._peer else 'gone'}); exiting"
            )
            return True
        self._say(f"warning: lockstep timeout at t={t_s:.3f} s: failsafe until the peer answers")
        return False

    def _advance(self) -> None:
        """Apply the controls for frame k and simulate to frame k+1."""
        t_us = self.lock.stats.sim_time_us
        data = self.plant.data
        lost = self.lock.degraded or self._peer is None
        forces = self.motors.forces_n(None if lost else self._motors, armed=self._armed)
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
        self.plant.set_controls(forces, tau)
        self.plant.step(self.substeps)
        self.k += 1

    def _send_frame(self) -> None:
        data, joint_state = self.frames.build(self.k)
        self._last_frame = data
        self._write(data)
        self._link.send(joint_state)
        self.lock.frame_sent(t_us=joint_state.t_us, wall_s=time.monotonic())

    # -------------------------------------------------------------------- I/O
    def _write(self, data: bytes) -> None:
        if self._peer is None:
            return
        try:
            self._peer.sock.sendall(data)
        except OSError as exc:  # timeout or reset: the peer is gone
            self._say(f"autopilot send failed ({exc}); dropping it")
            self._drop_peer()

    def _wait_first_peer(self) -> bool:
        timeout = self.config.connect_timeout_s
        deadline = math.inf if timeout is None else time.monotonic() + timeout
        while not self._stop and self._peer is None:
            now = time.monotonic()
            if now >= deadline:
                return False
            readable, _, _ = select.select(
                [self._listener], [], [], min(_WAIT_SLICE_S, deadline - now)
            )
            if readable:
                self._accept()
        return self._peer is not None

    def _accept(self) -> None:
        conn, addr = self._listener.accept()
        for _ in range(16):  # the old peer may have closed just before: read up to its EOF
            if self._peer is None or not select.select([self._peer.sock], [], [], 0.0)[0]:
                break
            self._read_peer()
        if self._peer is not None:  # one autopilot at a time
            self._say(f"refusing a second autopilot from {addr[0]}:{addr[1]}")
            conn.close()
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(self.config.lockstep.timeout_s)  # bounds a blocked send
        self._peer = _Peer(conn)
        self.connections += 1
        self.lock.reset()
        self._motors, self._armed = None, False
        self._say(f"autopilot connected from {addr[0]}:{addr[1]}")
        if self._last_frame:  # a reconnecting peer needs the frame it must answer
            self._write(self._last_frame)

    def _drop_peer(self, *, quiet: bool = False) -> None:
        if self._peer is None:
            return
        self._peer.sock.close()
        self._peer = None
        self.dropped_connections += 1
        self._motors, self._armed = None, False
        if not quiet:
            self._say("autopilot disconnected")

    def _wait_io(self, until_s: float, reason: Reason) -> None:
        """Wait (at most one slice) for what ``reason`` says is missing, reading everything."""
        timeout = max(0.0, min(until_s - time.monotonic(), _WAIT_SLICE_S))
        self._drain_torques()
        if reason is Reason.TORQUES:
            msg = self._link.recv(timeout)
            if msg is not None:
                self._on_torque(msg)
            timeout = 0.0
        socks = [self._listener] + ([self._peer.sock] if self._peer else [])
        readable, _, _ = select.select(socks, [], [], timeout)
        for s in readable:
            if s is self._listener:
                self._accept()
            elif self._peer is not None and s is self._peer.sock:  # not one dropped meanwhile
                self._read_peer()
        self._drain_torques()

    def _read_peer(self) -> None:
        peer = self._peer
        try:
            data = peer.sock.recv(65536)
        except (BlockingIOError, TimeoutError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop_peer()
            return
        for msg in peer.decoder.feed(data):
            if msg.get_type() != "HIL_ACTUATOR_CONTROLS":
                continue  # HEARTBEAT, COMMAND_LONG SET_MESSAGE_INTERVAL...: no reply needed
            self.lock.actuators_received(int(msg.time_usec))  # every path resets the brake
            cmd = peer.decoder.decode_actuator_controls(msg)
            if isinstance(cmd, Rejection):
                self.rejected_actuators += 1
                continue
            self._motors, self._armed = cmd.motors, cmd.armed

    def _drain_torques(self) -> None:
        while (msg := self._link.recv(0.0)) is not None:
            self._on_torque(msg)

    def _on_torque(self, msg: TorqueCmd) -> None:
        self.lock.torques_received(msg.t_us)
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
        dec = self._peer.decoder.stats if self._peer else None
        junk = (
            f" garbage={dec.garbage_bytes} bad_crc={dec.bad_crc} unknown_id={dec.unknown_id}"
            if dec
            else ""
        )
        return (
            f"health sim={sim:.3f}s wall={wall:.3f}s ratio={ratio:.2f}x frames={s.frames} "
            f"answers={s.answers} torques={s.torque_answers} brakes={s.brakes} "
            f"timeouts={s.timeouts} stale_arm={self.watchdog.episodes} "
            f"rejected_actuators={self.rejected_actuators} connections={self.connections}{junk}"
        )

    def _health(self, *, final: bool = False) -> None:
        if not math.isfinite(self._wall0):
            return
        self._say(("final " if final else "") + self.health_line())
        self._next_health = time.monotonic() + self.config.health_period_s

    def _say(self, text: str) -> None:
        print(f"amsitl plant[{self.config.instance}]: {text}", file=self.log, flush=True)


def run_plant(config: PlantNodeConfig) -> int:
    """Run the plant process to completion; the exit code."""
    return PlantNode(config).run()
