# report.py - a circle flight's figures from the truth file and the autopilot's telemetry
"""The figures of report.json, computed from arrays (no I/O besides `read_truth_csv`).

Everything is put into the autopilot's local NED frame (x North, y East, z Down [m],
origin at the GPS_GLOBAL_ORIGIN it publishes):

- truth.csv (the simulator's ENU about ITS home, plus lat/lon/alt): the geodetic
  columns are converted to NED about the autopilot's origin with pymap3d, so the two
  processes need not share a home;
- POSITION_TARGET_LOCAL_NED (the reference) and LOCAL_POSITION_NED (the estimate),
  stamped with time_boot_ms on the simulated clock (= truth time_s * 1000), are
  interpolated onto the truth times, only inside the span they cover: cubic Hermite
  with the velocities both messages carry (on the paper's circle at 25 Hz the error is
  below R (w dt)^4 / 384 = 7e-10 m), linear where a series has no velocities.

The circle segment is the interval in which the mission's current item is the
LOITER_TURNS item (MISSION_CURRENT changes, stamped with the latest time_boot_ms
received before them), narrowed to the longest run of reference samples whose
horizontal distance from the circle's centre equals its radius within 1 cm. Laps come
from the reference's angle about the centre: lap k + 1 starts when it has turned
2 pi k since the circle began. Errors are TRUE position minus reference.
"""
from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy.interpolate import CubicHermiteSpline
import pymap3d

from experiments.metrics import rms_by_axis, tracking_figures

__all__ = ["FRAME", "ON_CIRCLE_TOLERANCE_M", "Series", "CircleSpec", "Telemetry", "CircleFit",
           "Analysis", "read_truth_csv", "geodetic_to_ned", "truth_ned", "item_interval",
           "circle_segment", "turned_angle", "lap_start_times", "radial_errors", "analyse",
           "describe_controller", "estimator_from_statustext", "controller_from_statustext",
           "disturbance_ff_from_statustext",
           "build_report", "strict_json",
           "format_table"]

FRAME = ("MAVLink local NED about the autopilot's GPS_GLOBAL_ORIGIN: x North, y East, "
         "z Down [m]; errors are true position minus reference")
#: The reference is on the circle when its horizontal distance from the centre is
#: the radius within this [m].
ON_CIRCLE_TOLERANCE_M = 0.01
LAP_TOLERANCE_TURNS = 1e-3
_TWO_PI = 2.0 * math.pi
_NAMED = {"saturated_fraction": "SAT_FRAC", "p50": "CYC_P50", "p99": "CYC_P99", "max": "CYC_MAX"}


# ---------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class Series:
    """A position stream: time_s (N,) [s, simulated], ned_m (N, 3) [m], sorted by time,
    and optionally its velocity vel_ned_m_s (N, 3) [m/s]."""

    time_s: np.ndarray
    ned_m: np.ndarray
    vel_ned_m_s: np.ndarray | None = None

    @classmethod
    def from_samples(cls, time_s: Sequence[float], ned_m: Sequence[Sequence[float]],
                     vel_ned_m_s: Sequence[Sequence[float]] | None = None) -> "Series":
        """Sort samples by time; of samples with equal time keep the one received last."""
        t = np.asarray(time_s, dtype=float).reshape(-1)
        p = np.asarray(ned_m, dtype=float).reshape(-1, 3)
        if len(t) != len(p):
            raise ValueError(f"{len(t)} times but {len(p)} positions")
        order = np.argsort(t, kind="stable")
        t, p = t[order], p[order]
        keep = np.r_[t[1:] != t[:-1], True] if len(t) else np.zeros(0, bool)
        v = None
        if vel_ned_m_s is not None:
            v = np.asarray(vel_ned_m_s, dtype=float).reshape(-1, 3)[order][keep]
        return cls(t[keep], p[keep], v)

    @classmethod
    def empty(cls) -> "Series":
        return cls(np.zeros(0), np.zeros((0, 3)))

    def __len__(self) -> int:
        return len(self.time_s)

    def at(self, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interpolation per axis at `time_s` (cubic Hermite with velocities, else
        linear); returns (values (M, 3), inside mask). Outside the span: NaN."""
        t = np.asarray(time_s, dtype=float)
        out = np.full((len(t), 3), np.nan)
        if len(self) == 0:
            return out, np.zeros(len(t), bool)
        inside = (t >= self.time_s[0]) & (t <= self.time_s[-1])
        if self.vel_ned_m_s is not None and len(self) > 1:
            out[inside] = CubicHermiteSpline(self.time_s, self.ned_m, self.vel_ned_m_s)(t[inside])
            return out, inside
        for k in range(3):
            out[inside, k] = np.interp(t[inside], self.time_s, self.ned_m[:, k])
        return out, inside


@dataclass(frozen=True)
class CircleSpec:
    """The mission's LOITER_TURNS item as the autopilot flies it.

    seq: its sequence number as uploaded; centre_ne_m: (North, East) of the centre in
    the autopilot's local frame [m]; radius_m: > 0 [m].
    """

    seq: int
    centre_ne_m: tuple[float, float]
    radius_m: float


@dataclass
class Telemetry:
    """What the ground station recorded, on the simulated clock unless named wall.

    mission_current: (time_s, seq) for every change of the current item, time_s being
    the latest time_boot_ms received before it. named_values: the last value of each
    NAMED_VALUE_FLOAT. sim/wall start: the first message carrying time_boot_ms;
    sim/wall end: the HEARTBEAT that showed the vehicle disarmed after the flight.
    origin: GPS_GLOBAL_ORIGIN (lat deg, lon deg, alt m AMSL).
    """

    reference: Series = field(default_factory=Series.empty)
    estimate: Series = field(default_factory=Series.empty)
    origin: tuple[float, float, float] | None = None
    mission_current: list[tuple[float, int]] = field(default_factory=list)
    named_values: dict[str, float] = field(default_factory=dict)
    estimator: str | None = None
    controller: str | None = None
    sim_start_s: float = math.nan
    sim_end_s: float = math.nan
    wall_start_s: float = math.nan
    wall_end_s: float = math.nan


def read_truth_csv(path: Path) -> dict[str, np.ndarray]:
    """truth.csv as {column name: float array} (columns: docs/mavlink_interface.md)."""
    with open(path) as f:
        header = f.readline().strip().split(",")
        if header == [""]:
            raise ValueError(f"{path}: empty file, no header row")
        rest = f.read()
    if rest.strip():
        data = np.loadtxt(io.StringIO(rest), delimiter=",", ndmin=2)
    else:
        data = np.zeros((0, len(header)))
    if data.shape[1] != len(header):
        raise ValueError(f"{path}: {data.shape[1]} values a row but {len(header)} column names")
    return {name: data[:, i] for i, name in enumerate(header)}


# ------------------------------------------------------------------------ geometry
def geodetic_to_ned(lat_deg, lon_deg, alt_m, origin: tuple[float, float, float]) -> np.ndarray:
    """(N, 3) NED [m] of geodetic points (deg, deg, m AMSL) about origin (lat, lon, alt)."""
    lat, lon, alt = (np.atleast_1d(np.asarray(v, dtype=float)) for v in (lat_deg, lon_deg, alt_m))
    n, e, d = pymap3d.geodetic2ned(lat, lon, alt, *origin)
    return np.column_stack([n, e, d])


def truth_ned(truth: dict[str, np.ndarray], origin: tuple[float, float, float]) -> np.ndarray:
    """The truth rows' geodetic position as (N, 3) NED about the autopilot's origin [m]."""
    return geodetic_to_ned(truth["lat_deg"], truth["lon_deg"], truth["alt_m"], origin)


def item_interval(mission_current: Iterable[tuple[float, int]], seq: int
                  ) -> tuple[float, float] | None:
    """(start, end) sim time during which item `seq` was current the first time.

    end is inf when the item was still current at the last change seen; None if it
    never was.
    """
    start = None
    for t, s in mission_current:
        if start is None and s == seq:
            start = float(t)
        elif start is not None and s != seq:
            return start, float(t)
    return None if start is None else (start, math.inf)


def _horizontal_distance(ned_m: np.ndarray, centre_ne_m: tuple[float, float]) -> np.ndarray:
    return np.hypot(ned_m[:, 0] - centre_ne_m[0], ned_m[:, 1] - centre_ne_m[1])


def circle_segment(reference: Series, circle: CircleSpec,
                   interval: tuple[float, float] | None,
                   tolerance_m: float = ON_CIRCLE_TOLERANCE_M) -> tuple[float, float] | None:
    """(start, end) sim time of the circle: the longest run of reference samples on the
    circle (|distance from centre - radius| <= tolerance_m) inside `interval`.

    With no interval (the item was never seen current) the whole stream is searched.
    None when no sample is on the circle.
    """
    t = reference.time_s
    if len(t) == 0:
        return None
    on = np.abs(_horizontal_distance(reference.ned_m, circle.centre_ne_m) - circle.radius_m) \
        <= tolerance_m
    if interval is not None:
        on &= (t >= interval[0]) & (t <= interval[1])
    if not on.any():
        return None
    # Runs of True: starts where on rises, ends where it falls.
    edges = np.diff(np.r_[0, on.astype(np.int8), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    best = int(np.argmax(ends - starts))
    return float(t[starts[best]]), float(t[ends[best]])


def _angle_about(ned_m: np.ndarray, centre_ne_m: tuple[float, float]) -> np.ndarray:
    """Unwrapped angle about the centre [rad], from North towards East (clockwise from above)."""
    return np.unwrap(np.arctan2(ned_m[:, 1] - centre_ne_m[1], ned_m[:, 0] - centre_ne_m[0]))


def turned_angle(ned_m: np.ndarray, centre_ne_m: tuple[float, float]) -> tuple[np.ndarray, float, float]:
    """Angle turned about the centre since the first sample, positive in the direction flown.

    Returns (turned (N,) [rad], start angle [rad], direction +1 clockwise / -1).
    """
    theta = _angle_about(ned_m, centre_ne_m)
    if len(theta) == 0:
        return theta, math.nan, 1.0
    direction = 1.0 if theta[-1] >= theta[0] else -1.0
    return direction * (theta - theta[0]), float(theta[0]), direction


def lap_start_times(time_s: np.ndarray, turned_rad: np.ndarray) -> list[float]:
    """Start time of each lap begun: lap k + 1 starts when 2 pi k has been turned.

    Linear interpolation between the samples on either side of each crossing. A lap
    counts as begun only past LAP_TOLERANCE_TURNS: the reference's angle, read from its
    positions, ends a one-lap circle at 1.0000005 turns, not a 2nd lap of 0.1 s.
    """
    t = np.asarray(time_s, dtype=float)
    if len(t) == 0:
        return []
    turned = np.maximum.accumulate(np.asarray(turned_rad, dtype=float))
    laps = max(1, math.ceil(turned[-1] / _TWO_PI - LAP_TOLERANCE_TURNS))
    starts = [float(t[0])]
    for k in range(1, laps):
        target = _TWO_PI * k
        i = int(np.searchsorted(turned, target, side="left"))
        if i >= len(t):
            break
        if i == 0 or turned[i] == turned[i - 1]:
            starts.append(float(t[i]))
        else:
            f = (target - turned[i - 1]) / (turned[i] - turned[i - 1])
            starts.append(float(t[i - 1] + f * (t[i] - t[i - 1])))
    return starts


def radial_errors(true_ned_m: np.ndarray, reference_circle: Series, circle: CircleSpec
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Timing-free errors of true positions against the circle the reference flies.

    radial: true horizontal distance from the centre minus the radius [m].
    height: true z minus the circle's z at the TRUE angle [m], where the circle's z(angle)
    is interpolated from the reference's own (angle turned, z) samples on the circle
    (the climb is a fixed function of the angle).
    """
    radial = _horizontal_distance(true_ned_m, circle.centre_ne_m) - circle.radius_m
    ref_turned, ref_start, direction = turned_angle(reference_circle.ned_m, circle.centre_ne_m)
    if len(ref_turned) == 0 or len(true_ned_m) == 0:
        return radial, np.full(len(true_ned_m), np.nan)
    # True angle on the same unwrapped branch as the reference's start.
    theta = _angle_about(true_ned_m, circle.centre_ne_m)
    theta += _TWO_PI * np.round((ref_start - theta[0]) / _TWO_PI)
    true_turned = direction * (theta - ref_start)
    monotone = np.maximum.accumulate(ref_turned)
    xp, first = np.unique(monotone, return_index=True)
    profile_z = np.interp(true_turned, xp, reference_circle.ned_m[first, 2])
    return radial, true_ned_m[:, 2] - profile_z


# ------------------------------------------------------------------------- analysis
@dataclass
class CircleFit:
    """Where and how the circle was flown (sim times [s], angles [rad])."""

    spec: CircleSpec
    start_s: float
    end_s: float
    lap_start_s: list[float]
    laps_flown: float
    segment_source: str        # "mission+geometry" or "geometry only"

    @property
    def steady_from_s(self) -> float:
        """Start of the second lap, inf if it never began."""
        return self.lap_start_s[1] if len(self.lap_start_s) > 1 else math.inf


@dataclass
class Analysis:
    """Truth, reference and estimate on the truth times, in local NED, and the figures."""

    time_s: np.ndarray            # truth times inside the reference's span [s]
    truth_ned_m: np.ndarray       # (M, 3)
    reference_ned_m: np.ndarray   # (M, 3)
    estimate_ned_m: np.ndarray    # (M, 3), NaN outside the estimate's span
    circle: CircleFit | None
    figures: dict
    notes: list[str]

    @property
    def error_ned_m(self) -> np.ndarray:
        return self.truth_ned_m - self.reference_ned_m


def _nan_axes() -> dict[str, float]:
    return rms_by_axis(np.zeros((0, 3)))


def analyse(truth: dict[str, np.ndarray] | None, telemetry: Telemetry,
            circle: CircleSpec | None) -> Analysis:
    """All figures that need the truth and the reference (see the module docstring)."""
    notes: list[str] = []
    figures = {"rms_error_m": _nan_axes(), "max_error_m": math.nan,
               "rms_error_steady_m": _nan_axes(), "estimator_rms_error_m": _nan_axes(),
               "radial_rms_m": {"radial": math.nan, "height": math.nan},
               "peak_rotor_speed_rad_s": math.nan}
    empty = np.zeros((0, 3))
    nothing = Analysis(np.zeros(0), empty, empty, empty, None, figures, notes)
    if truth is None:
        notes.append("no truth file: no tracking figures (run the simulator with --truth)")
        return nothing
    omegas = [truth[c] for c in ("omega1_rad_s", "omega2_rad_s", "omega3_rad_s", "omega4_rad_s")
              if c in truth]
    if omegas and len(omegas[0]):
        figures["peak_rotor_speed_rad_s"] = float(np.max(np.abs(np.vstack(omegas))))
    if telemetry.origin is None:
        notes.append("no GPS_GLOBAL_ORIGIN received: truth cannot be put into the local frame")
        return nothing
    t_truth = np.asarray(truth["time_s"], dtype=float)
    p_truth = truth_ned(truth, telemetry.origin)

    # Estimator: estimate vs truth over the whole armed flight.
    est, est_inside = telemetry.estimate.at(t_truth)
    armed = np.asarray(truth.get("armed", np.ones(len(t_truth)))) > 0.5
    use = armed & est_inside
    figures["estimator_rms_error_m"] = rms_by_axis(est[use] - p_truth[use])
    if not use.any():
        notes.append("no estimate (LOCAL_POSITION_NED) during the armed flight")

    ref, ref_inside = telemetry.reference.at(t_truth)
    if not ref_inside.any():
        notes.append("no reference (POSITION_TARGET_LOCAL_NED) during the truth file's span")
        return Analysis(t_truth[:0], empty, empty, empty, None, figures, notes)
    t, p_truth, ref, est = t_truth[ref_inside], p_truth[ref_inside], ref[ref_inside], est[ref_inside]
    if circle is None:
        notes.append("no LOITER_TURNS item: no circle figures")
        return Analysis(t, p_truth, ref, est, None, figures, notes)

    interval = item_interval(telemetry.mission_current, circle.seq)
    source = "mission+geometry"
    if interval is None:
        notes.append(f"mission item {circle.seq} (LOITER_TURNS) never reported current: "
                     "circle found from the reference's geometry alone")
        source = "geometry only"
    span = circle_segment(telemetry.reference, circle, interval)
    if span is None:
        notes.append(f"the reference never was on the {circle.radius_m:g} m circle about "
                     f"{circle.centre_ne_m} (within {ON_CIRCLE_TOLERANCE_M} m)")
        return Analysis(t, p_truth, ref, est, None, figures, notes)
    ref_t = telemetry.reference.time_s
    on_circle = (ref_t >= span[0]) & (ref_t <= span[1])
    ref_circle = Series(ref_t[on_circle], telemetry.reference.ned_m[on_circle])  # positions only
    turned, _, _ = turned_angle(ref_circle.ned_m, circle.centre_ne_m)
    laps_flown = float(turned.max() / _TWO_PI) if len(turned) else 0.0
    fit = CircleFit(circle, span[0], span[1], lap_start_times(ref_circle.time_s, turned),
                    laps_flown, source)

    seg = (t >= fit.start_s) & (t <= fit.end_s)
    tf = tracking_figures(t[seg], p_truth[seg], ref[seg], fit.steady_from_s)
    figures["rms_error_m"] = tf["rms_whole_m"]
    figures["rms_error_steady_m"] = tf["rms_steady_m"]
    figures["max_error_m"] = tf["max_error_m"]
    if math.isinf(fit.steady_from_s):
        notes.append("the circle has no second lap: no steady figures")
    radial, height = radial_errors(p_truth[seg], ref_circle, circle)
    figures["radial_rms_m"] = {"radial": _rms(radial), "height": _rms(height)}
    return Analysis(t, p_truth, ref, est, fit, figures, notes)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else math.nan


# --------------------------------------------------------------------------- report
def describe_controller(controller_toml: dict | None, flown: str | None = None) -> dict:
    """The `controller` entry: the law flown (the autopilot's start-up text says it,
    "+dob" when with the disturbance observer's feedforward; else the config's type)
    and the config's Q, R, loop rate, feedforward (and the LQI's integrator weights)."""
    c = controller_toml or {}
    name = flown or c.get("controller", {}).get("type", "lqr") + (
        "+dob" if (c.get("feedforward") or {}).get("disturbance") else "")
    entry = {"name": name,
             "Q_diag": c.get("lqr", {}).get("Q_diag"),
             "R_diag": c.get("lqr", {}).get("R_diag"),
             "rate_hz": c.get("loop", {}).get("rate_hz"),
             "feedforward": c.get("feedforward")}
    if name.removesuffix("+dob") == "lqi":
        entry["Q_integral_diag"] = c.get("lqi", {}).get("Q_integral_diag")
    return entry


_ESTIMATOR_TEXT = re.compile(r"\bestimator\s*[:=]?\s*([A-Za-z0-9_.+-]+)", re.IGNORECASE)


def estimator_from_statustext(text: str) -> str | None:
    """The estimator's name from a STATUSTEXT, else None.

    The word after "estimator" (optionally "estimator:" or "estimator="), as in the
    autopilot's start-up text "quadpilot: estimator complementary, LQR at 250 Hz".
    """
    m = _ESTIMATOR_TEXT.search(text.rstrip("\x00"))
    return m.group(1) if m else None


_CONTROLLER_TEXT = re.compile(r"\b(LQR|LQI|PID) at \d")


def disturbance_ff_from_statustext(text: str) -> bool:
    """The autopilot's start-up text saying its law flies with the disturbance
    observer's feedforward ("Disturbance feedforward on")."""
    return text.rstrip("\x00").startswith("Disturbance feedforward on")


def controller_from_statustext(text: str) -> str | None:
    """The law's name ("lqr", "lqi", "pid") from the autopilot's start-up text
    "quadpilot: estimator ekf, LQI at 250 Hz", else None."""
    m = _CONTROLLER_TEXT.search(text.rstrip("\x00"))
    return m.group(1).lower() if m else None


def build_report(analysis: Analysis, telemetry: Telemetry, *, seed: int | None,
                 sensors: str | None, laps: float, controller_toml: dict | None,
                 config: dict, mission: str | None = None, notes: Sequence[str] = ()) -> dict:
    """report.json as a dict (NaN where unknown; `strict_json` turns them into null)."""
    notes = list(notes) + list(analysis.notes)
    named = {}
    for key, name in _NAMED.items():
        value = telemetry.named_values.get(name)
        if value is None:
            notes.append(f"no NAMED_VALUE_FLOAT {name} received")
        named[key] = math.nan if value is None else float(value)
    sim = telemetry.sim_end_s - telemetry.sim_start_s
    wall = telemetry.wall_end_s - telemetry.wall_start_s
    if telemetry.estimator is None:
        notes.append("no STATUSTEXT 'estimator: NAME' received")
    fit = analysis.circle
    circle = None
    if fit is not None:
        circle = {"seq": fit.spec.seq, "centre_north_east_m": list(fit.spec.centre_ne_m),
                  "radius_m": fit.spec.radius_m, "start_s": fit.start_s, "end_s": fit.end_s,
                  "steady_from_s": fit.steady_from_s, "lap_start_s": fit.lap_start_s,
                  "laps_flown": fit.laps_flown, "segment": fit.segment_source}
    f = analysis.figures
    return {
        "frame": FRAME,
        "rms_error_m": f["rms_error_m"],
        "max_error_m": f["max_error_m"],
        "rms_error_steady_m": f["rms_error_steady_m"],
        "radial_rms_m": f["radial_rms_m"],
        "estimator_rms_error_m": f["estimator_rms_error_m"],
        "circle": circle,
        "sim_time_s": sim,
        "wall_time_s": wall,
        "real_time_factor": sim / wall if wall > 0 else math.nan,
        "peak_rotor_speed_rad_s": f["peak_rotor_speed_rad_s"],
        "saturated_fraction": named["saturated_fraction"],
        "autopilot_cycle_us": {k: named[k] for k in ("p50", "p99", "max")},
        "controller": describe_controller(controller_toml, telemetry.controller),
        "estimator": telemetry.estimator or "unknown",
        "seed": seed,
        "sensors": sensors,
        "laps": laps,
        "mission": mission,
        "config": config,
        "notes": notes,
    }


def strict_json(value):
    """`value` with NaN and inf as None and numpy types as Python ones (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return strict_json(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


def _fmt(v, unit: str = "", digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{digits}g}{unit}"
    return f"{v}{unit}"


def format_table(report: dict) -> str:
    """The report as a readable text table (for stdout)."""
    def axes(d):
        return " / ".join(_fmt(d.get(k)) for k in ("x", "y", "z", "xyz")) if d else "n/a"
    cyc = report.get("autopilot_cycle_us") or {}
    radial = report.get("radial_rms_m") or {}
    ctrl = report.get("controller") or {}
    circle = report.get("circle") or {}
    rows = [
        ("RMS error, circle, x / y / z / xyz [m]", axes(report.get("rms_error_m"))),
        ("RMS error, lap 2 on, x / y / z / xyz [m]", axes(report.get("rms_error_steady_m"))),
        ("max error, circle [m]", _fmt(report.get("max_error_m"))),
        ("radial / height RMS (timing-free) [m]",
         f"{_fmt(radial.get('radial'))} / {_fmt(radial.get('height'))}"),
        ("estimator RMS error, x / y / z / xyz [m]", axes(report.get("estimator_rms_error_m"))),
        ("laps asked / flown", f"{_fmt(report.get('laps'))} / {_fmt(circle.get('laps_flown'))}"),
        ("sim time / wall time [s]",
         f"{_fmt(report.get('sim_time_s'))} / {_fmt(report.get('wall_time_s'))}"),
        ("real-time factor", _fmt(report.get("real_time_factor"))),
        ("peak rotor speed [rad/s]", _fmt(report.get("peak_rotor_speed_rad_s"))),
        ("saturated fraction", _fmt(report.get("saturated_fraction"))),
        ("autopilot cycle p50 / p99 / max [us]",
         " / ".join(_fmt(cyc.get(k)) for k in ("p50", "p99", "max"))),
        ("controller / estimator", f"{ctrl.get('name', 'n/a')} / {report.get('estimator')}"),
        ("sensors / seed", f"{report.get('sensors')} / {report.get('seed')}"),
    ]
    width = max(len(name) for name, _ in rows)
    lines = [f"{name:<{width}}  {value}" for name, value in rows]
    lines += [f"note: {n}" for n in report.get("notes") or []]
    return "\n".join(lines)
