"""`facefind up` as a user runs it: every service comes up, the status table shows them (and `facefind
status` from outside), a time budget stops the run by itself with exit status 0, and no process is left
behind. Supervision (restarts, crash loops): tests/test_supervision.py."""

import json
import os
import subprocess
import sys
import time

import pytest
from netutil import free_port


@pytest.mark.timeout(200)
def test_up_runs_every_service_and_stops_by_itself(tmp_path, small_ptz_capture):
    run_dir = tmp_path / "run"
    port = free_port()
    cmd = [sys.executable, "-m", "facefind_common.cli", "up", "--rig", "ptz", "--env", "replay",
           "--dataset", str(small_ptz_capture), "--port", str(port), "--run-dir", str(run_dir),
           "--time-budget", "45", "--no-bridge", "--set", "learning_starts=200", "--set", "torch_threads=1",
           "--eval-every", "100"]
    up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # `facefind status` shows the same table from outside, here as JSON, once the learner published stats
        status, deadline = None, time.monotonic() + 120
        while time.monotonic() < deadline and up.poll() is None:
            if (run_dir / "secrets" / "router.json5").exists() and (run_dir / "children.json").exists():
                status = subprocess.run([sys.executable, "-m", "facefind_common.cli", "status", "--connect",
                                         f"tcp/127.0.0.1:{port}", "--once", "--json", "--wait", "30"],
                                        capture_output=True, text=True, timeout=60,
                                        env={**os.environ, "FACEFIND_SECRETS": str(run_dir / "secrets")})
                if status.returncode == 0 and "learner" in json.loads(status.stdout)["components"]:
                    break
            time.sleep(0.5)
        stdout, stderr = up.communicate(timeout=180)
    finally:
        if up.poll() is None:
            up.kill()
    out = subprocess.CompletedProcess(cmd, up.returncode, stdout, stderr)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert status is not None and status.returncode == 0, status and status.stderr
    seen = json.loads(status.stdout)
    assert {"learner", "actor-0", "actor-1"} <= set(seen["live"]) and seen["components"]["learner"]["updates"] >= 0
    assert "time budget 45 s reached" in out.stdout
    # the non-interactive status table names every component
    for name in ("learner", "actor-0", "actor-1"):
        assert name in out.stdout, out.stdout[-2000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["reason"].startswith("time budget") and summary["exit_status"] == 0
    assert all(c["restarts"] == 0 for c in summary["children"].values()), summary["children"]
    assert (run_dir / "checkpoint" / "checkpoint.safetensors").exists()  # the learner checkpointed on SIGTERM
    if summary["evals"]:  # the evaluator kept the best-evaluated weights where facefind train keeps its own
        assert (run_dir / "checkpoint" / "best" / "checkpoint.safetensors").exists()
    assert list((run_dir / "recording").glob("*.mcap"))
    left = subprocess.run(["pgrep", "-af", str(run_dir)], capture_output=True, text=True).stdout.strip()
    assert not left, left


def test_status_says_when_there_is_no_system_to_show():
    out = subprocess.run([sys.executable, "-m", "facefind_common.cli", "status", "--once", "--connect",
                          f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "cannot reach the router at tcp/127.0.0.1:" in out.stderr, out.stderr


def test_up_passes_the_exploration_choice_to_actors_only(tmp_path):
    """`facefind up --epsilon apex` gives every actor the Ape-X epsilons; the evaluator stays greedy."""
    from facefind_common.ops.up import UpConfig, commands

    default = commands(UpConfig(rig="arm", env="replay"), tmp_path)
    assert all("--epsilon" not in argv for argv in default.values())  # linear: the actor's own default
    apex = commands(UpConfig(rig="arm", env="replay", epsilon="apex"), tmp_path)
    actors = [argv for name, argv in apex.items() if name.startswith("actor-")]
    assert len(actors) == 2
    assert all(argv[argv.index("--epsilon") + 1] == "apex" for argv in actors)
    assert "--epsilon" not in apex["evaluator"]
    bad = subprocess.run([sys.executable, "-m", "facefind_common.cli", "up", "--epsilon", "1.5"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--epsilon: must be apex, linear" in bad.stderr


def test_up_seed_reaches_the_learner_and_every_actor(tmp_path):
    """`facefind up --seed 3` seeds the learner's network and replay sampling and each actor's episodes
    (bench/time_to_level.py runs several seeds of both systems); an explicit `--set seed=...` still wins
    for the learner, as it comes later on its command line."""
    from facefind_common.ops.up import UpConfig, commands
    from facefind_common.runtime.actor import parse_args as actor_args
    from services.learner.learner import parse_args as learner_args

    cmds = commands(UpConfig(rig="arm", env="sim", seed=3), tmp_path)
    assert learner_args(cmds["learner"][3:]).dqn.seed == 3
    actors = [actor_args(argv[3:])[0] for name, argv in cmds.items() if name.startswith("actor-")]
    assert [(a.seed, a.index) for a in actors] == [(3, 0), (3, 1)]
    assert learner_args(commands(UpConfig(rig="arm"), tmp_path)["learner"][3:]).dqn.seed == 0  # unseeded: default
    pinned = commands(UpConfig(rig="arm", seed=3, learner_args=["--set", "seed=5"]), tmp_path)
    assert learner_args(pinned["learner"][3:]).dqn.seed == 5


def test_up_hands_augment_to_replay_actors_and_randomise_to_sim_actors(tmp_path, small_ptz_capture):
    """`facefind up --augment ... --randomise ...`: each goes to the actors whose env uses it, as the actor
    parses it; the evaluator (clean held-out starts, the paper's protocol) gets neither; a bad value is a
    one-line error at `up`, before anything starts."""
    from facefind_common.ops.up import UpConfig, commands
    from facefind_common.runtime.actor import parse_args as actor_args

    cmds = commands(UpConfig(rig="ptz", env="mixed", augment="brightness=20,shift_pad=4",
                             randomise="light_deg=30,noise_std=4"), tmp_path, small_ptz_capture)
    parsed = {name: actor_args(argv[3:])[1] for name, argv in cmds.items() if name.startswith("actor-")}
    replay, sim = parsed["actor-0"], parsed["actor-1"]
    assert replay.augment.brightness == 20 and replay.augment.shift_pad == 4 and replay.randomise is None
    assert sim.randomise is not None and sim.augment is None
    assert "--augment" not in cmds["evaluator"] and "--randomise" not in cmds["evaluator"]
    for flag, value, says in (("--augment", "brightness=-3", "brightness"), ("--augment", "noise_std=x", "a number"),
                              ("--randomise", "glow=1", "light_deg")):
        bad = subprocess.run([sys.executable, "-m", "facefind_common.cli", "up", flag, value],
                             capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and f"argument {flag}:" in bad.stderr and says in bad.stderr, bad.stderr
