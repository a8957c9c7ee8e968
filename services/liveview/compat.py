"""A front for the live view's WebSocket server that old viewers can open too.

foxglove-sdk (0.30.3, the newest on PyPI) accepts a WebSocket upgrade only when the client offers the subprotocol
`foxglove.sdk.v1` and answers HTTP 400 "Missing expected sec-websocket-protocol header" otherwise
(rust/foxglove/src/websocket/handshake.rs). Foxglove Studio 1.x and Lichtblick releases before December 2025 offer
only `foxglove.websocket.v1`: the same protocol (JSON text messages and binary opcodes, of which the SDK's newer
ones are only sent to a client that asks for them) under its older name. So this front takes the connections:

    viewer --ws, foxglove.websocket.v1 or foxglove.sdk.v1--> front (host:port) --TCP--> SDK server (127.0.0.1:N)

For each connection it reads the client's upgrade request (at most MAX_HEADER_BYTES, within HANDSHAKE_TIMEOUT_S),
and when `foxglove.sdk.v1` is not among the offered subprotocols but `foxglove.websocket.v1` is, offers the SDK
`foxglove.sdk.v1` instead and names `foxglove.websocket.v1` in the SDK's 101 answer (the accept key depends on
the client's key only, so the handshake stays valid). Then it relays bytes both ways, unchanged: the frames, the
SDK's per-client backlog and its drops are the SDK's own (a stalled viewer stalls only its own relay; the SDK
sees a slow socket, as without the front). Anything else (no subprotocol, a third one) goes to the SDK as it came,
which refuses it as before.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable

SDK_SUBPROTOCOL = "foxglove.sdk.v1"
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"
MAX_HEADER_BYTES = 16 * 1024  # an upgrade request or answer larger than this is refused
HANDSHAKE_TIMEOUT_S = 10.0
MAX_CLIENTS = 32  # connections past this are closed at once (counted)
CHUNK = 64 * 1024


def offered_subprotocols(head: bytes) -> list[str]:
    """The subprotocols a client's upgrade request offers (every Sec-WebSocket-Protocol header, comma lists)."""
    out: list[str] = []
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"sec-websocket-protocol":
            out += [v.strip() for v in value.decode("latin-1").split(",") if v.strip()]
    return out


def with_subprotocol(head: bytes, protocol: str) -> bytes:
    """The header block `head` (ending in a blank line) with its Sec-WebSocket-Protocol headers replaced by one
    naming `protocol`."""
    lines = head.split(b"\r\n")
    kept = [ln for ln in lines[1:] if ln and ln.partition(b":")[0].strip().lower() != b"sec-websocket-protocol"]
    return b"\r\n".join([lines[0], *kept, f"Sec-WebSocket-Protocol: {protocol}".encode("latin-1"), b"", b""])


def is_switching(head: bytes) -> bool:
    """An HTTP answer's status line says 101 Switching Protocols."""
    parts = head.split(b"\r\n", 1)[0].split()
    return len(parts) >= 2 and parts[1] == b"101"


class CompatFront:
    """Listens on host:port (0: any free port) and relays each connection to the SDK server on
    127.0.0.1:upstream_port, as the module docstring says. `start()` binds (OSError when the port is taken) and
    serves from a thread of its own; `stop()` closes the listener and every relay."""

    def __init__(self, upstream_port: int, host: str = "127.0.0.1", port: int = 0, max_clients: int = MAX_CLIENTS,
                 admit: Callable[[bytes], bytes | None] | None = None):
        self.upstream_port = upstream_port
        self.admit = admit  # upgrade request -> None (relay it) or the answer that refuses it (access.py)
        self.forbidden = 0  # refused by `admit` (a foreign Origin, no token)
        self.host = host
        self.requested_port = port
        self.max_clients = max_clients
        self.port: int | None = None
        self.accepted = 0  # connections relayed
        self.renamed = 0  # of them, clients that offered only foxglove.websocket.v1
        self.refused = 0  # closed by the front: too many, a bad or slow handshake, no SDK server
        self._open: set[asyncio.Task] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.base_events.Server | None = None
        self._thread: threading.Thread | None = None

    # -- lifecycle (any thread) -----------------------------------------------------------------------------
    def start(self) -> CompatFront:
        loop = asyncio.new_event_loop()
        try:
            self._server = loop.run_until_complete(
                asyncio.start_server(self._client, self.host, self.requested_port, limit=MAX_HEADER_BYTES))
        except BaseException:
            loop.close()
            raise
        self._loop = loop
        self.port = self._server.sockets[0].getsockname()[1]
        self._thread = threading.Thread(target=loop.run_forever, name="liveview-compat", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        loop = self._loop
        if loop is None:
            return
        self._loop = None

        async def close() -> None:
            self._server.close()
            for task in list(self._open):
                task.cancel()
            await asyncio.gather(*self._open, return_exceptions=True)

        with contextlib.suppress(Exception):
            asyncio.run_coroutine_threadsafe(close(), loop).result(timeout=5)
        loop.call_soon_threadsafe(loop.stop)
        self._thread.join(timeout=5)
        if not loop.is_running():
            loop.close()

    def figures(self) -> dict:
        return {"accepted": self.accepted, "renamed": self.renamed, "refused": self.refused,
                "forbidden": self.forbidden, "open": len(self._open)}

    # -- the loop's thread ------------------------------------------------------------------------------------
    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if len(self._open) >= self.max_clients:
            self.refused += 1
            writer.close()
            return
        self._open.add(task)
        up_writer = None
        try:
            try:
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HANDSHAKE_TIMEOUT_S)
                if self.admit is not None and (refusal := self.admit(head)) is not None:
                    self.forbidden += 1
                    writer.write(refusal)
                    await writer.drain()
                    return
                up_reader, up_writer = await asyncio.wait_for(
                    asyncio.open_connection("127.0.0.1", self.upstream_port, limit=MAX_HEADER_BYTES),
                    HANDSHAKE_TIMEOUT_S)
            except (TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, OSError, ValueError):
                self.refused += 1
                return
            offered = offered_subprotocols(head)
            rename = SDK_SUBPROTOCOL not in offered and LEGACY_SUBPROTOCOL in offered
            up_writer.write(with_subprotocol(head, SDK_SUBPROTOCOL) if rename else head)
            await up_writer.drain()
            try:
                answer = await asyncio.wait_for(up_reader.readuntil(b"\r\n\r\n"), HANDSHAKE_TIMEOUT_S)
            except (TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, OSError, ValueError):
                self.refused += 1
                return
            if rename and is_switching(answer):
                answer = with_subprotocol(answer, LEGACY_SUBPROTOCOL)
                self.renamed += 1
            writer.write(answer)
            await writer.drain()
            self.accepted += 1
            await self._relay(reader, writer, up_reader, up_writer)
        except (OSError, asyncio.CancelledError):
            pass
        finally:
            self._open.discard(task)
            for w in (writer, up_writer):
                if w is not None:
                    w.close()

    async def _relay(self, reader, writer, up_reader, up_writer) -> None:
        """Bytes both ways until either side closes; then both are closed."""

        async def pump(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
            with contextlib.suppress(OSError):
                while chunk := await src.read(CHUNK):
                    dst.write(chunk)
                    await dst.drain()  # a slow reader holds this pump: bounded by the socket buffers

        pumps = [asyncio.ensure_future(pump(reader, up_writer)), asyncio.ensure_future(pump(up_reader, writer))]
        try:
            await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for p in pumps:
                p.cancel()
            await asyncio.gather(*pumps, return_exceptions=True)
