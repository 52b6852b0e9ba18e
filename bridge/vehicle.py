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
    status = endpoint.status()            # armed, mode, mission, mission_state, home
    endpoint.stop()

``step(now_s)`` does one non-blocking pass instead of the thread, for a caller that
polls from its own loop (or a test with a fake clock).
"""

from __future__ import annotations

import math
import queue
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from bridge.frames import PX4_SITL_HOME, GeodeticOrigin
from bridge.hil import HilDecoder, HilEncoder
from bridge.mission_protocol import MissionProtocol, Validator
from bridge.params import MAV_PARAM_TYPE_REAL32, ParamStore, mission_limits, vehicle_param_store
from bridge.vehicle_commander import Commander, param_int
from bridge.vehicle_state import (
    CommanderStatus,
    MissionAcceptedEvent,
    MissionClearedEvent,
    Note,
    Outgoing,
    ParamEvent,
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

GCS_PORT = 14550
API_PORT = 14540
MAX_DATAGRAMS_PER_STEP = 256
#: Frames are batched into datagrams no larger than this (no IP fragmentation on Ethernet).
MAX_DATAGRAM_BYTES = 1400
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


class LinkError(ValueError):
    """A link URL is malformed."""


@dataclass(frozen=True, kw_only=True)
class VehicleEndpointConfig:
    """Identity, links and protocol timing of the endpoint.

    Attributes
    ----------
    system_id, component_id : our MAVLink address (MAVSDK takes component 1 as the
        autopilot).
    links : ``udpout:HOST:PORT`` (send to a listener) or ``udpin:HOST:PORT`` (listen).
    origin : geodetic position of the world origin (telemetry, takeoff altitude).
    state_timeout_s : a vehicle state older than this is no state [s].
    mission_item_timeout_s, mission_retries : mission upload re-request timing.
    max_mission_items : largest mission accepted.
    """

    system_id: int = 1
    component_id: int = 1
    links: tuple[str, ...] = (f"udpout:127.0.0.1:{GCS_PORT}", f"udpout:127.0.0.1:{API_PORT}")
    origin: GeodeticOrigin = field(default_factory=lambda: PX4_SITL_HOME)
    state_timeout_s: float = 0.5
    mission_item_timeout_s: float = 1.0
    mission_retries: int = 5
    max_mission_items: int = 2000

    @classmethod
    def for_instance(cls, instance: int = 0, **overrides) -> VehicleEndpointConfig:
        """PX4 SITL's ports: GCS 14550, API 14540 + instance, all on 127.0.0.1."""
        links = (f"udpout:127.0.0.1:{GCS_PORT}", f"udpout:127.0.0.1:{API_PORT + instance}")
        return cls(links=links, **overrides)


class UdpLink:
    """One UDP link with its own MAVLink framing (sequence numbers, parser)."""

    def __init__(self, url: str, *, system_id: int, component_id: int) -> None:
        try:
            kind, host, port_text = url.split(":")
            port = int(port_text)
        except ValueError as exc:
            raise LinkError(f"link {url!r} is not udpout:HOST:PORT or udpin:HOST:PORT") from exc
        if kind not in ("udpout", "udpin"):
            raise LinkError(f"link {url!r}: kind must be udpout or udpin")
        self.url = url
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        if kind == "udpout":
            # Bound to the remote's interface (loopback stays loopback), any port.
            self.sock.bind((host, 0))
            self.remote: tuple[str, int] | None = (host, port)
            self._follow_sender = False
        else:
            self.sock.bind((host, port))
            self.remote = None
            self._follow_sender = True
        self.encoder = HilEncoder(system_id=system_id, component_id=component_id)
        self.decoder = HilDecoder()
        self.tx_errors = 0

    def receive(self) -> list[mavlink.MAVLink_message]:
        """Every message waiting on the socket (never blocks)."""
        out: list[mavlink.MAVLink_message] = []
        for _ in range(MAX_DATAGRAMS_PER_STEP):  # a flood must not starve the timers
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # e.g. ICMP port unreachable surfacing on Linux
                return out
            if self._follow_sender:
                self.remote = addr
            out += self.decoder.feed(data)
        return out

    def send(self, msgs: list[mavlink.MAVLink_message]) -> None:
        """Pack and send ``msgs``, several frames per datagram up to an Ethernet MTU.

        Dropped while a ``udpin`` link has heard nobody yet.
        """
        if self.remote is None or not msgs:
            return
        datagram = b""
        for m in msgs:
            frame = self.encoder.pack(m)
            if datagram and len(datagram) + len(frame) > MAX_DATAGRAM_BYTES:
                self._sendto(datagram)
                datagram = b""
            datagram += frame
        self._sendto(datagram)

    def _sendto(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.remote)
        except OSError:
            self.tx_errors += 1

    def close(self) -> None:
        self.sock.close()


class VehicleEndpoint:
    """The vehicle side of MAVLink for the running controller (see the module docstring).

    Parameters
    ----------
    config : identity, links and timing.
    params : the parameter table (`bridge.params.vehicle_param_store`).
    validator : decodes and validates an uploaded item list (`mission.validation.
        mission_validator`).
    clock : monotonic time [s] for the thread and :meth:`publish`.
    """

    def __init__(
        self,
        config: VehicleEndpointConfig,
        *,
        params: ParamStore,
        validator: Validator,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.params = params
        self._clock = clock
        self._boot_s = clock()
        self.commander = Commander(
            setting=params.get,
            origin_alt_msl_m=config.origin.alt_msl_m,
            state_timeout_s=config.state_timeout_s,
        )
        self.missions = MissionProtocol(
            validate=validator,
            item_timeout_s=config.mission_item_timeout_s,
            retries=config.mission_retries,
            max_items=config.max_mission_items,
        )
        self.links = [
            UdpLink(url, system_id=config.system_id, component_id=config.component_id)
            for url in config.links
        ]
        self._schedulers = [TelemetryScheduler() for _ in self.links]
        self._events: queue.SimpleQueue[VehicleEvent] = queue.SimpleQueue()
        self._notes: queue.SimpleQueue[Note] = queue.SimpleQueue()
        self._state_lock = threading.Lock()
        self._pending: tuple[VehicleState, float] | None = None
        self._status = self.commander.status()
        self._progress = (0, self.commander.mission_state)
        self._chunk_id = 0
        self._last_note: tuple[Note | None, float] = (None, -math.inf)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.on_event: Callable[[VehicleEvent], None] | None = None
        self.counters: dict[str, int] = {"rx": 0, "commands": 0, "ignored": 0, "errors": 0}
        self.last_error = ""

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

    def notify(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """Send a STATUSTEXT from the controller (e.g. a failsafe) on every link."""
        self._notes.put(Note(text, severity))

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
                try:
                    self._dispatch(msg, i, now)
                except Exception as exc:  # one bad message must not stop the vehicle
                    self.counters["errors"] += 1
                    self.last_error = f"{msg.get_type()}: {exc!r}"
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
        return min(s.next_due_s() for s in self._schedulers) if self._schedulers else math.inf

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

    def _dispatch(self, msg: mavlink.MAVLink_message, link: int, now: float) -> None:
        if msg.get_srcSystem() == self.config.system_id and (
            msg.get_srcComponent() == self.config.component_id
        ):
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
            self.links[link].send([self._param_value(i) for i in range(len(self.params))])
        elif kind == "PARAM_REQUEST_READ":
            index = int(msg.param_index)
            if index < 0:
                index = self.params.index(_param_name(msg.param_id))
            if index is not None and 0 <= index < len(self.params):
                self.links[link].send([self._param_value(index)])
            else:
                self.links[link].send(
                    [
                        _param_error(
                            msg, peer, int(msg.param_index), mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
                        )
                    ]
                )
        elif kind == "PARAM_SET":
            self._on_param_set(msg, peer)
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
            if builder is None:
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

    def _on_param_set(self, msg: mavlink.MAVLink_message, peer: Peer) -> None:
        name = _param_name(msg.param_id)
        index = self.params.index(name)
        if index is None:
            self._emit([Note(f"unknown parameter {name}")])
            self.links[peer.link].send(
                [_param_error(msg, peer, -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)]
            )
            return
        if int(msg.param_type) != MAV_PARAM_TYPE_REAL32:
            self._emit([Note(f"{name} refused: type {msg.param_type}, only REAL32 (9)")])
            self.links[peer.link].send([self._param_value(index)])
            return
        result = self.params.set(name, float(msg.param_value))
        if not result.accepted:
            # PARAM_ERROR tells a client that knows it (MAVSDK: VALUE_OUT_OF_RANGE) at once;
            # the PARAM_VALUE with the unchanged value tells every other one that the
            # set did not happen (the classic protocol's way).
            self._emit([Note(result.reason)])
            self.links[peer.link].send(
                [
                    _param_error(msg, peer, index, mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE),
                    self._param_value(index),
                ]
            )
            return
        self._emit(
            [
                Outgoing(self._param_value(index)),  # to every link: all clients see it
                ParamEvent(name, result.value, self.params.specs[index].path),
            ]
        )

    def _param_value(self, index: int) -> mavlink.MAVLink_param_value_message:
        spec = self.params.specs[index]
        return mavlink.MAVLink_param_value_message(
            spec.name.encode(),
            self.params.value_at(index),
            MAV_PARAM_TYPE_REAL32,
            len(self.params),
            index,
        )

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
            else:
                if isinstance(out, MissionAcceptedEvent | MissionClearedEvent):
                    self.commander.on_mission(out)
                self._events.put(out)
                if self.on_event is not None:
                    self.on_event(out)


def _param_error(
    msg: mavlink.MAVLink_message, peer: Peer, index: int, error: int
) -> mavlink.MAVLink_param_error_message:
    """PARAM_ERROR answering a PARAM_SET / PARAM_REQUEST_READ of ``peer``."""
    return mavlink.MAVLink_param_error_message(
        peer.system_id, peer.component_id, _param_name(msg.param_id).encode(), index, error
    )


def _param_name(raw: str | bytes) -> str:
    """param_id as text: pymavlink gives str or bytes, NUL-padded to 16."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


def make_vehicle_endpoint(
    config: VehicleEndpointConfig,
    *,
    controller_config,
    desc=None,
    clock: Callable[[], float] = time.monotonic,
) -> VehicleEndpoint:
    """An endpoint with the vehicle's parameter table and the full mission validation.

    Parameters
    ----------
    config : identity, links, timing.
    controller_config : `controller.config.ControllerConfig` whose gains become parameters.
    desc : `plant.description.RobotDescription` for the CLIK reachability check
        (the endpoint builds its own `controller.model.RobotModel` from it: Pinocchio's
        data is not shared with the controller's thread); without it only the limits
        and the workspace are checked.
    clock : monotonic time [s].
    """
    from mission.validation import Reachability, mission_validator

    params = vehicle_param_store(controller_config)
    reach = None
    if desc is not None:
        from controller.model import RobotModel  # Pinocchio only where reachability is asked

        reach = Reachability(
            RobotModel(desc), joint_limits_rad=desc.joint_limit_rad, xi_nominal=desc.initial_xi()
        )

    def limits():
        if reach is not None:  # MIS_MIN_ALT applies from the next upload on
            reach.min_vehicle_altitude_m = params.get("MIS_MIN_ALT")
        return mission_limits(params)

    validator = mission_validator(limits=limits, reachability=reach)
    return VehicleEndpoint(config, params=params, validator=validator, clock=clock)
