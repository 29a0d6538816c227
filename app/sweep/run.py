"""The sweep's replays: every recording at every grid point, on a Dask ``distributed`` cluster.

Each task is app.runtime.replay's what-if path (:func:`~app.runtime.replay.replay` with the grid
point as ``overrides``) — deterministic (ticks are the clock), so a row is the same on any worker,
on any cluster, and serially (``workers=0``): tests/test_sweep.py compares them bit for bit.

Cluster: a ``LocalCluster`` of ``workers`` single-threaded processes on 127.0.0.1 by default
(embedded, no set-up, no dashboard), or an existing scheduler by address (``scheduler=``) whose
workers have riskspace installed (the same version: a replay is only as deterministic as its code).

Shipping a recording (``ship``): ``"path"`` sends its absolute path (the workers open the file),
``"bytes"`` scatters the file's bytes to the cluster once and each task replays a private copy.
``"auto"`` (default) decides per recording: by path on a LocalCluster (the same machine), and on an
address-given cluster by path only if *every* worker sees a file at that absolute path with the
same size and SHA-256 as here (asked with ``Client.run``), else by bytes. Workers that join after
that question are not asked: use ``ship="bytes"`` with an adaptive cluster.

Failures: a task that raises becomes a row whose ``error`` names the recording and the grid point;
the other tasks still run to the end.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from app.errors import RiskspaceError
from app.runtime.replay import flatten  # the report's fields as columns, as the what-if table has them
from app.sweep.grid import point_label

SHIP_MODES = ("auto", "path", "bytes")
CONNECT_TIMEOUT_S = 10.0  # to reach an address-given scheduler


@dataclass
class SweepResult:
    rows: list[dict]  # one per recording x grid point, in that order (recordings outer, points inner)
    axes: list[str]
    shipped: dict[str, str] = field(default_factory=dict)  # recording -> "path" | "bytes" | "local"
    seconds_per_replay: float | None = None  # mean over the tasks that finished, as measured inside each
    wall_s: float = 0.0

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if r["error"]]


# ------------------------------------------------------------------ what runs on a worker
def replay_path(path: str, point: dict) -> dict:
    """One what-if replay of the recording at ``path`` (app.runtime.replay, unchanged)."""
    from app.runtime.replay import replay

    t0 = time.perf_counter()
    res = replay(Path(path), dict(point))
    return {"report": res.report, "truncated": res.truncated, "seconds": time.perf_counter() - t0}


def replay_bytes(name: str, data: bytes, point: dict) -> dict:
    """The same from the file's bytes: replayed from a private temporary copy."""
    with tempfile.TemporaryDirectory(prefix="riskspace-sweep-") as d:
        path = Path(d) / Path(name).name
        path.write_bytes(data)
        return replay_path(str(path), point)


def warm_up() -> float:
    """Load riskspace and its compiled kernels on a worker (numba's cache) before the timed replays."""
    t0 = time.perf_counter()
    from app.runtime.engine import Engine, EngineConfig

    Engine(EngineConfig(realtime=False, scenario=None, autostart=False)).warmup()
    return time.perf_counter() - t0


def fingerprint(path: str) -> tuple[int, str] | None:
    """(size, SHA-256) of the file at ``path`` on this machine, None if it cannot be read."""
    try:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        return os.path.getsize(path), h.hexdigest()
    except OSError:
        return None


def fingerprints(paths: list[str]) -> list:
    return [fingerprint(p) for p in paths]


def decide_shipping(local: tuple | None, seen_by_workers: list) -> str:
    """``"path"`` when every worker sees the very same file, else ``"bytes"``."""
    return "path" if local is not None and seen_by_workers and all(fp == local for fp in seen_by_workers) else "bytes"


# ------------------------------------------------------------------ the sweep
def run_sweep(recordings: list, points: list[dict], *, scheduler: str | None = None, workers: int | None = None,
              ship: str = "auto", processes: bool = True, progress: bool = False) -> SweepResult:
    """Replay every recording at every point. ``workers=0``: serially, in this process (no Dask)."""
    if ship not in SHIP_MODES:
        raise RiskspaceError(f"--ship must be one of {', '.join(SHIP_MODES)}, got {ship!r}")
    paths = [Path(r).resolve() for r in recordings]
    for p in paths:
        if not p.is_file():
            raise RiskspaceError(f"recording {p} does not exist or is not a file")
    axes = list(points[0]) if points else []
    jobs = [(i, j) for i in range(len(paths)) for j in range(len(points))]
    t0 = time.perf_counter()
    if workers == 0 and scheduler is None:
        warm_up()
        outcomes, shipped = _run_serial(paths, points, jobs, progress), {str(p): "local" for p in paths}
    else:
        outcomes, shipped = _run_dask(paths, points, jobs, scheduler, workers, ship, processes, progress)
    rows, times = [], []
    for i, j in jobs:
        ok, value = outcomes[(i, j)]
        rows.append(_row(paths[i], points[j], value if ok else None, None if ok else value))
        if ok:
            times.append(value["seconds"])
    return SweepResult(rows, axes, shipped, sum(times) / len(times) if times else None, time.perf_counter() - t0)


def _run_serial(paths, points, jobs, progress):
    bar = _bar(len(jobs), progress)
    out = {}
    for i, j in jobs:
        try:
            out[(i, j)] = (True, replay_path(str(paths[i]), points[j]))
        except Exception as exc:  # noqa: BLE001 - named in its row, the others go on
            out[(i, j)] = (False, _why(paths[i], points[j], exc))
        bar.update(1)
    bar.close()
    return out


def _run_dask(paths, points, jobs, scheduler, workers, ship, processes, progress):
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler:
        try:
            client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise RiskspaceError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from exc
    else:
        n = workers or os.cpu_count() or 1
        where = {"host": "127.0.0.1"} if processes else {}  # threads: in-process comms, no socket at all
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=processes, dashboard_address=None,
                               silence_logs=logging.ERROR, **where)
        client = Client(cluster)
    try:
        client.run(warm_up)  # every worker, once: the replays' times are then the replays'
        shipped = _shipping(client, paths, ship, local_cluster=cluster is not None)
        refs = {}
        for i, p in enumerate(paths):
            if shipped[str(p)] == "bytes":
                refs[i] = client.scatter(p.read_bytes(), hash=False)
        futures = {}
        for i, j in jobs:
            key = f"riskspace-sweep-{i}-{j}-{os.getpid()}-{time.monotonic_ns()}"
            if i in refs:
                fut = client.submit(replay_bytes, paths[i].name, refs[i], points[j], key=key, pure=False)
            else:
                fut = client.submit(replay_path, str(paths[i]), points[j], key=key, pure=False)
            futures[fut] = (i, j)
        out = {}
        bar = _bar(len(jobs), progress)
        for fut in as_completed(list(futures)):
            i, j = futures[fut]
            if fut.status == "finished":
                out[(i, j)] = (True, fut.result())
            else:  # "error" (the task raised) or "cancelled" (e.g. its worker died too often)
                exc = fut.exception() if fut.status == "error" else RuntimeError(f"task {fut.status}")
                out[(i, j)] = (False, _why(paths[i], points[j], exc))
            bar.update(1)
        bar.close()
        return out, shipped
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _shipping(client, paths, ship, local_cluster: bool) -> dict:
    if ship != "auto":
        return {str(p): ship for p in paths}
    if local_cluster:
        return {str(p): "path" for p in paths}
    local = fingerprints([str(p) for p in paths])
    seen = client.run(fingerprints, [str(p) for p in paths])  # {worker address: [fingerprint per path]}
    return {str(p): decide_shipping(local[k], [fps[k] if fps[k] is None else tuple(fps[k]) for fps in seen.values()])
            for k, p in enumerate(paths)}


def _why(path, point, exc) -> str:
    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{path} at {point_label(point)}: {type(exc).__name__}{': ' + msg if msg else ''}"


def _row(path, point: dict, value: dict | None, error: str | None) -> dict:
    row = {"recording": str(path), **point}
    if value is not None:
        row.update(flatten(value["report"]))
        row["truncated"] = value["truncated"]
    row["error"] = error or ""
    return row


def _bar(total: int, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="replay", desc="sweep", disable=not progress, mininterval=0.5)
