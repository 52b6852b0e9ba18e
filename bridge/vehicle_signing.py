"""The vehicle endpoint's MAVLink 2 signing policy: admission, warnings and key changes.

`bridge.signing.SigningGate` checks signatures per link; this adds what the
endpoint does about them: it counts the frames a link's mode drops (``counters``:
``signing_unsigned``, ``signing_bad``, ``signing_replay``), says so by STATUSTEXT
at most every ``signing_warn_interval_s`` per link, and applies SETUP_SIGNING
(only while disarmed, only signed with the current key; the new key is used at
once and written back to the key file).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from pymavlink.dialects.v20 import common as mavlink

from bridge.signing import (
    SigningGate,
    SigningKeyError,
    Verdict,
    load_key,
    save_key,
    timestamp_from_unix,
)
from bridge.vehicle_config import VehicleEndpointConfig
from bridge.vehicle_link import UdpLink, VehicleConfigError
from bridge.vehicle_state import Note

#: The endpoint counter of each verdict that drops a frame.
DROP_COUNTERS = {
    Verdict.UNSIGNED: "signing_unsigned",
    Verdict.BAD_SIGNATURE: "signing_bad",
    Verdict.REPLAY: "signing_replay",
}


class EndpointSigning:
    """Signing of one endpoint's links (see the module docstring).

    Parameters
    ----------
    config : the key file, the mode of each link, the warning interval.
    wall_clock : Unix time [s], for signing timestamps.
    counters : the endpoint's counters (the drops and refusals are added there).

    Raises
    ------
    VehicleConfigError
        For an unreadable or malformed signing key file.
    """

    def __init__(
        self,
        config: VehicleEndpointConfig,
        *,
        wall_clock: Callable[[], float],
        counters: dict[str, int],
    ) -> None:
        self.config = config
        self.key = None
        if config.signing_key_file is not None:
            try:
                self.key = load_key(config.signing_key_file)
            except SigningKeyError as exc:
                raise VehicleConfigError(str(exc)) from None
        self.gate = SigningGate(self.key, config.signing_modes())
        self._wall_clock = wall_clock
        self._counters = counters
        self._warned_s = [-math.inf for _ in config.links]

    def ticks(self) -> int:
        """Signing timestamp now: the wall clock, never behind a timestamp accepted."""
        return max(timestamp_from_unix(self._wall_clock()), self.gate.timestamp)

    def admit(self, msg: mavlink.MAVLink_message, link: int) -> tuple[bool, Verdict | None]:
        """Whether the link's signing mode lets ``msg`` in, and the signature verdict."""
        admission = self.gate.admit(msg.get_msgbuf(), link, now_ticks=self.ticks())
        if not admission.accepted:
            assert admission.verdict is not None
            self._counters[DROP_COUNTERS[admission.verdict]] += 1
        return admission.accepted, admission.verdict

    def warnings(self, now_s: float) -> list[Note]:
        """One STATUSTEXT per link and interval about frames the signing check dropped."""
        out = []
        for i in range(len(self._warned_s)):
            if not self.gate.dropped[i]:
                continue
            if now_s - self._warned_s[i] < self.config.signing_warn_interval_s:
                continue
            dropped = self.gate.take_dropped(i)
            what = ", ".join(f"{n} {v.value}" for v, n in dropped.items())
            out.append(Note(f"signing: dropped {what} on the {self.config.names()[i]} link"))
            self._warned_s[i] = now_s
        return out

    def setup(
        self,
        msg: mavlink.MAVLink_message,
        verdict: Verdict | None,
        *,
        armed: bool,
        links: Sequence[UdpLink],
    ) -> list[Note]:
        """SETUP_SIGNING: a new key, under the policy of `bridge.signing.SigningGate`."""
        key = bytes(msg.secret_key)
        why = self.gate.setup_refusal(
            msg.get_msgbuf(), verdict, new_key=key, armed=armed, now_ticks=self.ticks()
        )
        if why:
            self._counters["setup_signing_refused"] += 1
            return [Note(f"setup signing refused: {why}")]
        self.gate.rekey(key, initial_timestamp=int(msg.initial_timestamp))
        for i, link in enumerate(links):
            if self.gate.signs(i):
                link.encoder.set_key(key)
        text = "signing key changed"
        if self.config.signing_key_file is not None:
            try:
                save_key(self.config.signing_key_file, key)
            except OSError as exc:  # the new key works until a restart; say so
                text += f", not saved ({exc.strerror})"
        return [Note(text, mavlink.MAV_SEVERITY_NOTICE)]
