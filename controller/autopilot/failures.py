"""Failure injection: MAV_CMD_INJECT_FAILURE forwarded to the plant, its ACK relayed back.

MAV_CMD_INJECT_FAILURE (420) is what MAVSDK's failure plugin
(``drone.failure.inject(unit, type, instance)``) and PX4's ``failure`` shell
command send to the autopilot. PX4 applies it in its own simulated drivers; our
"hardware" is the plant, so the controller passes it on, as an autopilot
talking to a HIL simulator would:

1. the vehicle endpoint (`bridge.vehicle`, ``forward_commands``) hands the
   request over as a `bridge.vehicle_state.CommandRequest` instead of answering it;
2. `FailureForwarder.request` sends ``COMMAND_LONG(target 1:200, 420, param1-3
   copied, param4-7 = 0)`` on the plant's TCP link at once. The controller polls
   the endpoint's events before it answers a frame, so the command goes out
   *before* that frame's HIL_ACTUATOR_CONTROLS and the plant applies it from
   that frame's controls on (`plant.failures`): deterministic in strict lockstep;
3. the plant's COMMAND_ACK (command 420) comes back on the same link; the
   receive loop hands it to `FailureForwarder.on_ack`, which relays its result
   to the requester as the COMMAND_ACK of its command (and a STATUSTEXT);
4. no ACK within ``timeout_s`` (1 s of wall time, `poll`): FAILED to the requester.

Nothing here blocks: the request, the ACK and the timeout are three calls from
the controller's loop. The plant answers in order on one TCP stream, so ACKs
are matched to requests first in, first out; a request that timed out stays in
the queue (marked) until its late ACK arrives, so that ACK is not taken for the
next request's.

Every injection the plant ACCEPTED, on time or late, is also reported to
``applied`` (its params 1-3, and the rotor thrusts the plant produced for the
controls the controller had sent last when it forwarded it): the controller
learns of a failed motor as PX4's failure detector does from its ESC telemetry
in SITL, and its allocation can fly around it (`controller.allocation`,
``CA_FAILURE_MODE``). A motor the plant made STUCK keeps the thrust of the last
controls before the command (the command goes out before the frame's controls,
step 2), which are those thrusts: the allocation takes that thrust off the
demand and flies the rest with the other rotors. PX4 has no such case (its
detector sees a stuck ESC as healthy); ours holds the plant's thrust bit for bit
in strict lockstep.

PX4 refuses injection unless ``SYS_FAILURE_EN`` = 1; so does this vehicle, whose
parameter starts at 0, PX4's default (the controller's ``--failure-injection``
starts it at 1; the launcher and the tests that inject pass it), and can be set
at run time. Off,
every request is answered DENIED with a STATUSTEXT saying why. A client that
retries a command while the first one is in flight (MAVSDK resends after
0.5 s) is not forwarded twice: the pending ACK answers it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from bridge.mavlink_enums import CommandResult, FailureType, FailureUnit, Severity
from bridge.plant_commands import injection_result, plant_command
from bridge.vehicle_state import CommandRequest

#: Wall time to wait for the plant's COMMAND_ACK before answering FAILED [s].
ACK_TIMEOUT_S = 1.0
#: Requests kept waiting for an ACK (late ones included); more are refused TEMPORARILY_REJECTED.
MAX_PENDING = 16


def result_name(result: int) -> str:
    """MAV_RESULT as text (``"ACCEPTED"``; unknown values as their number)."""
    try:
        return CommandResult(result).name
    except ValueError:
        return str(result)


def describe(params: tuple[float, ...]) -> str:
    """``unit 101 type 1 instance 3`` for params 1-3 (non-integers as given)."""

    def show(x: float) -> str:
        return str(int(x)) if math.isfinite(x) and x == int(x) else repr(x)

    unit, kind, instance = params[0:3]
    return f"unit {show(unit)} type {show(kind)} instance {show(instance)}"


def motor_failures_after(
    held_n: Mapping[int, float], params: tuple[float, float, float], forces_n: Sequence[float]
) -> dict[int, float]:
    """The failed rotors (0-7) -> the thrust [N] each is held at, once an accepted injection applies.

    ``held_n``: the failed rotors before it; ``params``: its params 1-3; ``forces_n``
    (8,): the thrusts the plant produced over the last frame before it (those of the
    last answer, with the rotors failed then at their held thrusts), which the
    plant's STUCK keeps (`plant.failures`). Motor (unit 101) instance i = rotor
    i - 1, 0 = all: OFF holds it at 0 N, STUCK at that thrust, OK frees it; other
    units change nothing.
    """
    unit, kind, instance = (int(x) for x in params)
    out = dict(held_n)
    if unit != FailureUnit.SYSTEM_MOTOR:
        return out
    for i in range(8) if instance == 0 else [instance - 1]:
        if kind == FailureType.OFF:
            out[i] = 0.0
        elif kind == FailureType.STUCK:
            out[i] = float(forces_n[i])
        elif kind == FailureType.OK:
            out.pop(i, None)
    return out


@dataclass
class _Pending:
    """A request forwarded to the plant and not ACKed yet."""

    request: CommandRequest
    deadline_s: float
    forces_n: tuple[float, ...]  # the thrusts of the last answer when it was forwarded
    expired: bool = False  # answered FAILED already; its late ACK is only consumed


@dataclass
class ForwarderCounters:
    """Counters of failure injection (monotonic; part of the controller's counters)."""

    failure_requests: int = 0  # 420 received from clients
    failure_forwarded: int = 0  # sent to the plant
    failure_acks: int = 0  # ACKs from the plant relayed to a requester
    failure_timeouts: int = 0  # answered FAILED for want of an ACK
    failure_denied: int = 0  # refused by the controller (disabled, retries beyond MAX_PENDING)


class FailureForwarder:
    """Forwards MAV_CMD_INJECT_FAILURE to the plant and relays its ACK (module notes).

    Parameters
    ----------
    enabled : False answers every request DENIED (PX4's ``SYS_FAILURE_EN = 0``).
    send : puts a message on the plant link (never blocks for long: the shell's send).
    answer : ``(request, result)``: the COMMAND_ACK to the requester (`VehicleEndpoint.answer`).
    notify : ``(text, severity)``: a STATUSTEXT to every link (`VehicleEndpoint.notify`).
    say : a line for the controller's log.
    timeout_s : wall time for the plant's ACK [s].
    applied : ``(params 1-3, forces_n)`` of each injection the plant accepted, with
        the rotor forces given to its `request` (module notes).
    """

    def __init__(
        self,
        *,
        enabled: bool,
        send: Callable[[object], None],
        answer: Callable[[CommandRequest, int], None],
        notify: Callable[[str, int], None],
        say: Callable[[str], None],
        timeout_s: float = ACK_TIMEOUT_S,
        applied: Callable[[tuple[float, float, float], tuple[float, ...]], None] | None = None,
    ) -> None:
        self.enabled = enabled
        self._applied = applied
        self._send = send
        self._answer = answer
        self._notify = notify
        self._say = say
        self.timeout_s = timeout_s
        self._pending: deque[_Pending] = deque()
        self.counters = ForwarderCounters()

    @property
    def waiting(self) -> int:
        """Requests in flight (not answered yet)."""
        return sum(not p.expired for p in self._pending)

    def request(
        self, request: CommandRequest, *, now_s: float, t_sim_s: float, forces_n: Sequence[float]
    ) -> None:
        """A client's MAV_CMD_INJECT_FAILURE (a `bridge.vehicle_state.CommandRequest`).

        Forwarded at once (call it before answering the frame of ``t_sim_s``), or
        refused DENIED when injection is disabled. ``forces_n`` (8,) [N]: the rotor
        thrusts the plant produces for the controls sent last, handed back to ``applied``.
        """
        c = self.counters
        c.failure_requests += 1
        what = describe(request.params)
        peer = request.peer
        who = f"{peer.system_id}:{peer.component_id}"
        if not self.enabled:
            c.failure_denied += 1
            self._answer(request, CommandResult.DENIED)
            self._notify(
                "failure injection refused: disabled (SYS_FAILURE_EN 0)",
                Severity.WARNING,
            )
            self._say(f"failure injection {what} from {who}: DENIED (disabled)")
            return
        for p in self._pending:
            if not p.expired and p.request == request:
                return  # a retry of a request in flight: its ACK will answer both
        if len(self._pending) >= MAX_PENDING:
            c.failure_denied += 1
            self._answer(request, CommandResult.TEMPORARILY_REJECTED)
            self._say(f"failure injection {what} from {who}: too many in flight, rejected")
            return
        self._send(plant_command(request.params))
        c.failure_forwarded += 1
        self._pending.append(_Pending(request, now_s + self.timeout_s, tuple(forces_n)))
        self._say(f"failure injection {what} from {who}: forwarded at sim t={t_sim_s:.3f} s")

    def on_ack(self, msg) -> bool:
        """A message from the plant: True if it was an injection ACK (relayed or consumed)."""
        result = injection_result(msg)
        if result is None or not self._pending:
            return False
        p = self._pending.popleft()
        what = describe(p.request.params)
        if p.expired:
            self._say(f"failure injection {what}: late ACK {result_name(result)} (answered FAILED)")
            self._report_applied(p, result)
            return True
        self.counters.failure_acks += 1
        self._answer(p.request, result)
        severity = Severity.WARNING if result == CommandResult.ACCEPTED else Severity.NOTICE
        self._notify(f"failure injection {what}: {result_name(result)}", severity)
        self._say(f"failure injection {what}: plant answered {result_name(result)}")
        self._report_applied(p, result)
        return True

    def _report_applied(self, p: _Pending, result: int) -> None:
        if result == CommandResult.ACCEPTED and self._applied is not None:
            self._applied(tuple(float(x) for x in p.request.params[0:3]), p.forces_n)

    def poll(self, now_s: float) -> None:
        """Answer FAILED for requests whose ACK is overdue (call it every loop pass)."""
        for p in self._pending:
            if p.expired or now_s < p.deadline_s:
                continue
            p.expired = True
            self.counters.failure_timeouts += 1
            self._answer(p.request, CommandResult.FAILED)
            what = describe(p.request.params)
            self._notify(f"failure injection {what}: no answer from the plant", Severity.WARNING)
            self._say(f"failure injection {what}: no ACK within {self.timeout_s} s: FAILED")
