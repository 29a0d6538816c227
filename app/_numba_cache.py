"""Keep numba's on-disk cache consistent with the source.

numba's ``cache=True`` keys a cached function on its own file only; a compiled function that
calls a kernel from another file (the fused tick does) would silently keep stale machine code
after that file changes, and a module-level constant a kernel imports from its numpy oracle
(SIGMA_FLOOR, PHI_CODES, ...) is frozen into the machine code. We therefore point
``NUMBA_CACHE_DIR`` at a directory named after a hash of every kernel source, found by
:func:`kernel_sources`: each ``**/_kernels.py``, any other module under ``app/`` that defines
compiled code (``@njit``), and the ``app`` modules those import from. Any edit there starts a
fresh cache. Set ``NUMBA_CACHE_DIR`` yourself to override.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent


_IMPORT = re.compile(
    r"^[ \t]*(?:from[ \t]+(app(?:\.\w+)*)[ \t]+import[ \t]+(?:\(([^)]*)\)|([\w \t,]+))|import[ \t]+(app(?:\.\w+)+))", re.M)
_NJIT = re.compile(r"^[ \t]*@njit\b", re.M)


def _app_imports(text: str) -> set[Path]:
    """The ``app`` modules a source imports (``from app.x import y`` / ``import app.x``)."""
    names = set()
    for mod, grouped, what, plain in _IMPORT.findall(text):
        if plain:
            names.add(plain)
            continue
        names.add(mod)
        names.update(f"{mod}.{w.split()[0]}" for w in (grouped or what).split(",") if w.strip())  # from app import ranges
    out = set()
    for name in names:
        base = ROOT.joinpath(*name.split(".")[1:])
        for cand in (base.with_suffix(".py"), base / "__init__.py"):
            if cand.is_file():
                out.add(cand)
    return out


def kernel_sources(root: Path = ROOT) -> list[Path]:
    """Every file whose change must invalidate the compiled kernels, sorted: each
    ``**/_kernels.py``, every other module with an ``@njit`` line, and their ``app`` imports."""
    deps = set()
    for path in root.rglob("*.py"):
        try:
            text = path.read_text()
        except OSError:
            continue
        if path.name == "_kernels.py" or _NJIT.search(text):
            deps.add(path)
            deps |= _app_imports(text)
    return sorted(deps)


def configure() -> None:
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    h = hashlib.sha256()
    for path in kernel_sources():
        h.update(str(path.relative_to(ROOT)).encode())
        try:
            h.update(path.read_bytes())
        except OSError:
            pass
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "riskspace" / "numba"
    os.environ["NUMBA_CACHE_DIR"] = str(base / h.hexdigest()[:16])
