"""From the ConvAE's output image to relay positions (paper §III).

1. Peaks: blur lightly and keep the local maxima above a threshold (a fraction of the
   brightest peak); their count is the number of relays to deploy.
2. Coverage: Lloyd's algorithm on the intensity image (Cortés et al., "Coverage control
   for mobile sensing networks", IEEE TRA 2004) moves each relay to the intensity-weighted
   centroid of its Voronoi cell, starting from the peaks: sub-pixel positions, and
   overlapping blobs are pulled apart.
3. Adaptive count (`ExtractConfig.connect`): the paper picks the count with "an adaptive
   thresholding scheme"; here the count adapts to the team. If the relays from step 2 leave
   the task team disconnected, dimmer peaks are admitted (lower thresholds) and then, from
   the dimmest threshold's set, up to `grow` more Lloyd centres are seeded one at a time
   where the intensity is least covered, until a count connects the team. Every relay still
   sits at a centroid of the CNN's intensity: nothing is placed where the image is dark, and
   no optimization runs. A count that connects is then lowered while it still does: the
   centre holding the least intensity is dropped and Lloyd re-run, so the survivors spread
   over its share of the image (the fewest centres that cover the distribution well enough
   to connect). With `connect=False` the count is the peaks' alone, as the paper describes it.
   Optional last resort when no count connects (`ExtractConfig.bridge`, off by default):
   bridging. The shortest gap between two pieces of the team gets a relay on the brightest
   lit pixel within range of both pieces, or, if none is, on the lit pixel within range of
   one piece nearest the other, until the pieces join. Bridging relays sit on pixels the
   CNN lit (above `support`), not at Lloyd centroids: Lloyd would pull them back into the
   blobs they bridge between. They start from the peaks' own centres, not the grown set's.
4. Pruning: drop relays while the task team stays connected, leaving a minimal set (a
   stand-in for the reference's Steiner-tree approximation): best first (the removal that
   leaves the highest λ2) with the adaptive count and up to `best_first_max` relays, else
   dimmest first.

What each step buys, measured: docs/DESIGN.md ("Reading relays off the image").
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import correlate1d
from scipy.sparse.csgraph import connected_components

from controllers.convae.images import pixel_to_world
from controllers.convae.lloyd import first_min_row, lloyd_steps
from sim import jit
from sim.radio import CONNECTED_TOL, ChannelModel, adjacency, connected, laplacian, pairwise_distances


@dataclass(frozen=True)
class ExtractConfig:
    """Peak detection, Lloyd and adaptive-count parameters (image units are pixels)."""

    blur_px: float = 1.0
    peak_window_px: int = 5
    rel_threshold: float = 0.3  # a peak must reach this fraction of the brightest one
    abs_threshold: float = 0.05  # ... and this absolute value (an all-dark image has no relays)
    lloyd_iters: int = 8
    support: float = 0.1  # pixels dimmer than this fraction of the peak do not pull relays
    max_peaks: int = 64  # a noisy image (an untrained net) must not turn into hundreds of relays
    prune: bool = True
    connect: bool = True  # adapt the count until the team connects (step 3); False: peaks only
    fallback_thresholds: tuple[float, ...] = (0.15, 0.05)  # tried after rel_threshold, in order
    grow: int = 6  # at most this many Lloyd centres added to the dimmest threshold's set
    shrink_tries: int = 6  # centres (least intensity first) tried for removal per step; 0: no shrinking
    shrink_budget: int = 8  # Lloyd re-runs the shrinking may spend in all (bounds the latency of large teams)
    best_first_max: int = 40  # adaptive count: prune best-first up to this many relays (M² / 2 eigensolves), greedily above
    bridge: int = 0  # adaptive count, last resort: at most this many relays on lit pixels across gaps (12 is a good value)
    bridge_reach: float = 0.95  # ... each within this fraction of d_c of the pieces it joins


@functools.lru_cache(maxsize=8)
def _gaussian_weights(sigma: float, truncate: float = 4.0) -> np.ndarray:
    """The 1-D kernel `scipy.ndimage.gaussian_filter` correlates with (its radius and normalization;
    tests/test_convae_pipeline.py holds `blur` to scipy bit for bit)."""
    x = np.arange(-int(truncate * sigma + 0.5), int(truncate * sigma + 0.5) + 1)
    phi = np.exp(-0.5 / (sigma * sigma) * x**2)
    return (phi / phi.sum())[::-1].copy()


def blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """`scipy.ndimage.gaussian_filter(img.astype(np.float32), sigma)` bit for bit (same kernel, same
    C pass per axis, in place on the second), without its per-call setup: 160 -> 140 µs at 128 px."""
    out = np.empty(img.shape, np.float32)
    if sigma <= 1e-15:
        out[...] = img
        return out
    w = _gaussian_weights(float(sigma))
    correlate1d(img.astype(np.float32, copy=False), w, 0, out, "reflect", 0.0, 0)
    correlate1d(out, w, 1, out, "reflect", 0.0, 0)
    return out


def window_max(img: np.ndarray, size: int) -> np.ndarray:
    """`scipy.ndimage.maximum_filter(img, size, mode="constant")` (zero outside), exactly: a max is
    order-free, so `size - 1` shifted `np.maximum`s per axis give the same array, 5x faster
    (45 vs 240 µs at 128 px, where it was a sixth of the patrol's extraction)."""
    lo = size // 2
    hi = size - 1 - lo
    out = img
    for axis in (0, 1):
        n = img.shape[axis]
        pad = [(0, 0), (0, 0)]
        pad[axis] = (lo, hi)
        padded = np.pad(out, pad)
        take = [slice(None), slice(None)]
        take[axis] = slice(0, n)
        acc = padded[tuple(take)].copy()
        for k in range(1, size):
            take[axis] = slice(k, k + n)
            np.maximum(acc, padded[tuple(take)], out=acc)
        out = acc
    return out


def local_maxima(img: np.ndarray, cfg: ExtractConfig = ExtractConfig()) -> tuple[np.ndarray, np.ndarray, float]:
    """Every local maximum of the blurred image: (rows_cols (P, 2) int, values (P,) brightest first,
    the brightest value). Thresholds select from these, so several thresholds cost one blur."""
    smooth = blur(img, cfg.blur_px)
    top = float(smooth.max(initial=0.0))
    is_peak = (smooth == window_max(smooth, cfg.peak_window_px)) & (smooth > 0.0)
    rc = np.argwhere(is_peak)
    vals = smooth[is_peak]
    order = np.argsort(-vals, kind="stable")
    return rc[order], vals[order], top


def _select(maxima: tuple[np.ndarray, np.ndarray, float], rel: float, cfg: ExtractConfig
            ) -> tuple[np.ndarray, np.ndarray]:
    """The maxima at least `rel` of the brightest and `cfg.abs_threshold` (capped at `rel`), at most
    `cfg.max_peaks` of them."""
    rc, vals, top = maxima
    floor = min(cfg.abs_threshold, rel)
    if top < floor:
        return np.zeros((0, 2), int), np.zeros(0)
    n = min(int(np.count_nonzero(vals >= max(rel * top, floor))), cfg.max_peaks)  # vals are sorted
    return rc[:n], vals[:n]


def find_peaks(img: np.ndarray, cfg: ExtractConfig = ExtractConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Local maxima of the blurred image above the thresholds: (rows_cols (P, 2) int, values (P,)),
    brightest first."""
    return _select(local_maxima(img, cfg), cfg.rel_threshold, cfg)


@dataclass(frozen=True)
class _Support:
    """The pixels that pull relays, laid out for the hot loop."""

    pix: np.ndarray  # (P, 2) float (row, col)
    w: np.ndarray  # (P,) intensity
    rc_t: np.ndarray  # (2, P) float64 rows and columns, contiguous: what Lloyd reads
    pix_t: np.ndarray  # (2, P) float32, contiguous: one (K, 2) @ (2, P) product per step
    pp: np.ndarray  # (P,) float32 |p|²

    def owner_and_sq_dist(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest centre `(P,)` of every pixel and the squared distance `(P,)` to it.

        |c|² - 2 c·p in a (K, P) float32 array, reduced over the short axis K: several times
        faster than float64 (P, K) with argmin along rows; the float32 error (~0.01 px²) only
        matters for pixels a hair from a Voronoi boundary.
        """
        idx, best = first_min_row(self._scores(c))
        return idx, np.maximum(best + self.pp, 0.0)

    def owner(self, c: np.ndarray) -> np.ndarray:
        """Nearest centre `(P,)` of every pixel (the first on ties, as `owner_and_sq_dist`)."""
        return first_min_row(self._scores(c))[0]

    def _scores(self, c: np.ndarray) -> np.ndarray:
        """`(K, P)` float32 |c|² - 2 c·p: the squared distances less |p|², which ranks the same."""
        c32 = c.astype(np.float32)
        m = (-2.0 * c32) @ self.pix_t
        m += (c32 * c32).sum(1)[:, None]
        return m


def _support(img: np.ndarray, cfg: ExtractConfig) -> _Support:
    w = np.clip(img.astype(np.float64), 0.0, None)
    mask = w >= cfg.support * w.max()
    pix = np.argwhere(mask).astype(float)
    pix_t = np.ascontiguousarray(pix.T, np.float32)
    return _Support(pix, w[mask], np.ascontiguousarray(pix.T), pix_t, (pix_t * pix_t).sum(0))


def _lloyd(sup: _Support, centers_rc: np.ndarray, iters: int, tol_px: float = 0.05,
           fixed: np.ndarray | None = None) -> np.ndarray:
    """At most `iters` Lloyd steps, stopping once no centre moves more than `tol_px` (6 cm); centres
    flagged `fixed` `(K,)` keep their cells but do not move."""
    return lloyd_steps(sup.rc_t, sup.w, centers_rc, fixed, iters, tol_px)


def lloyd(img: np.ndarray, centers_rc: np.ndarray, cfg: ExtractConfig = ExtractConfig()) -> np.ndarray:
    """Lloyd iterations on the intensity: centres `(K, 2)` (row, col floats) -> weighted centroids."""
    return _lloyd(_support(img, cfg), centers_rc, cfg.lloyd_iters)


def _subset_lambda2(a: np.ndarray, idx: np.ndarray) -> float:
    """λ2 of the agents `idx` `(K,)` from the whole team's adjacency `a` `(N, N)`: pruning tries many
    subsets of one team, so the distances and rates are computed once."""
    return float(np.linalg.eigvalsh(laplacian(a[np.ix_(idx, idx)]))[1])


def prune_mask(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel, order: np.ndarray | None = None
               ) -> np.ndarray:
    """Which relays `(M,)` bool survive greedy removal (in `order`, default last first) while the
    team stays connected; all of them if the team is not connected to begin with (every relay may
    help the power needed to connect it)."""
    keep = np.ones(len(relay_xy), bool)
    if len(relay_xy) == 0 or not connected(np.vstack([task_xy, relay_xy]), channel):
        return keep
    a = adjacency(np.vstack([task_xy, relay_xy]), channel)  # (N + M, N + M), once: subsets index into it
    n = len(task_xy)
    order = np.arange(len(relay_xy))[::-1] if order is None else np.asarray(order, dtype=np.int64)
    if jit.ENABLED:  # the same greedy pass compiled: NumPy's overhead on each small subset is most of its time
        return _prune_loops(np.ascontiguousarray(a), n, np.ascontiguousarray(order, dtype=np.int64), CONNECTED_TOL)
    for k in order:
        keep[k] = False
        idx = np.concatenate([np.arange(n), n + np.flatnonzero(keep)])
        if len(idx) < 2 or _subset_lambda2(a, idx) <= CONNECTED_TOL:
            keep[k] = True
    return keep


@jit.compiled
def _prune_loops(a: np.ndarray, n: int, order: np.ndarray, tol: float) -> np.ndarray:
    """`prune_mask`'s greedy pass on the team's adjacency `a` `(N + M, N + M)` (N task agents first)."""
    m = a.shape[0] - n
    keep = np.ones(m, dtype=np.bool_)
    for k in order:
        keep[k] = False
        idx = np.concatenate((np.arange(n), n + np.flatnonzero(keep)))
        if len(idx) < 2:
            keep[k] = True
            continue
        sub = np.empty((len(idx), len(idx)))
        for i in range(len(idx)):
            for j in range(len(idx)):
                sub[i, j] = -a[idx[i], idx[j]]
        for i in range(len(idx)):
            sub[i, i] = -sub[i].sum()  # the diagonal of a is 0: -Σ_j (-a_ij)
        if np.linalg.eigvalsh(sub)[1] <= tol:
            keep[k] = True
    return keep


def prune_best_first(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel) -> np.ndarray:
    """Which relays `(M,)` bool survive removing, one at a time, the relay whose removal leaves the
    highest λ2, while the team stays connected; all of them if it is not connected to begin with.

    Each step tries every remaining relay (M² / 2 eigenvalue problems of the team's size in
    all), so it keeps the relays that carry the network rather than those that happen to be
    tried last: on 500 validation teams the shipped weights' relays over the expert's fall
    from +0.12 (greedy, dimmest first) to +0.10 at the same connectivity.
    """
    keep = np.ones(len(relay_xy), bool)
    if len(relay_xy) == 0 or not connected(np.vstack([task_xy, relay_xy]), channel):
        return keep
    a = adjacency(np.vstack([task_xy, relay_xy]), channel)  # (N + M, N + M)
    n = len(task_xy)
    while keep.any():
        alive = np.flatnonzero(keep)  # (S,)
        if n + len(alive) - 1 < 2:
            break
        # every "all but one" subset at once: one stacked eigensolve per step, not S
        others = np.array([np.delete(alive, j) for j in range(len(alive))]).reshape(len(alive), -1)  # (S, S - 1)
        idx = np.concatenate([np.broadcast_to(np.arange(n), (len(alive), n)), n + others], 1)  # (S, n + S - 1)
        sub = a[idx[:, :, None], idx[:, None, :]]  # (S, n + S - 1, n + S - 1)
        lam = np.linalg.eigvalsh(_laplacians(sub))[:, 1]  # (S,)
        best = int(np.argmax(lam))  # the first of equal maxima, as a scan would pick
        if lam[best] <= CONNECTED_TOL:
            break
        keep[alive[best]] = False
    return keep


def _laplacians(a: np.ndarray) -> np.ndarray:
    """`laplacian` of each adjacency in a stack `(B, K, K)`, computed the same way, so the same bits as
    one subset at a time (`sim.radio.lambda2_of_adjacencies` sums rows with einsum: other bits, which
    pick differently among exactly tied subsets, e.g. two relays on one spot)."""
    lap = -a
    k = a.shape[-1]
    lap.reshape(len(a), -1)[:, :: k + 1] = a.sum(axis=-1)
    return lap


def prune(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel, order: np.ndarray | None = None
          ) -> np.ndarray:
    """Greedily remove relays (in `order`, default last first) while the team stays connected.

    A team that is not connected to begin with is returned unchanged: every relay may help
    the power needed to connect it.
    """
    return relay_xy[prune_mask(task_xy, relay_xy, channel, order)]


def _to_world(centers_rc: np.ndarray, size: int) -> np.ndarray:
    return pixel_to_world(centers_rc[:, 0], centers_rc[:, 1], size) if len(centers_rc) else np.zeros((0, 2))


def _grow(sup: _Support, centers_rc: np.ndarray, task_xy: np.ndarray, size: int, channel: ChannelModel,
          cfg: ExtractConfig) -> np.ndarray | None:
    """From Lloyd centres `centers_rc` that do not connect the team, add one centre at a time (at
    most `cfg.grow`, a warm-started Lloyd of half the iterations after each) until they do: the
    centres `(K, 2)` (row, col), or None.

    A new centre goes to the support pixel with the most intensity times squared distance to
    the nearest centre: the brightest part of the image the current relays leave uncovered.
    """
    c = centers_rc.astype(float)
    for _ in range(cfg.grow if len(sup.w) else 0):
        gap = sup.w * (sup.owner_and_sq_dist(c)[1] if len(c) else 1.0)
        c = _lloyd(sup, np.vstack([c, sup.pix[np.argmax(gap)]]), cfg.lloyd_iters // 2)
        if team_connects(task_xy, _to_world(c, size), channel):
            return c
    return None


def _bridge_pixel(sup_xy: np.ndarray, sup_w: np.ndarray, team_xy: np.ndarray, reach: float) -> int | None:
    """Index into the support `(P,)` of the next bridging relay for the team `(T, 2)`, or None when
    its pieces (links shorter than `reach` m) already form one or no lit pixel brings two closer.

    The pieces A, B with the shortest gap between them: the brightest lit pixel within `reach`
    of both, else the one within `reach` of either that is nearest the other.
    """
    _, d = pairwise_distances(team_xy)  # (T, T)
    n, label = connected_components(d < reach, directed=False)
    if n == 1:
        return None
    gap = np.where(label[:, None] != label[None, :], d, np.inf)
    a, b = np.unravel_index(np.argmin(gap), gap.shape)
    dp = np.sqrt(((sup_xy[:, None, :] - team_xy[None]) ** 2).sum(-1))  # (P, T)
    d_a = dp[:, label == label[a]].min(1)  # (P,)
    d_b = dp[:, label == label[b]].min(1)
    both = (d_a < reach) & (d_b < reach)
    if both.any():
        return int(np.flatnonzero(both)[np.argmax(sup_w[both])])
    near = np.flatnonzero((d_a < reach) | (d_b < reach))
    left = np.where(d_a[near] < reach, d_b[near], d_a[near])  # (Q,) what the gap would still be
    if not len(near) or left.min() >= gap[a, b] - 1.0:  # a dark gap: no lit pixel gets a metre closer
        return None
    return int(near[np.argmin(left)])


def _bridge(sup: _Support, centers_rc: np.ndarray, task_xy: np.ndarray, size: int, channel: ChannelModel,
            cfg: ExtractConfig) -> np.ndarray | None:
    """Centres `(K + B, 2)` (row, col): `centers_rc` plus at most `cfg.bridge` bridging relays that
    connect the team, or None (a dark gap)."""
    c = centers_rc.astype(float)
    sup_xy = _to_world(sup.pix, size)  # (P, 2)
    for _ in range(cfg.bridge if len(sup.w) else 0):
        team = np.vstack([task_xy, _to_world(c, size)])
        k = _bridge_pixel(sup_xy, sup.w, team, cfg.bridge_reach * channel.cutoff_distance)
        if k is None:
            break
        c = np.vstack([c, sup.pix[k]])
    return c if team_connects(task_xy, _to_world(c, size), channel) else None


def team_connects(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel) -> bool:
    """True when [task; relay] has at least 2 agents and is connected at `channel`."""
    return len(task_xy) + len(relay_xy) >= 2 and connected(np.vstack([task_xy, relay_xy]), channel)


def _shrink(sup: _Support, centers_rc: np.ndarray, task_xy: np.ndarray, size: int, channel: ChannelModel,
            cfg: ExtractConfig, fixed: np.ndarray | None = None) -> np.ndarray:
    """Fewer Lloyd centres `(K', 2)` from a connecting set `(K, 2)`: while some removal still connects,
    drop a centre (the `cfg.shrink_tries` holding the least intensity are tried) and re-run Lloyd,
    within `cfg.shrink_budget` re-runs in all."""
    c, budget = centers_rc, cfg.shrink_budget
    fixed = np.zeros(len(c), bool) if fixed is None else fixed
    while len(c) and budget > 0:
        mass = np.bincount(sup.owner(c), sup.w, len(c))  # (K,) intensity each centre covers
        for k in np.argsort(mass, kind="stable")[: min(cfg.shrink_tries, budget)]:
            budget -= 1
            trial = _lloyd(sup, np.delete(c, k, axis=0), cfg.lloyd_iters // 2, fixed=np.delete(fixed, k))
            if team_connects(task_xy, _to_world(trial, size), channel):
                c, fixed = trial, np.delete(fixed, k)
                break
        else:
            return c
    return c


def extract_relays(img: np.ndarray, task_xy: np.ndarray, channel: ChannelModel = ChannelModel(),
                   cfg: ExtractConfig = ExtractConfig()) -> np.ndarray:
    """Relay positions `(M, 2)` in metres (image frame, centre at 0) from an output image `(S, S)`."""
    size = img.shape[0]
    sup = _support(img, cfg)
    maxima = local_maxima(img, cfg)
    rc, _ = _select(maxima, cfg.rel_threshold, cfg)
    centres = first = _lloyd(sup, rc, cfg.lloyd_iters)
    if cfg.connect and len(rc):
        connects = team_connects(task_xy, _to_world(centres, size), channel)
        dimmest, n_peaks = centres, len(rc)
        for thr in cfg.fallback_thresholds if not connects else ():
            peaks = _select(maxima, thr, cfg)[0]
            if len(peaks) == n_peaks:  # no dimmer peak: the same set as before
                continue
            dimmest, n_peaks = _lloyd(sup, peaks, cfg.lloyd_iters), len(peaks)
            connects = team_connects(task_xy, _to_world(dimmest, size), channel)
            if connects:
                centres = dimmest
                break
        if not connects:  # more centres than peaks, from the dimmest threshold's set
            grown = _grow(sup, dimmest, task_xy, size, channel, cfg)
            if grown is not None:
                centres, connects = grown, True
        fixed = np.zeros(len(centres), bool)  # bridging relays: the shrinking's Lloyd re-runs leave them be
        if not connects and cfg.bridge > 0:
            bridged = _bridge(sup, first, task_xy, size, channel, cfg)
            if bridged is not None:
                centres, connects = bridged, True
                fixed = np.arange(len(centres)) >= len(first)
        if connects and cfg.shrink_tries > 0:
            # plain removal first (connectivity checks only), so the Lloyd re-runs start from a small set;
            # the pruning below is still needed after it: "connected" is λ2 > 5e-4, which is not monotone in
            # the relay set (a weakly linked relay drags λ2 down), so one removal can enable another
            keep = prune_mask(task_xy, _to_world(centres, size), channel)
            centres = _shrink(sup, centres[keep], task_xy, size, channel, cfg, fixed[keep])
    relays = _to_world(centres, size)
    if cfg.prune and cfg.connect and 0 < len(relays) <= cfg.best_first_max:
        relays = relays[prune_best_first(task_xy, relays, channel)]
    elif cfg.prune and len(relays):
        # peaks come brightest first, added centres last: try removing the least confident first
        relays = prune(task_xy, relays, channel, order=np.arange(len(relays))[::-1])
    return relays


def precompile() -> bool:
    """Compile the pruning loop now (or load it from numba's cache): True, or False where NumPy runs it."""
    if jit.ENABLED:
        prune_mask(np.array([[0.0, 0.0], [30.0, 0.0]]), np.array([[15.0, 0.0], [15.0, 1.0]]), ChannelModel())
    return jit.ENABLED
