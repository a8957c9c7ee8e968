"""Who may open the live view: an Origin allow-list and an optional access token, checked on the upgrade request.

A web page the operator happens to have open can open a WebSocket to ws://localhost:8765 as well as Foxglove
can: the browser lets it, and sends the page's `Origin` with the request. So an upgrade request whose Origin is
not allowed is answered 403 and closed before it reaches the server. Allowed by default: pages served from
this machine (http or https on localhost, 127.0.0.1 or [::1], any port: Foxglove or Lichtblick served locally,
the viewer test). More with `--allow-origin ORIGIN` (e.g. https://app.foxglove.dev; `*`: any). A request
without an Origin comes from a program, not a web page (a browser always sends one), and is let through;
`Origin: null` (sandboxed frames, file:// pages) is a web page whose origin is hidden and is refused unless
"null" is allowed.

With a token (`--token-file FILE`: the file's first line; never on the command line, where every user of
the machine can read it) a request must also carry it, as `?token=...` in the URL (what a browser's
WebSocket can send: ws://localhost:8765/?token=...) or as `Authorization: Bearer ...`.
"""

from __future__ import annotations

import hmac
import urllib.parse
from dataclasses import dataclass

LOCAL_HOSTS = ("localhost", "127.0.0.1", "[::1]")
DEFAULT_ORIGINS = tuple(f"{scheme}://{host}" for scheme in ("http", "https") for host in LOCAL_HOSTS)


def normalise_origin(text: str) -> str:
    """An --allow-origin value as the comparison uses it: `*`, `null`, or scheme://host[:port], lower case,
    no path. ValueError for anything else."""
    text = text.strip()
    if text in ("*", "null"):
        return text
    parts = urllib.parse.urlsplit(text)
    if parts.scheme not in ("http", "https") or not parts.hostname or parts.path not in ("", "/") \
            or parts.query or parts.fragment or parts.username:
        raise ValueError(f"an origin is scheme://host[:port] (http or https), '*' or 'null'; got {text!r}")
    return f"{parts.scheme}://{parts.netloc.lower()}"


def _headers(head: bytes) -> tuple[str, dict[str, list[str]]]:
    """The request target and the headers (lower-case names) of an HTTP request head."""
    lines = head.decode("latin-1").split("\r\n")
    request = lines[0].split(" ")
    target = request[1] if len(request) >= 3 else ""
    headers: dict[str, list[str]] = {}
    for line in lines[1:]:
        name, sep, value = line.partition(":")
        if sep:
            headers.setdefault(name.strip().lower(), []).append(value.strip())
    return target, headers


@dataclass(frozen=True)
class AccessPolicy:
    """`origins`: allowed Origin values (normalise_origin; an entry without a port matches every port of its
    host); `token`: None, or the secret a request must carry."""

    origins: tuple[str, ...] = DEFAULT_ORIGINS
    token: str | None = None

    def origin_allowed(self, origin: str) -> bool:
        origin = origin.strip().lower()
        if "*" in self.origins:
            return True
        if origin == "null":
            return "null" in self.origins
        try:
            parts = urllib.parse.urlsplit(origin)
            port = parts.port
        except ValueError:  # a port that is not a number
            return False
        if not parts.scheme or not parts.netloc:
            return False
        host_only = f"{parts.scheme}://{parts.netloc.rsplit(':', 1)[0] if port else parts.netloc}"
        return origin in self.origins or host_only in self.origins

    def refusal(self, head: bytes) -> str | None:
        """Why the upgrade request `head` is refused, or None when it may go on."""
        target, headers = _headers(head)
        origins = headers.get("origin", [])
        if len(origins) > 1:
            return "more than one Origin header"
        if origins and not self.origin_allowed(origins[0]):
            return f"origin {origins[0][:80]!r} is not allowed (--allow-origin)"
        if self.token is not None:
            given = urllib.parse.parse_qs(urllib.parse.urlsplit(target).query).get("token", [])
            given += [v[7:] for v in headers.get("authorization", []) if v[:7].lower() == "bearer "]
            if not any(hmac.compare_digest(g.encode(), self.token.encode()) for g in given):
                return "no valid access token (?token=... or Authorization: Bearer)"
        return None


def forbidden(reason: str) -> bytes:
    """The HTTP answer to a refused upgrade request."""
    body = f"live view: {reason}\n".encode()
    return (b"HTTP/1.1 403 Forbidden\r\nContent-Type: text/plain; charset=utf-8\r\n"
            b"Content-Length: %d\r\nConnection: close\r\n\r\n" % len(body)) + body


def read_token(path: str) -> str:
    """The first line of a token file, stripped; ValueError when it is empty."""
    with open(path, encoding="utf-8") as f:
        token = f.readline().strip()
    if not token:
        raise ValueError(f"{path}: the first line (the token) is empty")
    return token
