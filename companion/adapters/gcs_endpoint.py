"""A ground-station endpoint on the asyncio loop: raw MAVLink frames out, parsed frames in, nothing blocks.

As mavlink-router does, nothing is queued without bound: a UDP datagram the kernel will not take is dropped, a
TCP client or serial radio that does not keep up has at most ``max_queue_bytes`` waiting and whole frames beyond
that are dropped (never part of one); every drop is counted. A ground station that goes away and comes back is
served again: UDP needs nothing, a TCP client is accepted again, an outgoing TCP connection and a serial device are
retried every second.

URLs as pymavlink spells them: ``udpout:HOST:PORT`` (send there; only that address may answer), ``udpin:HOST:PORT``
(listen; send to every peer heard within ``peer_timeout_s``), ``tcpin:HOST:PORT`` (listen; up to 8 clients),
``tcp:HOST:PORT`` (connect out), or a serial device ``/dev/ttyUSB0``.

A udpin peer is an address that sent a frame the receiver vouches for (``on_message`` returning anything but False:
with signing, a good signature), not any datagram: bytes from fresh ports neither get our stream nor push a ground
station out of the table. A full table takes a newcomer only in place of a peer silent for ``peer_timeout_s``.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import socket
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from enum import StrEnum

from companion.adapters.mavlink_dialect import mavlink


class EndpointCounter(StrEnum):
    """The endpoint's counters, each after the owner's prefix (the service's ``gcs.``)."""

    CLIENT_CONNECTED = "client_connected"
    CLIENT_LOST = "client_lost"
    CLIENT_REFUSED = "client_refused"
    PEER_REFUSED = "peer_refused"
    REOPEN_FAILED = "reopen_failed"
    RX_BYTES = "rx_bytes"
    RX_ERROR = "rx_error"
    RX_HANDLER_ERROR = "rx_handler_error"
    RX_PARSE_ERROR = "rx_parse_error"
    TX = "tx"
    TX_BYTES = "tx_bytes"
    TX_DROPPED = "tx_dropped"
    TX_NO_PEER = "tx_no_peer"
    TX_REFUSED = "tx_refused"


log = logging.getLogger("companion.onboard.gcs")

MAX_TCP_CLIENTS = 8
MAX_UDP_PEERS = 16
RETRY_S = 1.0
_DROP_ERRNOS = (errno.EAGAIN, errno.EWOULDBLOCK, errno.ENOBUFS, errno.EMSGSIZE)


def _parser():
    p = mavlink.MAVLink(None)
    p.robust_parsing = True  # garbage comes back as BAD_DATA instead of an exception
    return p


class _Stream:
    """One byte stream (a TCP connection or a serial device) with its bounded output buffer and its parser."""

    def __init__(self, fd: int, owner, name: str, sock: socket.socket | None = None, serial=None) -> None:
        self.fd, self.owner, self.name, self.sock, self.serial = fd, owner, name, sock, serial
        self.out = bytearray()
        self.parser = _parser()
        self.writing = False

    def _write(self, data) -> int:
        return self.sock.send(data) if self.sock is not None else os.write(self.fd, data)

    def _read(self) -> bytes:
        return self.sock.recv(65536) if self.sock is not None else os.read(self.fd, 65536)

    def send(self, frame: bytes) -> None:
        c, p = self.owner.counters, self.owner.prefix
        if len(self.out) + len(frame) > self.owner.max_queue_bytes:
            c[p + EndpointCounter.TX_DROPPED] += 1  # the peer is not keeping up: drop the whole frame
            return
        self.out += frame
        self.flush()

    def flush(self) -> None:
        if self.out:
            try:
                n = self._write(self.out)
            except BlockingIOError:
                n = 0
            except OSError as e:
                self.owner._stream_failed(self, str(e))
                return
            del self.out[:n]
            self.owner.counters[self.owner.prefix + EndpointCounter.TX_BYTES] += n
        want = bool(self.out)
        if want != self.writing and self.owner.loop is not None:
            if want:
                self.owner.loop.add_writer(self.fd, self.flush)
            else:
                self.owner.loop.remove_writer(self.fd)
            self.writing = want

    def readable(self) -> None:
        try:
            data = self._read()
        except BlockingIOError:
            return
        except OSError as e:
            self.owner._stream_failed(self, str(e))
            return
        if not data:
            self.owner._stream_failed(self, "closed by the peer")
            return
        self.owner._deliver(self.parser, data, self.name)

    def close(self) -> None:
        loop = self.owner.loop
        if loop is not None:
            with contextlib.suppress(Exception):
                loop.remove_reader(self.fd)
            if self.writing:
                with contextlib.suppress(Exception):
                    loop.remove_writer(self.fd)
        self.writing = False
        with contextlib.suppress(Exception):
            (self.sock or self.serial).close()


class Endpoint:
    """See the module docstring. ``on_message(msg, source)`` receives every parsed frame (BAD_DATA included) and
    returns False when the frame does not make its sender a peer."""

    def __init__(
        self,
        url: str,
        on_message: Callable[[object, str], bool | None],
        counters: Counter,
        baud: int = 57600,
        max_queue_bytes: int = 65536,
        peer_timeout_s: float = 10.0,
        prefix: str = "gcs.",
    ) -> None:
        self.url, self.on_message, self.counters, self.baud = url, on_message, counters, baud
        self.max_queue_bytes, self.peer_timeout_s, self.prefix = max_queue_bytes, peer_timeout_s, prefix
        self.kind, _, rest = url.partition(":") if not url.startswith("/") else ("serial", "", url)
        self.addr: tuple[str, int] | None = None
        if self.kind != "serial":
            host, _, port = rest.rpartition(":")
            self.addr = (host, int(port))
        self.loop = None
        self._sock: socket.socket | None = None  # UDP socket, or the TCP listening socket
        self._streams: list[_Stream] = []
        self._peers: OrderedDict[tuple, float] = OrderedDict()  # udpin: peer → last heard (monotonic)
        self._udp_parsers: OrderedDict[tuple, object] = OrderedDict()
        self._connecting: socket.socket | None = None
        self._next_retry = 0.0

    # -- life cycle ------------------------------------------------------------------------------------
    def open(self) -> None:
        """Bind or listen (no event loop needed yet). Raises ``ValueError`` with one line when that cannot work
        (address in use, bad host); a TCP server or radio that is not there yet is retried once attached."""
        try:
            if self.kind in ("udpout", "udpin"):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.setblocking(False)
                if self.kind == "udpin":
                    s.bind(self.addr)
                else:
                    s.connect(self.addr)  # the kernel then delivers only that address's datagrams to us
                self._sock = s
            elif self.kind == "tcpin":
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.setblocking(False)
                s.bind(self.addr)
                s.listen(MAX_TCP_CLIENTS)
                self._sock = s
            elif self.kind not in ("tcp", "serial"):
                raise ValueError(f"unsupported ground-station link {self.url!r}")
        except OSError as e:
            self.close()
            raise ValueError(f"cannot open ground-station link {self.url!r}: {e.strerror or e}") from None

    def attach(self, loop) -> None:
        """Start serving on ``loop``."""
        self.loop = loop
        if self._sock is not None:
            loop.add_reader(self._sock.fileno(), self._udp_readable if self.kind != "tcpin" else self._accept)
        else:
            self._reconnect()
        log.info("ground station: %s", self.url)

    def close(self) -> None:
        for st in list(self._streams):
            st.close()
        self._streams.clear()
        if self._connecting is not None:
            with contextlib.suppress(Exception):
                self.loop.remove_writer(self._connecting.fileno())
            self._connecting.close()
            self._connecting = None
        if self._sock is not None:
            if self.loop is not None:
                with contextlib.suppress(Exception):
                    self.loop.remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None
        self.loop = None

    def tick(self, now: float) -> None:
        """Periodic work: retry an outgoing TCP connection or a serial device."""
        if (
            self.loop is not None
            and self.kind in ("tcp", "serial")
            and not self._streams
            and self._connecting is None
            and now >= self._next_retry
        ):
            self._reconnect()

    @property
    def peers(self) -> int:
        """Ground stations that currently get our frames."""
        if self.kind == "udpout":
            return 1
        if self.kind == "udpin":
            now = time.monotonic()
            return sum(1 for t in self._peers.values() if now - t <= self.peer_timeout_s)
        return len(self._streams)

    # -- output ----------------------------------------------------------------------------------------
    def send(self, frame: bytes) -> None:
        """Write one frame to every peer, or drop it (counted)."""
        c, p = self.counters, self.prefix
        s = self._sock
        if s is None and self.kind in ("udpout", "udpin"):
            c[p + EndpointCounter.TX_NO_PEER] += 1  # closed
            return
        if self.kind == "udpout":
            try:
                s.send(frame)
                c[p + EndpointCounter.TX] += 1
            except ConnectionRefusedError:
                c[p + EndpointCounter.TX_REFUSED] += 1  # nobody listens there (yet): the ground station is away
            except OSError as e:
                c[p + ("tx_dropped" if e.errno in _DROP_ERRNOS else "tx_error")] += 1
            return
        if self.kind == "udpin":
            now = time.monotonic()
            sent = False
            for addr, t in self._peers.items():
                if now - t > self.peer_timeout_s:
                    continue
                try:
                    s.sendto(frame, addr)
                    sent = True
                except OSError as e:
                    c[p + ("tx_dropped" if e.errno in _DROP_ERRNOS else "tx_error")] += 1
            c[p + ("tx" if sent else "tx_no_peer")] += 1
            return
        if not self._streams:
            c[p + EndpointCounter.TX_NO_PEER] += 1
            return
        for st in list(self._streams):
            st.send(frame)
        c[p + EndpointCounter.TX] += 1

    # -- input -----------------------------------------------------------------------------------------
    def _deliver(self, parser, data: bytes, source: str, addr: tuple | None = None) -> None:
        self.counters[self.prefix + EndpointCounter.RX_BYTES] += len(data)
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception as e:  # pymavlink raises on some corrupt input even when robust
            self.counters[self.prefix + EndpointCounter.RX_PARSE_ERROR] += 1
            log.debug("ground station parse error: %s", e)
            return
        for m in msgs:
            try:
                vouched = self.on_message(m, source) is not False and m.get_type() != "BAD_DATA"
            except Exception:  # one bad request must not stop the link; counted and logged
                self.counters[self.prefix + EndpointCounter.RX_HANDLER_ERROR] += 1
                log.exception("ground-station frame %s from %s", m.get_type(), source)
                continue
            if vouched and addr is not None:
                self._admit(addr)

    def _admit(self, addr: tuple) -> None:
        """udpin: ``addr`` sent a frame its receiver vouched for: it gets our frames (see the module docstring)."""
        now = time.monotonic()
        if addr not in self._peers:
            if len(self._peers) >= MAX_UDP_PEERS:
                if now - next(iter(self._peers.values())) <= self.peer_timeout_s:  # least recently heard first
                    self.counters[self.prefix + EndpointCounter.PEER_REFUSED] += 1  # every one of them is still heard
                    return
                self._peers.popitem(last=False)
            log.info("ground station heard from %s:%d", *addr)
        self._peers[addr] = now
        self._peers.move_to_end(addr)

    def _udp_readable(self) -> None:
        for _ in range(256):  # bounded: never starve the loop
            try:
                data, addr = self._sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                self.counters[self.prefix + EndpointCounter.TX_REFUSED] += 1
                continue
            except OSError as e:
                self.counters[self.prefix + EndpointCounter.RX_ERROR] += 1
                log.debug("ground station receive error: %s", e)
                return
            parser = self._udp_parsers.get(addr)
            if parser is None:
                parser = self._udp_parsers[addr] = _parser()
                if len(self._udp_parsers) > MAX_UDP_PEERS:
                    self._udp_parsers.popitem(last=False)
            self._deliver(parser, data, f"{addr[0]}:{addr[1]}", addr if self.kind == "udpin" else None)

    def _accept(self) -> None:
        try:
            conn, addr = self._sock.accept()
        except OSError:
            return
        if len(self._streams) >= MAX_TCP_CLIENTS:
            self.counters[self.prefix + EndpointCounter.CLIENT_REFUSED] += 1
            conn.close()
            return
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._add_stream(_Stream(conn.fileno(), self, f"{addr[0]}:{addr[1]}", sock=conn))
        self.counters[self.prefix + EndpointCounter.CLIENT_CONNECTED] += 1
        log.info("ground station connected from %s:%d", *addr)

    def _add_stream(self, st: _Stream) -> None:
        self._streams.append(st)
        self.loop.add_reader(st.fd, st.readable)

    def _stream_failed(self, st: _Stream, why: str) -> None:
        if st not in self._streams:
            return
        self._streams.remove(st)
        st.close()
        self.counters[self.prefix + EndpointCounter.CLIENT_LOST] += 1
        log.info("ground station %s gone (%s)", st.name, why)
        self._next_retry = time.monotonic() + RETRY_S

    def _reconnect(self) -> None:
        self._next_retry = time.monotonic() + RETRY_S
        if self.kind == "serial":
            try:
                import serial

                dev = serial.Serial(self.url, self.baud, timeout=0, write_timeout=0)
            except Exception as e:  # serial.SerialException and OSError: the radio is not there (yet)
                self.counters[self.prefix + EndpointCounter.REOPEN_FAILED] += 1
                log.debug("cannot open %s: %s", self.url, e)
                return
            fd = dev.fileno()
            os.set_blocking(fd, False)
            self._add_stream(_Stream(fd, self, self.url, serial=dev))
            return
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        err = s.connect_ex(self.addr)
        if err not in (0, errno.EINPROGRESS):
            s.close()
            self.counters[self.prefix + EndpointCounter.REOPEN_FAILED] += 1
            return
        self._connecting = s
        self.loop.add_writer(s.fileno(), self._connected)

    def _connected(self) -> None:
        s, self._connecting = self._connecting, None
        self.loop.remove_writer(s.fileno())
        err = s.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err:
            s.close()
            self.counters[self.prefix + EndpointCounter.REOPEN_FAILED] += 1
            return
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._add_stream(_Stream(s.fileno(), self, self.url, sock=s))
        self.counters[self.prefix + EndpointCounter.CLIENT_CONNECTED] += 1
        log.info("ground station %s connected", self.url)
