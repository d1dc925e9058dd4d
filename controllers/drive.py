"""Low-level differential-drive waypoint tracking, vectorized over robots.

A unicycle point-tracking law (heading proportional control with speed scaled by the
cosine of the heading error, as in Siegwart & Nourbakhsh, *Introduction to Autonomous
Mobile Robots*, §3.6) with the limits a wheeled robot in the MuJoCo world needs:

- speed and yaw-rate limits;
- a longitudinal acceleration limit relative to the *measured* speed (no wheel slip);
- a lateral-acceleration cap |v ω| <= a_lat, applied to the measured speed as well as the
  command, because the ball caster tips in tight fast turns (docs/DESIGN.md,
  "Drive limits").

Unicycle to wheels: ω_L = (v - ω W / 2) / r, ω_R = (v + ω W / 2) / r (W track, r radius).

Pure functions on arrays: every input is `(R, ...)` for R robots, nothing is stored.
"""

from __future__ import annotations

import functools
import math
from dataclasses import astuple, dataclass

import numpy as np

from sim import jit


@dataclass(frozen=True)
class DriveConfig:
    """Limits and gains of the drive controller (defaults match assets/robots/diffbot)."""

    wheel_radius: float = 0.15  # m
    track_width: float = 0.70  # m, wheel centre to wheel centre
    max_speed: float = 6.0  # m/s
    max_yaw_rate: float = 1.5  # rad/s
    max_lat_accel: float = 2.0  # m/s^2, cap on |v ω|
    max_accel: float = 2.0  # m/s^2, change of the forward speed command per second
    k_heading: float = 2.5  # 1/s, yaw rate per radian of heading error
    k_dist: float = 0.6  # 1/s, approach speed per metre of distance to the goal
    k_along: float = 0.8  # 1/s, catch-up speed per metre of gap behind a moving carrot
    arrive_tol: float = 0.5  # m; inside it the robot stops (no hunting around a parked goal)
    turn_in_place: float = 1.2  # rad; beyond this heading error drive speed is zero

    def wheel_speed_limit(self) -> float:
        """Largest wheel angular velocity the limits can ask for (rad/s)."""
        return (self.max_speed + self.max_yaw_rate * self.track_width / 2) / self.wheel_radius


@dataclass(frozen=True)
class DriveCommand:
    """Output of one control tick for R robots."""

    v: np.ndarray  # (R,) m/s forward speed command
    omega: np.ndarray  # (R,) rad/s yaw-rate command
    wheel: np.ndarray  # (R, 2) rad/s wheel angular velocity (left, right)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-π, π)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def unicycle_to_wheels(v: np.ndarray, omega: np.ndarray, cfg: DriveConfig) -> np.ndarray:
    """Wheel angular velocities `(R, 2)` (left, right) for body speed `v` and yaw rate `omega`."""
    half = 0.5 * cfg.track_width * np.asarray(omega)
    return np.stack([(v - half) / cfg.wheel_radius, (v + half) / cfg.wheel_radius], axis=1)


def limit_lateral(v: np.ndarray, omega: np.ndarray, v_meas: np.ndarray, cfg: DriveConfig
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Enforce |v ω| <= a_lat for both the commanded and the measured speed.

    The turn rate is capped by a_lat / |v_meas| (the robot cannot shed speed instantly), then
    the speed command by a_lat / |ω|: in a tight turn the robot slows down rather than
    cutting the corner.
    """
    a = cfg.max_lat_accel
    w_cap = a / np.maximum(np.abs(v_meas), 1e-6)
    omega = np.minimum(np.maximum(omega, -w_cap), w_cap)
    v_cap = a / np.maximum(np.abs(omega), 1e-6)
    return np.minimum(np.maximum(v, -v_cap), v_cap), omega


def track(xy: np.ndarray, yaw: np.ndarray, v_meas: np.ndarray, goal_xy: np.ndarray,
          cfg: DriveConfig, dt: float, speed_ref: np.ndarray | None = None,
          standoff: np.ndarray | None = None) -> DriveCommand:
    """One control tick: drive each robot toward its goal point.

    xy (R, 2) m, yaw (R,) rad, v_meas (R,) m/s measured forward speed, goal_xy (R, 2) m,
    dt the control period (s). Two uses of the same law:
    - a fixed goal (relays): speed_ref = 0, standoff = 0, speed = k_dist · distance, and
      the robot stops within `arrive_tol`;
    - a moving carrot (task robots on a route): the goal runs `standoff` metres ahead of the
      robot's timed reference point at `speed_ref`; speed = speed_ref + k_along · (distance -
      standoff), so the robot settles on its reference point (also at speed_ref 0).
    Written with few, whole-array NumPy calls: it runs for every robot 20 times per simulated second
    (compiled where numba runs: `_track_loops`, the same arithmetic per robot).
    """
    if jit.ENABLED:
        f = np.ascontiguousarray
        ref = np.zeros(0) if speed_ref is None else f(speed_ref, float)
        off = np.zeros(len(ref)) if standoff is None else f(standoff, float)
        return DriveCommand(*_track_loops(f(xy, float), f(yaw, float), f(v_meas, float), f(goal_xy, float), ref, off,
                                          _constants(cfg), float(dt)))
    delta = goal_xy - xy  # (R, 2)
    dist = np.sqrt(np.einsum("rd,rd->r", delta, delta))  # (R,)
    heading_err = np.arctan2(delta[:, 1], delta[:, 0]) - yaw
    heading_err = (heading_err + np.pi) % (2.0 * np.pi) - np.pi  # (R,) wrapped

    if speed_ref is None:
        v_des = cfg.k_dist * dist
        arrived = dist < cfg.arrive_tol
    else:
        # a carrot (standoff > 0) is followed even at speed_ref 0: a task robot yielding to its
        # relays settles on its reference point instead of driving on to the carrot
        standoff = np.zeros_like(speed_ref) if standoff is None else standoff
        moving = (speed_ref > 0) | (standoff > 0)
        v_des = np.where(moving, speed_ref + cfg.k_along * (dist - standoff), cfg.k_dist * dist)
        arrived = ~moving & (dist < cfg.arrive_tol)
    # slow down for heading error: full speed straight ahead, zero beyond turn_in_place
    align = np.cos(np.minimum(np.abs(heading_err) * (0.5 * np.pi / cfg.turn_in_place), 0.5 * np.pi))
    v_des = np.minimum(np.maximum(v_des, 0.0), cfg.max_speed) * align
    v_des[arrived] = 0.0
    omega = np.minimum(np.maximum(cfg.k_heading * heading_err, -cfg.max_yaw_rate), cfg.max_yaw_rate)
    omega[arrived] = 0.0

    return _limited(v_des, omega, v_meas, cfg, dt)


def _limited(v_des: np.ndarray, omega: np.ndarray, v_meas: np.ndarray, cfg: DriveConfig, dt: float) -> DriveCommand:
    """The command for desired speed and yaw rate `(R,)` under the acceleration and lateral limits."""
    step = cfg.max_accel * dt  # speed change allowed this tick, relative to what was measured
    v_cmd = np.minimum(np.maximum(v_des, v_meas - step), v_meas + step)
    v_cmd, omega = limit_lateral(v_cmd, omega, v_meas, cfg)
    return DriveCommand(v=v_cmd, omega=omega, wheel=unicycle_to_wheels(v_cmd, omega, cfg))


def brake(v_meas: np.ndarray, cfg: DriveConfig, dt: float) -> DriveCommand:
    """Come to a stop at the acceleration limit, heading held (parked or failed robots).

    A zero wheel command at speed is a wheel lock-up: the robot skids and pitches; ramping
    the speed down at `max_accel` stops it in v / a_max seconds instead.
    """
    v = _braked_speed(np.asarray(v_meas, dtype=float), cfg, dt)
    wheel = np.empty((len(v), 2))
    wheel[:, 0] = wheel[:, 1] = v / cfg.wheel_radius  # unicycle_to_wheels at ω = 0
    return DriveCommand(v=v, omega=np.zeros(len(v)), wheel=wheel)


def _braked_speed(v_meas: np.ndarray, cfg: DriveConfig, dt: float) -> np.ndarray:
    """Forward speeds `(R,)` one braking step from `v_meas` `(R,)` (`brake`'s, without the wheels)."""
    step = cfg.max_accel * dt
    return np.where(np.abs(v_meas) <= step, 0.0, v_meas - np.sign(v_meas) * step)


def cap_speed(cmd: DriveCommand, v_meas: np.ndarray, limit: np.ndarray, cfg: DriveConfig, dt: float
              ) -> DriveCommand:
    """`cmd` with every forward speed at most `limit` `(R,)` m/s (inf: no limit), braking no
    harder than the acceleration limit allows from the measured speeds `v_meas` `(R,)`.

    Why: `track` closes a robot's gap to its carrot at any reference speed, so a cap on the
    reference alone (a task robot giving way at a crossing, cap 0) let it creep on into the robot
    it stopped for.
    """
    if not np.isfinite(limit).any():  # no cap binds: the common case, at every control step
        return cmd
    speed = np.minimum(cmd.v, np.maximum(limit, _braked_speed(np.asarray(v_meas, dtype=float), cfg, dt)))  # (R,)
    if np.array_equal(speed, cmd.v):
        return cmd
    return DriveCommand(v=speed, omega=cmd.omega, wheel=unicycle_to_wheels(speed, cmd.omega, cfg))


def track_velocity(yaw: np.ndarray, v_meas: np.ndarray, vel_xy: np.ndarray, cfg: DriveConfig, dt: float,
                   max_reverse: float = 2.0) -> DriveCommand:
    """One control tick that makes each robot move with a planar velocity `vel_xy` `(R, 2)` m/s.

    The unicycle realizes the velocity's projection on its heading, v = u·(cos ψ, sin ψ), and
    turns toward u's direction; a small demand pointing behind the robot (|u| <= max_reverse)
    is driven in reverse instead of turning around, so a correction of the motion layer
    (`controllers.motion`) takes effect at once. Same acceleration and lateral limits as `track`.
    """
    if jit.ENABLED:
        f = np.ascontiguousarray
        return DriveCommand(*_track_velocity_loops(f(yaw, float), f(v_meas, float), f(vel_xy, float).reshape(-1, 2),
                                                   _constants(cfg), float(dt), float(max_reverse)))
    speed = np.hypot(vel_xy[:, 0], vel_xy[:, 1])  # (R,)
    err = wrap_angle(np.arctan2(vel_xy[:, 1], vel_xy[:, 0]) - yaw)  # (R,)
    reverse = (np.abs(err) > 0.5 * np.pi) & (speed <= max_reverse)
    err = np.where(reverse, wrap_angle(err + np.pi), err)
    proj = speed * np.cos(err)  # (R,) >= 0 when |err| <= π/2
    v_des = np.where(reverse, -proj, np.maximum(proj, 0.0))
    v_des = np.clip(v_des, -max_reverse, cfg.max_speed)
    still = speed < 1e-6
    v_des[still] = 0.0
    omega = np.clip(cfg.k_heading * err, -cfg.max_yaw_rate, cfg.max_yaw_rate)
    omega[still] = 0.0
    return _limited(v_des, omega, v_meas, cfg, dt)


# The compiled twins: one loop over robots, the NumPy functions' arithmetic element by element.
# `k` is `_constants(DriveConfig)`: (wheel_radius, track_width, max_speed, max_yaw_rate, max_lat_accel,
# max_accel, k_heading, k_dist, k_along, arrive_tol, turn_in_place).

@functools.lru_cache(maxsize=16)
def _constants(cfg: DriveConfig) -> tuple[float, ...]:
    return tuple(float(x) for x in astuple(cfg))


@jit.compiled
def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@jit.compiled
def _limited_into(i: int, v_des: float, omega: float, v_meas: float, k: tuple, dt: float, v: np.ndarray,
                  w: np.ndarray, wheel: np.ndarray) -> None:
    """`_limited` for robot i, written into v, w `(R,)` and wheel `(R, 2)`."""
    radius, track_width, _, _, a_lat, max_accel = k[0], k[1], k[2], k[3], k[4], k[5]
    step = max_accel * dt
    v_cmd = min(max(v_des, v_meas - step), v_meas + step)
    w_cap = a_lat / max(abs(v_meas), 1e-6)
    omega = min(max(omega, -w_cap), w_cap)
    v_cap = a_lat / max(abs(omega), 1e-6)
    v_cmd = min(max(v_cmd, -v_cap), v_cap)
    half = 0.5 * track_width * omega
    v[i], w[i] = v_cmd, omega
    wheel[i, 0], wheel[i, 1] = (v_cmd - half) / radius, (v_cmd + half) / radius


@jit.compiled
def _track_loops(xy: np.ndarray, yaw: np.ndarray, v_meas: np.ndarray, goal: np.ndarray, speed_ref: np.ndarray,
                 standoff: np.ndarray, k: tuple, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`track` (speed_ref empty: fixed goals)."""
    max_speed, max_yaw, k_heading, k_dist, k_along, arrive_tol, turn = k[2], k[3], k[6], k[7], k[8], k[9], k[10]
    r = xy.shape[0]
    v, w, wheel = np.empty(r), np.empty(r), np.empty((r, 2))
    for i in range(r):
        dx, dy = goal[i, 0] - xy[i, 0], goal[i, 1] - xy[i, 1]
        dist = math.sqrt(dx * dx + dy * dy)
        err = _wrap(math.atan2(dy, dx) - yaw[i])
        if speed_ref.shape[0] == 0:
            v_des, arrived = k_dist * dist, dist < arrive_tol
        else:
            moving = speed_ref[i] > 0 or standoff[i] > 0
            v_des = speed_ref[i] + k_along * (dist - standoff[i]) if moving else k_dist * dist
            arrived = not moving and dist < arrive_tol
        align = math.cos(min(abs(err) * (0.5 * math.pi / turn), 0.5 * math.pi))
        v_des = 0.0 if arrived else min(max(v_des, 0.0), max_speed) * align
        omega = 0.0 if arrived else min(max(k_heading * err, -max_yaw), max_yaw)
        _limited_into(i, v_des, omega, v_meas[i], k, dt, v, w, wheel)
    return v, w, wheel


@jit.compiled
def _track_velocity_loops(yaw: np.ndarray, v_meas: np.ndarray, vel: np.ndarray, k: tuple, dt: float,
                          max_reverse: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`track_velocity`."""
    max_speed, max_yaw, k_heading = k[2], k[3], k[6]
    r = yaw.shape[0]
    v, w, wheel = np.empty(r), np.empty(r), np.empty((r, 2))
    for i in range(r):
        speed = math.hypot(vel[i, 0], vel[i, 1])
        err = _wrap(math.atan2(vel[i, 1], vel[i, 0]) - yaw[i])
        reverse = abs(err) > 0.5 * math.pi and speed <= max_reverse
        if reverse:
            err = _wrap(err + math.pi)
        proj = speed * math.cos(err)
        v_des = -proj if reverse else max(proj, 0.0)
        v_des = min(max(v_des, -max_reverse), max_speed)
        still = speed < 1e-6
        omega = 0.0 if still else min(max(k_heading * err, -max_yaw), max_yaw)
        _limited_into(i, 0.0 if still else v_des, omega, v_meas[i], k, dt, v, w, wheel)
    return v, w, wheel


def precompile() -> bool:
    """Compile the drive laws now (or load them from numba's cache): True, or False where NumPy runs them."""
    if jit.ENABLED:
        one = np.zeros(1)
        track(np.zeros((1, 2)), one, one, np.ones((1, 2)), DriveConfig(), 0.1)
        track(np.zeros((1, 2)), one, one, np.ones((1, 2)), DriveConfig(), 0.1, speed_ref=one, standoff=one)
        track_velocity(one, one, np.ones((1, 2)), DriveConfig(), 0.1)
    return jit.ENABLED
