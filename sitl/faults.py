# faults.py - the simulator's fault model: --fault specs, their schedule, the lossy link (no I/O)
"""What ``python -m sitl --fault``, ``--link-loss`` and ``--link-delay-ms`` inject.

Pure: parsing into dataclasses, a schedule that says what is active at simulated time t,
the link's random draws and a delay line, all with times passed in. `sitl.server` wires
them into the plant, the sensors, the battery and the socket.

Faults (``--fault KIND@T[+DUR]``, repeatable). T and DUR are simulated seconds from the
simulator's clock start (frame k is at ``4 ms x k``). A fault applies to the frames whose
time t has ``T <= t < T + DUR`` (without ``+DUR``, to the end), so it starts on the first
frame at or after T (a window shorter than a frame may hold none). The kinds, modelled
on PX4's SITL failure injection (``failure <component> <type>``: ``off`` stops a sensor
publishing, ``wrong`` publishes plausible wrong values, ``garbage`` unusable ones):

- ``gps-loss``: the receiver goes silent, no HIL_GPS while active (PX4 ``failure gps
  off``). The receiver keeps tracking (its noise and bias keep stepping), so once it ends
  the fixes are exactly those a run without the fault gives.
- ``gps-glitch``: the reported position jumps 20 m (`GLITCH_M`) horizontally, on a bearing
  drawn once per glitch from the fault generator (PX4 ``failure gps wrong``); altitude,
  velocity, course and accuracy are untouched (the receiver does not know).
- ``baro-loss``, ``mag-loss``: the sensor's HIL_SENSOR ``fields_updated`` bits are not
  set while active and its fields keep the last published values (a dead driver stops
  publishing: PX4 ``failure baro off`` / ``mag off``). The sensor keeps sampling
  underneath, so after the fault its readings are those of a run without it.
- ``imu-nan``: accel and gyro fields are NaN, their bits still set (a driver publishing
  garbage: PX4 ``failure accel garbage``, in its most hostile form).
- ``motor:I:EFF``: rotor I (1 front, 2 left, 3 back, 4 right: the paper's numbering) gives
  EFF (0..1) of its thrust and of its reaction torque, so of its power too (a damaged
  propeller; EFF 0 is PX4's ``failure motor off -i I``). The rotor still spins at its
  commanded speed (same gyroscopic term). Two motor faults on one rotor multiply.
- ``battery:PCT``: on the first frame at or after T the pack's remaining charge drops to
  PCT % (0..100) of its capacity (its open-circuit voltage with it) and drains on from
  there; a pack already below PCT is left alone (a fault never charges it). A step, so
  ``+DUR`` is refused.

Overlapping glitches add their offsets. Bad specs raise `FaultSpecError` naming why; the
command line turns that into an argparse error (exit 2).

The link (``--link-loss P``, ``--link-delay-ms D[:J]``): each datagram on the simulator
link, each way, is dropped with probability P (0 <= P < 1), and, in real time only, held
back D ± J ms (uniform; J <= D, so never negative) without ever overtaking the one before
it (`DelayLine`).

Seeding: all fault randomness comes from generators of its own,
``np.random.default_rng([seed, FAULT_SEED_TAG, purpose])``, one per purpose (glitch
bearings, loss and delay each way), never from the sensor-noise generator: a flight
whose faults have not started yet is the same, byte for byte, as one without them.
"""
from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["Fault", "FaultState", "FaultSchedule", "FaultSpecError", "LinkDelay", "LinkModel",
           "DelayLine", "parse_fault", "parse_link_loss", "parse_link_delay", "KINDS",
           "GLITCH_M", "FAULT_SEED_TAG", "NO_FAULTS", "describe_link"]

#: The kinds ``--fault`` takes (motor and battery carry their parameters after a colon).
KINDS = ("gps-loss", "gps-glitch", "baro-loss", "mag-loss", "imu-nan", "motor", "battery")
GLITCH_M = 20.0                  # horizontal jump of a gps-glitch [m]
FAULT_SEED_TAG = 0x6661756C      # "faul": the fault generators' branch of --seed
_GLITCH, _LOSS_OUT, _LOSS_IN, _DELAY_OUT, _DELAY_IN = range(5)   # one generator each
_US = 1_000_000
_NEVER = 1 << 62                 # end of a fault without +DUR [us]


class FaultSpecError(ValueError):
    """A ``--fault``, ``--link-loss`` or ``--link-delay-ms`` value that cannot be used."""


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FaultSpecError(f"{what} is not a number: {text!r}") from None
    if not math.isfinite(value):
        raise FaultSpecError(f"{what} must be finite, got {text}")
    return value


@dataclass(frozen=True)
class Fault:
    """One ``--fault``: its kind, its window in simulated time, its parameters.

    Attributes
    ----------
    kind : str
        One of `KINDS`.
    start_s : float
        T [s] (>= 0).
    duration_s : float or None
        DUR [s] (> 0); None: to the end.
    rotor : int or None
        motor: rotor 1..4 (front, left, back, right).
    efficiency : float or None
        motor: the share of thrust and reaction torque left, 0..1.
    percent : float or None
        battery: the remaining charge it drops to [%], 0..100.
    spec : str
        The text it was parsed from (for the log).
    """

    kind: str
    start_s: float
    duration_s: float | None = None
    rotor: int | None = None
    efficiency: float | None = None
    percent: float | None = None
    spec: str = ""

    @property
    def start_us(self) -> int:
        return round(self.start_s * _US)

    @property
    def end_us(self) -> int:
        """First microsecond no longer covered (a very large number without +DUR)."""
        return _NEVER if self.duration_s is None else self.start_us + round(self.duration_s * _US)

    def describe(self) -> str:
        """One phrase for the log: what, from when, for how long."""
        if self.kind == "battery":
            return f"battery drops to {self.percent:g} % at t={self.start_s:.3f} s"
        what = (f"rotor {self.rotor} at {self.efficiency:g} of its thrust and torque"
                if self.kind == "motor" else self.kind)
        until = ("to the end" if self.duration_s is None
                 else f"until t={self.start_s + self.duration_s:.3f} s")
        return f"{what} from t={self.start_s:.3f} s {until}"


def _split_time(text: str, spec: str) -> tuple[float, float | None]:
    """``T[+DUR]``: the '+' that separates them is not an exponent's sign (1e+2)."""
    cut = next((i for i, ch in enumerate(text) if ch == "+" and i > 0
                and text[i - 1] not in "eE"), None)
    t_text, dur_text = (text, None) if cut is None else (text[:cut], text[cut + 1:])
    start = _number(t_text, f"{spec!r}: T")
    if start < 0.0:
        raise FaultSpecError(f"{spec!r}: T must be >= 0 s (simulated time from the clock "
                             f"start), got {t_text}")
    if dur_text is None:
        return start, None
    duration = _number(dur_text, f"{spec!r}: DUR")
    if duration <= 0.0:
        raise FaultSpecError(f"{spec!r}: DUR must be > 0 s, got {dur_text}")
    return start, duration


def parse_fault(spec: str) -> Fault:
    """One ``--fault`` value, ``KIND@T[+DUR]``, as a `Fault`.

    Raises
    ------
    FaultSpecError
        Unknown kind, T < 0, DUR <= 0, rotor outside 1..4, EFF outside [0, 1], PCT
        outside [0, 100], a non-finite number, or +DUR on a battery fault.
    """
    if spec.count("@") != 1:
        raise FaultSpecError(f"{spec!r}: expected KIND@T[+DUR], e.g. gps-loss@10+5")
    kind_text, time_text = spec.split("@")
    start, duration = _split_time(time_text, spec)
    parts = kind_text.split(":")
    kind, args = parts[0], parts[1:]
    if kind not in KINDS:
        raise FaultSpecError(f"{spec!r}: unknown fault {kind!r} (one of: gps-loss, "
                             f"gps-glitch, baro-loss, mag-loss, imu-nan, motor:I:EFF, "
                             f"battery:PCT)")
    if kind == "motor":
        if len(args) != 2:
            raise FaultSpecError(f"{spec!r}: a motor fault is motor:I:EFF (rotor 1..4, "
                                 f"efficiency 0..1), e.g. motor:1:0.5@20")
        try:
            rotor = int(args[0])
        except ValueError:
            raise FaultSpecError(f"{spec!r}: rotor I must be 1, 2, 3 or 4, got {args[0]!r}"
                                 ) from None
        if not 1 <= rotor <= 4:
            raise FaultSpecError(f"{spec!r}: rotor I must be 1..4 (front, left, back, "
                                 f"right), got {rotor}")
        eff = _number(args[1], f"{spec!r}: EFF")
        if not 0.0 <= eff <= 1.0:
            raise FaultSpecError(f"{spec!r}: EFF must be in [0, 1] (the share of thrust "
                                 f"left), got {args[1]}")
        return Fault(kind, start, duration, rotor=rotor, efficiency=eff, spec=spec)
    if kind == "battery":
        if len(args) != 1:
            raise FaultSpecError(f"{spec!r}: a battery fault is battery:PCT (0..100), "
                                 f"e.g. battery:15@60")
        pct = _number(args[0], f"{spec!r}: PCT")
        if not 0.0 <= pct <= 100.0:
            raise FaultSpecError(f"{spec!r}: PCT must be in [0, 100], got {args[0]}")
        if duration is not None:
            raise FaultSpecError(f"{spec!r}: a battery fault is a drop at T and takes no "
                                 f"+DUR (the charge does not come back)")
        return Fault(kind, start, None, percent=pct, spec=spec)
    if args:
        raise FaultSpecError(f"{spec!r}: {kind} takes no parameters")
    return Fault(kind, start, duration, spec=spec)


@dataclass(frozen=True)
class FaultState:
    """What is active at one instant (see the module docstring)."""

    gps_lost: bool = False
    glitch_en_m: tuple[float, float] | None = None   # (east, north) offset [m]
    baro_lost: bool = False
    mag_lost: bool = False
    imu_nan: bool = False
    rotor_efficiency: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)


NO_FAULTS = FaultState()


class FaultSchedule:
    """The faults of a run and, for a simulated time, what is active.

    Parameters
    ----------
    faults : sequence of Fault
    seed : int
        The run's ``--seed``; glitch bearings come from their own generator of it, one
        bearing per gps-glitch, drawn in the order the faults are given.
    """

    def __init__(self, faults: Sequence[Fault], seed: int):
        self.faults = tuple(faults)
        rng = np.random.default_rng([seed, FAULT_SEED_TAG, _GLITCH])
        self.bearings_rad = {i: float(rng.uniform(0.0, 2.0 * math.pi))
                             for i, f in enumerate(self.faults) if f.kind == "gps-glitch"}
        edges = set()
        for f in self.faults:
            edges.add(f.start_us)
            if f.end_us < _NEVER:
                edges.add(f.end_us)
        self._edges = sorted(edges)    # the state changes only at these times [us]

    def __bool__(self) -> bool:
        return bool(self.faults)

    def state(self, t_us: int) -> FaultState:
        """What is active at simulated time `t_us` [us]."""
        active = [(i, f) for i, f in enumerate(self.faults)
                  if f.kind != "battery" and f.start_us <= t_us < f.end_us]
        if not active:
            return NO_FAULTS
        kinds = {f.kind for _, f in active}
        eff = [1.0, 1.0, 1.0, 1.0]
        east = north = 0.0
        for i, f in active:
            if f.kind == "motor":
                eff[f.rotor - 1] *= f.efficiency
            elif f.kind == "gps-glitch":
                b = self.bearings_rad[i]
                east += GLITCH_M * math.sin(b)
                north += GLITCH_M * math.cos(b)
        return FaultState(gps_lost="gps-loss" in kinds,
                          glitch_en_m=(east, north) if "gps-glitch" in kinds else None,
                          baro_lost="baro-loss" in kinds, mag_lost="mag-loss" in kinds,
                          imu_nan="imu-nan" in kinds, rotor_efficiency=tuple(eff))

    def next_change_us(self, t_us: int) -> int:
        """The first time after `t_us` at which `state` may change (huge if never)."""
        i = bisect.bisect_right(self._edges, t_us)
        return self._edges[i] if i < len(self._edges) else _NEVER

    def edges(self, after_us: int, until_us: int) -> list[tuple[str, Fault]]:
        """The faults that start ("starts") or end ("ends") in (after_us, until_us]: a
        fault starts on the first frame at or after T, ends on the first at or after
        T + DUR. A battery fault only "starts"."""
        out = []
        for f in self.faults:
            if after_us < f.start_us <= until_us:
                out.append(("starts", f))
            if f.kind != "battery" and after_us < f.end_us <= until_us:
                out.append(("ends", f))
        return out

    def describe(self) -> str:
        """The schedule in one phrase, for the start line."""
        parts = []
        for i, f in enumerate(self.faults):
            text = f"{f.spec}: {f.describe()}"
            if i in self.bearings_rad:
                text += f", bearing {math.degrees(self.bearings_rad[i]):.1f} deg from north"
            parts.append(text)
        return "; ".join(parts)


# ---------------------------------------------------------------- the link

def parse_link_loss(text: str) -> float:
    """``--link-loss P``: 0 <= P < 1 (P = 1 would leave no link to speak of)."""
    p = _number(text, "P")
    if not 0.0 <= p < 1.0:
        raise FaultSpecError(f"P must be in [0, 1) (the share of datagrams dropped each "
                             f"way), got {text}")
    return p


@dataclass(frozen=True)
class LinkDelay:
    """``--link-delay-ms D[:J]``: each datagram held back D ± J ms, uniform."""

    delay_ms: float
    jitter_ms: float = 0.0

    def describe(self) -> str:
        return f"{self.delay_ms:g} ± {self.jitter_ms:g} ms"


def parse_link_delay(text: str) -> LinkDelay:
    """``D[:J]`` in ms: D >= 0, 0 <= J <= D (a datagram is never sent before it is)."""
    parts = text.split(":")
    if len(parts) > 2:
        raise FaultSpecError(f"expected D[:J] in ms, e.g. 20:10, got {text!r}")
    d = _number(parts[0], "D")
    j = _number(parts[1], "J") if len(parts) == 2 else 0.0
    if d < 0.0:
        raise FaultSpecError(f"D must be >= 0 ms, got {parts[0]}")
    if not 0.0 <= j <= d:
        raise FaultSpecError(f"J must be in [0, D] = [0, {d:g}] ms (D - J is the shortest "
                             f"delay), got {parts[1]}")
    return LinkDelay(d, j)


def describe_link(loss: float, delay: LinkDelay | None) -> str:
    """The link faults in one phrase ('' when there are none)."""
    parts = []
    if loss > 0.0:
        parts.append(f"link loss {100 * loss:g} % each way")
    if delay is not None:
        parts.append(f"link delay {delay.describe()} each way")
    return "; ".join(parts)


class LinkModel:
    """The link's random draws: whether a datagram is dropped, how long it is held.

    Parameters
    ----------
    loss : float
        Drop probability per datagram, each way (0 <= loss < 1).
    delay : LinkDelay or None
    seed : int
        The run's ``--seed``; each direction's loss and delay has its own generator, so
        that the downlink's drops do not depend on how many answers came in.

    Draws come in blocks (a numpy call per datagram would cost more than the rest).
    """

    _BLOCK = 1024

    def __init__(self, loss: float, delay: LinkDelay | None, seed: int):
        self.loss = float(loss)
        self.delay = delay
        gen = lambda purpose: np.random.default_rng([seed, FAULT_SEED_TAG, purpose])  # noqa: E731
        self._loss_rng = {"out": gen(_LOSS_OUT), "in": gen(_LOSS_IN)}
        self._delay_rng = {"out": gen(_DELAY_OUT), "in": gen(_DELAY_IN)}
        self._loss_draws = {"out": deque(), "in": deque()}
        self._delay_draws = {"out": deque(), "in": deque()}

    def drop(self, direction: str) -> bool:
        """Whether the next datagram going `direction` ("out" from the simulator, "in"
        to it) is lost."""
        if self.loss <= 0.0:
            return False
        draws = self._loss_draws[direction]
        if not draws:
            draws.extend(self._loss_rng[direction].random(self._BLOCK).tolist())
        return draws.popleft() < self.loss

    def delay_s(self, direction: str) -> float:
        """The next datagram's delay going `direction` [s], uniform in [D - J, D + J]."""
        d = self.delay
        if d is None:
            return 0.0
        draws = self._delay_draws[direction]
        if not draws:
            draws.extend(self._delay_rng[direction].uniform(-1.0, 1.0, self._BLOCK).tolist())
        return 1e-3 * (d.delay_ms + d.jitter_ms * draws.popleft())


class DelayLine:
    """A FIFO of items each due at its push time plus its delay, never before the item
    pushed ahead of it (order kept: a later datagram never overtakes an earlier one)."""

    def __init__(self):
        self._queue: deque = deque()
        self._last_due = -math.inf

    def __len__(self) -> int:
        return len(self._queue)

    def push(self, now_s: float, delay_s: float, item) -> float:
        """Queue `item`; returns its due time [s]."""
        due = max(now_s + delay_s, self._last_due)
        self._last_due = due
        self._queue.append((due, item))
        return due

    def next_due(self) -> float | None:
        """The due time of the item at the head [s], None when empty."""
        return self._queue[0][0] if self._queue else None

    def pop_one(self, now_s: float):
        """The head item if it is due by `now_s` (removed), else None."""
        q = self._queue
        return q.popleft()[1] if q and q[0][0] <= now_s else None

    def pop_due(self, now_s: float) -> list:
        """Every item due by `now_s`, in order."""
        out, q = [], self._queue
        while q and q[0][0] <= now_s:
            out.append(q.popleft()[1])
        return out
