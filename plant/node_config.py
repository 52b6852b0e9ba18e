"""Settings of the plant process (``amsitl plant``): `PlantNodeConfig`, checked when built."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from bridge.hil import BASE_PORT
from bridge.lockstep import LockstepConfig, StaleAction
from plant.disturbances import DisturbanceConfig
from plant.guards import CrashConfig
from plant.hil_port import HELLO_TIMEOUT_S
from plant.mjcf import DEFAULT_INTEGRATOR, IntegratorError, Payload, check_integrator
from plant.motor import HOLD_BANDWIDTH_RAD_S, MotorCurve
from plant.physics import MeasurementNoise
from plant.sensors import SensorConfig


class PlantConfigError(ValueError):
    """An impossible plant-process setting."""


class OnCrash(enum.StrEnum):
    """What a detected crash leads to."""

    CONTINUE = "continue"  # report it once (stderr, health), keep simulating
    EXIT = "exit"  # report it and stop with plant.node.EXIT_CRASHED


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
    crash : what counts as a crash (`plant.guards.CrashConfig`).
    on_crash : continue (report only) or exit with `plant.node.EXIT_CRASHED`.
    integrator : MuJoCo integrator (`plant.mjcf.INTEGRATORS`).
    payload : an unmodelled point mass on the last link (`plant.mjcf.Payload`); None: none.
    motor : the rotors' curve (`plant.motor.MotorCurve`, ``[motor]`` of the config file);
        None: the robot description's rotor constants, which the controller uses too.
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
    motor: MotorCurve | None = None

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
