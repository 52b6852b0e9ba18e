"""The arm link's readiness handshake: each end identifies the other (pure state machine).

Before the first frame each end must know that the *expected* peer hears what
it publishes; a Zenoh "matching subscriber" cannot say so, since any session
that subscribes to the key (an observer, a stray process, a test tap)
satisfies it. So each end publishes a ``hello`` (`bridge.arm_messages.Hello`)
on the key it publishes data on, carrying its role, its instance and a
per-run random nonce, and echoes the nonce of the last hello it heard:

1. A sends ``hello(A, echo=0)`` every few ms while it waits;
2. B hears it and answers ``hello(B, echo=A)``;
3. A hears its own nonce echoed: A is ready, and answers ``hello(A, echo=B)``
   with the ready flag, since B's hello said B was not ready yet;
4. B hears its nonce echoed: B is ready. A ready hello is never answered.

Either end may start first, both may start at once, and any lost hello is
made up by the next periodic one. Hearing its own nonce echoed on the key the
peer publishes proves to an end both paths: the peer received what this end
published (so its subscription is known here), and the peer's publications
reach this end. A hello from the wrong role or instance is refused and
counted; one echoing another nonce (a replay, a peer of an earlier run) does
not make an end ready.

A later hello with a new nonce is a new peer (a restarted controller): the
end answers it, and :meth:`Handshake.on_hello` reports when that new peer is
identified, so the caller can restart its sequence tracking.

What it does not do: authenticate. The nonce is sent in clear, so a peer that
reads the keys can answer in the expected peer's place; only Zenoh's access
control and authentication (``deploy/zenoh/``) keep such a peer out.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass

from bridge.arm_messages import Hello, HelloRole

_PEER_OF = {HelloRole.PLANT: HelloRole.CONTROLLER, HelloRole.CONTROLLER: HelloRole.PLANT}


def new_nonce() -> int:
    """A random, non-zero u64 nonce."""
    while (nonce := secrets.randbits(64)) == 0:
        pass
    return nonce


@dataclass(frozen=True)
class HelloOutcome:
    """What a received hello means for this end.

    Attributes
    ----------
    accepted : bool
        False for a hello from the wrong role or instance (count it as ``wrong_peer``).
    reply : bool
        Answer it with :meth:`Handshake.hello` now: the sender still waits for our echo.
    identified : bool
        This hello completed the handshake with a peer not identified before
        (the first peer, or a restarted one).
    """

    accepted: bool
    reply: bool = False
    identified: bool = False


class Handshake:
    """One end's handshake state (no clock, no I/O, not thread-safe: lock it outside).

    Parameters
    ----------
    role : HelloRole
        This end.
    instance : int
        This end's vehicle instance N; a peer must say the same.
    nonce : int, optional
        This end's nonce for the run (tests); default :func:`new_nonce`.

    Attributes
    ----------
    ready : bool
        The current peer has echoed this end's nonce.
    identified : bool
        Some peer completed the handshake (stays True when a new one appears).
    peer_nonce : int
        The nonce of the last accepted hello; 0 before the first.
    peers_identified : int
        Peers that completed the handshake (more than 1: the peer restarted or changed).
    wrong_peer : int
        Hellos refused for their role or instance.
    """

    def __init__(self, role: HelloRole, *, instance: int, nonce: int | None = None) -> None:
        self.role = HelloRole(role)
        self.peer_role = _PEER_OF[self.role]
        self.instance = instance
        self.nonce = new_nonce() if nonce is None else nonce
        Hello(role=self.role, instance=instance, nonce=self.nonce)  # validates the fields
        self.peer_nonce = 0
        self.ready = False
        self.identified = False
        self.peers_identified = 0
        self.wrong_peer = 0
        self._identified_nonce = 0

    def hello(self) -> Hello:
        """The hello this end sends now."""
        return Hello(
            role=self.role,
            instance=self.instance,
            nonce=self.nonce,
            echo=self.peer_nonce,
            ready=self.ready,
        )

    def on_hello(self, msg: Hello) -> HelloOutcome:
        """Take a received hello into account (see the module notes)."""
        if msg.role is not self.peer_role or msg.instance != self.instance:
            self.wrong_peer += 1
            return HelloOutcome(accepted=False)
        if msg.nonce != self.peer_nonce:
            self.peer_nonce = msg.nonce  # a new peer (or the first): it must echo us anew
            self.ready = False
        identified = False
        if msg.echo == self.nonce:
            self.ready = True
            if msg.nonce != self._identified_nonce:
                self._identified_nonce = msg.nonce
                self.identified = identified = True
                self.peers_identified += 1
        return HelloOutcome(
            accepted=True, reply=not msg.ready or msg.echo != self.nonce, identified=identified
        )
