"""The mission client (``amsitl mission fly``): upload, check, arm, start and watch with MAVSDK.

One run against a vehicle on ``--connect`` (default ``udpin://127.0.0.1:14540``,
PX4 SITL's API link; mavsdk's C++ core runs in this process):

1. connect: wait for the autopilot's heartbeat (``connect_timeout_s``);
2. upload the items with ``MissionRaw.upload_mission``; download them back and
   compare field for field (bit for bit: float32 params and z, int32 x, y);
3. arm, start (``start_mission``: DO_SET_MODE AUTO/MISSION), and show the
   progress (``mission_progress``, items reached) on stderr;
4. wait, within ``timeout_s`` of wall time, for the end of the mission and the
   controller's tracking-figures STATUSTEXT (`mission.figures.figures_text`),
   print them on stdout and exit 0.

Every refusal shows the vehicle's reason (the STATUSTEXTs it sent meanwhile).
The items travel as MAVSDK's ``MissionRaw`` item type (:func:`to_mavsdk`,
:func:`from_mavsdk`): the one mission module that imports mavsdk.

=====  ==============================================================
exit   meaning
=====  ==============================================================
0      mission flown, figures printed
2      bad input (arguments, waypoint file, a value that does not encode)
3      no vehicle on the link within the connect timeout
4      the vehicle refused the upload, the arming or the start
5      the downloaded mission differs from the uploaded one
6      the mission did not complete (or sent no figures) in time
7      the link was lost (no heartbeat) while flying
=====  ==============================================================

The pose-waypoint file (``amsitl mission fly FILE``) is CSV with this header,
then one row per waypoint (blank lines and ``#`` comments are skipped)::

    t_s,x_m,y_m,z_m,yaw_deg,pitch_deg,roll_deg
    0.0,1.25,0.0,1.51,180,-1.7,180

time since the mission start [s], end-effector position in the world frame
(x East, y North, z Up) [m], ZYX yaw, pitch, roll of the end-effector frame
[deg], as interpolated (not wrapped). Times must strictly increase; the
reference rests at every waypoint (`mission.trajectory.PoseWaypointTrajectory`).
"""

from __future__ import annotations

import csv
import math
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from bridge.mission_items import MissionItem
from mission.decoding import decode
from mission.encoding import EndEffectorMission
from mission.figures import TrackingFigures, figures_text, parse_figures
from mission.trajectory import PoseWaypointTrajectory, TrajectoryError

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_NO_VEHICLE = 3
EXIT_REFUSED = 4
EXIT_MISMATCH = 5
EXIT_TIMEOUT = 6
EXIT_LINK_LOST = 7
DEFAULT_URL = "udpin://127.0.0.1:14540"
WAYPOINT_COLUMNS = ("t_s", "x_m", "y_m", "z_m", "yaw_deg", "pitch_deg", "roll_deg")
#: Wall time to wait for the STATUSTEXT that explains a refusal [s].
_REASON_WAIT_S = 1.0
#: Wall time to wait for the figures once the progress says complete (and vice versa) [s].
_FIGURES_WAIT_S = 5.0
_POLL_S = 0.05


class MissionFileError(ValueError):
    """A pose-waypoint file that cannot be read as documented."""


def read_waypoint_file(path: str | Path) -> PoseWaypointTrajectory:
    """The trajectory of a pose-waypoint CSV file (format in the module notes).

    Raises
    ------
    MissionFileError
        If the file is missing, has another header, a short or non-numeric row, or
        waypoints the trajectory refuses (times not increasing, non-finite values).
    """
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise MissionFileError(f"{path}: {exc.strerror}") from None
    rows = [
        (n, line)
        for n, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not rows:
        raise MissionFileError(f"{path}: empty")
    header = tuple(h.strip() for h in next(csv.reader([rows[0][1]])))
    if header != WAYPOINT_COLUMNS:
        raise MissionFileError(
            f"{path}:{rows[0][0]}: header must be {','.join(WAYPOINT_COLUMNS)}, got {','.join(header)}"
        )
    waypoints = []
    for n, line in rows[1:]:
        cells = next(csv.reader([line]))
        try:
            values = [float(c) for c in cells]
        except ValueError:
            raise MissionFileError(f"{path}:{n}: not 7 numbers: {line.strip()!r}") from None
        if len(values) != len(WAYPOINT_COLUMNS):
            raise MissionFileError(f"{path}:{n}: {len(values)} values, expected 7")
        t, x, y, z, *angles = values
        waypoints.append((t, [x, y, z], np.radians(angles)))
    if not waypoints:
        raise MissionFileError(f"{path}: no waypoint rows")
    try:
        return PoseWaypointTrajectory(waypoints)
    except TrajectoryError as exc:
        raise MissionFileError(f"{path}: {exc}") from None


# ------------------------------------------------------------ MAVSDK's item type


def to_mavsdk(items: Sequence[MissionItem]) -> list[Any]:
    """``mavsdk.plugins.mission_raw.MissionItem`` list of ``items`` (for ``upload_mission``)."""
    from mavsdk.plugins.mission_raw import MissionItem as RawItem

    return [
        RawItem(
            seq=it.seq,
            frame=it.frame,
            command=it.command,
            current=it.current,
            autocontinue=it.autocontinue,
            param1=it.param1,
            param2=it.param2,
            param3=it.param3,
            param4=it.param4,
            x=it.x,
            y=it.y,
            z=it.z,
            mission_type=it.mission_type,
        )
        for it in items
    ]


def from_mavsdk(raw_items: Iterable[Any]) -> tuple[MissionItem, ...]:
    """Our items from MAVSDK ``MissionItem`` objects (e.g. from ``download_mission``)."""
    return tuple(
        MissionItem(
            seq=int(r.seq),
            command=int(r.command),
            frame=int(r.frame),
            param1=float(r.param1),
            param2=float(r.param2),
            param3=float(r.param3),
            param4=float(r.param4),
            x=int(r.x),
            y=int(r.y),
            z=float(r.z),
            current=int(r.current),
            autocontinue=int(r.autocontinue),
            mission_type=int(r.mission_type),
        )
        for r in raw_items
    )


# ------------------------------------------------------------------- the run


def first_difference(sent: tuple[MissionItem, ...], back: tuple[MissionItem, ...]) -> str | None:
    """Where two item lists differ ("item 3 param2: 0.5 != 0.25"), or None if identical."""
    if len(sent) != len(back):
        return f"{len(back)} items came back, {len(sent)} were sent"
    for a, b in zip(sent, back, strict=True):
        if not a.same_as(b):
            for name in a.__slots__:
                x, y = getattr(a, name), getattr(b, name)
                if x != y and not (isinstance(x, float) and math.isnan(x) and math.isnan(y)):
                    return f"item {a.seq} {name}: sent {x!r}, got {y!r}"
    return None


@dataclass(frozen=True)
class FlyOptions:
    """How one ``fly`` run talks to the vehicle.

    Attributes
    ----------
    url : MAVSDK connection URL.
    connect_timeout_s : wall time to find the autopilot [s].
    timeout_s : wall time from the start to the figures [s]; None = 3x the mission + 30 s.
    progress : draw the progress bar on stderr.
    """

    url: str = DEFAULT_URL
    connect_timeout_s: float = 15.0
    timeout_s: float | None = None
    progress: bool = True


class _Inbox:
    """STATUSTEXTs and mission progress from MAVSDK's callback thread."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.texts: list[str] = []
        self.progress: tuple[int, int] = (-1, -1)
        self.progress_changes = 0

    def on_text(self, status, _user_data=None) -> None:
        with self.lock:
            self.texts.append(str(status.text))

    def on_progress(self, p, _user_data=None) -> None:
        with self.lock:
            self.progress = (int(p.current), int(p.total))
            self.progress_changes += 1

    def texts_since(self, index: int, wait_s: float = 0.0) -> list[str]:
        deadline = time.monotonic() + wait_s
        while True:
            with self.lock:
                new = self.texts[index:]
            if new or time.monotonic() >= deadline:
                return new
            time.sleep(_POLL_S)


def _figures_since(inbox: _Inbox, index: int) -> TrackingFigures | None:
    for text in reversed(inbox.texts_since(index)):
        f = parse_figures(text)
        if f is not None:
            return f
    return None


class _Progress:
    """A one-line progress bar on a TTY, a line per change otherwise."""

    def __init__(self, sink: TextIO, enabled: bool) -> None:
        self.sink, self.enabled = sink, enabled
        self.tty = enabled and sink.isatty()
        self._last: tuple[int, int] | None = None

    def show(self, current: int, total: int, elapsed_s: float) -> None:
        if not self.enabled or total <= 0:
            return
        if not self.tty and (current, total) == self._last:
            return
        self._last = (current, total)
        done = max(0, min(current, total))
        bar = "#" * round(30 * done / total)
        line = f"mission [{bar:<30}] {done}/{total} items, {elapsed_s:5.1f} s"
        if self.tty:
            print("\r" + line, end="", file=self.sink, flush=True)
        else:
            print(line, file=self.sink, flush=True)

    def end(self) -> None:
        if self.tty and self._last is not None:
            print(file=self.sink, flush=True)


def fly(
    items: tuple[MissionItem, ...],
    options: FlyOptions = FlyOptions(),
    *,
    log: TextIO | None = None,
    out: TextIO | None = None,
) -> int:
    """Upload, verify, arm, start and watch one mission; the exit code (module notes)."""
    from mavsdk import ComponentType, Configuration, Mavsdk, log_subscribe, log_unsubscribe

    log, out = log or sys.stderr, out or sys.stdout
    mission = decode(items)  # what the vehicle will fly: its duration bounds the wait
    timeout_s = options.timeout_s or 3.0 * mission.duration_s + 30.0
    warnings: list[str] = []

    def keep_quiet(level, message, _file, _line) -> bool:
        if int(level) >= 2:  # WARN and ERROR: shown if the run fails
            warnings.append(str(message))
        return True  # MAVSDK's own console output would garble the progress bar

    log_subscribe(keep_quiet)
    core = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        code = _Run(core, mission, options, timeout_s, log, out).run()
        if code not in (EXIT_OK, EXIT_USAGE) and warnings:
            print(f"amsitl mission: last MAVSDK warning: {warnings[-1]}", file=log, flush=True)
        return code
    finally:
        core.destroy()
        log_unsubscribe()


class _Run:
    """One ``fly``: the steps of the module notes, each with its exit code."""

    def __init__(
        self, core, mission: EndEffectorMission, options: FlyOptions, timeout_s: float, log, out
    ) -> None:
        self.core, self.mission, self.options = core, mission, options
        self.timeout_s, self.log, self.out = timeout_s, log, out
        self.inbox = _Inbox()

    def say(self, text: str) -> None:
        print(f"amsitl mission: {text}", file=self.log, flush=True)

    def refused(self, what: str, exc: Exception, since: int) -> int:
        result = getattr(getattr(exc, "result", None), "name", str(exc))
        reasons = self.inbox.texts_since(since, _REASON_WAIT_S)
        why = "; ".join(reasons) if reasons else "no reason given"
        self.say(f"error: the vehicle refused the {what} ({result}): {why}")
        return EXIT_REFUSED

    def run(self) -> int:
        from mavsdk.plugins.action import Action, ActionError
        from mavsdk.plugins.mission_raw import MissionRaw, MissionRawError
        from mavsdk.plugins.telemetry import Telemetry

        opts, items = self.options, self.mission.items
        result = self.core.add_any_connection(opts.url)
        if getattr(result, "name", "SUCCESS") != "SUCCESS":
            self.say(f"error: cannot open {opts.url}: {result}")
            return EXIT_USAGE
        system = self.core.first_autopilot(opts.connect_timeout_s)
        if system is None:
            self.say(f"error: no vehicle on {opts.url} within {opts.connect_timeout_s:g} s")
            return EXIT_NO_VEHICLE
        self.system = system
        telemetry, mission_raw, action = Telemetry(system), MissionRaw(system), Action(system)
        telemetry.subscribe_status_text(self.inbox.on_text)
        mark = len(self.inbox.texts)
        t0 = time.monotonic()
        try:
            mission_raw.upload_mission(to_mavsdk(items))
        except MissionRawError as exc:
            return self.refused("mission upload", exc, mark)
        upload_s = time.monotonic() - t0
        back = from_mavsdk(mission_raw.download_mission())
        diff = first_difference(items, back)
        if diff is not None:
            self.say(f"error: the downloaded mission differs: {diff}")
            return EXIT_MISMATCH
        self.say(
            f"uploaded {len(items)} items in {upload_s:.2f} s; downloaded back identical "
            f"({self.mission.kind.name.lower()}, {self.mission.duration_s:.1f} s)"
        )
        mission_raw.subscribe_mission_progress(self.inbox.on_progress)
        # The vehicle may be up before its state is (the controller waits for its plant):
        # wait for SYS_STATUS to say armable; if it never does, the refusal says why.
        deadline = time.monotonic() + opts.connect_timeout_s
        while not telemetry.health().is_armable and time.monotonic() < deadline:
            time.sleep(_POLL_S)
        mark = len(self.inbox.texts)
        try:
            action.arm()
        except ActionError as exc:
            return self.refused("arming", exc, mark)
        mark = len(self.inbox.texts)
        started = time.monotonic()
        try:
            mission_raw.start_mission()
        except MissionRawError as exc:
            return self.refused("mission start", exc, mark)
        self.say("armed and started")
        return self.watch(started, mark)

    def watch(self, started: float, mark: int) -> int:
        """Progress until the figures arrive, the deadline passes or the link drops."""
        n = len(self.mission.items)
        bar = _Progress(self.log, self.options.progress)
        done_at = figures_at = None
        figures = None
        seen_running = False
        try:
            while True:
                now = time.monotonic()
                with self.inbox.lock:
                    current, total = self.inbox.progress
                # A stale "complete" of an earlier run must not end this one: the bar counts
                # only after the vehicle reported this run's progress below the total.
                seen_running = seen_running or (0 <= current < total)
                bar.show(current if seen_running else 0, n, now - started)
                if seen_running and current == total == n and done_at is None:
                    done_at = now
                if figures is None:
                    figures = _figures_since(self.inbox, mark)
                    figures_at = now if figures is not None else None
                if figures is not None and (done_at is not None or now - figures_at > 2.0):
                    break
                if done_at is not None and now - done_at > _FIGURES_WAIT_S:
                    bar.end()
                    self.say(
                        "error: the mission completed but the vehicle sent no tracking figures"
                    )
                    return EXIT_TIMEOUT
                if now - started > self.timeout_s:
                    bar.end()
                    self.say(
                        f"error: the mission did not complete within {self.timeout_s:.0f} s "
                        f"({max(current, 0)}/{n} items reached)"
                    )
                    return EXIT_TIMEOUT
                if not self.system.is_connected():
                    bar.end()
                    self.say(f"error: link lost (no heartbeat) at {max(current, 0)}/{n} items")
                    return EXIT_LINK_LOST
                time.sleep(_POLL_S)
        finally:
            bar.end()
        wall = time.monotonic() - started
        print(f"mission complete: {n}/{n} items in {wall:.1f} s of wall time", file=self.out)
        for line in figure_lines(figures):
            print(line, file=self.out)
        print(f"figures: {figures_text(figures)}", file=self.out)  # machine-readable
        self.out.flush()
        return EXIT_OK


def figure_lines(f: TrackingFigures) -> list[str]:
    """The figures as printed by ``amsitl mission fly``."""
    return [
        f"end-effector position error: peak {100 * f.pos_peak_m:.2f} cm, "
        f"RMS {100 * f.pos_rms_m:.2f} cm",
        f"end-effector orientation error: peak {f.ori_peak_rad:.3f} rad, "
        f"RMS {f.ori_rms_rad:.3f} rad",
        "(the controller's estimate; peak after 20 s of mission time when it lasts longer)",
    ]
