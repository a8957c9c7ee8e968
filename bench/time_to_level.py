"""Wall time to a success level on held-out starts: the distributed system against the single-process trainer.

For each env (live sim, replay of a capture), on this machine, one after the other in one invocation:
  up:    `facefind up --rig arm --actors 2 --env ENV --until-success L --no-record --dataset CAPTURE`
         (router, learner, 2 actors, evaluator); time = runs/.../summary.json wall_s when its reason is
         "eval success ..." (up polls evals once a second and its clock starts before the services do);
  train: `facefind train --rig arm --env ENV --until-success L --dataset CAPTURE`; time = wall_s of the first
         eval row in metrics.jsonl with success_rate >= L (its clock starts once the envs are built).
Both get the same --set DQNConfig overrides and evaluate every --eval-every updates on the capture's
held-out starts (100 greedy episodes, the paper's protocol). Printed: a table and, per env, the ratio
up / train (< 1: the distributed system gets there sooner).

Both systems explore alike: up's learner sends with its weights train's linear epsilon at the env steps it
has taken in, and its actors act with it (--epsilon apex gives them the Ape-X per-actor epsilons instead).
What still differs, by design of the two systems: the learner enforces the replay ratio (32 = batch 32 / one
update per env step, train's own) instead of alternating, and up's evaluator runs beside training (its first
round is on the initial weights) where train's pauses it.

--seeds 0,1,2 runs every env and system once per seed (DQNConfig.seed; up also seeds its actors) and prints,
per env, each seed's ratio, the medians and their ratio; a run that does not reach the level counts as slower
than any that did. The plot (time_to_level.png) shows every run.

--budget S caps each run: up gets --time-budget S, train is interrupted (SIGINT) after S seconds. A run that
does not reach the level reports its best eval and the ratio becomes a bound or n/a.

    .venv/bin/python bench/time_to_level.py                          # 4 runs, tens of minutes on 2 cores
    .venv/bin/python bench/time_to_level.py --seeds 0,1,2            # the distribution: hours on 2 cores
    .venv/bin/python bench/time_to_level.py --seeds 3,4 --out runs/ttl-more && \
        .venv/bin/python bench/time_to_level.py --summarize runs/ttl-seeds runs/ttl-more --out runs/ttl-all
    .venv/bin/python bench/time_to_level.py --budget 60              # a smoke run of the plumbing
    .venv/bin/python bench/time_to_level.py --envs replay --set lr=3e-4 --eval-every 2500
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from facefind_common.utils.net import free_port  # noqa: E402
from facefind_common.utils.procs import Child  # noqa: E402

RIG = "arm"
GRACE_S = 60.0  # up: start-up and the orderly stop (up gives its services 20 s) on top of the budget
PROGRESS_EVERY_S = 60.0


@dataclass
class Outcome:
    env: str
    system: str
    seed: int
    run_dir: str
    reached: bool
    time_s: float | None  # wall time to the level, by the system's own clock; None: not reached
    process_wall_s: float  # launch to exit, as this script saw it
    reason: str
    evals: list[dict] = field(default_factory=list)  # {"updates", "success_rate", "wall_s" (train only)}

    def best(self) -> dict | None:
        return max(self.evals, key=lambda e: e["success_rate"], default=None)



def facefind(*args: str) -> list[str]:
    return [sys.executable, "-m", "facefind_common.cli", *args]


def last_line_with(path: Path, needle: str) -> str:
    if not path.exists():
        return ""
    lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if needle in ln]
    return lines[-1] if lines else ""


def supervise(child: Child, deadline_s: float, on_deadline: int, progress) -> tuple[float, bool]:
    """Waits for `child` to exit by itself, sending `on_deadline` after deadline_s (then SIGKILL 60 s later).
    Returns (wall seconds, whether the deadline signal was sent)."""
    t0 = time.monotonic()
    signalled = False
    next_progress = t0 + PROGRESS_EVERY_S
    while True:
        try:
            child.proc.wait(timeout=1.0)
            break
        except subprocess.TimeoutExpired:
            pass
        now = time.monotonic()
        if now >= next_progress:
            print(f"    {now - t0:6.0f} s  {progress()}", flush=True)
            next_progress += PROGRESS_EVERY_S
        if not signalled and now - t0 >= deadline_s:
            child.signal(on_deadline)
            signalled = True
        if signalled and now - t0 >= deadline_s + 60:
            child.proc.kill()
            child.proc.wait(10)
            break
    child.stop(1)  # closes the log (the process is gone)
    return time.monotonic() - t0, signalled


def run_up(env: str, seed: int, args, run_dir: Path, sets: list[str]) -> Outcome:
    argv = facefind("up", "--rig", RIG, "--actors", str(args.actors), "--env", env, "--persons", args.persons,
                    "--seed", str(seed),
                    "--until-success", str(args.level), "--no-record", "--dataset", str(args.dataset),
                    "--time-budget", str(args.budget), "--run-dir", str(run_dir), "--port", str(free_port()),
                    "--eval-every", str(args.eval_every), "--epsilon", args.epsilon, *sets)
    log = run_dir.parent / f"{run_dir.name}.log"
    child = Child(f"up-{env}", argv, log)
    wall, killed = supervise(child, args.budget + GRACE_S, signal.SIGTERM, lambda: last_line_with(log, "eval"))
    summary_path = run_dir / "summary.json"
    if not summary_path.exists():
        return Outcome(env, "up", seed, str(run_dir), False, None, wall,
                       f"no summary.json (rc {child.proc.returncode}); log tail:\n{child.tail()}")
    summary = json.loads(summary_path.read_text())
    reached = summary["reason"].startswith("eval success")
    evals = [{"updates": e["iteration"], "success_rate": e["success_rate"], "wall_s": e.get("wall_s")}
             for e in summary["evals"]]
    reason = summary["reason"] + (" (killed by the bench after budget + grace)" if killed else "")
    time_s = summary["wall_s"] if reached else None
    return Outcome(env, "up", seed, str(run_dir), reached, time_s, wall, reason, evals)


def train_evals(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(ValueError):  # a line cut short by a kill
            rows.append(json.loads(line))
    # eval rows carry the update count as "iteration" (EvalResult's name for it)
    return [{"updates": r["iteration"], "success_rate": r["success_rate"], "wall_s": r["wall_s"]}
            for r in rows if r.get("kind") == "eval"]


def run_train(env: str, seed: int, args, run_dir: Path, sets: list[str]) -> Outcome:
    argv = facefind("train", "--rig", RIG, "--env", env, "--persons", args.persons, "--dataset", str(args.dataset),
                    "--until-success", str(args.level), "--run-dir", str(run_dir), "--set", f"seed={seed}",
                    "--set", f"eval_every_updates={args.eval_every}", *sets)
    log = run_dir.parent / f"{run_dir.name}.log"
    child = Child(f"train-{env}", argv, log)

    def progress() -> str:
        evals = train_evals(run_dir)
        return f"eval @ {evals[-1]['updates']}: success {evals[-1]['success_rate']:.2f}" if evals else "no eval yet"

    # SIGINT: train's KeyboardInterrupt path closes its metrics and recording cleanly.
    wall, interrupted = supervise(child, args.budget, signal.SIGINT, progress)
    evals = train_evals(run_dir)
    hit = next((e for e in evals if e["success_rate"] >= args.level), None)
    rc = child.proc.returncode
    if hit is not None:
        reason = f"eval success {hit['success_rate']:.2f} >= {args.level} at update {hit['updates']}"
    elif interrupted:
        reason = f"budget {args.budget:.0f} s reached (interrupted)"
    elif rc == 0:
        reason = "total_env_steps done without reaching the level"
    else:
        reason = f"exited rc {rc}; log tail:\n{child.tail()}"
    time_s = hit["wall_s"] if hit else None
    return Outcome(env, "train", seed, str(run_dir), hit is not None, time_s, wall, reason, evals)


def ratio(up: Outcome | None, train: Outcome | None) -> str:
    """up / train time to the level, or the bound the runs allow."""
    if up is None or train is None:
        return "n/a (not both run)"
    if up.reached and train.reached:
        r = up.time_s / train.time_s
        return f"{r:.2f}  ({'up' if r < 1 else 'train'} {max(r, 1 / r):.2f}x faster)"
    if up.reached:
        return f"< {up.time_s / train.process_wall_s:.2f}  (train did not reach it in {train.process_wall_s:.0f} s)"
    if train.reached:
        return f"> {up.process_wall_s / train.time_s:.2f}  (up did not reach it in {up.process_wall_s:.0f} s)"
    return "n/a (neither reached the level)"


def seconds_per_1000_updates(o: Outcome) -> float | None:
    """Wall seconds per 1000 updates between the first and the last evaluation: the system's speed, apart
    from how many updates the learning needed."""
    timed = [e for e in o.evals if e.get("wall_s") is not None and e["updates"] > 0]  # up also evaluates at 0
    if len(timed) < 2 or timed[-1]["updates"] <= timed[0]["updates"]:
        return None
    return 1000 * (timed[-1]["wall_s"] - timed[0]["wall_s"]) / (timed[-1]["updates"] - timed[0]["updates"])


def print_table(outcomes: list[Outcome], level: float) -> None:
    print(f"\n{'env':<7}{'system':<7}{'seed':>5}{'reached':>8}{f'time to {level:g} (s)':>18}{'process (s)':>12}"
          f"{'s/1k upd':>9}{'evals':>6}  {'best success @ update':<24}reason")
    for o in outcomes:
        best = o.best()
        best_s = f"{best['success_rate']:.2f} @ {best['updates']}" if best else "-"
        time_s = f"{o.time_s:.0f}" if o.time_s is not None else "-"
        rate = seconds_per_1000_updates(o)
        rate_s = f"{rate:.0f}" if rate is not None else "-"
        print(f"{o.env:<7}{o.system:<7}{o.seed:>5}{'yes' if o.reached else 'no':>8}{time_s:>18}"
              f"{o.process_wall_s:>12.0f}{rate_s:>9}{len(o.evals):>6}  {best_s:<24}{o.reason}")


def median_time(runs: list[Outcome]) -> tuple[float, bool] | None:
    """Median time to the level over seeds, a run that never got there counted as slower than any that did
    (at its process wall time). Returns (seconds, exact); exact is False when the median falls on such a
    run, so the true median is at least that."""
    if not runs:
        return None
    keyed = sorted((o.time_s if o.reached else math.inf, o.process_wall_s) for o in runs)
    mid = keyed[(len(keyed) - 1) // 2 : len(keyed) // 2 + 1]  # one run (odd count) or the middle two
    if any(t == math.inf for t, _ in mid):
        return max(wall for _, wall in mid), False
    return sum(t for t, _ in mid) / len(mid), True


def summarize(outcomes: list[Outcome], envs: list[str], seeds: list[int]) -> list[str]:
    """Per env: the per-seed ratios, how many seeds each system won, and the ratio of the medians."""
    lines = []
    for env in envs:
        by = {(o.system, o.seed): o for o in outcomes if o.env == env}
        for seed in seeds:
            lines.append(f"ratio up/train, {env}, seed {seed}: {ratio(by.get(('up', seed)), by.get(('train', seed)))}")
        pairs = [(by[("up", s)], by[("train", s)]) for s in seeds if ("up", s) in by and ("train", s) in by]
        up_wins = sum(1 for u, t in pairs if u.reached and (not t.reached or u.time_s < t.time_s))
        med = {"up": median_time([u for u, _ in pairs]), "train": median_time([t for _, t in pairs])}  # paired seeds
        if med["up"] and med["train"]:
            (mu, eu), (mt, et) = med["up"], med["train"]
            shown = {k: f"{v[0]:.0f} s" + ("" if v[1] else " (a bound: runs that did not reach it)")
                     for k, v in med.items()}
            r = f"{mu / mt:.2f}" + ("" if eu and et else " (bounded)")
            lines.append(f"median over {len(pairs)} seeds, {env}: up {shown['up']}, train {shown['train']}; "
                         f"ratio of medians up/train {r}; up faster in {up_wins} of {len(pairs)} seeds")
    return lines


def plot(outcomes: list[Outcome], envs: list[str], level: float, path: Path) -> None:
    """One panel per env: each seed's time to the level for up and train (hollow: not reached, drawn at the
    run's length), the median as a bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 4), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=True):
        for x, system in enumerate(("up", "train")):
            runs = [o for o in outcomes if o.env == env and o.system == system]
            color = "tab:blue" if system == "up" else "tab:orange"
            for i, o in enumerate(runs):
                t = o.time_s if o.reached else o.process_wall_s
                dx = 0.08 * (i - (len(runs) - 1) / 2)
                ax.scatter(x + dx, t, color=color if o.reached else "none",
                           edgecolors=color, s=40, zorder=3)
                ax.annotate(f"s{o.seed}", (x + dx + 0.03, t), fontsize=7)
            med = median_time(runs)
            if med:
                ax.hlines(med[0], x - 0.3, x + 0.3, color=color, lw=2, linestyles="-" if med[1] else ":")
        ax.set_xticks([0, 1], ["facefind up\n(2 actors)", "facefind train"])
        ax.set_xlim(-0.6, 1.6)
        ax.set_ylim(bottom=0)
        ax.set_ylabel(f"wall s to eval success >= {level:g}")
        ax.set_title(f"{'live sim' if env == 'sim' else 'replay'} (arm, bar: median)")
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summarize_existing(dirs: list[Path], out: Path, level: float) -> int:
    outcomes = []
    for d in dirs:
        path = d / "results.json"
        if not path.is_file():
            print(f"time_to_level: no results.json in {d}", file=sys.stderr)
            return 2
        try:  # results from before --seeds have no seed: they were seed 0
            outcomes += [Outcome(**{"seed": 0, **o}) for o in json.loads(path.read_text())]
        except (ValueError, TypeError) as e:
            print(f"time_to_level: {path} is not a results.json of this bench: {e}", file=sys.stderr)
            return 2
    keys = [(o.env, o.system, o.seed) for o in outcomes]
    if len(set(keys)) != len(keys):
        print("time_to_level: the same env, system and seed appear twice; pool invocations of different seeds",
              file=sys.stderr)
        return 2
    envs = [e for e in ("sim", "replay") if any(o.env == e for o in outcomes)]
    seeds = sorted({o.seed for o in outcomes})
    report(outcomes, envs, seeds, level, out)
    return 0


def report(outcomes: list[Outcome], envs: list[str], seeds: list[int], level: float, out: Path) -> None:
    print_table(outcomes, level)
    lines = summarize(outcomes, envs, seeds)
    print("\n".join(lines))
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.txt").write_text("\n".join(lines) + "\n")
    plot(outcomes, envs, level, out / "time_to_level.png")
    print(f"plot: {out / 'time_to_level.png'}")


def main() -> int:
    from facefind_common.envs.capture import CaptureSpec, parse_persons

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--budget", type=float, default=3600.0, metavar="S", help="cap on each run, seconds")
    p.add_argument("--level", type=float, default=0.9, help="eval success rate to reach")
    p.add_argument("--envs", default="sim,replay", help="comma list of sim, replay")
    p.add_argument("--systems", default="up,train", help="comma list of up, train, in run order")
    p.add_argument("--actors", type=int, default=2, help="up: actor processes")
    p.add_argument("--epsilon", default="linear", help="up: the actors' exploration (linear | apex | a number)")
    p.add_argument("--persons", default="0")
    p.add_argument("--dataset", type=Path, default=None,
                   help="capture (default: the `facefind capture --rig arm --persons P` one)")
    p.add_argument("--eval-every", type=int, default=5000, help="updates between evals (both systems)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="DQNConfig override (both)")
    p.add_argument("--seeds", default="0", help="comma list: each seed runs every env and system (DQNConfig.seed; "
                   "up also seeds its actors)")
    p.add_argument("--out", type=Path, default=None, help="runs land here (default runs/ttl-<time>)")
    p.add_argument("--summarize", type=Path, nargs="+", default=None, metavar="DIR",
                   help="run nothing: pool the results.json of earlier invocations (e.g. more seeds run later) "
                        "and print and plot them together, into --out (default: the first DIR)")
    args = p.parse_args()
    if args.summarize:
        return summarize_existing(args.summarize, args.out or args.summarize[0], args.level)
    try:
        seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    except ValueError:
        p.error(f"--seeds takes a comma list of integers, got {args.seeds!r}")
    if not seeds or len(set(seeds)) != len(seeds):
        p.error("--seeds needs at least one seed and no repeats")
    envs = [e for e in args.envs.split(",") if e]
    systems = [s for s in args.systems.split(",") if s]
    if not set(envs) <= {"sim", "replay"} or not set(systems) <= {"up", "train"}:
        p.error("--envs takes sim,replay and --systems up,train")
    if any(s.startswith("eval_every_updates=") for s in args.set):
        p.error("use --eval-every (it sets both systems' eval period)")
    if any(s.startswith("seed=") for s in args.set):
        p.error("use --seeds (it seeds both systems)")
    os.chdir(REPO)  # the services run as `python -m services.<name>` from the repository root
    args.dataset = (args.dataset or CaptureSpec(rig=RIG, persons=parse_persons(args.persons)).default_path()).resolve()
    if not args.dataset.exists():
        p.error(f"{args.dataset} is missing; make it with: facefind capture --rig {RIG} --persons {args.persons}")
    out = (args.out or Path("runs") / f"ttl-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    sets = [x for s in args.set for x in ("--set", s)]
    print(f"time to success {args.level} on held-out starts; capture {args.dataset}; budget {args.budget:.0f} s "
          f"per run; overrides {args.set or 'none'}; eval every {args.eval_every} updates; runs in {out}; "
          "load average {:.1f} {:.1f} {:.1f}".format(*os.getloadavg()), flush=True)

    outcomes: list[Outcome] = []
    # Seed-major, so that a drift of the machine over the hours touches both systems of a seed alike.
    for seed in seeds:
        for env in envs:
            for system in systems:
                run_dir = out / (f"{env}-{system}" if seeds == [0] else f"{env}-{system}-s{seed}")
                print(f"  seed {seed}: {system} --env {env} -> {run_dir}", flush=True)
                runner = run_up if system == "up" else run_train
                outcome = runner(env, seed, args, run_dir, sets)
                outcomes.append(outcome)
                print(f"    done in {outcome.process_wall_s:.0f} s: {outcome.reason}", flush=True)
                (out / "results.json").write_text(json.dumps([asdict(o) for o in outcomes], indent=2))

    report(outcomes, envs, seeds, args.level, out)
    print("load average at end: {:.1f} {:.1f} {:.1f}".format(*os.getloadavg()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
