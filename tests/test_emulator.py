"""The EVI-D70 emulator, spoken to with raw bytes (no driver): replies, sockets, timing, UDP, video, faults.

Loopback only, ephemeral ports, every wait bounded.
"""

import json
import socket
import threading
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest

from facefind_common.camera import emulator as emu_mod
from facefind_common.camera import visca as v
from facefind_common.camera.emulator import CameraEmulator, EmulatorConfig, read_pose_stamp, stamp_pose

H = bytes.fromhex
SCALE = 0.05  # moves run 20x faster than on the camera


@pytest.fixture(scope="module")
def emu():
    with CameraEmulator(EmulatorConfig(time_scale=SCALE, width=320, height=240, fps=30, fault_api=True)) as e:
        yield e


@pytest.fixture(autouse=True)
def _fresh(emu):
    emu.reset()
    emu.core.time_scale = SCALE
    yield
    emu.reset()


class Link:
    """A raw TCP link to one of the emulator's stream ports, reading whole packets with deadlines."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        self.framer = v.PacketFramer()
        self.ready: list[bytes] = []

    def send(self, wire: str | bytes) -> None:
        self.sock.sendall(H(wire) if isinstance(wire, str) else wire)

    def read(self, timeout: float = 2.0) -> bytes | None:
        deadline = time.monotonic() + timeout
        while not self.ready:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                return None
            if not data:
                return b""  # closed
            self.ready.extend(self.framer.feed(data))
        return self.ready.pop(0)

    def close(self):
        self.sock.close()


@pytest.fixture(params=["serial", "tcp"])
def link(request, emu):
    lk = Link(emu.ports[request.param])
    yield lk
    lk.close()


class Udp:
    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.connect(("127.0.0.1", port))

    def send(self, payload_type: int, seq: int, payload: str | bytes) -> None:
        self.sock.send(v.ip_pack(payload_type, seq, H(payload) if isinstance(payload, str) else payload))

    def read(self, timeout: float = 2.0) -> v.IpMessage | None:
        self.sock.settimeout(timeout)
        try:
            return v.ip_unpack(self.sock.recv(2048))
        except TimeoutError:
            return None


@pytest.fixture
def udp(emu):
    u = Udp(emu.ports["udp"])
    u.send(v.IP_CONTROL, 0, v.CONTROL_RESET)
    assert u.read() == v.IpMessage(v.IP_CONTROL_REPLY, 0, v.CONTROL_RESET)
    yield u
    u.sock.close()


# ----------------------------------------------------------------------------------- VISCA semantics

def test_absolute_move_gets_ack_then_completion_and_moves(link, emu):
    link.send("81 01 06 02 18 17 00 00 08 00 0F 0F 0C 00 FF")  # pan 0x0080 = 128, tilt 0xFFC0 = -64
    assert link.read() == H("90 41 FF")
    assert link.read() == H("90 51 FF")
    assert emu.pose_units() == (128, -64)
    link.send("81 09 06 12 FF")
    assert v.parse_reply(link.read()).pan_tilt() == (128, -64)


def test_inquiries_answer_at_once_without_ack(link, emu):
    emu.core.set_pose(-2267, -400, zoom=0x4000)
    link.send("81 09 06 12 FF")
    assert link.read() == H("90 50 0F 07 02 05 0F 0E 07 00 FF")  # pan -170, tilt -30 deg
    link.send("81 09 04 47 FF")
    assert link.read() == H("90 50 04 00 00 00 FF")


def test_relative_move_is_relative_to_the_target(link, emu):
    emu.core.set_pose(100, 50)
    link.send(v.encode(v.RelativePosition(-32, 128, 0x18, 0x17)))
    assert [link.read(), link.read()] == [H("90 41 FF"), H("90 51 FF")]
    assert emu.pose_units() == (68, 178)


def test_syntax_length_and_not_executable_errors(link, emu):
    link.send("81 01 7E 7E FF")  # no such command
    assert link.read() == H("90 60 02 FF")
    link.send("81 01 06 02 19 17 00 00 00 00 00 00 00 00 FF")  # pan speed 0x19 > the D70's 0x18
    assert link.read() == H("90 60 02 FF")
    link.send("81" + " 01" * 15 + " FF")  # 17 bytes
    assert link.read() == H("90 60 01 FF")
    link.send(v.encode(v.AbsolutePosition(2268, 0, 0x18, 0x17)))  # one unit past +170 deg
    assert link.read() == H("90 61 41 FF")
    link.send(v.encode(v.AbsolutePosition(0, 1201, 0x18, 0x17)))  # past +90 deg tilt
    assert link.read() == H("90 61 41 FF")
    link.send(v.encode(v.ZoomDirect(0x4001)))  # past the optical tele end
    assert link.read() == H("90 61 41 FF")
    assert emu.pose_units() == (0, 0) and emu.counters["error_41"] == 3


def test_packets_for_other_addresses_or_garbage_are_ignored(link, emu):
    link.send("82 01 06 04 FF")  # camera 2 is not on this chain
    link.send("00 11 22 FF")  # not a packet
    link.send("81 09 06 12 FF")
    assert link.read() == H("90 50 00 00 00 00 00 00 00 00 FF")  # the first answer is the inquiry's
    assert emu.counters["other_address"] == 1 and emu.counters["malformed"] == 1


def test_two_sockets_then_buffer_full_then_cancel(link, emu):
    emu.core.time_scale = 1.0  # both commands must still run when the cancels come, however slow the host
    link.send(v.encode(v.AbsolutePosition(1000, 0, 0x01, 0x01)))  # 75 deg at 2 deg/s: long
    assert link.read() == H("90 41 FF")
    link.send(v.encode(v.ZoomDirect(0x4000)))
    assert link.read() == H("90 42 FF")
    link.send(v.encode(v.Home()))
    assert link.read() == H("90 60 03 FF")  # a third command: buffer full
    assert emu.core.busy_sockets() == [1, 2]
    link.send("81 21 FF")
    assert link.read() == H("90 61 04 FF")  # canceled, and no completion for it ever
    link.send("81 21 FF")
    assert link.read() == H("90 61 05 FF")  # nothing left in socket 1
    pan, _ = emu.pose_units()
    assert 0 <= pan < 1000  # stopped where it was, short of the target
    link.send("81 22 FF")
    assert link.read() == H("90 62 04 FF")
    link.send("81 09 06 12 FF")  # the canceled commands sent nothing else before this answer
    assert v.parse_reply(link.read()).pan_tilt() == (pan, 0)


def test_completion_comes_no_earlier_than_the_modelled_move_time(link, emu):
    m = emu.core.model
    expected = m.move_time_s(128, 0, 0x0C, 0x0C) * SCALE
    t0 = time.monotonic()  # the move cannot start before the command is sent
    link.send(v.encode(v.AbsolutePosition(128, 0, 0x0C, 0x0C)))
    assert link.read() == H("90 41 FF")
    assert link.read() == H("90 51 FF")
    assert time.monotonic() - t0 >= expected
    assert expected > m.move_time_s(32, 0, 0x0C, 0x0C) * SCALE  # farther takes longer
    assert expected > m.move_time_s(128, 0, 0x18, 0x17) * SCALE  # faster takes less


def test_a_new_move_supersedes_the_running_one(link, emu):
    emu.core.time_scale = 1.0
    link.send(v.encode(v.AbsolutePosition(1000, 0, 0x01, 0x01)))
    assert link.read() == H("90 41 FF")
    link.send(v.encode(v.AbsolutePosition(-64, 0, 0x18, 0x17)))
    assert link.read() == H("90 42 FF")
    assert link.read() == H("90 51 FF")  # the first completes at once
    assert link.read() == H("90 52 FF")
    assert emu.pose_units() == (-64, 0)


def test_drive_runs_until_stop(link, emu):
    link.send(v.encode(v.Drive(v.Direction.RIGHT, 0x18, 0x17)))
    assert [link.read(), link.read()] == [H("90 41 FF"), H("90 51 FF")]  # done once moving
    deadline = time.monotonic() + 2.0
    while emu.pose_units()[0] <= 0 and time.monotonic() < deadline:
        time.sleep(0.005)
    link.send(v.encode(v.Drive(v.Direction.STOP, 0x18, 0x17)))
    assert [link.read(), link.read()] == [H("90 41 FF"), H("90 51 FF")]
    a = emu.pose_units()
    assert 0 < a[0] <= 2267 and a[1] == 0
    link.send("81 09 06 12 FF")
    assert v.parse_reply(link.read()).pan_tilt() == a  # stopped: the pose holds


def test_home_reset_if_clear_and_address_set(link, emu):
    emu.core.set_pose(300, 200)
    link.send("81 01 06 04 FF")
    assert [link.read(), link.read()] == [H("90 41 FF"), H("90 51 FF")]
    assert emu.pose_units() == (0, 0)
    emu.core.time_scale = 0.001
    link.send("81 01 06 05 FF")
    assert [link.read(), link.read()] == [H("90 41 FF"), H("90 51 FF")]
    link.send("88 01 00 01 FF")
    assert link.read() == H("88 01 00 01 FF")  # the broadcast comes back round the chain
    link.send("81 01 00 01 FF")
    assert link.read() == H("90 50 FF")
    link.send("88 30 01 FF")
    assert link.read() == H("88 30 02 FF")  # one camera


def test_serial_port_paces_bytes_at_9600_baud(emu):
    lk = Link(emu.ports["serial"])
    try:
        t0 = time.monotonic()
        lk.send("81 09 06 12 FF")  # 5 bytes in, 11 bytes out
        assert lk.read() is not None
        assert time.monotonic() - t0 >= (5 + 11) * 10 / 9600  # 16.7 ms on a 9600 8N1 line
    finally:
        lk.close()


# ---------------------------------------------------------------------------------------------- UDP

def test_udp_replies_echo_the_sequence_number(udp, emu):
    udp.send(v.IP_COMMAND, 7, v.encode(v.AbsolutePosition(64, 32, 0x18, 0x17)))
    assert udp.read() == v.IpMessage(v.IP_REPLY, 7, H("90 41 FF"))
    assert udp.read() == v.IpMessage(v.IP_REPLY, 7, H("90 51 FF"))
    udp.send(v.IP_INQUIRY, 8, "81 09 06 12 FF")
    reply = udp.read()
    assert reply.payload_type == v.IP_REPLY and reply.seq == 8
    assert v.parse_reply(reply.payload).pan_tilt() == (64, 32)


def test_udp_repeated_sequence_number_is_not_run_twice(udp, emu):
    rel = v.encode(v.RelativePosition(32, 0, 0x18, 0x17))
    udp.send(v.IP_COMMAND, 1, rel)
    assert [udp.read().payload, udp.read().payload] == [H("90 41 FF"), H("90 51 FF")]
    udp.send(v.IP_COMMAND, 1, rel)  # a retransmission: same sequence number
    assert udp.read() == v.IpMessage(v.IP_CONTROL, 1, v.CONTROL_ERROR_SEQUENCE)
    assert emu.pose_units() == (32, 0) and emu.counters["RelativePosition"] == 1
    udp.send(v.IP_COMMAND, 2, rel)  # a new sequence number runs
    assert [udp.read().payload, udp.read().payload] == [H("90 41 FF"), H("90 51 FF")]
    assert emu.pose_units() == (64, 0)
    udp.send(v.IP_CONTROL, 0, v.CONTROL_RESET)  # RESET forgets the numbers
    assert udp.read().payload_type == v.IP_CONTROL_REPLY
    udp.send(v.IP_COMMAND, 1, rel)
    assert udp.read().payload == H("90 41 FF")


def test_udp_bad_payload_type_and_malformed_datagrams(udp, emu):
    udp.send(0x0300, 5, "81 09 06 12 FF")
    assert udp.read() == v.IpMessage(v.IP_CONTROL, 5, v.CONTROL_ERROR_MESSAGE)
    udp.sock.send(H("01 00 00 09 00 00 00 06 81 09 06 12 FF"))  # length says 9, 5 bytes follow
    udp.send(v.IP_INQUIRY, 6, "81 09 06 12 FF")
    assert udp.read().seq == 6  # the bad datagram was dropped, the link still answers
    assert emu.counters["udp_malformed"] == 1


# -------------------------------------------------------------------------------------------- faults

def test_drop_fault_drops_the_matching_reply_only(link, emu):
    emu.inject("drop", 1, match="ack")
    link.send(v.encode(v.Home()))
    assert link.read() == H("90 51 FF")  # the ACK was dropped, the completion was not
    assert emu.counters["dropped_replies"] == 1 and emu.faults.snapshot() == []


def test_delay_and_corrupt_faults(link, emu):
    emu.inject("delay", 1, seconds=0.15)
    t0 = time.monotonic()
    link.send("81 09 06 12 FF")
    assert link.read() is not None and time.monotonic() - t0 >= 0.15
    emu.inject("corrupt", 1)
    link.send("81 09 06 12 FF")
    bad = link.read()
    assert bad == H("10 50 00 00 00 00 00 00 00 00 FF")
    with pytest.raises(v.ProtocolError):
        v.parse_reply(bad)


def test_error_fault_answers_without_running(link, emu):
    emu.inject("error", 1, code=v.ERR_NOT_EXECUTABLE)
    link.send(v.encode(v.AbsolutePosition(100, 0, 0x18, 0x17)))
    assert link.read() == H("90 61 41 FF")
    assert emu.pose_units() == (0, 0)
    emu.inject("error", 1, code=v.ERR_BUFFER_FULL)
    link.send(v.encode(v.Home()))
    assert link.read() == H("90 60 03 FF")


def test_close_fault_closes_the_connection(link, emu):
    emu.inject("close", 1)
    link.send("81 09 06 12 FF")
    assert link.read() == b""  # EOF, no answer
    assert emu.counters["closed_by_fault"] == 1


def test_faults_validate_their_arguments(emu):
    for bad in (dict(fault="explode"), dict(fault="drop", count=0), dict(fault="drop", match="nope"),
                dict(fault="delay", seconds=-1)):
        with pytest.raises(ValueError):
            emu.inject(**bad)


# --------------------------------------------------------------------------------------------- video

def test_pose_stamp_survives_jpeg():
    for pose in ((0, 0), (-2267, -400), (2267, 1200), (-1, 1), (400, 1050)):
        img = np.full((240, 320, 3), 90, np.uint8)
        stamp_pose(img, *pose)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 60])
        assert read_pose_stamp(cv2.imdecode(buf, cv2.IMREAD_COLOR)) == pose
    assert read_pose_stamp(np.zeros((240, 320, 3), np.uint8)) is None  # no stamp, no pose


def _read_until(cap, predicate, max_frames=90):
    """Read frames until predicate(frame) holds; returns (frame, frames read) or (None, n)."""
    for n in range(1, max_frames + 1):
        ok, frame = cap.read()
        assert ok, "MJPEG stream stopped"
        if predicate(frame):
            return frame, n
    return None, max_frames


def test_mjpeg_stream_read_by_cv2_changes_after_a_move(emu, link):
    cap = cv2.VideoCapture(emu.urls["mjpeg"], cv2.CAP_FFMPEG)
    try:
        assert cap.isOpened()
        before, _ = _read_until(cap, lambda f: read_pose_stamp(f) == (0, 0))
        assert before is not None and before.shape == (240, 320, 3)
        link.send(v.encode(v.AbsolutePosition(128, 64, 0x18, 0x17)))
        assert [link.read(), link.read()] == [H("90 41 FF"), H("90 51 FF")]
        after, n = _read_until(cap, lambda f: read_pose_stamp(f) == (128, 64))
        assert after is not None, "no frame showed the new pose"
        assert np.abs(after[40:].astype(int) - before[40:].astype(int)).mean() > 2  # the picture moved too
    finally:
        cap.release()


def test_freeze_fault_repeats_frames_while_the_camera_moves(emu):
    cap = cv2.VideoCapture(emu.urls["mjpeg"], cv2.CAP_FFMPEG)
    try:
        assert _read_until(cap, lambda f: read_pose_stamp(f) == (0, 0))[0] is not None
        emu.inject("freeze", 5)
        emu.core.set_pose(200, 100)
        stale = 0
        for _ in range(90):
            ok, frame = cap.read()
            assert ok
            if read_pose_stamp(frame) == (200, 100):
                break
            stale += 1
        else:
            pytest.fail("the stream never caught up after the freeze")
        assert stale >= 5  # the frozen frames, plus whatever was already in flight
    finally:
        cap.release()


def test_a_failing_frame_source_does_not_stop_the_stream():
    calls = {"n": 0}

    def flaky(pan, tilt):
        calls["n"] += 1
        if calls["n"] > 1:
            raise RuntimeError("renderer crashed")
        return np.full((120, 160, 3), 100, np.uint8)

    cfg = EmulatorConfig(serial_port=None, tcp_port=None, udp_port=None, fps=60, time_scale=0)
    with CameraEmulator(cfg, frame_fn=flaky) as e:
        cap = cv2.VideoCapture(e.urls["mjpeg"], cv2.CAP_FFMPEG)
        try:
            ok, frame = cap.read()
            assert ok and frame.shape == (120, 160, 3)
            e.core.set_pose(64, 32)  # a new pose: the source is asked again, fails, and keeps failing
            for _ in range(6):
                ok, frame = cap.read()
                assert ok and frame.shape == (120, 160, 3)  # the last good frame, again
        finally:
            cap.release()
        assert e.state()["frame_errors"] >= 3


class MjpegReader:
    """The emulator's MJPEG stream as whole JPEGs (bytes), read with bounded timeouts."""

    def __init__(self, url: str):
        self.resp = urllib.request.urlopen(url, timeout=2.0)

    def next(self) -> bytes:
        while (line := self.resp.readline()) and not line.startswith(b"Content-Length:"):
            pass
        assert line, "MJPEG stream ended"
        size = int(line.split(b":")[1])
        self.resp.readline()  # the blank line after the part's headers
        return self.resp.read(size)

    def close(self):
        self.resp.close()


def test_a_still_camera_is_not_rendered_again_and_a_move_renders_once():
    """Frames keep coming at the frame rate; the source is called for the first frame and once per pose the
    camera arrives at (time scale 0: a move is one jump), and the held JPEG is sent in between."""
    calls = []
    pattern = emu_mod.TestPattern(160, 120)

    def counted(pan, tilt):
        calls.append((pan, tilt))
        return pattern(pan, tilt)

    cfg = EmulatorConfig(serial_port=None, tcp_port=None, udp_port=None, fps=60, time_scale=0, stamp_pose=True)
    with CameraEmulator(cfg, frame_fn=counted) as e:
        stream = MjpegReader(e.urls["mjpeg"])
        try:
            still = [stream.next() for _ in range(15)]
            assert len(set(still)) == 1 and len(calls) == 1  # standing still: one render, the same bytes
            served = e.state()["frames_served"]
            e.core.handle(v.encode(v.AbsolutePosition(128, 64, 0x18, 0x17)), lambda reply: None)
            for _ in range(600):  # frames still in the socket's buffers show the old pose
                if (first := stream.next()) != still[0]:
                    break
            moved = [first] + [stream.next() for _ in range(15)]
            assert len(set(moved)) == 1
            assert read_pose_stamp(cv2.imdecode(np.frombuffer(first, np.uint8), cv2.IMREAD_COLOR)) == (128, 64)
            state = e.state()
            assert len(calls) == 2 and state["renders"] == 2  # the move rendered once
            assert state["frames_served"] >= served + 15
        finally:
            stream.close()


def test_default_frame_source_draws_the_pose():
    pattern = emu_mod.TestPattern(320, 240, face=True)
    a, b = pattern(0.0, 0.0), pattern(0.1, 0.05)
    assert a.shape == (240, 320, 3) and a.dtype == np.uint8
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 2


# ------------------------------------------------------------------------------------ control and CLI

def _http(url: str, method: str = "GET"):
    req = urllib.request.Request(url, method=method, data=b"" if method == "POST" else None)
    with urllib.request.urlopen(req, timeout=2.0) as r:
        return json.loads(r.read())


def test_http_control_api(emu):
    base = f"http://127.0.0.1:{emu.ports['http']}"
    emu.core.set_pose(-32, 64)
    state = _http(base + "/state")
    assert (state["pan_units"], state["tilt_units"], state["model"]) == (-32, 64, "EVI-D70")
    assert _http(base + "/inject?fault=drop&count=2&match=completion", "POST")["injected"]["remaining"] == 2
    assert _http(base + "/state")["faults"][0]["name"] == "drop"
    with pytest.raises(urllib.error.HTTPError) as e:
        _http(base + "/inject?fault=explode", "POST")
    assert e.value.code == 400
    _http(base + "/clear", "POST")
    assert _http(base + "/state")["faults"] == []
    with urllib.request.urlopen(base + "/snapshot.jpg", timeout=2.0) as r:
        jpeg = np.frombuffer(r.read(), np.uint8)
    assert read_pose_stamp(cv2.imdecode(jpeg, cv2.IMREAD_COLOR)) == (-32, 64)


def test_cli_starts_prints_urls_and_stops(capsys):
    args = ["--serial-port", "0", "--tcp-port", "0", "--udp-port", "0", "--http-port", "-1",
            "--time-scale", "0.1", "--drop-replies", "1", "--run-for", "0.2"]
    assert emu_mod.main(args) == 0
    urls = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert urls["serial"].startswith("socket://127.0.0.1:") and urls["udp"].startswith("visca-udp://")
    assert "mjpeg" not in urls
    assert emu_mod.main(["--size", "big", "--run-for", "0"]) == 2


def test_a_moving_camera_renders_at_most_motion_fps_and_its_arrival_at_once():
    calls = []
    pattern = emu_mod.TestPattern(160, 120)

    def counted(pan, tilt):
        calls.append((pan, tilt))
        return pattern(pan, tilt)

    # 800 units at full speed: 0.6 s on the camera, 1.2 s at time scale 2; 60 fps would render ~72 frames
    cfg = EmulatorConfig(serial_port=None, tcp_port=None, udp_port=None, fps=60, motion_fps=5, time_scale=2.0,
                         stamp_pose=True)
    with CameraEmulator(cfg, frame_fn=counted) as e:
        stream = MjpegReader(e.urls["mjpeg"])  # a viewer: frames are produced
        try:
            stream.next()
            done = threading.Event()
            e.core.handle(v.encode(v.AbsolutePosition(800, 0, 0x18, 0x17)),
                          lambda reply: done.set() if reply[1] >> 4 == 5 else None)
            assert done.wait(10.0), "no completion"
            with urllib.request.urlopen(f"http://127.0.0.1:{e.ports['http']}/snapshot.jpg", timeout=2.0) as r:
                jpeg = np.frombuffer(r.read(), np.uint8)  # the first frame produced after the request
            assert read_pose_stamp(cv2.imdecode(jpeg, cv2.IMREAD_COLOR)) == (800, 0)
            # the first frame, about 1.2 s x 5 on the way, the arrival (and a little slack for timing)
            assert 3 <= len(calls) <= 1 + 7 + 1 + 2, len(calls)
        finally:
            stream.close()
