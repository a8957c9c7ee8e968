"""The live view opens in old viewers too (services/liveview/compat.py): a client that offers only the subprotocol
`foxglove.websocket.v1` (Foxglove Studio 1.x, older Lichtblick), which foxglove-sdk alone refuses with HTTP 400,
connects through the view's front and receives camera images; `foxglove.sdk.v1` clients still connect.

The client here is a plain socket speaking RFC 6455 (no WebSocket library), so the subprotocol it offers is
exactly the one named.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import threading
import time

import foxglove
import pytest
from foxglove.channels import CompressedImageChannel
from foxglove.messages import CompressedImage, Timestamp
from test_liveview import feed

from facefind_common.transport import bus
from services.liveview.compat import (
    LEGACY_SUBPROTOCOL,
    SDK_SUBPROTOCOL,
    CompatFront,
    offered_subprotocols,
    with_subprotocol,
)
from services.liveview.liveview import LiveView, LiveViewConfig, calibration_topic

pytestmark = pytest.mark.timeout(60)
JPEG = b"\xff\xd8\xff\xe0" + bytes(200) + b"\xff\xd9"


class Client:
    """A minimal Foxglove WebSocket client: the upgrade with the given subprotocols, text and binary frames."""

    def __init__(self, port: int, protocols: list[str] | None, timeout: float = 10.0):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        lines = ["GET / HTTP/1.1", f"Host: 127.0.0.1:{port}", "Upgrade: websocket", "Connection: Upgrade",
                 f"Sec-WebSocket-Key: {key}", "Sec-WebSocket-Version: 13"]
        if protocols is not None:
            lines.append(f"Sec-WebSocket-Protocol: {', '.join(protocols)}")
        self.sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                break
            self.buf += chunk
        head, _, self.buf = self.buf.partition(b"\r\n\r\n")
        self.status = int(head.split()[1]) if head else 0
        self.headers = {k.strip().lower(): v.strip() for k, _, v in
                        (ln.decode("latin-1").partition(":") for ln in head.split(b"\r\n")[1:])}

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def frame(self) -> tuple[int, bytes]:
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._read(8))[0]
        return b0 & 0x0F, self._read(n)  # a server's frames are not masked; these are never fragmented

    def send_text(self, obj: dict) -> None:
        data = json.dumps(obj).encode()
        mask = os.urandom(4)
        header = bytes([0x81]) + (bytes([0x80 | len(data)]) if len(data) < 126 else
                                  bytes([0x80 | 126]) + struct.pack(">H", len(data)))
        self.sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def receive(self, topic_suffix: str, deadline_s: float) -> tuple[dict, bytes]:
        """Subscribes to the first advertised channel whose topic ends in topic_suffix; returns (channel, first
        message payload)."""
        channel = None
        deadline = time.monotonic() + deadline_s
        while time.monotonic() < deadline:
            op, data = self.frame()
            if op == 1:  # text
                msg = json.loads(data)
                if msg.get("op") == "advertise" and channel is None:
                    for ch in msg["channels"]:
                        if ch["topic"].endswith(topic_suffix):
                            channel = ch
                            self.send_text({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ch["id"]}]})
                            break
            elif op == 2 and data[0] == 1:  # binary MessageData: op, subscription id, log time, payload
                sub, _ = struct.unpack("<IQ", data[1:13])
                if sub == 1:
                    return channel, data[13:]
        raise AssertionError(f"no message on *{topic_suffix} within {deadline_s} s (channel {channel})")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def sdk_behind_front():
    """A bare foxglove-sdk server logging a JPEG image every 20 ms, and the front before it."""
    ctx = foxglove.Context()
    server = foxglove.start_server(host="127.0.0.1", port=0, context=ctx)
    front = CompatFront(server.port).start()
    channel = CompressedImageChannel("cam/image", context=ctx)
    stop = threading.Event()

    def log() -> None:
        while not stop.wait(0.02):
            channel.log(CompressedImage(timestamp=Timestamp(sec=1, nsec=0), frame_id="cam", data=JPEG, format="jpeg"))

    t = threading.Thread(target=log, daemon=True)
    t.start()
    try:
        yield server, front
    finally:
        stop.set()
        t.join(5)
        front.stop()
        server.stop()


def test_the_sdk_alone_refuses_a_client_that_offers_only_the_old_subprotocol(sdk_behind_front):
    server, _ = sdk_behind_front
    c = Client(server.port, [LEGACY_SUBPROTOCOL])
    assert c.status == 400  # why the front exists: if a newer SDK accepts it, the front can go
    c.close()


@pytest.mark.parametrize("offered", [[LEGACY_SUBPROTOCOL], [SDK_SUBPROTOCOL], [SDK_SUBPROTOCOL, LEGACY_SUBPROTOCOL]])
def test_old_and_new_clients_connect_through_the_front_and_receive_images(sdk_behind_front, offered):
    _, front = sdk_behind_front
    c = Client(front.port, offered)
    try:
        assert c.status == 101
        # the answer names a protocol the client offered: the old name to an old client
        assert c.headers["sec-websocket-protocol"] == (SDK_SUBPROTOCOL if SDK_SUBPROTOCOL in offered
                                                       else LEGACY_SUBPROTOCOL)
        channel, payload = c.receive("cam/image", 10)
        assert channel["schemaName"] == "foxglove.CompressedImage"
        assert JPEG in payload  # the protobuf message carries the JPEG bytes unchanged
    finally:
        c.close()
    assert front.accepted >= 1
    assert front.renamed == (1 if offered == [LEGACY_SUBPROTOCOL] else 0)


def test_the_front_passes_other_offers_to_the_sdk_and_survives_bad_handshakes(sdk_behind_front):
    _, front = sdk_behind_front
    for offered in (None, ["something.else"]):
        c = Client(front.port, offered)
        assert c.status == 400  # the SDK's own answer, unchanged
        c.close()
    junk = socket.create_connection(("127.0.0.1", front.port), timeout=5)
    junk.sendall(b"GET / HTTP/1.1\r\nX: " + b"a" * 20000)  # a header block past the limit: closed
    assert junk.recv(100) == b""
    junk.close()
    assert front.refused >= 1
    c = Client(front.port, [LEGACY_SUBPROTOCOL])  # and it still serves
    assert c.status == 101
    c.close()


def test_header_helpers():
    head = (b"GET / HTTP/1.1\r\nHost: x\r\nSec-WebSocket-Protocol: a, foxglove.websocket.v1\r\n"
            b"sec-websocket-protocol: b\r\n\r\n")
    assert offered_subprotocols(head) == ["a", LEGACY_SUBPROTOCOL, "b"]
    renamed = with_subprotocol(head, SDK_SUBPROTOCOL)
    assert offered_subprotocols(renamed) == [SDK_SUBPROTOCOL]
    assert renamed.startswith(b"GET / HTTP/1.1\r\nHost: x\r\n") and renamed.endswith(b"\r\n\r\n")


def test_the_live_view_sends_an_old_client_camera_images_and_calibrations(router):
    """The live view as `facefind up` runs it (its own front), fed synthetic segments over a real router."""
    stop = threading.Event()
    feeder = threading.Thread(target=feed, args=(router, stop), daemon=True)
    cfg = LiveViewConfig(rig="ptz", connect=(router,), port=0, q_values=False, progress_every_s=0)
    with bus.open_session("client", connect=[router]) as session:
        view = LiveView(cfg, session)
        runner = threading.Thread(target=view.run, args=(stop,), daemon=True)
        runner.start()
        feeder.start()
        clients = []
        try:
            for suffix in ("actor-0/image", "bridge/calibration"):
                c = Client(view.port, [LEGACY_SUBPROTOCOL], timeout=30.0)  # a loaded machine: as long as the wait
                clients.append(c)
                assert c.status == 101 and c.headers["sec-websocket-protocol"] == LEGACY_SUBPROTOCOL
                channel, payload = c.receive(suffix, 30)
                if suffix.endswith("image"):
                    assert channel["schemaName"] == "foxglove.CompressedImage"
                    assert b"\xff\xd8\xff" in payload and b"jpeg" in payload  # JPEG bytes and format
                else:
                    assert channel["topic"] == calibration_topic("ptz", "bridge")
                    assert channel["schemaName"] == "foxglove.CameraCalibration"
                    assert b"bridge/episode-" in payload  # in the image's own frame
        finally:
            stop.set()
            for c in clients:
                c.close()
            runner.join(10)
            feeder.join(10)
            view.close()
    assert view.front.renamed == 2
