"""The plant process (``amsitl plant``): MuJoCo behind PX4's simulator protocol and Zenoh.

The plant is hardware (ARCHITECTURE.md): it listens on TCP 127.0.0.1:4560+N
for one autopilot, speaks MAVLink 2 as system 1, component 200
(`bridge.hil`), and publishes the arm on Zenoh ``am/<N>/arm/*``
(`bridge.zenoh_link`, the plant listens on ``tcp/127.0.0.1:7447+N``).

Frame k (simulated time t_k = k * frame period, time_usec = t_k in us):

1. the frame is built from the state at t_k (`plant.frame_builder`); the joint
   state goes out on Zenoh before the MAVLink frame: it opens the frame for the
   arm's answer (`bridge.arm_gate`). HIL_SENSOR goes first in every mode (PX4
   stamps ODOMETRY with the clock HIL_SENSOR advances). Sending the pose first
   in strict mode, to let our controller start while the rest is encoded, was
   measured and gained nothing on a loaded 2-core machine;
2. the lockstep machine (`bridge.lockstep.Lockstep`) says when frame k+1 may
   be simulated; meanwhile HIL_ACTUATOR_CONTROLS, failure commands
   (`plant.peer_input`) and torque commands are read;
3. the controls are applied with zero-order hold for the frame (rotors from the
   last valid actuator message through the plant's motor curve, zero unless
   armed, zero while the peer is lost; arm torques from the last command, or
   the watchdog's failsafe when stale), through the failures in force
   (`plant.failures`), and the physics advances frame period / 1 ms steps;
4. the physics guards run (`plant.guards`): a MuJoCo divergence (NaN/Inf/huge
   state, after which MuJoCo silently resets the data) ends the process with
   `EXIT_DIVERGED`; a crash (floor impact too fast, tilt past the limit) is
   reported once and, with ``on_crash = "exit"``, ends it with `EXIT_CRASHED`.

A reconnecting autopilot is sent the last frame again, and its joint state
(published before the new peer subscribed). With ``record_path`` the plant
writes the truth of each frame (`plant.truth_record`, used by ``amsitl sitl``) at exit
and, atomically, every ``RECORD_CHECKPOINT_S`` of wall time while it runs, so a
SIGKILLed plant leaves the record of all but its last second.

The shell owns sockets, clocks, signals and the health line (`plant.health`);
the pure parts are tested alone. Exit codes: below (``amsitl plant`` adds 2
for a bad setting).
"""

from __future__ import annotations

import math
import select
import signal
import socket
import sys
import time
from typing import TextIO

import mujoco
import numpy as np

from bridge.arm_messages import JointState, TorqueCmd
from bridge.lockstep import Action, ArmWatchdog, Lockstep, Mode, OnTimeout, Reason, StaleAction
from bridge.robot_description import RobotDescription
from plant.failures import FailureState
from plant.frame_builder import FrameBuilder
from plant.guards import CrashDetector, physics_fault
from plant.health import health_counters, health_line, open_recorder
from plant.hil_port import HilPort
from plant.motor import ArmServos, HoldGains, MotorCurve, RotorMotors
from plant.node_config import OnCrash, PlantNodeConfig
from plant.peer_input import PeerInput
from plant.physics import Plant
from plant.truth_record import RECORD_CHECKPOINT_S, TruthRecord

EXIT_OK = 0  # done: duration reached, or a signal
EXIT_STRICT_TIMEOUT = 3  # strict lockstep timeout with on_timeout = "exit"
EXIT_NO_PEER = 4  # no autopilot within the connect timeout, or the ports are unavailable
EXIT_DIVERGED = 6  # MuJoCo's state went NaN/Inf/huge (and MuJoCo reset it): results invalid
EXIT_CRASHED = 7  # the vehicle crashed and on_crash is "exit"
#: Longest single wait [s]: bounds the reaction to a signal or a new connection.
_WAIT_SLICE_S = 0.05
#: Refused connections said in the log one by one (the rest only counted): no log flood.
_REFUSALS_LOGGED = 5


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
        curve = config.motor or MotorCurve.from_description(desc)  # the plant's own rotors
        self.plant = Plant(
            desc,
            disturbances=config.disturbances,
            timestep_s=config.physics_step_us * 1e-6,
            integrator=config.integrator,
            payload=config.payload,
            motor=curve,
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
        self.motors = RotorMotors(desc, curve)
        self.substeps = config.lockstep.frame_period_us // config.physics_step_us
        full_m = np.zeros((self.plant.model.nv, self.plant.model.nv))
        mujoco.mj_fullM(self.plant.model, self.plant.data, full_m)
        self.servos = ArmServos(
            HoldGains.from_inertia(
                np.diag(full_m)[6:], bandwidth_rad_s=config.hold_bandwidth_rad_s
            ),
            hold=config.stale_action is StaleAction.HOLD,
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
        self._last_frame = b""
        self.wall0_s = self.cpu0_s = math.nan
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
                self.recorder = open_recorder(cfg, self.plant.desc, health=self._health_series)
            return self._serve()
        finally:
            self._health(final=True)
            self._close()
            if self.record is not None:
                self.record.save(self.config.record_path, health_counters(self))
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
        self.wall0_s, self.cpu0_s = time.monotonic(), time.process_time()
        self._next_health = self.wall0_s + cfg.health_period_s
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
                self.record.save(self.config.record_path, health_counters(self))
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
        stale = self.watchdog.update(t_us)
        if self.watchdog.episodes > episodes:
            self._say(
                f"arm torque command stale at t={t_us * 1e-6:.3f} s "
                f"(older than {self.config.stale_after_us} us): {self.config.stale_action}"
            )
        tau = self.servos.torque_nm(
            stale=stale, q_rad=data.qpos[7:13], dq_rad_s=data.qvel[6:12], commanded_nm=self._tau
        )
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
    def arm_link_stats(self):
        """The torque_cmd stream's `bridge.zenoh_link.LinkStats`, closed or not."""
        from bridge.zenoh_link import link_stats

        return link_stats(self._link or self._closed_link)

    def _health(self, *, final: bool = False) -> None:
        if not math.isfinite(self.wall0_s):
            return
        self._say(("final " if final else "") + health_line(self))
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


def run_plant(config: PlantNodeConfig) -> int:
    """Run the plant process to completion; the exit code."""
    return PlantNode(config).run()
