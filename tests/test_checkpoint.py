import json
import random
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from facefind_common.rl import checkpoint as ckpt
from facefind_common.rl.dqn import DQNConfig, DQNLearner
from facefind_common.rl.network import QNetwork, fingerprint
from facefind_common.rl.replay_memory import Batch


def batch(seed: int) -> Batch:
    rng = np.random.default_rng(seed)
    return Batch(obs=rng.integers(0, 256, (8, 84, 84), dtype=np.uint8), actions=rng.integers(0, 8, 8),
                 rewards=rng.standard_normal(8).astype(np.float32),
                 next_obs=rng.integers(0, 256, (8, 84, 84), dtype=np.uint8),
                 terminated=rng.random(8) < 0.3, truncated=np.zeros(8, bool), n_steps=np.ones(8, np.int64),
                 indices=np.arange(8), stamps=np.arange(8), is_weights=np.ones(8, np.float32),
                 weights_version=np.zeros(8, np.int64))


def trained_learner(cfg: DQNConfig, seed: int = 0, steps: int = 3) -> DQNLearner:
    torch.manual_seed(seed)
    learner = DQNLearner(cfg)
    for i in range(steps):
        learner.update(batch(i))
    return learner


def params(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def assert_same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


CFG = DQNConfig(target_update_period=2)


def test_round_trip_is_bit_exact_and_training_continues_identically(tmp_path):
    learner = trained_learner(CFG)
    rng = np.random.default_rng(42)
    rng.random(3)
    random.seed(7)
    torch.manual_seed(9)
    ckpt.save(tmp_path, learner, CFG.to_dict(), {"env_steps": 123, "episodes": 9}, rng)
    draws = (random.random(), rng.random(4), torch.rand(3))

    restored = trained_learner(CFG, seed=1, steps=1)  # other weights, other optimiser state
    rng2 = np.random.default_rng(0)
    random.seed(0)
    torch.manual_seed(0)
    counters = ckpt.load(tmp_path, restored, CFG.to_dict(), rng=rng2)
    assert counters == {"env_steps": 123, "episodes": 9}
    assert restored.updates == learner.updates == 3
    assert_same(params(restored.online), params(learner.online))
    assert_same(params(restored.target), params(learner.target))
    a, b = learner.optimizer.state_dict(), restored.optimizer.state_dict()
    assert a["param_groups"] == b["param_groups"]
    for i in a["state"]:
        assert_same(a["state"][i], b["state"][i])
    assert random.random() == draws[0]
    np.testing.assert_array_equal(rng2.random(4), draws[1])
    assert torch.equal(torch.rand(3), draws[2])

    for i in range(3):  # the next updates (incl. a target sync) are bit-identical too
        learner.update(batch(10 + i))
        restored.update(batch(10 + i))
    assert_same(params(restored.online), params(learner.online))
    assert_same(params(restored.target), params(learner.target))


def test_file_is_plain_safetensors_with_json_metadata(tmp_path):
    path = ckpt.save(tmp_path, trained_learner(CFG, steps=1), CFG.to_dict(), {}, np.random.default_rng())
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    assert header["__metadata__"]["format"] == ckpt.FORMAT
    meta = json.loads(header["__metadata__"]["meta"])
    assert meta["config"] == CFG.to_dict() and meta["counters"]["updates"] == 1
    assert {"online/features.0.weight", "target/head.2.bias", "optim/0/exp_avg", "rng/torch"} <= set(header)


@pytest.mark.parametrize("damage, message", [
    (lambda d: d[: len(d) // 2], "truncated or corrupt"),
    (lambda d: b"\x00garbage" * 100, "truncated or corrupt"),
    (lambda d: d[:-100] + bytes(100), "SHA-256"),  # header intact, tensor bytes replaced
    (lambda d: b"", "truncated or corrupt"),
])
def test_corrupt_files_are_refused_with_a_clear_error(tmp_path, damage, message):
    learner = trained_learner(CFG, steps=1)
    path = ckpt.save(tmp_path, learner, CFG.to_dict(), {}, np.random.default_rng())
    path.write_bytes(damage(path.read_bytes()))
    before = params(learner.online)
    with pytest.raises(ckpt.CheckpointError, match=message):
        ckpt.load(tmp_path, learner, CFG.to_dict())
    assert_same(params(learner.online), before)


def test_missing_checkpoint_is_refused(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint"):
        ckpt.load(tmp_path, DQNLearner(CFG), CFG.to_dict())


def test_other_architecture_is_refused(tmp_path):
    ckpt.save(tmp_path, trained_learner(CFG, steps=1), CFG.to_dict(), {}, np.random.default_rng())
    dueling = DQNConfig(target_update_period=2, dueling=True)
    with pytest.raises(ckpt.CheckpointError, match="fingerprint"):
        ckpt.load(tmp_path, DQNLearner(dueling), dueling.to_dict())


def test_incompatible_config_is_refused_but_bookkeeping_may_change(tmp_path):
    ckpt.save(tmp_path, trained_learner(CFG, steps=1), CFG.to_dict(), {"env_steps": 5}, np.random.default_rng())
    changed = DQNConfig(target_update_period=2, gamma=0.99, n_step=3)
    with pytest.raises(ckpt.CheckpointError, match=r"gamma: 0\.9 -> 0\.99.*n_step: 1 -> 3.*"
                       r"to resume it as it was: --set gamma=0\.9 --set n_step=1\)"):
        ckpt.load(tmp_path, DQNLearner(changed), changed.to_dict(), DQNConfig.RESUME_MUTABLE)
    longer = DQNConfig(target_update_period=2, total_env_steps=10**6, eval_every_updates=7)
    assert ckpt.load(tmp_path, DQNLearner(longer), longer.to_dict(), DQNConfig.RESUME_MUTABLE) == {"env_steps": 5}


def test_one_architecture_fingerprint_on_the_wire_and_on_disk(tmp_path):
    # Weights.arch is what a checkpoint stores; the shipped files keep the format they were written in.
    from facefind_common.transport import wire

    net = QNetwork()
    assert wire.Weights.from_state_dict(net.state_dict(), version=1, run="r").arch == fingerprint(net)
    assert fingerprint(net) != fingerprint(QNetwork(dueling=True))
    shipped = Path(ckpt.__file__).resolve().parents[1] / "pretrained" / "arm.safetensors"
    assert ckpt.read(shipped)[1]["fingerprint"] == fingerprint(net) == "444c88401adb44e2"


def test_restored_optimiser_state_takes_the_parameter_layout(tmp_path):
    # Fused Adam walks param, grad and state as flat memory: state restored contiguous next to a
    # channels_last conv weight would update the wrong elements.
    def fused(learner):
        learner.optimizer = torch.optim.Adam(learner.online.parameters(), lr=1e-3, fused=True)
        learner.update(batch(0))
        return learner

    learner = fused(DQNLearner(CFG))
    ckpt.save(tmp_path, learner, CFG.to_dict(), {}, np.random.default_rng())
    restored = fused(DQNLearner(CFG))
    ckpt.load(tmp_path, restored, CFG.to_dict())
    for p in restored.online.parameters():
        for s in restored.optimizer.state[p].values():
            assert s.ndim == 0 or s.stride() == p.stride()
    learner.update(batch(1))
    restored.update(batch(1))
    assert_same(params(restored.online), params(learner.online))


# -- atomic writes and background checkpoints (a learner may be SIGKILLed at any moment) ----------------------

def test_a_write_cut_short_leaves_the_previous_checkpoint_whole(tmp_path, monkeypatch):
    learner = trained_learner(CFG, steps=1)
    ckpt.save(tmp_path, learner, CFG.to_dict(), {"env_steps": 1}, np.random.default_rng())
    before = ckpt.read(ckpt.checkpoint_path(tmp_path))[1]["counters"]
    real_save_file = ckpt.safetensors.torch.save_file

    def killed_midway(tensors, filename, metadata):
        real_save_file(tensors, filename, metadata)
        with open(filename, "r+b") as f:  # half of the file reached the disk, then the process died
            f.truncate(f.seek(0, 2) // 2)
        raise KeyboardInterrupt

    monkeypatch.setattr(ckpt.safetensors.torch, "save_file", killed_midway)
    learner.update(batch(5))
    with pytest.raises(KeyboardInterrupt):
        ckpt.save(tmp_path, learner, CFG.to_dict(), {"env_steps": 2}, np.random.default_rng())
    assert (tmp_path / "checkpoint.tmp").exists()  # the cut file is the temp file ...
    assert ckpt.read(ckpt.checkpoint_path(tmp_path))[1]["counters"] == before  # ... the checkpoint is whole
    monkeypatch.undo()
    resumed = trained_learner(CFG, seed=3, steps=1)
    ckpt.load(tmp_path, resumed, CFG.to_dict())  # and a stray .tmp does not stop a resume
    assert resumed.updates == 1


def test_sigkill_during_back_to_back_writes_never_leaves_a_broken_checkpoint(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    script = f"""
import numpy as np, sys
sys.path.insert(0, {str(__import__('pathlib').Path(__file__).resolve().parents[1])!r})
from facefind_common.rl import checkpoint as ckpt
from facefind_common.rl.dqn import DQNConfig, DQNLearner
cfg = DQNConfig(target_update_period=2)
learner, n = DQNLearner(cfg), 0
while True:
    n += 1
    ckpt.save({str(tmp_path)!r}, learner, cfg.to_dict(), {{"n": n}}, np.random.default_rng())
    print(n, flush=True)
"""
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        for _ in range(3):  # wait (bounded) for three whole writes, then kill it while it writes the next
            assert proc.stdout.readline(), "the writer died"
        time.sleep(0.01)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    n = ckpt.read(ckpt.checkpoint_path(tmp_path))[1]["counters"]["n"]
    assert n >= 3


def test_background_writer_saves_the_snapshot_not_later_updates_and_skips_while_busy(tmp_path, monkeypatch):
    import threading

    learner = trained_learner(CFG, steps=1)
    snap = ckpt.snapshot(learner, CFG.to_dict(), {"env_steps": 7}, np.random.default_rng(0))
    at_snapshot = params(learner.online)
    release = threading.Event()
    real_write = ckpt.write
    monkeypatch.setattr(ckpt, "write", lambda *a: (release.wait(30), real_write(*a)))
    writer = ckpt.BackgroundWriter(tmp_path)
    assert writer.submit(*snap)
    learner.update(batch(9))  # training goes on while the write is pending
    assert writer.busy and not writer.submit(*snap) and writer.skipped == 1
    release.set()
    writer.wait(30)
    assert writer.written == 1 and writer.error is None
    tensors, meta = ckpt.read(ckpt.checkpoint_path(tmp_path))
    assert meta["counters"] == {"env_steps": 7, "updates": 1}
    assert_same({k.split("/", 1)[1]: v for k, v in tensors.items() if k.startswith("online/")}, at_snapshot)
    assert not torch.equal(params(learner.online)[next(iter(at_snapshot))], next(iter(at_snapshot.values())))


def test_a_checkpoint_from_older_defaults_resumes_as_it_was_unless_the_command_line_says_otherwise(tmp_path):
    old = DQNConfig(target_update_period=500, double_dqn=False)  # the defaults before issue 15
    ckpt.save(tmp_path, trained_learner(old, steps=1), old.to_dict(), {"env_steps": 5}, np.random.default_rng())
    today = DQNConfig(total_env_steps=10**6)  # a bookkeeping field may differ and stays as asked
    cfg, adopted = ckpt.resume_config(tmp_path, today, frozenset(), DQNConfig.RESUME_MUTABLE)
    assert adopted == ["double_dqn=False", "target_update_period=500"]
    assert (cfg.double_dqn, cfg.target_update_period, cfg.total_env_steps) == (False, 500, 10**6)
    assert ckpt.load(tmp_path, DQNLearner(cfg), cfg.to_dict(), DQNConfig.RESUME_MUTABLE) == {"env_steps": 5}
    # a field set on the command line is kept, so the resume is refused and says how to resume it as it was
    cfg, adopted = ckpt.resume_config(tmp_path, today, frozenset({"target_update_period"}), DQNConfig.RESUME_MUTABLE)
    assert adopted == ["double_dqn=False"] and cfg.target_update_period == today.target_update_period
    with pytest.raises(ckpt.CheckpointError, match="--set target_update_period=500"):
        ckpt.load(tmp_path, DQNLearner(cfg), cfg.to_dict(), DQNConfig.RESUME_MUTABLE)
    # no checkpoint, or an unreadable one: nothing adopted (load says what is wrong)
    assert ckpt.resume_config(tmp_path / "none", today, frozenset(), DQNConfig.RESUME_MUTABLE) == (today, [])
    ckpt.checkpoint_path(tmp_path).write_bytes(b"not a checkpoint")
    assert ckpt.resume_config(tmp_path, today, frozenset(), DQNConfig.RESUME_MUTABLE) == (today, [])
