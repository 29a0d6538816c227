"""UDP flood benchmark of the bounded skeleton intake (issue 9, item 5) -- and the standing
poses it sends.

``python -m app.skeleton.flood --seconds 3 --rate 10000`` starts a :class:`UdpSource` on
127.0.0.1 (a free port), sends ``rate`` valid ``skel/1`` frames per second from one loopback
sender (a separate process) for ``seconds`` (bounded: at most ``rate * seconds`` datagrams, never beyond loopback),
and prints what was sent, received, delivered to the sink and dropped (by reason), plus the
receiving thread's CPU time. :func:`run_flood` does the same for any sink -- e.g. an engine's
``push_frame`` -- and :func:`compare_overruns` measures an engine's loop overruns quiet vs
flooded (the issue's acceptance figure: within 0.5 percentage points).

This is a benchmark, not a test: it reports, it asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import threading
import time

import numpy as np

from app.skeleton.format import RejectCounter, frame_to_bytes
from app.skeleton.frame import Body, SkeletonFrame
from app.skeleton.joints import SENSOR_MAPS, STANDING_ADULT_V1_M

# A 1.75 m adult standing upright, facing +x, feet at z = 0 [m] (Kinect v1 joint names); the
# v2 / Azure joints are placed from these (same landmarks, the extra hand / face / clavicle
# points interpolated).
_V1 = STANDING_ADULT_V1_M


def _pose_table() -> dict[str, dict[str, tuple]]:
    v1 = {k: np.array(v) for k, v in _V1.items()}
    down = np.array([0.0, 0.0, -0.08])
    v2 = {"SpineBase": v1["HipCenter"], "SpineMid": v1["Spine"], "SpineShoulder": v1["ShoulderCenter"],
          "Neck": v1["ShoulderCenter"] + [0, 0, 0.08], "Head": v1["Head"]}
    for side in ("Left", "Right"):
        for j in ("Shoulder", "Elbow", "Wrist", "Hand", "Hip", "Knee", "Ankle", "Foot"):
            v2[j + side] = v1[j + side]
        v2["HandTip" + side] = v1["Hand" + side] + down
        v2["Thumb" + side] = v1["Wrist" + side] + [0.05, 0.0, -0.04]
    az = {"PELVIS": v1["HipCenter"], "SPINE_NAVEL": v1["Spine"], "SPINE_CHEST": v1["ShoulderCenter"] - [0, 0, 0.1],
          "NECK": v1["ShoulderCenter"] + [0, 0, 0.05], "HEAD": v1["Head"]}
    for side, s in (("Left", "LEFT"), ("Right", "RIGHT")):
        az[f"CLAVICLE_{s}"] = (v1["ShoulderCenter"] + v1["Shoulder" + side]) / 2
        for a, b in (("Shoulder", "SHOULDER"), ("Elbow", "ELBOW"), ("Wrist", "WRIST"), ("Hand", "HAND"), ("Hip", "HIP"),
                     ("Knee", "KNEE"), ("Ankle", "ANKLE"), ("Foot", "FOOT")):
            az[f"{b}_{s}"] = v1[a + side]
        az[f"HANDTIP_{s}"] = v1["Hand" + side] + down
        az[f"THUMB_{s}"] = v1["Wrist" + side] + [0.05, 0.0, -0.04]
        az[f"EYE_{s}"] = v1["Head"] + [0.08, 0.03 if s == "LEFT" else -0.03, 0.02]
        az[f"EAR_{s}"] = v1["Head"] + [0.0, 0.07 if s == "LEFT" else -0.07, 0.0]
    az["NOSE"] = v1["Head"] + [0.1, 0.0, -0.01]
    return {"kinect_v1": v1, "kinect_v2": v2, "azure_kinect": az}


_POSES = _pose_table()


def standing_pose(sensor: str = "kinect_v1", position_m=(0.0, 0.0, 0.0), scale: float = 1.0) -> np.ndarray:
    """(J, 3) joint positions [m] of a standing 1.75 m adult (times ``scale``) in ``sensor``'s
    joint order, feet at ``position_m``."""
    pose = _POSES[sensor]
    J = np.array([pose[n] for n in SENSOR_MAPS[sensor].joints], dtype=float) * float(scale)
    return J + np.asarray(position_m, dtype=float)


def standing_frame(t: float, sensor: str = "kinect_v1", position_m=(1.5, 0.0, 0.0), body_id: int = 1,
                   units: str = "m", frame: str = "robot") -> SkeletonFrame:
    J = standing_pose(sensor, position_m) * (1000.0 if units == "mm" else 1.0)
    state = np.full(len(J), 2, dtype=np.int8)
    return SkeletonFrame(t_s=float(t), sensor=sensor, units=units, frame=frame, bodies=(Body(body_id, J, state),))


class CountingSink:
    """A sink that only counts (and keeps the last frame)."""

    def __init__(self):
        self.frames = 0
        self.last = None

    def __call__(self, frame, received_s):
        self.frames += 1
        self.last = frame


def _thread_cpu_s(thread: threading.Thread) -> float | None:
    try:
        return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))
    except (AttributeError, OSError, TypeError):
        return None


def send_flood(port: int, *, seconds: float, rate_hz: float, sensor: str = "kinect_v1", out=None) -> dict:
    """The sender: ``rate_hz`` valid frames per second (``t`` increasing) to 127.0.0.1:``port``
    for ``seconds`` (at most ``rate_hz * seconds`` datagrams), paced in 1 ms chunks. Writes
    ``start`` to ``out`` (a text stream) when it begins. Loopback only, by construction."""
    if not (0 < seconds <= 60 and 0 < rate_hz <= 100_000):
        raise ValueError("seconds in (0, 60], rate_hz in (0, 1e5]")
    total = int(round(seconds * rate_hz))
    template = frame_to_bytes(standing_frame(0.0, sensor))  # pre-serialised: the sender only sends
    marker = b'"t":0.0'
    assert marker in template
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    dest = ("127.0.0.1", int(port))
    sent = errors = 0
    chunk = max(1, int(rate_hz / 1000))
    if out is not None:
        out.write("start\n")
        out.flush()
    t0 = time.monotonic()
    try:
        while sent < total:
            delay = t0 + sent / rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            for _ in range(min(chunk, total - sent)):
                try:
                    tx.sendto(template.replace(marker, b'"t":' + repr(1.0 + sent / rate_hz).encode(), 1), dest)
                except OSError:
                    errors += 1
                sent += 1
    finally:
        tx.close()
    return {"sent": sent - errors, "send_errors": errors, "seconds": round(time.monotonic() - t0, 3)}


def run_flood(sink=None, *, seconds: float = 2.0, rate_hz: float = 10_000.0, sensor: str = "kinect_v1",
              source_kw: dict | None = None, settle_s: float = 0.3, rejects: RejectCounter | None = None,
              on_start=None, on_end=None) -> dict:
    """Flood a fresh loopback :class:`UdpSource` with ``rate_hz`` valid frames per second for
    ``seconds`` and report sent / received / delivered / dropped-by-reason. The sender is a
    separate process (``python -m app.skeleton.flood --send-to PORT``), as a real one would
    be, so it takes no GIL from this one. ``sink``: any ``sink(frame, received_s)`` (default:
    a counter); ``source_kw``: UdpSource options; ``rejects``: the counter the source counts
    into (e.g. an engine's ``rejects``, so the drops show in its state; default a fresh one --
    the figures are the flood's own either way); ``on_start`` / ``on_end``: called when the
    sender begins / has finished (e.g. to sample an engine's loop counters)."""
    import subprocess
    import sys

    from app.skeleton.udp import UdpSource

    if not (0 < seconds <= 60 and 0 < rate_hz <= 100_000):
        raise ValueError("seconds in (0, 60], rate_hz in (0, 1e5]")
    counting = CountingSink()

    def both(frame, received_s):
        counting(frame, received_s)
        if sink is not None:
            sink(frame, received_s)

    rc = rejects if rejects is not None else RejectCounter()
    before = rc.snapshot()
    src = UdpSource("127.0.0.1", 0, both, rc, **(source_kw or {})).start()
    cmd = [sys.executable, "-m", "app.skeleton.flood", "--send-to", str(src.port), "--seconds", repr(float(seconds)),
           "--rate", repr(float(rate_hz)), "--sensor", sensor]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()  # "start"
        if line.strip() != "start":
            raise RuntimeError(f"the flood sender did not start: {line!r}")
        cpu0, t0 = _thread_cpu_s(src._thread), time.monotonic()
        if on_start is not None:
            on_start()
        out, _ = proc.communicate(timeout=seconds + 60)
        send_s = time.monotonic() - t0
        if on_end is not None:
            on_end()
        sender = json.loads(out.strip().splitlines()[-1])
        time.sleep(settle_s)
        cpu1, wall = _thread_cpu_s(src._thread), time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        src.stop()
    after = rc.snapshot()
    by_reason = {k: v - before.by_reason.get(k, 0) for k, v in after.by_reason.items() if v - before.by_reason.get(k, 0)}
    accepted, dropped = after.accepted - before.accepted, after.rejected - before.rejected
    received, sent = src.datagrams, sender["sent"]
    return {
        "seconds": round(send_s, 3),
        "rate_hz": rate_hz,
        "sent": sent,
        "send_errors": sender["send_errors"],
        "received": received,
        "lost_in_kernel": sent - received,  # socket buffer overflow: never reached the source ...
        "kernel_drops_counted": src.kernel_drops,  # ... of which counted (read from /proc/net/udp)
        "delivered": counting.frames,
        "delivered_hz": round(counting.frames / max(send_s, 1e-9), 1),
        "accepted": accepted,
        "dropped": dropped,
        "dropped_by_reason": by_reason,
        "pending": src.intake.pending,
        # 0 by design (if nothing else counts into rejects): every datagram sent is accepted, dropped by
        # reason (kernel drops included), or still waiting in a slot
        "unaccounted": sent - accepted - dropped - src.intake.pending,
        "receiver_cpu_s": None if cpu0 is None or cpu1 is None else round(cpu1 - cpu0, 3),
        "receiver_cpu_ratio": None if cpu0 is None or cpu1 is None else round((cpu1 - cpu0) / wall, 3),
        "max_rate_hz": src.intake.max_rate_hz,
    }


def compare_overruns(engine, *, seconds: float = 5.0, rate_hz: float = 10_000.0, source_kw: dict | None = None) -> dict:
    """Loop overruns of a running ``engine`` (anything with ``push_frame(frame, source)`` and
    ``snapshot()["loop"]`` with cumulative ``ticks`` / ``overruns``) for ``seconds`` quiet,
    then while a :func:`run_flood` of ``seconds`` feeds ``engine.push_frame``. Returns both
    ratios, their difference in percentage points (the issue asks for <= 0.5), and the flood
    report. Snapshots are ~30 Hz, so each window is known to ~1/30 s."""

    def loop_counts():
        loop = (engine.snapshot() or {}).get("loop", {})
        return int(loop.get("ticks", 0)), int(loop.get("overruns", 0))

    def ratio(a, b):
        dt, do = b[0] - a[0], b[1] - a[1]
        return (do / dt) if dt > 0 else math.nan

    time.sleep(0.5)  # a fresh snapshot
    q0 = loop_counts()
    time.sleep(seconds)
    q1 = loop_counts()
    marks: dict = {}
    flood = run_flood(lambda f, r: engine.push_frame(f, "flood"), seconds=seconds, rate_hz=rate_hz, source_kw=source_kw,
                      rejects=getattr(engine, "rejects", None), on_start=lambda: marks.setdefault("a", loop_counts()),
                      on_end=lambda: marks.setdefault("b", loop_counts()))
    quiet, flooded = ratio(q0, q1), ratio(marks["a"], marks["b"])
    return {"quiet_overrun_ratio": quiet, "flood_overrun_ratio": flooded,
            "difference_pp": 100.0 * (flooded - quiet), "quiet_ticks": q1[0] - q0[0],
            "flood_ticks": marks["b"][0] - marks["a"][0], "flood": flood}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m app.skeleton.flood", description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--rate", type=float, default=10_000.0, help="frames per second sent")
    p.add_argument("--sensor", default="kinect_v1", choices=list(SENSOR_MAPS))
    p.add_argument("--max-rate", type=float, default=None, help="the source's max_rate_hz (default: its default)")
    p.add_argument("--max-datagram-rate", type=float, default=None, help="the source's max_datagram_hz (0: no limit)")
    p.add_argument("--send-to", type=int, metavar="PORT", help=argparse.SUPPRESS)  # the sender process of run_flood
    args = p.parse_args(argv)
    if args.send_to is not None:
        import sys

        print(json.dumps(send_flood(args.send_to, seconds=args.seconds, rate_hz=args.rate, sensor=args.sensor, out=sys.stdout)))
        return 0
    kw = {}
    if args.max_rate is not None:
        kw["max_rate_hz"] = args.max_rate
    if args.max_datagram_rate is not None:
        kw["max_datagram_hz"] = args.max_datagram_rate
    print(json.dumps(run_flood(seconds=args.seconds, rate_hz=args.rate, sensor=args.sensor, source_kw=kw), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
