"""The vehicle's attitude estimator: gyroscope and accelerometer in a complementary filter,
aided by the position estimate in flight (docs/design.md §6).

Every physics step the gyroscope's rates, less the estimated bias, turn the quaternion; the
corrections pull it back, each a body rate weighted as PX4's attitude_estimator_q weighs them:
- tilt at rest (ATT_W_ACC 0.2): the accelerometer's "up" against the estimated up, as
  attitude_estimator_q does (still, the specific force is gravity's);
- tilt in flight (the same weight): a multicopter's accelerometer does not see its tilt (thrust
  is along body z), but a tilt error δ turns its specific force F into the world wrong by δ × F,
  which the position estimate sees as an acceleration error against its fixes
  (vehicle_sitl.control.estimator: `acceleration_error`). The tilt is turned to take it out, at the
  same rate; `update` returns what the turn changes in the measured acceleration so that the
  position estimate stops counting what it took out (error-state feedback, as an aided INS and EKF2 do it, with the tilt-bias
  ambiguity resolved into the tilt: an accelerometer bias becomes a tilt offset of bias/g that
  the fixes agree with);
- heading (ATT_W_EXT_HDG 0.1 for motion capture, ATT_W_MAG 0.1 for a magnetometer): the last
  heading fix against the estimated yaw, about the world's vertical only, so it never tilts;
- gyro bias (ATT_W_GYRO_BIAS 0.1): the integral of those corrections while the vehicle turns
  slower than 10 °/s, bounded to ±0.05 rad/s as PX4 bounds it.
Before arming the gyroscope is calibrated at rest, as PX4's gyro_calibration does while the
vehicle is disarmed and still: the bias estimate is the mean rate since the vehicle last moved.
What is left — a gyro bias that moved since, the fixes' noise in the acceleration error, a
heading fix's bias — is the attitude error a real autopilot flies with.
"""

from __future__ import annotations

import math
from typing import Sequence

from vehicle_sitl.dynamics.physics import G

W_ACC = 0.2               # ATT_W_ACC
W_HEADING = 0.1           # ATT_W_EXT_HDG / ATT_W_MAG
W_GYRO_BIAS = 0.1         # ATT_W_GYRO_BIAS
MAX_BIAS_RAD_S = 0.05     # attitude_estimator_q's bias bound
BIAS_SPIN_RAD_S = 0.175   # learn the bias only below this spin rate (10 °/s)
AT_REST_RAD_S = 0.05      # at-rest gyro calibration: the rates stay below this (≈ 3 °/s) ...
AT_REST_ACCEL_M_S2 = 0.5  # ... and the specific force within this of g

Vec3 = tuple[float, float, float]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _cross(a: Sequence[float], b: Sequence[float]) -> Vec3:
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def _unit(v: Sequence[float]) -> Vec3 | None:
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return None if n < 1e-9 else (v[0] / n, v[1] / n, v[2] / n)


def quaternion_from_euler(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of R = Rz(ψ)·Ry(θ)·Rx(φ), body → world."""
    cr, sr = math.cos(phi / 2.0), math.sin(phi / 2.0)
    cp, sp = math.cos(theta / 2.0), math.sin(theta / 2.0)
    cy, sy = math.cos(psi / 2.0), math.sin(psi / 2.0)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


class AttitudeEstimator:
    """Roll, pitch, yaw and body rates of one vehicle from its IMU and heading fixes."""

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.bias: Vec3 = (0.0, 0.0, 0.0)       # estimated gyro bias, rad/s (subtracted)
        self.rates: Vec3 = (0.0, 0.0, 0.0)      # body rates the autopilot flies on
        self.tilt_known = False                 # the first accelerometer sample levelled it
        self.heading_known = False              # the first heading fix turned it
        self._heading_error = 0.0
        self._rest_sum = (0.0, 0.0, 0.0)
        self._rest_n = 0

    @property
    def ready(self) -> bool:
        """Tilt and heading initialised: what PX4's pre-arm check asks of its attitude."""
        return self.tilt_known and self.heading_known

    def euler(self) -> Vec3:
        """(φ, θ, ψ), ZYX, rad."""
        w, x, y, z = self.q
        return (math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
                math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x)))),
                math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))

    def _to_body(self, v: Sequence[float]) -> Vec3:
        """R^T v."""
        w, x, y, z = self.q
        # R^T = rotation by the conjugate quaternion
        tx, ty, tz = 2.0 * (-y * v[2] + z * v[1]), 2.0 * (-z * v[0] + x * v[2]), 2.0 * (-x * v[1] + y * v[0])
        return (v[0] + w * tx + (-y * tz + z * ty), v[1] + w * ty + (-z * tx + x * tz),
                v[2] + w * tz + (-x * ty + y * tx))

    def to_world(self, v: Sequence[float]) -> Vec3:
        """R v: a body-frame vector (the accelerometer's specific force) in the world (ENU)."""
        w, x, y, z = self.q
        tx, ty, tz = 2.0 * (y * v[2] - z * v[1]), 2.0 * (z * v[0] - x * v[2]), 2.0 * (x * v[1] - y * v[0])
        return (v[0] + w * tx + (y * tz - z * ty), v[1] + w * ty + (z * tx - x * tz),
                v[2] + w * tz + (x * ty - y * tx))

    def heading_fix(self, psi: float) -> None:
        """A yaw fix (rad, ENU): the first one sets the heading, later ones are the error the
        heading correction pulls towards until the next."""
        if not self.heading_known:
            phi, theta, _ = self.euler()
            self.q = quaternion_from_euler(phi, theta, psi)
            self.heading_known = True
        self._heading_error = _wrap(psi - self.euler()[2])

    def update(self, gyro: Sequence[float], accel: Sequence[float], accel_error: Sequence[float],
               at_rest: bool) -> Vec3:
        """One step: `gyro` the measured rates (rad/s), `accel` the measured specific force
        (m/s², body), `accel_error` the position estimate's acceleration error (m/s², ENU),
        `at_rest` disarmed (the at-rest calibration and levelling run). Returns how much the turn
        it made for that error changes the measured acceleration in the world (m/s², ENU):
        (rotation this step) × F."""
        if not self.tilt_known:
            self._level(accel)
        if at_rest:
            self._calibrate_at_rest(gyro, accel)
            corr, taken = self._level_at_rest(accel), (0.0, 0.0, 0.0)
        else:
            self._rest_n = 0
            corr, taken = self._aided_tilt(accel, accel_error)
        if self.heading_known:
            hx, hy, hz = self._to_body((0.0, 0.0, W_HEADING * self._heading_error))
            corr = (corr[0] + hx, corr[1] + hy, corr[2] + hz)
        spin = math.sqrt(gyro[0] * gyro[0] + gyro[1] * gyro[1] + gyro[2] * gyro[2])
        b = self.bias
        if spin < BIAS_SPIN_RAD_S and not at_rest:
            k, lim = W_GYRO_BIAS * self.dt, MAX_BIAS_RAD_S
            b = tuple(min(lim, max(-lim, b[i] - k * corr[i])) for i in range(3))
            self.bias = b
        self.rates = (gyro[0] - b[0], gyro[1] - b[1], gyro[2] - b[2])
        self._turn(self.rates[0] + corr[0], self.rates[1] + corr[1], self.rates[2] + corr[2])
        return taken

    def _level_at_rest(self, accel: Sequence[float]) -> Vec3:
        """The accelerometer's up against the estimated up, body rates (rad/s)."""
        up_measured = _unit(accel)
        if up_measured is None:
            return 0.0, 0.0, 0.0
        up = self._to_body((0.0, 0.0, 1.0))
        cx, cy, cz = _cross(up_measured, up)
        return W_ACC * cx, W_ACC * cy, W_ACC * cz

    def _aided_tilt(self, accel: Sequence[float], error: Sequence[float]) -> tuple[Vec3, Vec3]:
        """The turn that takes the acceleration error out: δ ≈ F × e / |F|² of the specific
        force F in the world, turned back at W_ACC; (body rates, what this step's turn changes
        in the measured acceleration)."""
        f = self.to_world(accel)
        f2 = f[0] * f[0] + f[1] * f[1] + f[2] * f[2]
        if f2 < (0.1 * G) ** 2:                   # falling: nothing to lean on
            return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        k = W_ACC / f2
        ex, ey, ez = _cross(error, f)             # = −(F × e): turn against the error
        w = (k * ex, k * ey, k * ez)
        return self._to_body(w), _cross((w[0] * self.dt, w[1] * self.dt, w[2] * self.dt), f)

    def _turn(self, p: float, q: float, r: float) -> None:
        """q ← q ⊗ (1, ω·dt/2), normalised."""
        w, x, y, z = self.q
        h = 0.5 * self.dt
        w, x, y, z = (w - h * (x * p + y * q + z * r), x + h * (w * p + y * r - z * q),
                      y + h * (w * q + z * p - x * r), z + h * (w * r + x * q - y * p))
        n = math.sqrt(w * w + x * x + y * y + z * z)
        self.q = (w / n, x / n, y / n, z / n)

    def _level(self, accel: Sequence[float]) -> None:
        """Tilt from the first accelerometer sample (the vehicle is at rest on its pad)."""
        ax, ay, az = accel
        phi = math.atan2(ay, az)
        theta = math.atan2(-ax, math.hypot(ay, az))
        self.q = quaternion_from_euler(phi, theta, self.euler()[2])
        self.tilt_known = True

    def _calibrate_at_rest(self, gyro: Sequence[float], accel: Sequence[float]) -> None:
        """The bias is the mean rate since the vehicle last moved (PX4's gyro_calibration)."""
        still = (max(abs(gyro[0]), abs(gyro[1]), abs(gyro[2])) < AT_REST_RAD_S
                 and abs(math.sqrt(accel[0] ** 2 + accel[1] ** 2 + accel[2] ** 2) - G) < AT_REST_ACCEL_M_S2)
        if not still:
            self._rest_n = 0
            return
        s, n = self._rest_sum if self._rest_n else (0.0, 0.0, 0.0), self._rest_n + 1
        self._rest_sum = (s[0] + gyro[0], s[1] + gyro[1], s[2] + gyro[2])
        self._rest_n = n
        self.bias = (self._rest_sum[0] / n, self._rest_sum[1] / n, self._rest_sum[2] / n)
