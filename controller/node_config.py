"""Settings of the controller process (``amsitl controller``), checked at construction."""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridge.hil import BASE_PORT
from controller.gains_file import DEFAULT_PATH
from controller.laws import LAW_NAMES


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
        if self.law not in LAW_NAMES:
            raise ControllerConfigError(f"law must be one of {LAW_NAMES}, got {self.law!r}")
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
            from bridge.vehicle_link import VehicleConfigError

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
        from bridge.vehicle_config import API_PORT, GCS_PORT

        gcs = self.gcs_link or f"udpout:127.0.0.1:{GCS_PORT}"
        api = self.api_link or f"udpout:127.0.0.1:{API_PORT + self.instance}"
        return (gcs, api, *self.extra_links)

    def endpoint_config(self):
        """The vehicle endpoint's `bridge.vehicle_config.VehicleEndpointConfig`."""
        from bridge.vehicle_config import VehicleEndpointConfig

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
