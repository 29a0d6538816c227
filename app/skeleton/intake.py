"""The bounded intake of the network sources: latest-frame-wins slots with the per-stream ``t``
order (:class:`Intake`), token buckets per sender and for all senders (:class:`_Buckets`), and
the sender allow-list (:class:`AllowList`).

A sender can flood the port, but the sink never sees more than ``max_rate_hz`` frames per second
per *stream* (a stream = one sender address and sensor for UDP; one sensor and body set for
OSC), and every datagram that is not delivered is counted in the reject counter by reason (on
Linux even those the kernel dropped because the socket's buffer was full: ``kernel``, read from
/proc/net/udp; see :mod:`app.skeleton.udp`):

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
(``pending``: frames in slots). At most :data:`MAX_STREAMS` streams are held (a new one beyond
that, while all are busy, is dropped as ``senders``). :class:`~app.skeleton.file.FileSource`
and :class:`~app.skeleton.api.ApiSource` check the ``t`` order too (per sensor, with an
:class:`Intake` without rate limit) but are not rate limited (a file replays at its own pace;
the API has its own bounds).
"""

from __future__ import annotations

import ipaddress
import math

from app.errors import ParamError
from app.skeleton.format import FrameError, RejectCounter

DEFAULT_MAX_RATE_HZ = 120.0  # frames per second per stream handed to the sink (Kinect: 30)
FORGET_AFTER_S = 1.0  # a stream silent this long is forgotten (its t order starts again)
MAX_STREAMS = 64  # streams (sender+sensor) held at once
MAX_SENDERS = 1024  # token buckets held at once (beyond: one shared bucket)
BUCKET_BURST_S = 0.05  # a sender may burst this many seconds' worth of its datagram budget ...
COST_BYTES = 4096  # a datagram costs 1 + len // COST_BYTES tokens (decoding is ~linear in size)
BUCKET_MIN_BURST = 2 * (1 + 65536 // COST_BYTES)  # ... and at least two of the largest datagrams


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


__all__ = ["Intake", "AllowList", "DEFAULT_MAX_RATE_HZ", "FORGET_AFTER_S", "MAX_STREAMS", "COST_BYTES"]
