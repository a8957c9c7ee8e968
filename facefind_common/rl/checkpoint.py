"""Checkpoints and weights files as safetensors: tensors plus JSON metadata, nothing pickled.

A checkpoint is one file, <dir>/checkpoint.safetensors, written atomically (temp file + rename):
  tensors   online/<param>, target/<param>, optim/<i>/<key> (Adam's per-parameter state), rng/torch
  metadata  "format" and "meta": JSON with the network fingerprint, the config, the counters, the
            optimiser's param_groups, the Python and NumPy RNG states, and a SHA-256 over every tensor
            (safetensors checks its header, not the data; the digest catches flipped or replaced bytes).
A checkpoint from another architecture or an incompatible config is refused with CheckpointError saying
which fields differ, before anything is loaded.

The learner is duck-typed (online, target, optimizer, updates, fingerprint) so that this module does not
import dqn.py, which imports it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import random
import threading
from pathlib import Path

import numpy as np
import safetensors
import safetensors.torch
import torch

from facefind_common.rl.network import fingerprint

FORMAT = "facefind-dqn-checkpoint/1"
FILENAME = "checkpoint.safetensors"


class CheckpointError(ValueError):
    """A checkpoint or weights file that cannot be used; the message says why."""


class NonFiniteCheckpoint(CheckpointError):
    """A checkpoint or network holding NaN or infinite values; refused, the previous one is kept."""


def nonfinite(tensors: dict[str, torch.Tensor]) -> list[str]:
    """Names of the floating tensors that hold a NaN or an infinity."""
    return [k for k, t in tensors.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]


def checkpoint_path(directory: str | Path) -> Path:
    return Path(directory) / FILENAME


def online_weights(path: str | Path) -> tuple[dict[str, torch.Tensor], int]:
    """The online network's tensors and update count from a checkpoint: its file, its folder, or the run
    folder holding checkpoint/ (what `facefind train` and the learner write). Checked like `read`."""
    path = Path(path)
    for candidate in (path, checkpoint_path(path), checkpoint_path(path / "checkpoint")):
        if candidate.is_file():
            path = candidate
            break
    tensors, meta = read(path)
    online = {k.split("/", 1)[1]: v for k, v in tensors.items() if k.startswith("online/")}
    if not online:
        raise CheckpointError(f"{path}: no online network in this checkpoint")
    return online, int(meta.get("counters", {}).get("updates", 0))


def save(directory: str | Path, learner, config: dict, counters: dict, rng: np.random.Generator) -> Path:
    """Write the learner, counters and RNG states (python, numpy `rng`, torch) to <directory>/checkpoint."""
    return write(directory, *snapshot(learner, config, counters, rng))


def snapshot(learner, config: dict, counters: dict, rng: np.random.Generator) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, meta) of a checkpoint, every tensor a copy: training may go on while `write` saves them
    (on another thread: BackgroundWriter). The replay is not in a checkpoint (a resumed learner refills it)."""
    tensors: dict[str, torch.Tensor] = {}
    for prefix, net in (("online", learner.online), ("target", learner.target)):
        for name, t in net.state_dict().items():
            tensors[f"{prefix}/{name}"] = t.detach().cpu().contiguous().clone()
    opt = learner.optimizer.state_dict()
    scalars: dict[str, dict] = {}
    for i, state in opt["state"].items():
        for key, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optim/{i}/{key}"] = value.detach().cpu().contiguous().clone()
            else:
                scalars.setdefault(str(i), {})[key] = value
    tensors["rng/torch"] = torch.get_rng_state()
    py_version, py_state, py_gauss = random.getstate()
    meta = {
        "fingerprint": learner.fingerprint,
        "config": json.loads(json.dumps(config)),  # a deep copy
        "counters": {**counters, "updates": learner.updates},
        "optim_param_groups": json.loads(json.dumps(opt["param_groups"])),
        "optim_state_scalars": scalars,
        "rng_python": [py_version, list(py_state), py_gauss],
        "rng_numpy": rng.bit_generator.state,
    }
    return tensors, meta


def write(directory: str | Path, tensors: dict[str, torch.Tensor], meta: dict) -> Path:
    """Atomically write a `snapshot` to <directory>/checkpoint.safetensors: a temp file, fsync, rename. A
    process killed at any moment leaves the previous checkpoint whole (and perhaps a stray .tmp). Tensors
    that are not all finite are refused (NonFiniteCheckpoint) before anything is written: a diverged network
    never replaces the previous checkpoint, so a restart resumes from weights that work."""
    bad = nonfinite(tensors)
    if bad:
        raise NonFiniteCheckpoint(f"not writing a checkpoint with non-finite values in {', '.join(bad[:3])}"
                                  f"{' ...' if len(bad) > 3 else ''}: the previous one stays")
    path = checkpoint_path(directory)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {**meta, "tensor_sha256": _digest(tensors)}
    tmp = path.with_suffix(".tmp")
    safetensors.torch.save_file(tensors, str(tmp), metadata={"format": FORMAT, "meta": json.dumps(meta)})
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())  # the data is on disk before the rename makes it the checkpoint
    os.replace(tmp, path)
    return path


class BackgroundWriter:
    """Writes checkpoint snapshots on a thread, one at a time, so that the update loop only pays for the
    tensor copies (bench/checkpoint_stall.py). `submit` while a write is still running skips the new one
    (the next one comes soon); `wait` before a final synchronous save."""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        self.written = 0
        self.skipped = 0
        self.error: BaseException | None = None  # the last failed write's (the learner logs it, training goes on)
        self._thread: threading.Thread | None = None

    @property
    def busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def submit(self, tensors: dict[str, torch.Tensor], meta: dict) -> bool:
        if self.busy:
            self.skipped += 1
            return False
        self._thread = threading.Thread(target=self._write, args=(tensors, meta), name="checkpoint", daemon=True)
        self._thread.start()
        return True

    def _write(self, tensors: dict[str, torch.Tensor], meta: dict) -> None:
        with contextlib.suppress(OSError, AttributeError):  # Linux: a thread has its own nice value
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)  # the updates go first on a busy CPU
        try:
            write(self.directory, tensors, meta)
            self.written += 1
        except (OSError, NonFiniteCheckpoint) as e:  # a full disk must not end training; the next one tries again
            self.error = e

    def wait(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)


def save_online(directory: str | Path, net: torch.nn.Module, updates: int, counters: dict) -> Path:
    """Write only the online network (what the evaluator holds) to <directory>/checkpoint, in the checkpoint
    format so that `online_weights` and --weights read it; `load` refuses it (no optimiser to resume)."""
    path = checkpoint_path(directory)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {f"online/{k}": v.detach().cpu().contiguous().clone() for k, v in net.state_dict().items()}
    meta = {"fingerprint": fingerprint(net), "weights_only": True, "counters": {**counters, "updates": updates},
            "tensor_sha256": _digest(tensors)}
    tmp = path.with_suffix(".tmp")
    safetensors.torch.save_file(tensors, str(tmp), metadata={"format": FORMAT, "meta": json.dumps(meta)})
    os.replace(tmp, path)
    return path


def eval_key(result: dict) -> tuple[float, float]:
    """How a `best` checkpoint is chosen: success rate, then fewer average steps (NaN: never best)."""
    return float(result.get("success_rate", math.nan)), -float(result.get("avg_steps", math.nan))


def best_key(directory: str | Path) -> tuple[float, float] | None:
    """eval_key of the evaluation a <directory> best checkpoint was kept for; None when there is none."""
    path = checkpoint_path(directory)
    if not path.is_file():
        return None
    kept = read(path)[1].get("counters", {}).get("eval", {})
    return float(kept.get("success_rate", -1.0)), -float(kept.get("avg_steps", math.inf))


def read(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, meta) of a checkpoint file, or CheckpointError if it is missing, corrupt or foreign."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        with safetensors.safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is not a dict)
    except safetensors.SafetensorError as e:
        raise CheckpointError(f"{path} is not a readable safetensors file (truncated or corrupt?): {e}") from e
    if header.get("format") != FORMAT:
        raise CheckpointError(f"{path}: format {header.get('format')!r}, expected {FORMAT!r}")
    try:
        meta = json.loads(header["meta"])
    except (KeyError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: metadata is not valid JSON ({e})") from e
    if meta.get("tensor_sha256") != _digest(tensors):
        raise CheckpointError(f"{path}: tensor data does not match its SHA-256 (corrupt file)")
    return tensors, meta


def load(directory: str | Path, learner, config: dict, mutable: frozenset[str] = frozenset(),
         rng: np.random.Generator | None = None) -> dict:
    """Restore learner (weights, target, optimiser, updates) and RNG states; returns the counters.

    Refused (CheckpointError) when the network fingerprint differs or a config field outside `mutable`
    differs; nothing is modified then.
    """
    path = checkpoint_path(directory)
    tensors, meta = read(path)
    if meta.get("weights_only"):
        raise CheckpointError(f"{path} holds the online network only (an evaluator's best weights): it cannot "
                              "resume training; act with it (--weights)")
    if meta["fingerprint"] != learner.fingerprint:
        raise CheckpointError(f"{path}: network fingerprint {meta['fingerprint']} differs from this "
                              f"learner's {learner.fingerprint} (another architecture, e.g. dueling on/off)")
    diffs = config_differences(meta["config"], config, mutable)
    if diffs:
        saved = meta["config"]
        resume = " ".join(f"--set {k}={str(saved[k]).lower() if isinstance(saved[k], bool) else saved[k]}"
                          for k in _differing_keys(saved, config, mutable) if k in saved)
        hint = f" (to resume it as it was: {resume})" if resume else ""
        raise CheckpointError(f"{path}: config differs from the checkpoint's in fields that a resumed run must "
                              f"keep: {'; '.join(diffs)}{hint}")

    for prefix, net in (("online", learner.online), ("target", learner.target)):
        own = {k[len(prefix) + 1:]: v for k, v in tensors.items() if k.startswith(prefix + "/")}
        net.load_state_dict(own, strict=True)
    # Optimiser state takes its parameter's memory layout (channels_last for the conv weights). Fused Adam
    # walks param, grad and state as flat memory, so state saved contiguous and loaded as is would be
    # applied to the wrong elements.
    params = [p for group in learner.optimizer.param_groups for p in group["params"]]
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        if key.startswith("optim/"):
            _, i, name = key.split("/", 2)
            p = params[int(i)]
            if value.shape == p.shape:
                value = torch.empty_like(p, dtype=value.dtype).copy_(value)
            state.setdefault(int(i), {})[name] = value
    for i, scalars in meta["optim_state_scalars"].items():
        state.setdefault(int(i), {}).update(scalars)
    groups = [{k: (tuple(v) if isinstance(v, list) and k != "params" else v) for k, v in g.items()}
              for g in meta["optim_param_groups"]]
    # Which kernel runs the update (fused_adam, a resume-mutable speed field) is this run's choice, not the
    # checkpoint's: load_state_dict would otherwise bring back the saved run's fused/foreach setting.
    for group, live in zip(groups, learner.optimizer.param_groups, strict=False):  # a mismatch: load_state_dict says so
        for k in ("fused", "foreach"):
            if k in live:
                group[k] = live[k]
    learner.optimizer.load_state_dict({"state": state, "param_groups": groups})
    learner.updates = int(meta["counters"]["updates"])

    torch.set_rng_state(tensors["rng/torch"])
    version, py_state, gauss = meta["rng_python"]
    random.setstate((version, tuple(py_state), gauss))
    if rng is not None:
        saved = meta["rng_numpy"]
        if saved["bit_generator"] != type(rng.bit_generator).__name__:
            raise CheckpointError(f"{path}: numpy bit generator {saved['bit_generator']} != "
                                  f"{type(rng.bit_generator).__name__}")
        rng.bit_generator.state = saved
    return {k: v for k, v in meta["counters"].items() if k != "updates"}


def resume_config(directory: str | Path, config, explicit: frozenset[str], mutable: frozenset[str]):
    """(config, adopted): config with the checkpoint's value for each field that a resumed run must keep and
    the command line did not set (`explicit`), so that a checkpoint written under older defaults resumes
    as it was instead of being refused; adopted lists them as 'field=value'. An unreadable checkpoint
    changes nothing (load() then says what is wrong with it)."""
    try:
        saved = read(checkpoint_path(directory))[1]["config"]
    except (CheckpointError, KeyError):
        return config, []
    current = config.to_dict()
    keep = {k: saved[k] for k in _differing_keys(saved, current, mutable | explicit) if k in saved and k in current}
    return dataclasses.replace(config, **keep), [f"{k}={v}" for k, v in keep.items()]


def config_differences(saved: dict, current: dict, mutable: frozenset[str] = frozenset()) -> list[str]:
    """'field: saved -> current' for each field that differs and is not in `mutable`."""
    return [f"{k}: {saved.get(k, '<absent>')!r} -> {current.get(k, '<absent>')!r}"
            for k in _differing_keys(saved, current, mutable)]


def _differing_keys(saved: dict, current: dict, mutable: frozenset[str]) -> list[str]:
    return [k for k in sorted(set(saved) | set(current)) if k not in mutable
            and _jsonable(saved.get(k, "<absent>")) != _jsonable(current.get(k, "<absent>"))]


def _jsonable(value):
    return json.loads(json.dumps(value))  # tuples -> lists, so a round-tripped config compares equal


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for key in sorted(tensors):
        t = tensors[key].detach().cpu().contiguous()
        h.update(f"{key}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy())  # the buffer itself: no copy
    return h.hexdigest()
