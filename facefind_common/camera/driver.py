"""PTZ camera driver: VISCA transports (RS-232 / serial URLs, raw TCP, VISCA over IP) and PTZCamera.

Transports only move packets. PTZCamera owns the protocol rules:
- one command in flight until its ACK or error has come back (socket numbers are ambiguous otherwise);
- each completion is matched to its socket (over UDP also to its sequence number);
- "command buffer full" (error 03) backs off and retries: it means "busy", not "failed";
- every read has a deadline: a silent camera raises CameraTimeout, a closed link LinkDown, never a hang;
- over UDP a silent command is retransmitted with the SAME sequence number, so a camera that already ran
  it answers "sequence number error" instead of running a relative move twice.

PTZCamera is blocking and meant for one control loop; its public methods hold a lock, so a second thread
(e.g. a health probe calling position()) is safe but waits.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import logging
import select
import socket
import threading
import time
import urllib.parse
from dataclasses import dataclass

import serial

from facefind_common.camera.visca import (
    CONTROL_ERROR_SEQUENCE,
    CONTROL_RESET,
    ERR_BUFFER_FULL,
    ERR_CANCELED,
    ERR_NO_SOCKET,
    EVI_D70,
    IP_CONTROL,
    IP_CONTROL_REPLY,
    IP_INQUIRY,
    IP_REPLY,
    PAPER_LIMITS,
    SEQ_MODULO,
    VISCA_IP_PORT,
    AbsolutePosition,
    Ack,
    AddressSet,
    AddressSetReply,
    CameraError,
    CameraModel,
    Cancel,
    Completion,
    Direction,
    Drive,
    ErrorReply,
    Home,
    IFClear,
    IFClearEcho,
    InquiryReply,
    PacketFramer,
    PanTiltPositionInquiry,
    ProtocolError,
    RelativePosition,
    Reset,
    SoftLimits,
    ViscaError,
    ZoomDirect,
    ZoomPositionInquiry,
    encode,
    hexs,
    ip_pack,
    ip_unpack,
    parse_reply,
)

log = logging.getLogger(__name__)

_POLL_S = 0.02  # pyserial read timeout; bounds how far a deadline can overshoot


class CameraTimeout(ViscaError, TimeoutError):
    """The camera did not answer within the deadline (link up, camera silent or replies lost)."""


class LinkDown(ViscaError, ConnectionError):
    """The link to the camera is closed or cannot be opened. PTZCamera.reconnect() reopens it."""


class CameraBusy(CameraTimeout):
    """The camera kept answering 'command buffer full' for longer than busy_timeout_s."""


class OutOfRange(ViscaError, ValueError):
    """A move would leave the soft limits; nothing was sent."""

    def __init__(self, message: str, target: tuple[int, int]):
        super().__init__(message)
        self.target = target


@dataclass(frozen=True)
class DriverConfig:
    baud: int = 9600  # RS-232 links: 9600 8N1 (the EVI-D70 also does 38400)
    connect_timeout_s: float = 3.0
    write_timeout_s: float = 1.0
    ack_timeout_s: float = 1.0  # command -> ACK/error, inquiry -> reply, on stream links
    udp_retry_s: float = 0.2  # UDP: retransmit with the same sequence number after this much silence
    udp_retries: int = 4
    completion_factor: float = 2.0  # completion deadline = factor * modelled move time + margin
    completion_margin_s: float = 2.0
    busy_backoff_s: float = 0.01  # first pause after 'buffer full', doubling up to busy_backoff_max_s
    busy_backoff_max_s: float = 0.2
    busy_timeout_s: float = 10.0
    pan_speed: int | None = None  # None: the model's fastest
    tilt_speed: int | None = None
    init_link: bool = True  # on open: Address Set + broadcast IF_Clear (serial) / IF_Clear (IP), position
    auto_reconnect: bool = True  # a call after LinkDown reopens the link; the failed call is not replayed


# ----------------------------------------------------------------------------------------- transports

@dataclass(frozen=True)
class Received:
    packet: bytes  # one VISCA packet, or a VISCA-over-IP control payload when `control`
    seq: int | None = None  # VISCA over IP: the sequence number the camera echoed
    control: bool = False


class Transport:
    """Moves whole VISCA packets. recv() returns None when nothing came before the timeout."""

    name = "transport"
    retransmits = False  # UDP: send() may be repeated with resend() (same sequence number)
    broadcast = False  # a daisy chain: 88 broadcasts (Address Set, IF_Clear) are answered

    def __init__(self):
        self.malformed = 0

    def open(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def send(self, packet: bytes, inquiry: bool = False) -> int | None:
        raise NotImplementedError

    def resend(self) -> None:
        raise NotImplementedError(f"{self.name} does not retransmit")

    def recv(self, timeout: float) -> Received | None:
        raise NotImplementedError

    def drain(self) -> int:
        """Discard what has already arrived; returns the number of packets dropped."""
        n = 0
        while self.recv(0.0) is not None:
            n += 1
        return n


class _StreamTransport(Transport):
    """Shared framing for byte-stream links (serial, TCP): packets end at FF."""

    def __init__(self):
        super().__init__()
        self._framer = PacketFramer()
        self._ready: collections.deque[bytes] = collections.deque()

    def _read_some(self, timeout: float) -> bytes:
        raise NotImplementedError

    def recv(self, timeout: float) -> Received | None:
        deadline = time.monotonic() + timeout
        while not self._ready:
            data = self._read_some(max(0.0, deadline - time.monotonic()))
            if data:
                before = self._framer.dropped_bytes
                self._ready.extend(self._framer.feed(data))
                self.malformed += self._framer.dropped_bytes != before
            elif time.monotonic() >= deadline:
                return None
        return Received(self._ready.popleft())

    def _reset_framing(self) -> None:
        self._framer.clear()
        self._ready.clear()


class SerialTransport(_StreamTransport):
    """RS-232 through pyserial: /dev/tty*, COMn, socket://host:port, rfc2217://host:port, loop://."""

    broadcast = True

    def __init__(self, url: str, baud: int = 9600, write_timeout_s: float = 1.0):
        super().__init__()
        self.url, self.baud, self.write_timeout_s = url, baud, write_timeout_s
        self.name = f"serial {url} @ {baud} 8N1"
        self._port: serial.SerialBase | None = None

    def open(self) -> None:
        self.close()
        # pyserial's rfc2217 client refuses write_timeout (NotImplementedError); its writes go to a socket.
        write_timeout = None if self.url.lower().startswith("rfc2217:") else self.write_timeout_s
        try:
            port = serial.serial_for_url(
                self.url, do_not_open=True, baudrate=self.baud, bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE, timeout=_POLL_S,
                write_timeout=write_timeout)
            port.open()
        except (serial.SerialException, OSError, ValueError) as e:
            raise LinkDown(f"cannot open {self.name}: {e}") from e
        self._port = port
        self._reset_framing()

    def close(self) -> None:
        if self._port is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                self._port.close()
            self._port = None

    def _live(self) -> serial.SerialBase:
        if self._port is None:
            raise LinkDown(f"{self.name} is closed")
        return self._port

    def send(self, packet: bytes, inquiry: bool = False) -> None:
        try:
            self._live().write(packet)
        except (serial.SerialException, OSError) as e:  # SerialTimeoutException is a SerialException
            raise LinkDown(f"write to {self.name} failed: {e}") from e

    def _read_some(self, timeout: float) -> bytes:
        port = self._live()
        deadline = time.monotonic() + timeout
        try:
            while True:
                data = port.read(max(1, port.in_waiting))
                if data or time.monotonic() >= deadline:
                    return data
        except (serial.SerialException, OSError) as e:
            raise LinkDown(f"read from {self.name} failed: {e}") from e


class TCPTransport(_StreamTransport):
    """Raw VISCA over TCP (PTZOptics style, no header)."""

    def __init__(self, host: str, port: int, connect_timeout_s: float = 3.0, write_timeout_s: float = 1.0):
        super().__init__()
        self.host, self.port = host, port
        self.connect_timeout_s, self.write_timeout_s = connect_timeout_s, write_timeout_s
        self.name = f"visca-tcp://{host}:{port}"
        self._sock: socket.socket | None = None

    def open(self) -> None:
        self.close()
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as e:
            raise LinkDown(f"cannot connect to {self.name}: {e}") from e
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        self._reset_framing()

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _live(self) -> socket.socket:
        if self._sock is None:
            raise LinkDown(f"{self.name} is closed")
        return self._sock

    def send(self, packet: bytes, inquiry: bool = False) -> None:
        sock = self._live()
        try:
            sock.settimeout(self.write_timeout_s)
            sock.sendall(packet)
        except OSError as e:
            raise LinkDown(f"send to {self.name} failed: {e}") from e

    def _read_some(self, timeout: float) -> bytes:
        sock = self._live()
        try:
            ready, _, _ = select.select([sock], [], [], timeout)
            if not ready:
                return b""
            data = sock.recv(4096)
        except OSError as e:
            raise LinkDown(f"read from {self.name} failed: {e}") from e
        if not data:
            raise LinkDown(f"{self.name} closed by the camera")
        return data


class UDPTransport(Transport):
    """VISCA over IP: UDP datagrams with Sony's 8-byte header; RESETs the sequence number on open."""

    retransmits = True

    def __init__(self, host: str, port: int = VISCA_IP_PORT, reset_timeout_s: float = 0.3,
                 reset_tries: int = 5):
        super().__init__()
        self.host, self.port = host, port
        self.reset_timeout_s, self.reset_tries = reset_timeout_s, reset_tries
        self.name = f"visca-udp://{host}:{port}"
        self._sock: socket.socket | None = None
        self._seq = 0
        self._last: bytes | None = None
        self._ready: collections.deque[Received] = collections.deque()

    def open(self) -> None:
        self.close()
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.connect((self.host, self.port))
        except OSError as e:
            raise LinkDown(f"cannot open {self.name}: {e}") from e
        self._sock = sock
        self._ready.clear()
        self._seq = 0
        reset = ip_pack(IP_CONTROL, 0, CONTROL_RESET)
        for _ in range(self.reset_tries):
            self._send_raw(reset)
            deadline = time.monotonic() + self.reset_timeout_s
            while (left := deadline - time.monotonic()) > 0:
                rx = self._recv_datagram(left)
                if rx is not None and rx.control and rx.packet == CONTROL_RESET:
                    self._ready.clear()  # anything before the RESET reply belongs to an older session
                    return
        self.close()
        raise LinkDown(f"no VISCA-over-IP camera answered RESET at {self.name}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _send_raw(self, datagram: bytes) -> None:
        if self._sock is None:
            raise LinkDown(f"{self.name} is closed")
        try:
            self._sock.send(datagram)
        except OSError as e:
            raise LinkDown(f"send to {self.name} failed: {e}") from e

    def send(self, packet: bytes, inquiry: bool = False) -> int:
        self._seq = (self._seq + 1) % SEQ_MODULO
        self._last = ip_pack(IP_INQUIRY if inquiry else 0x0100, self._seq, packet)
        self._send_raw(self._last)
        return self._seq

    def resend(self) -> None:
        if self._last is None:
            raise ViscaError("nothing to retransmit")
        self._send_raw(self._last)

    def _recv_datagram(self, timeout: float) -> Received | None:
        if self._sock is None:
            raise LinkDown(f"{self.name} is closed")
        try:
            ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout))
            if not ready:
                return None
            datagram = self._sock.recv(2048)
        except ConnectionRefusedError as e:  # ICMP port unreachable: nobody listens there
            raise LinkDown(f"{self.name}: port unreachable") from e
        except OSError as e:
            raise LinkDown(f"read from {self.name} failed: {e}") from e
        try:
            msg = ip_unpack(datagram)
        except ProtocolError as e:
            self.malformed += 1
            log.debug("dropped malformed datagram: %s", e)
            return None
        if msg.payload_type in (IP_CONTROL, IP_CONTROL_REPLY):
            return Received(msg.payload, msg.seq, control=True)
        if msg.payload_type != IP_REPLY:
            self.malformed += 1
            return None
        framer = PacketFramer()
        packets = framer.feed(msg.payload)
        if not packets or framer.dropped_bytes:
            self.malformed += 1
            return None
        self._ready.extend(Received(p, msg.seq) for p in packets[1:])
        return Received(packets[0], msg.seq)

    def recv(self, timeout: float) -> Received | None:
        if self._ready:
            return self._ready.popleft()
        deadline = time.monotonic() + timeout
        while True:
            rx = self._recv_datagram(deadline - time.monotonic())
            if rx is not None:
                return rx
            if time.monotonic() >= deadline:
                return None


SERIAL_SCHEMES = ("", "socket", "rfc2217", "loop", "spy", "hwgrep", "alt")


def open_transport(url: str, config: DriverConfig | None = None) -> Transport:
    """A (not yet opened) transport for `url`; the scheme picks it:

    /dev/ttyUSB0, COM3, socket://h:p, rfc2217://h:p, loop://  -> RS-232 via pyserial at config.baud 8N1
    visca-udp://host[:52381]                                  -> VISCA over IP (Sony header)
    visca-tcp://host:port                                     -> raw VISCA over TCP
    """
    cfg = config or DriverConfig()
    parts = urllib.parse.urlsplit(url)
    scheme = parts.scheme.lower()
    if len(scheme) == 1:  # a Windows drive letter, not a scheme
        scheme = ""
    if scheme == "visca-udp":
        return UDPTransport(parts.hostname or "127.0.0.1", parts.port or VISCA_IP_PORT)
    if scheme == "visca-tcp":
        if not parts.hostname or not parts.port:
            raise ValueError(f"{url!r}: visca-tcp needs host and port (visca-tcp://host:port)")
        return TCPTransport(parts.hostname, parts.port, cfg.connect_timeout_s, cfg.write_timeout_s)
    if scheme in SERIAL_SCHEMES:
        return SerialTransport(url, cfg.baud, cfg.write_timeout_s)
    raise ValueError(f"{url!r}: unknown transport scheme {scheme!r} (serial path, socket://, rfc2217://, "
                     f"visca-udp://, visca-tcp://)")


# ------------------------------------------------------------------------------------------- camera

@dataclass
class Pending:
    """A command the camera accepted (or may have accepted) and has not yet finished."""

    packet: bytes
    socket: int | None  # None when the ACK was lost (UDP): the completion is matched by `seq`
    seq: int | None
    sent_at: float
    deadline: float
    done: bool = False
    error: ErrorReply | None = None
    failure: str | None = None  # 'link down', 'cleared', 'timeout'

    @property
    def finished(self) -> bool:
        return self.done or self.error is not None or self.failure is not None


@dataclass
class DriverStats:
    commands: int = 0
    inquiries: int = 0
    retransmits: int = 0
    sequence_errors: int = 0  # UDP: the camera already had the retransmitted message
    buffer_full: int = 0
    malformed: int = 0  # replies that were not VISCA (dropped)
    unexpected: int = 0  # well-formed replies nobody waited for (dropped)
    stale_dropped: int = 0  # replies drained before a command after a timeout
    timeouts: int = 0
    reconnects: int = 0


@dataclass
class _Inflight:
    kind: str  # 'command' | 'inquiry' | 'cancel' | 'if_clear' | 'if_clear_broadcast' | 'address_set'
    seq: int | None = None
    result: object = None


_SEQUENCE_REPEAT = object()  # UDP: the camera says it has seen this sequence number


def _locked(method):
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)
    return wrapper


class PTZCamera:
    """A VISCA pan/tilt/zoom camera. Angles in radians (pan right +, tilt up +), speeds as VISCA bytes.

    `url_or_transport`: a URL for open_transport() or a Transport. The link opens in the constructor.
    `soft_limits`: moves whose target leaves them raise OutOfRange and send nothing (None: no limits).
    """

    def __init__(self, url_or_transport: str | Transport, model: CameraModel = EVI_D70, address: int = 1,
                 config: DriverConfig | None = None, soft_limits: SoftLimits | None = PAPER_LIMITS):
        if not 1 <= address <= 7:
            raise ValueError(f"camera address {address} is not 1-7")
        self.config = config or DriverConfig()
        self.model, self.address, self.soft_limits = model, address, soft_limits
        self.transport = (open_transport(url_or_transport, self.config) if isinstance(url_or_transport, str)
                          else url_or_transport)
        self.stats = DriverStats()
        self._lock = threading.RLock()
        self._pending: list[Pending] = []
        self._inflight: _Inflight | None = None
        self._target: tuple[int, int] | None = None  # where the camera is or is going, in units
        self._link_down = True
        self._closed = False  # close() was called: no auto-reconnect
        self._dirty = False  # a timeout happened: late replies may still arrive, drain before sending
        try:
            self._open()
        except BaseException:
            self.transport.close()
            raise

    # ---------------------------------------------------------------------------------- link

    def _open(self) -> None:
        self.transport.open()
        self._link_down = False
        self._dirty = False
        self._pending.clear()
        self._target = None
        if self.config.init_link:
            if self.transport.broadcast and (n := self.address_set()) < self.address:
                self.transport.close()
                self._link_down = True
                raise LinkDown(f"Address Set found {n} camera(s) on {self.transport.name}; "
                               f"there is no camera {self.address}")
            self.if_clear()
            self.position_units()  # a known start pose sizes the first completion deadline

    @_locked
    def reconnect(self) -> None:
        """Close and reopen the link. Commands in flight are lost (they fail with 'link down')."""
        self._fail_pending("link down")
        self.transport.close()
        self.stats.reconnects += 1
        self._closed = False
        self._open()

    @_locked
    def close(self) -> None:
        """Close the link; later calls raise LinkDown until reconnect()."""
        self._fail_pending("link down")
        self.transport.close()
        self._link_down = self._closed = True

    def __enter__(self) -> PTZCamera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _ensure_link(self) -> None:
        if self._link_down:
            if self._closed:
                raise LinkDown(f"{self.transport.name} was closed; call reconnect()")
            if not self.config.auto_reconnect:
                raise LinkDown(f"{self.transport.name} is down; call reconnect()")
            self.reconnect()

    def _on_link_down(self) -> None:
        self._link_down = True
        self._fail_pending("link down")
        self.transport.close()

    def _fail_pending(self, why: str) -> None:
        for p in self._pending:
            p.failure = why
        self._pending.clear()
        self._target = None

    # ---------------------------------------------------------------------------------- receive side

    def _match_pending(self, sock: int, seq: int | None) -> Pending | None:
        if seq is not None:
            for p in self._pending:
                if p.seq == seq:
                    return p
        for p in self._pending:
            if p.socket == sock and sock != 0:
                return p
        return None

    def _dispatch(self, rx: Received) -> None:
        inflight = self._inflight
        waiting = inflight is not None and inflight.result is None
        if rx.control:
            if waiting and rx.packet == CONTROL_ERROR_SEQUENCE and rx.seq == inflight.seq:
                self.stats.sequence_errors += 1
                inflight.result = _SEQUENCE_REPEAT
            else:
                self.stats.unexpected += 1
            return
        try:
            reply = parse_reply(rx.packet)
        except ProtocolError as e:
            self.stats.malformed += 1
            log.warning("dropped malformed reply from %s: %s", self.transport.name, e)
            return
        mine = waiting and (rx.seq is None or rx.seq == inflight.seq)
        if hasattr(reply, "address") and reply.address != self.address:
            self.stats.unexpected += 1  # another camera on the chain
            return
        if isinstance(reply, Ack):
            if mine and inflight.kind == "command":
                inflight.result = reply
                return
        elif isinstance(reply, Completion):
            p = self._match_pending(reply.socket, rx.seq)
            if p is not None:
                p.done = True
                self._pending.remove(p)
                return
            if mine and inflight.kind == "command" and rx.seq is not None:
                inflight.result = reply  # UDP: the ACK was lost, the completion made it
                return
            if mine and inflight.kind == "if_clear" and reply.socket == 0:
                inflight.result = reply
                return
        elif isinstance(reply, ErrorReply):
            if mine and inflight.kind == "cancel" and reply.code in (ERR_CANCELED, ERR_NO_SOCKET):
                inflight.result = reply
                p = self._match_pending(reply.socket, None)
                if p is not None and reply.code == ERR_CANCELED:
                    p.error = reply
                    self._pending.remove(p)
                return
            p = self._match_pending(reply.socket, rx.seq) if reply.socket else None
            if p is not None and not (mine and rx.seq is not None):
                p.error = reply  # a command that was accepted failed while running
                self._pending.remove(p)
                return
            if mine and inflight.kind in ("command", "inquiry"):
                inflight.result = reply
                return
        elif isinstance(reply, InquiryReply):
            if mine and inflight.kind == "inquiry":
                inflight.result = reply
                return
        elif isinstance(reply, IFClearEcho):
            if waiting and inflight.kind == "if_clear_broadcast":
                inflight.result = reply
                return
        elif isinstance(reply, AddressSetReply) and waiting and inflight.kind == "address_set":
            inflight.result = reply
            return
        self.stats.unexpected += 1
        log.debug("unexpected reply %s from %s", hexs(rx.packet), self.transport.name)

    def _pump_until(self, done, deadline: float) -> bool:
        """Read and dispatch replies until done() or the deadline; returns done()."""
        try:
            while not done():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                rx = self.transport.recv(left)
                if rx is not None:
                    self._dispatch(rx)
            return True
        except LinkDown:
            self._on_link_down()
            raise
        finally:
            self.stats.malformed += self.transport.malformed
            self.transport.malformed = 0

    # ---------------------------------------------------------------------------------- send side

    def _request(self, packet: bytes, kind: str) -> tuple[object, int | None]:
        """Send one packet; return the camera's first answer (ACK, error, ...) and its UDP seq number."""
        self._ensure_link()
        if self._dirty:
            self.stats.stale_dropped += self._drain()
            self._dirty = False
        inflight = _Inflight(kind)
        self._inflight = inflight
        try:
            retransmit = self.transport.retransmits
            attempts = 1 + self.config.udp_retries if retransmit else 1
            wait_s = self.config.udp_retry_s if retransmit else self.config.ack_timeout_s
            for attempt in range(attempts):
                if attempt == 0:
                    inflight.seq = self._send(packet, inquiry=kind == "inquiry")
                else:
                    self.stats.retransmits += 1
                    self._resend()
                if self._pump_until(lambda: inflight.result is not None, time.monotonic() + wait_s):
                    return inflight.result, inflight.seq
            self.stats.timeouts += 1
            self._dirty = True
            raise CameraTimeout(f"camera {self.address} did not answer {hexs(packet)} within "
                                f"{wait_s * attempts:.2f}s on {self.transport.name}")
        finally:
            self._inflight = None

    def _send(self, packet: bytes, inquiry: bool) -> int | None:
        try:
            return self.transport.send(packet, inquiry=inquiry)
        except LinkDown:
            self._on_link_down()
            raise

    def _resend(self) -> None:
        try:
            self.transport.resend()
        except LinkDown:
            self._on_link_down()
            raise

    def _drain(self) -> int:
        try:
            return self.transport.drain()
        except LinkDown:
            self._on_link_down()
            raise

    def _inquire(self, packet: bytes) -> InquiryReply:
        self.stats.inquiries += 1
        for _ in range(3):
            result, _ = self._request(packet, "inquiry")
            if result is _SEQUENCE_REPEAT:
                continue  # UDP: the reply was lost; ask again with a new sequence number
            if isinstance(result, ErrorReply):
                raise CameraError(result, packet)
            return result
        raise CameraTimeout(f"inquiry {hexs(packet)} kept colliding with sequence numbers")

    def _command(self, packet: bytes, expected_s: float) -> Pending:
        """Send a command until the camera takes it (backing off while its buffer is full)."""
        self.stats.commands += 1
        cfg = self.config
        give_up = time.monotonic() + cfg.busy_timeout_s
        backoff = cfg.busy_backoff_s
        while True:
            result, seq = self._request(packet, "command")
            if not (isinstance(result, ErrorReply) and result.code == ERR_BUFFER_FULL):
                break
            self.stats.buffer_full += 1
            if time.monotonic() + backoff > give_up:
                raise CameraBusy(f"camera {self.address} buffer stayed full for {cfg.busy_timeout_s:.1f}s")
            # Pause, but keep reading: a completion that frees a socket ends the pause early.
            n = len(self._pending)
            self._pump_until(lambda n=n: len(self._pending) < n, time.monotonic() + backoff)
            backoff = min(2 * backoff, cfg.busy_backoff_max_s)
        if isinstance(result, ErrorReply):
            raise CameraError(result, packet)
        now = time.monotonic()
        deadline = now + cfg.completion_factor * expected_s + cfg.completion_margin_s
        if isinstance(result, Completion):  # the ACK was lost but the completion arrived
            return Pending(packet, result.socket, seq, now, deadline, done=True)
        sock = result.socket if isinstance(result, Ack) else None  # None: _SEQUENCE_REPEAT, ACK lost
        pending = Pending(packet, sock, seq, now, deadline)
        self._pending.append(pending)
        return pending

    def _wait(self, pendings: list[Pending], timeout: float | None) -> None:
        if timeout is not None:
            deadline = time.monotonic() + timeout
        else:
            deadline = max((p.deadline for p in pendings), default=time.monotonic())
        if not self._pump_until(lambda: all(p.finished for p in pendings), deadline):
            late = [p for p in pendings if not p.finished]
            for p in late:
                p.failure = "timeout"
                if p in self._pending:
                    self._pending.remove(p)
            self.stats.timeouts += 1
            self._dirty = True
            self._target = None
            p = late[0]
            raise CameraTimeout(f"no completion for {hexs(p.packet)} (socket {p.socket}) within "
                                f"{deadline - p.sent_at:.2f}s on {self.transport.name}")
        for p in pendings:
            if p.error is not None:
                self._target = None
                raise CameraError(p.error, p.packet)
            if p.failure == "link down":
                raise LinkDown(f"{hexs(p.packet)} lost: the link went down")
            if p.failure is not None:
                raise ViscaError(f"{hexs(p.packet)} did not complete: {p.failure}")

    # ---------------------------------------------------------------------------------- public API

    def _speeds(self, speed: int | tuple[int, int] | None) -> tuple[int, int]:
        """speed: None (config/model max), one byte for both axes (tilt capped at its max), or (pan, tilt)."""
        m = self.model
        if speed is None:
            vv = self.config.pan_speed or m.pan_speed_max
            ww = self.config.tilt_speed or m.tilt_speed_max
        elif isinstance(speed, tuple):
            vv, ww = speed
        else:
            vv, ww = speed, min(speed, m.tilt_speed_max)
        m.check_speeds(vv, ww)
        return vv, ww

    def _check_limits(self, pan: int, tilt: int) -> None:
        if self.soft_limits is not None and not self.soft_limits.contains(self.model, pan, tilt):
            (p0, p1), (t0, t1) = self.soft_limits.units(self.model)
            raise OutOfRange(f"target pan {pan} tilt {tilt} units is outside the soft limits "
                             f"pan [{p0}, {p1}] tilt [{t0}, {t1}]; nothing sent", (pan, tilt))

    def _move(self, packet: bytes, target: tuple[int, int] | None, expected_s: float, wait: bool,
              timeout: float | None) -> Pending:
        self._target = None
        pending = self._command(packet, expected_s)
        self._target = target
        if wait:
            self._wait([pending], timeout)
        return pending

    def _expected_move_s(self, target: tuple[int, int], vv: int, ww: int) -> float:
        m = self.model
        if self._target is None:  # unknown start: assume the longest move
            d = (m.pan_limits[1] - m.pan_limits[0], m.tilt_limits[1] - m.tilt_limits[0])
        else:
            d = (target[0] - self._target[0], target[1] - self._target[1])
        return m.move_time_s(d[0], d[1], vv, ww)

    @_locked
    def absolute(self, pan_rad: float, tilt_rad: float, speed: int | tuple[int, int] | None = None, *,
                 wait: bool = True, timeout: float | None = None) -> Pending:
        """Move to (pan, tilt) radians. wait=False returns once the camera ACKed; see wait_completion()."""
        return self.absolute_units(self.model.rad_to_units(pan_rad), self.model.rad_to_units(tilt_rad),
                                   speed, wait=wait, timeout=timeout)

    @_locked
    def absolute_units(self, pan: int, tilt: int, speed: int | tuple[int, int] | None = None, *,
                       wait: bool = True, timeout: float | None = None) -> Pending:
        self._check_limits(pan, tilt)
        vv, ww = self._speeds(speed)
        expected = self._expected_move_s((pan, tilt), vv, ww)
        packet = encode(AbsolutePosition(pan, tilt, vv, ww), self.address)
        return self._move(packet, (pan, tilt), expected, wait, timeout)

    @_locked
    def relative(self, d_pan_rad: float, d_tilt_rad: float, speed: int | tuple[int, int] | None = None, *,
                 wait: bool = True, timeout: float | None = None) -> Pending:
        """Move by (d_pan, d_tilt) radians with the RelativePosition command (checked against soft limits)."""
        return self.relative_units(self.model.rad_to_units(d_pan_rad), self.model.rad_to_units(d_tilt_rad),
                                   speed, wait=wait, timeout=timeout)

    @_locked
    def relative_units(self, d_pan: int, d_tilt: int, speed: int | tuple[int, int] | None = None, *,
                       wait: bool = True, timeout: float | None = None) -> Pending:
        base = self._target if self._target is not None else self.position_units()
        target = (base[0] + d_pan, base[1] + d_tilt)
        self._check_limits(*target)
        vv, ww = self._speeds(speed)
        self._target = base
        expected = self._expected_move_s(target, vv, ww)
        packet = encode(RelativePosition(d_pan, d_tilt, vv, ww), self.address)
        return self._move(packet, target, expected, wait, timeout)

    @_locked
    def position_units(self) -> tuple[int, int]:
        pan, tilt = self._inquire(encode(PanTiltPositionInquiry(), self.address)).pan_tilt()
        if not self._pending:
            self._target = (pan, tilt)
        return pan, tilt

    @_locked
    def position(self) -> tuple[float, float]:
        """The camera's current (pan, tilt) in radians, from the pan-tilt position inquiry."""
        pan, tilt = self.position_units()
        return self.model.units_to_rad(pan), self.model.units_to_rad(tilt)

    @_locked
    def home(self, *, wait: bool = True, timeout: float | None = None) -> Pending:
        m = self.model
        return self._move(encode(Home(), self.address), (0, 0),
                          self._expected_move_s((0, 0), m.pan_speed_max, m.tilt_speed_max), wait, timeout)

    @_locked
    def reset(self, *, wait: bool = True, timeout: float | None = None) -> Pending:
        """Re-initialise pan/tilt. The camera sweeps to its mechanical limits: the soft limits do not hold."""
        m = self.model
        sweep = 2 * m.move_time_s(m.pan_limits[1] - m.pan_limits[0], m.tilt_limits[1] - m.tilt_limits[0],
                                  m.pan_speed_max, m.tilt_speed_max)
        return self._move(encode(Reset(), self.address), (0, 0), sweep, wait, timeout)

    @_locked
    def stop(self) -> None:
        """Pan-tiltDrive Stop."""
        m = self.model
        self._move(encode(Drive(Direction.STOP, m.pan_speed_max, m.tilt_speed_max), self.address),
                   None, 0.0, True, None)

    @_locked
    def zoom(self, position: int, *, wait: bool = True, timeout: float | None = None) -> Pending:
        """Direct zoom to `position` (EVI-D70 optical: 0x0000 wide to 0x4000 tele)."""
        lo, hi = self.model.zoom_limits
        if not lo <= position <= hi:
            raise ValueError(f"zoom {position:#06x} not in {lo:#06x}-{hi:#06x} for {self.model.name}")
        pending = self._command(encode(ZoomDirect(position), self.address), self.model.zoom_time_s(hi - lo))
        if wait:
            self._wait([pending], timeout)
        return pending

    @_locked
    def zoom_position(self) -> int:
        return self._inquire(encode(ZoomPositionInquiry(), self.address)).value16()

    @_locked
    def wait_completion(self, timeout: float | None = None) -> None:
        """Wait until every accepted command completed (default deadline: from the modelled move times)."""
        if self._pending:
            self._wait(list(self._pending), timeout)

    @property
    def pending(self) -> tuple[Pending, ...]:
        return tuple(self._pending)

    @_locked
    def cancel(self, pending: Pending | None = None) -> int:
        """Cancel one pending command (or all); returns how many the camera reported canceled."""
        targets = [pending] if pending is not None else list(self._pending)
        canceled = 0
        for p in targets:
            if p.finished or p.socket is None:
                continue
            result, _ = self._request(encode(Cancel(p.socket), self.address), "cancel")
            if isinstance(result, ErrorReply) and result.code == ERR_CANCELED:
                canceled += 1
                p.error = p.error or result
                if p in self._pending:
                    self._pending.remove(p)
        self._target = None
        return canceled

    @_locked
    def if_clear(self) -> None:
        """Clear the camera's command buffers (broadcast on a serial chain). Pending commands are dropped."""
        if self.transport.broadcast:
            self._request(encode(IFClear(), 8), "if_clear_broadcast")
        else:
            self._request(encode(IFClear(), self.address), "if_clear")
        self._fail_pending("cleared")

    @_locked
    def address_set(self) -> int:
        """Broadcast Address Set; returns the number of cameras on the chain. Serial links only."""
        if not self.transport.broadcast:
            raise ViscaError(f"Address Set is a daisy-chain broadcast; {self.transport.name} has none")
        result, _ = self._request(encode(AddressSet()), "address_set")
        return result.next_address - 1


__all__ = [
    "CameraBusy", "CameraTimeout", "DriverConfig", "DriverStats", "LinkDown", "OutOfRange", "PTZCamera",
    "Pending", "Received", "SerialTransport", "TCPTransport", "Transport", "UDPTransport", "open_transport",
]
