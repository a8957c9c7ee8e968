"""EVI-D70 camera emulator: VISCA over serial-over-TCP, raw TCP and UDP (Sony header), and MJPEG video.

One CameraCore holds the camera state; every transport hands it packets and a reply callback, so a move
made over UDP shows in a serial inquiry and in the video.

Modelled after the EVI-D70/P Technical Manual (ranges and speeds: facefind_common.camera.visca.EVI_D70):
- ACK `y0 4z FF` at once, completion `y0 5z FF` after the modelled move time (distance over the speed
  table's deg/s, both axes at once), multiplied by `time_scale` so tests run fast;
- 2 sockets: a third command while both are busy gets `y0 60 03 FF` (buffer full);
- unknown commands or bad parameters `y0 60 02 FF`, packets over 16 bytes `y0 60 01 FF`, a target past
  the mechanical limits `y0 6z 41 FF`, Cancel `y0 6z 04 FF` or `y0 6z 05 FF`;
- inquiries answered at once, without ACK or socket; IF_Clear and Address Set as on a daisy chain;
- UDP: control RESET, replies echo the sequence number, a repeated sequence number is not run again
  (control ERROR 0F 01), an unknown payload type gets ERROR 0F 02;
- the serial-over-TCP port paces bytes at `baud` (8N1: 10 bits a byte, 1.04 ms at 9600) both ways.
Choices where the manual is silent: a pan-tilt (or zoom) command arriving while another one runs takes
over from the current position and the older command completes at once; a relative move is relative to
the current target; Reset runs for a full sweep's time and ends at home.

Video: GET /stream.mjpg (multipart/x-mixed-replace, what cv2.VideoCapture reads), /snapshot.jpg.
Control (same HTTP port): GET /state (JSON); with `--faults` (EmulatorConfig.fault_api) also POST
/inject?fault=drop&count=2[&match=ack][&seconds=0.5][&code=0x41] and POST /clear. Without it there is no
fault endpoint (404): like VISCA itself, it has no authentication, so anyone who reaches the port could
break the camera's replies (docs/security.md). In process: CameraEmulator.inject(fault, count, ...).

FrameSource: any callable frame_fn(pan_rad, tilt_rad) -> HxWx3 uint8 RGB, a function of the pose. One
producer thread sends frames at `fps` while someone watches; it calls frame_fn only when the pose changed
since the frame it holds (or for the first frame), with the pose the camera has at that instant, and sends
the held, already encoded JPEG otherwise: a camera that stands still costs no render and no encode (the
`renders` and `frames_served` counters in /state show it). `motion_fps` (0: off) also limits the renders
while the camera moves; the pose it arrives at is rendered at the first frame after the arrival. frame_fn
must return within a frame period or the stream slows down. An exception in it is logged and counted, the
last good frame is sent again and the pose is rendered again at the next frame. The built-in TestPattern
draws a world grid, a marker at home and (scene 'face') a face that move with the pose, plus a
machine-readable pose stamp (stamp_pose/read_pose_stamp).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import json
import logging
import math
import queue
import select
import signal
import socket
import sys
import threading
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np

from facefind_common.camera.visca import (
    BROADCAST,
    CONTROL_ERROR_MESSAGE,
    CONTROL_ERROR_SEQUENCE,
    CONTROL_RESET,
    ERR_BUFFER_FULL,
    ERR_CANCELED,
    ERR_MESSAGE_LENGTH,
    ERR_NO_SOCKET,
    ERR_NOT_EXECUTABLE,
    ERR_SYNTAX,
    EVI_D70,
    IF_CLEAR_BROADCAST,
    IP_COMMAND,
    IP_CONTROL,
    IP_CONTROL_REPLY,
    IP_INQUIRY,
    IP_REPLY,
    MODELS,
    SOCKETS,
    AbsolutePosition,
    AddressSet,
    CameraModel,
    Cancel,
    CommandSyntaxError,
    Drive,
    IFClear,
    MessageLengthError,
    PacketFramer,
    PanTiltPositionInquiry,
    ProtocolError,
    RelativePosition,
    Reset,
    ZoomDirect,
    ZoomPositionInquiry,
    encode_ack,
    encode_address_set_reply,
    encode_completion,
    encode_error,
    encode_inquiry_reply,
    ip_pack,
    ip_unpack,
    parse_command,
    to_nibbles,
)

log = logging.getLogger(__name__)

FrameFn = Callable[[float, float], np.ndarray]
ReplyFn = Callable[[bytes], None]


@dataclass
class EmulatorConfig:
    model: CameraModel = EVI_D70
    address: int = 1
    host: str = "127.0.0.1"
    serial_port: int | None = 0  # serial-over-TCP for pyserial socket://, paced; 0 ephemeral, None off
    tcp_port: int | None = 0  # raw VISCA over TCP
    udp_port: int | None = 0  # VISCA over IP, Sony header
    http_port: int | None = 0  # MJPEG video and the control API
    fault_api: bool = False  # POST /inject and /clear on the HTTP port (--faults); off: no way in over the network
    baud: int = 9600  # pacing of the serial port; 0 = unpaced
    time_scale: float = 1.0  # multiplies every modelled duration; 0 = moves finish at once
    width: int = 640
    height: int = 480
    fps: float = 30.0
    motion_fps: float = 0.0  # renders a second while the camera moves (0: every frame); arrival renders at once
    jpeg_quality: int = 80
    scene: str = "pattern"  # built-in frame source: 'pattern' or 'face' (pattern with a face in the world)
    stamp_pose: bool | None = None  # None: stamp the built-in pattern only


# ---------------------------------------------------------------------------------------------- faults

REPLY_FAULTS = ("drop", "delay", "corrupt")
COMMAND_FAULTS = ("close", "error")
FRAME_FAULTS = ("freeze",)
FAULTS = REPLY_FAULTS + COMMAND_FAULTS + FRAME_FAULTS
REPLY_KINDS = ("any", "ack", "completion", "error", "inquiry", "other")


@dataclass
class Fault:
    """One injected fault, applied to the next `remaining` replies / commands / frames."""

    name: str
    remaining: int
    match: str = "any"  # reply faults: which reply kind they hit
    seconds: float = 0.2  # delay
    code: int = ERR_NOT_EXECUTABLE  # error


class Faults:
    """Thread-safe fault queue shared by every transport and the video.

    drop: the next replies are not sent. delay: sent `seconds` late. corrupt: header byte flipped (0x90 ->
    0x10, not a reply any more). close: the next commands close their connection unanswered (UDP: the
    emulator forgets the client's sequence numbers, like a restart). error: the next commands get error
    `code` and are not run. freeze: the next video frames repeat the last one while the camera moves.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._active: list[Fault] = []

    def inject(self, fault: str, count: int = 1, *, match: str = "any", seconds: float = 0.2,
               code: int = ERR_NOT_EXECUTABLE) -> Fault:
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r} (one of {', '.join(FAULTS)})")
        if count < 1:
            raise ValueError(f"fault count {count} must be >= 1")
        if match not in REPLY_KINDS:
            raise ValueError(f"unknown reply kind {match!r} (one of {', '.join(REPLY_KINDS)})")
        if not 0 <= seconds <= 60:
            raise ValueError(f"delay {seconds} s is not in [0, 60]")
        if not 0 <= code <= 0xFE:
            raise ValueError(f"error code {code:#x} is not a byte below FF")
        f = Fault(fault, count, match, seconds, code)
        with self._lock:
            self._active.append(f)
        return f

    def clear(self) -> None:
        with self._lock:
            self._active.clear()

    def _take(self, names: tuple[str, ...], kind: str = "any") -> Fault | None:
        with self._lock:
            for f in self._active:
                if f.name in names and (f.match in ("any", kind)):
                    f.remaining -= 1
                    if f.remaining <= 0:
                        self._active.remove(f)
                    return Fault(f.name, 1, f.match, f.seconds, f.code)
        return None

    def take_reply(self, kind: str) -> Fault | None:
        return self._take(REPLY_FAULTS, kind)

    def take_command(self) -> Fault | None:
        return self._take(COMMAND_FAULTS)

    def take_freeze(self) -> bool:
        return self._take(FRAME_FAULTS) is not None

    def snapshot(self) -> list[dict]:
        with self._lock:
            return [dict(f.__dict__) for f in self._active]


class LinkClosed(Exception):
    """Raised by CameraCore.handle for the 'close' fault: the transport drops the connection."""


# ------------------------------------------------------------------------------------------ camera core

@dataclass
class _Axis:
    """Constant-speed motion from p0 (at t0) towards target; rate in units/s (inf: already there)."""

    p0: float = 0.0
    t0: float = 0.0
    target: float = 0.0
    rate: float = math.inf

    def at(self, t: float) -> float:
        d = self.target - self.p0
        if d == 0 or math.isinf(self.rate):
            return self.target
        step = self.rate * max(0.0, t - self.t0)
        return self.target if step >= abs(d) else self.p0 + math.copysign(step, d)

    def go(self, t: float, target: float, rate: float) -> float:
        """Start moving; returns the time to arrive."""
        self.p0, self.t0, self.target, self.rate = self.at(t), t, float(target), rate
        return 0.0 if math.isinf(rate) else abs(self.target - self.p0) / rate

    def hold(self, t: float) -> None:
        self.p0 = self.target = self.at(t)
        self.t0 = t


@dataclass
class _Job:
    socket: int
    kind: str  # 'pantilt' | 'zoom'
    done_at: float
    reply: ReplyFn


class CameraCore:
    """The camera's state machine. handle() is called by transports; completions come from a thread."""

    def __init__(self, model: CameraModel = EVI_D70, address: int = 1, time_scale: float = 1.0,
                 faults: Faults | None = None):
        if time_scale < 0:
            raise ValueError("time_scale must be >= 0")
        self.model, self.address, self.time_scale = model, address, time_scale
        self.faults = faults or Faults()
        self.counters: collections.Counter[str] = collections.Counter()
        self._cond = threading.Condition()
        self.pan, self.tilt, self.zoom = _Axis(), _Axis(), _Axis()
        self._jobs: dict[int, _Job] = {}
        self._running = True
        self._thread = threading.Thread(target=self._completion_loop, name="visca-completions", daemon=True)
        self._thread.start()

    def close(self) -> None:
        with self._cond:
            self._running = False
            self._cond.notify_all()
        self._thread.join(timeout=2.0)

    # ------------------------------------------------------------------------------ state access

    def pose_units(self) -> tuple[int, int]:
        with self._cond:
            t = time.monotonic()
            return round(self.pan.at(t)), round(self.tilt.at(t))

    def pose_and_motion(self) -> tuple[int, int, bool]:
        """(pan, tilt, still moving towards its target) at one instant."""
        with self._cond:
            t = time.monotonic()
            pan, tilt = self.pan.at(t), self.tilt.at(t)
            return round(pan), round(tilt), pan != self.pan.target or tilt != self.tilt.target

    def zoom_units(self) -> int:
        with self._cond:
            return round(self.zoom.at(time.monotonic()))

    def busy_sockets(self) -> list[int]:
        with self._cond:
            return sorted(self._jobs)

    def set_pose(self, pan: int = 0, tilt: int = 0, zoom: int = 0) -> None:
        """Put the camera at a pose at once and forget running commands (no completions). For tests."""
        with self._cond:
            t = time.monotonic()
            self._jobs.clear()
            for axis, v in ((self.pan, pan), (self.tilt, tilt), (self.zoom, zoom)):
                axis.p0 = axis.target = float(v)
                axis.t0, axis.rate = t, math.inf

    # ------------------------------------------------------------------------------ replies

    def send_reply(self, reply: ReplyFn, packet: bytes, kind: str) -> None:
        """Send one reply through the reply faults (drop / delay / corrupt)."""
        fault = self.faults.take_reply(kind)
        if fault is None:
            reply(packet)
        elif fault.name == "drop":
            self.counters["dropped_replies"] += 1
        elif fault.name == "delay":
            self.counters["delayed_replies"] += 1
            timer = threading.Timer(fault.seconds, reply, (packet,))
            timer.daemon = True
            timer.start()
        else:  # corrupt
            self.counters["corrupted_replies"] += 1
            reply(bytes((packet[0] ^ 0x80,)) + packet[1:])

    def _error(self, reply: ReplyFn, socket_no: int, code: int) -> None:
        self.counters[f"error_{code:02x}"] += 1
        self.send_reply(reply, encode_error(self.address, socket_no, code), "error")

    # ------------------------------------------------------------------------------ commands

    def handle(self, packet: bytes, reply: ReplyFn) -> None:
        """Process one packet. `reply` must not block (transports queue). Raises LinkClosed (fault)."""
        self.counters["packets"] += 1
        try:
            address, command = parse_command(packet)
        except MessageLengthError as e:
            if e.address in (self.address, BROADCAST):
                self._error(reply, 0, ERR_MESSAGE_LENGTH)
            return
        except CommandSyntaxError as e:
            if e.address in (self.address, BROADCAST):
                self._error(reply, 0, ERR_SYNTAX)
            return
        except ProtocolError:
            self.counters["malformed"] += 1  # not a packet for any camera: ignored, as a camera does
            return
        if address not in (self.address, BROADCAST):
            self.counters["other_address"] += 1
            return
        fault = self.faults.take_command()
        if fault is not None and fault.name == "close":
            self.counters["closed_by_fault"] += 1
            raise LinkClosed()
        with self._cond:
            if fault is not None:  # 'error'
                free = self._free_socket()
                self._error(reply, 0 if fault.code in (1, 2, 3) or free is None else free, fault.code)
                return
            self._execute(address, command, reply)

    def _free_socket(self) -> int | None:
        return next((s for s in SOCKETS[: self.model.sockets] if s not in self._jobs), None)

    def _rate(self, deg_s: float) -> float:
        if self.time_scale == 0:
            return math.inf
        return deg_s / self.model.deg_per_unit / self.time_scale

    def _execute(self, address: int, command, reply: ReplyFn) -> None:
        t = time.monotonic()
        m = self.model
        self.counters[type(command).__name__] += 1
        if isinstance(command, PanTiltPositionInquiry):
            data = to_nibbles(round(self.pan.at(t))) + to_nibbles(round(self.tilt.at(t)))
            self.send_reply(reply, encode_inquiry_reply(self.address, data), "inquiry")
            return
        if isinstance(command, ZoomPositionInquiry):
            data = to_nibbles(round(self.zoom.at(t)))
            self.send_reply(reply, encode_inquiry_reply(self.address, data), "inquiry")
            return
        if isinstance(command, IFClear):
            self._jobs.clear()  # cleared commands get no completion
            for axis in (self.pan, self.tilt, self.zoom):
                axis.hold(t)
            packet = IF_CLEAR_BROADCAST if address == BROADCAST else encode_completion(self.address, 0)
            self.send_reply(reply, packet, "other" if address == BROADCAST else "completion")
            return
        if isinstance(command, AddressSet):
            self.address = 1  # the first (only) camera on the chain
            self.send_reply(reply, encode_address_set_reply(2), "other")
            return
        if isinstance(command, Cancel):
            job = self._jobs.pop(command.socket, None)
            if job is None:
                self._error(reply, command.socket, ERR_NO_SOCKET)
                return
            for axis in (self.zoom,) if job.kind == "zoom" else (self.pan, self.tilt):
                axis.hold(t)
            self._error(reply, command.socket, ERR_CANCELED)
            return
        self._execute_move(command, reply, t, m)

    def _execute_move(self, command, reply: ReplyFn, t: float, m: CameraModel) -> None:
        if isinstance(command, AbsolutePosition | RelativePosition | Drive):
            vv, ww = command.pan_speed, command.tilt_speed
            if not (1 <= vv <= m.pan_speed_max and 1 <= ww <= m.tilt_speed_max):
                self._error(reply, 0, ERR_SYNTAX)
                return
        else:
            vv, ww = m.pan_speed_max, m.tilt_speed_max
        sock = self._free_socket()
        if sock is None:
            self._error(reply, 0, ERR_BUFFER_FULL)
            return
        kind = "zoom" if isinstance(command, ZoomDirect) else "pantilt"
        if isinstance(command, ZoomDirect):
            if not m.zoom_limits[0] <= command.position <= m.zoom_limits[1]:
                self._error(reply, sock, ERR_NOT_EXECUTABLE)
                return
        elif isinstance(command, Drive):
            pan_code, tilt_code = command.direction.value
            target = (self.pan.at(t) if pan_code == 3 else m.pan_limits[pan_code - 1],
                      self.tilt.at(t) if tilt_code == 3 else m.tilt_limits[2 - tilt_code])
        else:
            if isinstance(command, AbsolutePosition):
                target = (command.pan, command.tilt)
            elif isinstance(command, RelativePosition):
                target = (self.pan.target + command.pan, self.tilt.target + command.tilt)
            else:  # Home, Reset
                target = (0, 0)
            if not m.in_mechanical_range(*target):
                self._error(reply, sock, ERR_NOT_EXECUTABLE)
                return
        self.send_reply(reply, encode_ack(self.address, sock), "ack")
        for old in [j for j in self._jobs.values() if j.kind == kind]:  # superseded: completes now
            del self._jobs[old.socket]
            self.send_reply(old.reply, encode_completion(self.address, old.socket), "completion")
        if isinstance(command, ZoomDirect):
            span = m.zoom_limits[1] - m.zoom_limits[0]
            rate = math.inf if self.time_scale == 0 else span / (m.zoom_travel_s * self.time_scale)
            duration = self.zoom.go(t, command.position, rate)
        elif isinstance(command, Reset):
            sweep = 2 * m.move_time_s(m.pan_limits[1] - m.pan_limits[0], m.tilt_limits[1] - m.tilt_limits[0],
                                      vv, ww) * self.time_scale
            for axis in (self.pan, self.tilt):
                d = abs(axis.at(t))
                axis.go(t, 0, math.inf if sweep == 0 or d == 0 else d / sweep)
            duration = sweep
        else:
            duration = max(self.pan.go(t, target[0], self._rate(m.pan_speeds_deg_s[vv - 1])),
                           self.tilt.go(t, target[1], self._rate(m.tilt_speeds_deg_s[ww - 1])))
        if isinstance(command, Drive):  # continuous drive: done once the motion started
            self.send_reply(reply, encode_completion(self.address, sock), "completion")
            return
        self._jobs[sock] = _Job(sock, kind, t + duration, reply)
        self._cond.notify_all()

    def _completion_loop(self) -> None:
        with self._cond:
            while self._running:
                if not self._jobs:
                    self._cond.wait(0.5)
                    continue
                job = min(self._jobs.values(), key=lambda j: j.done_at)
                delay = job.done_at - time.monotonic()
                if delay > 0:
                    self._cond.wait(delay)
                    continue
                del self._jobs[job.socket]
                self.counters["completions"] += 1
                self.send_reply(job.reply, encode_completion(self.address, job.socket), "completion")


# ------------------------------------------------------------------------------------------ transports

class _StreamConnection:
    """One TCP client: a reader thread feeding the core and a writer thread that paces bytes at the baud."""

    def __init__(self, sock: socket.socket, core: CameraCore, byte_s: float, on_close: Callable):
        self.sock, self.core, self.byte_s, self._on_close = sock, core, byte_s, on_close
        self._queue: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._closed = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name="visca-conn-read", daemon=True)
        self._writer = threading.Thread(target=self._write_loop, name="visca-conn-write", daemon=True)
        self._reader.start()
        self._writer.start()

    def write(self, packet: bytes) -> None:
        if not self._closed.is_set():
            self._queue.put(packet)

    def _write_loop(self) -> None:
        line_free = 0.0
        while True:
            packet = self._queue.get()
            if packet is None:
                return
            if self.byte_s:  # the line sends one byte after the other; replies queue behind each other
                line_free = max(time.monotonic(), line_free) + len(packet) * self.byte_s
                time.sleep(max(0.0, line_free - time.monotonic()))
            try:
                self.sock.sendall(packet)
            except OSError:
                self.close()
                return

    def _read_loop(self) -> None:
        framer = PacketFramer()
        try:
            while not self._closed.is_set():
                ready, _, _ = select.select([self.sock], [], [], 0.2)
                if not ready:
                    continue
                data = self.sock.recv(4096)
                if not data:
                    break
                for packet in framer.feed(data):
                    if self.byte_s:  # the packet's last byte reaches the camera len * byte time later
                        time.sleep(len(packet) * self.byte_s)
                    self.core.handle(packet, self.write)
                self.core.counters["stream_garbage_bytes"] = framer.dropped_bytes
        except LinkClosed:
            pass
        except OSError:
            pass
        finally:
            self.close()

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        self._queue.put(None)
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()
        self._on_close(self)

    def join(self, timeout: float) -> None:
        for t in (self._reader, self._writer):
            if t is not threading.current_thread():
                t.join(timeout)


class _StreamServer:
    def __init__(self, core: CameraCore, host: str, port: int, baud: int, name: str):
        self.core, self.name = core, name
        self.byte_s = 10.0 / baud if baud else 0.0  # 8N1: start bit, 8 data bits, stop bit
        self._sock = socket.create_server((host, port))
        self.port = self._sock.getsockname()[1]
        self._conns: set[_StreamConnection] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept_loop, name=f"visca-{name}-accept", daemon=True)
        self._thread.start()

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._sock], [], [], 0.2)
                if not ready:
                    continue
                conn, _ = self._sock.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.core.counters[f"{self.name}_connections"] += 1
            with self._lock:
                self._conns.add(_StreamConnection(conn, self.core, self.byte_s, self._forget))

    def _forget(self, conn: _StreamConnection) -> None:
        with self._lock:
            self._conns.discard(conn)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sock.close()
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            c.close()
            c.join(2.0)


class _UdpServer:
    """VISCA over IP. Per client address: the recent sequence numbers, so a retransmission is not re-run."""

    RECENT = 64

    def __init__(self, core: CameraCore, host: str, port: int):
        self.core = core
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self.port = self._sock.getsockname()[1]
        self._recent: dict[tuple, collections.deque[int]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="visca-udp", daemon=True)
        self._thread.start()

    def _send(self, addr, payload_type: int, seq: int, payload: bytes) -> None:
        try:
            self._sock.sendto(ip_pack(payload_type, seq, payload), addr)
        except OSError:
            self.core.counters["udp_send_errors"] += 1

    def _control(self, addr, payload_type: int, seq: int, payload: bytes) -> None:
        """Control replies are replies too: the reply faults apply (corrupt flips the first payload byte)."""
        self.core.send_reply(functools.partial(self._send, addr, payload_type, seq), payload, "other")

    def _loop(self) -> None:
        counters = self.core.counters
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._sock], [], [], 0.2)
                if not ready:
                    continue
                datagram, addr = self._sock.recvfrom(2048)
            except OSError:
                return
            try:
                msg = ip_unpack(datagram)
            except ProtocolError:
                counters["udp_malformed"] += 1
                continue
            if msg.payload_type == IP_CONTROL:
                if msg.payload == CONTROL_RESET:
                    counters["udp_resets"] += 1
                    self._recent[addr] = collections.deque(maxlen=self.RECENT)
                    self._control(addr, IP_CONTROL_REPLY, msg.seq, CONTROL_RESET)
                else:
                    self._control(addr, IP_CONTROL, msg.seq, CONTROL_ERROR_MESSAGE)
                continue
            if msg.payload_type not in (IP_COMMAND, IP_INQUIRY):
                counters["udp_bad_type"] += 1
                self._control(addr, IP_CONTROL, msg.seq, CONTROL_ERROR_MESSAGE)
                continue
            recent = self._recent.setdefault(addr, collections.deque(maxlen=self.RECENT))
            if msg.seq in recent:
                counters["udp_repeats"] += 1
                self._control(addr, IP_CONTROL, msg.seq, CONTROL_ERROR_SEQUENCE)
                continue
            recent.append(msg.seq)
            try:
                self.core.handle(msg.payload, functools.partial(self._send, addr, IP_REPLY, msg.seq))
            except LinkClosed:
                self._recent.pop(addr, None)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sock.close()


# ---------------------------------------------------------------------------------------------- video

STAMP_CELLS = 40  # start(1) + pan(16) + tilt(16) + check(6) + end(1)


def _stamp_bits(pan: int, tilt: int) -> list[int]:
    p, q = pan & 0xFFFF, tilt & 0xFFFF
    check = (p ^ q ^ (p >> 6) ^ (q >> 6) ^ (p >> 12) ^ (q >> 12)) & 0x3F
    bits = [1]
    bits += [(p >> (15 - i)) & 1 for i in range(16)]
    bits += [(q >> (15 - i)) & 1 for i in range(16)]
    bits += [(check >> (5 - i)) & 1 for i in range(6)]
    return bits + [0]


def stamp_pose(rgb: np.ndarray, pan: int, tilt: int) -> None:
    """Draw the pose (units) as a black/white strip of 40 cells across the top rows, in place."""
    h, w = rgb.shape[:2]
    cell, rows = w // STAMP_CELLS, max(8, h // 24)
    for i, bit in enumerate(_stamp_bits(pan, tilt)):
        rgb[:rows, i * cell:(i + 1) * cell] = 255 if bit else 0


def read_pose_stamp(rgb: np.ndarray) -> tuple[int, int] | None:
    """The pose stamped by stamp_pose (survives JPEG), or None when the strip does not check out."""
    h, w = rgb.shape[:2]
    cell, rows = w // STAMP_CELLS, max(8, h // 24)
    if cell < 4:
        return None
    gray = rgb.mean(axis=2) if rgb.ndim == 3 else rgb
    band = gray[rows // 4: rows - rows // 4]
    q = cell // 4  # sample the middle half of each cell: JPEG blurs the edges
    bits = [int(band[:, i * cell + q: (i + 1) * cell - q].mean() > 127) for i in range(STAMP_CELLS)]
    pan = int("".join(map(str, bits[1:17])), 2)
    tilt = int("".join(map(str, bits[17:33])), 2)
    pan, tilt = pan - (pan >> 15) * 0x10000, tilt - (tilt >> 15) * 0x10000
    return (pan, tilt) if bits == _stamp_bits(pan, tilt) else None


def _face_patch(size: int) -> np.ndarray:
    from skimage import data  # only the 'face' scene needs it

    face = data.astronaut()[36:191, 147:302]  # the Haar cascade finds the face at (177, 66, 95, 95)
    return cv2.resize(face, (size, size), interpolation=cv2.INTER_AREA)


class TestPattern:
    """Default FrameSource: the world seen through the camera, so every pose looks different.

    A grid line every 5 degrees of pan and tilt, a red marker at home (0, 0) with a ring, a crosshair at the
    image centre and the pose in text; scene 'face' adds a face at world (face_pan_deg, face_tilt_deg).
    """

    __test__ = False  # not a pytest test class

    def __init__(self, width: int = 640, height: int = 480, hfov_deg: float = 48.0, face: bool = False,
                 face_pan_deg: float = 10.0, face_tilt_deg: float = 6.0, face_px: int = 110):
        self.width, self.height = width, height
        self.ppd = width / hfov_deg  # pixels per degree
        self.face = _face_patch(face_px) if face else None
        self.face_at = (face_pan_deg, face_tilt_deg)

    def _xy(self, pan_deg: float, tilt_deg: float, az: float, el: float) -> tuple[int, int]:
        return (round(self.width / 2 + (az - pan_deg) * self.ppd),
                round(self.height / 2 - (el - tilt_deg) * self.ppd))

    def __call__(self, pan_rad: float, tilt_rad: float) -> np.ndarray:
        w, h = self.width, self.height
        pan_d, tilt_d = math.degrees(pan_rad), math.degrees(tilt_rad)
        img = np.full((h, w, 3), (46, 52, 64), np.uint8)
        half_w, half_h = w / 2 / self.ppd, h / 2 / self.ppd
        for az in range(math.floor((pan_d - half_w) / 5) * 5, math.ceil(pan_d + half_w) + 5, 5):
            x, _ = self._xy(pan_d, tilt_d, az, 0)
            cv2.line(img, (x, 0), (x, h), (200, 200, 200) if az == 0 else (90, 98, 112), 2 if az == 0 else 1)
        for el in range(math.floor((tilt_d - half_h) / 5) * 5, math.ceil(tilt_d + half_h) + 5, 5):
            _, y = self._xy(pan_d, tilt_d, 0, el)
            cv2.line(img, (0, y), (w, y), (200, 200, 200) if el == 0 else (90, 98, 112), 2 if el == 0 else 1)
        home = self._xy(pan_d, tilt_d, 0, 0)
        cv2.circle(img, home, 14, (230, 60, 50), -1)
        cv2.circle(img, home, 26, (240, 200, 60), 3)
        if self.face is not None:
            x, y = self._xy(pan_d, tilt_d, *self.face_at)
            s = self.face.shape[0]
            x0, y0 = x - s // 2, y - s // 2
            fx0, fy0, fx1, fy1 = max(0, -x0), max(0, -y0), min(s, w - x0), min(s, h - y0)
            if fx1 > fx0 and fy1 > fy0:
                img[y0 + fy0:y0 + fy1, x0 + fx0:x0 + fx1] = self.face[fy0:fy1, fx0:fx1]
        cx, cy = w // 2, h // 2
        cv2.line(img, (cx - 12, cy), (cx + 12, cy), (120, 230, 120), 1)
        cv2.line(img, (cx, cy - 12), (cx, cy + 12), (120, 230, 120), 1)
        cv2.putText(img, f"pan {pan_d:+7.2f}  tilt {tilt_d:+7.2f} deg", (10, h - 14),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.6, (240, 240, 240), 1, cv2.LINE_AA)
        return img


class _VideoServer:
    """Renders frames while someone watches and serves them as MJPEG; also the HTTP control API."""

    def __init__(self, emulator: CameraEmulator, host: str, port: int, frame_fn: FrameFn, stamp: bool):
        cfg = emulator.config
        self.emulator, self.frame_fn, self.stamp = emulator, frame_fn, stamp
        self.period, self.quality = 1.0 / cfg.fps, cfg.jpeg_quality
        self.motion_period = 1.0 / cfg.motion_fps if cfg.motion_fps > 0 else 0.0
        self._rendered_at = -math.inf
        self._cond = threading.Condition()
        self._watchers = 0
        self._index = 0
        self._jpeg: bytes | None = None
        self._jpeg_pose: tuple[int, int] | None = None  # the pose (units) self._jpeg shows
        self._running = True
        self.frame_errors = 0
        self.renders = 0  # frame_fn calls that produced a frame
        self._httpd = ThreadingHTTPServer((host, port), _handler_for(self))
        self._httpd.daemon_threads = True
        self.port = self._httpd.server_address[1]
        self._serve = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                       name="mjpeg-http", daemon=True)
        self._produce = threading.Thread(target=self._produce_loop, name="mjpeg-frames", daemon=True)
        self._serve.start()
        self._produce.start()

    def _render(self, pan: int, tilt: int) -> bytes | None:
        core = self.emulator.core
        try:
            rgb = self.frame_fn(core.model.units_to_rad(pan), core.model.units_to_rad(tilt))
            rgb = np.ascontiguousarray(rgb)
            if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
                raise ValueError(f"frame_fn returned {rgb.dtype} {rgb.shape}, expected HxWx3 uint8")
            if self.stamp:
                rgb = rgb.copy()
                stamp_pose(rgb, pan, tilt)
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, self.quality])
            if not ok:
                raise ValueError("JPEG encoding failed")
            self.renders += 1
            return buf.tobytes()
        except Exception:  # a broken frame source must not take the camera down
            self.frame_errors += 1
            if self.frame_errors in (1, 10, 100) or self.frame_errors % 1000 == 0:
                log.exception("frame source failed (%d times)", self.frame_errors)
            return None

    def _produce_loop(self) -> None:
        next_t = time.monotonic()
        while True:
            with self._cond:
                while self._running and self._watchers == 0:
                    self._cond.wait(0.5)
                    next_t = time.monotonic()
                if not self._running:
                    return
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            next_t = max(next_t + self.period, time.monotonic())
            frozen = self.emulator.faults.take_freeze() and self._jpeg is not None
            pan, tilt, moving = self.emulator.core.pose_and_motion()
            pose = (pan, tilt)
            # While the camera moves, at most motion_fps renders (nobody acts on a frame taken on the way); the
            # pose it arrives at is rendered at the first frame after the arrival, so no frame after a
            # completion is older than it would be without the limit.
            throttled = moving and time.monotonic() - self._rendered_at < self.motion_period
            if frozen or (self._jpeg is not None and (pose == self._jpeg_pose or throttled)):
                jpeg = self._jpeg  # frozen, standing still or throttled: the held frame, no render, no encode
            else:
                self._rendered_at = time.monotonic()
                jpeg = self._render(*pose)
                if jpeg is None:  # the source failed: send the last good frame, render again next time
                    jpeg = self._jpeg
                else:
                    self._jpeg_pose = pose
            if jpeg is None:
                continue
            with self._cond:
                self._jpeg = jpeg
                self._index += 1
                self._cond.notify_all()

    def next_frame(self, after: int, timeout: float) -> tuple[int, bytes] | None:
        """The first frame newer than index `after`, waiting at most `timeout`."""
        with self._cond:
            self._watchers += 1
            self._cond.notify_all()
            try:
                ok = self._cond.wait_for(lambda: not self._running or self._index > after, timeout)
                if not ok or not self._running or self._jpeg is None:
                    return None
                return self._index, self._jpeg
            finally:
                self._watchers -= 1

    def watch(self, delta: int) -> None:
        with self._cond:
            self._watchers += delta
            self._cond.notify_all()

    @property
    def index(self) -> int:
        return self._index

    @property
    def running(self) -> bool:
        return self._running

    def stop(self) -> None:
        with self._cond:
            self._running = False
            self._cond.notify_all()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._serve.join(timeout=2.0)
        self._produce.join(timeout=2.0)


def _handler_for(video: _VideoServer):
    class Handler(BaseHTTPRequestHandler):
        server_version = "facefind-camera-emulator/1"
        protocol_version = "HTTP/1.0"

        def log_message(self, fmt, *args):  # keep stderr quiet
            log.debug("http %s: " + fmt, self.address_string(), *args)

        def _send(self, status: int, body: bytes, ctype: str) -> None:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-cache")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, status: int, obj) -> None:
            self._send(status, (json.dumps(obj) + "\n").encode(), "application/json")

        def do_GET(self):
            path = urllib.parse.urlsplit(self.path).path
            try:
                if path == "/stream.mjpg":
                    self._stream()
                elif path == "/snapshot.jpg":
                    got = video.next_frame(video.index, 2.0)  # a fresh frame, not a buffered one
                    if got is None:
                        self._json(503, {"error": "no frame"})
                    else:
                        self._send(200, got[1], "image/jpeg")
                elif path == "/state":
                    self._json(200, video.emulator.state())
                else:
                    self._json(404, {"error": f"no such path {path}"})
            except (BrokenPipeError, ConnectionResetError):
                pass

        def do_POST(self):
            parts = urllib.parse.urlsplit(self.path)
            query = dict(urllib.parse.parse_qsl(parts.query))
            try:
                if not video.emulator.config.fault_api:
                    self._json(404, {"error": f"no such path {parts.path} (fault injection needs --faults)"})
                elif parts.path == "/inject":
                    fault = video.emulator.inject(
                        query.get("fault", ""), int(query.get("count", "1")), match=query.get("match", "any"),
                        seconds=float(query.get("seconds", "0.2")), code=int(query.get("code", "0x41"), 0))
                    self._json(200, {"injected": dict(fault.__dict__)})
                elif parts.path == "/clear":
                    video.emulator.clear_faults()
                    self._json(200, {"cleared": True})
                else:
                    self._json(404, {"error": f"no such path {parts.path}"})
            except ValueError as e:
                self._json(400, {"error": str(e)})

        def _stream(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.send_header("Cache-Control", "no-cache")
            self.send_header("Pragma", "no-cache")
            self.end_headers()
            video.watch(+1)  # keep the producer running between frames
            last = 0
            try:
                while video.running:
                    got = video.next_frame(last, 1.0)
                    if got is None:
                        continue
                    last, jpeg = got
                    head = b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpeg)
                    self.wfile.write(head + jpeg + b"\r\n")
            except OSError:  # the viewer went away
                pass
            finally:
                video.watch(-1)

    return Handler


# -------------------------------------------------------------------------------------------- emulator

class CameraEmulator:
    """The emulated camera with all its servers. Use as a context manager or call start()/stop()."""

    def __init__(self, config: EmulatorConfig | None = None, frame_fn: FrameFn | None = None):
        self.config = cfg = config or EmulatorConfig()
        if cfg.scene not in ("pattern", "face"):
            raise ValueError(f"unknown scene {cfg.scene!r} (pattern or face)")
        self.faults = Faults()
        self.core = CameraCore(cfg.model, cfg.address, cfg.time_scale, self.faults)
        builtin = frame_fn is None
        self.frame_fn = frame_fn or TestPattern(cfg.width, cfg.height, face=cfg.scene == "face")
        self._stamp = builtin if cfg.stamp_pose is None else cfg.stamp_pose
        self._servers: dict[str, object] = {}
        self._started_at = time.monotonic()

    def start(self) -> CameraEmulator:
        cfg = self.config
        try:
            if cfg.serial_port is not None:
                self._servers["serial"] = _StreamServer(self.core, cfg.host, cfg.serial_port, cfg.baud,
                                                        "serial")
            if cfg.tcp_port is not None:
                self._servers["tcp"] = _StreamServer(self.core, cfg.host, cfg.tcp_port, 0, "tcp")
            if cfg.udp_port is not None:
                self._servers["udp"] = _UdpServer(self.core, cfg.host, cfg.udp_port)
            if cfg.http_port is not None:
                self._servers["http"] = _VideoServer(self, cfg.host, cfg.http_port, self.frame_fn,
                                                     self._stamp)
        except OSError:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        for server in self._servers.values():
            server.stop()
        self._servers.clear()
        self.core.close()

    def __enter__(self) -> CameraEmulator:
        return self.start() if not self._servers else self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def ports(self) -> dict[str, int]:
        return {name: s.port for name, s in self._servers.items()}

    @property
    def urls(self) -> dict[str, str]:
        h, p = self.config.host, self.ports
        out = {}
        if "serial" in p:
            out["serial"] = f"socket://{h}:{p['serial']}"
        if "tcp" in p:
            out["tcp"] = f"visca-tcp://{h}:{p['tcp']}"
        if "udp" in p:
            out["udp"] = f"visca-udp://{h}:{p['udp']}"
        if "http" in p:
            out["mjpeg"] = f"http://{h}:{p['http']}/stream.mjpg"
            out["control"] = f"http://{h}:{p['http']}/state"
        return out

    # ------------------------------------------------------------------------------ runtime control

    def inject(self, fault: str, count: int = 1, **params) -> Fault:
        """Inject `fault` (drop, delay, corrupt, close, error, freeze) for the next `count` events."""
        return self.faults.inject(fault, count, **params)

    def clear_faults(self) -> None:
        self.faults.clear()

    def pose_units(self) -> tuple[int, int]:
        return self.core.pose_units()

    def pose_rad(self) -> tuple[float, float]:
        pan, tilt = self.core.pose_units()
        return self.core.model.units_to_rad(pan), self.core.model.units_to_rad(tilt)

    def zoom_units(self) -> int:
        return self.core.zoom_units()

    def reset(self, pan: int = 0, tilt: int = 0) -> None:
        """Back to a known state for the next test: pose, no jobs, no faults, counters zeroed."""
        self.faults.clear()
        self.core.set_pose(pan, tilt)
        self.core.counters.clear()

    @property
    def counters(self) -> collections.Counter[str]:
        return self.core.counters

    def state(self) -> dict:
        pan, tilt = self.core.pose_units()
        video = self._servers.get("http")
        return {
            "model": self.core.model.name, "address": self.core.address,
            "pan_units": pan, "tilt_units": tilt, "zoom_units": self.core.zoom_units(),
            "pan_rad": self.core.model.units_to_rad(pan), "tilt_rad": self.core.model.units_to_rad(tilt),
            "busy_sockets": self.core.busy_sockets(), "faults": self.faults.snapshot(),
            "counters": dict(self.core.counters), "urls": self.urls, "time_scale": self.core.time_scale,
            "frame_errors": video.frame_errors if video else 0, "renders": video.renders if video else 0,
            "frames_served": video.index if video else 0,
            "uptime_s": round(time.monotonic() - self._started_at, 3),
        }


# ------------------------------------------------------------------------------------------------ CLI

def _port(text: str) -> int | None:
    value = int(text)
    if value == -1:
        return None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port {value} not in 0-65535 (0 = any free port, -1 = off)")
    return value


def build_parser() -> argparse.ArgumentParser:
    from facefind_common.utils.cliargs import ArgumentParser  # one line on a bad flag, no usage block

    p = ArgumentParser(
        prog="python -m facefind_common.camera.emulator",
        description="Emulated Sony EVI-D70 PTZ camera: VISCA over serial-over-TCP (pyserial socket://), "
                    "raw TCP and UDP (VISCA over IP), and an MJPEG video stream. Ports: 0 = any free port, "
                    "-1 = off. Prints the URLs as one JSON line when ready.")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--serial-port", type=_port, default=4001, help="serial-over-TCP port (default 4001)")
    p.add_argument("--tcp-port", type=_port, default=5678, help="raw VISCA TCP port (default 5678)")
    p.add_argument("--udp-port", type=_port, default=52381, help="VISCA over IP UDP port (default 52381)")
    p.add_argument("--http-port", type=_port, default=8080, help="MJPEG video + control port (default 8080)")
    p.add_argument("--model", default=EVI_D70.name, choices=sorted(MODELS))
    p.add_argument("--address", type=int, default=1, choices=range(1, 8))
    p.add_argument("--baud", type=int, default=9600, help="serial pacing, 0 = unpaced (default 9600)")
    p.add_argument("--time-scale", type=float, default=1.0, help="multiply move times (0.1 = 10x faster)")
    p.add_argument("--size", default="640x480", help="video WIDTHxHEIGHT")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--motion-fps", type=float, default=0.0,
                   help="renders a second while the camera moves (default 0: every frame); the pose it arrives "
                        "at is always rendered at the next frame")
    p.add_argument("--jpeg-quality", type=int, default=80)
    p.add_argument("--scene", default="pattern", choices=("pattern", "face"))
    g = p.add_argument_group("fault injection at start (with --faults, the control API adds more at run time)")
    g.add_argument("--faults", action="store_true",
                   help="serve POST /inject and /clear on the HTTP port (tests; anyone who reaches the port "
                        "can use them: never on a shared network)")
    g.add_argument("--drop-replies", type=int, default=0, metavar="N", help="drop the next N replies")
    g.add_argument("--delay-replies", type=int, default=0, metavar="N", help="delay the next N replies")
    g.add_argument("--delay-s", type=float, default=0.2, help="delay per delayed reply")
    g.add_argument("--corrupt-replies", type=int, default=0, metavar="N")
    g.add_argument("--close-connections", type=int, default=0, metavar="N",
                   help="close the connection on the next N commands")
    g.add_argument("--error-replies", type=int, default=0, metavar="N",
                   help="answer the next N commands with an error")
    g.add_argument("--error-code", type=lambda s: int(s, 0), default=ERR_NOT_EXECUTABLE)
    g.add_argument("--freeze-frames", type=int, default=0, metavar="N", help="repeat the last frame N times")
    p.add_argument("--run-for", type=float, default=None, help="exit after this many seconds")
    p.add_argument("--log-level", default="WARNING")
    return p


def main(argv: list[str] | None = None, frame_fn=None) -> int:
    """`frame_fn(pan_rad, tilt_rad) -> RGB` replaces the built-in --scene (simcam passes the pybullet scene)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(f"--size {args.size!r} is not WIDTHxHEIGHT", file=sys.stderr)
        return 2
    cfg = EmulatorConfig(
        model=MODELS[args.model], address=args.address, host=args.host, serial_port=args.serial_port,
        tcp_port=args.tcp_port, udp_port=args.udp_port, http_port=args.http_port, baud=args.baud,
        time_scale=args.time_scale, width=width, height=height, fps=args.fps, motion_fps=args.motion_fps,
        jpeg_quality=args.jpeg_quality, scene=args.scene, fault_api=args.faults)
    emulator = CameraEmulator(cfg, frame_fn=frame_fn)
    for fault, count, params in (("drop", args.drop_replies, {}),
                                 ("delay", args.delay_replies, {"seconds": args.delay_s}),
                                 ("corrupt", args.corrupt_replies, {}), ("close", args.close_connections, {}),
                                 ("error", args.error_replies, {"code": args.error_code}),
                                 ("freeze", args.freeze_frames, {})):
        if count:
            emulator.inject(fault, count, **params)
    try:
        emulator.start()
    except OSError as e:
        print(f"cannot start the emulator: {e}", file=sys.stderr)
        return 1
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    print(json.dumps(emulator.urls), flush=True)
    try:
        stop.wait(args.run_for)
    finally:
        emulator.stop()
        for sig, handler in previous.items():  # main() may run inside another program (tests)
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
