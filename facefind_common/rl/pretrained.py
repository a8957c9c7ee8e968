"""Weights that ship with facefind: `--weights pretrained:ptz` instead of a checkpoint path.

The files live in facefind_common/pretrained/<name>.safetensors (package data, fp16), in the checkpoint
module's weights-only format, so everything that reads --weights (checkpoint.online_weights: actors, the
bridge, the evaluator, `facefind train --init`) reads them unchanged. Each has a model card beside it
(<name>.md: training command, data, seeds, evaluation table, SHA-256).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

PREFIX = "pretrained:"
FOLDER = Path(__file__).resolve().parent.parent / "pretrained"


def available() -> list[str]:
    return sorted(p.stem for p in FOLDER.glob("*.safetensors"))


def resolve_weights(spec: str | os.PathLike) -> Path:
    """'pretrained:ptz' -> the shipped file; anything else is a path, returned as given (checked by the reader)."""
    text = os.fspath(spec)
    if not text.startswith(PREFIX):
        return Path(text)
    name = text[len(PREFIX):]
    path = FOLDER / f"{name}.safetensors"
    if not name or "/" in name or not path.is_file():
        raise FileNotFoundError(f"no pretrained weights {name!r}; shipped: {', '.join(available()) or 'none'}")
    return path


def sha256(path: str | os.PathLike) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def export(source: str | os.PathLike, name: str, card: dict | None = None) -> Path:
    """Write a checkpoint's online network as fp16 pretrained weights FOLDER/<name>.safetensors (the
    checkpoint weights-only format, digest over the fp16 tensors); `card` goes into its metadata."""
    import safetensors.torch
    import torch

    from facefind_common.rl import checkpoint as ckpt
    from facefind_common.rl.network import QNetwork, fingerprint

    online, updates = ckpt.online_weights(resolve_weights(source))
    net = QNetwork(dueling=any(k.startswith("value.") for k in online))
    net.load_state_dict(online)
    tensors = {f"online/{k}": v.detach().to(torch.float16).contiguous() for k, v in net.state_dict().items()}
    meta = {"fingerprint": fingerprint(net), "weights_only": True, "counters": {"updates": updates},
            "tensor_sha256": ckpt._digest(tensors), "card": card or {}}
    FOLDER.mkdir(parents=True, exist_ok=True)
    out = FOLDER / f"{name}.safetensors"
    safetensors.torch.save_file(tensors, str(out), metadata={"format": ckpt.FORMAT, "meta": json.dumps(meta)})
    return out


def load_network(spec: str | os.PathLike):
    """The Q-network (float32, eval mode) of a checkpoint, run folder or pretrained:NAME."""
    from facefind_common.rl import checkpoint as ckpt
    from facefind_common.rl.network import QNetwork

    online, _ = ckpt.online_weights(resolve_weights(spec))
    net = QNetwork(dueling=any(k.startswith("value.") for k in online))
    net.load_state_dict(online)
    return net.eval()


def greedy(net):
    """act(obs batch uint8) -> greedy actions, as evaluate() takes it."""
    import numpy as np
    import torch

    def act(obs):
        with torch.inference_mode():
            return net(torch.from_numpy(np.ascontiguousarray(obs))).argmax(dim=1).numpy()

    return act
