"""Two ends of an arm link under the shipped Zenoh security configurations (deploy/zenoh/).

The legitimate plant and controller ends with taps on what each receives (`Arm`), an
intruder's forgeries (a torque_cmd answering the open frame, every torque at
:data:`FORGED_TAU_NM`; a joint_state at :data:`INTRUDER_T_US`), the secrets
``make-secrets.sh`` writes, and the keywords of each shipped set-up (loopback peers with
user/password, router clients with mutual TLS). Every session is closed by the caller's
`ExitStack`; every wait is bounded.
"""

from __future__ import annotations

import subprocess
import threading
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from bridge.arm_messages import (
    DECODERS,
    JointState,
    MessageKind,
    PayloadError,
    TorqueCmd,
    encode,
    joint_state_key,
    torque_cmd_key,
)
from bridge.zenoh_link import ArmLink, Role, open_session
from tests.support.polling import poll

SHIPPED = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
INSTANCE = 3
TIMEOUT_S = 5.0
#: Extra wait after a later legitimate message arrived; the positive controls
#: show an allowed intruder's message arrives well within it.
WINDOW_S = 0.3
INTRUDER_T_US = 777_000_000  # marker frame time of a forged joint_state
FORGED_TAU_NM = 9.0  # marker torque [N m] of every joint of a forged torque_cmd
OPEN_T_US = 500_000  # the frame the plant has open when the intruder strikes
CONTROL_T_US = 1_000_000  # frame time of the legitimate exchange after it
Q_RAD = np.linspace(-0.5, 0.5, 6)


def poll_until(predicate: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> bool:
    """`tests.support.polling.poll` with this module's default bound."""
    return poll(predicate, timeout_s)


def make_secrets(out: Path) -> None:
    """The shipped ``make-secrets.sh``: a CA, role certificates and passwords into ``out``."""
    subprocess.run(
        [str(SHIPPED / "make-secrets.sh"), str(out)], check=True, capture_output=True, timeout=30
    )


def is_forged(msg: JointState | TorqueCmd) -> bool:
    """True for the intruder's marked messages."""
    if isinstance(msg, TorqueCmd):
        return bool(np.all(msg.tau_arm_nm == FORGED_TAU_NM))
    return msg.t_us == INTRUDER_T_US


class Tap:
    """Every arm message one session receives on one key (hellos and garbage skipped)."""

    def __init__(self, session: zenoh.Session, key: str, kind: MessageKind) -> None:
        self._decode = DECODERS[kind]
        self._lock = threading.Lock()
        self._msgs: list[JointState | TorqueCmd] = []
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = self._decode(sample.payload.to_bytes())
        except PayloadError:
            return
        with self._lock:
            self._msgs.append(msg)

    def seen(self, t_us: int) -> bool:
        """True once a legitimate message of frame time ``t_us`` arrived."""
        with self._lock:
            return any(m.t_us == t_us and not is_forged(m) for m in self._msgs)

    def forged_seen(self) -> bool:
        """True once a forged message (a marker) arrived."""
        with self._lock:
            return any(is_forged(m) for m in self._msgs)


def torque_msg(t_us: int, seq: int = 0) -> TorqueCmd:
    return TorqueCmd(seq=seq, t_us=t_us, tau_arm_nm=-Q_RAD)


def joints_msg(t_us: int, seq: int = 0) -> JointState:
    return JointState(seq=seq, t_us=t_us, q_rad=Q_RAD)


def forge(session: zenoh.Session, *, torque: bool, joints: bool) -> list[zenoh.Publisher]:
    """Publishers of the intruder on the arm keys, declared before it puts."""
    pubs = []
    if torque:
        pubs.append(session.declare_publisher(torque_cmd_key(INSTANCE)))
    if joints:
        pubs.append(session.declare_publisher(joint_state_key(INSTANCE)))
    return pubs


def put_forged(pubs: list[zenoh.Publisher], *, open_t_us: int, tau_seq: int) -> None:
    """Each publisher's forgery: the answer to the open frame, or a marked joint state."""
    for pub in pubs:
        if str(pub.key_expr).endswith("torque_cmd"):
            forged = TorqueCmd(seq=tau_seq, t_us=open_t_us, tau_arm_nm=np.full(6, FORGED_TAU_NM))
            pub.put(encode(forged))
        else:
            pub.put(encode(joints_msg(INTRUDER_T_US, seq=500)))


def matched(pub: zenoh.Publisher) -> bool:
    return bool(pub.matching_status.matching)


@dataclass
class Arm:
    """The legitimate ends of one arm link with taps on what each receives."""

    plant: ArmLink
    controller: ArmLink
    plant_tap: Tap  # torque_cmd as the plant receives it
    controller_tap: Tap  # joint_state as the controller receives it
    js_seq: int = 0  # the next sequence number of each stream
    tau_seq: int = 0

    def open_frame(self, t_us: int) -> None:
        """The plant sends frame ``t_us``; it must reach the controller."""
        self.plant.send(joints_msg(t_us, seq=self.js_seq))
        self.js_seq += 1
        assert poll_until(lambda: self.controller_tap.seen(t_us)), (
            "joint_state missed the controller"
        )

    def answer(self, t_us: int) -> None:
        """The controller answers frame ``t_us``; it must reach the plant."""
        self.controller.send(torque_msg(t_us, seq=self.tau_seq))
        self.tau_seq += 1
        assert poll_until(lambda: self.plant_tap.seen(t_us)), "torque_cmd did not reach the plant"

    def exchange(self, t_us: int) -> None:
        """Frame ``t_us`` and its answer, which the plant must take (the inbox's latest)."""
        self.open_frame(t_us)
        self.answer(t_us)
        assert poll_until(lambda: self.applied().t_us == t_us), "the plant refused the answer"

    def applied(self) -> TorqueCmd:
        """The last torque_cmd the plant took (a dummy before the first)."""
        return self.plant.latest() or torque_msg(-1)

    def forge(self, pubs: list[zenoh.Publisher]) -> None:
        """Open frame OPEN_T_US, then the intruder's forgeries against it."""
        self.open_frame(OPEN_T_US)
        put_forged(pubs, open_t_us=OPEN_T_US, tau_seq=self.tau_seq)


def open_arm(stack: ExitStack, *, plant: dict, controller: dict) -> Arm:
    """Open plant and controller ends (ArmLink.open keyword sets), ready both ways."""
    p = stack.enter_context(ArmLink.open(instance=INSTANCE, role=Role.PLANT, **plant))
    c = stack.enter_context(ArmLink.open(instance=INSTANCE, role=Role.CONTROLLER, **controller))
    arm = Arm(
        plant=p,
        controller=c,
        plant_tap=Tap(p.session, torque_cmd_key(INSTANCE), MessageKind.TORQUE_CMD),
        controller_tap=Tap(c.session, joint_state_key(INSTANCE), MessageKind.JOINT_STATE),
    )
    assert p.wait_ready(TIMEOUT_S) and c.wait_ready(TIMEOUT_S)
    return arm


def closing_session(stack: ExitStack, **kwargs: object) -> zenoh.Session:
    session = open_session(**kwargs)
    stack.callback(session.close)
    return session


def peer_ends(zdir: Path, endpoint: str, **plant_overrides: object) -> dict[str, dict]:
    return {
        "plant": {
            "listen": [endpoint],
            "config_file": zdir / "plant.json5",
            "overrides": plant_overrides,
        },
        "controller": {
            "connect": [endpoint],
            "config_file": zdir / "controller.json5",
            "credentials_file": zdir / "secrets" / "controller.cred",
        },
    }


def router_client(zdir: Path, port: int, role: str, **overrides: object) -> dict:
    """ArmLink.open / open_session keywords of a router client of ``role``'s file."""
    return {
        "config_file": zdir / f"{role}-client.json5",
        "overrides": {"connect/endpoints": [f"tls/127.0.0.1:{port}"], **overrides},
    }


def router(stack: ExitStack, zdir: Path, port: int, *, acl: bool = True) -> zenoh.Session:
    return closing_session(
        stack,
        config_file=zdir / "router.json5",
        overrides={"listen/endpoints": [f"tls/127.0.0.1:{port}"], "access_control/enabled": acl},
    )
