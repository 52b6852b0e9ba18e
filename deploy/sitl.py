"""The SITL launcher (``amsitl sitl``): plant, controller and mission client as processes.

By default it runs the whole chain, each child in its own session and process
group, their stderr forwarded:

* ``amsitl plant`` (strict lockstep, ``--record``),
* ``amsitl controller`` (``--log``; its start gate holds the plant at t = 0
  until the mission starts, see `controller.node`),
* ``amsitl mission fly helix ...`` (`mission.client`: MAVSDK uploads the
  mission, checks the download, arms, starts and waits for the figures), its
  stdout forwarded to ours.

The plant and the controller run for the mission's duration plus
``MISSION_TAIL_S`` (the step at the mission's end must be flown for it to
complete). With ``--no-mission`` (``mission = None``) it is the two-process run
of the earlier issue: the controller ``--autostart``s and flies the paper's helix
from t = 0 for ``--duration``, bit-identical to `deploy.scenario.run_in_process`
(tests/system/test_sitl.py).

Supervision: all children exit 0: the records are merged into the in-process
run's log (`deploy.scenario.RunLog`, over the mission's window), and
``DIR/results.json`` gets ``amsitl reproduce``'s layout for the one law
(``{law: metrics, "scenario": {...}}``) plus ``health`` (the processes'
counters), ``sitl`` (lockstep, wall times) and ``mission`` (the client's
figures and the wall time from launch to completion). A child exits non-zero,
one ends while another does not follow within a grace period, or nothing
connects in time: a message naming the process and its exit code, everything
stopped, exit code 1. SIGINT / SIGTERM: everything stopped, exit 128 + signal.
After a failure or a signal, ``results.json`` is still written from the records
(each checkpointed every second as the run goes) over the part that was flown,
with ``run.complete`` false and ``run.error`` saying why; a successful run's
``run.complete`` is true.

Stopping is SIGTERM to the child's process group, then SIGKILL after a grace
period, always in a ``finally``. Children also get PR_SET_PDEATHSIG (Linux),
so even a launcher killed with SIGKILL leaves no orphan.

Signing (``--signing-key``, ``--signing``): the controller's links are signed as
asked; with the API link ``required`` the launcher runs a re-signing
`bridge.link_proxy.LinkProxy` (its own thread, stopped with the children) between
the controller's API port and a free port the mission client listens on: MAVSDK
cannot sign, the proxy signs its frames with the key, so the vehicle reads only
signed frames on that link.

Rerun: one recording id for the run (`bridge.rerun_log.new_recording_id`);
``--rerun SPEC`` goes to the plant and the controller (`bridge.rerun_sink.
SinkSpec.for_process`: for ``save=PATH.rrd`` each writes ``PATH.plant.rrd`` /
``PATH.controller.rrd`` while the run goes and the launcher merges them into
``PATH.rrd`` when it ends, whether the run succeeded or not (the parts are
removed, or kept if the merge fails); for ``spawn`` / ``web`` the launcher opens
the viewer and the children connect to it). A relative PATH is taken from the
launcher's working directory. Default: ``save=DIR/run.rrd`` when headless,
``spawn`` with a display.

Where the truth comes from: the plant records, per frame, the true xi, the
controls it applied and the disturbance (`plant.node.TruthRecord`); the
controller records, per control step, its reference and status
(`controller.node.ControllerRecord`). Neither goes through MAVLink, so the
merged log is the in-process log to the last bit when the runs agree.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TextIO

import numpy as np

EXIT_OK = 0
EXIT_CHILD_FAILED = 1
EXIT_CONFIG = 2
_POLL_S = 0.02
_STOP_GRACE_S = 3.0
#: Wall time one process may take to follow another that ended normally [s].
_FOLLOW_GRACE_S = 5.0
# The plant's exit codes for its own faults (plant.node.EXIT_DIVERGED, EXIT_CRASHED; a test
# pins them), and how long a peer's failure waits for one (the plant writes its record first).
_PLANT_FAULTS = {6: "physics diverged", 7: "crashed"}
_ROOT_CAUSE_GRACE_S = 3.0
#: Simulated time flown after the mission's end [s]: its last step must be flown.
MISSION_TAIL_S = 0.5
PLANT_RECORD = "plant_record.npz"
CONTROLLER_LOG = "controller_log.npz"
DEFAULT_MISSION = ("helix",)


class SitlConfigError(ValueError):
    """An impossible launcher setting."""


@dataclass(frozen=True)
class SitlConfig:
    """Settings of one SITL run.

    Attributes
    ----------
    law : adaptive | model_based | pid.
    duration_s : simulated time [s] with ``mission = None``; None = the helix's 60 s.
        A mission lasts as long as it says.
    out_dir : where results.json, the records and the Rerun files go.
    seed : the plant's noise seed.
    speed_factor : sim/wall pace of the plant; None = as fast as lockstep allows.
    instance : vehicle instance N (TCP 4560+N, Zenoh 7447+N, MAVLink API 14540+N).
    gains_path : the controller's gains TOML; None = the default.
    lockstep_timeout_s : the plant's strict-lockstep stall timeout [s].
    connect_timeout_s : wall time for the processes to connect [s].
    mission : arguments of ``amsitl mission fly`` (``("helix", "--turns", "1")``,
        ``("path/waypoints.csv",)``); None = no mission client, the controller
        ``--autostart``s.
    start_timeout_s : with a mission, the plant's lockstep timeout while frame 0
        waits at the controller's start gate (``amsitl plant --start-timeout``) [s].
    gcs : ground-station mode (``amsitl sitl --gcs``, `deploy.sitl_gcs`): no mission
        client, the controller disarmed at its start gate for as long as the operator
        needs, ``duration_s`` None = until Ctrl-C, which is the run's normal end.
    api_port, gcs_port : the controller's MAVLink UDP ports; None = 14540 + N, 14550.
    rerun : Rerun sink spec; None = the default (module notes); "" = off.
    zenoh_config, zenoh_credentials : the controller's Zenoh files.
    plant_zenoh_config, plant_zenoh_credentials : the plant's.
    signing_key_file, signing : the controller's MAVLink signing key and modes (GCS,
        API; `controller.node.ControllerNodeConfig`). With the API link
        ``required`` the mission client (MAVSDK, which cannot sign) talks through a
        re-signing `bridge.link_proxy.LinkProxy` the launcher runs (module notes).
    failure_injection : start the controller with ``SYS_FAILURE_EN`` 1.
    integrator : the plant's MuJoCo integrator (`plant.mjcf.INTEGRATORS`).
    python : interpreter for the children.
    payload_kg, payload_offset_m : an unmodelled point mass on the last link, in the plant
        only (``amsitl plant --payload-kg --payload-offset``).
    """

    law: str = "adaptive"
    duration_s: float | None = None
    out_dir: Path = Path("sitl_out")
    seed: int = 0
    speed_factor: float | None = None
    instance: int = 0
    gains_path: str | None = None
    lockstep_timeout_s: float = 1.0
    connect_timeout_s: float = 30.0
    mission: tuple[str, ...] | None = DEFAULT_MISSION
    start_timeout_s: float = 60.0
    gcs: bool = False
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
    integrator: str = "implicit"  # plant.mjcf.DEFAULT_INTEGRATOR (a test pins the two equal)
    python: str = sys.executable
    payload_kg: float = 0.0
    payload_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    recording_id: str = field(default_factory=lambda: str(uuid.uuid4()))
    _mission_s: float = field(init=False, default=float("nan"), repr=False)

    def __post_init__(self) -> None:
        from deploy.scenario import LAWS

        if self.law not in LAWS:
            raise SitlConfigError(f"law must be one of {LAWS}, got {self.law!r}")
        from plant.mjcf import IntegratorError, check_integrator

        try:
            check_integrator(self.integrator)
        except IntegratorError as exc:
            raise SitlConfigError(str(exc)) from None
        if self.duration_s is not None and not self.duration_s > 0.0:
            raise SitlConfigError(f"duration must be > 0 s, got {self.duration_s}")
        if self.gcs and self.mission is not None:
            raise SitlConfigError(
                "--gcs flies what the ground station uploads: no mission client "
                "(write a mission file for the station with `amsitl mission export`)"
            )
        if self.mission is not None and self.duration_s is not None:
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
        from bridge.robot_description import DescriptionError
        from plant.mjcf import Payload

        try:
            Payload(self.payload_kg, self.payload_offset_m)
        except DescriptionError as exc:
            raise SitlConfigError(str(exc)) from None
        if not self.start_timeout_s > 0.0:
            raise SitlConfigError(f"start timeout must be > 0 s, got {self.start_timeout_s}")
        if self.rerun:
            from bridge.rerun_sink import RerunSinkError, parse_sink

            try:
                parse_sink(self.rerun)
            except RerunSinkError as exc:
                raise SitlConfigError(f"--rerun: {exc}") from None
        if self.mission is not None:
            object.__setattr__(self, "_mission_s", mission_duration_s(self.mission))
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
    def proxied(self) -> bool:
        """The mission client talks to the API link through the re-signing proxy."""
        return bool(self.signing) and self.signing[1] == "required" and self.mission is not None

    @property
    def mission_window_s(self) -> float:
        """Simulated time [s] the results cover: the mission's, or the fixed duration."""
        from mission.trajectory import HELIX_DURATION_S, HELIX_HOVER_S

        if self.mission is not None:
            return self._mission_s
        if self.duration_s is not None:
            return self.duration_s
        if self.gcs:
            return math.inf  # whatever the operator flies, until Ctrl-C
        return HELIX_DURATION_S + HELIX_HOVER_S

    @property
    def sim_duration_s(self) -> float:
        """The simulated duration of the plant and the controller [s]."""
        tail = MISSION_TAIL_S if self.mission is not None else 0.0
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
        elif self.mission is not None:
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
        cmd += ["--integrator", self.integrator]
        if self.payload_kg:
            cmd += ["--payload-kg", repr(self.payload_kg)]
            cmd += ["--payload-offset", *map(repr, self.payload_offset_m)]
        return cmd + self._rerun_args()

    def controller_command(self) -> list[str]:
        """The controller's command line."""
        cmd = [self.python, "-m", "deploy.cli", "controller", "--instance", str(self.instance)]
        cmd += ["--law", self.law, *self._duration_args()]
        if self.mission is None and not self.gcs:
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
        if self.gains_path is not None:
            cmd += ["--config", self.gains_path]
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
        if self.mission is None:
            return None
        url = f"udpin://127.0.0.1:{client_port or self.api_udp_port}"
        return [self.python, "-m", "deploy.cli", "mission", "fly", *self.mission, "--connect", url]


def mission_duration_s(args: tuple[str, ...]) -> float:
    """Mission time [s] of ``amsitl mission fly ARGS`` (built as the client builds it).

    Raises
    ------
    SitlConfigError
        If the arguments or the mission are invalid.
    """
    from deploy.cli import _mission_items, build_parser
    from mission.encoding import decode

    try:
        ns = build_parser().parse_args(["mission", "fly", *args])
    except SystemExit:
        raise SitlConfigError(f"bad mission arguments: {' '.join(args)}") from None
    try:
        return decode(_mission_items(ns)).duration_s
    except ValueError as exc:
        raise SitlConfigError(f"mission: {exc}") from None


# ------------------------------------------------------------ child processes


def free_instance(*, low: int = 100, high: int = 2000, host: str = "127.0.0.1") -> int:
    """An instance N whose TCP 4560+N and Zenoh 7447+N were both free a moment ago."""
    import random
    import socket

    for _ in range(200):
        n = random.randint(low, high)
        try:
            for port in (4560 + n, 7447 + n):
                with socket.socket() as s:
                    s.bind((host, port))
        except OSError:
            continue
        return n
    raise RuntimeError("no free instance")


_PR_SET_PDEATHSIG = 1


def _libc_prctl():
    """libc's prctl, looked up in the parent (the child must not import or allocate)."""
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux: the launcher's finally still stops them
        return None


_PRCTL = _libc_prctl()


def _die_with_parent() -> None:  # runs in the child between fork and exec
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class Child:
    """One supervised process and the lines of its stderr seen so far."""

    name: str
    proc: subprocess.Popen
    lines: list[str] = field(default_factory=list)

    @property
    def pid(self) -> int:
        """Its PID (= its process group id: it leads its own session)."""
        return self.proc.pid

    def stop(self, *, grace_s: float = _STOP_GRACE_S) -> None:
        """SIGTERM its process group, SIGKILL after ``grace_s``; reap it."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.pid, signal.SIGTERM)
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                pass
        with contextlib.suppress(ProcessLookupError):  # the group may outlive its leader
            os.killpg(self.pid, signal.SIGKILL)
        self.proc.wait()


def start_child(name: str, cmd: list[str], *, cwd: Path, stdout: bool = False) -> Child:
    """Start ``cmd`` in its own session (own process group), stderr (and stdout) piped."""
    proc = subprocess.Popen(
        cmd,
        cwd=cwd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE if stdout else subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        start_new_session=True,
        preexec_fn=_die_with_parent,  # only a prctl call between fork and exec
    )
    return Child(name, proc)


def _forward(child: Child, sink: TextIO, connected: threading.Event) -> None:
    for raw in child.proc.stderr:
        line = raw.decode(errors="replace").rstrip("\n")
        child.lines.append(line)
        if "autopilot connected" in line:
            connected.set()
        print(line, file=sink, flush=True)


def _forward_stdout(child: Child, sink: TextIO, out: list[tuple[float, str]]) -> None:
    """The mission client's results: to our stdout, each line with its wall time."""
    for raw in child.proc.stdout:
        line = raw.decode(errors="replace").rstrip("\n")
        out.append((time.monotonic(), line))
        print(line, file=sink, flush=True)


# ------------------------------------------------------------------ results


def merge_records(plant_path: Path, controller_path: Path, robot, *, t_end_s: float = math.inf):
    """The run's `deploy.scenario.RunLog` from the plant's truth and the controller's log.

    One entry per control step before ``t_end_s`` [s]; each is paired with the plant
    frame of the same time_usec (the truth at that instant and the controls applied
    over it).
    """
    from deploy.scenario import RunLog

    # dict(): an NpzFile reads its array from disk at every [] (quadratic in a loop)
    with np.load(plant_path) as f:
        plant = dict(f)
    with np.load(controller_path) as f:
        ctrl = dict(f)
    row_of = {int(t): i for i, t in enumerate(plant["t_us"])}
    log = RunLog()
    for j, t_us in enumerate(ctrl["t_us"]):
        i = row_of.get(int(t_us))
        if i is None:  # a step the plant did not simulate (the last frame's answer)
            continue
        if int(t_us) * 1e-6 >= t_end_s:  # the tail after a mission's end
            break
        log.record(
            robot,
            t_s=float(int(t_us) * 1e-6),
            ref_p_W_m=ctrl["ref_p_W_m"][j],
            ref_R_WE=ctrl["ref_R_WE"][j],
            xi_r=ctrl["xi_r"][j],
            delta_hat_norm=float(ctrl["delta_hat_norm"][j]),
            status=int(ctrl["status"][j]),
            saturated=bool(ctrl["saturated"][j]),
            xi_true=plant["xi"][i],
            applied=plant["applied"][i],
            disturbance_n=plant["disturbance_n"][i],
        )
    health = {
        "plant": json.loads(str(plant["health"])),
        "controller": json.loads(str(ctrl["counters"])),
    }
    return log, health


def tracking_lines(m: dict) -> list[str]:
    """The tracking figures of a results dict, one per line."""

    def cm(v):
        return "n/a" if v is None else f"{100.0 * v:.2f} cm"

    return [
        f"end-effector position error: peak after 20 s {cm(m['ee_pos_err_peak_after_20s_m'])}, "
        f"RMS {cm(m['ee_pos_err_rms_m'])}",
        f"end-effector orientation error RMS {m['ee_ori_err_rms_rad']:.4f} rad; "
        f"thrust {m['thrust_min_n']:.2f}..{m['thrust_max_n']:.2f} N; "
        f"saturated steps {m['saturated_steps']} of {m['control_steps']}",
    ]


# ----------------------------------------------------------------- launcher


@dataclass
class SitlOutcome:
    """What a launch produced: the exit code, results (None on failure), wall times [s]."""

    code: int
    results: dict | None = None
    log: object = None
    wall_s: float = 0.0
    connect_wall_s: float = float("nan")
    mission_wall_s: float = float("nan")  # launch to the client's "mission complete"
    pids: list[int] = field(default_factory=list)
    client_lines: list[tuple[float, str]] = field(default_factory=list)
    error: str | None = None  # why the run failed, as the launcher said it
    stopped_by: str | None = None  # --gcs: the signal that ended the run (its normal end)


class Launcher:
    """Starts, supervises and stops the processes of one run (see the module notes).

    Parameters
    ----------
    config : the run.
    log : where messages and the children's stderr go.
    out : where the mission client's stdout goes.
    """

    def __init__(
        self, config: SitlConfig, *, log: TextIO | None = None, out: TextIO | None = None
    ) -> None:
        self.config = config
        self.log = log or sys.stderr
        self.out = out or sys.stdout
        self.children: list[Child] = []
        self._signal: int | None = None
        self._viewer = None  # the launcher's Rerun stream for spawn / web

    def _say(self, text: str) -> None:
        print(f"amsitl sitl: {text}", file=self.log, flush=True)

    def request_stop(self, signum: int) -> None:
        """A signal asked us to stop (handler-safe)."""
        self._signal = signum

    def launch(self, *, on_start=None) -> SitlOutcome:
        """Run to completion; never leaves a child behind.

        ``on_start`` (tests) is called with the children once all are started.
        """
        cfg = self.config
        cfg.out_dir.mkdir(parents=True, exist_ok=True)
        for name in (PLANT_RECORD, CONTROLLER_LOG):
            with contextlib.suppress(FileNotFoundError):
                (cfg.out_dir / name).unlink()  # never merge a previous run's records
        repo = Path(__file__).resolve().parents[1]
        t0 = time.monotonic()
        outcome = SitlOutcome(code=EXIT_CHILD_FAILED)
        proxy = None
        try:
            self._open_viewer()
            if cfg.proxied:
                proxy = self._open_signing_proxy()
            self.children = [
                start_child("plant", cfg.plant_command(), cwd=repo),
                start_child("controller", cfg.controller_command(), cwd=repo),
            ]
            mission_cmd = cfg.mission_command(proxy.client_port if proxy else None)
            if mission_cmd is not None:
                self.children.append(
                    start_child("mission client", mission_cmd, cwd=repo, stdout=True)
                )
            outcome.pids = [c.pid for c in self.children]
            self._say(
                f"started the plant (pid {outcome.pids[0]}) and the controller "
                f"(pid {outcome.pids[1]})"
                + (f" and the mission client (pid {outcome.pids[2]})" if mission_cmd else "")
                + f", instance {cfg.instance}, law {cfg.law}"
            )
            connected = threading.Event()
            for c in self.children:
                threading.Thread(
                    target=_forward, args=(c, self.log, connected), daemon=True
                ).start()
                if c.proc.stdout is not None:
                    threading.Thread(
                        target=_forward_stdout, args=(c, self.out, outcome.client_lines),
                        daemon=True,
                    ).start()  # fmt: skip
            if on_start is not None:
                on_start(self.children)
            outcome.code = self._supervise(connected, t0, outcome)
        finally:
            for c in self.children:
                c.stop()
            if proxy is not None:
                proxy.stop()
            if self._viewer is not None:
                self._viewer.disconnect()
        outcome.wall_s = time.monotonic() - t0
        done = [t for t, line in outcome.client_lines if line.startswith("mission complete")]
        if done:
            outcome.mission_wall_s = done[0] - t0
        self._results(outcome)
        self._merge_recording()
        return outcome

    def _merge_recording(self) -> None:
        """``save=PATH``: the processes' shares into PATH, one recording (module notes)."""
        from bridge.rerun_sink import RerunSinkError, merge_recordings

        sink = self.config.rerun_sink()
        if sink is None or sink.kind != "save":
            return
        parts = [sink.for_process(role).path for role in ("plant", "controller")]
        parts = [p for p in parts if p.exists()]
        if not parts:
            return
        try:
            merge_recordings(parts, sink.path)
        except RerunSinkError as exc:
            self._say(f"warning: {exc}; the parts stay: {', '.join(map(str, parts))}")
            return
        for p in parts:
            p.unlink()
        self._say(f"wrote {sink.path} (Rerun: plant and controller, one recording)")

    def _open_signing_proxy(self):
        """The mission client's re-signing proxy on the API link (the launcher's thread)."""
        from bridge.link_proxy import LinkProxy
        from bridge.signing import load_key

        with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as s:
            s.bind(("127.0.0.1", 0))
            client_port = s.getsockname()[1]  # a free port for MAVSDK to listen on
        proxy = LinkProxy(
            vehicle_port=self.config.api_udp_port,
            client_port=client_port,
            sign_key=load_key(str(self.config.signing_key_file)),
        )
        proxy.start()
        self._say(f"API link signed: the mission client listens on {client_port}, re-signed")
        return proxy

    def _open_viewer(self) -> None:
        """For ``spawn`` / ``web`` the launcher opens the viewer; the children connect to it."""
        sink = self.config.rerun_sink()
        if sink is not None and sink.kind in ("spawn", "web"):
            from bridge.rerun_sink import open_stream

            self._viewer, address = open_stream(sink, recording_id=self.config.recording_id)
            if address:
                self._say(f"rerun web viewer: {address}")

    def _supervise(self, connected: threading.Event, t0: float, outcome: SitlOutcome) -> int:
        cfg = self.config
        first_done_at = None
        # Whoever ends first, the others follow within this (the controller lingers ~1 s
        # after a mission so that its last messages reach the client).
        follow_s = _FOLLOW_GRACE_S + cfg.lockstep_timeout_s + 1.0
        announced = False
        while True:
            if self._signal is not None:
                name = signal.Signals(self._signal).name
                if cfg.gcs:  # the operator's end of the run
                    outcome.stopped_by = name
                    self._say(f"{name}: the run ends; stopping the plant and the controller")
                    return EXIT_OK
                outcome.error = f"stopped by {name}"
                self._say(f"{name}: stopping the plant and the controller")
                return 128 + self._signal
            if connected.is_set() and not announced:
                announced = True
                outcome.connect_wall_s = time.monotonic() - t0
                self._say(f"plant and controller connected after {outcome.connect_wall_s:.2f} s")
                if cfg.gcs:
                    from deploy.sitl_gcs import GCS_PORT, banner

                    port = GCS_PORT if cfg.gcs_port is None else cfg.gcs_port
                    for text in banner(
                        gcs_port=port, api_port=cfg.api_udp_port, speed_factor=cfg.speed_factor
                    ):
                        self._say(text)
            elif not announced and time.monotonic() - t0 > cfg.connect_timeout_s + 5.0:
                outcome.error = f"no connection within {cfg.connect_timeout_s} s"
                self._say(f"error: {outcome.error}")
                return EXIT_CHILD_FAILED
            codes = {c.name: c.proc.poll() for c in self.children}
            for c in self.children:
                code = codes[c.name]
                if code is not None and code != 0:
                    c, code = self._root_cause(c, code)
                    how = f" (killed by {signal.Signals(-code).name})" if code < 0 else ""
                    if c.name == "plant" and code in _PLANT_FAULTS:
                        how += f" ({_PLANT_FAULTS[code]})"
                    errors = [x for x in c.lines if "error:" in x]
                    last = (errors or c.lines or ["none"])[-1]
                    outcome.error = (
                        f"the {c.name} (pid {c.pid}) exited with code {code}{how}; "
                        f"its last message: {last}"
                    )
                    self._say(f"error: {outcome.error}")
                    return EXIT_CHILD_FAILED
            if all(code == 0 for code in codes.values()):
                return EXIT_OK
            if first_done_at is None and any(code == 0 for code in codes.values()):
                first_done_at = time.monotonic()
            if first_done_at is not None and time.monotonic() - first_done_at > follow_s:
                late = [c for c in self.children if codes[c.name] is None]
                ended = [c.name for c in self.children if codes[c.name] == 0]
                for c in late:
                    outcome.error = (
                        f"the {c.name} (pid {c.pid}) did not stop after the "
                        f"{' and the '.join(ended)}"
                    )
                    self._say(f"error: {outcome.error}")
                return EXIT_CHILD_FAILED
            time.sleep(_POLL_S)

    def _root_cause(self, failed: Child, code: int) -> tuple[Child, int]:
        """The child to name for a failure, and its code: the plant if its physics diverged
        or it crashed (its own faults), which the controller, losing its peer, reports
        first while the plant still writes its record; else ``failed``."""
        plant = next(c for c in self.children if c.name == "plant")
        if failed is not plant:
            with contextlib.suppress(subprocess.TimeoutExpired):
                plant_code = plant.proc.wait(_ROOT_CAUSE_GRACE_S)
                if plant_code in _PLANT_FAULTS:
                    return plant, plant_code
        return failed, code

    def _results(self, outcome: SitlOutcome) -> None:
        """Write results.json from the records; after a failure, over what was flown."""
        from bridge.robot_description import RobotDescription
        from bridge.tracking_figures import parse_figures
        from controller.model import RobotModel
        from deploy.scenario import metrics

        cfg = self.config
        complete = outcome.code == EXIT_OK
        try:
            log, health = merge_records(
                cfg.out_dir / PLANT_RECORD,
                cfg.out_dir / CONTROLLER_LOG,
                RobotModel(RobotDescription.load()),
                t_end_s=cfg.mission_window_s,
            )
        except (OSError, ValueError, KeyError) as exc:
            if complete:
                raise
            self._say(f"no results.json: the records cannot be merged ({exc})")
            return
        if not log.t_s:
            if complete and not cfg.gcs:
                raise ValueError("the records of a complete run share no control step")
            self._say("no results.json: nothing was flown")
            return
        m = metrics(log)
        window, flown = cfg.mission_window_s, log.t_s[-1]
        results = {
            cfg.law: m,  # the layout of `amsitl reproduce`'s results.json, one law
            "run": {
                "complete": complete,
                "exit_code": outcome.code,
                "error": outcome.error,
                "flown_s": log.t_s[-1],
            },
            "scenario": {
                "seed": cfg.seed,
                "duration_s": window if math.isfinite(window) else flown,
            },
            "health": health,
            "sitl": {
                "lockstep": "strict",
                "speed_factor": cfg.speed_factor,
                "instance": cfg.instance,
                "wall_s": outcome.wall_s,
            },
        }
        if cfg.gcs:
            from deploy.sitl_gcs import missions_flown

            results["run"]["stopped_by"] = outcome.stopped_by
            ctrl = next((c for c in self.children if c.name == "controller"), None)
            results["missions"] = missions_flown(ctrl.lines if ctrl else [])
        if cfg.mission is not None:
            figures = None
            for _, line in outcome.client_lines:
                if line.startswith("figures: "):
                    figures = parse_figures(line.removeprefix("figures: "))
            results["scenario"]["mission"] = list(cfg.mission)
            results["mission"] = {
                "figures_from_vehicle": None if figures is None else vars(figures),
                "wall_s_to_completion": outcome.mission_wall_s,
            }
        (cfg.out_dir / "results.json").write_text(json.dumps(results, indent=2) + "\n")
        if not complete:
            self._say(
                f"wrote {cfg.out_dir / 'results.json'} over the {log.t_s[-1]:.2f} s flown "
                "before the failure (run.complete false)"
            )
            return
        outcome.results, outcome.log = results, log
        p = health["plant"]
        pace = (
            "the wall time includes the wait at the start gate"
            if cfg.gcs
            else f"{p['sim_wall_ratio']:.1f}x real time"
        )
        self._say(
            f"{cfg.law}: {p['sim_time_s']:.2f} s simulated in {p['wall_s']:.2f} s "
            f"({pace}), {p['frames']} frames, "
            f"timeouts {p['timeouts']}, stale arm {p['stale_arm']}"
        )
        if cfg.gcs:
            for k, flown in enumerate(results["missions"]):
                end = flown["complete_sim_t_s"]
                self._say(
                    f"mission {k + 1}: {flown['kind']}, {flown['duration_s']:.1f} s, "
                    + ("not completed" if end is None else f"completed at sim t={end:.3f} s")
                )
        if cfg.mission is not None:
            self._say(f"mission complete {outcome.mission_wall_s:.1f} s after launch")
        self._say("truth over the mission (plant record):")
        for line in tracking_lines(m):
            self._say(line)
        self._say(f"wrote {cfg.out_dir / 'results.json'}")


def run_sitl(config: SitlConfig) -> int:
    """``amsitl sitl``: one supervised run with signal handling; the exit code."""
    launcher = Launcher(config)
    previous = {
        sig: signal.signal(sig, lambda s, _f: launcher.request_stop(s))
        for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        return launcher.launch().code
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
