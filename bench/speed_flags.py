"""Learning quality of each speed flag: updates to success >= 0.9 and the time to it, per rig and seed.

Each cell is one `facefind train` run (a subprocess, one torch thread) on a replay capture (person 0), with
--until-success 0.9, an evaluation (the paper's protocol, 100 held-out starts) every 1000 batch-32-equivalent
updates (32,000 samples; a batch-128 flag evaluates every 250 updates, the same env steps), and a bounded
run length. From each run's metrics.jsonl: the first evaluation at success >= 0.9, its updates, its samples
(updates x batch) and the process's wall and CPU seconds to it. CPU seconds are the figure to compare on
a shared machine (wall time grows with the other users' load); the load average is printed beside them.

    .venv/bin/python bench/speed_flags.py --rigs ptz --seeds 0 1 2             # run the matrix, print the table
    .venv/bin/python bench/speed_flags.py --flags fp32 bf16 --rigs ptz arm
    .venv/bin/python bench/speed_flags.py --summarize runs/speed-flags         # re-print from finished runs
    .venv/bin/python bench/speed_flags.py --curves runs/a runs/b --out DIR      # whole runs' success curves

Results land in runs/speed-flags/<rig>-<flag>-s<seed>/ (the run folders) and runs/speed-flags/results.json;
the table also goes to speed_flags.png there.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# name -> --set overrides. Every preset but "default" and "fp32"/"bf16" names the settings it ran with
# (plain DQN: double_dqn=false), so it means the same whatever today's defaults are. Batch 128 every 4 env
# steps keeps 32 samples per env step (replay ratio 32) with a quarter of the updates.
PLAIN = "double_dqn=false"  # the paper's DQN target
FLAGS: dict[str, list[str]] = {
    "default": [],  # today's DQNConfig: double DQN, target period 250, bf16=auto
    "paper-dqn": ["bf16=false", PLAIN, "target_update_period=500"],  # the defaults before issue 15
    "fp32": ["bf16=false"],
    "bf16": ["bf16=true"],
    "bf16-b128": ["bf16=true", PLAIN, "batch_size=128", "update_every=4", "target_update_period=125", "lr=1e-3"],
    "bf16-b128-lr5e-4": ["bf16=true", PLAIN, "batch_size=128", "update_every=4", "target_update_period=125",
                         "lr=5e-4"],
    # batch 256 every 8 env steps: lr by the square-root rule (Adam; the linear 4x at batch 128 was unsteady)
    "bf16-b256": ["bf16=true", PLAIN, "batch_size=256", "update_every=8", "target_update_period=62", "lr=7e-4"],
    "fp32-b128": ["bf16=false", PLAIN, "batch_size=128", "update_every=4", "target_update_period=125", "lr=1e-3"],
    # -tN: plain DQN with the target copied every N updates
    "fp32-t100": ["bf16=false", PLAIN, "target_update_period=100"],
    "fp32-t250": ["bf16=false", PLAIN, "target_update_period=250"],
    "fp32-t500": ["bf16=false", PLAIN, "target_update_period=500"],
    "bf16-t250": ["bf16=true", PLAIN, "target_update_period=250"],
    "bf16-b128-t62": ["bf16=true", PLAIN, "batch_size=128", "update_every=4", "target_update_period=62",
                      "lr=5e-4"],
    "bf16-b256-t31": ["bf16=true", PLAIN, "batch_size=256", "update_every=8", "target_update_period=31",
                      "lr=7e-4"],
    # today's double-DQN target at larger batches, the same samples per env step and target period in env steps
    "ddqn-b128-t62": ["bf16=true", "double_dqn=true", "batch_size=128", "update_every=4", "target_update_period=62",
                      "lr=5e-4"],
    "ddqn-b256-t31": ["bf16=true", "double_dqn=true", "batch_size=256", "update_every=8", "target_update_period=31",
                      "lr=7e-4"],
    "ddqn-b128-t62-lr1e-3": ["bf16=true", "double_dqn=true", "batch_size=128", "update_every=4",
                             "target_update_period=62", "lr=1e-3"],
    "ddqn-b256-t31-lr1.4e-3": ["bf16=true", "double_dqn=true", "batch_size=256", "update_every=8",
                               "target_update_period=31", "lr=1.4e-3"],
    # the default with 2- or 3-step returns (Rainbow's n is 3), or a shorter target period
    "default-n3": ["bf16=auto", "double_dqn=true", "target_update_period=250", "n_step=3"],
    "default-n2": ["bf16=auto", "double_dqn=true", "target_update_period=250", "n_step=2"],
    "default-t125": ["bf16=auto", "double_dqn=true", "target_update_period=125"],
    "default-t175": ["bf16=auto", "double_dqn=true", "target_update_period=175"],
    "compile-bf16-b128": ["compile=true", "bf16=true", PLAIN, "batch_size=128", "update_every=4",
                          "target_update_period=125", "lr=1e-3"],
}
EVAL_SAMPLES = 32_000  # an evaluation every 1000 updates at batch 32
TOTAL_ENV_STEPS = {"ptz": 14_000, "arm": 14_000}  # 12k batch-32 updates after the 2k warm-up


def batch_of(flag: str) -> int:
    return next((int(s.split("=")[1]) for s in FLAGS[flag] if s.startswith("batch_size=")), 32)


def run_one(rig: str, flag: str, seed: int, out: Path, total_env_steps: int, threshold: float) -> dict:
    run_dir = out / f"{rig}-{flag}-s{seed}"
    if not (run_dir / "speed_flags.json").exists():  # written when a run has finished
        if run_dir.exists():  # an unfinished run: start again, not resume (its timing would be split)
            import shutil

            shutil.rmtree(run_dir)
        batch = batch_of(flag)
        cmd = [sys.executable, "-c", "from facefind_common.cli import main; raise SystemExit(main())", "train",
               "--rig", rig, "--persons", "0", "--until-success", str(threshold),
               "--total-env-steps", str(total_env_steps), "--run-dir", str(run_dir),
               "--set", f"seed={seed}", "--set", f"eval_every_updates={EVAL_SAMPLES // batch}",
               "--set", "torch_threads=1", *[x for s in FLAGS[flag] for x in ("--set", s)]]
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if proc.returncode != 0:
            print(proc.stdout[-2000:], file=sys.stderr)
            raise SystemExit(f"{rig} {flag} seed {seed}: facefind train exited {proc.returncode}")
        (run_dir / "speed_flags.json").write_text(json.dumps(
            {"load_start": load0, "load_end": os.getloadavg()[0], "process_wall_s": time.perf_counter() - t0}))
    return summarize_run(run_dir, rig, flag, seed, threshold)


def summarize_run(run_dir: Path, rig: str, flag: str, seed: int, threshold: float) -> dict:
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x.strip()]
    evals = [r for r in rows if r.get("kind") == "eval"]
    cfg = json.loads((run_dir / "config.json").read_text())["dqn"]
    batch = cfg["batch_size"]
    hit = next((e for e in evals if e["success_rate"] >= threshold), None)
    extra = json.loads((run_dir / "speed_flags.json").read_text()) if (run_dir / "speed_flags.json").exists() else {}
    # success at equal samples: each evaluation point keyed by batch-32-equivalent updates
    curve = {int(round(e.get("updates", e.get("iteration")) * batch / 32)): e["success_rate"] for e in evals}
    return {"rig": rig, "flag": flag, "seed": seed, "batch": batch,
            "updates": hit.get("updates", hit.get("iteration")) if hit else None,
            "updates_b32": hit.get("updates", hit.get("iteration")) * batch / 32 if hit else None,
            "wall_s": hit.get("wall_s") if hit else None, "cpu_s": hit.get("cpu_s") if hit else None,
            "success": hit["success_rate"] if hit else max((e["success_rate"] for e in evals), default=math.nan),
            "curve": curve, "load": extra.get("load_start"), "load_end": extra.get("load_end")}


def fmt(xs: list, spec: str) -> str:
    got = [x for x in xs if x is not None]
    if not got:
        return "not reached"
    med = statistics.median(got)
    missing = f" ({len(xs) - len(got)} not)" if len(got) < len(xs) else ""
    return f"{med:{spec}} [{min(got):{spec}}-{max(got):{spec}}]{missing}"


def table(results: list[dict]) -> str:
    lines = ["| rig | flag | seeds | batch-32 updates to >= 0.9, median [range] | CPU s to it | wall s to it | "
             "success @1000 / @2000 b32 updates (per seed) | load avg |",
             "|---|---|---|---|---|---|---|---|"]
    keys = list(dict.fromkeys((r["rig"], r["flag"]) for r in results))
    for rig, flag in keys:
        rs = [r for r in results if (r["rig"], r["flag"]) == (rig, flag)]

        def at(r, u):  # a run stopped at success keeps its last value (it stopped because it was >= 0.9)
            pts = [s for k, s in sorted(r["curve"].items()) if k <= u]
            return pts[-1] if pts else math.nan

        succ = " ; ".join(f"{at(r, 1000):.2f}/{at(r, 2000):.2f}" for r in rs)
        loads = [r["load"] for r in rs if r["load"] is not None]
        lines.append(f"| {rig} | {flag} | {len(rs)} | {fmt([r['updates_b32'] for r in rs], '.0f')} | "
                     f"{fmt([r['cpu_s'] for r in rs], '.0f')} | {fmt([r['wall_s'] for r in rs], '.0f')} | {succ} | "
                     f"{min(loads, default=math.nan):.1f}-{max(loads, default=math.nan):.1f} |")
    return "\n".join(lines)


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rigs = list(dict.fromkeys(r["rig"] for r in results))
    fig, axes = plt.subplots(1, len(rigs) * 2, figsize=(5 * len(rigs) * 2, 3.6), squeeze=False)
    for i, rig in enumerate(rigs):
        flags = list(dict.fromkeys(r["flag"] for r in results if r["rig"] == rig))
        for j, (key, label) in enumerate((("updates_b32", "batch-32 updates to >= 0.9"),
                                          ("cpu_s", "CPU s to >= 0.9"))):
            ax = axes[0][2 * i + j]
            for k, flag in enumerate(flags):
                ys = sorted(r[key] for r in results if r["rig"] == rig and r["flag"] == flag and r[key] is not None)
                spread = [k + 0.5 * (i / (len(ys) - 1) - 0.5) if len(ys) > 1 else k for i in range(len(ys))]
                ax.scatter(spread, ys, color=f"C{k}", s=12)  # spread sideways: equal values stay countable
                if ys:
                    ax.hlines(statistics.median(ys), k - 0.3, k + 0.3, color=f"C{k}")
            ax.set_xticks(range(len(flags)), flags, rotation=20, fontsize=8)
            ax.set_title(f"{rig}: {label}", fontsize=9)
            ax.set_ylim(bottom=0)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_curves(run_dirs: list[Path], path: Path) -> None:
    """Success against updates for whole runs (no --until-success), one line per run folder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rigs = sorted({json.loads((d / "config.json").read_text())["env"]["rig"] for d in run_dirs})
    fig, axes = plt.subplots(1, len(rigs), figsize=(6 * len(rigs), 3.6), squeeze=False)
    # one colour per setting (the folder name without its -sN seed suffix), one line style per seed
    settings = list(dict.fromkeys(d.name.rsplit("-s", 1)[0] for d in run_dirs))
    for d in run_dirs:
        setting, _, seed = d.name.rpartition("-s")
        if not seed.isdigit():
            setting, seed = d.name, "0"
        cfg = json.loads((d / "config.json").read_text())
        rows = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines() if x.strip()]
        evals = [r for r in rows if r.get("kind") == "eval"]
        ax = axes[0][rigs.index(cfg["env"]["rig"])]
        ax.plot([e.get("updates", e.get("iteration")) for e in evals], [e["success_rate"] for e in evals],
                marker="o", ms=3, color=f"C{settings.index(setting)}", ls=("-", "--", ":", "-.")[int(seed) % 4],
                label=d.name)
    for ax, rig in zip(axes[0], rigs, strict=True):
        ax.set_title(f"{rig}: success on 100 held-out starts", fontsize=9)
        ax.set_xlabel("updates")
        ax.set_ylim(0, 1.02)
        ax.axhline(0.9, color="grey", lw=0.5)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"figure: {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rigs", nargs="+", default=["ptz"], choices=["ptz", "arm"])
    ap.add_argument("--flags", nargs="+", default=["paper-dqn", "default"], choices=list(FLAGS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--threshold", type=float, default=0.9)
    ap.add_argument("--total-env-steps", type=int, default=None, help="run length bound (default per rig)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "speed-flags")
    ap.add_argument("--summarize", type=Path, default=None, metavar="DIR", help="only read finished runs in DIR")
    ap.add_argument("--curves", type=Path, nargs="+", default=None, metavar="RUN_DIR",
                    help="only plot success against updates for these `facefind train` run folders (to --out)")
    args = ap.parse_args()
    if args.curves:
        args.out.mkdir(parents=True, exist_ok=True)
        plot_curves(args.curves, args.out / "curves.png")
        return
    out = args.summarize or args.out
    out.mkdir(parents=True, exist_ok=True)
    results = []
    if args.summarize:
        for d in sorted(p for p in out.iterdir() if (p / "metrics.jsonl").exists()):
            if not (d / "speed_flags.json").exists():
                print(f"skipped (unfinished): {d.name}")
                continue
            rig, rest = d.name.split("-", 1)
            flag, seed = rest.rsplit("-s", 1)
            results.append(summarize_run(d, rig, flag, int(seed), args.threshold))
    else:
        # seeds outermost, flags interleaved: the machine's load drifts over the matrix, alike for every flag
        for seed in args.seeds:
            for rig in args.rigs:
                for flag in args.flags:
                    r = run_one(rig, flag, seed, out, args.total_env_steps or TOTAL_ENV_STEPS[rig], args.threshold)
                    results.append(r)
                    print(f"{rig} {flag} seed {seed}: b32 updates {r['updates_b32']}, cpu {r['cpu_s']}, "
                          f"wall {r['wall_s']}, load {r['load']:.1f}", flush=True)
    results.sort(key=lambda r: (r["rig"], list(FLAGS).index(r["flag"]) if r["flag"] in FLAGS else 99, r["seed"]))
    (out / "results.json").write_text(json.dumps(results, indent=1))
    print(table(results))
    plot(results, out / "speed_flags.png")
    print(f"\nfigure: {out / 'speed_flags.png'}; load average now {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
