"""The valid ranges of the physical parameters: one table for the parameter dataclasses
(app.control.impedance.VICParams, app.risk.space.RiskParams, app.control.ssm.SSMParams) and for
the tunables table (app.runtime.params.SPECS), so no range is stated twice.

Each :class:`Range` has two intervals:

* ``lo, hi``: what the model accepts (the dataclasses' check; the paper's simulations and the tests
  use values outside the live range, e.g. ``qd_thre = 1e4`` rad/s in sim2, ``sigma_thre = 1e-9``);
* ``tune``: the narrower interval an operator may set at run time (API, UI, ``--set``), in
  ``tune_unit`` (the unit the tunable is spelled in; ``dbar_J`` is tuned in degrees).

This module sits below app.control, app.risk and app.runtime and imports nothing of theirs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from app.errors import ParamError


@dataclass(frozen=True)
class Range:
    lo: float
    hi: float
    unit: str
    tune: tuple[float, float]
    tune_unit: str | None = None  # None: same as ``unit``

    def __post_init__(self):
        t_lo, t_hi = self.tune
        if not (self.lo <= self.hi and t_lo <= t_hi):
            raise ValueError(f"empty range {self}")

    @property
    def tune_lo(self) -> float:
        return self.tune[0]

    @property
    def tune_hi(self) -> float:
        return self.tune[1]

    def check(self, field: str, value) -> None:
        """ParamError(field) unless ``value`` is a finite number (not a bool) in ``[lo, hi]``."""
        ok = (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
              and self.lo <= value <= self.hi)
        if not ok:
            raise ParamError(field, f"must be a number in [{self.lo:g}, {self.hi:g}], got {value!r}")


#: by the name the parameter dataclass gives the field
RANGES: dict[str, Range] = {
    # the law (app.control.impedance.VICParams)
    "k_r": Range(1e-6, 1e9, "1/s^2", tune=(1.0, 1e6)),
    "b_r": Range(1e-6, 1e6, "1/s", tune=(0.1, 1e4)),
    "sigma_thre": Range(1e-9, 10.0, "", tune=(1e-6, 1.0)),
    "qd_thre_rad_s": Range(1e-3, 1e4, "rad/s", tune=(0.1, 100.0)),
    # the risk space (app.risk.space.RiskParams)
    "dbar_C_m": Range(1e-3, 2.0, "m", tune=(0.02, 1.0)),
    "dbar_self_m": Range(1e-3, 0.5, "m", tune=(0.005, 0.3)),
    "dbar_J_rad": Range(1e-3, 1.5, "rad", tune=(0.5, 60.0), tune_unit="deg"),
    # speed and separation monitoring (app.control.ssm.SSMParams)
    "reaction_s": Range(0.0, 2.0, "s", tune=(0.0, 2.0)),
    "uncertainty_m": Range(0.0, 1.0, "m", tune=(0.0, 1.0)),
    "band_m": Range(1e-3, 2.0, "m", tune=(0.001, 2.0)),
}


def check(obj, names, prefix: str = "") -> None:
    """Check the fields ``names`` of ``obj`` against RANGES (errors name ``prefix + name``)."""
    for name in names:
        RANGES[name].check(prefix + name, getattr(obj, name))
