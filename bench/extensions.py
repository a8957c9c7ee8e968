"""The DQN extensions against the paper's baseline: same capture, same seeds, same update budget.

Each row is one `facefind train --rig arm` run on the capture, with the default DQNConfig plus the row's
overrides, run for --updates gradient updates (one update per env step after learning_starts, plus a little
slack so the last eval lands on --updates). Every --eval-every updates it runs the paper's protocol (100
greedy episodes from held-out starts). Printed and written to OUT/table.md: per row and seed, success,
average steps, reward and oracle gap at every eval, plus wall time; OUT/extensions.png plots success and gap
against updates.

    .venv/bin/python bench/extensions.py                                  # 5 rows x 1 seed, ~30 CPU-minutes
    .venv/bin/python bench/extensions.py --rows baseline,double --seeds 0,1 --jobs 2
    .venv/bin/python bench/extensions.py --updates 500 --eval-every 250   # a smoke run of the plumbing

--jobs 2 runs two trainings at once (each has one torch thread); on a 2-core machine that is the fastest
way through the table, and every row still gets one core.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# The extension flags of issue 3, each alone on top of the default (paper) configuration.
ROWS: dict[str, list[str]] = {
    "baseline": [],
    "double": ["double_dqn=true"],
    "dueling": ["dueling=true"],
    "n-step 3": ["n_step=3"],
    "PER": ["prioritized=true"],
    "huber": ["loss=huber"],
    "double+dueling+3-step+huber": ["double_dqn=true", "dueling=true", "n_step=3", "loss=huber"],
}
DEFAULT_ROWS = "baseline,double,dueling,n-step 3,PER"


def slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name).strip("-")


def eval_rows(run_dir: Path, every: int) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except ValueError:
                continue
            if r.get("kind") == "eval" and r["iteration"] % every == 0:  # not the final eval at the stop
                rows.append({k: r.get(k) for k in ("iteration", "success_rate", "avg_steps", "avg_reward",
                                                   "oracle_steps", "gap", "wall_s")})
    return rows


def launch(name: str, seed: int, args, out: Path) -> tuple[subprocess.Popen, Path, float]:
    run_dir = out / f"{slug(name)}-s{seed}"
    sets = [*ROWS[name], f"seed={seed}", f"eval_every_updates={args.eval_every}", "learning_starts=2000",
            f"total_env_steps={2000 + args.updates + 200}", "update_every=1", *args.set]
    argv = [sys.executable, "-m", "facefind_common.cli", "train", "--rig", "arm", "--dataset", str(args.dataset),
            "--run-dir", str(run_dir)] + [x for s in sets for x in ("--set", s)]
    log = open(out / f"{slug(name)}-s{seed}.log", "w")
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
    log.close()  # the child holds its own descriptor
    return proc, run_dir, time.monotonic()


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_s, ax_g) = plt.subplots(1, 2, figsize=(11, 4))
    for r in results:
        it = [e["iteration"] for e in r["evals"]]
        label = f"{r['row']} (seed {r['seed']})"
        ax_s.plot(it, [e["success_rate"] for e in r["evals"]], marker="o", label=label)
        ax_g.plot(it, [e["gap"] for e in r["evals"]], marker="o", label=label)
    ax_s.axhline(0.9, ls="--", c="grey", lw=1, label="paper: ~0.9")
    ax_s.axhline(0.98, ls=":", c="k", lw=1, label="goal: 0.98")
    ax_g.axhline(1.1, ls=":", c="k", lw=1, label="goal: 1.1 x oracle")
    ax_s.set(xlabel="updates", ylabel="success rate (100 held-out starts)", ylim=(0, 1.02))
    ax_g.set(xlabel="updates", ylabel="avg steps / oracle steps (same starts)")
    ax_s.legend(fontsize=7)
    ax_g.legend(fontsize=7)
    fig.suptitle("DQN extensions vs the paper's baseline (arm rig, one person's 6825-pose capture)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(results: list[dict], evals_at: list[int]) -> str:
    head = "| row | seed | " + " | ".join(f"@{u}: success / steps / reward / gap" for u in evals_at) + \
        " | wall (s) |"
    lines = [head, "|" + "---|" * (3 + len(evals_at))]
    for r in results:
        by_it = {e["iteration"]: e for e in r["evals"]}
        cells = []
        for u in evals_at:
            e = by_it.get(u)
            cells.append("-" if e is None else
                         f"{e['success_rate']:.2f} / {e['avg_steps']:.2f} / {e['avg_reward']:.3f} / {e['gap']:.2f}")
        lines.append(f"| {r['row']} | {r['seed']} | " + " | ".join(cells) + f" | {r['wall_s']:.0f} |")
    return "\n".join(lines)


def main() -> int:
    from facefind_common.envs.capture import CaptureSpec

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", default=DEFAULT_ROWS, help=f"comma list of: {', '.join(ROWS)}")
    p.add_argument("--seeds", default="0", help="comma list of seeds, the same for every row")
    p.add_argument("--updates", type=int, default=5000, help="gradient updates per run")
    p.add_argument("--eval-every", type=int, default=2500, help="updates between evals")
    p.add_argument("--jobs", type=int, default=1, help="trainings at once")
    p.add_argument("--dataset", type=Path, default=None, help="arm capture (default: person 0's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="DQNConfig override (every row)")
    p.add_argument("--out", type=Path, default=None, help="default runs/ext-<time>")
    args = p.parse_args()
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        p.error(f"unknown rows {unknown}; choose from {list(ROWS)}")
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    if args.updates < 1 or args.eval_every < 1 or args.jobs < 1:
        p.error("--updates, --eval-every and --jobs must be >= 1")
    args.dataset = (args.dataset or CaptureSpec(rig="arm", persons=(0,)).default_path()).resolve()
    if not args.dataset.exists():
        p.error(f"{args.dataset} is missing; make it with: facefind capture --rig arm --persons 0")
    out = (args.out or REPO / "runs" / f"ext-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    print(f"{len(rows)} rows x {len(seeds)} seeds, {args.updates} updates each, eval every {args.eval_every}; "
          f"capture {args.dataset}; runs in {out}; load average {os.getloadavg()[0]:.1f}", flush=True)

    todo = [(r, s) for s in seeds for r in rows]
    running: list[tuple[str, int, subprocess.Popen, Path, float]] = []
    results: list[dict] = []
    t0 = last_line = time.monotonic()
    while todo or running:
        while todo and len(running) < args.jobs:
            name, seed = todo.pop(0)
            running.append((name, seed, *launch(name, seed, args, out)))
        time.sleep(2.0)
        status = []
        for item in list(running):
            name, seed, proc, run_dir, started = item
            evals = eval_rows(run_dir, args.eval_every)
            if proc.poll() is None:
                last = f"{evals[-1]['success_rate']:.2f}@{evals[-1]['iteration']}" if evals else "-"
                status.append(f"{name}/s{seed}: {time.monotonic() - started:.0f}s eval {last}")
                continue
            running.remove(item)
            results.append({"row": name, "seed": seed, "sets": ROWS[name], "rc": proc.returncode,
                            "wall_s": time.monotonic() - started, "run_dir": str(run_dir), "evals": evals})
            print(f"  done {name} seed {seed}: rc {proc.returncode}, {results[-1]['wall_s']:.0f} s, "
                  + ", ".join(f"{e['success_rate']:.2f}@{e['iteration']}" for e in evals), flush=True)
            (out / "results.json").write_text(json.dumps(results, indent=2))
        # a live status line (a line a minute when the output is a file): which runs are going, last evals
        line = f"  [{time.monotonic() - t0:5.0f} s, {len(results)}/{len(rows) * len(seeds)} done] " + "; ".join(status)
        if sys.stdout.isatty():
            print("\r" + line + " " * 10, end="", flush=True)
        elif time.monotonic() - last_line >= 60:
            print(line, flush=True)
            last_line = time.monotonic()
    print()
    order = {(r, s): i for i, (r, s) in enumerate((r, s) for s in seeds for r in rows)}
    results.sort(key=lambda r: order[(r["row"], r["seed"])])
    evals_at = sorted({e["iteration"] for r in results for e in r["evals"]})
    md = table(results, evals_at)
    (out / "table.md").write_text(md + "\n")
    plot(results, out / "extensions.png")
    print(md)
    print(f"wrote {out / 'table.md'} and {out / 'extensions.png'}; load average {os.getloadavg()[0]:.1f}")
    return 0 if all(r["rc"] == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
