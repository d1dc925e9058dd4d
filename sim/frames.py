"""Plain data records that flow from the patrol loop to the recorders.

The patrol loop fills these; recorders (`sim/recorders/`) only read them and never steer.
All positions are metres in the world frame (x east, y north), yaw in radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Buildings:
    """Static box buildings of the scene."""

    center_xy: np.ndarray  # (B, 2) m
    half_size_xy: np.ndarray  # (B, 2) m
    height: np.ndarray  # (B,) m


@dataclass(frozen=True)
class PoseFrame:
    """Where every robot is at simulated time `t` (logged at the recording rate)."""

    t: float  # s of simulated time
    task_xy: np.ndarray  # (N, 2)
    task_yaw: np.ndarray  # (N,)
    relay_xy: np.ndarray  # (M, 2)
    relay_yaw: np.ndarray  # (M,)
    relay_active: np.ndarray  # (M,) bool: working relays (False once a relay failed)
    lambda2: float = float("nan")  # λ2 of task + active relays at t (nan: not measured)
    feasible: bool = True  # the working relays can connect the task team at all (task MST count)
    power_dbm: float = float("nan")

    def packed(self) -> tuple[float, int, int, bytes, float, bool, float]:
        """The frame as plain values and one float64 buffer, for `unpacked` in another process.
        Why: a pickled frame costs the sender ~20 µs (one pickle per array), the packed one ~4."""
        buf = np.concatenate([np.ravel(self.task_xy), np.ravel(self.task_yaw), np.ravel(self.relay_xy),
                              np.ravel(self.relay_yaw), np.ravel(self.relay_active)]).astype(float, copy=False)
        return (float(self.t), len(self.task_yaw), len(self.relay_yaw), buf.tobytes(), float(self.lambda2),
                bool(self.feasible), float(self.power_dbm))

    @classmethod
    def unpacked(cls, t: float, n: int, m: int, buf: bytes, lambda2: float, feasible: bool,
                 power_dbm: float) -> PoseFrame:
        """The frame `packed` made (N task and M relay robots)."""
        a = np.frombuffer(buf, dtype=float).copy()  # (3N + 4M,)
        cut = np.cumsum([2 * n, n, 2 * m, m])
        task_xy, task_yaw, relay_xy, relay_yaw, active = np.split(a, cut)
        return cls(t=t, task_xy=task_xy.reshape(n, 2), task_yaw=task_yaw, relay_xy=relay_xy.reshape(m, 2),
                   relay_yaw=relay_yaw, relay_active=active.astype(bool), lambda2=lambda2, feasible=feasible,
                   power_dbm=power_dbm)


@dataclass(frozen=True)
class PlanFrame:
    """One high-level planning tick (every 0.5 s of simulated time)."""

    t: float  # s of simulated time
    tick: int
    power_dbm: float
    task_xy: np.ndarray  # (N, 2) measured task positions
    relay_xy: np.ndarray  # (M, 2) measured positions of every relay (active or not)
    relay_active: np.ndarray  # (M,) bool
    target_xy: np.ndarray  # (K, 2) planner targets, K ≤ active relays
    links: np.ndarray  # (E, 2) int index pairs into [task_xy; relay_xy] with rate > 0
    link_rate: np.ndarray  # (E,) rate in (0, 1]
    lambda2: float  # λ2 of the measured team (task + active relays)
    connected: bool  # lambda2 > 5e-4
    relays_in_use: int  # K
    relays_needed: int  # what the planner asked for before capping to the available count
    planner_ms: float  # wall time of the planner call
    # (H, W) in [0, 1], planner input / output (ConvAE only); or uint8 as the recorders store them
    # (`sim.recorders.palette.image_u8`: the patrol's planner process sends them so, a quarter of the bytes)
    input_image: np.ndarray | None = None
    output_image: np.ndarray | None = None
    image_extent: tuple[float, float, float, float] | None = None  # (xmin, xmax, ymin, ymax) m the images cover
    events: list[str] = field(default_factory=list)  # e.g. "relay 3 failed"
    target_relay: np.ndarray | None = None  # (K,) int: relay index assigned to each target_xy row
