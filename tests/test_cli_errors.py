"""Every bad command line gets one clear line on stderr and exit status 2, before any session, camera or long
computation (issue 18). Most rows run in-process (cli.main, catching SystemExit); a few run as subprocesses
to check what a user sees from `python -m ...`, banners included."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from synthetic import centred_at, make_capture, small_ptz_grid

from facefind_common import cli
from facefind_common.utils import cliargs

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bad")
    capture = make_capture(d / "good.mcap", small_ptz_grid(), centred_at((1, 1), scale=1.0))
    cut = d / "cut-capture.mcap"
    cut.write_bytes(capture.read_bytes()[: capture.stat().st_size // 2])
    header_cut = d / "cut-header.mcap"
    header_cut.write_bytes(capture.read_bytes()[:12])  # the magic and 4 bytes of the header record
    junk = d / "JUNK.mcap"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    text = d / "README.md"
    text.write_text("# facefind\nnot a recording\n")
    junk_run = d / "junk-run"
    junk_run.mkdir()
    (junk_run / "recording-0000.mcap").write_bytes(junk.read_bytes())
    return {"capture": capture, "cut": cut, "header_cut": header_cut, "junk": junk, "text": text,
            "missing": d / "no-such-run", "junk_run": junk_run}


def run_main(argv: list[str], capsys) -> tuple[int, str]:
    try:
        rc = cli.main(argv)
    except SystemExit as e:
        rc = e.code
    return rc, capsys.readouterr().err


# (argv with {placeholders} for the files fixture, text the one line must contain)
ROWS = [
    (["capture", "--rig", "ptz", "--persons", "99"], "--persons"),
    (["capture", "--rig", "ptz", "--persons", "3-1"], "--persons"),
    (["capture", "--rig", "ptz", "--variants", "a"], "--variants"),
    (["capture", "--rig", "ptz", "--variants", "0,5"], "--variants"),
    (["capture", "--rig", "arm", "--workers", "0"], "--workers"),
    (["up", "--persons", "x"], "--persons"),
    (["up", "--eval-persons", "999"], "--eval-persons"),
    (["up", "--actors", "-1"], "--actors"),
    (["up", "--port", "70000"], "--port"),
    (["up", "--until-success", "2"], "--until-success"),
    (["up", "--time-budget", "-5"], "--time-budget"),
    (["up", "--set", "lr=abc"], "--set"),
    (["up", "--dataset", "{junk}"], "--dataset"),
    (["up", "--run-dir", "{text}"], "--run-dir"),
    (["train", "--set", "lr=abc"], "lr"),
    (["train", "--set", "nosuch=1"], "nosuch"),
    (["train", "--set", "gamma=2"], "gamma"),
    (["train", "--set", "batch_size=many"], "batch_size"),
    (["train", "--set", "dueling=maybe"], "dueling"),
    (["train", "--set", "lr"], "--set"),
    (["train", "--resume", "{missing}"], "--resume"),
    (["train", "--dataset", "{text}"], "--dataset"),
    (["train", "--dataset", "{cut}"], "--dataset"),
    (["train", "--persons", "0-99"], "--persons"),
    (["train", "--run-dir", "{text}"], "--run-dir"),
    (["train", "--eval-variant", "2"], "--eval-variant"),
    (["train", "--init", "{missing}"], "no-such-run"),
    (["oracle", "{junk}"], "dataset"),
    (["oracle", "{cut}"], "dataset"),
    (["inspect", "{text}"], "README.md"),
    (["inspect", "{header_cut}"], "truncated"),
    (["inspect", "{junk_run}"], "not an MCAP file"),
    (["report", "{junk}"], "JUNK.mcap"),
    (["report", "{header_cut}"], "cut-header.mcap"),
    (["report", "{missing}"], "no-such-run"),
    (["report", "{capture}", "--interval", "0"], "--interval"),
    (["report", "{capture}", "--out", "{text}"], "--out"),
    (["replay", "{text}", "--fast"], "README.md"),
    (["replay", "{junk_run}", "--fast"], "not an MCAP file"),
    (["replay", "{capture}", "--connect", "notanendpoint"], "--connect"),
    (["replay", "{capture}", "--speed", "-1"], "--speed"),
    (["alive", "x", "--connect", "tcp/127.0.0.1"], "--connect"),
    (["secrets", "init", "{text}"], "dir"),
    # services, as `facefind <service>` (the arguments go to the service's own parser)
    (["actor", "--persons", "99"], "--persons"),
    (["actor", "--dataset", "{junk}"], "--dataset"),
    (["actor", "--dataset", "{cut}"], "--dataset"),
    (["actor", "--connect", "notanendpoint"], "--connect"),
    (["actor", "--index", "3", "--n-actors", "2"], "--index"),
    (["actor", "--n-actors", "0"], "--n-actors"),
    (["actor", "--id", "a/b"], "--id"),
    (["actor", "--progress-every", "-1"], "--progress-every"),
    (["actor", "--evaluate", "--eval-persons", "140"], "--eval-persons"),
    (["actor", "--evaluate", "--episodes", "0"], "--episodes"),
    (["learner", "--connect", "notanendpoint"], "--connect"),
    (["learner", "--set", "lr=abc"], "--set"),
    (["learner", "--set", "nosuch=1"], "nosuch"),
    (["learner", "--run-dir", "{text}"], "--run-dir"),
    (["recorder", "--connect", "udp/127.0.0.1"], "--connect"),
    (["recorder", "--listen", "bad", "--mode", "peer"], "--listen"),
    (["bridge", "--camera", "ftp://127.0.0.1:1", "--mode", "sweep"], "--camera"),
    (["bridge", "--connect", "tcp//"], "--connect"),
    (["camera-emulator", "--persons", "91"], "--persons"),
    (["camera-emulator", "--size", "big"], "--size"),
    (["router", "router", "--listen", "nope"], "--listen"),
]


@pytest.mark.parametrize("argv, names", ROWS, ids=[" ".join(a) for a, _ in ROWS])
def test_a_bad_argument_is_one_line_and_exit_2(argv, names, files, capsys, monkeypatch):
    import services.ptz_bridge.__main__ as bridge_main
    from facefind_common.transport import bus

    def refuse(*args, **kwargs):
        raise AssertionError("a session or camera was opened before the bad argument was refused")

    monkeypatch.setattr(bus, "open_session", refuse)
    monkeypatch.setattr(bridge_main, "open_camera", refuse)
    rc, err = run_main([a.format(**files) for a in argv], capsys)
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert names in lines[0] and "error" in lines[0], lines[0]


def test_messages_name_what_is_allowed(files, capsys):
    _, err = run_main(["train", "--set", "nosuch=1"], capsys)
    assert "fields: " in err and "lr" in err  # the fields a --set may name
    _, err = run_main(["up", "--persons", "99"], capsys)
    assert f"0..{cliargs.N_PERSONS - 1}" in err
    _, err = run_main(["learner", "--connect", "notanendpoint"], capsys)
    assert "tcp/127.0.0.1:7447" in err
    _, err = run_main(["train", "--set", "lr=abc"], capsys)
    assert "expected a number" in err and "'abc'" in err


def test_good_arguments_still_parse(files):
    p = cli.build_parser()
    a = p.parse_args(["up", "--persons", "0-4,7", "--actors", "3", "--set", "lr=1e-4", "--set", "dueling=true",
                      "--until-success", "0.9", "--port", "7448", "--dataset", str(files["capture"])])
    assert a.persons == "0-4,7" and a.actors == 3 and a.set == ["lr=1e-4", "dueling=true"]
    assert a.dataset == files["capture"]
    # a recording cut short (a killed recorder) is still a recording: the readers recover what it holds
    assert p.parse_args(["report", str(files["cut"])]).run == files["cut"]
    from facefind_common.runtime.actor import parse_args

    cfg, _ = parse_args(["--connect", "tcp/[::1]:7447", "--connect", "tls/router.example:7447",
                         "--persons", "0,23", "--progress-every", "5"])
    assert cfg.connect == ("tcp/[::1]:7447", "tls/router.example:7447") and cfg.progress_every == 5


def test_endpoints_we_accept_zenoh_accepts():
    import zenoh

    good = ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "udp/0.0.0.0:0", "tls/router.example:7447",
            "quic/host:7447", "tcp/localhost:7447#iface=lo", "unixsock-stream//tmp/router.sock"]
    for ep in good:
        assert cliargs.endpoint(ep) == ep
        zenoh.Config().insert_json5("connect/endpoints", json.dumps([ep]))  # raises on what zenoh refuses
    for bad in ["notanendpoint", "tcp/", "tcp/host", "tcp/host:99999", "http/host:80", "tcp:127.0.0.1:7447"]:
        with pytest.raises(argparse.ArgumentTypeError):
            cliargs.endpoint(bad)


def test_person_ids_match_the_sim():
    from facefind_common.envs.capture import parse_persons
    from facefind_common.sim.persons import N_PERSONS

    assert cliargs.N_PERSONS == N_PERSONS
    assert parse_persons("0-4,7") == (0, 1, 2, 3, 4, 7)
    with pytest.raises(ValueError, match=f"person {N_PERSONS} does not exist"):
        parse_persons(f"0-{N_PERSONS}")  # the one parser: ids past the sim's persons are refused everywhere


def test_an_unexpected_exception_says_it_is_a_bug(capsys):
    import zenoh

    def broken(argv):
        raise RuntimeError("boom")

    assert cliargs.guarded_main("facefind x", broken) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "RuntimeError: boom" in err
    last = err.strip().splitlines()[-1]
    assert last == "facefind x: internal error (a bug): please report it with the traceback above"

    def no_router(argv):
        raise zenoh.ZError("Unable to connect to any of [tcp/127.0.0.1:1]")

    assert cliargs.guarded_main("facefind x", no_router) == 1  # not a bug: one line
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "Unable to connect" in err
    assert cliargs.guarded_main("facefind x", lambda argv: 0) == 0


def _python(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)


@pytest.mark.parametrize("args, names", [
    (["-m", "services.actor", "--rig", "ptz", "--env", "replay", "--dataset", "{junk}"], "--dataset"),
    (["-m", "services.learner", "--rig", "ptz", "--connect", "notanendpoint"], "--connect"),
    (["-m", "facefind_common.cli", "train", "--set", "lr=abc"], "--set"),
    (["-m", "facefind_common.cli", "report", "{junk}"], "JUNK.mcap"),
])
def test_what_a_user_sees_from_the_command_line(args, names, files):
    """The real processes: stderr is that one line (no import banner), exit 2."""
    proc = _python(*[a.format(**files) for a in args])
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and names in lines[0], proc.stderr
    assert lines[0].startswith(("facefind ", "python -m ")) and ": error: " in lines[0]
