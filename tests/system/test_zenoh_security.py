"""System tests of the shipped Zenoh security configurations (deploy/zenoh/).

Real Zenoh sessions in this process, 127.0.0.1 only, scouting off, every wait
bounded, every session closed in ``finally``. The shipped ``*.json5`` files are
copied unchanged next to a ``secrets/`` folder that ``make-secrets.sh`` writes
at test time, so their relative paths are exercised as shipped; ``overrides``
change only ports and, for the positive controls, switch the access control off.

Two topologies:

- loopback peers (``plant.json5``, ``controller.json5``): user/password
  authentication on the plant's listener, access control by user name;
- a TLS router (``router.json5``, ``*-client.json5``): mutual TLS, access
  control by certificate common name. The router runs in this process as a
  Zenoh session in router mode, standing in for zenohd with the same file.

The intruder forges what would move the arm: a torque_cmd answering the
frame the plant has open, with the next sequence number, every torque at the
marker :data:`FORGED_TAU_NM` (the plant's answer gate refuses anything less
plausible even without access control, `tests.system.test_zenoh_link`); a
forged joint_state carries a marker frame time. "Nothing arrives" is asserted
as: the legitimate answer to that frame, sent *after* the forgery, was the one
the plant applied, a later exchange arrived, a further :data:`WINDOW_S`
passed, and no marker is in the taps. The positive control runs the same
intruder against the same file with ``access_control/enabled`` false: its
torque arrives within the window, the plant applies it, and the controller's
real answer is then refused as a repeat.
"""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh

from bridge.arm_messages import (
    DECODERS,
    JointState,
    MessageKind,
    PayloadError,
    TorqueCmd,
    encode,
    joint_state_key,
    next_seq,
    torque_cmd_key,
)
from bridge.zenoh_link import (
    ArmLink,
    LinkConfigError,
    Role,
    build_config,
    default_endpoint,
    free_local_port,
    open_session,
    read_credentials,
    wait_for_peers,
)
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

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")


def _poll(predicate: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> bool:
    return poll(predicate, timeout_s)


def _make_secrets(out: Path) -> None:
    subprocess.run(
        [str(SHIPPED / "make-secrets.sh"), str(out)], check=True, capture_output=True, timeout=30
    )


@pytest.fixture(scope="module")
def zdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped configurations, unchanged, with their ``secrets/`` generated."""
    d = tmp_path_factory.mktemp("zenoh")
    for f in SHIPPED.glob("*.json5"):
        shutil.copy(f, d)
    _make_secrets(d / "secrets")
    return d


@pytest.fixture(scope="module")
def foreign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Secrets of another trust domain: same role names, another CA."""
    d = tmp_path_factory.mktemp("foreign")
    _make_secrets(d)
    return d


def _is_forged(msg: JointState | TorqueCmd) -> bool:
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
            return any(m.t_us == t_us and not _is_forged(m) for m in self._msgs)

    def forged_seen(self) -> bool:
        """True once a forged message (a marker) arrived."""
        with self._lock:
            return any(_is_forged(m) for m in self._msgs)


def _torque(t_us: int, seq: int = 0) -> TorqueCmd:
    return TorqueCmd(seq=seq, t_us=t_us, tau_arm_nm=-Q_RAD)


def _joints(t_us: int, seq: int = 0) -> JointState:
    return JointState(seq=seq, t_us=t_us, q_rad=Q_RAD)


def _forge(session: zenoh.Session, *, torque: bool, joints: bool) -> list[zenoh.Publisher]:
    """Publishers of the intruder on the arm keys, declared before it puts."""
    pubs = []
    if torque:
        pubs.append(session.declare_publisher(torque_cmd_key(INSTANCE)))
    if joints:
        pubs.append(session.declare_publisher(joint_state_key(INSTANCE)))
    return pubs


def _put_forged(pubs: list[zenoh.Publisher], *, open_t_us: int, tau_seq: int) -> None:
    """Each publisher's forgery: the answer to the open frame, or a marked joint state."""
    for pub in pubs:
        if str(pub.key_expr).endswith("torque_cmd"):
            forged = TorqueCmd(seq=tau_seq, t_us=open_t_us, tau_arm_nm=np.full(6, FORGED_TAU_NM))
            pub.put(encode(forged))
        else:
            pub.put(encode(_joints(INTRUDER_T_US, seq=500)))


def _matched(pub: zenoh.Publisher) -> bool:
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
        self.plant.send(_joints(t_us, seq=self.js_seq))
        self.js_seq += 1
        assert _poll(lambda: self.controller_tap.seen(t_us)), "joint_state missed the controller"

    def answer(self, t_us: int) -> None:
        """The controller answers frame ``t_us``; it must reach the plant."""
        self.controller.send(_torque(t_us, seq=self.tau_seq))
        self.tau_seq += 1
        assert _poll(lambda: self.plant_tap.seen(t_us)), "torque_cmd did not reach the plant"

    def exchange(self, t_us: int) -> None:
        """Frame ``t_us`` and its answer, which the plant must take (the inbox's latest)."""
        self.open_frame(t_us)
        self.answer(t_us)
        assert _poll(lambda: self.applied().t_us == t_us), "the plant refused the answer"

    def applied(self) -> TorqueCmd:
        """The last torque_cmd the plant took (a dummy before the first)."""
        return self.plant.latest() or _torque(-1)

    def forge(self, pubs: list[zenoh.Publisher]) -> None:
        """Open frame OPEN_T_US, then the intruder's forgeries against it."""
        self.open_frame(OPEN_T_US)
        _put_forged(pubs, open_t_us=OPEN_T_US, tau_seq=self.tau_seq)


def _arm(stack: ExitStack, *, plant: dict, controller: dict) -> Arm:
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


def _session(stack: ExitStack, **kwargs: object) -> zenoh.Session:
    session = open_session(**kwargs)
    stack.callback(session.close)
    return session


def _assert_nothing_forged_arrives(arm: Arm) -> None:
    """The real answer to the open frame is the one applied; a later exchange; no marker."""
    arm.answer(OPEN_T_US)
    assert _poll(lambda: arm.applied().t_us == OPEN_T_US), "the real answer was refused"
    np.testing.assert_array_equal(arm.applied().tau_arm_nm, -Q_RAD)
    arm.exchange(CONTROL_T_US)
    time.sleep(WINDOW_S)
    assert not arm.plant_tap.forged_seen(), "a forged torque_cmd reached the plant"
    assert not arm.controller_tap.forged_seen(), "a forged joint_state reached the controller"
    assert arm.plant.stats().rejected_total == 0  # nothing to refuse: nothing came in


def _assert_the_forgery_moves_the_arm(arm: Arm, *, forgeries: int = 1) -> None:
    """Positive control: a forged torque arrives, is applied, the real one is refused.

    The first of ``forgeries`` forged answers to the open frame wins; the
    others and the controller's real answer are refused as repeats.
    """
    assert _poll(lambda: arm.plant_tap.forged_seen(), WINDOW_S)
    assert _poll(lambda: arm.applied().t_us == OPEN_T_US, WINDOW_S)
    np.testing.assert_array_equal(arm.applied().tau_arm_nm, np.full(6, FORGED_TAU_NM))
    arm.controller.send(_torque(OPEN_T_US, seq=arm.tau_seq))
    assert _poll(lambda: arm.plant.stats().rejected["repeat"] == forgeries), "first one wins"
    np.testing.assert_array_equal(arm.applied().tau_arm_nm, np.full(6, FORGED_TAU_NM))


# --------------------------------------------------------------- config files


@pytest.mark.parametrize(
    "name",
    [
        "plant",
        "controller",
        "router",
        "plant-client",
        "controller-client",
        "observer-client",
    ],
)
def test_each_shipped_file_loads_with_acl_on_scouting_off_and_absolute_secrets(
    zdir: Path, name: str
) -> None:
    cfg = build_config(listen=["tcp/127.0.0.1:7447"], config_file=zdir / f"{name}.json5")
    assert cfg.get_json("access_control/enabled") == ("false" if "client" in name else "true")
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert cfg.get_json("scouting/gossip/enabled") == "false"
    for key in ("transport/auth/usrpwd/dictionary_file", "transport/link/tls/root_ca_certificate"):
        value = cfg.get_json(key)
        assert value == "null" or value.startswith(f'"{zdir}/secrets/')


def test_a_file_without_endpoints_takes_the_arguments_one_with_endpoints_keeps_its_own(
    zdir: Path,
) -> None:
    plant = build_config(listen=["tcp/127.0.0.1:7450"], config_file=zdir / "plant.json5")
    assert plant.get_json("mode") == '"peer"'
    assert plant.get_json("listen/endpoints") == '["tcp/127.0.0.1:7450"]'
    client = build_config(listen=["tcp/127.0.0.1:7450"], config_file=zdir / "plant-client.json5")
    assert client.get_json("mode") == '"client"'
    assert client.get_json("listen/endpoints") == "[]"
    assert client.get_json("connect/endpoints") == '["tls/127.0.0.1:7447"]'


def test_credentials_file_sets_user_and_password(zdir: Path) -> None:
    user, password = read_credentials(zdir / "secrets" / "controller.cred")
    assert user == "controller" and len(password) == 32
    assert f"{user}:{password}" in (zdir / "secrets" / "users.txt").read_text().splitlines()
    cfg = build_config(
        connect=["tcp/127.0.0.1:7450"],
        config_file=zdir / "controller.json5",
        credentials_file=zdir / "secrets" / "controller.cred",
    )
    assert cfg.get_json("transport/auth/usrpwd/user") == '"controller"'
    assert cfg.get_json("transport/auth/usrpwd/password") == f'"{password}"'


def test_config_file_errors_are_link_config_errors(zdir: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", no_such_key: 1 }')
    with pytest.raises(LinkConfigError, match="unknown field"):
        build_config(listen=["tcp/127.0.0.1:1"], config_file=bad)
    with pytest.raises(LinkConfigError, match="cannot load"):
        build_config(listen=["tcp/127.0.0.1:1"], config_file=tmp_path / "absent.json5")
    # The shipped file from a folder without secrets/: said at configuration time.
    shutil.copy(zdir / "plant.json5", tmp_path)
    with pytest.raises(LinkConfigError, match=r"dictionary_file names .* not a file"):
        build_config(listen=["tcp/127.0.0.1:1"], config_file=tmp_path / "plant.json5")
    # A file naming no endpoint still needs one for a peer.
    with pytest.raises(LinkConfigError, match="needs a listen or a connect"):
        build_config(config_file=zdir / "plant.json5")
    with pytest.raises(LinkConfigError, match="Zenoh refuses"):
        build_config(listen=["tcp/127.0.0.1:1"], overrides={"transport/no_such_key": 1})
    (tmp_path / "two.cred").write_text("a:b\nc:d\n")
    (tmp_path / "nopw.cred").write_text("controller\n")
    for name in ("two.cred", "nopw.cred"):
        with pytest.raises(LinkConfigError, match="one line 'user:password'"):
            read_credentials(tmp_path / name)


# ------------------------------------------------- loopback peers, usrpwd + ACL


def _peer_ends(zdir: Path, endpoint: str, **plant_overrides: object) -> dict[str, dict]:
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


@pytest.fixture
def endpoint() -> str:
    return default_endpoint(INSTANCE, base_port=free_local_port())


def test_with_the_shipped_acl_torque_cmd_and_joint_state_flow(zdir: Path, endpoint: str) -> None:
    with ExitStack() as stack:
        arm = _arm(stack, **_peer_ends(zdir, endpoint))
        arm.exchange(5_000)
        arm.exchange(6_000)
        assert arm.plant.recv(TIMEOUT_S).t_us == 5_000  # through the real inbox too
        assert arm.controller.recv(TIMEOUT_S).t_us == 5_000
        assert arm.plant.stats().peers == 1 and arm.controller.stats().peers == 1


@pytest.mark.parametrize("acl", [True, False], ids=["acl", "positive-control-no-acl"])
def test_an_observer_cannot_publish_to_the_plant(zdir: Path, endpoint: str, acl: bool) -> None:
    """Valid credentials of the wrong role: the observer's forged torque_cmd is dropped.

    The plant announces its subscriber to every authenticated session, so the
    intruder's publisher matches and its put does reach the plant: what stops
    it is the plant's ingress rule. Its joint_state cannot reach the
    controller in either case (a peer does not forward between two peers, and
    the controller listens nowhere); the router test covers that path.
    """
    with ExitStack() as stack:
        arm = _arm(stack, **_peer_ends(zdir, endpoint, **{"access_control/enabled": acl}))
        intruder = _session(
            stack, connect=[endpoint], credentials_file=zdir / "secrets" / "observer.cred"
        )
        watch = Tap(intruder, joint_state_key(INSTANCE), MessageKind.JOINT_STATE)
        pubs = _forge(intruder, torque=True, joints=True)
        assert _poll(lambda: _matched(pubs[0])), "the observer never saw the plant's subscriber"
        t0 = time.monotonic()
        arm.forge(pubs)
        if acl:
            _assert_nothing_forged_arrives(arm)

            # The plant may publish before it learns of the observer's subscriber
            # (declarations travel on their own): resend until one is seen.
            def resent_and_seen() -> bool:
                arm.plant.send(_joints(CONTROL_T_US))
                return _poll(lambda: watch.seen(CONTROL_T_US), 0.1)

            assert _poll(resent_and_seen), "the observer role may read joint_state"
            assert arm.plant.latest().t_us == CONTROL_T_US  # the inbox never saw the forgery
        else:
            # ...the plant applies it: this is what the ACL prevents
            _assert_the_forgery_moves_the_arm(arm)
            print(f"\nforged torque_cmd without ACL: {1e3 * (time.monotonic() - t0):.1f} ms")


@pytest.mark.parametrize(
    "credentials",
    [None, "controller:wrong-password", "nobody:x"],
    ids=["no-credentials", "wrong-password", "unknown-user"],
)
def test_a_session_without_valid_credentials_is_refused(
    zdir: Path, endpoint: str, tmp_path: Path, credentials: str | None
) -> None:
    cred_file = None
    if credentials is not None:
        cred_file = tmp_path / "intruder.cred"
        cred_file.write_text(credentials + "\n")
    with ExitStack() as stack:
        arm = _arm(stack, **_peer_ends(zdir, endpoint))
        intruder = _session(stack, connect=[endpoint], credentials_file=cred_file)
        pubs = _forge(intruder, torque=True, joints=True)
        assert not wait_for_peers(intruder, timeout_s=WINDOW_S), "the plant let it in"
        arm.forge(pubs)
        _assert_nothing_forged_arrives(arm)
        assert arm.plant.session.info.peers_zid() == [arm.controller.session.info.zid()]


def test_positive_control_without_auth_the_same_anonymous_session_gets_in(
    zdir: Path, endpoint: str
) -> None:
    with ExitStack() as stack:
        p = stack.enter_context(
            ArmLink.open(
                instance=INSTANCE,
                role=Role.PLANT,
                listen=[endpoint],
                config_file=zdir / "plant.json5",
                overrides={
                    "access_control/enabled": False,
                    "transport/auth/usrpwd/dictionary_file": None,
                },
            )
        )
        tap = Tap(p.session, torque_cmd_key(INSTANCE), MessageKind.TORQUE_CMD)
        intruder = _session(stack, connect=[endpoint])
        pubs = _forge(intruder, torque=True, joints=False)
        assert wait_for_peers(intruder, timeout_s=TIMEOUT_S)
        assert _poll(lambda: _matched(pubs[0]))
        _put_forged(pubs, open_t_us=OPEN_T_US, tau_seq=0)
        assert _poll(tap.forged_seen, WINDOW_S)


# --------------------------------------------------- TLS router, mTLS + ACL


def _client(zdir: Path, port: int, role: str, **overrides: object) -> dict:
    """ArmLink.open / open_session keywords of a router client of ``role``'s file."""
    return {
        "config_file": zdir / f"{role}-client.json5",
        "overrides": {"connect/endpoints": [f"tls/127.0.0.1:{port}"], **overrides},
    }


def _router(stack: ExitStack, zdir: Path, port: int, *, acl: bool = True) -> zenoh.Session:
    return _session(
        stack,
        config_file=zdir / "router.json5",
        overrides={"listen/endpoints": [f"tls/127.0.0.1:{port}"], "access_control/enabled": acl},
    )


@pytest.fixture
def port() -> int:
    return free_local_port()


@pytest.mark.parametrize("acl", [True, False], ids=["acl", "positive-control-no-acl"])
def test_through_the_tls_router_only_each_role_publishes_its_key(
    zdir: Path, port: int, acl: bool
) -> None:
    """The plant, the controller and an observer try to publish what is not theirs.

    A second session with the plant's certificate publishes torque_cmd, one
    with the controller's publishes joint_state, one with the observer's both.
    Each one's publisher matches (the router announces every subscriber), so
    each put reaches the router; with the ACL the router drops them all while
    the legitimate exchange and the observer's reading go on.
    """
    with ExitStack() as stack:
        _router(stack, zdir, port, acl=acl)
        # listen= is the shell's loopback default: the client file's own
        # endpoint replaces it, which is what lets the shells stay unchanged.
        loopback = [default_endpoint(INSTANCE, base_port=free_local_port())]
        arm = _arm(
            stack,
            plant={"listen": loopback, **_client(zdir, port, "plant")},
            controller={"connect": loopback, **_client(zdir, port, "controller")},
        )
        arm.exchange(5_000)
        rogue_plant = _session(stack, **_client(zdir, port, "plant"))
        rogue_controller = _session(stack, **_client(zdir, port, "controller"))
        observer = _session(stack, **_client(zdir, port, "observer"))
        seen_by_observer = [
            Tap(observer, torque_cmd_key(INSTANCE), MessageKind.TORQUE_CMD),
            Tap(observer, joint_state_key(INSTANCE), MessageKind.JOINT_STATE),
        ]
        pubs = [
            *_forge(rogue_plant, torque=True, joints=False),
            *_forge(rogue_controller, torque=False, joints=True),
            *_forge(observer, torque=True, joints=True),
        ]
        assert _poll(lambda: all(_matched(pub) for pub in pubs))
        t0 = time.monotonic()
        arm.forge(pubs)
        if acl:
            _assert_nothing_forged_arrives(arm)
            assert _poll(lambda: all(tap.seen(CONTROL_T_US) for tap in seen_by_observer))
        else:
            assert _poll(arm.controller_tap.forged_seen, WINDOW_S)
            _assert_the_forgery_moves_the_arm(arm, forgeries=2)  # rogue plant's, observer's
            print(f"\nforged messages without ACL: {1e3 * (time.monotonic() - t0):.1f} ms")


_FOREIGN_CERT = {
    "transport/link/tls/connect_certificate": "{foreign}/controller.pem",
    "transport/link/tls/connect_private_key": "{foreign}/controller-key.pem",
}
_NO_CERT = {
    "transport/link/tls/enable_mtls": False,
    "transport/link/tls/connect_certificate": None,
    "transport/link/tls/connect_private_key": None,
}
_FOREIGN_ROOT = {"transport/link/tls/root_ca_certificate": "{foreign}/ca.pem"}


@pytest.mark.parametrize(
    "overrides",
    [
        pytest.param(_FOREIGN_CERT, id="client-certificate-from-another-ca"),
        pytest.param(_NO_CERT, id="no-client-certificate"),
        pytest.param(_FOREIGN_ROOT, id="router-not-signed-by-the-clients-ca"),
    ],
)
def test_the_tls_router_refuses_a_client_outside_its_ca(
    zdir: Path, foreign: Path, port: int, overrides: dict
) -> None:
    """A client whose certificate (CN "controller") another CA signed, or with none.

    Positive control: the same file with the shipped secrets connects, in the
    same router. The last case is the converse: a client refuses a router its
    CA did not sign (here, its root CA is another one).
    """
    resolved = {
        k: v.format(foreign=foreign) if isinstance(v, str) else v for k, v in overrides.items()
    }
    with ExitStack() as stack:
        _router(stack, zdir, port)
        legit = _session(stack, **_client(zdir, port, "controller"))
        assert legit.info.routers_zid(), "positive control: the shipped client connects"
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            intruder = open_session(**_client(zdir, port, "controller", **resolved))
            intruder.close()


# ---------------------------------------------------------------- the cost


class Pinger:
    """Round trips joint_state -> torque_cmd over one arm; the controller answers on a thread.

    As in a run: the plant sends a frame, the controller answers it. Sequence
    numbers and frame times carry on from the arm's exchanges and from call to
    call, so the inboxes and the plant's answer gate take every message.
    """

    def __init__(self, arm: Arm) -> None:
        self.arm = arm
        self._seq, self._t_us = arm.js_seq, 10_000_000  # past the frames exchanged before
        arm.plant.subscriber.inbox.drain()
        arm.controller.subscriber.inbox.drain()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._answer, args=(arm.tau_seq,), daemon=True)
        self._thread.start()

    def _answer(self, seq: int) -> None:
        tau = np.zeros(6)
        while not self._stop.is_set():
            js = self.arm.controller.recv(timeout_s=0.05)
            if js is not None:
                self.arm.controller.send(TorqueCmd(seq=seq, t_us=js.t_us, tau_arm_nm=tau))
                seq = next_seq(seq)

    def rtt_us(self, exchanges: int) -> np.ndarray:
        """``exchanges`` round trips [us]; NaN for one unanswered within 1 s."""
        out = np.full(exchanges, np.nan)
        for k in range(exchanges):
            self._t_us += 1000
            t0 = time.perf_counter_ns()
            self.arm.plant.send(JointState(seq=self._seq, t_us=self._t_us, q_rad=Q_RAD))
            self._seq = next_seq(self._seq)
            while (reply := self.arm.plant.recv(timeout_s=1.0)) is not None:
                if reply.t_us == self._t_us:  # the gate lets no other frame's answer in
                    break
            if reply is not None:
                out[k] = (time.perf_counter_ns() - t0) * 1e-3
        return out

    def close(self) -> None:
        """Stop the echo thread."""
        self._stop.set()
        self._thread.join(timeout=2.0)


def _cost_setup(stack: ExitStack, zdir: Path, name: str) -> dict[str, dict]:
    """Open what set-up ``name`` needs besides the two ends; return their keywords."""
    port = free_local_port()
    tcp = default_endpoint(INSTANCE, base_port=port)
    if name == "peer tcp":
        return {"plant": {"listen": [tcp]}, "controller": {"connect": [tcp]}}
    if name == "peer tcp + usrpwd + ACL":
        return _peer_ends(zdir, tcp)
    if name == "router mTLS + ACL":
        _router(stack, zdir, port)
        return {role: _client(zdir, port, role) for role in ("plant", "controller")}
    # "router tcp": the same router and clients with TLS and ACL switched off,
    # to separate the cost of the extra hop from that of TLS and ACL.
    plain = {"transport/link/protocols": ["tcp"], "access_control/enabled": False}
    _session(
        stack, config_file=zdir / "router.json5", overrides={**plain, "listen/endpoints": [tcp]}
    )
    client = {"overrides": {**plain, "connect/endpoints": [tcp]}}
    return {role: {**_client(zdir, port, role), **client} for role in ("plant", "controller")}


COST_SETUPS = ("peer tcp", "peer tcp + usrpwd + ACL", "router tcp", "router mTLS + ACL")


def test_round_trip_cost_of_authentication_acl_and_tls(zdir: Path) -> None:
    """Round trips of the four set-ups, measured in interleaved batches.

    All four links are open at once and take turns, 60 exchanges each, so
    that the load of a shared machine falls on all of them alike; the
    per-round difference to "peer tcp" is the figure to read. One process,
    plant echoing on a thread. Printed (run with ``-s``), not asserted beyond
    "every exchange answered": the figures depend on the machine.
    """
    rounds, batch = 6, 60
    with ExitStack() as stack:
        pingers = {}
        for name in COST_SETUPS:
            arm = _arm(stack, **_cost_setup(stack, zdir, name))
            arm.exchange(1000)
            pingers[name] = Pinger(arm)
            stack.callback(pingers[name].close)
        for pinger in pingers.values():
            pinger.rtt_us(20)  # warm-up
        rtt = {name: np.empty((rounds, batch)) for name in COST_SETUPS}
        for r in range(rounds):
            for name, pinger in pingers.items():
                rtt[name][r] = pinger.rtt_us(batch)
    base = np.median(rtt["peer tcp"], axis=1)
    print("\njoint_state -> torque_cmd round trip over loopback, one process [us]")
    for name, values in rtt.items():
        assert np.all(np.isfinite(values)), f"{name}: {np.isnan(values).sum()} exchanges lost"
        diff = np.median(np.median(values, axis=1) - base)
        print(
            f"  {name:<24} median {np.median(values):7.1f}  p99 {np.percentile(values, 99):7.1f}"
            f"  vs peer tcp {diff:+7.1f}"
        )
