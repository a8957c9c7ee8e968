"""The paper's Q-network (section 3, Fig. 3): 84x84 grayscale state -> one Q-value per action.

conv 32 8x8 s4 -> conv 64 4x4 s2 -> conv 64 3x3 s1 -> FC 256 -> FC n_actions, ReLU after every layer
but the last. The optional dueling head (Wang et al. 2016) is ours, off by default.
"""

from __future__ import annotations

import torch
from torch import nn

from facefind_common.core.mdp import N_ACTIONS, STATE_SIZE
from facefind_common.transport.wire import arch_fingerprint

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
        if torch.is_autocast_enabled(dev):  # bf16: the 16-bit conv stack below, the FC layers in fp32
            return self._q(self.features_16bit(frames))
        # float() then in-place multiply: one float32 allocation (bench/learner.py: faster than `/ 255.0`).
        return self.q_from_scaled(frames.float().mul_(1.0 / 255.0))

    def q_from_scaled(self, x: torch.Tensor) -> torch.Tensor:
        """Q-values for float frames already in [0, 1], shaped (N, 1, 84, 84)."""
        return self._q(self.features(x))

    def features_16bit(self, frames: torch.Tensor) -> torch.Tensor:
        """The conv stack on uint8 frames (N, 1, 84, 84) in the autocast dtype (bfloat16), flattened (N, 3136).

        The same maths as `self.features(frames.float() / 255)` under autocast (weights and activations
        rounded to 16 bits, fp32 accumulation), in a form the CPU runs ~1.1-1.3x faster per update
        (bench/learner.py --all): conv 1 as a 2x2 convolution over the frame's 4x4 blocks (space to depth,
        one gather; oneDNN runs a one-channel 8x8 stride-4 convolution far below its rate), and each ReLU
        fused into its convolution (`ConvReLU`). uint8 -> bfloat16 is exact for 0..255.
        """
        dtype = torch.get_autocast_dtype(frames.device.type)
        with torch.autocast(frames.device.type, enabled=False):
            c1, c2, c3 = self.features[0], self.features[2], self.features[4]
            h = ConvReLU.apply(space_to_depth(frames, dtype), _conv1_as_2x2(c1).to(dtype), c1.bias.to(dtype), 1)
            h = ConvReLU.apply(h, c2.weight.to(dtype), c2.bias.to(dtype), c2.stride[0])
            h = ConvReLU.apply(h, c3.weight.to(dtype), c3.bias.to(dtype), c3.stride[0])
            return h.flatten(1)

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


def _block_words() -> torch.Tensor:
    """Offsets of an 84x84 16-bit frame read as 8-byte words of 4 pixels (21 per row), in (i, j, row) order:
    the 4x4 block (i, j) is rows 4i..4i+3 of word j, so its 16 pixels come out as channels row * 4 + column."""
    i, j, r = torch.meshgrid(torch.arange(21), torch.arange(21), torch.arange(4), indexing="ij")
    return ((4 * i + r) * 21 + j).reshape(-1)


_BLOCK_WORDS = _block_words()


def space_to_depth(frames: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """uint8 frames (N, 1, 84, 84) as (N, 16, 21, 21) in `dtype` (16 bits), channels_last: channel r * 4 + c of
    block (i, j) is pixel (4i + r, 4j + c). One gather of 8-byte words after the conversion (1/4 the copies
    of gathering 8x8 patches)."""
    if dtype.itemsize != 2:
        raise ValueError(f"space_to_depth reads 4 pixels per 8-byte word: a 16-bit dtype, not {dtype}")
    n = frames.shape[0]
    words = frames.reshape(n, STATE_SIZE * STATE_SIZE).to(dtype).view(torch.int64)
    blocks = torch.gather(words, 1, _BLOCK_WORDS.to(words.device).expand(n, -1))
    return blocks.view(dtype).view(n, 21, 21, 16).permute(0, 3, 1, 2)


def _conv1_as_2x2(conv: nn.Conv2d) -> torch.Tensor:
    """Conv 1's 8x8 stride-4 weights as the 2x2 stride-1 weights over space_to_depth's 16 channels, with the
    1/255 input scaling folded in: w2[o, r*4 + c, a, b] = w[o, 0, 4a + r, 4b + c] / 255. Differentiable,
    so the gradient lands on conv 1's own weights (same state dict)."""
    w = (conv.weight * (1.0 / 255.0)).reshape(conv.out_channels, 2, 4, 2, 4).permute(0, 2, 4, 1, 3)
    return w.reshape(conv.out_channels, 16, 2, 2).contiguous(memory_format=torch.channels_last)


def _fused_conv_relu_op():
    """oneDNN's convolution with a ReLU post-op (what torch.compile's CPU backend emits for conv + ReLU), where
    this torch has it and oneDNN runs bf16 on this CPU; else None (ConvReLU then runs relu(conv2d))."""
    try:
        if torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported():
            return torch.ops.mkldnn._convolution_pointwise
    except (AttributeError, RuntimeError):
        pass
    return None


_FUSED_CONV_RELU = _fused_conv_relu_op()


class ConvReLU(torch.autograd.Function):
    """relu(conv2d(x, w, b, stride)), no padding, with the ReLU fused into oneDNN's convolution on CPU (a
    16-bit ReLU is a separate pass over memory as slow as the convolution itself at these sizes) and
    elsewhere plain. Backward: the ReLU mask from the saved output, then aten's convolution backward; no
    input gradient where x needs none (conv 1)."""

    @staticmethod
    def forward(ctx, x, w, b, stride: int):
        if _FUSED_CONV_RELU is not None and x.device.type == "cpu":
            y = _FUSED_CONV_RELU(x, w, b, [0, 0], [stride, stride], [1, 1], 1, "relu", [], "")
        else:
            y = torch.relu(torch.nn.functional.conv2d(x, w, b, stride))
        ctx.save_for_backward(x, w, y)
        ctx.stride = stride
        return y

    @staticmethod
    def backward(ctx, grad_y):
        x, w, y = ctx.saved_tensors
        grad = torch.ops.aten.threshold_backward(grad_y, y, 0)
        gx, gw, gb = torch.ops.aten.convolution_backward(
            grad, x, w, [w.shape[0]], [ctx.stride] * 2, [0, 0], [1, 1], False, [0, 0], 1,
            [ctx.needs_input_grad[0], ctx.needs_input_grad[1], ctx.needs_input_grad[2]])
        return gx, gw, gb, None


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
    """Architecture hash (parameter and buffer names and shapes, not values), for weights and checkpoints:
    wire.arch_fingerprint, the one fingerprint, so Weights.arch equals what a checkpoint stores."""
    return arch_fingerprint(module.state_dict())
