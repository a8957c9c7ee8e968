"""`facefind report RUN`: a run's MCAP recording -> the paper's figures (Figs 5-8), throughput, report.md.

RUN is a run folder holding *.mcap files (rotated recording-0000.mcap, -0001, ...) or one MCAP file. The
report reads what the recorder (distributed run) or `facefind train` (single process) wrote:

| key                               | message      | used for                                           |
|-----------------------------------|--------------|----------------------------------------------------|
| facefind/<rig>/stats/learner      | Stats        | Fig 5 (loss, mean Q vs "updates"), throughput      |
| facefind/<rig>/stats/<actor>      | Stats        | throughput (env_steps_per_s per actor)             |
| facefind/<rig>/stats/<evaluator>  | Stats        | one evaluation stream per evaluator (held-out too) |
| facefind/<rig>/eval               | EvalResult   | Fig 6 curves, Fig 7 probe Q-values                 |
| facefind/<rig>/episodes/<actor>   | EpisodeStats | which episodes succeeded (Fig 8), training success |
| facefind/<rig>/transitions/<actor>| Transitions  | Fig 8 frames, actions, face boxes (`faces`)        |

Fig 7 draws actions 1 and 2 (+-0.1 m along Y) for the arm, as the paper; for the ptz rig, whose probe row runs
along pan, the pan pair 8 and 5 (+-4pi/75) instead (FIG7_ACTIONS).

Every evaluator publishes its EvalResult on the one eval key and the same numbers in its Stats, so an
EvalResult is attributed to the evaluator whose Stats carry the same (iteration, success, steps, reward).
Files are read front to back and reading stops at the first incomplete record, so a truncated recording
gives what it holds; report.md lists what the data did not allow. Figures use matplotlib's Agg canvas
(no pyplot, no display).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from facefind_common.core.mdp import REWARD_SUCCESS, short_action_label
from facefind_common.recording import mcaplog
from facefind_common.recording.episodes import EpisodeFrames, fig8, join_segments
from facefind_common.recording.mcaplog import recording_files
from facefind_common.transport import keys, wire

# The paper's section 4.1 values (Fig 6): what a run is held against.
PAPER_SUCCESS = 0.9
PAPER_STEPS_BAND = (4.0, 6.0)
PAPER_REWARD = 0.5
PAPER_EVAL_EVERY = 5000
PAPER_EVAL_EPISODES = 100

FIG5 = "fig5_loss_q.png"
FIG6 = "fig6_evaluation.png"
FIG7 = "fig7_probe_q.png"
FIG8 = "fig8_episodes.png"
THROUGHPUT = "throughput.png"
REPORT = "report.md"
FIGURES = (FIG5, FIG6, FIG7, FIG8, THROUGHPUT)

# Row labels of the results table (tests parse report.md by them).
ROW_ITERATION = "final evaluation at iteration"
ROW_SUCCESS = "success rate"
ROW_STEPS = "average steps"
ROW_REWARD = "average reward"
ROW_ORACLE = "oracle mean steps (BFS)"
ROW_GAP = "optimality gap (steps / oracle)"
ROW_BEST = "best success rate"
ROW_ITERS_TO = "iterations to success >= 0.9"
ROW_TIME_TO = "wall time to success >= 0.9"
ROW_EVALS = "evaluations"
RESULTS_HEADING = "## Results against the paper"

LEARNER_KEYS = ("updates", "loss", "mean_q", "updates_per_s", "ingest_per_s", "replay_size", "replay_ratio",
                "replay_ratio_target", "staleness", "env_steps", "episodes", "env_steps_per_s", "epsilon",
                "actor_success_100", "success_rate_100", "actors_live")
ACTOR_KEYS = ("env_steps_per_s", "env_steps", "episodes", "epsilon", "weights_version", "dropped_segments")


@dataclass(frozen=True)
class ReportConfig:
    episodes: int = 4  # Fig 8 rows
    max_frames: int = 12  # Fig 8 columns; a longer episode shows its first frames and its last
    window_segments: int = 256  # Transitions kept (the latest): Fig 8 picks from these, ~150 kB each
    rig: str | None = None  # only this rig's keys (None: all; a recording normally holds one rig)
    q_snapshots: int = 5  # Fig 7 panels
    success_level: float = PAPER_SUCCESS
    dpi: int = 150


# ---------------------------------------------------------------------------------------------------------
# Reading: one pass per file into small columns; only the latest Transitions are kept whole.


class Episode(NamedTuple):
    t: int  # log time, ns
    actor: str
    episode: int
    steps: int
    episode_return: float
    success: bool
    weights_version: int


class EvalPoint(NamedTuple):
    t: int
    stream: str
    iteration: int
    success_rate: float
    avg_steps: float
    avg_reward: float
    oracle_steps: float  # NaN when unknown
    gap: float  # NaN when unknown
    n_episodes: int | None
    q_values: np.ndarray | None  # (probe states, actions)


@dataclass
class FileRead:
    """What one MCAP file holds, in the columns the report needs."""

    path: Path
    finished: bool = False
    error: str | None = None  # why reading stopped before the footer
    not_mcap: bool = False
    messages: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    rigs: Counter = field(default_factory=Counter)
    undecodable: Counter = field(default_factory=Counter)  # reason -> count
    recorder_drops: dict[str, int] = field(default_factory=dict)  # topic -> messages the recorder dropped
    learner: list[tuple[int, dict[str, float]]] = field(default_factory=list)
    actors: dict[str, list[tuple[int, dict[str, float]]]] = field(default_factory=dict)
    evaluator_stats: list[tuple[int, str, dict[str, float]]] = field(default_factory=list)
    evals: list[tuple[int, str, wire.EvalResult]] = field(default_factory=list)
    episodes: list[Episode] = field(default_factory=list)
    segments: deque = field(default_factory=deque)  # (t, Transitions), the latest window_segments


def _numbers(values: dict[str, Any], keys: Iterable[str]) -> dict[str, float]:
    out = {}
    for k in keys:
        v = values.get(k)
        if isinstance(v, int | float):  # bools too: an int subclass
            out[k] = float(v)
    return out


def _is_evaluator(values: dict[str, Any]) -> bool:
    return "success_rate" in values and "iteration" in values


def read_file(path: Path, cfg: ReportConfig = ReportConfig()) -> FileRead:
    """One front-to-back pass over a (possibly truncated) file."""
    out = FileRead(Path(path), segments=deque(maxlen=cfg.window_segments))
    # mcaplog's scanner, not iter_messages: it also says whether the footer was reached and why not.
    scan = mcaplog.Scan(path)
    try:
        for _schema, channel, m in scan:
            out.messages += 1
            if channel.topic == mcaplog.DROPS_TOPIC:
                _take_drops(out, m.data)
            elif _take(out, channel.topic, channel.message_encoding, m.log_time, m.data, cfg.rig):
                # Only the run's own messages set the time span (recorder records carry the wall clock of now).
                out.first_ns = m.log_time if out.first_ns is None else min(out.first_ns, m.log_time)
                out.last_ns = m.log_time if out.last_ns is None else max(out.last_ns, m.log_time)
    except ValueError as e:  # not an MCAP file at all (raised before the first record)
        if out.messages:
            raise
        out.error, out.not_mcap = str(e), True
        return out
    out.finished, out.error = scan.finished, scan.error
    return out


def _take_drops(out: FileRead, data: bytes) -> None:
    # The recorder's drop record: this file's drops so far; the last one in the file counts.
    try:
        by_topic = json.loads(data)["by_topic"]
        out.recorder_drops = {str(k): int(v) for k, v in by_topic.items()}
    except (ValueError, KeyError, TypeError, AttributeError):
        out.undecodable["bad_drops_record"] += 1


def _take(out: FileRead, topic: str, encoding: str, t: int, data: bytes, only_rig: str | None = None) -> bool:
    """Files the message if the report uses it; False for other keys, other rigs and mirrors."""
    parsed = keys.split_key(topic)
    if (parsed is None or "/" in parsed[2] or encoding != "msgpack"
            or (only_rig is not None and parsed[0] != only_rig)):
        return False  # Foxglove mirrors (.../plot, .../image), other systems' keys, other rigs
    rig, kind, name = parsed
    if kind not in (keys.STATS, keys.EVAL, keys.EPISODES, keys.TRANSITIONS):
        return True  # weights and control: megabytes each, or nothing the report draws
    try:
        msg = wire.decode(bytes(data))
    except wire.WireError as e:
        out.undecodable[e.reason] += 1
        return True
    out.rigs[rig] += 1
    if isinstance(msg, wire.Stats):
        component = name or msg.component
        if component == "learner":
            out.learner.append((t, _numbers(msg.values, LEARNER_KEYS)))
        elif _is_evaluator(msg.values):
            out.evaluator_stats.append((t, component, _numbers(msg.values, (
                "iteration", "success_rate", "avg_steps", "avg_reward", "oracle_steps", "gap"))))
        elif "env_steps_per_s" in msg.values:
            out.actors.setdefault(component, []).append((t, _numbers(msg.values, ACTOR_KEYS)))
    elif isinstance(msg, wire.EvalResult):
        out.evals.append((t, f"{kind}/{name}" if name else kind, msg))
    elif isinstance(msg, wire.EpisodeStats):
        out.episodes.append(Episode(t, msg.actor, msg.episode, msg.steps, msg.episode_return, msg.success,
                                    msg.weights_version))
    elif isinstance(msg, wire.Transitions):
        out.segments.append((t, msg))
    return True


# ---------------------------------------------------------------------------------------------------------
# The run: files merged, evaluation streams attributed, example episodes picked.


@dataclass
class RunData:
    files: list[FileRead]
    rig: str | None
    t0: int | None  # earliest log time of the run: wall time 0
    learner: list[tuple[int, dict[str, float]]]
    actors: dict[str, list[tuple[int, dict[str, float]]]]
    streams: dict[str, list[EvalPoint]]  # evaluator -> its evaluations, by time
    episodes: list[Episode]
    segments: list[tuple[int, wire.Transitions]]
    notes: list[str] = field(default_factory=list)  # what the data did not allow
    persons: dict[str, tuple[str, bool]] = field(default_factory=dict)  # stream -> (persons, held out)
    variants: dict[str, str] = field(default_factory=dict)  # stream -> capture variant(s) evaluated on

    def wall_s(self, t: int) -> float:
        return (t - (self.t0 or t)) / 1e9

    @property
    def primary(self) -> str | None:
        """The main evaluation stream: the longest one that is not on held-out persons."""
        if not self.streams:
            return None
        names = sorted(self.streams, key=lambda s: (self.is_held_out(s), -len(self.streams[s]), s))
        return names[0]

    def is_held_out(self, stream: str) -> bool:
        if stream in self.persons:
            return self.persons[stream][1]
        return "heldout" in stream or "held-out" in stream  # recordings from before EvalResult.held_out

    def label(self, stream: str) -> str:
        """The stream's name with what it evaluated on: its persons (held out or not) and capture variant."""
        out = stream
        if stream in self.persons:
            persons, held = self.persons[stream]
            out += f" ({'held-out ' if held else ''}persons {persons})"
        if stream in self.variants:
            v = self.variants[stream]
            out += f" on variant{'s' if ',' in v or '-' in v else ''} {v}"
        return out


def merge(files: list[FileRead], cfg: ReportConfig = ReportConfig()) -> RunData:
    firsts = [f.first_ns for f in files if f.first_ns is not None]
    rigs = sum((f.rigs for f in files), Counter())
    actors: dict[str, list] = {}
    for f in files:
        for name, rows in f.actors.items():
            actors.setdefault(name, []).extend(rows)
    segments = [s for f in files for s in f.segments][-cfg.window_segments:]
    data = RunData(
        files=files, rig=rigs.most_common(1)[0][0] if rigs else None, t0=min(firsts) if firsts else None,
        learner=sorted((r for f in files for r in f.learner), key=lambda r: r[0]),
        actors={k: sorted(v, key=lambda r: r[0]) for k, v in sorted(actors.items())},
        streams=eval_streams([e for f in files for e in f.evals], [s for f in files for s in f.evaluator_stats]),
        episodes=[e for f in files for e in f.episodes], segments=segments,
        persons={e.evaluator: (e.persons, bool(e.held_out)) for f in files for _, _, e in f.evals
                 if e.evaluator and e.persons},
        variants={e.evaluator: e.variants for f in files for _, _, e in f.evals if e.evaluator and e.variants},
    )
    if len(rigs) > 1:
        data.notes.append(f"messages of several rigs ({dict(rigs)}) are mixed here; the figures are labelled for "
                          f"{data.rig} (--rig picks one)")
    return data


def _nan(v: float | None) -> float:
    return float("nan") if v is None or not math.isfinite(v) else float(v)


def _oracle(avg_steps: float, gap: float, oracle_steps: float = float("nan")) -> float:
    """Mean BFS steps on the evaluation starts: reported, else avg_steps / gap when the gap is finite."""
    if math.isfinite(oracle_steps) and oracle_steps > 0:
        return oracle_steps
    if math.isfinite(gap) and gap > 0:
        return avg_steps / gap
    return float("nan")


def eval_streams(evals: list[tuple[int, str, wire.EvalResult]],
                 evaluator_stats: list[tuple[int, str, dict[str, float]]]) -> dict[str, list[EvalPoint]]:
    """One list of evaluations per evaluator. An evaluator's Stats give its name; its EvalResult (same numbers)
    gives the probe Q-values. An EvalResult without matching Stats (Stats travel DROP) goes to the only
    evaluator when there is one, else to a stream named after its key ("eval")."""
    points: dict[tuple, list[tuple[str, int]]] = {}  # match key -> (stream, index) of Stats points without
    streams: dict[str, list[EvalPoint]] = {}          # their EvalResult yet
    for t, component, v in evaluator_stats:
        if "iteration" not in v or "success_rate" not in v:
            continue
        steps, reward, gap = v.get("avg_steps", math.nan), v.get("avg_reward", math.nan), _nan(v.get("gap"))
        p = EvalPoint(t, component, int(v["iteration"]), v["success_rate"], steps, reward,
                      _oracle(steps, gap, _nan(v.get("oracle_steps"))), gap, None, None)
        stream = streams.setdefault(component, [])
        points.setdefault((p.iteration, p.success_rate, p.avg_steps, p.avg_reward), []).append(
            (component, len(stream)))
        stream.append(p)
    evaluators = sorted(streams)
    for t, key_label, e in evals:
        candidates = points.get((e.iteration, e.success_rate, e.avg_steps, e.avg_reward))
        q = None if e.q_values is None else np.asarray(e.q_values, np.float32)
        if e.evaluator:  # it names its stream: match only that evaluator's Stats
            candidates = [c for c in candidates or () if c[0] == e.evaluator]
            if not candidates:
                streams.setdefault(e.evaluator, []).append(EvalPoint(
                    t, e.evaluator, e.iteration, e.success_rate, e.avg_steps, e.avg_reward,
                    _oracle(e.avg_steps, _nan(e.optimality_gap)), _nan(e.optimality_gap), e.n_episodes, q))
                continue
            points[(e.iteration, e.success_rate, e.avg_steps, e.avg_reward)].remove(candidates[0])
        if candidates:
            name, i = candidates.pop(0)
            old = streams[name][i]
            streams[name][i] = old._replace(t=min(old.t, t), n_episodes=e.n_episodes, q_values=q)
            continue
        name = evaluators[0] if len(evaluators) == 1 else key_label
        streams.setdefault(name, []).append(EvalPoint(
            t, name, e.iteration, e.success_rate, e.avg_steps, e.avg_reward,
            _oracle(e.avg_steps, _nan(e.optimality_gap)), _nan(e.optimality_gap), e.n_episodes, q))
    return {k: sorted(v, key=lambda p: (p.t, p.iteration)) for k, v in streams.items()}


@dataclass(eq=False)
class ShownEpisode:
    actor: str
    episode: int
    t: int  # log time of its last segment
    frames: np.ndarray  # (T+1, 84, 84)
    actions: np.ndarray  # (T,)
    rewards: np.ndarray  # (T,)
    faces: np.ndarray | None  # (T+1, 4) normalised x, y, w, h; NaN rows where no face
    success: bool
    weights_version: int
    terminated: bool = False
    truncated: bool = False


def complete_episodes(data: RunData) -> list[ShownEpisode]:
    """Episodes whose every segment is in the window, in order of their end. Segments are grouped by
    (actor, episode); a segment with first_step 0 starts the episode afresh (an actor restarted counts from 0)."""
    open_: dict[tuple[str, int], list[tuple[int, wire.Transitions]]] = {}
    done: list[tuple[tuple[str, int], list[tuple[int, wire.Transitions]]]] = []
    for t, seg in data.segments:
        key = (seg.actor, seg.episode)
        if seg.first_step == 0:
            open_[key] = []
        parts = open_.get(key)
        if parts is None:
            continue  # its beginning fell outside the window
        expected = parts[-1][1].first_step + parts[-1][1].n_steps if parts else 0
        if seg.first_step != expected:
            open_.pop(key)  # a gap: a segment was lost
            continue
        parts.append((t, seg))
        if bool(seg.terminated[-1]) or bool(seg.truncated[-1]):
            done.append((key, open_.pop(key)))
    stats = {(e.actor, e.episode): e for e in data.episodes}
    out = []
    for (actor, episode), parts in done:
        ep = join_segments([s for _, s in parts])
        known = stats.get((actor, episode))
        success = known.success if known is not None else bool(ep.terminated and
                                                                 ep.rewards[-1] >= REWARD_SUCCESS - 1e-6)
        out.append(ShownEpisode(actor, episode, parts[-1][0], frames=ep.frames, actions=ep.actions,
                                rewards=ep.rewards, faces=ep.faces, success=success,
                                weights_version=ep.weights_version, terminated=ep.terminated,
                                truncated=ep.truncated))
    return out


def pick_episodes(episodes: list[ShownEpisode], n: int) -> list[ShownEpisode]:
    """A few successful episodes late in the run, preferring ones that needed a search (>= 3 steps)."""
    successes = [e for e in episodes if e.success]
    searching = [e for e in successes if len(e.actions) >= 3]
    chosen = searching[-n:]
    if len(chosen) < n:
        chosen = sorted(chosen + [e for e in successes if e not in chosen][-(n - len(chosen)):], key=lambda e: e.t)
    return chosen


# ---------------------------------------------------------------------------------------------------------
# Figures


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    return fig


def _style(ax, title: str, xlabel: str, ylabel: str) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel, fontsize=9)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.tick_params(labelsize=8)
    ax.grid(True, alpha=0.3, linewidth=0.6)


def _save(fig, path: Path, dpi: int) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=dpi, format="png")
    os.replace(tmp, path)  # a watcher never sees half a PNG


def _smooth(y: np.ndarray) -> tuple[np.ndarray, int]:
    k = max(1, len(y) // 50)
    if k < 3:
        return y, 1
    kernel = np.ones(k) / k
    return np.convolve(y, kernel, mode="valid"), k


def _curve(ax, x: np.ndarray, y: np.ndarray, color: str, label: str) -> None:
    ys, k = _smooth(y)
    if k == 1:
        ax.plot(x, y, color=color, linewidth=1.2, label=label)
        return
    ax.plot(x, y, color=color, linewidth=0.6, alpha=0.3, label=f"{label} (raw)")
    ax.plot(x[k - 1:], ys, color=color, linewidth=1.5, label=f"{label} (mean of {k})")


def _iteration_axis(ax) -> None:
    ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 4))


def plot_loss_q(data: RunData, path: Path, cfg: ReportConfig) -> bool:
    """Fig 5: loss and mean Q per iteration, from the learner's Stats."""
    rows = [(v["updates"], v.get("loss", math.nan), v.get("mean_q", math.nan)) for _, v in data.learner
            if "updates" in v]
    arr = np.array(rows, float).reshape(-1, 3)
    arr = arr[np.isfinite(arr[:, 1]) | np.isfinite(arr[:, 2])]
    if not len(arr):
        return False
    fig = _figure(10, 3.4)
    for ax, col, color, name in zip(fig.subplots(1, 2), (1, 2), ("tab:red", "tab:blue"), ("loss", "mean Q"),
                                    strict=True):
        ok = np.isfinite(arr[:, col])
        _curve(ax, arr[ok, 0], arr[ok, col], color, name)
        _style(ax, f"{'Loss' if col == 1 else 'Mean Q-value'} during training", "iteration (gradient updates)",
               "TD loss" if col == 1 else "mean max_a Q(s, a) of the batch")
        _iteration_axis(ax)
        ax.legend(fontsize=8)
    fig.suptitle("Fig 5: loss and Q-value curves during training", fontsize=11)
    _save(fig, path, cfg.dpi)
    return True


_STREAM_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown")


def plot_evaluation(data: RunData, path: Path, cfg: ReportConfig) -> bool:
    """Fig 6: average steps, average reward and success rate at each evaluation, every evaluator."""
    if not data.streams:
        return False
    fig = _figure(13, 3.6)
    ax_steps, ax_reward, ax_success = fig.subplots(1, 3)
    ax_steps.axhspan(*PAPER_STEPS_BAND, color="tab:green", alpha=0.12, label="paper: 4-6 steps")
    ax_reward.axhline(PAPER_REWARD, color="tab:green", linestyle=":", linewidth=1.2, label="paper: about 0.5")
    ax_success.axhline(PAPER_SUCCESS, color="tab:green", linestyle=":", linewidth=1.2, label="paper: about 0.9")
    names = [data.primary] + [s for s in data.streams if s != data.primary]
    for i, name in enumerate(names):
        pts = data.streams[name]
        it = np.array([p.iteration for p in pts], float)
        color, style = _STREAM_COLORS[i % len(_STREAM_COLORS)], "-" if i == 0 else "--"
        kw = {"color": color, "linestyle": style, "marker": "o", "markersize": 3, "linewidth": 1.3}
        label = data.label(name)  # with its persons and capture variant
        ax_steps.plot(it, [p.avg_steps for p in pts], label=f"{label}: agent", **kw)
        oracle = np.array([p.oracle_steps for p in pts])
        if np.isfinite(oracle).any():
            ax_steps.plot(it, oracle, color=color, linestyle=":", linewidth=1.2, label=f"{label}: BFS oracle")
        ax_reward.plot(it, [p.avg_reward for p in pts], label=label, **kw)
        ax_success.plot(it, [p.success_rate for p in pts], label=label, **kw)
        first = first_success(pts, cfg.success_level)
        if first is not None:
            ax_success.axvline(first.iteration, color=color, alpha=0.4, linewidth=0.8)
    _style(ax_steps, "Average steps", "iteration", "steps per episode")
    _style(ax_reward, "Average reward", "iteration", "episode return")
    _style(ax_success, "Success rate", "iteration", "fraction of episodes")
    ax_success.set_ylim(-0.03, 1.03)
    for ax in (ax_steps, ax_reward, ax_success):
        _iteration_axis(ax)
        ax.legend(fontsize=7, loc="best")
    episodes = {p.n_episodes for pts in data.streams.values() for p in pts if p.n_episodes}
    per = f"{min(episodes)}" if len(episodes) == 1 else "greedy"
    fig.suptitle(f"Fig 6: testing curves ({per} episodes per evaluation)", fontsize=11)
    _save(fig, path, cfg.dpi)
    return True


def probe_axis(rig: str | None, n: int) -> tuple[np.ndarray, str, bool]:
    """x values of the probe states: arm y in [-0.5, 0.5] (21), ptz pan in [-pi/6, pi/6] (26), else index."""
    if rig == "arm" and n == 21:
        return np.linspace(-0.5, 0.5, 21), "y position (m)", False
    if rig == "ptz" and n == 26:
        return np.linspace(-math.pi / 6, math.pi / 6, 26), "pan (rad)", True
    return np.arange(n, dtype=float), "probe state", False


# Fig 7's pair of actions (0-based): the arm's are the paper's, +-0.1 m along Y, the probe row's own axis. Along
# the ptz probe row (pan) actions 1 and 2 (tilt) say little; its analogue is the pan pair +-4pi/75 (8 and 5).
FIG7_ACTIONS = {"arm": (0, 1), "ptz": (7, 4)}


def plot_probe_q(data: RunData, path: Path, cfg: ReportConfig) -> bool:
    """Fig 7: Q of the two actions along the probe row at several iterations (primary evaluator)."""
    pair = FIG7_ACTIONS.get(data.rig or "", (0, 1))
    pts = [p for p in data.streams.get(data.primary, [])
           if p.q_values is not None and p.q_values.shape[1] > max(pair)]
    if not pts:
        return False
    idx = np.unique(np.linspace(0, len(pts) - 1, min(len(pts), cfg.q_snapshots)).round().astype(int))
    chosen = [pts[i] for i in idx]
    fig = _figure(2.9 * len(chosen) + 0.6, 3.2)
    axes = np.atleast_1d(fig.subplots(1, len(chosen)))
    for ax, p in zip(axes, chosen, strict=True):
        x, xlabel, pan = probe_axis(data.rig, len(p.q_values))
        for a, color, marker in zip(pair, ("tab:blue", "tab:red"), ("o", "s"), strict=True):
            ax.plot(x, p.q_values[:, a], color=color, marker=marker, markersize=2.5, linewidth=1.2,
                    label=short_action_label(data.rig, a))
        _style(ax, f"iteration {p.iteration}", xlabel, "Q-value")
        if data.rig == "arm" and len(x) == 21:
            ax.axvline(0, color="gray", linewidth=0.8, alpha=0.6)  # the person stands at y = 0
        if pan:
            ax.set_xticks([-math.pi / 6, -math.pi / 12, 0, math.pi / 12, math.pi / 6],
                          ["-π/6", "-π/12", "0", "π/12", "π/6"])
    axes[0].legend(fontsize=7, loc="best")
    where = {"arm": "21 states along Y (z = 0.2 m, theta = 0)", "ptz": "26 pan positions at one tilt row"}
    fig.suptitle(f"Fig 7: Q-values of actions {pair[0] + 1} and {pair[1] + 1} on the "
                 f"{where.get(data.rig or '', 'probe states')}", fontsize=11)
    _save(fig, path, cfg.dpi)
    return True


def plot_episodes(data: RunData, episodes: list[ShownEpisode], path: Path, cfg: ReportConfig) -> bool:
    """Fig 8: each row one episode, drawn as `facefind inspect --episode` draws it (recording.episodes.fig8:
    the action and reward under each frame, the face box, the centre and the tau circle)."""
    if not episodes:
        return False
    rig = data.rig or "arm"
    shown = [EpisodeFrames(rig, e.actor, e.episode, e.frames, e.actions, e.rewards, e.terminated, e.truncated,
                           e.faces, True, e.weights_version) for e in episodes]
    tmp = path.with_name(f".{path.name}.tmp")
    fig8(shown, max_frames=cfg.max_frames, title="Fig 8: example episodes, one per row").save(tmp, format="png")
    os.replace(tmp, path)  # as _save: a watcher never sees half a PNG
    return True


def _time_unit(span_s: float) -> tuple[float, str]:
    if span_s > 3 * 3600:
        return 3600.0, "h"
    if span_s > 600:
        return 60.0, "min"
    return 1.0, "s"


def plot_throughput(data: RunData, path: Path, cfg: ReportConfig) -> bool:
    """env steps/s per actor, updates/s, replay ratio and weight staleness against wall time."""
    if not data.learner and not data.actors:
        return False
    last = max([t for t, _ in data.learner] + [t for rows in data.actors.values() for t, _ in rows])
    scale, unit = _time_unit(data.wall_s(last))
    fig = _figure(11, 6.2)
    (a_env, a_upd), (a_ratio, a_stale) = fig.subplots(2, 2)

    def series(rows, key):
        pts = [(data.wall_s(t) / scale, v[key]) for t, v in rows if key in v and math.isfinite(v[key])]
        return np.array(pts, float).reshape(-1, 2)

    def draw(ax, rows, key, label, color=None):
        s = series(rows, key)
        if len(s):
            ax.plot(s[:, 0], s[:, 1], linewidth=1.1, label=label, color=color)
        return len(s) > 0

    any_env = False
    for name, rows in data.actors.items():
        any_env |= draw(a_env, rows, "env_steps_per_s", name)
    if not data.actors:  # single-process trainer: its own (running average) rate
        any_env |= draw(a_env, data.learner, "env_steps_per_s", "trainer (single process)")
    drawn = {
        a_env: any_env,
        a_upd: draw(a_upd, data.learner, "updates_per_s", "learner", "tab:blue"),
        a_ratio: draw(a_ratio, data.learner, "replay_ratio", "measured", "tab:blue"),
        a_stale: draw(a_stale, data.learner, "staleness", "learner", "tab:purple"),
    }
    target = series(data.learner, "replay_ratio_target")
    if len(target):
        a_ratio.plot(target[:, 0], target[:, 1], color="gray", linestyle="--", linewidth=1, label="target")
    for ax, title, ylabel in ((a_env, "Env steps per second", "env steps / s"),
                              (a_upd, "Learner updates per second", "updates / s"),
                              (a_ratio, "Replay ratio", "samples / inserted transition"),
                              (a_stale, "Weight staleness", "updates behind the learner")):
        _style(ax, title, f"wall time ({unit})", ylabel)
        if drawn[ax]:
            ax.legend(fontsize=7, loc="best")
            if ax in (a_env, a_upd):
                ax.set_ylim(bottom=0)
        else:
            ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", color="gray")
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle("Throughput over time", fontsize=11)
    _save(fig, path, cfg.dpi)
    return True


# ---------------------------------------------------------------------------------------------------------
# report.md


def first_success(points: list[EvalPoint], level: float) -> EvalPoint | None:
    return next((p for p in points if p.success_rate >= level), None)


def _f(v: float | None, digits: int = 3) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _duration(s: float) -> str:
    return f"{s:.1f} s ({int(s // 3600)}:{int(s % 3600 // 60):02d}:{int(s % 60):02d})"


def results_table(data: RunData, cfg: ReportConfig) -> list[str]:
    names = [data.primary] + [s for s in data.streams if s != data.primary]
    level = f"{cfg.success_level:g}"
    rows: list[tuple[str, str, list[str]]] = []
    cols: dict[str, dict[str, str]] = {}
    for name in names:
        pts = data.streams[name]
        final = pts[-1]
        best = max(pts, key=lambda p: p.success_rate)
        first = first_success(pts, cfg.success_level)
        cols[name] = {
            ROW_ITERATION: str(final.iteration), ROW_SUCCESS: _f(final.success_rate),
            ROW_STEPS: _f(final.avg_steps), ROW_REWARD: _f(final.avg_reward), ROW_ORACLE: _f(final.oracle_steps),
            ROW_GAP: _f(final.gap), ROW_BEST: f"{_f(best.success_rate)} (iteration {best.iteration})",
            ROW_ITERS_TO: str(first.iteration) if first else "not reached",
            ROW_TIME_TO: _duration(data.wall_s(first.t)) if first else "not reached",
            ROW_EVALS: str(len(pts)),
        }
    paper = {ROW_ITERATION: "-", ROW_SUCCESS: "about 0.9", ROW_STEPS: "4-6 (steady)", ROW_REWARD: "about 0.5",
             ROW_ORACLE: "not reported", ROW_GAP: "not reported", ROW_BEST: "about 0.9",
             ROW_ITERS_TO: "not stated", ROW_TIME_TO: "not stated", ROW_EVALS: f"one per {PAPER_EVAL_EVERY} iterations"}
    for label in paper:
        rows.append((label.replace("0.9", level), paper[label], [cols[n][label] for n in names]))
    out = ["| metric | paper | " + " | ".join(data.label(n) for n in names) + " |",
           "|---|---|" + "---|" * len(names)]
    out += [f"| {label} | {p} | " + " | ".join(vals) + " |" for label, p, vals in rows]
    return out


def held_out_lines(data: RunData) -> list[str]:
    """The held-out-person result: what an evaluator on persons never trained on saw."""
    out = []
    for name in (n for n in data.streams if data.is_held_out(n)):
        pts = data.streams[name]
        final, best = pts[-1], max(pts, key=lambda p: p.success_rate)
        who = f"persons {data.persons[name][0]}" if name in data.persons else "its persons"
        if name in data.variants:
            who += f", capture variant {data.variants[name]}"
        out.append(f"- **Held-out persons** (`{name}`, {who}, none of them trained on): at iteration "
                   f"{final.iteration} success {_f(final.success_rate)}, average steps {_f(final.avg_steps)}, "
                   f"average reward {_f(final.avg_reward)}, oracle {_f(final.oracle_steps)}, gap {_f(final.gap)}; "
                   f"best success {_f(best.success_rate)} at iteration {best.iteration}.")
    return ["", *out] if out else []


def _last(rows: list[tuple[int, dict[str, float]]], key: str) -> float | None:
    for _, v in reversed(rows):
        if key in v and math.isfinite(v[key]):
            return v[key]
    return None


def _median(rows: list[tuple[int, dict[str, float]]], key: str) -> float | None:
    vals = [v[key] for _, v in rows if key in v and math.isfinite(v[key])]
    return float(np.median(vals)) if vals else None


def training_table(data: RunData) -> list[str]:
    out = ["| quantity | value |", "|---|---|"]
    L = data.learner
    for label, value in (("learner updates (last Stats)", _last(L, "updates")),
                         ("env steps (learner's count)", _last(L, "env_steps")),
                         ("replay size (last)", _last(L, "replay_size")),
                         ("loss (last)", _last(L, "loss")), ("mean Q (last)", _last(L, "mean_q")),
                         ("updates/s (median)", _median(L, "updates_per_s")),
                         ("replay ratio (median)", _median(L, "replay_ratio")),
                         ("weight staleness, updates (median)", _median(L, "staleness"))):
        if value is None:
            continue
        if label.startswith(("learner updates", "env steps", "replay size")):
            out.append(f"| {label} | {int(value)} |")
        else:
            out.append(f"| {label} | {_f(value, 4 if 'loss' in label or 'Q' in label else 2)} |")
    for name, rows in data.actors.items():
        rate = _median(rows, "env_steps_per_s")
        out.append(f"| {name}: env steps/s (median) | {_f(rate, 1)} |")
    if data.episodes:
        last = data.episodes[-100:]
        out.append(f"| training episodes recorded | {len(data.episodes)} |")
        out.append(f"| training success, last {len(last)} episodes | {_f(float(np.mean([e.success for e in last])))} |")
    return out if len(out) > 2 else []


def recording_notes(data: RunData) -> list[str]:
    notes = []
    for f in data.files:
        if f.not_mcap:
            notes.append(f"{f.path.name}: {f.error}; skipped")
        elif not f.finished:
            end = f"; readable data ends at wall time {_duration(data.wall_s(f.last_ns))}" if f.last_ns else ""
            notes.append(f"{f.path.name} is truncated or still being written ({f.error or 'no footer'}): what "
                         f"follows its last complete chunk is not in this report{end}")
        dropped = sum(f.recorder_drops.values())
        if dropped:
            notes.append(f"{f.path.name}: the recorder dropped {dropped} messages (queue full): "
                         f"{dict(sorted(f.recorder_drops.items()))}")
        bad = sum(f.undecodable.values())
        if bad:
            notes.append(f"{f.path.name}: {bad} messages could not be decoded ({dict(f.undecodable)}); skipped")
    return notes


def write_report(data: RunData, out_dir: Path, cfg: ReportConfig = ReportConfig(), title: str = "") -> dict:
    """Draws every figure the data allows into out_dir and writes report.md; returns what was drawn."""
    out_dir.mkdir(parents=True, exist_ok=True)
    missing = recording_notes(data) + list(data.notes)
    drawn: dict[str, bool] = {}
    # Fig 5
    drawn[FIG5] = plot_loss_q(data, out_dir / FIG5, cfg)
    if not drawn[FIG5]:
        missing.append("Fig 5: no learner Stats with a finite loss or mean Q (facefind/<rig>/stats/learner)")
    # Fig 6, 7
    drawn[FIG6] = plot_evaluation(data, out_dir / FIG6, cfg)
    if not drawn[FIG6]:
        missing.append("Fig 6 and the results table: no evaluations (no EvalResult on facefind/<rig>/eval "
                       "and no evaluator Stats)")
    drawn[FIG7] = plot_probe_q(data, out_dir / FIG7, cfg)
    if drawn[FIG6] and not drawn[FIG7]:
        missing.append(f"Fig 7: the evaluations of {data.primary} carry no probe Q-values (EvalResult.q_values)")
    elif drawn[FIG7]:
        q = [p.q_values for p in data.streams[data.primary] if p.q_values is not None]
        if any(not np.isfinite(x).all() for x in q):
            missing.append("Fig 7: some probe Q-values are not finite (divergence); those points are not drawn")
        if data.rig in ("arm", "ptz") and probe_axis(data.rig, len(q[0]))[1] == "probe state":
            missing.append(f"Fig 7: {len(q[0])} probe states, not the {data.rig} rig's probe row; x is the index")
    # Fig 8
    episodes = complete_episodes(data)
    shown = pick_episodes(episodes, cfg.episodes)
    drawn[FIG8] = plot_episodes(data, shown, out_dir / FIG8, cfg)
    if not data.segments:
        missing.append("Fig 8: no Transitions recorded (facefind/<rig>/transitions/<actor>)")
    elif not shown:
        missing.append(f"Fig 8: no complete successful episode among the last {len(data.segments)} Transitions")
    elif all(e.faces is None for e in shown):
        missing.append("Fig 8: the Transitions carry no face boxes (`faces`); frames are drawn without them")
    # Throughput
    drawn[THROUGHPUT] = plot_throughput(data, out_dir / THROUGHPUT, cfg)
    if not data.actors:
        own = any("env_steps_per_s" in v for _, v in data.learner)
        missing.append("throughput: no actor Stats" + (" (single-process run: the trainer's own env steps/s "
                                                        "is drawn)" if own else ""))
    if not data.learner:
        missing.append("throughput: no learner Stats (updates/s, replay ratio, staleness)")
    if data.learner and all("staleness" not in v for _, v in data.learner):
        missing.append("throughput: the learner Stats have no staleness (single-process runs have none)")

    lines = [f"# facefind run report{': ' + title if title else ''}", ""]
    span = max((f.last_ns for f in data.files if f.last_ns), default=None)
    lines.append(f"Rig: **{data.rig or 'unknown'}**. Recording: {len(data.files)} MCAP file(s), "
                 f"{sum(f.messages for f in data.files)} messages, wall time "
                 f"{_duration(data.wall_s(span)) if span else 'n/a'} (wall time 0 = the first recorded message). "
                 f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')}.")
    lines += ["", RESULTS_HEADING, ""]
    if data.streams:
        lines.append(f"Final evaluation of each evaluator (columns; `{data.primary}` is the main one) against "
                     "the paper's section 4.1. Oracle mean steps = BFS optimum on the same starts "
                     "(avg steps / optimality gap when only the gap is known).")
        lines += ["", *results_table(data, cfg)]
        lines += held_out_lines(data)
    else:
        lines.append("No evaluations in the recording.")
    table = training_table(data)
    if table:
        lines += ["", "## Training", "", *table]
    lines += ["", "## Figures", ""]
    pair = FIG7_ACTIONS.get(data.rig or "", (0, 1))
    captions = {FIG5: "Fig 5: loss and mean Q-value per iteration (learner Stats).",
                FIG6: "Fig 6: average steps, average reward and success rate at each evaluation; green: the "
                      "paper's values; dotted: the BFS oracle's mean steps.",
                FIG7: f"Fig 7: Q-values of actions {pair[0] + 1} and {pair[1] + 1} on the probe states at several "
                      "iterations.",
                FIG8: "Fig 8: example episodes, one per row, the action taken under each frame.",
                THROUGHPUT: "Throughput: env steps/s per actor, updates/s, replay ratio and weight staleness."}
    for name in FIGURES:
        if drawn[name]:
            lines += [f"![{captions[name].split(':')[0]}]({name})", "", captions[name], ""]
        else:
            lines += [f"_{captions[name].split(':')[0]}: not drawn (see Missing)._", ""]
    if shown:
        lines += ["### Episodes in Fig 8", "", "| row | actor | episode | steps | return | weights version | "
                  "wall time |", "|---|---|---|---|---|---|---|"]
        for i, e in enumerate(shown, 1):
            lines.append(f"| {i} | {e.actor} | {e.episode} | {len(e.actions)} | {_f(float(e.rewards.sum()), 2)} | "
                         f"{e.weights_version} | {_duration(data.wall_s(e.t))} |")
        lines.append("")
    lines += ["## Missing", ""]
    lines += [f"- {m}" for m in missing] if missing else ["Nothing: every figure and number had its data."]
    lines += ["", "## Recording", "", "| file | messages | complete | stopped because |", "|---|---|---|---|"]
    for f in data.files:
        lines.append(f"| {f.path.name} | {f.messages} | {'yes' if f.finished else 'no'} | {f.error or '-'} |")
    report = out_dir / REPORT
    tmp = report.with_name(f".{REPORT}.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, report)
    return {"drawn": drawn, "missing": missing, "episodes": shown}


# ---------------------------------------------------------------------------------------------------------
# Command


def report(run: Path, out: Path | None = None, cfg: ReportConfig = ReportConfig(),
           cache: dict | None = None) -> tuple[RunData, dict]:
    """Reads the run (re-using `cache` entries of files whose size and mtime did not change) and writes
    the report. Returns the data and write_report's summary."""
    run = Path(run)
    files = recording_files(run)
    reads = []
    for path in files:
        st = path.stat()
        stamp = (st.st_size, st.st_mtime_ns)
        hit = cache.get(path) if cache is not None else None
        if hit is not None and hit[0] == stamp:
            reads.append(hit[1])
            continue
        read = read_file(path, cfg)
        if cache is not None:
            cache[path] = (stamp, read)
        reads.append(read)
    data = merge(reads, cfg)
    if cache is not None:  # the Fig 8 window only moves forward: older files' segments are never needed again
        kept = {id(seg) for _, seg in data.segments}
        for _, read in cache.values():
            if read.segments and not any(id(s) in kept for _, s in read.segments):
                read.segments.clear()
    out_dir = Path(out) if out is not None else (run if run.is_dir() else run.parent)
    summary = write_report(data, out_dir, cfg, title=run.name)
    return data, summary


def status_line(data: RunData) -> str:
    msgs = sum(f.messages for f in data.files)
    parts = [time.strftime("%H:%M:%S"), f"{len(data.files)} file(s), {msgs} msgs"]
    upd = _last(data.learner, "updates")
    if upd is not None:
        parts.append(f"updates {int(upd)}")
    if data.primary:
        p = data.streams[data.primary][-1]
        parts.append(f"eval @{p.iteration}: success {p.success_rate:.2f}, steps {p.avg_steps:.1f}")
    return " | ".join(parts)


def _stamps(run: Path) -> tuple:
    return tuple((p, p.stat().st_size, p.stat().st_mtime_ns) for p in recording_files(run))


def watch(run: Path, out: Path | None, interval: float, cfg: ReportConfig = ReportConfig(),
          rounds: int | None = None, stream=None) -> int:
    """Refreshes the report every `interval` seconds until Ctrl-C (or `rounds` rounds). Files that did not
    change since the last round are not read again, and nothing is redrawn when no file changed."""
    stream = stream or sys.stdout
    cache: dict = {}
    seen: tuple | None = None
    line = ""
    n = 0
    try:
        while rounds is None or n < rounds:
            try:
                stamps = _stamps(run)
                if stamps != seen:
                    data, _ = report(run, out, cfg, cache)
                    seen, line = stamps, status_line(data)
                    status = line
                else:
                    status = f"{line} | no new data"
            except FileNotFoundError as e:  # the recorder has not written its first file yet
                status = f"{time.strftime('%H:%M:%S')} | waiting: {e}"
            n += 1
            stream.write(f"\r{status[:160]:<160}")
            stream.flush()
            if rounds is None or n < rounds:
                time.sleep(interval)
    except KeyboardInterrupt:
        pass
    stream.write("\n")
    return 0


def _run(args) -> int:
    cfg = ReportConfig(episodes=args.episodes, rig=args.rig)
    try:
        if args.watch:
            return watch(args.run, args.out, args.interval, cfg)
        data, summary = report(args.run, args.out, cfg)
    except FileNotFoundError as e:
        print(f"facefind report: error: {e}", file=sys.stderr)
        return 2
    out_dir = Path(args.out) if args.out else (args.run if args.run.is_dir() else args.run.parent)
    drawn = [name for name, ok in summary["drawn"].items() if ok]
    print(f"report: {out_dir / REPORT} ({len(drawn)} figures: {', '.join(drawn) or 'none'})")
    for m in summary["missing"]:
        print(f"  missing: {m}")
    return 0


def add_report_parser(sub) -> argparse.ArgumentParser:
    """Registers `facefind report` on an argparse subparsers object."""
    from facefind_common.utils import cliargs

    r = sub.add_parser("report", help="figures (paper Figs 5-8, throughput) and report.md from a run's recording")
    r.add_argument("run", type=cliargs.recording,
                   help="run folder with *.mcap (rotated recording-NNNN.mcap) or one MCAP file")
    r.add_argument("--out", type=cliargs.out_dir, default=None, help="output folder (default: the run folder)")
    r.add_argument("--watch", action="store_true", help="refresh the figures every --interval seconds (Ctrl-C)")
    r.add_argument("--interval", type=cliargs.positive_seconds, default=30.0,
                   help="--watch: seconds between refreshes")
    r.add_argument("--episodes", type=cliargs.nonnegative_int, default=ReportConfig.episodes,
                   help="Fig 8: episodes to show")
    r.add_argument("--rig", choices=wire.RIGS, default=None, help="only this rig's messages (default: all)")
    r.set_defaults(func=_run)
    return r


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m facefind_common.report.figures")
    add_report_parser(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(["report", *(argv if argv is not None else sys.argv[1:])])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
