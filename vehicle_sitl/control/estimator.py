"""The vehicle's position estimator: a Kalman filter on [p, v, b] per axis with delayed fusion.

Predicted at every physics step with the measured acceleration (the accelerometer's specific
force turned into the world by the estimated attitude, gravity taken out: vehicle_sitl.vehicle),
updated with each position fix at the time it was taken: every axis keeps the last few steps
(state, covariance, the acceleration that led there); a fix that arrives `delay_s` late updates
the step it was taken at, and the steps since are propagated again with their stored
accelerations. This is the delay buffer of PX4's EKF2 in its plainest form: EKF2 runs its
filter on the delayed horizon and brings the output to the present with the buffered IMU data
and a complementary filter; propagating the buffer again, as here, gives the exact
delayed-fusion estimate.

b is the error of the measured acceleration along the axis, a random walk of EKF2_ACC_B_NOISE's
default (EKF2 estimates its delta-velocity bias): along z the accelerometer's bias; across,
what the attitude estimate's tilt error δ adds (δ × F of the specific force F). The attitude
estimator turns the tilt to take the latter out (`acceleration_error`, vehicle_sitl.control.attitude)
and tells how much it took (`took_out`): the filter then goes on predicting with the same
acceleration as before — its own state does not jump — by keeping what was taken as an offset
added to the measured acceleration. The axes are independent (the acceleration is already in
the world frame); x and y are fed by the horizontal source, z by the vertical one
(docs/design.md §6).

Noise model: process noise is the accelerometer's white noise, σ_a² per sample, entering as a
constant acceleration over the step (Q = σ_a²·[dt⁴/4, dt³/2; dt³/2, dt²] on p, v), plus the
bias walk; measurement noise is the fix's white noise. The fix's wandering bias is not a state
(one source cannot tell it from motion): the filter follows it, and the σ it reports includes
the bias σ, so it is honest. Scalar code on purpose, like the model: this runs at every physics
step.
"""

from __future__ import annotations

import math
from typing import Sequence

from vehicle_sitl.control.sensors import Fix, FixSource, SensorPreset

INITIAL_POSITION_VAR = 1e6   # m²: before its first fix an axis knows nothing of its position
INITIAL_VELOCITY_VAR = 1e-2  # (m/s)²: the vehicle starts at rest
ACC_BIAS_NOISE = 3e-3        # m/s³: EKF2_ACC_B_NOISE, the bias state's random walk

# One step of an axis: p, v, b, the covariance p00, p01, p02, p11, p12, p22, and the acceleration
# that led here.
_Step = tuple[float, float, float, float, float, float, float, float, float, float]


class AxisFilter:
    """[p, v, b] of one axis with its covariance and the history that delayed fixes need."""

    def __init__(self, source: FixSource, position: float, velocity: float, accel_var: float,
                 bias_sigma: float, dt: float, t0: float, history_steps: int) -> None:
        self.dt = dt
        self.time = t0
        self.r = source.noise_m ** 2
        self.r_velocity = (source.velocity_noise_m_s or 0.0) ** 2
        self.bias_var = source.bias_m ** 2
        dt2 = dt * dt
        self._q = (accel_var * dt2 * dt2 / 4.0, accel_var * dt2 * dt / 2.0, accel_var * dt2,
                   ACC_BIAS_NOISE ** 2 * dt)
        self._keep = history_steps + 1
        self.history: list[_Step] = [(position, velocity, 0.0, INITIAL_POSITION_VAR, 0.0, 0.0,
                                      INITIAL_VELOCITY_VAR, 0.0, bias_sigma ** 2, 0.0)]
        self.fused = 0
        self.dropped = 0            # fixes older than the history (never with a constant delay)

    def _propagate(self, before: _Step, a: float) -> _Step:
        """x' = F x + G a with F = [1 dt −dt²/2; 0 1 −dt; 0 0 1]; P' = F P Fᵀ + Q."""
        p, v, b, p00, p01, p02, p11, p12, p22, _ = before
        h = self.dt
        c, d = -0.5 * h * h, -h
        q00, q01, q11, q22 = self._q
        a00, a01, a02 = p00 + h * p01 + c * p02, p01 + h * p11 + c * p12, p02 + h * p12 + c * p22
        a11, a12 = p11 + d * p12, p12 + d * p22
        u = a - b
        return (p + h * (v + 0.5 * h * u), v + h * u, b,
                a00 + h * a01 + c * a02 + q00, a01 + d * a02 + q01, a02,
                a11 + d * a12 + q11, a12, p22 + q22, a)

    def predict(self, a: float) -> None:
        """One physics step forward with the measured acceleration a (m/s²)."""
        hist = self.history
        hist.append(self._propagate(hist[-1], a))
        if len(hist) > 2 * self._keep:
            del hist[:-self._keep]
        self.time += self.dt

    def fuse(self, taken_at: float, z: float, velocity: float | None = None) -> bool:
        """Update with the fix z (and the velocity measured with it, if any) taken at
        `taken_at`, at the step it was taken, then propagate again to now. False (and counted)
        when the fix is older than the history."""
        hist = self.history
        back = round((self.time - taken_at) / self.dt)
        if not 0 <= back < len(hist):
            self.dropped += 1
            return False
        i = len(hist) - 1 - back
        hist[i] = _update(hist[i], 0, z, self.r)
        if velocity is not None:
            hist[i] = _update(hist[i], 1, velocity, self.r_velocity)
        for j in range(i + 1, len(hist)):
            hist[j] = self._propagate(hist[j - 1], hist[j][9])
        self.fused += 1
        return True

    @property
    def sigma(self) -> float:
        """σ of the position error (m): the filter's own and the source's bias."""
        return math.sqrt(self.history[-1][3] + self.bias_var)


def _update(step: _Step, k: int, z: float, r: float) -> _Step:
    """Kalman update of one step with a measurement z of its position (k = 0) or velocity
    (k = 1), noise variance r: (I − K H) P written so that a huge prior variance stays exact."""
    p, v, b, p00, p01, p02, p11, p12, p22, a = step
    x = (p, v, b)
    cov = ((p00, p01, p02), (p01, p11, p12), (p02, p12, p22))
    h = cov[k]                                  # P Hᵀ
    s = h[k] + r
    e = (z - x[k]) / s
    p, v, b = x[0] + h[0] * e, x[1] + h[1] * e, x[2] + h[2] * e
    if k == 0:
        q00, q01, q02 = p00 * r / s, p01 * r / s, p02 * r / s
        return p, v, b, q00, q01, q02, p11 - p01 * p01 / s, p12 - p01 * p02 / s, p22 - p02 * p02 / s, a
    return (p, v, b, p00 - p01 * p01 / s, p01 * r / s, p02 - p01 * p12 / s, p11 * r / s, p12 * r / s,
            p22 - p12 * p12 / s, a)


class PositionEstimator:
    """Position and velocity of one vehicle from its accelerometer and position fixes."""

    def __init__(self, preset: SensorPreset, physics_hz: float, position: Sequence[float],
                 velocity: Sequence[float] = (0.0, 0.0, 0.0), t0: float = 0.0) -> None:
        if preset.ideal:
            raise ValueError("the ideal preset has nothing to estimate")
        dt = 1.0 / physics_hz
        accel_var = preset.accel_noise_density ** 2 * physics_hz
        steps = math.ceil(max(preset.horizontal.delay_s, preset.vertical.delay_s) * physics_hz) + 1
        sources = (preset.horizontal, preset.horizontal, preset.vertical)
        self.axes = tuple(AxisFilter(src, position[i], velocity[i], accel_var, preset.imu.accel_bias, dt, t0, steps)
                          for i, src in enumerate(sources))
        self.offset = (0.0, 0.0, 0.0)        # what the attitude took out of the acceleration's error

    def predict(self, accel: Sequence[float]) -> None:
        """One physics step with the measured acceleration (world ENU, m/s²)."""
        x, y, z = self.axes
        o = self.offset
        x.predict(accel[0] + o[0])
        y.predict(accel[1] + o[1])
        z.predict(accel[2] + o[2])

    @property
    def acceleration_error(self) -> tuple[float, float, float]:
        """How far the measured acceleration is off the fixes' (ENU, m/s²): b less what the
        attitude has taken out already."""
        b, o = self.bias, self.offset
        return b[0] - o[0], b[1] - o[1], b[2] - o[2]

    def took_out(self, change: Sequence[float]) -> None:
        """The attitude turned: the measured acceleration changes by `change` (ENU, m/s²) from
        the next step on; keep predicting with the acceleration it had."""
        o = self.offset
        self.offset = (o[0] - change[0], o[1] - change[1], o[2] - change[2])

    def fuse_horizontal(self, fix: Fix) -> None:
        """A fix of (x, y) (and its velocity, if measured)."""
        v = fix.velocity or (None, None)
        self.axes[0].fuse(fix.taken_at, fix.position[0], v[0])
        self.axes[1].fuse(fix.taken_at, fix.position[1], v[1])

    def fuse_vertical(self, fix: Fix) -> None:
        """A fix of z (and its velocity, if measured)."""
        self.axes[2].fuse(fix.taken_at, fix.position[0], fix.velocity[0] if fix.velocity else None)

    @property
    def position(self) -> tuple[float, float, float]:
        x, y, z = self.axes
        return x.history[-1][0], y.history[-1][0], z.history[-1][0]

    @property
    def velocity(self) -> tuple[float, float, float]:
        x, y, z = self.axes
        return x.history[-1][1], y.history[-1][1], z.history[-1][1]

    @property
    def bias(self) -> tuple[float, float, float]:
        """The estimated bias of the measured acceleration, ENU, m/s²."""
        x, y, z = self.axes
        return x.history[-1][2], y.history[-1][2], z.history[-1][2]

    @property
    def sigma(self) -> tuple[float, float]:
        """(σ of x and of y, σ of z) of the position estimate, m."""
        return self.axes[0].sigma, self.axes[2].sigma
