"""An operator's view from one host: every Stats message and liveliness change of a rig, as JSON lines.

    python tests/multihost/observer.py --connect tls/10.213.1.1:7447 --out observed.jsonl

One line per event, flushed at once (the harness reads the file while it grows; a restarted observer
appends): {"t": unix time, "kind": "stats", "component": ..., "values": {...}} or {"t": ..., "kind":
"alive", "component": ..., "joined": true|false}. Logs in as the operator role ($FACEFIND_SECRETS). Runs
until SIGTERM; a router that goes away is reconnected to by the session itself.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from facefind_common.transport import bus, wire  # noqa: E402

KEEP = ("updates", "updates_per_s", "ingest_per_s", "inserted", "env_steps", "actors_live", "actors", "run",
        "replay_size", "weights_version", "weights_run", "buffered_segments", "dropped_segments",
        "published_segments", "learner_present", "episodes", "received", "membership_events")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tests/multihost/observer.py", description=__doc__.splitlines()[0])
    p.add_argument("--connect", required=True)
    p.add_argument("--rig", default="ptz")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    out = open(args.out, "a", buffering=1)  # line-buffered: each event is on disk when the harness looks
    lock = threading.Lock()
    counter = wire.DecodeCounter()

    def write(event: dict) -> None:
        with lock:
            out.write(json.dumps({"t": time.time(), **event}) + "\n")

    def on_stats(sample: zenoh.Sample) -> None:
        msg = counter.decode(sample.payload.to_bytes(), expect=wire.Stats)
        if msg is not None:
            values = {k: v for k, v in msg.values.items()
                      if k in KEEP or k.startswith(("wire/rejected", "refused/"))}
            write({"kind": "stats", "component": msg.component, "values": values})

    def on_alive(sample: zenoh.Sample) -> None:
        write({"kind": "alive", "component": str(sample.key_expr).rsplit("/", 1)[-1],
               "joined": sample.kind == zenoh.SampleKind.PUT})

    with bus.open_session("client", connect=[args.connect], role="operator") as session:
        subs = [session.declare_subscriber(bus.stats_key(args.rig), zenoh.handlers.Callback(on_stats, indirect=False)),
                session.liveliness().declare_subscriber(bus.alive_key(args.rig),
                                                        zenoh.handlers.Callback(on_alive, indirect=False),
                                                        history=True)]
        write({"kind": "observer", "connect": args.connect})
        while not stop.wait(0.2):
            pass
        for s in subs:
            s.undeclare()
    out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
