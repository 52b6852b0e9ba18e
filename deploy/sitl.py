"""The SITL launcher (``amsitl sitl``): start, supervise and stop its processes.

Its settings and the children's command lines are `deploy.sitl_config`; the records
merged into results.json are `deploy.sitl_results`.

By default it runs the whole chain, each child in its own session and process
group, their stderr forwarded:

* ``amsitl plant`` (strict lockstep, ``--record``),
* ``amsitl controller`` (``--log``; its start gate holds the plant at t = 0
  until the mission starts, see `controller.node`),
* ``amsitl mission fly helix ...`` (`mission.client`: MAVSDK uploads the
  mission, checks the download, arms, starts and waits for the figures), its
  stdout forwarded to ours.

The plant and the controller run for the mission's duration plus
`deploy.sitl_config.MISSION_TAIL_S` (the step at the mission's end must be flown for it to
complete). With ``--no-mission`` (``mode = "autostart"``) it is the two-process run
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
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from deploy.sitl_config import CONTROLLER_LOG, PLANT_RECORD, SitlConfig
from deploy.sitl_results import write_results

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
        ctrl = next((c for c in self.children if c.name == "controller"), None)
        write_results(cfg, outcome, ctrl.lines if ctrl else [], self._say)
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
