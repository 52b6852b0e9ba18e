"""Lockstep of the plant with its autopilot, and the arm-command watchdog: pure state machines.

No sockets and no clocks: the plant shell feeds events (a frame was sent at
simulated time t and wall time w, actuators or torques answering t arrived)
and asks :meth:`Lockstep.poll` with the wall time now whether it may simulate
the next frame. The answer is a :class:`Decision`: ``STEP``, ``WAIT`` until a
wall time (for I/O or for pacing) or ``TIMEOUT`` (reported once per stall).

Two modes (ARCHITECTURE.md, "PX4 simulator protocol"):

``strict``
    Frame k+1 is simulated only after the rotor commands *and* (unless
    ``require_torques`` is off) the arm torques answering frame k arrived
    (``time_usec >= t_k``). A stall longer than ``timeout_s`` of wall time is
    a ``TIMEOUT``; the shell then exits with an error, or, with
    ``on_timeout = "failsafe"``, the machine goes *degraded* (paced free run,
    the shell applies failsafe controls) until a frame is fully answered.
    Unpaced (as fast as the answers come) unless a speed factor is given.
``px4``
    Paced by wall clock times the speed factor. Every frame sent counts as
    unanswered; *every* HIL_ACTUATOR_CONTROLS resets the count to zero. Once
    more than ``max_unanswered`` frames are unanswered the brake holds the
    next frame (``WAIT``) until an answer arrives or ``timeout_s`` passes
    (``TIMEOUT``, then free run). The brake is disarmed until the first
    actuator message of a peer (PX4 boots only after the first HIL_SENSOR
    and is silent until its control chain runs) and again after a timeout
    or a :meth:`Lockstep.reset` (new connection), so it never blocks from
    the first frame.

Pacing follows a wall-clock target advanced by ``frame_period / speed_factor``
per frame; when the plant falls behind by more than ``max_lag_s`` the target is
re-anchored (lost time is dropped, not caught up at full speed).

:class:`ArmWatchdog` judges the arm torque command on *simulated* time: older
than ``max_age_us`` it is stale, and the plant applies the failsafe action
until a fresh command arrives; each stale episode is counted once.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field


class LockstepConfigError(ValueError):
    """An impossible lockstep or watchdog setting."""


class Mode(enum.StrEnum):
    """Lockstep mode of the plant."""

    STRICT = "strict"
    PX4 = "px4"


class OnTimeout(enum.StrEnum):
    """What a strict-mode stall leads to."""

    EXIT = "exit"  # the shell stops with an error
    FAILSAFE = "failsafe"  # degraded free run with failsafe controls


class Action(enum.Enum):
    """Answer of :meth:`Lockstep.poll`."""

    STEP = "step"  # simulate and send the next frame now
    WAIT = "wait"  # wait for I/O (or pace) until ``Decision.until_s``, then poll again
    TIMEOUT = "timeout"  # a stall exceeded the timeout (reported once; poll again)


class Reason(enum.StrEnum):
    """Why a decision was taken (what a ``WAIT`` waits for)."""

    READY = "ready"
    PACE = "pace"
    ACTUATORS = "actuators"
    TORQUES = "torques"
    ANSWERS = "answers"  # both actuators and torques missing
    BRAKE = "brake"
    STALL = "stall"


@dataclass(frozen=True)
class Decision:
    """What the plant may do now; ``until_s`` is the wall time [s] a ``WAIT`` lasts to."""

    action: Action
    reason: Reason
    until_s: float = math.nan


@dataclass(frozen=True)
class LockstepConfig:
    """Lockstep settings.

    Attributes
    ----------
    mode : strict or px4.
    frame_period_us : simulated time between frames [us] (5000: 200 Hz).
    speed_factor : simulated / wall time target; None or inf = unpaced (strict
        only; px4 mode needs a finite factor).
    timeout_s : wall-clock limit of a stall (strict) or a brake (px4) [s].
    start_timeout_s : strict mode: wall-clock limit for the first answer of a run
        (frame 0), which a controller may hold back until it is armed and told to fly;
        None = ``timeout_s``; ``math.inf`` = wait as long as it takes (nothing is lost
        at t = 0: no simulated time passes while frame 0 waits).
    max_unanswered : px4 mode: frames without an actuator message before the brake.
    require_torques : strict mode: also wait for the arm torques.
    on_timeout : strict mode: exit or failsafe.
    max_lag_s : pacing lag [s] beyond which the wall-clock target is re-anchored.
    """

    mode: Mode = Mode.STRICT
    frame_period_us: int = 5000
    speed_factor: float | None = None
    timeout_s: float = 1.0
    start_timeout_s: float | None = None
    max_unanswered: int = 10
    require_torques: bool = True
    on_timeout: OnTimeout = OnTimeout.EXIT
    max_lag_s: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", Mode(self.mode))
        object.__setattr__(self, "on_timeout", OnTimeout(self.on_timeout))
        if self.frame_period_us <= 0:
            raise LockstepConfigError(f"frame_period_us must be > 0, got {self.frame_period_us}")
        if self.speed_factor is not None and not self.speed_factor > 0.0:
            raise LockstepConfigError(f"speed_factor must be > 0, got {self.speed_factor}")
        if self.mode is Mode.PX4 and not math.isfinite(self.speed_factor or math.inf):
            raise LockstepConfigError("px4 mode is paced: give a finite speed_factor")
        if not (math.isfinite(self.timeout_s) and self.timeout_s > 0.0):
            raise LockstepConfigError(f"timeout_s must be finite and > 0, got {self.timeout_s}")
        if self.start_timeout_s is not None and not self.start_timeout_s > 0.0:
            raise LockstepConfigError(f"start_timeout_s must be > 0, got {self.start_timeout_s}")
        if self.max_unanswered < 1:
            raise LockstepConfigError(f"max_unanswered must be >= 1, got {self.max_unanswered}")
        if not self.max_lag_s >= 0.0:
            raise LockstepConfigError(f"max_lag_s must be >= 0, got {self.max_lag_s}")

    @property
    def wall_period_s(self) -> float:
        """Wall time per frame when paced [s]; 0 when unpaced."""
        if self.speed_factor is None or math.isinf(self.speed_factor):
            return 0.0
        return self.frame_period_us * 1e-6 / self.speed_factor


@dataclass
class LockstepStats:
    """Counters of a :class:`Lockstep` (monotonic, except ``unanswered``)."""

    frames: int = 0  # frames sent
    answers: int = 0  # actuator messages received
    torque_answers: int = 0  # arm torque messages received
    brakes: int = 0  # px4 mode: times the brake engaged
    timeouts: int = 0  # stalls (strict) or brakes (px4) that ran out of time
    unanswered: int = 0  # px4 mode: frames since the last actuator message
    max_unanswered_seen: int = 0
    sim_time_us: int = 0  # time of the last frame sent


@dataclass
class _FrameState:
    t_us: int = -1  # time of the last frame sent (-1: none yet)
    sent_wall_s: float = math.nan
    actuators_t_us: int = -1  # newest time_usec answered by each stream
    torques_t_us: int = -1
    next_wall_s: float = -math.inf  # pacing target of the next frame


class Lockstep:
    """The lockstep state machine (see the module notes for the semantics).

    Parameters
    ----------
    config : the settings.
    """

    def __init__(self, config: LockstepConfig | None = None) -> None:
        self.config = config or LockstepConfig()
        self.stats = LockstepStats()
        self._f = _FrameState()
        self._peer_answered = False  # px4: brake armed (an actuator message since reset)
        self._brake_since_s = math.nan
        self._stall_reported = False
        self.degraded = False  # after a timeout, until answered again

    # ---------------------------------------------------------------- events
    def reset(self) -> None:
        """A new autopilot connection: forget what the previous peer answered."""
        self._f.actuators_t_us = self._f.torques_t_us = -1
        self._peer_answered = False
        self._brake_since_s = math.nan
        self.stats.unanswered = 0

    def frame_sent(self, *, t_us: int, wall_s: float) -> None:
        """The frame of simulated time ``t_us`` [us] was sent at wall time ``wall_s`` [s]."""
        f, cfg = self._f, self.config
        if t_us <= f.t_us:
            raise LockstepConfigError(f"frame time {t_us} us not after {f.t_us} us")
        f.t_us, f.sent_wall_s = t_us, wall_s
        if wall_s - f.next_wall_s > cfg.max_lag_s:
            f.next_wall_s = wall_s  # first frame, or too far behind: re-anchor
        f.next_wall_s += cfg.wall_period_s
        self._stall_reported = False
        self._brake_since_s = math.nan
        s = self.stats
        s.frames += 1
        s.sim_time_us = t_us
        s.unanswered += 1
        s.max_unanswered_seen = max(s.max_unanswered_seen, s.unanswered)

    def actuators_received(self, t_us: int) -> None:
        """A HIL_ACTUATOR_CONTROLS with ``time_usec = t_us`` arrived (any, valid or not)."""
        self.stats.answers += 1
        self.stats.unanswered = 0  # on every path that receives one (ARCHITECTURE.md)
        self._peer_answered = True
        self._f.actuators_t_us = max(self._f.actuators_t_us, t_us)
        self._leave_degraded()

    def torques_received(self, t_us: int) -> None:
        """Arm torques answering the frame ``t_us`` [us] arrived."""
        self.stats.torque_answers += 1
        self._f.torques_t_us = max(self._f.torques_t_us, t_us)
        self._leave_degraded()

    # ---------------------------------------------------------------- query
    @property
    def answered(self) -> bool:
        """True when the last frame sent has every answer strict mode needs."""
        f = self._f
        return f.actuators_t_us >= f.t_us and (
            not self.config.require_torques or f.torques_t_us >= f.t_us
        )

    def missing(self) -> Reason:
        """What the last frame still lacks (strict mode): actuators, torques, both or READY."""
        f = self._f
        need_act = f.actuators_t_us < f.t_us
        need_tau = self.config.require_torques and f.torques_t_us < f.t_us
        if need_act and need_tau:
            return Reason.ANSWERS
        if need_act:
            return Reason.ACTUATORS
        return Reason.TORQUES if need_tau else Reason.READY

    def poll(self, wall_s: float) -> Decision:
        """May the next frame be simulated at wall time ``wall_s`` [s]?"""
        if self._f.t_us < 0:
            return Decision(Action.STEP, Reason.READY)  # nothing sent yet: nothing to wait for
        if self.config.mode is Mode.STRICT:
            return self._poll_strict(wall_s)
        return self._poll_px4(wall_s)

    # ------------------------------------------------------------- internals
    def _leave_degraded(self) -> None:
        if self.degraded and (self.config.mode is Mode.PX4 or self.answered):
            self.degraded = False

    def _pace(self, wall_s: float, *, fallback_period_s: float = 0.0) -> Decision:
        target = self._f.next_wall_s
        if fallback_period_s and not self.config.wall_period_s:
            target = self._f.sent_wall_s + fallback_period_s
        if wall_s < target:
            return Decision(Action.WAIT, Reason.PACE, target)
        return Decision(Action.STEP, Reason.READY)

    def _timeout(self) -> Decision:
        self._stall_reported = True
        self.stats.timeouts += 1
        self.degraded = True
        return Decision(Action.TIMEOUT, Reason.STALL)

    def _poll_strict(self, wall_s: float) -> Decision:
        if self.answered:
            return self._pace(wall_s)
        if self.degraded:
            # failsafe free run: at least real time when unpaced
            return self._pace(wall_s, fallback_period_s=self.config.frame_period_us * 1e-6)
        limit = self.config.timeout_s
        if self.stats.frames == 1 and self.config.start_timeout_s is not None:
            limit = self.config.start_timeout_s  # frame 0 of the run: the start gate's wait
        deadline = self._f.sent_wall_s + limit
        if wall_s >= deadline and not self._stall_reported:
            return self._timeout()
        return Decision(Action.WAIT, self.missing(), deadline)

    def _poll_px4(self, wall_s: float) -> Decision:
        paced = self._pace(wall_s)
        if paced.action is Action.WAIT:
            return paced
        s = self.stats
        if not self._peer_answered or s.unanswered <= self.config.max_unanswered:
            return paced
        if math.isnan(self._brake_since_s):
            self._brake_since_s = wall_s
            s.brakes += 1
        deadline = self._brake_since_s + self.config.timeout_s
        if wall_s >= deadline:
            self._peer_answered = False  # peer silent: free run until it answers again
            self._brake_since_s = math.nan
            return self._timeout()
        return Decision(Action.WAIT, Reason.BRAKE, deadline)


# --------------------------------------------------------------------- watchdog


class StaleAction(enum.StrEnum):
    """What the plant does with a stale arm command."""

    HOLD = "hold"  # joint damping towards the pose reached when it went stale
    LIMP = "limp"  # zero torque


@dataclass
class ArmWatchdog:
    """Freshness of the arm torque command on simulated time.

    Parameters
    ----------
    max_age_us : a command answering a frame older than this [us] is stale.

    Attributes
    ----------
    stale : True while the current command is stale (or there is none).
    episodes : stale episodes so far (a transition fresh -> stale counts one;
        the start, before any command, counts none).
    """

    max_age_us: int = 20_000
    stale: bool = True
    episodes: int = 0
    _cmd_t_us: int = field(default=-1, repr=False)
    _ever_fresh: bool = field(default=False, repr=False)

    def __post_init__(self) -> None:
        if self.max_age_us < 0:
            raise LockstepConfigError(f"max_age_us must be >= 0, got {self.max_age_us}")

    def command_received(self, t_us: int) -> None:
        """A torque command answering frame ``t_us`` [us] arrived."""
        self._cmd_t_us = max(self._cmd_t_us, t_us)

    def update(self, now_us: int) -> bool:
        """Judge the command at simulated time ``now_us`` [us]; True when it is stale.

        Returns
        -------
        bool
            True while stale; a fresh -> stale transition increments ``episodes``.
        """
        stale = self._cmd_t_us < 0 or now_us - self._cmd_t_us > self.max_age_us
        if stale and not self.stale and self._ever_fresh:
            self.episodes += 1
        self._ever_fresh |= not stale
        self.stale = stale
        return stale
