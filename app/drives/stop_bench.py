"""How fast a fault stops every axis: fault -> last axis' V0, against the emulator.

    python -m app.drives.stop_bench                 # 3 trials per fault kind, ~15 s
    python -m app.drives.stop_bench --trials 10 --json stop_bench.json
    python -m app.drives.stop_bench --latency 6     # answer latency of the healthy stream instead

Six emulated MCDC 3006 S drives, one per pseudo-terminal at 115200 baud (the recommended wiring),
answering at the line speed (``--no-char-delay``: instantly), ``answer_mode = 2`` and the
streamer's default timeouts. Per trial: arm, stream for a moment, inject one fault on one drive
at a random phase of the 5 ms cycle, and read the emulator's command log: the time from the
fault to the first ``V0`` that each reachable drive *executed* (the moment its last bit was on
the wire). The faulted drive is rotated over the six joints.

Fault kinds: ``silent`` (the drive stops answering, still executes), ``garbage`` (noise around
its answers), ``overtemperature`` (error answers, power stage off), ``port_lost`` (its port
vanishes: the other five are measured), ``loop_stall`` (the control loop stops publishing); and
``estop`` (an emergency stop requested from another thread, as the API does: no fault).

A trial that stops for another reason than the injected fault (this shared machine can stall a
whole process for longer than the answer timeout) is repeated and counted as ``discarded``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import threading
import time

import numpy as np

KINDS = ("silent", "garbage", "overtemperature", "port_lost", "loop_stall", "estop")
EXPECTED = {"silent": "drive_timeout", "garbage": "line_noise", "overtemperature": "drive_error", "port_lost": "port_lost",
            "loop_stall": "loop_stall", "estop": "estop"}
TARGET_MS = 40.0
STEADY_MS = 10.0  # a trial whose stream cycles all stayed within two periods: the machine did not hold the streamer up


class BenchEngine:
    """The three calls the streamer uses: a 1 kHz tick on the wall clock, the arm at rest where
    it was synced; :meth:`freeze` stops the tick (a stalled control loop)."""

    def __init__(self, n: int = 6):
        self.t0 = time.monotonic()
        self.q = np.zeros(n)
        self.frozen = None
        self.lock = threading.Lock()

    def robot_state(self) -> dict:
        with self.lock:
            tick = int((time.monotonic() - self.t0) * 1000) if self.frozen is None else self.frozen
            return {"tick": tick, "t_s": tick * 1e-3, "q": self.q.copy(), "qd": np.zeros_like(self.q), "stale_braking": False,
                    "seq": tick}

    def sync_to(self, q_rad) -> dict:
        with self.lock:
            self.q = np.asarray(q_rad, dtype=float).copy()
        return {"tick": 0, "q": self.q.tolist()}

    def freeze(self):
        with self.lock:
            self.frozen = int((time.monotonic() - self.t0) * 1000)


def _inject(kind: str, emu, eng, joint: str, streamer=None):
    if kind == "silent":
        emu.drive(joint).mute = True
    elif kind == "garbage":
        emu.drive(joint).garbage = True
    elif kind == "overtemperature":
        emu.drive(joint).overtemperature = True
    elif kind == "port_lost":
        emu.unplug(emu.joints[joint].port)
    elif kind == "loop_stall":
        eng.freeze()
    elif kind == "estop":
        threading.Thread(target=streamer.estop, daemon=True).start()
    else:
        raise ValueError(kind)


def run_trial(kind: str, joint: str, *, char_delay: bool = True, stream: dict | None = None, settle_s: float = 0.15) -> dict:
    """One fault, measured. Returns ``{"kind", "joint", "stop", "detect_ms", "first_v0_ms",
    "last_v0_ms", "spread_ms", "axes", "ok"}`` (times from the fault, in ms); ``ok`` is False
    when the stop had another cause than the fault (the trial is not valid)."""
    from app.drives.config import DrivesConfig
    from app.drives.emulator import DriveEmulator
    from app.drives.streamer import DriveStreamer

    emu = DriveEmulator.for_joints(char_delay=char_delay).start()
    streamer = None
    try:
        cfg = DrivesConfig.from_dict(emu.config_dict(stream={"answer_mode": 2, **(stream or {})}))
        eng = BenchEngine()
        streamer = DriveStreamer(cfg, eng)
        streamer.arm()
        time.sleep(settle_s + random.uniform(0.0, cfg.stream.period_s))  # a random phase of the cycle
        if not streamer.armed:
            return {"kind": kind, "joint": joint, "ok": False, "stop": (streamer.status()["last_stop"] or {}).get("kind")}
        t_fault = time.monotonic()
        _inject(kind, emu, eng, joint, streamer)
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end:
            st = streamer.status()
            if st["state"] == "disarmed" and st["last_stop"] is not None:
                break
            time.sleep(0.005)
        st = streamer.status()
        stop = st["last_stop"] or {}
        lost = emu.joints[joint].port if kind == "port_lost" else None
        reach = [j for j, m in emu.joints.items() if m.port != lost]
        v0 = {}
        for j in reach:
            es = [e for e in emu.entries(j, "V", since=t_fault) if e.arg == 0]
            v0[j] = (es[0].t - t_fault) * 1e3 if es else None
        got = [x for x in v0.values() if x is not None]
        ok = stop.get("kind") == EXPECTED[kind] and len(got) == len(reach)
        return {"kind": kind, "joint": joint, "ok": ok, "stop": stop.get("kind"),
                "stream_max_period_ms": st["period"]["max_ms"], "overruns": st["overruns"],
                # when the host wrote the V0s (streamer clock = time.monotonic), vs. when the drives executed them
                "v0_written_ms": [(e["t"] - t_fault) * 1e3 for e in stop.get("timeline", []) if e["event"] == "V0 sent"],
                "detect_ms": None if stop.get("t_decided") is None else (stop["t_decided"] - t_fault) * 1e3,
                "first_v0_ms": min(got) if got else None, "last_v0_ms": max(got) if len(got) == len(reach) else None,
                "spread_ms": (max(got) - min(got)) if got else None, "axes": v0}
    finally:
        if streamer is not None:
            streamer.shutdown("bench trial over")
        emu.close()


def run(trials: int = 3, kinds=KINDS, *, char_delay: bool = True, stream: dict | None = None, max_attempts: int = 5,
        progress=None) -> dict:
    """``trials`` valid trials per fault kind (the faulted joint rotates); the summary per kind
    has the maximum and median of fault -> last V0 and of the detection time."""
    from app.drives.config import StreamConfig
    from app.robot.dh import load_dh

    joints = [j.name for j in load_dh().joints]
    out = {"trials": [], "summary": {}, "target_ms": TARGET_MS, "char_delay": char_delay, "load_average": list(os.getloadavg()),
           "cpus": os.cpu_count(), "stream": {"answer_timeout_ms": StreamConfig().answer_timeout_s * 1e3,
                                               "loop_watchdog_ms": StreamConfig().loop_watchdog_s * 1e3, **(stream or {})}}
    for kind in kinds:
        valid, discarded = [], 0
        for i in range(trials):
            joint = joints[i % len(joints)]
            for _ in range(max_attempts):
                r = run_trial(kind, joint, char_delay=char_delay, stream=stream)
                out["trials"].append(r)
                if r["ok"]:
                    valid.append(r)
                    break
                discarded += 1
            if progress:
                progress(kind, r)
        last = np.array([r["last_v0_ms"] for r in valid], dtype=float)
        det = np.array([r["detect_ms"] for r in valid], dtype=float)
        spread = np.array([r["spread_ms"] for r in valid], dtype=float)
        after = last - det  # decision -> the last axis executed its V0
        steady = np.array([r["last_v0_ms"] for r in valid if (r.get("stream_max_period_ms") or 0) <= STEADY_MS], dtype=float)
        out["summary"][kind] = {
            "stop": EXPECTED[kind], "trials": len(valid), "discarded": discarded,
            "detect_ms_median": float(np.median(det)) if det.size else None, "detect_ms_max": float(det.max()) if det.size else None,
            "last_v0_ms_median": float(np.median(last)) if last.size else None,
            "last_v0_ms_max": float(last.max()) if last.size else None,
            "v0_spread_ms_max": float(spread.max()) if spread.size else None,
            "decision_to_last_v0_ms_max": float(after.max()) if after.size else None,
            "steady_trials": int(steady.size), "steady_last_v0_ms_max": float(steady.max()) if steady.size else None,
            # trials in which the stream thread itself was held up (a cycle > 2 periods): the machine
            "stream_stalls": sum(1 for r in valid if (r.get("stream_max_period_ms") or 0) > STEADY_MS),
            "within_target": bool(last.size and last.max() <= TARGET_MS),
        }
    load = os.getloadavg()
    out["load_average_end"] = list(load)
    return out


def exchange_latency(seconds: float = 6.0, *, char_delay: bool = True) -> dict:
    """How long one healthy cycle's exchange (all six ports: write, every answer read) takes,
    with answer timeouts out of the way (500 ms): the margin an ``answer_timeout_ms`` has here."""
    from app.drives.config import DrivesConfig
    from app.drives.emulator import DriveEmulator
    from app.drives.streamer import DriveStreamer

    emu = DriveEmulator.for_joints(char_delay=char_delay).start()
    lat: list[float] = []
    try:
        cfg = DrivesConfig.from_dict(emu.config_dict(stream={"answer_mode": 2, "answer_timeout_ms": 500.0, "loop_watchdog_ms": 500.0}))
        s = DriveStreamer(cfg, BenchEngine())
        write = s.hw.write

        def timed(q_cmd):
            t = time.monotonic()
            r = write(q_cmd)
            lat.append(time.monotonic() - t)
            return r

        s.hw.write = timed
        s.arm()
        time.sleep(seconds)
        stop = (s.status()["last_stop"] or {}).get("kind")
        s.shutdown("latency run over")
    finally:
        emu.close()
    x = np.array(lat) * 1e3
    q = np.percentile(x, [50, 99, 99.9]) if x.size else [float("nan")] * 3
    return {"cycles": int(x.size), "stop": stop, "p50_ms": float(q[0]), "p99_ms": float(q[1]), "p999_ms": float(q[2]),
            "max_ms": float(x.max()) if x.size else None, "over_15_ms": int((x > 15).sum()), "over_20_ms": int((x > 20).sum()),
            "load_average": list(os.getloadavg())}


def format_table(res: dict) -> str:
    rows = ["| fault | stop kind | trials (discarded) | fault -> decision, median / max [ms] | decision -> last axis' V0, max [ms] "
            "| V0 spread over the axes, max [ms] | **fault -> last-axis V0**, median / max [ms] "
            "| max over the trials without a stream stall (n) [ms] | <= 40 ms |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for kind, s in res["summary"].items():
        f = lambda x: "-" if x is None else f"{x:.1f}"  # noqa: E731
        rows.append(f"| {kind} | `{s['stop']}` | {s['trials']} ({s['discarded']}) | {f(s['detect_ms_median'])} / {f(s['detect_ms_max'])} "
                    f"| {f(s['decision_to_last_v0_ms_max'])} | {f(s['v0_spread_ms_max'])} "
                    f"| {f(s['last_v0_ms_median'])} / **{f(s['last_v0_ms_max'])}** | {f(s['steady_last_v0_ms_max'])} ({s['steady_trials']}) "
                    f"| {'yes' if s['within_target'] else 'NO'} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m app.drives.stop_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=3, help="valid trials per fault kind (default 3)")
    ap.add_argument("--kinds", nargs="*", choices=KINDS, default=list(KINDS), help="fault kinds (default all)")
    ap.add_argument("--no-char-delay", action="store_true", help="the emulator answers instantly instead of at the line speed")
    ap.add_argument("--json", help="write every trial and the summary to this file")
    ap.add_argument("--latency", type=float, metavar="S", help="instead: S seconds of healthy streaming, exchange latency")
    args = ap.parse_args(argv)
    if args.trials < 1:
        ap.error("--trials must be >= 1")
    if args.latency:
        r = exchange_latency(args.latency, char_delay=not args.no_char_delay)
        print(f"{r['cycles']} cycles (stop: {r['stop']}), load average {r['load_average'][0]:.1f}: exchange p50 {r['p50_ms']:.2f} ms, "
              f"p99 {r['p99_ms']:.2f} ms, p99.9 {r['p999_ms']:.2f} ms, max {r['max_ms']:.2f} ms; "
              f"{r['over_15_ms']} cycles > 15 ms, {r['over_20_ms']} > 20 ms")
        return 0
    res = run(args.trials, args.kinds, char_delay=not args.no_char_delay,
              progress=lambda k, r: print(f"  {k:<16} {r['joint']:<15} stop {r.get('stop')!s:<14} "
                                          f"last V0 {r.get('last_v0_ms') or float('nan'):6.1f} ms" + ("" if r["ok"] else "  (discarded)"),
                                          file=sys.stderr, flush=True))
    s = res["stream"]
    print(f"6 drives, one per pty at 115200 baud, answer_mode 2, answer_timeout_ms {s['answer_timeout_ms']:g}, "
          f"loop_watchdog_ms {s['loop_watchdog_ms']:g}, emulator {'at the line speed' if res['char_delay'] else 'instant'}; "
          f"load average {res['load_average'][0]:.1f} -> {res['load_average_end'][0]:.1f} on {res['cpus']} CPUs")
    print(format_table(res))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0 if all(v["within_target"] for v in res["summary"].values()) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
