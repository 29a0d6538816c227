"""The sweep's grid: axes ``NAME=v1,v2,...`` over the tunable parameters (app.runtime.params.SPECS).

Every value goes through the parameters' one validation path (:func:`~app.runtime.params.validate_one`),
and every grid point through :func:`~app.runtime.params.apply_changes` (the cross-checks of the
risk, law and SSM settings), before any replay starts: a bad grid is a one-line error, exit 2.
Points are the Cartesian product in the order the axes were given, the last axis fastest, so the
row order of a sweep is a function of its command line only.
"""

from __future__ import annotations

import itertools

from app.errors import ParamError
from app.runtime import params as P


def parse_grid(items: list[str], controllers: str | None = None) -> dict[str, list]:
    """``["k_r=100,400", "sigma_thre=0.01,0.05"]`` (+ ``controllers="vic,tj"``) -> ordered axes."""
    axes: dict[str, list] = {}
    for item in items or []:
        if "=" not in item:
            raise ParamError(item, "expected --grid NAME=v1,v2,...")
        name, values = (s.strip() for s in item.split("=", 1))
        if name not in P.SPECS:
            raise ParamError(name, f"unknown parameter; known: {', '.join(P.SPECS)}")
        if name in axes:
            raise ParamError(name, "given twice: put all its values in one --grid")
        raw = [v.strip() for v in values.split(",") if v.strip()]
        if not raw:
            raise ParamError(name, "no values: expected --grid NAME=v1,v2,...")
        axes[name] = _unique(name, [P.validate_one(name, v) for v in raw])
    if controllers:
        if "controller" in axes:
            raise ParamError("controller", "given by --grid and --controllers: use one")
        axes["controller"] = _unique("controller", [P.validate_one("controller", c.strip()) for c in controllers.split(",") if c.strip()])
    return axes


def _unique(name: str, values: list) -> list:
    if len(set(values)) != len(values):
        raise ParamError(name, f"a value is repeated in {values}")
    return values


def grid_points(axes: dict[str, list]) -> list[dict]:
    """Every combination (one ``{}`` for an empty grid: the recordings as recorded), each checked
    as a whole against the defaults (e.g. a b_r the law refuses with that k_r)."""
    names = list(axes)
    points = [dict(zip(names, combo)) for combo in itertools.product(*(axes[n] for n in names))]
    for p in points:
        P.apply_changes(P.defaults(), p)
    return points


def point_label(point: dict) -> str:
    return ",".join(f"{k}={v}" for k, v in point.items()) or "(as recorded)"
