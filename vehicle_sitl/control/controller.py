"""Underactuated nonlinear position controller for the ArDrone (Brandão et al., ref. [21]).

Per active axis eta = a_d + k1 tanh(k2 e) + k3 tanh(k4 e'), with k3 = sqrt(4 k1) and
k4 = sqrt(4 k1 k2) / k3; roll and pitch references come from the passive x/y dynamics,
phi_d = atan2((eta_x sin psi - eta_y cos psi) cos theta, eta_z + g),
theta_d = atan2(eta_x cos psi + eta_y sin psi, eta_z + g) (docs/design.md §6).

The firmware loops have unit DC gain, so the commands are the references scaled to [-1, 1]:
Ud1 = phi_d/15deg, Ud2 = -theta_d/15deg, Ud3 = z' + eta_z/25.4 (the firmware vertical-speed
bandwidth), Ud4 = -psi'_cmd/(100deg/s). Any axis may be position, velocity or acceleration
controlled independently, as PX4's type_mask allows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from vehicle_sitl.dynamics.model import ArDroneParams, G, State

VZ_LOOP_BANDWIDTH = 25.4  # 1/s, firmware vertical-speed loop (docs/design.md §6)
YAW_RATE_LOOP_GAIN = 8.0  # body-rate offboard: proportional gain on the yaw-rate error
INTEGRATE_BELOW_VEL_ERR = 0.1  # m/s: integrate position error only once the axis has settled

Axis3 = tuple[float | None, float | None, float | None]


@dataclass(frozen=True, slots=True)
class Setpoint:
    """What the vehicle is asked to fly, world ENU; None leaves a component uncontrolled.

    An axis with a position tracks position (velocity and acceleration are feed-forward);
    with only a velocity it tracks velocity; with only an acceleration it flies it open loop.
    Without yaw or yaw rate the heading is held by commanding zero yaw rate.
    """

    position: Axis3 = (None, None, None)
    velocity: Axis3 = (None, None, None)
    acceleration: Axis3 = (None, None, None)
    yaw: float | None = None
    yaw_rate: float | None = None

    def is_finite(self) -> bool:
        """True when every given component is a finite number."""
        vals = [*self.position, *self.velocity, *self.acceleration, self.yaw, self.yaw_rate]
        return all(v is None or math.isfinite(v) for v in vals)


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """Attitude or body-rate offboard (SET_ATTITUDE_TARGET, MAVSDK's set_attitude and
    set_attitude_rate), ENU/FLU: roll and pitch (rad) with yaw, or body rates (rad/s) where the
    attitude is None; thrust normalised to [0, 1] (PX4's), MPC_THR_HOVER holding altitude level."""

    roll: float | None = None
    pitch: float | None = None
    yaw: float | None = None
    rates: tuple[float, float, float | None] | None = None   # p, q, r (r None: heading held)
    thrust: float = 0.0

    @property
    def attitude(self) -> bool:
        return self.roll is not None

    def is_finite(self) -> bool:
        vals = [self.roll, self.pitch, self.yaw, self.thrust, *(self.rates or ())]
        return all(v is None or math.isfinite(v) for v in vals)


@dataclass(frozen=True, slots=True)
class AxisGains:
    """k1 (saturation level of the proportional term) and k2 (its slope); ki_pos and ki_vel
    weigh the integral of the position (or, in velocity control, velocity) error that removes
    the steady bias drag and wind leave (like PX4's MPC_*_VEL_I)."""

    k1: float
    k2: float
    ki_pos: float = 0.0
    ki_vel: float = 0.0
    k3: float = field(init=False)      # the damping term's level and slope, from k1 and k2:
    k4: float = field(init=False)      # computed once, the controller reads them at every update

    def __post_init__(self) -> None:
        k3 = math.sqrt(4.0 * self.k1)
        object.__setattr__(self, "k3", k3)
        object.__setattr__(self, "k4", math.sqrt(4.0 * self.k1 * self.k2) / k3)


@dataclass(frozen=True, slots=True)
class Gains:
    """Default gains from docs/design.md §6: x, y (0.5, 2); z (5, 2); yaw (1, 2.5); plus integral gains
    and the disturbance observer's time constant (vehicle_sitl.dynamics.disturbance; 0 turns it off)."""

    x: AxisGains = AxisGains(0.5, 2.0, ki_pos=0.2, ki_vel=0.5)
    y: AxisGains = AxisGains(0.5, 2.0, ki_pos=0.2, ki_vel=0.5)
    z: AxisGains = AxisGains(5.0, 2.0, ki_pos=2.0, ki_vel=0.5)
    psi: AxisGains = AxisGains(1.0, 2.5)
    integral_limit: float = 0.4   # m/s^2, below k1 so the proportional term stays in charge
    disturbance_tau_s: float = 0.2


DEFAULT_GAINS = Gains()


def _axis_accel(g: AxisGains, pos: float, vel: float, sp_pos: float | None,
                sp_vel: float | None, sp_acc: float | None) -> float:
    """eta for one axis under PX4 semantics (position, velocity or acceleration control)."""
    acc = sp_acc if sp_acc is not None else 0.0
    if sp_pos is not None:
        v_d = sp_vel if sp_vel is not None else 0.0
        return acc + g.k1 * math.tanh(g.k2 * (sp_pos - pos)) + g.k3 * math.tanh(g.k4 * (v_d - vel))
    if sp_vel is not None:
        return acc + g.k3 * math.tanh(g.k4 * (sp_vel - vel))
    return acc


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def integral_rates(s: State, sp: Setpoint, gains: Gains = DEFAULT_GAINS) -> tuple[float, float, float]:
    """d/dt of the integral term per axis (m/s^3): ki times the error that axis tracks."""
    out = []
    for g, pos, vel, sp_pos, sp_vel in ((gains.x, s.x, s.vx, sp.position[0], sp.velocity[0]),
                                        (gains.y, s.y, s.vy, sp.position[1], sp.velocity[1]),
                                        (gains.z, s.z, s.vz, sp.position[2], sp.velocity[2])):
        if sp_pos is not None:
            # Integrating through a large move winds the term up and overshoots: wait until
            # the axis flies its velocity reference, which is when only a bias is left.
            v_d = sp_vel if sp_vel is not None else 0.0
            settled = abs(v_d - vel) < INTEGRATE_BELOW_VEL_ERR
            out.append(g.ki_pos * (sp_pos - pos) if settled else 0.0)
        elif sp_vel is not None:
            out.append(g.ki_vel * (sp_vel - vel))
        else:
            out.append(0.0)
    return out[0], out[1], out[2]


def control(s: State, sp: Setpoint, gains: Gains = DEFAULT_GAINS,
            params: ArDroneParams | None = None,
            integral: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[float, float, float, float]:
    """The four ArDrone commands (Ud1..Ud4, each in [-1, 1]) that fly setpoint sp from state s.

    `integral` is the accumulated integral term per axis (m/s^2, see integral_rates), added to
    eta; the caller keeps it because this function has no memory.
    """
    pp = params or _DEFAULT_PARAMS
    px, py, pz = sp.position
    vx, vy, vz = sp.velocity
    ax, ay, az = sp.acceleration
    eta_x = _axis_accel(gains.x, s.x, s.vx, px, vx, ax) + integral[0]
    eta_y = _axis_accel(gains.y, s.y, s.vy, py, vy, ay) + integral[1]
    eta_z = _axis_accel(gains.z, s.z, s.vz, pz, vz, az) + integral[2]
    if pz is None and vz is not None and az is None and integral[2] == 0.0:
        vz_cmd = vz  # pure vertical-speed control is what the firmware loop does natively
    else:
        vz_cmd = s.vz + eta_z / VZ_LOOP_BANDWIDTH
    spsi, cpsi = math.sin(s.psi), math.cos(s.psi)
    lift = max(eta_z + G, 0.1 * G)  # never ask for a tilt past horizontal
    phi_d = math.atan2((eta_x * spsi - eta_y * cpsi) * math.cos(s.theta), lift)
    theta_d = math.atan2(eta_x * cpsi + eta_y * spsi, lift)
    if sp.yaw is not None:
        ff = sp.yaw_rate if sp.yaw_rate is not None else 0.0
        yaw_rate_cmd = ff + gains.psi.k1 * math.tanh(gains.psi.k2 * _wrap(sp.yaw - s.psi))
    elif sp.yaw_rate is not None:
        yaw_rate_cmd = sp.yaw_rate
    else:
        yaw_rate_cmd = 0.0
    clip = lambda u: min(1.0, max(-1.0, u))  # noqa: E731
    return (clip(phi_d / pp.max_tilt), clip(-theta_d / pp.max_tilt),
            clip(vz_cmd / pp.max_vz), clip(-yaw_rate_cmd / pp.max_yaw_rate))


def attitude_control(s: State, sp: AttitudeSetpoint, tilt: tuple[float, float], hover_thrust: float,
                     gains: Gains = DEFAULT_GAINS, params: ArDroneParams | None = None
                     ) -> tuple[float, float, float, float]:
    """The four ArDrone commands for an attitude setpoint: `tilt` is the roll and pitch the
    firmware is to hold (the setpoint's, or its body rates integrated by the caller); thrust
    becomes the vertical acceleration it gives at this tilt, through the firmware's
    vertical-speed loop, as PX4's multicopter turns thrust into lift."""
    pp = params or _DEFAULT_PARAMS
    phi_d, theta_d = tilt
    lift = G * sp.thrust / max(hover_thrust, 1e-3) * math.cos(s.phi) * math.cos(s.theta)
    vz_cmd = s.vz + (lift - G) / VZ_LOOP_BANDWIDTH
    if sp.attitude:
        ff = sp.rates[2] if sp.rates is not None and sp.rates[2] is not None else 0.0
        yaw_rate_cmd = ff + gains.psi.k1 * math.tanh(gains.psi.k2 * _wrap(sp.yaw - s.psi))
    else:       # a rate loop around the firmware's sluggish yaw-rate loop (time constant ~1.3 s), as PX4's
        r_d = sp.rates[2] if sp.rates[2] is not None else 0.0
        psi_rate = (s.q * math.sin(s.phi) + s.r * math.cos(s.phi)) / math.cos(s.theta)
        yaw_rate_cmd = r_d + YAW_RATE_LOOP_GAIN * (r_d - psi_rate)
    clip = lambda u: min(1.0, max(-1.0, u))  # noqa: E731
    return (clip(phi_d / pp.max_tilt), clip(-theta_d / pp.max_tilt),
            clip(vz_cmd / pp.max_vz), clip(-yaw_rate_cmd / pp.max_yaw_rate))


_DEFAULT_PARAMS = ArDroneParams()
