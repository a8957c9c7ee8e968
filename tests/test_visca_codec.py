"""VISCA codec against byte strings from the Sony manuals (EVI-D70/P command list, FCB/SRG reply tables)."""

import contextlib
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from facefind_common.camera import visca as v
from facefind_common.core.grid import PTZ_PAN_RANGE, PTZ_TILT_RANGE, ptz_grid
from facefind_common.core.mdp import PTZ_ACTIONS

H = bytes.fromhex


# ------------------------------------------------------------------------------------------- nibbles

def test_nibbles_one_per_byte_and_twos_complement():
    assert v.to_nibbles(0x1234) == H("01 02 03 04")
    assert v.to_nibbles(-2267) == H("0F 07 02 05")  # 0xF725, the EVI-D70's pan -170 deg
    assert v.to_nibbles(-400) == H("0F 0E 07 00")  # 0xFE70, tilt -30 deg
    assert v.from_nibbles(H("0F 07 02 05"), signed=True) == -2267
    assert v.from_nibbles(H("0F 07 02 05")) == 0xF725
    assert v.from_nibbles(H("00 08 0D 0B"), signed=True) == 0x08DB == 2267
    with pytest.raises(ValueError):
        v.to_nibbles(0x10000)
    with pytest.raises(ValueError):
        v.to_nibbles(-0x8001)


def test_a_byte_above_0f_is_not_a_nibble():
    with pytest.raises(v.ProtocolError, match="not a nibble"):
        v.from_nibbles(H("01 12 03 04"))


@given(st.integers(-0x8000, 0x7FFF))
def test_signed_16_bit_round_trip(value):
    assert v.from_nibbles(v.to_nibbles(value), signed=True) == value


# ------------------------------------------------------------------------------------------ commands

MANUAL_COMMANDS = [
    # EVI-D70/P command list, camera address 1
    (v.AbsolutePosition(-2267, -400, 0x18, 0x17), "81 01 06 02 18 17 0F 07 02 05 0F 0E 07 00 FF"),
    (v.AbsolutePosition(2267, 1200, 0x01, 0x01), "81 01 06 02 01 01 00 08 0D 0B 00 04 0B 00 FF"),
    (v.RelativePosition(32, -128, 0x18, 0x17), "81 01 06 03 18 17 00 00 02 00 0F 0F 08 00 FF"),
    (v.Home(), "81 01 06 04 FF"),
    (v.Reset(), "81 01 06 05 FF"),
    (v.Drive(v.Direction.UP, 0x18, 0x17), "81 01 06 01 18 17 03 01 FF"),
    (v.Drive(v.Direction.DOWN, 0x18, 0x17), "81 01 06 01 18 17 03 02 FF"),
    (v.Drive(v.Direction.LEFT, 0x18, 0x17), "81 01 06 01 18 17 01 03 FF"),
    (v.Drive(v.Direction.RIGHT, 0x18, 0x17), "81 01 06 01 18 17 02 03 FF"),
    (v.Drive(v.Direction.UP_LEFT, 0x05, 0x06), "81 01 06 01 05 06 01 01 FF"),
    (v.Drive(v.Direction.UP_RIGHT, 0x05, 0x06), "81 01 06 01 05 06 02 01 FF"),
    (v.Drive(v.Direction.DOWN_LEFT, 0x05, 0x06), "81 01 06 01 05 06 01 02 FF"),
    (v.Drive(v.Direction.DOWN_RIGHT, 0x05, 0x06), "81 01 06 01 05 06 02 02 FF"),
    (v.Drive(v.Direction.STOP, 0x18, 0x17), "81 01 06 01 18 17 03 03 FF"),
    (v.ZoomDirect(0x4000), "81 01 04 47 04 00 00 00 FF"),
    (v.PanTiltPositionInquiry(), "81 09 06 12 FF"),
    (v.ZoomPositionInquiry(), "81 09 04 47 FF"),
    (v.IFClear(), "81 01 00 01 FF"),
    (v.Cancel(1), "81 21 FF"),
    (v.Cancel(2), "81 22 FF"),
]


@pytest.mark.parametrize(("command", "wire"), MANUAL_COMMANDS, ids=[c[1] for c in MANUAL_COMMANDS])
def test_encoders_give_the_manuals_bytes_and_parse_back(command, wire):
    assert v.encode(command) == H(wire)
    assert v.parse_command(H(wire)) == (1, command)


def test_address_goes_in_the_low_nibble_and_broadcasts_are_88():
    assert v.encode(v.Home(), address=7) == H("87 01 06 04 FF")
    assert v.encode(v.IFClear(), address=v.BROADCAST) == H("88 01 00 01 FF")
    assert v.encode(v.AddressSet()) == H("88 30 01 FF")
    assert v.parse_command(H("88 01 00 01 FF")) == (8, v.IFClear())
    assert v.parse_command(H("88 30 01 FF")) == (8, v.AddressSet())
    with pytest.raises(ValueError):
        v.encode(v.Home(), address=0)
    with pytest.raises(ValueError):
        v.encode(v.Cancel(3))
    with pytest.raises(ValueError):
        v.encode(v.AbsolutePosition(0x8000, 0, 1, 1))
    with pytest.raises(ValueError):
        v.encode(v.AbsolutePosition(0, 0, 0x00, 1))  # speed 0 is not a VISCA speed


@pytest.mark.parametrize("wire", [
    "81 01 7E 7E FF",  # unknown
    "81 01 06 02 18 17 0F 17 02 05 0F 0E 07 00 FF",  # a byte above 0F in the pan nibbles
    "81 01 06 02 00 17 00 00 00 00 00 00 00 00 FF",  # pan speed 0
    "81 01 06 01 18 17 04 04 FF",  # no such drive direction
    "81 01 06 02 18 17 00 00 00 00 FF",  # parameters missing
    "81 23 FF",  # socket 3
    "88 01 06 04 FF",  # Home is not a broadcast command
])
def test_parse_command_syntax_errors_carry_the_address(wire):
    with pytest.raises(v.CommandSyntaxError) as e:
        v.parse_command(H(wire))
    assert e.value.address == H(wire)[0] - 0x80


def test_parse_command_length_and_framing_errors():
    with pytest.raises(v.MessageLengthError) as e:
        v.parse_command(H("81" + " 01" * 15 + " FF"))  # 17 bytes
    assert e.value.address == 1
    for wire in ("90 41 FF", "01 06 04 FF", "81 01 06 04", "81 FF 06 04 FF", "81 FF"):
        with pytest.raises(v.ProtocolError):
            v.parse_command(H(wire))


# ------------------------------------------------------------------------------------------- replies

def test_ack_and_completion_carry_socket_and_address():
    assert v.parse_reply(H("90 41 FF")) == v.Ack(1, 1)
    assert v.parse_reply(H("90 42 FF")) == v.Ack(1, 2)
    assert v.parse_reply(H("90 51 FF")) == v.Completion(1, 1)
    assert v.parse_reply(H("90 52 FF")) == v.Completion(1, 2)
    assert v.parse_reply(H("90 50 FF")) == v.Completion(1, 0)  # addressed IF_Clear
    assert v.parse_reply(H("F0 41 FF")) == v.Ack(7, 1)  # camera 7: y = 7 + 8
    assert v.reply_header(1) == 0x90 and v.reply_header(7) == 0xF0
    assert v.encode_ack(1, 2) == H("90 42 FF") and v.encode_completion(3, 1) == H("B0 51 FF")


def test_inquiry_replies_decode_negative_positions():
    # pan -170 deg, tilt -30 deg: the two ends of the EVI-D70's ranges
    reply = v.parse_reply(H("90 50 0F 07 02 05 0F 0E 07 00 FF"))
    assert reply == v.InquiryReply(1, H("0F 07 02 05 0F 0E 07 00"))
    assert reply.pan_tilt() == (-2267, -400)
    assert v.parse_reply(H("90 50 00 08 0D 0B 00 04 0B 00 FF")).pan_tilt() == (2267, 1200)
    assert v.parse_reply(H("90 50 04 00 00 00 FF")).value16() == 0x4000  # zoom tele end
    data = v.to_nibbles(-1) + v.to_nibbles(1)
    assert v.encode_inquiry_reply(1, data) == H("90 50 0F 0F 0F 0F 00 00 00 01 FF")


@pytest.mark.parametrize(("wire", "socket", "code", "name"), [
    ("90 60 01 FF", 0, 0x01, "message length error"),
    ("90 60 02 FF", 0, 0x02, "syntax error"),
    ("90 60 03 FF", 0, 0x03, "command buffer full"),
    ("90 61 04 FF", 1, 0x04, "command canceled"),
    ("90 62 05 FF", 2, 0x05, "no socket (to be canceled)"),
    ("90 61 41 FF", 1, 0x41, "command not executable"),
    ("90 62 41 FF", 2, 0x41, "command not executable"),
])
def test_every_error_reply(wire, socket, code, name):
    reply = v.parse_reply(H(wire))
    assert reply == v.ErrorReply(1, socket, code)
    assert reply.name == name
    assert v.encode_error(1, socket, code) == H(wire)
    err = v.CameraError(reply, H("81 01 06 04 FF"))
    assert err.code == code and name in str(err) and "81 01 06 04 FF" in str(err)


def test_broadcast_replies():
    assert v.parse_reply(H("88 30 02 FF")) == v.AddressSetReply(2)  # one camera on the chain
    assert v.parse_reply(H("88 01 00 01 FF")) == v.IFClearEcho()
    assert v.parse_reply(H("90 38 FF")) == v.NetworkChange(1)


@pytest.mark.parametrize("wire", [
    "90 41",  # no FF terminator
    "90 41 00",  # last byte not FF
    "80 41 FF",  # y = 8 is a command header, not a reply
    "91 41 FF",  # low nibble of the header must be 0
    "10 41 FF",  # not a header at all (what the emulator's corrupt fault sends)
    "90 FF",  # too short
    "90 43 FF",  # socket 3
    "90 61 41 41 FF",  # error reply too long
    "90 50 0F 17 02 05 0F 0E 07 00 FF",  # fine as bytes ...
    "90 41 FF FF",  # FF inside
    "90 71 FF",  # unknown reply type
    "88 30 09 FF",  # address set reply beyond 8
    "90 50" + " 01" * 15 + " FF",  # 18 bytes
])
def test_malformed_replies_raise_protocol_error(wire):
    data = H(wire)
    if wire.startswith("90 50 0F 17"):  # ... but the pan nibbles hold 0x17
        with pytest.raises(v.ProtocolError, match="nibble"):
            v.parse_reply(data).pan_tilt()
        return
    with pytest.raises(v.ProtocolError):
        v.parse_reply(data)


@given(st.binary(max_size=24))
def test_parse_reply_on_random_bytes_never_raises_anything_but_visca_errors(data):
    with contextlib.suppress(v.ViscaError):
        v.parse_reply(data)


@given(st.binary(max_size=24))
def test_parse_command_on_random_bytes_never_raises_anything_but_visca_errors(data):
    with contextlib.suppress(v.ViscaError):
        v.parse_command(data)


def test_framer_splits_at_ff_and_resynchronises_after_garbage():
    f = v.PacketFramer()
    assert f.feed(H("90 41 FF 90")) == [H("90 41 FF")]
    assert f.feed(H("51 FF 90 50 0F 07 02")) == [H("90 51 FF")]
    assert f.feed(H("05 0F 0E 07 00 FF")) == [H("90 50 0F 07 02 05 0F 0E 07 00 FF")]
    assert f.feed(bytes(20)) == [] and f.dropped_bytes == 20  # no FF in sight: dropped, counted
    assert f.feed(H("90 41 FF")) == [H("90 41 FF")]


# -------------------------------------------------------------------------------------- VISCA over IP

def test_ip_header_is_sonys_8_bytes():
    assert v.ip_pack(v.IP_COMMAND, 1, H("81 01 06 04 FF")) == H("01 00 00 05 00 00 00 01 81 01 06 04 FF")
    assert v.ip_pack(v.IP_INQUIRY, 0xFFFFFFFF, H("81 09 06 12 FF"))[:8] == H("01 10 00 05 FF FF FF FF")
    assert v.ip_pack(v.IP_CONTROL, 0, v.CONTROL_RESET) == H("02 00 00 01 00 00 00 00 01")
    msg = v.ip_unpack(H("01 11 00 03 00 00 00 2A 90 41 FF"))
    assert msg == v.IpMessage(v.IP_REPLY, 42, H("90 41 FF"))
    assert v.ip_unpack(H("02 00 00 02 00 00 00 07 0F 01")).payload == v.CONTROL_ERROR_SEQUENCE


@pytest.mark.parametrize("wire", ["01 00 00 05 00 00 00", "01 00 00 05 00 00 00 01 81 01 FF",
                                  "01 00 00 00 00 00 00 01", "01 00 00 11 00 00 00 01" + " 01" * 17])
def test_ip_unpack_rejects_bad_lengths(wire):
    with pytest.raises(v.ProtocolError):
        v.ip_unpack(H(wire))


# --------------------------------------------------------------------------------------- camera model

def test_evi_d70_row_is_the_manuals():
    m = v.EVI_D70
    assert m.pan_limits == (-2267, 2267) and v.to_nibbles(m.pan_limits[0]) == H("0F 07 02 05")
    assert m.tilt_limits == (-400, 1200) and v.to_nibbles(m.tilt_limits[0]) == H("0F 0E 07 00")
    assert m.rad_to_units(math.radians(170)) == 0x08DB  # 2266.7 units: the manual's ends are rounded
    assert m.rad_to_units(math.radians(-170)) == -0x08DB
    assert m.tilt_limits[0] * m.deg_per_unit == pytest.approx(-30.0)
    assert m.tilt_limits[1] * m.deg_per_unit == pytest.approx(90.0)
    assert (m.pan_speed_max, m.tilt_speed_max) == (0x18, 0x17)
    assert m.zoom_limits == (0x0000, 0x4000)
    assert v.MODELS["EVI-D70P"] is m


def test_paper_actions_in_units():
    m = v.EVI_D70
    assert m.rad_to_units(math.pi / 75) == 32  # 2.4 deg
    assert m.rad_to_units(4 * math.pi / 75) == 128
    assert m.rad_to_units(-4 * math.pi / 75) == -128
    assert m.units_to_rad(32) == pytest.approx(math.pi / 75)
    assert v.ptz_action_units() == ((0, -128), (0, -32), (0, 32), (0, 128),
                                    (-128, 0), (-32, 0), (32, 0), (128, 0))
    assert len(v.ptz_action_units()) == len(PTZ_ACTIONS)


def test_soft_limits_are_the_papers_range_and_inside_the_mechanics():
    m, lim = v.EVI_D70, v.PAPER_LIMITS
    assert (lim.pan_rad, lim.tilt_rad) == (PTZ_PAN_RANGE, PTZ_TILT_RANGE)
    assert lim.units(m) == ((-400, 400), (-400, 1050))  # +-30 deg; -30 .. 78.75 deg
    (p0, p1), (t0, t1) = lim.units(m)
    assert m.in_mechanical_range(p0, t0) and m.in_mechanical_range(p1, t1)
    assert lim.contains(m, 400, 1050) and not lim.contains(m, 401, 0) and not lim.contains(m, 0, 1051)
    assert not lim.contains(m, 0, -401)


@pytest.mark.parametrize("fine", [False, True])
def test_every_grid_pose_is_inside_the_soft_limits_after_rounding(fine):
    m, g = v.EVI_D70, ptz_grid(fine_tilt=fine)
    for pan in g.axes[0].values:
        for tilt in (g.axes[1].values[0], g.axes[1].values[-1]):
            assert v.PAPER_LIMITS.contains(m, m.rad_to_units(pan), m.rad_to_units(tilt))


def test_coarse_grid_is_exact_in_units_and_fine_grid_rounds_within_half_a_unit():
    m = v.EVI_D70
    coarse = ptz_grid().axes[1].values
    assert [m.rad_to_units(t) for t in coarse] == [-400 + 32 * i for i in range(len(coarse))]
    fine = ptz_grid(True).axes[1].values
    err = max(abs(math.degrees(t) / m.deg_per_unit - m.rad_to_units(t)) for t in fine)
    assert err <= 0.5  # 13pi/8748 rad = 3.57 units: the fine tilt grid is not a whole number of units


def test_move_time_grows_with_distance_and_falls_with_speed():
    m = v.EVI_D70
    assert m.move_time_s(128, 0, 0x18, 0x17) == pytest.approx(9.6 / 100.0)
    assert m.move_time_s(0, 128, 0x18, 0x17) == pytest.approx(9.6 / 90.0)
    assert m.move_time_s(32, 0, 0x18, 0x17) < m.move_time_s(128, 0, 0x18, 0x17)
    times = [m.move_time_s(128, 128, s, min(s, 0x17)) for s in range(1, 0x19)]
    assert all(a > b for a, b in zip(times, times[1:], strict=False))
    assert m.move_time_s(0, 0, 1, 1) == 0.0
    with pytest.raises(ValueError):
        m.move_time_s(1, 1, 0x19, 1)
    with pytest.raises(ValueError):
        m.check_speeds(1, 0x18)  # tilt tops out at 0x17
