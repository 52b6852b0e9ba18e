"""The controller process's link to the plant: connect, receive, joint states, send.

It takes PX4's place as the TCP *client* of the plant (127.0.0.1:4560+N),
retrying ``connect()`` as PX4 does, with TCP_NODELAY, and joins the arm link on
Zenoh (``am/<N>/arm/*``) first: the plant publishes frame 0's joint state as soon
as the TCP link is up. The receive loop hands every ODOMETRY frame to the node
and the plant's COMMAND_ACKs to the failure forwarding; silence beyond the frame
timeout, a reset or the plant closing early end the run (``EXIT_PLANT_GONE``).

`PlantLink` is a part of `controller.node.ControllerNode` (a mixin), whose
attributes it declares.
"""

from __future__ import annotations

import select
import socket
import time
from collections.abc import Callable

from bridge.arm_messages import JointState
from bridge.mavlink_stream import HilDecoder, HilEncoder
from bridge.plant_commands import autopilot_heartbeat

EXIT_OK = 0
EXIT_NO_PLANT = 4  # no plant within the connect timeout
EXIT_PLANT_GONE = 5  # the plant closed the link (or went silent) before the run ended
_WAIT_SLICE_S = 0.05
_CONNECT_RETRY_S = 0.01
#: Joint states of later frames kept for their frame. In-order delivery keeps one or two;
#: the bound is what a peer stamping states with far-future frames can make it hold.
MAX_PENDING_JOINT_STATES = 64


class PlantLink:
    """TCP to the plant (HIL messages) and the Zenoh arm link of the controller process."""

    # What it uses of `controller.node.ControllerNode`.
    config: object  # controller.node_config.ControllerNodeConfig
    failures: object | None  # controller.autopilot.failures.FailureForwarder
    armed: bool
    stop_reason: str
    _sock: socket.socket | None
    _link: object | None  # bridge.zenoh_link.ArmLink
    _decoder: HilDecoder
    _encoder: HilEncoder
    _pending: dict[int, JointState]
    _held: tuple | None
    _stop: bool
    _done: bool
    _send_error: str
    _last_t_us: int
    _on_frame: Callable[[object], None]
    _wait_at_gate: Callable[[], None]
    _say: Callable[[str], None]
    request_stop: Callable[[str], None]

    def _connect(self) -> int:
        from bridge.zenoh_link import ArmLink, Role

        cfg = self.config
        deadline = time.monotonic() + cfg.connect_timeout_s
        # Zenoh first: the plant publishes frame 0's joint state as soon as the TCP link
        # is up and its publisher matches, and a put before our subscription is lost.
        self._link = ArmLink.open(
            instance=cfg.instance,
            role=Role.CONTROLLER,
            connect=[cfg.zenoh_endpoint],
            config_file=cfg.zenoh_config,
            credentials_file=cfg.zenoh_credentials,
        )
        while not self._stop:
            try:
                sock = socket.create_connection(
                    (cfg.host, cfg.tcp_port), timeout=max(0.01, deadline - time.monotonic())
                )
                break
            except OSError:
                if time.monotonic() >= deadline:
                    self._say(
                        f"error: no plant on {cfg.host}:{cfg.tcp_port} within "
                        f"{cfg.connect_timeout_s} s"
                    )
                    return EXIT_NO_PLANT
                time.sleep(_CONNECT_RETRY_S)  # PX4 retries every ~500 us; 10 ms is plenty
        else:
            return EXIT_OK
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(cfg.frame_timeout_s)  # bounds a blocked send
        self._sock = sock
        remaining = max(0.0, deadline - time.monotonic())
        if not self._link.wait_ready(remaining):
            self._say("error: the plant never answered the arm link's handshake (Zenoh)")
            return EXIT_NO_PLANT
        # PX4's greeting; the plant needs no reply and skips it.
        self._send(autopilot_heartbeat())
        if self.armed:
            state = "armed (autostart)"
        elif cfg.gated:
            state = "disarmed; holding the plant at its first frame until armed and started"
        else:
            state = "disarmed"
        self._say(
            f"connected to {cfg.host}:{cfg.tcp_port}, zenoh {cfg.zenoh_endpoint}; "
            f"law {cfg.law}, {state}"
        )
        return EXIT_OK

    def _serve(self) -> int:
        sock, cfg = self._sock, self.config
        last_rx = time.monotonic()
        silence_limit_s = cfg.connect_timeout_s  # the plant may still be opening its sinks
        while not self._stop:
            readable, _, _ = select.select([sock], [], [], _WAIT_SLICE_S)
            if self.failures is not None:
                self.failures.poll(time.monotonic())  # overdue ACKs: FAILED, even while stalled
            if self._held is not None:
                self._wait_at_gate()
                last_rx = time.monotonic()  # the plant waits for us, silently
            if not readable:
                if time.monotonic() - last_rx > silence_limit_s:
                    return self._plant_gone(f"no data from the plant for {silence_limit_s} s")
                continue
            try:
                data = sock.recv(65536)
            except OSError as exc:
                return self._plant_gone(f"connection error ({exc})")
            if not data:
                if self._done:
                    break
                return self._plant_gone("the plant closed the connection")
            last_rx = time.monotonic()
            silence_limit_s = cfg.frame_timeout_s
            for msg in self._decoder.feed(data):
                kind = msg.get_type()
                if kind == "ODOMETRY":
                    self._on_frame(msg)
                elif kind == "COMMAND_ACK" and self.failures is not None:
                    self.failures.on_ack(msg)
                if self._done:
                    self.request_stop("duration reached")
                    break
            if self._send_error:
                return self._plant_gone(self._send_error)
        self._say(f"stopping: {self.stop_reason}")
        return EXIT_OK

    def _plant_gone(self, why: str) -> int:
        t = max(self._last_t_us, 0) * 1e-6
        self._say(f"error: {why} at sim t={t:.3f} s; exiting")
        return EXIT_PLANT_GONE

    def _joint_state(self, t_us: int) -> JointState | None:
        """The joint state of frame ``t_us`` (waits up to the timeout); None if it never came.

        States of later frames are kept for their frame (at most `MAX_PENDING_JOINT_STATES`,
        the rest dropped), those of frames passed are dropped.
        """
        pending = self._pending
        js = pending.pop(t_us, None)
        if pending:  # empty but for a late or hostile peer: no work per frame
            for passed in [k for k in pending if k < t_us]:
                del pending[passed]
        if js is not None:
            return js
        deadline = time.monotonic() + self.config.joint_state_timeout_s
        while True:
            msg = self._link.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                return None
            if msg.t_us == t_us:
                return msg
            if msg.t_us > t_us:  # a later frame's: keep it for then
                if len(pending) < MAX_PENDING_JOINT_STATES:
                    pending[msg.t_us] = msg
                return None
            # older than this frame: a frame we already answered, drop it

    def _send(self, msg) -> None:
        try:
            self._sock.sendall(self._encoder.pack(msg))
        except OSError as exc:  # reset or a send blocked past the frame timeout
            self._send_error = self._send_error or f"send failed ({exc})"
