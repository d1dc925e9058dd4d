"""Assemble the MuJoCo patrol world: the city scene plus N task and M relay robots.

The robots are copies of one MJCF (`assets/robots/diffbot/diffbot.xml`) attached to the
city (`assets/city/city.xml`) with `mujoco.MjSpec.attach`, each under its own name prefix
(`task3/`, `relay0/`). Task robots are repainted red and lose the relay's radio mast, so
the two teams look different in any viewer.

This module is part of the *world*: it imports nothing from `controllers/`. It exposes
measured state (positions, yaw, speeds) and takes wheel velocity commands; deciding where
robots go is the controllers' job.

Robot order everywhere: `[task_0 .. task_{N-1}, relay_0 .. relay_{M-1}]`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

import assets
from sim import jit
from sim.frames import Buildings

ASSETS = assets.path()
CITY_XML = ASSETS / "city" / "city.xml"
ROBOT_XML = ASSETS / "robots" / "diffbot" / "diffbot.xml"

TASK_PREFIX = "task"
RELAY_PREFIX = "relay"
BUILDING_PREFIX = "building_"
RELAY_ONLY_GEOMS = ("mast", "antenna")
"""Visual geoms of diffbot.xml that only relays keep."""

DRIVABLE_BOX = (-205.0, 205.0, -205.0, 205.0)
"""(xmin, xmax, ymin, ymax) m: lawns, avenues and ring road, free of buildings (city.xml
puts facades at |x| or |y| >= 209). A convex box, so straight drives inside it are clear."""

PARK_XY = (14.0, 14.0)
"""m: the corner of the lawn north-east of the district's centre, where spare relays wait (a
grid growing north-east from here, `sim.patrol.park_positions`) and robots are attached
before they are placed. Off every street (the central avenues end 8 m from their
centrelines): task robots on seeded loops drive the avenues through the centre, and relays
parked on the crossing itself were hit and pushed around (a 3-robot patrol, seed 13:
contact at 1,002 of 1,801 pose samples). As near the centre as that allows, so a spare
reaches any post in the district soon: parking them mid-lawn (48.75, 48.75) instead left 13
of 17 benchmark patrols connected at every tick instead of 14 (both measured while released
relays still parked where they stood)."""


@dataclass(frozen=True)
class SceneConfig:
    """Which files make the world and at which physics timestep it runs."""

    city_xml: Path = CITY_XML
    robot_xml: Path = ROBOT_XML
    sim_dt: float = 0.01  # s; physics timestep (0.01 is stable for diffbot)
    park_xy: tuple[float, float] = PARK_XY  # m; where robots are attached before placement


def _load_spec(path: Path, what: str) -> mujoco.MjSpec:
    """Parse an MJCF file, with a one-line error when it is missing or broken."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"{what} model file not found: {path}")
    try:
        return mujoco.MjSpec.from_file(str(path))
    except ValueError as exc:  # MuJoCo parse errors
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "parse error"
        raise ValueError(f"cannot load {what} model {path}: {first}") from None


def _task_variant(robot: mujoco.MjSpec) -> mujoco.MjSpec:
    """A copy of the robot painted as a task robot (red, no radio mast)."""
    task = robot.copy()
    for name in RELAY_ONLY_GEOMS:
        geom = task.geom(name)
        if geom is not None:
            task.delete(geom)
    chassis = task.geom("chassis")
    if chassis is not None:
        chassis.material = "task_paint"
    return task


def build_spec(n_task: int, n_relay: int, cfg: SceneConfig = SceneConfig()) -> mujoco.MjSpec:
    """City spec with `n_task` task and `n_relay` relay robots in a waiting row at `park_xy`."""
    city = _load_spec(cfg.city_xml, "city")
    robot = _load_spec(cfg.robot_xml, "robot")
    task = _task_variant(robot)
    x0, y0 = cfg.park_xy
    for i in range(n_task):
        frame = city.worldbody.add_frame(pos=[x0 + 3.0 * i, y0, 0.0])
        city.attach(task.copy(), prefix=f"{TASK_PREFIX}{i}/", frame=frame)
    for j in range(n_relay):
        frame = city.worldbody.add_frame(pos=[x0 + 3.0 * j, y0 + 4.0, 0.0])
        city.attach(robot.copy(), prefix=f"{RELAY_PREFIX}{j}/", frame=frame)
    city.option.timestep = cfg.sim_dt
    return city


def _yaw_from_quat(q: np.ndarray) -> np.ndarray:
    """Heading (rad) of unit quaternions `q` (R, 4) in MuJoCo's (w, x, y, z) order."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def count_contacts(geom: np.ndarray, geom_robot: np.ndarray, building: np.ndarray) -> tuple[int, int]:
    """(robot-robot, robot-building) contacts among geom pairs `(C, 2)`, given each geom's robot
    (its root body, -1 for none) `(G,)` and which geoms are buildings `(G,)`."""
    if jit.ENABLED:
        return _count_contacts(np.ascontiguousarray(geom), geom_robot, building)
    root = geom_robot[geom]  # (C, 2)
    is_robot = root >= 0
    robot_robot = int(np.sum(is_robot.all(axis=1) & (root[:, 0] != root[:, 1])))
    robot_building = int(np.sum(is_robot.any(axis=1) & building[geom].any(axis=1)))
    return robot_robot, robot_building


@jit.compiled
def _count_contacts(geom: np.ndarray, geom_robot: np.ndarray, building: np.ndarray) -> tuple[int, int]:
    """`count_contacts`, contact by contact."""
    rr, rb = 0, 0
    for c in range(geom.shape[0]):
        a, b = geom_robot[geom[c, 0]], geom_robot[geom[c, 1]]
        rr += a >= 0 and b >= 0 and a != b
        rb += (a >= 0 or b >= 0) and (building[geom[c, 0]] or building[geom[c, 1]])
    return rr, rb


def precompile() -> bool:
    """Compile the contact count now (or load it from numba's cache): True, or False where NumPy runs it."""
    if jit.ENABLED:
        _count_contacts(np.zeros((1, 2), dtype=np.int32), np.full(1, -1, dtype=np.int64), np.zeros(1, dtype=bool))
    return jit.ENABLED


class World:
    """The compiled city with its robots: measured state in, wheel commands out.

    Index arrays are resolved once so every accessor is one vectorized gather over all
    robots, not a Python loop (the patrol reads them 20 times per simulated second).
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, n_task: int, n_relay: int) -> None:
        self.model = model
        self.data = data
        self.n_task = n_task
        self.n_relay = n_relay
        names = [f"{TASK_PREFIX}{i}/" for i in range(n_task)] + [f"{RELAY_PREFIX}{j}/" for j in range(n_relay)]
        self.names = names
        root = [model.joint(n + "root") for n in names]
        self._qadr = np.array([j.qposadr[0] for j in root], dtype=int)  # (R,)
        self._vadr = np.array([j.dofadr[0] for j in root], dtype=int)  # (R,)
        self._act = np.array([[model.actuator(n + "left_wheel").id, model.actuator(n + "right_wheel").id]
                              for n in names], dtype=int).reshape(-1, 2)  # (R, 2)
        self._base = np.array([model.body(n + "base").id for n in names], dtype=int)  # (R,)
        is_robot_body = np.zeros(model.nbody, dtype=bool)  # (B,) a robot's root body
        is_robot_body[self._base] = True
        self._z0 = float(model.body(names[0] + "base").pos[2]) if names else 0.15
        self._building_mask = np.array([model.geom(g).name.startswith(BUILDING_PREFIX)
                                        for g in range(model.ngeom)], dtype=bool)  # (G,)
        self._xy_idx = np.stack([self._qadr, self._qadr + 1], axis=1)  # (R, 2) qpos of x, y
        self._quat_idx = self._qadr[:, None] + np.arange(3, 7)  # (R, 4) qpos of the quaternion
        self._vadr1 = self._vadr + 1
        # (G,) the robot-root body of each geom, -1 for a geom of no robot (ground, buildings)
        root = model.body_rootid[model.geom_bodyid]
        self._geom_robot = np.where(is_robot_body[root], root, -1).astype(np.int64)
        wheel = model.geom(names[0] + "left_wheel") if names else None
        self.wheel_radius = float(wheel.size[0]) if wheel is not None else 0.15
        self.track_width = (2.0 * abs(float(model.body(names[0] + "left_wheel").pos[1]))
                            if names else 0.7)

    # ---- measured state -------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Simulated time (s)."""
        return float(self.data.time)

    @property
    def n_robots(self) -> int:
        """N + M."""
        return self.n_task + self.n_relay

    def xy(self) -> np.ndarray:
        """Planar positions of every robot, `(N + M, 2)` m (a copy)."""
        q = self.data.qpos
        return np.stack([q[self._qadr], q[self._qadr + 1]], axis=1)

    def task_xy(self) -> np.ndarray:
        """Task robot positions `(N, 2)` m."""
        return self.xy()[: self.n_task]

    def relay_xy(self) -> np.ndarray:
        """Relay robot positions `(M, 2)` m."""
        return self.xy()[self.n_task:]

    def yaw(self) -> np.ndarray:
        """Heading of every robot `(N + M,)` rad, from the free joint's quaternion."""
        q = self.data.qpos[self._qadr[:, None] + np.arange(3, 7)]  # (R, 4)
        return _yaw_from_quat(q)

    def task_yaw(self) -> np.ndarray:
        """`(N,)` rad."""
        return self.yaw()[: self.n_task]

    def relay_yaw(self) -> np.ndarray:
        """`(M,)` rad."""
        return self.yaw()[self.n_task:]

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions `(R, 2)`, headings `(R,)` and forward speeds `(R,)` in one gather (control hot path)."""
        q, v = self.data.qpos, self.data.qvel
        xy = q[self._xy_idx]
        yaw = _yaw_from_quat(q[self._quat_idx])
        fwd = v[self._vadr] * np.cos(yaw) + v[self._vadr1] * np.sin(yaw)
        return xy, yaw, fwd

    def forward_speed(self) -> np.ndarray:
        """Speed along each robot's heading `(N + M,)` m/s (free-joint linear velocity is in the world frame)."""
        v = self.data.qvel
        yaw = self.yaw()
        return v[self._vadr] * np.cos(yaw) + v[self._vadr + 1] * np.sin(yaw)

    def yaw_rate(self) -> np.ndarray:
        """Angular velocity about the body z axis `(N + M,)` rad/s (free-joint angular velocity is local)."""
        return self.data.qvel[self._vadr + 5].copy()

    def uprightness(self) -> np.ndarray:
        """z component of each robot's body z axis `(N + M,)`: 1 upright, < 0 flipped."""
        return self.data.xmat[self._base, 8].copy()

    def collisions(self) -> tuple[int, int]:
        """Contacts now between two robots, and between a robot and a building (`count_contacts`).

        Neither should happen in a patrol (no collision avoidance is modelled; routes and
        straight relay paths are meant to keep robots apart): the patrol counts them.
        """
        if self.data.ncon == 0:
            return 0, 0
        rr, rb = count_contacts(self.data.contact.geom, self._geom_robot, self._building_mask)
        return int(rr), int(rb)

    def warnings(self) -> np.ndarray:
        """MuJoCo warning counters `(mjNWARNING,)`; all zero on a healthy run."""
        return np.array(self.data.warning.number, dtype=int)

    def buildings(self) -> Buildings:
        """Box buildings of the city, read back from the compiled model."""
        ids = [g for g in range(self.model.ngeom) if self.model.geom(g).name.startswith(BUILDING_PREFIX)]
        ids = np.array(ids, dtype=int)
        pos = self.data.geom_xpos[ids] if len(ids) else np.zeros((0, 3))
        size = self.model.geom_size[ids] if len(ids) else np.zeros((0, 3))
        return Buildings(center_xy=pos[:, :2].copy(), half_size_xy=size[:, :2].copy(),
                         height=(pos[:, 2] + size[:, 2]).copy())

    # ---- commands ---------------------------------------------------------------------------
    def set_wheel_speeds(self, wheel: np.ndarray) -> None:
        """Command wheel angular velocities `(N + M, 2)` rad/s, columns (left, right)."""
        wheel = np.asarray(wheel, dtype=float).reshape(self.n_robots, 2)
        self.data.ctrl[self._act] = wheel

    def set_poses(self, xy: np.ndarray, yaw: np.ndarray, robots: np.ndarray | None = None) -> None:
        """Teleport robots to `xy` `(K, 2)` with heading `yaw` `(K,)`, at rest, wheels on the ground.

        `robots` are indices into the robot order (default: all). Used at t = 0 only; a
        teleport mid-run would be a physics violation the recordings could not explain.
        """
        idx = np.arange(self.n_robots) if robots is None else np.asarray(robots, dtype=int)
        xy = np.asarray(xy, dtype=float).reshape(len(idx), 2)
        yaw = np.asarray(yaw, dtype=float).reshape(len(idx))
        q = self.data.qpos
        a = self._qadr[idx]
        q[a], q[a + 1], q[a + 2] = xy[:, 0], xy[:, 1], self._z0
        q[a + 3], q[a + 4], q[a + 5], q[a + 6] = np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)
        vadr = self._vadr[idx][:, None] + np.arange(6)
        self.data.qvel[vadr] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def step(self, n: int = 1) -> None:
        """Advance the physics by `n` timesteps (one C call)."""
        mujoco.mj_step(self.model, self.data, n)


def build_world(n_task: int, n_relay: int, cfg: SceneConfig = SceneConfig()) -> World:
    """Compile the city with `n_task` task and `n_relay` relay robots and return the World."""
    if n_task < 0 or n_relay < 0:
        raise ValueError(f"robot counts must be >= 0, got {n_task} task and {n_relay} relay")
    spec = build_spec(n_task, n_relay, cfg)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return World(model, data, n_task, n_relay)
