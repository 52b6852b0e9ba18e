"""The vehicle MAVLink endpoint: what ground stations and MAVSDK talk to.

One component (MAVLink 2, system 1, component 1 by default) on several UDP links,
as PX4 SITL has them: the ground station on ``udpout:127.0.0.1:14550`` and the
API/offboard link on ``udpout:127.0.0.1:14540 + instance`` (MAVSDK connects with
``udpin://127.0.0.1:14540``); ``udpin:HOST:PORT`` links listen and answer the last
sender instead. The protocol logic lives in pure state machines, this shell only
moves bytes and time:

* `bridge.vehicle_commander` -- arming, modes, mission progress (COMMAND_ACK results),
* `bridge.mission_protocol` -- mission upload/download/clear, atomic, validated,
* `bridge.params` -- the parameter table with units and bounds,
* `bridge.vehicle_telemetry` -- HEARTBEAT, telemetry streams and their rates.

Embedding in the controller process (narrow interface, never blocks the caller)::

    endpoint = make_vehicle_endpoint(VehicleEndpointConfig.for_instance(0),
                                     controller_config=config, desc=desc)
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
plant): put their ids in ``forward_commands``; each one received becomes a
`CommandRequest` event and gets no COMMAND_ACK from the endpoint. The controller
answers it later with :meth:`VehicleEndpoint.answer` (thread-safe; the ACK goes out
at the next pass, on the requester's link, to the requester).

``step(now_s)`` does one non-blocking pass instead of the thread, for a caller that
polls from its own loop (or a test with a fake clock).

Security: MAVLink 2 signing per link (`bridge.signing`): ``signing_key_file``
holds the vehicle's key, ``signing`` gives each link ``off``, ``optional`` or
``required``. Links that are not ``off`` sign every frame they send. On a
``required`` link a frame that is unsigned, wrongly signed or replayed is dropped
before anything reads it (no reply, no effect, not even link liveness), counted
in ``counters`` (``signing_unsigned``, ``signing_bad``, ``signing_replay``) and
reported by a STATUSTEXT at most every ``signing_warn_interval_s`` per link; on an
``optional`` link unsigned frames pass too (signed ones must still verify and be
fresh). SETUP_SIGNING changes the key only
while disarmed and only when it is itself signed with the current key (any
link), so the first key comes from the key file, never over the air; an all-zero
key (signing off) is refused too. A new key is used at once and written back to
the key file.

Link loss: the commander (`bridge.vehicle_commander`) watches each link's peer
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

from bridge.command_checks import check_command, command_name, param_int
from bridge.mission_items import Validator
from bridge.mission_protocol import MissionProtocol
from bridge.params import ParamStore, on_param_read, on_param_set, param_value
from bridge.signing import (
    SigningGate,
    SigningKeyError,
    Verdict,
    load_key,
    save_key,
    timestamp_from_unix,
)
from bridge.vehicle_autopilot import Autopilot, LinkRole
from bridge.vehicle_config import VehicleEndpointConfig
from bridge.vehicle_link import UdpLink, VehicleConfigError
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
    ON_REQUEST,
    STREAMS,
    TelemetryContext,
    TelemetryScheduler,
)

#: Links whose loss time is shorter than this are probed with PING (see the module docstring).
PROBE_BELOW_S = 3.0
_MISSION_MESSAGES = frozenset(
    {
        "MISSION_COUNT",
        "MISSION_ITEM_INT",
        "MISSION_ITEM",
        "MISSION_REQUEST_LIST",
        "MISSION_REQUEST_INT",
        "MISSION_REQUEST",
        "MISSION_CLEAR_ALL",
        "MISSION_ACK",
    }
)


_DROP_COUNTERS = {
    Verdict.UNSIGNED: "signing_unsigned",
    Verdict.BAD_SIGNATURE: "signing_bad",
    Verdict.REPLAY: "signing_replay",
}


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
        key = None
        if config.signing_key_file is not None:
            try:
                key = load_key(config.signing_key_file)
            except SigningKeyError as exc:
                raise VehicleConfigError(str(exc)) from None
        self.signing = SigningGate(key, config.signing_modes())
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
                key=key if self.signing.signs(i) else None,
                link_id=i,
                ticks=self._ticks,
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
        self.last_error = ""
        self._warned_s = [-math.inf for _ in self.links]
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
            dropped = self.signing.dropped_by_link[i]
            for verdict, counter in _DROP_COUNTERS.items():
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
        peer = request.peer
        ack = mavlink.MAVLink_command_ack_message(
            request.command, result, 0, 0, peer.system_id, peer.component_id
        )
        self._notes.put(Outgoing(ack, to=peer))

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
                accepted, verdict = self._admit(msg, i)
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
        self._warn_dropped(now)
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

    # ------------------------------------------------------------------ signing

    def _ticks(self) -> int:
        """Signing timestamp now: the wall clock, never behind a timestamp accepted."""
        return max(timestamp_from_unix(self._wall_clock()), self.signing.timestamp)

    def _own(self, msg: mavlink.MAVLink_message) -> bool:
        return msg.get_srcSystem() == self.config.system_id and (
            msg.get_srcComponent() == self.config.component_id
        )

    def _admit(self, msg: mavlink.MAVLink_message, link: int) -> tuple[bool, Verdict | None]:
        """Whether the link's signing mode lets ``msg`` in, and the signature verdict."""
        admission = self.signing.admit(msg.get_msgbuf(), link, now_ticks=self._ticks())
        if not admission.accepted:
            assert admission.verdict is not None
            self.counters[_DROP_COUNTERS[admission.verdict]] += 1
        return admission.accepted, admission.verdict

    def _warn_dropped(self, now: float) -> None:
        """One STATUSTEXT per link and interval about frames the signing check dropped."""
        for i in range(len(self.links)):
            if not self.signing.dropped[i]:
                continue
            if now - self._warned_s[i] < self.config.signing_warn_interval_s:
                continue
            dropped = self.signing.take_dropped(i)
            what = ", ".join(f"{n} {v.value}" for v, n in dropped.items())
            self._emit([Note(f"signing: dropped {what} on the {self.config.names()[i]} link")])
            self._warned_s[i] = now

    def _on_setup_signing(self, msg: mavlink.MAVLink_message, verdict: Verdict | None) -> None:
        """SETUP_SIGNING: a new key, under the policy of `bridge.signing.SigningGate`."""
        key = bytes(msg.secret_key)
        why = self.signing.setup_refusal(
            msg.get_msgbuf(),
            verdict,
            new_key=key,
            armed=self.commander.armed,
            now_ticks=self._ticks(),
        )
        if why:
            self.counters["setup_signing_refused"] += 1
            self._emit([Note(f"setup signing refused: {why}")])
            return
        self.signing.rekey(key, initial_timestamp=int(msg.initial_timestamp))
        for i, link in enumerate(self.links):
            if self.signing.signs(i):
                link.encoder.set_key(key)
        text = "signing key changed"
        if self.config.signing_key_file is not None:
            try:
                save_key(self.config.signing_key_file, key)
            except OSError as exc:  # the new key works until a restart; say so
                text += f", not saved ({exc.strerror})"
        self._emit([Note(text, mavlink.MAV_SEVERITY_NOTICE)])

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
            self._on_setup_signing(msg, verdict)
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
            self.links[peer.link].send(
                [
                    mavlink.MAVLink_command_ack_message(
                        command, mavlink.MAV_RESULT_DENIED, 0, 0, peer.system_id, peer.component_id
                    )
                ]
            )
            return
        if command in self.forward_commands:
            self._emit([CommandRequest(command, p, peer)])  # no ACK now: `answer` sends it
            return
        sched = self._schedulers[peer.link]
        after: list[mavlink.MAVLink_message] = []
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result, why = sched.set_interval(param_int(p[0]), p[1])
            if why:
                self._emit([Note(f"set message interval: {why}")])
        elif command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            result = mavlink.MAV_RESULT_ACCEPTED
            after = [
                mavlink.MAVLink_message_interval_message(
                    param_int(p[0]), sched.interval_us(param_int(p[0]))
                )
            ]
        elif command in (
            mavlink.MAV_CMD_REQUEST_MESSAGE,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        ):
            msg_id = (
                param_int(p[0])
                if command == mavlink.MAV_CMD_REQUEST_MESSAGE
                else mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            )
            builder = ON_REQUEST.get(msg_id)
            after = builder(self._context(now)) if builder is not None else []
            if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES and p[0] == 0:
                result, after = mavlink.MAV_RESULT_ACCEPTED, []  # p1 0: nothing requested
            elif builder is None:
                result = mavlink.MAV_RESULT_UNSUPPORTED
            else:
                result = (
                    mavlink.MAV_RESULT_ACCEPTED
                    if after
                    else mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                )
        else:
            reply = self.commander.command(command, p, now)
            result = reply.result
            self._emit(reply.outputs)
        ack = mavlink.MAVLink_command_ack_message(
            command, result, 0, 0, peer.system_id, peer.component_id
        )
        self.links[peer.link].send([ack, *after])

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
