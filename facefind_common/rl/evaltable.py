"""The generalisation table: one policy, the paper's protocol (100 greedy episodes from held-out starts, BFS
gap) on several (persons, variant) sets, optionally with the 84x84 states perturbed (rl.augment: a
robustness probe, fresh noise every step; the reward stays the capture's).

    python -m facefind_common.rl.evaltable --weights pretrained:ptz \\
        --dataset data/captures/ptz-A.mcap --dataset data/captures/ptz-B.mcap \\
        --row 1,2@0 --row 1,2@1 --row 20,21@0 --row 20,21@1 --row "20,21@1+noise_std=8"

A row is PERSONS@VARIANTS[+AUGMENT]; each is evaluated on the first --dataset that holds all its scenes.
Prints a markdown table (and --json writes the rows).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from facefind_common.envs import dataset as ds
from facefind_common.envs.augment import AugmentConfig, augment
from facefind_common.envs.capture import parse_persons
from facefind_common.envs.env import make_replay_env
from facefind_common.rl.evaluate import evaluate
from facefind_common.rl.pretrained import greedy, load_network


def parse_row(text: str) -> tuple[tuple[int, ...], tuple[int, ...], AugmentConfig]:
    head, _, aug = text.partition("+")
    persons, sep, variants = head.partition("@")
    if not sep:
        raise ValueError(f"row {text!r}: expected PERSONS@VARIANTS[+AUGMENT], e.g. 20,21@1+noise_std=8")
    return parse_persons(persons), parse_persons(variants), AugmentConfig.parse(aug)


def evaluate_row(datasets: list, persons, variants, aug: AugmentConfig, act, episodes: int = 100,
                 seed: int = 1234) -> dict:
    errors = []
    for data in datasets:
        try:
            env = make_replay_env(data, persons=list(persons), variants=list(variants))
            break
        except ds.DatasetError as e:
            errors.append(str(e))
    else:
        raise ds.DatasetError("no --dataset holds this row: " + "; ".join(errors))
    rng = np.random.default_rng(seed)
    policy = act if not aug.active else (lambda obs: act(augment(obs, aug, rng)))
    res = evaluate(env, policy, episodes=episodes, seed=seed)
    return {"persons": ",".join(map(str, persons)), "variants": ",".join(map(str, variants)),
            "augment": {k: v for k, v in aug.to_dict().items() if v}, "success": res.success_rate,
            "steps": res.avg_steps, "oracle": res.oracle_steps, "gap": res.gap, "episodes": res.episodes}


def table(rows: list[dict]) -> str:
    out = ["| persons | variant | state perturbation | success | steps | oracle | gap |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        aug = ", ".join(f"{k}={v:g}" for k, v in r["augment"].items()) or "none"
        gap = "n/a" if r["gap"] is None else f"{r['gap']:.2f}"
        orc = "n/a" if r["oracle"] is None else f"{r['oracle']:.2f}"
        out.append(f"| {r['persons']} | {r['variants']} | {aug} | {r['success']:.2f} | {r['steps']:.2f} | {orc} | "
                   f"{gap} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m facefind_common.rl.evaltable", description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True, help="checkpoint file, run folder or pretrained:NAME")
    p.add_argument("--dataset", action="append", required=True, help="capture .mcap (repeat)")
    p.add_argument("--row", action="append", required=True, help="PERSONS@VARIANTS[+AUGMENT] (repeat)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--json", default=None, help="also write the rows here")
    args = p.parse_args(argv)
    try:
        rows_spec = [parse_row(r) for r in args.row]
        datasets = [ds.load(d) for d in args.dataset]
        act = greedy(load_network(args.weights))
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    rows = [evaluate_row(datasets, *spec, act, args.episodes) for spec in rows_spec]
    print(table(rows))
    print(f"({len(rows)} rows, {time.perf_counter() - t0:.0f} s)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
