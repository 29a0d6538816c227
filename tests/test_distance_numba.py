"""Tests of app.geometry._kernels: the compiled path against the numpy oracle
(app.geometry.distance.segment_distances) and against coal.

Tolerances:

* numba vs numpy, 1e-12 (absolute on s, t, n_ab; times max(1, |coordinates|) on d_m, x_a,
  x_b, centre_dist_m).  The kernel repeats the numpy operation sequence, so the observed
  max difference is exactly 0 on every class below (bit-identical; only the sign of a
  zero could differ, which ``==`` ignores) -- ``test_bit_identical_to_numpy`` pins that.
* distance vs coal, 1e-9 m (as test_geometry.py; observed 3.8e-15 m on these inputs,
  nearly parallel pairs excluded, where coal itself is off, see test_geometry.py).
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest
from numba import njit

from app.errors import ParamError
from app.geometry import distance as distance_np
from app.geometry.coal_reference import coal_capsule_distances
from app.geometry.distance import SegmentDistances, segment_distances
from app.geometry._kernels import (
    segment_distance_pair,
    segment_distances_into,
    segment_distances_numba,
    warmup,
)

try:  # pytest's default (prepend) import mode puts tests/ on sys.path
    from test_geometry import (
        _general_pairs, _known_interior_pairs, _parallel_pairs, _perp_units, _radii,
        _random_units, _unit,
    )
except ImportError:  # pragma: no cover - e.g. --import-mode=importlib with PYTHONPATH=.
    from tests.test_geometry import (
        _general_pairs, _known_interior_pairs, _parallel_pairs, _perp_units, _radii,
        _random_units, _unit,
    )

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

TOL_NUMPY = 1e-12
TOL_COAL_M = 1e-9
FIELDS = ("d_m", "x_a", "x_b", "n_ab", "s", "t", "centre_dist_m")
LENGTH_FIELDS = ("d_m", "x_a", "x_b", "centre_dist_m")


# ----------------------------------------------------------------------------- inputs
def _collinear(rng, n):
    """Segments on one line: overlapping, disjoint, identical, identical reversed."""
    u = _random_units(rng, n)
    c = rng.uniform(-1, 1, (n, 3))
    a0, a1 = c, c + rng.uniform(0.1, 1.0, n)[:, None] * u
    t0 = rng.uniform(-2.0, 2.0, n)
    b0 = c + t0[:, None] * u
    b1 = c + (t0 + rng.choice([-1, 1], n) * rng.uniform(0.1, 1.0, n))[:, None] * u
    q = n // 8
    b0[:q], b1[:q] = a0[:q], a1[:q]
    b0[q:2 * q], b1[q:2 * q] = a1[q:2 * q], a0[q:2 * q]
    r_a, r_b = _radii(rng, n)
    return a0, a1, r_a, b0, b1, r_b


def _crossing(rng, n):
    """Centre lines through a common point (cd ~ 0: normal fallback), plus exact crossings."""
    u, v = _random_units(rng, n), _random_units(rng, n)
    x = rng.uniform(-1, 1, (n, 3))
    a0 = x - rng.uniform(0.05, 1, n)[:, None] * u
    a1 = x + rng.uniform(0.05, 1, n)[:, None] * u
    b0 = x - rng.uniform(0.05, 1, n)[:, None] * v
    b1 = x + rng.uniform(0.05, 1, n)[:, None] * v
    # exact crossings of axis-aligned segments at grid points
    k = n // 4
    e = np.eye(3)
    i = rng.integers(0, 3, k)
    j = (i + rng.integers(1, 3, k)) % 3  # another axis
    p = rng.integers(-2, 3, (k, 3)).astype(float)
    a0[:k], a1[:k] = p - e[i], p + e[i]
    b0[:k], b1[:k] = p - 2 * e[j], p + e[j]
    r_a, r_b = _radii(rng, n)
    return a0, a1, r_a, b0, b1, r_b


def _zero_length(rng, n):
    """Points on either or both sides, tiny non-zero lengths, coincident / on-axis spheres."""
    a0, a1, r_a, b0, b1, r_b = _general_pairs(rng, n)
    q = n // 8
    a1[:q] = a0[:q]  # sphere - capsule
    b1[q:2 * q] = b0[q:2 * q]  # capsule - sphere
    a1[2 * q:3 * q] = a0[2 * q:3 * q]  # sphere - sphere
    b1[2 * q:3 * q] = b0[2 * q:3 * q]
    a1[3 * q:4 * q] = a0[3 * q:4 * q] + 1e-14 * _random_units(rng, q)  # relatively degenerate
    b1[4 * q:5 * q] = b0[4 * q:5 * q] + 3e-15 * _random_units(rng, q)
    # both tiny (not degenerate relative to each other)
    a1[5 * q:6 * q] = a0[5 * q:6 * q] + 2e-15 * _random_units(rng, q)
    b1[5 * q:6 * q] = b0[5 * q:6 * q] + 3e-15 * _random_units(rng, q)
    # coincident spheres, and a sphere centred on the other centre line (both orders)
    a1[6 * q:6 * q + 20] = a0[6 * q:6 * q + 20]
    b0[6 * q:6 * q + 20] = b1[6 * q:6 * q + 20] = a0[6 * q:6 * q + 20]
    m = slice(6 * q + 20, 7 * q)
    b0[m] = b1[m] = a0[m] + rng.uniform(0, 1, (7 * q - 6 * q - 20, 1)) * (a1[m] - a0[m])
    m2 = slice(7 * q, 8 * q)
    a0[m2] = a1[m2] = b0[m2] + rng.uniform(0, 1, (q, 1)) * (b1[m2] - b0[m2])
    return a0, a1, r_a, b0, b1, r_b


def _nearly_parallel(rng, n, lo=-15.0, hi=-3.0):
    """sin(angle) = 10**U(lo, hi); centre lines crossing (gap 0) or at a small gap."""
    u = _random_units(rng, n)
    ang = 10.0 ** rng.uniform(lo, hi, n)
    v = _unit(u * np.cos(ang)[:, None] + _perp_units(rng, u) * np.sin(ang)[:, None])
    c = rng.uniform(-1, 1, (n, 3))
    la, lb = rng.uniform(0.1, 1, n), rng.uniform(0.1, 1, n)
    pos = rng.uniform(-1.5, 1.5, n)
    gap = np.where(rng.uniform(size=n) < 0.5, 0.0, rng.uniform(0, 0.1, n))
    g = gap[:, None] * _unit(np.cross(u, v))
    a0, a1 = c - 0.5 * la[:, None] * u, c + 0.5 * la[:, None] * u
    b0 = c + g + ((pos - 0.5) * lb)[:, None] * v
    b1 = c + g + ((pos + 0.5) * lb)[:, None] * v
    r_a, r_b = _radii(rng, n)
    return a0, a1, r_a, b0, b1, r_b


def _grid(rng, n):
    """Coordinates in {-1, -0.5, 0, 0.5, 1}: exact parallels, touches, points, argmin ties."""
    a0, a1, b0, b1 = (rng.integers(-2, 3, (n, 3)) * 0.5 for _ in range(4))
    r_a, r_b = _radii(rng, n)
    return a0, a1, r_a, b0, b1, r_b


def _scaled(rng, n, scale, offset=0.0):
    a0, a1, r_a, b0, b1, r_b = _general_pairs(rng, n)
    o = offset * _random_units(rng, n)
    return (a0 * scale + o, a1 * scale + o, r_a * scale, b0 * scale + o, b1 * scale + o,
            r_b * scale)


def _touch(rng, n, kind):
    r_a, r_b = _radii(rng, n)
    cdist = r_a + r_b if kind == "touching" else (r_a + r_b) * rng.uniform(0.0, 0.999, n)
    a0, a1, b0, b1, *_ = _known_interior_pairs(rng, n, cdist)
    return a0, a1, r_a, b0, b1, r_b


@functools.cache
def _cases():
    rng = np.random.default_rng(20240601)
    return {
        "random": _general_pairs(rng, 3000),
        "random_box10": _general_pairs(rng, 500, box=10.0),
        "parallel": _parallel_pairs(rng, 800, anti=False),
        "antiparallel": _parallel_pairs(rng, 800, anti=True),
        "collinear": _collinear(rng, 400),
        "crossing": _crossing(rng, 800),
        "zero_length": _zero_length(rng, 1200),
        "touching": _touch(rng, 500, "touching"),
        "penetrating": _touch(rng, 500, "penetrating"),
        "nearly_parallel": _nearly_parallel(rng, 1500),
        "parallel_threshold": _nearly_parallel(rng, 800, -13.0, -11.0),  # sin ~ EPS_PARALLEL
        "grid": _grid(rng, 3000),
        "tiny_1e-9": _scaled(rng, 300, 1e-9),
        "tiny_1e-15": _scaled(rng, 300, 1e-15),
        "tiny_1e-16": _scaled(rng, 300, 1e-16),
        "tiny_1e-100": _scaled(rng, 200, 1e-100),
        "large_1e6": _scaled(rng, 300, 1e6),
        "offset_1e6": _scaled(rng, 300, 1.0, offset=1e6),
        "large_1e60": _scaled(rng, 200, 1e60),  # numpy itself overflows above ~1e75
    }


def _scale(args):
    a0, a1, _, b0, b1, _ = args
    return np.maximum(1.0, np.max(np.abs(np.hstack([a0, a1, b0, b1])), axis=1))


def _max_diff(ref, got, args):
    """Max |numba - numpy| per field, length fields divided by max(1, |coordinates|)."""
    sc = _scale(args)
    out = {}
    for f in FIELDS:
        diff = np.abs(getattr(got, f) - getattr(ref, f))
        if diff.ndim == 2:
            diff = diff.max(axis=1)
        out[f] = float(np.max(diff / sc if f in LENGTH_FIELDS else diff, initial=0.0))
    return out


# ----------------------------------------------------------------------------- vs numpy
@pytest.fixture(scope="module", autouse=True)
def _compiled():
    warmup()


@pytest.mark.parametrize("name", list(_cases()))
def test_matches_numpy_oracle_and_finite(name):
    args = _cases()[name]
    ref = segment_distances(*args)
    got = segment_distances_numba(*args)
    for f in FIELDS:
        assert np.all(np.isfinite(getattr(got, f))), (name, f)
    # observed: 0.0 for every field and every class (bit-identical)
    diff = _max_diff(ref, got, args)
    assert max(diff.values()) <= TOL_NUMPY, (name, diff)
    np.testing.assert_allclose(np.linalg.norm(got.n_ab, axis=1), 1.0, rtol=0, atol=1e-12)
    assert np.all((got.s >= 0) & (got.s <= 1) & (got.t >= 0) & (got.t <= 1))


def test_bit_identical_to_numpy():
    """Stronger than the brief's 1e-12: the same doubles (== ignores the sign of zero)."""
    for name, args in _cases().items():
        ref = segment_distances(*args)
        got = segment_distances_numba(*args)
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(got, f), getattr(ref, f), err_msg=f"{name}.{f}")


def test_degenerate_classes_are_exercised():
    """The inputs above really reach the parallel, zero-length and fallback-normal branches."""
    c = _cases()
    z = segment_distances_numba(*c["zero_length"])
    assert np.sum(z.s == 0.0) > 300 and np.sum(z.t == 0.0) > 300
    x = segment_distances_numba(*c["crossing"])
    assert np.sum(x.centre_dist_m <= 1e-12) > 300  # normal fallback
    g = segment_distances_numba(*c["grid"])
    assert np.sum(g.centre_dist_m == 0.0) > 100
    a0, a1, _, b0, b1, _ = c["parallel_threshold"]
    sin = np.linalg.norm(np.cross(_unit(a1 - a0), _unit(b1 - b0)), axis=1)
    eps = distance_np.EPS_PARALLEL
    assert np.sum(sin <= eps) > 100 and np.sum(sin > eps) > 100


def test_exact_degenerate_choices():
    """The documented deterministic choices (as in test_geometry.py), through numba."""
    def one(a0, a1, b0, b1, r_a=0.1, r_b=0.2):
        f = lambda v: np.array([v], dtype=float)  # noqa: E731
        return segment_distances_numba(f(a0), f(a1), f([r_a])[0], f(b0), f(b1), f([r_b])[0])

    res = one([-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0])
    np.testing.assert_array_equal(res.n_ab[0], [0, 0, 1])
    assert (res.s[0], res.t[0], res.centre_dist_m[0]) == (0.5, 0.5, 0.0)
    res = one([0, 0, 0], [1, 0, 0], [0.5, 0, 0], [0.5, 0, 0])
    np.testing.assert_array_equal(res.n_ab[0], [0, 0, 1])
    assert (res.s[0], res.t[0]) == (0.5, 0.0)
    res = one([0.5, 0, 0], [0.5, 0, 0], [0, 0, 0], [1, 0, 0])
    np.testing.assert_array_equal(res.n_ab[0], [0, 0, 1])
    res = one([1, 2, 3], [1, 2, 3], [1, 2, 3], [1, 2, 3])
    np.testing.assert_array_equal(res.n_ab[0], [0, 1, 0])
    res = one([0, 0, 0], [0, 0, 2], [0, 0, 1], [0, 0, 3])
    np.testing.assert_array_equal(res.n_ab[0], [0, 1, 0])
    assert res.s[0] == 0.75


def test_nan_and_inf_input_like_numpy():
    rng = np.random.default_rng(41)
    a0, a1, r_a, b0, b1, r_b = (x.copy() for x in _general_pairs(rng, 600))
    for arr in (a0, a1, b0, b1, r_a, r_b):
        flat = arr.reshape(-1)
        idx = rng.choice(flat.size, 12, replace=False)
        flat[idx] = rng.choice([np.nan, np.inf, -np.inf], 12)
    args = (a0, a1, r_a, b0, b1, r_b)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ref = segment_distances(*args)
    got = segment_distances_numba(*args)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(got, f), getattr(ref, f), err_msg=f)
    assert np.isnan(got.d_m).sum() > 50


# ----------------------------------------------------------------------------- vs coal
def test_distances_match_coal():
    c = _cases()
    names = ("random", "parallel", "antiparallel", "collinear", "zero_length", "penetrating")
    args = tuple(np.concatenate(x) for x in zip(*(c[k] for k in names)))
    args = tuple(a[::2] for a in args)  # ~3300 pairs keep the test fast
    got = segment_distances_numba(*args)
    d_c, _, _ = coal_capsule_distances(*args)
    # observed max |d_numba - d_coal|: 3.8e-15 m
    assert np.max(np.abs(got.d_m - d_c)) <= TOL_COAL_M
    assert got.d_m.shape[0] > 3000


# ----------------------------------------------------------------------------- njit API
@njit(cache=False)
def _pairs_via_scalar_kernel(a0, a1, r_a, b0, b1, r_b, out):
    for i in range(a0.shape[0]):
        res = segment_distance_pair(
            a0[i, 0], a0[i, 1], a0[i, 2], a1[i, 0], a1[i, 1], a1[i, 2],
            b0[i, 0], b0[i, 1], b0[i, 2], b1[i, 0], b1[i, 1], b1[i, 2], r_a[i], r_b[i],
        )
        for k in range(13):
            out[i, k] = res[k]


def test_scalar_kernel_callable_from_njit_and_python():
    args = _cases()["zero_length"]
    ref = segment_distances(*args)
    out = np.empty((args[0].shape[0], 13))
    _pairs_via_scalar_kernel(*args, out)
    packed = np.column_stack(
        [ref.d_m, ref.x_a, ref.x_b, ref.n_ab, ref.s, ref.t, ref.centre_dist_m]
    )
    np.testing.assert_array_equal(out, packed)
    a0, a1, r_a, b0, b1, r_b = args
    one = segment_distance_pair(*a0[5], *a1[5], *b0[5], *b1[5], r_a[5], r_b[5])
    assert isinstance(one, tuple) and len(one) == 13
    np.testing.assert_array_equal(one, packed[5])


def test_into_preallocated_and_shape_errors():
    rng = np.random.default_rng(31)
    args = _general_pairs(rng, 130)
    ref = segment_distances(*args)
    buf = SegmentDistances.empty(130)
    segment_distances_into(*args, buf.d_m, buf.x_a, buf.x_b, buf.n_ab, buf.s, buf.t,
                           buf.centre_dist_m)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(buf, f), getattr(ref, f))
    with pytest.raises(ValueError):
        segment_distances_into(*args, buf.d_m[:-1], buf.x_a, buf.x_b, buf.n_ab, buf.s, buf.t,
                               buf.centre_dist_m)
    a0, a1, r_a, b0, b1, r_b = args
    with pytest.raises(ValueError):
        segment_distances_into(a0, a1, r_a[:5], b0, b1, r_b, buf.d_m, buf.x_a, buf.x_b,
                               buf.n_ab, buf.s, buf.t, buf.centre_dist_m)


def test_wrapper_api_like_numpy():
    rng = np.random.default_rng(31)
    args = _general_pairs(rng, 130)
    ref = segment_distances(*args)
    buf = SegmentDistances.empty(130)
    got = segment_distances_numba(*args, out=buf)
    assert got is buf
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(got, f), getattr(ref, f))
    # non-contiguous / list input gives the same numbers
    a0, a1, r_a, b0, b1, r_b = args
    fort = segment_distances_numba(np.asfortranarray(a0), a1.tolist(), r_a, b0,
                                   np.hstack([b1, b1])[:, :3], r_b)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(fort, f), getattr(ref, f))
    # the same errors as the numpy version
    with pytest.raises(ParamError, match="out"):
        segment_distances_numba(*args, out=SegmentDistances.empty(129))
    with pytest.raises(ParamError, match="b1"):
        segment_distances_numba(a0, a1, r_a, b0, b1[:, :2], r_b)
    with pytest.raises(ParamError, match="r_a"):
        segment_distances_numba(a0, a1, r_a[:5], b0, b1, r_b)
    for fn in (segment_distances, segment_distances_numba):  # 0-d radius with N = 1
        with pytest.raises(ParamError, match="r_a"):
            fn(a0[:1], a1[:1], 0.1, b0[:1], b1[:1], r_b[:1])
    e3, e = np.empty((0, 3)), np.empty(0)
    assert len(segment_distances_numba(e3, e3, e, e3, e3, e)) == 0


def test_mirrors_every_tolerance_of_the_numpy_module():
    """If distance.py gains a tolerance, this kernel must be updated to use it too."""
    names = {k for k in vars(distance_np) if k.startswith("EPS_")}
    assert names == {"EPS_LENGTH_REL", "EPS_LENGTH_ABS_M", "EPS_PARALLEL"}
