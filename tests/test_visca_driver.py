"""PTZCamera against the emulator over serial (pyserial socket://, paced at 9600 baud), raw TCP and UDP.

Loopback only, ephemeral ports, short deadlines: a failure here ends in seconds, never hangs.
"""

import math
import socket
import time

import pytest

from facefind_common.camera import visca as v
from facefind_common.camera.driver import (
    CameraTimeout,
    DriverConfig,
    LinkDown,
    OutOfRange,
    PTZCamera,
    SerialTransport,
    TCPTransport,
    UDPTransport,
    open_transport,
)
from facefind_common.camera.emulator import CameraEmulator, EmulatorConfig
from facefind_common.core.mdp import PTZ_ACTIONS

SCALE = 0.05
FAST = DriverConfig(ack_timeout_s=0.5, udp_retry_s=0.1, udp_retries=4, completion_margin_s=1.0)
TRANSPORTS = ["serial", "tcp", "udp"]


@pytest.fixture(scope="module")
def emu():
    with CameraEmulator(EmulatorConfig(time_scale=SCALE, http_port=None)) as e:
        yield e


@pytest.fixture(autouse=True)
def _fresh(emu):
    emu.reset()
    emu.core.time_scale = SCALE
    yield
    emu.reset()


@pytest.fixture(params=TRANSPORTS)
def kind(request):
    return request.param


@pytest.fixture
def cam(emu, kind):
    c = PTZCamera(emu.urls[kind], config=FAST)
    emu.counters.clear()  # count from here, not from the link set-up
    yield c
    c.close()


def test_open_transport_picks_by_scheme():
    assert isinstance(open_transport("/dev/ttyUSB0"), SerialTransport)
    assert isinstance(open_transport("COM3"), SerialTransport)
    assert isinstance(open_transport("socket://10.0.0.5:4001"), SerialTransport)
    assert isinstance(open_transport("rfc2217://10.0.0.5:4001"), SerialTransport)
    t = open_transport("visca-udp://10.0.0.5")
    assert isinstance(t, UDPTransport) and t.port == 52381
    t = open_transport("visca-tcp://10.0.0.5:5678")
    assert isinstance(t, TCPTransport) and (t.host, t.port) == ("10.0.0.5", 5678)
    assert open_transport("socket://h:1", DriverConfig(baud=38400)).baud == 38400
    for bad in ("visca-tcp://10.0.0.5", "http://camera/"):
        with pytest.raises(ValueError):
            open_transport(bad)


def test_absolute_move_then_position(cam, emu):
    cam.absolute(math.pi / 6, -math.pi / 6)  # the soft-limit corner is allowed
    assert emu.pose_units() == (400, -400)
    pan, tilt = cam.position()
    assert pan == pytest.approx(math.pi / 6, abs=1e-3) and tilt == pytest.approx(-math.pi / 6, abs=1e-3)
    assert cam.position_units() == (400, -400)


def test_relative_moves_are_the_papers_actions(cam, emu):
    for action, (d_pan, d_tilt) in zip(PTZ_ACTIONS, v.ptz_action_units(), strict=True):
        emu.core.set_pose(0, 0)
        cam.position_units()  # the driver re-reads where the camera is
        args = (action.delta, 0.0) if action.axis == "pan" else (0.0, action.delta)
        cam.relative(*args)
        assert emu.pose_units() == (d_pan, d_tilt)
    assert emu.counters["RelativePosition"] == 8


def test_wait_false_then_wait_completion(cam, emu):
    p = cam.absolute_units(-128, 96, wait=False)
    assert not p.finished or emu.pose_units() == (-128, 96)
    cam.wait_completion(timeout=2.0)
    assert p.done and emu.pose_units() == (-128, 96) and cam.pending == ()


def test_zoom_and_zoom_inquiry(cam, emu):
    cam.zoom(0x2000)
    assert cam.zoom_position() == 0x2000 == emu.zoom_units()
    with pytest.raises(ValueError):
        cam.zoom(0x4001)


def test_home_and_stop(cam, emu):
    cam.absolute_units(64, 64)
    cam.home()
    assert emu.pose_units() == (0, 0)
    cam.stop()
    assert emu.counters["Drive"] == 1


def test_soft_limits_send_nothing(cam, emu):
    packets = emu.counters["packets"]
    with pytest.raises(OutOfRange) as e:
        cam.absolute(math.pi / 6 + 0.01, 0.0)
    assert e.value.target == (408, 0)  # 30.57 deg
    with pytest.raises(OutOfRange):
        cam.absolute(0.0, 7 * math.pi / 16 + 0.01)
    cam.absolute_units(400, 1050)  # the corner of the paper's range
    with pytest.raises(OutOfRange):
        cam.relative(math.pi / 75, 0.0)  # one action further right
    with pytest.raises(OutOfRange):
        cam.relative_units(0, 32)
    assert emu.counters["packets"] == packets + 1  # only the allowed move reached the camera
    assert emu.pose_units() == (400, 1050)


def test_mechanical_limit_is_not_executable(emu, kind):
    with PTZCamera(emu.urls[kind], config=FAST, soft_limits=None) as c:
        with pytest.raises(v.CameraError) as e:
            c.absolute(math.radians(175), 0.0)  # the EVI-D70 stops at 170 deg
        assert e.value.code == v.ERR_NOT_EXECUTABLE
        c.absolute(math.radians(170), 0.0)
        assert emu.pose_units() == (2267, 0)


def test_error_reply_becomes_camera_error(cam, emu):
    emu.inject("error", 1, code=v.ERR_NOT_EXECUTABLE)
    with pytest.raises(v.CameraError, match="not executable"):
        cam.absolute_units(32, 0)
    cam.absolute_units(32, 0)  # the next one runs
    assert emu.pose_units() == (32, 0)


def test_buffer_full_backs_off_and_retries(cam, emu):
    emu.core.time_scale = 0.25  # the zoom runs 0.5 s: still busy when the third command comes
    slow = cam.absolute_units(128, 0, speed=(0x01, 0x01), wait=False)  # 9.6 deg at 2 deg/s
    zoom = cam.zoom(0x4000, wait=False)  # socket 2
    cam.absolute_units(-32, 0)  # a third command: full until the zoom frees a socket
    assert cam.stats.buffer_full >= 1 and emu.counters["error_03"] >= 1
    cam.wait_completion(timeout=3.0)
    assert slow.done and zoom.done
    assert emu.pose_units() == (-32, 0) and emu.zoom_units() == 0x4000


def test_cancel(cam, emu):
    emu.core.time_scale = 1.0
    p = cam.absolute_units(400, 0, speed=(0x01, 0x01), wait=False)  # 30 deg at 2 deg/s
    assert cam.cancel() == 1
    assert p.error is not None and p.error.code == v.ERR_CANCELED
    pan, _ = cam.position_units()
    assert 0 <= pan < 400


def test_lost_ack_over_udp_retransmits_without_a_double_move(emu):
    emu.core.time_scale = 0.5  # 2.4 deg at 2 deg/s = 0.6 s: the completion comes after the retransmit
    with PTZCamera(emu.urls["udp"], config=FAST) as c:
        emu.counters.clear()
        emu.inject("drop", 1, match="ack")
        c.relative_units(32, 0, speed=(0x01, 0x01))
        assert emu.pose_units() == (32, 0)  # not 64
        assert c.stats.retransmits >= 1 and c.stats.sequence_errors == 1
        assert emu.counters["udp_repeats"] >= 1 and emu.counters["RelativePosition"] == 1
        c.relative_units(32, 0)  # and the link carries on
        assert emu.pose_units() == (64, 0)


def test_lost_ack_and_completion_arrives_first_over_udp(emu):
    with PTZCamera(emu.urls["udp"], config=FAST) as c:
        emu.inject("drop", 1, match="ack")
        c.relative_units(-32, 0)  # fast: the completion beats the retransmit timer
        assert emu.pose_units() == (-32, 0) and emu.counters["RelativePosition"] == 1


def test_corrupted_reply_is_dropped_and_counted(emu, kind):
    with PTZCamera(emu.urls[kind], config=FAST) as c:
        emu.inject("corrupt", 1, match="ack")
        if kind == "udp":
            c.absolute_units(32, 0)  # UDP recovers (completion by sequence number)
            assert emu.pose_units() == (32, 0)
        else:
            t0 = time.monotonic()
            with pytest.raises(CameraTimeout, match="did not answer"):
                c.absolute_units(32, 0)
            assert time.monotonic() - t0 < 3.0
            c.absolute_units(64, 0)  # stale bytes are drained, the link carries on
            assert emu.pose_units() == (64, 0)
        assert c.stats.malformed == 1


def test_dropped_replies_give_a_clear_timeout_not_a_hang(emu, kind):
    with PTZCamera(emu.urls[kind], config=FAST) as c:
        emu.inject("drop", 1000)
        t0 = time.monotonic()
        with pytest.raises(CameraTimeout, match="did not answer"):
            c.absolute_units(32, 0)
        with pytest.raises(CameraTimeout):
            c.position()
        assert time.monotonic() - t0 < 5.0
        emu.clear_faults()
        assert c.position_units() == (32, 0)  # the command did run; only its replies were lost


def test_dropped_completion_times_out_from_the_move_time(emu, kind):
    with PTZCamera(emu.urls[kind], config=FAST) as c:
        c.position()
        emu.inject("drop", 1, match="completion")
        t0 = time.monotonic()
        with pytest.raises(CameraTimeout, match="no completion"):
            c.absolute_units(32, 0)
        assert time.monotonic() - t0 < 3.0  # 2 x the modelled 24 ms + the 1 s margin
        c.absolute_units(0, 0)
        assert emu.pose_units() == (0, 0)


@pytest.mark.parametrize("kind", ["serial", "tcp"])
def test_closed_connection_raises_link_down_then_reconnects(emu, kind):
    with PTZCamera(emu.urls[kind], config=FAST) as c:
        emu.inject("close", 1)
        with pytest.raises(LinkDown):
            c.absolute_units(32, 0)
        c.absolute_units(32, 0)  # auto_reconnect: the next call opens a new link
        assert c.stats.reconnects == 1 and emu.pose_units() == (32, 0)


def test_without_auto_reconnect_the_caller_reconnects(emu):
    cfg = DriverConfig(ack_timeout_s=0.5, auto_reconnect=False)
    with PTZCamera(emu.urls["tcp"], config=cfg) as c:
        emu.inject("close", 1)
        with pytest.raises(LinkDown):
            c.position()
        with pytest.raises(LinkDown, match="reconnect"):
            c.position()
        c.reconnect()
        assert c.position_units() == (0, 0)


def test_calls_after_close_raise_until_reconnect(emu):
    c = PTZCamera(emu.urls["tcp"], config=FAST)
    c.close()
    with pytest.raises(LinkDown, match="closed"):
        c.position()
    c.reconnect()
    assert c.position_units() == (0, 0)
    c.close()


def test_udp_survives_a_camera_that_forgot_the_session(emu):
    with PTZCamera(emu.urls["udp"], config=FAST) as c:
        emu.inject("close", 1)  # UDP: the emulator drops the command and forgets the client
        c.absolute_units(-64, 32)
        assert emu.pose_units() == (-64, 32) and c.stats.retransmits >= 1


def test_no_camera_is_link_down_quickly():
    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for url in (f"visca-tcp://127.0.0.1:{port}", f"socket://127.0.0.1:{port}", f"visca-udp://127.0.0.1:{port}"):
        t0 = time.monotonic()
        with pytest.raises(LinkDown):
            PTZCamera(url, config=FAST)
        assert time.monotonic() - t0 < 3.0


def test_serial_address_set_finds_no_camera_at_another_address(emu):
    with pytest.raises(LinkDown, match="1 camera"):
        PTZCamera(emu.urls["serial"], address=2, config=FAST)


def test_garbage_on_the_line_is_dropped_and_counted_not_a_crash():
    # loop:// echoes what we send: our own commands are not replies.
    c = PTZCamera("loop://", config=DriverConfig(ack_timeout_s=0.2, init_link=False))
    try:
        with pytest.raises(CameraTimeout):
            c.position()
        assert c.stats.malformed >= 1
    finally:
        c.close()


def test_speed_argument(cam, emu):
    cam.absolute_units(32, 32, speed=0x18)  # one byte: tilt capped at its 0x17
    cam.absolute_units(0, 0, speed=(0x05, 0x03))
    assert emu.pose_units() == (0, 0)
    with pytest.raises(ValueError):
        cam.absolute_units(32, 0, speed=(0x19, 0x01))


class _Rfc2217Bridge:
    """An RFC 2217 server (pyserial's PortManager) in front of the emulator's serial port, like ser2net."""

    def __init__(self, serial_url: str):
        import threading

        import serial
        import serial.rfc2217

        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._serial = serial.serial_for_url(serial_url, timeout=0.05)
        self._stop = threading.Event()
        self._rfc2217 = serial.rfc2217
        self._serial_exc = serial.SerialException
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self):
        import threading

        self._listener.settimeout(5.0)
        conn, _ = self._listener.accept()
        conn.settimeout(0.05)
        lock = threading.Lock()

        class Out:
            def write(self, data):
                with lock:
                    conn.sendall(data)

        manager = self._rfc2217.PortManager(self._serial, Out())

        def to_client():
            try:
                while not self._stop.is_set():
                    data = self._serial.read(self._serial.in_waiting or 1)
                    if data:
                        Out().write(b"".join(manager.escape(data)))
            except (OSError, self._serial_exc):
                pass  # the bridge is closing

        self._to_client = threading.Thread(target=to_client, daemon=True)
        self._to_client.start()
        while not self._stop.is_set():
            try:
                data = conn.recv(1024)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            self._serial.write(b"".join(manager.filter(data)))
        conn.close()

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        if getattr(self, "_to_client", None) is not None:
            self._to_client.join(2.0)  # its 50 ms read returns before the port closes
        self._serial.close()
        self._listener.close()


@pytest.mark.filterwarnings("ignore:set(Daemon|Name):DeprecationWarning")  # pyserial rfc2217 client
def test_rfc2217_url_through_an_rfc2217_server(emu):
    bridge = _Rfc2217Bridge(emu.urls["serial"])
    try:
        with PTZCamera(f"rfc2217://127.0.0.1:{bridge.port}", config=FAST) as c:
            c.absolute_units(-96, 64)
            assert c.position_units() == (-96, 64) == emu.pose_units()
    finally:
        bridge.close()
