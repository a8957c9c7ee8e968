"""Authentication and access control on the bus (issue 13), against a real zenoh router on 127.0.0.1.

A rogue process without credentials cannot connect; with the actor's credentials its weights, control and
find requests stop at the router, and no receiver's weights run changes. "Did not arrive" is shown by a
sentinel: after the refused message the rogue puts an allowed one on the same link at the same priority,
which the receiver gets in order (Zenoh keeps per-link, per-priority order), so no test sleeps and hopes.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import zenoh
from netutil import free_port, wait_until

from facefind_common import cli
from facefind_common.transport import auth, bus, wire

pytestmark = pytest.mark.timeout(60)


def tiny_weights(version: int, run: str) -> wire.Weights:
    return wire.Weights.from_state_dict({"w": torch.full((4,), float(version))}, version=version, run=run)


@pytest.fixture
def secrets_dir(tmp_path, monkeypatch) -> Path:
    folder = tmp_path / "secrets"
    auth.init_secrets(folder)
    monkeypatch.setenv(auth.ENV, str(folder))
    return folder


@pytest.fixture
def router(secrets_dir) -> str:
    """An authenticated router (the router.json5 that `facefind up` and Compose use); its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session("router", listen=[endpoint], config_file=str(secrets_dir / "router.json5")):
        yield endpoint


def client(endpoint: str, role: str | None, **kw) -> zenoh.Session:
    return bus.open_session("client", connect=[endpoint], role=role, connect_timeout_s=kw.pop("timeout", 5), **kw)


def test_secrets_init_writes_private_files_and_keeps_credentials(tmp_path):
    folder = tmp_path / "s"
    assert cli.main(["secrets", "init", str(folder)]) == 0
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    files = sorted(p.name for p in folder.iterdir())
    assert files == sorted([*(f"{r}.json" for r in auth.ROLES), "users.txt", "router.json5"])
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in folder.iterdir())
    creds = {r: json.loads((folder / f"{r}.json").read_text()) for r in auth.ROLES}
    assert {c["user"] for c in creds.values()} == set(auth.ROLES)
    assert len({c["password"] for c in creds.values()}) == len(auth.ROLES)  # one secret per identity
    users = (folder / "users.txt").read_text().splitlines()
    assert sorted(users) == sorted(f"{c['user']}:{c['password']}" for c in creds.values())
    config = json.loads((folder / "router.json5").read_text())
    assert "listen" not in config  # the router's --listen decides
    assert config["transport"]["auth"]["usrpwd"]["dictionary_file"] == str((folder / "users.txt").resolve())
    assert config["access_control"]["enabled"] and config["access_control"]["default_permission"] == "deny"
    assert cli.main(["secrets", "init", str(folder)]) == 0  # idempotent: the same credentials
    assert json.loads((folder / "actor.json").read_text()) == creds["actor"]
    assert cli.main(["secrets", "init", str(folder), "--force"]) == 0
    assert json.loads((folder / "actor.json").read_text())["password"] != creds["actor"]["password"]
    assert auth.client_settings("actor", folder)["transport/auth/usrpwd/user"] == "actor"
    (folder / "actor.json").write_text("{}")
    with pytest.raises(auth.SecretsError, match="secrets init"):
        auth.client_settings("actor", folder)


def test_no_secrets_configured_means_no_auth_settings(monkeypatch):
    monkeypatch.delenv(auth.ENV, raising=False)
    assert auth.client_settings("learner") == {}
    monkeypatch.setenv(auth.ENV, "")  # `facefind up --no-auth` hands its children an empty value
    assert auth.client_settings("learner") == {}
    with pytest.raises(ValueError, match="role"):
        auth.client_settings("rogue")


def test_a_client_without_credentials_or_with_a_wrong_password_cannot_connect(router, secrets_dir, tmp_path):
    with pytest.raises(zenoh.ZError):
        client(router, None, timeout=1)
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    (wrong / "actor.json").write_text(json.dumps({"user": "actor", "password": "guessed"}))
    with pytest.raises(zenoh.ZError):
        client(router, None, timeout=1, extra=auth.client_settings("actor", wrong))
    with client(router, "actor"):  # the real one does
        pass


def test_a_rogue_with_actor_credentials_cannot_steer_anything(router):
    """Legit learner, actor, bridge and operator sessions on the authenticated router; a rogue logged in as
    an actor publishes weights, control, a find request, a weights/latest answer and the bridge's
    transitions: each is dropped by the router, while the same messages from their rightful roles pass.
    No learner liveliness token here, so the receivers' own run check stays out of it: this is the router."""
    learner, actor, bridge, operator, rogue = (client(router, r) for r in
                                               ("learner", "actor", "bridge", "operator", "actor"))
    try:
        actor_weights = bus.WeightsSubscriber(actor, "ptz")
        bridge_weights = bus.WeightsSubscriber(bridge, "ptz")
        control = bus.Inbox(actor, bus.control_key("ptz"), expect=wire.Control)
        transitions = bus.Inbox(learner, bus.transitions_key("ptz"))
        seen_stats = [bus.Inbox(s, bus.stats_key("ptz")) for s in (actor, bridge)]  # the sentinels' receivers
        find_queries = bridge.declare_queryable("facefind/ptz/bridge/find", zenoh.handlers.Callback(
            lambda q: q.reply("facefind/ptz/bridge/find", b"found"), indirect=False))
        publisher = bus.WeightsPublisher(learner, "ptz")
        # Weights are DROP, latest-only: a put before the router knows a subscriber reaches nobody, so the
        # learner puts version 1 again until both receivers hold it (bounded).
        pending = {"actor": actor_weights, "bridge": bridge_weights}

        def first_weights_arrived() -> bool:
            publisher.publish(tiny_weights(1, "legit.0"))
            for name, sub in list(pending.items()):
                if sub.poll() is not None or sub.current is not None:
                    del pending[name]
            return not pending
        wait_until(first_weights_arrived, 10, "the actor's and the bridge's first weights")

        def sentinel(priority: zenoh.Priority, n: int) -> None:
            """The rogue's own stats (allowed) on the same links and priority: once the actor and the bridge
            have it, everything the rogue sent before it has been delivered to them or dropped."""
            rogue.put(bus.stats_key("ptz", "actor-rogue"), wire.Stats(component="actor-rogue", values={"n": n})
                      .encode(), priority=priority, congestion_control=zenoh.CongestionControl.BLOCK)
            pending = set(range(len(seen_stats)))

            def arrived() -> bool:
                pending.difference_update(i for i in list(pending)
                                          if any(m.values.get("n") == n for m in seen_stats[i].drain()))
                return not pending
            wait_until(arrived, 10, f"sentinel {n}")

        # The rogue's client sees the subscribers (matching), so its puts do leave it: the router drops them.
        keys = {"weights": bus.weights_key("ptz"), "control": bus.control_key("ptz"),
                "transitions": bus.transitions_key("ptz", "bridge")}
        rogue_pubs = {kind: bus.declare_publisher(rogue, key) for kind, key in keys.items()}
        assert all(bus.wait_for_subscribers(p, 10) for p in rogue_pubs.values())
        rogue_pubs["weights"].put(tiny_weights(10**6, "rogue").encode())
        sentinel(bus.QOS["weights"].priority, 1)
        rogue_pubs["control"].put(wire.Control(command="stop").encode())
        sentinel(bus.QOS["control"].priority, 2)
        rogue_pubs["transitions"].put(b"made-up experience")  # an actor posing as the bridge
        sentinel(bus.QOS["transitions"].priority, 3)
        assert actor_weights.poll() is None and bridge_weights.poll() is None
        assert control.drain() == [] and transitions.qsize() == 0

        rogue_answer = rogue.declare_queryable(bus.weights_latest_key("ptz"), zenoh.handlers.Callback(
            lambda q: q.reply(bus.weights_latest_key("ptz"), tiny_weights(10**6, "rogue").encode()), indirect=False))
        find = rogue.declare_querier("facefind/ptz/bridge/find", timeout=1.0)
        wait_until(lambda: find.matching_status.matching, 10, "the rogue's querier seeing the bridge's queryable")
        assert [r.ok for r in find.get() if r.ok is not None] == []  # sent, and refused at the router
        find.undeclare()
        fetched = bus.fetch_latest_weights(actor, "ptz", timeout=2.0)
        assert fetched is not None and fetched.run == "legit.0"
        assert actor_weights.offer(fetched) is None  # nothing newer than what it has

        # The rightful roles still get through the same router.
        operator_find = [r.ok.payload.to_bytes() for r in operator.get("facefind/ptz/bridge/find", timeout=5.0)
                         if r.ok is not None]
        assert operator_find == [b"found"]
        operator.put(bus.control_key("ptz"), wire.Control(command="checkpoint").encode())
        assert control.get(timeout=10).command == "checkpoint"
        actor.put(bus.transitions_key("ptz", "actor-0"), b"experience")
        assert transitions.get_raw(timeout=10)[0] == bus.transitions_key("ptz", "actor-0")
        publisher.publish(tiny_weights(2, "legit.0"))
        wait_until(lambda: actor_weights.poll() is not None, 10, "the actor's next weights")
        wait_until(lambda: bridge_weights.poll() is not None, 10, "the bridge's next weights")
        for sub in (actor_weights, bridge_weights):
            assert (sub.current.run, sub.current.version) == ("legit.0", 2)
        rogue_answer.undeclare()
        for p in rogue_pubs.values():
            p.undeclare()
        find_queries.undeclare()
        for x in (publisher, actor_weights, bridge_weights, control, transitions, *seen_stats):
            x.close()
    finally:
        for s in (rogue, operator, bridge, actor, learner):
            s.close()


def test_router_command_reads_the_config_file_and_alive_logs_in_as_operator(secrets_dir, tmp_path):
    """`python -m services.router -c router.json5` (what up runs, and the Compose stand-in behind
    zenohd's flags) enforces the file's auth; `facefind alive` (Compose healthchecks) logs in as operator."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    missing = subprocess.run([sys.executable, "-m", "services.router", "--listen", endpoint,
                              "-c", str(tmp_path / "nope.json5")], capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "no such file" in missing.stderr
    router = subprocess.Popen([sys.executable, "-m", "services.router", "--listen", endpoint,
                               "-c", str(secrets_dir / "router.json5")], stdout=subprocess.PIPE, text=True)
    try:
        assert "with auth and access control" in router.stdout.readline()
        with pytest.raises(zenoh.ZError):
            client(endpoint, None, timeout=1)
        with client(endpoint, "learner") as learner:
            token = bus.declare_alive(learner, "ptz", "learner")
            assert cli.main(["alive", "learner", "--connect", endpoint]) == 0
            token.undeclare()
    finally:
        router.terminate()
        router.wait(10)


def test_receivers_follow_their_learner_run_until_it_restarts():
    """Defence in depth (no router auth here): weights of another run are refused and counted while the
    learner the receiver follows is alive; after that learner's token leaves, a new incarnation's run is
    taken."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session("router", listen=[endpoint]), client(endpoint, None) as actor, \
            client(endpoint, None) as rogue:
        counter = wire.DecodeCounter()
        with bus.WeightsSubscriber(actor, "ptz", counter=counter) as weights:
            learner = client(endpoint, None)
            token = bus.declare_alive(learner, "ptz", "learner")
            wait_until(lambda: weights._learner_seen, 10, "the learner's liveliness")
            assert weights.offer(tiny_weights(5, "run.0")) is not None
            assert weights.offer(tiny_weights(10**6, "rogue")) is None  # learner alive: not a restart
            assert weights.refused_runs == 1 and counter.rejected["weights_run"] == 1
            rogue_token = bus.declare_alive(rogue, "ptz", "learner")  # a second token does not fake a restart
            assert weights.offer(tiny_weights(1, "rogue.2")) is None
            assert weights.offer(tiny_weights(6, "run.0")) is not None  # its own run goes on
            token.undeclare()
            learner.close()  # the restart: this incarnation's token leaves
            rogue_token.undeclare()
            wait_until(lambda: weights._learner_leaves > 0, 10, "the learner's token leaving")
            assert weights.offer(tiny_weights(7, "run.1")).run == "run.1"
            assert weights.offer(tiny_weights(10**6, "rogue")) is None  # and it follows the new one
            assert counter.snapshot()["wire/rejected/weights_run"] == 3


def test_mutual_tls_connects_with_a_certificate_and_refuses_a_client_without(tmp_path, monkeypatch):
    folder = tmp_path / "tls"
    assert cli.main(["secrets", "init", str(folder), "--tls"]) == 0
    certificates = [f"{r}.{x}" for r in ("ca", "router", *auth.ROLES) for x in ("pem", "key")]
    for name in certificates:
        assert stat.S_IMODE((folder / name).stat().st_mode) == 0o600, name
    monkeypatch.setenv(auth.ENV, str(folder))
    endpoint = f"tls/127.0.0.1:{free_port()}"
    with bus.open_session("router", listen=[endpoint], config_file=str(folder / "router.json5")):
        no_cert = {k: v for k, v in auth.client_settings("actor").items()
                   if not k.startswith(("transport/link/tls/connect_", "transport/link/tls/enable_mtls"))}
        with pytest.raises(zenoh.ZError):
            client(endpoint, None, timeout=1, extra=no_cert)  # right password, no client certificate
        # An actor machine gets only its own files (docs/security.md, multi-host): actor.json, actor.pem/key, ca.pem.
        actor_host = tmp_path / "actor-host"
        actor_host.mkdir(mode=0o700)
        for name in ("actor.json", "actor.pem", "actor.key", "ca.pem"):
            (actor_host / name).write_bytes((folder / name).read_bytes())
        with client(endpoint, "learner") as learner, \
                client(endpoint, None, extra=auth.client_settings("actor", actor_host)) as actor, \
                bus.WeightsSubscriber(actor, "ptz") as weights:
            publisher = bus.WeightsPublisher(learner, "ptz")
            # A put leaves the learner only once it knows the actor's subscriber (declarations cross the router).
            assert publisher.wait_for_subscribers(10), "the learner never saw the actor's subscriber"
            publisher.publish(tiny_weights(3, "tls.0"))
            wait_until(lambda: weights.poll() is not None, 10, "weights over mutual TLS")
            assert weights.current.run == "tls.0"
            publisher.close()


def test_meshed_routers_carry_each_role_and_keep_its_rules(tmp_path, monkeypatch):
    """Two routers on `secrets init --tls`'s router.json5, B connecting to A (docs/multihost.md): weights go
    from the learner on A to an actor on B and experience back, across the router link; a rogue with the
    actor's credentials on B still cannot publish weights (B's router drops them: an operator on A gets the
    rogue's allowed sentinel, sent after them at the same priority, and no weights)."""
    folder = tmp_path / "tls"
    assert cli.main(["secrets", "init", str(folder), "--tls"]) == 0
    monkeypatch.setenv(auth.ENV, str(folder))
    at_a, at_b = (f"tls/127.0.0.1:{free_port()}" for _ in range(2))
    config = str(folder / "router.json5")
    with bus.open_session("router", listen=[at_a], config_file=config), \
            bus.open_session("router", listen=[at_b], connect=[at_a], config_file=config), \
            client(at_a, "learner") as learner, client(at_a, "operator") as operator, \
            client(at_b, "actor") as actor, client(at_b, "actor") as rogue:
        transitions = bus.Inbox(learner, bus.transitions_key("ptz"))
        seen_weights, seen_stats = (bus.Inbox(operator, key) for key in (bus.weights_key("ptz"), bus.stats_key("ptz")))
        weights = bus.WeightsSubscriber(actor, "ptz")
        publisher = bus.WeightsPublisher(learner, "ptz")
        assert publisher.wait_for_subscribers(10), "the learner never saw the actor's subscriber across the mesh"

        def arrived() -> bool:
            publisher.publish(tiny_weights(1, "mesh.0"))  # DROP, latest-only: again until it is there (bounded)
            return weights.poll() is not None
        wait_until(arrived, 10, "weights from A on B")
        experience = bus.declare_publisher(actor, bus.transitions_key("ptz", "actor-b"))
        assert bus.wait_for_subscribers(experience, 10)
        experience.put(b"experience")
        assert transitions.get_raw(timeout=10)[0] == bus.transitions_key("ptz", "actor-b")
        while seen_weights.get_raw(timeout=0) is not None:  # the learner's own weights, seen by the operator
            pass
        rogue_weights = bus.declare_publisher(rogue, bus.weights_key("ptz"))
        assert bus.wait_for_subscribers(rogue_weights, 10)
        rogue_weights.put(tiny_weights(10**6, "rogue").encode())
        rogue.put(bus.stats_key("ptz", "actor-rogue"), wire.Stats(component="actor-rogue", values={"n": 1}).encode(),
                  priority=bus.QOS["weights"].priority, congestion_control=zenoh.CongestionControl.BLOCK)
        sentinel = seen_stats.get(timeout=10)
        assert sentinel is not None and sentinel.component == "actor-rogue"
        assert seen_weights.qsize() == 0, "the rogue's weights crossed the mesh"
        for x in (rogue_weights, experience):
            x.undeclare()
        for x in (publisher, weights, transitions, seen_weights, seen_stats):
            x.close()


@pytest.mark.timeout(200)
def test_authenticated_up_learns_to_a_first_evaluation(tmp_path, small_ptz_capture):
    """`facefind up` writes RUN/secrets and its router requires them (a client without is refused), and the
    system learns as before: watched as the operator, the learner updates on the actor's transitions, the
    actor follows the learner's run, and an evaluation of learned weights (iteration >= 100) comes in."""
    run_dir = tmp_path / "run"
    port = free_port()
    cmd = [sys.executable, "-m", "facefind_common.cli", "up", "--rig", "ptz", "--env", "replay", "--actors", "1",
           "--dataset", str(small_ptz_capture), "--port", str(port), "--run-dir", str(run_dir),
           "--time-budget", "150", "--no-bridge", "--no-record",
           "--set", "learning_starts=200", "--set", "torch_threads=1", "--eval-every", "100"]
    env = {k: v for k, v in os.environ.items() if k != auth.ENV}
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        router_log = run_dir / "logs" / "router.log"
        wait_until(lambda: proc.poll() is not None or (router_log.exists() and "with auth" in router_log.read_text()),
                   60, "the authenticated router")
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        assert stat.S_IMODE((run_dir / "secrets").stat().st_mode) == 0o700
        with pytest.raises(zenoh.ZError):
            bus.open_session("client", connect=[endpoint], connect_timeout_s=1)
        operator = auth.client_settings("operator", run_dir / "secrets")
        with bus.open_session("client", connect=[endpoint], extra=operator) as session, \
                bus.Inbox(session, bus.stats_key("ptz"), expect=wire.Stats) as stats, \
                bus.Inbox(session, bus.eval_key("ptz"), expect=wire.EvalResult) as evals:
            latest: dict[str, dict] = {}
            learned: list[wire.EvalResult] = []

            def learning() -> bool:
                assert proc.poll() is None, "facefind up exited early"
                for m in stats.drain():
                    latest[m.component] = m.values
                learned.extend(e for e in evals.drain() if e.iteration >= 100)
                learner, actor = latest.get("learner", {}), latest.get("actor-0", {})
                return (bool(learned) and learner.get("updates", 0) >= 100 and actor.get("weights_version", 0) >= 100
                        and actor.get("weights_run") == learner.get("run"))
            wait_until(learning, 140, "learner updates, the actor on its weights and an evaluation at >= 100")
            assert latest["actor-0"].get("wire/rejected/weights_run", 0) == 0
        proc.terminate()
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
