"""The UDP source: one ``skel/1`` JSON object per datagram, through the bounded intake
(:mod:`app.skeleton.intake`), with the kernel's drops of the socket counted too (Linux)."""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time

from app.errors import ParamError
from app.skeleton.format import MAX_DATAGRAM_BYTES, FrameError, RejectCounter, parse_frame
from app.skeleton.intake import COST_BYTES, DEFAULT_MAX_RATE_HZ, Intake, _allow_list, _Buckets
from app.skeleton.source_base import _ThreadedSource

log = logging.getLogger(__name__)

UDP_BUFFER_BYTES = 65535 + 1  # one more than any UDP payload: a full buffer means "too big"
DEFAULT_UDP_DATAGRAM_HZ = 300.0  # skel/1 datagrams per second per sender before decoding (10x a Kinect)
DEFAULT_UDP_TOTAL_HZ = 1200.0  # ... and for all senders together (bounds the decoding CPU: ~6 % of a core)
DRAIN_BATCH = 256  # datagrams read per batch before the slots are delivered
UDP_RCVBUF_BYTES = 1 << 20  # socket receive buffer asked for (the kernel caps it at net.core.rmem_max)
KERNEL_DROPS_EVERY_S = 0.5  # how often the kernel's drop count of the socket is read (Linux)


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


class UdpSource(_ThreadedSource):
    """A daemon thread reading one ``skel/1`` JSON frame per datagram on ``host:port``, through
    the bounded intake of :mod:`app.skeleton.intake`.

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
        self._buf = bytearray(UDP_BUFFER_BYTES)
        self._view = memoryview(self._buf)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._sock, selectors.EVENT_READ)

    def _where(self) -> str:
        return str(self.port)

    def _close(self) -> None:
        self._sel.close()
        try:
            self._sock.close()
        except OSError:
            pass

    def stats(self) -> dict:
        return {**super().stats(), "datagrams": self.datagrams, "kernel_drops": self.kernel_drops,
                "allow": None if self.allow is None else repr(self.allow), "intake": self.intake.stats()}

    def _run(self) -> None:
        next_drops_s = time.monotonic() + KERNEL_DROPS_EVERY_S
        try:
            while not self._stop.is_set():
                if self._kernel_drops0 is not None and time.monotonic() >= next_drops_s:
                    next_drops_s = time.monotonic() + KERNEL_DROPS_EVERY_S
                    self.count_kernel_drops()
                self.poll()
        finally:
            self.count_kernel_drops()

    def poll(self, timeout_s: float | None = None) -> int:
        """One turn of the receiving loop: wait up to ``timeout_s`` for datagrams (None:
        ``poll_s``, cut short when a waiting slot falls due on the clock), read one batch
        through the checks into the slots, and hand the due slots to the sink; returns how many
        were delivered. The thread of :meth:`start` runs this until :meth:`stop`; without a
        thread, the caller drives the source turn by turn (a test, on its own clock)."""
        if timeout_s is None:
            timeout_s = self._poll_s
            due = self.intake.next_due()
            if due is not None:
                timeout_s = min(timeout_s, max(0.0, due - self._clock()))
        try:
            ready = self._sel.select(timeout_s)
        except (OSError, ValueError):
            if self._stop.is_set():
                return 0
            raise
        if ready:
            self._drain(self._buf, self._view)
        try:
            return self.intake.deliver_due(self._clock())
        except Exception as exc:  # noqa: BLE001  (never die on input)
            log.exception("udp source: unexpected error delivering a frame")
            self._reject("internal", f"unexpected {type(exc).__name__}: {exc}")
            return 0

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


__all__ = ["UdpSource", "UDP_BUFFER_BYTES"]
