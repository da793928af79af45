"""The ArDrone model's per-step arithmetic, compiled (numba): rigid body + motors (RK4), ground
contact, the firmware's PD loops and the disturbance observer's filter (docs/design.md §6).

These run 200 times a vehicle second, four RK4 derivatives a step; interpreted they were a large
share of `mlcs sim`'s wall time and most of an SITL vehicle's CPU. Why numba and not a C extension or
numpy: the functions stay the readable Python that `model` documents (the same operations in
the same order, so the same IEEE results: tests compare them with the interpreted formulas to
the bit), there is no build step on a fresh machine, and numpy cannot help scalar code of 16
numbers (its per-call cost is larger than the arithmetic). `cache=True` keeps the machine code
in `__pycache__`, so only the first process after a change waits for the compile.

Everything here takes and returns plain float tuples; `model` and `vehicle` wrap them.
"""

from __future__ import annotations

import math

from numba import njit

G = 9.8  # m/s^2, as in the group's ArDrone code (model.G)


@njit(cache=True)
def derivative(s, volts, wind, rates):  # type: ignore[no-untyped-def]
    """Time derivative of the 16-element state for fixed motor voltages and wind (ENU, m/s);
    `rates` is ArDroneParams.rates."""
    x, y, z, vx, vy, vz, phi, th, psi, p, q, r, w1, w2, w3, w4 = s
    cf, arm, ct_cf, inv_m, drag, ixx, iyy, izz, izz_iyy, ixx_izz, iyy_ixx, a, b, c = rates
    f1, f2, f3, f4 = cf * w1 * w1, cf * w2 * w2, cf * w3 * w3, cf * w4 * w4
    thrust = f1 + f2 + f3 + f4
    # X configuration: motors 1,2 on +y, motors 2,3 on -x (signs of the firmware mixer M).
    tau_x = arm * (f1 + f2 - f3 - f4)
    tau_y = arm * (-f1 + f2 + f3 - f4)
    tau_z = ct_cf * (f1 - f2 + f3 - f4)
    sphi, cphi = math.sin(phi), math.cos(phi)
    sth, cth = math.sin(th), math.cos(th)
    spsi, cpsi = math.sin(psi), math.cos(psi)
    # body z axis in world: third column of Rz Ry Rx
    bx = cpsi * sth * cphi + spsi * sphi
    by = spsi * sth * cphi - cpsi * sphi
    bz = cth * cphi
    ax = (thrust * bx - drag * (vx - wind[0])) * inv_m
    ay = (thrust * by - drag * (vy - wind[1])) * inv_m
    az = (thrust * bz - drag * (vz - wind[2])) * inv_m - G
    qs = q * sphi + r * cphi
    dphi = p + qs * sth / cth
    dth = q * cphi - r * sphi
    dpsi = qs / cth
    dp = (tau_x - izz_iyy * q * r) / ixx
    dq = (tau_y - ixx_izz * p * r) / iyy
    dr = (tau_z - iyy_ixx * p * q) / izz
    v1, v2, v3, v4 = volts
    return (vx, vy, vz, ax, ay, az, dphi, dth, dpsi, dp, dq, dr,
            -a * w1 + b * v1 - c * w1 * w1, -a * w2 + b * v2 - c * w2 * w2,
            -a * w3 + b * v3 - c * w3 * w3, -a * w4 + b * v4 - c * w4 * w4)


@njit(cache=True)
def _along(s, h, k):  # type: ignore[no-untyped-def]
    """s + h·k, element by element (an RK4 stage's argument)."""
    return (s[0] + h * k[0], s[1] + h * k[1], s[2] + h * k[2], s[3] + h * k[3],
            s[4] + h * k[4], s[5] + h * k[5], s[6] + h * k[6], s[7] + h * k[7],
            s[8] + h * k[8], s[9] + h * k[9], s[10] + h * k[10], s[11] + h * k[11],
            s[12] + h * k[12], s[13] + h * k[13], s[14] + h * k[14], s[15] + h * k[15])


@njit(cache=True)
def rk4_step(s, h, volts, wind, rates):  # type: ignore[no-untyped-def]
    """One classical RK4 step with voltages held (model.rk4_step says why RK4 at 5 ms)."""
    k1 = derivative(s, volts, wind, rates)
    h2 = 0.5 * h
    k2 = derivative(_along(s, h2, k1), volts, wind, rates)
    k3 = derivative(_along(s, h2, k2), volts, wind, rates)
    k4 = derivative(_along(s, h, k3), volts, wind, rates)
    h6 = h / 6.0
    return (s[0] + h6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
            s[1] + h6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
            s[2] + h6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]),
            s[3] + h6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]),
            s[4] + h6 * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4]),
            s[5] + h6 * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5]),
            s[6] + h6 * (k1[6] + 2.0 * k2[6] + 2.0 * k3[6] + k4[6]),
            s[7] + h6 * (k1[7] + 2.0 * k2[7] + 2.0 * k3[7] + k4[7]),
            s[8] + h6 * (k1[8] + 2.0 * k2[8] + 2.0 * k3[8] + k4[8]),
            s[9] + h6 * (k1[9] + 2.0 * k2[9] + 2.0 * k3[9] + k4[9]),
            s[10] + h6 * (k1[10] + 2.0 * k2[10] + 2.0 * k3[10] + k4[10]),
            s[11] + h6 * (k1[11] + 2.0 * k2[11] + 2.0 * k3[11] + k4[11]),
            s[12] + h6 * (k1[12] + 2.0 * k2[12] + 2.0 * k3[12] + k4[12]),
            s[13] + h6 * (k1[13] + 2.0 * k2[13] + 2.0 * k3[13] + k4[13]),
            s[14] + h6 * (k1[14] + 2.0 * k2[14] + 2.0 * k3[14] + k4[14]),
            s[15] + h6 * (k1[15] + 2.0 * k2[15] + 2.0 * k3[15] + k4[15]))


@njit(cache=True)
def ground_contact(s):  # type: ignore[no-untyped-def]
    """(state, on_ground): clamped to rest level and still on z = 0 once touching and not climbing
    (model.ground_contact)."""
    if s[2] > 0.0 or s[5] > 0.0:
        return s, False
    return ((s[0], s[1], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, s[8], 0.0, 0.0, 0.0, s[12], s[13], s[14], s[15]),
            True)


@njit(cache=True)
def physics_step(s, h, volts, wind, rates):  # type: ignore[no-untyped-def]
    """One physics step of the vehicle: RK4, then ground contact between steps."""
    return ground_contact(rk4_step(s, h, volts, wind, rates))


@njit(cache=True)
def _clip(u, lo, hi):  # type: ignore[no-untyped-def]
    return min(hi, max(lo, u))


@njit(cache=True)
def firmware_voltages(s, ud, e0, primed, k):  # type: ignore[no-untyped-def]
    """(voltages, errors) of the firmware's PD loops (model.Firmware): `e0` the previous step's
    errors (ignored unless `primed`), `k` = (max_tilt, max_vz, max_yaw_rate, kp_att, kd_att,
    kp_z, kd_z, kp_yaw, kd_yaw, v0, v_bat, dt)."""
    max_tilt, max_vz, max_yaw_rate, kp_att, kd_att, kp_z, kd_z, kp_yaw, kd_yaw, v0, v_bat, dt = k
    u1, u2, u3, u4 = (_clip(ud[0], -1.0, 1.0), _clip(ud[1], -1.0, 1.0),
                      _clip(ud[2], -1.0, 1.0), _clip(ud[3], -1.0, 1.0))
    phi, theta, vz, q, r = s[6], s[7], s[5], s[10], s[11]
    dpsi = (q * math.sin(phi) + r * math.cos(phi)) / math.cos(theta)   # State.euler_rates' psi'
    err = (u1 * max_tilt - phi, -u2 * max_tilt - theta, u3 * max_vz - vz, -u4 * max_yaw_rate - dpsi)
    if not primed:
        e0 = err
    c_phi = 0.15 * math.tanh(kp_att * err[0] + kd_att * ((err[0] - e0[0]) / dt))
    c_th = 0.15 * math.tanh(kp_att * err[1] + kd_att * ((err[1] - e0[1]) / dt))
    c_z = 0.4 * math.tanh(kp_z * err[2] + kd_z * ((err[2] - e0[2]) / dt))
    c_psi = 0.3 * math.tanh(kp_yaw * err[3] + kd_yaw * ((err[3] - e0[3]) / dt))
    span = v_bat - v0
    # the mixer M, rows (1,-1,1,1), (1,1,1,-1), (-1,1,1,1), (-1,-1,1,-1)
    volts = (_clip(v0 + span * (c_phi - c_th + c_z + c_psi), 0.0, v_bat),
             _clip(v0 + span * (c_phi + c_th + c_z - c_psi), 0.0, v_bat),
             _clip(v0 + span * (-c_phi + c_th + c_z + c_psi), 0.0, v_bat),
             _clip(v0 + span * (-c_phi - c_th + c_z - c_psi), 0.0, v_bat))
    return volts, err


@njit(cache=True)
def observer_update(value, accel, s, cf_m, k, limit):  # type: ignore[no-untyped-def]
    """The disturbance observer's next value (disturbance.DisturbanceObserver): `cf_m` the
    rotor thrust constant and the mass, `k` the filter's dt/(τ + dt), `limit` its bound (m/s²)."""
    cf, m = cf_m
    thrust = cf * (s[12] * s[12] + s[13] * s[13] + s[14] * s[14] + s[15] * s[15]) / m
    sphi, cphi = math.sin(s[6]), math.cos(s[6])
    sth, cth = math.sin(s[7]), math.cos(s[7])
    spsi, cpsi = math.sin(s[8]), math.cos(s[8])
    bx = cpsi * sth * cphi + spsi * sphi
    by = spsi * sth * cphi - cpsi * sphi
    bz = cth * cphi
    raw = (accel[0] - thrust * bx, accel[1] - thrust * by, accel[2] - thrust * bz + G)
    return (_clip(value[0] + k * (raw[0] - value[0]), -limit, limit),
            _clip(value[1] + k * (raw[1] - value[1]), -limit, limit),
            _clip(value[2] + k * (raw[2] - value[2]), -limit, limit))


DISARMED, IDLE, FLYING = 0, 1, 2
"""What drives the motors in `run_steps`: nothing, the idle voltage, the firmware's loops."""


@njit(cache=True)
def run_steps(s, winds, h, rates, drive, ud, e0, primed, firmware, idle_volts,  # type: ignore[no-untyped-def]
              observed, value, cf_m, k, limit):
    """len(winds) physics steps with the commands `ud` held (between two controller updates) and
    ideal sensors, so the firmware flies on the true state: each step the firmware's voltages
    (`drive` FLYING; its memory e0, primed), RK4 in that step's wind, ground contact and, if
    `observed`, the disturbance observer fed the step's true acceleration (at zero on the ground
    and disarmed, as DisturbanceObserver.reset). Returns (state, on_ground, volts, e0, primed,
    observer value)."""
    volts, on_ground = (0.0, 0.0, 0.0, 0.0), False
    for i in range(winds.shape[0]):
        if drive == FLYING:
            volts, e0 = firmware_voltages(s, ud, e0, primed, firmware)
            primed = True
        elif drive == IDLE:
            volts = idle_volts
        after, on_ground = physics_step(s, h, volts, (winds[i, 0], winds[i, 1], winds[i, 2]), rates)
        if observed:
            if on_ground or drive == DISARMED:
                value = (0.0, 0.0, 0.0)
            else:
                accel = ((after[3] - s[3]) / h, (after[4] - s[4]) / h, (after[5] - s[5]) / h)
                value = observer_update(value, accel, after, cf_m, k, limit)
        s = after
    return s, on_ground, volts, e0, primed, value
