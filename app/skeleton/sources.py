"""Skeleton sources: everything that feeds validated ``skel/1`` frames into riskspace.

Every source delivers :class:`~app.skeleton.frame.SkeletonFrame` objects to a sink callable
``sink(frame, received_s)`` (``received_s``: the source's clock at receipt, :func:`time.monotonic`
unless one is injected) and counts what it refuses in a
:class:`~app.skeleton.format.RejectCounter` (reasons: the :data:`~app.skeleton.format.REASONS`
of :func:`~app.skeleton.format.parse_frame` -- including ``body_size``, ``duplicate_t`` and
``out_of_order`` -- the drops of the bounded intake, :data:`~app.skeleton.format.DROP_REASONS`
(``superseded``, ``rate``, ``not_allowed``, ``senders``), plus the source-level codes
``osc_parse``, ``osc_address``, ``osc_joint``, ``osc_value``, ``io`` and ``internal``). Every
frame handed to the sink is counted with ``rejects.accept()``, every datagram or frame that is
not by exactly one reason. The thread-backed sources share one base, :class:`_ThreadedSource`
(start / stop / running, an injectable clock), and never let an exception escape their loop:
bad input is counted, an exception raised by the sink is logged and counted in the source's
``sink_errors``, and the loop goes on.

* :class:`UdpSource` -- one ``skel/1`` JSON object per UDP datagram.
* :class:`OscSource` -- the KinectV2-OSC layout (microcosm/KinectV2-OSC, ``MessageBuilder.cs``):
  one OSC message per joint and per frame, address ``/bodies/{bodyId}/joints/{JointType}``
  with ``bodyId`` the SDK's 64-bit ``Body.TrackingId`` in decimal and ``JointType`` the
  Kinect v2 enum name (``SpineBase`` ... ``ThumbRight``, see
  :data:`app.skeleton.joints.KINECT_V2_JOINTS`), arguments ``x, y, z`` (float, camera space,
  metres) and ``trackingState`` (string ``Tracked`` / ``Inferred`` / ``NotTracked``); plus
  ``/bodies/{bodyId}/hands/{Left|Right}`` with ``handState, handConfidence`` strings, which
  are accepted and ignored. Messages are sent one by one (no bundle; bundles are accepted too),
  only for tracked bodies, 25 joints then the two hands; the app sends no timestamp and by
  default broadcasts to 127.0.0.1:12345. The first releases sent ``x, y, z`` only: three
  arguments are accepted as ``Tracked``.
* :class:`FileSource` -- an NDJSON file of ``skel/1`` frames replayed at the pace of their
  ``t`` stamps (or as fast as possible), optionally looped.
* :class:`ApiSource` -- ``push(body)`` for ``POST /api/skeleton``.

The CLI's source specs (``file:PATH``, ``udp:HOST:PORT[?allow=IP,...]``, ...) are turned into
these sources by :func:`app.inputs.make_source`, above this package.

Bounded intake (the network sources, :class:`UdpSource` and :class:`OscSource`): a sender can
flood the port, but the sink never sees more than ``max_rate_hz`` frames per second per
*stream* (a stream = one sender address and sensor for UDP; one sensor and body set for OSC),
and every datagram that is not delivered is counted in the reject counter by reason (on Linux
even those the kernel dropped because the socket's buffer was full: ``kernel``, read from
/proc/net/udp):

1. the receiving thread drains the socket in non-blocking batches (``recvfrom_into``; Python
   has no ``recvmmsg``) and does the cheap checks first: the sender allow-list
   (``not_allowed``), the size (``oversized``), then token buckets -- ``max_datagram_hz`` per
   sender and ``max_total_hz`` for all senders together, a large datagram costing more
   (``rate``: dropped before decoding, so a flood costs ~2 us per datagram and the decoding
   work is bounded whatever arrives); then the full validation,
   :func:`~app.skeleton.format.parse_frame` (~50 us; the parse reasons, ``body_size``);
2. the frame's ``t`` must be newer than the stream's last accepted one (and than the one
   waiting in its slot): ``duplicate_t`` / ``out_of_order``; a stream silent for
   ``forget_after_s`` (1 s) is forgotten, so a restarted sender whose clock began again is
   accepted;
3. the newest valid frame waits in its stream's slot (one slot per stream: latest-frame-wins;
   a frame replaced there is ``superseded``);
4. after each batch, the slots whose stream was last delivered at least ``1 / max_rate_hz``
   ago are handed to the sink (``rejects.accept()``); the others wait for their turn (the
   thread wakes up for it). A first frame after a quiet spell is delivered at once, so a
   30 Hz Kinect sees no added latency with the default 120 Hz.

So per datagram: ``datagrams + kernel_drops == accepted + rejects.total + pending``
(``pending``: frames in slots). At most :data:`MAX_STREAMS` streams are held (a new one beyond that, while all are
busy, is dropped as ``senders``). :class:`FileSource` and :class:`ApiSource` check the ``t``
order too (per sensor) but are not rate limited (a file replays at its own pace; the API has
its own bounds).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import logging
import math
import selectors
import socket
import threading
import time
from pathlib import Path

import numpy as np

from app.errors import ParamError
from app.skeleton.format import (
    MAX_BODIES,
    MAX_DATAGRAM_BYTES,
    MAX_FRAME_BYTES,
    FrameError,
    RejectCounter,
    parse_frame,
)
from app.skeleton.frame import INFERRED, NOT_TRACKED, SCHEMA, TRACKED, UNITS, SkeletonFrame
from app.skeleton.joints import SENSOR_MAPS

log = logging.getLogger(__name__)

UDP_BUFFER_BYTES = 65535 + 1  # one more than any UDP payload: a full buffer means "too big"
OSC_STATES = {"Tracked": TRACKED, "Inferred": INFERRED, "NotTracked": NOT_TRACKED}

DEFAULT_MAX_RATE_HZ = 120.0  # frames per second per stream handed to the sink (Kinect: 30)
DEFAULT_UDP_DATAGRAM_HZ = 300.0  # skel/1 datagrams per second per sender before decoding (10x a Kinect)
DEFAULT_UDP_TOTAL_HZ = 1200.0  # ... and for all senders together (bounds the decoding CPU: ~6 % of a core)
DEFAULT_OSC_DATAGRAM_HZ = 20000.0  # OSC: one message per joint, 6 bodies x 27 x 30 Hz ~ 4900/s
DEFAULT_OSC_TOTAL_HZ = 40000.0
FORGET_AFTER_S = 1.0  # a stream silent this long is forgotten (its t order starts again)
MAX_STREAMS = 64  # streams (sender+sensor) held at once
MAX_SENDERS = 1024  # token buckets held at once (beyond: one shared bucket)
DRAIN_BATCH = 256  # datagrams read per batch before the slots are delivered
BUCKET_BURST_S = 0.05  # a sender may burst this many seconds' worth of its datagram budget ...
COST_BYTES = 4096  # a datagram costs 1 + len // COST_BYTES tokens (decoding is ~linear in size)
BUCKET_MIN_BURST = 2 * (1 + 65536 // COST_BYTES)  # ... and at least two of the largest datagrams
UDP_RCVBUF_BYTES = 1 << 20  # socket receive buffer asked for (the kernel caps it at net.core.rmem_max)
KERNEL_DROPS_EVERY_S = 0.5  # how often the kernel's drop count of the socket is read (Linux)


# ------------------------------------------------------------------------------ shared
class _Delivering:
    """Sink call + counters shared by all sources."""

    kind = "source"

    def __init__(self, sink, rejects: RejectCounter | None):
        if not callable(sink):
            raise ParamError("sink", f"must be callable sink(frame, received_s), got {sink!r}")
        self._sink = sink
        self.rejects = rejects if rejects is not None else RejectCounter()
        self.frames = 0  # frames delivered
        self.sink_errors = 0
        self.last_received_s: float | None = None

    def _deliver(self, frame: SkeletonFrame, received_s: float) -> None:
        """Count and hand over one accepted frame; a failing sink is logged, never raised."""
        self.rejects.accept()
        self.frames += 1
        self.last_received_s = received_s
        try:
            self._sink(frame, received_s)
        except Exception:  # noqa: BLE001  (a source thread must survive its consumer)
            self.sink_errors += 1
            log.exception("%s: the sink raised on a frame (ignored)", self.kind)

    def _reject(self, reason, message: str | None = None) -> None:
        try:
            self.rejects.reject(reason, message)
        except Exception:  # noqa: BLE001
            log.exception("%s: reject counter failed", self.kind)

    def stats(self) -> dict:
        return {"kind": self.kind, "frames": self.frames, "sink_errors": self.sink_errors,
                "last_received_s": self.last_received_s}


class _ThreadedSource(_Delivering):
    """A source whose receiving loop, :meth:`_run`, runs in one daemon thread.

    It owns :meth:`start` / :meth:`stop` / :attr:`running` and the safe-run wrapper: whatever
    escapes :meth:`_run` is logged and counted as ``internal``, never raised. A subclass writes
    :meth:`_run` (it ends when :attr:`_stop` is set), and where it needs them :meth:`_wake`
    (make a blocked loop see the stop), :meth:`_close` (release the socket, after the thread
    ended) and :meth:`_finished` (run in the thread as it ends).

    ``clock``: the source's clock (``received_s``, rate limits, pacing; tests inject one).
    ``sleep``: ``sleep(seconds)``, a pause on that clock (a test clock advances itself there);
    None: a real-time wait that :meth:`stop` interrupts."""

    def __init__(self, sink, rejects: RejectCounter | None, *, clock=time.monotonic, sleep=None):
        super().__init__(sink, rejects)
        if not callable(clock):
            raise ParamError("clock", f"must be callable clock() -> seconds, got {clock!r}")
        if sleep is not None and not callable(sleep):
            raise ParamError("sleep", f"must be callable sleep(seconds) or None, got {sleep!r}")
        self._clock = clock
        self._sleep = sleep
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _thread_name(self) -> str:
        return f"{self.kind}-source:{self._where()}"

    def _where(self) -> str:
        """What the thread's name says after the kind: the port, the file."""
        return ""

    def start(self):
        if self._thread is None:
            self._thread = threading.Thread(target=self._run_safe, name=self._thread_name(), daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._wake()
            self._thread.join(timeout_s)
            self._thread = None
        self._close()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _pause(self, seconds: float) -> bool:
        """Wait ``seconds`` on the source's clock; True if :meth:`stop` was called."""
        if self._sleep is None:
            return self._stop.wait(seconds)
        self._sleep(seconds)
        return self._stop.is_set()

    def _run_safe(self) -> None:
        try:
            self._run()
        except Exception as exc:  # noqa: BLE001  (a source thread never dies with an exception)
            log.exception("%s source %s: the loop failed", self.kind, self._where())
            self._reject("internal", f"{self.kind} source {self._where()} failed: {type(exc).__name__}: {exc}")
        finally:
            self._finished()

    def _run(self) -> None:
        raise NotImplementedError

    def _wake(self) -> None:
        """Called by :meth:`stop` (after :attr:`_stop` is set) before it joins the thread."""

    def _close(self) -> None:
        """Called by :meth:`stop` once the thread has ended (or was never started)."""

    def _finished(self) -> None:
        """Called in the thread as :meth:`_run` ends, however it ends."""


class _Stream:
    __slots__ = ("last_t", "last_delivered_s", "last_seen_s", "pending")

    def __init__(self):
        self.last_t: float | None = None  # t of the last frame accepted (delivered)
        self.last_delivered_s = -math.inf
        self.last_seen_s = -math.inf
        self.pending: tuple | None = None  # (t, payload, received_s)


class Intake:
    """Latest-frame-wins slots, one per stream key, delivered at most ``max_rate_hz`` per
    stream, with the per-stream ``t`` order check (module docstring). Single-threaded: the
    source's receiving thread calls :meth:`offer` per frame and :meth:`deliver_due` after
    each batch; ``deliver(frame, received_s)`` is the source's counted sink call.

    Payloads are validated frames (or, for tests, anything the ``deliver`` callable takes).
    ``max_rate_hz`` None or 0: no rate limit (every slot is due at once). ``clock``: the
    receiver's clock: the ``now`` / ``received_s`` arguments are all on it."""

    def __init__(self, deliver, rejects: RejectCounter, *, max_rate_hz: float | None = DEFAULT_MAX_RATE_HZ,
                 forget_after_s: float = FORGET_AFTER_S, max_streams: int = MAX_STREAMS):
        self._deliver = deliver
        self._rejects = rejects
        self.max_rate_hz = _check_rate("max_rate_hz", max_rate_hz)
        self.interval_s = 1.0 / self.max_rate_hz if self.max_rate_hz else 0.0
        self.forget_after_s = float(forget_after_s)
        self.max_streams = int(max_streams)
        self._streams: dict = {}
        self._waiting: dict = {}  # key -> stream, the streams with a pending frame (insertion order)
        self.offered = 0
        self.superseded = 0
        self.delivered = 0

    @property
    def pending(self) -> int:
        return len(self._waiting)

    def _stream(self, key, now: float) -> _Stream | None:
        st = self._streams.get(key)
        if st is not None:
            if st.pending is None and now - st.last_seen_s > self.forget_after_s:
                st.last_t = None  # silent for a while: a restarted sender may begin its clock again
            return st
        if len(self._streams) >= self.max_streams:
            for k in [k for k, v in self._streams.items() if v.pending is None and now - v.last_seen_s > self.forget_after_s]:
                del self._streams[k]
            if len(self._streams) >= self.max_streams:
                return None
        st = self._streams[key] = _Stream()
        return st

    def order_error(self, key, t: float, now: float) -> FrameError | None:
        """The ``duplicate_t`` / ``out_of_order`` error for a frame of stream ``key`` at ``t``,
        or None if ``t`` is newer than both the last accepted and the pending frame."""
        st = self._streams.get(key)
        if st is None:
            return None
        if st.pending is None and now - st.last_seen_s > self.forget_after_s:
            return None
        ref = st.pending[0] if st.pending is not None else st.last_t
        if ref is None or t > ref:
            return None
        what = "waiting" if st.pending is not None else "last accepted"
        if t == ref:
            return FrameError("duplicate_t", f"t = {t!r} repeats the {what} frame's t from the same sender and sensor", "t")
        return FrameError("out_of_order", f"t = {t!r} is older than the {what} frame's t = {ref!r} from the same "
                                          "sender and sensor (reordered or replayed datagram)", "t")

    def offer(self, key, t: float, payload, received_s: float) -> bool:
        """Put a frame of stream ``key`` in its slot (replacing -- and counting as superseded --
        the one waiting there). False (and counted) if refused: ``t`` not newer, or the stream
        table is full (``senders``)."""
        self.offered += 1
        err = self.order_error(key, t, received_s)
        if err is not None:
            self._rejects.reject(err)
            return False
        st = self._stream(key, received_s)
        if st is None:
            self._rejects.reject("senders", f"more than {self.max_streams} sender streams at once; frame dropped")
            return False
        if st.pending is not None:
            self.superseded += 1
            self._rejects.reject("superseded", remember=False)
        st.pending = (t, payload, received_s)
        st.last_seen_s = received_s
        self._waiting[key] = st
        return True

    def next_due(self) -> float | None:
        """When the earliest waiting slot may be delivered (on the receiver's clock), or None."""
        if not self._waiting:
            return None
        return min(st.last_delivered_s for st in self._waiting.values()) + self.interval_s

    def deliver_due(self, now: float, force: bool = False) -> int:
        """Deliver every waiting slot whose stream is due (all of them if
        ``force``); returns how many were delivered."""
        n = 0
        if not self._waiting:
            return 0
        for key in list(self._waiting):
            st = self._waiting[key]
            if not force and now - st.last_delivered_s < self.interval_s:
                continue
            del self._waiting[key]
            t, payload, received_s = st.pending
            st.pending = None
            st.last_t = t
            st.last_delivered_s = now
            self.delivered += 1
            n += 1
            self._deliver(payload, received_s)
        return n

    def stats(self) -> dict:
        return {"max_rate_hz": self.max_rate_hz, "streams": len(self._streams), "pending": self.pending,
                "offered": self.offered, "superseded": self.superseded, "delivered": self.delivered}


class _Buckets:
    """Per-sender token buckets (``rate_hz`` tokens per second each) in front of one shared by
    all senders (``total_hz``); at most ``BUCKET_BURST_S`` seconds' worth banked. A datagram
    passes if its sender's bucket and then the shared one have ``cost`` tokens."""

    def __init__(self, rate_hz: float | None, total_hz: float | None = None):
        self.rate_hz = _check_rate("max_datagram_hz", rate_hz)
        self.total_hz = _check_rate("max_total_hz", total_hz)
        self._b: dict = {}
        self._all = [_burst(self.total_hz or 0.0), -math.inf]
        self._pruned_s = -math.inf

    def take(self, sender, cost: float, now: float) -> bool:
        if self.rate_hz and not self._take_sender(sender, cost, now):
            return False
        if self.total_hz:
            return self._take(self._all, self.total_hz, cost, now)
        return True

    @staticmethod
    def _take(b: list, rate: float, cost: float, now: float) -> bool:
        burst = _burst(rate)
        tokens = min(burst, b[0] + max(0.0, now - b[1]) * rate)
        b[1] = now
        if tokens < cost:
            b[0] = tokens
            return False
        b[0] = tokens - cost
        return True

    def _take_sender(self, sender, cost: float, now: float) -> bool:
        b = self._b.get(sender)
        if b is None:
            if len(self._b) >= MAX_SENDERS and now - self._pruned_s > 1.0:  # prune at most once a second
                self._pruned_s = now
                for k in [k for k, v in self._b.items() if now - v[1] > 1.0]:
                    del self._b[k]
            if len(self._b) >= MAX_SENDERS:
                    sender = "*"  # a shared bucket for everyone beyond the table
            b = self._b.get(sender)
            if b is None:
                b = self._b[sender] = [_burst(self.rate_hz), now]
        return self._take(b, self.rate_hz, cost, now)

    def describe(self) -> str:
        return f"{self.rate_hz or 'unlimited'} per sender, {self.total_hz or 'unlimited'} in all"


def _burst(rate_hz: float) -> float:
    return max(float(BUCKET_MIN_BURST), rate_hz * BUCKET_BURST_S)


def _check_rate(name: str, v) -> float | None:
    if v is None or v == 0:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0 < v <= 1e6):
        raise ParamError(name, f"must be a rate in (0, 1e6] per second, or None / 0 for no limit, got {v!r}")
    return float(v)


class AllowList:
    """Sender IP addresses / networks (``10.0.0.5``, ``10.0.0.0/24``, ``::1``); IPv4-mapped IPv6
    senders (``::ffff:10.0.0.5``) match their IPv4 form. Decisions are cached per address."""

    def __init__(self, items):
        if isinstance(items, str):
            items = [items]
        nets = []
        for it in items:
            it = str(it).strip()
            if not it:
                continue
            try:
                nets.append(ipaddress.ip_network(it.strip("[]"), strict=False))
            except ValueError:
                raise ParamError("allow", f"{it[:60]!r} is not an IP address or network (e.g. 10.0.0.5, 10.0.0.0/24, ::1)") from None
        if not nets:
            raise ParamError("allow", "the allow-list is empty (give at least one IP address)")
        self.networks = tuple(nets)
        self._cache: dict[str, bool] = {}

    def __call__(self, host: str) -> bool:
        ok = self._cache.get(host)
        if ok is None:
            try:
                ip = ipaddress.ip_address(host.split("%", 1)[0])
            except ValueError:
                ok = False
            else:
                if ip.version == 6 and ip.ipv4_mapped is not None:
                    ip = ip.ipv4_mapped
                ok = any(ip in n for n in self.networks)
            if len(self._cache) < 4096:
                self._cache[host] = ok
        return ok

    def __repr__(self) -> str:
        return ",".join(str(n) for n in self.networks)


def _allow_list(allow) -> AllowList | None:
    if allow is None or isinstance(allow, AllowList):
        return allow
    return AllowList(allow)


def _bind_udp(host: str, port: int) -> socket.socket:
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise ParamError("host", f"cannot resolve {host!r}: {exc}") from None
    family, _, _, _, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        raise ParamError("port", f"cannot bind UDP {host}:{port}: {exc.strerror or exc}") from None
    return sock


def _socket_inode(sock: socket.socket) -> int | None:
    import os

    try:
        return os.fstat(sock.fileno()).st_ino
    except OSError:
        return None


def _kernel_drops(inode: int | None) -> int | None:
    """Datagrams the kernel dropped for the socket with this inode (its receive buffer was
    full): the ``drops`` column of /proc/net/udp[6]. None where that is not available."""
    if inode is None:
        return None
    key = str(inode)
    for path in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(path, "rb") as f:
                next(f, None)
                for line in f:
                    parts = line.split()
                    if len(parts) > 12 and parts[9].decode() == key:
                        return int(parts[12])
        except (OSError, ValueError):
            return None
    return None


def _check_port(port) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ParamError("port", f"must be an integer in [0, 65535] (0: any free port), got {port!r}")
    return port


# ------------------------------------------------------------------------------ UDP
class UdpSource(_ThreadedSource):
    """A daemon thread reading one ``skel/1`` JSON frame per datagram on ``host:port``, through
    the bounded intake of the module docstring.

    ``port`` 0 binds a free port; the bound one is ``.port``. Datagrams are read into a
    65536-byte buffer: one that fills it is ``oversized`` (no UDP payload can be that long, so
    a full buffer means the kernel truncated it); anything longer than
    :data:`MAX_DATAGRAM_BYTES` (65507, the IPv4 limit; IPv6 allows up to 65527) is
    ``oversized`` via :func:`parse_frame`. ``allow``: sender IPs / networks (others are
    ``not_allowed``); ``max_rate_hz``: frames per second per stream handed to the sink (None:
    no limit); ``max_datagram_hz`` / ``max_total_hz``: datagram budgets per sender / for all
    senders, before decoding (None: no limit); ``clock``: the receiver's clock (``received_s``
    and the rate limit; tests inject one). The thread waits at most ``poll_s`` at a time, so
    :meth:`stop` returns within ~poll_s. :meth:`stats` adds ``datagrams``, ``kernel_drops``
    and the intake's figures."""

    kind = "udp"

    def __init__(self, host: str, port: int, sink, rejects: RejectCounter | None = None, *, poll_s: float = 0.1,
                 allow=None, max_rate_hz: float | None = DEFAULT_MAX_RATE_HZ,
                 max_datagram_hz: float | None = DEFAULT_UDP_DATAGRAM_HZ, max_total_hz: float | None = DEFAULT_UDP_TOTAL_HZ,
                 clock=time.monotonic):
        super().__init__(sink, rejects, clock=clock)
        self.host = host
        self.allow = _allow_list(allow)
        self._poll_s = float(poll_s)
        self.intake = Intake(self._deliver, self.rejects, max_rate_hz=max_rate_hz)
        self._buckets = _Buckets(max_datagram_hz, max_total_hz)
        self._sock = _bind_udp(host, _check_port(port))
        self._sock.setblocking(False)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
        except OSError:
            pass
        self.port = self._sock.getsockname()[1]
        self._inode = _socket_inode(self._sock)
        self._kernel_drops0 = _kernel_drops(self._inode)
        self.kernel_drops = 0  # counted as "kernel" rejects when read (Linux; every KERNEL_DROPS_EVERY_S)
        self._drops_lock = threading.Lock()
        self.datagrams = 0

    def _where(self) -> str:
        return str(self.port)

    def _close(self) -> None:
        try:
            self._sock.close()
        except OSError:
            pass

    def stats(self) -> dict:
        return {**super().stats(), "datagrams": self.datagrams, "kernel_drops": self.kernel_drops,
                "allow": None if self.allow is None else repr(self.allow), "intake": self.intake.stats()}

    def _run(self) -> None:
        buf = bytearray(UDP_BUFFER_BYTES)
        view = memoryview(buf)
        sel = selectors.DefaultSelector()
        try:
            sel.register(self._sock, selectors.EVENT_READ)
        except (OSError, ValueError):
            return
        next_drops_s = time.monotonic() + KERNEL_DROPS_EVERY_S
        try:
            while not self._stop.is_set():
                if self._kernel_drops0 is not None and time.monotonic() >= next_drops_s:
                    next_drops_s = time.monotonic() + KERNEL_DROPS_EVERY_S
                    self.count_kernel_drops()
                timeout = self._poll_s
                due = self.intake.next_due()
                if due is not None:
                    timeout = min(timeout, max(0.0, due - self._clock()))
                try:
                    ready = sel.select(timeout)
                except (OSError, ValueError):
                    if self._stop.is_set():
                        break
                    raise
                if ready:
                    self._drain(buf, view)
                try:
                    self.intake.deliver_due(self._clock())
                except Exception as exc:  # noqa: BLE001  (never die on input)
                    log.exception("udp source: unexpected error delivering a frame")
                    self._reject("internal", f"unexpected {type(exc).__name__}: {exc}")
        finally:
            sel.close()
            self.count_kernel_drops()

    def count_kernel_drops(self) -> int:
        """Read the kernel's drop count of the socket (datagrams that never reached us because
        the receive buffer was full) and count the new ones as ``kernel`` rejects."""
        if self._kernel_drops0 is None:
            return 0
        with self._drops_lock:
            total = _kernel_drops(self._inode)
            if total is None:
                return 0
            new = total - self._kernel_drops0 - self.kernel_drops
            if new > 0:
                self.kernel_drops += new
        if new > 0:
            self.rejects.reject("kernel", f"the kernel dropped {new} datagrams (the receive buffer of UDP port "
                                          f"{self.port} was full)", n=new, remember=False)
        return max(new, 0)

    def _drain(self, buf, view) -> None:
        """Read up to DRAIN_BATCH waiting datagrams (non-blocking) and offer each to the intake;
        the ``rate`` drops of the batch are counted once at its end (the cheapest path)."""
        over = 0
        recv, sock, clock, on_datagram = self._sock.recvfrom_into, self._sock, self._clock, self._on_datagram
        try:
            for _ in range(DRAIN_BATCH):
                try:
                    n, addr = recv(buf, UDP_BUFFER_BYTES)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError as exc:
                    if self._stop.is_set() or sock.fileno() < 0:
                        return
                    self._reject("io", f"udp recvfrom failed: {exc}")
                    self._pause(0.05)  # e.g. ICMP errors on some systems: do not spin
                    return
                try:
                    if not on_datagram(view, n, addr, clock()):
                        over += 1
                except Exception as exc:  # noqa: BLE001  (never die on input)
                    log.exception("udp source: unexpected error on a datagram")
                    self._reject("internal", f"unexpected {type(exc).__name__}: {exc}")
        finally:
            if over:
                self.rejects.reject("rate", f"datagrams beyond the budget ({self._buckets.describe()} datagrams/s)",
                                    n=over, remember=False)

    def _on_datagram(self, view, n: int, addr, now: float) -> bool:
        """Check, parse and offer one datagram; False if it is over its budget (the caller
        counts those), True otherwise (whatever became of it)."""
        self.datagrams += 1
        host = addr[0]
        if self.allow is not None and not self.allow(host):
            self._reject("not_allowed", f"datagram from {host}:{addr[1]}, which is not in the allow-list {self.allow!r}")
            return True
        if n >= UDP_BUFFER_BYTES:
            self._reject("oversized", f"datagram of more than {UDP_BUFFER_BYTES - 1} bytes (truncated by the kernel)")
            return True
        if not self._buckets.take((host, addr[1]), 1 + n // COST_BYTES, now):
            return False
        try:
            frame = parse_frame(bytes(view[:n]), max_bytes=MAX_DATAGRAM_BYTES)
        except FrameError as exc:
            self._reject(exc)
            return True
        self.intake.offer((host, addr[1], frame.sensor), frame.t_s, frame, now)
        return True


# ------------------------------------------------------------------------------ OSC
def _osc_server_class():
    from pythonosc.osc_packet import OscPacket, ParseError
    from pythonosc.osc_server import BlockingOSCUDPServer

    class _Server(BlockingOSCUDPServer):
        max_packet_size = UDP_BUFFER_BYTES  # socketserver's default is 8192

        def __init__(self, address, dispatcher, owner: "OscSource"):
            self._owner = owner
            super().__init__(address, dispatcher)

        def verify_request(self, request, client_address) -> bool:
            owner = self._owner
            if owner.allow is not None and not owner.allow(client_address[0]):
                owner._reject("not_allowed", f"OSC datagram from {client_address[0]}:{client_address[1]}, which is not "
                                             f"in the allow-list {owner.allow!r}")
                return False
            if not owner._buckets.take(client_address[:2], 1 + len(request[0]) // COST_BYTES, time.monotonic()):
                owner.rejects.reject("rate", f"OSC datagram from {client_address[0]} beyond the budget "
                                             f"({owner._buckets.describe()} datagrams/s)", remember=False)
                return False
            ok = super().verify_request(request, client_address)
            if not ok:
                self._owner._reject("osc_parse", f"datagram of {len(request[0])} bytes is not an OSC message or bundle")
            return ok

        def finish_request(self, request, client_address) -> None:
            data = request[0]
            if len(data) >= UDP_BUFFER_BYTES:
                self._owner._reject("oversized", f"OSC datagram of more than {UDP_BUFFER_BYTES - 1} bytes")
                return
            try:
                OscPacket(data)  # python-osc's dispatcher swallows parse errors: count them here
            except ParseError as exc:
                self._owner._reject("osc_parse", f"malformed OSC packet: {exc}")
                return
            super().finish_request(request, client_address)

        def service_actions(self) -> None:
            self._owner._flush_stale()

        def handle_error(self, request, client_address) -> None:
            log.exception("osc source: error handling a packet")
            self._owner._reject("internal", "error handling an OSC packet (see the log)")

    return _Server


class OscSource(_ThreadedSource):
    """KinectV2-OSC receiver (python-osc ``BlockingOSCUDPServer`` in a daemon thread).

    Joint messages are gathered per body; a frame (one body, camera frame, metres, ``t`` = the
    monotonic receipt time of that frame's first joint message) is emitted as soon as every
    joint of the sensor's map arrived, or ``timeout_s`` (40 ms) after the first one, missing
    joints filled as not tracked at (0, 0, 0). A joint arriving twice before its frame is
    complete starts a new frame (the old one is emitted first). Body ids are the TrackingIds.

    ``group_s`` > 0 (e.g. 0.005): completed bodies are held and emitted together as one
    multi-body frame once no body completed for ``group_s`` (checked every ``poll_s``), or as
    soon as a held body's next frame begins. KinectV2-OSC sends all bodies of one sensor frame
    in a burst, so this yields one ``skel/1`` frame per sensor frame with every visible person
    -- what a consumer that replaces its body set on each frame needs -- for up to
    ~max(group_s, poll_s) of extra latency. With 0 (the default) each body is its own frame.
    ``sensor`` picks the joint map (kinect_v2 names by default; kinect_v1 and azure_kinect use
    the names of :mod:`app.skeleton.joints`).

    Bounded intake (module docstring): ``allow`` (sender IPs, others ``not_allowed``),
    ``max_datagram_hz`` per sender (``rate``), and assembled frames go through latest-wins
    slots keyed by (sensor, body ids), delivered at most ``max_rate_hz`` per key on ``clock``
    (the receiver's clock for ``received_s`` and the rate limit; the assembly timeouts use
    :func:`time.monotonic`)."""

    kind = "osc"

    def __init__(self, host: str, port: int, sink, rejects: RejectCounter | None = None, sensor: str = "kinect_v2",
                 *, timeout_s: float = 0.04, units: str = "m", poll_s: float = 0.01, group_s: float = 0.0,
                 allow=None, max_rate_hz: float | None = DEFAULT_MAX_RATE_HZ,
                 max_datagram_hz: float | None = DEFAULT_OSC_DATAGRAM_HZ, max_total_hz: float | None = DEFAULT_OSC_TOTAL_HZ,
                 clock=time.monotonic):
        from pythonosc.dispatcher import Dispatcher

        super().__init__(sink, rejects, clock=clock)
        self.allow = _allow_list(allow)
        self._buckets = _Buckets(max_datagram_hz, max_total_hz)
        self.intake = Intake(self._deliver, self.rejects, max_rate_hz=max_rate_hz)
        if sensor not in SENSOR_MAPS:
            raise ParamError("sensor", f"unknown sensor {sensor!r}; choose one of {', '.join(SENSOR_MAPS)}")
        if units not in UNITS:
            raise ParamError("units", f"must be one of {', '.join(UNITS)}, got {units!r}")
        if not (isinstance(timeout_s, (int, float)) and 0.001 <= timeout_s <= 5.0):
            raise ParamError("timeout_s", f"must be in [0.001, 5] s, got {timeout_s!r}")
        self.sensor = sensor
        self.units = units
        self.timeout_s = float(timeout_s)
        if not (isinstance(group_s, (int, float)) and 0.0 <= group_s <= 0.1):
            raise ParamError("group_s", f"must be in [0, 0.1] s (0: one frame per body), got {group_s!r}")
        self.group_s = float(group_s)
        self._ready: dict[int, dict] = {}  # completed bodies held for a multi-body frame (group_s > 0)
        self._ready_s = 0.0
        self._poll_s = float(poll_s)
        self._names = SENSOR_MAPS[sensor].joints
        self._index = {n: k for k, n in enumerate(self._names)}
        self._pending: dict[int, dict] = {}
        self.messages = 0
        dispatcher = Dispatcher()
        dispatcher.set_default_handler(self._on_message)
        self.host = host
        _check_port(port)
        try:
            self._server = _osc_server_class()((host, port), dispatcher, self)
        except OSError as exc:
            raise ParamError("port", f"cannot bind OSC/UDP {host}:{port}: {exc.strerror or exc}") from None
        except (socket.gaierror, UnicodeError) as exc:
            raise ParamError("host", f"cannot resolve {host!r}: {exc}") from None
        self.port = self._server.server_address[1]

    def _where(self) -> str:
        return str(self.port)

    def _wake(self) -> None:
        if self._thread.is_alive():
            self._server.shutdown()  # returns once serve_forever has left (<= poll_s)

    def _close(self) -> None:
        self._server.server_close()

    def _run(self) -> None:
        # serve_forever is entered at least once, so a shutdown() that comes before it still returns
        while True:
            try:
                self._server.serve_forever(poll_interval=self._poll_s)
                return  # shutdown() was called
            except Exception:  # noqa: BLE001  (never die: log, count, serve on)
                log.exception("osc source: server loop error")
                self._reject("internal", "OSC server loop error (see the log)")
                if self._pause(0.01):
                    return

    # -- message handling (server thread only) ----------------------------------------
    def _on_message(self, address: str, *args) -> None:
        try:
            self.messages += 1
            self._handle(address, args)
        except Exception as exc:  # noqa: BLE001
            log.exception("osc source: unexpected error on %s", address)
            self._reject("internal", f"unexpected {type(exc).__name__} on {address[:60]!r}: {exc}")

    def _handle(self, address: str, args) -> None:
        parts = address.split("/")
        # "/bodies/{id}/joints/{name}" -> ["", "bodies", id, "joints", name]
        if len(parts) != 5 or parts[0] != "" or parts[1] != "bodies" or parts[3] not in ("joints", "hands"):
            self._reject("osc_address", f"unexpected OSC address {address[:80]!r}; expected /bodies/ID/joints/NAME "
                                        "or /bodies/ID/hands/Left|Right")
            return
        bid_s = parts[2]
        if not bid_s.isdigit() or not 0 <= int(bid_s) < 2**64:
            self._reject("osc_address", f"body id {bid_s[:30]!r} in {address[:80]!r} is not a 64-bit unsigned integer")
            return
        if parts[3] == "hands":
            if parts[4] not in ("Left", "Right"):
                self._reject("osc_address", f"hand {parts[4][:20]!r} in {address[:80]!r}; expected Left or Right")
            return  # hand states are not used
        j = self._index.get(parts[4])
        if j is None:
            self._reject("osc_joint", f"unknown {self.sensor} joint {parts[4][:30]!r} in {address[:80]!r}")
            return
        if len(args) not in (3, 4):
            self._reject("osc_value", f"{address[:80]}: expected x, y, z, trackingState, got {len(args)} arguments")
            return
        xyz = []
        for v in args[:3]:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                self._reject("osc_value", f"{address[:80]}: coordinates must be numbers, got {type(v).__name__}")
                return
            v = float(v)
            if not math.isfinite(v):
                self._reject("non_finite", f"{address[:80]}: coordinate {v}")
                return
            xyz.append(v)
        state = TRACKED
        if len(args) == 4:
            state = OSC_STATES.get(args[3]) if isinstance(args[3], str) else None
            if state is None:
                self._reject("osc_value", f"{address[:80]}: trackingState {str(args[3])[:20]!r}; expected one of "
                                          f"{', '.join(OSC_STATES)}")
                return
        self._add_joint(int(bid_s), j, xyz, state)

    def _add_joint(self, bid: int, j: int, xyz, state: int) -> None:
        now = time.monotonic()
        if bid in self._ready:  # this body's next sensor frame began: the held group goes out
            self._emit_ready()
        p = self._pending.get(bid)
        if p is not None and p["seen"][j]:
            self._complete(bid)  # a new frame of this body began before the old one completed
            if bid in self._ready:
                self._emit_ready()
            p = None
        if p is None:
            if len(self._pending) >= MAX_BODIES:  # bounded: the oldest pending body goes out first
                self._complete(min(self._pending, key=lambda b: self._pending[b]["t0"]))
            n = len(self._names)
            p = {"t0": now, "xyz": np.zeros((n, 3)), "state": np.zeros(n, dtype=np.int8), "seen": np.zeros(n, bool)}
            self._pending[bid] = p
        p["xyz"][j] = xyz
        p["state"][j] = state
        p["seen"][j] = True
        if p["seen"].all():
            self._complete(bid)

    def _flush_stale(self) -> None:
        try:
            now = time.monotonic()
            for bid in [b for b, p in self._pending.items() if now - p["t0"] >= self.timeout_s]:
                self._complete(bid)
            if self._ready and now - self._ready_s >= self.group_s:
                self._emit_ready()
            self.intake.deliver_due(self._clock())
        except Exception as exc:  # noqa: BLE001
            log.exception("osc source: flush failed")
            self._reject("internal", f"unexpected {type(exc).__name__} while flushing: {exc}")

    def _complete(self, bid: int) -> None:
        """Body ``bid``'s joints are all in (or timed out): emit it, or hold it for the group."""
        p = self._pending.pop(bid)
        p["state"] = np.where(p["seen"], p["state"], NOT_TRACKED)
        if self.group_s <= 0.0:
            self._emit({bid: p})
            return
        if bid in self._ready or len(self._ready) >= MAX_BODIES:
            self._emit_ready()
        self._ready[bid] = p
        self._ready_s = time.monotonic()

    def _emit_ready(self) -> None:
        ready, self._ready = self._ready, {}
        if ready:
            self._emit(ready)

    def _emit(self, bodies: dict) -> None:
        obj = {
            "schema": SCHEMA, "t": min(p["t0"] for p in bodies.values()), "sensor": self.sensor, "units": self.units,
            "frame": "camera",
            "bodies": [{"id": bid, "joints": [[float(x), float(y), float(z), int(st)]
                                              for (x, y, z), st in zip(p["xyz"], p["state"])]}
                       for bid, p in bodies.items()],
        }
        try:
            frame = parse_frame(obj)
        except FrameError as exc:
            self._reject(exc)
            return
        now = self._clock()
        if self.intake.offer((self.sensor, tuple(sorted(bodies))), frame.t_s, frame, now):
            self.intake.deliver_due(now)


# ------------------------------------------------------------------------------ file
class FileSource(_ThreadedSource):
    """Replays an NDJSON file of ``skel/1`` frames (one per line; blank lines and lines starting
    with ``#`` skipped) in a daemon thread.

    ``realtime``: frame k is delivered ``(t_k - t_0) / speed`` seconds after the first;
    otherwise as fast as possible. A frame whose ``t`` is not newer than the last accepted one
    of its sensor is refused (``duplicate_t`` / ``out_of_order``, counted with its line).
    ``loop``: start again at the end; pass n's stamps are shifted by n x (file duration + one mean frame
    period) so ``t`` keeps increasing (the frame's ``t_s`` is the only field changed). Invalid
    lines are counted (message ``NAME:LINE: ...``) and skipped; a line longer than
    :data:`MAX_FRAME_BYTES` is ``oversized`` and skipped without being read into memory whole.
    :attr:`done` is set when the replay has finished (never while looping, unless a pass had no
    valid frame). ``clock`` / ``sleep``: the pacing's clock and pause (:class:`_ThreadedSource`;
    ``received_s`` is read on that clock too)."""

    kind = "file"

    def __init__(self, path, sink, rejects: RejectCounter | None = None, realtime: bool = True, loop: bool = False,
                 speed: float = 1.0, *, clock=time.monotonic, sleep=None):
        super().__init__(sink, rejects, clock=clock, sleep=sleep)
        self.path = Path(path)
        if not self.path.is_file():
            raise ParamError("path", f"{self.path}: no such file (expected an NDJSON file of skel/1 frames)")
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not (math.isfinite(speed) and 0 < speed <= 1000):
            raise ParamError("speed", f"must be in (0, 1000], got {speed!r}")
        self.realtime = bool(realtime)
        self.loop = bool(loop)
        self.speed = float(speed)
        self.lines = 0
        self.passes = 0
        self.done = threading.Event()
        self._order = Intake(self._deliver, self.rejects, max_rate_hz=None, forget_after_s=math.inf)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the replay has finished; True if it has."""
        return self.done.wait(timeout_s)

    def _where(self) -> str:
        return self.path.name

    def _finished(self) -> None:
        self.done.set()

    def _lines(self, f):
        """(line number, stripped bytes) of the file; over-long lines reported as None."""
        limit = MAX_FRAME_BYTES + 2
        lineno = 0
        while True:
            raw = f.readline(limit)
            if not raw:
                return
            lineno += 1
            if len(raw) >= limit and not raw.endswith(b"\n"):
                while True:  # skip the rest of the line
                    more = f.readline(limit)
                    if not more or more.endswith(b"\n"):
                        break
                yield lineno, None
                continue
            yield lineno, raw.strip()

    def _run(self) -> None:
        wall0 = t_ref = None
        offset = 0.0
        while not self._stop.is_set():
            first_t = last_t = None
            valid = 0
            try:
                f = open(self.path, "rb")
            except OSError as exc:
                self._reject("io", f"cannot open {self.path}: {exc}")
                return
            with f:
                for lineno, line in self._lines(f):
                    if self._stop.is_set():
                        return
                    self.lines += 1
                    where = f"{self.path.name}:{lineno}"
                    if line is None:
                        self._reject("oversized", f"{where}: line longer than {MAX_FRAME_BYTES} bytes")
                        continue
                    if not line or line.startswith(b"#"):
                        continue
                    try:
                        frame = parse_frame(line)
                    except FrameError as exc:
                        self._reject(exc.reason, f"{where}: {exc}")
                        continue
                    valid += 1
                    t_file = frame.t_s
                    if first_t is None:
                        first_t = t_file
                    last_t = t_file
                    if offset:
                        frame = dataclasses.replace(frame, t_s=t_file + offset)
                    err = self._order.order_error(frame.sensor, frame.t_s, 0.0)
                    if err is not None:
                        self._reject(err.reason, f"{where}: {err}")
                        continue
                    if self.realtime:
                        if wall0 is None:
                            wall0, t_ref = self._clock(), frame.t_s
                        delay = wall0 + (frame.t_s - t_ref) / self.speed - self._clock()
                        if delay > 0 and self._pause(delay):
                            return
                    now = self._clock()
                    self._order.offer(frame.sensor, frame.t_s, frame, now)
                    self._order.deliver_due(now, force=True)
            self.passes += 1
            if not self.loop or valid == 0:
                return
            period = (last_t - first_t) / (valid - 1) if valid > 1 and last_t > first_t else 1.0 / 30.0
            offset += max(last_t - first_t, 0.0) + period


# ------------------------------------------------------------------------------ API
class ApiSource(_Delivering):
    """Frames pushed by the HTTP API (``POST /api/skeleton``): :meth:`push` validates, counts
    and delivers in the caller's thread, and raises :class:`FrameError` (after counting it) on
    a bad body (also ``duplicate_t`` / ``out_of_order``: ``t`` not newer than the last accepted
    frame of the same sensor, forgotten after :data:`FORGET_AFTER_S` of silence). An exception
    raised by the sink propagates to the caller."""

    kind = "api"

    def __init__(self, sink, rejects: RejectCounter | None = None, max_bytes: int = MAX_FRAME_BYTES):
        super().__init__(sink, rejects)
        self.max_bytes = int(max_bytes)
        self._order = Intake(self._deliver, self.rejects, max_rate_hz=None)
        self._order_lock = threading.Lock()  # push() may be called from several server threads

    def start(self) -> "ApiSource":
        return self

    def stop(self, timeout_s: float = 0.0) -> None:
        pass

    def push(self, body: bytes | str | dict) -> SkeletonFrame:
        received = time.monotonic()
        try:
            if not isinstance(body, (bytes, bytearray, memoryview, str, dict)):
                raise FrameError("bad_json", f"expected a JSON object (bytes, str or dict), got {type(body).__name__}")
            frame = parse_frame(body, max_bytes=self.max_bytes)
        except FrameError as exc:
            self._reject(exc)
            raise
        with self._order_lock:
            err = self._order.order_error(frame.sensor, frame.t_s, received)
            if err is not None:
                self._reject(err)
                raise err
            st = self._order._stream(frame.sensor, received)
            if st is not None:
                st.last_t, st.last_seen_s = frame.t_s, received
        self.rejects.accept()
        self.frames += 1
        self.last_received_s = received
        self._sink(frame, received)
        return frame


__all__ = ["UdpSource", "OscSource", "FileSource", "ApiSource", "OSC_STATES", "UDP_BUFFER_BYTES", "Intake", "AllowList",
           "DEFAULT_MAX_RATE_HZ"]
