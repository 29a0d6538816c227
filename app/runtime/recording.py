"""Recordings: MCAP files with JSON-schema channels, written by a thread of their own.

Why MCAP: the robotics norm for logs (self-describing, streamable, opens in Foxglove and the
``mcap`` CLI), one file per run. Channels (all JSON, schema in the file):

* ``/meta``      once: versions, robot, rate, dt, seed, scenario, source, params, initial state;
* ``/skeleton``  every skeleton frame as received (skel/1), with the tick it was applied at;
* ``/params``    every parameter change, with its tick;
* ``/commands``  run commands (start, pause, reset, step, scenario) with their ticks;
* ``/state``     the robot's trajectory at ``state_every`` ticks (q, qd, region, risk, distance);
* ``/report``    the report, once at the end.

Beside them, Foxglove's own channels (app.runtime.foxglove_scene: ``/tf``, ``/scene``,
``/joint_states`` in protobuf with the ``foxglove.*`` schemas, ``/risk`` in JSON with a real JSON
schema), so a recording opens in Foxglove's 3D panel as the arm, the person and the risk lines.
They are drawn from the ~30 Hz snapshots (:meth:`Recorder.put_snapshot`, at most ``SCENE_HZ``),
converted on this writer thread; replay reads only the channels above, so they change nothing
of it. A conversion error stops the Foxglove channels only (``status()["foxglove_error"]``).

The control loop never waits on the disk: it puts messages on a queue; this writer thread
encodes and writes them unchunked (each record lands in the file as it comes) and flushes at
least every ``FLUSH_S`` = 0.2 s, so a crash or ``kill -9`` loses at most the last 0.2 s and the
file stays readable (:func:`read_recording` tolerates a missing footer). Any write error — a
full disk among them — stops the recording with the error recorded; the loop goes on.
"""

from __future__ import annotations

import json
import queue
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import StreamReader
from mcap.records import Channel, Message
from mcap.writer import Writer

from app.runtime.foxglove_scene import (
    PROTOBUF_TYPES,
    RISK_SCHEMA_BYTES,
    SCENE_HZ,
    FoxgloveScene,
)
from app.runtime.rt import demote_current_thread

FLUSH_S = 0.2
FORMAT = "riskspace-run/1"
CHANNELS = ("/meta", "/skeleton", "/params", "/commands", "/state", "/report")
_SCHEMA = json.dumps({"type": "object"}).encode()


class RecordingError(Exception):
    pass


class Recorder:
    """``put(channel, tick, t_s, payload)`` from the loop, ``put_snapshot(snap)`` from the snapshot
    publisher; everything else on its own thread. ``robot`` (the engine's RobotModel): the
    Foxglove channels' arm (None: no Foxglove channels)."""

    def __init__(self, path: Path, robot=None):
        self.path = Path(path)
        self.robot = robot
        self.foxglove_error: str | None = None
        self._scene = None
        self._last_scene_t: float | None = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.error: str | None = None
        self.messages = 0
        self.started_s = time.time()
        self._closed = threading.Event()
        self._file = open(self.path, "wb")  # errors here reach the caller (bad path, no permission)
        try:
            self._writer = Writer(self._file, use_chunking=False, compression=None)
            self._writer.start(profile="", library=FORMAT)
            sid = self._writer.register_schema(name="json", encoding="jsonschema", data=_SCHEMA)
            self._chan = {c: self._writer.register_channel(topic=c, message_encoding="json", schema_id=sid) for c in CHANNELS}
            if robot is not None:
                self._register_foxglove()
            self._file.flush()
        except OSError:
            self._file.close()
            raise
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    @property
    def active(self) -> bool:
        return not self._closed.is_set() and self.error is None

    def put(self, channel: str, tick: int, t_s: float, payload: dict) -> None:
        """Never blocks, never raises (the loop calls it)."""
        if self.error is None and not self._closed.is_set():
            self._q.put((channel, tick, t_s, payload))

    def put_snapshot(self, snap: dict) -> None:
        """A published snapshot (never mutated afterwards) for the Foxglove channels; never blocks."""
        if self.robot is not None and self.foxglove_error is None:
            self.put("/snapshot", snap.get("tick", 0), snap.get("t_s", 0.0), snap)

    def close(self, timeout_s: float = 5.0) -> None:
        """Finish the file; waits while the writer makes progress, gives up after ``timeout_s``
        without any (a hung disk): a long headless run's backlog of scenes is written whole."""
        if not self._closed.is_set():
            self._q.put(None)
            seen, idle_since = -1, time.monotonic()
            while self._thread.is_alive() and time.monotonic() - idle_since < timeout_s:
                self._thread.join(min(0.2, timeout_s))
                if self.messages != seen:
                    seen, idle_since = self.messages, time.monotonic()

    def status(self) -> dict:
        out = {"active": self.active, "path": str(self.path), "messages": self.messages, "error": self.error}
        if self.foxglove_error:
            out["foxglove_error"] = self.foxglove_error
        return out

    def _register_foxglove(self):
        self._fox_chan = {}
        for topic, cls in PROTOBUF_TYPES.items():
            schema = cls.get_schema()
            sid = self._writer.register_schema(name=schema.name, encoding=schema.encoding, data=schema.data)
            self._fox_chan[topic] = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=sid)
        sid = self._writer.register_schema(name="riskspace.Risk", encoding="jsonschema", data=RISK_SCHEMA_BYTES)
        self._fox_chan["/risk"] = self._writer.register_channel(topic="/risk", message_encoding="json", schema_id=sid)

    def _write_scene(self, snap: dict, stamp: int):
        """The Foxglove messages of one snapshot, at most ``SCENE_HZ`` (half a period apart at least)."""
        t_s = float(snap.get("t_s", 0.0))
        last = self._last_scene_t
        if self.foxglove_error is not None or (last is not None and 0.0 <= t_s - last < 0.5 / SCENE_HZ):
            return
        self._last_scene_t = t_s
        try:
            if self._scene is None:
                self._scene = FoxgloveScene(self.robot)
            encoded = [(topic, json.dumps(msg, allow_nan=False).encode() if topic == "/risk" else msg.encode())
                       for topic, msg in self._scene.messages(snap, stamp)]
        except Exception as exc:  # noqa: BLE001 - a drawing glitch must not stop the replay channels
            self.foxglove_error = f"Foxglove channels stopped: {type(exc).__name__}: {exc}"
            return
        for topic, data in encoded:
            self._writer.add_message(channel_id=self._fox_chan[topic], log_time=stamp, publish_time=stamp, data=data)
            self.messages += 1

    def _run(self):
        # started from the loop's thread (start_recording runs between ticks): give SCHED_FIFO back,
        # the scenes drawn here take ~1.4 ms and the loop must preempt them (app.runtime.rt)
        demote_current_thread()
        last_flush = time.monotonic()
        try:
            while True:
                try:
                    item = self._q.get(timeout=FLUSH_S / 2)
                except queue.Empty:
                    item = ...
                if item is None:
                    break
                if item is not ...:
                    channel, tick, t_s, payload = item
                    stamp = int(round(t_s * 1e9))
                    if channel == "/snapshot":
                        self._write_scene(payload, stamp)
                    else:
                        data = json.dumps({"tick": tick, "t_s": t_s, **payload}, allow_nan=False, default=_plain).encode()
                        self._writer.add_message(channel_id=self._chan[channel], log_time=stamp, publish_time=stamp, data=data)
                        self.messages += 1
                now = time.monotonic()
                if now - last_flush >= FLUSH_S:
                    self._file.flush()
                    last_flush = now
            self._writer.finish()
            self._file.flush()
        except (OSError, ValueError) as exc:  # ENOSPC, EIO, a vanished disk, unencodable data
            self.error = f"recording stopped: {exc}"
        finally:
            try:
                self._file.close()
            except OSError as exc:
                self.error = self.error or f"recording stopped: {exc}"
            self._closed.set()


def _plain(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"cannot record {type(o).__name__}")


@dataclass
class RecordingData:
    meta: dict
    events: list = field(default_factory=list)  # (topic, message) in file order, /meta excluded
    report: dict | None = None
    truncated: bool = False

    def of(self, topic: str) -> list:
        return [m for t, m in self.events if t == topic]


def read_recording(path: Path) -> RecordingData:
    """Every message of a recording, by channel; a file cut short (crash) reads up to the cut."""
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"cannot open recording {path}: {exc}") from exc
    topics: dict[int, str] = {}
    meta, events, report = None, [], None
    truncated = False
    with f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    topic = topics.get(rec.channel_id)
                    if topic not in CHANNELS:
                        continue  # the Foxglove channels (protobuf among them): not replay's inputs
                    msg = json.loads(rec.data)
                    if topic == "/meta":
                        meta = meta or msg
                    elif topic == "/report":
                        report = msg
                    elif topic in CHANNELS:
                        events.append((topic, msg))
        except (McapError, EOFError, ValueError, struct.error) as exc:  # a file cut short by a crash
            truncated = True
            if meta is None:
                raise RecordingError(f"{path} is not a readable riskspace recording: {exc}") from exc
    if meta is None:
        raise RecordingError(f"{path} has no /meta message: not a riskspace recording")
    return RecordingData(meta=meta, events=events, report=report, truncated=truncated or report is None)
