"""Parrot ArDrone 2.0 model: rigid body (paper eq. 1), four DC motors, firmware low-level loops.

Frames: world ENU (z up), body x forward / z up, R = Rz(psi) Ry(theta) Rx(phi) (docs/design.md §4, §6).
The paper's eq. (1) writes the rotational dynamics in Euler-angle coordinates with
M_r = W^T J W; we integrate the same Lagrangian dynamics in body rates (J w' = tau - w x J w,
eta' = W^-1 w), which is the identical system without inverting M_r.

All functions are pure and scalar (math, not numpy): numpy's per-call cost, above the arithmetic
of a whole RK4 step (docs/design.md §6), would cap the simulation's speed. Their arithmetic is
compiled in `physics` (numba); the functions here are its typed, documented entry points.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import NamedTuple, Sequence

from vehicle_sitl.dynamics import physics
from vehicle_sitl.dynamics.turbulence import DrydenTurbulence

G = physics.G  # m/s^2, as in the group's ArDrone code


@dataclass(frozen=True)
class ArDroneParams:
    """Physical and firmware constants of the ArDrone 2.0 (docs/design.md §6), SI units."""

    m: float = 0.429
    ixx: float = 2.237568e-3
    iyy: float = 2.985236e-3
    izz: float = 4.80374e-3
    arm: float = 0.1785          # k1: rotor distance from the centre, m
    cf: float = 8.048e-6         # rotor thrust N/(rad/s)^2
    ct: float = 2.423e-7         # rotor drag torque N m/(rad/s)^2
    gear: float = 8.625          # r
    res: float = 0.6029          # R, ohm
    jm: float = 0.1215
    bm: float = 3.74
    km: float = 130.14
    kb: float = 1.3014e-3
    v_bat: float = 11.1
    # firmware PD gains (kp, kd) on roll, pitch, yaw rate and vertical speed errors
    kp_att: float = 0.1
    kd_att: float = 0.1
    kp_yaw: float = 0.1
    kd_yaw: float = 0.05
    kp_z: float = 5.0
    kd_z: float = 0.05
    # command scale: Ud in [-1, 1] maps to these references
    max_tilt: float = math.radians(15.0)
    max_vz: float = 1.0
    max_yaw_rate: float = math.radians(100.0)
    drag: float = 0.0            # linear translational drag, kg/s (~0.17 for the ArDrone)

    @property
    def w0(self) -> float:
        """Hover rotor speed, rad/s."""
        return math.sqrt(self.m * G / (4.0 * self.cf))

    @cached_property
    def v0(self) -> float:
        """Motor voltage that holds W0 in steady state (group's code: Vo)."""
        w0 = self.w0
        return (self.res * self.bm / self.km + self.kb) * w0 + self.res / (self.gear * self.km) * self.ct * w0 * w0

    @cached_property
    def rates(self) -> tuple[float, ...]:
        """The constants `derivative` needs, computed once: the model runs 800 times a vehicle
        second, and looking them up and recombining them each time was a sizeable share of its cost."""
        return (self.cf, self.arm * 0.7071067811865476, self.ct / self.cf, 1.0 / self.m, self.drag,
                self.ixx, self.iyy, self.izz, self.izz - self.iyy, self.ixx - self.izz, self.iyy - self.ixx,
                (self.bm + self.km * self.kb / self.res) / self.jm, self.km / (self.res * self.jm),
                self.ct / (self.gear * self.jm))


class State(NamedTuple):
    """Vehicle state in world ENU; angles ZYX (rad), body rates (rad/s), rotor speeds (rad/s)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    phi: float = 0.0
    theta: float = 0.0
    psi: float = 0.0
    p: float = 0.0
    q: float = 0.0
    r: float = 0.0
    w1: float = 0.0
    w2: float = 0.0
    w3: float = 0.0
    w4: float = 0.0

    def euler_rates(self) -> tuple[float, float, float]:
        """(phi', theta', psi') from body rates: eta' = W^-1 w."""
        sphi, cphi = math.sin(self.phi), math.cos(self.phi)
        cth = math.cos(self.theta)
        tth = math.tan(self.theta)
        qs = self.q * sphi + self.r * cphi
        return self.p + qs * tth, self.q * cphi - self.r * sphi, qs / cth


def hover_state(x: float = 0.0, y: float = 0.0, z: float = 0.0, psi: float = 0.0,
                params: ArDroneParams | None = None) -> State:
    """A state at rest in hover (rotors at W0)."""
    w0 = (params or ArDroneParams()).w0
    return State(x=x, y=y, z=z, psi=psi, w1=w0, w2=w0, w3=w0, w4=w0)


def _floats(values: Sequence[float]) -> tuple[float, ...]:
    """A plain float tuple: the one argument type the compiled kernels are built for."""
    return tuple(float(v) for v in values)


def derivative(s: Sequence[float], volts: Sequence[float], wind: Sequence[float],
               pp: ArDroneParams) -> list[float]:
    """Time derivative of the 16-element state for fixed motor voltages and wind (ENU, m/s):
    paper eq. (1) in body rates, the X-configuration mixer's torques, the motors' first-order
    electrical dynamics (physics.derivative has the formulas)."""
    return list(physics.derivative(_floats(s), _floats(volts), _floats(wind), pp.rates))


def rk4_step(s: Sequence[float], h: float, volts: Sequence[float], wind: Sequence[float],
             pp: ArDroneParams) -> list[float]:
    """One classical RK4 step with voltages held (zero-order hold of the firmware output).

    The stiffest mode is the motor pole at -(Bm + Km Kb/R)/Jm ~ -33 1/s; RK4 is stable for
    |h lambda| < 2.78 (h < 84 ms) and its error at h = 5 ms is far below the sensor noise.
    """
    return list(physics.rk4_step(_floats(s), float(h), _floats(volts), _floats(wind), pp.rates))


def ground_contact(s: Sequence[float]) -> tuple[list[float], bool]:
    """Clamp the state to the ground plane z = 0; returns (state, on_ground).

    A rigid, high-friction ground: once the vehicle touches it and is not climbing, it rests
    level and still. Applied between integration steps, not inside them.
    """
    out, on_ground = physics.ground_contact(_floats(s))
    return list(out), on_ground


@dataclass
class Firmware:
    """The ArDrone's on-board loops: discrete PD on roll, pitch, vertical speed and yaw rate.

    Ud in [-1, 1] maps to references phi = Ud1*15deg, theta = -Ud2*15deg, z' = Ud3*1 m/s,
    psi' = -Ud4*100deg/s (the firmware's sign convention, docs/design.md §6); the PD outputs go through
    the mixer M to the four motor voltages.
    """

    params: ArDroneParams
    rate_hz: float = 200.0
    prev_err: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)   # the derivative's memory
    primed: bool = False                                                  # prev_err holds a step's errors
    constants: tuple[float, ...] = field(init=False)                      # what physics.firmware_voltages takes

    def __post_init__(self) -> None:
        pp = self.params
        self.constants = (pp.max_tilt, pp.max_vz, pp.max_yaw_rate, pp.kp_att, pp.kd_att, pp.kp_z, pp.kd_z,
                           pp.kp_yaw, pp.kd_yaw, pp.v0, pp.v_bat, 1.0 / self.rate_hz)

    def reset(self) -> None:
        """Forget the derivative memory (on arming, after a ground reset)."""
        self.prev_err = (0.0, 0.0, 0.0, 0.0)
        self.primed = False

    def voltages(self, s: State | Sequence[float], ud: Sequence[float]) -> tuple[float, float, float, float]:
        """Motor voltages for commands ud = (Ud1..Ud4), each clipped to [-1, 1]: each loop's PD
        output through tanh, then the mixer M (physics.firmware_voltages)."""
        volts, self.prev_err = physics.firmware_voltages(tuple(s), tuple(ud), self.prev_err, self.primed,
                                                         self.constants)
        self.primed = True
        return volts


@dataclass
class Wind:
    """Mean wind plus seeded first-order Gauss-Markov gusts (ENU, m/s), and Dryden turbulence
    where given; reproducible per seed."""

    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_sigma: float = 0.0
    tau_s: float = 2.0
    seed: int = 0
    turbulence: DrydenTurbulence | None = None
    _gust: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    _rng: random.Random = field(init=False)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)

    @property
    def steady(self) -> bool:
        """No gusts and no turbulence: every step returns the mean."""
        return self.gust_sigma <= 0.0 and self.turbulence is None

    def step(self, dt: float) -> tuple[float, float, float]:
        """Advance the gust process by dt and return the wind velocity."""
        if self.gust_sigma > 0.0:
            a = math.exp(-dt / self.tau_s)
            b = self.gust_sigma * math.sqrt(1.0 - a * a)
            self._gust = [a * g + b * self._rng.gauss(0.0, 1.0) for g in self._gust]
        wind = (self.mean[0] + self._gust[0], self.mean[1] + self._gust[1], self.mean[2] + self._gust[2])
        if self.turbulence is None:
            return wind
        tu, tv, tw = self.turbulence.step()
        return wind[0] + tu, wind[1] + tv, wind[2] + tw


def vehicle_wind(seed: int, sysid: int, shared: bool, mean: tuple[float, float, float], gust_sigma: float,
                 tau_s: float, turbulence: str, dt: float) -> Wind:
    """The wind one vehicle flies in, seeded the same way in `mlcs sim` and `mlcs sitl` (so the
    same seed gives the same wind): every vehicle its own gusts, or all the same with `shared`."""
    base = seed * 1000 + (1 if shared else sysid)
    dryden = DrydenTurbulence(turbulence, mean, dt, seed=f"dryden/{base}") if turbulence != "none" else None
    return Wind(mean=mean, gust_sigma=gust_sigma, tau_s=tau_s, seed=base, turbulence=dryden)


def with_drag(params: ArDroneParams, drag: float) -> ArDroneParams:
    """Copy of params with another linear drag coefficient."""
    return replace(params, drag=drag)


DEFAULT_MODEL_ERROR_PCT = 5.0   # ± mass, thrust and drag error of a vehicle flying on sensors


def model_error_percent(percent: float | None, ideal_sensors: bool) -> float:
    """The ±% of a vehicle's model errors: `percent` if given, else 5 for a vehicle with sensors
    and 0 for one with ideal sensing (which knows everything exactly, its plant included)."""
    if percent is not None:
        return percent
    return 0.0 if ideal_sensors else DEFAULT_MODEL_ERROR_PCT


@dataclass(frozen=True)
class ModelError:
    """How one vehicle differs from the model its autopilot knows (fractions: 0.03 is 3 % more):
    its mass, its rotors' thrust coefficient and its drag. The physics flies the erred plant;
    the firmware's hover voltage, the controller and the disturbance observer keep the nominal
    model, so nothing on board knows the plant exactly (docs/design.md §6)."""

    mass: float = 0.0
    thrust: float = 0.0
    drag: float = 0.0

    @classmethod
    def drawn(cls, percent: float, seed: int) -> "ModelError":
        """Each error uniform in ±percent, from vehicle `seed`'s own stream (the same vehicle of
        `mlcs sim --seed S` and `mlcs sitl --seed S` draws the same plant)."""
        if not (math.isfinite(percent) and 0.0 <= percent < 100.0):
            raise ValueError(f"model error must be a percentage in [0, 100), got {percent}")
        rng = random.Random(f"model-error/{seed}")
        return cls(*(percent / 100.0 * rng.uniform(-1.0, 1.0) for _ in range(3)))

    def plant(self, params: ArDroneParams) -> ArDroneParams:
        """The vehicle as the physics flies it."""
        return replace(params, m=params.m * (1.0 + self.mass), cf=params.cf * (1.0 + self.thrust),
                       drag=params.drag * (1.0 + self.drag))

    def as_dict(self) -> dict[str, float]:
        """For report.json's conditions: each error in percent."""
        return {"mass_pct": round(100.0 * self.mass, 4), "thrust_pct": round(100.0 * self.thrust, 4),
                "drag_pct": round(100.0 * self.drag, 4)}
