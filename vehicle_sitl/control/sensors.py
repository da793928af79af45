"""The vehicle's sensors: presets `ideal | mocap | rtk | gps`, seeded position sources and an IMU.

A preset gives the horizontal (x, y) and the vertical (z) position source and the
accelerometer (docs/design.md §6). Every fix is the truth at the instant it was taken plus a
slowly wandering bias (first-order Gauss–Markov, σ and τ) plus white noise, delivered `delay_s`
later: the estimator (vehicle_sitl.control.estimator) fuses it at the time it was taken.

Published figures behind the presets (σ per axis; a circular-Gaussian CEP is 1.1774 σ):
- mocap: Merriaux et al., "A Study of Vicon System Positioning Performance", Sensors 17(7):1591,
  2017: static mean absolute error 0.15 mm, dynamic error below 2 mm. We take 1 mm white noise
  and a 0.2 mm bias (the calibration error met while crossing the volume, τ 30 s: assumed),
  100 Hz, 5 ms latency (a few ms camera-to-output; assumed, one physics step; PX4's
  EKF2_EV_DELAY must then be set to it).
- rtk: u-blox ZED-F9P data sheet (UBX-17051259): RTK 0.01 m + 1 ppm CEP horizontal, 0.01 m +
  1 ppm R50 vertical; PX4's u-blox driver runs the F9P at 10 Hz; latency PX4's default
  EKF2_GPS_DELAY, 110 ms. In flight (multipath, short baselines) we take 1 cm white + 5 mm bias
  horizontal, 2 cm + 1 cm vertical (1.1 cm and 2.2 cm in all), bias τ 60 s (assumed). With each
  fix the receiver's Doppler velocity, 0.05 m/s (the data sheet's velocity accuracy) horizontal
  and 0.1 m/s vertical (assumed), which EKF2 fuses by default (EKF2_GPS_CTRL).
- gps: u-blox NEO-M8N data sheet (UBX-15031086): 2.5 m CEP horizontal; PX4's u-blox driver runs
  the M8 at 5 Hz (CFG-RATE 200 ms); delay EKF2_GPS_DELAY 110 ms. Most of a standalone fix's
  error is slow (ionosphere, ephemeris, multipath): 2.0 m bias wandering with τ 300 s (assumed;
  it moves ≈ 0.5 m in 10 s) + 0.3 m white noise, 2.0 m per axis in all (CEP 2.4 m); its Doppler
  velocity 0.05 m/s (the data sheet's velocity accuracy). Altitude from the barometer, as PX4's
  EKF2_HGT_REF default: MS5611 data sheet, 10 cm altitude resolution; fused at PX4's
  EKF2_BARO_RATE 20 Hz with EKF2_BARO_DELAY 0 ms; its drift (weather and temperature move the
  pressure by ~1 hPa ≈ 8 m over hours) as a 0.5 m bias with τ 300 s (assumed).
- IMU (every preset but `ideal`): MPU-6000 product specification (PS-MPU-6000A-00): gyroscope
  rate noise spectral density 0.005 °/s/√Hz, accelerometer noise 400 µg/√Hz (the ICM-42688-P of
  newer boards, DS-000347: 2.8 m°/s/√Hz and 70 µg/√Hz: we keep the noisier part). Both sampled at
  the physics rate, σ = N·√f per sample. Biases: the MPU-6000's zero-rate output drifts ±20 °/s
  over its −40…85 °C range (≈ 0.16 °/s/°C; the ICM-42688-P's ±0.005 °/s/°C) and its zero-g level
  ±35 mg (≈ 0.3 mg/°C). PX4 calibrates the gyroscope at rest before arming (gyro_calibration)
  and the accelerometer once on the bench, and holds a Pixhawk's IMU warm, so what is left in
  flight: a gyro bias wandering as Gauss–Markov σ 0.02 °/s (72 °/h, several times the 5-20 °/h
  bias instability of consumer MEMS gyroscopes, for the temperature drift), τ 300 s, and an
  accelerometer bias constant over a flight, σ 3 mg per axis (both assumed, within those data
  sheets' drifts). EKF2 estimates both; so do ours (vehicle_sitl.control.attitude, vehicle_sitl.control.estimator).
- Heading (yaw) of the attitude estimator: mocap gives the rigid body's orientation (1 mm
  marker noise over a 0.2 m marker base, four markers: 0.15°, assumed, 100 Hz, 5 ms); rtk and
  gps a magnetometer (IST8310 class, PX4's usual external compass: 0.3 µT RMS noise in the
  ≈ 20 µT horizontal field of mid-latitudes, 0.9° per sample; what calibration leaves of the
  motors' and frame's field as a 2° bias wandering with τ 300 s: assumed), at 50 Hz.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass
from typing import Callable, Iterator, NamedTuple, Sequence

import numpy as np

from vehicle_sitl.dynamics.physics import G

G0 = 9.80665          # m/s² per g (the unit of accelerometer data sheets)
TIME_EPS_S = 1e-9     # sample times are compared with this slack (they are sums of steps)
STREAM_TAG = 0x4D4C4353  # "MLCS": keeps the sensors' random streams apart from other seeded ones
_BATCH = 4096

Normal = Callable[[], float]
"""A source of standard normal draws."""


def normal_stream(seed: int, stream: int) -> Normal:
    """Standard normal draws of one sensor of vehicle `seed`, reproducible across runs and
    machines; drawn from numpy a batch at a time (one Python-level draw at a time costs far more)."""
    def draws() -> Iterator[float]:
        rng = np.random.default_rng([STREAM_TAG, seed % 2 ** 64, stream])
        while True:
            yield from rng.standard_normal(_BATCH).tolist()
    return draws().__next__


@dataclass(frozen=True)
class FixSource:
    """One source of fixes: rate, latency, white noise and wandering bias, per axis (metres for
    a position source, radians for a heading source)."""

    device: str
    rate_hz: float
    delay_s: float
    noise_m: float          # white noise σ
    bias_m: float           # σ of the Gauss–Markov bias
    bias_tau_s: float       # its correlation time
    velocity_noise_m_s: float | None = None   # a GNSS receiver's (Doppler) velocity with each fix: white σ

    def __post_init__(self) -> None:
        for name in ("rate_hz", "bias_tau_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{self.device}: {name} must be > 0")
        for name in ("delay_s", "noise_m", "bias_m"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{self.device}: {name} must be >= 0")
        if self.velocity_noise_m_s is not None and not self.velocity_noise_m_s >= 0.0:
            raise ValueError(f"{self.device}: velocity_noise_m_s must be >= 0")

    @property
    def sigma_m(self) -> float:
        """Total error σ of one fix: white noise and bias together."""
        return math.hypot(self.noise_m, self.bias_m)


@dataclass(frozen=True)
class Imu:
    """The inertial sensors of a preset: white noise densities and what is left of their biases
    in flight (the module doc names the data sheets)."""

    device: str
    gyro_noise_density: float       # rad/s/√Hz
    gyro_bias: float                # rad/s, σ of the Gauss–Markov bias per axis
    gyro_bias_tau_s: float
    accel_noise_density: float      # m/s²/√Hz
    accel_bias: float               # m/s², σ of the bias per axis, constant over a flight

    def numbers(self) -> dict[str, object]:
        return {"device": self.device,
                "gyro_noise_deg_s_per_rt_hz": round(math.degrees(self.gyro_noise_density), 6),
                "gyro_bias_deg_s": round(math.degrees(self.gyro_bias), 6), "gyro_bias_tau_s": self.gyro_bias_tau_s,
                "accel_bias_mg": round(self.accel_bias / G0 * 1e3, 6)}


@dataclass(frozen=True)
class SensorPreset:
    """What a vehicle measures its position, attitude and heading with; `ideal` has no sensors
    (the truth is flown)."""

    name: str
    horizontal: FixSource | None = None
    vertical: FixSource | None = None
    imu: Imu | None = None
    heading: FixSource | None = None     # yaw fixes (rad): motion capture or a magnetometer

    @property
    def ideal(self) -> bool:
        return self.horizontal is None

    @property
    def accel_noise_density(self) -> float:
        """m/s²/√Hz (0 without sensors)."""
        return self.imu.accel_noise_density if self.imu is not None else 0.0

    def numbers(self) -> dict[str, object]:
        """The preset and its figures, for report.json's conditions."""
        if self.ideal:
            return {"preset": self.name}
        return {"preset": self.name,
                "horizontal": asdict(self.horizontal), "vertical": asdict(self.vertical),
                "accel_noise_ug_per_rt_hz": round(self.accel_noise_density / G0 * 1e6, 3),
                "imu": self.imu.numbers(),
                "heading": {"device": self.heading.device, "rate_hz": self.heading.rate_hz,
                            "delay_s": self.heading.delay_s, "noise_deg": round(math.degrees(self.heading.noise_m), 6),
                            "bias_deg": round(math.degrees(self.heading.bias_m), 6),
                            "bias_tau_s": self.heading.bias_tau_s}}


_IMU = Imu("MPU-6000 class", math.radians(0.005), math.radians(0.02), 300.0, 400e-6 * G0, 3e-3 * G0)
_MOCAP = FixSource("motion capture (Vicon class)", 100.0, 0.005, 0.001, 0.0002, 30.0)
_MOCAP_HEADING = FixSource("motion capture rigid body (Vicon class)", 100.0, 0.005, math.radians(0.15), 0.0, 30.0)
_COMPASS = FixSource("magnetometer (IST8310 class)", 50.0, 0.0, math.radians(0.9), math.radians(2.0), 300.0)
_GPS_DELAY_S = 0.110                        # PX4 EKF2_GPS_DELAY default

PRESETS: dict[str, SensorPreset] = {
    "ideal": SensorPreset("ideal"),
    "mocap": SensorPreset("mocap", _MOCAP, _MOCAP, _IMU, _MOCAP_HEADING),
    "rtk": SensorPreset(
        "rtk",
        FixSource("RTK GNSS (u-blox ZED-F9P class)", 10.0, _GPS_DELAY_S, 0.010, 0.005, 60.0, 0.05),
        FixSource("RTK GNSS (u-blox ZED-F9P class)", 10.0, _GPS_DELAY_S, 0.020, 0.010, 60.0, 0.10),
        _IMU, _COMPASS),
    "gps": SensorPreset(
        "gps",
        FixSource("GNSS (u-blox NEO-M8N class)", 5.0, _GPS_DELAY_S, 0.3, 2.0, 300.0, 0.05),
        FixSource("barometer (MS5611 class)", 20.0, 0.0, 0.1, 0.5, 300.0),
        _IMU, _COMPASS),
}


def sensor_preset(name: str) -> SensorPreset:
    """The preset called `name`; ValueError naming the choices otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown sensor preset {name!r}; choose one of {', '.join(PRESETS)}") from None


class GaussMarkov:
    """First-order Gauss–Markov process, stationary from the start (σ, τ), stepped exactly."""

    def __init__(self, sigma: float, tau_s: float, normal: Normal) -> None:
        self.sigma = sigma
        self.tau_s = tau_s
        self._normal = normal
        self.value = sigma * normal()

    def advance(self, dt: float) -> float:
        """The value dt later (any dt ≥ 0: the discretisation is exact)."""
        if dt > 0.0:
            a = math.exp(-dt / self.tau_s)
            self.value = a * self.value + self.sigma * math.sqrt(1.0 - a * a) * self._normal()
        return self.value


class Fix(NamedTuple):
    """One measurement on its source's axes (and the velocity along them, from a source that
    has one), and when it was taken and delivered."""

    taken_at: float
    arrives_at: float
    position: tuple[float, ...]
    velocity: tuple[float, ...] | None = None


class FixSensor:
    """Samples a FixSource on some axes of the true position: a fix every 1/rate_hz, delivered
    delay_s after it was taken. `step` is called at every physics step (or at any times)."""

    def __init__(self, source: FixSource, axes: Sequence[int], normal: Normal, t0: float = 0.0) -> None:
        self.source = source
        self.axes = tuple(axes)
        self._normal = normal
        self._t0 = t0
        self._taken = 0
        self._due = t0
        self._last_fix_t = t0
        self._bias = [GaussMarkov(source.bias_m, source.bias_tau_s, normal) for _ in self.axes]
        self._in_flight: deque[Fix] = deque()

    def step(self, t: float, position: Sequence[float], velocity: Sequence[float] | None = None) -> list[Fix]:
        """Take a fix of `position` (the truth at time t, and its `velocity` for a source that
        measures one) if one is due; the fixes delivered by t."""
        if t + TIME_EPS_S >= self._due:
            self._take(t, position, velocity)
        out: list[Fix] = []
        flight = self._in_flight
        while flight and flight[0].arrives_at <= t + TIME_EPS_S:
            out.append(flight.popleft())
        return out

    def _take(self, t: float, position: Sequence[float], velocity: Sequence[float] | None) -> None:
        dt = t - self._last_fix_t
        noise, normal = self.source.noise_m, self._normal
        measured = tuple(position[a] + b.advance(dt) + noise * normal() for a, b in zip(self.axes, self._bias))
        v_noise = self.source.velocity_noise_m_s
        speed = (None if v_noise is None or velocity is None
                 else tuple(velocity[a] + v_noise * normal() for a in self.axes))
        self._in_flight.append(Fix(t, t + self.source.delay_s, measured, speed))
        self._last_fix_t = t
        self._taken += 1
        self._due = self._t0 + self._taken / self.source.rate_hz


class Accelerometer:
    """Specific force in the body frame (the thrust and drag per kilogram an IMU measures, its
    delta-velocity over each physics step as EKF2 receives it) plus a bias constant over the
    flight and white noise of the preset's density."""

    def __init__(self, noise_density: float, bias_sigma: float, rate_hz: float, normal: Normal) -> None:
        self.sigma = noise_density * math.sqrt(rate_hz)    # m/s² per sample
        self.bias = (bias_sigma * normal(), bias_sigma * normal(), bias_sigma * normal())
        self._normal = normal

    def measure(self, force: Sequence[float]) -> tuple[float, float, float]:
        n, s, b = self._normal, self.sigma, self.bias
        return force[0] + b[0] + s * n(), force[1] + b[1] + s * n(), force[2] + b[2] + s * n()


class Gyroscope:
    """Body rates plus a wandering (Gauss–Markov) bias and white noise of the preset's density."""

    def __init__(self, imu: Imu, rate_hz: float, normal: Normal) -> None:
        self.sigma = imu.gyro_noise_density * math.sqrt(rate_hz)   # rad/s per sample
        self._dt = 1.0 / rate_hz
        self._bias = [GaussMarkov(imu.gyro_bias, imu.gyro_bias_tau_s, normal) for _ in range(3)]
        self._normal = normal

    @property
    def bias(self) -> tuple[float, float, float]:
        b = self._bias
        return b[0].value, b[1].value, b[2].value

    def measure(self, rates: Sequence[float]) -> tuple[float, float, float]:
        """One sample of the true body rates (p, q, r), one physics step after the last."""
        n, s, dt = self._normal, self.sigma, self._dt
        bx, by, bz = (b.advance(dt) for b in self._bias)
        return rates[0] + bx + s * n(), rates[1] + by + s * n(), rates[2] + bz + s * n()


def specific_force(accel: Sequence[float], phi: float, theta: float, psi: float) -> tuple[float, float, float]:
    """What an accelerometer measures, body frame: R^T (a + g·ẑ) for the world (ENU)
    acceleration a of a body at Euler angles (ZYX, rad)."""
    return body_from_world((accel[0], accel[1], accel[2] + G), phi, theta, psi)


def body_from_world(v: Sequence[float], phi: float, theta: float, psi: float) -> tuple[float, float, float]:
    """R^T v, R = Rz(ψ)·Ry(θ)·Rx(φ) (the model's rotation, body → world)."""
    sf, cf, st, ct, sp, cp = (math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta),
                              math.sin(psi), math.cos(psi))
    x = cp * v[0] + sp * v[1]              # Rz(ψ)^T v
    y = -sp * v[0] + cp * v[1]
    z = v[2]
    x, z = ct * x - st * z, st * x + ct * z   # Ry(θ)^T
    return x, cf * y + sf * z, -sf * y + cf * z   # Rx(φ)^T


class Sensors:
    """One vehicle's seeded sensors: IMU (accelerometer, gyroscope), horizontal and vertical
    position sources, and the heading source.

    Each has its own random stream of `seed`, apart from the gusts', so `mlcs sim` and
    `mlcs sitl` with the same seed and instance draw the same sensor errors.
    """

    def __init__(self, preset: SensorPreset, seed: int, physics_hz: float, t0: float = 0.0) -> None:
        if preset.ideal:
            raise ValueError("the ideal preset has no sensors")
        self.preset = preset
        imu = preset.imu
        self.accelerometer = Accelerometer(imu.accel_noise_density, imu.accel_bias, physics_hz, normal_stream(seed, 0))
        self.horizontal = FixSensor(preset.horizontal, (0, 1), normal_stream(seed, 1), t0)
        self.vertical = FixSensor(preset.vertical, (2,), normal_stream(seed, 2), t0)
        self.gyroscope = Gyroscope(imu, physics_hz, normal_stream(seed, 3))
        self.heading = FixSensor(preset.heading, (0,), normal_stream(seed, 4), t0)
