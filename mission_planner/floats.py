"""numpy's results for one small vector, in plain floats.

The follower works on one aircraft's 2- and 3-vectors every tick, where a numpy call costs
more than its arithmetic (~0.5-1 us of overhead per call, dozens of calls a tick). These
helpers give the same bits as the numpy expressions they stand for, so a plain-float path can
replace an array one without changing what a run decides:

* ``dot2`` / ``dot3``: ``x @ y`` / ``x.dot(y)`` of float64 vectors. numpy hands these to BLAS,
  whose kernel on a CPU with fused multiply-add sums ``x0 y0``, then ``fma(x1, y1, acc)``,
  ``fma(x2, y2, acc)``; without it, ``x0 y0 + x1 y1 (+ x2 y2)``. Which one numpy does is probed
  once at import (``FUSED``); ``norm3`` is ``np.linalg.norm`` of a 3-vector (``sqrt(x . x)``).
* ``fma``: the fused multiply-add, exact: the product's rounding error by Dekker's splitting
  (exact for finite operands whose product neither overflows nor underflows), then
  ``math.fsum`` (correctly rounded) of the three parts.
* ``hypot``: numpy's own ufunc (its result differs from ``math.hypot``'s in the last bit now
  and then), called on floats.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["fma", "dot2", "dot3", "norm3", "hypot", "FUSED"]

_SPLIT = 134217729.0            # 2**27 + 1 (Veltkamp's splitter for float64)
_fsum = math.fsum
_isfinite = math.isfinite

#: numpy's ufunc: the same bits as ``np.hypot`` on arrays
hypot = np.hypot


def fma(a: float, b: float, c: float) -> float:
    """``a * b + c`` rounded once."""
    p = a * b
    if not _isfinite(p) or p == 0.0:
        return p + c
    t = _SPLIT * a
    ah = t - (t - a)
    al = a - ah
    t = _SPLIT * b
    bh = t - (t - b)
    bl = b - bh
    return _fsum((c, p, ((ah * bh - p) + ah * bl + al * bh) + al * bl))


def _probe_fused() -> bool:
    """True when numpy's float64 dot product of small vectors is the fused chain (see above)."""
    seed = 12345
    fused = plain = 0
    for _ in range(64):
        vals = []
        for _ in range(4):          # a small LCG: numpy.random's import would cost more than this
            seed = (seed * 6364136223846793005 + 1442695040888963407) % 2**64
            vals.append((seed / 2**64 - 0.5) * 1e3)
        x0, x1, y0, y1 = vals
        got = float(np.array([x0, x1]) @ np.array([y0, y1]))
        fused += got == fma(x1, y1, x0 * y0)
        plain += got == x0 * y0 + x1 * y1
    return fused > plain


#: numpy's BLAS sums small dot products with fused multiply-adds on this machine
FUSED = _probe_fused()

if FUSED:
    def dot2(x0: float, x1: float, y0: float, y1: float) -> float:
        """``np.array([x0, x1]) @ np.array([y0, y1])``."""
        return fma(x1, y1, x0 * y0)

    def dot3(x0: float, x1: float, x2: float, y0: float, y1: float, y2: float) -> float:
        """``np.array([x0, x1, x2]).dot(np.array([y0, y1, y2]))``."""
        return fma(x2, y2, fma(x1, y1, x0 * y0))
else:
    def dot2(x0: float, x1: float, y0: float, y1: float) -> float:
        """``np.array([x0, x1]) @ np.array([y0, y1])``."""
        return x0 * y0 + x1 * y1

    def dot3(x0: float, x1: float, x2: float, y0: float, y1: float, y2: float) -> float:
        """``np.array([x0, x1, x2]).dot(np.array([y0, y1, y2]))``."""
        return x0 * y0 + x1 * y1 + x2 * y2


def norm3(x0: float, x1: float, x2: float) -> float:
    """``float(np.linalg.norm(np.array([x0, x1, x2])))``."""
    return math.sqrt(dot3(x0, x1, x2, x0, x1, x2))
