"""The Zenoh bus on loopback: a router and client sessions, each test on its own free port.

Waits are on conditions with deadlines, never sleeps that hope.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh

from facefind_common.transport import bus
from facefind_common.transport.wire import Control, DecodeCounter, Transitions, Weights
from facefind_common.utils.net import free_port

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(60)



def wait_for(condition: Callable[[], bool], timeout: float = 5.0, interval: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(interval)
    return condition()


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def router(endpoint) -> Iterator[zenoh.Session]:
    with bus.open_session("router", listen=[endpoint]) as session:
        yield session


@pytest.fixture
def clients(router, endpoint) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    with bus.open_session("client", connect=[endpoint]) as a, bus.open_session("client", connect=[endpoint]) as b:
        yield a, b


def transitions(t: int = 20, seed: int = 0, actor: str = "a0") -> Transitions:
    rng = np.random.default_rng(seed)
    return Transitions(
        rig="arm", actor=actor, episode=seed, frames=rng.integers(0, 256, (t + 1, 84, 84), dtype=np.uint8),
        actions=rng.integers(0, 8, t, dtype=np.uint8), rewards=np.full(t, -0.05, np.float32),
        terminated=np.zeros(t, bool), truncated=np.zeros(t, bool), weights_version=np.zeros(t, np.int64),
    )


def tiny_weights(version: int, run: str = "run-1") -> Weights:
    torch.manual_seed(version)
    return Weights.from_state_dict(torch.nn.Linear(16, 8).state_dict(), version=version, run=run)


def publisher_matched(publisher: zenoh.Publisher) -> bool:
    return bus.wait_for_subscribers(publisher, 5)


# ---------------------------------------------------------------------------------------------------------
# Keys and config


def test_key_space():
    assert bus.transitions_key("arm", "actor-3") == "facefind/arm/transitions/actor-3"
    assert bus.transitions_key("ptz") == "facefind/ptz/transitions/*"
    assert bus.weights_key("arm") == "facefind/arm/weights"
    assert bus.weights_latest_key("arm") == "facefind/arm/weights/latest"
    assert bus.stats_key("arm", "learner") == "facefind/arm/stats/learner"
    assert bus.eval_key("ptz") == "facefind/ptz/eval"
    assert bus.episodes_key("arm", "a1") == "facefind/arm/episodes/a1"
    assert bus.alive_key("arm", "learner") == "facefind/arm/alive/learner"
    assert bus.control_key("arm") == "facefind/arm/control"
    assert bus.control_key("arm", "actor-1") == "facefind/arm/control/actor-1"
    assert bus.key_kind(bus.transitions_key("arm", "x")) == "transitions"
    assert zenoh.KeyExpr(bus.transitions_key("arm")).intersects(bus.transitions_key("arm", "a9"))
    for bad in (lambda: bus.transitions_key("drone"), lambda: bus.transitions_key("arm", "a/b"),
                lambda: bus.stats_key("arm", "**"), lambda: bus.weights_key("*"),
                lambda: bus.control_key("arm", "*"), lambda: bus.alive_key("arm", "$x")):
        with pytest.raises(ValueError):
            bad()


def test_keys_read_back_and_the_access_control_patterns_cover_them():
    from facefind_common.transport import auth, keys

    assert keys.split_key(bus.transitions_key("arm", "a0")) == ("arm", "transitions", "a0")
    assert keys.split_key(bus.eval_key("ptz")) == ("ptz", "eval", "")
    assert keys.split_key("facefind/bench/transitions/a0") is None and keys.split_key("other/arm/eval") is None
    assert keys.is_weights_key(bus.weights_key("ptz")) and not keys.is_weights_key(bus.weights_latest_key("ptz"))
    assert keys.find_key() == "facefind/ptz/bridge/find"
    # The ACL is generated from the same key space: each pattern selects the concrete keys of its kind.
    for pattern, key in ((f"{auth.TRANSITIONS}/*", bus.transitions_key("arm", "actor-0")),
                         (auth.WEIGHTS_LATEST, bus.weights_latest_key("ptz")), (auth.EVAL, bus.eval_key("arm")),
                         (auth.CONTROL[1], bus.control_key("ptz", "bridge")), (auth.FIND, keys.find_key()),
                         (f"{auth.ALIVE}/*", bus.alive_key("arm", "learner")), (auth.EVERYTHING, bus.stats_key("arm"))):
        assert zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key)), (pattern, key)


def test_every_key_kind_has_a_qos():
    keys = [bus.transitions_key("arm", "a"), bus.episodes_key("arm", "a"), bus.weights_key("arm"),
            bus.stats_key("arm", "c"), bus.eval_key("arm"), bus.control_key("arm")]
    assert {bus.key_kind(k) for k in keys} == set(bus.QOS)
    assert bus.QOS["transitions"].congestion_control == zenoh.CongestionControl.BLOCK
    assert bus.QOS["weights"].congestion_control == zenoh.CongestionControl.DROP


def test_session_config():
    config = bus.session_config("client", connect=["tcp/127.0.0.1:7447"], extra={"adminspace/enabled": False})
    assert config.get_json("mode") == '"client"'
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert config.get_json("connect/endpoints") == '["tcp/127.0.0.1:7447"]'
    assert config.get_json("transport/link/tx/lease") == str(bus.LEASE_MS)
    assert config.get_json("adminspace/enabled") == "false"
    assert bus.session_config("peer").get_json("listen/endpoints") == "[]"  # not the every-interface default
    for bad in (dict(mode="server"), dict(mode="router"), dict(mode="client")):
        with pytest.raises(ValueError):
            bus.session_config(**bad)


# ---------------------------------------------------------------------------------------------------------
# Pub/sub through the router


def test_transitions_arrive_byte_identical(clients):
    a, b = clients
    with bus.Inbox(b, bus.transitions_key("arm"), expect=Transitions) as inbox:
        publisher = bus.declare_publisher(a, bus.transitions_key("arm", "a0"))
        assert publisher.congestion_control == zenoh.CongestionControl.BLOCK
        assert publisher_matched(publisher)
        sent = [transitions(seed=i).encode() for i in range(5)]
        for payload in sent:
            publisher.put(payload)
        received = [inbox.get_raw(timeout=5) for _ in sent]
        assert [payload for _, payload in received] == sent  # in order, byte for byte
        assert {key for key, _ in received} == {"facefind/arm/transitions/a0"}
        publisher.put(sent[0])
        msg = inbox.get(timeout=5)
        assert isinstance(msg, Transitions) and np.array_equal(msg.frames, transitions(seed=0).frames)
        assert inbox.counter.accepted == 1


def test_inbox_counts_bad_payloads_and_skips_them(clients):
    a, b = clients
    with bus.Inbox(b, bus.transitions_key("arm"), expect=Transitions) as inbox:
        publisher = bus.declare_publisher(a, bus.transitions_key("arm", "a0"))
        assert publisher_matched(publisher)
        publisher.put(b"\x00garbage")
        publisher.put(Control(command="stop").encode())
        publisher.put(transitions(t=2).encode())
        msg = inbox.get(timeout=5)
        assert isinstance(msg, Transitions) and msg.n_steps == 2
        assert inbox.counter.snapshot() == {"wire/accepted": 1, "wire/rejected/not_msgpack": 1,
                                            "wire/rejected/unexpected_type": 1}


def test_full_inbox_drops_and_counts_and_never_blocks_the_link(clients):
    """A consumer that stops draining loses samples at its inbox, counted, while the link stays up: every
    sample sent is either received or counted, and the publisher's liveliness never flaps."""
    a, b = clients
    n, capacity = 200, 8
    with bus.Membership(b, "arm") as members, bus.Inbox(b, bus.transitions_key("arm"), capacity=capacity) as inbox:
        alive = bus.declare_alive(a, "arm", "a0")
        assert members.wait_until(lambda live: "a0" in live, 5)
        publisher = bus.declare_publisher(a, bus.transitions_key("arm", "a0"))
        assert publisher_matched(publisher)
        payload = transitions(seed=1).encode()
        for _ in range(n):
            publisher.put(payload)
        counted = lambda: inbox.qsize() + inbox.counter.rejected["inbox_full"]  # noqa: E731
        assert wait_for(lambda: counted() == n, 10), counted()
        assert inbox.qsize() == capacity and inbox.counter.rejected["inbox_full"] == n - capacity
        assert [e.joined for e in members.events if e.component == "a0"] == [True]
        alive.undeclare()


def test_control_reaches_rig_and_component_keys(clients):
    a, b = clients
    with bus.Inbox(b, bus.control_key("arm"), expect=Control) as everyone, \
            bus.Inbox(b, bus.control_key("arm", "learner"), expect=Control) as mine:
        for key, command in ((bus.control_key("arm"), "pause"), (bus.control_key("arm", "learner"), "checkpoint")):
            publisher = bus.declare_publisher(a, key)
            assert publisher.priority == zenoh.Priority.INTERACTIVE_HIGH
            assert publisher_matched(publisher)
            publisher.put(Control(command=command).encode())
        assert everyone.get(timeout=5).command == "pause"
        assert mine.get(timeout=5).command == "checkpoint"
        assert everyone.get(timeout=0.2) is None and mine.get(timeout=0.2) is None


# ---------------------------------------------------------------------------------------------------------
# Weights


def test_latest_weights_queryable(clients):
    a, b = clients
    assert bus.fetch_latest_weights(b, "arm", timeout=1) is None  # nobody serves weights yet
    with bus.WeightsPublisher(a, "arm") as publisher:
        assert bus.fetch_latest_weights(b, "arm", timeout=1) is None  # a learner that has not published
        for version in (1, 2, 3):
            publisher.publish(tiny_weights(version))
        latest = bus.fetch_latest_weights(b, "arm", timeout=5)
        assert latest is not None and latest.version == 3 and latest.run == "run-1"
        assert latest.tensors == tiny_weights(3).tensors
        assert bus.fetch_latest_weights(b, "ptz", timeout=1) is None  # rigs do not mix


def test_weights_subscriber_keeps_only_the_newest(clients):
    """After a burst the RingChannel(1) holds one message: the newest delivered. A sentinel sent after the
    burst on the same priority marks the moment b's receive thread has handled every weights sample."""
    a, b = clients
    with bus.WeightsSubscriber(b, "arm") as subscriber, bus.Inbox(b, bus.weights_key("arm")) as witness, \
            bus.Inbox(b, "facefind/test/sentinel") as sentinel:
        publisher = bus.WeightsPublisher(a, "arm")
        mark = a.declare_publisher("facefind/test/sentinel", priority=bus.QOS["weights"].priority)
        assert publisher_matched(publisher._publisher) and publisher_matched(mark)
        for version in range(1, 21):
            publisher.publish(tiny_weights(version))
        mark.put(b"done")
        assert sentinel.get_raw(timeout=5) is not None
        delivered = [w.version for w in witness.drain()]
        assert len(delivered) > 1 and delivered == sorted(delivered)
        newest = subscriber.poll()
        assert newest is not None and newest.version == delivered[-1]
        assert subscriber.poll() is None  # nothing older was queued behind it
        publisher.publish(tiny_weights(5))  # an older version of the same run is ignored
        mark.put(b"done")
        assert sentinel.get_raw(timeout=5) is not None
        assert subscriber.poll() is None and subscriber.current.version == newest.version
        publisher.publish(tiny_weights(1, run="run-2"))  # a restarted learner wins
        mark.put(b"done")
        assert sentinel.get_raw(timeout=5) is not None
        assert subscriber.poll().run == "run-2"
        publisher.close()


# ---------------------------------------------------------------------------------------------------------
# Liveliness


def test_membership_join_history_and_leave(router, endpoint):
    events = []
    with bus.open_session("client", connect=[endpoint]) as early:
        token = bus.declare_alive(early, "arm", "learner")  # dropping a token undeclares it: keep it
        with bus.open_session("client", connect=[endpoint]) as watcher, \
                bus.Membership(watcher, "arm", on_change=events.append) as members:
            assert members.wait_until(lambda live: live == {"learner"}, 5)  # history: present before us
            actor = bus.open_session("client", connect=[endpoint])
            tokens = [bus.declare_alive(actor, "arm", "actor-0"),
                      bus.declare_alive(actor, "ptz", "actor-0")]  # another rig: not a member of arm
            assert members.wait_until(lambda live: live == {"learner", "actor-0"}, 5)
            closed_at = time.time()
            actor.close()
            assert members.wait_until(lambda live: live == {"learner"}, 5)
            leave = [e for e in members.events if e.component == "actor-0" and not e.joined]
            assert len(leave) == 1 and leave[0].time >= closed_at
            assert [(e.component, e.joined) for e in events] == [
                ("learner", True), ("actor-0", True), ("actor-0", False)]
            assert set(members.live) == {"learner"}
            del tokens
        token.undeclare()


_ACTOR = textwrap.dedent("""
    import sys, time
    from facefind_common.transport import bus
    session = bus.open_session("client", connect=[sys.argv[1]])
    token = bus.declare_alive(session, "arm", "actor-7")
    print("ready", flush=True)
    while True:
        time.sleep(1)
""")


def _spawn_actor(endpoint: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", _ACTOR, endpoint], stdout=subprocess.PIPE, text=True,
                            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.stdout.readline().strip() == "ready"
    return proc


@pytest.mark.parametrize("sig, within", [(signal.SIGKILL, 1.0), (signal.SIGSTOP, bus.LEASE_MS / 1000 + 2.0)],
                         ids=["SIGKILL", "SIGSTOP"])
def test_membership_notices_a_killed_or_hung_process(router, endpoint, sig, within):
    """SIGKILL: the kernel closes the socket, noticed at once. SIGSTOP (hung, or unplugged): noticed when the
    lease the stopped process announced runs out."""
    with bus.open_session("client", connect=[endpoint]) as watcher, bus.Membership(watcher, "arm") as members:
        proc = _spawn_actor(endpoint)
        try:
            assert members.wait_until(lambda live: "actor-7" in live, 10)
            t0 = time.time()
            os.kill(proc.pid, sig)
            assert members.wait_until(lambda live: "actor-7" not in live, within + 5)
            noticed = next(e.time for e in members.events if not e.joined) - t0
            print(f"\n{signal.Signals(sig).name}: leave noticed after {noticed:.2f} s")
            assert noticed < within
        finally:
            proc.kill()
            proc.wait(10)


# ---------------------------------------------------------------------------------------------------------
# Process hygiene


def test_a_process_using_every_helper_exits_without_closing(endpoint, router):
    """Python callables as handlers (indirect=True) leave a non-daemon thread that hangs exit unless the
    session is closed; the helpers here must not."""
    script = textwrap.dedent("""
        import sys
        from facefind_common.transport import bus, wire
        s = bus.open_session("client", connect=[sys.argv[1]])
        inbox = bus.Inbox(s, bus.transitions_key("arm"))
        members = bus.Membership(s, "arm")
        token = bus.declare_alive(s, "arm", "x")
        pub = bus.WeightsPublisher(s, "arm")
        sub = bus.WeightsSubscriber(s, "arm")
        print("declared", flush=True)
    """)
    proc = subprocess.run([sys.executable, "-c", script, endpoint], capture_output=True, text=True, timeout=30,
                          cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == 0 and "declared" in proc.stdout, proc.stderr


def test_router_cli(endpoint):
    proc = subprocess.Popen([sys.executable, "-m", "services.router", "--listen", endpoint],
                            stdout=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert "router listening" in proc.stdout.readline()
        with bus.open_session("client", connect=[endpoint]) as a, \
                bus.open_session("client", connect=[endpoint]) as b, bus.Inbox(b, bus.eval_key("arm")) as inbox:
            publisher = bus.declare_publisher(a, bus.eval_key("arm"))
            assert publisher_matched(publisher)
            publisher.put(b"through the router")
            assert inbox.get_raw(timeout=5)[1] == b"through the router"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        proc.kill()
        proc.wait(10)


def test_client_waits_for_a_late_router(endpoint):
    started = threading.Event()

    def late_router():
        time.sleep(0.3)  # the scenario under test is a router that comes up late, not a wait for a result
        with bus.open_session("router", listen=[endpoint]):
            started.set()
            done.wait(10)

    done = threading.Event()
    thread = threading.Thread(target=late_router)
    thread.start()
    try:
        with bus.open_session("client", connect=[endpoint], connect_timeout_s=5) as client:
            assert len(client.info.routers_zid()) == 1
    finally:
        done.set()
        thread.join(10)


def test_clients_reconnect_to_a_restarted_router(endpoint):
    router = bus.open_session("router", listen=[endpoint])
    with bus.open_session("client", connect=[endpoint]) as a, bus.open_session("client", connect=[endpoint]) as b, \
            bus.Inbox(b, bus.eval_key("arm")) as inbox:
        publisher = bus.declare_publisher(a, bus.eval_key("arm"))
        assert not bus.wait_for_subscribers(bus.declare_publisher(a, bus.eval_key("ptz")), 0.1)
        try:
            assert publisher_matched(publisher)
        finally:
            router.close()
        assert wait_for(lambda: not publisher.matching_status.matching, 5)
        with bus.open_session("router", listen=[endpoint]):
            assert bus.wait_for_subscribers(publisher, 10)
            publisher.put(b"after the restart")
            assert inbox.get_raw(timeout=5)[1] == b"after the restart"


def test_a_client_without_router_fails_fast():
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        bus.open_session("client", connect=[f"tcp/127.0.0.1:{free_port()}"], connect_timeout_s=0.5)
    assert time.monotonic() - t0 < 5


def test_decode_counter_is_shared_between_helpers(clients):
    a, b = clients
    counter = DecodeCounter()
    with bus.WeightsSubscriber(b, "arm", counter=counter) as subscriber, \
            bus.Inbox(b, "facefind/test/sentinel") as sentinel:
        publisher = bus.declare_publisher(a, bus.weights_key("arm"))
        mark = a.declare_publisher("facefind/test/sentinel", priority=bus.QOS["weights"].priority)
        assert publisher_matched(publisher) and publisher_matched(mark)
        publisher.put(b"not weights")
        mark.put(b"done")
        assert sentinel.get_raw(timeout=5) is not None
        assert subscriber.poll() is None
        assert counter.rejected["not_msgpack"] == 1
