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

The two ends, the intruder and the set-ups are `tests.support.zenoh_arm`; the files
as loaded are `test_zenoh_config_files.py`, what the set-ups cost `test_zenoh_security_cost.py`.
"""

from __future__ import annotations

import shutil
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
import zenoh

from bridge.arm_messages import (
    MessageKind,
    joint_state_key,
    torque_cmd_key,
)
from bridge.zenoh_link import (
    ArmLink,
    Role,
    default_endpoint,
    free_local_port,
    open_session,
    wait_for_peers,
)
from tests.support.zenoh_arm import (
    CONTROL_T_US,
    FORGED_TAU_NM,
    INSTANCE,
    OPEN_T_US,
    Q_RAD,
    TIMEOUT_S,
    WINDOW_S,
    Arm,
    Tap,
    closing_session,
    forge,
    joints_msg,
    matched,
    open_arm,
    peer_ends,
    poll_until,
    put_forged,
    router,
    router_client,
    torque_msg,
)

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")


def _assert_nothing_forged_arrives(arm: Arm) -> None:
    """The real answer to the open frame is the one applied; a later exchange; no marker."""
    arm.answer(OPEN_T_US)
    assert poll_until(lambda: arm.applied().t_us == OPEN_T_US), "the real answer was refused"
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
    assert poll_until(lambda: arm.plant_tap.forged_seen(), WINDOW_S)
    assert poll_until(lambda: arm.applied().t_us == OPEN_T_US, WINDOW_S)
    np.testing.assert_array_equal(arm.applied().tau_arm_nm, np.full(6, FORGED_TAU_NM))
    arm.controller.send(torque_msg(OPEN_T_US, seq=arm.tau_seq))
    assert poll_until(lambda: arm.plant.stats().rejected["repeat"] == forgeries), "first one wins"
    np.testing.assert_array_equal(arm.applied().tau_arm_nm, np.full(6, FORGED_TAU_NM))


# ------------------------------------------------- loopback peers, usrpwd + ACL


@pytest.fixture
def endpoint() -> str:
    return default_endpoint(INSTANCE, base_port=free_local_port())


def test_with_the_shipped_acl_torque_cmd_and_joint_state_flow(zdir: Path, endpoint: str) -> None:
    with ExitStack() as stack:
        arm = open_arm(stack, **peer_ends(zdir, endpoint))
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
        arm = open_arm(stack, **peer_ends(zdir, endpoint, **{"access_control/enabled": acl}))
        intruder = closing_session(
            stack, connect=[endpoint], credentials_file=zdir / "secrets" / "observer.cred"
        )
        watch = Tap(intruder, joint_state_key(INSTANCE), MessageKind.JOINT_STATE)
        pubs = forge(intruder, torque=True, joints=True)
        assert poll_until(lambda: matched(pubs[0])), "the observer never saw the plant's subscriber"
        t0 = time.monotonic()
        arm.forge(pubs)
        if acl:
            _assert_nothing_forged_arrives(arm)

            # The plant may publish before it learns of the observer's subscriber
            # (declarations travel on their own): resend until one is seen.
            def resent_and_seen() -> bool:
                arm.plant.send(joints_msg(CONTROL_T_US))
                return poll_until(lambda: watch.seen(CONTROL_T_US), 0.1)

            assert poll_until(resent_and_seen), "the observer role may read joint_state"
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
        arm = open_arm(stack, **peer_ends(zdir, endpoint))
        intruder = closing_session(stack, connect=[endpoint], credentials_file=cred_file)
        pubs = forge(intruder, torque=True, joints=True)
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
        intruder = closing_session(stack, connect=[endpoint])
        pubs = forge(intruder, torque=True, joints=False)
        assert wait_for_peers(intruder, timeout_s=TIMEOUT_S)
        assert poll_until(lambda: matched(pubs[0]))
        put_forged(pubs, open_t_us=OPEN_T_US, tau_seq=0)
        assert poll_until(tap.forged_seen, WINDOW_S)


# --------------------------------------------------- TLS router, mTLS + ACL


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
        router(stack, zdir, port, acl=acl)
        # listen= is the shell's loopback default: the client file's own
        # endpoint replaces it, which is what lets the shells stay unchanged.
        loopback = [default_endpoint(INSTANCE, base_port=free_local_port())]
        arm = open_arm(
            stack,
            plant={"listen": loopback, **router_client(zdir, port, "plant")},
            controller={"connect": loopback, **router_client(zdir, port, "controller")},
        )
        arm.exchange(5_000)
        rogue_plant = closing_session(stack, **router_client(zdir, port, "plant"))
        rogue_controller = closing_session(stack, **router_client(zdir, port, "controller"))
        observer = closing_session(stack, **router_client(zdir, port, "observer"))
        seen_by_observer = [
            Tap(observer, torque_cmd_key(INSTANCE), MessageKind.TORQUE_CMD),
            Tap(observer, joint_state_key(INSTANCE), MessageKind.JOINT_STATE),
        ]
        pubs = [
            *forge(rogue_plant, torque=True, joints=False),
            *forge(rogue_controller, torque=False, joints=True),
            *forge(observer, torque=True, joints=True),
        ]
        assert poll_until(lambda: all(matched(pub) for pub in pubs))
        t0 = time.monotonic()
        arm.forge(pubs)
        if acl:
            _assert_nothing_forged_arrives(arm)
            assert poll_until(lambda: all(tap.seen(CONTROL_T_US) for tap in seen_by_observer))
        else:
            assert poll_until(arm.controller_tap.forged_seen, WINDOW_S)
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
        router(stack, zdir, port)
        legit = closing_session(stack, **router_client(zdir, port, "controller"))
        assert legit.info.routers_zid(), "positive control: the shipped client connects"
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            intruder = open_session(**router_client(zdir, port, "controller", **resolved))
            intruder.close()
