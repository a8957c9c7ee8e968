"""The Zenoh router: `python -m services.router --listen tcp/127.0.0.1:7447 [-c router.json5] [--connect PEER]`.

Every other service connects to it; `facefind secrets init` writes the router.json5 that turns on
authentication and access control (docs/security.md). `--connect` meshes it with routers on other machines
(docs/multihost.md).
"""

from __future__ import annotations

from pathlib import Path

import zenoh

from facefind_common.transport.bus import LEASE_MS, run_router
from facefind_common.transport.wire import WireError


def main(argv: list[str] | None = None) -> None:
    from facefind_common.utils import cliargs

    parser = cliargs.ArgumentParser(prog="python -m services.router")
    router = parser
    router.add_argument("--listen", action="append", type=cliargs.endpoint, default=None,
                        help="endpoint to listen on (repeatable), default tcp/127.0.0.1:7447")
    router.add_argument("--connect", action="append", type=cliargs.endpoint, default=[],
                        help="a peer router to mesh with (repeatable), e.g. tls/host-a:7447; retried while unreachable")
    router.add_argument("--lease-ms", type=cliargs.positive_int, default=LEASE_MS)
    router.add_argument("-c", "--config", default=None, metavar="FILE",
                        help="zenohd-style json5 config, e.g. the router.json5 of `facefind secrets init` (auth, "
                             "access control); --listen overrides its endpoints")
    args = parser.parse_args(argv)
    listen = args.listen or ["tcp/127.0.0.1:7447"]
    if args.config is not None and not Path(args.config).is_file():
        router.error(f"argument --config: {args.config}: no such file "
                     "(facefind secrets init DIR writes DIR/router.json5)")
    auth = " with auth and access control from " + args.config if args.config else " without authentication"
    peers = f", meshed with {args.connect}" if args.connect else ""
    run_router(listen, lease_ms=args.lease_ms, config_file=args.config, connect=args.connect,
               on_ready=lambda: print(f"router listening on {listen}{auth}{peers}", flush=True))


if __name__ == "__main__":
    try:
        main()
    except (WireError, ValueError, zenoh.ZError) as e:  # e.g. the port is taken: one line, not a traceback
        raise SystemExit(f"python -m services.router: error: {e}") from None
