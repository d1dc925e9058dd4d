"""Colours, marker heights and small geometry helpers shared by both recorders.

One palette for the rerun and the Foxglove views, so a robot looks the same in both.
Colours were picked to stay apart from one another and from the link colormap, which lets
the headless viewer test find robots in a screenshot by their pixel colour.
"""

from __future__ import annotations

import numpy as np

from sim.frames import Buildings

# RGBA, 0-255.
TASK_RGBA = (235, 40, 235, 255)  # magenta spheres
RELAY_RGBA = (0, 150, 255, 255)  # blue boxes
RELAY_OFF_RGBA = (185, 185, 185, 255)  # failed or parked relay: light grey
TARGET_RGBA = (255, 255, 255, 255)  # planner targets: small white dots
HEADING_RGBA = (250, 250, 250, 255)
BUILDING_RGBA = (168, 160, 148, 150)  # translucent: robots behind buildings stay visible
GROUND_RGBA = (52, 55, 60, 255)  # asphalt: everything that is not a building is street

# Link rate colormap anchors: red at 0, amber at 0.1, yellow-green at 0.3, green from 0.6. The
# radio gives rate 1 only within ~5 % of the range, and a patrol's links mostly carry 0.1-0.6,
# which an even 0-1 scale drew all red and orange.
_RATE_STOPS = np.array([0.0, 0.1, 0.3, 0.6])
RATE_KEY = "links by rate: red 0, amber 0.1, yellow-green 0.3, green ≥ 0.6"
_RATE_RGB = np.array([[220, 40, 40], [245, 170, 30], [200, 230, 60], [40, 200, 90]], dtype=float)

LAMBDA2_THRESHOLD = 5e-4  # the team counts as connected when λ2 exceeds this

# On-screen sizes in the rerun viewer (negative radius = UI points, constant at any zoom).
UI_TASK_RADIUS = -9.0
UI_TARGET_RADIUS = -3.5
UI_LINK_RADIUS = -1.6
UI_HEADING_RADIUS = -1.4

# Heights (m) at which each layer is drawn, so links float above robots above the ground.
Z_ROBOT = 1.0
Z_LINK = 2.0
Z_TARGET = 2.6  # above the links: a target a relay has reached stays visible on top of it


def rate_rgba(rate: np.ndarray) -> np.ndarray:
    """Map link rates (E,) in [0, 1] to colours (E, 4) uint8; piecewise-linear, vectorized."""
    r = np.clip(np.asarray(rate, dtype=float), 0.0, 1.0)
    rgb = np.stack([np.interp(r, _RATE_STOPS, _RATE_RGB[:, c]) for c in range(3)], axis=-1)  # (E, 3)
    out = np.empty((r.shape[0], 4), dtype=np.uint8)
    out[:, :3] = np.rint(rgb).astype(np.uint8)
    out[:, 3] = 255
    return out


def relay_rgba(active: np.ndarray) -> np.ndarray:
    """Colours (M, 4) uint8 for relays: blue when active, grey when failed or parked."""
    return np.where(np.asarray(active, dtype=bool)[:, None], RELAY_RGBA, RELAY_OFF_RGBA).astype(np.uint8)


def yaw_quat_xyzw(yaw: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) as x, y, z, w for rotations `yaw` (...) rad about +z."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    q = np.zeros(half.shape + (4,), dtype=np.float64)
    q[..., 2] = np.sin(half)
    q[..., 3] = np.cos(half)
    return q


def with_z(xy: np.ndarray, z: float) -> np.ndarray:
    """Lift planar points (..., 2) to (..., 3) float32 at height z."""
    xy = np.asarray(xy, dtype=np.float32)
    out = np.empty(xy.shape[:-1] + (3,), dtype=np.float32)
    out[..., :2] = xy
    out[..., 2] = z
    return out


def scene_extent(buildings: Buildings | None, margin: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """Centre (2,) and half extent (2,) of the area worth showing: the buildings plus a margin."""
    if buildings is None or len(buildings.center_xy) == 0:
        return np.zeros(2), np.full(2, 100.0)
    lo = (buildings.center_xy - buildings.half_size_xy).min(axis=0) - margin  # (2,)
    hi = (buildings.center_xy + buildings.half_size_xy).max(axis=0) + margin  # (2,)
    return (lo + hi) / 2.0, (hi - lo) / 2.0


def marker_size(half_extent: np.ndarray) -> float:
    """Robot marker size (m): robots are ~1 m but must stay visible on a city-sized map."""
    return float(np.clip(np.max(half_extent) / 30.0, 1.5, 12.0))


IMAGE_MAX_PX = 128  # planner images are recorded at most this many pixels per side


_recent_images: list[tuple[object, int | None, np.ndarray]] = []  # (input, max_px, output), newest last


def image_u8(img: np.ndarray, max_px: int | None = IMAGE_MAX_PX) -> np.ndarray:
    """(H, W) floats in [0, 1] -> (H', W') uint8, block-averaged down to <= max_px per side (an
    image this already made, uint8, comes back as it is where it fits in max_px).

    Why: a quarter of float32's bytes and what viewers expect; and two full-size images per
    planning tick would make the planner images most of a recording's size and time, while
    128 px shows the same blobs. max_px=None keeps the full resolution. Both recorders convert
    the same two images of a tick, so the last few results are reused (the cache holds the
    input arrays themselves, so an identity match cannot be a recycled id).
    """
    for src, px, out in _recent_images:
        if src is img and px == max_px:
            return out
    a = np.asarray(img)  # (H, W), any float dtype, or uint8 from this function already
    if a.dtype == np.uint8:
        if max_px is None or max(a.shape) <= max_px:
            return a
        a = a.astype(np.float32) / np.float32(255.0)
    if max_px is not None and max(a.shape) > max_px:
        f = -(-max(a.shape) // max_px)  # ceil: integer block size
        h, w = (a.shape[0] // f) * f, (a.shape[1] // f) * f
        # Rows first (contiguous f-row groups), then columns: ~20x faster than .mean(axis=(1, 3)).
        blocks = a[:h, :w].reshape(h // f, f, w)  # (H/f, f, W)
        rows = blocks[:, 0, :].astype(np.float32)  # (H/f, W)
        for i in range(1, f):
            rows += blocks[:, i, :]
        cols = rows.reshape(h // f, w // f, f)  # (H/f, W/f, f)
        acc = cols[:, :, 0].copy()  # (H/f, W/f)
        for j in range(1, f):
            acc += cols[:, :, j]
        a = acc * np.float32(1.0 / (f * f))
    out = (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    _recent_images.append((img, max_px, out))
    del _recent_images[:-4]
    return out
