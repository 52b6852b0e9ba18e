"""The settings of one SITL run (`SitlConfig`) and the command lines of its processes.

What is flown is the run configuration (`deploy.run_config.RunConfig`, shared with
`amsitl reproduce` and `amsitl campaign`); the rest is how the launcher
(`deploy.sitl`) runs it: the mode, ports, timeouts, pace, Rerun, Zenoh and signing.
"""

from __future__ import annotations

import math
import sys
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path

from deploy.run_config import RunConfig, RunConfigError

#: Simulated time flown after the mission's end [s]: its last step must be flown.
MISSION_TAIL_S = 0.5
PLANT_RECORD = "plant_record.npz"
CONTROLLER_LOG = "controller_log.npz"
MODES = ("mission", "autostart", "gcs")


class SitlConfigError(ValueError):
    """An impossible launcher setting."""


@dataclass(frozen=True)
class SitlConfig:
    """Settings of one SITL run.

    Attributes
    ----------
    run : what is flown (`deploy.run_config.RunConfig`: law, gains, seed, payload,
        integrator, mission; ``scenario.duration_s`` only with ``mode`` autostart or gcs,
        None = the helix's 60 s, a mission lasting as long as it says). The processes
        take neither the in-process modelling switches nor the disturbance scalings:
        they are refused (`deploy.run_meta.Meta.commands`).
    mode : ``mission`` (default: the mission client flies ``run.mission``),
        ``autostart`` (``--no-mission``: no client, the controller ``--autostart``s the
        paper's helix) or ``gcs`` (``amsitl sitl --gcs``, `deploy.sitl_gcs`: no client,
        the controller disarmed at its start gate for as long as the operator needs,
        ``duration_s`` None = until Ctrl-C, which is the run's normal end).
    out_dir : where results.json, the records and the Rerun files go.
    speed_factor : sim/wall pace of the plant; None = as fast as lockstep allows.
    instance : vehicle instance N (TCP 4560+N, Zenoh 7447+N, MAVLink API 14540+N).
    lockstep_timeout_s : the plant's strict-lockstep stall timeout [s].
    connect_timeout_s : wall time for the processes to connect [s].
    start_timeout_s : with a mission, the plant's lockstep timeout while frame 0
        waits at the controller's start gate (``amsitl plant --start-timeout``) [s].
    api_port, gcs_port : the controller's MAVLink UDP ports; None = 14540 + N, 14550.
    rerun : Rerun sink spec; None = the default (module notes); "" = off.
    zenoh_config, zenoh_credentials : the controller's Zenoh files.
    plant_zenoh_config, plant_zenoh_credentials : the plant's.
    signing_key_file, signing : the controller's MAVLink signing key and modes (GCS,
        API; `controller.node.ControllerNodeConfig`). With the API link
        ``required`` the mission client (MAVSDK, which cannot sign) talks through a
        re-signing `bridge.link_proxy.LinkProxy` the launcher runs (module notes).
    failure_injection : start the controller with ``SYS_FAILURE_EN`` 1.
    python : interpreter for the children.
    """

    run: RunConfig = field(default_factory=RunConfig)
    mode: str = "mission"
    out_dir: Path = Path("sitl_out")
    speed_factor: float | None = None
    instance: int = 0
    lockstep_timeout_s: float = 1.0
    connect_timeout_s: float = 30.0
    start_timeout_s: float = 60.0
    api_port: int | None = None
    gcs_port: int | None = None
    rerun: str | None = None
    zenoh_config: str | None = None
    zenoh_credentials: str | None = None
    plant_zenoh_config: str | None = None
    plant_zenoh_credentials: str | None = None
    signing_key_file: str | None = None
    signing: tuple[str, ...] = ()
    failure_injection: bool = False
    python: str = sys.executable
    recording_id: str = field(default_factory=lambda: str(uuid.uuid4()))
    _mission_s: float = field(init=False, default=float("nan"), repr=False)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise SitlConfigError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        try:
            self.run.check_command("sitl")
        except RunConfigError as exc:
            raise SitlConfigError(str(exc)) from None
        if self.gcs and not self.run.mission.is_default:
            raise SitlConfigError(
                "--gcs flies what the ground station uploads: no mission client, no mission "
                "settings (--mission-file / --turns / --helix-duration / --hover, [mission]; "
                "write a mission file for the station with `amsitl mission export`)"
            )
        if self.mode == "autostart" and not self.run.mission.is_default:
            raise SitlConfigError(
                "--no-mission: the controller --autostarts the paper's helix; another mission "
                "(--mission-file / --turns / --helix-duration / --hover, [mission]) needs the "
                "mission client"
            )
        if self.has_mission and self.run.scenario.duration_s is not None:
            raise SitlConfigError(
                "--duration is for --no-mission: a mission lasts as long as it says "
                "(shorten the helix with --turns / --helix-duration / --hover)"
            )
        if self.gcs and self.speed_factor is None:
            object.__setattr__(self, "speed_factor", 1.0)  # a person flies it: real time
        if self.speed_factor is not None and not self.speed_factor > 0.0:
            raise SitlConfigError(f"speed factor must be > 0, got {self.speed_factor}")
        if self.instance < 0:
            raise SitlConfigError(f"instance must be >= 0, got {self.instance}")
        if not self.start_timeout_s > 0.0:
            raise SitlConfigError(f"start timeout must be > 0 s, got {self.start_timeout_s}")
        if self.rerun:
            from bridge.rerun_sink import RerunSinkError, parse_sink

            try:
                parse_sink(self.rerun)
            except RerunSinkError as exc:
                raise SitlConfigError(f"--rerun: {exc}") from None
        if self.has_mission:
            try:
                object.__setattr__(self, "_mission_s", self.run.mission.duration_s())
            except RunConfigError as exc:
                raise SitlConfigError(str(exc)) from None
        # The children run in the repository: a relative DIR is the launcher's.
        object.__setattr__(self, "out_dir", Path(self.out_dir).absolute())
        if len(self.signing) not in (0, 2) or (self.signing and self.signing_key_file is None):
            raise SitlConfigError("signing: one mode per link (GCS, API) and a key file")
        if self.signing_key_file is not None:
            from bridge.signing import SigningKeyError, load_key

            try:
                load_key(self.signing_key_file)
            except SigningKeyError as exc:
                raise SitlConfigError(str(exc)) from None

    @property
    def gcs(self) -> bool:
        """Ground-station mode (``amsitl sitl --gcs``)."""
        return self.mode == "gcs"

    @property
    def has_mission(self) -> bool:
        """The mission client flies ``run.mission``."""
        return self.mode == "mission"

    @property
    def law(self) -> str:
        """The controller's law."""
        return self.run.controller.law

    @property
    def seed(self) -> int:
        """The plant's noise seed."""
        return self.run.scenario.seed

    @property
    def mission_args(self) -> tuple[str, ...] | None:
        """The arguments of ``amsitl mission fly`` (None without the client); a waypoint
        file's path absolute (the client runs in the repository)."""
        if not self.has_mission:
            return None
        args = self.run.mission.client_args()
        if self.run.mission.waypoints is not None:
            args = (str(Path(args[0]).absolute()), *args[1:])
        return args

    @property
    def proxied(self) -> bool:
        """The mission client talks to the API link through the re-signing proxy."""
        return bool(self.signing) and self.signing[1] == "required" and self.has_mission

    @property
    def mission_window_s(self) -> float:
        """Simulated time [s] the results cover: the mission's, or the fixed duration."""
        from mission.trajectory import HELIX_DURATION_S, HELIX_HOVER_S

        if self.has_mission:
            return self._mission_s
        if self.run.scenario.duration_s is not None:
            return self.run.scenario.duration_s
        if self.gcs:
            return math.inf  # whatever the operator flies, until Ctrl-C
        return HELIX_DURATION_S + HELIX_HOVER_S

    @property
    def sim_duration_s(self) -> float:
        """The simulated duration of the plant and the controller [s]."""
        tail = MISSION_TAIL_S if self.has_mission else 0.0
        return self.mission_window_s + tail

    @property
    def api_udp_port(self) -> int:
        """The controller's API (MAVSDK) port."""
        return 14540 + self.instance if self.api_port is None else self.api_port

    def rerun_sink(self):
        """The parsed sink of the run, or None when off."""
        from bridge.rerun_sink import default_sink, parse_sink

        if self.rerun == "":
            return None
        sink = (
            default_sink(self.out_dir / "run.rrd") if self.rerun is None else parse_sink(self.rerun)
        )
        if sink.path is not None:  # the children run elsewhere (the repository)
            sink = replace(sink, path=sink.path.absolute())
        return sink

    def _rerun_args(self) -> list[str]:
        # The spec as is: each child derives its own sink from it (`SinkSpec.for_process`).
        sink = self.rerun_sink()
        if sink is None:
            return []
        return ["--rerun", str(sink), "--recording-id", self.recording_id]

    def plant_command(self) -> list[str]:
        """The plant's command line."""
        # With a mission, frame 0 waits at the controller's start gate for the client's
        # connect, upload, download, arm and start: the plant's start timeout covers that,
        # and every later stall gets the ordinary lockstep timeout.
        cmd = [self.python, "-m", "deploy.cli", "plant", "--instance", str(self.instance)]
        cmd += ["--lockstep", "strict", *self._duration_args()]
        cmd += ["--seed", str(self.seed), "--timeout", repr(self.lockstep_timeout_s)]
        if self.gcs:
            start_s = 0.0  # no limit: the operator arms and starts when ready
        elif self.has_mission:
            start_s = self.start_timeout_s
        else:
            start_s = self.lockstep_timeout_s  # --autostart answers at once
        cmd += ["--start-timeout", repr(start_s)]
        cmd += ["--connect-timeout", repr(self.connect_timeout_s)]
        cmd += ["--record", str(self.out_dir / PLANT_RECORD)]
        if self.speed_factor is not None:
            cmd += ["--speed-factor", repr(self.speed_factor)]
        if self.plant_zenoh_config:
            cmd += ["--zenoh-config", self.plant_zenoh_config]
        if self.plant_zenoh_credentials:
            cmd += ["--zenoh-credentials", self.plant_zenoh_credentials]
        plant = self.run.plant
        cmd += ["--integrator", plant.integrator]
        if plant.payload_kg:
            cmd += ["--payload-kg", repr(plant.payload_kg)]
            cmd += ["--payload-offset", *map(repr, plant.payload_offset_m)]
        return cmd + self._rerun_args()

    def controller_command(self) -> list[str]:
        """The controller's command line."""
        cmd = [self.python, "-m", "deploy.cli", "controller", "--instance", str(self.instance)]
        cmd += ["--law", self.law, *self._duration_args()]
        if self.mode == "autostart":
            cmd += ["--autostart"]
        cmd += ["--connect-timeout", repr(self.connect_timeout_s)]
        # the plant's stall bound, for its joint states and its frames
        cmd += ["--joint-timeout", repr(self.lockstep_timeout_s)]
        frame_period_s = 0.005 / (self.speed_factor or math.inf)  # paced: frames this far apart
        cmd += ["--frame-timeout", repr(max(self.lockstep_timeout_s, 2.0 * frame_period_s))]
        cmd += ["--log", str(self.out_dir / CONTROLLER_LOG)]
        cmd += ["--api-link", f"udpout:127.0.0.1:{self.api_udp_port}"]
        if self.gcs_port is not None:
            cmd += ["--gcs-link", f"udpout:127.0.0.1:{self.gcs_port}"]
        if self.run.controller.gains is not None:
            cmd += ["--config", self.run.controller.gains]
        if self.zenoh_config:
            cmd += ["--zenoh-config", self.zenoh_config]
        if self.zenoh_credentials:
            cmd += ["--zenoh-credentials", self.zenoh_credentials]
        if self.signing:
            cmd += ["--signing-key", str(self.signing_key_file)]
            cmd += ["--signing", ",".join(self.signing)]
        if self.failure_injection:
            cmd += ["--failure-injection"]
        return cmd + self._rerun_args()

    def _duration_args(self) -> list[str]:
        s = self.sim_duration_s
        return [] if math.isinf(s) else ["--duration", repr(s)]

    def mission_command(self, client_port: int | None = None) -> list[str] | None:
        """The mission client's command line (None without a mission).

        ``client_port``: the re-signing proxy's client side, when `proxied`.
        """
        args = self.mission_args
        if args is None:
            return None
        url = f"udpin://127.0.0.1:{client_port or self.api_udp_port}"
        return [self.python, "-m", "deploy.cli", "mission", "fly", *args, "--connect", url]
