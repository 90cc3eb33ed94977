# server.py - the MAVLink parameter protocol, without sockets
"""ParamServer: PARAM_REQUEST_LIST, PARAM_REQUEST_READ and PARAM_SET in, messages out.

``handle(msg)`` returns the messages to send (PARAM_VALUE, STATUSTEXT); the caller owns
the links. It does no socket I/O, but it is not pure: with ``save`` a path (as
``app.py`` passes ``--params FILE``), a PARAM_SET that is taken writes that file before
``handle`` returns (``store.save``: atomic, with fsync of the file and its folder).
Behaviour (https://mavlink.io/en/services/parameter.html, and PX4's where the
spec leaves a choice):

- A request is ours if target_system and target_component are 0 (all) or ours; other
  requests get no answer.
- REQUEST_LIST: one PARAM_VALUE per parameter, index 0..n-1 in table order (the spec
  asks the sender to pace them; the caller may).
- REQUEST_READ by name (param_index < 0) or by index. An unknown name or an index out
  of range has no value to send, so no PARAM_VALUE: the spec says the drone "should
  emit STATUSTEXT", and so does PX4; here an INFO text.
- SET of an unknown name: an INFO text only (PX4 does the same).
- SET of a known name is always answered with a PARAM_VALUE of the value in force:
  the new one if taken, the old one if refused (the spec's way to say "failed"),
  with a WARNING text saying why. Refused: a param_type other than REAL32 (every
  parameter here is a REAL32 and says so; an integer type would leave it unclear how
  the float field is encoded), a value that is not finite or out of range, a
  "disarmed" parameter while armed, and whatever the owner's ``apply`` refuses. A value
  equal to the current one (as float32) changes nothing and only gets its PARAM_VALUE.
- Taken: the value is the shortest decimal that gives the float32 received (a GCS's
  0.1 is stored as 0.1, not 0.100000001), persisted, and listed by ``pop_changes()``;
  a "reboot" parameter also gets an INFO text "...: applies after restart". A save
  that fails keeps the value (it is in force) and says so in a WARNING text.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from autopilot.links.mavlink import mavlink
from autopilot.parameters import store
from autopilot.parameters.table import PARAMS, ParamSpec

__all__ = ["ParamServer"]

M = mavlink
REAL32 = M.MAV_PARAM_TYPE_REAL32
STATUSTEXT_LEN = 50
Apply = Callable[[str, float], "str | None"]


def _name(raw) -> str:
    """A param_id as text: pymavlink gives str (bytes when the message was built here)."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\0", 1)[0]


def _from_wire(value: float) -> float:
    """The shortest decimal that rounds to the same float32 as `value`."""
    return float(str(np.float32(value)))


class ParamServer:
    """The current parameter values and the protocol that reads and sets them.

    Parameters
    ----------
    mav : a pymavlink MAVLink encoder (``autopilot.links.mavlink.encoder``); its source
        system and component are ours.
    defaults : every parameter's default (``table.defaults(config_dir)``).
    persisted : values loaded at start (``store.load``), over the defaults.
    save : called with all current values after each change, or a Path to save them to
        with ``store.save`` (only the non-default ones); None: not persisted.
    is_armed : True while armed ("disarmed" parameters are refused then).
    table : the parameters, in index order.
    """

    def __init__(self, mav, defaults: Mapping[str, float],
                 persisted: Mapping[str, float] | None = None,
                 save: Callable[[dict[str, float]], None] | Path | str | None = None,
                 is_armed: Callable[[], bool] = lambda: False,
                 table: tuple[ParamSpec, ...] = PARAMS):
        self._mav = mav
        self._table = tuple(table)
        self._index = {s.name: i for i, s in enumerate(self._table)}
        self._values = {s.name: float(defaults[s.name]) for s in self._table}
        for name, value in (persisted or {}).items():
            reason = self._table[self._index[name]].check(value)
            if reason:
                raise ValueError(f"persisted {reason}")
            self._values[name] = float(value)
        if isinstance(save, (str, Path)):
            path, base = Path(save), dict(defaults)
            save = lambda values: store.save(path, values, base)  # noqa: E731
        self._save = save
        self._is_armed = is_armed
        self._changes: list[str] = []

    @property
    def values(self) -> dict[str, float]:
        """A copy of the current values, name -> value, in table order."""
        return dict(self._values)

    def pop_changes(self) -> list[str]:
        """Names whose value was taken since the last call, in order, each once."""
        names, self._changes = list(dict.fromkeys(self._changes)), []
        return names

    def handle(self, msg, apply: Apply | None = None) -> list:
        """The messages answering `msg` (empty for anything not a PARAM request for us).

        `apply(name, value)` is asked before a PARAM_SET value is taken (``values``
        still holds the old one); it puts the value into effect, or for a "reboot"
        parameter only checks it, and returns None, or a reason to refuse (the value
        is then not taken, not persisted, and the reason is sent prefixed by the name).
        """
        kind = msg.get_type()
        if kind not in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET") \
                or msg.target_system not in (0, self._mav.srcSystem) \
                or msg.target_component not in (0, self._mav.srcComponent):
            return []
        if kind == "PARAM_REQUEST_LIST":
            return [self._value(i) for i in range(len(self._table))]
        if kind == "PARAM_REQUEST_READ":
            return self._read(msg)
        return self._set(msg, apply)

    def _read(self, msg) -> list:
        if msg.param_index >= 0:
            if msg.param_index < len(self._table):
                return [self._value(msg.param_index)]
            return [self._text(M.MAV_SEVERITY_INFO, f"unknown param index {msg.param_index}")]
        name = _name(msg.param_id)
        if name not in self._index:
            return [self._text(M.MAV_SEVERITY_INFO, f"unknown param: {name}")]
        return [self._value(self._index[name])]

    def _set(self, msg, apply: Apply | None) -> list:
        name = _name(msg.param_id)
        if name not in self._index:
            return [self._text(M.MAV_SEVERITY_INFO, f"unknown param: {name}")]
        i = self._index[name]
        s = self._table[i]
        if msg.param_type != REAL32:
            return self._refuse(i, f"{name}: type {msg.param_type}, not REAL32")
        value = _from_wire(msg.param_value)
        if np.float32(value) == np.float32(self._values[name]):
            return [self._value(i)]
        reason = s.check(value)
        if reason is None and s.applies == "disarmed" and self._is_armed():
            reason = f"{name}: only while disarmed"
        if reason is None and apply is not None:
            refusal = apply(name, value)
            reason = None if refusal is None else f"{name}: {refusal}"
        if reason is not None:
            return self._refuse(i, reason)
        self._values[name] = value
        self._changes.append(name)
        replies = [self._value(i)]
        if s.applies == "reboot":
            replies.append(self._text(M.MAV_SEVERITY_INFO, f"{name}: applies after restart"))
        if self._save is not None:
            try:
                self._save(dict(self._values))
            except OSError as e:
                replies.append(self._text(M.MAV_SEVERITY_WARNING,
                                          f"{name}: unsaved: {e.strerror or e}"))
        return replies

    def _refuse(self, i: int, reason: str) -> list:
        return [self._value(i), self._text(M.MAV_SEVERITY_WARNING, reason)]

    def _value(self, i: int):
        name = self._table[i].name
        return self._mav.param_value_encode(name.encode("ascii"), self._values[name], REAL32,
                                            len(self._table), i)

    def _text(self, severity: int, text: str):
        return self._mav.statustext_encode(
            severity, text[:STATUSTEXT_LEN].encode("ascii", "replace"))
