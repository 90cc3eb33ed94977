# sensors.py - the simulator's sensor models (IMU, magnetometer, barometer, GPS) and their config
"""Sensor models: the true state in, what each sensor reports out, in MAVLink's frames.

Pure classes: no I/O, no clock, no global random state. Each model gets its own seeded
``numpy.random.Generator`` (the `SensorSuite` spawns one per sensor from the run's
generator, so adding a sensor never changes the noise of the others) and is called
with the true quantities it measures:

- `Imu`: specific force and body rates (body FLU) -> accel [m/s^2], gyro [rad/s] in
  body FRD, every frame.
- `Magnetometer`: the Earth's field at home (`earth_field_ned`) -> body FRD [gauss].
- `Barometer`: true altitude AMSL -> ISA pressure [hPa], pressure altitude [m AMSL],
  temperature [degC].
- `Gps`: (delayed) true geodetic position and ENU velocity -> `GpsFix` (NED
  velocity, course).

Noise models (all figures from the profile; every process draws from its own child
generator, in blocks, and hands out plain floats):

- IMU (every frame, 250 Hz): white noise from a density (sigma = density x sqrt(rate)),
  a turn-on bias drawn once per seed, a bias random walk (step sigma = walk x sqrt(dt)),
  and vibration noise scaled by (mean rotor speed / maximum)^2.
- Barometer (50 Hz): white noise plus a first-order Gauss-Markov drift, as altitude.
- Magnetometer (50 Hz): white noise.
- GPS (10 Hz): the true state ``latency_s`` ago (the `SensorSuite` keeps the history),
  plus a Gauss-Markov position bias and white position and velocity noise; eph/epv are
  the position's total 1 sigma.

Profiles live in ``config/sensors.toml`` as ``[profiles.NAME.imu|mag|baro|gps]``;
`load_sensor_config` validates every value and names the key of a bad one.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.config import CONFIG_DIR, ConfigError, Limits, lookup, number, read_toml, setting
from autopilot.vehicle.frames import quat_enu_flu_to_ned_frd, quat_to_rotation
from sitl.geodesy import GeodeticTrack, Home

__all__ = [
    "ImuConfig", "MagConfig", "BaroConfig", "GpsConfig", "SensorProfile", "MagneticField",
    "SensorConfig", "load_sensor_config",
    "WhiteNoise", "GaussMarkov", "Imu", "Magnetometer", "Barometer", "Gps", "GpsFix", "SensorSuite",
    "earth_field_ned", "isa_pressure_pa", "isa_altitude_m", "isa_temperature_c",
    "FIELDS_ACCEL", "FIELDS_GYRO", "FIELDS_MAG", "FIELDS_BARO",
]

# HIL_SENSOR.fields_updated bits (MAVLink HIL_SENSOR_UPDATED_*).
FIELDS_ACCEL = 0x7          # xacc, yacc, zacc
FIELDS_GYRO = 0x38          # xgyro, ygyro, zgyro
FIELDS_MAG = 0x1C0          # xmag, ymag, zmag
FIELDS_BARO = 0x200 | 0x800 | 0x1000  # abs_pressure, pressure_alt, temperature

# International Standard Atmosphere, troposphere (ISO 2533 / ICAO).
ISA_P0_PA = 101325.0        # sea-level pressure [Pa]
ISA_T0_K = 288.15           # sea-level temperature [K]
ISA_LAPSE_K_M = 0.0065      # temperature lapse rate [K/m]
_G0, _M_AIR, _R_GAS = 9.80665, 0.0289644, 8.3144598   # [m/s^2], [kg/mol], [J/(mol K)]
ISA_EXPONENT = _G0 * _M_AIR / (_R_GAS * ISA_LAPSE_K_M)  # 5.2559 [-]


# ---------------------------------------------------------------- config

# sensors.toml's limits are inclusive unless a field says otherwise
_setting = functools.partial(setting, exclusive_minimum=False)


@dataclass(frozen=True)
class ImuConfig:
    """Accelerometer and gyroscope, sampled every sensor frame (250 Hz).

    Per axis: reading = truth + turn-on bias + random-walk bias + white noise
    + vibration noise. White noise is given as a density and becomes a per-sample sigma
    ``density * sqrt(rate)``; the bias random walk steps by ``walk * sqrt(dt)`` a frame.
    """

    accel_noise_density: float = _setting(
        "accel_noise_density", "m/s^2/sqrt(Hz)", "accelerometer white-noise density")
    accel_turn_on_bias_m_s2: float = _setting(
        "accel_turn_on_bias_m_s2", "m/s^2", "accelerometer turn-on bias, 1 sigma (once a seed)")
    accel_random_walk: float = _setting(
        "accel_random_walk", "m/s^3/sqrt(Hz)", "accelerometer bias random walk")
    gyro_noise_density: float = _setting(
        "gyro_noise_density", "rad/s/sqrt(Hz)", "gyroscope white-noise density")
    gyro_turn_on_bias_rad_s: float = _setting(
        "gyro_turn_on_bias_rad_s", "rad/s", "gyroscope turn-on bias, 1 sigma (once a seed)")
    gyro_random_walk: float = _setting(
        "gyro_random_walk", "rad/s^2/sqrt(Hz)", "gyroscope bias random walk")
    vibration_accel_m_s2: float = _setting(
        "vibration_accel_m_s2", "m/s^2",
        "accelerometer vibration noise at full rotor speed, 1 sigma per sample")
    vibration_gyro_rad_s: float = _setting(
        "vibration_gyro_rad_s", "rad/s",
        "gyroscope vibration noise at full rotor speed, 1 sigma per sample")


@dataclass(frozen=True)
class MagConfig:
    """Magnetometer."""

    rate_hz: float = _setting("rate_hz", "Hz", "update rate (must divide 250 Hz)",
                              exclusive_minimum=True)
    noise_gauss: float = _setting("noise_gauss", "gauss", "white noise per axis, 1 sigma")


@dataclass(frozen=True)
class BaroConfig:
    """Barometer (noise and drift expressed as altitude)."""

    rate_hz: float = _setting("rate_hz", "Hz", "update rate (must divide 250 Hz)",
                              exclusive_minimum=True)
    noise_m: float = _setting("noise_m", "m", "white noise of the pressure altitude, 1 sigma")
    drift_m: float = _setting("drift_m", "m",
                              "Gauss-Markov drift of the pressure altitude, stationary 1 sigma")
    drift_time_constant_s: float = _setting("drift_time_constant_s", "s",
                                            "correlation time of the drift", maximum=1e6,
                                            exclusive_minimum=True)


@dataclass(frozen=True)
class GpsConfig:
    """GPS receiver (3D fix always).

    Position = true position ``latency_s`` ago + Gauss-Markov bias + white noise;
    velocity = true velocity ``latency_s`` ago + white noise. The reported accuracy
    (HIL_GPS eph/epv) is the position's total 1 sigma per axis,
    sqrt(noise^2 + bias^2), at least 1 cm.
    """

    rate_hz: float = _setting("rate_hz", "Hz", "update rate (must divide 250 Hz)",
                              exclusive_minimum=True)
    horizontal_noise_m: float = _setting("horizontal_noise_m", "m",
                                         "white noise per horizontal axis, 1 sigma")
    vertical_noise_m: float = _setting("vertical_noise_m", "m", "white noise of altitude, 1 sigma")
    horizontal_bias_m: float = _setting(
        "horizontal_bias_m", "m",
        "Gauss-Markov position bias per horizontal axis, stationary 1 sigma")
    vertical_bias_m: float = _setting(
        "vertical_bias_m", "m", "Gauss-Markov altitude bias, stationary 1 sigma")
    bias_time_constant_s: float = _setting("bias_time_constant_s", "s",
                                           "correlation time of the position bias",
                                           maximum=1e6, exclusive_minimum=True)
    velocity_noise_m_s: float = _setting("velocity_noise_m_s", "m/s",
                                         "white noise per velocity axis, 1 sigma")
    latency_s: float = _setting("latency_s", "s",
                                "age of the true state a fix describes", maximum=0.5)
    satellites: float = _setting("satellites", "", "satellites visible (integer)",
                                 maximum=254.0)

    @property
    def eph_m(self) -> float:
        """Reported horizontal accuracy [m]: total 1 sigma per axis, at least 1 cm."""
        return max(0.01, math.hypot(self.horizontal_noise_m, self.horizontal_bias_m))

    @property
    def epv_m(self) -> float:
        """Reported vertical accuracy [m]: total 1 sigma, at least 1 cm."""
        return max(0.01, math.hypot(self.vertical_noise_m, self.vertical_bias_m))


@dataclass(frozen=True)
class SensorProfile:
    """One named set of sensor settings (``[profiles.NAME.*]``)."""

    name: str
    imu: ImuConfig
    mag: MagConfig
    baro: BaroConfig
    gps: GpsConfig


@dataclass(frozen=True)
class MagneticField:
    """The Earth's magnetic field at home (``[magnetic_field]``)."""

    declination_deg: float = _setting("declination_deg", "deg",
                                      "declination, east of true north positive", -180.0, 180.0)
    inclination_deg: float = _setting("inclination_deg", "deg", "inclination, down positive",
                                      -90.0, 90.0)
    intensity_gauss: float = _setting("intensity_gauss", "gauss", "total intensity",
                                      maximum=1.0, exclusive_minimum=True)


@dataclass(frozen=True)
class SensorConfig:
    """Everything ``config/sensors.toml`` says, for the chosen profile."""

    home: Home
    field: MagneticField
    profile: SensorProfile
    profiles: tuple[str, ...]  # every profile the file defines


_HOME_LIMITS = (Limits("home.lat_deg", "deg", "home latitude", -90.0, 90.0),
                Limits("home.lon_deg", "deg", "home longitude", -180.0, 180.0),
                Limits("home.alt_m", "m", "home altitude AMSL", -500.0, 9000.0))
_SENSOR_TABLES = {"imu": ImuConfig, "mag": MagConfig, "baro": BaroConfig, "gps": GpsConfig}


def _load_table(cls: type, table: dict[str, Any], prefix: str, path: Path):
    """Dataclass `cls` from the TOML table at dotted `prefix`; unknown keys are errors."""
    sub = lookup(table, prefix, path)
    if not isinstance(sub, dict):
        raise ConfigError(f"{path}: '{prefix}' must be a table")
    values = {}
    known = set()
    for f in dataclasses.fields(cls):
        limits: Limits = f.metadata["limits"]
        known.add(limits.key)
        full = dataclasses.replace(limits, key=f"{prefix}.{limits.key}")
        values[f.name] = number(lookup(table, full.key, path), full, path)
    for key in sub:
        if key not in known:
            raise ConfigError(f"{path}: unknown key '{prefix}.{key}'")
    return cls(**values)


def _check_rate(rate_hz: float, key: str, frame_rate_hz: float, path: Path) -> None:
    ratio = frame_rate_hz / rate_hz
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(f"{path}: '{key}' = {rate_hz} Hz must divide the "
                          f"{frame_rate_hz:g} Hz sensor frame rate")


def load_sensor_config(profile: str, path: Path | str | None = None,
                       frame_rate_hz: float = 250.0) -> SensorConfig:
    """Read and validate ``sensors.toml`` and pick one profile.

    Parameters
    ----------
    profile : str
        Name of a ``[profiles.NAME]`` table (``perfect``, ``gps``, ``rtk`` are shipped).
    path : path-like, optional
        The file; default the project's ``config/sensors.toml``.
    frame_rate_hz : float
        Sensor frame rate [Hz]; every sensor rate must divide it.

    Raises
    ------
    ConfigError
        Naming the file and the key of a missing, unknown or bad value, or the profile
        and the profiles that exist.
    """
    path = Path(path) if path is not None else CONFIG_DIR / "sensors.toml"
    table = read_toml(path)
    lat, lon, alt = (number(lookup(table, lim.key, path), lim, path) for lim in _HOME_LIMITS)
    mag_field = _load_table(MagneticField, table, "magnetic_field", path)
    profiles = lookup(table, "profiles", path)
    if not isinstance(profiles, dict) or not profiles:
        raise ConfigError(f"{path}: 'profiles' must hold at least one [profiles.NAME] table")
    if profile not in profiles:
        raise ConfigError(f"{path}: no sensor profile '{profile}' "
                          f"(defined: {', '.join(sorted(profiles))})")
    prefix = f"profiles.{profile}"
    for key in lookup(table, prefix, path):
        if key not in _SENSOR_TABLES:
            raise ConfigError(f"{path}: unknown sensor table '{prefix}.{key}' "
                              f"(expected {', '.join(_SENSOR_TABLES)})")
    parts = {name: _load_table(cls, table, f"{prefix}.{name}", path)
             for name, cls in _SENSOR_TABLES.items()}
    for name in ("mag", "baro", "gps"):
        _check_rate(parts[name].rate_hz, f"{prefix}.{name}.rate_hz", frame_rate_hz, path)
    if parts["gps"].satellites != int(parts["gps"].satellites):
        raise ConfigError(f"{path}: '{prefix}.gps.satellites' must be an integer, "
                          f"got {parts['gps'].satellites}")
    return SensorConfig(Home(lat, lon, alt), mag_field, SensorProfile(profile, **parts),
                        tuple(sorted(profiles)))


# ---------------------------------------------------------------- physics of the sensors

def earth_field_ned(f: MagneticField) -> tuple[float, float, float]:
    """The field vector in world NED [gauss] from declination, inclination, intensity.

    North = F cos(I) cos(D), East = F cos(I) sin(D), Down = F sin(I).
    """
    d, i = math.radians(f.declination_deg), math.radians(f.inclination_deg)
    h = f.intensity_gauss * math.cos(i)
    return h * math.cos(d), h * math.sin(d), f.intensity_gauss * math.sin(i)


def isa_pressure_pa(alt_amsl_m: float) -> float:
    """ISA static pressure at an altitude AMSL [Pa] (troposphere, below 11 km)."""
    return ISA_P0_PA * (1.0 - ISA_LAPSE_K_M * alt_amsl_m / ISA_T0_K) ** ISA_EXPONENT


def isa_altitude_m(pressure_pa: float) -> float:
    """ISA pressure altitude [m AMSL] of a static pressure [Pa]; inverse of `isa_pressure_pa`."""
    return ISA_T0_K / ISA_LAPSE_K_M * (1.0 - (pressure_pa / ISA_P0_PA) ** (1.0 / ISA_EXPONENT))


def isa_temperature_c(alt_amsl_m: float) -> float:
    """ISA air temperature at an altitude AMSL [degC]."""
    return ISA_T0_K - ISA_LAPSE_K_M * alt_amsl_m - 273.15


# ---------------------------------------------------------------- models

class WhiteNoise:
    """Independent zero-mean Gaussian samples, one vector per call.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of the samples (owned by this noise source from now on).
    sigmas : sequence of float
        Standard deviation of each component, in its unit.
    block : int
        Rows drawn per numpy call (a per-sample numpy call costs more than the model).

    Notes
    -----
    All-zero sigmas draw nothing and return zeros, so the ``perfect`` profile costs no
    random numbers. Samples are plain Python floats (numpy scalars must never reach the
    simulator's state: they make every RK4 step several times slower).
    """

    __slots__ = ("_rng", "_sigmas", "_zeros", "_rows", "_next", "_block", "_zero")

    def __init__(self, rng: np.random.Generator, sigmas, block: int = 250):
        self._rng = rng
        self._sigmas = np.array([float(s) for s in sigmas])
        # A plain bool: numpy's any() on every call cost ~3 us (about 3 calls a frame).
        self._zero = not any(float(s) for s in sigmas)
        self._zeros = [0.0] * len(self._sigmas)
        self._block = block
        self._rows: list[list[float]] = []
        self._next = 0

    @property
    def is_zero(self) -> bool:
        """True when every sigma is zero."""
        return self._zero

    def __call__(self) -> list[float]:
        """The next noise vector (a new list, or the shared zeros: do not modify)."""
        if self._zero:
            return self._zeros
        if self._next >= len(self._rows):
            self._rows = (self._rng.standard_normal((self._block, len(self._sigmas)))
                          * self._sigmas).tolist()
            self._next = 0
        row = self._rows[self._next]
        self._next += 1
        return row


class GaussMarkov:
    """First-order Gauss-Markov processes (exponentially correlated noise), one vector a call.

    x[k+1] = a x[k] + sqrt(1 - a^2) sigma w[k], a = exp(-dt / tau), w white N(0, 1);
    x[0] is drawn from the stationary N(0, sigma^2), so the process is stationary from the
    first sample: standard deviation sigma, autocorrelation exp(-|lag| / tau).

    Parameters
    ----------
    rng : numpy.random.Generator
        Owned from now on (two children are spawned: the start value and the steps).
    sigmas : sequence of float
        Stationary standard deviation of each component.
    time_constant_s : float
        Correlation time tau [s] (> 0).
    dt_s : float
        Time between calls [s].
    block : int
        Rows of white noise drawn per numpy call.
    """

    __slots__ = ("_a", "_x", "_noise", "_zero")

    def __init__(self, rng: np.random.Generator, sigmas, time_constant_s: float, dt_s: float,
                 block: int = 250):
        sig = [float(s) for s in sigmas]
        self._zero = not any(sig)
        self._a = math.exp(-float(dt_s) / float(time_constant_s))
        c = math.sqrt(1.0 - self._a * self._a)
        r_start, r_step = rng.spawn(2)
        self._x = ([0.0] * len(sig) if self._zero else
                   (r_start.standard_normal(len(sig)) * np.array(sig)).tolist())
        self._noise = WhiteNoise(r_step, [c * s for s in sig], block)

    def __call__(self) -> list[float]:
        """The current value (plain floats; do not modify), then one step on."""
        x = self._x
        if self._zero:
            return x
        a = self._a
        self._x = [a * xi + wi for xi, wi in zip(x, self._noise())]
        return x


#: Full-scale ranges of the simulated IMU (a usual MEMS part's, e.g. the ICM-42688's
#: +-16 g and +-2000 deg/s): a reading beyond them saturates there, as the real one does
#: (a vehicle spinning on a stopped rotor reads the range, not its true rate).
ACCEL_RANGE_M_S2 = 16 * 9.80665
GYRO_RANGE_RAD_S = math.radians(2000.0)


def _clip(v: float, limit: float) -> float:
    return limit if v > limit else (-limit if v < -limit else v)


class Imu:
    """Accelerometer and gyroscope in body FRD.

    Per axis: truth + turn-on bias (drawn once) + random-walk bias + white noise
    + vibration noise x (mean rotor speed / maximum)^2, saturated at the part's range
    (ACCEL_RANGE_M_S2, GYRO_RANGE_RAD_S).

    Parameters
    ----------
    config : ImuConfig
    rng : numpy.random.Generator
        Owned from now on; one child each for the white noise, the turn-on bias, the
        bias walk and the vibration, so that switching one on leaves the others alone.
    rate_hz : float
        Sample rate [Hz]: converts the densities (sigma = density x sqrt(rate)) and the
        random walks (step = walk x sqrt(1 / rate)).
    """

    __slots__ = ("config", "rate_hz", "_white", "_walk", "_vib", "_bias", "_zero",
                 "_walking", "_vibrating")

    def __init__(self, config: ImuConfig, rng: np.random.Generator, rate_hz: float = 250.0):
        self.config = config
        self.rate_hz = float(rate_hz)
        c = config
        r_white, r_turn_on, r_walk, r_vib = rng.spawn(4)
        root_rate, root_dt = math.sqrt(self.rate_hz), math.sqrt(1.0 / self.rate_hz)
        a, g = c.accel_noise_density * root_rate, c.gyro_noise_density * root_rate
        self._white = WhiteNoise(r_white, (a, a, a, g, g, g))
        a, g = c.accel_random_walk * root_dt, c.gyro_random_walk * root_dt
        self._walk = WhiteNoise(r_walk, (a, a, a, g, g, g))
        a, g = c.vibration_accel_m_s2, c.vibration_gyro_rad_s
        self._vib = WhiteNoise(r_vib, (a, a, a, g, g, g))
        a, g = c.accel_turn_on_bias_m_s2, c.gyro_turn_on_bias_rad_s
        self._bias = ((r_turn_on.standard_normal(6) * np.array([a, a, a, g, g, g])).tolist()
                      if a or g else [0.0] * 6)
        self._walking = not self._walk.is_zero
        self._vibrating = not self._vib.is_zero
        self._zero = (self._white.is_zero and not self._walking and not self._vibrating
                      and not any(self._bias))

    @property
    def bias(self) -> tuple[float, ...]:
        """Current bias (turn-on + walk): 3 accel [m/s^2], 3 gyro [rad/s], body FRD."""
        return tuple(self._bias)

    def sample(self, specific_force_flu, rates_flu, rotor_ratio: float = 0.0
               ) -> tuple[float, ...]:
        """One IMU reading.

        Parameters
        ----------
        specific_force_flu : (float, float, float)
            True specific force (acceleration minus gravity) in body FLU [m/s^2].
        rates_flu : (float, float, float)
            True body rates p, q, r in FLU [rad/s].
        rotor_ratio : float
            Mean rotor speed / maximum rotor speed [-]; scales the vibration noise by
            its square.

        Returns
        -------
        tuple of 6 floats
            xacc, yacc, zacc [m/s^2] and xgyro, ygyro, zgyro [rad/s], body FRD.
        """
        fx, fy, fz = specific_force_flu
        p, q, r = rates_flu
        if self._zero:   # FLU -> FRD: y and z change sign
            return self._saturated(fx, -fy, -fz, p, -q, -r)
        b = self._bias
        if self._walking:
            b = self._bias = [bi + wi for bi, wi in zip(b, self._walk())]
        b0, b1, b2, b3, b4, b5 = b
        n0, n1, n2, n3, n4, n5 = self._white()
        e0, e1, e2, e3, e4, e5 = b0 + n0, b1 + n1, b2 + n2, b3 + n3, b4 + n4, b5 + n5
        if self._vibrating:
            s = float(rotor_ratio) ** 2
            v0, v1, v2, v3, v4, v5 = self._vib()
            e0, e1, e2 = e0 + s * v0, e1 + s * v1, e2 + s * v2
            e3, e4, e5 = e3 + s * v3, e4 + s * v4, e5 + s * v5
        return self._saturated(fx + e0, -fy + e1, -fz + e2, p + e3, -q + e4, -r + e5)

    @staticmethod
    def _saturated(ax, ay, az, gx, gy, gz) -> tuple[float, ...]:
        a, g = ACCEL_RANGE_M_S2, GYRO_RANGE_RAD_S
        if -a <= ax <= a and -a <= ay <= a and -a <= az <= a \
                and -g <= gx <= g and -g <= gy <= g and -g <= gz <= g:
            return ax, ay, az, gx, gy, gz     # nearly always: no calls
        return (_clip(ax, a), _clip(ay, a), _clip(az, a),
                _clip(gx, g), _clip(gy, g), _clip(gz, g))


class Magnetometer:
    """Three-axis magnetometer in body FRD: the home field, rotated into the body.

    Parameters
    ----------
    config : MagConfig
    field_ned : (float, float, float)
        Earth field in world NED [gauss] (see `earth_field_ned`).
    rng : numpy.random.Generator
    """

    __slots__ = ("config", "field_ned", "_noise")

    def __init__(self, config: MagConfig, field_ned, rng: np.random.Generator):
        self.config = config
        self.field_ned = tuple(float(v) for v in field_ned)
        s = config.noise_gauss
        self._noise = WhiteNoise(rng, (s, s, s))

    def sample(self, q_enu_flu) -> tuple[float, float, float]:
        """Field in body FRD [gauss] for the true attitude (quaternion body FLU -> ENU)."""
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = quat_to_rotation(
            quat_enu_flu_to_ned_frd(q_enu_flu))
        bn, be, bd = self.field_ned
        n = self._noise()
        # body = R^T world, R taking body FRD to world NED.
        return (r00 * bn + r10 * be + r20 * bd + n[0],
                r01 * bn + r11 * be + r21 * bd + n[1],
                r02 * bn + r12 * be + r22 * bd + n[2])


class Barometer:
    """Static-pressure sensor following the ISA, with white noise and a slow drift.

    Parameters
    ----------
    config : BaroConfig
    rng : numpy.random.Generator
        Owned from now on; one child for the white noise, one for the drift.
    """

    __slots__ = ("config", "_noise", "_drift")

    def __init__(self, config: BaroConfig, rng: np.random.Generator):
        self.config = config
        r_white, r_drift = rng.spawn(2)
        self._noise = WhiteNoise(r_white, (config.noise_m,))
        self._drift = GaussMarkov(r_drift, (config.drift_m,), config.drift_time_constant_s,
                                  1.0 / config.rate_hz)

    def sample(self, alt_amsl_m: float) -> tuple[float, float, float]:
        """One reading for the true altitude AMSL [m] (one call per baro update).

        Returns
        -------
        (abs_pressure [hPa], pressure_alt [m AMSL], temperature [degC])
            Noise and drift are added as altitude, so pressure and pressure altitude
            agree.
        """
        measured_alt = alt_amsl_m + self._noise()[0] + self._drift()[0]
        return (isa_pressure_pa(measured_alt) * 0.01, measured_alt,
                isa_temperature_c(alt_amsl_m))


@dataclass(frozen=True)
class GpsFix:
    """One GPS solution, SI units (the server scales to HIL_GPS's integers).

    Attributes
    ----------
    lat_deg, lon_deg : float
        Position [deg] (WGS-84).
    alt_m : float
        Altitude [m AMSL].
    vel_ned_m_s : (float, float, float)
        Velocity north, east, down [m/s].
    ground_speed_m_s : float
        Horizontal speed [m/s].
    cog_deg : float or None
        Course over ground, clockwise from north in [0, 360) [deg]; None when the
        ground speed is below 5 mm/s (no course to speak of).
    eph_m, epv_m : float
        Reported horizontal and vertical accuracy [m].
    fix_type : int
        3 = 3D fix.
    satellites : int
        Satellites visible.
    """

    lat_deg: float
    lon_deg: float
    alt_m: float
    vel_ned_m_s: tuple[float, float, float]
    ground_speed_m_s: float
    cog_deg: float | None
    eph_m: float
    epv_m: float
    fix_type: int
    satellites: int


class Gps:
    """GPS receiver: a (delayed) true position and velocity plus bias and white noise.

    The receiver reports what it is given; the delay is the `SensorSuite`'s (it keeps
    the history of true states).

    Parameters
    ----------
    config : GpsConfig
    rng : numpy.random.Generator
        Owned from now on; one child for the white noise, one for the bias.
    """

    __slots__ = ("config", "_noise", "_bias", "bias_enu_m")

    def __init__(self, config: GpsConfig, rng: np.random.Generator):
        self.config = config
        #: The Gauss-Markov bias in the last fix, East / North / Up [m]: the part of its
        #: error no estimator that trusts this receiver can see (a study's floor).
        self.bias_enu_m = (0.0, 0.0, 0.0)
        c = config
        h, v, s = c.horizontal_noise_m, c.vertical_noise_m, c.velocity_noise_m_s
        r_white, r_bias = rng.spawn(2)
        self._noise = WhiteNoise(r_white, (h, h, v, s, s, s), block=50)
        hb, vb = c.horizontal_bias_m, c.vertical_bias_m
        self._bias = GaussMarkov(r_bias, (hb, hb, vb), c.bias_time_constant_s,
                                 1.0 / c.rate_hz, block=50)

    def sample(self, geodetic_true, velocity_enu_m_s, track: GeodeticTrack) -> GpsFix:
        """One fix (one call per GPS update: the bias steps once a call).

        Parameters
        ----------
        geodetic_true : (float, float, float)
            True lat [deg], lon [deg], alt [m AMSL] the fix describes.
        velocity_enu_m_s : (float, float, float)
            True velocity in world ENU [m/s].
        track : GeodeticTrack
            Turns the ENU position errors [m] into geodetic offsets.
        """
        ne, nn, nu, nve, nvn, nvu = self._noise()
        be, bn, bu = self.bias_enu_m = tuple(self._bias())
        lat, lon, alt = track.offset(geodetic_true, ne + be, nn + bn, nu + bu)
        ve, vn, vu = velocity_enu_m_s
        vn, ve, vd = vn + nvn, ve + nve, -(vu + nvu)
        speed = math.hypot(vn, ve)
        cog = math.degrees(math.atan2(ve, vn)) % 360.0 if speed >= 0.005 else None
        c = self.config
        return GpsFix(float(lat), float(lon), float(alt), (float(vn), float(ve), float(vd)),
                      speed, cog, c.eph_m, c.epv_m, 3, int(c.satellites))


class SensorSuite:
    """All sensors of one profile, with their update schedule on the frame counter.

    Parameters
    ----------
    config : SensorConfig
    rng : numpy.random.Generator
        The run's generator; one child generator is spawned per sensor.
    frame_rate_hz : float
        Sensor frame rate [Hz] (the IMU's rate); the other rates divide it.

    Notes
    -----
    Frame k (from 0) carries a magnetometer, barometer or GPS update when k is a
    multiple of ``frame_rate_hz / rate_hz``, so frame 0 carries all of them. Between
    updates the last magnetometer and barometer readings stay in place (HIL_SENSOR
    always carries every field; ``fields_updated`` says which are new).

    GPS latency: `record_truth` is called once a frame with the frame's true geodetic
    position and ENU velocity; `gps_sample` reports the state ``latency_s`` before the
    newest recorded frame, interpolated linearly between the two frames around it
    (exact, no interpolation, when the latency is a whole number of frames). Until the
    history reaches that far back (the first ``latency_s`` of a run) it reports the
    oldest recorded state.
    """

    def __init__(self, config: SensorConfig, rng: np.random.Generator,
                 frame_rate_hz: float = 250.0):
        p = config.profile
        r_imu, r_mag, r_baro, r_gps = rng.spawn(4)
        self.config = config
        self.imu = Imu(p.imu, r_imu, frame_rate_hz)
        self.mag = Magnetometer(p.mag, earth_field_ned(config.field), r_mag)
        self.baro = Barometer(p.baro, r_baro)
        self.gps = Gps(p.gps, r_gps)
        self.mag_every = round(frame_rate_hz / p.mag.rate_hz)
        self.baro_every = round(frame_rate_hz / p.baro.rate_hz)
        self.gps_every = round(frame_rate_hz / p.gps.rate_hz)
        self._mag_last = (0.0, 0.0, 0.0)
        self._baro_last = (0.0, 0.0, 0.0)
        delay = round(p.gps.latency_s * frame_rate_hz, 9)   # [frames], float noise removed
        self._delay_whole = int(delay)
        self._delay_frac = delay - self._delay_whole
        self._history: deque = deque(maxlen=self._delay_whole + 2)

    def gps_due(self, frame: int) -> bool:
        """Whether frame `frame` carries a GPS fix."""
        return frame % self.gps_every == 0

    def record_truth(self, geodetic, velocity_enu_m_s) -> None:
        """Remember this frame's true (lat, lon, alt) and ENU velocity for the GPS."""
        self._history.append((tuple(geodetic), tuple(velocity_enu_m_s)))

    def delayed_truth(self) -> tuple:
        """((lat, lon, alt), (v_east, v_north, v_up)) ``latency_s`` before the newest
        recorded frame (see the class notes)."""
        h = self._history
        if not h:
            raise ValueError("record_truth was never called")
        newer = len(h) - 1 - self._delay_whole
        frac = self._delay_frac
        if newer < 0 or (newer == 0 and frac):
            return h[0]
        if not frac:
            return h[newer]
        (g1, v1), (g0, v0) = h[newer], h[newer - 1]
        w1 = 1.0 - frac
        return (tuple(a * w1 + b * frac for a, b in zip(g1, g0)),
                tuple(a * w1 + b * frac for a, b in zip(v1, v0)))

    def gps_sample(self, track: GeodeticTrack) -> GpsFix:
        """The GPS fix of the newest recorded frame: the delayed truth through `Gps`."""
        geodetic, velocity = self.delayed_truth()
        return self.gps.sample(geodetic, velocity, track)

    def hil_sensor(self, frame: int, specific_force_flu, rates_flu, q_enu_flu,
                   alt_amsl_m: float, rotor_ratio: float = 0.0, withheld: int = 0,
                   imu_nan: bool = False) -> tuple:
        """The HIL_SENSOR fields of one frame (all but time_usec and id).

        `rotor_ratio` is the mean rotor speed over the maximum (IMU vibration).
        Faults (`sitl.faults`): a sensor whose bits are in `withheld` (FIELDS_MAG,
        FIELDS_BARO) still samples (its noise is drawn as always, so it reads after the
        fault as it would have without it) but does not publish: its bits stay clear
        and its fields keep the last published values. `imu_nan` makes the accel and
        gyro fields NaN, their bits still set (the IMU's noise is drawn as always).

        Returns
        -------
        tuple
            (xacc, yacc, zacc, xgyro, ygyro, zgyro, xmag, ymag, zmag, abs_pressure,
            diff_pressure, pressure_alt, temperature, fields_updated) in HIL_SENSOR's
            units and order.
        """
        updated = FIELDS_ACCEL | FIELDS_GYRO
        if frame % self.mag_every == 0:
            reading = self.mag.sample(q_enu_flu)
            if not withheld & FIELDS_MAG:
                self._mag_last = reading
                updated |= FIELDS_MAG
        if frame % self.baro_every == 0:
            reading = self.baro.sample(alt_amsl_m)
            if not withheld & FIELDS_BARO:
                self._baro_last = reading
                updated |= FIELDS_BARO
        mx, my, mz = self._mag_last
        pressure_hpa, pressure_alt, temperature = self._baro_last
        imu = self.imu.sample(specific_force_flu, rates_flu, rotor_ratio)
        if imu_nan:
            imu = (math.nan,) * 6
        return (*imu, mx, my, mz, pressure_hpa, 0.0, pressure_alt, temperature, updated)
