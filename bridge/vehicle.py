"""The vehicle MAVLink endpoint: what ground stations and MAVSDK talk to.

One component (MAVLink 2, system 1, component 1 by default) on several UDP links,
as PX4 SITL has them: the ground station on ``udpout:127.0.0.1:14550`` and the
API/offboard link on ``udpout:127.0.0.1:14540 + instance`` (MAVSDK connects with
``udpin://127.0.0.1:14540``); ``udpin:HOST:PORT`` links listen and answer the last
sender instead. The protocol logic lives in pure state machines, this shell only
moves bytes and time:

* the commander it is given (`bridge.vehicle_autopilot.Autopilot`, the autopilot's
  `controller.autopilot.commander`) -- arming, modes, mission progress, failsafes,
* `bridge.mission_protocol` -- mission upload/download/clear, atomic, validated,
* `bridge.params` -- the parameter protocol on a table with units and bounds,
* `bridge.vehicle_telemetry` -- HEARTBEAT, telemetry streams and their rates,
* `bridge.vehicle_signing` -- MAVLink 2 signing per link.

Embedding in the controller process (narrow interface, never blocks the caller)::

    endpoint = make_vehicle_endpoint(VehicleEndpointConfig.for_instance(0),  # controller.
                                     controller_config=config, desc=desc)   # autopilot.endpoint
    endpoint.start()                      # its own thread: sockets, timers, telemetry
    ...
    endpoint.publish(VehicleState(...))   # each control step (latest wins)
    for event in endpoint.poll_events():  # ArmEvent, MissionStartEvent, HoldEvent,
        ...                               # ParamEvent, MissionAcceptedEvent, ...
    status = endpoint.status()            # armed, mode, mission, mission_state, home,
                                          # failsafe, links_lost
    endpoint.stop()

Every command's parameters are checked first, as MAVLink's common.xml and PX4
define them (`bridge.command_checks`): a malformed one is DENIED with a STATUSTEXT
saying which parameter and why, counted in ``commands_malformed``, and never acted on.

Commands the controller answers itself (MAV_CMD_INJECT_FAILURE, forwarded to the
plant): :meth:`VehicleEndpoint.forward` them; each one received becomes a
`CommandRequest` event and gets no COMMAND_ACK from the endpoint. The controller
answers it later with :meth:`VehicleEndpoint.answer` (thread-safe; the ACK goes out
at the next pass, on the requester's link, to the requester).

``step(now_s)`` does one non-blocking pass instead of the thread, for a caller that
polls from its own loop (or a test with a fake clock).

Security: MAVLink 2 signing per link (`bridge.signing`, `bridge.vehicle_signing`):
``signing_key_file`` holds the vehicle's key, ``signing`` gives each link ``off``,
``optional`` or ``required``. Links that are not ``off`` sign every frame they send.
On a ``required`` link a frame that is unsigned, wrongly signed or replayed is
dropped before anything reads it (no reply, no effect, not even link liveness); on
an ``optional`` link unsigned frames pass too (signed ones must still verify and be
fresh). SETUP_SIGNING changes the key only while disarmed and only when it is
itself signed with the current key (any link), so the first key comes from the key
file, never over the air; an all-zero key (signing off) is refused too.

Link loss: the commander watches each link's peer
(from its first MAV_TYPE_GCS HEARTBEAT on, as PX4); ``link_roles`` says which links
are ground stations' (loss time ``COM_DL_LOSS_T``, fed by GCS heartbeats only) and
which are API links (``COM_OF_LOSS_T``, fed by any message), and a role is lost
when all its watched links are silent.
Its HoldEvent / LandEvent carry the failsafe's ``reason``. MAVSDK sends only
a 1 Hz HEARTBEAT when idle, too seldom for a 1 s loss time, so on API links whose loss
time is under 3 s the endpoint sends a PING request every ``ping_interval_s``;
MAVSDK (and PX4) answer it, and the answer keeps the link alive. The endpoint
answers PING requests itself, as PX4 does.
"""

from __future__ import annotations

import math
import queue
import select
import threading
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from bridge.command_checks import check_command, command_name
from bridge.mission_items import Validator
from bridge.mission_protocol import MissionProtocol
from bridge.params import ParamStore, on_param_read, on_param_set, param_value
from bridge.signing import Verdict
from bridge.vehicle_autopilot import Autopilot, LinkRole
from bridge.vehicle_config import VehicleEndpointConfig
from bridge.vehicle_link import UdpLink
from bridge.vehicle_signing import DROP_COUNTERS, EndpointSigning
from bridge.vehicle_state import (
    CommanderStatus,
    CommandRequest,
    MissionAcceptedEvent,
    MissionClearedEvent,
    Note,
    Outgoing,
    Peer,
    VehicleEvent,
    VehicleState,
    statustext_messages,
)
from bridge.vehicle_telemetry import (
    STREAMS,
    TELEMETRY_COMMANDS,
    TelemetryContext,
    TelemetryScheduler,
    telemetry_command,
)

#: Links whose loss time is shorter than this are probed with PING (see the module docstring).
PROBE_BELOW_S = 3.0
_MISSION_MESSAGES = frozenset(
    "MISSION_COUNT MISSION_ITEM_INT MISSION_ITEM MISSION_REQUEST_LIST MISSION_REQUEST_INT "
    "MISSION_REQUEST MISSION_CLEAR_ALL MISSION_ACK".split()
)


class VehicleEndpoint:
    """The vehicle side of MAVLink for the running controller (see the module docstring).

    Parameters
    ----------
    config : identity, links and timing.
    params : the parameter table (`controller.autopilot.parameters.vehicle_param_store`).
    validator : decodes and validates an uploaded item list (`mission.validation.
        mission_validator`).
    commander : the autopilot's decisions (`bridge.vehicle_autopilot.Autopilot`;
        `controller.autopilot.endpoint.vehicle_endpoint` builds the endpoint with one).
    clock : monotonic time [s] for the thread, :meth:`publish` and link loss.
    wall_clock : Unix time [s], for signing timestamps only.

    Raises
    ------
    VehicleConfigError
        For a bad link URL or an unreadable or malformed signing key file.
    """

    def __init__(
        self,
        config: VehicleEndpointConfig,
        *,
        params: ParamStore,
        validator: Validator,
        commander: Autopilot,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.params = params
        self._clock = clock
        self._wall_clock = wall_clock
        self._boot_s = clock()
        self.counters: dict[str, int] = {
            "rx": 0,
            "commands": 0,
            "commands_malformed": 0,
            "ignored": 0,
            "errors": 0,
            "signing_unsigned": 0,
            "signing_bad": 0,
            "signing_replay": 0,
            "setup_signing_refused": 0,
        }
        self.signing = EndpointSigning(config, wall_clock=wall_clock, counters=self.counters)
        self._roles = config.roles()
        self.commander = commander
        self.missions = MissionProtocol(
            validate=validator,
            item_timeout_s=config.mission_item_timeout_s,
            retries=config.mission_retries,
            max_items=config.max_mission_items,
        )
        self.links = [
            UdpLink(
                url,
                system_id=config.system_id,
                component_id=config.component_id,
                key=self.signing.key if self.signing.gate.signs(i) else None,
                link_id=i,
                ticks=self.signing.ticks,
            )
            for i, url in enumerate(config.links)
        ]
        self._has_failsafe = bool(commander.link_roles)
        self._schedulers = [TelemetryScheduler() for _ in self.links]
        self._events: queue.SimpleQueue[VehicleEvent] = queue.SimpleQueue()
        # STATUSTEXTs and deferred COMMAND_ACKs from the controller's thread.
        self._notes: queue.SimpleQueue[Note | Outgoing] = queue.SimpleQueue()
        self._state_lock = threading.Lock()
        self._pending: tuple[VehicleState, float] | None = None
        self._status = self.commander.status()
        self._progress = (0, self.commander.mission_state)
        self._chunk_id = 0
        self._last_note: tuple[Note | None, float] = (None, -math.inf)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.on_event: Callable[[VehicleEvent], None] | None = None
        #: Called with every STATUSTEXT `Note` sent, on the endpoint's thread (Rerun's log).
        self.on_note: Callable[[Note], None] | None = None
        #: Commands answered by the controller (`CommandRequest`), not by the endpoint.
        self.forward_commands: frozenset[int] = frozenset()  # see `forward`
        self.last_error = ""
        self._next_probe_s = -math.inf
        self._ping_seq = 0

    # ------------------------------------------------------ controller interface

    def publish(self, state: VehicleState) -> None:
        """Hand over the latest vehicle state (thread-safe, never waits on the endpoint)."""
        with self._state_lock:
            self._pending = (state, self._clock())

    def poll_events(self) -> list[VehicleEvent]:
        """Every event since the last call, oldest first (thread-safe, non-blocking)."""
        out = []
        while True:
            try:
                out.append(self._events.get_nowait())
            except queue.Empty:
                return out

    def status(self) -> CommanderStatus:
        """Armed, mode, mission and home as of the last step (an immutable snapshot)."""
        return self._status

    def link_counters(self) -> dict[str, int]:
        """The endpoint's counters, flat, for a health line or results.json (thread-safe read).

        ``vehicle_<counter>`` for the totals of ``counters`` and, per link (by its
        name, e.g. ``GCS``, ``API``), ``vehicle_<name>_rx`` (frames decoded),
        ``_garbage_bytes``, ``_bad_crc``, ``_bad_frames``, ``_unknown_id`` (the
        malformed input, `bridge.hil.DecoderStats`), ``_signing_unsigned``,
        ``_signing_bad``, ``_signing_replay`` (frames the signing check dropped) and
        ``_tx_errors`` (datagrams the socket refused).
        """
        out = {f"vehicle_{k}": v for k, v in list(self.counters.items())}
        names = self.config.names()
        for i, link in enumerate(self.links):
            pre, st = f"vehicle_{names[i]}_", link.decoder.stats
            out[pre + "rx"] = st.frames
            for name in ("garbage_bytes", "bad_crc", "bad_frames", "unknown_id"):
                out[pre + name] = getattr(st, name)
            dropped = self.signing.gate.dropped_by_link[i]
            for verdict, counter in DROP_COUNTERS.items():
                out[pre + counter] = dropped[verdict]
            out[pre + "tx_errors"] = link.tx_errors
        return out

    def notify(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """Send a STATUSTEXT from the controller (e.g. a failsafe) on every link."""
        self._notes.put(Note(text, severity))

    def forward(self, *commands: int) -> None:
        """Hand ``commands`` (MAV_CMD ids) to the controller as `CommandRequest` events.

        Call before :meth:`start`; each one received then gets no COMMAND_ACK from the
        endpoint until the controller's :meth:`answer`.
        """
        self.forward_commands = self.forward_commands | frozenset(commands)

    def answer(self, request: CommandRequest, result: int) -> None:
        """COMMAND_ACK ``result`` for a `CommandRequest` (thread-safe, sent at the next pass)."""
        self._notes.put(Outgoing(_ack(request.command, result, request.peer), to=request.peer))

    # --------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Run :meth:`step` in a daemon thread until :meth:`stop`."""
        if self._thread is not None:
            raise RuntimeError("the endpoint is already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="vehicle-endpoint", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread (if any) and close the sockets; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        for link in self.links:
            link.close()

    def __enter__(self) -> VehicleEndpoint:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        socks = [link.sock for link in self.links]
        while not self._stop.is_set():
            self.step()
            wait = max(0.0, min(0.02, self._next_due_s() - self._clock()))
            try:
                select.select(socks, [], [], wait)
            except (OSError, ValueError):  # sockets closed under us by stop()
                return

    # ---------------------------------------------------------------- one pass

    def step(self, now_s: float | None = None) -> None:
        """Receive, dispatch, run timers and telemetry once; never blocks on I/O."""
        now = self._clock() if now_s is None else now_s
        with self._state_lock:
            pending, self._pending = self._pending, None
        if pending is not None:
            self._emit(self.commander.on_state(pending[0], pending[1]))
        while True:
            try:
                self._emit([self._notes.get_nowait()])
            except queue.Empty:
                break
        for i, link in enumerate(self.links):
            for msg in link.receive():
                self.counters["rx"] += 1
                if self._own(msg):
                    self.counters["ignored"] += 1  # our own frames echoed back
                    continue
                accepted, verdict = self.signing.admit(msg, i)
                if not accepted:
                    continue
                try:
                    gcs = msg.get_type() == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS
                    self._emit(self.commander.link_heard(i, now, gcs_heartbeat=gcs))
                    self._dispatch(msg, i, now, verdict)
                except Exception as exc:  # one bad message must not stop the vehicle
                    self.counters["errors"] += 1
                    self.last_error = f"{msg.get_type()}: {exc!r}"
        self._emit(self.commander.tick(now))
        self._emit(self.signing.warnings(now))
        self._probe(now)
        self._emit(self.missions.poll(now))
        self._status = self.commander.status()
        progress = (self.commander.reached, self.commander.mission_state)
        ctx = self._context(now)
        if progress != self._progress:  # PX4 sends MISSION_CURRENT on every change too
            self._progress = progress
            for link in self.links:
                link.send(STREAMS[mavlink.MAVLINK_MSG_ID_MISSION_CURRENT][0](ctx))
        for link, sched in zip(self.links, self._schedulers, strict=True):
            msgs = []
            for msg_id in sched.due(now):
                msgs += STREAMS[msg_id][0](ctx)
            link.send(msgs)

    def _next_due_s(self) -> float:
        due = min((s.next_due_s() for s in self._schedulers), default=math.inf)
        return min(due, self._next_probe_s)

    def _own(self, msg: mavlink.MAVLink_message) -> bool:
        return msg.get_srcSystem() == self.config.system_id and (
            msg.get_srcComponent() == self.config.component_id
        )

    def _probe(self, now: float) -> None:
        """PING request on links with a short loss time (their peers answer it)."""
        if not self._has_failsafe or now < self._next_probe_s:
            return
        self._next_probe_s = now + self.config.ping_interval_s
        for link, role in zip(self.links, self._roles, strict=True):
            if role is LinkRole.GCS:
                continue  # only GCS heartbeats keep a GCS link alive: a PING answer would not
            if 0.0 < self.commander.loss_time_s(role) < PROBE_BELOW_S:
                self._ping_seq = (self._ping_seq + 1) % 2**32
                t_us = int((now - self._boot_s) * 1e6)
                link.send([mavlink.MAVLink_ping_message(t_us, self._ping_seq, 0, 0)])

    def _context(self, now: float) -> TelemetryContext:
        c = self.commander
        problem = c.state_problem(now)
        return TelemetryContext(
            time_boot_ms=int((now - self._boot_s) * 1000.0),
            state=c.state,
            state_ok=problem is None,
            armable=problem is None and not c.armed,
            status=self._status,
            reached=c.reached,
            origin=self.config.origin,
        )

    # ----------------------------------------------------------------- dispatch

    def _for_us(self, msg: mavlink.MAVLink_message) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.config.system_id) and tc in (0, self.config.component_id)

    def _dispatch(
        self,
        msg: mavlink.MAVLink_message,
        link: int,
        now: float,
        verdict: Verdict | None = None,
    ) -> None:
        if self._own(msg):
            return  # our own frames echoed back
        kind = msg.get_type()
        if kind in ("HEARTBEAT", "TIMESYNC", "BAD_DATA") or not self._for_us(msg):
            self.counters["ignored"] += 1
            return
        peer = Peer(link, msg.get_srcSystem(), msg.get_srcComponent())
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._on_command(msg, peer, now)
        elif kind in _MISSION_MESSAGES:
            self._emit(self.missions.handle(msg, peer, now, busy=self.commander.busy))
        elif kind == "MISSION_SET_CURRENT":
            self._emit(self.commander.set_current(int(msg.seq)))
            self._progress = (-1, self._progress[1])  # answer with MISSION_CURRENT now
        elif kind == "PARAM_REQUEST_LIST":
            self.links[link].send([param_value(self.params, i) for i in range(len(self.params))])
        elif kind == "PARAM_REQUEST_READ":
            self.links[link].send(on_param_read(self.params, msg, peer))
        elif kind == "PARAM_SET":
            replies, outputs = on_param_set(self.params, msg, peer)
            self._emit(outputs)
            if replies:
                self.links[peer.link].send(replies)
        elif kind == "SETUP_SIGNING":
            notes = self.signing.setup(msg, verdict, armed=self.commander.armed, links=self.links)
            self._emit(notes)
        elif kind == "PING":
            if msg.target_system == 0 and msg.target_component == 0:  # a request: answer it
                self.links[link].send(
                    [
                        mavlink.MAVLink_ping_message(
                            msg.time_usec, msg.seq, peer.system_id, peer.component_id
                        )
                    ]
                )
            # else the answer to our probe: it has kept the link alive, nothing more
        else:
            self.counters["ignored"] += 1

    def _on_command(self, msg: mavlink.MAVLink_message, peer: Peer, now: float) -> None:
        self.counters["commands"] += 1
        command = int(msg.command)
        if msg.get_type() == "COMMAND_LONG":
            p = tuple(float(getattr(msg, f"param{i}")) for i in range(1, 8))
        else:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            if command == mavlink.MAV_CMD_NAV_TAKEOFF and msg.frame in (
                mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            ):
                home = self.commander.home_W_m
                base = self.config.origin.alt_msl_m + (float(home[2]) if home is not None else 0.0)
                p = (*p[:6], base + float(msg.z))
        why = check_command(command, p)
        if why is not None:  # malformed: DENIED before anything reads it
            self.counters["commands_malformed"] += 1
            self._emit([Note(f"{command_name(command)} refused: {why}")])
            self.links[peer.link].send([_ack(command, mavlink.MAV_RESULT_DENIED, peer)])
            return
        if command in self.forward_commands:
            self._emit([CommandRequest(command, p, peer)])  # no ACK now: `answer` sends it
            return
        after: list[mavlink.MAVLink_message] = []
        if command in TELEMETRY_COMMANDS:
            sched = self._schedulers[peer.link]
            result, after, why = telemetry_command(command, p, sched, lambda: self._context(now))
            if why:
                self._emit([Note(why)])
        else:
            reply = self.commander.command(command, p, now)
            result = reply.result
            self._emit(reply.outputs)
        self.links[peer.link].send([_ack(command, result, peer), *after])

    # ------------------------------------------------------------------ output

    def _emit(self, outputs: list) -> None:
        for out in outputs:
            if isinstance(out, Outgoing):
                targets = self.links if out.to is None else [self.links[out.to.link]]
                for link in targets:
                    link.send([out.msg])
            elif isinstance(out, Note):
                now = self._clock()
                if out == self._last_note[0] and now - self._last_note[1] < 1.0:
                    continue  # the same refusal again: a client retrying (MAVSDK does 5 times)
                self._last_note = (out, now)
                self._chunk_id = self._chunk_id % 65535 + 1
                msgs = statustext_messages(out, self._chunk_id)
                for link in self.links:
                    link.send(msgs)
                if self.on_note is not None:
                    self.on_note(out)
            else:
                if isinstance(out, MissionAcceptedEvent | MissionClearedEvent):
                    self.commander.on_mission(out)
                self._events.put(out)
                if self.on_event is not None:
                    self.on_event(out)


def _ack(command: int, result: int, peer: Peer) -> mavlink.MAVLink_command_ack_message:
    """COMMAND_ACK of ``command`` with ``result``, to ``peer``."""
    return mavlink.MAVLink_command_ack_message(
        command, result, 0, 0, peer.system_id, peer.component_id
    )
