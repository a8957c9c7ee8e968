"""The paper's Q-network (section 3, Fig. 3): 84x84 grayscale state -> one Q-value per action.

conv 32 8x8 s4 -> conv 64 4x4 s2 -> conv 64 3x3 s1 -> FC 256 -> FC n_actions, ReLU after every layer
but the last. The optional dueling head (Wang et al. 2016) is ours, off by default.
"""

from __future__ import annotations

import hashlib

import torch
from torch import nn

from .mdp import N_ACTIONS, STATE_SIZE

CONV_OUT = 64 * 7 * 7  # 84 -> 20 (8x8 s4) -> 9 (4x4 s2) -> 7 (3x3 s1)
HIDDEN = 256


def _mlp(n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(CONV_OUT, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, n_out))


class QNetwork(nn.Module):
    """Q(s, .) for a batch of uint8 frames shaped (N, 1, 84, 84), (N, 84, 84) or (N, 84, 84, 1).

    The uint8 -> [0, 1] scaling happens inside, so replay and actors move 1 byte per pixel.
    """

    def __init__(self, n_actions: int = N_ACTIONS, dueling: bool = False):
        super().__init__()
        self.n_actions = n_actions
        self.dueling = dueling
        self.features = nn.Sequential(
            nn.Conv2d(1, 32, kernel_size=8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1), nn.ReLU(),
            nn.Flatten(),
        )
        if dueling:
            self.value = _mlp(1)
            self.advantage = _mlp(n_actions)
        else:
            self.head = _mlp(n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.dtype != torch.uint8:
            raise TypeError(f"QNetwork takes uint8 frames, got {obs.dtype} (use q_from_scaled for floats)")
        return self.q_from_scaled(scale_frames(obs))

    def q_from_scaled(self, x: torch.Tensor) -> torch.Tensor:
        """Q-values for float frames already in [0, 1], shaped (N, 1, 84, 84)."""
        h = self.features(x)
        if not self.dueling:
            return _out_layer_fp32(self.head, h)
        adv = _out_layer_fp32(self.advantage, h)
        return _out_layer_fp32(self.value, h) + adv - adv.mean(dim=1, keepdim=True)

    def fingerprint(self) -> str:
        return fingerprint(self)


def _out_layer_fp32(mlp: nn.Sequential, h: torch.Tensor) -> torch.Tensor:
    """The MLP with its last layer (256 -> actions, 2k MACs) outside any bf16 autocast: Q-values near 1 are
    spaced 2^-8 apart in bfloat16, as coarse as the action-value differences the greedy policy ranks by."""
    if not torch.is_autocast_enabled(h.device.type):
        return mlp(h)
    hidden = mlp[:-1](h)
    with torch.autocast(h.device.type, enabled=False):
        return mlp[-1](hidden.float())


def scale_frames(obs: torch.Tensor) -> torch.Tensor:
    """uint8 frames of any accepted layout -> float32 (N, 1, 84, 84) in [0, 1].

    One channel makes (N, 84, 84), (N, 84, 84, 1) and (N, 1, 84, 84) the same memory layout, so a reshape
    (no copy) serves all three.
    """
    if obs.ndim not in (3, 4) or obs[0].numel() != STATE_SIZE * STATE_SIZE or (
        obs.ndim == 4 and 1 not in (obs.shape[1], obs.shape[3])
    ):
        raise ValueError(
            f"expected frames (N, 1, 84, 84), (N, 84, 84) or (N, 84, 84, 1), got {tuple(obs.shape)}"
        )
    x = obs.reshape(obs.shape[0], 1, STATE_SIZE, STATE_SIZE)
    # float() then in-place multiply: one float32 allocation (bench/learner.py: faster than `/ 255.0`).
    return x.float().mul_(1.0 / 255.0)


def fingerprint(module: nn.Module) -> str:
    """Architecture hash (parameter and buffer names and shapes, not values), for weights and checkpoints."""
    spec = ";".join(f"{name}:{tuple(t.shape)}" for name, t in module.state_dict().items())
    return hashlib.sha256(spec.encode()).hexdigest()[:16]
