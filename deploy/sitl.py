"""The SITL launcher (``amsitl sitl``): plant and controller as two supervised OS processes.

It starts ``amsitl plant`` (strict lockstep, ``--duration``, ``--record``) and
``amsitl controller`` (``--autostart``, ``--duration``, ``--log``), each in its
own session and process group, forwards their stderr, waits until the plant
reports the autopilot connected, and supervises:

* both exit 0 (the duration reached): the two records are merged into the
  in-process run's log (`deploy.scenario.RunLog`), and ``DIR/results.json``
  gets ``amsitl reproduce``'s layout for the one law (``{law: metrics,
  "scenario": {...}}``) plus ``health`` (both processes' counters) and
  ``sitl`` (lockstep, pace, wall time);
* a process exits non-zero, or the plant ends while the controller does not
  follow within a grace period, or nothing connects in time: a message naming
  the process and its exit code, everything stopped, exit code 1;
* SIGINT / SIGTERM: everything stopped, exit 128 + signal.

Stopping is SIGTERM to the child's process group, then SIGKILL after a grace
period, always in a ``finally``. Children also get PR_SET_PDEATHSIG (Linux),
so even a launcher killed with SIGKILL leaves no orphan.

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
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

EXIT_OK = 0
EXIT_CHILD_FAILED = 1
EXIT_CONFIG = 2
_POLL_S = 0.02
_STOP_GRACE_S = 3.0
#: Wall time the controller may take to follow a plant that ended normally [s].
_FOLLOW_GRACE_S = 5.0
PLANT_RECORD = "plant_record.npz"
CONTROLLER_LOG = "controller_log.npz"


class SitlConfigError(ValueError):
    """An impossible launcher setting."""


@dataclass(frozen=True)
class SitlConfig:
    """Settings of one SITL run.

    Attributes
    ----------
    law : adaptive | model_based | pid.
    duration_s : simulated time [s]; None = the helix's 60 s.
    out_dir : where results.json and the two records go.
    seed : the plant's noise seed.
    speed_factor : sim/wall pace of the plant; None = as fast as lockstep allows.
    instance : vehicle instance N (TCP 4560+N, Zenoh 7447+N).
    gains_path : the controller's gains TOML; None = the default.
    lockstep_timeout_s : the plant's strict-lockstep stall timeout [s].
    connect_timeout_s : wall time for the two to connect [s].
    python : interpreter for the children.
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
    python: str = sys.executable

    def __post_init__(self) -> None:
        from deploy.scenario import LAWS

        if self.law not in LAWS:
            raise SitlConfigError(f"law must be one of {LAWS}, got {self.law!r}")
        if self.duration_s is not None and not self.duration_s > 0.0:
            raise SitlConfigError(f"duration must be > 0 s, got {self.duration_s}")
        if self.speed_factor is not None and not self.speed_factor > 0.0:
            raise SitlConfigError(f"speed factor must be > 0, got {self.speed_factor}")
        if self.instance < 0:
            raise SitlConfigError(f"instance must be >= 0, got {self.instance}")

    @property
    def sim_duration_s(self) -> float:
        """The simulated duration [s] (the helix's when not given)."""
        from mission.trajectory import HELIX_DURATION_S, HELIX_HOVER_S

        if self.duration_s is not None:
            return self.duration_s
        return HELIX_DURATION_S + HELIX_HOVER_S

    def plant_command(self) -> list[str]:
        """The plant's command line."""
        cmd = [self.python, "-m", "deploy.cli", "plant", "--instance", str(self.instance)]
        cmd += ["--lockstep", "strict", "--duration", repr(self.sim_duration_s)]
        cmd += ["--seed", str(self.seed), "--timeout", repr(self.lockstep_timeout_s)]
        cmd += ["--connect-timeout", repr(self.connect_timeout_s)]
        cmd += ["--record", str(self.out_dir / PLANT_RECORD)]
        if self.speed_factor is not None:
            cmd += ["--speed-factor", repr(self.speed_factor)]
        return cmd

    def controller_command(self) -> list[str]:
        """The controller's command line."""
        cmd = [self.python, "-m", "deploy.cli", "controller", "--instance", str(self.instance)]
        cmd += ["--law", self.law, "--autostart", "--duration", repr(self.sim_duration_s)]
        cmd += ["--connect-timeout", repr(self.connect_timeout_s)]
        cmd += ["--joint-timeout", repr(self.lockstep_timeout_s)]  # the plant's stall bound
        cmd += ["--log", str(self.out_dir / CONTROLLER_LOG)]
        if self.gains_path is not None:
            cmd += ["--config", self.gains_path]
        return cmd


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


def start_child(name: str, cmd: list[str], *, cwd: Path) -> Child:
    """Start ``cmd`` in its own session (own process group), stderr piped."""
    proc = subprocess.Popen(
        cmd,
        cwd=cwd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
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


# ------------------------------------------------------------------ results


def merge_records(plant_path: Path, controller_path: Path, robot):
    """The run's `deploy.scenario.RunLog` from the plant's truth and the controller's log.

    One entry per control step; each is paired with the plant frame of the same
    time_usec (the truth at that instant and the controls applied over it).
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
    pids: list[int] = field(default_factory=list)


class Launcher:
    """Starts, supervises and stops the two processes of one run (see the module notes).

    Parameters
    ----------
    config : the run.
    log : where messages and the children's stderr go.
    """

    def __init__(self, config: SitlConfig, *, log: TextIO | None = None) -> None:
        self.config = config
        self.log = log or sys.stderr
        self.children: list[Child] = []
        self._signal: int | None = None

    def _say(self, text: str) -> None:
        print(f"amsitl sitl: {text}", file=self.log, flush=True)

    def request_stop(self, signum: int) -> None:
        """A signal asked us to stop (handler-safe)."""
        self._signal = signum

    def launch(self, *, on_start=None) -> SitlOutcome:
        """Run to completion; never leaves a child behind.

        ``on_start`` (tests) is called with the children once both are started.
        """
        cfg = self.config
        cfg.out_dir.mkdir(parents=True, exist_ok=True)
        for name in (PLANT_RECORD, CONTROLLER_LOG):
            with contextlib.suppress(FileNotFoundError):
                (cfg.out_dir / name).unlink()  # never merge a previous run's records
        repo = Path(__file__).resolve().parents[1]
        t0 = time.monotonic()
        outcome = SitlOutcome(code=EXIT_CHILD_FAILED)
        try:
            self.children = [
                start_child("plant", cfg.plant_command(), cwd=repo),
                start_child("controller", cfg.controller_command(), cwd=repo),
            ]
            outcome.pids = [c.pid for c in self.children]
            self._say(
                f"started the plant (pid {outcome.pids[0]}) and the controller "
                f"(pid {outcome.pids[1]}), instance {cfg.instance}, law {cfg.law}"
            )
            connected = threading.Event()
            for c in self.children:
                threading.Thread(
                    target=_forward, args=(c, self.log, connected), daemon=True
                ).start()
            if on_start is not None:
                on_start(self.children)
            outcome.code = self._supervise(connected, t0, outcome)
        finally:
            for c in self.children:
                c.stop()
        outcome.wall_s = time.monotonic() - t0
        if outcome.code == EXIT_OK:
            self._results(outcome)
        return outcome

    def _supervise(self, connected: threading.Event, t0: float, outcome: SitlOutcome) -> int:
        cfg = self.config
        plant, controller = self.children
        plant_done_at = ctrl_done_at = None
        announced = False
        while True:
            if self._signal is not None:
                name = signal.Signals(self._signal).name
                self._say(f"{name}: stopping the plant and the controller")
                return 128 + self._signal
            if connected.is_set() and not announced:
                announced = True
                outcome.connect_wall_s = time.monotonic() - t0
                self._say(f"plant and controller connected after {outcome.connect_wall_s:.2f} s")
            elif not announced and time.monotonic() - t0 > cfg.connect_timeout_s + 5.0:
                self._say(f"error: no connection within {cfg.connect_timeout_s} s")
                return EXIT_CHILD_FAILED
            codes = {c.name: c.proc.poll() for c in self.children}
            for c in self.children:
                code = codes[c.name]
                if code is not None and code != 0:
                    how = f" (killed by {signal.Signals(-code).name})" if code < 0 else ""
                    last = c.lines[-1] if c.lines else "none"
                    self._say(
                        f"error: the {c.name} (pid {c.pid}) exited with code {code}{how}; "
                        f"its last message: {last}"
                    )
                    return EXIT_CHILD_FAILED
            if codes["plant"] == 0 and codes["controller"] == 0:
                return EXIT_OK
            if codes["plant"] == 0 and plant_done_at is None:
                plant_done_at = time.monotonic()
            if plant_done_at is not None and time.monotonic() - plant_done_at > _FOLLOW_GRACE_S:
                self._say(
                    f"error: the controller (pid {controller.pid}) did not stop after the plant"
                )
                return EXIT_CHILD_FAILED
            if codes["controller"] == 0 and ctrl_done_at is None:
                ctrl_done_at = time.monotonic()  # the plant must follow (or time out, non-zero)
            follow_s = _FOLLOW_GRACE_S + cfg.lockstep_timeout_s
            if ctrl_done_at is not None and time.monotonic() - ctrl_done_at > follow_s:
                self._say(f"error: the plant (pid {plant.pid}) did not stop after the controller")
                return EXIT_CHILD_FAILED
            time.sleep(_POLL_S)

    def _results(self, outcome: SitlOutcome) -> None:
        from controller.model import RobotModel
        from deploy.scenario import metrics
        from plant.description import RobotDescription

        cfg = self.config
        log, health = merge_records(
            cfg.out_dir / PLANT_RECORD,
            cfg.out_dir / CONTROLLER_LOG,
            RobotModel(RobotDescription.load()),
        )
        m = metrics(log)
        m["ee_pos_err_max_m"] = float(np.max(log.ee_pos_err_m))  # as `amsitl reproduce` adds
        results = {
            cfg.law: m,  # the layout of `amsitl reproduce`'s results.json, one law
            "scenario": {"seed": cfg.seed, "duration_s": cfg.sim_duration_s},
            "health": health,
            "sitl": {
                "lockstep": "strict",
                "speed_factor": cfg.speed_factor,
                "instance": cfg.instance,
                "wall_s": outcome.wall_s,
            },
        }
        (cfg.out_dir / "results.json").write_text(json.dumps(results, indent=2) + "\n")
        outcome.results, outcome.log = results, log
        p = health["plant"]
        self._say(
            f"{cfg.law}: {p['sim_time_s']:.2f} s simulated in {p['wall_s']:.2f} s "
            f"({p['sim_wall_ratio']:.1f}x real time), {p['frames']} frames, "
            f"timeouts {p['timeouts']}, stale arm {p['stale_arm']}"
        )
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
