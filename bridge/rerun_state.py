"""The vehicle's state on the ``sim_time`` timeline: text logs and sampled series.

What a terminal shows as lines (a process's messages, every STATUSTEXT, mode
and arming changes, items reached, holds and failsafes with their reason) goes
to `TextLog` entities under ``events/``; what it shows as counters (the plant's
brakes, timeouts, stale arm, rejects; the controller's stale frames, invalid
poses, guard steps) and the commander's state (armed, mode, mission items)
go to scalar series under ``plots/health/`` and ``plots/vehicle/``, sampled
every ``period_s`` of simulated time by a `Probe` (a callable returning the
values). Like `bridge.rerun_log.RunRecorder`, which owns one `StateLog`,
everything is buffered and sent in columns at the recorder's flush, so the
per-frame cost is one comparison between samples and a tuple copy at a sample.

`status_changes` (pure) turns two commander snapshots into the lines of what
changed; `VehicleWatch` applies it on the controller's thread to the snapshots
the vehicle endpoint publishes, with the STATUSTEXTs the endpoint hands over
(`bridge.vehicle.VehicleEndpoint.on_note`, called on its own thread).
"""

from __future__ import annotations

import functools
import math
import queue
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

TIMELINE = "sim_time"

#: Text log entities (the blueprint's events panel shows ``events/**``).
EVENTS_STATUSTEXT = "events/statustext"
EVENTS_VEHICLE = "events/vehicle"  # the commander's state changes, in words
EVENTS_CONTROLLER = "events/controller"
EVENTS_PLANT = "events/plant"
#: Scalar series of the commander's state and of the processes' health counters.
VEHICLE_STATE = "plots/vehicle/state"
HEALTH_PLANT = "plots/health/plant"
HEALTH_CONTROLLER = "plots/health/controller"

#: The state series' names; mode: 0 none, then `bridge.vehicle_modes.FlightMode` order + 1.
VEHICLE_STATE_NAMES = ("armed", "mode", "mission_state", "items_reached", "failsafe")
#: Sampling period of the state and health series [s of simulated time].
SAMPLE_PERIOD_S = 0.01


def level_of_severity(severity: int) -> str:
    """Rerun's TextLog level of a MAV_SEVERITY (0 emergency .. 7 debug)."""
    if severity <= 2:
        return "CRITICAL"
    if severity == 3:
        return "ERROR"
    if severity == 4:
        return "WARN"
    return "DEBUG" if severity >= 7 else "INFO"


def level_of_text(text: str) -> str:
    """The level of a process's message line: ``error: ...`` ERROR, ``warning: ...`` WARN,
    the periodic ``health ...`` / ``final ...`` lines DEBUG, anything else INFO."""
    head = text.lstrip().lower()
    if head.startswith(("health", "final health", "final counters")):
        return "DEBUG"  # the periodic health lines: their counters are series
    if head.startswith("error"):
        return "ERROR"
    if head.startswith("warning"):
        return "WARN"
    return "INFO"


@dataclass
class Probe:
    """A scalar series sampled on simulated time.

    Attributes
    ----------
    entity : where the series go (one entity, one series per name).
    names : the series' names, in the order ``sample`` returns the values.
    sample : () -> the values now (numbers; bools count as 0/1).
    """

    entity: str
    names: tuple[str, ...]
    sample: Callable[[], Sequence[float]]
    t: list[float] = field(default_factory=list)
    rows: list[Sequence[float]] = field(default_factory=list)


class StateLog:
    """Buffered text lines and probes of one recording (see the module docstring).

    Parameters
    ----------
    rec : the recording stream the blocks are sent to.
    period_s : sampling period of the probes [s of simulated time].
    """

    def __init__(self, rec: rr.RecordingStream, *, period_s: float = SAMPLE_PERIOD_S) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.rec = rec
        self.period_s = float(period_s)
        self.probes: list[Probe] = []
        self.watches: list[Callable[[float], None]] = []
        self.last_t_s = 0.0
        self.next_sample_s = -math.inf
        self.pending = 0  # samples and lines buffered since the last flush
        self._text: dict[str, tuple[list[float], list[str], list[str]]] = {}

    def add_probe(
        self, entity: str, names: Sequence[str], sample: Callable[[], Sequence[float]]
    ) -> None:
        """Sample ``sample()`` every period from now on; the series are named (static)."""
        probe = Probe(entity, tuple(names), sample)
        self.probes.append(probe)
        self.rec.log(
            entity,
            rr.SeriesLines(names=list(probe.names), interpolation_mode="StepAfter"),
            static=True,
        )

    def add_watch(self, watch: Callable[[float], None]) -> None:
        """Call ``watch(t_s)`` at every sample, before the probes (e.g. a `VehicleWatch`)."""
        self.watches.append(watch)

    def text(self, t_s: float, entity: str, text: str, level: str = "INFO") -> None:
        """One line at simulated time ``t_s`` [s] on the TextLog ``entity``."""
        t, texts, levels = self._text.setdefault(entity, ([], [], []))
        t.append(float(t_s))
        texts.append(text)
        levels.append(level)
        self.pending += 1

    def sample(self, t_s: float, *, force: bool = False) -> None:
        """Sample the watches and probes if a period has passed since the last sample."""
        self.last_t_s = t_s
        if t_s < self.next_sample_s and not force:
            return
        self.next_sample_s = t_s + self.period_s - 1e-9  # frame times are rounded
        for watch in self.watches:
            watch(t_s)
        for p in self.probes:
            p.t.append(t_s)
            p.rows.append(tuple(p.sample()))
        self.pending += 1

    def flush(self) -> None:
        """Send what is buffered, one ``send_columns`` per entity (may raise: the caller guards)."""
        texts, self._text = self._text, {}
        self.pending = 0
        for entity, (t, lines, levels) in texts.items():
            self.rec.send_columns(
                entity,
                indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(t))],
                columns=rr.TextLog.columns(text=lines, level=levels),
            )
        for p in self.probes:
            if not p.t:
                continue
            t, v = np.asarray(p.t), np.asarray(p.rows, dtype=float).reshape(len(p.t), -1)
            p.t, p.rows = [], []
            self.rec.send_columns(
                p.entity,
                indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                columns=rr.Scalars.columns(scalars=v if v.shape[1] > 1 else v[:, 0]),
            )


# --------------------------------------------------------------------- the vehicle
@functools.cache
def mode_code(mode: Any) -> int:
    """The ``mode`` series' value: 0 for none, else the mode's place in its Enum + 1."""
    if mode is None:
        return 0
    return list(type(mode)).index(mode) + 1


def status_changes(before: Any | None, now: Any, *, reached: tuple[int, int] = (0, 0)) -> list:
    """What changed between two `bridge.vehicle_state.CommanderStatus` snapshots.

    Parameters
    ----------
    before : the previous snapshot, None for the first (only what is set is said).
    now : the current one.
    reached : (items reached before, items reached now) of the running mission.

    Returns
    -------
    [(text, level)] in the order: arming, mode, items, mission state, failsafe, links.
    """
    out: list[tuple[str, str]] = []
    armed0 = before.armed if before is not None else False
    if now.armed != armed0:
        out.append(("armed" if now.armed else "disarmed", "INFO"))
    mode0 = before.mode if before is not None else None
    if now.mode != mode0:
        name0 = "none" if mode0 is None else mode0.name
        out.append((f"mode {name0} -> {now.mode.name}", "INFO"))
    for seq in range(reached[0], reached[1]):
        out.append((f"mission item {seq} reached", "INFO"))
    state0 = before.mission_state if before is not None else None
    if now.mission_state != state0 and (before is not None or now.mission_state.value > 1):
        out.append((f"mission {now.mission_state.name.lower().replace('_', ' ')}", "INFO"))
    fs0 = before.failsafe if before is not None else ""
    if now.failsafe != fs0:
        if now.failsafe:
            out.append((f"failsafe: {now.failsafe}", "CRITICAL"))
        else:
            out.append((f"failsafe over ({fs0})", "WARN"))
    lost0 = set(before.links_lost) if before is not None else set()
    for role in sorted(set(now.links_lost) - lost0):
        out.append((f"{role} link lost", "WARN"))
    for role in sorted(lost0 - set(now.links_lost)):
        out.append((f"{role} link regained", "INFO"))
    return out


class VehicleWatch:
    """The commander's state and STATUSTEXTs into a `StateLog`, on the controller's thread.

    Parameters
    ----------
    log : the state log (its recorder's).
    status : () -> the endpoint's latest `CommanderStatus` (an immutable snapshot).
    reached : () -> items of the running mission reached so far.
    """

    def __init__(
        self, log: StateLog, *, status: Callable[[], Any], reached: Callable[[], int]
    ) -> None:
        self.log = log
        self._status = status
        self._reached = reached
        self._before = None
        self._reached_before = 0
        self._notes: queue.SimpleQueue = queue.SimpleQueue()
        log.add_watch(self)
        log.add_probe(VEHICLE_STATE, VEHICLE_STATE_NAMES, self.values)

    def on_note(self, note: Any) -> None:
        """A STATUSTEXT the endpoint sent (any thread): logged at the next sample."""
        self._notes.put(note)

    def __call__(self, t_s: float) -> None:
        while True:
            try:
                note = self._notes.get_nowait()
            except queue.Empty:
                break
            self.log.text(t_s, EVENTS_STATUSTEXT, note.text, level_of_severity(note.severity))
        now = self._status()
        reached = self._reached()
        if now is self._before and reached == self._reached_before:
            return
        changes = status_changes(self._before, now, reached=(self._reached_before, reached))
        for text, level in changes:
            self.log.text(t_s, EVENTS_VEHICLE, text, level)
        self._before, self._reached_before = now, max(reached, 0)

    def values(self) -> tuple[float, ...]:
        """armed, mode code, mission state, items reached, failsafe (0/1), as last seen."""
        s = self._before
        if s is None:
            return (0.0, 0.0, 0.0, 0.0, 0.0)
        return (
            float(s.armed),
            float(mode_code(s.mode)),
            float(s.mission_state.value),
            float(self._reached_before),
            float(bool(s.failsafe)),
        )
