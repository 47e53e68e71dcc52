"""How a real autopilot flies our position targets: ArduCopter GUIDED and PX4 OFFBOARD, as models.

A real vehicle does not follow a ``SET_POSITION_TARGET_LOCAL_NED`` stream exactly: the autopilot
shapes it, closes its own position and velocity loops on it and tilts with a lag. On ArduCopter
SITL a stream whose velocity never passed 1.48 m/s flew 3.2 m/s, because its acceleration
feed-forward swung +-2 m/s^2 within a quarter second; the simulator's vehicle, which followed
setpoints to 1.8 mm, could show none of that. These are reduced-order models of the two position
controllers, read from their source (ArduCopter master ``mode_guided.cpp``, ``AC_PosControl``,
``AP_Math/control.cpp``; PX4 main ``mc_pos_control/PositionControl``) and fitted to SITL
(``scripts/fit_autopilot_model.py``):

* ArduCopter GUIDED (``ardupilot_step``, 400 Hz): each message's target (p_t, v_t, a_t) is held
  and extrapolated along its own velocity and acceleration every tick; a jerk-limited shaper
  (``shape_pos_vel_accel``: the square-root controllers of ``control.cpp``, gains J/A and J/2A)
  makes a desired state (p_d, v_d, a_d) follow it. WPNAV_SPEED / WPNAV_ACCEL limit only the
  shaper's *correction*; the feed-forward passes unlimited, only the jerk limit PSC_JERK_NE acts
  on the sum. Then the position P (sqrt controller) and velocity PID (filtered at 5 Hz) add to a_d,
  the total capped by the lean angle, and the vehicle's acceleration follows that command through
  the attitude loop (``ATC_INPUT_TC``) and a short delay, as two first-order lags. The shaper
  tracking position is why a lagging shaper makes the vehicle fly faster than the target to catch
  up: the overshoot.
* PX4 OFFBOARD (``px4_step``, 100 Hz: its EKF rate): the message is held (no extrapolation);
  velocity setpoint = feed-forward + MPC_XY_P times the position error, the total capped at
  MPC_XY_VEL_MAX (the correction has priority); acceleration = feed-forward + velocity PID (D on
  the measured acceleration), tilt-limited; the tilt follows at about 1 / MC_ROLL_P.

Each model integrates its own point mass: its (p, v, a) is the vehicle's motion as the autopilot
flies it, which ``AutopilotPositionControl`` hands to the quadrotor's tracking controller as the
setpoint (the plant realizes it to millimetres: the attitude dynamics). Nothing here knows the
plan: only the stream of targets, as the autopilot does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from ttl_drake.control.tracking_controller import (
    SETPOINT_ACCELERATION,
    SETPOINT_POSITION,
    SETPOINT_SIZE,
    SETPOINT_VELOCITY,
    SETPOINT_YAW,
    SETPOINT_YAW_RATE,
    make_setpoint,
)

GRAVITY = 9.81


# --- Parameters (the autopilots' own names and defaults, SI units) ------------------------------
@dataclass(kw_only=True)
class ArduCopterGuided:
    """ArduCopter GUIDED with a position + velocity + acceleration target (master, 2026)."""

    # Main loop rate (SCHED_LOOP_RATE) [Hz].
    loop_rate_hz: float = 400.0
    # Shaper jerk limits (PSC_JERK_NE, PSC_JERK_D) [m/s^3].
    jerk_ne: float = 5.0
    jerk_d: float = 5.0
    # Vertical correction acceleration (WPNAV_ACCEL_Z / 100) [m/s^2] and climb / descent speeds of
    # the correction (WPNAV_SPEED_UP / _DN; the link sets them to the scenario's limits).
    accel_d: float = 1.0
    speed_up: float = 2.5
    speed_down: float = 1.5
    # Position P (PSC_NE_POS_P, PSC_D_POS_P) [1/s]; velocity PID (PSC_NE_VEL_P/I/D [1/s, 1/s^2, s],
    # PSC_D_VEL_P), integrator limit [m/s^2] and the error / derivative filters (FLTE, FLTD) [Hz].
    pos_p_ne: float = 1.0
    pos_p_d: float = 1.0
    vel_p_ne: float = 2.0
    vel_i_ne: float = 1.0
    vel_d_ne: float = 0.25
    vel_imax_ne: float = 10.0
    vel_filter_hz: float = 5.0
    vel_p_d: float = 5.0
    # Lean limit (ANGLE_MAX) [deg]: the only limit on the total horizontal acceleration.
    angle_max_deg: float = 30.0
    # Acceleration response: the attitude input shaping (ATC_INPUT_TC, 0.15 s) and what follows it
    # (rate loops, motors), modelled as a second first-order lag [s]; the vertical thrust lag [s].
    # Fitted (scripts/fit_autopilot_model.py) on three replays of our targets on ArduCopter SITL
    # (master 90700977c5): 0.10 s and none; top speeds 1.87 / 1.45 / 1.57 m/s against SITL's
    # 1.83 / 1.42 / 1.53 (velocity error 0.05-0.07 m/s rms; tests/fixtures/autopilot/).
    attitude_tc: float = 0.10
    response_delay: float = 0.0
    thrust_tc: float = 0.1
    # Yaw: the autopilot's slew limit (ATC_SLEW_YAW) [deg/s] and the heading's response [s].
    yaw_slew_deg: float = 60.0
    yaw_tc: float = 0.15
    # Without a new message for this long the target's velocity and acceleration are zeroed
    # (GUID_TIMEOUT) [s].
    timeout: float = 3.0


@dataclass(kw_only=True)
class Px4Offboard:
    """PX4 OFFBOARD with a position + velocity + acceleration target (main, 2026)."""

    # mc_pos_control runs on every local-position update (EKF2_PREDICT_US = 10 ms) [Hz].
    loop_rate_hz: float = 100.0
    # Position P (MPC_XY_P, MPC_Z_P) [1/s]; velocity PID (MPC_XY_VEL_P/I/D_ACC, MPC_Z_VEL_*_ACC).
    pos_p_xy: float = 0.95
    pos_p_z: float = 1.0
    vel_p_xy: float = 1.8
    vel_i_xy: float = 0.4
    vel_d_xy: float = 0.2
    vel_p_z: float = 4.0
    vel_i_z: float = 2.0
    # The derivative's low-pass (MPC_VELD_LP) [Hz].
    vel_d_filter_hz: float = 5.0
    # Velocity limits of the total setpoint in offboard (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP / _DN;
    # the link sets them to the scenario's limits) [m/s].
    vel_max_xy: float = 12.0
    vel_max_up: float = 3.0
    vel_max_down: float = 1.5
    # Tilt limit (MPC_TILTMAX_AIR) [deg].
    tilt_max_deg: float = 45.0
    # Tilt response (about 1 / MC_ROLL_P) [s], the rate loop's delay [s], the thrust lag [s].
    attitude_tc: float = 0.25
    response_delay: float = 0.025
    thrust_tc: float = 0.08
    # Heading response [s] and rate limit (MPC_YAWRAUTO_MAX) [deg/s].
    yaw_tc: float = 0.2
    yaw_slew_deg: float = 45.0


# --- ArduPilot's square-root controller and shaper (AP_Math/control.cpp) -------------------------
def sqrt_controller(error: float, p: float, second_order_limit: float, dt: float) -> float:
    """``sqrt_controller``: linear ``p e`` near zero, the square root of a constant-deceleration
    stop beyond ``second_order_limit / p^2``, never more than the error covers in one step."""
    if second_order_limit <= 0.0:
        correction = error * p
    elif p == 0.0:
        correction = math.copysign(math.sqrt(2.0 * second_order_limit * abs(error)), error)
    else:
        linear = second_order_limit / (p * p)
        if abs(error) > linear:
            correction = math.copysign(
                math.sqrt(2.0 * second_order_limit * (abs(error) - linear / 2.0)), error
            )
        else:
            correction = error * p
    if dt > 0.0 and abs(correction) > abs(error) / dt:
        correction = error / dt
    return correction


def _sqrt_controller_2d(ex: float, ey: float, p: float, limit: float, dt: float) -> tuple[float, float]:
    """The vector form: the scalar controller on the error's length, along the error."""
    n = math.hypot(ex, ey)
    if n < 1e-12:
        return 0.0, 0.0
    c = sqrt_controller(n, p, limit, dt) / n
    return ex * c, ey * c


def _limit_2d(x: float, y: float, limit: float) -> tuple[float, float]:
    n = math.hypot(x, y)
    if n > limit > 0.0:
        return x * limit / n, y * limit / n
    return x, y


# --- State layout (one flat vector: the LeafSystem's discrete state) ------------------------------
# target as last received (and, on ArduCopter, extrapolated), its receive time and stream index;
# the shaper's desired state; the velocity loop's filter and integrator; the modelled vehicle.
_T_P, _T_V, _T_A = slice(0, 3), slice(3, 6), slice(6, 9)
_T_YAW, _T_YAW_RATE, _T_TIME, _T_INDEX = 9, 10, 11, 12
_D_P, _D_V, _D_A = slice(13, 16), slice(16, 19), slice(19, 22)
_I, _EF, _DF = slice(22, 25), slice(25, 28), slice(28, 31)  # integrator, filtered error, derivative
_P, _V, _A, _A1 = slice(31, 34), slice(34, 37), slice(37, 40), slice(40, 43)  # _A1: first lag
_YAW, _YAW_RATE = 43, 44
STATE_SIZE = 45


def initial_state(position, yaw: float = 0.0) -> np.ndarray:
    """At rest at ``position`` with ``yaw``, holding there (no message yet)."""
    x = np.zeros(STATE_SIZE)
    x[_T_P] = x[_D_P] = x[_P] = position
    x[_T_YAW] = x[_YAW] = yaw
    x[_T_TIME] = -math.inf
    x[_T_INDEX] = -1
    return x


def receive_target(x: np.ndarray, target: np.ndarray, t: float, index: int) -> np.ndarray:
    """A new message: the target is (p, v, a, yaw, yaw rate) of the flat ``target``. A non-finite
    message is dropped (as both autopilots drop a malformed one)."""
    x = x.copy()
    x[_T_INDEX] = index
    if not np.all(np.isfinite(target[[*range(9), SETPOINT_YAW, SETPOINT_YAW_RATE]])):
        return x
    x[_T_P] = target[SETPOINT_POSITION]
    x[_T_V] = target[SETPOINT_VELOCITY]
    x[_T_A] = target[SETPOINT_ACCELERATION]
    x[_T_YAW] = target[SETPOINT_YAW]
    x[_T_YAW_RATE] = target[SETPOINT_YAW_RATE]
    x[_T_TIME] = t
    return x


def _lag(value: float, goal: float, tc: float, dt: float) -> float:
    return goal if tc <= 0.0 else value + (goal - value) * (1.0 - math.exp(-dt / tc))


def _vehicle_response(s: list, a_cmd: list, tc1: float, tc2: float, tc_z: float, dt: float) -> None:
    """The acceleration follows the command through two lags (xy) or one (z); the point mass moves."""
    for k in range(3):
        if k < 2:
            s[40 + k] = _lag(s[40 + k], a_cmd[k], tc1, dt)
            s[37 + k] = _lag(s[37 + k], s[40 + k], tc2, dt)
        else:
            s[42] = s[39] = _lag(s[39], a_cmd[2], tc_z, dt)
        s[31 + k] += s[34 + k] * dt + 0.5 * s[37 + k] * dt * dt
        s[34 + k] += s[37 + k] * dt


def _yaw_response(s: list, target_yaw: float, target_rate: float, slew: float, tc: float, dt: float) -> None:
    error = math.remainder(target_yaw - s[_YAW], 2.0 * math.pi)
    rate = target_rate + (error / tc if tc > 0.0 else error / dt)
    rate = max(-slew, min(slew, rate))
    s[_YAW_RATE] = rate
    s[_YAW] = math.remainder(s[_YAW] + rate * dt, 2.0 * math.pi)


def ardupilot_step(
    x: np.ndarray, t: float, dt: float, p: ArduCopterGuided, v_max: float, a_max: float
) -> np.ndarray:
    """One tick of ArduCopter GUIDED's position controller and the vehicle it flies.

    ``v_max`` / ``a_max``: WPNAV_SPEED / WPNAV_ACCEL (the link sets them to the scenario's limits):
    the shaper's correction speed and acceleration, not limits of the feed-forward.
    """
    s = x.tolist()
    if t - s[_T_TIME] > p.timeout:  # GUID_TIMEOUT: only the position target is kept
        s[3:9] = [0.0] * 6
    # The desired state moves on its own acceleration (update_pos_vel_accel).
    for k in range(3):
        s[13 + k] += s[16 + k] * dt + 0.5 * s[19 + k] * dt * dt
        s[16 + k] += s[19 + k] * dt
    # shape_pos_vel_accel_xy: the correction toward the target, limited; the feed-forward added.
    j, a = p.jerk_ne, a_max
    vx, vy = _sqrt_controller_2d(s[0] - s[13], s[1] - s[14], 0.5 * j / a, 0.5 * a, dt)
    vx, vy = _limit_2d(vx, vy, v_max)
    vx, vy = vx + s[3], vy + s[4]
    ax, ay = _sqrt_controller_2d(vx - s[16], vy - s[17], j / a, j, dt)
    ax, ay = _limit_2d(ax, ay, a)
    ax, ay = ax + s[6], ay + s[7]
    dax, day = _limit_2d(ax - s[19], ay - s[20], j * dt)  # the jerk limit acts on the sum
    s[19], s[20] = s[19] + dax, s[20] + day
    # The same in z (up positive here; the correction's climb and descent speeds differ).
    jz, az = p.jerk_d, p.accel_d
    vz = sqrt_controller(s[2] - s[15], 0.5 * jz / az, 0.5 * az, dt)
    vz = max(-p.speed_down, min(p.speed_up, vz)) + s[5]
    acz = sqrt_controller(vz - s[18], jz / az, jz, dt)
    acz = max(-az, min(az, acz)) + s[8]
    s[21] += max(-jz * dt, min(jz * dt, acz - s[21]))
    # The target itself moves on between messages (update_pos_vel_accel on the target).
    for k in range(3):
        s[k] += s[3 + k] * dt + 0.5 * s[6 + k] * dt * dt
        s[3 + k] += s[6 + k] * dt
    # Position P (sqrt controller, limited to v_max) and velocity PID, plus the desired acceleration.
    cx, cy = _sqrt_controller_2d(s[13] - s[31], s[14] - s[32], p.pos_p_ne, a_max, dt)
    cx, cy = _limit_2d(cx, cy, v_max)
    alpha = 1.0 - math.exp(-2.0 * math.pi * p.vel_filter_hz * dt)
    a_cmd = [0.0, 0.0, 0.0]
    for k, c in ((0, cx), (1, cy)):
        error = c + s[16 + k] - s[34 + k]
        filtered = s[25 + k] + alpha * (error - s[25 + k])
        derivative = (filtered - s[25 + k]) / dt
        s[28 + k] += alpha * (derivative - s[28 + k])
        s[25 + k] = filtered
        s[22 + k] = max(-p.vel_imax_ne, min(p.vel_imax_ne, s[22 + k] + p.vel_i_ne * filtered * dt))
        a_cmd[k] = p.vel_p_ne * filtered + s[22 + k] + p.vel_d_ne * s[28 + k] + s[19 + k]
    a_cmd[0], a_cmd[1] = _limit_2d(a_cmd[0], a_cmd[1], GRAVITY * math.tan(math.radians(p.angle_max_deg)))
    cz = sqrt_controller(s[15] - s[33], p.pos_p_d, az, dt)
    a_cmd[2] = p.vel_p_d * (max(-p.speed_down, min(p.speed_up, cz)) + s[18] - s[36]) + s[21]
    _vehicle_response(s, a_cmd, p.attitude_tc, p.response_delay, p.thrust_tc, dt)
    target_yaw = s[_T_YAW] + s[_T_YAW_RATE] * max(0.0, min(t - s[_T_TIME], p.timeout))
    _yaw_response(s, target_yaw, s[_T_YAW_RATE], math.radians(p.yaw_slew_deg), p.yaw_tc, dt)
    return np.array(s)


def _constrain_xy(v0: tuple[float, float], v1: tuple[float, float], v_max: float) -> tuple[float, float]:
    """PX4's ``ControlMath::constrainXY``: ``v0 + s v1`` with the largest s in [0, 1] within
    ``v_max``, ``v0`` (the position correction) having priority."""
    n0 = math.hypot(*v0)
    if n0 >= v_max:
        return _limit_2d(v0[0], v0[1], v_max)
    total = (v0[0] + v1[0], v0[1] + v1[1])
    if math.hypot(*total) <= v_max:
        return total
    # |v0 + s v1| = v_max: the positive root.
    a = v1[0] ** 2 + v1[1] ** 2
    b = 2.0 * (v0[0] * v1[0] + v0[1] * v1[1])
    c = n0 * n0 - v_max * v_max
    scale = (-b + math.sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a)
    return v0[0] + scale * v1[0], v0[1] + scale * v1[1]


def px4_step(x: np.ndarray, t: float, dt: float, p: Px4Offboard, v_max: float, a_max: float) -> np.ndarray:
    """One tick of PX4's position controller in OFFBOARD and the vehicle it flies (the target
    held between messages; ``v_max`` is MPC_XY_VEL_MAX as the link sets it; ``a_max`` unused:
    MPC_ACC_HOR does not act in offboard)."""
    del a_max
    s = x.tolist()
    vxy = _constrain_xy(
        (p.pos_p_xy * (s[0] - s[31]), p.pos_p_xy * (s[1] - s[32])), (s[3], s[4]), min(v_max, p.vel_max_xy)
    )
    vz = max(-p.vel_max_down, min(p.vel_max_up, s[5] + p.pos_p_z * (s[2] - s[33])))
    alpha = 1.0 - math.exp(-2.0 * math.pi * p.vel_d_filter_hz * dt)
    a_cmd = [0.0, 0.0, 0.0]
    for k, (v_sp, kp, ki, kd) in enumerate(
        (
            (vxy[0], p.vel_p_xy, p.vel_i_xy, p.vel_d_xy),
            (vxy[1], p.vel_p_xy, p.vel_i_xy, p.vel_d_xy),
            (vz, p.vel_p_z, p.vel_i_z, 0.0),
        )
    ):
        error = v_sp - s[34 + k]
        s[28 + k] += alpha * (s[37 + k] - s[28 + k])  # the measured acceleration, low-passed
        a_cmd[k] = s[6 + k] + kp * error + s[22 + k] - kd * s[28 + k]
        s[22 + k] = max(-GRAVITY, min(GRAVITY, s[22 + k] + ki * error * dt))
    a_cmd[0], a_cmd[1] = _limit_2d(a_cmd[0], a_cmd[1], GRAVITY * math.tan(math.radians(p.tilt_max_deg)))
    _vehicle_response(s, a_cmd, p.attitude_tc, p.response_delay, p.thrust_tc, dt)
    _yaw_response(s, s[_T_YAW], s[_T_YAW_RATE], math.radians(p.yaw_slew_deg), p.yaw_tc, dt)
    return np.array(s)


def model_step(params):
    """The step function of a model's parameters."""
    return ardupilot_step if isinstance(params, ArduCopterGuided) else px4_step


def vehicle_setpoint(x: np.ndarray, elapsed: float = 0.0) -> np.ndarray:
    """The modelled vehicle's motion as a flat setpoint, ``elapsed`` seconds after the state
    (constant acceleration in between: the tracking controller sees a smooth reference)."""
    p, v, a = x[_P], x[_V], x[_A]
    return make_setpoint(
        p + v * elapsed + 0.5 * a * elapsed**2,
        v + a * elapsed,
        a,
        np.zeros(3),
        float(x[_YAW] + x[_YAW_RATE] * elapsed),
        float(x[_YAW_RATE]),
    )


def simulate_targets(params, times, targets, initial, v_max: float, a_max: float, dt: float | None = None):
    """Replays a recorded stream of targets (``times``: receive times [s]; ``targets``: (N, 14)
    flat setpoints) through the model from rest at ``initial`` (p, yaw); returns the model's
    times and states (the vehicle's p, v, a at every tick). The fit and the tests use it."""
    step = model_step(params)
    dt = 1.0 / params.loop_rate_hz if dt is None else dt
    times = np.asarray(times, float)
    x = initial_state(initial[0], initial[1])
    out_t, out_x = [], []
    k = 0
    t = float(times[0])
    while t <= times[-1] + 1e-9:
        while k < len(times) and times[k] <= t + 1e-12:
            x = receive_target(x, np.asarray(targets[k], float), float(times[k]), k)
            k += 1
        x = step(x, t, dt, params, v_max, a_max)
        t += dt
        out_t.append(t)
        out_x.append(x)
    return np.array(out_t), np.array(out_x)


def state_position(x: np.ndarray) -> np.ndarray:
    return x[..., _P]


def state_velocity(x: np.ndarray) -> np.ndarray:
    return x[..., _V]


# --- The LeafSystem -------------------------------------------------------------------------------
class AutopilotPositionControl(LeafSystem):
    """A simulated autopilot between the target stream and the vehicle's tracking controller.

    Every ``1 / stream_rate`` seconds (plus ``link_latency``) it receives the ``target`` input as
    one MAVLink message would arrive; at its loop rate it runs the model; ``setpoint`` is the
    modelled vehicle's motion, extrapolated between ticks.

    .. pydrake_system::

        name: AutopilotPositionControl
        input_ports:
        - target
        output_ports:
        - setpoint
    """

    def __init__(
        self,
        params: ArduCopterGuided | Px4Offboard,
        initial_position,
        initial_yaw: float,
        *,
        max_speed: float,
        max_acceleration: float,
        stream_rate: float = 20.0,
        link_latency: float = 0.005,
        ticks_per_update: int = 4,
    ):
        super().__init__()
        self._params = params
        self._step = model_step(params)
        self._limits = (float(max_speed), float(max_acceleration))
        self._dt = 1.0 / params.loop_rate_hz
        self._ticks = int(ticks_per_update)
        self._stream_period = 1.0 / stream_rate
        self._latency = float(link_latency)
        self._target = self.DeclareVectorInputPort("target", SETPOINT_SIZE)
        self._state_index = self.DeclareDiscreteState(initial_state(initial_position, initial_yaw))
        self._period = self._dt * self._ticks
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._update)
        self.DeclareVectorOutputPort(
            "setpoint",
            BasicVector(SETPOINT_SIZE),
            self._calc_setpoint,
            prerequisites_of_calc={self.xd_ticket()},
        )

    def set_initial(self, context, position, yaw: float) -> None:
        context.SetDiscreteState(self._state_index, initial_state(position, yaw))

    def _update(self, context, discrete_state):
        x = context.get_discrete_state(self._state_index).get_value().copy()
        # The ticks of the period that ends now: the state is the vehicle's at the update's time,
        # and ``setpoint`` extrapolates it until the next update (causal; a period's delay).
        t0 = context.get_time() - self._period
        for tick in range(self._ticks):
            t = t0 + tick * self._dt
            # The messages of the stream that have arrived by t (one at most per stream period).
            index = math.floor((t - self._latency) / self._stream_period + 1e-9)
            if index > x[_T_INDEX]:
                x = receive_target(x, self._target.Eval(context), t, index)
            x = self._step(x, t, self._dt, self._params, *self._limits)
        discrete_state.set_value(self._state_index, x)

    def _calc_setpoint(self, context, output):
        x = context.get_discrete_state(self._state_index).get_value()
        elapsed = context.get_time() - (math.floor(context.get_time() / self._period + 1e-9) * self._period)
        output.SetFromVector(vehicle_setpoint(x, elapsed))
