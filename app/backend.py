"""Which implementation computes a tick: one enum, chosen once (e.g. by ``ControlTick(backend=...)``).

* ``NUMBA``: the compiled kernels (``_kernels.py`` beside each numpy module; the live loop's default);
* ``NUMPY``: the readable numpy modules, the test oracle of the compiled ones;
* ``COAL``: the numpy path with coal computing the distances (benchmarks only).
"""

from __future__ import annotations

from enum import Enum

from app.errors import ParamError


class Backend(str, Enum):
    NUMBA = "numba"
    NUMPY = "numpy"
    COAL = "coal"

    @classmethod
    def parse(cls, value) -> "Backend":
        """``Backend`` or its name (the CLI's spelling); ParamError otherwise."""
        try:
            return cls(value)
        except ValueError:
            raise ParamError("backend", f"unknown backend {value!r}; choose one of {', '.join(b.value for b in cls)}") from None

    @property
    def compiled(self) -> bool:
        return self is Backend.NUMBA


def require(value) -> Backend:
    """``value`` if it is a Backend, else ParamError (classes take the enum, not a string)."""
    if not isinstance(value, Backend):
        raise ParamError("backend", f"expected an app.backend.Backend, got {value!r}")
    return value
