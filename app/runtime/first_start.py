"""First start: compile the loop's numba kernels up front, saying so, with progress.

The first run of an installation (or after a kernel source changed, :mod:`app._numba_cache`)
compiles the kernels, ~20 s; every later start loads them from numba's cache in about a second.
:func:`ensure_kernels` runs the engine's own warm-up (:meth:`app.runtime.engine.Engine.warmup`)
once in this process with a notice and a progress bar on stderr, then leaves a marker in the
cache directory listing the index files numba wrote; while the marker's files are all there it
prints nothing. The bar counts numba's index files (``*.nbi``) of this installation's kernel
folders, so it moves whichever process compiles.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
import threading
from pathlib import Path

from app._numba_cache import ROOT, kernel_sources

NOTICE = "compiling kernels, first run only, ~20 s"
_CACHED_NJIT = re.compile(r"^[ \t]*@njit\((?![^)]*inline=\"always\")", re.M)


def cache_dir() -> Path:
    return Path(os.environ["NUMBA_CACHE_DIR"])


def _kernel_folders() -> list[Path]:
    return sorted({p.parent for p in kernel_sources()})


def index_files() -> list[Path]:
    """numba's index files of this installation's kernels (numba names a source folder's cache
    subfolder ``<folder name>_<sha1 of its absolute path>``)."""
    out = []
    for folder in _kernel_folders():
        sub = cache_dir() / f"{folder.name}_{hashlib.sha1(str(folder).encode()).hexdigest()}"
        out.extend(sub.glob("*.nbi"))
    return sorted(out)


def expected_kernels() -> int:
    """An estimate of the cached kernels (the ``@njit`` functions not inlined) for the bar."""
    return sum(len(_CACHED_NJIT.findall(p.read_text(encoding="utf-8"))) for p in kernel_sources()) or 1


def _marker() -> Path:
    return cache_dir() / f"riskspace-warm-{hashlib.sha1(str(ROOT).encode()).hexdigest()[:12]}.json"


def kernels_warm() -> bool:
    """True when a previous warm-up left its marker and every index file it listed is there."""
    try:
        listed = json.loads(_marker().read_text(encoding="utf-8"))["index_files"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return bool(listed) and all((cache_dir() / name).is_file() for name in listed)


def _warm_up() -> None:
    from app.runtime.engine import Engine, EngineConfig

    eng = Engine(EngineConfig(rate_hz=1000.0, realtime=False, scenario="exp2", source="sim:exp2"))
    eng.warmup()
    eng.run_ticks(2)


def ensure_kernels(stream=None, warm_up=_warm_up, poll_s: float = 0.25, quiet_s: float = 5.0) -> bool:
    """Compile the kernels now unless a previous warm-up's marker says they are cached. The
    notice and a bar go to ``stream`` (stderr) at once when numba has cached none of them, else
    once the warm-up has taken ``quiet_s`` (a cache filled without the marker, e.g. by the
    tests, loads in a few seconds and stays silent). Returns True when it printed."""
    if kernels_warm():
        return False
    stream = stream or sys.stderr
    total = expected_kernels()
    done = threading.Event()
    shown = []
    if not index_files():  # nothing cached: say so before the compile starts
        shown.append(True)
        print(NOTICE, file=stream, flush=True)

    def watch():
        if not shown and done.wait(quiet_s):
            return
        from tqdm import tqdm

        if not shown:
            shown.append(True)
            print(NOTICE, file=stream, flush=True)
        with tqdm(total=total, unit="kernel", desc="kernels", file=stream, mininterval=poll_s,
                  bar_format="{desc}: {n}/{total} {bar} {elapsed}") as bar:
            while not done.wait(poll_s):
                bar.update(max(0, min(len(index_files()), total) - bar.n))
            bar.update(total - bar.n)

    watcher = threading.Thread(target=watch, name="kernel-progress", daemon=True)
    watcher.start()
    try:
        warm_up()
    finally:
        done.set()
        watcher.join()
    names = [str(p.relative_to(cache_dir())) for p in index_files()]
    try:
        _marker().write_text(json.dumps({"index_files": names}))
    except OSError:  # a read-only cache: numba cannot cache either, so the notice stays true
        pass
    return bool(shown)
