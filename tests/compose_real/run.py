"""`docker compose up` on a real Docker engine: compose.yaml as a user runs it, proven end to end.

    make compose-test          # or: .venv/bin/python tests/compose_real/run.py

Needs a running dockerd (root), debootstrap, node with tests/node installed, and Compose v2
(COMPOSE=path/to/docker-compose; the Makefile installs compose-go into .venv-compose). Steps, each bounded:

1. Stand-in base images (no registry is reachable here): docker/standin-python.sh builds
   facefind-standin/python:3.11-slim from Debian's packages, cached by a content-hash label; the facefind image
   is built FROM it (`--build-arg BASE_IMAGE`, `--network host`); docker/router-standin wraps the Python router
   behind zenohd's flags as facefind-standin/eclipse-zenoh, used through FACEFIND_ZENOH_IMAGE.
2. `docker compose up -d` with override.py's loopback override (host networking, service names -> 127.0.0.1,
   free ports) and FACEFIND_EVAL_EVERY=1000, so the first evaluation comes after 1000 updates, not 5000.
3. Waits for an evaluation with success >= 0.9 in the evaluator's log, then for a learner checkpoint in the
   runs volume.
4. Crashes the learner (SIGKILL to its main process from the host; `docker kill` would count as a manual stop)
   and checks that `restart: unless-stopped` brings it back, resumed from its checkpoint, and learning on.
5. Stops the recorder and reads its recording from the runs volume with the node MCAP reader (Foxglove's
   TypeScript library), which must agree with ours.
6. `docker compose down -v`, always.

Writes the compose logs, the override and summary.json (the measured figures) to --out. Exit status 0 when
everything held, 1 when a check failed, 3 when the engine or a tool is missing.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path[:0] = [str(HERE), str(ROOT / "tests"), str(ROOT)]

from netutil import free_port  # noqa: E402
from override import Ports, dump_yaml, host_network_override, load_yaml  # noqa: E402

PROJECT = "facefind-compose-test"
FACEFIND_IMAGE = "facefind:latest"
ROUTER_STANDIN = "facefind-standin/eclipse-zenoh:1.10.2"
EVAL_EVERY = 1000
SUCCESS = 0.9


# The operator's "checkpoint" command on the bus, sent from inside the learner's container (its credentials).
REQUEST_CHECKPOINT = """
from facefind_common.transport import bus, wire
with bus.open_session("client", connect=["tcp/router:{port}"], role="operator") as session:
    session.put(bus.control_key("ptz", "learner"), wire.Control(command="checkpoint").encode())
print("asked the learner for a checkpoint")
"""


class Failed(Exception):
    pass


def log(msg: str) -> None:
    print(f"[compose-test {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def sh(*argv: str, timeout: float = 120, check: bool = True, env: dict | None = None, quiet: bool = False,
       **kw) -> subprocess.CompletedProcess:
    done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, env=env, **kw)
    if check and done.returncode != 0:
        raise Failed(f"{' '.join(argv[:4])} ... exited {done.returncode}:\n{done.stdout[-2000:]}{done.stderr[-3000:]}")
    if not quiet and done.stderr.strip() and done.returncode != 0:
        print(done.stderr[-2000:], file=sys.stderr)
    return done


def wait_for(what: str, deadline_s: float, probe, every_s: float = 3.0):
    """Calls probe() until it returns something truthy; Failed after deadline_s."""
    end = time.monotonic() + deadline_s
    while True:
        value = probe()
        if value:
            return value
        if time.monotonic() > end:
            raise Failed(f"timed out after {deadline_s:.0f} s waiting for {what}")
        time.sleep(every_s)


class Compose:
    def __init__(self, binary: str, files: list[Path], env: dict):
        self.base = [binary, "-p", PROJECT, *[x for f in files for x in ("-f", str(f))]]
        self.env = env

    def __call__(self, *args: str, timeout: float = 120, check: bool = True) -> subprocess.CompletedProcess:
        return sh(*self.base, *args, timeout=timeout, check=check, env=self.env, cwd=ROOT)

    def logs(self, service: str, since: str | None = None) -> str:
        """The service's log (all its containers' restarts), from `since` (RFC 3339) when given."""
        extra = ["--since", since] if since else []
        return self("logs", "--no-color", "--no-log-prefix", *extra, service, check=False, timeout=60).stdout

    def container(self, service: str) -> str:
        ids = self("ps", "-a", "-q", service).stdout.split()
        if len(ids) != 1:
            raise Failed(f"expected one {service} container, got {ids}")
        return ids[0]


def inspect(container: str, fmt: str) -> str:
    return sh("docker", "inspect", "-f", fmt, container).stdout.strip()


def evaluations(text: str) -> list[tuple[int | None, float]]:
    """(iteration, success) of each evaluation line in the evaluator's log."""
    out = []
    for line in text.splitlines():
        m = re.search(r"\bsuccess[ =:]+([0-9.]+)", line)
        if m and not re.search(r"\bsuccess[ _]?(of the )?(last )?100", line):
            it = re.search(r"\b(?:iteration|updates?|version)[ =:]+([0-9]+)", line)
            out.append((int(it.group(1)) if it else None, float(m.group(1))))
    return out


def learner_updates(text: str) -> list[int]:
    """Update counts from the learner's progress lines ("learner: updates 1200  ...")."""
    return [int(m.group(1)) for m in re.finditer(r"^learner: updates (\d+)", text, re.M)]


def build_images(args, figures: dict) -> None:
    t = time.monotonic()
    base = sh(str(ROOT / "docker" / "standin-python.sh"), timeout=900, quiet=True)
    standin = base.stdout.strip().splitlines()[-1]
    log(base.stderr.strip().splitlines()[-1])
    figures["standin_python_s"] = round(time.monotonic() - t, 1)
    figures["standin_python_cached"] = "cached" in base.stderr

    t = time.monotonic()
    env = {**os.environ, "DOCKER_BUILDKIT": "0"}  # the classic builder: no buildx plugin needed
    sh("docker", "build", "--network", "host", "--build-arg", f"BASE_IMAGE={standin}", "-t", FACEFIND_IMAGE, ".",
       timeout=900, env=env, cwd=ROOT)
    figures["facefind_image_build_s"] = round(time.monotonic() - t, 1)
    # The facefind images this tag pointed to before (GBs each after a few submissions), not the build cache.
    sh("docker", "image", "prune", "-f", "--filter", "label=org.opencontainers.image.title=facefind", check=False)
    log(f"built {FACEFIND_IMAGE} FROM {standin} in {figures['facefind_image_build_s']} s")

    t = time.monotonic()
    image_id = inspect(FACEFIND_IMAGE, "{{.Id}}")
    ctx = ROOT / "docker" / "router-standin"
    digest = sh("sha256sum", "Dockerfile", "zenohd", cwd=ctx).stdout + image_id
    want = sh("sha256sum", input=digest).stdout[:16]
    have = sh("docker", "image", "inspect", "-f", '{{index .Config.Labels "org.facefind.standin.hash"}}',
              ROUTER_STANDIN, check=False, quiet=True).stdout.strip()
    if have != want:
        sh("docker", "build", "--network", "host", "--build-arg", f"FACEFIND_IMAGE={FACEFIND_IMAGE}",
           "--build-arg", f"STANDIN_HASH={want}", "-t", ROUTER_STANDIN, str(ctx), timeout=300, env=env)
    figures["router_standin_s"] = round(time.monotonic() - t, 1)
    log(f"router stand-in {ROUTER_STANDIN} {'cached' if have == want else 'built'}")


def capture_cache_volume(figures: dict) -> str:
    """The `data` volume kept between runs: the capture service renders the ptz grid once per machine (minutes
    on 2 shared cores) and re-uses it afterwards, as it does on a restart. Named by the capture's parameter
    hash, so a change to the capture parameters starts a new one."""
    from facefind_common.envs.capture import CaptureSpec
    from facefind_common.envs.dataset import params_hash

    name = f"{PROJECT}-capture-{params_hash(CaptureSpec(rig='ptz', persons=(0,)).params())}"
    if sh("docker", "volume", "inspect", name, check=False, quiet=True).returncode != 0:
        sh("docker", "volume", "create", "--label", "org.facefind.cache=compose-test-capture", name)
    mount = Path(sh("docker", "volume", "inspect", "-f", "{{.Mountpoint}}", name).stdout.strip())
    figures["capture_cached"] = (mount / "ptz-p0.mcap").is_file()
    log(f"data volume {name}: {'has the capture' if figures['capture_cached'] else 'empty, capturing'}")
    return name


def checkpoint_file(mount: Path) -> Path | None:
    """The learner's checkpoint in the runs volume (compose.yaml: --run-dir /runs/ptz), once it is written."""
    from facefind_common.rl.checkpoint import checkpoint_path

    path = checkpoint_path(mount / "ptz" / "checkpoint")
    return path if path.is_file() else None


def read_recording(mount: Path, figures: dict) -> None:
    sys.path.insert(0, str(ROOT))
    from facefind_common.recording import mcaplog

    files = sorted((mount / "ptz").rglob("*.mcap"))
    if not files:
        raise Failed(f"no recording under {mount / 'ptz'}")
    node = shutil.which("node")
    if node is None:
        raise Failed("node is not installed (the recording is read with tests/node/read_counts.mjs)")
    total: dict[str, int] = {}
    for f in files:
        ours = mcaplog.summarize(f)
        reader = [node, str(ROOT / "tests" / "node" / "read_counts.mjs"), *([] if ours["finished"] else ["--stream"])]
        done = sh(*reader, str(f), timeout=120)
        theirs = json.loads(done.stdout)
        theirs["counts"].pop(mcaplog.FRAMES_TOPIC, None)  # the frame store: ours returns the segments whole
        if theirs["counts"] != ours["counts"]:
            raise Failed(f"node and Python readers disagree on {f.name}: {theirs['counts']} vs {ours['counts']}")
        for k, v in theirs["counts"].items():
            total[k] = total.get(k, 0) + v
    kinds = {k.split("/")[2] if k.count("/") >= 2 else k for k in total}
    log(f"recording: {len(files)} file(s), {sum(total.values())} messages, kinds {sorted(kinds)}")
    for needed in ("transitions", "weights", "eval"):
        if needed not in kinds:
            raise Failed(f"the recording has no {needed} messages: {sorted(total)[:20]}")
    figures["recording_files"] = len(files)
    figures["recording_messages"] = sum(total.values())
    figures["recording_mb"] = round(sum(f.stat().st_size for f in files) / 1e6, 1)


def run(args, figures: dict, out: Path) -> None:
    t_start = time.monotonic()
    if not args.skip_build:
        build_images(args, figures)

    compose_yaml = load_yaml((ROOT / "compose.yaml").read_text())
    ports = Ports(router=free_port(), serial=free_port(), tcp=free_port(), udp=free_port(), http=free_port(),
                  liveview=free_port())
    data_volume = None if args.fresh_capture else capture_cache_volume(figures)
    override = out / "compose.loopback.yaml"
    override.write_text(dump_yaml(host_network_override(compose_yaml, ports, data_volume)))
    env = {**os.environ, "FACEFIND_ZENOH_IMAGE": ROUTER_STANDIN, "FACEFIND_EVAL_EVERY": str(EVAL_EVERY)}
    compose = Compose(args.compose, [ROOT / "compose.yaml", override], env)
    compose("config", "-q")

    try:
        t_up = time.monotonic()
        # `up -d` returns once the one-shot services (secrets, capture) completed and the rest started.
        compose("up", "-d", "--no-build", timeout=300 if figures.get("capture_cached") else 1500)
        figures["compose_up_s"] = round(time.monotonic() - t_up, 1)
        log(f"compose up -d returned in {figures['compose_up_s']} s (router on 127.0.0.1:{ports.router})")

        def good_eval():
            evals = evaluations(compose.logs("evaluator"))
            return next((e for e in evals if e[1] >= SUCCESS), None)

        first = wait_for(f"an evaluation with success >= {SUCCESS}", args.eval_deadline_s, good_eval, every_s=5)
        figures["first_good_eval_s"] = round(time.monotonic() - t_up, 1)
        figures["first_good_eval"] = {"iteration": first[0], "success": first[1]}
        log(f"evaluation at iteration {first[0]}: success {first[1]} ({figures['first_good_eval_s']} s after up)")

        mount = Path(sh("docker", "volume", "inspect", "-f", "{{.Mountpoint}}", f"{PROJECT}_runs").stdout.strip())
        figures["checkpoint"] = "periodic"
        next_ask = [0.0]

        def checkpoint_or_ask():
            """The periodic checkpoint may be minutes away (every 5000 updates): ask, as an operator can."""
            found = checkpoint_file(mount)
            if found is None and time.monotonic() >= next_ask[0]:
                compose("exec", "-T", "learner", "python", "-c", REQUEST_CHECKPOINT.format(port=ports.router))
                figures["checkpoint"], next_ask[0] = "requested", time.monotonic() + 15
            return found

        ckpt = wait_for("a learner checkpoint in the runs volume", args.checkpoint_deadline_s, checkpoint_or_ask,
                        every_s=2)
        log(f"checkpoint ({figures['checkpoint']}) present: {ckpt.relative_to(mount)}")

        learner = compose.container("learner")
        restarts0 = int(inspect(learner, "{{.RestartCount}}"))
        before = learner_updates(compose.logs("learner"))
        resumed0 = compose.logs("learner").count("resumed")
        pid = int(inspect(learner, "{{.State.Pid}}"))
        t_kill, killed_at = time.monotonic(), datetime.now(UTC).isoformat(timespec="milliseconds")
        os.kill(pid, signal.SIGKILL)  # a crash: `docker kill` would be a manual stop, never restarted
        log(f"SIGKILL to the learner's main process (host pid {pid}); updates before: {before[-1:] or '?'}")

        def restarted():
            running = inspect(learner, "{{.State.Running}}") == "true"
            return running and int(inspect(learner, "{{.RestartCount}}")) > restarts0

        wait_for("the restart policy to restart the learner", 60, restarted, every_s=0.5)
        figures["learner_restart_s"] = round(time.monotonic() - t_kill, 1)

        def resumed_line():
            lines = [x for x in compose.logs("learner").splitlines() if "resumed" in x]
            return lines[resumed0] if len(lines) > resumed0 else None

        line = wait_for("the restarted learner's 'resumed ... at update N'", 120, resumed_line, every_s=1)
        figures["learner_resumed_s"] = round(time.monotonic() - t_kill, 1)
        resumed_at = int(re.search(r"at update (\d+)", line).group(1))
        if resumed_at <= 0:
            raise Failed(f"the learner resumed at update {resumed_at}: {line}")
        figures["learner_resumed_at_update"] = resumed_at
        if before:  # the last progress line before the kill (up to 30 s old): a lower bound of the updates lost
            figures["updates_in_last_progress_line"] = before[-1]
        log(f"learner restarted in {figures['learner_restart_s']} s; '{line.strip()}' after "
            f"{figures['learner_resumed_s']} s")

        def learning_on():
            """An update count past the resume point, logged after the kill: a learner progress line or an
            evaluation's iteration."""
            after = [u for u in learner_updates(compose.logs("learner", killed_at)) if u > resumed_at]
            evals = evaluations(compose.logs("evaluator", killed_at))
            after += [i for i, _ in evals if i is not None and i > resumed_at]
            return max(after) if after else None

        figures["updates_after_resume"] = wait_for("learning past the resume point", args.resume_deadline_s,
                                                   learning_on, every_s=5)
        figures["learning_on_s"] = round(time.monotonic() - t_kill, 1)
        log(f"learning goes on: update {figures['updates_after_resume']} ({figures['learning_on_s']} s after the kill)")

        compose("stop", "-t", "30", "recorder", timeout=90)
        read_recording(mount, figures)
    finally:
        for service in compose_yaml["services"]:
            (out / f"{service}.log").write_text(compose.logs(service))
        t_down = time.monotonic()
        compose("down", "-v", "-t", "20", timeout=240, check=False)
        figures["compose_down_s"] = round(time.monotonic() - t_down, 1)
        figures["total_s"] = round(time.monotonic() - t_start, 1)
        log(f"compose down -v in {figures['compose_down_s']} s; total {figures['total_s']} s")


def preflight(compose: str) -> str | None:
    if shutil.which("docker") is None:
        return "docker CLI not installed"
    if not Path(compose).exists() and shutil.which(compose) is None:
        return f"Compose v2 not found at {compose} (make compose-test installs compose-go)"
    if subprocess.run(["docker", "info"], capture_output=True, timeout=30).returncode != 0:
        return "no Docker engine answers (start dockerd as root: dockerd --iptables=false --ip6tables=false)"
    if shutil.which("debootstrap") is None:
        return "debootstrap not installed (apt-get install debootstrap)"
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tests/compose_real/run.py", description=__doc__.splitlines()[0])
    default_compose = os.environ.get("COMPOSE", str(ROOT / ".venv-compose" / "bin" / "docker-compose"))
    p.add_argument("--compose", default=default_compose, help="Compose v2 binary (default: $COMPOSE)")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "compose-test")
    p.add_argument("--eval-deadline-s", type=float, default=540)
    p.add_argument("--checkpoint-deadline-s", type=float, default=60)
    p.add_argument("--resume-deadline-s", type=float, default=240)
    p.add_argument("--skip-build", action="store_true", help="use the images already built")
    p.add_argument("--fresh-capture", action="store_true",
                   help="capture into a new data volume instead of the one kept between runs")
    args = p.parse_args(argv)
    missing = preflight(args.compose)
    if missing:
        print(f"compose-test: cannot run: {missing}", flush=True)
        return 3
    args.out.mkdir(parents=True, exist_ok=True)
    figures: dict = {"load_average_start": os.getloadavg()[0]}
    # A Ctrl-C or SIGTERM unwinds through run()'s finally: compose down -v.
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        run(args, figures, args.out)
        ok = True
    except (Failed, subprocess.TimeoutExpired) as e:
        print(f"compose-test: FAILED: {e}", flush=True)
        ok = False
    figures["load_average_end"] = os.getloadavg()[0]
    figures["passed"] = ok
    (args.out / "summary.json").write_text(json.dumps(figures, indent=2))
    print(json.dumps(figures), flush=True)
    if not ok:
        print(f"compose-test: logs in {args.out}", flush=True)
    else:
        print("compose-test: PASSED", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
