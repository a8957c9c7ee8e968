"""`facefind report`: figures and report.md from a synthetic recorded run, a truncated copy, a single-process
trainer's recording; the numbers in report.md against those recomputed from the raw messages."""

from __future__ import annotations

import argparse
import io
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from facefind_common.core.mdp import short_action_label
from facefind_common.recording import mcaplog
from facefind_common.recording.mcaplog import McapLogConfig, McapLogWriter
from facefind_common.report import figures as report
from facefind_common.transport import wire

BASE_NS = 1_700_000_000 * 10**9
SECOND = 10**9
EVALUATORS = ("evaluator", "evaluator-heldout")
# Success of the main evaluator at iterations 5000, 10000, ...: first >= 0.9 at 40000.
SUCCESS = (0.05, 0.2, 0.42, 0.6, 0.71, 0.85, 0.88, 0.93, 0.9, 0.96)
CFG = report.ReportConfig(dpi=72)  # small PNGs: this machine is slow at rendering


def frame_with_face(t: int, steps: int) -> np.ndarray:
    """A dim frame with a bright 'face' square moving to the centre as the episode goes on."""
    img = np.full((84, 84), 40, np.uint8)
    img[::7, :] = 60  # some texture, so the PNG is not trivial
    r = int(70 - (70 - 42) * t / max(steps, 1))
    img[r - 8:r + 8, 34:50] = 210
    return img


def transitions(rig: str, actor: str, episode: int, steps: int, success: bool, version: int, first: int,
                n: int) -> wire.Transitions:
    """Steps [first, first + n) of an episode of `steps` steps."""
    frames = np.stack([frame_with_face(t, steps) for t in range(first, first + n + 1)])
    last = first + n == steps
    rewards = np.full(n, -0.05, np.float32)
    if last:
        rewards[-1] = 1.0 if success else -1.0
    end = np.zeros(n, bool)
    end[-1] = last
    return wire.Transitions(rig=rig, actor=actor, episode=episode, first_step=first, frames=frames,
                            actions=(np.arange(first, first + n) % 8).astype(np.uint8), rewards=rewards,
                            terminated=end, truncated=np.zeros(n, bool),
                            weights_version=np.full(n, version, np.int64))


def probe_q(iteration: int, n: int, rng) -> np.ndarray:
    """Q of the probe row: noisy early, the paper's crossing shape late (action 1 for y < 0, 2 for y > 0)."""
    y = np.linspace(-0.5, 0.5, n)
    noise = rng.normal(0, 0.5 / (1 + iteration / 5000), (n, 8))
    q = 0.3 + noise
    q[:, 0] += -0.4 * y
    q[:, 1] += 0.4 * y
    return q.astype(np.float32)


def write_run(prefix: Path, rig: str = "arm", *, rotate_bytes: int | None = None, actors: bool = True,
              evaluators: tuple[str, ...] = EVALUATORS, transitions_too: bool = True) -> list[Path]:
    """A 10-minute run at 1000 updates per 10 s: learner Stats every 2 s, actor Stats, episodes with their
    Transitions (episodes of 4 steps or more in two segments), and every 5000 updates an EvalResult plus
    evaluator Stats from each evaluator. Returns the files written."""
    rng = np.random.default_rng(0)
    events: list[tuple[int, str, bytes]] = []
    n_probe = 21 if rig == "arm" else 26
    for k in range(300):  # learner
        t = BASE_NS + k * 2 * SECOND
        updates = 200 * k
        values = {"updates": updates, "loss": 0.05 + 0.5 * math.exp(-k / 60) + 0.01 * rng.random(),
                  "mean_q": 0.4 * (1 - math.exp(-k / 80)) + 0.02 * rng.random(), "updates_per_s": 100.0,
                  "replay_ratio": 7.9 + 0.2 * rng.random(), "replay_ratio_target": 8.0,
                  "staleness": 40 + 10 * rng.random(), "env_steps": 25 * updates, "run": "x.0"}
        if k == 0:
            values["loss"] = float("nan")  # before learning starts
        events.append((t, f"facefind/{rig}/stats/learner", wire.Stats(component="learner", values=values).encode()))
        if actors:
            for a in range(2):
                events.append((t + 1000 + a, f"facefind/{rig}/stats/actor-{a}", wire.Stats(
                    component=f"actor-{a}", values={"env_steps_per_s": 150.0 + 20 * a + 5 * rng.random(),
                                                    "epsilon": 0.4, "weights_version": updates}).encode()))
    for i, success in enumerate(SUCCESS, 1):  # evaluations
        iteration = 5000 * i
        t = BASE_NS + (iteration // 100) * SECOND + SECOND // 2
        for j, name in enumerate(evaluators):
            s = round(max(0.0, success - 0.1 * j), 2)
            steps, reward, oracle = 12 - 7 * s, -0.5 + 1.05 * s, 3.8 + 0.1 * j
            ev = wire.EvalResult(iteration=iteration, avg_steps=steps, avg_reward=reward, success_rate=s,
                                 optimality_gap=steps / oracle, n_episodes=100, q_values=probe_q(iteration, n_probe,
                                                                                                  rng))
            events.append((t + j * 10_000, f"facefind/{rig}/eval", ev.encode()))
            events.append((t + j * 10_000 + 5000, f"facefind/{rig}/stats/{name}", wire.Stats(
                component=name, values={"iteration": iteration, "success_rate": s, "avg_steps": steps,
                                        "avg_reward": reward, "oracle_steps": oracle, "gap": steps / oracle}).encode()))
    if transitions_too:
        for e in range(40):  # episodes, alternating actors, every 15 s
            actor, episode = f"actor-{e % 2}", e // 2
            t = BASE_NS + e * 15 * SECOND + 7 * SECOND
            steps = 1 + e % 7
            success = e % 5 != 3
            version = 150 * e
            cut = steps // 2 if steps >= 4 else steps
            for first, n in ((0, cut), (cut, steps - cut)):
                if n:
                    events.append((t + first, f"facefind/{rig}/transitions/{actor}",
                                   transitions(rig, actor, episode, steps, success, version, first, n).encode()))
            events.append((t + 100, f"facefind/{rig}/episodes/{actor}", wire.EpisodeStats(
                rig=rig, actor=actor, episode=episode, steps=steps, episode_return=-0.05 * (steps - 1) +
                (1.0 if success else -1.0), success=success, epsilon=0.4, weights_version=version).encode()))
    events.sort(key=lambda ev: ev[0])
    cfg = McapLogConfig(chunk_size=32 << 10, rotate_bytes=rotate_bytes, rotate_s=None, flush_interval_s=60)
    with McapLogWriter(prefix, wire.SCHEMAS, cfg) as w:
        for t, topic, payload in events:
            assert w.write(topic, payload, recv_ns=t)
    return w.paths


# ---------------------------------------------------------------------------------------------------------
# Helpers: raw recomputation and report.md parsing


def raw_messages(files: list[Path]) -> list[tuple[int, str, wire.Message]]:
    out = []
    for f in files:
        for m in mcaplog.iter_messages(f):
            if m.message_encoding != "msgpack" or not m.topic.startswith("facefind/"):
                continue
            out.append((m.log_time, m.topic, wire.decode(m.data)))
    return out


def expected_results(files: list[Path], level: float = 0.9) -> dict[str, dict[str, float]]:
    """Per evaluator, from its own Stats: final values, best success, first iteration >= level and when it was
    first recorded (its EvalResult, published just before the Stats, carries the same numbers)."""
    msgs = raw_messages(files)
    t0 = min(t for t, _, _ in msgs)
    first_seen: dict[tuple, int] = {}
    for t, _, m in msgs:
        if isinstance(m, wire.EvalResult):
            first_seen.setdefault((m.iteration, m.success_rate, m.avg_steps), t)
    out = {}
    for name in {topic.rsplit("/", 1)[1] for _, topic, m in msgs if isinstance(m, wire.Stats)
                 and "success_rate" in m.values}:
        rows = [(t, m.values) for t, topic, m in msgs if isinstance(m, wire.Stats) and topic.endswith("/" + name)]
        final = rows[-1][1]
        reached = [(t, v) for t, v in rows if v["success_rate"] >= level]
        exp = {"iteration": final["iteration"], "success": final["success_rate"], "steps": final["avg_steps"],
               "reward": final["avg_reward"], "oracle": final["oracle_steps"], "gap": final["gap"],
               "best": max(v["success_rate"] for _, v in rows), "evals": len(rows)}
        if reached:
            t, v = reached[0]
            t = min(t, first_seen.get((v["iteration"], v["success_rate"], v["avg_steps"]), t))
            exp["iters_to"] = v["iteration"]
            exp["time_to"] = (t - t0) / 1e9
        out[name] = exp
    return out


def parse_results(md: str) -> dict[str, dict[str, str]]:
    """report.md's results table: {column (evaluator): {row label: cell}}."""
    section = md.split(report.RESULTS_HEADING, 1)[1].split("\n## ", 1)[0]
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in section.splitlines()
            if line.startswith("|")]
    header, body = rows[0], rows[2:]
    return {name: {r[0]: r[i] for r in body} for i, name in enumerate(header) if i >= 2}


def number(cell: str) -> float:
    match = re.match(r"-?\d+(\.\d+)?", cell)
    assert match, f"no number in {cell!r}"
    return float(match.group(0))


def assert_png(path: Path) -> None:
    assert path.exists(), f"{path.name} was not written"
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, path.name
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 300
    assert img[..., :3].std() > 0.01, f"{path.name} is blank"


def check_numbers(md: str, expected: dict[str, dict[str, float]]) -> None:
    table = parse_results(md)
    assert set(table) == set(expected)
    level = "0.9"
    for name, exp in expected.items():
        col = table[name]
        assert int(number(col[report.ROW_ITERATION])) == exp["iteration"]
        for row, key in ((report.ROW_SUCCESS, "success"), (report.ROW_STEPS, "steps"),
                         (report.ROW_REWARD, "reward"), (report.ROW_ORACLE, "oracle"), (report.ROW_GAP, "gap"),
                         (report.ROW_BEST, "best")):
            assert number(col[row]) == pytest.approx(exp[key], abs=5.1e-4), (name, row)
        assert int(number(col[report.ROW_EVALS])) == exp["evals"]
        if "iters_to" in exp:
            assert int(number(col[report.ROW_ITERS_TO.replace("0.9", level)])) == exp["iters_to"]
            assert number(col[report.ROW_TIME_TO]) == pytest.approx(exp["time_to"], abs=0.051)
        else:
            assert col[report.ROW_ITERS_TO] == "not reached"


# ---------------------------------------------------------------------------------------------------------
# Tests


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("run")
    files = write_run(d / "recording", rotate_bytes=30_000)
    assert len(files) >= 3, "the synthetic run should rotate into several files"
    return d


@pytest.fixture(scope="module")
def reported(run_dir):
    out = run_dir / "out"
    data, summary = report.report(run_dir, out, CFG)
    return out, data, summary


def test_every_figure_and_the_table(reported, run_dir):
    out, data, summary = reported
    for name in report.FIGURES:
        assert_png(out / name)
    md = (out / report.REPORT).read_text()
    for name in report.FIGURES:
        assert f"]({name})" in md
    assert set(parse_results(md)) == set(EVALUATORS)
    assert data.primary == "evaluator"
    assert data.rig == "arm"
    # Everything had its data but the face boxes, which today's wire format cannot carry yet.
    missing = md.split("## Missing", 1)[1].split("\n## ", 1)[0]
    assert [line for line in missing.splitlines() if line.startswith("- ")] == [
        "- Fig 8: the Transitions carry no face boxes (`faces`); frames are drawn without them"]


def test_numbers_in_report_equal_the_messages(reported, run_dir):
    out, _, _ = reported
    expected = expected_results(sorted(run_dir.glob("*.mcap")))
    assert expected["evaluator"]["iters_to"] == 40000 and "iters_to" not in expected["evaluator-heldout"]
    check_numbers((out / report.REPORT).read_text(), expected)


def test_q_values_reach_fig7_and_episodes_are_late_successes(reported, run_dir):
    _, data, summary = reported
    primary = data.streams["evaluator"]
    assert [p.iteration for p in primary] == [5000 * i for i in range(1, len(SUCCESS) + 1)]
    assert all(p.q_values is not None and p.q_values.shape == (21, 8) for p in primary)
    raw = [m for _, _, m in raw_messages(sorted(run_dir.glob("*.mcap"))) if isinstance(m, wire.EvalResult)]
    assert np.array_equal(primary[-1].q_values, raw[-2].q_values)  # evaluator's came before heldout's
    outcome = {(m.actor, m.episode): m for _, _, m in raw_messages(sorted(run_dir.glob("*.mcap")))
               if isinstance(m, wire.EpisodeStats)}
    shown = summary["episodes"]
    assert len(shown) == 4
    assert all(outcome[(e.actor, e.episode)].success for e in shown)
    assert all(len(e.frames) == outcome[(e.actor, e.episode)].steps + 1 for e in shown)
    # The latest successful episodes with a search (>= 3 steps), in order.
    late = [k for k, m in outcome.items() if m.success and m.steps >= 3][-4:]
    assert [(e.actor, e.episode) for e in shown] == late


def test_truncated_recording_reports_what_it_holds(tmp_path):
    files = write_run(tmp_path / "full" / "recording")
    assert len(files) == 1
    cut_dir = tmp_path / "cut"
    cut_dir.mkdir()
    cut = cut_dir / files[0].name
    data = files[0].read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert not mcaplog.summarize(cut)["finished"]

    data, summary = report.report(cut, cfg=CFG)
    md = (cut_dir / report.REPORT).read_text()
    missing = md.split("## Missing", 1)[1]
    assert f"{cut.name} is truncated" in missing
    readable = raw_messages([cut])
    assert 0 < len(readable) < len(raw_messages(files))
    kinds = {type(m) for _, _, m in readable}
    assert wire.Stats in kinds and wire.EvalResult in kinds
    for name in (report.FIG5, report.FIG6, report.FIG7, report.THROUGHPUT):
        assert_png(cut_dir / name)
    check_numbers(md, expected_results([cut]))
    # Half the run: the late evaluations are gone, so the main evaluator never reached 0.9 here.
    assert parse_results(md)["evaluator"][report.ROW_ITERATION] != str(5000 * len(SUCCESS))


def test_recording_cut_near_its_start_says_everything_is_missing(tmp_path):
    files = write_run(tmp_path / "full" / "recording")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(files[0].read_bytes()[:3000])
    _, summary = report.report(cut, tmp_path / "out", CFG)
    md = (tmp_path / "out" / report.REPORT).read_text()
    assert not any(summary["drawn"].values())
    assert not any((tmp_path / "out" / name).exists() for name in report.FIGURES)
    missing = md.split("## Missing", 1)[1]
    for what in ("truncated", "Fig 5", "Fig 6", "Fig 8", "no actor Stats", "no learner Stats"):
        assert what in missing, what


def test_single_process_trainer_run(tmp_path):
    """What `facefind train` records: learner Stats, EvalResult on the eval key, no actors, no evaluator Stats."""
    files = write_run(tmp_path / "recording", actors=False, evaluators=("evaluator",), transitions_too=False)
    # Drop the evaluator's Stats: the trainer publishes only the EvalResult.
    only = tmp_path / "trainer"
    only.mkdir()
    with McapLogWriter(only / "recording", wire.SCHEMAS) as w:
        for m in mcaplog.iter_messages(files[0]):
            if "/stats/evaluator" not in m.topic:
                w.write(m.topic, m.data, recv_ns=m.log_time)
    data, summary = report.report(only, cfg=CFG)
    md = (only / report.REPORT).read_text()
    assert list(data.streams) == ["eval"]
    for name in (report.FIG5, report.FIG6, report.FIG7, report.THROUGHPUT):
        assert_png(only / name)
    assert not summary["drawn"][report.FIG8]
    missing = md.split("## Missing", 1)[1]
    assert "no Transitions recorded" in missing and "no actor Stats" in missing
    # The numbers come from the EvalResults alone: oracle = avg_steps / gap.
    evals = [m for _, _, m in raw_messages(w.paths) if isinstance(m, wire.EvalResult)]
    col = parse_results(md)["eval"]
    assert number(col[report.ROW_SUCCESS]) == pytest.approx(evals[-1].success_rate, abs=5e-4)
    assert number(col[report.ROW_ORACLE]) == pytest.approx(evals[-1].avg_steps / evals[-1].optimality_gap, abs=5e-4)
    assert int(number(col[report.ROW_ITERS_TO])) == next(e.iteration for e in evals if e.success_rate >= 0.9)


def test_ptz_probe_axis_is_pan():
    x, label, pan = report.probe_axis("ptz", 26)
    assert pan and label.startswith("pan") and x[0] == pytest.approx(-math.pi / 6) and x[-1] == pytest.approx(
        math.pi / 6)
    x, label, _ = report.probe_axis("arm", 21)
    assert np.allclose(x, np.arange(-10, 11) * 0.05) and label.startswith("y")
    assert report.probe_axis("arm", 7)[1] == "probe state"


def test_episode_segments_join_and_faces_are_drawn(tmp_path):
    """Fig 8 joins an episode's segments by first_step and carries the optional `faces` boxes along."""
    segs = [transitions("ptz", "actor-0", 3, 5, True, 10, 0, 2), transitions("ptz", "actor-0", 3, 5, True, 10, 2, 3)]
    faces = np.full((6, 4), np.nan, np.float32)
    faces[2:, 0] = 0.4  # a face from frame 2 on, rising to the centre
    faces[2:, 1] = 0.6 - 0.1 * np.arange(4)
    faces[2:, 2:] = 0.2
    segs[0].faces, segs[1].faces = faces[:3], faces[2:]  # what the lead's new field will carry
    lost = transitions("ptz", "actor-1", 0, 5, True, 10, 2, 3)  # its first segment is not in the window
    data = report.RunData(files=[], rig="ptz", t0=0, learner=[], actors={}, streams={}, episodes=[],
                          segments=[(1, segs[0]), (2, lost), (3, segs[1])])
    episodes = report.complete_episodes(data)
    assert len(episodes) == 1
    ep = episodes[0]
    assert ep.frames.shape == (6, 84, 84) and list(ep.actions) == [0, 1, 2, 3, 4] and ep.success
    np.testing.assert_array_equal(ep.faces, faces)
    assert report.plot_episodes(data, episodes, tmp_path / "f8.png", CFG)
    assert_png(tmp_path / "f8.png")
    assert short_action_label("ptz", 1) == "2: -pi/75 tilt"
    assert short_action_label("arm", 0) == "1: +0.1 m Y"


def test_watch_rereads_only_changed_files(tmp_path, monkeypatch):
    run = tmp_path / "run"
    files = write_run(run / "recording", rotate_bytes=30_000, transitions_too=False)
    assert len(files) >= 2
    new = run / "recording-9999.mcap"
    reads = []
    real = report.read_file
    monkeypatch.setattr(report, "read_file", lambda path, cfg: reads.append((len(status.lines), path)) or
                        real(path, cfg))
    drawn = []  # figures are tested elsewhere; here only when watch redraws
    monkeypatch.setattr(report, "write_report", lambda data, out_dir, cfg, title: drawn.append(
        len(status.lines)) or {"drawn": {}, "missing": [], "episodes": []})

    class Status(io.StringIO):
        """The status line is written after each round: after the first, the recorder 'rotates'."""

        lines: list[str] = []

        def write(self, text):
            if text.startswith("\r"):
                self.lines.append(text)
                if len(self.lines) == 1:
                    shutil.copy(files[-1], new)
            return super().write(text)

    status = Status()
    assert report.watch(run, tmp_path / "w", interval=0, cfg=CFG, rounds=3, stream=status) == 0
    assert [p for r, p in reads if r == 0] == files  # round 1: every file
    assert [p for r, p in reads if r == 1] == [new]  # round 2: only the new one
    assert [p for r, p in reads if r == 2] == []  # round 3: nothing changed
    assert drawn == [0, 1]
    assert "eval @50000: success 0.96" in status.lines[1] and "no new data" in status.lines[2]


def test_cli_parser(tmp_path, capsys):
    files = write_run(tmp_path / "full" / "recording")
    cut = tmp_path / "run" / "recording-0000.mcap"
    cut.parent.mkdir()
    cut.write_bytes(files[0].read_bytes()[:3000])  # a quick report: nothing to draw
    parser = argparse.ArgumentParser()
    report.add_report_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["report", str(cut.parent), "--out", str(tmp_path / "cli")])
    assert args.func(args) == 0
    assert (tmp_path / "cli" / report.REPORT).exists()
    assert "missing: " in capsys.readouterr().out
    args = parser.parse_args(["report", str(tmp_path / "nope")])
    assert args.func(args) == 2
    assert "error" in capsys.readouterr().err


def test_held_out_person_result_is_labelled_and_reported(tmp_path):
    """EvalResults that name their evaluator and persons make one stream each; the held-out one is reported
    as the held-out-person result with its own numbers, and the main stream stays the training persons'."""
    rng = np.random.default_rng(1)
    with McapLogWriter(tmp_path / "recording", wire.SCHEMAS) as w:
        for i, (seen, unseen) in enumerate(((0.5, 0.3), (0.92, 0.81), (0.97, 0.88)), 1):
            t = BASE_NS + i * 60 * SECOND
            for j, (name, persons, held, s) in enumerate((("evaluator", "0-9", False, seen),
                                                           ("evaluator-heldout", "10-14", True, unseen))):
                steps = 9 - 5 * s
                w.write("facefind/ptz/eval", wire.EvalResult(
                    iteration=5000 * i, avg_steps=steps, avg_reward=1.2 * s - 0.3, success_rate=s,
                    optimality_gap=steps / 3.5, n_episodes=100, q_values=probe_q(5000 * i, 26, rng),
                    evaluator=name, persons=persons, held_out=held).encode(), recv_ns=t + j)
    data, _ = report.report(tmp_path, cfg=CFG)
    assert sorted(data.streams) == ["evaluator", "evaluator-heldout"]
    assert data.primary == "evaluator" and data.is_held_out("evaluator-heldout")
    md = (tmp_path / report.REPORT).read_text()
    cols = parse_results(md)
    assert set(cols) == {"evaluator (persons 0-9)", "evaluator-heldout (held-out persons 10-14)"}
    assert number(cols["evaluator-heldout (held-out persons 10-14)"][report.ROW_SUCCESS]) == pytest.approx(0.88)
    line = next(ln for ln in md.splitlines() if ln.startswith("- **Held-out persons**"))
    assert "persons 10-14" in line and "iteration 15000 success 0.880" in line
    assert f"gap {(9 - 5 * 0.88) / 3.5:.3f}" in line


def test_train_with_held_out_persons_reports_them(tmp_path):
    """`facefind train --persons A --eval-persons B` labels its evaluations; `facefind report` shows the
    held-out-person result."""
    import subprocess
    import sys

    from synthetic import centred_at, make_capture, small_ptz_grid

    capture = make_capture(tmp_path / "two.mcap", small_ptz_grid(), centred_at((4, 4), scale=1.0),
                           scenes=[{"person": 3, "variant": 0}, {"person": 7, "variant": 0}])
    run = tmp_path / "run"
    sets = ["learning_starts=64", "total_env_steps=200", "eval_every_updates=100", "replay_size=1000"]
    proc = subprocess.run([sys.executable, "-m", "facefind_common.cli", "train", "--rig", "ptz", "--dataset",
                           str(capture), "--persons", "3", "--eval-persons", "7", "--run-dir", str(run),
                           *[x for s in sets for x in ("--set", s)]], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    evals = [m for _, _, m in raw_messages(sorted(run.glob("recording*.mcap")))
             if isinstance(m, wire.EvalResult)]
    assert evals and all((e.evaluator, e.persons, e.held_out) == ("train", "7", True) for e in evals)
    report.report(run, cfg=CFG)
    md = (run / report.REPORT).read_text()
    assert "train (held-out persons 7)" in md
    assert any(ln.startswith("- **Held-out persons** (`train`, persons 7") for ln in md.splitlines())
    # Fig 8 from the greedy example episodes train records at each evaluation, face boxes included
    segs = [m for _, _, m in raw_messages(sorted(run.glob("recording*.mcap"))) if isinstance(m, wire.Transitions)]
    assert segs and {s.actor for s in segs} == {"train-eval"} and all(s.faces is not None for s in segs)
    assert (run / report.FIG8).exists() and "no Transitions recorded" not in md
