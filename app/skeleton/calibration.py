"""Camera -> robot extrinsics: the 4x4 rigid transform ``T`` with ``p_robot = T @ p_camera``
(homogeneous, metres), its TOML file, and its estimation from point correspondences.

File format (``extrinsics.toml``)::

    [camera_to_robot]
    matrix = [[r00, r01, r02, tx], [r10, r11, r12, ty], [r20, r21, r22, tz], [0.0, 0.0, 0.0, 1.0]]
    rms_residual_m = 0.004   # optional, written by `riskspace calibrate`
    points = 12              # optional

The matrix must be a proper rigid transform: ``R^T R = I`` and ``det R = +1`` within
:data:`RIGID_TOL` (element-wise), last row ``0 0 0 1``, translation within
:data:`MAX_TRANSLATION_M` (a larger one almost always means millimetres). A matrix typed by
hand with 4-5 decimals passes and is re-orthonormalised (nearest rotation, SVD) on load.

Estimation: :func:`calibrate` is the Kabsch / Umeyama least-squares rigid fit *without
scale*, with the SVD from OpenCV (``cv2.SVDecomp``). Why not ``cv2.estimateAffine3D``: it fits
a 12-parameter affine map, so noise is partly absorbed into shear and scale, and projecting
that affine matrix to the nearest rotation afterwards is not the least-squares rigid
solution (and is poorly conditioned with few points); the Kabsch fit is the exact optimum of
``sum ||R p_c + t - p_r||^2`` over rotations, in closed form, needs only 3 non-collinear
points, and cannot return a reflection (the ``det`` correction). Outliers are not rejected
automatically: the per-point residuals are printed so a bad pair can be removed by hand.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import tempfile
import tomllib
from pathlib import Path

import cv2
import numpy as np
import tomli_w

from app.errors import ConfigError, ParamError, RiskspaceError
from app.usage import OneLineParser

RIGID_TOL = 1e-3  # max |R^T R - I| element, |det R - 1|, |last row - (0 0 0 1)|
MAX_TRANSLATION_M = 50.0
MAX_POINT_M = 20.0  # calibration points farther than this are refused (units mistake)
COLLINEAR_RATIO = 1e-2  # 2nd / 1st singular value of the centred points below this: (nearly) collinear
MIN_SPREAD_M = 1e-3  # points all within ~1 mm of each other: degenerate
TABLE = "camera_to_robot"


# --------------------------------------------------------------------------- rigidity
def rigid_problem(T, tol: float = RIGID_TOL) -> str | None:
    """Why ``T`` is not a proper rigid 4x4 transform, or None if it is."""
    try:
        M = np.asarray(T, dtype=float)
    except (TypeError, ValueError):
        return "must be a 4x4 array of numbers"
    if M.shape != (4, 4):
        return f"must be 4x4, got shape {M.shape}"
    if not np.all(np.isfinite(M)):
        return "contains NaN or inf"
    if np.max(np.abs(M[3] - [0.0, 0.0, 0.0, 1.0])) > tol:
        return f"last row must be [0, 0, 0, 1], got {M[3].tolist()}"
    R = M[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > tol:
        return f"rotation block is not orthonormal (max |R^T R - I| = {err:.3g} > {tol:g}; scale or shear?)"
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tol:
        return f"rotation block has det {det:.6g}, must be +1 (a reflection / mirrored axis?)"
    tn = float(np.linalg.norm(M[:3, 3]))
    if tn > MAX_TRANSLATION_M:
        return f"translation is {tn:.6g} m, more than {MAX_TRANSLATION_M:g} m (millimetres instead of metres?)"
    return None


def nearest_rigid(T) -> np.ndarray:
    """``T`` with its rotation block replaced by the nearest rotation (SVD) and an exact last row."""
    M = np.array(T, dtype=float)
    U, _, Vt = np.linalg.svd(M[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    out = np.eye(4)
    out[:3, :3] = U @ D @ Vt
    out[:3, 3] = M[:3, 3]
    return out


def check_rigid(T, field: str = "T_robot_camera") -> np.ndarray:
    """Validated copy of ``T`` (re-orthonormalised); :class:`ParamError` naming ``field`` if not rigid."""
    problem = rigid_problem(T)
    if problem:
        raise ParamError(field, f"not a rigid transform: {problem}")
    return nearest_rigid(T)


# ----------------------------------------------------------------------------- TOML file
def load_extrinsics(path) -> np.ndarray:
    """The 4x4 robot<-camera transform from ``[camera_to_robot] matrix`` in a TOML file."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: extrinsics file not found (create it with `riskspace calibrate`)") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    table = doc.get(TABLE)
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: missing table [{TABLE}] (valid tables: [{TABLE}])")
    if "matrix" not in table:
        raise ConfigError(f"{path}: [{TABLE}] has no 'matrix' (4 rows of 4 numbers)")
    m = table["matrix"]
    if (
        not isinstance(m, list)
        or len(m) != 4
        or not all(isinstance(r, list) and len(r) == 4 for r in m)
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for r in m for v in r)
    ):
        raise ConfigError(f"{path}: [{TABLE}] matrix must be 4 rows of 4 numbers")
    problem = rigid_problem(m)
    if problem:
        raise ConfigError(f"{path}: [{TABLE}] matrix is not a rigid transform: {problem}")
    return nearest_rigid(m)


def save_extrinsics(path, T, residual_m: float | None = None, points: int | None = None) -> None:
    """Write ``T`` (validated rigid) to ``path`` as TOML, atomically (temp file + rename)."""
    T = check_rigid(T, "T")
    table: dict = {"matrix": [[float(v) for v in row] for row in T]}
    if residual_m is not None:
        if not (isinstance(residual_m, (int, float)) and math.isfinite(residual_m) and residual_m >= 0):
            raise ParamError("residual_m", f"must be a finite number >= 0, got {residual_m!r}")
        table["rms_residual_m"] = float(residual_m)
    if points is not None:
        table["points"] = int(points)
    text = "# robot <- camera rigid transform: p_robot = matrix @ [p_camera; 1]  (metres)\n" + tomli_w.dumps({TABLE: table})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


# ---------------------------------------------------------------------------- estimation
def _points(p, field: str) -> np.ndarray:
    try:
        a = np.asarray(p, dtype=float)
    except (TypeError, ValueError):
        raise ParamError(field, "must be an (N, 3) array of numbers") from None
    if a.ndim != 2 or a.shape[1] != 3:
        raise ParamError(field, f"must have shape (N, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = int(np.argwhere(~np.all(np.isfinite(a), axis=1))[0, 0])
        raise ParamError(field, f"point {bad} contains NaN or inf")
    if a.size and np.max(np.abs(a)) > MAX_POINT_M:
        raise ParamError(field, f"a coordinate exceeds {MAX_POINT_M:g} m (points must be in metres)")
    return a


def _check_spread(c: np.ndarray, field: str) -> None:
    s = np.linalg.svd(c - c.mean(axis=0), compute_uv=False)
    if s[0] < MIN_SPREAD_M:
        raise ParamError(field, "all points coincide (need >= 3 non-collinear points)")
    if s[1] < COLLINEAR_RATIO * s[0]:
        raise ParamError(field, "points are collinear (need >= 3 non-collinear points; spread them out)")


def calibrate(points_camera, points_robot) -> tuple[np.ndarray, float, np.ndarray]:
    """Least-squares rigid ``T`` (4x4, robot <- camera) from N >= 3 non-collinear pairs [m].

    Returns ``(T, rms_residual_m, per_point_residual_m (N,))`` where the residual of pair i is
    ``||R p_c,i + t - p_r,i||``. Raises :class:`ParamError` for < 3 pairs, mismatched shapes,
    NaN / inf, or collinear / coincident points."""
    pc = _points(points_camera, "points_camera")
    pr = _points(points_robot, "points_robot")
    if pc.shape[0] != pr.shape[0]:
        raise ParamError("points_robot", f"has {pr.shape[0]} points but points_camera has {pc.shape[0]}")
    if pc.shape[0] < 3:
        raise ParamError("points_camera", f"need at least 3 point pairs, got {pc.shape[0]}")
    _check_spread(pc, "points_camera")
    _check_spread(pr, "points_robot")

    mc, mr = pc.mean(axis=0), pr.mean(axis=0)
    H = (pc - mc).T @ (pr - mr)  # 3x3 cross-covariance; H = U S V^T -> R = V diag(1, 1, d) U^T
    _, U, Vt = cv2.SVDecomp(H)
    V = Vt.T
    d = 1.0 if np.linalg.det(V @ U.T) >= 0 else -1.0
    R = V @ np.diag([1.0, 1.0, d]) @ U.T
    t = mr - R @ mc
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    res = np.linalg.norm(pc @ R.T + t - pr, axis=1)
    return T, float(np.sqrt(np.mean(res**2))), res


# ----------------------------------------------------------------------------- points I/O
UNIT_SCALE = {"m": 1.0, "mm": 1e-3}


def load_points(path) -> tuple[np.ndarray, np.ndarray]:
    """``(points_camera, points_robot)`` as given in the file (no unit conversion): a CSV with
    rows ``xc,yc,zc,xr,yr,zr`` (a header line, blank lines and ``#`` comments allowed), or a
    TOML file with ``[[pair]] camera = [x, y, z]  robot = [x, y, z]``."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: points file not found")
    if path.suffix.lower() == ".toml":
        return _load_points_toml(path)
    return _load_points_csv(path)


def _load_points_csv(path: Path):
    rows_c, rows_r = [], []
    try:
        with open(path, newline="", encoding="utf-8") as f:
            lines = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    header_seen = False
    for lineno, row in enumerate(lines, 1):
        cells = [c.strip() for c in row]
        if not cells or all(not c for c in cells) or cells[0].startswith("#"):
            continue
        try:
            vals = [float(c) for c in cells]
        except ValueError:
            if not header_seen and not rows_c:
                header_seen = True  # the header line
                continue
            raise ConfigError(f"{path}:{lineno}: expected 6 numbers xc,yc,zc,xr,yr,zr, got {row!r}") from None
        if len(vals) != 6:
            raise ConfigError(f"{path}:{lineno}: expected 6 columns xc,yc,zc,xr,yr,zr, got {len(vals)}")
        rows_c.append(vals[:3])
        rows_r.append(vals[3:])
    if not rows_c:
        raise ConfigError(f"{path}: no point rows (expected lines xc,yc,zc,xr,yr,zr)")
    return np.array(rows_c), np.array(rows_r)


def _load_points_toml(path: Path):
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read TOML: {exc}") from None
    pairs = doc.get("pair")
    if not isinstance(pairs, list) or not pairs:
        raise ConfigError(f"{path}: expected [[pair]] tables with camera = [x, y, z] and robot = [x, y, z]")
    cam, rob = [], []
    for i, p in enumerate(pairs):
        for key, out in (("camera", cam), ("robot", rob)):
            v = p.get(key) if isinstance(p, dict) else None
            if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                raise ConfigError(f"{path}: pair {i + 1}: {key} must be [x, y, z] (3 numbers), got {v!r}")
            out.append([float(x) for x in v])
    return np.array(cam), np.array(rob)


# ------------------------------------------------------------------------------------ CLI
def build_calibrate_parser(prog: str = "riskspace calibrate") -> argparse.ArgumentParser:
    ap = OneLineParser(  # a usage error is one line (app.usage)
        prog=prog,
        description=(
            "Estimate the camera -> robot extrinsics (a rigid 4x4 transform, p_robot = T p_camera) "
            "from >= 3 non-collinear point pairs, each a point measured both by the Kinect (camera "
            "frame) and by the robot (e.g. the tool tip touching a marker). Least-squares rigid fit "
            "(Kabsch, no scale); prints the RMS and per-point residuals and writes the TOML file "
            "that the human model loads."
        ),
    )
    ap.add_argument(
        "--points",
        required=True,
        metavar="FILE",
        help="point pairs: FILE.csv with a header and rows xc,yc,zc,xr,yr,zr, or FILE.toml with "
        "[[pair]] tables: camera = [x, y, z], robot = [x, y, z]",
    )
    ap.add_argument("--out", required=True, metavar="FILE", help="extrinsics TOML to write ([camera_to_robot] matrix = ...)")
    ap.add_argument("--camera-units", choices=tuple(UNIT_SCALE), default="m", help="units of the camera points (default m)")
    ap.add_argument("--robot-units", choices=tuple(UNIT_SCALE), default="m", help="units of the robot points (default m)")
    ap.add_argument(
        "--max-rms-m",
        type=float,
        default=None,
        metavar="M",
        help="fail (exit 1, nothing written) if the RMS residual exceeds M metres (default: no limit)",
    )
    return ap


def calibrate_main(argv: list[str]) -> int:
    """``riskspace calibrate`` (``argv`` = the arguments after ``calibrate``). 0 on success,
    1 if the residual is over ``--max-rms-m``, 2 on bad input."""
    ap = build_calibrate_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2), already printed
        return int(exc.code or 0)
    if args.max_rms_m is not None and not (math.isfinite(args.max_rms_m) and args.max_rms_m > 0):
        print(f"riskspace calibrate: --max-rms-m must be a positive number of metres, got {args.max_rms_m}", file=sys.stderr)
        return 2
    try:
        pc, pr = load_points(args.points)
        pc = pc * UNIT_SCALE[args.camera_units]
        pr = pr * UNIT_SCALE[args.robot_units]
        T, rms, res = calibrate(pc, pr)
        print(f"calibrated from {len(res)} point pairs: RMS residual {rms * 1e3:.2f} mm, max {res.max() * 1e3:.2f} mm (pair {int(res.argmax()) + 1})")
        for i, r in enumerate(res, 1):
            print(f"  pair {i:3d}: {r * 1e3:8.2f} mm")
        if args.max_rms_m is not None and rms > args.max_rms_m:
            print(
                f"riskspace calibrate: RMS residual {rms:.4f} m exceeds --max-rms-m {args.max_rms_m:g}; {args.out} not written",
                file=sys.stderr,
            )
            return 1
        save_extrinsics(args.out, T, residual_m=rms, points=len(res))
    except (RiskspaceError, OSError) as exc:
        print(f"riskspace calibrate: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0
