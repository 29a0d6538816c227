"""Compiled (numba) capsule-capsule distances: the fast path of :mod:`app.geometry.distance`.

Same maths, same epsilons, same degenerate-case choices and the same floating-point
operation sequence as the numpy implementation
:func:`app.geometry.distance.segment_distances` (which stays the test oracle), written as
a scalar kernel for ONE pair so that it can be called from other numba code without
allocating.  Results equal the numpy path bit for bit on every input tested (the only
freedom left is the sign of a zero, which ``==`` does not see), see
``tests/test_distance_numba.py``.

Public API
----------

All kernels are ``@njit(cache=True, fastmath=False, nogil=True, error_model="numpy")``:
no fast-math (no FMA contraction or reassociation, which would change the last bits), and
numpy's IEEE division semantics (``x / 0`` gives inf/NaN as in the numpy version instead
of raising ZeroDivisionError; it also removes a zero test before every division).

``segment_distance_pair(a0x, a0y, a0z, a1x, a1y, a1z, b0x, b0y, b0z, b1x, b1y, b1z, r_a, r_b)``
    All 14 arguments are float64 scalars (world frame, SI units): the end points ``a0,
    a1`` of the centre line of capsule a, those of capsule b, then the radii ``r_a, r_b``.
    Returns a tuple of 13 float64 (numba type ``UniTuple(float64, 13)``)::

        (d_m, xa_x, xa_y, xa_z, xb_x, xb_y, xb_z, n_x, n_y, n_z, s, t, centre_dist_m)

    with the meaning of the fields of :class:`~app.geometry.distance.SegmentDistances`.
    No allocation, no exception, no Python object; callable from any ``@njit`` function
    (and from Python, slowly).  Usage inside numba code::

        d, xax, xay, xaz, xbx, xby, xbz, nx, ny, nz, s, t, cd = segment_distance_pair(
            a0[i, 0], a0[i, 1], a0[i, 2], a1[i, 0], a1[i, 1], a1[i, 2],
            b0[j, 0], b0[j, 1], b0[j, 2], b1[j, 0], b1[j, 1], b1[j, 2], r_a[i], r_b[j])

``segment_distances_into(a0, a1, r_a, b0, b1, r_b, d_m, x_a, x_b, n_ab, s, t, centre_dist)``
    Inputs ``a0, a1, b0, b1``: (N, 3) float64, ``r_a, r_b``: (N,) float64; outputs
    (preallocated, overwritten): ``d_m, s, t, centre_dist``: (N,), ``x_a, x_b, n_ab``:
    (N, 3).  Returns None.  Raises ValueError if
    a shape does not match (the only check; dtypes/values are not checked).  Any memory
    layout works, but each new layout/dtype combination compiles a new specialisation, so
    pass C-contiguous float64 arrays (``SegmentDistances.empty(n)`` buffers are).

``segment_distances_numba(a0, a1, r_a, b0, b1, r_b, out=None) -> SegmentDistances``
    Python wrapper with exactly the behaviour and argument checks (ParamError) of
    :func:`app.geometry.distance.segment_distances`, so it is a drop-in replacement
    (e.g. as the ``distance_fn`` of the risk space).

``warmup()``
    Compiles (or loads from the on-disk cache) every function above for float64
    C-contiguous input.  Call it once at start-up, outside the control loop.

Tolerances: ``EPS_LENGTH_REL``, ``EPS_LENGTH_ABS_M`` (zero length, and also the
"centre lines touch" test for the normal: the numpy module has no separate normal
epsilon) and ``EPS_PARALLEL``, imported from :mod:`app.geometry.distance`.

Cost (2-core Xeon VM, N = 130, random pairs): ~30 ns per pair inside numba code; about
5 us per ``segment_distances_into`` call from Python (of which ~1 us is numba's argument
dispatch), against ~43 us for the numpy version.

Caching: ``cache=True``; :mod:`app._numba_cache` names the cache directory after a hash of every
kernel file and the oracle modules they import constants from, so editing this file (or
``distance.py``) also refreshes the kernels of other modules that inline
:func:`segment_distance_pair`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from app.errors import ParamError
from app.geometry.distance import (
    EPS_LENGTH_ABS_M,
    EPS_LENGTH_REL,
    EPS_PARALLEL,
    SegmentDistances,
    _check_shapes,
)

__all__ = [
    "segment_distance_pair",
    "segment_distances_into",
    "segment_distances_numba",
    "warmup",
]

# The squared tolerances, computed by Python exactly as the numpy module does
# (``EPS_LENGTH_REL**2`` etc.); numba freezes module-level floats as compile-time constants.
_REL2 = EPS_LENGTH_REL**2
_ABS2 = EPS_LENGTH_ABS_M**2
_PAR2 = EPS_PARALLEL**2

_JIT = dict(cache=True, fastmath=False, nogil=True, error_model="numpy")


@njit(inline="always", **_JIT)
def _max(a, b):
    """``np.maximum`` for two floats: propagates NaN, returns ``b`` on ties (as numpy does)."""
    return a if (a > b or a != a) else b


@njit(inline="always", **_JIT)
def _min(a, b):
    """``np.minimum`` for two floats: propagates NaN, returns ``b`` on ties (as numpy does)."""
    return a if (a < b or a != a) else b


@njit(**_JIT)
def _fallback_normal(d1x, d1y, d1z, d2x, d2y, d2z, px, py, pz, deg_a, deg_b, par):
    """``_fallback_normals`` of the numpy module for one pair (centre lines touching)."""
    if not (par or deg_a or deg_b):
        # unit (P d1) x d2
        cx = py * d2z - pz * d2y
        cy = pz * d2x - px * d2z
        cz = px * d2y - py * d2x
        nn = math.sqrt(cx * cx + cy * cy + cz * cz)
        return cx / nn, cy / nn, cz / nn
    if deg_a and deg_b:
        ux, uy, uz = 0.0, 0.0, 1.0
    elif deg_a:
        ux, uy, uz = d2x, d2y, d2z
    else:
        ux, uy, uz = d1x, d1y, d1z
    # k = np.argmin(|u|): first minimum; a NaN counts as the minimum (first NaN wins)
    k = 0
    m = abs(ux)
    if m == m:
        v = abs(uy)
        if not (v >= m):
            k = 1
            m = v
        if m == m:
            v = abs(uz)
            if not (v >= m):
                k = 2
    ex = 1.0 if k == 0 else 0.0
    ey = 1.0 if k == 1 else 0.0
    ez = 1.0 if k == 2 else 0.0
    # normalize(u x e_k), written as the general cross product like numpy's _cross
    cx = uy * ez - uz * ey
    cy = uz * ex - ux * ez
    cz = ux * ey - uy * ex
    nn = math.sqrt(cx * cx + cy * cy + cz * cz)
    return cx / nn, cy / nn, cz / nn


@njit(**_JIT)
def segment_distance_pair(a0x, a0y, a0z, a1x, a1y, a1z, b0x, b0y, b0z, b1x, b1y, b1z, r_a, r_b):
    """Distance of ONE capsule pair; see the module docstring for the exact signature.

    Returns ``(d_m, xa_x, xa_y, xa_z, xb_x, xb_y, xb_z, n_x, n_y, n_z, s, t, centre_dist_m)``.
    Every operation mirrors :func:`app.geometry.distance.segment_distances` in the same
    order (3-term dot products are summed ``(x + y) + z`` like ``prod @ ones``), so the
    results are the same doubles.
    """
    d1x = a1x - a0x
    d1y = a1y - a0y
    d1z = a1z - a0z
    d2x = b1x - b0x
    d2y = b1y - b0y
    d2z = b1z - b0z
    rx = a0x - b0x
    ry = a0y - b0y
    rz = a0z - b0z
    aa = d1x * d1x + d1y * d1y + d1z * d1z
    bb = d1x * d2x + d1y * d2y + d1z * d2z
    cc = d1x * rx + d1y * ry + d1z * rz
    ee = d2x * d2x + d2y * d2y + d2z * d2z
    ff = d2x * rx + d2y * ry + d2z * rz

    tol2 = _max(_max(aa, ee) * _REL2, _ABS2)  # squared length / normal tolerance
    deg_a = aa <= tol2
    deg_b = ee <= tol2
    aa_s = _max(aa, tol2)
    ee_s = _max(ee, tol2)

    # P d1 = d1 - (b/e) d2; s = ((P d1).d2 f / e - (P d1).r) / |P d1|^2
    k = bb / ee_s
    px = d1x - d2x * k
    py = d1y - d2y * k
    pz = d1z - d2z * k
    pd0 = px * d2x + py * d2y + pz * d2z
    pd1 = px * rx + py * ry + pz * rz
    den = px * px + py * py + pz * pz
    thr = _PAR2 * aa_s
    par = den <= thr  # sin(angle) <= EPS_PARALLEL
    if par:
        # midpoint of the overlap of [0, 1] with the projections of b0, b1 onto a
        p0 = -cc / aa_s
        p1 = (bb - cc) / aa_s
        s = (_max(_min(p0, p1), 0.0) + _min(_max(p0, p1), 1.0)) * 0.5
    else:
        s = (pd0 * ff / ee_s - pd1) / _max(den, thr)
    s = _min(_max(s, 0.0), 1.0)
    if deg_a:
        s = 0.0

    # t: closest point of segment b to x_a; if clamped (or b is a point), redo s
    t_raw = (bb * s + ff) / ee_s
    t = _min(_max(t_raw, 0.0), 1.0)
    if deg_b:
        t = 0.0
    if t != t_raw or deg_b:
        s = _min(_max((bb * t - cc) / aa_s, 0.0), 1.0)
    if deg_a:
        s = 0.0

    xax = d1x * s + a0x
    xay = d1y * s + a0y
    xaz = d1z * s + a0z
    xbx = d2x * t + b0x
    xby = d2y * t + b0y
    xbz = d2z * t + b0z
    wx = xbx - xax
    wy = xby - xay
    wz = xbz - xaz
    cd2 = wx * wx + wy * wy + wz * wz
    cd = math.sqrt(cd2)
    d_m = cd - r_a - r_b
    if cd2 <= tol2:
        nx, ny, nz = _fallback_normal(d1x, d1y, d1z, d2x, d2y, d2z, px, py, pz, deg_a, deg_b, par)
    else:
        nx = wx / cd
        ny = wy / cd
        nz = wz / cd
    return d_m, xax, xay, xaz, xbx, xby, xbz, nx, ny, nz, s, t, cd


@njit(**_JIT)
def segment_distances_into(a0, a1, r_a, b0, b1, r_b, d_m, x_a, x_b, n_ab, s, t, centre_dist):
    """:func:`segment_distance_pair` for N pairs into preallocated arrays (see module doc)."""
    n = a0.shape[0]
    if (
        a0.shape[1] != 3 or a1.shape[0] != n or a1.shape[1] != 3
        or b0.shape[0] != n or b0.shape[1] != 3 or b1.shape[0] != n or b1.shape[1] != 3
        or r_a.shape[0] != n or r_b.shape[0] != n
    ):
        raise ValueError("segment_distances_into: inputs must be (N, 3) / (N,) with the same N")
    if (
        d_m.shape[0] != n or s.shape[0] != n or t.shape[0] != n or centre_dist.shape[0] != n
        or x_a.shape[0] != n or x_a.shape[1] != 3 or x_b.shape[0] != n or x_b.shape[1] != 3
        or n_ab.shape[0] != n or n_ab.shape[1] != 3
    ):
        raise ValueError("segment_distances_into: outputs must be (N,) / (N, 3) like the inputs")
    for i in range(n):
        (
            d_m[i], x_a[i, 0], x_a[i, 1], x_a[i, 2], x_b[i, 0], x_b[i, 1], x_b[i, 2],
            n_ab[i, 0], n_ab[i, 1], n_ab[i, 2], s[i], t[i], centre_dist[i],
        ) = segment_distance_pair(
            a0[i, 0], a0[i, 1], a0[i, 2], a1[i, 0], a1[i, 1], a1[i, 2],
            b0[i, 0], b0[i, 1], b0[i, 2], b1[i, 0], b1[i, 1], b1[i, 2], r_a[i], r_b[i],
        )


def segment_distances_numba(
    a0: np.ndarray,
    a1: np.ndarray,
    r_a: np.ndarray,
    b0: np.ndarray,
    b1: np.ndarray,
    r_b: np.ndarray,
    out: SegmentDistances | None = None,
) -> SegmentDistances:
    """Drop-in compiled replacement of :func:`app.geometry.distance.segment_distances`.

    Same arguments, result, checks (ParamError on a bad shape or a wrong-sized ``out``)
    and values (bit for bit); see that function for the algorithm and degenerate cases.
    """
    a0 = np.asarray(a0, dtype=float)
    a1 = np.asarray(a1, dtype=float)
    b0 = np.asarray(b0, dtype=float)
    b1 = np.asarray(b1, dtype=float)
    r_a = np.asarray(r_a, dtype=float)
    r_b = np.asarray(r_b, dtype=float)
    n = _check_shapes(a0, a1, r_a, b0, b1, r_b)  # before ascontiguousarray (0-d -> 1-d)
    if out is None:
        out = SegmentDistances.empty(n)
    elif len(out) != n:
        raise ParamError("out", f"holds {len(out)} pairs, expected N = {n}")
    c = np.ascontiguousarray
    segment_distances_into(
        c(a0), c(a1), c(r_a), c(b0), c(b1), c(r_b),
        out.d_m, out.x_a, out.x_b, out.n_ab, out.s, out.t, out.centre_dist_m,
    )
    return out


def warmup() -> None:
    """Compile (or load from cache) the kernels for float64 input, on a 2-pair example."""
    a0 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    a1 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    b0 = np.array([[0.0, 1.0, 0.5], [1.0, 0.0, 0.0]])
    b1 = np.array([[1.0, 1.0, -0.5], [1.0, 1.0, 0.0]])
    r = np.array([0.1, 0.2])
    segment_distances_numba(a0, a1, r, b0, b1, r)
    segment_distance_pair(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.5, 1.0, 1.0, -0.5, 0.1, 0.2)
