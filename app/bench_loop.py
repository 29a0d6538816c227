"""``riskspace bench --loop``: the live control loop timed as ``riskspace serve`` runs it.

The real engine process (:class:`~app.runtime.process.EngineProcess`, a simulated person,
``sim:exp2`` by default) with the HTTP API up on a free loopback port and **three clients polling
``GET /api/state`` at 30 Hz** (threads with httpx); with ``ui=True`` also the viser UI and a
headless Chromium on its page (Debian's ``/usr/bin/chromium`` through Playwright). The fused
kernel is timed in the same run (:func:`app.bench.run_bench`, before the loop process starts so
the two never compete), and the figures come out under the dotted keys of DESIGN §5:
``loop.tick_us_p50``, ``loop.tick_us_p99``, ``loop.overrun_ratio``, ``loop.jitter_us_p99``,
``kernel_median_us``.

Whole-run statistics from the loop's ~2 s window: ``GET /api/state`` → ``loop`` gives
percentiles over the last 2000 ticks and cumulative ``ticks`` / ``overruns``. The first polling
client keeps every ``loop`` it reads; the run's ``overrun_ratio`` is the counters' difference
between the first and the last reading (start-up excluded), and the percentiles are taken over
non-overlapping 2000-tick windows inside the run: the median of the windows' p50, the mean of
their p99 (the worst window is reported too). At 20 kHz a window is 0.1 s, still three
snapshots.

Targets (issue 10): ``tick_us_p50`` ≤ 1.3 × ``kernel_median_us``, ``overrun_ratio`` ≤ 0.001 at
1 kHz, ``jitter_us_p99`` ≤ 300 µs; :func:`find_max_rate` reports the highest rate keeping
overruns ≤ 1 %. The machine may be shared: the load average before and after is in the result.
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

CLIENTS = 3
POLL_HZ = 30.0
RATES_HZ = (1000.0, 2000.0, 5000.0, 10000.0, 20000.0)
MAX_OVERRUN_RATIO = 0.01  # find_max_rate: the highest rate keeping overruns <= 1 %
TARGET_P50_OVER_KERNEL = 1.3
TARGET_OVERRUN_RATIO = 0.001
TARGET_JITTER_US_P99 = 300.0
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]
KEYS = ("loop.tick_us_p50", "loop.tick_us_p99", "loop.overrun_ratio", "loop.jitter_us_p99", "kernel_median_us")


def _window_ticks() -> int:
    from app.runtime.loop_stats import LoopStats

    return LoopStats().window


class _Poller(threading.Thread):
    """One API client: GET /api/state at ``hz`` until ``deadline`` (monotonic); keeps ``loop``."""

    def __init__(self, url: str, hz: float, deadline: float, keep: bool):
        super().__init__(name="bench-poller", daemon=True)
        self.url, self.period, self.deadline, self.keep = url, 1.0 / hz, deadline, keep
        self.loops: list[dict] = []
        self.latency_s: list[float] = []
        self.errors = 0

    def run(self):
        import httpx

        with httpx.Client(timeout=2.0) as client:
            next_t = time.monotonic()
            while True:
                now = time.monotonic()
                if now >= self.deadline:
                    return
                t0 = time.perf_counter()
                try:
                    r = client.get(self.url)
                    r.raise_for_status()
                    body = r.json()
                except Exception:  # noqa: BLE001 - counted; the run goes on
                    self.errors += 1
                    body = None
                self.latency_s.append(time.perf_counter() - t0)
                if self.keep and body is not None and body.get("loop", {}).get("ticks"):
                    self.loops.append({**body["loop"], "_read_s": time.monotonic()})
                next_t += self.period
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(min(delay, max(0.0, self.deadline - time.monotonic())))
                else:
                    next_t = time.monotonic()


def aggregate(loops: list[dict], window_ticks: int = 2000) -> dict:
    """Whole-run loop figures from the ``loop`` dicts read during the run (oldest first)."""
    if not loops:
        raise ValueError("no loop statistics were read from /api/state")
    first, last = loops[0], loops[-1]
    ticks = int(last["ticks"]) - int(first["ticks"])
    overruns = int(last["overruns"]) - int(first["overruns"])
    windows, mark = [], int(first["ticks"])
    for s in loops:
        if int(s["ticks"]) - mark >= window_ticks and "tick_us_p50" in s:
            windows.append(s)
            mark = int(s["ticks"])
    used = windows or [last]  # a run shorter than one window: the last window (it includes start-up)
    p50 = np.array([w["tick_us_p50"] for w in used])
    p99 = np.array([w["tick_us_p99"] for w in used])
    jit = np.array([w["jitter_us_p99"] for w in used])
    out = {
        "loop.tick_us_p50": float(np.median(p50)),
        "loop.tick_us_p99": float(np.mean(p99)),
        "loop.overrun_ratio": (overruns / ticks) if ticks > 0 else float(last["overruns"]) / max(1, int(last["ticks"])),
        "loop.jitter_us_p99": float(np.mean(jit)),
        "loop.jitter_us_p50": float(np.median([w.get("jitter_us_p50", np.nan) for w in used])),
        "loop.tick_us_p99_worst_window": float(p99.max()),
        "loop.jitter_us_p99_worst_window": float(jit.max()),
        "loop.ticks": ticks,
        "loop.overruns": overruns,
        "loop.late_ticks": int(last.get("late_ticks", 0)) - int(first.get("late_ticks", 0)),
        "loop.long_ticks": int(last.get("long_ticks", 0)) - int(first.get("long_ticks", 0)),
        "loop.windows": len(windows),
        # ticks per second of wall time between the two readings (< rate_hz: ticks were dropped by
        # the loop's resynchronisation after falling > 50 ms behind, or the snapshots lag)
        "loop.achieved_rate_hz": (ticks / (last["_read_s"] - first["_read_s"]))
        if "_read_s" in first and last.get("_read_s", 0) > first["_read_s"] else None,
        "loop.rate_hz": float(last.get("rate_hz", float("nan"))),
        "loop.priority": last.get("priority"),
        "loop.process": last.get("process"),
    }
    return out


class _Browser:
    """Headless Chromium on the UI's page (Playwright driving Debian's chromium, no download)."""

    def __init__(self, url: str, ready_timeout_s: float = 60.0):
        from playwright.sync_api import sync_playwright

        exe = CHROMIUM if Path(CHROMIUM).exists() else None
        if exe is None:
            import shutil

            exe = shutil.which("chromium")
        if exe is None:
            from app.errors import RiskspaceError

            raise RiskspaceError(f"--ui needs Chromium at {CHROMIUM} (apt-get install -y chromium)")
        self._pw = sync_playwright().start()
        try:
            self._browser = self._pw.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS)
            self.page = self._browser.new_page(viewport={"width": 1600, "height": 1000})
            self.page.goto(url)
            self.page.get_by_text("closest person").wait_for(timeout=ready_timeout_s * 1000)
        except Exception:
            self.close()
            raise

    def close(self):
        try:
            if getattr(self, "_browser", None) is not None:
                self._browser.close()
        finally:
            self._pw.stop()


def _loadavg():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def run_loop_bench(seconds: float = 20.0, rate_hz: float = 1000.0, ui: bool = False, source: str = "sim:exp2",
                   kernel_ticks: int = 20000, warmup_s: float = 1.0, clients: int = CLIENTS, poll_hz: float = POLL_HZ,
                   log=None) -> dict:
    """Run the live loop as ``serve`` does for ``seconds`` and return the figures (dotted keys).

    ``kernel_ticks`` 0 skips the kernel timing (``kernel_median_us`` is then None)."""
    from app.api.server import ApiServer, create_app
    from app.runtime.engine import EngineConfig
    from app.runtime.process import EngineProcess

    log = log or (lambda msg: None)
    if not source.startswith("sim:"):
        from app.errors import RiskspaceError

        raise RiskspaceError(f"bench --loop runs a simulated person (sim:NAME), got {source!r}")
    out: dict = {"seconds": float(seconds), "clients": int(clients), "poll_hz": float(poll_hz), "ui": bool(ui),
                 "source": source, "cpus": os.cpu_count(), "loadavg_before": _loadavg()}
    if kernel_ticks:
        from app.bench import run_bench

        log(f"timing the fused kernel ({kernel_ticks} ticks) ...")
        k = run_bench("numba", ticks=int(kernel_ticks))
        out["kernel_median_us"] = k["median_us"]
        out["kernel_p99_us"] = k["p99_us"]
    else:
        out["kernel_median_us"] = None
    switch = sys.getswitchinterval()
    sys.setswitchinterval(2e-4)  # as serve does
    eng = api = uisrv = browser = None
    pollers: list[_Poller] = []
    try:
        log(f"starting the loop process at {rate_hz:g} Hz ({source}) ...")
        eng = EngineProcess(EngineConfig(rate_hz=float(rate_hz), realtime=True, seed=0, scenario=source[4:], source=source))
        import secrets

        token = secrets.token_urlsafe(18)
        with tempfile.TemporaryDirectory(prefix="riskspace-bench-") as rec_dir:
            api = ApiServer(create_app(eng, Path(rec_dir), None, None, arm_token=token, host="127.0.0.1"), "127.0.0.1", 0).start()
            if ui:
                from app.ui.app import UiServer

                uisrv = UiServer(eng, host="127.0.0.1", port=0, token=token, api_url=api.url)
                log(f"UI on :{uisrv.port}, opening headless Chromium ...")
                browser = _Browser(f"http://127.0.0.1:{uisrv.port}")
            time.sleep(warmup_s)
            log(f"measuring {seconds:g} s with {clients} clients polling /api/state at {poll_hz:g} Hz ...")
            deadline = time.monotonic() + float(seconds)
            pollers = [_Poller(api.url + "/api/state", poll_hz, deadline, keep=(i == 0)) for i in range(clients)]
            for p in pollers:
                p.start()
            for p in pollers:
                p.join(float(seconds) + 10.0)
    finally:
        for closer in (browser and browser.close, uisrv and uisrv.stop, api and api.stop, eng and eng.stop):
            if closer:
                try:
                    closer()
                except Exception:  # noqa: BLE001 - tearing down: keep going
                    pass
        sys.setswitchinterval(switch)
    loops = pollers[0].loops if pollers else []
    out.update(aggregate(loops, _window_ticks()))
    lat = np.concatenate([np.asarray(p.latency_s) for p in pollers]) * 1e3 if pollers else np.zeros(0)
    out["api.requests"] = int(lat.size)
    out["api.errors"] = int(sum(p.errors for p in pollers))
    out["api.latency_ms_p50"] = float(np.median(lat)) if lat.size else None
    out["api.latency_ms_p99"] = float(np.percentile(lat, 99)) if lat.size else None
    out["loadavg_after"] = _loadavg()
    kern = out.get("kernel_median_us")
    out["tick_p50_over_kernel"] = (out["loop.tick_us_p50"] / kern) if kern else None
    out["meets"] = {
        "tick_us_p50 <= 1.3 x kernel_median_us": None if not kern else bool(out["loop.tick_us_p50"] <= TARGET_P50_OVER_KERNEL * kern),
        "overrun_ratio <= 0.001": bool(out["loop.overrun_ratio"] <= TARGET_OVERRUN_RATIO),
        "jitter_us_p99 <= 300": bool(out["loop.jitter_us_p99"] <= TARGET_JITTER_US_P99),
    }
    return out


def find_max_rate(seconds: float = 10.0, rates_hz=RATES_HZ, ui: bool = False, source: str = "sim:exp2",
                  kernel_ticks: int = 20000, log=None) -> dict:
    """Run the loop at each rate (ascending) and report the highest one with overruns ≤ 1 %;
    stops at the first rate that misses. The kernel is timed once, in the first run."""
    runs = []
    best = None
    for i, rate in enumerate(sorted(rates_hz)):
        r = run_loop_bench(seconds, rate, ui=ui, source=source, kernel_ticks=kernel_ticks if i == 0 else 0, log=log)
        runs.append(r)
        ok = r["loop.overrun_ratio"] <= MAX_OVERRUN_RATIO
        if log:
            log(f"{rate:g} Hz: overrun_ratio {r['loop.overrun_ratio']:.4f} -> {'ok' if ok else 'over 1 %'}")
        if not ok:
            break
        best = rate
    return {"max_rate_hz": best, "max_overrun_ratio": MAX_OVERRUN_RATIO, "kernel_median_us": runs[0].get("kernel_median_us"),
            "runs": runs}


def format_loop_report(r: dict) -> str:
    kern = r.get("kernel_median_us")
    lines = [f"live loop at {r['loop.rate_hz']:g} Hz, {r['seconds']:g} s, {r['clients']} clients polling /api/state at "
             f"{r['poll_hz']:g} Hz{', UI + headless Chromium' if r['ui'] else ''} (priority {r.get('loop.priority')})"]
    for key in KEYS:
        v = r.get(key)
        lines.append(f"  {key:22s} {'-' if v is None else (f'{v:.4f}' if 'ratio' in key else f'{v:.1f}')}")
    lines.append(f"  ticks {r['loop.ticks']}, overruns {r['loop.overruns']} (late {r['loop.late_ticks']}, long "
                 f"{r['loop.long_ticks']}), {r['loop.windows']} windows; worst window p99 tick "
                 f"{r['loop.tick_us_p99_worst_window']:.0f} us, jitter {r['loop.jitter_us_p99_worst_window']:.0f} us")
    if kern:
        lines.append(f"  tick p50 / kernel median = {r['tick_p50_over_kernel']:.2f} (target <= {TARGET_P50_OVER_KERNEL})")
    if r.get("loop.achieved_rate_hz"):
        lines.append(f"  achieved {r['loop.achieved_rate_hz']:.0f} ticks/s of wall time")
    lines.append(f"  API: {r['api.requests']} requests, {r['api.errors']} errors, latency p50 "
                 f"{r['api.latency_ms_p50'] or 0:.1f} ms, p99 {r['api.latency_ms_p99'] or 0:.1f} ms")
    lines.append("  targets: " + ", ".join(f"{k}: {'-' if v is None else ('yes' if v else 'NO')}" for k, v in r["meets"].items()))
    lines.append(f"  load average before {r['loadavg_before']}, after {r['loadavg_after']} on {r['cpus']} CPUs")
    return "\n".join(lines)


def format_max_rate(res: dict) -> str:
    lines = [f"{'rate':>8s} {'tick p50':>9s} {'tick p99':>9s} {'jitter p99':>11s} {'overruns':>9s}"]
    for r in res["runs"]:
        lines.append(f"{r['loop.rate_hz']:8g} {r['loop.tick_us_p50']:7.1f}us {r['loop.tick_us_p99']:7.1f}us "
                     f"{r['loop.jitter_us_p99']:9.1f}us {100 * r['loop.overrun_ratio']:8.2f}%")
    best = "none" if res["max_rate_hz"] is None else f"{res['max_rate_hz']:g} Hz"
    lines.append(f"highest rate with overruns <= {100 * res['max_overrun_ratio']:g} %: {best}")
    return "\n".join(lines)
