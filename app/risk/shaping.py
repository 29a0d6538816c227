"""Shaping functions: phi (risk transform, eqs 3-4) and psi (boundary-layer filter, eq 21).

phi presets
-----------
``paper``: phi(r) = r^3 / 3, the paper's §4.1 choice. Note phi(1) = 1/3, which breaks condition
(4) phi(1) = 1; kept because §4's results are produced with it.
``cubic``: phi(r) = r^3, which satisfies every condition of (4) (phi(0) = 0, phi(1) = 1,
bounded derivatives, phi' < eps on [0, delta]).

Both are extended polynomially beyond r = 1 (contact or penetration, d <= 0), so the risk keeps
growing there instead of saturating.

psi presets (eq 21: monotone, continuous, psi(0) = 0, psi(sigma_thre) = 1, 1 above)
-----------
``linear``: psi = sigma / sigma_thre.
``smooth``: psi = 3 x^2 - 2 x^3 with x = sigma / sigma_thre (C^1 at both ends).
Both keep psi(sigma) / sigma bounded as sigma -> 0, so Psi Sigma^-1 in (22) is finite.
"""

from __future__ import annotations

import numpy as np

from app.errors import ParamError

PHI_PRESETS = ("paper", "cubic")
PSI_PRESETS = ("linear", "smooth")
#: the presets' codes in the compiled kernels (app.risk._kernels, app.control._kernels)
PHI_CODES = {name: i for i, name in enumerate(PHI_PRESETS)}
PSI_CODES = {name: i for i, name in enumerate(PSI_PRESETS)}


def phi(r: np.ndarray, preset: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(phi(r), phi'(r), phi''(r))`` elementwise (eqs 3, 10)."""
    r2 = r * r
    if preset == "paper":
        return r2 * r / 3.0, r2, 2.0 * r
    if preset == "cubic":
        return r2 * r, 3.0 * r2, 6.0 * r
    raise ParamError("phi", f"unknown preset {preset!r}; choose one of {', '.join(PHI_PRESETS)}")


def psi(sigma: np.ndarray, sigma_thre: float, preset: str) -> np.ndarray:
    """Diagonal of Psi (eq 21) for singular values ``sigma``."""
    x = np.minimum(sigma / sigma_thre, 1.0)
    if preset == "linear":
        return x
    if preset == "smooth":
        return x * x * (3.0 - 2.0 * x)
    raise ParamError("psi", f"unknown preset {preset!r}; choose one of {', '.join(PSI_PRESETS)}")
