"""Supervision in `facefind up` (docs/operations.md): a child that dies comes back, learning goes on, a crash
loop ends the run with a non-zero exit status that names the child.

The end-to-end test runs one `facefind up` with every kind of child (router, learner, an actor, the
evaluator, the recorder, the camera emulator and the bridge), SIGKILLs them in three rounds and waits,
bounded, for each to be back in the membership and for the learner's update count to rise again."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from netutil import free_port, wait_for

from facefind_common.ops.supervise import RestartPolicy, Supervisor
from facefind_common.utils.procs import service_argv

REPO = Path(__file__).resolve().parents[1]


# -- the Supervisor on its own: back-off, stable reset, crash loop ------------------------------------------

def test_a_dead_child_is_restarted_with_doubling_backoff_and_a_crash_loop_is_named(tmp_path):
    lines: list[str] = []
    policy = RestartPolicy(backoff_initial_s=0.05, backoff_max_s=0.2, stable_after_s=60, crash_loop_restarts=5,
                           crash_loop_window_s=60)
    sup = Supervisor(policy, log=lines.append, state_file=tmp_path / "children.json")
    sup.start("crasher", [sys.executable, "-c", "print('bad flag'); raise SystemExit(3)"], tmp_path / "c.log")
    sup.start("steady", [sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "s.log")
    try:
        wait_for(lambda: (sup.poll(), sup.crash_loop)[1], 30, "a crash loop")
        crasher, steady = sup.services["crasher"], sup.services["steady"]
        assert sup.crash_loop == "crasher"
        assert crasher.restarts == 5 and crasher.last_rc == 3
        waits = [float(x.rsplit("restarting in ", 1)[1].split()[0]) for x in lines if "restarting in" in x]
        assert waits == [0.05, 0.1, 0.2, 0.2, 0.2]  # doubling, capped
        assert "its log ends:\n    | bad flag" in lines[0]  # why it died, in up's own output
        assert "crash loop" in lines[-1] and "bad flag" in sup.tail("crasher")
        assert steady.restarts == 0 and steady.child.alive
        state = json.loads((tmp_path / "children.json").read_text())
        assert state["crasher"]["restarts"] == 5 and state["steady"]["pid"] == steady.child.proc.pid
    finally:
        sup.stop_all()
    assert not steady.child.alive


def test_a_child_that_ran_stably_restarts_after_the_initial_backoff(tmp_path):
    lines: list[str] = []
    sup = Supervisor(RestartPolicy(backoff_initial_s=0.05, backoff_max_s=10, stable_after_s=0.5), log=lines.append)
    marker = tmp_path / "runs"
    # dies at once twice (back-off doubles), then runs 0.8 s before dying: the next wait is the initial one
    script = (f"import pathlib, time; p = pathlib.Path({str(marker)!r}); n = len(p.read_text()) if p.exists() else 0; "
              "p.write_text('x' * (n + 1)); time.sleep(0.8 if n == 2 else 0); raise SystemExit(1)")
    sup.start("flaky", [sys.executable, "-c", script])
    try:
        wait_for(lambda: (sup.poll(), sup.services["flaky"].restarts >= 3)[1], 30, "three restarts", step=0.02)
    finally:
        sup.stop_all()
    waits = [float(x.rsplit("restarting in ", 1)[1].split()[0]) for x in lines if "restarting in" in x]
    assert waits[:3] == [0.05, 0.1, 0.05]


def test_a_niced_service_keeps_its_niceness_across_restarts(tmp_path):
    """`facefind up` starts the services whose every step renders a frame at BACKGROUND_NICE, so the learner
    gets the CPU first; a restarted one comes back niced too."""
    from facefind_common.ops.up import BACKGROUND_NICE, UpConfig, background_services

    assert background_services(UpConfig(rig="ptz", env="mixed", actors=2)) == {"actor-1", "camera-emulator", "bridge"}
    assert background_services(UpConfig(rig="ptz", env="replay", bridge=False)) == set()
    assert background_services(UpConfig(rig="arm", env="sim", actors=2)) == {"actor-0", "actor-1"}
    base = os.getpriority(os.PRIO_PROCESS, 0)
    sup = Supervisor(RestartPolicy(backoff_initial_s=0.05), log=lambda _: None)
    sup.start("sim", [sys.executable, "-c", "import time; time.sleep(60)"], nice=BACKGROUND_NICE)
    sup.start("learner", [sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        first = sup.services["sim"].child.proc.pid
        assert os.getpriority(os.PRIO_PROCESS, first) == min(19, base + BACKGROUND_NICE)
        assert os.getpriority(os.PRIO_PROCESS, sup.services["learner"].child.proc.pid) == base
        os.kill(first, signal.SIGKILL)
        def restarted():
            sup.poll()
            c = sup.services["sim"].child
            return c if c is not None and c.proc.pid != first else None

        child = wait_for(restarted, 30, "the restart")
        assert sup.services["sim"].restarts == 1
        assert os.getpriority(os.PRIO_PROCESS, child.proc.pid) == min(19, base + BACKGROUND_NICE)
    finally:
        sup.stop_all()


# -- facefind up end to end ---------------------------------------------------------------------------------

UP_DRIVER = """
import sys
from pathlib import Path
from facefind_common.ops.supervise import RestartPolicy
from facefind_common.ops.up import UpConfig, run
a = sys.argv[1:]
cfg = UpConfig(rig="ptz", actors=1, env="replay", dataset=Path(a[0]), port=int(a[1]), run_dir=Path(a[2]),
               time_budget=float(a[3]), eval_every=100, bridge=a[4] == "bridge", camera_ports=(int(a[5]), int(a[6])),
               record=a[4] == "bridge", learner_args=a[8:],
               restart=RestartPolicy(backoff_initial_s=0.2, backoff_max_s=1.0, crash_loop_restarts=int(a[7])))
sys.exit(run(cfg))
"""


def start_up(tmp_path, capture, *, budget: float, bridge: bool, learner_args: list[str], crash_loop_restarts: int = 5):
    """`facefind up` in a subprocess; bridge=False also leaves out the recorder (a lighter system)."""
    run_dir, port = tmp_path / "run", free_port()
    argv = [sys.executable, "-c", UP_DRIVER, str(capture), str(port), str(run_dir), str(budget),
            "bridge" if bridge else "no-bridge", str(free_port()), str(free_port()), str(crash_loop_restarts),
            *learner_args]
    out = open(tmp_path / "up.out", "w")
    proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
    return proc, run_dir, port


def pids(run_dir: Path) -> dict[str, int | None]:
    try:
        return {k: v["pid"] for k, v in json.loads((run_dir / "children.json").read_text()).items()}
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


class Watch:
    """The test's own view of the bus, as operator: membership and the learner's update count."""

    def __init__(self, run_dir: Path, port: int):
        from facefind_common.transport import auth, bus, wire

        secrets = run_dir / "secrets"
        wait_for(lambda: (secrets / "router.json5").exists() and pids(run_dir).get("router"), 60, "the router")
        self.session = wait_for(lambda: _try_open(bus, port, auth.client_settings("operator", secrets)), 30,
                                "a session to the router", step=0.5)
        self.members = bus.Membership(self.session, "ptz")
        self.stats = bus.Inbox(self.session, bus.stats_key("ptz", "learner"), capacity=64, expect=wire.Stats)
        self.updates = 0

    def learner_updates(self) -> int:
        for m in self.stats.drain():
            self.updates = int(m.values.get("updates", 0))
        return self.updates

    def wait_updates_above(self, n: int, timeout: float) -> int:
        return wait_for(lambda: self.learner_updates() > n and self.updates, timeout, f"learner updates > {n}")

    def close(self):
        self.stats.close()
        self.members.close()
        self.session.close()


def _try_open(bus, port, extra):
    try:
        return bus.open_session("client", connect=[f"tcp/127.0.0.1:{port}"], extra=extra, connect_timeout_s=2)
    except Exception:  # the router is not listening yet
        return None


def kill_and_wait_back(watch: Watch, run_dir: Path, names: list[str], members: list[str], timeout: float) -> dict:
    """SIGKILL `names` together; returns name -> seconds until its new process is up (pid) and, for the
    bus members among them, back in the membership."""
    before = pids(run_dir)
    t0 = time.monotonic()
    for name in names:
        os.kill(before[name], signal.SIGKILL)
    back: dict[str, float] = {}

    def all_back():
        now, current, live = time.monotonic(), pids(run_dir), set(watch.members.live)
        for name in names:
            new = current.get(name) not in (None, before[name])
            if name not in back and new and (name not in members or name in live):
                back[name] = now - t0
        return len(back) == len(names)

    wait_for(all_back, timeout, f"{names} back (so far {sorted(back)})")
    return back


@pytest.mark.timeout(240)
def test_every_kind_of_child_comes_back_after_sigkill_and_learning_goes_on(tmp_path, small_ptz_capture):
    proc, run_dir, port = start_up(tmp_path, small_ptz_capture, budget=600, bridge=True,
                                   learner_args=["--set", "learning_starts=200", "--set", "torch_threads=1",
                                                 "--checkpoint-every-s", "5", "--progress-every", "5"])
    watch = None
    try:
        watch = Watch(run_dir, port)
        members = ["learner", "actor-0", "evaluator", "recorder", "bridge"]
        wait_for(lambda: set(members) <= set(watch.members.live), 120, "every service in the membership")
        watch.wait_updates_above(0, 120)
        ckpt = run_dir / "checkpoint" / "checkpoint.safetensors"
        wait_for(ckpt.exists, 60, "a time-triggered checkpoint")
        recordings = sorted((run_dir / "recording").glob("*.mcap"))

        # round 1: every service but the learner and the router, at once
        services = ["actor-0", "evaluator", "recorder", "bridge", "camera-emulator"]
        times = kill_and_wait_back(watch, run_dir, services, members, 90)
        # round 2: the learner resumes from its checkpoint and learns on
        u = watch.wait_updates_above(0, 5)
        times.update(kill_and_wait_back(watch, run_dir, ["learner"], members, 60))
        resumed = wait_for(lambda: "resumed" in (log := (run_dir / "logs" / "learner.log").read_text()) and log,
                           30, "the learner's resume line")
        at = int(resumed.rsplit("resumed", 1)[1].split("at update ", 1)[1].split()[0])
        assert 0 < at <= u + 100  # from a checkpoint taken while it ran
        watch.wait_updates_above(max(u, at), 90)
        # round 3: the router; every service reconnects by itself and learning continues
        u = watch.wait_updates_above(0, 5)
        times.update(kill_and_wait_back(watch, run_dir, ["router"], [], 30))
        wait_for(lambda: set(members) <= set(watch.members.live), 60, "every service back after the router")
        watch.wait_updates_above(u, 90)
        print("restart times (s):", {k: round(v, 2) for k, v in times.items()})

        # the recorder's file cut by the SIGKILL stays readable (facefind's reader of truncated files)
        from facefind_common.recording import mcaplog

        assert recordings
        for path in recordings:
            assert sum(1 for _ in mcaplog.iter_messages(path)) > 0, path
    finally:
        if watch is not None:
            watch.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        rc = proc.wait(60)
    out = (tmp_path / "up.out").read_text()
    assert rc == 0, out[-3000:]  # stopped as asked (SIGTERM)
    summary = json.loads((run_dir / "summary.json").read_text())
    for name in ["actor-0", "evaluator", "recorder", "bridge", "camera-emulator", "learner", "router"]:
        assert summary["children"][name]["restarts"] >= 1, (name, summary["children"])
        assert summary["children"][name]["last_rc"] in (-9, 137), (name, summary["children"])
    assert "restarted learner" in out


@pytest.mark.timeout(120)
def test_a_crash_loop_ends_the_run_non_zero_and_names_the_child(tmp_path, small_ptz_capture):
    # 2 restarts make the loop here (the Supervisor test above checks the 5 of the default policy)
    proc, run_dir, _ = start_up(tmp_path, small_ptz_capture, budget=300, bridge=False,
                                learner_args=["--no-such-flag"], crash_loop_restarts=2)
    rc = proc.wait(100)
    out = (tmp_path / "up.out").read_text()
    assert rc == 1, out[-3000:]
    reason = out.rsplit("facefind up: ", 1)[1]
    assert reason.startswith("learner exited (rc 2)") and "crash loop" in reason, reason
    assert "--no-such-flag" in reason  # the learner's own log tail says what is wrong
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["exit_status"] == 1 and summary["children"]["learner"]["restarts"] == 2
    assert summary["children"]["actor-0"]["restarts"] == 0


def test_up_passes_other_camera_ports_to_the_emulator_and_the_bridge(tmp_path):
    from facefind_common.ops.up import UpConfig, commands

    default = commands(UpConfig(), tmp_path)
    assert "--udp-port" not in default["camera-emulator"] and "--camera" not in default["bridge"]  # as compose
    cmds = commands(UpConfig(camera_ports=(40001, 40002)), tmp_path)
    emu, bridge = cmds["camera-emulator"], cmds["bridge"]
    assert emu[emu.index("--udp-port") + 1] == "40001" and emu[emu.index("--http-port") + 1] == "40002"
    assert bridge[bridge.index("--camera") + 1] == "visca-udp://127.0.0.1:40001"
    assert bridge[bridge.index("--video") + 1] == "http://127.0.0.1:40002/stream.mjpg"
    assert service_argv("m")[1:] == ["-m", "m"]
