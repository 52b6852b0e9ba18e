"""The MAVLink parameter protocol: a table of float parameters with units and bounds.

PARAM_REQUEST_LIST / READ / SET / VALUE serve a fixed table of :class:`ParamSpec`:
each a float (``MAV_PARAM_TYPE_REAL32``, the vehicle advertises
MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT) with a unit, a default, inclusive bounds and a
description, as PX4 declares its gains (``mc_pos_control`` ``*_params.yaml``). A
set that is not finite or lies outside the bounds is refused: the value stays, the
reply carries the current value (the MAVLink way of saying "not taken") and a
STATUSTEXT says why. What the parameters are is the autopilot's business
(`controller.autopilot.parameters` builds the vehicle's table); a spec's ``path``
is opaque here and travels with the `bridge.vehicle_state.ParamEvent` of a set.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bridge.vehicle_state import Note, Outgoing, ParamEvent, Peer

#: MAVLink PARAM_VALUE/PARAM_SET param_id is char[16].
MAX_NAME_LENGTH = 16
MAV_PARAM_TYPE_REAL32 = 9


class ParamError(ValueError):
    """A parameter table is inconsistent (configuration time)."""


@dataclass(frozen=True, kw_only=True)
class ParamSpec:
    """One parameter.

    Attributes
    ----------
    name : MAVLink param_id, <= 16 characters.
    default : initial value (float32).
    min, max : inclusive bounds.
    unit : unit of the value ("" for dimensionless).
    description : one line.
    path : where the value lives in the owner's configuration (e.g.
        ``("model_based", "K_pP", 0)`` in `controller.config.ControllerConfig`), or None.
    integer : only whole numbers are taken (an enumeration such as ``CA_FAILURE_MODE``).
    """

    name: str
    default: float
    min: float
    max: float
    unit: str
    description: str
    path: tuple[str | int, ...] | None = None
    integer: bool = False


@dataclass(frozen=True)
class SetResult:
    """Outcome of :meth:`ParamStore.set`: accepted or not, the value now held and why."""

    accepted: bool
    value: float
    reason: str = ""


def _f32(x: float) -> float:
    return float(np.float32(x))


class ParamStore:
    """The parameter table and its current values (float32), by name and index.

    Parameters
    ----------
    specs : the table, in the order of its indices.

    Raises
    ------
    ParamError
        For duplicate or too long names, or a default outside its bounds.
    """

    def __init__(self, specs: Sequence[ParamSpec]) -> None:
        self.specs = tuple(specs)
        self._index = {}
        for i, s in enumerate(self.specs):
            if len(s.name) > MAX_NAME_LENGTH or not s.name:
                raise ParamError(f"parameter name {s.name!r} is not 1..16 characters")
            if s.name in self._index:
                raise ParamError(f"parameter {s.name} is declared twice")
            if not (s.min <= s.default <= s.max):
                raise ParamError(f"{s.name}: default {s.default} outside [{s.min}, {s.max}]")
            self._index[s.name] = i
        self._values = [_f32(s.default) for s in self.specs]

    def __len__(self) -> int:
        return len(self.specs)

    def index(self, name: str) -> int | None:
        """Index of ``name``, or None if there is no such parameter."""
        return self._index.get(name)

    def get(self, name: str) -> float:
        """Current value of ``name`` (KeyError if unknown)."""
        return self._values[self._index[name]]

    def value_at(self, index: int) -> float:
        """Current value of the parameter at ``index``."""
        return self._values[index]

    def set(self, name: str, value: float) -> SetResult:
        """Set ``name`` to ``value`` (rounded to float32) if finite and within bounds.

        Returns
        -------
        SetResult
            ``accepted`` False with the unchanged value and the reason otherwise.

        Raises
        ------
        KeyError
            If ``name`` is not a parameter.
        """
        i = self._index[name]
        s, current = self.specs[i], self._values[i]
        unit = f" {s.unit}" if s.unit else ""
        if not math.isfinite(value):
            return SetResult(False, current, f"{name} {value} refused: not a finite number")
        v = _f32(value)
        if not s.min <= v <= s.max:
            return SetResult(
                False,
                current,
                f"{name} {value:g} refused: outside [{s.min:g}, {s.max:g}]{unit}",
            )
        if s.integer and v != int(v):
            return SetResult(False, current, f"{name} {value:g} refused: not a whole number")
        self._values[i] = v
        return SetResult(True, v)


# ------------------------------------------------------------------ the protocol


def param_name(raw: str | bytes) -> str:
    """param_id as text: pymavlink gives str or bytes, NUL-padded to 16."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


def param_value(store: ParamStore, index: int) -> mavlink.MAVLink_param_value_message:
    """PARAM_VALUE of the parameter at ``index``."""
    spec = store.specs[index]
    return mavlink.MAVLink_param_value_message(
        spec.name.encode(), store.value_at(index), MAV_PARAM_TYPE_REAL32, len(store), index
    )


def param_error(
    msg: mavlink.MAVLink_message, peer: Peer, index: int, error: int
) -> mavlink.MAVLink_param_error_message:
    """PARAM_ERROR answering a PARAM_SET / PARAM_REQUEST_READ of ``peer``."""
    return mavlink.MAVLink_param_error_message(
        peer.system_id, peer.component_id, param_name(msg.param_id).encode(), index, error
    )


def on_param_read(store: ParamStore, msg: mavlink.MAVLink_message, peer: Peer) -> list:
    """PARAM_REQUEST_READ (by index, or by name when the index is < 0): the reply to ``peer``."""
    index = int(msg.param_index)
    if index < 0:
        index = store.index(param_name(msg.param_id))
    if index is not None and 0 <= index < len(store):
        return [param_value(store, index)]
    return [param_error(msg, peer, int(msg.param_index), mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)]


def on_param_set(
    store: ParamStore, msg: mavlink.MAVLink_message, peer: Peer
) -> tuple[list[mavlink.MAVLink_message], list[Note | Outgoing | ParamEvent]]:
    """PARAM_SET: the replies to ``peer`` and the outputs (STATUSTEXT, broadcast, event).

    A refused set gets PARAM_ERROR (which a client that knows it, MAVSDK:
    VALUE_OUT_OF_RANGE, reads at once) and the PARAM_VALUE with the unchanged value
    (which tells every other client that the set did not happen, the classic
    protocol's way); an accepted one goes to every link and becomes a `ParamEvent`.
    """
    name = param_name(msg.param_id)
    index = store.index(name)
    if index is None:
        return (
            [param_error(msg, peer, -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)],
            [Note(f"unknown parameter {name}")],
        )
    if int(msg.param_type) != MAV_PARAM_TYPE_REAL32:
        return (
            [param_value(store, index)],
            [Note(f"{name} refused: type {msg.param_type}, only REAL32 (9)")],
        )
    result = store.set(name, float(msg.param_value))
    if not result.accepted:
        error = param_error(msg, peer, index, mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
        return [error, param_value(store, index)], [Note(result.reason)]
    return [], [
        Outgoing(param_value(store, index)),  # to every link: all clients see it
        ParamEvent(name, result.value, store.specs[index].path),
    ]
