"""The live status table of a running system: `facefind up` draws it, `facefind status` shows it for any.

    facefind status                                  # the system on this machine (up's or Compose's port)
    facefind status --connect tcp/HOST:7447 --once   # one table after the learner's first stats, then exit
    facefind status --json --once                    # the same figures as one JSON object
    docker compose exec learner facefind status --once --connect tcp/router:7447

Credentials: $FACEFIND_SECRETS, else those of the `facefind up` running on the port (runs/<time>/secrets), the
Compose secrets volume or the newest run (ops/operator.py); none that fit: one line says which variable to set.

A StatusBoard is a client on the bus like any service: it subscribes to every component's stats, the
evaluator's results and the liveliness tokens, so it needs nothing from `up` (it reconnects by itself when
the router restarts). The restart counts come from `up`'s supervisor; `facefind status` has none to show.

What a sender says is not trusted (docs/security.md): a row is named by the key the router checked
(`facefind/<rig>/stats/<component>`, which the access control ties to the sender's identity), never by the
payload's `component`; every figure shown is type-checked (a string where a number belongs is shown as
"?" and counted); control characters (ANSI escapes included) are stripped from every text; and a render
that fails anyway is logged, counted and replaced by one line: the board never ends `facefind up`.
"""

from __future__ import annotations

import json
import logging
import math
import re
import sys
import time
import unicodedata

from facefind_common.transport import bus, wire
from facefind_common.utils import cliargs

log = logging.getLogger(__name__)


def printable(text: object, limit: int = 64) -> str:
    """`text` without control, format or unassigned characters (no ANSI escapes, no bidi overrides), cut to
    `limit` characters: safe to write to a terminal."""
    return "".join(c for c in str(text) if not unicodedata.category(c).startswith("C"))[:limit]


def _number(value: object) -> float | int | None:
    """A real number (not a bool, not a string), or None."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return value


def _clean(value):
    """A JSON-ready copy: strings made printable, non-finite floats null."""
    if isinstance(value, str):
        return printable(value, wire.MAX_STR_LEN)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {printable(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    return value


class StatusBoard:
    """Listens to stats, eval and liveliness and renders one table (see the module doc: names from keys,
    figures type-checked, text printable, never fatal). `counts`: stats taken, `spoofed` (payload component
    not the key's), `bad_values` (a figure of the wrong type), `render_errors`."""

    def __init__(self, session, rig: str):
        self.rig = rig
        self.counter = wire.DecodeCounter()
        self.stats = bus.Inbox(session, bus.stats_key(rig), capacity=1024, expect=wire.Stats, counter=self.counter)
        self.evals = bus.Inbox(session, bus.eval_key(rig), capacity=64, expect=wire.EvalResult, counter=self.counter)
        self.members = bus.Membership(session, rig)
        self.latest: dict[str, dict] = {}  # component (from its key) -> its newest values
        self.last_eval: wire.EvalResult | None = None
        self.eval_history: list[tuple[float, wire.EvalResult]] = []  # (monotonic time seen, result)
        self.counts = {"stats": 0, "spoofed": 0, "bad_values": 0, "render_errors": 0}

    def poll(self) -> None:
        while (item := self.stats.get_raw(0)) is not None:
            key, payload = item
            msg = self.counter.decode(payload, expect=wire.Stats)
            if msg is None:
                continue
            name = printable(key.rsplit("/", 1)[-1])  # the key the router checked, not msg.component
            self.counts["stats"] += 1
            self.counts["spoofed"] += msg.component != name
            self.latest[name] = msg.values
        for e in self.evals.drain():
            self.last_eval = e
            self.eval_history.append((time.monotonic(), e))

    def _num(self, values: dict, key: str, default: float | int) -> float | int | None:
        """values[key] when it is a number, `default` when absent; None (shown "?", counted) otherwise."""
        if key not in values:
            return default
        x = _number(values[key])
        if x is None:
            self.counts["bad_values"] += 1
        return x

    def render(self, elapsed: float, restarts: dict[str, int] | None = None, title: str = "facefind up") -> str:
        """The table; `restarts` (component -> count, from up's supervisor) adds a restarts column and a line
        for the children that publish no stats (router, camera emulator). Never raises: an error is logged,
        counted (`render_errors`) and shown as one line."""
        try:
            return self._render(elapsed, restarts, title)
        except Exception as e:  # what a sender sent must never end `facefind up`
            self.counts["render_errors"] += 1
            if self.counts["render_errors"] & (self.counts["render_errors"] - 1) == 0:  # 1st, 2nd, 4th, ...
                log.exception("status board: render error %d", self.counts["render_errors"])
            return f"{title}  {elapsed:6.0f} s   (status table unavailable: {printable(type(e).__name__)}; " \
                   f"{self.counts['render_errors']} render errors)"

    def _render(self, elapsed: float, restarts: dict[str, int] | None, title: str) -> str:
        def fmt(x: float | int | None, spec: str) -> str:  # "?" in the column's width for a refused figure
            return format(x, spec) if x is not None else format("?", re.match(r"[<>^]?\d*", spec).group(0))

        live = {printable(n) for n in self.members.live}
        rs = restarts or {}
        col = (lambda name: f"{rs.get(name, 0):>9}") if restarts is not None else (lambda name: "")
        lines = [f"{title}  {elapsed:6.0f} s   live: {', '.join(sorted(live)) or '-'}",
                 f"{'component':<16}{'rate':>12}{'epsilon':>9}{'weights':>9}{'staleness':>10}"
                 + (f"{'restarts':>9}" if restarts is not None else "") + "  note"]
        learner = self.latest.get("learner", {})
        updates = self._num(learner, "updates", 0)
        lines.append(f"{'learner':<16}{fmt(self._num(learner, 'updates_per_s', 0), '>8.0f')} u/s{'':>9}"
                     f"{fmt(updates, '>9')}{fmt(self._num(learner, 'staleness', 0), '>10.0f')}{col('learner')}  "
                     f"replay {fmt(self._num(learner, 'replay_size', 0), '')}  "
                     f"ratio {fmt(self._num(learner, 'replay_ratio', 0), '.1f')}  "
                     f"loss {fmt(self._num(learner, 'loss', float('nan')), '.4f')}"
                     + ("" if "learner" in live or not learner else "  (gone)"))
        for name in sorted(k for k in self.latest if k.startswith(("actor", "bridge"))):
            v = self.latest[name]
            version = self._num(v, "weights_version", -1)
            stale = None if updates is None or version is None else updates - version
            lines.append(f"{name:<16}{fmt(self._num(v, 'env_steps_per_s', 0), '>8.0f')} st/s"
                         f"{fmt(self._num(v, 'epsilon', 0), '>9.3f')}{fmt(version, '>9')}{fmt(stale, '>10')}"
                         f"{col(name)}  episodes {fmt(self._num(v, 'episodes', 0), '')}"
                         + ("" if name in live else "  (gone)"))
        for name in sorted(k for k in live if k.startswith(("actor", "bridge")) and k not in self.latest):
            lines.append(f"{name:<16}{'-':>12}{'-':>9}{'-':>9}{'-':>10}{col(name)}  (live, no stats yet)")
        rec = self.latest.get("recorder")
        if rec:
            lines.append(f"{'recorder':<16}{fmt(self._num(rec, 'written_per_s', 0), '>8.0f')} m/s{'':>28}"
                         f"{col('recorder')}  dropped {fmt(self._num(rec, 'dropped', 0), '')}")
        shown = {"learner", "recorder", *self.latest, *(k for k in live if k.startswith(("actor", "bridge")))}
        others = [f"{printable(n)} {c}" for n, c in sorted(rs.items()) if n not in shown and (c or n == "router")]
        if others:
            lines.append("restarts: " + ", ".join(others))
        e = self.last_eval
        lines.append("eval: none yet" if e is None else
                     f"eval @ {e.iteration}: success {e.success_rate:.2f}  steps {e.avg_steps:.2f}  "
                     f"reward {e.avg_reward:.2f}  gap {e.optimality_gap:.2f}")
        if self.counts["spoofed"] or self.counts["bad_values"]:
            lines.append(f"refused: {self.counts['spoofed']} stats named another component, "
                         f"{self.counts['bad_values']} figures of the wrong type")
        return "\n".join(lines)

    def snapshot(self, restarts: dict[str, int] | None = None) -> dict:
        """The figures behind the table, JSON-ready (NaN -> null, strings printable)."""
        e = self.last_eval
        out = {"rig": self.rig, "live": sorted(printable(n) for n in self.members.live),
               "components": _clean(self.latest), "board": dict(self.counts),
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
    from facefind_common.ops.operator import ConnectProblem, open_operator_session

    try:  # credentials: $FACEFIND_SECRETS, else the running `facefind up`'s or Compose's (ops/operator.py)
        session = open_operator_session(args.connect)
    except ConnectProblem as e:
        print(f"facefind status: {e}", file=sys.stderr)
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
