"""One simulated vehicle: model, firmware loops and position controller at their own rates.

No I/O: the SITL process (MAVLink) and the in-process formation simulator both step this.
Rates follow the real system: physics and firmware at 200 Hz, the ArDrone's 30 Hz command
rate for the position controller (docs/design.md §6).

With a sensor preset other than `ideal` the autopilot flies on what it measures: the sensors
(vehicle_sitl.control.sensors) feed the attitude estimator (vehicle_sitl.control.attitude) and the position
estimator (vehicle_sitl.control.estimator) at every physics step, controller and firmware get
`estimate` (estimated position, velocity, attitude and body rates; the rotor speeds it
commands), and the land detector (vehicle_sitl.control.land_detector) decides what the autopilot
believes about touching the ground. The truth stays in `state`, the physics' contact flag in
`on_ground`. With `ideal` there are no sensors and no estimators: `estimate` is `state` itself
and ground contact is the physics' (`touched_down`). A disturbance observer
(vehicle_sitl.dynamics.disturbance) tells the controller what drag and wind do, from the measured
acceleration. `model_error` makes the physics fly another plant than the nominal model the
firmware, controller and observer know.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from vehicle_sitl.control.attitude import AttitudeEstimator
from vehicle_sitl.control.controller import (
    DEFAULT_GAINS,
    AttitudeSetpoint,
    Gains,
    Setpoint,
    attitude_control,
    control,
    integral_rates,
)
from vehicle_sitl.control.estimator import PositionEstimator
from vehicle_sitl.control.land_detector import Z_VEL_MAX_M_S, LandDetector, LandInputs
from vehicle_sitl.control.sensors import PRESETS, SensorPreset, Sensors, specific_force
from vehicle_sitl.dynamics.disturbance import DisturbanceObserver
from vehicle_sitl.dynamics.model import ArDroneParams, Firmware, ModelError, State, Wind
from vehicle_sitl.dynamics.physics import DISARMED, FLYING, IDLE, G, physics_step, run_steps

IDLE_FRACTION = 0.3  # armed on the ground, rotors spin at this fraction of the hover voltage
# Ground contact in a descent: level, the firmware's vertical-speed loop asked for its fastest
# descent, so the thrust falls to its least and the land detector's maybe-landed can follow (PX4's
# position control likewise stops pushing into the ground once its land detector says contact).
THROTTLED_DOWN = (0.0, 0.0, -1.0, 0.0)
_NO_OBSERVER = ((1.0, 1.0), 0.0, 0.0)   # run_steps' observer constants when there is none (unused)


@dataclass(frozen=True)
class Rates:
    physics_hz: float = 200.0
    control_hz: float = 30.0

    @property
    def physics_dt(self) -> float:
        return 1.0 / self.physics_hz

    @property
    def control_every(self) -> int:
        """Physics steps per controller update (30 Hz on a 200 Hz grid -> every 7th, 28.6 Hz)."""
        return max(1, round(self.physics_hz / self.control_hz))

    @property
    def control_hz_actual(self) -> float:
        """The rate the controller really runs at on the physics grid."""
        return self.physics_hz / self.control_every


class SimVehicle:
    """Steps the ArDrone in fixed physics steps; `setpoint` None with motors armed means idle."""

    def __init__(self, state: State | None = None, params: ArDroneParams | None = None,
                 rates: Rates | None = None, gains: Gains = DEFAULT_GAINS,
                 wind: Wind | None = None, sensors: SensorPreset = PRESETS["ideal"],
                 sensor_seed: int = 0, model_error: ModelError = ModelError()) -> None:
        self.params = params or ArDroneParams()       # the model the autopilot knows
        self.model_error = model_error
        self.plant = model_error.plant(self.params)   # the vehicle the physics flies
        self.rates = rates or Rates()
        self.gains = gains
        self.wind = wind or Wind()
        self.state = State._make(float(v) for v in (state or State()))   # floats: the kernels are typed on them
        self.time = 0.0
        self.armed = False
        self.setpoint: Setpoint | AttitudeSetpoint | None = None
        self.hover_thrust = 0.5             # MPC_THR_HOVER: the thrust of an AttitudeSetpoint that holds altitude
        self.tilt_reference: tuple[float, float] | None = None   # roll, pitch the firmware holds in rate mode
        self.commands: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.integral: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.volts: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.on_ground = self.state.z <= 0.0
        self.wind_now: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._firmware = Firmware(self.params, rate_hz=self.rates.physics_hz)
        self._rates = self.plant.rates                  # what the compiled physics takes, computed once
        self._dt, self._control_every = self.rates.physics_dt, self.rates.control_every
        self._control_dt = self._control_every * self._dt
        v = IDLE_FRACTION * self.params.v0
        self._idle_volts = (v, v, v, v)
        # a steady wind's steps, drawn once (Wind.step would return the mean every time)
        self._resting = False            # the last steps, disarmed in a steady wind, changed nothing
        self._steady_wind = self.wind.step(self._dt) if self.wind.steady else None
        self._steady_winds = np.tile(self._steady_wind, (self._control_every, 1)) if self.wind.steady else None
        self._steps = 0
        self.sensors = sensors
        self._sensors: Sensors | None = None
        self._estimator: PositionEstimator | None = None
        self._attitude: AttitudeEstimator | None = None
        self.land_detector: LandDetector | None = None
        self._estimate: State | None = None
        self.observer = DisturbanceObserver(self.params, gains.disturbance_tau_s) if gains.disturbance_tau_s > 0 else None
        self._observer = self.observer.constants(self._dt) if self.observer is not None else None
        pp = self.params
        self._least_volts = pp.v0 - 0.4 * (pp.v_bat - pp.v0)    # the firmware's least collective (c_z = -0.4)
        if not sensors.ideal:
            s, hz = self.state, self.rates.physics_hz
            self._sensors = Sensors(sensors, sensor_seed, hz, self.time)
            self._estimator = PositionEstimator(sensors, hz, (s.x, s.y, s.z), (s.vx, s.vy, s.vz), self.time)
            self._attitude = AttitudeEstimator(self._dt)
            self.land_detector = LandDetector()
            self._felt = G                      # |specific force| of the last accelerometer sample

    @property
    def estimate(self) -> State:
        """What the autopilot believes: estimated position, velocity, attitude and body rates,
        and the rotor speeds it drives (the truth itself with ideal sensors)."""
        est = self._estimator
        if est is None:
            return self.state
        if self._estimate is None:
            s, att = self.state, self._attitude
            self._estimate = State(*est.position, *est.velocity, *att.euler(), *att.rates, s.w1, s.w2, s.w3, s.w4)
        return self._estimate

    @property
    def touched_down(self) -> bool:
        """What the autopilot believes about ground contact: the land detector's `landed`, or
        with ideal sensing the physics' contact (the truth, as everything else it flies on)."""
        return self.on_ground if self.land_detector is None else self.land_detector.landed

    @property
    def attitude_ready(self) -> bool:
        """The attitude estimate has its tilt and heading (always, with ideal sensors)."""
        return self._attitude is None or self._attitude.ready

    @property
    def estimate_sigma(self) -> tuple[float, float] | None:
        """(σ of x and of y, σ of z) of the position estimate, m; None with ideal sensors."""
        return None if self._estimator is None else self._estimator.sigma

    def arm(self, armed: bool) -> None:
        """Motors on (idle until a setpoint arrives) or off."""
        if armed and not self.armed:
            self._firmware.reset()
            self.integral = (0.0, 0.0, 0.0)
            if self.observer is not None:
                self.observer.reset()
        self.armed = armed
        if not armed:
            self.setpoint = None

    def _tilt(self, dt: float) -> tuple[float, float]:
        """Roll and pitch to hold: the attitude setpoint's, or body rates integrated from where
        the vehicle was when they started (its firmware holds attitudes, PX4's rate loop rates)."""
        sp, s = self.setpoint, self.estimate
        if sp.attitude:
            self.tilt_reference = None
            return sp.roll, sp.pitch
        roll, pitch = self.tilt_reference if self.tilt_reference is not None else (s.phi, s.theta)
        limit = self.params.max_tilt
        self.tilt_reference = (min(limit, max(-limit, roll + sp.rates[0] * dt)),
                               min(limit, max(-limit, pitch + sp.rates[1] * dt)))
        return self.tilt_reference

    def _integrate(self, dt: float) -> None:
        """Advance the controller's integral term; frozen on the ground so it cannot wind up."""
        if self.touched_down:
            return
        lim = self.gains.integral_limit
        (r0, r1, r2), (i0, i1, i2) = integral_rates(self.estimate, self.setpoint, self.gains), self.integral
        self.integral = (min(lim, max(-lim, i0 + r0 * dt)), min(lim, max(-lim, i1 + r1 * dt)),
                         min(lim, max(-lim, i2 + r2 * dt)))

    def _command(self) -> None:
        """The position (or attitude) controller's update, every control_every physics steps
        (the land detector first: what it decides gates the integral term)."""
        dt = self._control_dt
        descending = self.land_detector is not None and self._detect_landing()
        if self.armed and isinstance(self.setpoint, AttitudeSetpoint):
            self.commands = attitude_control(self.estimate, self.setpoint, self._tilt(dt),
                                             self.hover_thrust, self.gains, self.params)
        elif self.armed and self.setpoint is not None:
            self.tilt_reference = None
            self._integrate(dt)
            added = self.integral
            if self.observer is not None:      # ask for what the disturbance does not already give
                (i0, i1, i2), (d0, d1, d2) = added, self.observer.value
                added = (i0 - d0, i1 - d1, i2 - d2)
            self.commands = control(self.estimate, self.setpoint, self.gains, self.params, added)
            if descending and self.land_detector.ground_contact:
                self.commands = THROTTLED_DOWN    # as PX4's position control on ground contact in a descent
        else:
            self.commands = (0.0, 0.0, 0.0, 0.0)

    def step(self) -> None:
        """Advance by one physics step."""
        self.advance(1)

    def advance(self, steps: int) -> None:
        """Advance by `steps` physics steps. Between two controller updates, with ideal sensors,
        the steps run in one compiled call (physics.run_steps); through sensors and the
        estimator they run one at a time, since those draw from Python's seeded generators."""
        while steps > 0:
            phase = self._steps % self._control_every
            if phase == 0:
                self._command()
            run = min(steps, self._control_every - phase)
            if self._estimator is None:
                self._run(run)
            else:
                for _ in range(run):
                    self._sensed_step()
            steps -= run

    def _drive(self) -> int:
        if not self.armed:
            return DISARMED
        return IDLE if self.setpoint is None else FLYING

    def _run(self, steps: int) -> None:
        dt, fw, obs = self._dt, self._firmware, self.observer
        drive = self._drive()
        if self._resting and drive == DISARMED:
            self._tick(steps)           # at rest, motors off, steady wind: the steps change nothing
            return
        if self._steady_winds is not None:
            winds, self.wind_now = self._steady_winds[:steps], self._steady_wind
        else:
            drawn = [self.wind.step(dt) for _ in range(steps)]
            winds, self.wind_now = np.array(drawn), drawn[-1]
        before = tuple(self.state)
        if obs is None:
            nxt, self.on_ground, self.volts, fw.prev_err, fw.primed, _ = run_steps(
                before, winds, dt, self._rates, drive, self.commands, fw.prev_err, fw.primed,
                fw.constants, self._idle_volts, False, (0.0, 0.0, 0.0), *_NO_OBSERVER)
        else:
            nxt, self.on_ground, self.volts, fw.prev_err, fw.primed, obs.value = run_steps(
                before, winds, dt, self._rates, drive, self.commands, fw.prev_err, fw.primed,
                fw.constants, self._idle_volts, True, obs.value, *self._observer)
        # A step that left the state as it was will again, with the same inputs: exactly at rest.
        self._resting = drive == DISARMED and self._steady_winds is not None and nxt == before
        self.state = State._make(nxt)
        self._tick(steps)

    def _tick(self, steps: int) -> None:
        for _ in range(steps):
            self.time += self._dt
        self._steps += steps

    def _detect_landing(self) -> bool:
        """One land-detector update from what the autopilot knows: the thrust it commands (as a
        fraction of the firmware's least-to-hover collective), its estimates, its setpoint.
        Returns whether the setpoint asks to descend."""
        e, sp = self.estimate, self.setpoint
        least, hover = self._least_volts, self.params.v0
        thrust = (sum(self.volts) / 4.0 - least) / (hover - least)
        descent = isinstance(sp, Setpoint) and sp.velocity[2] is not None and sp.velocity[2] < -Z_VEL_MAX_M_S
        asked = descent or not isinstance(sp, Setpoint)     # no climb-rate control: not required
        self.land_detector.update(self.time, LandInputs(self.armed, thrust, (e.vx, e.vy, e.vz), (e.p, e.q, e.r),
                                                        asked, self._felt))
        return descent

    def _sensed_step(self) -> None:
        """One physics step through the sensors: the estimators see it, and the observer gets the
        acceleration the autopilot measures (its accelerometer in its estimated attitude, less
        the estimated bias)."""
        dt, drive = self._dt, self._drive()
        if drive == FLYING:
            self.volts = self._firmware.voltages(self.estimate, self.commands)
        else:
            self.volts = self._idle_volts if drive == IDLE else (0.0, 0.0, 0.0, 0.0)
        self.wind_now = self.wind.step(dt)
        before = self.state
        nxt, self.on_ground = physics_step(before, dt, self.volts, self.wind_now, self._rates)
        self.state = s = State._make(nxt)
        self.time += dt
        self._steps += 1
        accel = self._sense(((s.vx - before.vx) / dt, (s.vy - before.vy) / dt, (s.vz - before.vz) / dt))
        if self.observer is not None:
            if self.touched_down or not self.armed:
                self.observer.reset()
            else:
                self.observer.update(accel, self.estimate, dt)

    def _sense(self, true_accel: tuple[float, float, float]) -> tuple[float, float, float]:
        """The sensors see the step just taken (its mean acceleration `true_accel`, ENU): the
        attitude estimator turns and corrects, the position estimator predicts with the measured
        acceleration and fuses the fixes that arrived. Returns that acceleration (ENU, m/s²)
        less the position estimator's error of it."""
        s, sensors, est, att = self.state, self._sensors, self._estimator, self._attitude
        force = sensors.accelerometer.measure(specific_force(true_accel, s.phi, s.theta, s.psi))
        self._felt = math.sqrt(force[0] * force[0] + force[1] * force[1] + force[2] * force[2])
        rates = sensors.gyroscope.measure((s.p, s.q, s.r))
        taken = att.update(rates, force, est.acceleration_error, at_rest=not self.armed)
        if taken != (0.0, 0.0, 0.0):
            est.took_out(taken)
        fx, fy, fz = att.to_world(force)
        est.predict((fx, fy, fz - G))
        truth, speed = (s.x, s.y, s.z), (s.vx, s.vy, s.vz)
        for fix in sensors.horizontal.step(self.time, truth, speed):
            est.fuse_horizontal(fix)
        for fix in sensors.vertical.step(self.time, truth, speed):
            est.fuse_vertical(fix)
        for fix in sensors.heading.step(self.time, (s.psi,)):
            att.heading_fix(fix.position[0])
        self._estimate = None
        ex, ey, ez = est.acceleration_error
        return fx - ex, fy - ey, fz - G - ez


def warm_up() -> None:
    """Compile every kernel a vehicle flies with (or load it from numba's cache) before any clock
    or link runs. A first compile holds the GIL for seconds: met mid-flight, it stalls the whole
    process (on a cold cache mlcs fly's setpoints once stopped that long and a vehicle left
    offboard). Each path runs once: ideal sensors and sensed, with and without the observer,
    disarmed, idle and flying, in a gusty wind."""
    setpoint = Setpoint(position=(0.0, 0.0, 1.0), velocity=(0.0, 0.0, 0.0), acceleration=(0.0, 0.0, 0.0), yaw=0.0)
    for sensors in ("ideal", "rtk"):
        for gains in (DEFAULT_GAINS, replace(DEFAULT_GAINS, disturbance_tau_s=0.0)):
            v = SimVehicle(wind=Wind(mean=(0.5, 0.0, 0.0), gust_sigma=0.2, seed=0), gains=gains,
                           sensors=PRESETS[sensors])
            v.advance(v._control_every)
            v.arm(True)
            v.advance(v._control_every)
            v.setpoint = setpoint
            v.advance(2 * v._control_every)
