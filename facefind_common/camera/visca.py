"""Sony VISCA codec: command packets, typed replies, the VISCA-over-IP header, and camera model rows.

A VISCA packet is a header byte, a body and the terminator 0xFF, 3 to 16 bytes in all. The controller
sends `8x ...` (x = camera address 1-7, 8 = broadcast); the camera answers `y0 ...` with y = x + 8.
Multi-byte parameters travel one nibble per byte (0p 0q 0r 0s = 0xpqrs); positions are signed 16-bit,
two's complement (0xF725 = -2267). Sources: Sony EVI-D70/P Technical Manual (command list, pan/tilt
ranges), Sony FCB/SRG manuals (ACK/completion/error replies, sockets, VISCA over IP).

Nothing here does I/O: the driver (facefind_common/camera/driver.py) and the emulator
(facefind_common/camera/emulator.py) both build on it, so they cannot disagree about a byte.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

from facefind_common.core.grid import PTZ_PAN_RANGE, PTZ_TILT_RANGE
from facefind_common.core.mdp import PTZ_ACTIONS

TERMINATOR = 0xFF
BROADCAST = 8  # header 0x88
MIN_PACKET, MAX_PACKET = 3, 16
SOCKETS = (1, 2)  # command buffers of Sony cameras

# Error codes, `y0 6z EE FF`.
ERR_MESSAGE_LENGTH = 0x01
ERR_SYNTAX = 0x02
ERR_BUFFER_FULL = 0x03
ERR_CANCELED = 0x04
ERR_NO_SOCKET = 0x05
ERR_NOT_EXECUTABLE = 0x41
ERROR_NAMES = {
    ERR_MESSAGE_LENGTH: "message length error",
    ERR_SYNTAX: "syntax error",
    ERR_BUFFER_FULL: "command buffer full",
    ERR_CANCELED: "command canceled",
    ERR_NO_SOCKET: "no socket (to be canceled)",
    ERR_NOT_EXECUTABLE: "command not executable",
}


# --------------------------------------------------------------------------------------------- errors

class ViscaError(Exception):
    """Base of every VISCA error (codec, camera replies, and the driver's link errors)."""


class ProtocolError(ViscaError):
    """Bytes that are not a valid VISCA packet: wrong header, no terminator, a bad nibble, wrong length."""


class MessageLengthError(ProtocolError):
    """A packet longer than 16 bytes; a camera answers it with error 01."""

    def __init__(self, message: str, address: int | None = None):
        super().__init__(message)
        self.address = address


class CommandSyntaxError(ProtocolError):
    """A well-framed packet for a camera that is not a command we know (or has bad parameters): error 02."""

    def __init__(self, message: str, address: int | None = None):
        super().__init__(message)
        self.address = address


class CameraError(ViscaError):
    """The camera answered a command with an error reply."""

    def __init__(self, reply: ErrorReply, command: bytes | None = None):
        self.reply = reply
        self.code = reply.code
        self.command = command
        what = f" to {hexs(command)}" if command else ""
        super().__init__(f"camera replied {reply.name} (0x{reply.code:02X}, socket {reply.socket}){what}")


def hexs(data: bytes | None) -> str:
    return "" if data is None else data.hex(" ").upper()


# -------------------------------------------------------------------------------------------- nibbles

def to_nibbles(value: int, count: int = 4) -> bytes:
    """0xPQRS -> 0P 0Q 0R 0S. Negative values are written in two's complement of 4*count bits."""
    bits = 4 * count
    if not -(1 << (bits - 1)) <= value < (1 << bits):
        raise ValueError(f"{value} does not fit in {count} nibbles")
    value &= (1 << bits) - 1
    return bytes((value >> (4 * (count - 1 - i))) & 0x0F for i in range(count))


def from_nibbles(data: bytes, signed: bool = False) -> int:
    """0P 0Q 0R 0S -> 0xPQRS (or its signed value). A byte above 0x0F is a ProtocolError."""
    value = 0
    for b in data:
        if b > 0x0F:
            raise ProtocolError(f"byte 0x{b:02X} is not a nibble (expected 0x00-0x0F) in {hexs(data)}")
        value = (value << 4) | b
    if signed and data and value & (1 << (4 * len(data) - 1)):
        value -= 1 << (4 * len(data))
    return value


def _check_frame(packet: bytes) -> None:
    if len(packet) > MAX_PACKET:
        raise MessageLengthError(f"packet of {len(packet)} bytes is longer than {MAX_PACKET}: {hexs(packet)}")
    if len(packet) < MIN_PACKET:
        raise ProtocolError(f"packet of {len(packet)} bytes is shorter than {MIN_PACKET}: {hexs(packet)}")
    if packet[-1] != TERMINATOR:
        raise ProtocolError(f"no FF terminator: {hexs(packet)}")
    if TERMINATOR in packet[:-1]:
        raise ProtocolError(f"FF inside the packet: {hexs(packet)}")


# -------------------------------------------------------------------------------------------- replies

@dataclass(frozen=True)
class Ack:
    """`y0 4z FF`: the command was accepted into socket z."""

    address: int
    socket: int


@dataclass(frozen=True)
class Completion:
    """`y0 5z FF`: the command in socket z finished (z = 0 answers an addressed IF_Clear)."""

    address: int
    socket: int


@dataclass(frozen=True)
class InquiryReply:
    """`y0 50 ... FF`: the answer to an inquiry; `data` is what lies between 50 and FF."""

    address: int
    data: bytes

    def pan_tilt(self) -> tuple[int, int]:
        """Pan-tilt position inquiry answer `y0 50 0w0w0w0w 0z0z0z0z FF` as signed units."""
        if len(self.data) != 8:
            raise ProtocolError(f"pan-tilt position reply needs 8 data bytes, got {hexs(self.data)}")
        return from_nibbles(self.data[:4], signed=True), from_nibbles(self.data[4:], signed=True)

    def value16(self) -> int:
        """A 4-nibble unsigned answer, e.g. the zoom position `y0 50 0p0q0r0s FF`."""
        if len(self.data) != 4:
            raise ProtocolError(f"expected 4 data bytes, got {hexs(self.data)}")
        return from_nibbles(self.data)


@dataclass(frozen=True)
class ErrorReply:
    """`y0 6z EE FF`. Socket 0 for message length / syntax / buffer full (no socket was taken)."""

    address: int
    socket: int
    code: int

    @property
    def name(self) -> str:
        return ERROR_NAMES.get(self.code, f"unknown error 0x{self.code:02X}")


@dataclass(frozen=True)
class AddressSetReply:
    """`88 30 0w FF`: w = the address the next device on the daisy chain would get (cameras + 1)."""

    next_address: int


@dataclass(frozen=True)
class IFClearEcho:
    """`88 01 00 01 FF`: a broadcast IF_Clear comes back unchanged once it went round the chain."""


@dataclass(frozen=True)
class NetworkChange:
    """`y0 38 FF`: a device was added to or removed from the daisy chain."""

    address: int


Reply = Ack | Completion | InquiryReply | ErrorReply | AddressSetReply | IFClearEcho | NetworkChange

IF_CLEAR_BROADCAST = bytes((0x88, 0x01, 0x00, 0x01, 0xFF))


def parse_reply(packet: bytes) -> Reply:
    """One camera-to-controller packet -> its typed reply. Raises ProtocolError on malformed bytes."""
    packet = bytes(packet)
    _check_frame(packet)
    head = packet[0]
    if head == 0x88:
        if packet == IF_CLEAR_BROADCAST:
            return IFClearEcho()
        if len(packet) == 4 and packet[1] == 0x30 and 2 <= packet[2] <= 8:
            return AddressSetReply(packet[2])
        raise ProtocolError(f"unknown broadcast reply {hexs(packet)}")
    if head & 0x0F or not 0x9 <= head >> 4 <= 0xF:
        raise ProtocolError(f"reply header 0x{head:02X} is not y0 with y = 9..F: {hexs(packet)}")
    address = (head >> 4) - 8
    kind, z = packet[1] >> 4, packet[1] & 0x0F
    if kind == 0x4 and len(packet) == 3 and z in SOCKETS:
        return Ack(address, z)
    if kind == 0x5 and len(packet) == 3 and z in (0, *SOCKETS):
        return Completion(address, z)
    if kind == 0x5 and z == 0:
        return InquiryReply(address, packet[2:-1])
    if kind == 0x6 and len(packet) == 4 and z in (0, *SOCKETS):
        return ErrorReply(address, z, packet[2])
    if packet[1] == 0x38 and len(packet) == 3:
        return NetworkChange(address)
    raise ProtocolError(f"unknown reply {hexs(packet)}")


def reply_header(address: int) -> int:
    _check_address(address)
    return (address + 8) << 4


def encode_ack(address: int, socket: int) -> bytes:
    return bytes((reply_header(address), 0x40 | socket, TERMINATOR))


def encode_completion(address: int, socket: int) -> bytes:
    return bytes((reply_header(address), 0x50 | socket, TERMINATOR))


def encode_error(address: int, socket: int, code: int) -> bytes:
    return bytes((reply_header(address), 0x60 | socket, code, TERMINATOR))


def encode_inquiry_reply(address: int, data: bytes) -> bytes:
    return bytes((reply_header(address), 0x50)) + bytes(data) + bytes((TERMINATOR,))


def encode_address_set_reply(next_address: int) -> bytes:
    return bytes((0x88, 0x30, next_address, TERMINATOR))


# ------------------------------------------------------------------------------------------- commands

class Direction(enum.Enum):
    """Pan-tiltDrive directions as (pan, tilt) code bytes: pan 1 left 2 right, tilt 1 up 2 down, 3 stop."""

    UP = (0x03, 0x01)
    DOWN = (0x03, 0x02)
    LEFT = (0x01, 0x03)
    RIGHT = (0x02, 0x03)
    UP_LEFT = (0x01, 0x01)
    UP_RIGHT = (0x02, 0x01)
    DOWN_LEFT = (0x01, 0x02)
    DOWN_RIGHT = (0x02, 0x02)
    STOP = (0x03, 0x03)


@dataclass(frozen=True)
class AbsolutePosition:
    """`8x 01 06 02 VV WW 0Y0Y0Y0Y 0Z0Z0Z0Z FF`; pan/tilt in signed units, speeds VV (pan) WW (tilt)."""

    pan: int
    tilt: int
    pan_speed: int
    tilt_speed: int


@dataclass(frozen=True)
class RelativePosition:
    """`8x 01 06 03 VV WW 0Y0Y0Y0Y 0Z0Z0Z0Z FF`; pan/tilt are signed deltas in units."""

    pan: int
    tilt: int
    pan_speed: int
    tilt_speed: int


@dataclass(frozen=True)
class Drive:
    """`8x 01 06 01 VV WW PP TT FF`: continuous move (or stop) until the next drive command."""

    direction: Direction
    pan_speed: int
    tilt_speed: int


@dataclass(frozen=True)
class Home:
    """`8x 01 06 04 FF`."""


@dataclass(frozen=True)
class Reset:
    """`8x 01 06 05 FF`: re-initialise the pan-tilt mechanism (it sweeps to its limits and back)."""


@dataclass(frozen=True)
class ZoomDirect:
    """`8x 01 04 47 0p0q0r0s FF`."""

    position: int


@dataclass(frozen=True)
class PanTiltPositionInquiry:
    """`8x 09 06 12 FF` -> `y0 50 0w0w0w0w 0z0z0z0z FF`."""


@dataclass(frozen=True)
class ZoomPositionInquiry:
    """`8x 09 04 47 FF` -> `y0 50 0p0q0r0s FF`."""


@dataclass(frozen=True)
class IFClear:
    """`88 01 00 01 FF` (broadcast, echoed back) or `8x 01 00 01 FF` (answered `y0 50 FF`)."""


@dataclass(frozen=True)
class AddressSet:
    """`88 30 01 FF` (always broadcast): the first camera takes address 1; reply `88 30 0w FF`."""


@dataclass(frozen=True)
class Cancel:
    """`8x 2z FF`: cancel the command in socket z (reply: error 04 canceled, or 05 no socket)."""

    socket: int


Command = (AbsolutePosition | RelativePosition | Drive | Home | Reset | ZoomDirect | PanTiltPositionInquiry
           | ZoomPositionInquiry | IFClear | AddressSet | Cancel)
INQUIRIES = (PanTiltPositionInquiry, ZoomPositionInquiry)


def _check_address(address: int) -> None:
    if not 1 <= address <= 7:
        raise ValueError(f"camera address {address} is not 1-7")


def _check_speed(speed: int, what: str) -> None:
    if not 0x01 <= speed <= 0x7F:
        raise ValueError(f"{what} 0x{speed:02X} is not a VISCA speed byte (0x01-0x7F)")


def encode(command: Command, address: int = 1) -> bytes:
    """The packet for `command` sent to camera `address` (broadcast commands ignore the address)."""
    if isinstance(command, IFClear) and address == BROADCAST:
        return IF_CLEAR_BROADCAST
    if isinstance(command, AddressSet):
        return bytes((0x88, 0x30, 0x01, TERMINATOR))
    _check_address(address)
    head = bytes((0x80 | address,))
    end = bytes((TERMINATOR,))
    if isinstance(command, AbsolutePosition | RelativePosition):
        _check_speed(command.pan_speed, "pan speed")
        _check_speed(command.tilt_speed, "tilt speed")
        for v in (command.pan, command.tilt):
            if not -0x8000 <= v <= 0x7FFF:
                raise ValueError(f"position {v} is not a signed 16-bit value")
        sub = 0x02 if isinstance(command, AbsolutePosition) else 0x03
        return (head + bytes((0x01, 0x06, sub, command.pan_speed, command.tilt_speed))
                + to_nibbles(command.pan) + to_nibbles(command.tilt) + end)
    if isinstance(command, Drive):
        _check_speed(command.pan_speed, "pan speed")
        _check_speed(command.tilt_speed, "tilt speed")
        body = (0x01, 0x06, 0x01, command.pan_speed, command.tilt_speed, *command.direction.value)
        return head + bytes(body) + end
    if isinstance(command, Home):
        return head + bytes((0x01, 0x06, 0x04)) + end
    if isinstance(command, Reset):
        return head + bytes((0x01, 0x06, 0x05)) + end
    if isinstance(command, ZoomDirect):
        if not 0 <= command.position <= 0xFFFF:
            raise ValueError(f"zoom position {command.position} is not 0x0000-0xFFFF")
        return head + bytes((0x01, 0x04, 0x47)) + to_nibbles(command.position) + end
    if isinstance(command, PanTiltPositionInquiry):
        return head + bytes((0x09, 0x06, 0x12)) + end
    if isinstance(command, ZoomPositionInquiry):
        return head + bytes((0x09, 0x04, 0x47)) + end
    if isinstance(command, IFClear):
        return head + bytes((0x01, 0x00, 0x01)) + end
    if isinstance(command, Cancel):
        if command.socket not in SOCKETS:
            raise ValueError(f"socket {command.socket} is not 1 or 2")
        return head + bytes((0x20 | command.socket,)) + end
    raise TypeError(f"not a VISCA command: {command!r}")


_DIRECTIONS = {d.value: d for d in Direction}


def parse_command(packet: bytes) -> tuple[int, Command]:
    """One controller-to-camera packet -> (address, command); address 8 means broadcast.

    Raises MessageLengthError (camera answers 01), CommandSyntaxError (camera answers 02), or plain
    ProtocolError for bytes that are not a packet addressed to any camera (a camera ignores those).
    """
    packet = bytes(packet)
    address = packet[0] - 0x80 if packet and 0x81 <= packet[0] <= 0x88 else None
    if len(packet) > MAX_PACKET:
        raise MessageLengthError(f"command of {len(packet)} bytes is longer than {MAX_PACKET}", address)
    _check_frame(packet)
    if address is None:
        raise ProtocolError(f"command header 0x{packet[0]:02X} is not 81-88: {hexs(packet)}")
    body = packet[1:-1]

    def syntax(why: str) -> CommandSyntaxError:
        return CommandSyntaxError(f"{why}: {hexs(packet)}", address)

    if address == BROADCAST:
        if body == b"\x01\x00\x01":
            return address, IFClear()
        if body == b"\x30\x01":
            return address, AddressSet()
        raise syntax("unknown broadcast command")
    if len(body) == 1 and body[0] >> 4 == 0x2:
        if body[0] & 0x0F not in SOCKETS:
            raise syntax("cancel of a socket other than 1 or 2")
        return address, Cancel(body[0] & 0x0F)
    try:
        if body[:3] in (b"\x01\x06\x02", b"\x01\x06\x03") and len(body) == 13:
            vv, ww = body[3], body[4]
            if not (0x01 <= vv <= 0x7F and 0x01 <= ww <= 0x7F):
                raise syntax("speed byte out of 0x01-0x7F")
            pan, tilt = from_nibbles(body[5:9], signed=True), from_nibbles(body[9:13], signed=True)
            cls = AbsolutePosition if body[2] == 0x02 else RelativePosition
            return address, cls(pan, tilt, vv, ww)
        if body[:3] == b"\x01\x06\x01" and len(body) == 7:
            direction = _DIRECTIONS.get((body[5], body[6]))
            if direction is None or not (0x01 <= body[3] <= 0x7F and 0x01 <= body[4] <= 0x7F):
                raise syntax("bad drive direction or speed")
            return address, Drive(direction, body[3], body[4])
        if body == b"\x01\x06\x04":
            return address, Home()
        if body == b"\x01\x06\x05":
            return address, Reset()
        if body[:3] == b"\x01\x04\x47" and len(body) == 7:
            return address, ZoomDirect(from_nibbles(body[3:7]))
        if body == b"\x09\x06\x12":
            return address, PanTiltPositionInquiry()
        if body == b"\x09\x04\x47":
            return address, ZoomPositionInquiry()
        if body == b"\x01\x00\x01":
            return address, IFClear()
    except CommandSyntaxError:
        raise
    except ProtocolError as e:  # a bad nibble in the parameters
        raise syntax(str(e)) from e
    raise syntax("unknown command")


class PacketFramer:
    """Splits a byte stream into VISCA packets at FF. Garbage longer than a packet is dropped and counted."""

    def __init__(self):
        self._buf = bytearray()
        self.dropped_bytes = 0

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        out = []
        while True:
            end = self._buf.find(TERMINATOR)
            if end < 0:
                if len(self._buf) > MAX_PACKET:  # no terminator in sight: resynchronise
                    self.dropped_bytes += len(self._buf)
                    self._buf.clear()
                return out
            out.append(bytes(self._buf[: end + 1]))
            del self._buf[: end + 1]

    def clear(self) -> None:
        self._buf.clear()


# ------------------------------------------------------------------------------------- VISCA over IP

VISCA_IP_PORT = 52381
IP_COMMAND = 0x0100
IP_INQUIRY = 0x0110
IP_REPLY = 0x0111
IP_DEVICE_SETTING = 0x0120
IP_CONTROL = 0x0200
IP_CONTROL_REPLY = 0x0201
CONTROL_RESET = b"\x01"  # control command: reset the sequence number; the reply payload is 01 too
CONTROL_ERROR_SEQUENCE = b"\x0f\x01"  # camera -> controller: abnormal sequence number (e.g. a repeat)
CONTROL_ERROR_MESSAGE = b"\x0f\x02"  # camera -> controller: abnormal message (payload type)
SEQ_MODULO = 1 << 32

_IP_HEADER = struct.Struct(">HHI")


@dataclass(frozen=True)
class IpMessage:
    """One VISCA-over-IP datagram: Sony's 8-byte header (type, length, sequence number) and its payload."""

    payload_type: int
    seq: int
    payload: bytes


def ip_pack(payload_type: int, seq: int, payload: bytes) -> bytes:
    if not 1 <= len(payload) <= MAX_PACKET:
        raise ValueError(f"VISCA-over-IP payload of {len(payload)} bytes (expected 1-16)")
    return _IP_HEADER.pack(payload_type, len(payload), seq % SEQ_MODULO) + bytes(payload)


def ip_unpack(datagram: bytes) -> IpMessage:
    if len(datagram) < _IP_HEADER.size + 1:
        raise ProtocolError(f"VISCA-over-IP datagram of {len(datagram)} bytes is too short: {hexs(datagram)}")
    payload_type, length, seq = _IP_HEADER.unpack_from(datagram)
    payload = bytes(datagram[_IP_HEADER.size:])
    if length != len(payload) or not 1 <= length <= MAX_PACKET:
        raise ProtocolError(f"VISCA-over-IP length field {length} but {len(payload)} payload bytes")
    return IpMessage(payload_type, seq, payload)


# -------------------------------------------------------------------------------------- camera models

def _geometric(lo: float, hi: float, n: int) -> tuple[float, ...]:
    return tuple(round(lo * (hi / lo) ** (i / (n - 1)), 2) for i in range(n))


@dataclass(frozen=True)
class CameraModel:
    """One row of the camera table: ranges and speeds a driver and an emulator need. Units are VISCA's."""

    name: str
    deg_per_unit: float
    pan_limits: tuple[int, int]  # mechanical range, signed units, inclusive
    tilt_limits: tuple[int, int]
    pan_speeds_deg_s: tuple[float, ...]  # index 0 is speed byte 0x01
    tilt_speeds_deg_s: tuple[float, ...]
    zoom_limits: tuple[int, int]  # optical zoom, direct-zoom units
    zoom_travel_s: float  # wide end to tele end
    sockets: int = 2

    @property
    def pan_speed_max(self) -> int:
        return len(self.pan_speeds_deg_s)

    @property
    def tilt_speed_max(self) -> int:
        return len(self.tilt_speeds_deg_s)

    def rad_to_units(self, rad: float) -> int:
        return round(math.degrees(rad) / self.deg_per_unit)

    def units_to_rad(self, units: int) -> float:
        return math.radians(units * self.deg_per_unit)

    def check_speeds(self, pan_speed: int, tilt_speed: int) -> None:
        if not 1 <= pan_speed <= self.pan_speed_max:
            raise ValueError(f"{self.name}: pan speed 0x{pan_speed:02X} not in "
                             f"0x01-0x{self.pan_speed_max:02X}")
        if not 1 <= tilt_speed <= self.tilt_speed_max:
            raise ValueError(f"{self.name}: tilt speed 0x{tilt_speed:02X} not in "
                             f"0x01-0x{self.tilt_speed_max:02X}")

    def in_mechanical_range(self, pan: int, tilt: int) -> bool:
        (p0, p1), (t0, t1) = self.pan_limits, self.tilt_limits
        return p0 <= pan <= p1 and t0 <= tilt <= t1

    def move_time_s(self, d_pan: int, d_tilt: int, pan_speed: int, tilt_speed: int) -> float:
        """Seconds for a move of (d_pan, d_tilt) units: both axes run at once at constant speed."""
        self.check_speeds(pan_speed, tilt_speed)
        t_pan = abs(d_pan) * self.deg_per_unit / self.pan_speeds_deg_s[pan_speed - 1]
        t_tilt = abs(d_tilt) * self.deg_per_unit / self.tilt_speeds_deg_s[tilt_speed - 1]
        return max(t_pan, t_tilt)

    def zoom_time_s(self, d_zoom: int) -> float:
        lo, hi = self.zoom_limits
        return abs(d_zoom) / (hi - lo) * self.zoom_travel_s


# EVI-D70/P, Technical Manual command list: pan F725..08DB (-170..+170 deg), tilt FE70..04B0 (-30..+90 deg,
# image flip off; FB50..0190 with flip on), pan speed 01-18, tilt speed 01-17, 0.075 deg per unit, optical
# zoom 0000-4000 (digital to 7AC0, off by default). The manual's deg/s per speed byte was not at hand:
# the speeds below are a geometric ramp from an assumed 2 deg/s at 0x01 to the spec-sheet maxima (pan
# 100 deg/s, tilt 90 deg/s). The emulator's move times depend on them; the driver uses them only to size
# completion timeouts. Replace them with the manual's table when it is at hand. zoom_travel_s is assumed.
EVI_D70 = CameraModel(
    name="EVI-D70",
    deg_per_unit=0.075,
    pan_limits=(-0x08DB, 0x08DB),
    tilt_limits=(-0x0190, 0x04B0),
    pan_speeds_deg_s=_geometric(2.0, 100.0, 0x18),
    tilt_speeds_deg_s=_geometric(2.0, 90.0, 0x17),
    zoom_limits=(0x0000, 0x4000),
    zoom_travel_s=2.0,
)

MODELS = {EVI_D70.name: EVI_D70, "EVI-D70P": EVI_D70}


@dataclass(frozen=True)
class SoftLimits:
    """The pose range the bridge keeps the camera in, whatever the policy says (paper section 4.2)."""

    pan_rad: tuple[float, float] = PTZ_PAN_RANGE
    tilt_rad: tuple[float, float] = PTZ_TILT_RANGE

    def units(self, model: CameraModel) -> tuple[tuple[int, int], tuple[int, int]]:
        """((pan_min, pan_max), (tilt_min, tilt_max)) in the model's units, rounded to the nearest unit."""
        return (tuple(model.rad_to_units(v) for v in self.pan_rad),
                tuple(model.rad_to_units(v) for v in self.tilt_rad))

    def contains(self, model: CameraModel, pan: int, tilt: int) -> bool:
        """Whether a pose in units lies in the range; comparing rounded units keeps grid edges inside."""
        (p0, p1), (t0, t1) = self.units(model)
        return p0 <= pan <= p1 and t0 <= tilt <= t1


PAPER_LIMITS = SoftLimits()


def ptz_action_units(model: CameraModel = EVI_D70) -> tuple[tuple[int, int], ...]:
    """Table 1's PTZ actions as (d_pan, d_tilt) units: pi/75 rad = 2.4 deg = 32 units on the EVI-D70."""
    out = []
    for action in PTZ_ACTIONS:
        d = model.rad_to_units(action.delta)
        out.append((d, 0) if action.axis == "pan" else (0, d))
    return tuple(out)
