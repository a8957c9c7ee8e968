"""`facefind train`: the single-process reference run (CleanRL style) on any env or capture.

It wires dqn.train (the one loop, the same update step as the distributed learner) to an env, the paper's
evaluation protocol on held-out starts (optionally held-out persons), a progress bar and a run folder:

    runs/<time>/config.json      the DQNConfig and the env description
    runs/<time>/metrics.jsonl    progress rows (loss, mean Q, rates, epsilon) and eval rows (Fig 5-7 data)
    runs/<time>/checkpoint/      safetensors checkpoint (resume with --resume RUN_DIR)
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from facefind_common.envs.augment import AugmentConfig
from facefind_common.rl.dqn import DQNConfig
from facefind_common.rl.evaluate import clone_env, evaluate, probe_start_ids, probe_states
from facefind_common.transport import bus, wire


def parse_overrides(pairs: list[str]) -> dict:
    """['lr=3e-4', 'double_dqn=true'] -> typed values by DQNConfig's field types."""
    types = {f.name: f.type for f in dataclasses.fields(DQNConfig)}
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"--set expects key=value, got {pair!r}")
        k, v = pair.split("=", 1)
        if k not in types:
            raise ValueError(f"--set: unknown DQNConfig field {k!r}; fields: {', '.join(sorted(types))}")
        t = str(types[k])
        if "bool" in t:
            auto = "None" in t  # bool | None: none / auto picks by the machine (bf16)
            if v.lower() not in ("true", "false", "1", "0") + (("auto", "none") if auto else ()):
                raise ValueError(f"--set {k}: expected true/false{'/auto' if auto else ''}, got {v!r}")
            out[k] = None if v.lower() in ("auto", "none") else v.lower() in ("true", "1")
        elif "int" in t and "float" not in t:
            try:
                out[k] = int(float(v))
            except (ValueError, OverflowError):
                raise ValueError(f"--set {k}: expected an integer, got {v!r}") from None
        elif "float" in t:
            try:
                out[k] = None if v.lower() == "none" and "None" in t else float(v)
            except ValueError:
                raise ValueError(f"--set {k}: expected a number{' or none' if 'None' in t else ''}, "
                                 f"got {v!r}") from None
        else:
            out[k] = v
    return out


def make_eval_fn(eval_env, episodes: int = 100, seed: int = 1234, log=None, record=None,
                 persons: str | None = None, held_out: bool = False, variants: str | None = None):
    """The paper's protocol plus the Fig 7 probe Q-values, on a fixed set of held-out starts.
    `record(EvalResult)` gets the same message the distributed evaluator publishes; `persons` (as --persons
    writes them) and `held_out` (none of them trained on) label it for the report."""
    probes = probe_start_ids(eval_env)
    probe_obs = probe_states(eval_env, probes)
    rounds = [0]

    def eval_fn(learner) -> dict:
        res = evaluate(eval_env, learner.act, episodes=episodes, iteration=learner.updates, seed=seed)
        q = learner.q_values(probe_obs)
        out = {**res.summary(), "probe_q": q[:, :2].tolist(), "probe_ids": probes.tolist()}
        if log is not None:
            log({"kind": "eval", **out, "time": time.time()})
        if record is not None:
            record(res.message(q, evaluator="train", persons=persons, held_out=held_out, variants=variants))
            # the longest searches (by the oracle) among this round's starts: from foot to head, as in Fig 8
            longest = sorted(set(res.starts), key=lambda st: (-eval_env.unwrapped.oracle_steps(st), st))
            for i, start in enumerate(longest[:EXAMPLE_EPISODES]):
                for msg in example_episode(eval_env, learner, start, episode=rounds[0] * EXAMPLE_EPISODES + i):
                    record(msg)
        rounds[0] += 1
        return out

    return eval_fn


EXAMPLE_EPISODES = 4  # greedy episodes per evaluation recorded whole, for the report's Fig 8


def example_episode(env, learner, start: int, episode: int) -> list[wire.Message]:
    """One greedy episode from `start` as the distributed evaluator's actor would publish it: Transitions
    (frames, actions, poses, face boxes) and EpisodeStats, actor id "train-eval"."""
    from facefind_common.envs.env import faces_array

    e = clone_env(env)
    obs, info = e.reset(options={"start": int(start)})
    frames, poses, faces = [obs.reshape(84, 84)], [info["pose"]], [info.get("face")]
    actions, rewards, terminated, truncated = [], [], [], []
    while True:
        a = int(learner.act(obs[None])[0])
        obs, r, term, trunc, info = e.step(a)
        frames.append(obs.reshape(84, 84))
        poses.append(info["pose"])
        faces.append(info.get("face"))
        actions.append(a)
        rewards.append(r)
        terminated.append(term)
        truncated.append(trunc)
        if term or trunc:
            break
    rig = e.grid.rig
    n = len(actions)
    seg = wire.Transitions(
        rig=rig, actor="train-eval", episode=episode, first_step=0, frames=np.stack(frames),
        actions=np.asarray(actions, np.uint8), rewards=np.asarray(rewards, np.float32),
        terminated=np.asarray(terminated, bool), truncated=np.asarray(truncated, bool),
        weights_version=np.full(n, learner.updates, np.int64), poses=np.asarray(poses, np.float32),
        faces=faces_array(faces), real=False)
    stats = wire.EpisodeStats(rig=rig, actor="train-eval", episode=episode, steps=n,
                              episode_return=float(sum(rewards)), success=bool(info["success"]), epsilon=0.0,
                              weights_version=learner.updates, start_pose=tuple(poses[0]))
    return [seg, stats]


def _paths(value) -> list[str]:
    """--dataset/--eval-dataset: a list (the command line's, repeatable), one path or None."""
    if not value:
        return []
    return [str(d) for d in (value if isinstance(value, list | tuple) else [value]) if d]


def _persons_in(paths: list[str]) -> tuple[int, ...]:
    """Every person the captures hold, in their order: from the metadata alone (the frames load with the env)."""
    from facefind_common.envs.dataset import read_meta

    return tuple(dict.fromkeys(int(s["person"]) for p in paths for s in read_meta(p)["scenes"]))


def _variants(text: str | None) -> list[int] | None:
    """'0,1' -> [0, 1] (--variants, --eval-variant); None stays None (every variant the capture has)."""
    from facefind_common.envs.capture import parse_persons

    return list(parse_persons(text)) if text else None


def _randomisation(saved: dict | None):
    from facefind_common.sim.randomise import Randomisation

    return Randomisation(**{**saved, "jpeg_quality": tuple(saved["jpeg_quality"])}) if saved else None


def _init_weights(spec: str | None):
    """--init: a checkpoint (file or run folder) or pretrained:NAME to fine-tune from."""
    if not spec:
        return None
    from facefind_common.rl.checkpoint import online_weights
    from facefind_common.rl.pretrained import resolve_weights

    return online_weights(resolve_weights(spec))[0]


def default_capture(rig: str, persons: tuple[int, ...], variants: tuple[int, ...] = (0,)) -> Path:
    """The capture a rig/person set needs, rendered (with a progress bar) the first time only."""
    from facefind_common.envs.capture import CaptureSpec, capture

    return capture(CaptureSpec(rig=rig, persons=persons, variants=variants))


class MetricsLog:
    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "a", buffering=1)

    def __call__(self, row: dict) -> None:
        self._f.write(json.dumps(row, default=float) + "\n")

    def close(self) -> None:
        self._f.close()


def run(args) -> int:
    from tqdm import tqdm

    from facefind_common.envs.capture import format_persons, parse_persons
    from facefind_common.envs.env import make_replay_env, make_sim_env
    from facefind_common.rl.dqn import DeviceUnavailable, resolve_device, train, uses_bf16

    try:  # before any capture is rendered: a missing GPU is a usage error (exit 2)
        device = resolve_device(getattr(args, "device", None) or "cpu")
    except DeviceUnavailable as e:
        print(f"facefind train: error: --device: {e}", file=sys.stderr)
        return 2
    overrides = parse_overrides(args.set or [])
    if args.total_env_steps:
        overrides["total_env_steps"] = args.total_env_steps
    run_dir = Path(args.resume) if args.resume else Path(args.run_dir or f"runs/train-{time.strftime('%Y%m%d-%H%M%S')}")
    if args.resume:
        saved = json.loads((run_dir / "config.json").read_text())
        cfg = DQNConfig.from_dict({**saved["dqn"], **overrides})
        env_desc = saved["env"]
    else:
        cfg = DQNConfig(**overrides)
        # --dataset: a list (the command line's, repeatable) or one path
        datasets = _paths(args.dataset)
        eval_datasets = _paths(getattr(args, "eval_dataset", None))
        if args.persons is None and datasets:  # every person the captures hold (photo captures: their ids)
            persons = _persons_in(datasets)
        else:
            persons = parse_persons(args.persons or "0")
        from facefind_common.sim.persons import check_training_persons

        check_training_persons(persons)  # faces reserved for testing are never trained on
        eval_persons = parse_persons(args.eval_persons) if args.eval_persons else None
        if eval_persons is None and eval_datasets:  # a separate validation capture: every person it holds
            eval_persons = _persons_in(eval_datasets)
        env_desc = {"kind": args.env, "rig": args.rig, "persons": list(persons),
                    "eval_persons": list(eval_persons) if eval_persons else None,
                    # several --dataset: their scenes side by side (dataset.load_all)
                    "dataset": (datasets if len(datasets) > 1 else datasets[0]) if datasets else None,
                    # the paper's PTZ protocol (4.2): train on some capture variants, test on another
                    "variants": _variants(getattr(args, "variants", None)),
                    "eval_variants": _variants(getattr(args, "eval_variant", None)),
                    "eval_dataset": (eval_datasets if len(eval_datasets) > 1 else eval_datasets[0])
                    if eval_datasets else None,
                    "augment": getattr(args, "augment", None) and args.augment.to_dict(),
                    "init": getattr(args, "init", None),
                    "randomise": getattr(args, "randomise", None) and args.randomise.to_dict()}
    run_dir.mkdir(parents=True, exist_ok=True)
    # "precision": what bf16=None (auto) resolved to on this machine, as the run's numbers depend on it
    precision = "bf16" if uses_bf16(cfg, device) else "fp32"
    (run_dir / "config.json").write_text(json.dumps({"dqn": cfg.to_dict(), "env": env_desc,
                                                     "precision": precision}, indent=2))

    persons = tuple(env_desc["persons"])
    eval_persons = tuple(env_desc["eval_persons"]) if env_desc["eval_persons"] else None
    all_persons = tuple(dict.fromkeys(persons + (eval_persons or ())))
    variants, eval_variants = env_desc.get("variants"), env_desc.get("eval_variants") or env_desc.get("variants")
    split = eval_variants != variants  # evaluated on another variant: its own capture, not the product
    dataset = env_desc["dataset"] or default_capture(env_desc["rig"], persons if split else all_persons,
                                                     tuple(variants or (0,)))
    eval_dataset = env_desc.get("eval_dataset") or (
        default_capture(env_desc["rig"], eval_persons or persons, tuple(eval_variants or (0,)))
        if split and not env_desc["dataset"] else dataset)
    augment = AugmentConfig(**env_desc["augment"]) if env_desc.get("augment") else None
    if env_desc["kind"] == "replay":
        env = make_replay_env(dataset, persons=list(persons), variants=variants, augment=augment)
    else:
        env = make_sim_env(env_desc["rig"], persons, (variants or [0])[0], seed=cfg.seed,
                           randomise=_randomisation(env_desc.get("randomise")))
    # Evaluation always runs on a capture: its held-out starts are fixed and the oracle knows them.
    eval_env = make_replay_env(eval_dataset, persons=list(eval_persons or persons), variants=eval_variants)

    log = MetricsLog(run_dir / "metrics.jsonl")
    # The same messages the distributed learner and evaluator publish, so `facefind report` reads both.
    from facefind_common.recording.mcaplog import McapLogWriter

    rig = env_desc["rig"]
    recording = McapLogWriter(run_dir / "recording", wire.SCHEMAS)
    stats_topic, eval_topic = bus.stats_key(rig, "learner"), bus.eval_key(rig)

    def topic_of(msg: wire.Message) -> str:  # the keys the distributed services would publish on
        if isinstance(msg, wire.Transitions):
            return bus.transitions_key(rig, msg.actor)
        if isinstance(msg, wire.EpisodeStats):
            return bus.episodes_key(rig, msg.actor)
        return eval_topic

    bar = tqdm(total=cfg.total_env_steps, desc="train", unit="step", dynamic_ncols=True)
    last_eval: dict = {}
    t0, c0 = time.perf_counter(), time.process_time()

    def on_progress(stats: dict) -> None:
        if "eval" in stats:
            last_eval.update(stats["eval"])
        else:
            log({"kind": "progress", **stats, "time": time.time(), "wall_s": time.perf_counter() - t0})
            values = {k: v for k, v in stats.items() if isinstance(v, (int, float))}
            recording.write(stats_topic, wire.Stats(component="learner", values=values).encode())
        bar.n = stats["env_steps"]
        post = {"upd/s": f"{stats['updates_per_s']:.0f}", "eps": f"{stats['epsilon']:.2f}",
                "loss": f"{stats['loss']:.4f}"}
        if last_eval:
            post["eval"] = (f"succ {last_eval['success_rate']:.2f} steps {last_eval['avg_steps']:.1f} "
                            f"gap {last_eval['gap'] or float('nan'):.2f} @{last_eval['updates']}")
        bar.set_postfix(post, refresh=True)
        if args.until_success is not None and last_eval.get("success_rate", 0) >= args.until_success:
            stop.set()

    # cpu_s: this process's CPU seconds, the time figure that holds on a shared machine (bench/speed_flags.py)
    eval_fn = make_eval_fn(eval_env, log=lambda row: log({**row, "wall_s": time.perf_counter() - t0,
                                                          "cpu_s": time.process_time() - c0}),
                           record=lambda msg: recording.write(topic_of(msg), msg.encode()),
                           persons=format_persons(eval_persons or persons),
                           held_out=bool(eval_persons) and not set(eval_persons) & set(persons),
                           variants=format_persons({s.get("variant", 0) for s in eval_env.unwrapped.world.scenes}))
    # Reaching the level, Ctrl-C or SIGTERM end the loop the same way: final eval, checkpoint, closed files.
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        result = train(env, cfg, eval_fn=eval_fn, on_progress=on_progress, checkpoint_dir=run_dir / "checkpoint",
                       resume=bool(args.resume), stop=stop.is_set, init=_init_weights(env_desc.get("init")),
                       device=device)
        final = result.evals[-1] if result.evals else {}
    finally:
        bar.close()
        log.close()
        recording.close()
    wall = time.perf_counter() - t0
    print(f"run folder: {run_dir}  wall {wall:.0f} s")
    if final:
        print(f"final eval @ {final['updates']} updates: success {final['success_rate']:.3f}, "
              f"avg steps {final['avg_steps']:.2f}, avg reward {final['avg_reward']:.3f}, "
              f"oracle {final['oracle_steps']}, gap {final['gap']}")
        best = max(result.evals, key=lambda e: (e["success_rate"], -e["avg_steps"]))
        print(f"best eval @ {best['updates']} updates: success {best['success_rate']:.3f}, avg steps "
              f"{best['avg_steps']:.2f}; its weights: {run_dir / 'checkpoint' / 'best'} (--weights)")
    return 0
