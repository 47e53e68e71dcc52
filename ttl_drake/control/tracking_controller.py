"""Geometric trajectory-tracking controller for ``pydrake.examples.QuadrotorPlant``.

The controller follows Mellinger & Kumar, "Minimum snap trajectory generation and control for
quadrotors" (ICRA 2011): a desired force from position/velocity errors plus feedforward
acceleration and gravity, a desired attitude from that force and the yaw setpoint, an SO(3)
attitude error, and body moments; the thrust and moments are then mapped to propeller forces by
the inverse of the plant's mixer.

QuadrotorPlant conventions (checked against the plant's ``CalcTimeDerivatives`` in the tests):

* state (12) = ``[x, y, z, roll, pitch, yaw, xdot, ydot, zdot, rolldot, pitchdot, yawdot]``,
  world frame z up; the last three are roll-pitch-yaw *rates*, not body angular velocity.
  The attitude is ``R_WB = Rz(yaw) Ry(pitch) Rx(roll)``.
* input (4) = propeller forces ``u``; with force constant ``kF``, moment constant ``kM`` and arm
  length ``L`` the body-frame wrench is ``thrust = kF sum(u)``, ``Mx = L kF (u1 - u3)``,
  ``My = L kF (u2 - u0)``, ``Mz = kM (u0 - u1 + u2 - u3)``.

The flat setpoint (project-wide contract, world frame, z up) is a 14-vector
``[p(3), v(3), a(3), j(3), yaw, yaw_rate]``; see ``make_setpoint`` and the ``SETPOINT_*``
constants.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.examples import QuadrotorPlant
from pydrake.systems.framework import LeafSystem
from pydrake.trajectories import PiecewisePolynomial

STATE_SIZE = 12
NUM_PROPELLERS = 4

SETPOINT_SIZE = 14
SETPOINT_POSITION = slice(0, 3)
SETPOINT_VELOCITY = slice(3, 6)
SETPOINT_ACCELERATION = slice(6, 9)
SETPOINT_JERK = slice(9, 12)
SETPOINT_YAW = 12
SETPOINT_YAW_RATE = 13

# Rows of the trajectory consumed by TrajectorySetpoint.
TRAJECTORY_ROWS = 4

_E_Z = np.array([0.0, 0.0, 1.0])
# Below this norm a direction is considered undefined (e.g. a commanded free fall).
_DEGENERATE_NORM = 1e-9


def _cross(a, b) -> np.ndarray:
    """a x b of two 3-vectors (np.cross costs ~70 us a call; this runs 9 times a control step)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def make_setpoint(
    position,
    velocity=(0.0, 0.0, 0.0),
    acceleration=(0.0, 0.0, 0.0),
    jerk=(0.0, 0.0, 0.0),
    yaw: float = 0.0,
    yaw_rate: float = 0.0,
) -> np.ndarray:
    """Packs a flat setpoint ``[p(3), v(3), a(3), j(3), yaw, yaw_rate]`` (world frame, z up)."""
    setpoint = np.empty(SETPOINT_SIZE)
    setpoint[SETPOINT_POSITION] = position
    setpoint[SETPOINT_VELOCITY] = velocity
    setpoint[SETPOINT_ACCELERATION] = acceleration
    setpoint[SETPOINT_JERK] = jerk
    setpoint[SETPOINT_YAW] = yaw
    setpoint[SETPOINT_YAW_RATE] = yaw_rate
    return setpoint


def hover_setpoint(p, yaw: float = 0.0) -> np.ndarray:
    """A flat setpoint at rest at position ``p`` with heading ``yaw`` (rad)."""
    return make_setpoint(p, yaw=yaw)


@dataclass(frozen=True)
class TrackingGains:
    """Controller gains, per axis, normalized so they do not depend on mass or inertia.

    Position gains are accelerations per metre (``kp``, 1/s^2) and per m/s (``kv``, 1/s); attitude
    gains are angular accelerations per radian (``kr``, 1/s^2) and per rad/s (``kw``, 1/s), i.e.
    the moment is ``I (-kr e_R - kw e_w)``. Yaw gains are lower because the drag-torque yaw
    authority (``kM`` = 0.0245 m vs ``L`` = 0.15 m) is ~6x weaker than roll/pitch.

    Attributes:
        kp: position gains (x, y, z).
        kv: velocity gains (x, y, z).
        kr: attitude gains (roll, pitch, yaw axes of the body).
        kw: angular-rate gains (body x, y, z).
        max_force_ratio: per-propeller force limit as a multiple of the hover force.
    """

    kp: tuple[float, float, float] = (16.0, 16.0, 20.0)
    kv: tuple[float, float, float] = (7.0, 7.0, 8.0)
    kr: tuple[float, float, float] = (400.0, 400.0, 36.0)
    kw: tuple[float, float, float] = (30.0, 30.0, 10.0)
    max_force_ratio: float = 2.5


@dataclass(frozen=True, eq=False)
class VehicleParams:
    """The plant constants the controller needs.

    Attributes:
        mass: kg.
        gravity: m/s^2, acting along -z.
        inertia: (3, 3) body-frame inertia, kg m^2.
        mixer: (4, 4) map from propeller forces to ``[thrust, Mx, My, Mz]``.
        mixer_inverse: its inverse.
    """

    mass: float
    gravity: float
    inertia: np.ndarray
    mixer: np.ndarray
    mixer_inverse: np.ndarray

    @property
    def hover_forces(self) -> np.ndarray:
        """Propeller forces that balance gravity with zero moment."""
        return self.mixer_inverse @ np.array([self.mass * self.gravity, 0.0, 0.0, 0.0])


def advance_setpoint(setpoint, dt: float) -> np.ndarray:
    """The setpoint ``dt`` later along its own motion: a third-order Taylor step of the position
    (constant jerk), of the velocity and acceleration to match, and of the yaw at its rate. Used
    where a plan's sample arrives late and the plan itself is not at hand."""
    s = np.array(setpoint, dtype=float)
    p, v, a, j = (
        s[k].copy() for k in (SETPOINT_POSITION, SETPOINT_VELOCITY, SETPOINT_ACCELERATION, SETPOINT_JERK)
    )
    s[SETPOINT_POSITION] = p + v * dt + a * dt**2 / 2 + j * dt**3 / 6
    s[SETPOINT_VELOCITY] = v + a * dt + j * dt**2 / 2
    s[SETPOINT_ACCELERATION] = a + j * dt
    s[SETPOINT_YAW] = s[SETPOINT_YAW] + s[SETPOINT_YAW_RATE] * dt
    return s


def mixer_matrix(plant: QuadrotorPlant) -> np.ndarray:
    """The (4, 4) matrix mapping QuadrotorPlant propeller forces to ``[thrust, Mx, My, Mz]``.

    Thrust is along body z and moments are in the body frame, so the plant's rotors sit at body
    +x (0), +y (1), -x (2), -y (3), a "+" layout, and rotors 0 and 2 give +z drag torque.
    """
    kf = plant.force_constant()
    km = plant.moment_constant()
    arm = plant.length() * kf
    return np.array(
        [
            [kf, kf, kf, kf],
            [0.0, arm, 0.0, -arm],
            [-arm, 0.0, arm, 0.0],
            [km, -km, km, -km],
        ]
    )


def vehicle_params(plant: QuadrotorPlant) -> VehicleParams:
    """Reads the constants the controller needs from ``plant``."""
    mixer = mixer_matrix(plant)
    return VehicleParams(
        mass=float(plant.m()),
        gravity=float(plant.g()),
        inertia=np.array(plant.inertia(), dtype=float),
        mixer=mixer,
        mixer_inverse=np.linalg.inv(mixer),
    )


def rotation_from_rpy(rpy) -> np.ndarray:
    """``R_WB = Rz(yaw) Ry(pitch) Rx(roll)`` for ``rpy = [roll, pitch, yaw]``, as Drake's RollPitchYaw."""
    cr, cp, cy = np.cos(rpy)
    sr, sp, sy = np.sin(rpy)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def body_rates_from_rpy_rates(rpy, rpy_dot) -> np.ndarray:
    """Body-frame angular velocity from roll-pitch-yaw and their time derivatives."""
    roll, pitch, _ = rpy
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    droll, dpitch, dyaw = rpy_dot
    return np.array(
        [
            droll - sp * dyaw,
            cr * dpitch + sr * cp * dyaw,
            -sr * dpitch + cr * cp * dyaw,
        ]
    )


def vee(skew: np.ndarray) -> np.ndarray:
    """The vector ``w`` of a skew-symmetric matrix ``[w]x``."""
    return np.array([skew[2, 1], skew[0, 2], skew[1, 0]])


def desired_force(state, setpoint, params: VehicleParams, gains: TrackingGains) -> np.ndarray:
    """World-frame force the thrust should deliver: PD on position plus feedforward and gravity."""
    e_p = state[0:3] - setpoint[SETPOINT_POSITION]
    e_v = state[6:9] - setpoint[SETPOINT_VELOCITY]
    acceleration = (
        -np.asarray(gains.kp) * e_p
        - np.asarray(gains.kv) * e_v
        + setpoint[SETPOINT_ACCELERATION]
        + params.gravity * _E_Z
    )
    return params.mass * acceleration


def desired_attitude(force, yaw: float, fallback_z=_E_Z) -> np.ndarray:
    """``R_d`` whose z axis is along ``force`` and whose x axis projects onto heading ``yaw``.

    This is the paper's construction (y_B perpendicular to the heading x_C). ``fallback_z`` is used
    when the force vanishes, and the heading's normal y_C when the z axis lies along x_C.
    """
    norm = np.linalg.norm(force)
    z_b = force / norm if norm > _DEGENERATE_NORM else np.asarray(fallback_z, dtype=float)
    x_c = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    y_b = _cross(z_b, x_c)
    y_norm = np.linalg.norm(y_b)
    if y_norm > _DEGENERATE_NORM:
        y_b /= y_norm
        x_b = _cross(y_b, z_b)
    else:
        y_c = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        x_b = _cross(y_c, z_b)
        x_b /= np.linalg.norm(x_b)
        y_b = _cross(z_b, x_b)
    return np.column_stack([x_b, y_b, z_b])


def desired_body_rates(r_d, force, jerk, yaw: float, yaw_rate: float, mass: float) -> np.ndarray:
    """Angular velocity of ``R_d`` in its own frame, from the setpoint's jerk and yaw rate.

    Differentiates the construction of ``desired_attitude`` exactly (the force's rate is the
    feedforward ``m j``; feedback terms are not differentiated). The paper's ``r = yaw_rate z_W . z_B``
    is only a small-tilt approximation of the yaw component, so it is not used.
    """
    norm = np.linalg.norm(force)
    if norm <= _DEGENERATE_NORM:
        return np.zeros(3)
    x_b, y_b, z_b = r_d.T
    force_dot = mass * np.asarray(jerk, dtype=float)
    z_dot = (force_dot - z_b * (z_b @ force_dot)) / norm
    x_c = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    x_c_dot = yaw_rate * np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    n = _cross(z_b, x_c)
    n_norm = np.linalg.norm(n)
    if n_norm <= _DEGENERATE_NORM:
        # Yaw is undefined at 90 deg tilt along the heading; drop its rate rather than divide by ~0.
        return np.array([-(z_dot @ y_b), z_dot @ x_b, 0.0])
    n_dot = _cross(z_dot, x_c) + _cross(z_b, x_c_dot)
    y_dot = (n_dot - y_b * (y_b @ n_dot)) / n_norm
    x_dot = _cross(y_dot, z_b) + _cross(y_b, z_dot)
    # From dR/dt = R [w]x: p = y_dot . z_B, q = z_dot . x_B, r = x_dot . y_B.
    return np.array([y_dot @ z_b, z_dot @ x_b, x_dot @ y_b])


def attitude_error(r, r_d) -> np.ndarray:
    """SO(3) attitude error ``e_R = 0.5 vee(R_d^T R - R^T R_d)`` (body frame)."""
    return 0.5 * vee(r_d.T @ r - r.T @ r_d)


def tracking_wrench(state, setpoint, params: VehicleParams, gains: TrackingGains) -> np.ndarray:
    """``[thrust, Mx, My, Mz]`` (body frame) for one controller step; see the module docstring."""
    state = np.asarray(state, dtype=float)
    setpoint = np.asarray(setpoint, dtype=float)
    r = rotation_from_rpy(state[3:6])
    w = body_rates_from_rpy_rates(state[3:6], state[9:12])
    force = desired_force(state, setpoint, params, gains)
    yaw = setpoint[SETPOINT_YAW]
    r_d = desired_attitude(force, yaw, fallback_z=r[:, 2])
    w_d = desired_body_rates(
        r_d, force, setpoint[SETPOINT_JERK], yaw, setpoint[SETPOINT_YAW_RATE], params.mass
    )
    e_r = attitude_error(r, r_d)
    # w_d is expressed in the desired frame; compare it with w in the actual body frame.
    e_w = w - r.T @ r_d @ w_d
    inertia = params.inertia
    # Cancelling w x I w makes the closed-loop attitude dynamics the linear PD the gains describe.
    moments = inertia @ (-np.asarray(gains.kr) * e_r - np.asarray(gains.kw) * e_w) + _cross(w, inertia @ w)
    # Projecting onto the current body z gives no thrust along a badly wrong attitude.
    thrust = force @ r[:, 2]
    return np.concatenate([[thrust], moments])


def propeller_forces(wrench, params: VehicleParams, max_force: float) -> np.ndarray:
    """Propeller forces for ``[thrust, Mx, My, Mz]``, clipped to ``[0, max_force]``."""
    return np.clip(params.mixer_inverse @ wrench, 0.0, max_force)


def tracking_forces(state, setpoint, params: VehicleParams, gains: TrackingGains) -> np.ndarray:
    """One controller step: propeller forces (4) from the plant state (12) and flat setpoint (14)."""
    max_force = gains.max_force_ratio * float(np.max(params.hover_forces))
    return propeller_forces(tracking_wrench(state, setpoint, params, gains), params, max_force)


class TrackingController(LeafSystem):
    """Sampled-data geometric tracking controller for ``QuadrotorPlant``.

    Every ``period`` seconds the inputs are sampled and the propeller forces recomputed into
    discrete state; the output holds them in between (zero-order hold, as an autopilot's control
    loop does, which also keeps the plant-controller loop free of direct feedthrough). The held
    forces start at hover. A sample with a non-finite state or setpoint (or one that yields
    non-finite forces) is rejected: the last command is held and ``rejected_sample_count``
    incremented, so NaN never reaches the plant.

    .. pydrake_system::

        name: TrackingController
        input_ports:
        - state
        - setpoint
        output_ports:
        - propeller_forces
        - rejected_sample_count
    """

    def __init__(self, plant: QuadrotorPlant, period: float = 1 / 250, gains: TrackingGains | None = None):
        """
        Args:
            plant: the plant to control; only its constants are read.
            period: control period, s.
            gains: controller gains; ``TrackingGains()`` when None.
        Raises:
            ValueError: if ``period`` is not positive.
        """
        super().__init__()
        if not period > 0.0:
            raise ValueError(f"period must be positive, got {period}")
        self._params = vehicle_params(plant)
        self._gains = gains if gains is not None else TrackingGains()
        self._period = float(period)

        self._state_port = self.DeclareVectorInputPort("state", STATE_SIZE)
        self._setpoint_port = self.DeclareVectorInputPort("setpoint", SETPOINT_SIZE)
        self._forces_index = self.DeclareDiscreteState(self._params.hover_forces)
        self._rejected_index = self.DeclareDiscreteState(1)
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._update)
        self._forces_port = self.DeclareStateOutputPort("propeller_forces", self._forces_index)
        self._rejected_port = self.DeclareStateOutputPort("rejected_sample_count", self._rejected_index)

    @property
    def gains(self) -> TrackingGains:
        return self._gains

    @property
    def params(self) -> VehicleParams:
        return self._params

    @property
    def period(self) -> float:
        return self._period

    def get_state_input_port(self):
        return self._state_port

    def get_setpoint_input_port(self):
        return self._setpoint_port

    def get_propeller_forces_output_port(self):
        return self._forces_port

    def get_rejected_sample_count_output_port(self):
        return self._rejected_port

    def _update(self, context, discrete_state):
        state = self._state_port.Eval(context)
        setpoint = self._setpoint_port.Eval(context)
        if np.all(np.isfinite(state)) and np.all(np.isfinite(setpoint)):
            forces = tracking_forces(state, setpoint, self._params, self._gains)
            if np.all(np.isfinite(forces)):
                discrete_state.get_mutable_vector(self._forces_index).SetFromVector(forces)
                return
        # discrete_state starts as a copy of the current state, so the forces are already held.
        count = discrete_state.get_mutable_vector(self._rejected_index)
        count.SetAtIndex(0, count.GetAtIndex(0) + 1.0)


def setpoint_from_trajectory(trajectory, t: float) -> np.ndarray:
    """Flat setpoint from a trajectory with rows ``[x, y, z, yaw]`` at time ``t``.

    Outside the trajectory's time range the nearest end point is held with zero derivatives.

    Raises:
        ValueError: if the trajectory does not have 4 rows (e.g. an empty PiecewisePolynomial).
    """
    try:
        shape = (trajectory.rows(), trajectory.cols())
    except RuntimeError as error:
        # An empty PiecewisePolynomial (the port's model value) has no defined shape.
        raise ValueError(f"trajectory has no shape: {error}") from error
    if shape != (TRAJECTORY_ROWS, 1):
        raise ValueError(f"trajectory must be {TRAJECTORY_ROWS}x1 (x, y, z, yaw), got {shape[0]}x{shape[1]}")
    start, end = trajectory.start_time(), trajectory.end_time()
    flat = np.zeros((4, TRAJECTORY_ROWS))
    if start <= t <= end:
        flat[0] = trajectory.value(t).ravel()
        for order in (1, 2, 3):
            flat[order] = trajectory.EvalDerivative(t, order).ravel()
    else:
        flat[0] = trajectory.value(min(max(t, start), end)).ravel()
    return make_setpoint(
        position=flat[0, :3],
        velocity=flat[1, :3],
        acceleration=flat[2, :3],
        jerk=flat[3, :3],
        yaw=flat[0, 3],
        yaw_rate=flat[1, 3],
    )


class TrajectorySetpoint(LeafSystem):
    """Evaluates a ``[x, y, z, yaw]`` trajectory and its derivatives into a flat setpoint.

    The ``trajectory`` input is abstract. pydrake has no ``Value[PiecewisePolynomial]`` (nor
    ``Value[Trajectory]``) binding, so the model value ``AbstractValue.Make(PiecewisePolynomial())``
    is a ``Value[object]`` holding the Python object: feed it from Python (e.g.
    ``ConstantValueSource(AbstractValue.Make(traj))`` or ``FixValue(context, traj)``); any 4x1
    pydrake ``Trajectory`` works, but a C++ system cannot drive this port.

    .. pydrake_system::

        name: TrajectorySetpoint
        input_ports:
        - trajectory
        output_ports:
        - setpoint
    """

    def __init__(self):
        super().__init__()
        self._trajectory_port = self.DeclareAbstractInputPort(
            "trajectory", AbstractValue.Make(PiecewisePolynomial())
        )
        self._setpoint_port = self.DeclareVectorOutputPort(
            "setpoint",
            SETPOINT_SIZE,
            self._calc_setpoint,
            prerequisites_of_calc={self.time_ticket(), self._trajectory_port.ticket()},
        )

    def get_trajectory_input_port(self):
        return self._trajectory_port

    def get_setpoint_output_port(self):
        return self._setpoint_port

    def _calc_setpoint(self, context, output):
        trajectory = self._trajectory_port.Eval(context)
        output.SetFromVector(setpoint_from_trajectory(trajectory, context.get_time()))
