"""Size limits of a plan, checked up front from the radio model instead of allocating and hoping.

A team's cost grows with the relays its minimum spanning tree needs at the power asked
(the expert's SDP is quadratic in the team size, its Jacobian quartic) and, for the
ConvAE, with the image side that holds the team once it is scaled to 0 dBm. Past these
budgets a request is refused with a one-line error that says what to change.
"""

from __future__ import annotations

import numpy as np

from sim.radio import ChannelModel, mst_relays

MAX_AGENTS = 128  # task agents + the relays the task team's MST needs at the power asked
MAX_IMAGE_PX = 1024  # side of the ConvAE's input image (16x the pixels of the training size, 256)


def check_team_size(task_xy: np.ndarray, channel: ChannelModel) -> int:
    """The relays the task team's MST needs at `channel`'s power; ValueError past `MAX_AGENTS` in all."""
    if len(task_xy) > MAX_AGENTS:
        raise ValueError(f"{len(task_xy)} task agents are over the limit of {MAX_AGENTS} agents in all; "
                         f"plan for a smaller team")
    need = mst_relays(task_xy, channel.comm_range)
    if len(task_xy) + need > MAX_AGENTS:
        span = float(np.ptp(task_xy, axis=0).max()) if len(task_xy) else 0.0
        raise ValueError(
            f"a team of {len(task_xy)} task agents spanning {span:.0f} m needs about {need} relays at "
            f"{channel.power_dbm:g} dBm (range {channel.comm_range:.1f} m), over the limit of {MAX_AGENTS} agents "
            f"in all; raise the power or plan for a smaller team")
    return need


def check_robot_count(n_task: int, n_relay: int) -> None:
    """ValueError when a team of `n_task` task and `n_relay` relay robots is past `MAX_AGENTS` in all
    (every working relay takes part in the plan and its spare posts)."""
    if n_task + n_relay > MAX_AGENTS:
        raise ValueError(f"{n_task} task + {n_relay} relay robots are over the limit of {MAX_AGENTS} robots in all; "
                         f"use fewer relays or a smaller team")


def check_image_size(size_px: int, power_dbm: float) -> None:
    """ValueError when the ConvAE would need an image side over `MAX_IMAGE_PX`."""
    if size_px > MAX_IMAGE_PX:
        raise ValueError(
            f"the team is too wide for the ConvAE at {power_dbm:g} dBm: its image would be {size_px} px a side, "
            f"over the limit of {MAX_IMAGE_PX} px; raise the power, plan for a smaller team or use the expert")
