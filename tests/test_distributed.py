"""End to end over Zenoh on loopback: a router, a learner and 2 actors as separate processes learn the tiny
corridor env; a SIGKILLed actor is reported gone while the learner goes on; a SIGKILLed learner resumes
from its checkpoint, its weights version continues, and the surviving actor takes the new weights."""

from __future__ import annotations

import signal
import time

import pytest
from netutil import free_port

from facefind_common.rl import checkpoint as ckpt
from facefind_common.transport import bus, wire
from facefind_common.utils.procs import Child, service_argv, stop_all

pytestmark = pytest.mark.timeout(280)



def wait_for(predicate, timeout: float, poll: float = 0.2):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    return None


# The corridor settings of tests/test_dqn.py (one update per env step: replay ratio = batch size).
LEARNER_ARGS = ["--set", "learning_starts=100", "--set", "target_update_period=50", "--set", "lr=0.001",
                "--set", "gamma=0.9", "--set", "batch_size=16", "--set", "replay_size=5000",
                "--set", "torch_threads=1", "--replay-ratio", "16", "--publish-every", "25",
                "--checkpoint-every", "100"]


def test_router_learner_two_actors_learn_and_survive_kills(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conn = ["--connect", endpoint]
    run_dir = tmp_path / "run"
    logs = tmp_path
    children: list[Child] = []

    def start(name, module, *args):
        c = Child(name, service_argv(module, *args), logs / f"{name}.log")
        children.append(c)
        return c

    try:
        start("router", "services.router", "--listen", endpoint)
        with bus.open_session("client", connect=[endpoint], connect_timeout_s=20) as session:
            members = bus.Membership(session, "arm")
            evals = bus.Inbox(session, bus.eval_key("arm"), expect=wire.EvalResult)
            learner_stats = bus.Inbox(session, bus.stats_key("arm", "learner"), capacity=4096, expect=wire.Stats)
            start("learner", "services.learner", *conn, "--run-dir", str(run_dir), *LEARNER_ARGS)
            actors = [start(f"actor-{i}", "services.actor", *conn, "--env", "corridor", "--index", str(i),
                            "--n-actors", "2", "--epsilon", "0.3") for i in range(2)]
            start("evaluator", "services.actor", *conn, "--env", "corridor", "--evaluate", "--eval-every", "100",
                  "--episodes", "10")
            assert members.wait_until(lambda live: {"learner", "actor-0", "actor-1", "evaluator"} <= live, 60), (
                members.live, [c.tail() for c in children])

            # 1. Learning: greedy success on the held-out corridor starts.
            def learned():
                e = evals.get(0.5)
                return e if e is not None and e.success_rate >= 0.99 else None

            solved = wait_for(learned, 150, poll=0)
            assert solved is not None, [c.tail() for c in children]
            assert solved.iteration >= 100

            # 2. SIGKILL one actor: membership notices, the learner goes on.
            actors[1].signal(signal.SIGKILL)
            assert members.wait_until(lambda live: "actor-1" not in live, 10)
            gone = [e for e in members.events if e.component == "actor-1" and not e.joined]
            assert gone

            def learner_update_count():
                msgs = learner_stats.drain()
                return msgs[-1].values if msgs else None

            before = wait_for(learner_update_count, 10)
            assert before is not None
            # The learner's own liveliness view may lag the test's by a stats period: wait for both.
            after = wait_for(lambda: (v := learner_update_count()) and v["updates"] > before["updates"]
                             and v["actors_live"] == 1 and v, 30)
            assert after is not None, [c.tail() for c in children]

            # 3. SIGKILL the learner and restart it: it resumes from its checkpoint, versions continue. The
            # checkpoints are written in the background, so the kill waits for one to be on disk.
            ckpt_file = ckpt.checkpoint_path(run_dir / "checkpoint")
            assert wait_for(lambda: ckpt_file.exists(), 60), [c.tail() for c in children]
            children[1].signal(signal.SIGKILL)
            assert members.wait_until(lambda live: "learner" not in live, 10)
            checkpointed = ckpt.read(ckpt_file)[1]["counters"]["updates"]
            assert checkpointed >= 100
            start("learner", "services.learner", *conn, "--run-dir", str(run_dir), *LEARNER_ARGS)
            assert members.wait_until(lambda live: "learner" in live, 60)
            resumed = wait_for(learner_update_count, 30)
            assert resumed is not None and resumed["updates"] >= checkpointed
            assert resumed["run"].endswith(".1")  # a new incarnation of the same run

            actor_stats = bus.Inbox(session, bus.stats_key("arm", "actor-0"), capacity=256, expect=wire.Stats)

            def actor_on_new_run():
                for m in actor_stats.drain():
                    if m.values["weights_run"].endswith(".1") and m.values["weights_version"] >= checkpointed:
                        return m.values
                return None

            swapped = wait_for(actor_on_new_run, 40)
            assert swapped is not None, actors[0].tail()
            assert actors[0].alive  # picked up the new weights without restarting
            for x in (members, evals, learner_stats, actor_stats):
                x.close()
    finally:
        stop_all([c for c in children if c.name != "router"], timeout=15)
        stop_all([c for c in children if c.name == "router"], timeout=5)
