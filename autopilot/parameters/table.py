# table.py - the one table of MAVLink parameters: names, units, limits, defaults, effect
"""Every parameter a ground station can read and set, in a fixed order (index = position).

All values are floats (MAV_PARAM_TYPE_REAL32), in SI units. A default is either a
place in a config file, ``FromConfig("controller.toml", "lqr.Q_diag", 3)``, whose limits
are the very ``Limits`` the config loader checks (so a file value and a PARAM_SET obey
one rule), or the code default of the settings field the parameter sets (NavigatorSettings,
MissionDefaults, CommanderSettings), so no number is written twice.

``applies`` says when a new value takes effect:

- ``"live"``: at once (a speed or height is used by the next manoeuvre or mission
  planned; one already planned keeps the values it was planned with);
- ``"disarmed"``: at once, but it may only change while disarmed (new Q or R redesign
  the LQR gain K; a new idle speed changes the mixer's floor);
- ``"reboot"``: accepted and persisted, used from the next start on.

Names are PX4's where PX4 has the same thing (MAVSDK and ground stations read those),
ours otherwise (``LQR_*``), at most 16 characters.
"""
from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal, Mapping, NamedTuple

from autopilot.commander import CommanderSettings
from autopilot.failsafe import FailsafeSettings
from autopilot.config import ConfigError, Limits, lookup, number, read_toml
from autopilot.control.config import Q_LIMITS, R_LIMITS, RATE_LIMITS, ControllerConfig
from autopilot.mission.executor import MissionDefaults
from autopilot.navigator import TAKEOFF_HEIGHT_RANGE_M, NavigatorSettings
from autopilot.vehicle.params import VehicleParams

__all__ = ["FromConfig", "ParamSpec", "PARAMS", "spec", "defaults", "controller_config",
           "vehicle_params", "navigator_settings", "mission_defaults", "commander_settings"]

Applies = Literal["live", "disarmed", "reboot"]
_NAME = re.compile(r"[A-Z][A-Z0-9_]{0,15}")   # PX4 style, fits PARAM_VALUE's char[16]


class FromConfig(NamedTuple):
    """Where a default lives: a file in the config folder, a dotted TOML key, and the
    position in the list at that key (None: the value itself)."""

    file: str
    key: str
    index: int | None = None


def _num(v: float) -> str:
    """A short number for a 50-character status text: 1e+06 -> 1e6."""
    return f"{v:g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its name, unit, range, meaning, when it applies, its default."""

    name: str
    unit: str                          # SI, "" when dimensionless
    minimum: float
    maximum: float
    description: str
    applies: Applies
    default: float | FromConfig
    exclusive_minimum: bool = False    # True: the value must be strictly above `minimum`
    allowed: tuple[int, ...] | None = None   # an enumeration: only these values

    def __post_init__(self) -> None:
        if not _NAME.fullmatch(self.name):
            raise ValueError(f"parameter name {self.name!r}: 1..16 of A-Z, 0-9, _")
        if self.applies not in ("live", "disarmed", "reboot"):
            raise ValueError(f"{self.name}: applies {self.applies!r}")
        if not isinstance(self.default, FromConfig) and self.check(self.default):
            raise ValueError(f"default {self.check(self.default)}")

    def check(self, value: float) -> str | None:
        """Why `value` is not allowed (a status text of at most 50 characters), or None."""
        if not math.isfinite(value):
            return f"{self.name}: {value} not finite"
        if self.exclusive_minimum and value <= self.minimum:
            return f"{self.name}: {_num(value)} must be > {_num(self.minimum)}"
        if value < self.minimum:
            return f"{self.name}: {_num(value)} below min {_num(self.minimum)}"
        if value > self.maximum:
            return f"{self.name}: {_num(value)} above max {_num(self.maximum)}"
        if self.allowed is not None and value not in self.allowed:
            a = self.allowed
            consecutive = a == tuple(range(a[0], a[-1] + 1))
            return f"{self.name}: {_num(value)} not one of " + (
                f"{a[0]}..{a[-1]}" if consecutive and len(a) > 3 else ",".join(map(str, a)))
        return None

    def limits(self, key: str) -> Limits:
        """These limits as config ``Limits`` of `key` (so a ConfigError names the key)."""
        return Limits(key, self.unit, self.description, self.minimum, self.maximum,
                      self.exclusive_minimum)


def _from_config(name: str, limits: Limits, file: str, applies: Applies, description: str,
                 index: int | None = None) -> ParamSpec:
    """A parameter whose default and limits are those of a config-file value."""
    return ParamSpec(name, limits.unit, limits.minimum, limits.maximum, description, applies,
                     FromConfig(file, limits.key, index), limits.exclusive_minimum)


def _vehicle(name: str, field: str, applies: Applies, description: str) -> ParamSpec:
    """A parameter for a VehicleParams field, with that field's ``setting()`` limits."""
    found = next(f for f in dataclasses.fields(VehicleParams) if f.name == field)
    return _from_config(name, found.metadata["limits"], "vehicle.toml", applies, description)


_Q = (("PX", "x (East) position"), ("PY", "y (North) position"), ("PZ", "z (Up) position"),
      ("VX", "x velocity"), ("VY", "y velocity"), ("VZ", "z velocity"),
      ("ROLL", "roll angle"), ("PITCH", "pitch angle"), ("YAW", "yaw angle"),
      ("P", "roll rate p"), ("Q", "pitch rate q"), ("R", "yaw rate r"))
_R = (("T", "thrust T"), ("TX", "roll torque"), ("TY", "pitch torque"), ("TZ", "yaw torque"))
_REDESIGN = "; only while disarmed: a change redesigns the gain K"

PARAMS: tuple[ParamSpec, ...] = (
    *(_from_config(f"LQR_Q_{s}", Q_LIMITS, "controller.toml", "disarmed",
                   f"LQR weight on the {what} error (Q diagonal){_REDESIGN}", i)
      for i, (s, what) in enumerate(_Q)),
    *(_from_config(f"LQR_R_{s}", R_LIMITS, "controller.toml", "disarmed",
                   f"LQR weight on the {what} (R diagonal){_REDESIGN}", i)
      for i, (s, what) in enumerate(_R)),
    _from_config("LQR_RATE_HZ", RATE_LIMITS, "controller.toml", "reboot",
                 "Rate the discrete LQR loop is designed and checked for; the loop runs "
                 "once per simulator frame, so this must be the frame rate (250 Hz)"),
    _vehicle("MOT_SPD_MAX", "rotor_speed_max_rad_s", "reboot",
             "Rotor speed of a command of 1 (the command scale) and the mixer's ceiling; "
             "must match the simulator's vehicle.toml"),
    _vehicle("MOT_SPD_MIN", "rotor_speed_min_rad_s", "disarmed",
             "Armed idle rotor speed, the mixer's floor; only while disarmed"),
    ParamSpec("MIS_TAKEOFF_ALT", "m", *TAKEOFF_HEIGHT_RANGE_M,
              "Takeoff height above home when NAV_TAKEOFF gives none (MAVSDK "
              "Action.set_takeoff_altitude writes it) (NavigatorSettings.takeoff_altitude_m); "
              "at least 1 m, above the 0.5 m airborne height", "live",
              NavigatorSettings.takeoff_altitude_m),
    ParamSpec("RTL_RETURN_ALT", "m", 0.0, 150.0,
              "Return-to-launch climbs to this height above home if lower (MAVSDK "
              "Action.set_return_to_launch_altitude) (NavigatorSettings and "
              "MissionDefaults .rtl_altitude_m)", "live", NavigatorSettings.rtl_altitude_m),
    ParamSpec("MPC_XY_CRUISE", "m/s", 0.1, 20.0,
              "Cruise speed of lines: missions, return to launch, offboard (MAVSDK "
              "Action.set_maximum_speed) (NavigatorSettings and MissionDefaults "
              ".cruise_speed_m_s)", "live", NavigatorSettings.cruise_speed_m_s),
    ParamSpec("MPC_Z_V_AUTO_UP", "m/s", 0.1, 5.0,
              "Climb rate of takeoff, the return-to-launch climb, offboard climbs "
              "(NavigatorSettings and MissionDefaults .climb_rate_m_s)", "live",
              NavigatorSettings.climb_rate_m_s),
    ParamSpec("MPC_LAND_SPEED", "m/s", 0.1, 2.0,
              "Descent rate of every landing (LAND, return to launch, mission) and of "
              "offboard descents; there is no other descent, so no MPC_Z_V_AUTO_DN "
              "(NavigatorSettings.descent_rate_m_s, MissionDefaults.land_rate_m_s)", "live",
              NavigatorSettings.descent_rate_m_s),
    ParamSpec("COM_DISARM_LAND", "s", 0.0, 20.0,
              "Disarm this long after landing, simulated clock "
              "(CommanderSettings.auto_disarm_s)", "live", CommanderSettings.auto_disarm_s),
    ParamSpec("COM_DISARM_PRFLT", "s", 0.0, 60.0,
              "Disarm this long after arming if the vehicle has not taken off, simulated "
              "clock; 0: never (CommanderSettings.preflight_disarm_s)", "live",
              CommanderSettings.preflight_disarm_s),
    ParamSpec("FS_CRASH_CHECK", "", 0, 1,
              "Crash check (ArduPilot's): still within 1 m of home for 2 s, in the air "
              "with the reference over 1 m above or lying over 30 deg: 1 disarm, 0 off "
              "(CommanderSettings.crash_check)", "live", CommanderSettings.crash_check,
              allowed=(0, 1)),
    ParamSpec("COM_OF_LOSS_T", "s", 0.0, 60.0,
              "Offboard: no setpoint for this long (wall clock: it is the link's liveness) "
              "is a setpoint loss (CommanderSettings.offboard_loss_s)", "live",
              CommanderSettings.offboard_loss_s, exclusive_minimum=True),
    # The failsafes (autopilot/failsafe.py): PX4's names, meanings and ranges.
    ParamSpec("COM_DL_LOSS_T", "s", 5.0, 300.0,
              "No ground-station HEARTBEAT this long (wall clock) after one was seen is a "
              "datalink loss (FailsafeSettings.datalink_loss_s)", "live",
              FailsafeSettings.datalink_loss_s),
    ParamSpec("NAV_DLL_ACT", "", 0, 3,
              "Datalink loss in the air: 0 warn only, 1 Hold, 2 Return, 3 Land", "live",
              FailsafeSettings.datalink_action, allowed=(0, 1, 2, 3)),
    ParamSpec("COM_DLL_EXCEPT", "", 0, 7,
              "Datalink loss exceptions, a bitmask: bit 0 a mission flies on (bits 1, 2, "
              "PX4's offboard and hold, are accepted and ignored)", "live",
              FailsafeSettings.datalink_exceptions, allowed=tuple(range(8))),
    ParamSpec("BAT_LOW_THR", "", 0.12, 0.5,
              "Battery charge at which a warning is said (share of full)", "live",
              FailsafeSettings.battery_low),
    ParamSpec("BAT_CRIT_THR", "", 0.05, 0.5,
              "Battery charge at which COM_LOW_BAT_ACT acts; arming refused at or below it",
              "live", FailsafeSettings.battery_critical),
    ParamSpec("BAT_EMERGEN_THR", "", 0.03, 0.5,
              "Battery charge at which the vehicle lands where it is", "live",
              FailsafeSettings.battery_emergency),
    ParamSpec("COM_LOW_BAT_ACT", "", 0, 3,
              "Battery failsafe: 0 warn only, 2 Land at critical, 3 Return at critical and "
              "Land at emergency (PX4's values; 1 is not one)", "live",
              FailsafeSettings.low_battery_action, allowed=(0, 2, 3)),
    ParamSpec("COM_POS_FS_DELAY", "s", 1.0, 100.0,
              "Position invalid this long in the air: land on the barometric height",
              "live", FailsafeSettings.position_loss_s),
    ParamSpec("GF_MAX_HOR_DIST", "m", 0.0, 10000.0,
              "Geofence: the largest horizontal distance from home; 0 off. Mission items "
              "beyond it are refused at upload", "live", FailsafeSettings.fence_horizontal_m),
    ParamSpec("GF_MAX_VER_DIST", "m", 0.0, 10000.0,
              "Geofence: the largest height above home; 0 off. Mission items above it are "
              "refused at upload", "live", FailsafeSettings.fence_vertical_m),
    ParamSpec("GF_ACTION", "", 0, 5,
              "Geofence breach: 0 none, 1 warn, 2 Hold, 3 Return, 4 terminate, 5 Land",
              "live", FailsafeSettings.fence_action, allowed=(0, 1, 2, 3, 4, 5)),
    *(spec for a, axis in (("R", "roll"), ("P", "pitch")) for spec in (
        ParamSpec(f"FD_FAIL_{a}", "deg", 0.0, 180.0,
                  f"Failure detector: {axis} beyond this for FD_FAIL_{a}_TTRI terminates "
                  "the flight (motors off); 0 off", "live",
                  getattr(FailsafeSettings, f"fail_{axis}_deg")),
        ParamSpec(f"FD_FAIL_{a}_TTRI", "s", 0.02, 5.0,
                  f"Failure detector: how long the {axis} must stay beyond FD_FAIL_{a}",
                  "live", getattr(FailsafeSettings, f"fail_{axis}_s")))),
)

_BY_NAME = {s.name: s for s in PARAMS}
_Q_NAMES = tuple(f"LQR_Q_{s}" for s, _ in _Q)
_R_NAMES = tuple(f"LQR_R_{s}" for s, _ in _R)
# name -> field of the settings each parameter sets
_VEHICLE = {"MOT_SPD_MAX": "rotor_speed_max_rad_s", "MOT_SPD_MIN": "rotor_speed_min_rad_s"}
_NAVIGATOR = {"MIS_TAKEOFF_ALT": "takeoff_altitude_m", "RTL_RETURN_ALT": "rtl_altitude_m",
              "MPC_XY_CRUISE": "cruise_speed_m_s", "MPC_Z_V_AUTO_UP": "climb_rate_m_s",
              "MPC_LAND_SPEED": "descent_rate_m_s"}
_MISSION = {"RTL_RETURN_ALT": "rtl_altitude_m", "MPC_XY_CRUISE": "cruise_speed_m_s",
            "MPC_Z_V_AUTO_UP": "climb_rate_m_s", "MPC_LAND_SPEED": "land_rate_m_s"}
_COMMANDER = {"COM_DISARM_LAND": "auto_disarm_s", "COM_DISARM_PRFLT": "preflight_disarm_s",
              "COM_OF_LOSS_T": "offboard_loss_s", "FS_CRASH_CHECK": "crash_check"}
_FAILSAFE = {"COM_DL_LOSS_T": "datalink_loss_s", "NAV_DLL_ACT": "datalink_action",
             "COM_DLL_EXCEPT": "datalink_exceptions", "BAT_LOW_THR": "battery_low",
             "BAT_CRIT_THR": "battery_critical", "BAT_EMERGEN_THR": "battery_emergency",
             "COM_LOW_BAT_ACT": "low_battery_action", "COM_POS_FS_DELAY": "position_loss_s",
             "GF_MAX_HOR_DIST": "fence_horizontal_m", "GF_MAX_VER_DIST": "fence_vertical_m",
             "GF_ACTION": "fence_action", "FD_FAIL_R": "fail_roll_deg",
             "FD_FAIL_P": "fail_pitch_deg", "FD_FAIL_R_TTRI": "fail_roll_s",
             "FD_FAIL_P_TTRI": "fail_pitch_s"}


def spec(name: str) -> ParamSpec:
    """The parameter called `name` (KeyError if there is none)."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"no parameter {name!r}") from None


def defaults(config_dir: Path | str, table: tuple[ParamSpec, ...] = PARAMS) -> dict[str, float]:
    """Every parameter's default, in table order, reading the config files in `config_dir`.

    A config value outside its parameter's limits is a ConfigError naming file and key.
    """
    files: dict[Path, dict] = {}
    out = {}
    for s in table:
        if not isinstance(s.default, FromConfig):
            out[s.name] = float(s.default)
            continue
        src = s.default
        path = Path(config_dir) / src.file
        if path not in files:
            files[path] = read_toml(path)
        value, key = lookup(files[path], src.key, path), src.key
        if src.index is not None:
            if not isinstance(value, list) or len(value) <= src.index:
                raise ConfigError(f"{path}: '{src.key}' must be a list of at least "
                                  f"{src.index + 1} numbers, got {value!r}")
            value, key = value[src.index], f"{src.key}[{src.index}]"
        out[s.name] = number(value, s.limits(key), path)
    return out


def _fields(values: Mapping[str, float], names: Mapping[str, str]) -> dict[str, float]:
    return {field: float(values[name]) for name, field in names.items()}


def controller_config(base: ControllerConfig, values: Mapping[str, float]) -> ControllerConfig:
    """`base` (the feedforward switches) with Q, R and the rate from `values`."""
    return replace(base, q_diag=tuple(float(values[n]) for n in _Q_NAMES),
                   r_diag=tuple(float(values[n]) for n in _R_NAMES),
                   rate_hz=float(values["LQR_RATE_HZ"]))


def vehicle_params(base: VehicleParams, values: Mapping[str, float]) -> VehicleParams:
    """`base` with the rotor speed limits from `values`; ConfigError if they cannot fly
    (idle not below the maximum, or a maximum below hover)."""
    return base.replace(**_fields(values, _VEHICLE))


def navigator_settings(values: Mapping[str, float]) -> NavigatorSettings:
    return replace(NavigatorSettings(), **_fields(values, _NAVIGATOR))


def mission_defaults(values: Mapping[str, float]) -> MissionDefaults:
    """MissionDefaults with speeds and RTL height from `values` (the rest: code defaults)."""
    return replace(MissionDefaults(), **_fields(values, _MISSION))


def commander_settings(values: Mapping[str, float]) -> CommanderSettings:
    """CommanderSettings (and its FailsafeSettings) from `values`."""
    return replace(CommanderSettings(), **_fields(values, _COMMANDER),
                   failsafe=replace(FailsafeSettings(), **_fields(values, _FAILSAFE)))
