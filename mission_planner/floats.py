"""numpy's results for one small vector, in plain floats.

The follower works on one aircraft's 2- and 3-vectors every tick, where a numpy call costs
more than its arithmetic (~0.5-1 us of overhead per call, dozens of calls a tick). These
helpers give the same bits as the numpy expressions they stand for, so a plain-float path can
replace an array one without changing what a run decides:

* ``dot2`` / ``dot3``: ``x @ y`` / ``x.dot(y)`` of float64 vectors. numpy hands these to BLAS,
  whose kernel on a CPU with fused multiply-add starts from +0 and sums ``fma(x0, y0, acc)``
  (= ``x0 y0 + 0.0``: a product's -0 becomes +0), then ``fma(x1, y1, acc)``,
  ``fma(x2, y2, acc)``; without it, ``x0 y0 + x1 y1 (+ x2 y2)``. Which one numpy does is probed
  once at import (``FUSED``); ``norm3`` is ``np.linalg.norm`` of a 3-vector (``sqrt(x . x)``).
* ``fma``: the fused multiply-add, exact: the product's rounding error by Dekker's splitting
  (exact for finite operands whose product neither overflows nor underflows), then
  ``math.fsum`` (correctly rounded) of the three parts.
* ``rotate3``: one row of ``offsets @ r.T`` for a ``(1, 3)`` offset and a ``(3, 3)`` rotation
  (the slot's ``ideal_positions``). That product goes through BLAS's matrix kernel, whose sum
  on this machine starts from the *middle* term: ``fma(o2, r2, fma(o0, r0, o1 r1 + 0))``; the form
  is probed once at import among the orders seen (``ROTATE_FORM``), and where none matches
  numpy the helper calls numpy itself.
* ``hypot``: numpy's own ufunc (its result differs from ``math.hypot``'s in the last bit now
  and then), called on floats.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["fma", "dot2", "dot3", "norm3", "rotate3", "hypot", "FUSED", "ROTATE_FORM"]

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


def _chain(a: float, b: float, c: float, d: float, acc: float) -> float:
    """``fma(c, d, fma(a, b, acc))`` in one call (the helpers below run a few per tick)."""
    p = a * b
    if p != 0.0 and p - p == 0.0:          # finite and not zero (else fma is p + acc)
        t = _SPLIT * a
        ah = t - (t - a)
        al = a - ah
        t = _SPLIT * b
        bh = t - (t - b)
        bl = b - bh
        acc = _fsum((acc, p, ((ah * bh - p) + ah * bl + al * bh) + al * bl))
    else:
        acc = p + acc
    p = c * d
    if p != 0.0 and p - p == 0.0:
        t = _SPLIT * c
        ah = t - (t - c)
        al = c - ah
        t = _SPLIT * d
        bh = t - (t - d)
        bl = d - bh
        return _fsum((acc, p, ((ah * bh - p) + ah * bl + al * bh) + al * bl))
    return p + acc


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
        fused += got == fma(x1, y1, x0 * y0 + 0.0)
        plain += got == x0 * y0 + x1 * y1
    return fused > plain


#: numpy's BLAS sums small dot products with fused multiply-adds on this machine
FUSED = _probe_fused()

if FUSED:
    def dot2(x0: float, x1: float, y0: float, y1: float) -> float:
        """``np.array([x0, x1]) @ np.array([y0, y1])``."""
        return fma(x1, y1, x0 * y0 + 0.0)

    def dot3(x0: float, x1: float, x2: float, y0: float, y1: float, y2: float) -> float:
        """``np.array([x0, x1, x2]).dot(np.array([y0, y1, y2]))``."""
        return _chain(x1, y1, x2, y2, x0 * y0 + 0.0)
else:
    def dot2(x0: float, x1: float, y0: float, y1: float) -> float:
        """``np.array([x0, x1]) @ np.array([y0, y1])``."""
        return x0 * y0 + x1 * y1

    def dot3(x0: float, x1: float, x2: float, y0: float, y1: float, y2: float) -> float:
        """``np.array([x0, x1, x2]).dot(np.array([y0, y1, y2]))``."""
        return x0 * y0 + x1 * y1 + x2 * y2


if FUSED:
    def norm3(x0: float, x1: float, x2: float) -> float:
        """``float(np.linalg.norm(np.array([x0, x1, x2])))``."""
        return math.sqrt(_chain(x1, x1, x2, x2, x0 * x0 + 0.0))
else:
    def norm3(x0: float, x1: float, x2: float) -> float:
        """``float(np.linalg.norm(np.array([x0, x1, x2])))``."""
        return math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)


# ``offsets @ r.T`` for one offset row, in the orders a BLAS kernel may sum a 3-term product
_ROTATE_FORMS = {
    "middle-first": lambda o0, o1, o2, r0, r1, r2: _chain(o0, r0, o2, r2, o1 * r1 + 0.0),
    "fused": lambda o0, o1, o2, r0, r1, r2: _chain(o1, r1, o2, r2, o0 * r0 + 0.0),
    "plain": lambda o0, o1, o2, r0, r1, r2: (o0 * r0 + o1 * r1) + o2 * r2,
}


def _rotate_numpy(o0: float, o1: float, o2: float, r0: float, r1: float, r2: float) -> float:
    return float((np.array([[o0, o1, o2]]) @ np.array([[r0, r1, r2]]).T)[0, 0])


def _probe_rotate() -> str:
    """The name of the form in ``_ROTATE_FORMS`` that gives numpy's ``(1, 3) @ (3, 3).T`` on
    random rotations and offsets, or "numpy" where none does."""
    seed = 987654321
    ok = dict.fromkeys(_ROTATE_FORMS, 0)
    n = 48
    for _ in range(n):
        vals = []
        for _ in range(5):
            seed = (seed * 6364136223846793005 + 1442695040888963407) % 2**64
            vals.append(seed / 2**64 - 0.5)
        az, pitch = vals[0] * 12.0, vals[1]
        o = np.array([[vals[2] * 500.0, vals[3] * 500.0, vals[4] * 300.0]])
        cy, sy, cp, sp = math.cos(az), math.sin(az), math.cos(pitch), math.sin(pitch)
        r = np.array([[cy, -sy * cp, sy * sp], [sy, cy * cp, -cy * sp], [0.0, sp, cp]])
        got = (o @ r.T)[0].tolist()
        ol = o[0].tolist()
        for name, f in _ROTATE_FORMS.items():
            ok[name] += got == [f(*ol, *row) for row in r.tolist()]
    best = max(ok, key=ok.get)
    return best if ok[best] == n else "numpy"


#: which summation order numpy's small matrix product uses here ("numpy": none of ours)
ROTATE_FORM = _probe_rotate()
#: ``rotate3(o0, o1, o2, r0, r1, r2)``: ``(np.array([[o0, o1, o2]]) @ R.T)[0, k]`` for the row
#: ``(r0, r1, r2) = R[k]``
rotate3 = _ROTATE_FORMS.get(ROTATE_FORM, _rotate_numpy)
