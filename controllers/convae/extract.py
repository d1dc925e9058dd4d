"""From the ConvAE's output image to relay positions (paper §III).

1. Peaks: blur lightly and keep the local maxima above an adaptive threshold (a fraction
   of the brightest peak); their count is the number of relays to deploy.
2. Coverage: Lloyd's algorithm on the intensity image (Cortés et al., "Coverage control
   for mobile sensing networks", IEEE TRA 2004) moves each relay to the intensity-weighted
   centroid of its Voronoi cell, starting from the peaks: sub-pixel positions, and
   overlapping blobs are pulled apart.
3. Pruning: drop relays, dimmest first, while the task team stays connected, leaving a
   minimal set (a greedy stand-in for the reference's Steiner-tree approximation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter, maximum_filter

from controllers.convae.images import pixel_to_world
from sim.radio import ChannelModel, connected


@dataclass(frozen=True)
class ExtractConfig:
    """Peak detection and Lloyd parameters (image units are pixels)."""

    blur_px: float = 1.0
    peak_window_px: int = 5
    rel_threshold: float = 0.3  # a peak must reach this fraction of the brightest one
    abs_threshold: float = 0.05  # ... and this absolute value (an all-dark image has no relays)
    lloyd_iters: int = 8
    support: float = 0.1  # pixels dimmer than this fraction of the peak do not pull relays
    max_peaks: int = 64  # a noisy image (an untrained net) must not turn into hundreds of relays
    prune: bool = True


def find_peaks(img: np.ndarray, cfg: ExtractConfig = ExtractConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Local maxima of the blurred image: (rows_cols (P, 2) int, values (P,)), brightest first."""
    smooth = gaussian_filter(img.astype(np.float64), cfg.blur_px)
    top = smooth.max(initial=0.0)
    if top < cfg.abs_threshold:
        return np.zeros((0, 2), int), np.zeros(0)
    is_peak = (smooth == maximum_filter(smooth, size=cfg.peak_window_px, mode="constant")) & (
        smooth >= max(cfg.rel_threshold * top, cfg.abs_threshold))
    rc = np.argwhere(is_peak)
    vals = smooth[is_peak]
    order = np.argsort(-vals, kind="stable")[: cfg.max_peaks]
    return rc[order], vals[order]


def lloyd(img: np.ndarray, centers_rc: np.ndarray, cfg: ExtractConfig = ExtractConfig()) -> np.ndarray:
    """Lloyd iterations on the intensity: centres `(K, 2)` (row, col floats) -> weighted centroids."""
    if len(centers_rc) == 0:
        return centers_rc.astype(float)
    w = np.clip(img.astype(np.float64), 0.0, None)
    mask = w >= cfg.support * w.max()
    pix = np.argwhere(mask).astype(float)  # (P, 2)
    wp = w[mask]  # (P,)
    c = centers_rc.astype(float)
    for _ in range(cfg.lloyd_iters):
        # nearest centre by |c|² - 2 p·c (|p|² is the same for every centre): one (P, 2) @ (2, K)
        owner = ((c * c).sum(1)[None] - 2.0 * (pix @ c.T)).argmin(1)  # (P,)
        mass = np.bincount(owner, wp, len(c))  # (K,)
        moments = np.stack([np.bincount(owner, wp * pix[:, j], len(c)) for j in range(2)], 1)
        moved = mass > 0
        c[moved] = moments[moved] / mass[moved, None]
    return c


def prune(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel, order: np.ndarray | None = None
          ) -> np.ndarray:
    """Greedily remove relays (in `order`, default last first) while the team stays connected.

    A team that is not connected to begin with is returned unchanged: every relay may help
    the power needed to connect it.
    """
    if len(relay_xy) == 0 or not connected(np.vstack([task_xy, relay_xy]), channel):
        return relay_xy
    keep = np.ones(len(relay_xy), bool)
    for k in (order if order is not None else np.arange(len(relay_xy))[::-1]):
        keep[k] = False
        if len(task_xy) + keep.sum() < 2 or not connected(np.vstack([task_xy, relay_xy[keep]]), channel):
            keep[k] = True
    return relay_xy[keep]


def extract_relays(img: np.ndarray, task_xy: np.ndarray, channel: ChannelModel = ChannelModel(),
                   cfg: ExtractConfig = ExtractConfig()) -> np.ndarray:
    """Relay positions `(M, 2)` in metres (image frame, centre at 0) from an output image `(S, S)`."""
    rc, _ = find_peaks(img, cfg)
    centers = lloyd(img, rc, cfg)
    relays = pixel_to_world(centers[:, 0], centers[:, 1], img.shape[0]) if len(centers) else np.zeros((0, 2))
    if cfg.prune and len(relays):
        # peaks come brightest first: try removing the dimmest (least confident) first
        relays = prune(task_xy, relays, channel, order=np.arange(len(relays))[::-1])
    return relays
