"""The live status table of a running system: `facefind up` draws it, `facefind status` shows it for any.

    facefind status                                  # the system on this machine (up's or Compose's port)
    facefind status --connect tcp/HOST:7447 --once   # one table after the learner's first stats, then exit
    facefind status --json --once                    # the same figures as one JSON object
    docker compose exec learner facefind status --once --connect tcp/router:7447

A StatusBoard is a client on the bus like any service: it subscribes to every component's stats, the
evaluator's results and the liveliness tokens, so it needs nothing from `up` (it reconnects by itself when
the router restarts). The restart counts come from `up`'s supervisor; `facefind status` has none to show.
"""

from __future__ import annotations

import json
import math
import sys
import time

from facefind_common.transport import bus, wire
from facefind_common.utils import cliargs


def _fmt_num(value: object, spec: str) -> str:
    return format(value, spec) if isinstance(value, (int, float)) else str(value)


class StatusBoard:
    """Listens to stats, eval and liveliness and renders one table."""

    def __init__(self, session, rig: str):
        self.rig = rig
        self.counter = wire.DecodeCounter()
        self.stats = bus.Inbox(session, bus.stats_key(rig), capacity=1024, expect=wire.Stats, counter=self.counter)
        self.evals = bus.Inbox(session, bus.eval_key(rig), capacity=64, expect=wire.EvalResult, counter=self.counter)
        self.members = bus.Membership(session, rig)
        self.latest: dict[str, dict] = {}
        self.last_eval: wire.EvalResult | None = None
        self.eval_history: list[tuple[float, wire.EvalResult]] = []  # (monotonic time seen, result)

    def poll(self) -> None:
        for m in self.stats.drain():
            self.latest[m.component] = m.values
        for e in self.evals.drain():
            self.last_eval = e
            self.eval_history.append((time.monotonic(), e))

    def render(self, elapsed: float, restarts: dict[str, int] | None = None, title: str = "facefind up") -> str:
        """The table; `restarts` (component -> count, from up's supervisor) adds a restarts column and a line
        for the children that publish no stats (router, camera emulator)."""
        live = self.members.live
        rs = restarts or {}
        col = (lambda name: f"{rs.get(name, 0):>9}") if restarts is not None else (lambda name: "")
        lines = [f"{title}  {elapsed:6.0f} s   live: {', '.join(sorted(live)) or '-'}",
                 f"{'component':<16}{'rate':>12}{'epsilon':>9}{'weights':>9}{'staleness':>10}"
                 + (f"{'restarts':>9}" if restarts is not None else "") + "  note"]
        learner = self.latest.get("learner", {})
        lines.append(f"{'learner':<16}{learner.get('updates_per_s', 0):>8.0f} u/s{'':>9}"
                     f"{learner.get('updates', 0):>9}{learner.get('staleness', 0):>10.0f}{col('learner')}  "
                     f"replay {learner.get('replay_size', 0)}  ratio {learner.get('replay_ratio', 0):.1f}  "
                     f"loss {learner.get('loss', float('nan')):.4f}"
                     + ("" if "learner" in live or not learner else "  (gone)"))
        for name in sorted(k for k in self.latest if k.startswith(("actor", "bridge"))):
            v = self.latest[name]
            stale = learner.get("updates", 0) - v.get("weights_version", 0)
            lines.append(f"{name:<16}{_fmt_num(v.get('env_steps_per_s', 0), '>8.0f')} st/s"
                         f"{_fmt_num(v.get('epsilon', 0), '>9.3f')}{v.get('weights_version', -1):>9}{stale:>10}"
                         f"{col(name)}  episodes {v.get('episodes', 0)}" + ("" if name in live else "  (gone)"))
        for name in sorted(k for k in live if k.startswith(("actor", "bridge")) and k not in self.latest):
            lines.append(f"{name:<16}{'-':>12}{'-':>9}{'-':>9}{'-':>10}{col(name)}  (live, no stats yet)")
        rec = self.latest.get("recorder")
        if rec:
            lines.append(f"{'recorder':<16}{rec.get('written_per_s', 0):>8.0f} m/s{'':>28}{col('recorder')}  "
                         f"dropped {rec.get('dropped', 0)}")
        shown = {"learner", "recorder", *self.latest, *(k for k in live if k.startswith(("actor", "bridge")))}
        others = [f"{n} {c}" for n, c in sorted(rs.items()) if n not in shown and (c or n == "router")]
        if others:
            lines.append("restarts: " + ", ".join(others))
        e = self.last_eval
        lines.append("eval: none yet" if e is None else
                     f"eval @ {e.iteration}: success {e.success_rate:.2f}  steps {e.avg_steps:.2f}  "
                     f"reward {e.avg_reward:.2f}  gap {e.optimality_gap:.2f}")
        return "\n".join(lines)

    def snapshot(self, restarts: dict[str, int] | None = None) -> dict:
        """The figures behind the table, JSON-ready (NaN -> null)."""
        e = self.last_eval
        out = {"rig": self.rig, "live": sorted(self.members.live), "components": self.latest,
               "eval": None if e is None else {"iteration": e.iteration, "success_rate": e.success_rate,
                                               "avg_steps": e.avg_steps, "avg_reward": e.avg_reward,
                                               "gap": e.optimality_gap}}
        if restarts is not None:
            out["restarts"] = restarts
        return _no_nan(out)

    def close(self) -> None:
        for x in (self.stats, self.evals, self.members):
            x.close()


def _no_nan(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_no_nan(v) for v in value]
    return value


def add_status_parser(sub) -> None:
    s = sub.add_parser("status", help="the live status table of a running system (up or Compose)")
    s.add_argument("--connect", type=cliargs.endpoint, default="tcp/127.0.0.1:7447",
                   help="the router (default tcp/127.0.0.1:7447)")
    s.add_argument("--rig", choices=["arm", "ptz"], default="ptz")
    s.add_argument("--once", action="store_true",
                   help="print one table once the learner's stats arrived (or after --wait), then exit")
    s.add_argument("--json", action="store_true", help="JSON instead of the table")
    s.add_argument("--wait", type=cliargs.positive_seconds, default=5.0, metavar="SECONDS",
                   help="--once: how long to wait for the learner's stats (default 5)")
    s.add_argument("--every", type=cliargs.positive_seconds, default=2.0, metavar="SECONDS",
                   help="refresh interval (default 2)")
    s.set_defaults(func=run_status)


def run_status(args) -> int:
    """Exit status: 0 when some component is live, 1 when nothing is (an empty or unreachable system)."""
    import zenoh

    try:
        session = bus.open_session("client", connect=[args.connect], role="operator")
    except zenoh.ZError as e:
        print(f"facefind status: cannot reach the router at {args.connect}: {e}", file=sys.stderr)
        return 1
    t0 = time.monotonic()
    interactive = sys.stdout.isatty() and not args.json and not args.once
    shown = 0
    with session:
        board = StatusBoard(session, args.rig)
        try:
            while True:
                time.sleep(0.1 if args.once else args.every)
                board.poll()
                if args.once and "learner" not in board.latest and time.monotonic() - t0 < args.wait:
                    continue
                text = (json.dumps(board.snapshot()) if args.json
                        else board.render(time.monotonic() - t0, title=f"facefind status {args.connect}"))
                if interactive:
                    sys.stdout.write(("\x1b[F\x1b[2K" * shown) + text + "\n")
                    shown = text.count("\n") + 1
                else:
                    print(text, flush=True)
                if args.once:
                    return 0 if board.members.live else 1
        except KeyboardInterrupt:
            return 0
        finally:
            board.close()
