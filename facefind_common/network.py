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

    The uint8 -> [0, 1] scaling happens inside (folded into conv 1), so replay and actors move 1 byte per pixel.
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
        frames, dev = frames_nchw(obs), obs.device.type
        if torch.is_autocast_enabled(dev):  # bf16: conv 1 as a matmul over patches, the 1/255 in its weights
            return self._q(self.features[1:](conv1_by_patches(self.features[0], frames)))
        # float() then in-place multiply: one float32 allocation (bench/learner.py: faster than `/ 255.0`).
        return self.q_from_scaled(frames.float().mul_(1.0 / 255.0))

    def q_from_scaled(self, x: torch.Tensor) -> torch.Tensor:
        """Q-values for float frames already in [0, 1], shaped (N, 1, 84, 84)."""
        return self._q(self.features(x))

    def _q(self, h: torch.Tensor) -> torch.Tensor:
        # The fully connected layers always run in fp32, under a bf16 autocast too: bf16 FC 256 features made
        # ptz learning ~2x slower in updates (docs/performance.md), and FC 256 is 13 % of the MACs.
        with torch.autocast(h.device.type, enabled=False):
            h = h.float()
            if not self.dueling:
                return self.head(h)
            adv = self.advantage(h)
            return self.value(h) + adv - adv.mean(dim=1, keepdim=True)

    def fingerprint(self) -> str:
        return fingerprint(self)


def _patch_words() -> torch.Tensor:
    """Offsets of the 400 8x8 stride-4 patches of an 84x84 16-bit frame read as 8-byte words of 4 pixels (21
    per row), in (i, j, row, word) order: patch (i, j) is rows 4i..4i+7, words j and j+1 (columns 4j..4j+7)."""
    i, j, r, w = torch.meshgrid(torch.arange(20), torch.arange(20), torch.arange(8), torch.arange(2), indexing="ij")
    return (i * 4 * 21 + j + r * 21 + w).reshape(-1)


_PATCH_WORDS = _patch_words()


def conv1_by_patches(conv: nn.Conv2d, frames: torch.Tensor) -> torch.Tensor:
    """conv(frames / 255) for the paper's first layer under a 16-bit autocast, as one matmul over the frames'
    400 8x8 patches each.

    The same maths as `conv(frames.float() / 255)`, in a form the CPU runs faster under bf16: oneDNN runs a
    one-input-channel 8x8 stride-4 convolution far below the other layers' rate; this gather plus a
    (N*400, 64) x (64, 32) matmul makes the whole bf16 update ~1.05x faster (bench/learner.py --all). At fp32
    oneDNN's convolution is the faster one (0.92-0.94x), so fp32 keeps it. uint8 -> bfloat16 is exact for
    0..255: the input is not rounded at all. The result is (N, 32, 20, 20) in channels_last memory.
    """
    n = frames.shape[0]
    dtype = torch.get_autocast_dtype(frames.device.type)
    words = frames.reshape(n, STATE_SIZE * STATE_SIZE).to(dtype).view(torch.int64)  # convert first: 1/3.6 the pixels
    patches = torch.gather(words, 1, _PATCH_WORDS.to(words.device).expand(n, -1)).view(dtype).view(n * 400, 64)
    w = conv.weight.reshape(conv.out_channels, 64).t() * (1.0 / 255.0)  # fp32; addmm casts it under autocast
    out = torch.addmm(conv.bias, patches, w)
    return out.view(n, 20, 20, conv.out_channels).permute(0, 3, 1, 2)


def frames_nchw(obs: torch.Tensor) -> torch.Tensor:
    """uint8 frames of any accepted layout as (N, 1, 84, 84), or ValueError naming the shape.

    One channel makes (N, 84, 84), (N, 84, 84, 1) and (N, 1, 84, 84) the same memory layout, so a reshape
    (no copy) serves all three.
    """
    if obs.ndim not in (3, 4) or obs[0].numel() != STATE_SIZE * STATE_SIZE or (
        obs.ndim == 4 and 1 not in (obs.shape[1], obs.shape[3])
    ):
        raise ValueError(
            f"expected frames (N, 1, 84, 84), (N, 84, 84) or (N, 84, 84, 1), got {tuple(obs.shape)}"
        )
    return obs.reshape(obs.shape[0], 1, STATE_SIZE, STATE_SIZE)


def fingerprint(module: nn.Module) -> str:
    """Architecture hash (parameter and buffer names and shapes, not values), for weights and checkpoints."""
    spec = ";".join(f"{name}:{tuple(t.shape)}" for name, t in module.state_dict().items())
    return hashlib.sha256(spec.encode()).hexdigest()[:16]
