"""Lloyd's algorithm on the support pixels of an intensity image (Cortés et al., IEEE TRA 2004).

Each step gives every pixel to its nearest centre and moves each centre to the intensity-weighted
centroid of its pixels. This loop is most of relay extraction's time, and in NumPy a step is ~15
passes over (K, P) temporaries; numba compiles it to loops without them (cached on disk after
the first run). Without numba, `lloyd_numpy` does the same arithmetic in the same order, so both
give the same bits (tests/test_convae_pipeline.py holds them to it).
"""

from __future__ import annotations

import functools
from typing import Callable

import numpy as np

from sim import jit


def first_min_row(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row of the first minimum `(P,)`, the minimum `(P,)`) of each column of `m` `(K, P)`.

    Contiguous row-wise reductions only: numpy's argmin along the short, strided axis K costs
    several times as much.
    """
    best = m.min(0)
    k = len(m)
    if k > 255:
        return m.argmin(0), best
    hit = (m == best).view(np.uint8)  # (K, P) 1 where row k attains the minimum
    hit *= np.arange(k - 1, -1, -1, dtype=np.uint8)[:, None]  # the first hit scores highest
    return (k - 1) - hit.max(0).astype(np.intp), best


def lloyd_numpy(rc_t: np.ndarray, w: np.ndarray, centres: np.ndarray, fixed: np.ndarray, iters: int,
                tol_px: float) -> np.ndarray:
    """At most `iters` Lloyd steps; stops once no centre moves more than `tol_px`.

    rc_t: (2, P) pixel rows and columns; w: (P,) intensities > 0; centres: (K, 2) (row, col), K ≥ 1;
    fixed: (K,) centres that keep their cells but do not move. Returns the centres (K, 2).
    Ties go to the lower-numbered centre; sums run in pixel order.
    """
    c = centres.astype(np.float64).copy()
    r, q = rc_t[0], rc_t[1]
    wr, wq = w * r, w * q  # (P,) the centroid moments' summands
    for _ in range(iters):
        dr = r[None, :] - c[:, 0:1]  # (K, P)
        dq = q[None, :] - c[:, 1:2]
        d = dr * dr + dq * dq
        owner = first_min_row(d)[0]  # (P,)
        k = len(c)
        mass = np.bincount(owner, w, k)
        mr = np.bincount(owner, wr, k)
        mq = np.bincount(owner, wq, k)
        move = (mass > 0.0) & ~fixed
        new = c.copy()
        new[move, 0] = mr[move] / mass[move]
        new[move, 1] = mq[move] / mass[move]
        step = float(np.abs(new - c).max())
        c = new
        if step <= tol_px:
            break
    return c


def _lloyd_loops(rc_t: np.ndarray, w: np.ndarray, centres: np.ndarray, fixed: np.ndarray, iters: int,
                 tol_px: float) -> np.ndarray:
    """`lloyd_numpy` as loops, for numba (plain Python would be far too slow).

    Centre by centre over all pixels, with selects rather than branches, so that LLVM
    vectorizes the distance loop (faster than a pixel-by-pixel loop over the centres: docs/DESIGN.md).
    """
    n_pix, k_c = rc_t.shape[1], centres.shape[0]
    r, q = rc_t[0], rc_t[1]
    cr = centres[:, 0].copy()
    cq = centres[:, 1].copy()
    best = np.empty(n_pix)
    owner = np.empty(n_pix, np.int64)
    mass = np.zeros(k_c)
    mr = np.zeros(k_c)
    mq = np.zeros(k_c)
    for _ in range(iters):
        c0, c1 = cr[0], cq[0]
        for p in range(n_pix):
            dr = r[p] - c0
            dq = q[p] - c1
            best[p] = dr * dr + dq * dq
            owner[p] = 0
        for k in range(1, k_c):
            c0, c1 = cr[k], cq[k]
            for p in range(n_pix):
                dr = r[p] - c0
                dq = q[p] - c1
                d = dr * dr + dq * dq
                closer = d < best[p]  # strict: the first of equal minima keeps the pixel
                best[p] = d if closer else best[p]
                owner[p] = k if closer else owner[p]
        mass[:] = 0.0
        mr[:] = 0.0
        mq[:] = 0.0
        for p in range(n_pix):
            o = owner[p]
            mass[o] += w[p]
            mr[o] += w[p] * r[p]
            mq[o] += w[p] * q[p]
        step = 0.0
        for k in range(k_c):
            if mass[k] > 0.0 and not fixed[k]:
                nr = mr[k] / mass[k]
                nq = mq[k] / mass[k]
                step = max(step, abs(nr - cr[k]), abs(nq - cq[k]))
                cr[k] = nr
                cq[k] = nq
        if step <= tol_px:
            break
    out = np.empty((k_c, 2))
    out[:, 0] = cr
    out[:, 1] = cq
    return out


_SIGNATURE = "f8[:, ::1](f8[:, ::1], f8[::1], f8[:, ::1], b1[::1], i8, f8)"


@functools.cache
def _compiled() -> Callable | None:
    """The compiled loops, or None without numba (or with RELAYNET_NO_NUMBA=1: `sim.jit.ENABLED`)."""
    if not jit.ENABLED:
        return None
    try:
        import numba
    except ImportError:
        return None
    try:
        return numba.njit(_SIGNATURE, cache=True, nogil=True)(_lloyd_loops)
    except Exception:  # e.g. no writable cache folder (a read-only install): compile in memory
        pass
    try:
        return numba.njit(_SIGNATURE, nogil=True)(_lloyd_loops)
    except Exception:  # a numba that cannot compile here: the NumPy twin gives the same bits
        return None


def precompile() -> bool:
    """Compile the loops now (or load them from numba's cache): True, or False where NumPy runs them.
    `make setup` calls it, so that a patrol's first plan does not wait for the compiler."""
    return _compiled() is not None


def lloyd_steps(rc_t: np.ndarray, w: np.ndarray, centres: np.ndarray, fixed: np.ndarray | None, iters: int,
                tol_px: float) -> np.ndarray:
    """`lloyd_numpy`'s contract, compiled where numba is installed."""
    c = np.ascontiguousarray(centres, np.float64)
    if len(c) == 0 or w.size == 0 or iters <= 0:
        return c.copy()
    fixed = np.zeros(len(c), bool) if fixed is None else np.ascontiguousarray(fixed, bool)
    fast = _compiled() if jit.ENABLED else None  # the switch is read at call time, as everywhere
    if fast is None:
        return lloyd_numpy(rc_t, w, c, fixed, iters, tol_px)
    return fast(np.ascontiguousarray(rc_t, np.float64), np.ascontiguousarray(w, np.float64), c, fixed,
                int(iters), float(tol_px))


__all__ = ["lloyd_steps", "lloyd_numpy", "first_min_row", "precompile"]
